"""Compiled (numba) inner loops of the centroider; each is the only implementation of its step.

The PSF fit's normal matrices (:func:`normal_matrices`, used by
:meth:`hil.centroid.psf_fit._Model.normal_matrix`) were ~40 numpy calls on small arrays per
Levenberg-Marquardt iteration; one compiled loop over the stars and their window pixels does
the same arithmetic in the same order per pixel, only the sums over a window's pixels are
accumulated in a plain loop instead of numpy's matrix product (results agree to ~1e-15
relative; docs/centroid.md, "Speed").

Compiled code is cached on disk (``cache=True``): unless the user set ``NUMBA_CACHE_DIR``, the
cache is the folder ``numba`` of the suite's cache folder (``$HIL_CACHE_DIR``, default
``~/.cache/celestial-hil``), so a read-only install works. The first call of a new install
compiles (a few seconds, docs/centroid.md); later processes load the cache.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from hil.catalog import cache_dir

if not numba.config.CACHE_DIR:  # read by numba when a function's cache is first located
    numba.config.CACHE_DIR = str(cache_dir() / "numba")

_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _axis_integrals(edges, mu, inv, e, de_mu, de_s):
    """Pixel-integrated unit Gaussian along one axis of a window and its derivatives.

    edges: (w + 1,) pixel edges (px); mu: centre (px); inv: 1 / sigma (1/px). Fills e, de_mu,
    de_s (w,): E_j = (Phi(t_{j+1}) - Phi(t_j)), dE_j/dmu and dE_j/ds, t = (edge - mu) / sigma
    (docs/centroid.md, "Sub-pixel centroid")."""
    scale = _INV_SQRT_2PI * inv
    t = (edges[0] - mu) * inv
    cdf0 = math.erf(t * _INV_SQRT2)
    pdf0 = math.exp(-0.5 * t * t)
    tpdf0 = t * pdf0
    for j in range(e.size):
        t = (edges[j + 1] - mu) * inv
        cdf1 = math.erf(t * _INV_SQRT2)
        pdf1 = math.exp(-0.5 * t * t)
        tpdf1 = t * pdf1
        e[j] = 0.5 * (cdf1 - cdf0)
        de_mu[j] = (pdf0 - pdf1) * scale
        de_s[j] = (tpdf0 - tpdf1) * scale
        cdf0, pdf0, tpdf0 = cdf1, pdf1, tpdf1


@numba.njit(cache=True, nogil=True, error_model="numpy")
def normal_matrices(edges_u, edges_v, y, validf, noise2, wt_fixed, par, s_fixed, fit_sigma,
                    gain, prior_w, s0, out):
    """[[J^T W J, J^T W r], [r^T W J, chi^2]] of each window at its parameters, into ``out``.

    Window i (w x w pixels, row-major, v then u): edges_u, edges_v (K, w + 1) pixel edges (px);
    y (K, w*w) data (ADU); validf (K, w*w) 1 for a usable pixel, else 0; noise2 (K,) background
    variance (ADU^2); wt_fixed (K, w*w) validf / noise2 (used when gain is 0); par (K, P)
    (u, v, F, B[, s]); s_fixed (K,) the sigma when not fitted; gain e-/ADU (0: no shot noise);
    prior_w, s0 (K,) the Gaussian prior on s (weight, centre). out: (K, P + 1, P + 1), P = 5 if
    fit_sigma else 4. Rows of J: d model / d(u, v, F, B[, s]); the last row/column is the
    residual r = y - B - F E_u E_v.
    """
    k = par.shape[0]
    w = edges_u.shape[1] - 1
    npar = 5 if fit_sigma else 4
    ex, dex, dsx = np.empty(w), np.empty(w), np.empty(w)
    ey, dey, dsy = np.empty(w), np.empty(w), np.empty(w)
    jac = np.empty(npar + 1)
    for i in range(k):
        flux = par[i, 2]
        bg = par[i, 3]
        s = par[i, 4] if fit_sigma else s_fixed[i]
        inv = 1.0 / s
        _axis_integrals(edges_u[i], par[i, 0], inv, ex, dex, dsx)
        _axis_integrals(edges_v[i], par[i, 1], inv, ey, dey, dsy)
        m = out[i]
        m[:, :] = 0.0
        jac[3] = 1.0
        for r in range(w):
            fe_y = flux * ey[r]
            fde_y = flux * dey[r]
            fds_y = flux * dsy[r]
            for c in range(w):
                p = r * w + c
                jac[0] = fe_y * dex[c]
                jac[1] = fde_y * ex[c]
                jac[2] = ey[r] * ex[c]
                if fit_sigma:
                    jac[4] = fds_y * ex[c] + fe_y * dsx[c]
                star = flux * jac[2]
                if gain:
                    wt = validf[i, p] / (noise2[i] + max(star, 0.0) / gain)
                else:
                    wt = wt_fixed[i, p]
                jac[npar] = (y[i, p] - bg) - star
                for a in range(npar + 1):
                    ja = jac[a] * wt
                    for b in range(npar + 1):
                        m[a, b] += ja * jac[b]
        if fit_sigma:  # the prior s ~ N(s0, (SIGMA_PRIOR_REL s0)^2)
            ds = s0[i] - s
            m[4, 4] += prior_w[i]
            m[4, npar] += prior_w[i] * ds
            m[npar, npar] += prior_w[i] * ds * ds

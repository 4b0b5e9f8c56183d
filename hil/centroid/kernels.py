"""Compiled (numba) inner loops of the centroider; each is the only implementation of its step.

The Levenberg-Marquardt iterations of the PSF fit (:func:`iterate_joint`, :func:`iterate_per_star`,
called by :func:`hil.centroid.psf_fit._fit_psf`) were ~60 numpy calls on small arrays per
iteration; here one compiled loop per star does the same arithmetic per pixel, in the same order,
except that the sums over a window's pixels are accumulated in a plain loop instead of numpy's
matrix product, the 4x4/5x5 solve is an own LU with partial pivoting instead of LAPACK's, and
erf/exp are the C library's (results agree with the numpy version to ~3e-14 px; docs/centroid.md, "Speed"). The
background's 3x3 median of the cell grid (:func:`median3`) and the local-maximum test of the
detection (:func:`local_maxima`) are exact (the same values as numpy's).

Compiled code is cached on disk (``cache=True``): unless the user set ``NUMBA_CACHE_DIR``, the
cache is the folder ``numba`` of the suite's cache folder (``$HIL_CACHE_DIR``, default
``~/.cache/celestial-hil``), so a read-only install works. The first fit of a new cache
compiles (15-34 s on a busy 2-core machine, docs/centroid.md); later processes load the cache.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from hil.catalog import cache_dir

if not numba.config.CACHE_DIR:  # read by numba when a function's cache is first located
    try:
        numba.config.CACHE_DIR = str(cache_dir() / "numba")
    except OSError:  # no writable cache folder: numba's own places (next to this file, ~/.cache)
        pass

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
def _normal_matrix(model, i, par, fit_sigma, gain, m, work):
    """[[J^T W J, J^T W r], [r^T W J, chi^2]] of window ``i`` at parameters ``par`` (P,) into
    ``m`` (P + 1, P + 1), the prior on s included.

    model: the tuple of :meth:`hil.centroid.psf_fit._Model.arrays`, per window (K windows of
    w x w pixels, row-major, v then u): edges_u, edges_v (K, w + 1) pixel edges (px); y (K, w*w)
    data (ADU); validf (K, w*w) 1 for a usable pixel, else 0; noise2 (K,) background variance
    (ADU^2); wt_fixed (K, w*w) validf / noise2 (used when gain is 0); s_fixed (K,) the sigma when
    not fitted; prior_w, s0 (K,) the Gaussian prior on s (weight, centre). par: (u, v, F, B[, s]),
    P = 5 if fit_sigma else 4; gain e-/ADU (0: no shot noise); work: (7, >= max(w, P + 1)).
    Rows of J: d model / d(u, v, F, B[, s]); the last row/column is the residual
    r = y - B - F E_u E_v; each pixel's terms are the ones numpy's version formed, in its order.
    """
    edges_u, edges_v, y, validf, noise2, wt_fixed, s_fixed, prior_w, s0 = model
    w = edges_u.shape[1] - 1
    npar = 5 if fit_sigma else 4
    ex, dex, dsx, ey, dey, dsy, jac = work[0], work[1], work[2], work[3], work[4], work[5], work[6]
    flux = par[2]
    bg = par[3]
    s = par[4] if fit_sigma else s_fixed[i]
    inv = 1.0 / s
    _axis_integrals(edges_u[i], par[0], inv, ex, dex, dsx)
    _axis_integrals(edges_v[i], par[1], inv, ey, dey, dsy)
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
                wt = validf[i, p] / (noise2[i] + _nanmax(star, 0.0) / gain)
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


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nanmax(a, b):
    """max(a, b), NaN if either is NaN (as numpy.maximum)."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nanmin(a, b):
    """min(a, b), NaN if either is NaN (as numpy.minimum)."""
    if a != a or b != b:
        return np.nan
    return a if a <= b else b


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _solve(a, x):
    """Solve a x = b in place (a (P, P) overwritten, x holds b on entry): LU factorisation with
    partial pivoting (LAPACK's dgetf2: the first largest |pivot|), then the two triangles."""
    n = a.shape[0]
    for k in range(n):
        piv = k
        big = abs(a[k, k])
        for r in range(k + 1, n):
            if abs(a[r, k]) > big:
                big = abs(a[r, k])
                piv = r
        if piv != k:
            for c in range(n):
                a[k, c], a[piv, c] = a[piv, c], a[k, c]
            x[k], x[piv] = x[piv], x[k]
        inv = 1.0 / a[k, k]
        for r in range(k + 1, n):
            f = a[r, k] * inv
            a[r, k] = f
            for c in range(k + 1, n):
                a[r, c] -= f * a[k, c]
            x[r] -= f * x[k]
    for k in range(n - 1, -1, -1):
        acc = x[k]
        for c in range(k + 1, n):
            acc -= a[k, c] * x[c]
        x[k] = acc / a[k, k]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _lm_step(m, lam, ok, step):
    """Levenberg-Marquardt step (P,) into ``step`` from a normal matrix ``m`` (P + 1, P + 1) and
    damping ``lam``: (A + lam diag(A)) step = g, zero if not ``ok``; the (u, v) part scaled down
    to at most 1 px. Returns the largest |component| of the (u, v) part (NaN if any is)."""
    npar = m.shape[0] - 1
    if not ok:
        step[:] = 0.0
        return 0.0
    a_reg = np.empty((npar, npar))
    for a in range(npar):
        for b in range(npar):
            a_reg[a, b] = m[a, b]
        a_reg[a, a] += lam * a_reg[a, a] + 1e-300
        step[a] = m[a, npar]
    _solve(a_reg, step)
    uv = _nanmax(abs(step[0]), abs(step[1]))
    if not uv <= 1.0:  # NaN included
        den = _nanmax(uv, 1.0)
        step[0] /= den
        step[1] /= den
        uv = uv / den
    return uv


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _trial(best, step, out, max_sigma):
    """out = best + step, the flux kept above 0.1 of its value and sigma (if fitted) within
    0.7-1.3 of its value and in [0.25, max_sigma] px."""
    for a in range(best.size):
        out[a] = best[a] + step[a]
    out[2] = _nanmax(out[2], 0.1 * best[2])
    if best.size == 5:
        out[4] = _nanmin(_nanmax(out[4], _nanmax(0.7 * best[4], 0.25)),
                         _nanmin(1.3 * best[4], max_sigma))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _accept(m_new, bm, lam):
    """Levenberg-Marquardt acceptance: True if chi^2 in ``m_new`` does not exceed the best's
    (in ``bm``) by more than 1e-12 relative; the new damping (x0.3 but >= 1e-7, or x10)."""
    npar = bm.shape[0] - 1
    if m_new[npar, npar] <= bm[npar, npar] * (1 + 1e-12):
        return True, _nanmax(lam * 0.3, 1e-7)
    return False, lam * 10.0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def iterate_joint(model, fit_sigma, gain, par, ok, starts, iterations, converged_px, max_sigma,
                  best, best_m, step):
    """Levenberg-Marquardt iterations, the stars ``starts[g]:starts[g + 1]`` of each group g
    stopping together once every one's last step was accepted and below ``converged_px``
    (hil.centroid.psf_fit._fit_psf). par (N, P) start; ok (N,) fit the star (else its step is
    0). Fills best (N, P), best_m (N, P + 1, P + 1) and the last steps (N, P)."""
    n, npar = par.shape
    w = model[0].shape[1] - 1
    work = np.empty((7, max(w, npar + 1)))
    m_new = np.empty((npar + 1, npar + 1))
    for g in range(starts.size - 1):
        lo, hi = starts[g], starts[g + 1]
        k = hi - lo
        p = par[lo:hi].copy()
        b = best[lo:hi]
        bm = best_m[lo:hi]
        st = step[lo:hi]
        st_uv = np.zeros(k)
        lam = np.full(k, 1e-4)
        for j in range(k):
            b[j] = p[j]
            _normal_matrix(model, lo + j, p[j], fit_sigma, gain, bm[j], work)
            st[j] = 0.0
        for it in range(iterations):
            if it:
                moving = False
                for j in range(k):
                    _normal_matrix(model, lo + j, p[j], fit_sigma, gain, m_new, work)
                    better, lam[j] = _accept(m_new, bm[j], lam[j])
                    if better:
                        b[j] = p[j]
                        bm[j][:, :] = m_new
                    if ok[lo + j] and not (better and st_uv[j] < converged_px):
                        moving = True
                if not moving:
                    break
            for j in range(k):
                st_uv[j] = _lm_step(bm[j], lam[j], ok[lo + j], st[j])
                _trial(b[j], st[j], p[j], max_sigma)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def iterate_per_star(model, fit_sigma, gain, par, ok, iterations, converged_px, step_chi2,
                     max_sigma, best, best_m, step):
    """Levenberg-Marquardt iterations, each star stopping on its own once a step from an
    accepted point is below ``converged_px`` and step^T A step < ``step_chi2``; that step is
    taken without another evaluation (hil.centroid.psf_fit._fit_psf). Stars not ``ok`` keep
    their start, a zero normal matrix and step. Fills best, best_m, step as
    :func:`iterate_joint`."""
    n, npar = par.shape
    w = model[0].shape[1] - 1
    work = np.empty((7, max(w, npar + 1)))
    m_new = np.empty((npar + 1, npar + 1))
    bm = np.empty((npar + 1, npar + 1))
    p = np.empty(npar)
    b = np.empty(npar)
    st = np.empty(npar)
    for i in range(n):
        best[i] = par[i]
        best_m[i] = 0.0
        step[i] = 0.0
        if not ok[i]:
            continue
        p[:] = par[i]
        b[:] = p
        _normal_matrix(model, i, p, fit_sigma, gain, bm, work)
        lam = 1e-4
        accepted = True
        for it in range(iterations):
            if it:
                _normal_matrix(model, i, p, fit_sigma, gain, m_new, work)
                accepted, lam = _accept(m_new, bm, lam)
                if accepted:
                    b[:] = p
                    bm[:, :] = m_new
            st_uv = _lm_step(bm, lam, True, st)
            _trial(b, st, p, max_sigma)
            size = 0.0
            for a in range(npar):
                for c in range(npar):
                    size += st[a] * bm[a, c] * st[c]
            last = accepted and st_uv < converged_px and size < step_chi2
            if it == iterations - 1 and not last:  # out of steps: the best point
                p[:] = b
                last = True
            if last:
                best[i] = p
                best_m[i] = bm
                step[i] = st
                break


@numba.njit(cache=True, nogil=True)
def _sort_small(buf, n):
    """Insertion sort of buf[:n] in place, NaN last (numpy's order)."""
    for i in range(1, n):
        x = buf[i]
        j = i - 1
        while j >= 0 and (buf[j] > x or (buf[j] != buf[j] and x == x)):
            buf[j + 1] = buf[j]
            j -= 1
        buf[j + 1] = x


@numba.njit(cache=True, nogil=True)
def median3(p, out):
    """3x3 median filter: p (m, ny + 2, nx + 2) padded grids -> out (m, ny, nx)."""
    buf = np.empty(9)
    for q in range(out.shape[0]):
        for i in range(out.shape[1]):
            for j in range(out.shape[2]):
                n = 0
                for a in range(3):
                    for b in range(3):
                        buf[n] = p[q, i + a, j + b]
                        n += 1
                _sort_small(buf, 9)
                out[q, i, j] = buf[4]


@numba.njit(cache=True, nogil=True)
def local_maxima(img, idx, offsets, strict, keep):
    """keep[t] = True where pixel idx[t] (flat, row-major) of ``img`` beats its neighbours
    img[r + dr, c + dc] for (dr, dc) in ``offsets`` (8, 2) inside the image: strictly (>) where
    ``strict``, else >=."""
    h, w = img.shape
    for t in range(idx.size):
        r = idx[t] // w
        c = idx[t] - r * w
        val = img[r, c]
        win = True
        for o in range(offsets.shape[0]):
            rr = r + offsets[o, 0]
            cc = c + offsets[o, 1]
            if rr < 0 or rr >= h or cc < 0 or cc >= w:
                continue
            nb = img[rr, cc]
            if not (val > nb if strict[o] else val >= nb):
                win = False
                break
        keep[t] = win



@numba.njit(cache=True, nogil=True)
def clipped_int_sums(flat, med, lo, quantum, ok, use_ok, s1, s2, n_keep):
    """Clipped sums of tracking search boxes of 8/16-bit unsigned pixels
    (hil.centroid.tracking._box_stats): for each row i of ``flat`` (N, S) with median med[i] and
    15.87 % quantile lo[i], the kept pixels are the usable ones (``ok``, used if ``use_ok``)
    strictly within 3 max(med - lo, quantum) of med; s1 = sum (x - med), s2 = sum (x - med)^2
    over them (exact integer sums) and n_keep their count. Returns False (nothing filled) when
    a box's 3 sigma does not fit the signed type of the pixels' width (the caller then uses
    the float path)."""
    n, size = flat.shape
    top = np.iinfo(flat.dtype).max
    limit = (top + 1) // 2
    for i in range(n):
        if not 3.0 * max(med[i] - lo[i], max(quantum[i], 1e-12)) < limit:
            return False
    for i in range(n):
        m_i = int(med[i])
        t_i = int(3.0 * max(med[i] - lo[i], max(quantum[i], 1e-12)))
        lo_i = min(max(m_i - t_i + 1, 0), top)
        hi_i = min(max(m_i + t_i - 1, 0), top)
        a1 = 0
        a2 = 0
        k = 0
        row = flat[i]
        for j in range(size):
            x = int(row[j])
            if x >= lo_i and x <= hi_i and (not use_ok or ok[i, j]):
                d = x - m_i
                a1 += d
                a2 += d * d
                k += 1
        s1[i] = a1
        s2[i] = a2
        n_keep[i] = k
    return True


@numba.njit(cache=True, nogil=True)
def box_maxima(sm, rim, bg, noise, loose, knorm, usable, half, cr, cc, u, v, r2, threshold,
               ib, dy, dx, sig):
    """Candidates of the smoothed search boxes sm (N, M, M) (hil.centroid.tracking.
    _track_candidates): pixels at least ``rim`` from a box's edge above bg + loose * noise,
    usable (``usable`` (N, S, S), box half-size ``half``), within r2 (px^2) of the prediction
    (u, v) (box centre (cc, cr)), of significance (sm - bg) / (knorm noise) above
    ``threshold`` and >= their 8 neighbours; box, row and column offsets from the box centre
    and significance into ib, dy, dx, sig in row-major order of the stack. Returns their
    number."""
    n, m, _ = sm.shape
    c0 = m // 2
    k = 0
    for i in range(n):
        lim = bg[i] + loose * noise[i]
        den = knorm * noise[i]
        for y in range(rim, m - rim):
            for x in range(rim, m - rim):
                val = sm[i, y, x]
                if not val > lim:
                    continue
                s = (val - bg[i]) / den
                ry, rx = y - c0, x - c0
                d2 = (float(cc[i] + rx) - u[i]) ** 2 + (float(cr[i] + ry) - v[i]) ** 2
                if not (usable[i, half + ry, half + rx] and d2 <= r2 and s > threshold):
                    continue
                if not (val >= sm[i, y, x + 1] and val >= sm[i, y + 1, x]
                        and val >= sm[i, y + 1, x + 1] and val >= sm[i, y + 1, x - 1]
                        and val >= sm[i, y, x - 1] and val >= sm[i, y - 1, x]
                        and val >= sm[i, y - 1, x - 1] and val >= sm[i, y - 1, x + 1]):
                    continue
                ib[k], dy[k], dx[k], sig[k] = i, ry, rx, s
                k += 1
    return k


@numba.njit(cache=True, nogil=True)
def gather_boxes(a, rows, cols, half, raw, inside):
    """Boxes of half-size ``half`` px about pixels (rows, cols) (N,) of frame ``a`` into raw
    (N, S, S), indices clipped to the frame; ``inside`` (N, S, S): the pixel is in the frame and
    its box has at least 4 half such pixels (else the whole box is unusable). Returns each box's
    number of pixels in the frame (hil.centroid.tracking._gather_boxes)."""
    h, w = a.shape
    s = 2 * half + 1
    count = np.empty(rows.size, np.int64)
    for i in range(rows.size):
        k = 0
        for y in range(s):
            yy = rows[i] - half + y
            yin = yy >= 0 and yy < h
            yc = min(max(yy, 0), h - 1)
            for x in range(s):
                xx = cols[i] - half + x
                raw[i, y, x] = a[yc, min(max(xx, 0), w - 1)]
                inn = yin and xx >= 0 and xx < w
                inside[i, y, x] = inn
                k += inn
        count[i] = k
        if k < 4 * half:
            inside[i] = False
    return count

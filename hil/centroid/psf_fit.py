"""Weighted least-squares fit of a pixel-integrated circular Gaussian plus a constant background,
vectorised over many windows at once (Levenberg-Marquardt), with its covariance.

The model, its weights, the stopping rules and the Cramer-Rao bound it reaches are derived in
docs/centroid.md ("Sub-pixel centroid", "Cramer-Rao bound").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erf

from hil.centroid.detect import _peak_cross

CONVERGED_PX = 2e-3
"""The fit stops when no star's position moved more than this in one step (px)."""


STEP_CHI2 = 1e-2
"""Per-star stopping (tracking mode): a star's fit stops once its step is below CONVERGED_PX and
step^T A step < STEP_CHI2 (A the normal matrix, the inverse covariance): 0.1 standard error."""


SIGMA_PRIOR_REL = 0.25
"""Relative width of the Gaussian prior on a star's PSF sigma about the frame's starting value."""


MIN_FIT_SIGMA = 0.3
"""Fits that converge to a PSF sigma below this (px) are single-pixel events, not stars."""


MAX_FIT_SIGMA = 5.0
"""Largest PSF sigma (px) the fit accepts (and largest ``psf_sigma`` allowed)."""


_SQRT2 = np.sqrt(2.0)


def _neighbour_ratio_table() -> tuple[np.ndarray, np.ndarray]:
    """(rho, sigma): median over uniform sub-pixel phases of mean4 / peak for a pixel-integrated
    Gaussian of sigma px, rising with sigma (used to start the fit's sigma)."""
    sig = np.linspace(0.3, 3.0, 55)
    ph = np.linspace(-0.5, 0.5, 21)
    t = (ph[None, :, None] + np.array([-1.5, -0.5, 0.5, 1.5])) / sig[:, None, None]
    cdf = 0.5 * erf(t / _SQRT2)
    e = np.diff(cdf, axis=2)  # pixels -1, 0, +1 for each (sigma, phase)
    g = (e[:, :, 0] + e[:, :, 2]) / e[:, :, 1]
    rho = 0.25 * (g[:, :, None] + g[:, None, :]).reshape(sig.size, -1)
    return np.median(rho, axis=1), sig


_RHO_TABLE = _neighbour_ratio_table()


def _sigma_guess(f: np.ndarray, r: np.ndarray, c: np.ndarray, bg: np.ndarray, usable: np.ndarray,
                 count: int = 15) -> float:
    """Frame PSF sigma (px) from the neighbour/peak ratio of the first ``count`` usable candidates
    (ordered brightest first; ``bg`` in the units of ``f``); 1 px when fewer than 3 are usable."""
    r, c, bg = r[usable][:count], c[usable][:count], bg[usable][:count]
    if r.size < 3:
        return 1.0
    peak, nb = _peak_cross(f, r, c, bg)
    ratio = np.sort(nb / np.maximum(peak, 1e-30))
    n = ratio.size  # the median, as np.median computes it (mean of the middle two when even)
    rho = float(ratio[n // 2] if n % 2 else (ratio[n // 2 - 1] + ratio[n // 2]) / 2.0)
    return float(np.interp(rho, *_RHO_TABLE))


@dataclass
class _Windows:
    """Fit windows of N stars: data (N, w, w) ADU, pixel coordinates, weights mask."""

    data: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    valid: np.ndarray
    sat: np.ndarray
    level: float = np.inf


def _gather(a: np.ndarray, r: np.ndarray, c: np.ndarray, h: int, saturation: float) -> _Windows:
    """Square windows of half-size h centred on pixels (r, c), clipped to the frame."""
    off = np.arange(-h, h + 1)
    ys = r[:, None] + off
    xs = c[:, None] + off
    inside = ((ys >= 0) & (ys < a.shape[0]))[:, :, None] & ((xs >= 0) & (xs < a.shape[1]))[:, None, :]
    yc = np.minimum(np.maximum(ys, 0), a.shape[0] - 1)
    xc = np.minimum(np.maximum(xs, 0), a.shape[1] - 1)
    data = a[yc[:, :, None], xc[:, None, :]].astype(np.float64)
    sat = inside & (data >= saturation)
    return _Windows(data, xs.astype(float), ys.astype(float), inside & ~sat, sat, saturation)


def _mask_neighbours(win: _Windows, own: np.ndarray, u: np.ndarray, v: np.ndarray,
                     radius: np.ndarray, frame: np.ndarray | None = None) -> None:
    """Zero the weight of the pixels of window i within ``radius[j]`` px of candidate j at
    (u[j], v[j]), for every candidate j other than the window's own, ``own[i]`` (and, if
    ``frame`` (N,) is given, of the same frame)."""
    if u.size < 2:
        return
    w = win.xs.shape[1]
    cu, cv = win.xs[:, w // 2], win.ys[:, w // 2]
    reach = w / 2 + radius[None, :]
    near = (np.abs(u[None, :] - cu[:, None]) < reach) & (np.abs(v[None, :] - cv[:, None]) < reach)
    near[np.arange(own.size), own] = False
    if frame is not None:
        near &= frame[own][:, None] == frame[None, :]
    for i, j in zip(*np.nonzero(near)):
        dx = win.xs[i][None, :] - u[j]
        dy = win.ys[i][:, None] - v[j]
        win.valid[i] &= (dx * dx + dy * dy) > radius[j] ** 2


@dataclass
class _Fit:
    """Fitted parameters (N,) and their 1-sigma uncertainties."""

    u: np.ndarray
    v: np.ndarray
    flux: np.ndarray
    bg: np.ndarray
    s: np.ndarray
    sig_u: np.ndarray
    sig_v: np.ndarray
    ok: np.ndarray


def _initial_guess(win: _Windows, bg0: np.ndarray, s0: np.ndarray):
    """Start values: 3x3 centre of gravity, summed flux above the background map (ADU), and the
    flux of a PSF of sigma s0 (px, (N,)) at least as high as the peak."""
    n, w, _ = win.data.shape
    h = w // 2
    d = np.where(win.valid | win.sat, win.data - bg0[:, None, None], 0.0)
    core = np.maximum(d[:, h - 1:h + 2, h - 1:h + 2], 0.0)
    tot = core.sum(axis=(1, 2))
    tot = np.where(tot > 0, tot, 1.0)
    off = np.array([-1.0, 0.0, 1.0])
    du = (core.sum(axis=1) @ off) / tot
    dv = (core.sum(axis=2) @ off) / tot
    u0 = win.xs[:, h] + du
    v0 = win.ys[:, h] + dv
    f0 = np.maximum(d.sum(axis=(1, 2)), np.maximum(core.max(axis=(1, 2)), 1.0) * 2 * np.pi * s0 * s0)
    return u0, v0, f0


def _saturated_start(win: _Windows, bg0: np.ndarray, core_r: np.ndarray, s0: np.ndarray):
    """Flux and sigma to start the fit of saturated stars, from the ring just outside the core.

    ln(d) = ln(P) - rho^2 / (2 s^2) for the background-subtracted values d at distance rho from
    the window centre, R + 0.5 <= rho <= R + 3.5 (R the core radius): a weighted straight-line
    fit in rho^2 per star gives s and P, and F = 2 pi s^2 P.
    """
    h = win.xs.shape[1] // 2
    off = np.arange(-h, h + 1, dtype=float)
    rho2 = off[:, None] ** 2 + off[None, :] ** 2
    d = win.data - bg0[:, None, None]
    ring = (win.valid & (d > 0) & (rho2 >= (core_r[:, None, None] + 0.5) ** 2)
            & (rho2 <= (core_r[:, None, None] + 3.5) ** 2))
    wts = np.where(ring, d, 0.0)  # weight ~ signal: the brighter pixels are the better measured
    y = np.log(np.where(ring, d, 1.0))
    sw = wts.sum(axis=(1, 2))
    good = sw > 0
    sw = np.where(good, sw, 1.0)
    mx = (wts * rho2).sum(axis=(1, 2)) / sw
    my = (wts * y).sum(axis=(1, 2)) / sw
    sxx = (wts * (rho2 - mx[:, None, None]) ** 2).sum(axis=(1, 2))
    sxy = (wts * (rho2 - mx[:, None, None]) * (y - my[:, None, None])).sum(axis=(1, 2))
    slope = np.where(sxx > 0, sxy / np.where(sxx > 0, sxx, 1.0), -1.0)
    s = np.where(good & (slope < 0), np.sqrt(-0.5 / np.minimum(slope, -1e-6)), s0)
    s = np.minimum(np.maximum(s, 0.3), MAX_FIT_SIGMA)
    peak = np.exp(my - slope * mx)
    fallback = 2 * np.pi * s0 * s0 * np.maximum(win.level - bg0, 1.0)
    return np.where(good & (slope < 0), 2 * np.pi * s * s * peak, fallback), s


def _fit_psf(win: _Windows, bg0: np.ndarray, noise: np.ndarray, *, s0, fit_sigma: bool,
             gain: float | None, iterations: int = 12, start=None, per_star: bool = False,
             group: np.ndarray | None = None) -> _Fit:
    """Weighted least-squares fit of the pixel-integrated Gaussian to every window at once.

    Parameters per star: u, v (px), F (ADU), B (ADU/pixel) and, if ``fit_sigma``, s (px, with a
    Gaussian prior of width SIGMA_PRIOR_REL * s0 about s0). s0: PSF sigma (px), one value or one
    per star. Weights 1 / (noise^2 + star / gain) are re-computed from the model at every step.
    Levenberg-Marquardt: a step that raises a star's chi^2 is taken back and retried with more
    damping. ``start``: optional (F, s, use) arrays; stars with ``use`` start from that F and s
    (saturated stars) and have no prior on s. Stopping, at most ``iterations`` steps:
    ``per_star`` False: all stars together, once every step just taken (and accepted) moved no
    star by more than CONVERGED_PX (with ``group`` (N,) labels: the stars of each group together,
    as if fitted alone). ``per_star`` True: each star on its own, once a step from an
    accepted point is below CONVERGED_PX; that step is taken without another evaluation (its
    covariance is the one of the point it started from), and the star's result does not depend
    on the other windows of the batch.
    """
    n, w, _ = win.data.shape
    npar = 5 if fit_sigma else 4
    s0 = np.broadcast_to(np.asarray(s0, dtype=np.float64), (n,))
    par = np.empty((n, npar))
    par[:, 0], par[:, 1], par[:, 2] = _initial_guess(win, bg0, s0)
    par[:, 3] = bg0
    if fit_sigma:
        par[:, 4] = s0
    use = np.zeros(n, dtype=bool) if start is None else start[2]
    if use.any():
        par[use, 2] = start[0][use]
        if fit_sigma:
            par[use, 4] = start[1][use]
    model = _Model(win, noise, s0, fit_sigma, gain, prior=~use)
    ok = model.valid.sum(axis=1) >= npar + 3
    if per_star:
        best, best_m, step = _iterate_per_star(model, par, ok, iterations)
    else:
        best, best_m, step = _iterate_joint(model, par, ok, iterations, group)
    ok &= np.abs(step[:, :2]).max(axis=1) < 50 * CONVERGED_PX  # converged, or nearly
    return _covariance(best_m[:, :npar, :npar], ok, best[:, 0], best[:, 1], best[:, 2],
                       best[:, 3], best[:, 4] if fit_sigma else s0.copy())


def _kernels():
    """The compiled kernels (hil.centroid.kernels), imported at the first fit: importing
    hil.centroid does not import numba."""
    from hil.centroid import kernels

    return kernels


def _iterate_joint(model: "_Model", par: np.ndarray, ok: np.ndarray, iterations: int,
                   group: np.ndarray | None = None):
    """Levenberg-Marquardt iterations until every star's last step was accepted and below
    CONVERGED_PX: all stars together, or with ``group`` (N,) labels each group on its own (a
    group's result is the one of fitting its windows alone). Returns the best parameters
    (N, P), their normal matrices (N, P + 1, P + 1) and the last steps (N, P) (compiled:
    :func:`hil.centroid.kernels.iterate_joint`)."""
    n, npar = par.shape
    labels = np.zeros(n, np.int64) if group is None else np.asarray(group)
    order = None if np.all(labels[1:] >= labels[:-1]) else np.argsort(labels, kind="stable")
    if order is not None:  # the kernel takes each group's stars in one run
        labels, par, ok = labels[order], par[order], ok[order]
    starts = np.concatenate([[0], np.flatnonzero(np.diff(labels)) + 1, [n]]).astype(np.int64)
    best, best_m, step = np.empty((n, npar)), np.empty((n, npar + 1, npar + 1)), np.empty((n, npar))
    _kernels().iterate_joint(model.arrays(order), model.fit_sigma, model.gain_value,
                          np.ascontiguousarray(par), np.ascontiguousarray(ok), starts,
                          int(iterations), float(CONVERGED_PX), float(MAX_FIT_SIGMA), best, best_m,
                          step)
    if order is None:
        return best, best_m, step
    inv = np.empty(n, np.int64)
    inv[order] = np.arange(n)
    return best[inv], best_m[inv], step[inv]


def _iterate_per_star(model: "_Model", par: np.ndarray, ok: np.ndarray, iterations: int):
    """Levenberg-Marquardt iterations, each star stopping on its own (see :func:`_fit_psf`).
    Returns as :func:`_iterate_joint` (compiled: :func:`hil.centroid.kernels.iterate_per_star`)."""
    n, npar = par.shape
    best, best_m, step = np.empty((n, npar)), np.empty((n, npar + 1, npar + 1)), np.empty((n, npar))
    _kernels().iterate_per_star(model.arrays(), model.fit_sigma, model.gain_value,
                             np.ascontiguousarray(par), np.ascontiguousarray(ok), int(iterations),
                             float(CONVERGED_PX), float(STEP_CHI2), float(MAX_FIT_SIGMA), best,
                             best_m, step)
    return best, best_m, step


class _Model:
    """Weighted residuals of the pixel-integrated Gaussian on a set of windows."""

    def __init__(self, win: _Windows, noise: np.ndarray, s0: np.ndarray, fit_sigma: bool, gain,
                 prior: np.ndarray):
        """s0: (N,) PSF sigma (px), fixed or the centre of the prior; prior: (N,) use the prior."""
        n, w, _ = win.data.shape
        self.w, self.fit_sigma, self.gain = w, fit_sigma, gain
        self.npar = npar = 5 if fit_sigma else 4
        self.valid = win.valid.reshape(n, -1)
        self.y = win.data.reshape(n, -1)
        first = np.stack([win.xs[:, 0], win.ys[:, 0]])  # first column, first row (px)
        self.edges = (first - 0.5)[:, :, None] + np.arange(w + 1)  # (2, N, w + 1) pixel edges
        self.validf = self.valid.astype(np.float64)
        self.noise2 = noise ** 2
        self.wt = self.validf / self.noise2[:, None]
        self.s0 = np.ascontiguousarray(s0, dtype=np.float64)
        self.prior_w = np.where(prior, 1.0 / (SIGMA_PRIOR_REL * s0) ** 2, 0.0)

    @property
    def gain_value(self) -> float:
        """The gain (e-/ADU) for the kernels, 0.0 for none."""
        return float(self.gain) if self.gain else 0.0

    def arrays(self, order: np.ndarray | None = None) -> tuple:
        """The per-window arrays the kernels take (hil.centroid.kernels._normal_matrix), in the
        windows' order or in ``order``."""
        arrs = (self.edges[0], self.edges[1], self.y, self.validf, self.noise2, self.wt, self.s0,
                self.prior_w, self.s0)
        if order is not None:
            arrs = tuple(a[order] for a in arrs)
        return tuple(np.ascontiguousarray(a, dtype=np.float64) for a in arrs)


def _covariance(a_mat, ok, u, v, flux, bg, s) -> _Fit:
    """_Fit with 1-sigma errors from the inverse normal matrix (inf where it is singular)."""
    n, npar, _ = a_mat.shape
    good = ok & np.all(np.isfinite(a_mat), axis=(1, 2)) & (np.linalg.det(a_mat) > 0)
    cov = np.full((n, npar, npar), np.inf)
    if good.any():
        cov[good] = np.linalg.inv(a_mat[good])
    diag = np.einsum("npp->np", cov)
    diag = np.where(diag > 0, diag, np.inf)
    good &= np.isfinite(u) & np.isfinite(v) & np.isfinite(diag[:, 0]) & np.isfinite(diag[:, 1])
    return _Fit(u, v, flux, bg, s, np.sqrt(diag[:, 0]), np.sqrt(diag[:, 1]), good)

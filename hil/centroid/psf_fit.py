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
from hil.centroid.kernels import normal_matrices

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


def _trial(best: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Parameters best + step, with the flux kept above 0.1 of its value and sigma (if fitted)
    within 0.7-1.3 of its value and in [0.25, MAX_FIT_SIGMA] px."""
    trial = best + step
    trial[:, 2] = np.maximum(trial[:, 2], 0.1 * best[:, 2])
    if best.shape[1] == 5:
        trial[:, 4] = np.minimum(np.maximum(trial[:, 4], np.maximum(0.7 * best[:, 4], 0.25)),
                                 np.minimum(1.3 * best[:, 4], MAX_FIT_SIGMA))
    return trial


def _iterate_joint(model: "_Model", par: np.ndarray, ok: np.ndarray, iterations: int,
                   group: np.ndarray | None = None):
    """Levenberg-Marquardt iterations until every star's last step was accepted and below
    CONVERGED_PX: all stars together, or with ``group`` (N,) labels each group on its own (a
    group's result is the one of fitting its windows alone). Stars of stopped groups leave the
    compact working arrays. Returns the best parameters (N, P), their normal matrices
    (N, P + 1, P + 1) and the last steps (N, P)."""
    n, npar = par.shape
    group = np.zeros(n, np.int64) if group is None else group
    best, best_m, step = np.empty_like(par), np.empty((n, npar + 1, npar + 1)), np.zeros((n, npar))
    idx, act, okk, grp = np.arange(n), model, ok, group
    lam = np.full(n, 1e-4)
    b, bm = par.copy(), model.normal_matrix(par)
    st, st_uv = np.zeros((n, npar)), np.zeros(n)
    p = par
    for it in range(iterations):
        if it:
            better, b, bm, lam = _evaluate(act, p, b, bm, lam)
            moving = ~(better & (st_uv < CONVERGED_PX)) & okk  # a NaN step keeps moving
            if not moving.any():
                break
            stop = np.bincount(grp, weights=moving, minlength=int(grp.max()) + 1)[grp] == 0
            if stop.any():
                best[idx[stop]], best_m[idx[stop]], step[idx[stop]] = b[stop], bm[stop], st[stop]
                keep = np.nonzero(~stop)[0]
                idx, act = idx[keep], act.subset(keep)
                b, bm, lam, okk, grp = b[keep], bm[keep], lam[keep], okk[keep], grp[keep]
        st, st_uv = _lm_step(bm, lam, okk)
        p = _trial(b, st)
    best[idx], best_m[idx], step[idx] = b, bm, st
    return best, best_m, step


def _evaluate(model: "_Model", p: np.ndarray, b: np.ndarray, bm: np.ndarray, lam: np.ndarray):
    """Levenberg-Marquardt acceptance of the trial parameters ``p`` (K, P) against the best
    ``b`` so far and its normal matrices ``bm``: a trial that does not raise chi^2 becomes the
    best and the damping ``lam`` falls (x0.3, >= 1e-7), else it rises x10. Returns (accepted
    (K,), best, its normal matrices, damping)."""
    npar = p.shape[1]
    m = model.normal_matrix(p)
    better = m[:, npar, npar] <= bm[:, npar, npar] * (1 + 1e-12)
    if better.all():
        return better, p, m, np.maximum(lam * 0.3, 1e-7)
    return (better, np.where(better[:, None], p, b), np.where(better[:, None, None], m, bm),
            np.where(better, np.maximum(lam * 0.3, 1e-7), lam * 10.0))


def _iterate_per_star(model: "_Model", par: np.ndarray, ok: np.ndarray, iterations: int):
    """Levenberg-Marquardt iterations, each star stopping on its own (see :func:`_fit_psf`);
    the stars still iterating are kept in compact arrays. Returns as :func:`_iterate_joint`."""
    n, npar = par.shape
    best, step = par.copy(), np.zeros((n, npar))
    best_m = np.zeros((n, npar + 1, npar + 1))
    idx = np.nonzero(ok)[0]
    if idx.size == 0:
        return best, model.normal_matrix(par), step
    act = model if idx.size == n else model.subset(idx)
    p = par[idx]
    b, bm = p, act.normal_matrix(p)
    lam = np.full(idx.size, 1e-4)
    accepted = np.ones(idx.size, dtype=bool)
    for it in range(iterations):
        if it:
            accepted, b, bm, lam = _evaluate(act, p, b, bm, lam)
        st, st_uv = _lm_step(bm, lam)
        p = _trial(b, st)
        last = accepted & _small_step(st, st_uv, bm)
        if it == iterations - 1:  # out of steps: the best point, unless the step was small
            p = np.where(last[:, None], p, b)
            last[:] = True
        if last.any():
            done = idx[last]
            best[done], best_m[done], step[done] = p[last], bm[last], st[last]
            keep = np.nonzero(~last)[0]
            if keep.size == 0:
                break
            idx, act = idx[keep], act.subset(keep)
            p, b, bm, lam, accepted = p[keep], b[keep], bm[keep], lam[keep], accepted[keep]
    return best, best_m, step


def _small_step(step: np.ndarray, step_uv: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(K,) True where a step (K, P), whose (u, v) part has the largest component ``step_uv``
    (K,), moves (u, v) by less than CONVERGED_PX and is small against
    the star's own uncertainties: step^T A step < STEP_CHI2 (A the normal matrix, the inverse
    covariance, in ``m`` as from :meth:`_Model.normal_matrix`), i.e. below sqrt(STEP_CHI2)
    standard errors along any direction of the parameters (u, v, F, B[, s])."""
    npar = step.shape[1]
    size = np.einsum("np,npq,nq->n", step, m[:, :npar, :npar], step)
    return (step_uv < CONVERGED_PX) & (size < STEP_CHI2)


def _lm_step(m: np.ndarray, lam: np.ndarray, ok: np.ndarray | None = None) -> np.ndarray:
    """Levenberg-Marquardt steps (K, P) from the normal matrices of :meth:`_Model.normal_matrix`
    (K, P + 1, P + 1) and damping factors (K,): (A + lam diag(A)) step = g, zero where not
    ``ok`` (default: all ok); the (u, v) part is scaled down to at most 1 px. Returns the steps
    and the largest |component| of their (u, v) parts (K,)."""
    npar = m.shape[1] - 1
    a_reg = m[:, :npar, :npar].copy()
    diag = a_reg.reshape(a_reg.shape[0], -1)[:, ::npar + 1]
    diag += lam[:, None] * diag + 1e-300
    g = m[:, :npar, npar:]
    if ok is not None and not ok.all():
        a_reg[~ok] = np.eye(npar)
        g = np.where(ok[:, None, None], g, 0.0)
    step = np.linalg.solve(a_reg, g)[:, :, 0]
    uv = np.abs(step[:, :2]).max(axis=1)
    big = ~(uv <= 1.0)  # NaN included, as np.maximum(NaN, 1) would
    if big.any():  # max |x / d| = max |x| / d (division is monotonic): no second pass
        den = np.maximum(uv, 1.0)
        step[:, :2] /= den[:, None]
        uv = uv / den
    return step, uv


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

    def subset(self, idx: np.ndarray) -> "_Model":
        """The model of windows ``idx`` only."""
        sub = object.__new__(_Model)
        sub.w, sub.fit_sigma, sub.gain, sub.npar = self.w, self.fit_sigma, self.gain, self.npar
        for name in ("valid", "y", "validf", "noise2", "wt", "s0", "prior_w"):
            setattr(sub, name, getattr(self, name)[idx])
        sub.edges = self.edges[:, idx]
        return sub

    def normal_matrix(self, par: np.ndarray) -> np.ndarray:
        """[[J^T W J, J^T W r], [r^T W J, chi^2]] (N, P + 1, P + 1) at parameters ``par``
        (N, P), the prior on s included: the normal matrix A is ``[:, :P, :P]``, the gradient
        g ``[:, :P, P]``, chi^2 ``[:, P, P]`` (compiled: :func:`hil.centroid.kernels.normal_matrices`)."""
        k, npar = par.shape[0], self.npar
        out = np.empty((k, npar + 1, npar + 1))
        normal_matrices(self.edges[0], self.edges[1], self.y, self.validf, self.noise2, self.wt,
                        np.ascontiguousarray(par), self.s0, self.fit_sigma,
                        float(self.gain) if self.gain else 0.0, self.prior_w, self.s0, out)
        return out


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

"""Least squares of all frames at once (docs/calibration-method.md, step 4).

:func:`solve_lsq` (``scipy.optimize.least_squares``, trf, sparse Jacobian, LSMR steps),
:func:`covariance` (``s^2 (J^T J)^-1``), the per-camera :class:`NoiseModel`
``sigma^2 = (a s)^2 + c^2`` and its maximum-likelihood estimate (:func:`estimate_noise`), and
:func:`robust_fit`: robust fit, noise, outlier flags, final fit on the inliers. Residuals in
pixels.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from calibration.model import CalibrationModel, StarObs
from calibration.options import CalibrationError, FitOptions


@dataclass
class NoiseModel:
    """Per camera 1-sigma of a centroid per axis: ``sigma^2 = (a s)^2 + c^2`` (px), s the
    centroider's own sigma; estimated from the residuals (docs/calibration-method.md, step 4)."""

    a: np.ndarray
    c: np.ndarray

    def sigma(self, obs: StarObs) -> np.ndarray:
        cam = np.asarray(obs.camera)
        return np.sqrt((self.a[cam] * obs.sigma_px) ** 2 + self.c[cam] ** 2)

    @classmethod
    def initial(cls, n_cameras: int) -> "NoiseModel":
        """A start before any residual is known: twice the centroider's sigma plus 0.05 px (its
        sigma leaves out the star's own shot noise when the gain is unknown)."""
        return cls(np.full(n_cameras, 2.0), np.full(n_cameras, 0.05))


def estimate_noise(obs: StarObs, du: np.ndarray, dv: np.ndarray, mask: np.ndarray, n_cameras: int,
                   dof_factor: float) -> NoiseModel:
    """Maximum likelihood of (a, c) per camera from the residuals (px) of the stars in ``mask``
    (2-D Gaussian: -ln L = sum ln sigma_k^2 + |d_k|^2 / (2 sigma_k^2)), variance times
    ``dof_factor`` = n / (n - p) for the fitted parameters."""
    a = np.ones(n_cameras)
    c = np.full(n_cameras, 0.05)
    cam = np.asarray(obs.camera)
    d2 = du ** 2 + dv ** 2
    for i in range(n_cameras):
        sel = mask & (cam == i)
        if sel.sum() < 5:
            continue
        s2 = obs.sigma_px[sel] ** 2
        r2 = d2[sel]

        def nll(t, s2=s2, r2=r2):
            var = np.exp(2 * t[0]) * s2 + np.exp(2 * t[1])
            return float(np.sum(np.log(var) + r2 / (2.0 * var)))

        from scipy.optimize import minimize  # here, as least_squares below: a field run imports this module, never fits

        start = np.log([max(math.sqrt(np.mean(r2) / 2.0 / max(np.mean(s2), 1e-12)), 1e-3), 0.02])
        best = minimize(nll, start, method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-9, "maxiter": 2000})
        a[i], c[i] = np.exp(best.x) * math.sqrt(dof_factor)
    return NoiseModel(a, c)


@dataclass
class FitState:
    """One least-squares solution: model, parameters, stars, weights and quality."""

    model: CalibrationModel
    x: np.ndarray
    obs: StarObs
    sigma: np.ndarray
    chi2: float
    nfev: int
    cost_s: float
    jac: object = None

    @property
    def n_res(self) -> int:
        return 2 * len(self.obs)

    @property
    def dof(self) -> int:
        return self.n_res - self.model.n_params


#: LSMR settings inside each trust-region step: the principal point and the mount, k1 and k2
#: are correlated to 0.97-0.99 in a 4.5 deg field, and with LSMR's default tolerances (1e-6)
#: the steps are so inexact that the fit stalls (measured: no convergence in 300 evaluations
#: against 33 with 1e-10); the iteration cap keeps a step from running to min(m, n)
#: iterations when 1e-10 cannot be reached (measured: 15 s instead of 1.5 s per fit).
_LSMR_OPTIONS = {"atol": 1e-10, "btol": 1e-10, "maxiter": 200}


def solve_lsq(model: CalibrationModel, obs: StarObs, sigma: np.ndarray, x0: np.ndarray, *, loss: str = "linear",
              f_scale: float = 1.0, max_nfev: int = 200, tol: float = 1e-12) -> FitState:
    """Minimise the normalised residuals of :meth:`CalibrationModel.residuals` with
    ``scipy.optimize.least_squares`` (trf, finite differences over the sparse Jacobian
    structure, LSMR trust-region steps). ``tol``: its ftol and xtol (1e-12 for a final fit,
    looser for a robust fit that only starts the next one)."""
    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    res = least_squares(model.residuals, x0, jac_sparsity=model.sparsity(obs), method="trf", loss=loss,
                        f_scale=f_scale, x_scale="jac", tr_solver="lsmr", xtol=tol, ftol=tol, gtol=1e-10,
                        tr_options=_LSMR_OPTIONS, max_nfev=max_nfev, args=(obs, sigma))
    r = model.residuals(res.x, obs, sigma)
    return FitState(model, res.x, obs, sigma, float(r @ r), int(res.nfev), time.perf_counter() - t0, res.jac)


def covariance(state: FitState) -> np.ndarray:
    """Covariance of x: ``s^2 (J^T J)^-1``, J the whitened Jacobian at the solution and
    ``s^2 = chi^2 / (n - p)`` (1 when the noise model is right). Raises CalibrationError if
    some parameter is not determined by the data."""
    jac = state.jac
    jtj = (jac.T @ jac).toarray() if hasattr(jac, "toarray") else jac.T @ jac
    d = np.sqrt(np.diag(jtj))
    if np.any(d == 0):
        bad = [state.model.names[k] for k in np.nonzero(d == 0)[0][:5]]
        raise CalibrationError(f"parameters {bad} have no stars to determine them")
    scaled = jtj / np.outer(d, d)
    w, v = np.linalg.eigh(scaled)
    if w[0] < 1e-13 * w[-1]:
        worst = np.argsort(-np.abs(v[:, 0]))[:4]
        raise CalibrationError("the data do not determine the parameters "
                               f"{[state.model.names[k] for k in worst]} (near-singular normal matrix)")
    inv = (v / w) @ v.T
    s2 = state.chi2 / max(state.dof, 1)
    return s2 * inv / np.outer(d, d)


def robust_fit(model: CalibrationModel, obs: StarObs, x0: np.ndarray, options: FitOptions,
               noise: NoiseModel | None = None, refine: bool = True) -> tuple[FitState, NoiseModel, np.ndarray]:
    """Robust fit, noise estimation, outlier flags and the final least squares on the inliers
    (docs/calibration-method.md, step 4). Returns (final state on the inliers, noise model, inlier mask
    over ``obs``). With ``refine`` False only the robust fit and one noise estimate are made
    (a start for a later fit)."""
    noise = noise or NoiseModel.initial(model.n_cameras)
    state = solve_lsq(model, obs, noise.sigma(obs), x0, loss=options.robust_loss, f_scale=options.robust_scale,
                      max_nfev=options.max_nfev, tol=1e-8)
    inlier = None
    for _ in range(3):
        du, dv = pixel_residuals(state.model, state.x, obs)
        n_in = len(obs) if inlier is None else int(inlier.sum())
        dof_factor = 2 * n_in / max(2 * n_in - model.n_params, 1)
        # the noise from the stars within 5 robust sigma of the current model
        z = np.hypot(du, dv) / noise.sigma(obs)
        base = z < max(options.outlier_sigma, 5.0) * max(np.median(z) / 1.1774, 1.0)
        new_noise = estimate_noise(obs, du, dv, base, model.n_cameras, dof_factor)
        if not refine:
            return state, new_noise, base
        new = np.hypot(du, dv) / new_noise.sigma(obs) <= options.outlier_sigma
        if new.sum() < model.n_params:
            raise CalibrationError(f"only {int(new.sum())} stars agree with the model; the fit has "
                                   f"{model.n_params} parameters")
        steady = (inlier is not None and np.array_equal(new, inlier)
                  and np.all(np.abs(new_noise.sigma(obs) / noise.sigma(obs) - 1.0) < 0.02))
        noise, inlier = new_noise, new
        if steady:
            break  # same inliers, weights within 2 %: the last fit stands
        sub = obs.subset(inlier)
        state = solve_lsq(model, sub, noise.sigma(sub), state.x, max_nfev=options.max_nfev)
    return state, noise, inlier


def pixel_residuals(model: CalibrationModel, x: np.ndarray, obs: StarObs) -> tuple[np.ndarray, np.ndarray]:
    """(du, dv) px: predicted minus measured centroid of every star, unweighted."""
    u, v = model.predict(x, obs)
    return u - obs.u, v - obs.v

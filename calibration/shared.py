"""The reported parameters of a fit and their covariance (docs/calibration-method.md, step 6).

:func:`final_vector` is the reported vector: per camera :data:`~calibration.model.CAMERA_PARAMS`,
then :data:`SHARED_PARAMS` (arcsec, the turntable zero in deg), as functions of the fitted
parameters through :func:`~calibration.gauge.gauge_solution`. :func:`final_covariance` carries
the fit's covariance to it by the delta method, plus the readings' own noise.
"""

from __future__ import annotations

import math

import numpy as np

from calibration.gauge import GaugeInputs, gauge_solution, wrap_deg
from calibration.model import CAMERA_PARAMS, CalibrationModel, camera_vector
from hil.units import ARCSEC


SHARED_PARAMS = ("bias_rho_arcsec", "bias_tau_arcsec", "turntable_zero_deg", "plumb_east_arcsec",
                 "plumb_north_arcsec", "axis_tilt_east_arcsec", "axis_tilt_north_arcsec")


def final_vector(model: CalibrationModel, x: np.ndarray, gi: GaugeInputs, eps_a0_deg: float = 0.0) -> np.ndarray:
    """The reported parameters as one vector: per camera :data:`CAMERA_PARAMS`, then
    :data:`SHARED_PARAMS` (arcsec, deg)."""
    g = gauge_solution(model.mounts(x), model.attitudes(x), gi, eps_a0_deg, model.intrinsics(x), model.nominal)
    cams = model.cameras(x, g["mounts"])
    out = [camera_vector(c) for c in cams]
    shared = np.array([g["bias"][0] / ARCSEC, g["bias"][1] / ARCSEC, g["a0_deg"],
                       g["delta"][0] / ARCSEC, g["delta"][1] / ARCSEC,
                       g["axis_enu"][0] / ARCSEC, g["axis_enu"][1] / ARCSEC])
    return np.concatenate(out + [shared])


def final_names(model: CalibrationModel) -> list[str]:
    """Names of the entries of :func:`final_vector`: ``CAMERA.PARAM``, then :data:`SHARED_PARAMS`."""
    return [f"{c.name}.{p}" for c in model.nominal for p in CAMERA_PARAMS] + list(SHARED_PARAMS)


def final_covariance(model: CalibrationModel, x: np.ndarray, cov_x: np.ndarray, gi: GaugeInputs):
    """(values, covariance) of :func:`final_vector` by the delta method: a numerical Jacobian
    with respect to x (forward differences) times cov_x, plus the readings' noise: the inclinometer fit's
    covariance for the biases and plumb offset, the position scatter of the turntable zero."""
    h0 = final_vector(model, x, gi)
    n = h0.size
    jac = np.zeros((n, x.size))
    c = model.n_cameras
    npc = len(CAMERA_PARAMS)
    a0_row = c * npc + 2
    # the intrinsics enter the "cameras" gauge (centre rays) as well as themselves
    steps = np.full(x.size, 1e-3)  # arcsec for mounts and attitudes
    for col, par in zip(model._intr_cols, model._intr_par):
        steps[col] = 1e-4 if par < 3 else 1e-7  # px for f, cu, cv; pure numbers for k, p
    for k in range(x.size):
        # forward differences: the map is smooth and the steps tiny against its curvature
        # (relative error ~1e-6 of the derivative), at half the cost of central ones
        h = steps[k]
        xp = x.copy()
        xp[k] += h
        d = final_vector(model, xp, gi) - h0
        d[a0_row] = wrap_deg(d[a0_row])  # turntable zero, deg
        jac[:, k] = d / h
    jac[~np.isfinite(jac)] = 0.0
    cov = jac @ cov_x @ jac.T
    g = gauge_solution(model.mounts(x), model.attitudes(x), gi, 0.0, model.intrinsics(x), model.nominal)
    cov_bd = g["cov_bias_delta"] / ARCSEC ** 2
    if gi.fix_bias:
        cov_bd[:2, :] = cov_bd[:, :2] = 0.0  # the bias is held, not measured
    idx = np.array([a0_row - 2, a0_row - 1, a0_row + 1, a0_row + 2])
    cov[np.ix_(idx, idx)] += cov_bd
    # the axis tilt is reported against the corrected plumb line: it carries delta's noise too
    idx_axis = np.array([a0_row + 3, a0_row + 4])
    cov[np.ix_(idx_axis, idx_axis)] += cov_bd[2:, 2:]
    sig_a0 = g["a0_sigma_deg"]
    if math.isfinite(sig_a0) and sig_a0 > 0:
        e = 1e-4  # deg
        d = final_vector(model, x, gi, e) - final_vector(model, x, gi, -e)
        d[a0_row] = wrap_deg(d[a0_row])
        d = np.where(np.isfinite(d), d, 0.0) / (2 * e)
        cov += np.outer(d, d) * sig_a0 ** 2
    if not math.isfinite(h0[a0_row]):
        cov[a0_row, :] = cov[:, a0_row] = 0.0
        cov[a0_row, a0_row] = math.nan
    return h0, cov, g

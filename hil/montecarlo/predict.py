"""Predictions the Monte Carlo engine is checked against: first-order theory and closed forms.

**Linearised chain** (:func:`linear_chunk`, :func:`linear_run`). Every error source moves each
observed unit vector ``b_i`` (level frame) by a small tangent vector ``db_i``; to first order the
Wahba solution with equal weights turns by (Markley & Mortari 2000; hil.wahba.attitude_covariance)::

    dtheta = -H^-1 sum_i b_i x db_i,    H = sum_i (I - b_i b_i^T),    A_est = exp(-[dtheta x]) A_true

with, per source: centroid ``db = (du e_u + dv e_v) / f_px`` (e_u, e_v the image axes); calibration
``db = r (cos psi e1 + sin psi e2)`` per star, or ``r (k x b)`` for a rigid offset of a field about
``k``; tilt ``db = G b`` with ``R_B^a = I + G`` (eq. 4), which gives ``dtheta = (-d_tau, d_rho, 0)``;
refraction ``db = eps u`` along the vertical (``eps`` the residual of the simulated atmosphere minus
the solver's correction, taken at the elevation the other errors give the star: a tilt error of
``d`` changes the correction by ``-dR/dh d``, 5.6e-4 d at 45 deg). Polar motion and the deflection data enter exactly as in the engine
(the truth attitude and eq. 11-12). It uses the engine's own random streams, so the same seed
gives the same truth and the same error draws: engine and theory then differ only by second-order
terms (~1e-5 relative), trial by trial.

**Closed forms** (:func:`quest_expectation`, :func:`tilt_expectation`): expected position and
azimuth errors from the QUEST covariance ``P = sigma^2 H^-1`` (isotropic per-star noise) and from
the tilt distribution alone. With ``d_N, d_E`` the north and east displacement of the plumb line
(``(d_N, d_E) = Rot(A) (dtheta_x, dtheta_y)``, the azimuth error is

    dA = -dtheta_z + d_E tan(phi)

(the rotation of X_a about the vertical, and the meridian convergence of a plumb line displaced
east by d_E; eq. 12 is the same relation for the deflection), and the position error is the norm of
``((M + h) d_N, (N + h) d_E)`` (WGS-84 meridian and prime-vertical radii): 30.87 m per arcsec on
average (1852 m / 60).
"""

from __future__ import annotations

import numpy as np
from scipy.special import ellipe

from hil.frames import perpendicular_basis, small_rotation
from hil.montecarlo import atmosphere, geometry as geo
from hil.montecarlo.engine import (MonteCarloError, Scenario, Trials, deflection_data_error, draw_tilt, finish,
                                   observe, star_slots, streams)
from hil.montecarlo.runner import chunk_seeds, chunk_sizes
from hil.units import ARCSEC, DEG
from hil.wahba import attitude_covariance

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def radii_m(lat: np.ndarray, height_m: float):
    """(M + h, N + h): WGS-84 meridian and prime-vertical radii of curvature plus height, metres."""
    w = 1.0 - WGS84_E2 * np.sin(lat) ** 2
    return WGS84_A * (1.0 - WGS84_E2) / w ** 1.5 + height_m, WGS84_A / np.sqrt(w) + height_m


def _sum_by(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum rows of ``values`` (K, ...) into ``n`` bins by ``index`` (K,)."""
    flat = values.reshape(values.shape[0], -1)
    out = np.stack([np.bincount(index, flat[:, j], minlength=n) for j in range(flat.shape[1])], -1)
    return out.reshape((n,) + values.shape[1:])


def information(b: np.ndarray, fix: np.ndarray, n_fix: int) -> np.ndarray:
    """``H = sum_i (I - b_i b_i^T)`` per fix (Q,3,3) for unit vectors b (K,3) of fix ``fix``."""
    return _sum_by(fix, np.eye(3) - b[:, :, None] * b[:, None, :], n_fix)


def _image_axes(scn: Scenario, obs) -> tuple:
    """Image u and v axes (level frame, tilt 0 so body = level) of each star's camera (K,3)."""
    r = np.array([k.body_to_optical for k in scn.device.cameras])
    return r[obs.cam, 0, :], r[obs.cam, 1, :]


def _perturbations(scn: Scenario, rngs: dict, obs) -> np.ndarray:
    """First-order tangent displacements db (K,3) of each star from centroid, calibration,
    tilt and refraction errors, drawn from the engine's streams in the engine's order."""
    b = obs.v_level
    db = np.zeros_like(b)
    q_n, n = obs.n_fix, obs.n
    if scn.on("centroid.noise"):
        duv = scn.budget.centroid_noise_px(rngs["centroid"], b.shape[0])
        eu, ev = _image_axes(scn, obs)
        f = np.array([k.f_px for k in scn.device.cameras])[obs.cam]
        # d unit(x, y, 1) = (I - b b^T) (dx e_u + dy e_v) / |(x, y, 1)|, |(x, y, 1)| = 1 / (b . boresight)
        shift = (duv[:, :1] * eu + duv[:, 1:] * ev) / f[:, None]
        cos_off = np.sum(b * np.cross(eu, ev), axis=1)
        db += (shift - b * np.sum(b * shift, axis=1, keepdims=True)) * cos_off[:, None]
    if scn.on("calibration.angle"):
        db += _calibration_displacement(scn, rngs["calibration"], obs)
    tilt, bias = draw_tilt(scn, rngs["tilt"], rngs["bias"], n, q_n, obs.trial_of)
    t = tilt[obs.fix] * DEG
    g = np.zeros((b.shape[0], 3, 3))
    g[:, 0, 2], g[:, 1, 2], g[:, 2, 0], g[:, 2, 1] = -t[:, 0], -t[:, 1], t[:, 0], t[:, 1]
    db += np.einsum("kij,kj->ki", g, b)
    db += _refraction_displacement(scn, rngs["met"], obs, db, g)
    return db, bias


def _calibration_displacement(scn: Scenario, rng, obs) -> np.ndarray:
    """Items 7-8 to first order, per star or per camera (the engine's reading and draws)."""
    b = obs.v_level
    if scn.readings.calibration == "star":
        radius, psi = scn.budget.calibration_error(rng, b.shape[0])
        e1, e2 = perpendicular_basis(b)
        return (radius * ARCSEC)[:, None] * (np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2)
    n_cam = obs.bore_body.shape[0]
    radius, psi = scn.budget.calibration_error(rng, obs.n_fix * n_cam)
    bb = np.tile(obs.bore_body, (obs.n_fix, 1))
    e1, e2 = perpendicular_basis(bb)
    axis = np.cross(bb, np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2)
    idx = obs.fix * n_cam + obs.cam
    return (radius[idx] * ARCSEC)[:, None] * np.cross(axis[idx], b)


def _up_tangent(v: np.ndarray) -> np.ndarray:
    """Unit tangent towards the zenith along the vertical circle of level-frame vectors v (K,3)."""
    horiz = np.hypot(v[:, 0], v[:, 1])
    return np.stack([-v[:, 2] * v[:, 0] / horiz, -v[:, 2] * v[:, 1] / horiz, horiz], -1)


def _refraction_displacement(scn: Scenario, rng, obs, db_other: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Refraction to first order: the simulated atmosphere lifts the star by ``L = h_obs - h_true``
    along its vertical, the tilt error ``G`` turns that lift (``L G u``), and the solver lowers the
    measured star by its model ``R_s`` with the measured met (items 3-5, B), at the elevation and
    along the vertical where the other errors ``db_other`` put it (the tilt-refraction coupling,
    ``|dR/dh| = 5.6e-4`` at 45 deg)."""
    met = scn.met
    if met.pressure_hpa == 0.0:
        return np.zeros_like(obs.v_level)
    q_n = obs.n_fix
    t, p, rh = (np.full(q_n, x) for x in (met.temperature_c, met.pressure_hpa, met.humidity_pct))
    if any(scn.on(k) for k in ("met.temperature", "met.pressure", "met.humidity")):
        e = scn.budget.met_noise(rng, q_n)
        t, p, rh = t + e["temperature_c"], p + e["pressure_hpa"], rh + e["humidity_pct"]
    f = obs.fix
    b = obs.v_level
    up = _up_tangent(b)
    moved = b + db_other
    moved /= np.linalg.norm(moved, axis=1, keepdims=True)

    def r_solver(h):
        return atmosphere.refraction_rad(h, scn.refraction_solver, t[f], np.maximum(p[f], 0.0), rh[f],
                                         met.wavelength_um)

    dh = 1e-6
    slope = (r_solver(obs.h_obs + dh) - r_solver(obs.h_obs - dh)) / (2.0 * dh)
    lift = obs.h_obs - geo.elevation(b)
    r_meas = r_solver(obs.h_obs) + slope * np.sum(db_other * up, axis=1)
    return lift[:, None] * (up + np.einsum("kij,kj->ki", g, up)) - r_meas[:, None] * _up_tangent(moved)


def linear_chunk(scn: Scenario, seed_seq: np.random.SeedSequence, n: int) -> Trials:
    """First-order prediction of :func:`hil.montecarlo.engine.simulate_chunk` with the same seed:
    the same truth and draws, the attitude error from ``dtheta = -H^-1 sum b x db``."""
    if any(scn.on(k) for k in scn.budget.sources if k.startswith("device.")):
        raise MonteCarloError("the linearised chain does not model the device.* calibration errors; "
                              "switch them off (budget.without('device'))")
    rngs = streams(seed_seq)
    obs = observe(scn, rngs, n)
    db, bias = _perturbations(scn, rngs, obs)
    q_n = obs.n_fix
    _, counts = star_slots(obs.fix, q_n)
    h = information(obs.v_level, obs.fix, q_n)
    torque = _sum_by(obs.fix, np.cross(obs.v_level, db), q_n)
    good = counts >= scn.min_stars
    dtheta = np.full((q_n, 3), np.nan)
    dtheta[good] = -np.linalg.solve(h[good], torque[good][..., None])[..., 0]
    r_sol = small_rotation(-dtheta) @ obs.r_eff  # exp(-[dtheta x]), the frame rotation
    dov = deflection_data_error(scn, rngs["deflection"], n)
    return finish(scn, obs, r_sol, counts, dov, bias)


def linear_run(scn: Scenario, n_trials: int, seed: int = 0) -> Trials:
    """:func:`linear_chunk` over the chunks :func:`hil.montecarlo.runner.run` would use."""
    sizes = chunk_sizes(n_trials)
    return Trials.concatenate(linear_chunk(scn, s, k) for s, k in zip(chunk_seeds(seed, len(sizes)), sizes))


# --------------------------------------------------------------------------- closed forms
def mean_norm_2d(cov: np.ndarray) -> np.ndarray:
    """E|x| for zero-mean Gaussian 2-vectors with covariances cov (...,2,2):
    ``sqrt(2 l1 / pi) E(1 - l2 / l1)`` (l1 >= l2 the eigenvalues, E the complete elliptic integral
    of the second kind, parameter m); sqrt(pi l / 2) when isotropic (Rayleigh)."""
    ev = np.linalg.eigvalsh(cov)
    l1, l2 = ev[..., 1], ev[..., 0]
    return np.sqrt(2.0 * l1 / np.pi) * ellipe(1.0 - l2 / l1)


def quest_expectation(scn: Scenario, n_trials: int, seed: int, sigma_rad: float) -> dict:
    """Expected position (m) and azimuth (arcsec) errors of single fixes whose star vectors carry
    isotropic Gaussian errors of ``sigma_rad`` per tangent axis (e.g. the centroid error
    ``sigma_px / f_px``), from the QUEST covariance of each trial's actual stars
    (hil.wahba.attitude_covariance), averaged over the trials of ``run(scn, n_trials, seed)``."""
    if len(scn.positions_deg) != 1:
        raise MonteCarloError("quest_expectation is for single-position scenarios")
    pos, az = [], []
    sizes = chunk_sizes(n_trials)
    for ss, k in zip(chunk_seeds(seed, len(sizes)), sizes):
        obs = observe(scn, streams(ss), k)
        slot, counts = star_slots(obs.fix, obs.n_fix)
        good = counts >= scn.min_stars
        n_max = int(counts.max())
        b = np.zeros((obs.n_fix, n_max, 3))
        sig = np.full((obs.n_fix, n_max), np.inf)
        b[obs.fix, slot] = obs.v_level
        sig[obs.fix, slot] = sigma_rad
        p = attitude_covariance(b[good], None, sig[good])
        lat, azm = obs.lat[good], obs.az[good]
        rm, rn = radii_m(lat, scn.height_m)
        rot = np.stack([np.stack([-np.sin(azm), np.cos(azm)], -1), np.stack([np.cos(azm), np.sin(azm)], -1)], -2)
        d = np.stack([rm, rn], -1)[:, :, None] * rot          # (d_N, d_E) metres from (dtheta_x, dtheta_y)
        pos.append(mean_norm_2d(d @ p[:, :2, :2] @ np.swapaxes(d, 1, 2)))
        c = np.stack([np.cos(azm) * np.tan(lat), np.sin(azm) * np.tan(lat), -np.ones_like(lat)], -1)
        var = np.einsum("mi,mij,mj->m", c, p, c)
        az.append(np.sqrt(2.0 * var / np.pi) / ARCSEC)
    return {"pos_m": float(np.concatenate(pos).mean()), "az_arcsec": float(np.concatenate(az).mean())}


def tilt_expectation(sigma_arcsec: float, height_m: float = 200.0, latitude: str = "sphere") -> dict:
    """Expected single-fix errors for Gaussian tilt errors of ``sigma_arcsec`` per axis, nothing
    else: position ``E|(M d_N, N d_E)|`` averaged over latitude (``latitude`` "sphere"), and
    azimuth ``E|d_E tan(phi)| = sigma sqrt(2 / pi) E|tan(phi)|`` with E|tan(phi)| = 1 for
    latitudes uniform on the sphere (for uniform latitude it diverges: Cauchy)."""
    if latitude != "sphere":
        raise MonteCarloError("the expected azimuth error exists only for latitudes uniform on the sphere")
    # the position error is |(M d_N, N d_E)|: Gaussian with covariance sigma^2 diag(M^2, N^2)
    lat = np.arcsin(np.linspace(-1.0, 1.0, 20001))
    rm, rn = radii_m(lat, height_m)
    cov = np.zeros(lat.shape + (2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = (rm * sigma_arcsec * ARCSEC) ** 2, (rn * sigma_arcsec * ARCSEC) ** 2
    return {"pos_m": float(mean_norm_2d(cov).mean()), "az_arcsec": float(sigma_arcsec * np.sqrt(2.0 / np.pi))}


def t_norm_expectation(dof: float, nodes: int = 1600) -> float:
    """E sqrt(x^2 + y^2) for independent x, y ~ Student t with ``dof`` degrees of freedom scaled
    to unit standard deviation (inf: normal, sqrt(pi / 2)); tangent-mapped Gauss-Legendre
    quadrature on both axes (converged to 1e-6 for dof >= 3)."""
    from scipy import stats as st

    if not np.isfinite(dof):
        return float(np.sqrt(np.pi / 2.0))
    if dof <= 2.0:
        raise MonteCarloError(f"a t distribution with {dof} degrees of freedom has no standard deviation")
    g, w = np.polynomial.legendre.leggauss(nodes)
    theta = 0.5 * np.pi * g
    x = np.tan(theta)
    wx = w * 0.5 * np.pi / np.cos(theta) ** 2
    scale = np.sqrt((dof - 2.0) / dof)
    pdf = st.t.pdf(x / scale, dof) / scale
    f = pdf * wx
    return float(f @ np.sqrt(x[:, None] ** 2 + x[None, :] ** 2) @ f)


def mean_radius_m_per_rad(height_m: float) -> float:
    """Mean of (M + N) / 2 + h over latitudes uniform on the sphere (metres per radian)."""
    lat = np.arcsin(np.linspace(-1.0, 1.0, 20001))
    rm, rn = radii_m(lat, height_m)
    return float(np.mean(0.5 * (rm + rn)))


def folded_normal_mean(mu: float, sigma: float) -> float:
    """E|X| for X ~ N(mu, sigma)."""
    from scipy.stats import norm

    if sigma == 0.0:
        return abs(mu)
    return float(sigma * np.sqrt(2.0 / np.pi) * np.exp(-mu * mu / (2 * sigma * sigma))
                 + mu * (1.0 - 2.0 * norm.cdf(-mu / sigma)))


def closed_forms(scn: Scenario) -> dict:
    """Expected errors that need no simulation (latitudes uniform on the sphere), for the
    scenario's budget: group I (tilt only) for its sigma and dof, and group VI (deflection data
    only). Position in m, azimuth in arcsec."""
    b = scn.budget
    rho = mean_radius_m_per_rad(scn.height_m) * ARCSEC
    out = {}
    tilt = b["tilt.noise"]
    if tilt.distribution in ("normal", "t"):
        er = t_norm_expectation(tilt.dof if tilt.distribution == "t" else np.inf) * tilt.sigma
        out["group I position M (m) = R E|(d_rho, d_tau)|"] = rho * er
        out["group I azimuth M (\") = (2 / pi) E|(d_rho, d_tau)| E|tan phi|"] = 2.0 / np.pi * er
    xi, eta = b["deflection.xi"], b["deflection.eta"]
    if xi.distribution == "normal" and eta.distribution == "normal":
        g, w = np.polynomial.hermite_e.hermegauss(120)
        w = w / w.sum()
        xs, ys = xi.mean + xi.sigma * g, eta.mean + eta.sigma * g
        er = float(w @ np.sqrt(xs[:, None] ** 2 + ys[None, :] ** 2) @ w)
        out["group VI position M (m) = R E|(d_xi, d_eta)|"] = rho * er
        out["group VI azimuth M (\") = E|d_eta| E|tan phi|"] = folded_normal_mean(eta.mean, eta.sigma)
    return out

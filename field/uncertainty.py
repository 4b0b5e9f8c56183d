"""The 1-sigma of the combined estimate (:mod:`field.plans`) and of each position's mean.

Every quantity is a small error of the solved plumb line U and azimuth, written as
``(d_E, d_N, d_A)`` arcsec: the plumb line's displacement east and north (the tangent plane
at U) and the azimuth error. Latitude and longitude follow as ``d_Phi = d_N`` and
``d_Lambda = d_E / cos(Phi)``; metres as d times the site's metres per arcsec (eq. 13).

Three kinds of error, added as covariances (docs/field.md, "The combined estimate's 1-sigma"):

1. **Random**, from the data: within position p the fixes' scatter (standard deviations s_E,
   s_N of the plumb lines about the position's mean, s_A of the azimuths of X_B at turntable 0)
   gives the mean's covariance ``C_p = diag(s_E^2, s_N^2) / n_p``, ``s_A^2 / n_p``. The
   least-squares combination ``y_p = u + M_p b`` (field.plans eq. (2)) propagates them:
   ``C_u = G C G^T`` with ``G = (A^T A)^-1 A^T``. With more equations than unknowns
   (2 P > 4) the positions' own residuals check C: when their chi-square per degree of freedom
   exceeds 1 (the positions disagree more than their fixes' scatter says), C_u is scaled by it
   (the Birge ratio). The azimuth ``A0 = mean_p A0_p`` has ``s_A^2 = sum_p s_A,p^2 / (n_p P^2)``.
2. **Shared by every fix of the session** (the scatter cannot see them):

   * the calibration: the device's parameter covariance (the fit archive's, else the budget's
     ``device.*`` sizes) propagated to the body rotation w that the solver sees
     (:func:`field.runner.calibration_tilt_arcsec`: an equivalent inclinometer bias
     (b_rho, b_tau) and an azimuth turn d_A) by a numerical Jacobian; and the stated 1-sigma
     of the reference azimuth a "reference"-gauge calibration was tied to (the archive's
     ``shared.reference_sigma_arcsec``): its survey error turns every azimuth;
   * the inclinometer bias (the budget's ``tilt.bias``) and the refraction model error
     (``refraction.model``, which lifts every star towards the zenith: a body-fixed tilt for a
     level head). Both turn with the table, as do the calibration's b_rho, b_tau: a plan of
     two or more positions estimates them with the bias and they leave the result; with one
     position they stay, rotated to east/north by the azimuth A0 of X_B
     (``d_E = b_rho sin A0 - b_tau cos A0``, ``d_N = b_rho cos A0 + b_tau sin A0``);
   * the calibration's azimuth turn d_A stays in the azimuth on every plan.
3. **The vertical's error turns the azimuth**: A is re-referred to the combined vertical, so
   ``d_A += tan(Phi) d_E`` (eq. 12's form), with the correlation it implies.

The geodetic values (eqs. 11-12: ``phi = Phi - xi``, ``lambda = Lambda - eta / cos phi``,
``A_geo = A - eta tan phi``) add the deflection data's error: the budget's ``deflection.xi``
and ``deflection.eta``, as root mean square (mean and standard deviation: the paper's item A
states both). The astronomic values do not hold it. Every number is a standard deviation.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Finite-difference steps of the calibration Jacobian per camera parameter (f, c_u, c_v in px,
#: k1, k2, p1, p2, A, E, FixAng in deg): small against their sigmas, large against rounding.
_STEPS = np.array([0.05, 0.05, 0.05, 1e-4, 1e-4, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5])


@dataclass(frozen=True)
class Systematics:
    """The session-wide error sizes (1-sigma arcsec) that the fixes share.

    calibration: (3, 3) covariance of (b_rho, b_tau, d_A) arcsec^2 from the calibration;
    calibration_source: where it came from; tilt_bias, refraction: per-axis sigma of the
    inclinometer bias and of the refraction model's tilt; deflection: RMS error (xi, eta) of
    the deflection data."""

    calibration: np.ndarray
    calibration_source: str
    tilt_bias: float
    refraction: float
    deflection: tuple[float, float]

    def as_dict(self) -> dict:
        c = self.calibration
        return {"calibration_arcsec": {"b_rho": math.sqrt(c[0, 0]), "b_tau": math.sqrt(c[1, 1]),
                                       "azimuth": math.sqrt(c[2, 2]), "source": self.calibration_source},
                "tilt_bias_arcsec": self.tilt_bias, "refraction_arcsec": self.refraction,
                "deflection_data_arcsec": list(self.deflection)}


def _rms(src) -> float:
    return math.hypot(src.expected_mean, src.expected_std)


def calibration_effect_cov(device, cov: np.ndarray) -> np.ndarray:
    """(3, 3) covariance (arcsec^2) of (b_rho, b_tau, d_A) of :func:`field.runner.calibration_tilt_arcsec`
    for a device whose cameras' parameters (per camera :data:`calibration.model.CAMERA_PARAMS`,
    cameras in order) have covariance ``cov`` (10 C x 10 C, the parameters' own units)."""
    from calibration.model import camera_vector, camera_with_vector
    from field.runner import calibration_tilt_arcsec

    cams = list(device.cameras)
    npc = len(_STEPS)
    jac = np.zeros((3, npc * len(cams)))
    for i, cam in enumerate(cams):
        p0 = camera_vector(cam)
        for k in range(npc):
            if cov[i * npc + k, i * npc + k] <= 0.0:
                continue
            cols = []
            for sign in (1.0, -1.0):
                p = p0.copy()
                p[k] += sign * _STEPS[k]
                moved = cams.copy()
                moved[i] = camera_with_vector(cam, p)
                cols.append(np.array(calibration_tilt_arcsec(device, device.with_cameras(moved))))
            jac[:, i * npc + k] = (cols[0] - cols[1]) / (2.0 * _STEPS[k])
    return jac @ cov[: jac.shape[1], : jac.shape[1]] @ jac.T


def budget_camera_cov(device, budget) -> np.ndarray:
    """Diagonal camera-parameter covariance from the budget's ``device.*`` sizes (an
    uncalibrated head: the device file is the nominal one)."""
    var = []
    for cam in device.cameras:
        f_px = budget["device.focal_length"].expected_std * 1e3 / cam.pixel_size_um
        pp = budget["device.principal_point"].expected_std
        ang = [budget[f"device.mount_{a}"].expected_std / 3600.0 for a in ("azimuth", "elevation", "roll")]
        var += [f_px ** 2, pp ** 2, pp ** 2, budget["device.k1"].expected_std ** 2, 0.0, 0.0, 0.0] + [a * a for a in ang]
    return np.diag(var)


def archive_camera_cov(fit_path, device) -> tuple[np.ndarray | None, float]:
    """The cameras' parameter covariance of a calibration fit archive (None if unreadable or
    not for these cameras) and the stated 1-sigma (arcsec) of the reference azimuth its gauge
    was tied to (0 when the archive does not say)."""
    try:
        data = json.loads(Path(fit_path).read_text(encoding="utf-8"))
        names, cov = data["names"], np.asarray(data["covariance"], float)
    except (OSError, ValueError, KeyError, TypeError):
        return None, 0.0
    from calibration.model import CAMERA_PARAMS

    want = [f"{c.name}.{p}" for c in device.cameras for p in CAMERA_PARAMS]
    if names[: len(want)] != want:
        return None, 0.0
    n = len(want)
    ref = (data.get("shared") or {}).get("reference_sigma_arcsec")
    ref = float(ref) if isinstance(ref, (int, float)) and data.get("gauge") == "reference" else 0.0
    return np.nan_to_num(cov[:n, :n]), ref


def session_systematics(session, budget=None) -> Systematics:
    """The systematics of a session: its device's calibration covariance (the fit archive
    copied beside the device file, ``device.fit.json``), else the budget's device sizes; the
    budget (the twin's, else the paper's) for the bias, refraction and deflection data."""
    from calibration.result import fit_archive_path
    from hil.budget import load_budget

    if budget is None:
        made = (session.meta.get("field") or {}).get("twin") or {}
        path = None
        if made.get("budget"):
            try:
                path = session.resolve(made["budget"], field="field.twin.budget")
            except Exception:  # noqa: BLE001 -- an unreadable twin budget: the paper's
                path = None
        budget = load_budget(path)
    device = session.device()
    cov, ref_sigma, source = None, 0.0, "budget device.* (no calibration fit archive)"
    dev_path = session.device_path()
    if dev_path is not None and fit_archive_path(dev_path).is_file():
        cov, ref_sigma = archive_camera_cov(fit_archive_path(dev_path), device)
        source = "calibration fit archive" if cov is not None else source
    if cov is None:
        cov = budget_camera_cov(device, budget)
    effect = calibration_effect_cov(device, cov)
    effect[2, 2] += ref_sigma ** 2   # the gauge's reference azimuth: its survey error is in every azimuth
    return Systematics(effect, source, budget["tilt.bias"].expected_std,
                       budget["refraction.model"].expected_std,
                       (_rms(budget["deflection.xi"]), _rms(budget["deflection.eta"])))


def _metres_per_arcsec(lat_deg: float, lon_deg: float, h: float = 0.0) -> float:
    from hil.metrics import position_error_m

    return float(position_error_m(lat_deg, lon_deg, lat_deg + 1.0 / 3600.0, lon_deg, h))


def sigma_dict(cov: np.ndarray, lat_deg: float, lon_deg: float, height_m: float = 0.0) -> dict:
    """1-sigma of a (d_E, d_N, d_A) covariance (arcsec^2) as latitude / longitude (arcsec of
    the angle and metres) and azimuth (arcsec)."""
    m = _metres_per_arcsec(lat_deg, lon_deg, height_m)
    s_e, s_n, s_a = (math.sqrt(max(cov[k, k], 0.0)) for k in range(3))
    return {"lat_arcsec": s_n, "lon_arcsec": s_e / math.cos(math.radians(lat_deg)), "lat_m": s_n * m,
            "lon_m": s_e * m, "position_m": math.hypot(s_e, s_n) * m, "azimuth_arcsec": s_a}


def geodetic_cov(cov: np.ndarray, lat_deg: float, deflection: tuple[float, float]) -> np.ndarray:
    """The astronomic (d_E, d_N, d_A) covariance plus the deflection data's (eqs. 11-12:
    eta moves east and turns the azimuth by eta tan(phi), xi moves north)."""
    xi, eta = deflection
    t = math.tan(math.radians(lat_deg))
    j = np.array([[1.0, 0.0], [0.0, 1.0], [t, 0.0]])   # (eta, xi) -> (E, N, A)
    return cov + j @ np.diag([eta * eta, xi * xi]) @ j.T


def combined_covariance(random_u: np.ndarray, var_a: float, lat_deg: float, az0_deg: float, syst: Systematics,
                        bias_estimated: bool) -> np.ndarray:
    """(3, 3) astronomic covariance of (d_E, d_N, d_A) arcsec^2 (module docstring).

    random_u: (2, 2) random covariance of the plumb line (E, N); var_a: random variance of the
    azimuth of X_B at turntable 0; bias_estimated: the plan separates the bias (>= 2 positions)."""
    c = np.zeros((3, 3))
    c[:2, :2] = random_u
    c[2, 2] = var_a + syst.calibration[2, 2]
    if not bias_estimated:
        a = math.radians(az0_deg)
        rot = np.array([[math.sin(a), -math.cos(a)], [math.cos(a), math.sin(a)]])   # (rho, tau) -> (E, N)
        body = syst.calibration[:2, :2] + np.eye(2) * (syst.tilt_bias ** 2 + syst.refraction ** 2)
        c[:2, :2] += rot @ body @ rot.T
        c[:2, 2] += rot @ syst.calibration[:2, 2]
        c[2, :2] = c[:2, 2]
    t = math.tan(math.radians(lat_deg))
    j = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [t, 0.0, 1.0]])   # d_A += tan(Phi) d_E
    return j @ c @ j.T

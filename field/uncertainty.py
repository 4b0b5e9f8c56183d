"""The 1-sigma of the combined estimate (:mod:`field.plans`) and of each position's mean.

Every quantity is a small error of the solved plumb line U and azimuth, written as
``(d_E, d_N, d_A)`` arcsec: the plumb line's displacement east and north (the tangent plane
at U) and the azimuth error. Latitude and longitude follow as ``d_Phi = d_N`` and
``d_Lambda = d_E / cos(Phi)``; metres as d times the site's metres per arcsec (eq. 13).

Three kinds of error, added as covariances (docs/field.md, "The combined estimate's 1-sigma"):

1. **Shared by every fix of the session**, carried through the stars each position used (the
   scatter cannot see them): the calibration, the device's parameter covariance (the fit
   archive's, else the budget's ``device.*`` sizes), and the refraction model error
   (``refraction.model`` at 45 deg, times cot(e)). Position p's stars see the small body
   rotation of a linear Wahba fit (:func:`body_rotation_response`), an equivalent inclinometer
   bias (b_rho, b_tau) and an azimuth turn d_A; (b_rho, b_tau) is turned to east / north by the
   azimuth A_p of X_B there (``d_E = b_rho sin A_p - b_tau cos A_p``,
   ``d_N = b_rho cos A_p + b_tau sin A_p``) and the least squares ``y_p = u + M_p b``
   (field.plans eq. (2), ``G = (A^T A)^-1 A^T``) takes what turns with the table into the bias:
   the rest stays in u (:func:`combined_response`). It is not zero when one camera holds more
   stars than another and which one changes with the position. The azimuth takes the mean of
   the positions' d_A, and the stated 1-sigma of the reference azimuth a "reference"-gauge
   calibration was tied to (the archive's ``shared.reference_sigma_arcsec``). The inclinometer
   bias (the budget's ``tilt.bias``) turns with the table: with one position it stays, rotated
   to east / north.
2. **Random**, from the data: within position p the fixes' scatter (standard deviations s_E,
   s_N of the plumb lines about the position's mean, s_A of the azimuths of X_B at turntable 0)
   gives the mean's covariance ``C_p = diag(s_E^2, s_N^2) / n_p``, ``s_A^2 / n_p``, propagated
   as ``C_u = G C G^T``. With more equations than unknowns (2 P > 4) the positions' residuals
   check C and item 1's share together (field.plans._residual_check: chi-square, dof, p); no
   error of each position's own is added (over the twin's seeds that chi-square has the mean
   of its dof). The azimuth ``A0 = mean_p A0_p`` has
   ``s_A^2 = sum_p s_A,p^2 / (n_p P^2)``.
   The turntable encoder's error at a standing position (the budget's ``turntable.encoder``:
   its quantisation; constant over a position's fixes, so their scatter cannot see it) is in
   each A0_p, independent between positions: ``s_enc^2 / P`` in A0. Its periodic error (the
   budget's ``turntable.encoder_harmonic_k``, a function of the table angle, the same at every
   position) is in A0 as far as the plan's angles leave it: none of harmonics 1 and 2 over
   four equally spaced positions, harmonic 2 over a reversal, all of it with one position
   (:func:`encoder_variance`); each position's own A0_p has all of it.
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

ARCSEC_RAD = math.radians(1.0 / 3600.0)

#: Finite-difference steps of the calibration Jacobian per camera parameter (f, c_u, c_v in px,
#: k1, k2, p1, p2, A, E, FixAng in deg): small against their sigmas, large against rounding.
_STEPS = np.array([0.05, 0.05, 0.05, 1e-4, 1e-4, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5])


@dataclass(frozen=True)
class Systematics:
    """The session-wide error sizes (1-sigma arcsec) that the fixes share.

    calibration: (3, 3) covariance of (b_rho, b_tau, d_A) arcsec^2 from the calibration over
    every camera's whole field (the reference's sigma in d_A), as stated in summary.json;
    calibration_source: where it came from; tilt_bias: per-axis sigma of the inclinometer bias;
    refraction: sigma of the refraction model's error at 45 deg elevation; deflection: RMS error
    (xi, eta) of the deflection data; camera_cov: the cameras' parameter covariance (10 C x 10 C,
    :data:`calibration.model.CAMERA_PARAMS` per camera) and device: the device solved with, from
    which :func:`position_response` carries the calibration and refraction errors through the
    stars each position used; reference: 1-sigma (arcsec) of the reference azimuth; encoder:
    1-sigma (arcsec) of the turntable encoder's quantisation at one standing position;
    encoder_harmonics: 1-sigma (arcsec) of each quadrature component of the encoder's periodic
    error, harmonics k = 1, 2, ... (:func:`encoder_variance`)."""

    calibration: np.ndarray
    calibration_source: str
    tilt_bias: float
    refraction: float
    deflection: tuple[float, float]
    camera_cov: np.ndarray | None = None
    device: object = None
    reference: float = 0.0
    encoder: float = 0.0
    encoder_harmonics: tuple[float, ...] = ()

    def as_dict(self) -> dict:
        c = self.calibration
        return {"calibration_arcsec": {"b_rho": math.sqrt(c[0, 0]), "b_tau": math.sqrt(c[1, 1]),
                                       "azimuth": math.sqrt(c[2, 2]), "source": self.calibration_source},
                "tilt_bias_arcsec": self.tilt_bias, "refraction_arcsec": self.refraction,
                "deflection_data_arcsec": list(self.deflection), "encoder_arcsec": self.encoder,
                "encoder_harmonics_arcsec": list(self.encoder_harmonics)}


def encoder_variance(syst: Systematics, angles_deg) -> float:
    """Variance (arcsec^2) of the turntable encoder's error in the mean of the azimuths of X_B at
    turntable 0 over standing positions at table angles ``angles_deg`` (one per position).

    The quantisation (syst.encoder, one rounding error a position, independent between
    positions) adds ``syst.encoder^2 / P``. The periodic error ``sum_k a_k sin(k theta + phase_k)``
    is the same function at every position: with quadrature components of standard deviation
    ``s_k`` (syst.encoder_harmonics) its mean over the positions has variance
    ``s_k^2 |mean_p exp(i k theta_p)|^2``: 0 for P equally spaced positions and every k that is
    not a multiple of P, ``s_k^2`` for one position."""
    theta = np.radians(np.asarray(angles_deg, dtype=float).reshape(-1))
    var = syst.encoder ** 2 / max(theta.size, 1)
    for k, s_k in enumerate(syst.encoder_harmonics, start=1):
        var += s_k ** 2 * abs(np.mean(np.exp(1j * k * theta))) ** 2 if theta.size else s_k ** 2
    return float(var)


def _rms(src) -> float:
    return math.hypot(src.expected_mean, src.expected_std)


def calibration_effect_cov(device, cov: np.ndarray) -> np.ndarray:
    """(3, 3) covariance (arcsec^2) of (b_rho, b_tau, d_A) of :func:`calibration.model.calibration_tilt_arcsec`
    over every camera's whole field for a device whose cameras' parameters (per camera
    :data:`calibration.model.CAMERA_PARAMS`, cameras in order) have covariance ``cov`` (10 C x
    10 C, the parameters' own units)."""
    jac = body_rotation_response(device, cov)
    return jac @ cov[: jac.shape[1], : jac.shape[1]] @ jac.T


#: The small rotation omega (body frame) of a linear Wahba fit as (b_rho, b_tau, d_A), the signs
#: of :func:`calibration.model.calibration_tilt_arcsec` (rays seen rotated into the true ones).
_OMEGA_TO_TILT = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _pixel_sets(device, pixels: dict | None, grid: tuple[int, int] = (17, 13)) -> list:
    """[(camera index, camera, u, v, weight)] of ``pixels`` ({camera: (u, v, weight)}), or of
    a grid over every camera's whole field (weight 1, as :func:`calibration.model.calibration_tilt_arcsec`)."""
    out = []
    for i, cam in enumerate(device.cameras):
        if pixels is None:
            u, v = (g.ravel() for g in np.meshgrid(np.linspace(0, cam.width - 1, grid[0]),
                                                   np.linspace(0, cam.height - 1, grid[1])))
            out.append((i, cam, u, v, np.ones(u.size)))
        elif cam.name in pixels:
            out.append((i, cam, *(np.asarray(x, float) for x in pixels[cam.name])))
    return out


def body_rotation_response(device, cov: np.ndarray, pixels: dict | None = None, refraction: bool = False) -> np.ndarray:
    """(3, 10 C [+ 1]) derivative of the body rotation (b_rho, b_tau, d_A) arcsec that a Wahba
    solve over ``pixels`` ({camera: (u, v, weight)}, the stars a position used; None: every
    camera's whole field) sees, by each camera parameter (its own unit; zero where ``cov``
    gives it no variance) and, with ``refraction``, by one arcsec of refraction model error.

    To first order the fit turns the rays b_i by omega = H^-1 sum_i w_i b_i x d_i, with
    H = sum_i w_i (I - b_i b_i^T) and d_i the true ray minus the one the solver computes
    (:func:`hil.wahba.attitude_covariance`'s linearisation): for a camera parameter d_i is the
    ray's change (central differences of :data:`_STEPS`) on that camera's stars; for the
    refraction model error (the budget's value at 45 deg, times cot(e) at elevation e) each
    star is lifted towards the zenith (Z_B of a level head) by cot(e) arcsec. Both vanish from
    the tilt for three cameras placed symmetrically with stars spread alike, not when one camera
    holds more stars than another."""
    from calibration.model import camera_vector, camera_with_vector

    sets = _pixel_sets(device, pixels)
    npc = len(_STEPS)
    out = np.zeros((3, npc * len(device.cameras) + (1 if refraction else 0)))
    if not sets:
        return out
    rays = [cam.unproject_body(u, v) for _, cam, u, v, _ in sets]
    b, w = np.vstack(rays), np.concatenate([s[4] for s in sets])
    h_inv = np.linalg.inv(np.einsum("n,nij->ij", w, np.eye(3)[None] - b[:, :, None] * b[:, None, :]))
    to_tilt = _OMEGA_TO_TILT @ h_inv / ARCSEC_RAD
    for (i, cam, u, v, wt), r in zip(sets, rays):
        p0 = camera_vector(cam)
        for k in range(npc):
            if cov[i * npc + k, i * npc + k] <= 0.0:
                continue
            p_plus, p_minus = p0.copy(), p0.copy()
            p_plus[k] += _STEPS[k]
            p_minus[k] -= _STEPS[k]
            d = (camera_with_vector(cam, p_plus).unproject_body(u, v)
                 - camera_with_vector(cam, p_minus).unproject_body(u, v)) / (2.0 * _STEPS[k])
            out[:, i * npc + k] = to_tilt @ (wt[:, None] * np.cross(r, d)).sum(0)
    if refraction:
        z = np.clip(b[:, 2], -0.999999, 0.999999)
        up = np.array([0.0, 0.0, 1.0]) - z[:, None] * b
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        lift = np.sqrt(1.0 - z * z) / z * ARCSEC_RAD   # cot(e) arcsec, e = asin(z)
        out[:, -1] = to_tilt @ (w[:, None] * np.cross(b, -lift[:, None] * up)).sum(0)
    return out


def position_response(syst: "Systematics", pixels: dict | None) -> tuple[np.ndarray, np.ndarray]:
    """The shared error sources acting on one position's mean: (R, S), R (3, m) the derivative
    of the body rotation (b_rho, b_tau, d_A) arcsec the solver sees with the stars the position
    used (``pixels``, {camera: (u, v, weight)}; None: every camera's whole field) by each
    source (:func:`body_rotation_response`), S (m, m) the sources' covariance: the cameras'
    parameters (syst.camera_cov) and the refraction model error (syst.refraction). Empty
    without a device."""
    if syst.device is None or syst.camera_cov is None:
        return np.zeros((3, 0)), np.zeros((0, 0))
    n = 10 * len(syst.device.cameras)
    r = body_rotation_response(syst.device, syst.camera_cov, pixels, refraction=True)
    s = np.zeros((n + 1, n + 1))
    s[:n, :n] = syst.camera_cov[:n, :n]
    s[n, n] = syst.refraction ** 2
    return r, s


class StarPool:
    """The stars the solved fixes used, pooled in cells as the fixes come (what
    :func:`star_pixels` returns, for the fixes added so far): per position key, camera and cell
    of ``cell_px`` the cell's uses (u, v, the solver's weight 1/sigma^2). :meth:`cell_weights`
    are a position's cells' summed weights, kept as the fixes come."""

    def __init__(self, cell_px: float = 16.0):
        self.cell_px = cell_px
        self._pool: dict = {}
        self._cell_w: dict = {}
        self._uses: dict = {}

    def add(self, angle_deg: float, stars) -> object:
        """Pool one fix's ``stars`` (its record's list) at plan angle ``angle_deg``; returns the
        position key (:func:`hil.plan.position_key`)."""
        from hil.plan import position_key

        key = position_key(angle_deg)
        per = self._pool.setdefault(key, {})
        weights = self._cell_w.setdefault(key, {})
        for st in stars or ():
            if st.get("used"):
                where = (round(float(st["u"]) / self.cell_px), round(float(st["v"]) / self.cell_px))
                cell = per.setdefault(st["camera"], {}).setdefault(where, [])
                sig = st.get("sigma_arcsec")
                w = 1.0 / sig ** 2 if sig else 1.0
                cell.append((float(st["u"]), float(st["v"]), w))
                weights[st["camera"], where] = weights.get((st["camera"], where), 0.0) + w
                self._uses[key] = self._uses.get(key, 0) + 1
        return key

    def cell_weights(self, key, merge: int = 1) -> dict:
        """{(camera, block): summed weight} of position ``key`` (empty when none), the cells
        merged ``merge`` x ``merge`` into blocks."""
        out: dict = {}
        for (cam, (cu, cv)), w in self._cell_w.get(key, {}).items():
            block = (cam, cu // merge, cv // merge)
            out[block] = out.get(block, 0.0) + w
        return out

    def uses(self, key) -> int:
        """How many star uses are pooled at position ``key``."""
        return self._uses.get(key, 0)

    def pixels(self, key) -> dict | None:
        """{camera: (u, v, weight)} of position ``key`` (None without stars): u, v each cell's
        mean, weight the sum of its uses' weights."""
        out = {}
        for cam, cells in self._pool.get(key, {}).items():
            uvw = np.array([(*np.mean(np.asarray(c)[:, :2], axis=0), np.sum(np.asarray(c)[:, 2])) for c in cells.values()])
            out[cam] = (uvw[:, 0], uvw[:, 1], uvw[:, 2])
        return out or None

    def all_pixels(self) -> dict:
        """{position key: {camera: (u, v, weight)}} of every position with stars."""
        return {key: pix for key in self._pool if (pix := self.pixels(key)) is not None}


def star_pixels(fixes, cell_px: float = 16.0) -> dict:
    """{position key: {camera: (u, v, weight)}} of the stars the solved fixes used. ``fixes``:
    iterable of (plan turntable angle deg, the fix record's ``stars`` list). The uses are pooled
    in cells of ``cell_px`` (a star tracked over many fixes is one cell): u, v the cell's mean,
    weight the sum over its uses of the solver's weight 1/sigma^2 (the star's ``sigma_arcsec``,
    hil.solve's centroid error and model floor), or its number of uses for records without it
    (:class:`StarPool`)."""
    pool = StarPool(cell_px)
    for angle, stars in fixes:
        pool.add(angle, stars)
    return pool.all_pixels()


def weight_shift(old: dict, new: dict) -> float:
    """How far the stars' weights moved between two :meth:`StarPool.cell_weights`: the total
    variation distance 1/2 sum_c |w_c / W - w'_c / W'| of the normalised weights (0: the same
    cells in the same proportions; 1: disjoint; 1 when one is empty and the other not)."""
    w_old, w_new = sum(old.values()), sum(new.values())
    if w_old <= 0.0 or w_new <= 0.0:
        return 0.0 if w_old == w_new else 1.0
    return 0.5 * sum(abs(new.get(c, 0.0) / w_new - old.get(c, 0.0) / w_old) for c in old.keys() | new.keys())


#: The live view's refresh rule (:class:`LiveResponses`): a position's response to the shared
#: sources is computed again when its stars' normalised weights moved by more than this total
#: variation distance (:func:`weight_shift`, over blocks of :data:`LIVE_BLOCK_CELLS`) since it was
#: last computed. The response (:func:`body_rotation_response`) is H^-1 sum_i w_i g_i with
#: H = sum_i w_i h_i: it does not change when every weight grows alike (a tracked star field:
#: the same cells, more uses), and a shift d of the normalised weights moves numerator and H each
#: by at most d times the largest spread of the stars' own g_i, h_i, so the response by at most
#: ~2 d of that spread, and much less where the moved weight lands near where it left (g, h are
#: smooth over the field). 10 %: on a 1000-sample twin session the stale live 1-sigma stayed
#: within 0.2 % of the exact one (benchmarks/live_sigma.py), below what the view prints (0.1 m of
#: ~30 m, 0.01" of ~1"); the last update is exact (:meth:`LiveResponses.exact`).
LIVE_REFRESH = 0.1

#: The blocks (in cells of :class:`StarPool`, 8 x 16 px = 128 px, an eighth of the frame's width)
#: over which :data:`LIVE_REFRESH` compares the weights: the stars drift across the frame by
#: about a pixel a second with the sky, which moves their uses from cell to cell, but the
#: response is smooth over the field and barely sees it.
LIVE_BLOCK_CELLS = 8


class LiveResponses:
    """Each position's :func:`position_response` for the live view, from a :class:`StarPool`
    filled as the fixes come, kept between updates and computed again only when the position's
    pooled weights moved by more than ``refresh`` (:func:`weight_shift`, :data:`LIVE_REFRESH`;
    0: whenever its stars changed at all, which gives the from-scratch result)."""

    def __init__(self, refresh: float = LIVE_REFRESH):
        self.pool = StarPool()
        self.refresh = refresh
        self._kept: dict = {}   # key -> (block weights when computed, (R, S), uses pooled then)

    def add(self, angle_deg: float, stars) -> None:
        self.pool.add(angle_deg, stars)

    def exact(self) -> None:
        """From the next :meth:`respond` on, every response is that of all the stars pooled."""
        self.refresh = 0.0

    def respond(self, syst: "Systematics", key) -> tuple[np.ndarray, np.ndarray]:
        """(R, S) of position ``key`` (:func:`position_response` of its pooled stars)."""
        now = self.pool.cell_weights(key, LIVE_BLOCK_CELLS)
        kept = self._kept.get(key)
        if kept is not None and self.refresh == 0.0:
            stale = self.pool.uses(key) != kept[2]
        else:
            stale = kept is None or weight_shift(kept[0], now) > self.refresh
        if stale:
            kept = (now, position_response(syst, self.pool.pixels(key)), self.pool.uses(key))
            self._kept[key] = kept
        return kept[1]


def _body_to_en(azimuth_deg: float) -> np.ndarray:
    """(2, 2) (b_rho, b_tau) -> (d_E, d_N) for X_B at ``azimuth_deg``: a body-fixed tilt
    (b_rho along X_B, b_tau along Y_B = U x X_B) as a displacement of the vertical."""
    a = math.radians(azimuth_deg)
    return np.array([[math.sin(a), -math.cos(a)], [math.cos(a), math.sin(a)]])


def combined_response(syst: "Systematics", positions, pixels: dict | None, design_pinv, respond=None) -> tuple:
    """(K, S, per_position, E): K (3, m) the derivative of the combined (d_E, d_N, d_A) arcsec by
    each shared source (:func:`position_response`), S (m, m) their covariance, per position
    its R (3, m), and E (2 P, m) the derivative of the positions' (d_E, d_N) means. Each
    position p sees its own body rotation R_p (its stars), turned to east / north by the
    azimuth A_p of X_B there; the least squares y_p = u + M_p b (design_pinv: its
    pseudo-inverse, rows u_E, u_N, b_rho, b_tau) takes what turns with the table into the bias
    and leaves the rest in u; with no design (one position, bias not estimated) u is the
    positions' mean. The azimuth is the mean of the positions' d_A. ``respond``: a position
    key's (R, S) instead of :func:`position_response` of ``pixels`` (the live view's
    :meth:`LiveResponses.respond`)."""
    from hil.plan import position_key

    if respond is None:
        def respond(key):
            return position_response(syst, None if pixels is None else pixels.get(key))

    rs, s = [], np.zeros((0, 0))
    for p in positions:
        r, s = respond(position_key(p.angle_deg))
        rs.append(r)
    m = s.shape[0]
    if m == 0 or any(r.shape[1] != m for r in rs):   # a position without stars: the whole field for all
        rs = [position_response(syst, None)[0] for _ in positions]
        s = position_response(syst, None)[1]
        m = s.shape[0]
    e = np.vstack([_body_to_en(p.azimuth0_deg + p.turntable_deg) @ r[:2] for p, r in zip(positions, rs)])
    k = np.zeros((3, m))
    k[:2] = design_pinv[:2] @ e if design_pinv is not None else e.reshape(len(positions), 2, m).mean(0)
    k[2] = np.mean([r[2] for r in rs], axis=0)
    return k, s, rs, e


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
                       (_rms(budget["deflection.xi"]), _rms(budget["deflection.eta"])), cov, device, ref_sigma,
                       _rms(budget["turntable.encoder"]),
                       tuple(_rms(budget[f"turntable.encoder_harmonic_{k}"]) for k in (1, 2)))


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
                        bias_estimated: bool, shared: tuple, angles_deg=(0.0,)) -> np.ndarray:
    """(3, 3) astronomic covariance of (d_E, d_N, d_A) arcsec^2 (module docstring).

    random_u: (2, 2) random covariance of the plumb line (E, N); var_a: random variance of the
    azimuth of X_B at turntable 0; bias_estimated: the plan separates the bias (>= 2 positions);
    shared: (K, S) of :func:`combined_response`, the calibration and refraction errors carried
    through the stars each position used; angles_deg: the table angles of the positions A0 is
    the mean of (the encoder's error in that mean: :func:`encoder_variance`)."""
    k, s = shared
    c = k @ s @ k.T
    c[:2, :2] += random_u
    c[2, 2] += var_a + syst.reference ** 2 + encoder_variance(syst, angles_deg)
    if not bias_estimated:
        rot = _body_to_en(az0_deg)
        c[:2, :2] += rot @ (np.eye(2) * syst.tilt_bias ** 2) @ rot.T
    t = math.tan(math.radians(lat_deg))
    j = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [t, 0.0, 1.0]])   # d_A += tan(Phi) d_E
    return j @ c @ j.T

"""The simulation of section 3.1, vectorised over trials.

One *trial* is one random truth (paper section 3.1 step 1: longitude uniform in [-180, 180) deg,
latitude per :attr:`Readings.latitude`, azimuth uniform in [0, 360) deg, height 200 m, tilt
(0, 0)) observed at one or more turntable positions (one *fix* per position; the paper uses one).
For every fix, the chain of the paper is run with the error sources of the budget added where the
paper adds them (Table 1; Fig. 4):

1. truth: ``R = R_ENU^a(A + theta) R_ITRS^ENU(phi, lambda)`` (eq. 8, theta the turntable angle);
   the true star vectors are ``W(x_p, y_p) V_TIRS`` (eq. 5-6) with the pole of the trial
   (item 9, polar motion ignored by the solver: its reference vectors are ``V_TIRS``);
2. the stars in each field: a k-d tree query around each boresight, then the exact projection
   into the (true) camera and the sensor bounds (step 2);
3. the true observed directions: refraction of the true atmosphere (met truth, refraction model
   plus its error, item B) and the error-free centroids through the true camera (step 3, Fig. 5);
4. the errors on the way back (step 4): centroid error (item 6), the nominal camera (eq. 2-3),
   the calibration error of V_B (items 7-8), the measured tilt (items 1-2, and the session's
   inclinometer bias), refraction removed with the measured met (items 3-5);
5. Wahba's problem (eq. 9-10, :func:`hil.wahba.solve_svd_batch`), astronomic latitude,
   longitude and azimuth, then geodetic ones with the deflection *data* (eq. 11-12; item A: the
   truth has no deflection, the data carry the error);
6. the fixes of a trial are combined by the protocol (:mod:`hil.montecarlo.protocols`) and the
   errors computed by eq. 13-14 (:mod:`hil.metrics`).

Random numbers: each chunk gets one :class:`numpy.random.SeedSequence`; it spawns one stream per
error source (:data:`STREAMS`), so switching a source on or off never changes the draws of the
others (the groups I-VI of the paper share their random geometry trial for trial).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, fields, replace

import numpy as np

from hil.budget import Budget
from hil.camera import project, unproject_cameras
from hil.device import Device, nominal_device
from hil.dov import astronomic_to_geodetic_rad
from hil.frames import perpendicular_basis
from hil.metrics import azimuth_error_arcsec, position_error_m
from hil.montecarlo import atmosphere, geometry as geo
from hil.montecarlo.protocols import combine_fixes
from hil.montecarlo.sky import PAPER_UTC, field_sky
from hil.refraction import Met
from hil.units import ARCSEC, DEG
from hil.wahba import solve_svd_batch

#: The independent random streams of a chunk, in spawn order (never reorder: it changes results).
STREAMS = ("geometry", "tilt", "bias", "centroid", "calibration", "met", "refraction", "polar",
           "deflection", "device")
#: Extra radius (deg) of the k-d tree query beyond the sensor's half diagonal: refraction moves
#: stars by ~1' and calibration errors by arcseconds, so 0.1 deg never misses a star.
QUERY_MARGIN_DEG = 0.1
LATITUDE_READINGS = ("uniform", "sphere")
CALIBRATION_READINGS = ("star", "camera")
REFRACTION_ERROR_READINGS = ("session", "star")
POLAR_READINGS = ("budget", "iers")


class MonteCarloError(ValueError):
    """A Monte Carlo set-up that cannot be simulated; the message says which setting and why."""


@dataclass(frozen=True)
class Readings:
    """How the paper's ambiguous statements are read (each is a choice; see docs/montecarlo.md).

    latitude: "uniform" -- uniform in latitude, as section 3.1 says; "sphere" -- uniform on the
        sphere (sin(latitude) uniform). Both over ``lat_range_deg``.
    calibration: "star" -- items 7-8 per star (section 2.2: V_B' scattered about V_B);
        "camera" -- one draw per camera and fix, a rigid offset of the whole field.
    refraction_error: "session" -- the model error of item B is one draw per trial, delta cot(h)
        for every star (the budget's scope); "star" -- an independent draw per star.
    polar_motion: "budget" -- the true pole is drawn per trial from the budget's polar_motion
        ranges (Table 1 item 9); "iers" -- the true pole of the date from the IERS table (in
        both readings only while the budget's polar_motion sources are on).
    """

    latitude: str = "uniform"
    lat_range_deg: tuple = (-90.0, 90.0)
    calibration: str = "star"
    refraction_error: str = "session"
    polar_motion: str = "budget"

    def __post_init__(self):
        for name, allowed in (("latitude", LATITUDE_READINGS), ("calibration", CALIBRATION_READINGS),
                              ("refraction_error", REFRACTION_ERROR_READINGS),
                              ("polar_motion", POLAR_READINGS)):
            if getattr(self, name) not in allowed:
                raise MonteCarloError(f"readings.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        lo, hi = (float(x) for x in self.lat_range_deg)
        if not -90.0 <= lo <= hi <= 90.0:
            raise MonteCarloError(f"readings.lat_range_deg must satisfy -90 <= lo <= hi <= 90, got {self.lat_range_deg}")
        object.__setattr__(self, "lat_range_deg", (lo, hi))


#: Budget sources the Monte Carlo does not simulate: its turntable angles are exact, so the
#: encoder's quantisation and periodic error are the field sigma's alone (field.uncertainty).
NOT_SIMULATED = frozenset({"turntable.encoder", "turntable.encoder_harmonic_1", "turntable.encoder_harmonic_2"})


@dataclass(frozen=True)
class Scenario:
    """Everything one Monte Carlo run needs (picklable, so Dask workers can run it).

    budget: the error budget (hil.budget.Budget; only its "on" sources are added).
    device: the nominal head (default: the paper's, hil.device.nominal_device()).
    utc: the fixed simulation instant (the paper's 2014-10-10T00:00:00Z).
    mag_limit: faintest Hp magnitude detected (paper: 7). height_m: site height (paper: 200 m).
    met: the true weather (deg C, hPa, %). refraction_truth / refraction_solver: the model of the
        simulated atmosphere and the one the solver removes ("bennett" or "refco"; the paper:
        Bennett for both, with item B as the model's error).
    positions_deg: turntable angles of the fixes of one trial (paper: (0,)).
    min_stars: fewer identified stars than this and the fix fails (Wahba needs 2).
    """

    budget: Budget
    device: Device = field(default_factory=nominal_device)
    utc: str = PAPER_UTC
    mag_limit: float = 7.0
    height_m: float = 200.0
    met: Met = field(default_factory=lambda: Met(temperature_c=10.0, pressure_hpa=1010.0, humidity_pct=50.0))
    refraction_truth: str = "bennett"
    refraction_solver: str = "bennett"
    readings: Readings = field(default_factory=Readings)
    positions_deg: tuple = (0.0,)
    min_stars: int = 2
    label: str = ""

    def __post_init__(self):
        atmosphere.check_model(self.refraction_truth)
        atmosphere.check_model(self.refraction_solver)
        pos = tuple(float(p) for p in self.positions_deg)
        if not pos or not all(np.isfinite(pos)):
            raise MonteCarloError(f"positions_deg must be finite turntable angles, got {self.positions_deg!r}")
        object.__setattr__(self, "positions_deg", pos)
        if int(self.min_stars) < 2:
            raise MonteCarloError(f"min_stars must be >= 2 (Wahba's problem needs two stars), got {self.min_stars}")
        if not isinstance(self.budget, Budget):
            raise MonteCarloError(f"budget must be a hil.budget.Budget, got {type(self.budget).__name__}")

    def with_(self, **changes) -> "Scenario":
        """A copy with some fields changed."""
        return replace(self, **changes)

    def on(self, key: str) -> bool:
        """True when the budget's source ``key`` adds an error to the simulated fixes (never for
        :data:`NOT_SIMULATED`)."""
        return key not in NOT_SIMULATED and self.budget[key].distribution != "none"


@dataclass
class Trials:
    """Per-trial results (arrays of one length).

    lat_deg, lon_deg, az_deg: the truth (geodetic; azimuth of X_B at turntable 0).
    pos_err_m: eq. 13; az_err_arcsec: eq. 14 (NaN where the trial failed).
    dn_arcsec, de_arcsec: signed north and east error of the solved geodetic position (arcsec
        of arc on the sphere); daz_arcsec: signed azimuth error (solved - true).
    n_stars: stars used, summed over the trial's fixes; ok: solved.
    bias_err_arcsec: error of the estimated inclinometer bias (|b_est - b|, arcsec; NaN for a
        single-position protocol, which cannot estimate it).
    """

    lat_deg: np.ndarray
    lon_deg: np.ndarray
    az_deg: np.ndarray
    pos_err_m: np.ndarray
    az_err_arcsec: np.ndarray
    dn_arcsec: np.ndarray
    de_arcsec: np.ndarray
    daz_arcsec: np.ndarray
    n_stars: np.ndarray
    ok: np.ndarray
    bias_err_arcsec: np.ndarray

    def __len__(self) -> int:
        return int(self.ok.size)

    @classmethod
    def concatenate(cls, parts) -> "Trials":
        """Join the results of chunks, in the given order."""
        parts = list(parts)
        if not parts:
            raise MonteCarloError("no trial results to join")
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ---------------------------------------------------------------------------------- draws
def streams(seed_seq: np.random.SeedSequence) -> dict:
    """One Generator per entry of STREAMS: the children ``spawn_key + (i,)`` of the chunk's
    SeedSequence, built without ``spawn()`` (which advances the parent), so the same chunk seed
    always gives the same streams however often, and in whichever process, it is used."""
    base = tuple(seed_seq.spawn_key)
    return {name: np.random.default_rng(np.random.SeedSequence(seed_seq.entropy, spawn_key=base + (i,),
                                                               pool_size=seed_seq.pool_size))
            for i, name in enumerate(STREAMS)}


def draw_truth(scn: Scenario, rng: np.random.Generator, n: int):
    """Truth of n trials, radians: latitude (per the reading), longitude, azimuth."""
    lo, hi = (x * DEG for x in scn.readings.lat_range_deg)
    u = rng.random((n, 3))
    if scn.readings.latitude == "uniform":
        lat = lo + (hi - lo) * u[:, 0]
    else:
        s_lo, s_hi = np.sin(lo), np.sin(hi)
        lat = np.arcsin(np.clip(s_lo + (s_hi - s_lo) * u[:, 0], -1.0, 1.0))
    lon = -np.pi + 2.0 * np.pi * u[:, 1]
    az = 2.0 * np.pi * u[:, 2]
    return lat, lon, az


def _true_pole(scn: Scenario, sky, rng, n: int):
    """True pole (x_p, y_p) radians of n trials; the solver assumes 0 (item 9)."""
    if not (scn.on("polar_motion.x") or scn.on("polar_motion.y")):
        return np.zeros(n), np.zeros(n)
    if scn.readings.polar_motion == "iers":
        return np.full(n, sky.pole[0]), np.full(n, sky.pole[1])
    pm = scn.budget.polar_motion_error_arcsec(rng, n) * ARCSEC
    return pm[:, 0], pm[:, 1]


def _device_arrays(scn: Scenario, rng, n: int) -> dict:
    """True camera parameters per trial and camera (arrays (n, C, ...)): the nominal ones moved
    by the budget's device.* errors (zero when they are off)."""
    cams = scn.device.cameras
    c = len(cams)
    nom = {
        "f_px": np.array([k.f_px for k in cams]),
        "pp": np.array([k.principal_point_px for k in cams], float),
        "dist": np.array([k.distortion for k in cams], float),
        "az": np.array([k.azimuth_deg for k in cams]),
        "el": np.array([k.elevation_deg for k in cams]),
        "roll": np.array([k.roll_deg for k in cams]),
        "pix_mm": np.array([k.pixel_size_um * 1e-3 for k in cams]),
    }
    out = {"f_px": np.broadcast_to(nom["f_px"], (n, c)).copy(),
           "pp": np.broadcast_to(nom["pp"], (n, c, 2)).copy(),
           "dist": np.broadcast_to(nom["dist"], (n, c, 5)).copy()}
    angles = [np.broadcast_to(nom[k], (n, c)).copy() for k in ("az", "el", "roll")]
    if any(scn.on(k) for k in scn.budget.sources if k.startswith("device.")):
        e = scn.budget.camera_errors(rng, n * c)
        out["f_px"] += (e["focal_length_mm"].reshape(n, c)) / nom["pix_mm"]
        out["pp"] += e["principal_point_px"].reshape(n, c, 2)
        out["dist"][..., 0] += e["k1"].reshape(n, c)
        angles[0] = angles[0] + e["azimuth_deg"].reshape(n, c)
        angles[1] = angles[1] + e["elevation_deg"].reshape(n, c)
        angles[2] = angles[2] + e["roll_deg"].reshape(n, c)
    out["r_b_op"] = geo.body_to_camera_batch(angles[0] * DEG, angles[1] * DEG, angles[2] * DEG)
    out["distorted"] = bool(np.any(out["dist"] != 0.0))
    return out


# ---------------------------------------------------------------------------- star fields
def _select_candidates(sky, bore_tirs: np.ndarray, radius_rad: float):
    """k-d tree candidates around each boresight: (query index, star index) pairs, sorted by
    query (bore_tirs (K,3) unit vectors)."""
    chord = 2.0 * np.sin(0.5 * radius_rad)
    lists = sky.tree.query_ball_point(bore_tirs, chord)
    counts = np.fromiter((len(x) for x in lists), np.intp, len(lists))
    stars = np.fromiter(itertools.chain.from_iterable(lists), np.intp, int(counts.sum()))
    return np.repeat(np.arange(len(lists)), counts), stars


def star_slots(fix: np.ndarray, n_fix: int):
    """Position of each star among the stars of its fix (``fix`` sorted) and stars per fix."""
    counts = np.bincount(fix, minlength=n_fix)
    start = np.cumsum(counts) - counts
    return np.arange(fix.size) - start[fix], counts


# ------------------------------------------------------------------------------ one chunk
@dataclass
class Observation:
    """The truth of a chunk and what the cameras see without error (section 3.1 steps 1-3).

    Per trial (n): lat, lon, az (radians, truth), bias (n, 2) deg once drawn by the engine.
    Per fix (Q = n * P): trial_of, theta (radians), r_true (level <- ITRS), r_eff (level <- TIRS,
    truth including the pole). Per star in an image (K): fix, cam, v_ref (TIRS, the solver's
    reference), v_level (true direction, level frame, no refraction), h_obs (observed elevation,
    radians), u, v (error-free centroid, px). bore_body (C,3): nominal boresights.
    """

    n: int
    positions: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    az: np.ndarray
    trial_of: np.ndarray
    theta: np.ndarray
    r_true: np.ndarray
    r_eff: np.ndarray
    fix: np.ndarray
    cam: np.ndarray
    v_ref: np.ndarray
    v_level: np.ndarray
    h_obs: np.ndarray
    u: np.ndarray
    v: np.ndarray
    bore_body: np.ndarray

    @property
    def n_fix(self) -> int:
        return self.trial_of.size


def observe(scn: Scenario, rngs: dict, n: int) -> Observation:
    """Steps 1-3 of section 3.1 for ``n`` trials: truth, stars in each field, true observed
    directions (refraction of the simulated atmosphere with its model error, item B) and the
    error-free centroids through the true camera, cut to the sensor."""
    sky = field_sky(scn.utc, scn.mag_limit)
    cams = scn.device.cameras
    n_cam, n_pos = len(cams), len(scn.positions_deg)
    positions = np.array(scn.positions_deg) * DEG
    trial_of = np.repeat(np.arange(n), n_pos)
    theta = np.tile(positions, n)
    lat, lon, az = draw_truth(scn, rngs["geometry"], n)
    r_true = geo.itrs_to_level_batch(lat[trial_of], lon[trial_of], az[trial_of] + theta)
    xp, yp = _true_pole(scn, sky, rngs["polar"], n)
    r_eff = r_true @ geo.polar_motion_batch(xp, yp, sky.pole[2])[trial_of]
    dev = _device_arrays(scn, rngs["device"], n)

    bore_body = np.array([k.boresight_body for k in cams])
    bore_tirs = np.einsum("qji,cj->qci", r_eff, bore_body).reshape(-1, 3)
    radius = max(k.half_diagonal_rad for k in cams) + QUERY_MARGIN_DEG * DEG
    qc, star = _select_candidates(sky, bore_tirs, radius)
    fix, cam = qc // n_cam, qc % n_cam
    v_ref = sky.v_tirs[star]
    v_level = np.einsum("kij,kj->ki", r_eff[fix], v_ref)

    delta = refraction_model_error(scn, rngs["refraction"], n, trial_of, fix)
    h_true = geo.elevation(v_level)
    h_obs = atmosphere.observed_elevation(h_true, scn.refraction_truth, scn.met, delta)
    v_obs = geo.lift(v_level, h_obs - h_true)

    tr = trial_of[fix]
    v_op = np.einsum("kij,kj->ki", dev["r_b_op"][tr, cam], v_obs)
    u, v, front = project(v_op, dev["f_px"][tr, cam], dev["pp"][tr, cam],
                          dev["dist"][tr, cam] if dev["distorted"] else None)
    inside = np.zeros(u.shape, bool)
    for c, k in enumerate(cams):
        sel = cam == c
        inside[sel] = front[sel] & k.in_image(u[sel], v[sel])
    return Observation(n, positions, lat, lon, az, trial_of, theta, r_true, r_eff, fix[inside], cam[inside],
                       v_ref[inside], v_level[inside], h_obs[inside], u[inside], v[inside], bore_body)


def simulate_chunk(scn: Scenario, seed_seq: np.random.SeedSequence, n: int) -> Trials:
    """Run ``n`` trials of ``scn`` with the random streams of ``seed_seq`` (see module doc)."""
    if n < 1:
        raise MonteCarloError(f"a chunk needs at least one trial, got {n}")
    rngs = streams(seed_seq)
    obs = observe(scn, rngs, n)
    cams = scn.device.cameras
    q_n, fix, cam = obs.n_fix, obs.fix, obs.cam

    # errors on the way back (step 4)
    u, v = obs.u, obs.v
    if scn.on("centroid.noise"):
        duv = scn.budget.centroid_noise_px(rngs["centroid"], u.size)
        u, v = u + duv[:, 0], v + duv[:, 1]
    v_body = unproject_cameras(cams, cam, u, v)
    v_body = calibration_error(scn, rngs["calibration"], v_body, fix, cam, q_n, obs.bore_body)
    tilt, bias = draw_tilt(scn, rngs["tilt"], rngs["bias"], n, q_n, obs.trial_of)
    r_b_a = geo.body_to_level_batch(tilt[:, 0] * DEG, tilt[:, 1] * DEG)  # true tilt (0, 0) + error
    v_a = np.einsum("kij,kj->ki", r_b_a[fix], v_body)
    v_a = _remove_refraction(scn, rngs["met"], v_a, fix, q_n)

    # Wahba's problem per fix (eq. 9-10), then the protocol and eq. 11-14
    slot, counts = star_slots(fix, q_n)
    r_sol = solve_fixes(v_a, obs.v_ref, fix, slot, counts, scn.min_stars)
    dov = deflection_data_error(scn, rngs["deflection"], n)
    return finish(scn, obs, r_sol, counts, dov, bias)


def finish(scn: Scenario, obs: Observation, r_sol: np.ndarray, counts: np.ndarray, dov: np.ndarray,
           bias_deg: np.ndarray) -> Trials:
    """Combine the solved attitudes of each trial's fixes (protocol), apply the deflection data
    (eq. 11-12) and compute the errors (eq. 13-14)."""
    comb = combine_fixes(r_sol, obs.n, obs.positions, counts)
    comb.dov = dov
    if obs.positions.size > 1:
        comb.bias_err_arcsec = np.hypot(*(comb.bias_rad - bias_deg * DEG).T) / ARCSEC
    return _errors(scn, obs.lat, obs.lon, obs.az, comb)


def refraction_model_error(scn: Scenario, rng, n: int, trial_of: np.ndarray, fix: np.ndarray) -> np.ndarray:
    """Item B: the refraction model error at 45 deg elevation (arcsec) of each star candidate."""
    if not scn.on("refraction.model") or scn.met.pressure_hpa == 0.0:
        return np.zeros(fix.size)
    if scn.readings.refraction_error == "session":
        return scn.budget.refraction_model_error_arcsec(rng, n)[trial_of[fix]]
    return scn.budget.refraction_model_error_arcsec(rng, fix.size)


def calibration_error(scn: Scenario, rng, v_body, fix, cam, q_n: int, bore_body) -> np.ndarray:
    """Items 7-8: V_B' on a circle of radius ~ calibration.angle about V_B, in a direction uniform
    in [0, 360) deg; per star, or per camera and fix (a rigid offset of the field)."""
    if not scn.on("calibration.angle"):
        return v_body
    if scn.readings.calibration == "star":
        radius, psi = scn.budget.calibration_error(rng, v_body.shape[0])
        return geo.offset_on_circle(v_body, radius * ARCSEC, psi)
    n_cam = bore_body.shape[0]
    radius, psi = scn.budget.calibration_error(rng, q_n * n_cam)
    b = np.tile(bore_body, (q_n, 1))
    e1, e2 = perpendicular_basis(b)
    d = np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2
    axis = np.cross(b, d)
    idx = fix * n_cam + cam
    return geo.rotate_about(v_body, axis[idx], radius[idx] * ARCSEC)


def draw_tilt(scn: Scenario, rng_noise, rng_bias, n: int, q_n: int, trial_of):
    """Measured-minus-true tilt (Q, 2) deg of each fix -- the reading's noise (items 1-2) plus the
    session's inclinometer bias (tilt.bias, body-fixed) -- and that bias (n, 2) deg per trial."""
    tilt = np.zeros((q_n, 2))
    bias = np.zeros((n, 2))
    if scn.on("tilt.noise"):
        tilt += scn.budget.tilt_noise_deg(rng_noise, q_n)
    if scn.on("tilt.bias"):
        bias = scn.budget["tilt.bias"].sample(rng_bias, (n, 2)) / 3600.0
        tilt += bias[trial_of]
    return tilt, bias


def _remove_refraction(scn: Scenario, rng, v_a, fix, q_n: int) -> np.ndarray:
    """Step 2 of section 1.3.1: lower each star by the solver's refraction model with the
    measured met of its fix (true met plus the sensor errors, items 3-5)."""
    met = scn.met
    if met.pressure_hpa == 0.0:
        return v_a
    t = np.full(q_n, met.temperature_c)
    p = np.full(q_n, met.pressure_hpa)
    rh = np.full(q_n, met.humidity_pct)
    if any(scn.on(k) for k in ("met.temperature", "met.pressure", "met.humidity")):
        e = scn.budget.met_noise(rng, q_n)
        t, p, rh = t + e["temperature_c"], p + e["pressure_hpa"], rh + e["humidity_pct"]
    h = geo.elevation(v_a)
    r = atmosphere.refraction_rad(h, scn.refraction_solver, t[fix], np.maximum(p[fix], 0.0), rh[fix],
                                  met.wavelength_um)
    return geo.lift(v_a, -r)


def solve_fixes(v_a, v_ref, fix, slot, counts, min_stars: int) -> np.ndarray:
    """Solved attitudes (Q,3,3) (level <- TIRS as the solver sees it); NaN where a fix has fewer
    than ``min_stars`` stars."""
    q_n = counts.size
    out = np.full((q_n, 3, 3), np.nan)
    good = counts >= min_stars
    if not np.any(good):
        return out
    n_max = int(counts[good].max())
    new_index = np.cumsum(good) - 1
    keep = good[fix]
    rows = new_index[fix[keep]]
    m = int(good.sum())
    obs = np.zeros((m, n_max, 3))
    ref = np.zeros((m, n_max, 3))
    wts = np.zeros((m, n_max))
    obs[rows, slot[keep]] = v_a[keep]
    ref[rows, slot[keep]] = v_ref[keep]
    wts[rows, slot[keep]] = 1.0
    out[good] = solve_svd_batch(obs, ref, wts, refine=False)
    return out


def deflection_data_error(scn: Scenario, rng, n: int) -> np.ndarray:
    """Item A: error (xi, eta) arcsec of the deflection data handed to the solver, per trial."""
    if not (scn.on("deflection.xi") or scn.on("deflection.eta")):
        return np.zeros((n, 2))
    return scn.budget.deflection_error_arcsec(rng, n)


def _errors(scn: Scenario, lat, lon, az, comb) -> Trials:
    """Eq. 13-14 against the truth, and the signed components."""
    phi, lam, azg = astronomic_to_geodetic_rad(comb.lat, comb.lon, comb.az, comb.dov[:, 0], comb.dov[:, 1])
    deg = 180.0 / np.pi
    ok = np.isfinite(phi)
    pos = np.where(ok, position_error_m(lat * deg, lon * deg, np.where(ok, phi, 0.0) * deg,
                                        np.where(ok, lam, 0.0) * deg, scn.height_m), np.nan)
    aze = np.where(ok, azimuth_error_arcsec(az * deg, np.where(ok, azg, 0.0) * deg), np.nan)
    dn = (phi - lat) * deg * 3600.0
    de = (np.mod(lam - lon + np.pi, 2.0 * np.pi) - np.pi) * np.cos(lat) * deg * 3600.0
    daz = (np.mod(azg - az + np.pi, 2.0 * np.pi) - np.pi) * deg * 3600.0
    return Trials(lat * deg, lon * deg, az * deg, pos, aze, dn, de, daz, comb.n_stars, ok, comb.bias_err_arcsec)

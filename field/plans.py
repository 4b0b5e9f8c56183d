"""Observing plans of a field session and the combined estimate that cancels the inclinometer bias.

Plans
-----
A plan is a list of turntable positions with the number of samples taken at each
(:class:`hil.plan.PlanStep`). Three are built in (:data:`BUILTIN_POSITIONS`), and each is
also shipped as a plan file in ``field/plans/`` (the TOML of :mod:`hil.plan`):

* ``single``: every sample at turntable 0 deg, as in the paper's field experiment (section 5);
* ``reversal``: half at 0 deg, half at 180 deg;
* ``four-position``: a quarter each at 0, 90, 180 and 270 deg (the default,
  :data:`DEFAULT_PLAN`).

The combined estimate
---------------------
Every fix i is the solver's attitude ``R_i = R_ENU^a R_ITRS^ENU`` (eq. 8) from its astronomic
(Phi_i, Lambda_i, A_i): rows X_i, Y_i (level axes along the body's X_B, Y_B) and U_i (the
solved plumb line), all in the ITRS. An inclinometer whose reading carries a residual fixed
bias ``b = (b_rho, b_tau)`` (reading = true tilt + bias, minus the device file's bias) makes
the solver see every star b_rho higher along X_B and b_tau higher along Y_B, so the solved
plumb line moves towards them (eq. 4 linearised, R_B^a(rho + b) ~ R_B^a(rho) + b x ...)::

    U_i = U + b_rho X_i + b_tau Y_i + n_i                               (1)

with ``n_i`` the fix's own error (tilt reading noise, centroid noise). Turning the head on the
table turns X_i and Y_i with it, so the displacement turns too while U stays.

*Per position p* (all fixes taken at one plan angle) the fixes are averaged:
``U_p = normalise(mean_i U_i)``, ``X_p``, ``Y_p`` likewise, after rejecting fixes whose
plumb line lies more than ``clip_sigma`` robust standard deviations from the position's mean
(the robust sigma of a 2-D error is ``median(distance) / 1.1774``, the Rayleigh median). The
reading noise of the mean drops as 1 / sqrt(n_p).

*Combining positions.* In the tangent plane at ``c = normalise(sum_p U_p)`` (unit vectors E_c,
N_c), write ``y_p = (U_p . E_c, U_p . N_c)`` and ``M_p = [[X_p . E_c, Y_p . E_c],
[X_p . N_c, Y_p . N_c]]`` (the body axes' horizontal directions at position p). (1) becomes
``y_p = u + M_p b``: 2 P equations for the four unknowns ``u`` (the plumb line's offset from c,
radians, east and north) and ``b``, solved by least squares with every position counting once.
For positions whose axes sum to zero (0/180 deg, 0/90/180/270 deg) ``sum_p M_p = 0`` and the
solution is simply::

    u = mean_p y_p,      b = mean_p M_p^T (y_p - u)                     (2)

so the bias cancels from the position exactly and is estimated on the side; any two distinct
angles are enough for the least-squares form. With one position (the paper's plan) ``b`` cannot
be separated from ``u``: ``u = y_1`` carries the bias, and ``bias_arcsec`` is None.
(The part of a camera-mount calibration error that tilts the whole head about a horizontal body
axis enters (1) exactly like the inclinometer bias, so ``b`` estimates their sum.)

*Azimuth.* A rotation about a horizontal axis does not change the azimuth of X_i seen from the
true vertical; the solver's azimuth error from a tilt error comes only from the wrong vertical
(meridian convergence: dA = d_E tan(Phi), eq. 12's form). Each fix's azimuth is therefore
re-referred to the combined vertical U: ``A_i' = atan2(X_i . E(U), X_i . N(U))``, which removes
both the bias and the reading noise from it. The azimuth of X_B at turntable 0 is then
``A0_p = circular mean_i (A_i' - theta_i)`` per position (theta_i the encoder angle), and
``A0 = circular mean_p A0_p`` (every position counts once: the encoder's periodic error of
harmonics 1 and 2 cancels over four positions, harmonic 1 over a reversal).

*Per-fix corrected values* (for eq. 13-15 figures of single fixes): ``U_i' = normalise(U_i -
b_rho X_i - b_tau Y_i)`` and ``A_i'``. Geodetic values follow by eqs. 11-12 with the session's
deflection data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.plan import PlanStep, expand_plan, position_key, read_plan
from hil.dov import astronomic_to_geodetic
from hil.units import ARCSEC

PLAN_DIR = Path(__file__).parent / "plans"

#: Turntable angles (deg) of the built-in plans.
BUILTIN_POSITIONS: dict[str, tuple[float, ...]] = {
    "single": (0.0,),
    "reversal": (0.0, 180.0),
    "four-position": (0.0, 90.0, 180.0, 270.0),
}
DESCRIPTIONS = {
    "single": "the paper's field experiment: every sample at one turntable position",
    "reversal": "half the samples at 0 deg, half at 180 deg: the inclinometer bias cancels",
    "four-position": "a quarter each at 0, 90, 180, 270 deg: the bias and the encoder's first two "
                     "harmonics cancel",
}
#: The field runner's default (see docs/field.md for the measurement behind the choice).
DEFAULT_PLAN = "four-position"


class PlanError(ValueError):
    """A plan name, file or sample count that cannot be used."""


# ------------------------------------------------------------------------------------- plans
@dataclass(frozen=True)
class Plan:
    """A plan: its name, steps (turntable angle in deg, samples there), where it came from."""

    name: str
    steps: tuple[PlanStep, ...]
    description: str = ""
    source: str = "built-in"
    #: the plan file's frame-retention policy and full-frame interval (None: the run's default)
    frames: str | None = None
    full_every: int | None = None

    @property
    def total_samples(self) -> int:
        """Samples in one pass of the plan."""
        return sum(s.samples for s in self.steps)

    @property
    def positions(self) -> tuple[float, ...]:
        """Distinct turntable angles (deg, [0, 360)) in the order the plan first visits them."""
        out: list[float] = []
        for s in self.steps:
            a = position_key(s.turntable_deg)
            if a not in out:
                out.append(a)
        return tuple(out)

    def angles(self, samples: int | None = None) -> list[float]:
        """The commanded turntable angle (deg) of every sample: one pass, or the plan cycled to
        ``samples`` (as :func:`hil.plan.expand_plan`)."""
        return [float(a) for a in expand_plan(list(self.steps), samples)]

    def to_toml(self) -> str:
        """The plan as a plan file (:func:`hil.plan.read_plan` reads it back)."""
        lines = [f'name = "{self.name}"']
        if self.description:
            lines.append(f'description = "{self.description}"')
        for s in self.steps:
            lines += ["", "[[position]]", f"turntable_deg = {float(s.turntable_deg)!r}", f"samples = {int(s.samples)}"]
        return "\n".join(lines) + "\n"


def builtin_plan(name: str, samples: int = 1000) -> Plan:
    """The built-in plan ``name`` with ``samples`` samples in all, shared out evenly over its
    positions (the first positions take one more when it does not divide)."""
    if name not in BUILTIN_POSITIONS:
        raise PlanError(f"unknown plan {name!r}; built-in plans: {', '.join(BUILTIN_POSITIONS)} (or a plan file)")
    angles = BUILTIN_POSITIONS[name]
    if not (isinstance(samples, int) and not isinstance(samples, bool) and samples >= len(angles)):
        raise PlanError(f"plan {name!r} needs an integer number of samples >= {len(angles)} (one per position), "
                        f"got {samples!r}")
    q, r = divmod(samples, len(angles))
    steps = tuple(PlanStep(a, q + (1 if k < r else 0)) for k, a in enumerate(angles))
    return Plan(name, steps, DESCRIPTIONS[name])


def load_plan_file(path) -> Plan:
    """A plan file (TOML, :func:`hil.plan.read_plan`); PlanFileError naming the file, line and field."""
    path = Path(path)
    plan = read_plan(path)
    return Plan(plan.name if plan.name is not None else path.stem, tuple(plan.steps()), plan.description, str(path),
                frames=plan.frames, full_every=plan.full_every)


def resolve_plan(spec=None, samples: int | None = None) -> tuple[Plan, list[float]]:
    """The plan for ``spec`` (None: the default; a built-in name; or a plan file) and the
    commanded angle of each sample. A built-in plan is shared out over ``samples`` (default
    1000); a file plan runs once, or cycles to ``samples`` when given."""
    if spec is None:
        spec = DEFAULT_PLAN
    text = str(spec)
    if text in BUILTIN_POSITIONS:
        plan = builtin_plan(text, 1000 if samples is None else samples)
        return plan, plan.angles()
    path = Path(text)
    if not path.exists():
        raise PlanError(f"plan {text!r} is neither a built-in plan ({', '.join(BUILTIN_POSITIONS)}) nor a file")
    plan = load_plan_file(path)
    return plan, plan.angles(samples)


def builtin_plan_file(name: str) -> Path:
    """Path of the shipped plan file of a built-in plan (1000 samples)."""
    if name not in BUILTIN_POSITIONS:
        raise PlanError(f"unknown plan {name!r}; built-in plans: {', '.join(BUILTIN_POSITIONS)}")
    return PLAN_DIR / f"{name}.toml"


# --------------------------------------------------------------------------- vector helpers
def up_vectors(lat_deg, lon_deg) -> np.ndarray:
    """Unit vectors U (N, 3), ITRS, of astronomic latitudes and longitudes (deg)."""
    lat, lon = np.radians(np.asarray(lat_deg, float)), np.radians(np.asarray(lon_deg, float))
    return np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=-1)


def east_north(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit east and north vectors (N, 3) at unit vertical(s) ``up`` (docs/conventions.md ENU)."""
    up = np.atleast_2d(up)
    east = np.stack([-up[:, 1], up[:, 0], np.zeros(len(up))], axis=-1)
    east /= np.linalg.norm(east, axis=1, keepdims=True)
    return east, np.cross(up, east)


def level_axes(lat_deg, lon_deg, az_deg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows X_a, Y_a, U (each (N, 3), ITRS) of ``R = R_ENU^a R_ITRS^ENU`` (eq. 8) for
    astronomic (Phi, Lambda, A) in degrees: X_a = sin A E + cos A N, Y_a = U x X_a."""
    up = up_vectors(lat_deg, lon_deg)
    east, north = east_north(up)
    a = np.radians(np.asarray(az_deg, float))[:, None]
    x = np.sin(a) * east + np.cos(a) * north
    return x, np.cross(up, x), up


def lat_lon_deg(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Latitude and longitude (deg; longitude in (-180, 180]) of unit vectors (N, 3)."""
    up = np.atleast_2d(up)
    return (np.degrees(np.arctan2(up[:, 2], np.hypot(up[:, 0], up[:, 1]))),
            np.degrees(np.arctan2(up[:, 1], up[:, 0])))


def azimuth_at_deg(x: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Azimuth (deg, [0, 360)) of directions ``x`` (N, 3) seen from the vertical(s) ``up``."""
    east, north = east_north(up)
    return np.degrees(np.arctan2(np.sum(x * east, -1), np.sum(x * north, -1))) % 360.0


def circular_mean_deg(a_deg) -> float:
    """Mean of angles (deg) on the circle, in [0, 360); NaN for none. Exact for spreads far
    below 180 deg (the mean of the differences from the first angle, wrapped)."""
    a = np.asarray(a_deg, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return float("nan")
    rel = (a - a[0] + 180.0) % 360.0 - 180.0
    return float((a[0] + rel.mean()) % 360.0)


def _normalise(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ----------------------------------------------------------------------- combined estimate
@dataclass
class PositionEstimate:
    """The mean of one turntable position's fixes (astronomic, deg) and how many were used."""

    angle_deg: float
    n: int
    n_rejected: int
    lat_deg: float
    lon_deg: float
    azimuth0_deg: float
    turntable_deg: float
    scatter_arcsec: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    sigma: dict | None = None

    def as_dict(self) -> dict:
        out = {k: getattr(self, k) for k in ("angle_deg", "n", "n_rejected", "lat_deg", "lon_deg",
                                             "azimuth0_deg", "turntable_deg")}
        out["scatter_arcsec"] = dict(zip(("east", "north", "azimuth0"), self.scatter_arcsec))
        if self.sigma is not None:
            out["sigma"] = self.sigma
        return out

    def random_cov(self) -> np.ndarray:
        """(3, 3) random covariance (arcsec^2) of the mean's (d_E, d_N, d_A): scatter^2 / n."""
        return np.diag(np.square(self.scatter_arcsec)) / max(self.n, 1)


@dataclass
class Combined:
    """The session's combined estimate (see the module docstring).

    lat_deg, lon_deg: astronomic plumb line; azimuth0_deg: astronomic azimuth of X_B at
    turntable 0; geodetic: the same through eqs. 11-12 (lat_deg, lon_deg, azimuth0_deg);
    bias_arcsec: estimated residual inclinometer bias (rho, tau) or None with one position;
    positions: per-position means; corrected_*: per-fix values with the bias removed (aligned
    with the input arrays, NaN where a fix was not used).
    """

    lat_deg: float
    lon_deg: float
    azimuth0_deg: float
    geodetic: dict
    bias_arcsec: tuple[float, float] | None
    positions: list[PositionEstimate]
    used: np.ndarray = field(repr=False)
    corrected_lat_deg: np.ndarray = field(repr=False)
    corrected_lon_deg: np.ndarray = field(repr=False)
    corrected_az_deg: np.ndarray = field(repr=False)
    dov_arcsec: tuple[float, float] = (0.0, 0.0)
    random_cov: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan), repr=False)
    birge_ratio: float = math.nan
    design: tuple | None = field(default=None, repr=False)
    sigma: dict | None = None
    geodetic_sigma: dict | None = None
    systematics: dict | None = None
    residual_check: dict | None = None

    def as_dict(self) -> dict:
        """JSON-ready summary (no per-fix arrays)."""
        out = self._as_dict()
        if self.sigma is not None:
            out["astronomic"]["sigma"] = self.sigma
            out["geodetic"] = {**self.geodetic, "sigma": self.geodetic_sigma}
            out["uncertainty"] = {"birge_ratio": self.birge_ratio, "residual_check": self.residual_check,
                                  "systematics": self.systematics,
                                  "random_sigma_arcsec": dict(zip(("east", "north", "azimuth0"),
                                                                  np.sqrt(np.diag(self.random_cov)).tolist()))}
        return out

    def attach_sigma(self, syst, height_m: float = 0.0, pixels: dict | None = None, respond=None) -> None:
        """State the 1-sigma of the estimate and of each position's mean (:mod:`field.uncertainty`)
        from the random covariance found by :func:`combine` and the session's systematics,
        carried through the stars each position used (``pixels``:
        :func:`field.uncertainty.star_pixels`; None: every camera's whole field; or ``respond``,
        the live view's responses kept between updates, :class:`field.uncertainty.LiveResponses`)."""
        from field.uncertainty import combined_covariance, combined_response, encoder_variance, geodetic_cov, sigma_dict

        pinv = None if self.design is None else np.linalg.pinv(self.design[0])
        k, s, per_position, e = combined_response(syst, self.positions, pixels, pinv, respond)
        self.shared = (k, s)  # what each shared source adds: field.summary.deflection_budget
        self.random_cov = _random_cov(self.positions, self.design)[0]
        self.residual_check = _residual_check(self.positions, self.design, e @ s @ e.T)
        cov = combined_covariance(self.random_cov[:2, :2], float(self.random_cov[2, 2]), self.lat_deg,
                                  self.azimuth0_deg, syst, self.bias_arcsec is not None, (k, s),
                                  angles_deg=[p.angle_deg for p in self.positions])
        self.sigma = sigma_dict(cov, self.lat_deg, self.lon_deg, height_m)
        self.geodetic_sigma = sigma_dict(geodetic_cov(cov, self.lat_deg, syst.deflection), self.geodetic["lat_deg"],
                                         self.geodetic["lon_deg"], height_m)
        self.systematics = syst.as_dict()
        t = math.tan(math.radians(self.lat_deg))
        j = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [t, 0.0, 1.0]])
        for p, r in zip(self.positions, per_position):
            pc = p.random_cov()
            pc[2, 2] += float(r[2] @ s @ r[2]) + syst.reference ** 2 + encoder_variance(syst, [p.angle_deg])
            p.sigma = sigma_dict(j @ pc @ j.T, p.lat_deg, p.lon_deg, height_m)

    def _as_dict(self) -> dict:
        return {"astronomic": {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "azimuth0_deg": self.azimuth0_deg},
                "geodetic": self.geodetic,
                "bias_arcsec": None if self.bias_arcsec is None else list(self.bias_arcsec),
                "bias_estimable": self.bias_arcsec is not None,
                "dov_arcsec": list(self.dov_arcsec),
                "positions": [p.as_dict() for p in self.positions],
                "fixes_used": int(self.used.sum())}


def _robust_keep(up: np.ndarray, clip_sigma: float) -> np.ndarray:
    """Fixes of one position whose vertical is within ``clip_sigma`` robust sigmas (2-D,
    Rayleigh median 1.1774 sigma) of the position's mean; iterated to a fixed point."""
    keep = np.ones(len(up), bool)
    for _ in range(10):
        centre = _normalise(up[keep].mean(axis=0))
        d = np.linalg.norm(up - centre, axis=1)
        sigma = float(np.median(d[keep])) / 1.1774
        if sigma <= 0.0 or keep.sum() < 5:
            return keep
        new = d <= clip_sigma * sigma
        if np.array_equal(new, keep) or new.sum() < 2:
            return keep if new.sum() < 2 else new
        keep = new
    return keep


def combine(lat_deg, lon_deg, az_deg, position_deg, turntable_deg=None, *, dov_arcsec=(0.0, 0.0),
            clip_sigma: float = 5.0) -> Combined:
    """The combined estimate of a session from its fixes (module docstring, eqs. (1)-(2)).

    lat_deg, lon_deg, az_deg: astronomic fix angles (deg, NaN for a failed fix); position_deg:
    the plan angle of each fix (deg; grouping key); turntable_deg: the encoder angle (deg; NaN
    where not read: the plan angle is used); dov_arcsec: (xi, eta) deflection data for eqs. 11-12.
    ValueError when no fix is usable.
    """
    lat, lon, az = (np.asarray(x, float).ravel() for x in (lat_deg, lon_deg, az_deg))
    pos = np.asarray(position_deg, float).ravel()
    n = lat.size
    if not (lon.size == az.size == pos.size == n):
        raise ValueError(f"lat, lon, az and position need one value per fix; got {lat.size}, {lon.size}, "
                         f"{az.size}, {pos.size}")
    theta = pos.copy() if turntable_deg is None else np.asarray(turntable_deg, float).ravel().copy()
    theta = np.where(np.isfinite(theta), theta, pos)
    ok = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(az) & np.isfinite(pos)
    if ok.sum() == 0:
        raise ValueError("no solved fix to combine")
    idx = np.nonzero(ok)[0]
    x, y, up = level_axes(lat[idx], lon[idx], az[idx])
    keys = np.array([position_key(p) for p in pos[idx]])
    order = list(dict.fromkeys(keys.tolist()))
    used_local = np.zeros(idx.size, bool)
    groups = []
    for key in order:
        m = np.nonzero(keys == key)[0]
        keep = m[_robust_keep(up[m], clip_sigma)]
        used_local[keep] = True
        groups.append((key, m, keep, _normalise(up[keep].mean(0)), _normalise(x[keep].mean(0)),
                       _normalise(y[keep].mean(0))))
    scatter = [_scatter_arcsec(up[keep], g_up) for _, _, keep, g_up, _, _ in groups]
    u_vec, bias, design = _solve_positions([g[3] for g in groups], [g[4] for g in groups], [g[5] for g in groups])

    # per-fix corrected values: bias removed from the vertical, azimuth referred to the combined vertical
    corr_up = up if bias is None else _normalise(up - bias[0] * x - bias[1] * y)
    c_lat, c_lon = lat_lon_deg(corr_up)
    c_az = azimuth_at_deg(x, np.repeat(u_vec[None, :], idx.size, axis=0))
    positions = []
    for (key, m, keep, u_p, _, _), (s_e, s_n) in zip(groups, scatter):
        p_lat, p_lon = lat_lon_deg(u_p[None, :])
        a0_fix = c_az[keep] - theta[idx][keep]
        a0 = circular_mean_deg(a0_fix)
        s_a = _std((a0_fix - a0 + 180.0) % 360.0 - 180.0) * 3600.0
        positions.append(PositionEstimate(float(key), int(keep.size), int(m.size - keep.size), float(p_lat[0]),
                                          float(p_lon[0]), a0, circular_mean_deg(theta[idx][keep]), (s_e, s_n, s_a)))
    random_cov, birge = _random_cov(positions, design)
    az0 = circular_mean_deg([p.azimuth0_deg for p in positions])
    lat0, lon0 = (float(v[0]) for v in lat_lon_deg(u_vec[None, :]))
    xi, eta = float(dov_arcsec[0]), float(dov_arcsec[1])
    glat, glon, gaz = astronomic_to_geodetic(lat0, lon0, az0, xi, eta)

    def spread(values):
        out = np.full(n, np.nan)
        out[idx] = values
        out[idx[~used_local]] = np.nan
        return out

    used = np.zeros(n, bool)
    used[idx[used_local]] = True
    return Combined(lat0, lon0, az0, {"lat_deg": glat, "lon_deg": glon, "azimuth0_deg": gaz},
                    None if bias is None else (float(bias[0] / ARCSEC), float(bias[1] / ARCSEC)),
                    positions, used, spread(c_lat), spread(c_lon), spread(c_az), (xi, eta), random_cov, birge,
                    design)


def _std(v: np.ndarray) -> float:
    """Sample standard deviation (ddof 1); NaN for fewer than two values."""
    return float(np.std(v, ddof=1)) if v.size >= 2 else math.nan


def _scatter_arcsec(up: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """Standard deviations (arcsec) of plumb lines ``up`` (N, 3) east and north about ``centre``."""
    e, n = (v[0] for v in east_north(centre[None, :]))
    d = (up - centre) / ARCSEC
    return _std(d @ e), _std(d @ n)


def _random_cov(positions: list[PositionEstimate], design) -> tuple[np.ndarray, float]:
    """The random covariance (3, 3, arcsec^2) of the combined (d_E, d_N, d_A) before the
    systematics (field.uncertainty, item 1): the fixes' scatter of each position's mean,
    propagated through the least squares; and the Birge ratio of the positions' residuals
    against that scatter alone (NaN without spare equations). A position of one fix has no
    scatter: the largest of the others' is taken for it (NaN when no position has two fixes).
    No error of each position's own is added: whether the positions agree within the scatter
    and the shared sources together is :func:`_residual_check`'s (docs/field.md says why)."""
    sc = np.array([p.scatter_arcsec for p in positions], float)
    fill = np.nanmax(sc, axis=0) if np.isfinite(sc).any() else np.full(3, np.nan)
    sc = np.where(np.isfinite(sc), sc, fill)
    n = np.array([max(p.n, 1) for p in positions], float)
    var = sc ** 2 / n[:, None]                               # (P, 3)
    cov = np.zeros((3, 3))
    cov[2, 2] = var[:, 2].sum() / len(positions) ** 2
    birge = math.nan
    if design is None:
        cov[:2, :2] = np.diag(var[0, :2]) if len(positions) == 1 else np.diag(var[:, :2].mean(0) / len(positions))
        return cov, birge
    a, resid = design
    c = np.diag(var[:, :2].reshape(-1))
    g = np.linalg.pinv(a)
    dof = a.shape[0] - a.shape[1]
    if dof > 0 and np.all(np.diag(c) > 0):
        birge = float(math.sqrt(np.sum(resid ** 2 / np.diag(c)) / dof))
    cov[:2, :2] = (g @ c @ g.T)[:2, :2]
    return cov, birge


def _residual_check(positions: list[PositionEstimate], design, shared) -> dict | None:
    """Do the positions agree as the stated errors say? The chi-square of the least squares'
    residuals r (arcsec, E / N per position) against their predicted covariance
    ``(I - H) (C + shared) (I - H)^T`` (H = A (A^T A)^-1 A^T; C the positions' means from the
    fixes' scatter, shared (2 P, 2 P) the shared sources' part,
    :func:`field.uncertainty.combined_response`), its degrees of freedom 2 P - 4 and the
    probability of a chi-square at least as large (the upper tail, exact for the even dof).
    None without spare equations. A small probability says the stated sources do not explain
    the positions' disagreement: an error of each position's own that the sigma does not hold."""
    if design is None:
        return None
    a, resid = design
    dof = a.shape[0] - a.shape[1]
    sc = np.array([p.scatter_arcsec[:2] for p in positions], float)
    n = np.array([max(p.n, 1) for p in positions], float)
    c = np.diag((sc ** 2 / n[:, None]).reshape(-1))
    if dof <= 0 or not np.all(np.isfinite(c)):
        return None
    leave = np.eye(a.shape[0]) - a @ np.linalg.pinv(a)
    k = leave @ (c + shared) @ leave.T
    chi2 = float(resid @ np.linalg.pinv(k, rcond=1e-9, hermitian=True) @ resid)
    half = 0.5 * chi2   # upper tail of chi-square with an even dof: e^-x sum_{j < dof/2} x^j / j!
    p_value = math.exp(-half) * sum(half ** j / math.factorial(j) for j in range(dof // 2))
    return {"chi2": chi2, "dof": int(dof), "p_value": p_value}


def _solve_positions(ups, xs, ys) -> tuple[np.ndarray, np.ndarray | None, tuple | None]:
    """Eq. (2) by least squares: the combined vertical (unit, ITRS), the bias (rad, rho/tau),
    or None for the bias when the positions cannot separate it (one position, or all axes
    alike), and (design matrix, residuals in arcsec) of the least squares (None without it)."""
    ups, xs, ys = np.array(ups), np.array(xs), np.array(ys)
    c = _normalise(ups.sum(axis=0))
    e_c, n_c = (v[0] for v in east_north(c[None, :]))
    basis = np.stack([e_c, n_c])                     # (2, 3)
    yv = ups @ basis.T                               # (P, 2)
    m = np.stack([xs @ basis.T, ys @ basis.T], axis=-1)  # (P, 2 [E, N], 2 [rho, tau])
    p = len(ups)
    a = np.zeros((2 * p, 4))
    a[:, :2] = np.tile(np.eye(2), (p, 1))
    a[:, 2:] = m.reshape(2 * p, 2)
    if p >= 2 and np.linalg.matrix_rank(a, tol=1e-3) == 4:
        sol = np.linalg.lstsq(a, yv.reshape(-1), rcond=None)[0]
        u, bias = sol[:2], sol[2:]
        design = (a, (yv.reshape(-1) - a @ sol) / ARCSEC)
    else:
        u, bias, design = yv.mean(axis=0), None, None
    return _normalise(c + u[0] * e_c + u[1] * n_c), bias, design

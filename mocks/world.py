"""The digital twin's world: one site, one time line, one platform, one atmosphere.

Every simulated device (:mod:`mocks.devices`) reads this world, so a frame, a tilt reading, a
weather reading and an encoder angle taken at the same instant agree exactly as real ones would.
:meth:`World.state` gives the whole true state at a UTC.

Site (geodetic WGS-84) and its true deflection of the vertical (xi, eta) give the astronomic
(plumb-line) position (docs/conventions.md, "Deflection of the vertical"; paper eq. 11 inverted)::

    Phi = phi + xi,   Lambda = lambda + eta / cos(phi)

Platform. The head sits on a turntable whose rotation axis is itself slightly tilted from the
plumb line, so the head's tilt changes as it turns. With ENU the astronomic east-north-up frame
and frame rotations as in docs/conventions.md, the body attitude is::

    R_ENU^B(t) = W(t) P R_z(-theta(t)) Q R_z(90 deg - A0)

* ``R_z(90 deg - A0)``: the base frame whose x axis points at astronomic azimuth ``A0`` (the
  azimuth of X_B at turntable 0 for a level table; the paper's 64.4367 deg);
* ``Q = R_B^a(axis_tilt)^T``: the table top at turntable 0, tilted by the axis' own tilt
  (rho_ax, tau_ax), i.e. the tilt X_B and Y_B would have at turntable 0 (docs/conventions.md "Tilt");
* ``R_z(-theta)``: the table turned by theta about its own axis, clockwise seen from above, so
  azimuths grow with theta;
* ``P = R_B^a(platform_tilt)^T``: the head's own tilt on the table top (turns with it);
* ``W(t)``: a small rotation (body axes) made of a linear drift, a slow wander and vibration.

For small angles the tilt at table angle theta is (rho, tau) ~ (rho_ax cos theta - tau_ax sin
theta, rho_ax sin theta + tau_ax cos theta) + platform tilt; the exact values come from the
matrices. From R_ENU^B: X_B and Y_B (rows 1, 2) give rho = asin(X_B . U), tau = asin(Y_B . U)
and the astronomic azimuth A = atan2(X_B . E, X_B . N); the geodetic azimuth is A - eta tan phi
(eq. 12).

Turntable. The motor follows a trapezoidal velocity profile (``max_speed_deg_s``,
``accel_deg_s2``) along the shorter way to the target; the table follows the motor through a
backlash (dead band ``backlash_deg``, the play operator: on a monotone motor move the table
angle is clip(table_0, motor - b/2, motor + b/2)). The encoder sits on the table axis and reads
the table angle plus a periodic error ``sum_k e_k sin(k theta + phase_k)``, quantised to its
resolution (the paper's table: 1").

Weather: temperature, pressure and humidity drift linearly and wander slowly (sinusoids with
random phases). Earth orientation (UT1-UTC, x_p, y_p) comes from :mod:`hil.iers`.

Time: seconds ``t`` since ``start_utc`` (the paper's field night by default,
2014-10-10T14:00:00Z = 22:00 local time in Changchun). :class:`WorldClock` runs in real time or
as fast as possible (time moves only when someone sleeps).

Angles: degrees in settings and results unless a name says otherwise; small ones in arcsec.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timedelta

import numpy as np

from drivers.base import Clock
from hil.dov import geodetic_to_astronomic
from hil.frames import body_to_level, itrs_to_enu, rot_z, small_rotation
from hil.iers import EOP, EarthOrientation
from hil.timescale import as_utc, utc_iso
from hil.units import ARCSEC, DEG


# ------------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class Site:
    """A geodetic WGS-84 site and its true deflection of the vertical.

    lat_deg, lon_deg (east positive), height_m; xi_arcsec (north-south) and eta_arcsec
    (east-west) as in docs/conventions.md.
    """

    lat_deg: float
    lon_deg: float
    height_m: float
    xi_arcsec: float = 0.0
    eta_arcsec: float = 0.0

    def __post_init__(self):
        for name, lo, hi in (("lat_deg", -89.9, 89.9), ("lon_deg", -360.0, 360.0), ("height_m", -500.0, 9000.0),
                             ("xi_arcsec", -120.0, 120.0), ("eta_arcsec", -120.0, 120.0)):
            x = getattr(self, name)
            if not (isinstance(x, (int, float)) and math.isfinite(x) and lo <= x <= hi):
                raise ValueError(f"site.{name} must be a number in [{lo}, {hi}], got {x!r}")

    @property
    def astronomic_lat_deg(self) -> float:
        """Phi = phi + xi (deg, eq. 11, :func:`hil.dov.geodetic_to_astronomic`)."""
        return geodetic_to_astronomic(self.lat_deg, self.lon_deg, 0.0, self.xi_arcsec, self.eta_arcsec, wrap=False)[0]

    @property
    def astronomic_lon_deg(self) -> float:
        """Lambda = lambda + eta / cos(phi) (deg, eq. 11, :func:`hil.dov.geodetic_to_astronomic`)."""
        return geodetic_to_astronomic(self.lat_deg, self.lon_deg, 0.0, self.xi_arcsec, self.eta_arcsec, wrap=False)[1]

    def geodetic_rad(self) -> tuple[float, float, float]:
        """(lat_rad, lon_rad, height_m), the form hil.apparent takes for the site."""
        return math.radians(self.lat_deg), math.radians(self.lon_deg), float(self.height_m)

    def as_dict(self) -> dict:
        """docs/formats.md ``site`` object (geodetic) with the true ``dov_arcsec`` [xi, eta]."""
        return {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "height_m": self.height_m,
                "dov_arcsec": [self.xi_arcsec, self.eta_arcsec]}


#: The paper's field site (section 5): GPS 125 deg 24' 16" E, 43 deg 50' 45" N, 201 m. Its
#: deflection is not published; (xi, eta) = (2.5", -3.0") is a plausible value for the region
#: (EGM2008 deflections in north-east China are a few arcseconds), fixed so sessions repeat.
CHANGCHUN = Site(43.0 + 50.0 / 60.0 + 45.0 / 3600.0, 125.0 + 24.0 / 60.0 + 16.0 / 3600.0, 201.0, 2.5, -3.0)


@dataclass(frozen=True)
class TurntableModel:
    """Mechanics of the turntable and its encoder (degrees, seconds).

    axis_tilt_arcsec: (rho, tau) the table top has at turntable 0 because its axis is off the
    plumb line. encoder_error_arcsec: amplitudes of the periodic encoder error, harmonic k = 1,
    2, ... (phases drawn from the world's seed).
    """

    max_speed_deg_s: float = 10.0
    accel_deg_s2: float = 20.0
    backlash_arcsec: float = 3.0
    encoder_resolution_arcsec: float = 1.0
    encoder_error_arcsec: tuple[float, ...] = (2.0, 0.5)
    axis_tilt_arcsec: tuple[float, float] = (6.0, -4.0)
    start_deg: float = 0.0

    def __post_init__(self):
        _positive(self, "max_speed_deg_s", "accel_deg_s2")
        _non_negative(self, "backlash_arcsec", "encoder_resolution_arcsec")
        if any(not math.isfinite(e) for e in self.encoder_error_arcsec):
            raise ValueError("turntable.encoder_error_arcsec must be finite numbers (arcsec)")


@dataclass(frozen=True)
class PlatformModel:
    """The head on the table: its own tilt, slow drift and wander, vibration (arcsec, s).

    drift_arcsec_per_hour: linear rotation rate about body X, Y, Z. wander_arcsec and
    wander_period_s: a slow sinusoidal wander about X, Y (thermal). vibration_arcsec: amplitudes
    about X, Y, Z of a sum of sinusoids at ``vibration_hz`` (phases from the seed).
    """

    tilt_arcsec: tuple[float, float] = (20.0, -15.0)
    drift_arcsec_per_hour: tuple[float, float, float] = (0.6, -0.4, 0.2)
    wander_arcsec: tuple[float, float] = (0.3, 0.2)
    wander_period_s: float = 1200.0
    vibration_arcsec: tuple[float, float, float] = (0.02, 0.02, 0.01)
    vibration_hz: tuple[float, ...] = (7.3, 19.1)

    def __post_init__(self):
        _positive(self, "wander_period_s")
        if any(f <= 0 for f in self.vibration_hz):
            raise ValueError("platform.vibration_hz must be positive frequencies (Hz)")


@dataclass(frozen=True)
class WeatherModel:
    """Air at the head: starting values, linear drift per hour and a slow wander.

    Defaults: a clear October night in Changchun (8 C, 990 hPa at 201 m, 60 %).
    """

    temperature_c: float = 8.0
    pressure_hpa: float = 990.0
    humidity_pct: float = 60.0
    drift_per_hour: tuple[float, float, float] = (-0.8, 0.3, 2.0)  # C, hPa, % per hour
    wander: tuple[float, float, float] = (0.3, 0.2, 1.5)  # amplitude C, hPa, %
    wander_period_s: float = 1800.0

    def __post_init__(self):
        if not (-60.0 <= self.temperature_c <= 60.0):
            raise ValueError(f"weather.temperature_c must be in [-60, 60] C, got {self.temperature_c}")
        if not (0.0 <= self.pressure_hpa <= 1100.0):
            raise ValueError(f"weather.pressure_hpa must be in [0, 1100] hPa (0: no atmosphere), got {self.pressure_hpa}")
        if not (0.0 <= self.humidity_pct <= 100.0):
            raise ValueError(f"weather.humidity_pct must be in [0, 100] %, got {self.humidity_pct}")
        _positive(self, "wander_period_s")

    @classmethod
    def vacuum(cls) -> "WeatherModel":
        """No atmosphere (pressure 0: no refraction), constant."""
        return cls(pressure_hpa=0.0, drift_per_hour=(0.0, 0.0, 0.0), wander=(0.0, 0.0, 0.0))


@dataclass(frozen=True)
class WorldSettings:
    """Everything that defines a world (besides the seed).

    azimuth0_deg: astronomic azimuth of X_B at turntable 0 for a level table (deg).
    clock: "fast" (time moves only on sleep) or "realtime". eop: "iers" (hil.iers table) or
    "zero" (UT1-UTC = x_p = y_p = 0).
    """

    site: Site = CHANGCHUN
    start_utc: str = "2014-10-10T14:00:00Z"
    azimuth0_deg: float = 64.4367
    turntable: TurntableModel = field(default_factory=TurntableModel)
    platform: PlatformModel = field(default_factory=PlatformModel)
    weather: WeatherModel = field(default_factory=WeatherModel)
    clock: str = "fast"
    eop: str = "iers"

    def __post_init__(self):
        as_utc(self.start_utc)
        if self.clock not in ("fast", "realtime"):
            raise ValueError(f"world.clock must be 'fast' or 'realtime', got {self.clock!r}")
        if self.eop not in ("iers", "zero"):
            raise ValueError(f"world.eop must be 'iers' or 'zero', got {self.eop!r}")
        if not math.isfinite(self.azimuth0_deg):
            raise ValueError("world.azimuth0_deg must be finite (deg)")

    def with_(self, **changes) -> "WorldSettings":
        return replace(self, **changes)

    def still(self) -> "WorldSettings":
        """The same world with no drift, wander or vibration and constant weather."""
        p = replace(self.platform, drift_arcsec_per_hour=(0.0, 0.0, 0.0), wander_arcsec=(0.0, 0.0),
                    vibration_arcsec=(0.0, 0.0, 0.0))
        w = replace(self.weather, drift_per_hour=(0.0, 0.0, 0.0), wander=(0.0, 0.0, 0.0))
        return replace(self, platform=p, weather=w)


def site_settings(site: Site | None = None, **changes) -> WorldSettings:
    """The paper's field world moved to ``site`` (default :data:`CHANGCHUN`), ``changes`` applied.

    The night moves with the site: ``start_utc`` keeps the paper's local mean solar time
    (2014-10-10T14:00:00Z at Changchun's longitude, 22:22 local mean time) at the site's
    longitude, start = 14:00Z + (lambda_Changchun - lambda) / 15 h (to the second), so the local
    sidereal time, and with it the right ascension of the sky the cameras see, is the paper
    night's but for the sidereal rate's excess (0.66 s a degree of longitude). The cameras then
    look at the site's own sky: its declinations follow the astronomic latitude (a southern site
    sees southern stars). Changchun gives the default world exactly."""
    site = CHANGCHUN if site is None else site
    base = WorldSettings()
    shift_s = round((CHANGCHUN.lon_deg - site.lon_deg) / 15.0 * 3600.0)
    start = utc_iso(as_utc(base.start_utc) + timedelta(seconds=shift_s)) if shift_s else base.start_utc
    return replace(base, site=site, start_utc=start, **changes)


def _positive(obj, *names):
    for n in names:
        x = getattr(obj, n)
        if not (math.isfinite(x) and x > 0):
            raise ValueError(f"{type(obj).__name__}.{n} must be > 0, got {x!r}")


def _non_negative(obj, *names):
    for n in names:
        x = getattr(obj, n)
        if not (math.isfinite(x) and x >= 0):
            raise ValueError(f"{type(obj).__name__}.{n} must be >= 0, got {x!r}")


# ------------------------------------------------------------------------------------ the clock
class WorldClock(Clock):
    """The world's time line. ``fast``: time stands still until :meth:`sleep` moves it (a
    capture of 1000 one-second samples takes as long as the computing). ``realtime``: time runs
    with the computer's monotonic clock from ``start_utc``."""

    def __init__(self, start_utc, mode: str = "fast"):
        if mode not in ("fast", "realtime"):
            raise ValueError(f"clock mode must be 'fast' or 'realtime', got {mode!r}")
        self.start = as_utc(start_utc)
        self.mode = mode
        self._t = 0.0
        self._m0 = time.monotonic()

    def seconds(self) -> float:
        """Seconds since ``start`` (world time)."""
        if self.mode == "fast":
            return self._t
        return time.monotonic() - self._m0

    def now(self) -> datetime:
        return self.start + timedelta(seconds=self.seconds())

    def sleep(self, seconds: float) -> None:
        if not seconds > 0:
            return
        if self.mode == "fast":
            self._t += float(seconds)
        else:
            time.sleep(seconds)


# ----------------------------------------------------------------------------------- turntable
@dataclass(frozen=True)
class _Move:
    """One commanded move: motor from m0 to m1 starting at t0, table angle th0 at t0."""

    t0: float
    m0: float
    m1: float
    th0: float
    t_acc: float
    t_total: float
    v_peak: float


class TurntableMotion:
    """Motor and table angle as functions of world time (deg, s); see the module docstring."""

    def __init__(self, model: TurntableModel, phases: np.ndarray):
        self.model = model
        self.phases = np.asarray(phases, dtype=float)
        self.backlash = model.backlash_arcsec / 3600.0
        m = float(model.start_deg)
        m0 = m + 0.5 * self.backlash  # last approach from below: the table sits exactly at start_deg
        self._moves: list[_Move] = [_Move(-math.inf, m0, m0, m, 0.0, 0.0, 0.0)]

    def _profile(self, d: float) -> tuple[float, float, float]:
        """(t_acc, t_total, v_peak) of a trapezoidal move over |d| degrees."""
        a, vmax = self.model.accel_deg_s2, self.model.max_speed_deg_s
        dist = abs(d)
        if dist == 0.0:
            return 0.0, 0.0, 0.0
        if dist >= vmax * vmax / a:
            return vmax / a, dist / vmax + vmax / a, vmax
        t_acc = math.sqrt(dist / a)
        return t_acc, 2.0 * t_acc, a * t_acc

    def _move_at(self, t: float) -> _Move:
        for mv in reversed(self._moves):
            if mv.t0 <= t:
                return mv
        return self._moves[0]

    @staticmethod
    def _travel(mv: _Move, t: float, accel: float) -> float:
        """Distance (deg, >= 0) the motor has covered at time t within move mv."""
        tau = min(max(t - mv.t0, 0.0), mv.t_total)
        if mv.t_total == 0.0:
            return 0.0
        dist = abs(mv.m1 - mv.m0)
        t_acc, v = mv.t_acc, mv.v_peak
        if tau <= t_acc:
            return 0.5 * accel * tau * tau
        t_dec = mv.t_total - t_acc
        if tau <= t_dec:
            return 0.5 * accel * t_acc * t_acc + v * (tau - t_acc)
        rem = mv.t_total - tau
        return dist - 0.5 * accel * rem * rem

    def motor_deg(self, t: float) -> float:
        """Motor position (deg, unwrapped) at world time t."""
        mv = self._move_at(t)
        s = self._travel(mv, t, self.model.accel_deg_s2)
        return mv.m0 + math.copysign(s, mv.m1 - mv.m0)

    def table_deg(self, t: float) -> float:
        """True table angle (deg, unwrapped): the motor seen through the backlash."""
        mv = self._move_at(t)
        m = self.motor_deg(t)
        h = 0.5 * self.backlash
        return min(max(mv.th0, m - h), m + h)

    def moving(self, t: float) -> bool:
        mv = self._move_at(t)
        return mv.t0 <= t < mv.t0 + mv.t_total

    def done_at(self) -> float:
        """World time at which the last commanded move ends."""
        mv = self._moves[-1]
        return mv.t0 + mv.t_total

    def command(self, t: float, target_deg: float) -> float:
        """Start a move at time t of the *motor* to ``target_deg`` (modulo 360, the shorter
        way), as a controller that knows only its motor position does: the table ends half the
        backlash short of the target, on the side it came from. Returns the duration (s)."""
        if not math.isfinite(target_deg):
            raise ValueError(f"turntable target must be finite, got {target_deg!r}")
        if self._moves and t < self._moves[-1].t0:
            raise ValueError("turntable commands must come in time order")
        m_now = self.motor_deg(t)
        th_now = self.table_deg(t)
        m_target = m_now + (target_deg - m_now + 180.0) % 360.0 - 180.0
        t_acc, t_total, v = self._profile(m_target - m_now)
        # the current move is cut here: keep its state at t
        self._moves.append(_Move(t, m_now, m_target, th_now, t_acc, t_total, v))
        return t_total

    def encoder_deg(self, t: float) -> float:
        """Encoder reading (deg, [0, 360)): table angle + periodic error, quantised."""
        th = self.table_deg(t)
        err = 0.0
        for k, (amp, ph) in enumerate(zip(self.model.encoder_error_arcsec, self.phases), start=1):
            err += amp * math.sin(k * th * DEG + ph)
        reading = th + err / 3600.0
        res = self.model.encoder_resolution_arcsec / 3600.0
        if res > 0:
            reading = round(reading / res) * res
        return reading % 360.0


# ---------------------------------------------------------------------------------- true state
@dataclass(frozen=True)
class TrueState:
    """The world at one instant. Matrices map coordinates (``v_Y = R_X^Y v_X``).

    enu_to_body: R_ENU^B (astronomic ENU). body_to_level: R_B^a. itrs_to_body: R_ITRS^B.
    tilt_deg: true (rho, tau). azimuth_deg: astronomic azimuth of X_B; azimuth_geodetic_deg:
    A - eta tan(phi). turntable_deg: true table angle [0, 360). weather: temperature_c,
    pressure_hpa, humidity_pct. eop (property): the true Earth orientation, on demand.
    """

    utc: datetime
    t: float
    enu_to_body: np.ndarray
    body_to_level: np.ndarray
    itrs_to_body: np.ndarray
    tilt_deg: tuple[float, float]
    azimuth_deg: float
    azimuth_geodetic_deg: float
    turntable_deg: float
    motor_deg: float
    moving: bool
    weather: dict
    world: "World" = field(repr=False, compare=False, default=None)

    @property
    def eop(self) -> EOP:
        """True UT1-UTC (s) and polar motion (rad) at this instant (computed on demand)."""
        return self.world.earth_orientation(self.utc)

    def truth(self) -> dict:
        """The ``"truth"`` object of a samples.jsonl line (degrees; weather in its units)."""
        return {"utc": utc_iso(self.utc), "tilt_deg": [self.tilt_deg[0], self.tilt_deg[1]],
                "azimuth_deg": self.azimuth_deg, "azimuth_geodetic_deg": self.azimuth_geodetic_deg,
                "turntable_deg": self.turntable_deg, "weather": dict(self.weather)}


class World:
    """One simulated world; every random phase comes from ``seed``."""

    def __init__(self, settings: WorldSettings | None = None, seed: int = 0):
        self.settings = settings or WorldSettings()
        self.seed = int(seed)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x57A7E]))
        s = self.settings
        self.site = s.site
        self.clock = WorldClock(s.start_utc, s.clock)
        self.eop = EarthOrientation() if s.eop == "iers" else EarthOrientation.zero()
        n_enc = len(s.turntable.encoder_error_arcsec)
        self.turntable = TurntableMotion(s.turntable, rng.uniform(0, 2 * math.pi, n_enc))
        self._wander_phase = rng.uniform(0, 2 * math.pi, 2)
        self._vib_phase = rng.uniform(0, 2 * math.pi, (3, len(s.platform.vibration_hz)))
        self._weather_phase = rng.uniform(0, 2 * math.pi, 3)
        lat, lon = math.radians(s.site.astronomic_lat_deg), math.radians(s.site.astronomic_lon_deg)
        self.itrs_to_enu = itrs_to_enu(lat, lon)
        self._base = rot_z(math.pi / 2 - math.radians(s.azimuth0_deg))
        ax = s.turntable.axis_tilt_arcsec
        self._q = body_to_level(ax[0] * ARCSEC, ax[1] * ARCSEC).T
        pt = s.platform.tilt_arcsec
        self._p = body_to_level(pt[0] * ARCSEC, pt[1] * ARCSEC).T
        self._tan_phi = math.tan(math.radians(s.site.lat_deg))

    # --- time ------------------------------------------------------------------------------
    @property
    def start(self) -> datetime:
        return self.clock.start

    def t_of(self, utc) -> float:
        """World time (s since start) of a UTC (datetime or ISO string)."""
        return (as_utc(utc) - self.clock.start).total_seconds()

    def utc_of(self, t: float) -> datetime:
        return self.clock.start + timedelta(seconds=float(t))

    # --- parts of the state ----------------------------------------------------------------
    def platform_rotation(self, t: float) -> np.ndarray:
        """W(t): drift + wander + vibration as a rotation (body axes), radians."""
        p = self.settings.platform
        w = np.array(p.drift_arcsec_per_hour, dtype=float) * (t / 3600.0)
        w[:2] += np.array(p.wander_arcsec) * np.sin(2 * math.pi * t / p.wander_period_s + self._wander_phase)
        freqs = np.array(p.vibration_hz)
        w += np.array(p.vibration_arcsec) * np.sin(2 * math.pi * freqs[None, :] * t + self._vib_phase).sum(axis=1)
        return small_rotation(w * ARCSEC).T

    def enu_to_body(self, t: float, theta_deg: float | None = None) -> np.ndarray:
        """R_ENU^B at world time t (table angle from the turntable unless given, deg)."""
        th = self.turntable.table_deg(t) if theta_deg is None else theta_deg
        return self.platform_rotation(t) @ self._p @ rot_z(-math.radians(th)) @ self._q @ self._base

    def weather(self, t: float) -> dict:
        """True temperature (C), pressure (hPa), humidity (%) at world time t."""
        w = self.settings.weather
        base = np.array([w.temperature_c, w.pressure_hpa, w.humidity_pct])
        val = base + np.array(w.drift_per_hour) * (t / 3600.0)
        val += np.array(w.wander) * np.sin(2 * math.pi * t / w.wander_period_s + self._weather_phase)
        if w.pressure_hpa == 0.0:
            val[1] = 0.0
        return {"temperature_c": float(val[0]), "pressure_hpa": float(max(val[1], 0.0)),
                "humidity_pct": float(min(max(val[2], 0.0), 100.0))}

    def earth_orientation(self, utc) -> EOP:
        """True UT1-UTC (s) and polar motion (rad) at a UTC."""
        from hil.timescale import parse_utc

        return self.eop.at(*parse_utc(utc_iso(utc)))

    # --- the whole state -------------------------------------------------------------------
    def attitude(self, r_enu_b: np.ndarray) -> tuple[tuple[float, float], float, np.ndarray]:
        """(rho, tau) deg, astronomic azimuth of X_B (deg, [0, 360)) and R_B^a of R_ENU^B."""
        xb, yb = r_enu_b[0], r_enu_b[1]
        rho, tau = math.asin(xb[2]), math.asin(yb[2])
        az = math.atan2(xb[0], xb[1])
        r_b_a = rot_z(math.pi / 2 - az) @ r_enu_b.T
        return (math.degrees(rho), math.degrees(tau)), math.degrees(az) % 360.0, r_b_a

    def state(self, utc) -> TrueState:
        """The full true state at a UTC (datetime or ISO string)."""
        utc = as_utc(utc)
        t = self.t_of(utc)
        r_enu_b = self.enu_to_body(t)
        tilt, az, r_b_a = self.attitude(r_enu_b)
        az_geo = (az - self.site.eta_arcsec * self._tan_phi / 3600.0) % 360.0
        return TrueState(
            utc=utc, t=t, enu_to_body=r_enu_b, body_to_level=r_b_a, itrs_to_body=r_enu_b @ self.itrs_to_enu,
            tilt_deg=tilt, azimuth_deg=az, azimuth_geodetic_deg=az_geo,
            turntable_deg=self.turntable.table_deg(t) % 360.0, motor_deg=self.turntable.motor_deg(t),
            moving=self.turntable.moving(t), weather=self.weather(t), world=self)

    def now(self) -> TrueState:
        return self.state(self.clock.now())

    def reference_azimuth(self) -> dict:
        """Azimuth of X_B at turntable 0 (deg), astronomic and geodetic, with the fixed tilts
        only (no drift, wander or vibration)."""
        r = self._p @ self._q @ self._base
        _, az, _ = self.attitude(r)
        return {"azimuth_deg": az, "azimuth_geodetic_deg": (az - self.site.eta_arcsec * self._tan_phi / 3600.0) % 360.0}

    def describe(self) -> dict:
        """The world's settings as plain JSON-ready data (for session.json truth)."""
        out = asdict(self.settings)
        out["seed"] = self.seed
        return out

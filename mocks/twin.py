"""Build a whole digital twin: world, true device, sky and simulated devices, from one seed.

``build_twin(device, budget, world, seed)``:

1. the session's error draws from the budget (:mod:`hil.budget`): the inclinometer's fixed
   bias (``tilt.bias``), the refraction model error (``refraction.model``), the error of the
   deflection data handed to the solver (``deflection.xi/eta``), and the true device: the
   nominal device moved by the ``device.*`` calibration errors, its inclinometer bias moved by
   the session bias;
2. the :class:`mocks.world.World` (site, time, platform, weather, turntable);
3. the :class:`mocks.sky.Sky` of the true cameras;
4. :meth:`Twin.devices`: a :class:`drivers.base.DeviceSet` of simulated devices (one
   SimCamera per camera, SimInclinometer, SimMetSensor, SimTurntable, SimClock).

The twin is also the *truth source* of a capture (:mod:`hil.capture`): :meth:`session_truth`
for session.json and :meth:`sample_truth` for each line; :func:`capture_twin` records a session
folder from a twin that way. The solver sees only
:meth:`site_info` (geodetic site from "GPS" and the deflection *data*, true value plus the data
error) and :meth:`reference_info` (the surveyed azimuth of X_B at turntable 0).

Seeds: ``numpy.random.SeedSequence(seed)`` spawns independent streams for the world, the
session's error draws, the true device and each device, so changing one part does not change
the others' draws.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from datetime import timedelta
from pathlib import Path

import numpy as np

from drivers.base import DeviceSet
from hil.budget import Budget, load_budget
from hil.capture import CaptureResult, PlanStep, capture_session
from hil.device import Device, load_device, nominal_device
from hil.timescale import as_utc, utc_iso
from mocks.devices import SimCamera, SimClock, SimInclinometer, SimMetSensor, SimTurntable
from mocks.render import PSFModel, SensorModel
from mocks.sky import Sky
from mocks.world import World, WorldSettings


@dataclass(frozen=True)
class Faults:
    """Misbehaviour on demand (all off by default). Plain values, so a CLI or a test can set them.

    inclinometer_noise_scale, met_noise_scale: multiply the budget's noise (a noisy sensor).
    inclinometer_stuck_after, met_stuck_after: the sensor repeats its N-th reading forever.
    backlash_arcsec: turntable backlash (replaces the world's).
    hot_pixel_fraction: fraction of hot pixels of every camera's sensor.
    camera_clock_offset_s: error of every camera's time stamps (s), or {camera name: s}.
    timeout_every: {device name: k}: every k-th call to that device times out.
    """

    inclinometer_noise_scale: float = 1.0
    inclinometer_stuck_after: int | None = None
    met_noise_scale: float = 1.0
    met_stuck_after: int | None = None
    backlash_arcsec: float | None = None
    hot_pixel_fraction: float | None = None
    camera_clock_offset_s: float | dict = 0.0
    timeout_every: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict) -> "Faults":
        """From a mapping of the field names above; ValueError naming an unknown key."""
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ValueError(f"unknown fault(s) {bad}; known: {sorted(known)}")
        return cls(**d)

    def clock_offset(self, camera: str) -> float:
        off = self.camera_clock_offset_s
        return float(off.get(camera, 0.0)) if isinstance(off, dict) else float(off)


@dataclass(frozen=True)
class SessionDraws:
    """The budget's per-session draws (canonical units): inclinometer bias (deg, 2), refraction
    model error at 45 deg (arcsec), deflection data error (xi, eta) arcsec."""

    tilt_bias_deg: tuple[float, float]
    refraction_error_arcsec: float
    deflection_error_arcsec: tuple[float, float]


class Twin:
    """A digital twin: world, nominal and true device, sky, and its simulated devices.

    Build with :func:`build_twin`. ``devices()`` creates the device set once and returns the
    same objects afterwards (they share the world).
    """

    def __init__(self, nominal: Device, true_device: Device, world: World, sky: Sky, budget: Budget,
                 draws: SessionDraws, seed: int, faults: Faults, sensor: SensorModel, psf: PSFModel,
                 exposure_s: float, camera_options: dict):
        self.nominal = nominal
        self.true_device = true_device
        self.world = world
        self.sky = sky
        self.budget = budget
        self.draws = draws
        self.seed = seed
        self.faults = faults
        self.sensor = sensor
        self.psf = psf
        self.exposure_s = exposure_s
        self.camera_options = dict(camera_options)
        self._devices: DeviceSet | None = None

    # --- devices ---------------------------------------------------------------------------
    def devices(self) -> DeviceSet:
        """The simulated devices (created on first call)."""
        if self._devices is None:
            self._devices = self._make_devices()
        return self._devices

    def _make_devices(self) -> DeviceSet:
        f = self.faults
        tout = f.timeout_every
        sensor = self.sensor if f.hot_pixel_fraction is None else replace(self.sensor, hot_pixel_fraction=f.hot_pixel_fraction)
        cams = {}
        for i, (nom, true) in enumerate(zip(self.nominal.cameras, self.true_device.cameras)):
            cams[nom.name] = SimCamera(
                nom.name, self.world, self.sky, true, sensor=replace(sensor, seed=sensor.seed + i), psf=self.psf,
                exposure_s=self.exposure_s, seed=self.seed, number=i, clock_offset_s=f.clock_offset(nom.name),
                timeout_every=int(tout.get(nom.name, 0)), **self.camera_options)
        b = self.budget
        inc = SimInclinometer("inclinometer", self.world, b["tilt.noise"], self.true_device.inclinometer_bias_deg,
                              seed=self.seed, noise_scale=f.inclinometer_noise_scale,
                              stuck_after=f.inclinometer_stuck_after, timeout_every=int(tout.get("inclinometer", 0)))
        met = SimMetSensor("met", self.world, {"temperature": b["met.temperature"], "pressure": b["met.pressure"],
                                               "humidity": b["met.humidity"]},
                           seed=self.seed, noise_scale=f.met_noise_scale, stuck_after=f.met_stuck_after,
                           timeout_every=int(tout.get("met", 0)))
        table = SimTurntable("turntable", self.world, seed=self.seed, timeout_every=int(tout.get("turntable", 0)))
        return DeviceSet(cameras=cams, inclinometer=inc, met=met, turntable=table, clock=SimClock(self.world))

    # --- what the solver may see -----------------------------------------------------------
    def site_info(self) -> dict:
        """docs/formats.md ``site``: the geodetic site (as surveyed) and the deflection *data*
        (true deflection + the budget's data error), arcsec."""
        s = self.world.site
        dxi, deta = self.draws.deflection_error_arcsec
        return {"lat_deg": s.lat_deg, "lon_deg": s.lon_deg, "height_m": s.height_m,
                "dov_arcsec": [s.xi_arcsec + dxi, s.eta_arcsec + deta]}

    def reference_info(self) -> dict:
        """docs/formats.md ``reference``: the (geodetic) azimuth of X_B at turntable 0, deg."""
        return {"azimuth_deg": self.world.reference_azimuth()["azimuth_geodetic_deg"], "kind": "geodetic"}

    # --- truth (for scoring only) ----------------------------------------------------------
    def session_truth(self) -> dict:
        """session.json ``"truth"``: geodetic site with the true deflection, astronomic
        position, azimuth of X_B at turntable 0, the true device and the session's draws."""
        s = self.world.site
        ref = self.world.reference_azimuth()
        return {
            "site": s.as_dict(),
            "astronomic": {"lat_deg": s.astronomic_lat_deg, "lon_deg": s.astronomic_lon_deg},
            "azimuth_deg": ref["azimuth_deg"],
            "azimuth_geodetic_deg": ref["azimuth_geodetic_deg"],
            "device": self.true_device.to_dict(),
            "inclinometer_bias_deg": list(self.true_device.inclinometer_bias_deg),
            "session_draws": {"tilt_bias_deg": list(self.draws.tilt_bias_deg),
                              "refraction_error_arcsec": self.draws.refraction_error_arcsec,
                              "deflection_error_arcsec": list(self.draws.deflection_error_arcsec)},
            "faults": {k: v for k, v in vars(self.faults).items()},
            "seed": self.seed,
            "budget": self.budget.path or self.budget.name,
            "eop_file": self.world.eop.path,
            "start_utc": utc_iso(self.world.start),
            "world": self.world.describe(),
        }

    def sample_truth(self, utc) -> dict:
        """A line's ``"truth"`` at the instant ``utc`` as the devices' clock reports it (the
        SimClock's offset removed): true tilt, azimuth, weather and table angle."""
        clock = self.devices().clock
        offset = clock.offset_s if isinstance(clock, SimClock) else 0.0
        return self.world.state(as_utc(utc) - timedelta(seconds=offset)).truth()


def build_twin(device: Device | str | Path | None = None, budget: Budget | str | Path | None = None,
               world: WorldSettings | None = None, seed: int = 0, *, faults: Faults | None = None,
               sensor: SensorModel | None = None, psf: PSFModel | None = None, exposure_s: float = 0.15,
               mag_limit: float = 8.0, true_device: Device | None = None, camera_options: dict | None = None) -> Twin:
    """A twin of ``device`` (a Device, a device file, or None for the paper's nominal head).

    budget: Budget, budget file, or None for the paper's. world: WorldSettings (default: the
    paper's field site and night). seed: integer; everything random follows from it.
    true_device: use this true device instead of drawing one. camera_options: extra SimCamera
    keywords (zero_point_e_per_s, sky_e_per_px_s, gradient, cloud, cosmic_rays_per_frame,
    star_jitter_px).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    seed = int(seed)
    nominal = device if isinstance(device, Device) else (nominal_device() if device is None else load_device(device))
    budget = budget if isinstance(budget, Budget) else load_budget(budget)
    faults = faults or Faults()
    settings = world or WorldSettings()
    if faults.backlash_arcsec is not None:
        settings = replace(settings, turntable=replace(settings.turntable, backlash_arcsec=float(faults.backlash_arcsec)))
    ss_session, ss_device = np.random.SeedSequence([seed, 0xB0D6E7]).spawn(2)
    rng = np.random.default_rng(ss_session)
    bias = budget.tilt_bias_deg(rng)
    refr = float(budget.refraction_model_error_arcsec(rng))
    dov_err = budget.deflection_error_arcsec(rng)
    draws = SessionDraws((float(bias[0]), float(bias[1])), refr, (float(dov_err[0]), float(dov_err[1])))
    if true_device is None:
        true_device = budget.perturb_device(nominal, np.random.default_rng(ss_device), tilt_bias_deg=bias)
    if [c.name for c in true_device.cameras] != [c.name for c in nominal.cameras]:
        raise ValueError("true_device must have the same cameras (names, order) as the nominal device")
    w = World(settings, seed)
    sky = Sky(w, true_device.cameras, mag_limit=mag_limit, refraction_error_arcsec=refr)
    return Twin(nominal, true_device, w, sky, budget, draws, seed, faults, sensor or SensorModel(),
                psf or PSFModel(), float(exposure_s), camera_options or {})


def capture_twin(out, samples: int | None, plan: list[PlanStep] | None = None, progress=None, *,
                 twin=None, seed: int = 0, device_file=None, period_s: float = 1.0, overwrite: bool = False,
                 **twin_options) -> CaptureResult:
    """Capture from a digital twin (built from ``device_file`` and ``seed`` unless given),
    recording its truth, the site it reports and its reference azimuth."""
    twin = twin if twin is not None else build_twin(device_file, seed=seed, **twin_options)
    return capture_session(twin.devices(), out, samples, plan, progress, truth_source=twin,
                           device=twin.nominal, site=twin.site_info(), reference=twin.reference_info(),
                           period_s=period_s, overwrite=overwrite)

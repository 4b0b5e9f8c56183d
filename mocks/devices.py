"""Simulated devices: the interfaces of :mod:`drivers.base` implemented on the twin's world.

All devices read one :class:`mocks.world.World`, so readings taken at one instant agree with
each other and with :meth:`World.state` exactly as real ones would, errors included:

* :class:`SimCamera` renders the stars of :class:`mocks.sky.Sky` (TRUE device, true attitude,
  true weather) with :func:`mocks.render.render_frame` at the mid-point of the exposure;
* :class:`SimInclinometer` reads ``true tilt + bias + noise``: the bias is the true device's
  (nominal bias from the device file plus the session's bias error), the noise the budget's
  ``tilt.noise`` (Student t);
* :class:`SimMetSensor` reads the true weather plus the budget's ``met.*`` noise;
* :class:`SimTurntable` moves the world's turntable (trapezoidal profile, backlash) and reads
  its encoder (periodic error, resolution);
* :class:`SimClock` is the world's clock, optionally offset.

Faults are plain constructor parameters (the twin's :class:`mocks.twin.Faults` sets them):
``noise_scale`` (noisy sensor), ``stuck_after`` (a sensor that repeats its N-th reading
forever), ``clock_offset_s`` (a camera whose time stamps are off), ``sensor.hot_pixel_fraction``
(hot pixels), ``timeout_every`` (every k-th call raises :class:`DeviceTimeout`), and the
turntable's backlash in the world's :class:`TurntableModel`.

Random numbers: every device has its own generator from ``numpy.random.SeedSequence([seed,
device number])``; a camera draws each frame from ``SeedSequence([seed, device number, frame
number])``, so the same seed gives the same frames bit for bit whatever else is read.
"""

from __future__ import annotations

import math
from dataclasses import replace
from datetime import timedelta

import numpy as np

from drivers.base import (Camera, Clock, DeviceTimeout, EncoderReading, Frame, Inclinometer, MetReading,
                          MetSensor, NotConnected, TiltReading, Turntable)
from hil.budget import ErrorSource
from hil.timescale import utc_iso
from mocks.render import (DEFAULT_SKY_E_PER_PX_S, DEFAULT_ZERO_POINT_E_PER_S, CloudField, PSFModel, SensorModel,
                          magnitude_to_electrons, render_frame)


class _SimBase:
    """Shared parts: open/closed state, the timeout fault, the world clock."""

    def _sim_init(self, world, seed: int, number: int, timeout_every: int):
        if not (isinstance(timeout_every, int) and timeout_every >= 0):
            raise ValueError(f"timeout_every must be an integer >= 0, got {timeout_every!r}")
        self.world = world
        self.seed = int(seed)
        self.number = int(number)
        self.timeout_every = timeout_every
        self._calls = 0
        self._open = True
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.number]))

    def connect(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    @property
    def connected(self) -> bool:
        return self._open

    def _io(self, what: str) -> None:
        """Every I/O call: NotConnected if closed; the timeout fault on every k-th call."""
        if not self._open:
            raise self._error(NotConnected, f"{what}: device is closed")
        self._calls += 1
        if self.timeout_every and self._calls % self.timeout_every == 0:
            raise self._error(DeviceTimeout, f"{what}: no answer (simulated timeout, every {self.timeout_every} calls)")


class SimClock(Clock):
    """The world's clock as the capture host sees it, ``offset_s`` seconds off (s)."""

    def __init__(self, world, offset_s: float = 0.0):
        self.world = world
        self.offset_s = float(offset_s)

    def now(self):
        return self.world.clock.now() + timedelta(seconds=self.offset_s)

    def sleep(self, seconds: float) -> None:
        self.world.clock.sleep(seconds)


class SimCamera(_SimBase, Camera):
    """A star camera of the twin.

    true_camera: the hil.camera.Camera that really forms the image (the true device's).
    sky: the :class:`mocks.sky.Sky` (built for the true device's cameras). sensor, psf: render
    models (the sensor's size is set to the camera's resolution). zero_point_e_per_s: electrons/s
    of a magnitude-0 star. sky_e_per_px_s, gradient, cloud, cosmic_rays_per_frame: passed to
    render_frame. clock_offset_s: error of the camera's time stamps (s). star_jitter_px: extra
    Gaussian displacement of each star image per frame and axis (px), to inject the budget's
    centroid error on top of the rendered noise (0 = none).
    """

    exposure_range_s = (1e-4, 10.0)
    gain_range = (1.0, 64.0)

    def __init__(self, name: str, world, sky, true_camera, *, sensor: SensorModel | None = None,
                 psf: PSFModel | None = None, exposure_s: float = 0.15, gain: float = 1.0, seed: int = 0,
                 number: int = 0, zero_point_e_per_s: float = DEFAULT_ZERO_POINT_E_PER_S,
                 sky_e_per_px_s: float = DEFAULT_SKY_E_PER_PX_S, gradient=None, cloud: CloudField | None = None,
                 cosmic_rays_per_frame: float = 0.0, clock_offset_s: float = 0.0, star_jitter_px: float = 0.0,
                 timeout_every: int = 0):
        Camera.__init__(self, name, port=f"sim://camera/{name}")
        self._sim_init(world, seed, number, timeout_every)
        self.sky = sky
        self.true_camera = true_camera
        base = sensor if sensor is not None else SensorModel()
        self._sensor0 = replace(base, width=true_camera.width, height=true_camera.height)
        self.psf = psf if psf is not None else PSFModel()
        self.zero_point_e_per_s = float(zero_point_e_per_s)
        self.sky_e_per_px_s = float(sky_e_per_px_s)
        self.gradient = gradient
        self.cloud = cloud
        self.cosmic_rays_per_frame = float(cosmic_rays_per_frame)
        if not math.isfinite(clock_offset_s):
            raise ValueError(f"clock_offset_s must be finite (s), got {clock_offset_s!r}")
        self.clock_offset_s = float(clock_offset_s)
        if not (math.isfinite(star_jitter_px) and star_jitter_px >= 0):
            raise ValueError(f"star_jitter_px must be >= 0 (px), got {star_jitter_px!r}")
        self.star_jitter_px = float(star_jitter_px)
        self._exposure = self._check_range(exposure_s, self.exposure_range_s, "exposure", "s")
        self._gain = self._check_range(gain, self.gain_range, "gain", "(factor)")
        self._frames = 0
        self._trigger_t: float | None = None
        self.last_stars = None  # the StarField of the last frame (for tests and truth only)

    # --- settings ------------------------------------------------------------------------
    @property
    def resolution(self) -> tuple[int, int]:
        return (self.true_camera.width, self.true_camera.height)

    @property
    def sensor(self) -> SensorModel:
        """The sensor model at the current gain (e-/ADU divided by the gain factor)."""
        return replace(self._sensor0, gain_e_per_adu=self._sensor0.gain_e_per_adu / self._gain)

    def set_exposure(self, seconds: float) -> None:
        self._io("set_exposure")
        self._exposure = self._check_range(seconds, self.exposure_range_s, "exposure", "s")

    def set_gain(self, gain: float) -> None:
        self._io("set_gain")
        self._gain = self._check_range(gain, self.gain_range, "gain", "(factor)")

    # --- acquisition ---------------------------------------------------------------------
    def trigger(self) -> None:
        self._io("trigger")
        self._trigger_t = self.world.clock.seconds()

    def read_frame(self, timeout_s: float = 5.0) -> Frame:
        if not self._open:
            raise self._error(NotConnected, "read_frame: device is closed")
        if self._trigger_t is None:
            raise self._error(DeviceTimeout, f"read_frame: no exposure was triggered (waited {timeout_s} s)")
        t_mid = self._trigger_t + 0.5 * self._exposure
        self._trigger_t = None
        image, stars = self.render_at(t_mid, self._frames)
        self.last_stars = stars
        utc = self.world.utc_of(t_mid + self.clock_offset_s)
        sensor = self._sensor0
        meta = {"frame": self._frames, "e_per_adu": sensor.gain_e_per_adu / self._gain,
                "bias_adu": sensor.bias_adu, "adc_bits": sensor.bit_depth,
                "exposure_start_utc": utc_iso(utc - timedelta(seconds=0.5 * self._exposure)),
                "source": "digital twin"}
        self._frames += 1
        return Frame(self.name, image, utc, self._exposure, self._gain, sensor.bit_depth, meta)

    def render_at(self, t_mid: float, frame_number: int):
        """The image (uint16) and the :class:`mocks.sky.StarField` of an exposure centred on
        world time ``t_mid`` (s), drawn with the frame's own generator."""
        state = self.world.state(self.world.utc_of(t_mid))
        stars = self.sky.fields(state)[self.name]
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.number, int(frame_number)]))
        u, v = stars.u, stars.v
        if self.star_jitter_px > 0 and u.size:
            u = u + self.star_jitter_px * rng.standard_normal(u.size)
            v = v + self.star_jitter_px * rng.standard_normal(v.size)
        electrons = magnitude_to_electrons(stars.mag, self._exposure, self.zero_point_e_per_s)
        image = render_frame(u, v, electrons, self.sensor, self.psf, self._exposure, rng,
                             sky_e_per_px_s=self.sky_e_per_px_s, gradient=self.gradient, cloud=self.cloud,
                             cosmic_rays_per_frame=self.cosmic_rays_per_frame)
        return image, replace(stars, u=u, v=v)


class SimInclinometer(_SimBase, Inclinometer):
    """Two-axis inclinometer of the twin: ``reading = true tilt + bias + noise_scale * noise``.

    bias_deg: the sensor's true bias (rho, tau), deg. noise: the budget's ``tilt.noise``
    ErrorSource (arcsec, drawn per axis and reading). resolution_deg: output quantum (0 = none).
    stuck_after: after this many readings every reading repeats the last value (None = never).
    """

    def __init__(self, name: str, world, noise: ErrorSource, bias_deg=(0.0, 0.0), *, seed: int = 0,
                 number: int = 10, noise_scale: float = 1.0, resolution_deg: float = 0.0,
                 stuck_after: int | None = None, timeout_every: int = 0):
        Inclinometer.__init__(self, name, port=f"sim://inclinometer/{name}")
        self._sim_init(world, seed, number, timeout_every)
        self.noise = noise
        self.bias_deg = (float(bias_deg[0]), float(bias_deg[1]))
        _check_scale(noise_scale, "noise_scale")
        self.noise_scale = float(noise_scale)
        self.resolution_deg = float(resolution_deg)
        self.stuck_after = _check_stuck(stuck_after)
        self._count = 0
        self._last: tuple[float, float] | None = None

    def read(self, timeout_s: float = 1.0) -> TiltReading:
        self._io("read")
        utc = self.world.clock.now()
        if self.stuck_after is not None and self._count >= self.stuck_after and self._last is not None:
            value = self._last
        else:
            true = self.world.state(utc).tilt_deg
            err = self.noise_scale * self.noise.sample(self.rng, (2,)) / 3600.0
            raw = np.array(true) + np.array(self.bias_deg) + err
            if self.resolution_deg > 0:
                raw = np.round(raw / self.resolution_deg) * self.resolution_deg
            value = (float(raw[0]), float(raw[1]))
        self._count += 1
        self._last = value
        return TiltReading(value, utc, device=self.name)


class SimMetSensor(_SimBase, MetSensor):
    """Weather sensor of the twin: true weather + ``noise_scale`` times the budget's met noise.

    noise: dict with the budget's ``met.temperature``, ``met.pressure``, ``met.humidity``
    ErrorSources (C, hPa, %). stuck_after: as :class:`SimInclinometer`.
    """

    def __init__(self, name: str, world, noise: dict, *, seed: int = 0, number: int = 20,
                 noise_scale: float = 1.0, stuck_after: int | None = None, timeout_every: int = 0):
        MetSensor.__init__(self, name, port=f"sim://met/{name}")
        self._sim_init(world, seed, number, timeout_every)
        missing = {"temperature", "pressure", "humidity"} - set(noise)
        if missing:
            raise ValueError(f"met noise needs temperature, pressure and humidity sources; missing {sorted(missing)}")
        self.noise = noise
        _check_scale(noise_scale, "noise_scale")
        self.noise_scale = float(noise_scale)
        self.stuck_after = _check_stuck(stuck_after)
        self._count = 0
        self._last: tuple[float, float, float] | None = None

    def read(self, timeout_s: float = 1.0) -> MetReading:
        self._io("read")
        utc = self.world.clock.now()
        if self.stuck_after is not None and self._count >= self.stuck_after and self._last is not None:
            t, p, h = self._last
        else:
            w = self.world.weather(self.world.t_of(utc))
            k = self.noise_scale
            t = w["temperature_c"] + k * float(self.noise["temperature"].sample(self.rng))
            p = w["pressure_hpa"] + k * float(self.noise["pressure"].sample(self.rng))
            h = w["humidity_pct"] + k * float(self.noise["humidity"].sample(self.rng))
            if w["pressure_hpa"] == 0.0:
                p = 0.0  # vacuum world: the sensor reads no pressure at all
            p, h = max(p, 0.0), min(max(h, 0.0), 100.0)
        self._count += 1
        self._last = (t, p, h)
        return MetReading(t, p, h, utc, device=self.name)


class SimTurntable(_SimBase, Turntable):
    """The world's turntable behind the Turntable interface. ``settle_s``: time a move waits
    after the profile ends (s)."""

    def __init__(self, name: str, world, *, seed: int = 0, number: int = 30, settle_s: float = 0.2,
                 timeout_every: int = 0):
        Turntable.__init__(self, name, port=f"sim://turntable/{name}")
        self._sim_init(world, seed, number, timeout_every)
        self.settle_s = float(settle_s)
        self.tolerance_deg = 2.0 * (world.settings.turntable.backlash_arcsec
                                    + world.settings.turntable.encoder_resolution_arcsec
                                    + sum(abs(e) for e in world.settings.turntable.encoder_error_arcsec)) / 3600.0

    def move_to(self, angle_deg: float, wait: bool = True, timeout_s: float = 60.0) -> None:
        if not math.isfinite(float(angle_deg)):
            raise ValueError(f"turntable angle must be finite (deg), got {angle_deg!r}")
        self._io("move_to")
        clock = self.world.clock
        duration = self.world.turntable.command(clock.seconds(), float(angle_deg))
        if not wait:
            return
        if duration + self.settle_s > timeout_s:
            clock.sleep(timeout_s)
            raise self._error(DeviceTimeout, f"move_to({angle_deg}): still moving after {timeout_s} s "
                                             f"(the move takes {duration:.1f} s)")
        clock.sleep(duration + self.settle_s)

    def read_encoder(self) -> EncoderReading:
        self._io("read_encoder")
        utc = self.world.clock.now()
        t = self.world.t_of(utc)
        return EncoderReading(self.world.turntable.encoder_deg(t), utc, self.world.turntable.moving(t), self.name)

    def is_moving(self) -> bool:
        self._io("is_moving")
        return self.world.turntable.moving(self.world.clock.seconds())

    def home(self, wait: bool = True, timeout_s: float = 120.0) -> None:
        self.move_to(0.0, wait=wait, timeout_s=timeout_s)


def _check_scale(x, name: str) -> None:
    if not (isinstance(x, (int, float)) and math.isfinite(x) and x >= 0):
        raise ValueError(f"{name} must be a number >= 0, got {x!r}")


def _check_stuck(n):
    if n is None:
        return None
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"stuck_after must be None or an integer >= 1 (readings), got {n!r}")
    return n

"""Device interfaces of the suite: cameras, inclinometer, met sensor, turntable and clock.

Everything above ``drivers/`` (capture, calibration, field runner, checks) talks to hardware only
through these classes, in the spirit of PyMeasure's instruments and ophyd's devices: a small
object per device, methods that say their units, readings as plain dataclasses with a UTC time
stamp, and typed errors that name the device (and its port when there is one).

Units: angles in degrees, time in seconds and UTC (timezone-aware
``datetime``; a frame's time stamp is the *mid-point of its exposure*), temperature in degrees
Celsius, pressure in hPa, relative humidity in percent, images in ADU.

Tilt axes follow docs/conventions.md "Tilt": ``tilt_deg = (rho, tau)``, the angles of the body axes
X_B and Y_B above the horizontal plane, positive when the axis points up. An inclinometer
reports them *with* its bias; the device file's ``[inclinometer] bias_deg`` says how large it is
(reading = true tilt + bias).

Failure modes, shared by all devices (every error names the device):

* :class:`NotConnected` -- the device was never opened, was closed, or dropped off;
* :class:`DeviceTimeout` -- no complete answer within the call's timeout;
* :class:`ProtocolError` -- an answer arrived but cannot be parsed (wrong framing, garbage);
* :class:`ChecksumError` -- a :class:`ProtocolError` whose checksum or CRC is wrong;
* :class:`DeviceFault` -- the device answered and reports a fault (or returns values it marks
  as unavailable, e.g. a met sensor's NaN or 32767 sentinel).

Bad *arguments* (an exposure of -1 s, an angle of NaN) raise ``ValueError`` before anything is
sent. The real drivers live beside this module; :mod:`mocks.devices` implements these classes on
the digital twin's world.
"""

from __future__ import annotations

import abc
import math
import time
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Callable, Mapping

import numpy as np

from hil.errors import DeviceError
from hil.timescale import as_utc, utc_iso, utc_now

__all__ = [
    "DeviceError", "DeviceTimeout", "ProtocolError", "ChecksumError", "DeviceFault", "NotConnected",
    "Frame", "TiltReading", "MetReading", "EncoderReading",
    "Instrument", "Camera", "Inclinometer", "MetSensor", "Turntable", "Clock", "SystemClock",
    "DeviceSet", "as_utc", "utc_iso", "utc_now", "register_driver", "get_driver", "driver_names", "min_readings",
]


# --------------------------------------------------------------------------------------- errors
# DeviceError, the base of these, is hil.errors.DeviceError (the core catches it without
# importing the drivers); it is re-exported here.
class DeviceTimeout(DeviceError, TimeoutError):
    """No (complete) answer within the timeout of the call."""


class ProtocolError(DeviceError):
    """An answer that cannot be parsed: wrong framing, length, characters or values."""


class ChecksumError(ProtocolError):
    """A frame whose checksum or CRC does not match its contents."""


class DeviceFault(DeviceError):
    """The device answered and reports a fault, or marks a value as unavailable."""


class NotConnected(DeviceError, ConnectionError):
    """The device is not open (never connected, closed, or dropped off the bus)."""


def _is_number(x) -> bool:
    """True for a finite real number (not a string, not a bool)."""
    return (not isinstance(x, bool) and isinstance(x, (int, float, np.floating, np.integer))
            and math.isfinite(float(x)))


def _check_utc(value, what: str) -> None:
    if not isinstance(value, datetime) or value.tzinfo is None:
        raise ValueError(f"{what}: utc must be a timezone-aware datetime, got {value!r}")


# ------------------------------------------------------------------------------------- readings
@dataclass(frozen=True)
class Frame:
    """One exposure of one camera.

    camera: camera name (device file). image: (rows, columns) uint8 or uint16 array, ADU.
    utc: mid-point of the exposure (timezone-aware UTC). exposure_s: exposure the camera reports
    it used (s). gain: analogue gain factor (dimensionless, 1 = unity). bit_depth: bits of the
    ADC (8 to 16); fewer than 16 bits are stored MSB-aligned in uint16 words (a 12-bit code n
    reads 16 n), as machine-vision cameras deliver them. metadata: anything else the driver
    knows (sensor temperature in C, frame counter, e-/ADU, ...).
    """

    camera: str
    image: np.ndarray
    utc: datetime
    exposure_s: float
    gain: float = 1.0
    bit_depth: int = 16
    metadata: Mapping = field(default_factory=dict)

    def __post_init__(self):
        img = self.image
        if not isinstance(img, np.ndarray) or img.ndim != 2:
            raise ValueError(f"frame of camera '{self.camera}': image must be a 2-D array")
        if img.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"frame of camera '{self.camera}': pixels must be uint8 or uint16, got {img.dtype}")
        _check_utc(self.utc, f"frame of camera '{self.camera}'")
        if not (math.isfinite(self.exposure_s) and self.exposure_s > 0):
            raise ValueError(f"frame of camera '{self.camera}': exposure_s must be > 0 s, got {self.exposure_s}")

    @property
    def utc_iso(self) -> str:
        return utc_iso(self.utc)


@dataclass(frozen=True)
class TiltReading:
    """Both tilt axes of an inclinometer.

    tilt_deg: (rho, tau) in degrees as the sensor reports them (true tilt + sensor bias).
    utc: when the reading was taken. n: raw readings averaged into this one (1: a single one).
    sigma_deg: standard error of the average per axis (deg) when n > 1, else None.
    temperature_c: the sensor's own temperature (C) if it reports one. failed: readings of an
    average that failed and were left out; last_error: the last of their messages.
    """

    tilt_deg: tuple[float, float]
    utc: datetime
    device: str = ""
    n: int = 1
    sigma_deg: tuple[float, float] | None = None
    temperature_c: float | None = None
    failed: int = 0
    last_error: str | None = None

    def __post_init__(self):
        if len(self.tilt_deg) != 2 or not all(_is_number(x) for x in self.tilt_deg):
            raise ValueError(f"tilt reading of '{self.device}': tilt_deg must be two finite numbers (deg)")
        _check_utc(self.utc, f"tilt reading of '{self.device}'")


@dataclass(frozen=True)
class MetReading:
    """Weather at the head: temperature (C), pressure (hPa), relative humidity (%), with its UTC."""

    temperature_c: float
    pressure_hpa: float
    humidity_pct: float
    utc: datetime
    device: str = ""

    def __post_init__(self):
        for what in ("temperature_c", "pressure_hpa", "humidity_pct"):
            v = getattr(self, what)
            if not _is_number(v):
                raise ValueError(f"met reading of '{self.device}': {what} must be a finite number, got {v!r}")
        _check_utc(self.utc, f"met reading of '{self.device}'")

    def as_dict(self) -> dict:
        """The ``met`` object of a samples.jsonl line (docs/formats.md)."""
        return {"temperature_c": float(self.temperature_c), "pressure_hpa": float(self.pressure_hpa),
                "humidity_pct": float(self.humidity_pct)}


@dataclass(frozen=True)
class EncoderReading:
    """Turntable encoder: angle in degrees [0, 360), whether the table is moving, and the UTC."""

    angle_deg: float
    utc: datetime
    moving: bool = False
    device: str = ""

    def __post_init__(self):
        if not math.isfinite(self.angle_deg):
            raise ValueError(f"encoder reading of '{self.device}': angle_deg must be finite")
        _check_utc(self.utc, f"encoder reading of '{self.device}'")


# ----------------------------------------------------------------------------------- interfaces
class Instrument(abc.ABC):
    """What every device has: a name, where it is connected, open/close, a context manager.

    ``connect()`` opens the device (idempotent); it raises :class:`NotConnected` if the port
    cannot be opened, :class:`DeviceTimeout` if the device does not answer. ``close()`` never
    raises. Other methods raise :class:`NotConnected` when called on a closed device.
    """

    def __init__(self, name: str, port: str | None = None):
        if not isinstance(name, str) or not name:
            raise ValueError(f"a device needs a non-empty name, got {name!r}")
        self.name = name
        self.port = port

    def connect(self) -> None:
        """Open the device (no-op if already open)."""

    def close(self) -> None:
        """Release the device (no-op if already closed)."""

    @property
    def connected(self) -> bool:
        """True while the device is open."""
        return True

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def _error(self, cls: type[DeviceError], message: str) -> DeviceError:
        """An error of class ``cls`` naming this device and its port."""
        return cls(message, device=self.name, port=self.port)

    def __repr__(self) -> str:
        port = f", port={self.port!r}" if self.port else ""
        return f"{type(self).__name__}({self.name!r}{port})"


class Camera(Instrument):
    """A star camera with manual exposure and gain.

    The two-step ``trigger()`` / ``read_frame()`` lets a capture start the exposures of all
    cameras together (microseconds apart) and then collect the frames; ``capture()`` does both.
    """

    #: Shortest and longest exposure the camera accepts (s).
    exposure_range_s: tuple[float, float] = (1e-5, 30.0)
    #: Smallest and largest analogue gain factor it accepts.
    gain_range: tuple[float, float] = (1.0, 16.0)

    @property
    @abc.abstractmethod
    def resolution(self) -> tuple[int, int]:
        """(width, height) in pixels."""

    @property
    def exposure_s(self) -> float:
        """The exposure currently set (s). A driver keeps it in ``_exposure`` (its constructor
        and ``set_exposure`` set it) or overrides this property."""
        return self._exposure

    @property
    def gain(self) -> float:
        """The analogue gain currently set (dimensionless factor), kept in ``_gain`` like the
        exposure."""
        return self._gain

    @abc.abstractmethod
    def set_exposure(self, seconds: float) -> None:
        """Set the exposure (s). ValueError outside ``exposure_range_s``; DeviceFault if the
        camera refuses it; NotConnected if closed."""

    @abc.abstractmethod
    def set_gain(self, gain: float) -> None:
        """Set the analogue gain factor. ValueError outside ``gain_range``; DeviceFault if the
        camera refuses it; NotConnected if closed."""

    @abc.abstractmethod
    def trigger(self) -> None:
        """Start one exposure now. NotConnected if closed; DeviceFault if the camera cannot."""

    @abc.abstractmethod
    def read_frame(self, timeout_s: float = 5.0) -> Frame:
        """The frame of the last ``trigger()``, with its mid-exposure UTC.

        DeviceTimeout if it is not there within ``timeout_s`` seconds (or nothing was
        triggered); ProtocolError for a corrupt transfer; NotConnected if closed."""

    def capture(self, timeout_s: float = 5.0) -> Frame:
        """Trigger one exposure and return its frame (errors as ``trigger`` and ``read_frame``)."""
        self.trigger()
        return self.read_frame(timeout_s)

    @staticmethod
    def _check_range(value: float, lo_hi: tuple[float, float], what: str, unit: str) -> float:
        value = float(value)
        lo, hi = lo_hi
        if not (math.isfinite(value) and lo <= value <= hi):
            raise ValueError(f"{what} must be in [{lo}, {hi}] {unit}, got {value}")
        return value


class Inclinometer(Instrument):
    """A two-axis tilt sensor reporting (rho, tau) of the body axes X_B, Y_B (degrees)."""

    @abc.abstractmethod
    def read(self, timeout_s: float = 1.0) -> TiltReading:
        """One reading of both axes (deg, true tilt + bias). DeviceTimeout if no answer within
        ``timeout_s``; ProtocolError / ChecksumError for a bad answer; DeviceFault if the
        sensor reports one (e.g. out of range); NotConnected if closed."""

    #: Smallest resolution step of one reading (deg) the sensor's output format allows, or None
    #: when unknown; ``hil check`` compares it with the noise budget.
    resolution_deg: float | None = None

    def read_average(self, n: int, timeout_s: float = 1.0, min_n: int | None = None) -> TiltReading:
        """Mean of up to ``n`` readings with its standard error per axis (deg); ``utc`` is the
        mean of the readings' times.

        A reading that fails (a DeviceError) is left out and the average is taken over the ones
        that came: the result's ``n`` says how many, ``failed`` how many did not, ``last_error``
        the last failure. Fewer than ``min_n`` readings (default :func:`min_readings`, half of
        ``n`` rounded up: the standard error is then at most sqrt(2) times the planned one) raise
        the last error instead. ValueError for n < 1 or min_n outside 1..n.
        """
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        n = int(n)
        need = min_readings(n) if min_n is None else min_n
        if not isinstance(need, (int, np.integer)) or isinstance(need, bool) or not 1 <= need <= n:
            raise ValueError(f"min_n must be an integer in 1..{n}, got {min_n!r}")
        readings: list[TiltReading] = []
        last: DeviceError | None = None
        for _ in range(n):
            try:
                readings.append(self.read(timeout_s))
            except DeviceError as exc:
                last = exc
        if len(readings) < need:
            assert last is not None
            raise last
        got = len(readings)
        tilts = np.array([r.tilt_deg for r in readings], dtype=float)
        t0 = readings[0].utc
        mean_dt = float(np.mean([(r.utc - t0).total_seconds() for r in readings]))
        sigma = None
        if got > 1:
            se = tilts.std(axis=0, ddof=1) / math.sqrt(got)
            sigma = (float(se[0]), float(se[1]))
        mean = tilts.mean(axis=0)
        return TiltReading((float(mean[0]), float(mean[1])), t0 + timedelta(seconds=mean_dt),
                           device=self.name, n=got, sigma_deg=sigma, temperature_c=readings[-1].temperature_c,
                           failed=n - got, last_error=None if last is None else str(last))


def min_readings(n: int) -> int:
    """Fewest of ``n`` planned inclinometer readings a sample's tilt may be averaged from: half of
    them, rounded up (at least 1). The standard error of the mean of m >= n/2 readings is at most
    sqrt(n/m) <= sqrt(2) times that of n."""
    return max(1, (int(n) + 1) // 2)


class MetSensor(Instrument):
    """A weather sensor: temperature (C), pressure (hPa), relative humidity (%)."""

    @abc.abstractmethod
    def read(self, timeout_s: float = 1.0) -> MetReading:
        """One reading. DeviceTimeout if no answer within ``timeout_s``; ProtocolError /
        ChecksumError (e.g. a Modbus CRC) for a bad answer; DeviceFault if the sensor marks a
        value unavailable; NotConnected if closed."""


class Turntable(Instrument):
    """A rotary table turning the head about its (nearly vertical) axis; angles in degrees,
    increasing clockwise seen from above (so the azimuth of X_B grows with the angle)."""

    #: Settling tolerance (deg) that ``move_to`` promises between the target and the encoder.
    tolerance_deg: float = 0.01

    @abc.abstractmethod
    def move_to(self, angle_deg: float, wait: bool = True, timeout_s: float = 60.0) -> None:
        """Start a move to ``angle_deg`` (any real number; taken modulo 360 by the table) and,
        with ``wait``, return when it has stopped. ValueError for a non-finite angle;
        DeviceTimeout if it is still moving after ``timeout_s``; DeviceFault if the table
        reports a fault (limit, following error); NotConnected if closed."""

    @abc.abstractmethod
    def read_encoder(self) -> EncoderReading:
        """The encoder angle (deg, [0, 360)), whether the table moves, and the UTC. Errors:
        DeviceTimeout, ProtocolError / ChecksumError, NotConnected."""

    @abc.abstractmethod
    def is_moving(self) -> bool:
        """True while the table is moving. Errors as :meth:`read_encoder`."""

    @abc.abstractmethod
    def home(self, wait: bool = True, timeout_s: float = 120.0) -> None:
        """Move to the table's zero (home) position. Errors as :meth:`move_to`."""


class Clock(abc.ABC):
    """Where a capture gets the time from and how it waits. UTC, seconds."""

    @abc.abstractmethod
    def now(self) -> datetime:
        """The current UTC (timezone-aware)."""

    @abc.abstractmethod
    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` (>= 0; negative values return at once)."""

    def sleep_until(self, utc: datetime) -> None:
        """Wait until ``utc`` (returns at once if it has passed)."""
        self.sleep((as_utc(utc) - self.now()).total_seconds())


class SystemClock(Clock):
    """The computer's clock (``time.time``, i.e. UTC as well as the host keeps it)."""

    def now(self) -> datetime:
        return utc_now()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


# ----------------------------------------------------------------------------------- device set
@dataclass
class DeviceSet:
    """The devices of one head, as capture and the field runner use them.

    cameras: name -> Camera (names as in the device file). Any of the sensors may be None when
    the head has none; clock defaults to the system clock.
    """

    cameras: dict[str, Camera]
    inclinometer: Inclinometer | None = None
    met: MetSensor | None = None
    turntable: Turntable | None = None
    clock: Clock = field(default_factory=SystemClock)

    def instruments(self) -> list[Instrument]:
        """Every device of the set (cameras first)."""
        out: list[Instrument] = list(self.cameras.values())
        out += [d for d in (self.inclinometer, self.met, self.turntable) if d is not None]
        return out

    def connect(self) -> None:
        for d in self.instruments():
            d.connect()

    def close(self) -> None:
        for d in self.instruments():
            try:
                d.close()
            except Exception:  # close() must not raise; a broken driver must not stop the others
                pass

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.close()
        return False


# ------------------------------------------------------------------------------ driver registry
#: driver name (``[connections.NAME] driver = "..."``) -> factory(name, config, device) -> Instrument
_DRIVERS: dict[str, Callable] = {}


def register_driver(name: str):
    """Decorator registering a driver factory ``factory(name, config: dict, device) -> Instrument``
    under ``name`` (the ``driver`` key of a ``[connections.NAME]`` table)."""

    def deco(factory: Callable) -> Callable:
        _DRIVERS[name] = factory
        return factory

    return deco


def get_driver(name: str) -> Callable:
    """The factory registered as ``name``; KeyError listing the known drivers if none."""
    try:
        return _DRIVERS[name]
    except KeyError:
        raise KeyError(f"no driver '{name}' (known: {', '.join(sorted(_DRIVERS)) or 'none'})") from None


def driver_names() -> list[str]:
    """Names of the registered drivers."""
    return sorted(_DRIVERS)

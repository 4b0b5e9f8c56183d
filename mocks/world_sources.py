"""Back the wire-level emulators with a digital twin's world (:class:`mocks.twin.Twin`).

The emulators of :mod:`mocks.serial_emulators`, :mod:`mocks.modbus_emulators` and
:mod:`mocks.turntable_emulators` take value sources; these functions make them from a twin, so an
emulated inclinometer read through the real driver reports the same tilt the twin's frames show:

* :func:`tilt_source`: the world's true tilt (rho, tau) in degrees at the world clock's now
  (docs/conventions.md "Tilt"); the emulator adds :func:`tilt_bias_deg` (reading = true tilt + bias);
* :func:`met_source`: the world's true temperature (C), pressure (hPa), humidity (%) now;
* :func:`turntable`: a :class:`SimulatedTable` on the world's own turntable mechanics and clock,
  so a move commanded through the emulated controller turns the table the twin's cameras see.
  The world clock must run in real time (``WorldSettings(clock="realtime")``) for a driver that
  polls with the computer's clock; on a ``fast`` clock the table moves only when world time is
  advanced (``twin.devices().clock.sleep``).
"""

from __future__ import annotations

from typing import Callable

from mocks.serial_emulators import AgsEmulator, RionEmulator, SerialEmulator
from mocks.turntable_emulators import SimulatedTable

__all__ = ["tilt_source", "tilt_bias_deg", "met_source", "turntable", "inclinometer_emulator"]


def tilt_source(twin) -> Callable[[], tuple[float, float]]:
    """() -> the twin world's true (rho, tau) in degrees at ``twin.world.clock.now()``."""
    world = twin.world

    def source() -> tuple[float, float]:
        rho, tau = world.state(world.clock.now()).tilt_deg
        return float(rho), float(tau)

    return source


def tilt_bias_deg(twin) -> tuple[float, float]:
    """The true inclinometer bias (rho, tau) of the twin's true device (deg)."""
    b = twin.true_device.inclinometer_bias_deg
    return float(b[0]), float(b[1])


def met_source(twin) -> Callable[[], dict]:
    """() -> the twin world's true weather now: {"temperature_c", "pressure_hpa", "humidity_pct"}."""
    world = twin.world
    return lambda: world.weather(world.clock.seconds())


def turntable(twin) -> SimulatedTable:
    """A :class:`SimulatedTable` on ``twin.world.turntable`` and the world's clock (seconds)."""
    world = twin.world
    return SimulatedTable(motion=world.turntable, time_source=world.clock.seconds)


def inclinometer_emulator(twin, kind: str = "ags", **options) -> SerialEmulator:
    """An AGS (``"ags"``) or RION (``"rion"``) emulator reading the twin's true tilt + its bias."""
    classes = {"ags": AgsEmulator, "rion": RionEmulator}
    if kind not in classes:
        raise ValueError(f"kind must be one of {sorted(classes)}, got {kind!r}")
    return classes[kind](tilt_source(twin), bias_deg=tilt_bias_deg(twin), **options)

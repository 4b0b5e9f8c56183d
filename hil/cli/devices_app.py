"""``hil devices``: what the device file's ``[connections]`` configures, one reading, a stream.

* ``hil devices list``: every connection with its driver and port, and whether the device is
  found (its port opens) and answers (one reading succeeds); with ``--mock`` (or, without
  ``--real``, a device file without ``[connections]``) the digital twin's devices.
* ``hil devices read NAME``: one reading of device NAME (a connection name; with ``--mock`` also a
  twin device name: a camera name, ``inclinometer``, ``met``, ``turntable``).
* ``hil devices watch NAME [--count N] [--interval S]``: a reading every S seconds (on the
  devices' clock), N times (0: until Ctrl-C); a failed reading is reported and the watch goes on;
  a device that dropped off (NotConnected after its own retries) is closed and reconnected before
  the next reading, and the reconnect is reported.
* ``hil devices setup NAME``: the device's one-time set-up, where its driver has one (a stock
  Vaisala WXT536 is switched from its ASCII protocol to Modbus RTU, ``drivers/vaisala_ascii.py``).

``--mock-cameras`` takes the cameras from the digital twin and every other device from the
device file's connections: the sensors can be brought up (or tested against the emulators of
``python -m mocks.bench``) before the cameras are cabled.

Readings print as one line each, or one JSON object a line with ``--json``: ``{"device", "kind",
"utc", ...}`` with ``tilt_deg`` (deg), ``met`` (C, hPa, %), ``turntable_deg`` (deg) and
``moving``, or for a camera ``exposure_s``, ``shape`` [rows, columns], ``mean_adu``, ``max_adu``.
Exit codes: 0 ok; 1 a device did not answer; 2 bad input (device file, connection table, name).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from drivers.base import (Camera, DeviceError, DeviceSet, Inclinometer, Instrument, MetSensor, NotConnected,
                          SystemClock, Turntable)
from hil.cli.common import fail as _fail
from hil.cli.common import out as _out
from hil.cli.common import (SEED_DEFAULT, mock_cameras_mode, mock_real_option, print_json, register_drivers, say_devices,
                            sub_app, uses_twin)
from hil.errors import HilError
from hil.timescale import utc_iso

__all__ = ["devices_app", "reading_of", "kind_of", "DRIVER_MODULES", "hybrid_devices"]

devices_app = sub_app("The head's devices: configured connections, one reading, a stream of readings.")

#: Modules whose import registers the real drivers (the simulated ones register from the mocks
#: package: :func:`hil.cli.common.register_drivers`).
DRIVER_MODULES = ("drivers.inclinometer_ascii", "drivers.inclinometer_rion", "drivers.met_modbus",
                  "drivers.turntable_newport", "drivers.camera_opencv", "drivers.camera_depthai")
_KINDS = ((Camera, "camera"), (Inclinometer, "inclinometer"), (MetSensor, "met"), (Turntable, "turntable"))

DEVICE_OPT = typer.Option(None, "--device", "-d", help="Device file (TOML) with a [connections] table.")
MOCK_OPT = mock_real_option()
SEED_OPT = typer.Option(SEED_DEFAULT, "--seed", help="Seed of the twin.")
JSON_OPT = typer.Option(False, "--json", help="One JSON object per line.")
TIMEOUT_OPT = typer.Option(2.0, "--timeout", help="Timeout of one reading (s).")
MOCK_CAMERAS_OPT = typer.Option(False, "--mock-cameras", help="Cameras from the digital twin, the other devices "
                                                              "from the device file's connections.")


def _register_drivers() -> None:
    import importlib

    for mod in DRIVER_MODULES:
        importlib.import_module(mod)
    register_drivers()


def kind_of(inst: Instrument) -> str:
    """'camera', 'inclinometer', 'met', 'turntable' or 'device'."""
    return next((kind for cls, kind in _KINDS if isinstance(inst, cls)), "device")


def reading_of(inst: Instrument, timeout_s: float) -> dict:
    """One reading of ``inst`` as a JSON-ready dict (see the module docstring). DeviceError as
    the device raises it."""
    kind = kind_of(inst)
    out: dict = {"device": inst.name, "kind": kind}
    if kind == "inclinometer":
        r = inst.read(timeout_s)
        out.update(utc=utc_iso(r.utc), tilt_deg=[float(r.tilt_deg[0]), float(r.tilt_deg[1])])
    elif kind == "met":
        r = inst.read(timeout_s)
        out.update(utc=utc_iso(r.utc), met=r.as_dict())
    elif kind == "turntable":
        r = inst.read_encoder()
        out.update(utc=utc_iso(r.utc), turntable_deg=float(r.angle_deg), moving=bool(r.moving))
    elif kind == "camera":
        f = inst.capture(timeout_s)
        out.update(utc=utc_iso(f.utc), exposure_s=float(f.exposure_s), shape=[int(s) for s in f.image.shape],
                   mean_adu=round(float(np.mean(f.image)), 3), max_adu=int(np.max(f.image)))
    else:
        raise HilError(f"device '{inst.name}' ({type(inst).__name__}) has no reading this command knows")
    return out


def _text(reading: dict) -> str:
    head = f"{reading['device']:<14} {reading['kind']:<12} {reading.get('utc', ''):<26}"
    if "tilt_deg" in reading:
        rho, tau = reading["tilt_deg"]
        return f"{head} rho={rho:+.6f} tau={tau:+.6f} deg"
    if "met" in reading:
        m = reading["met"]
        return f"{head} T={m['temperature_c']:.2f} C  p={m['pressure_hpa']:.2f} hPa  RH={m['humidity_pct']:.1f} %"
    if "turntable_deg" in reading:
        return f"{head} angle={reading['turntable_deg']:.5f} deg{'  (moving)' if reading['moving'] else ''}"
    return (f"{head} {reading['shape'][1]}x{reading['shape'][0]} px  exposure={reading['exposure_s']:.4g} s  "
            f"mean={reading['mean_adu']:.1f} max={reading['max_adu']} ADU")


def _emit(obj: dict, as_json: bool, text: str | None = None) -> None:
    if as_json:
        print_json(obj)
    else:
        _out.print(text if text is not None else _text(obj))


def _load(device_file: Optional[Path]):
    """(Device or None, its [connections] table)."""
    if device_file is None:
        return None, {}
    from hil.device import load_device

    device = load_device(device_file)
    return device, dict(device.tables.get("connections", {}))


def _twin_devices(device_file, seed: int):
    """({name: twin device}, the twin clock)."""
    from hil.cli.common import open_devices

    devices, _ = open_devices(device_file, mock=True, seed=seed)
    return {d.name: d for d in devices.instruments()}, devices.clock


def _is_camera_table(table) -> bool:
    return isinstance(table, dict) and str(table.get("driver", "")).endswith("_camera")


def hybrid_devices(device, seed: int = 0) -> DeviceSet:
    """The twin's cameras (names of the device file's ``[[camera]]`` tables) with the device
    file's other connections (opened, not connected), on the system clock. HilError for a bad
    connection table."""
    from drivers.connections import open_connection

    _register_drivers()
    twins, _ = _twin_devices(device, seed)
    cams = {c.name: twins[c.name] for c in device.cameras if c.name in twins}
    single: dict = {}
    for name, table in dict(device.tables.get("connections", {})).items():
        if _is_camera_table(table):
            continue
        inst = open_connection(name, table, device)
        kind = kind_of(inst)
        if kind in single:
            raise HilError(f"connections.{name}: a second {kind} (the first is '{single[kind].name}')")
        single[kind] = inst
    return DeviceSet(cameras=cams, inclinometer=single.get("inclinometer"), met=single.get("met"),
                     turntable=single.get("turntable"), clock=SystemClock())


def _uses_twin(device, mock: Optional[bool], seed: int, mock_cameras: bool) -> bool:
    """:func:`hil.cli.common.uses_twin` for a ``hil devices`` command, said on stderr."""
    twin = uses_twin(mock_cameras_mode(mock, mock_cameras), device, "--mock-cameras" if mock_cameras else "--real")
    say_devices(twin, device, mock, seed if twin or mock_cameras else None, mock_cameras=mock_cameras)
    return twin


def _resolve(name: str, device_file, mock: Optional[bool], seed: int, mock_cameras: bool = False):
    """(instrument, clock) for NAME: a real connection, or the twin's device (by name, or by the
    kind of the connection NAME)."""
    from drivers.connections import open_connection

    _register_drivers()
    device, connections = _load(device_file)
    twin = _uses_twin(device, mock, seed, mock_cameras)
    if mock_cameras and _is_camera_table(connections.get(name)):
        twins, clock = _twin_devices(device, seed)
        if name in twins:
            return twins[name], clock
    if twin:
        twins, clock = _twin_devices(device, seed)
        if name in twins:
            return twins[name], clock
        if name in connections:
            kind = kind_of(open_connection(name, connections[name], device))
            same = [d for d in twins.values() if kind_of(d) == kind]
            if kind != "camera" and same:
                return same[0], clock
        raise HilError(f"no device '{name}' in the twin (known: {', '.join(twins)})")
    if name not in connections:
        raise HilError(f"no connection '{name}' in the device file (configured: {', '.join(connections) or 'none'})")
    return open_connection(name, connections[name], device), SystemClock()


@contextlib.contextmanager
def _connected(inst: Instrument):
    """``inst`` connected for a command: a DeviceError that leaves the block (or the connect)
    ends the command (exit 1); the device is closed however the block ends."""
    try:
        inst.connect()
        yield inst
    except DeviceError as exc:
        _fail(exc, 1)
    finally:
        inst.close()


def _resolve_or_exit(name: str, device_file, mock: Optional[bool], seed: int, mock_cameras: bool):
    """:func:`_resolve` for a command: a bad device file, connection or name ends it (exit 2)."""
    try:
        return _resolve(name, device_file, mock, seed, mock_cameras)
    except HilError as exc:
        _fail(exc, 2)


# ------------------------------------------------------------------------------ commands
@devices_app.command("list")
def list_devices(device_file: Optional[Path] = DEVICE_OPT, mock: Optional[bool] = MOCK_OPT, seed: int = SEED_OPT,
                 json_out: bool = JSON_OPT, timeout_s: float = TIMEOUT_OPT, mock_cameras: bool = MOCK_CAMERAS_OPT):
    """Every configured device: driver, port, found (port opens), answers (one reading works)."""
    from drivers.connections import open_connection

    try:
        _register_drivers()
        device, connections = _load(device_file)
        rows = []
        if _uses_twin(device, mock, seed, mock_cameras):
            twins, _ = _twin_devices(device, seed)
            for inst in twins.values():
                rows.append(_probe(inst, "twin", inst.port, timeout_s))
        else:
            twins = _twin_devices(device, seed)[0] if mock_cameras else {}
            for name, table in connections.items():
                if mock_cameras and _is_camera_table(table) and name in twins:
                    rows.append(_probe(twins[name], "twin", twins[name].port, timeout_s))
                    continue
                driver = table.get("driver") if isinstance(table, dict) else None
                port = table.get("port") if isinstance(table, dict) else None
                try:
                    inst = open_connection(name, table, device)
                except HilError as exc:
                    rows.append({"device": name, "driver": driver, "port": port, "kind": None, "found": False,
                                 "answers": False, "status": f"misconfigured: {exc}"})
                    continue
                rows.append(_probe(inst, driver, port, timeout_s))
    except HilError as exc:
        _fail(exc, 2)
    for r in rows:
        _emit(r, json_out, f"{r['device']:<14} {str(r['kind']):<12} {str(r['driver']):<18} {str(r['port']):<34} {r['status']}")
    if any(str(r["status"]).startswith("misconfigured") for r in rows):
        raise typer.Exit(2)
    if not all(r["answers"] for r in rows):
        raise typer.Exit(1)


def _probe(inst: Instrument, driver, port, timeout_s: float) -> dict:
    row = {"device": inst.name, "driver": driver, "port": port, "kind": kind_of(inst), "found": False,
           "answers": False}
    try:
        inst.connect()
        row["found"] = True
        reading = reading_of(inst, timeout_s)
        row.update(answers=True, status="answers", reading=reading)
    except (DeviceError, HilError) as exc:
        row["status"] = ("found, no answer: " if row["found"] else "not found: ") + str(exc)
    finally:
        inst.close()
    return row


@devices_app.command("read")
def read_device(name: str = typer.Argument(..., help="Connection (or twin device) name."),
                device_file: Optional[Path] = DEVICE_OPT, mock: Optional[bool] = MOCK_OPT, seed: int = SEED_OPT,
                json_out: bool = JSON_OPT, timeout_s: float = TIMEOUT_OPT, mock_cameras: bool = MOCK_CAMERAS_OPT):
    """One reading of device NAME."""
    inst, _ = _resolve_or_exit(name, device_file, mock, seed, mock_cameras)
    with _connected(inst):
        _emit(reading_of(inst, timeout_s), json_out)


@devices_app.command("watch")
def watch_device(name: str = typer.Argument(..., help="Connection (or twin device) name."),
                 count: int = typer.Option(0, "--count", "-n", min=0, help="Readings to take (0: until Ctrl-C)."),
                 interval_s: float = typer.Option(1.0, "--interval", min=0.0, help="Seconds between readings."),
                 device_file: Optional[Path] = DEVICE_OPT, mock: Optional[bool] = MOCK_OPT, seed: int = SEED_OPT,
                 json_out: bool = JSON_OPT, timeout_s: float = TIMEOUT_OPT, mock_cameras: bool = MOCK_CAMERAS_OPT):
    """Stream readings of device NAME; a failed reading is reported and the watch goes on, a device
    that dropped off is reconnected."""
    inst, clock = _resolve_or_exit(name, device_file, mock, seed, mock_cameras)
    failures = 0
    k = 0
    try:
        with _connected(inst):
            while count == 0 or k < count:
                if k:
                    clock.sleep(interval_s)
                k += 1
                if not inst.connected and not _reconnect(inst, name, json_out):
                    failures += 1
                    continue
                try:
                    _emit(reading_of(inst, timeout_s), json_out)
                except DeviceError as exc:
                    failures += 1
                    _emit({"device": name, "error": str(exc), "error_type": type(exc).__name__}, json_out,
                          f"{name:<14} [red]{type(exc).__name__}:[/] {exc}")
                    if isinstance(exc, NotConnected):
                        inst.close()  # reopened before the next reading
    except KeyboardInterrupt:
        pass
    if failures:
        raise typer.Exit(1)


def _reconnect(inst: Instrument, name: str, json_out: bool) -> bool:
    """Close and reopen ``inst``; report the outcome; True if it is connected again."""
    inst.close()
    try:
        inst.connect()
    except DeviceError as exc:
        _emit({"device": name, "error": f"reconnect failed: {exc}", "error_type": type(exc).__name__}, json_out,
              f"{name:<14} [red]reconnect failed:[/] {exc}")
        return False
    _emit({"device": name, "event": "reconnected", "port": inst.port}, json_out,
          f"{name:<14} reconnected ({inst.port})")
    return True


@devices_app.command("setup")
def setup_device(name: str = typer.Argument(..., help="Connection name."),
                 device_file: Optional[Path] = DEVICE_OPT, timeout_s: float = TIMEOUT_OPT):
    """The device's one-time set-up (e.g. a stock WXT536 switched from ASCII to Modbus RTU)."""
    try:
        if device_file is None:
            raise HilError("give the device file (--device) whose connection NAME to set up")
        if not _load(device_file)[1]:
            raise HilError(f"{device_file} has no [connections] table: no real device to set up")
        inst, _ = _resolve(name, device_file, False, SEED_DEFAULT)
        setup = getattr(inst, "setup_device", None)
        if not callable(setup):
            raise HilError(f"device '{name}' ({type(inst).__name__}) has no set-up step: it works as shipped")
        lines = setup(timeout_s=timeout_s)
    except (HilError, ValueError) as exc:
        _fail(exc, 2)
    except DeviceError as exc:
        _fail(exc, 1)
    for line in lines:
        _out.print(f"{name}: {line}", highlight=False)
    _out.print(f"{name}: set up; check it with `hil devices read {name}`", highlight=False)

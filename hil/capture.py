"""Capture samples from any set of devices into a session folder (docs/formats.md).

:func:`capture_session` talks to the head only through the interfaces of :mod:`drivers.base`
(a :class:`drivers.base.DeviceSet`, passed in: this module imports no driver), so the same code
records from the digital twin, from the wire-level emulators and from real hardware. Its loop,
:func:`acquire`, is also the field runner's and the calibration capture's (they differ in what
they do with each sample, and the calibration in its schedule). Per sample, at ``period_s``
intervals of the devices' clock:

1. (plan) move the turntable to the step's angle and wait for it to settle
   (:func:`move_turntable`, the field runner's move too: a failed move is recorded, the
   turntable reconnected, and the next sample tries the move again);
2. trigger every camera (their exposures start together), read the inclinometer, the met
   sensor and the turntable encoder, then collect the frames;
3. write the frames and the line with :class:`hil.session.SessionWriter` (each line is on disk
   when the call returns). A device that fails leaves ``null`` in the line and a message in
   its ``"errors"`` list; the capture goes on.

The line's ``"utc"`` is the mid-exposure time stamp of the first frame (as the camera reports
it; each camera's own is in ``"frame_utc"``), or the clock's time when no frame came.

With a ``truth_source`` (the twin, :class:`mocks.twin.Twin`) session.json gets its
``session_truth()`` as ``"truth"`` and each line ``sample_truth(utc)`` as ``"truth"``, evaluated
at the instant the exposures were centred on as the devices' clock knew it (trigger time +
half the exposure). Tools that solve must not read either.

A plan is a list of :class:`hil.plan.PlanStep` (the plan file format and its one reader are
:mod:`hil.plan`); ``samples`` (the total) cycles through the plan, without it the plan runs once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Callable

from hil.device import Device
from hil.errors import DeviceError
from hil.plan import PlanFileError, PlanStep, expand_plan, load_plan  # noqa: F401  (the capture's plan API)
from hil.session import SessionWriter
from hil.timescale import utc_iso


@dataclass
class CaptureResult:
    """What a capture did: folder, samples written, per-sample error messages, wall time (s)."""

    folder: Path
    samples: int
    errors: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0


def call_device(errors: list[str], what: str, fn) -> tuple[bool, object]:
    """(True, result) or (False, None) with the error appended to ``errors``. Drivers raise
    DeviceError; anything else a driver lets out (a bug, an OS error) is recorded with its type
    the same way, so that one bad call cannot end a night's session."""
    try:
        return True, fn()
    except DeviceError as exc:
        errors.append(f"{what}: {exc}")
    except (KeyboardInterrupt, SystemExit):
        raise
    except Exception as exc:  # see the docstring: recorded, the session goes on
        errors.append(f"{what}: {type(exc).__name__}: {exc}")
    return False, None


def reconnect(device) -> str:
    """Close and reopen a device; '' on success, else the error text."""
    try:
        device.close()
    except Exception as exc:  # close() must not raise; a broken driver's close must not end the session
        return f"close failed: {exc}"
    try:
        device.connect()
    except (KeyboardInterrupt, SystemExit):
        raise
    except Exception as exc:  # any failure to reopen is reported in the line; the next sample retries
        return str(exc) if isinstance(exc, DeviceError) else f"{type(exc).__name__}: {exc}"
    return ""


def move_turntable(turntable, angle_deg: float, errors: list[str], *, timeout_s: float) -> bool:
    """Move ``turntable`` to ``angle_deg`` (deg) and wait for it (at most ``timeout_s`` s); True
    when it got there. A failed move is appended to ``errors``, the turntable is closed and
    reopened (:func:`reconnect`, also recorded) and False is returned: the caller keeps its idea
    of the current angle, so its next sample tries the move again."""
    ok, _ = call_device(errors, "turntable", lambda: turntable.move_to(angle_deg, wait=True, timeout_s=timeout_s))
    if not ok:
        problem = reconnect(turntable)
        errors.append(f"{turntable.name}: reconnected" if not problem else f"{turntable.name}: reconnect failed: {problem}")
    return ok


def read_devices(devices, index: int, *, tilt_reads: int = 1, frame_timeout_s: float = 5.0):
    """Read every device once around one exposure.

    All cameras are triggered together; while they expose, the inclinometer is read
    ``tilt_reads`` times (averaged over the readings that came, at least half of them:
    :meth:`drivers.base.Inclinometer.read_average`; ``tilt_n`` says how many), then the
    met sensor and the encoder; then the frames are collected. Returns (line without frames,
    frames {camera: image or None}, trigger instant, exposure centre instant, names of the
    devices that failed). The line's ``utc`` is the first frame's mid-exposure stamp (or trigger
    + half the exposure when no frame came); device errors go into its ``"errors"``.
    """
    errors: list[str] = []
    failed: list[str] = []
    t_trigger = devices.clock.now()
    triggered = {}
    for name, cam in devices.cameras.items():
        triggered[name] = call_device(errors, f"camera {name}", cam.trigger)[0]
        if not triggered[name]:
            failed.append(name)

    def read(what, device, fn):
        ok, value = call_device(errors, what, fn)
        if not ok:
            failed.append(device.name)
        return value

    tilt = met = enc = None
    inc = devices.inclinometer
    if inc is not None:
        tilt = read("inclinometer", inc, (lambda: inc.read_average(tilt_reads)) if tilt_reads > 1 else inc.read)
        if tilt is not None and tilt.failed:
            errors.append(f"inclinometer: warning: {tilt.n} of {tilt_reads} readings averaged ({tilt.last_error})")
    if devices.met is not None:
        met = read("met", devices.met, devices.met.read)
    if devices.turntable is not None:
        enc = read("turntable", devices.turntable, devices.turntable.read_encoder)
    frames, frame_utc, exposure = {}, {}, {}
    for name, cam in devices.cameras.items():
        fr = None
        if triggered[name]:
            ok, fr = call_device(errors, f"camera {name}", lambda c=cam: c.read_frame(frame_timeout_s))
            if not ok and name not in failed:
                failed.append(name)
        frames[name] = None if fr is None else fr.image
        frame_utc[name] = None if fr is None else fr.utc_iso
        exposure[name] = None if fr is None else fr.exposure_s
    first = next((u for u in frame_utc.values() if u is not None), None)
    exposures = [c.exposure_s for c in devices.cameras.values()]
    centre = t_trigger + timedelta(seconds=0.5 * (sum(exposures) / len(exposures) if exposures else 0.0))
    line = {
        "sample": index,
        "utc": first if first is not None else utc_iso(centre),
        "tilt_deg": None if tilt is None else [float(tilt.tilt_deg[0]), float(tilt.tilt_deg[1])],
        "tilt_n": None if tilt is None else int(tilt.n),
        "tilt_sigma_deg": None if tilt is None or tilt.sigma_deg is None else [float(x) for x in tilt.sigma_deg],
        "met": None if met is None else met.as_dict(),
        "turntable_deg": None if enc is None else float(enc.angle_deg),
        "frame_utc": frame_utc,
        "exposure_s": exposure,
    }
    if errors:
        line["errors"] = errors
    return line, frames, t_trigger, centre, failed


def take_sample(devices, index: int, *, tilt_reads: int = 1, frame_timeout_s: float = 5.0):
    """:func:`read_devices` as (line without frames, frames, exposure centre instant)."""
    line, frames, _, centre, _ = read_devices(devices, index, tilt_reads=tilt_reads, frame_timeout_s=frame_timeout_s)
    return line, frames, centre


@dataclass
class Acquired:
    """One step of :func:`acquire`: the step's index in ``angles`` and its plan angle, the
    sample's index, how the step's move went (``None``: no move; True: got there; False:
    failed, the messages are in ``move_errors`` and, when a sample was taken, also first in the
    line's ``"errors"``), and what :func:`read_devices` returned; ``line`` is None for a step
    spent on a failed move (``positions`` given). ``t_scheduled``: the instant the sample was
    due on the devices' clock (the trigger is at or after it)."""

    step: int
    angle: float | None
    index: int
    moved: bool | None
    move_errors: list[str]
    t_scheduled: object
    line: dict | None = None
    frames: dict | None = None
    t_trigger: object = None
    centre: object = None
    failed: list[str] = field(default_factory=list)


def acquire(devices, angles, *, period_s: float, turntable=None, tilt_reads: int = 1, frame_timeout_s: float = 5.0,
            move_timeout_s: float = 120.0, first: int = 0, t_start=None, wait_until=None, stopped=None,
            starting=None, positions=None, dwell_s: float = 0.0):
    """The acquisition loop of hil capture, the field runner and the calibration capture: per
    step of ``angles`` (the plan angle of each sample, None: no move), move, wait for the
    sample's instant, read the devices (:func:`read_devices`), and yield an :class:`Acquired`
    to the caller, which writes or queues it. Samples are ``period_s`` apart on the devices'
    clock from ``t_start`` (default: now); sample indices count from ``first``.

    The move (:func:`move_turntable`, only with a ``turntable``): at each change of angle, and
    again at the next step while it has not got there. Two schedules:

    - ``positions`` None (a sample plan: hil capture, the field runner): after a move the
      schedule goes on (from now if the move made it late); a step whose move failed still
      reads the devices, with the move's messages first in its ``"errors"``.
    - ``positions`` (one key per step, e.g. the calibration plan's position index: a new key
      moves even to the same angle): after a move that got there, wait ``dwell_s`` and restart
      the schedule at that instant; a step whose move failed reads nothing, it waits out its
      period (the next step tries again) and is yielded with ``line`` None.

    wait_until(t) -> bool waits for instant ``t`` (default: the clock's ``sleep_until``), False
    ends the loop; stopped() -> bool is asked before each step (True ends the loop), then
    starting(index) is told the index of the sample the step takes.
    """
    clock = devices.clock
    if wait_until is None:
        def wait_until(t):
            clock.sleep_until(t)
            return True
    period = timedelta(seconds=period_s)
    current = None
    t_next = clock.now() if t_start is None else max(clock.now(), t_start)
    index = first
    for j, angle in enumerate(angles):
        if stopped is not None and stopped():
            return
        if starting is not None:
            starting(index)
        key = angle if positions is None else positions[j]
        moved, move_errors = None, []
        if turntable is not None and angle is not None and key != current:
            moved = move_turntable(turntable, angle, move_errors, timeout_s=move_timeout_s)
            if moved:
                current = key
            if positions is None:
                t_next = max(t_next, clock.now())
            elif moved:
                clock.sleep(dwell_s)
                t_next = clock.now()
            else:  # the step is spent on the failed move: no sample, the next step tries again
                t_next = max(t_next, clock.now()) + period
                yield Acquired(j, angle, index, moved, move_errors, t_next)
                if not wait_until(t_next):
                    return
                continue
        if not wait_until(t_next):
            return
        line, frames, t_trigger, centre, failed = read_devices(devices, index, tilt_reads=tilt_reads,
                                                               frame_timeout_s=frame_timeout_s)
        if move_errors:
            line["errors"] = move_errors + line.get("errors", [])
        yield Acquired(j, angle, index, moved, move_errors, t_next, line, frames, t_trigger, centre, failed)
        index += 1
        t_next = t_next + period


def capture_session(devices, out, samples: int | None, plan: list[PlanStep] | None = None,
                    progress: Callable[[int, int, dict], None] | None = None, truth_source=None, *,
                    device: Device | None = None, device_file=None, site: dict | None = None,
                    reference: dict | None = None, period_s: float = 1.0, overwrite: bool = False,
                    move_timeout_s: float = 120.0) -> CaptureResult:
    """Record ``samples`` samples (or one pass of ``plan``) from ``devices`` into folder ``out``.

    device / device_file: the device file recorded in session.json (a Device is saved as
    ``device.toml`` in the folder). site, reference: docs/formats.md objects for session.json (a
    twin gives them with ``site_info()`` / ``reference_info()``). period_s: time between
    samples on the devices' clock (s). progress(done, total, line) is called after each sample.
    truth_source: an object with ``session_truth() -> dict`` and ``sample_truth(utc) -> dict``.
    Raises hil.errors.SessionError for an unusable folder, ValueError for bad arguments;
    device failures do not raise (they are recorded per sample).
    """
    if not (period_s >= 0):
        raise ValueError(f"period_s must be >= 0 (s), got {period_s!r}")
    angles = expand_plan(plan, samples)
    if plan is not None and devices.turntable is None:
        raise ValueError("a plan moves the turntable, but the device set has none")
    wall0 = time.perf_counter()
    truth = truth_source.session_truth() if truth_source is not None else None
    writer = SessionWriter(out, device=device, device_file=device_file, site=site, reference=reference,
                           truth=truth, extra={"capture": {"samples": len(angles), "period_s": period_s,
                                                           "cameras": list(devices.cameras)}},
                           overwrite=overwrite, frame_workers=2)
    result = CaptureResult(Path(out), 0)
    try:
        for got in acquire(devices, angles, period_s=period_s, turntable=devices.turntable,
                           move_timeout_s=move_timeout_s):
            k, line = got.index, got.line
            if got.angle is not None:
                line["plan_turntable_deg"] = got.angle
            if truth_source is not None:
                line["truth"] = truth_source.sample_truth(got.centre)
            writer.append(line, got.frames)
            result.samples += 1
            result.errors.extend(f"sample {k}: {e}" for e in line.get("errors", []))
            if progress is not None:
                progress(k + 1, len(angles), line)
    finally:
        writer.close()
        result.elapsed_s = time.perf_counter() - wall0
    return result

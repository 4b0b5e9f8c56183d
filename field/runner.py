"""The field runner: a night's session of the paper's field experiment (section 5) as one call.

:func:`run_session` takes samples from a :class:`drivers.base.DeviceSet` (the digital twin or
the real head) at ``rate_hz`` following a plan (:mod:`field.plans`), solves each one as it
arrives (:class:`hil.resolve.Resolver`, as ``hil solve`` and ``hil field replay`` do: the first
from the site's prior, tracking from the last good fix after), and records everything while it
runs:

* the session folder of docs/formats.md (``session.json``, ``samples.jsonl``, ``frames/``) through
  :class:`hil.session.SessionWriter` -- every line is on disk (fsync) when it is appended, after
  its frames;
* ``fixes.jsonl``: the fix record (docs/formats.md) of every sample, with its plan angle and encoder
  angle;
* ``session.rrd``: the Rerun recording (:mod:`field.recording`);
* at the end the summary (:mod:`field.summary`): ``summary.json``, ``summary.txt`` and the
  Figs. 9-10 style plots.

Threads. Acquisition runs in its own thread on the devices' clock, so a slow solve never delays
a trigger: per sample it moves the turntable when the plan says so, waits for the scheduled
instant, triggers all cameras, reads the inclinometer ``tilt_reads`` times (averaged: the
budget's reading noise is 0.001 deg a reading), the met sensor and the encoder while the
exposures run, then collects the frames (the loop of hil capture, :func:`hil.capture.acquire`;
each sample is then checked for stuck sensors, failed devices reconnected). The main thread solves and
logs; a writer thread encodes the PNG frames and appends the lines. With the twin's ``fast``
clock the world's time moves only when acquisition waits, so a session runs as fast as the
computer can; with ``realtime`` (and with real devices) it keeps the schedule, and the
lateness of every trigger against its scheduled instant is recorded.

Reliability. A device call that fails (any :class:`drivers.base.DeviceError`) leaves ``null``
in the line and its message in ``"errors"``; the device is then closed and reconnected, and
the session goes on. Ctrl-C (KeyboardInterrupt) stops acquisition, writes what was taken and
the summary, and returns with ``interrupted``. A killed process leaves samples.jsonl whole up to
its last line and the recording readable (it is streamed to the file as it goes). Before the
first sample the output folder is checked to be writable and to have room for the session
(:func:`check_output`); during the run the writer stops the session, with everything so far
intact, when free space falls below a reserve.

The digital twin. :mod:`field.twin` builds the paper's field world and runs a session from it
through :func:`run_session`; this module runs on real hardware and imports no :mod:`mocks`.
"""

from __future__ import annotations

import math
import os
import queue
import re
import shutil
import signal
import sys
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field, replace
from datetime import timedelta
from pathlib import Path
from typing import Callable

import numpy as np

from drivers.base import DeviceSet
from hil.capture import acquire, reconnect
from hil.device import Device
from field.recording import RECORDING, recording_files
from hil.errors import HilError, SessionError, WriteError
from hil.session import (DEVICE_TOML, FRAMES, PNG_MODES, SAMPLES, SESSION_JSON, JsonLines, Session, SessionWriter,
                         dumps_line, read_regular, write_atomic, write_json_atomic, write_png)
from hil.resolve import Resolver, site_solver, solve_recorded
from hil.score import Scorer
from field.summary import lateness_stats, lost_reason
from hil.solve import Fix, Solver
from hil.stamps import DEFAULT_POLICY, FULL_EVERY, POLICIES, encode_stamps

FIXES = "fixes.jsonl"
TWIN_DEVICE = "twin_device.toml"  # the twin's head, when not the nominal one (for --resume)
TWIN_BUDGET = "twin_budget.toml"  # the twin's error budget, when not Table 1 (for --resume)


class FieldRunError(HilError):
    """The session cannot start (no room on disk, bad settings) or had to stop."""


# ---------------------------------------------------------------------------- settings
FRAME_POLICIES = POLICIES  # RunConfig.frames (hil.stamps)


@dataclass
class RunConfig:
    """How a session runs.

    samples: total samples (shared out over a built-in plan's positions); rate_hz: samples per
    second of the devices' clock; plan: built-in name or plan file (None: four-position);
    tilt_reads: inclinometer readings averaged per sample; frame_png: how frame files are
    compressed, "rle" (lossless, 1.7 MB a sample; a 1000-sample twin run as fast as possible took
    56 s with it) or "stored" (4.7 MB a sample), :func:`hil.session.encode_png`; None: "rle";
    frames: the frame-retention policy (:data:`FRAME_POLICIES`, docs/formats.md "Frame
    retention"): "full" every frame as PNG; "stamps" the tracking windows' stamps
    (:mod:`hil.stamps`) and every ``full_every``-th sample, and every sample not solved by
    tracking, in full; "none" no frames (the fix records keep the centroids); None: the plan
    file's ``frames`` (and ``full_every``), else "stamps" (and :data:`FULL_EVERY`). frame_every: log every N-th
    sample's frames to the recording (0: none; 1: all); jpeg_quality: of the recorded frames;
    recording: write session.rrd; reserve_bytes: free space kept on the disk (the run stops
    before going below it); queue_samples: samples in flight between threads;
    writer_timeout_s: how long the end of a run waits for the writer (a disk that hangs);
    figures: draw the summary's two figures at the end of the run (False: summary.json says they
    were not drawn; ``hil field report`` draws them later, the numbers are the same).
    """

    samples: int = 1000
    rate_hz: float = 1.0
    plan: object = None
    tilt_reads: int = 10
    frame_png: str | None = None
    frames: str | None = None
    full_every: int | None = None
    frame_every: int = 10
    jpeg_quality: int = 75
    recording: bool = True
    overwrite: bool = False
    reserve_bytes: int = 64 * 1024 * 1024
    queue_samples: int = 6
    move_timeout_s: float = 120.0
    frame_timeout_s: float = 5.0
    writer_timeout_s: float = 120.0
    figures: bool = True

    def check(self) -> None:
        """ValueError naming the first bad setting."""
        if not (isinstance(self.samples, int) and not isinstance(self.samples, bool) and self.samples >= 1):
            raise ValueError(f"samples must be an integer >= 1, got {self.samples!r}")
        if not (isinstance(self.rate_hz, (int, float)) and math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 100):
            raise ValueError(f"rate must be in (0, 100] Hz, got {self.rate_hz!r}")
        if not (isinstance(self.tilt_reads, int) and 1 <= self.tilt_reads <= 1000):
            raise ValueError(f"tilt_reads must be an integer in [1, 1000], got {self.tilt_reads!r}")
        if not (isinstance(self.frame_every, int) and self.frame_every >= 0):
            raise ValueError(f"frame_every must be an integer >= 0 (0: no frames in the recording), got {self.frame_every!r}")
        if not (isinstance(self.jpeg_quality, int) and 1 <= self.jpeg_quality <= 100):
            raise ValueError(f"jpeg_quality must be an integer in [1, 100], got {self.jpeg_quality!r}")
        if self.frame_png is not None and self.frame_png not in PNG_MODES:
            raise ValueError(f"frame_png must be one of {PNG_MODES} or None, got {self.frame_png!r}")
        if self.frames is not None and self.frames not in FRAME_POLICIES:
            raise ValueError(f"frames must be one of {FRAME_POLICIES}, got {self.frames!r}")
        if self.full_every is not None and not (isinstance(self.full_every, int)
                                                and not isinstance(self.full_every, bool) and self.full_every >= 1):
            raise ValueError(f"full_every must be an integer >= 1, got {self.full_every!r}")
        if not (isinstance(self.queue_samples, int) and self.queue_samples >= 1):
            raise ValueError(f"queue_samples must be an integer >= 1, got {self.queue_samples!r}")


@dataclass
class RunResult:
    """What one run of a session did (a resumed session's earlier runs are in session.json).

    taken: samples acquired; recorded: their lines written (after their frames); fix_records:
    fix records written (after their lines); solved: of those, solved; not_recorded: samples
    taken but not written, by reason (their numbers in ``not_recorded_samples``); lateness_ms:
    trigger minus schedule (ms) of every recorded sample (zeros with a fast clock); errors:
    device errors of the recorded lines by device; lost: recorded samples not solved, by
    reason; interrupted, signal: stopped by SIGINT or SIGTERM ("SIGINT" / "SIGTERM");
    faults: what went wrong with the run itself (disk, writer, acquisition, recording,
    summary); stopped: why the run ended early ("" when it ran to the end)."""

    folder: Path
    planned: int
    first_sample: int = 0
    taken: int = 0
    recorded: int = 0
    fix_records: int = 0
    solved: int = 0
    elapsed_s: float = 0.0
    interrupted: bool = False
    signal: str = ""
    stopped: str = ""
    faults: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    not_recorded: Counter = field(default_factory=Counter)
    not_recorded_samples: list = field(default_factory=list)
    lateness_ms: list = field(default_factory=list)
    errors: Counter = field(default_factory=Counter)
    reconnects: Counter = field(default_factory=Counter)
    lost: Counter = field(default_factory=Counter)
    summary: dict | None = None

    def lateness_stats(self) -> dict:
        """p50, p99 and max lateness (ms) of the recorded samples' triggers."""
        return lateness_stats(self.lateness_ms)

    def as_dict(self) -> dict:
        return {"folder": str(self.folder), "planned": self.planned, "first_sample": self.first_sample,
                "taken": self.taken, "recorded": self.recorded, "fix_records": self.fix_records, "solved": self.solved,
                "elapsed_s": self.elapsed_s, "interrupted": self.interrupted, "signal": self.signal,
                "stopped": self.stopped, "faults": list(self.faults), "notes": list(self.notes),
                "not_recorded": dict(self.not_recorded), "not_recorded_samples": list(self.not_recorded_samples),
                "lateness": self.lateness_stats(), "device_errors": dict(self.errors),
                "reconnects": dict(self.reconnects), "lost": dict(self.lost)}

    def exit_code(self) -> int:
        """The ``hil field run`` exit code (hil.errors): nothing solved in the session first, then
        a fault that stopped the run or its records, then the signal that stopped it."""
        from hil.errors import EXIT_INTERRUPTED, EXIT_NOTHING_SOLVED, EXIT_OK, EXIT_STOPPED, EXIT_TERMINATED

        solved = self.summary["fixes_solved"] if self.summary else self.solved
        if not solved:
            return EXIT_NOTHING_SOLVED
        if self.faults:
            return EXIT_STOPPED
        if self.interrupted:
            return EXIT_TERMINATED if self.signal == "SIGTERM" else EXIT_INTERRUPTED
        return EXIT_OK


# ----------------------------------------------------------------------------- preflight
def estimate_bytes(device: Device, samples: int, png: str = "rle", frames: str = "full",
                   full_every: int = FULL_EVERY) -> int:
    """Disk needed by ``samples`` samples (bytes): 16-bit frames ("stored": their raw size;
    "rle": half of it, the worst seen on star frames, typical 0.36), plus 8 kB of lines and fix
    records a sample; "stamps": 150 kB of stamps a sample (measured 61 kB, benchmarks/storage.py)
    and the full frames of every ``full_every``-th sample; "none": the 8 kB only."""
    frame = sum(c.width * c.height * 2 for c in device.cameras) * (1.0 if png == "stored" else 0.5)
    per = {"full": frame, "stamps": 150e3 + frame / full_every, "none": 0.0}[frames]
    return int(samples * (per + 8192))


def check_output(out: Path, device: Device, samples: int, *, reserve_bytes: int, overwrite: bool,
                 disk_usage: Callable = shutil.disk_usage, png: str = "rle", frames: str = "full",
                 full_every: int = FULL_EVERY) -> None:
    """Before the first sample: the folder can be made and written, holds no session (unless
    ``overwrite``), and its disk has room for the session plus the reserve. SessionError /
    FieldRunError saying what is wrong."""
    out = Path(out)
    if (out / "samples.jsonl").exists() and not overwrite:
        raise SessionError("already holds a session (samples.jsonl exists); choose another --out or --overwrite",
                           file=out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        with open(probe, "wb") as f:
            f.write(b"x" * 4096)
            f.flush()
            os.fsync(f.fileno())
        probe.unlink()
    except OSError as exc:
        raise SessionError(f"output folder is not writable: {exc.strerror or exc}", file=out) from None
    need = estimate_bytes(device, samples, png, frames, full_every) + int(reserve_bytes)
    free = int(disk_usage(out).free)
    if free < need:
        raise FieldRunError(f"{out}: not enough free disk space for {samples} samples: about {need / 1e9:.2f} GB "
                            f"needed (frames + {reserve_bytes / 1e6:.0f} MB reserve), {free / 1e9:.2f} GB free")


# -------------------------------------------------------------------------- acquisition
def _device_by_name(devices: DeviceSet, name: str):
    for d in devices.instruments():
        if d.name == name:
            return d
    return None


@dataclass
class _Item:
    index: int
    line: dict
    frames: dict
    lateness_ms: float


_END = object()


class Acquisition(threading.Thread):
    """Takes the planned samples on the devices' clock and queues them (see the module docs).

    ``angles[k]`` is the commanded angle of sample ``first + k``; ``t_start``: the first
    scheduled instant (default: now). When ``stop`` is set it takes no new sample, but the one
    it has taken is still queued: it waits until the session loop takes it, unless the loop has
    given up (``consumer_gone``)."""

    def __init__(self, devices: DeviceSet, angles: list[float], config: RunConfig, out: queue.Queue, stop: threading.Event,
                 truth_source=None, has_turntable: bool = True, first: int = 0, t_start=None):
        super().__init__(name="field-acquisition", daemon=True)
        self.devices, self.angles, self.config, self.out, self.stop = devices, angles, config, out, stop
        self.truth_source = truth_source
        self.has_turntable = has_turntable
        self.first = int(first)
        self.t_start = t_start
        self.error: BaseException | None = None
        self.reconnects: Counter = Counter()
        self.unchanged: Counter = Counter()
        self._last_values: dict = {}
        self.consumer_gone = threading.Event()
        self.busy_with: int | None = None  # the sample being taken (for the summary, if abandoned)

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # reported to the main thread, which ends the session cleanly
            self.error = exc
        finally:
            self.busy_with = None
            self._put(_END)

    def _put(self, item) -> bool:
        while True:
            try:
                self.out.put(item, timeout=0.1)
                return True
            except queue.Full:
                if self.consumer_gone.is_set():  # nobody will take it any more
                    return False

    def _run(self) -> None:
        cfg = self.config
        for got in acquire(self.devices, self.angles, period_s=1.0 / cfg.rate_hz,
                           turntable=self.devices.turntable if self.has_turntable else None,
                           tilt_reads=cfg.tilt_reads, frame_timeout_s=cfg.frame_timeout_s,
                           move_timeout_s=cfg.move_timeout_s, first=self.first, t_start=self.t_start,
                           wait_until=self._wait_until, stopped=self.stop.is_set, starting=self._starting):
            line = got.line
            if got.moved is False:  # move_turntable reconnected it
                self.reconnects[self.devices.turntable.name] += 1
            lateness = (got.t_trigger - got.t_scheduled).total_seconds() * 1e3
            errors = line.get("errors", [])
            for name in got.failed:
                self._reconnect(name, errors)
            errors += self._stale(line)
            if errors:
                line["errors"] = errors
            line["plan_turntable_deg"] = got.angle
            line["lateness_ms"] = round(lateness, 3)
            if self.truth_source is not None:
                line["truth"] = self.truth_source.sample_truth(got.centre)
            if not self._put(_Item(got.index, line, got.frames, lateness)):
                return
            self.busy_with = None

    def _starting(self, index: int) -> None:
        self.busy_with = index

    def _wait_until(self, t) -> bool:
        """Wait for the scheduled instant: a fast twin clock jumps there; a real-time clock is
        waited on (waking at once on ``stop``) until 2 ms before, then polled every 0.2 ms
        (sleeps overshoot by up to ms). False when ``stop`` came first."""
        clock = self.devices.clock
        if _fast_clock(self.devices):
            clock.sleep_until(t)
            return not self.stop.is_set()
        remaining = (t - clock.now()).total_seconds()
        if remaining > 0.003 and self.stop.wait(remaining - 0.002):
            return False
        while clock.now() < t:
            if self.stop.is_set():
                return False
            time.sleep(0.0002)
        return not self.stop.is_set()

    def _reconnect(self, name: str, errors: list) -> None:
        dev = _device_by_name(self.devices, name)
        if dev is None:
            return
        problem = reconnect(dev)
        self.reconnects[name] += 1
        errors.append(f"{name}: reconnected" if not problem else f"{name}: reconnect failed: {problem}")

    def _stale(self, line: dict) -> list[str]:
        """A warning when a sensor repeats exactly the same reading for 10 samples (its noise
        makes that all but impossible for a live sensor: it looks stuck)."""
        out = []
        for key, value in (("inclinometer", line.get("tilt_deg")), ("met", line.get("met"))):
            if value is None:
                continue
            same = self._last_values.get(key) == value
            self.unchanged[key] = self.unchanged[key] + 1 if same else 0
            self._last_values[key] = value
            if self.unchanged[key] and self.unchanged[key] % 10 == 9:
                out.append(f"{key}: warning: the same reading {self.unchanged[key] + 1} samples in a row (stuck?)")
        return out


@dataclass
class _Job:
    """A sample on its way to disk: its line and frames, its fix and its errors against the
    reference (for the recording)."""

    line: dict
    frames: dict
    fix: Fix
    row: dict
    recorded: bool = False  # its line is on disk


class RecordWriter(threading.Thread):
    """Writes each sample's records, in order of samples and within a sample in this order: its
    frames (PNG), its line (samples.jsonl, fsynced), its fix record (fixes.jsonl), then its
    entries in the recording. So after any stop, a kill -9 included, each record is a prefix of
    the one before it: no fix without its line, no recording entry without its fix; a failed
    sample's frames are removed. Free space is kept above the reserve.

    The first failure of any kind (disk nearly full, a write refused: ENOSPC, EIO, EROFS,
    EDQUOT, no inodes; anything else) is kept in ``error`` and sets ``stop``; the samples after
    it are counted as not recorded, with that reason, and the thread goes on taking jobs, so
    that nobody ever waits on it. A recording failure does not stop the session (the recording
    is a view of the records)."""

    def __init__(self, writer: SessionWriter, fixes: JsonLines, recorder, result: RunResult, reserve_bytes: int,
                 stop: threading.Event, disk_usage: Callable = shutil.disk_usage, png: str = "rle", *,
                 frames: str = "full", full_every: int = FULL_EVERY):
        super().__init__(name="field-writer", daemon=True)
        self.policy, self.full_every = frames, int(full_every)
        self.writer, self.fixes, self.recorder, self.result = writer, fixes, recorder, result
        self.reserve, self.stop, self.disk_usage = int(reserve_bytes), stop, disk_usage
        self.png = png
        self.jobs: queue.Queue = queue.Queue(maxsize=8)
        self.error: str = ""
        self.reason: str = ""  # short form of error, for the counts of samples not recorded
        self.stuck = False  # took no job for timeout_s: the session loop stops handing it any
        self.timeout_s = 120.0

    def run(self) -> None:
        while True:
            job = self.jobs.get()
            if job is _END:
                return
            if self.error:
                self._not_recorded(job)
                continue
            try:
                self._write(job)
            except Exception as exc:  # noqa: BLE001 -- whatever it is, the session must hear of it
                self._fail(f"writing sample {job.line.get('sample')} failed: {exc}",
                           "write failed" if isinstance(exc, OSError) else f"writer failed ({type(exc).__name__})")
                if not job.recorded:
                    self._not_recorded(job)

    def _fail(self, error: str, reason: str) -> None:
        if not self.error:
            self.error, self.reason = error, reason
        self.stop.set()

    def _not_recorded(self, job) -> None:
        n = int(job.line["sample"])
        if job.recorded:  # a resumed session's recorded sample: only its fix record was due
            self.result.notes.append(f"sample {n}: its fix record was not written ({self.reason})")
            return
        self.result.not_recorded[self.reason or "not written"] += 1
        self.result.not_recorded_samples.append(n)

    def _write(self, job: _Job) -> None:
        line, frames, r = job.line, job.frames, self.result
        n = int(line["sample"])
        size = sum(0 if f is None else f.nbytes for f in frames.values())
        free = int(self.disk_usage(self.writer.folder).free)
        if free < self.reserve + size:
            self._fail(f"disk nearly full ({free / 1e6:.0f} MB free, reserve {self.reserve / 1e6:.0f} MB): "
                       f"stopped before sample {n}", "disk nearly full")
            self._not_recorded(job)
            return
        if not job.recorded:
            self._write_sample(job)
        self._write_fix(job)

    def _write_sample(self, job: _Job) -> None:
        """The frames, then the line (frames of a sample whose line failed are removed)."""
        line, frames, r = job.line, job.frames, self.result
        n = int(line["sample"])
        names, written = {}, []
        try:
            windows = job.fix.windows
            if self.policy == "none":
                names = {cam: None for cam in frames}
            elif self.policy == "stamps" and windows is not None and n % self.full_every != 0:
                live = {cam: img for cam, img in frames.items() if img is not None}
                rel = f"{FRAMES}/{n:06d}_stamps.fits"
                write_atomic(self.writer.folder / rel, encode_stamps(live, windows[1], windows[0]),
                             "could not write the stamps file", sync=False)
                written.append(self.writer.folder / rel)
                names = {cam: (rel if img is not None else None) for cam, img in frames.items()}
            else:
                for cam, img in frames.items():
                    if img is None:
                        names[cam] = None
                        continue
                    rel = self.writer.frame_path(n, cam)
                    write_png(self.writer.folder / rel, img, self.png)
                    written.append(self.writer.folder / rel)
                    names[cam] = rel
            self.writer.write_line({**line, "frames": names})
        except BaseException:
            for path in written:  # frames without their line would disagree with samples.jsonl
                try:
                    path.unlink(missing_ok=True)
                except OSError:
                    pass
            raise
        job.recorded = True
        r.recorded += 1
        r.lateness_ms.append(line.get("lateness_ms"))
        for e in line.get("errors", []):
            dev = e.split(":", 1)[0].replace("camera ", "")
            if "warning" not in e and "reconnect" not in e:
                r.errors[dev] += 1

    def _write_fix(self, job: _Job) -> None:
        """The fix record, then the recording's entries."""
        line, frames, r = job.line, job.frames, self.result
        n = int(line["sample"])
        try:
            self.fixes.write(fix_line(job.fix, line), what=f"could not write the fix record of sample {n}")
        except WriteError as exc:
            r.notes.append(f"sample {n} is recorded without its fix record ({exc}); 'hil field replay' solves it")
            raise
        r.fix_records += 1
        if job.fix.ok:
            r.solved += 1
        else:
            r.lost[lost_reason(job.fix.reason)] += 1
        if self.recorder is not None:
            try:
                self.recorder.log_sample(line, frames, job.fix, job.row)
            except Exception as exc:  # noqa: BLE001 -- the recording is a view: a failure there must not end it
                r.faults.append(f"recording: sample {n} could not be logged ({type(exc).__name__}: {exc}); "
                                "the recording stops there, the session goes on")
                self.recorder = None  # rerun's file writer is gone (e.g. the disk refused it): no more tries


# ------------------------------------------------------------------------------- solving
def fix_line(fix: Fix, line: dict) -> dict:
    """The fix record (docs/formats.md) of a sample, with its plan and encoder angles (deg)."""
    rec = fix.record()
    rec["plan_turntable_deg"] = line.get("plan_turntable_deg")
    rec["turntable_deg"] = line.get("turntable_deg")
    return rec


def _fast_clock(devices: DeviceSet) -> bool:
    """True for a twin whose world time moves only when someone waits (as fast as possible)."""
    world = getattr(devices.clock, "world", None)
    return getattr(getattr(world, "clock", None), "mode", "") == "fast"


# ---------------------------------------------------------------------------- the session
class _NullView:
    def start(self, total: int, plan) -> None: ...

    def update(self, stats) -> None: ...

    def notice(self, text: str) -> None:
        sys.stderr.write(text + "\n")

    def stop(self) -> None: ...


class StopRequests:
    """Ctrl-C (SIGINT) and SIGTERM while a session runs, turned into requests that the session
    loop reads between samples: a KeyboardInterrupt raised in the middle of a sample's handling
    would lose that sample. The first asks to stop taking samples (those taken are written,
    solved and summarised); the second to stop solving (what is taken is still written, its
    fix record saying it was not solved); a third raises KeyboardInterrupt at once, which ends
    the process like a kill (every record whole up to where it stopped). The handlers are
    installed only in the main thread, and the previous ones put back afterwards."""

    def __init__(self, stop: threading.Event, notice: Callable[[str], None] = lambda text: None):
        self.stop, self.notice = stop, notice
        self.count = 0
        self.signal = ""
        self._old: dict = {}

    def request(self, name: str) -> None:
        self.count += 1
        self.signal = self.signal or name
        self.stop.set()
        if self.count == 1:
            self.notice(f"{name}: stopping; the samples taken are written, solved and summarised "
                        "(again: stop solving them)")
        elif self.count == 2:
            self.notice(f"{name} again: the samples taken are written without solving them "
                        "('hil field replay' solves them; again: stop at once)")

    def _handler(self, signum, frame) -> None:
        name = "SIGTERM" if signum == signal.SIGTERM else "SIGINT"
        if self.count >= 2:
            self._restore()
            raise KeyboardInterrupt
        self.request(name)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}

    def __exit__(self, *exc) -> bool:
        self._restore()
        return False


def clear_session_files(folder: Path, keep=()) -> list[str]:
    """Before an ``--overwrite`` run: delete every file a field run writes into ``folder`` (the
    summary and figures first, then the session files, fixes, recording segments, frames and
    ``replay/``), so that nothing of the old session can stay beside the new one, even when the
    new run is killed at once. What the suite does not write is left in place; its names are
    returned. ``keep``: files not to delete (a device file the new run reads from there)."""
    from field.summary import FIG9, FIG10, SUMMARY_JSON, SUMMARY_TXT

    folder = Path(folder)
    keep = {Path(k).resolve() for k in keep if k is not None}
    results = [SUMMARY_JSON, SUMMARY_TXT, FIG9, FIG10]
    records = [SESSION_JSON, SAMPLES, FIXES, DEVICE_TOML, TWIN_DEVICE, TWIN_BUDGET, ".write-test"]
    left = []

    def remove(path: Path) -> None:
        if path.resolve() in keep:
            return
        try:
            path.unlink(missing_ok=True)
        except OSError as exc:
            raise WriteError("could not remove the old session's file", path, exc) from None

    for name in results + records:
        for p in (folder / name, folder / (name + ".tmp")):
            remove(p)
    for p in recording_files(folder):
        remove(p)
    frames = folder / FRAMES
    if frames.is_dir():
        for p in frames.iterdir():
            if re.fullmatch(r"\d{6}_.+\.(png|fits)", p.name) or p.name.endswith((".tmp.png", ".fits.tmp")):
                remove(p)
            else:
                left.append(f"{FRAMES}/{p.name}")
    replay = folder / "replay"
    if replay.is_dir():
        for name in results + [FIXES, "replay.json"]:
            remove(replay / name)
            remove(replay / (name + ".tmp"))
        try:
            replay.rmdir()
        except OSError:
            left.append("replay/")
    known = set(results + records) | {FRAMES, "replay"}
    left += sorted(p.name for p in folder.iterdir() if p.name not in known and not p.name.endswith(".rrd"))
    return left


@dataclass
class ResumeState:
    """A session put in order to be continued (:func:`prepare_resume`): the sample to continue
    from, the angles of the rest of the plan, the field settings, the lines still to be
    solved (recorded before a kill, their fix not written), when to take the next sample, and
    what was repaired."""

    first: int
    angles: list
    plan: object
    settings: dict
    unsolved: list
    t_start: object
    notes: list


def prepare_resume(folder) -> ResumeState:
    """Check that ``folder`` holds a field run's session that can go on with the same plan and
    put its records in order for appending: a last line cut short by a kill is removed, the
    frames of a sample whose line never reached disk are deleted, and fix records without a
    line are dropped (the records are then prefixes of each other again). SessionError naming
    what stands in the way: not a field session, lines that cannot be used, sample numbers
    that are not 0, 1, 2 ..., lines that do not follow the plan, or a session already
    complete."""
    from field.plans import Plan, PlanStep
    from field.summary import read_fix_records
    from hil.capture import expand_plan

    folder = Path(folder)
    notes: list[str] = []
    session = Session(folder)
    settings = session.meta.get("field") or {}
    where = folder / SESSION_JSON
    if not isinstance(settings.get("plan_steps"), list) or not isinstance(settings.get("samples"), int):
        raise SessionError("not a field run's session (session.json has no 'field' plan): cannot resume", file=where,
                           field="field")
    try:
        steps = [PlanStep(float(a), int(n)) for a, n in settings["plan_steps"]]
    except (TypeError, ValueError) as exc:
        raise SessionError(f"the recorded plan cannot be read ({exc})", file=where, field="field.plan_steps") from None
    angles = [float(a) for a in expand_plan(steps, settings["samples"])]
    lines_path = folder / SAMPLES
    if lines_path.exists():
        data = lines_path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data.rfind(b"\n") + 1
            os.truncate(lines_path, keep)
            notes.append(f"the last line of samples.jsonl was cut short ({len(data) - keep} bytes, the run was killed "
                         "while writing it): removed")
    samples = list(session.samples())
    for s in samples:
        if s.refused:
            raise SessionError(f"line {s.line} cannot be used ({s.refused}): cannot resume; 'hil field report' shows "
                               "what the session holds", file=lines_path)
    numbers = [s.sample for s in samples]
    if numbers != list(range(len(numbers))):
        k = next(i for i, n in enumerate(numbers) if n != i)
        raise SessionError(f"line {samples[k].line} has sample {numbers[k]}, expected {k}: the samples are not those "
                           "of one run of its plan; cannot resume", file=lines_path)
    first = len(samples)
    if first >= len(angles):
        raise SessionError(f"the session already has all its {len(angles)} samples: nothing to resume", file=folder)
    for s in samples:
        planned = s.raw.get("plan_turntable_deg")
        if planned is not None and float(planned) != angles[s.sample]:
            raise SessionError(f"line {s.line}: sample {s.sample} was taken at plan angle {planned}, the recorded plan "
                               f"says {angles[s.sample]}: cannot resume", file=lines_path)
    frames = folder / FRAMES
    if frames.is_dir():
        orphans = [p for p in frames.iterdir() if re.fullmatch(r"\d{6}_.+\.(png|fits)", p.name)
                   and int(p.name[:6]) >= first]
        for p in orphans + list(frames.glob("*.tmp.png")) + list(frames.glob("*.fits.tmp")):
            p.unlink()
        if orphans:
            notes.append(f"{len(orphans)} frame file(s) of sample(s) whose line never reached disk: deleted")
    fixes_path = folder / FIXES
    records, rejected = read_fix_records(fixes_path) if fixes_path.exists() else ([], [])
    good = [r for _, r in records if r.get("sample") in set(numbers)]
    seen, kept = set(), []
    for r in good:
        if r["sample"] not in seen:
            seen.add(r["sample"])
            kept.append(r)
    dropped = len(records) + len(rejected) - len(kept)
    if dropped:
        notes.append(f"fixes.jsonl: {dropped} record(s) without a usable line or unreadable: dropped")
    # the recording lags its fix records after a kill (rerun had not flushed): those samples
    # are solved again, so that the new segment has them with the same fix as fixes.jsonl
    if settings.get("recording", True) and recording_files(folder):
        from field.recording import read_recording

        held = {int(k) for ent in read_recording(folder).values() for k in ent["sample"]}
        lagging = sorted(seen - held)
        if lagging:
            kept = [r for r in kept if r["sample"] < lagging[0]]
            seen = {r["sample"] for r in kept}
            notes.append(f"the recording lacks sample(s) {lagging[0]}-{lagging[-1]} (not flushed before the run "
                         "ended): solved again into the new segment")
    if dropped or len(kept) != len(good) or (fixes_path.exists() and fixes_path.read_bytes()[-1:] not in (b"", b"\n")):
        write_atomic(fixes_path, "".join(dumps_line(r) + "\n" for r in kept).encode("utf-8"),
                     "could not rewrite the fix records")
    unsolved = [s for s in samples if s.sample not in seen]
    if unsolved:
        notes.append(f"{len(unsolved)} recorded sample(s) without a fix record or recording entry: solved now")
    t_start = None
    if samples and samples[-1].utc:
        from hil.timescale import as_utc

        rate = float(settings.get("rate_hz") or 1.0)
        t_start = as_utc(samples[-1].utc) + timedelta(seconds=1.0 / rate)
    plan = Plan(str(settings.get("plan", "resumed")), tuple(steps), source=str(settings.get("plan_source", "")))
    return ResumeState(first, angles[first:], plan, settings, unsolved, t_start, notes)


def _config_from_settings(settings: dict, config: RunConfig | None) -> RunConfig:
    """The RunConfig of a resumed session: its recorded settings, the rest from ``config``."""
    base = config or RunConfig()
    known = {"samples": "samples", "rate_hz": "rate_hz", "tilt_reads": "tilt_reads", "frame_png": "frame_png",
             "frame_every": "frame_every", "jpeg_quality": "jpeg_quality", "recording": "recording",
             "frames": "frames", "full_every": "full_every"}
    kept = {attr: settings[key] for key, attr in known.items() if key in settings}
    kept.setdefault("frames", "full")  # sessions recorded before the policy kept every frame
    kept.setdefault("full_every", FULL_EVERY)
    return replace(base, **kept, overwrite=False)


def run_session(devices: DeviceSet, out, *, device: Device, config: RunConfig | None = None, site: dict | None = None,
                reference: dict | None = None, truth_source=None, device_file=None, view=None, solver: Solver | None = None,
                disk_usage: Callable = shutil.disk_usage, on_sample: Callable | None = None, resume: bool = False,
                twin: dict | None = None, twin_files: dict | None = None) -> RunResult:
    """Run one field session from ``devices`` into the folder ``out`` (see the module docs).

    device: the device file's contents used to solve (and recorded in the folder). site,
    reference: docs/formats.md objects for session.json (site: geodetic lat/lon/height and the
    deflection data ``dov_arcsec``; reference: azimuth of X_B at turntable 0). truth_source:
    the twin (recorded, never used to solve). view: a live view (:class:`field.console.LiveView`)
    or None. solver: reuse a built Solver. on_sample(result, line, fix) is called after every
    solved sample (tests use it to interrupt; a KeyboardInterrupt from it counts as a Ctrl-C).
    resume: continue the session already in ``out`` with its own plan and settings
    (:func:`prepare_resume`; ``config`` gives only what the session does not record; site and
    reference are the session's). twin: how the twin was made, recorded for a resume, and
    twin_files the files it names ({name: bytes}, written into the folder).

    Raises SessionError / FieldRunError / WriteError before the first sample when the folder
    is unusable; otherwise returns, also after Ctrl-C, SIGTERM, a full disk or a failed write:
    RunResult says what was taken, recorded, solved and lost and why, and its exit_code().
    """
    from field import summary as summ
    from field.plans import resolve_plan

    out = Path(out)
    state = prepare_resume(out) if resume else None
    if state is not None:
        config = _config_from_settings(state.settings, config)
        config.check()
        plan, angles, first = state.plan, state.angles, state.first
        session = Session(out)
        site, reference = session.site, session.reference
    else:
        config = config or RunConfig()
        config.check()
        plan, angles = resolve_plan(config.plan, config.samples)
        first = 0
        config = replace(config, frames=config.frames or plan.frames or DEFAULT_POLICY,
                         full_every=config.full_every or plan.full_every or FULL_EVERY)
    has_turntable = devices.turntable is not None
    if not has_turntable and len(plan.positions) > 1:
        raise FieldRunError(f"plan {plan.name!r} turns the head to {len(plan.positions)} positions, but the device set "
                            "has no turntable; use --plan single")
    png = config.frame_png or "rle"
    check_output(out, device, len(angles), reserve_bytes=config.reserve_bytes,
                 overwrite=config.overwrite or resume, disk_usage=disk_usage, png=png,
                 frames=config.frames, full_every=config.full_every)
    left = clear_session_files(out, keep=[device_file]) if config.overwrite and state is None else []
    for name, data in (twin_files or {}).items():
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / name, data, "could not write the twin's file")
    solver = solver or site_solver(device, site)
    result = RunResult(out, first + len(angles), first_sample=first)
    if left:
        result.notes.append(f"--overwrite left what the suite does not write: {', '.join(left)}")
    if state is not None:
        result.notes += state.notes
        writer = SessionWriter(out, resume=True, png_mode=png)
    else:
        truth = truth_source.session_truth() if truth_source is not None else None
        settings = {"plan": plan.name, "plan_source": plan.source,
                    "plan_steps": [[s.turntable_deg, s.samples] for s in plan.steps], "samples": len(angles),
                    "rate_hz": config.rate_hz, "tilt_reads": config.tilt_reads, "frame_png": png,
                    "frames": config.frames, "full_every": config.full_every,
                    "frame_every": config.frame_every, "jpeg_quality": config.jpeg_quality,
                    "recording": config.recording, "cameras": list(devices.cameras),
                    "recording_id": str(uuid.uuid4())}
        if twin is not None:
            settings["twin"] = twin
        writer = SessionWriter(out, device=device if device_file is None else None, device_file=device_file, site=site,
                               reference=reference, truth=truth, overwrite=config.overwrite,
                               extra={"field": settings})
    fixes = JsonLines(out / FIXES, append=True, sync_every=10)
    recorder = None
    if config.recording:
        from field.recording import Recorder, next_segment

        recorder = Recorder(next_segment(out), device, solver=solver, frame_every=config.frame_every,
                            jpeg_quality=config.jpeg_quality, site=site, reference=reference, plan=plan,
                            bias_deg=device.inclinometer_bias_deg,
                            recording_id=writer.meta.get("field", {}).get("recording_id"))
    truth = session.truth if state is not None else truth  # what the live figures are scored against
    stats = summ.RunningStats(site, reference, devices=[d.name for d in devices.instruments()],
                              scorer=Scorer.for_run(site, reference, truth))
    stats.systematics = summ.live_systematics(out)
    view = view or _NullView()
    stop = threading.Event()
    q: queue.Queue = queue.Queue(maxsize=config.queue_samples)
    acq = Acquisition(devices, angles, config, q, stop, truth_source=truth_source, has_turntable=has_turntable,
                      first=first, t_start=None if state is None else state.t_start)
    records = RecordWriter(writer, fixes, recorder, result, config.reserve_bytes, stop, disk_usage, png,
                           frames=config.frames, full_every=config.full_every)
    records.timeout_s = config.writer_timeout_s
    run = FieldSession(config=config, result=result, acquisition=acq, queue=q, records=records, writer=writer,
                       fixes=fixes, recorder=recorder,
                       resolver=Resolver(solver, site=site, reference=reference), stats=stats, view=view,
                       requests=StopRequests(stop, view.notice), stop=stop, on_sample=on_sample)
    with run.requests:  # until the summary is written: a Ctrl-C while finishing must not lose it
        view.start(first + len(angles), plan)
        run.take(state.unsolved if state is not None else (), session if state is not None else None)
        _write_results(writer, result, summ, figures=config.figures)
    return result


class FieldSession:
    """One field session being taken, its state by name (:func:`run_session` builds it).

    acquisition: the :class:`Acquisition` thread, handing samples over through ``queue``;
    records: the :class:`RecordWriter` thread, writing to ``writer`` (the session folder),
    ``fixes`` (fixes.jsonl) and ``recorder`` (the recording, or None), which :meth:`_finish`
    closes; resolver: the solving state (:class:`hil.resolve.Resolver`); stats: the
    live figures (:class:`field.summary.RunningStats`) shown by ``view``; requests: Ctrl-C and
    SIGTERM (:class:`StopRequests`), ``stop`` the event that ends acquisition; result: what
    the run did (:class:`RunResult`); on_sample(result, line, fix) after every sample."""

    def __init__(self, *, config: RunConfig, result: RunResult, acquisition: Acquisition, queue: "queue.Queue",
                 records: RecordWriter, writer: SessionWriter, fixes: JsonLines, recorder, resolver: Resolver, stats,
                 view, requests: StopRequests, stop: threading.Event, on_sample: Callable | None = None):
        self.config, self.result = config, result
        self.acquisition, self.queue, self.records = acquisition, queue, records
        self.writer, self.fixes, self.recorder = writer, fixes, recorder
        self.resolver, self.stats, self.view = resolver, stats, view
        self.requests, self.stop, self.on_sample = requests, stop, on_sample

    def take(self, unsolved=(), session: Session | None = None) -> None:
        """Start the writer, solve a resumed session's ``unsolved`` recorded samples, then take
        and solve the new ones until acquisition ends; always end the threads and records
        (:meth:`_finish`)."""
        old_switch = sys.getswitchinterval()
        t0 = time.perf_counter()
        quick = True  # an exception escaping (a third Ctrl-C): end at once, like a kill
        try:
            sys.setswitchinterval(0.001)  # the acquisition thread wakes on time even while others compute
            self.records.start()
            if unsolved:
                self._solve_unsolved(unsolved, session)
            self.acquisition.start()
            self._process()
            self.stats.finish()   # the live figures' last update: exact, as the summary's
            self.view.update(self.stats)
            quick = False
        finally:
            sys.setswitchinterval(old_switch)
            self.stop.set()
            self._finish(t0, quick)
            self.view.stop()

    def _process(self) -> None:
        """The session loop (main thread): every sample acquisition queues is solved (unless a
        second stop request came) and handed to the writer, until acquisition has ended and its
        queue is empty. Stop requests are only read here, between samples."""
        q, acq, records, result, requests = self.queue, self.acquisition, self.records, self.result, self.requests
        gave_up_at = None
        while True:
            try:
                item = q.get(timeout=0.25)
            except queue.Empty:
                if not acq.is_alive() and q.empty():
                    return
                if requests.count >= 2:  # stop at once: wait for the device call in progress at most 2 s
                    gave_up_at = gave_up_at or time.monotonic()
                    if time.monotonic() - gave_up_at > 2.0:
                        acq.consumer_gone.set()
                        if acq.busy_with is not None:
                            result.notes.append(f"sample {acq.busy_with} was being taken when the run was stopped "
                                                "twice: not taken")
                        return
                continue
            if item is _END:
                return
            result.taken += 1
            line = item.line
            if records.error:
                fix = Fix(ok=False, sample=line["sample"], utc=line.get("utc"), reason="not solved: not recorded")
            elif requests.count >= 2:
                fix = Fix(ok=False, sample=line["sample"], utc=line.get("utc"),
                          reason=f"not solved: the run was stopped twice ({requests.signal}); 'hil field replay' "
                                 "solves it")
            else:
                fix = self.resolver.solve(line, item.frames)
            row = self.stats.update(line, fix)
            _hand_over(records, _Job(line, item.frames, fix, row), result, records.timeout_s)
            self.view.update(self.stats)
            if self.on_sample is not None:
                try:
                    self.on_sample(result, line, fix)
                except KeyboardInterrupt:
                    requests.request("SIGINT")

    def _solve_unsolved(self, samples, session: Session) -> None:
        """A resumed session's recorded samples without a fix record: solved from their files
        (a resolver of their own, as the first samples of the session) and given to the writer
        as fix records (and to the recording) before the new samples."""
        resolver = Resolver(self.resolver.solver, site=self.resolver.site, reference=self.resolver.reference)
        _track_from_records(resolver, session.folder / FIXES, samples[0].sample)
        for sample in samples:
            if self.requests.count:
                return
            line, frames, fix = solve_recorded(resolver, session, sample)
            # scored as the live samples are: with the line's truth (which solving never sees)
            row = self.stats.update(line if sample.truth is None else dict(line, truth=sample.truth), fix)
            _hand_over(self.records, _Job(line, frames, fix, row, recorded=True), self.result, self.records.timeout_s)

    def _finish(self, t0: float, quick: bool = False) -> None:
        """End a run: wait (bounded; ``quick``: a second at most) for acquisition and the writer,
        close the records, and put down in ``result`` why it stopped. Nothing here waits without
        a limit."""
        acq, records, result, config, requests = self.acquisition, self.records, self.result, self.config, self.requests
        writer, fixes, recorder = self.writer, self.fixes, self.recorder
        acq.consumer_gone.set()
        acq.join(timeout=1.0 if quick else config.move_timeout_s + config.frame_timeout_s + 5.0)
        hung = records.stuck
        wait = 1.0 if quick or hung else config.writer_timeout_s
        try:
            records.jobs.put(_END, timeout=wait)
        except queue.Full:
            hung = True
        records.join(timeout=wait)
        hung = hung or records.is_alive()
        result.elapsed_s = time.perf_counter() - t0
        result.reconnects = acq.reconnects
        result.interrupted, result.signal = requests.count > 0, requests.signal
        if hung:
            result.faults.append(f"the writer did not finish within {config.writer_timeout_s:.0f} s (a disk that hangs?): "
                                 "the samples in flight are not recorded")
        if records.error:
            result.faults.append(records.error)
        if acq.error is not None:
            result.faults.append(f"acquisition failed: {type(acq.error).__name__}: {acq.error}")
        if result.faults:
            result.stopped = result.faults[0]
        elif requests.signal:
            result.stopped = "interrupted (Ctrl-C, SIGINT)" if requests.signal == "SIGINT" else "terminated (SIGTERM)"
        if hung:
            return  # closing files on a disk that hangs would hang too
        for what, close in (("samples.jsonl", writer.close), ("fixes.jsonl", fixes.close)):
            try:
                close()
            except OSError as exc:
                result.faults.append(f"{what}: {exc}")
        if recorder is not None:
            try:
                if result.stopped:
                    recorder.log_text(None, "WARN" if not result.faults else "ERROR", f"session stopped: {result.stopped}")
                recorder.close()
            except Exception as exc:  # noqa: BLE001 -- the records are written; the recording's end is not
                result.faults.append(f"recording: could not be closed ({type(exc).__name__}: {exc})")


def _track_from_records(resolver: Resolver, fixes_path: Path, before: int) -> None:
    """Set ``resolver`` to track from the last good fix record before sample ``before``, as the
    run that recorded it did: a sample solved again on resume (e.g. one the recording lacks)
    then gets the prior it had live, and so the same fix."""
    from field.summary import read_fix_records

    if not fixes_path.exists():
        return
    good = [r for _, r in read_fix_records(fixes_path)[0] if r.get("ok") and (r.get("sample") or 0) < before]
    if good:
        r = max(good, key=lambda x: x["sample"])
        a = r["astronomic"]
        resolver.update(Fix(ok=True, sample=r["sample"], lat_deg=a["lat_deg"], lon_deg=a["lon_deg"],
                            azimuth_deg=a["azimuth_deg"]), r.get("turntable_deg"), r.get("plan_turntable_deg"))


def _hand_over(records: RecordWriter, job: _Job, result: RunResult, timeout_s: float) -> None:
    """Queue a job for the writer. Should the writer be gone, or take no job for ``timeout_s``
    (a disk that hangs), the sample is counted as not recorded and the run stopped, rather
    than waited on."""
    deadline = time.monotonic() + timeout_s
    while not records.stuck:
        try:
            records.jobs.put(job, timeout=0.5)
            return
        except queue.Full:
            if not records.is_alive() or time.monotonic() > deadline:
                records.stuck = True
                records.stop.set()
    result.not_recorded["writer stuck"] += 1
    result.not_recorded_samples.append(int(job.line["sample"]))


def _write_results(writer: SessionWriter, result: RunResult, summ, figures: bool = True) -> None:
    """session.json's run result and the summary (with its figures when ``figures``); a failure
    to write them is a fault of the run (the summary is still returned in ``result.summary`` when
    it could be built). A recording that lacks recorded samples is a fault too. Both files end up
    saying the same as ``result``."""
    if any("did not finish" in f for f in result.faults):
        return
    runs = list(writer.meta.get("field", {}).get("runs", []))

    def put_meta() -> None:
        try:
            writer.update_meta(field={**writer.meta.get("field", {}), "result": result.as_dict(),
                                      "runs": runs + [result.as_dict()]})
        except OSError as exc:
            result.faults.append(f"session.json: the run's result could not be written ({exc})")

    put_meta()
    n_faults = len(result.faults)
    try:
        result.summary = summ.write_summary(result.folder, figures=figures)
    except summ.SummaryNotWritten as exc:
        result.summary = exc.summary
        result.faults.append(f"summary: {exc}; 'hil field report {result.folder}' writes it when there is room")
    except Exception as exc:  # noqa: BLE001 -- the records are on disk; the summary can be rebuilt
        result.faults.append(f"summary: could not be built ({type(exc).__name__}: {exc}); "
                             f"'hil field report {result.folder}' rebuilds it")
    rec = ((result.summary or {}).get("records") or {}).get("recording") or {}
    if rec.get("files") and (rec.get("samples_missing") or "error" in rec):
        missing = rec.get("samples_missing") or []
        result.faults.append(f"recording: holds {rec.get('samples', 0)} of the {len(missing) + rec.get('samples', 0)} "
                             f"recorded samples" + (f" ({rec['error']})" if "error" in rec else ""))
    if result.faults and not result.stopped:
        result.stopped = result.faults[0]
    if len(result.faults) > n_faults:
        put_meta()
        if result.summary is not None and not any(f.startswith("summary:") for f in result.faults):
            result.summary["run"] = result.as_dict()
            try:
                write_json_atomic(result.folder / summ.SUMMARY_JSON, result.summary)
                write_atomic(result.folder / summ.SUMMARY_TXT, (summ.format_table(result.summary) + "\n").encode(),
                             "could not write the summary")
            except OSError as exc:
                result.faults.append(f"summary: {exc}")
    if result.summary is not None:
        result.summary["run"] = result.as_dict()


def solving_device(head: Device, calibration=None) -> tuple[Device, Path | None]:
    """The device a session is solved with: ``head`` itself, or its ``calibration`` (a Device or
    device file) when given, checked to describe the same cameras (names, order, detector
    size). Returns (device, its file or None); InputError naming the file otherwise."""
    from hil.device import load_device
    from hil.errors import InputError

    if calibration is None:
        return head, None
    path = None if isinstance(calibration, Device) else Path(calibration)
    cal = calibration if path is None else load_device(path)
    want = [(c.name, c.width, c.height) for c in head.cameras]
    got = [(c.name, c.width, c.height) for c in cal.cameras]
    if got != want:
        raise InputError(f"the calibration describes cameras {got}, the head has {want}", file=path)
    return cal, path


def replay_session(folder, device=None, *, out=None, solver: Solver | None = None, progress=None,
                   workers: int = 1, scheduler: str | None = None, client=None, bar: bool = False) -> dict:
    """Re-solve every recorded sample of a session (e.g. with a new calibration) as the runner
    did (:mod:`hil.resolve`: the site prior first, tracking after), into ``out`` (default
    ``FOLDER/replay``): fixes.jsonl and the summary. ``device``: a Device or device file
    (default: the session's), copied into ``out`` as device.toml, so that the replay folder says
    what it was solved with. ``workers``, ``scheduler`` or a Dask ``client``: solved in chunks on
    Dask (:mod:`hil.replay`), the same records; ``bar``: a progress bar on stderr. Returns the
    summary."""
    from field import summary as summ
    from hil.device import save_device
    from hil.replay import solve_sessions
    from hil.resolve import solve_session_lines
    from hil.session import MAX_DEVICE_BYTES, read_regular, write_atomic

    session = Session(folder)
    if session.frame_policy == "none":
        raise SessionError("this session keeps no frames (session.json field.frames is 'none'): it cannot be "
                           "re-solved; 'hil field report' summarises its live fixes", file=session.folder / SESSION_JSON)
    dest = Path(out) if out is not None else session.folder / "replay"
    if dest.exists() and os.path.samefile(dest, session.folder):
        raise ValueError(f"{dest}: a replay goes to a folder of its own, not into the session it re-solves")
    dest.mkdir(parents=True, exist_ok=True)
    source = device if device is not None else session.device_path()
    if isinstance(source, Device):
        save_device(source, dest / DEVICE_TOML)
    elif source is not None:
        write_atomic(dest / DEVICE_TOML, read_regular(source, MAX_DEVICE_BYTES, "device file"),
                     "could not copy the device file")
    fixes = JsonLines(dest / FIXES, append=False, sync_every=100)
    if solver is not None:
        lines = solve_session_lines(folder, device, solver=solver, progress=progress)
    else:
        lines = ((line, fix) for _, line, fix in solve_sessions([folder], device, workers=workers, scheduler=scheduler,
                                                                  client=client, progress=bar))
    try:
        for line, fix in lines:
            if solver is None and progress is not None:
                progress(fix)
            fixes.write(fix_line(fix, line))
    finally:
        fixes.close()
    meta = {"replay_of": str(session.folder), "device": DEVICE_TOML if source is not None else None,
            "device_source": "the session's" if device is None else (device.source if isinstance(device, Device)
                                                                       else str(device))}
    write_json_atomic(dest / "replay.json", meta)
    return summ.write_summary(session.folder, fixes_path=dest / FIXES, dest=dest)

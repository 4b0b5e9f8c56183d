"""The field runner: a night's session of the paper's field experiment (section 5) as one call.

:func:`run_session` takes samples from a :class:`drivers.base.DeviceSet` (the digital twin or
the real head) at ``rate_hz`` following a plan (:mod:`field.plans`), solves each one as it
arrives (lost-in-space for the first, tracking from the last good fix after), and records
everything while it runs:

* the session folder of formats.md (``session.json``, ``samples.jsonl``, ``frames/``) through
  :class:`hil.session.SessionWriter` -- every line is on disk (fsync) when it is appended, after
  its frames;
* ``fixes.jsonl``: the fix record (formats.md) of every sample, with its plan angle and encoder
  angle;
* ``session.rrd``: the Rerun recording (:mod:`field.recording`);
* at the end the summary (:mod:`field.summary`): ``summary.json``, ``summary.txt`` and the
  Figs. 9-10 style plots.

Threads. Acquisition runs in its own thread on the devices' clock, so a slow solve never delays
a trigger: per sample it moves the turntable when the plan says so, waits for the scheduled
instant, triggers all cameras, reads the inclinometer ``tilt_reads`` times (averaged: the
budget's reading noise is 0.001 deg a reading), the met sensor and the encoder while the
exposures run, then collects the frames (:func:`hil.capture.read_devices`). The main thread solves and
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

The paper's field world. :func:`field_twin` builds the default twin: the Changchun site,
1000 samples at 1 s, the budget's Table 1 errors, the deflection-data error at the budget's
mean, and a fixed inclinometer bias chosen so that the world's total fixed error, with the
twin's own calibration errors (:func:`calibration_tilt_arcsec`) included, is the paper's second
field result (163.0 m, 3.5"; :func:`paper_field_bias_arcsec`).
"""

from __future__ import annotations

import json
import math
import os
import queue
import shutil
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from datetime import timedelta
from pathlib import Path
from typing import Callable

import numpy as np

from drivers.base import DeviceError, DeviceSet
from hil.capture import call_device, read_devices
from hil.device import Device
from hil.dov import ConstantDeflection
from hil.errors import HilError, SessionError
from hil.session import PNG_MODES, SessionWriter, dumps_line, write_png
from hil.solve import Fix, Prior, Solver

FIXES = "fixes.jsonl"
RECORDING = "session.rrd"
ARCSEC = math.pi / (180.0 * 3600.0)

#: The paper's second field run (section 5, after fine levelling): mean position error (m) and
#: mean azimuth error (arcsec). The first run gave 193.4 m and 8.1".
PAPER_FIELD_RESULT = {"position_m": 163.0, "azimuth_arcsec": 3.5}


class FieldRunError(HilError):
    """The session cannot start (no room on disk, bad settings) or had to stop."""


# ---------------------------------------------------------------------- the paper's world
def calibration_tilt_arcsec(nominal: Device, true: Device, grid: tuple[int, int] = (17, 13)) -> tuple[float, float, float]:
    """How the true device's calibration errors act on a solve with the nominal device.

    Over a grid of pixels in every camera, the ray the solver computes (nominal camera model)
    and the true ray of that pixel differ by the best-fit small rotation Q = I + [w]x (body
    frame, Wahba by SVD): the solver sees every star rotated by w. A rotation -w_y about Y_B
    lifts stars along X_B as an inclinometer bias b_rho does, +w_x about X_B as b_tau, and w_z
    about the vertical turns the solved azimuth. Returns (b_rho, b_tau, dA) arcsec: the
    inclinometer-bias equivalent and the azimuth change."""
    from hil.wahba import solve_svd

    seen, real = [], []
    for cn, ct in zip(nominal.cameras, true.cameras):
        u, v = np.meshgrid(np.linspace(0, cn.width - 1, grid[0]), np.linspace(0, cn.height - 1, grid[1]))
        seen.append(cn.unproject_body(u.ravel(), v.ravel()))
        real.append(ct.unproject_body(u.ravel(), v.ravel()))
    q = solve_svd(np.vstack(seen), np.vstack(real), np.ones(sum(len(s) for s in seen)), refine=False)
    w = 0.5 * np.array([q[2, 1] - q[1, 2], q[0, 2] - q[2, 0], q[1, 0] - q[0, 1]]) / ARCSEC
    return float(-w[1]), float(w[0]), float(w[2])


def paper_field_bias_arcsec(twin, result: dict | None = None) -> tuple[float, float]:
    """The residual inclinometer bias (rho, tau) arcsec that gives ``twin``'s world the paper's
    total fixed error (default :data:`PAPER_FIELD_RESULT`).

    A fixed vertical error of D arcsec is D * m_per_arcsec metres (eq. 13 at the site); its
    east-west part D_E turns the azimuth by D_E tan(phi) (eq. 12's form). The geodetic total
    is ``D = d + c - e``: the inclinometer bias d and the calibration's bias equivalent c
    (:func:`calibration_tilt_arcsec`), both rotated from body to east/north by the azimuth of
    X_B at turntable 0, minus the deflection-data error e = (eta, xi) (eqs. 11-12). The
    calibration's azimuth turn dA adds to D_E tan(phi); D_E is chosen so the total is
    +-``azimuth_arcsec`` (the sign of dA), D_N > 0 makes |D| the position error."""
    from hil.metrics import position_error_m

    result = result or PAPER_FIELD_RESULT
    site = twin.world.site
    per_arcsec = float(position_error_m(site.lat_deg, site.lon_deg, site.lat_deg + 1.0 / 3600.0, site.lon_deg,
                                        site.height_m))
    total = result["position_m"] / per_arcsec
    c_rho, c_tau, d_az = calibration_tilt_arcsec(twin.nominal, twin.true_device)
    tan_phi = math.tan(math.radians(site.lat_deg))
    sign = -1.0 if d_az < 0 else 1.0
    d_e = (sign * result["azimuth_arcsec"] - d_az) / tan_phi
    if abs(d_e) > total:
        raise FieldRunError(f"the calibration's azimuth error ({d_az:.2f}\") cannot give the paper's field result")
    d_n = math.sqrt(total * total - d_e * d_e)
    e_xi, e_eta = twin.draws.deflection_error_arcsec
    a0 = math.radians(twin.world.reference_azimuth()["azimuth_deg"])
    east, north = d_e + e_eta, d_n + e_xi            # what bias + calibration must add, E and N
    rho = east * math.sin(a0) + north * math.cos(a0)  # body (rho, tau) = M(A0)^T (E, N)
    tau = -east * math.cos(a0) + north * math.sin(a0)
    return rho - c_rho, tau - c_tau


def field_twin(seed: int = 1, *, device=None, budget=None, clock: str = "fast", faults=None, bias="paper",
               dov_error="mean", **twin_options):
    """The twin of the paper's field experiment (see the module docstring).

    seed: everything random (calibration errors, noise, refraction model error). clock:
    "fast" or "realtime". bias: "paper" (:func:`paper_field_bias_arcsec`), "drawn" (the
    budget's own per-session draw) or (rho, tau) arcsec. dov_error: "mean" (the budget's mean,
    0.66"/0.66") or "drawn". Returns a :class:`mocks.twin.Twin` whose devices are not yet made.
    """
    from mocks.twin import build_twin
    from mocks.world import WorldSettings

    twin = build_twin(device, budget, WorldSettings(clock=clock), seed, faults=faults, **twin_options)
    if dov_error == "mean":
        b = twin.budget
        twin.draws = replace(twin.draws, deflection_error_arcsec=(b["deflection.xi"].expected_mean,
                                                                  b["deflection.eta"].expected_mean))
    elif dov_error != "drawn":
        raise ValueError(f"dov_error must be 'mean' or 'drawn', got {dov_error!r}")
    if isinstance(bias, str) and bias == "drawn":
        return twin
    if isinstance(bias, str) and bias == "paper":
        rho, tau = paper_field_bias_arcsec(twin)
    else:
        try:
            rho, tau = (float(x) for x in bias)
        except (TypeError, ValueError):
            raise ValueError(f"bias must be 'paper', 'drawn' or (rho, tau) arcsec, got {bias!r}") from None
    nominal = twin.nominal.inclinometer_bias_deg
    twin.true_device = twin.true_device.with_bias((nominal[0] + rho / 3600.0, nominal[1] + tau / 3600.0))
    twin.draws = replace(twin.draws, tilt_bias_deg=(rho / 3600.0, tau / 3600.0))
    return twin


# ---------------------------------------------------------------------------- settings
@dataclass
class RunConfig:
    """How a session runs.

    samples: total samples (shared out over a built-in plan's positions); rate_hz: samples per
    second of the devices' clock; plan: built-in name or plan file (None: four-position);
    tilt_reads: inclinometer readings averaged per sample; frame_png: how frame files are
    compressed, "rle" (lossless, 1.7 MB a sample; a 1000-sample twin run as fast as possible took
    56 s with it) or "stored" (4.7 MB a sample), :func:`hil.session.encode_png`; None: "rle";
    frame_every: log every N-th
    sample's frames to the recording (0: none; 1: all); jpeg_quality: of the recorded frames;
    recording: write session.rrd; reserve_bytes: free space kept on the disk (the run stops
    before going below it); queue_samples: samples in flight between threads.
    """

    samples: int = 1000
    rate_hz: float = 1.0
    plan: object = None
    tilt_reads: int = 10
    frame_png: str | None = None
    frame_every: int = 10
    jpeg_quality: int = 75
    recording: bool = True
    overwrite: bool = False
    reserve_bytes: int = 64 * 1024 * 1024
    queue_samples: int = 6
    move_timeout_s: float = 120.0
    frame_timeout_s: float = 5.0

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
        if not (isinstance(self.queue_samples, int) and self.queue_samples >= 1):
            raise ValueError(f"queue_samples must be an integer >= 1, got {self.queue_samples!r}")


@dataclass
class RunResult:
    """What a session did. lateness_ms: trigger time minus scheduled time of every sample (ms;
    zeros with a fast clock); errors: device errors by device; lost: unsolved samples by reason;
    stopped: why the run ended early ("" when it ran to the end)."""

    folder: Path
    planned: int
    recorded: int = 0
    solved: int = 0
    elapsed_s: float = 0.0
    interrupted: bool = False
    stopped: str = ""
    lateness_ms: list = field(default_factory=list)
    errors: Counter = field(default_factory=Counter)
    reconnects: Counter = field(default_factory=Counter)
    lost: Counter = field(default_factory=Counter)
    summary: dict | None = None

    def lateness_stats(self) -> dict:
        """p50, p99 and max lateness (ms) of the triggers."""
        lat = np.asarray(self.lateness_ms, float)
        if lat.size == 0:
            return {"p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan"), "n": 0}
        return {"p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                "max_ms": float(lat.max()), "n": int(lat.size)}

    def as_dict(self) -> dict:
        return {"folder": str(self.folder), "planned": self.planned, "recorded": self.recorded, "solved": self.solved,
                "elapsed_s": self.elapsed_s, "interrupted": self.interrupted, "stopped": self.stopped,
                "lateness": self.lateness_stats(), "device_errors": dict(self.errors),
                "reconnects": dict(self.reconnects), "lost": dict(self.lost)}


# ----------------------------------------------------------------------------- preflight
def estimate_bytes(device: Device, samples: int, png: str = "rle") -> int:
    """Disk needed by ``samples`` samples (bytes): 16-bit frames ("stored": their raw size;
    "rle": half of it, the worst seen on star frames, typical 0.36), plus 8 kB of lines and fix
    records a sample."""
    frame = sum(c.width * c.height * 2 for c in device.cameras)
    return int(samples * ((1.0 if png == "stored" else 0.5) * frame + 8192))


def check_output(out: Path, device: Device, samples: int, *, reserve_bytes: int, overwrite: bool,
                 disk_usage: Callable = shutil.disk_usage, png: str = "rle") -> None:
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
    need = estimate_bytes(device, samples, png) + int(reserve_bytes)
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


@dataclass
class _Item:
    index: int
    line: dict
    frames: dict
    lateness_ms: float


_END = object()


class Acquisition(threading.Thread):
    """Takes the planned samples on the devices' clock and queues them (see the module docs)."""

    def __init__(self, devices: DeviceSet, angles: list[float], config: RunConfig, out: queue.Queue, stop: threading.Event,
                 truth_source=None, has_turntable: bool = True):
        super().__init__(name="field-acquisition", daemon=True)
        self.devices, self.angles, self.config, self.out, self.stop = devices, angles, config, out, stop
        self.truth_source = truth_source
        self.has_turntable = has_turntable
        self.error: BaseException | None = None
        self.reconnects: Counter = Counter()
        self.unchanged: Counter = Counter()
        self._last_values: dict = {}

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # reported to the main thread, which ends the session cleanly
            self.error = exc
        finally:
            self._put(_END)

    def _put(self, item) -> bool:
        while True:
            try:
                self.out.put(item, timeout=0.1)
                return True
            except queue.Full:
                if self.stop.is_set():  # nobody may take it any more: the main thread is ending
                    return False

    def _run(self) -> None:
        clock = self.devices.clock
        period = timedelta(seconds=1.0 / self.config.rate_hz)
        current = None
        t_next = clock.now()
        for k, angle in enumerate(self.angles):
            if self.stop.is_set():
                return
            move_errors: list[str] = []
            if self.has_turntable and angle != current:
                ok, _ = call_device(move_errors, "turntable", lambda a=angle: self.devices.turntable.move_to(
                    a, wait=True, timeout_s=self.config.move_timeout_s))
                if ok:
                    current = angle
                else:
                    self._reconnect(self.devices.turntable.name, move_errors)
                t_next = max(t_next, clock.now())
            self._wait_until(t_next)
            line, frames, t_trig, centre, failed = read_devices(
                self.devices, k, tilt_reads=self.config.tilt_reads, frame_timeout_s=self.config.frame_timeout_s)
            lateness = (t_trig - t_next).total_seconds() * 1e3
            errors = move_errors + line.get("errors", [])
            for name in failed:
                self._reconnect(name, errors)
            errors += self._stale(line)
            if errors:
                line["errors"] = errors
            line["plan_turntable_deg"] = angle
            line["lateness_ms"] = round(lateness, 3)
            if self.truth_source is not None:
                line["truth"] = self.truth_source.sample_truth(centre)
            if not self._put(_Item(k, line, frames, lateness)):
                return
            t_next = t_next + period

    def _wait_until(self, t) -> None:
        """Wait for the scheduled instant: a fast twin clock jumps there; a real-time clock is
        slept on until 2 ms before, then polled every 0.2 ms (sleeps overshoot by up to ms)."""
        clock = self.devices.clock
        if _fast_clock(self.devices):
            clock.sleep_until(t)
            return
        remaining = (t - clock.now()).total_seconds()
        if remaining > 0.003:
            clock.sleep(remaining - 0.002)
        while clock.now() < t:
            time.sleep(0.0002)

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


class FrameWriter(threading.Thread):
    """Writes each sample's frames (PNG) and then its line, in order, keeping free space above
    the reserve; on a failure it records why and sets ``stop``."""

    def __init__(self, writer: SessionWriter, reserve_bytes: int, stop: threading.Event,
                 disk_usage: Callable = shutil.disk_usage, png: str = "rle"):
        super().__init__(name="field-writer", daemon=True)
        self.writer, self.reserve, self.stop, self.disk_usage = writer, int(reserve_bytes), stop, disk_usage
        self.png = png
        self.jobs: queue.Queue = queue.Queue(maxsize=8)
        self.error: str = ""
        self.written = 0
        self.bytes = 0

    def run(self) -> None:
        while True:
            job = self.jobs.get()
            if job is _END:
                return
            if self.error:
                continue
            line, frames = job
            try:
                self._write(line, frames)
            except OSError as exc:
                self.error = f"writing sample {line.get('sample')} failed: {exc.strerror or exc}"
                self.stop.set()

    def _write(self, line: dict, frames: dict) -> None:
        size = sum(0 if f is None else f.nbytes for f in frames.values())
        free = int(self.disk_usage(self.writer.folder).free)
        if free < self.reserve + size:
            self.error = (f"disk nearly full ({free / 1e6:.0f} MB free, reserve {self.reserve / 1e6:.0f} MB): "
                          f"stopped before sample {line.get('sample')}")
            self.stop.set()
            return
        names = {}
        for cam, img in frames.items():
            if img is None:
                names[cam] = None
                continue
            rel = self.writer.frame_path(int(line["sample"]), cam)
            write_png(self.writer.folder / rel, img, self.png)
            self.bytes += (self.writer.folder / rel).stat().st_size
            names[cam] = rel
        line = dict(line)
        line["frames"] = names
        self.writer.append(line)
        self.written += 1


# ------------------------------------------------------------------------------- solving
class Tracker:
    """Priors for the solver: none for the first sample (lost-in-space), then the last good fix
    with its azimuth moved by the turntable's change since (sigma 0.01 deg, as hil.batch)."""

    def __init__(self):
        self.last: Fix | None = None
        self.last_tt = 0.0

    def prior(self, turntable_deg: float | None, plan_deg: float) -> Prior | None:
        if self.last is None:
            return None
        tt = plan_deg if turntable_deg is None else turntable_deg
        return Prior(self.last.lat_deg, self.last.lon_deg, (self.last.azimuth_deg + tt - self.last_tt) % 360.0,
                     sigma_deg=0.01)

    def update(self, fix: Fix, turntable_deg: float | None, plan_deg: float) -> None:
        if fix.ok:
            self.last, self.last_tt = fix, (plan_deg if turntable_deg is None else turntable_deg)


def fix_line(fix: Fix, line: dict) -> dict:
    """The fix record (formats.md) of a sample, with its plan and encoder angles (deg)."""
    rec = fix.record()
    rec["plan_turntable_deg"] = line.get("plan_turntable_deg")
    rec["turntable_deg"] = line.get("turntable_deg")
    return rec


def solve_line(solver: Solver, line: dict, frames: dict, prior: Prior | None, height_m: float | None) -> Fix:
    """Solve a sample from its line and frames in memory; a sample without usable data gives
    ``ok: false`` with the reason (device errors first). The solver removes its device file's
    inclinometer bias from the reading (reading = true tilt + bias)."""
    usable = {k: v for k, v in frames.items() if v is not None and k in solver.device.camera_names}
    problems = [e for e in line.get("errors", []) if "warning" not in e and "reconnected" not in e]
    if not usable:
        return Fix(ok=False, sample=line["sample"], utc=line.get("utc"),
                   reason="; ".join(problems) or "no frames")
    fix = solver.solve(usable, line["utc"], line.get("tilt_deg"), line.get("met"), prior=prior,
                       sample=line["sample"], height_m=height_m)
    if not fix.ok and problems:
        fix.reason = "; ".join(problems + [fix.reason])
    return fix


def _fast_clock(devices: DeviceSet) -> bool:
    """True for a twin whose world time moves only when someone waits (as fast as possible)."""
    world = getattr(devices.clock, "world", None)
    return getattr(getattr(world, "clock", None), "mode", "") == "fast"


# ---------------------------------------------------------------------------- the session
class _NullView:
    def start(self, total: int, plan) -> None: ...

    def update(self, stats) -> None: ...

    def stop(self) -> None: ...


class _JsonlFile:
    """An append-only JSON-lines file, each line flushed (fsynced every ``sync_every`` lines)."""

    def __init__(self, path: Path, sync_every: int = 1):
        self.f = open(path, "w", encoding="utf-8")
        self.n = 0
        self.sync_every = sync_every

    def write(self, obj: dict) -> None:
        self.f.write(dumps_line(obj) + "\n")
        self.f.flush()
        self.n += 1
        if self.n % self.sync_every == 0:
            os.fsync(self.f.fileno())

    def close(self) -> None:
        if not self.f.closed:
            self.f.flush()
            os.fsync(self.f.fileno())
            self.f.close()


def run_session(devices: DeviceSet, out, *, device: Device, config: RunConfig | None = None, site: dict | None = None,
                reference: dict | None = None, truth_source=None, device_file=None, view=None, solver: Solver | None = None,
                disk_usage: Callable = shutil.disk_usage, on_sample: Callable | None = None) -> RunResult:
    """Run one field session from ``devices`` into the folder ``out`` (see the module docs).

    device: the device file's contents used to solve (and recorded in the folder). site,
    reference: formats.md objects for session.json (site: geodetic lat/lon/height and the
    deflection data ``dov_arcsec``; reference: azimuth of X_B at turntable 0). truth_source:
    the twin (recorded, never used to solve). view: a live view (:class:`field.console.LiveView`)
    or None. solver: reuse a built Solver. on_sample(result, line, fix) is called after every
    solved sample (tests use it to interrupt). Raises SessionError / FieldRunError before the
    first sample when the folder is unusable; otherwise returns, also after Ctrl-C.
    """
    from field import summary as summ
    from field.plans import resolve_plan

    config = config or RunConfig()
    config.check()
    out = Path(out)
    plan, angles = resolve_plan(config.plan, config.samples)
    has_turntable = devices.turntable is not None
    if not has_turntable and len(plan.positions) > 1:
        raise FieldRunError(f"plan {plan.name!r} turns the head to {len(plan.positions)} positions, but the device set "
                            "has no turntable; use --plan single")
    png = config.frame_png or "rle"
    check_output(out, device, len(angles), reserve_bytes=config.reserve_bytes, overwrite=config.overwrite,
                 disk_usage=disk_usage, png=png)
    if config.overwrite:
        for name in (FIXES, RECORDING, "samples.jsonl"):
            (out / name).unlink(missing_ok=True)
    dov = ConstantDeflection(*site["dov_arcsec"]) if site and site.get("dov_arcsec") else None
    solver = solver or Solver(device, dov=dov)
    height = (site or {}).get("height_m")
    truth = truth_source.session_truth() if truth_source is not None else None
    writer = SessionWriter(out, device=device if device_file is None else None, device_file=device_file, site=site,
                           reference=reference, truth=truth, overwrite=config.overwrite,
                           extra={"field": {"plan": plan.name, "plan_source": plan.source,
                                            "plan_steps": [[s.turntable_deg, s.samples] for s in plan.steps],
                                            "samples": len(angles), "rate_hz": config.rate_hz,
                                            "tilt_reads": config.tilt_reads, "frame_png": png,
                                            "cameras": list(devices.cameras)}})
    result = RunResult(out, len(angles))
    fixes = _JsonlFile(out / FIXES, sync_every=10)
    recorder = None
    if config.recording:
        from field.recording import Recorder

        recorder = Recorder(out / RECORDING, device, solver=solver, frame_every=config.frame_every,
                            jpeg_quality=config.jpeg_quality, site=site, reference=reference, plan=plan,
                            bias_deg=device.inclinometer_bias_deg)
    stats = summ.RunningStats(site, reference, devices=[d.name for d in devices.instruments()])
    view = view or _NullView()
    stop = threading.Event()
    q: queue.Queue = queue.Queue(maxsize=config.queue_samples)
    acq = Acquisition(devices, angles, config, q, stop, truth_source=truth_source, has_turntable=has_turntable)
    frame_writer = FrameWriter(writer, config.reserve_bytes, stop, disk_usage, png)
    tracker = Tracker()
    old_switch = sys.getswitchinterval()
    t0 = time.perf_counter()
    view.start(len(angles), plan)
    try:
        sys.setswitchinterval(0.001)  # the acquisition thread wakes on time even while others compute
        frame_writer.start()
        acq.start()
        try:
            _process(q, acq, frame_writer, solver, tracker, fixes, recorder, stats, view, result, height,
                     on_sample, stop)
        except KeyboardInterrupt:
            result.interrupted = True
            stop.set()
            _drain(q, acq, frame_writer, solver, tracker, fixes, recorder, stats, result, height)
    finally:
        sys.setswitchinterval(old_switch)
        stop.set()
        acq.join(timeout=30.0)
        frame_writer.jobs.put(_END)
        frame_writer.join(timeout=120.0)
        writer.close()
        fixes.close()
        result.elapsed_s = time.perf_counter() - t0
        result.recorded = frame_writer.written
        result.reconnects = acq.reconnects
        if frame_writer.error:
            result.stopped = frame_writer.error
        elif acq.error is not None:
            result.stopped = f"acquisition failed: {type(acq.error).__name__}: {acq.error}"
        elif result.interrupted:
            result.stopped = "interrupted (Ctrl-C)"
        if recorder is not None:
            if result.stopped:
                recorder.log_text(None, "WARN" if result.interrupted else "ERROR", f"session stopped: {result.stopped}")
            recorder.close()
        view.stop()
    writer.update_meta(field={**writer.meta["field"], "result": result.as_dict()})
    result.summary = summ.write_summary(out)
    return result


def _handle(item: _Item, frame_writer, solver, tracker, fixes, recorder, stats, result, where) -> tuple[dict, Fix]:
    line = item.line
    frame_writer.jobs.put((line, item.frames))
    plan_deg = float(line["plan_turntable_deg"])
    height = where
    fix = solve_line(solver, line, item.frames, tracker.prior(line.get("turntable_deg"), plan_deg), height)
    tracker.update(fix, line.get("turntable_deg"), plan_deg)
    rec = fix_line(fix, line)
    fixes.write(rec)
    result.lateness_ms.append(item.lateness_ms)
    for e in line.get("errors", []):
        dev = e.split(":", 1)[0].replace("camera ", "")
        if "warning" not in e and "reconnect" not in e:
            result.errors[dev] += 1
    if fix.ok:
        result.solved += 1
    else:
        result.lost[_lost_reason(fix.reason)] += 1
    row = stats.update(line, fix)
    if recorder is not None:
        try:
            recorder.log_sample(line, item.frames, fix, row)
        except Exception:  # the recording is a view of the session: a failure there must not end it
            result.errors["recording"] += 1
    return line, fix


def _lost_reason(reason: str) -> str:
    """A short category of why a sample was not solved: the first device named in it, else the
    solver's reason up to its first detail."""
    head = reason.split(";", 1)[0].strip()
    dev = head.split(":", 1)[0].strip()
    if ":" in head and (dev in ("inclinometer", "met", "turntable") or dev.startswith("camera ")):
        return f"{dev} failed"
    return head.split("(", 1)[0].strip()[:80] or "unknown"


def _process(q, acq, frame_writer, solver, tracker, fixes, recorder, stats, view, result, where, on_sample, stop) -> None:
    while True:
        try:
            item = q.get(timeout=0.25)
        except queue.Empty:
            if not acq.is_alive() and q.empty():
                return
            continue
        if item is _END:
            return
        if stop.is_set() and frame_writer.error:
            continue  # the writer has stopped the run: what follows is not recorded
        line, fix = _handle(item, frame_writer, solver, tracker, fixes, recorder, stats, result, where)
        view.update(stats)
        if on_sample is not None:
            on_sample(result, line, fix)


def _drain(q, acq, frame_writer, solver, tracker, fixes, recorder, stats, result, where) -> None:
    """After Ctrl-C: the samples already taken are still written and solved."""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        try:
            item = q.get(timeout=0.25)
        except queue.Empty:
            if not acq.is_alive():
                return
            continue
        if item is _END:
            return
        if not frame_writer.error:
            _handle(item, frame_writer, solver, tracker, fixes, recorder, stats, result, where)


# ------------------------------------------------------------------------------ front doors
def run_twin_session(out, *, seed: int = 1, config: RunConfig | None = None, device=None, budget=None, clock: str = "fast",
                     faults=None, bias="paper", view=None, calibration=None, **kwargs) -> RunResult:
    """A session from the paper's field twin (:func:`field_twin`), its truth recorded.

    calibration: a calibrated device (Device or file, e.g. from
    :func:`field.calibration_night.calibrate_field_head`) to solve with instead of the nominal
    one; the twin's head and world stay those of ``device`` and ``seed``."""
    twin = field_twin(seed, device=device, budget=budget, clock=clock, faults=faults, bias=bias)
    solve_with, device_file = solving_device(twin.nominal, calibration)
    return run_session(twin.devices(), out, device=solve_with, device_file=device_file, config=config,
                       site=twin.site_info(), reference=twin.reference_info(), truth_source=twin, view=view, **kwargs)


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


def replay_session(folder, device=None, *, out=None, solver: Solver | None = None, progress=None) -> dict:
    """Re-solve every recorded sample of a session (e.g. with a new calibration) as the runner
    did (lost-in-space first, tracking after), into ``out`` (default ``FOLDER/replay``):
    fixes.jsonl and the summary. ``device``: a Device or device file (default: the session's).
    Returns the summary."""
    from field import summary as summ
    from hil.device import load_device
    from hil.session import Session

    session = Session(folder)
    dev = device if isinstance(device, Device) else (load_device(device) if device else session.device())
    site = session.site or {}
    dov = ConstantDeflection(*site["dov_arcsec"]) if site.get("dov_arcsec") else None
    solver = solver or Solver(dev, dov=dov)
    dest = Path(out) if out is not None else session.folder / "replay"
    dest.mkdir(parents=True, exist_ok=True)
    tracker = Tracker()
    fixes = _JsonlFile(dest / FIXES, sync_every=100)
    try:
        for sample in session.samples():
            line = sample.to_json()
            line.pop("truth", None)
            frames = {}
            for cam in dev.camera_names:
                try:
                    frames[cam] = session.frame(sample, cam)
                except SessionError:
                    frames[cam] = None
            if sample.errors and sample.utc is None:
                fix = Fix(ok=False, sample=sample.sample, reason="; ".join(sample.errors))
            else:
                plan_deg = float(line.get("plan_turntable_deg") or 0.0)
                fix = solve_line(solver, line, frames, tracker.prior(line.get("turntable_deg"), plan_deg),
                                 site.get("height_m"))
                tracker.update(fix, line.get("turntable_deg"), plan_deg)
            fixes.write(fix_line(fix, line))
            if progress is not None:
                progress(fix)
    finally:
        fixes.close()
    meta = {"replay_of": str(session.folder), "device": str(device) if device is not None else "session's"}
    (dest / "replay.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return summ.write_summary(session.folder, fixes_path=dest / FIXES, dest=dest)

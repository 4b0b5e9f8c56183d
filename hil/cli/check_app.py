"""``hil check``: is the head fit for a night in the field? One command, with numbers.

    hil check --device head.toml [--mock | --real | --mock-cameras] [--only PHASES] [--record OUT.json] [--fault NAME[=VALUE]]

Runs the plan of :mod:`hil.check.phases` (connect, inclinometer, met, turntable, camera, sync,
fix) on the device file's connections (``--real``), or on the digital twin (``--mock``); with
neither, on the twin when there is no device file (the paper's head) or it has no
``[connections]``, else on the connections (:func:`hil.cli.common.uses_twin`).
``--mock-cameras`` takes the cameras from the twin and the other devices from the connections
(the sensors on the bench, or the emulators of ``python -m mocks.bench``, before the cameras).
A live view on stderr follows the phases; the full table of measurements and the verdict go to
stdout. ``--record OUT.json`` writes the JSON test record (hil/check/schema.json) and a Rerun
recording ``OUT.rrd`` beside it (or at ``--rrd PATH``); an existing record or recording is
refused (exit 2, before any device is opened) unless ``--overwrite`` is given.

Exit codes: 0 pass; 0 marginal (every measurement within its limits but some close to them: a
warning names them); 1 fail (a measurement outside its limits, a phase that ended in error, or
nothing checked at all); 2 bad input (device file, limits file, budget, unknown phase or fault).

Faults for the twin (``--fault``, repeatable; CI uses them to show each failure):

    noisy-inclinometer[=SCALE]   inclinometer noise x SCALE (default 3)
    stuck-met[=N]                met sensor repeats its N-th reading forever (default 1)
    backlash[=ARCSEC]            turntable backlash (default 30")
    hot-pixels[=FRACTION]        fraction of hot pixels of every camera (default 0.01)
    clock-offset[=MS | CAM:MS]   a camera's time stamps off by MS ms (default the last camera, 50 ms)

Registered on the ``hil`` app by :mod:`hil.cli` (``app.command("check")(check)``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from hil.cli.common import (SEED_DEFAULT, fail, mock_cameras_mode, mock_real_option, refuse_existing, say, say_devices,
                            uses_twin)
from hil.errors import HilError

__all__ = ["check", "FAULTS", "parse_faults", "ConsoleView"]

#: --fault NAME -> (Faults field, default value, unit, help)
FAULTS = {
    "noisy-inclinometer": ("inclinometer_noise_scale", 3.0, "x", "inclinometer noise times SCALE"),
    "stuck-met": ("met_stuck_after", 1, "readings", "met sensor stuck after N readings"),
    "backlash": ("backlash_arcsec", 30.0, "arcsec", "turntable backlash"),
    "hot-pixels": ("hot_pixel_fraction", 0.01, "of the pixels", "hot pixels on every camera"),
    "clock-offset": ("camera_clock_offset_s", 50.0, "ms", "one camera's clock offset"),
}

_STYLE = {"pass": "green", "marginal": "yellow", "fail": "bold red", "error": "bold red", "skip": "dim"}


def parse_faults(specs: list[str], camera_names: list[str]):
    """A mocks.twin.Faults from ``--fault`` values (see the module docstring); ValueError naming a
    bad one."""
    from mocks.twin import Faults

    values: dict = {}
    for spec in specs:
        name, _, raw = spec.partition("=")
        name = name.strip()
        if name not in FAULTS:
            raise ValueError(f"unknown fault {name!r}; known: {', '.join(FAULTS)}")
        field, default, unit, _ = FAULTS[name]
        raw = raw.strip()
        try:
            if name == "clock-offset":
                cam, _, ms = raw.rpartition(":") if raw else ("", "", "")
                cam = cam or camera_names[-1]
                if cam not in camera_names:
                    raise ValueError(f"no camera {cam!r} (cameras: {', '.join(camera_names)})")
                values[field] = {cam: (float(ms) if ms else default) / 1e3}
            elif name == "stuck-met":
                values[field] = int(raw) if raw else default
            else:
                values[field] = float(raw) if raw else default
        except ValueError as exc:
            raise ValueError(f"--fault {spec!r}: {exc} (expected {name}[=VALUE], VALUE in {unit})") from None
    return Faults(**values)


def _unit(m) -> str:
    """The unit as shown on the console ("1", a pure number, is not shown)."""
    return "" if m.unit == "1" else m.unit


def _outcome_text(m) -> str:
    """The outcome, coloured; ``info`` for a measurement without a limit."""
    if m.limit is None and m.outcome.value == "pass":
        return "[dim]info[/]"
    return f"[{_STYLE[m.outcome.value]}]{m.outcome.value}[/]"


def _value_text(m) -> str:
    v = m.value
    if v is None:
        return "-"
    if isinstance(v, bool) or not isinstance(v, float):
        return str(v)
    return f"{v:.4g}"


class ConsoleView:
    """The live view: a table of phases and the latest measurements, redrawn as they come."""

    def __init__(self, console: Console, last: int = 14):
        self.console = console
        self.last = last
        self.phases: list = []
        self.state: dict[str, tuple[str, str]] = {}
        self.recent: list[tuple[str, object]] = []
        self.live: Live | None = None

    def _render(self):
        t = Table(title="hil check", expand=False)
        for col in ("phase", "status", "time s", "measurements"):
            t.add_column(col)
        for ph in self.phases:
            status, dur = self.state.get(ph.name, ("waiting", ""))
            n = sum(1 for p, _ in self.recent if p == ph.name)
            t.add_row(ph.name, f"[{_STYLE.get(status, '')}]{status}[/]" if status in _STYLE else status, dur,
                      str(n) if n else "")
        m_table = Table(show_header=True, expand=False)
        for col in ("measurement", "value", "limit", "outcome"):
            m_table.add_column(col)
        for phase, m in self.recent[-self.last:]:
            lim = m.limit.describe(_unit(m)) if m.limit is not None else ""
            m_table.add_row(f"{phase}.{m.name}", f"{_value_text(m)} {_unit(m)}".strip(), lim, _outcome_text(m))
        return Group(t, m_table)

    def _update(self):
        if self.live is not None:
            self.live.update(self._render())

    def plan_start(self, plan, phases):
        self.phases = list(phases)
        self.live = Live(self._render(), console=self.console, refresh_per_second=8, transient=True)
        self.live.start()

    def phase_start(self, phase):
        self.state[phase.name] = ("running", "")
        self._update()

    def measured(self, phase, m):
        self.recent.append((phase.name, m))
        self._update()

    def phase_end(self, result):
        self.state[result.name] = (result.outcome.value, f"{result.duration_s:.1f}")
        self._update()

    def plan_end(self, result):
        if self.live is not None:
            self.live.stop()
            self.live = None


def _result_table(result) -> Table:
    t = Table(title=f"hil check: {result.outcome.value.upper()}", show_lines=False)
    for col in ("phase", "measurement", "value", "limit", "outcome"):
        t.add_column(col)
    for p in result.phases:
        if p.outcome.value in ("error", "skip"):
            t.add_row(p.name, f"[{_STYLE[p.outcome.value]}]{p.error or p.skip_reason}[/]", "", "",
                      f"[{_STYLE[p.outcome.value]}]{p.outcome.value}[/]")
        for m in p.measurements:
            lim = m.limit.describe(_unit(m)) if m.limit is not None else ""
            t.add_row(p.name, m.name, f"{_value_text(m)} {_unit(m)}".strip(), lim, _outcome_text(m))
    return t


def _limits_table(limits) -> Table:
    t = Table(title="hil check limits")
    for col in ("key", "limit", "source"):
        t.add_column(col)
    for row in limits.table():
        t.add_row(row["key"], row["limit"], row["source"])
    return t


def _verdict(result, out: Console, err: Console) -> None:
    fails = [(p, m) for p in result.phases for m in p.measurements if m.outcome.value == "fail"]
    errors = [p for p in result.phases if p.outcome.value == "error"]
    for p, m in fails:
        out.print(f"FAIL {p.name}.{m.summary()}" + (f" [{m.note}]" if m.note else ""), markup=False, highlight=False)
    for p in errors:
        out.print(f"ERROR {p.name}: {p.error}", markup=False, highlight=False)
    marg = result.marginals()
    if marg:
        say(f"marginal (within limits, close to them): {', '.join(marg)}", stream=err)
    ran = [p for p in result.phases if p.outcome.value != "skip"]
    skipped = [p.name for p in result.phases if p.outcome.value == "skip"]
    out.print(f"{result.outcome.value.upper()}: {len(ran)} phase(s) run in {result.duration_s:.1f} s"
              + (f", skipped: {', '.join(skipped)}" if skipped else "")
              + (f"; failed: {', '.join(result.failures())}" if result.failures() else ""), highlight=False)


def check(
    device: Optional[Path] = typer.Option(None, "--device", help="Device file (default: the paper's head, on the twin)."),
    mock: Optional[bool] = mock_real_option(),
    only: Optional[str] = typer.Option(None, "--only", help="Comma-separated phases to run: connect, inclinometer, "
                                                             "met, turntable, camera, sync, fix (default: all)."),
    record: Optional[Path] = typer.Option(None, "--record", help="Write the JSON test record here (and a Rerun .rrd beside it)."),
    rrd: Optional[Path] = typer.Option(None, "--rrd", help="Where the Rerun recording goes (default: the record's path with .rrd)."),
    fault: List[str] = typer.Option([], "--fault", help="Twin fault NAME[=VALUE]: noisy-inclinometer, stuck-met, "
                                                         "backlash, hot-pixels, clock-offset (repeatable)."),
    seed: int = typer.Option(SEED_DEFAULT, "--seed", min=0, help="Seed of the twin."),
    budget: Optional[Path] = typer.Option(None, "--budget", help="Error budget TOML (default: the paper's Table 1)."),
    limits_file: Optional[Path] = typer.Option(None, "--limits", help="Limits TOML overriding the device file's [limits]."),
    inclinometer_s: float = typer.Option(30.0, "--inclinometer-s", help="Inclinometer noise/stability time (s)."),
    inclinometer_period_s: float = typer.Option(0.1, "--inclinometer-period-s", help="Between inclinometer readings (s)."),
    met_s: float = typer.Option(60.0, "--met-s", help="Met sensor plausibility/drift time (s)."),
    met_period_s: float = typer.Option(1.0, "--met-period-s", help="Between met readings (s)."),
    dark_exposure_s: float = typer.Option(1.0, "--dark-exposure-s", help="Exposure of the long dark frames (s)."),
    sync_shots: int = typer.Option(5, "--sync-shots", min=1, help="Triggers for the time-stamp check."),
    fix_samples: int = typer.Option(3, "--fix-samples", min=1, help="Samples solved end to end."),
    list_limits: bool = typer.Option(False, "--list-limits", help="Print every limit with its source and exit."),
    json_out: bool = typer.Option(False, "--json", help="Print the JSON record to stdout instead of the table."),
    mock_cameras: bool = typer.Option(False, "--mock-cameras", help="Cameras from the digital twin, the other devices "
                                                                     "from the device file's connections."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --record file and its Rerun "
                                                               "recording (without it they are refused)."),
):
    """Check the head's hardware: measurements with limits from the device file and the error budget."""
    from hil.check.limits import load_limits
    from hil.check.phases import CheckOptions, default_plan, run_check
    from hil.check.record import build_record, device_identities, exit_code, write_record, write_rerun
    from hil.device import load_device
    from hil.cli.common import open_devices

    err = Console(stderr=True, soft_wrap=True)
    out = Console(highlight=False, width=None if sys.stdout.isatty() else 132)
    rrd_file = rrd if rrd is not None else (None if record is None else Path(record).with_suffix(".rrd"))
    if not list_limits:  # before any device is opened: a typo must not replace an earlier record
        refuse_existing([record] if record is not None else [], overwrite, "--record")
        refuse_existing([rrd_file] if rrd_file is not None else [], overwrite, "--record" if rrd is None else "--rrd")
    try:
        options = CheckOptions(inclinometer_s=inclinometer_s, inclinometer_period_s=inclinometer_period_s,
                               met_s=met_s, met_period_s=met_period_s, dark_exposure_s=dark_exposure_s,
                               sync_shots=sync_shots, fix_samples=fix_samples)
        phases = None if only is None else [p for p in only.split(",")]
        default_plan().select(phases)  # unknown phase names stop here, before any device is touched
        dev = load_device(device) if device is not None else None
        names = dev.camera_names if dev is not None else ["cam0", "cam1", "cam2"]
        faults = parse_faults(list(fault), names) if fault else None
        twin_run = uses_twin(mock_cameras_mode(mock, mock_cameras), dev, "--mock-cameras" if mock_cameras else "--real")
        if faults is not None and not twin_run:
            raise ValueError("--fault applies to the digital twin only (add --mock)")
        twin_kw = {"faults": faults} if faults is not None else {}
        if budget is not None:
            twin_kw["budget"] = budget
        say_devices(twin_run, dev, mock, seed if twin_run or mock_cameras else None, mock_cameras=mock_cameras)
        if mock_cameras:
            from hil.cli.devices_app import hybrid_devices

            devices, twin = hybrid_devices(dev, seed), None
        else:
            devices, twin = open_devices(dev, twin_run, seed=seed, **twin_kw)
        dev = twin.nominal if twin is not None else dev
        limits = load_limits(dev, budget, limits_file)
    except (HilError, ValueError) as exc:
        fail(exc, stream=err)
    if list_limits:
        out.print(_limits_table(limits))
        raise typer.Exit(0)
    identities = device_identities(devices)
    view = None if json_out else ConsoleView(err)
    try:
        result = run_check(devices, dev, limits=limits, budget=limits.budget, options=options, only=phases,
                           listener=view)
    finally:
        if view is not None and view.live is not None:
            view.live.stop()
        devices.close()
    rec = build_record(result, devices=devices, device=dev, device_file=device, mock=twin is not None, twin=twin,
                       options=options, limits=limits, identities=identities)
    try:
        if record is not None:
            write_record(rec, record)
        if rrd_file is not None:
            write_rerun(result, rrd_file)
    except OSError as exc:
        fail(f"cannot write the record: {exc}", stream=err)
    if json_out:
        sys.stdout.write(json.dumps(rec, allow_nan=False) + "\n")
    else:
        out.print(_result_table(result))
        _verdict(result, out, err)
    raise typer.Exit(exit_code(result.outcome))

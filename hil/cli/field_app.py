"""``hil field``: run a field session, re-solve one, rebuild its summary (a typer sub-app).

Wired into the ``hil`` command as ``app.add_typer(field_app, name="field")``::

    hil field run --out night-01                       # the paper's field twin, four positions
    hil field run --device head.toml --out night-01    # the real head of the device file
    hil field calibrate --out cal                      # the twin's head calibrated on a surveyed pillar
    hil field run --calibration cal/calibrated.toml --out night-02   # ... and solved with it
    hil field run --resume night-01                    # continue an interrupted session
    hil field replay night-01 --device calibrated.toml
    hil field report night-01

Exit codes (hil.errors, docs/reliability.md): 0 ran to the end and solved; 1 nothing solved
(however the run ended: the summary says why); 2 bad input (message naming the file and field,
no traceback; nothing taken); 3 stopped early or a record could not be written (disk full or
read-only, I/O error, acquisition failure); 130 interrupted by Ctrl-C, 143 by SIGTERM, after
writing what was taken and its summary.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Optional

import typer

from hil.cli.common import (OVERWRITE_HELP, SCHEDULER, SEED_DEFAULT, WORKERS, console, given_options, mock_real_option,
                            out, print_json, refuse_existing, refuse_options, say, say_devices, sub_app, uses_twin)
from hil.cli.common import fail as _fail
from hil.errors import (EXIT_INTERRUPTED, EXIT_NOTHING_SOLVED, EXIT_STOPPED, EXIT_TERMINATED, HilError,
                        WriteError)

field_app = sub_app("Field sessions (the paper's section 5): run, replay, report.")


def parse_faults(items: list[str]) -> dict:
    """``KEY=VALUE`` twin faults (mocks.twin.Faults): ``inclinometer_stuck_after=50``,
    ``timeout_every.cam1=20`` (every 20th call of cam1 times out). ValueError naming the item."""
    faults: dict = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--fault {item!r}: expected KEY=VALUE, e.g. timeout_every.inclinometer=7")
        key, value = (x.strip() for x in item.split("=", 1))
        try:
            num = json.loads(value)
        except json.JSONDecodeError:
            raise ValueError(f"--fault {item!r}: VALUE must be a number") from None
        if key.startswith("timeout_every."):
            faults.setdefault("timeout_every", {})[key.split(".", 1)[1]] = int(num)
        else:
            faults[key] = num
    return faults


def parse_bias(text: str):
    """``paper``, ``drawn`` or ``RHO,TAU`` (arcsec)."""
    if text in ("paper", "drawn"):
        return text
    try:
        rho, tau = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--bias {text!r}: expected paper, drawn or RHO,TAU in arcsec") from None
    return rho, tau


def _print_summary(summary: dict, json_out: bool) -> None:
    from field.summary import format_table

    if json_out:
        print_json(summary)
    else:
        out.print(format_table(summary), markup=False)


_SIGNALLED = {"signal": ""}


def _sigterm_as_interrupt():
    """Before and after the session (connecting devices, building the twin), SIGTERM ends the
    command like Ctrl-C; while it runs, the session takes both signals itself."""
    _SIGNALLED["signal"] = ""

    def handler(signum, frame):
        _SIGNALLED["signal"] = "SIGTERM"
        raise KeyboardInterrupt

    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (e.g. under a test runner's thread): leave it
        return None


class _NoticeView:
    """The view of ``--no-live``: only the session's notices (after Ctrl-C and the like)."""

    started = False

    def start(self, total: int, plan) -> None:
        self.started = True

    def update(self, stats) -> None: ...

    def notice(self, text: str) -> None:
        console.print(text, style="yellow", highlight=False, markup=False)

    def stop(self) -> None: ...


#: Options a resumed run takes from the session itself (--resume refuses them).
_SESSION_OPTIONS = ("out_dir", "calibration", "samples", "rate", "plan", "clock", "seed", "budget", "bias", "fault",
                    "site", "dov", "true_dov", "reference_azimuth", "tilt_reads", "frames_every", "all_frames", "recording", "png",
                    "frames", "full_every", "overwrite")


def _resume(ctx: typer.Context, folder: Path, device: Optional[Path], mock: Optional[bool], view, figures: bool = True):
    """``--resume FOLDER``: the twin's session made again from session.json, or a real head's
    with the connections of ``--device`` (default: the session's own device file). The session
    decides which: ``--real`` on a twin's session and ``--mock`` on a real head's are refused.
    ``figures``: whether this run draws the summary's figures (not a setting of the session)."""
    from field.runner import RunConfig, run_session
    from field.twin import resume_twin_session
    from hil.errors import SessionError
    from hil.session import Session
    from hil.cli.common import open_devices

    given = given_options(ctx, _SESSION_OPTIONS)
    if given:
        raise ValueError(f"--resume continues the session with its own settings; drop {', '.join(given)}")
    session = Session(folder)
    settings = session.meta.get("field") or {}
    if "plan_steps" not in settings:
        raise SessionError("not a field run's session (session.json has no 'field' plan): cannot resume",
                           file=folder / "session.json", field="field")
    is_twin = isinstance(settings.get("twin"), dict)
    if mock is not None and bool(mock) != is_twin:
        raise ValueError(f"{folder} is {'the digital twin' if is_twin else 'a real head'}'s session: it resumes on "
                         f"{'the twin' if is_twin else 'its devices'}; drop {'--real' if is_twin else '--mock'}")
    if is_twin and device is not None:
        raise ValueError(f"{folder} is the digital twin's session: it resumes with its own device file; drop --device")
    if is_twin:
        console.print(f"resuming the twin session {folder} (its seed, bias and faults; the fast clock)", highlight=False,
                      markup=False)
        return resume_twin_session(folder, view=view, config=RunConfig(figures=figures))
    head = load_or_none(device) or session.device()
    if not head.tables.get("connections"):
        raise ValueError(f"{folder} is a real head's session: --resume needs the head's device file with its "
                         "connections table (--device HEAD.toml)")
    devices, _ = open_devices(head, mock=False)
    devices.connect()
    try:
        console.print(f"resuming {folder} with the devices of {head.source or 'the session device file'}",
                      highlight=False, markup=False)
        return run_session(devices, folder, device=session.device(), view=view, resume=True,
                           config=RunConfig(figures=figures))
    finally:
        devices.close()


@field_app.command("run")
def run(
    ctx: typer.Context,
    out_dir: Optional[Path] = typer.Option(None, "--out", help="Session folder to create."),
    resume: Optional[Path] = typer.Option(
        None, "--resume", help="Continue the interrupted session in this folder with its own plan and settings, "
                               "appending (the twin's is made again; a real head needs --device with its connections)."),
    device: Optional[Path] = typer.Option(None, "--device", help="Device file (default: the paper's nominal head)."),
    mock: Optional[bool] = mock_real_option(),
    calibration: Optional[Path] = typer.Option(
        None, "--calibration", help="Solve with this calibrated device file ('hil field calibrate', 'hil calibrate solve'); "
                                    "the head (its connections, or the twin's world) stays that of --device."),
    samples: int = typer.Option(1000, "--samples", help="Number of samples (shared out over the plan's positions)."),
    rate: float = typer.Option(1.0, "--rate", help="Samples per second of the devices' clock (Hz)."),
    plan: Optional[str] = typer.Option(None, "--plan", help="single, reversal, four-position (default) or a plan file."),
    clock: str = typer.Option("fast", "--clock", help="Twin only: fast (as fast as possible) or realtime."),
    seed: int = typer.Option(SEED_DEFAULT, "--seed", help="Twin only: seed of the world."),
    budget: Optional[Path] = typer.Option(None, "--budget", help="Twin only: error budget TOML (default: Table 1)."),
    bias: str = typer.Option("paper", "--bias", help="Twin only: inclinometer bias: paper, drawn or RHO,TAU arcsec."),
    fault: list[str] = typer.Option([], "--fault", help="Twin only: a fault KEY=VALUE (mocks.twin.Faults), repeatable."),
    site: Optional[tuple[float, float, float]] = typer.Option(
        None, "--site", help="Surveyed LAT LON HEIGHT (deg, deg, m); on the twin, the site its world is built at "
                             "(default: the paper's Changchun pillar)."),
    dov: Optional[tuple[float, float]] = typer.Option(
        None, "--dov", help="Deflection data XI ETA (arcsec) handed to the solver; on the twin default: the true "
                            "deflection plus the budget's data error."),
    true_dov: Optional[tuple[float, float]] = typer.Option(
        None, "--true-dov", help="Twin only: the world's true deflection of the vertical XI ETA (arcsec; default: "
                                 "2.5 -3.0 at the paper's site, 0 0 at another --site)."),
    reference_azimuth: Optional[float] = typer.Option(None, "--reference-azimuth",
                                                      help="Real head: geodetic azimuth of X_B at turntable 0 (deg)."),
    tilt_reads: int = typer.Option(10, "--tilt-reads", help="Inclinometer readings averaged per sample."),
    frames_every: int = typer.Option(10, "--frames-every", help="Frames in the recording every N samples (0: none)."),
    all_frames: bool = typer.Option(False, "--all-frames", help="Every sample's frames in the recording."),
    recording: bool = typer.Option(True, "--recording/--no-recording", help="Write session.rrd."),
    png: str = typer.Option("rle", "--png", help="Frame files: rle (lossless, 0.57 MB a frame) or stored (1.6 MB, faster)."),
    frames: Optional[str] = typer.Option(None, "--frames", show_default=False,
                               help="Frames kept: stamps (the tracking windows' stamps and every --full-every-th sample "
                                    "in full, ~0.08 MB a sample, re-solvable to the same fixes), full (every frame, "
                                    "1.7 MB a sample) or none (centroids only: not re-solvable). Default: the plan "
                                    "file's 'frames', else stamps."),
    full_every: Optional[int] = typer.Option(None, "--full-every", show_default=False,
                                             help="With --frames stamps: every N-th sample in full (default: the plan "
                                                  "file's 'full_every', else 100)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    live: bool = typer.Option(True, "--live/--no-live", help="Live console view."),
    figures: bool = typer.Option(True, "--figures/--no-figures",
                                 help="Draw the summary's two figures at the end (--no-figures: the summary says "
                                      "they were not drawn; 'hil field report' draws them later)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
):
    """Take, solve and record a field session (Ctrl-C ends it cleanly with its summary)."""
    from field.console import LiveView
    from field.runner import RunConfig

    previous = _sigterm_as_interrupt()
    view = LiveView(console) if live else _NoticeView()
    folder = resume or out_dir
    try:
        if (out_dir is None) == (resume is None):
            raise ValueError("give --out FOLDER for a new session, or --resume FOLDER to continue one")
        if resume is not None:
            result = _resume(ctx, resume, device, mock, view, figures)
        else:
            config = RunConfig(samples=samples, rate_hz=rate, plan=plan, tilt_reads=tilt_reads,
                               frame_every=1 if all_frames else frames_every, recording=recording, overwrite=overwrite,
                               frame_png=png, frames=frames, full_every=full_every, figures=figures)
            result = _new_run(ctx, out_dir, config, device, mock, calibration, clock, seed, budget, bias, fault, site,
                              dov, true_dov, reference_azimuth, view)
    except KeyboardInterrupt:
        code = EXIT_TERMINATED if _SIGNALLED["signal"] == "SIGTERM" else EXIT_INTERRUPTED
        if getattr(view, "started", False):
            console.print(f"stopped at once (the third stop request): every record is whole up to where it "
                          f"stopped; 'hil field report {folder}' summarises it, 'hil field run --resume {folder}' "
                          "goes on", style="yellow", highlight=False, markup=False)
        else:
            console.print("[yellow]interrupted before the first sample[/]")
        raise typer.Exit(code)
    except WriteError as exc:
        _fail(exc, EXIT_STOPPED)
    except (HilError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    try:
        _report_run(result, folder, json_out)
    except KeyboardInterrupt:  # Ctrl-C while printing: everything is written already
        raise typer.Exit(EXIT_INTERRUPTED) from None


#: Options of ``hil field run`` that set the twin's world, and those that describe a real head's pillar
#: only. ``--site`` and ``--dov`` apply to both: on the twin they build its world at the site and
#: hand the solver that deflection data.
TWIN_ONLY = ("clock", "seed", "budget", "bias", "fault", "true_dov")
REAL_ONLY = ("reference_azimuth",)


def _new_run(ctx, out_dir: Path, config, device, mock, calibration, clock, seed, budget, bias, fault, site, dov,
             true_dov, reference_azimuth, view):
    """A new session: the twin's, or the real head's of a device file with [connections]. An
    option that does not apply to the one chosen is refused, not ignored: the twin's reference
    azimuth is its world's (session.json records it), and a real head has no seed, budget,
    bias, faults, fast clock or true deflection."""
    from field.runner import run_session, solving_device
    from field.twin import run_twin_session
    from hil.cli.common import open_devices
    from mocks.twin import Faults

    config.check()
    dev = load_or_none(device)
    twin_run = uses_twin(mock, dev)
    say_devices(twin_run, dev, mock, seed if twin_run else None)
    if twin_run:
        refuse_options(ctx, REAL_ONLY, "to the digital twin: its reference azimuth is its world's (recorded in "
                                       "session.json); it is for a real head's pillar")
        if clock not in ("fast", "realtime"):
            raise ValueError(f"--clock must be fast or realtime, got {clock!r}")
        faults = Faults.from_dict(parse_faults(fault))
        where = "the paper's field site" if site is None else f"the site {site[0]:.6f} {site[1]:.6f} {site[2]:.1f} m"
        console.print(f"digital twin of {where} (seed {seed}, clock {clock}, bias {bias}"
                      + ("" if true_dov is None else f", true deflection {true_dov[0]:+.2f}\" {true_dov[1]:+.2f}\"")
                      + ("" if dov is None else f", deflection data {dov[0]:+.2f}\" {dov[1]:+.2f}\"")
                      + f"); solving with {calibration or 'the nominal device'}", highlight=False, markup=False)
        if calibration is None:
            console.print("[yellow]note:[/] the head's calibration errors stay in the result; "
                          "'hil field calibrate' first, then --calibration, removes them", highlight=False)
        return run_twin_session(out_dir, seed=seed, config=config, device=dev, budget=budget, clock=clock,
                                faults=faults, bias=parse_bias(bias), view=view, calibration=calibration, site=site,
                                true_dov=true_dov, dov=dov)
    refuse_options(ctx, TWIN_ONLY, f"to the real head of {device} (its [connections]); they set the twin's world "
                                   "(--mock uses the twin)")
    devices, _ = open_devices(dev, mock=False)
    solve_with, solve_file = solving_device(dev, calibration)
    site_obj = None if site is None else {"lat_deg": site[0], "lon_deg": site[1], "height_m": site[2],
                                          **({"dov_arcsec": list(dov)} if dov else {})}
    ref = None if reference_azimuth is None else {"azimuth_deg": reference_azimuth, "kind": "geodetic"}
    devices.connect()
    try:
        return run_session(devices, out_dir, device=solve_with, device_file=solve_file or device, config=config,
                           site=site_obj, reference=ref, view=view)
    finally:
        devices.close()


def _report_run(result, folder: Path, json_out: bool) -> None:
    """Print a run's summary and what went wrong, and exit with the run's code."""
    if result.summary is not None:
        _print_summary(result.summary, json_out)
    elif json_out:
        print_json({"run": result.as_dict()})
    for note in result.notes:
        console.print(f"note: {note}", highlight=False, markup=False)
    again = result.fix_records - result.recorded
    console.print(f"{result.recorded} samples recorded, {result.solved} solved, in {result.elapsed_s:.1f} s -> {folder}"
                  + (f" (resumed at sample {result.first_sample}" + (f"; {again} recorded before solved now" if again > 0
                                                                      else "") + ")" if result.first_sample else ""),
                  highlight=False, markup=False)
    if result.not_recorded:
        console.print("[red]taken but not recorded:[/] " + ", ".join(f"{k} {v}" for k, v in result.not_recorded.items()),
                      highlight=False)
    for f in result.faults:
        console.print("[red]fault:[/] ", end="")
        console.print(f, highlight=False, markup=False)
    code = result.exit_code()
    if code == EXIT_NOTHING_SOLVED:
        console.print("[red]no sample was solved[/] (the summary says why)", highlight=False)
    elif result.interrupted:
        console.print(f"session {'terminated' if result.signal == 'SIGTERM' else 'interrupted'}; what was "
                      f"taken is recorded and summarised; 'hil field run --resume {folder}' goes on", style="yellow",
                      highlight=False, markup=False)
    if result.faults and code != EXIT_NOTHING_SOLVED:
        console.print("[red]session stopped early or not all written:[/] ", end="")
        console.print(result.stopped, highlight=False, markup=False)
    raise typer.Exit(code)


@field_app.command("calibrate")
def calibrate(
    out_dir: Path = typer.Option(..., "--out", help="Folder for the calibration session, calibrated.toml and its fit."),
    device: Optional[Path] = typer.Option(None, "--device", help="Nominal device file (default: the paper's nominal head)."),
    seed: int = typer.Option(SEED_DEFAULT, "--seed", help="Seed of the field twin whose head is calibrated."),
    budget: Optional[Path] = typer.Option(None, "--budget", help="Error budget TOML (default: Table 1)."),
    bias: str = typer.Option("paper", "--bias", help="The head's inclinometer bias: paper, drawn or RHO,TAU arcsec."),
    positions: int = typer.Option(8, "--positions", min=2, help="Turntable positions (each angle with its reversal)."),
    frames: int = typer.Option(10, "--frames", min=1, help="Frames per position."),
    reference_sigma: float = typer.Option(0.3, "--reference-sigma", min=0.0,
                                          help="1-sigma of the pillar's surveyed reference azimuth (arcsec; 0: exact)."),
    crossval: bool = typer.Option(True, "--crossval/--no-crossval", help="Fit two halves apart and compare."),
    report: bool = typer.Option(True, "--report/--no-report", help="Write the calibration report (PNG plots) to OUT/report."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    json_out: bool = typer.Option(False, "--json", help="Print the calibration night's record as JSON."),
):
    """Twin only: the calibration night of the field twin's head on a surveyed pillar, solved with the
    reference gauge; then 'hil field run --mock --calibration OUT/calibrated.toml'."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from calibration.plan import make_plan
    from field.calibration_night import calibrate_field_head

    try:
        plan = make_plan(positions, frames)
        console.print(f"calibration night of the field twin's head (seed {seed}) on the surveyed pillar: "
                      f"{plan.total_frames} samples", highlight=False)
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeRemainingColumn(), console=console, transient=True) as bar:
            task = bar.add_task("capture", total=plan.total_frames)

            def captured(done, total, line, stars):
                bar.update(task, completed=done, total=total,
                           description=f"capture {line.get('plan_turntable_deg', 0):7.2f} deg")

            def fitting(stage, done, total):
                bar.update(task, description=stage)

            night = calibrate_field_head(out_dir, seed=seed, device=load_or_none(device), budget=budget,
                                         bias=parse_bias(bias), plan=plan, reference_sigma_arcsec=reference_sigma,
                                         crossval=crossval, report=report, overwrite=overwrite,
                                         capture_progress=captured, fit_progress=fitting)
    except (HilError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    record = night.record
    # with --json the record is the result (stdout); the readable lines go to stderr with the rest
    # of the messages, so that a terminal still shows them and the next step
    text = console if json_out else out
    if json_out:
        print_json(record)
    t = record["truth"]
    text.print(f"{record['capture']}", highlight=False, markup=False)
    text.print(f"gauge {record['gauge']}; turntable zero +- {record['turntable_zero_sigma_arcsec']:.2f}\"", highlight=False, markup=False)
    text.print(f"against the twin's true head: turn about Z_B {t['nominal_vs_true_arcsec']['azimuth']:+.2f}\" nominal, "
              f"{t['calibrated_vs_true_arcsec']['azimuth']:+.2f}\" calibrated; inclinometer bias error "
              f"({t['bias_error_arcsec'][0]:+.2f}\", {t['bias_error_arcsec'][1]:+.2f}\"); the reference's survey error "
              f"{t['reference_survey_error_arcsec']:+.2f}\"", highlight=False)
    for w in record["warnings"]:
        say(w)
    if record.get("report"):
        text.print(f"report: {night.folder / record['report']}", highlight=False, markup=False)
    text.print(f"wrote {night.device_file}; next: hil field run --mock --seed {seed} --calibration {night.device_file} "
              f"--out SESSION", highlight=False, markup=False)


def load_or_none(path: Optional[Path]):
    """The device file at ``path``, or None."""
    from hil.device import load_device

    return load_device(path) if path else None


@field_app.command("replay")
def replay(
    sessions: list[Path] = typer.Argument(..., help="Session folder(s) of field runs (e.g. night-*/)."),
    device: Optional[Path] = typer.Option(None, "--device", help="Device file to solve with (default: the session's)."),
    out_dir: Optional[Path] = typer.Option(None, "--out",
                                           help="Where the new fixes and summary go (default SESSION/replay; "
                                                "one session only)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    workers: int = WORKERS,
    scheduler: Optional[str] = SCHEDULER,
):
    """Re-solve every recorded sample (e.g. with a new calibration) and summarise, session by
    session; each replay folder gets a copy of the device file it was solved with.
    --workers/--scheduler give the same fixes as one process (hil.replay)."""
    from contextlib import nullcontext

    from field.runner import FIXES, replay_session
    from field.summary import SUMMARY_JSON, SummaryNotWritten
    from hil.parallel import check_workers, dask_client

    code = 0
    try:
        if out_dir is not None and len(sessions) > 1:
            raise HilError(f"--out is for one session; {len(sessions)} were given (each replay goes to SESSION/replay)")
        for session in sessions:
            dest = out_dir if out_dir is not None else session / "replay"
            refuse_existing([dest / FIXES, dest / SUMMARY_JSON, dest / "replay.json"], overwrite)
        check_workers(workers)
        parallel = scheduler is not None or workers > 1
        with (dask_client(workers, scheduler) if parallel else nullcontext()) as client:
            for session in sessions:
                try:
                    summary = replay_session(session, device, out=out_dir, client=client, bar=True)
                except SummaryNotWritten as exc:
                    summary, code = exc.summary, EXIT_STOPPED
                    say(exc, "error", "red")
                if len(sessions) > 1 and not json_out:
                    console.print(str(session), style="bold", markup=False, highlight=False)
                _print_summary(summary, json_out)
                if not summary["fixes_solved"]:
                    say(f"{session}: no sample was solved", "error", "red")
                    code = code or EXIT_NOTHING_SOLVED
    except WriteError as exc:
        _fail(exc, EXIT_STOPPED)
    except (HilError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    raise typer.Exit(code)


@field_app.command("report")
def report(
    session: Path = typer.Argument(..., help="Session folder of a field run."),
    fixes: Optional[Path] = typer.Option(None, "--fixes", help="Fix records to use (default SESSION/fixes.jsonl)."),
    out_dir: Optional[Path] = typer.Option(
        None, "--out", help="Where the summary and figures go (default: beside the fix records, where they are rebuilt)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
):
    """Rebuild the summary of a session: summary.json, summary.txt and the figures. Beside the fix
    records they are rebuilt from those records (replaced: nothing else is in them); in another
    --out an existing summary is refused without --overwrite."""
    from field.summary import FIG9, FIG10, SUMMARY_JSON, SUMMARY_TXT, SummaryNotWritten, write_summary

    code = 0
    dest = out_dir if out_dir is not None else (None if fixes is None else Path(fixes).parent)
    if out_dir is not None:
        refuse_existing([out_dir / n for n in (SUMMARY_JSON, SUMMARY_TXT, FIG9, FIG10)], overwrite)
    try:
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
        summary = write_summary(session, fixes_path=fixes, dest=dest)
    except SummaryNotWritten as exc:
        summary, code = exc.summary, EXIT_STOPPED
        say(exc, "error", "red")
    except (HilError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    _print_summary(summary, json_out)
    raise typer.Exit(code)


@field_app.command("stations")
def stations(
    folders: list[Path] = typer.Argument(..., help="Session folders, one station each."),
    out: Path = typer.Option(..., "--out", help="Folder for stations.csv, stations.geojson and stations.png."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
):
    """Collect the measured deflections of the vertical of many sessions into one table (CSV,
    GeoJSON) and a map of the deflection vectors (docs/astrogeodetic.md). Existing station files
    in --out are refused without --overwrite."""
    from field.stations import StationError, station_paths, write_stations

    refuse_existing(station_paths(out).values(), overwrite)
    try:
        paths = write_stations(folders, out)
    except (StationError, HilError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
    for kind, p in paths.items():
        console.print(f"{kind}: {p}", highlight=False)

"""``hil capture`` and ``hil demo``: record a session folder; the shortest end-to-end path on the twin.

``hil capture`` records from the digital twin or the device file's connections (``--mock/--real``,
docs/cli.md).
``hil demo`` records a session from the twin (the paper's field site, Changchun, with the paper's
Table 1 errors, including a fixed inclinometer bias), solves every sample as ``hil solve`` does
and scores the fixes against the twin's truth. Both are registered on the ``hil`` app by
:mod:`hil.cli`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from hil.cli.common import (OVERWRITE_HELP, SEED_DEFAULT, console, mock_real_option, out, refuse_existing, refuse_options,
                            say_devices, uses_twin)
from hil.cli.common import fail as _fail
from hil.errors import HilError


def capture_twin_session(out, samples: int = 20, seed: int = SEED_DEFAULT, progress=None, **twin_options):
    """Record ``samples`` samples from a twin into the session folder ``out``, replacing a
    session already there (every file the suite writes, :func:`field.runner.clear_session_files`;
    files of the user's own stay)."""
    from field.runner import clear_session_files
    from mocks.twin import capture_twin

    out = Path(out)
    if out.exists():
        clear_session_files(out)
    return capture_twin(out, samples, progress=progress, seed=seed, **twin_options)


def run_demo(out_dir, samples: int, console, out, seed: int = SEED_DEFAULT) -> dict:
    """Capture, solve, score; print as it goes. Returns the score summary."""
    from rich.progress import Progress

    from hil.resolve import solve_session
    from hil.score import format_summary, score_fixes

    out_dir = Path(out_dir)
    console.print(f"[bold]1/3[/] capturing {samples} samples from the digital twin into {out_dir}")
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("capture", total=samples)
        capture_twin_session(out_dir, samples, seed=seed,
                             progress=lambda done, total, line: bar.update(task, completed=done))
    console.print("[bold]2/3[/] solving (the first run builds the star index, a few seconds)")
    fixes = []
    out.print(f"{'sample':>6} {'utc':24} {'lat_deg':>12} {'lon_deg':>13} {'azimuth_deg':>12} {'stars':>5} "
              f"{'rms_as':>6} {'mode':>13}", highlight=False)
    for fix in solve_session(out_dir):
        fixes.append(fix)
        if fix.ok:
            out.print(f"{fix.sample:>6} {fix.utc:24} {fix.lat_deg:12.7f} {fix.lon_deg:13.7f} {fix.azimuth_deg:12.7f} "
                      f"{fix.stars_used:5d} {fix.residual_rms_arcsec:6.2f} {fix.mode:>13}", highlight=False)
        else:
            out.print(f"{fix.sample:>6} {fix.utc or '':24} not solved: {fix.reason}", highlight=False, markup=False)
    console.print("[bold]3/3[/] scoring against the twin's truth (eqs. 13-15)")
    sc = score_fixes(out_dir, fixes)
    out.print(format_summary(sc), highlight=False)
    return sc.summary


def capture(
    ctx: typer.Context,
    out_dir: Path = typer.Option(..., "--out", help="Session folder to create."),
    samples: int = typer.Option(10, "--samples", min=1, help="Number of samples."),
    mock: Optional[bool] = mock_real_option(),
    device: Optional[Path] = typer.Option(None, "--device", help="Device file (default: the paper's head, on the twin)."),
    budget: Optional[Path] = typer.Option(None, "--budget", help="Error budget TOML (default: the paper's Table 1)."),
    plan: Optional[Path] = typer.Option(None, "--plan", help="Turntable plan TOML."),
    seed: int = typer.Option(SEED_DEFAULT, "--seed", help="Twin only: seed of the world."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
):
    """Record a session folder from the devices (the twin also records its truth)."""
    from rich.progress import Progress

    from hil.capture import capture_session, load_plan
    from hil.cli.common import open_devices
    from mocks.twin import build_twin

    from field.runner import clear_session_files

    try:
        twin_run = uses_twin(mock, device)
    except HilError as exc:
        _fail(exc)
    if not twin_run:
        refuse_options(ctx, ("seed", "budget"), f"to a real head (the [connections] of {device}): they set the twin's world")
    refuse_existing([out_dir / "samples.jsonl", out_dir / "session.json"], overwrite)
    say_devices(twin_run, device, mock, seed if twin_run else None)
    try:
        steps = load_plan(plan) if plan else None
        if overwrite and out_dir.exists():
            clear_session_files(out_dir, keep=[device])  # nothing of the old session stays beside the new one
        if twin_run:
            twin = build_twin(device, budget, seed=seed)
            devices, kwargs = twin.devices(), dict(truth_source=twin, device=twin.nominal,
                                                   site=twin.site_info(), reference=twin.reference_info())
        else:
            devices, _ = open_devices(device, mock=False)
            kwargs = dict(device_file=device)
        with Progress(console=console, transient=True) as bar:
            task = bar.add_task("capture", total=samples)
            res = capture_session(devices, out_dir, samples, steps,
                                  progress=lambda done, total, line: bar.update(task, completed=done, total=total),
                                  **kwargs)
        console.print(f"recorded {res.samples} samples in {res.elapsed_s:.1f} s to {out_dir}"
                      + (f" ({len(res.errors)} device errors)" if res.errors else ""))
    except HilError as exc:
        _fail(exc)


def demo(
    out_dir: Path = typer.Option(Path("out/demo"), "--out", help="Where the demo session goes."),
    samples: int = typer.Option(20, "--samples", min=1, help="Number of samples."),
    seed: int = typer.Option(SEED_DEFAULT, "--seed", help="Seed of the twin."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
):
    """Capture a short session from the twin, solve it and score it against the twin's truth."""
    refuse_existing([out_dir / "samples.jsonl", out_dir / "session.json"], overwrite)
    try:
        run_demo(out_dir, samples, console=console, out=out, seed=seed)
    except HilError as exc:
        _fail(exc)

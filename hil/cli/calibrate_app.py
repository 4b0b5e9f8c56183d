"""``hil calibrate``: plan, capture, solve and report a star-field calibration (calibration/).

A typer sub-app (``calibrate_app``) of the ``hil`` command (:mod:`hil.cli`)::

    hil calibrate plan --out plan.toml [--positions 8 --frames 10 --dwell 2 --period 1]
    hil calibrate capture --plan plan.toml --out session [--device nominal.toml] [--true-device head.toml]
    hil calibrate solve session --device nominal.toml --out calibrated.toml [--gauge auto] [--fix-bias] [--strict]
    hil calibrate report calibrated.toml --out report/

Bad input ends with a one-line message naming the file and field and exit code 2 (never a
traceback), as in every ``hil`` command.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from hil.cli.common import (OVERWRITE_HELP, SEED_DEFAULT, console, mock_real_option, out, print_json, refuse_existing,
                            refuse_options, say, say_devices, sub_app, uses_twin)
from hil.cli.common import fail as _fail
from hil.errors import HilError

#: Exit code of ``hil calibrate solve --strict`` on a FAIL verdict (as ``hil check`` on a failed check).
EXIT_VERDICT_FAIL = 1

calibrate_app = sub_app("Calibrate the cameras, mounts and inclinometer from star fields on a turntable.")


@calibrate_app.command("plan")
def plan_cmd(
    out_file: Path = typer.Option(..., "--out", help="Plan file (TOML) to write."),
    positions: int = typer.Option(8, "--positions", min=1, help="Turntable positions, equally spaced, each followed by its reversal."),
    frames: int = typer.Option(10, "--frames", min=1, help="Frames (samples) per position."),
    dwell: float = typer.Option(2.0, "--dwell", min=0.0, help="Wait after each move before the first frame (s)."),
    period: float = typer.Option(1.0, "--period", min=0.0, help="Time between frames (s)."),
    tilt_reads: int = typer.Option(10, "--tilt-reads", min=1, help="Inclinometer readings averaged per frame."),
    start: float = typer.Option(0.0, "--start", help="First turntable angle (deg)."),
    device: Optional[Path] = typer.Option(None, "--device", help="Device file whose [turntable] limits the plan must respect."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
):
    """Write a capture plan: positions spread over 360 deg with reversals, frames, dwell, weather limits."""
    from calibration.plan import check_plan, make_plan, plan_warnings
    from hil.device import load_device

    refuse_existing([out_file], overwrite)
    try:
        plan = make_plan(positions, frames, dwell_s=dwell, period_s=period, tilt_reads=tilt_reads, start_deg=start)
        check_plan(plan, load_device(device) if device else None)
        plan.save(out_file)
    except HilError as exc:
        _fail(exc)
    for w in plan_warnings(plan):
        say(w)
    out.print(f"wrote {out_file}: {len(plan.positions)} positions x {frames} frames = {plan.total_frames} samples, "
              f"about {plan.duration_s() / 60.0:.1f} min", highlight=False)


@calibrate_app.command("capture")
def capture_cmd(
    ctx: typer.Context,
    plan_file: Path = typer.Option(..., "--plan", help="Calibration plan (TOML, 'hil calibrate plan')."),
    out_dir: Path = typer.Option(..., "--out", help="Session folder to create."),
    mock: Optional[bool] = mock_real_option(),
    device: Optional[Path] = typer.Option(None, "--device", help="Nominal device file (default: the paper's head, on the twin)."),
    true_device: Optional[Path] = typer.Option(None, "--true-device", help="Twin only: the head as it really is (default: drawn from the budget)."),
    perturb: bool = typer.Option(False, "--perturb", help="Twin only: a true head off the nominal by the sizes the calibration is specified for (0.5 %, 20 px, arcmin, 10-30\")."),
    seed: int = typer.Option(SEED_DEFAULT, "--seed", help="Seed of the twin."),
    site: Optional[tuple[float, float, float]] = typer.Option(None, "--site", help="Real devices: surveyed site lat_deg lon_deg height_m (WGS-84)."),
    dov: Optional[tuple[float, float]] = typer.Option(None, "--dov", help="Real devices: deflection of the vertical xi eta (arcsec)."),
    reference: Optional[float] = typer.Option(None, "--reference-azimuth", help="Real devices: surveyed geodetic azimuth of X_B at turntable 0 (deg)."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
):
    """Run the plan on the devices and record a session folder, with progress and live star counts."""
    import numpy as np
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from calibration.capture import capture_calibration
    from calibration.twin import calibration_twin, offset_device
    from calibration.plan import load_plan, plan_warnings
    from hil.device import load_device, nominal_device
    from hil.cli.common import open_devices

    try:
        twin_run = uses_twin(mock, device)
    except HilError as exc:
        _fail(exc)
    if twin_run:
        refuse_options(ctx, ("site", "dov", "reference"), "to the digital twin: its pillar has its own surveyed site, "
                                                         "deflection data and reference azimuth")
    else:
        refuse_options(ctx, ("true_device", "perturb", "seed"), f"to real devices (the [connections] of {device}): "
                                                                "they set the twin's head")
    try:
        plan = load_plan(plan_file)
        for w in plan_warnings(plan):
            say(w)
        nominal = load_device(device) if device else nominal_device()
        say_devices(twin_run, device, mock, seed if twin_run else None)
        if twin_run:
            truth = load_device(true_device) if true_device else (
                offset_device(nominal, np.random.default_rng(seed)) if perturb else None)
            twin = calibration_twin(nominal, truth, seed=seed)
            devices = twin.devices()
            kwargs = dict(device=twin.nominal, site=twin.site_info(), reference=twin.reference_info(), truth_source=twin)
        else:
            if site is None:
                raise HilError(f"real devices (the [connections] of {device}) need --site LAT LON HEIGHT: the calibration "
                               "models the sky at the surveyed site (--mock calibrates the twin)")
            devices, _ = open_devices(device, mock=False)
            site_obj = {"lat_deg": site[0], "lon_deg": site[1], "height_m": site[2]}
            if dov is not None:
                site_obj["dov_arcsec"] = [dov[0], dov[1]]
            ref = None if reference is None else {"azimuth_deg": reference, "kind": "geodetic"}
            kwargs = dict(device=nominal, site=site_obj, reference=ref)
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeRemainingColumn(), console=console, transient=True) as bar:
            task = bar.add_task("capture", total=plan.total_frames)

            def progress(done, total, line, stars):
                counts = " ".join(f"{k}:{v}" for k, v in stars.items())
                bar.update(task, completed=done, total=total,
                           description=f"{line.get('plan_turntable_deg', 0):7.2f} deg  stars {counts}")

            rep = capture_calibration(devices, plan, out_dir, progress=progress, overwrite=overwrite, **kwargs)
        console.print(f"recorded to {out_dir}: {rep.summary()}", highlight=False)
        for e in rep.errors[:10]:
            say(e, "device error")
    except (HilError, ValueError) as exc:
        _fail(exc)


@calibrate_app.command("solve")
def solve_cmd(
    session: Path = typer.Argument(..., help="Session folder of a calibration capture."),
    device: Optional[Path] = typer.Option(None, "--device", help="Nominal device file (default: the session's)."),
    out_file: Path = typer.Option(..., "--out", help="Calibrated device file to write (the fit archive goes beside it)."),
    gauge: str = typer.Option("auto", "--gauge", help="Azimuth gauge: auto, cameras or reference."),
    tangential: str = typer.Option("auto", "--tangential", help="Tangential distortion p1, p2: auto (BIC), on or off."),
    k2: str = typer.Option("auto", "--k2", help="Radial term k2: auto (BIC), on or off."),
    fix_bias: bool = typer.Option(False, "--fix-bias", help="Hold the inclinometer bias at the device file's value (single position)."),
    crossval: bool = typer.Option(True, "--crossval/--no-crossval", help="Fit two halves apart and compare."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
    strict: bool = typer.Option(False, "--strict", help="Exit with code 1 on a FAIL verdict (the files are written all "
                                                        "the same)."),
):
    """Identify the stars, fit all frames at once, write the calibrated device file with uncertainties;
    end with the verdict PASS / WARN / FAIL and its reasons. Exit code 0 for all three (the files are
    written), with --strict 1 for FAIL; 2 for bad input."""
    from calibration.fit import FitOptions, calibrate_session
    from calibration.report import summary
    from calibration.result import fit_archive_path

    refuse_existing([out_file, fit_archive_path(out_file)], overwrite)
    try:
        opts = FitOptions(gauge=gauge, tangential=tangential, k2=k2, fix_bias=fix_bias, crossval=crossval)

        def progress(stage, done, total):
            if done == 0:
                console.print(f"{stage} ...", highlight=False)

        res = calibrate_session(session, device, opts, progress=progress)
        dev_path, fit_path = res.save(out_file)
    except HilError as exc:
        _fail(exc)
    s = summary(json.loads(fit_path.read_text(encoding="utf-8")))
    if json_out:
        print_json({k: s[k] for k in ("cameras", "shared", "gauge", "fit", "crossval", "verdict")})
    else:
        _print_solve_summary(s, res, dev_path, fit_path)
    if strict and s["verdict"]["verdict"] == "FAIL":
        raise typer.Exit(EXIT_VERDICT_FAIL)


def _print_solve_summary(s: dict, res, dev_path: Path, fit_path: Path) -> None:
    """The text summary of ``hil calibrate solve``: fit, cameras, bias, warnings, files, verdict."""
    f = s["fit"]
    out.print(f"{f['stars']} stars in {f['samples']} samples, {f['parameters']} parameters, {f['outliers']} outliers; "
              f"gauge {s['gauge']}", highlight=False)
    for n, c in s["cameras"].items():
        out.print(f"  {n}: residual {c['rms_px']:.4f} px ({c['rms_arcsec']:.2f}\"), floor {c['noise_floor_px']:.4f} px, "
                  f"projection uncertainty {c['projection_rms_arcsec']:.3f}\" RMS", highlight=False)
    b = s["shared"]["bias_arcsec"]
    if s["bias_fitted"]:
        out.print(f"  inclinometer bias {b[0][0]:.2f} +- {b[0][1]:.2f}\", {b[1][0]:.2f} +- {b[1][1]:.2f}\"",
                  highlight=False)
    else:
        out.print(f"  inclinometer bias held at {b[0][0]:.2f}\", {b[1][0]:.2f}\" (not fitted)", highlight=False)
    for w in res.warnings:
        say(w)
    out.print(f"wrote {dev_path} and {fit_path}", highlight=False)
    print_verdict(s["verdict"])


_VERDICT_STYLE = {"PASS": "bold green", "WARN": "bold yellow", "FAIL": "bold red"}


def print_verdict(verdict: dict) -> None:
    """The calibration's verdict (calibration.verdict) and the reasons of every WARN and FAIL."""
    level = verdict["verdict"]
    out.print(f"verdict: [{_VERDICT_STYLE[level]}]{level}[/]", highlight=False)
    for r in verdict["reasons"]:
        if r["level"] != "PASS":
            out.print(f"  {r['level']} {r['check']}: {r['text']}", markup=False, highlight=False)


@calibrate_app.command("report")
def report_cmd(
    fit: Path = typer.Argument(..., help="Calibrated device file (or its .fit.json)."),
    out_dir: Path = typer.Option(..., "--out", help="Folder for report.md, PNG plots and calibration.rrd."),
    rerun: bool = typer.Option(True, "--rerun/--no-rerun", help="Also write the Rerun recording."),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
):
    """Residuals against the noise floor, vector maps, projection uncertainty, parameters, cross-validation, verdict."""
    from calibration.report import write_report

    refuse_existing([out_dir / "report.md", out_dir / "report.json"], overwrite)
    try:
        files = write_report(fit, out_dir, rerun=rerun)
    except HilError as exc:
        _fail(exc)
    out.print(f"wrote {files.markdown}, {len(files.plots)} plots" + (f", {files.rerun}" if files.rerun else ""),
              highlight=False)
    print_verdict(files.verdict)

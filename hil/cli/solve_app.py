"""``hil solve`` and ``hil platesolve``: fix records of a session, the sky position of one frame.

Registered on the ``hil`` app by :mod:`hil.cli`. A table by default and JSON with ``--json``; bad
input ends with a one-line message naming the file and field and exit code 2, never a traceback.
``hil solve`` exits 1 when no sample was solved (hil.errors; docs/reliability.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from hil.cli.common import SCHEDULER, WORKERS, console, out, print_json
from hil.cli.common import fail as _fail
from hil.errors import EXIT_NOTHING_SOLVED, HilError


def solve(
    sessions: list[Path] = typer.Argument(..., help="Session folder(s) (session.json + samples.jsonl + frames/), "
                                          "e.g. night-*/: solved one after the other."),
    json_out: bool = typer.Option(False, "--json", help="One fix record (JSON) per line instead of a table."),
    device: Optional[Path] = typer.Option(None, "--device", help="Device file to use instead of the session's."),
    dov: Optional[tuple[float, float]] = typer.Option(None, "--dov", help="Deflection of the vertical xi eta (arcsec)."),
    dov_grid: Optional[Path] = typer.Option(None, "--dov-grid", help="Deflection grid file (lat lon xi eta)."),
    iers: Optional[Path] = typer.Option(None, "--iers", help="IERS finals2000A file (default: astropy-iers-data's)."),
    refraction: str = typer.Option("refco", "--refraction", help="Refraction model: refco (ERFA) or bennett."),
    workers: int = WORKERS,
    scheduler: Optional[str] = SCHEDULER,
):
    """Solve every sample of a session: latitude, longitude and azimuth per sample (fix records).

    With several sessions, JSON records carry the folder as ``session`` and the table has a
    heading per session. ``--workers``/``--scheduler`` give the same records (hil.replay)."""
    from hil.replay import solve_sessions
    from hil.device import load_device
    from hil.session import Session
    from hil.dov import load_deflection
    from hil.iers import EarthOrientation
    from hil.solve import SolverOptions

    try:
        if refraction not in ("refco", "bennett"):
            raise HilError(f"--refraction must be refco or bennett, not {refraction!r}")
        dov_src = load_deflection(dov_grid) if dov_grid else (load_deflection(dov) if dov else None)
        eop = EarthOrientation.from_finals(iers) if iers else None
        for session in sessions:
            Session(session)  # a bad folder or device file is reported before any output
        if device is not None:
            load_device(device)
        fixes = solve_sessions(sessions, device, dov=dov_src, eop=eop, workers=workers, scheduler=scheduler,
                               options=SolverOptions(refraction_model=refraction), progress=True)
        n_ok = n = n_warn = 0
        shown = None
        for i, _, fix in fixes:
            if not json_out and shown != i:
                shown = i
                if len(sessions) > 1:
                    out.print(f"{'' if i == 0 else chr(10)}{sessions[i]}", highlight=False)
                out.print(f"{'sample':>6} {'utc':24} {'lat_deg':>12} {'lon_deg':>13} {'azimuth_deg':>12} "
                          f"{'stars':>5} {'rms_as':>6} {'mode':>13}", highlight=False)
            n += 1
            n_ok += fix.ok
            n_warn += bool(fix.ok and fix.warnings)
            if json_out:
                print_json(fix.record() if len(sessions) == 1 else {"session": str(sessions[i]), **fix.record()})
            elif fix.ok:
                out.print(f"{fix.sample:>6} {fix.utc or '':24} {fix.lat_deg:12.7f} {fix.lon_deg:13.7f} "
                          f"{fix.azimuth_deg:12.7f} {fix.stars_used:5d} {fix.residual_rms_arcsec:6.2f} "
                          f"{fix.mode:>13}" + ("  [yellow]warning[/]" if fix.warnings else ""), highlight=False)
                for w in fix.warnings:  # e.g. a camera missing: the fix is not what it looks like
                    out.print(f"{'':>6} [yellow]warning:[/] {escape(str(w))}", highlight=False)
            else:
                out.print(f"{fix.sample if fix.sample is not None else '?':>6} {fix.utc or '':24} "
                          f"[red]not solved:[/] {escape(str(fix.reason))}", highlight=False)
        if not json_out:
            console.print(f"{n_ok} of {n} samples solved" + (f", {n_warn} with warnings" if n_warn else ""))
    except HilError as exc:
        _fail(exc)
    if n_ok == 0:
        console.print("[red]no sample was solved[/]")
        raise typer.Exit(EXIT_NOTHING_SOLVED)


def platesolve(
    frame: Path = typer.Argument(..., help="A single-camera frame (PNG or TIFF)."),
    fov_range: Optional[tuple[float, float]] = typer.Option(
        None, "--fov-range", show_default=False,
        help="Horizontal field of view range, deg (default 4 30, hil.platesolve.DEFAULT_FOV_RANGE_DEG: this "
             "head's 4.5 deg cameras and wider, one pattern database built once)."),
    utc: Optional[str] = typer.Option(None, "--utc", help="Time of the frame (ISO 8601, Z), for proper motion."),
    json_out: bool = typer.Option(False, "--json", help="Print the solution as JSON."),
):
    """Plate-solve one frame of unknown field: RA/Dec of the centre, roll, field of view, matched stars."""
    from hil.platesolve import DEFAULT_FOV_RANGE_DEG, plate_solve
    from hil.session import read_frame

    try:
        img = _read_any_frame(frame, read_frame)
        sol = plate_solve(img, fov_range_deg=fov_range or DEFAULT_FOV_RANGE_DEG, utc=utc)
    except HilError as exc:
        _fail(exc)
    if json_out:
        print_json(sol.to_dict())
    elif sol.ok:
        out.print(f"RA {sol.ra_deg:.6f} deg  Dec {sol.dec_deg:+.6f} deg  roll {sol.roll_deg:.4f} deg  "
                  f"FOV {sol.fov_deg:.4f} deg  {len(sol.matches)} stars  rmse {sol.rmse_arcsec:.2f}\"", highlight=False)
    else:
        out.print(f"not solved: {sol.reason}", highlight=False)
    if not sol.ok:
        raise typer.Exit(1)


def _read_any_frame(path: Path, read_frame):
    if path.suffix.lower() in (".tif", ".tiff"):
        import tifffile

        from hil.errors import InputError

        try:
            return tifffile.imread(path)
        except Exception as exc:  # tifffile raises many types for a bad file
            raise InputError(f"not a readable TIFF ({exc})", file=path) from None
    return read_frame(path)

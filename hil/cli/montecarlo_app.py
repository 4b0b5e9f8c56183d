"""``hil montecarlo``: the paper's Monte Carlo error analysis, any budget, sweeps and protocols.

Commands (each writes a report folder, ``--out``, and prints its table):

* ``paper``      Tables 2-5 and the all-sources result beside the paper's numbers (88.1 m, 3.0"),
                 histograms of Figs. 6-7, readings and deviations (hil.montecarlo_report).
* ``run BUDGET`` any budget file, ``--trials N``.
* ``sweep NAME`` error against latitude, limiting magnitude, tilt error or refraction model.
* ``protocols``  one turntable position against reversal and four positions, fixed bias.
* ``astrogeodetic`` the measured deflection of the vertical: each source's share, per plan
                 (:mod:`hil.montecarlo.astrogeodetic`).

``--workers N`` (> 1) or ``--scheduler ADDRESS`` run on Dask's distributed scheduler (a local
cluster on 127.0.0.1, or an existing one); the numbers depend only on ``--seed`` and the trials.
Bad input ends with a one-line message and exit code 2.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from hil.cli.common import OVERWRITE_HELP, SCHEDULER, SEED_DEFAULT, WORKERS, console, out, refuse_existing, say, sub_app
from hil.cli.common import fail as _fail
from hil.errors import HilError

montecarlo_app = sub_app("Monte Carlo error analysis (paper sections 3-4): paper tables, budgets, "
                         "sweeps, observing protocols.")

TRIALS = typer.Option(10000, "--trials", "-n", help="Trials per scenario (the paper used 1000).")
SEED = typer.Option(SEED_DEFAULT, "--seed", help="Seed of all random draws (results do not depend on --workers).")
OUT = typer.Option(Path("montecarlo-out"), "--out", help="Folder for the report, tables and figures.")
OVERWRITE = typer.Option(False, "--overwrite", help=OVERWRITE_HELP)
LATITUDE = typer.Option("sphere", "--latitude", help="Latitude draw: sphere (uniform on the sphere) or uniform "
                                                     "(uniform in latitude, as the paper's text says).")


def _run_kwargs(workers: int, scheduler: Optional[str]) -> dict:
    return {"workers": workers, "scheduler": scheduler, "progress": True}


def _base(budget_path: Optional[Path], latitude: str, mag: float, **readings):
    """The base Scenario: the budget (default: the paper's), the paper's head and readings."""
    from hil.montecarlo import Readings, Scenario
    from hil.montecarlo.paper import PAPER_READINGS
    from hil.budget import load_budget

    rd = Readings(**{**PAPER_READINGS.__dict__, "latitude": latitude, **{k: v for k, v in readings.items() if v}})
    return Scenario(load_budget(budget_path), readings=rd, mag_limit=mag)


def _print_stats_rows(rows):
    out.print(f"{'case':58} {'M pos m':>9} {'MS pos m':>9} {'M az as':>8} {'MS az as':>8}")
    for label, st in rows:
        out.print(f"{label[:58]:58} {st.pos_m:9.2f} {st.pos_ms:9.2f} {st.az_m:8.3f} {st.az_ms:8.3f}", markup=False)


def _run_points(points, trials: int, seed: int, workers: int, scheduler: Optional[str]):
    """The rows (:class:`hil.montecarlo.sweeps.Row`) of scenario points run with the command's
    trials, seed and parallel settings (the sweeps and the protocols)."""
    from hil.montecarlo.sweeps import run_points

    return run_points(points, trials, seed, **_run_kwargs(workers, scheduler))


def _print_point_rows(rows) -> None:
    """The table of :func:`_run_points`' rows: one line a point, labelled by series and point."""
    _print_stats_rows([(f"{r.point.series}: {r.point.label}", r.stats) for r in rows])


@montecarlo_app.command()
def paper(
    trials: int = TRIALS,
    seed: int = SEED,
    out_dir: Path = OUT,
    overwrite: bool = OVERWRITE,
    workers: int = WORKERS,
    scheduler: Optional[str] = SCHEDULER,
    latitude: str = LATITUDE,
    tilt_reading: str = typer.Option("std", "--tilt-reading", help="std: 0.001 deg is the standard deviation "
                                     "(the text); bound: a rectangular bound, sigma = 0.001 / sqrt(3)."),
    diagnosis: bool = typer.Option(True, "--diagnosis/--no-diagnosis", help="Also run the paper-equivalent "
                                   "settings (tilt 'bound', stars to Hp 9.5)."),
    alternatives: bool = typer.Option(True, "--alternatives/--no-alternatives", help="Also run the other readings."),
):
    """Regenerate Tables 2-5 and the all-sources result (paper: 88.1 m, 3.0") beside the paper's."""
    from hil.montecarlo.paper import analyse_paper
    from hil.montecarlo_report import fmt_cell, write_paper_report

    refuse_existing([out_dir / "paper.md"], overwrite)
    try:
        base = _base(None, latitude, 7.0)
        t0 = time.perf_counter()
        res = analyse_paper(trials, seed, base=base, tilt_reading=tilt_reading, diagnosis=diagnosis,
                            alternatives=alternatives, **_run_kwargs(workers, scheduler))
        dt = time.perf_counter() - t0
        paths = write_paper_report(res.run, out_dir, tilt_reading=tilt_reading, diagnosis=res.diagnosis,
                                   predictions=res.predictions, closed=res.closed, alternatives=res.alternatives,
                                   timing={"wall time": f"{dt:.1f} s", "workers": workers})
    except (HilError, ValueError) as exc:
        _fail(exc)
    out.print(f"{'table':>6} {'column':>6} {'quantity':>15} {'paper':>8} {'ours':>9} {'ratio':>6}")
    for c in res.run.cells:
        out.print(fmt_cell(c))
    st = res.run.stats["all"]
    n_ok = sum(c.agrees for c in res.run.cells)
    out.print(f"\nall sources: {st.pos_m:.1f} m (MS {st.pos_ms:.1f}), {st.az_m:.2f}\" (MS {st.az_ms:.2f}); "
              f"paper 88.1 m (44.0), 3.0\" (2.4). {n_ok}/{len(res.run.cells)} cells within +-20 %.")
    console.print(f"report: {paths[0]} ({len(paths)} files, {dt:.1f} s)")


@montecarlo_app.command("run")
def run_cmd(
    budget: Path = typer.Argument(..., help="Budget file (TOML, hil/data/paper_budget.toml format)."),
    trials: int = TRIALS,
    seed: int = SEED,
    out_dir: Path = OUT,
    overwrite: bool = OVERWRITE,
    workers: int = WORKERS,
    scheduler: Optional[str] = SCHEDULER,
    latitude: str = LATITUDE,
    protocol: str = typer.Option("single", "--protocol", help="single, reversal or four-position."),
    mag: float = typer.Option(7.0, "--mag", help="Limiting magnitude (Hp)."),
    calibration: Optional[str] = typer.Option(None, "--calibration", help="Items 7-8 per 'star' or per 'camera'."),
    refraction_error: Optional[str] = typer.Option(None, "--refraction-error", help="Item B per 'session' or 'star'."),
    polar: Optional[str] = typer.Option(None, "--polar", help="True pole: 'budget' ranges or 'iers' (the date's)."),
):
    """Run any budget file: every source it switches on is added where the paper adds it."""
    from hil.montecarlo import run, stats
    from hil.montecarlo.protocols import protocol_positions
    from hil.montecarlo_report import write_run_report

    refuse_existing([out_dir / "run.md"], overwrite)
    try:
        scn = _base(budget, latitude, mag, calibration=calibration, refraction_error=refraction_error,
                    polar_motion=polar).with_(positions_deg=protocol_positions(protocol), label=str(budget))
        notes = []
        if scn.on("calibration.angle") and any(scn.on(k) for k in scn.budget.sources if k.startswith("device.")):
            notes.append("both calibration.* (per-star items 7-8) and device.* (per-camera true device) are on: "
                         "the calibration error is counted twice; switch one off for the paper's reading")
        t0 = time.perf_counter()
        tr = run(scn, trials, seed, **_run_kwargs(workers, scheduler))
        dt = time.perf_counter() - t0
        paths = write_run_report(budget.name, tr, scn, out_dir, trials, seed, notes)
    except (HilError, ValueError) as exc:
        _fail(exc)
    for n in notes:
        say(n, "note")
    _print_stats_rows([(f"{budget.name} ({protocol})", stats(tr))])
    console.print(f"report: {paths[0]} ({trials / dt:.0f} trials/s)")


@montecarlo_app.command()
def sweep(
    name: str = typer.Argument("all", help="latitude, magnitude, tilt, refraction or all."),
    budget: Optional[Path] = typer.Option(None, "--budget", help="Budget file (default: the paper's Table 1)."),
    trials: int = typer.Option(4000, "--trials", "-n", help="Trials per point."),
    seed: int = SEED,
    out_dir: Path = OUT,
    overwrite: bool = OVERWRITE,
    workers: int = WORKERS,
    scheduler: Optional[str] = SCHEDULER,
    latitude: str = LATITUDE,
):
    """Error against latitude, limiting magnitude, tilt error and refraction model."""
    from hil.montecarlo.paper import paper_budget
    from hil.montecarlo.sweeps import SWEEPS, sweep_points
    from hil.montecarlo_report import write_sweep_report

    names = SWEEPS if name == "all" else (name,)
    refuse_existing([out_dir / f"sweep_{n}.md" for n in names], overwrite)
    try:
        base = _base(budget, latitude, 7.0)
        base = base.with_(budget=paper_budget(base.budget))
        points = {n: sweep_points(n, base) for n in names}
        rows = _run_points([p for n in names for p in points[n]], trials, seed, workers, scheduler)
        paths, k = [], 0
        for n in names:
            part = rows[k:k + len(points[n])]
            k += len(points[n])
            paths += write_sweep_report(n, part, out_dir, trials, seed)
            out.print(f"\nsweep {n}")
            _print_point_rows(part)
    except (HilError, ValueError) as exc:
        _fail(exc)
    console.print(f"reports in {out_dir} ({len(paths)} files)")


@montecarlo_app.command()
def protocols(
    budget: Optional[Path] = typer.Option(None, "--budget", help="Budget file with a tilt.bias entry "
                                          "(default: the paper's, bias 4.2\" per axis)."),
    trials: int = TRIALS,
    seed: int = SEED,
    out_dir: Path = OUT,
    overwrite: bool = OVERWRITE,
    workers: int = WORKERS,
    scheduler: Optional[str] = SCHEDULER,
    latitude: str = LATITUDE,
):
    """Single position (the paper) against reversal 0/180 and four positions 0/90/180/270 deg."""
    from hil.montecarlo.sweeps import protocol_points
    from hil.montecarlo_report import recommend_protocol, write_protocol_report

    refuse_existing([out_dir / "protocols.md"], overwrite)
    try:
        base = _base(budget, latitude, 7.0)
        rows = _run_points(protocol_points(base.budget, base), trials, seed, workers, scheduler)
        paths = write_protocol_report(rows, out_dir, trials, seed, base.budget["tilt.bias"].sigma)
        rec = recommend_protocol(rows)
    except (HilError, ValueError) as exc:
        _fail(exc)
    _print_point_rows(rows)
    out.print(f"\ndefault plan: {rec['protocol']} {rec['positions_deg']} deg: {rec['pos_m']:.1f} m, "
              f"{rec['az_arcsec']:.2f}\" (single position: {rec['single_pos_m']:.1f} m, {rec['single_az_arcsec']:.2f}\")")
    console.print(f"report: {paths[0]}")


@montecarlo_app.command()
def astrogeodetic(
    budget: Optional[Path] = typer.Option(None, "--budget", help="Budget file with a tilt.bias entry "
                                          "(default: the paper's)."),
    trials: int = typer.Option(2000, "--trials", "-n", help="Trials per point (33 points)."),
    seed: int = SEED,
    out_dir: Path = OUT,
    overwrite: bool = OVERWRITE,
    workers: int = WORKERS,
    scheduler: Optional[str] = SCHEDULER,
    latitude: str = LATITUDE,
):
    """The measured deflection of the vertical (xi, eta): what each error source leaves in it, per plan
    (1, 2, 4 positions), for the paper's calibration error, an uncalibrated and a calibrated head
    (docs/astrogeodetic.md)."""
    from hil.montecarlo.astrogeodetic import dov_table, run_dov, write_dov_report

    refuse_existing([out_dir / "astrogeodetic.md"], overwrite)
    try:
        base = _base(budget, latitude, 7.0)
        rows = run_dov(base.budget, trials, seed, base=base, **_run_kwargs(workers, scheduler))
        paths = write_dov_report(rows, out_dir, trials, seed)
    except (HilError, ValueError) as exc:
        _fail(exc)
    out.print(dov_table(rows), markup=False)
    console.print(f"report: {paths[0]}")


if __name__ == "__main__":  # pragma: no cover
    montecarlo_app()

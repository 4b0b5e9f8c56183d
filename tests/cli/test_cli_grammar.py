"""One command-line grammar: every ``--seed`` defaults to the same value, and the commands that
write a result refuse to replace one without ``--overwrite`` (before any work)."""

from __future__ import annotations

import json

from cli_commands import all_commands
from fit_archives import synthetic_fit
from typer.testing import CliRunner

from hil.cli import app
from hil.cli.common import SEED_DEFAULT
from hil.session import json_ready


def test_every_seed_has_one_default():
    seeds = {" ".join(path): p.default for path, cmd in all_commands(app)
             for p in cmd.params if "--seed" in getattr(p, "opts", ())}
    assert len(seeds) >= 8, seeds
    assert {k: v for k, v in seeds.items() if v != SEED_DEFAULT} == {}


def test_calibrate_report_and_solve_refuse_to_replace_without_overwrite(tmp_path):
    fit = tmp_path / "x.fit.json"
    fit.write_text(json.dumps(json_ready(synthetic_fit()), allow_nan=False))
    run = CliRunner()
    rep = tmp_path / "rep"
    assert run.invoke(app, ["calibrate", "report", str(fit), "--out", str(rep), "--no-rerun"]).exit_code == 0
    before = (rep / "report.md").stat().st_mtime_ns
    r = run.invoke(app, ["calibrate", "report", str(fit), "--out", str(rep), "--no-rerun"])
    assert r.exit_code == 2 and "report.md exists; pass --overwrite" in r.output
    assert (rep / "report.md").stat().st_mtime_ns == before
    r = run.invoke(app, ["calibrate", "report", str(fit), "--out", str(rep), "--no-rerun", "--overwrite"])
    assert r.exit_code == 0, r.output
    # solve: an existing device file is refused before the session is even read
    target = tmp_path / "head.toml"
    target.write_text("# the nominal head\n")
    r = run.invoke(app, ["calibrate", "solve", str(tmp_path / "no-session"), "--out", str(target)])
    assert r.exit_code == 2 and "head.toml exists; pass --overwrite" in r.output
    assert target.read_text() == "# the nominal head\n"


def test_montecarlo_refuses_an_existing_report(tmp_path):
    from hil.budget import PAPER_BUDGET

    (tmp_path / "run.md").write_text("earlier run\n")
    r = CliRunner().invoke(app, ["montecarlo", "run", str(PAPER_BUDGET), "--trials", "10", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "run.md exists; pass --overwrite" in r.output
    assert (tmp_path / "run.md").read_text() == "earlier run\n"

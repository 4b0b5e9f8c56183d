"""One command-line grammar: every ``--seed`` defaults to the same value, the commands that
write a result refuse to replace one without ``--overwrite`` (before any work), and every
command that opens devices chooses them by the one rule of ``--mock/--real``."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from cli_commands import all_commands
from fit_archives import synthetic_fit
from typer.testing import CliRunner

from hil.cli import app
from hil.cli.common import SEED_DEFAULT
from hil.device import save_device
from hil.session import json_ready

REAL_HEAD = Path(__file__).resolve().parents[2] / "examples" / "head-uvc-ags-wxt536-esp301.toml"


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


#: The commands that open devices: each takes the one --mock/--real (hil.cli.common.uses_twin).
DEVICE_COMMANDS = {("capture",), ("calibrate", "capture"), ("check",), ("devices", "list"), ("devices", "read"),
                   ("devices", "watch"), ("field", "run")}


def test_every_device_command_has_one_mock_real_option():
    from hil.cli.common import MOCK_REAL_HELP

    found = {}
    for path, cmd in all_commands(app):
        for p in cmd.params:
            if {"--mock", "--real"} & (set(getattr(p, "opts", ())) | set(getattr(p, "secondary_opts", ()))):
                found[path] = (p.opts, p.secondary_opts, p.default, p.help)
    assert set(found) == DEVICE_COMMANDS
    assert {k: v for k, v in found.items() if v != (["--mock"], ["--real"], None, MOCK_REAL_HELP)} == {}


def test_the_mock_real_rule(tmp_path):
    from hil.cli.common import uses_twin
    from hil.device import load_device, nominal_device
    from hil.errors import HilError

    bare, real = nominal_device(), load_device(REAL_HEAD)
    assert [uses_twin(None), uses_twin(None, bare), uses_twin(None, real)] == [True, True, False]
    assert [uses_twin(True), uses_twin(True, bare), uses_twin(True, real), uses_twin(False, real)] == [True] * 3 + [False]
    with pytest.raises(HilError, match=r"^--real needs --device FILE with a \[connections\] table"):
        uses_twin(False)
    path = save_device(bare, tmp_path / "bare.toml")
    with pytest.raises(HilError, match=rf"^--real: {re.escape(str(path))} has no \[connections\] table"):
        uses_twin(False, path)


@pytest.mark.parametrize("args", [["capture", "--out", "s"], ["calibrate", "capture", "--plan", "p.toml", "--out", "s"],
                                  ["check", "--record", "s"], ["devices", "list"], ["devices", "read", "inclinometer"],
                                  ["devices", "watch", "met", "--count", "1"], ["field", "run", "--out", "s"]],
                         ids=lambda a: " ".join(a[:2]))
def test_real_on_a_device_file_without_connections_is_a_usage_error(tmp_path, monkeypatch, args):
    """Refused before any work, with the file's name; nothing is written."""
    from hil.device import nominal_device

    monkeypatch.chdir(tmp_path)
    path = save_device(nominal_device(), tmp_path / "bare.toml")
    r = CliRunner().invoke(app, [*args, "--real", "--device", str(path)])
    assert r.exit_code == 2 and f"error: --real: {path} has no [connections] table" in r.stderr, r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bare.toml"]
    # on that file without --real, the twin, and the command says so
    r = CliRunner().invoke(app, ["devices", "read", "inclinometer", "--device", str(path), "--json"])
    assert r.exit_code == 0 and r.stderr == f"devices: the digital twin, seed 1 ({path} has no [connections])\n"


def test_a_device_file_with_connections_means_the_real_devices():
    """Neither --mock nor --real on a file with [connections]: the real head, so the twin's options
    are refused (before any port is opened: the example's ports do not exist here)."""
    r = CliRunner().invoke(app, ["capture", "--device", str(REAL_HEAD), "--seed", "2", "--out", "never"])
    assert r.exit_code == 2 and "--seed does not apply to a real head" in r.stderr, r.output
    r = CliRunner().invoke(app, ["check", "--device", str(REAL_HEAD), "--fault", "backlash"])
    assert r.exit_code == 2 and "--fault applies to the digital twin only" in r.stderr, r.output
    r = CliRunner().invoke(app, ["check", "--device", str(REAL_HEAD), "--mock", "--mock-cameras"])
    assert r.exit_code == 2 and "--mock-cameras takes the other devices from the device file's [connections]" in r.stderr


def test_calibrate_plan_and_check_record_refuse_to_replace_without_overwrite(tmp_path):
    """The one-file writers refuse an existing file before any work, as every other writer does."""
    run = CliRunner()
    plan = tmp_path / "plan.toml"
    assert run.invoke(app, ["calibrate", "plan", "--out", str(plan), "--positions", "2", "--frames", "1"]).exit_code == 0
    first = plan.read_text()
    r = run.invoke(app, ["calibrate", "plan", "--out", str(plan), "--positions", "4", "--frames", "1"])
    assert r.exit_code == 2 and f"{plan} exists; pass --overwrite to replace it (or choose another --out)" in r.stderr
    assert plan.read_text() == first
    r = run.invoke(app, ["calibrate", "plan", "--out", str(plan), "--positions", "4", "--frames", "1", "--overwrite"])
    assert r.exit_code == 0 and plan.read_text() != first
    # hil check: the record, and the recording beside it, before any device is opened
    record, beside = tmp_path / "rec.json", tmp_path / "rec.rrd"
    record.write_text("{}\n")
    r = run.invoke(app, ["check", "--mock", "--record", str(record), "--only", "connect"])
    assert r.exit_code == 2 and f"{record} exists; pass --overwrite to replace it (or choose another --record)" in r.stderr
    assert "devices:" not in r.stderr and record.read_text() == "{}\n"
    record.unlink()
    beside.write_bytes(b"RRF2")
    r = run.invoke(app, ["check", "--mock", "--record", str(record), "--only", "connect"])
    assert r.exit_code == 2 and f"{beside} exists" in r.stderr and not record.exists()
    r = run.invoke(app, ["check", "--mock", "--record", str(record), "--only", "connect", "--overwrite"])
    assert r.exit_code == 0, r.output
    assert json.loads(record.read_text())["outcome"] == "pass" and beside.read_bytes() != b"RRF2"

"""Nothing mixed: every command that writes a session refuses an existing one without
``--overwrite`` (and with it leaves nothing of the old one), options that do not apply are
refused with a message, and a replay folder holds a copy of the device file it was solved with."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hil.cli import app

ROOT = Path(__file__).resolve().parents[2]
REAL_HEAD = ROOT / "examples" / "head-uvc-ags-wxt536-esp301.toml"


def _old_session(folder: Path) -> dict[str, bytes]:
    """A folder holding (the files of) an earlier session; returns their bytes."""
    (folder / "frames").mkdir(parents=True)
    files = {"samples.jsonl": b'{"sample": 0}\n', "session.json": b"{}\n", "fixes.jsonl": b"{}\n",
             "session.rrd": b"RRF2", "summary.json": b"{}\n", "frames/000099_cam9.png": b"x"}
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return files


@pytest.mark.parametrize("args", [["demo", "--samples", "1"], ["capture", "--samples", "1"]])
def test_session_writers_refuse_an_existing_session_before_any_work(tmp_path, args):
    old = _old_session(tmp_path / "s")
    r = CliRunner().invoke(app, args + ["--out", str(tmp_path / "s")])
    assert r.exit_code == 2 and "exists; pass --overwrite" in r.output, r.output
    assert {n: (tmp_path / "s" / n).read_bytes() for n in old} == old  # untouched


def test_capture_overwrite_leaves_nothing_of_the_old_session(tmp_path):
    out = tmp_path / "s"
    _old_session(out)
    (out / "notes.txt").write_text("mine")
    r = CliRunner().invoke(app, ["capture", "--samples", "2", "--out", str(out), "--overwrite"])
    assert r.exit_code == 0, r.output
    lines = (out / "samples.jsonl").read_text().splitlines()
    assert [json.loads(t)["sample"] for t in lines] == [0, 1]
    for stale in ("fixes.jsonl", "session.rrd", "summary.json", "frames/000099_cam9.png"):
        assert not (out / stale).exists(), stale
    assert (out / "notes.txt").read_text() == "mine"  # not the suite's: left alone


@pytest.mark.parametrize("extra, named", [(["--reference-azimuth", "64.4"], "--reference-azimuth")])
def test_a_twin_run_refuses_the_real_heads_site_options(tmp_path, extra, named):
    """The twin's reference azimuth is its world's; --site and --dov build the twin's world and
    its deflection data instead (tests/field/test_astrogeodetic.py)."""
    r = CliRunner().invoke(app, ["field", "run", "--mock", "--samples", "2", "--out", str(tmp_path / "s")] + extra)
    assert r.exit_code == 2 and f"{named} does not apply to the digital twin" in r.output, r.output
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("extra, named", [(["--seed", "2"], "--seed"), (["--bias", "drawn"], "--bias"),
                                          (["--clock", "realtime"], "--clock"),
                                          (["--true-dov", "1", "2"], "--true-dov")])
def test_a_real_head_run_refuses_the_twins_options(tmp_path, extra, named):
    """Refused before any device is opened (the example head's ports do not exist here)."""
    r = CliRunner().invoke(app, ["field", "run", "--device", str(REAL_HEAD), "--samples", "2",
                                 "--out", str(tmp_path / "s")] + extra)
    assert r.exit_code == 2 and f"{named} does not apply to the real head" in r.output, r.output
    assert not (tmp_path / "s").exists()


def test_a_real_capture_refuses_the_twins_seed(tmp_path):
    r = CliRunner().invoke(app, ["capture", "--real", "--device", str(REAL_HEAD), "--seed", "2",
                                 "--out", str(tmp_path / "c")])
    assert r.exit_code == 2 and "--seed does not apply to a real head" in r.output, r.output


@pytest.fixture(scope="module")
def field_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("mix") / "s"
    r = CliRunner().invoke(app, ["field", "run", "--mock", "--samples", "4", "--frames-every", "0", "--no-live",
                                 "--no-figures", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def test_replay_copies_its_device_file_and_refuses_an_earlier_replay(field_session, tmp_path):
    from hil.device import save_device
    from hil.session import Session

    dev = Session(field_session).device().with_bias((5.0 / 3600.0, 0.0))
    save_device(dev, tmp_path / "cal.toml")
    dest = tmp_path / "r"
    run = CliRunner()
    r = run.invoke(app, ["field", "replay", str(field_session), "--device", str(tmp_path / "cal.toml"),
                         "--out", str(dest)])
    assert r.exit_code == 0, r.output
    assert (dest / "device.toml").read_bytes() == (tmp_path / "cal.toml").read_bytes()
    meta = json.loads((dest / "replay.json").read_text())
    assert meta["device"] == "device.toml" and meta["device_source"] == str(tmp_path / "cal.toml")
    before = (dest / "fixes.jsonl").read_bytes()
    r = run.invoke(app, ["field", "replay", str(field_session), "--out", str(dest)])
    assert r.exit_code == 2 and "fixes.jsonl exists; pass --overwrite" in r.output
    assert (dest / "fixes.jsonl").read_bytes() == before
    # with --overwrite and the session's own device: its copy replaces the calibrated one
    r = run.invoke(app, ["field", "replay", str(field_session), "--out", str(dest), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert (dest / "device.toml").read_bytes() == (field_session / "device.toml").read_bytes()
    # into the session itself: refused (it would replace the session's own fixes and device)
    r = run.invoke(app, ["field", "replay", str(field_session), "--out", str(field_session), "--overwrite"])
    assert r.exit_code == 2 and "not into the session it re-solves" in r.output


def test_report_to_another_folder_refuses_an_existing_summary(field_session, tmp_path):
    run = CliRunner()
    dest = tmp_path / "rep"
    assert run.invoke(app, ["field", "report", str(field_session), "--out", str(dest)]).exit_code == 0
    assert (dest / "summary.json").exists() and (dest / "fig9_position_error.png").exists()
    r = run.invoke(app, ["field", "report", str(field_session), "--out", str(dest)])
    assert r.exit_code == 2 and "summary.json exists; pass --overwrite" in r.output
    assert run.invoke(app, ["field", "report", str(field_session), "--out", str(dest), "--overwrite"]).exit_code == 0
    # beside its own fix records the summary is rebuilt from them (that is the command's job)
    assert run.invoke(app, ["field", "report", str(field_session)]).exit_code == 0


def test_a_twin_calibration_capture_refuses_the_real_devices_survey(tmp_path):
    r = CliRunner().invoke(app, ["calibrate", "capture", "--plan", str(tmp_path / "p.toml"), "--out", str(tmp_path / "c"),
                                 "--reference-azimuth", "64.4"])
    assert r.exit_code == 2 and "--reference-azimuth does not apply to the digital twin" in r.output, r.output
    r = CliRunner().invoke(app, ["calibrate", "capture", "--plan", str(tmp_path / "p.toml"), "--out", str(tmp_path / "c"),
                                 "--real", "--device", str(REAL_HEAD), "--perturb"])
    assert r.exit_code == 2 and "--perturb does not apply to real devices" in r.output, r.output



def test_stations_refuses_its_earlier_table_and_map_before_any_work(tmp_path):
    dest = tmp_path / "st"
    dest.mkdir()
    old = {"stations.csv": b"station\n", "stations.geojson": b"{}\n", "stations.png": b"x"}
    for name, data in old.items():
        (dest / name).write_bytes(data)
    # refused before the sessions are read (the folder named here does not exist)
    r = CliRunner().invoke(app, ["field", "stations", str(tmp_path / "nosuch"), "--out", str(dest)])
    assert r.exit_code == 2 and "stations.csv exists; pass --overwrite" in r.output, r.output
    assert {n: (dest / n).read_bytes() for n in old} == old  # untouched

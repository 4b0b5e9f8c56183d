"""--overwrite leaves nothing of the old session, even when the new run is killed at once;
--resume continues an interrupted session with the same plan, appending, after a Ctrl-C or a
kill -9 (a cut-short last line, frames without a line and fix records without a line put in
order first), and refuses what it cannot continue."""

import json
import signal
import time

import pytest
from typer.testing import CliRunner

from field.recording import recording_files
from field.runner import RunConfig
from field.twin import resume_twin_session, run_twin_session
from field_records import check_records, check_summary, start_cli, start_realtime, wait_lines
from hil.cli.field_app import field_app
from hil.errors import EXIT_BAD_INPUT


def _old_session(out, samples=14):
    """A finished session with everything a folder can hold: summary, figures, recording, a
    replay/ folder, and a file of the user's own."""
    res = run_twin_session(out, seed=2, config=RunConfig(samples=samples, plan="single", frame_every=1))
    assert res.recorded == samples
    (out / "replay").mkdir()
    for name in ("fixes.jsonl", "summary.json", "summary.txt"):
        (out / "replay" / name).write_bytes((out / name).read_bytes())
    (out / "replay" / "replay.json").write_text("{}")
    (out / "notes.txt").write_text("pillar 3, clear sky")
    return json.loads((out / "session.json").read_text())["created_utc"]


@pytest.mark.timeout(300)
def test_overwrite_then_kill_leaves_nothing_of_the_old_session(tmp_path):
    out = tmp_path / "s"
    old_created = _old_session(out)
    proc = start_realtime(out, 300, "--overwrite")
    try:
        t0 = time.monotonic()  # the new session's session.json, then three of its lines
        while not (out / "session.json").exists() or json.loads((out / "session.json").read_text())["created_utc"] \
                == old_created:
            assert time.monotonic() - t0 < 120 and proc.poll() is None, "the new run did not start"
            time.sleep(0.05)
        wait_lines(out / "samples.jsonl", 3, proc)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    # no summary, figures, replay or frames of the old session beside the new data
    for name in ("summary.json", "summary.txt", "fig9_position_error.png", "fig10_azimuth_error.png", "replay"):
        assert not (out / name).exists(), name
    assert (out / "notes.txt").read_text() == "pillar 3, clear sky"  # not the suite's: left alone
    assert json.loads((out / "session.json").read_text())["created_utc"] != old_created
    held = check_records(out, killed=True, recording_lag=6)  # frames only of the new lines
    r = CliRunner().invoke(field_app, ["report", str(out), "--json"])
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.exit_code == 0 and s["samples_recorded"] == len(held["lines"]) and s["fix_records"] == len(held["fixes"])


def test_plain_overwrite_with_fewer_samples(tmp_path):
    out = tmp_path / "s"
    _old_session(out, samples=9)
    res = run_twin_session(out, seed=3, config=RunConfig(samples=4, plan="single", overwrite=True, figures=False))
    held = check_records(out)  # no stale frames of samples 4-8, one recording
    check_summary(out, held)
    assert held["lines"] == [0, 1, 2, 3] and not (out / "replay").exists()
    assert recording_files(out) == [out / "session.rrd"]
    assert res.notes == ["--overwrite left what the suite does not write: notes.txt"]


def test_resume_after_ctrl_c_continues_the_plan(tmp_path):
    def interrupt(result, line, fix):
        if line["sample"] == 7:
            raise KeyboardInterrupt

    out = tmp_path / "s"
    first = run_twin_session(out, seed=1, on_sample=interrupt,
                             config=RunConfig(samples=24, plan="four-position", frame_every=3, figures=False))
    n1 = first.recorded
    assert first.interrupted and 8 <= n1 < 24
    res = resume_twin_session(out, config=RunConfig(figures=False))
    assert res.first_sample == n1 and res.recorded == 24 - n1 and res.exit_code() == 0
    held = check_records(out)  # two recording segments, together every sample once
    s = check_summary(out, held)
    assert held["lines"] == list(range(24)) and recording_files(out) == [out / "session.rrd", out / "session-2.rrd"]
    lines = [json.loads(t) for t in (out / "samples.jsonl").read_text().splitlines()]
    assert [x["plan_turntable_deg"] for x in lines] == [0.0] * 6 + [90.0] * 6 + [180.0] * 6 + [270.0] * 6
    utc = [x["utc"] for x in lines]
    assert utc == sorted(utc) and len(set(utc)) == 24  # the resumed samples come after, on the twin's clock
    assert [r["first_sample"] for r in s["runs"]] == [0, n1] and s["fixes_solved"] == 24
    assert set(s["per_fix"]["positions"]) == {"0", "90", "180", "270"}


@pytest.mark.timeout(300)
def test_resume_after_a_kill_through_the_command(tmp_path):
    out = tmp_path / "s"
    proc = start_realtime(out, 20)
    try:
        wait_lines(out / "samples.jsonl", 4, proc)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    n = len((out / "samples.jsonl").read_text().splitlines())
    # what a power cut adds to a kill: a line cut short, a frame without its line, a fix
    # record whose line never reached disk
    with open(out / "samples.jsonl", "a") as f:
        f.write('{"sample": %d, "utc": "2014-10-' % n)
    (out / "frames" / f"{n:06d}_cam0.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    with open(out / "fixes.jsonl", "a") as f:
        f.write(json.dumps({"sample": n + 1, "utc": None, "ok": False, "reason": "x"}) + "\n")
    proc = start_cli(["run", "--resume", str(out), "--no-live", "--no-figures", "--json"])
    stdout, stderr = proc.communicate(timeout=280)
    err = stderr.decode()
    assert proc.returncode == 0, err
    assert "cut short" in err and "frame file(s)" in err and "without a usable line" in err  # what was repaired
    held = check_records(out)
    assert held["lines"] == list(range(20))
    s = json.loads(stdout.decode().strip().splitlines()[-1])
    assert s["samples_recorded"] == 20 and s["fix_records"] == 20 and not s["records"]["fix_records_without_line"]


def test_resume_refuses_what_it_cannot_continue(tmp_path):
    out = tmp_path / "s"
    run_twin_session(out, seed=1, config=RunConfig(samples=3, plan="single", frame_every=0, figures=False))
    runner = CliRunner()
    r = runner.invoke(field_app, ["run", "--resume", str(out), "--no-live"])
    assert r.exit_code == EXIT_BAD_INPUT and "nothing to resume" in r.output
    r = runner.invoke(field_app, ["run", "--resume", str(out), "--samples", "10", "--no-live"])
    assert r.exit_code == EXIT_BAD_INPUT and "drop --samples" in r.output
    r = runner.invoke(field_app, ["run", "--resume", str(out), "--out", str(out), "--no-live"])
    assert r.exit_code == EXIT_BAD_INPUT and "--out" in r.output
    lines = (out / "samples.jsonl").read_text().splitlines()
    (out / "samples.jsonl").write_text(lines[0] + "\n" + lines[2] + "\n")  # sample 1 is gone
    r = runner.invoke(field_app, ["run", "--resume", str(out), "--no-live"])
    assert r.exit_code == EXIT_BAD_INPUT and "expected 1" in r.output and "Traceback" not in r.output
    from hil.capture import capture_session
    from mocks.twin import build_twin

    twin = build_twin(seed=1)
    capture_session(twin.devices(), tmp_path / "c", 1, device=twin.nominal)
    r = runner.invoke(field_app, ["run", "--resume", str(tmp_path / "c"), "--no-live"])
    assert r.exit_code == EXIT_BAD_INPUT and "not a field run's session" in r.output

"""The Rerun recording of field sessions, read back with rerun's own reader (rerun.chunk.RrdReader),
against the session folder's files; the 1000-sample session; killed and interrupted processes."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from field.recording import SCALARS, read_recording, scalar_values
from field.runner import RunConfig, calibration_tilt_arcsec, field_twin, run_twin_session
from field.summary import read_fixes, reference_errors
from hil.session import Session
from mocks.twin import Faults

ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from hil.cli_field import field_app; field_app(sys.argv[1:], prog_name='hil field')"


def folder_values(folder) -> dict[str, dict[int, float]]:
    """The scalar entities of field.recording, recomputed from the session folder's own files:
    samples.jsonl, fixes.jsonl and session.json (errors against the reference)."""
    session = Session(folder)
    lines = {json.loads(t)["sample"]: json.loads(t) for t in (Path(folder) / "samples.jsonl").read_text().splitlines()}
    out: dict[str, dict[int, float]] = {e: {} for e in SCALARS}
    for rec in read_fixes(Path(folder) / "fixes.jsonl"):
        if rec["sample"] not in lines:  # a killed run: solved, its line not yet written
            continue
        line = lines[rec["sample"]]
        row = {}
        if rec["ok"]:
            g = rec["geodetic"]
            tt = line["turntable_deg"] if line["turntable_deg"] is not None else line["plan_turntable_deg"]
            p, a = reference_errors(g["lat_deg"], g["lon_deg"], g["azimuth_deg"], tt, session.site, session.reference)
            row = {"position_m": float(p), "azimuth_arcsec": float(a)}
        for ent, v in scalar_values(line, rec, row).items():
            out[ent][rec["sample"]] = v
    return out


def assert_recording_matches(folder, rec: dict, n_samples: int | None = None) -> None:
    want = folder_values(folder)
    for ent in SCALARS:
        got = dict(zip(rec[ent]["sample"].tolist(), rec[ent]["values"])) if ent in rec else {}
        if n_samples is not None:
            got = {k: v for k, v in got.items() if k < n_samples}
            want[ent] = {k: v for k, v in want[ent].items() if k < n_samples}
        assert got == want[ent], ent  # float64 both ways: equal, not close


@pytest.mark.timeout(300)
def test_thousand_samples_as_fast_as_possible(tmp_path, field_calibration):
    out = tmp_path / "night"
    t0 = time.perf_counter()
    # the suite's plan: the head calibrated on the pillar (conftest), then the defaults: 1000
    # samples, four positions, the paper's world
    res = run_twin_session(out, seed=1, calibration=field_calibration.device_file)
    wall = time.perf_counter() - t0
    print(f"\n1000-sample session: {wall:.1f} s wall (run {res.elapsed_s:.1f} s), "
          f"recording {(out / 'session.rrd').stat().st_size / 1e6:.1f} MB")
    assert wall <= 120.0  # the budget for this machine
    assert res.recorded == 1000 and res.solved >= 995
    rec = read_recording(out / "session.rrd")
    assert len(rec["sensors/tilt/rho_deg"]["sample"]) == 1000
    assert rec["sensors/tilt/rho_deg"]["sample"].tolist() == list(range(1000))
    assert_recording_matches(out, rec)
    for cam in ("cam0", "cam1", "cam2"):  # every 10th sample's frame, JPEG
        assert rec[f"cameras/{cam}/image"]["sample"].tolist() == list(range(0, 1000, 10))
    assert (out / "session.rrd").stat().st_size <= 300e6
    # the suite's plan on the paper's world (see docs/field.md for the numbers over seeds)
    s = res.summary
    e = s["combined"]["errors"]
    print(f"combined: position {e['geodetic_position_m']:.1f} m, azimuth {e['geodetic_azimuth0_arcsec']:.2f}\" "
          f"(astronomic {e['astronomic_azimuth0_arcsec']:.2f}\"); per fix {s['per_fix']['overall']['geodetic_position_m']}")
    assert e["geodetic_position_m"] <= 40.0 and e["geodetic_azimuth0_arcsec"] <= 1.5  # the limits
    # what is left: the calibrated cluster's turn about Z_B (dA: the pillar reference's survey
    # error and the turntable zero's error) and
    # the field site's deflection data eta error (eq. 12: -e_eta tan(phi)), which no plan
    # removes; the rest (encoder quantisation over 4 positions ~0.15", drift, noise) under 0.5"
    twin = field_twin(1)
    d_az = calibration_tilt_arcsec(field_calibration.result.device, twin.true_device)[2]
    e_eta = twin.draws.deflection_error_arcsec[1]
    expected = d_az - e_eta * math.tan(math.radians(twin.world.site.lat_deg))
    assert e["geodetic_azimuth0_signed_arcsec"] == pytest.approx(expected, abs=0.5)
    assert e["astronomic_azimuth0_arcsec"] <= abs(d_az) + 0.5
    assert Session(out).device().name.endswith("(calibrated)")  # what it was solved with, recorded


def test_recording_holds_frames_stars_residuals_and_device_log(tmp_path):
    out = tmp_path / "r"
    res = run_twin_session(out, seed=2, faults=Faults(timeout_every={"met": 5}),
                           config=RunConfig(samples=12, plan="single", frame_every=1))
    rec = read_recording(out / "session.rrd")
    assert_recording_matches(out, rec)
    for cam in ("cam0", "cam1", "cam2"):
        assert rec[f"cameras/{cam}/image"]["sample"].tolist() == list(range(12))  # frame_every=1: all
        assert all(v > 10_000 for v in rec[f"cameras/{cam}/image"]["values"])  # JPEG bytes of a 1024x768 frame
        assert min(rec[f"cameras/{cam}/centroids"]["values"]) >= 3
    # the residual arrows: observed minus predicted pixel, x200; their length back in arcsec must
    # be the solver's own residual of each star (the same models, recomputed): within 0.05"
    from rerun.chunk import RrdReader

    fixes = {f["sample"]: f for f in read_fixes(out / "fixes.jsonl")}
    scale = Session(out).device().cameras[0].pixel_scale_arcsec()
    checked = 0
    for ch in RrdReader(str(out / "session.rrd")).stream():
        if not ch.entity_path.endswith("/residuals"):
            continue
        cam = ch.entity_path.split("/")[2]
        rb = ch.to_record_batch()
        for k, vecs in zip(rb.column("sample").to_pylist(), rb.column("Arrows2D:vectors").to_pylist()):
            stars = [s for s in fixes[k]["stars"] if s["camera"] == cam]
            got = np.hypot(*np.array(vecs).T) / 200.0 * scale
            assert got == pytest.approx([s["residual_arcsec"] for s in stars], abs=0.05)
            checked += len(stars)
    assert checked >= 12 * 3 * 3
    # device errors in the log: every 5th met read times out (samples 4 and 9), then reconnects
    texts = rec["log"]["values"]
    errors = [t for t in texts if "no answer" in t and "not solved" not in t]
    assert [t.split(":")[0] for t in errors] == ["sample 4", "sample 9"] and all(": met: " in t for t in errors)
    assert sum("met: reconnected" in t for t in texts) == 2
    # and the two samples without weather are not solved (no refraction correction possible)
    assert [t.split(":")[0] for t in texts if "not solved" in t] == ["sample 4", "sample 9"] and res.solved == 10
    assert RrdReader(str(out / "session.rrd")).blueprints()  # the operator's layout is in the file


def _start(out: Path, samples: int) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-c", CLI, "run", "--out", str(out), "--samples", str(samples),
                             "--plan", "single", "--no-live", "--clock", "realtime", "--rate", "5"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_lines(path: Path, n: int, proc, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.exists() and path.read_text().count("\n") >= n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()}")
        time.sleep(0.1)
    raise AssertionError("the run did not reach its samples in time")


def test_killed_process_leaves_whole_lines_and_a_readable_recording(tmp_path):
    out = tmp_path / "k"
    proc = _start(out, 500)  # real time at 5 Hz: it is killed in mid-run, whatever the machine
    try:
        _wait_lines(out / "samples.jsonl", 15, proc)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    text = (out / "samples.jsonl").read_text()
    assert text.endswith("\n")  # each line is written whole (flush + fsync per line)
    lines = [json.loads(t) for t in text.splitlines()]
    assert [x["sample"] for x in lines] == list(range(len(lines))) and len(lines) >= 15
    assert all((out / p).exists() for x in lines for p in x["frames"].values())  # frames before lines
    rec = read_recording(out / "session.rrd")  # no footer: rerun's reader scans the whole file
    n = len(rec["sensors/tilt/rho_deg"]["sample"])
    # streamed as it goes (batches flushed every 0.2 s): at most a second (5 samples) behind
    assert n >= len(lines) - 6
    assert_recording_matches(out, rec, n_samples=min(n, len(lines)) - 1)


def test_ctrl_c_in_the_command_ends_with_the_summary(tmp_path):
    out = tmp_path / "i"
    proc = _start(out, 500)
    try:
        _wait_lines(out / "samples.jsonl", 10, proc)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr.decode()
    s = json.loads((out / "summary.json").read_text())
    lines = (out / "samples.jsonl").read_text().splitlines()
    assert s["run"]["interrupted"] is True and s["samples_recorded"] == len(lines) >= 10
    assert "combined estimate" in stdout.decode() and "interrupted" in stderr.decode()
    lat = s["run"]["lateness"]
    assert lat["n"] == len(lines) and lat["p99_ms"] < 100.0  # real-time triggers (the benchmark measures 1 Hz)
    assert read_recording(out / "session.rrd")["sensors/tilt/rho_deg"]["sample"].tolist() == list(range(len(lines)))

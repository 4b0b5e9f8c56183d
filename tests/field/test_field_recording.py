"""The Rerun recording of field sessions, read back with rerun's own reader (rerun.chunk.RrdReader),
against the session folder's files; the calibrated four-position session and its headline
accuracy; killed and interrupted processes."""

import json
import math
import random
import signal
import warnings

import numpy as np
import pytest

from field.recording import read_recording, scan_rrd, store_chunks
from calibration.model import calibration_tilt_arcsec
from field.runner import RunConfig
from field.twin import field_twin, run_twin_session
from field.summary import read_fixes
from field_records import assert_recording_matches, check_records, check_summary, start_realtime, wait_lines
from hil.session import Session
from mocks.twin import Faults


#: Samples of the calibrated four-position session below (50 per position). The issue's limits
#: (40 m, 1.5") are for the combined estimate, whose error is a fixed part, which no number of
#: samples changes, plus a noise part that falls as 1/sqrt(N) (each position's mean has N/4
#: fixes, the four count once). Measured on seed 1 (fixes.jsonl of the 1000- and 200-sample runs):
#: fixed part 28.0 m and 1.30" (geodetic; the 1000-sample run, whose own noise is 1.2 m and
#: 0.02"); per-fix scatter 1.25" (38.6 m) per axis of the vertical and 0.57" in azimuth (referred
#: to the combined vertical). At N = 200 the noise is 38.6 m / sqrt(200) = 2.7 m per axis and
#: 0.57" / sqrt(200) = 0.04": the 12 m left below 40 m are 4.4 sigma (a 2-D noise that long has
#: probability exp(-4.4^2 / 2) = 6e-5), the 0.20" below 1.5" are 5 sigma, and the 0.5" band of the
#: signed relation is 12 sigma. The 200-sample run gives 25.6 m and 1.24" (signed -1.24" against
#: the predicted -1.27"). The 1000-sample session, with its wall time, is benchmarks/field.py.
HEADLINE_SAMPLES = 200


@pytest.mark.slow
@pytest.mark.timeout(600)  # a hang guard only: its speed is measured in benchmarks/field.py
def test_calibrated_four_position_session_meets_the_headline_accuracy(tmp_path, field_calibration):
    n = HEADLINE_SAMPLES
    out = tmp_path / "night"
    # the suite's plan: the head calibrated on the pillar (conftest), then the defaults but the
    # number of samples: four positions, the paper's world
    res = run_twin_session(out, seed=1, calibration=field_calibration.device_file, config=RunConfig(samples=n, figures=False))
    assert res.recorded == n and res.solved >= 0.995 * n and res.exit_code() == 0  # <= 0.5 % unsolved
    check_summary(out, check_records(out))
    rec = read_recording(out / "session.rrd")
    assert rec["sensors/tilt/rho_deg"]["sample"].tolist() == list(range(n))
    assert_recording_matches(out, rec)
    for cam in ("cam0", "cam1", "cam2"):  # every 10th sample's frame, JPEG
        assert rec[f"cameras/{cam}/image"]["sample"].tolist() == list(range(0, n, 10))
    assert (out / "session.rrd").stat().st_size <= 300e6 * n / 1000  # 300 MB for 1000 samples (80 MB measured)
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
                           config=RunConfig(samples=12, plan="single", frame_every=1, figures=False))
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


def test_killed_process_leaves_whole_lines_and_a_readable_recording(tmp_path):
    out = tmp_path / "k"
    proc = start_realtime(out, 500)  # real time at 5 Hz: it is killed in mid-run, whatever the machine
    try:
        wait_lines(out / "samples.jsonl", 15, proc)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    # each record a prefix of the one before; the recording is flushed every second (5 samples)
    # and rerun's own batcher every 0.2 s: at most 6 samples behind its fix records
    held = check_records(out, killed=True, recording_lag=6)
    assert len(held["lines"]) >= 15
    # what the report makes of it: only what reached disk, nothing counted that did not
    from field.summary import write_summary

    s = write_summary(out, figures=False)
    assert s["samples_recorded"] == len(held["lines"]) and s["fix_records"] == len(held["fixes"])
    assert s["records"]["recording"]["samples"] == len(held["recording"])


def test_ctrl_c_in_the_command_ends_with_the_summary(tmp_path):
    out = tmp_path / "i"
    proc = start_realtime(out, 500)
    try:
        wait_lines(out / "samples.jsonl", 10, proc)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr.decode()
    held = check_records(out)  # the four records hold the same samples, the one in flight included
    s = check_summary(out, held)
    assert s["run"]["interrupted"] is True and s["run"]["signal"] == "SIGINT" and len(held["lines"]) >= 10
    assert "combined estimate" in stdout.decode() and "interrupted" in stderr.decode()
    # real-time triggers are never early (their speed against the schedule: benchmarks/field.py)
    assert all(json.loads(t)["lateness_ms"] >= 0.0 for t in (out / "samples.jsonl").read_text().splitlines())


def _cut_reads(data: bytes, cut: int, tmp_path) -> set:
    """The samples read_recording finds in the first ``cut`` bytes of a recording."""
    path = tmp_path / f"cut-{cut}.rrd"
    path.write_bytes(data[:cut])
    try:
        rec = read_recording(path)
    finally:
        path.unlink()
    return {(e, int(k), json.dumps(v)) for e, ent in rec.items() for k, v in zip(ent["sample"], ent["values"])}


def test_recording_cut_anywhere_reads_up_to_its_last_complete_message(tmp_path):
    # a kill -9 or a full disk cuts session.rrd at any byte; rerun's reader refuses such a file,
    # so read_recording reads it up to its last complete message. The reference for a cut at c:
    # the same file cut at the last message boundary <= c, which rerun's reader opens as it is
    res = run_twin_session(tmp_path / "r", seed=4, config=RunConfig(samples=16, plan="single", frame_every=3, figures=False))
    assert res.recorded == 16
    data = (tmp_path / "r" / "session.rrd").read_bytes()
    full = _cut_reads(data, len(data), tmp_path)
    bounds, off = [], 12  # the stream header; then 16-byte message headers (kind, length: u64 LE)
    while True:
        kind, length = np.frombuffer(data, "<u8", 2, off)
        if kind == 0:
            break
        off += 16 + int(length)
        bounds.append(off)
    assert scan_rrd(data)["complete_bytes"] == bounds[-1] and len(bounds) >= 20
    rng = random.Random(14)
    cuts = sorted(rng.sample(range(len(data)), 40)) + [b + d for b in rng.sample(bounds, 5) for d in (-1, 0, 1)]
    seen_before: set = set()
    entities = {e for e, _, _ in full}
    from rerun.chunk import RrdReader

    for cut in sorted(set(cuts)):
        got = _cut_reads(data, cut, tmp_path)
        assert got <= full  # never a value that is not in the whole file
        assert got >= seen_before  # a longer file never holds less
        seen_before = got
        b = max([x for x in bounds if x <= cut], default=0)
        want: set = set()
        if b > 12:
            ref = tmp_path / "ref.rrd"
            ref.write_bytes(data[:b])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # no footer: rerun scans it
                for ch in store_chunks(RrdReader(str(ref))):  # none before the recording store's first message
                    ent = ch.entity_path.lstrip("/")
                    if not ch.is_static and "sample" in ch.timeline_names and ent in entities:
                        want |= {(ent, int(k)) for k in ch.to_record_batch().column("sample").to_pylist()}
        assert {(e, k) for e, k, _ in got} == want, cut
    assert len({k for _, k, _ in full}) == 16

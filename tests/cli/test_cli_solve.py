"""``hil solve`` on twin sessions: fix records against the twin's truth, and bad input that never
ends in a traceback. (The record's keys and units, parsed from stdout as a script reads them, are
in tests/cli/test_cli_json.py.)"""

import json
import math
import re
import shutil

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from hil.resolve import solve_session
from hil.budget import load_budget
from hil.cli import app
from hil.cli.capture_app import capture_twin_session
from hil.device import load_device, nominal_device, save_device
from hil.errors import InputError
from hil.solve import Solver


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("twin") / "s"
    capture_twin_session(folder, samples=4, seed=3)
    return folder


def _run(*args):
    """``hil ARGS`` in-process; stdout and stderr apart (as a shell sees them)."""
    return CliRunner().invoke(app, [str(a) for a in args])


def _records(res):
    assert res.exit_code == 0 and res.exception is None, (res.stderr, res.exception)
    return [json.loads(line) for line in res.stdout.splitlines()]


@pytest.fixture(scope="module")
def exact_model_session(tmp_path_factory):
    """The field twin (seed 3) whose head is exactly the nominal device (the budget's device.*
    calibration errors off), so that what moves a fix off the truth is known sample by sample:
    the tilt reading's error (recorded: reading minus the truth's tilt) and the stars' noise,
    which the fix's sigma states. Its device file says so: each camera's calibration ``sigma``
    table has a projection error of 0 (without it the solver allows the paper's calibration
    error, which would hide the stars' part)."""
    folder = tmp_path_factory.mktemp("exact") / "s"
    capture_twin_session(folder, samples=4, seed=3, budget=load_budget().without("device"))
    dev = load_device(folder / "device.toml")
    exact = [c.with_(extra={"sigma": {"projection_rms_arcsec": 0.0}}) for c in dev.cameras]
    save_device(dev.with_cameras(exact), folder / "device.toml")
    return folder


def _errors_against_truth(folder, recs):
    """Per fix record: its (north, east, azimuth) error (arcsec) against the twin's truth after the
    error the tilt reading puts in, and its stated sigmas (lat, lon, azimuth). A tilt error
    (d_rho, d_tau) turns the level frame by (-d_tau, d_rho, 0); the plumb line moves north and
    east by (d_N, d_E) = Rot(A) of that (A: azimuth of X_B), and the azimuth by d_E tan(phi)
    (hil/montecarlo/predict.py, eq. 12's form)."""
    truth = json.loads((folder / "session.json").read_text())["truth"]
    lines = {ln["sample"]: ln for ln in map(json.loads, (folder / "samples.jsonl").read_text().splitlines())}
    phi = math.radians(truth["astronomic"]["lat_deg"])
    out = []
    for r in recs:
        ln = lines[r["sample"]]
        a, sig = r["astronomic"], r["sigma_arcsec"]
        d_rho, d_tau = (np.array(ln["tilt_deg"]) - np.array(ln["truth"]["tilt_deg"])) * 3600.0
        az = math.radians(ln["truth"]["azimuth_deg"])
        tx, ty = -d_tau, d_rho
        d_n = -math.sin(az) * tx + math.cos(az) * ty
        d_e = math.cos(az) * tx + math.sin(az) * ty
        got_n = (a["lat_deg"] - truth["astronomic"]["lat_deg"]) * 3600.0
        got_e = (a["lon_deg"] - truth["astronomic"]["lon_deg"]) * 3600.0 * math.cos(phi)
        got_az = ((a["azimuth_deg"] - ln["truth"]["azimuth_deg"] + 180.0) % 360.0 - 180.0) * 3600.0
        out.append((np.array([got_n - d_n, got_e - d_e, got_az - d_e * math.tan(phi)]),
                    np.array([sig["lat"], sig["lon"], sig["azimuth"]])))
    return out


def test_solve_json_fixes_are_the_truth_within_their_stated_sigma(exact_model_session):
    """Each fix against the twin's truth: the plumb line (astronomic latitude, longitude) and the
    azimuth of X_B, after the error the tilt reading puts in, within 5 x the record's own 1-sigma
    plus the session's refraction-model error (which the sigma does not hold). 12 components at
    5 sigma: a false alarm once in 1e5 runs. Measured: at most 2.7 sigma."""
    folder = exact_model_session
    recs = _records(_run("solve", folder, "--json"))
    refr = abs(json.loads((folder / "session.json").read_text())["truth"]["session_draws"]["refraction_error_arcsec"])
    assert [r["sample"] for r in recs] == [0, 1, 2, 3] and all(r["ok"] for r in recs)
    for r, (err, sig) in zip(recs, _errors_against_truth(folder, recs)):
        assert np.all(np.abs(err) <= 5.0 * sig + refr), (r["sample"], err, sig)
    # the first sample is tracked from the session's site prior, the later ones from the last fix
    assert [r["mode"] for r in recs] == ["tracking"] * 4


#: Full-budget twin sessions of the truth test below: seeds and samples per session.
FULL_BUDGET_SEEDS = (1, 2, 3)
FULL_BUDGET_SAMPLES = 20
#: Each error component of an honest fix, divided by its stated sigma, is N(0, 1) (the tilt's
#: part removed, the refraction model's allowed for). 3 seeds x 20 fixes x 3 components = 180,
#: correlated (a session's camera errors are the same for all its fixes): by the union bound,
#: which holds whatever the correlation, 180 x P(|z| > 5) = 180 x 5.7e-7 = 1.0e-4 per run.
FULL_BUDGET_K = 5.0


@pytest.mark.parametrize("seed", FULL_BUDGET_SEEDS)
def test_full_budget_fixes_are_the_truth_within_their_stated_sigma(tmp_path, seed):
    """The paper's whole budget (calibration errors of every camera, hot pixels, noise): every
    fix of a 20-sample session is solved, tracked from the session's prior and then from the last
    fix with stars of all three cameras, and lies within FULL_BUDGET_K x its stated sigma of the
    twin's truth after the recorded tilt-reading error, plus the session's refraction-model error.
    Seed 3 once tracked samples 3 and 4 on a centroid pulled 30" by a hot pixel: one camera and
    that star, 7.6 sigma off. Measured over seeds 1-8: at most 2.8 sigma."""
    folder = tmp_path / "s"
    capture_twin_session(folder, samples=FULL_BUDGET_SAMPLES, seed=seed)
    recs = _records(_run("solve", folder, "--json"))
    refr = abs(json.loads((folder / "session.json").read_text())["truth"]["session_draws"]["refraction_error_arcsec"])
    assert len(recs) == FULL_BUDGET_SAMPLES and all(r["ok"] and r["mode"] == "tracking" for r in recs)
    for r, (err, sig) in zip(recs, _errors_against_truth(folder, recs)):
        assert {s["camera"] for s in r["stars"] if s["used"]} == {"cam0", "cam1", "cam2"}, r["sample"]
        assert np.all(np.abs(err) <= FULL_BUDGET_K * sig + refr), (r["sample"], err, sig)


def test_pointing_covariance_is_that_of_the_fit_under_camera_pointing_errors():
    """The fix's calibration part against a Monte Carlo of its model: every ray of camera c is
    turned by the same small rotation phi_c (per-axis s_c across the boresight, from the device
    file's projection_rms_arcsec / sqrt(2): 1", 2" and 4" RMS here), the weighted SVD fit is
    solved, and the covariance of its rotation error over 4000 draws must match
    Solver._pointing_covariance: each variance within 4 sigma of its Monte Carlo estimate (the
    estimate's relative error is sqrt(2 / 4000) = 2.2 %), i.e. within 9 %. With one camera alone
    the fit takes on that camera's pointing error whole."""
    from hil.frames import small_rotation, unit
    from hil.wahba import svd_rotation
    from hil.wahba import rotation_error

    dev = nominal_device()
    rms = (1.0, 2.0, 4.0)
    dev = dev.with_cameras([c.with_(extra={"sigma": {"projection_rms_arcsec": r}}) for c, r in zip(dev.cameras, rms)])
    solver = Solver(dev)
    rng = np.random.default_rng(21)
    arcsec = math.pi / 180 / 3600
    cams = np.repeat([0, 1, 2], [9, 4, 2])
    bores = np.array([c.boresight_body for c in dev.cameras])
    b = unit(bores[cams] + rng.normal(0.0, 0.015, (cams.size, 3)))
    w = rng.uniform(0.3, 3.0, cams.size)
    s = np.array(rms) / math.sqrt(2.0) * arcsec
    for sel in (np.ones(cams.size, bool), cams == 1):
        got = solver._pointing_covariance(b[sel], w[sel], cams[sel])
        errs = []
        for _ in range(4000):
            turn = {}
            for c in np.unique(cams[sel]):
                n = unit(b[sel][cams[sel] == c].sum(axis=0))
                e1 = unit(np.cross(n, [0.0, 0.0, 1.0]))
                turn[c] = small_rotation(s[c] * (rng.normal() * e1 + rng.normal() * np.cross(n, e1)))
            seen = np.array([turn[c] @ v for c, v in zip(cams[sel], b[sel])])
            errs.append(rotation_error(svd_rotation(seen, b[sel], w[sel]), np.eye(3)))
        mc = np.cov(np.array(errs).T)
        # compare in the principal axes of the Monte Carlo covariance (one may be ~0: roll of one camera)
        lam, vec = np.linalg.eigh(mc)
        pred = np.einsum("ji,jk,ki->i", vec, got, vec)
        big = lam > 1e-3 * lam.max()
        assert np.all(np.abs(pred[big] / lam[big] - 1.0) <= 0.09), (pred / arcsec ** 2, lam / arcsec ** 2)
        assert np.all(np.abs(pred[~big]) <= 1e-2 * lam.max())
    # one camera alone: its pointing error, whole, across its boresight
    n1 = unit(b[cams == 1].sum(axis=0))
    assert got == pytest.approx(s[1] ** 2 * (np.eye(3) - np.outer(n1, n1)), abs=1e-3 * s[1] ** 2)


def test_solve_table_is_readable(session):
    """The table: one row per solved sample with the fix record's numbers (to the digits shown),
    and the count on stderr."""
    recs = _records(_run("solve", session, "--json"))
    res = _run("solve", session)
    assert res.exit_code == 0 and "4 of 4 samples solved" in res.stderr
    rows = [ln.split() for ln in res.stdout.splitlines() if ln.strip()[:1].isdigit()]
    assert len(rows) == 4
    for row, r in zip(rows, recs):
        a = r["astronomic"]
        assert int(row[0]) == r["sample"] and row[1] == r["utc"]
        assert [float(x) for x in row[2:5]] == pytest.approx([a["lat_deg"], a["lon_deg"], a["azimuth_deg"]], abs=6e-8)
        assert int(row[5]) == r["stars_used"] and row[7] == r["mode"]


def _strict_json(text: str):
    """Parse as strict JSON: NaN, Infinity and -Infinity (which json.dumps writes by default)
    raise."""
    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_session_files_are_strict_json_with_an_empty_position(session, tmp_path):
    """A replayed session whose second turntable position has no fix (its frames are gone): the
    per-position means over 0 fixes are "no value", which summary.json must hold as null, as
    every JSON file the suite writes (fixes.jsonl, replay.json) and the --json output."""
    dst = tmp_path / "empty"
    shutil.copytree(session, dst)
    lines = [json.loads(t) for t in (dst / "samples.jsonl").read_text().splitlines()]
    for rec in lines[2:]:
        rec["plan_turntable_deg"] = 90.0
        for path in rec["frames"].values():
            (dst / path).unlink()
    (dst / "samples.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    res = _run("field", "replay", dst, "--json")
    assert res.exit_code == 0, res.stderr
    out = dst / "replay"
    summary = _strict_json((out / "summary.json").read_text())
    assert _strict_json(res.stdout) == summary
    _strict_json((out / "replay.json").read_text())
    fixes = [_strict_json(t) for t in (out / "fixes.jsonl").read_text().splitlines()]
    assert [f["ok"] for f in fixes] == [True, True, False, False]
    empty = summary["per_fix"]["positions"]["90"]
    assert empty["fixes"] == 0 and empty["geodetic_position_m"] == {"mean": None, "ms": None}
    assert summary["per_fix"]["positions"]["0"]["fixes"] == 2


def test_platesolve_default_range_solves_this_heads_frames(session):
    """``hil platesolve FRAME`` without --fov-range uses the library's default range, which its
    help names, and that range holds this head's 4.5 x 3.4 deg frames: a twin frame of cam1 is
    solved, every star ``hil solve`` identified in it is among the plate solution's, and the
    field of view is the true camera's within 1e-3 (the apparent sky the twin renders is
    squeezed by refraction, 5.6e-4 vertically at 45 deg elevation, and aberration, 1e-4)."""
    from hil.platesolve import DEFAULT_FOV_RANGE_DEG

    text = " ".join(re.sub("[\u2500-\u257f]", " ", _run("platesolve", "--help").stdout).split())
    lo, hi = DEFAULT_FOV_RANGE_DEG
    assert f"(default {lo:g} {hi:g}, hil.platesolve.DEFAULT_FOV_RANGE_DEG" in text
    line = json.loads((session / "samples.jsonl").read_text().splitlines()[0])
    (sol,) = _records(_run("platesolve", session / line["frames"]["cam1"], "--utc", line["utc"], "--json"))
    assert sol["ok"], sol
    cam = next(c for c in json.loads((session / "session.json").read_text())["truth"]["device"]["camera"]
               if c["name"] == "cam1")
    fov = math.degrees(2.0 * math.atan(0.5 * cam["resolution"][0] * cam["pixel_size_um"] * 1e-3 / cam["focal_length_mm"]))
    assert abs(sol["fov_deg"] / fov - 1.0) < 1e-3, (sol["fov_deg"], fov)
    fix = _records(_run("solve", session, "--json"))[0]
    identified = {s["hip"] for s in fix["stars"] if s["camera"] == "cam1"}
    assert len(identified) >= 5 and identified <= {m["hip"] for m in sol["matches"]}


def _broken_copy(session, tmp_path):
    dst = tmp_path / "broken"
    shutil.copytree(session, dst)
    lines = (dst / "samples.jsonl").read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    # sample 0: every frame of the wrong size; sample 1: NaN tilt; sample 2: a camera the device
    # file does not have; then a malformed line; sample 3 stays good
    for cam in ("cam0", "cam1", "cam2"):
        cv2.imwrite(str(dst / recs[0]["frames"][cam]), np.zeros((100, 120), np.uint16))
    recs[1]["tilt_deg"] = [float("nan"), 0.0]
    recs[2]["frames"]["cam9"] = recs[2]["frames"]["cam0"]
    text = [json.dumps(r) for r in recs[:3]] + ['{"sample": 99, "utc": '] + [json.dumps(recs[3])]
    (dst / "samples.jsonl").write_text("\n".join(text) + "\n")
    return dst


def test_bad_samples_get_reasons_and_the_others_are_solved(session, tmp_path):
    recs = _records(_run("solve", _broken_copy(session, tmp_path), "--json"))
    assert len(recs) == 5
    assert not recs[0]["ok"] and "(100, 120)" in recs[0]["reason"] and "frames.cam0" in recs[0]["reason"]
    assert not recs[1]["ok"] and "tilt_deg" in recs[1]["reason"] and "samples.jsonl:2" in recs[1]["reason"]
    assert recs[2]["ok"] and any("cam9" in w for w in recs[2]["warnings"])
    assert not recs[3]["ok"] and "samples.jsonl:4" in recs[3]["reason"] and "not valid JSON" in recs[3]["reason"]
    assert recs[4]["ok"] and recs[4]["sample"] == 3


def test_missing_frame_file_is_named(session, tmp_path):
    dst = tmp_path / "missing"
    shutil.copytree(session, dst)
    (dst / "frames" / "000001_cam1.png").unlink()
    fixes = list(solve_session(dst))
    assert any("000001_cam1.png" in w and "missing" in w for w in fixes[1].warnings)
    assert fixes[1].ok  # two cameras still hold enough stars at this site


def test_bad_device_file_is_one_line_error(session, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((session / "device.toml").read_text().replace("focal_length_mm = 60.58", "focal_length_mm = -1.0"))
    res = _run("solve", session, "--device", bad)
    assert res.exit_code == 2 and res.stdout == "" and isinstance(res.exception, SystemExit)
    assert "bad.toml" in res.stderr and "camera[0].focal_length_mm" in res.stderr


def test_api_bad_frames():
    solver = Solver(nominal_device())
    met = {"temperature_c": 0.0, "pressure_hpa": 1000.0, "humidity_pct": 50.0}
    utc = "2014-10-10T14:00:00.000Z"
    ok_frame = np.zeros((768, 1024), np.uint16)
    cases = [
        ({"cam0": np.zeros((768, 1024), np.float32)}, "dtype float32"),
        ({"cam7": ok_frame}, "cam7"),
        ({"cam0": ok_frame, "cam1": ok_frame, "cam2": ok_frame}, "star(s) detected"),
        ({"cam0": np.full((768, 1024), 65535, np.uint16)}, "star(s) detected"),
    ]
    for frames, words in cases:
        fix = solver.solve(frames, utc, (0.0, 0.0), met)
        assert not fix.ok and words in fix.reason, fix.reason
    assert "no weather" in solver.solve({"cam0": ok_frame}, utc, (0, 0), None).reason
    for bad, why in (("2014-13-45", "expected ISO 8601"), ("2014-10-10T14:00:00", "expected ISO 8601"),
                     ("2014-10-10T25:00:00.000Z", "time of day out of range")):
        fix = solver.solve({"cam0": ok_frame}, bad, (0, 0), met)
        assert not fix.ok and f"malformed UTC time stamp '{bad}'" in fix.reason and why in fix.reason, fix.reason


def test_time_outside_iers_table_warns_in_the_fix(session, tmp_path):
    dst = tmp_path / "future"
    shutil.copytree(session, dst)
    recs = [json.loads(x) for x in (dst / "samples.jsonl").read_text().splitlines()]
    recs[0]["utc"] = "2031-06-01T12:00:00.000Z"
    recs[0]["frame_utc"] = {cam: recs[0]["utc"] for cam in recs[0]["frame_utc"]}  # the cameras' own stamps agree
    (dst / "samples.jsonl").write_text("\n".join(json.dumps(r) for r in recs[:1]) + "\n")
    fix = next(iter(solve_session(dst)))
    assert any("IERS table" in w for w in fix.warnings)


def test_inputerror_is_valueerror():
    assert issubclass(InputError, ValueError)

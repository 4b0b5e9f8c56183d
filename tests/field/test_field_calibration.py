"""The calibration night of the field twin's head (field.calibration_night): what it finds, what
it does not absorb, and the command line. The four-position session solved with it is in
test_field_recording.py (its 1000-sample run in benchmarks/field.py)."""

import json
import os
import shutil
from pathlib import Path

import pytest

from field.calibration_night import CALIBRATION_NIGHT, SUMMARY_FILE
from calibration.model import calibration_tilt_arcsec
from field.twin import field_twin
from hil.device import load_device, nominal_device, save_device

#: every test here uses the calibration night (the session fixture, 80 samples) or runs one
pytestmark = pytest.mark.slow


def test_the_night_finds_the_turn_about_z_that_no_plan_cancels(field_calibration):
    night = field_calibration
    t = night.truth
    record = json.loads((night.folder / SUMMARY_FILE).read_text())  # as written to disk
    assert record["truth"] == t
    zero_sigma = record["turntable_zero_sigma_arcsec"]
    head = field_twin(1)
    before, after = t["nominal_vs_true_arcsec"]["azimuth"], t["calibrated_vs_true_arcsec"]["azimuth"]
    # seed 1's head: the nominal device leaves -0.94" about Z_B (the four-position session's
    # azimuth error before calibration); the calibrated one only the reference's survey error
    # (one for one: the solved azimuths turn with the reference) and the turntable zero's error
    assert before == pytest.approx(calibration_tilt_arcsec(head.nominal, head.true_device)[2])
    assert abs(before) > 0.5
    # the stars fix the zero better than the survey does (its 0.3"): 80 samples, 8 positions
    assert 0.0 < zero_sigma < record["reference_sigma_arcsec"]
    survey = t["reference_survey_error_arcsec"]
    assert survey != 0.0 and abs(survey) < 4.0 * record["reference_sigma_arcsec"]
    assert after == pytest.approx(survey, abs=3.0 * zero_sigma)
    # the horizontal part (what acts as an inclinometer bias) goes too: what is left is the
    # error of Z_B, the fitted turntable axis (its 1-sigma per axis, tripled, plus the
    # platform's 0.3" wander during the capture, PlatformModel); measured 0.10" and 0.15"
    for k, (_, sigma) in zip(("b_rho", "b_tau"), night.result.shared["axis_tilt_arcsec"]):
        assert abs(t["calibrated_vs_true_arcsec"][k]) <= 3.0 * sigma + 0.3
    # the inclinometer bias: the fit's 1-sigma, tripled, plus the platform's wander during the
    # capture (0.3" amplitude, PlatformModel), which the fit sees as a bias
    b = night.result.shared["bias_arcsec"]
    for err, (_, sigma) in zip(t["bias_error_arcsec"], b):
        assert abs(err) <= 3.0 * sigma + 0.3


def test_the_night_is_on_another_site_with_its_own_draws(field_calibration):
    session = json.loads((field_calibration.folder / "session" / "session.json").read_text())
    field = field_twin(1)
    assert session["site"]["lat_deg"] == pytest.approx(CALIBRATION_NIGHT.site.lat_deg)
    assert session["site"]["lat_deg"] != pytest.approx(field.world.site.lat_deg, abs=1e-3)
    assert session["reference"]["kind"] == "geodetic"
    night_draws = session["truth"]["session_draws"]
    assert night_draws["deflection_error_arcsec"] != list(field.draws.deflection_error_arcsec)
    assert night_draws["refraction_error_arcsec"] != 0.0  # not switched off
    # the same head: the true device of the field twin
    assert session["truth"]["device"] == json.loads(json.dumps(field.true_device.to_dict()))


def test_the_calibrated_turn_does_not_depend_on_the_pillars_deflection_data(field_calibration, tmp_path):
    # module docstring: the geodetic reference and the stars' frame carry the same data error
    # (eq. 12), so moving the pillar's eta by 3" (2.9" in azimuth at 43.8 deg) leaves the turn
    # about Z_B where it was (second order: (3")^2 ~ 2e-10 rad); the plumb offset takes the 3"
    # (solved with `hil calibrate solve --json`, whose stdout is the summary a script reads)
    from typer.testing import CliRunner

    from hil.cli.calibrate_app import calibrate_app

    moved_session = tmp_path / "session"
    moved_session.mkdir()
    src = field_calibration.folder / "session"
    # hard links: the files are the session's own (a symbolic link out of a session is refused)
    shutil.copytree(src, moved_session, copy_function=os.link, dirs_exist_ok=True,
                    ignore=lambda d, names: ["session.json"])
    s = json.loads((src / "session.json").read_text())
    s["site"]["dov_arcsec"][1] += 3.0
    (moved_session / "session.json").write_text(json.dumps(s))
    r = CliRunner().invoke(calibrate_app, ["solve", str(moved_session), "--gauge", "reference", "--no-crossval",
                                           "--out", str(tmp_path / "moved.toml"), "--json"])
    assert r.exit_code == 0, r.stderr
    summary = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert r.stdout.count("\n") == 1 and set(summary) == {"cameras", "shared", "gauge", "fit", "crossval", "verdict"}
    assert summary["gauge"] == "reference" and summary["crossval"] is None
    # without cross-validation the verdict cannot pass: the stated uncertainty is not checked
    assert summary["verdict"]["verdict"] in ("WARN", "FAIL")
    assert any(r["check"] == "cross-validation" and r["level"] == "WARN" and "not run" in r["text"]
               for r in summary["verdict"]["reasons"])
    assert summary["fit"]["samples"] == len((src / "samples.jsonl").read_text().splitlines())
    for name, cam in summary["cameras"].items():
        # units: the residual in arcsec is the one in pixels at this camera's scale (4.65 um /
        # 60.58 mm = 15.83"/px; within 1 %: the scale varies by cos^2 over the field)
        assert cam["rms_arcsec"] == pytest.approx(cam["rms_px"] * 4.65e-3 / 60.58 * 206264.806, rel=0.01), name
    moved = load_device(tmp_path / "moved.toml")
    d_rho, d_tau, d_az = calibration_tilt_arcsec(moved, field_calibration.result.device)
    assert abs(d_az) < 0.01 and abs(d_rho) < 0.01 and abs(d_tau) < 0.01
    old = [v for v, _ in field_calibration.result.shared["plumb_offset_arcsec"]]
    new = [v for v, _ in summary["shared"]["plumb_offset_arcsec"]]
    assert sorted(abs(n - o) for n, o in zip(new, old)) == pytest.approx([0.0, 3.0], abs=0.01)


def test_command_line_calibrates_and_a_wrong_calibration_is_refused(tmp_path):
    from typer.testing import CliRunner

    from hil.cli.field_app import field_app

    runner = CliRunner()
    r = runner.invoke(field_app, ["calibrate", "--out", str(tmp_path / "cal"), "--positions", "4", "--frames", "3",
                                  "--no-crossval", "--json"])
    assert r.exit_code == 0, r.output
    # stdout: the night's record, one line of strict JSON, the one written to the folder; the
    # readable lines (and the next step) go to stderr
    assert r.stdout.count("\n") == 1
    record = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    assert record == json.loads((tmp_path / "cal" / SUMMARY_FILE).read_text())
    assert "turn about Z_B" in r.stderr and "hil field run --mock --seed 1 --calibration" in r.stderr
    assert record["samples"] == 12 and record["gauge"] == "reference"
    assert record["device_file"] == "calibrated.toml" and record["reference"]["kind"] == "geodetic"
    t = record["truth"]
    assert set(t["nominal_vs_true_arcsec"]) == set(t["calibrated_vs_true_arcsec"]) == {"b_rho", "b_tau", "azimuth"}
    assert (tmp_path / "cal" / record["report"]).exists() and list((tmp_path / "cal" / "report").glob("*.png"))
    assert load_device(tmp_path / "cal" / "calibrated.toml").cameras[0].name == "cam0"

    nominal = nominal_device()
    other = nominal.with_cameras([c.with_(name=f"x{i}") for i, c in enumerate(nominal.cameras)])
    save_device(other, tmp_path / "other.toml")
    r = runner.invoke(field_app, ["run", "--out", str(tmp_path / "x"), "--no-live", "--samples", "4",
                                  "--calibration", str(tmp_path / "other.toml")])
    assert r.exit_code == 2 and "other.toml" in r.output and "x0" in r.output and "Traceback" not in r.output
    assert not Path(tmp_path / "x" / "samples.jsonl").exists()


def test_a_nominal_night_replayed_with_the_calibration_is_the_calibrated_night(field_calibration, tmp_path):
    # the twin's frames and readings do not depend on the device the session is solved with, so
    # a session solved live with the nominal device and re-solved with the calibration
    # (hil field replay --device) gives the fixes of the same night solved live with it
    from field.runner import RunConfig, replay_session
    from field.twin import run_twin_session
    from field.summary import read_fixes

    # 12 samples: sample 7 has a double star (two catalogue stars 0.6 px apart) that the
    # calibrated device once took for a rival identification, so its tracking fell back to the
    # whole frame, which the nominal session's stamps do not hold (hil.identify.SAME_ATTITUDE_SIGMA)
    config = RunConfig(samples=12, frame_every=0, recording=False, figures=False)
    run_twin_session(tmp_path / "nominal", seed=1, config=config)
    run_twin_session(tmp_path / "calibrated", seed=1, config=config, calibration=field_calibration.device_file)
    replay_session(tmp_path / "nominal", field_calibration.device_file, out=tmp_path / "replayed")
    live = read_fixes(tmp_path / "calibrated" / "fixes.jsonl")
    again = read_fixes(tmp_path / "replayed" / "fixes.jsonl")
    nominal = read_fixes(tmp_path / "nominal" / "fixes.jsonl")
    assert len(live) == len(again) == 12 and all(f["ok"] for f in live + again)
    for a, b, n in zip(live, again, nominal):
        # the same stars and the same least squares: equal to the solver's convergence (1e-6")
        assert b["stars_used"] == a["stars_used"] and b["mode"] == a["mode"]
        for key in ("lat_deg", "lon_deg", "azimuth_deg"):
            assert b["astronomic"][key] == pytest.approx(a["astronomic"][key], abs=1e-6 / 3600.0)
        assert b["astronomic"]["azimuth_deg"] != pytest.approx(n["astronomic"]["azimuth_deg"], abs=0.05 / 3600.0)

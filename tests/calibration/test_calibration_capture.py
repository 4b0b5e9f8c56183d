"""The calibration capture (calibration.capture): what it records, and how it copes with faults."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.capture import capture_calibration
from calibration.twin import calibration_twin, capture_twin_calibration
from calibration.fit import CalibrationError, calibrate_session
from calibration.plan import CalibrationPlan, WeatherLimits
from calibration.session_data import read_session
from mocks.twin import Faults


@pytest.mark.slow  # the acceptance capture and calibration (session fixture)
def test_capture_records_plan_averaged_tilt_and_star_counts(acceptance):
    """The acceptance capture: 64 lines, 8 per plan angle in the plan's order, each with the mean
    of 10 inclinometer readings (their scatter ~ the budget's 0.001 deg t noise, so 1-6", and the
    standard error of the mean that scatter / sqrt(10)), a live
    star count per camera (the twin at Hp <= 8 shows 8-25 stars in a 4.5 x 3.4 deg field), the
    plan in session.json; the progress callback saw every sample."""
    folder, plan = acceptance["folder"], acceptance["plan"]
    lines = [json.loads(t) for t in (folder / "samples.jsonl").read_text().splitlines()]
    assert len(lines) == 64 and acceptance["capture"].samples == 64
    assert [ln["plan_turntable_deg"] for ln in lines[::8]] == list(plan.positions)
    for ln in lines:
        # sample std of 10 t-distributed readings of 3.6": chi-like, 0.5-10" covers it far out
        assert ln["tilt_n"] == 10 and all(0.5 < s * 3600 * np.sqrt(10) < 10.0 for s in ln["tilt_sigma_deg"])
        assert "tilt_reads" not in ln and "tilt_std_deg" not in ln
        assert all(1 <= n <= 40 for n in ln["stars"].values())
        assert abs((ln["turntable_deg"] - ln["plan_turntable_deg"] + 180) % 360 - 180) * 3600 < 5.0
    assert json.loads((folder / "session.json").read_text())["calibration_plan"]["calibration"]["tilt_reads"] == 10
    assert [s[0] for s in acceptance["seen"]] == list(range(1, 65))
    assert np.median(acceptance["capture"].stars["cam0"]) >= 8


def test_capture_keeps_what_it_got_when_the_turntable_fails(tmp_path):
    """A turntable that times out on every 3rd call: the failed positions are skipped with a
    message naming the position, the others' samples are on disk (the capture goes on)."""
    # every 3rd turntable call times out: move 1 ok, encoder 2 ok, move 3 fails, move 4 ok, ...
    twin = calibration_twin(seed=2, faults=Faults(timeout_every={"turntable": 3}))
    plan = CalibrationPlan((0.0, 90.0, 180.0, 270.0), (1, 1, 1, 1), dwell_s=0.0, tilt_reads=1)
    rep = capture_calibration(twin.devices(), plan, tmp_path / "s", device=twin.nominal, site=twin.site_info(),
                              count_stars=False)
    lines = [json.loads(t) for t in (tmp_path / "s" / "samples.jsonl").read_text().splitlines()]
    assert rep.skipped_positions == [90.0, 270.0] and len(lines) == 2
    assert any("position skipped" in e for e in rep.errors)
    assert {ln["plan_turntable_deg"] for ln in lines}.isdisjoint(rep.skipped_positions)


def test_a_position_whose_every_move_fails_is_skipped(tmp_path):
    """A turntable that never answers: each of a position's 2 frames is one move attempt (each
    recorded, the turntable reconnected), then the position is skipped, not counted as missed
    frames; nothing is written."""
    twin = calibration_twin(seed=2, faults=Faults(timeout_every={"turntable": 1}))
    plan = CalibrationPlan((0.0, 90.0), (2, 2), dwell_s=0.0, tilt_reads=1)
    rep = capture_calibration(twin.devices(), plan, tmp_path / "s", device=twin.nominal, site=twin.site_info(),
                              count_stars=False)
    assert rep.samples == 0 and rep.skipped_positions == [0.0, 90.0] and rep.missed_frames == 0
    assert sum("no answer" in e for e in rep.errors) == 4 and sum("reconnected" in e for e in rep.errors) == 4
    assert rep.errors[-1] == "position 90 deg: position skipped (2 failed move(s))"
    assert (tmp_path / "s" / "samples.jsonl").read_text() == ""


def test_weather_outside_the_plan_is_flagged_and_set_aside(tmp_path):
    """A plan allowing at most 10 % humidity (the twin's night has 60 %): every sample is flagged
    by the capture, kept on disk, and the fit sets it aside and says why."""
    twin = calibration_twin(seed=1)
    plan = CalibrationPlan((0.0, 180.0), (1, 1), dwell_s=0.0, tilt_reads=1,
                           weather=WeatherLimits(humidity_pct=(0.0, 10.0)))
    rep = capture_twin_calibration(tmp_path / "s", plan, twin=twin)
    assert rep.flagged == 2 and rep.samples == 2
    data = read_session(tmp_path / "s")
    assert data.samples == [] and all("humidity_pct" in r and "outside the plan" in r for _, r in data.skipped)
    with pytest.raises(CalibrationError, match="no usable sample"):
        calibrate_session(tmp_path / "s", data=data)

"""Calibration plans (calibration.plan): the TOML file, reversals, checks against the device."""

from __future__ import annotations

from dataclasses import replace

import pytest

from calibration.plan import (CalibrationPlan, PlanError, WeatherLimits, check_plan, load_plan, make_plan,
                              plan_warnings, reversal_order)
from hil.device import nominal_device


def test_plan_file_round_trip_reversals_and_checks(tmp_path):
    """make_plan orders 8 positions as 0, 180, 45, 225, ...: every angle has its reversal; the TOML
    round-trips to the same plan; a single position, a gap and missing reversals are warned
    about; an angle outside the device file's [turntable] range_deg, or a dwell shorter than its
    settle_s, is a PlanError naming the field; a misspelt key names the file and key."""
    assert reversal_order(8) == [0.0, 180.0, 45.0, 225.0, 90.0, 270.0, 135.0, 315.0]
    plan = make_plan(8, 5, dwell_s=1.5)
    assert plan.total_frames == 40 and plan_warnings(plan) == []
    path = plan.save(tmp_path / "plan.toml")
    assert load_plan(path) == plan
    assert any("one turntable position" in w for w in plan_warnings(CalibrationPlan((10.0,), (30,))))
    warns = plan_warnings(CalibrationPlan((0.0, 30.0, 60.0), (10, 10, 10)))
    assert any("gap" in w for w in warns) and any("reversal" in w for w in warns)
    limited = replace(nominal_device(), tables={"turntable": {"range_deg": [-10.0, 200.0], "settle_s": 2.0}})
    with pytest.raises(PlanError, match=r"225 is outside the turntable's travel \[-10, 200\]") as err:
        check_plan(make_plan(8, 5, dwell_s=3.0), limited)
    assert err.value.field == "position[3].turntable_deg"
    with pytest.raises(PlanError, match="shorter than the turntable's settling time"):
        check_plan(CalibrationPlan((0.0, 180.0), (5, 5), dwell_s=1.0), limited)
    bad = tmp_path / "bad.toml"
    bad.write_text("[calibration]\nframes_per_positon = 3\n[[position]]\nturntable_deg = 0.0\n")
    with pytest.raises(PlanError, match="frames_per_positon") as err:
        load_plan(bad)
    assert str(err.value).startswith(f"{bad}:2: field 'calibration.frames_per_positon'")
    bad.write_text("[[position]]\nturntable_deg = 0.0\n[calibration.weather]\nhumidity_pct = [90.0, 10.0]\n")
    with pytest.raises(PlanError, match="low <= high") as err:
        load_plan(bad)
    assert str(err.value).startswith(f"{bad}:4: field 'calibration.weather.humidity_pct'")
    # one plan format: the calibration's file runs under hil capture and hil field run too
    # (they read its [[position]] tables with the same code and ignore [calibration])
    from field.plans import load_plan_file
    from hil.capture import load_plan as load_capture_plan

    steps = load_capture_plan(path)
    assert [(s.turntable_deg, s.samples) for s in steps] == list(zip(plan.positions, plan.frames))
    assert load_plan_file(path).steps == tuple(steps)
    assert WeatherLimits(humidity_pct=(0.0, 50.0)).violations(
        {"temperature_c": 8.0, "pressure_hpa": 990.0, "humidity_pct": 60.0}) == [
        "humidity_pct 60.0 outside the plan's [0, 50] %"]

"""Capture into a session folder (docs/formats.md) from any device set, with and without truth."""

from __future__ import annotations

import json
from datetime import datetime, timedelta, timezone

import cv2
import numpy as np
import pytest

from drivers.base import Clock, DeviceSet, Frame, Inclinometer, TiltReading, utc_iso
from hil.capture import PlanFileError, PlanStep, capture_session, expand_plan, load_plan
from hil.errors import SessionError
from hil.session import Session
from mocks.twin import Faults, build_twin, capture_twin
from mocks.world import TurntableModel
from stub_devices import StubCamera


def _lines(folder):
    return [json.loads(t) for t in (folder / "samples.jsonl").read_text().splitlines()]


def test_twin_session_has_the_format_and_the_truth(tmp_path):
    """4 samples at 1 Hz: session.json with device, site, reference and truth; each line with
    the docs/formats.md fields, frames as 768 x 1024 uint16 PNGs, and a truth object whose instant is
    the exposure's centre (start + k s + 0.075 s)."""
    out = tmp_path / "s"
    seen = []
    res = capture_twin(out, 4, seed=3, progress=lambda done, total, line: seen.append((done, total, line["sample"])))
    assert res.samples == 4 and res.errors == []
    assert seen == [(1, 4, 0), (2, 4, 1), (3, 4, 2), (4, 4, 3)]
    meta = json.loads((out / "session.json").read_text())
    assert meta["device"] == "device.toml" and (out / "device.toml").exists()
    assert set(meta["site"]) == {"lat_deg", "lon_deg", "height_m", "dov_arcsec"}
    assert set(meta["truth"]) >= {"site", "azimuth_deg", "device", "astronomic"}
    assert meta["truth"]["site"]["dov_arcsec"] == [2.5, -3.0]
    lines = _lines(out)
    t0 = datetime(2014, 10, 10, 14, 0, 0, tzinfo=timezone.utc)
    for k, line in enumerate(lines):
        assert line["sample"] == k
        assert line["utc"] == utc_iso(t0 + timedelta(seconds=k + 0.075))
        assert line["truth"]["utc"] == line["utc"]
        assert len(line["tilt_deg"]) == 2 and set(line["met"]) == {"temperature_c", "pressure_hpa", "humidity_pct"}
        assert 0.0 <= line["turntable_deg"] < 360.0
        for cam, rel in line["frames"].items():
            img = cv2.imread(str(out / rel), cv2.IMREAD_UNCHANGED)
            assert img.dtype == np.uint16 and img.shape == (768, 1024)
        # the reading is the truth plus the inclinometer's bias and noise: within 5 sigma of
        # the t noise (0.001 deg) once the true bias is taken off
        bias = np.array(meta["truth"]["inclinometer_bias_deg"])
        assert np.all(np.abs(np.array(line["tilt_deg"]) - line["truth"]["tilt_deg"] - bias) < 5 * 0.001)
    # the session reader hides the truth from solvers
    s = Session(out)
    assert "truth" not in s.meta and s.truth["seed"] == 3
    samples = list(s.samples())
    assert len(samples) == 4 and "truth" not in samples[0].raw and samples[0].truth is not None


def test_plan_cycles_and_moves_the_turntable(tmp_path):
    """Plan 30 deg x 2, 200 deg x 1, cycled to 6 samples: the encoder reads each plan angle to
    the table's tolerance (backlash 1.5" + encoder error 2.5" + resolution 0.5"), the truth's
    table angle to half the backlash; the wait for the move shifts the schedule by the move's
    time."""
    plan = [PlanStep(30.0, 2), PlanStep(200.0, 1)]
    assert expand_plan(plan, 6) == [30.0, 30.0, 200.0, 30.0, 30.0, 200.0]
    twin = build_twin(seed=2)
    capture_session(twin.devices(), tmp_path / "s", 6, plan, truth_source=twin)
    lines = _lines(tmp_path / "s")
    for line in lines:
        target = line["plan_turntable_deg"]
        assert abs((line["turntable_deg"] - target + 180) % 360 - 180) * 3600 <= 1.5 + 2.5 + 0.5 + 1e-9
        assert abs((line["truth"]["turntable_deg"] - target + 180) % 360 - 180) * 3600 == pytest.approx(1.5, abs=1e-6)
    times = [datetime.fromisoformat(line["utc"][:-1]) for line in lines]
    gaps = [(b - a).total_seconds() for a, b in zip(times, times[1:])]
    assert gaps[0] == pytest.approx(1.0, abs=1e-6)  # same position: 1 Hz
    # 30 -> 200 deg on the twin's clock: a trapezoidal move (10 deg/s, 20 deg/s^2: 170 / 10 +
    # 10 / 20 = 17.5 s) and the simulated table's 0.2 s settling; the next sample is taken at once
    move = TurntableModel()
    settle = twin.devices().turntable.settle_s
    expected = 170.0 / move.max_speed_deg_s + move.max_speed_deg_s / move.accel_deg_s2 + settle
    assert gaps[1] == pytest.approx(expected, abs=1e-6) and gaps[2] == pytest.approx(expected, abs=1e-6)


def test_failing_device_leaves_null_and_a_reason(tmp_path):
    """An inclinometer that times out every 2nd call: those lines have tilt null and an error
    naming the device; the other devices and samples are unaffected."""
    twin = build_twin(seed=1, faults=Faults(timeout_every={"inclinometer": 2, "cam2": 3}))
    res = capture_session(twin.devices(), tmp_path / "s", 6, truth_source=twin)
    lines = _lines(tmp_path / "s")
    assert [line["tilt_deg"] is None for line in lines] == [False, True] * 3
    for line in lines[1::2]:
        assert any(e.startswith("inclinometer: inclinometer (sim://inclinometer/inclinometer)") and "timeout" in e
                   for e in line["errors"])
    # cam2 trigger fails on its 3rd call (sample 2) and 6th (sample 5)
    assert [line["frames"]["cam2"] is None for line in lines] == [False, False, True, False, False, True]
    assert all(line["frames"]["cam0"] is not None and line["met"] is not None for line in lines)
    assert len(res.errors) == 3 + 2


class _StepClock(Clock):
    def __init__(self):
        self.t = datetime(2026, 1, 1, tzinfo=timezone.utc)

    def now(self):
        return self.t

    def sleep(self, seconds):
        if seconds > 0:
            self.t += timedelta(seconds=seconds)


class _ConstInclinometer(Inclinometer):
    def __init__(self, clock):
        super().__init__("tilt")
        self.clock = clock

    def read(self, timeout_s=1.0):
        return TiltReading((0.25, -0.5), self.clock.now(), device=self.name)


def test_capture_works_with_any_device_set(tmp_path):
    """Devices that only implement drivers.base (no twin): 3 samples, 2 s apart, no truth,
    no met sensor or turntable (null in the line)."""
    clock = _StepClock()
    flat = np.full((24, 32), 100, np.uint16)
    ds = DeviceSet(cameras={"a": StubCamera("a", clock=clock, resolution=(32, 24), exposure_s=0.2, image=flat)},
                   inclinometer=_ConstInclinometer(clock), clock=clock)
    res = capture_session(ds, tmp_path / "s", 3, period_s=2.0)
    lines = _lines(tmp_path / "s")
    assert res.samples == 3 and [line["utc"] for line in lines] == [
        "2026-01-01T00:00:00.100Z", "2026-01-01T00:00:02.100Z", "2026-01-01T00:00:04.100Z"]
    assert all(line["tilt_deg"] == [0.25, -0.5] and line["met"] is None and line["turntable_deg"] is None
               and "truth" not in line for line in lines)
    img = cv2.imread(str(tmp_path / "s" / lines[0]["frames"]["a"]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (24, 32) and int(img[0, 0]) == 100
    assert "truth" not in json.loads((tmp_path / "s" / "session.json").read_text())


def test_capture_refuses_an_occupied_folder_and_bad_arguments(tmp_path):
    twin = build_twin(seed=0)
    capture_session(twin.devices(), tmp_path / "s", 1)
    with pytest.raises(SessionError, match="already holds a session"):
        capture_session(twin.devices(), tmp_path / "s", 1)
    with pytest.raises(ValueError, match="samples must be an integer >= 1"):
        capture_session(twin.devices(), tmp_path / "t", 0)
    with pytest.raises(ValueError, match="period_s must be >= 0"):
        capture_session(twin.devices(), tmp_path / "t", 1, period_s=-1.0)
    ds = DeviceSet(cameras={}, clock=twin.devices().clock)
    with pytest.raises(ValueError, match="has none"):
        capture_session(ds, tmp_path / "u", 1, [PlanStep(10.0)])


def test_plan_file(tmp_path):
    good = tmp_path / "plan.toml"
    good.write_text("[[position]]\nturntable_deg = 0.0\nsamples = 3\n\n[[position]]\nturntable_deg = 90.0\n")
    assert load_plan(good) == [PlanStep(0.0, 3), PlanStep(90.0, 1)]
    two = "[[position]]\nturntable_deg = 0.0\n\n[[position]]  # second\nturntable_deg = 90.0\n"
    for text, key, line, expected in (
        ("[[position]]\nangle_deg = 0.0\n", "position[0].angle_deg", 2, "expected one of: samples, turntable_deg"),
        ("[[position]]\nturntable_deg = 0.0\nsamples = 0\n", "position[0].samples", 3, "[1, 10000000]"),
        ("[[position]]\nturntable_deg = 'north'\n", "position[0].turntable_deg", 2, "expected a number"),
        (two + "samples = 1.5\n", "position[1].samples", 6, "expected an integer"),
        ("name = 'x'\nframes = 'most'\n[[position]]\nturntable_deg = 0\n", "frames", 2, "one of"),
        ("name = 'x'\n", "position", None, "missing"),
    ):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(PlanFileError) as exc:
            load_plan(bad)
        where = f"{bad}:{line}: " if line else f"{bad}: "
        assert str(exc.value).startswith(where + f"field '{key}'") and expected in str(exc.value), str(exc.value)


def test_utc_stamps():
    from drivers.base import as_utc

    t = datetime(2014, 10, 10, 14, 0, 1, 75000, tzinfo=timezone.utc)
    assert utc_iso(t) == "2014-10-10T14:00:01.075Z"
    assert utc_iso(t + timedelta(microseconds=3)) == "2014-10-10T14:00:01.075003Z"
    assert as_utc("2014-10-10T14:00:01.075003Z") == t + timedelta(microseconds=3)
    with pytest.raises(ValueError, match="'Z' suffix"):
        as_utc("2014-10-10T14:00:01")
    with pytest.raises(ValueError, match="timezone-aware"):
        Frame("c", np.zeros((2, 2), np.uint16), datetime(2014, 1, 1), 0.1)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        Frame("c", np.zeros((2, 2), np.float32), t, 0.1)

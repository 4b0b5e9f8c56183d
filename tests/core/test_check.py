"""``hil.check``: limits, phases and records on the digital twin (healthy and with device
timeouts), the statistics the phases use, and the inclinometer's resolution against the budget.
The command (``hil check``) and the pytest plugin are tested in tests/cli/test_check_command.py."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from drivers.base import DeviceTimeout
from hil.budget import Budget, load_budget
from hil.check.framework import Limit, Outcome, Phase, PhaseContext, TestPlan
from hil.check.limits import EARTH_RATE_ARCSEC_S, load_limits
from hil.check.phases import (CheckOptions, drift_of_thirds, find_hot_pixels, noise_from_differences,
                              read_noise_adu, repeat_fraction, run_check)
from hil.check.record import build_record, load_schema, validate_record
from hil.device import nominal_device
from hil.errors import DeviceFileError
from mocks.twin import Faults, build_twin

pytestmark = pytest.mark.timeout(120)


# ------------------------------------------------------------------------------ framework
def test_limit_outcomes_follow_openhtf_marginal_semantics():
    upper = Limit(high=5.4, marginal_high=4.68)
    assert [upper.judge(v) for v in (4.0, 4.68, 5.0, 5.4, 5.41)] == [
        Outcome.PASS, Outcome.PASS, Outcome.MARGINAL, Outcome.MARGINAL, Outcome.FAIL]
    assert upper.judge(None) == Outcome.FAIL and upper.judge(float("nan")) == Outcome.FAIL
    lower = Limit(low=5, marginal_low=10)
    assert [lower.judge(v) for v in (4, 7, 12)] == [Outcome.FAIL, Outcome.MARGINAL, Outcome.PASS]
    assert Limit(equals=True).judge(True) == Outcome.PASS and Limit(equals=True).judge(False) == Outcome.FAIL
    assert Limit(equals=0).judge(1) == Outcome.FAIL
    for bad in (dict(high=1.0, marginal_high=2.0), dict(low=2.0, high=1.0), dict(equals=1, high=2.0), dict(),
                dict(high=float("inf"))):
        with pytest.raises(ValueError):
            Limit(**bad)


def test_a_plan_records_errors_and_skips_and_goes_on():
    def measures(ctx):
        ctx.measure("x", 3.0, "m", Limit(high=2.0, source="test"))
        ctx.measure("y", 1.0, "m", Limit(high=2.0, marginal_high=0.5, source="test"))

    def times_out(ctx):
        raise DeviceTimeout("no answer", device="incl", port="sim://incl")

    plan = TestPlan("t", [Phase("a", measures), Phase("b", times_out), Phase("c", measures, ("turntable",))])
    devices = type("D", (), {"cameras": {}, "inclinometer": None, "met": None, "turntable": None})()
    ctx = PhaseContext(devices, None, None, None, None)
    res = plan.run(ctx)
    assert [p.outcome for p in res.phases] == [Outcome.FAIL, Outcome.ERROR, Outcome.SKIP]
    assert res.phase("a").measurement("y").outcome == Outcome.MARGINAL
    assert "DeviceTimeout: incl (sim://incl): no answer" in res.phase("b").error
    assert res.phase("c").skip_reason == "not configured: turntable"
    assert res.outcome == Outcome.FAIL and res.failures()[:2] == ["a.x", "b (error: " + res.phase("b").error + ")"]
    with pytest.raises(ValueError, match="unknown phase.*the plan has: a, b, c"):
        plan.select(["a", "nope"])


# ------------------------------------------------------------------------------ statistics
def test_noise_drift_and_repeat_estimators():
    rng = np.random.default_rng(1)
    n = 20000
    x = 2.0 * rng.standard_normal((n, 2)) + 1e-4 * np.arange(n)[:, None]  # white noise + a slow drift
    # relative SE of the first-difference estimate for normal noise: 0.5 sqrt(3 / n) = 0.0061; 4 SE
    assert np.all(np.abs(noise_from_differences(x) / 2.0 - 1.0) < 4 * 0.5 * math.sqrt(3.0 / n))
    ramp = 0.01 * np.arange(300.0)
    # the means of the first and last 100 readings are 200 readings apart
    assert drift_of_thirds(ramp[:, None])[0] == pytest.approx(0.01 * 200, rel=1e-12)
    assert repeat_fraction(np.array([[1, 2], [1, 2], [1, 3], [1, 3]])) == pytest.approx(2 / 3)
    assert math.isnan(repeat_fraction(np.zeros((1, 2))))


def test_drift_false_alarm_rate_of_healthy_readings():
    """The drift of thirds of a healthy sensor's readings (white normal noise, no drift) exceeds
    the fail limit at the rate hil.check.limits derives, 2 Q(L sqrt(k / 2)), and the shortest run
    it allows (MIN_READINGS) keeps that rate under DRIFT_FALSE_ALARM. N draws of n readings each:
    the count above the limit is binomial(N, p), held to 4.5 standard deviations (a correct rate
    falls outside about once in 150 000 runs)."""
    from hil.check.limits import DRIFT_FAIL, DRIFT_FALSE_ALARM, MIN_READINGS, drift_false_alarm, min_readings

    assert MIN_READINGS == min_readings() == 30
    assert drift_false_alarm(MIN_READINGS) <= DRIFT_FALSE_ALARM < drift_false_alarm(MIN_READINGS - 3)
    rng = np.random.default_rng(16)
    draws = 100_000
    for n in (10, 15, 20):  # the shortest run allowed before (1.4 %), and rates large enough to measure
        p = drift_false_alarm(n)
        hits = np.count_nonzero(drift_of_thirds(rng.standard_normal((n, draws))) > DRIFT_FAIL)
        assert abs(hits - draws * p) <= 4.5 * math.sqrt(draws * p * (1.0 - p)), (n, hits, draws * p)
    # at the minimum the expected count is 0.77 of the 100 000 draws: Poisson, P(>= 7) = 1.5e-5
    hits = np.count_nonzero(drift_of_thirds(rng.standard_normal((MIN_READINGS, draws))) > DRIFT_FAIL)
    assert hits <= 6, hits
    with pytest.raises(ValueError, match=r"inclinometer_s / inclinometer_period_s must give >= 30 readings, got "
                                         r"2\.9 s / 0\.1 s = 29: fewer would let a healthy sensor fail the drift limit"):
        CheckOptions(inclinometer_s=2.9)
    assert CheckOptions(inclinometer_s=3.0, met_s=30.0).met_s == 30.0


def test_read_noise_and_hot_pixels_on_synthetic_frames():
    rng = np.random.default_rng(2)
    shape = (256, 320)
    a, b = (np.round(64.0 + 1.5 * rng.standard_normal(shape)) for _ in range(2))
    # 81920 pixel differences: relative SE 1 / sqrt(2 N) = 0.25 %; Sheppard's correction good to 1 %
    assert read_noise_adu(a, b) == pytest.approx(1.5, rel=0.02)
    bg = lambda: 100.0 + 2.0 * rng.standard_normal(shape)  # noqa: E731
    hot = rng.choice(shape[0] * shape[1], 20, replace=False)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    stars = sum(500.0 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.2 ** 2)) for u, v in ((50, 60), (200, 100), (300, 200)))
    fa, fb = bg() + stars, bg() + stars
    fa.ravel()[hot] += 300.0
    fb.ravel()[hot] += 300.0
    fa[10, 10] += 2000.0  # a cosmic-ray hit in one frame only
    found = find_hot_pixels(fa, fb, threshold_adu=100.0)
    assert sorted(found.tolist()) == sorted(hot.tolist())


# ------------------------------------------------------------------------------ limits
def test_default_limits_come_from_the_budget_and_the_device():
    lim = load_limits(nominal_device())
    noise = lim.get("inclinometer.noise_arcsec")
    assert (noise.high, noise.marginal_high) == pytest.approx((1.5 * 3.6, 1.3 * 3.6))  # budget: 0.001 deg
    # 10 % / 20 % of the centroid error (0.051 px x 15.83"/px) as time of Earth rotation
    scale = math.degrees(4.65e-3 / 60.58) * 3600.0
    spread = lim.get("sync.spread_ms")
    assert spread.high == pytest.approx(0.2 * 0.051 * scale / EARTH_RATE_ARCSEC_S * 1e3, rel=1e-9)
    assert spread.high == pytest.approx(10.74, abs=0.01)
    per_star = math.sqrt(2 * (0.051 * scale) ** 2 + 1.710 ** 2 + 1.153 ** 2)
    assert lim.get("fix.residual_rms_arcsec").high == pytest.approx(3 * per_star, rel=1e-9)
    # another budget moves the limit with it
    b = load_budget()
    doubled = Budget({**b.sources, "tilt.noise": replace(b["tilt.noise"], sigma=7.2)})
    assert load_limits(nominal_device(), doubled).get("inclinometer.noise_arcsec").high == pytest.approx(10.8)


def test_device_file_sets_limits_and_names_bad_keys(tmp_path):
    dev = replace(nominal_device(), inclinometer={"sigma_deg": [0.002, 0.0005]},
                  tables={"limits": {"turntable": {"backlash_arcsec": 2.0},
                                     "camera": {"bias_adu": [50, 80], "read_noise_e": {"high": 2.0}}}},
                  source="head.toml")
    lim = load_limits(dev)
    assert lim.get("inclinometer.noise_arcsec", axis=0).high == pytest.approx(1.5 * 7.2)
    assert lim.get("inclinometer.noise_arcsec", axis=1).high == pytest.approx(1.5 * 1.8)
    back = lim.get("turntable.backlash_arcsec")
    assert (back.high, back.marginal_high) == pytest.approx((2.0, 1.2))  # the default's 6 / 10 ratio
    assert "head.toml [limits.turntable] backlash_arcsec" in back.source
    assert (lim.get("camera.bias_adu").low, lim.get("camera.bias_adu").high) == (50.0, 80.0)
    assert lim.get("camera.read_noise_e").marginal_high is None
    # a healthy twin fails the tighter backlash limit, named in the record
    twin = build_twin(dev, seed=0)
    res = run_check(twin.devices(), dev, limits=lim, only=["turntable"])
    assert res.failures() == ["turntable.backlash_arcsec"]
    bad = replace(dev, tables={"limits": {"turntable": {"backlsh_arcsec": 2.0}}})
    with pytest.raises(DeviceFileError, match=r"head.toml: field 'limits.turntable.backlsh_arcsec': unknown limit"):
        load_limits(bad)
    with pytest.raises(DeviceFileError, match=r"field 'limits.camera.bias_adu': expected \[low, high\]"):
        load_limits(replace(dev, tables={"limits": {"camera": {"bias_adu": 5}}}))


# ------------------------------------------------------------------------------ timeouts
def test_devices_that_time_out_fail_or_end_the_phase_in_error():
    twin = build_twin(seed=0, faults=Faults(timeout_every={"inclinometer": 1, "turntable": 1}))
    res = run_check(twin.devices(), twin.nominal, only=["connect", "inclinometer", "turntable", "sync"],
                    options=CheckOptions(inclinometer_s=3.0))
    conn = res.phase("connect")
    assert conn.measurement("inclinometer.responds").value is False
    assert "simulated timeout" in conn.measurement("inclinometer.responds").note
    inc = res.phase("inclinometer")
    assert inc.measurement("error_fraction").value == 1.0 and inc.measurement("noise_rho_arcsec").value is None
    table = res.phase("turntable")
    assert table.outcome == Outcome.ERROR and table.error.startswith("DeviceTimeout: turntable (sim://turntable/turntable)")
    assert res.phase("sync").outcome == Outcome.PASS and res.outcome == Outcome.FAIL
    rec = build_record(res, devices=twin.devices(), device=twin.nominal, mock=True, twin=twin)
    validate_record(json.loads(json.dumps(rec)))
    assert rec["twin"]["faults"]["timeout_every"] == {"inclinometer": 1, "turntable": 1}
    assert load_schema()["properties"]["format"]["const"] == rec["format"]


# ------------------------------------------------------- inclinometer resolution vs the budget
@pytest.mark.timeout(60)
@pytest.mark.parametrize("nbytes,outcome", [(3, "fail"), (4, "pass")])
def test_inclinometer_resolution_against_the_budget(nbytes, outcome):
    """A standard RION's 0.01 deg steps (36") are ten times the 3.6" per-reading budget: the check
    fails it and says both numbers; the high-resolution variant's 0.0001 deg (0.36") passes."""
    import random

    from drivers.base import DeviceSet, SystemClock
    from drivers.inclinometer_rion import RionInclinometer
    from mocks import serial_emulators as se

    rng = random.Random(1)
    emu = se.RionEmulator(lambda: (0.01 + rng.gauss(0, 0.0008), rng.gauss(0, 0.0008)), bytes_per_axis=nbytes)
    drv = RionInclinometer("inclinometer", se.register("check-rion", emu))
    drv.connect()
    try:
        opts = CheckOptions(inclinometer_s=1.5, inclinometer_period_s=0.05)
        res = run_check(DeviceSet(cameras={}, inclinometer=drv, clock=SystemClock()), nominal_device(),
                        options=opts, only=["inclinometer"])
    finally:
        drv.close()
        se.unregister("check-rion")
    m = res.phase("inclinometer").measurement("resolution_arcsec")
    assert m.outcome.value == outcome
    assert m.value == pytest.approx(36.0 if nbytes == 3 else 0.36, rel=1e-12)
    assert m.limit.high == pytest.approx(3.6)  # the budget's tilt.noise sigma (0.001 deg)
    word = "coarser than" if nbytes == 3 else "within"
    assert f"{word} the 3.6 arcsec per-reading noise budget" in m.note

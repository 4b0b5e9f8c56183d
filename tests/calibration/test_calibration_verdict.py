"""The calibration's verdict (calibration.verdict): PASS / WARN / FAIL and the reasons, on
synthetic fit archives (tests/fit_archives.py) built to pass or to fail one check."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fit_archives import synthetic_fit

from calibration.verdict import CROSSVAL_MODES, FAIL_P, WARN_P, judge, ratio_limit


def _levels(v, check):
    return [r.level for r in v.reasons if r.check == check]


def test_a_good_calibration_passes():
    """Ratios near 1, chi-square 1, 0.08 px residuals (the twin's), 8 positions: PASS, and every
    check says its number."""
    v = judge(synthetic_fit())
    assert v.level == "PASS" and v.lines() == []
    assert {r.check for r in v.reasons} == {"cross-validation", "residuals", "positions"}


def test_the_ratio_thresholds_are_the_chi_square_quantiles():
    """ratio_limit is the (1 - p / cameras) quantile of sqrt(chi2_nu / nu): a right covariance
    exceeds it in one of 3 cameras with probability p (4e5 draws: binomial sigma of the fraction
    sqrt(p (1 - p) / N) ~ 1.6e-4 for p = 0.01; asserted within 5 sigma)."""
    rng = np.random.default_rng(11)
    n = 400_000
    q = np.sqrt(rng.chisquare(CROSSVAL_MODES, size=(n, 3)) / CROSSVAL_MODES)
    for p in (WARN_P, FAIL_P):
        frac = np.mean((q > ratio_limit(p, 3)).any(axis=1))
        assert abs(frac - p) < 5 * np.sqrt(p * (1 - p) / n) + p * p  # + the Bonferroni bound's slack p^2
    assert 2.0 < ratio_limit(WARN_P, 3) < ratio_limit(FAIL_P, 3) < 3.4


def test_the_four_position_capture_fails_on_cross_validation():
    """A 4 x 8 capture with cross-validation ratios of 3.4-4.0 (as an operator once met) FAILs, and the reason names the camera and
    the ratio; a ratio between the two limits WARNs."""
    v = judge(synthetic_fit(ratios=(3.4, 4.0, 3.7), positions=4))
    assert v.level == "FAIL"
    fails = [r.text for r in v.reasons if r.level == "FAIL"]
    assert any(t.startswith("cam1:") and "4.00 x" in t for t in fails) and len(fails) == 3
    mid = 0.5 * (ratio_limit(WARN_P, 3) + ratio_limit(FAIL_P, 3))
    v = judge(synthetic_fit(ratios=(1.0, mid, 0.8)))
    assert v.level == "WARN" and _levels(v, "cross-validation").count("WARN") == 1


def test_no_cross_validation_warns():
    v = judge(synthetic_fit(crossval=False))
    assert v.level == "WARN" and any("not run" in line for line in v.lines())


@pytest.mark.parametrize("kwargs, level, needle", [
    ({"chi2": 1.5}, "FAIL", "normalised chi-square 1.500"),
    ({"sigma_px": 0.13}, "WARN", "2.55 x the paper's"),
    ({"sigma_px": 0.25}, "FAIL", "4.90 x the paper's"),
    ({"values": {"cam2.k1": -9.6}}, "WARN", "cam2: k1 = -9.6 is at the device file's bound"),
    ({"values": {"cam0.cu_px": 1100.0}}, "FAIL", "off the 1024 x 768 sensor"),
    ({"values": {"cam0.cu_px": 511.5 + 350.0}}, "WARN", "held by its 100 px prior"),
    ({"values": {"cam1.f_px": 13028.0 * 1.06}}, "WARN", "+6.0 % off the nominal"),
    ({"positions": 1}, "FAIL", "not separable"),
    ({"positions": 1, "bias_fitted": False}, "WARN", "held, not measured"),
    ({"positions": 3}, "WARN", "splits samples, not positions"),
])
def test_each_failing_check_gives_its_level_and_reason(kwargs, level, needle):
    v = judge(synthetic_fit(**kwargs))
    assert v.level == level
    assert any(needle in line and line.startswith(level) for line in v.lines()), v.lines()
    assert json.loads(json.dumps(v.to_json()))["verdict"] == level


def test_chi_square_band_is_derived_from_the_star_count():
    """1 within 5 / sqrt(n) + p / n: for 595 inliers and 120 of 3600 residuals taken by the
    parameters the band is 0.238; 1.2 passes, 1.25 fails."""
    assert judge(synthetic_fit(chi2=1.2)).level == "PASS"
    assert judge(synthetic_fit(chi2=1.25)).level == "FAIL"

"""The astrogeodetic Monte Carlo (hil.montecarlo.astrogeodetic): what a source leaves in the
measured deflection per plan, against what follows from the plan's geometry.

250 trials a point (one chunk). The standard deviation s of n = 250 normal errors has a standard
error s / sqrt(2 (n - 1)), 0.19" for the 4.2" bias; the band is four of those (false alarm 6e-5).
"""

from __future__ import annotations

import math

import pytest
from typer.testing import CliRunner

from hil.budget import load_budget
from hil.montecarlo.astrogeodetic import ALL, HEADS, SHARED, MonteCarloError, dov_points, run_dov, write_dov_report

N = 250
BIAS, POLAR = "inclinometer bias (tilt.bias)", "polar motion (item 9)"


@pytest.fixture(scope="module")
def rows():
    return run_dov(load_budget(None), N, 1, sources=(BIAS, POLAR))


def test_one_position_keeps_the_whole_bias_two_and_four_cancel_it(rows):
    sigma = load_budget(None)["tilt.bias"].expected_std
    band = 4.0 * sigma / math.sqrt(2.0 * (N - 1))
    by = {(r.plan, r.source): r for r in rows if r.head == SHARED}
    single = by[("single", BIAS)]
    # a body-fixed bias of sigma per axis is sigma north and sigma east at any azimuth
    assert abs(single.sigma_xi - sigma) < band and abs(single.sigma_eta - sigma) < band, single
    # the positions' body axes sum to zero: the bias cancels to first order; what is left is
    # second order, b^2 in radians: (4 sigma)^2 ARCSEC = 1.4e-3" at most (measured 2e-5")
    second_order = (4.0 * sigma) ** 2 * math.pi / (180.0 * 3600.0)
    for plan in ("reversal", "four-position"):
        r = by[(plan, BIAS)]
        assert r.sigma_xi < second_order and r.sigma_eta < second_order, r
    # the pole's error is an Earth-fixed rotation: the same for every plan (common random numbers)
    polar = [by[(plan, POLAR)] for plan in ("single", "reversal", "four-position")]
    assert max(p.sigma_xi for p in polar) - min(p.sigma_xi for p in polar) < 1e-6
    assert all(r.n == N and r.n_failed == 0 for r in rows)


def test_points_cover_every_plan_and_head_and_refuse_an_unknown_source():
    pts = dov_points(load_budget(None))
    assert len(pts) == 3 * (6 + 2 + len(HEADS))   # shared sources, two heads' own, every head's all
    assert {p[2] for p in pts if p[1] == "calibrated"} == {ALL}
    calibrated = next(p[3] for p in pts if p[1] == "calibrated")
    assert not calibrated.on("calibration.angle") and not calibrated.on("device.mount_roll")
    assert calibrated.on("tilt.bias") and calibrated.on("centroid.noise")
    for plan, _, source, scn in pts:
        assert not scn.on("deflection.xi") and not scn.on("deflection.eta")   # the measurement has no data
        if source == BIAS:
            assert scn.on("tilt.bias") and not scn.on("tilt.noise")
    with pytest.raises(MonteCarloError, match="unknown source"):
        dov_points(load_budget(None), sources=("weather",))


def test_report_table_and_plot(rows, tmp_path):
    from PIL import Image

    md, js, png = write_dov_report(rows, tmp_path, N, 1)
    text = md.read_text(encoding="utf-8")
    assert f"| single (1) | {SHARED} | inclinometer bias (tilt.bias) |" in text
    with Image.open(png) as img:
        assert img.format == "PNG" and img.size[0] > 600


def test_the_command_refuses_a_budget_without_a_bias(tmp_path):
    from hil.cli import app

    budget = tmp_path / "b.toml"
    budget.write_text('[tilt.noise]\ndistribution = "normal"\nunit = "deg"\nmean = 0.0\nsigma = 0.001\n')
    r = CliRunner().invoke(app, ["montecarlo", "astrogeodetic", "--budget", str(budget), "--trials", "10",
                                 "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "tilt.bias" in r.output, r.output

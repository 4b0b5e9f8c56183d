"""Monte Carlo engine (hil.montecarlo): vectorised pieces against their scalar originals, closed-form
limits, linear theory, the paper's tables, reproducibility across workers, protocols, CLI.

Tolerances: 'SE' is the standard error of a mean over the trials (std / sqrt(n)); a mean is
compared with an expectation within 4 SE (a 4-sigma band: false alarms 6e-5 per check) plus the
stated model allowance. Trial-by-trial comparisons with first-order theory allow the second-order
terms: tilt and centroid errors are < 2e-4 rad, so their squares are < 2e-4 relative, and the
tilt-refraction coupling (a tilted star's refraction is corrected at the wrong elevation,
|dR/dh| = 2 R_45 = 5.6e-4 rad/rad) is < 6e-4 of the tilt part.
"""

from __future__ import annotations

import math

import erfa
import numpy as np
import pytest
from typer.testing import CliRunner

from hil import frames
from hil.budget import load_budget, parse_budget
from hil.device import nominal_device
from hil.montecarlo import MonteCarloError, Readings, Scenario, run, run_many, stats
from hil.montecarlo import atmosphere, geometry as geo
from hil.montecarlo.engine import ARCSEC, draw_truth
from hil.montecarlo.paper import (COLUMN_SCENARIO, DEVIATION_REASONS, PAPER_READINGS, paper_budget, run_paper,
                                  with_sigma)
from hil.montecarlo.predict import (linear_run, mean_radius_m_per_rad, quest_expectation, t_norm_expectation,
                                    tilt_expectation)
from hil.montecarlo.protocols import PROTOCOLS
from hil.montecarlo.runner import chunk_sizes
from hil.montecarlo.sweeps import protocol_points, run_points, tilt_points
from hil.refraction import Met, observed_to_true_elevation, refraction_observed

RNG = np.random.default_rng(20141010)


def _scn(budget, **kw):
    return Scenario(budget, readings=kw.pop("readings", PAPER_READINGS), **kw)


def _budget(entries: dict):
    """A budget from {dotted key: entry}; every other source off."""
    data = {"format": "celestial-hil budget 1"}
    for key, entry in entries.items():
        g, i = key.split(".")
        data.setdefault(g, {})[i] = entry
    return parse_budget(data)


def _se(x):
    x = np.asarray(x, float)
    return x.std(ddof=1) / math.sqrt(x.size)


# ------------------------------------------------------------------- vectorised pieces
def test_vectorised_frames_match_the_scalar_ones():
    lat, lon, az = RNG.uniform(-1.5, 1.5, 20), RNG.uniform(-3, 3, 20), RNG.uniform(0, 6.2, 20)
    r = geo.itrs_to_level_batch(lat, lon, az)
    for i in range(20):
        # same formula, same operations: equal to rounding (1e-15)
        assert np.allclose(r[i], frames.itrs_to_level(lat[i], lon[i], az[i]), atol=1e-15)
    back = geo.level_from_attitude_batch(r)
    for i in range(20):
        assert np.allclose([b[i] for b in back], frames.level_from_attitude(r[i]), atol=1e-12)
    rho, tau = RNG.uniform(-0.05, 0.05, 20), RNG.uniform(-0.05, 0.05, 20)
    m = geo.body_to_level_batch(rho, tau)
    c = geo.body_to_camera_batch(az, lat, rho)
    for i in range(20):
        assert np.allclose(m[i], frames.body_to_level(rho[i], tau[i]), atol=1e-15)
        assert np.allclose(c[i], frames.body_to_camera(az[i], lat[i], rho[i]), atol=1e-15)
    xp, yp = RNG.uniform(-3e-6, 3e-6, 5), RNG.uniform(-3e-6, 3e-6, 5)
    w = geo.polar_motion_batch(xp, yp, 1e-11)
    assert np.allclose(w[2], erfa.pom00(xp[2], yp[2], 1e-11), atol=1e-18)


@pytest.mark.parametrize("model", ["refco", "bennett"])
def test_per_row_refraction_matches_hil_refraction(model):
    h = np.radians(np.linspace(20, 80, 13))
    for met in (Met(10, 1010, 50), Met(-12.5, 870.3, 5), Met(31, 1030, 95)):
        ours = atmosphere.refraction_rad(h, model, met.temperature_c, met.pressure_hpa, met.humidity_pct)
        assert np.allclose(ours, refraction_observed(h, met, model), rtol=1e-12, atol=0)
        # the simulated atmosphere (no model error) is the exact inverse of the removal
        h_obs = atmosphere.observed_elevation(h, model, met, 0.0)
        assert np.allclose(observed_to_true_elevation(h_obs, met, model), h, rtol=0, atol=1e-15)


def test_latitude_readings_have_their_densities():
    s = _scn(load_budget().only())
    lat_u, _, _ = draw_truth(s.with_(readings=Readings(latitude="uniform")), np.random.default_rng(1), 40000)
    lat_s, _, _ = draw_truth(s.with_(readings=Readings(latitude="sphere")), np.random.default_rng(1), 40000)
    # uniform in latitude: E|lat| = 45 deg; on the sphere: E|sin lat| = 1/2; SE ~ 0.13 deg and 0.0014
    assert abs(np.degrees(np.abs(lat_u)).mean() - 45.0) < 4 * 26.0 / 200
    assert abs(np.abs(np.sin(lat_s)).mean() - 0.5) < 4 * 0.289 / 200


# ------------------------------------------------------------------- closed-form limits
def test_error_free_chain_returns_the_truth():
    t = run(_scn(load_budget().only()), 500, seed=3)
    # projection, refraction applied and removed, Wahba without refinement: < 1e-10 rad = 0.6 mm
    assert t.ok.all() and np.nanmax(t.pos_err_m) < 1e-3 and np.nanmax(t.az_err_arcsec) < 1e-6


def test_a_fixed_tilt_error_moves_the_fix_by_30_87_m_per_arcsec_and_the_azimuth_by_tan_lat():
    d = 2.0  # arcsec on both axes: the plumb line moves by d sqrt(2) towards (X_B + Y_B) / sqrt(2)
    b = _budget({"tilt.bias": {"distribution": "normal", "unit": "arcsec", "mean": d, "sigma": 0.0}})
    rd = Readings(latitude="sphere", lat_range_deg=(-80.0, 80.0))
    t = run(Scenario(b, readings=rd, met=Met.vacuum()), 1000, seed=4)
    lat, az = np.radians(t.lat_deg), np.radians(t.az_deg)
    # dtheta = (-d_tau, d_rho, 0); (d_N, d_E) = Rot(A) dtheta (hil.montecarlo.predict)
    dn = (d * np.cos(az) + d * np.sin(az))
    de = (d * np.sin(az) - d * np.cos(az))
    w = 1.0 - 6.69437999014e-3 * np.sin(lat) ** 2
    rm, rn = 6378137.0 * (1 - 6.69437999014e-3) / w ** 1.5 + 200.0, 6378137.0 / np.sqrt(w) + 200.0
    pos = np.hypot(rm * dn, rn * de) * ARCSEC
    # first order; the second-order terms are d_rho d_tau = (9.7e-6 rad)^2 = 2e-5" (R_B^a turns
    # about the vertical by that much): 1e-4" absolute, 5e-5 relative
    assert np.allclose(t.pos_err_m, pos, rtol=5e-5)
    assert np.allclose(t.dn_arcsec, dn, atol=1e-4) and np.allclose(t.de_arcsec, de, atol=1e-4)
    assert np.allclose(t.daz_arcsec, de * np.tan(lat), rtol=1e-4, atol=1e-4 * (1.0 + np.abs(np.tan(lat))))
    # 30.87 m per arcsec (1852 m / 60) on average: the mean WGS-84 radius gives 30.89, within 0.2 %
    assert abs(np.mean(t.pos_err_m / (d * math.sqrt(2))) / 30.87 - 1.0) < 2e-3


def test_tilt_noise_alone_matches_the_closed_form():
    sigma = 3.6
    b = _budget({"tilt.noise": {"distribution": "normal", "unit": "arcsec", "sigma": sigma}})
    t = run(_scn(b), 6000, seed=5)
    ex = tilt_expectation(sigma)
    assert abs(t.pos_err_m.mean() - ex["pos_m"]) < 4 * _se(t.pos_err_m)
    # E|d_E tan(phi)| = sigma sqrt(2 / pi) E|tan phi|, E|tan phi| = 1 on the sphere
    assert abs(t.az_err_arcsec.mean() - ex["az_arcsec"]) < 4 * _se(t.az_err_arcsec)
    # and the t distribution of the paper budget: R E|(t1, t2)| sigma
    assert t_norm_expectation(np.inf) == pytest.approx(math.sqrt(math.pi / 2), rel=1e-12)


def test_centroid_error_alone_matches_the_quest_covariance():
    scn = _scn(paper_budget().only("centroid.noise"))
    n = 4000
    t = run(scn, n, seed=6)
    q = quest_expectation(scn, n, 6, 0.051 / scn.device.cameras[0].f_px)
    # the same star fields; the pixel-to-angle scale varies by cos^2 (2.8 deg) = 0.24 % over a field
    assert abs(t.pos_err_m.mean() - q["pos_m"]) < 4 * _se(t.pos_err_m) + 0.003 * q["pos_m"]
    assert abs(t.az_err_arcsec.mean() - q["az_arcsec"]) < 4 * _se(t.az_err_arcsec) + 0.003 * q["az_arcsec"]


def test_linear_theory_matches_the_engine_trial_by_trial():
    scn = _scn(paper_budget())
    e, lin = run(scn, 750, seed=7), linear_run(scn, 750, seed=7)
    assert np.array_equal(e.lat_deg, lin.lat_deg)
    # what first-order theory leaves out is second order: (error angle)^2 relative, the error angle
    # < 10 sigma of the tilt = 36" = 1.7e-4 rad; plus 1 mm and, for the azimuth, the
    # d_rho d_tau rotation about the vertical (2e-5" x 10^2) times (1 + |tan phi|)
    assert np.all(np.abs(e.pos_err_m - lin.pos_err_m) <= 3e-4 * e.pos_err_m + 1e-3)
    tan = np.abs(np.tan(np.radians(e.lat_deg)))
    assert np.all(np.abs(e.daz_arcsec - lin.daz_arcsec) <= 3e-4 * np.abs(e.daz_arcsec) + 2e-3 * (1 + tan))


# ------------------------------------------------------------------------ paper tables
@pytest.fixture(scope="module")
def paper_run():
    return run_paper(4000, seed=0)


@pytest.mark.slow  # the paper's tables, 4000 trials a scenario (module fixture)
def test_every_paper_cell_agrees_or_has_a_reason_and_matches_our_prediction(paper_run):
    lin = {name: stats(linear_run(s, paper_run.n_trials, paper_run.seed)) for name, s in paper_run.scenarios.items()}
    n_out = 0
    for c in paper_run.cells:
        assert c.low <= c.paper <= c.high
        if c.agrees:
            continue
        n_out += 1
        assert len(DEVIATION_REASONS[c.cause]) > 100, c
        pred = getattr(lin[COLUMN_SCENARIO[(c.table, c.column)]], c.quantity)
        # same trials through first-order theory: 3e-4 relative as above, means and MS alike
        assert abs(c.ours - pred) <= 3e-4 * abs(c.ours) + 1e-3, (c, pred)
    assert n_out < len(paper_run.cells)


@pytest.mark.slow  # the paper's tables, 4000 trials a scenario (module fixture)
def test_the_paper_groups_obey_their_closed_forms(paper_run):
    st, tr = paper_run.stats, paper_run.trials
    # group I: R E|(t1, t2)| sigma for the budget's t (dof 9) with sigma = 0.001 deg
    b = paper_run.scenarios["I"].budget["tilt.noise"]
    rho = mean_radius_m_per_rad(200.0) * ARCSEC
    assert abs(st["I"].pos_m - rho * t_norm_expectation(b.dof) * b.sigma) < 4 * _se(tr["I"].pos_err_m)
    # Table 4 is linear in the tilt error: the draws are the same, scaled (the chain is linear to 6e-4)
    assert st["tilt 0.003"].pos_m / st["I"].pos_m == pytest.approx(3.0, rel=1e-3)
    # group VI: the error of the deflection data is the position error, E|d_eta| the azimuth error
    from hil.montecarlo.predict import closed_forms

    cf = closed_forms(paper_run.scenarios["VI"])
    assert abs(st["VI"].pos_m - cf["group VI position M (m) = R E|(d_xi, d_eta)|"]) < 4 * _se(tr["VI"].pos_err_m)
    # the other groups add, to first order, in quadrature: all sources within 2 % of the root sum square
    rss = math.sqrt(sum(st[g].pos_m ** 2 for g in ("I", "II", "III", "IV", "V", "VI")))
    assert abs(st["all"].pos_m / rss - 1.0) < 0.02


# ----------------------------------------------------------------------- reproducibility
def test_results_depend_on_the_seed_only():
    scns = [_scn(paper_budget().only("centroid.noise")), _scn(paper_budget())]
    a = run_many(scns, 600, seed=11)
    b = run_many(scns[::-1], 600, seed=11)[::-1]
    for x, y in zip(a, b):
        assert np.array_equal(x.pos_err_m, y.pos_err_m) and np.array_equal(x.daz_arcsec, y.daz_arcsec)
    c = run(scns[1], 600, seed=12)
    assert not np.array_equal(a[1].pos_err_m, c.pos_err_m)
    assert chunk_sizes(600) == [250, 250, 100]


def test_a_sweep_on_a_local_dask_cluster_gives_the_single_process_numbers():
    pytest.importorskip("distributed")
    from hil.montecarlo.runner import dask_client

    points = tilt_points()[:3]
    local = run_points(points, 400, seed=13)
    with dask_client(workers=2, processes=False) as client:
        remote = run_points(points, 400, seed=13, client=client)
    assert [r.stats for r in remote] == [r.stats for r in local]


# --------------------------------------------------------------------------- protocols
def test_reversal_cancels_a_fixed_inclinometer_bias():
    b = load_budget().only("tilt.bias")
    sig_b = b["tilt.bias"].sigma
    rows = {r.point.label: r for r in run_points(protocol_points(load_budget())[4:], 2000, seed=14)}
    single = rows["single"].stats
    assert abs(single.pos_m - tilt_expectation(sig_b)["pos_m"]) < 4 * single.pos_se
    for name in ("reversal", "four-position"):
        # first order cancels exactly; left: the refraction of the tilted stars corrected at the
        # wrong elevation, 5.6e-4 x the bias (~0.003"), body-fixed too, so it cancels in the position
        assert rows[name].stats.pos_m < 1e-3 * single.pos_m
        assert rows[name].bias_err_arcsec < 6e-4 * 1.2533 * sig_b * 1.5


def test_reversal_and_four_positions_divide_the_error_by_the_factor_derived():
    sig_n, sig_b = 3.6, 4.2
    b = _budget({"tilt.noise": {"distribution": "normal", "unit": "arcsec", "sigma": sig_n},
                 "tilt.bias": {"distribution": "normal", "unit": "arcsec", "sigma": sig_b}})
    res = {name: stats(run(_scn(b, positions_deg=pos), 3000, seed=15)) for name, pos in PROTOCOLS.items()}
    # one position: bias + noise, sqrt(sb^2 + sn^2) per axis; P symmetric positions: noise / sqrt(P)
    # per axis, bias gone. Mean 2-D error is proportional to the per-axis sigma (Rayleigh), so
    # single / reversal = sqrt(sb^2 + sn^2) / (sn / sqrt 2) = 2.17 and single / four = 3.07.
    for name, p in (("reversal", 2), ("four-position", 4)):
        factor = math.sqrt(sig_b ** 2 + sig_n ** 2) / (sig_n / math.sqrt(p))
        ratio = res["single"].pos_m / res[name].pos_m
        rel_se = math.hypot(res["single"].pos_se / res["single"].pos_m, res[name].pos_se / res[name].pos_m)
        assert abs(ratio / factor - 1.0) < 4 * rel_se, (name, ratio, factor)


# ------------------------------------------------------------------------------ CLI, input
@pytest.fixture()
def cli():
    import typer

    from hil.cli.montecarlo_app import montecarlo_app

    app = typer.Typer()
    app.add_typer(montecarlo_app, name="montecarlo")
    app.command("noop")(lambda: None)
    return lambda *args: CliRunner().invoke(app, ["montecarlo", *map(str, args)])


@pytest.mark.slow  # the paper's tables and figures through the CLI
def test_cli_paper_writes_tables_figures_and_reasons(cli, tmp_path):
    r = cli("paper", "--trials", 300, "--no-diagnosis", "--no-alternatives", "--out", tmp_path)
    assert r.exit_code == 0, r.output
    text = (tmp_path / "paper.md").read_text()
    assert "88.1" in r.output and "## Readings of the paper" in text and "Cause: tilt" in text
    for name in ("fig6_position.png", "fig7_azimuth.png", "paper.json"):
        assert (tmp_path / name).stat().st_size > 1000
    assert (tmp_path / "fig6_position.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_run_sweep_and_protocols(cli, tmp_path):
    from hil.budget import PAPER_BUDGET

    r = cli("run", PAPER_BUDGET, "--trials", 250, "--out", tmp_path / "run")
    assert r.exit_code == 0, r.output
    assert "counted twice" in r.output and "250 trials, seed 1" in (tmp_path / "run" / "run.md").read_text()
    r = cli("sweep", "tilt", "--trials", 100, "--out", tmp_path / "sw")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "sw" / "sweep_tilt.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = cli("protocols", "--trials", 250, "--out", tmp_path / "pr")
    assert r.exit_code == 0, r.output
    assert "default plan:" in r.output and "Default plan for the field runner" in (tmp_path / "pr" / "protocols.md").read_text()


def test_bad_input_gives_one_line_errors(cli, tmp_path):
    r = cli("run", tmp_path / "missing.toml", "--trials", 10)
    assert r.exit_code == 2 and "missing.toml" in r.output
    r = cli("sweep", "bogus", "--trials", 10)
    assert r.exit_code == 2 and "unknown sweep 'bogus'" in r.output
    r = cli("paper", "--latitude", "flat", "--trials", 10)
    assert r.exit_code == 2 and "readings.latitude" in r.output
    with pytest.raises(MonteCarloError, match="number of trials"):
        chunk_sizes(0)
    with pytest.raises(MonteCarloError, match="min_stars"):
        Scenario(load_budget(), min_stars=1)
    with pytest.raises(MonteCarloError, match="seed"):
        run(Scenario(load_budget().only()), 10, seed=-1)
    with pytest.raises(MonteCarloError, match="tilt.bias"):
        protocol_points(load_budget().without("tilt.bias"))
    with pytest.raises(MonteCarloError, match="sigma"):
        with_sigma(load_budget(), "calibration.direction", 1.0)

"""The combined estimate's stated 1-sigma is honest on fixes drawn from its own error model.

Fixes of a four-position plan are made from a known plumb line and azimuth with an inclinometer
bias (body-fixed, it turns with the table) and a per-fix noise. Over many draws the error
divided by the stated sigma must have a standard deviation of 1: the sample standard deviation
of N unit normals has a standard deviation of 1 / sqrt(2 (N - 1)), and the band is four of those
(false alarm 6e-5; measured: 1.04, 1.07, latitude and longitude, 300 draws). An error of each
position's own is not in the sigma (docs/field.md: the twin's positions agree within the stated
errors); the positions' residual check flags it.
"""

import json
import math

import numpy as np
import pytest

from field.plans import combine, lat_lon_deg, level_axes
from field.uncertainty import Systematics
from hil.units import ARCSEC

LAT, LON, AZ0 = 43.8, 125.4, 30.0


def _session(rng, per_fix=1.0, per_position=0.3, bias=(4.0, -3.0), n=10, shared=None, encoder=None):
    """A four-position session's combined estimate; shared: (4, 2) east / north error (arcsec)
    of each position's fixes from a shared source; encoder: (4,) error (arcsec) of the encoder
    angle at each position (None: the encoder reads the plan angle)."""
    angles = np.repeat([0.0, 90.0, 180.0, 270.0], n)
    az = AZ0 + angles
    x, y, up = level_axes(np.full(angles.size, LAT), np.full(angles.size, LON), az)
    east = np.cross([0.0, 0.0, 1.0], up)
    east /= np.linalg.norm(east, axis=1, keepdims=True)
    north = np.cross(up, east)
    offs = rng.normal(0.0, per_position, (4, 2)).repeat(n, axis=0) + rng.normal(0.0, per_fix, (angles.size, 2))
    if shared is not None:
        offs += np.repeat(shared, n, axis=0)
    u = up + ARCSEC * (bias[0] * x + bias[1] * y + offs[:, :1] * east + offs[:, 1:] * north)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    lat, lon = lat_lon_deg(u)
    az_fix = az + rng.normal(0.0, 1.0, angles.size) / 3600.0
    theta = None if encoder is None else angles + np.repeat(encoder, n) / 3600.0
    return combine(lat, lon, az_fix, angles, theta)


@pytest.mark.parametrize("per_position", [0.0, 0.3])
def test_combined_sigma_is_honest_on_its_error_model_and_the_residual_check_flags_what_it_lacks(per_position):
    """Without an error of each position's own the ratio's std is in the band and the residual
    check's p < 0.05 in 5 % of the sessions (binomial, 4 sigma: 15 +- 15 of 300); with one of
    0.3" per axis (the size of the per-fix noise's 0.32" in a position's mean) it rejects far
    more (measured: 22 and 91 of 300)."""
    rng = np.random.default_rng(16)
    syst = Systematics(np.zeros((3, 3)), "none", 4.2, 0.5, (0.7, 0.7))
    ratios, rejected = [], 0
    for _ in range(300):
        c = _session(rng, per_position=per_position)
        c.attach_sigma(syst)
        ratios.append([(c.lat_deg - LAT) * 3600.0 / c.sigma["lat_arcsec"],
                       (c.lon_deg - LON) * 3600.0 / c.sigma["lon_arcsec"]])
        rejected += c.residual_check["p_value"] < 0.05
        assert c.residual_check["dof"] == 4
    expected, spread = 0.05 * len(ratios), 4.0 * math.sqrt(len(ratios) * 0.05 * 0.95)
    if per_position == 0.0:
        std = np.std(np.array(ratios), axis=0, ddof=1)
        band = 4.0 / math.sqrt(2.0 * (len(ratios) - 1))
        assert np.all(np.abs(std - 1.0) < band), std
        assert abs(rejected - expected) < spread, rejected
    else:
        assert rejected > expected + spread, rejected


@pytest.mark.parametrize("lat", [-60.0, 0.0, 43.8, 80.0])
def test_measured_deflection_inverts_eqs_11_12(lat):
    """xi = Phi - phi, eta = (Lambda - lambda) cos phi recovers the deflection that
    geodetic_to_astronomic applied (to 1e-6", far above the float rounding of degrees), signs north/east."""
    from hil.dov import geodetic_to_astronomic, measured_deflection_arcsec

    for xi, eta in ((3.2, -7.5), (-12.0, 0.4)):
        big_phi, big_lam, _ = geodetic_to_astronomic(lat, 179.9999, 10.0, xi, eta)
        got = measured_deflection_arcsec(big_phi, big_lam, lat, 179.9999)
        assert got == pytest.approx((xi, eta), abs=1e-6)


def test_linear_body_rotation_is_the_wahba_fit_of_the_moved_rays():
    """body_rotation_response's first-order Wahba rotation times a device error drawn from the
    budget's sizes equals calibration_tilt_arcsec (the SVD fit of the moved rays, whole field)
    up to the second order: the errors are ~1e-5 rad, so the terms dropped are ~1e-5 of the
    result (bound 1e-3 relative + 1e-4")."""
    from calibration.model import calibration_tilt_arcsec, camera_vector, camera_with_vector
    from field.uncertainty import body_rotation_response, budget_camera_cov
    from hil.budget import load_budget
    from hil.device import nominal_device

    dev = nominal_device()
    cov = budget_camera_cov(dev, load_budget(None))
    jac = body_rotation_response(dev, cov)
    rng = np.random.default_rng(5)
    for _ in range(3):
        dc = rng.multivariate_normal(np.zeros(len(cov)), cov)
        moved = dev.with_cameras([camera_with_vector(c, camera_vector(c) + dc[10 * i: 10 * i + 10])
                                  for i, c in enumerate(dev.cameras)])
        want = np.array(calibration_tilt_arcsec(dev, moved))
        assert jac @ dc == pytest.approx(want, rel=1e-3, abs=1e-4)


def test_the_response_weighs_the_stars_as_the_solver_does():
    """star_pixels weighs each star by the solver's 1/sigma^2 (its record's ``sigma_arcsec``; its
    number of uses without it), and body_rotation_response with those weights is the weighted
    SVD fit (hil.wahba.solve_svd) of the moved rays to the second order (bound as above). With
    stars of 0.3-1.9" (the twin's range) the equal-weight response differs by far more
    (measured: 1e-4" against 0.22", the margin asserted 100 x the bound)."""
    from calibration.model import camera_vector, camera_with_vector
    from field.uncertainty import body_rotation_response, budget_camera_cov, star_pixels
    from hil.budget import load_budget
    from hil.device import nominal_device
    from hil.wahba import solve_svd

    dev = nominal_device()
    rng = np.random.default_rng(7)
    stars = [{"camera": c.name, "u": float(rng.uniform(0, c.width - 1)), "v": float(rng.uniform(0, c.height - 1)),
              "sigma_arcsec": float(rng.uniform(0.3, 1.9)), "used": True} for c in dev.cameras for _ in range(8)]
    pix = star_pixels([(0.0, stars), (0.0, stars)])[0.0]
    for cam in dev.cameras:
        mine = [st for st in stars if st["camera"] == cam.name]
        assert sorted(pix[cam.name][2]) == pytest.approx(sorted(2.0 / st["sigma_arcsec"] ** 2 for st in mine))
    assert star_pixels([(0.0, [{k: v for k, v in stars[0].items() if k != "sigma_arcsec"}])])[0.0]["cam0"][2] == [1.0]
    cov = budget_camera_cov(dev, load_budget(None))
    jac = body_rotation_response(dev, cov, pix)
    flat = body_rotation_response(dev, cov, {k: (u, v, np.ones(u.size)) for k, (u, v, _) in pix.items()})
    dc = rng.multivariate_normal(np.zeros(len(cov)), cov)
    moved = [camera_with_vector(c, camera_vector(c) + dc[10 * i: 10 * i + 10]) for i, c in enumerate(dev.cameras)]
    seen = np.vstack([c.unproject_body(*pix[c.name][:2]) for c in dev.cameras])
    real = np.vstack([m.unproject_body(*pix[c.name][:2]) for c, m in zip(dev.cameras, moved)])
    q = solve_svd(seen, real, np.concatenate([pix[c.name][2] for c in dev.cameras]), refine=False)
    w = 0.5 * np.array([q[2, 1] - q[1, 2], q[0, 2] - q[2, 0], q[1, 0] - q[0, 1]]) / ARCSEC
    want = np.array([-w[1], w[0], w[2]])
    assert jac @ dc == pytest.approx(want, rel=1e-3, abs=1e-4)
    assert np.max(np.abs(flat @ dc - want)) > 100 * (1e-3 * np.max(np.abs(want)) + 1e-4)


def _pixels(counts, rng, dev):
    """{camera: (u, v, weight)}: counts[i] stars spread over camera i's field."""
    return {c.name: (rng.uniform(0, c.width - 1, n), rng.uniform(0, c.height - 1, n), np.ones(n))
            for c, n in zip(dev.cameras, counts) if n}


def test_combined_sigma_is_honest_when_the_calibration_acts_through_unequal_star_fields():
    """Fixes of a four-position plan whose positions see a device error (the cameras' mount
    angles, drawn from the budget's sizes, so 1.2" / 1.2" / 5") through their own stars: one
    camera holds more stars than another, and which one changes from position to position, so
    the error does not turn with the table and is not taken out with the bias. Stated with
    those stars (star_pixels' form), the std of error / sigma over 300 draws is within the
    band of the module docstring; stated over the whole field (the same stars in every
    position), the device's share is missed: the ratio leaves the band (measured: 1.08, 1.08
    with, 3.0, 1.6 without)."""
    from field.uncertainty import budget_camera_cov, combined_response
    from hil.budget import load_budget
    from hil.device import nominal_device

    dev = nominal_device()
    cov = budget_camera_cov(dev, load_budget(None))
    cov[np.arange(len(cov)) % 10 < 7] = 0.0   # only the mount angles: the loops stay short
    cov[:, np.arange(len(cov)) % 10 < 7] = 0.0
    syst = Systematics(np.zeros((3, 3)), "model", 4.2, 0.0, (0.7, 0.7), cov, dev, 0.0)
    rng = np.random.default_rng(18)
    counts = [(40, 10, 5), (5, 40, 10), (10, 5, 40), (40, 5, 10)]
    pixels = {a: _pixels(c, rng, dev) for a, c in zip((0.0, 90.0, 180.0, 270.0), counts)}
    base = _session(rng, per_position=0.0)
    k, s, per, e = combined_response(syst, base.positions, pixels, np.linalg.pinv(base.design[0]))
    ratios = {"stars": [], "field": []}
    for i in range(200):
        dc = rng.multivariate_normal(np.zeros(len(cov)), cov)
        c = _session(rng, per_position=0.0, shared=(e[:, : len(dc)] @ dc).reshape(4, 2))
        for key, px in (("stars", pixels), ("field", None))[: 2 if i < 100 else 1]:
            c.attach_sigma(syst, 0.0, px)
            ratios[key].append([(c.lat_deg - LAT) * 3600.0 / c.sigma["lat_arcsec"],
                                (c.lon_deg - LON) * 3600.0 / c.sigma["lon_arcsec"]])
    band = {k: 4.0 / math.sqrt(2.0 * (len(v) - 1)) for k, v in ratios.items()}
    std = np.std(np.array(ratios["stars"]), axis=0, ddof=1)
    field = np.std(np.array(ratios["field"]), axis=0, ddof=1)
    assert np.all(np.abs(std - 1.0) < band["stars"]), std
    assert np.any(field > 1.0 + band["field"]), field


#: The twin sessions of the honesty test below: seeds, samples (4 positions x 3) and the total
#: false-failure rate of its band over the three components.
HONESTY_SEEDS, HONESTY_SAMPLES, HONESTY_FALSE_RATE = tuple(range(1, 26)), 12, 1e-3


@pytest.mark.slow   # 25 small twin sessions without figures: about 19 s of CPU
def test_the_stated_sigma_is_honest_over_seeds_of_the_twin(tmp_path):
    """Over twin sessions of seeds 1-25 (field.honesty: the paper's field twin, four positions x
    3 samples, nominal device, no frames, no recording, no figures), the std of the true error
    divided by the stated sigma (latitude, longitude, azimuth at turntable 0) is in
    1 +- k / sqrt(2 (n - 1)): honest ratios are unit normals, (n - 1) s^2 is chi-square with
    n - 1 dof, and k = 3.594 makes the exact false-failure rate 1e-3 over the three components
    (field.honesty.band_k), band [0.48, 1.52] for n = 25. Measured: 0.95, 0.76, 1.07. With 25
    seeds the band catches a sigma wrong by a factor of about 1.5 or more; benchmarks/sigma_honesty.py
    runs 30 or 60 seeds (4 x 3 samples, seeds 1-30: 0.90, 0.87, 1.05)."""
    from field.honesty import band_false_rate, band_k, honesty_session, normalised_ratios, std_band

    n = len(HONESTY_SEEDS)
    k = band_k(n, HONESTY_FALSE_RATE)
    assert band_false_rate(n, k) == pytest.approx(HONESTY_FALSE_RATE, rel=1e-6)
    lo, hi = std_band(n, k)
    ratios = []
    for seed in HONESTY_SEEDS:
        folder = honesty_session(tmp_path / f"s{seed:02d}", seed, HONESTY_SAMPLES)
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        assert summary["combined"]["fixes_used"] == HONESTY_SAMPLES
        ratios.append(normalised_ratios(summary))
    sd = np.std(ratios, axis=0, ddof=1)
    assert np.all(np.isfinite(sd)) and np.all((lo <= sd) & (sd <= hi)), (sd, (lo, hi))


def test_the_live_responses_are_kept_while_the_stars_keep_their_proportions_and_exact_at_the_end():
    """LiveResponses (the live view's) pools the stars as they come: the same cells as
    star_pixels, a response computed again only when the normalised weights moved by more than
    its refresh fraction (a tracked field seen again: kept, and equal to the exact response, the
    response being invariant to a common scale of the weights), and after ``exact`` the response
    of every star pooled (to the last bit: the same pooled pixels)."""
    from field.uncertainty import LiveResponses, Systematics, budget_camera_cov, position_response, star_pixels
    from hil.budget import load_budget
    from hil.device import nominal_device

    dev = nominal_device()
    syst = Systematics(np.zeros((3, 3)), "budget", 4.2, 0.5, (0.7, 0.7), budget_camera_cov(dev, load_budget(None)),
                       dev)
    rng = np.random.default_rng(3)

    def field(n, cams):
        return [{"camera": c.name, "u": float(rng.uniform(0, c.width - 1)), "v": float(rng.uniform(0, c.height - 1)),
                 "sigma_arcsec": float(rng.uniform(0.3, 1.9)), "used": True} for c in cams for _ in range(n)]

    tracked, other = field(8, dev.cameras), field(8, dev.cameras[:1])
    live = LiveResponses(refresh=0.1)
    live.add(0.0, tracked)
    first = live.respond(syst, 0.0)
    assert np.array_equal(first[0], position_response(syst, star_pixels([(0.0, tracked)])[0.0])[0])
    for _ in range(3):   # the same stars again: the weights keep their proportions, the response its value
        live.add(0.0, tracked)
    assert live.respond(syst, 0.0) is first
    exact = position_response(syst, star_pixels([(0.0, tracked)] * 4)[0.0])[0]
    assert first[0] == pytest.approx(exact, rel=1e-9, abs=1e-12)
    live.add(0.0, other)   # 15 % of the weight (total variation) moves to one camera: computed again
    fixes = [(0.0, tracked)] * 4 + [(0.0, other)]
    assert live.respond(syst, 0.0) is not first
    assert np.array_equal(live.pool.all_pixels()[0.0]["cam0"][2], star_pixels(fixes)[0.0]["cam0"][2])
    live.add(0.0, other[:1])
    kept = live.respond(syst, 0.0)
    live.add(0.0, other[:1])   # 7 %: kept ...
    assert live.respond(syst, 0.0) is kept
    live.exact()   # ... until the end: every star pooled, as the summary computes it
    fixes += [(0.0, other[:1])] * 2
    assert np.array_equal(live.respond(syst, 0.0)[0], position_response(syst, star_pixels(fixes)[0.0])[0])


def test_the_azimuth_sigma_holds_each_positions_encoder_error():
    """An encoder error of each standing position (uniform +-1.5", 0.87" 1-sigma: large against
    the 0.16" the fixes' noise leaves in a position's azimuth, so the test can see it) is in A0
    with 1-sigma s / sqrt(4). With it stated (Systematics.encoder) the azimuth's ratio std is in
    the four-sigma band of 200 draws, without it far above (measured: 0.95 and 1.84)."""
    rng = np.random.default_rng(12)
    s_enc = 3.0 / math.sqrt(12.0)
    systs = (Systematics(np.zeros((3, 3)), "none", 4.2, 0.5, (0.7, 0.7), encoder=s_enc),
             Systematics(np.zeros((3, 3)), "none", 4.2, 0.5, (0.7, 0.7)))
    ratios = []
    for _ in range(200):
        c = _session(rng, per_position=0.0, encoder=rng.uniform(-1.5, 1.5, 4))
        err = ((c.azimuth0_deg - AZ0 + 180.0) % 360.0 - 180.0) * 3600.0
        row = []
        for syst in systs:
            c.attach_sigma(syst)
            row.append(err / c.sigma["azimuth_arcsec"])
        ratios.append(row)
    std = np.std(np.array(ratios), axis=0, ddof=1)
    band = 4.0 / math.sqrt(2.0 * (len(ratios) - 1))
    assert abs(std[0] - 1.0) < band, std
    assert std[1] > 1.0 + band, std


@pytest.mark.parametrize("angles", [(0.0,), (0.0, 180.0), (0.0, 90.0, 180.0, 270.0), (30.0, 150.0, 270.0)],
                         ids=["single", "reversal", "four-position", "three-at-120"])
def test_the_budget_states_the_twins_encoder_error_in_a_plans_mean(angles):
    """The paper budget's encoder terms (the 1" count's quantisation, uniform within half of it:
    1/sqrt(12)"; the periodic error's harmonics 1 and 2, quadrature components of 2"/sqrt(2) and
    0.5"/sqrt(2)) are what the twin's encoder (mocks.world) reads off the table, in the mean of
    a plan's positions: over 400 seeds (each a new phase of the harmonics and new rounding) the
    variance of that mean is field.uncertainty.encoder_variance within four of its standard
    errors (from the data's fourth moment: the errors are not normal). Four-position: the
    quantisation alone, s^2 / 4 (measured 0.0221 against 0.0208 arcsec^2, standard error
    0.0014); one position: everything, 2.21 arcsec^2; a reversal: harmonic 2 stays; three
    positions 120 deg apart cancel both harmonics."""
    from field.uncertainty import encoder_variance
    from hil.budget import load_budget
    from mocks.world import World, WorldSettings

    budget = load_budget()
    s_enc = budget["turntable.encoder"].expected_std
    assert s_enc == pytest.approx(1.0 / math.sqrt(12.0), rel=1e-12)
    harmonics = tuple(budget[f"turntable.encoder_harmonic_{k}"].expected_std for k in (1, 2))
    assert harmonics == pytest.approx((2.0 / math.sqrt(2.0), 0.5 / math.sqrt(2.0)), rel=1e-12)
    want = encoder_variance(Systematics(np.zeros((3, 3)), "", 0.0, 0.0, (0.0, 0.0), encoder=s_enc,
                                        encoder_harmonics=harmonics), angles)
    means = []
    for seed in range(400):
        table, t, errs = World(WorldSettings(), seed).turntable, 0.0, []
        for angle in angles:
            t += table.command(t, angle) + 1.0
            errs.append(((table.encoder_deg(t) - table.table_deg(t) + 180.0) % 360.0 - 180.0) * 3600.0)
        means.append(np.mean(errs))
    d2 = (np.array(means) - np.mean(means)) ** 2
    se = math.sqrt(np.var(d2) / d2.size)
    assert abs(d2.mean() - want) < 4.0 * se, (d2.mean(), want, se)

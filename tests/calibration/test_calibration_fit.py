"""The calibration fit (calibration.fit and its step modules) against the twin's truth.

The acceptance run (the ``acceptance`` fixture of tests/calibration/conftest.py) captures 8
turntable positions x 8 frames from a twin whose true head is off the nominal one by hand-made
offsets of the sizes the calibration is specified for, calibrates it from the nominal device and
compares with the truth. Runtime about 40 s (two cores, shared). The estimators of the fit are
also checked alone on synthetic data, and the bad captures (one position, no stars) are refused
with their reason.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from calibration.fit import CalibrationError, FitOptions, InseparableBiasError, calibrate_session, fit_archive_path
from calibration.gauge import GaugeInputs, cameras_in_camera_gauge, inclinometer_fit, turntable_axis
from calibration.lsq import estimate_noise
from calibration.model import StarObs, field_grid, model_error_arcsec, projection_sigma_arcsec
from calibration.session_data import read_session
from hil.device import load_device
from hil.frames import small_rotation
from hil.session import Session, SessionWriter


def test_noise_model_axis_and_inclinometer_estimators_on_synthetic_data():
    """Independent checks of three estimators on data with known answers:
    * noise model: residuals drawn with sigma^2 = (a s)^2 + c^2, a = 2, c = 0.03 px, 4000 stars:
      ML recovers a and c to 5 % (their relative sigma is ~1/sqrt(n) ~ 1.6 %, 3 sigma ~ 5 %);
    * turntable axis: attitudes R = R_z-turns about a tilted body axis n_B: n_B recovered to
      1e-12 (noise-free, exact least squares), and one attitude alone is reported as degenerate;
    * inclinometer: readings = tilt + b + M delta exactly: b and delta back to 1e-12 rad."""
    rng = np.random.default_rng(3)
    n = 4000
    s = rng.uniform(0.01, 0.08, n)
    sig = np.sqrt((2.0 * s) ** 2 + 0.03 ** 2)
    du, dv = rng.normal(0, sig), rng.normal(0, sig)
    obs = StarObs(np.zeros(n, int), np.zeros(n, int), np.zeros(n), np.zeros(n), s, np.tile([0, 0, 1.0], (n, 1)),
                  np.zeros(n, int), np.zeros(n))
    nm = estimate_noise(obs, du, dv, np.ones(n, bool), 1, 1.0)
    assert abs(nm.a[0] / 2.0 - 1) < 0.05 and abs(nm.c[0] / 0.03 - 1) < 0.05

    n_b = np.array([2e-4, -1e-4, 1.0])
    n_b /= np.linalg.norm(n_b)
    tilt_axis = small_rotation(np.cross([0, 0, 1.0], n_b) * 1.0)  # a fixed body tilt
    atts = np.array([small_rotation(n_b * t).T @ tilt_axis for t in np.radians(np.arange(0, 360, 45))])
    n_e, nb_fit, cond = turntable_axis(atts)
    assert np.allclose(nb_fit, n_b, atol=1e-12) and cond > 0.1
    assert turntable_axis(atts[:1])[2] < 1e-10

    b, delta = np.array([1e-4, -5e-5]), np.array([3e-6, 7e-6])
    m = atts[:, :2, :2]
    tilt = np.arcsin(atts[:, :2, 2]) + b + np.einsum("sij,j->si", m, delta)
    gi = GaugeInputs(tilt=tilt, encoder_deg=np.zeros(8), position=np.arange(8.0), tilt_reads=np.ones(8, int),
                     r_nom=np.eye(3)[None], gauge="cameras", fix_bias=False, reference_deg=None,
                     nominal_bias=np.zeros(2))
    b_fit, d_fit, _, _, used = inclinometer_fit(atts, gi)
    assert np.allclose(b_fit, b, atol=1e-12) and np.allclose(d_fit, delta, atol=1e-12) and used.all()


# -------------------------------------------------------------------------------- the fit
def _truth(acceptance):
    return Session(acceptance["folder"]).truth


@pytest.mark.slow  # the acceptance capture and calibration (session fixture)
def test_calibrated_model_error_against_the_true_model(acceptance):
    """The calibrated model's error against the true model <= 0.2" RMS over each field
    (the paper's calibration: 1.71" mean, section 2.2), and the predicted uncertainty within a
    factor 1.5 of the actual error.

    Both models are compared in the body frame with the azimuth about Z_B fixed the same way
    ("cameras" gauge, calibration.fit step 6: the true head's own azimuth reference is
    arbitrary), pixel by pixel on a 17 x 13 grid over each sensor. The predicted RMS comes from
    the covariance in that gauge. One realisation of the error over a field is a chi-square of
    few degrees of freedom (a handful of parameter modes per camera), so the factor 1.5 is
    checked on the RMS pooled over the three fields (~15 modes: a correct covariance falls
    outside [1/1.5, 1.5] with ~4 % probability) and each camera within a factor 2.2 (~1 %);
    the benchmark repeats it over seeds (RMS ratio 0.93 over 8 seeds x 3 cameras, measured).
    """
    res = acceptance["result"]
    cams, values, cov = res.gauge_view("cameras")
    true_cams, _ = cameras_in_camera_gauge(acceptance["true"].cameras, acceptance["nominal"].cameras)
    est = []
    for i, (c, t) in enumerate(zip(cams, true_cams)):
        u, v = field_grid(c, 17, 13)
        err = model_error_arcsec(c, t, u, v)
        pred = projection_sigma_arcsec(c, cov[i * 10:(i + 1) * 10, i * 10:(i + 1) * 10], u, v)
        est.append((float(np.sqrt(np.mean(err ** 2))), float(np.sqrt(np.mean(pred ** 2)))))
    for rms_err, rms_pred in est:
        assert rms_err <= 0.2
        assert 1 / 2.2 <= rms_err / rms_pred <= 2.2
    pooled = math.sqrt(sum(e * e for e, _ in est) / sum(p * p for _, p in est))
    assert 1 / 1.5 <= pooled <= 1.5
    # the nominal device, by contrast, is arcminutes off: the calibration did the work
    nom_cams, _ = cameras_in_camera_gauge(acceptance["nominal"].cameras, acceptance["nominal"].cameras)
    u, v = field_grid(nom_cams[0], 17, 13)
    assert np.sqrt(np.mean(model_error_arcsec(nom_cams[1], true_cams[1], u, v) ** 2)) > 60.0


@pytest.mark.slow  # the acceptance capture and calibration (session fixture)
def test_inclinometer_bias_and_its_uncertainty(acceptance):
    """The inclinometer biases within 0.5" (true 18", -27"), and within 4 of their own
    predicted sigmas (~0.15": 640 readings of 3.6", the plumb-line offset fitted alongside)."""
    res = acceptance["result"]
    true_b = np.array(_truth(acceptance)["inclinometer_bias_deg"]) * 3600.0
    assert np.allclose(true_b, [18.0, -27.0])
    for (est, sig), tb in zip(res.shared["bias_arcsec"], true_b):
        assert abs(est - tb) <= 0.5
        assert 0.05 < sig < 0.3 and abs(est - tb) <= 4.0 * sig
    # the calibrated device file carries it, with its 1-sigma
    dev = load_device(acceptance["device_path"])
    assert np.allclose(np.array(dev.inclinometer_bias_deg) * 3600, [b for b, _ in res.shared["bias_arcsec"]])
    assert np.allclose(np.array(dev.inclinometer["bias_sigma_deg"]) * 3600, [s for _, s in res.shared["bias_arcsec"]])


@pytest.mark.slow  # the acceptance capture and calibration (session fixture)
def test_residuals_sit_on_the_noise_floor_and_crossvalidate(acceptance):
    """Per camera the residuals sit on the noise model's floor: chi^2 per residual 1 within 0.1
    (the fitted parameters take p/n ~ 4 %, the noise estimate's own scatter ~2 % with ~1000
    stars per camera), and their RMS is 0.8-1.1 of the floor (the RMS of the per-star sigmas
    weights the faint stars more than the fit does); the normalised chi^2 of the whole fit is 1
    within 5 sqrt(2 / dof); outliers are few (<3 %: the same few stars, 0.3-0.5 px off in
    consecutive frames, pulled by neighbours the blend check does not know); the two halves (alternate
    positions) differ by what their covariances predict (pooled ratio within [0.5, 2], the same
    chi-square argument as the model error); the model choice kept k2 and p1, p2 out (the true
    lenses have neither: chi^2 reductions below the BIC thresholds)."""
    res = acceptance["result"]
    for name, st in res.stats.items():
        if not name.startswith("cam"):
            continue
        assert abs(st["chi2_per_residual"] - 1.0) < 0.1
        assert 0.8 < st["rms_px"] / st["noise_floor_px"] < 1.1
        assert st["outliers"] <= 0.03 * st["stars"]
        assert 0.03 < st["rms_px"] < 0.15
    fit = res.stats["fit"]
    assert abs(fit["chi2"] / fit["dof"] - 1.0) < 5 * math.sqrt(2.0 / fit["dof"])
    cv = res.crossval
    assert cv["ok"] and cv["split"] == "alternate positions"
    d2 = sum(c["rms_difference_arcsec"] ** 2 for c in cv["cameras"].values())
    p2 = sum(c["rms_predicted_arcsec"] ** 2 for c in cv["cameras"].values())
    assert 0.5 <= math.sqrt(d2 / p2) <= 2.0
    for c in res.tangential["cameras"].values():
        assert not c["k2"]["used"] and not c["tangential"]["used"]


@pytest.mark.slow  # the acceptance capture and calibration (session fixture)
def test_calibrated_device_solves_with_hil_solve(acceptance):
    """The device file the calibration writes loads and feeds hil.solve.Solver directly: a sample
    of the session solved with it fits its stars to the centroid noise (per-star residual RMS
    < 2.5": 0.06-0.1 px = 1-1.6" plus the solver's floor) and gives the true astronomic latitude
    to 5" (the sample's tilt is a mean of 10 readings: ~1.1" per axis); with the nominal device
    the same sample is off by arcminutes (mounts 3-6' and a 27" bias) or, as on this sample, its
    three fields do not fit one sky and its stars are not identified (never a fix near the truth)."""
    from hil.resolve import Resolver, solve_recorded
    from hil.solve import Solver

    session = Session(acceptance["folder"])
    sample = list(session.samples())[20]
    truth = session.truth
    fix = solve_recorded(Resolver(Solver(load_device(acceptance["device_path"])), track=False), session, sample)[2]
    assert fix.ok and fix.residual_rms_arcsec < 2.5
    assert abs(fix.lat_deg - truth["astronomic"]["lat_deg"]) * 3600 < 5.0
    nominal_fix = solve_recorded(Resolver(Solver(acceptance["nominal"]), track=False), session, sample)[2]
    if nominal_fix.ok:
        assert abs(nominal_fix.lat_deg - truth["astronomic"]["lat_deg"]) * 3600 > 30.0
    else:
        assert nominal_fix.reason.startswith("stars not identified"), nominal_fix.reason


@pytest.mark.slow  # the acceptance capture and calibration (session fixture)
def test_device_file_and_fit_archive(acceptance):
    """The calibrated device file: every camera has a sigma table whose projection RMS is the
    report's (in the reference gauge it carries the turntable zero's uncertainty, a few tenths of
    an arcsecond over 8 positions), the [turntable] zero is the reference (gauge "reference":
    the session has one) to 1e-3", and the [uncertainty] table holds the full covariance (37 x 37: ten
    parameters per camera and seven shared) that the fit archive also has. The archive is strict
    JSON (no NaN) and carries the verdict: PASS for this 8 x 8 capture of the specified offsets."""
    from calibration.report import summary

    res = acceptance["result"]
    dev = load_device(acceptance["device_path"])
    report = summary(json.loads(acceptance["fit_path"].read_text()))
    assert res.gauge == "reference"
    assert len(dev.tables["uncertainty"]["covariance"]) == 37 == len(res.names)
    for cam in dev.cameras:
        s = cam.extra["sigma"]
        assert 0.02 < s["projection_rms_arcsec"] < 1.0 and s["focal_length_mm"] > 0
        assert s["projection_rms_arcsec"] == pytest.approx(report["cameras"][cam.name]["projection_rms_arcsec"],
                                                           rel=1e-12)
    ref = json.loads((acceptance["folder"] / "session.json").read_text())["reference"]["azimuth_deg"]
    site = json.loads((acceptance["folder"] / "session.json").read_text())["site"]
    ref_astro = ref + site["dov_arcsec"][1] / 3600.0 * math.tan(math.radians(site["lat_deg"]))
    assert abs(dev.tables["turntable"]["zero_deg"] - ref_astro) * 3600 < 1e-3
    fit = json.loads(acceptance["fit_path"].read_text(), parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert fit["format"] == "celestial-hil calibration fit 1" and len(fit["stars"]["u"]) == len(res.stars)
    assert fit["verdict"]["verdict"] == "PASS" == report["verdict"]["verdict"], fit["verdict"]
    assert fit_archive_path(acceptance["device_path"]) == acceptance["fit_path"]


# ----------------------------------------------------------------------------- bad captures
def test_single_position_is_reported_not_fitted(one_position):
    """A capture at one turntable position is reported as unable to separate the
    inclinometer bias from the mounts (before any fitting), and the message says what to do."""
    with pytest.raises(InseparableBiasError, match="cannot be separated from a common tilt of the camera mounts") as e:
        calibrate_session(one_position)
    assert "--fix-bias" in str(e.value) and "30 deg" in str(e.value)


def test_single_position_with_fixed_bias_and_too_few_stars(one_position):
    """With the bias held (fix_bias) the same capture calibrates the cameras, keeps the device
    file's bias (0) and says so; asking for more stars than 8 frames hold (~100 per camera) is a
    CalibrationError naming the camera and the count."""
    res = calibrate_session(one_position, options=FitOptions(fix_bias=True, crossval=False))
    assert not res.bias_fitted and res.device.inclinometer_bias_deg == (0.0, 0.0)
    assert any("bias held" in w for w in res.warnings)
    assert all(10 < st["inliers"] for k, st in res.stats.items() if k.startswith("cam"))
    with pytest.raises(CalibrationError, match=r"camera cam0: only \d+ identified stars; at least 1000"):
        calibrate_session(one_position, options=FitOptions(fix_bias=True, min_stars_per_camera=1000))


def test_frames_without_stars(tmp_path, one_position):
    """A session whose frames hold no stars (lens cap on): every empty frame is counted per
    camera, and the fit stops with a message that names the cameras."""
    src = Session(one_position)
    folder = tmp_path / "blank"
    lines = list(src.samples())
    with SessionWriter(folder, device=src.device(), site=src.site, reference=src.reference) as w:
        for ln in lines:
            frames = {c: np.full((768, 1024), 1024, np.uint16) for c in ln.frames}
            w.append({k: v for k, v in ln.to_json().items() if k not in ("frames", "truth")}, frames)
    data = read_session(folder)
    assert data.empty_frames == {"cam0": 8, "cam1": 8, "cam2": 8} and len(data.samples) == 8
    with pytest.raises(CalibrationError, match="cam0, cam1, cam2 could not be plate-solved"):
        calibrate_session(folder, options=FitOptions(fix_bias=True), data=data)

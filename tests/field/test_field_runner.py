"""Field runner: plans and the combined estimate, live twin sessions, faults, Ctrl-C, disk checks.

The combined estimate is checked on synthetic fixes made with scipy's rotations (an independent
construction of the tilt error) and on short twin sessions against the twin's truth; the device
failures against counts derived here from the fault settings.
"""

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.base import DeviceSet
from field import plans
from field.console import render
from field.plans import PlanError, builtin_plan, builtin_plan_file, combine, load_plan_file, resolve_plan
from hil.session import encode_png
from calibration.model import calibration_tilt_arcsec
from field.runner import FieldRunError, RunConfig, replay_session, run_session
from field.twin import field_twin, run_twin_session
from field.recording import read_recording
from field.summary import RunningStats, read_fixes, write_summary
from field_records import check_records, check_summary
from hil import frames as fr
from hil.device import nominal_device, save_device
from hil.errors import SessionError
from hil.metrics import position_error_m
from hil.session import Session, read_frame
from calibration.session_data import tilt_weight
from mocks.twin import Faults

ARCSEC = math.pi / 648000.0
LAT, LON, A0 = 43.8458, 125.4045, 64.4367
M_PER_ARCSEC = 30.86  # eq. 13 for 1" of latitude at the site (computed in the paper-bias test below)


# ------------------------------------------------------------------------------ plans
def test_builtin_plans_share_samples_and_match_the_shipped_files():
    p = builtin_plan("four-position", 1002)
    assert [(s.turntable_deg, s.samples) for s in p.steps] == [(0.0, 251), (90.0, 251), (180.0, 250), (270.0, 250)]
    assert p.total_samples == 1002 and p.positions == (0.0, 90.0, 180.0, 270.0)
    for name in plans.BUILTIN_POSITIONS:
        shipped = load_plan_file(builtin_plan_file(name))
        assert shipped.steps == builtin_plan(name, 1000).steps  # the files are the built-ins at 1000 samples
    plan, angles = resolve_plan(None, 8)  # the default plan
    assert plan.name == plans.DEFAULT_PLAN == "four-position" and angles == [0, 0, 90, 90, 180, 180, 270, 270]


@pytest.mark.parametrize("spec,samples,match", [("five-position", 10, "unknown plan|neither"),
                                                ("four-position", 3, "samples >= 4"),
                                                ("reversal", 1.5, "integer")])
def test_bad_plans_are_refused(spec, samples, match):
    with pytest.raises(PlanError, match=match):
        resolve_plan(spec, samples)


# ----------------------------------------------------------------------- combined estimate
def synthetic(positions, n_per, bias_arcsec, noise_arcsec, seed=0, encoder=None):
    """Fixes of a head at (LAT, LON), X_B at azimuth A0 + theta, whose level frame is tilted by
    the inclinometer error b + noise: stars along X_B seen b_rho higher (a rotation of -b_rho
    about Y_a) and along Y_B b_tau higher (+b_tau about X_a), built with scipy's rotations."""
    rng = np.random.default_rng(seed)
    out = []
    for theta in positions:
        for _ in range(n_per):
            r = fr.itrs_to_level(math.radians(LAT), math.radians(LON), math.radians(A0 + theta))
            b = np.asarray(bias_arcsec) + rng.normal(0.0, noise_arcsec, 2)
            q = Rotation.from_rotvec(np.array([b[1], -b[0], 0.0]) * ARCSEC).as_matrix()
            lat, lon, az = fr.level_from_attitude(q @ r)
            enc = theta if encoder is None else theta + encoder(theta)
            out.append((math.degrees(lat), math.degrees(lon), math.degrees(az), theta, enc))
    return np.array(out).T


def vertical_error_arcsec(lat, lon):
    return float(np.degrees(np.arccos(np.clip(plans.up_vectors([lat], [lon]) @ plans.up_vectors([LAT], [LON])[0], -1, 1)))
                 [0] * 3600.0)


@pytest.mark.parametrize("positions", [(0.0, 180.0), (0.0, 90.0, 180.0, 270.0), (0.0, 90.0)])
def test_combined_estimate_cancels_the_bias(positions):
    bias, sigma, n = (4.9, -1.9), 3.6, 200
    lat, lon, az, pos, enc = synthetic(positions, n, bias, sigma)
    c = combine(lat, lon, az, pos, enc)
    # noise of the mean vertical and of the bias: sigma / sqrt(N) per axis (eq. 2; for 0/90 the
    # least-squares form has about sqrt(2) more) -> 5 such sigmas (times sqrt 2 for two axes)
    tol = 5.0 * math.sqrt(2.0) * sigma / math.sqrt(len(lat)) * (1.5 if positions == (0.0, 90.0) else 1.0)
    assert vertical_error_arcsec(c.lat_deg, c.lon_deg) < tol
    assert np.hypot(c.bias_arcsec[0] - bias[0], c.bias_arcsec[1] - bias[1]) < tol
    # tilt errors do not turn X_a seen from the true vertical; seen from the combined one, north
    # moves with its east error d_E by d_E tan(phi) (meridian convergence): that, to 0.005"
    up, up_c = plans.up_vectors([LAT], [LON])[0], plans.up_vectors([c.lat_deg], [c.lon_deg])[0]
    east = plans.east_north(up[None, :])[0][0]
    d_e = float((up_c - up) @ east) / ARCSEC
    az_err = ((c.azimuth0_deg - A0 + 180) % 360 - 180) * 3600
    assert az_err == pytest.approx(d_e * math.tan(math.radians(LAT)), abs=0.005)
    # each fix with the bias removed: its own noise only, 1.2533 sigma on average (Rayleigh mean)
    errs = [vertical_error_arcsec(a, b) for a, b in zip(c.corrected_lat_deg, c.corrected_lon_deg)]
    assert np.mean(errs) == pytest.approx(1.2533 * sigma, rel=0.1)  # 400+ draws: the mean to < 5 %, 2x margin


def test_single_position_keeps_the_bias():
    bias = (4.9, -1.9)
    lat, lon, az, pos, enc = synthetic((0.0,), 100, bias, 0.0)
    c = combine(lat, lon, az, pos, enc)
    assert c.bias_arcsec is None
    # no noise: the combined vertical is off by exactly the bias (first order, < 1e-3" of second order)
    assert vertical_error_arcsec(c.lat_deg, c.lon_deg) == pytest.approx(math.hypot(*bias), abs=1e-3)


def test_encoder_harmonics_cancel_over_four_positions_not_over_a_reversal():
    e1, e2, p1, p2 = 2.0, 0.5, 0.7, -1.2  # arcsec, radians: the twin's encoder error model
    enc = lambda th: (e1 * math.sin(math.radians(th) + p1) + e2 * math.sin(2 * math.radians(th) + p2)) / 3600.0  # noqa: E731
    four = combine(*synthetic((0.0, 90.0, 180.0, 270.0), 3, (0, 0), 0.0, encoder=enc)[:4],
                   synthetic((0.0, 90.0, 180.0, 270.0), 3, (0, 0), 0.0, encoder=enc)[4])
    rev = combine(*synthetic((0.0, 180.0), 3, (0, 0), 0.0, encoder=enc)[:4],
                  synthetic((0.0, 180.0), 3, (0, 0), 0.0, encoder=enc)[4])
    d = lambda a: ((a - A0 + 180) % 360 - 180) * 3600  # noqa: E731
    assert abs(d(four.azimuth0_deg)) < 1e-6  # harmonics 1 and 2 sum to zero over 0/90/180/270
    # over 0/180 harmonic 1 cancels, harmonic 2 is the same at both: A0 - e2 sin(p2) remains
    assert d(rev.azimuth0_deg) == pytest.approx(-e2 * math.sin(p2), abs=1e-6)


def test_outlying_fixes_are_rejected():
    lat, lon, az, pos, enc = synthetic((0.0, 180.0), 100, (3.0, 1.0), 1.0)
    lat = lat.copy()
    lat[[5, 50, 150]] += 100.0 / 3600.0  # three misidentified fixes, 100" off
    c = combine(lat, lon, az, pos, enc)
    assert sum(p.n_rejected for p in c.positions) >= 3 and not c.used[[5, 50, 150]].any()
    assert vertical_error_arcsec(c.lat_deg, c.lon_deg) < 5 * math.sqrt(2) * 1.0 / math.sqrt(197)


def test_combine_refuses_bad_input():
    with pytest.raises(ValueError, match="no solved fix"):
        combine([np.nan], [np.nan], [np.nan], [0.0])
    with pytest.raises(ValueError, match="one value per fix"):
        combine([1.0, 2.0], [1.0], [1.0], [0.0])


# ------------------------------------------------------------------------------ frames, twin
@pytest.mark.parametrize("mode", ["rle", "stored"])
@pytest.mark.parametrize("dtype", [np.uint16, np.uint8])
def test_png_frames_read_back_bit_for_bit(tmp_path, mode, dtype):
    img = np.random.default_rng(1).integers(0, np.iinfo(dtype).max, (31, 47), dtype=dtype)
    path = tmp_path / "f.png"
    path.write_bytes(encode_png(img, mode))
    back = read_frame(path)  # OpenCV's PNG decoder
    assert back.dtype == dtype and np.array_equal(back, img)


def test_calibration_tilt_of_a_turned_camera_cluster():
    nom = nominal_device()
    assert calibration_tilt_arcsec(nom, nom) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    # every camera's mount azimuth +20": the cluster turned about Z_B by +20" (A_i towards Y_B,
    # counter-clockwise seen from above); the solver with the nominal mounts sees the sky turned
    # back by 20" about the vertical, so no tilt and an azimuth change of -20"
    true = nom.with_cameras([c.with_(azimuth_deg=c.azimuth_deg + 20 / 3600) for c in nom.cameras])
    rho, tau, d_az = calibration_tilt_arcsec(nom, true)
    assert abs(rho) < 1e-6 and abs(tau) < 1e-6 and d_az == pytest.approx(-20.0, abs=1e-3)


def test_paper_world_has_the_papers_fixed_error():
    # the world's fixed errors, predicted from the model of field.plans eq. (1) with the twin's
    # drawn calibration: vertical error = rotate(bias + calibration) - deflection-data error
    twin = field_twin(1)
    m = position_error_m(twin.world.site.lat_deg, 0, twin.world.site.lat_deg + 1 / 3600, 0, 201.0)
    assert m == pytest.approx(M_PER_ARCSEC, abs=0.01)
    b = np.array(twin.draws.tilt_bias_deg) * 3600
    c_rho, c_tau, d_az = calibration_tilt_arcsec(twin.nominal, twin.true_device)
    a = math.radians(twin.world.reference_azimuth()["azimuth_deg"])
    rho, tau = b[0] + c_rho, b[1] + c_tau
    east, north = rho * math.sin(a) - tau * math.cos(a), rho * math.cos(a) + tau * math.sin(a)
    e_xi, e_eta = twin.draws.deflection_error_arcsec
    assert (e_xi, e_eta) == (0.659, 0.663)  # the budget's means (Table 1 item A)
    d_e, d_n = east - e_eta, north - e_xi
    assert math.hypot(d_e, d_n) * m == pytest.approx(163.0, abs=0.01)  # paper section 5, run 2
    assert abs(d_e * math.tan(math.radians(twin.world.site.lat_deg)) + d_az) == pytest.approx(3.5, abs=1e-6)
    with pytest.raises(ValueError, match="bias must be"):
        field_twin(1, bias="huge")


# ------------------------------------------------------------------------ twin sessions
@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A 40-sample four-position twin session taken with the command line (hil field run)."""
    from typer.testing import CliRunner

    from hil.cli.field_app import field_app

    out = tmp_path_factory.mktemp("field") / "s"
    r = CliRunner().invoke(field_app, ["run", "--out", str(out), "--samples", "40", "--seed", "3",
                                       "--frames-every", "20", "--no-live", "--json"])
    assert r.exit_code == 0, r.output
    return out, json.loads(r.stdout.strip().splitlines()[-1])


def test_session_folder_and_combined_estimate(session):
    out, s = session
    assert s["samples_recorded"] == 40 and s["fixes_solved"] == 40 and s["run"]["stopped"] == ""
    lines = [json.loads(t) for t in (out / "samples.jsonl").read_text().splitlines()]
    fixes = read_fixes(out / "fixes.jsonl")
    assert [x["sample"] for x in lines] == list(range(40)) == [f["sample"] for f in fixes]
    assert [x["plan_turntable_deg"] for x in lines] == [0.0] * 10 + [90.0] * 10 + [180.0] * 10 + [270.0] * 10
    assert all(abs(((x["turntable_deg"] - x["plan_turntable_deg"] + 180) % 360) - 180) < 0.01 for x in lines)
    # the first sample is tracked from the site and reference azimuth of session.json (hil.resolve)
    assert all(x["tilt_n"] == 10 for x in lines) and all(f["mode"] == "tracking" for f in fixes)
    # the recording holds every sample, each scalar equal to the one recomputed from the files,
    # and the frames of every 20th sample (--frames-every 20); the summary counts the same
    held = check_records(out)
    assert held["recording"] == set(range(40)) and check_summary(out, held)["records"]["recording"]["samples"] == 40
    rec = read_recording(out / "session.rrd")
    assert all(rec[f"cameras/{c}/image"]["sample"].tolist() == [0, 20] for c in ("cam0", "cam1", "cam2"))
    assert (out / "fig9_position_error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    c = s["combined"]
    # bias estimate = true residual bias + the calibration's bias equivalent (field.plans); per
    # fix the tilt noise is 3.6"/sqrt(10) = 1.14" per axis, over 40 fixes 0.18": 5 sigma = 0.9",
    # plus 0.3" for the calibration equivalent's uniform-grid approximation
    twin = field_twin(3)
    c_rho, c_tau, _ = calibration_tilt_arcsec(twin.nominal, twin.true_device)
    want = np.array(c["true_residual_bias_arcsec"]) + (c_rho, c_tau)
    assert np.hypot(*(np.array(c["bias_arcsec"]) - want)) < 1.2
    # the plumb line of the combined estimate: the same 0.18" per axis -> 1.2" (37 m) at most
    assert c["errors"]["astronomic_position_m"] < 1.2 * M_PER_ARCSEC
    assert s["per_fix"]["overall"]["fixes"] == 40 and set(s["per_fix"]["positions"]) == {"0", "90", "180", "270"}
    text = (out / "summary.txt").read_text()
    assert "combined estimate" in text and f"{c['errors']['geodetic_position_m']:.1f} m" in text


def test_a_field_session_is_weighted_by_its_tilt_n_in_the_calibration(session):
    """The calibration weights each sample's inclinometer rows by the readings averaged into its
    tilt (calibration.session_data.tilt_weight): a field session's are the runner's 10."""
    out, _ = session
    lines = list(Session(out).samples())
    assert len(lines) == 40 and [tilt_weight(ln) for ln in lines] == [10] * 40


def test_report_rebuilds_the_same_summary(session, tmp_path):
    from typer.testing import CliRunner

    from hil.cli.field_app import field_app

    out, s = session
    again = write_summary(out, dest=tmp_path)
    for key in ("per_fix", "corrected", "combined"):
        assert json.dumps(again[key], sort_keys=True) == json.dumps(s[key], sort_keys=True)
    r = CliRunner().invoke(field_app, ["report", str(out)])
    assert r.exit_code == 0 and f"{s['combined']['errors']['geodetic_position_m']:.1f} m" in r.stdout
    r = CliRunner().invoke(field_app, ["report", str(tmp_path / "nothing")])
    assert r.exit_code == 2 and "not a session folder" in r.output


def test_a_summary_without_figures_has_the_same_numbers(session, tmp_path):
    """``figures=False`` (``hil field run --no-figures``): no PNG is drawn, summary.json and the
    table say so, and the counts and errors are those of the summary with its figures."""
    out, s = session
    bare = write_summary(out, dest=tmp_path, figures=False)
    assert bare["figures"] == [] and "--no-figures" in bare["figures_not_drawn"] and not list(tmp_path.glob("*.png"))
    written, drawn = (json.loads((d / "summary.json").read_text()) for d in (tmp_path, out))
    assert written["figures_not_drawn"] == bare["figures_not_drawn"] and drawn["figures"]
    for key in ("samples_recorded", "fix_records", "fixes_solved", "lost", "per_fix", "corrected", "combined"):
        assert written[key] == drawn[key], key
    assert f"figures: {bare['figures_not_drawn']}" in (tmp_path / "summary.txt").read_text()


def test_single_position_plan_lands_in_the_papers_range(tmp_path):
    # the paper's plan on the paper's world: 163 m / 3.5" fixed (test above) plus each fix's own
    # error (tilt noise 1.14" per axis, centroids): the paper's range for M, 160-190 m and 3-8"
    res = run_twin_session(tmp_path / "p", seed=1, config=RunConfig(samples=150, plan="single", frame_every=0, figures=False))
    pf = res.summary["per_fix"]["overall"]
    assert 160.0 <= pf["geodetic_position_m"]["mean"] <= 190.0
    assert 3.0 <= pf["geodetic_azimuth_arcsec"]["mean"] <= 8.0
    assert res.summary["combined"]["bias_arcsec"] is None


def test_replay_reproduces_the_fixes_and_applies_a_new_bias(session, tmp_path):
    out, s = session
    replay_session(out, out=tmp_path / "r1")
    a, b = read_fixes(out / "fixes.jsonl"), read_fixes(tmp_path / "r1" / "fixes.jsonl")
    # same frames (lossless PNG), same lines (exact JSON floats), same priors: the same fixes
    assert [f["astronomic"] for f in a] == [f["astronomic"] for f in b]
    dev = Session(out).device().with_bias((10.0 / 3600.0, 0.0))  # a "calibrated" device: +10" on rho
    save_device(dev, tmp_path / "cal.toml")
    s2 = replay_session(out, tmp_path / "cal.toml", out=tmp_path / "r2")
    # the reading minus the new bias: the estimated residual bias drops by the same 10" (noise
    # is the same draws, so only the linearisation differs: 0.05")
    d = np.array(s2["combined"]["bias_arcsec"]) - np.array(s["combined"]["bias_arcsec"])
    assert d == pytest.approx([-10.0, 0.0], abs=0.05)


def test_device_failures_are_recorded_counted_and_recovered(tmp_path):
    # every 71st inclinometer read (10 reads a sample), every 9th trigger of cam1, every 11th met read
    faults = Faults(timeout_every={"inclinometer": 71, "cam1": 9, "met": 11})
    n = 30
    res = run_twin_session(tmp_path / "f", seed=2, faults=faults, config=RunConfig(samples=n, plan="reversal", figures=False))
    # expected from the counters: a failed read is left out of the sample's average of 10
    # (drivers.base.Inclinometer.read_average), which keeps the other 9
    incl = {(c - 1) // 10 for c in range(71, 10 * n + 1, 71)}
    cam = {k for k in range(n) if (k + 1) % 9 == 0}  # one trigger a sample
    met = {k for k in range(n) if (k + 1) % 11 == 0}
    assert incl == {7, 14, 21, 28}
    assert res.recorded == n  # nothing recorded is lost
    lines = [json.loads(t) for t in (tmp_path / "f" / "samples.jsonl").read_text().splitlines()]
    assert {x["sample"] for x in lines if x["tilt_deg"] is None} == set()
    assert {x["sample"] for x in lines if x.get("tilt_n") == 9} == incl
    assert all(any("9 of 10 readings" in e for e in lines[k]["errors"]) for k in incl)
    assert {x["sample"] for x in lines if x["met"] is None} == met
    assert {x["sample"] for x in lines if x["frames"]["cam1"] is None} == cam
    s = res.summary
    assert s["device_errors"]["errors"] == {"cam1": len(cam), "met": len(met)}
    assert s["device_errors"]["reconnects"] == s["device_errors"]["errors"]  # each failure reconnects
    # without weather a sample cannot be solved; with two cameras it still is
    assert s["lost"]["total"] == len(met) == n - res.solved
    assert s["lost"]["by_reason"] == {"met failed": len(met)}


class ScheduledAgs:
    """An AGS emulator whose faults follow the twin's world time (sample k is taken at world time
    k + 0.21 s: the first move and its settling), so they hit the same samples every run:
    garbled answers in samples 5-7, the sensor off the line in sample 11."""

    def __new__(cls, world, **kw):
        from mocks import serial_emulators as se

        class _Ags(se.AgsEmulator):
            def sample(self):
                return int(world.clock.seconds())

            def receive(self, data, now, out):
                if 5 <= self.sample() <= 7:
                    self.inject("garble")
                else:
                    self.clear("garble")
                if self.sample() == 11 and not getattr(self, "dropped", False):
                    self.dropped = True
                    self.epoch += 1  # the line drops: open ports fail
                super().receive(data, now, out)

            def is_down(self, now):
                return self.sample() == 11

        return _Ags(lambda: world.state(world.clock.now()).tilt_deg, **kw)


def test_failing_serial_inclinometer_through_the_emulator(tmp_path):
    from drivers.inclinometer_ascii import AgsInclinometer
    from mocks import serial_emulators as se

    twin = field_twin(1)
    sim = twin.devices()
    emu = ScheduledAgs(twin.world, bias_deg=twin.true_device.inclinometer_bias_deg)
    url = se.register("field-incl", emu)
    inc = AgsInclinometer("inclinometer", url, attempts=2, backoff_s=0.01)
    inc.connect()
    devices = DeviceSet(cameras=sim.cameras, inclinometer=inc, met=sim.met, turntable=sim.turntable, clock=sim.clock)
    try:
        res = run_session(devices, tmp_path / "e", device=twin.nominal, site=twin.site_info(),
                          reference=twin.reference_info(), truth_source=twin,
                          config=RunConfig(samples=16, plan="single", tilt_reads=2, figures=False))
    finally:
        inc.close()
        se.unregister("field-incl")
    lines = [json.loads(t) for t in (tmp_path / "e" / "samples.jsonl").read_text().splitlines()]
    failed = [x["sample"] for x in lines if x["tilt_deg"] is None]
    # garbled: ProtocolError after both attempts (5-7); off the line: the read and the
    # reconnect fail (11); the next read finds the port closed and the reconnect works (12)
    assert failed == [5, 6, 7, 11, 12]
    errs = {x["sample"]: " | ".join(x["errors"]) for x in lines if x["sample"] in failed}
    assert all("ProtocolError" not in errs[k] and "not an AGS X/Y answer" in errs[k] for k in (5, 6, 7))
    assert "reconnect failed" in errs[11] and "inclinometer: reconnected" in errs[12]
    assert res.recorded == 16 and res.summary["device_errors"]["errors"] == {"inclinometer": 5}
    assert res.summary["lost"]["by_reason"] == {"inclinometer failed": 5} and res.solved == 11


def test_ctrl_c_ends_cleanly_with_a_summary(tmp_path):
    def interrupt(result, line, fix):
        if line["sample"] == 11:
            raise KeyboardInterrupt

    res = run_twin_session(tmp_path / "c", seed=1, on_sample=interrupt, config=RunConfig(samples=200, plan="single", figures=False))
    assert res.interrupted and res.stopped.startswith("interrupted")
    lines = (tmp_path / "c" / "samples.jsonl").read_text().splitlines()
    # the samples already taken are written (queue of 6) and every line is whole
    assert 12 <= len(lines) <= 12 + 6 + 1 and [json.loads(t)["sample"] for t in lines] == list(range(len(lines)))
    s = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert s["samples_recorded"] == len(lines) and s["run"]["interrupted"] is True


def test_unwritable_folder_and_full_disk_are_caught_before_the_first_sample(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    twin = field_twin(1)
    with pytest.raises(SessionError, match="not writable"):
        run_session(twin.devices(), blocker / "s", device=twin.nominal, config=RunConfig(samples=5))
    full = lambda path: type("U", (), {"free": 10 * 2**20})()  # noqa: E731  10 MB free
    with pytest.raises(FieldRunError, match="not enough free disk space"):
        run_session(twin.devices(), tmp_path / "s", device=twin.nominal, config=RunConfig(samples=5), disk_usage=full)
    assert twin.world.clock.seconds() == 0.0  # no device was read: world time never moved
    assert not (tmp_path / "s" / "samples.jsonl").exists()


def test_disk_filling_up_stops_the_run_with_what_was_recorded_intact(tmp_path):
    calls = {"n": 0}
    per_sample = 3 * 1024 * 768 * 2

    def shrinking(path):  # room for the preflight, then the disk fills by one sample a call
        calls["n"] += 1
        return type("U", (), {"free": 64 * 2**20 + per_sample * (40 - calls["n"]) if calls["n"] > 1 else 10**12})()

    res = run_twin_session(tmp_path / "d", seed=1, disk_usage=shrinking, config=RunConfig(samples=60, plan="single", figures=False))
    assert "disk nearly full" in res.stopped
    lines = [json.loads(t) for t in (tmp_path / "d" / "samples.jsonl").read_text().splitlines()]
    # the writer's k-th check sees 40 - (k + 1) samples of room above the reserve: it writes while
    # that is >= 1 sample, i.e. 38 samples, each line whole with all its frames
    assert len(lines) == res.recorded == 38
    assert all((tmp_path / "d" / p).exists() for x in lines for p in x["frames"].values())
    assert json.loads((tmp_path / "d" / "summary.json").read_text())["samples_recorded"] == 38


def test_console_view_shows_fix_errors_and_devices():
    from rich.console import Console

    from hil.solve import Fix

    stats = RunningStats({"lat_deg": LAT, "lon_deg": LON, "height_m": 201.0, "dov_arcsec": [0.0, 0.0]},
                         {"azimuth_deg": A0}, devices=["cam0", "inclinometer"])
    fix = Fix(ok=True, sample=3, utc="2014-10-10T14:00:03.075Z", lat_deg=LAT, lon_deg=LON, azimuth_deg=A0,
              geodetic={"lat_deg": LAT + 10 / 3600, "lon_deg": LON, "azimuth_deg": A0 + 2 / 3600}, stars_used=12,
              residual_rms_arcsec=0.8, mode="tracking")
    row = stats.update({"sample": 3, "turntable_deg": 0.0, "plan_turntable_deg": 0.0,
                        "errors": ["inclinometer: inclinometer (sim://x): read: no answer", "inclinometer: reconnected"]},
                       fix)
    assert row["position_m"] == pytest.approx(10 * M_PER_ARCSEC, rel=2e-3) and row["azimuth_arcsec"] == pytest.approx(2.0)
    con = Console(record=True, width=140)
    con.print(render(stats))
    text = con.export_text()
    assert "43.8485778" in text and "308.6 m" in text and "2.00\"" in text and "recovered" in text


@pytest.mark.parametrize("args,message", [(["--fault", "nonsense"], "expected KEY=VALUE"),
                                          (["--fault", "no_such_fault=1"], "unknown fault"),
                                          (["--bias", "huge"], "--bias 'huge'"),
                                          (["--plan", "five-position"], "neither a built-in plan"),
                                          (["--rate", "0"], "rate must be in")])
def test_command_line_refuses_bad_input_with_exit_code_2(tmp_path, args, message):
    from typer.testing import CliRunner

    from hil.cli.field_app import field_app

    r = CliRunner().invoke(field_app, ["run", "--out", str(tmp_path / "x"), "--no-live", *args])
    assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output
    assert not (tmp_path / "x" / "samples.jsonl").exists()


def test_the_live_view_scores_with_the_summarys_scorer():
    """RunningStats (the live view and the recording's error scalars) scores each fix with the
    summary's hil.score.Scorer: on a twin session against the truth, and says so."""
    from hil.score import Scorer
    from hil.solve import Fix

    site = {"lat_deg": 43.8, "lon_deg": 125.4, "height_m": 200.0, "dov_arcsec": [3.0, -2.0]}
    ref = {"azimuth_deg": 64.0, "kind": "geodetic"}
    truth = {"site": {"lat_deg": 43.8004, "lon_deg": 125.3997, "height_m": 201.0},
             "astronomic": {"lat_deg": 43.8012, "lon_deg": 125.3990}, "azimuth_deg": 64.0011,
             "azimuth_geodetic_deg": 64.0004}
    geo = {"lat_deg": 43.80045, "lon_deg": 125.39975, "azimuth_deg": 154.0009}
    line = {"sample": 7, "turntable_deg": 90.0003, "plan_turntable_deg": 90.0,
            "truth": {"azimuth_deg": 154.0015, "azimuth_geodetic_deg": 154.0008}}
    fix = Fix(ok=True, sample=7, lat_deg=43.8, lon_deg=125.4, azimuth_deg=154.0, geodetic=geo)
    scorer = Scorer.for_run(site, ref, truth)
    stats = RunningStats(site, ref, scorer=scorer)
    assert stats.update(line, fix) == scorer.one(geo, line) and stats.label == "against the twin's truth"
    from rich.console import Console

    con = Console(record=True, width=140)
    con.print(render(stats))
    assert "against the twin's truth" in con.export_text()
    assert RunningStats(site, ref).label == "against the surveyed reference"


def test_the_recording_logs_the_azimuth_at_turntable_0_and_its_deviation(session):
    """fix/azimuth0_deg (the fix's azimuth minus its turntable angle) stays put while
    fix/azimuth_deg turns with the table; fix/azimuth0_deviation_arcsec is each value minus the
    running median of those before and with it (field.recording), read back from the file."""
    from field.recording import AZIMUTH0_DEVIATION, azimuth0_deviation_arcsec

    out, _ = session
    rec = read_recording(out / "session.rrd")
    lines = {x["sample"]: x for x in (json.loads(t) for t in (out / "samples.jsonl").read_text().splitlines())}
    a0, raw = rec["fix/azimuth0_deg"], rec["fix/azimuth_deg"]
    assert a0["sample"].tolist() == raw["sample"].tolist() == list(range(40))
    for k, v, az in zip(a0["sample"].tolist(), a0["values"], raw["values"]):
        assert v == (az - lines[k]["turntable_deg"]) % 360.0  # float64 both ways: equal
    # the raw azimuth spans the four positions (270 deg); at turntable 0 the fixes agree within
    # the per-fix azimuth errors of this twin: the bias's +-10" per position (fig10) plus 5 sigma
    # of 1" of per-fix noise: well inside 60"
    assert np.ptp(raw["values"]) > 260.0
    assert 3600.0 * np.ptp(a0["values"]) < 60.0
    dev = rec[AZIMUTH0_DEVIATION]
    assert dev["sample"].tolist() == list(range(40))
    want = [azimuth0_deviation_arcsec(a0["values"][:i + 1]) for i in range(40)]
    assert np.allclose(dev["values"], want, rtol=0, atol=1e-9) and dev["values"][0] == 0.0
    assert abs(dev["values"][-1] - 3600.0 * (a0["values"][-1] - np.median(a0["values"]))) < 1e-6

"""The twin's world: site and deflection, platform attitude, turntable, weather, clock, EOP.

Frames are checked against this file's own implementation of docs/conventions.md (not hil.frames).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from datetime import timedelta

import numpy as np
import pytest

from mocks.world import (CHANGCHUN, PlatformModel, Site, TurntableModel, WeatherModel, World, WorldClock,
                         WorldSettings)

ARCSEC = math.pi / (180 * 3600)


from reference_frames import body_to_level as _body_to_level  # noqa: E402
from reference_frames import enu_rows as _enu_rows  # noqa: E402
from reference_frames import rz as _rz  # noqa: E402


def _flat(**platform):
    """A still world whose platform has the given PlatformModel fields."""
    base = WorldSettings().still()
    return replace(base, platform=replace(base.platform, **platform))


# ---------------------------------------------------------------------------------- site
def test_default_site_is_the_papers_field_site():
    s = WorldSettings()
    assert s.site.lat_deg == pytest.approx(43 + 50 / 60 + 45 / 3600, abs=1e-12)
    assert s.site.lon_deg == pytest.approx(125 + 24 / 60 + 16 / 3600, abs=1e-12)
    assert s.site.height_m == 201.0 and s.azimuth0_deg == 64.4367
    assert s.start_utc == "2014-10-10T14:00:00Z"


def test_default_time_is_night_at_the_site():
    """Skyfield's Sun at 2014-10-10T14:00Z (22:00 local) from Changchun: below -18 deg
    (astronomical night) for the first hour of the session."""
    from pathlib import Path

    import skyfield_data
    from skyfield.api import load, load_file, wgs84

    eph = load_file(str(Path(skyfield_data.get_skyfield_data_path()) / "de421.bsp"))
    ts = load.timescale(builtin=True)
    obs = eph["earth"] + wgs84.latlon(CHANGCHUN.lat_deg, CHANGCHUN.lon_deg, elevation_m=CHANGCHUN.height_m)
    for minutes in (0, 30, 60):
        alt = obs.at(ts.utc(2014, 10, 10, 14, minutes)).observe(eph["sun"]).apparent().altaz()[0]
        assert alt.degrees < -18.0


@pytest.mark.parametrize("lat, lon", [(-33.9, 18.4), (-45.0, -70.0), (35.0, -106.0)])
def test_a_world_moved_to_another_site_starts_at_night_there(lat, lon):
    """site_settings keeps the paper's local mean time: Skyfield's Sun from the new site is below
    -18 deg (astronomical night) for the first hour of the session (the October night is long
    enough at these latitudes; one at 69 N in June would have none)."""
    from pathlib import Path

    import skyfield_data
    from skyfield.api import load, load_file, wgs84

    from hil.timescale import as_utc
    from mocks.world import site_settings

    settings = site_settings(Site(lat, lon, 50.0))
    start = as_utc(settings.start_utc)
    eph = load_file(str(Path(skyfield_data.get_skyfield_data_path()) / "de421.bsp"))
    ts = load.timescale(builtin=True)
    obs = eph["earth"] + wgs84.latlon(lat, lon, elevation_m=50.0)
    for minutes in (0, 30, 60):
        t = ts.from_datetime(start + timedelta(minutes=minutes))
        assert obs.at(t).observe(eph["sun"]).apparent().altaz()[0].degrees < -18.0
    assert site_settings().start_utc == WorldSettings().start_utc  # the paper's site: the paper's night


def test_astronomic_position_from_deflection():
    """Phi = phi + xi, Lambda = lambda + eta / cos(phi); inverted by the paper's eq. 11 to
    rounding (1e-12 deg)."""
    for lat, lon, xi, eta in ((43.8, 125.4, 2.5, -3.0), (-60.0, -70.0, -15.0, 40.0), (10.0, 359.0, 0.0, 0.0)):
        s = Site(lat, lon, 100.0, xi, eta)
        phi = s.astronomic_lat_deg - xi / 3600
        lam = s.astronomic_lon_deg - eta / 3600 / math.cos(math.radians(phi))
        assert abs(phi - lat) < 1e-12 and abs(lam - lon) < 1e-12


@pytest.mark.parametrize("kwargs,what", [({"lat_deg": 95.0}, "site.lat_deg"), ({"xi_arcsec": float("nan")}, "site.xi_arcsec"),
                                         ({"height_m": 1e5}, "site.height_m")])
def test_bad_site_is_named(kwargs, what):
    base = dict(lat_deg=40.0, lon_deg=10.0, height_m=0.0)
    with pytest.raises(ValueError, match=what):
        Site(**{**base, **kwargs})


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="world.clock"):
        WorldSettings(clock="slow")
    with pytest.raises(ValueError, match="world.eop"):
        WorldSettings(eop="guess")
    with pytest.raises(ValueError, match="weather.pressure_hpa"):
        WeatherModel(pressure_hpa=-1.0)
    with pytest.raises(ValueError, match="TurntableModel.max_speed_deg_s"):
        TurntableModel(max_speed_deg_s=0.0)
    with pytest.raises(ValueError, match="'Z' suffix"):
        WorldSettings(start_utc="2014-10-10 14:00")


# ------------------------------------------------------------------------------ attitude
def test_state_matrices_follow_conventions():
    """At random times and table angles: R_B^a = R_B^a(rho, tau) of docs/conventions.md, X_a is the
    horizontal projection of X_B at azimuth A, and R_ITRS^B = R_ENU^B R_ITRS^ENU(Phi, Lambda):
    all to 1e-14 (rounding of products of a few rotations)."""
    w = World(seed=3)
    rng = np.random.default_rng(0)
    lat, lon = math.radians(w.site.astronomic_lat_deg), math.radians(w.site.astronomic_lon_deg)
    for k in range(10):
        w.clock.sleep(rng.uniform(1, 400))
        w.turntable.command(w.clock.seconds(), rng.uniform(0, 360))
        w.clock.sleep(rng.uniform(0, 40))
        st = w.now()
        rho, tau = np.radians(st.tilt_deg)
        assert np.abs(st.body_to_level - _body_to_level(rho, tau)).max() < 1e-14
        r_enu_a = _rz(math.pi / 2 - math.radians(st.azimuth_deg))
        assert np.abs(st.body_to_level - r_enu_a @ st.enu_to_body.T).max() < 1e-14
        assert np.abs(st.itrs_to_body - st.enu_to_body @ _enu_rows(lat, lon)).max() < 1e-14
        xb_enu = st.enu_to_body[0]
        assert math.degrees(math.atan2(xb_enu[0], xb_enu[1])) % 360 == pytest.approx(st.azimuth_deg, abs=1e-12)
        assert math.degrees(math.asin(xb_enu[2])) == pytest.approx(st.tilt_deg[0], abs=1e-14)
        # geodetic azimuth (eq. 12)
        geo = st.azimuth_deg - w.site.eta_arcsec * math.tan(math.radians(w.site.lat_deg)) / 3600
        assert (st.azimuth_geodetic_deg - geo + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-12)


def test_tilt_follows_the_turntable_axis_as_it_turns():
    """Axis tilt (6", -4") and head tilt (20", -15") on a still platform: at table angle theta
    rho = rho_ax cos(theta) - tau_ax sin(theta) + rho_p, tau = rho_ax sin(theta) + tau_ax cos(theta)
    + tau_p, and A = A0 + theta. These are first order in the tilts; the neglected products of
    two tilts are (25" * 1.2e-4 rad) ~ 3e-3" at most, so the tolerance is 5e-3"."""
    w = World(_flat())
    ax, ay = w.settings.turntable.axis_tilt_arcsec
    px, py = w.settings.platform.tilt_arcsec
    for theta in np.arange(0.0, 360.0, 22.5):
        r = w.enu_to_body(0.0, theta_deg=theta)
        (rho, tau), az, _ = w.attitude(r)
        c, s = math.cos(math.radians(theta)), math.sin(math.radians(theta))
        assert rho * 3600 == pytest.approx(ax * c - ay * s + px, abs=5e-3)
        assert tau * 3600 == pytest.approx(ax * s + ay * c + py, abs=5e-3)
        assert ((az - w.settings.azimuth0_deg - theta + 180) % 360 - 180) * 3600 == pytest.approx(0.0, abs=5e-3)


def test_drift_and_vibration():
    """Drift only: after an hour the head has turned by |(0.6, -0.4, 0.2)| = 0.748" exactly.
    Vibration only: never more than the amplitudes allow (sum over frequencies, 3 axes), and
    it averages out over 100 s (mean below 1 % of the amplitude)."""
    w = World(_flat(tilt_arcsec=(0.0, 0.0), drift_arcsec_per_hour=(0.6, -0.4, 0.2)))
    rot = w.platform_rotation(3600.0)
    skew = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]]) / 2
    angle = math.degrees(math.asin(float(np.linalg.norm(skew)))) * 3600  # accurate at small angles
    assert angle == pytest.approx(math.sqrt(0.36 + 0.16 + 0.04), abs=1e-6)
    amps = (0.02, 0.02, 0.01)
    w = World(_flat(vibration_arcsec=amps), seed=4)
    t = np.linspace(0, 100, 20001)
    offs = np.array([[w.platform_rotation(x)[2, 1], w.platform_rotation(x)[0, 2]] for x in t[::10]]) / ARCSEC
    limit = np.sqrt(3) * 2 * max(amps) + 1e-9
    assert np.abs(offs).max() <= limit
    assert np.abs(offs.mean(axis=0)).max() < 0.01 * 0.02 * 2


# ------------------------------------------------------------------------------ turntable
def test_trapezoidal_move_timing_and_positions():
    """10 deg/s, 20 deg/s^2: a 90 deg move accelerates for 0.5 s (2.5 deg) and lasts
    90 / 10 + 10 / 20 = 9.5 s (less the half backlash the motor starts ahead); a 1 deg move is
    triangular, 2 sqrt(1 / 20) = 0.447 s. Positions to 1e-9 deg."""
    w = World(_flat())
    tt = w.turntable
    b = w.settings.turntable.backlash_arcsec / 3600
    d = 90.0 - b / 2
    duration = tt.command(0.0, 90.0)
    assert duration == pytest.approx(d / 10 + 10 / 20, abs=1e-12)
    m0 = b / 2
    assert tt.motor_deg(0.25) == pytest.approx(m0 + 0.5 * 20 * 0.25 ** 2, abs=1e-9)
    assert tt.motor_deg(0.5 + 2.0) == pytest.approx(m0 + 2.5 + 20.0, abs=1e-9)
    assert tt.moving(duration - 1e-3) and not tt.moving(duration + 1e-9)
    assert tt.motor_deg(duration + 5) == pytest.approx(90.0, abs=1e-9)
    t1 = duration + 5
    d1 = tt.command(t1, 91.0)
    assert d1 == pytest.approx(2 * math.sqrt(1.0 / 20), abs=1e-12)
    # the shorter way: 91 -> 350 goes down through 0 (119 deg), not up (241 deg)
    t2 = t1 + d1 + 1
    d2 = tt.command(t2, 350.0)
    assert d2 == pytest.approx(101.0 / 10 + 0.5, abs=1e-12)
    assert tt.motor_deg(t2 + d2) == pytest.approx(-10.0, abs=1e-9)


def test_backlash_leaves_the_table_half_the_dead_band_behind():
    """Backlash b = 3": after a move up the table is b/2 below the motor's target, after a move
    down b/2 above; while the motor takes up the slack the table does not move."""
    w = World(_flat())
    tt = w.turntable
    b = w.settings.turntable.backlash_arcsec / 3600
    t = tt.command(0.0, 90.0) + 1
    assert tt.table_deg(t) == pytest.approx(90.0 - b / 2, abs=1e-12)
    t0 = t
    t = t0 + tt.command(t0, 80.0) + 1
    assert tt.table_deg(t) == pytest.approx(80.0 + b / 2, abs=1e-12)
    # 3 ms into the reversal the motor has moved 0.5 * 20 * 0.003^2 deg = 0.32" < b: the table
    # has not moved yet
    assert tt.motor_deg(t0 + 0.003) == pytest.approx(90.0 - 0.5 * 20 * 0.003 ** 2, abs=1e-12)
    assert tt.table_deg(t0 + 0.003) == pytest.approx(90.0 - b / 2, abs=1e-12)


def test_encoder_resolution_and_periodic_error():
    """Encoder with no quantisation: over 36 table positions 10 deg apart, the error
    (encoder - table) is a first harmonic of 2.0" and a second of 0.5" (least squares, exact
    for harmonics below 18, to 1e-6"). With the default 1" resolution every reading is a whole
    arcsecond (1e-6") and within 2.5" + 0.5" of the table."""
    s = replace(_flat(), turntable=TurntableModel(encoder_resolution_arcsec=0.0))
    w = World(s, seed=5)
    tt = w.turntable
    th, err = [], []
    t = 0.0
    for k in range(36):
        t += tt.command(t, 10.0 * k) + 1.0
        th.append(math.radians(tt.table_deg(t)))
        err.append((tt.encoder_deg(t) - tt.table_deg(t) % 360 + 180) % 360 - 180)
    th, err = np.array(th), np.array(err) * 3600
    design = np.column_stack([np.sin(th), np.cos(th), np.sin(2 * th), np.cos(2 * th)])
    coef = np.linalg.lstsq(design, err, rcond=None)[0]
    assert math.hypot(coef[0], coef[1]) == pytest.approx(2.0, abs=1e-6)
    assert math.hypot(coef[2], coef[3]) == pytest.approx(0.5, abs=1e-6)
    w = World(_flat(), seed=5)
    tt = w.turntable
    t = 0.0
    for k in range(20):
        t += tt.command(t, 17.3 * k) + 1.0
        enc = tt.encoder_deg(t) * 3600
        assert abs(enc - round(enc)) < 1e-6
        assert abs((tt.encoder_deg(t) - tt.table_deg(t) % 360 + 180) % 360 - 180) * 3600 <= 3.0 + 1e-9


# -------------------------------------------------------------------------------- weather
def test_weather_drifts_linearly_without_wander():
    """Drift (-0.8 C, +0.3 hPa, +2 % per hour), no wander: after 2 h the change is exactly
    (-1.6 C, +0.6 hPa, +4 %); humidity stays within [0, 100] %; a vacuum world has no pressure."""
    w = World(replace(WorldSettings(), weather=WeatherModel(wander=(0.0, 0.0, 0.0))))
    a, b = w.weather(0.0), w.weather(7200.0)
    assert b["temperature_c"] - a["temperature_c"] == pytest.approx(-1.6, abs=1e-12)
    assert b["pressure_hpa"] - a["pressure_hpa"] == pytest.approx(0.6, abs=1e-12)
    assert b["humidity_pct"] - a["humidity_pct"] == pytest.approx(4.0, abs=1e-12)
    assert w.weather(1e6)["humidity_pct"] == 100.0
    v = World(replace(WorldSettings(), weather=WeatherModel.vacuum()))
    assert v.weather(0.0)["pressure_hpa"] == 0.0 and v.weather(5000.0)["pressure_hpa"] == 0.0


def test_weather_wander_is_bounded():
    """Wander amplitudes (0.3 C, 0.2 hPa, 1.5 %) over 2 h without drift: the excursion from the
    start values never exceeds twice the amplitude."""
    w = World(replace(WorldSettings(), weather=WeatherModel(drift_per_hour=(0.0, 0.0, 0.0))), seed=2)
    base = WeatherModel()
    vals = np.array([[w.weather(t)[k] for k in ("temperature_c", "pressure_hpa", "humidity_pct")]
                     for t in np.linspace(0, 7200, 200)])
    dev = np.abs(vals - [base.temperature_c, base.pressure_hpa, base.humidity_pct]).max(axis=0)
    assert np.all(dev <= 2 * np.array(base.wander) + 1e-12)
    assert np.all(dev > 0.5 * np.array(base.wander))


# ---------------------------------------------------------------------------------- clock
def test_fast_clock_moves_only_when_slept():
    c = WorldClock("2014-10-10T14:00:00Z", "fast")
    t0 = c.now()
    time.sleep(0.01)
    assert c.now() == t0
    c.sleep(1.5)
    assert (c.now() - t0).total_seconds() == 1.5
    c.sleep_until(t0.replace(second=10))
    assert c.seconds() == 10.0
    c.sleep(-1.0)
    assert c.seconds() == 10.0


def test_realtime_clock_runs():
    """The realtime clock runs with the computer's monotonic clock: a sleep advances it by at
    least the time slept, and by no more than the computer's clock moved meanwhile (however busy
    the machine, no wall-time bound)."""
    c = WorldClock("2014-10-10T14:00:00Z", "realtime")
    m0 = time.monotonic()
    a = c.seconds()
    c.sleep(0.02)
    b = c.seconds()
    m1 = time.monotonic()
    assert 0.02 <= b - a <= m1 - m0


# ------------------------------------------------------------------------------------ EOP
def test_true_earth_orientation_from_the_iers_table():
    """The world's UT1-UTC and pole at 2014-10-10T14Z equal the finals2000A table read by
    Skyfield's own parser (Bulletin A columns) linearly interpolated: within 0.5 ms and 1 mas
    (Bulletin A and B final values differ by less; 4-point Lagrange vs linear over 0.58 day
    differs by ~0.1 ms and ~0.1 mas). With eop='zero' all three are 0."""
    from pathlib import Path

    import astropy_iers_data
    from skyfield.data import iers

    with open(Path(astropy_iers_data.__file__).parent / "data" / "finals2000A.all", "rb") as f:
        tab = iers.parse_x_y_dut1_from_finals_all(f)
    mjd = 56940 + 14 / 24
    eop = World().earth_orientation("2014-10-10T14:00:00Z")
    x = np.interp(mjd, tab["utc_mjd"], tab["x_arcseconds"])
    y = np.interp(mjd, tab["utc_mjd"], tab["y_arcseconds"])
    dut1 = np.interp(mjd, tab["utc_mjd"], tab["dut1"])
    assert abs(eop.xp_rad / ARCSEC - x) < 1e-3 and abs(eop.yp_rad / ARCSEC - y) < 1e-3
    assert abs(eop.dut1_s - dut1) < 5e-4
    z = World(replace(WorldSettings(), eop="zero")).earth_orientation("2014-10-10T14:00:00Z")
    assert (z.dut1_s, z.xp_rad, z.yp_rad) == (0.0, 0.0, 0.0)


def test_state_truth_record():
    w = World()
    st = w.state("2014-10-10T14:00:05.075Z")
    tr = st.truth()
    assert tr["utc"] == "2014-10-10T14:00:05.075Z" and st.t == pytest.approx(5.075, abs=1e-9)
    assert tr["tilt_deg"] == list(st.tilt_deg) and tr["azimuth_deg"] == st.azimuth_deg
    assert set(tr["weather"]) == {"temperature_c", "pressure_hpa", "humidity_pct"}
    ref = w.reference_azimuth()
    # the fixed tilts move X_B's azimuth at turntable 0 from A0 by second-order amounts only
    assert abs(ref["azimuth_deg"] - 64.4367) * 3600 < 0.01
    assert isinstance(PlatformModel().vibration_hz, tuple)

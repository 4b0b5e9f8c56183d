"""Frames from an independent sky (Skyfield, tests/skyref.py) solved by the suite end to end.

The acceptance of the measurement core: at random sites, times, azimuths and tilts up to 1.5 deg,
written as session folders and solved through :func:`hil.resolve.solve_session` (what ``hil solve``
runs), without the site (lost-in-space, then tracking):

- bright frames, no atmosphere: mean astronomic position error <= 3 m, azimuth <= 0.15";
- with atmosphere (temperature, pressure, humidity given): <= 10 m and <= 0.5";
- frames at the normal signal level, stars to magnitude 7: lost-in-space solves >= 99.5 % with
  no false fix.

Why these tolerances hold with margin: on bright frames each star's centroid error is about
0.007 px (2e4 e-, sigma 1 px PSF: sigma/sqrt(N)), 0.11" per axis; with ~15 stars the vertical is
known to ~0.04" (1.2 m) and the azimuth to ~0.1" / cos(lat)-ish, so a 30-sample mean sits well
inside the limits; a systematic error of the chain (frames, aberration, refraction direction,
tilt sign) of even 0.1" would show as 3 m.
"""

import math

import numpy as np
import pytest

from hil.resolve import solve_session
from hil.device import nominal_device
from hil.metrics import azimuth_error_arcsec, position_error_m
from skyref import Scene, render_scene, write_scene_session

N_SCENES = 30


def _random_scenes(rng, n, atmosphere: bool):
    scenes = []
    for i in range(n):
        lat = math.degrees(math.asin(rng.uniform(-0.95, 0.95)))   # uniform on the sphere, |lat| < 72
        met = None
        if atmosphere:
            met = {"temperature_c": float(rng.uniform(-25, 30)), "pressure_hpa": float(rng.uniform(700, 1035)),
                   "humidity_pct": float(rng.uniform(0, 100))}
        day = int(rng.integers(1, 28))
        scenes.append(Scene(
            utc=f"20{rng.integers(15, 27)}-{rng.integers(1, 13):02d}-{day:02d}T{rng.integers(0, 24):02d}:"
                f"{rng.integers(0, 60):02d}:{rng.integers(0, 60):02d}.000Z",
            lat_deg=lat, lon_deg=float(rng.uniform(-180, 180)), height_m=float(rng.uniform(0, 3000)),
            azimuth_deg=float(rng.uniform(0, 360)), tilt_deg=tuple(float(x) for x in rng.uniform(-1.5, 1.5, 2)),
            met=met))
    return scenes


def _errors(folder, truth):
    fixes = list(solve_session(folder))
    assert all(f.ok for f in fixes), [f.reason for f in fixes if not f.ok]
    pos = np.array([position_error_m(t["lat_deg"], t["lon_deg"], f.lat_deg, f.lon_deg, 0.0)
                    for f, t in zip(fixes, truth)])
    az = np.array([azimuth_error_arcsec(t["azimuth_deg"], f.azimuth_deg) for f, t in zip(fixes, truth)])
    return fixes, pos, az


@pytest.mark.slow
def test_bright_frames_without_atmosphere(tmp_path):
    dev = nominal_device()
    truth = write_scene_session(tmp_path / "s", dev, _random_scenes(np.random.default_rng(11), N_SCENES, False),
                                seed=1, bright=True)
    fixes, pos, az = _errors(tmp_path / "s", truth)
    print(f"bright, vacuum: mean position {pos.mean():.2f} m, azimuth {az.mean():.3f}\"")
    assert len(fixes) == N_SCENES
    assert pos.mean() <= 3.0 and az.mean() <= 0.15
    # the reported 1-sigma must describe the error: normalised latitude errors have unit spread
    # (a chi-square with 30 dof lies in [0.52, 1.59] x 30 at 99.8 %; the a posteriori scaling
    # may only make sigma larger, so the upper bound is the one that must hold)
    z = [((f.lat_deg - t["lat_deg"]) * 3600 / f.sigma_arcsec["lat"]) for f, t in zip(fixes, truth)]
    assert np.mean(np.square(z)) < 1.59


@pytest.mark.slow
def test_frames_with_atmosphere(tmp_path):
    dev = nominal_device()
    truth = write_scene_session(tmp_path / "s", dev, _random_scenes(np.random.default_rng(12), N_SCENES, True),
                                seed=2, bright=True)
    fixes, pos, az = _errors(tmp_path / "s", truth)
    print(f"bright, atmosphere: mean position {pos.mean():.2f} m, azimuth {az.mean():.3f}\"")
    assert pos.mean() <= 10.0 and az.mean() <= 0.5


@pytest.mark.slow
def test_normal_signal_lost_in_space_without_site():
    """Normal signal level (mag 7 at SNR ~10), every sample lost-in-space.

    120 random pointings: with a true success rate of 99.5 % the chance of 2 or more failures is
    12 %, so the test allows 1 failure and asserts no false fix (a fix > 60" from the truth).
    """
    from hil.solve import Solver

    dev = nominal_device()
    solver = Solver(dev)
    rng = np.random.default_rng(13)
    scenes = _random_scenes(rng, 120, True)
    failures, false = [], []
    for sc in scenes:
        frames, _ = render_scene(sc, dev, rng)
        fix = solver.solve(frames, sc.utc, sc.tilt_deg, sc.met)
        if not fix.ok:
            failures.append(fix.reason)
            continue
        err = position_error_m(sc.lat_deg, sc.lon_deg, fix.lat_deg, fix.lon_deg, 0.0)
        if err > 60 * 30.9 or azimuth_error_arcsec(sc.azimuth_deg, fix.azimuth_deg) > 60 / math.cos(
                math.radians(sc.lat_deg)) + 60:
            false.append((sc, fix.record()))
    print(f"normal signal: {len(scenes) - len(failures)} of {len(scenes)} solved, {len(false)} false")
    assert not false
    assert len(failures) <= 1, failures

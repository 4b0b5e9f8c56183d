"""Fixtures of the calibration tests: the acceptance capture and calibration, a one-position capture."""

from __future__ import annotations

import pytest

from calibration.twin import capture_twin_calibration
from calibration.fit import calibrate_session
from calibration.plan import CalibrationPlan, make_plan
from hil.device import Device, nominal_device

ARCMIN = 1.0 / 60.0


def hand_made_true_device(nominal: Device) -> Device:
    """The true head of the acceptance run, off the nominal by the sizes the calibration is specified for: focal length
    +-0.5 %, principal point up to 20 px, k1 non-zero, each mount angle 3-6', biases 10-30"."""
    offsets = [  # d focal (fraction), principal point (px), k1, dA, dE, droll (arcmin)
        (+0.004, (+15.0, -12.0), +0.35, +4.0, -3.0, +5.0),
        (-0.005, (-20.0, +8.0), -0.40, -3.0, +5.0, -4.0),
        (+0.003, (+6.0, +18.0), +0.60, +5.0, +2.0, +6.0),
    ]
    cams = []
    for c, (df, dpp, k1, da, de, dr) in zip(nominal.cameras, offsets):
        cams.append(c.with_(focal_length_mm=c.focal_length_mm * (1.0 + df),
                            principal_point_px=(c.principal_point_px[0] + dpp[0], c.principal_point_px[1] + dpp[1]),
                            distortion=(k1, 0.0, 0.0, 0.0, 0.0), azimuth_deg=c.azimuth_deg + da * ARCMIN,
                            elevation_deg=c.elevation_deg + de * ARCMIN, roll_deg=c.roll_deg + dr * ARCMIN))
    return nominal.with_cameras(cams).with_bias((18.0 / 3600.0, -27.0 / 3600.0))


@pytest.fixture(scope="session")
def acceptance(tmp_path_factory):
    """Capture (8 positions x 8 frames, reversals) and calibration of the hand-made true head."""
    nominal = nominal_device()
    true = hand_made_true_device(nominal)
    folder = tmp_path_factory.mktemp("cal") / "session"
    plan = make_plan(8, 8, dwell_s=1.0)
    seen = []
    report = capture_twin_calibration(folder, plan, nominal=nominal, true_device=true, seed=7,
                                      progress=lambda done, total, line, stars: seen.append((done, total, stars)))
    result = calibrate_session(folder)
    dev_path, fit_path = result.save(folder.parent / "calibrated.toml")
    return {"nominal": nominal, "true": true, "folder": folder, "plan": plan, "capture": report, "seen": seen,
            "result": result, "device_path": dev_path, "fit_path": fit_path}


@pytest.fixture(scope="session")
def one_position(tmp_path_factory):
    folder = tmp_path_factory.mktemp("one") / "session"
    nominal = nominal_device()
    capture_twin_calibration(folder, CalibrationPlan((30.0,), (8,), dwell_s=0.0, tilt_reads=1), nominal=nominal,
                             true_device=hand_made_true_device(nominal), seed=5)
    return folder

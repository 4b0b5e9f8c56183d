"""The calibration's measurement model (calibration.model): projection and mount angles."""

from __future__ import annotations

import numpy as np

from calibration.model import (CalibrationModel, CameraStart, StarObs, camera_vector, model_error_arcsec,
                               mount_angles_deg, project)
from hil.device import nominal_device
from hil.frames import body_to_camera, small_rotation


def test_projection_agrees_with_the_camera_model():
    """The fit's vectorised projection (calibration.model.project) against hil.camera.Camera
    (an independent implementation of docs/conventions.md) for random cameras, attitudes and rays:
    equal to 1e-9 px (double precision of a 1000 px coordinate with ~1e3 operations)."""
    rng = np.random.default_rng(4)
    nom = nominal_device()
    cams = [c.with_(focal_length_mm=c.focal_length_mm * (1 + rng.uniform(-0.01, 0.01)),
                    principal_point_px=(c.principal_point_px[0] + rng.uniform(-30, 30),
                                        c.principal_point_px[1] + rng.uniform(-30, 30)),
                    distortion=tuple(rng.uniform(-0.5, 0.5, 5) * [1, 10, 1e-3, 1e-3, 0]),
                    azimuth_deg=c.azimuth_deg + rng.uniform(-1, 1)) for c in nom.cameras]
    att = small_rotation(rng.normal(0, 0.3, (4, 3)))
    k = 60
    cam_i, smp = rng.integers(0, 3, k), rng.integers(0, 4, k)
    bores = np.array([att[s].T @ cams[c].boresight_body for c, s in zip(cam_i, smp)])
    enu = bores + rng.normal(0, 0.02, (k, 3))
    enu /= np.linalg.norm(enu, axis=1, keepdims=True)
    obs = StarObs(cam_i, smp, np.zeros(k), np.zeros(k), np.ones(k), enu, np.zeros(k, int), np.zeros(k))
    intr = np.array([camera_vector(c)[:7] for c in cams])
    u, v = project(intr, np.array([c.body_to_optical for c in cams]), att, obs, np.zeros(3))
    for j in range(k):
        ue, ve, _ = cams[cam_i[j]].project_body(att[smp[j]] @ enu[j])
        assert abs(u[j] - ue[0]) < 1e-9 and abs(v[j] - ve[0]) < 1e-9


def test_mount_angles_round_trip_and_principal_point_compensation():
    """(A, E, FixAng) from R_B^op invert eq. 3 to 1e-9 deg; and in the model a 1 px principal-point
    shift leaves the image-centre ray where it was to < 1e-3" (first order cancels; the second
    order is dc x (field angle of the centre ~ 0) -- measured 6e-5"), while it moves a corner
    ray by ~dc x r^2 ~ 15.8" x 2.4e-3 ~ 0.04" (here: between 0.003" and 0.2")."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, e, r = rng.uniform(-179, 179), rng.uniform(-80, 80), rng.uniform(-179, 179)
        got = mount_angles_deg(body_to_camera(*np.radians([a, e, r])))
        assert np.allclose(got, (a, e, r), atol=1e-9)
    nom = nominal_device()
    model = CalibrationModel(nom.cameras, [CameraStart.from_camera(c) for c in nom.cameras],
                             np.array([c.body_to_optical for c in nom.cameras]), np.eye(3)[None])
    x0 = model.x0()
    x1 = x0.copy()
    x1[model.names.index("cam0.cu_px")] += 1.0
    c0, c1 = model.cameras(x0)[0], model.cameras(x1)[0]
    centre = (np.array([511.5]), np.array([383.5]))
    corner = (np.array([0.0]), np.array([0.0]))
    assert model_error_arcsec(c0, c1, *centre)[0] < 1e-3
    assert 0.003 < model_error_arcsec(c0, c1, *corner)[0] < 0.2

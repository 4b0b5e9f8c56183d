"""The camera model against OpenCV's own projectPoints/undistortPoints (independent reference)."""

import cv2
import numpy as np

from hil.camera import Camera, project, undistort, unproject, unproject_cameras
from hil.device import nominal_device

RNG = np.random.default_rng(3)
DIST = (-0.35, 0.2, 1.2e-3, -8e-4, 0.05)  # far more than a star camera has


def _cv_project(cam: Camera, v_op):
    k = np.array([[cam.f_px, 0, cam.principal_point_px[0]], [0, cam.f_px, cam.principal_point_px[1]], [0, 0, 1]])
    pts, _ = cv2.projectPoints(v_op.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, np.array(cam.distortion))
    return pts.reshape(-1, 2)


def _rays_in_field(cam, n):
    x = RNG.uniform(-0.04, 0.04, n)
    y = RNG.uniform(-0.03, 0.03, n)
    v = np.column_stack([x, y, np.ones(n)])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_projection_equals_opencv():
    cam = Camera("c", principal_point_px=(500.3, 390.1), distortion=DIST)
    v = _rays_in_field(cam, 500)
    u, w, front = cam.project_optical(v)
    ref = _cv_project(cam, v)
    assert front.all()
    # both evaluate the same polynomial in double precision: agreement to 1e-9 px
    assert np.abs(u - ref[:, 0]).max() < 1e-9 and np.abs(w - ref[:, 1]).max() < 1e-9


def test_unprojection_inverts_projection():
    cam = Camera("c", principal_point_px=(500.3, 390.1), distortion=DIST)
    u = RNG.uniform(-0.5, 1023.5, 1000)
    v = RNG.uniform(-0.5, 767.5, 1000)
    ray = cam.unproject_optical(u, v)
    u2, v2, _ = cam.project_optical(ray)
    # Newton on a smooth 2x2 system converges quadratically: 1e-9 px is far above its floor
    assert np.abs(u2 - u).max() < 1e-9 and np.abs(v2 - v).max() < 1e-9


def test_principal_point_ray_is_boresight_and_field_of_view():
    dev = nominal_device()
    cam = dev.cameras[1]
    b = cam.unproject_body(np.array([cam.principal_point_px[0]]), np.array([cam.principal_point_px[1]]))[0]
    assert np.abs(b - cam.boresight_body).max() < 1e-15
    fov_h, fov_v = cam.fov_deg
    # paper, section 3: 4.5 x 3.375 deg fields from 1024 x 768 pixels of 4.65 um
    assert abs(fov_h - 4.5) < 0.005 and abs(fov_v - 3.375) < 0.005


def test_body_round_trip_with_mount():
    cam = Camera("c", azimuth_deg=240.0, elevation_deg=44.0, roll_deg=1.3, distortion=DIST)
    u = RNG.uniform(0, 1023, 200)
    v = RNG.uniform(0, 767, 200)
    u2, v2, front = cam.project_body(cam.unproject_body(u, v))
    assert front.all() and np.abs(u2 - u).max() < 1e-9 and np.abs(v2 - v).max() < 1e-9


def test_model_functions_broadcast_per_row_intrinsics():
    """hil.camera.project/unproject with per-row intrinsics (the Monte Carlo's trials, the
    calibration's cameras) give each row exactly what its own Camera gives."""
    base = nominal_device().cameras[1]
    n = 40
    focal_mm = base.focal_length_mm * (1.0 + RNG.uniform(-1e-3, 1e-3, n))
    pp = np.asarray(base.principal_point_px) + RNG.uniform(-2.0, 2.0, (n, 2))
    dist = np.column_stack([RNG.uniform(-0.1, 0.1, n), RNG.uniform(-0.02, 0.02, n), RNG.uniform(-1e-4, 1e-4, n),
                            RNG.uniform(-1e-4, 1e-4, n), RNG.uniform(-0.01, 0.01, n)])
    cams = [base.with_(focal_length_mm=float(focal_mm[i]), principal_point_px=(float(pp[i, 0]), float(pp[i, 1])),
                       distortion=tuple(float(d) for d in dist[i])) for i in range(n)]
    f_px = np.array([cam.f_px for cam in cams])
    v_op = _rays_in_field(base, n)
    u, v, front = project(v_op, f_px, pp, dist)
    for i, cam in enumerate(cams):
        ui, vi, fi = cam.project_optical(v_op[i])
        assert ui[0] == u[i] and vi[0] == v[i] and fi[0] == front[i]
        assert np.array_equal(cam.unproject_optical(ui, vi)[0], unproject(u[i], v[i], f_px[i], pp[i], dist[i]))
    # leading axes broadcast: (2, n/2, 3) rays give (2, n/2) pixels, the same numbers
    u2, v2, f2 = project(v_op.reshape(2, n // 2, 3), f_px.reshape(2, -1), pp.reshape(2, -1, 2),
                         dist.reshape(2, -1, 5))
    assert np.array_equal(u2.ravel(), u) and np.array_equal(v2.ravel(), v) and np.array_equal(f2.ravel(), front)
    ray = unproject(u2, v2, f_px.reshape(2, -1), pp.reshape(2, -1, 2), dist.reshape(2, -1, 5))
    assert ray.shape == (2, n // 2, 3)
    # the round trip: Newton's inversion recovers the rays to 1e-12 rad (8 iterations, 1e-15 stop)
    assert np.max(np.linalg.norm(ray.reshape(-1, 3) - v_op, axis=1)) < 1e-12
    # no distortion: the polynomial is skipped, the same pixels as five zero terms
    u0, v0, _ = project(v_op, f_px, pp)
    uz, vz, _ = project(v_op, f_px, pp, np.zeros((n, 5)))
    assert np.array_equal(u0, uz) and np.array_equal(v0, vz)


def test_rays_of_several_cameras_in_one_call():
    """unproject_cameras (the Monte Carlo's way back, all cameras in one call) gives each camera's
    rays bit for bit as its own Camera.unproject_body, and through OpenCV's projectPoints (an
    independent forward model) the rays land on their pixels within 1e-9 px, as for one camera.
    A stop test per row would not be bit for bit: a row whose step is already below 1e-15 moves
    by about an ulp while the other rows of its call converge; groups stop together."""
    base = nominal_device().cameras
    cams = [base[0].with_(distortion=DIST, principal_point_px=(505.2, 390.7)), base[1],
            base[2].with_(distortion=(0.05, -0.3, 0.0, 0.0, 0.0), focal_length_mm=61.0, roll_deg=2.0)]
    n = 3000
    which = RNG.integers(0, 3, n)
    u, v = RNG.uniform(-0.5, 1023.5, n), RNG.uniform(-0.5, 767.5, n)
    rays = unproject_cameras(cams, which, u, v)
    for k, cam in enumerate(cams):
        sel = which == k
        assert np.array_equal(rays[sel], cam.unproject_body(u[sel], v[sel]))
        ref = _cv_project(cam, rays[sel] @ cam.body_to_optical.T)
        assert np.abs(ref[:, 0] - u[sel]).max() < 1e-9 and np.abs(ref[:, 1] - v[sel]).max() < 1e-9
    assert unproject_cameras(cams, np.zeros(0, int), np.zeros(0), np.zeros(0)).shape == (0, 3)
    # without groups one call is one group: the same as before for every single-camera caller
    xd, yd = RNG.uniform(-0.04, 0.04, 500), RNG.uniform(-0.03, 0.03, 500)
    one = undistort(xd, yd, DIST)
    assert all(np.array_equal(a, b) for a, b in zip(undistort(xd, yd, DIST, groups=np.zeros(500, int)), one))

"""The identification front end the solver and the calibration fit share (hil.starfield)."""

from types import SimpleNamespace

import numpy as np

from hil import frames as fr
from hil.device import nominal_device
from hil.refraction import Met, remove_refraction
from hil.starfield import boresights_level, level_rays, observed_level, predict_pixels

RNG = np.random.default_rng(11)


class _Cents(SimpleNamespace):
    """Centroids as the pipeline reads them: ``u``, ``v`` and a length."""

    def __len__(self):
        return len(self.u)


def _centroids(cam, n):
    return _Cents(u=RNG.uniform(0, cam.width - 1, n), v=RNG.uniform(0, cam.height - 1, n))


def test_level_rays_are_each_cameras_rays_bit_for_bit_and_boresights_are_level():
    cams = nominal_device().cameras
    r_b_a = fr.body_to_level(np.radians(0.3), np.radians(-0.2))
    met = Met(5.0, 950.0, 40.0)
    cents = [_centroids(cams[0], 7), _centroids(cams[1], 0), _centroids(cams[2], 4)]
    level = level_rays(cams, cents, r_b_a, met, "refco")
    assert [len(v) for v in level] == [7, 0, 4]
    for cam, c, v in zip(cams, cents, level):
        if len(c.u):
            # one refraction pass for all cameras gives what camera by camera gives
            assert np.array_equal(v, remove_refraction(cam.unproject_body(c.u, c.v) @ r_b_a.T, met, "refco"))
    bores = boresights_level(cams, level, r_b_a)
    assert bores.shape == (3, 3)
    assert np.array_equal(bores[0], fr.unit(level[0].mean(axis=0)))
    # a camera that saw nothing: its body boresight turned into the level frame by the tilt
    assert np.allclose(bores[1], r_b_a @ cams[1].boresight_body, atol=1e-15)
    # each mean ray lies within its camera's field of the level boresight
    for k in (0, 2):
        assert fr.angle_between(bores[k], r_b_a @ cams[k].boresight_body) < cams[k].half_diagonal_rad


def test_predicted_pixels_against_erfa_refraction_and_opencv_projection():
    """The forward chain (catalogue direction -> level frame with refraction -> body -> pixel)
    against references built apart from it: the observed elevation solved from ERFA's refco
    constants (``Z_t = Z_o + A tan Z_o + B tan^3 Z_o``) by bisection, the mount as ERFA's rz/ry
    product of eq. 3, and OpenCV's projectPoints for the lens. apply_refraction converges to
    1e-6" (hil.refraction) and both projections round at 1e-12 px, so the pixels agree within
    1e-6" * f_px + 1e-9 px (8e-8 px here)."""
    import cv2
    import erfa

    cam = nominal_device().cameras[1].with_(distortion=(-0.12, 0.4, 2e-4, -3e-4, 0.0), roll_deg=7.0,
                                            principal_point_px=(505.2, 390.7))
    met = Met(-3.0, 870.0, 60.0)
    r_b_a = fr.body_to_level(np.radians(0.4), np.radians(-0.7))
    r_itrs_level = fr.itrs_to_level(np.radians(47.3), np.radians(8.5), np.radians(123.0))
    # true (unrefracted) level directions across the camera's field
    body = cam.unproject_body(RNG.uniform(-40, cam.width + 40, 60), RNG.uniform(-40, cam.height + 40, 60))
    v_true = fr.unit((body @ r_b_a.T) + RNG.normal(scale=2e-4, size=body.shape))
    v_itrs = v_true @ r_itrs_level  # the catalogue's apparent directions (ITRS)
    level = observed_level(v_itrs, r_itrs_level, met, "refco")
    u, v, front = predict_pixels(cam, level, r_b_a)
    assert front.all() and u.shape == (60,)

    a, b = erfa.refco(met.pressure_hpa, met.temperature_c, met.humidity_pct / 100.0, 0.55)
    ref_level = []
    for x, y, z in v_true:
        z_true = np.arctan2(np.hypot(x, y), z)
        lo, hi = z_true - 1e-2, z_true
        for _ in range(200):  # bisection on Z_o + A tan Z_o + B tan^3 Z_o = Z_t
            mid = 0.5 * (lo + hi)
            t = np.tan(mid)
            lo, hi = (mid, hi) if mid + a * t + b * t ** 3 < z_true else (lo, mid)
        z_obs = 0.5 * (lo + hi)
        ref_level.append([np.sin(z_obs) * x / np.hypot(x, y), np.sin(z_obs) * y / np.hypot(x, y), np.cos(z_obs)])
    r_b_op = erfa.rz(np.radians(-90.0 - cam.roll_deg), erfa.ry(np.radians(90.0 - cam.elevation_deg),
                                                               erfa.rz(np.radians(cam.azimuth_deg), np.eye(3))))
    v_op = np.array(ref_level) @ r_b_a @ r_b_op.T
    k = np.array([[cam.f_px, 0, cam.principal_point_px[0]], [0, cam.f_px, cam.principal_point_px[1]], [0, 0, 1]])
    pts, _ = cv2.projectPoints(v_op.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, np.array(cam.distortion))
    tol = 1e-6 * np.radians(1 / 3600) * cam.f_px + 1e-9
    assert np.abs(u - pts[:, 0, 0]).max() < tol and np.abs(v - pts[:, 0, 1]).max() < tol
    # one direction at a time (the recording predicts star by star) gives the stack's pixel up to
    # the rounding of the matrix products (BLAS may round one row and a stack differently)
    one = np.array([predict_pixels(cam, level[i], r_b_a)[0][0] for i in range(60)])
    assert np.abs(one - u).max() < 1e-9

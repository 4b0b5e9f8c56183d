"""Frames and rotations against ERFA and the definitions of docs/conventions.md."""

import erfa
import numpy as np
import pytest

from hil import frames as fr

RNG = np.random.default_rng(7)


@pytest.mark.parametrize("ours,theirs", [(fr.rot_x, erfa.rx), (fr.rot_y, erfa.ry), (fr.rot_z, erfa.rz)])
def test_elementary_rotations_equal_erfa(ours, theirs):
    for t in RNG.uniform(-7, 7, 20):
        # ERFA's rx(t, r) returns R_x(t) @ r; on the identity it is R_x(t). Both are exact
        # products of the same sines and cosines: agreement to rounding (1e-15).
        assert np.abs(ours(t) - theirs(t, np.eye(3))).max() < 1e-15


def test_enu_rows_match_definition_and_rzyz():
    for lat, lon in RNG.uniform([-1.5, -3.1], [1.5, 3.1], (20, 2)):
        m = fr.itrs_to_enu(lat, lon)
        e = [-np.sin(lon), np.cos(lon), 0]
        n = [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)]
        u = [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)]
        assert np.abs(m - np.array([e, n, u])).max() < 1e-15
        assert np.abs(m - fr.rot_zyz(lon, np.pi / 2 - lat, np.pi / 2)).max() < 1e-15


def test_level_frame_azimuth_is_clockwise_from_north():
    lat, lon = 0.7, 2.1
    enu = fr.itrs_to_enu(lat, lon)
    for az in RNG.uniform(0, 2 * np.pi, 10):
        r = fr.itrs_to_level(lat, lon, az)
        xa_itrs = r[0]
        # X_a = sin A E + cos A N (docs/conventions.md)
        assert np.abs(xa_itrs - (np.sin(az) * enu[0] + np.cos(az) * enu[1])).max() < 1e-15
        assert np.abs(r[2] - enu[2]).max() < 1e-15


def test_attitude_round_trip():
    for lat, lon, az in RNG.uniform([-1.55, -3.14, 0], [1.55, 3.14, 6.28], (200, 3)):
        got = fr.level_from_attitude(fr.itrs_to_level(lat, lon, az))
        # atan2 on exact rows: round trip to a few ulps of the angles
        assert abs(got[0] - lat) < 1e-13
        assert abs((got[1] - lon + np.pi) % (2 * np.pi) - np.pi) < 1e-12
        assert abs((got[2] - az + np.pi) % (2 * np.pi) - np.pi) < 1e-12


def test_body_to_level_tilt_definition():
    for rho, tau in RNG.uniform(-0.05, 0.05, (50, 2)):
        m = fr.body_to_level(rho, tau)
        assert np.abs(m.T @ m - np.eye(3)).max() < 1e-15
        assert abs(np.linalg.det(m) - 1) < 1e-15
        # X_B rises by rho, Y_B by tau; X_B lies in the X_a-Z_a plane (X_a = its projection)
        assert abs(np.arcsin(m[2, 0]) - rho) < 1e-15
        assert abs(np.arcsin(m[2, 1]) - tau) < 1e-15
        assert m[1, 0] == 0.0
        assert np.allclose(fr.tilt_of_body(m), (rho, tau), atol=1e-15)


def test_camera_mount_boresight():
    for a, e, roll in RNG.uniform([-3, -1.5, -3], [3, 1.5, 3], (30, 3)):
        m = fr.body_to_camera(a, e, roll)
        expected = [np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)]
        assert np.abs(m[2] - expected).max() < 1e-15


def test_camera_columns_to_the_right_rows_down_at_zero_roll():
    # FixAng = 0, camera looking north-ish and up: x_op (columns) is horizontal to the right of
    # the boresight's vertical plane; y_op (rows) points downwards.
    m = fr.body_to_camera(0.0, np.radians(45), 0.0)
    x_op, y_op = m[0], m[1]
    assert abs(x_op[2]) < 1e-15                       # horizontal
    # boresight x up points to the right of the view (Y_B is to the left of X_B with Z_B up)
    assert np.cross(m[2], [0, 0, 1]) @ x_op > 0.7
    assert y_op[2] < 0                                # rows run down


def test_small_angle_helpers():
    a = fr.unit(RNG.normal(size=(100, 3)))
    d = 1e-9
    b = fr.unit(a + d * fr.unit(np.cross(a, RNG.normal(size=(100, 3)))))
    assert np.allclose(fr.angle_between(a, b), d, rtol=1e-6)
    w = np.array([1e-8, -2e-8, 3e-8])
    assert abs(fr.rotation_angle(np.eye(3), fr.small_rotation(w)) - np.linalg.norm(w)) < 1e-20


def test_rotation_angle_of_stacks_near_0_and_pi():
    """rotation_angle over a stack equals it matrix by matrix, and against the same formula in
    long double (64-bit mantissa) on the float matrices it is within 4 eps (the rounding of the
    product's unit-sized entries, a few ulp) for angles near 0, near pi and between."""
    from scipy.spatial.transform import Rotation

    n = 3000
    axes = fr.unit(RNG.normal(size=(n, 3)))
    ang = np.concatenate([10.0 ** RNG.uniform(-12, -2, n // 3), np.pi - 10.0 ** RNG.uniform(-12, -2, n // 3),
                          RNG.uniform(0.0, np.pi, n - 2 * (n // 3))])
    r1 = Rotation.random(n, random_state=3).as_matrix()
    r2 = r1 @ Rotation.from_rotvec(axes * ang[:, None]).as_matrix()
    got = fr.rotation_angle(r1, r2)
    assert got.shape == (n,) and all(got[i] == fr.rotation_angle(r1[i], r2[i]) for i in range(0, n, 97))
    d = np.einsum("nji,njk->nik", r1.astype(np.longdouble), r2.astype(np.longdouble))
    skew = np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], -1)
    ref = np.arctan2(np.sqrt((skew * skew).sum(-1)) / 2, (d[:, 0, 0] + d[:, 1, 1] + d[:, 2, 2] - 1) / 2)
    assert float(np.max(np.abs(got - ref))) <= 4 * np.finfo(float).eps


def test_small_rotation_against_scipy_and_long_double():
    """small_rotation is Rodrigues' exp([w]x) over stacks: against scipy's Rotation.from_rotvec
    (active, the same convention) and a long-double Rodrigues, for angles near 0, near pi and
    between. Each matrix entry is a sum of three products of unit-quaternion components, each
    component a few roundings (sine, division, normalisation) from the exact one: a few ulp of
    a unit-sized entry, 4 eps against long double (1e5 vectors gave 2.8 eps), and 8 eps
    against scipy, which rounds its own quaternion route as well."""
    from scipy.spatial.transform import Rotation

    eps = np.finfo(float).eps
    n = 3000
    axes = fr.unit(RNG.normal(size=(n, 3)))
    ang = np.concatenate([10.0 ** RNG.uniform(-12, -2, n // 3), np.pi - 10.0 ** RNG.uniform(-12, -2, n // 3),
                          RNG.uniform(0.0, np.pi, n - 2 * (n // 3))])
    w = axes * ang[:, None]
    got = fr.small_rotation(w)
    assert got.shape == (n, 3, 3)
    assert np.abs(got - Rotation.from_rotvec(w).as_matrix()).max() <= 8 * eps
    wl = w.astype(np.longdouble)
    t = np.sqrt((wl * wl).sum(-1))
    k = np.zeros((n, 3, 3), np.longdouble)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -wl[:, 2] / t, wl[:, 1] / t, -wl[:, 0] / t
    k -= np.swapaxes(k, 1, 2)
    ref = np.eye(3, dtype=np.longdouble) + np.sin(t)[:, None, None] * k + (1 - np.cos(t))[:, None, None] * (k @ k)
    assert float(np.abs(got - ref).max()) <= 4 * eps
    # leading axes broadcast, one vector gives one matrix, and the angle 0 is exact
    stack = w[:24].reshape(2, 4, 3, 3)
    assert np.array_equal(fr.small_rotation(stack), got[:24].reshape(2, 4, 3, 3, 3))
    assert np.array_equal(fr.small_rotation(w[5]), got[5])
    assert np.array_equal(fr.small_rotation(np.zeros(3)), np.eye(3))
    # a row of NaN (a trial without a solution) stays NaN and does not spoil the others
    mixed = fr.small_rotation(np.stack([w[0], np.full(3, np.nan)]))
    assert np.array_equal(mixed[0], got[0]) and np.isnan(mixed[1]).all()

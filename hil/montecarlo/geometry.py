"""Vectorised frames and camera model for the Monte Carlo engine (stacks of many fixes).

Each function is the stacked form of one in :mod:`hil.frames` / :mod:`hil.camera`, with the
same conventions (docs/conventions.md): frame rotations, ``v_Y = R_X^Y @ v_X``, angles in
radians, unit vectors along the last axis. tests/core/test_montecarlo.py checks each one against its
scalar original.
"""

from __future__ import annotations

import erfa
import numpy as np

from hil.frames import perpendicular_basis

HALF_PI = 0.5 * np.pi


def itrs_to_enu_batch(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """``R_ITRS^ENU`` (rows E, N, U; eq. 7) for arrays of latitude and longitude (radians) -> (Q,3,3)."""
    sp, cp = np.sin(lat), np.cos(lat)
    sl, cl = np.sin(lon), np.cos(lon)
    z = np.zeros_like(sp)
    return np.stack([np.stack([-sl, cl, z], -1),
                     np.stack([-sp * cl, -sp * sl, cp], -1),
                     np.stack([cp * cl, cp * sl, sp], -1)], -2)


def rot_z_batch(t: np.ndarray) -> np.ndarray:
    """Frame rotations ``R_z(t)`` for an array of angles (radians) -> (Q,3,3)."""
    c, s = np.cos(t), np.sin(t)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, s, z], -1), np.stack([-s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_y_batch(t: np.ndarray) -> np.ndarray:
    """Frame rotations ``R_y(t)`` for an array of angles (radians) -> (Q,3,3)."""
    c, s = np.cos(t), np.sin(t)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, z, -s], -1), np.stack([z, o, z], -1), np.stack([s, z, c], -1)], -2)


def itrs_to_level_batch(lat: np.ndarray, lon: np.ndarray, az: np.ndarray) -> np.ndarray:
    """The Wahba attitude ``R = R_z(90 deg - A) R_ITRS^ENU`` of eq. 8 (radians) -> (Q,3,3)."""
    return rot_z_batch(HALF_PI - az) @ itrs_to_enu_batch(lat, lon)


def level_from_attitude_batch(r: np.ndarray):
    """Invert :func:`itrs_to_level_batch`: (Phi, Lambda, A) radians from attitudes (Q,3,3).

    Row 3 of R is the up vector U in the ITRS, row 1 is X_a (docs/conventions.md, "The solution").
    Longitude in (-pi, pi], azimuth in [0, 2 pi).
    """
    up = r[:, 2, :]
    lat = np.arctan2(up[:, 2], np.hypot(up[:, 0], up[:, 1]))
    lon = np.arctan2(up[:, 1], up[:, 0])
    enu = itrs_to_enu_batch(lat, lon)
    xa = np.einsum("qij,qj->qi", enu, r[:, 0, :])
    az = np.mod(np.arctan2(xa[:, 0], xa[:, 1]), 2.0 * np.pi)
    return lat, lon, az


def body_to_level_batch(rho: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``R_B^a(rho, tau)`` (eq. 4) for arrays of tilts (radians) -> (Q,3,3), columns X_B, Y_B, Z_B.

    Same formula as :func:`hil.frames.body_to_level`; tilts must be physically possible.
    """
    sr, cr, tr = np.sin(rho), np.cos(rho), np.tan(rho)
    st = np.sin(tau)
    y2 = 1.0 - st * st - (st * tr) ** 2
    if np.any(y2 <= 0.0):
        raise ValueError("a tilt pair (rho, tau) is not physically possible")
    xb = np.stack([cr, np.zeros_like(cr), sr], -1)
    yb = np.stack([-st * tr, np.sqrt(y2), st], -1)
    zb = np.cross(xb, yb)
    return np.stack([xb, yb, zb], -1)


def body_to_camera_batch(az: np.ndarray, el: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """``R_B^op = R_zyz(A_i, 90 deg - E_i, -90 deg - FixAng_i)`` (eq. 3) for arrays -> (...,3,3)."""
    shape = np.shape(az)
    a, e, r = (np.ravel(x) for x in (az, el, roll))
    m = rot_z_batch(-HALF_PI - r) @ rot_y_batch(HALF_PI - e) @ rot_z_batch(a)
    return m.reshape(shape + (3, 3))


def polar_motion_batch(xp: np.ndarray, yp: np.ndarray, sp: float) -> np.ndarray:
    """Polar-motion matrices TIRS -> ITRS (``erfa.pom00``: ``R1(-y_p) R2(-x_p) R3(s')`` in ERFA's
    frame rotations, the exact form of the paper's eq. 6) for arrays of pole coordinates x_p,
    y_p and the TIO locator s' (radians) -> (Q,3,3)."""
    return np.asarray(erfa.pom00(np.asarray(xp, float), np.asarray(yp, float), float(sp)))


def rotate_about(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (K,3) about unit ``axis`` (K,3) by ``angle`` (K,) radians (Rodrigues,
    right-handed *vector* rotation)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    kxv = np.cross(axis, v)
    kdv = np.sum(axis * v, axis=-1, keepdims=True)
    return v * c + kxv * s + axis * kdv * (1.0 - c)


def offset_on_circle(v: np.ndarray, radius: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Move unit vectors ``v`` (K,3) by ``radius`` (K,) radians towards the direction ``psi``
    (K,) radians, measured about ``v`` in its tangent plane (Table 1 items 7-8)."""
    e1, e2 = perpendicular_basis(v)
    d = np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2
    return np.cos(radius)[:, None] * v + np.sin(radius)[:, None] * d


def elevation(v: np.ndarray) -> np.ndarray:
    """Elevation (radians) of level-frame vectors (...,3), Z up."""
    return np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))


def lift(v: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Rotate unit level-frame vectors ``v`` (K,3) up their vertical circles by ``delta`` (K,)
    radians (negative lowers); azimuths unchanged (as hil.refraction does)."""
    horiz = np.hypot(v[:, 0], v[:, 1])
    up = np.stack([-v[:, 2] * v[:, 0] / horiz, -v[:, 2] * v[:, 1] / horiz, horiz], -1)
    out = v * np.cos(delta)[:, None] + up * np.sin(delta)[:, None]
    return out / np.linalg.norm(out, axis=1, keepdims=True)

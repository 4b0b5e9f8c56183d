"""Frames and rotations of the suite, exactly as docs/conventions.md defines them.

All rotations are *frame* rotations (ERFA's ``rx``, ``ry``, ``rz``): ``R_x(t)`` re-expresses a
vector in a frame turned by ``t`` about x. A matrix ``R_X^Y`` maps coordinates in frame X to
coordinates in frame Y, ``v_Y = R_X^Y @ v_X``.

The chain from a pixel to the ITRS (paper eqs. 2-10)::

    v_op  (camera optical frame, unit ray of the pixel)            eq. 2
    v_B   = R_op^B  v_op,   R_B^op = R_zyz(A_i, 90 - E_i, -90 - FixAng_i)   eq. 3
    v_a   = R_B^a(rho, tau) v_B       (level frame)                 eq. 4
    v_a   = R_ENU^a(A) R_ITRS^ENU(Lambda, Phi) v_ITRS               eqs. 7-8

Angles passed to these functions are radians unless the name ends in ``_deg``.
"""

from __future__ import annotations

import math

import numpy as np

HALF_PI = 0.5 * np.pi


def rot_x(t: float) -> np.ndarray:
    """Frame rotation about x by ``t`` radians (ERFA ``rx``)."""
    c, s = np.cos(t), np.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def rot_y(t: float) -> np.ndarray:
    """Frame rotation about y by ``t`` radians (ERFA ``ry``)."""
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def rot_z(t: float) -> np.ndarray:
    """Frame rotation about z by ``t`` radians (ERFA ``rz``)."""
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_zyz(a: float, b: float, c: float) -> np.ndarray:
    """``R_zyz(a, b, c) = R_z(c) @ R_y(b) @ R_z(a)`` (radians)."""
    return rot_z(c) @ rot_y(b) @ rot_z(a)


def itrs_to_enu(lat: float, lon: float) -> np.ndarray:
    """``R_ITRS^ENU`` at latitude ``lat`` and longitude ``lon`` (radians, east positive).

    Rows are E, N, U (docs/conventions.md), equal to ``R_zyz(lon, 90 deg - lat, 90 deg)`` (eq. 7).
    With astronomic (Phi, Lambda) this is the plumb-line frame; with geodetic (phi, lambda) the
    ellipsoid-normal frame.
    """
    sp, cp = np.sin(lat), np.cos(lat)
    sl, cl = np.sin(lon), np.cos(lon)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


def enu_to_level(azimuth: float) -> np.ndarray:
    """``R_ENU^a = R_z(90 deg - A)`` for the azimuth A of X_a, from north towards east (eq. 1)."""
    return rot_z(HALF_PI - azimuth)


def itrs_to_level(lat: float, lon: float, azimuth: float) -> np.ndarray:
    """The Wahba attitude ``R = R_ENU^a R_ITRS^ENU`` of eq. 8 (radians): ``v_a = R v_ITRS``."""
    return enu_to_level(azimuth) @ itrs_to_enu(lat, lon)


def level_from_attitude(r: np.ndarray) -> tuple[float, float, float]:
    """Invert :func:`itrs_to_level`: (Phi, Lambda, A) in radians from R.

    Row 3 of R is the up vector U in the ITRS (so latitude and longitude); row 1 is X_a, whose
    azimuth is measured from N towards E (docs/conventions.md, "The solution"). Longitude in (-pi, pi],
    azimuth in [0, 2 pi).
    """
    up = r[2]
    lat = float(np.arctan2(up[2], np.hypot(up[0], up[1])))
    lon = float(np.arctan2(up[1], up[0]))
    enu = itrs_to_enu(lat, lon)
    xa = enu @ r[0]
    az = float(np.arctan2(xa[0], xa[1])) % (2.0 * np.pi)
    return lat, lon, az


def body_to_level(rho: float, tau: float) -> np.ndarray:
    """``R_B^a(rho, tau)`` (eq. 4): columns are X_B, Y_B, Z_B in the level frame.

    ``rho`` is the angle of X_B above the horizontal plane, ``tau`` that of Y_B, radians,
    positive when the axis points up (docs/conventions.md, "Tilt"). Valid while
    sin^2 tau (1 + tan^2 rho) < 1, i.e. for any physically possible pair of tilts.
    """
    rho, tau = float(rho), float(tau)
    sr, cr, tr = math.sin(rho), math.cos(rho), math.tan(rho)
    st = math.sin(tau)
    y2 = 1.0 - st * st - (st * tr) ** 2
    if not y2 > 0.0:
        raise ValueError(f"tilt ({math.degrees(rho)} deg, {math.degrees(tau)} deg) is not possible")
    x0, x1, x2 = cr, 0.0, sr  # X_B
    y0, y1, y2 = -st * tr, math.sqrt(y2), st  # Y_B; Z_B = X_B x Y_B
    return np.array([[x0, y0, x1 * y2 - x2 * y1],
                     [x1, y1, x2 * y0 - x0 * y2],
                     [x2, y2, x0 * y1 - x1 * y0]])


def tilt_of_body(r_b_a: np.ndarray) -> tuple[float, float]:
    """(rho, tau) in radians of a body attitude in the level frame (columns X_B, Y_B, Z_B)."""
    return float(np.arcsin(r_b_a[2, 0])), float(np.arcsin(r_b_a[2, 1]))


def body_to_camera(azimuth: float, elevation: float, roll: float) -> np.ndarray:
    """``R_B^op = R_zyz(A_i, 90 deg - E_i, -90 deg - FixAng_i)`` (eq. 3), radians.

    The boresight z_op in the body frame is (cos A cos E, sin A cos E, sin E).
    """
    return rot_zyz(azimuth, HALF_PI - elevation, -HALF_PI - roll)


def norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm along the last axis (``np.linalg.norm(v, axis=-1)`` without its per-call
    overhead)."""
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def unit(v: np.ndarray) -> np.ndarray:
    """Normalise vectors along the last axis."""
    v = np.asarray(v, dtype=float)
    return v / norm(v)[..., None]


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (radians) between vectors along the last axis, accurate at small angles."""
    a = unit(a)
    b = unit(b)
    return 2.0 * np.arctan2(norm(a - b), norm(a + b))


def perpendicular_basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (N, 3) perpendicular to each unit vector v (N, 3) and to each other
    (a tangent basis; the reference axis is z, or x for vectors within 26 deg of z)."""
    ref = np.where(np.abs(v[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    e1 = np.cross(v, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(v, e1)


def rotation_angle(r1: np.ndarray, r2: np.ndarray | None = None):
    """Angle (radians, in [0, pi]) of the rotation ``r1^T r2``, or of ``r1`` alone; stacks
    (..., 3, 3) give (...), one matrix a float. ``atan2`` of the skew part's norm (sin) and
    the trace (cos): accurate for any angle, near 0 and near pi alike."""
    r1 = np.asarray(r1, dtype=float)
    d = r1 if r2 is None else np.swapaxes(r1, -1, -2) @ np.asarray(r2, dtype=float)
    axis = np.stack([d[..., 2, 1] - d[..., 1, 2], d[..., 0, 2] - d[..., 2, 0], d[..., 1, 0] - d[..., 0, 1]], -1)
    trace = d[..., 0, 0] + d[..., 1, 1] + d[..., 2, 2]
    angle = np.arctan2(0.5 * np.linalg.norm(axis, axis=-1), 0.5 * (trace - 1.0))
    return float(angle) if angle.ndim == 0 else angle


def small_rotation(omega: np.ndarray) -> np.ndarray:
    """Rotation matrices ``exp([omega]x)`` (..., 3, 3) of rotation vectors ``omega`` (..., 3), radians.

    The active rotation by ``|omega|`` about ``omega`` (Rodrigues); ``small_rotation(-phi)`` is the
    *frame* rotation ``exp(-[phi]x)`` by ``|phi|`` about ``phi``. Leading axes broadcast; a row of NaN
    gives a matrix of NaN. Built through the unit quaternion ``(e, s) = (omega sin(t/2) / t,
    cos(t/2))``, ``t = |omega|``, as ``(s^2 - |e|^2) I + 2 e e^T + 2 s [e]x``: every term is a product of
    components no larger than 1, so the error stays at a few ulp for any angle and is exact at 0
    (``sin(t/2) / t`` is taken as 1/2 there).
    """
    omega = np.asarray(omega, dtype=float)
    angle = np.linalg.norm(omega, axis=-1)
    half = 0.5 * angle
    k = np.where(angle > 0.0, np.sin(half) / np.where(angle > 0.0, angle, 1.0), 0.5)
    q = np.concatenate([omega * k[..., None], np.cos(half)[..., None]], -1)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    e, s = q[..., :3], q[..., 3]
    ex = np.zeros(e.shape + (3,))
    ex[..., 0, 1], ex[..., 0, 2], ex[..., 1, 2] = -e[..., 2], e[..., 1], -e[..., 0]
    ex[..., 1, 0], ex[..., 2, 0], ex[..., 2, 1] = e[..., 2], -e[..., 1], e[..., 0]
    return ((s * s - np.sum(e * e, axis=-1))[..., None, None] * np.eye(3)
            + 2.0 * e[..., :, None] * e[..., None, :]
            + 2.0 * s[..., None, None] * ex)

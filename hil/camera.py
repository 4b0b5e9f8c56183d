"""The camera model of docs/conventions.md: pinhole + OpenCV Brown-Conrady distortion + mount.

Projection of a ray ``(x_op, y_op, z_op)`` in the optical frame (paper eq. 2)::

    x = x_op / z_op,  y = y_op / z_op,  r^2 = x^2 + y^2
    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = f_px x_d + c_u,  v = f_px y_d + c_v,  f_px = focal_length_mm / (pixel_size_um 1e-3)

Pixels: (u, v) = (column, row), integer values at pixel centres, (0, 0) the centre of the top-left
pixel. The mount (eq. 3) is ``R_B^op = R_zyz(A_i, 90 deg - E_i, -90 deg - FixAng_i)``.

Un-projection inverts the distortion with Newton's method on the 2x2 Jacobian (vectorised), which
converges to 1e-12 px in a few steps for the distortions a star camera has.

The model is implemented once, by the module-level functions :func:`distort`, :func:`undistort`,
:func:`project` and :func:`unproject`, which broadcast over leading axes: per-row intrinsics (the
Monte Carlo's trials, the calibration's cameras) are arrays ``f_px (...)``, ``pp (..., 2)`` and
``dist (..., 5)`` (OpenCV order k1, k2, p1, p2, k3). :class:`Camera`'s methods call them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace

import numpy as np

from hil.frames import body_to_camera


# ================================================================================ the model
def _terms(dist):
    """The five distortion terms k1, k2, p1, p2, k3 of ``dist`` (a 5-tuple of floats, kept as
    floats, or an array (..., 5), split along its last axis)."""
    if isinstance(dist, tuple):
        return dist
    d = np.asarray(dist, dtype=float)
    return tuple(d[..., i] for i in range(5))


def _pair(pp):
    """The principal point's (c_u, c_v) of ``pp`` (a pair of floats or an array (..., 2))."""
    if isinstance(pp, tuple):
        return pp
    p = np.asarray(pp, dtype=float)
    return p[..., 0], p[..., 1]


def _no_distortion(dist) -> bool:
    """True for ``None`` or all five terms zero."""
    return dist is None or not np.any(dist)


def distort(x, y, dist) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted (x, y) -> distorted (x_d, y_d) (Brown-Conrady).

    ``dist``: OpenCV k1, k2, p1, p2, k3, a 5-tuple or an array (..., 5) broadcasting with x, y.
    """
    k1, k2, p1, p2, k3 = _terms(dist)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort(xd, yd, dist, iterations: int = 8, groups=None) -> tuple[np.ndarray, np.ndarray]:
    """Invert :func:`distort` by Newton iterations on the 2x2 Jacobian (vectorised). ``dist`` as
    in :func:`distort`, or None for none.

    The iterations stop when every step is below 1e-15. With ``groups`` (integer labels >= 0, the
    shape of the result, e.g. the camera of each pixel) that test is made group by group: a group's
    rows stop together once all of its steps are below 1e-15, the others go on. One call with
    ``groups`` then gives, bit for bit, what one call per group gives (a row whose own step is
    already small still moves by about an ulp while the rest of its call converges, so a test per
    row would not).
    """
    xd = np.asarray(xd, dtype=float)
    yd = np.asarray(yd, dtype=float)
    if _no_distortion(dist):
        return xd.copy(), yd.copy()
    k1, k2, p1, p2, k3 = _terms(dist)
    x, y = xd.copy(), yd.copy()
    if groups is not None:
        groups = np.asarray(groups, dtype=int)
        active = np.ones(groups.shape, dtype=bool)
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        jxx = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        jxy = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        jyx = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        jyy = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        det = jxx * jyy - jxy * jyx
        dx = (jyy * fx - jxy * fy) / det
        dy = (jxx * fy - jyx * fx) / det
        big = ~(np.abs(dx) + np.abs(dy) < 1e-15)
        if groups is None:
            x = x - dx
            y = y - dy
            if not np.any(big):
                break
        else:
            x = np.where(active, x - dx, x)
            y = np.where(active, y - dy, y)
            running = np.bincount(groups[big & active], minlength=groups.max() + 1 if groups.size else 0) > 0
            active = running[groups]
            if not np.any(active):
                break
    return x, y


def project(v_op, f_px, pp, dist=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays in the optical frame (..., 3) -> pixel (u, v) (...) and a mask of rays in front
    (z_op > 1e-9; the others are projected as if z_op were 1).

    ``f_px`` (...) pixels, ``pp`` (..., 2) the principal point, ``dist`` (..., 5) or None (no
    distortion: the polynomial is skipped, which gives the same pixels up to the sign of zero).
    """
    v_op = np.asarray(v_op, dtype=float)
    z = v_op[..., 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    x, y = v_op[..., 0] / zs, v_op[..., 1] / zs
    if dist is not None:
        x, y = distort(x, y, dist)
    cu, cv = _pair(pp)
    return f_px * x + cu, f_px * y + cv, front


def unproject(u, v, f_px, pp, dist=None, iterations: int = 8, groups=None) -> np.ndarray:
    """Pixel (u, v) (...) -> unit rays in the optical frame (..., 3) (paper eq. 2); arguments as
    in :func:`project`, ``groups`` as in :func:`undistort` (the camera of each pixel, for the rays
    of several cameras in one call)."""
    cu, cv = _pair(pp)
    x, y = undistort((np.asarray(u, float) - cu) / f_px, (np.asarray(v, float) - cv) / f_px, dist, iterations,
                     groups)
    ray = np.stack([x, y, np.ones_like(x)], axis=-1)
    return ray / np.linalg.norm(ray, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Camera:
    """One star camera: intrinsics and mount in the body frame (device file ``[[camera]]``).

    Angles in degrees (as in the device file), lengths as their names say.
    """

    name: str
    resolution: tuple[int, int] = (1024, 768)
    pixel_size_um: float = 4.65
    focal_length_mm: float = 60.58
    principal_point_px: tuple[float, float] = (511.5, 383.5)
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    azimuth_deg: float = 0.0
    elevation_deg: float = 45.0
    roll_deg: float = 0.0
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    # --- derived quantities -------------------------------------------------------------
    @property
    def width(self) -> int:
        return int(self.resolution[0])

    @property
    def height(self) -> int:
        return int(self.resolution[1])

    @property
    def f_px(self) -> float:
        """Focal length in pixels."""
        return self.focal_length_mm / (self.pixel_size_um * 1e-3)

    @functools.cached_property
    def body_to_optical(self) -> np.ndarray:
        """``R_B^op`` (eq. 3); computed once per camera (read-only)."""
        r = body_to_camera(
            np.radians(self.azimuth_deg), np.radians(self.elevation_deg), np.radians(self.roll_deg)
        )
        r.setflags(write=False)
        return r

    @property
    def boresight_body(self) -> np.ndarray:
        """Unit boresight in the body frame."""
        return self.body_to_optical[2]

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Full horizontal and vertical field of view (deg) of the undistorted pinhole."""
        return (
            float(np.degrees(2 * np.arctan(0.5 * self.width / self.f_px))),
            float(np.degrees(2 * np.arctan(0.5 * self.height / self.f_px))),
        )

    @functools.cached_property
    def half_diagonal_rad(self) -> float:
        """Angle from the boresight to a corner of the sensor (radians, undistorted)."""
        return float(np.arctan(0.5 * np.hypot(self.width, self.height) / self.f_px))

    def with_(self, **changes) -> "Camera":
        """A copy with some fields changed."""
        return replace(self, **changes)

    # --- projection ---------------------------------------------------------------------
    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted (x, y) -> distorted (x_d, y_d) (Brown-Conrady, :func:`distort`)."""
        return distort(x, y, self.distortion)

    def undistort(self, xd: np.ndarray, yd: np.ndarray, iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Invert :meth:`distort` by Newton iterations (vectorised, :func:`undistort`)."""
        return undistort(xd, yd, self.distortion, iterations)

    def project_optical(self, v_op: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rays in the optical frame (N,3) -> pixel (u, v) and a mask of rays in front (z > 0)."""
        return project(np.atleast_2d(np.asarray(v_op, dtype=float)), self.f_px, self.principal_point_px,
                       self.distortion)

    def unproject_optical(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Pixel (u, v) -> unit rays in the optical frame (N,3) (paper eq. 2)."""
        return unproject(u, v, self.f_px, self.principal_point_px, self.distortion)

    def project_body(self, v_body: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit vectors in the body frame (N,3) -> (u, v, in_front)."""
        return self.project_optical(np.atleast_2d(v_body) @ self.body_to_optical.T)

    def unproject_body(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Pixel (u, v) -> unit rays in the body frame (eq. 3: ``v_B = (R_B^op)^T v_op``)."""
        return self.unproject_optical(u, v) @ self.body_to_optical

    def in_image(self, u: np.ndarray, v: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Mask of pixels inside the sensor, ``margin`` pixels away from the edge."""
        return (
            (u >= -0.5 + margin)
            & (u <= self.width - 0.5 - margin)
            & (v >= -0.5 + margin)
            & (v <= self.height - 0.5 - margin)
        )

    def pixel_scale_arcsec(self) -> float:
        """Angular size of one pixel at the principal point (arcsec)."""
        return float(np.degrees(1.0 / self.f_px) * 3600.0)


def unproject_cameras(cameras, which, u, v) -> np.ndarray:
    """Unit rays in the body frame (N, 3) of pixels ``(u, v)`` (N,) seen by ``cameras[which]``
    (``which`` (N,) camera indices): :func:`unproject` broadcast over the cameras' intrinsics in
    one call, Newton stopping camera by camera, then each camera's mount (eq. 3). The same rays,
    bit for bit, as :meth:`Camera.unproject_body` camera by camera."""
    which = np.asarray(which, dtype=int)
    f_px = np.array([c.f_px for c in cameras])[which]
    pp = np.array([c.principal_point_px for c in cameras], dtype=float)[which]
    dist = np.array([c.distortion for c in cameras], dtype=float)[which]
    rays = unproject(u, v, f_px, pp, dist, groups=which)
    out = np.empty(rays.shape)
    for k, cam in enumerate(cameras):
        sel = which == k
        out[sel] = rays[sel] @ cam.body_to_optical
    return out

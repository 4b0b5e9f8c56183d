"""The calibration's parameter vector and measurement model (paper eqs. 2-4, run forwards).

A star k seen by camera i in sample s is predicted as (docs/conventions.md)::

    v_ENU  = refraction(R_ITRS^ENU V_ITRS)               observed direction, astronomic ENU (eq. 7)
    v_B    = R_s v_ENU                                    body frame, R_s = R_ENU^B of the sample
    v_op   = R_i v_B,   R_i = R_B^op_i                    the camera's mount (eq. 3)
    (u, v) = f_px distort(x_op / z_op, y_op / z_op) + (c_u, c_v)      pinhole + Brown-Conrady (eq. 2)

and compared with its centroid. ``v_ENU`` does not depend on any parameter (the site, the time,
the catalogue and the recorded weather fix it), so it is computed once per star.

Parameters (the vector ``x`` that :func:`scipy.optimize.least_squares` sees):

* per camera, the free intrinsics among ``f_px, cu_px, cv_px, k1, k2, p1, p2`` as offsets from
  their start values (pixels for the first three, pure numbers for the distortion);
* per camera, the mount as a small rotation ``omega_i`` (arcsec, body axes) about the nominal
  mount of the device file: ``R_i = R_nom_i Rot(omega_i)^T``, where ``Rot(w)`` is the active
  rotation by the rotation vector ``w`` (Rodrigues, :func:`hil.frames.small_rotation`): the
  camera turned by ``omega_i`` in the body frame. ``omega_i,z > 0`` turns the boresight from X_B
  towards Y_B, i.e. raises the azimuth A_i;
* per sample, the body attitude as a small rotation ``eta_s`` (arcsec) of a start attitude:
  ``R_s = Rot(eta_s)^T R0_s``.

**Principal point.** In a 4.5 deg field a shift of the principal point by 1 px moves every star
by nearly the same 1 px, as a turn of the camera by 1/f_px rad does: the two are correlated to
0.98, and the least-squares steps (LSMR) converge slowly along that direction (condition
number 1.4e4 measured). So the mount is parametrised at fixed image-centre pointing: a
principal-point offset (dc_u, dc_v) from the start comes with the turn ``phi = (-dc_v / f,
dc_u / f, 0)`` about the optical axes, ``R_i = Rot(phi)^T R_nom_i Rot(omega_i)^T``, and leaves
the star at the image centre where it was (a frame turned by phi sees a ray v at
``v - phi x v``: for v = z_op that is (-phi_y, phi_x, 1), i.e. -dc in pixels). The reported
A_i, E_i, FixAng_i are those of the composed R_i.

**Gauge.** Turning the body frame by a rotation ``g`` while turning every mount back by it
(``omega_i -> omega_i + g``, ``eta_s -> eta_s + g`` to first order) leaves every prediction
unchanged: three directions of the parameter space are not observable from star images alone.
The fit removes them by the linear constraint ``sum_i omega_i = 0`` (the cameras' mean rotation
is the nominal one), i.e. the last camera's mount is ``omega_C-1 = -sum_{i<C-1} omega_i``
(:attr:`CalibrationModel.gauge_matrix`). :mod:`calibration.fit` then moves the result into the
documented final gauge (body Z along the turntable axis, and the azimuth about it either the
cameras' mean or a surveyed reference).

Units of ``x``: pixels, pure numbers, arcseconds (so that one unit moves a star by ~0.06-1 px
and the trust region sees a well-scaled problem).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation

from hil.camera import Camera
from hil.camera import project as camera_project
from hil.device import Device
from hil.frames import body_to_camera, perpendicular_basis, small_rotation
from hil.units import ARCSEC

#: The intrinsic slots of every camera, in this order (distortion as OpenCV's k1, k2, p1, p2).
INTRINSICS = ("f_px", "cu_px", "cv_px", "k1", "k2", "p1", "p2")
#: The intrinsics always fitted (k2 and p1, p2 only when the model choice asks for them:
#: calibration.fit, step 5).
DEFAULT_FREE = ("f_px", "cu_px", "cv_px", "k1")


#: 1-sigma (px) of the prior that keeps each principal point near the nominal one: the lens is
#: centred on the sensor to a mount tolerance of this order. The stars determine the principal
#: point to 5-20 px (it trades with the mount, module docstring), so the prior changes a fit of
#: many positions by a few per cent of its sigma; it stops a fit of few star patterns (one
#: turntable position) from wandering hundreds of pixels along that degeneracy.
PP_PRIOR_PX = 100.0


class ModelError(ValueError):
    """Inconsistent input to the calibration model (shapes, indices, parameter names)."""


# ------------------------------------------------------------------------------ rotations
def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) or (N,3), radians, of an active rotation matrix (3,3) or (N,3,3)."""
    return Rotation.from_matrix(r).as_rotvec()


def mount_angles_deg(r_b_op: np.ndarray) -> tuple[float, float, float]:
    """(A_i, E_i, FixAng_i) in degrees of a mount ``R_B^op = R_zyz(A, 90 - E, -90 - FixAng)``
    (eq. 3, docs/conventions.md): the boresight (row 3) is (cos A cos E, sin A cos E, sin E), and the
    remaining rotation about it is ``R_z(-90 deg - FixAng)``."""
    r = np.asarray(r_b_op, dtype=float)
    bore = r[2]
    elev = math.asin(max(-1.0, min(1.0, bore[2])))
    azim = math.atan2(bore[1], bore[0])
    # body_to_camera(A, E, -90 deg) = R_y(90 - E) R_z(A), so what is left is R_z(-90 deg - FixAng)
    rest = r @ body_to_camera(azim, elev, -0.5 * math.pi).T
    t = math.atan2(rest[0, 1], rest[0, 0])
    roll = -0.5 * math.pi - t
    roll = (roll + math.pi) % (2.0 * math.pi) - math.pi
    return math.degrees(azim), math.degrees(elev), math.degrees(roll)


def regauge_mean_zero(mounts: np.ndarray, nominal: np.ndarray, attitudes: np.ndarray,
                      iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Turn the body frame so that the mounts' rotations about the nominal ones sum to zero.

    mounts, nominal: (C,3,3) R_B^op; attitudes: (S,3,3) R_ENU^B. Returns (mounts, attitudes) in
    the new body frame B' = H B (``R_B'^op = R_B^op H^T``, ``R_ENU^B' = H R_ENU^B``): the
    predictions ``R_B^op R_ENU^B`` do not change. With one camera its mount becomes the nominal.
    """
    m = np.array(mounts, dtype=float)
    a = np.array(attitudes, dtype=float)
    for _ in range(iterations):
        omega = mount_rotvecs(m, nominal)
        h = small_rotation(-omega.mean(axis=0))  # Rot(omega'') = H Rot(omega)
        m = m @ h.T
        a = h[None] @ a
    return m, a


def mount_rotvecs(mounts: np.ndarray, nominal: np.ndarray) -> np.ndarray:
    """(C,3) rotation vectors omega_i (radians, body axes) with ``R_i = R_nom_i Rot(omega_i)^T``."""
    rot = np.transpose(mounts, (0, 2, 1)) @ nominal  # Rot(omega) = R_i^T R_nom_i
    return matrix_to_rotvec(rot).reshape(-1, 3)


# ---------------------------------------------------------------------------- observations
@dataclass(frozen=True)
class StarObs:
    """Identified stars, one row per star and frame.

    camera, sample: indices (into the model's cameras and samples); u, v: centroid (px,
    docs/conventions.md); sigma_px: the centroider's 1-sigma per axis (px); enu: observed (refracted)
    apparent unit vector in the site's astronomic ENU frame; hip: Hipparcos number; mag: Hp.
    """

    camera: np.ndarray
    sample: np.ndarray
    u: np.ndarray
    v: np.ndarray
    sigma_px: np.ndarray
    enu: np.ndarray
    hip: np.ndarray
    mag: np.ndarray

    def __post_init__(self):
        n = len(self.u)
        for name in ("camera", "sample", "v", "sigma_px", "hip", "mag"):
            if len(getattr(self, name)) != n:
                raise ModelError(f"StarObs.{name} has {len(getattr(self, name))} rows, u has {n}")
        if np.asarray(self.enu).shape != (n, 3):
            raise ModelError(f"StarObs.enu must be ({n}, 3), got {np.asarray(self.enu).shape}")

    def __len__(self) -> int:
        return int(len(self.u))

    def subset(self, mask_or_index) -> "StarObs":
        """The rows selected by a boolean mask or an index array."""
        return StarObs(**{k: np.asarray(getattr(self, k))[mask_or_index] for k in
                          ("camera", "sample", "u", "v", "sigma_px", "enu", "hip", "mag")})

    @staticmethod
    def concatenate(parts: list["StarObs"]) -> "StarObs":
        """Rows of several StarObs in order (an empty list gives no rows)."""
        keys = ("camera", "sample", "u", "v", "sigma_px", "enu", "hip", "mag")
        if not parts:
            return StarObs(np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros(0), np.zeros(0),
                           np.zeros((0, 3)), np.zeros(0, int), np.zeros(0))
        return StarObs(**{k: np.concatenate([np.asarray(getattr(p, k)) for p in parts]) for k in keys})


# ------------------------------------------------------------------------------ the model
@dataclass
class CameraStart:
    """Start (and fixed) values of one camera's intrinsics: f_px, cu_px, cv_px, k1, k2, p1, p2,
    and the free ones among them."""

    values: dict
    free: tuple[str, ...] = DEFAULT_FREE

    def __post_init__(self):
        bad = [n for n in self.free if n not in INTRINSICS]
        if bad:
            raise ModelError(f"unknown intrinsic parameter(s) {bad}; known: {', '.join(INTRINSICS)}")
        missing = [n for n in INTRINSICS if n not in self.values]
        if missing:
            raise ModelError(f"start values missing for {missing}")

    @classmethod
    def from_camera(cls, cam: Camera, free=DEFAULT_FREE) -> "CameraStart":
        k1, k2, p1, p2, _ = cam.distortion
        return cls({"f_px": cam.f_px, "cu_px": cam.principal_point_px[0], "cv_px": cam.principal_point_px[1],
                    "k1": k1, "k2": k2, "p1": p1, "p2": p2}, tuple(free))


@dataclass
class CalibrationModel:
    """Parameter layout and predictions for C cameras and S samples (module docstring).

    nominal: the device file's cameras (names, sensor, nominal mounts, k3); starts: one
    :class:`CameraStart` per camera; mounts0: (C,3,3) start mounts R_B^op (they must satisfy the
    gauge, see :func:`regauge_mean_zero`); attitudes0: (S,3,3) start attitudes R_ENU^B;
    pp_prior_px: 1-sigma (px) of a Gaussian prior of each free principal point about the
    nominal one (None: no prior), :data:`PP_PRIOR_PX`.
    """

    nominal: tuple[Camera, ...]
    starts: list[CameraStart]
    mounts0: np.ndarray
    attitudes0: np.ndarray
    pp_prior_px: float | None = PP_PRIOR_PX
    names: list[str] = field(init=False)
    _slots: list = field(init=False, repr=False)

    def __post_init__(self):
        c = len(self.nominal)
        if c < 1 or len(self.starts) != c:
            raise ModelError(f"need one CameraStart per camera ({c}), got {len(self.starts)}")
        self.mounts0 = np.asarray(self.mounts0, dtype=float).reshape(c, 3, 3)
        self.attitudes0 = np.asarray(self.attitudes0, dtype=float).reshape(-1, 3, 3)
        self.r_nom = np.array([cam.body_to_optical for cam in self.nominal])
        self.omega0 = mount_rotvecs(self.mounts0, self.r_nom) / ARCSEC  # arcsec
        names, slots = [], []
        for i, (cam, st) in enumerate(zip(self.nominal, self.starts)):
            for p in INTRINSICS:
                if p in st.free:
                    slots.append(("intr", i, INTRINSICS.index(p)))
                    names.append(f"{cam.name}.{p}")
        self.n_intrinsic = len(names)
        for i in range(c - 1):
            for a, axis in enumerate("xyz"):
                slots.append(("omega", i, a))
                names.append(f"{self.nominal[i].name}.omega_{axis}")
        self.n_mount = 3 * (c - 1)
        for s in range(self.n_samples):
            for a, axis in enumerate("xyz"):
                slots.append(("eta", s, a))
                names.append(f"sample{s}.eta_{axis}")
        self.names = names
        self._slots = slots
        self._intr_cols = np.array([k for k, sl in enumerate(slots) if sl[0] == "intr"], dtype=int)
        self._intr_cam = np.array([sl[1] for sl in slots if sl[0] == "intr"], dtype=int)
        self._intr_par = np.array([sl[2] for sl in slots if sl[0] == "intr"], dtype=int)
        self.start_intrinsics = np.array([[st.values[p] for p in INTRINSICS] for st in self.starts], dtype=float)
        self.k3 = np.array([cam.distortion[4] for cam in self.nominal], dtype=float)
        pp = [(k, cam, par) for k, cam, par in zip(self._intr_cols, self._intr_cam, self._intr_par) if par in (1, 2)]
        self._pp_cols = np.array([k for k, _, _ in pp], dtype=int)
        self._pp_cam = np.array([c for _, c, _ in pp], dtype=int)
        self._pp_par = np.array([p for _, _, p in pp], dtype=int)
        self._pp_nominal = np.array([self.nominal[c].principal_point_px[p - 1] for _, c, p in pp], dtype=float)

    # --- layout ----------------------------------------------------------------------------
    @property
    def n_cameras(self) -> int:
        return len(self.nominal)

    @property
    def n_samples(self) -> int:
        return int(self.attitudes0.shape[0])

    @property
    def n_params(self) -> int:
        return len(self.names)

    @property
    def eta_offset(self) -> int:
        """Index of the first attitude parameter in x."""
        return self.n_intrinsic + self.n_mount

    def x0(self) -> np.ndarray:
        """Start vector: intrinsic offsets 0, the start mounts' omega, attitude offsets 0."""
        x = np.zeros(self.n_params)
        x[self.n_intrinsic:self.eta_offset] = self.omega0[:-1].ravel() if self.n_cameras > 1 else []
        return x

    @property
    def gauge_matrix(self) -> np.ndarray:
        """(3C, 3(C-1)) map from the free mounts to all of them: omega = T omega_free, the last
        camera's being minus the sum of the others' (the gauge sum_i omega_i = 0)."""
        c = self.n_cameras
        t = np.zeros((3 * c, 3 * (c - 1)))
        for i in range(c - 1):
            t[3 * i:3 * i + 3, 3 * i:3 * i + 3] = np.eye(3)
            t[3 * (c - 1):, 3 * i:3 * i + 3] = -np.eye(3)
        return t

    # --- unpacking -------------------------------------------------------------------------
    def intrinsics(self, x: np.ndarray) -> np.ndarray:
        """(C, 7) intrinsics f_px, cu, cv, k1, k2, p1, p2 at x."""
        out = self.start_intrinsics.copy()
        out[self._intr_cam, self._intr_par] += x[self._intr_cols]
        return out

    def omegas(self, x: np.ndarray) -> np.ndarray:
        """(C,3) mount rotation vectors omega_i, arcsec (gauge: they sum to zero)."""
        c = self.n_cameras
        free = x[self.n_intrinsic:self.eta_offset].reshape(c - 1, 3)
        return np.vstack([free, -free.sum(axis=0, keepdims=True)])

    def mounts(self, x: np.ndarray) -> np.ndarray:
        """(C,3,3) R_B^op_i = Rot(phi_i)^T R_nom_i Rot(omega_i)^T, where phi_i (optical axes)
        turns the camera so that its principal-point offset from the start value moves no star
        at the image centre (module docstring, "principal point")."""
        rot = small_rotation(self.omegas(x) * ARCSEC)
        mounts = self.r_nom @ np.transpose(rot, (0, 2, 1))
        intr = self.intrinsics(x)
        dc = intr[:, 1:3] - self.start_intrinsics[:, 1:3]
        phi = np.column_stack([-dc[:, 1] / intr[:, 0], dc[:, 0] / intr[:, 0], np.zeros(len(dc))])
        return np.transpose(small_rotation(phi), (0, 2, 1)) @ mounts

    def etas(self, x: np.ndarray) -> np.ndarray:
        """(S,3) attitude offsets eta_s, arcsec."""
        return x[self.eta_offset:].reshape(self.n_samples, 3)

    def attitudes(self, x: np.ndarray) -> np.ndarray:
        """(S,3,3) R_ENU^B of every sample: Rot(eta_s)^T R0_s."""
        rot = small_rotation(self.etas(x) * ARCSEC)
        return np.transpose(rot, (0, 2, 1)) @ self.attitudes0

    def cameras(self, x: np.ndarray, mounts: np.ndarray | None = None) -> list[Camera]:
        """The cameras at x as :class:`hil.camera.Camera` (mounts in this model's body frame,
        unless ``mounts`` (C,3,3) is given)."""
        intr = self.intrinsics(x)
        mounts = self.mounts(x) if mounts is None else mounts
        return [camera_from(nom, intr[i], mounts[i]) for i, nom in enumerate(self.nominal)]

    # --- predictions -----------------------------------------------------------------------
    def predict(self, x: np.ndarray, obs: StarObs) -> tuple[np.ndarray, np.ndarray]:
        """Predicted pixel (u, v) of every star at x."""
        return project(self.intrinsics(x), self.mounts(x), self.attitudes(x), obs, self.k3)

    @property
    def n_prior(self) -> int:
        """Rows of the principal-point prior at the end of :meth:`residuals`."""
        return 0 if self.pp_prior_px is None else len(self._pp_cols)

    def residuals(self, x: np.ndarray, obs: StarObs, sigma: np.ndarray) -> np.ndarray:
        """(2K + P,) normalised residuals: ((u_pred - u) / sigma, then (v_pred - v) / sigma),
        then the principal-point prior ((c - c_nominal) / pp_prior_px per free c)."""
        u, v = self.predict(x, obs)
        parts = [(u - obs.u) / sigma, (v - obs.v) / sigma]
        if self.n_prior:
            intr = self.intrinsics(x)
            parts.append((intr[self._pp_cam, self._pp_par] - self._pp_nominal) / self.pp_prior_px)
        return np.concatenate(parts)

    def sparsity(self, obs: StarObs):
        """Jacobian structure (2K + prior rows, P) as a sparse 0/1 matrix: a star depends on its
        camera's intrinsics, its sample's attitude and the mounts (the last camera's on all of
        them); a prior row on its principal-point parameter."""
        k = len(obs)
        cam = np.asarray(obs.camera)
        smp = np.asarray(obs.sample)
        rows, cols = [], []
        star = np.arange(k)
        for col, ci in zip(self._intr_cols, self._intr_cam):
            sel = star[cam == ci]
            rows.append(sel)
            cols.append(np.full(sel.size, col))
        c = self.n_cameras
        for i in range(c - 1):
            sel = star[(cam == i) | (cam == c - 1)]
            for a in range(3):
                rows.append(sel)
                cols.append(np.full(sel.size, self.n_intrinsic + 3 * i + a))
        for a in range(3):
            rows.append(star)
            cols.append(self.eta_offset + 3 * smp + a)
        r = np.concatenate(rows)
        cc = np.concatenate(cols)
        r2 = np.concatenate([r, r + k, 2 * k + np.arange(self.n_prior)])
        c2 = np.concatenate([cc, cc, self._pp_cols[:self.n_prior]])
        return coo_matrix((np.ones(r2.size), (r2, c2)), shape=(2 * k + self.n_prior, self.n_params)).tocsr()

    def with_free(self, camera: int, free: tuple[str, ...], x: np.ndarray) -> tuple["CalibrationModel", np.ndarray]:
        """A model whose camera ``camera`` fits the intrinsics ``free``, started at x's values
        (the other cameras unchanged); returns (model, its start vector)."""
        intr = self.intrinsics(x)
        starts = []
        for i, st in enumerate(self.starts):
            values = {p: float(intr[i, j]) for j, p in enumerate(INTRINSICS)}
            starts.append(CameraStart(values, tuple(free) if i == camera else st.free))
        model = CalibrationModel(self.nominal, starts, self.mounts(x), self.attitudes(x), self.pp_prior_px)
        return model, model.x0()


def camera_from(nominal: Camera, intr: np.ndarray, mount: np.ndarray) -> Camera:
    """A :class:`hil.camera.Camera` like ``nominal`` with intrinsics ``intr`` (f_px, cu, cv, k1,
    k2, p1, p2; k3 kept) and the mount ``R_B^op`` (3,3) as A_i, E_i, FixAng_i."""
    az, el, roll = mount_angles_deg(mount)
    az = nominal.azimuth_deg + _wrap_deg(az - nominal.azimuth_deg)  # stay next to the nominal
    roll = nominal.roll_deg + _wrap_deg(roll - nominal.roll_deg)
    k3 = nominal.distortion[4]
    return replace(nominal, focal_length_mm=float(intr[0]) * nominal.pixel_size_um * 1e-3,
                   principal_point_px=(float(intr[1]), float(intr[2])),
                   distortion=(float(intr[3]), float(intr[4]), float(intr[5]), float(intr[6]), float(k3)),
                   azimuth_deg=az, elevation_deg=el, roll_deg=roll, extra={})


def _wrap_deg(a: float) -> float:
    """An angle (deg) wrapped into [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


def project(intr: np.ndarray, mounts: np.ndarray, attitudes: np.ndarray, obs: StarObs,
            k3: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (u, v) of every star for intrinsics (C,7), mounts (C,3,3) and attitudes (S,3,3)
    (eqs. 2-3; the model of :func:`hil.camera.project`, with k3 = 0 unless given per camera)."""
    cam = np.asarray(obs.camera)
    r = mounts[cam] @ attitudes[np.asarray(obs.sample)]
    v_op = np.einsum("kij,kj->ki", r, obs.enu)
    p = intr[cam]
    k3v = np.zeros(cam.shape) if k3 is None else np.asarray(k3, dtype=float)[cam]
    u, v, _ = camera_project(v_op, p[:, 0], p[:, 1:3], np.column_stack([p[:, 3:7], k3v]))
    return u, v


# ------------------------------------------------------------------- field geometry helpers
#: The reported parameters of one camera, in the device file's units (angles in degrees).
CAMERA_PARAMS = ("f_px", "cu_px", "cv_px", "k1", "k2", "p1", "p2", "azimuth_deg", "elevation_deg", "roll_deg")
#: Finite-difference steps of :func:`ray_jacobian` per camera parameter (central differences:
#: the truncation error is ~step^2 times the third derivative, far below 1e-6 arcsec here).
_RAY_STEPS = np.array([0.01, 0.01, 0.01, 1e-4, 1e-3, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6])


def camera_vector(cam: Camera) -> np.ndarray:
    """(10,) the camera's :data:`CAMERA_PARAMS`: f_px, cu, cv (px), k1, k2, p1, p2, A, E, FixAng (deg)."""
    k1, k2, p1, p2, _ = cam.distortion
    return np.array([cam.f_px, cam.principal_point_px[0], cam.principal_point_px[1], k1, k2, p1, p2,
                     cam.azimuth_deg, cam.elevation_deg, cam.roll_deg], dtype=float)


def camera_with_vector(cam: Camera, p: np.ndarray) -> Camera:
    """``cam`` with the :data:`CAMERA_PARAMS` ``p`` (inverse of :func:`camera_vector`)."""
    return replace(cam, focal_length_mm=float(p[0]) * cam.pixel_size_um * 1e-3,
                   principal_point_px=(float(p[1]), float(p[2])),
                   distortion=(float(p[3]), float(p[4]), float(p[5]), float(p[6]), float(cam.distortion[4])),
                   azimuth_deg=float(p[7]), elevation_deg=float(p[8]), roll_deg=float(p[9]))


def field_grid(cam: Camera, nx: int = 17, ny: int = 13) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres (u, v) of an nx x ny grid spanning the sensor from corner pixel to corner
    pixel (flattened, row-major)."""
    uu, vv = np.meshgrid(np.linspace(0.0, cam.width - 1.0, nx), np.linspace(0.0, cam.height - 1.0, ny))
    return uu.ravel(), vv.ravel()


def ray_angles_arcsec(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (arcsec) between unit vectors (N,3), accurate at small angles."""
    return 2.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1)) / ARCSEC


def ray_jacobian(cam: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 2, 10) derivative of the body-frame ray of pixel (u, v) in the two tangent directions
    (arcsec) with respect to :data:`CAMERA_PARAMS` (their units), by central differences."""
    p0 = camera_vector(cam)
    r0 = cam.unproject_body(u, v)
    e1, e2 = perpendicular_basis(r0)
    out = np.zeros((r0.shape[0], 2, p0.size))
    for j, h in enumerate(_RAY_STEPS):
        dp = np.zeros_like(p0)
        dp[j] = h
        rp = camera_with_vector(cam, p0 + dp).unproject_body(u, v)
        rm = camera_with_vector(cam, p0 - dp).unproject_body(u, v)
        d = (rp - rm) / (2.0 * h) / ARCSEC
        out[:, 0, j] = np.sum(d * e1, axis=1)
        out[:, 1, j] = np.sum(d * e2, axis=1)
    return out


def projection_sigma_arcsec(cam: Camera, cov: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) predicted RMS angular error (arcsec) of the body-frame ray of each pixel, i.e.
    sqrt(trace) of its 2x2 covariance, from the covariance (10,10) of :data:`CAMERA_PARAMS`."""
    jac = ray_jacobian(cam, u, v)
    c2 = np.einsum("nij,jk,nlk->nil", jac, cov, jac)
    return np.sqrt(np.maximum(c2[:, 0, 0] + c2[:, 1, 1], 0.0))


def model_error_arcsec(est: Camera, true: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) angle (arcsec) between the body-frame rays of pixels (u, v) through two cameras."""
    return ray_angles_arcsec(est.unproject_body(u, v), true.unproject_body(u, v))


def calibration_tilt_arcsec(nominal: Device, true: Device, grid: tuple[int, int] = (17, 13)) -> tuple[float, float, float]:
    """How the true device's calibration errors act on a solve with the nominal device.

    Over a grid of pixels in every camera, the ray the solver computes (nominal camera model)
    and the true ray of that pixel differ by the best-fit small rotation Q = I + [w]x (body
    frame, Wahba by SVD): the solver sees every star rotated by w. A rotation -w_y about Y_B
    lifts stars along X_B as an inclinometer bias b_rho does, +w_x about X_B as b_tau, and w_z
    about the vertical turns the solved azimuth. Returns (b_rho, b_tau, dA) arcsec: the
    inclinometer-bias equivalent and the azimuth change."""
    from hil.wahba import solve_svd

    seen, real = [], []
    for cn, ct in zip(nominal.cameras, true.cameras):
        u, v = np.meshgrid(np.linspace(0, cn.width - 1, grid[0]), np.linspace(0, cn.height - 1, grid[1]))
        seen.append(cn.unproject_body(u.ravel(), v.ravel()))
        real.append(ct.unproject_body(u.ravel(), v.ravel()))
    q = solve_svd(np.vstack(seen), np.vstack(real), np.ones(sum(len(s) for s in seen)), refine=False)
    w = 0.5 * np.array([q[2, 1] - q[1, 2], q[0, 2] - q[2, 0], q[1, 0] - q[0, 1]]) / ARCSEC
    return float(-w[1]), float(w[0]), float(w[2])

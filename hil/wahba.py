"""Solvers of Wahba's problem: the attitude that best maps reference directions onto observations.

The paper (Wang et al., Acta Photonica Sinica 44(9) 0923002, 2015, section 1.3.2) turns positioning and orientation
into Wahba's problem: with N identified stars, ``V_a^i ~ R V_ITRS^i`` (eq. 9) and R minimises the
loss of eq. 10. Here, as in Markley & Mortari (2000), the loss carries non-negative weights::

    J(A) = 1/2 sum_i w_i |b_i - A r_i|^2                                   (paper eq. 10)

``b_i`` (``obs``) are unit vectors in the observation frame (level frame C_a for the suite),
``r_i`` (``ref``) the same directions in the reference frame (ITRS), and the proper rotation
``A`` maps reference coordinates to observation coordinates, ``b = A r``, i.e. ``A = R`` of
eq. 8 (``R_ITRS^a`` in docs/conventions.md). Minimising J is maximising ``tr(A B^T)`` with the
attitude profile matrix ``B = sum_i w_i b_i r_i^T``.

Three independent solvers are provided, each for one problem and for a stack of problems:

* :func:`solve_svd` -- Markley's SVD method (1988): ``B = U S V^T``,
  ``A = U diag(1, 1, det U det V) V^T``.
* :func:`solve_qmethod` -- Davenport's q-method: the eigenvector of the largest eigenvalue of the
  4x4 matrix K (``numpy.linalg.eigh``).
* :func:`solve_quest` -- Shuster's QUEST: Newton iteration on the characteristic equation of K
  for lambda_max, then the quaternion from the adjoint (Gibbs-vector) formula, with Shuster's
  sequential rotations by 180 deg about a coordinate axis when the rotation is near 180 deg.

Precision. All three form the 3x3 profile matrix, in which a lightly weighted vector's share is
added to entries of the size of the heaviest weight; about an axis that only light vectors fix
they are then accurate to about ``1e-16 * w_max / h_min`` rad (``h_min``: weakest eigenvalue of
``sum w_i (I - b_i b_i^T)`` for unit-sum weights) -- ~1e-15 rad for comparable weights, but 1e-8
rad for sigmas of 1e-6 and 0.01 rad and 1e-4 rad if the two directions are also 0.01 rad apart
(Markley & Mortari's hard cases). By default every solver therefore ends with Newton steps on
the loss whose gradient is summed vector by vector in double-double arithmetic (:func:`refine`),
which restores ~1e-14 rad in those cases and changes nothing measurable otherwise;
``refine=False`` gives the textbook algorithm alone. QUEST also re-solves in the frame turned by
its first answer, because its lambda_max can be wrong by more than the eigenvalue gap there.

Inputs are normalised to unit length and the weights to unit sum (J and the optimum do not change
with the scale of the weights). Rows with zero weight are ignored whatever they hold, which is how a
stack of problems with different numbers of stars is padded. Bad input raises :class:`WahbaError`.

Quaternion convention: **scalar last**, ``q = (q1, q2, q3, q4) = (n sin(t/2), cos(t/2))``, with the
attitude matrix (Markley & Crassidis 2014, chapter 2)::

    A(q) = (q4^2 - |e|^2) I + 2 e e^T - 2 q4 [e x],      e = (q1, q2, q3)

which is the frame rotation by ``t`` about the unit axis ``n`` (``A(q)`` for ``n = z`` is
``R_z(t)`` of docs/conventions.md). Rotation errors are rotation vectors ``dtheta`` (radians) in the
observation frame, defined by ``A_est = exp(-[dtheta x]) A_true``: the estimated observation frame
is the true one turned by ``|dtheta|`` about ``dtheta`` (see :func:`rotation_error`).

References
----------
.. [1] G. Wahba, "A least squares estimate of satellite attitude", SIAM Review 7 (1965) 409.
.. [2] F. L. Markley, "Attitude determination using vector observations and the singular value
   decomposition", J. Astronautical Sciences 36 (1988) 245-258.
.. [3] M. D. Shuster and S. D. Oh, "Three-axis attitude determination from vector observations",
   J. Guidance and Control 4 (1981) 70-77.
.. [4] F. L. Markley and D. Mortari, "Quaternion attitude estimation using vector observations",
   J. Astronautical Sciences 48 (2000) 359-380.
.. [5] F. L. Markley and J. L. Crassidis, "Fundamentals of Spacecraft Attitude Determination and
   Control", Springer (2014), chapters 2 and 5.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from hil import frames as fr
from hil.errors import InputError

__all__ = [
    "WahbaError",
    "solve_svd",
    "solve_qmethod",
    "solve_quest",
    "solve_svd_batch",
    "solve_qmethod_batch",
    "solve_quest_batch",
    "refine",
    "attitude_covariance",
    "svd_rotation",
    "triad_pair",
    "attitude_information",
    "attitude_sigma",
    "wahba_loss",
    "quat_to_matrix",
    "matrix_to_quat",
    "rotation_error",
]

#: Two directions closer than this (radians, about 2e-4 arcsec), or closer to antiparallel, count
#: as parallel: a problem whose weighted vectors are all parallel leaves the rotation about them
#: undetermined.
PARALLEL_TOL_RAD = 1e-9

#: Smallest ratio of the weakest to the strongest eigenvalue of the information matrix
#: ``sum_i w_i (I - b_i b_i^T)`` for which :func:`attitude_covariance` returns a covariance; below
#: it the weakest variance is not computable in double precision.
MIN_INFORMATION_RATIO = 1e-14

#: Newton iterations of QUEST stop when the step is below this (lambda_max is 1 for the normalised
#: weights, so this is relative) or after ``_QUEST_MAX_ITER`` steps.
_QUEST_LAMBDA_TOL = 1e-15
_QUEST_MAX_ITER = 100

#: QUEST applies a 180 deg sequential rotation when |q4| of the unrotated solution is below this,
#: i.e. when the rotation angle exceeds 2 acos(0.5) = 120 deg. Any threshold bounded away from 0
#: keeps the Gibbs vector finite; 1/2 is the most that can always be reached (see _quest_pass).
_QUEST_ROTATE_BELOW_Q4 = 0.5

#: The 180 deg frame rotations about x, y and z used by QUEST's sequential rotations.
_FLIPS = np.array([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])])


class WahbaError(InputError):
    """Input that does not define a Wahba problem (shape, NaN, weights, parallel vectors)."""


# ---------------------------------------------------------------------------------------------
# Input checks
# ---------------------------------------------------------------------------------------------

def _where(index) -> str:
    """Text naming the problem of a stack that failed a check (empty for a single problem)."""
    if index is None:
        return ""
    bad = np.flatnonzero(index)
    shown = ", ".join(str(i) for i in bad[:10]) + (", ..." if bad.size > 10 else "")
    return f" (problem{'s' if bad.size > 1 else ''} {shown} of the stack)"


def _as_vectors(name: str, v, batched: bool) -> np.ndarray:
    """``v`` as a float array of shape (N, 3), or (M, N, 3) when ``batched``."""
    a = np.asarray(v, dtype=float)
    ndim = 3 if batched else 2
    if a.ndim != ndim or a.shape[-1] != 3:
        want = "(M, N, 3)" if batched else "(N, 3)"
        raise WahbaError(f"{name} must have shape {want}, got {a.shape}")
    return a


def _as_weights(weights, shape: tuple) -> np.ndarray:
    """Weights of shape ``shape`` (N,) or (M, N); ``None`` gives equal weights."""
    if weights is None:
        return np.ones(shape)
    w = np.asarray(weights, dtype=float)
    if w.shape != shape:
        raise WahbaError(f"weights must have shape {shape} (one per vector), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise WahbaError("weights must be finite (got NaN or inf)")
    if np.any(w < 0.0):
        raise WahbaError(f"weights must be >= 0, got a minimum of {w.min():g}")
    return w


def _unit_rows(name: str, v: np.ndarray, used: np.ndarray, batched: bool) -> np.ndarray:
    """Rows of ``v`` normalised to unit length; unused rows (zero weight) become zero."""
    bad_value = used & ~np.all(np.isfinite(v), axis=-1)
    if np.any(bad_value):
        raise WahbaError(f"{name} holds NaN or inf in a vector with positive weight"
                         + _where(np.any(bad_value, axis=-1) if batched else None))
    v = np.where(used[..., None], v, 0.0)
    norm = np.linalg.norm(v, axis=-1)
    zero = used & ~(norm > 0.0)
    if np.any(zero):
        raise WahbaError(f"{name} holds a zero-length vector with positive weight"
                         + _where(np.any(zero, axis=-1) if batched else None))
    return v / np.where(used, norm, 1.0)[..., None]


def _check_spread(name: str, v: np.ndarray, w: np.ndarray, batched: bool) -> None:
    """Raise unless two of the weighted unit vectors ``v`` are more than PARALLEL_TOL_RAD from parallel.

    Every used vector is compared with the most heavily weighted one: if all lie within the
    tolerance of it (or of its opposite), all pairs are within twice the tolerance.
    """
    heavy = np.take_along_axis(v, np.argmax(w, axis=-1)[..., None, None], axis=-2)
    sine = np.linalg.norm(np.cross(v, heavy), axis=-1)
    parallel = np.max(np.where(w > 0.0, sine, 0.0), axis=-1) <= np.sin(PARALLEL_TOL_RAD)
    if np.any(parallel):
        raise WahbaError(f"the {name} vectors with positive weight are all parallel or "
                         "antiparallel (fewer than 2 non-parallel directions), so the rotation about "
                         "them is not determined" + _where(parallel if batched else None))


def _prepare(obs, ref, weights, batched: bool):
    """Checked unit vectors and unit-sum weights: (obs, ref, w) as float arrays."""
    b = _as_vectors("obs", obs, batched)
    r = _as_vectors("ref", ref, batched)
    if b.shape != r.shape:
        raise WahbaError(f"obs and ref must have the same shape, got {b.shape} and {r.shape}")
    if b.shape[-2] < 2:
        raise WahbaError(f"at least 2 vector pairs are needed, got {b.shape[-2]}")
    w = _as_weights(weights, b.shape[:-1])
    used = w > 0.0
    few = np.count_nonzero(used, axis=-1) < 2
    if np.any(few):
        raise WahbaError("fewer than 2 vectors have positive weight"
                         + _where(few if batched else None))
    b = _unit_rows("obs", b, used, batched)
    r = _unit_rows("ref", r, used, batched)
    w = w / np.sum(w, axis=-1, keepdims=True)
    _check_spread("ref", r, w, batched)
    _check_spread("obs", b, w, batched)
    return b, r, w


# ---------------------------------------------------------------------------------------------
# Quaternions, rotation errors
# ---------------------------------------------------------------------------------------------

def _cross_matrix(v: np.ndarray) -> np.ndarray:
    """``[v x]``, the matrix with ``[v x] u = v x u`` (stacks of 3-vectors)."""
    z = np.zeros_like(v[..., 0])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def quat_to_matrix(q) -> np.ndarray:
    """Attitude matrix of the scalar-last quaternion ``q`` (shape (..., 4), normalised here).

    ``A(q) = (q4^2 - |e|^2) I + 2 e e^T - 2 q4 [e x]``: the frame rotation by ``t`` about ``n`` for
    ``q = (n sin(t/2), cos(t/2))``. ``q`` and ``-q`` give the same matrix.
    """
    q = np.asarray(q, dtype=float)
    if q.shape[-1] != 4:
        raise WahbaError(f"a quaternion has 4 components (scalar last), got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n == 0.0):
        raise WahbaError("a quaternion must be finite and non-zero")
    q = q / n
    e, s = q[..., :3], q[..., 3]
    eye = np.eye(3)
    return ((s * s - np.sum(e * e, axis=-1))[..., None, None] * eye
            + 2.0 * e[..., :, None] * e[..., None, :]
            - 2.0 * s[..., None, None] * _cross_matrix(e))


def matrix_to_quat(a) -> np.ndarray:
    """Scalar-last unit quaternion of the rotation matrix ``a`` (shape (..., 3, 3)), with q4 >= 0.

    Shepperd's method: the quaternion is built from the largest of the four squared components,
    so it is accurate for any rotation angle. Inverse of :func:`quat_to_matrix`.
    """
    a = np.asarray(a, dtype=float)
    if a.shape[-2:] != (3, 3):
        raise WahbaError(f"a rotation matrix is 3x3, got shape {a.shape}")
    tr = np.trace(a, axis1=-2, axis2=-1)
    d = np.diagonal(a, axis1=-2, axis2=-1)
    # 4 q_k^2 for k = 1, 2, 3 and 4 q4^2.
    cand = np.stack([1.0 + 2.0 * d[..., 0] - tr, 1.0 + 2.0 * d[..., 1] - tr,
                     1.0 + 2.0 * d[..., 2] - tr, 1.0 + tr], -1)
    k = np.argmax(cand, axis=-1)
    a12, a21 = a[..., 0, 1], a[..., 1, 0]
    a13, a31 = a[..., 0, 2], a[..., 2, 0]
    a23, a32 = a[..., 1, 2], a[..., 2, 1]
    rows = np.stack([
        np.stack([cand[..., 0], a12 + a21, a13 + a31, a23 - a32], -1),
        np.stack([a21 + a12, cand[..., 1], a23 + a32, a31 - a13], -1),
        np.stack([a31 + a13, a32 + a23, cand[..., 2], a12 - a21], -1),
        np.stack([a23 - a32, a31 - a13, a12 - a21, cand[..., 3]], -1),
    ], -2)
    q = np.take_along_axis(rows, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def rotation_error(a_est, a_true) -> np.ndarray:
    """Rotation vector ``dtheta`` (radians, observation frame) with ``A_est = exp(-[dtheta x]) A_true``.

    Shapes (..., 3, 3) -> (..., 3). Accurate for any angle: the angle comes from ``atan2`` of the
    skew and symmetric parts of ``E = A_est A_true^T`` and the axis from the quaternion of E
    (Shepperd), so neither small angles nor angles near 180 deg lose precision.
    """
    e = np.asarray(a_est, dtype=float) @ np.swapaxes(np.asarray(a_true, dtype=float), -1, -2)
    q = matrix_to_quat(e)
    vec = q[..., :3]
    s = np.linalg.norm(vec, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    scale = np.where(s > 0.0, angle / np.where(s > 0.0, s, 1.0), 2.0)
    return vec * scale[..., None]


# ---------------------------------------------------------------------------------------------
# Common pieces
# ---------------------------------------------------------------------------------------------

def _profile(b: np.ndarray, r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Attitude profile matrix ``B = sum_i w_i b_i r_i^T`` (Markley & Mortari 2000)."""
    return np.einsum("...n,...ni,...nj->...ij", w, b, r)


def _z_vector(bm: np.ndarray) -> np.ndarray:
    """``z = sum_i w_i b_i x r_i = (B23 - B32, B31 - B13, B12 - B21)``."""
    return np.stack([bm[..., 1, 2] - bm[..., 2, 1], bm[..., 2, 0] - bm[..., 0, 2],
                     bm[..., 0, 1] - bm[..., 1, 0]], -1)


def _davenport_k(bm: np.ndarray) -> np.ndarray:
    """Davenport's 4x4 matrix, scalar last: ``K = [[S - s I, z], [z^T, s]]``, ``S = B + B^T``, ``s = tr B``.

    For the quaternion convention of :func:`quat_to_matrix`, ``tr(A(q) B^T) = q^T K q``.
    """
    sigma = np.trace(bm, axis1=-2, axis2=-1)
    k = np.zeros(bm.shape[:-2] + (4, 4))
    k[..., :3, :3] = bm + np.swapaxes(bm, -1, -2) - sigma[..., None, None] * np.eye(3)
    z = _z_vector(bm)
    k[..., :3, 3] = z
    k[..., 3, :3] = z
    k[..., 3, 3] = sigma
    return k


def wahba_loss(a, obs, ref, weights=None) -> np.ndarray:
    """Wahba's loss ``J(A) = 1/2 sum_i w_i |b_i - A r_i|^2`` (eq. 10) for the weights as given.

    ``a`` (3, 3) with ``obs``, ``ref`` (N, 3) and ``weights`` (N,), or stacks (M, 3, 3),
    (M, N, 3), (M, N). Vectors are used as given (not normalised); dimensionless.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(obs, dtype=float)
    r = np.asarray(ref, dtype=float)
    w = np.ones(b.shape[:-1]) if weights is None else np.asarray(weights, dtype=float)
    resid = b - np.einsum("...ij,...nj->...ni", a, r)
    return 0.5 * np.sum(w * np.sum(resid * resid, axis=-1), axis=-1)


# ---------------------------------------------------------------------------------------------
# Newton refinement on the loss
# ---------------------------------------------------------------------------------------------

#: Newton steps of the refinement; it stops earlier once every step is below _REFINE_TOL_RAD.
_REFINE_ITER = 6
_REFINE_TOL_RAD = 1e-15
#: Steps longer than this (radians) are not taken: the refinement only polishes a solution that
#: is already close, it does not search.
_REFINE_MAX_STEP_RAD = 0.05


_SPLIT = 134217729.0  # 2^27 + 1, Veltkamp's splitting constant for float64


def _two_sum(a: np.ndarray, b: np.ndarray):
    """``a + b = s + e`` exactly (Knuth's TwoSum)."""
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def _two_prod(a: np.ndarray, b: np.ndarray):
    """``a * b = p + e`` exactly (Dekker's TwoProduct with Veltkamp splitting)."""
    p = a * b
    ca = _SPLIT * a
    ah = ca - (ca - a)
    al = a - ah
    cb = _SPLIT * b
    bh = cb - (cb - b)
    bl = b - bh
    return p, ((ah * bh - p) + ah * bl + al * bh) + al * bl


def _dd_dot3(x: np.ndarray, y: np.ndarray):
    """``sum_k x_k y_k`` over the last axis (length 3) in double-double: (hi, lo)."""
    hi, lo = _two_prod(x[..., 0], y[..., 0])
    for k in (1, 2):
        p, e = _two_prod(x[..., k], y[..., k])
        hi, e2 = _two_sum(hi, p)
        lo = lo + e + e2
    return hi, lo


def _accurate_torques(a: np.ndarray, r: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(A r_i) x b_i`` with a relative (not absolute) error of about 1e-16.

    ``A r_i`` and ``b_i`` of a heavily weighted vector are nearly parallel, so their cross product
    is small; in plain double its components are differences of O(1) products with an absolute
    error of ~1e-16 in every direction, which Newton's step then divides by the weakest
    curvature. Here ``A r_i`` is formed in double-double arithmetic and the cross product from it,
    so only the final rounding remains.
    """
    vh, vl = [], []
    for k in range(3):
        h, l = _dd_dot3(a[:, None, k, :], r)
        vh.append(h)
        vl.append(l)
    out = []
    for i, j in ((1, 2), (2, 0), (0, 1)):
        # v_i b_j - v_j b_i with v = vh + vl exactly enough.
        p1, e1 = _two_prod(vh[i], b[..., j])
        p2, e2 = _two_prod(vh[j], b[..., i])
        s, e3 = _two_sum(p1, -p2)
        out.append(s + (e3 + e1 - e2 + vl[i] * b[..., j] - vl[j] * b[..., i]))
    return np.stack(out, -1)


def _newton_step(a: np.ndarray, b: np.ndarray, r: np.ndarray, w: np.ndarray):
    """Newton step ``dtheta`` (M, 3, radians) on the loss at attitudes ``a`` (see _refine_kernel)."""
    v = np.einsum("mij,mnj->mni", a, r)
    g = np.einsum("mn,mni->mi", w, _accurate_torques(a, r, b))
    bv = np.sum(b * v, axis=-1)
    h = (np.einsum("mn,ij->mij", w * bv, np.eye(3))
         - 0.5 * np.einsum("mn,mni,mnj->mij", w, b, v)
         - 0.5 * np.einsum("mn,mni,mnj->mij", w, v, b))
    mu, vec = np.linalg.eigh(h)
    # H is positive definite near the optimum; other directions get no step.
    inv_mu = np.where(mu > 0.0, 1.0 / np.where(mu > 0.0, mu, 1.0), 0.0)
    step = -np.einsum("mij,mj,mkj,mk->mi", vec, inv_mu, vec, g)
    return step


def _refine_kernel(a: np.ndarray, b: np.ndarray, r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Polish attitudes ``a`` (M, 3, 3) by Newton's method on the loss, vector by vector.

    With ``A = exp(-[dtheta x]) A_k`` and ``v_i = A_k r_i`` the loss is, to second order,
    ``J = J_k + g . dtheta + 1/2 dtheta^T H dtheta`` with::

        g = sum_i w_i v_i x b_i,    H = sum_i w_i ((b_i . v_i) I - (b_i v_i^T + v_i b_i^T) / 2),

    and the step is ``dtheta = -H^-1 g``. Why: the closed-form solvers all form the 3x3 profile
    matrix B, where the contribution of a lightly weighted vector is added to entries of the order
    of the heaviest weight, so about an axis that only light vectors determine they are accurate
    to about ``1e-16 * w_max / h_min`` rad (``h_min`` the weakest eigenvalue of H for unit-sum
    weights): 1e-8 rad for weights 1e12 and 1e4 on orthogonal vectors, 1e-4 rad if the light
    vector is 0.01 rad from the heavy one. The gradient here is a sum of per-vector torques
    computed to full relative precision (:func:`_accurate_torques`), so the Newton step recovers
    the optimum to ~1e-15 rad; H only sets the convergence rate.

    A step is taken only if it is finite, shorter than _REFINE_MAX_STEP_RAD, and the Newton step
    from where it leads is shorter than the step itself (the monotonicity test of Newton's method:
    steps shrink, quadratically, only inside the region of convergence). The loss itself cannot
    rank the last steps: its change there is below its own rounding.
    """
    step = _newton_step(a, b, r, w)
    size = np.linalg.norm(step, axis=-1)
    for _ in range(_REFINE_ITER):
        ok = np.all(np.isfinite(step), axis=-1) & (size <= _REFINE_MAX_STEP_RAD)
        trial = fr.small_rotation(np.where(ok[:, None], -step, 0.0)) @ a  # exp(-[step x])
        step_t = _newton_step(trial, b, r, w)
        size_t = np.linalg.norm(step_t, axis=-1)
        ok &= size_t < size
        a = np.where(ok[:, None, None], trial, a)
        if not np.any(ok & (size > _REFINE_TOL_RAD)):
            break
        step = np.where(ok[:, None], step_t, step)
        size = np.where(ok, size_t, size)
    return a


def _single(kernel, obs, ref, weights, refine: bool) -> np.ndarray:
    """Run a batched kernel on one problem."""
    b, r, w = _prepare(obs, ref, weights, batched=False)
    a = kernel(b[None], r[None], w[None])
    return (_refine_kernel(a, b[None], r[None], w[None]) if refine else a)[0]


def _batch(kernel, obs, ref, weights, refine: bool) -> np.ndarray:
    """Run a batched kernel on a stack of problems."""
    b, r, w = _prepare(obs, ref, weights, batched=True)
    a = kernel(b, r, w)
    return _refine_kernel(a, b, r, w) if refine else a


def refine(a, obs, ref, weights=None) -> np.ndarray:
    """Polish an attitude by Newton's method on Wahba's loss (see the solvers' ``refine`` option).

    ``a`` (3, 3) a rotation near the optimum, ``obs``, ``ref``, ``weights`` as for
    :func:`solve_svd`; or stacks (M, 3, 3), (M, N, 3), (M, N). Returns the polished rotation(s).
    Only Newton steps shorter than 0.05 rad that make the next step shorter are taken, so an
    attitude far from the optimum comes back unchanged: this polishes, it does not search. With
    very unequal weights Newton's region is narrow across the well-determined axes (about
    ``sqrt(h_min / w_max)`` rad) but wide along the weak one, which is where the closed-form
    solutions' errors lie.
    """
    a = np.asarray(a, dtype=float)
    batched = a.ndim == 3
    if a.shape[-2:] != (3, 3) or a.ndim not in (2, 3):
        raise WahbaError(f"a must have shape (3, 3) or (M, 3, 3), got {a.shape}")
    b, r, w = _prepare(obs, ref, weights, batched=batched)
    if not batched:
        return _refine_kernel(a[None], b[None], r[None], w[None])[0]
    if a.shape[0] != b.shape[0]:
        raise WahbaError(f"a holds {a.shape[0]} attitudes for {b.shape[0]} problems")
    return _refine_kernel(a, b, r, w)


_SOLVER_DOC = """

    Parameters
    ----------
    obs : (N, 3) array
        Unit vectors ``b_i`` in the observation frame (level frame for the suite).
    ref : (N, 3) array
        Unit vectors ``r_i`` of the same directions in the reference frame (ITRS).
    weights : (N,) array, optional
        ``w_i >= 0``, typically ``1 / sigma_i^2`` (sigma in radians); equal when omitted.
        Zero-weight rows are ignored.
    refine : bool, default True
        Polish the closed-form result by Newton's method on the loss (:func:`refine`). It changes
        the result by ~1e-16 rad when the weights are comparable, and restores full precision when
        they differ by many orders of magnitude (the closed form is then accurate to about
        ``1e-16 * w_max / h_min`` rad, ``h_min`` the weakest eigenvalue of
        ``sum w_i (I - b_i b_i^T)``). ``False`` gives the textbook algorithm alone.

    Returns
    -------
    (3, 3) array
        The proper rotation ``A`` (``b = A r``, ``R_ITRS^a`` for the suite) minimising
        ``1/2 sum w_i |b_i - A r_i|^2`` (paper eq. 10).

    Raises
    ------
    WahbaError
        Wrong shapes, NaN/inf in a used vector, negative or non-finite weights, fewer than two
        vectors with positive weight, or all of them parallel (see PARALLEL_TOL_RAD).
    """

_BATCH_DOC = """

    ``obs``, ``ref`` (M, N, 3) and ``weights`` (M, N) (or None) -> (M, 3, 3): M independent
    problems, vectorised. Problems with fewer stars are padded with zero-weight rows, whose
    content is ignored. A bad problem raises :class:`WahbaError` naming its index.
    """


# ---------------------------------------------------------------------------------------------
# SVD method
# ---------------------------------------------------------------------------------------------

def _svd_kernel(b: np.ndarray, r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Markley (1988): ``B = U S V^T``, ``A = U diag(1, 1, det U det V) V^T`` (stacks)."""
    u, _, vt = np.linalg.svd(_profile(b, r, w))
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    return (u * np.stack([np.ones_like(d), np.ones_like(d), d], -1)[..., None, :]) @ vt


def solve_svd(obs, ref, weights=None, *, refine: bool = True) -> np.ndarray:
    return _single(_svd_kernel, obs, ref, weights, refine)


def solve_svd_batch(obs, ref, weights=None, *, refine: bool = True) -> np.ndarray:
    return _batch(_svd_kernel, obs, ref, weights, refine)


solve_svd.__doc__ = ("""Optimal attitude by Markley's SVD method.

    ``B = sum w_i b_i r_i^T = U S V^T`` and ``A = U diag(1, 1, det U det V) V^T`` (Markley 1988).""" + _SOLVER_DOC)
solve_svd_batch.__doc__ = ":func:`solve_svd` for a stack of problems." + _BATCH_DOC


# ---------------------------------------------------------------------------------------------
# Davenport's q-method
# ---------------------------------------------------------------------------------------------

def _qmethod_kernel(b: np.ndarray, r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Eigenvector of the largest eigenvalue of K (``eigh`` sorts ascending) as a matrix."""
    _, vec = np.linalg.eigh(_davenport_k(_profile(b, r, w)))
    return quat_to_matrix(vec[..., :, -1])


def solve_qmethod(obs, ref, weights=None, *, refine: bool = True) -> np.ndarray:
    return _single(_qmethod_kernel, obs, ref, weights, refine)


def solve_qmethod_batch(obs, ref, weights=None, *, refine: bool = True) -> np.ndarray:
    return _batch(_qmethod_kernel, obs, ref, weights, refine)


solve_qmethod.__doc__ = ("""Optimal attitude by Davenport's q-method.

    The optimal quaternion (scalar last) is the eigenvector of the largest eigenvalue of
    ``K = [[B + B^T - tr(B) I, z], [z^T, tr B]]``, ``z = sum w_i b_i x r_i`` (Davenport; Markley &
    Mortari 2000), found with ``numpy.linalg.eigh``.""" + _SOLVER_DOC)
solve_qmethod_batch.__doc__ = ":func:`solve_qmethod` for a stack of problems." + _BATCH_DOC


# ---------------------------------------------------------------------------------------------
# QUEST
# ---------------------------------------------------------------------------------------------

#: QUEST passes: the first solves the problem as given, each further one the problem with the
#: reference vectors turned by the attitude found so far; they stop once a correction is below
#: _QUEST_PASS_TOL_RAD for every problem.
_QUEST_PASSES = 4
_QUEST_PASS_TOL_RAD = 1e-13


def _quest_invariants(bm: np.ndarray):
    """S, sigma, z, kappa = tr adj S, Delta = det S of the profile matrix (Shuster & Oh)."""
    s = bm + np.swapaxes(bm, -1, -2)
    sigma = 0.5 * np.trace(s, axis1=-2, axis2=-1)
    z = _z_vector(bm)
    kappa = (s[..., 1, 1] * s[..., 2, 2] - s[..., 1, 2] * s[..., 2, 1]
             + s[..., 0, 0] * s[..., 2, 2] - s[..., 0, 2] * s[..., 2, 0]
             + s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0])
    delta = np.linalg.det(s)
    return s, sigma, z, kappa, delta


def _quest_lambda_max(bm: np.ndarray) -> np.ndarray:
    """Largest root of Davenport's characteristic equation by Newton's method from ``sum w = 1``.

    In Shuster's partly factorised form (Shuster & Oh 1981; Markley & Mortari 2000)::

        f(l) = (l^2 - a)(l^2 - b) - c l + (c sigma - d) = 0,
        a = sigma^2 - kappa, b = sigma^2 + z^T z, c = Delta + z^T S z, d = z^T S^2 z.

    f is convex to the right of its largest root (the roots of f'' lie left of those of f), so
    Newton's method from ``l0 = 1 >= lambda_max`` decreases monotonically to lambda_max.
    """
    s, sigma, z, kappa, delta = _quest_invariants(bm)
    sz = np.einsum("...ij,...j->...i", s, z)
    a = sigma * sigma - kappa
    b = sigma * sigma + np.sum(z * z, axis=-1)
    c = delta + np.sum(z * sz, axis=-1)
    d = np.sum(sz * sz, axis=-1)
    lam = np.ones_like(sigma)
    active = np.ones(lam.shape, dtype=bool)
    for _ in range(_QUEST_MAX_ITER):
        l2 = lam * lam
        f = (l2 - a) * (l2 - b) - c * lam + (c * sigma - d)
        fp = 2.0 * lam * (2.0 * l2 - a - b) - c
        step = np.where(active & (fp != 0.0), f / np.where(fp != 0.0, fp, 1.0), 0.0)
        lam = lam - step
        active &= np.abs(step) > _QUEST_LAMBDA_TOL
        if not np.any(active):
            break
    return lam


def _quest_quaternion(bm: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Unnormalised optimal quaternion ``(X, gamma)`` for lambda_max (Shuster & Oh 1981).

    With ``alpha = l^2 - sigma^2 + kappa``, ``beta = l - sigma``, the Cayley-Hamilton form of the
    adjoint gives ``X = (alpha I + beta S + S^2) z = adj((l + sigma) I - S) z`` and
    ``gamma = (l + sigma) alpha - Delta = det((l + sigma) I - S)``; the Gibbs vector is X / gamma.
    """
    s, sigma, z, kappa, delta = _quest_invariants(bm)
    alpha = lam * lam - sigma * sigma + kappa
    beta = lam - sigma
    sz = np.einsum("...ij,...j->...i", s, z)
    x = alpha[..., None] * z + beta[..., None] * sz + np.einsum("...ij,...j->...i", s, sz)
    gamma = (lam + sigma) * alpha - delta
    return np.concatenate([x, gamma[..., None]], -1)


def _q4_fraction(q: np.ndarray) -> np.ndarray:
    """|q4| / |q| of unnormalised quaternions (0 where q vanishes)."""
    norm = np.linalg.norm(q, axis=-1)
    return np.abs(q[..., 3]) / np.where(norm > 0.0, norm, 1.0)


def _quest_pass(bm: np.ndarray) -> np.ndarray:
    """One QUEST solution of stacked profile matrices, with 180 deg sequential rotations.

    Where |q4| of the quaternion of the problem as given is below ``_QUEST_ROTATE_BELOW_Q4``
    (rotation beyond 120 deg, including 180 deg where X and gamma both vanish), the problem is
    also solved with the reference frame turned by 180 deg about x, y and z (``r' = T r``,
    ``B' = B T``, ``A = A' T``; lambda_max does not change) and the version with the largest
    |q4| is kept: at least 1/2, because the four components of a unit quaternion cannot all be
    smaller.
    """
    lam = _quest_lambda_max(bm)
    q = _quest_quaternion(bm, lam)
    q4 = _q4_fraction(q)
    flip = np.broadcast_to(np.eye(3), bm.shape).copy()
    need = ~(q4 >= _QUEST_ROTATE_BELOW_Q4)
    for t in _FLIPS if np.any(need) else ():
        qt = _quest_quaternion(bm[need] @ t, lam[need])
        q4t = _q4_fraction(qt)
        sel = q4t > q4[need]
        better = np.zeros_like(need)
        better[need] = sel
        q[better] = qt[sel]
        q4[better] = q4t[sel]
        flip[better] = t
    return quat_to_matrix(q) @ flip


def _quest_kernel(b: np.ndarray, r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """QUEST with sequential rotations (stacks).

    The first pass solves the problem as given. Each further pass turns the reference frame by
    the attitude found so far (``r' = A r``, ``B' = B A^T``) and solves for the remaining
    correction, a generalisation of Shuster's sequential rotations: Newton's method on the
    characteristic equation is then evaluated where the correction is near the identity, which
    makes lambda_max accurate when the weights differ by many orders of magnitude (the first pass
    can be wrong by radians there, the weakness Markley & Mortari 2000 report for QUEST). With
    comparable weights the second pass already changes nothing.
    """
    bm = _profile(b, r, w)
    a = _quest_pass(bm)
    for _ in range(_QUEST_PASSES - 1):
        corr = _quest_pass(bm @ np.swapaxes(a, -1, -2))
        a = corr @ a
        if np.all(fr.rotation_angle(corr) < _QUEST_PASS_TOL_RAD):
            break
    return a


def solve_quest(obs, ref, weights=None, *, refine: bool = True) -> np.ndarray:
    return _single(_quest_kernel, obs, ref, weights, refine)


def solve_quest_batch(obs, ref, weights=None, *, refine: bool = True) -> np.ndarray:
    return _batch(_quest_kernel, obs, ref, weights, refine)


solve_quest.__doc__ = ("""Optimal attitude by Shuster's QUEST.

    Newton's method on the characteristic equation of Davenport's K gives lambda_max; the
    quaternion follows from the Gibbs-vector (adjoint) formula (Shuster & Oh 1981). A 180 deg
    sequential rotation of the reference frame is applied when the rotation is beyond 120 deg, so
    angles at and near 180 deg are handled, and up to three further passes solve for the
    correction in the frame turned by the attitude found so far (see ``_quest_kernel``).""" + _SOLVER_DOC)
solve_quest_batch.__doc__ = ":func:`solve_quest` for a stack of problems." + _BATCH_DOC


# ---------------------------------------------------------------------------------------------
# Covariance
# ---------------------------------------------------------------------------------------------

def attitude_covariance(obs, weights, sigmas) -> np.ndarray:
    """Covariance (radians^2, observation frame) of the rotation error ``dtheta`` of the solution.

    Measurement model (Shuster's QUEST measurement model; Markley & Mortari 2000): each measured unit
    vector is ``b_i = exp(-[phi_i x]) A r_i`` with ``phi_i`` perpendicular to ``b_i``, zero-mean
    Gaussian with covariance ``sigma_i^2 (I - b_i b_i^T)`` -- an isotropic angular error of
    ``sigma_i`` radians per tangent axis -- independent between vectors; the reference vectors
    ``r_i`` are exact; errors are small (first order). ``dtheta`` is defined by
    ``A_est = exp(-[dtheta x]) A_true`` (:func:`rotation_error`).

    To first order the solution with weights ``w_i`` has ``dtheta = -H^-1 sum_i w_i b_i x db_i``
    (``db_i`` the error of ``b_i``) with ``H = sum_i w_i (I - b_i b_i^T)``, so::

        P = H^-1 (sum_i w_i^2 sigma_i^2 (I - b_i b_i^T)) H^-1,

    which for the optimal weights ``w_i = 1 / sigma_i^2`` is the QUEST covariance
    ``P = (sum_i sigma_i^-2 (I - b_i b_i^T))^-1`` (the Cramer-Rao bound).

    Parameters
    ----------
    obs : (..., N, 3) array
        Observed directions ``b_i`` (normalised here); the solved ``A r_i`` may be used instead.
    weights : (..., N) array or None
        The weights the solver used (any scale); ``None`` means the optimal ``1 / sigma_i^2``,
        for which the QUEST formula is evaluated directly.
    sigmas : (..., N) array
        Angular error per tangent axis of each vector, radians, > 0; ``inf`` means "no
        information" (a padded row, which must then have zero weight).

    Returns
    -------
    (..., 3, 3) array
        Covariance of ``dtheta`` in radians^2, observation frame.
    """
    b = np.asarray(obs, dtype=float)
    sig = np.asarray(sigmas, dtype=float)
    if b.ndim < 2 or b.shape[-1] != 3:
        raise WahbaError(f"obs must have shape (..., N, 3), got {b.shape}")
    if sig.shape != b.shape[:-1]:
        raise WahbaError(f"sigmas must have shape {b.shape[:-1]} (one per vector), got {sig.shape}")
    if np.any(np.isnan(sig)) or np.any(sig <= 0.0):
        raise WahbaError("sigmas must be > 0 radians (inf for no information), without NaN")
    if weights is None:
        w = 1.0 / sig ** 2
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != sig.shape:
            raise WahbaError(f"weights must have shape {sig.shape}, got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise WahbaError("weights must be finite and >= 0")
        if np.any((w > 0.0) & np.isinf(sig)):
            raise WahbaError("a vector with positive weight has sigma = inf")
    used = w > 0.0
    if np.any(used & ~np.all(np.isfinite(b), axis=-1)):
        raise WahbaError("obs holds NaN or inf in a vector that carries information")
    b = np.where(used[..., None], b, 0.0)
    norm = np.linalg.norm(b, axis=-1)
    if np.any(used & ~(norm > 0.0)):
        raise WahbaError("obs holds a zero-length vector that carries information")
    b = b / np.where(used, norm, 1.0)[..., None]
    proj = np.eye(3) - b[..., :, None] * b[..., None, :]
    scale = np.sum(w, axis=-1)
    if np.any(scale <= 0.0):
        raise WahbaError("no vector carries information (all weights zero or sigmas inf)")
    wn = w / scale[..., None]
    h = np.einsum("...n,...nij->...ij", wn, proj)
    ev = np.linalg.eigvalsh(h)
    if np.any(~(ev[..., 0] >= MIN_INFORMATION_RATIO * ev[..., -1])):
        raise WahbaError("the observed vectors are all parallel, so the rotation about them has "
                         "unbounded variance")
    h_inv = np.linalg.inv(h) / scale[..., None, None]
    if weights is None:
        return 0.5 * (h_inv + np.swapaxes(h_inv, -1, -2))
    sig2 = np.where(used, sig, 0.0) ** 2
    mid = np.einsum("...n,...nij->...ij", w * w * sig2, proj)
    p = h_inv @ mid @ h_inv
    return 0.5 * (p + np.swapaxes(p, -1, -2))


# ---------------------------------------------------------------------------------------------
# Unchecked kernels for inner loops (star identification, the solver)
# ---------------------------------------------------------------------------------------------
# These take unit vectors as they are and check nothing: they are the identification's and the
# solver's hot path, where the inputs are already unit rows. Use the solvers above for input from
# outside.

def svd_rotation(b: np.ndarray, r: np.ndarray, w: Optional[np.ndarray] = None) -> np.ndarray:
    """Least-squares rotation R with ``b_k ~ R r_k`` (weights w, default equal; SVD, paper eq. 10).

    No checks and no normalisation (for inner loops); :func:`solve_svd` is the checked solver."""
    h = b.T @ r if w is None else (b * w[:, None]).T @ r
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def triad_pair(a: np.ndarray, b: np.ndarray, ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Rotations (H,3,3) mapping reference pairs (ra_h, rb_h) onto the observed pair (a, b).

    Symmetric TRIAD: the triads (unit(a+b), unit(a-b), their cross product) are matched, which
    weights both stars equally (the least-squares solution for two equal-weight vectors).
    """
    mo, no = a + b, a - b
    mo, no = mo / fr.norm(mo), no / fr.norm(no)
    m_obs = np.column_stack([mo, no, np.cross(mo, no)])
    mr, nr = ra + rb, ra - rb
    mr = mr / fr.norm(mr)[:, None]
    nr = nr / fr.norm(nr)[:, None]
    xr = np.stack([mr[:, 1] * nr[:, 2] - mr[:, 2] * nr[:, 1], mr[:, 2] * nr[:, 0] - mr[:, 0] * nr[:, 2],
                   mr[:, 0] * nr[:, 1] - mr[:, 1] * nr[:, 0]], axis=-1)  # np.cross's products, 2x faster
    m_ref = np.stack([mr, nr, xr], axis=2)
    return m_obs @ m_ref.transpose(0, 2, 1)  # m_obs m_ref^T per hypothesis (matmul: 2x faster than einsum)


def attitude_information(b: np.ndarray, sigma: float) -> np.ndarray:
    """Information (rad^-2, level frame) of the attitude error vector from matched unit directions
    b (n,3) of equal per-axis error sigma: ``sum (I - b b^T) / sigma^2`` (QUEST measurement model;
    the inverse of :func:`attitude_covariance` for equal sigmas and weights)."""
    return (b.shape[0] * np.eye(3) - b.T @ b) / (sigma * sigma)


def attitude_sigma(b: np.ndarray, sigma: float) -> float:
    """1-sigma (rad) of the worst-determined axis of the attitude fitted to directions b (n,3)."""
    lam = np.linalg.eigvalsh(attitude_information(b, sigma))[0]
    return float(1.0 / math.sqrt(lam)) if lam > 0 else float("inf")

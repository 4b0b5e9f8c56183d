"""Star identification for the three-camera head: lost-in-space and tracking.

The unknown is the rotation ``R`` (reference frame -> level frame, 3 DOF: latitude, longitude,
azimuth, paper eq. 8) with ``b_k ~ R r_match(k)`` for the observed level-frame directions ``b_k``
and the catalogue's apparent reference directions ``r_j`` (eq. 9). Each narrow field (4.5 x 3.4
deg) holds about five stars at Hp 7.0, so the three cameras are used together: a hypothesis made
from one camera's star pair is verified by the stars of *all* cameras through the fixed head
geometry (every ``b_k`` is in the one level frame).

Lost-in-space (:func:`identify_lost_in_space`)
    1. Intra-camera pairs, brightest first; the pair index (:mod:`hil.starindex`) gives the
       catalogue pairs of the same separation within ``tolerance_rad`` (+ the differential
       aberration and proper-motion slack of the index), re-checked exactly against the apparent
       directions, filtered by magnitude; each in both orders is an attitude hypothesis (TRIAD).
    2. Every hypothesis predicts the other stars. The two-star attitude is uncertain mainly in
       roll about the pair (``sqrt(2) sigma / d``), so each prediction gets its own error ellipse
       ``S_k = A_k P A_k^T + sigma^2 I`` from the attitude covariance
       ``P = sigma^2 (sum (I - b b^T))^-1`` (Shuster's QUEST model), and a catalogue star matches
       when its Mahalanobis distance is within the gate (chi-square, 2 DOF). The third stars of
       the same camera (triangles) screen first; the stars of the other cameras screen the same
       hypotheses when the triangles did not settle it. Pairs are scheduled brightest first, and
       a star whose pairs failed is demoted (spurious detections are often bright).
    3. Survivors are grown: least-squares (Kabsch/SVD, eq. 10) on all matches, new covariance,
       re-match all stars one-to-one, until the match set is stable; matches the final fit
       cannot absorb (residual beyond the gate) are pruned.
    4. The probability that the solution is a chance alignment (as tetra3's mismatch
       probability): each matched extra star had a chance probability ``q_k = rho_k * area_k``
       (local catalogue density times the gate area at its admission), so
       ``p_false = min(1, H * C(n_extra, m) * prod q_k)`` over the ``H`` hypotheses tried.
       The best solution is accepted when ``p_false <= max_p_false``, no distinct rival is
       comparably likely, and the matched stars fix every attitude axis to ``max_sigma_rad``.

Tracking (:func:`identify_tracking`)
    A prior rotation with an isotropic 1-sigma (rad) gates each star; anchor pairs (preferably in
    different cameras, which pin all three axes) of gated candidates with consistent separation
    seed the same growth (the prior enters the gating fits as pseudo-observations). An anchor
    holding an outlier (a centroid pulled 30" by a hot pixel is still inside a loose prior's gate)
    grows a smaller consistent set, e.g. one camera's stars and the outlier, whose fit puts the
    other cameras outside its gate; so the search is a consensus: it stops early only when the
    best set explains every star with a gated candidate but at most one (a set without the
    outlier could not explain more), or when an anchor pair sharing no star with the first
    reaches the same set; anchors that leave gated stars unexplained are tried last (their
    stars are demoted). Solutions
    are ranked by matches, then by prior + residual + magnitude chi-square; ``p_false`` is the
    larger of the chance model (with Gaussian-weighted areas: a chance star far out in the prior's
    gate is that much less likely than the truth) and the posterior weight of the rivals (those
    of a distinct attitude: matching one star to either star of an unresolved pair is no rival).

Known limits: a frame needs one camera with two stars and at least four stars in all to be
identified lost-in-space with p_false <= 1e-3 (three stars, one per camera, need a prior).

Units: radians for angles unless a name says otherwise; unit vectors are rows of (N,3) arrays.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

from hil import frames as fr
# build_index / load_index / StarIndex are re-exported: callers import them from here
from hil.starindex import ABERRATION_SLOPE, StarIndex, StarIndexError, build_index, load_index  # noqa: F401
from hil.units import ARCSEC, DEG
from hil.wahba import attitude_information, attitude_sigma, svd_rotation, triad_pair

#: Per-axis 1-sigma centroid error of a star of the nominal head: 0.05 px (the paper's 0.051 px
#: at SNR 10) at 15.83"/px (4.65 um / 60.58 mm).
CENTROID_SIGMA = 0.79 * ARCSEC
#: Per-axis 1-sigma pointing error of one camera's model (mount, principal point) when the device
#: file states none: the paper's Table 1 item 7, an angular distance N(1.710", 1.153"), whose RMS
#: sqrt(1.710^2 + 1.153^2) = 2.06" over two axes is 1.46" per axis. It is common to the stars of
#: a camera: it does not average down with their number.
CALIBRATION_SIGMA = 1.46 * ARCSEC
#: Per-axis 1-sigma error of one observed level-frame direction against its prediction from a fit
#: that may rest on another camera (see :func:`gate_sigma`): 2.21" for the nominal head, rounded
#: up to 2.5".
DEFAULT_SIGMA = 2.5 * ARCSEC
#: Bound on |observed - catalogue| separation of an intra-camera pair: the centroid part is
#: sqrt(2) * 0.79" = 1.12" 1-sigma (4.8 sigma = 5.4"), plus up to 2" of plate-scale/distortion
#: error at the field diagonal (a mount rotation does not change intra-camera separations) = 7.4";
#: 10" leaves margin for worse calibration.
DEFAULT_TOLERANCE = 10.0 * ARCSEC
#: Mahalanobis gate (chi-square, 2 DOF): P(true star outside) = exp(-23/2) = 1.0e-5.
GATE2 = 23.0
#: Largest accepted 1-sigma attitude uncertainty (rad) of the matched stars: a solution must be
#: good to 1 arcmin at 3 sigma; three stars in one 4.5 deg field give ~70" of roll.
MAX_ATTITUDE_SIGMA = 20.0 * ARCSEC
#: Magnitudes are noisy (+-0.5 mag); a catalogue star is a candidate within this window.
DEFAULT_MAG_TOLERANCE = 1.0
#: Tracking has no redundancy to spare (two stars may be all there is): a wider window, 5 sigma of
#: the 0.3 mag noise, loses 6e-7 of the true stars instead of 9e-4 at 1.0 mag.
TRACKING_MAG_TOLERANCE = 1.5
#: 1-sigma of an observed magnitude (mag), for choosing between gated candidates and ranking
#: tracking solutions (the magnitude term ((m_obs - m_cat) / MAG_SIGMA)^2 of the cost).
MAG_SIGMA = 0.35
#: Proper-motion slack of the index lookup: the index positions are at its epoch; 1" covers stars
#: moving less than 0.2"/yr for 5 years (a missed pair only costs one hypothesis set).
PM_SLACK = 1.0 * ARCSEC
#: Score penalty per earlier failed pair of each star of a pair (see :func:`_pair_schedule`).
_FAIL_PENALTY = 4.0
#: Chance areas under a prior are Gaussian-weighted (see :func:`_gates`): pi * 2 * sqrt(det S).
_PRIOR_AREA_GATE2 = 2.0
#: Radius (rad) of the cap used for the local catalogue density around a predicted star.
_DENSITY_RADIUS = 2.0 * DEG
#: Largest residual (rad) between the index positions (rotated) and the reference directions for
#: which the index's own k-d tree is used; beyond it a tree is built on the reference directions.
_MAX_TREE_SLACK = 0.5 * DEG


class IdentifyError(ValueError):
    """Bad input to the identification (shape, units, frames)."""


# ============================================================================== results
@dataclass
class Identification:
    """The outcome of an identification.

    ok: accepted; R: (3,3) rotation reference -> level (``b = R r``), NaN if none;
    cameras, obs, catalog: (n,) int arrays, one row per match: camera index, index of the star
    within that camera's observations, catalogue row (row of ``ref_vectors`` / the index's
    catalogue); p_false: probability that the solution is false (chance alignment or a competing
    solution); residuals_rad: (n,) angle between ``b`` and ``R r`` per match; reason: why not ok;
    mode: "lost-in-space" or "tracking"; n_hypotheses: attitude hypotheses tried;
    elapsed_s: wall time of the call; sigma_rad: 1-sigma of the worst-determined attitude axis
    from the matched stars (QUEST model with the sigma_rad given to the call).
    """

    ok: bool
    R: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    cameras: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    obs: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    catalog: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    p_false: float = 1.0
    reason: str = ""
    mode: str = ""
    residuals_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_hypotheses: int = 0
    elapsed_s: float = 0.0
    sigma_rad: float = float("nan")

    @property
    def n_matched(self) -> int:
        return int(self.catalog.size)

    @property
    def matches(self) -> list[tuple[int, int, int]]:
        """(camera, obs, catalogue row) per matched star."""
        return [(int(c), int(o), int(r)) for c, o, r in zip(self.cameras, self.obs, self.catalog)]


@dataclass
class _Solution:
    """An internal candidate: rotation, matches obs -> sky position, chance probabilities."""

    R: np.ndarray
    match: dict
    q: dict
    chi2: float
    mag_chi2: float = 0.0
    p_false: float = 1.0
    sigma_att: float = float("nan")
    prior_chi2: float = 0.0


# ============================================================================== input checks
@dataclass
class _Obs:
    """Observed stars of all cameras, flattened: b (K,3) level frame, cam (K,), local (K,),
    mag (K,) (NaN when unknown), tangent bases E (K,3,2), A (K,2,3) = E^T [b x]."""

    b: np.ndarray
    cam: np.ndarray
    local: np.ndarray
    mag: np.ndarray
    E: np.ndarray
    A: np.ndarray
    n_cameras: int

    @property
    def n(self) -> int:
        return int(self.cam.size)


def _unit_rows(v: np.ndarray, what: str) -> np.ndarray:
    """Check (n,3) finite near-unit rows and normalise them (unchanged when already unit)."""
    v = np.asarray(v, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3:
        raise IdentifyError(f"{what} must be an (n,3) array of unit vectors, got shape {v.shape}")
    if not v.shape[0]:
        return v
    n2 = _squared_norms(v)
    lo, hi = float(n2.min()), float(n2.max())
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise IdentifyError(f"{what} holds non-finite values")
    if lo < 0.998 or hi > 1.002:
        raise IdentifyError(f"{what} must be unit vectors (squared norms range {lo:.6g}..{hi:.6g})")
    if lo > 1.0 - 1e-12 and hi < 1.0 + 1e-12:
        return v
    return v / np.sqrt(np.einsum("ij,ij->i", v, v))[:, None]


def _squared_norms(v: np.ndarray) -> np.ndarray:
    """Squared norms of the rows of v (n,3), for checks and bounds: three columns (3x faster than
    ``einsum`` on the catalogue's 23 000 rows; may differ from it in the last bit)."""
    return v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2]


def _tangent_bases(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangent bases E (K,3,2) at each b, and A = E^T [b x] (K,2,3) = [-e2; e1]."""
    x, y, z = b[:, 0], b[:, 1], b[:, 2]
    use_x = np.abs(x) < 0.9                       # helper axis x, else y: b x helper is never tiny
    e1 = np.where(use_x[:, None], np.column_stack([np.zeros_like(x), z, -y]),
                  np.column_stack([-z, np.zeros_like(x), x]))
    e1 /= np.sqrt(np.einsum("ij,ij->i", e1, e1))[:, None]
    e2 = np.column_stack([y * e1[:, 2] - z * e1[:, 1], z * e1[:, 0] - x * e1[:, 2], x * e1[:, 1] - y * e1[:, 0]])
    return np.stack([e1, e2], axis=2), np.stack([-e2, e1], axis=1)


def _parse_obs(obs_by_camera, mag_by_camera) -> _Obs:
    if isinstance(obs_by_camera, np.ndarray) or not isinstance(obs_by_camera, Sequence):
        raise IdentifyError("obs_by_camera must be a list with one (n_i,3) array per camera")
    if mag_by_camera is not None and len(mag_by_camera) != len(obs_by_camera):
        raise IdentifyError(f"mag_by_camera has {len(mag_by_camera)} entries, obs_by_camera {len(obs_by_camera)}")
    bs, cams, locs, mags = [], [], [], []
    for i, v in enumerate(obs_by_camera):
        v = _unit_rows(np.reshape(np.asarray(v, dtype=float), (-1, 3)) if np.size(v) == 0 else v,
                       f"obs_by_camera[{i}]")
        m = np.full(len(v), np.nan)
        if mag_by_camera is not None and mag_by_camera[i] is not None:
            m = np.asarray(mag_by_camera[i], dtype=float).reshape(-1)
            if m.shape != (len(v),):
                raise IdentifyError(f"mag_by_camera[{i}] has {m.size} values for {len(v)} stars")
        bs.append(v)
        cams.append(np.full(len(v), i))
        locs.append(np.arange(len(v)))
        mags.append(m)
    b = np.concatenate(bs) if bs else np.zeros((0, 3))
    e, a = _tangent_bases(b) if len(b) else (np.zeros((0, 3, 2)), np.zeros((0, 2, 3)))
    return _Obs(b=b, cam=np.concatenate(cams).astype(int) if cams else np.zeros(0, int),
                local=np.concatenate(locs).astype(int) if locs else np.zeros(0, int),
                mag=np.concatenate(mags) if mags else np.zeros(0), E=e, A=a, n_cameras=len(bs))


def _check_rotation(r, what: str) -> np.ndarray:
    r = np.asarray(r, dtype=float)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise IdentifyError(f"{what} must be a finite 3x3 rotation matrix, got shape {r.shape}")
    if np.max(np.abs(r @ r.T - np.eye(3))) > 1e-6 or np.linalg.det(r) < 0:
        raise IdentifyError(f"{what} is not a proper rotation (R R^T != I or det < 0)")
    return r


def _check_fields(obs: _Obs, boresights, radius) -> None:
    """Boresights (C,3) in the level frame and radius (rad, scalar or (C,)); every star must lie
    within 2 radius + 1 deg of its camera's boresight (catches frame mix-ups)."""
    bore = np.asarray(boresights, dtype=float)
    if bore.shape != (obs.n_cameras, 3):
        raise IdentifyError(f"cam_boresights_level must be ({obs.n_cameras},3), got {bore.shape}")
    rad = np.broadcast_to(np.asarray(radius, dtype=float), (obs.n_cameras,))
    if not np.all((rad > 0) & (rad < math.pi / 2)):
        raise IdentifyError(f"cam_radius_rad must be in (0, pi/2) rad, got {radius}")
    bore = bore / np.linalg.norm(bore, axis=1, keepdims=True)
    if obs.n:
        ang = np.arccos(np.clip(np.sum(obs.b * bore[obs.cam], axis=1), -1.0, 1.0))
        bad = ang > 2.0 * rad[obs.cam] + DEG
        if np.any(bad):
            k = int(np.nonzero(bad)[0][0])
            raise IdentifyError(f"star {obs.local[k]} of camera {obs.cam[k]} is {np.degrees(ang[k]):.2f} deg from "
                                f"its boresight (field radius {np.degrees(rad[obs.cam[k]]):.2f} deg): "
                                "observations and boresights must both be in the level frame")


# ============================================================================== geometry
def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between rows, accurate at small angles."""
    return 2.0 * np.arctan2(fr.norm(a - b), fr.norm(a + b))


def gate_sigma(calibration_rad: float = CALIBRATION_SIGMA, centroid_rad: float = CENTROID_SIGMA) -> float:
    """Per-axis 1-sigma (rad) of an observed direction against a prediction, for the gates: the
    star's centroid error, its own camera's pointing error and that of the camera the fit leans on
    (with few stars elsewhere, a fit is one camera's), ``hypot(centroid, sqrt(2) calibration)``;
    never below :data:`DEFAULT_SIGMA`. ``calibration_rad``: the worst camera's per-axis pointing
    error."""
    return max(DEFAULT_SIGMA, math.hypot(centroid_rad, math.sqrt(2.0) * calibration_rad))


def _gates(obs: _Obs, p: np.ndarray, sigma: float, gate2: float, area_gate2: Optional[float] = None):
    """Per-star prediction covariance S (K,2,2), its inverse, the chance area (sr) and the radius
    bounding the gate (rad).

    The area is ``pi * area_gate2 * sqrt(det S)``: with ``area_gate2 = gate2`` (default) that of
    the gate ellipse ``t^T S^-1 t <= gate2`` (a chance star anywhere in it is accepted); with 2 it
    is the Gaussian-weighted area ``int exp(-t^T S^-1 t / 2) dA = 2 pi sqrt(det S)``, the
    posterior weight of a chance star relative to a perfectly placed one (used with a prior)."""
    s = np.einsum("kiu,uv,kjv->kij", obs.A, p, obs.A) + sigma * sigma * np.eye(2)
    s00, s01, s10, s11 = s[:, 0, 0], s[:, 0, 1], s[:, 1, 0], s[:, 1, 1]
    det = s00 * s11 - s01 * s10
    sinv = np.empty_like(s)
    sinv[:, 0, 0], sinv[:, 0, 1], sinv[:, 1, 0], sinv[:, 1, 1] = s11 / det, -s01 / det, -s10 / det, s00 / det
    tr = s00 + s11
    lam = 0.5 * tr + np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
    a2 = gate2 if area_gate2 is None else area_gate2
    return s, sinv, math.pi * a2 * np.sqrt(det), np.sqrt(gate2 * lam)


# ============================================================================== the sky
class _Sky:
    """Reference directions ``ref`` (N,3) with a k-d tree for neighbour queries.

    The tree may live in another frame (the index's ICRS positions): ``ref ~ q @ tree_vec`` within
    ``slack`` rad, so a query is widened by ``slack`` and distances are recomputed from ``ref``.
    ``rows``: catalogue row of each position; ``mags``: Hp or None.
    """

    def __init__(self, ref, rows, mags, tree, q=None, slack=0.0, index: Optional[StarIndex] = None):
        self.ref = ref
        self.index = index  # set when ``tree`` is the index's (its cube lookup pre-screens queries)
        self.rows = rows
        self.mags = mags
        self.tree = tree
        self.q = np.eye(3) if q is None else q
        self.slack = float(slack)
        self.n = int(ref.shape[0])
        self.global_density = self.n / (4.0 * math.pi)
        self.all_mags = None
        self.set_all_mags(mags)

    @classmethod
    def from_index(cls, index: StarIndex, ref_vectors) -> "_Sky":
        """The index stars in the reference frame; reuses the index's tree when the reference is
        (nearly) a rotation of the index positions."""
        try:
            ref = index.ref_for_index(ref_vectors)
        except StarIndexError as exc:
            raise IdentifyError(str(exc)) from None
        ref = _unit_rows(ref, "ref_vectors")
        step = max(1, ref.shape[0] // 1000)
        q = svd_rotation(ref[::step], index.vectors[::step])
        d = index.vectors @ np.ascontiguousarray(q.T) - ref  # a C-order operand: the BLAS path
        chord = math.sqrt(float(np.max(_squared_norms(d))))
        slack = 2.0 * math.asin(min(1.0, 0.5 * chord))
        if slack <= _MAX_TREE_SLACK:
            return cls(ref, index.rows, index.mags, index.tree, q, slack, index)
        return cls(ref, index.rows, index.mags, cKDTree(ref))

    def neighbours(self, p: np.ndarray, radius: float, k: int) -> np.ndarray:
        """Positions (M,k) of up to k stars within ``radius`` (rad) of directions p (M,3); -1 pads."""
        x = p @ self.q
        chord = 2.0 * math.sin(0.5 * min(radius + self.slack, math.pi))
        k = min(k, self.n)
        if self.index is None:
            _, ii = self.tree.query(x, k=k, distance_upper_bound=chord)
            ii = np.asarray(ii).reshape(len(p), k)
            ii[ii >= self.n] = -1
            return ii
        # most predictions have no star near them: only those that may are queried
        ii = np.full((len(p), k), -1, dtype=np.intp)
        maybe = self.index.maybe_near(x, chord)
        if maybe.any():
            _, sub = self.tree.query(x[maybe], k=k, distance_upper_bound=chord)
            sub = np.asarray(sub).reshape(-1, k)
            sub[sub >= self.n] = -1
            ii[maybe] = sub
        return ii

    def density(self, p: np.ndarray, mags: Optional[np.ndarray] = None, mag_tol: float = np.inf) -> np.ndarray:
        """Catalogue stars per steradian around directions p (M,3) that could match: the count
        within :data:`_DENSITY_RADIUS` (of magnitude within ``mag_tol`` of ``mags`` when both are
        known), never below the all-sky mean of such stars (conservative for p_false)."""
        chord = 2.0 * math.sin(0.5 * (_DENSITY_RADIUS + self.slack))
        cap = 2.0 * math.pi * (1.0 - math.cos(_DENSITY_RADIUS))
        x = p @ self.q
        if mags is None or self.mags is None:
            cnt = np.asarray(self.tree.query_ball_point(x, chord, return_length=True), dtype=float)
            return np.maximum(cnt / cap, self.global_density)
        lists = self.tree.query_ball_point(x, chord)
        lens = np.array([len(x) for x in lists])
        out = np.maximum(lens / cap, self.global_density)
        known = ~np.isnan(mags)
        if not known.any():
            return out
        near = np.concatenate([np.asarray(x, dtype=int) for x in lists]) if lens.sum() else np.zeros(0, int)
        j = np.repeat(np.arange(len(p)), lens)
        inside = np.abs(self.mags[near] - mags[j]) <= mag_tol
        local = np.bincount(j[inside], minlength=len(p)) / cap
        out[known] = np.maximum(local[known], self._global_in_window(mags[known], mag_tol))
        return out

    def set_all_mags(self, mags: Optional[np.ndarray]) -> None:
        """Magnitudes of the whole catalogue, for the all-sky densities (kept sorted)."""
        if mags is None:
            self.all_mags = None
            return
        mags = np.asarray(mags, dtype=float)
        self.all_mags = mags if np.all(mags[1:] >= mags[:-1]) else np.sort(mags)

    def _global_in_window(self, m: np.ndarray, tol: float) -> np.ndarray:
        """All-sky mean density (per sr) of catalogue stars with |mag - m| <= tol, per m."""
        lo = np.searchsorted(self.all_mags, m - tol, side="left")
        hi = np.searchsorted(self.all_mags, m + tol, side="right")
        return np.maximum(hi - lo, 1) / (4.0 * math.pi)


# ============================================================================== matching
def _mag_ok(obs_mag: np.ndarray, cat_mag: Optional[np.ndarray], tol: float) -> np.ndarray:
    """True where the magnitudes agree within tol (or either is unknown)."""
    if cat_mag is None:
        return np.ones(np.shape(obs_mag), dtype=bool)
    d = np.abs(cat_mag - obs_mag)
    return ~(d > tol)


def _gated_candidates(obs: _Obs, sky: _Sky, rot: np.ndarray, ks: np.ndarray, sinv: np.ndarray,
                      radius: float, gate2: float, mag_tol: float, k: int = 4):
    """Best gated catalogue star for stars ``ks`` under rotations rot (H,3,3).

    Returns (pos (H,n) int, -1 if none; d2 (H,n) Mahalanobis distance squared, inf if none).
    ``sinv`` (n,2,2) are the inverse prediction covariances of the stars ``ks``. Among the gated
    stars the one of least d2 + ((m_obs - m_cat) / MAG_SIGMA)^2 is chosen (close doubles).
    """
    h, n = rot.shape[0], ks.size
    # R^T b, reference frame (matmul, 7x faster than einsum for the ~1000 hypotheses of a pair;
    # it can differ in the last bit, which only moves the k-d tree's query points by 1e-16)
    pred = (obs.b[ks] @ rot).reshape(-1, 3)
    cand = sky.neighbours(pred, radius, k)                                # (h*n, k), nearest first
    pos = np.full(h * n, -1)
    d2b = np.full(h * n, np.inf)
    sel = np.nonzero(cand[:, 0] >= 0)[0]                                  # most have none: skip them
    if sel.size == 0:
        return pos.reshape(h, n), d2b.reshape(h, n)
    c = cand[sel]
    hh, jj = sel // n, sel % n
    ok = c >= 0
    c0 = np.where(ok, c, 0)
    rr = np.einsum("sij,skj->ski", rot[hh], sky.ref[c0])                  # R r, level frame
    t = np.einsum("ski,sim->skm", rr, obs.E[ks][jj])
    d2 = np.einsum("skm,sml,skl->sk", t, sinv[jj], t)
    ok &= (d2 <= gate2) & (np.einsum("ski,si->sk", rr, obs.b[ks][jj]) > 0.0)
    cost = d2
    if sky.mags is not None:
        dm = sky.mags[c0] - obs.mag[ks][jj][:, None]
        ok &= ~(np.abs(dm) > mag_tol)
        cost = d2 + np.nan_to_num(dm / MAG_SIGMA) ** 2
    best = np.argmin(np.where(ok, cost, np.inf), axis=1)
    r = np.arange(sel.size)
    good = ok[r, best]
    pos[sel[good]] = c[r, best][good]
    d2b[sel[good]] = d2[r, best][good]
    return pos.reshape(h, n), d2b.reshape(h, n)


def _one_to_one(ks: np.ndarray, pos: np.ndarray, d2: np.ndarray) -> dict:
    """{obs k: sky position}, keeping for each catalogue star only its closest observation."""
    out: dict = {}
    best: dict = {}
    for k, p, d in zip(ks.tolist(), pos.tolist(), d2.tolist()):
        if p < 0:
            continue
        if p not in best or d < best[p][1]:
            best[p] = (k, d)
    for p, (k, _) in best.items():
        out[k] = p
    return out


def _grow(obs: _Obs, sky: _Sky, seed: dict, seed_q: dict, sigma: float, gate2: float, mag_tol: float,
          prior: Optional[tuple] = None, area_gate2: Optional[float] = None, max_iter: int = 8) -> Optional[_Solution]:
    """Refit (Kabsch) and re-match all stars until the match set is stable.

    seed: {obs k: sky position} (at least 2, not all parallel); seed_q: chance probability of the
    seed matches that are not free. prior: optional (R0, sigma0): a prior rotation with isotropic
    1-sigma sigma0 (rad) that enters the fits used for gating as three pseudo-observations of the
    level axes (weight 1 / (2 sigma0^2): information I / sigma0^2). The returned R is the fit to
    the stars alone. Returns None when fewer than 2 matches survive.
    """
    match, q = dict(seed), dict(seed_q)
    admit_area: dict = {}
    ks_all = np.arange(obs.n)
    for _ in range(max_iter):
        if len(match) < 2:
            return None
        ks = np.array(sorted(match))
        r_m = sky.ref[[match[k] for k in ks]]
        info = attitude_information(obs.b[ks], sigma)
        if prior is None:
            rot = svd_rotation(obs.b[ks], r_m)
        else:
            w = np.concatenate([np.full(ks.size, 1.0 / sigma ** 2), np.full(3, 0.5 / prior[1] ** 2)])
            rot = svd_rotation(np.vstack([obs.b[ks], np.eye(3)]), np.vstack([r_m, prior[0]]), w)
            info = info + np.eye(3) / prior[1] ** 2
        _, sinv, area, rad = _gates(obs, np.linalg.inv(info), sigma, gate2, area_gate2)
        pos, d2 = _gated_candidates(obs, sky, rot[None], ks_all, sinv, float(rad.max()), gate2, mag_tol)
        new = _one_to_one(ks_all, pos[0], d2[0])
        for k in new:
            if k not in match and k not in q and k not in admit_area:
                admit_area[k] = float(area[k])
        if new == match:
            break
        match = new
    pruned = _prune(obs, sky, match, sigma, gate2)
    if pruned is None:
        return None
    rot, match, t = pruned
    ks = np.array(sorted(match))
    fresh = [k for k in ks.tolist() if k in admit_area]
    if fresh:                      # chance probability: density where it matched x gate area
        dens = sky.density(obs.b[fresh] @ rot, obs.mag[fresh], mag_tol)
        for k, rho in zip(fresh, dens):
            q[k] = min(1.0, float(rho * admit_area[k]))
    mag_chi2 = 0.0
    if sky.mags is not None:
        dm = obs.mag[ks] - sky.mags[[match[k] for k in ks]]
        mag_chi2 = float(np.sum(np.nan_to_num(dm / MAG_SIGMA) ** 2))
    return _Solution(R=rot, match=match, q=q, chi2=float(np.sum(t * t)) / sigma ** 2, mag_chi2=mag_chi2,
                     sigma_att=attitude_sigma(obs.b[ks], sigma))


def _prune(obs: _Obs, sky: _Sky, match: dict, sigma: float, gate2: float):
    """Fit the stars alone and drop the worst match while its residual exceeds the gate
    (``|t|^2 > gate2 sigma^2``; the residual of a fitted star is smaller than sigma per axis, so
    this only removes matches the fit cannot absorb). Returns (R, match, residuals (n,2)) or
    None when fewer than 2 matches are left."""
    match = dict(match)
    while len(match) >= 2:
        ks = np.array(sorted(match))
        r_m = sky.ref[[match[k] for k in ks]]
        rot = svd_rotation(obs.b[ks], r_m)
        t = np.einsum("ki,kim->km", obs.b[ks] - r_m @ rot.T, obs.E[ks])
        d2 = np.sum(t * t, axis=1) / sigma ** 2
        worst = int(np.argmax(d2))
        if d2[worst] <= gate2:
            return rot, match, t
        del match[int(ks[worst])]
    return None


def _log_comb(n: int, k: int) -> float:
    return math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)


def _chance_p(sol: _Solution, free: Sequence[int], n_obs: int, n_hyp: float) -> float:
    """Probability that a chance alignment matches as many stars: the matched stars other than
    the ``free`` ones (those defining the hypothesis) each had chance probability q_k, and any
    m of the n_obs - len(free) others could have matched: n_hyp * C(n_extra, m) * prod q_k."""
    extra = [k for k in sol.match if k not in free]
    n_extra = n_obs - len(free)
    m = len(extra)
    logp = math.log(max(n_hyp, 1.0)) + _log_comb(n_extra, m)
    for k in extra:
        logp += math.log(max(sol.q.get(k, 1.0), 1e-300))
    return min(1.0, math.exp(min(logp, 0.0)))


def _result(sol: Optional[_Solution], obs: _Obs, sky: _Sky, ok: bool, reason: str, mode: str,
            n_hyp: int, t0: float) -> Identification:
    """Build the public result from an internal solution."""
    if sol is None:
        return Identification(ok=False, reason=reason, mode=mode, n_hypotheses=int(n_hyp),
                              elapsed_s=time.perf_counter() - t0)
    ks = np.array(sorted(sol.match), dtype=int)
    pos = np.array([sol.match[k] for k in ks], dtype=int)
    res = _angle(obs.b[ks], sky.ref[pos] @ sol.R.T) if ks.size else np.zeros(0)
    return Identification(ok=ok, R=sol.R, cameras=obs.cam[ks], obs=obs.local[ks],
                          catalog=np.asarray(sky.rows)[pos].astype(int), p_false=float(sol.p_false),
                          reason=reason, mode=mode, residuals_rad=res, n_hypotheses=int(n_hyp),
                          elapsed_s=time.perf_counter() - t0, sigma_rad=sol.sigma_att)


def _distinct(a: np.ndarray, b: np.ndarray, angle: float = 60.0 * ARCSEC) -> bool:
    d = a.T @ b
    return math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(d) - 1.0)))) > angle


# ============================================================================== lost in space
def _brightness_rank(obs: _Obs) -> np.ndarray:
    """Rank of each star within its camera, brightest 0 (input order when magnitudes are unknown)."""
    rank = np.zeros(obs.n, dtype=int)
    for c in range(obs.n_cameras):
        ks = np.nonzero(obs.cam == c)[0]
        key = np.where(np.isnan(obs.mag[ks]), np.inf, obs.mag[ks])
        order = ks[np.lexsort((obs.local[ks], key))]
        rank[order] = np.arange(order.size)
    return rank


def _candidate_pairs(obs: _Obs, max_per_camera: int, min_sep: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intra-camera pairs (ia, ib) of the brightest ``max_per_camera`` stars of each camera and
    their base score: the sum of the two brightness ranks, +100 for pairs closer than ``min_sep``
    (poor roll), -0.5 in a camera with a third star (a triangle can verify it)."""
    rank = _brightness_rank(obs)
    counts = np.bincount(obs.cam, minlength=obs.n_cameras)
    ia, ib = np.triu_indices(obs.n, 1)
    keep = (obs.cam[ia] == obs.cam[ib]) & (rank[ia] < max_per_camera) & (rank[ib] < max_per_camera)
    ia, ib = ia[keep], ib[keep]
    d = _angle(obs.b[ia], obs.b[ib]) if ia.size else np.zeros(0)
    score = rank[ia] + rank[ib] + 100.0 * (d < min_sep) - 0.5 * (counts[obs.cam[ia]] >= 3)
    return ia, ib, score.astype(float)


def _pair_schedule(ia: np.ndarray, ib: np.ndarray, score: np.ndarray, n_obs: int):
    """Yield pairs best score first, where every star of a pair that failed costs
    :data:`_FAIL_PENALTY`: a spurious detection (or a planet) is bright as often as not, and
    once it has spoiled a pair the next pairs avoid it. The caller sends True after a failure."""
    fails = np.zeros(n_obs)
    left = np.ones(ia.size, dtype=bool)
    while left.any():
        key = np.where(left, score + _FAIL_PENALTY * (fails[ia] + fails[ib]), np.inf)
        i = int(np.argmin(key))
        left[i] = False
        failed = yield int(ia[i]), int(ib[i])
        if failed:
            fails[ia[i]] += 1.0
            fails[ib[i]] += 1.0


def _pair_hypotheses(obs: _Obs, sky: _Sky, index: StarIndex, a: int, b: int, tol: float,
                     mag_tol: float) -> np.ndarray:
    """(H,2) sky positions (for a, b) of catalogue pairs whose separation matches (a, b)."""
    d = float(_angle(obs.b[a], obs.b[b]))
    slack = ABERRATION_SLOPE * d + 2.0 * PM_SLACK
    pi, pj = index.pairs_between(d - tol - slack, d + tol + slack)
    if pi.size == 0:
        return np.zeros((0, 2), dtype=int)
    exact = np.abs(_angle(sky.ref[pi], sky.ref[pj]) - d) <= tol
    pi, pj = pi[exact], pj[exact]
    hyp = np.concatenate([np.column_stack([pi, pj]), np.column_stack([pj, pi])]).astype(int)
    if sky.mags is not None:
        keep = _mag_ok(obs.mag[a], sky.mags[hyp[:, 0]], mag_tol) & _mag_ok(obs.mag[b], sky.mags[hyp[:, 1]], mag_tol)
        hyp = hyp[keep]
    return hyp


def _verify_stars(obs: _Obs, rank: np.ndarray, a: int, b: int, same_camera: bool, n_max: int) -> np.ndarray:
    """The stars used to screen the hypotheses of pair (a, b): the brightest others of the same
    camera (first pass) or of the other cameras (second pass)."""
    same = obs.cam == obs.cam[a]
    sel = (same if same_camera else ~same)
    sel[[a, b]] = False
    ks = np.nonzero(sel)[0]
    key = np.where(np.isnan(obs.mag[ks]), 99.0, obs.mag[ks]) + 0.01 * rank[ks]
    return ks[np.argsort(key, kind="stable")][:n_max]


def _screen(obs, sky, rot, a, b, ks, sigma, gate2, mag_tol):
    """Match stars ks under every hypothesis rot (H,3,3) with the two-star covariance.

    Returns (count (H,), pos (H,n), q (n,)): matches per hypothesis, matched positions, chance
    probability per star (density x gate area, density at the hypotheses' predictions).
    """
    p2 = np.linalg.inv(attitude_information(obs.b[[a, b]], sigma))
    sub = _Obs(b=obs.b[ks], cam=obs.cam[ks], local=obs.local[ks], mag=obs.mag[ks], E=obs.E[ks], A=obs.A[ks],
               n_cameras=obs.n_cameras)
    _, sinv, area, rad = _gates(sub, p2, sigma, gate2)
    pos, _ = _gated_candidates(obs, sky, rot, ks, sinv, float(rad.max()), gate2, mag_tol)
    return np.sum(pos >= 0, axis=1), pos, area


def _verify_pair(obs, sky, hyp, rot, a, b, ks, n_hyp, sigma, gate2, mag_tol, max_survivors) -> list[_Solution]:
    """Screen the hypotheses (hyp (H,2), rot (H,3,3)) of pair (a, b) with stars ks, grow the
    best survivors and give each grown solution its p_false (``n_hyp`` hypotheses so far)."""
    count, pos, area = _screen(obs, sky, rot, a, b, ks, sigma, gate2, mag_tol)
    out = []
    for h in np.argsort(-count, kind="stable")[:max_survivors]:
        if count[h] == 0:
            break
        seed = {a: int(hyp[h, 0]), b: int(hyp[h, 1])}
        seed_q = {}
        hit = np.nonzero(pos[h] >= 0)[0]
        dens = sky.density(obs.b[ks[hit]] @ rot[h], obs.mag[ks[hit]], mag_tol)
        for j, rho in zip(hit, dens):
            seed[int(ks[j])] = int(pos[h, j])
            seed_q[int(ks[j])] = min(1.0, float(rho * area[j]))
        sol = _grow(obs, sky, seed, seed_q, sigma, gate2, mag_tol)
        if sol is None or a not in sol.match or b not in sol.match:
            continue
        sol.p_false = _chance_p(sol, (a, b), obs.n, n_hyp)
        out.append(sol)
    return out


def identify_lost_in_space(obs_by_camera, cam_boresights_level, cam_radius_rad, ref_vectors, index: StarIndex, *,
                           mag_by_camera=None, tolerance_rad: float = DEFAULT_TOLERANCE,
                           sigma_rad: float = DEFAULT_SIGMA, mag_tolerance: float = DEFAULT_MAG_TOLERANCE,
                           max_p_false: float = 1e-3, max_sigma_rad: float = MAX_ATTITUDE_SIGMA,
                           gate2: float = GATE2, max_stars_per_camera: int = 8,
                           max_survivors: int = 8) -> Identification:
    """Identify the stars of all cameras without a prior attitude.

    obs_by_camera: list of (n_i,3) unit vectors in the level frame, one array per camera;
    cam_boresights_level: (C,3) boresights in the level frame; cam_radius_rad: field radius (half
    diagonal, rad), scalar or (C,); ref_vectors: (N,3) apparent reference directions (e.g. ITRS)
    of the index's catalogue rows (or of its stars, in index order); index: from :func:`load_index`;
    mag_by_camera: optional list of (n_i,) magnitudes (noisy, used within ``mag_tolerance``);
    tolerance_rad: pair-separation tolerance; sigma_rad: 1-sigma per-axis direction error;
    max_p_false: largest accepted false-solution probability; max_sigma_rad: largest accepted
    1-sigma attitude uncertainty of the matched stars (one camera alone fixes its roll poorly).
    """
    t0 = time.perf_counter()
    if not isinstance(index, StarIndex):
        raise IdentifyError(f"index must be a StarIndex (see load_index), got {type(index).__name__}")
    _check_params(tolerance_rad, sigma_rad, max_p_false)
    obs = _parse_obs(obs_by_camera, mag_by_camera)
    _check_fields(obs, cam_boresights_level, cam_radius_rad)
    sky = _Sky.from_index(index, ref_vectors)
    mode = "lost-in-space"
    if obs.n < 3:
        return _result(None, obs, sky, False, f"{obs.n} star(s) observed; lost-in-space needs at least 3", mode, 0, t0)
    rank = _brightness_rank(obs)
    ia, ib, score = _candidate_pairs(obs, max_stars_per_camera, min_sep=0.2 * DEG)
    if ia.size == 0:
        return _result(None, obs, sky, False, "no camera holds two stars", mode, 0, t0)
    n_hyp = 0
    sols: list[_Solution] = []
    schedule = _pair_schedule(ia, ib, score, obs.n)
    failed = None
    while True:
        try:
            a, b = schedule.send(failed)
        except StopIteration:
            break
        failed = True
        hyp = _pair_hypotheses(obs, sky, index, a, b, tolerance_rad, mag_tolerance)
        n_hyp += len(hyp)
        if len(hyp) == 0:
            continue
        rot = triad_pair(obs.b[a], obs.b[b], sky.ref[hyp[:, 0]], sky.ref[hyp[:, 1]])
        # triangles in the pair's camera first; the other cameras only when they did not settle it
        for same_camera in (True, False):
            ks = _verify_stars(obs, rank, a, b, same_camera, 4 if same_camera else 6)
            if ks.size == 0:
                continue
            new = _verify_pair(obs, sky, hyp, rot, a, b, ks, n_hyp, sigma_rad, gate2, mag_tolerance, max_survivors)
            failed = failed and not any(s.p_false <= max_p_false for s in new)
            sols += new
            best = min(sols, key=lambda s: s.p_false) if sols else None
            if best is not None and best.p_false <= max_p_false * 1e-3:
                return _finish(best, sols, obs, sky, max_p_false, max_sigma_rad, mode, n_hyp, t0)
    if not sols:
        return _result(None, obs, sky, False, f"no hypothesis verified ({n_hyp} tried)", mode, n_hyp, t0)
    best = min(sols, key=lambda s: s.p_false)
    return _finish(best, sols, obs, sky, max_p_false, max_sigma_rad, mode, n_hyp, t0)


def _finish(best: _Solution, sols: list, obs: _Obs, sky: _Sky, max_p_false: float, max_sigma: float, mode: str,
            n_hyp: int, t0: float) -> Identification:
    """Accept or reject the best solution; a distinct runner-up that is also acceptable makes the
    frame ambiguous."""
    for s in sols:
        # a distinct verified rival makes the frame ambiguous unless it is far less likely (a
        # chance alignment 1000 times likelier than the best one is not a rival)
        if (s is not best and s.p_false <= max_p_false and s.p_false <= 1e3 * best.p_false
                and _distinct(s.R, best.R)):
            best.p_false = max(best.p_false, 0.5)
            return _result(best, obs, sky, False, "ambiguous: two distinct attitudes verified", mode, n_hyp, t0)
    if best.p_false > max_p_false:
        return _result(best, obs, sky, False, f"best solution has p_false {best.p_false:.2g} > {max_p_false:.2g} "
                       f"({len(best.match)} stars matched)", mode, n_hyp, t0)
    return _accept_geometry(best, obs, sky, max_sigma, mode, n_hyp, t0)


def _accept_geometry(best: _Solution, obs: _Obs, sky: _Sky, max_sigma: float, mode: str, n_hyp: int,
                     t0: float) -> Identification:
    """Accept unless the matched stars leave an attitude axis worse than ``max_sigma`` (1-sigma):
    stars in one narrow field fix the roll about its boresight only to ~sigma / field."""
    if best.sigma_att > max_sigma:
        return _result(best, obs, sky, False, f"attitude poorly determined: 1-sigma {best.sigma_att / ARCSEC:.0f}\" "
                       f"> {max_sigma / ARCSEC:.0f}\" (matched stars span too small a field)", mode, n_hyp, t0)
    return _result(best, obs, sky, True, "", mode, n_hyp, t0)


def _check_params(tolerance_rad: float, sigma_rad: float, max_p_false: float) -> None:
    if not (0.0 < tolerance_rad < DEG):
        raise IdentifyError(f"tolerance_rad must be in (0, 1 deg), got {tolerance_rad}")
    if not (0.0 < sigma_rad < 0.1 * DEG):
        raise IdentifyError(f"sigma_rad must be in (0, 0.1 deg), got {sigma_rad}")
    if not (0.0 < max_p_false <= 1.0):
        raise IdentifyError(f"max_p_false must be in (0, 1], got {max_p_false}")


# ============================================================================== tracking
def _tracking_sky(ref: np.ndarray, mags, obs: _Obs, pred: np.ndarray, margin: float) -> Optional[_Sky]:
    """The reference stars within ``margin`` of the predicted directions ``pred`` (K,3) of each
    camera's stars (one cap per camera around their mean), with a small k-d tree."""
    centres, cosr = [], []
    for c in np.unique(obs.cam):
        p = pred[obs.cam == c]
        m = p.sum(axis=0)
        m /= np.linalg.norm(m)
        centres.append(m)
        cosr.append(math.cos(min(float(np.max(_angle(p, m[None]))) + margin, math.pi)))
    dots = ref @ np.ascontiguousarray(np.array(centres).T)  # a C-order operand: the BLAS path
    near = dots[:, 0] >= cosr[0]
    for j in range(1, len(centres)):
        near |= dots[:, j] >= cosr[j]
    sel = np.nonzero(near)[0]
    if sel.size == 0:
        return None
    sky = _Sky(ref[sel], sel, None if mags is None else mags[sel], cKDTree(ref[sel]))
    sky.global_density = ref.shape[0] / (4.0 * math.pi)
    sky.set_all_mags(mags)
    return sky


def _anchor_candidates(obs: _Obs, has_cand: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (ia, ib) of stars that have gated candidates and their base score: pairs in
    different cameras (which fix all three axes) first, then bright, then wide."""
    rank = _brightness_rank(obs)
    ia, ib = np.triu_indices(obs.n, 1)
    keep = has_cand[ia] & has_cand[ib]
    ia, ib = ia[keep], ib[keep]
    d = _angle(obs.b[ia], obs.b[ib]) if ia.size else np.zeros(0)
    score = 10.0 * (obs.cam[ia] == obs.cam[ib]) + rank[ia] + rank[ib] - 0.1 * d
    return ia, ib, score


def identify_tracking(obs_by_camera, ref_vectors, r_prior, prior_sigma_rad: float, *, mag_by_camera=None,
                      ref_mags=None, sigma_rad: float = DEFAULT_SIGMA, mag_tolerance: float = TRACKING_MAG_TOLERANCE,
                      max_p_false: float = 1e-2, max_sigma_rad: float = MAX_ATTITUDE_SIGMA, gate2: float = GATE2,
                      max_anchor_pairs: int = 12) -> Identification:
    """Identify the stars near their predicted places under a prior attitude.

    obs_by_camera: list of (n_i,3) level-frame unit vectors; ref_vectors: (N,3) reference
    directions (catalogue rows); r_prior: (3,3) prior rotation reference -> level (the last fix,
    or a rough site and azimuth via :func:`hil.frames.itrs_to_level`); prior_sigma_rad: 1-sigma
    per-axis error of the prior (rad, up to a few degrees); ref_mags: optional (N,) catalogue
    magnitudes for the magnitude window. Works with two stars (best in different cameras).
    """
    t0 = time.perf_counter()
    _check_params(DEFAULT_TOLERANCE, sigma_rad, max_p_false)
    r0 = _check_rotation(r_prior, "r_prior")
    if not (0.0 < prior_sigma_rad <= 10.0 * DEG):
        raise IdentifyError(f"prior_sigma_rad must be in (0, 10 deg], got {prior_sigma_rad}")
    obs = _parse_obs(obs_by_camera, mag_by_camera)
    ref = _unit_rows(ref_vectors, "ref_vectors")
    mags = None if ref_mags is None else np.asarray(ref_mags, dtype=float)
    if mags is not None and mags.shape != (ref.shape[0],):
        raise IdentifyError(f"ref_mags must have shape ({ref.shape[0]},), got {mags.shape}")
    mode = "tracking"
    empty = _Sky(np.zeros((0, 3)), np.zeros(0, int), None, None)
    if obs.n < 2:
        return _result(None, obs, empty, False, f"{obs.n} star(s) observed; tracking needs at least 2", mode, 0, t0)
    p0 = prior_sigma_rad ** 2 * np.eye(3)
    _, sinv0, area0, rad0 = _gates(obs, p0, sigma_rad, gate2, _PRIOR_AREA_GATE2)
    pred = obs.b @ r0
    sky = _tracking_sky(ref, mags, obs, pred, float(rad0.max()) + _DENSITY_RADIUS)
    if sky is None:
        return _result(None, obs, empty, False, "no catalogue star near the predicted places", mode, 0, t0)
    cands = _all_gated(obs, sky, r0, sinv0, rad0, gate2, mag_tolerance)
    has = np.array([len(c) > 0 for c in cands])
    if has.sum() < 2:
        return _result(None, obs, sky, False, f"only {int(has.sum())} star(s) have a catalogue star within the "
                       "prior's gate", mode, 0, t0)
    prior_info = (r0, float(prior_sigma_rad))
    tol_sep = math.sqrt(gate2) * math.sqrt(2.0) * sigma_rad
    sols: list[_Solution] = []
    anchors: dict = {}  # match set -> the anchor pairs whose growth reached it
    n_hyp = 0
    n_gated = int(has.sum())
    dens0 = sky.density(pred, obs.mag, mag_tolerance)
    ia, ib, score = _anchor_candidates(obs, has)
    schedule = _pair_schedule(ia, ib, score, obs.n)
    failed = None
    for _ in range(max_anchor_pairs):
        try:
            a, b = schedule.send(failed)
        except StopIteration:
            break
        grown = 0
        d_obs = float(_angle(obs.b[a], obs.b[b]))
        ca_all, cb_all = np.asarray(cands[a]), np.asarray(cands[b])
        d_ref = _angle(sky.ref[ca_all][:, None, :], sky.ref[cb_all][None, :, :])
        ok = (np.abs(d_ref - d_obs) <= tol_sep) & (ca_all[:, None] != cb_all[None, :])
        for i, j in zip(*np.nonzero(ok)):
            n_hyp += 1
            sol = _grow(obs, sky, {a: int(ca_all[i]), b: int(cb_all[j])}, {}, sigma_rad, gate2, mag_tolerance,
                        prior=prior_info, area_gate2=_PRIOR_AREA_GATE2)
            if sol is None:
                continue
            grown = max(grown, len(sol.match))
            key = frozenset(sol.match.items())
            if key not in anchors:
                _score_tracking(sol, obs, sky, a, r0, prior_sigma_rad, sigma_rad, gate2, dens0, area0)
                sols.append(sol)
                anchors[key] = []
            anchors[key].append((a, b))
        # an anchor fails when what it grew leaves gated stars unexplained: one of its stars may
        # be an outlier (a centroid pulled by a hot pixel or a blend) that the growth built on
        failed = grown < max(3, n_gated)
        if sols:
            # done when every star with candidates is matched (a rival matching as many would
            # contain this anchor pair, whose combinations were all tried), or when confident and
            # no larger consensus can be left: a set without an outlier of the anchor pair explains
            # at most all stars but that one, so with one star unexplained none can; with more, the
            # set must be reached again from an anchor pair sharing no star with an earlier one
            best = _rank_tracking(sols)
            n_best = len(best.match)
            if n_best >= n_gated or (n_best >= 3 and best.p_false <= 1e-3 * max_p_false and (
                    n_best >= n_gated - 1 or _confirmed(anchors[frozenset(best.match.items())]))):
                break
    if not sols:
        return _result(None, obs, sky, False, f"no consistent pair among the gated candidates ({n_hyp} tried)",
                       mode, n_hyp, t0)
    best = _rank_tracking(sols)
    if best.p_false > max_p_false:
        return _result(best, obs, sky, False, f"p_false {best.p_false:.2g} > {max_p_false:.2g} "
                       f"({len(best.match)} stars matched)", mode, n_hyp, t0)
    return _accept_geometry(best, obs, sky, max_sigma_rad, mode, n_hyp, t0)


def _confirmed(pairs: list) -> bool:
    """True when two of the anchor pairs (a, b) share no star."""
    return any(not set(p) & set(q) for i, p in enumerate(pairs) for q in pairs[i + 1:])


def _all_gated(obs: _Obs, sky: _Sky, r0: np.ndarray, sinv: np.ndarray, radius: np.ndarray, gate2: float,
               mag_tol: float) -> list[list[int]]:
    """Every gated candidate (sky positions) of each star under the prior rotation r0, nearest
    (Mahalanobis) first; ``radius`` (K,) bounds each star's gate (rad)."""
    pred = obs.b @ r0
    chord = 2.0 * np.sin(0.5 * np.minimum(radius, math.pi))
    lists = sky.tree.query_ball_point(pred, chord)
    lens = np.array([len(x) for x in lists])
    out: list[list[int]] = [[] for _ in range(obs.n)]
    if lens.sum() == 0:
        return out
    c = np.concatenate([np.asarray(x, dtype=int) for x in lists])
    j = np.repeat(np.arange(obs.n), lens)
    t = np.einsum("si,sim->sm", sky.ref[c] @ r0.T, obs.E[j])
    d2 = np.einsum("sm,sml,sl->s", t, sinv[j], t)
    ok = (d2 <= gate2) & (np.einsum("si,si->s", sky.ref[c], pred[j]) > 0)
    if sky.mags is not None:
        ok &= _mag_ok(obs.mag[j], sky.mags[c], mag_tol)
    order = np.lexsort((d2, j))
    for s_ in order[ok[order]]:
        out[int(j[s_])].append(int(c[s_]))
    return out


def _score_tracking(sol: _Solution, obs: _Obs, sky: _Sky, anchor: int, r0: np.ndarray, prior_sigma: float,
                    sigma: float, gate2: float, dens0: np.ndarray, area0: np.ndarray) -> None:
    """Prior chi-square of the solution and its chance probability.

    The anchor star is free; the number of hypotheses is the expected number of catalogue stars
    in its prior gate (at least 1). A match without an admission probability (the second anchor)
    gets the area of its gate under the prior plus the anchor (a strip along the roll about the
    anchor)."""
    d = sol.R @ r0.T
    ang = math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(d) - 1.0))))
    sol.prior_chi2 = (ang / prior_sigma) ** 2
    free = anchor if anchor in sol.match else min(sol.match)
    n_hyp = max(1.0, float(dens0[free] * area0[free]))
    info = np.eye(3) / prior_sigma ** 2 + attitude_information(obs.b[[free]], sigma)
    _, _, area, _ = _gates(obs, np.linalg.inv(info), sigma, gate2, _PRIOR_AREA_GATE2)
    for k in sol.match:
        if k != free and k not in sol.q:
            sol.q[k] = min(1.0, float(dens0[k] * area[k]))
    sol.p_false = _chance_p(sol, (free,), obs.n, n_hyp)


def _tracking_cost(s: _Solution) -> float:
    return s.prior_chi2 + s.chi2 + s.mag_chi2


#: A competing tracking solution whose attitude lies within this many combined 1-sigma of the
#: best one's is the same attitude, not a rival (e.g. one star matched to either component of
#: an unresolved double star): it does not make the best one false.
SAME_ATTITUDE_SIGMA = 3.0


def _rank_tracking(sols: list[_Solution]) -> _Solution:
    """Most matches, then smallest prior + residual + magnitude chi-square; p_false includes the
    posterior weight ``exp(-dcost / 2)`` of the competing solutions with as many matches and a
    distinct attitude (more than :data:`SAME_ATTITUDE_SIGMA` combined sigma from the best)."""
    n_best = max(len(s.match) for s in sols)
    top = [s for s in sols if len(s.match) == n_best]
    top.sort(key=_tracking_cost)
    best = top[0]
    cost0 = _tracking_cost(best)
    rivals = [s for s in top[1:] if not fr.rotation_angle(best.R, s.R)
              <= SAME_ATTITUDE_SIGMA * math.hypot(best.sigma_att, s.sigma_att)]
    if rivals:
        w = sum(math.exp(-0.5 * min(700.0, _tracking_cost(s) - cost0)) for s in rivals)
        best.p_false = max(best.p_false, w / (1.0 + w))
    return best

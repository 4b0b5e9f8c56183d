"""Lost-in-space plate solving of a single frame from a camera of unknown field of view.

Given one star-camera frame and a range of possible horizontal fields of view, find the ICRS
direction of the image centre, the roll about it, the focal length (so the field of view) and the
identified stars, with no prior attitude. This is the starting point of a calibration: it needs
no device file.

Conventions (docs/conventions.md)
----------------------------------------
* Pixels: ``(u, v)`` = (column, row); integer values are pixel centres; ``(0, 0)`` is the centre
  of the top-left pixel; the image centre is ``c = ((W - 1) / 2, (H - 1) / 2)``.
* Camera model: the pinhole of docs/conventions.md with the principal point at the image centre, the
  focal length ``f_px`` (pixels) free and optionally the first radial term ``k1`` (paper eq. 2)::

      x = x_op / z_op,  y = y_op / z_op,  r^2 = x^2 + y^2
      u = f_px x (1 + k1 r^2) + c_u,   v = f_px y (1 + k1 r^2) + c_v

  The optical frame has z along the boresight, x along +u and y along +v (down the image).
* Attitude: ``rotation`` is the matrix ``R`` mapping ICRS coordinates to optical-frame
  coordinates, ``v_op = R @ v_ICRS``; its rows are the optical axes expressed in ICRS.
* ``ra_deg``, ``dec_deg``: ICRS (astrometric: catalogue place at the epoch, no aberration, no
  light deflection) of the image centre, which is the boresight ``R[2]``.
* ``roll_deg``: the position angle of the image's up direction (towards row 0, i.e. ``-v``, the
  optical ``-y`` axis ``-R[1]``) at the image centre, measured from celestial north towards east,
  in [0, 360). With north up and east to the left (the sky seen from inside, as an unmirrored
  camera images it) the roll is 0; it grows as the camera turns anticlockwise about the boresight
  as seen from behind the camera. In other solvers' terms: roll = tetra3rs ``roll_deg`` + 180
  (tetra3rs gives the position angle of ``+v``) = 360 - cedar-solve/tetra3 ``Roll``.
* ``fov_deg``: horizontal field of view ``2 atan(W / (2 f_px))`` of the fitted pinhole (as
  :attr:`hil.camera.Camera.fov_deg`).

Method (tetra3-style geometric hashing; Pettersson, ESA tetra3; Brown et al. 2023, cedar-solve)
----------------------------------------------------------------------------------------------
1. **Pattern database** (built once per catalogue and FOV range, cached on disk with ``np.savez``
   in :func:`hil.catalog.cache_dir`, keyed by the catalogue key, the FOV range, the parameters and
   :data:`DB_VERSION`). For each pattern scale ``s`` (from the largest field of the range down by
   a factor :attr:`DatabaseParams.multiscale_step` to about the smallest):

   * *pattern stars*: a Hipparcos star is kept when fewer than ``rank`` brighter stars lie within
     ``rho = (s / 2) sqrt(rank / per_field)`` of it, which gives about ``per_field`` stars per
     circle of diameter ``s`` wherever the sky is (brightness-ranked thinning);
   * *lattice fields*: ``oversampling * 4 pi / s^2`` centres on a Fibonacci sphere; in each
     circle of diameter ``s`` the ``stars_per_field`` brightest pattern stars give all their
     4-star combinations;
   * *key*: the six angular separations of a pattern sorted, divided by the largest, leave five
     ratios in [0, 1] (invariant to rotation and to the plate scale); each is quantised into
     ``n_bins`` bins and the five bin numbers form one integer key. The patterns are stored sorted
     by key, with their exact ratios and their largest separation.

2. **Search**: the brightest centroids are turned into rays for a ladder of trial focal lengths
   spanning the FOV range (steps of :data:`TRIAL_STEP`, so that the ratios computed with a wrong
   trial focal length differ from the true ones by less than the tolerance). Their 4-star
   combinations are tried brightest first (breadth first: all combinations of the first n stars
   before the n+1-th is used). The ratios' neighbouring bins (2^5 keys) are looked up with a binary
   search; a hit must agree within the tolerance on all five ratios, its implied field of view
   must be inside the range, and after the star-to-star correspondence is found (the one of the
   24 permutations that best matches the six separations) and the rotation is solved (Wahba,
   :func:`hil.wahba.solve_svd_batch`, proper rotations only, so mirror images are rejected), the
   four stars must fit to 1 % of the pattern's size.

3. **Verification**: catalogue stars (carried to the epoch) are projected with the candidate's
   attitude and focal length; the ``N_cat`` brightest inside the frame are matched to the
   centroids within ``r`` pixels. The chance that one of ``n`` other centroids falls within ``r``
   of a projected star is ``p = N_cat pi r^2 / (W H)``; the probability that ``k`` or more of them
   do by chance is the binomial tail ``P(K >= k; n, p)``. ``p_false`` is that tail times the number
   of patterns in the database (a Bonferroni bound over everything the search could have hit); a
   candidate is accepted when ``p_false < match_threshold``.

4. **Refinement**: the attitude, ``f_px`` (and ``k1`` when asked) are fitted by robust least
   squares to the pixel positions of all matched stars; stars are re-matched with a radius of
   ``max(2 px, 4 x rms)`` and the fit repeated. Catalogue stars with a neighbour within
   :data:`BLEND_PX` that is less than :data:`BLEND_MAG` fainter are left out (a blend's centroid
   is neither star's position).

Proper motion: without ``utc`` the catalogue place at the Hipparcos epoch J1991.25 is used; with
``utc`` each star is carried linearly along its proper motion to that epoch (TT), as
``u(t) = normalise(u0 + dt (mu_alpha* e + mu_delta n))`` with ``e``, ``n`` the local east and north
unit vectors (parallax and radial velocity are ignored: < 0.01" for these stars over decades).

The paper (Wang et al., Acta Photonica Sinica 44(9) 0923002, 2015) takes identified stars as given (section 1.3);
this module supplies that identification. Its camera model is the one of eq. 2 and the rotation
from the pattern's star pairs is Wahba's problem, eq. 10.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from scipy.stats import binom

from hil.camera import project as camera_project
from hil.camera import unproject
from hil.catalog import HIP_EPOCH_JD, StarCatalog, cache_dir, cache_lock, load_catalog, save_npz_atomic
from hil.errors import InputError
from hil.timescale import parse_utc, utc_to_tt
from hil.units import ARCSEC_PER_RAD as _ARCSEC_PER_RAD
from hil.units import MAS_PER_RAD as _MAS_PER_RAD
from hil.wahba import solve_svd_batch

__all__ = [
    "DB_VERSION",
    "DEFAULT_FOV_RANGE_DEG",
    "DatabaseParams",
    "PatternDatabase",
    "PlateSolution",
    "PlateSolveError",
    "build_database",
    "load_database",
    "database_path",
    "plate_solve",
    "pixel_rays",
    "project",
    "edge_ratios",
    "roll_deg_of",
    "radec_deg_of",
    "propagate",
    "epoch_years",
    "false_match_probability",
]

DB_VERSION = "1"
"""Version of the pattern-database layout and algorithm; part of the cache key."""
DEFAULT_FOV_RANGE_DEG = (4.0, 30.0)
"""Horizontal field of view range searched when none is given (degrees): it holds the suite's
4.5 deg cameras and the 11.4 deg test camera (database: 3.0 M patterns, 150 MB, built once in
about 12 s on this machine, loaded in about 0.15 s)."""
FOV_LIMITS_DEG = (3.0, 60.0)
"""Fields of view this solver accepts (degrees). Below 3 deg a field holds fewer than ~20
Hipparcos stars (complete to V ~ 8) and the database would hold nearly every star; above 60 deg
a pinhole without higher distortion terms no longer describes a lens."""
TRIAL_STEP = 1.08
"""Ratio of consecutive trial focal lengths: a 4 % focal-length error changes the edge ratios of a
pattern spanning a 16 deg field by < 0.001 (second order in the field angle), below RATIO_TOL."""
RATIO_TOL = 0.004
"""Tolerance on each of the five edge ratios (centroid noise 0.3 px on a 150 px edge is 0.002)."""
FIT_TOL = 0.01
"""A pattern's four stars must fit their catalogue stars to this fraction of its largest edge."""
BLEND_PX = 3.0
"""Catalogue stars closer than this in the frame (px) are a blend for a PSF of sigma ~1 px."""
BLEND_MAG = 2.5
"""A neighbour less than this much fainter (flux > 10 %) pulls a 3 px blend's centroid > 0.3 px."""
_EDGES = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])
_PERMS = np.array(list(itertools.permutations(range(4))))


class PlateSolveError(InputError):
    """Bad input to the plate solver (frame, field-of-view range, time, centroids), with the reason."""


# ------------------------------------------------------------------------------------------------
# geometry
# ------------------------------------------------------------------------------------------------
def _unit(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` scaled to unit length."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _separation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between unit vectors ``a`` and ``b`` (..., 3): ``2 asin(|a - b| / 2)``."""
    return 2.0 * np.arcsin(np.clip(0.5 * np.linalg.norm(a - b, axis=-1), 0.0, 1.0))


def _chord(angle_rad: float) -> float:
    """Chord length on the unit sphere of an angle (rad), for k-d tree radii."""
    return 2.0 * math.sin(0.5 * angle_rad)


def _centre(width: int, height: int) -> tuple[float, float]:
    """The principal point the plate solver assumes: the image centre ``((W-1)/2, (H-1)/2)``."""
    return 0.5 * (width - 1), 0.5 * (height - 1)


def pixel_rays(u, v, f_px: float, width: int, height: int, k1: float = 0.0) -> np.ndarray:
    """Unit rays (N, 3) in the optical frame of pixels ``(u, v)``.

    The camera model of :mod:`hil.camera` (:func:`hil.camera.unproject`) with the principal point
    at the image centre ``((W-1)/2, (H-1)/2)`` and only the radial term ``k1``.
    """
    return unproject(u, v, f_px, _centre(width, height), (float(k1), 0.0, 0.0, 0.0, 0.0))


def project(rotation: np.ndarray, vectors: np.ndarray, f_px: float, width: int, height: int,
            k1: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels ``(u, v)`` of ICRS unit vectors (N, 3) through attitude ``rotation`` (ICRS -> optical).

    Returns u, v and a mask of the vectors in front of the camera (z_op > 0); the pixels of the
    others are NaN. The model of :func:`hil.camera.project` with the principal point at the image
    centre and only k1 (paper eq. 2).
    """
    u, v, front = camera_project(vectors @ np.asarray(rotation).T, f_px, _centre(width, height),
                                 (float(k1), 0.0, 0.0, 0.0, 0.0))
    return np.where(front, u, np.nan), np.where(front, v, np.nan), front


def edge_ratios(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pattern key of 4-star patterns: vectors (P, 4, 3) -> ratios (P, 5), largest (P,) rad.

    The six separations sorted ascending, the five smallest divided by the largest.
    """
    e = np.sort(_separation(vectors[:, _EDGES[:, 0]], vectors[:, _EDGES[:, 1]]), axis=1)
    return e[:, :5] / e[:, 5:6], e[:, 5]


def radec_deg_of(vector) -> tuple[float, float]:
    """ICRS right ascension in [0, 360) and declination of a unit vector (degrees)."""
    x, y, z = np.asarray(vector, float) / np.linalg.norm(vector)
    return float(np.degrees(np.arctan2(y, x)) % 360.0), float(np.degrees(np.arcsin(np.clip(z, -1, 1))))


def _east_north(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local east and north unit vectors (N, 3) at ICRS unit vectors (N, 3) (poles: any pair)."""
    ra = np.arctan2(vectors[:, 1], vectors[:, 0])
    dec = np.arcsin(np.clip(vectors[:, 2], -1.0, 1.0))
    east = np.column_stack([-np.sin(ra), np.cos(ra), np.zeros_like(ra)])
    north = np.column_stack([-np.sin(dec) * np.cos(ra), -np.sin(dec) * np.sin(ra), np.cos(dec)])
    return east, north


def roll_deg_of(rotation: np.ndarray) -> float:
    """Roll (deg, [0, 360)) of an attitude: position angle of the image's up (-v) direction.

    ``up = -R[1]`` (ICRS); roll = atan2(up . east, up . north) at the boresight ``R[2]``: the
    angle from celestial north towards east (module docstring).
    """
    r = np.asarray(rotation, float)
    east, north = _east_north(r[2][None, :])
    up = -r[1]
    return float(np.degrees(np.arctan2(up @ east[0], up @ north[0])) % 360.0)


def epoch_years(utc: str) -> float:
    """Julian years (TT) from the Hipparcos epoch J1991.25 to a UTC ISO 8601 instant."""
    try:
        jd1, jd2 = utc_to_tt(*parse_utc(utc))
    except ValueError as exc:
        raise PlateSolveError(str(exc), field="utc") from None
    return float(((jd1 - HIP_EPOCH_JD) + jd2) / 365.25)


def propagate(vectors: np.ndarray, pmra_mas: np.ndarray, pmdec_mas: np.ndarray, years: float) -> np.ndarray:
    """ICRS unit vectors carried ``years`` along linear proper motion (mas/yr; pmra = mu_alpha*)."""
    if years == 0.0:
        return vectors
    east, north = _east_north(vectors)
    step = (years / _MAS_PER_RAD) * (pmra_mas[:, None] * east + pmdec_mas[:, None] * north)
    return _unit(vectors + step)


def _fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit vectors (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def false_match_probability(n_trials: int, n_hits: int, n_catalog: int, radius_px: float,
                            width: int, height: int, n_patterns: int) -> float:
    """``p_false``: binomial chance-match probability times the number of database patterns.

    Each of ``n_trials`` centroids (other than the pattern's four) lands within ``radius_px`` of
    one of ``n_catalog`` projected stars by chance with ``p = n_catalog pi r^2 / (W H)``; the tail
    ``P(K >= n_hits)`` is multiplied by ``n_patterns`` (Bonferroni) and clipped to 1.
    """
    p = min(1.0, n_catalog * math.pi * radius_px ** 2 / (width * height))
    if n_hits <= 0:
        return 1.0
    tail = float(binom.sf(n_hits - 1, max(n_trials, 0), p))
    return float(min(1.0, tail * max(n_patterns, 1)))


# ------------------------------------------------------------------------------------------------
# pattern database
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DatabaseParams:
    """Parameters of the pattern database (all part of its cache key).

    per_field: pattern stars wanted per circle of diameter ``s`` (a scale);
    rank: a pattern star has fewer than ``rank`` brighter stars within ``(s/2) sqrt(rank/per_field)``;
    stars_per_field: brightest pattern stars of a lattice field whose 4-combinations are stored;
    oversampling: lattice fields per ``s^2`` steradian (times 4 pi);
    multiscale_step: ratio of consecutive scales; n_bins: quantisation bins per ratio;
    max_magnitude: faintest Hp magnitude kept for verification.
    """

    per_field: float = 10.0
    rank: int = 2
    stars_per_field: int = 8
    oversampling: float = 12.0
    multiscale_step: float = 1.5
    n_bins: int = 125
    max_magnitude: float = 10.0


@dataclass(frozen=True)
class PatternDatabase:
    """Patterns of a catalogue for a range of fields of view (see the module docstring).

    Star table (brightest first, Hipparcos epoch J1991.25, ICRS): hip, vectors (N, 3), pmra,
    pmdec (mas/yr, pmra = mu_alpha*), mag (Hp). Patterns: stars (P, 4) rows of the star table,
    keys (P,) int64 sorted, ratios (P, 5), largest (P,) rad. scales_deg: pattern scales.
    """

    hip: np.ndarray
    vectors: np.ndarray
    pmra: np.ndarray
    pmdec: np.ndarray
    mag: np.ndarray
    stars: np.ndarray
    keys: np.ndarray
    ratios: np.ndarray
    largest: np.ndarray
    scales_deg: np.ndarray
    fov_range_deg: tuple[float, float]
    n_bins: int
    key: str = ""
    _tree: list = field(default_factory=list, repr=False, compare=False)

    @property
    def n_patterns(self) -> int:
        return int(self.keys.size)

    @property
    def max_scale_rad(self) -> float:
        return float(np.radians(self.scales_deg.max()))

    def tree(self) -> cKDTree:
        """k-d tree of the star vectors (built on first use)."""
        if not self._tree:
            self._tree.append(cKDTree(self.vectors))
        return self._tree[0]

    def save(self, path: Path) -> None:
        """Write the database to ``path`` (uncompressed so that loading is fast; atomically:
        :func:`hil.catalog.save_npz_atomic`)."""
        save_npz_atomic(path, hip=self.hip, vectors=self.vectors, pmra=self.pmra, pmdec=self.pmdec,
                        mag=self.mag, stars=self.stars, keys=self.keys, ratios=self.ratios,
                        largest=self.largest, scales_deg=self.scales_deg,
                        fov_range_deg=np.asarray(self.fov_range_deg), n_bins=np.asarray(self.n_bins),
                        key=np.asarray(self.key), version=np.asarray(DB_VERSION))

    @classmethod
    def load(cls, path: Path) -> "PatternDatabase":
        """Read a database written by :meth:`save`."""
        with np.load(path) as z:
            if str(z["version"]) != DB_VERSION:
                raise PlateSolveError(f"pattern database {path} has version {z['version']}, not {DB_VERSION}")
            arrays = {k: z[k] for k in ("hip", "vectors", "pmra", "pmdec", "mag", "stars", "keys",
                                        "ratios", "largest", "scales_deg")}
            return cls(**arrays, fov_range_deg=tuple(float(x) for x in z["fov_range_deg"]),
                       n_bins=int(z["n_bins"]), key=str(z["key"]))


def _progress_to_stderr(message: str) -> None:
    """Default progress sink of the database build: one line on stderr."""
    print(f"platesolve: {message}", file=sys.stderr, flush=True)


def _scales_deg(fov_range_deg: tuple[float, float], step: float) -> np.ndarray:
    """Pattern scales: the largest field, then down by ``step`` while above ~0.7 x the smallest."""
    lo, hi = fov_range_deg
    scales = [hi]
    while scales[-1] / step >= 0.7 * lo:
        scales.append(scales[-1] / step)
    return np.array(scales)


def _pattern_stars(vectors: np.ndarray, scale_rad: float, params: DatabaseParams) -> np.ndarray:
    """Rows (brightest first) of stars with fewer than ``rank`` brighter stars within rho."""
    expected = 16.0 * params.per_field / scale_rad ** 2
    n = min(len(vectors), int(40 * expected) + 100)
    rho = 0.5 * scale_rad * math.sqrt(params.rank / params.per_field)
    pairs = cKDTree(vectors[:n]).query_pairs(_chord(rho), output_type="ndarray")
    n_brighter = np.bincount(pairs[:, 1], minlength=n) if pairs.size else np.zeros(n, int)
    return np.nonzero(n_brighter < params.rank)[0]


def _lattice_patterns(pvec: np.ndarray, scale_rad: float, params: DatabaseParams) -> np.ndarray:
    """Unique sorted 4-tuples (rows of ``pvec``) from the lattice fields of one scale."""
    n_c = int(params.oversampling * 4.0 * math.pi / scale_rad ** 2) + 1
    centres = _fibonacci_sphere(n_c)
    k = min(len(pvec), 6 * params.stars_per_field)
    _, idx = cKDTree(pvec).query(centres, k=k, distance_upper_bound=_chord(0.5 * scale_rad))
    idx = np.sort(idx.reshape(n_c, k), axis=1)[:, :params.stars_per_field]
    if idx.shape[1] < 4:
        return np.zeros((0, 4), np.int64)
    combos = np.array(list(itertools.combinations(range(idx.shape[1]), 4)))
    pats = idx[:, combos].reshape(-1, 4)
    return _unique_rows(pats[(pats < len(pvec)).all(axis=1)].astype(np.int64))


def _unique_rows(rows: np.ndarray) -> np.ndarray:
    """Unique rows of an (N, 4) integer array, in lexicographic order (lexsort + compare, much
    faster than ``np.unique(axis=0)``)."""
    rows = rows[np.lexsort(rows.T[::-1])]
    if rows.size == 0:
        return rows
    return rows[np.concatenate([[True], np.any(rows[1:] != rows[:-1], axis=1)])]


def _bin_key(bins: np.ndarray, n_bins: int) -> np.ndarray:
    """One int64 key from five bin numbers (..., 5)."""
    return (bins.astype(np.int64) * (np.int64(n_bins) ** np.arange(5, dtype=np.int64))).sum(axis=-1)


def _chunked_edge_ratios(vectors: np.ndarray, pats: np.ndarray, chunk: int = 250_000):
    """:func:`edge_ratios` of patterns given as rows of ``vectors``, in chunks (bounded memory)."""
    ratios = np.empty((len(pats), 5), np.float32)
    largest = np.empty(len(pats), np.float64)
    for a in range(0, len(pats), chunk):
        ratios[a:a + chunk], largest[a:a + chunk] = edge_ratios(vectors[pats[a:a + chunk]])
    return ratios, largest


def _check_fov_range(fov_range_deg) -> tuple[float, float]:
    """Validated (min, max) horizontal field of view in degrees."""
    try:
        lo, hi = (float(x) for x in fov_range_deg)
    except (TypeError, ValueError):
        raise PlateSolveError(f"must be two numbers (min, max) in degrees, got {fov_range_deg!r}",
                              field="fov_range_deg") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise PlateSolveError(f"must be finite with min <= max, got ({lo}, {hi})", field="fov_range_deg")
    if lo < FOV_LIMITS_DEG[0] or hi > FOV_LIMITS_DEG[1]:
        raise PlateSolveError(f"({lo}, {hi}) deg is outside the supported {FOV_LIMITS_DEG[0]}-"
                              f"{FOV_LIMITS_DEG[1]} deg", field="fov_range_deg")
    return lo, hi


def _database_key(catalog: StarCatalog, fov_range_deg, params: DatabaseParams) -> str:
    """Cache key: catalogue key, FOV range, parameters and DB_VERSION."""
    text = f"{catalog.key}|{fov_range_deg[0]:.4f}|{fov_range_deg[1]:.4f}|{asdict(params)}|{DB_VERSION}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def database_path(fov_range_deg=DEFAULT_FOV_RANGE_DEG, catalog: StarCatalog | None = None,
                  params: DatabaseParams = DatabaseParams()) -> Path:
    """Where the pattern database of this catalogue, FOV range and parameters is cached."""
    rng = _check_fov_range(fov_range_deg)
    cat = load_catalog() if catalog is None else catalog
    return cache_dir() / f"platesolve-{_database_key(cat, rng, params)}.npz"


def build_database(fov_range_deg=DEFAULT_FOV_RANGE_DEG, catalog: StarCatalog | None = None, *,
                   params: DatabaseParams = DatabaseParams(),
                   progress: Callable[[str], None] | None = _progress_to_stderr) -> PatternDatabase:
    """Build the pattern database of ``catalog`` (default Hipparcos-2) for a FOV range (deg).

    ``progress`` receives one line per step (None: silent). Not cached: see :func:`load_database`.
    """
    rng = _check_fov_range(fov_range_deg)
    if not 1 <= params.n_bins <= 1.0 / (2.0 * RATIO_TOL):
        raise PlateSolveError(f"must be 1-{int(1 / (2 * RATIO_TOL))} so that a +-{RATIO_TOL} window "
                              f"spans at most two bins, got {params.n_bins}", field="n_bins")
    cat = load_catalog() if catalog is None else catalog
    say = progress or (lambda message: None)
    stars = cat.brighter_than(params.max_magnitude)
    if len(stars) < 4:
        raise PlateSolveError(f"catalogue has {len(stars)} stars brighter than {params.max_magnitude}",
                              field="catalog")
    vectors = stars.unit_vectors()
    scales = _scales_deg(rng, params.multiscale_step)
    t0 = time.perf_counter()
    say(f"building pattern database for FOV {rng[0]:g}-{rng[1]:g} deg from {len(stars)} stars, "
        f"{len(scales)} scales")
    all_stars = []
    for i, s in enumerate(scales):
        s_rad = math.radians(s)
        prow = _pattern_stars(vectors, s_rad, params)
        pats = prow[_lattice_patterns(vectors[prow], s_rad, params)]
        all_stars.append(pats)
        say(f"scale {i + 1}/{len(scales)} ({s:.2f} deg): {prow.size} pattern stars, "
            f"{len(pats)} patterns ({time.perf_counter() - t0:.1f} s)")
    pats = _unique_rows(np.concatenate(all_stars))
    ratios, largest = _chunked_edge_ratios(vectors, pats)
    keys = _bin_key(np.minimum((ratios.astype(np.float64) * params.n_bins).astype(np.int64),
                               params.n_bins - 1), params.n_bins)
    order = np.argsort(keys, kind="stable")
    say(f"{len(pats)} patterns in {time.perf_counter() - t0:.1f} s")
    return PatternDatabase(hip=stars.hip.astype(np.int32), vectors=vectors, pmra=stars.pmra,
                           pmdec=stars.pmdec, mag=stars.mag.astype(np.float32),
                           stars=pats[order].astype(np.int32), keys=keys[order],
                           ratios=ratios[order].astype(np.float32),
                           largest=largest[order].astype(np.float32), scales_deg=scales,
                           fov_range_deg=rng, n_bins=params.n_bins,
                           key=_database_key(cat, rng, params))


_LOADED: dict[str, PatternDatabase] = {}


def load_database(fov_range_deg=DEFAULT_FOV_RANGE_DEG, catalog: StarCatalog | None = None, *,
                  params: DatabaseParams = DatabaseParams(),
                  progress: Callable[[str], None] | None = _progress_to_stderr) -> PatternDatabase:
    """The pattern database for a catalogue and FOV range: from memory, from the disk cache, or
    built (with progress) and cached. A changed catalogue, range, parameters or DB_VERSION gives a
    new key, so a stale file is never read."""
    rng = _check_fov_range(fov_range_deg)
    cat = load_catalog() if catalog is None else catalog
    key = _database_key(cat, rng, params)
    if key in _LOADED:
        return _LOADED[key]
    path = cache_dir() / f"platesolve-{key}.npz"
    with cache_lock(path):  # another process building the same database: wait for it, then read it
        if path.exists():
            db = PatternDatabase.load(path)
        else:
            db = build_database(rng, cat, params=params, progress=progress)
            db.save(path)
    _LOADED[key] = db
    return db


# ------------------------------------------------------------------------------------------------
# solution
# ------------------------------------------------------------------------------------------------
@dataclass
class PlateSolution:
    """Result of :func:`plate_solve` (angles in degrees, residuals in arcseconds, ICRS).

    ok: solved; reason: why not (empty when ok). ra_deg, dec_deg: image centre (boresight);
    roll_deg: position angle of the image's up (-v) direction, north through east; fov_deg:
    horizontal field of view; focal_length_px, k1: fitted pinhole; rotation: ICRS -> optical
    (3x3). matches: dicts u, v (px), hip, ra_deg, dec_deg (star at the epoch), residual_arcsec.
    rmse_arcsec: rms of the residuals; p_false: chance-match probability (module docstring);
    n_centroids: centroids used; epoch_jyear: epoch of the star positions (Julian year, TT);
    solve_time_s: wall-clock time of search, verification and refinement (the database load and
    the centroid extraction are not included).
    """

    ok: bool
    reason: str = ""
    ra_deg: float = math.nan
    dec_deg: float = math.nan
    roll_deg: float = math.nan
    fov_deg: float = math.nan
    focal_length_px: float = math.nan
    k1: float = 0.0
    rotation: np.ndarray | None = None
    matches: list = field(default_factory=list)
    rmse_arcsec: float = math.nan
    p_false: float = 1.0
    n_centroids: int = 0
    epoch_jyear: float = 1991.25
    solve_time_s: float = 0.0

    def to_dict(self) -> dict:
        """JSON-ready dict (NaN becomes None)."""
        def clean(x):
            return None if isinstance(x, float) and not math.isfinite(x) else x
        d = {k: clean(getattr(self, k)) for k in ("ok", "ra_deg", "dec_deg", "roll_deg", "fov_deg",
                                                  "rmse_arcsec", "p_false", "focal_length_px", "k1",
                                                  "n_centroids", "epoch_jyear", "solve_time_s")}
        d["matches"] = [{k: clean(v) for k, v in m.items()} for m in self.matches]
        d["rotation_icrs_to_optical"] = None if self.rotation is None else np.asarray(self.rotation).tolist()
        if not self.ok:
            d["reason"] = self.reason
        return d

    def to_json(self) -> str:
        """The solution as one line of JSON (fields of :meth:`to_dict`)."""
        return json.dumps(self.to_dict())


# ------------------------------------------------------------------------------------------------
# solving
# ------------------------------------------------------------------------------------------------
@dataclass
class _Frame:
    """Centroids of one frame: u, v (px, brightest first) and the frame size."""

    u: np.ndarray
    v: np.ndarray
    width: int
    height: int


def _check_frame(frame) -> tuple[int, int]:
    """(width, height) of a 2-D numeric frame, or PlateSolveError."""
    a = np.asarray(frame)
    if a.ndim != 2 or a.shape[0] < 16 or a.shape[1] < 16:
        raise PlateSolveError(f"frame must be a 2-D image of at least 16x16 pixels, got shape {a.shape}",
                              field="frame")
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise PlateSolveError(f"frame must be numeric, got dtype {a.dtype}", field="frame")
    return int(a.shape[1]), int(a.shape[0])


def _as_centroids(centroids, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """u, v arrays (brightest first) from an object with u, v[, flux] or an (N, 2|3) array."""
    if hasattr(centroids, "u") and hasattr(centroids, "v"):
        u, v = np.asarray(centroids.u, float), np.asarray(centroids.v, float)
        flux = np.asarray(centroids.flux, float) if hasattr(centroids, "flux") else None
    else:
        a = np.asarray(centroids, float)
        if a.ndim != 2 or a.shape[1] not in (2, 3):
            raise PlateSolveError(f"centroids must be an (N, 2) or (N, 3) array of u, v[, flux], got "
                                  f"shape {a.shape}", field="centroids")
        u, v = a[:, 0], a[:, 1]
        flux = a[:, 2] if a.shape[1] == 3 else None
    if u.shape != v.shape or u.ndim != 1:
        raise PlateSolveError("centroids u and v must be 1-D arrays of one length", field="centroids")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
        raise PlateSolveError("centroids hold NaN or infinite positions", field="centroids")
    if flux is not None:
        order = np.argsort(-flux, kind="stable")
        u, v = u[order], v[order]
    inside = (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    return u[inside], v[inside]


def _trial_focals(fov_range_deg, width: int) -> np.ndarray:
    """Trial focal lengths (px) from the widest to the narrowest field, ratio TRIAL_STEP apart."""
    f_lo = 0.5 * width / math.tan(math.radians(fov_range_deg[1]) / 2)
    f_hi = 0.5 * width / math.tan(math.radians(fov_range_deg[0]) / 2)
    n = max(1, math.ceil(math.log(f_hi / f_lo) / math.log(TRIAL_STEP)))
    return f_lo * (f_hi / f_lo) ** ((np.arange(n) + 0.5) / n) if n > 1 else np.array([math.sqrt(f_lo * f_hi)])


def _breadth_first_combos(n: int) -> np.ndarray:
    """All 4-combinations of range(n), grouped by their largest member (brightest first)."""
    return np.array(sorted(itertools.combinations(range(n), 4), key=lambda c: (c[3], c)), dtype=np.int64)


def _lookup(db: PatternDatabase, ratios: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(query, pattern) index pairs whose five ratios agree within ``tol``."""
    nb = db.n_bins
    lo = np.clip(np.floor((ratios - tol) * nb), 0, nb - 1).astype(np.int64)
    hi = np.clip(np.floor((ratios + tol) * nb), 0, nb - 1).astype(np.int64)
    corners = (np.arange(32)[:, None] >> np.arange(5)[None, :]) & 1  # (32, 5)
    bins = np.where(corners[None, :, :] == 1, hi[:, None, :], lo[:, None, :])  # (Q, 32, 5)
    keys = np.where(_duplicate_corner(corners, lo, hi), -1, _bin_key(bins, nb))
    start = np.searchsorted(db.keys, keys, "left")
    stop = np.searchsorted(db.keys, keys, "right")
    count = np.where(keys >= 0, stop - start, 0).ravel()
    q = np.repeat(np.repeat(np.arange(len(ratios)), 32), count)
    offs = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    p = np.repeat(start.ravel(), count) + offs
    good = np.all(np.abs(db.ratios[p] - ratios[q]) <= tol, axis=1)
    return q[good], p[good]


def _duplicate_corner(corners: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(Q, 32) True where a corner repeats another one's key.

    Where lo == hi in a dimension, the corners that differ only there give the same key; only the
    corner with a 0 bit in every such dimension is kept.
    """
    same = lo == hi  # (Q, 5)
    return np.any(same[:, None, :] & (corners[None, :, :] == 1), axis=2)


def _match(u_img, v_img, u_cat, v_cat, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one nearest matches within ``radius`` px: (image rows, catalogue rows, distances)."""
    if u_cat.size == 0 or u_img.size == 0:
        e = np.zeros(0, int)
        return e, e, np.zeros(0)
    d, j = cKDTree(np.column_stack([u_cat, v_cat])).query(np.column_stack([u_img, v_img]),
                                                         distance_upper_bound=radius)
    i = np.nonzero(np.isfinite(d))[0]
    j, d = j[i], d[i]
    order = np.argsort(d, kind="stable")
    _, first = np.unique(j[order], return_index=True)
    keep = order[first]
    return i[keep], j[keep], d[keep]


@dataclass
class _Candidate:
    """An attitude hypothesis: rotation (ICRS -> optical), focal length, image rows of the pattern."""

    rotation: np.ndarray
    f_px: float
    image_rows: np.ndarray


class _Solver:
    """State of one solve: database, star positions at the epoch, centroids, settings."""

    def __init__(self, db: PatternDatabase, frame: _Frame, years: float, fov_range_deg,
                 match_threshold: float, fit_k1: bool):
        self.db, self.frame, self.fov_range = db, frame, fov_range_deg
        self.threshold, self.fit_k1 = match_threshold, fit_k1
        self.years = years
        self.pm_margin = abs(years) * float(np.max(np.hypot(db.pmra, db.pmdec), initial=0.0)) / _MAS_PER_RAD
        w, h = frame.width, frame.height
        self.half_diag = 0.5 * math.hypot(w, h)
        self.p_false = 1.0

    def stars_at_epoch(self, rows: np.ndarray) -> np.ndarray:
        """ICRS unit vectors of star-table rows carried to the epoch of the frame."""
        db = self.db
        return propagate(db.vectors[rows], db.pmra[rows], db.pmdec[rows], self.years)

    # -- stage 2: candidates ------------------------------------------------------------------
    def candidates(self, combos: np.ndarray, f_trial: float) -> list[_Candidate]:
        """Candidates from the image 4-combinations ``combos`` at one trial focal length."""
        fr, db = self.frame, self.db
        rays = pixel_rays(fr.u, fr.v, f_trial, fr.width, fr.height)
        ratios, largest = edge_ratios(rays[combos])
        usable = largest <= db.max_scale_rad * 1.02
        qi = np.nonzero(usable)[0]
        q, p = _lookup(db, ratios[qi], RATIO_TOL)
        if q.size == 0:
            return []
        q = qi[q]
        f_new = f_trial * largest[q] / db.largest[p]
        fov = np.degrees(2 * np.arctan(0.5 * fr.width / f_new))
        ok = (fov >= self.fov_range[0] * 0.98) & (fov <= self.fov_range[1] * 1.02)
        q, p, f_new = q[ok], p[ok], f_new[ok]
        order = np.lexsort((p, q))
        return self._fit_patterns(combos[q[order]], db.stars[p[order]], f_new[order])

    def _fit_patterns(self, img_rows: np.ndarray, cat_rows: np.ndarray, f_px: np.ndarray) -> list[_Candidate]:
        """Correspondence (best of 24 permutations), Wahba rotation and the 1 % fit test."""
        if len(img_rows) == 0:
            return []
        fr = self.frame
        out = []
        for _ in range(2):  # refine f from the largest edge once with the new rays
            img = np.stack([pixel_rays(fr.u[r], fr.v[r], f, fr.width, fr.height)
                            for r, f in zip(img_rows, f_px)])
            _, l_img = edge_ratios(img)
            cat = self.db.vectors[cat_rows]
            _, l_cat = edge_ratios(cat)
            f_px = f_px * l_img / l_cat
        e_img = _separation(img[:, _EDGES[:, 0]], img[:, _EDGES[:, 1]])  # (C, 6)
        pa, pb = _PERMS[:, _EDGES[:, 0]], _PERMS[:, _EDGES[:, 1]]  # (24, 6)
        e_cat = _separation(cat[:, pa], cat[:, pb])  # (C, 24, 6)
        best = np.argmin(np.sum((e_cat - e_img[:, None, :]) ** 2, axis=2), axis=1)
        cat_perm = np.take_along_axis(cat, _PERMS[best][:, :, None], axis=1)
        rot = solve_svd_batch(img, cat_perm)
        fit = np.max(_separation(np.einsum("cij,cnj->cni", rot, cat_perm), img), axis=1)
        good = fit <= FIT_TOL * l_cat
        for c in np.nonzero(good)[0]:
            out.append(_Candidate(rotation=rot[c], f_px=float(f_px[c]), image_rows=img_rows[c]))
        return out

    # -- stage 3: verification ----------------------------------------------------------------
    def _in_frame(self, rotation, f_px, k1=0.0):
        """Rows, u, v of catalogue stars that project inside the frame (brightest first)."""
        fr = self.frame
        radius = math.atan(self.half_diag / f_px) * 1.05 + 0.002
        near = self.db.tree().query_ball_point(rotation[2], _chord(radius + self.pm_margin))
        rows = np.array(sorted(near), dtype=np.int64)
        if rows.size == 0:
            return rows, np.zeros(0), np.zeros(0)
        u, v, front = project(rotation, self.stars_at_epoch(rows), f_px, fr.width, fr.height, k1)
        inside = front & (u >= -0.5) & (u <= fr.width - 0.5) & (v >= -0.5) & (v <= fr.height - 0.5)
        return rows[inside], u[inside], v[inside]

    def verify(self, cand: _Candidate) -> tuple[bool, float]:
        """(accepted, p_false) of a candidate with the binomial chance-match model."""
        fr = self.frame
        rows, u, v = self._in_frame(cand.rotation, cand.f_px)
        n_img = fr.u.size
        n_cat = min(rows.size, max(2 * n_img, 20))
        radius = 0.01 * fr.width
        others = np.setdiff1d(np.arange(n_img), cand.image_rows)
        i, _, _ = _match(fr.u[others], fr.v[others], u[:n_cat], v[:n_cat], radius)
        p_false = false_match_probability(others.size, i.size, n_cat, radius, fr.width, fr.height,
                                          self.db.n_patterns)
        return p_false < self.threshold, p_false

    # -- stage 4: refinement ------------------------------------------------------------------
    def refine(self, cand: _Candidate):
        """Least-squares attitude, f (and k1) on all matches; returns (R, f, k1, img rows, cat rows)."""
        fr = self.frame
        rot, f_px, k1 = cand.rotation, cand.f_px, 0.0
        radius = 0.01 * fr.width
        for it in range(4):
            rows, u, v = self._unblended(*self._in_frame(rot, f_px, k1))
            i, j, _ = _match(fr.u, fr.v, u, v, radius)
            if i.size < 4:
                break
            rot, f_px, k1, res = self._fit(rot, f_px, k1, self.stars_at_epoch(rows[j]), fr.u[i], fr.v[i],
                                           fit_k1=self.fit_k1 and i.size >= 8)
            rms = float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))
            radius = max(2.0, 4.0 * rms)
        rows, u, v = self._unblended(*self._in_frame(rot, f_px, k1))
        i, j, _ = _match(fr.u, fr.v, u, v, radius)
        return rot, f_px, k1, i, rows[j]

    def _unblended(self, rows, u, v):
        """Drop catalogue stars with a neighbour within BLEND_PX that is less than BLEND_MAG
        fainter: its light would pull the centroid (or take the identification)."""
        if rows.size < 2:
            return rows, u, v
        pairs = cKDTree(np.column_stack([u, v])).query_pairs(BLEND_PX, output_type="ndarray")
        mag = self.db.mag[rows]
        blended = np.zeros(rows.size, bool)
        for a, b in ((pairs[:, 0], pairs[:, 1]), (pairs[:, 1], pairs[:, 0])):
            blended[a[mag[b] < mag[a] + BLEND_MAG]] = True
        keep = ~blended
        return rows[keep], u[keep], v[keep]

    def _fit(self, rot0, f0, k10, stars, u, v, fit_k1: bool):
        """Robust (soft-L1, 1 px) fit of a small rotation, log f and k1 to pixel positions."""
        fr = self.frame

        def model(x):
            rot = Rotation.from_rotvec(x[:3]).as_matrix() @ rot0
            k1 = x[4] if fit_k1 else k10
            pu, pv, _ = project(rot, stars, f0 * math.exp(x[3]), fr.width, fr.height, k1)
            return np.concatenate([pu - u, pv - v])

        x0 = np.zeros(5 if fit_k1 else 4)
        if fit_k1:
            x0[4] = k10
        sol = least_squares(model, x0, loss="soft_l1", f_scale=1.0, x_scale="jac")
        x = sol.x
        rot = Rotation.from_rotvec(x[:3]).as_matrix() @ rot0
        res = model(x).reshape(2, -1).T
        return rot, f0 * math.exp(x[3]), (float(x[4]) if fit_k1 else k10), res


def _solution(solver: _Solver, rot, f_px, k1, img_rows, cat_rows, years, t0) -> PlateSolution:
    """PlateSolution from a refined attitude and the final matches."""
    fr, db = solver.frame, solver.db
    rays = pixel_rays(fr.u[img_rows], fr.v[img_rows], f_px, fr.width, fr.height, k1)
    stars = solver.stars_at_epoch(cat_rows)
    res = _separation(rays, stars @ rot.T) * _ARCSEC_PER_RAD
    matches = []
    for n, (i, j) in enumerate(zip(img_rows, cat_rows)):
        ra, dec = radec_deg_of(stars[n])
        matches.append({"u": float(fr.u[i]), "v": float(fr.v[i]), "hip": int(db.hip[j]),
                        "ra_deg": ra, "dec_deg": dec, "residual_arcsec": float(res[n])})
    ra, dec = radec_deg_of(rot[2])
    return PlateSolution(ok=True, ra_deg=ra, dec_deg=dec, roll_deg=roll_deg_of(rot),
                         fov_deg=float(np.degrees(2 * math.atan(0.5 * fr.width / f_px))),
                         focal_length_px=float(f_px), k1=float(k1), rotation=rot, matches=matches,
                         rmse_arcsec=float(np.sqrt(np.mean(res ** 2))) if res.size else math.nan,
                         p_false=solver.p_false, n_centroids=int(fr.u.size),
                         epoch_jyear=1991.25 + years, solve_time_s=time.perf_counter() - t0)


def plate_solve(frame: np.ndarray, fov_range_deg=DEFAULT_FOV_RANGE_DEG, utc: str | None = None, *,
                catalog: StarCatalog | None = None, centroids=None, fit_k1: bool = False,
                pattern_stars: int = 16, max_stars: int = 100, match_threshold: float = 1e-5,
                database: PatternDatabase | None = None) -> PlateSolution:
    """Lost-in-space plate solution of one frame (module docstring for method and conventions).

    frame: 2-D image (rows, columns), any numeric dtype; only its size is used when ``centroids``
    is given. fov_range_deg: (min, max) horizontal field of view, degrees. utc: ISO 8601 UTC of the
    exposure (``...Z``); stars are carried by proper motion from J1991.25 to it (None: J1991.25).
    catalog: a :class:`hil.catalog.StarCatalog` (default Hipparcos-2). centroids: an object with
    arrays ``u``, ``v`` (and ``flux``) like :func:`hil.centroid.extract_centroids` returns, or an
    (N, 2) / (N, 3) array of u, v[, flux] in docs/conventions.md pixels; default: extracted from the
    frame with :func:`hil.centroid.extract_centroids` (``max_stars`` brightest). fit_k1: also fit
    the radial distortion k1. pattern_stars: brightest centroids that form patterns.
    match_threshold: largest accepted p_false. database: a prebuilt :class:`PatternDatabase`
    (default :func:`load_database` for ``fov_range_deg`` and ``catalog``).

    Returns a :class:`PlateSolution`; ``ok`` False with a ``reason`` when no pattern verifies.
    Raises PlateSolveError (a ValueError) for bad input.
    """
    width, height = _check_frame(frame)
    rng = _check_fov_range(fov_range_deg)
    years = 0.0 if utc is None else epoch_years(utc)
    if not (0.0 < match_threshold < 1.0):
        raise PlateSolveError(f"must be in (0, 1), got {match_threshold}", field="match_threshold")
    if pattern_stars < 4 or max_stars < 4:
        raise PlateSolveError(f"pattern_stars and max_stars must be >= 4, got {pattern_stars}, {max_stars}")
    db = database if database is not None else load_database(rng, catalog)
    if centroids is None:
        from hil.centroid import extract_centroids

        centroids = extract_centroids(frame, max_stars=max_stars)
        if getattr(centroids, "status", "ok") != "ok":
            return PlateSolution(ok=False, reason=f"centroid extraction: {centroids.status}")
    t0 = time.perf_counter()
    u, v = _as_centroids(centroids, width, height)
    fr = _Frame(u[:max_stars], v[:max_stars], width, height)
    if fr.u.size < 4:
        return PlateSolution(ok=False, reason=f"only {fr.u.size} stars in the frame, 4 are needed",
                             n_centroids=int(fr.u.size))
    solver = _Solver(db, fr, years, rng, match_threshold, fit_k1)
    combos = _breadth_first_combos(min(pattern_stars, fr.u.size))
    focals = _trial_focals(rng, width)
    best_p = 1.0
    for last in np.unique(combos[:, 3]):
        group = combos[combos[:, 3] == last]
        for f_trial in focals:
            for cand in solver.candidates(group, f_trial):
                accepted, p_false = solver.verify(cand)
                best_p = min(best_p, p_false)
                if accepted:
                    solver.p_false = p_false
                    rot, f_px, k1, i, j = solver.refine(cand)
                    return _solution(solver, rot, f_px, k1, i, j, years, t0)
    return PlateSolution(ok=False, reason=f"no pattern of the {combos[:, 3].max() + 1} brightest stars "
                         f"verified (best p_false {best_p:.2g} >= {match_threshold:g})",
                         p_false=best_p, n_centroids=int(fr.u.size),
                         epoch_jyear=1991.25 + years, solve_time_s=time.perf_counter() - t0)

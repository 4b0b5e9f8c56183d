"""The rotation-invariant pair index used by lost-in-space star identification.

Every pair of catalogue stars brighter than ``mag_limit`` whose separation is at most
``max_sep_rad`` (the field diagonal) is stored once, sorted by separation, so the catalogue pairs
that match an observed intra-camera pair are one ``searchsorted`` away. The paper (section 1.3.1,
step 3) only says "a star identification algorithm"; this is the classic angular-distance
pair method, with the verification done by :mod:`hil.identify`.

Positions are ICRS unit vectors carried from the catalogue epoch J1991.25 to ``epoch_jyear`` by
linear proper motion (no aberration, no parallax). Apparent places differ from these by annual
aberration (<= 20.5", a smooth field whose differential part over a separation ``d`` is at most
about 1.0e-4 d) and by the proper motion accumulated between ``epoch_jyear`` and the exposure,
which the caller's lookup tolerance must cover (:data:`ABERRATION_SLOPE`).

The index is cached on disk as ``.npz`` in :func:`hil.catalog.cache_dir`, keyed by a hash of the
catalogue's content and key, the magnitude limit, the maximum separation, the epoch and
:data:`INDEX_VERSION`; a changed key builds a new file. Building takes well under a second for
Hp <= 7.5 (about 23 000 stars, 0.77 million pairs); loading about 0.05 s.
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from scipy.spatial import cKDTree

from hil.catalog import HIP_EPOCH_JD, StarCatalog, cache_dir, cache_lock, save_npz_atomic
from hil.units import MAS as _MAS

log = logging.getLogger(__name__)

#: Bump when the stored arrays or their meaning change (invalidates every cached index).
INDEX_VERSION = "2"
#: Differential annual + diurnal aberration between two stars ``d`` radians apart is at most
#: (v_orbit + v_rot) / c * d = (29.8 + 0.46) km/s / c * d = 1.01e-4 d (radians); rounded up.
ABERRATION_SLOPE = 1.05e-4
#: Default epoch of the index positions (Julian year, TT); proper motion is applied up to it.
DEFAULT_EPOCH_JYEAR = 2026.0
_JYEAR_J1991_25 = 2000.0 + (HIP_EPOCH_JD - 2451545.0) / 365.25

ProgressFn = Callable[[str, float], None]


class StarIndexError(ValueError):
    """Bad arguments for building or loading a star index."""


@dataclass
class StarIndex:
    """Catalogue star pairs sorted by separation, plus the stars themselves.

    rows: (N,) catalogue row numbers of the index stars (rows of the catalogue it was built from);
    vectors: (N,3) ICRS unit vectors at ``epoch_jyear``; mags: (N,) Hp; hip: (N,) HIP numbers;
    pair_sep: (M,) separations in radians, ascending; pair_i, pair_j: (M,) positions (into the
    N index stars, not catalogue rows) of the two stars of each pair, pair_i < pair_j.
    n_catalog: number of rows of the source catalogue.
    """

    key: str
    mag_limit: float
    max_sep_rad: float
    epoch_jyear: float
    n_catalog: int
    rows: np.ndarray
    vectors: np.ndarray
    mags: np.ndarray
    hip: np.ndarray
    pair_sep: np.ndarray
    pair_i: np.ndarray
    pair_j: np.ndarray
    _tree: Optional[cKDTree] = field(default=None, repr=False, compare=False)
    _cells: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_stars(self) -> int:
        return int(self.rows.size)

    @property
    def n_pairs(self) -> int:
        return int(self.pair_sep.size)

    @property
    def tree(self) -> cKDTree:
        """k-d tree on :attr:`vectors` (built on first use, not stored on disk)."""
        if self._tree is None:
            self._tree = cKDTree(self.vectors)
        return self._tree

    def maybe_near(self, x: np.ndarray, chord: float) -> np.ndarray:
        """(M,) False where no index star lies within ``chord`` (straight-line distance between
        unit vectors) of the directions ``x`` (M,3) in the index frame, for certain; True where
        one may. Space is cut into cubes of side >= chord, so a star within ``chord`` of a
        direction lies in the direction's cube or one of its 26 neighbours. The cubes next to a
        star are marked in a table of 2^25 one-bit flags (4 MB) addressed by the cube's number
        modulo 2^25 (made once per cube size; two cubes may share a flag, which only lets a few
        more directions through: at the lost-in-space screening's cube size ~1.8 % of the flags
        are set, so ~2 % of random directions are queried); a direction whose cube's flag is clear
        has no star near it. A k-d tree query of the others alone gives what a query of all would."""
        side = _CELL_BASE * 2.0 ** max(0, math.ceil(math.log2(max(chord * 1.01 / _CELL_BASE, 1.0))))
        bits = self._cells.get(side)
        if bits is None:
            ijk = _cell_index(self.vectors, side)
            near = _cell_key((ijk[:, None, :] + _NEIGHBOURS_27[None]).reshape(-1, 3), side) & _CELL_MASK
            bits = self._cells[side] = np.zeros(_CELL_BITS // 8, np.uint8)
            for b in range(8):  # one bit at a time: repeated bytes in one assignment all set it
                sel = near[(near & 7) == b] >> 3
                bits[sel] |= np.uint8(1 << b)
        key = _cell_key(_cell_index(np.asarray(x, float).reshape(-1, 3), side), side) & _CELL_MASK
        return ((bits[key >> 3] >> (key & 7).astype(np.uint8)) & 1).astype(bool)

    def pairs_between(self, lo_rad: float, hi_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(pair_i, pair_j) of the pairs whose index separation lies in [lo_rad, hi_rad]."""
        a = int(np.searchsorted(self.pair_sep, lo_rad, side="left"))
        b = int(np.searchsorted(self.pair_sep, hi_rad, side="right"))
        return self.pair_i[a:b], self.pair_j[a:b]

    def ref_for_index(self, ref_vectors: np.ndarray) -> np.ndarray:
        """The (N,3) rows of ``ref_vectors`` that belong to the index stars.

        ``ref_vectors`` is given either for every row of the source catalogue (``n_catalog``
        rows) or for the index stars only (``n_stars`` rows, in index order).
        """
        ref = np.asarray(ref_vectors, dtype=float)
        if ref.ndim != 2 or ref.shape[1] != 3:
            raise StarIndexError(f"ref_vectors must be (N,3), got shape {ref.shape}")
        if ref.shape[0] == self.n_catalog:
            if self.n_catalog == self.n_stars and bool(np.all(self.rows == np.arange(self.n_stars))):
                return ref
            return ref[self.rows]
        if ref.shape[0] == self.n_stars:
            return ref
        raise StarIndexError(
            f"ref_vectors has {ref.shape[0]} rows; the index expects {self.n_catalog} (its catalogue) "
            f"or {self.n_stars} (its stars)")


# ---------------------------------------------------------------------------------------- build
_CELL_BASE = 1e-4
"""Smallest cube side (unit-vector units, ~21") of :meth:`StarIndex.maybe_near`; sides double."""
_CELL_BITS = 1 << 25
_CELL_MASK = _CELL_BITS - 1
_NEIGHBOURS_27 = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)])


def _cell_index(v: np.ndarray, side: float) -> np.ndarray:
    """(N,3) integer cube coordinates (from 1) of points v (N,3) inside [-1, 1]^3."""
    return np.floor((v + 1.0) / side).astype(np.int64) + 1


def _cell_key(ijk: np.ndarray, side: float) -> np.ndarray:
    """One int64 per cube (N,) from its coordinates (N,3) (0 .. 2 / side + 2 on each axis)."""
    m = int(2.0 / side) + 4
    return (ijk[:, 0] * m + ijk[:, 1]) * m + ijk[:, 2]


def _check_build_args(catalog: StarCatalog, mag_limit: float, max_sep_rad: float) -> None:
    if not isinstance(catalog, StarCatalog):
        raise StarIndexError(f"catalog must be a StarCatalog, got {type(catalog).__name__}")
    if not np.isfinite(mag_limit):
        raise StarIndexError(f"mag_limit must be finite, got {mag_limit}")
    if not (0.0 < max_sep_rad < np.radians(30.0)):
        raise StarIndexError(f"max_sep_rad must be in (0, 30 deg), got {np.degrees(max_sep_rad)} deg")


def epoch_vectors(catalog: StarCatalog, epoch_jyear: float) -> np.ndarray:
    """ICRS unit vectors (N,3) carried from J1991.25 to ``epoch_jyear`` by linear proper motion.

    u(t) = unit(u0 + dt (mu_alpha* e_alpha + mu_delta e_delta)), dt in Julian years; the
    second-order terms (radial velocity, perspective) are below 0.01" over decades for these stars.
    """
    u0 = catalog.unit_vectors()
    sa, ca = np.sin(catalog.ra), np.cos(catalog.ra)
    sd, cd = np.sin(catalog.dec), np.cos(catalog.dec)
    e_ra = np.column_stack([-sa, ca, np.zeros_like(sa)])
    e_dec = np.column_stack([-sd * ca, -sd * sa, cd])
    dt = float(epoch_jyear) - _JYEAR_J1991_25
    pm = np.nan_to_num(catalog.pmra)[:, None] * e_ra + np.nan_to_num(catalog.pmdec)[:, None] * e_dec
    u = u0 + dt * _MAS * pm
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _report(progress: Optional[ProgressFn], stage: str, fraction: float) -> None:
    log.info("star index: %s (%.0f %%)", stage, 100.0 * fraction)
    if progress is not None:
        progress(stage, fraction)


def index_max_sep_rad(cameras) -> float:
    """Largest pair separation (radians) an index for these cameras must store: the widest field
    diagonal (each camera's ``half_diagonal_rad``, twice) + 2 %. Pairs from two cameras are
    not in the index (their angle is the head's geometry), so one field diagonal is enough."""
    return max(c.half_diagonal_rad for c in cameras) * 2.0 * 1.02


def build_index(catalog: StarCatalog, mag_limit: float, max_sep_rad: float, *,
                epoch_jyear: float = DEFAULT_EPOCH_JYEAR, progress: Optional[ProgressFn] = None) -> StarIndex:
    """Build the pair index of ``catalog`` stars with Hp <= ``mag_limit`` (no disk cache).

    max_sep_rad: largest pair separation stored (radians; use the field diagonal).
    progress: optional ``progress(stage, fraction)`` callback; stages are also logged at INFO.
    """
    _check_build_args(catalog, mag_limit, max_sep_rad)
    _report(progress, "selecting stars", 0.0)
    rows = np.nonzero(np.asarray(catalog.mag) <= mag_limit)[0]
    rows = rows[np.argsort(catalog.mag[rows], kind="stable")]
    if rows.size < 2:
        raise StarIndexError(f"fewer than 2 catalogue stars are brighter than Hp {mag_limit}")
    vec = epoch_vectors(catalog.select(rows), epoch_jyear)
    _report(progress, f"finding pairs among {rows.size} stars", 0.2)
    tree = cKDTree(vec)
    chord = 2.0 * np.sin(0.5 * max_sep_rad)
    pairs = tree.query_pairs(chord, output_type="ndarray")
    _report(progress, f"sorting {len(pairs)} pairs", 0.7)
    pi, pj = pairs[:, 0], pairs[:, 1]
    d = vec[pi] - vec[pj]
    s = vec[pi] + vec[pj]
    sep = 2.0 * np.arctan2(np.linalg.norm(d, axis=1), np.linalg.norm(s, axis=1))
    order = np.argsort(sep, kind="stable")
    lo, hi = np.minimum(pi, pj)[order], np.maximum(pi, pj)[order]
    index = StarIndex(
        key=index_key(catalog, mag_limit, max_sep_rad, epoch_jyear), mag_limit=float(mag_limit),
        max_sep_rad=float(max_sep_rad), epoch_jyear=float(epoch_jyear), n_catalog=len(catalog),
        rows=rows.astype(np.int64), vectors=vec, mags=np.asarray(catalog.mag[rows], dtype=float),
        hip=np.asarray(catalog.hip[rows], dtype=np.int64), pair_sep=sep[order],
        pair_i=lo.astype(np.int32), pair_j=hi.astype(np.int32), _tree=tree)
    _report(progress, "done", 1.0)
    return index


# ---------------------------------------------------------------------------------------- cache
def index_key(catalog: StarCatalog, mag_limit: float, max_sep_rad: float, epoch_jyear: float) -> str:
    """Cache key: catalogue key and content, limits, epoch and :data:`INDEX_VERSION`."""
    h = hashlib.sha256()
    h.update(f"{catalog.key}|{len(catalog)}|{mag_limit:.4f}|{max_sep_rad:.9f}|{epoch_jyear:.3f}|"
             f"{INDEX_VERSION}".encode())
    for name in ("hip", "ra", "dec", "pmra", "pmdec", "mag"):
        h.update(np.ascontiguousarray(getattr(catalog, name)).tobytes())
    return h.hexdigest()[:16]


_ARRAYS = ("rows", "vectors", "mags", "hip", "pair_sep", "pair_i", "pair_j")
_LOADED: dict[str, StarIndex] = {}


def index_path(key: str) -> Path:
    """File of the cached index with ``key``."""
    return cache_dir() / f"starindex-v{INDEX_VERSION}-{key}.npz"


def save_index(index: StarIndex, path: Path) -> Path:
    """Write ``index`` to ``path`` (atomically: :func:`hil.catalog.save_npz_atomic`)."""
    meta = np.array([index.key, repr(index.mag_limit), repr(index.max_sep_rad), repr(index.epoch_jyear),
                     str(index.n_catalog), INDEX_VERSION])
    return save_npz_atomic(path, meta=meta, **{k: getattr(index, k) for k in _ARRAYS})


def read_index(path: Path) -> StarIndex:
    """Read an index written by :func:`save_index`; StarIndexError if it is not one."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = [str(x) for x in z["meta"]]
            arrays = {k: z[k] for k in _ARRAYS}
    except (OSError, KeyError, ValueError) as exc:
        raise StarIndexError(f"{path}: not a star index file ({exc})") from None
    if len(meta) != 6 or meta[5] != INDEX_VERSION:
        raise StarIndexError(f"{path}: index version {meta[-1] if meta else '?'}, expected {INDEX_VERSION}")
    return StarIndex(key=meta[0], mag_limit=float(meta[1]), max_sep_rad=float(meta[2]), epoch_jyear=float(meta[3]),
                     n_catalog=int(meta[4]), **arrays)


def load_index(catalog: StarCatalog, mag_limit: float, max_sep_rad: float, *,
               epoch_jyear: float = DEFAULT_EPOCH_JYEAR, progress: Optional[ProgressFn] = None,
               use_cache: bool = True) -> StarIndex:
    """The pair index of ``catalog`` (see :func:`build_index`), from the disk cache when its key matches.

    A missing, unreadable or stale cache file is rebuilt and rewritten. Also memoised in-process.
    """
    _check_build_args(catalog, mag_limit, max_sep_rad)
    key = index_key(catalog, mag_limit, max_sep_rad, epoch_jyear)
    if use_cache and key in _LOADED:
        return _LOADED[key]
    if not use_cache:
        return build_index(catalog, mag_limit, max_sep_rad, epoch_jyear=epoch_jyear, progress=progress)
    path = index_path(key)
    with cache_lock(path):  # another process building the same index: wait for it, then read it
        if path.exists():
            t0 = time.perf_counter()
            try:
                index = read_index(path)
            except StarIndexError as exc:
                log.warning("star index cache unusable, rebuilding: %s", exc)
            else:
                if index.key == key:
                    log.info("star index loaded from %s in %.3f s", path, time.perf_counter() - t0)
                    _report(progress, "loaded from cache", 1.0)
                    _LOADED[key] = index
                    return index
                log.warning("star index cache %s has key %s, expected %s: rebuilding", path, index.key, key)
        index = build_index(catalog, mag_limit, max_sep_rad, epoch_jyear=epoch_jyear, progress=progress)
        save_index(index, path)
    _LOADED[key] = index
    return index

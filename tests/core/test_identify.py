"""Star identification on synthetic but realistic frames of the nominal three-camera head.

The simulator here is independent of the code under test: reference directions are Hipparcos-2
positions carried to 2026.5 with ``erfa.pmsafe``, given annual aberration (first order, v/c =
1e-4 in a random direction) and turned by a random rotation (the "ITRS"); a random attitude
(uniform on SO(3)) and a random tilt (+-2 deg) place them in the level frame; each camera is
mounted with a random ~2" error (N(0, 2") on A_i, E_i, FixAng_i), every star with Hp <= 7.0 on
its 1024x768 sensor is observed at its projected pixel + N(0, 0.05 px), un-projected through the
*nominal* camera; stars closer than 2 px on the sensor blend into one detection (flux-weighted
centroid, summed flux), 5 % of detections are dropped, 0-2 spurious detections (Hp 4.5-7.3,
uniform: as often bright as faint) are added per frame, and magnitudes get N(0, 0.3 mag) noise.
The index is built from the ICRS catalogue at J2026.0 (Hp <= 7.5).

A frame is a success when the identification is accepted, its rotation is within 1 arcmin of the
truth and every returned match is the right catalogue star; it is false when it is accepted and
either fails. Rates use enough trials for their binomial confidence to mean something (stated at
each test). ``python tests/core/test_identify.py [n_lis] [n_track]`` runs the longer benchmark.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from dataclasses import dataclass, field

import erfa
import numpy as np
import pytest

from hil import frames as fr
from hil.catalog import load_catalog
from hil.device import nominal_device
from hil import starindex
from hil.identify import ARCSEC, DEG, IdentifyError, identify_lost_in_space, identify_tracking
from hil.wahba import svd_rotation, triad_pair
from hil.starindex import StarIndexError, build_index, index_path, load_index, read_index

MAG_OBS = 7.0          # limiting magnitude of the observed stars (the issue's)
MAG_INDEX = 7.5        # index depth: observed magnitudes are noisy
MAX_SEP = 5.7 * DEG    # the field diagonal is 5.62 deg
DEVICE = nominal_device()


# ============================================================================== simulator
def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3): a normalised 4-D Gaussian is a uniform unit quaternion."""
    q = rng.normal(size=4)
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def small_rotation(rng: np.random.Generator, angle_rad: float) -> np.ndarray:
    """A rotation by exactly ``angle_rad`` about a random axis."""
    axis = rng.normal(size=3)
    return fr.small_rotation(axis / np.linalg.norm(axis) * angle_rad)


def apparent_like(cat, rng: np.random.Generator) -> np.ndarray:
    """Reference directions (N,3): space motion to 2026.5 (erfa.pmsafe), first-order annual
    aberration with v/c = 1e-4 (20.6") in a random direction, and a random frame rotation."""
    pmr = cat.pmra / np.cos(cat.dec) * (math.pi / 180 / 3600e3)      # d(RA)/dt, rad/yr
    pmd = cat.pmdec * (math.pi / 180 / 3600e3)
    with warnings.catch_warnings():         # "distance overridden" for parallaxes <= 0: harmless
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        ra, dec, *_ = erfa.pmsafe(cat.ra, cat.dec, pmr, pmd, cat.plx * 1e-3, np.zeros(len(cat)),
                                  2448349.0625, 0.0, 2461223.0, 0.0)   # J1991.25 -> 2026.5 (TT JD)
    u = np.column_stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
    beta = rng.normal(size=3)
    beta *= 1e-4 / np.linalg.norm(beta)
    u = u + beta
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u @ random_rotation(rng).T


@dataclass
class Frame:
    """One simulated sample: per camera level-frame unit vectors ``obs``, noisy magnitudes
    ``mags``, true catalogue rows ``truth`` (-1 for a spurious detection; the brightest member
    of a blend), the boresights in the level frame, and ``alias``: for a blend's row, every
    member's row (matching any member of a blend is right)."""

    obs: list
    mags: list
    truth: list
    bores: np.ndarray
    alias: dict = field(default_factory=dict)


def blend(u, v, m, rows, blend_px):
    """Merge detections closer than ``blend_px`` (a centroider cannot split them): flux-weighted
    position, summed flux, the brightest member's row; returns (u, v, m, rows, alias)."""
    n = rows.size
    group = np.arange(n)
    close_any = np.hypot(u[:, None] - u[None, :], v[:, None] - v[None, :]) < blend_px
    if np.count_nonzero(close_any) == n:          # only the diagonal: nothing to merge
        return u, v, m, rows, {}
    for i in range(n):
        close = np.nonzero(np.hypot(u - u[i], v - v[i]) < blend_px)[0]
        group[close] = min(group[i], int(group[close].min()))
    alias = {}
    out = []
    for g in np.unique(group):
        ks = np.nonzero(group == g)[0]
        f = 10.0 ** (-0.4 * m[ks])
        top = ks[np.argmax(f)]
        out.append((np.sum(f * u[ks]) / f.sum(), np.sum(f * v[ks]) / f.sum(), -2.5 * np.log10(f.sum()), rows[top]))
        if ks.size > 1:
            alias[int(rows[top])] = {int(r) for r in rows[ks]}
    uu, vv, mm, rr = (np.array([o[j] for o in out]) for j in range(4))
    return uu, vv, mm, rr.astype(int), alias


_BRIGHT: dict = {}


def _bright_stars(ref, cat_mag):
    """Rows and reference directions of the stars bright enough to be observed (cached)."""
    key = (id(ref), id(cat_mag))
    if key not in _BRIGHT:
        rows = np.nonzero(cat_mag <= MAG_OBS)[0]
        _BRIGHT[key] = (rows, ref[rows], ref, cat_mag)     # keeps the arrays alive with their ids
    return _BRIGHT[key][:2]


def simulate_frame(rng, r_true, ref, cat_mag, *, mount_arcsec=2.0, centroid_px=0.05, drop=0.05,
                   spurious_max=2, mag_sigma=0.3, tilt_deg=2.0, blend_px=2.0) -> Frame:
    """One sample of the three cameras (see the module docstring for the error model); stars
    closer than ``blend_px`` on the sensor are one detection (:func:`blend`)."""
    rho, tau = np.radians(rng.uniform(-tilt_deg, tilt_deg, 2))
    r_b_a = fr.body_to_level(rho, tau)
    bright, ref_bright = _bright_stars(ref, cat_mag)
    r_ref_body = r_b_a.T @ r_true                      # reference -> body: v_B = R_B^a^T R v_ref
    bores_ref = np.array([cam.boresight_body for cam in DEVICE.cameras]) @ r_ref_body
    dots = ref_bright @ bores_ref.T                    # preselection near each field, only to save time
    frame = Frame([], [], [], np.zeros((len(DEVICE.cameras), 3)))
    for c, cam in enumerate(DEVICE.cameras):
        d = rng.normal(0.0, mount_arcsec / 3600.0, 3)
        true_cam = cam.with_(azimuth_deg=cam.azimuth_deg + d[0], elevation_deg=cam.elevation_deg + d[1],
                             roll_deg=cam.roll_deg + d[2])
        near = np.nonzero(dots[:, c] > math.cos(cam.half_diagonal_rad + 0.1 * DEG))[0]
        u, v, front = true_cam.project_body(ref_bright[near] @ r_ref_body.T)
        inside = front & true_cam.in_image(u, v)
        rows = bright[near][inside]
        u, v, m, rows, alias = blend(u[inside], v[inside], cat_mag[rows], rows, blend_px)
        frame.alias.update(alias)
        u = u + rng.normal(0.0, centroid_px, rows.size)
        v = v + rng.normal(0.0, centroid_px, rows.size)
        m = m + rng.normal(0.0, mag_sigma, rows.size)
        keep = rng.random(rows.size) >= drop
        rows, u, v, m = rows[keep], u[keep], v[keep], m[keep]
        n_sp = int(rng.integers(0, spurious_max + 1))
        rows = np.concatenate([rows, np.full(n_sp, -1)])
        u = np.concatenate([u, rng.uniform(0, cam.width - 1, n_sp)])
        v = np.concatenate([v, rng.uniform(0, cam.height - 1, n_sp)])
        m = np.concatenate([m, rng.uniform(4.5, 7.3, n_sp)])
        order = rng.permutation(rows.size)
        b = cam.unproject_body(u[order], v[order]) @ r_b_a.T if rows.size else np.zeros((0, 3))
        frame.obs.append(b)
        frame.mags.append(m[order])
        frame.truth.append(rows[order])
        frame.bores[c] = r_b_a @ cam.boresight_body
    return frame


def verdict(res, r_true, frame: Frame) -> str:
    """'ok' (correct), 'false' (accepted but R off by > 1 arcmin or any wrong match) or 'fail'."""
    if not res.ok:
        return "fail"
    if fr.rotation_angle(res.R, r_true) > 60 * ARCSEC:
        return "false"
    for c, o, row in res.matches:
        t = int(frame.truth[c][o])
        if row != t and row not in frame.alias.get(t, ()):
            return "false"
    return "ok"


@pytest.fixture(scope="module")
def sky():
    """Catalogue (Hp <= 7.5), its index and one set of apparent-like reference directions."""
    cat = load_catalog().brighter_than(MAG_INDEX)
    index = load_index(cat, MAG_INDEX, MAX_SEP)
    ref = apparent_like(cat, np.random.default_rng(7))
    return cat, index, ref


RADIUS = np.array([c.half_diagonal_rad for c in DEVICE.cameras])


def run_lost_in_space(sky, n, seed, thin_to=None, **frame_kw):
    """n random sky pointings (thinned to ``thin_to`` real stars per camera if given); returns
    verdict counts, CPU times (s) and, per failure, (real stars per camera, reason, p_false)."""
    cat, index, ref = sky
    rng = np.random.default_rng(seed)
    out = {"ok": 0, "false": 0, "fail": 0}
    times, failed = [], []
    while len(times) < n:
        r_true = random_rotation(rng)
        frame = simulate_frame(rng, r_true, ref, cat.mag, **frame_kw)
        if thin_to is not None:
            frame = thin(rng, frame, thin_to)
            if frame is None:
                continue
        t = time.process_time()
        res = identify_lost_in_space(frame.obs, frame.bores, RADIUS, ref, index, mag_by_camera=frame.mags)
        times.append(time.process_time() - t)
        v = verdict(res, r_true, frame)
        out[v] += 1
        if v != "ok":
            failed.append(([int(np.sum(t >= 0)) for t in frame.truth], res.reason, res.p_false))
    return out, np.array(times), failed


def thin(rng, frame: Frame, counts) -> Frame | None:
    """Keep exactly counts[j] real detections (no spurious ones) in camera perm[j] for a random
    permutation of the cameras; None when the frame has too few."""
    perm = rng.permutation(len(frame.obs))
    n_cam = len(frame.obs)
    out = Frame([None] * n_cam, [None] * n_cam, [None] * n_cam, frame.bores, frame.alias)
    for c, n in zip(perm, counts):
        real = np.nonzero(frame.truth[c] >= 0)[0]
        if real.size < n:
            return None
        ks = rng.choice(real, size=n, replace=False) if n else np.zeros(0, dtype=int)
        out.obs[c], out.mags[c], out.truth[c] = frame.obs[c][ks].reshape(-1, 3), frame.mags[c][ks], frame.truth[c][ks]
    return out


def run_tracking(sky, n, seed, n_stars, prior_err_rad, use_mags=True):
    """n frames thinned to ``n_stars`` (2 or 3) stars in different cameras, prior rotation off by a
    uniform random angle in [0, prior_err_rad] (given as a 3-sigma bound: sigma = prior_err_rad / 3)."""
    cat, _, ref = sky
    rng = np.random.default_rng(seed)
    out = {"ok": 0, "false": 0, "fail": 0}
    times = []
    done = 0
    while done < n:
        r_true = random_rotation(rng)
        frame = thin(rng, simulate_frame(rng, r_true, ref, cat.mag), (1,) * n_stars + (0,) * (3 - n_stars))
        if frame is None:
            continue
        done += 1
        r0 = small_rotation(rng, rng.uniform(0.0, prior_err_rad)) @ r_true
        t = time.process_time()
        res = identify_tracking(frame.obs, ref, r0, prior_err_rad / 3.0,
                                mag_by_camera=frame.mags if use_mags else None, ref_mags=cat.mag if use_mags else None)
        times.append(time.process_time() - t)
        out[verdict(res, r_true, frame)] += 1
    return out, np.array(times)


# ============================================================================== the index
def test_index_holds_exactly_the_brute_force_pairs(sky):
    """Every pair of index stars within MAX_SEP, and no other: brute force (dot products) for 300
    random stars against all 23 270; separations are the exact angles, sorted ascending."""
    _, index, _ = sky
    rng = np.random.default_rng(3)
    pick = rng.choice(index.n_stars, 300, replace=False)
    dots = index.vectors[pick] @ index.vectors.T
    brute = set()
    for a, row in zip(pick, dots):
        for b in np.nonzero(row >= math.cos(MAX_SEP))[0]:
            if b != a:
                brute.add((min(int(a), int(b)), max(int(a), int(b))))
    chosen = np.isin(index.pair_i, pick) | np.isin(index.pair_j, pick)
    stored = set(zip(index.pair_i[chosen].tolist(), index.pair_j[chosen].tolist()))
    assert stored == brute
    assert np.all(np.diff(index.pair_sep) >= 0.0)
    exact = fr.angle_between(index.vectors[index.pair_i[:5000]], index.vectors[index.pair_j[:5000]])
    assert np.max(np.abs(exact - index.pair_sep[:5000])) < 1e-12          # rad, float64 rounding
    assert np.all(index.mags <= MAG_INDEX) and index.n_stars == np.count_nonzero(sky[0].mag <= MAG_INDEX)


def test_index_cube_screen_never_misses_a_star(sky):
    """StarIndex.maybe_near flags every direction that has an index star within the chord
    (no false negatives, the property the k-d tree pre-screen relies on) for chords from 5" to
    2 deg, on 4000 random directions and 4000 within 1.5 chords of a star, cube corners included;
    and it lets through few empty directions at the lost-in-space gate size (~260") and at the
    screening's (~60")."""
    _, index, _ = sky
    rng = np.random.default_rng(17)
    for arcsec in (5.0, 60.0, 260.0, 900.0, 7200.0):
        chord = 2.0 * math.sin(0.5 * arcsec * ARCSEC)
        x = rng.normal(size=(8000, 3))
        x[4000:] = index.vectors[rng.integers(0, index.n_stars, 4000)] + rng.normal(scale=chord, size=(4000, 3))
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        d, _ = index.tree.query(x, k=1, distance_upper_bound=chord)
        near = np.isfinite(d)
        maybe = index.maybe_near(x, chord)
        assert not np.any(near & ~maybe), arcsec
        if arcsec == 260.0:
            assert np.mean(maybe[:4000]) < 0.3
        if arcsec == 60.0:
            # the screening's own size (cubes of 82"): the 27 cubes next to each of the 23 000
            # stars set ~630 000 / 2^25 = 1.9 % of the flags, and a random direction passes when
            # its cube's flag is set: ~2 %, not the 14 % a table of 2^22 flags let through
            assert np.mean(maybe[:4000]) < 0.05
            assert near[4000:].sum() > 1000  # the planted ones do test the screen


def test_index_positions_follow_erfa_space_motion(sky):
    """The index's linear proper motion to J2026.0 agrees with erfa.pmsafe (rigorous space
    motion, zero radial velocity). The neglected second-order term is (mu t)^2 / 2: for the
    fastest Hp <= 7.5 star (~5"/yr, 35 yr: 0.05 deg) that is 0.07"; so the bound is 0.1" (and
    0.01" for 99 % of the stars, mu < 0.5"/yr)."""
    cat, index, _ = sky
    pmr = cat.pmra / np.cos(cat.dec) * (math.pi / 180 / 3600e3)
    pmd = cat.pmdec * (math.pi / 180 / 3600e3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        ra, dec, *_ = erfa.pmsafe(cat.ra, cat.dec, pmr, pmd, cat.plx * 1e-3, np.zeros(len(cat)),
                                  2448349.0625, 0.0, 2451545.0 + 26.0 * 365.25, 0.0)
    u = np.column_stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
    err = fr.angle_between(index.vectors, u[index.rows]) / ARCSEC
    assert err.max() < 0.1
    assert np.percentile(err, 99) < 0.01


def test_index_cache_build_load_and_rebuild(tmp_path, monkeypatch, caplog):
    """Built once (progress reported) and later read from the file, not rebuilt; identical
    arrays after a round trip, a new key for a new magnitude limit, and a corrupt file rebuilt
    rather than trusted. (The build and load times: benchmarks/core_speed.py.)"""
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(starindex, "_LOADED", {})
    cat = load_catalog().brighter_than(MAG_INDEX)
    stages = []
    built = load_index(cat, MAG_INDEX, MAX_SEP, progress=lambda stage, frac: stages.append((stage, frac)))
    path = index_path(built.key)
    assert path.exists()
    assert stages[0][1] == 0.0 and stages[-1] == ("done", 1.0) and len(stages) >= 4
    monkeypatch.setattr(starindex, "_LOADED", {})
    stages.clear()
    loaded = load_index(cat, MAG_INDEX, MAX_SEP, progress=lambda stage, frac: stages.append((stage, frac)))
    assert stages == [("loaded from cache", 1.0)]  # read from the file, not built again
    for name in ("rows", "vectors", "mags", "hip", "pair_sep", "pair_i", "pair_j"):
        assert np.array_equal(getattr(built, name), getattr(loaded, name)), name
    assert (loaded.mag_limit, loaded.max_sep_rad, loaded.n_catalog) == (built.mag_limit, built.max_sep_rad, len(cat))
    other = load_index(cat, 6.0, MAX_SEP)
    assert other.key != built.key and index_path(other.key) != path and np.all(other.mags <= 6.0)
    path.write_bytes(b"not an npz file")
    with pytest.raises(StarIndexError):
        read_index(path)
    monkeypatch.setattr(starindex, "_LOADED", {})
    with caplog.at_level("WARNING", logger="hil.starindex"):
        again = load_index(cat, MAG_INDEX, MAX_SEP)
    assert "rebuilding" in caplog.text and np.array_equal(again.pair_i, built.pair_i)
    assert read_index(path).key == built.key


def test_index_rejects_bad_arguments():
    cat = load_catalog().brighter_than(6.0)
    with pytest.raises(StarIndexError, match="max_sep_rad"):
        build_index(cat, 6.0, 0.0)
    with pytest.raises(StarIndexError, match="fewer than 2"):
        build_index(cat, -5.0, MAX_SEP)
    with pytest.raises(StarIndexError, match="StarCatalog"):
        build_index(np.zeros((3, 3)), 6.0, MAX_SEP)


# ============================================================================== geometry
def test_triad_and_svd_rotation_recover_exact_rotations():
    """Noise-free: both give the rotation to float64 rounding (1e-12 rad)."""
    rng = np.random.default_rng(4)
    r = random_rotation(rng)
    ref = rng.normal(size=(40, 3))
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    obs = ref @ r.T
    rot = triad_pair(obs[0], obs[1], ref[0:20:2], ref[1:20:2])
    assert fr.rotation_angle(rot[0], r) < 1e-12
    assert fr.rotation_angle(svd_rotation(obs, ref), r) < 1e-12


# ============================================================================== lost in space
def test_lost_in_space_success_and_false_rates(sky):
    """2000 random pointings (uniform on SO(3)) at Hp <= 7.0 with dropouts, spurious detections
    and magnitude noise. The issue asks >= 99.5 % success and <= 0.1 % false: with n = 2000,
    at most 10 failures and 2 false. Measured 99.7 % in 4000 (failures: frames with at most 4
    stars in all, or all stars in one camera) and 0 false; 0 false in 2000 bounds the false rate below 0.15 % (95 %, rule of three),
    and 4 failures bound the failure rate below 0.51 % (Clopper-Pearson 95 %). (The CPU time
    target, <= 20 ms median, is measured in benchmarks/core_speed.py.)"""
    counts, times, failed = run_lost_in_space(sky, 2000, seed=1)
    print(f"lost-in-space: {counts}, median {1e3 * np.median(times):.2f} ms, "
          f"p95 {1e3 * np.percentile(times, 95):.2f} ms", failed)
    assert counts["fail"] + counts["false"] <= 10
    assert counts["false"] <= 2


def test_lost_in_space_without_triangles(sky):
    """Frames thinned to 2 + 1 + 1 and 2 + 2 + 0 real stars (no camera has a triangle), the
    hardest case that can be solved: the cross-camera verification must carry it and never
    return a false solution. Measured on 600 frames each: 92 % and 95 % success, 0 false. 200
    frames each here: asserted >= 85 % (3 binomial sigma below 92 % is 86 %) and 0 false (only
    solutions with p_false <= 1e-3 are accepted, so 200 frames expect < 0.2 false)."""
    for pattern in ((2, 1, 1), (2, 2, 0)):
        counts, _, _ = run_lost_in_space(sky, 200, seed=3, thin_to=pattern)
        assert counts["false"] == 0, (pattern, counts)
        assert counts["ok"] >= 0.85 * 200, (pattern, counts)


def test_lost_in_space_attitude_accuracy_and_p_false(sky):
    """On 100 ordinary frames: the returned R is within a few arcsec of the truth (mount errors
    of 2" per axis per camera dominate: their mean over three cameras is ~1.2" per axis, so the
    rotation angle's median is ~2"), residuals are within the gate (4.8 sigma = 12") and the
    accepted p_false is far below 1e-3 when many stars match."""
    cat, index, ref = sky
    rng = np.random.default_rng(9)
    errs, p = [], []
    for _ in range(100):
        r_true = random_rotation(rng)
        frame = simulate_frame(rng, r_true, ref, cat.mag)
        res = identify_lost_in_space(frame.obs, frame.bores, RADIUS, ref, index, mag_by_camera=frame.mags)
        if res.ok and res.n_matched >= 8:
            errs.append(fr.rotation_angle(res.R, r_true) / ARCSEC)
            p.append(res.p_false)
            assert np.max(res.residuals_rad) / ARCSEC < 12.5
            assert res.sigma_rad < 5 * ARCSEC
    assert len(errs) > 80
    assert np.median(errs) < 3.0 and np.max(errs) < 10.0
    assert np.max(p) < 1e-9


def test_lost_in_space_refuses_an_unidentifiable_frame(sky):
    """Random directions that are not stars (a cloud of hot pixels) are never identified."""
    cat, index, ref = sky
    rng = np.random.default_rng(5)
    for _ in range(30):
        frame = simulate_frame(rng, random_rotation(rng), ref, cat.mag, drop=1.0, spurious_max=6)
        res = identify_lost_in_space(frame.obs, frame.bores, RADIUS, ref, index, mag_by_camera=frame.mags)
        assert not res.ok and res.reason


# ============================================================================== tracking
def test_tracking_three_stars_prior_half_degree(sky):
    """Three stars, one per camera, prior off by up to 0.5 deg: the issue asks >= 99.9 %
    success. 800 frames: at most 1 failure (measured 0 in 2000), no false. (The CPU time target,
    <= 3 ms median, is measured in benchmarks/core_speed.py.)"""
    counts, times = run_tracking(sky, 800, seed=2, n_stars=3, prior_err_rad=0.5 * DEG)
    print("tracking 3 stars, 0.5 deg:", counts, f"median {1e3 * np.median(times):.2f} ms")
    assert counts["ok"] >= 799 and counts["false"] == 0


def test_tracking_two_stars(sky):
    """Exactly two stars in two different cameras, 800 frames each with a good prior (<= 0.05
    deg off) and a rough one (<= 0.5 deg). Measured (2000 frames): 99.90 % and 99.75 % success,
    0 false; a failure is a frame where a catalogue neighbour of one star gives an equally good
    second solution, which p_false reports and the call refuses. Asserted: at most 4 and 7
    failures in 800 (the expected 0.8 and 2.0 plus 3 binomial sigma), at most 1 false. (The
    CPU time target, <= 3 ms median, is measured in benchmarks/core_speed.py.)"""
    for err, max_fail in ((0.05 * DEG, 4), (0.5 * DEG, 7)):
        counts, times = run_tracking(sky, 800, seed=4, n_stars=2, prior_err_rad=err)
        print(f"tracking 2 stars, {np.degrees(err)} deg:", counts, f"median {1e3 * np.median(times):.2f} ms")
        assert counts["fail"] + counts["false"] <= max_fail, counts
        assert counts["false"] <= 1, counts


def test_tracking_refuses_a_wrong_prior(sky):
    """A prior 3 deg off with a claimed 1-sigma of 0.02 deg: the stars are far outside their
    gates (150 sigma), so nothing (and above all nothing wrong) is identified."""
    cat, _, ref = sky
    rng = np.random.default_rng(6)
    for _ in range(50):
        r_true = random_rotation(rng)
        frame = simulate_frame(rng, r_true, ref, cat.mag)
        r0 = small_rotation(rng, 3.0 * DEG) @ r_true
        res = identify_tracking(frame.obs, ref, r0, 0.02 * DEG, mag_by_camera=frame.mags, ref_mags=cat.mag)
        assert verdict(res, r_true, frame) != "false"


def test_tracking_with_a_last_fix_and_no_magnitudes(sky):
    """The last fix as prior (10" off, sigma 30"), no magnitudes at all: every real star is
    identified (dropouts aside) and R is the truth within the mount-error level."""
    cat, _, ref = sky
    rng = np.random.default_rng(8)
    for _ in range(50):
        r_true = random_rotation(rng)
        frame = simulate_frame(rng, r_true, ref, cat.mag)
        r0 = small_rotation(rng, 10 * ARCSEC) @ r_true
        res = identify_tracking(frame.obs, ref, r0, 30 * ARCSEC)
        assert verdict(res, r_true, frame) == "ok", res.reason
        # every real detection is matched, except perhaps blends (their centroid is off the star)
        n_real = sum(int(np.sum(t >= 0)) for t in frame.truth)
        n_blend = sum(int(np.sum([int(x) in frame.alias for x in t])) for t in frame.truth)
        assert n_real - n_blend <= res.n_matched <= n_real
        assert fr.rotation_angle(res.R, r_true) < 10 * ARCSEC


def test_tracking_is_not_led_by_an_outlier(sky):
    """One star 30" off its place (a centroid pulled by a hot pixel: seen in a twin session), well
    inside the prior's gate (last fix 10" off, sigma 36"), and the brightest of the camera with
    fewest stars, so that the first anchor pairs hold it. An anchor on it grows a consistent set
    of one camera's stars and it (the roll about that camera is free), which leaves the other
    cameras outside its gate; the consensus must still explain every other star (the outlier
    itself may be matched to its star when the fit can absorb it: the solver's robust fit then
    weighs it). Measured in 753 frames (seeds 10-13): all identified, every other star matched;
    the code before the consensus rule got 172 of them wrong. Here ~187 frames: at most 3
    refusals (0 in 753 bounds the rate below 0.4 %, 95 %: an expected < 0.75 here, which 4 or
    more exceed with probability < 0.7 %, Poisson) and none wrong."""
    cat, _, ref = sky
    rng = np.random.default_rng(10)
    frames = refused = 0
    for _ in range(200):
        r_true = random_rotation(rng)
        frame = simulate_frame(rng, r_true, ref, cat.mag, spurious_max=0, drop=0.0)
        counts = [len(o) for o in frame.obs]
        if min(counts) < 1 or sum(counts) < 6:
            continue
        frames += 1
        c = int(np.argmin(counts))
        k = int(np.argmin(frame.mags[c]))
        b = frame.obs[c][k]
        e = fr.unit(np.cross(b, [0.0, 0.0, 1.0]))
        turn = rng.uniform(0.0, 2.0 * math.pi)
        obs = [o.copy() for o in frame.obs]
        obs[c][k] = fr.unit(b + 30.0 * ARCSEC * (math.cos(turn) * e + math.sin(turn) * np.cross(b, e)))
        r0 = small_rotation(rng, 10 * ARCSEC) @ r_true
        res = identify_tracking(obs, ref, r0, 36 * ARCSEC, mag_by_camera=frame.mags, ref_mags=cat.mag)
        if not res.ok:
            refused += 1
            continue
        n_blend = sum(int(np.sum([int(x) in frame.alias for x in t])) for t in frame.truth)
        assert verdict(res, r_true, frame) == "ok"
        assert res.n_matched >= sum(counts) - 1 - n_blend, (counts, res.n_matched)
        assert fr.rotation_angle(res.R, r_true) < 10 * ARCSEC
    assert frames > 150 and refused <= 3, (frames, refused)


# ============================================================================== bad input
def test_bad_input_is_refused_with_a_clear_message(sky):
    cat, index, ref = sky
    rng = np.random.default_rng(10)
    r_true = random_rotation(rng)
    f = simulate_frame(rng, r_true, ref, cat.mag)
    with pytest.raises(IdentifyError, match="list with one"):
        identify_lost_in_space(np.zeros((3, 3)), f.bores, RADIUS, ref, index)
    with pytest.raises(IdentifyError, match=r"\(n,3\)"):
        identify_lost_in_space([np.zeros((2, 2))] + f.obs[1:], f.bores, RADIUS, ref, index)
    with pytest.raises(IdentifyError, match="unit vectors"):
        identify_lost_in_space([2.0 * f.obs[0]] + f.obs[1:], f.bores, RADIUS, ref, index)
    with pytest.raises(IdentifyError, match="level frame"):
        identify_lost_in_space(f.obs, -f.bores, RADIUS, ref, index)
    with pytest.raises(IdentifyError, match="rows"):
        identify_lost_in_space(f.obs, f.bores, RADIUS, ref[:100], index)
    with pytest.raises(IdentifyError, match="StarIndex"):
        identify_lost_in_space(f.obs, f.bores, RADIUS, ref, None)
    with pytest.raises(IdentifyError, match="mag_by_camera"):
        identify_lost_in_space(f.obs, f.bores, RADIUS, ref, index, mag_by_camera=[np.zeros(1)] * 3)
    with pytest.raises(IdentifyError, match="rotation"):
        identify_tracking(f.obs, ref, 2.0 * r_true, 0.01)
    with pytest.raises(IdentifyError, match="prior_sigma_rad"):
        identify_tracking(f.obs, ref, r_true, -1.0)
    with pytest.raises(IdentifyError, match="ref_mags"):
        identify_tracking(f.obs, ref, r_true, 0.01, ref_mags=np.zeros(5))
    few = identify_tracking([f.obs[0][:1], np.zeros((0, 3)), np.zeros((0, 3))], ref, r_true, 0.01)
    assert not few.ok and "at least 2" in few.reason


if __name__ == "__main__":
    n_lis = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    n_trk = int(sys.argv[2]) if len(sys.argv) > 2 else 5000
    cat = load_catalog().brighter_than(MAG_INDEX)
    t = time.perf_counter()
    build_index(cat, MAG_INDEX, MAX_SEP)
    print(f"index build {time.perf_counter() - t:.3f} s")
    t = time.perf_counter()
    index = load_index(cat, MAG_INDEX, MAX_SEP)
    print(f"index load (cache or memo) {time.perf_counter() - t:.3f} s; {index.n_stars} stars, {index.n_pairs} pairs")
    skyt = (cat, index, apparent_like(cat, np.random.default_rng(7)))
    counts, times, failed = run_lost_in_space(skyt, n_lis, 1)
    print("lost-in-space", counts, f"median {1e3 * np.median(times):.2f} ms, p95 {1e3 * np.percentile(times, 95):.2f} ms,"
          f" max {1e3 * times.max():.1f} ms")
    for f in failed[:40]:
        print("   ", f)
    for n_st, err in ((2, 0.05 * DEG), (2, 0.5 * DEG), (3, 0.5 * DEG), (2, 1.0 * DEG)):
        counts, times = run_tracking(skyt, n_trk, 2, n_st, err)
        print(f"tracking {n_st} stars, prior <= {np.degrees(err):.2f} deg", counts,
              f"median {1e3 * np.median(times):.2f} ms, p95 {1e3 * np.percentile(times, 95):.2f} ms")

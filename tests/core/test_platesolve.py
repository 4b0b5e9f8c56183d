"""Tests of hil.platesolve: lost-in-space plate solving of single frames of unknown field of view.

References
----------
* tests/data/platesolve_reference.json: the eight real ESA tetra3 frames (tests/shared_data.py,
  image credit ESA/Gustav Pettersson CC BY-SA 3.0 IGO) solved by two established solvers run in
  their own scratch venvs: tetra3rs 0.14.0 (Rust, its own centroider, Gaia DR3 catalogue) and
  cedar-solve 0.5.1 (fork of ESA tetra3, its own centroider, database built from our Hipparcos-2
  file). The file holds the exact scripts and versions.
* Synthetic fields: Hipparcos stars projected through an attitude built here from (ra, dec,
  roll) by the definition in the module docstring, independently of hil.platesolve's own code.
* erfa.pmsafe for proper motion, math.comb for the binomial tail.

Pixel scale of the test camera: 11.42 deg / 1024 px = 40.2 "/px; its lever arm to the frame edge
is 512 px = 20600 ". Tolerances below are derived from these numbers where not stated.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import erfa
import numpy as np
import pytest
import tifffile

from hil import platesolve as ps
from hil.catalog import load_catalog

from shared_data import TETRA3_DIR as DATA, TETRA3_MISSING  # noqa: E402
REF = json.loads((Path(__file__).parents[1] / "data" / "platesolve_reference.json").read_text())
UTC = REF["utc"]
FRAMES = sorted(REF["frames"])
FOV_RANGE = (9.0, 14.0)  # an "unknown" field: the true 11.42 deg is nowhere near either end
W, H = 1024, 768

#: Acceptance (issue): centre within 20" of an established solver; half a pixel of this camera.
CENTRE_TOL_ARCSEC = 20.0
#: Roll: 20" at the frame edge (512 px lever arm = 20600") is 20 / 20600 rad = 0.056 deg.
ROLL_TOL_DEG = 0.05
#: Acceptance: field of view within 0.05 deg of the other frames and of the true value.
FOV_TOL_DEG = 0.05


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------
def _frame(name: str) -> np.ndarray:
    path = DATA / name
    if not path.exists():
        pytest.skip(f"test frame {path.name}: {TETRA3_MISSING}")
    return tifffile.imread(path)


def _sep_arcsec(ra1, dec1, ra2, dec2) -> float:
    """Great-circle separation (arcsec) of two ICRS directions given in degrees (erfa.seps)."""
    return math.degrees(erfa.seps(*np.radians([ra1, dec1, ra2, dec2]))) * 3600.0


def _angle_diff_deg(a, b) -> float:
    """|a - b| wrapped into [0, 180] degrees."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def simple_centroids(frame, k_sigma: float = 5.0, max_stars: int = 100) -> np.ndarray:
    """A deliberately simple detector, independent of hil.centroid: (N, 3) u, v, flux.

    Background: 8x-downsampled median, upsampled; noise from the MAD; threshold the 1 px Gaussian
    smoothed residual at k_sigma / 2 x noise (smoothing with sigma 1 px lowers white noise by
    1 / (2 sqrt(pi)) = 0.28); flux-weighted centre of each 8-connected blob of >= 3 pixels.
    Integer pixel indices are pixel centres, as in docs/conventions.md.
    """
    a = np.asarray(frame, np.float32)
    small = cv2.resize(a, None, fx=1 / 8, fy=1 / 8, interpolation=cv2.INTER_AREA)
    bg = cv2.resize(cv2.medianBlur(small, 5), (a.shape[1], a.shape[0]), interpolation=cv2.INTER_LINEAR)
    d = a - bg
    noise = 1.4826 * np.median(np.abs(d - np.median(d)))
    mask = (cv2.GaussianBlur(d, (5, 5), 1.0) > 0.5 * k_sigma * noise).astype(np.uint8)
    n, lab = cv2.connectedComponents(mask, connectivity=8)
    w, lab = np.clip(d, 0, None).ravel(), lab.ravel()
    rows, cols = np.divmod(np.arange(lab.size), a.shape[1])
    s = np.bincount(lab, w, n)
    su, sv = np.bincount(lab, w * cols, n), np.bincount(lab, w * rows, n)
    ok = (np.arange(n) > 0) & (np.bincount(lab, None, n) >= 3) & (s > 0)
    order = np.argsort(-s[ok])[:max_stars]
    return np.column_stack([su[ok] / s[ok], sv[ok] / s[ok], s[ok]])[order]


def attitude(ra_deg: float, dec_deg: float, roll_deg: float) -> np.ndarray:
    """ICRS -> optical rotation from the definition: boresight at (ra, dec), image up (-y) at
    position angle roll from north towards east; x = y cross z (right-handed)."""
    a, d, r = np.radians([ra_deg, dec_deg, roll_deg])
    z = np.array([math.cos(d) * math.cos(a), math.cos(d) * math.sin(a), math.sin(d)])
    north = np.array([-math.sin(d) * math.cos(a), -math.sin(d) * math.sin(a), math.cos(d)])
    east = np.array([-math.sin(a), math.cos(a), 0.0])
    y = -(math.cos(r) * north + math.sin(r) * east)
    return np.array([np.cross(y, z), y, z])


def synthetic_centroids(rot, fov_deg, k1=0.0, mag_limit=8.0, noise_px=0.05, n_spurious=5, seed=1,
                        width=W, height=H) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) u, v, flux of Hipparcos stars (J1991.25) through a pinhole + k1, and their HIP.

    Fluxes 10^(-0.4 (Hp + N(0, 0.3))) (a camera band is not Hp); ``n_spurious`` random extra
    detections as bright as the median star.
    """
    rng = np.random.default_rng(seed)
    cat = load_catalog()
    sel = cat.mag <= mag_limit
    p = cat.unit_vectors()[sel] @ rot.T
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    front = p[:, 2] > 0.5
    x, y = p[front, 0] / p[front, 2], p[front, 1] / p[front, 2]
    s = 1 + k1 * (x * x + y * y)
    u = f * x * s + (width - 1) / 2 + rng.normal(0, noise_px, x.size)
    v = f * y * s + (height - 1) / 2 + rng.normal(0, noise_px, x.size)
    inside = (u > 2) & (u < width - 3) & (v > 2) & (v < height - 3)
    mag = cat.mag[sel][front][inside]
    flux = 10 ** (-0.4 * (mag + rng.normal(0, 0.3, mag.size)))
    spur = np.column_stack([rng.uniform(0, width - 1, n_spurious), rng.uniform(0, height - 1, n_spurious),
                            np.full(n_spurious, np.median(flux))])
    stars = np.column_stack([u[inside], v[inside], flux])
    return np.vstack([stars, spur]), cat.hip[sel][front][inside]


@pytest.fixture(scope="module")
def db():
    return ps.load_database(FOV_RANGE)


@pytest.fixture(scope="module")
def solutions(db):
    """Each real frame solved alone through the default path (hil.centroid). How long a solve
    takes is measured in benchmarks/core_speed.py."""
    return {name: ps.plate_solve(_frame(name), FOV_RANGE, UTC) for name in FRAMES}


# ------------------------------------------------------------------------------------------------
# the eight real frames against tetra3rs and cedar-solve
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", FRAMES)
def test_real_frame_centre_roll_fov_match_established_solvers(solutions, name):
    sol = solutions[name]
    ref = REF["frames"][name]
    t3, ce = ref["tetra3rs"], ref["cedar_solve"]
    assert sol.ok, sol.reason
    # Both references agree with each other to 5"; each must be within the 20" acceptance.
    d_t3 = _sep_arcsec(sol.ra_deg, sol.dec_deg, t3["ra_centre_deg"], t3["dec_centre_deg"])
    d_ce = _sep_arcsec(sol.ra_deg, sol.dec_deg, ce["ra_deg"], ce["dec_deg"])
    print(f"{name}: centre vs tetra3rs {d_t3:.2f}\", vs cedar {d_ce:.2f}\", "
          f"fov {sol.fov_deg:.4f}, {len(sol.matches)} stars, rms {sol.rmse_arcsec:.1f}\"")
    assert d_t3 < CENTRE_TOL_ARCSEC
    assert d_ce < CENTRE_TOL_ARCSEC
    # Roll conventions: tetra3rs gives the position angle of +v, cedar the angle of north
    # anticlockwise from up (see the reference file and the module docstring).
    assert _angle_diff_deg(sol.roll_deg, t3["roll_deg"] + 180.0) < ROLL_TOL_DEG
    assert _angle_diff_deg(sol.roll_deg, 360.0 - ce["roll_deg"]) < ROLL_TOL_DEG
    # Residual rms below half a pixel (20"): refraction across the field is ~10".
    assert sol.rmse_arcsec < 20.0
    # Dozens of stars verify a true solution: p_false is astronomically small.
    assert len(sol.matches) >= 20 and sol.p_false < 1e-20


def test_field_of_view_consistent_and_true(solutions):
    """All eight fields of view within 0.05 deg of each other and of the true one.

    True field of view: the mean of the two established solvers over the eight frames,
    11.424 deg (f = 5118 px = 35.31 mm). The lens's nominal 35 mm with 1024 x 6.9 um gives
    11.528 deg: marked focal lengths are allowed 5 % (ISO 517), and the solved focal length is
    within that of 35 mm.
    """
    fov = np.array([solutions[n].fov_deg for n in FRAMES])
    ref = [REF["frames"][n][s]["fov_deg"] for n in FRAMES for s in ("tetra3rs", "cedar_solve")]
    true_fov = float(np.mean(ref))
    assert fov.max() - fov.min() < FOV_TOL_DEG
    assert np.all(np.abs(fov - true_fov) < FOV_TOL_DEG)
    f_mm = 0.5 * W / math.tan(math.radians(fov.mean()) / 2) * 6.9e-3
    assert abs(f_mm - 35.0) / 35.0 < 0.05
    assert abs(REF["fov_nominal_deg"] - 2 * math.degrees(math.atan(0.5 * 1024 * 6.9e-3 / 35))) < 1e-9


def test_identifications_agree_with_cedar(solutions):
    """The HIP number at each star cedar-solve matched: ours must be the same star.

    Cedar's pixels are pixel-edge based (u = x - 0.5); a star is the same one when the two
    centroiders put it within 1.5 px (their centroids differ by ~0.3 px; ours leaves out blends
    of catalogue stars closer than 3 px, e.g. HIP 95028/95029, 62" apart, which cedar gives as
    95028 where either would do).
    """
    found = agree = total = 0
    for name in FRAMES:
        sol = solutions[name]
        ce = REF["frames"][name]["cedar_solve"]
        ours = np.array([(m["u"], m["v"]) for m in sol.matches])
        hips = np.array([m["hip"] for m in sol.matches])
        for (y, x), hip in zip(ce["matched_centroids_yx"], ce["matched_hip"]):
            total += 1
            d = np.hypot(ours[:, 0] - (x - 0.5), ours[:, 1] - (y - 0.5))
            if d.min() < 1.5:
                found += 1
                agree += int(hips[np.argmin(d)] == hip)
    assert total > 200
    assert found >= 0.9 * total  # ours matches more stars than cedar's 18-51 per frame
    assert agree == found


@pytest.mark.parametrize("name", FRAMES)
def test_real_frame_with_given_centroids(db, name):
    """The centroids= path with an independent simple detector gives the same answer."""
    frame = _frame(name)
    sol = ps.plate_solve(frame, FOV_RANGE, UTC, centroids=simple_centroids(frame))
    t3 = REF["frames"][name]["tetra3rs"]
    assert sol.ok, sol.reason
    assert _sep_arcsec(sol.ra_deg, sol.dec_deg, t3["ra_centre_deg"], t3["dec_centre_deg"]) < CENTRE_TOL_ARCSEC
    assert abs(sol.fov_deg - t3["fov_deg"]) < FOV_TOL_DEG


def test_real_frame_default_fov_range():
    """The default 4-30 deg range (one database for the suite's 4.5 deg cameras and this one)."""
    name = FRAMES[0]
    sol = ps.plate_solve(_frame(name), utc=UTC)
    t3 = REF["frames"][name]["tetra3rs"]
    assert sol.ok, sol.reason
    assert _sep_arcsec(sol.ra_deg, sol.dec_deg, t3["ra_centre_deg"], t3["dec_centre_deg"]) < CENTRE_TOL_ARCSEC
    assert abs(sol.fov_deg - t3["fov_deg"]) < FOV_TOL_DEG


def test_without_utc_stars_stay_at_j1991(solutions):
    """Without utc the stars stay at J1991.25: the centre moves by the field's mean proper motion
    over 28.3 yr, which is tens of mas/yr for bright stars -> 0.1-3"; it must move, and by < 5"."""
    name = FRAMES[0]
    with_pm = solutions[name]
    no_pm = ps.plate_solve(_frame(name), FOV_RANGE)
    d = _sep_arcsec(with_pm.ra_deg, with_pm.dec_deg, no_pm.ra_deg, no_pm.dec_deg)
    assert no_pm.epoch_jyear == 1991.25 and abs(with_pm.epoch_jyear - 2019.574) < 1e-3
    assert 0.05 < d < 5.0


# ------------------------------------------------------------------------------------------------
# synthetic fields: exact geometry and conventions
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("ra, dec, roll, fov", [
    (83.8, -5.4, 30.0, 11.4),     # Orion
    (359.95, 20.0, 200.0, 9.3),   # RA wraps through 0; near the small end of the range
    (10.0, 88.5, 300.0, 13.7),    # near the pole; near the large end of the range
])
def test_synthetic_field_recovers_attitude_and_focal_length(db, ra, dec, roll, fov):
    """0.05 px noise on ~50-150 stars: centre sigma ~ 0.05 px x 40"/px / sqrt(50) = 0.3", so
    2"; roll sigma ~ 0.05 / (sqrt(50) 300 px) rad = 0.0014 deg, so 0.01 deg; fov sigma ~ fov x
    0.05 / (sqrt(50) 300) = 3e-4 deg, so 0.002 deg. The matched HIP numbers must be the stars
    that made the centroids."""
    cents, hips = synthetic_centroids(attitude(ra, dec, roll), fov)
    sol = ps.plate_solve(np.zeros((H, W), np.uint16), FOV_RANGE, centroids=cents)
    assert sol.ok, sol.reason
    assert _sep_arcsec(sol.ra_deg, sol.dec_deg, ra, dec) < 2.0
    assert _angle_diff_deg(sol.roll_deg, roll) < 0.01
    assert abs(sol.fov_deg - fov) < 0.002
    assert sol.rmse_arcsec < 0.05 * 3600 * fov / W * 2  # 2x the 0.05 px noise
    assert {m["hip"] for m in sol.matches} <= set(hips.tolist())
    # the 100 brightest centroids are used (5 of them spurious); blends (< 3 px) are left out
    assert len(sol.matches) >= 0.9 * min(len(hips), 100 - 5)


def test_synthetic_k1_is_estimated(db):
    """k1 = 0.1 moves a corner star by f k1 r^3 = 0.9 px. The fitted k1 has sigma ~ 0.05 px /
    (sqrt(N) f rms(r^3)) ~ 0.003 here, so 0.015; the field of view is unbiased to 0.002 deg."""
    cents, _ = synthetic_centroids(attitude(150.0, 40.0, 75.0), 11.4, k1=0.1, mag_limit=8.5)
    sol = ps.plate_solve(np.zeros((H, W)), FOV_RANGE, centroids=cents, fit_k1=True)
    assert sol.ok, sol.reason
    assert abs(sol.k1 - 0.1) < 0.015
    assert abs(sol.fov_deg - 11.4) < 0.002
    assert _sep_arcsec(sol.ra_deg, sol.dec_deg, 150.0, 40.0) < 2.0


def test_synthetic_suite_camera_4p5_deg():
    """The suite's own camera (1024 x 768, 4.65 um, 60.58 mm: 4.50 deg) with the default range.
    Pixel scale 15.8 "/px: centre tolerance 2" as above (0.05 px noise)."""
    fov = math.degrees(2 * math.atan(0.5 * 1024 * 4.65e-3 / 60.58))
    cents, _ = synthetic_centroids(attitude(266.4, -29.0, 120.0), fov, mag_limit=9.0)
    sol = ps.plate_solve(np.zeros((H, W)), centroids=cents)
    assert sol.ok, sol.reason
    assert _sep_arcsec(sol.ra_deg, sol.dec_deg, 266.4, -29.0) < 2.0
    assert abs(sol.fov_deg - fov) < 0.002


def test_mirrored_field_is_not_solved(db):
    """A mirror image has the same edge ratios but no proper rotation: no solution, and no
    false one (p_false stays above the threshold)."""
    cents, _ = synthetic_centroids(attitude(83.8, -5.4, 30.0), 11.4)
    cents[:, 0] = (W - 1) - cents[:, 0]
    sol = ps.plate_solve(np.zeros((H, W)), FOV_RANGE, centroids=cents)
    assert not sol.ok and sol.p_false >= 1e-5 and "no pattern" in sol.reason


def test_random_centroids_are_not_solved(db):
    rng = np.random.default_rng(7)
    cents = np.column_stack([rng.uniform(0, W - 1, 80), rng.uniform(0, H - 1, 80), rng.uniform(1, 2, 80)])
    sol = ps.plate_solve(np.zeros((H, W)), FOV_RANGE, centroids=cents)
    assert not sol.ok and sol.p_false >= 1e-5
    assert json.loads(sol.to_json())["ok"] is False


def test_wrong_fov_range_finds_nothing():
    """The true 11.42 deg is outside 16-30 deg: the solver must not invent a solution."""
    sol = ps.plate_solve(_frame(FRAMES[0]), (16.0, 30.0), UTC)
    assert not sol.ok and sol.p_false >= 1e-5


# ------------------------------------------------------------------------------------------------
# pieces
# ------------------------------------------------------------------------------------------------
def test_roll_definition_and_radec():
    """North up, east left (roll 0): up = north; the same frame turned so up is east: roll 90."""
    r0 = attitude(120.0, 30.0, 0.0)
    assert abs(ps.roll_deg_of(r0)) < 1e-9 or abs(ps.roll_deg_of(r0) - 360) < 1e-9
    assert abs(ps.roll_deg_of(attitude(120.0, 30.0, 90.0)) - 90.0) < 1e-9
    ra, dec = ps.radec_deg_of(r0[2])
    assert abs(ra - 120.0) < 1e-9 and abs(dec - 30.0) < 1e-9
    # image right (+u, optical x) is west when north is up: x . east = -1
    east = np.array([-math.sin(math.radians(120)), math.cos(math.radians(120)), 0.0])
    assert abs(r0[0] @ east + 1.0) < 1e-12
    assert abs(np.linalg.det(r0) - 1.0) < 1e-12


def test_pixel_rays_invert_project():
    """project(pixel_rays(u, v)) returns the pixels to 1e-9 px (k1 inverted by iteration)."""
    rng = np.random.default_rng(2)
    u, v = rng.uniform(-0.5, W - 0.5, 200), rng.uniform(-0.5, H - 0.5, 200)
    for k1 in (0.0, 0.2, -0.2):
        rays = ps.pixel_rays(u, v, 5000.0, W, H, k1)
        pu, pv, front = ps.project(np.eye(3), rays, 5000.0, W, H, k1)
        assert front.all() and np.max(np.abs(pu - u)) < 1e-9 and np.max(np.abs(pv - v)) < 1e-9
    centre = ps.pixel_rays([(W - 1) / 2], [(H - 1) / 2], 5000.0, W, H)
    assert np.allclose(centre, [[0, 0, 1]], atol=1e-15)


def test_edge_ratios_invariant_to_rotation():
    rng = np.random.default_rng(3)
    v = ps._unit(np.array([0, 0, 1.0]) + rng.normal(0, 0.05, (50, 4, 3)))
    q = attitude(33.0, -12.0, 77.0)
    r1, l1 = ps.edge_ratios(v)
    r2, l2 = ps.edge_ratios(v @ q.T)
    assert np.max(np.abs(r1 - r2)) < 1e-12 and np.max(np.abs(l1 - l2)) < 1e-12
    assert np.all(np.diff(r1, axis=1) >= 0) and np.all(r1 <= 1.0)


def test_proper_motion_matches_erfa_pmsafe():
    """Barnard's star (HIP 87937, 10.3"/yr) to the frames' epoch: linear motion on the tangent
    plane vs ERFA's rigorous space motion (radial velocity 0). The difference is second order,
    ~ (mu t)^2 / 2 x tan(dec) = (1.4e-3)^2 / 2 rad = 0.2" at most; found 0.00x"."""
    cat = load_catalog()
    i = cat.index_of(87937)
    years = ps.epoch_years(UTC)
    assert abs(years - (2019.574 - 1991.25)) < 1e-3
    ours = ps.propagate(cat.unit_vectors()[i:i + 1], cat.pmra[i:i + 1], cat.pmdec[i:i + 1], years)[0]
    mas = 1.0 / ps._MAS_PER_RAD
    ra, dec, *_ = erfa.pmsafe(cat.ra[i], cat.dec[i], cat.pmra[i] / math.cos(cat.dec[i]) * mas,
                              cat.pmdec[i] * mas, cat.plx[i] / 1000.0, 0.0,
                              2448349.0625, 0.0, 2448349.0625 + years * 365.25, 0.0)
    ra_o, dec_o = ps.radec_deg_of(ours)
    moved = _sep_arcsec(math.degrees(cat.ra[i]), math.degrees(cat.dec[i]), ra_o, dec_o)
    assert abs(moved - 10.33 * years) < 1.0  # 10.33"/yr total proper motion
    assert _sep_arcsec(ra_o, dec_o, math.degrees(ra), math.degrees(dec)) < 0.2


def test_false_match_probability_is_the_binomial_tail():
    n, k, n_cat, r = 60, 14, 120, 10.0  # p = 0.048: expected 2.9 chance hits, tail ~ 1e-6
    p = n_cat * math.pi * r * r / (W * H)
    tail = sum(math.comb(n, j) * p ** j * (1 - p) ** (n - j) for j in range(k, n + 1))
    assert 1e-9 < 1000 * tail < 1e-2
    assert abs(ps.false_match_probability(n, k, n_cat, r, W, H, 1000) / (1000 * tail) - 1) < 1e-9
    assert ps.false_match_probability(n, 0, n_cat, r, W, H, 10) == 1.0
    assert ps.false_match_probability(n, 1, n_cat, r, W, H, 10 ** 9) == 1.0  # clipped


def test_database_cache_key_progress_and_reload(monkeypatch, tmp_path):
    """Cached with np.savez under the cache folder, keyed by catalogue, FOV range and
    parameters; a change gives a new file (so it is rebuilt); progress is reported while it is
    built; a second load reads the file (no progress: not rebuilt), a third is the object in
    memory. (Load times are measured in benchmarks/core_speed.py.)"""
    cat = load_catalog()
    small = cat.brighter_than(7.0)
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(ps, "_LOADED", {})
    messages = []
    db1 = ps.load_database((20.0, 30.0), small, progress=messages.append)
    path = ps.database_path((20.0, 30.0), small)
    assert path.parent == tmp_path and path.exists()
    assert len(messages) == len(db1.scales_deg) + 2 and all("deg" in m for m in messages[:-1])
    messages.clear()
    ps._LOADED.clear()
    db2 = ps.load_database((20.0, 30.0), small, progress=messages.append)
    assert not messages  # read from disk, not rebuilt
    assert ps.load_database((20.0, 30.0), small, progress=messages.append) is db2 and not messages
    assert np.array_equal(db1.keys, db2.keys) and np.array_equal(db1.stars, db2.stars)
    assert ps.database_path((20.0, 31.0), small) != path
    assert ps.database_path((20.0, 30.0), cat.brighter_than(7.5)) != path
    assert ps.database_path((20.0, 30.0), small, ps.DatabaseParams(per_field=12)) != path
    with pytest.raises(ps.PlateSolveError, match="n_bins"):  # a +-0.004 window must span <= 2 bins
        ps.build_database((20.0, 30.0), small, params=ps.DatabaseParams(n_bins=200), progress=None)


_ASK_AT_ONCE = """
import hashlib, os, sys, time
from pathlib import Path
from hil import platesolve as ps
from hil.catalog import load_catalog
small = load_catalog().brighter_than(6.0)
folder = Path(sys.argv[1])
(folder / f"ready-{os.getpid()}").touch()
while not (folder / "go").exists():
    time.sleep(0.005)
said = []
db = ps.load_database((20.0, 30.0), small, progress=said.append)
print(len(said), hashlib.sha256(db.stars.tobytes() + db.keys.tobytes() + db.vectors.tobytes()).hexdigest())
"""


def test_processes_asking_at_once_build_the_database_once(tmp_path):
    """Three processes ask for the same pattern database, not yet cached, at the same moment (as
    the workers of a parallel test run do): one builds it under the cache lock, the other two
    wait and read its file (no progress: not built again); all three get the same arrays, the
    catalogue cache they all parsed at once is whole, and no temporary file is left."""
    import os
    import subprocess
    import sys
    import time

    cache = tmp_path / "cache"
    env = dict(os.environ, HIL_CACHE_DIR=str(cache))
    procs = [subprocess.Popen([sys.executable, "-c", _ASK_AT_ONCE, str(tmp_path)], env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(3)]
    try:
        deadline = time.monotonic() + 120.0  # a hang guard: they are ready in a few seconds
        while len(list(tmp_path.glob("ready-*"))) < 3 and time.monotonic() < deadline:
            assert all(p.poll() is None for p in procs), [p.communicate() for p in procs]
            time.sleep(0.01)
        (tmp_path / "go").touch()
        outs = [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert all(p.returncode == 0 for p in procs), [err[-2000:] for _, err in outs]
    said, digests = zip(*(out.split() for out, _ in outs))
    assert sorted(int(n) > 0 for n in said) == [False, False, True]  # built by exactly one
    assert len(set(digests)) == 1
    assert sorted(p.name.split("-")[0] for p in cache.glob("*.npz")) == ["hip2", "platesolve"]
    assert not [p for p in cache.iterdir() if p.name.endswith(".tmp")]
    with np.load(next(cache.glob("hip2-*.npz"))) as z:
        assert np.array_equal(z["hip"], load_catalog().hip) and np.array_equal(z["mag"], load_catalog().mag)


def test_to_json_fields(solutions):
    sol = solutions[FRAMES[2]]
    d = json.loads(sol.to_json())
    for k in ("ok", "ra_deg", "dec_deg", "roll_deg", "fov_deg", "matches", "rmse_arcsec"):
        assert k in d
    assert d["ok"] is True and abs(d["ra_deg"] - sol.ra_deg) < 1e-12
    m = d["matches"][0]
    assert set(m) == {"u", "v", "hip", "ra_deg", "dec_deg", "residual_arcsec"}
    res = np.array([x["residual_arcsec"] for x in d["matches"]])
    assert abs(math.sqrt(np.mean(res ** 2)) - d["rmse_arcsec"]) < 1e-9


@pytest.mark.parametrize("kwargs, field", [
    (dict(frame=np.zeros(100)), "frame"),
    (dict(frame=np.zeros((768, 1024), dtype=object)), "frame"),
    (dict(fov_range_deg=(14.0, 9.0)), "fov_range_deg"),
    (dict(fov_range_deg=(0.5, 9.0)), "fov_range_deg"),
    (dict(fov_range_deg=(9.0,)), "fov_range_deg"),
    (dict(utc="2019-07-29 20:47:26"), "utc"),
    (dict(centroids=np.zeros((10, 4))), "centroids"),
    (dict(centroids=np.full((10, 2), np.nan)), "centroids"),
])
def test_bad_input_raises_clear_error(kwargs, field):
    args = dict(frame=np.zeros((H, W)), fov_range_deg=FOV_RANGE, centroids=np.zeros((10, 2)))
    args.update(kwargs)
    frame = args.pop("frame")
    with pytest.raises(ps.PlateSolveError, match=field):
        ps.plate_solve(frame, **args)
    assert issubclass(ps.PlateSolveError, ValueError)

"""Tests of hil/wahba.py: SVD, q-method and QUEST solutions of Wahba's problem, and their covariance.

Independent references used here:
* ``_reference_optimum``: the optimum of the loss computed with Python's ``decimal`` module at
  50 significant digits (Newton's method on the rotation vector, Cayley-parametrised updates), so
  the solvers are judged against the exact minimiser of their own float input;
* truth attitudes drawn with scipy's ``Rotation.random`` and noise drawn here, so recovery of the
  truth and the covariance are checked by Monte Carlo with chi-square / normal bounds;
* hil.frames' elementary rotations (docs/conventions.md) for the quaternion and matrix conventions.

Every statistical bound below is two-sided with a false-alarm probability of ALPHA per check
(Bonferroni-corrected where one test makes several checks); all random draws are seeded, so the
tests are deterministic.
"""

from __future__ import annotations

from decimal import Decimal, getcontext

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2, norm

from hil import frames
from hil import wahba as W
from hil.wahba import WahbaError

EPS = np.finfo(float).eps
ALPHA = 1e-3  # false-alarm probability of each statistical check


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------

def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _truth(rng, m):
    """m uniformly distributed rotation matrices (scipy, independent of the module)."""
    return Rotation.random(m, random_state=rng).as_matrix()


def _perturb(b, sigma, rng):
    """Turn unit vectors ``b`` (..., 3) by a Gaussian tangent angle of ``sigma`` rad per axis.

    The direction error is exactly ``d = sigma (n1 t1 + n2 t2)`` (t1, t2 orthonormal and
    perpendicular to b, n1, n2 standard normal) in angle: ``b' = cos|d| b + sin|d| d/|d|`` -- the
    measurement model of ``attitude_covariance``.
    """
    b = np.asarray(b, dtype=float)
    sigma = np.broadcast_to(np.asarray(sigma, dtype=float), b.shape[:-1])
    t1 = _unit(np.cross(b, rng.normal(size=b.shape)))
    t2 = np.cross(b, t1)
    n = rng.normal(size=b.shape[:-1] + (2,))
    d = sigma[..., None] * (n[..., :1] * t1 + n[..., 1:] * t2)
    ang = np.linalg.norm(d, axis=-1, keepdims=True)
    safe = np.where(ang > 0.0, ang, 1.0)
    return np.where(ang > 0.0, np.cos(ang) * b + np.sin(ang) * d / safe, b)


def _rotate(a, v):
    """``a @ v_i`` for a (..., 3, 3) and rows v (..., N, 3)."""
    return np.einsum("...ij,...nj->...ni", a, v)


def _angle(a1, a2):
    """Angle of ``a1^T a2`` in radians, computed independently of the module (atan2 form)."""
    e = np.swapaxes(a1, -1, -2) @ a2
    skew = 0.5 * np.stack([e[..., 2, 1] - e[..., 1, 2], e[..., 0, 2] - e[..., 2, 0],
                           e[..., 1, 0] - e[..., 0, 1]], -1)
    cos = 0.5 * (np.trace(e, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(np.linalg.norm(skew, axis=-1), cos)


SOLVERS = {"svd": W.solve_svd, "qmethod": W.solve_qmethod, "quest": W.solve_quest}
BATCH_SOLVERS = {"svd": W.solve_svd_batch, "qmethod": W.solve_qmethod_batch,
                 "quest": W.solve_quest_batch}


# --- 50-digit reference optimum -----------------------------------------------------------------

getcontext().prec = 50


def _d_dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def _d_cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _d_matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _d_det(m):
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


def _d_solve(m, y):
    """Cramer's rule for a 3x3 system."""
    d = _d_det(m)
    return [_d_det([[y[i] if j == c else m[i][j] for j in range(3)] for i in range(3)]) / d
            for c in range(3)]


def _d_cayley(g):
    """Rotation ((1 - g.g) I + 2 g g^T - 2 [g x]) / (1 + g.g): the frame rotation by 2 atan|g|."""
    gg = _d_dot(g, g)
    cx = [[0, -g[2], g[1]], [g[2], 0, -g[0]], [-g[1], g[0], 0]]
    return [[((1 - gg) * (1 if i == j else 0) + 2 * g[i] * g[j] - 2 * cx[i][j]) / (1 + gg)
             for j in range(3)] for i in range(3)]


def _reference_optimum(obs, ref, weights, start):
    """Minimiser of 1/2 sum w |b - A r|^2 in 50-digit arithmetic, from the rotation ``start``.

    Newton's method with A = exp(-[dtheta x]) A_k: gradient g = sum w (A_k r) x b, exact Hessian
    H = sum w ((b . v) I - (b v^T + v b^T)/2); the update uses the Cayley rotation of dtheta/2,
    which agrees with exp to second order, so convergence stays quadratic. Returns the optimum as
    a float matrix after checking the last step is below 1e-35 rad and H is positive definite
    (a strict local minimum next to ``start``).
    """
    b = [[Decimal(float(x)) for x in row] for row in obs]
    r = [[Decimal(float(x)) for x in row] for row in ref]
    b = [[x / _d_dot(v, v).sqrt() for x in v] for v in b]
    r = [[x / _d_dot(v, v).sqrt() for x in v] for v in r]
    w = [Decimal(float(x)) for x in weights]
    a = [[Decimal(float(x)) for x in row] for row in start]
    for _ in range(8):  # make the float start orthogonal to 50 digits (Newton-Schulz)
        aat = _d_matmul(a, [list(c) for c in zip(*a)])
        a = [[Decimal(3) / 2 * a[i][j] - sum(aat[i][k] * a[k][j] for k in range(3)) / 2
              for j in range(3)] for i in range(3)]
    for _ in range(60):
        g = [Decimal(0)] * 3
        h = [[Decimal(0)] * 3 for _ in range(3)]
        for bi, ri, wi in zip(b, r, w):
            v = [_d_dot(row, ri) for row in a]
            c = _d_cross(v, bi)
            g = [g[k] + wi * c[k] for k in range(3)]
            bv = _d_dot(bi, v)
            for i in range(3):
                for j in range(3):
                    h[i][j] += wi * ((bv if i == j else 0) - (bi[i] * v[j] + v[i] * bi[j]) / 2)
        step = _d_solve(h, [-x for x in g])
        a = _d_matmul(_d_cayley([x / 2 for x in step]), a)
        if max(abs(x) for x in step) < Decimal("1e-35"):
            break
    assert max(abs(x) for x in step) < Decimal("1e-35"), "reference did not converge"
    minors = [h[0][0], h[0][0] * h[1][1] - h[0][1] * h[1][0], _d_det(h)]
    assert all(m > 0 for m in minors), "reference stopped at a point that is not a minimum"
    return np.array([[float(x) for x in row] for row in a])


# ---------------------------------------------------------------------------------------------
# Conventions
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("axis,rot", [(0, frames.rot_x), (1, frames.rot_y), (2, frames.rot_z)])
def test_quaternion_is_frame_rotation_of_conventions(axis, rot):
    """q = (n sin(t/2), cos(t/2)) (scalar last) gives the frame rotation R_n(t) of docs/conventions.md."""
    for t in np.linspace(-np.pi, np.pi, 13):
        q = np.zeros(4)
        q[axis] = np.sin(t / 2)
        q[3] = np.cos(t / 2)
        # Entries are sums of products of numbers <= 1: a few ulp.
        np.testing.assert_allclose(W.quat_to_matrix(q), rot(t), rtol=0, atol=4 * EPS)


def test_quaternion_round_trip_any_angle():
    """matrix_to_quat inverts quat_to_matrix (q4 >= 0) for random and near-180 deg rotations."""
    rng = np.random.default_rng(11)
    q = _unit(rng.normal(size=(2000, 4)))
    q[:500, 3] = rng.uniform(-1e-9, 1e-9, 500)  # rotations within 2e-9 rad of 180 deg
    q = _unit(q)
    q = np.where(q[:, 3:] < 0, -q, q)
    back = W.matrix_to_quat(W.quat_to_matrix(q))
    # Shepperd's method divides by the largest component (>= 1/2): ~10 ulp.
    np.testing.assert_allclose(back, q, rtol=0, atol=10 * EPS)


def test_rotation_error_and_angle():
    """rotation_error(R_n(t), I) = t n for frame rotations about each axis, up to 180 deg."""
    for t in [1e-12, 1e-6, 0.3, 2.0, np.pi - 1e-9, np.pi]:
        for k, rot in enumerate([frames.rot_x, frames.rot_y, frames.rot_z]):
            expect = np.zeros(3)
            expect[k] = t
            got = W.rotation_error(rot(t), np.eye(3))
            # At t = pi the sign of the axis is arbitrary.
            if t == np.pi:
                got = got * np.sign(got[k])
            np.testing.assert_allclose(got, expect, rtol=1e-15, atol=4 * EPS)
            assert frames.rotation_angle(rot(t)) == pytest.approx(t, rel=1e-15, abs=4 * EPS)


@pytest.mark.parametrize("name", list(SOLVERS))
def test_solution_maps_ref_to_obs(name):
    """With obs = R ref exactly (R built from docs/conventions.md rotations) every solver returns R."""
    r_true = frames.rot_zyz(0.7, 1.1, -2.3)
    ref = _unit([[1, 0, 0], [0, 1, 0], [0.3, -0.2, 0.9], [-0.5, 0.5, 0.1]])
    got = SOLVERS[name](ref @ r_true.T, ref)
    # Noise-free, well-spread vectors: the solution is exact up to rounding, ~1e-15 rad.
    assert _angle(got, r_true) < 1e-14
    assert abs(np.linalg.det(got) - 1.0) < 1e-14


# ---------------------------------------------------------------------------------------------
# Markley & Mortari test cases
# ---------------------------------------------------------------------------------------------

# The classic test cases of Markley & Mortari (J. Astronautical Sci. 48, 2000) -- two or three
# observations of 1e-6 rad (star tracker) and 0.01 rad (coarse sensor) accuracy, including widely
# differing accuracies and nearly collinear directions -- as constructed for this suite. The exact
# table of the paper could not be retrieved (see the report), so the cases below are built from
# that description: reference vectors along the coordinate axes (cases 1-4) or within 0.01 rad of
# x (cases 5-7), weights 1 / sigma^2, random true attitudes and noise drawn per trial.
_C1 = _unit([1.0, 0.01, 0.0])
_C2 = _unit([1.0, 0.0, 0.01])
_E = np.eye(3)
MARKLEY_CASES = {
    1: ([_E[0], _E[1], _E[2]], [1e-6, 1e-6, 1e-6]),
    2: ([_E[0], _E[1]], [1e-6, 1e-6]),
    3: ([_E[0], _E[1], _E[2]], [1e-6, 0.01, 0.01]),
    4: ([_E[0], _E[1]], [1e-6, 0.01]),
    5: ([_E[0], _C1, _C2], [1e-6, 0.01, 0.01]),
    6: ([_E[0], _C1], [1e-6, 0.01]),
    7: ([_E[0], _C1, _C2], [0.01, 0.01, 0.01]),
}
N_REFERENCE_TRIALS = 12   # trials per case and frame checked against the 50-digit optimum
N_STAT_TRIALS = 300       # trials per case for the chi-square recovery test


def _markley_trials(case, n, seed, rotated_frame):
    """n noisy problems of a case: (obs, ref, weights, truth) with stacked arrays.

    ``rotated_frame`` turns the case's reference vectors by a random rotation per trial, so that
    no vector lies along a coordinate axis (the numerically harder, generic situation).
    """
    refs, sig = MARKLEY_CASES[case]
    rng = np.random.default_rng(seed)
    ref = np.broadcast_to(np.array(refs), (n, len(refs), 3))
    if rotated_frame:
        ref = _rotate(_truth(rng, n), ref)
    truth = _truth(rng, n)
    sig = np.broadcast_to(np.array(sig), (n, len(refs)))
    obs = _perturb(_rotate(truth, ref), sig, rng)
    return obs, np.ascontiguousarray(ref), 1.0 / sig ** 2, truth, sig


def _weakest_information(obs, w):
    """h_min: weakest eigenvalue of sum w_i (I - b_i b_i^T) for unit-sum weights."""
    wn = w / w.sum()
    h = np.einsum("n,nij->ij", wn, np.eye(3) - obs[:, :, None] * obs[:, None, :])
    return np.linalg.eigvalsh(h)[0]


@pytest.mark.parametrize("rotated_frame", [False, True], ids=["axes", "rotated"])
@pytest.mark.parametrize("case", list(MARKLEY_CASES))
def test_markley_cases_against_50_digit_optimum(case, rotated_frame):
    """Every solver finds the exact optimum of each case; they agree with each other to 1e-9 rad.

    Tolerances: refined solutions must be within 1e-12 rad of the 50-digit optimum. Rounding the
    inputs by one ulp moves these optima by <= 1e-14 rad (measured), so a backward-stable method
    lands within a small multiple of that; 1e-12 leaves a factor 100. The plain algorithms
    (``refine=False``) form the 3x3 profile matrix, whose entries carry an absolute rounding of
    ~eps for unit-sum weights; about the weakest axis, of curvature h_min, that is a gradient
    error of ~eps, hence an attitude error of ~eps/h_min. They are held to 50 eps/h_min (the worst
    measured ratio is 9) plus 1e-14 -- a check that they are correct implementations whose error
    is pure rounding, not a claim of full precision.
    """
    obs, ref, w, truth, _ = _markley_trials(case, N_REFERENCE_TRIALS, 100 + case, rotated_frame)
    worst_pair = 0.0
    for i in range(N_REFERENCE_TRIALS):
        start = W.solve_svd(obs[i], ref[i], w[i], refine=False)
        exact = _reference_optimum(obs[i], ref[i], w[i], start)
        floor = 50 * EPS / _weakest_information(obs[i], w[i]) + 1e-14
        refined = {}
        for name, solve in SOLVERS.items():
            refined[name] = solve(obs[i], ref[i], w[i])
            assert _angle(refined[name], exact) < 1e-12, (name, i)
            raw = solve(obs[i], ref[i], w[i], refine=False)
            assert _angle(raw, exact) < floor, (name, i, _angle(raw, exact), floor)
        for n1 in SOLVERS:
            for n2 in SOLVERS:
                worst_pair = max(worst_pair, _angle(refined[n1], refined[n2]))
    assert worst_pair < 1e-9


def _nees(errors, p):
    """Normalised estimation error squared dtheta^T P^-1 dtheta per trial."""
    return np.einsum("mi,mij,mj->m", errors, np.linalg.inv(p), errors)


@pytest.mark.parametrize("case", [1, 2, 3, 4])
def test_markley_cases_recover_truth_within_noise(case):
    """The solutions scatter around the truth as the QUEST covariance says (cases 1-4).

    For N_STAT_TRIALS trials the sum of dtheta^T P^-1 dtheta is chi-square with 3 N degrees of
    freedom if the errors are N(0, P); the test requires it inside the two-sided 1 - ALPHA
    interval. The largest standard deviation in these cases is 0.01 rad, where the linearisation
    changes the statistic by ~1e-4 relative, far inside the interval (+-7%). Cases 5-7 have a
    rotation about x known only to ~1 rad (0.01 rad noise on a direction 0.01 rad from x), where
    the small-angle covariance does not apply; there the solution must beat the truth on the loss.
    """
    obs, ref, w, truth, sig = _markley_trials(case, N_STAT_TRIALS, 200 + case, False)
    p = W.attitude_covariance(_rotate(truth, ref), None, sig)
    for name, solve in BATCH_SOLVERS.items():
        est = solve(obs, ref, w)
        total = _nees(W.rotation_error(est, truth), p).sum()
        dof = 3 * N_STAT_TRIALS
        assert chi2.ppf(ALPHA / 2, dof) < total < chi2.ppf(1 - ALPHA / 2, dof), (name, total)


@pytest.mark.parametrize("case", [5, 6, 7])
def test_markley_poorly_determined_cases_are_optimal(case):
    """Where the covariance is too large to linearise, the solution's loss is below the truth's."""
    obs, ref, w, truth, _ = _markley_trials(case, N_STAT_TRIALS, 300 + case, False)
    for name, solve in BATCH_SOLVERS.items():
        est = solve(obs, ref, w)
        # Both losses are sums of ~1 positive terms computed to ~1e-16 relative.
        assert np.all(W.wahba_loss(est, obs, ref, w)
                      <= W.wahba_loss(truth, obs, ref, w) * (1 + 1e-12)), name


# ---------------------------------------------------------------------------------------------
# Noise-free problems
# ---------------------------------------------------------------------------------------------

def _random_problems(rng, m, n_max, weight_decades, sigma=0.0):
    """m problems with 2..n_max vectors, padded with NaN rows of zero weight.

    Weights are log-uniform over ``weight_decades`` decades; ``sigma`` (rad) is the noise of the
    observations (0: noise-free).
    """
    truth = _truth(rng, m)
    ref = _unit(rng.normal(size=(m, n_max, 3)))
    obs = _perturb(_rotate(truth, ref), sigma, rng)
    w = 10.0 ** rng.uniform(-weight_decades / 2, weight_decades / 2, size=(m, n_max))
    counts = rng.integers(2, n_max + 1, size=m)
    pad = np.arange(n_max)[None, :] >= counts[:, None]
    w[pad] = 0.0
    obs[pad] = np.nan
    ref[pad] = np.nan
    return obs, ref, w, truth


@pytest.mark.parametrize("refine", [True, False], ids=["refined", "plain"])
@pytest.mark.parametrize("name", list(BATCH_SOLVERS))
def test_noise_free_random_problems(name, refine):
    """Noise-free problems (2-30 vectors, weights within a factor 10) are solved to < 1e-12 rad.

    With exact data the optimum is the truth; the only error is rounding, ~1e-15 rad for
    well-spread vectors and comparable weights, so 1e-12 allows for unlucky nearly collinear
    draws.
    """
    rng = np.random.default_rng(7)
    obs, ref, w, truth = _random_problems(rng, 2000, 30, weight_decades=1.0)
    est = BATCH_SOLVERS[name](obs, ref, w, refine=refine)
    assert np.max(_angle(est, truth)) < 1e-12


@pytest.mark.parametrize("name", list(BATCH_SOLVERS))
def test_noise_free_widely_differing_weights(name):
    """Weights spread over 8 decades: the refined solvers still recover the truth to < 1e-12 rad."""
    rng = np.random.default_rng(8)
    obs, ref, w, truth = _random_problems(rng, 2000, 10, weight_decades=8.0)
    est = BATCH_SOLVERS[name](obs, ref, w)
    assert np.max(_angle(est, truth)) < 1e-12


def test_nearly_parallel_pair_is_solved():
    """Two vectors 1e-6 rad apart are not degenerate: the rotation about them is recovered.

    Rounding each input vector (eps ~ 2e-16 per component) moves the weak axis by ~eps/1e-6 rad;
    the bound 100 eps / 1e-6 = 2.2e-8 rad allows for the few such roundings involved.
    """
    rng = np.random.default_rng(9)
    for truth in _truth(rng, 20):
        r1 = _unit(rng.normal(size=3))
        r2 = _unit(r1 + 1e-6 * _unit(np.cross(r1, rng.normal(size=3))))
        ref = np.array([r1, r2])
        for solve in SOLVERS.values():
            assert _angle(solve(ref @ truth.T, ref), truth) < 100 * EPS / 1e-6


# ---------------------------------------------------------------------------------------------
# Covariance
# ---------------------------------------------------------------------------------------------

def _whitened_statistics_ok(errors, p, label):
    """Errors whitened by the Cholesky factor of P must be N(0, I): check mean and covariance.

    With m trials and whitened errors u (m, 3): sqrt(m) mean_j ~ N(0, 1); m C_jj ~ chi2(m) with
    C = u^T u / m (known zero mean); C_jk (j != k) has variance 1/m, so sqrt(m) C_jk ~ N(0, 1)
    (central limit theorem at m >= 2000). Nine checks, each at ALPHA / 9 (Bonferroni).
    """
    m = errors.shape[0]
    lower = np.linalg.cholesky(p)
    u = np.linalg.solve(lower, errors[..., None])[..., 0]
    a = ALPHA / 9
    z = norm.ppf(1 - a / 2)
    assert np.all(np.abs(np.sqrt(m) * u.mean(axis=0)) < z), (label, u.mean(axis=0))
    c = u.T @ u / m
    lo, hi = chi2.ppf(a / 2, m) / m, chi2.ppf(1 - a / 2, m) / m
    assert np.all((lo < np.diag(c)) & (np.diag(c) < hi)), (label, np.diag(c), lo, hi)
    off = c[np.triu_indices(3, 1)]
    assert np.all(np.abs(np.sqrt(m) * off) < z), (label, off)


def _star_like_geometry(rng, n):
    """n directions in three 10-deg fields 120 deg apart at 45 deg elevation (the paper's head)."""
    az = np.deg2rad(np.repeat([0.0, 120.0, 240.0], -(-n // 3))[:n]) + rng.normal(0, 0.08, n)
    el = np.deg2rad(45.0) + rng.normal(0, 0.08, n)
    return np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], -1)


def test_covariance_matches_monte_carlo_fixed_geometry():
    """One geometry, 4000 noise draws: the sample covariance of dtheta matches the QUEST P."""
    rng = np.random.default_rng(21)
    m, n = 4000, 12
    ref = _star_like_geometry(rng, n)
    truth = _truth(rng, 1)[0]
    sig = 10.0 ** rng.uniform(-5.5, -4.5, n)  # 0.6 to 6 arcsec
    b_true = ref @ truth.T
    obs = _perturb(np.broadcast_to(b_true, (m, n, 3)), sig, rng)
    est = W.solve_svd_batch(obs, np.broadcast_to(ref, (m, n, 3)), np.broadcast_to(sig ** -2, (m, n)))
    errors = W.rotation_error(est, truth)
    p = W.attitude_covariance(b_true, None, sig)
    _whitened_statistics_ok(errors, np.broadcast_to(p, (m, 3, 3)), "fixed")
    # The same P, evaluated at each noisy solution's own observations, differs by O(sigma).
    p_obs = W.attitude_covariance(obs, None, np.broadcast_to(sig, (m, n)))
    assert np.max(np.abs(p_obs - p)) < 1e-3 * np.max(np.abs(p))


def test_covariance_matches_monte_carlo_random_problems():
    """4000 random problems (3-20 stars, 0.2-20 arcsec): whitened errors are N(0, I)."""
    rng = np.random.default_rng(22)
    m, n_max = 4000, 20
    truth = _truth(rng, m)
    ref = _unit(rng.normal(size=(m, n_max, 3)))
    sig = 10.0 ** rng.uniform(-6, -4, size=(m, n_max))
    counts = rng.integers(3, n_max + 1, size=m)
    pad = np.arange(n_max)[None, :] >= counts[:, None]
    sig[pad] = np.inf
    w = np.where(pad, 0.0, sig ** -2.0)
    b_true = _rotate(truth, ref)
    obs = _perturb(b_true, np.where(pad, 0.0, sig), rng)
    est = W.solve_quest_batch(obs, ref, w)
    _whitened_statistics_ok(W.rotation_error(est, truth), W.attitude_covariance(b_true, w, sig),
                            "random")


def test_covariance_with_suboptimal_weights():
    """Equal weights despite unequal sigmas: the sandwich covariance matches the Monte Carlo.

    It must also be at least the optimal (QUEST) covariance: P_equal - P_opt positive
    semi-definite (Gauss-Markov), checked on its eigenvalues to rounding (1e-12 relative).
    """
    rng = np.random.default_rng(23)
    m, n = 4000, 8
    ref = _star_like_geometry(rng, n)
    truth = _truth(rng, 1)[0]
    sig = np.array([1e-6, 1e-6, 3e-5, 3e-5, 1e-6, 3e-5, 1e-5, 1e-5])
    b_true = ref @ truth.T
    obs = _perturb(np.broadcast_to(b_true, (m, n, 3)), sig, rng)
    est = W.solve_qmethod_batch(obs, np.broadcast_to(ref, (m, n, 3)), np.ones((m, n)))
    p_equal = W.attitude_covariance(b_true, np.ones(n), sig)
    p_opt = W.attitude_covariance(b_true, None, sig)
    _whitened_statistics_ok(W.rotation_error(est, truth), np.broadcast_to(p_equal, (m, 3, 3)),
                            "equal weights")
    assert np.linalg.eigvalsh(p_equal - p_opt).min() > -1e-12 * np.abs(p_opt).max()
    # Scaling the weights does not change the covariance of the solution.
    np.testing.assert_allclose(W.attitude_covariance(b_true, np.full(n, 7.0), sig),
                               p_equal, rtol=1e-12, atol=0)


def test_covariance_closed_form_two_orthogonal_vectors():
    """Two orthogonal vectors x, y with sigmas s1, s2: P = diag(s2^2, s1^2, s1^2 s2^2/(s1^2+s2^2))."""
    s1, s2 = 1e-4, 3e-4
    p = W.attitude_covariance(np.eye(3)[:2], None, np.array([s1, s2]))
    expect = np.diag([s2 ** 2, s1 ** 2, s1 ** 2 * s2 ** 2 / (s1 ** 2 + s2 ** 2)])
    np.testing.assert_allclose(p, expect, rtol=1e-14, atol=1e-30)
    # Passing the optimal weights explicitly (the sandwich form) gives the same matrix.
    p_w = W.attitude_covariance(np.eye(3)[:2], np.array([s1, s2]) ** -2.0, np.array([s1, s2]))
    np.testing.assert_allclose(p_w, expect, rtol=1e-14, atol=1e-30)


# ---------------------------------------------------------------------------------------------
# QUEST near 180 degrees
# ---------------------------------------------------------------------------------------------

def _rotation_about(axis, angle):
    """Frame rotation by ``angle`` about ``axis`` (scipy gives the active one; transpose it)."""
    return Rotation.from_rotvec(angle * _unit(axis)).as_matrix().T


@pytest.mark.parametrize("refine", [True, False], ids=["refined", "plain"])
def test_quest_near_180_degrees_noise_free(refine):
    """Rotations at and within 1e-12..1e-2 rad of 180 deg about coordinate and random axes.

    Noise-free, so the truth is the optimum; rounding alone gives ~1e-15 rad, the bound is 1e-12.
    """
    rng = np.random.default_rng(31)
    axes = list(np.eye(3)) + list(_unit(rng.normal(size=(6, 3))))
    for axis in axes:
        for eps_angle in [0.0, 1e-12, 1e-8, 1e-4, 1e-2]:
            truth = _rotation_about(axis, np.pi - eps_angle)
            n = int(rng.integers(2, 9))
            ref = _unit(rng.normal(size=(n, 3)))
            w = rng.uniform(0.5, 2.0, n)
            est = W.solve_quest(ref @ truth.T, ref, w, refine=refine)
            assert _angle(est, truth) < 1e-12, (axis, eps_angle)


def test_quest_180_degrees_needs_the_sequential_rotation():
    """At exactly 180 deg the unrotated QUEST quaternion (X, gamma) vanishes, so the test above
    really exercises the sequential rotation: |gamma| / |(X, gamma)| is at rounding level.
    """
    rng = np.random.default_rng(32)
    truth = _rotation_about(rng.normal(size=3), np.pi)
    ref = _unit(rng.normal(size=(5, 3)))
    bm = W._profile((ref @ truth.T)[None], ref[None], np.full((1, 5), 0.2))
    q = W._quest_quaternion(bm, W._quest_lambda_max(bm))
    # cos(half angle) = 0 exactly; rounding of the O(1) terms leaves ~1e-8 at most.
    assert W._q4_fraction(q)[0] < 1e-6


def test_quest_near_180_degrees_noisy_agrees_with_svd():
    """Noisy problems near 180 deg: QUEST and SVD give the same optimum to 1e-9 rad."""
    rng = np.random.default_rng(33)
    m, n = 500, 6
    axes = _unit(rng.normal(size=(m, 3)))
    truth = np.array([_rotation_about(a, np.pi - d) for a, d in
                      zip(axes, 10.0 ** rng.uniform(-10, -2, m))])
    ref = _unit(rng.normal(size=(m, n, 3)))
    obs = _perturb(_rotate(truth, ref), 1e-4, rng)
    quest = W.solve_quest_batch(obs, ref)
    svd = W.solve_svd_batch(obs, ref)
    assert np.max(_angle(quest, svd)) < 1e-9


# ---------------------------------------------------------------------------------------------
# Batches
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("refine", [True, False], ids=["refined", "plain"])
@pytest.mark.parametrize("name", list(SOLVERS))
def test_batch_agrees_with_single(name, refine):
    """A padded stack of 300 noisy problems gives what the single solver gives, to 1e-12 rad.

    Padding rows hold NaN with zero weight and must be ignored. The batch and single paths do the
    same arithmetic except that the batch refinement may take extra (accepted, ~1e-16 rad)
    steps, so any difference is rounding.
    """
    rng = np.random.default_rng(41)
    obs, ref, w, truth = _random_problems(rng, 300, 12, weight_decades=2.0, sigma=1e-5)
    stack = BATCH_SOLVERS[name](obs, ref, w, refine=refine)
    for i in range(300):
        used = w[i] > 0
        single = SOLVERS[name](obs[i][used], ref[i][used], w[i][used], refine=refine)
        assert _angle(stack[i], single) < 1e-12, i


def test_weights_scale_invariance():
    """Scaling all weights by 1e6 leaves the solution unchanged (to rounding, 1e-14 rad)."""
    rng = np.random.default_rng(42)
    obs, ref, w, _ = _random_problems(rng, 50, 8, weight_decades=2.0, sigma=1e-3)
    for solve in BATCH_SOLVERS.values():
        assert np.max(_angle(solve(obs, ref, w), solve(obs, ref, 1e6 * w))) < 1e-14


def test_refine_polishes_and_does_not_search():
    """refine() brings a perturbed optimum of Markley case 3 back and leaves a far one alone.

    Case 3 is stiff (curvatures 1 and 2e-8 for unit-sum weights), so Newton's region reaches
    ~sqrt(h_min) = 1e-4 rad across the well-determined axes but 0.05 rad (the step limit) along
    the weak one, where the closed-form solvers' errors lie: starts 1e-5 rad off in a random
    direction and 0.01 rad off about the weak axis must return to the optimum (1e-12 rad, as for
    the solvers); a start 0.5 rad off must come back unchanged.
    """
    rng = np.random.default_rng(43)
    obs, ref, w, truth, _ = _markley_trials(3, 1, 44, True)
    best = W.solve_svd(obs[0], ref[0], w[0])
    wn = w[0] / w[0].sum()
    h = np.einsum("n,nij->ij", wn, np.eye(3) - obs[0][:, :, None] * obs[0][:, None, :])
    weak_axis = np.linalg.eigh(h)[1][:, 0]
    near = _rotation_about(rng.normal(size=3), 1e-5) @ best
    assert _angle(W.refine(near, obs[0], ref[0], w[0]), best) < 1e-12
    weak = _rotation_about(weak_axis, 0.01) @ best
    assert _angle(W.refine(weak, obs[0], ref[0], w[0]), best) < 1e-12
    far = _rotation_about(rng.normal(size=3), 0.5) @ best
    np.testing.assert_array_equal(W.refine(far, obs[0], ref[0], w[0]), far)
    stack = W.refine(np.stack([near, far]), np.concatenate([obs, obs]), np.concatenate([ref, ref]),
                     np.concatenate([w, w]))
    assert _angle(stack[0], best) < 1e-12
    with pytest.raises(WahbaError, match="attitudes for"):
        W.refine(np.stack([near, far]), obs, ref, w)


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------

_X, _Y, _Z = np.eye(3)
_GOOD_REF = np.array([_X, _Y, _Z])

BAD_INPUTS = {
    "one vector": (np.array([_X]), np.array([_X]), None, "at least 2"),
    "vector not 3-d": (np.ones((3, 2)), np.ones((3, 2)), None, r"shape \(N, 3\)"),
    "flat array": (np.ones(3), np.ones(3), None, r"shape \(N, 3\)"),
    "shape mismatch": (_GOOD_REF, _GOOD_REF[:2], None, "same shape"),
    "weights shape": (_GOOD_REF, _GOOD_REF, np.ones(2), "one per vector"),
    "negative weight": (_GOOD_REF, _GOOD_REF, np.array([1.0, -1.0, 1.0]), ">= 0"),
    "NaN weight": (_GOOD_REF, _GOOD_REF, np.array([1.0, np.nan, 1.0]), "finite"),
    "all weights zero": (_GOOD_REF, _GOOD_REF, np.zeros(3), "fewer than 2"),
    "one positive weight": (_GOOD_REF, _GOOD_REF, np.array([0.0, 1.0, 0.0]), "fewer than 2"),
    "NaN in obs": (np.array([_X, [np.nan, 0, 1], _Z]), _GOOD_REF, None, "NaN or inf"),
    "inf in ref": (_GOOD_REF, np.array([_X, [np.inf, 0, 1], _Z]), None, "NaN or inf"),
    "zero vector": (np.array([_X, [0, 0, 0], _Z]), _GOOD_REF, None, "zero-length"),
    "parallel ref": (np.array([_X, _Y]), np.array([_Z, _Z]), None, "ref vectors .* parallel"),
    "antiparallel ref": (np.array([_X, _Y]), np.array([_Z, -_Z]), None, "parallel"),
    "parallel obs": (np.array([_X, 2 * _X, -_X]), _GOOD_REF, None, "obs vectors .* parallel"),
    "parallel within 1e-10": (_GOOD_REF,
                              _unit([_X, _X + [0, 1e-10, 0], _X - [0, 0, 1e-10]]),
                              None, "parallel"),
    "parallel among weighted": (_GOOD_REF, np.array([_X, _X, _Y]),
                                np.array([1.0, 1.0, 0.0]), "parallel"),
}


@pytest.mark.parametrize("name", list(SOLVERS))
@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_degenerate_input_raises(case, name):
    obs, ref, w, message = BAD_INPUTS[case]
    with pytest.raises(WahbaError, match=message):
        SOLVERS[name](obs, ref, w)


def test_wahba_error_is_value_error():
    assert issubclass(WahbaError, ValueError)


def test_batch_error_names_the_problem():
    """A degenerate problem inside a stack is reported with its index."""
    obs = np.broadcast_to(_GOOD_REF, (5, 3, 3)).copy()
    ref = obs.copy()
    ref[3] = [_Z, _Z, -_Z]
    for solve in BATCH_SOLVERS.values():
        with pytest.raises(WahbaError, match="problem 3 of the stack"):
            solve(obs, ref)
    with pytest.raises(WahbaError, match=r"shape \(M, N, 3\)"):
        W.solve_svd_batch(_GOOD_REF, _GOOD_REF)


@pytest.mark.parametrize("args,message", [
    ((_GOOD_REF, None, np.array([1e-5, -1e-5, 1e-5])), "> 0"),
    ((_GOOD_REF, None, np.array([1e-5, np.nan, 1e-5])), "> 0"),
    ((_GOOD_REF, None, np.ones(2)), "one per vector"),
    ((_GOOD_REF, np.ones(2), np.ones(3)), "weights must have shape"),
    ((_GOOD_REF, -np.ones(3), np.ones(3)), ">= 0"),
    ((np.array([_X, -_X]), None, np.array([1e-5, 1e-5])), "parallel"),
    ((_GOOD_REF, None, np.full(3, np.inf)), "no vector carries information"),
    ((_GOOD_REF, np.ones(3), np.array([1e-5, np.inf, 1e-5])), "sigma = inf"),
])
def test_covariance_bad_input(args, message):
    with pytest.raises(WahbaError, match=message):
        W.attitude_covariance(*args)

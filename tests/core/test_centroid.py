"""Tests of hil.centroid: detection, hot-pixel rejection, saturation and sub-pixel centroids.

The reference for the centroid accuracy is the Cramer-Rao bound (CRB) of a pixel-integrated
Gaussian PSF, computed here independently of the module (``fisher``): flux F, background B per
pixel, read noise r (electrons, gain 1 e-/ADU, so ADU = e-), Poisson + Gaussian noise,
    I = sum_k J_k J_k^T / var_k,  J_k = d mu_k / d(u, v, F, B, s),  var_k = mu_k - B + B + r^2,
CRB(u) = sqrt([I^-1]_uu) (all five unknown; 1 / sqrt(I_uu) when only u is unknown). The frames
are rounded to integer ADU, so r^2 includes the quantisation variance 1/12.
SNR = F / sqrt(F + npix_eff (B + r^2)), npix_eff = 4 pi s^2 (module docstring).
"""

from __future__ import annotations

import glob
from collections import Counter

import numpy as np
import pytest
from scipy.special import erf, ndtr

import hil.centroid.frame as centroid_frame
import hil.centroid.psf_fit as psf_fit
import hil.centroid.tracking as tracking
from shared_data import TETRA3_DIR, TETRA3_MISSING
from hil.centroid import (
    CentroidError,
    estimate_background,
    extract_centroids,
    extract_centroids_many,
    extract_centroids_near,
    extract_centroids_near_many,
)

H, W = 768, 1024
B_E, READ_E = 100.0, 5.0  # background (e-/pixel) and read noise (e-) of the simulated frames
OFFSET = 200.0  # electronic offset (ADU) added to the simulated frames
R2 = READ_E ** 2 + 1.0 / 12.0  # read variance + rounding to integer ADU (gain 1)
TETRA3 = sorted(glob.glob(str(TETRA3_DIR / "*.tiff")))


# ----------------------------------------------------------------------------- test helpers


def pixel_gauss(x: np.ndarray, mu: np.ndarray, s: np.ndarray):
    """Pixel-integrated unit Gaussian E, dE/dmu, dE/ds at pixel centres x (..., w)."""
    a = (x + 0.5 - mu[..., None]) / s[..., None]
    b = (x - 0.5 - mu[..., None]) / s[..., None]
    pa = np.exp(-0.5 * a * a) / np.sqrt(2 * np.pi)
    pb = np.exp(-0.5 * b * b) / np.sqrt(2 * np.pi)
    e = 0.5 * (erf(a / np.sqrt(2)) - erf(b / np.sqrt(2)))
    return e, -(pa - pb) / s[..., None], -(a * pa - b * pb) / s[..., None]


def render(u, v, flux, sigma, rng, *, background=B_E, read=READ_E, shape=(H, W), offset=OFFSET,
           hot=None):
    """uint16 frame with pixel-integrated Gaussian stars, Poisson + read noise (gain 1)."""
    u, v = np.atleast_1d(u).astype(float), np.atleast_1d(v).astype(float)
    flux = np.broadcast_to(np.asarray(flux, float), u.shape)
    sigma = np.broadcast_to(np.asarray(sigma, float), u.shape)
    mu = np.full(shape, float(background))
    for ui, vi, fi, si in zip(u, v, flux, sigma):
        h = int(np.ceil(6 * si)) + 2
        c0, r0 = int(round(ui)), int(round(vi))
        xs = np.arange(max(c0 - h, 0), min(c0 + h + 1, shape[1]))
        ys = np.arange(max(r0 - h, 0), min(r0 + h + 1, shape[0]))
        ex = pixel_gauss(xs, np.array(ui), np.array(si))[0]
        ey = pixel_gauss(ys, np.array(vi), np.array(si))[0]
        mu[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1] += fi * np.outer(ey, ex)
    data = rng.poisson(mu) + rng.normal(0.0, read, shape) + offset
    if hot is not None:
        hr, hc, amp = hot
        data[hr, hc] += amp
    return np.clip(np.round(data), 0, 65535).astype(np.uint16)


def fisher(flux, sigma, pu, pv, *, background=B_E, r2=R2, h=10):
    """(N, 5, 5) Fisher matrices of (u, v, F, B, s) for stars at sub-pixel phases (pu, pv)."""
    n = np.size(pu)
    x = np.arange(-h, h + 1, dtype=float)
    s = np.full(n, float(sigma))
    ex, dex, dsx = pixel_gauss(x, np.asarray(pu, float), s)
    ey, dey, dsy = pixel_gauss(x, np.asarray(pv, float), s)
    f = float(flux)
    psf = ey[:, :, None] * ex[:, None, :]
    d_s = f * (dsy[:, :, None] * ex[:, None, :] + ey[:, :, None] * dsx[:, None, :])
    jac = np.stack([f * ey[:, :, None] * dex[:, None, :], f * dey[:, :, None] * ex[:, None, :], psf,
                    np.ones_like(psf), d_s], axis=1).reshape(n, 5, -1)
    var = (f * psf + background + r2).reshape(n, -1)
    return np.einsum("npk,nqk->npq", jac / var[:, None, :], jac)


def flux_for_snr(snr, sigma, background=B_E, r2=R2):
    """F (e-) with F / sqrt(F + 4 pi s^2 (B + r^2)) = snr (the SNR definition above)."""
    nv = 4 * np.pi * sigma ** 2 * (background + r2)
    return 0.5 * (snr ** 2 + np.sqrt(snr ** 4 + 4 * snr ** 2 * nv))


def star_grid(rng, spacing=24, margin=20):
    """Star positions on a square grid with uniform random sub-pixel phases."""
    gy, gx = np.mgrid[margin:H - margin:spacing, margin:W - margin:spacing]
    gx, gy = gx.ravel().astype(float), gy.ravel().astype(float)
    return gx + rng.uniform(-0.5, 0.5, gx.size), gy + rng.uniform(-0.5, 0.5, gy.size)


def match(c, u, v, radius=2.0):
    """Index of the true star nearest each detection and a mask of detections within radius."""
    d = np.hypot(c.u[:, None] - u[None, :], c.v[:, None] - v[None, :])
    j = d.argmin(axis=1)
    return j, d[np.arange(len(c)), j] < radius


def simulate(sigma, snr, frames, seed, **kw):
    """Errors (u, v), true positions and reported sigmas of stars on ``frames`` simulated frames."""
    rng = np.random.default_rng(seed)
    flux = flux_for_snr(snr, sigma)
    out = {k: [] for k in ("du", "dv", "u", "v", "su", "sv")}
    n_true = 0
    for _ in range(frames):
        u, v = star_grid(rng)
        c = extract_centroids(render(u, v, flux, sigma, rng), max_stars=5000, **kw)
        j, ok = match(c, u, v)
        n_true += u.size
        for k, val in (("du", c.u[ok] - u[j[ok]]), ("dv", c.v[ok] - v[j[ok]]), ("u", u[j[ok]]),
                       ("v", v[j[ok]]), ("su", c.sigma_u[ok]), ("sv", c.sigma_v[ok])):
            out[k].append(val)
    out = {k: np.concatenate(val) for k, val in out.items()}
    out["n_true"] = n_true
    out["flux"] = flux
    return out


# ----------------------------------------------------------------------------- the CRB itself


def test_crb_reaches_continuum_limits():
    """The numerical CRB agrees with the textbook continuum limits of a well-sampled Gaussian.

    s = 4 px makes pixelation negligible. Photon-limited (B = r = 0): sigma_u = s / sqrt(F).
    (B = 1e-6 keeps the far pixels' variance finite.) Background-limited (F << B):
    I_uu = F^2 / V * int (dg/dx)^2 = F^2 / (8 pi s^4 V), so sigma_u = sqrt(8 pi) s^2 sqrt(V) / F.
    Pixelation changes these by O(1/(12 s^2)) ~ 0.5 %, inside the 1 % tolerance.
    """
    s, f = 4.0, 1.0e6
    i_p = fisher(f, s, np.array([0.1]), np.array([0.3]), background=1e-6, r2=0.0, h=40)[0]
    assert 1.0 / np.sqrt(i_p[0, 0]) == pytest.approx(s / np.sqrt(f), rel=0.01)
    v_bg, f_faint = 1.0e4, 50.0
    i_b = fisher(f_faint, s, np.array([0.1]), np.array([0.3]), background=v_bg, r2=0.0, h=40)[0]
    expected = np.sqrt(8 * np.pi) * s * s * np.sqrt(v_bg) / f_faint
    assert 1.0 / np.sqrt(i_b[0, 0]) == pytest.approx(expected, rel=0.01)


# ----------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("sigma", [0.7, 1.0, 1.5])
def test_centroid_error_within_1p25_crb_at_snr10(sigma):
    """RMS centroid error <= 1.25 x CRB at SNR 10, PSF sigma fitted, gain known.

    2 frames x 1271 stars at random phases; u and v errors pooled (n ~ 5084). The RMS of n
    Gaussian errors has relative standard error 1/sqrt(2n) = 1.0 %, so the test asserts that the
    3-sigma upper confidence limit of RMS/CRB is <= 1.25, and (sanity) that it does not beat the
    bound by more than 4 standard errors. The bound is sqrt(mean CRB^2) over the true phases.
    """
    r = simulate(sigma, 10.0, frames=2, seed=int(sigma * 10), gain_e_per_adu=1.0)
    assert r["du"].size >= 0.998 * r["n_true"]  # SNR 10 is ~11 sigma on the matched filter
    fm = fisher(r["flux"], sigma, r["u"] - np.round(r["u"]), r["v"] - np.round(r["v"]))
    cov = np.linalg.inv(fm)
    crb_full = np.sqrt(np.mean(np.concatenate([cov[:, 0, 0], cov[:, 1, 1]])))
    crb_single = np.sqrt(np.mean(np.concatenate([1 / fm[:, 0, 0], 1 / fm[:, 1, 1]])))
    assert crb_full == pytest.approx(crb_single, rel=2e-3)  # the cross terms hardly matter
    err = np.concatenate([r["du"], r["dv"]])
    n = err.size
    rms = np.sqrt(np.mean(err ** 2))
    se = 1.0 / np.sqrt(2 * n)
    ratio = rms / crb_full
    print(f"sigma {sigma}: n={n} rms={rms:.4f} px CRB={crb_full:.4f} px ratio={ratio:.3f}")
    assert ratio * (1 + 3 * se) <= 1.25
    assert ratio >= 1 - 4 * se
    # the reported 1-sigma uncertainties: the CRB at the *fitted* F and s, which scatter by
    # ~1/SNR = 10 % at SNR 10, so their RMS tracks the true RMS to within ~15 %
    pred = np.sqrt(np.mean(np.concatenate([r["su"], r["sv"]]) ** 2))
    assert pred / rms == pytest.approx(1.0, abs=0.15)


def test_centroid_error_without_gain_background_limited():
    """Without the gain the weights ignore the star's shot noise: still <= 1.25 CRB at SNR 10
    when the background dominates (B = 400 e-, peak ~ 25 e-/pixel); same statistics as above."""
    rng = np.random.default_rng(5)
    sigma, bg = 1.0, 400.0
    flux = flux_for_snr(10.0, sigma, background=bg)
    errs, us, vs = [], [], []
    for _ in range(2):
        u, v = star_grid(rng)
        c = extract_centroids(render(u, v, flux, sigma, rng, background=bg), max_stars=5000)
        j, ok = match(c, u, v)
        errs += [c.u[ok] - u[j[ok]], c.v[ok] - v[j[ok]]]
        us.append(u[j[ok]])
        vs.append(v[j[ok]])
    u, v = np.concatenate(us), np.concatenate(vs)
    cov = np.linalg.inv(fisher(flux, sigma, u - np.round(u), v - np.round(v), background=bg))
    crb = np.sqrt(np.mean(np.concatenate([cov[:, 0, 0], cov[:, 1, 1]])))
    err = np.concatenate(errs)
    ratio = np.sqrt(np.mean(err ** 2)) / crb
    print(f"no gain: ratio={ratio:.3f} n={err.size}")
    assert ratio * (1 + 3 / np.sqrt(2 * err.size)) <= 1.25


@pytest.mark.parametrize("sigma", [0.7, 1.0, 1.5])
def test_no_pixel_phase_bias(sigma):
    """Mean error in each of 10 sub-pixel phase bins is <= 0.01 px, in u and in v.

    At SNR 100 the error is ~0.2 CRB_10 (0.02-0.045 px); with ~250 stars a bin the standard
    error of a bin mean is <= 0.003 px, and the test checks 0.01 px > 4 standard errors so a
    bias of 0.01 px could not hide in the noise.
    """
    r = simulate(sigma, 100.0, frames=2, seed=100 + int(sigma * 10), gain_e_per_adu=1.0)
    worst = 0.0
    for err, pos in ((r["du"], r["u"]), (r["dv"], r["v"])):
        phase = pos - np.round(pos)
        bins = np.clip(((phase + 0.5) * 10).astype(int), 0, 9)
        for b in range(10):
            e = err[bins == b]
            se = e.std(ddof=1) / np.sqrt(e.size)
            assert 0.01 > 4 * se, f"bin {b}: too few trials ({e.size}) for the test"
            assert abs(e.mean()) <= 0.01, f"sigma {sigma} bin {b}: bias {e.mean():.4f} px"
            worst = max(worst, abs(e.mean()))
    print(f"sigma {sigma}: largest phase-bin bias {worst:.4f} px")


def test_fixed_psf_sigma_matches_crb():
    """With psf_sigma given (s fixed, 4 parameters) the error is also <= 1.25 CRB at SNR 10."""
    r = simulate(1.2, 10.0, frames=1, seed=77, gain_e_per_adu=1.0, psf_sigma=1.2)
    fm = fisher(r["flux"], 1.2, r["u"] - np.round(r["u"]), r["v"] - np.round(r["v"]))
    cov = np.linalg.inv(fm[:, :4, :4])
    crb = np.sqrt(np.mean(np.concatenate([cov[:, 0, 0], cov[:, 1, 1]])))
    err = np.concatenate([r["du"], r["dv"]])
    ratio = np.sqrt(np.mean(err ** 2)) / crb
    assert r["du"].size >= 0.998 * r["n_true"]
    assert ratio * (1 + 3 / np.sqrt(2 * err.size)) <= 1.25


def test_stars_at_the_frame_edges():
    """Stars 0.3-3 px from an edge: found, and each error within 5 reported sigmas
    (a 5-sigma excursion has probability 6e-7 per star)."""
    rng = np.random.default_rng(11)
    u = np.array([0.6, 1.8, 3.1, W - 1.4, W - 2.9, 300.2, 500.7, 2.2, W - 2.4])
    v = np.array([300.3, 100.6, 500.2, 200.5, 600.1, 0.8, H - 1.5, 1.9, H - 2.2])
    frame = render(u, v, flux_for_snr(60.0, 1.0), 1.0, rng)
    c = extract_centroids(frame, gain_e_per_adu=1.0)
    j, ok = match(c, u, v)
    j = j[ok]
    assert len(set(j)) == u.size == j.size
    assert np.all(np.abs(c.u[ok] - u[j]) <= 5 * c.sigma_u[ok])
    assert np.all(np.abs(c.v[ok] - v[j]) <= 5 * c.sigma_v[ok])


# ----------------------------------------------------------------------------- detection


def test_background_and_noise_estimates():
    """Noise map within 1 % and background within 0.02 sigma on flat Poisson + read noise
    frames, 16-bit and 12-bit-in-16 (steps of 16 ADU); a linear gradient is followed to the
    edges (rms error < 0.1 sigma).

    The frame medians of the maps have standard errors ~0.15 % (noise) and ~0.002 sigma
    (level) over 768 cells, so the tolerances are > 5 standard errors.
    """
    rng = np.random.default_rng(3)
    frame = render([], [], 0.0, 1.0, rng)
    m = estimate_background(frame)
    true_sigma = np.sqrt(B_E + R2)
    assert np.median(m.noise) == pytest.approx(true_sigma, rel=0.01)
    assert abs(np.median(m.level) - (B_E + OFFSET)) < 0.02 * true_sigma
    packed = (np.round(rng.normal(3000.0, 120.0, (H, W)) / 16) * 16).astype(np.uint16)
    mp = estimate_background(packed)
    assert np.median(mp.noise) == pytest.approx(np.sqrt(120.0 ** 2 + 16.0 ** 2 / 12), rel=0.01)
    yy, xx = np.mgrid[:H, :W]
    slope = 500.0 + 0.3 * xx + 0.2 * yy
    grad = np.round(rng.normal(slope, 10.0)).astype(np.uint16)
    err = estimate_background(grad).full() - slope
    assert np.sqrt(np.mean(err ** 2)) < 0.1 * 10.0


def euler_expectation(t, sigma_f=1.0, area=H * W):
    """Expected number of maxima above t of white noise smoothed by a Gaussian of sigma_f px:
    the expected Euler characteristic A lambda t exp(-t^2/2) / (2 pi)^1.5, lambda = 1/(2 sigma_f^2)."""
    return area / (2 * sigma_f ** 2) * t * np.exp(-t * t / 2) / (2 * np.pi) ** 1.5


def test_false_detections_on_pure_noise():
    """Detections on star-free frames do not exceed the rate the threshold implies.

    Expected counts from the Euler characteristic (an upper bound on the pixel lattice, where
    there are fewer maxima): t = 5: 0.47 a frame; t = 4: 33.5 a frame. Over 6 frames the count
    must stay below the Poisson 4-sigma upper limit of that expectation. At t = 4 it must also
    exceed 0.5 x the expectation (the lattice gives ~0.75 x): a noise over-estimated by 4 %
    moves the threshold to 4.16 and multiplies the count by 1.04 exp(-(4.16^2 - 16) / 2) = 0.54,
    to ~0.41 x, and fails.
    """
    rng = np.random.default_rng(21)
    frames = [render([], [], 0.0, 1.0, rng) for _ in range(6)]
    for t in (5.0, 4.0):
        n = sum(len(extract_centroids(f, sigma_threshold=t, max_stars=10000)) for f in frames)
        expected = 6 * euler_expectation(t)
        print(f"t={t}: {n} detections on 6 noise frames, expected <= {expected:.1f}")
        assert n <= expected + 4 * np.sqrt(expected) + 1
        if t == 4.0:
            assert n >= 0.5 * expected


def test_detection_completeness_at_snr8():
    """At SNR 8 (sigma 1 px: matched-filter significance 7.5 at the worst phase, 8.5 centred)
    at least 98 % of the stars are found.

    The significance of a star of flux F at the smoothed peak is F sum(K PSF) / (noise sqrt(sum
    K^2)) with K the documented 5x5 Gaussian (sigma_f = 1, cut at 2 sigma); its noise is ~1.
    The test computes, for every true star, the probability Phi(mean - 5) that its nearest-pixel
    significance exceeds 5 (a lower bound: the local maximum can only be higher) and asserts
    the found count is >= the expected count minus 4 binomial standard deviations.
    """
    rng = np.random.default_rng(8)
    sigma, snr = 1.0, 8.0
    flux = flux_for_snr(snr, sigma)
    u, v = star_grid(rng)
    c = extract_centroids(render(u, v, flux, sigma, rng), max_stars=5000, gain_e_per_adu=1.0)
    j, ok = match(c, u, v)
    found = len(set(j[ok]))
    x = np.arange(-2, 3, dtype=float)
    k1 = np.exp(-x * x / 2)
    k1 /= k1.sum()
    pu, pv = u - np.round(u), v - np.round(v)
    ex = pixel_gauss(x, pu, np.full(u.size, sigma))[0]
    ey = pixel_gauss(x, pv, np.full(u.size, sigma))[0]
    mean_sig = flux * (ex @ k1) * (ey @ k1) / (np.sqrt(B_E + R2) * np.sum(k1 ** 2))
    p = ndtr(mean_sig - 5.0)
    expected, sd = p.sum(), np.sqrt(np.sum(p * (1 - p)))
    print(f"SNR {snr}: found {found}/{u.size}, lower-bound expectation {expected:.1f}")
    assert found >= expected - 4 * sd - 1
    assert found >= 0.98 * u.size


def test_hot_pixels_and_single_pixel_events_rejected():
    """~290 hot pixels / cosmic-ray hits (single pixels, 20 sigma up to saturation) are all
    rejected, while 60 stars of the sharpest allowed PSF (sigma 0.5 px, peak >= 20 sigma) are
    all kept: either is misread with probability Phi(-0.115 * 20 / 0.513) = 4e-6 (module
    docstring), so none of ~350 should be."""
    rng = np.random.default_rng(13)
    noise = np.sqrt(B_E + R2)
    su, sv = rng.uniform(30, W - 30, 60), rng.uniform(30, H - 30, 60)
    e0 = 2 * ndtr(1.0) - 1  # centred pixel fraction of a sigma 0.5 Gaussian, one axis
    star_flux = 40 * noise / e0 ** 2  # centred peak 40 sigma; >= 20 sigma at any phase
    hr = rng.integers(10, H - 10, 300)
    hc = rng.integers(10, W - 10, 300)
    far = np.hypot(hc[:, None] - su[None, :], hr[:, None] - sv[None, :]).min(axis=1) > 8
    apart = np.triu(np.hypot(hc[:, None] - hc[None, :], hr[:, None] - hr[None, :]) < 4, k=1)
    far &= ~apart.any(axis=0)  # single-pixel events, not pairs
    hr, hc = hr[far], hc[far]
    amp = np.exp(rng.uniform(np.log(20 * noise), np.log(70000.0), hr.size))
    frame = render(su, sv, star_flux, 0.5, rng, hot=(hr, hc, amp))
    c = extract_centroids(frame, max_stars=1000)
    near_hot = np.hypot(c.u[:, None] - hc[None, :], c.v[:, None] - hr[None, :]).min(axis=1) < 1.5
    assert not near_hot.any(), f"{near_hot.sum()} hot pixels reported as stars"
    j, ok = match(c, su, sv)
    assert len(set(j[ok])) == su.size
    assert c.n_rejected_hot >= hr.size


def test_saturated_stars_flagged_and_fitted_on_their_wings():
    """12-bit data in 16-bit words: the default saturation level is 65520; stars that clip are
    flagged (and only they), and their centroids, fitted on the unsaturated wings, stay within
    0.05 px (the wings of a 2e6-ADU star carry thousands of sigma)."""
    rng = np.random.default_rng(17)
    n = 24
    u = 60 + 38 * np.arange(n) + rng.uniform(-0.5, 0.5, n)
    v = 384 + rng.uniform(-0.5, 0.5, n) + 120 * (np.arange(n) % 3 - 1)
    flux = np.where(np.arange(n) % 2 == 0, 2.0e6, 3.0e4)  # peaks ~2.8e5 (clipped) and ~4e3 ADU
    mu = np.full((H, W), 3000.0)
    for ui, vi, fi in zip(u, v, flux):
        xs, ys = np.arange(int(ui) - 12, int(ui) + 13), np.arange(int(vi) - 12, int(vi) + 13)
        ex = pixel_gauss(xs, np.array(ui), np.array(1.0))[0]
        ey = pixel_gauss(ys, np.array(vi), np.array(1.0))[0]
        mu[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1] += fi * np.outer(ey, ex)
    data = rng.normal(mu, np.sqrt(120.0 ** 2 + mu - 3000.0))
    frame = (np.clip(np.round(data / 16), 0, 4095) * 16).astype(np.uint16)
    c = extract_centroids(frame)
    assert c.saturation_level == 65520.0
    j, ok = match(c, u, v)
    j = j[ok]
    assert j.size == n and len(set(j)) == n
    bright = flux[j] > 1e6
    sat, nsat = c.saturated[ok], c.nsat[ok]
    assert np.all(sat[bright]) and not np.any(sat[~bright])
    assert np.all(nsat[bright] > 0)
    assert np.max(np.hypot(c.u[ok] - u[j], c.v[ok] - v[j])[bright]) < 0.05
    assert 0 < c.saturated_fraction < 0.01


def test_saturation_defaults_and_override():
    """Default levels: packed 12-bit 65520, plain uint16 65535, uint8 255; float has none; a
    given level (e.g. 4095 for 12-bit data in the low bits) is used as such."""
    from hil.centroid import default_saturation

    rng = np.random.default_rng(2)
    plain = rng.integers(1000, 1100, (64, 64)).astype(np.uint16)
    assert default_saturation(plain) == 65535.0
    assert default_saturation((plain // 16 * 16).astype(np.uint16)) == 65520.0
    assert default_saturation(plain.astype(np.uint8)) == 255.0
    assert default_saturation(plain.astype(np.float32)) == np.inf
    low12 = render([40.3], [30.6], 3.0e5, 1.0, rng, shape=(64, 80), offset=0.0)
    low12 = np.minimum(low12, 4095).astype(np.uint16)
    c = extract_centroids(low12, saturation=4095)
    assert len(c) == 1 and c.saturated[0] and c.saturation_level == 4095.0


def test_blank_and_uniformly_saturated_frames_give_no_stars():
    """All-zero, all-65535, all-65520 and constant float frames: zero stars, a status, no crash."""
    cases = {"blank": [np.zeros((H, W), np.uint16), np.full((100, 120), 7.5)],
             "saturated": [np.full((H, W), 65535, np.uint16), np.full((H, W), 65520, np.uint16)]}
    for status, frames in cases.items():
        for frame in frames:
            c = extract_centroids(frame)
            assert len(c) == 0 and c.status == status
            assert len(extract_centroids_near(frame, [[50.0, 50.0]], 5.0)) == 0
    assert extract_centroids(np.full((H, W), 65535, np.uint16)).saturated_fraction == 1.0
    c = extract_centroids(render([], [], 0.0, 1.0, np.random.default_rng(1)), sigma_threshold=8)
    assert len(c) == 0 and c.status == "no_stars" and c.u.dtype == np.float64


@pytest.mark.parametrize("frame, words", [
    (np.zeros((10, 64, 64), np.uint16), "2-D"),
    (np.zeros(64, np.uint16), "2-D"),
    (np.zeros((0, 64), np.uint16), "empty"),
    (np.zeros((64, 64), bool), "dtype"),
    (np.zeros((64, 64), complex), "dtype"),
    (np.array([["a"] * 64] * 64), "dtype"),
    (np.zeros((8, 640), np.uint16), "too small"),
    (np.where(np.eye(64) > 0, np.nan, 1.0), "NaN"),
    (None, "None"),
])
def test_bad_frames_raise_centroid_error(frame, words):
    """Wrong ndim, dtype, size, NaN or None: CentroidError (a ValueError) saying what is wrong."""
    with pytest.raises(CentroidError, match=words) as info:
        extract_centroids(frame)
    assert isinstance(info.value, ValueError)
    with pytest.raises(CentroidError):
        extract_centroids_near(frame, [[10.0, 10.0]], 4.0)


@pytest.mark.parametrize("kwargs, words", [
    ({"sigma_threshold": -1.0}, "sigma_threshold"),
    ({"sigma_threshold": float("nan")}, "sigma_threshold"),
    ({"max_stars": 0}, "max_stars"),
    ({"psf_sigma": 0.1}, "psf_sigma"),
    ({"gain_e_per_adu": 0.0}, "gain"),
    ({"saturation": -5.0}, "saturation"),
])
def test_bad_options_raise_centroid_error(kwargs, words):
    """Out-of-range keyword arguments are refused with the argument's name in the message."""
    with pytest.raises(CentroidError, match=words):
        extract_centroids(np.zeros((64, 64), np.uint16), **kwargs)


@pytest.mark.parametrize("pred, radius, words", [
    (np.zeros((3, 3)), 5.0, "shape"),
    ([[1.0, np.nan]], 5.0, "NaN"),
    ([[1.0, 2.0]], 0.0, "radius"),
    ("abc", 5.0, "numeric"),
])
def test_bad_predictions_raise_centroid_error(pred, radius, words):
    """Tracking mode refuses malformed predictions and radii."""
    with pytest.raises(CentroidError, match=words):
        extract_centroids_near(np.zeros((64, 64), np.uint16), pred, radius)


def test_sorted_by_flux_and_capped_at_max_stars():
    """Stars come brightest first and max_stars keeps the brightest ones."""
    rng = np.random.default_rng(4)
    u, v = rng.uniform(40, W - 40, 30), rng.uniform(40, H - 40, 30)
    flux = np.geomspace(2.0e3, 2.0e5, 30)
    frame = render(u, v, flux, 1.0, rng)
    c = extract_centroids(frame, max_stars=100)
    assert np.all(np.diff(c.flux) <= 0)
    j, ok = match(c, u, v)
    assert len(set(j[ok])) == 30 and (~ok).sum() <= 3  # noise maxima: 0.47 expected a frame
    top = extract_centroids(frame, max_stars=10)
    jt, okt = match(top, u, v)
    assert len(top) == 10 and okt.all() and set(jt) == set(range(20, 30))
    # the fitted flux against the truth: within 5 sigma = 5 sqrt(F + 4 pi s^2 V) (the SNR's
    # denominator) plus 1 % (the finite window misses ~0.1 % of the flux)
    f_true = flux[j[ok]]
    tol = 5 * np.sqrt(f_true + 4 * np.pi * (B_E + R2)) + 0.01 * f_true
    assert np.all(np.abs(c.flux[ok] - f_true) < tol)


# ----------------------------------------------------------------------------- tracking mode


def test_tracking_mode_finds_the_predicted_stars():
    """Predictions off by up to 3 px with radius 5 px: every star is found for its own
    prediction and agrees with the full-frame centroid to 0.3 reported sigma (the two modes
    differ only in their background estimates, which the fit refines); empty windows and a
    hot pixel give nothing."""
    rng = np.random.default_rng(9)
    n = 25
    u, v = rng.uniform(30, W - 30, n), rng.uniform(30, H - 30, n)
    keep = np.hypot(u[:, None] - u[None, :], v[:, None] - v[None, :]) + 100 * np.eye(n) > 20
    sel = keep.all(axis=1)
    u, v = u[sel], v[sel]
    hot = (np.array([50]), np.array([60]), np.array([4000.0]))  # row, column, ADU
    frame = render(u, v, flux_for_snr(40.0, 1.0), 1.0, rng, hot=hot)
    full = extract_centroids(frame, gain_e_per_adu=1.0)
    pred = np.column_stack([u, v]) + rng.uniform(-3, 3, (u.size, 2)) / np.sqrt(2)
    extra = np.array([[900.0, 700.0], [60.0, 50.0]])  # empty sky and the hot pixel
    c = extract_centroids_near(frame, np.vstack([pred, extra]), 5.0, gain_e_per_adu=1.0)
    assert len(c) == u.size
    assert set(c.prediction) == set(range(u.size))
    assert np.all(np.hypot(c.u - u[c.prediction], c.v - v[c.prediction]) < 5 * c.sigma_u + 0.1)
    jf, okf = match(full, u, v)
    lookup = {j: i for i, (j, ok) in enumerate(zip(jf, okf)) if ok}
    idx = np.array([lookup[p] for p in c.prediction])
    assert np.all(np.abs(c.u - full.u[idx]) < 0.3 * c.sigma_u)
    assert np.all(np.abs(c.v - full.v[idx]) < 0.3 * c.sigma_v)
    assert np.all(np.diff(c.flux) <= 0)
    assert len(extract_centroids_near(frame, np.zeros((0, 2)), 5.0)) == 0


# ----------------------------------------------------------------------------- tracking: many frames


def packed_12bit(frame16: np.ndarray) -> np.ndarray:
    """A uint16 frame turned into 12-bit data in the top bits (multiples of 16, <= 65520)."""
    return (np.minimum(frame16 // 16, 4095) * 16).astype(np.uint16)


def tracking_scene(rng):
    """Three frames unlike each other, with predictions (N_i, 2) px offset by up to 3 px from
    the true positions (also returned, (N_i, 2) px):
    16-bit with PSF sigma 0.8 px; 12-bit packed, sigma 1.4 px, with two saturated stars (so
    fit windows of 5, 7 and > 8 px half-size meet in one call) and a hot pixel; sigma 1.0 px
    with stars 2-6 px from the edges (search boxes partly off the frame). The last prediction
    of the 12-bit frame is on its hot pixel, that of the third frame on empty sky."""
    frames, preds, truths = [], [], []
    for sigma, n in ((0.8, 12), (1.4, 10), (1.0, 8)):
        u, v = rng.uniform(40, W - 40, n), rng.uniform(40, H - 40, n)
        if sigma == 1.0:
            u[:4] = [2.3, W - 3.1, 400.2, 610.7]
            v[:4] = [300.4, 200.6, 5.2, H - 6.1]
        flux = np.full(n, flux_for_snr(40.0, sigma))
        if sigma == 1.4:
            flux[:2] = 2.0e6  # peak ~1.6e5 e-: clipped to 65520
        hot = (np.array([100]), np.array([100]), np.array([3000.0])) if sigma == 1.4 else None
        frame = render(u, v, flux, sigma, rng, hot=hot)
        frames.append(packed_12bit(frame) if sigma == 1.4 else frame)
        pred = np.column_stack([u, v]) + rng.uniform(-3, 3, (n, 2)) / np.sqrt(2)
        if sigma == 1.0:
            pred = np.vstack([pred, [[900.0, 700.0]]])  # empty sky
        if sigma == 1.4:
            pred = np.vstack([pred, [[100.0, 100.0]]])  # on the hot pixel
        preds.append(pred)
        truths.append(np.column_stack([u, v]))
    return frames, preds, truths


@pytest.mark.parametrize("kwargs", [{}, {"gain_e_per_adu": 1.0}, {"psf_sigma": 1.1}])
def test_near_many_equals_near_frame_by_frame(kwargs):
    """extract_centroids_near_many over three different frames gives, for each, what
    extract_centroids_near gives for that frame alone: the same stars, positions to 1e-9 px and
    every other value to 1e-9 relative (the brief's requirement; the only difference is the
    composition of the vectorised batch, i.e. rounding and zero-weight padding of the smaller
    fit windows, measured <= 2e-11), and the same frame-level values; a blank frame and an
    empty prediction list come back empty in place."""
    rng = np.random.default_rng(31)
    frames, preds, _ = tracking_scene(rng)
    frames.insert(1, np.zeros((H, W), np.uint16))
    preds.insert(1, preds[0][:3])
    frames.append(frames[0])
    preds.append(np.zeros((0, 2)))
    many = extract_centroids_near_many(frames, preds, 8.0, **kwargs)
    assert len(many) == len(frames)
    assert many[1].status == "blank" and len(many[1]) == 0
    assert many[-1].status == "no_stars" and len(many[-1]) == 0
    assert any(many[2].saturated) and all(len(c) >= 6 for c in many[:1] + many[2:4])
    for frame, pred, m in zip(frames, preds, many):
        one = extract_centroids_near(frame, pred, 8.0, **kwargs)
        assert len(one) == len(m)
        for name in ("prediction", "npix", "nsat", "saturated"):
            assert np.array_equal(getattr(one, name), getattr(m, name)), name
        assert np.all(np.abs(one.u - m.u) <= 1e-9) and np.all(np.abs(one.v - m.v) <= 1e-9)
        for name in ("sigma_u", "sigma_v", "flux", "peak", "background", "noise", "snr",
                     "significance", "psf_sigma"):
            assert np.allclose(getattr(one, name), getattr(m, name), rtol=1e-9, atol=0), name
        for name in ("saturation_level", "saturated_fraction", "status", "n_candidates",
                     "n_rejected_hot"):
            assert getattr(one, name) == getattr(m, name), name
    assert extract_centroids_near_many([], [], 8.0) == []


@pytest.mark.parametrize("kwargs", [{}, {"gain_e_per_adu": 1.0}, {"psf_sigma": 1.1}])
def test_full_frame_many_equals_one_frame_at_a_time(kwargs):
    """extract_centroids_many over different frames (PSF sigmas 0.8-1.4 px, so different fit
    windows; saturated stars, a hot pixel, stars 2-6 px from the edges; a blank frame) gives,
    for each, exactly what extract_centroids gives for that frame alone: each frame's stars stop
    together in the shared vectorised fit, as in a fit of the frame alone, and every value is
    computed by the same elementwise and per-window operations, so nothing differs, not even by
    rounding."""
    rng = np.random.default_rng(33)
    frames, _, _ = tracking_scene(rng)
    frames.insert(1, np.zeros((H, W), np.uint16))
    many = extract_centroids_many(frames, max_stars=20, **kwargs)
    assert len(many) == len(frames) and many[1].status == "blank" and len(many[1]) == 0
    assert any(many[2].saturated) and all(len(c) >= 6 for c in many[:1] + many[2:])
    for frame, m in zip(frames, many):
        one = extract_centroids(frame, max_stars=20, **kwargs)
        for name in ("u", "v", "sigma_u", "sigma_v", "flux", "peak", "background", "noise", "snr",
                     "significance", "psf_sigma", "npix", "nsat", "saturated", "prediction"):
            assert np.array_equal(getattr(one, name), getattr(m, name)), name
        for name in ("saturation_level", "saturated_fraction", "status", "n_candidates",
                     "n_rejected_hot"):
            assert getattr(one, name) == getattr(m, name), name
    assert extract_centroids_many([]) == []


def test_near_many_finds_the_stars():
    """Every star of the three-frame scene (saturated ones and those 2-6 px from an edge
    included) is found for its own prediction, within 5 reported sigmas + 0.05 px of the truth
    (5 sigma: probability 6e-7 a star; 0.05 px covers a saturated star fitted on its wings, as
    in the saturation test); nothing is found on the hot pixel or the empty-sky prediction."""
    frames, preds, truths = tracking_scene(np.random.default_rng(32))
    for c, truth in zip(extract_centroids_near_many(frames, preds, 8.0, gain_e_per_adu=1.0), truths):
        assert set(c.prediction) == set(range(truth.shape[0]))
        du, dv = c.u - truth[c.prediction, 0], c.v - truth[c.prediction, 1]
        assert np.all(np.abs(du) <= 5 * c.sigma_u + 0.05) and np.all(np.abs(dv) <= 5 * c.sigma_v + 0.05)


class _FullyConverged:
    """While active, tracking fits iterate up to 300 steps, down to steps of 1e-9 px and 1e-12
    standard errors (the acceptance checks keep their usual limits)."""

    def __init__(self, monkeypatch):
        inner = psf_fit._iterate_per_star

        def iterate(model, par, ok, iterations):
            limits = psf_fit.CONVERGED_PX, psf_fit.STEP_CHI2
            psf_fit.CONVERGED_PX, psf_fit.STEP_CHI2 = 1e-9, 1e-24
            try:
                return inner(model, par, ok, 300)
            finally:
                psf_fit.CONVERGED_PX, psf_fit.STEP_CHI2 = limits

        monkeypatch.setattr(psf_fit, "_iterate_per_star", iterate)


@pytest.mark.parametrize("snr, gain", [(10.0, None), (10.0, 1.0), (300.0, None), (300.0, 1.0)])
def test_tracking_fit_stops_close_to_full_convergence(snr, gain, monkeypatch):
    """Per-star stopping leaves each star within 0.25 of its reported sigma of the fully
    converged fit, and its sigma_u within 5 %.

    The last step is below 0.1 standard error (STEP_CHI2 = 0.01) and, with the fit's slowest
    convergence (successive steps shrinking by >= 0.6; measured 0.5 for bright stars fitted
    without the gain), everything still to go adds at most 0.1 * 0.6 / (1 - 0.6) = 0.15: 0.25 in
    all. The covariance is the one before that last step: a 0.1 standard-error change of s, with
    sigma_s / s <= 0.12 at SNR 10 and d ln A_uu / d ln s ~ 4, moves sigma_u by <= 2.5 %. (Measured:
    0.13 sigma and 1.6 %, as the full-frame joint stopping's 0.11 and 1.5 %.)"""
    rng = np.random.default_rng(int(snr) + (1 if gain else 0))
    u, v = star_grid(rng, spacing=40)
    frame = render(u, v, flux_for_snr(snr, 1.0), 1.0, rng)
    pred = np.column_stack([u, v]) + rng.uniform(-2, 2, (u.size, 2))
    c = extract_centroids_near(frame, pred, 6.0, gain_e_per_adu=gain)
    with monkeypatch.context() as m:
        _FullyConverged(m)
        ref = extract_centroids_near(frame, pred, 6.0, gain_e_per_adu=gain)
    assert len(c) == len(ref) >= 0.99 * u.size
    a, b = np.argsort(c.prediction), np.argsort(ref.prediction)
    assert np.array_equal(c.prediction[a], ref.prediction[b])
    off = np.hypot(c.u[a] - ref.u[b], c.v[a] - ref.v[b]) / ref.sigma_u[b]
    print(f"SNR {snr} gain {gain}: max offset {off.max():.3f} sigma, "
          f"sigma_u {np.max(np.abs(c.sigma_u[a] / ref.sigma_u[b] - 1)):.4f}")
    assert off.max() <= 0.25
    assert np.all(np.abs(c.sigma_u[a] / ref.sigma_u[b] - 1) <= 0.05)


def _sampled_and_full(frame):
    """(tracking frame values, full-frame values): saturation level, data step, status and
    saturated fraction from the strided sample and from the full-frame passes."""
    t = tracking._TrackFrame(frame, np.zeros((0, 2)), None)
    p = centroid_frame._Prepared(frame, None, convert=False)
    return ((t.sat, t.quantum, t.level["status"], t.level["saturated_fraction"]),
            (p.sat, p.quantum, p.level["status"], p.level["saturated_fraction"]))


@pytest.mark.parametrize("dtype", [np.uint16, np.uint8])
def test_box_stats_compiled_sums_equal_the_numpy_path(dtype, monkeypatch):
    """The compiled clipped sums of the search boxes (8/16-bit unsigned) give the same
    background and noise, bit for bit, as the numpy path: full boxes, boxes with unusable
    pixels, an empty one, stars and clipped pixels in them, two data steps."""
    rng = np.random.default_rng(8)
    top = np.iinfo(dtype).max
    n, s = 12, 21
    raw = rng.normal(0.3 * top, 0.02 * top, (n, s, s))
    raw[rng.random((n, s, s)) < 0.03] = top  # stars and clipped pixels
    raw = np.clip(np.round(raw), 0, top).astype(dtype)
    valid = np.ones((n, s, s), bool)
    valid[3, :, :8] = False
    valid[5, :4] = False
    valid[7] = False  # an empty box
    full = valid.all(axis=(1, 2))
    quantum = np.where(np.arange(n) % 2, 1.0, 16.0)
    frame_of = np.arange(n) % 3
    used, compiled = [], tracking._clipped_sums_compiled
    monkeypatch.setattr(tracking, "_clipped_sums_compiled", lambda *a: used.append(compiled(*a)) or used[-1])
    got = tracking._box_stats(raw, valid, full, quantum, frame_of, 3)
    assert used and used[0] is not None  # the compiled path was taken
    monkeypatch.setattr(tracking, "_clipped_sums_compiled", lambda *a: None)
    want = tracking._box_stats(raw, valid, full, quantum, frame_of, 3)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


def test_tracking_frame_values_from_the_sample():
    """Saturation level, data step and status in tracking mode (from the sample frame[::7, ::5])
    equal those of the full-frame passes on 16-bit, 12-bit-in-16, uint8 and float frames, blank
    and saturated ones, and frames just either side of the 99.9 % "saturated" limit - also one
    whose unsaturated pixels all lie on the sample lattice, the sample's worst case. The
    saturated fraction is exact except on "ok" frames, where it is the sample's: within 4
    binomial standard errors sqrt(f (1 - f) / n) (+ 1 / n) of the frame's."""
    rng = np.random.default_rng(41)
    u, v = rng.uniform(30, W - 30, 20), rng.uniform(30, H - 30, 20)
    stars = render(u, v, np.geomspace(1e4, 3e7, 20), 1.2, rng)  # the brightest clip at 65535
    cases = {"16-bit": stars, "12-bit": packed_12bit(stars), "uint8": (stars // 257).astype(np.uint8),
             "float": stars.astype(np.float32) * 0.01, "zeros": np.zeros((H, W), np.uint16),
             "65535": np.full((H, W), 65535, np.uint16), "65520": np.full((H, W), 65520, np.uint16),
             "7.5": np.full((100, 120), 7.5)}
    for frac in (0.9995, 0.998):
        f = np.full((H, W), 65535, np.uint16)
        f.ravel()[rng.choice(H * W, int(round((1 - frac) * H * W)), replace=False)] = 1000
        cases[f"sat {frac}"] = f
    lattice = np.full((H, W), 65535, np.uint16)
    rows, cols = np.nonzero(np.ones((H, W), bool)[::7, ::5])
    pick = rng.choice(rows.size, 700, replace=False)  # 700 < 0.1 % of the frame, 3 % of the sample
    lattice[rows[pick] * 7, cols[pick] * 5] = 1000
    cases["lattice"] = lattice
    n_sample = centroid_frame._packing_sample(stars).size
    expected = {"zeros": "blank", "7.5": "blank", "65535": "saturated", "65520": "saturated",
                "sat 0.9995": "saturated", "sat 0.998": "ok", "lattice": "saturated"}
    for name, frame in cases.items():
        (s_sat, s_q, s_status, s_frac), (f_sat, f_q, f_status, f_frac) = _sampled_and_full(frame)
        assert (s_sat, s_q, s_status) == (f_sat, f_q, f_status), name
        assert f_status == expected.get(name, "ok"), name
        if s_status != "ok" or f_frac == 0.0:
            assert s_frac == f_frac, name
        else:
            tol = 4 * np.sqrt(f_frac * (1 - f_frac) / n_sample) + 1.0 / n_sample
            assert abs(s_frac - f_frac) <= tol, name
        near = extract_centroids_near(frame, [[50.0, 50.0]], 5.0)
        assert near.status in (f_status, "no_stars") and near.saturation_level == f_sat, name
    assert _sampled_and_full(cases["12-bit"])[0][:2] == (65520.0, 16.0)
    assert _sampled_and_full(cases["16-bit"])[0][:2] == (65535.0, 1.0)
    assert 0 < _sampled_and_full(cases["16-bit"])[1][3] < 0.01  # the test has saturated stars


@pytest.mark.parametrize("frames, preds, words", [
    ([np.zeros((64, 64), np.uint16)] * 2, [np.zeros((1, 2))], "2 frames but 1"),
    (np.zeros((64, 64), np.uint16), [np.zeros((1, 2))], "list of 2-D frames"),
    ([np.zeros((64, 64), np.uint16), np.zeros(64)], [np.zeros((1, 2))] * 2, r"frames\[1\].*2-D"),
    ([np.zeros((64, 64), np.uint16)] * 2, [np.zeros((1, 2)), np.zeros((1, 3))], r"frames\[1\].*shape"),
    (5, [], "lists"),
    ([], [], "radius"),
])
def test_near_many_bad_input(frames, preds, words):
    """Mismatched lists, a bare frame, a bad frame or prediction array (named by its index) and
    a bad radius (even with no frames) raise CentroidError."""
    with pytest.raises(CentroidError, match=words):
        extract_centroids_near_many(frames, preds, 0.0 if words == "radius" else 5.0)


# ----------------------------------------------------------------------------- real frames


@pytest.fixture(scope="module")
def tetra3_results():
    """Frames and full-depth extractions of the eight ESA tetra3 frames."""
    tifffile = pytest.importorskip("tifffile")
    if len(TETRA3) != 8:
        pytest.skip(TETRA3_MISSING)
    frames = [tifffile.imread(f) for f in TETRA3]
    return frames, [extract_centroids(f, max_stars=1000) for f in frames]


def test_real_frames_star_counts(tetra3_results):
    """Each real frame yields a plausible star field.

    Counted once (this implementation, threshold 5): SNR > 10 stars per frame were
    66, 52, 181, 180, 86, 79, 261, 203 - 11.4 deg fields at 35 mm f/1.9. The lower bound,
    0.75 x the smallest count = 39, leaves room for changes in the algorithm but not for losing
    a quarter of the stars. Fitted PSF sigma: 0.4-0.9 px (a sharp, under-sampled lens).
    """
    frames, results = tetra3_results
    counts = [int(np.sum(c.snr > 10)) for c in results]
    print("SNR>10 stars per frame:", counts)
    assert min(counts) >= 39
    for frame, c in zip(frames, results):
        assert frame.shape == (768, 1024) and c.saturation_level == 65520.0
        assert 0.4 <= np.median(c.psf_sigma[c.snr > 10]) <= 0.9
        assert np.all(np.diff(c.flux) <= 0) and np.all(np.isfinite(c.sigma_u))


def test_real_frames_no_hot_pixel_detections(tetra3_results):
    """No detection is a hot pixel: pixels more than 8 noise sigma above the background at the
    same place in >= 5 of the 8 frames (different fields of view, so not stars) are the sensor's
    hot pixels; detections on them may only be the faint ones the hot-pixel test cannot tell
    from a sharp star.

    For each such pixel instance the chance to pass the test is Phi(-0.115 peak/(0.513 noise))
    (module docstring); the count of detections on them must stay below that expectation + 3 of
    its Poisson sigmas + 1, and none may be brighter than 20 noise sigma.
    """
    frames, results = tetra3_results
    seen = Counter()
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    for frame in frames:
        level, noise = estimate_background(frame).at(uu, vv)
        z = (frame - level) / noise
        r, col = np.nonzero(z > 8.0)
        seen.update(zip(col.tolist(), r.tolist()))
    hot = np.array([k for k, n in seen.items() if n >= 5], float)
    assert hot.shape[0] >= 5  # the sensor has a handful of hot pixels
    expected, hits = 0.0, 0
    for frame, c in zip(frames, results):
        bg = estimate_background(frame)
        level, noise = bg.at(hot[:, 0], hot[:, 1])
        peak = frame[hot[:, 1].astype(int), hot[:, 0].astype(int)] - level
        expected += float(np.sum(ndtr(-0.115 * peak / (0.513 * noise))))
        d = np.hypot(c.u[:, None] - hot[None, :, 0], c.v[:, None] - hot[None, :, 1]).min(axis=1)
        on_hot = d < 1.5
        hits += int(on_hot.sum())
        assert np.all(c.peak[on_hot] < 20 * c.noise[on_hot])
    print(f"{hot.shape[0]} hot pixels; detections on them {hits}, expected {expected:.2f}")
    assert hits <= expected + 3 * np.sqrt(expected) + 1

"""The final body frame and the readings' terms (docs/calibration-method.md, step 6).

Star images cannot tell a turn of the body frame from the opposite turn of every mount, and a
tilt of all mounts trades one for one with the inclinometer biases. The body frame is defined
here: Z_B is the turntable axis (:func:`turntable_axis`), the azimuth about it is the cameras'
mean (:func:`centre_azimuths_rad`) or a surveyed reference. :func:`gauge_solution` moves a fit
into that frame and computes the inclinometer biases and plumb-line offset
(:func:`inclinometer_fit`) and the turntable zero (:func:`turntable_zero`). Angles in radians
unless named ``_deg``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from calibration.model import camera_from, camera_vector
from hil import frames as fr
from hil.camera import Camera


@dataclass
class GaugeInputs:
    """What the final gauge needs besides the fitted mounts and attitudes: per sample the
    inclinometer reading (rad, a mean of ``tilt_reads`` readings), encoder angle (deg, NaN if
    none) and position key; the nominal
    mounts; the gauge kind; the reference azimuth of X_B at turntable 0 (astronomic, deg) and
    the device file's bias (rad)."""

    tilt: np.ndarray
    encoder_deg: np.ndarray
    position: np.ndarray
    tilt_reads: np.ndarray
    r_nom: np.ndarray
    gauge: str
    fix_bias: bool
    reference_deg: float | None
    nominal_bias: np.ndarray

    def subset(self, idx: np.ndarray) -> "GaugeInputs":
        return replace(self, tilt=self.tilt[idx], encoder_deg=self.encoder_deg[idx], position=self.position[idx],
                       tilt_reads=self.tilt_reads[idx])


def turntable_axis(attitudes: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The direction fixed in both frames over all samples: least squares of ``R_s n_E = n_B``
    over unit n_E (ENU) and n_B (body) (smallest right singular vector of the stacked
    [R_s, -I]). Returns (n_E, n_B, conditioning): the second-smallest singular value over the
    largest, ~0 when one turntable position leaves the axis undetermined (then three directions
    fit equally well), ~sin(spread / 2) / 2 for positions spread over an angle."""
    s = attitudes.shape[0]
    a = np.zeros((3 * s, 6))
    a[:, :3] = attitudes.reshape(3 * s, 3)
    a[:, 3:] = -np.tile(np.eye(3), (s, 1))
    # one attitude gives 3 rows: the full V then holds the 3-D null space (3 more zero values)
    _, sv, vt = np.linalg.svd(a, full_matrices=a.shape[0] < 6)
    sv = np.concatenate([sv, np.zeros(6 - sv.size)])
    n_e, n_b = fr.unit(vt[-1, :3]), fr.unit(vt[-1, 3:])
    if n_e[2] < 0:
        n_e, n_b = -n_e, -n_b
    return n_e, n_b, float(sv[-2] / sv[0])


def _rotation_to_z(n: np.ndarray) -> np.ndarray:
    """The smallest active rotation taking unit vector n to +Z."""
    axis = np.cross(n, [0.0, 0.0, 1.0])
    s = np.linalg.norm(axis)
    if s < 1e-15:
        return np.eye(3)
    ang = math.atan2(s, n[2])
    return fr.small_rotation(axis / s * ang)


def azimuth_deg(att: np.ndarray) -> np.ndarray:
    """Azimuth (deg) of X_B of each attitude R_ENU^B (S,3,3): X_B in ENU is row 1."""
    return np.degrees(np.arctan2(att[:, 0, 0], att[:, 0, 1]))


def _circ_mean_deg(a: np.ndarray) -> float:
    """Circular mean (deg) of angles in deg."""
    r = np.radians(a)
    return math.degrees(math.atan2(np.mean(np.sin(r)), np.mean(np.cos(r))))


def wrap_deg(a):
    """Angles (deg) wrapped into [-180, 180)."""
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def turntable_zero(att: np.ndarray, gi: GaugeInputs) -> tuple[float, float, int]:
    """(A0 deg, 1-sigma deg, positions): azimuth of X_B at encoder 0.

    Per position p the circular mean d_p of A(R_s) - encoder_s; then least squares of
    ``d_p = A0 + sum_k (a_k cos k theta_p + b_k sin k theta_p)`` over the positions, the
    harmonics k = 1, 2 of an encoder's periodic error (the twin's: 2" and 0.5") included as far
    as the positions allow (k <= 2 from 8 positions, k = 1 from 4, none below): every position
    counts once, and A0's 1-sigma comes from the residual scatter of the positions (the
    backlash and what the harmonics leave), with the per-sample scatter when there is one
    position."""
    ok = np.isfinite(gi.encoder_deg)
    if not ok.any():
        return math.nan, math.nan, 0
    d = np.radians(azimuth_deg(att[ok]) - gi.encoder_deg[ok])
    keys, inv = np.unique(gi.position[ok], return_inverse=True)
    per = np.degrees(np.arctan2(np.bincount(inv, np.sin(d)), np.bincount(inv, np.cos(d))))
    enc = np.radians(gi.encoder_deg[ok])
    theta = np.arctan2(np.bincount(inv, np.sin(enc)), np.bincount(inv, np.cos(enc)))
    a_ref = _circ_mean_deg(per)
    y = wrap_deg(per - a_ref)
    n_harm = 2 if per.size >= 8 else (1 if per.size >= 4 else 0)
    cols = [np.ones_like(theta)]
    for k in range(1, n_harm + 1):
        cols += [np.cos(k * theta), np.sin(k * theta)]
    a = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    a0 = a_ref + coef[0]
    dof = per.size - a.shape[1]
    if dof >= 1:
        res = y - a @ coef
        cov = float(res @ res) / dof * np.linalg.inv(a.T @ a)
        sig = math.sqrt(cov[0, 0])
    else:
        dd = np.degrees(d)
        sig = float(np.std(wrap_deg(dd - a0), ddof=1) / math.sqrt(dd.size)) if dd.size > 1 else math.nan
    return a0 % 360.0, sig, int(keys.size)


def tilts(att: np.ndarray) -> np.ndarray:
    """(S,2) tilt (rho, tau) rad of each attitude R_ENU^B: asin of the up components of X_B, Y_B."""
    return np.arcsin(np.clip(att[:, :2, 2], -1.0, 1.0))


def inclinometer_fit(att: np.ndarray, gi: GaugeInputs, fit_delta: bool = True):
    """Weighted least squares of ``reading_s - tilt(R_s) = b + M_s delta`` (docs/calibration-method.md,
    step 6), each sample weighted by its number of averaged readings; readings beyond 5 robust
    sigma are left out. Returns (b (2,), delta (2,), covariance (4,4) of (b, delta) from the
    readings' scatter, the per-axis sigma of ONE reading, mask of the used samples); rad."""
    y = gi.tilt - tilts(att)
    m = att[:, :2, :2]  # rows X_B, Y_B; columns E, N
    n = y.shape[0]
    design = np.zeros((2 * n, 4))
    design[0::2, 0] = 1.0
    design[1::2, 1] = 1.0
    design[:, 2:] = m.reshape(2 * n, 2)
    cols = [0, 1, 2, 3] if fit_delta else [0, 1]
    sw = np.repeat(np.sqrt(gi.tilt_reads.astype(float)), 2)  # sqrt of the weights, per row
    a = design[:, cols] * sw[:, None]
    yy = y.reshape(-1) * sw
    def solve(rows):
        # normal equations of the small (2n x 4) design: pinv copes with one position, where
        # b and delta are not separable (the caller reports that case)
        nm = np.linalg.pinv(a[rows].T @ a[rows])
        return nm @ (a[rows].T @ yy[rows]), nm

    use = np.ones(n, dtype=bool)
    for _ in range(3):
        coef, _ = solve(np.repeat(use, 2))
        res = (yy - a @ coef).reshape(n, 2)
        scale = 1.4826 * np.median(np.abs(res[use])) + 1e-15
        new = np.all(np.abs(res) <= 5.0 * scale, axis=1)
        if np.array_equal(new, use) or new.sum() < len(cols):
            break
        use = new
    rows = np.repeat(use, 2)
    coef, nm = solve(rows)
    res = (yy - a @ coef)[rows]
    sig = math.sqrt(float(res @ res) / max(rows.sum() - len(cols), 1))
    cov_small = sig ** 2 * nm
    b = coef[:2]
    delta = coef[2:] if fit_delta else np.zeros(2)
    cov = np.zeros((4, 4))
    idx = np.array(cols)
    cov[np.ix_(idx, idx)] = cov_small
    return b, delta, cov, sig, use


def _tilt_gauge_from_bias(att: np.ndarray, gi: GaugeInputs) -> np.ndarray:
    """Rotation G about horizontal body axes such that the mean reading residual equals the
    device file's bias (the ``fix_bias`` gauge; samples weighted by their readings); Newton
    steps on the (nearly linear) map."""
    g = np.zeros(3)
    w = gi.tilt_reads.astype(float)
    for _ in range(3):
        rg = fr.small_rotation(g)
        r0 = np.average(gi.tilt - tilts(rg @ att), axis=0, weights=w) - gi.nominal_bias
        jac = np.zeros((2, 2))
        for k in range(2):
            dg = g.copy()
            dg[k] += 1e-7
            rk = np.average(gi.tilt - tilts(fr.small_rotation(dg) @ att), axis=0, weights=w) - gi.nominal_bias
            jac[:, k] = (rk - r0) / 1e-7
        g[:2] -= np.linalg.solve(jac, r0)
    return fr.small_rotation(g)


def centre_rays_optical(nominal, intr: np.ndarray) -> np.ndarray:
    """(C,3) optical-frame unit ray of each camera's image-centre pixel ((W-1)/2, (H-1)/2) for
    intrinsics (C,7) (distortion inverted as :meth:`hil.camera.Camera.unproject_optical`)."""
    out = []
    for cam, p in zip(nominal, intr):
        c = camera_from(cam, p, cam.body_to_optical)
        out.append(c.unproject_optical(np.array([0.5 * (c.width - 1)]), np.array([0.5 * (c.height - 1)]))[0])
    return np.array(out)


def centre_azimuths_rad(nominal, rays_op: np.ndarray, mounts: np.ndarray) -> np.ndarray:
    """(C,) azimuth (rad, from X_B towards Y_B) of the body-frame ray of each camera's image
    centre (``rays_op`` from :func:`centre_rays_optical`), minus the nominal mount azimuth A_i.
    Unlike the mount angles themselves (a principal-point shift of 1 px trades with 16" of
    mount rotation), the centre rays are what the stars determine best: the "cameras" azimuth
    gauge uses them."""
    body = np.einsum("cji,cj->ci", mounts, rays_op)  # R_op^B ray = (R_B^op)^T ray
    az = np.arctan2(body[:, 1], body[:, 0]) - np.radians([c.azimuth_deg for c in nominal])
    return (az + math.pi) % (2.0 * math.pi) - math.pi


def cameras_in_camera_gauge(cameras, nominal) -> tuple[list[Camera], float]:
    """The cameras of a head with its body frame turned about Z_B so that the mean change of
    the image-centre azimuths from the nominal ones is zero (the "cameras" azimuth gauge of
    :func:`gauge_solution`), and the turn psi (rad; the body's X_B azimuth changes by -psi, a
    bias vector turns by psi). For comparing a calibration with a true device whose own azimuth
    reference is arbitrary."""
    nominal = tuple(nominal)
    intr = np.array([camera_vector(c)[:7] for c in cameras])
    m = np.array([c.body_to_optical for c in cameras])
    rays = centre_rays_optical(nominal, intr)
    total = 0.0
    for _ in range(3):
        psi = float(np.mean(centre_azimuths_rad(nominal, rays, m)))
        total += psi
        h = fr.small_rotation(np.array([0.0, 0.0, -psi]))
        m = m @ h.T
    return [camera_from(n, p, mm) for n, p, mm in zip(nominal, intr, m)], total


def gauge_solution(mounts: np.ndarray, att: np.ndarray, gi: GaugeInputs, eps_a0_deg: float = 0.0,
                   intr: np.ndarray | None = None, nominal=None) -> dict:
    """Mounts (C,3,3) and attitudes (S,3,3) of the fit gauge moved to the final body frame
    (docs/calibration-method.md, step 6), with the shared parameters. ``eps_a0_deg`` shifts the measured
    turntable zero (for the delta method); intr (C,7) and nominal (the cameras) are needed by
    the "cameras" gauge (:func:`centre_azimuths_rad`). Returns a dict of mounts, attitudes, bias (rad),
    delta (rad), a0_deg, a0_sigma_deg, axis_enu, the inclinometer fit's covariance and sigma,
    axis conditioning."""
    if gi.fix_bias:
        g = _tilt_gauge_from_bias(att, gi)
        n_e, cond = fr.unit((g @ att)[:, 2, :].mean(axis=0)), 1.0
    else:
        n_e, n_b, cond = turntable_axis(att)
        g = _rotation_to_z(n_b)
    m = mounts @ g.T
    a = g[None] @ att
    a0, a0_sig, n_pos = turntable_zero(a, gi)
    gauge = gi.gauge
    if gauge == "reference" and (gi.reference_deg is None or not math.isfinite(a0)):
        gauge = "cameras"
    rays_op = centre_rays_optical(nominal, intr) if gauge == "cameras" else None
    for _ in range(2):
        if gauge == "cameras":
            psi = float(np.mean(centre_azimuths_rad(nominal, rays_op, m)))
        else:
            a0, a0_sig, n_pos = turntable_zero(a, gi)
            psi = -math.radians(wrap_deg(gi.reference_deg - (a0 + eps_a0_deg)))
        h = fr.small_rotation(np.array([0.0, 0.0, -psi]))
        m = m @ h.T
        a = h[None] @ a
    a0, a0_sig, n_pos = turntable_zero(a, gi)
    if gauge == "cameras" and math.isfinite(a0):
        a0 = (a0 + eps_a0_deg) % 360.0
    b, delta, cov_bd, tilt_sigma, used = inclinometer_fit(a, gi, fit_delta=not gi.fix_bias)
    if gi.fix_bias:
        b = gi.nominal_bias.copy()
    axis = n_e - np.array([delta[0], delta[1], 0.0])  # against the corrected plumb line
    return {"mounts": m, "attitudes": a, "bias": b, "delta": delta, "a0_deg": a0, "a0_sigma_deg": a0_sig,
            "positions": n_pos, "axis_enu": axis, "cov_bias_delta": cov_bd, "tilt_sigma": tilt_sigma,
            "tilt_used": used, "axis_conditioning": cond, "gauge": gauge}

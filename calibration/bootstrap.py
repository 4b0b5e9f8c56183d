"""A first device from plate-solved frames (docs/calibration-method.md, step 2).

The nominal device can be 0.5 % in scale and arcminutes in pointing off, too far for the core's
identification. :func:`bootstrap_device` plate-solves a few frames of each camera
(:func:`hil.platesolve.plate_solve`), takes each sample's start attitude from one camera's stars
(Wahba, paper eq. 10) and fits focal lengths, k1 and the relative mounts to them: a device good
to ~1".
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from calibration.lsq import pixel_residuals, solve_lsq
from calibration.model import CalibrationModel, CameraStart, StarObs
from calibration.options import CalibrationError, FitOptions, ProgressFn
from calibration.session_data import SessionData
from calibration.sky import SkyModel, star_obs
from hil.camera import Camera
from hil.wahba import solve_svd


def _spread_order(data: SessionData) -> list[int]:
    """Sample indices taking the positions in turn (first sample of each, then the second...)."""
    groups: dict = {}
    for s in data.samples:
        groups.setdefault(s.position, []).append(s.index)
    out, k = [], 0
    while len(out) < len(data.samples):
        for g in groups.values():
            if k < len(g):
                out.append(g[k])
        k += 1
    return out


def bootstrap_device(data: SessionData, sky: SkyModel, options: FitOptions,
                     progress: ProgressFn | None = None) -> tuple[list[Camera], dict]:
    """Plate-solve frames of each camera and fit a first device to their stars (docs/calibration-method.md,
    step 2). Returns the bootstrap cameras (mounts in the fit gauge) and a summary."""
    from hil.platesolve import FOV_LIMITS_DEG, load_database, plate_solve

    cams = data.device.cameras
    fovs = [c.fov_deg[0] for c in cams]
    # the focal length is within 5 % of the nominal: the pattern database of that range only
    # (built once per range, then cached), whose search is ~7x faster than the general 4-30 deg
    # one's for the same stars found
    lo, hi = min(fovs) / 1.05, max(fovs) * 1.05
    fov_range = (max(lo, FOV_LIMITS_DEG[0]), min(hi, FOV_LIMITS_DEG[1]))
    db = load_database(fov_range)
    parts, att0, f_found = [], {}, {i: [] for i in range(len(cams))}
    used_samples, tried = [], 0
    order = _spread_order(data)
    limit = min(len(order), 4 * options.bootstrap_samples)
    for k in order[:limit]:
        s = data.samples[k]
        tried += 1
        if progress:
            progress("plate solve", len(used_samples), options.bootstrap_samples)
        solved = []
        for i, cam in enumerate(cams):
            c = s.centroids[i]
            if len(c) < 4:
                continue
            frame = np.broadcast_to(np.zeros((1, 1), np.uint8), (cam.height, cam.width))
            ps = plate_solve(frame, fov_range, utc=s.utc, centroids=c, database=db)
            if not ps.ok:
                continue
            rows, obs_idx = [], []
            for m in ps.matches:
                row = sky.row_of_hip.get(int(m["hip"]))
                j = np.nonzero((c.u == m["u"]) & (c.v == m["v"]))[0]
                if row is None or j.size == 0 or sky.blended[row]:
                    continue
                rows.append(row)
                obs_idx.append(int(j[0]))
            if len(rows) < 4:
                continue
            solved.append((i, np.array(obs_idx), np.array(rows), ps.focal_length_px))
        if len(solved) < 2:
            continue
        first = None
        for i, obs_idx, rows, f_px in solved:
            so = star_obs(sky, s, i, obs_idx, rows)
            parts.append(so)
            f_found[i].append(f_px)
            if first is None:
                first = (i, so, f_px)
        i, so, f_px = first
        att0[s.index] = _attitude_from_camera(cams[i], f_px, so)
        used_samples.append(s.index)
        have = all(len(v) >= 2 for v in f_found.values())
        if len(used_samples) >= options.bootstrap_samples and have:
            break
    missing = [cams[i].name for i, v in f_found.items() if not v]
    if missing:
        raise CalibrationError(f"camera(s) {', '.join(missing)} could not be plate-solved together with another "
                               f"camera in any of {tried} samples (too few stars, or a wrong device file)")
    # renumber the bootstrap samples 0..B-1
    remap = {s: j for j, s in enumerate(used_samples)}
    obs = StarObs.concatenate(parts)
    obs = replace(obs, sample=np.array([remap[int(s)] for s in obs.sample]))
    starts = []
    for i, cam in enumerate(cams):
        st = CameraStart.from_camera(cam, free=("f_px", "k1"))  # pp: the mount absorbs it
        st.values["f_px"] = float(np.median(f_found[i]))
        starts.append(st)
    r_nom = np.array([c.body_to_optical for c in cams])
    attitudes = np.array([att0[s] for s in used_samples])
    model = CalibrationModel(tuple(cams), starts, r_nom, attitudes)
    sigma = np.full(len(obs), 0.3)
    state = solve_lsq(model, obs, sigma, model.x0(), loss="soft_l1", f_scale=3.0, max_nfev=options.max_nfev)
    du, dv = pixel_residuals(model, state.x, obs)
    good = np.hypot(du, dv) < 2.0
    state = solve_lsq(model, obs.subset(good), sigma[good], state.x, max_nfev=options.max_nfev)
    boot = model.cameras(state.x)
    du, dv = pixel_residuals(model, state.x, obs.subset(good))
    summary = {"samples": len(used_samples), "tried": tried, "stars": int(good.sum()),
               "rms_px": float(np.sqrt(np.mean(du ** 2 + dv ** 2) / 2.0)), "fov_range_deg": list(fov_range)}
    return boot, summary


def _attitude_from_camera(cam: Camera, f_px: float, so: StarObs) -> np.ndarray:
    """R_ENU^B of a sample from one camera's stars: Wahba (eq. 10) between the optical rays of a
    pinhole of focal length f_px and the observed ENU directions, then the nominal mount."""
    cu, cv = cam.principal_point_px
    rays = np.column_stack([(so.u - cu) / f_px, (so.v - cv) / f_px, np.ones(len(so))])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    r_enu_op = solve_svd(rays, so.enu)
    return cam.body_to_optical.T @ r_enu_op

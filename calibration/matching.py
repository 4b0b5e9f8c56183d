"""Which catalogue star each centroid is (docs/calibration-method.md, step 3).

:func:`identify_samples` runs the core's lost-in-space identification on every sample with the
bootstrap device; it is the one place where the calibration calls the core's identification.
:func:`match_by_prediction` then matches every catalogue star predicted in a frame by a first
fit to its nearest centroid (fainter stars than the pair index holds);
:func:`away_from_edges` drops the stars near a sensor edge.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from calibration.model import StarObs
from calibration.options import FitOptions, ProgressFn
from calibration.session_data import SessionData
from calibration.sky import SkyModel, star_obs
from hil import frames as fr
from hil.camera import Camera
from hil.identify import identify_lost_in_space, load_index
from hil.starfield import boresights_level, level_rays, predict_pixels
from hil.starindex import index_max_sep_rad
from hil.units import ARCSEC, DEG


def identify_samples(data: SessionData, sky: SkyModel, cams: list[Camera], options: FitOptions,
                     progress: ProgressFn | None = None) -> tuple[StarObs, dict, dict]:
    """Lost-in-space identification of every sample with the cameras ``cams`` (docs/calibration-method.md,
    step 3). Returns (stars, {sample index: R_ENU^B start attitude}, {sample index:
    reason} of the samples not identified)."""
    index = load_index(sky.index_catalog, sky.index_mag, index_max_sep_rad(data.device.cameras))
    radius = np.array([c.half_diagonal_rad for c in cams])
    bias = np.radians(np.array(data.device.inclinometer_bias_deg))
    parts, att, failed = [], {}, {}
    for k, s in enumerate(data.samples):
        if progress:
            progress("identify", k, len(data.samples))
        r_b_a = fr.body_to_level(*(np.radians(s.tilt_deg) - bias))
        obs_level = level_rays(cams, s.centroids, r_b_a, s.met, options.refraction_model)
        bores = boresights_level(cams, obs_level, r_b_a)
        if sum(len(o) for o in obs_level) < 3:
            failed[s.index] = f"only {sum(len(o) for o in obs_level)} stars in the frames"
            continue
        ref = sky.geocentric_itrs(s.jd)[:sky.n_index]
        ident = identify_lost_in_space(obs_level, bores, radius, ref, index,
                                       sigma_rad=options.identify_sigma_arcsec * ARCSEC,
                                       tolerance_rad=options.identify_tolerance_arcsec * ARCSEC)
        if not ident.ok:
            failed[s.index] = f"not identified: {ident.reason}"
            continue
        att[s.index] = r_b_a.T @ ident.R @ sky.r_itrs_enu.T  # R_ENU^B = R_a^B R_ITRS^a R_ENU^ITRS
        for i in range(len(cams)):
            sel = (ident.cameras == i) & ~sky.blended[ident.catalog]
            if sel.any():
                parts.append(star_obs(sky, s, i, ident.obs[sel], ident.catalog[sel]))
    if progress:
        progress("identify", len(data.samples), len(data.samples))
    return StarObs.concatenate(parts), att, failed


def away_from_edges(obs: StarObs, cams, margin_px: float) -> StarObs:
    """The stars whose centroid lies at least ``margin_px`` inside its camera's sensor."""
    keep = np.zeros(len(obs), dtype=bool)
    for i, cam in enumerate(cams):
        sel = obs.camera == i
        keep[sel] = cam.in_image(obs.u[sel], obs.v[sel], margin=margin_px)
    return obs.subset(keep)


def match_by_prediction(data: SessionData, sky: SkyModel, cams: list[Camera], attitudes: dict,
                        options: FitOptions) -> StarObs:
    """Every catalogue star (to ``mag_limit``, not blended) predicted inside a frame, matched
    to the nearest centroid within ``match_radius_px``; a centroid claimed by two predictions,
    or with a second prediction within 3 radii, is left out."""
    parts = []
    r = options.match_radius_px
    for s in data.samples:
        if s.index not in attitudes:
            continue
        r_s = attitudes[s.index]
        geo = sky.geocentric_enu(s.jd)
        for i, cam in enumerate(cams):
            c = s.centroids[i]
            if not len(c):
                continue
            bore = r_s.T @ cam.boresight_body
            near = np.nonzero(geo @ bore > math.cos(cam.half_diagonal_rad + 0.3 * DEG))[0]
            near = near[~sky.blended[near]]
            if near.size == 0:
                continue
            enu = sky.observed_enu(s.jd, near, s.met)
            u, v, front = predict_pixels(cam, enu, r_s.T)  # r_s: ENU -> body
            inside = front & cam.in_image(u, v, margin=-2.0)
            near, u, v = near[inside], u[inside], v[inside]
            if near.size == 0:
                continue
            pred = np.column_stack([u, v])
            tree = cKDTree(c.uv)
            d, j = tree.query(pred, k=1)
            close = cKDTree(pred).query_ball_point(pred, 3.0 * r)
            ok = (d <= r) & np.array([len(x) == 1 for x in close])
            if not ok.any():
                continue
            # one prediction per centroid
            jj = j[ok]
            uniq, counts = np.unique(jj, return_counts=True)
            keep = np.isin(jj, uniq[counts == 1])
            rows = near[ok][keep]
            obs_idx = jj[keep]
            parts.append(StarObs(camera=np.full(rows.size, i), sample=np.full(rows.size, s.index),
                                 u=c.u[obs_idx].astype(float), v=c.v[obs_idx].astype(float),
                                 sigma_px=np.sqrt(0.5 * (c.sigma_u[obs_idx] ** 2 + c.sigma_v[obs_idx] ** 2)),
                                 enu=enu[inside][ok][keep], hip=sky.catalog.hip[rows].astype(int),
                                 mag=sky.catalog.mag[rows].astype(float)))
    return StarObs.concatenate(parts)

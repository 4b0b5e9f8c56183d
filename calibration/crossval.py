"""Cross-validation of the uncertainty (docs/calibration-method.md, step 7).

The samples are split into two halves (alternate positions, else alternate samples), each is
fitted and gauged alone (:class:`HalfFit`), and the difference of the two models over each field
is compared with what their covariances predict (mrcal's test).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from calibration.gauge import GaugeInputs
from calibration.lsq import FitState, NoiseModel, covariance, solve_lsq
from calibration.model import (CAMERA_PARAMS, INTRINSICS, CalibrationModel, CameraStart, field_grid,
                               model_error_arcsec, projection_sigma_arcsec)
from calibration.options import CalibrationError, FitOptions
from calibration.session_data import SessionData
from calibration.shared import final_covariance
from hil.camera import Camera
from hil.units import ARCSEC


@dataclass
class HalfFit:
    """One half of the cross-validation: its cameras, covariance blocks and star count."""

    samples: list[int]
    stars: int
    cameras: list[Camera]
    cov_blocks: list[np.ndarray]
    bias_arcsec: np.ndarray



def _halves(data: SessionData) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices of the two halves: alternate positions (>= 4 positions), else alternate samples."""
    pos = data.positions
    idx = np.arange(len(data.samples))
    if len(pos) >= 4:
        rank = {p: k for k, p in enumerate(pos)}
        par = np.array([rank.get(s.position, 0) % 2 for s in data.samples])
    else:
        par = idx % 2
    return idx[par == 0], idx[par == 1]


def _fit_half(state: FitState, noise: NoiseModel, gi: GaugeInputs, keep: np.ndarray, opts: FitOptions) -> HalfFit:
    model = state.model
    sel = np.isin(state.obs.sample, keep)
    remap = -np.ones(model.n_samples, dtype=int)
    remap[keep] = np.arange(keep.size)
    obs = state.obs.subset(sel)
    obs = replace(obs, sample=remap[obs.sample])
    starts = []
    intr = model.intrinsics(state.x)
    for i, st in enumerate(model.starts):
        starts.append(CameraStart({p: float(intr[i, j]) for j, p in enumerate(INTRINSICS)}, st.free))
    m = CalibrationModel(model.nominal, starts, model.mounts(state.x), model.attitudes(state.x)[keep])
    s = solve_lsq(m, obs, noise.sigma(obs), m.x0(), max_nfev=opts.max_nfev)
    cov_x = covariance(s)
    values, cov, g = final_covariance(m, s.x, cov_x, gi.subset(keep))
    cams = m.cameras(s.x, g["mounts"])
    npc = len(CAMERA_PARAMS)
    blocks = [cov[i * npc:(i + 1) * npc, i * npc:(i + 1) * npc] for i in range(m.n_cameras)]
    return HalfFit(keep.tolist(), len(obs), cams, blocks, g["bias"] / ARCSEC)


def crossvalidate(state: FitState, noise: NoiseModel, gi: GaugeInputs, data: SessionData, opts: FitOptions) -> dict:
    """Fit the two halves apart and compare their models over each field (docs/calibration-method.md, step 7)."""
    a_idx, b_idx = _halves(data)
    if a_idx.size < 2 or b_idx.size < 2:
        return {"ok": False, "reason": "too few samples for two halves"}
    try:
        a = _fit_half(state, noise, gi, a_idx, opts)
        b = _fit_half(state, noise, gi, b_idx, opts)
    except CalibrationError as exc:
        return {"ok": False, "reason": f"a half could not be fitted: {exc}"}
    out = {"ok": True, "split": "alternate positions" if len(data.positions) >= 4 else "alternate samples",
           "samples": [len(a.samples), len(b.samples)], "stars": [a.stars, b.stars], "cameras": {},
           "bias_difference_arcsec": (a.bias_arcsec - b.bias_arcsec).tolist()}
    for i, (ca, cb) in enumerate(zip(a.cameras, b.cameras)):
        u, v = field_grid(ca, *opts.grid)
        diff = model_error_arcsec(ca, cb, u, v)
        pa = projection_sigma_arcsec(ca, a.cov_blocks[i], u, v)
        pb = projection_sigma_arcsec(cb, b.cov_blocks[i], u, v)
        pred = np.sqrt(pa ** 2 + pb ** 2)
        rms_d, rms_p = float(np.sqrt(np.mean(diff ** 2))), float(np.sqrt(np.mean(pred ** 2)))
        out["cameras"][ca.name] = {"rms_difference_arcsec": rms_d, "rms_predicted_arcsec": rms_p,
                                   "ratio": rms_d / rms_p if rms_p > 0 else math.nan,
                                   "max_difference_arcsec": float(diff.max()),
                                   "grid": {"u": u.tolist(), "v": v.tolist(), "shape": [opts.grid[1], opts.grid[0]],
                                            "difference_arcsec": diff.tolist(), "predicted_arcsec": pred.tolist()}}
    return out

"""Calibration from star fields: identify the stars of a session, then fit all frames at once.

:func:`calibrate_session` runs seven steps. Each is a module of this package; the method and its
derivations are in docs/calibration-method.md, under the same step numbers:

1. **Read** the session: readings and centroids per sample (:mod:`calibration.session_data`),
   and the catalogue as the cameras see it from the site (:mod:`calibration.sky`).
2. **Bootstrap** a device good to ~1" from plate-solved frames (:mod:`calibration.bootstrap`).
3. **Identify** every sample with the core's lost-in-space identification, then match every
   predicted catalogue star to its centroid (:mod:`calibration.matching`).
4. **Fit** every camera's intrinsics and mount and one attitude per sample, all frames at once:
   robust fit, noise model, outliers, final fit, covariance (:mod:`calibration.lsq`).
5. **Model choice** of k2 and p1, p2 per camera by BIC (:mod:`calibration.model_choice`).
6. **Gauge and shared parameters**: Z_B is the turntable axis, the azimuth about it is the
   cameras' or a surveyed reference; then the inclinometer biases, the plumb-line offset, the
   turntable zero and the covariance of it all (:mod:`calibration.gauge`,
   :mod:`calibration.shared`).
7. **Cross-validation**: two halves fitted apart and compared (:mod:`calibration.crossval`).

This module holds the pipeline and what it assembles: the checks that refuse a session that
cannot be calibrated, the calibrated device file and the statistics of the
:class:`~calibration.result.CalibrationResult`. Units: pixels, arcseconds, degrees in files.

Method paper (Wang et al., Acta Photonica Sinica 44(9) 0923002, 2015): eqs. 2-4 (camera and tilt
model), 7 (ENU), 11-12 (deflection); section 2.2 (the calibration this replaces, 1.71" mean error).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from calibration.bootstrap import bootstrap_device
from calibration.crossval import crossvalidate
from calibration.gauge import GaugeInputs, azimuth_deg
from calibration.lsq import FitState, covariance, pixel_residuals, robust_fit
from calibration.matching import away_from_edges, identify_samples, match_by_prediction
from calibration.model import (CAMERA_PARAMS, DEFAULT_FREE, CalibrationModel, CameraStart, StarObs, field_grid,
                               projection_sigma_arcsec, regauge_mean_zero)
from calibration.model_choice import choose_distortion
from calibration.options import CalibrationError, FitOptions, InseparableBiasError, ProgressFn
from calibration.result import CalibrationResult, Parameter, fit_archive_path
from calibration.session_data import SessionData, read_session
from calibration.shared import final_covariance, final_names
from calibration.sky import SkyModel
from hil.camera import Camera
from hil.device import Device
from hil.dov import geodetic_to_astronomic
from hil.units import ARCSEC

__all__ = ["CalibrationError", "CalibrationResult", "FitOptions", "InseparableBiasError", "calibrate_session",
           "fit_archive_path"]

#: Smallest accepted conditioning of the turntable-axis fit (:func:`turntable_axis`): about a
#: 2 deg spread of the attitudes; below it the axis, hence the bias, is not determined.
AXIS_CONDITIONING_MIN = 0.01


class _Stopwatch:
    """Wall and process CPU time of consecutive stages (s): the CPU time is what a loaded,
    shared machine does not inflate."""

    def __init__(self):
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t0 = self._t = time.perf_counter()
        self._c0 = self._c = time.process_time()

    def lap(self, name: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.wall[name], self.cpu[name] = t - self._t, c - self._c
        self._t, self._c = t, c

    def total(self) -> None:
        self.wall["total_s"] = time.perf_counter() - self._t0
        self.cpu["total_s"] = time.process_time() - self._c0


@dataclass
class _Identified:
    """The identified samples: their stars (samples renumbered 0..S-1), start attitudes, the
    session data of those samples only, and the reasons of the others."""

    obs: StarObs
    attitudes: np.ndarray
    data: SessionData
    remap: dict
    failed: dict


def calibrate_session(folder, device: Device | str | Path | None = None, options: FitOptions | None = None,
                      progress: ProgressFn | None = None, data: SessionData | None = None) -> CalibrationResult:
    """Calibrate from a session folder (steps 1-7 of the module): identify, fit, gauge, cross-validate.

    device: the nominal device (default: the session's). data: the session already read by
    :func:`read_session` (the folder is then not read again). Raises CalibrationError (with the
    reason) for a session that cannot be calibrated, InseparableBiasError for a single turntable
    position without ``fix_bias``.
    """
    opts = options or FitOptions()
    sw = _Stopwatch()
    data = data if data is not None else read_session(folder, device, opts, progress)
    sw.lap("read_centroids_s")
    gauge = _resolve_gauge(data, opts)
    sky = SkyModel(data, opts)
    sw.lap("sky_s")
    boot, boot_summary = bootstrap_device(data, sky, opts, progress)
    sw.lap("bootstrap_s")
    ident = _identify(data, sky, boot, opts, progress)
    sw.lap("identify_s")
    state, noise, inlier, obs = _fit_all(data.device, boot, ident, sky, opts)
    sw.lap("fit_s")
    state, choice = choose_distortion(state, opts)
    _check_device_ranges(state, data.device)
    sw.lap("model_choice_s")
    cov_x = covariance(state)
    gi = _gauge_inputs(ident.data, data.device, gauge, opts)
    values, cov, g = final_covariance(state.model, state.x, cov_x, gi)
    sw.lap("covariance_s")
    if not opts.fix_bias and g["axis_conditioning"] < AXIS_CONDITIONING_MIN:
        raise InseparableBiasError(_single_position_message(data))
    crossval = crossvalidate(state, noise, gi, ident.data, opts) if opts.crossval else None
    sw.lap("crossval_s")
    sw.total()
    return _result(data, ident, state, noise, inlier, obs, choice, cov_x, gi, values, cov, g, crossval, sw,
                   boot_summary, gauge, opts)


def _resolve_gauge(data: SessionData, opts: FitOptions) -> str:
    """Checks before any work (a usable sample, two turntable positions, a reference for the
    reference gauge) and the azimuth gauge to use."""
    if not data.samples:
        reasons = "; ".join(f"sample {s}: {r}" for s, r in data.skipped[:5])
        raise CalibrationError(f"no usable sample in the session ({len(data.skipped)} set aside: {reasons})",
                               file=data.folder)
    _check_positions(data, opts)
    has_ref = bool(data.reference and "azimuth_deg" in data.reference)
    gauge = ("reference" if has_ref else "cameras") if opts.gauge == "auto" else opts.gauge
    if gauge == "reference" and not has_ref:
        raise CalibrationError("gauge 'reference' needs a reference azimuth in session.json "
                               "('reference': {'azimuth_deg': ...})", file=data.folder / "session.json")
    return gauge


def _identify(data: SessionData, sky: SkyModel, boot: list[Camera], opts: FitOptions, progress) -> _Identified:
    """Lost-in-space identification of every sample with the bootstrap device; the identified
    samples renumbered 0..S-1, their stars away from the sensor edges."""
    obs_lis, att0, failed = identify_samples(data, sky, boot, opts, progress)
    ident_samples = sorted(att0)
    if not ident_samples:
        raise CalibrationError(f"no sample could be identified ({'; '.join(list(failed.values())[:3])})",
                               file=data.folder)
    remap = {s: j for j, s in enumerate(ident_samples)}
    obs_lis = replace(obs_lis, sample=np.array([remap[int(s)] for s in obs_lis.sample], dtype=int))
    obs_lis = away_from_edges(obs_lis, data.device.cameras, opts.edge_margin_px)
    _check_star_counts(obs_lis, data.device, opts, "identified")
    sub = replace(data, samples=[replace(data.samples[s], index=remap[s]) for s in ident_samples])
    return _Identified(obs_lis, np.array([att0[s] for s in ident_samples]), sub, remap, failed)


def _fit_all(nominal: Device, boot: list[Camera], ident: _Identified, sky: SkyModel, opts: FitOptions):
    """First fit on the identified stars, then every predicted catalogue star matched, then the
    robust fit, noise model, outlier flags and final fit (docs/calibration-method.md, steps 3-4).
    Returns (state, noise, inlier mask, all matched stars)."""
    model, x, noise = _first_fit(nominal, boot, ident.attitudes, ident.obs, opts)
    atts = {j: a for j, a in enumerate(model.attitudes(x))}
    obs = away_from_edges(match_by_prediction(ident.data, sky, model.cameras(x), atts, opts), nominal.cameras,
                          opts.edge_margin_px)
    _check_star_counts(obs, nominal, opts, "matched")
    state, noise, inlier = robust_fit(model, obs, x, opts, noise)
    return state, noise, inlier, obs


def _result(data, ident, state, noise, inlier, obs, choice, cov_x, gi, values, cov, g, crossval, sw, boot_summary,
            gauge, opts) -> CalibrationResult:
    """Assemble the :class:`CalibrationResult` (device file, tables, statistics, warnings)."""
    nominal = data.device
    extra = []
    if g["gauge"] != gauge:
        extra.append(f"gauge '{gauge}' not possible (no encoder angles); used '{g['gauge']}'")
        gauge = g["gauge"]
    names = final_names(state.model)
    du, dv = pixel_residuals(state.model, state.x, obs)
    sigma_star = noise.sigma(obs)
    cams_final = state.model.cameras(state.x, g["mounts"])
    params = _parameter_table(names, values, cov)
    shared = _shared_summary(values, cov, g, names, data, opts)
    device_out = _calibrated_device(nominal, cams_final, values, cov, names, shared, gauge, opts, state, noise, data)
    stats = _camera_stats(obs, du, dv, inlier, sigma_star, state, nominal, noise)
    stats["bootstrap"] = boot_summary
    stats["fit"] = {"stars": int(inlier.sum()), "outliers": int((~inlier).sum()), "parameters": state.model.n_params,
                    "residuals": state.n_res, "chi2": state.chi2, "dof": state.dof, "nfev": state.nfev,
                    "samples": len(ident.remap)}
    stats["cpu_s"] = sw.cpu
    return CalibrationResult(device=device_out, nominal=nominal, names=names, values=values, cov=cov,
                             parameters=params, gauge=gauge, bias_fitted=not opts.fix_bias, stars=obs, du=du, dv=dv,
                             inlier=inlier, noise=noise, sigma_star=sigma_star,
                             samples=_sample_table(data, ident, obs, inlier, g), skipped=data.skipped,
                             empty_frames=data.empty_frames, tangential=choice, shared=shared, stats=stats,
                             crossval=crossval, timings=sw.wall, warnings=extra + _warnings(data, ident, opts),
                             model=state.model, x=state.x, cov_x=cov_x, gauge_inputs=gi)


def _sample_table(data: SessionData, ident: _Identified, obs: StarObs, inlier: np.ndarray, g: dict) -> list[dict]:
    """Per session sample: readings, centroid counts, inlier stars and azimuth, or why not used."""
    out = []
    for s in data.samples:
        entry = {"sample": s.sample, "utc": s.utc, "turntable_deg": s.turntable_deg, "position": s.position,
                 "centroids": [len(c) for c in s.centroids]}
        if s.index in ident.remap:
            j = ident.remap[s.index]
            entry["stars"] = int(np.sum(obs.sample[inlier] == j))
            entry["azimuth_deg"] = float(azimuth_deg(g["attitudes"][j:j + 1])[0] % 360.0)
        else:
            entry["reason"] = ident.failed.get(s.index, "not identified")
        out.append(entry)
    return out


def _warnings(data: SessionData, ident: _Identified, opts: FitOptions) -> list[str]:
    out = []
    if ident.failed:
        out.append(f"{len(ident.failed)} sample(s) not identified: " + "; ".join(
            f"sample {data.samples[k].sample}: {r}" for k, r in list(ident.failed.items())[:3]))
    empty = {k: v for k, v in data.empty_frames.items() if v}
    if empty:
        out.append("frames with no stars: " + ", ".join(f"{k}: {v}" for k, v in empty.items()))
    if data.skipped:
        out.append(f"{len(data.skipped)} sample(s) set aside: "
                   + "; ".join(f"sample {s}: {r}" for s, r in data.skipped[:3]))
    if opts.fix_bias:
        out.append("inclinometer bias held at the device file's value (fix_bias): the body tilt is "
                   "defined by the inclinometer, not by the turntable axis")
    return out


def _single_position_message(data: SessionData) -> str:
    pos = data.positions
    where = f"turntable position{'s' if len(pos) != 1 else ''} {', '.join(f'{p:g}' for p in pos)} deg" if pos \
        else "one attitude"
    return (f"the capture was taken at {where} only: the inclinometer bias cannot be separated from a common "
            "tilt of the camera mounts (they trade one for one), and the turntable axis that defines the body "
            "frame's Z is not seen. Capture at least two positions spread over 360 deg (e.g. 'hil calibrate plan'), "
            "or pass --fix-bias to calibrate the cameras with the bias held at the device file's value.")


def _check_positions(data: SessionData, opts: FitOptions) -> None:
    """A capture whose encoder angles all lie within 20 deg cannot give the bias (step 6): the
    turntable axis is not seen. Without encoder angles this is decided after the fit."""
    if opts.fix_bias:
        return
    angles = [s.turntable_deg for s in data.samples if s.turntable_deg is not None]
    if len(angles) < len(data.samples) or not angles:
        return
    a = np.sort(np.asarray(angles, dtype=float) % 360.0)
    gaps = np.diff(np.concatenate([a, [a[0] + 360.0]]))
    if 360.0 - gaps.max() < 20.0:
        raise InseparableBiasError(_single_position_message(data), file=data.folder)


def _check_star_counts(obs: StarObs, nominal: Device, opts: FitOptions, what: str) -> None:
    for i, cam in enumerate(nominal.cameras):
        n = int(np.sum(obs.camera == i))
        if n < opts.min_stars_per_camera:
            raise CalibrationError(f"camera {cam.name}: only {n} {what} stars; at least {opts.min_stars_per_camera} "
                                   "are needed to fit its intrinsics and mount (capture more frames, a longer "
                                   "exposure or a clearer night)")


def _first_fit(nominal: Device, boot: list[Camera], att0: np.ndarray, obs: StarObs, opts: FitOptions):
    """The robust fit on the lost-in-space stars, started from the bootstrap device (its mounts
    moved into the gauge sum omega = 0 together with the attitudes)."""
    r_nom = np.array([c.body_to_optical for c in nominal.cameras])
    mounts0 = np.array([c.body_to_optical for c in boot])
    mounts0, att0 = regauge_mean_zero(mounts0, r_nom, att0)
    free = DEFAULT_FREE + (("k2",) if opts.k2 == "on" else ()) + (
        ("p1", "p2") if opts.tangential == "on" else ())
    starts = [CameraStart.from_camera(c, free) for c in boot]
    model = CalibrationModel(tuple(nominal.cameras), starts, mounts0, att0)
    state, noise, _ = robust_fit(model, obs, model.x0(), opts, refine=False)
    return model, state.x, noise


def _check_device_ranges(state: FitState, nominal: Device) -> None:
    """The device file holds distortion coefficients in [-10, 10] (hil.device): a fit beyond
    that cannot be written, so it is an error that says which camera and term."""
    intr = state.model.intrinsics(state.x)
    for i, cam in enumerate(nominal.cameras):
        for j, name in enumerate(("k1", "k2", "p1", "p2"), start=3):
            if abs(intr[i, j]) > 10.0:
                raise CalibrationError(f"camera {cam.name}: fitted {name} = {intr[i, j]:.3g} is outside the device "
                                       "file's range [-10, 10]; fit it with the model choice off (--k2 off) or "
                                       "check the device file's focal length")


def _gauge_inputs(data: SessionData, nominal: Device, gauge: str, opts: FitOptions) -> GaugeInputs:
    ref = None
    if data.reference and "azimuth_deg" in data.reference:
        az = float(data.reference["azimuth_deg"])
        if str(data.reference.get("kind", "geodetic")) != "astronomic":
            xi, eta = (data.site.get("dov_arcsec") or (0.0, 0.0))
            _, _, az = geodetic_to_astronomic(float(data.site["lat_deg"]), float(data.site["lon_deg"]), az, xi, eta)
        ref = az
    enc = np.array([s.turntable_deg if s.turntable_deg is not None else np.nan for s in data.samples], dtype=float)
    pos = np.array([s.position if s.position is not None else -1.0 for s in data.samples], dtype=float)
    return GaugeInputs(tilt=np.radians(np.array([s.tilt_deg for s in data.samples])), encoder_deg=enc, position=pos,
                       tilt_reads=np.array([s.tilt_reads for s in data.samples], dtype=int),
                       r_nom=np.array([c.body_to_optical for c in nominal.cameras]), gauge=gauge,
                       fix_bias=opts.fix_bias, reference_deg=ref,
                       nominal_bias=np.radians(np.array(nominal.inclinometer_bias_deg, dtype=float)))


def _parameter_table(names, values, cov) -> list[Parameter]:
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out = []
    for n, v, s in zip(names, values, sig):
        par = n.split(".")[-1]
        if par.endswith("_deg") and par in ("azimuth_deg", "elevation_deg", "roll_deg"):
            out.append(Parameter(n, float(v), float(s * 3600.0), "deg (sigma arcsec)"))
        elif par.endswith("_px"):
            out.append(Parameter(n, float(v), float(s), "px"))
        elif par.endswith("_arcsec"):
            out.append(Parameter(n, float(v), float(s), "arcsec"))
        elif par == "turntable_zero_deg":
            out.append(Parameter(n, float(v), float(s * 3600.0), "deg (sigma arcsec)"))
        else:
            out.append(Parameter(n, float(v), float(s), "1"))
    return out


def _shared_summary(values, cov, g, names, data, opts) -> dict:
    idx = {n: k for k, n in enumerate(names)}
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))

    def vs(name, scale=1.0):
        k = idx[name]
        return [float(values[k]), float(sig[k] * scale)]

    return {"bias_arcsec": [vs("bias_rho_arcsec"), vs("bias_tau_arcsec")],
            "turntable_zero_deg": [float(values[idx["turntable_zero_deg"]]), float(sig[idx["turntable_zero_deg"]])],
            "plumb_offset_arcsec": [vs("plumb_east_arcsec"), vs("plumb_north_arcsec")],
            "axis_tilt_arcsec": [vs("axis_tilt_east_arcsec"), vs("axis_tilt_north_arcsec")],
            "positions": int(g["positions"]), "tilt_reading_sigma_arcsec": float(g["tilt_sigma"] / ARCSEC),
            "tilt_readings_used": int(np.sum(g["tilt_used"])), "axis_conditioning": float(g["axis_conditioning"]),
            "reference_azimuth_deg": None if not data.reference else data.reference.get("azimuth_deg"),
            "reference_sigma_arcsec": None if not data.reference else data.reference.get("sigma_arcsec"),
            "gauge": g["gauge"], "bias_fitted": not opts.fix_bias}


def _calibrated_device(nominal: Device, cams: list[Camera], values, cov, names, shared, gauge, opts, state, noise,
                       data) -> Device:
    """The calibrated device file: cameras with a ``sigma`` table each, the inclinometer bias
    with its 1-sigma, ``[turntable]`` zero and axis tilt, and ``[uncertainty]`` with the gauge,
    the noise model and the full covariance of the reported parameters."""
    npc = len(CAMERA_PARAMS)
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out_cams = []
    for i, cam in enumerate(cams):
        s = sig[i * npc:(i + 1) * npc]
        u, v = field_grid(cam, *opts.grid)
        proj = projection_sigma_arcsec(cam, cov[i * npc:(i + 1) * npc, i * npc:(i + 1) * npc], u, v)
        table = {"focal_length_mm": float(s[0] * cam.pixel_size_um * 1e-3),
                 "principal_point_px": [float(s[1]), float(s[2])],
                 "distortion": [float(s[3]), float(s[4]), float(s[5]), float(s[6]), 0.0],
                 "azimuth_deg": float(s[7]), "elevation_deg": float(s[8]), "roll_deg": float(s[9]),
                 "projection_rms_arcsec": float(np.sqrt(np.mean(proj ** 2))),
                 "projection_max_arcsec": float(proj.max()),
                 "centroid_noise": {"a": float(noise.a[i]), "c_px": float(noise.c[i])}}
        out_cams.append(replace(cam, extra={"sigma": table}))
    b = shared["bias_arcsec"]
    inc = dict(nominal.inclinometer)
    if shared["bias_fitted"]:
        inc["bias_sigma_deg"] = [b[0][1] / 3600.0, b[1][1] / 3600.0]
    inc["sigma_deg"] = [shared["tilt_reading_sigma_arcsec"] / 3600.0] * 2
    tables = dict(nominal.tables)
    tt = dict(tables.get("turntable", {}))
    a0 = shared["turntable_zero_deg"]
    if math.isfinite(a0[0]):
        tt.update({"zero_deg": a0[0], "zero_sigma_deg": a0[1] if math.isfinite(a0[1]) else 0.0,
                   "zero_kind": "astronomic azimuth of X_B at encoder 0"})
    tt["axis_tilt_arcsec"] = [shared["axis_tilt_arcsec"][0][0], shared["axis_tilt_arcsec"][1][0]]
    tables["turntable"] = tt
    tables["uncertainty"] = {
        "method": "star-field calibration (calibration.fit), all frames at once",
        "session": str(data.folder),
        "gauge": gauge,
        "gauge_note": ("body Z = turntable axis; azimuth about it: " + (
            "surveyed reference of X_B at turntable 0" if gauge == "reference" else "mean of the camera mounts"))
        if shared["bias_fitted"] else "body tilt from the inclinometer with the bias held at the nominal value",
        "bias_fitted": bool(shared["bias_fitted"]),
        "plumb_offset_arcsec": [shared["plumb_offset_arcsec"][0][0], shared["plumb_offset_arcsec"][1][0]],
        "stars": int(len(state.obs)), "samples": int(state.model.n_samples),
        "residual_rms_px": _rms_px(state),
        "parameters": names,
        "covariance": [[float(v) for v in row] for row in cov],
        "units": "CAMERA_PARAMS: f_px, cu_px, cv_px (px), k1, k2, p1, p2, azimuth_deg, elevation_deg, roll_deg (deg); "
                 "shared: arcsec, turntable_zero_deg in deg",
    }
    return replace(nominal, cameras=tuple(out_cams),
                   inclinometer_bias_deg=(b[0][0] / 3600.0, b[1][0] / 3600.0) if shared["bias_fitted"]
                   else nominal.inclinometer_bias_deg,
                   inclinometer=inc, tables=tables,
                   name=(nominal.name + " (calibrated)").strip(), source="")


def _rms_px(state: FitState) -> float:
    """RMS per axis (px) of the residuals of a fit."""
    du, dv = pixel_residuals(state.model, state.x, state.obs)
    return float(np.sqrt(np.mean(du ** 2 + dv ** 2) / 2.0))


def _camera_stats(obs, du, dv, inlier, sigma_star, state, nominal, noise) -> dict:
    out = {}
    for i, cam in enumerate(nominal.cameras):
        sel = obs.camera == i
        ins = sel & inlier
        r = np.hypot(du[ins], dv[ins])
        scale = cam.pixel_scale_arcsec()
        floor = np.sqrt(np.mean(sigma_star[ins] ** 2)) if ins.any() else math.nan
        out[cam.name] = {
            "stars": int(sel.sum()), "inliers": int(ins.sum()), "outliers": int((sel & ~inlier).sum()),
            "rms_px": float(np.sqrt(np.mean(r ** 2) / 2.0)) if ins.any() else math.nan,
            "rms_arcsec": float(np.sqrt(np.mean(r ** 2) / 2.0) * scale) if ins.any() else math.nan,
            "noise_floor_px": float(floor),
            "centroider_sigma_px": float(np.sqrt(np.mean(obs.sigma_px[ins] ** 2))) if ins.any() else math.nan,
            "chi2_per_residual": float(np.mean((du[ins] ** 2 + dv[ins] ** 2) / sigma_star[ins] ** 2) / 2.0)
            if ins.any() else math.nan,
            "noise_a": float(noise.a[i]), "noise_c_px": float(noise.c[i]),
            "paper_centroid_px": 0.051,
        }
    return out

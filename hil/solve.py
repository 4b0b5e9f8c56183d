"""Solve one sample: three star frames, tilt, weather and time -> latitude, longitude, azimuth.

The paper's method (sections 1.2-1.3), on the frames and conventions of docs/conventions.md:

1. centroids in each frame (:mod:`hil.centroid`);
2. each centroid's ray in the body frame through the camera model and mount (eqs. 2-3);
3. into the level frame with the inclinometer's tilt, its bias removed (eq. 4);
4. refraction removed from the observed elevation (:mod:`hil.refraction`), giving V_a;
5. the stars identified (:mod:`hil.identify`: lost-in-space or tracking) against the apparent
   ITRS directions V_ITRS of the catalogue at the exposure's UTC (:mod:`hil.apparent`);
6. Wahba's problem V_a ~ R V_ITRS (eqs. 8-10) solved by SVD with each star weighted by its
   centroid uncertainty, outliers rejected, then re-solved with the diurnal aberration of the
   solved site; R gives the astronomic Phi, Lambda (row 3) and A (row 1);
7. the covariance of R (QUEST measurement model) carried to Phi, Lambda, A;
8. the geodetic values through the deflection of the vertical (eqs. 11-12, :mod:`hil.dov`).

:class:`Solver` keeps what is costly to build (catalogue, index, apparent-place cache) and solves
sample after sample; :meth:`Solver.solve` takes frames as arrays in memory, so scripts need no
files. Results are :class:`Fix` objects whose :meth:`Fix.record` is the fix record of docs/formats.md.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from hil import frames as fr
from hil.apparent import ApparentSky
from hil.catalog import StarCatalog, load_catalog
from hil.centroid import Centroids, extract_centroids, extract_centroids_many, extract_centroids_near_many
from hil.device import Device
from hil.dov import ConstantDeflection, astronomic_to_geodetic
from hil.errors import InputError
from hil.iers import EarthOrientation, IERSRangeWarning
from hil.identify import (CALIBRATION_SIGMA, Identification, gate_sigma, identify_lost_in_space, identify_tracking,
                          load_index)
from hil.refraction import Met
from hil.starfield import boresights_level, level_rays, observed_level, predict_pixels
from hil.starindex import index_max_sep_rad
from hil.timescale import as_utc_jd
from hil.units import ARCSEC
from hil.wahba import attitude_covariance, svd_rotation

_NO_STARS = extract_centroids(np.zeros((64, 64), np.uint16))  # a camera without a frame: a blank
#: A chi with 3 degrees of freedom exceeds this with probability 1e-5 (scipy.stats.chi.isf(1e-5, 3)).
PRIOR_CHI3 = 5.089


@dataclass
class Fix:
    """The solution of one sample. Angles in degrees, sigmas and residuals in arcseconds."""

    ok: bool
    sample: int | None = None
    utc: str | None = None
    reason: str = ""
    lat_deg: float = float("nan")
    lon_deg: float = float("nan")
    azimuth_deg: float = float("nan")
    geodetic: dict | None = None
    sigma_arcsec: dict | None = None
    stars_used: int = 0
    residual_rms_arcsec: float = float("nan")
    stars: list = field(default_factory=list)
    mode: str = ""
    p_false: float = float("nan")
    rotation: np.ndarray | None = field(default=None, repr=False)
    timings_ms: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    #: tracking fixes: (search radius px, camera -> (n, 2) predicted u, v px) of the windows the
    #: centroider measured (what the ``stamps`` frame policy keeps, :mod:`hil.stamps`); else None
    windows: tuple | None = field(default=None, repr=False)

    def record(self) -> dict:
        """The fix record of docs/formats.md (one JSON object)."""
        out = {"sample": self.sample, "utc": self.utc, "ok": self.ok}
        if not self.ok:
            out["reason"] = self.reason
            if self.timings_ms:
                out["timings_ms"] = {k: round(v, 3) for k, v in self.timings_ms.items()}
            return out
        out["astronomic"] = {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "azimuth_deg": self.azimuth_deg}
        out["geodetic"] = self.geodetic
        out["sigma_arcsec"] = self.sigma_arcsec
        out["stars_used"] = self.stars_used
        out["residual_rms_arcsec"] = round(self.residual_rms_arcsec, 4)
        out["mode"] = self.mode
        out["p_false"] = self.p_false
        out["stars"] = self.stars
        out["timings_ms"] = {k: round(v, 3) for k, v in self.timings_ms.items()}
        if self.warnings:
            out["warnings"] = self.warnings
        return out


@dataclass
class Prior:
    """A prior for tracking: astronomic latitude, longitude, azimuth (deg) and a 1-sigma (deg)."""

    lat_deg: float
    lon_deg: float
    azimuth_deg: float
    sigma_deg: float = 1.0

    def rotation(self) -> np.ndarray:
        return fr.itrs_to_level(math.radians(self.lat_deg), math.radians(self.lon_deg), math.radians(self.azimuth_deg))


@dataclass
class SolverOptions:
    """Tunable parts of the solve (defaults are the suite's recommended settings)."""

    index_mag_limit: float = 7.5        # catalogue depth of the identification index (Hp)
    refraction_model: str = "refco"     # "refco" (ERFA) or "bennett" (paper's modified Bennett)
    sigma_threshold: float = 5.0        # detection significance
    max_stars_per_frame: int = 40
    model_floor_arcsec: float = 0.3     # per-star error added in quadrature to the centroid error
    # per-axis pointing error of a camera whose device-file entry has no calibration ``sigma`` table
    calibration_sigma_arcsec: float = CALIBRATION_SIGMA / ARCSEC
    outlier_sigma: float = 5.0          # residuals above this many sigma are rejected
    tracking_radius_px: float = 12.0    # search window around predictions in tracking mode
    tracking_min_stars: int = 2
    tracking_max_window_px: float = 40.0   # priors looser than this search the whole frame
    tracking_mag_limit: float = 7.3      # catalogue depth of the predicted stars in tracking
    tracking_check_mag: float = 6.5      # predicted stars this bright must mostly be found
    tracking_max_windows: int = 12       # windows per camera, brightest predicted stars first
    blend_radius_arcsec: float = 60.0   # a catalogue neighbour this close ...
    blend_delta_mag: float = 3.0        # ... and at most this much fainter marks a star as blended


def blended_stars(catalog: StarCatalog, full: StarCatalog, radius_arcsec: float, delta_mag: float) -> np.ndarray:
    """Flag the stars of ``catalog`` with a neighbour in ``full`` within ``radius_arcsec`` that is
    at most ``delta_mag`` fainter: their images merge and the centroid is biased towards the
    neighbour (by up to the separation times the flux ratio), so they are not used in the fit."""
    from scipy.spatial import cKDTree

    chord = 2.0 * math.sin(0.5 * radius_arcsec * ARCSEC)
    deep = full.select(np.nonzero(full.mag <= catalog.mag.max() + delta_mag)[0])
    tree = cKDTree(deep.unit_vectors())
    out = np.zeros(len(catalog), dtype=bool)
    for i, near in enumerate(tree.query_ball_point(catalog.unit_vectors(), chord)):
        # the star itself is among ``near`` (distance 0): a second one within delta_mag counts
        out[i] = len(near) > 1 and np.sum(deep.mag[near] <= catalog.mag[i] + delta_mag) > 1
    return out


class Solver:
    """Solve samples for one device (a calibrated device file gives the best results).

    ``dov`` is a deflection source with ``.at(lat_deg, lon_deg) -> (xi, eta)`` arcsec
    (:mod:`hil.dov`); ``eop`` the Earth orientation (default: the IERS table shipped with
    astropy-iers-data).
    """

    def __init__(self, device: Device, *, eop: EarthOrientation | None = None, dov=None,
                 options: SolverOptions | None = None, catalog: StarCatalog | None = None, progress=None):
        self.device = device
        self.options = options or SolverOptions()
        self.eop = eop if eop is not None else EarthOrientation.from_finals()
        self.dov = dov if dov is not None else ConstantDeflection()
        base = catalog if catalog is not None else load_catalog()
        self.catalog = base.brighter_than(self.options.index_mag_limit)
        self.index = load_index(self.catalog, self.options.index_mag_limit, index_max_sep_rad(self.device.cameras),
                                progress=progress)
        self.sky = ApparentSky(self.catalog.ra, self.catalog.dec, self.catalog.pmra, self.catalog.pmdec,
                               self.catalog.plx, self.eop)
        self.blended = blended_stars(self.catalog, base, self.options.blend_radius_arcsec,
                                     self.options.blend_delta_mag)
        self._calibration = np.array([self._calibration_sigma(c) for c in device.cameras])
        self._gate_sigma = gate_sigma(float(self._calibration.max()))
        self._radius = np.array([c.half_diagonal_rad for c in device.cameras])
        # tracking predicts the stars to tracking_mag_limit, brightest first (ties by row)
        by_mag = np.argsort(self.catalog.mag, kind="stable")
        self._tracking_order = by_mag[self.catalog.mag[by_mag] <= self.options.tracking_mag_limit]

    def _calibration_sigma(self, cam) -> float:
        """Per-axis 1-sigma (rad) of a camera's pointing: from its calibration (the device file's
        ``sigma.projection_rms_arcsec``, an RMS over both axes), else the option's default."""
        rms = (cam.extra.get("sigma") or {}).get("projection_rms_arcsec")
        if isinstance(rms, (int, float)) and math.isfinite(rms) and rms >= 0.0:
            return float(rms) / math.sqrt(2.0) * ARCSEC
        return self.options.calibration_sigma_arcsec * ARCSEC

    # ------------------------------------------------------------------ per-sample solve
    def solve(self, frames: dict[str, np.ndarray], utc, tilt_deg, met: dict | Met | None, *,
              prior: Prior | None = None, sample: int | None = None, height_m: float | None = None) -> Fix:
        """Solve one sample from frames in memory.

        frames: camera name -> 2-D uint16/uint8 frame; utc: ISO 8601 string with Z (mid-exposure);
        tilt_deg: the inclinometer reading (rho, tau) in degrees (the device file's bias is removed
        here); met: {"temperature_c", "pressure_hpa", "humidity_pct"}; prior: tracking prior (None:
        lost-in-space). Never raises for bad sample data: returns ``Fix(ok=False, reason=...)``.
        """
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", IERSRangeWarning)
            fix = self._solve(frames, utc, tilt_deg, met, prior=prior, sample=sample, height_m=height_m)
        fix.warnings.extend(sorted({str(w.message) for w in caught if issubclass(w.category, IERSRangeWarning)}))
        return fix

    def _solve(self, frames, utc, tilt_deg, met, *, prior, sample, height_m) -> Fix:
        utc_text = utc if isinstance(utc, str) else None
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        try:
            jd = as_utc_jd(utc)
            tilt = self._tilt(tilt_deg)
            met_obj = self._met(met)
            frames = self._check_frames(frames)
        except (InputError, ValueError) as exc:
            return Fix(ok=False, sample=sample, utc=utc_text, reason=str(exc))
        bias = self.device.inclinometer_bias_deg  # reading = true tilt + bias (docs/formats.md)
        r_b_a = fr.body_to_level(tilt[0] - math.radians(bias[0]), tilt[1] - math.radians(bias[1]))
        prior_r = prior.rotation() if prior is not None else None

        # 5 (first half): the catalogue's geocentric apparent places, for prediction and matching
        t = time.perf_counter()
        ref = self.sky.itrs_unit(jd)
        timings["apparent"] = 1e3 * (time.perf_counter() - t)

        # 1-4: centroids -> level-frame vectors with refraction removed; 5: identification.
        # Tracking measures only windows about the predicted stars; if that fails, the whole
        # frames are searched and identified lost-in-space.
        windowed = prior is not None and self._window_px(prior) <= self.options.tracking_max_window_px
        ident = None
        for attempt in ("windows", "frames") if windowed else ("frames",):
            t = time.perf_counter()
            if attempt == "windows":
                cents = self._centroids_near(frames, ref, prior_r, r_b_a, met_obj, self._window_px(prior), jd)
                if cents is None:
                    continue
            else:
                cents = self._centroids(frames)
            timings["centroids"] = timings.get("centroids", 0.0) + 1e3 * (time.perf_counter() - t)
            obs_level, obs_sigma = self._level_vectors(cents, r_b_a, met_obj)
            n_obs = sum(len(c) for c in cents)
            if n_obs < 2:
                return Fix(ok=False, sample=sample, utc=utc_text, timings_ms=timings,
                           reason=f"only {n_obs} star(s) detected in all cameras; at least 2 are needed")
            t = time.perf_counter()
            ident = self._identify(obs_level, ref, prior, prior_r, r_b_a, windowed=(attempt == "windows"))
            timings["identify"] = timings.get("identify", 0.0) + 1e3 * (time.perf_counter() - t)
            if not ident.ok:
                continue
            # 6-7: weighted Wahba with outlier rejection, then once more with the diurnal aberration
            t = time.perf_counter()
            fit = self._fit(ident, obs_level, obs_sigma, ref, jd, height_m)
            timings["wahba"] = timings.get("wahba", 0.0) + 1e3 * (time.perf_counter() - t)
            if isinstance(fit, str):
                ident.ok, ident.reason = False, fit
                continue
            break
        if ident is None or not ident.ok:
            return Fix(ok=False, sample=sample, utc=utc_text, timings_ms=timings,
                       reason=f"stars not identified ({ident.reason if ident else 'no stars in the predicted windows'})")
        r_mat, keep, res, b, sig = fit
        lat, lon, az = fr.level_from_attitude(r_mat)
        cov = self._angle_covariance(r_mat, b[keep], sig[keep], res[keep], ident.cameras[keep])
        fix = self._fix(sample, utc_text, r_mat, lat, lon, az, cov, cents, ident, keep, res, height_m, sig)
        fix.mode = "tracking" if prior is not None and ident.mode == "tracking" else "lost-in-space"
        if attempt == "windows":
            fix.windows = self._windows
        fix.p_false = float(ident.p_false)
        timings["total"] = 1e3 * (time.perf_counter() - t0)
        fix.timings_ms = timings
        return fix

    def _fit(self, ident: Identification, obs_level, obs_sigma, ref, jd, height_m):
        """Eqs. 8-10 on the identified pairs: (R, used mask, residuals, b, sigma), or the reason
        (a string) when fewer than two stars agree with the fit within ``outlier_sigma``."""
        cam_i, obs_i, cat_i = ident.cameras, ident.obs, ident.catalog
        start = np.cumsum([0] + [len(v) for v in obs_level[:-1]])  # camera c's stars from start[c]
        b = np.concatenate(obs_level)[start[cam_i] + obs_i]
        sig = np.concatenate(obs_sigma)[start[cam_i] + obs_i]
        keep = ~self.blended[cat_i]  # a close pair merges into one biased centroid
        if keep.sum() < 3:
            keep[:] = True
        r_mat = ident.R
        for site_pass in range(2):
            if site_pass == 1:
                lat, lon, _ = fr.level_from_attitude(r_mat)
                ref_m = self.sky.itrs_unit(jd, site=(lat, lon, height_m or 0.0), index=cat_i)
            else:
                ref_m = ref[cat_i]
            r_mat, keep, scale = self._robust_wahba(b, ref_m, sig, keep)
        res = fr.angle_between(b, ref_m @ r_mat.T)
        good = res <= self.options.outlier_sigma * scale * sig
        if good.sum() < 2:
            worst = float(np.max(res / sig))
            return (f"the identified stars do not fit one attitude ({int(good.sum())} of {len(res)} within "
                    f"{self.options.outlier_sigma:g} sigma; worst {worst:.1f} sigma)")
        return r_mat, keep, res, b, sig

    # ------------------------------------------------------------------ pieces
    @staticmethod
    def _tilt(tilt_deg) -> tuple[float, float]:
        if tilt_deg is None:
            raise InputError("no tilt reading", field="tilt_deg")
        try:
            rho, tau = (float(x) for x in tilt_deg)
        except (TypeError, ValueError):
            raise InputError(f"expected two numbers (deg), got {tilt_deg!r}", field="tilt_deg") from None
        if not (math.isfinite(rho) and math.isfinite(tau)):
            raise InputError(f"tilt is not finite: ({rho}, {tau})", field="tilt_deg")
        if abs(rho) > 30 or abs(tau) > 30:
            raise InputError(f"tilt ({rho}, {tau}) deg is beyond 30 deg", field="tilt_deg")
        return tuple(math.radians(x) for x in (rho, tau))  # type: ignore[return-value]

    def _met(self, met) -> Met:
        if met is None:
            raise InputError("no weather reading (refraction cannot be removed)", field="met")
        if isinstance(met, Met):
            return met
        try:
            return Met(temperature_c=met["temperature_c"], pressure_hpa=met["pressure_hpa"],
                       humidity_pct=met["humidity_pct"])
        except (KeyError, TypeError) as exc:
            raise InputError(f"expected temperature_c, pressure_hpa and humidity_pct ({exc})", field="met") from None

    def _check_frames(self, frames: dict) -> list[np.ndarray | None]:
        if not isinstance(frames, dict):
            raise InputError("frames must map camera names to arrays", field="frames")
        unknown = sorted(set(frames) - set(self.device.camera_names))
        if unknown:
            raise InputError(f"camera(s) {', '.join(unknown)} not in the device file "
                             f"(it has: {', '.join(self.device.camera_names)})", field="frames")
        out = []
        for cam in self.device.cameras:
            img = frames.get(cam.name)
            if img is None:
                out.append(None)
                continue
            img = np.asarray(img)
            if img.ndim != 2 or img.shape != (cam.height, cam.width):
                raise InputError(f"frame of camera '{cam.name}' is {img.shape}, expected ({cam.height}, {cam.width})",
                                 field=f"frames.{cam.name}")
            if img.dtype not in (np.uint8, np.uint16):
                raise InputError(f"frame of camera '{cam.name}' has dtype {img.dtype}, expected uint8 or uint16",
                                 field=f"frames.{cam.name}")
            out.append(img)
        if all(f is None for f in out):
            raise InputError("no frames", field="frames")
        return out

    def _window_px(self, prior: Prior) -> float:
        """Search radius (px) about predicted stars: 3 sigma of the prior plus a margin."""
        f = max(c.f_px for c in self.device.cameras)
        return 3.0 * math.radians(prior.sigma_deg) * f + self.options.tracking_radius_px

    def _centroids_near(self, frames, ref, prior_r, r_b_a, met, radius_px, jd) -> list[Centroids] | None:
        """Tracking: measure stars only in windows about the catalogue stars predicted by the
        prior (refraction applied to the prediction), all cameras' windows in one batched fit.
        None if fewer than two stars are found or most bright predicted stars are missing.
        ``ref``: the geocentric ITRS directions at UTC ``jd`` (``self.sky.itrs_unit(jd)``)."""
        cams = [(k, cam) for k, (cam, img) in enumerate(zip(self.device.cameras, frames)) if img is not None]
        bores = np.array([r_b_a @ cam.boresight_body for _, cam in cams])  # level frame (C, 3)
        order = self._tracking_order  # the stars to tracking_mag_limit, brightest first
        dots = self._tracking_cosines(jd, prior_r.T @ bores.T)  # (C, len(order))
        nears = [order[dots[j] > math.cos(cam.half_diagonal_rad + 0.01)] for j, (_, cam) in enumerate(cams)]
        allnear = np.concatenate(nears)
        v_all = observed_level(ref[allnear], prior_r, met, self.options.refraction_model)
        plans, lo = [], 0  # (camera index, predicted uv, which predictions are bright)
        for (k, cam), near in zip(cams, nears):
            u, v, front = predict_pixels(cam, v_all[lo:lo + near.size], r_b_a)
            lo += near.size
            inside = np.nonzero(front & cam.in_image(u, v, margin=-radius_px))[0]
            inside = inside[: self.options.tracking_max_windows]  # the brightest predicted stars
            plans.append((k, np.column_stack([u[inside], v[inside]]),
                          self.catalog.mag[near[inside]] <= self.options.tracking_check_mag))
        found = extract_centroids_near_many([frames[k] for k, _, _ in plans], [uv for _, uv, _ in plans],
                                            radius_px, sigma_threshold=self.options.sigma_threshold)
        self._windows = (radius_px, {self.device.cameras[k].name: uv for k, uv, _ in plans})
        out = [_NO_STARS] * len(frames)
        bright_predicted = bright_found = 0
        for (k, _, bright), c in zip(plans, found):
            out[k] = c
            bright_predicted += int(bright.sum())
            bright_found += int(np.isin(np.nonzero(bright)[0], c.prediction).sum())
        if sum(len(c) for c in out) < self.options.tracking_min_stars:
            return None
        # with a right prior nearly every bright predicted star is there; if most are missing the
        # head has moved and what the windows hold is chance: search the whole frames instead
        if bright_predicted >= 2 and bright_found < 0.5 * bright_predicted:
            return None
        return out

    def _tracking_cosines(self, jd, m) -> np.ndarray:
        """Cosines (C, len(order)) of the tracking order's stars to the C directions ``m`` (3, C)
        (level-frame boresights taken to the ITRS), from the cached CIRS directions of that order
        (``ref = cirs @ R_c2t^T``, so ``ref @ m = cirs @ (R_c2t^T m)``): one product of contiguous
        rows instead of the whole catalogue's and three strided gathers. The cosines can differ
        from ``ref @ m`` in the last bit, which only matters for a star at the 0.01-rad margin
        beyond a frame's corner, where no window is placed."""
        c2t = self.sky.cirs_to_itrs(jd)
        return np.ascontiguousarray((c2t.T @ m).T) @ self.sky.cirs_columns(jd, self._tracking_order)

    def _centroids(self, frames) -> list[Centroids]:
        """Full-frame centroids of every camera (one batched fit for all frames)."""
        live = [k for k, img in enumerate(frames) if img is not None]
        found = extract_centroids_many([frames[k] for k in live], sigma_threshold=self.options.sigma_threshold,
                                       max_stars=self.options.max_stars_per_frame)
        out = [_NO_STARS] * len(frames)
        for k, c in zip(live, found):
            out[k] = c
        return out

    def _level_vectors(self, cents, r_b_a, met):
        """Centroids -> level-frame unit vectors with refraction removed (eqs. 2-4), and each
        star's 1-sigma direction error (rad): its centroid error and the model floor."""
        obs_sigma = []
        for cam, c in zip(self.device.cameras, cents):
            sig_px = np.sqrt(0.5 * (c.sigma_u ** 2 + c.sigma_v ** 2))
            obs_sigma.append(np.hypot(sig_px / cam.f_px, self.options.model_floor_arcsec * ARCSEC))
        return level_rays(self.device.cameras, cents, r_b_a, met, self.options.refraction_model), obs_sigma

    def _identify(self, obs_level, ref, prior: Prior | None, prior_r, r_b_a,
                  windowed: bool = False) -> Identification:
        """Tracking when there is a prior, lost-in-space otherwise or when tracking the whole frames
        fails; ``windowed``: the stars were measured in windows about the prior's predictions
        (then a failed tracking is left for the caller to retry on the whole frames)."""
        if prior is not None:
            ident = identify_tracking(obs_level, ref, prior_r, math.radians(prior.sigma_deg), sigma_rad=self._gate_sigma)
            if ident.ok:
                ident.reason = self._tracking_doubt(ident, prior_r, math.radians(prior.sigma_deg),
                                                    sum(len(v) for v in obs_level) if windowed else 0)
                ident.ok = not ident.reason
            if ident.ok or windowed:
                ident.mode = "tracking"
                return ident
        bores = boresights_level(self.device.cameras, obs_level, r_b_a)
        ident = identify_lost_in_space(obs_level, bores, self._radius, ref, self.index, sigma_rad=self._gate_sigma)
        ident.mode = "lost-in-space"
        return ident

    @staticmethod
    def _tracking_doubt(ident: Identification, prior_r, prior_sigma: float, n_windowed: int) -> str:
        """Why a tracking solution is not to be trusted, or "".

        * It must agree with its prior: the rotation between them is, for isotropic errors of
          per-axis sigma ``hypot(prior, solution)``, that sigma times a chi with 3 degrees of
          freedom, which exceeds :data:`PRIOR_CHI3` once in 1e5. Beyond it the head has moved
          (or the prior is wrong) and the matches are chance coincidences.
        * Stars measured in windows about the prior's predictions are nearly all those stars: a
          solution explaining fewer than half of them rests on something else (an outlier the
          matching built on, or chance in the windows), as the windows' own check
          (:meth:`_centroids_near`) says of missing bright stars.
        """
        off = fr.rotation_angle(prior_r, ident.R)
        limit = PRIOR_CHI3 * math.hypot(prior_sigma, ident.sigma_rad)
        if off > limit:
            return (f"tracking solution {math.degrees(off):.4f} deg from its prior "
                    f"(limit {math.degrees(limit):.4f} deg)")
        if ident.n_matched < 0.5 * n_windowed:
            return f"tracking explained {ident.n_matched} of the {n_windowed} stars found in the windows"
        return ""

    def _robust_wahba(self, b, ref, sig, keep):
        """Weighted SVD (weights 1/sigma^2; Markley's method, eq. 10, on vectors already checked
        here), then reject residuals above ``outlier_sigma``."""
        keep = keep.copy()
        w = 1.0 / sig ** 2
        r_mat = svd_rotation(b[keep], ref[keep], w[keep])
        for _ in range(5):
            res = fr.angle_between(b, ref @ r_mat.T)
            # a posteriori scale, robust: the residual angle of a star is Rayleigh distributed
            # with median 1.1774 sigma, so an under-estimated centroid error does not reject
            # good stars while one bad star cannot inflate the scale and hide itself
            chi = res[keep] / sig[keep]
            scale = max(1.0, float(np.median(chi)) / 1.1774) if keep.sum() > 3 else 1.0
            new_keep = res <= self.options.outlier_sigma * scale * sig
            if new_keep.sum() < 2:
                new_keep = keep
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
            r_mat = svd_rotation(b[keep], ref[keep], w[keep])
        return r_mat, keep, scale

    def _angle_covariance(self, r_mat, b, sig, res, cams) -> np.ndarray:
        """Covariance (rad^2) of (Phi, Lambda, A) from the attitude covariance of R: the stars'
        own errors (scaled up when the residuals are larger than the model) plus the pointing
        errors of the cameras' models (:meth:`_pointing_covariance`)."""
        p = attitude_covariance(b, 1.0 / sig ** 2, sig)
        dof = max(2 * len(b) - 3, 1)
        scale = max(1.0, float(np.sum((res / sig) ** 2) / dof))  # residuals larger than the model
        p = p * scale + self._pointing_covariance(b, 1.0 / sig ** 2, cams)
        base = np.array(fr.level_from_attitude(r_mat))
        jac = np.zeros((3, 3))
        h = 1e-7
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            pert = np.array(fr.level_from_attitude(fr.small_rotation(d) @ r_mat))
            diff = pert - base
            diff[1:] = (diff[1:] + np.pi) % (2 * np.pi) - np.pi
            jac[:, k] = diff / h
        return jac @ p @ jac.T

    def _pointing_covariance(self, b, w, cams) -> np.ndarray:
        """Attitude covariance (rad^2, level frame) from each camera's pointing error: a small
        rotation phi_c of all of camera c's rays, per-axis 1-sigma s_c across its boresight n_c,
        the same for all its stars (so it does not average down with their number).

        To first order the weighted fit turns by ``dtheta = -H^-1 sum_c G_c phi_c``, with
        ``H = sum_i w_i (I - b_i b_i^T)`` and ``G_c`` the same sum over camera c's stars
        (``b x (phi x b) = (I - b b^T) phi``; see :func:`hil.wahba.attitude_covariance`), so
        ``P = H^-1 (sum_c s_c^2 G_c (I - n_c n_c^T) G_c^T) H^-1``. One camera alone passes its
        pointing error on whole; three cameras average theirs."""
        proj = np.eye(3) - b[:, :, None] * b[:, None, :]
        g_all = np.einsum("k,kij->kij", w, proj)
        acc = np.zeros((3, 3))
        for c in np.unique(cams):
            mine = cams == c
            g = g_all[mine].sum(axis=0)
            n = fr.unit(b[mine].sum(axis=0))
            acc += self._calibration[c] ** 2 * (g @ (np.eye(3) - np.outer(n, n)) @ g.T)
        h_inv = np.linalg.inv(g_all.sum(axis=0))
        return h_inv @ acc @ h_inv

    def _fix(self, sample, utc, r_mat, lat, lon, az, cov, cents, ident, keep, res, height_m, star_sig) -> Fix:
        cam_i, obs_i, cat_i = ident.cameras, ident.obs, ident.catalog
        lat_d, lon_d, az_d = math.degrees(lat), math.degrees(lon), math.degrees(az)
        sig = np.sqrt(np.maximum(np.diag(cov), 0.0)) / ARCSEC
        xi, eta = self.dov.at(lat_d, lon_d)
        glat, glon, gaz = astronomic_to_geodetic(lat_d, lon_d, az_d, xi, eta)
        stars = []
        for c, k, j, ok, r, s in zip(cam_i, obs_i, cat_i, keep, res, star_sig):
            cent = cents[c]
            stars.append({
                "camera": self.device.cameras[c].name,
                "u": round(float(cent.u[k]), 3), "v": round(float(cent.v[k]), 3),
                "hip": int(self.catalog.hip[j]), "mag": round(float(self.catalog.mag[j]), 2),
                "residual_arcsec": round(float(r / ARCSEC), 3), "sigma_arcsec": round(float(s / ARCSEC), 3),
                "used": bool(ok),
            })
        used = res[keep]
        return Fix(
            ok=True, sample=sample, utc=utc, lat_deg=lat_d, lon_deg=lon_d, azimuth_deg=az_d,
            geodetic={"lat_deg": glat, "lon_deg": glon, "azimuth_deg": gaz,
                      "height_m": None if height_m is None else float(height_m),
                      "dov_arcsec": [float(xi), float(eta)]},
            sigma_arcsec={"lat": round(float(sig[0]), 4), "lon": round(float(sig[1]), 4),
                          "azimuth": round(float(sig[2]), 4)},
            stars_used=int(keep.sum()),
            residual_rms_arcsec=float(np.sqrt(np.mean(used ** 2)) / ARCSEC),
            stars=stars, rotation=r_mat,
        )

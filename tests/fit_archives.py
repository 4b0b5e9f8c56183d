"""A small synthetic fit archive (the dict calibration.result.CalibrationResult.to_json writes)
for the tests of the verdict, the report and the calibrate commands that need no capture: three cameras of the paper's
head, Gaussian residuals of a known sigma, a projection grid and cross-validation ratios chosen
by the test."""

from __future__ import annotations

import numpy as np

from hil.device import nominal_device


def synthetic_fit(*, ratios=(1.0, 1.0, 1.0), sigma_px=0.08, chi2=1.0, positions=8, stars=600, seed=3,
                  crossval=True, bias_fitted=True, outliers=5, values=None) -> dict:
    """A fit archive: per camera ``stars`` residuals ~ N(0, sigma_px) per axis, ``outliers`` of
    them flagged, ``chi2`` per residual, cross-validation ``ratios``, ``positions`` turntable
    positions; ``values`` overrides parameter values by name (e.g. {"cam0.k1": 9.5})."""
    rng = np.random.default_rng(seed)
    dev = nominal_device()
    device = dev.to_dict()
    names = [c["name"] for c in device["camera"]]
    st = {k: [] for k in ("camera", "sample", "u", "v", "hip", "mag", "sigma_centroid_px", "sigma_px", "du_px",
                          "dv_px", "inlier")}
    stats, params, proj, cv_cams = {}, [], [], {}
    for i, (cam, name) in enumerate(zip(dev.cameras, names)):
        w, h = cam.resolution
        n = stars
        st["camera"] += [i] * n
        st["sample"] += list(rng.integers(0, 8 * positions, n))
        st["u"] += list(rng.uniform(10, w - 10, n))
        st["v"] += list(rng.uniform(10, h - 10, n))
        st["hip"] += list(range(n))
        st["mag"] += list(rng.uniform(3, 8, n))
        st["sigma_centroid_px"] += [sigma_px / 2.4] * n
        st["sigma_px"] += [sigma_px] * n
        st["du_px"] += list(rng.normal(0, sigma_px, n))
        st["dv_px"] += list(rng.normal(0, sigma_px, n))
        st["inlier"] += [k >= outliers for k in range(n)]
        stats[name] = {"stars": n, "inliers": n - outliers, "outliers": outliers, "rms_px": sigma_px * np.sqrt(chi2),
                       "rms_arcsec": sigma_px * np.sqrt(chi2) * cam.pixel_scale_arcsec(), "noise_floor_px": sigma_px,
                       "centroider_sigma_px": sigma_px / 2.4, "chi2_per_residual": chi2, "noise_a": 2.4,
                       "noise_c_px": 0.0, "paper_centroid_px": 0.051}
        for par, v, s, unit in (("f_px", cam.f_px, 2.0, "px"), ("cu_px", cam.principal_point_px[0], 5.0, "px"),
                                ("cv_px", cam.principal_point_px[1], 5.0, "px"), ("k1", 0.1, 0.01, "1"),
                                ("k2", 0.0, 0.0, "1"), ("p1", 0.0, 0.0, "1"), ("p2", 0.0, 0.0, "1"),
                                ("azimuth_deg", cam.azimuth_deg, 60.0, "deg (sigma arcsec)")):
            params.append({"name": f"{name}.{par}", "value": float(v), "sigma": s, "unit": unit})
        u, v = np.meshgrid(np.linspace(0, w - 1, 17), np.linspace(0, h - 1, 13))
        sig = 0.1 + 0.05 * ((u - w / 2) ** 2 + (v - h / 2) ** 2) / (w * w / 4)
        proj.append({"camera": name, "u": u.ravel().tolist(), "v": v.ravel().tolist(),
                     "sigma_arcsec": sig.ravel().tolist(), "shape": [13, 17]})
        pred = np.sqrt(2.0) * sig.ravel()
        cv_cams[name] = {"rms_difference_arcsec": float(ratios[i] * np.sqrt(np.mean(pred ** 2))),
                         "rms_predicted_arcsec": float(np.sqrt(np.mean(pred ** 2))), "ratio": float(ratios[i]),
                         "max_difference_arcsec": float(ratios[i] * pred.max()),
                         "grid": {"u": u.ravel().tolist(), "v": v.ravel().tolist(), "shape": [13, 17],
                                  "difference_arcsec": (ratios[i] * pred).tolist(), "predicted_arcsec": pred.tolist()}}
    for p in params:
        if values and p["name"] in values:
            p["value"] = values[p["name"]]
    n_res = 2 * 3 * stars
    shared = {"bias_arcsec": [[18.0, 0.15], [-27.0, 0.15]], "turntable_zero_deg": [float("nan"), float("nan")],
              "plumb_offset_arcsec": [[0.0, 0.2], [0.0, 0.2]], "axis_tilt_arcsec": [[0.0, 0.1], [0.0, 0.1]],
              "positions": positions, "tilt_reading_sigma_arcsec": 1.0, "tilt_readings_used": 64,
              "axis_conditioning": 0.5, "reference_azimuth_deg": None, "gauge": "cameras",
              "bias_fitted": bias_fitted}
    return {"format": "celestial-hil calibration fit 1", "device": device, "nominal": device, "gauge": "cameras",
            "bias_fitted": bias_fitted, "parameters": params, "names": [p["name"] for p in params],
            "covariance": [], "correlations": [], "noise": {"a": [2.4] * 3, "c_px": [0.0] * 3}, "stars": st,
            "samples": [], "skipped": [], "empty_frames": {}, "shared": shared,
            "tangential": {"criterion": "BIC", "cameras": {n: {} for n in names}},
            "stats": {**stats, "fit": {"stars": 3 * (stars - outliers), "outliers": 3 * outliers, "parameters": 120,
                                       "residuals": n_res, "chi2": chi2 * n_res, "dof": n_res - 120,
                                       "samples": 8 * positions}},
            "projection": proj,
            "crossval": ({"ok": True, "split": "alternate positions", "samples": [32, 32], "stars": [900, 900],
                          "cameras": cv_cams, "bias_difference_arcsec": [0.1, -0.1]} if crossval else None),
            "timings": {"total_s": 1.0}, "warnings": []}

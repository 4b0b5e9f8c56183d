"""What a calibration produced (:class:`CalibrationResult`) and its fit archive.

The calibrated device, every reported parameter with its 1-sigma and the full covariance, the
per-star residuals and flags, the statistics and the timings. :meth:`CalibrationResult.save`
writes the device file and the fit archive ``NAME.fit.json`` (:func:`fit_archive_path`) that
:mod:`calibration.report` draws.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calibration.gauge import GaugeInputs
from calibration.lsq import NoiseModel
from calibration.model import CAMERA_PARAMS, CalibrationModel, StarObs, field_grid, projection_sigma_arcsec
from calibration.options import CalibrationError
from calibration.shared import final_covariance
from calibration.verdict import judge
from hil.camera import Camera
from hil.device import Device
from hil.session import json_default, json_ready


@dataclass
class Parameter:
    """One reported parameter: name, value and 1-sigma in ``unit``."""

    name: str
    value: float
    sigma: float
    unit: str



@dataclass
class CalibrationResult:
    """Everything a calibration produced (see :func:`calibrate_session`)."""

    device: Device
    nominal: Device
    names: list[str]
    values: np.ndarray
    cov: np.ndarray
    parameters: list[Parameter]
    gauge: str
    bias_fitted: bool
    stars: StarObs
    du: np.ndarray
    dv: np.ndarray
    inlier: np.ndarray
    noise: NoiseModel
    sigma_star: np.ndarray
    samples: list[dict]
    skipped: list[tuple[int, str]]
    empty_frames: dict
    tangential: dict
    shared: dict
    stats: dict
    crossval: dict | None
    timings: dict
    warnings: list[str] = field(default_factory=list)
    model: CalibrationModel | None = field(default=None, repr=False)
    x: np.ndarray | None = field(default=None, repr=False)
    cov_x: np.ndarray | None = field(default=None, repr=False)
    gauge_inputs: GaugeInputs | None = field(default=None, repr=False)

    def gauge_view(self, gauge: str) -> tuple[list[Camera], np.ndarray, np.ndarray]:
        """The same fit in another azimuth gauge ("cameras" or "reference"): (cameras,
        values, covariance) of :func:`final_vector`, e.g. to compare with a true device whose
        own azimuth reference is arbitrary (:func:`cameras_in_camera_gauge`)."""
        if self.model is None or self.cov_x is None or self.gauge_inputs is None:
            raise CalibrationError("this result holds no fit state (it was read back from an archive)")
        gi = replace(self.gauge_inputs, gauge=gauge)
        values, cov, g = final_covariance(self.model, self.x, self.cov_x, gi)
        return self.model.cameras(self.x, g["mounts"]), values, cov

    def camera_cov(self, i: int) -> np.ndarray:
        """(10,10) covariance of camera i's :data:`CAMERA_PARAMS`."""
        n = len(CAMERA_PARAMS)
        return self.cov[i * n:(i + 1) * n, i * n:(i + 1) * n]

    def projection_sigma(self, i: int, grid: tuple[int, int] = (17, 13)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u, v, sigma_arcsec) over a grid of camera i's field: predicted RMS ray error."""
        cam = self.device.cameras[i]
        u, v = field_grid(cam, *grid)
        return u, v, projection_sigma_arcsec(cam, self.camera_cov(i), u, v)

    def correlations(self, threshold: float = 0.9) -> list[tuple[str, str, float]]:
        """Pairs of parameters whose correlation exceeds ``threshold`` in magnitude."""
        sig = np.sqrt(np.maximum(np.diag(self.cov), 0.0))
        ok = sig > 0
        corr = np.zeros_like(self.cov)
        corr[np.ix_(ok, ok)] = self.cov[np.ix_(ok, ok)] / np.outer(sig[ok], sig[ok])
        out = []
        for a in range(len(self.names)):
            for b in range(a + 1, len(self.names)):
                if ok[a] and ok[b] and abs(corr[a, b]) >= threshold:
                    out.append((self.names[a], self.names[b], float(corr[a, b])))
        return sorted(out, key=lambda t: -abs(t[2]))

    def to_json(self) -> dict:
        """The fit archive: what :mod:`calibration.report` draws (:meth:`save` writes it as strict
        JSON, "no value" as null, with the verdict of :func:`calibration.verdict.judge`)."""
        grids = []
        for i, cam in enumerate(self.device.cameras):
            u, v, s = self.projection_sigma(i, (17, 13))
            grids.append({"camera": cam.name, "u": u.tolist(), "v": v.tolist(), "sigma_arcsec": s.tolist(),
                          "shape": [13, 17]})
        st = self.stars
        return {
            "format": "celestial-hil calibration fit 1",
            "device": self.device.to_dict(),
            "nominal": self.nominal.to_dict(),
            "gauge": self.gauge,
            "bias_fitted": self.bias_fitted,
            "parameters": [vars(p) for p in self.parameters],
            "names": self.names,
            "covariance": self.cov.tolist(),
            "correlations": [list(t) for t in self.correlations()],
            "noise": {"a": self.noise.a.tolist(), "c_px": self.noise.c.tolist()},
            "stars": {"camera": st.camera.tolist(), "sample": st.sample.tolist(), "u": st.u.tolist(),
                      "v": st.v.tolist(), "hip": st.hip.tolist(), "mag": st.mag.tolist(),
                      "sigma_centroid_px": st.sigma_px.tolist(), "sigma_px": self.sigma_star.tolist(),
                      "du_px": self.du.tolist(), "dv_px": self.dv.tolist(), "inlier": self.inlier.tolist()},
            "samples": self.samples,
            "skipped": [list(t) for t in self.skipped],
            "empty_frames": self.empty_frames,
            "tangential": self.tangential,
            "shared": self.shared,
            "stats": self.stats,
            "projection": grids,
            "crossval": self.crossval,
            "timings": self.timings,
            "warnings": self.warnings,
        }

    def save(self, device_path, fit_path=None) -> tuple[Path, Path]:
        """Write the calibrated device file and the fit archive (``<device>.fit.json`` unless
        given). Returns both paths."""
        from hil.device import save_device

        device_path = Path(device_path)
        fit_path = Path(fit_path) if fit_path is not None else fit_archive_path(device_path)
        save_device(self.device, device_path)
        archive = json_ready(self.to_json())
        archive["verdict"] = judge(archive).to_json()
        fit_path.write_text(json.dumps(archive, allow_nan=False, default=json_default) + "\n", encoding="utf-8")
        return device_path, fit_path


def fit_archive_path(device_path) -> Path:
    """Where the fit archive of a calibrated device file goes: ``NAME.fit.json`` beside it."""
    p = Path(device_path)
    return p.with_name(p.stem + ".fit.json")

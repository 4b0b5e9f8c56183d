"""Settings of the star-field calibration (:class:`FitOptions`) and its errors.

:class:`CalibrationError` says why a session cannot be calibrated (too few stars, no site, ...);
:class:`InseparableBiasError` is the case of a capture at one turntable position, where the
inclinometer bias cannot be separated from the mounts (docs/calibration-method.md, step 6).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from hil.errors import InputError

ProgressFn = Callable[[str, int, int], None]


class CalibrationError(InputError):
    """A session that cannot be calibrated, with the reason (too few stars, no site, ...)."""


class InseparableBiasError(CalibrationError):
    """The capture cannot separate the inclinometer bias from the mounts (one turntable position)."""


@dataclass
class FitOptions:
    """Settings of :func:`calibrate_session` (defaults are the recommended ones).

    tangential: p1, p2 "auto" (BIC per camera), "on" or "off"; k2 likewise (docs/calibration-method.md,
    step 5, for why k2 is chosen too). gauge: "auto" (the session's reference
    azimuth if it has one, else "cameras"), "cameras" or "reference". fix_bias: hold the
    inclinometer bias at the device file's value and define the body tilt by it (the only
    option for a single turntable position). mag_limit: faintest catalogue star matched (Hp).
    outlier_sigma: a star whose normalised 2-D residual exceeds it is flagged (5: a true star
    is flagged with probability exp(-12.5) = 4e-6). edge_margin_px: stars nearer the sensor's
    edge are not used (4 px = 4 PSF sigmas: a star cut by the edge has a biased centroid).
    crossval: fit two halves apart.
    """

    tangential: str = "auto"
    k2: str = "auto"
    gauge: str = "auto"
    fix_bias: bool = False
    mag_limit: float = 8.5
    max_stars_per_frame: int = 40
    sigma_threshold: float = 5.0
    outlier_sigma: float = 5.0
    robust_loss: str = "soft_l1"
    robust_scale: float = 3.0
    match_radius_px: float = 1.5
    edge_margin_px: float = 4.0
    refraction_model: str = "refco"
    bootstrap_samples: int = 6
    identify_sigma_arcsec: float = 4.0
    identify_tolerance_arcsec: float = 15.0
    min_stars_per_camera: int = 40
    crossval: bool = True
    grid: tuple[int, int] = (17, 13)
    max_nfev: int = 200

    def __post_init__(self):
        if self.tangential not in ("auto", "on", "off"):
            raise CalibrationError(f"tangential must be auto, on or off, got {self.tangential!r}")
        if self.k2 not in ("auto", "on", "off"):
            raise CalibrationError(f"k2 must be auto, on or off, got {self.k2!r}")
        if self.gauge not in ("auto", "cameras", "reference"):
            raise CalibrationError(f"gauge must be auto, cameras or reference, got {self.gauge!r}")
        if self.robust_loss not in ("soft_l1", "huber", "cauchy", "arctan"):
            raise CalibrationError(f"robust_loss must be soft_l1, huber, cauchy or arctan, got {self.robust_loss!r}")
        for name in ("outlier_sigma", "robust_scale", "match_radius_px", "identify_sigma_arcsec",
                     "identify_tolerance_arcsec"):
            if not (getattr(self, name) > 0):
                raise CalibrationError(f"{name} must be > 0, got {getattr(self, name)!r}")

"""The digital twin a calibration is captured from, and the capture from it.

:func:`calibration_twin` builds the twin (:func:`mocks.twin.build_twin`) with the choices a
calibration test needs (see its docstring for each and why); :func:`capture_twin_calibration`
runs a plan on it with :func:`calibration.capture.capture_calibration`, recording the twin's
truth; :func:`offset_device` draws a true head that differs from the nominal one by the sizes the
calibration is specified for. What runs on real hardware (:mod:`calibration.capture`) does not
import this module.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from calibration.capture import CaptureReport, ProgressFn, capture_calibration
from calibration.plan import CalibrationPlan
from hil.device import Device

#: Exposure (s) of the calibration twin's cameras: at the twin's default 0.15 s the centroid
#: error of its Hp 6-7 stars is 0.11 px (measured), twice the paper's 0.051 px at SNR 10
#: (section 2.1 item 4); at 0.5 s it is 0.058 px, the paper's figure.
CALIBRATION_EXPOSURE_S = 0.5


def calibration_twin(nominal: Device | None = None, true_device: Device | None = None, *, seed: int = 0,
                     exposure_s: float = CALIBRATION_EXPOSURE_S, still: bool = True, seated: bool = True,
                     refraction_error: bool = False, budget=None, world=None, **twin_options):
    """The digital twin a calibration is captured from (:func:`mocks.twin.build_twin`).

    true_device: the head as it really is (None: drawn from the budget). Choices, each a
    keyword, and why:

    * ``seated`` (default): the head sits on the turntable with its body Z along the table
      axis (platform tilt 0). The calibration *defines* Z_B as the turntable axis
      (calibration.fit, step 6), so a head tilted by p on the table is calibrated with the
      bias + p and mounts turned by -p (identical solutions, but not the twin's own numbers);
    * ``still`` (default): no platform drift, wander or vibration during the capture; with them
      the realised Z_B is their mean over the capture, not the twin's frame at t = 0;
    * ``refraction_error`` off (default): the budget's refraction-model error (Table 1 item B,
      +-0.9" at 45 deg) lifts every star by the same amount at the cameras' common elevation,
      which no fit can tell from the mounts' elevation (it would appear in every E_i);
    * ``exposure_s`` = :data:`CALIBRATION_EXPOSURE_S`: the paper's centroid noise.
    """
    from hil.budget import load_budget
    from mocks.twin import build_twin
    from mocks.world import WorldSettings

    w = world or WorldSettings()
    if still:
        w = w.still()
    if seated:
        w = replace(w, platform=replace(w.platform, tilt_arcsec=(0.0, 0.0)))
    b = budget if budget is not None else load_budget()
    if not refraction_error:
        b = b.without("refraction.model")
    return build_twin(nominal, b, w, seed=seed, exposure_s=exposure_s, true_device=true_device, **twin_options)


def capture_twin_calibration(out, plan: CalibrationPlan, *, twin=None, progress: ProgressFn | None = None,
                             overwrite: bool = False, **twin_options) -> CaptureReport:
    """Capture ``plan`` from a twin (:func:`calibration_twin` with ``twin_options`` unless
    ``twin`` is given), recording its truth, site and reference azimuth."""
    twin = twin if twin is not None else calibration_twin(**twin_options)
    return capture_calibration(twin.devices(), plan, out, device=twin.nominal, site=twin.site_info(),
                               reference=twin.reference_info(), truth_source=twin, progress=progress,
                               overwrite=overwrite)


def offset_device(nominal: Device, rng: np.random.Generator) -> Device:
    """A true head that differs from ``nominal`` by the sizes the calibration is specified for:
    focal length by +-0.5 %, principal point by up to 20 px, k1 of 0.2-0.6 in magnitude, each
    mount angle by 2-6 arcmin, inclinometer biases of 10-30" (random signs)."""
    cams = []
    for c in nominal.cameras:
        sgn = lambda: float(rng.choice([-1.0, 1.0]))  # noqa: E731
        dist = list(c.distortion)
        dist[0] += sgn() * rng.uniform(0.2, 0.6)
        cams.append(c.with_(focal_length_mm=c.focal_length_mm * (1.0 + rng.uniform(-0.005, 0.005)),
                            principal_point_px=(c.principal_point_px[0] + rng.uniform(-20, 20),
                                                c.principal_point_px[1] + rng.uniform(-20, 20)),
                            distortion=tuple(dist),
                            azimuth_deg=c.azimuth_deg + sgn() * rng.uniform(2, 6) / 60.0,
                            elevation_deg=c.elevation_deg + sgn() * rng.uniform(2, 6) / 60.0,
                            roll_deg=c.roll_deg + sgn() * rng.uniform(2, 6) / 60.0))
    b = nominal.inclinometer_bias_deg
    bias = (b[0] + float(rng.choice([-1, 1]) * rng.uniform(10, 30)) / 3600.0,
            b[1] + float(rng.choice([-1, 1]) * rng.uniform(10, 30)) / 3600.0)
    return replace(nominal.with_cameras(cams).with_bias(bias), name=(nominal.name + " (true)").strip(), source="")

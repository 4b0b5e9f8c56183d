"""Run a calibration plan on the devices (the digital twin by default) into a session folder.

:func:`capture_calibration` talks to the head only through :class:`drivers.base.DeviceSet`,
like :func:`hil.capture.capture_session`, and writes the same session folder (docs/formats.md) with
:class:`hil.session.SessionWriter` (each line is on disk, frames first, when it returns, so an
interrupted capture keeps everything before the interruption). Per position of the plan:

1. move the turntable to the plan's angle and wait for it (a failed move is recorded and the
   position skipped; the capture goes on);
2. wait ``dwell_s`` for the table and head to settle;
3. ``frames`` times, ``period_s`` apart: trigger the cameras, read the inclinometer
   ``tilt_reads`` times during the exposure (the line's ``tilt_deg`` is their mean, ``tilt_n``
   and ``tilt_sigma_deg`` say how many and its standard error: :class:`hil.sample.SampleLine`),
   the weather and the encoder, collect the frames (:func:`hil.capture.take_sample`, the same
   reading as hil capture and the field runner);
4. count the stars in each frame (:func:`hil.centroid.extract_centroids`) for the live display
   and the line's ``"stars"`` (frames with none are counted in the report); flag the sample
   (``"calibration_flags"``, the fit sets it aside) when its weather is outside the plan's
   limits.

The line also carries ``plan_turntable_deg`` (the plan's angle) and, with a truth source (the
twin), its ``"truth"``; session.json carries the plan (``"calibration_plan"``).

:func:`calibration_twin` builds the twin a calibration is tested on: see its docstring for the
choices it makes and why.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from datetime import timedelta
from pathlib import Path
from typing import Callable

import numpy as np

from calibration.plan import CalibrationPlan, check_plan
from drivers.base import DeviceError, DeviceSet
from hil.capture import take_sample
from hil.centroid import extract_centroids
from hil.device import Device
from hil.session import SessionWriter

ProgressFn = Callable[[int, int, dict, dict], None]


@dataclass
class CaptureReport:
    """What a calibration capture did: folder, samples written, star counts per camera (one
    list per camera, one entry per sample), error messages, samples flagged for their weather,
    frames with no stars, positions skipped (failed moves), wall time (s)."""

    folder: Path
    samples: int = 0
    stars: dict = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    flagged: int = 0
    empty_frames: int = 0
    skipped_positions: list[float] = field(default_factory=list)
    elapsed_s: float = 0.0

    def summary(self) -> str:
        """One readable line: samples, median stars per camera, problems."""
        med = ", ".join(f"{k} {int(np.median(v)) if v else 0}" for k, v in self.stars.items())
        text = f"{self.samples} samples in {self.elapsed_s:.1f} s; median stars per frame: {med}"
        if self.flagged:
            text += f"; {self.flagged} flagged (weather outside the plan's limits)"
        if self.empty_frames:
            text += f"; {self.empty_frames} frame(s) with no stars"
        if self.skipped_positions:
            text += f"; positions skipped: {', '.join(f'{a:g}' for a in self.skipped_positions)}"
        return text


def _count_stars(frames: dict, max_stars: int) -> dict:
    out = {}
    for name, img in frames.items():
        out[name] = 0 if img is None else int(len(extract_centroids(img, max_stars=max_stars)))
    return out


def capture_calibration(devices: DeviceSet, plan: CalibrationPlan, out, *, device: Device | None = None,
                        device_file=None, site: dict | None = None, reference: dict | None = None,
                        truth_source=None, progress: ProgressFn | None = None, overwrite: bool = False,
                        count_stars: bool = True, max_stars: int = 40, move_timeout_s: float = 120.0) -> CaptureReport:
    """Run ``plan`` on ``devices`` and record the session folder ``out`` (module docstring).

    device / device_file: the device file recorded in session.json (checked against the plan
    with :func:`calibration.plan.check_plan`). site, reference: docs/formats.md objects for
    session.json. progress(done, total, line, stars_per_camera) after every sample. Raises
    PlanError before moving anything if the turntable cannot do the plan, ValueError if the
    device set has no turntable, SessionError for an unusable folder; device failures during
    the capture are recorded (the line's "errors") and the capture goes on.
    """
    check_plan(plan, device)
    if devices.turntable is None:
        raise ValueError("a calibration plan moves the turntable, but the device set has none")
    wall0 = time.perf_counter()
    truth = truth_source.session_truth() if truth_source is not None else None
    writer = SessionWriter(out, device=device, device_file=device_file, site=site, reference=reference, truth=truth,
                           extra={"calibration_plan": plan.to_dict(),
                                  "capture": {"samples": plan.total_frames, "period_s": plan.period_s,
                                              "cameras": list(devices.cameras), "kind": "calibration"}},
                           overwrite=overwrite)
    report = CaptureReport(Path(out), stars={name: [] for name in devices.cameras})
    clock = devices.clock
    index = 0
    total = plan.total_frames
    try:
        for angle, n_frames in zip(plan.positions, plan.frames):
            try:
                devices.turntable.move_to(angle, wait=True, timeout_s=move_timeout_s)
            except DeviceError as exc:
                report.errors.append(f"position {angle:g} deg: turntable: {exc} (position skipped)")
                report.skipped_positions.append(angle)
                total -= n_frames
                continue
            clock.sleep(plan.dwell_s)
            t_next = clock.now()
            for _ in range(n_frames):
                clock.sleep_until(t_next)
                line, frames, centre = take_sample(devices, index, tilt_reads=plan.tilt_reads)
                line["plan_turntable_deg"] = float(angle)
                stars = _count_stars(frames, max_stars) if count_stars else {}
                if stars:
                    line["stars"] = stars
                flags = plan.weather.violations(line.get("met")) if line.get("met") is not None else []
                report.empty_frames += sum(1 for k, v in stars.items() if v == 0 and frames.get(k) is not None)
                if flags:
                    line["calibration_flags"] = flags
                    report.flagged += 1
                if truth_source is not None:
                    line["truth"] = truth_source.sample_truth(centre)
                writer.append(line, frames)
                report.samples += 1
                for k, v in stars.items():
                    report.stars[k].append(v)
                report.errors.extend(f"sample {index}: {e}" for e in line.get("errors", []))
                index += 1
                if progress is not None:
                    progress(report.samples, total, line, stars)
                t_next = t_next + timedelta(seconds=plan.period_s)
    finally:
        writer.close()
        report.elapsed_s = time.perf_counter() - wall0
    return report


# ------------------------------------------------------------------------------ the twin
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

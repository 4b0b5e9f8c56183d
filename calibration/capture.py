"""Run a calibration plan on the devices (the digital twin by default) into a session folder.

:func:`capture_calibration` talks to the head only through :class:`drivers.base.DeviceSet`,
like :func:`hil.capture.capture_session`, and writes the same session folder (docs/formats.md) with
:class:`hil.session.SessionWriter` (each line is on disk, frames first, when it returns, so an
interrupted capture keeps everything before the interruption). Per position of the plan:

1. move the turntable to the plan's angle and wait for it, with the move of hil capture and the
   field runner (:func:`hil.capture.move_turntable`): a failed move is recorded, the turntable
   reconnected, and the move tried again one ``period_s`` later; each of the position's
   ``frames`` is one attempt, so a frame spent on a failed move is not taken, and a position
   whose every attempt failed is skipped (the capture goes on);
2. wait ``dwell_s`` for the table and head to settle;
3. for the position's remaining frames, ``period_s`` apart: trigger the cameras, read the inclinometer
   ``tilt_reads`` times during the exposure (the line's ``tilt_deg`` is their mean, ``tilt_n``
   and ``tilt_sigma_deg`` say how many and its standard error: :class:`hil.sample.SampleLine`),
   the weather and the encoder, collect the frames (steps 1-3 are :func:`hil.capture.acquire`,
   the loop of hil capture and the field runner too, with its calibration schedule);
4. count the stars in each frame (:func:`hil.centroid.extract_centroids`) for the live display
   and the line's ``"stars"`` (frames with none are counted in the report); flag the sample
   (``"calibration_flags"``, the fit sets it aside) when its weather is outside the plan's
   limits.

The line also carries ``plan_turntable_deg`` (the plan's angle) and, with a truth source (the
twin), its ``"truth"``; session.json carries the plan (``"calibration_plan"``).

The twin a calibration is tested on, and the capture from it, are in :mod:`calibration.twin`
(this module runs on real hardware and imports no twin).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Callable

import numpy as np

from calibration.plan import CalibrationPlan, check_plan
from drivers.base import DeviceSet
from hil.capture import acquire
from hil.centroid import extract_centroids
from hil.device import Device
from hil.session import SessionWriter

ProgressFn = Callable[[int, int, dict, dict], None]


@dataclass
class CaptureReport:
    """What a calibration capture did: folder, samples written, star counts per camera (one
    list per camera, one entry per sample), error messages, samples flagged for their weather,
    frames with no stars, positions skipped (every move failed), frames not taken at the other
    positions (spent on a failed move), wall time (s)."""

    folder: Path
    samples: int = 0
    stars: dict = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    flagged: int = 0
    empty_frames: int = 0
    skipped_positions: list[float] = field(default_factory=list)
    missed_frames: int = 0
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
        if self.missed_frames:
            text += f"; {self.missed_frames} frame(s) spent on failed moves"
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
    total = plan.total_frames
    angles = [float(a) for a, n in zip(plan.positions, plan.frames) for _ in range(n)]
    positions = [p for p, n in enumerate(plan.frames) for _ in range(n)]
    failed = 0  # failed moves at this position
    try:
        for got in acquire(devices, angles, period_s=plan.period_s, turntable=devices.turntable,
                           tilt_reads=plan.tilt_reads, move_timeout_s=move_timeout_s, positions=positions,
                           dwell_s=plan.dwell_s):
            angle, line, frames, index = got.angle, got.line, got.frames, got.index
            if got.step == 0 or positions[got.step - 1] != positions[got.step]:
                failed = 0
            report.errors.extend(f"position {angle:g} deg: {e}" for e in got.move_errors)
            if line is None:  # a frame spent on a failed move: the next frame tries again
                failed += 1
                total -= 1
                n_frames = plan.frames[positions[got.step]]
                report.missed_frames += 1
                if failed == n_frames:  # every frame's move failed: the position is skipped
                    report.missed_frames -= n_frames
                    report.errors.append(f"position {angle:g} deg: position skipped ({n_frames} failed move(s))")
                    report.skipped_positions.append(plan.positions[positions[got.step]])
                continue
            line["plan_turntable_deg"] = angle
            stars = _count_stars(frames, max_stars) if count_stars else {}
            if stars:
                line["stars"] = stars
            flags = plan.weather.violations(line.get("met")) if line.get("met") is not None else []
            report.empty_frames += sum(1 for k, v in stars.items() if v == 0 and frames.get(k) is not None)
            if flags:
                line["calibration_flags"] = flags
                report.flagged += 1
            if truth_source is not None:
                line["truth"] = truth_source.sample_truth(got.centre)
            writer.append(line, frames)
            report.samples += 1
            for k, v in stars.items():
                report.stars[k].append(v)
            report.errors.extend(f"sample {index}: {e}" for e in line.get("errors", []))
            if progress is not None:
                progress(report.samples, total, line, stars)
    finally:
        writer.close()
        report.elapsed_s = time.perf_counter() - wall0
    return report

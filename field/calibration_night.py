"""The calibration night before a field session, on the twin: the field head calibrated from
star fields on a surveyed pillar (calibration/), then the session solved with the result.

Why it is needed. The twin's head is not the nominal one: every camera's mount and optics are
off by the budget's calibration errors (paper section 2.1 items 7-8; budget ``device.*``).
Their net effect on a solve is a small rotation of the three cameras together
(:func:`calibration.model.calibration_tilt_arcsec`). Its horizontal part acts as an inclinometer
bias, which the four-position plan cancels. Its part about Z_B (-0.94" on seed 1) is a fixed
azimuth error that no turntable plan can cancel, because it turns with the head. Star images
cannot see it either: a turn of all the mounts about Z_B is a gauge freedom of the calibration
(calibration.fit, step 6). Only a surveyed azimuth can fix it. So, as in practice, the head is
calibrated against a reference before the field night, with the ``reference`` gauge.

Where. :data:`CALIBRATION_NIGHT` is a surveyed pillar 4 km from the field site, two nights
before the field session. It has its own true deflection, its own deflection-data error (a new
draw of the budget's item A), and its own surveyed geodetic azimuth of X_B at turntable 0. The
calibration converts that reference to astronomic with the pillar's deflection data (eq. 12:
A = A_geo + eta tan(phi)). It also sees the stars in the astronomic frame the same data give,
where any fixed direction's azimuth is A_geo + eta_data tan(phi) too. The two carry the same
data error and it cancels, so the calibrated turn about Z_B does not depend on the pillar's
deflection data (``tests/field/test_field_calibration.py`` moves eta by 3" and checks this). The field
site's own data error, which no plan removes, stays in the field result, as it should.

The pillar's reference is a survey, not the truth: its azimuth is off by a draw of
N(0, :data:`REFERENCE_SIGMA_ARCSEC`), a first-order astro-geodetic azimuth (the paper quotes its
own reference to 0.0001 deg, 0.36"). The calibration cannot tell this error from a turn of the
mounts, so it goes one for one into the calibrated turn about Z_B, and from there into every
field azimuth.

What is the same as the field world: the head (nominal device; true device with its
calibration errors and the paper-sized inclinometer bias of :func:`field.twin.field_twin`)
and the budget. What is not: the site, the time, and the night's draws (noise, refraction-model
error, weather, platform drift, wander and vibration), none of them switched off. The head
sits on the pillar's turntable (``seated``: Z_B along the table axis, the body frame
calibration.fit defines), and the exposure is the calibration twin's 0.5 s (the paper's
centroid noise, calibration.twin).

On seeds 1-3 (8 positions x 10 frames, 80 samples, 22-34 s) with an exact reference, the
head's turn about Z_B goes from -0.94/-0.82/+0.15" (nominal) to -0.14/-0.09/+0.07" (calibrated;
the turntable zero's 1-sigma is 0.10"); the reference's survey error adds to that. The
inclinometer bias comes out within 0.32" of the truth: the platform wanders during the
capture.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from calibration.capture import CaptureReport, capture_calibration
from calibration.twin import calibration_twin
from calibration.fit import CalibrationResult, FitOptions, calibrate_session
from calibration.plan import CalibrationPlan, make_plan
from hil.session import json_ready
from mocks.world import Site, WorldSettings

#: The calibration pillar: a surveyed site 4 km south-east of the field site (true deflection
#: xi 1.0", eta -2.0"), two nights before the field session, X_B at turntable 0 towards 12.3 deg.
CALIBRATION_NIGHT = WorldSettings(site=Site(43.0 + 49.0 / 60.0, 125.0 + 26.0 / 60.0, 230.0, 1.0, -2.0),
                                  start_utc="2014-10-08T13:00:00Z", azimuth0_deg=12.3)
#: The pillar night's draws use seed + this offset, so they are independent of the field night's.
NIGHT_SEED_OFFSET = 1000
#: 1-sigma (arcsec) of the pillar's surveyed azimuth of X_B at turntable 0.
REFERENCE_SIGMA_ARCSEC = 0.3
#: The default plan: 8 turntable positions 45 deg apart, in reversal pairs, x 10 frames.
DEFAULT_POSITIONS, DEFAULT_FRAMES = 8, 10
SUMMARY_FILE = "calibration_night.json"
DEVICE_FILE = "calibrated.toml"


@dataclass
class CalibrationNight:
    """What :func:`calibrate_field_head` made. ``record``: the contents of
    ``calibration_night.json``."""

    folder: Path
    device_file: Path
    fit_file: Path
    capture: CaptureReport
    result: CalibrationResult
    record: dict

    @property
    def truth(self) -> dict:
        """The calibrated device scored against the twin's true head (arcsec; a real head has
        no such numbers)."""
        return self.record["truth"]


def pillar_twin(seed: int = 1, *, device=None, budget=None, bias="paper", clock: str = "fast", **twin_options):
    """The twin of the calibration night (module docstring) for the head of
    ``field_twin(seed, device=device, budget=budget, bias=bias)``."""
    from field.twin import field_twin

    head = field_twin(seed, device=device, budget=budget, bias=bias)
    return calibration_twin(head.nominal, head.true_device, seed=seed + NIGHT_SEED_OFFSET,
                            world=replace(CALIBRATION_NIGHT, clock=clock), still=False, seated=True,
                            refraction_error=True, budget=head.budget, **twin_options)


def surveyed_reference(twin, seed: int, sigma_arcsec: float = REFERENCE_SIGMA_ARCSEC) -> tuple[dict, float]:
    """The pillar's reference as surveyed: docs/formats.md ``reference`` (geodetic azimuth of X_B at
    turntable 0) off the twin's truth by a N(0, sigma_arcsec) draw of its own stream. Returns
    (reference, the survey error in arcsec)."""
    error = float(np.random.default_rng([seed, NIGHT_SEED_OFFSET, 1]).normal(0.0, sigma_arcsec)) if sigma_arcsec else 0.0
    ref = dict(twin.reference_info())
    ref["azimuth_deg"] = (ref["azimuth_deg"] + error / 3600.0) % 360.0
    ref["sigma_arcsec"] = float(sigma_arcsec)  # the survey's stated 1-sigma (field.uncertainty uses it)
    return ref, error


def calibrate_field_head(out, *, seed: int = 1, device=None, budget=None, bias="paper",
                         plan: CalibrationPlan | None = None, reference_sigma_arcsec: float = REFERENCE_SIGMA_ARCSEC,
                         crossval: bool = True, report: bool = True, overwrite: bool = False,
                         capture_progress=None, fit_progress=None) -> CalibrationNight:
    """Capture the calibration night of the field head (``seed``) into ``OUT/session``, solve it
    with the ``reference`` gauge (calibration.fit) and write ``OUT/calibrated.toml`` with its
    fit archive and ``OUT/calibration_night.json`` (what was done, and the result against the
    twin's truth). The calibrated device file is what ``hil field run --calibration`` takes.
    reference_sigma_arcsec: the survey error of the pillar's reference (0: exact). report: also
    write the calibration report (:func:`calibration.report.write_report`: residuals against
    the noise floor, projection uncertainty, cross-validation; PNG plots) to ``OUT/report``.

    capture_progress(done, total, line, stars) and fit_progress(stage, done, total) are the
    callbacks of calibration.capture and calibration.fit."""
    from calibration.model import calibration_tilt_arcsec

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plan = plan or make_plan(DEFAULT_POSITIONS, DEFAULT_FRAMES)
    twin = pillar_twin(seed, device=device, budget=budget, bias=bias)
    reference, survey_error = surveyed_reference(twin, seed, reference_sigma_arcsec)
    rep = capture_calibration(twin.devices(), plan, out / "session", device=twin.nominal, site=twin.site_info(),
                              reference=reference, truth_source=twin, progress=capture_progress, overwrite=overwrite)
    res = calibrate_session(out / "session", twin.nominal, FitOptions(gauge="reference", crossval=crossval),
                            progress=fit_progress)
    dev_path, fit_path = res.save(out / DEVICE_FILE)
    true = twin.true_device
    before = calibration_tilt_arcsec(twin.nominal, true)
    after = calibration_tilt_arcsec(res.device, true)
    truth = {
        "nominal_vs_true_arcsec": dict(zip(("b_rho", "b_tau", "azimuth"), before)),
        "calibrated_vs_true_arcsec": dict(zip(("b_rho", "b_tau", "azimuth"), after)),
        "bias_error_arcsec": [(c - t) * 3600.0 for c, t in zip(res.device.inclinometer_bias_deg,
                                                              true.inclinometer_bias_deg)],
        "reference_survey_error_arcsec": survey_error,
    }
    zero = res.shared.get("turntable_zero_deg")  # (deg, 1-sigma deg): the turn about Z_B's uncertainty
    record = {"seed": seed, "pillar": twin.site_info(), "reference": reference,
              "reference_sigma_arcsec": reference_sigma_arcsec,
              "start_utc": CALIBRATION_NIGHT.start_utc, "plan": plan.name, "samples": rep.samples,
              "capture": rep.summary(), "gauge": res.gauge, "device_file": dev_path.name,
              "fit_file": fit_path.name, "warnings": list(res.warnings),
              "turntable_zero_sigma_arcsec": None if zero is None else zero[1] * 3600.0,
              "truth": truth}
    if report:
        from calibration.report import write_report

        record["report"] = str(write_report(dev_path, out / "report", rerun=False).markdown.relative_to(out))
    (out / SUMMARY_FILE).write_text(json.dumps(json_ready(record), indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return CalibrationNight(out, dev_path, fit_path, rep, res, record)

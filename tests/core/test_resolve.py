"""The one session re-solver (hil.resolve.Resolver): which prior each sample gets, and what a fix
says about the line's device errors. A stub stands in for the Solver: it records the prior it
is given and answers with a fix whose azimuth is the one asked for, so every number here is
the resolver's own arithmetic."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from hil.resolve import SITE_SIGMA_DEG, TRACK_SIGMA_DEG, Resolver, site_prior
from hil.solve import Fix

SITE = {"lat_deg": 43.8, "lon_deg": 125.4, "height_m": 200.0, "dov_arcsec": [3.0, -2.0]}
REF = {"azimuth_deg": 64.0, "kind": "geodetic"}
UTC = "2014-10-10T14:00:00.000Z"


class StubSolver:
    """Answers every sample with the azimuth in ``answers`` (None: not solved), remembering priors."""

    def __init__(self, answers):
        self.device = SimpleNamespace(camera_names=["cam0", "cam1"])
        self.answers = list(answers)
        self.priors = []
        self.heights = []

    def solve(self, frames, utc, tilt, met, *, prior=None, sample=None, height_m=None):
        self.priors.append(prior)
        self.heights.append(height_m)
        az = self.answers.pop(0)
        if az is None:
            return Fix(ok=False, sample=sample, utc=utc, reason="stars not identified")
        return Fix(ok=True, sample=sample, utc=utc, lat_deg=43.80083, lon_deg=125.39961, azimuth_deg=az,
                   geodetic={"lat_deg": 43.8, "lon_deg": 125.4, "azimuth_deg": az})


def _line(n, tt=None, plan=None, errors=()):
    line = {"sample": n, "utc": UTC, "tilt_deg": [0.0, 0.0], "met": None, "turntable_deg": tt,
            "plan_turntable_deg": plan}
    if errors:
        line["errors"] = list(errors)
    return line


FRAMES = {"cam0": np.zeros((4, 4), np.uint16), "cam1": np.zeros((4, 4), np.uint16)}


def test_the_first_sample_is_tracked_from_the_site_made_astronomic():
    """Eqs. 11-12: Phi = phi + xi, Lambda = lambda + eta / cos(phi), A = A_geodetic + eta tan(phi)."""
    p = site_prior(SITE, REF, 90.0)
    phi = math.radians(SITE["lat_deg"])
    assert p.sigma_deg == SITE_SIGMA_DEG
    assert p.lat_deg == pytest.approx(43.8 + 3.0 / 3600, abs=1e-12)
    assert p.lon_deg == pytest.approx(125.4 - 2.0 / 3600 / math.cos(phi), abs=1e-12)
    assert p.azimuth_deg == pytest.approx(64.0 - 2.0 / 3600 * math.tan(phi) + 90.0, abs=1e-12)
    astro = site_prior(SITE, {"azimuth_deg": 64.0, "kind": "astronomic"}, 0.0)
    assert astro.azimuth_deg == pytest.approx(64.0, abs=1e-12)
    assert site_prior(SITE, None, 0.0) is None and site_prior(None, REF, 0.0) is None


def test_tracking_from_the_last_good_fix_with_the_encoder_else_the_plan():
    stub = StubSolver([64.0, 154.0, None, 244.0])
    r = Resolver(stub, site=SITE, reference=REF)
    r.solve(_line(0, tt=0.0, plan=0.0), FRAMES)
    r.solve(_line(1, tt=None, plan=90.0), FRAMES)   # no encoder reading: the plan's 90 deg, not 0
    r.solve(_line(2, tt=180.0, plan=180.0), FRAMES)  # not solved: tracking stays on sample 1
    r.solve(_line(3, tt=180.0, plan=180.0), FRAMES)
    first, second, third, fourth = stub.priors
    assert first.sigma_deg == SITE_SIGMA_DEG and second.sigma_deg == TRACK_SIGMA_DEG
    assert second.azimuth_deg == pytest.approx(64.0 + 90.0) and (second.lat_deg, second.lon_deg) == (43.80083, 125.39961)
    assert third.azimuth_deg == pytest.approx(154.0 + 90.0) and fourth.azimuth_deg == pytest.approx(154.0 + 90.0)
    assert stub.heights == [200.0] * 4


def test_without_a_reference_or_with_track_off_there_is_no_prior():
    stub = StubSolver([64.0, 65.0])
    Resolver(stub, site=SITE).solve(_line(0), FRAMES)
    Resolver(stub, site=SITE, reference=REF, track=False).solve(_line(1), FRAMES)
    assert stub.priors == [None, None]


def test_device_errors_go_to_the_reason_or_the_warnings():
    errs = ["met: timeout after 1.0 s", "inclinometer: warning: 9 of 10 readings averaged (x)", "met: reconnected"]
    stub = StubSolver([64.0, None])
    r = Resolver(stub)
    solved = r.solve(_line(0, errors=errs), FRAMES)
    assert solved.ok and solved.warnings == errs
    lost = r.solve(_line(1, errors=errs), FRAMES)
    assert not lost.ok and lost.reason == "met: timeout after 1.0 s; stars not identified"
    none = r.solve(_line(2, errors=errs), {"cam0": None, "cam1": None})
    assert not none.ok and none.reason == "met: timeout after 1.0 s"


def test_a_missing_camera_is_named_in_the_warnings():
    stub = StubSolver([64.0])
    fix = Resolver(stub).solve(_line(0, errors=["camera cam1: no frame within 5.0 s"]),
                               {"cam0": FRAMES["cam0"], "cam1": None})
    assert fix.warnings[0] == "solved with 1 of 2 cameras (no usable frame from cam1: camera cam1: no frame within 5.0 s)"

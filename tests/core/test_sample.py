"""The typed sample line (hil.sample.SampleLine): one name per field, old files still read."""

import json
import math

from calibration.session_data import tilt_weight
from hil.sample import SampleLine

UTC = "2014-10-10T14:00:17.284129Z"


def _line(**fields) -> SampleLine:
    return SampleLine.from_json(json.dumps({"sample": 3, "utc": UTC, "tilt_deg": [0.007, -0.004], **fields}),
                                5, "s/samples.jsonl")


def test_the_one_spelling_is_typed():
    ln = _line(tilt_n=10, tilt_sigma_deg=[2e-4, 3e-4], plan_turntable_deg=90.0, lateness_ms=0.25,
               calibration_flags=["humidity 97% above 95%"])
    assert (ln.tilt_n, ln.tilt_sigma_deg, ln.plan_turntable_deg, ln.lateness_ms) == (10, (2e-4, 3e-4), 90.0, 0.25)
    assert ln.calibration_flags == ["humidity 97% above 95%"] and ln.errors == [] and tilt_weight(ln) == 10
    assert ln.to_json()["tilt_n"] == 10 and "tilt_reads" not in ln.to_json()


def test_a_single_reading_weighs_one():
    ln = _line(tilt_n=1, tilt_sigma_deg=None)
    assert (ln.tilt_n, ln.tilt_sigma_deg, tilt_weight(ln)) == (1, None, 1)
    assert tilt_weight(_line()) == 1 and _line().tilt_n == 1  # a line without the count: one reading
    none = SampleLine.from_json(json.dumps({"sample": 3, "utc": UTC, "tilt_deg": None}), 1, "s")
    assert none.tilt_n is None and tilt_weight(none) == 1


def test_old_calibration_lines_read_as_the_one_spelling():
    """Calibration captures wrote tilt_reads (the count) and tilt_std_deg (the readings' scatter)
    next to a tilt_n of 1: they read as tilt_n = tilt_reads and the standard error
    tilt_std_deg / sqrt(tilt_reads), and are written back in the one spelling."""
    ln = _line(tilt_n=1, tilt_sigma_deg=None, tilt_reads=10, tilt_std_deg=[1e-3, 2e-3])
    assert ln.tilt_n == 10 and tilt_weight(ln) == 10 and ln.errors == []
    assert ln.tilt_sigma_deg == (1e-3 / math.sqrt(10), 2e-3 / math.sqrt(10))
    out = ln.to_json()
    assert "tilt_reads" not in out and "tilt_std_deg" not in out
    assert out["tilt_n"] == 10 and out["tilt_sigma_deg"] == list(ln.tilt_sigma_deg)


def test_wrong_types_are_named_and_set_aside():
    ln = _line(tilt_n=0, tilt_sigma_deg=[1e-3], plan_turntable_deg="ninety")
    assert (ln.tilt_n, ln.tilt_sigma_deg, ln.plan_turntable_deg) == (None, None, None)
    assert [e.split("field ")[1].split(":")[0] for e in ln.errors] == ["'tilt_n'", "'tilt_sigma_deg'",
                                                                       "'plan_turntable_deg'"]
    assert all(e.startswith("s/samples.jsonl:5: ") for e in ln.errors) and tilt_weight(ln) == 1

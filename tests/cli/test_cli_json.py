"""Every ``--json`` output of the ``hil`` command, read the way a user's script reads it.

Only a command's stdout is parsed (``hil ... --json | jq`` sees nothing else: progress, notes and
warnings go to stderr). The commands run in-process through typer's CliRunner, whose stdout is
kept apart from stderr; one test runs the installed ``hil`` entry point as a subprocess and
checks that its stdout holds the same records as the in-process run's. Parsing is strict JSON:
``NaN`` and ``Infinity`` are not JSON (jq refuses them), so a non-finite number fails the test.
A command prints either one JSON object (one line) or JSON lines (one object a line); the keys
and units checked are those of the fix record (docs/formats.md), docs/field.md (the summary),
docs/bench-guide.md (the check record, hil/check/schema.json) and the ``hil devices``
docstring. ``hil field calibrate --json`` and ``hil calibrate solve --json`` are read the same
way in tests/field/test_field_calibration.py, where their (expensive) runs already are.

Where a number can be recomputed from the files the command wrote (the session's lines, its fix
records, the twin's truth), it is, with an independent formula, so that a key with the right name
but the wrong value or unit fails too.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from datetime import datetime, timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from hil.cli import app
from shared_data import TETRA3_DIR, TETRA3_MISSING

_ENTRY = Path(sys.executable).with_name("hil")
HIL = [str(_ENTRY)] if _ENTRY.exists() else [sys.executable, "-m", "hil.cli"]
#: WGS-84 (docs/conventions.md) for the independent position error below.
WGS84_A, WGS84_F = 6378137.0, 1.0 / 298.257223563


def hil(*args, codes=(0,)):
    """``hil ARGS`` in-process: the result (``.stdout``, ``.stderr``, ``.exit_code``), whose exit
    code must be one of ``codes`` and which must not have ended in an exception."""
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code in codes, (res.exit_code, res.stderr[-2000:], res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    return res


def hil_subprocess(*args) -> subprocess.CompletedProcess:
    """``hil ARGS`` through the installed entry point. The timeout is a hang guard only (the
    command takes seconds)."""
    res = subprocess.run(HIL + [str(a) for a in args], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-2000:]
    return res


def _not_json(name):
    raise ValueError(f"{name} is not JSON (jq refuses it)")


def strict(text: str):
    return json.loads(text, parse_constant=_not_json)


def one_object(stdout: str) -> dict:
    """stdout is exactly one JSON object on one line."""
    assert stdout.endswith("\n") and stdout.count("\n") == 1, stdout[:500]
    obj = strict(stdout)
    assert isinstance(obj, dict), type(obj)
    return obj


def json_lines(stdout: str) -> list[dict]:
    """stdout is JSON lines: one object a line, nothing else."""
    assert stdout.endswith("\n"), stdout[-200:]
    objs = [strict(line) for line in stdout.splitlines()]
    assert objs and all(isinstance(o, dict) for o in objs)
    return objs


def utc(text: str) -> datetime:
    """docs/conventions.md: ISO 8601 with a Z suffix."""
    assert text.endswith("Z"), text
    return datetime.fromisoformat(text[:-1])


def position_error_m(lat1, lon1, lat2, lon2, h) -> float:
    """Eq. 13 written out here: the distance of the two ECEF points (WGS-84) at height h."""
    def ecef(lat, lon):
        p, l = math.radians(lat), math.radians(lon)
        e2 = WGS84_F * (2 - WGS84_F)
        n = WGS84_A / math.sqrt(1 - e2 * math.sin(p) ** 2)
        return np.array([(n + h) * math.cos(p) * math.cos(l), (n + h) * math.cos(p) * math.sin(l),
                         (n * (1 - e2) + h) * math.sin(p)])
    return float(np.linalg.norm(ecef(lat1, lon1) - ecef(lat2, lon2)))


def angle_error_arcsec(a, b) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0) * 3600.0


# ------------------------------------------------------------------------------ hil solve
@pytest.fixture(scope="module")
def twin_session(tmp_path_factory):
    """``hil capture --mock``: 3 samples of the paper's field twin (seed 3)."""
    folder = tmp_path_factory.mktemp("capture") / "s"
    hil("capture", "--mock", "--samples", 3, "--seed", 3, "--out", folder)
    return folder


def test_solve_prints_one_fix_record_a_line(twin_session):
    """docs/formats.md's fix record, one per sample: angles in degrees, sigmas and residuals in
    arcseconds, pixels inside the 1024 x 768 frame; the geodetic values are the astronomic ones
    moved by the session's deflection data (eqs. 11-12, written out here)."""
    recs = json_lines(hil("solve", twin_session, "--json").stdout)
    lines = [json.loads(t) for t in (twin_session / "samples.jsonl").read_text().splitlines()]
    site = json.loads((twin_session / "session.json").read_text())["site"]
    xi, eta = site["dov_arcsec"]
    assert [r["sample"] for r in recs] == [ln["sample"] for ln in lines] == [0, 1, 2]
    for r, ln in zip(recs, lines):
        assert r["ok"] is True and r["utc"] == ln["utc"]
        utc(r["utc"])
        a, g = r["astronomic"], r["geodetic"]
        assert set(a) == {"lat_deg", "lon_deg", "azimuth_deg"}
        assert set(g) >= {"lat_deg", "lon_deg", "azimuth_deg", "height_m"}
        assert -90 <= a["lat_deg"] <= 90 and -180 <= a["lon_deg"] <= 180 and 0 <= a["azimuth_deg"] < 360
        # eq. 11-12 (docs/conventions.md): phi = Phi - xi, lambda = Lambda - eta / cos(phi),
        # A_geo = A - eta tan(phi); float64 rounding of degrees is 1e-14 deg
        phi = a["lat_deg"] - xi / 3600.0
        assert g["lat_deg"] == pytest.approx(phi, abs=1e-12)
        assert g["lon_deg"] == pytest.approx(a["lon_deg"] - eta / 3600.0 / math.cos(math.radians(phi)), abs=1e-9)
        assert g["azimuth_deg"] == pytest.approx(a["azimuth_deg"] - eta / 3600.0 * math.tan(math.radians(phi)),
                                                 abs=1e-9)
        assert g["height_m"] == site["height_m"]
        # sigmas in arcsec: the paper's per-star error (~1.7") over >= 3 stars is 0.1"-10"; a
        # sigma in degrees (1e-4) or radians (1e-6) would be far below, one in mas far above
        assert set(r["sigma_arcsec"]) == {"lat", "lon", "azimuth"}
        assert all(0.05 < s < 10.0 for s in r["sigma_arcsec"].values()), r["sigma_arcsec"]
        stars = r["stars"]
        used = [s for s in stars if s.get("used", True)]
        assert r["stars_used"] == len(used) >= 3
        for s in stars:
            assert s.keys() >= {"camera", "u", "v", "hip", "residual_arcsec"}
            assert s["camera"] in ln["frames"] and 0 <= s["u"] <= 1023 and 0 <= s["v"] <= 767
            assert isinstance(s["hip"], int) and s["hip"] > 0
        # the rms of the used residuals is the record's rms (rounded to 3 and 4 decimals)
        rms = math.sqrt(np.mean([s["residual_arcsec"] ** 2 for s in used]))
        assert r["residual_rms_arcsec"] == pytest.approx(rms, abs=2e-3)


def test_solve_of_an_unsolvable_sample_is_a_record_with_a_reason(twin_session, tmp_path):
    """A sample whose frames are blank still gives its line: ok false and the reason."""
    import shutil

    dst = tmp_path / "blank"
    shutil.copytree(twin_session, dst)
    line = json.loads((dst / "samples.jsonl").read_text().splitlines()[0])
    for rel in line["frames"].values():
        cv2.imwrite(str(dst / rel), np.full((768, 1024), 1000, np.uint16))
    recs = json_lines(hil("solve", dst, "--json").stdout)
    assert len(recs) == 3 and recs[0]["sample"] == 0 and recs[0]["ok"] is False
    assert "star(s) detected" in recs[0]["reason"] and "astronomic" not in recs[0]
    assert recs[1]["ok"] is True and recs[2]["ok"] is True


def test_the_installed_command_prints_what_the_in_process_run_prints(twin_session):
    """The ``hil`` entry point (a subprocess, as a shell runs it) and the in-process runner used
    by the other tests give the same stdout: the solve is deterministic (all but the wall-clock
    ``timings_ms`` of each record)."""
    def without_timings(stdout):
        return [{k: v for k, v in r.items() if k != "timings_ms"} for r in json_lines(stdout)]

    shell = hil_subprocess("solve", twin_session, "--json").stdout
    assert without_timings(shell) == without_timings(hil("solve", twin_session, "--json").stdout)


# -------------------------------------------------------------------------- hil platesolve
def test_platesolve_prints_one_object_solved_and_not(tmp_path):
    """A real frame (ESA tetra3 set): an object whose numbers agree with each other in their
    units (the field of view from the focal length in pixels, the centre from the rotation, the
    rms from the residuals) and with the established solvers' centre (tests/data); a blank frame:
    ok false, a reason, exit code 1, still one object."""
    ref = json.loads((Path(__file__).parents[1] / "data" / "platesolve_reference.json").read_text())
    name = sorted(ref["frames"])[0]
    path = TETRA3_DIR / name
    if not path.exists():
        pytest.skip(f"test frame {path.name}: {TETRA3_MISSING}")
    d = one_object(hil("platesolve", path, "--fov-range", 9, 14, "--utc", ref["utc"], "--json").stdout)
    assert d["ok"] is True and "reason" not in d
    width = ref["image_size"][0] if isinstance(ref["image_size"], list) else 1024
    # pinhole: horizontal field 2 atan(W / 2 f) (k1 is a small correction at the edge)
    assert d["fov_deg"] == pytest.approx(math.degrees(2 * math.atan(width / 2 / d["focal_length_px"])), rel=2e-3)
    rot = np.array(d["rotation_icrs_to_optical"])
    assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-9)
    ra, dec = math.radians(d["ra_deg"]), math.radians(d["dec_deg"])
    boresight = np.array([math.cos(dec) * math.cos(ra), math.cos(dec) * math.sin(ra), math.sin(dec)])
    assert rot[2] @ boresight == pytest.approx(1.0, abs=1e-12)
    # the centre against tetra3rs: the 20" acceptance of tests/core/test_platesolve.py
    t3 = ref["frames"][name]["tetra3rs"]
    assert angle_error_arcsec(d["ra_deg"], t3["ra_centre_deg"]) * math.cos(dec) < 20.0
    assert angle_error_arcsec(d["dec_deg"], t3["dec_centre_deg"]) < 20.0
    res = np.array([m["residual_arcsec"] for m in d["matches"]])
    assert len(res) >= 20 and d["rmse_arcsec"] == pytest.approx(math.sqrt(np.mean(res ** 2)), rel=1e-9)
    assert all(m.keys() == {"u", "v", "hip", "ra_deg", "dec_deg", "residual_arcsec"} for m in d["matches"])

    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((768, 1024), 1000, np.uint16))
    d = one_object(hil("platesolve", blank, "--fov-range", 9, 14, "--json", codes=(1,)).stdout)
    assert d["ok"] is False and d["reason"] and d["ra_deg"] is None and d["matches"] == []


# ------------------------------------------------------------------------------- hil check
def test_check_json_is_the_schema_record():
    """``hil check --mock --json``: the test record of hil/check/schema.json, whose exit code is
    the command's; each measurement with its unit."""
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((Path(__file__).parents[2] / "hil" / "check" / "schema.json").read_text())
    # the default durations (on the twin's clock, seconds of real time): the shortest run allowed
    # (30 readings, hil/check/limits.py) still lets the noise estimate of a healthy sensor exceed
    # its limit now and then, the defaults (300 and 60 readings) do not
    res = hil("check", "--mock", "--only", "connect,inclinometer,met", "--json")
    rec = one_object(res.stdout)
    jsonschema.validate(rec, schema)
    # the healthy twin passes (a marginal result exits 0 too, and says so)
    assert rec["exit_code"] == res.exit_code == 0 and rec["outcome"] in ("pass", "marginal") and rec["mock"] is True
    assert rec["plan"]["phases"] == ["connect", "inclinometer", "met"]
    assert [p["name"] for p in rec["phases"]] == ["connect", "inclinometer", "met"]


# ----------------------------------------------------------------------------- hil devices
def _check_reading(r: dict):
    """The reading of the ``hil devices`` docstring, in its units."""
    assert r.keys() >= {"device", "kind", "utc"}
    utc(r["utc"])
    if r["kind"] == "inclinometer":
        assert len(r["tilt_deg"]) == 2 and all(abs(t) < 3.0 for t in r["tilt_deg"])  # deg (a +-3 deg sensor)
    elif r["kind"] == "met":
        m = r["met"]
        assert -60 < m["temperature_c"] < 60 and 300 < m["pressure_hpa"] < 1100 and 0 <= m["humidity_pct"] <= 100
    elif r["kind"] == "turntable":
        assert 0.0 <= r["turntable_deg"] < 360.0 and isinstance(r["moving"], bool)
    else:
        assert r["kind"] == "camera" and r["shape"] == [768, 1024]  # [rows, columns]
        assert 0 < r["exposure_s"] < 10 and 0 < r["mean_adu"] <= r["max_adu"] <= 65535


def test_devices_list_read_watch_print_json_lines():
    rows = json_lines(hil("devices", "list", "--mock", "--json").stdout)
    assert sorted(r["kind"] for r in rows) == ["camera", "camera", "camera", "inclinometer", "met", "turntable"]
    for r in rows:
        assert r["found"] is True and r["answers"] is True and r["status"] == "answers"
        assert r["reading"]["device"] == r["device"]
        _check_reading(r["reading"])
    (one,) = json_lines(hil("devices", "read", "inclinometer", "--mock", "--json").stdout)
    assert one["device"] == "inclinometer"
    _check_reading(one)
    # a reading every --interval seconds of the devices' clock (the twin's: exact)
    seen = json_lines(hil("devices", "watch", "met", "--mock", "--count", 3, "--interval", 5, "--json").stdout)
    assert len(seen) == 3
    for r in seen:
        _check_reading(r)
    t = [utc(r["utc"]) for r in seen]
    assert [b - a for a, b in zip(t, t[1:])] == [timedelta(seconds=5)] * 2


# ------------------------------------------------------------------------------- hil field
@pytest.fixture(scope="module")
def field_run(tmp_path_factory):
    """``hil field run --mock --samples 4 --no-figures --json``: the printed summary and the folder."""
    folder = tmp_path_factory.mktemp("field") / "night"
    res = hil("field", "run", "--mock", "--samples", 4, "--frames-every", 2, "--no-live", "--no-figures", "--json",
              "--out", folder)
    return one_object(res.stdout), folder


def _independent_errors(folder: Path):
    """Per-fix geodetic position (m) and azimuth (arcsec) errors against the twin's truth, from
    the files alone (fixes.jsonl, samples.jsonl, session.json) and the formulas above."""
    truth = json.loads((folder / "session.json").read_text())["truth"]
    lines = {d["sample"]: d for d in map(json.loads, (folder / "samples.jsonl").read_text().splitlines())}
    fixes = [json.loads(t) for t in (folder / "fixes.jsonl").read_text().splitlines()]
    site = truth["site"]
    pos, az = [], []
    for f in fixes:
        if not f["ok"]:
            continue
        g = f["geodetic"]
        pos.append(position_error_m(site["lat_deg"], site["lon_deg"], g["lat_deg"], g["lon_deg"], site["height_m"]))
        az.append(angle_error_arcsec(lines[f["sample"]]["truth"]["azimuth_geodetic_deg"], g["azimuth_deg"]))
    return fixes, np.array(pos), np.array(az)


def _mean_ms(x):
    """Eq. 15: the mean M and the mean absolute deviation MS."""
    return float(np.mean(x)), float(np.mean(np.abs(x - np.mean(x))))


def test_field_run_prints_the_summary_with_its_numbers(field_run):
    """The printed summary is summary.json; its bookkeeping counts the files' lines; its eq. 13-15
    numbers (metres, arcseconds) are those recomputed from the fix records and the truth."""
    s, folder = field_run
    assert s == strict((folder / "summary.json").read_text())
    fixes, pos, az = _independent_errors(folder)
    n_lines = len((folder / "samples.jsonl").read_text().splitlines())
    assert s["scored_against"] == "truth" and s["samples_planned"] == 4
    assert s["samples_recorded"] == n_lines == 4 and s["fix_records"] == len(fixes) == 4
    assert s["fixes_solved"] == sum(f["ok"] for f in fixes) == s["per_fix"]["overall"]["fixes"]
    o = s["per_fix"]["overall"]
    # the same formula (eq. 13) in two implementations: float64 rounding of ECEF metres, 1e-6 m
    for got, want in zip((o["geodetic_position_m"]["mean"], o["geodetic_position_m"]["ms"]), _mean_ms(pos)):
        assert got == pytest.approx(want, abs=1e-6)
    for got, want in zip((o["geodetic_azimuth_arcsec"]["mean"], o["geodetic_azimuth_arcsec"]["ms"]), _mean_ms(az)):
        assert got == pytest.approx(want, abs=1e-6)
    assert set(s["per_fix"]["positions"]) == {"0", "90", "180", "270"}  # the four-position plan
    assert s["lost"]["total"] == 4 - s["fixes_solved"]


def test_field_replay_and_report_print_the_same_summary(field_run, tmp_path):
    """``field replay`` with the session's own device re-solves the same frames to the same fixes
    (the same stars and least squares), so its summary's numbers are the run's; ``field report``
    rebuilds the run's summary from its fix records, and draws the figures the run was told not to
    (``--no-figures``)."""
    s, folder = field_run
    assert s["figures"] == [] and "--no-figures" in s["figures_not_drawn"]
    assert not list(folder.glob("fig*.png")) and f"figures: {s['figures_not_drawn']}" in (folder / "summary.txt").read_text()
    rep = one_object(hil("field", "report", folder, "--json").stdout)
    assert rep["per_fix"] == s["per_fix"] and rep["combined"] == s["combined"]
    assert rep["figures"] == [str(folder / n) for n in ("fig9_position_error.png", "fig10_azimuth_error.png")]
    assert "figures_not_drawn" not in rep and all(Path(p).read_bytes()[:4] == b"\x89PNG" for p in rep["figures"])
    again = one_object(hil("field", "replay", folder, "--out", tmp_path / "replay", "--json").stdout)
    assert Path(again["fixes_file"]) == tmp_path / "replay" / "fixes.jsonl"
    assert again == strict((tmp_path / "replay" / "summary.json").read_text())
    assert again["fix_records"] == s["fix_records"] and again["fixes_solved"] == s["fixes_solved"]
    for kind in ("geodetic_position_m", "geodetic_azimuth_arcsec"):
        for k in ("mean", "ms"):
            # the solver converges to 1e-6" (0.03 mm): equal to far better than 1e-3 m and "
            assert again["per_fix"]["overall"][kind][k] == pytest.approx(s["per_fix"]["overall"][kind][k], abs=1e-3)

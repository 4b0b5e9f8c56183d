"""``hil check`` (the command): a healthy twin passes with a valid record and Rerun recording,
each fault fails naming its phase and measurement, marginal and bad input; and the pytest
plugin's --hil / needs / timeout machinery. The check's parts are tested in
tests/core/test_check.py."""

import importlib.metadata
import json
import subprocess
import sys
import textwrap

import pytest
import typer
from typer.testing import CliRunner

from hil.check.phases import PHASE_NAMES
from hil.check.record import validate_record
from hil.cli.check_app import check
from hil.device import nominal_device, save_device

pytestmark = pytest.mark.timeout(120)


# short noise phases (the twin's clock is fast anyway; this runs the options that shorten them): 150
# inclinometer readings (noise SE 0.083 sigma: the 1.3 sigma marginal limit is 3.6 SE away) and
# the default 60 met readings
QUICK = ["--inclinometer-s", "15", "--met-s", "60", "--sync-shots", "3", "--fix-samples", "2"]


def _app():
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

    @app.callback()
    def main():
        """test wrapper"""

    app.command("check")(check)
    return app


def _run(*args):
    return CliRunner().invoke(_app(), ["check", *args])


# ------------------------------------------------------------------------------ the CLI
def test_healthy_twin_passes_with_a_valid_record_and_rerun_recording(tmp_path):
    out = tmp_path / "rec.json"
    res = _run("--mock", "--record", str(out), *QUICK)
    assert res.exit_code == 0, res.output
    assert "PASS: 7 phase(s)" in res.stdout and "FAIL" not in res.stdout
    rec = json.loads(out.read_text())
    validate_record(rec)
    import jsonschema

    for path, bad in ((("outcome",), "maybe"), (("phases", 1, "measurements", 2, "limit", "source"), None),
                      (("start_utc",), "2026-12-15 14:00"), (("phases", 0, "outcome"), "error")):
        broken = json.loads(json.dumps(rec))
        target = broken
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = bad
        with pytest.raises(jsonschema.ValidationError):  # the schema is not vacuous
            validate_record(broken)
    assert rec["outcome"] == "pass" and rec["failures"] == [] and rec["plan"]["phases"] == PHASE_NAMES
    assert rec["software"]["version"] == importlib.metadata.version("celestial-hil")
    assert [d["name"] for d in rec["devices"]] == ["cam0", "cam1", "cam2", "inclinometer", "met", "turntable"]
    meas = {(p["name"], m["name"]): m for p in rec["phases"] for m in p["measurements"]}
    noise = meas[("inclinometer", "noise_rho_arcsec")]
    assert noise["limit"]["high"] == pytest.approx(5.4) and "tilt.noise" in noise["limit"]["source"]
    assert all(p["duration_s"] >= 0 and p["start_utc"].endswith("Z") for p in rec["phases"])
    # the same measurements in the Rerun recording
    from rerun.chunk import RrdReader

    scalars = {}
    for chunk in RrdReader(str(out.with_suffix(".rrd"))).stream():
        batch = chunk.to_record_batch()
        if "Scalars:scalars" in batch.schema.names:
            scalars[str(chunk.entity_path)] = [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
    assert scalars["/check/inclinometer/noise_rho_arcsec"] == [pytest.approx(noise["value"], rel=1e-12)]
    assert scalars["/limits/inclinometer/noise_rho_arcsec/high"] == [pytest.approx(5.4)]
    assert scalars["/check/camera/cam1/read_noise_e"] == [pytest.approx(meas[("camera", "cam1.read_noise_e")]["value"])]
    assert len(scalars["/series/inclinometer/inclinometer/rho_arcsec"]) == 150


# fault -> (its phase, the measurements that must fail, (a measurement, expected value, tolerance),
#           other phases the fault may also fail)
FAULT_CASES = {
    # noise x 3: 10.8" +- 4 SE (SE 0.083 of it for 150 readings)
    "noisy-inclinometer": ("inclinometer", {"noise_rho_arcsec", "noise_tau_arcsec"},
                           ("noise_rho_arcsec", 3 * 3.6, 4 * 0.083 * 3 * 3.6), set()),
    # stuck after the first reading: every reading repeats the one before
    "stuck-met": ("met", {"repeat_fraction"}, ("repeat_fraction", 1.0, 0.0), set()),
    # backlash 30": the encoder sees it, to one 1" count
    "backlash": ("turntable", {"backlash_arcsec", "accuracy_arcsec"}, ("backlash_arcsec", 30.0, 1.0), set()),
    # 1 % hot pixels: adjacent pairs (4 % of them) are missed as single-pixel events: 0.0096 +- 0.0004;
    # 7800 hot pixels a frame also cost the solver stars (a fix may fail)
    "hot-pixels": ("camera", {"cam0.hot_pixel_fraction", "cam1.hot_pixel_fraction", "cam2.hot_pixel_fraction"},
                   ("cam0.hot_pixel_fraction", 0.0096, 0.0004), {"fix"}),
    # cam2 50 ms late: the spread and its offset from the host clock, to a microsecond
    "clock-offset": ("sync", {"spread_ms", "cam2.offset_ms"}, ("spread_ms", 50.0, 1e-3), set()),
}


@pytest.mark.parametrize("fault", list(FAULT_CASES))
def test_each_fault_fails_naming_its_phase_and_measurement(tmp_path, fault):
    phase, names, (probe, expect, tol), also = FAULT_CASES[fault]
    out = tmp_path / "rec.json"
    res = _run("--mock", "--fault", fault, "--record", str(out), *QUICK)
    assert res.exit_code == 1, res.output
    for name in names:
        assert f"FAIL {phase}.{name} = " in res.stdout
    rec = json.loads(out.read_text())
    validate_record(rec)
    failed = set(rec["failures"])
    assert rec["outcome"] == "fail" and {f"{phase}.{n}" for n in names} <= failed
    assert all(f.split(".")[0] in {phase} | also for f in failed), failed
    if not also:
        assert failed == {f"{phase}.{n}" for n in names}
    ph = next(p for p in rec["phases"] if p["name"] == phase)
    value = next(m["value"] for m in ph["measurements"] if m["name"] == probe)
    assert abs(value - expect) <= tol
    assert all(p["outcome"] in ("pass", "marginal") for p in rec["phases"] if p["name"] not in {phase} | also)


def test_marginal_passes_with_a_warning_and_only_runs_the_named_phases(tmp_path):
    limits = tmp_path / "limits.toml"
    limits.write_text("[limits.turntable]\nbacklash_arcsec = {high = 10.0, marginal_high = 2.0}\n")
    out = tmp_path / "rec.json"
    res = _run("--mock", "--only", "sync,turntable", "--limits", str(limits), "--record", str(out))
    assert res.exit_code == 0, res.output
    assert "marginal (within limits, close to them): turntable.backlash_arcsec" in res.stderr
    rec = json.loads(out.read_text())
    validate_record(rec)
    assert rec["outcome"] == "marginal" and rec["plan"]["phases"] == ["turntable", "sync"]
    assert rec["limits_overridden"] == {"turntable.backlash_arcsec": str(limits)}


def test_bad_input_exits_2_naming_what_is_wrong(tmp_path):
    res = _run("--mock", "--only", "camera,warp")
    assert res.exit_code == 2 and "unknown phase(s) warp" in res.stderr and "connect, inclinometer" in res.stderr
    res = _run("--mock", "--fault", "gremlins")
    assert res.exit_code == 2 and "unknown fault 'gremlins'" in res.stderr
    res = _run("--mock", "--fault", "clock-offset=cam9:50")
    assert res.exit_code == 2 and "no camera 'cam9'" in res.stderr
    bad = tmp_path / "limits.toml"
    bad.write_text("[camera]\nread_noise = 2.0\n")
    res = _run("--mock", "--limits", str(bad), "--only", "connect")
    assert res.exit_code == 2 and "field 'camera.read_noise': unknown limit" in res.stderr
    res = _run("--mock", "--inclinometer-s", "0.5")
    assert res.exit_code == 2 and "must give >= 30 readings" in res.stderr


# ------------------------------------------------------------------------------ pytest plugin
_CONFTEST = """
    from drivers.base import register_driver
    from mocks.twin import build_twin

    _devices = build_twin(seed=0).devices()

    @register_driver("check-twin-part")
    def _part(name, config, device):
        return _devices.cameras.get(name) or getattr(_devices, config["port"].split("//")[1])
"""
_TESTS = """
    import time
    import pytest

    @pytest.mark.needs("cameras", "inclinometer")
    def test_sync(hil_check, hil_session):
        assert hil_session.real
        assert hil_check("sync", sync_shots=1).measurement("spread_ms").value == 0.0

    @pytest.mark.needs("turntable")
    def test_table(hil_devices):
        raise AssertionError("must be skipped: no turntable connection")

    @pytest.mark.needs("inclinometer")
    def test_hangs(hil_devices):
        time.sleep(60)
"""


# --hil-timeout 5: the sync test's call takes about 0.3 s on a quiet machine and must not expire on
# a busy one (it did at 1 s, load average 13); the hanging test sleeps 60 s, 12x the timeout, so a
# pass means the timeout did not act. The timeout covers the test function only, not the fixtures.
@pytest.mark.parametrize("timeouts", ["pytest-timeout", "sigalrm"])
def test_plugin_runs_on_real_connections_skips_missing_devices_and_times_out(tmp_path, timeouts):
    head = save_device(nominal_device(), tmp_path / "head.toml")
    conns = "".join(f'\n[connections.{n}]\ndriver = "check-twin-part"\nport = "twin://{p}"\n'
                    for n, p in (("cam0", "cam0"), ("cam1", "cam1"), ("cam2", "cam2"), ("inclinometer", "inclinometer")))
    head.write_text(head.read_text() + conns)
    (tmp_path / "conftest.py").write_text(textwrap.dedent(_CONFTEST))
    (tmp_path / "test_rig.py").write_text(textwrap.dedent(_TESTS))
    plugins = ["-p", "no:timeout"] if timeouts == "sigalrm" else []
    proc = subprocess.run([sys.executable, "-m", "pytest", "-p", "hil.cli.pytest_plugin", "-p", "no:cacheprovider",
                           *plugins, "--hil", str(head), "--hil-timeout", "5", "-rs", "-q", "test_rig.py"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)
    text = proc.stdout + proc.stderr
    assert "1 failed, 1 passed, 1 skipped" in text, text
    assert "needs turntable: not configured in" in text and "head.toml" in text
    expired = "Timeout (>5.0s) from pytest-timeout" if timeouts == "pytest-timeout" else "no result after 5 s (--hil-timeout)"
    assert "test_hangs" in text and expired in text

"""Exit codes as documented (hil/errors.py): a file that could not be written is a fault of the
run (3), not bad input (2), in every command that reports errors through hil.cli.common.fail."""

from __future__ import annotations

import errno

import pytest
from typer.testing import CliRunner

import hil.session
from hil.cli import app
from hil.errors import EXIT_BAD_INPUT, EXIT_STOPPED


@pytest.fixture
def full_disk(monkeypatch):
    """Every frame's rename fails as on a full disk (ENOSPC), the way hil.session writes frames."""
    real = hil.session.os.replace

    def replace(src, dst, *a, **k):
        if str(dst).endswith(".png"):
            raise OSError(errno.ENOSPC, "No space left on device", str(dst))
        return real(src, dst, *a, **k)

    monkeypatch.setattr(hil.session.os, "replace", replace)


def test_capture_on_a_full_disk_exits_3_naming_the_file(tmp_path, full_disk):
    res = CliRunner().invoke(app, ["capture", "--mock", "--samples", "2", "--out", str(tmp_path / "s")])
    assert res.exit_code == EXIT_STOPPED, res.output
    assert "could not write the frame" in res.output and "000000_cam" in res.output


def test_bad_input_still_exits_2(tmp_path):
    res = CliRunner().invoke(app, ["solve", str(tmp_path / "no-such-session")])
    assert res.exit_code == EXIT_BAD_INPUT, res.output


def test_calibrate_solve_strict_exits_1_on_a_fail_and_still_writes_the_files(tmp_path):
    """A capture whose star images wander by 0.6 px between frames (seeing, a shaking mount): its
    residuals are ~10 x the paper's 0.051 px centroid error, beyond the verdict's FAIL limit of 4 x
    (calibration.verdict). Without --strict that exits 0, with it 1; both write the files."""
    import json

    from calibration.twin import capture_twin_calibration
    from calibration.plan import CalibrationPlan
    from hil.cli.calibrate_app import EXIT_VERDICT_FAIL
    from hil.device import nominal_device

    session = tmp_path / "shaky"
    capture_twin_calibration(session, CalibrationPlan((30.0,), (8,), dwell_s=0.0, tilt_reads=1),
                             nominal=nominal_device(), seed=5, camera_options={"star_jitter_px": 0.6})
    out = tmp_path / "head.toml"
    args = ["calibrate", "solve", str(session), "--out", str(out), "--fix-bias", "--no-crossval"]
    res = CliRunner().invoke(app, [*args, "--strict"])
    assert res.exit_code == EXIT_VERDICT_FAIL == 1, res.output
    assert "verdict: FAIL" in res.stdout and "FAIL residuals: cam0: residual RMS" in res.stdout
    assert out.is_file() and out.with_suffix(".fit.json").is_file()
    res = CliRunner().invoke(app, [*args, "--overwrite", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["verdict"]["verdict"] == "FAIL"

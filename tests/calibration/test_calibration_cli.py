"""hil calibrate: plan, solve and report through the command line."""

from __future__ import annotations

import pytest

from calibration.plan import load_plan


@pytest.mark.slow  # the acceptance capture and calibration (session fixture)
def test_cli(acceptance, one_position, tmp_path):
    """hil calibrate plan writes a loadable plan; solve on a one-position session exits 2 with the
    reason; a bad option value exits 2 naming it; report writes the plots from a device file."""
    from typer.testing import CliRunner

    from hil.cli.calibrate_app import calibrate_app

    run = CliRunner()
    r = run.invoke(calibrate_app, ["plan", "--out", str(tmp_path / "p.toml"), "--positions", "6", "--frames", "3"])
    assert r.exit_code == 0 and load_plan(tmp_path / "p.toml").positions == (0.0, 180.0, 60.0, 240.0, 120.0, 300.0)
    r = run.invoke(calibrate_app, ["solve", str(one_position), "--out", str(tmp_path / "c.toml")])
    assert r.exit_code == 2 and "cannot be separated" in r.output
    r = run.invoke(calibrate_app, ["solve", str(one_position), "--out", str(tmp_path / "c.toml"), "--gauge", "north"])
    assert r.exit_code == 2 and "gauge must be auto, cameras or reference" in r.output
    r = run.invoke(calibrate_app, ["report", str(acceptance["device_path"]), "--out", str(tmp_path / "rep"),
                                   "--no-rerun"])
    assert r.exit_code == 0 and (tmp_path / "rep" / "uncertainty_cam1.png").exists()
    assert not (tmp_path / "rep" / "calibration.rrd").exists()

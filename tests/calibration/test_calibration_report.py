"""The calibration report (calibration.report): markdown, JSON, plots and the Rerun recording."""

from __future__ import annotations

import json

import pytest


@pytest.mark.slow  # the acceptance capture and calibration (session fixture)
def test_report_plots_and_rerun(acceptance, tmp_path):
    """report.md/json carry the per-camera residuals against the floor, the projection
    uncertainty, the parameters with 1-sigma, the correlations and the cross-validation; the PNGs
    are images; the Rerun recording holds residual arrows, uncertainty images and the report."""
    from rerun.chunk import RrdReader

    from calibration.report import write_report

    files = write_report(acceptance["fit_path"], tmp_path / "rep")
    text = files.markdown.read_text()
    for needle in ("noise floor px", "Projection uncertainty", "cam1.f_px", "Cross-validation", "bias"):
        assert needle in text
    summary = json.loads(files.json.read_text())
    res = acceptance["result"]
    assert summary["cameras"]["cam0"]["rms_px"] == pytest.approx(res.stats["cam0"]["rms_px"])
    assert len(files.plots) == 10 and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in files.plots)
    paths = {str(ch.entity_path) for ch in RrdReader(files.rerun).stream()}
    assert {"/report", "/cameras/cam0/residuals", "/cameras/cam2/uncertainty", "/stats/cam1/rms_px"} <= paths

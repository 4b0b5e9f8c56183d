"""The calibration report's pictures and files on a synthetic fit archive (no capture): the
residual map's scale arrows in arcsec and its key, labelled axes, strict report.json, the verdict
at the end of report.md."""

from __future__ import annotations

import json
import math

import pytest
from fit_archives import synthetic_fit

from calibration.report import ARROW_SCALE, CELL_MEAN_SCALE, histogram_figure, residual_figure, write_report
from hil.session import json_ready


def _pixel_arcsec(fit, name="cam0"):
    cam = next(c for c in fit["device"]["camera"] if c["name"] == name)
    return math.degrees(cam["pixel_size_um"] * 1e-3 / cam["focal_length_mm"]) * 3600.0


def test_residual_map_has_scale_arrows_in_arcsec_and_a_key():
    """Two quiver keys: the star layer's arrow of K arcsec is K / (arcsec per px) x 1000 long in
    the map's pixel units, the cell means' x 5000; their labels say the arcsec and the
    magnification; the outliers are in a legend; both axes are labelled."""
    import matplotlib.pyplot as plt
    from matplotlib.quiver import QuiverKey

    fit = synthetic_fit()
    fig = residual_figure(fit, "cam0")
    try:
        ax = fig.axes[0]
        keys = [a for a in ax.artists if isinstance(a, QuiverKey)]
        assert len(keys) == 2
        px = _pixel_arcsec(fit)
        for key, mag in zip(keys, (ARROW_SCALE, CELL_MEAN_SCALE * ARROW_SCALE)):
            label = key.text.get_text()
            arcsec = float(label.split('"')[0])
            assert key.U == pytest.approx(arcsec / px * mag, rel=1e-12)
            assert f"x{mag:g}" in label
            assert key.Q.scale == 1.0 and key.Q.scale_units == "xy"  # the arrows are in data (pixel) units
        assert [t.get_text() for t in ax.get_legend().get_texts()] == ["outlier (5, not fitted)"]
        assert ax.get_xlabel().startswith("u (px") and ax.get_ylabel().startswith("v (px")
    finally:
        plt.close(fig)


def test_report_files_are_strict_and_end_with_the_verdict(tmp_path):
    """A strict archive (NaN written as null: no encoder, no turntable zero) gives a report.json
    that parses as strict JSON,
    report.md ends with the verdict section, the PNGs are PNGs and the histogram's y axis is
    labelled."""
    import matplotlib.pyplot as plt

    fit = json_ready(synthetic_fit(ratios=(1.0, 3.6, 1.1)))  # as the archive is written: NaN as null
    files = write_report(fit, tmp_path / "rep", rerun=False)
    data = json.loads(files.json.read_text(), parse_constant=lambda c: pytest.fail(f"non-strict JSON: {c}"))
    assert data["verdict"]["verdict"] == "FAIL" == files.verdict["verdict"]
    assert data["shared"]["turntable_zero_deg"] == [None, None]
    text = files.markdown.read_text()
    tail = text[text.index("## Verdict: FAIL"):]
    assert "cam1: halves differ 3.60 x" in tail and "##" not in tail[3:]
    assert "**Verdict: FAIL**" in text.splitlines()[2]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in files.plots)
    assert {p.name for p in files.plots} >= {"residuals_cam0.png", "residual_histogram.png", "crossval_cam2.png"}
    fig = histogram_figure(fit)
    try:
        assert fig.axes[0].get_ylabel().startswith("probability density")
        assert fig.axes[0].get_xlabel().startswith("normalised residual")
    finally:
        plt.close(fig)


def test_report_command_ends_with_the_verdict(tmp_path):
    """hil calibrate report on a fit archive prints the verdict and the reason of each WARN/FAIL."""
    from typer.testing import CliRunner

    from hil.cli.calibrate_app import calibrate_app

    path = tmp_path / "x.fit.json"
    path.write_text(json.dumps(json_ready(synthetic_fit(ratios=(1.0, 1.0, 3.6), positions=3)), allow_nan=False))
    r = CliRunner().invoke(calibrate_app, ["report", str(path), "--out", str(tmp_path / "rep"), "--no-rerun"])
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    i = lines.index("verdict: FAIL")
    assert lines[i + 1].startswith("  FAIL cross-validation: cam2: halves differ 3.60 x")
    assert any(line.startswith("  WARN positions: 3 turntable positions") for line in lines[i:])

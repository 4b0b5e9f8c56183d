"""The session figures (fig9/fig10, field.summary): signed errors, robust axes, labels.

The figure objects are opened and read: the y limits must not move when one outlier is
injected, the outlier must be drawn at the axis edge, the plotted values must be the signed
errors (negative ones stay negative) and every axis must say what it shows and in which unit.
"""

import numpy as np
import pytest

from field.summary import ROBUST_K, position_means, robust_limits, session_figures, signed_error_figure
from hil.score import Scorer


def _panel(values):
    return [{"values": values, "unit": "arcsec", "ylabel": "azimuth error (arcsec)", "title": "each fix"}]


def _series(seed=0, n=200):
    rng = np.random.default_rng(seed)
    keys = np.repeat([0.0, 90.0, 180.0, 270.0], n // 4)
    # a signed systematic offset per position (-1.5" ... +1.5") on 0.8" of scatter
    y = np.repeat([-1.5, -0.5, 0.5, 1.5], n // 4) + rng.normal(0.0, 0.8, n)
    return np.arange(n), keys, y


def _plotted_y(ax):
    return np.concatenate([ln.get_ydata() for ln in ax.get_lines() if ln.get_linestyle() == "None"
                           and ln.get_marker() == "."])


def test_axis_limits_ignore_an_outlier_which_is_marked_at_the_edge():
    sample, keys, y = _series()
    bad = y.copy()
    bad[17] = 3600.0  # one fix 1 deg off
    fig = signed_error_figure(sample, keys, _panel(bad), "t")
    ax = fig.axes[0]
    lo, hi = ax.get_ylim()
    # the window is at most median +- 5 robust sigmas plus the 8 % pad of its span (one point in
    # 200 moves the median and the MAD by O(1/n)): the outlier does not scale the axis, and every
    # other fix stays inside it
    med, s = np.median(y), 1.4826 * np.median(np.abs(y - np.median(y)))
    pad = (hi - lo) * 0.08 / 1.16
    assert hi - pad <= med + 1.05 * ROBUST_K * s and lo + pad >= med - 1.05 * ROBUST_K * s
    assert lo < np.delete(bad, 17).min() and np.delete(bad, 17).max() < hi
    edge = [ln for ln in ax.get_lines() if ln.get_marker() == "^" and len(ln.get_xdata())]
    assert len(edge) == 1 and edge[0].get_xdata().tolist() == [17] and lo < edge[0].get_ydata()[0] <= hi
    assert any("1 beyond the axis" in t.get_text() for t in ax.get_legend().get_texts())
    assert 3600.0 not in _plotted_y(ax)


def test_signed_values_means_and_sigmas_are_plotted():
    """Each position's mean with a band of plus and minus the sigma the panel states for it (the
    summary's), drawn as given; a position without a stated sigma gets no band."""
    sample, keys, y = _series(1)
    stated = {0.0: 0.9, 90.0: 1.1, 180.0: 0.7}
    fig = signed_error_figure(sample, keys, [{**_panel(y)[0], "sigma": stated}], "t")
    ax = fig.axes[0]
    got = np.sort(_plotted_y(ax))
    assert np.array_equal(got, np.sort(y)) and (got < 0).sum() > 40  # signed, not |y|
    means = position_means(y, keys)
    for key, (mean, n) in means.items():
        assert n == 50 and mean == pytest.approx(y[keys == key].mean())
    bands = [c.get_paths()[0].vertices[:, 1] for c in ax.collections]
    assert sorted(round(float(b.max() - b.min()), 9) for b in bands) == sorted(round(2 * s, 9) for s in stated.values())
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(f"{means[0.0][0]:+.2f} ± 0.90 arcsec (n=50)" in t for t in texts)
    assert any(f"{means[270.0][0]:+.2f} arcsec (n=50)" in t for t in texts)
    # the legend sits outside the data: right of the histogram beside the series
    box = ax.get_legend().get_bbox_to_anchor().transformed(ax.transAxes.inverted())
    assert box.x0 > 1.0


def test_every_axis_is_labelled_with_its_unit():
    sample, keys, y = _series(2)
    panels = [{"values": y, "unit": "m", "ylabel": "north error (m)", "title": "north", "line": (0.3, "combined")},
              {"values": -y, "unit": "m", "ylabel": "east error (m)", "title": "east"}]
    fig = signed_error_figure(sample, keys, panels, "title")
    series, hists = fig.axes[0::2], fig.axes[1::2]
    assert [a.get_ylabel() for a in series] == ["north error (m)", "east error (m)"]
    assert all(a.get_xlabel() == "sample number" for a in series)
    assert all(a.get_xlabel() == "fixes per bin" and a.get_ylabel() == p["ylabel"] for a, p in zip(hists, panels))
    assert sum(p.get_width() for p in hists[0].patches) == len(y)  # the histogram counts every fix


def test_robust_limits():
    rng = np.random.default_rng(3)
    x = rng.normal(10.0, 2.0, 1000)
    lo, hi = robust_limits(np.append(x, [1e6, -1e6]))
    # within +-5 sigma of 10 (ROBUST_K) plus the 8 % pad, and holding all of the normal scatter
    span = 2 * ROBUST_K * 2.0
    assert 10.0 - 0.6 * span < lo < x.min() and x.max() < hi < 10.0 + 0.6 * span
    assert robust_limits([1.0, 1.0, 1.0], keep=[0.0])[0] < 0.0  # zero (the reference) kept in view


class _Tab:
    """The columns Scorer.signed and session_figures read."""

    def __init__(self, n, truth_gaz):
        self.sample = np.arange(n)
        self.position = np.repeat([0.0, 180.0], n // 2)
        self.turntable = self.position.copy()
        self.truth_gaz = truth_gaz
        self.truth_az = truth_gaz

    def __len__(self):
        return len(self.sample)


def test_session_figures_plot_the_scorers_signed_errors():
    """fig9/fig10 of a twin-like session: north/east and azimuth errors with their signs, from
    Scorer.signed, whose components give back eq. 13's distance."""
    from hil.metrics import position_error_m

    n = 40
    rng = np.random.default_rng(4)
    truth_gaz = 64.4 + np.repeat([0.0, 180.0], n // 2)
    lat0, lon0 = 43.8458, 125.4045
    glat = lat0 + rng.normal(0, 1.0 / 3600, n)
    glon = lon0 + rng.normal(0, 1.0 / 3600, n)
    gaz = truth_gaz + (1.0 + rng.normal(0, 0.5, n)) / 3600
    sc = Scorer("truth", (lat0, lon0, 200.0), (lat0, lon0), (64.4, 64.4))
    tab = _Tab(n, truth_gaz)
    signed = sc.signed(tab, glat, glon, gaz)
    # the components are those of eq. 13 to first order (offsets of ~30 m: 1e-5 relative)
    dist = position_error_m(lat0, lon0, glat, glon, 200.0)
    assert np.allclose(np.hypot(signed["north_m"], signed["east_m"]), dist, rtol=1e-4)
    assert np.all(np.sign(signed["north_m"]) == np.sign(glat - lat0))
    assert np.allclose(signed["azimuth_arcsec"], (gaz - truth_gaz) * 3600, atol=1e-6)
    stated = [{"angle_deg": a, "sigma": {"lat_m": 5.0 + a / 90, "lon_m": 4.0, "azimuth_arcsec": 0.8}} for a in (0.0, 180.0)]
    figs = session_figures(tab, {"per_fix": signed, "corrected": signed},
                           {"scored_against": "truth", "combined": {"errors": {"geodetic_azimuth0_signed_arcsec": 1.0},
                                                                   "signed": {"north_m": 2.0, "east_m": -3.0},
                                                                   "positions": stated}})
    f9, f10 = figs["fig9_position_error.png"], figs["fig10_azimuth_error.png"]
    assert "against the twin's truth" in f9._suptitle.get_text() and "1-sigma as summary.json" in f9._suptitle.get_text()
    # the bands are the summary's per-position 1-sigma: north 5 m and 7 m, east 4 m, azimuth 0.8"
    for ax, half in ((f9.axes[0], (5.0, 7.0)), (f9.axes[2], (4.0, 4.0)), (f10.axes[0], (0.8, 0.8))):
        widths = [float(np.ptp(c.get_paths()[0].vertices[:, 1])) for c in ax.collections]
        assert np.allclose(widths, 2 * np.array(half))
    assert np.allclose(np.sort(_plotted_y(f9.axes[0])), np.sort(signed["north_m"]))
    assert np.allclose(np.sort(_plotted_y(f9.axes[2])), np.sort(signed["east_m"]))
    assert np.allclose(np.sort(_plotted_y(f10.axes[0])), np.sort(signed["azimuth_arcsec"]))
    assert [a.get_ylabel() for a in f10.axes] == ["azimuth error (arcsec)"] * 4
    assert any("combined estimate (X_B at turntable 0) +1.00\"" in t.get_text() for t in f10.axes[2].get_legend().get_texts())

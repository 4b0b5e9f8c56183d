"""The astrogeodetic mode's Monte Carlo: what the error budget allows for the measured deflection
of the vertical (xi, eta), per observing plan, each error source alone and all together.

On a surveyed point the head measures the astronomic (plumb-line) position; the deflection is
``xi = Phi - phi``, ``eta = (Lambda - lambda) cos(phi)`` (paper eqs. 11-12 solved for it,
docs/astrogeodetic.md). The geodetic position is exact (GNSS), so the error of xi is the north
error of the astronomic position and the error of eta its east error, both in arcsec of arc:
the trials' signed ``dn_arcsec``, ``de_arcsec`` (:class:`hil.montecarlo.engine.Trials`) with the
deflection *data* (Table 1 item A) switched off, since the measurement does not use it.

Points: every plan of :data:`hil.montecarlo.protocols.PROTOCOLS` (1, 2 and 4 turntable positions,
one fix each), for two heads:

* ``calibrated``: the head after a calibration; what is left of the calibration is Table 1's
  items 7-8 (``calibration.*``), read as one rigid offset of each camera's field
  (``Readings.calibration = "camera"``). The engine draws it anew for every fix, so over P
  positions it averages like a random error; a night's residual is one offset for all fixes,
  whose body-fixed part the positions cancel (as for the device.* errors);
* ``uncalibrated``: the nominal device file on a head with the budget's ``device.*`` errors
  (focal length, principal point, k1, mount angles), items 7-8 off.

Both add the inclinometer's per-session bias (``tilt.bias``). Each source alone, then all of them.
The statistic is the standard deviation (ddof 1) of the signed error over the solved trials, and
its standard error sigma / sqrt(2 (n - 1)). The plans' positions turn every body-fixed error with
the table (the bias, the refraction model's lift, a camera's rigid offset), so two or four
positions cancel their tilt part (:mod:`hil.montecarlo.protocols`); the summary of a field
session states the same rule per source beside its measured deflection
(:func:`field.summary.measured_deflection`, docs/astrogeodetic.md).

One fix per position: in a session of n fixes a position the random sources (:data:`RANDOM`)
shrink by sqrt(n); the others are fixed for the night and do not.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.budget import Budget
from hil.montecarlo.engine import MonteCarloError, Readings, Scenario
from hil.montecarlo.protocols import PROTOCOLS
from hil.montecarlo.runner import run_many

#: The error sources of the mode (label -> budget source names or prefixes).
SOURCES = {
    "inclinometer noise (item 1)": ("tilt.noise",),
    "centroids (item 2)": ("centroid.noise",),
    "calibration residual (items 7-8)": ("calibration",),
    "head's device errors (device.*)": ("device",),
    "met sensor (items 3-5)": ("met",),
    "refraction model (item B)": ("refraction.model",),
    "polar motion (item 9)": ("polar_motion",),
    "inclinometer bias (tilt.bias)": ("tilt.bias",),
}
#: Sources drawn anew for every fix (they average down over a session's fixes).
RANDOM = ("inclinometer noise (item 1)", "centroids (item 2)", "met sensor (items 3-5)")
ALL = "all sources"
#: The heads compared: label -> the sources it has.
HEADS = {
    "calibrated": tuple(k for k in SOURCES if k != "head's device errors (device.*)"),
    "uncalibrated": tuple(k for k in SOURCES if k != "calibration residual (items 7-8)"),
}


@dataclass(frozen=True)
class DovRow:
    """One point: plan, head, source, the spread of the measured deflection's error (arcsec)."""

    plan: str
    positions: int
    head: str
    source: str
    sigma_xi: float
    sigma_eta: float
    mean_xi: float
    mean_eta: float
    se_sigma_xi: float
    se_sigma_eta: float
    n: int
    n_failed: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def dov_points(budget: Budget, base: Scenario | None = None) -> list[tuple[str, str, str, Scenario]]:
    """The points (plan, head, source, Scenario) of the scenario (module docstring)."""
    from hil.montecarlo.paper import PAPER_READINGS

    if budget["tilt.bias"].distribution == "none":
        raise MonteCarloError("the astrogeodetic scenario needs the budget's tilt.bias entry (the inclinometer's "
                              "per-session bias); this budget has none")
    base = base or Scenario(budget, readings=PAPER_READINGS)
    readings = Readings(**{**base.readings.__dict__, "calibration": "camera"})
    points = []
    for plan, positions in PROTOCOLS.items():
        for head, sources in HEADS.items():
            for source in (*sources, ALL):
                names = [n for s in (sources if source == ALL else (source,)) for n in SOURCES[s]]
                points.append((plan, head, source, base.with_(budget=budget.only(*names), readings=readings,
                                                               positions_deg=positions,
                                                               label=f"{plan}, {head}: {source}")))
    return points


def _row(plan: str, head: str, source: str, scn: Scenario, trials) -> DovRow:
    ok = trials.ok
    n = int(ok.sum())
    if n < 2:
        raise MonteCarloError(f"{scn.label}: {n} of {len(trials)} trials solved")
    xi, eta = trials.dn_arcsec[ok], trials.de_arcsec[ok]
    s_xi, s_eta = float(np.std(xi, ddof=1)), float(np.std(eta, ddof=1))
    k = 1.0 / math.sqrt(2.0 * (n - 1))
    return DovRow(plan, len(scn.positions_deg), head, source, s_xi, s_eta, float(xi.mean()), float(eta.mean()),
                  s_xi * k, s_eta * k, n, int(len(trials) - n))


def run_dov(budget: Budget, n_trials: int, seed: int = 0, *, base: Scenario | None = None, **kwargs) -> list[DovRow]:
    """Run every point of :func:`dov_points` (keywords as :func:`hil.montecarlo.runner.run_many`)."""
    points = dov_points(budget, base)
    trials = run_many([p[3] for p in points], n_trials, seed, label="astrogeodetic", **kwargs)
    return [_row(*p, t) for p, t in zip(points, trials)]


def dov_table(rows: list[DovRow]) -> str:
    """The rows as a Markdown table (arcsec)."""
    lines = ["| plan | head | source | sigma xi / \" | sigma eta / \" | mean xi / \" | mean eta / \" |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        name = f"**{r.source}**" if r.source == ALL else r.source
        lines.append(f"| {r.plan} ({r.positions}) | {r.head} | {name} | {r.sigma_xi:.3f} | {r.sigma_eta:.3f} | "
                     f"{r.mean_xi:+.3f} | {r.mean_eta:+.3f} |")
    return "\n".join(lines)


def write_dov_report(rows: list[DovRow], out, n_trials: int, seed: int) -> list[Path]:
    """astrogeodetic.md (the table), astrogeodetic.json and astrogeodetic.png in ``out``."""
    from hil.session import json_ready

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    worst_se = max(max(r.se_sigma_xi, r.se_sigma_eta) for r in rows)
    text = "\n".join([
        "# Astrogeodetic mode: what the budget allows for the measured deflection", "",
        f"{n_trials} trials a point, seed {seed}. Standard deviation of the error of the measured xi (north) and "
        "eta (east) over the solved trials, one fix per turntable position, the deflection data off (the "
        "measurement does not use them); standard error of each sigma at most "
        f"{worst_se:.3f}\". A calibrated head keeps Table 1's items 7-8 as one offset per camera; an uncalibrated "
        "one has the budget's device.* errors. In a session of n fixes a position the random sources ("
        + ", ".join(RANDOM) + ") shrink by sqrt(n), the others stay.", "", dov_table(rows), "",
        "![astrogeodetic](astrogeodetic.png)", ""])
    md = out / "astrogeodetic.md"
    md.write_text(text, encoding="utf-8")
    js = out / "astrogeodetic.json"
    js.write_text(json.dumps(json_ready({"n_trials": n_trials, "seed": seed, "random_sources": list(RANDOM),
                                         "rows": [r.as_dict() for r in rows]}), indent=2, allow_nan=False) + "\n",
                  encoding="utf-8")
    png = out / "astrogeodetic.png"
    plot_dov(rows, png)
    return [md, js, png]


def plot_dov(rows: list[DovRow], path) -> None:
    """One panel a head: per source, sigma of xi and eta (arcsec) for each plan, as bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    heads = list(dict.fromkeys(r.head for r in rows))
    plans = list(dict.fromkeys(r.plan for r in rows))
    fig, axes = plt.subplots(1, len(heads), figsize=(6.0 * len(heads), 5.2), dpi=110, squeeze=False)
    colours = {"single": "#c0392b", "reversal": "#2980b9", "four-position": "#27ae60"}
    for ax, head in zip(axes[0], heads):
        sources = list(dict.fromkeys(r.source for r in rows if r.head == head))
        y = np.arange(len(sources))
        h = 0.8 / (2 * len(plans))
        for i, plan in enumerate(plans):
            by = {r.source: r for r in rows if r.head == head and r.plan == plan}
            for j, (comp, hatch) in enumerate((("sigma_xi", ""), ("sigma_eta", "//"))):
                vals = [getattr(by[s], comp) if s in by else np.nan for s in sources]
                ax.barh(y - 0.4 + h * (2 * i + j + 0.5), vals, height=h, color=colours.get(plan, "#7f8c8d"),
                        hatch=hatch, edgecolor="white", linewidth=0.3,
                        label=f"{plan}: {'xi' if j == 0 else 'eta'}")
        ax.set_yticks(y)
        ax.set_yticklabels(sources, fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("1-sigma of the measured deflection's error, one fix a position (arcsec)")
        ax.set_title(f"{head} head")
        ax.grid(axis="x", alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="lower right", framealpha=0.85)
    fig.suptitle("astrogeodetic mode: what each error source leaves in xi (solid) and eta (hatched), per plan")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)

"""The astrogeodetic mode's Monte Carlo: what the error budget allows for the measured deflection
of the vertical (xi, eta), per observing plan, each error source alone and all together.

On a surveyed point the head measures the astronomic (plumb-line) position; the deflection is
``xi = Phi - phi``, ``eta = (Lambda - lambda) cos(phi)`` (paper eqs. 11-12 solved for it,
docs/astrogeodetic.md). The geodetic position is exact (GNSS), so the error of xi is the north
error of the astronomic position and the error of eta its east error, both in arcsec of arc:
the trials' signed ``dn_arcsec``, ``de_arcsec`` (:class:`hil.montecarlo.engine.Trials`) with the
deflection *data* (Table 1 item A) switched off, since the measurement does not use it.

Points: every plan of :data:`hil.montecarlo.protocols.PROTOCOLS` (1, 2 and 4 turntable positions,
one fix each), each error source alone, then all of them for three heads (:data:`HEADS`):

* ``paper (items 7-8)``: the paper's calibration error, Table 1's items 7-8 (``calibration.*``),
  drawn per star (the paper's reading);
* ``uncalibrated (device.*)``: the nominal device file on a head off by the budget's ``device.*``
  errors (focal length, principal point, k1, mount angles), one true head a trial, the same for
  all its fixes, as on a night;
* ``calibrated``: neither: what the plan leaves of the other sources when the head is known.
  The calibration's own residual is the session's (its fit archive's covariance), which the
  summary adds beside the measured deflection (:func:`field.summary.deflection_budget`).

Every head has the inclinometer's per-session bias (``tilt.bias``). The sources every head shares
are run once a plan (head "every head"). The statistic is the standard deviation (ddof 1) of
the signed error over the solved trials, and its standard error sigma / sqrt(2 (n - 1)). The
plans' positions turn every body-fixed error with the table (the bias, a true head's mount
errors), so two or four positions cancel its tilt part (:mod:`hil.montecarlo.protocols`); the
summary of a field session states the same rule per source (docs/astrogeodetic.md).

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
from hil.montecarlo.engine import MonteCarloError, Scenario
from hil.montecarlo.protocols import PROTOCOLS
from hil.montecarlo.runner import run_many

#: The error sources of the mode (label -> budget source names or prefixes).
SOURCES = {
    "inclinometer noise (item 1)": ("tilt.noise",),
    "centroids (item 2)": ("centroid.noise",),
    "met sensor (items 3-5)": ("met",),
    "refraction model (item B)": ("refraction.model",),
    "polar motion (item 9)": ("polar_motion",),
    "inclinometer bias (tilt.bias)": ("tilt.bias",),
    "calibration error (items 7-8)": ("calibration",),
    "true head's device errors (device.*)": ("device",),
}
#: Sources drawn anew for every fix (they average down over a session's fixes).
RANDOM = ("inclinometer noise (item 1)", "centroids (item 2)", "met sensor (items 3-5)",
          "calibration error (items 7-8)")
ALL = "all sources"
SHARED = "every head"
#: The sources every head has, and the heads compared: label -> the source of its own (or None).
COMMON = tuple(SOURCES)[:6]
HEADS = {
    "paper (items 7-8)": "calibration error (items 7-8)",
    "uncalibrated (device.*)": "true head's device errors (device.*)",
    "calibrated": None,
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


def dov_points(budget: Budget, base: Scenario | None = None, sources=None) -> list[tuple[str, str, str, Scenario]]:
    """The points (plan, head, source, Scenario) of the scenario (module docstring); ``sources``:
    only these labels (of :data:`SOURCES` and :data:`ALL`), default all."""
    from hil.montecarlo.paper import PAPER_READINGS

    if budget["tilt.bias"].distribution == "none":
        raise MonteCarloError("the astrogeodetic scenario needs the budget's tilt.bias entry (the inclinometer's "
                              "per-session bias); this budget has none")
    base = base or Scenario(budget, readings=PAPER_READINGS)
    only = None if sources is None else set(sources)
    unknown = sorted((only or set()) - set(SOURCES) - {ALL})
    if unknown:
        raise MonteCarloError(f"unknown source(s) {unknown}; known: {', '.join([*SOURCES, ALL])}")
    rows = [(SHARED, source, (source,)) for source in COMMON]
    for head, own in HEADS.items():
        rows += ([(head, own, (own,))] if own else []) + [(head, ALL, COMMON + ((own,) if own else ()))]
    points = []
    for plan, positions in PROTOCOLS.items():
        for head, source, labels in rows:
            if only is not None and source not in only:
                continue
            names = [n for label in labels for n in SOURCES[label]]
            points.append((plan, head, source, base.with_(budget=budget.only(*names), positions_deg=positions,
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


def run_dov(budget: Budget, n_trials: int, seed: int = 0, *, base: Scenario | None = None, sources=None,
            **kwargs) -> list[DovRow]:
    """Run every point of :func:`dov_points` (keywords as :func:`hil.montecarlo.runner.run_many`)."""
    points = dov_points(budget, base, sources)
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
        f"{worst_se:.3f}\". Heads: the paper's calibration error (Table 1 items 7-8, per star), an uncalibrated "
        "head (the budget's device.* errors, one true head a trial) and a calibrated one (neither; its fit's "
        "residual is the session's). In a session of n fixes a position the random sources ("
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
    """Per row of the table (a source, or a head's own source and all its sources), sigma of xi
    and eta (arcsec) for each plan, as bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plans = list(dict.fromkeys(r.plan for r in rows))
    keys = list(dict.fromkeys((r.head, r.source) for r in rows))
    by = {(r.plan, r.head, r.source): r for r in rows}
    fig, ax = plt.subplots(figsize=(10.0, 1.2 + 0.42 * len(keys)), dpi=110)
    colours = {"single": "#c0392b", "reversal": "#2980b9", "four-position": "#27ae60"}
    y = np.arange(len(keys))
    h = 0.8 / (2 * len(plans))
    for i, plan in enumerate(plans):
        for j, (comp, hatch) in enumerate((("sigma_xi", ""), ("sigma_eta", "//"))):
            vals = [getattr(by[(plan, *k)], comp) if (plan, *k) in by else np.nan for k in keys]
            ax.barh(y - 0.4 + h * (2 * i + j + 0.5), vals, height=h, color=colours.get(plan, "#7f8c8d"), hatch=hatch,
                    edgecolor="white", linewidth=0.3, label=f"{plan}: {'xi' if j == 0 else 'eta'}")
    ax.set_yticks(y)
    ax.set_yticklabels([source if head == SHARED else f"{head}: {source}" for head, source in keys], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("1-sigma of the measured deflection's error, one fix a position (arcsec)")
    ax.grid(axis="x", alpha=0.3)
    fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=len(plans) * 2, fontsize=8, frameon=False)
    ax.set_title("astrogeodetic mode: what each error source leaves in xi (solid) and eta (hatched), per plan",
                 fontsize=10)
    fig.tight_layout(rect=(0.0, 0.5 / (1.2 + 0.42 * len(keys)), 1.0, 1.0))
    fig.savefig(path)
    plt.close(fig)

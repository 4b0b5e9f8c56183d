"""Measured deflections of the vertical of many sessions (one station each): a table (CSV and
GeoJSON) and a map of the deflection vectors (docs/astrogeodetic.md).

Each session's summary (:func:`field.summary.summarize`, from its fix records) gives
``combined.deflection_measured``: xi (north) and eta (east) in arcsec, their
1-sigma, and the deflection data (model) where the session had it; ``time_utc`` is the UTC of
the session's first sample. Every number's unit is in its column (property) name.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

COLUMNS = ("station", "time_utc", "lat_deg", "lon_deg", "height_m", "xi_arcsec", "eta_arcsec", "sigma_xi_arcsec",
           "sigma_eta_arcsec", "model_xi_arcsec", "model_eta_arcsec", "residual_xi_arcsec", "residual_eta_arcsec",
           "fixes")


class StationError(ValueError):
    """A session that cannot give a station (no site, no solved fix); names the folder."""


def station_row(folder) -> dict:
    """One station: the measured deflection of the session in ``folder`` (see COLUMNS)."""
    from field.summary import summarize
    from hil.session import Session

    folder = Path(folder)
    summary = summarize(folder)[0]
    d = (summary.get("combined") or {}).get("deflection_measured")
    if not d:
        raise StationError(f"{folder}: no measured deflection (the session needs a site and a solved combined "
                           "estimate; solve or replay it first)")
    session = Session(folder)
    site = session.site or {}
    model = d.get("model_arcsec") or [math.nan, math.nan]
    res = d.get("measured_minus_model_arcsec") or [math.nan, math.nan]
    return {"station": folder.name, "time_utc": first_sample_utc(session), "lat_deg": site.get("lat_deg"), "lon_deg": site.get("lon_deg"),
            "height_m": site.get("height_m"), "xi_arcsec": d["xi_arcsec"], "eta_arcsec": d["eta_arcsec"],
            "sigma_xi_arcsec": d["sigma_xi_arcsec"], "sigma_eta_arcsec": d["sigma_eta_arcsec"],
            "model_xi_arcsec": model[0], "model_eta_arcsec": model[1], "residual_xi_arcsec": res[0],
            "residual_eta_arcsec": res[1], "fixes": summary["combined"].get("fixes_used")}


def first_sample_utc(session) -> str | None:
    """When the station was observed: the UTC of the session's first sample with a time (the
    devices' clock), None when no sample has one. Not session.json's ``created_utc``, which is
    when the computer made the folder (a replayed or copied session keeps its own night)."""
    for sample in session.samples():
        if sample.utc:
            return sample.utc
    return None


#: What :func:`write_stations` writes in its folder, by kind.
STATION_FILES = {"csv": "stations.csv", "geojson": "stations.geojson", "png": "stations.png"}


def station_paths(out) -> dict[str, Path]:
    """{kind: path} of the files :func:`write_stations` writes in ``out``."""
    return {kind: Path(out) / name for kind, name in STATION_FILES.items()}


def write_stations(folders, out) -> dict[str, Path]:
    """stations.csv, stations.geojson and stations.png in ``out`` for the sessions in ``folders``."""
    rows = [station_row(f) for f in folders]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = station_paths(out)
    with paths["csv"].open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    features = [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [r["lon_deg"], r["lat_deg"]]},
                 "properties": {k: r[k] for k in COLUMNS if k not in ("lat_deg", "lon_deg")}} for r in rows]
    paths["geojson"].write_text(json.dumps({"type": "FeatureCollection", "features": features}, allow_nan=False,
                                           default=lambda x: None) + "\n", encoding="utf-8")
    plot_stations(rows, paths["png"])
    return paths


def plot_stations(rows: list[dict], path) -> None:
    """A map (longitude east, latitude north) of the deflection vectors (eta east, xi north) with
    their 1-sigma ellipses and a scale arrow in arcsec."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Ellipse

    lon = np.array([r["lon_deg"] for r in rows], float)
    lat = np.array([r["lat_deg"] for r in rows], float)
    eta = np.array([r["eta_arcsec"] for r in rows], float)
    xi = np.array([r["xi_arcsec"] for r in rows], float)
    span = max(float(np.ptp(lon)), float(np.ptp(lat)), 0.01)
    size = max(float(np.max(np.hypot(eta, xi))), 1.0)
    scale = 0.25 * span / size                     # deg of map per arcsec of deflection
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.quiver(lon, lat, eta * scale, xi * scale, angles="xy", scale_units="xy", scale=1.0, color="tab:blue",
              width=0.004, label="measured deflection (eta east, xi north)")
    for r, x0, y0 in zip(rows, lon, lat):
        ax.add_patch(Ellipse((x0 + r["eta_arcsec"] * scale, y0 + r["xi_arcsec"] * scale),
                             2 * r["sigma_eta_arcsec"] * scale, 2 * r["sigma_xi_arcsec"] * scale, fill=False,
                             color="tab:blue", lw=0.8))
        if math.isfinite(r["model_xi_arcsec"]):
            ax.plot([x0, x0 + r["model_eta_arcsec"] * scale], [y0, y0 + r["model_xi_arcsec"] * scale], color="tab:orange",
                    lw=1.2, ls="--")
        ax.annotate(r["station"], (x0, y0), fontsize=7, xytext=(3, -9), textcoords="offset points")
    ref = float(10 ** math.floor(math.log10(size)))
    x0, y0 = lon.min() - 0.2 * span, lat.min() - 0.2 * span
    ax.quiver([x0], [y0], [ref * scale], [0.0], angles="xy", scale_units="xy", scale=1.0, color="black", width=0.004)
    ax.annotate(f'{ref:g}"', (x0 + 0.5 * ref * scale, y0), xytext=(0, 5), textcoords="offset points", ha="center")
    ax.plot([], [], color="tab:orange", ls="--", label="deflection data (model)")
    ax.set_xlim(lon.min() - 0.35 * span, lon.max() + 0.35 * span)
    ax.set_ylim(lat.min() - 0.35 * span, lat.max() + 0.35 * span)
    ax.set_aspect(1.0 / max(math.cos(math.radians(float(lat.mean()))), 0.1))
    ax.ticklabel_format(useOffset=False)
    ax.set_xlabel("geodetic longitude (deg, east)")
    ax.set_ylabel("geodetic latitude (deg, north)")
    ax.set_title("deflection of the vertical per station (ellipses: 1-sigma)")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)

"""The calibration report: numbers, plots and a Rerun log, drawn from a fit archive.

:func:`write_report` reads the fit archive that :meth:`calibration.fit.CalibrationResult.save`
writes (``NAME.fit.json`` beside the calibrated device file) and makes, in one folder:

* ``report.md`` and ``report.json`` (strict JSON): the verdict PASS / WARN / FAIL with its reasons
  (:mod:`calibration.verdict`); per camera the residual statistics against the
  centroid-noise floor (the RMS of the noise model's per-star sigma, and the paper's 0.051 px,
  section 2.1 item 4), the outliers, the model choice for the tangential terms (BIC), the
  parameter table with 1-sigma, the correlations above 0.9, the shared parameters
  (inclinometer biases, turntable zero, plumb-line offset, turntable axis tilt), the projection
  uncertainty over each field (RMS and maximum, arcsec) and the cross-validation (the two halves'
  difference against the uncertainty predicted for it; mrcal's test of a calibration);
* ``residuals_<camera>.png``: every inlier's residual vector over the field (magnified) with the
  mean residual of each cell of an 8 x 6 grid, and the outliers marked; a scale arrow in arcsec
  for each magnification and a key;
* ``uncertainty_<camera>.png``: the predicted 1-sigma (RMS over the two directions) of the
  body-frame ray of every pixel, arcsec;
* ``crossval_<camera>.png``: the two halves' difference over the field and the predicted one;
* ``residual_histogram.png``: normalised residuals per camera against N(0, 1);
* ``calibration.rrd``: the same as a Rerun recording (rerun-sdk 0.41: residual arrows and
  star points per camera, the uncertainty maps as images, the statistics as scalars, the
  report as a markdown document).

Units: pixels for residuals, arcseconds for angles, as the archive has them.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.verdict import judge
from hil.errors import InputError
from hil.session import json_ready

#: Magnification of the residual vectors in the vector maps.
ARROW_SCALE = 1000.0
#: The cell means are magnified this many times more than the single residuals.
CELL_MEAN_SCALE = 5.0
#: Correlations at least this large (in magnitude) are listed.
HIGH_CORRELATION = 0.9


class ReportError(InputError):
    """A fit archive that cannot be read or is not one."""


def load_fit(path) -> dict:
    """The fit archive at ``path``; a calibrated device file's path finds its ``.fit.json``."""
    from calibration.result import fit_archive_path

    path = Path(path)
    if path.suffix == ".toml":
        path = fit_archive_path(path)
    if not path.exists():
        raise ReportError("no fit archive (written by 'hil calibrate solve' beside the device file)", file=path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ReportError(f"not valid JSON ({exc.msg})", file=path, line=exc.lineno) from None
    if not isinstance(data, dict) or data.get("format") != "celestial-hil calibration fit 1":
        raise ReportError("not a calibration fit archive (format 'celestial-hil calibration fit 1')", file=path)
    return data


@dataclass
class ReportFiles:
    """The files a report wrote."""

    folder: Path
    markdown: Path
    json: Path
    plots: list[Path] = field(default_factory=list)
    rerun: Path | None = None
    verdict: dict | None = None


# ----------------------------------------------------------------------------- numbers
def camera_names(fit: dict) -> list[str]:
    return [c["name"] for c in fit["device"]["camera"]]


def _num(x) -> float:
    """A number of the archive as a float: strict JSON holds "no value" (NaN) as null."""
    return math.nan if x is None else float(x)


def summary(fit: dict) -> dict:
    """The report's numbers (report.json), with the verdict (:func:`calibration.verdict.judge`)."""
    names = camera_names(fit)
    proj = {g["camera"]: g for g in fit["projection"]}
    cams = {}
    for name in names:
        st = fit["stats"][name]
        s = np.array(proj[name]["sigma_arcsec"], dtype=float)
        rms, floor = _num(st["rms_px"]), _num(st["noise_floor_px"])
        cams[name] = {**st, "projection_rms_arcsec": float(np.sqrt(np.mean(s ** 2))),
                      "projection_max_arcsec": float(s.max()),
                      "residual_to_floor": rms / floor if floor else math.nan,
                      "residual_to_paper": rms / st["paper_centroid_px"]}
    return {"cameras": cams, "shared": fit["shared"], "gauge": fit["gauge"], "bias_fitted": fit["bias_fitted"],
            "fit": fit["stats"].get("fit"), "tangential": fit["tangential"],
            "correlations": [c for c in fit["correlations"] if abs(c[2]) >= HIGH_CORRELATION],
            "crossval": _crossval_numbers(fit.get("crossval")), "timings": fit["timings"],
            "warnings": fit["warnings"], "parameters": fit["parameters"], "verdict": judge(fit).to_json()}


def _crossval_numbers(cv: dict | None) -> dict | None:
    if not cv:
        return None
    if not cv.get("ok"):
        return {"ok": False, "reason": cv.get("reason")}
    out = {k: v for k, v in cv.items() if k != "cameras"}
    out["cameras"] = {n: {k: v for k, v in c.items() if k != "grid"} for n, c in cv["cameras"].items()}
    return out


def markdown(fit: dict) -> str:
    """report.md."""
    s = summary(fit)
    lines = ["# Star-field calibration", "", f"**Verdict: {s['verdict']['verdict']}** (the reasons at the end).", ""]
    fitst = s["fit"] or {}
    lines.append(f"{fitst.get('stars', '?')} stars in {fitst.get('samples', '?')} samples, "
                 f"{fitst.get('parameters', '?')} parameters, {fitst.get('outliers', 0)} outliers flagged; "
                 f"gauge: {s['gauge']}; inclinometer bias {'fitted' if s['bias_fitted'] else 'held at the nominal value'}.")
    lines.append("")
    lines += ["## Residuals against the centroid-noise floor", "",
              "| camera | stars | outliers | RMS px | RMS arcsec | noise floor px | RMS / floor | paper 0.051 px | noise model a, c px |",
              "|---|---|---|---|---|---|---|---|---|"]
    for n, c in s["cameras"].items():
        lines.append(f"| {n} | {c['inliers']} | {c['outliers']} | {_num(c['rms_px']):.4f} | {_num(c['rms_arcsec']):.3f} | "
                     f"{_num(c['noise_floor_px']):.4f} | {c['residual_to_floor']:.3f} | {c['residual_to_paper']:.2f} x | "
                     f"{c['noise_a']:.2f}, {c['noise_c_px']:.4f} |")
    lines += ["", "## Projection uncertainty over each field (1-sigma of the body-frame ray)", "",
              "| camera | RMS arcsec | max arcsec |", "|---|---|---|"]
    for n, c in s["cameras"].items():
        lines.append(f"| {n} | {c['projection_rms_arcsec']:.3f} | {c['projection_max_arcsec']:.3f} |")
    lines += ["", "## Parameters (1-sigma)", "", "| parameter | value | 1-sigma | unit |", "|---|---|---|---|"]
    for p in s["parameters"]:
        if p["sigma"] == 0.0 and p["name"].split(".")[-1] in ("k2", "p1", "p2"):
            continue  # not fitted (model choice)
        if not math.isfinite(_num(p["value"])):
            continue
        lines.append(f"| {p['name']} | {p['value']:.10g} | {_num(p['sigma']):.4g} | {p['unit']} |")
    sh = s["shared"]
    lines += ["", "## Shared parameters", "",
              (f"- inclinometer bias (rho, tau): {sh['bias_arcsec'][0][0]:.3f} +- {sh['bias_arcsec'][0][1]:.3f}\", "
               f"{sh['bias_arcsec'][1][0]:.3f} +- {sh['bias_arcsec'][1][1]:.3f}\" "
               f"({sh['tilt_readings_used']} samples, {sh['tilt_reading_sigma_arcsec']:.2f}\" per reading)")
              if sh.get("bias_fitted", True) else
              (f"- inclinometer bias held at the device file's value: {sh['bias_arcsec'][0][0]:.3f}\", "
               f"{sh['bias_arcsec'][1][0]:.3f}\" (not measured: one turntable position)"),
              (f"- turntable zero (astronomic azimuth of X_B at encoder 0): {sh['turntable_zero_deg'][0]:.6f} deg "
               f"+- {sh['turntable_zero_deg'][1] * 3600:.2f}\" over {sh['positions']} positions")
              if math.isfinite(_num(sh["turntable_zero_deg"][0])) else "- turntable zero: not measured (no encoder angles)",
              f"- plumb line against the site's deflection data (east, north): {sh['plumb_offset_arcsec'][0][0]:.2f} "
              f"+- {sh['plumb_offset_arcsec'][0][1]:.2f}\", {sh['plumb_offset_arcsec'][1][0]:.2f} +- "
              f"{sh['plumb_offset_arcsec'][1][1]:.2f}\"",
              f"- turntable axis tilt (east, north): {sh['axis_tilt_arcsec'][0][0]:.2f}\", {sh['axis_tilt_arcsec'][1][0]:.2f}\""]
    tang = s["tangential"]
    lines += ["", "## Model choice (k2; tangential p1, p2)", "", f"Criterion: {tang['criterion']}.", ""]
    for n, c in tang["cameras"].items():
        parts = []
        for ext, label in (("k2", "k2"), ("tangential", "p1, p2")):
            e = c.get(ext, {})
            d = e.get("delta_chi2")
            parts.append(f"{'with' if e.get('used') else 'without'} {label}"
                         + (f" (chi2 reduction {d:.1f}, threshold {e['threshold']:.1f})" if d is not None else " (fixed)"))
        lines.append(f"- {n}: " + "; ".join(parts))
    lines += ["", f"## Correlations |r| >= {HIGH_CORRELATION}", ""]
    if s["correlations"]:
        lines += [f"- {a} / {b}: {r:+.4f}" for a, b, r in s["correlations"][:40]]
    else:
        lines.append("none")
    cv = s["crossval"]
    lines += ["", "## Cross-validation (two halves fitted apart)", ""]
    if not cv:
        lines.append("not run")
    elif not cv.get("ok"):
        lines.append(f"not possible: {cv.get('reason')}")
    else:
        lines += [f"Split: {cv['split']}, {cv['samples'][0]} + {cv['samples'][1]} samples.", "",
                  "| camera | RMS difference arcsec | predicted arcsec | ratio |", "|---|---|---|---|"]
        for n, c in cv["cameras"].items():
            lines.append(f"| {n} | {c['rms_difference_arcsec']:.3f} | {c['rms_predicted_arcsec']:.3f} | {_num(c['ratio']):.2f} |")
        lines.append("")
        lines.append(f"Bias difference of the halves: {cv['bias_difference_arcsec'][0]:.2f}\", "
                     f"{cv['bias_difference_arcsec'][1]:.2f}\".")
    if s["warnings"]:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in s["warnings"]]
    lines += ["", "## Timings (s)", "", ", ".join(f"{k} {v:.2f}" for k, v in s["timings"].items()), ""]
    lines += verdict_markdown(s["verdict"])
    return "\n".join(lines)


def verdict_markdown(verdict: dict) -> list[str]:
    """The report's last section: the verdict and every finding (docs/calibration-method.md)."""
    lines = [f"## Verdict: {verdict['verdict']}", ""]
    lines += [f"- {r['level']} {r['check']}: {r['text']}" for r in verdict["reasons"]]
    return lines + [""]


# ------------------------------------------------------------------------------- plots
def _plt():
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _camera(fit: dict, name: str) -> dict:
    return next(c for c in fit["device"]["camera"] if c["name"] == name)


def _stars(fit: dict, index: int) -> dict:
    st = fit["stars"]
    cam = np.array(st["camera"])
    sel = cam == index
    return {k: np.asarray(v)[sel] for k, v in st.items()}


def _pixel_scale_arcsec(cam: dict) -> float:
    """Angular size of one pixel at the principal point (arcsec) of a device-file camera table."""
    return math.degrees(cam["pixel_size_um"] * 1e-3 / cam["focal_length_mm"]) * 3600.0


def _nice(x: float) -> float:
    """The 1, 2 or 5 times a power of ten nearest below ``x`` (> 0): a scale arrow's length."""
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    e = math.floor(math.log10(x))
    return max(m for m in (1.0, 2.0, 5.0, 10.0) if m * 10 ** e <= x * (1 + 1e-9)) * 10 ** e


def residual_figure(fit: dict, name: str, cells: tuple[int, int] = (8, 6)):
    """The residual vector map of one camera as a matplotlib figure: every inlier's residual
    magnified :data:`ARROW_SCALE` times (grey), the mean of each cell of a ``cells`` grid with at
    least 3 stars magnified 5 x more (red), the outliers (orange x); a scale arrow in arcsec for
    each of the two magnifications (``matplotlib.quiver.QuiverKey``, lengths a 1-2-5 value near
    the layer's RMS) and a key below the map. Axes: sensor pixels u (right), v (down)."""
    plt = _plt()
    i = camera_names(fit).index(name)
    cam = _camera(fit, name)
    w, h = cam["resolution"]
    px_arcsec = _pixel_scale_arcsec(cam)
    st = _stars(fit, i)
    ins = st["inlier"].astype(bool)
    du, dv = st["du_px"][ins].astype(float), st["dv_px"][ins].astype(float)
    fig, ax = plt.subplots(figsize=(9, 8))
    stars = ax.quiver(st["u"][ins], st["v"][ins], du * ARROW_SCALE, dv * ARROW_SCALE, angles="xy",
                      scale_units="xy", scale=1.0, width=0.0015, color="0.55", alpha=0.7)
    gx = np.clip((st["u"][ins] / w * cells[0]).astype(int), 0, cells[0] - 1)
    gy = np.clip((st["v"][ins] / h * cells[1]).astype(int), 0, cells[1] - 1)
    cu, cv, mu, mv = [], [], [], []
    for a in range(cells[0]):
        for b in range(cells[1]):
            m = (gx == a) & (gy == b)
            if m.sum() >= 3:
                cu.append((a + 0.5) * w / cells[0])
                cv.append((b + 0.5) * h / cells[1])
                mu.append(du[m].mean())
                mv.append(dv[m].mean())
    mean_scale = CELL_MEAN_SCALE * ARROW_SCALE
    rms = float(np.sqrt(np.mean(du ** 2 + dv ** 2) / 2.0)) if ins.any() else math.nan
    key_star = _nice(rms * px_arcsec)
    ax.quiverkey(stars, 0.05, -0.14, key_star / px_arcsec * ARROW_SCALE,
                 f'{key_star:g}" (star residual, x{ARROW_SCALE:g})', labelpos="E", coordinates="axes")
    if mu:
        means = ax.quiver(cu, cv, np.array(mu) * mean_scale, np.array(mv) * mean_scale, angles="xy",
                          scale_units="xy", scale=1.0, width=0.004, color="C3")
        key_mean = _nice(float(np.sqrt(np.mean(np.square(mu) + np.square(mv)) / 2.0)) * px_arcsec)
        ax.quiverkey(means, 0.55, -0.14, key_mean / px_arcsec * mean_scale,
                     f'{key_mean:g}" (cell mean of >= 3 stars, x{mean_scale:g})', labelpos="E", coordinates="axes")
    out = ~ins
    if out.any():
        ax.plot(st["u"][out], st["v"][out], "x", color="C1", label=f"outlier ({int(out.sum())}, not fitted)")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.17), frameon=False)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px, right)")
    ax.set_ylabel("v (px, down)")
    ax.set_title(f"{name}: residuals (observed - model) of {int(ins.sum())} stars, RMS {rms:.4f} px = "
                 f"{rms * px_arcsec:.3f}\" per axis\n"
                 f"grey: each star x{ARROW_SCALE:g}; red: mean of an {cells[0]} x {cells[1]} cell x{mean_scale:g}")
    fig.tight_layout()
    return fig


def plot_residuals(fit: dict, name: str, path: Path, cells: tuple[int, int] = (8, 6)) -> Path:
    """Residual vector map of one camera (:func:`residual_figure`) as a PNG."""
    plt = _plt()
    fig = residual_figure(fit, name, cells)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _grid_image(ax, u, v, values, shape, w, h, vmax=None):
    """Draw grid values (arcsec) over a w x h sensor; returns the image for a colour bar."""
    img = np.asarray(values).reshape(shape)
    im = ax.imshow(img, extent=(float(np.min(u)), float(np.max(u)), float(np.max(v)), float(np.min(v))),
                   cmap="viridis", vmin=0.0, vmax=vmax)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    return im


def plot_uncertainty(fit: dict, name: str, path: Path) -> Path:
    """Projection uncertainty map of one camera (module docstring)."""
    plt = _plt()
    cam = _camera(fit, name)
    g = next(x for x in fit["projection"] if x["camera"] == name)
    w, h = cam["resolution"]
    fig, ax = plt.subplots(figsize=(8, 6))
    im = _grid_image(ax, g["u"], g["v"], g["sigma_arcsec"], g["shape"], w, h)
    fig.colorbar(im, ax=ax, label="1-sigma of the ray (arcsec)")
    s = np.array(g["sigma_arcsec"])
    ax.set_title(f"{name}: projection uncertainty, RMS {np.sqrt(np.mean(s ** 2)):.3f}\", max {s.max():.3f}\"")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_crossval(fit: dict, name: str, path: Path) -> Path | None:
    """The two halves' difference and its prediction over one camera's field."""
    cv = fit.get("crossval")
    if not cv or not cv.get("ok"):
        return None
    plt = _plt()
    c = cv["cameras"][name]
    g = c["grid"]
    cam = _camera(fit, name)
    w, h = cam["resolution"]
    vmax = float(max(np.max(g["difference_arcsec"]), np.max(g["predicted_arcsec"])))
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    for ax, key, title in ((axes[0], "difference_arcsec", "difference of the halves"),
                           (axes[1], "predicted_arcsec", "predicted 1-sigma of the difference")):
        im = _grid_image(ax, g["u"], g["v"], g[key], g["shape"], w, h, vmax)
        ax.set_title(f"{name}: {title}")
    fig.colorbar(im, ax=axes, label="arcsec")
    fig.suptitle(f"cross-validation: RMS difference {c['rms_difference_arcsec']:.3f}\", predicted "
                 f"{c['rms_predicted_arcsec']:.3f}\" (ratio {c['ratio']:.2f})")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def histogram_figure(fit: dict):
    """Normalised residuals (residual / the noise model's sigma) per camera against N(0, 1), as a
    matplotlib figure."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 5))
    bins = np.linspace(-5, 5, 81)
    for i, name in enumerate(camera_names(fit)):
        st = _stars(fit, i)
        ins = st["inlier"].astype(bool)
        z = np.concatenate([st["du_px"][ins] / st["sigma_px"][ins], st["dv_px"][ins] / st["sigma_px"][ins]])
        ax.hist(z, bins=bins, density=True, histtype="step", label=f"{name} (std {np.std(z):.3f})")
    x = np.linspace(-5, 5, 400)
    ax.plot(x, np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi), "k--", label="N(0, 1)")
    ax.set_yscale("log")
    ax.set_ylim(1e-4, 1)
    ax.set_xlabel("normalised residual: residual / the noise model's sigma (per axis, du and dv)")
    ax.set_ylabel("probability density (log)")
    ax.legend(loc="upper right", fontsize="small")
    ax.set_title("normalised residuals of the inliers")
    fig.tight_layout()
    return fig


def plot_histogram(fit: dict, path: Path) -> Path:
    """The histogram of :func:`histogram_figure` as a PNG."""
    plt = _plt()
    fig = histogram_figure(fit)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------- rerun
def write_rerun(fit: dict, path: Path, text: str, application_id: str = "celestial-hil-calibration") -> Path:
    """The report as a Rerun recording (module docstring)."""
    import rerun as rr

    plt = _plt()
    cmap = plt.get_cmap("viridis")
    rec = rr.RecordingStream(application_id)
    rec.save(path)
    rec.log("report", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
    s = summary(fit)
    for i, name in enumerate(camera_names(fit)):
        st = _stars(fit, i)
        ins = st["inlier"].astype(bool)
        origins = np.column_stack([st["u"], st["v"]])
        vec = np.column_stack([st["du_px"], st["dv_px"]]) * ARROW_SCALE
        colors = np.where(ins[:, None], np.array([[120, 120, 255]]), np.array([[255, 120, 0]])).astype(np.uint8)
        rec.log(f"cameras/{name}/residuals", rr.Arrows2D(vectors=vec, origins=origins, colors=colors), static=True)
        rec.log(f"cameras/{name}/stars", rr.Points2D(origins, radii=2.0, colors=colors), static=True)
        g = next(x for x in fit["projection"] if x["camera"] == name)
        img = np.array(g["sigma_arcsec"]).reshape(g["shape"])
        rgb = (cmap(img / max(img.max(), 1e-12))[..., :3] * 255).astype(np.uint8)
        rec.log(f"cameras/{name}/uncertainty", rr.Image(rgb), static=True)
        c = s["cameras"][name]
        for key in ("rms_px", "noise_floor_px", "projection_rms_arcsec", "projection_max_arcsec"):
            rec.log(f"stats/{name}/{key}", rr.Scalars([_num(c[key])]), static=True)
    for k, (v, sig) in enumerate(fit["shared"]["bias_arcsec"]):
        rec.log(f"stats/bias/{'rho' if k == 0 else 'tau'}_arcsec", rr.Scalars([float(v)]), static=True)
    for line in fit["warnings"]:
        rec.log("warnings", rr.TextLog(line, level="WARN"), static=True)
    rec.flush(timeout_sec=30.0)
    rec.disconnect()
    return path


# ------------------------------------------------------------------------------- entry
def write_report(fit, out_dir, *, rerun: bool = True) -> ReportFiles:
    """Write the whole report (module docstring) for a fit archive (dict, path, or a
    :class:`calibration.fit.CalibrationResult`) into ``out_dir``."""
    if isinstance(fit, (str, Path)):
        fit = load_fit(fit)
    elif not isinstance(fit, dict):
        fit = json.loads(json.dumps(fit.to_json(), default=_default))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(fit)
    md = out / "report.md"
    md.write_text(text, encoding="utf-8")
    js = out / "report.json"
    numbers = summary(fit)
    js.write_text(json.dumps(json_ready(numbers), indent=1, allow_nan=False, default=_default) + "\n",
                  encoding="utf-8")
    files = ReportFiles(out, md, js, verdict=numbers["verdict"])
    for name in camera_names(fit):
        files.plots.append(plot_residuals(fit, name, out / f"residuals_{name}.png"))
        files.plots.append(plot_uncertainty(fit, name, out / f"uncertainty_{name}.png"))
        p = plot_crossval(fit, name, out / f"crossval_{name}.png")
        if p is not None:
            files.plots.append(p)
    files.plots.append(plot_histogram(fit, out / "residual_histogram.png"))
    if rerun:
        files.rerun = write_rerun(fit, out / "calibration.rrd", text)
    return files


def _default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")

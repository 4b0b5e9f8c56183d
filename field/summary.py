"""The summary of a field session: eqs. 13-15 per turntable position and overall, the combined
estimate (:mod:`field.plans`), plots like the paper's Figs. 9-10, JSON and a readable table.

Errors are measured against the twin's *truth* when the session has it (twin sessions), else
against the surveyed *reference* of session.json, as the paper does in the field (section 5:
the GPS position and the azimuth calibrated on Polaris):

* position error (eq. 13): distance between the ECEF points of the reference and the solved
  (phi, lambda) at the site's height, metres -- geodetic (after the deflection data, eqs.
  11-12) and astronomic (the plumb line; against the reference site moved by the deflection
  data when there is no truth);
* azimuth error (eq. 14): |A_ref - A| wrapped, arcsec; per fix A_ref is the truth of that
  sample, or the reference azimuth of X_B at turntable 0 plus the encoder angle of the sample;
* over many fixes (eq. 15): the mean M and the mean absolute deviation MS.

Four groups of figures: ``per_fix`` (each fix as solved), ``corrected`` (each fix with the
estimated inclinometer bias removed and its azimuth referred to the combined vertical),
``combined`` (the session's one estimate: plumb line and azimuth of X_B at turntable 0), each
overall and per position; and the bookkeeping: samples planned, recorded, solved, lost by
reason, device errors and reconnects.

Files written by :func:`write_summary` next to the fixes: ``summary.json``, ``summary.txt``,
``fig9_position_error.png``, ``fig10_azimuth_error.png``.

What the records hold (``records``) is counted from the files themselves, so that the summary
says what was taken after any stop, a kill -9 included: the lines of samples.jsonl, those whose
frames are missing, frame files no line names, the fix records, those whose line never reached
disk (not counted: the report scores only fixes of recorded samples), lines without a fix
record, fix records that cannot be read, and which samples the recording holds. Bad fix
records are reported with their file and line, never followed.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.dov import astronomic_to_geodetic
from hil.errors import WriteError
from hil.metrics import mean_and_ms
from hil.score import Scorer
from hil.session import FRAMES, Session, json_lines, resolve_inside, write_atomic, write_json_atomic

SUMMARY_JSON = "summary.json"
SUMMARY_TXT = "summary.txt"
FIG9 = "fig9_position_error.png"
FIG10 = "fig10_azimuth_error.png"
#: The paper's field results (section 5): first run, second run after fine levelling (M, MS).
PAPER_FIELD = {"run 1": {"position_m": (193.4, 7.1), "azimuth_arcsec": (8.1, 1.9)},
               "run 2": {"position_m": (163.0, 7.6), "azimuth_arcsec": (3.5, 1.5)}}


# --------------------------------------------------------------------------- the fix table
@dataclass
class FixTable:
    """One row per fix record (arrays, NaN where unsolved or unknown). Angles in degrees."""

    sample: np.ndarray
    ok: np.ndarray
    reason: list
    lat: np.ndarray
    lon: np.ndarray
    az: np.ndarray
    glat: np.ndarray
    glon: np.ndarray
    gaz: np.ndarray
    position: np.ndarray
    turntable: np.ndarray
    stars: np.ndarray
    residual: np.ndarray
    dov: tuple[float, float] = (0.0, 0.0)
    truth_az: np.ndarray | None = None
    truth_gaz: np.ndarray | None = None
    errors: list = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.sample.size)


class SummaryNotWritten(WriteError):
    """The summary was built but (some of) its files could not be written; ``summary`` holds it."""

    def __init__(self, what: str, path, exc: OSError | None, summary: dict):
        super().__init__(what, path, exc)
        self.summary = summary


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def fix_record_problem(rec) -> str:
    """Why a fix record cannot be used ("" when it can): docs/formats.md's keys and types."""
    if not isinstance(rec, dict):
        return "a fix record must be a JSON object"
    n = rec.get("sample")
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        return f"field 'sample': expected an integer >= 0, got {n!r}"
    if not isinstance(rec.get("ok"), bool):
        return f"field 'ok': expected true or false, got {rec.get('ok')!r}"
    if rec["ok"]:
        for part in ("astronomic", "geodetic"):
            obj = rec.get(part)
            if not isinstance(obj, dict):
                return f"field '{part}': expected an object, got {obj!r}"
            for key in ("lat_deg", "lon_deg", "azimuth_deg"):
                if not _finite(obj.get(key)):
                    return f"field '{part}.{key}': expected a number (deg), got {obj.get(key)!r}"
        dov = rec["geodetic"].get("dov_arcsec")
        if dov is not None and not (isinstance(dov, list) and len(dov) == 2 and all(_finite(x) for x in dov)):
            return f"field 'geodetic.dov_arcsec': expected two numbers (arcsec), got {dov!r}"
    for key in ("plan_turntable_deg", "turntable_deg", "stars_used", "residual_rms_arcsec"):
        if rec.get(key) is not None and not _finite(rec[key]):
            return f"field '{key}': expected a number, got {rec[key]!r}"
    if rec.get("reason") is not None and not isinstance(rec["reason"], str):
        return f"field 'reason': expected a text, got {rec['reason']!r}"
    return ""


def read_fix_records(path) -> tuple[list[tuple[int, dict]], list[str]]:
    """The fix records of a fixes.jsonl as (line number, record), and the lines that cannot be
    used, each ``FILE:LINE: why`` (not UTF-8, not JSON, a field missing or of the wrong type).
    A last line cut short (a killed run) is skipped without a word: it was never complete."""
    path = Path(path)
    good, bad = [], []
    for lineno, text, problem in json_lines(path):
        if problem:
            bad.append(f"{path}:{lineno}: {problem}")
            continue
        if not text.endswith("\n"):
            break
        try:
            rec = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            bad.append(f"{path}:{lineno}: not valid JSON ({getattr(exc, 'msg', exc)})")
            continue
        problem = fix_record_problem(rec)
        if problem:
            bad.append(f"{path}:{lineno}: {problem}")
            continue
        good.append((lineno, rec))
    return good, bad


def read_fixes(path) -> list[dict]:
    """The usable fix records of a fixes.jsonl (:func:`read_fix_records`)."""
    return [rec for _, rec in read_fix_records(path)[0]]


def fix_table(session: Session, records: list[dict], lines: dict | None = None) -> FixTable:
    """Join fix records with the session's lines (plan and encoder angles, truth, errors).
    ``lines``: sample number -> usable SampleLine (default: read from the session)."""
    lines = lines if lines is not None else {s.sample: s for s in session.samples() if not s.refused}
    site = session.site or {}
    dov = tuple(site.get("dov_arcsec") or (0.0, 0.0))
    n = len(records)
    cols = {k: np.full(n, np.nan) for k in ("lat", "lon", "az", "glat", "glon", "gaz", "position", "turntable",
                                           "stars", "residual", "truth_az", "truth_gaz")}
    ok = np.zeros(n, bool)
    sample = np.zeros(n, int)
    reasons, errors = [], []
    for i, r in enumerate(records):
        sample[i] = int(r.get("sample") if r.get("sample") is not None else -1)
        ok[i] = bool(r.get("ok"))
        reasons.append(r.get("reason", ""))
        line = lines.get(sample[i])
        raw = line.raw if line is not None else {}
        errors.append(list(line.errors) if line is not None else [])
        plan = r.get("plan_turntable_deg", raw.get("plan_turntable_deg"))
        tt = r.get("turntable_deg", raw.get("turntable_deg"))
        cols["position"][i] = np.nan if plan is None else float(plan)
        cols["turntable"][i] = np.nan if tt is None else float(tt)
        if line is not None and isinstance(line.truth, dict):
            cols["truth_az"][i] = line.truth.get("azimuth_deg", np.nan)
            cols["truth_gaz"][i] = line.truth.get("azimuth_geodetic_deg", np.nan)
        if ok[i]:
            a, g = r["astronomic"], r["geodetic"]
            cols["lat"][i], cols["lon"][i], cols["az"][i] = a["lat_deg"], a["lon_deg"], a["azimuth_deg"]
            cols["glat"][i], cols["glon"][i], cols["gaz"][i] = g["lat_deg"], g["lon_deg"], g["azimuth_deg"]
            cols["stars"][i] = r.get("stars_used", np.nan)
            cols["residual"][i] = r.get("residual_rms_arcsec", np.nan)
            if g.get("dov_arcsec"):
                dov = tuple(g["dov_arcsec"])
    cols["position"] = np.where(np.isfinite(cols["position"]), cols["position"], 0.0)
    has_truth = session.truth is not None
    return FixTable(sample, ok, reasons, cols["lat"], cols["lon"], cols["az"], cols["glat"], cols["glon"], cols["gaz"],
                    cols["position"], cols["turntable"], cols["stars"], cols["residual"], dov,
                    cols["truth_az"] if has_truth else None, cols["truth_gaz"] if has_truth else None, errors)


# ----------------------------------------------------------------------------- the scoring
def _stats(errs: dict[str, np.ndarray], mask: np.ndarray) -> dict:
    """Eq. 15 (M, MS) of every error kind over the fixes in ``mask``."""
    out = {}
    for k, v in errs.items():
        m, ms = mean_and_ms(np.asarray(v, float)[mask])
        out[k] = {"mean": m, "ms": ms}
    out["solved"] = int(np.isfinite(np.asarray(errs["geodetic_position_m"], float)[mask]).sum())
    return out


def _grouped(errs, tab: FixTable, ok: np.ndarray) -> dict:
    from hil.plan import position_key

    out = {"overall": {"fixes": int(ok.sum()), **_stats(errs, ok)}, "positions": {}}
    keys = np.array([position_key(p) for p in tab.position])
    for key in dict.fromkeys(keys.tolist()):
        m = ok & (keys == key)
        out["positions"][f"{key:g}"] = {"fixes": int(m.sum()), **_stats(errs, m)}
    return out


def summarize(session_folder, fixes_path=None) -> tuple[dict, FixTable, dict]:
    """The summary (JSON-ready dict), the fix table and the per-fix error arrays of a session."""
    from field.plans import combine

    session = Session(session_folder)
    path = Path(fixes_path) if fixes_path is not None else session.folder / "fixes.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no fix records (run or replay the session first)")
    samples = list(session.samples())
    lines = {s.sample: s for s in samples if not s.refused}
    records, rejected = read_fix_records(path)
    used, without_line, repeated, seen = [], [], [], set()
    for _, r in records:
        n = r["sample"]
        if n not in lines:
            without_line.append(n)  # a killed run: its line never reached disk; not scored
        elif n in seen:
            repeated.append(n)
        else:
            seen.add(n)
            used.append(r)
    tab = fix_table(session, used, lines)
    scorer = Scorer.for_session(session)
    raw = scorer.per_fix(tab, tab.lat, tab.lon, tab.az, tab.glat, tab.glon, tab.gaz)
    meta_field = session.meta.get("field") or {}
    out: dict = {"session": str(session.folder), "fixes_file": str(path), "plan": meta_field.get("plan"),
                 "scored_against": scorer.kind, "samples_planned": meta_field.get("samples"),
                 "samples_recorded": len(lines), "fix_records": len(tab),
                 "fixes_solved": int(tab.ok.sum())}
    out["records"] = record_book(session, samples, lines, seen, without_line, repeated, rejected,
                                 meta_field if fixes_path is None else None)
    out["lateness"] = _lateness(lines.values())
    out["per_fix"] = _grouped(raw, tab, tab.ok)
    corrected = {k: np.full(len(tab), np.nan) for k in raw}
    signed = {"per_fix": scorer.signed(tab, tab.glat, tab.glon, tab.gaz)}
    signed["corrected"] = {k: np.full(len(tab), np.nan) for k in signed["per_fix"]}
    if tab.ok.any():
        comb = combine(tab.lat, tab.lon, tab.az, tab.position, tab.turntable, dov_arcsec=tab.dov)
        syst = attach_session_sigma(comb, session, [(p, r.get("stars")) for r, p, ok in zip(used, tab.position, tab.ok) if ok])
        g = [astronomic_to_geodetic(a, b, c, *tab.dov) if np.isfinite(a) else (np.nan,) * 3
             for a, b, c in zip(comb.corrected_lat_deg, comb.corrected_lon_deg, comb.corrected_az_deg)]
        g = np.array(g, float).reshape(-1, 3)
        corrected = scorer.per_fix(tab, comb.corrected_lat_deg, comb.corrected_lon_deg, comb.corrected_az_deg,
                                   g[:, 0], g[:, 1], g[:, 2])
        out["corrected"] = _grouped(corrected, tab, comb.used)
        out["combined"] = {**comb.as_dict(), "errors": scorer.combined(comb)}
        signed["corrected"] = scorer.signed(tab, g[:, 0], g[:, 1], g[:, 2])
        north, east = scorer.signed_position(comb.geodetic["lat_deg"], comb.geodetic["lon_deg"])
        out["combined"]["signed"] = {"north_m": float(north), "east_m": float(east)}
        out["combined"]["normalised_errors"] = normalised_errors(comb, session)
        dov = measured_deflection(comb, session, syst)
        if dov:
            out["combined"]["deflection_measured"] = dov
        if session.truth and "inclinometer_bias_deg" in session.truth:
            nominal = _device_bias(session)
            true = session.truth["inclinometer_bias_deg"]
            out["combined"]["true_residual_bias_arcsec"] = [3600.0 * (true[0] - nominal[0]),
                                                            3600.0 * (true[1] - nominal[1])]
    out["lost"] = _lost(tab)
    out["device_errors"] = _device_errors(tab)
    if "result" in meta_field:
        out["run"] = meta_field["result"]
    if isinstance(meta_field.get("runs"), list) and len(meta_field["runs"]) > 1:
        out["runs"] = meta_field["runs"]
    out["paper_field"] = PAPER_FIELD
    return out, tab, {"per_fix": raw, "corrected": corrected, "signed": signed}


def attach_session_sigma(comb, session: Session, fixes=()):
    """Give the combined estimate its 1-sigma (:mod:`field.uncertainty`) from the session's
    systematics and the stars the solved ``fixes`` used ((plan angle, stars) pairs,
    :func:`field.uncertainty.star_pixels`), and return the systematics; without a readable
    device file the estimate stays without one (None)."""
    from field.uncertainty import session_systematics, star_pixels

    try:
        syst = session_systematics(session)
    except Exception:  # noqa: BLE001 -- no device file or budget: no sigma rather than no summary
        return None
    comb.attach_sigma(syst, float((session.site or {}).get("height_m") or 0.0), star_pixels(fixes) or None)
    return syst


def measured_deflection(comb, session: Session, syst=None) -> dict:
    """The deflection of the vertical the combined astronomic estimate measures at the session's
    geodetic site (:func:`hil.dov.measured_deflection_arcsec`, arcsec, north and east positive),
    its 1-sigma (the astronomic estimate's own: no deflection data in it), what is left of each
    error source in it (:func:`deflection_budget`, with the session's systematics ``syst``), the
    deflection data of the session (the model) and measured minus model; on a twin also
    measured minus the true deflection over its sigma. Empty without a site or a sigma."""
    site = session.site or {}
    out = _live_deflection(comb, site)
    if out is None:
        return {}
    if syst is not None:
        out["budget_left_arcsec"] = deflection_budget(comb, syst)
    xi, eta, s_xi, s_eta = (out[k] for k in ("xi_arcsec", "eta_arcsec", "sigma_xi_arcsec", "sigma_eta_arcsec"))
    model = site.get("dov_arcsec")
    if model is not None:
        out["model_arcsec"] = list(model)
        out["measured_minus_model_arcsec"] = [xi - model[0], eta - model[1]]
    true = ((session.truth or {}).get("site") or {}).get("dov_arcsec")
    if true is not None:
        out["true_arcsec"] = list(true)
        out["normalised_error"] = [(xi - true[0]) / s_xi, (eta - true[1]) / s_eta]
    return out


#: What :func:`deflection_budget` names, and what each holds.
DEFLECTION_SOURCES = {
    "scatter": "the fixes' scatter: inclinometer noise, centroids, met sensor, what varies fix to fix",
    "calibration": "the calibration's covariance (its equivalent inclinometer bias)",
    "inclinometer_bias": "the inclinometer's per-session bias (budget tilt.bias)",
    "refraction_model": "the refraction model's error (budget refraction.model)",
    "deflection_data": "the deflection data: not in the measurement (in the geodetic result only)",
}


def deflection_budget(comb, syst) -> dict:
    """What is left of each error source of the budget in the measured deflection: 1-sigma
    [xi, eta] arcsec per :data:`DEFLECTION_SOURCES` key. Each is the combined estimate's
    covariance (:func:`field.uncertainty.combined_covariance`, the one that states its sigma)
    with that source alone: xi the north part, eta the east part (arcsec of arc). A plan of two
    or more positions cancels the body-fixed ones (the bias, the refraction model's tilt, the
    calibration's bias equivalent): they are 0 there, as in the Monte Carlo of this mode
    (:mod:`hil.montecarlo.astrogeodetic`). The covariance is linear in the sources, so their
    variances add up to the stated sigma's."""
    from field.uncertainty import Systematics, combined_covariance

    zero3, zero2 = np.zeros((3, 3)), np.zeros((2, 2))
    none = {"calibration": zero3, "calibration_source": "", "tilt_bias": 0.0, "refraction": 0.0,
            "deflection": (0.0, 0.0)}
    k, s = comb.shared  # the shared sources' response and covariance: the cameras' parameters, then refraction
    cams, refr = np.zeros_like(s), np.zeros_like(s)
    if s.size:
        cams[:-1, :-1], refr[-1, -1] = s[:-1, :-1], s[-1, -1]
    nothing = (k, np.zeros_like(s))
    alone = {"scatter": (comb.random_cov[:2, :2], float(comb.random_cov[2, 2]), none, nothing),
             "calibration": (zero2, 0.0, none, (k, cams)),
             "inclinometer_bias": (zero2, 0.0, {**none, "tilt_bias": syst.tilt_bias}, nothing),
             "refraction_model": (zero2, 0.0, none, (k, refr))}
    out = {}
    for name, (random_u, var_a, parts, shared) in alone.items():
        cov = combined_covariance(random_u, var_a, comb.lat_deg, comb.azimuth0_deg, Systematics(**parts),
                                  comb.bias_arcsec is not None, shared)
        out[name] = [math.sqrt(max(cov[1, 1], 0.0)), math.sqrt(max(cov[0, 0], 0.0))]
    out["deflection_data"] = [0.0, 0.0]
    return out


def _live_deflection(comb, site: dict | None) -> dict | None:
    """The measured deflection (xi, eta and their sigma, arcsec) of a running combined estimate
    at the site (:func:`hil.dov.measured_deflection_arcsec`); None without a site or sigma."""
    from hil.dov import measured_deflection_arcsec

    site = site or {}
    if comb.sigma is None or site.get("lat_deg") is None or site.get("lon_deg") is None:
        return None
    xi, eta = measured_deflection_arcsec(comb.lat_deg, comb.lon_deg, site["lat_deg"], site["lon_deg"])
    return {"xi_arcsec": xi, "eta_arcsec": eta, "sigma_xi_arcsec": comb.sigma["lat_arcsec"],
            "sigma_eta_arcsec": comb.sigma["lon_arcsec"] * math.cos(math.radians(site["lat_deg"]))}


def live_systematics(folder):
    """The systematics (:func:`field.uncertainty.session_systematics`) of the session being
    written in ``folder``, for the live view's sigma; None when they cannot be read."""
    from field.uncertainty import session_systematics

    try:
        return session_systematics(Session(folder))
    except Exception:  # noqa: BLE001 -- the live view then shows no sigma; the summary says why
        return None


def normalised_errors(comb, session: Session) -> dict:
    """The twin's true error of the combined estimate divided by its stated 1-sigma, signed,
    per coordinate (astronomic and geodetic; empty without truth or sigma): what the honesty
    check of docs/field.md averages over seeds."""
    truth = session.truth or {}
    if comb.sigma is None or "astronomic" not in truth or "site" not in truth:
        return {}
    from hil.metrics import signed_angle_deg

    out = {}
    for kind, (lat, lon, az), sig, (tlat, tlon, taz) in (
            ("astronomic", (comb.lat_deg, comb.lon_deg, comb.azimuth0_deg), comb.sigma,
             (truth["astronomic"]["lat_deg"], truth["astronomic"]["lon_deg"], truth.get("azimuth_deg"))),
            ("geodetic", (comb.geodetic["lat_deg"], comb.geodetic["lon_deg"], comb.geodetic["azimuth0_deg"]),
             comb.geodetic_sigma, (truth["site"]["lat_deg"], truth["site"]["lon_deg"],
                                   truth.get("azimuth_geodetic_deg")))):
        row = {"lat": (lat - tlat) * 3600.0 / sig["lat_arcsec"],
               "lon": float(signed_angle_deg(lon, tlon)) * 3600.0 / sig["lon_arcsec"]}
        if taz is not None:
            row["azimuth0"] = float(signed_angle_deg(az, taz)) * 3600.0 / sig["azimuth_arcsec"]
        out[kind] = row
    return out


def lateness_stats(values) -> dict:
    """p50, p99 and max (ms) of trigger lateness values, and how many."""
    lat = np.asarray([v for v in values if v is not None], float)
    if lat.size == 0:
        return {"p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan"), "n": 0}
    return {"p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
            "max_ms": float(lat.max()), "n": int(lat.size)}


def lost_reason(reason: str) -> str:
    """A short category of why a sample was not solved: the first device named in it, else the
    solver's reason up to its first detail."""
    head = reason.split(";", 1)[0].strip()
    dev = head.split(":", 1)[0].strip()
    if ":" in head and (dev in ("inclinometer", "met", "turntable") or dev.startswith("camera ")):
        return f"{dev} failed"
    return head.split("(", 1)[0].strip()[:80] or "unknown"


def _lateness(samples) -> dict:
    """p50 / p99 / max (ms) of the recorded lines' ``lateness_ms`` (:func:`lateness_stats`)."""

    return lateness_stats([s.raw.get("lateness_ms") for s in samples if _finite(s.raw.get("lateness_ms"))])


def record_book(session: Session, samples: list, lines: dict, fixed: set, without_line: list, repeated: list,
                rejected: list, meta_field: dict | None) -> dict:
    """What each of a session's records holds, counted from its files (see the module docs)."""
    folder = session.folder
    missing_frames, named = [], set()
    for s in lines.values():
        for cam, rel in s.frames.items():
            if rel is None or cam in s.frame_problems:
                continue
            try:
                path = resolve_inside(folder, rel)
            except Exception:  # noqa: BLE001 -- a path the reader refuses is reported by the solve, not here
                continue
            named.add(path)
            if not path.is_file():
                missing_frames.append(f"sample {s.sample} {cam}: {rel}")
    frames_dir = folder / FRAMES
    orphans = sorted(p.name for p in frames_dir.glob("*.png") if p.resolve() not in named) if frames_dir.is_dir() else []
    book = {"lines": len(lines), "lines_refused": [s.refused for s in samples if s.refused],
            "frames_missing": missing_frames, "frames_not_in_any_line": orphans,
            "fix_records_scored": len(fixed), "fix_records_without_line": sorted(without_line),
            "fix_records_repeated": sorted(repeated), "fix_records_unreadable": rejected,
            "lines_without_fix_record": sorted(set(lines) - fixed)}
    if meta_field is not None:
        book["recording"] = _recording_book(folder, set(lines))
    return book


def _recording_book(folder: Path, recorded: set) -> dict:
    """Which samples the recording (all its segments) holds, against the recorded lines."""
    from field.recording import read_recording, recording_files, recording_status

    files = recording_files(folder)
    if not files:
        return {"files": [], "samples": 0}
    try:
        rec = read_recording(files)
    except Exception as exc:  # noqa: BLE001 -- a recording rerun cannot read is reported, not fatal
        return {"files": [recording_status(p) for p in files], "error": f"{type(exc).__name__}: {exc}"}
    held = set()
    for ent in rec.values():
        held.update(int(k) for k in ent["sample"])
    return {"files": [recording_status(p) for p in files], "samples": len(held & recorded),
            "samples_missing": sorted(recorded - held), "samples_without_line": sorted(held - recorded)}


def _device_bias(session: Session) -> tuple[float, float]:
    try:
        return session.device().inclinometer_bias_deg
    except Exception:  # a session without a readable device file: the nominal bias is taken as 0
        return (0.0, 0.0)


def _lost(tab: FixTable) -> dict:
    """Unsolved fixes by reason (the first device that failed, else the solver's reason)."""

    reasons = Counter(lost_reason(r) for r, ok in zip(tab.reason, tab.ok) if not ok)
    return {"total": int((~tab.ok).sum()), "by_reason": dict(reasons)}


def _device_errors(tab: FixTable) -> dict:
    """Device errors in the recorded lines, by device; reconnects and warnings counted apart."""
    errs, recon, warn = Counter(), Counter(), Counter()
    for line_errors in tab.errors:
        for e in line_errors:
            dev = e.split(":", 1)[0].replace("camera ", "").strip()
            if "reconnect" in e:
                recon[dev] += 1
            elif "warning" in e:
                warn[dev] += 1
            else:
                errs[dev] += 1
    return {"errors": dict(errs), "reconnects": dict(recon), "warnings": dict(warn)}


# ------------------------------------------------------------------------------ the output
def format_table(s: dict) -> str:
    """The summary as a readable table (text)."""
    lines = [f"field session {s['session']}  plan {s.get('plan')}  scored against the {s['scored_against']}",
             f"samples: planned {s.get('samples_planned')}, recorded {s['samples_recorded']}, "
             f"fix records {s['fix_records']}, solved {s['fixes_solved']}, lost {s['lost']['total']}"]
    if s["lost"]["by_reason"]:
        lines.append("  lost by reason: " + ", ".join(f"{k} {v}" for k, v in s["lost"]["by_reason"].items()))
    lines += record_lines(s.get("records") or {}, s.get("run") or {})
    de = s["device_errors"]
    if de["errors"] or de["reconnects"] or de["warnings"]:
        lines.append("  device errors: " + (", ".join(f"{k} {v}" for k, v in de["errors"].items()) or "none")
                     + "; reconnects: " + (", ".join(f"{k} {v}" for k, v in de["reconnects"].items()) or "none")
                     + ("; warnings: " + ", ".join(f"{k} {v}" for k, v in de["warnings"].items()) if de["warnings"] else ""))
    head = f"{'':24}{'fixes':>6} {'position M':>11} {'MS':>7} {'azimuth M':>10} {'MS':>6}   (geodetic; eq. 13-15)"
    for group, title in (("per_fix", "each fix as solved"), ("corrected", "each fix, bias removed")):
        if group not in s:
            continue
        lines += ["", f"{title}:", head]
        rows = [("overall", s[group]["overall"])] + [(f"turntable {k} deg", v) for k, v in s[group]["positions"].items()]
        for name, r in rows:
            p, a = r["geodetic_position_m"], r["geodetic_azimuth_arcsec"]
            lines.append(f"  {name:22}{r['fixes']:>6} {p['mean']:>9.1f} m {p['ms']:>5.1f} m "
                         f"{a['mean']:>8.2f}\" {a['ms']:>5.2f}\"")
    c = s.get("combined")
    if c:
        e = c["errors"]
        lines += ["", "combined estimate (positions averaged so that the inclinometer bias cancels):"]
        g = c["geodetic"]
        lines.append(f"  geodetic lat {g['lat_deg']:.7f} deg  lon {g['lon_deg']:.7f} deg  azimuth of X_B at "
                     f"turntable 0 {g['azimuth0_deg']:.6f} deg  ({c['fixes_used']} fixes)")
        sg, sa = c["geodetic"].get("sigma"), c["astronomic"].get("sigma")
        if sg:
            lines.append(f"  1-sigma geodetic: lat {sg['lat_m']:.1f} m ({sg['lat_arcsec']:.2f}\"), lon {sg['lon_m']:.1f} m "
                         f"({sg['lon_arcsec']:.2f}\"), azimuth {sg['azimuth_arcsec']:.2f}\"; astronomic: lat "
                         f"{sa['lat_m']:.1f} m, lon {sa['lon_m']:.1f} m, azimuth {sa['azimuth_arcsec']:.2f}\"")
            u = c["uncertainty"]
            lines.append(f"  (fixes' scatter, Birge ratio {u['birge_ratio']:.2f}; calibration from the "
                         f"{u['systematics']['calibration_arcsec']['source']}; docs/field.md)")
            rc = u.get("residual_check")
            if rc:
                lines.append(f"  positions' residuals against the stated errors: chi2 {rc['chi2']:.2f} for {rc['dof']} dof, "
                             f"p = {rc['p_value']:.3f}" + ("  (they disagree beyond them: the sigma may be too small)"
                                                           if rc["p_value"] < 0.05 else ""))
            for p in c["positions"]:
                ps = p.get("sigma")
                if ps:
                    lines.append(f"    turntable {p['angle_deg']:g} deg: {p['n']} fixes, 1-sigma of the mean lat "
                                 f"{ps['lat_arcsec']:.2f}\" lon {ps['lon_arcsec']:.2f}\" azimuth {ps['azimuth_arcsec']:.2f}\" "
                                 "(plus the inclinometer bias it holds)")
        d = c.get("deflection_measured")
        if d:
            lines.append(f"  deflection of the vertical measured at the site: xi {d['xi_arcsec']:+.2f}\" +- "
                         f"{d['sigma_xi_arcsec']:.2f}\", eta {d['eta_arcsec']:+.2f}\" +- {d['sigma_eta_arcsec']:.2f}\""
                         + (f"; minus the deflection data ({d['model_arcsec'][0]:+.2f}\", {d['model_arcsec'][1]:+.2f}\"): "
                            f"{d['measured_minus_model_arcsec'][0]:+.2f}\", {d['measured_minus_model_arcsec'][1]:+.2f}\""
                            if "model_arcsec" in d else ""))
            left = d.get("budget_left_arcsec")
            if left:
                lines.append("    left in it of each source (1-sigma xi/eta): " + ", ".join(
                    f"{k.replace('_', ' ')} {v[0]:.2f}\"/{v[1]:.2f}\"" for k, v in left.items() if k != "deflection_data")
                    + "; the deflection data are not in it")
        if "geodetic_position_m" in e:
            lines.append(f"  position error {e['geodetic_position_m']:.1f} m "
                         f"(astronomic {e['astronomic_position_m']:.1f} m)")
        if "geodetic_azimuth0_arcsec" in e:
            lines.append(f"  azimuth error  {e['geodetic_azimuth0_arcsec']:.2f}\" (astronomic "
                         f"{e['astronomic_azimuth0_arcsec']:.2f}\")")
        if c["bias_arcsec"] is not None:
            b = c["bias_arcsec"]
            true = c.get("true_residual_bias_arcsec")
            lines.append(f"  inclinometer bias estimate (rho, tau) ({b[0]:+.2f}\", {b[1]:+.2f}\")"
                         + (f"; the twin's true residual bias ({true[0]:+.2f}\", {true[1]:+.2f}\")" if true else ""))
        else:
            lines.append("  inclinometer bias: not estimable from one turntable position (it stays in the result)")
    run = s.get("run")
    if run:
        lat = run.get("lateness", {})
        nan = float("nan")
        lines += ["", f"run: {run.get('elapsed_s', nan):.1f} s, trigger lateness p50 {lat.get('p50_ms', nan):.2f} ms"
                      f" p99 {lat.get('p99_ms', float('nan')):.2f} ms max {lat.get('max_ms', float('nan')):.2f} ms"
                      + (f"; stopped: {run['stopped']}" if run.get("stopped") else "")]
    if s.get("figures_not_drawn"):
        lines.append(f"figures: {s['figures_not_drawn']}")
    p = PAPER_FIELD["run 2"]
    lines.append(f"paper (section 5, run 2): position M {p['position_m'][0]} m (MS {p['position_m'][1]} m), "
                 f"azimuth M {p['azimuth_arcsec'][0]}\" (MS {p['azimuth_arcsec'][1]}\")")
    return "\n".join(lines)


def _some(items: list, n: int = 5) -> str:
    return ", ".join(str(x) for x in items[:n]) + (f" ... ({len(items)} in all)" if len(items) > n else "")


def record_lines(book: dict, run: dict) -> list[str]:
    """The table's lines on what the records hold and what the run could not take or write."""
    out = []
    nr = run.get("not_recorded") or {}
    if nr:
        out.append("  taken but not recorded: " + ", ".join(f"{k} {v}" for k, v in nr.items())
                   + f" (samples {_some(run.get('not_recorded_samples') or [])})")
    for f in run.get("faults") or []:
        out.append(f"  FAULT: {f}")
    for note in run.get("notes") or []:
        out.append(f"  note: {note}")
    checks = (("lines_refused", "lines that cannot be used"),
              ("fix_records_without_line", "fix records whose line never reached disk (not scored): samples"),
              ("fix_records_repeated", "fix records repeated (the first is scored): samples"),
              ("fix_records_unreadable", "fix records that cannot be read"),
              ("lines_without_fix_record", "recorded samples without a fix record ('hil field replay' solves "
                                           "them): samples"),
              ("frames_missing", "frame files missing"), ("frames_not_in_any_line", "frame files no line names"))
    for key, what in checks:
        if book.get(key):
            sep = " " if what.endswith("samples") else ": "
            out.append(f"  {what}{sep}{_some(book[key], 3 if key in ('lines_refused', 'fix_records_unreadable') else 5)}")
    rec = book.get("recording")
    if rec and rec.get("files"):
        files = rec["files"]
        torn = [f"{f['file']} torn after {f['readable_bytes']} of {f['bytes']} bytes" for f in files if f["torn_bytes"]]
        open_ = [f["file"] for f in files if not f["complete"] and not f["torn_bytes"]]
        state = "; ".join(torn + [f"{x} without its footer (not closed)" for x in open_]) or "closed normally"
        if "error" in rec:
            out.append(f"  recording: cannot be read ({rec['error']})")
        else:
            out.append(f"  recording ({', '.join(f['file'] for f in files)}): holds {rec['samples']} of "
                       f"{book.get('lines')} recorded samples; {state}"
                       + (f"; missing samples {_some(rec['samples_missing'])}" if rec.get("samples_missing") else ""))
    return out


#: How far from the median (in robust sigmas, 1.4826 MAD) an error may lie and still set the
#: axis of the session figures; beyond it a point is drawn as a marker at the axis edge. Five
#: robust sigmas hold all but 6e-7 of a normal scatter, so only real outliers are clipped.
ROBUST_K = 5.0


def robust_limits(values, keep=()) -> tuple[float, float]:
    """Axis limits (lo, hi) of ``values`` that one outlier cannot stretch: the data range cut to
    median +- :data:`ROBUST_K` x 1.4826 MAD, widened to hold ``keep`` (0, the
    combined estimate), padded by 8 %."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    keep = [float(k) for k in keep if k is not None and np.isfinite(k)]
    if v.size:
        med = float(np.median(v))
        s = 1.4826 * float(np.median(np.abs(v - med)))
        lo, hi = float(v.min()), float(v.max())
        if s > 0:
            lo, hi = max(lo, med - ROBUST_K * s), min(hi, med + ROBUST_K * s)
    else:
        lo = hi = 0.0
    lo, hi = min([lo] + keep), max([hi] + keep)
    pad = 0.08 * (hi - lo) or max(abs(hi), 1.0) * 0.1
    return lo - pad, hi + pad


def position_means(values, keys) -> dict:
    """Each turntable position's mean of ``values`` and its number of finite values:
    {key: (mean, n)}."""
    v = np.asarray(values, float)
    out = {}
    for key in dict.fromkeys(np.asarray(keys).tolist()):
        x = v[(np.asarray(keys) == key) & np.isfinite(v)]
        out[key] = (float(x.mean()) if x.size else float("nan"), int(x.size))
    return out


def signed_error_figure(sample, keys, panels, title: str):
    """A figure of signed per-fix errors over a session: one row per panel, the errors against
    the sample number coloured by turntable position (``keys``), each position's mean
    (:func:`position_means`) drawn over its samples with a band of plus and minus the 1-sigma
    the panel states for that mean (``sigma``: {key: sigma}, the summary's), an optional dashed line (e.g. the
    combined estimate), zero marked, and a histogram of the errors beside the series. The axis is
    :func:`robust_limits`'s: points beyond it are drawn as triangles on the axis edge and counted
    in the legend, which sits outside the data. ``panels``: list of dicts with ``values``,
    ``ylabel`` (with its unit), ``unit``, ``title`` and optional ``line`` = (value, label) and
    ``sigma`` (no band for a position it does not hold).
    Returns the matplotlib Figure (not saved)."""
    from matplotlib.figure import Figure

    sample, keys = np.asarray(sample), np.asarray(keys)
    fig = Figure(figsize=(11, 3.1 * len(panels) + 0.9))
    grid = fig.add_gridspec(len(panels), 2, width_ratios=(5, 1), wspace=0.04)
    colours = {k: f"C{i % 10}" for i, k in enumerate(dict.fromkeys(keys.tolist()))}
    for row, p in enumerate(panels):
        ax = fig.add_subplot(grid[row, 0])
        hax = fig.add_subplot(grid[row, 1], sharey=ax)
        y = np.asarray(p["values"], float)
        means = position_means(y, keys)
        line = p.get("line")
        lo, hi = robust_limits(y, [0.0] + ([line[0]] if line else []))  # a mean pulled by an outlier may leave it
        for key, colour in colours.items():
            m = (keys == key) & np.isfinite(y)
            inside = m & (y >= lo) & (y <= hi)
            ax.plot(sample[inside], y[inside], ".", ms=3, color=colour, label=f"turntable {key:g} deg")
            mean, n = means[key]
            sig = (p.get("sigma") or {}).get(key, math.nan)
            if n:
                xs = (sample[m].min(), sample[m].max())
                ax.plot(xs, (mean, mean), "-", color=colour, lw=2.2)
                if np.isfinite(sig):
                    ax.fill_between(xs, mean - sig, mean + sig, color=colour, alpha=0.25, lw=0)
                band = f" ± {sig:.2f}" if np.isfinite(sig) else ""
                ax.plot([], [], "-", color=colour, lw=2.2, label=f"  mean {mean:+.2f}{band} {p['unit']} (n={n})")
        low, high = np.isfinite(y) & (y < lo), np.isfinite(y) & (y > hi)
        edge = 0.015 * (hi - lo)
        ax.plot(sample[low], np.full(int(low.sum()), lo + edge), "v", color="crimson", ms=6)
        ax.plot(sample[high], np.full(int(high.sum()), hi - edge), "^", color="crimson", ms=6)
        if low.any() or high.any():
            ax.plot([], [], "^", color="crimson", ms=6,
                    label=f"{int(low.sum() + high.sum())} beyond the axis (drawn at its edge)")
        ax.axhline(0.0, color="0.3", lw=0.8)
        if line:
            ax.axhline(line[0], color="k", lw=1.2, ls="--", label=line[1])
        ax.set_ylim(lo, hi)
        ax.set_ylabel(p["ylabel"])
        ax.set_title(p["title"], fontsize=10, loc="left")
        ax.grid(alpha=0.3)
        ax.set_xlabel("sample number")
        finite = y[np.isfinite(y) & (y >= lo) & (y <= hi)]
        hax.hist(finite, bins=min(40, max(5, finite.size // 10)), range=(lo, hi), orientation="horizontal",
                 color="0.55")
        hax.set_xlabel("fixes per bin")
        hax.set_ylabel(p["ylabel"])
        hax.yaxis.set_label_position("right")
        hax.tick_params(labelleft=False)
        hax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.31, 1.0), borderaxespad=0.0, frameon=False)
    fig.suptitle(title, fontsize=11)
    fig.subplots_adjust(left=0.07, right=0.7, top=0.9, bottom=0.1, hspace=0.55)
    return fig


def session_figures(tab: FixTable, signed: dict, summary: dict) -> dict:
    """Figs. 9 and 10 of the paper for this session, signed: {file name: Figure}. ``signed``:
    :meth:`hil.score.Scorer.signed` of each fix as solved (``per_fix``) and of each fix with the
    inclinometer bias removed (``corrected``)."""
    from hil.plan import position_key

    keys = np.array([position_key(p) for p in tab.position])
    against = summary["scored_against"]
    ref = "the twin's truth" if against == "truth" else "the surveyed reference"
    sigma = "band: each position's mean ± its 1-sigma as summary.json states it (combined.positions[].sigma)"
    comb = (summary.get("combined") or {}).get("signed") or {}
    stated = {position_key(q["angle_deg"]): q["sigma"] for q in (summary.get("combined") or {}).get("positions", [])
              if q.get("sigma")}

    def sigmas(name):
        return {k: v[name] for k, v in stated.items()}
    az_line = (summary.get("combined") or {}).get("errors", {}).get("geodetic_azimuth0_signed_arcsec")

    def with_line(key, unit):
        v = comb.get(key)
        return None if v is None else (v, f"combined estimate {v:+.2f} {unit}")

    pos = [{"values": signed["per_fix"][k], "unit": "m", "ylabel": f"{name} error (m)",
            "title": f"{name} error of each fix as solved (geodetic, solved minus {ref})",
            "line": with_line(k, "m"), "sigma": sigmas(sig)}
           for k, name, sig in (("north_m", "north", "lat_m"), ("east_m", "east", "lon_m"))]
    az = [{"values": signed["per_fix"]["azimuth_arcsec"], "unit": "arcsec", "ylabel": "azimuth error (arcsec)",
           "title": f"azimuth error of each fix as solved (geodetic, solved minus {ref})",
           "sigma": sigmas("azimuth_arcsec")},
          {"values": signed["corrected"]["azimuth_arcsec"], "unit": "arcsec", "ylabel": "azimuth error (arcsec)",
           "title": "the same with the inclinometer bias removed", "sigma": sigmas("azimuth_arcsec"),
           "line": None if az_line is None else (az_line, f"combined estimate (X_B at turntable 0) {az_line:+.2f}\"")}]
    return {FIG9: signed_error_figure(tab.sample, keys, pos,
                                      f"Field session: signed position error (eq. 13 by component) against {ref}\n{sigma}"),
            FIG10: signed_error_figure(tab.sample, keys, az,
                                       f"Field session: signed azimuth error (eq. 14 with its sign) against {ref}\n{sigma}")}


def plot_figures(tab: FixTable, signed: dict, summary: dict, dest) -> list[Path]:
    """Write :func:`session_figures` as PNGs into ``dest``; their paths."""
    paths = []
    for name, fig in session_figures(tab, signed, summary).items():
        path = Path(dest) / name
        fig.savefig(path, dpi=110)
        paths.append(path)
    return paths


#: summary.json's ``figures_not_drawn`` when a run was asked for no figures (``--no-figures``).
FIGURES_NOT_DRAWN = "not asked for (--no-figures); 'hil field report' draws them"


def write_summary(session_folder, fixes_path=None, dest=None, figures: bool = True) -> dict:
    """Build the summary of a session and write summary.json, summary.txt and the figures into
    ``dest`` (default: the session folder). Returns the summary. SummaryNotWritten (a
    WriteError, with the summary) when a file cannot be written: disk full, read-only; the
    figures are left out first, and no half-written file stays. ``figures=False``: no figures
    are drawn (summary.json says so in ``figures_not_drawn``); the numbers are the same."""
    summary, tab, errs = summarize(session_folder, fixes_path)
    dest = Path(dest) if dest is not None else Path(session_folder)
    summary["figures"] = []
    if not figures:
        summary["figures_not_drawn"] = FIGURES_NOT_DRAWN
    figure_error = None
    try:
        if len(tab) and figures:
            summary["figures"] = [str(p) for p in plot_figures(tab, errs["signed"], summary, dest)]
    except OSError as exc:
        for name in (FIG9, FIG10):
            try:
                (dest / name).unlink(missing_ok=True)  # no half figure
            except OSError:
                pass
        figure_error = exc
        summary["figures_not_written"] = f"{exc.strerror or exc}"
    try:
        write_json_atomic(dest / SUMMARY_JSON, summary)
        write_atomic(dest / SUMMARY_TXT, (format_table(summary) + "\n").encode("utf-8"), "could not write the summary")
    except WriteError as exc:
        raise SummaryNotWritten(exc.what, exc.path, OSError(exc.errno, exc.strerror), summary) from None
    if figure_error is not None:
        raise SummaryNotWritten("could not write the figures (summary.json and summary.txt are written)",
                                dest / FIG9, figure_error, summary)
    return summary


# ------------------------------------------------------------------------- live statistics
class RunningStats:
    """Live figures of a running session: the current fix, running eq. 15 of per-fix errors,
    the combined estimate (recomputed every ``combine_every`` fixes) and the status of every
    device. The errors are the summary's (:class:`hil.score.Scorer`, ``scorer``; default: the
    surveyed reference of ``site`` and ``reference``): against the twin's truth on a twin
    session, and ``label`` says which."""

    def __init__(self, site: dict | None, reference: dict | None, devices: list[str] | None = None,
                 combine_every: int = 10, scorer: Scorer | None = None):
        self.site, self.reference = site, reference
        self.scorer = scorer or Scorer.for_run(site, reference)
        self.label = self.scorer.label
        self.combine_every = combine_every
        self.done = 0
        self.solved = 0
        self.last_line: dict | None = None
        self.last_fix = None
        self.pos: list[float] = []
        self.az: list[float] = []
        self._astro: list[tuple] = []
        self._responses = None  # field.uncertainty.LiveResponses: the stars pooled as the fixes come
        self.live_refresh = None  # its refresh fraction (None: field.uncertainty.LIVE_REFRESH)
        self.combined: dict | None = None
        self.device_errors: Counter = Counter()
        self.device_last_error: dict[str, str] = {}
        self.reconnects: Counter = Counter()
        self.devices = list(devices or [])
        self.lateness: list[float] = []
        self.systematics = None  # field.uncertainty.Systematics: the combined estimate then has a sigma

    def update(self, line: dict, fix) -> dict:
        """Take one sample; returns its errors {position_m, azimuth_arcsec} (:meth:`Scorer.one`)."""
        self.done += 1
        self.last_line, self.last_fix = line, fix
        self.lateness.append(float(line.get("lateness_ms") or 0.0))
        for e in line.get("errors", []):
            dev = e.split(":", 1)[0].replace("camera ", "").strip()
            if "reconnect" in e:
                self.reconnects[dev] += 1
            elif "warning" not in e:
                self.device_errors[dev] += 1
                self.device_last_error[dev] = e
        row = self.scorer.one(fix.geodetic if fix.ok else None, line)
        if fix.ok:
            self.solved += 1
            tt = line.get("turntable_deg")
            tt = float(line.get("plan_turntable_deg") or 0.0) if tt is None else float(tt)
            self.pos.append(row["position_m"])
            self.az.append(row["azimuth_arcsec"])
            self._astro.append((fix.lat_deg, fix.lon_deg, fix.azimuth_deg, float(line.get("plan_turntable_deg") or 0.0), tt))
            self._live_responses().add(self._astro[-1][3], fix.stars)
            if self.solved % self.combine_every == 0:
                self._combine()
                sig = (self.combined or {}).get("sigma")
                if sig:
                    row = {**row, "combined_sigma": {k: sig[k] for k in ("lat_m", "lon_m", "azimuth_arcsec")}}
                if (self.combined or {}).get("deflection"):
                    row = {**row, "combined_deflection": self.combined["deflection"]}
        return row

    def _combine(self) -> None:
        from field.plans import combine

        a = np.array(self._astro, float)
        dov = (self.site or {}).get("dov_arcsec") or (0.0, 0.0)
        comb = combine(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], dov_arcsec=dov)
        if self.systematics is not None:
            live = self._live_responses()
            comb.attach_sigma(self.systematics, float((self.site or {}).get("height_m") or 0.0),
                              respond=lambda key: live.respond(self.systematics, key))
        err = self.scorer.combined(comb)
        self.combined = {"position_m": err.get("geodetic_position_m", float("nan")),
                         "azimuth_arcsec": err.get("geodetic_azimuth0_arcsec", float("nan")),
                         "bias_arcsec": comb.bias_arcsec,
                         "positions": len(comb.positions), "sigma": comb.geodetic_sigma,
                         "deflection": _live_deflection(comb, self.site)}

    def _live_responses(self):
        if self._responses is None:
            from field.uncertainty import LIVE_REFRESH, LiveResponses

            self._responses = LiveResponses(LIVE_REFRESH if self.live_refresh is None else self.live_refresh)
        return self._responses

    def finish(self) -> None:
        """The end of the run: the combined estimate once more from every solved fix, each
        position's response from all its stars (exact, as the summary computes it)."""
        if self.solved:
            self._live_responses().exact()
            self._combine()

    def running(self) -> dict:
        """Eq. 15 (M, MS) of the per-fix errors so far."""
        pm, pms = mean_and_ms(self.pos)
        am, ams = mean_and_ms(self.az)
        return {"position_m": (pm, pms), "azimuth_arcsec": (am, ams)}

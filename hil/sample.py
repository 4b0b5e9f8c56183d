"""One line of a session's samples.jsonl, typed (docs/formats.md, "A sample line").

:class:`SampleLine` is the one schema of a sample line: every acquisition path (hil capture,
the field runner, the calibration capture) writes these names, every reader (the re-solver,
the scoring, the calibration) reads them through this class. One name per field:
``tilt_n`` readings averaged into ``tilt_deg``, ``tilt_sigma_deg`` the standard error of that
mean. Lines written before that spelling carry ``tilt_reads`` and ``tilt_std_deg`` (the
readings' scatter); they are read as ``tilt_n = tilt_reads`` and
``tilt_sigma_deg = tilt_std_deg / sqrt(tilt_reads)`` (:data:`LEGACY_NAMES`), never written.

:meth:`SampleLine.from_json` parses one line; a problem goes into the line's ``errors`` naming
the file, line and field, and a line that cannot be used at all gets its ``refused`` reason.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

#: Key names of the sample line that only old files carry: old name -> the name it is read as.
#: ``tilt_std_deg`` was the readings' standard deviation; it is read as the standard error
#: ``tilt_std_deg / sqrt(tilt_reads)`` into ``tilt_sigma_deg``.
LEGACY_NAMES = {"tilt_reads": "tilt_n", "tilt_std_deg": "tilt_sigma_deg"}

#: How far (s) a camera's own mid-exposure time stamp (``frame_utc``) may be from the sample's
#: ``utc`` beyond half the longest exposure of the sample: cameras are triggered together, so
#: their mid-exposure instants differ by half their exposures' difference. Further off is
#: another sample's frame or a camera clock that is wrong (0.1 s of time is 1.5" of Earth
#: rotation, more than the solver's error budget allows).
FRAME_UTC_SLACK_S = 0.1


@dataclass
class SampleLine:
    """One line of samples.jsonl (docs/formats.md). Angles in degrees, UTC as ISO 8601 text.

    errors: what is wrong with the line (``FILE:LINE: field 'F': ...``) and the device errors the
    line itself records. refused: why the line cannot be used at all ("" when it can: not UTF-8,
    not JSON, no sample number or UTC, a duplicate sample number). frame_problems: camera -> why
    its frame is not used (a path that leaves the folder, a time stamp that disagrees with
    ``utc``). tilt_n: readings averaged into ``tilt_deg`` (None without a reading);
    tilt_sigma_deg: the standard error of that mean (deg, rho and tau; None for one reading);
    plan_turntable_deg: the angle the plan commanded (deg); calibration_flags: why the
    calibration fit sets the sample aside; lateness_ms: how late the trigger came. raw: the
    line as read (unknown keys are kept and written back by :meth:`to_json`); truth: the
    twin's, for the scoring only (solvers never read it)."""

    sample: int
    utc: str | None
    tilt_deg: tuple[float, float] | None
    met: dict | None
    turntable_deg: float | None
    frames: dict[str, str | None]
    errors: list[str] = field(default_factory=list)
    line: int = 0
    raw: dict = field(default_factory=dict, repr=False)
    truth: dict | None = field(default=None, repr=False)
    refused: str = ""
    frame_problems: dict[str, str] = field(default_factory=dict)
    tilt_n: int | None = None
    tilt_sigma_deg: tuple[float, float] | None = None
    plan_turntable_deg: float | None = None
    calibration_flags: list[str] = field(default_factory=list)
    lateness_ms: float | None = None

    @classmethod
    def from_json(cls, text: str, lineno: int, path) -> "SampleLine":
        """Parse one line of ``path`` (its number ``lineno``): see the module docstring."""
        return _sample_from_line(text, lineno, Path(path))

    def to_json(self) -> dict:
        out = dict(self.raw)
        if any(k in out for k in LEGACY_NAMES):  # written back in the one spelling
            for k in LEGACY_NAMES:
                out.pop(k, None)
            out["tilt_n"] = self.tilt_n
            out["tilt_sigma_deg"] = None if self.tilt_sigma_deg is None else list(self.tilt_sigma_deg)
        out.update(
            {
                "sample": self.sample,
                "utc": self.utc,
                "tilt_deg": None if self.tilt_deg is None else list(self.tilt_deg),
                "met": self.met,
                "turntable_deg": self.turntable_deg,
                "frames": self.frames,
            }
        )
        if self.errors:
            out["errors"] = list(self.errors)
        if self.truth is not None:
            out["truth"] = self.truth
        return out


def _refused(where: str, lineno: int, msg: str) -> SampleLine:
    return SampleLine(-1, None, None, None, None, {}, [f"{where}: {msg}"], lineno, refused=f"{where}: {msg}")


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


#: The met fields of a line: (key, unit, lowest, highest). A pressure of 0 is no atmosphere.
MET_FIELDS = (("temperature_c", "deg C", -100.0, 80.0), ("pressure_hpa", "hPa", 0.0, 1200.0),
              ("humidity_pct", "%", 0.0, 100.0))


def path_problem(rel) -> str:
    """Why ``rel`` cannot name a file of a session folder ("" when it can): it must be a
    non-empty relative path with '/' separators and no '..'."""
    if not isinstance(rel, str):
        return f"expected a path relative to the session folder, got {rel!r}"
    if not rel.strip() or "\x00" in rel:
        return f"expected a path relative to the session folder, got {rel!r}"
    if rel.startswith(("/", "\\")) or (len(rel) > 1 and rel[1] == ":"):
        return f"{rel!r} is an absolute path; paths in a session are relative to its folder"
    if "\\" in rel or ".." in PurePosixPath(rel).parts:
        return f"{rel!r} leaves the session folder ('..' or '\\'); paths in a session stay inside it"
    return ""


def _utc_seconds(text: str) -> float:
    """An ISO 8601 UTC string as seconds (two-part JD x 86400, for differences); ValueError."""
    from hil.timescale import parse_utc

    jd1, jd2 = parse_utc(text)
    return (jd1 - 2451545.0) * 86400.0 + jd2 * 86400.0


def frame_time_problems(utc, frame_utc, exposure_s=None) -> dict[str, str]:
    """Cameras whose own mid-exposure time stamp (``frame_utc``: camera -> ISO UTC) cannot be
    read or lies further from the sample's ``utc`` than half the sample's longest exposure
    (``exposure_s``: camera -> s) plus :data:`FRAME_UTC_SLACK_S`; camera -> why."""
    if not isinstance(frame_utc, dict) or not isinstance(utc, str):
        return {}
    try:
        t0 = _utc_seconds(utc)
    except ValueError:
        return {}
    exps = [e for e in (exposure_s.values() if isinstance(exposure_s, dict) else ()) if _finite(e) and e > 0]
    tol = FRAME_UTC_SLACK_S + 0.5 * max(exps, default=0.0)
    out = {}
    for cam, t in frame_utc.items():
        if t is None:
            continue
        try:
            if not isinstance(t, str):
                raise ValueError(f"expected an ISO 8601 UTC string, got {t!r}")
            dt = _utc_seconds(t) - t0
        except ValueError as exc:
            out[str(cam)] = f"field 'frame_utc.{cam}': {exc}; the frame is not used"
            continue
        if abs(dt) > tol:
            out[str(cam)] = (f"field 'frame_utc.{cam}': the frame was stamped {t}, {dt:+.3f} s from the sample's utc "
                             f"{utc} (more than {tol:.3f} s): another sample's frame or a wrong clock; not used")
    return out


def _sample_from_line(text: str, lineno: int, path: Path) -> SampleLine:
    """Parse one line; problems go to ``errors`` with the file, line and field."""
    where = f"{path}:{lineno}"
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        return _refused(where, lineno, f"not valid JSON ({exc.msg} at column {exc.colno})")
    except RecursionError:
        return _refused(where, lineno, "not valid JSON (nested too deeply)")
    if not isinstance(raw, dict):
        return _refused(where, lineno, "a line must be a JSON object")
    listed = raw.get("errors") or []
    errors = [str(e) for e in listed] if isinstance(listed, list) else []
    refused: list[str] = []

    def bad(fieldname: str, msg: str, fatal: bool = False):
        text = f"{where}: field '{fieldname}': {msg}"
        errors.append(text)
        if fatal:
            refused.append(text)

    if not isinstance(listed, list):
        bad("errors", f"expected a list of messages, got {listed!r}")
    n = raw.get("sample")
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        bad("sample", f"expected an integer >= 0, got {n!r}", fatal=True)
        n = -1
    utc = raw.get("utc")
    if not isinstance(utc, str):
        bad("utc", f"expected an ISO 8601 UTC string, got {utc!r}", fatal=True)
        utc = None
    else:
        try:
            _utc_seconds(utc)
        except ValueError as exc:
            bad("utc", str(exc), fatal=True)
            utc = None
    tilt = raw.get("tilt_deg")
    if tilt is not None:
        if not isinstance(tilt, list) or len(tilt) != 2 or not all(_finite(x) and abs(x) <= 90.0 for x in tilt):
            bad("tilt_deg", f"expected two finite numbers in [-90, 90] (deg), got {tilt!r}")
            tilt = None
        else:
            tilt = (float(tilt[0]), float(tilt[1]))
    met = raw.get("met")
    if met is not None:
        if not isinstance(met, dict):
            bad("met", f"expected an object, got {met!r}")
            met = None
        else:
            for key, unit, lo, hi in MET_FIELDS:
                v = met.get(key)
                if not (_finite(v) and lo <= v <= hi):
                    bad(f"met.{key}", f"expected a number in [{lo:g}, {hi:g}] ({unit}), got {v!r}")
                    met = None
                    break
    tilt_n, tilt_sigma = _tilt_stats(raw, tilt is not None, bad)
    plan_tt = raw.get("plan_turntable_deg")
    if plan_tt is not None and not _finite(plan_tt):
        bad("plan_turntable_deg", f"expected a number (deg), got {plan_tt!r}")
        plan_tt = None
    flags = raw.get("calibration_flags") or []
    if not isinstance(flags, list):
        bad("calibration_flags", f"expected a list of text, got {flags!r}")
        flags = []
    late = raw.get("lateness_ms")
    late = float(late) if _finite(late) else None
    tt = raw.get("turntable_deg")
    if tt is not None and not _finite(tt):
        bad("turntable_deg", f"expected a number (deg), got {tt!r}")
        tt = None
    frames = raw.get("frames") or {}
    problems: dict[str, str] = {}
    if not isinstance(frames, dict):
        bad("frames", f"expected an object camera -> path, got {frames!r}")
        frames = {}
    else:
        frames = dict(frames)
        for cam, rel in frames.items():
            if rel is None:
                continue
            problem = path_problem(rel)
            if problem:
                bad(f"frames.{cam}", problem)
                problems[str(cam)] = f"{where}: field 'frames.{cam}': {problem}"
                frames[cam] = None
    for cam, msg in frame_time_problems(utc, raw.get("frame_utc"), raw.get("exposure_s")).items():
        errors.append(f"{where}: {msg}")
        problems.setdefault(cam, f"{where}: {msg}")
    truth = raw.pop("truth", None)
    return SampleLine(n, utc, tilt, met, None if tt is None else float(tt), frames, errors, lineno, raw, truth,
                      "; ".join(refused), problems, tilt_n, tilt_sigma,
                      None if plan_tt is None else float(plan_tt), [str(f) for f in flags], late)


def _tilt_stats(raw: dict, has_tilt: bool, bad) -> tuple[int | None, tuple[float, float] | None]:
    """(tilt_n, tilt_sigma_deg) of a line, from the one spelling or the old one (LEGACY_NAMES)."""
    legacy = "tilt_reads" in raw
    key = "tilt_reads" if legacy else "tilt_n"
    n = raw.get(key)
    if n is not None and not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
        bad(key, f"expected an integer >= 1 (readings), got {n!r}")
        n = None
    if n is None and has_tilt and not legacy and "tilt_n" not in raw:
        n = 1  # a line without the count: a single reading
    skey = "tilt_std_deg" if legacy else "tilt_sigma_deg"
    sig = raw.get(skey)
    if sig is not None:
        if not isinstance(sig, list) or len(sig) != 2 or not all(_finite(x) and x >= 0 for x in sig):
            bad(skey, f"expected two numbers >= 0 (deg), got {sig!r}")
            sig = None
        else:
            scale = 1.0 / math.sqrt(n) if legacy and n else 1.0
            sig = (float(sig[0]) * scale, float(sig[1]) * scale)
    return n, sig

"""Capture plans for a star-field calibration: turntable positions, frames, dwell, weather limits.

A plan is a TOML file that :mod:`calibration.capture` reads. It is the one plan format of
:mod:`hil.plan` (read by :func:`hil.plan.read_plan`, which also checks this module's sections),
with a ``[calibration]`` table that ``hil capture`` and ``hil field run`` ignore, so one file runs
under every command::

    name = "calibration, 8 positions"

    [calibration]
    frames_per_position = 5     # frames (samples) at each position (a [[position]] may override)
    dwell_s = 2.0               # wait after a move before the first frame (settling), s
    period_s = 1.0              # time between frames at one position, s
    tilt_reads = 10             # inclinometer readings averaged into each sample's tilt

    [calibration.weather]       # a sample outside these is flagged and not used by the fit
    temperature_c = [-40.0, 45.0]
    pressure_hpa = [500.0, 1100.0]
    humidity_pct = [0.0, 95.0]

    [[position]]
    turntable_deg = 0.0
    [[position]]
    turntable_deg = 180.0
    ...

What a good plan is (:func:`plan_warnings`), and why (calibration.fit, step 6): the turntable
axis, which defines the body frame's Z and so separates the inclinometer bias from the mounts,
is seen only when the head turns, so at least **two** positions are needed and **four or
more spread over 360 deg** make it well conditioned; each position followed by its **reversal**
(180 deg away) cancels the plumb-line and encoder errors of first order pairwise; every position
sees other stars, which fills each camera's field. :func:`make_plan` orders ``n`` equally
spaced angles as 0, 180, 360/n, 180 + 360/n, ...

What the turntable cannot do (:func:`check_plan`, :class:`PlanError`): an angle outside the
table's travel (the device file's ``[turntable] range_deg = [lo, hi]``, when it has one), a
dwell shorter than its settling time (``settle_s``), a non-finite or out-of-range number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from hil.device import Device
from hil.errors import InputError
from hil.plan import PlanStep, read_plan
from hil.tomlcheck import Field


class PlanError(InputError):
    """A calibration plan with a wrong key, type or range, or one the turntable cannot do."""


@dataclass(frozen=True)
class WeatherLimits:
    """Ranges (inclusive) of temperature (C), pressure (hPa) and humidity (%) a sample may have."""

    temperature_c: tuple[float, float] = (-40.0, 45.0)
    pressure_hpa: tuple[float, float] = (500.0, 1100.0)
    humidity_pct: tuple[float, float] = (0.0, 95.0)

    def __post_init__(self):
        for name in ("temperature_c", "pressure_hpa", "humidity_pct"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise PlanError(f"weather limit {name} must be [low, high] with low <= high, got {[lo, hi]}",
                                field=f"calibration.weather.{name}")

    def violations(self, met: dict | None) -> list[str]:
        """What in a samples.jsonl ``met`` object lies outside the limits (empty: all fine)."""
        if not met:
            return ["no weather reading"]
        out = []
        for name, unit in (("temperature_c", "C"), ("pressure_hpa", "hPa"), ("humidity_pct", "%")):
            lo, hi = getattr(self, name)
            v = met.get(name)
            if v is None or not (lo <= float(v) <= hi):
                out.append(f"{name} {v} outside the plan's [{lo:g}, {hi:g}] {unit}")
        return out

    def to_dict(self) -> dict:
        return {k: [float(getattr(self, k)[0]), float(getattr(self, k)[1])]
                for k in ("temperature_c", "pressure_hpa", "humidity_pct")}


@dataclass(frozen=True)
class CalibrationPlan:
    """Turntable positions (deg, in capture order) with their frame counts, and the timing.

    frames: frames per position (same length as positions); dwell_s: settling wait after each
    move (s); period_s: time between frames (s); tilt_reads: inclinometer readings averaged per
    sample; weather: :class:`WeatherLimits`.
    """

    positions: tuple[float, ...]
    frames: tuple[int, ...]
    dwell_s: float = 2.0
    period_s: float = 1.0
    tilt_reads: int = 10
    weather: WeatherLimits = field(default_factory=WeatherLimits)
    name: str = ""
    description: str = ""

    def __post_init__(self):
        if not self.positions:
            raise PlanError("a plan needs at least one [[position]]", field="position")
        if len(self.frames) != len(self.positions):
            raise PlanError(f"{len(self.frames)} frame counts for {len(self.positions)} positions", field="position")
        for k, (a, n) in enumerate(zip(self.positions, self.frames)):
            if not (isinstance(a, (int, float)) and math.isfinite(a) and abs(a) <= 3600.0):
                raise PlanError(f"turntable_deg must be a finite number in [-3600, 3600] deg, got {a!r}",
                                field=f"position[{k}].turntable_deg")
            if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
                raise PlanError(f"samples must be an integer >= 1, got {n!r}", field=f"position[{k}].samples")
        for name, lo in (("dwell_s", 0.0), ("period_s", 0.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= lo):
                raise PlanError(f"{name} must be a number >= {lo:g} s, got {v!r}", field=f"calibration.{name}")
        if not (isinstance(self.tilt_reads, int) and 1 <= self.tilt_reads <= 1000):
            raise PlanError(f"tilt_reads must be an integer in [1, 1000], got {self.tilt_reads!r}",
                            field="calibration.tilt_reads")

    @property
    def total_frames(self) -> int:
        return int(sum(self.frames))

    def steps(self) -> list[PlanStep]:
        """The plan as :class:`hil.plan.PlanStep` (turntable angle and sample count)."""
        return [PlanStep(float(a), int(n)) for a, n in zip(self.positions, self.frames)]

    def to_dict(self) -> dict:
        """The TOML document of this plan (module docstring)."""
        out: dict = {}
        if self.name:
            out["name"] = self.name
        if self.description:
            out["description"] = self.description
        out["calibration"] = {"frames_per_position": int(max(self.frames)), "dwell_s": float(self.dwell_s),
                              "period_s": float(self.period_s), "tilt_reads": int(self.tilt_reads),
                              "weather": self.weather.to_dict()}
        out["position"] = [{"turntable_deg": float(a), "samples": int(n)} for a, n in zip(self.positions, self.frames)]
        return out

    def save(self, path) -> Path:
        """Write the plan as TOML; :func:`load_plan` reads it back to the same plan."""
        path = Path(path)
        path.write_text(tomli_w.dumps(self.to_dict()), encoding="utf-8")
        return path

    def duration_s(self, max_speed_deg_s: float = 10.0, accel_deg_s2: float = 20.0) -> float:
        """Rough capture time (s): moves (trapezoidal profile, the shorter way), dwells, frames."""
        t, here = 0.0, 0.0
        for a, n in zip(self.positions, self.frames):
            d = abs((a - here + 180.0) % 360.0 - 180.0)
            t += _move_time(d, max_speed_deg_s, accel_deg_s2) + self.dwell_s + n * self.period_s
            here = a
        return t


def _move_time(d: float, vmax: float, acc: float) -> float:
    if d <= 0:
        return 0.0
    if d >= vmax * vmax / acc:
        return d / vmax + vmax / acc
    return 2.0 * math.sqrt(d / acc)


def reversal_order(n: int, start_deg: float = 0.0) -> list[float]:
    """``n`` equally spaced turntable angles (deg), each followed by its reversal: start,
    start + 180, start + 360/n, start + 180 + 360/n, ... For an odd n the partner is the angle
    nearest to 180 deg away (the order interleaves the two halves of the circle)."""
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
        raise PlanError(f"positions must be an integer >= 1, got {n!r}", field="positions")
    step = 360.0 / n
    half = (n + 1) // 2
    order: list[int] = []
    for k in range(half):
        order.append(k)
        if k + half < n:
            order.append(k + half)
    return [(start_deg + k * step) % 360.0 for k in order]


def make_plan(positions: int = 8, frames: int = 5, *, dwell_s: float = 2.0, period_s: float = 1.0,
              tilt_reads: int = 10, start_deg: float = 0.0, weather: WeatherLimits | None = None,
              name: str = "") -> CalibrationPlan:
    """A plan of ``positions`` equally spaced turntable angles in reversal order
    (:func:`reversal_order`), ``frames`` frames at each."""
    if not (isinstance(frames, int) and frames >= 1):
        raise PlanError(f"frames must be an integer >= 1, got {frames!r}", field="frames")
    angles = reversal_order(positions, start_deg)
    return CalibrationPlan(tuple(angles), tuple([frames] * len(angles)), dwell_s=dwell_s, period_s=period_s,
                           tilt_reads=tilt_reads, weather=weather or WeatherLimits(),
                           name=name or f"calibration, {positions} positions x {frames} frames",
                           description="equally spaced turntable positions, each followed by its reversal")


_CAL_SCHEMA = {"frames_per_position": Field("int", lo=1, hi=100000, unit="frames"),
               "dwell_s": Field("float", lo=0.0, hi=3600.0, unit="s"),
               "period_s": Field("float", lo=0.0, hi=3600.0, unit="s"),
               "tilt_reads": Field("int", lo=1, hi=1000, unit="readings"),
               "weather": Field("table")}
_WEATHER_SCHEMA = {"temperature_c": Field("floats", length=2, lo=-100.0, hi=100.0, unit="C"),
                   "pressure_hpa": Field("floats", length=2, lo=0.0, hi=1200.0, unit="hPa"),
                   "humidity_pct": Field("floats", length=2, lo=0.0, hi=100.0, unit="%")}


def load_plan(path) -> CalibrationPlan:
    """Read and check a calibration plan (module docstring, :func:`hil.plan.read_plan`); PlanError
    naming the file, line and field."""
    path = Path(path)
    plan = read_plan(path, PlanError, sections={"calibration": _CAL_SCHEMA, "calibration.weather": _WEATHER_SCHEMA})
    cal, w = plan.sections["calibration"], plan.sections["calibration.weather"]
    steps = plan.steps(default_samples=int(cal.get("frames_per_position", 1)))
    try:
        weather = WeatherLimits(**{k: tuple(v) for k, v in w.items()})
        return CalibrationPlan(tuple(s.turntable_deg for s in steps), tuple(s.samples for s in steps),
                               dwell_s=float(cal.get("dwell_s", 2.0)), period_s=float(cal.get("period_s", 1.0)),
                               tilt_reads=int(cal.get("tilt_reads", 10)), weather=weather,
                               name=plan.name or "", description=plan.description)
    except PlanError as exc:
        raise PlanError(exc.message, file=path, line=plan.line_of(exc.field), field=exc.field) from None


def check_plan(plan: CalibrationPlan, device: Device | None = None) -> None:
    """Raise PlanError if the turntable cannot do the plan: an angle outside the device file's
    ``[turntable] range_deg`` (travel limits, deg), or a dwell shorter than its ``settle_s``."""
    table = (device.tables.get("turntable", {}) if device is not None else {}) or {}
    rng = table.get("range_deg")
    if rng is not None:
        try:
            lo, hi = (float(x) for x in rng)
        except (TypeError, ValueError):
            raise PlanError(f"[turntable] range_deg must be [low, high] deg, got {rng!r}",
                            file=device.source or None, field="turntable.range_deg") from None
        bad = [(k, a) for k, a in enumerate(plan.positions) if not (lo <= a <= hi)]
        if bad:
            k, a = bad[0]
            raise PlanError(f"turntable_deg {a:g} is outside the turntable's travel [{lo:g}, {hi:g}] deg "
                            f"({len(bad)} position(s) out of range)", field=f"position[{k}].turntable_deg")
    settle = table.get("settle_s")
    if settle is not None and plan.dwell_s < float(settle):
        raise PlanError(f"dwell_s {plan.dwell_s:g} s is shorter than the turntable's settling time {float(settle):g} s",
                        field="calibration.dwell_s")


def plan_warnings(plan: CalibrationPlan) -> list[str]:
    """What makes a plan a weak calibration (module docstring), as readable sentences."""
    out = []
    distinct = sorted({round(a % 360.0, 6) for a in plan.positions})
    if len(distinct) < 2:
        out.append("one turntable position: the inclinometer bias cannot be separated from the mounts "
                   "(the fit will refuse it unless the bias is held fixed)")
    elif len(distinct) < 4:
        out.append(f"only {len(distinct)} distinct positions; at least 4 spread over 360 deg are recommended")
    if len(distinct) >= 2:
        gaps = [b - a for a, b in zip(distinct, distinct[1:])] + [distinct[0] + 360.0 - distinct[-1]]
        if max(gaps) > 135.0:
            out.append(f"the positions leave a {max(gaps):.0f} deg gap; spread them over 360 deg")
        rev = sum(any(abs((b - a) % 360.0 - 180.0) < 1.0 for b in distinct) for a in distinct)
        if rev < len(distinct):
            out.append(f"{len(distinct) - rev} position(s) have no reversal (a position 180 deg away)")
    if plan.total_frames < 20:
        out.append(f"only {plan.total_frames} frames; the cameras' intrinsics need hundreds of stars each")
    return out

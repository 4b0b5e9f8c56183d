"""The one reader of plan files (TOML): turntable positions, samples at each, and the sections a
command adds.

Every command that moves the turntable reads the same format (docs/formats.md)::

    name = "four positions"             # optional
    description = "..."                 # optional
    frames = "full"                     # optional: frame-retention policy (hil.stamps.POLICIES)
    full_every = 10                     # optional: full-frame interval of that policy

    [calibration]                       # optional: read by the calibration, ignored elsewhere
    frames_per_position = 5

    [[position]]
    turntable_deg = 0.0                 # deg, in [-3600, 3600]
    samples = 10                        # optional, >= 1 (default: the caller's, usually 1)

:func:`read_plan` reads and checks a file and returns a :class:`PlanFile`; a caller passes the
schemas of its own sections (``{"calibration": ..., "calibration.weather": ...}``), checked by the
same code. Every error is the caller's error class and names the file, the line and the dotted
field (``plans/night.toml:7: field 'position[1].samples': expected an integer ...``).
:func:`expand_plan` turns steps into the commanded angle of each sample.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from hil.errors import InputError
from hil.stamps import POLICIES
from hil.tomlcheck import Field, check_table, read_toml


class PlanFileError(InputError):
    """A plan file (TOML) with a wrong key, type or range."""


@dataclass(frozen=True)
class PlanStep:
    """One turntable position (deg) and the number of samples taken there."""

    turntable_deg: float
    samples: int = 1

    def __post_init__(self):
        if not (isinstance(self.samples, int) and self.samples >= 1):
            raise ValueError(f"plan step: samples must be an integer >= 1, got {self.samples!r}")
        if not (isinstance(self.turntable_deg, (int, float)) and abs(self.turntable_deg) <= 3600.0):
            raise ValueError(f"plan step: turntable_deg must be a number in [-3600, 3600] deg, got {self.turntable_deg!r}")


_STEP_SCHEMA = {"turntable_deg": Field("float", required=True, lo=-3600.0, hi=3600.0, unit="deg"),
                "samples": Field("int", lo=1, hi=10_000_000, unit="samples at this position")}

#: The top level of a plan file: one format for every command (module docstring).
_PLAN_SCHEMA = {"position": Field("tables", required=True), "name": Field("str"), "description": Field("str"),
                "calibration": Field("table"), "frames": Field("str", choices=POLICIES),
                "full_every": Field("int", lo=1)}


@dataclass(frozen=True)
class PlanFile:
    """A checked plan file.

    positions: the checked ``[[position]]`` tables (``turntable_deg``, optional ``samples``);
    sections: the caller's sections, checked, by dotted name (absent sections are empty dicts);
    name (None when the file has none), description, frames / full_every (None: the run's
    default), path and text (for :meth:`line_of`).
    """

    path: Path
    positions: tuple[dict, ...]
    name: str | None = None
    description: str = ""
    frames: str | None = None
    full_every: int | None = None
    sections: dict = field(default_factory=dict)
    text: str = field(default="", repr=False)

    def steps(self, default_samples: int = 1) -> list[PlanStep]:
        """The positions as :class:`PlanStep`; a position without ``samples`` takes
        ``default_samples``."""
        return [PlanStep(float(p["turntable_deg"]), int(p.get("samples", default_samples))) for p in self.positions]

    def line_of(self, dotted: str | None) -> int | None:
        """Line (1-based) where the dotted field (or its nearest enclosing table) is written."""
        return key_line(self.text, dotted)


def key_line(text: str, dotted: str | None) -> int | None:
    """Line (1-based) of a dotted field such as ``position[1].samples`` or ``calibration.dwell_s``
    in TOML ``text``: its ``key =`` line, else the header of the nearest enclosing table, else
    None. Bare keys and ``[table]`` / ``[[array]]`` headers only (what plan files use)."""
    if not dotted or not text:
        return None
    where: dict[str, int] = {}
    table, counts = "", {}
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        head = re.fullmatch(r"\[\[\s*([\w.-]+)\s*\]\]", line)
        if head:
            name = head.group(1)
            k = counts.get(name, 0)
            counts[name] = k + 1
            table = f"{name}[{k}]"
            where.setdefault(name, n)
            where.setdefault(table, n)
            continue
        head = re.fullmatch(r"\[\s*([\w.-]+)\s*\]", line)
        if head:
            table = head.group(1)
            where.setdefault(table, n)
            continue
        key = re.match(r"([\w-]+)\s*=", line)
        if key:
            where.setdefault(f"{table}.{key.group(1)}" if table else key.group(1), n)
    name = dotted
    while name:
        if name in where:
            return where[name]
        cut = max(name.rfind("."), name.rfind("["))
        name = name[:cut] if cut > 0 else ""
    return None


def _section(data: dict, dotted: str):
    value = data
    for part in dotted.split("."):
        value = value.get(part, {}) if isinstance(value, dict) else {}
    return value


def read_plan(path, error: type[InputError] = PlanFileError, sections: dict | None = None) -> PlanFile:
    """Read and check a plan file (module docstring); ``sections`` maps the dotted name of each
    of the caller's tables to its schema (``{name: Field}``). Raises ``error`` naming the file,
    line and field."""
    path = Path(path)
    data = read_toml(path, error)
    text = path.read_text(encoding="utf-8")
    try:
        top = check_table(data, _PLAN_SCHEMA, "", path, error)
        if not top["position"]:
            raise error("at least one [[position]] is needed", file=path, field="position")
        positions = tuple(check_table(t, _STEP_SCHEMA, f"position[{i}]", path, error)
                          for i, t in enumerate(top["position"]))
        checked = {}
        for name, schema in (sections or {}).items():
            table = _section(data, name)
            if not isinstance(table, dict):
                raise error("expected a table", file=path, field=name)
            checked[name] = check_table(table, schema, name, path, error)
    except InputError as exc:
        if exc.line is None:
            exc.line = key_line(text, exc.field)
        raise
    return PlanFile(path, positions, top.get("name"), top.get("description", ""), top.get("frames"),
                    top.get("full_every"), checked, text)


def load_plan(path) -> list[PlanStep]:
    """The steps of a plan file (what ``hil capture --plan`` runs); PlanFileError naming the
    file, line and field."""
    return read_plan(path).steps()


def expand_plan(plan: list[PlanStep] | None, samples: int | None) -> list[float | None]:
    """Turntable angle (or None: don't move) of each sample: the plan cycled to ``samples``."""
    if plan is None:
        if samples is None or samples < 1:
            raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
        return [None] * int(samples)
    if not plan:
        raise ValueError("a plan needs at least one step")
    one_pass = [float(s.turntable_deg) for s in plan for _ in range(s.samples)]
    if samples is None:
        return one_pass
    if samples < 1:
        raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
    return [one_pass[k % len(one_pass)] for k in range(int(samples))]


def position_key(angle_deg: float) -> float:
    """The angle (deg) that names a turntable position: wrapped into [0, 360), rounded to 1e-6."""
    return round(float(angle_deg) % 360.0, 6) % 360.0

"""The error budget: the paper's Table 1 as a TOML file, checked, and sampled.

The budget file (``hil/data/paper_budget.toml`` is the paper's) holds one table per error
source, e.g.::

    [tilt.noise]
    distribution = "t"     # normal | t | uniform | none
    unit = "deg"
    mean = 0.0
    sigma = 0.001          # standard deviation (for "t" as well)
    dof = 9

The twin (:mod:`mocks.twin`), the Monte Carlo analysis and the field runner read the same file.
Each source has a fixed meaning (:data:`SOURCES`): its kind of unit, its allowed range, what one
draw applies to (a reading, a star, a session) and where it comes from in the paper. A wrong
key, unit, distribution or range raises :class:`hil.errors.BudgetFileError` naming the file, the
dotted key and what was expected, e.g. ``budget.toml: field 'tilt.noise.sigma': expected a number
in [0.0, 0.1] (deg), got 4.2``.

Values are converted to one *canonical* unit per kind on loading (angles: arcsec; pixels: px;
temperature: C; pressure: hPa; humidity: %; lengths: mm; pure numbers: 1). Every sampling
function says the unit it returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hil.errors import BudgetFileError
from hil.frames import perpendicular_basis
from hil.tomlcheck import Field, check_table, check_value, read_toml
from hil.units import ARCSEC

PAPER_BUDGET = Path(__file__).parent / "data" / "paper_budget.toml"
FORMAT = "celestial-hil budget 1"

#: unit kind -> {unit name in the file: factor to the canonical unit}, canonical unit first.
UNITS: dict[str, dict[str, float]] = {
    "angle": {"arcsec": 1.0, "deg": 3600.0, "arcmin": 60.0, "mas": 1e-3},
    "pixel": {"px": 1.0},
    "temperature": {"C": 1.0, "K": 1.0},
    "pressure": {"hPa": 1.0, "Pa": 0.01, "mbar": 1.0},
    "humidity": {"pct": 1.0},
    "length": {"mm": 1.0, "um": 1e-3},
    "ratio": {"1": 1.0},
}
DISTRIBUTIONS = ("normal", "t", "uniform", "none")


@dataclass(frozen=True)
class SourceSpec:
    """What an error source is: unit kind, largest sensible size (canonical units), scope."""

    kind: str
    limit: float
    scope: str
    what: str
    distributions: tuple = DISTRIBUTIONS


#: Every error source a budget may hold (dotted key -> spec). Limits are in canonical units and
#: catch unit mistakes (a 4.2 deg bias meant as 4.2 arcsec is out of range).
SOURCES: dict[str, SourceSpec] = {
    "tilt.noise": SourceSpec("angle", 360.0, "reading", "inclinometer noise per axis (Table 1 items 1-2)"),
    "tilt.bias": SourceSpec("angle", 360.0, "session", "inclinometer fixed bias per axis (section 5)"),
    "centroid.noise": SourceSpec("pixel", 5.0, "star", "centroid error per axis (Table 1 item 6)"),
    "calibration.angle": SourceSpec("angle", 60.0, "star", "angular distance V_B' - V_B (item 7)"),
    "calibration.direction": SourceSpec("angle", 360.0 * 3600.0, "star", "direction of V_B' about V_B (item 8)",
                                        ("uniform",)),
    "met.temperature": SourceSpec("temperature", 5.0, "reading", "met temperature error (item 3)"),
    "met.humidity": SourceSpec("humidity", 20.0, "reading", "met humidity error (item 4)"),
    "met.pressure": SourceSpec("pressure", 10.0, "reading", "met pressure error (item 5)"),
    "polar_motion.x": SourceSpec("angle", 2.0, "session", "x_p error when polar motion is ignored (item 9)"),
    "polar_motion.y": SourceSpec("angle", 2.0, "session", "y_p error when polar motion is ignored (item 9)"),
    "deflection.xi": SourceSpec("angle", 60.0, "session", "north-south deflection data error (item A)"),
    "deflection.eta": SourceSpec("angle", 60.0, "session", "east-west deflection data error (item A)"),
    "refraction.model": SourceSpec("angle", 60.0, "session", "refraction model error at 45 deg elevation (item B)"),
    "turntable.encoder": SourceSpec("angle", 60.0, "position",
                                    "turntable encoder's error at a standing position, its quantisation (not in Table 1)"),
    "turntable.encoder_harmonic_1": SourceSpec("angle", 60.0, "session",
                                               "turntable encoder's periodic error, harmonic 1 of the table angle: "
                                               "each quadrature component (not in Table 1)"),
    "turntable.encoder_harmonic_2": SourceSpec("angle", 60.0, "session",
                                               "turntable encoder's periodic error, harmonic 2 of the table angle: "
                                               "each quadrature component (not in Table 1)"),
    "device.focal_length": SourceSpec("length", 1.0, "session", "focal length calibration error per camera"),
    "device.principal_point": SourceSpec("pixel", 20.0, "session", "principal point error per camera and axis"),
    "device.k1": SourceSpec("ratio", 1.0, "session", "radial distortion k1 error per camera"),
    "device.mount_azimuth": SourceSpec("angle", 3600.0, "session", "mount azimuth A_i error per camera"),
    "device.mount_elevation": SourceSpec("angle", 3600.0, "session", "mount elevation E_i error per camera"),
    "device.mount_roll": SourceSpec("angle", 3600.0, "session", "mount roll FixAng_i error per camera"),
}


@dataclass(frozen=True)
class ErrorSource:
    """One checked budget entry, numbers in the canonical unit of its kind (``unit``).

    distribution: "normal", "t", "uniform" or "none". mean, sigma (standard deviation), dof
    (Student t), low, high (uniform bounds).
    """

    key: str
    distribution: str
    unit: str
    mean: float = 0.0
    sigma: float = 0.0
    dof: float = math.inf
    low: float = 0.0
    high: float = 0.0
    scope: str = ""

    @property
    def expected_mean(self) -> float:
        """Mean of the distribution (canonical unit)."""
        if self.distribution == "uniform":
            return 0.5 * (self.low + self.high)
        return self.mean if self.distribution != "none" else 0.0

    @property
    def expected_std(self) -> float:
        """Standard deviation of the distribution (canonical unit)."""
        if self.distribution == "uniform":
            return (self.high - self.low) / math.sqrt(12.0)
        return self.sigma if self.distribution != "none" else 0.0

    def sample(self, rng: np.random.Generator, size=None) -> np.ndarray:
        """Draws (canonical unit) of shape ``size``.

        t: ``mean + sigma sqrt((dof - 2) / dof) T_dof`` so the standard deviation is ``sigma``.
        """
        shape = () if size is None else size
        d = self.distribution
        if d == "none":
            return np.zeros(shape)
        if d == "normal":
            return self.mean + self.sigma * rng.standard_normal(shape)
        if d == "t":
            scale = self.sigma * math.sqrt((self.dof - 2.0) / self.dof)
            return self.mean + scale * rng.standard_t(self.dof, shape)
        if d == "uniform":
            return rng.uniform(self.low, self.high, shape)
        raise AssertionError(d)


NONE = "none"


def _entry_schema(dist: str, unit: str, spec: SourceSpec) -> dict[str, Field]:
    """Schema of an entry's numbers, ranges written in the file's own unit."""
    factor = UNITS[spec.kind][unit]
    lim = spec.limit / factor
    schema = {"distribution": Field("str", required=True, choices=spec.distributions),
              "unit": Field("str", required=True, choices=tuple(UNITS[spec.kind]))}
    if dist in ("normal", "t"):
        schema["mean"] = Field("float", lo=-lim, hi=lim, unit=unit)
        schema["sigma"] = Field("float", required=True, lo=0.0, hi=lim, unit=unit + ", standard deviation")
    if dist == "t":
        schema["dof"] = Field("float", required=True, lo=2.5, hi=1e6, unit="degrees of freedom, > 2")
    if dist == "uniform":
        schema["low"] = Field("float", required=True, lo=-lim, hi=lim, unit=unit)
        schema["high"] = Field("float", required=True, lo=-lim, hi=lim, unit=unit)
    return schema


def _parse_entry(key: str, table, spec: SourceSpec, path) -> ErrorSource:
    """Check one entry (``distribution`` and ``unit`` first, then its numbers in that unit)."""
    if not isinstance(table, dict):
        raise BudgetFileError("expected a table (distribution, unit, ...)", file=path, field=key)
    for name, fld in (("distribution", Field("str", required=True, choices=spec.distributions)),
                      ("unit", Field("str", required=True, choices=tuple(UNITS[spec.kind])))):
        if name not in table:
            raise BudgetFileError(f"missing; expected {fld.describe()}", file=path, field=f"{key}.{name}")
        check_value(table[name], fld, f"{key}.{name}", path, BudgetFileError)
    dist, unit = table["distribution"], table["unit"]
    values = check_table(table, _entry_schema(dist, unit, spec), key, path, BudgetFileError)
    f = UNITS[spec.kind][unit]
    out = ErrorSource(key=key, distribution=dist, unit=next(iter(UNITS[spec.kind])), scope=spec.scope,
                      mean=values.get("mean", 0.0) * f, sigma=values.get("sigma", 0.0) * f,
                      dof=values.get("dof", math.inf), low=values.get("low", 0.0) * f,
                      high=values.get("high", 0.0) * f)
    if dist == "uniform" and not out.low < out.high:
        raise BudgetFileError(f"expected low < high, got low = {values['low']}, high = {values['high']} ({unit})",
                              file=path, field=f"{key}.high")
    return out


class Budget:
    """A checked error budget. ``budget["tilt.noise"]`` is an :class:`ErrorSource`; sources
    the file leaves out are "none" (no error). Sampling methods take a numpy Generator."""

    def __init__(self, sources: dict[str, ErrorSource], name: str = "", path: str = ""):
        self.sources = {k: sources.get(k, ErrorSource(k, NONE, next(iter(UNITS[s.kind])), scope=s.scope))
                        for k, s in SOURCES.items()}
        self.name = name
        self.path = path

    def __getitem__(self, key: str) -> ErrorSource:
        try:
            return self.sources[key]
        except KeyError:
            raise KeyError(f"no error source '{key}' (known: {', '.join(SOURCES)})") from None

    def without(self, *keys: str) -> "Budget":
        """A copy with the named sources (or, for a prefix like ``"device"``, all below it) off."""
        out = dict(self.sources)
        for k in list(out):
            if any(k == p or k.startswith(p + ".") for p in keys):
                out[k] = replace(out[k], distribution=NONE)
        return Budget(out, self.name, self.path)

    def only(self, *keys: str) -> "Budget":
        """A copy in which only the named sources (or prefixes) are on."""
        off = [k for k in self.sources if not any(k == p or k.startswith(p + ".") for p in keys)]
        return self.without(*off)

    # --- sampling, one function per error source ------------------------------------------
    def tilt_noise_deg(self, rng, n: int | None = None) -> np.ndarray:
        """Inclinometer noise (deg), shape (2,) or (n, 2): axes rho, tau (scope: reading)."""
        return self["tilt.noise"].sample(rng, (2,) if n is None else (n, 2)) / 3600.0

    def tilt_bias_deg(self, rng) -> np.ndarray:
        """Inclinometer fixed bias (deg), shape (2,) (scope: session)."""
        return self["tilt.bias"].sample(rng, (2,)) / 3600.0

    def centroid_noise_px(self, rng, n: int) -> np.ndarray:
        """Centroid errors (px), shape (n, 2): du, dv (scope: star)."""
        return self["centroid.noise"].sample(rng, (n, 2))

    def calibration_error(self, rng, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Calibration error of n star vectors: signed angular radius (arcsec) and direction
        (radians, about the true vector) (Table 1 items 7-8; scope: star)."""
        radius = self["calibration.angle"].sample(rng, (n,))
        direction = self["calibration.direction"].sample(rng, (n,)) * ARCSEC
        return radius, direction

    def perturb_vectors(self, v: np.ndarray, rng) -> np.ndarray:
        """Unit vectors (N, 3) moved by the calibration error: each lands on the circle of
        radius ``calibration.angle`` about it, at a direction ``calibration.direction`` measured
        in the plane perpendicular to it from an arbitrary but fixed reference axis."""
        v = np.atleast_2d(np.asarray(v, dtype=float))
        radius, psi = self.calibration_error(rng, v.shape[0])
        e1, e2 = perpendicular_basis(v)
        r = radius * ARCSEC
        offset = np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2
        return np.cos(r)[:, None] * v + np.sin(r)[:, None] * offset

    def met_noise(self, rng, n: int | None = None) -> dict[str, np.ndarray]:
        """Met sensor errors: temperature_c (C), pressure_hpa (hPa), humidity_pct (%) (scope:
        reading); scalars when ``n`` is None, else arrays of n."""
        shape = None if n is None else (n,)
        return {"temperature_c": self["met.temperature"].sample(rng, shape),
                "pressure_hpa": self["met.pressure"].sample(rng, shape),
                "humidity_pct": self["met.humidity"].sample(rng, shape)}

    def polar_motion_error_arcsec(self, rng, n: int | None = None) -> np.ndarray:
        """Error of ignoring polar motion (arcsec): (x_p, y_p), shape (2,) or (n, 2)."""
        shape = None if n is None else (n,)
        return np.stack([self["polar_motion.x"].sample(rng, shape), self["polar_motion.y"].sample(rng, shape)], -1)

    def deflection_error_arcsec(self, rng, n: int | None = None) -> np.ndarray:
        """Error of the deflection data (arcsec): (xi, eta), shape (2,) or (n, 2)."""
        shape = None if n is None else (n,)
        return np.stack([self["deflection.xi"].sample(rng, shape), self["deflection.eta"].sample(rng, shape)], -1)

    def refraction_model_error_arcsec(self, rng, n: int | None = None) -> np.ndarray:
        """Refraction model error at 45 deg elevation (arcsec); scale by cot(e) elsewhere."""
        return self["refraction.model"].sample(rng, None if n is None else (n,))

    def camera_errors(self, rng, n_cameras: int) -> dict[str, np.ndarray]:
        """Calibration errors of n cameras (true minus nominal): focal_length_mm (n,),
        principal_point_px (n, 2), k1 (n,), azimuth_deg, elevation_deg, roll_deg (n,)."""
        return {
            "focal_length_mm": self["device.focal_length"].sample(rng, (n_cameras,)),
            "principal_point_px": self["device.principal_point"].sample(rng, (n_cameras, 2)),
            "k1": self["device.k1"].sample(rng, (n_cameras,)),
            "azimuth_deg": self["device.mount_azimuth"].sample(rng, (n_cameras,)) / 3600.0,
            "elevation_deg": self["device.mount_elevation"].sample(rng, (n_cameras,)) / 3600.0,
            "roll_deg": self["device.mount_roll"].sample(rng, (n_cameras,)) / 3600.0,
        }

    def perturb_device(self, device, rng, tilt_bias_deg=None):
        """The true device behind a nominal one (hil.device.Device): each camera's focal length,
        principal point, k1 and mount angles moved by :meth:`camera_errors`, and the
        inclinometer bias moved by the session bias (``tilt_bias_deg`` if given, else drawn)."""
        errs = self.camera_errors(rng, len(device.cameras))
        cams = []
        for i, c in enumerate(device.cameras):
            dist = list(c.distortion)
            dist[0] += float(errs["k1"][i])
            cams.append(c.with_(
                focal_length_mm=c.focal_length_mm + float(errs["focal_length_mm"][i]),
                principal_point_px=(c.principal_point_px[0] + float(errs["principal_point_px"][i, 0]),
                                    c.principal_point_px[1] + float(errs["principal_point_px"][i, 1])),
                distortion=tuple(dist),
                azimuth_deg=c.azimuth_deg + float(errs["azimuth_deg"][i]),
                elevation_deg=c.elevation_deg + float(errs["elevation_deg"][i]),
                roll_deg=c.roll_deg + float(errs["roll_deg"][i]),
            ))
        bias = self.tilt_bias_deg(rng) if tilt_bias_deg is None else np.asarray(tilt_bias_deg, float)
        b0 = device.inclinometer_bias_deg
        true = device.with_cameras(cams).with_bias((b0[0] + float(bias[0]), b0[1] + float(bias[1])))
        return replace(true, name=(device.name + " (true)").strip(), source="")

    def to_dict(self) -> dict:
        """The budget as a TOML-ready dict in canonical units (round-trips through
        :func:`parse_budget`)."""
        out: dict = {"format": FORMAT, "name": self.name}
        for key, s in self.sources.items():
            group, item = key.split(".")
            entry: dict = {"distribution": s.distribution, "unit": s.unit}
            if s.distribution in ("normal", "t"):
                entry.update(mean=s.mean, sigma=s.sigma)
            if s.distribution == "t":
                entry["dof"] = s.dof
            if s.distribution == "uniform":
                entry.update(low=s.low, high=s.high)
            out.setdefault(group, {})[item] = entry
        return out


def parse_budget(data: dict, source="<memory>") -> Budget:
    """Check a budget dict (as read from TOML) and build a :class:`Budget`."""
    if not isinstance(data, dict):
        raise BudgetFileError("expected a TOML document", file=source)
    groups = sorted({k.split(".")[0] for k in SOURCES})
    top_schema = {"format": Field("str", choices=(FORMAT,)), "name": Field("str"), "description": Field("str")}
    top_schema.update({g: Field("table") for g in groups})
    check_table(data, top_schema, "", source, BudgetFileError)
    sources = {}
    for g in groups:
        table = data.get(g, {})
        items = {k.split(".")[1]: k for k in SOURCES if k.split(".")[0] == g}
        for item, entry in table.items():
            if item not in items:
                raise BudgetFileError(f"unknown error source (expected one of: {', '.join(sorted(items))})",
                                      file=source, field=f"{g}.{item}")
            key = items[item]
            sources[key] = _parse_entry(key, entry, SOURCES[key], source)
    return Budget(sources, name=data.get("name", ""), path=str(source))


def load_budget(path=None) -> Budget:
    """Read and check a budget file (default: the paper's, ``hil/data/paper_budget.toml``)."""
    path = PAPER_BUDGET if path is None else Path(path)
    return parse_budget(read_toml(path, BudgetFileError), source=path)


def save_budget(budget: Budget, path) -> Path:
    """Write a budget file (canonical units) that :func:`load_budget` reads back."""
    import tomli_w

    path = Path(path)
    path.write_text(tomli_w.dumps(budget.to_dict()), encoding="utf-8")
    return path

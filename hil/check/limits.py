"""Limits of the hardware checks: from the device file and the error budget, with documented defaults.

Every measurement of ``hil check`` is judged against a :class:`hil.check.framework.Limit` looked
up here by a key ``SECTION.NAME``. Where a limit comes from, in order:

1. a ``--limits FILE`` given to the command (TOML, the same tables as below, with or without the
   ``limits.`` prefix), then
2. the device file's ``[limits.SECTION]`` tables, then
3. the default of :data:`SPECS`: computed from the error budget (``hil/data/paper_budget.toml``
   unless another is given) and the device file (pixel scale, the inclinometer's ``sigma_deg``)
   where the budget has the number, else a documented engineering default.

A ``[limits.SECTION]`` entry takes the form of its spec:

* ``max`` (an upper limit): ``NAME = 5.4`` sets the fail limit, the marginal band keeping the
  default's ratio (marginal above ``5.4 * marginal_high / high``), or a table
  ``NAME = {high = 5.4, marginal_high = 4.0}``;
* ``min``: ``NAME = 5`` or ``{low = 5, marginal_low = 10}``;
* ``range``: ``NAME = [low, high]`` or ``{low, high, marginal_low, marginal_high}``;
* ``abs`` (a symmetric limit on a signed value): ``NAME = 20`` means [-20, 20];
* ``param`` (a definition the phase uses, not a limit): a number.

Example (device file)::

    [limits.inclinometer]
    noise_arcsec = 4.0                 # fail above 4.0", marginal above 3.2"
    [limits.turntable]
    backlash_arcsec = {high = 8.0, marginal_high = 5.0}
    [limits.camera]
    bias_adu = [100, 300]

Budget-derived defaults (paper Table 1; numbers for the paper's budget and nominal head):

* inclinometer noise: the device file's ``[inclinometer] sigma_deg`` per axis, else the budget's
  ``tilt.noise`` sigma (0.001 deg = 3.6"); marginal above 1.3 sigma, fail above 1.5 sigma. The
  estimate from n readings (first differences) has a relative standard error of
  0.5 sqrt((3 + kappa) / n), kappa the excess kurtosis of the noise (1.2 for the budget's t with
  9 dof, 0 for the normal met noise): 0.059 for the default 300 inclinometer readings and 0.11
  for the default 60 met readings, so a sensor at its spec passes (1.3 is 5 and 2.7 standard
  errors away) and one at 1.5 sigma or more fails.
* inclinometer drift (change of the mean between the first and last third of the readings):
  marginal above 1 sigma, fail above 2 sigma over the check's duration (a drift within one
  reading's noise leaves the averaged tilt within its budget). The estimate's own noise is
  sigma sqrt(6 / n): 0.14 sigma for 300 readings, 0.32 sigma for 60, so noise alone reaches the
  marginal limit with probability < 1e-10 and 0.2 %. The limit is per check, not per hour:
  a longer ``--inclinometer-s`` / ``--met-s`` lets more real drift in.
* the shortest run, :data:`MIN_READINGS` = 30 readings of a sensor (the inclinometer's, the met
  sensor's), follows from the drift limit's false-alarm rate. On a healthy sensor (white normal
  noise of sigma, no drift) the drift of thirds is the difference of two means of k = n // 3
  readings, normal with standard deviation sigma sqrt(2 / k), so it exceeds the fail limit
  L sigma (L = 2) with probability alpha(n) = 2 Q(L sqrt(k / 2)), Q the normal tail
  (:func:`drift_false_alarm`): 1.4 % for 10 readings, 5.3e-4 for 20, 7.7e-6 for 30. Asking
  alpha <= :data:`DRIFT_FALSE_ALARM` = 1e-5 for each drift measurement (a check has five: two
  tilt axes, three met quantities, so a healthy head fails a check through them less than once
  in 20 000) gives k >= 2 z^2 / L^2 with z = Q^-1(alpha / 2) = 4.42: k >= 9.76, k = 10, n = 30
  (:func:`min_readings`). A shorter run is refused with that reason; a run that lost readings to
  device errors below the minimum reports its statistics as missing. The noise limit is the
  larger false alarm at short runs: at 30 readings a healthy sensor's noise estimate exceeds
  1.5 sigma in 0.24 % of runs for normal noise and 1.0 % for the budget's t (9 dof), at 60 in
  3e-5 and 1e-3 (measured, 200 000 draws each); the default runs (300 inclinometer readings,
  60 met readings of normal noise) keep it below 1e-4.
* met noise and drift: the same factors on the budget's ``met.temperature`` (0.2 C),
  ``met.pressure`` (0.3 hPa), ``met.humidity`` (2 %).
* camera timestamps: a time difference dt between two cameras moves one camera's stars by up to
  omega dt against the others (omega = 15.041"/s, Earth's sidereal rate; the paper's section 2.1
  item 2: 67 ms of time moves a star by about 1"). Marginal above 10 %, fail above 20 % of the
  budget's per-star centroid error ``centroid.noise`` (0.051 px) times the pixel scale (15.83"/px):
  5.4 ms and 10.7 ms.
* end-to-end fix residual (RMS over the stars of the angle between each star's measured and
  fitted direction): sigma_star = sqrt(2 (sigma_c p)^2 + m^2 + s^2) with sigma_c the centroid
  error (px) and p the pixel scale, m and s the mean and standard deviation of the calibration
  error ``calibration.angle`` (items 6-8): 2.36" for the paper's budget; marginal above
  2 sigma_star (4.7"), fail above 3 sigma_star (7.1"). The twin's healthy fixes give 2.8-4.3"
  (faint stars have more than the SNR-10 centroid error).

Engineering defaults (no budget entry; set them from the datasheets of the bench's devices):
see each spec's ``doc`` in :data:`SPECS` (``hil check --list-limits`` prints them all).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Callable

from hil.budget import Budget, load_budget
from hil.check.framework import Limit
from hil.errors import DeviceFileError, InputError
from hil.tomlcheck import read_toml

__all__ = ["LimitSpec", "SPECS", "CheckLimits", "LimitsFileError", "load_limits", "load_limits_file",
           "EARTH_RATE_ARCSEC_S", "NOISE_MARGINAL", "NOISE_FAIL", "DRIFT_FAIL", "DRIFT_FALSE_ALARM", "MIN_READINGS",
           "drift_false_alarm", "min_readings"]

#: Earth's sidereal rotation rate (arcsec of angle per second of time): 360 deg / 86164.0905 s.
EARTH_RATE_ARCSEC_S = 360.0 * 3600.0 / 86164.0905
#: Noise limits as multiples of the budget's sigma (module docstring).
NOISE_MARGINAL, NOISE_FAIL = 1.3, 1.5
#: Drift limits as multiples of the budget's sigma (module docstring).
DRIFT_MARGINAL, DRIFT_FAIL = 1.0, 2.0
#: Largest false-alarm rate of one drift measurement on a healthy sensor (module docstring).
DRIFT_FALSE_ALARM = 1e-5


def drift_false_alarm(n: int, limit: float = DRIFT_FAIL) -> float:
    """Probability that the drift of thirds of ``n`` readings of white normal noise (sigma, no
    drift) exceeds ``limit`` sigma: 2 Q(limit sqrt(k / 2)), k = n // 3 (module docstring)."""
    k = n // 3
    return math.erfc(limit * math.sqrt(k / 2.0) / math.sqrt(2.0)) if k else 1.0


def min_readings(alpha: float = DRIFT_FALSE_ALARM, limit: float = DRIFT_FAIL) -> int:
    """The fewest readings n = 3 k whose :func:`drift_false_alarm` is at most ``alpha``:
    k = ceil(2 z^2 / limit^2), z = Q^-1(alpha / 2) (module docstring)."""
    z = NormalDist().inv_cdf(1.0 - alpha / 2.0)
    return 3 * math.ceil(2.0 * z * z / (limit * limit))


#: The shortest run of a sensor the check accepts: 30 readings (module docstring).
MIN_READINGS = min_readings()
#: Camera sync limits as fractions of the per-star centroid error (module docstring).
SYNC_MARGINAL, SYNC_FAIL = 0.1, 0.2
#: Fix residual limits as multiples of the budget's per-star error (module docstring).
RESIDUAL_MARGINAL, RESIDUAL_FAIL = 2.0, 3.0

FORMS = ("max", "min", "range", "abs", "param")


class LimitsFileError(InputError):
    """A limits file (``--limits``) or ``[limits]`` table with a wrong key, form or value."""


@dataclass(frozen=True)
class LimitSpec:
    """One limit (or definition) a phase uses.

    key: ``SECTION.NAME``. form: max | min | range | abs | param (module docstring). unit: of the
    measurement. doc: what is measured and why the default is what it is. default(budget,
    device, **kw) -> Limit (or a number / None for a ``param``); ``kw`` is e.g. ``axis=0``.
    """

    key: str
    form: str
    unit: str
    doc: str
    default: Callable


# ------------------------------------------------------------------------------ budget helpers
def _sigma(budget, key: str) -> float:
    """Standard deviation of a budget entry (its canonical unit)."""
    return float(budget[key].expected_std)


def _pixel_scale_arcsec(device) -> float:
    """Pixel scale of the device file's first camera ("/px); the paper's 15.83"/px without one."""
    if device is not None and getattr(device, "cameras", None):
        return device.cameras[0].pixel_scale_arcsec()
    return 4.65e-3 / 60.58 * 180.0 / math.pi * 3600.0


def tilt_sigma_arcsec(budget, device, axis: int = 0) -> tuple[float, str]:
    """The inclinometer's per-reading 1-sigma (arcsec) for ``axis`` (0 = rho, 1 = tau) and where
    it comes from: the device file's ``[inclinometer] sigma_deg``, else the budget's tilt.noise."""
    sig = None if device is None else (device.inclinometer or {}).get("sigma_deg")
    if sig is not None:
        return float(sig[axis]) * 3600.0, f"device file [inclinometer] sigma_deg[{axis}] = {float(sig[axis]):g} deg"
    s = _sigma(budget, "tilt.noise")
    return s, f"budget tilt.noise sigma = {s:g} arcsec"


def per_star_error_arcsec(budget, device) -> float:
    """sigma_star = sqrt(2 (sigma_c p)^2 + m^2 + s^2), arcsec: the RMS angular error of one star's
    direction from the budget's centroid error (Table 1 item 6, per axis, px, times the pixel
    scale p) and calibration error (items 7-8: angular distance with mean m and sigma s)."""
    cen = _sigma(budget, "centroid.noise") * _pixel_scale_arcsec(device)
    cal = budget["calibration.angle"]
    return math.sqrt(2.0 * cen ** 2 + cal.expected_mean ** 2 + cal.expected_std ** 2)


def _scaled(sigma: float, marginal: float, fail: float, source: str) -> Limit:
    return Limit(high=fail * sigma, marginal_high=marginal * sigma,
                 source=f"{source}; marginal > {marginal:g} x, fail > {fail:g} x")


def _fixed(**kw) -> Callable:
    """A default that does not depend on the budget (documented in the spec's doc)."""
    src = kw.pop("source", "default of hil/check/limits.py")
    return lambda budget, device, **_: Limit(source=src, **kw)


def _inc_noise(budget, device, axis=0, **_):
    s, src = tilt_sigma_arcsec(budget, device, axis)
    return _scaled(s, NOISE_MARGINAL, NOISE_FAIL, src)


def _inc_resolution(budget, device, axis=0, **_):
    s, src = tilt_sigma_arcsec(budget, device, axis)
    return Limit(high=s, source=f"{src}; the step q of one reading adds q^2/12 to the noise variance: q <= sigma "
                                f"keeps that within 4 % of sigma")


def _inc_drift(budget, device, axis=0, **_):
    s, src = tilt_sigma_arcsec(budget, device, axis)
    return _scaled(s, DRIFT_MARGINAL, DRIFT_FAIL, src)


def _met(key: str, marginal: float, fail: float):
    def f(budget, device, **_):
        s = _sigma(budget, key)
        return _scaled(s, marginal, fail, f"budget {key} sigma = {s:g}")
    return f


def _sync_spread(budget, device, **_):
    per_star = _sigma(budget, "centroid.noise") * _pixel_scale_arcsec(device)
    ms = 1e3 * per_star / EARTH_RATE_ARCSEC_S
    return Limit(high=SYNC_FAIL * ms, marginal_high=SYNC_MARGINAL * ms,
                 source=f"budget centroid.noise x pixel scale = {per_star:.3f}\" = {ms:.1f} ms of Earth "
                        f"rotation; marginal > {SYNC_MARGINAL:g} x, fail > {SYNC_FAIL:g} x")


def _residual(budget, device, **_):
    s = per_star_error_arcsec(budget, device)
    return Limit(high=RESIDUAL_FAIL * s, marginal_high=RESIDUAL_MARGINAL * s,
                 source=f"budget per-star error sqrt(2 (centroid x scale)^2 + calibration.angle^2) = {s:.2f}\"; "
                        f"marginal > {RESIDUAL_MARGINAL:g} x, fail > {RESIDUAL_FAIL:g} x")


def _param(value):
    return lambda budget, device, **_: value


_SPEC_LIST = [
    # --- inclinometer ---------------------------------------------------------------------
    LimitSpec("inclinometer.noise_arcsec", "max", "arcsec",
              "per-axis 1-sigma reading noise, std(first differences) / sqrt(2) (insensitive to drift)", _inc_noise),
    LimitSpec("inclinometer.resolution_arcsec", "max", "arcsec",
              "output step of one reading (the sensor's format: 0.001 deg for an AGS, 0.01 deg for a standard RION). "
              "Fail above the per-reading sigma: the quantisation variance q^2/12 then adds more than 4 % to the "
              "noise, and a sensor that cannot resolve its own noise cannot meet the tilt budget", _inc_resolution),
    LimitSpec("inclinometer.drift_arcsec", "max", "arcsec",
              "|mean of the last third - mean of the first third| of the readings, per axis", _inc_drift),
    LimitSpec("inclinometer.repeat_fraction", "max", "1",
              "fraction of readings identical (both axes) to the one before: a frozen sensor repeats. "
              "Default: fail > 0.9, marginal > 0.5 (a sensor whose noise is below its resolution repeats often)",
              _fixed(high=0.9, marginal_high=0.5)),
    LimitSpec("inclinometer.error_fraction", "max", "1",
              "fraction of reads that raised a device error (timeout, bad frame). Default: fail > 0.02, "
              "marginal > 0", _fixed(high=0.02, marginal_high=0.0)),
    # --- met sensor -----------------------------------------------------------------------
    LimitSpec("met.temperature_c", "range", "C", "mean temperature: plausible air temperature at a field "
              "site. Default [-40, 50] C", _fixed(low=-40.0, high=50.0)),
    LimitSpec("met.pressure_hpa", "range", "hPa", "mean pressure: sea level to about 5000 m. Default "
              "[500, 1100] hPa", _fixed(low=500.0, high=1100.0)),
    LimitSpec("met.humidity_pct", "range", "%", "mean relative humidity. Default [0, 100] %, marginal "
              "above 95 % (dew on the optics)", _fixed(low=0.0, high=100.0, marginal_high=95.0)),
    LimitSpec("met.noise_temperature_c", "max", "C", "temperature noise, std(differences) / sqrt(2)",
              _met("met.temperature", NOISE_MARGINAL, NOISE_FAIL)),
    LimitSpec("met.noise_pressure_hpa", "max", "hPa", "pressure noise", _met("met.pressure", NOISE_MARGINAL, NOISE_FAIL)),
    LimitSpec("met.noise_humidity_pct", "max", "%", "humidity noise", _met("met.humidity", NOISE_MARGINAL, NOISE_FAIL)),
    LimitSpec("met.drift_temperature_c", "max", "C", "change of the mean temperature over the check (thirds)",
              _met("met.temperature", DRIFT_MARGINAL, DRIFT_FAIL)),
    LimitSpec("met.drift_pressure_hpa", "max", "hPa", "change of the mean pressure",
              _met("met.pressure", DRIFT_MARGINAL, DRIFT_FAIL)),
    LimitSpec("met.drift_humidity_pct", "max", "%", "change of the mean humidity",
              _met("met.humidity", DRIFT_MARGINAL, DRIFT_FAIL)),
    LimitSpec("met.repeat_fraction", "max", "1",
              "fraction of readings identical in all three quantities to the one before: a stuck sensor "
              "repeats. Default: fail > 0.5, marginal > 0.2 (a live sensor's last digit moves)",
              _fixed(high=0.5, marginal_high=0.2)),
    LimitSpec("met.error_fraction", "max", "1", "fraction of reads that raised a device error",
              _fixed(high=0.02, marginal_high=0.0)),
    # --- turntable ------------------------------------------------------------------------
    LimitSpec("turntable.accuracy_arcsec", "max", "arcsec",
              "largest |encoder - commanded angle| after a move, over all targets and both approach "
              "directions. Default: fail > 10\", marginal > 8\" (a table that settles within 10\" of its "
              "target; the paper's table reads 1\")", _fixed(high=10.0, marginal_high=8.0)),
    LimitSpec("turntable.repeatability_arcsec", "max", "arcsec",
              "largest spread (max - min) of the encoder over repeated approaches to one target from one "
              "side. Default: fail > 3\", marginal > 2\" (three encoder counts)", _fixed(high=3.0, marginal_high=2.0)),
    LimitSpec("turntable.backlash_arcsec", "max", "arcsec",
              "mean over targets of the encoder difference between approaching from above and from below. "
              "Default: fail > 10\", marginal > 6\"", _fixed(high=10.0, marginal_high=6.0)),
    # --- cameras --------------------------------------------------------------------------
    LimitSpec("camera.bias_adu", "range", "ADU",
              "black level of a shortest-exposure frame (clipped mean, native ADC counts). Default "
              "[8, 400]: clear of 0 so the read noise is not clipped, below 10 % of a 12-bit range",
              _fixed(low=8.0, high=400.0)),
    LimitSpec("camera.clipped_fraction", "max", "1",
              "fraction of pixels at code 0 in a shortest-exposure frame (black level too low). Default: "
              "fail > 1e-3, marginal > 1e-4", _fixed(high=1e-3, marginal_high=1e-4)),
    LimitSpec("camera.read_noise_e", "max", "e-",
              "read noise from the difference of two shortest-exposure frames, quantisation removed. "
              "Default: fail > 3.0 e-, marginal > 2.3 e- (2.3 e- keeps the twin's design star, mag 7 in "
              "0.15 s, at SNR >= 9, i.e. the centroid error within 1.1 x the budget's SNR-10 value)",
              _fixed(high=3.0, marginal_high=2.3)),
    LimitSpec("camera.dark_e_per_s", "max", "e-/px/s",
              "mean signal growth of a dark frame with exposure (dark current; plus the sky if the lens is "
              "open). Default: fail > 20, marginal > 10 e-/px/s", _fixed(high=20.0, marginal_high=10.0)),
    LimitSpec("camera.hot_pixel_fraction", "max", "1",
              "fraction of pixels hot in both long dark frames (single-pixel excess above "
              "camera.hot_pixel_e_per_s). Default: fail > 1e-3, marginal > 5e-4", _fixed(high=1e-3, marginal_high=5e-4)),
    LimitSpec("camera.hot_pixel_e_per_s", "param", "e-/s",
              "definition: a pixel whose dark signal exceeds this rate is hot. Default 50 e-/s (50 x the "
              "twin's dark current)", _param(50.0)),
    LimitSpec("camera.e_per_adu", "param", "e-/ADU",
              "definition: the camera's conversion gain when its frames do not report 'e_per_adu' in their "
              "metadata (no default: such a camera needs it)", _param(None)),
    LimitSpec("camera.exposure_error", "max", "1",
              "largest |exposure reported by the frame / exposure set - 1|. Default: fail > 1 %, marginal > 0.5 %",
              _fixed(high=0.01, marginal_high=0.005)),
    LimitSpec("camera.exposure_linearity", "max", "1",
              "|signal rate at the long exposure / rate at half of it - 1| (hot pixels, or the frame mean). "
              "Default: fail > 5 %, marginal > 3 %", _fixed(high=0.05, marginal_high=0.03)),
    # --- camera time stamps ---------------------------------------------------------------
    LimitSpec("sync.spread_ms", "max", "ms", "largest spread of the three cameras' mid-exposure time stamps "
              "of one trigger", _sync_spread),
    LimitSpec("sync.offset_ms", "abs", "ms",
              "frame time stamp - (host time at the trigger + half the exposure), per camera. Default: "
              "|offset| fail > 20 ms, marginal > 10 ms (20 ms moves the stars by 0.3\", section 2.1 item 2)",
              _fixed(low=-20.0, high=20.0, marginal_low=-10.0, marginal_high=10.0)),
    # --- end-to-end fix -------------------------------------------------------------------
    LimitSpec("fix.solved_fraction", "min", "1", "fraction of the samples that give a fix. Default: all",
              _fixed(low=1.0)),
    LimitSpec("fix.stars_used", "min", "stars", "fewest stars used by a fix. Default: fail < 5, marginal < 10",
              _fixed(low=5.0, marginal_low=10.0)),
    LimitSpec("fix.residual_rms_arcsec", "max", "arcsec", "largest RMS star residual of the fixes", _residual),
]

#: Every limit and definition of the checks, by key.
SPECS: dict[str, LimitSpec] = {s.key: s for s in _SPEC_LIST}
SECTIONS = sorted({k.split(".")[0] for k in SPECS})


# ------------------------------------------------------------------------------ overrides
def _number(x, where: str, err) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
        raise err(f"expected a finite number, got {x!r}", where)
    return float(x)


def _override(spec: LimitSpec, raw, default, where: str, source: str, err) -> Limit | float:
    """A Limit (or a param's number) from a ``[limits]`` value of the form of ``spec``."""
    if spec.form == "param":
        return _number(raw, where, err)
    keys = {"low", "high", "marginal_low", "marginal_high"}
    try:
        if isinstance(raw, dict):
            bad = sorted(set(raw) - keys)
            if bad:
                raise err(f"unknown key(s) {bad}; expected some of {sorted(keys)}", where)
            vals = {k: _number(v, f"{where}.{k}", err) for k, v in raw.items()}
            if spec.form == "abs":
                if "high" not in vals:
                    raise err("a symmetric limit needs 'high' (and optionally 'marginal_high')", where)
                vals["low"] = -vals["high"]
                if "marginal_high" in vals:
                    vals["marginal_low"] = -vals["marginal_high"]
            return Limit(source=source, **vals)
        if spec.form == "range":
            if not (isinstance(raw, list) and len(raw) == 2):
                raise err(f"expected [low, high] ({spec.unit}) or a table, got {raw!r}", where)
            return Limit(low=_number(raw[0], where, err), high=_number(raw[1], where, err), source=source)
        x = _number(raw, where, err)
        if spec.form == "max":
            ratio = (default.marginal_high / default.high) if (default.marginal_high is not None and default.high) else None
            return Limit(high=x, marginal_high=None if ratio is None else ratio * x, source=source)
        if spec.form == "min":
            ratio = (default.marginal_low / default.low) if (default.marginal_low is not None and default.low) else None
            return Limit(low=x, marginal_low=None if ratio is None else ratio * x, source=source)
        # abs
        ratio = (default.marginal_high / default.high) if (default.marginal_high is not None and default.high) else None
        m = None if ratio is None else ratio * abs(x)
        return Limit(low=-abs(x), high=abs(x), marginal_low=None if m is None else -m, marginal_high=m, source=source)
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise err(str(exc), where) from None


def _flatten(table, where_prefix: str, err) -> dict[str, object]:
    """{"section.name": raw value} from a ``{section: {name: value}}`` table; errors name the key."""
    if not isinstance(table, dict):
        raise err("expected a table of sections", where_prefix.rstrip("."))
    out = {}
    for section, entries in table.items():
        if section not in SECTIONS:
            raise err(f"unknown section (known: {', '.join(SECTIONS)})", f"{where_prefix}{section}")
        if not isinstance(entries, dict):
            raise err("expected a table", f"{where_prefix}{section}")
        for name, raw in entries.items():
            key = f"{section}.{name}"
            if key not in SPECS:
                known = ", ".join(k.split(".", 1)[1] for k in SPECS if k.startswith(section + "."))
                raise err(f"unknown limit (known in [{section}]: {known})", f"{where_prefix}{key}")
            out[key] = raw
    return out


class CheckLimits:
    """The limits of one run: defaults from the budget and device, overridden by the device
    file's ``[limits]`` table and a limits file.

    ``get(key, **kw)`` -> Limit; ``param(key)`` -> number or None. Bad overrides are found when
    the object is built (every entry is parsed once), so a typo stops the run before it starts.
    """

    def __init__(self, budget, device=None, device_table: dict | None = None, file_table: dict | None = None,
                 file_source: str = ""):
        self.budget = budget
        self.device = device
        dev_src = (getattr(device, "source", "") or "device file") if device is not None else "device file"
        self._raw: dict[str, tuple[object, str, str, type]] = {}
        for table, src, prefix, err in ((device_table, dev_src, "limits.", _device_error(dev_src)),
                                        (file_table, file_source or "limits file", "", _file_error(file_source))):
            if table:
                for key, raw in _flatten(table, prefix, err).items():
                    self._raw[key] = (raw, src, prefix, err)
        for key in self._raw:  # parse every override now (axis 0 for per-axis defaults)
            self.get(key) if SPECS[key].form != "param" else self.param(key)

    def get(self, key: str, **kw) -> Limit:
        """The limit ``key`` (``kw`` is passed to the default, e.g. ``axis=1``)."""
        spec = self._spec(key)
        if spec.form == "param":
            raise KeyError(f"'{key}' is a definition (use param()), not a limit")
        default = spec.default(self.budget, self.device, **kw)
        if key not in self._raw:
            return default
        raw, src, prefix, err = self._raw[key]
        where = f"{prefix}{key}"
        return _override(spec, raw, default, where, f"{src} [{prefix}{key.split('.')[0]}] {key.split('.', 1)[1]}", err)

    def param(self, key: str):
        """The definition ``key`` (a number, or None when it has no default and is not set)."""
        spec = self._spec(key)
        if spec.form != "param":
            raise KeyError(f"'{key}' is a limit (use get()), not a definition")
        if key in self._raw:
            raw, src, prefix, err = self._raw[key]
            return _override(spec, raw, None, f"{prefix}{key}", src, err)
        return spec.default(self.budget, self.device)

    @staticmethod
    def _spec(key: str) -> LimitSpec:
        try:
            return SPECS[key]
        except KeyError:
            raise KeyError(f"no limit '{key}' (known: {', '.join(SPECS)})") from None

    def overridden(self) -> dict[str, str]:
        """Keys set by the device file or the limits file -> where."""
        return {k: v[1] for k, v in self._raw.items()}

    def table(self) -> list[dict]:
        """Every limit and definition as {key, form, unit, limit (text), source, doc} rows."""
        rows = []
        for key, spec in SPECS.items():
            if spec.form == "param":
                val = self.param(key)
                text, src = ("not set" if val is None else f"{val:g} {spec.unit}"), self.overridden().get(key, "default")
            else:
                lim = self.get(key)
                text, src = lim.describe("" if spec.unit == "1" else spec.unit), lim.source
            rows.append({"key": key, "form": spec.form, "unit": spec.unit, "limit": text, "source": src,
                         "doc": spec.doc})
        return rows


def _device_error(src: str):
    def err(message: str, field: str):
        return DeviceFileError(message, file=src if src != "device file" else None, field=field)
    return err


def _file_error(src: str):
    def err(message: str, field: str):
        return LimitsFileError(message, file=src or None, field=field)
    return err


def load_limits_file(path) -> dict:
    """The limit tables of a limits file (TOML): ``[limits.SECTION]`` tables or top-level
    ``[SECTION]`` tables. LimitsFileError for an unreadable file."""
    data = read_toml(Path(path), LimitsFileError)
    if "limits" in data:
        extra = sorted(set(data) - {"limits", "name", "description"})
        if extra:
            raise LimitsFileError(f"unexpected top-level key(s) {extra} beside [limits]", file=path)
        return data["limits"]
    return {k: v for k, v in data.items() if k not in ("name", "description")}


def load_limits(device=None, budget=None, limits_file=None) -> CheckLimits:
    """The limits for ``device`` (hil.device.Device or None: the paper's head) with ``budget``
    (a Budget, a budget file or None: the paper's) and an optional limits file."""
    b = budget if isinstance(budget, Budget) else load_budget(budget)
    dev_table = None if device is None else device.tables.get("limits")
    file_table = None if limits_file is None else load_limits_file(limits_file)
    return CheckLimits(b, device, dev_table, file_table, "" if limits_file is None else str(limits_file))

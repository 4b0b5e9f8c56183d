"""The phases of ``hil check``: what each measures on the devices, and the plan that runs them.

Every phase talks to the head only through :mod:`drivers.base` (a DeviceSet), so the same phase
runs on the bench and on the digital twin; it never looks at the twin's truth. Limits come from
:mod:`hil.check.limits` (device file and error budget); the keys are named below.

``connect``
    Every device connects, answers one request (a tilt reading, a weather reading, an encoder
    reading, one frame) and identifies itself; the cameras are those of the device file, with
    its resolution.
``inclinometer``
    The output step of one reading (the driver's ``resolution_deg``) against the per-reading
    noise budget (a sensor whose steps are coarser than its noise budget fails, saying both);
    ``inclinometer_s`` seconds of readings every ``inclinometer_period_s``: per axis the reading
    noise ``std(diff(x)) / sqrt(2)`` (first differences remove drift and wander; for white noise
    it is the standard deviation), the drift (mean of the last third minus mean of the first
    third), the fraction of readings repeating the one before (frozen sensor), and the fraction
    of reads that failed.
``met``
    The same for temperature, pressure and humidity, plus plausibility of their means. A stuck
    sensor repeats its reading and fails ``repeat_fraction``.
``turntable``
    For each target angle, ``turntable_repeats`` approaches from below (via target - overshoot)
    and from above (via target + overshoot), the encoder read after each: accuracy = largest
    |encoder - target|, repeatability = largest spread of one target and side, backlash = mean of
    (approach from above - approach from below): a controller that positions its motor leaves the
    table half the backlash short on the side it came from, and the encoder on the table axis
    sees the difference.
``camera``
    Per camera, two frames at the shortest exposure, two at ``dark_exposure_s`` and one at half of
    it (lens capped on the bench; on the twin the night sky is in the frames and the analysis is
    made robust to stars): bias = clipped mean of a shortest frame (native ADC counts), read noise
    = clipped standard deviation of the difference of the two shortest frames / sqrt(2) with the
    quantisation variance 1/12 ADU^2 removed, times the conversion gain (e-/ADU); dark signal rate
    from the clipped means; hot pixels = single-pixel excesses above ``camera.hot_pixel_e_per_s``
    present in both long frames; exposure control = reported vs set exposure, and the linearity
    of the hot pixels' signal (or the frame mean) between the long and the half exposure.
``sync``
    ``sync_shots`` triggers of all cameras together: the spread of their mid-exposure time stamps
    and each camera's offset from the host clock (trigger time + half the exposure).
``fix``
    ``fix_samples`` samples (hil.capture.take_sample) solved by hil.solve.Solver with the device
    file: every sample solves, with enough stars and an RMS residual within the budget.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import asdict, dataclass
from datetime import timedelta

import numpy as np

from hil.budget import Budget, load_budget
from hil.check.framework import Limit, Phase, PhaseContext, RunResult, TestPlan
from hil.check.limits import DRIFT_FALSE_ALARM, MIN_READINGS, load_limits
from hil.errors import DeviceError

__all__ = ["CheckOptions", "PHASE_NAMES", "default_plan", "run_check", "noise_from_differences",
           "drift_of_thirds", "repeat_fraction", "clipped_stats", "read_noise_adu", "find_hot_pixels",
           "R_MIN_NEIGHBOUR"]

#: Smallest mean of the 4 neighbours relative to the peak for a pixel-integrated Gaussian PSF of
#: sigma >= 0.5 px (docs/centroid.md, "Hot pixels and single-pixel events"):
#: (Phi(3) - Phi(1)) / (2 Phi(1) - 1).
R_MIN_NEIGHBOUR = 0.2304


@dataclass(frozen=True)
class CheckOptions:
    """How long and how often the phases measure (seconds, degrees).

    The defaults are the bench settings (about 6 minutes on real devices, a few seconds on the
    twin, whose clock runs fast). Tests shorten the noise phases.
    """

    inclinometer_s: float = 30.0
    inclinometer_period_s: float = 0.1
    met_s: float = 60.0
    met_period_s: float = 1.0
    turntable_targets_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    turntable_repeats: int = 3
    turntable_overshoot_deg: float = 2.0
    move_timeout_s: float = 120.0
    dark_exposure_s: float = 1.0
    sync_shots: int = 5
    fix_samples: int = 3
    read_timeout_s: float = 2.0
    frame_timeout_s: float = 30.0

    def __post_init__(self):
        for name in ("inclinometer_s", "inclinometer_period_s", "met_s", "met_period_s", "turntable_overshoot_deg",
                     "move_timeout_s", "dark_exposure_s", "read_timeout_s", "frame_timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"check option {name} must be a number > 0, got {v!r}")
        for name in ("turntable_repeats", "sync_shots", "fix_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"check option {name} must be an integer >= 1, got {v!r}")
        if self.turntable_repeats < 2:
            raise ValueError("check option turntable_repeats must be >= 2 (repeatability needs two approaches)")
        t = self.turntable_targets_deg
        if not t or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in t):
            raise ValueError(f"check option turntable_targets_deg must be finite angles (deg), got {t!r}")
        for rate, dur, what in ((self.inclinometer_period_s, self.inclinometer_s, "inclinometer"),
                                (self.met_period_s, self.met_s, "met")):
            if round(dur / rate) < MIN_READINGS:
                raise ValueError(f"check options: {what}_s / {what}_period_s must give >= {MIN_READINGS} readings, "
                                 f"got {dur:g} s / {rate:g} s = {round(dur / rate)}: fewer would let a healthy "
                                 f"sensor fail the drift limit more often than {DRIFT_FALSE_ALARM:g} "
                                 f"(hil/check/limits.py)")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["turntable_targets_deg"] = list(self.turntable_targets_deg)
        return d


# ------------------------------------------------------------------------------ statistics
def noise_from_differences(x: np.ndarray) -> np.ndarray:
    """Per-column noise of readings x (N, k) or (N,): std(first differences, ddof=1) / sqrt(2),
    in the unit of x. For white noise of sigma it estimates sigma; a drift or a slow wander adds
    only its variance over one reading interval. NaN for fewer than 3 readings."""
    x = np.asarray(x, dtype=float)
    if x.shape[0] < 3:
        return np.full(x.shape[1:], np.nan)
    return np.std(np.diff(x, axis=0), axis=0, ddof=1) / math.sqrt(2.0)


def drift_of_thirds(x: np.ndarray) -> np.ndarray:
    """Per-column |mean of the last third - mean of the first third| of readings x (unit of x);
    its noise is sigma sqrt(6 / N) for white noise. NaN for fewer than 3 readings."""
    x = np.asarray(x, dtype=float)
    n = x.shape[0]
    if n < 3:
        return np.full(x.shape[1:], np.nan)
    k = n // 3
    return np.abs(x[-k:].mean(axis=0) - x[:k].mean(axis=0))


def repeat_fraction(x: np.ndarray) -> float:
    """Fraction of readings (rows of x) identical in every column to the row before. NaN for
    fewer than 2 readings."""
    x = np.asarray(x, dtype=float)
    if x.shape[0] < 2:
        return float("nan")
    same = np.diff(x, axis=0) == 0
    return float(np.mean(same.reshape(same.shape[0], -1).all(axis=1)))


def clipped_stats(x: np.ndarray, k: float = 5.0, iterations: int = 4) -> tuple[float, float]:
    """Mean and standard deviation of x after iterative k-sigma clipping about the median
    (stars, hot pixels and cosmic rays removed; for Gaussian data the clip at 5 sigma changes
    the standard deviation by < 1e-5). Unit of x."""
    v = np.asarray(x, dtype=np.float64).ravel()
    centre, sd = float(np.median(v)), float(np.std(v))
    keep = v
    for _ in range(iterations):
        keep = v[np.abs(v - centre) <= k * max(sd, 1e-12)]
        if keep.size < 2:
            break
        centre, sd = float(keep.mean()), float(keep.std(ddof=1))
    return centre, sd


def read_noise_adu(a: np.ndarray, b: np.ndarray) -> float:
    """Read noise (native ADU) of one frame from two frames of the same exposure (a, b native ADU):
    ``sqrt(var(a - b) / 2 - 1/12)``: the difference removes fixed pattern (bias structure, hot
    pixels), each frame's rounding to whole counts adds 1/12 ADU^2 (Sheppard's correction)."""
    _, sd = clipped_stats(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return math.sqrt(max(0.5 * sd * sd - 1.0 / 12.0, 0.0))


def _hot_candidates(native: np.ndarray, threshold_adu: float) -> np.ndarray:
    """Flat indices of single-pixel excesses above ``threshold_adu`` over the local background
    (and above 10 times the local noise): a star's 4 neighbours hold at least R_MIN_NEIGHBOUR of
    its peak, a hot pixel's none, so a pixel whose neighbours' mean excess is below half that
    fraction is taken as a single-pixel event (the test of hil/centroid/detect.py)."""
    from hil.centroid import estimate_background

    img = np.ascontiguousarray(native, dtype=np.float32)
    bg = estimate_background(img)
    level = bg.full()
    noise = bg.full(bg.extended()[1])
    exc = img - level
    thr = np.maximum(threshold_adu, 10.0 * noise)
    cand = np.flatnonzero((exc > thr).ravel())
    if cand.size == 0:
        return cand
    h, w = img.shape
    r, c = np.divmod(cand, w)
    nb = np.zeros(cand.size)
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb += exc[np.clip(r + dr, 0, h - 1), np.clip(c + dc, 0, w - 1)]
    single = nb / 4.0 < 0.5 * R_MIN_NEIGHBOUR * exc[r, c]
    return cand[single]


def find_hot_pixels(native_a: np.ndarray, native_b: np.ndarray, threshold_adu: float) -> np.ndarray:
    """Flat indices of the hot pixels: single-pixel excesses above ``threshold_adu`` (native ADU)
    in *both* frames of the same exposure (a cosmic-ray hit is in one frame only)."""
    return np.intersect1d(_hot_candidates(native_a, threshold_adu), _hot_candidates(native_b, threshold_adu))


def _native(frame) -> np.ndarray:
    """A frame's image in native ADC counts (float64): 12-bit data in 16-bit words divided by 16."""
    img = frame.image
    scale = 2 ** (16 - int(frame.bit_depth)) if img.dtype == np.uint16 else 1
    return img.astype(np.float64) / scale


def _then_restore(work, restore) -> None:
    """Run ``work()`` then ``restore()`` (put a device back as it was). If ``work`` raises, the
    restore is still tried, and a device error from it does not hide the first error."""
    try:
        work()
    except BaseException:
        with contextlib.suppress(DeviceError):
            restore()
        raise
    restore()


def _wrap_arcsec(deg: float) -> float:
    """An angle difference (deg) wrapped into [-180, 180) deg, in arcsec."""
    return ((deg + 180.0) % 360.0 - 180.0) * 3600.0


# ------------------------------------------------------------------------------ phases
_EQ_TRUE = "every device must connect and answer"


def _identity(inst) -> str:
    """One line naming a device: its class, port and, for a camera, its resolution."""
    text = f"{type(inst).__name__} {inst.port or '(no port)'}"
    res = getattr(inst, "resolution", None)
    if res is not None:
        text += f" {res[0]}x{res[1]}"
    ident = getattr(inst, "identify", None)
    if callable(ident):
        try:
            text += f" {ident()}"
        except DeviceError as exc:
            text += f" (identify failed: {exc})"
    return text


def _answer(inst, kind: str, ctx: PhaseContext):
    """One request to the device; returns the reading (a Frame for a camera)."""
    o = ctx.options
    if kind == "camera":
        return inst.capture(o.frame_timeout_s)
    if kind == "turntable":
        return inst.read_encoder()
    return inst.read(o.read_timeout_s)


def phase_connect(ctx: PhaseContext) -> None:
    """Connect every device, read it once, name it; check the cameras against the device file."""
    devs = ctx.devices
    expected = list(ctx.device.camera_names) if ctx.device is not None else list(devs.cameras)
    missing = [n for n in expected if n not in devs.cameras]
    ctx.measure("cameras_missing", len(missing), "cameras", Limit(equals=0, source="device file [[camera]] tables"),
                description="cameras of the device file without a device", note=", ".join(missing))
    kinds = [(c, "camera") for c in devs.cameras.values()]
    kinds += [(d, k) for d, k in ((devs.inclinometer, "inclinometer"), (devs.met, "met"),
                                  (devs.turntable, "turntable")) if d is not None]
    for inst, kind in kinds:
        name = inst.name
        ctx.measure(f"{name}.identity", _identity(inst), description=f"{kind} identity", device=name)
        try:
            inst.connect()
            ok, note = bool(inst.connected), ""
        except DeviceError as exc:
            ok, note = False, str(exc)
        ctx.measure(f"{name}.connected", ok, limit=Limit(equals=True, source=_EQ_TRUE), device=name, note=note)
        reading, note = None, ""
        if ok:
            try:
                reading = _answer(inst, kind, ctx)
            except DeviceError as exc:
                note = str(exc)
        ctx.measure(f"{name}.responds", reading is not None, limit=Limit(equals=True, source=_EQ_TRUE),
                    device=name, note=note)
        if kind == "camera" and ctx.device is not None and name in expected:
            cam = ctx.device.camera(name)
            want = (cam.height, cam.width)
            got = tuple(reading.image.shape) if reading is not None else None
            ctx.measure(f"{name}.resolution_matches", got == want,
                        limit=Limit(equals=True, source="device file [[camera]] resolution"), device=name,
                        note=f"frame {got}, device file {want} (rows, columns)")


def _poll(read, n: int, period_s: float, clock) -> tuple[list, list, int, str]:
    """``n`` calls of ``read`` every ``period_s`` on the devices' clock: (utc seconds, readings,
    number of failed calls, last error message)."""
    times, values, errors, last = [], [], 0, ""
    for k in range(n):
        try:
            r = read()
            times.append(r.utc.timestamp())
            values.append(r)
        except DeviceError as exc:
            errors += 1
            last = str(exc)
        if k + 1 < n:
            clock.sleep(period_s)
    return times, values, errors, last


def phase_inclinometer(ctx: PhaseContext) -> None:
    """Inclinometer noise, drift and liveness over ``inclinometer_s`` seconds (arcsec)."""
    o, inc = ctx.options, ctx.devices.inclinometer
    n = int(round(o.inclinometer_s / o.inclinometer_period_s))
    times, readings, errors, last = _poll(lambda: inc.read(o.read_timeout_s), n, o.inclinometer_period_s,
                                          ctx.devices.clock)
    x = np.array([r.tilt_deg for r in readings], dtype=float).reshape(-1, 2) * 3600.0
    ctx.measure("readings", len(readings), "readings", description=f"over {o.inclinometer_s:g} s")
    ctx.measure("error_fraction", errors / n, "1", "inclinometer.error_fraction", note=last)
    step = getattr(inc, "resolution_deg", None)
    if step:
        q = round(float(step) * 3600.0, 9)
        budget = ctx.limits.get("inclinometer.resolution_arcsec", axis=0).high
        word = "coarser than" if budget is not None and q > budget else "within"
        ctx.measure("resolution_arcsec", q, "arcsec", "inclinometer.resolution_arcsec", axis=0,
                    description="output step of one reading (the sensor's format)",
                    note=f"{float(step):g} deg = {q:g} arcsec per step, {word} the {budget:g} arcsec per-reading "
                         f"noise budget")
    # else: a sensor without a known output step (the twin's is continuous) has nothing to judge
    short = "" if len(readings) >= MIN_READINGS else f"only {len(readings)} readings"
    noise, drift = noise_from_differences(x), drift_of_thirds(x)
    for axis, label in enumerate(("rho", "tau")):
        ok = len(readings) >= MIN_READINGS
        ctx.measure(f"noise_{label}_arcsec", float(noise[axis]) if ok else None, "arcsec",
                    "inclinometer.noise_arcsec", axis=axis, note=short,
                    description=f"{label}: std of first differences / sqrt(2)")
        ctx.measure(f"drift_{label}_arcsec", float(drift[axis]) if ok else None, "arcsec",
                    "inclinometer.drift_arcsec", axis=axis, note=short,
                    description=f"{label}: |mean of last third - mean of first third| over {o.inclinometer_s:g} s")
    ctx.measure("repeat_fraction", repeat_fraction(x) if len(readings) >= MIN_READINGS else None, "1",
                "inclinometer.repeat_fraction", note=short, description="readings equal to the one before")
    if len(readings):
        ctx.measure("mean_rho_deg", float(x[:, 0].mean() / 3600.0), "deg", description="mean reading (with bias)")
        ctx.measure("mean_tau_deg", float(x[:, 1].mean() / 3600.0), "deg", description="mean reading (with bias)")
        ctx.series("inclinometer", times, {"rho_arcsec": x[:, 0], "tau_arcsec": x[:, 1]})


_MET_FIELDS = (("temperature", "temperature_c", "C"), ("pressure", "pressure_hpa", "hPa"),
               ("humidity", "humidity_pct", "%"))


def phase_met(ctx: PhaseContext) -> None:
    """Met sensor plausibility, noise, drift and liveness over ``met_s`` seconds."""
    o, met = ctx.options, ctx.devices.met
    n = int(round(o.met_s / o.met_period_s))
    times, readings, errors, last = _poll(lambda: met.read(o.read_timeout_s), n, o.met_period_s, ctx.devices.clock)
    x = np.array([[r.temperature_c, r.pressure_hpa, r.humidity_pct] for r in readings], dtype=float).reshape(-1, 3)
    ok = len(readings) >= MIN_READINGS
    short = "" if ok else f"only {len(readings)} readings"
    ctx.measure("readings", len(readings), "readings", description=f"over {o.met_s:g} s")
    ctx.measure("error_fraction", errors / n, "1", "met.error_fraction", note=last)
    noise, drift = noise_from_differences(x), drift_of_thirds(x)
    for i, (_, field, unit) in enumerate(_MET_FIELDS):
        ctx.measure(field, float(x[:, i].mean()) if ok else None, unit, f"met.{field}", note=short,
                    description="mean reading")
        ctx.measure(f"noise_{field}", float(noise[i]) if ok else None, unit, f"met.noise_{field}", note=short,
                    description="std of first differences / sqrt(2)")
        ctx.measure(f"drift_{field}", float(drift[i]) if ok else None, unit, f"met.drift_{field}", note=short,
                    description=f"|mean of last third - mean of first third| over {o.met_s:g} s")
    ctx.measure("repeat_fraction", repeat_fraction(x) if ok else None, "1", "met.repeat_fraction", note=short,
                description="readings equal (all three values) to the one before")
    if len(readings):
        ctx.series("met", times, {f: x[:, i] for i, (_, f, _) in enumerate(_MET_FIELDS)})


def _approach(table, target: float, side: int, o: CheckOptions):
    """Move to ``target`` from below (side -1) or above (+1) and read the encoder."""
    table.move_to(target + side * o.turntable_overshoot_deg, wait=True, timeout_s=o.move_timeout_s)
    table.move_to(target, wait=True, timeout_s=o.move_timeout_s)
    enc = table.read_encoder()
    return enc, (not enc.moving) and (not table.is_moving())


def phase_turntable(ctx: PhaseContext) -> None:
    """Turntable accuracy, repeatability and backlash against its encoder (arcsec)."""
    o, table = ctx.options, ctx.devices.turntable
    errs: dict[tuple[float, int], list[float]] = {}
    state = {"still": True, "utc": [], "trace": []}

    def sweep():
        for target in map(float, o.turntable_targets_deg):
            for _ in range(o.turntable_repeats):
                for side in (-1, +1):
                    enc, settled = _approach(table, target, side, o)
                    e = _wrap_arcsec(enc.angle_deg - target)
                    errs.setdefault((target, side), []).append(e)
                    state["still"] &= settled
                    state["utc"].append(enc.utc.timestamp())
                    state["trace"].append(e)

    _then_restore(sweep, lambda: table.move_to(float(o.turntable_targets_deg[0]), wait=True,
                                               timeout_s=o.move_timeout_s))
    still, utc, all_e = state["still"], state["utc"], np.array(state["trace"])
    spread = max(max(v) - min(v) for v in errs.values())
    backlash = float(np.mean([np.mean(errs[(t, +1)]) - np.mean(errs[(t, -1)]) for t in map(float, o.turntable_targets_deg)]))
    ctx.measure("accuracy_arcsec", float(np.max(np.abs(all_e))), "arcsec", "turntable.accuracy_arcsec",
                description="largest |encoder - target| after a move")
    ctx.measure("repeatability_arcsec", float(spread), "arcsec", "turntable.repeatability_arcsec",
                description="largest spread of repeated approaches to one target from one side")
    ctx.measure("backlash_arcsec", abs(backlash), "arcsec", "turntable.backlash_arcsec",
                description="mean (approach from above - approach from below)",
                note=f"signed {backlash:+.2f} arcsec over {len(o.turntable_targets_deg)} targets")
    ctx.measure("settled", bool(still), limit=Limit(equals=True, source="move_to(wait=True) returns a still table"),
                description="the table reports no motion after every move")
    ctx.series("turntable", utc, {"encoder_error_arcsec": all_e})


def _shoot(cam, exposure_s: float, o: CheckOptions):
    cam.set_exposure(exposure_s)
    return cam.capture(o.frame_timeout_s)


def _camera_gain(frame, ctx: PhaseContext):
    g = frame.metadata.get("e_per_adu") if frame.metadata else None
    return float(g) if g is not None else ctx.limits.param("camera.e_per_adu")


def _hot_rate(native: np.ndarray, hot: np.ndarray, t: float) -> float:
    """Mean excess rate (native ADU/s) of the pixels ``hot`` over the frame's local background."""
    from hil.centroid import estimate_background

    img = np.ascontiguousarray(native, dtype=np.float32)
    level = estimate_background(img).full().ravel()
    return float(np.mean(img.ravel()[hot] - level[hot]) / t)


def _check_camera(ctx: PhaseContext, name: str, cam) -> None:
    """The camera phase's measurements of one camera (module docstring, ``camera``)."""
    o = ctx.options
    lo, hi = cam.exposure_range_s
    t_min = float(lo)
    t_long = float(min(max(o.dark_exposure_s, 4.0 * t_min), hi))
    t_half = 0.5 * t_long
    shots = [(t, _shoot(cam, t, o)) for t in (t_min, t_min, t_long, t_long, t_half)]
    (_, s1), (_, s2), (_, l1), (_, l2), (_, h1) = shots
    exp_err = max(abs(f.exposure_s / t - 1.0) for t, f in shots)
    gain = _camera_gain(s1, ctx)
    a, b, la, lb, ha = (_native(f) for f in (s1, s2, l1, l2, h1))
    bias, _ = clipped_stats(a)

    def m(key, value, unit, desc, note=""):
        ctx.measure(f"{name}.{key}", value, unit, f"camera.{key}", device=name, description=desc, note=note)

    m("bias_adu", bias, "ADU", f"clipped mean of a {t_min:g} s frame (native counts)")
    m("clipped_fraction", float(np.mean(s1.image == 0)), "1", "pixels at code 0")
    no_gain = "" if gain is not None else "conversion gain unknown: set [limits.camera] e_per_adu"
    rn = read_noise_adu(a, b)
    m("read_noise_e", rn * gain if gain else None, "e-", "std(a - b) / sqrt(2), quantisation removed", no_gain)
    dark = (0.5 * (clipped_stats(la)[0] + clipped_stats(lb)[0]) - bias) / (t_long - t_min)
    m("dark_e_per_s", dark * gain if gain else None, "e-/px/s", f"mean signal growth {t_min:g} -> {t_long:g} s", no_gain)
    rate = ctx.limits.param("camera.hot_pixel_e_per_s")
    hot = find_hot_pixels(la, lb, rate * t_long / gain) if gain else np.zeros(0, np.int64)
    m("hot_pixel_fraction", hot.size / a.size if gain else None, "1",
      f"single-pixel excess > {rate:g} e-/s in both {t_long:g} s frames", no_gain or f"{hot.size} hot pixels")
    m("exposure_error", float(exp_err), "1", "largest |reported / set exposure - 1|")
    full_scale = 2 ** int(s1.bit_depth) - 1
    probe = hot[la.ravel()[hot] < 0.9 * full_scale]  # a saturated hot pixel does not grow with exposure
    if probe.size >= 10:
        lin = _hot_rate(la, probe, t_long) / _hot_rate(ha, probe, t_half) - 1.0
        how = f"hot pixels' signal, {t_half:g} vs {t_long:g} s ({probe.size} unsaturated pixels)"
    else:
        r_long = (clipped_stats(la)[0] - bias) / (t_long - t_min)
        r_half = (clipped_stats(ha)[0] - bias) / (t_half - t_min)
        lin = r_long / r_half - 1.0 if r_half > 0 else float("nan")
        how = f"frame mean signal, {t_half:g} vs {t_long:g} s (fewer than 10 unsaturated hot pixels)"
    m("exposure_linearity", abs(lin), "1", "|rate at long / rate at half exposure - 1|", how)


def phase_camera(ctx: PhaseContext) -> None:
    """Dark frames (bias, read noise, dark signal, hot pixels) and exposure control per camera;
    each camera's exposure is restored afterwards."""
    for name, cam in ctx.devices.cameras.items():
        e0 = cam.exposure_s
        _then_restore(lambda: _check_camera(ctx, name, cam), lambda: cam.set_exposure(e0))


def phase_sync(ctx: PhaseContext) -> None:
    """Do the cameras' time stamps agree with each other and with the host clock (ms)?"""
    o, devs = ctx.options, ctx.devices
    cams = devs.cameras
    spreads, offsets = [], {n: [] for n in cams}
    for k in range(o.sync_shots):
        t_host = devs.clock.now()
        for cam in cams.values():
            cam.trigger()
        frames = {n: c.read_frame(o.frame_timeout_s) for n, c in cams.items()}
        stamps = [f.utc.timestamp() for f in frames.values()]
        spreads.append(1e3 * (max(stamps) - min(stamps)))
        for n, f in frames.items():
            expect = t_host + timedelta(seconds=0.5 * f.exposure_s)
            offsets[n].append(1e3 * (f.utc - expect).total_seconds())
        if k + 1 < o.sync_shots:
            devs.clock.sleep(0.5)
    ctx.measure("spread_ms", float(max(spreads)), "ms", "sync.spread_ms",
                description=f"largest spread of the cameras' time stamps over {o.sync_shots} triggers")
    for n, offs in offsets.items():
        worst_off = max(offs, key=abs)
        ctx.measure(f"{n}.offset_ms", float(worst_off), "ms", "sync.offset_ms", device=n,
                    description="time stamp - (host trigger time + exposure / 2), largest of the triggers")


def phase_fix(ctx: PhaseContext) -> None:
    """End-to-end: sample the head and solve with the device file (hil.resolve.Resolver, every
    sample lost-in-space: no prior; a fix that is not solved gives the device errors first)."""
    from hil.capture import take_sample
    from hil.resolve import Resolver
    from hil.solve import Solver

    o, devs = ctx.options, ctx.devices
    resolver = Resolver(Solver(ctx.device), track=False)
    fixes, reasons = [], []
    for k in range(o.fix_samples):
        line, frames, _ = take_sample(devs, k, frame_timeout_s=o.frame_timeout_s)
        fix = resolver.solve(line, frames)
        fixes.append(fix)
        if not fix.ok:
            reasons.append(f"sample {k}: {fix.reason}")
        if k + 1 < o.fix_samples:
            devs.clock.sleep(1.0)
    ok = [f for f in fixes if f.ok]
    why = "; ".join(reasons)
    ctx.measure("solved_fraction", len(ok) / len(fixes), "1", "fix.solved_fraction", note=why,
                description=f"samples solved of {len(fixes)}")
    ctx.measure("stars_used", min(f.stars_used for f in ok) if ok else None, "stars", "fix.stars_used",
                description="fewest stars in a fix")
    ctx.measure("residual_rms_arcsec", max(f.residual_rms_arcsec for f in ok) if ok else None, "arcsec",
                "fix.residual_rms_arcsec", description="largest RMS star residual of the fixes")
    if ok:
        f0 = ok[0]
        ctx.measure("lat_deg", f0.lat_deg, "deg", description="astronomic latitude of the first fix")
        ctx.measure("lon_deg", f0.lon_deg, "deg", description="astronomic longitude of the first fix")
        ctx.measure("azimuth_deg", f0.azimuth_deg, "deg", description="astronomic azimuth of X_B, first fix")


# ------------------------------------------------------------------------------ the plan
_PHASES = [
    Phase("connect", phase_connect, (), "devices connect and identify themselves"),
    Phase("inclinometer", phase_inclinometer, ("inclinometer",), "inclinometer noise and stability"),
    Phase("met", phase_met, ("met",), "met sensor plausibility, noise and drift"),
    Phase("turntable", phase_turntable, ("turntable",), "turntable accuracy, repeatability, backlash"),
    Phase("camera", phase_camera, ("cameras",), "dark frames and exposure control"),
    Phase("sync", phase_sync, ("cameras",), "camera time stamps agree"),
    Phase("fix", phase_fix, ("cameras", "inclinometer", "met"), "end-to-end fix within the budget"),
]
PHASE_NAMES = [p.name for p in _PHASES]


def default_plan() -> TestPlan:
    """The plan of ``hil check``: connect, inclinometer, met, turntable, camera, sync, fix."""
    return TestPlan("hil check", list(_PHASES))


def run_check(devices, device, *, limits=None, budget=None, options: CheckOptions | None = None,
              only=None, listener=None, plan: TestPlan | None = None) -> RunResult:
    """Run the check plan on ``devices`` (a drivers.base.DeviceSet) for ``device`` (the device
    file, hil.device.Device). limits: a CheckLimits (default: from the device file and budget).
    only: phase names to run (default all). listener: a live view (framework.Listener)."""
    b = budget if isinstance(budget, Budget) else load_budget(budget)
    lim = limits if limits is not None else load_limits(device, b)
    ctx = PhaseContext(devices, device, lim, options or CheckOptions(), b, listener)
    return (plan or default_plan()).run(ctx, only)

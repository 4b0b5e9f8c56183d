"""The calibration's verdict on itself: PASS, WARN or FAIL, with the reasons.

:func:`judge` reads a fit archive (the dict :meth:`calibration.result.CalibrationResult.to_json`
writes) and applies four checks; the thresholds and their derivations are in
docs/calibration-method.md, "The verdict". Each check gives PASS, WARN or FAIL with a reason
that names the camera and the number; the verdict is the worst of them.

1. **Cross-validation** (step 7): per camera the ratio ``q`` of the two halves' RMS difference
   over the field to the RMS their covariances predict. With a right covariance ``q^2`` is a
   chi-square of ``nu`` modes over ``nu`` (:data:`CROSSVAL_MODES`); a camera WARNs above the
   (1 - :data:`WARN_P` / cameras) quantile of ``sqrt(chi2_nu / nu)`` and FAILs above the
   (1 - :data:`FAIL_P` / cameras) one (a Bonferroni share per camera). No cross-validation WARNs:
   nothing checks the stated uncertainty.
2. **Residuals against the noise floor** (step 4): the mean normalised chi-square of the
   inliers, ``chi2 = mean((du^2 + dv^2) / sigma^2) / 2`` over ``2 n`` residuals, is 1 with a
   standard deviation ``1 / sqrt(n)`` less the share ``p / n`` the fitted parameters take; a
   camera FAILs beyond :data:`CHI2_SIGMAS` standard deviations (the noise model does not describe
   the residuals). Its residual RMS WARNs above :data:`RMS_WARN_FACTOR` times the paper's 0.051 px
   (section 2.1 item 4) and FAILs above :data:`RMS_FAIL_FACTOR` times: the error budget assumes it.
3. **Parameters at their bounds**: a distortion coefficient within 10 % of the device file's
   +-10 (``hil.device``), a principal point held by its prior (more than :data:`PP_PRIOR_SIGMAS`
   x :data:`calibration.model.PP_PRIOR_PX` from the nominal, WARN) or off the sensor (FAIL), a
   focal length at the edge of the bootstrap's 5 % search (WARN).
4. **Positions**: one position without a fixed bias cannot be fitted (FAIL); one with
   ``--fix-bias`` leaves the bias unmeasured (WARN); fewer than :data:`MIN_POSITIONS` positions
   WARN: the cross-validation then splits samples, not positions, and its halves share their
   pointing-dependent errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from calibration.model import PP_PRIOR_PX

PASS, WARN, FAIL = "PASS", "WARN", "FAIL"
_RANK = {PASS: 0, WARN: 1, FAIL: 2}

#: Degrees of freedom of one camera's cross-validation ratio squared: the fewest modes the
#: difference of two camera models over a field has (two pointing directions and the roll).
#: More modes (scale, distortion) narrow the true distribution, so this errs towards PASS; the
#: 24 ratios of 8 twins (0.51-1.40, docs/calibration.md) fit about 8 modes.
CROSSVAL_MODES = 3
#: False-alarm probability of a WARN (resp. FAIL) for a calibration with a right covariance,
#: shared over the cameras.
WARN_P = 0.01
FAIL_P = 0.001
#: Standard deviations of the mean normalised chi-square before a camera FAILs.
CHI2_SIGMAS = 5.0
#: The paper's centroid error (px, section 2.1 item 4) that the error budget assumes.
PAPER_CENTROID_PX = 0.051
#: Residual RMS, in units of PAPER_CENTROID_PX, above which a camera WARNs (FAILs): at 2 x the
#: star-direction term of the budget doubles; at 4 x it alone exceeds the paper's 3.0" azimuth.
RMS_WARN_FACTOR = 2.0
RMS_FAIL_FACTOR = 4.0
#: Distortion coefficients beyond this fraction of the device file's range are at their bound.
DISTORTION_LIMIT = 10.0
DISTORTION_BOUND_FRACTION = 0.9
#: A principal point farther than this many prior sigmas from the nominal is held by the prior.
PP_PRIOR_SIGMAS = 3.0
#: The bootstrap's plate solve searches the field of view within 5 % of the nominal; a focal
#: length beyond 4.5 % is at the edge of that search.
FOCAL_BOUND_FRACTION = 0.045
#: Positions at which the cross-validation splits by position (calibration.crossval).
MIN_POSITIONS = 4


@dataclass
class Reason:
    """One finding: its level, the check it comes from and what it says."""

    level: str
    check: str
    text: str


@dataclass
class Verdict:
    """PASS / WARN / FAIL and the reasons (all findings, worst first)."""

    level: str
    reasons: list[Reason] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"verdict": self.level, "reasons": [vars(r) for r in self.reasons]}

    def lines(self) -> list[str]:
        """One line per finding that is not a PASS, e.g. ``FAIL cross-validation: ...``."""
        return [f"{r.level} {r.check}: {r.text}" for r in self.reasons if r.level != PASS]


def ratio_limit(p: float, cameras: int, modes: int = CROSSVAL_MODES) -> float:
    """The cross-validation ratio a right covariance exceeds in one of ``cameras`` cameras with
    probability ``p``: the (1 - p / cameras) quantile of ``sqrt(chi2_modes / modes)``."""
    from scipy.stats import chi2 as chi2_dist  # here: scipy.stats costs ~0.5 s to import, and a field run never judges

    return math.sqrt(chi2_dist.ppf(1.0 - p / max(cameras, 1), modes) / modes)


def judge(fit: dict) -> Verdict:
    """The verdict on a fit archive (module docstring)."""
    names = [c["name"] for c in fit["device"]["camera"]]
    reasons = (_crossval(fit, names) + _residuals(fit, names) + _bounds(fit, names) + _positions(fit))
    reasons.sort(key=lambda r: -_RANK[r.level])
    level = reasons[0].level if reasons else PASS
    return Verdict(level, reasons)


def _crossval(fit: dict, names: list[str]) -> list[Reason]:
    cv = fit.get("crossval")
    if not cv:
        return [Reason(WARN, "cross-validation", "not run (--no-crossval): the stated uncertainty is not checked")]
    if not cv.get("ok"):
        return [Reason(WARN, "cross-validation", f"not possible ({cv.get('reason')}): the stated uncertainty "
                                                 "is not checked")]
    warn, fail = ratio_limit(WARN_P, len(names)), ratio_limit(FAIL_P, len(names))
    out = []
    for n in names:
        q = cv["cameras"][n]["ratio"]
        if q is None or not math.isfinite(q):
            out.append(Reason(WARN, "cross-validation", f"{n}: no ratio (zero predicted difference)"))
            continue
        level = FAIL if q > fail else WARN if q > warn else PASS
        out.append(Reason(level, "cross-validation",
                          f"{n}: halves differ {q:.2f} x what their covariances predict "
                          f"(WARN above {warn:.2f}, FAIL above {fail:.2f})"
                          + ("; the stated uncertainty is too small: capture more positions and frames"
                             if level != PASS else "")))
    return out


def _residuals(fit: dict, names: list[str]) -> list[Reason]:
    stats, out = fit["stats"], []
    n_res = (stats.get("fit") or {}).get("residuals") or 0
    n_par = (stats.get("fit") or {}).get("parameters") or 0
    share = n_par / n_res if n_res else 0.0
    for n in names:
        st = stats[n]
        ins = int(st.get("inliers") or 0)
        c2, rms = st.get("chi2_per_residual"), st.get("rms_px")
        if not ins or c2 is None or rms is None or not math.isfinite(c2):
            out.append(Reason(FAIL, "residuals", f"{n}: no inlier stars"))
            continue
        band = CHI2_SIGMAS / math.sqrt(ins) + share
        out.append(Reason(FAIL if abs(c2 - 1.0) > band else PASS, "residuals",
                          f"{n}: normalised chi-square {c2:.3f} per residual (1 within {band:.3f})"))
        f = rms / PAPER_CENTROID_PX
        level = FAIL if f > RMS_FAIL_FACTOR else WARN if f > RMS_WARN_FACTOR else PASS
        out.append(Reason(level, "residuals", f"{n}: residual RMS {rms:.4f} px = {f:.2f} x the paper's "
                                              f"{PAPER_CENTROID_PX} px (WARN above {RMS_WARN_FACTOR:g} x, "
                                              f"FAIL above {RMS_FAIL_FACTOR:g} x)"))
    return out


def _bounds(fit: dict, names: list[str]) -> list[Reason]:
    values = {p["name"]: p["value"] for p in fit["parameters"]}
    nominal = {c["name"]: c for c in fit.get("nominal", fit["device"])["camera"]}
    out = []
    for n in names:
        cam = nominal[n]
        w, h = cam["resolution"]
        for k in ("k1", "k2", "p1", "p2"):
            v = values.get(f"{n}.{k}")
            if v is not None and math.isfinite(v) and abs(v) >= DISTORTION_BOUND_FRACTION * DISTORTION_LIMIT:
                out.append(Reason(WARN, "bounds", f"{n}: {k} = {v:.3g} is at the device file's bound "
                                                  f"+-{DISTORTION_LIMIT:g}"))
        cu, cv = values.get(f"{n}.cu_px"), values.get(f"{n}.cv_px")
        if cu is not None and cv is not None:
            nu, nv = cam["principal_point_px"]
            off = math.hypot(cu - nu, cv - nv)
            if not (0.0 <= cu <= w and 0.0 <= cv <= h):
                out.append(Reason(FAIL, "bounds", f"{n}: principal point ({cu:.1f}, {cv:.1f}) px is off the "
                                                  f"{w:g} x {h:g} sensor"))
            elif off > PP_PRIOR_SIGMAS * PP_PRIOR_PX:
                out.append(Reason(WARN, "bounds", f"{n}: principal point {off:.0f} px from the nominal: held by "
                                                  f"its {PP_PRIOR_PX:g} px prior, not by the stars"))
        f = values.get(f"{n}.f_px")
        if f is not None:
            f_nom = cam["focal_length_mm"] / cam["pixel_size_um"] * 1000.0
            d = f / f_nom - 1.0
            if abs(d) > FOCAL_BOUND_FRACTION:
                out.append(Reason(WARN, "bounds", f"{n}: focal length {100 * d:+.1f} % off the nominal, at the edge "
                                                  "of the bootstrap's 5 % search: check the device file"))
    return out


def _positions(fit: dict) -> list[Reason]:
    k = int(fit["shared"].get("positions") or 0)
    if k < 2:
        if fit.get("bias_fitted", True):
            return [Reason(FAIL, "positions", f"{k} turntable position(s): the inclinometer bias is not separable")]
        return [Reason(WARN, "positions", f"{k} turntable position: the inclinometer bias is held, not measured")]
    if k < MIN_POSITIONS:
        return [Reason(WARN, "positions", f"{k} turntable positions (< {MIN_POSITIONS}): the cross-validation "
                                          "splits samples, not positions, so its halves share their errors")]
    return [Reason(PASS, "positions", f"{k} turntable positions")]

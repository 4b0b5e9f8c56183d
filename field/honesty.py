"""Is the combined estimate's stated 1-sigma honest? Twin sessions over many seeds, scored.

One seed is one session of the paper's field twin (:func:`field.twin.run_twin_session`: the
four-position plan, no recording, no frames kept), solved with the nominal device (the
calibration term is then the budget's ``device.*`` sizes) or with that seed's own calibration
night (:func:`field.calibration_night.calibrate_field_head`). The summary's
``combined.normalised_errors.astronomic`` is the signed true error over the stated sigma; over n
honest seeds its sample standard deviation s is that of n unit normals: (n - 1) s^2 is
chi-square with n - 1 degrees of freedom, so s has the standard deviation 1 / sqrt(2 (n - 1))
about 1 (to first order), and the band is ``1 +- k / sqrt(2 (n - 1))`` (:func:`std_band`).

``benchmarks/sigma_honesty.py`` (many seeds, the error split by source) and
``tests/field/test_field_uncertainty.py`` (a few seeds, fixed) both run their sessions here.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

#: The three components scored: latitude, longitude, azimuth of X_B at turntable 0 (keys of the
#: summary's ``combined.normalised_errors.astronomic``).
COMPONENTS = ("lat", "lon", "azimuth0")


def honesty_session(folder, seed: int, samples: int, calibrated: bool = False) -> Path:
    """One twin session of ``seed`` into ``folder`` (``samples`` in all over the four positions;
    reused when its fixes and summary are there); with ``calibrated`` solved with the seed's own
    calibration night (made beside ``folder``, ``calNN``). Returns the folder."""
    from field.runner import RunConfig
    from field.twin import run_twin_session

    folder = Path(folder)
    if (folder / "fixes.jsonl").is_file() and (folder / "summary.json").is_file():
        return folder
    if folder.exists():
        shutil.rmtree(folder)
    calibration = None
    if calibrated:
        from field.calibration_night import calibrate_field_head

        night = folder.parent / f"cal{seed:02d}"
        if not (night / "calibrated.toml").is_file():
            calibrate_field_head(night, seed=seed, crossval=False, report=False)
        calibration = night / "calibrated.toml"
    run_twin_session(folder, seed=seed, calibration=calibration,
                     config=RunConfig(samples=samples, recording=False, frame_every=0, frames="none", figures=False))
    return folder


def normalised_ratios(summary: dict) -> np.ndarray:
    """(lat, lon, azimuth0) true error / stated sigma, astronomic, of a summary (a twin's)."""
    ne = summary["combined"]["normalised_errors"]["astronomic"]
    return np.array([ne[k] for k in COMPONENTS], float)


def std_band(n: int, k: float) -> tuple[float, float]:
    """The band ``1 +- k / sqrt(2 (n - 1))`` of the sample standard deviation of n unit normals."""
    half = k / math.sqrt(2.0 * (n - 1))
    return 1.0 - half, 1.0 + half


def band_k(n: int, false_rate: float, components: int = len(COMPONENTS)) -> float:
    """k of :func:`std_band` for n seeds whose exact false-failure rate over ``components``
    independent components (:func:`band_false_rate`) is ``false_rate`` (the chi distribution
    is skewed at small n: k is solved for, not the normal quantile)."""
    from scipy.optimize import brentq

    return float(brentq(lambda k: band_false_rate(n, k, components) - false_rate, 0.1, 50.0, xtol=1e-10))


def band_false_rate(n: int, k: float, components: int = len(COMPONENTS)) -> float:
    """The exact false-failure rate of :func:`std_band` over ``components`` independent
    components: (n - 1) s^2 is chi-square with n - 1 degrees of freedom for honest ratios."""
    from scipy.stats import chi2

    lo, hi = std_band(n, k)
    dof = n - 1
    inside = chi2.cdf(dof * hi * hi, dof) - chi2.cdf(dof * max(lo, 0.0) ** 2, dof)
    return 1.0 - inside ** components

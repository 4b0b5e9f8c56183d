"""What the calibration reads from a session folder (docs/calibration-method.md, step 1).

:func:`read_session` gives a :class:`SessionData`: the nominal device, the site (geodetic, and
the astronomic latitude and longitude by eq. 11 inverted), the reference azimuth, and per usable
sample a :class:`FrameSet` (UTC, inclinometer reading, weather, encoder, turntable position, tilt
weight, the centroids of each camera). Samples that cannot be used are listed with their reason;
frames without stars are counted per camera. A field session kept with the ``stamps`` frame
policy gives the stars inside its stamps on the samples not kept in full (docs/formats.md
"Frame retention"); one kept with ``none`` is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibration.options import CalibrationError, FitOptions, ProgressFn
from hil.centroid import Centroids, extract_centroids
from hil.device import Device, load_device
from hil.dov import geodetic_to_astronomic
from hil.errors import InputError
from hil.refraction import Met, MetError
from hil.session import Session
from hil.timescale import as_utc_jd


@dataclass
class FrameSet:
    """One usable sample: its readings and the centroids of each camera (device order).

    tilt_deg: inclinometer reading (rho, tau) deg; met: weather; turntable_deg: encoder (deg)
    or None; position: the plan's angle (deg) or the encoder's rounded to 0.01 deg, or None;
    tilt_reads: inclinometer readings averaged into tilt_deg (calibration.capture).
    """

    index: int
    sample: int
    utc: str
    jd: tuple[float, float]
    tilt_deg: np.ndarray
    met: Met
    turntable_deg: float | None
    position: float | None
    centroids: list[Centroids]
    tilt_reads: int = 1


@dataclass
class SessionData:
    """What the calibration reads from a session folder (angles in radians unless named _deg)."""

    folder: Path
    device: Device
    site: dict
    lat: float
    lon: float
    site_rad: tuple[float, float, float]
    reference: dict | None
    samples: list[FrameSet]
    skipped: list[tuple[int, str]]
    empty_frames: dict[str, int]

    @property
    def positions(self) -> list[float]:
        """Distinct turntable positions (deg) in order of first appearance."""
        out: list[float] = []
        for s in self.samples:
            if s.position is not None and s.position not in out:
                out.append(s.position)
        return out


def _site_of(session: Session) -> tuple[dict, float, float, tuple[float, float, float]]:
    site = session.site
    where = session.folder / "session.json"
    if not site:
        raise CalibrationError("the session has no site; calibration needs the surveyed site "
                               "(session.json 'site': lat_deg, lon_deg, height_m, dov_arcsec)", file=where, field="site")
    try:
        lat, lon, h = float(site["lat_deg"]), float(site["lon_deg"]), float(site.get("height_m", 0.0))
        xi, eta = (float(v) for v in (site.get("dov_arcsec") or (0.0, 0.0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"site must hold lat_deg, lon_deg, height_m and optionally dov_arcsec ({exc})",
                               file=where, field="site") from None
    big_phi, big_lam, _ = geodetic_to_astronomic(lat, lon, 0.0, xi, eta)
    return site, math.radians(big_phi), math.radians(big_lam), (math.radians(lat), math.radians(lon), h)


def read_session(folder, device: Device | str | Path | None = None, options: FitOptions | None = None,
                 progress: ProgressFn | None = None) -> SessionData:
    """Read a session folder and measure the centroids of every frame (docs/calibration-method.md, step 1)."""
    opts = options or FitOptions()
    session = Session(folder)
    if session.frame_policy == "none":
        raise CalibrationError("the session keeps no frames (session.json field.frames is 'none'): there are no "
                               "centroids to calibrate from; record with --frames stamps or full",
                               file=session.folder / "session.json", field="field.frames")
    dev = device if isinstance(device, Device) else (load_device(device) if device else session.device())
    site, lat, lon, site_rad = _site_of(session)
    lines = list(session.samples())
    samples, skipped = [], []
    empty = {c.name: 0 for c in dev.cameras}
    for k, line in enumerate(lines):
        if progress:
            progress("centroids", k, len(lines))
        reason = _unusable(line)
        if reason:
            skipped.append((line.sample, reason))
            continue
        try:
            met = Met.from_dict(line.met)
        except (MetError, KeyError, TypeError) as exc:
            skipped.append((line.sample, f"weather reading unusable: {exc}"))
            continue
        cents = []
        for cam in dev.cameras:
            try:
                img = session.frame(line, cam.name)
            except InputError:
                cents.append(_no_stars())
                empty[cam.name] += 1
                continue
            c = extract_centroids(img, sigma_threshold=opts.sigma_threshold, max_stars=opts.max_stars_per_frame)
            empty[cam.name] += int(len(c) == 0)
            cents.append(c)
        plan = line.plan_turntable_deg
        tt = line.turntable_deg
        position = float(plan) % 360.0 if plan is not None else (
            round(tt % 360.0, 2) if tt is not None else None)
        samples.append(FrameSet(len(samples), line.sample, line.utc, as_utc_jd(line.utc),
                                np.array(line.tilt_deg, dtype=float), met, tt, position, cents, tilt_weight(line)))
    if progress:
        progress("centroids", len(lines), len(lines))
    return SessionData(Path(folder), dev, site, lat, lon, site_rad, session.reference, samples, skipped, empty)


def tilt_weight(line) -> int:
    """How many inclinometer readings the line's ``tilt_deg`` is the mean of: its weight in the
    inclinometer fit (:func:`calibration.gauge.inclinometer_fit`). The line's ``tilt_n``
    (:class:`hil.sample.SampleLine`, which reads old files' ``tilt_reads`` into it), whichever
    path took the session (hil capture, a field run, a calibration capture); 1 when absent.
    The one place the calibration reads the weight."""
    return line.tilt_n if line.tilt_n is not None else 1


def _unusable(line) -> str:
    """Why a samples.jsonl line cannot be used ('' if it can)."""
    if line.utc is None:
        return "; ".join(line.errors) or "no UTC"
    if line.tilt_deg is None:
        return "no inclinometer reading" + (f" ({'; '.join(line.errors)})" if line.errors else "")
    if line.met is None:
        return "no weather reading (refraction cannot be modelled)"
    flags = line.calibration_flags
    if flags:
        return "flagged by the capture: " + "; ".join(str(f) for f in flags)
    return ""


def _no_stars() -> Centroids:
    return extract_centroids(np.zeros((32, 32), np.uint16))

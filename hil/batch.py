"""Solve every sample of a session folder (``hil solve``), one fix record per sample.

The site in session.json is used only as a prior: for tracking the first sample (with the
reference azimuth, when there is one) and for the geodetic height; without a site the first
sample is solved lost-in-space. Each later sample is tracked from the previous fix, its azimuth
moved by the turntable's change. A sample that cannot be solved gives ``ok: false`` with a
reason, and the next sample falls back to lost-in-space.

Truth (twin sessions) is never read here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

from hil.device import Device, load_device
from hil.dov import geodetic_to_astronomic
from hil.errors import InputError
from hil.session import Sample, Session
from hil.solve import Fix, Prior, Solver


def site_prior(session: Session, sample: Sample) -> Prior | None:
    """A tracking prior from the session's site (and reference azimuth), or None."""
    site = session.site
    ref = session.reference or {}
    if not site or "azimuth_deg" not in ref:
        return None
    az = float(ref["azimuth_deg"]) + float(sample.turntable_deg or 0.0)
    xi, eta = site.get("dov_arcsec") or (0.0, 0.0)
    lat, lon, _ = geodetic_to_astronomic(float(site["lat_deg"]), float(site["lon_deg"]), 0.0, xi, eta, wrap=False)
    return Prior(lat, lon, az % 360.0, sigma_deg=0.5)


def solve_sample(solver: Solver, session: Session, sample: Sample, prior: Prior | None) -> Fix:
    """Load a sample's frames and solve it; every failure becomes ``ok: false`` with its reason.
    A line the reader refuses (not JSON or UTF-8, no UTC, a repeated sample number) is not
    solved; a camera whose frame cannot be used (missing, unreadable, a path outside the
    folder, a time stamp that disagrees) is left out and named in the fix's warnings."""
    if sample.refused or sample.utc is None:
        return Fix(ok=False, sample=sample.sample if sample.sample >= 0 else None, utc=sample.utc,
                   reason=sample.refused or "; ".join(sample.errors) or "no UTC")
    frames = {}
    problems = list(sample.errors)
    extra = sorted(set(sample.frames) - set(solver.device.camera_names))
    if extra:
        problems.append(f"{session.folder / 'samples.jsonl'}:{sample.line}: field 'frames': camera(s) "
                        f"{', '.join(extra)} not in the device file (it has: {', '.join(solver.device.camera_names)})")
    for cam in solver.device.camera_names:
        try:
            frames[cam] = session.frame(sample, cam)
        except InputError as exc:
            problems.append(str(exc))
    problems = list(dict.fromkeys(problems))  # a bad path is both a line error and its frame's reason
    if not frames:
        return Fix(ok=False, sample=sample.sample, utc=sample.utc, reason="; ".join(problems) or "no frames")
    height = (session.site or {}).get("height_m")
    fix = solver.solve(frames, sample.utc, sample.tilt_deg, sample.met, prior=prior, sample=sample.sample,
                       height_m=height)
    if not fix.ok and problems:
        fix.reason = "; ".join(problems + [fix.reason])
    elif problems:
        fix.warnings.extend(problems)
    if fix.ok and len(frames) < len(solver.device.camera_names):
        fix.warnings.insert(0, cameras_warning(frames, solver.device.camera_names))
    return fix


def cameras_warning(used, cameras, why: list[str] = ()) -> str:
    """The warning of a fix solved without some of the device's ``cameras`` (only ``used``)."""
    missing = [c for c in cameras if c not in used]
    return (f"solved with {len(cameras) - len(missing)} of {len(cameras)} cameras (no usable frame from "
            f"{', '.join(missing)}" + (f": {'; '.join(why)}" if why else "") + ")")


def solve_session(folder, device: Device | str | Path | None = None, *, solver: Solver | None = None,
                  dov=None, eop=None, options=None, progress=None) -> Iterator[Fix]:
    """Yield the fix of every sample of the session at ``folder``, in order."""
    session = Session(folder)
    if solver is None:
        dev = device if isinstance(device, Device) else (load_device(device) if device else session.device())
        if dov is None and session.site and session.site.get("dov_arcsec"):
            from hil.dov import ConstantDeflection

            dov = ConstantDeflection(*session.site["dov_arcsec"])
        solver = Solver(dev, dov=dov, eop=eop, options=options)
    last: Fix | None = None
    last_tt = 0.0
    for sample in session.samples():
        if last is not None:
            d_tt = float(sample.turntable_deg or 0.0) - last_tt
            prior = Prior(last.lat_deg, last.lon_deg, (last.azimuth_deg + d_tt) % 360.0, sigma_deg=0.01)
        else:
            prior = site_prior(session, sample)
        fix = solve_sample(solver, session, sample, prior)
        last, last_tt = (fix, float(sample.turntable_deg or 0.0)) if fix.ok else (None, last_tt)
        if progress is not None:
            progress(fix)
        yield fix

"""Solve the samples of a session in order: the one re-solver of ``hil solve``, the field
runner (live) and ``hil field replay``.

:class:`Resolver` holds the solving state of one session. The first sample is tracked from the
site prior (:func:`site_prior`: the surveyed site's astronomic latitude and longitude, and the
reference azimuth made astronomic, plus the turntable angle; sigma 0.5 deg) when session.json
has a site and a reference azimuth, and solved lost-in-space otherwise. Every later sample is
tracked from the last *good* fix, its azimuth moved by the turntable's change since (sigma
0.01 deg); the turntable angle is the encoder's, else the plan's (a missing encoder reading is
not 0 deg). A sample that cannot be solved leaves the tracking state as it was.

One rule for device errors in the fix: a sample that is not solved gives ``ok: false`` with
its line's errors as the reason (the entries that are not failures, ``DEVICE: warning: ...``
and ``NAME: reconnected``, left out), a solved one carries every entry of the line's errors in
its ``warnings``. A camera whose frame cannot be used is left out and named.

:func:`solve_session` re-solves a session folder (``hil solve``); :func:`session_solver` and
:func:`site_solver` are the one place a Solver is built with the session's constant deflection.
Truth (twin sessions) is
never read here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator, Mapping

import numpy as np

from hil.device import Device, load_device
from hil.errors import InputError
from hil.sample import SampleLine, frame_time_problems
from hil.score import reference_astronomic, reference_azimuth
from hil.session import Session
from hil.solve import Fix, Prior, Solver

#: sigma (deg) of the prior from the site and reference azimuth, and of the tracking prior.
SITE_SIGMA_DEG = 0.5
TRACK_SIGMA_DEG = 0.01


def site_prior(site: dict | None, reference: dict | None, turntable_deg: float,
               sigma_deg: float = SITE_SIGMA_DEG) -> Prior | None:
    """A tracking prior from the surveyed site and reference azimuth (session.json, made
    astronomic with the site's deflection data: eqs. 11-12) at turntable angle ``turntable_deg``;
    None without a site or a reference azimuth."""
    ref = reference_azimuth(reference, site)
    if not site or ref is None:
        return None
    lat, lon = reference_astronomic(site)
    return Prior(lat, lon, (ref[0] + turntable_deg) % 360.0, sigma_deg=sigma_deg)


def cameras_warning(used, cameras, why: list[str] = ()) -> str:
    """The warning of a fix solved without some of the device's ``cameras`` (only ``used``)."""
    missing = [c for c in cameras if c not in used]
    return (f"solved with {len(cameras) - len(missing)} of {len(cameras)} cameras (no usable frame from "
            f"{', '.join(missing)}" + (f": {'; '.join(why)}" if why else "") + ")")


def _not_a_failure(entry: str) -> bool:
    return "warning" in entry or "reconnected" in entry


class Resolver:
    """Solves the samples of one session in order (module docstring).

    solver: the Solver (device, deflection, options); site, reference: session.json's objects
    (the site prior, and ``height_m`` for the geodetic fix); track: False solves every sample
    lost-in-space, without a prior."""

    def __init__(self, solver: Solver, *, site: dict | None = None, reference: dict | None = None,
                 height_m: float | None = None, track: bool = True):
        self.solver = solver
        self.site = site
        self.reference = reference
        self.height_m = (site or {}).get("height_m") if height_m is None else height_m
        self.track = track
        self.last: Fix | None = None  # the last good fix
        self.last_tt = 0.0            # the turntable angle (deg) it was taken at

    @staticmethod
    def angle(turntable_deg: float | None, plan_deg: float | None) -> float:
        """The turntable angle (deg) of a sample: the encoder's, else the plan's, else 0."""
        if turntable_deg is not None:
            return float(turntable_deg)
        return 0.0 if plan_deg is None else float(plan_deg)

    def prior(self, turntable_deg: float | None, plan_deg: float | None = None) -> Prior | None:
        """The prior of the next sample (module docstring)."""
        if not self.track:
            return None
        tt = self.angle(turntable_deg, plan_deg)
        if self.last is None:
            return site_prior(self.site, self.reference, tt)
        return Prior(self.last.lat_deg, self.last.lon_deg, (self.last.azimuth_deg + tt - self.last_tt) % 360.0,
                     sigma_deg=TRACK_SIGMA_DEG)

    def update(self, fix: Fix, turntable_deg: float | None, plan_deg: float | None = None) -> None:
        """Keep ``fix`` as the one to track from when it is good."""
        if fix.ok:
            self.last, self.last_tt = fix, self.angle(turntable_deg, plan_deg)

    def solve(self, line: Mapping, frames: Mapping[str, np.ndarray | None], problems: list[str] = ()) -> Fix:
        """Solve the next sample from its line (a dict, docs/formats.md) and its frames in memory
        (camera -> image or None), with the prior of :meth:`prior`, and keep it for tracking.
        problems: what went wrong getting the frames, beside the line's own ``errors``. A frame
        whose own time stamp disagrees with the line's ``utc`` is not used. The solver removes
        its device file's inclinometer bias from the reading. A solver that raises (a bug) gives
        ``ok: false`` with the exception, so one sample cannot end a session."""
        tt, plan = line.get("turntable_deg"), line.get("plan_turntable_deg")
        fix = self._solve(line, frames, list(problems), self.prior(tt, plan))
        self.update(fix, tt, plan)
        return fix

    def _solve(self, line: Mapping, frames: Mapping, problems: list[str], prior: Prior | None) -> Fix:
        cams = self.solver.device.camera_names
        bad_time = frame_time_problems(line.get("utc"), line.get("frame_utc"), line.get("exposure_s"))
        usable = {k: v for k, v in frames.items() if v is not None and k in cams and k not in bad_time}
        entries = list(line.get("errors", [])) + problems
        entries += [f"camera {k}: {m}" for k, m in bad_time.items() if frames.get(k) is not None]
        entries = list(dict.fromkeys(entries))  # a bad path is both a line error and its frame's reason
        failures = [e for e in entries if not _not_a_failure(e)]
        if not usable:
            return Fix(ok=False, sample=line["sample"], utc=line.get("utc"), reason="; ".join(failures) or "no frames")
        try:
            fix = self.solver.solve(usable, line["utc"], line.get("tilt_deg"), line.get("met"), prior=prior,
                                    sample=line["sample"], height_m=self.height_m)
        except Exception as exc:  # noqa: BLE001 -- see the docstring
            return Fix(ok=False, sample=line["sample"], utc=line.get("utc"),
                       reason=f"solver failed: {type(exc).__name__}: {exc}")
        if not fix.ok:
            if failures:
                fix.reason = "; ".join(failures + [fix.reason])
            return fix
        fix.warnings.extend(entries)
        if len(usable) < len(cams):
            why = [e for e in failures if any(c in e for c in cams if c not in usable)]
            fix.warnings.insert(0, cameras_warning(usable, cams, why))
        return fix


def session_frames(session: Session, sample: SampleLine, cameras) -> tuple[dict, list[str]]:
    """The frames of a recorded sample (camera -> image, or None when it cannot be used) and
    what went wrong reading them: a camera the device file does not have, a frame missing,
    unreadable, outside the folder or stamped at another time."""
    problems = []
    extra = sorted(set(sample.frames) - set(cameras))
    if extra:
        problems.append(f"{session.folder / 'samples.jsonl'}:{sample.line}: field 'frames': camera(s) "
                        f"{', '.join(extra)} not in the device file (it has: {', '.join(cameras)})")
    frames = {}
    for cam in cameras:
        try:
            frames[cam] = session.frame(sample, cam)
        except InputError as exc:
            frames[cam] = None
            problems.append(str(exc))
    return frames, problems


def solve_recorded(resolver: Resolver, session: Session, sample: SampleLine) -> tuple[dict, dict, Fix]:
    """Solve one recorded sample of ``session`` with ``resolver``: (its line without the truth,
    its frames, its Fix). A line that cannot be used at all (:attr:`SampleLine.refused`, no
    UTC) is not solved and leaves the resolver's state as it was."""
    line = sample.to_json()
    line.pop("truth", None)
    frames, problems = session_frames(session, sample, resolver.solver.device.camera_names)
    if sample.refused or sample.utc is None:
        return line, frames, Fix(ok=False, sample=sample.sample if sample.sample >= 0 else None, utc=sample.utc,
                                 reason=sample.refused or "; ".join(sample.errors) or "no UTC")
    line["errors"] = list(sample.errors)
    return line, frames, resolver.solve(line, frames, problems)


def session_solver(session: Session, device: Device | str | Path | None = None, *, dov=None, eop=None,
                   options=None) -> Solver:
    """A Solver for ``session``: ``device`` (a Device or device file; default the session's) and
    the site's constant deflection (session.json ``site.dov_arcsec``) unless ``dov`` is given."""
    dev = device if isinstance(device, Device) else (load_device(device) if device else session.device())
    return site_solver(dev, session.site, dov=dov, eop=eop, options=options)


def site_solver(device: Device, site: dict | None, *, dov=None, eop=None, options=None) -> Solver:
    """A Solver for ``device`` with the constant deflection of ``site`` (``dov_arcsec``, the
    surveyed deflection data) unless ``dov`` is given."""
    if dov is None and site and site.get("dov_arcsec"):
        from hil.dov import ConstantDeflection

        dov = ConstantDeflection(*site["dov_arcsec"])
    return Solver(device, dov=dov, eop=eop, options=options)


def resolver_for(session: Session, solver: Solver, *, track: bool = True) -> Resolver:
    """The Resolver of ``session``'s samples (its site, reference and height)."""
    return Resolver(solver, site=session.site, reference=session.reference, track=track)


def solve_session_lines(folder, device: Device | str | Path | None = None, *, solver: Solver | None = None,
                        dov=None, eop=None, options=None, progress=None) -> Iterator[tuple[dict, Fix]]:
    """(line, fix) of every sample of the session at ``folder``, in order (:func:`solve_session`)."""
    session = Session(folder)
    solver = solver or session_solver(session, device, dov=dov, eop=eop, options=options)
    resolver = resolver_for(session, solver)
    for sample in session.samples():
        line, _, fix = solve_recorded(resolver, session, sample)
        if progress is not None:
            progress(fix)
        yield line, fix


def solve_session(folder, device: Device | str | Path | None = None, *, solver: Solver | None = None,
                  dov=None, eop=None, options=None, progress=None) -> Iterator[Fix]:
    """Yield the fix of every sample of the session at ``folder``, in order (``hil solve``)."""
    for _, fix in solve_session_lines(folder, device, solver=solver, dov=dov, eop=eop, options=options,
                                      progress=progress):
        yield fix

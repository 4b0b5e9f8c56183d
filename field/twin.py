"""The field runner's digital twin: the paper's field world, a session from it and its resume.

:func:`field_twin` builds the default twin: the Changchun site, 1000 samples at 1 s, the
budget's Table 1 errors, the deflection-data error at the budget's mean, and a fixed
inclinometer bias chosen so that the world's total fixed error, with the twin's own calibration
errors (:func:`calibration.model.calibration_tilt_arcsec`) included, is the paper's second field
result (163.0 m, 3.5"; :func:`paper_field_bias_arcsec`).

The same world moves to any surveyed site with any true deflection of the vertical (``site``,
``true_dov``: ``hil field run --mock --site LAT LON H --true-dov XI ETA``), which is how the
astrogeodetic mode (docs/astrogeodetic.md) is scored: the twin's true deflection is in
session.json ``truth.site.dov_arcsec``, and the deflection *data* handed to the solver is the
true one plus the budget's data error, unless ``dov`` gives the data itself.

:func:`run_twin_session` and :func:`resume_twin_session` run such a twin through
:func:`field.runner.run_session`, which runs on real hardware too and so never imports
:mod:`mocks` (pyproject.toml's import contract "no-twin").
"""

from __future__ import annotations

import math
from dataclasses import asdict, replace
from pathlib import Path

from calibration.model import calibration_tilt_arcsec
from field.runner import (TWIN_BUDGET, TWIN_DEVICE, FieldRunError, RunConfig, RunResult, run_session,
                          solving_device)
from hil.device import Device
from hil.errors import SessionError
from hil.session import SESSION_JSON, Session, read_regular
from mocks.twin import Faults, build_twin
from mocks.world import CHANGCHUN, Site, site_settings

#: The paper's second field run (section 5, after fine levelling): mean position error (m) and
#: mean azimuth error (arcsec). The first run gave 193.4 m and 8.1".
PAPER_FIELD_RESULT = {"position_m": 163.0, "azimuth_arcsec": 3.5}


def paper_field_bias_arcsec(twin, result: dict | None = None, *, site: Site | None = None,
                            data_error: tuple[float, float] | None = None) -> tuple[float, float]:
    """The residual inclinometer bias (rho, tau) arcsec that gives ``twin``'s world the paper's
    total fixed error (default :data:`PAPER_FIELD_RESULT`); at ``site`` with the deflection-data
    error ``data_error`` (xi, eta arcsec) when given instead of the twin's own.

    A fixed vertical error of D arcsec is D * m_per_arcsec metres (eq. 13 at the site); its
    east-west part D_E turns the azimuth by D_E tan(phi) (eq. 12's form). The geodetic total
    is ``D = d + c - e``: the inclinometer bias d and the calibration's bias equivalent c
    (:func:`calibration.model.calibration_tilt_arcsec`), both rotated from body to east/north by the azimuth of
    X_B at turntable 0, minus the deflection-data error e = (eta, xi) (eqs. 11-12). The
    calibration's azimuth turn dA adds to D_E tan(phi); D_E is chosen so the total is
    +-``azimuth_arcsec`` (the sign of dA), D_N > 0 makes |D| the position error."""
    from hil.metrics import position_error_m

    result = result or PAPER_FIELD_RESULT
    site = twin.world.site if site is None else site
    per_arcsec = float(position_error_m(site.lat_deg, site.lon_deg, site.lat_deg + 1.0 / 3600.0, site.lon_deg,
                                        site.height_m))
    total = result["position_m"] / per_arcsec
    c_rho, c_tau, d_az = calibration_tilt_arcsec(twin.nominal, twin.true_device)
    tan_phi = math.tan(math.radians(site.lat_deg))
    sign = -1.0 if d_az < 0 else 1.0
    d_e = (sign * result["azimuth_arcsec"] - d_az) / tan_phi
    if abs(d_e) > total:
        raise FieldRunError(f"the calibration's azimuth error ({d_az:.2f}\") cannot give the paper's field result")
    d_n = math.sqrt(total * total - d_e * d_e)
    e_xi, e_eta = twin.draws.deflection_error_arcsec if data_error is None else data_error
    a0 = math.radians(twin.world.reference_azimuth()["azimuth_deg"])
    east, north = d_e + e_eta, d_n + e_xi            # what bias + calibration must add, E and N
    rho = east * math.sin(a0) + north * math.cos(a0)  # body (rho, tau) = M(A0)^T (E, N)
    tau = -east * math.cos(a0) + north * math.sin(a0)
    return rho - c_rho, tau - c_tau


def twin_site(site=None, true_dov=None) -> Site:
    """The twin's surveyed site: ``site`` (lat deg, lon deg, height m; default the paper's
    Changchun pillar) with the true deflection ``true_dov`` (xi, eta arcsec; default the paper
    site's (2.5", -3.0") at Changchun and zero elsewhere). ValueError naming a bad value."""
    if site is None:
        lat, lon, h = CHANGCHUN.lat_deg, CHANGCHUN.lon_deg, CHANGCHUN.height_m
        default_dov = (CHANGCHUN.xi_arcsec, CHANGCHUN.eta_arcsec)
    else:
        lat, lon, h = (float(x) for x in site)
        default_dov = (0.0, 0.0)
    xi, eta = default_dov if true_dov is None else (float(x) for x in true_dov)
    return Site(lat, lon, h, xi, eta)


def field_twin(seed: int = 1, *, device=None, budget=None, clock: str = "fast", faults=None, bias="paper",
               dov_error="mean", site=None, true_dov=None, dov=None, **twin_options):
    """The twin of the paper's field experiment (see the module docstring).

    seed: everything random (calibration errors, noise, refraction model error). clock:
    "fast" or "realtime". bias: "paper" (:func:`paper_field_bias_arcsec`, at the twin's site),
    "drawn" (the budget's own per-session draw) or (rho, tau) arcsec; the bias is the head's, so
    "paper" is the one it has at the paper's site whatever ``site`` and ``dov`` say (the same
    head at every site: one calibration, ``hil field calibrate``, serves them all). dov_error:
    "mean" (the budget's mean, 0.66"/0.66") or "drawn". site, true_dov: the world's site and true
    deflection (:func:`twin_site`; the night follows the site, :func:`mocks.world.site_settings`).
    dov: the deflection data (xi, eta arcsec) handed to the solver instead of true + data error
    (the session's draw of the data error is then dov - true). Returns a
    :class:`mocks.twin.Twin` whose devices are not yet made.
    """
    world = site_settings(twin_site(site, true_dov), clock=clock)
    twin = build_twin(device, budget, world, seed, faults=faults, **twin_options)
    if dov_error == "mean":
        b = twin.budget
        twin.draws = replace(twin.draws, deflection_error_arcsec=(b["deflection.xi"].expected_mean,
                                                                  b["deflection.eta"].expected_mean))
    elif dov_error != "drawn":
        raise ValueError(f"dov_error must be 'mean' or 'drawn', got {dov_error!r}")
    paper_data_error = twin.draws.deflection_error_arcsec  # the data error the paper's bias is sized with
    if dov is not None:
        s = twin.world.site
        data = [float(x) for x in dov]
        twin.draws = replace(twin.draws, deflection_error_arcsec=(data[0] - s.xi_arcsec, data[1] - s.eta_arcsec))
    if isinstance(bias, str) and bias == "drawn":
        return twin
    if isinstance(bias, str) and bias == "paper":
        rho, tau = paper_field_bias_arcsec(twin, site=CHANGCHUN, data_error=paper_data_error)
    else:
        try:
            rho, tau = (float(x) for x in bias)
        except (TypeError, ValueError):
            raise ValueError(f"bias must be 'paper', 'drawn' or (rho, tau) arcsec, got {bias!r}") from None
    nominal = twin.nominal.inclinometer_bias_deg
    twin.true_device = twin.true_device.with_bias((nominal[0] + rho / 3600.0, nominal[1] + tau / 3600.0))
    twin.draws = replace(twin.draws, tilt_bias_deg=(rho / 3600.0, tau / 3600.0))
    return twin


def twin_settings(*, seed: int, device, budget, clock: str, faults, bias, site=None, true_dov=None,
                  dov=None) -> tuple[dict | None, dict]:
    """How a field twin is made, for session.json (so that ``--resume`` can make it again), and
    the files it names ({name: bytes}: a twin head or budget given as a Device or file, to be
    copied into the session folder). (None, {}) when it cannot be recorded (a Budget object).
    ``site``, ``true_dov`` and ``dov`` are recorded only when given (a session without them is
    the paper's site, as before)."""
    files: dict = {}
    rec = {"seed": int(seed), "clock": clock, "bias": bias if isinstance(bias, str) else [float(x) for x in bias],
           "faults": asdict(faults) if isinstance(faults, Faults) else dict(faults or {}), "device": None,
           "budget": None}
    for key, value in (("site", site), ("true_dov", true_dov), ("dov", dov)):
        if value is not None:
            rec[key] = [float(x) for x in value]
    if device is not None:
        import tomli_w

        from hil.device import load_device

        dev = device if isinstance(device, Device) else load_device(device)
        files[TWIN_DEVICE] = tomli_w.dumps(dev.to_dict()).encode("utf-8")
        rec["device"] = TWIN_DEVICE
    if budget is not None:
        if not isinstance(budget, (str, Path)):
            return None, {}
        files[TWIN_BUDGET] = read_regular(Path(budget), 4 << 20, "budget file")
        rec["budget"] = TWIN_BUDGET
    return rec, files


def run_twin_session(out, *, seed: int = 1, config: RunConfig | None = None, device=None, budget=None, clock: str = "fast",
                     faults=None, bias="paper", view=None, calibration=None, site=None, true_dov=None, dov=None,
                     **kwargs) -> RunResult:
    """A session from the paper's field twin (:func:`field_twin`), its truth recorded.

    calibration: a calibrated device (Device or file, e.g. from
    :func:`field.calibration_night.calibrate_field_head`) to solve with instead of the nominal
    one; the twin's head and world stay those of ``device`` and ``seed``. site, true_dov, dov:
    the twin's site, its true deflection and the deflection data (:func:`field_twin`)."""
    twin = field_twin(seed, device=device, budget=budget, clock=clock, faults=faults, bias=bias, site=site,
                      true_dov=true_dov, dov=dov)
    solve_with, device_file = solving_device(twin.nominal, calibration)
    made, files = twin_settings(seed=seed, device=device, budget=budget, clock=clock, faults=twin.faults, bias=bias,
                                site=site, true_dov=true_dov, dov=dov)
    return run_session(twin.devices(), out, device=solve_with, device_file=device_file, config=config,
                       site=twin.site_info(), reference=twin.reference_info(), truth_source=twin, view=view,
                       twin=made, twin_files=files, **kwargs)


def resume_twin_session(folder, *, view=None, config: RunConfig | None = None, **kwargs) -> RunResult:
    """Continue an interrupted twin session (``hil field run --resume``) with the same plan and
    the same twin: made again from session.json's ``field.twin`` (seed, bias, faults, head,
    budget, site and deflections), solved with the session's device file. A real-time twin goes
    on with the fast clock (its clock would start again at the night's beginning, before the
    recorded samples); the twin's fault counters start again. SessionError when the session is
    not a twin's."""
    folder = Path(folder)
    session = Session(folder)
    made = (session.meta.get("field") or {}).get("twin")
    if not isinstance(made, dict):
        raise SessionError("not a twin session (session.json has no 'field.twin'): resume a real head's session with "
                           "its device file (hil field run --resume FOLDER --device HEAD.toml)",
                           file=folder / SESSION_JSON, field="field.twin")
    head = session.resolve(made["device"], field="field.twin.device") if made.get("device") else None
    budget = session.resolve(made["budget"], field="field.twin.budget") if made.get("budget") else None
    bias = made.get("bias", "paper")
    twin = field_twin(int(made.get("seed", 1)), device=head, budget=budget, clock="fast",
                      faults=Faults.from_dict(made.get("faults") or {}),
                      bias=bias if isinstance(bias, str) else tuple(bias), site=made.get("site"),
                      true_dov=made.get("true_dov"), dov=made.get("dov"))
    return run_session(twin.devices(), folder, device=session.device(), truth_source=twin, view=view, config=config,
                       resume=True, **kwargs)

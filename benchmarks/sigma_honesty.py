"""Is the combined estimate's stated 1-sigma honest? Twin sessions over many seeds, scored.

``.venv/bin/python benchmarks/sigma_honesty.py [--seeds 1-30] [--samples 40] [--keep DIR] [--calibrated]``

Each seed is one session of the paper's field twin (``field.honesty.honesty_session``, which the
suite's test of the same claim runs too: the four-position plan, ``--samples`` in all, 4 x 10 by
default, no recording, no frames), solved with the nominal device (the calibration term is then
the budget's ``device.*`` sizes), or with ``--calibrated`` with that seed's own calibration night.
The summary's ``combined.normalised_errors`` is the signed true error over the stated sigma;
over n seeds its standard deviation should be 1 within the chi distribution's 2-sigma band
1 +- 2 / sqrt(2 (n - 1)) (``field.honesty.std_band``). A second table splits the true errors (astronomic, arcsec, east /
north / azimuth) into the shares the twin's recorded draws explain, through the same response
the sigma uses (:func:`field.uncertainty.combined_response`, its azimuth re-referred to the
combined vertical, d_A += tan(Phi) d_E, as :func:`field.uncertainty.combined_covariance` does): the
calibration (the true device, as the session.json ``truth.device`` records it, minus the device
the session was solved with) and the refraction model error (``truth.session_draws``); the
turntable encoder's error (each position's mean of the recorded encoder angle minus the true
table angle of samples.jsonl ``truth``, averaged over the positions: A0 = A - encoder takes it
with its sign turned); and what is left beside the random part the fixes' scatter gives (its
azimuth with the east part's tan(Phi) share);
last, the mean chi-square of the positions' residuals against the stated errors
(``combined.uncertainty.residual_check``) and how many sessions it rejects at 5 %.

``--keep DIR`` keeps the sessions (DIR/sNN) and reuses those already there, so the table can be
made again after a change of field/uncertainty.py without new sessions (the summary is made
again from each session's files). Prints the tables; exit code 0 when every ratio is in its band.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def seed_list(text: str) -> list[int]:
    """``1-30`` or ``1,2,5`` or a mix."""
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def score(folder: Path) -> dict:
    """The normalised errors of a session (summary made again from its files) and its true
    errors split by source: {ratio: (lat, lon, az), err, device, refraction, random: (E, N, A)}."""
    from calibration.model import camera_vector
    from field.honesty import normalised_ratios
    from field.summary import read_fixes, summarize
    from field.uncertainty import combined_response, session_systematics, star_pixels
    from hil.device import parse_device
    from hil.session import Session

    summary, _, _ = summarize(folder)
    comb = summary["combined"]
    lat, lon, az = ratio = normalised_ratios(summary)
    sg = comb["astronomic"]["sigma"]
    cos_lat = math.cos(math.radians(comb["astronomic"]["lat_deg"]))
    err = np.array([lon * sg["lon_arcsec"] * cos_lat, lat * sg["lat_arcsec"], az * sg["azimuth_arcsec"]])
    # the draws' shares, through the sigma's own response
    from field.plans import combine

    session = Session(folder)
    syst = session_systematics(session)
    recs = [r for r in read_fixes(folder / "fixes.jsonl") if r.get("ok")]
    ang = [r["astronomic"] for r in recs]
    c = combine([a["lat_deg"] for a in ang], [a["lon_deg"] for a in ang], [a["azimuth_deg"] for a in ang],
                [r["plan_turntable_deg"] for r in recs], [r.get("turntable_deg", np.nan) for r in recs])
    pinv = None if c.design is None else np.linalg.pinv(c.design[0])
    k, _, _, _ = combined_response(syst, c.positions, star_pixels([(r["plan_turntable_deg"], r["stars"]) for r in recs]), pinv)
    true = parse_device(session.truth["device"])
    dc = np.concatenate([camera_vector(t) - camera_vector(n) for t, n in zip(true.cameras, syst.device.cameras)])
    refr = float(session.truth["session_draws"]["refraction_error_arcsec"])
    rnd = comb["uncertainty"]["random_sigma_arcsec"]
    check = comb["uncertainty"].get("residual_check") or {}
    tan_lat = math.tan(math.radians(comb["astronomic"]["lat_deg"]))
    j = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [tan_lat, 0.0, 1.0]])   # d_A += tan(Phi) d_E
    enc: dict = {}
    for line in session.samples():
        if not line.refused and line.turntable_deg is not None and (line.truth or {}).get("turntable_deg") is not None:
            d = (line.turntable_deg - line.truth["turntable_deg"] + 180.0) % 360.0 - 180.0
            enc.setdefault(line.plan_turntable_deg, []).append(d * 3600.0)
    enc_a0 = -float(np.mean([np.mean(v) for v in enc.values()])) if enc else 0.0
    return {"ratio": ratio, "err": err, "device": j @ (k[:, : dc.size] @ dc),
            "chi2": (check.get("chi2", np.nan), check.get("dof", np.nan), check.get("p_value", np.nan)),
            "refraction": j @ (k[:, -1] * refr) if k.shape[1] > dc.size else np.zeros(3),
            "encoder": np.array([0.0, 0.0, enc_a0]),
            "random": np.array([rnd["east"], rnd["north"], math.hypot(rnd["azimuth0"], tan_lat * rnd["east"])])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="1-30")
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--keep", type=Path, default=None, help="keep (and reuse) the sessions in this folder")
    ap.add_argument("--calibrated", action="store_true", help="a calibration night per seed, solved with it")
    args = ap.parse_args(argv)
    from field.honesty import honesty_session, std_band

    seeds = seed_list(args.seeds)
    root = args.keep or Path(tempfile.mkdtemp(prefix="sigma-honesty-"))
    rows, t0 = [], time.time()
    for i, s in enumerate(seeds):
        folder = root / f"s{s:02d}"
        honesty_session(folder, s, args.samples, args.calibrated)
        rows.append(score(folder))
        print(f"  seed {s}: {i + 1}/{len(seeds)} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    n = len(rows)
    ratio = np.array([r["ratio"] for r in rows])
    lo, hi = std_band(n, 2.0)
    sd = ratio.std(axis=0, ddof=1)
    device = "calibrated (a night per seed)" if args.calibrated else "nominal (budget device.* sizes)"
    print(f"\nstd of true error / stated sigma, astronomic: {n} seeds ({args.seeds}), {args.samples} samples, "
          f"device {device}")
    print(f"{'':10s}{'std':>7s}{'mean':>7s}{'rms':>7s}   band (2 sigma)")
    ok = True
    for j, name in enumerate(("latitude", "longitude", "azimuth")):
        inside = lo <= sd[j] <= hi
        ok &= bool(inside)
        print(f"{name:10s}{sd[j]:7.2f}{ratio[:, j].mean():7.2f}{math.sqrt(np.mean(ratio[:, j] ** 2)):7.2f}   "
              f"[{lo:.2f}, {hi:.2f}] {'ok' if inside else 'OUT'}")

    def rms(key):
        return np.sqrt(np.mean(np.array([r[key] for r in rows]) ** 2, axis=0))

    left = np.sqrt(np.mean(np.array([r["err"] - r["device"] - r["refraction"] - r["encoder"] for r in rows]) ** 2, axis=0))
    print("\ntrue error split by the twin's draws (rms over seeds, arcsec)")
    print(f"{'':34s}{'east':>7s}{'north':>7s}{'azim.':>7s}")
    for label, v in (("true error", rms("err")), ("calibration (true - solved-with dev.)", rms("device")),
                     ("refraction model error", rms("refraction")), ("turntable encoder error", rms("encoder")),
                     ("left after the three", left),
                     ("stated random part (fixes' scatter)", rms("random"))):
        print(f"{label:37s}" + "".join(f"{x:7.3f}" for x in v))
    chi = np.array([r["chi2"] for r in rows], float)
    if np.isfinite(chi[:, 0]).any():
        print(f"\npositions' residual check (summary uncertainty.residual_check): chi2 mean {np.nanmean(chi[:, 0]):.2f} "
              f"for {np.nanmean(chi[:, 1]):.0f} dof, p < 0.05 in {int(np.sum(chi[:, 2] < 0.05))} of {n} sessions")
    print(f"\nsessions in {root}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

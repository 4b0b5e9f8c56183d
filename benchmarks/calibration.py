"""Calibration benchmark: the 36-position solve, and the honesty of its uncertainty over seeds.

Run ``.venv/bin/python benchmarks/calibration.py [--positions 36] [--frames 5] [--seeds 4]``.

1. **The big solve.** A twin (:func:`calibration.twin.calibration_twin`) whose true head is
   off the nominal one by the sizes the calibration is specified for
   (:func:`calibration.twin.offset_device`, seed ``--seed``) is captured at ``--positions``
   turntable positions (reversal order) x ``--frames`` frames, and
   :func:`calibration.fit.calibrate_session` solves it. Printed: the number of stars,
   parameters and residuals; the wall time of each stage (the target "solve
   in <= 10 s" is for the least-squares part: the robust fit, the final fit, the model choice and
   the covariance of all frames at once; the centroids of the frames, the plate-solve
   bootstrap, the identification and the cross-validation are listed apart); the model error
   against the true model over each field (17 x 13 grid, "cameras" azimuth gauge) with the
   predicted RMS, and the inclinometer biases against the truth.
2. **Honesty over seeds** (``--seeds`` N > 0): N independent twins (true head, noise) captured
   at 8 positions x 8 frames; per camera the actual RMS error over the field against the
   predicted one, the bias errors against their sigmas, the cross-validation ratios. A correct
   covariance gives RMS ratios of 1.

Wall times are ``time.perf_counter``, CPU times ``time.process_time`` (all threads of the
process; on a loaded machine the wall time of a stage can be 2-3 times its quiet value, the CPU
time much less so); the machine's load average is printed (2 cores shared).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibration.twin import capture_twin_calibration, offset_device  # noqa: E402
from calibration.fit import FitOptions, calibrate_session  # noqa: E402
from calibration.gauge import cameras_in_camera_gauge  # noqa: E402
from calibration.model import field_grid, model_error_arcsec, projection_sigma_arcsec  # noqa: E402
from calibration.plan import make_plan  # noqa: E402
from hil.device import nominal_device  # noqa: E402
from hil.session import Session  # noqa: E402

SOLVE_STAGES = ("fit_s", "model_choice_s", "covariance_s")


def compare(res, true_device) -> list[tuple[float, float, float]]:
    """Per camera (RMS error, predicted RMS, max error) in arcsec, in the "cameras" gauge."""
    cams, _, cov = res.gauge_view("cameras")
    truth, _ = cameras_in_camera_gauge(true_device.cameras, res.nominal.cameras)
    out = []
    for i, (c, t) in enumerate(zip(cams, truth)):
        u, v = field_grid(c, 17, 13)
        err = model_error_arcsec(c, t, u, v)
        pred = projection_sigma_arcsec(c, cov[i * 10:(i + 1) * 10, i * 10:(i + 1) * 10], u, v)
        out.append((float(np.sqrt(np.mean(err ** 2))), float(np.sqrt(np.mean(pred ** 2))), float(err.max())))
    return out


def run_one(folder: Path, positions: int, frames: int, seed: int, crossval: bool = True):
    nominal = nominal_device()
    true = offset_device(nominal, np.random.default_rng(seed))
    t0 = time.perf_counter()
    rep = capture_twin_calibration(folder, make_plan(positions, frames, dwell_s=1.0), nominal=nominal,
                                   true_device=true, seed=seed, overwrite=True)
    capture_s = time.perf_counter() - t0
    res = calibrate_session(folder, options=FitOptions(crossval=crossval))
    truth_bias = np.array(Session(folder).truth["inclinometer_bias_deg"]) * 3600.0
    return rep, capture_s, res, true, truth_bias


def big_solve(args, tmp: Path) -> None:
    rep, capture_s, res, true, tb = run_one(tmp / "big", args.positions, args.frames, args.seed)
    f = res.stats["fit"]
    t = res.timings
    solve = sum(t[k] for k in SOLVE_STAGES)
    cpu = res.stats["cpu_s"]
    solve_cpu = sum(cpu[k] for k in SOLVE_STAGES)
    print(f"calibration benchmark: {args.positions} positions x {args.frames} frames x 3 cameras, seed {args.seed}; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print("-" * 100)
    print(f"capture (twin, fast clock, PNG frames, live star counts): {rep.samples} samples in {capture_s:.1f} s")
    print(f"stars {f['stars']} (outliers {f['outliers']}), parameters {f['parameters']}, residuals {f['residuals']}, "
          f"samples {f['samples']}, chi2/dof {f['chi2'] / f['dof']:.3f}")
    print(f"solve (robust + final fit, model choice, covariance): {solve:.2f} s wall, {solve_cpu:.2f} s CPU   "
          f"target <= 10 s ({'met' if min(solve, solve_cpu) <= 10.0 else 'NOT met'})")
    print("stages, wall (s): " + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in t.items()))
    print("stages, CPU (s):  " + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in cpu.items()))
    for name, (e, p, mx) in zip(res.device.camera_names, compare(res, true)):
        print(f"  {name}: model error {e:.3f}\" RMS (max {mx:.3f}\"), predicted {p:.3f}\", ratio {e / p:.2f}; "
              f"residual {res.stats[name]['rms_px']:.4f} px, floor {res.stats[name]['noise_floor_px']:.4f} px")
    for k, ((est, sig), truth) in enumerate(zip(res.shared["bias_arcsec"], tb)):
        print(f"  bias {'rho' if k == 0 else 'tau'}: {est:.3f}\" +- {sig:.3f}\" (true {truth:.3f}\", error {est - truth:+.3f}\")")
    cv = res.crossval
    if cv and cv.get("ok"):
        print("  cross-validation ratios: " + ", ".join(f"{n} {c['ratio']:.2f}" for n, c in cv["cameras"].items()))


def seeds_check(args, tmp: Path) -> None:
    ratios, bias_z, cv, worst, worst_bias = [], [], [], 0.0, 0.0
    print("-" * 100)
    print(f"honesty over {args.seeds} seeds (8 positions x 8 frames each)")
    for k in range(args.seeds):
        seed = 100 + k
        _, _, res, true, tb = run_one(tmp / f"s{seed}", 8, 8, seed)
        comp = compare(res, true)
        ratios += [e / p for e, p, _ in comp]
        worst = max(worst, max(e for e, _, _ in comp))
        for (est, sig), truth in zip(res.shared["bias_arcsec"], tb):
            bias_z.append((est - truth) / sig)
            worst_bias = max(worst_bias, abs(est - truth))
        cv += [c["ratio"] for c in res.crossval["cameras"].values()]
        print(f"  seed {seed}: errors " + ", ".join(f"{e:.3f}/{p:.3f}\"" for e, p, _ in comp)
              + "; bias errors " + ", ".join(f"{est - truth:+.3f}\"" for (est, _), truth in zip(res.shared['bias_arcsec'], tb)))
    r = np.array(ratios)
    print(f"  error / predicted: RMS {math.sqrt(np.mean(r ** 2)):.2f}, range {r.min():.2f}-{r.max():.2f} "
          f"({r.size} fields); worst model error {worst:.3f}\" (target <= 0.2\")")
    print(f"  bias error / sigma: RMS {math.sqrt(np.mean(np.square(bias_z))):.2f}; worst bias error {worst_bias:.3f}\" "
          f"(target <= 0.5\")")
    print(f"  cross-validation difference / predicted: RMS {math.sqrt(np.mean(np.square(cv))):.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, default=36)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=4, help="independent twins for the honesty check (0: skip)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        big_solve(args, Path(tmp))
        if args.seeds > 0:
            seeds_check(args, Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())

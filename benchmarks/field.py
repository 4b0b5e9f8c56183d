"""Field runner benchmark: a 1000-sample twin session as fast as possible, and the schedule kept in
real time.

``.venv/bin/python benchmarks/field.py [--samples 1000] [--realtime-s 30] [--rate 1] [--keep DIR]``

0. The calibration night (``field.calibration_night.calibrate_field_head``, seed 1, 80
   samples on the pillar): capture and fit wall time, and the turn about Z_B left.
1. As fast as possible: ``field.runner.run_twin_session`` with the defaults (the paper's field
   world, seed 1, four-position plan, recording on, frames every 10th sample), solved with that
   calibration as ``make demo`` does. Prints the wall time (target <= 120 s for 1000 samples),
   ms per sample, process CPU, the size of session.rrd (target <= 300 MB) and of the session
   folder, and the combined estimate's errors (targets 40 m and 1.5").
2. Real time: the twin's world clock running with the computer's (``clock="realtime"``) at
   ``--rate`` Hz for ``--realtime-s`` seconds, single position (no table moves); every
   trigger's lateness against its scheduled instant. Prints p50 / p99 / max (target p99 <= 20 ms).

Exit code 0 when every target is met, 1 otherwise.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from field.calibration_night import calibrate_field_head  # noqa: E402
from field.runner import RunConfig, run_twin_session  # noqa: E402


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def calibration_night(out: Path) -> dict:
    """The calibration night: wall time of the capture and the fit, what it left."""
    t0 = time.perf_counter()
    night = calibrate_field_head(out, seed=1)
    t = night.truth
    return {"wall_s": time.perf_counter() - t0, "capture_s": night.capture.elapsed_s, "samples": night.capture.samples,
            "before": t["nominal_vs_true_arcsec"]["azimuth"], "after": t["calibrated_vs_true_arcsec"]["azimuth"],
            "device_file": night.device_file}


def fast_session(out: Path, samples: int, calibration=None) -> dict:
    """The as-fast-as-possible session: wall, CPU and size figures."""
    c0, t0 = time.process_time(), time.perf_counter()
    res = run_twin_session(out, seed=1, config=RunConfig(samples=samples), calibration=calibration)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    e = res.summary["combined"]["errors"]
    return {"samples": res.recorded, "solved": res.solved, "wall_s": wall, "run_s": res.elapsed_s,
            "ms_per_sample": 1e3 * wall / max(samples, 1), "cpu_s": cpu,
            "rrd_mb": (out / "session.rrd").stat().st_size / 1e6, "folder_gb": folder_bytes(out) / 1e9,
            "position_m": e["geodetic_position_m"], "azimuth_arcsec": e["geodetic_azimuth0_arcsec"]}


def realtime_session(out: Path, seconds: float, rate: float) -> dict:
    """The real-time session: trigger lateness (ms)."""
    n = max(int(round(seconds * rate)), 2)
    res = run_twin_session(out, seed=1, clock="realtime",
                           config=RunConfig(samples=n, plan="single", rate_hz=rate, overwrite=True))
    return {"samples": res.recorded, "elapsed_s": res.elapsed_s, **res.lateness_stats()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--realtime-s", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--keep", type=Path, default=None, help="keep the sessions in this folder")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="field-bench-")) if args.keep is None else args.keep
    ok = True
    try:
        c = calibration_night(tmp / "calibration")
        print(f"calibration night, {c['samples']} samples on the pillar: {c['wall_s']:.1f} s "
              f"(capture {c['capture_s']:.1f} s); turn about Z_B {c['before']:+.2f}\" nominal, {c['after']:+.2f}\" calibrated")
        f = fast_session(tmp / "fast", args.samples, c["device_file"])
        target = 120.0 * args.samples / 1000.0
        ok &= f["wall_s"] <= target and f["rrd_mb"] <= 300.0
        ok &= f["position_m"] <= 40.0 and f["azimuth_arcsec"] <= 1.5
        print(f"field session, {f['samples']} samples as fast as possible (twin, four positions, recording on)")
        print(f"  wall {f['wall_s']:.1f} s (target <= {target:.0f} s: {'met' if f['wall_s'] <= target else 'NOT met'}); "
              f"{f['ms_per_sample']:.1f} ms a sample; process CPU {f['cpu_s']:.1f} s")
        print(f"  session.rrd {f['rrd_mb']:.1f} MB (target <= 300 MB: {'met' if f['rrd_mb'] <= 300 else 'NOT met'}); "
              f"session folder {f['folder_gb']:.2f} GB")
        print(f"  solved {f['solved']}; combined estimate: position {f['position_m']:.1f} m, "
              f"azimuth {f['azimuth_arcsec']:.2f}\" (targets 40 m, 1.5\")")
        shutil.rmtree(tmp / "fast", ignore_errors=True) if args.keep is None else None
        r = realtime_session(tmp / "realtime", args.realtime_s, args.rate)
        ok &= r["p99_ms"] <= 20.0
        print(f"real time at {args.rate:g} Hz, {r['samples']} samples in {r['elapsed_s']:.1f} s")
        print(f"  trigger lateness p50 {r['p50_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms (target <= 20 ms: "
              f"{'met' if r['p99_ms'] <= 20 else 'NOT met'}), max {r['max_ms']:.2f} ms")
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""Field runner benchmark: a 1000-sample twin session as fast as possible, and the schedule kept in
real time.

``.venv/bin/python benchmarks/field.py [--samples 1000] [--realtime-s 30] [--rate 1] [--keep DIR]``

0. The calibration night (``field.calibration_night.calibrate_field_head``, seed 1, 80
   samples on the pillar): capture and fit wall time, and the turn about Z_B left.
1. As fast as possible: ``field.twin.run_twin_session`` with the defaults (the paper's field
   world, seed 1, four-position plan, recording on, frames every 10th sample), solved with that
   calibration as ``make demo`` does. The wall time of the whole call (target <= 120 s for 1000
   samples, scaled to ``--samples``: the figure tests/field/test_field_recording.py used to assert),
   ms per sample, process CPU, the summary's share of it (the record book reads the whole
   recording back), the size of session.rrd (target <= 300 MB) and of the session folder, and
   the combined estimate's errors (targets 40 m and 1.5").
2. Real time: the twin's world clock running with the computer's (``clock="realtime"``) at
   ``--rate`` Hz for ``--realtime-s`` seconds, single position (no table moves); every
   trigger's lateness against its scheduled instant. Prints p50 / p99 / max (target p99 <= 20 ms).
3. Ctrl-C: a fast session stopped at its 20th sample (a stop request, as SIGINT makes it);
   the time from the request to run_session's return, the samples in flight written and solved
   and the summary written (no target: what an operator waits for).

Prints one table, the target beside each figure. Exit code 0 when every target is met, 1
otherwise.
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
from field.runner import RunConfig  # noqa: E402
from field.twin import run_twin_session  # noqa: E402


def row(name: str, value: str, target: str = "") -> None:
    print(f"  {name:44s} {value:>22s}   {target}")


def met(ok: bool) -> str:
    return "met" if ok else "NOT met"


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
    from field.summary import write_summary

    c0, t0 = time.process_time(), time.perf_counter()
    res = run_twin_session(out, seed=1, config=RunConfig(samples=samples), calibration=calibration)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    t1 = time.perf_counter()
    write_summary(out)  # what the end of the run spent on it
    summary_s = time.perf_counter() - t1
    e = res.summary["combined"]["errors"]
    return {"samples": res.recorded, "solved": res.solved, "wall_s": wall, "run_s": res.elapsed_s,
            "summary_s": summary_s, "exit": res.exit_code(),
            "ms_per_sample": 1e3 * wall / max(samples, 1), "cpu_s": cpu,
            "rrd_mb": (out / "session.rrd").stat().st_size / 1e6, "folder_gb": folder_bytes(out) / 1e9,
            "position_m": e["geodetic_position_m"], "azimuth_arcsec": e["geodetic_azimuth0_arcsec"]}


def realtime_session(out: Path, seconds: float, rate: float) -> dict:
    """The real-time session: trigger lateness (ms)."""
    n = max(int(round(seconds * rate)), 2)
    res = run_twin_session(out, seed=1, clock="realtime",
                           config=RunConfig(samples=n, plan="single", rate_hz=rate, overwrite=True))
    return {"samples": res.recorded, "elapsed_s": res.elapsed_s, **res.lateness_stats()}


def ctrl_c(out: Path) -> dict:
    """A fast session stopped at its 20th sample: request to return (s), what was written."""
    marks = {}

    def stop(result, line, fix):
        if line["sample"] == 19:
            marks["t"] = time.perf_counter()
            raise KeyboardInterrupt  # the runner takes it as a Ctrl-C (a stop request)

    res = run_twin_session(out, seed=1, on_sample=stop, config=RunConfig(samples=200, plan="single"))
    return {"stop_s": time.perf_counter() - marks["t"], "recorded": res.recorded, "solved": res.solved,
            "summary": res.summary is not None and res.summary["samples_recorded"] == res.recorded}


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
        f = fast_session(tmp / "fast", args.samples, c["device_file"])
        shutil.rmtree(tmp / "fast", ignore_errors=True) if args.keep is None else None
        r = realtime_session(tmp / "realtime", args.realtime_s, args.rate)
        k = ctrl_c(tmp / "ctrl-c")
        target = 120.0 * args.samples / 1000.0
        checks = {"wall": f["wall_s"] <= target, "rrd": f["rrd_mb"] <= 300.0, "position": f["position_m"] <= 40.0,
                  "azimuth": f["azimuth_arcsec"] <= 1.5, "lateness": r["p99_ms"] <= 20.0}
        ok = all(checks.values())
        print(f"field benchmark (seed 1; {args.samples} samples as fast as possible; real time {args.realtime_s:g} s "
              f"at {args.rate:g} Hz)")
        print("-" * 100)
        print("calibration night (the twin's head on the surveyed pillar)")
        row(f"{c['samples']} samples: wall (capture)", f"{c['wall_s']:.1f} s ({c['capture_s']:.1f} s)")
        row("turn about Z_B: nominal / calibrated", f"{c['before']:+.2f}\" / {c['after']:+.2f}\"")
        print("field session as fast as possible (twin, four positions, recording on)")
        row(f"{f['samples']} samples: wall of run_twin_session", f"{f['wall_s']:.1f} s",
            f"target <= {target:.0f} s ({met(checks['wall'])})")
        row("ms a sample / process CPU", f"{f['ms_per_sample']:.1f} ms / {f['cpu_s']:.1f} s")
        row("summary with the record book (again, alone)", f"{f['summary_s']:.1f} s")
        row("session.rrd", f"{f['rrd_mb']:.1f} MB", f"target <= 300 MB ({met(checks['rrd'])})")
        row("session folder", f"{f['folder_gb']:.2f} GB")
        row("solved / exit code", f"{f['solved']} / {f['exit']}")
        row("combined estimate: position", f"{f['position_m']:.1f} m", f"target <= 40 m ({met(checks['position'])})")
        row("combined estimate: azimuth", f"{f['azimuth_arcsec']:.2f}\"",
            f"target <= 1.5\" ({met(checks['azimuth'])})")
        print(f"real time at {args.rate:g} Hz")
        row(f"{r['samples']} samples in", f"{r['elapsed_s']:.1f} s")
        row("trigger lateness p50 / p99 / max", f"{r['p50_ms']:.2f} / {r['p99_ms']:.2f} / {r['max_ms']:.2f} ms",
            f"target p99 <= 20 ms ({met(checks['lateness'])})")
        print("Ctrl-C at the 20th sample of a fast session")
        row("stop request to return (in flight written)", f"{k['stop_s']:.1f} s",
            f"{k['recorded']} recorded, {k['solved']} solved, summary {'written' if k['summary'] else 'MISSING'}")
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

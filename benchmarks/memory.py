"""Memory of a long field run and of its replay: resident set size after 100 and after N samples.

``.venv/bin/python benchmarks/memory.py [--samples 1000] [--keep DIR] [--session DIR]``

1. ``hil field run --mock --samples N --no-live --out DIR`` (the twin, the defaults: recording
   on, frames every 10th sample).
2. ``hil field replay DIR`` (one process) on that session.

Each command runs as a child process; this script reads its ``VmRSS`` (resident now) and
``VmHWM`` (the peak so far) from ``/proc/PID/status`` every 0.1 s, and counts the lines of the
file it writes (samples.jsonl, replay/fixes.jsonl). The RSS is noted when the count first
reaches 100 and when it reaches N (every sample solved and written, before the summary), and
the peak at the end (with the summary, which reads the recording back). Bounded memory means
the RSS at N is about the RSS at 100: growth per 1000 samples is printed beside them.
``--session DIR`` replays an existing session instead of running one; ``--no-replay`` only
runs; ``--run-option=--no-recording`` (repeatable) passes an option to the run. Linux only (/proc).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _status_kib(pid: int) -> dict:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    out[line.split(":")[0]] = int(line.split()[1])
    except OSError:
        pass
    return out


def _lines(path: Path) -> int:
    try:
        with open(path, "rb") as fh:
            return fh.read().count(b"\n")
    except OSError:
        return 0


def watch(cmd: list[str], counted: Path, n: int, marks=(100,)) -> dict:
    """Run ``cmd``; the RSS (MiB) when ``counted`` first has each of ``marks`` and ``n`` lines,
    the peak (VmHWM) and the wall time."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    got: dict = {}
    peak = 0
    while proc.poll() is None:
        st = _status_kib(proc.pid)
        peak = max(peak, st.get("VmHWM", 0))
        k = _lines(counted)
        for m in (*marks, n):
            if m not in got and k >= m and "VmRSS" in st:
                got[m] = st["VmRSS"] / 1024
        time.sleep(0.1)
    err = proc.stderr.read().decode(errors="replace")
    if proc.returncode not in (0, 1):
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {err[-2000:]}")
    return {"rss_mib": got, "peak_mib": peak / 1024, "wall_s": time.perf_counter() - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--keep", type=Path, help="Keep the session in this folder (default: a temporary one).")
    ap.add_argument("--session", type=Path, help="Replay this session instead of running one.")
    ap.add_argument("--no-replay", action="store_true", help="Only the field run.")
    ap.add_argument("--run-option", action="append", default=[],
                    help="An extra option of hil field run (repeatable), e.g. --run-option=--no-recording.")
    args = ap.parse_args(argv)
    hil = [sys.executable, "-m", "hil.cli"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if args.session:
            folder = args.session
            n = _lines(folder / "samples.jsonl")
        else:
            folder, n = args.keep or Path(tmp) / "night", args.samples
            run = watch(hil + ["field", "run", "--mock", "--samples", str(n), "--no-live", "--out", str(folder),
                               *args.run_option], folder / "samples.jsonl", n)
            rows.append((" ".join(["hil field run --mock", *args.run_option]), run))
        if not args.no_replay:
            rep = watch(hil + ["field", "replay", str(folder)], folder / "replay" / "fixes.jsonl", n)
            rows.append(("hil field replay", rep))
    print(f"{'command':36} {'RSS@100 MiB':>12} {f'RSS@{n} MiB':>13} {'growth/1000':>12} {'peak MiB':>9} {'wall s':>7}")
    for name, r in rows:
        a, b = r["rss_mib"].get(100, float("nan")), r["rss_mib"].get(n, float("nan"))
        growth = (b - a) / max(n - 100, 1) * 1000
        print(f"{name:36} {a:12.1f} {b:13.1f} {growth:12.1f} {r['peak_mib']:9.1f} {r['wall_s']:7.1f}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    sys.exit(main())

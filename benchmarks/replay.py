"""Replay speed: samples per second of ``hil solve`` on one process, two worker processes and an
existing Dask cluster, the records compared.

``.venv/bin/python benchmarks/replay.py [--session DIR | --samples 300] [--workers 2] [--repeat 1]``

The session: ``--session DIR`` (e.g. the 1000-sample night ``benchmarks/memory.py --keep DIR``
leaves), else a twin session of ``--samples`` samples made first (four-position plan, no
recording). Each row re-solves every sample with :func:`hil.replay.solve_sessions`:

* ``1 process``: in this process, sample after sample (what ``hil solve`` does by default);
* ``N workers``: ``--workers N``: a LocalCluster of N processes started, used and closed inside
  the timing (start-up and each worker's Solver included);
* ``scheduler``: ``--scheduler tcp://127.0.0.1:PORT``: a LocalCluster of N processes started
  before the timing, as an existing cluster is (each worker's Solver is built inside it).

Samples per second is the number of samples over the wall time of the whole call. Each row
says whether its records equal the one-process records (JSON text without ``timings_ms``) and
how many chunks were solved again from the exact state (hil.replay). On a machine with two
cores, two workers cannot give more than twice one process, less what the machine's other work
takes.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.replay import ReplayStats, solve_sessions  # noqa: E402


def _records(folder, **kwargs):
    stats = ReplayStats()
    t0 = time.perf_counter()
    recs = [json.dumps({k: v for k, v in fix.record().items() if k != "timings_ms"}, sort_keys=True)
            for _, _, fix in solve_sessions([folder], stats=stats, **kwargs)]
    return recs, time.perf_counter() - t0, stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    from distributed import LocalCluster

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.session
        if folder is None:
            from field.runner import RunConfig
            from field.twin import run_twin_session

            folder = Path(tmp) / "night"
            run_twin_session(folder, seed=1, config=RunConfig(samples=args.samples, recording=False))
        rows = []
        ref, dt, st = _records(folder)
        rows.append(("1 process", len(ref), dt, True, st))
        recs, dt, st = _records(folder, workers=args.workers)
        rows.append((f"{args.workers} workers", len(recs), dt, recs == ref, st))
        with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None, silence_logs=logging.ERROR) as cluster:
            recs, dt, st = _records(folder, scheduler=cluster.scheduler_address)
        rows.append((f"scheduler ({args.workers} workers)", len(recs), dt, recs == ref, st))
    print(f"session: {folder if args.session else f'twin, {args.samples} samples'}; cores: {os.cpu_count()}")
    print(f"{'path':24} {'samples':>7} {'wall s':>7} {'samples/s':>9} {'speed-up':>8} {'same records':>12} "
          f"{'chunks (again)':>14}")
    base = rows[0][1] / rows[0][2]
    for name, n, dt, same, st in rows:
        chunks = f"{st.chunks} ({st.resolved_again})" if st.chunks else "-"
        print(f"{name:24} {n:7d} {dt:7.1f} {n / dt:9.1f} {n / dt / base:8.2f} {'yes' if same else 'NO':>12} "
              f"{chunks:>14}")
    return 0 if all(r[3] for r in rows) else 1


if __name__ == "__main__":
    os.environ.setdefault("MPLBACKEND", "Agg")
    sys.exit(main())

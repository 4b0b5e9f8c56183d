"""Session storage benchmark: bytes per sample and replay speed of each frame-retention policy.

``.venv/bin/python benchmarks/storage.py [--samples 200] [--full-every 100] [--seed 1] [--keep DIR]``

For each policy (``full``, ``stamps``, ``none``; docs/formats.md "Frame retention") one twin
session (``field.twin.run_twin_session``: the paper's field world, four-position plan, no
recording) of ``--samples`` samples is recorded, then re-solved with ``hil.resolve.solve_session``
(what ``hil solve`` and ``hil field replay`` run). Printed per policy:

* bytes per sample: the frames folder, samples.jsonl and fixes.jsonl over the samples (the
  Rerun recording is left out: it is optional and its own figure is in benchmarks/field.py);
* for ``stamps`` also the mean stamps file and the mean full-frame sample, and the night's
  size at steady state, ``stamps file + full sample / N + lines``;
* an 8-hour night at 1 Hz (28,800 samples), with the 5 GB target beside it;
* replay samples per second (one process, frames read from disk) and how many re-solved fixes
  agree with the full policy's to 0.01" with the same identifications.

``--samples`` should be a multiple of ``--full-every`` so the full samples come in their share.
Exit code 0 when the default policy (stamps) meets the 5 GB target.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from field.runner import RunConfig  # noqa: E402
from field.twin import run_twin_session  # noqa: E402
from hil.resolve import solve_session  # noqa: E402
from hil.stamps import FULL_EVERY  # noqa: E402

NIGHT = 28_800
TARGET = 5e9
TOL_ARCSEC = 0.01


def _size(folder: Path) -> tuple[int, int, int]:
    """(frames bytes, line and fix record bytes, samples)."""
    frames = sum(p.stat().st_size for p in (folder / "frames").iterdir())
    records = sum((folder / n).stat().st_size for n in ("samples.jsonl", "fixes.jsonl"))
    n = sum(1 for _ in open(folder / "samples.jsonl"))
    return frames, records, n


def _agree(a, b) -> bool:
    if not (a.ok and b.ok):
        return a.ok == b.ok
    d = max(abs(a.lat_deg - b.lat_deg), abs(a.lon_deg - b.lon_deg) * math.cos(math.radians(a.lat_deg)),
            abs(a.azimuth_deg - b.azimuth_deg)) * 3600.0
    return d <= TOL_ARCSEC and [(s["camera"], s["hip"]) for s in a.stars] == [(s["camera"], s["hip"]) for s in b.stars]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--full-every", type=int, default=FULL_EVERY)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None, help="Keep the sessions in this folder.")
    args = ap.parse_args(argv)
    root = args.keep or Path(tempfile.mkdtemp(prefix="hil-storage-"))
    rows, fixes = [], {}
    try:
        for policy in ("full", "stamps", "none"):
            folder = root / policy
            t = time.perf_counter()
            run_twin_session(folder, seed=args.seed, config=RunConfig(samples=args.samples, frames=policy,
                                                                      full_every=args.full_every, recording=False,
                                                                      overwrite=True))
            t_run = time.perf_counter() - t
            frames, records, n = _size(folder)
            t = time.perf_counter()
            fixes[policy] = list(solve_session(folder))
            t_replay = time.perf_counter() - t
            per = (frames + records) / n
            steady = per
            extra = ""
            if policy == "stamps":
                st = [p.stat().st_size for p in (folder / "frames").glob("*_stamps.fits")]
                full = [p.stat().st_size for p in (folder / "frames").glob("*.png")]
                n_full = len({p.name[:6] for p in (folder / "frames").glob("*.png")})
                mean_st = sum(st) / max(len(st), 1)
                mean_full = sum(full) / max(n_full, 1)
                steady = mean_st + mean_full / args.full_every + records / n
                extra = (f"stamps file {mean_st / 1e3:.1f} kB ({len(st)} samples), full sample {mean_full / 1e3:.0f} kB "
                         f"({n_full} samples), steady state {steady / 1e3:.1f} kB a sample")
            ok = sum(f.ok for f in fixes[policy])
            rows.append((policy, per, steady, n / t_replay, ok, n, t_run, extra))
        print(f"\n{'policy':8} {'kB/sample':>10} {'night GB':>9} {'target GB':>9} {'replay /s':>10} "
              f"{'solved':>8} {'= full':>7}")
        met = True
        for policy, per, steady, rate, ok, n, t_run, extra in rows:
            agree = sum(_agree(a, b) for a, b in zip(fixes["full"], fixes[policy]))
            night = steady * NIGHT / 1e9
            if policy == "stamps":
                met = night <= TARGET / 1e9
            print(f"{policy:8} {per / 1e3:10.1f} {night:9.2f} {TARGET / 1e9:9.1f} {rate:10.1f} {ok:>4}/{n:<3} "
                  f"{agree:>4}/{n:<3}" + (f"\n         {extra}" if extra else ""))
        print(f"\nnight: {NIGHT} samples at 1 Hz (8 h); 'night GB' from the steady-state size a sample; "
              f"'= full': re-solved fixes within {TOL_ARCSEC}\" of the full policy's, same identifications.")
        return 0 if met else 1
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())

"""Speed of the measurement core's building blocks, each figure beside its target.

``.venv/bin/python benchmarks/core_speed.py [--repeat 5] [--frames 500]`` prints a table. These
targets used to be asserted in unit tests (tests/core/test_apparent.py, tests/core/test_iers.py,
tests/core/test_platesolve.py, tests/core/test_identify.py), where a busy machine made them fail
although the code was right; the tests now assert what the
code does (a cache hit is the same object, a database is read and not rebuilt), and the speed
is measured here. One process pinned to one core (Linux); each figure is the median of
``--repeat`` runs (the first, warm-up run not counted).

Rows (targets as the tests stated them, for a shared 2-core machine):

* apparent places (hil.apparent): ``ApparentSky.cirs_unit`` of the whole Hipparcos-2 catalogue
  (118 k stars, the expensive once-a-minute part) <= 2 s; ``itrs_unit`` of 200 stars at a site
  (the per-sample part, CIRS cache valid) <= 20 ms;
* IERS table (hil.iers): parse of a fresh copy of finals2000A.all (~20000 lines) <= 1 s; the
  same path again (served from the per-path cache) <= 10 ms;
* plate solving (hil.platesolve): each of the eight real ESA tetra3 frames (tests/shared_data.py, when
  present) solved alone, field 9-14 deg, <= 5 s; the pattern database read from its disk cache
  <= 1 s, for the 9-14 deg range and for the default 2-30 deg range (when cached);
* star identification (hil.starindex, hil.identify), on the simulated frames of
  tests/core/test_identify.py (its simulator, the same error model and seeds): the pair index of the
  Hp <= 7.5 catalogue built without a cache <= 30 s and read from its cache file <= 1 s;
  lost-in-space identification median CPU time (``time.process_time``) per frame over
  ``--frames`` random pointings <= 20 ms; tracking with three stars (prior 0.5 deg off) and with
  two (priors 0.05 and 0.5 deg off) <= 3 ms median CPU per frame. Those figures are medians over
  the frames (one run).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROWS: list[tuple[str, float, float, str]] = []  # (label, seconds, target seconds, note)


def pin_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned"


def median_time(fn, repeat: int) -> float:
    """Median wall seconds of ``repeat`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def row(label: str, seconds: float, target_s: float, note: str = "") -> None:
    ROWS.append((label, seconds, target_s, note))


def bench_apparent(repeat: int) -> None:
    from hil.apparent import ApparentSky
    from hil.catalog import load_catalog
    from hil.iers import EarthOrientation

    cat = load_catalog()
    eop = EarthOrientation()
    # a new sky each call: cirs_unit caches per instant, and the cache is what is timed below
    row("cirs_unit, whole catalogue (%d stars)" % len(cat.ra),
        median_time(lambda: ApparentSky(cat.ra, cat.dec, cat.pmra, cat.pmdec, cat.plx, eop).cirs_unit(
            (2461389.5, 0.25)), repeat), 2.0)
    sky = ApparentSky(cat.ra, cat.dec, cat.pmra, cat.pmdec, cat.plx, eop)
    sky.cirs_unit((2461389.5, 0.25))
    idx = list(range(200))
    k = iter(range(10 ** 9))
    row("itrs_unit, 200 stars at a site (cache valid)",
        median_time(lambda: sky.itrs_unit((2461389.5, 0.25 + next(k) / 86400.0), site=(0.765, 2.19, 201.0),
                                          index=idx), max(repeat, 20)), 0.020)


def bench_iers(repeat: int) -> None:
    from hil.iers import EarthOrientation, default_finals_path

    src = default_finals_path()
    with tempfile.TemporaryDirectory() as tmp:
        copies = [Path(tmp) / f"finals{i}.all" for i in range(repeat + 1)]
        for c in copies:
            shutil.copyfile(src, c)
        it = iter(copies)
        row("finals2000A parse (fresh path)", median_time(lambda: EarthOrientation(next(it)), repeat), 1.0)
        EarthOrientation(copies[0])
        row("finals2000A again (per-path cache)", median_time(lambda: EarthOrientation(copies[0]), repeat), 0.010)


def bench_platesolve(repeat: int) -> None:
    import tifffile

    from hil import platesolve as ps

    tests = Path(__file__).resolve().parents[1] / "tests"
    sys.path.insert(0, str(tests))
    from shared_data import TETRA3_DIR  # noqa: E402

    fov = (9.0, 14.0)
    ps.load_database(fov, progress=None)  # built once if not cached (not timed)
    row("pattern database 9-14 deg from disk", median_time(lambda: ps.PatternDatabase.load(ps.database_path(fov)),
                                                           repeat), 1.0)
    big = ps.database_path(ps.DEFAULT_FOV_RANGE_DEG)
    if big.exists():
        row("pattern database 2-30 deg from disk", median_time(lambda: ps.PatternDatabase.load(big), repeat), 1.0)
    else:
        row("pattern database 2-30 deg from disk", float("nan"), 1.0, "not cached: skipped")
    frames = sorted(TETRA3_DIR.glob("*.tiff")) if TETRA3_DIR.is_dir() else []
    if not frames:
        row("plate solve, real 11.4 deg frame", float("nan"), 5.0, f"no frames in {TETRA3_DIR.name}: skipped")
    for path in frames:
        img = tifffile.imread(path)
        row(f"plate solve {path.name[18:-10]}", median_time(lambda: ps.plate_solve(img, fov), repeat), 5.0)


def _test_module(name: str):
    """Import tests/**/NAME.py (wherever the tests folder keeps it) for its simulator."""
    import importlib

    tests = Path(__file__).resolve().parents[1] / "tests"
    sys.path.insert(0, str(tests))  # the helpers it imports
    sys.path.insert(0, str(next(tests.rglob(f"{name}.py")).parent))
    return importlib.import_module(name)


def bench_identify(repeat: int, frames: int) -> None:
    import numpy as np

    from hil.catalog import load_catalog
    from hil.starindex import build_index, index_path, load_index, read_index

    ti = _test_module("test_identify")
    deg = ti.DEG
    cat = load_catalog().brighter_than(ti.MAG_INDEX)
    row(f"star index build, Hp <= {ti.MAG_INDEX} (no cache)",
        median_time(lambda: build_index(cat, ti.MAG_INDEX, ti.MAX_SEP), max(1, repeat // 2)), 30.0)
    index = load_index(cat, ti.MAG_INDEX, ti.MAX_SEP)
    row("star index read from its cache file", median_time(lambda: read_index(index_path(index.key)), repeat), 1.0)
    sky = (cat, index, ti.apparent_like(cat, np.random.default_rng(7)))
    _, times, _ = ti.run_lost_in_space(sky, frames, seed=1)
    row(f"lost-in-space identification, median CPU ({frames} frames)", float(np.median(times)), 0.020)
    for n_stars, err_deg, seed in ((3, 0.5, 2), (2, 0.05, 4), (2, 0.5, 4)):
        _, times = ti.run_tracking(sky, frames, seed=seed, n_stars=n_stars, prior_err_rad=err_deg * deg)
        row(f"tracking, {n_stars} stars, prior {err_deg:g} deg off, median CPU", float(np.median(times)), 0.003)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per row (median; default 5)")
    ap.add_argument("--frames", type=int, default=500,
                    help="simulated frames per identification row (median CPU time; default 500)")
    args = ap.parse_args(argv)
    note = pin_one_core()
    bench_apparent(args.repeat)
    bench_iers(args.repeat)
    bench_platesolve(args.repeat)
    bench_identify(args.repeat, args.frames)
    print(f"core speed benchmark: median of {args.repeat} runs, {note}, load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} CPUs")
    print("-" * 100)
    print(f"  {'what':56} {'measured':>12} {'target':>12}")
    missed = 0
    for label, s, target, extra in ROWS:
        if s != s:  # NaN: skipped
            print(f"  {label:56} {'-':>12} {'<= ' + _fmt(target):>12}   {extra}")
            continue
        ok = s <= target
        missed += not ok
        print(f"  {label:56} {_fmt(s):>12} {'<= ' + _fmt(target):>12}   {'met' if ok else 'MISSED'} {extra}")
    return 1 if missed else 0


def _fmt(seconds: float) -> str:
    return f"{seconds * 1e3:.2f} ms" if seconds < 1.0 else f"{seconds:.2f} s"


if __name__ == "__main__":
    raise SystemExit(main())

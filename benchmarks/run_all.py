"""Run every benchmark of the suite, one after the other, each printing its table.

``.venv/bin/python benchmarks/run_all.py [--quick]``: solve (against tetra3rs and cedar-solve),
twin (render and capture), Monte Carlo (trials per second), calibration (the 36-position solve),
field (a 1000-sample session, real-time lateness, recording size) and core_speed (apparent
places, IERS table, plate solving, star identification: speed targets that unit tests no longer
assert). Each runs in its own process so that its CPU pinning and memory stay its own.
``--quick`` uses small sizes.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
QUICK = {"solve.py": ["--n", "10"], "twin.py": ["--samples", "100"], "field.py": ["--samples", "200", "--realtime-s", "10"],
         "core_speed.py": ["--repeat", "2", "--frames", "100"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    args = ap.parse_args(argv)
    rc = 0
    for script in ("solve.py", "twin.py", "montecarlo.py", "calibration.py", "field.py", "core_speed.py"):
        path = HERE / script
        if not path.exists():
            continue
        print("=" * 100, flush=True)
        extra = QUICK.get(script, []) if args.quick else []
        rc |= subprocess.call([sys.executable, str(path), *extra])
    return rc


if __name__ == "__main__":
    raise SystemExit(main())

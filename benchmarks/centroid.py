"""Centroiding benchmark: full-frame and tracking centroids against tetra3rs and the floor.

Run ``.venv/bin/python benchmarks/centroid.py [--n 30] [--repeat 5]``; prints a table.

``n`` random scenes are rendered as in benchmarks/solve.py (tests/skyref.py: three 1024x768
16-bit frames a sample at the normal signal level, stars to V 7.0). On those frames, in one
loop over the samples, one process pinned to one core, each figure the fastest of ``--repeat``
calls (the machine is shared: the minimum is the figure least disturbed by other work), wall
times in ms:

* full frame, one frame a call: :func:`hil.centroid.extract_centroids`, per frame;
* full frame, three frames a call: :func:`hil.centroid.extract_centroids_many` (as the solver
  calls it), per frame;
* tetra3rs's ``extract_centroids(threads=1)`` on the same frame (the peer it is measured against; the optional
  ``bench`` extra);
* tracking, three frames a call: :func:`hil.centroid.extract_centroids_near_many` with the 12
  brightest rendered stars of each camera as predictions, moved by 0.5 px, radius 19 px (what
  the solver asks for with a prior of sigma 0.01 deg: 3 sigma plus 12 px);
* the physical floor: one numpy reduction (``sum``) over the same frame(s), and each figure's
  ratio to it.

``--save FILE.npz`` writes every centroid field of every frame (full frame and tracking);
``--compare FILE.npz`` compares this run's with a saved one, field by field, and prints the
largest difference (run one with the code before a change and one after). ``--code DIR``
imports ``hil`` from DIR (e.g. ``git archive <commit> hil | tar -x -C DIR``) instead of the
installed project, for a back-to-back pair "before / after" on the same machine state.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

TRACK_WINDOWS = 12      # SolverOptions.tracking_max_windows
TRACK_RADIUS_PX = 19.0  # 3 x 0.01 deg x ~227 px/deg + SolverOptions.tracking_radius_px (12)
TRACK_OFFSET_PX = 0.5
FIELDS = ("u", "v", "sigma_u", "sigma_v", "flux", "peak", "background", "noise", "snr",
          "significance", "psf_sigma", "npix", "nsat", "saturated", "prediction")


def use_code(folder: str) -> None:
    """Import ``hil`` from ``folder`` instead of the installed (editable) project."""
    import importlib.abc
    import importlib.machinery

    root = str(Path(folder).resolve())
    if not (Path(root) / "hil" / "__init__.py").is_file():
        raise SystemExit(f"--code {folder}: no hil/__init__.py there")

    class FromFolder(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            return importlib.machinery.PathFinder.find_spec(name, [root]) if name == "hil" else None

    sys.meta_path.insert(0, FromFolder())


def pin_one_core(cpu: int) -> str:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned"


def fastest_ms(fn, repeat: int) -> float:
    """Fastest wall time (ms) of ``repeat`` calls after one warm-up call."""
    fn()
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def render(n: int, seed: int):
    """Frames (list of three uint16 arrays) and tracking predictions (three (N, 2)) per sample."""
    warnings.filterwarnings("ignore", message="The file finals2000A.all has expired")
    from hil.device import nominal_device
    from skyref import render_scene
    from solve import random_scenes  # benchmarks/solve.py: the same random scenes

    device = nominal_device()
    rng = np.random.default_rng(seed)
    samples = []
    for sc in random_scenes(n, rng):
        frames, pixels = render_scene(sc, device, rng)
        names = [c.name for c in device.cameras]
        preds = []
        for cam, name in zip(device.cameras, names):
            u, v, mag = (np.asarray(x, float) for x in pixels[name][:3])
            inside = ((u > TRACK_RADIUS_PX) & (u < frames[name].shape[1] - 1 - TRACK_RADIUS_PX)
                      & (v > TRACK_RADIUS_PX) & (v < frames[name].shape[0] - 1 - TRACK_RADIUS_PX))
            order = np.nonzero(inside)[0][np.argsort(mag[inside], kind="stable")][:TRACK_WINDOWS]
            ang = rng.uniform(0, 2 * np.pi, order.size)
            preds.append(np.column_stack([u[order] + TRACK_OFFSET_PX * np.cos(ang),
                                          v[order] + TRACK_OFFSET_PX * np.sin(ang)]))
        samples.append(([frames[name] for name in names], preds))
    return samples


def run(samples, repeat: int) -> tuple[dict, dict]:
    """Times (ms lists) and the centroids (dict of concatenated fields) of every frame."""
    from hil.centroid import extract_centroids, extract_centroids_many, extract_centroids_near_many
    from hil.solve import SolverOptions

    try:
        import tetra3rs
    except ImportError:
        tetra3rs = None
    opts = SolverOptions()
    kw = dict(sigma_threshold=opts.sigma_threshold, max_stars=opts.max_stars_per_frame)
    t = {k: [] for k in ("one", "three", "tetra3rs", "track", "floor1", "floor3")}
    res = {"full": [], "track": []}
    for frames, preds in samples:
        t["three"].append(fastest_ms(lambda: extract_centroids_many(frames, **kw), repeat) / len(frames))
        t["track"].append(fastest_ms(lambda: extract_centroids_near_many(
            frames, preds, TRACK_RADIUS_PX, sigma_threshold=opts.sigma_threshold), repeat))
        t["floor3"].append(fastest_ms(lambda: [f.sum() for f in frames], repeat))
        for f in frames:
            t["one"].append(fastest_ms(lambda: extract_centroids(f, **kw), repeat))
            t["floor1"].append(fastest_ms(lambda: f.sum(), repeat))
            if tetra3rs is not None:
                t["tetra3rs"].append(fastest_ms(lambda: tetra3rs.extract_centroids(f, threads=1), repeat))
        res["full"] += extract_centroids_many(frames, **kw)
        res["track"] += extract_centroids_near_many(frames, preds, TRACK_RADIUS_PX,
                                                    sigma_threshold=opts.sigma_threshold)
    return t, res


def flatten(res: dict) -> dict:
    """Every field of every frame's centroids, concatenated per mode, plus the counts per frame."""
    out = {}
    for mode, cs in res.items():
        out[f"{mode}/count"] = np.array([len(c) for c in cs])
        for f in FIELDS:
            out[f"{mode}/{f}"] = np.concatenate([getattr(c, f) for c in cs])
        out[f"{mode}/status"] = np.array([c.status for c in cs])
        for f in ("n_candidates", "n_rejected_hot", "saturated_fraction", "saturation_level"):
            out[f"{mode}/{f}"] = np.array([getattr(c, f) for c in cs], float)
    return out


def compare(now: dict, ref_path: str) -> None:
    """Print the largest difference per field against a saved run."""
    ref = dict(np.load(ref_path))
    print(f"centroids compared with {Path(ref_path).name}, field by field (largest |difference|)")
    worst = {}
    for k in sorted(ref):
        a, b = now[k], ref[k]
        if a.shape != b.shape:
            print(f"  {k:28s} SHAPE DIFFERS: {a.shape} vs {b.shape}")
            worst[k] = math.inf
            continue
        if a.dtype.kind in "US":
            d = float(np.sum(a != b))
        else:
            a, b = a.astype(float), b.astype(float)
            same = (a == b) | (np.isnan(a) & np.isnan(b))
            d = float(np.max(np.abs(np.where(same, 0.0, a - b)), initial=0.0))
        worst[k] = d
        print(f"  {k:28s} {d:.3g}" + ("" if d else "  (identical)"))
    pos = max(worst.get(f"{m}/{f}", 0.0) for m in ("full", "track") for f in ("u", "v"))
    print(f"  largest centroid (u, v) difference: {pos:.3g} px")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30, help="random scenes, three frames each (default 30)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=5, help="timed calls of each; the fastest counts")
    ap.add_argument("--cpu", type=int, default=0, help="the CPU to pin the process to (default 0)")
    ap.add_argument("--save", help="write every centroid field to this .npz")
    ap.add_argument("--compare", help="compare the centroids with this .npz (from --save)")
    ap.add_argument("--code", help="import hil from this folder (another commit's files)")
    args = ap.parse_args(argv)
    if args.code:
        use_code(args.code)
    if args.n < 1 or args.repeat < 1:
        ap.error("--n and --repeat must be >= 1")
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    pin = pin_one_core(args.cpu)
    import cv2

    cv2.setNumThreads(1)  # one core: as benchmarks/solve.py
    pin += ", OpenCV on 1 thread"
    t0 = time.perf_counter()
    import hil.centroid  # import time, including the compiled kernels' set-up
    import_s = time.perf_counter() - t0
    samples = render(args.n, args.seed)
    t, res = run(samples, args.repeat)
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    med = statistics.median
    f1, f3 = med(t["floor1"]), med(t["floor3"])
    print(f"centroiding, {args.n} samples x 3 frames 1024x768 uint16 (seed {args.seed}), {pin}, "
          f"fastest of {args.repeat}; load average (1 min) {load0:.2f} at start, {load1:.2f} at end; "
          f"import hil.centroid {import_s:.2f} s from {Path(hil.centroid.__file__).parents[2].name}")
    t3 = med(t["tetra3rs"]) if t["tetra3rs"] else None
    print(f"{'figure (median ms)':44s} {'ours':>8s} {'target':>28s} {'tetra3rs':>9s} {'/ floor':>8s}")

    def line(label, ms, target, floor):
        peer = f"{t3:9.3f}" if t3 is not None and "full frame" in label else f"{'':9s}"
        print(f"{label:44s} {ms:8.3f} {target:>28s} {peer} {ms / floor:8.1f}")

    verdict = "" if t3 is None else ("met" if med(t["one"]) <= t3 else "NOT met")
    line("full frame, one frame a call, per frame", med(t["one"]), f"<= tetra3rs {verdict}", f1)
    verdict3 = "" if t3 is None else ("met" if med(t["three"]) <= t3 else "NOT met")
    line("full frame, three frames a call, per frame", med(t["three"]), f"<= tetra3rs {verdict3}", f1)
    if t["tetra3rs"]:
        faster = int(np.sum(np.array(t["one"]) <= np.array(t["tetra3rs"])))
        print(f"{'  ours no slower than tetra3rs (one a call)':44s} {faster}/{len(t['one'])} frames")
    line("tracking, three frames a call", med(t["track"]), "", f3)
    print(f"{'floor: numpy sum of one frame / of three':44s} {f1:8.3f} / {f3:.3f}")
    now = flatten(res)
    if args.save:
        np.savez(args.save, **now)
    if args.compare:
        compare(now, args.compare)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

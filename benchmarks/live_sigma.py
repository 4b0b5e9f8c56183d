"""CPU of the live view's figures over a whole session: recorded fix records fed to
:class:`field.summary.RunningStats` as the runner feeds them (one ``update`` a sample, the
combined estimate and its 1-sigma every ``combine_every`` solved fixes).

``.venv/bin/python benchmarks/live_sigma.py [--session DIR] [--keep DIR] [--samples 1000]``

--refresh F...: more refresh fractions (field.uncertainty.LIVE_REFRESH) to compare. --session: a recorded session (its samples.jsonl and fixes.jsonl; the systematics are its
own, :func:`field.summary.live_systematics`); without it a twin session of ``--samples``
(default 1000, no frames kept, no recording) is made first, into ``--keep`` when given (and
reused from there). Prints the CPU of the updates, the combines' share, and the largest
relative difference of the live 1-sigma (lat m, lon m, azimuth arcsec) against the exact one
(refresh 0: every position's response computed again whenever its stars changed, the numbers
the live view gave when it pooled every star again at every combine), and the last update's
sigma against the exact one (that must be equal: the last combine is exact). The code before
the pooling took 12.3 s (11.4 s in a second run) for the updates of the 1000-sample demo
session (``make demo``'s); this benchmark runs on such code too (it then has no ``finish``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def records(folder: Path) -> list[tuple[dict, object]]:
    """(sample line, Fix) of a session, in sample order, the fix made again from its record."""
    from hil.solve import Fix

    lines = {}
    for text in (folder / "samples.jsonl").read_text(encoding="utf-8").splitlines():
        if text.strip():
            line = json.loads(text)
            lines[line["sample"]] = line
    out = []
    for text in (folder / "fixes.jsonl").read_text(encoding="utf-8").splitlines():
        if not text.strip():
            continue
        r = json.loads(text)
        if r["sample"] not in lines:
            continue
        if r.get("ok"):
            a = r["astronomic"]
            fix = Fix(ok=True, sample=r["sample"], utc=r.get("utc"), lat_deg=a["lat_deg"], lon_deg=a["lon_deg"],
                      azimuth_deg=a["azimuth_deg"], geodetic=r["geodetic"], stars_used=r.get("stars_used", 0),
                      residual_rms_arcsec=r.get("residual_rms_arcsec", float("nan")), stars=r.get("stars") or [],
                      mode=r.get("mode", ""))
        else:
            fix = Fix(ok=False, sample=r["sample"], utc=r.get("utc"), reason=r.get("reason", ""))
        out.append((lines[r["sample"]], fix))
    return out


def feed(folder: Path, pairs, refresh: float | None) -> tuple[float, float, list]:
    """Feed ``pairs`` to a RunningStats of ``folder``: (CPU s of all updates, CPU s of the
    combines, [the live sigma after each combine]); ``refresh``: its live refresh fraction
    (0: every response computed again whenever its stars changed, the from-scratch result;
    None: the default, field.uncertainty.LIVE_REFRESH)."""
    from field import summary as summ
    from hil.score import Scorer
    from hil.session import Session

    session = Session(folder)
    stats = summ.RunningStats(session.site, session.reference,
                              scorer=Scorer.for_run(session.site, session.reference, session.truth))
    stats.systematics = summ.live_systematics(folder)
    stats.live_refresh = refresh
    sigmas, t_comb = [], 0.0
    combine = stats._combine

    def timed():
        nonlocal t_comb
        t = time.process_time()
        combine()
        t_comb += time.process_time() - t
        sigmas.append(dict((stats.combined or {}).get("sigma") or {}))

    stats._combine = timed
    t0 = time.process_time()
    for line, fix in pairs:
        stats.update(line, fix)
    getattr(stats, "finish", lambda: None)()   # (absent before the live sigma was made incremental)
    return time.process_time() - t0, t_comb, sigmas


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--session", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--refresh", type=float, nargs="*", default=[], help="more refresh fractions to compare")
    args = ap.parse_args(argv)
    folder = args.session
    if folder is None:
        from field.honesty import honesty_session

        folder = (args.keep or Path(tempfile.mkdtemp(prefix="live-sigma-"))) / f"twin{args.samples}"
        print(f"making a {args.samples}-sample twin session in {folder} ...", file=sys.stderr, flush=True)
        honesty_session(folder, seed=1, samples=args.samples)
    pairs = records(folder)
    solved = sum(1 for _, f in pairs if f.ok)
    rows = {}
    from field.uncertainty import LIVE_REFRESH

    runs = [("exact (refresh 0)", 0.0), (f"pooled, refresh {LIVE_REFRESH:g} (default)", None)]
    runs += [(f"pooled, refresh {f:g}", f) for f in args.refresh]
    for name, refresh in runs:
        rows[name] = feed(folder, pairs, refresh)
    keys = ("lat_m", "lon_m", "azimuth_arcsec")
    ref = rows["exact (refresh 0)"][2]
    print(f"\nlive view over {len(pairs)} samples ({solved} solved) of {folder}")
    print(f"{'':36s}{'updates CPU s':>14s}{'combines CPU s':>16s}{'combines':>10s}{'max rel. diff of sigma':>24s}")
    for name, (t_all, t_comb, sig) in rows.items():
        diff = max((abs(s[k] - r[k]) / r[k] for s, r in zip(sig, ref) if s and r for k in keys), default=0.0)
        print(f"{name:36s}{t_all:14.2f}{t_comb:16.2f}{len(sig):10d}{diff:24.2e}")
    last = rows[runs[1][0]][2][-1], ref[-1]
    same = all(last[0].get(k) == last[1].get(k) for k in keys)
    shown = ", ".join(f"{k} {last[0][k]:.4f}" for k in keys if k in last[0])
    print(f"\nlast update's sigma equal to the exact one: {'yes' if same else 'NO'} ({shown})")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())

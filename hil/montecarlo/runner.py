"""Running many trials: fixed-size chunks, seeds, local or Dask execution, and the statistics.

Reproducibility. ``n_trials`` are cut into chunks of :data:`CHUNK_TRIALS` (the last one shorter).
Chunk ``i`` of every scenario gets the ``i``-th child of ``SeedSequence(seed)``
(``SeedSequence.spawn``), whatever process runs it, so the result depends only on the seed, the
scenario and the number of trials, never on the number of workers or the order in which chunks
finish. Scenarios run with the same seed share their random truth (position, azimuth) and the
draws of every source they have in common, trial for trial (common random numbers: group I and
group II differ only by their error sources, which sharpens the comparison).

Execution. ``workers=1`` and no scheduler: in this process. Otherwise on Dask's distributed
scheduler: ``scheduler="tcp://host:port"`` for an existing cluster, or a ``LocalCluster`` of
``workers`` single-threaded processes on 127.0.0.1 without a dashboard (created and closed here),
or a ``client`` you pass (:func:`hil.parallel.dask_client`). Each worker process computes the catalogue's apparent places once
(:func:`hil.montecarlo.sky.field_sky` caches them).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from hil.montecarlo.engine import MonteCarloError, Scenario, Trials, simulate_chunk
from hil.parallel import dask_client, progress_bar

#: Trials per chunk. Part of the reproducibility contract: changing it changes the draws.
CHUNK_TRIALS = 250
#: Largest number of trials of one run (a guard against typing an extra zero).
MAX_TRIALS = 10_000_000


def chunk_sizes(n_trials: int, chunk: int = CHUNK_TRIALS) -> list[int]:
    """Sizes of the chunks of ``n_trials`` trials (all ``chunk`` but the last)."""
    if isinstance(n_trials, bool) or not isinstance(n_trials, (int, np.integer)):
        raise MonteCarloError(f"the number of trials must be an integer, got {n_trials!r}")
    if not 1 <= n_trials <= MAX_TRIALS:
        raise MonteCarloError(f"the number of trials must be in [1, {MAX_TRIALS}], got {n_trials}")
    full, rest = divmod(int(n_trials), chunk)
    return [chunk] * full + ([rest] if rest else [])


def chunk_seeds(seed: int, n_chunks: int) -> list[np.random.SeedSequence]:
    """The SeedSequences of the chunks: the children ``(0,) ... (n_chunks - 1,)`` of
    SeedSequence(seed), what ``SeedSequence(seed).spawn(n_chunks)`` returns."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise MonteCarloError(f"seed must be an integer >= 0, got {seed!r}")
    return np.random.SeedSequence(int(seed)).spawn(n_chunks)


def _tasks(scenarios, n_trials: int, seed: int):
    """(scenario index, chunk index, scenario, seed sequence, size) for every chunk."""
    sizes = chunk_sizes(n_trials)
    seeds = chunk_seeds(seed, len(sizes))
    return [(i, j, scn, seeds[j], size) for i, scn in enumerate(scenarios)
            for j, size in enumerate(sizes)]


def _run_local(tasks, advance):
    out = {}
    for i, j, scn, ss, size in tasks:
        out[(i, j)] = simulate_chunk(scn, ss, size)
        advance()
    return out


def _run_dask(tasks, client, advance):
    from distributed import as_completed

    futures = {}
    for i, j, scn, ss, size in tasks:
        fut = client.submit(simulate_chunk, scn, ss, size, pure=False)
        futures[fut] = (i, j)
    out = {}
    for fut in as_completed(list(futures)):
        out[futures[fut]] = fut.result()
        advance()
    return out


def run_many(scenarios, n_trials: int, seed: int = 0, *, workers: int = 1, scheduler: str | None = None,
             client=None, progress: bool = False, label: str = "Monte Carlo") -> list[Trials]:
    """``n_trials`` trials of each scenario; returns one :class:`Trials` per scenario, in order.

    Runs here when ``workers == 1`` and neither ``scheduler`` nor ``client`` is given, else on Dask
    (see the module doc). The numbers do not depend on how it runs.
    """
    scenarios = list(scenarios)
    if not scenarios or not all(isinstance(s, Scenario) for s in scenarios):
        raise MonteCarloError("run_many needs a non-empty list of Scenario objects")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise MonteCarloError(f"workers must be an integer >= 1, got {workers!r}")
    tasks = _tasks(scenarios, n_trials, seed)
    with progress_bar(len(tasks), label, progress) as advance:
        if client is not None:
            parts = _run_dask(tasks, client, advance)
        elif scheduler or workers > 1:
            with dask_client(workers, scheduler) as c:
                parts = _run_dask(tasks, c, advance)
        else:
            parts = _run_local(tasks, advance)
    n_chunks = len(chunk_sizes(n_trials))
    return [Trials.concatenate(parts[(i, j)] for j in range(n_chunks)) for i in range(len(scenarios))]


def run(scenario: Scenario, n_trials: int, seed: int = 0, **kwargs) -> Trials:
    """``n_trials`` trials of one scenario (keywords as :func:`run_many`)."""
    return run_many([scenario], n_trials, seed, **kwargs)[0]


@dataclass(frozen=True)
class Stats:
    """Eq. 15 statistics of a run: mean M and mean absolute deviation MS of the position error
    (m) and the azimuth error (arcsec), their standard errors (std / sqrt(n)), medians, the
    number of trials solved and failed, and the mean number of stars per trial."""

    pos_m: float
    pos_ms: float
    az_m: float
    az_ms: float
    pos_se: float
    az_se: float
    pos_median: float
    az_median: float
    n: int
    n_failed: int
    stars_mean: float

    def as_dict(self) -> dict:
        return asdict(self)


def _mean_ms(x: np.ndarray):
    m = float(x.mean())
    return m, float(np.abs(x - m).mean()), float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else float("nan")


def stats(trials: Trials) -> Stats:
    """The :class:`Stats` of solved trials (eq. 15); failed trials are counted, not averaged."""
    ok = trials.ok
    if not np.any(ok):
        raise MonteCarloError(f"none of the {len(trials)} trials was solved")
    pos, az = trials.pos_err_m[ok], trials.az_err_arcsec[ok]
    pm, pms, pse = _mean_ms(pos)
    am, ams, ase = _mean_ms(az)
    return Stats(pm, pms, am, ams, pse, ase, float(np.median(pos)), float(np.median(az)),
                 int(ok.sum()), int((~ok).sum()), float(trials.n_stars[ok].mean()))

"""Re-solving sessions on several cores or a Dask cluster, with the fixes of one process.

:func:`solve_sessions` yields ``(session index, line, fix)`` for every sample of one or many
session folders, in order. With ``workers=1`` and no scheduler it is
:func:`hil.resolve.solve_session_lines`, session after session. Otherwise each session is cut
into chunks of :data:`CHUNK_SAMPLES` samples solved by Dask workers
(:func:`hil.parallel.dask_client`: a LocalCluster of ``workers`` processes on 127.0.0.1, or an
existing scheduler), and the records come back in the order of one process.

Two things carry from one sample to the next in a re-solve, and both decide result bits:

* the tracking prior (:class:`hil.resolve.Resolver`: the last good fix and its turntable
  angle), which sets the centroid windows, the identification's gates and its ``p_false``;
* the solver's cache of apparent places (:meth:`hil.apparent.ApparentSky.cache_anchor`: the
  UTC they were computed at, reused for 60 s), which moves every star by up to 0.0005".

Together they are the *state* of a re-solve (:func:`state_of`). A chunk starting at sample
``a`` is solved after a warm-up: its cache is filled at the anchor one process would have had
(predicted from the samples' UTC alone, :func:`predicted_anchors`), then the
:data:`WARMUP_SAMPLES` samples before ``a`` are solved and thrown away, tracking from the site
prior. A tracking solve's fix depends on its prior only through which pixels its windows hold
and which stars it matches, so a few good fixes bring the state to the same bits as one process
had. That is checked, not assumed: each chunk returns its state before its first sample and
after its last, and a chunk whose start state is not, bit for bit, the end state of the chunk
before it is solved again from that exact state (:func:`solve_chunk` with no warm-up). So the
records are those of one process whatever the warm-up gives; only ``timings_ms`` (wall clock)
differ, as they do between two runs in one process. ``ReplayStats.resolved_again`` counts
the chunks solved twice.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

from hil.parallel import check_workers, dask_client, progress_bar
from hil.resolve import Resolver, resolver_for, session_solver, solve_recorded, solve_session_lines
from hil.session import Session
from hil.solve import Fix

#: Samples per chunk (a task of a worker); the records do not depend on it.
CHUNK_SAMPLES = 50
#: Samples solved before a chunk, and thrown away, to bring the tracking state to one process's.
WARMUP_SAMPLES = 3


@dataclass(frozen=True)
class SolveSetup:
    """What a worker builds its Solver from: ``device`` (a Device, a device file or None for
    the session's), ``dov``, ``eop`` and ``options`` as :func:`hil.resolve.session_solver`."""

    device: object = None
    dov: object = None
    eop: object = None
    options: object = None
    key: str = field(default_factory=lambda: uuid.uuid4().hex)


@dataclass
class ReplayStats:
    """What a parallel re-solve did: chunks solved, and chunks solved again from the exact state."""

    chunks: int = 0
    resolved_again: int = 0


_SOLVERS: dict = {}  # (setup key, folder) -> Solver, in each worker process; the last few kept


def _solver(folder: str, setup: SolveSetup):
    key = (setup.key, folder)
    if key not in _SOLVERS:
        while len(_SOLVERS) >= 2:  # many sessions: do not keep every session's solver
            _SOLVERS.pop(next(iter(_SOLVERS)))
        dev = str(setup.device) if isinstance(setup.device, Path) else setup.device
        _SOLVERS[key] = session_solver(Session(folder), dev, dov=setup.dov, eop=setup.eop, options=setup.options)
    return _SOLVERS[key]


def state_of(resolver: Resolver) -> tuple:
    """The state a re-solve carries to the next sample: ((lat, lon, azimuth of the last good fix,
    its turntable angle) or None, the apparent-place cache's UTC or None)."""
    last = resolver.last
    track = None if last is None else (last.lat_deg, last.lon_deg, last.azimuth_deg, resolver.last_tt)
    return track, resolver.solver.sky.cache_anchor


def set_state(resolver: Resolver, state: tuple) -> None:
    """Put ``resolver`` (and its solver's cache) in ``state`` (:func:`state_of`)."""
    track, anchor = state
    if track is None:
        resolver.last, resolver.last_tt = None, 0.0
    else:
        resolver.last = Fix(ok=True, lat_deg=track[0], lon_deg=track[1], azimuth_deg=track[2])
        resolver.last_tt = track[3]
    resolver.solver.sky.set_cache_anchor(anchor)


def solve_chunk(folder: str, setup: SolveSetup, samples: Sequence, n_warm: int, state: tuple):
    """Solve ``samples`` of the session at ``folder`` from ``state``: the first ``n_warm`` only
    to warm up. Returns (the state after the warm-up, [(line, fix)] of the others, the state
    after the last)."""
    session = Session(folder)
    resolver = resolver_for(session, _solver(folder, setup))
    set_state(resolver, state)
    for sample in samples[:n_warm]:
        solve_recorded(resolver, session, sample)
    start = state_of(resolver)
    out = []
    for sample in samples[n_warm:]:
        line, _, fix = solve_recorded(resolver, session, sample)
        out.append((line, fix))
    return start, out, state_of(resolver)


def predicted_anchors(samples: Sequence) -> list:
    """For each sample, the UTC (two-part JD) the solver's apparent-place cache holds before it
    is solved, in one process from the session's start: a sample that reaches the solver (a
    usable line with a UTC, a tilt and frames) refills it when it is more than
    ``REUSE_TOLERANCE_S`` from the cached instant (:meth:`hil.apparent.ApparentSky.cirs_unit`).
    A prediction that is wrong (e.g. a frame that cannot be read) is caught by the state check."""
    from hil.apparent import REUSE_TOLERANCE_S
    from hil.timescale import as_utc_jd, utc_to_tt

    out, anchor, anchor_tt = [], None, None
    for s in samples:
        out.append(anchor)
        if s.refused or s.utc is None or s.tilt_deg is None or not s.frames:
            continue
        try:
            utc = tuple(float(x) for x in as_utc_jd(s.utc))
        except ValueError:
            continue
        tt = sum(utc_to_tt(*utc))
        if anchor_tt is None or abs(tt - anchor_tt) * 86400.0 > REUSE_TOLERANCE_S:
            anchor, anchor_tt = utc, tt
    return out


@dataclass
class _Task:
    session: int
    folder: str
    samples: list
    n_warm: int
    state: tuple
    first: bool  # the session's first chunk (its state is exact)

    @property
    def n(self) -> int:
        return len(self.samples) - self.n_warm


def _tasks(index: int, folder: str, chunk: int, warmup: int) -> list[_Task]:
    samples = list(Session(folder).samples())
    anchors = predicted_anchors(samples)
    tasks = []
    for a in range(0, len(samples), chunk):
        w = min(warmup, a)
        state = (None, None) if w == a else (None, anchors[a - w])  # from the start: exact
        tasks.append(_Task(index, folder, samples[a - w:a + chunk], w, state, a == 0))
    return tasks


def _count(folders) -> int:
    return sum(1 for f in folders for _ in Session(f).samples())


def solve_sessions(folders, device=None, *, dov=None, eop=None, options=None, workers: int = 1,
                   scheduler: str | None = None, client=None, progress: bool = False,
                   chunk: int = CHUNK_SAMPLES, warmup: int = WARMUP_SAMPLES,
                   stats: ReplayStats | None = None) -> Iterator[tuple[int, dict, Fix]]:
    """(index of the folder in ``folders``, line, fix) of every sample of every session, in
    order (module docstring). ``device``: a Device or device file (default each session's);
    ``progress``: a progress bar on stderr."""
    folders = [str(f) for f in folders]
    check_workers(workers)
    stats = stats if stats is not None else ReplayStats()
    with progress_bar(_count(folders) if progress else 0, "solving", progress) as advance:
        if client is None and scheduler is None and workers == 1:
            for i, folder in enumerate(folders):
                for line, fix in solve_session_lines(folder, device, dov=dov, eop=eop, options=options):
                    advance()
                    yield i, line, fix
            return
        setup = SolveSetup(device, dov, eop, options)
        if client is not None:
            yield from _on_dask(client, folders, setup, workers, chunk, warmup, stats, advance)
            return
        with dask_client(workers, scheduler) as c:
            yield from _on_dask(c, folders, setup, workers, chunk, warmup, stats, advance)


def _on_dask(client, folders, setup, workers, chunk, warmup, stats, advance):
    """Submit the chunks a few ahead of the one being read (bounded memory), read them in order,
    and solve again from the exact state a chunk whose warm-up did not reach it."""
    n_workers = max(len(client.scheduler_info().get("workers", {})), workers, 1)
    ahead = 2 * n_workers + 1
    remote = client.scatter(setup, broadcast=True)
    tasks = (t for i, f in enumerate(folders) for t in _tasks(i, f, chunk, warmup))
    pending: list = []

    def submit(task: _Task, n_warm: int, state: tuple):
        return client.submit(solve_chunk, task.folder, remote, task.samples[task.n_warm - n_warm:], n_warm,
                             state, pure=False)

    def fill():
        while len(pending) < ahead:
            task = next(tasks, None)
            if task is None:
                return
            pending.append((task, submit(task, task.n_warm, task.state)))

    end = None
    fill()
    while pending:
        task, fut = pending.pop(0)
        start, out, after = fut.result()
        stats.chunks += 1
        if not task.first and start != end:
            stats.resolved_again += 1
            start, out, after = submit(task, 0, end).result()
        fill()
        end = after
        for line, fix in out:
            advance()
            yield task.session, line, fix

"""Running independent tasks on several cores or a cluster: a Dask client and a progress bar.

The one place the suite starts Dask (``hil montecarlo``, ``hil solve``, ``hil field replay``):
:func:`dask_client` connects to an existing scheduler (``tcp://host:port``) or starts a
``LocalCluster`` of single-threaded worker processes on 127.0.0.1 without a dashboard, and
:func:`progress_bar` draws a rich progress bar on stderr (stdout stays for the records).
"""

from __future__ import annotations

import logging
import warnings
from contextlib import contextmanager

from hil.errors import HilError


class ParallelError(HilError, ValueError):
    """Dask is missing, or a worker count or scheduler address that cannot be used."""


def check_workers(workers) -> int:
    """``workers`` as an int >= 1, else ParallelError."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ParallelError(f"workers must be an integer >= 1, got {workers!r}")
    return workers


@contextmanager
def progress_bar(total: int, label: str, enabled: bool = True):
    """A rich progress bar on stderr; yields ``advance(k=1)`` (a no-op when disabled)."""
    if not enabled:
        yield lambda k=1: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task(label, total=total)
        yield lambda k=1: bar.advance(task, k)


@contextmanager
def dask_client(workers: int = 2, scheduler: str | None = None, processes: bool = True):
    """A dask.distributed Client: connected to ``scheduler`` if given, else to a new LocalCluster
    of ``workers`` single-threaded workers (processes, or threads of this process with
    ``processes=False``) on 127.0.0.1, dashboard off. Closed on exit.

    A program that starts worker processes must guard its entry point with
    ``if __name__ == "__main__":`` (Python's spawn start method); the ``hil`` command does.
    """
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ParallelError("Dask is not installed: pip install 'dask[distributed]' "
                            "(or run with --workers 1)") from None
    if scheduler:
        try:
            client = Client(scheduler, timeout=10)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ParallelError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    with warnings.catch_warnings():
        # the scheduler's HTTP server moves off port 8787 when another cluster holds it
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        where = {"host": "127.0.0.1"} if processes else {}  # threads talk in-process (no sockets)
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=processes,
                               dashboard_address=None, silence_logs=logging.ERROR, **where)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()

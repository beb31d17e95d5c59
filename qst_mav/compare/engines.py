"""Where a campaign's runs execute: a local process pool, or a Dask distributed cluster.

Both take the same picklable tasks and the same top-level function and yield
``(task, result)`` as runs finish, in whatever order they finish; a run's numbers depend only
on its task, so both engines give the same rows. Leaving the iteration early (Ctrl-C, a run
limit) cancels what has not started; the runs in flight are abandoned, never half-recorded.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from typing import Any

from qst_mav import blas
from qst_mav.errors import QstMavError

ENGINES = ("local", "dask")
Fn = Callable[[Any], Any]


class EngineError(QstMavError, RuntimeError):
    """An engine that cannot run (Dask not installed, a scheduler not reachable)."""


def _worker_init() -> None:
    # Ctrl-C goes to the whole foreground process group: the parent handles it, workers
    # finish or are abandoned, and none prints a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # One BLAS thread per worker, as Dask's workers have: a worker per core already.
    blas.single_thread()


def workers_default() -> int:
    return os.cpu_count() or 1


def local(fn: Fn, tasks: Sequence[Any], workers: int | None = None) -> Iterator[tuple[Any, Any]]:
    """``fn(task)`` for every task on a process pool of ``workers`` (default: every core)."""
    if not tasks:
        return
    n = min(workers or workers_default(), len(tasks))
    pool = ProcessPoolExecutor(max_workers=n, initializer=_worker_init)
    try:
        pending: dict[Future[Any], Any] = {pool.submit(fn, t): t for t in tasks}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield pending.pop(f), f.result()
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


@contextmanager
def _dask_client(scheduler: str | None, workers: int | None, processes: bool) -> Iterator[Any]:
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise EngineError(
            "--engine dask needs dask[distributed]: pip install 'qst-mav[compare]'"
        ) from None
    if scheduler:
        try:
            client = Client(scheduler, timeout=10)
        except OSError as exc:
            raise EngineError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        with client:
            yield client
        return
    n = workers or workers_default()
    with (
        LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=processes,
            dashboard_address=None,
            silence_logs=40,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def dask(
    fn: Fn,
    tasks: Sequence[Any],
    scheduler: str | None = None,
    workers: int | None = None,
    processes: bool = True,
) -> Iterator[tuple[Any, Any]]:
    """The same on a Dask cluster: ``scheduler`` an address (``tcp://host:8786``), or None for
    a LocalCluster of ``workers`` single-threaded workers (processes unless told otherwise)."""
    if not tasks:
        return
    with _dask_client(scheduler, workers, processes) as client:
        from distributed import as_completed

        futures = client.map(fn, list(tasks), pure=False)
        by_key = {f.key: t for f, t in zip(futures, tasks, strict=True)}
        try:
            for f in as_completed(futures):
                yield by_key[f.key], f.result()
        finally:
            client.cancel(futures)

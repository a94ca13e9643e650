"""Run independent tasks serially, on local processes, or on a Dask cluster.

Every executor takes the same picklable task function ``fn(*args)`` and yields
``(key, result, error)`` as tasks finish (``error`` is ``None`` on success, else a
one-line description; the result is then ``None``). A task that raises, or whose
worker process dies, is reported as failed and the others go on:

- ``serial``: in this process, one task after the other (exceptions are caught;
  ``KeyboardInterrupt`` is not).
- ``process``: a ``concurrent.futures.ProcessPoolExecutor`` (forked workers when this
  process runs no other thread, else spawned ones, so nothing is inherited from the
  parent's threads; see :func:`_start_method`). When a worker dies the pool is
  broken and every task in flight fails with it; the pool is rebuilt and those tasks
  are rerun one at a time in a fresh single-worker pool, so only the task that
  really kills its worker is reported as failed.
- ``dask``: a ``dask.distributed`` cluster, ``Client(scheduler)`` when an address
  is given, else a ``LocalCluster(n_workers=workers, threads_per_worker=1,
  processes=True, dashboard_address=None)``; what is created here is closed here.
  Dask itself retries the tasks of a lost worker (``distributed.scheduler.
  allowed-failures``) before reporting ``KilledWorker``.

At most ``window`` tasks (default ``4 * workers``) are in flight at once, so a large
sweep never holds all its futures (or their arguments) at the same time.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Callable, Hashable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

__all__ = ["EXECUTORS", "run_tasks", "default_workers"]

EXECUTORS = ("serial", "process", "dask")

Task = tuple[Hashable, tuple[Any, ...]]
Outcome = tuple[Hashable, Any, str | None]


def default_workers() -> int:
    """Number of CPUs available to this process (at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def run_tasks(
    fn: Callable[..., Any],
    tasks: Iterable[Task],
    *,
    executor: str = "process",
    workers: int | None = None,
    scheduler: str | None = None,
    window: int | None = None,
) -> Iterator[Outcome]:
    """Run ``fn(*args)`` for every ``(key, args)`` of ``tasks``; yield outcomes as they finish.

    Parameters
    ----------
    fn : callable
        A module-level (picklable) function.
    tasks : iterable of (key, args)
        ``args`` is a tuple of picklable arguments.
    executor : {"serial", "process", "dask"}
    workers : int, optional
        Worker processes (``process`` and a local Dask cluster); default: the CPU count.
    scheduler : str, optional
        Address of a running Dask scheduler (``dask`` only).
    window : int, optional
        Maximum number of tasks in flight (default ``4 * workers``).

    Yields
    ------
    (key, result, error)
        ``error`` is None on success, else ``"ExceptionType: message"``.
    """
    if executor not in EXECUTORS:
        from ..errors import ConfigError

        raise ConfigError(
            f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}", key="executor"
        )
    if workers is not None and workers < 1:
        from ..errors import ConfigError

        raise ConfigError(f"must be a positive integer, got {workers!r}", key="workers")
    n = workers or default_workers()
    win = window or 4 * n
    if executor == "serial":
        yield from _serial(fn, tasks)
    elif executor == "process":
        yield from _process(fn, tasks, n, win)
    else:
        yield from _dask(fn, tasks, n, win, scheduler)


def _serial(fn: Callable[..., Any], tasks: Iterable[Task]) -> Iterator[Outcome]:
    for key, args in tasks:
        try:
            result = fn(*args)
        except Exception as exc:  # recorded; KeyboardInterrupt and SystemExit propagate
            yield key, None, _describe(exc)
        else:
            yield key, result, None


def _start_method() -> str:
    """``fork`` where it is safe and available, else ``spawn``.

    A forked worker starts in milliseconds with every module already imported, where a
    spawned one re-imports numpy, scipy and sympy (~1.5 s, which dominated short sweeps:
    BENCHMARKS.md). Forking is only safe while this process runs no other thread (a lock
    held by another thread would be copied locked), so with threads alive (e.g. a Dask
    client in the same process) the workers are spawned.
    """
    import threading

    if "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1:
        return "fork"
    return "spawn"


def _pool(n: int) -> ProcessPoolExecutor:
    ctx = multiprocessing.get_context(_start_method())
    return ProcessPoolExecutor(max_workers=n, mp_context=ctx)


def _process(fn: Callable[..., Any], tasks: Iterable[Task], n: int, win: int) -> Iterator[Outcome]:
    it = iter(tasks)
    pool = _pool(n)
    pending: dict[Future, Task] = {}
    suspects: list[Task] = []
    try:
        exhausted = False
        while True:
            while not suspects and not exhausted and len(pending) < win:
                try:
                    task = next(it)
                except StopIteration:
                    exhausted = True
                    break
                try:
                    pending[pool.submit(fn, *task[1])] = task
                except BrokenProcessPool:
                    suspects.append(task)
            if not pending and not suspects:
                break
            if pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    task = pending.pop(fut)
                    exc = fut.exception()
                    if isinstance(exc, BrokenProcessPool):
                        suspects.append(task)
                    elif exc is not None:
                        yield task[0], None, _describe(exc)
                    else:
                        yield task[0], fut.result(), None
            if suspects and not pending:
                # the pool broke: rerun the tasks that were in flight one at a time
                pool.shutdown(wait=False, cancel_futures=True)
                yield from _isolated(fn, suspects)
                suspects = []
                pool = _pool(n)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _isolated(fn: Callable[..., Any], tasks: list[Task]) -> Iterator[Outcome]:
    """Run tasks one at a time on a single worker: a dead worker names its task exactly."""
    pool = _pool(1)
    try:
        for key, args in tasks:
            fut = pool.submit(fn, *args)
            exc = fut.exception()
            if isinstance(exc, BrokenProcessPool):
                pool.shutdown(wait=False, cancel_futures=True)
                pool = _pool(1)
                yield key, None, "worker process died while running this task (BrokenProcessPool)"
            elif exc is not None:
                yield key, None, _describe(exc)
            else:
                yield key, fut.result(), None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _dask(
    fn: Callable[..., Any], tasks: Iterable[Task], n: int, win: int, scheduler: str | None
) -> Iterator[Outcome]:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:  # pragma: no cover - dask is a dependency
        from ..errors import ConfigError

        raise ConfigError(
            "executor 'dask' needs dask.distributed: pip install 'dask[distributed]'",
            key="executor",
        ) from exc
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
        client = Client(cluster)
    try:
        it = iter(tasks)
        keys: dict[Any, Hashable] = {}
        ac = as_completed()

        def submit_next() -> bool:
            try:
                key, args = next(it)
            except StopIteration:
                return False
            fut = client.submit(fn, *args, pure=False)
            keys[fut.key] = key
            ac.add(fut)
            return True

        for _ in range(win):
            if not submit_next():
                break
        for fut in ac:
            key = keys.pop(fut.key)
            if fut.status == "finished":
                try:
                    yield key, fut.result(), None
                finally:
                    fut.release()
            else:
                try:
                    exc = fut.exception()
                except Exception as err:  # cancelled or lost
                    exc = err
                fut.release()
                yield key, None, _describe(exc) if exc is not None else f"task {fut.status}"
            submit_next()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()

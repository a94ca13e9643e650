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

A scheduler address is checked before anything connects
(:func:`check_scheduler_address`: ``tcp://host:port``, ``tls://``, ``ws://``,
``wss://`` or ``host:port``); the connection has a time limit
(:data:`CONNECT_TIMEOUT`, also for a peer that accepts and stays silent) and so has
every comm afterwards (:data:`COMM_TIMEOUT`); a peer that answers with something
that is not the Dask protocol is a :class:`~safefilter.errors.SchedulerError`, a
one-line error, not a traceback.

On Ctrl-C, the workers of a local pool or cluster ignore SIGINT (they are started
with it ignored), so only the parent reports the interruption, in one line, and
shuts them down.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import multiprocessing
import os
import re
import signal
import threading
from collections.abc import Callable, Hashable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

__all__ = [
    "EXECUTORS",
    "run_tasks",
    "default_workers",
    "check_scheduler_address",
    "CONNECT_TIMEOUT",
    "COMM_TIMEOUT",
]

EXECUTORS = ("serial", "process", "dask")
#: Seconds to connect to a Dask scheduler (a silent peer ends the sweep after this).
CONNECT_TIMEOUT = 10.0
#: Seconds a Dask comm may stay silent before the connection is declared dead.
COMM_TIMEOUT = 60.0

_SCHEMES = ("tcp", "tls", "ws", "wss")
_HOST_RE = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,62})(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,62}))*")


def check_scheduler_address(address: str) -> str:
    """Check a Dask scheduler address; return it normalised (``tcp://host:port``).

    Parameters
    ----------
    address : str
        ``tcp://host:port`` (or ``tls://``, ``ws://``, ``wss://``), or ``host:port``.

    Returns
    -------
    str
        The address with its scheme.

    Raises
    ------
    SchedulerError
        When it is not of that form (the key is ``scheduler``).
    """
    from ..errors import SchedulerError

    def bad(why: str) -> SchedulerError:
        shown = repr(address) if len(repr(address)) <= 80 else repr(address)[:77] + "..."
        return SchedulerError(
            f"{why}, got {shown}; expected tcp://HOST:PORT (or tls://, ws://, wss://)",
            key="scheduler",
        )

    if not isinstance(address, str) or not address.strip():
        raise bad("the scheduler address is empty")
    text = address.strip()
    if any(ord(c) < 33 or ord(c) == 127 for c in text) or len(text) > 300:
        raise bad("the scheduler address has spaces or control characters")
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    if scheme.lower() not in _SCHEMES:
        raise bad(f"unknown scheme {scheme!r}")
    host, colon, port = rest.rpartition(":")
    if not colon or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise bad("the scheduler address needs a port number in 1..65535")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise bad("not an IPv6 address") from None
    elif not _HOST_RE.fullmatch(host):
        raise bad("not a host name or IP address")
    return f"{scheme.lower()}://{host}:{int(port)}"


@contextlib.contextmanager
def _sigint_ignored_in_children():
    """Start child processes with SIGINT ignored (they inherit it); the parent keeps its own.

    Only possible from the main thread; elsewhere nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _worker_init() -> None:  # pragma: no cover - runs in the workers
    signal.signal(signal.SIGINT, signal.SIG_IGN)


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
    # workers ignore Ctrl-C: the parent reports it once and shuts them down
    return ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_worker_init)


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
    except BaseException:  # Ctrl-C, or the consumer stopped: do not wait for running tasks
        _terminate(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Stop the workers of a pool at once (their tasks are lost; finished ones are saved)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for proc in procs:
        try:
            proc.terminate()
        except (OSError, AttributeError):
            pass
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        try:
            proc.join(5.0)
        except (OSError, AssertionError):
            pass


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
    except BaseException:
        _terminate(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


#: Largest first message a Dask scheduler sends (its handshake is a few hundred bytes).
_MAX_HANDSHAKE = 1 << 20


def _probe_tcp(address: str) -> str | None:
    """Why ``tcp://host:port`` is not a Dask scheduler, or None when it may be one.

    A scheduler writes its handshake as soon as a connection opens (an 8-byte
    little-endian length, then the message). A peer that stays silent for
    :data:`CONNECT_TIMEOUT` or announces an absurd length is not one; finding that
    here keeps distributed's client (which would wait without end, or try to
    allocate the announced length) out of it.
    """
    import socket
    import struct
    import time

    host, _, port = address.removeprefix("tcp://").rpartition(":")
    host = host.strip("[]")
    deadline = time.monotonic() + CONNECT_TIMEOUT
    try:
        with socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT) as sock:
            head = b""
            while len(head) < 8:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                sock.settimeout(left)
                chunk = sock.recv(8 - len(head))
                if not chunk:
                    return "the peer closed the connection without a Dask handshake"
                head += chunk
    except TimeoutError:
        return (
            f"the peer accepted the connection but sent nothing within {CONNECT_TIMEOUT:g} s "
            "(not a Dask scheduler?)"
        )
    except OSError as exc:
        return f"{exc.strerror or exc}"
    (size,) = struct.unpack("<Q", head)
    if not 0 < size <= _MAX_HANDSHAKE:
        return "the peer does not speak the Dask protocol (its first message is garbage)"
    return None


def _connect(client_cls: Any, address: str) -> Any:
    """``Client(address)`` within :data:`CONNECT_TIMEOUT`; every failure a SchedulerError.

    The client is made in a daemon thread with a deadline: distributed's own
    ``timeout`` does not cover a peer that accepts the connection and never answers
    the handshake.
    """
    from ..errors import SchedulerError

    if address.startswith("tcp://"):
        problem = _probe_tcp(address)
        if problem is not None:
            raise SchedulerError(
                f"cannot connect to the Dask scheduler at {address}: {problem}", key="scheduler"
            )
    logging.getLogger("distributed").setLevel(logging.CRITICAL)  # no tracebacks in the log
    outcome: dict[str, Any] = {}

    def make() -> None:
        try:
            outcome["client"] = client_cls(address, timeout=CONNECT_TIMEOUT)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller below
            outcome["error"] = exc

    thread = threading.Thread(target=make, name="safefilter-dask-connect", daemon=True)
    thread.start()
    thread.join(CONNECT_TIMEOUT + 1.0)
    if thread.is_alive():
        raise SchedulerError(
            f"cannot connect to the Dask scheduler at {address}: the peer accepted the "
            f"connection but did not answer within {CONNECT_TIMEOUT:g} s",
            key="scheduler",
        )
    exc = outcome.get("error")
    if exc is None:
        return outcome["client"]
    if isinstance(exc, (KeyboardInterrupt, SystemExit)):
        raise exc
    if isinstance(exc, (TimeoutError, OSError)) and "imed out" in str(exc):
        why = f"no answer within {CONNECT_TIMEOUT:g} s"
    elif isinstance(exc, (MemoryError, ValueError, TypeError, EOFError)):
        why = f"the peer does not speak the Dask protocol ({type(exc).__name__})"
    else:
        why = _describe(exc)
    raise SchedulerError(
        f"cannot connect to the Dask scheduler at {address}: {why}", key="scheduler"
    ) from None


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
    import dask

    cluster = None
    timeouts = {
        "distributed.comm.timeouts.connect": f"{CONNECT_TIMEOUT}s",
        "distributed.comm.timeouts.tcp": f"{COMM_TIMEOUT}s",
    }
    with dask.config.set(timeouts):
        if scheduler:
            client = _connect(Client, check_scheduler_address(scheduler))
        else:
            with _sigint_ignored_in_children():  # the workers inherit SIGINT ignored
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

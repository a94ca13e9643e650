"""Run independent tasks serially, on local processes, or on a Dask cluster.

Every executor takes the same picklable task function ``fn(*args)`` and yields
``(key, result, error)`` as tasks finish (``error`` is ``None`` on success, else a
one-line description; the result is then ``None``). A task that raises, or whose
worker process dies, is reported as failed and the others go on:

- ``serial``: in this process, one task after the other (exceptions are caught;
  ``KeyboardInterrupt`` is not).
- ``process``: a ``concurrent.futures.ProcessPoolExecutor``. Its start method is
  chosen on purpose (:func:`choose_start_method`) and logged: ``fork`` while this
  process runs no other thread (a forked worker starts in milliseconds with every
  module loaded); ``forkserver`` once another thread is alive, e.g. after a Dask
  ``Client`` ran in the same process or in a Jupyter kernel (forking a process with
  threads copies their locks in whatever state they are); its server is started once
  per process with the task's module preloaded, so each worker is forked from a
  process that has already imported numpy, sympy and safefilter; ``spawn`` where
  neither exists. When a worker dies the pool is broken and every task in flight fails
  with it; the pool is rebuilt and those tasks are rerun one at a time in a fresh
  single-worker pool, so only the task that really kills its worker is reported as
  failed.
- ``dask``: a ``dask.distributed`` cluster, ``Client(scheduler)`` when an address
  is given, else a ``LocalCluster(n_workers=workers, threads_per_worker=1,
  processes=True, dashboard_address=None)``; what is created here is closed here.
  Dask itself retries the tasks of a lost worker (``distributed.scheduler.
  allowed-failures``) before reporting ``KilledWorker``.

Tasks are sent in **chunks** of ``chunk_size`` tasks (one worker call runs a chunk and
returns one outcome per task, each task's exception caught on its own), so that the
fixed cost per submitted call (a scheduler round trip and serialisation on Dask,
~5-10 ms; an IPC round trip on a process pool, well under 1 ms) is paid once per
chunk. The default (:func:`default_chunk_size`) is 1 on ``process`` and, on ``dask``,
``ceil(ntasks / (4 * worker threads))`` capped at :data:`MAX_CHUNK`: about four chunks
per worker thread, enough to balance uneven tasks, few enough to amortise the
overhead. Outcomes are yielded per task, whatever the chunking.

At most ``window`` calls (default ``4 * workers``; on a Dask scheduler given by address,
4 times its worker threads) are in flight at once, so a large sweep never holds all its
futures (or their arguments) at the same time.

What an executor decided (workers, start method and why, chunk size) is logged on the
``safefilter.experiment.executors`` logger at INFO and written into the ``info``
mapping given to :func:`run_tasks`.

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
import itertools
import logging
import math
import multiprocessing
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Hashable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

__all__ = [
    "EXECUTORS",
    "START_METHODS",
    "MAX_CHUNK",
    "run_tasks",
    "default_workers",
    "default_chunk_size",
    "choose_start_method",
    "check_scheduler_address",
    "CONNECT_TIMEOUT",
    "COMM_TIMEOUT",
]

EXECUTORS = ("serial", "process", "dask")
#: Start methods of the process executor (``auto``: :func:`choose_start_method`).
START_METHODS = ("auto", "fork", "forkserver", "spawn")
#: Largest automatic chunk (tasks per worker call; see :func:`default_chunk_size`).
MAX_CHUNK = 64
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
_log = logging.getLogger(__name__)


def _run_chunk(fn: Callable[..., Any], chunk: list[Task]) -> list[Outcome]:
    """Run a chunk of tasks in one worker call; one outcome per task (runs in the workers)."""
    return list(_serial(fn, chunk))


def _chunks(tasks: Iterable[Task], size: int) -> Iterator[list[Task]]:
    it = iter(tasks)
    while True:
        chunk = list(itertools.islice(it, size))
        if not chunk:
            return
        yield chunk


def default_chunk_size(executor: str, ntasks: int | None, slots: int) -> int:
    """Tasks per worker call when none is given.

    Parameters
    ----------
    executor : {"serial", "process", "dask"}
    ntasks : int or None
        Number of tasks, when known.
    slots : int
        Worker threads that run tasks at once (on Dask: the cluster's, once connected).

    Returns
    -------
    int
        1 on ``serial`` and ``process`` (a pool's per-task cost is well under a
        millisecond, and single tasks balance best); on ``dask``
        ``min(MAX_CHUNK, ceil(ntasks / (4 * slots)))`` (about four chunks per worker
        thread), 1 when ``ntasks`` is unknown.
    """
    if executor != "dask" or not ntasks:
        return 1
    return max(1, min(MAX_CHUNK, math.ceil(ntasks / (4 * max(slots, 1)))))


def choose_start_method(requested: str | None = None) -> tuple[str, str]:
    """The start method of the process executor, and why it was chosen.

    Parameters
    ----------
    requested : {"auto", "fork", "forkserver", "spawn"}, optional
        ``None`` or ``"auto"``: ``fork`` while this process runs no other thread
        (workers start in milliseconds with every module loaded); else ``forkserver``
        (another thread, e.g. of a Dask client or a Jupyter kernel, is alive, and
        forking would copy its locks in whatever state they are; the fork server is
        started once, clean, with the task's module preloaded); else ``spawn``
        (every worker imports everything again, ~1 s). A named method is used as
        given.

    Returns
    -------
    (method, reason)

    Raises
    ------
    ConfigError
        For an unknown method, or one this platform does not have (key ``start_method``).
    """
    from ..errors import ConfigError

    available = multiprocessing.get_all_start_methods()
    if requested not in (None, "auto"):
        if requested not in START_METHODS:
            raise ConfigError(
                f"unknown start method {requested!r}; choose one of {', '.join(START_METHODS)}",
                key="start_method",
            )
        if requested not in available:
            raise ConfigError(
                f"start method {requested!r} is not available here (available: "
                f"{', '.join(available)})",
                key="start_method",
            )
        return requested, "requested"
    others = [t.name for t in threading.enumerate() if t is not threading.current_thread()]
    if "fork" in available and not others:
        return "fork", "no other thread in this process"
    if others:
        shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        why = f"{len(others)} other thread(s) alive ({shown}): forking would copy their locks"
    else:
        why = "fork is not available on this platform"
    if "forkserver" in available:
        return "forkserver", why + "; a fork server with the modules preloaded"
    return "spawn", why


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
    chunk_size: int | None = None,
    ntasks: int | None = None,
    start_method: str | None = None,
    info: dict[str, Any] | None = None,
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
        Maximum number of worker calls (chunks) in flight (default ``4 * workers``; on
        a Dask scheduler given by address, 4 times its worker threads).
    chunk_size : int, optional
        Tasks per worker call (default :func:`default_chunk_size`; ``serial`` ignores it).
    ntasks : int, optional
        Number of tasks, for the default chunk size (``tasks`` may be a generator).
    start_method : {"auto", "fork", "forkserver", "spawn"}, optional
        ``process`` only; default :func:`choose_start_method`.
    info : dict, optional
        Filled with what was decided: ``executor, workers, chunk_size`` and, on
        ``process``, ``start_method, start_reason`` (also logged at INFO).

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
    if chunk_size is not None and (
        isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1
    ):
        from ..errors import ConfigError

        raise ConfigError(f"must be a positive integer, got {chunk_size!r}", key="chunk_size")
    n = workers or default_workers()
    win = window or 4 * n
    info = {} if info is None else info
    info.update(executor=executor, workers=n)
    if executor == "serial":
        info["chunk_size"] = 1
        _log.info("serial executor: tasks run one after the other in this process")
        yield from _serial(fn, tasks)
    elif executor == "process":
        method, why = choose_start_method(start_method)
        size = chunk_size or default_chunk_size(executor, ntasks, n)
        info.update(start_method=method, start_reason=why, chunk_size=size)
        _log.info(
            "process executor: %d worker(s), start method %s (%s), %d task(s) per call",
            n,
            method,
            why,
            size,
        )
        yield from _process(fn, tasks, n, win, method, size)
    else:
        yield from _dask(fn, tasks, n, window, scheduler, chunk_size, ntasks, info)


def _serial(fn: Callable[..., Any], tasks: Iterable[Task]) -> Iterator[Outcome]:
    for key, args in tasks:
        try:
            result = fn(*args)
        except Exception as exc:  # recorded; KeyboardInterrupt and SystemExit propagate
            yield key, None, _describe(exc)
        else:
            yield key, result, None


def _context(method: str, fn: Callable[..., Any]) -> Any:
    ctx = multiprocessing.get_context(method)
    if method == "forkserver":
        # preloaded in the fork server when it starts (once per process): every worker
        # is then forked with the task's module and its dependencies already imported
        # (the sweep's, and the task's own module when it is an imported one)
        modules = {"safefilter.experiment.sweep"}
        module = getattr(fn, "__module__", None)
        if module and module != "__main__" and module in sys.modules:
            modules.add(module)
        ctx.set_forkserver_preload(sorted(modules))
    return ctx


def _pool(n: int, method: str, fn: Callable[..., Any]) -> ProcessPoolExecutor:
    # workers ignore Ctrl-C: the parent reports it once and shuts them down
    return ProcessPoolExecutor(
        max_workers=n, mp_context=_context(method, fn), initializer=_worker_init
    )


def _process(
    fn: Callable[..., Any], tasks: Iterable[Task], n: int, win: int, method: str, size: int
) -> Iterator[Outcome]:
    chunks = _chunks(tasks, size)
    pool = _pool(n, method, fn)
    pending: dict[Future, list[Task]] = {}
    suspects: list[Task] = []
    try:
        exhausted = False
        while True:
            while not suspects and not exhausted and len(pending) < win:
                try:
                    chunk = next(chunks)
                except StopIteration:
                    exhausted = True
                    break
                try:
                    pending[pool.submit(_run_chunk, fn, chunk)] = chunk
                except BrokenProcessPool:
                    suspects.extend(chunk)
            if not pending and not suspects:
                break
            if pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    chunk = pending.pop(fut)
                    exc = fut.exception()
                    if isinstance(exc, BrokenProcessPool):
                        suspects.extend(chunk)
                    elif exc is not None:  # e.g. a result that does not unpickle
                        for key, _args in chunk:
                            yield key, None, _describe(exc)
                    else:
                        yield from fut.result()
            if suspects and not pending:
                # the pool broke: rerun the tasks that were in flight one at a time
                pool.shutdown(wait=False, cancel_futures=True)
                yield from _isolated(fn, suspects, method)
                suspects = []
                pool = _pool(n, method, fn)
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


def _isolated(fn: Callable[..., Any], tasks: list[Task], method: str) -> Iterator[Outcome]:
    """Run tasks one at a time on a single worker: a dead worker names its task exactly."""
    pool = _pool(1, method, fn)
    try:
        for key, args in tasks:
            fut = pool.submit(fn, *args)
            exc = fut.exception()
            if isinstance(exc, BrokenProcessPool):
                pool.shutdown(wait=False, cancel_futures=True)
                pool = _pool(1, method, fn)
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
    fn: Callable[..., Any],
    tasks: Iterable[Task],
    n: int,
    window: int | None,
    scheduler: str | None,
    chunk_size: int | None,
    ntasks: int | None,
    info: dict[str, Any],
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
        slots = n
        if scheduler:
            try:
                workers = client.scheduler_info().get("workers", {})
                slots = sum(int(w.get("nthreads", 1)) for w in workers.values()) or n
            except Exception:  # noqa: BLE001 - only the default chunk size depends on it
                slots = n
        size = chunk_size or default_chunk_size("dask", ntasks, slots)
        win = window or 4 * slots  # a large cluster gets work for all its threads
        info.update(workers=slots, chunk_size=size, scheduler=scheduler)
        _log.info(
            "dask executor: %s, %d worker thread(s), %d task(s) per call",
            scheduler or "local cluster",
            slots,
            size,
        )
        chunks = _chunks(tasks, size)
        keys: dict[Any, list[Task]] = {}
        ac = as_completed()

        def submit_next() -> bool:
            try:
                chunk = next(chunks)
            except StopIteration:
                return False
            fut = client.submit(_run_chunk, fn, chunk, pure=False)
            keys[fut.key] = chunk
            ac.add(fut)
            return True

        for _ in range(win):
            if not submit_next():
                break
        for fut in ac:
            chunk = keys.pop(fut.key)
            if fut.status == "finished":
                try:
                    outcomes = fut.result()
                finally:
                    fut.release()
                yield from outcomes
            else:
                try:
                    exc = fut.exception()
                except Exception as err:  # cancelled or lost
                    exc = err
                fut.release()
                why = _describe(exc) if exc is not None else f"task {fut.status}"
                for key, _args in chunk:
                    yield key, None, why
            submit_next()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()

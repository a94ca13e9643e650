"""A real Dask cluster on this machine: a ``dask scheduler`` and workers as separate processes.

What ``--scheduler tcp://HOST:PORT`` talks to on a cluster, started here on one host for
the tests, the ``sweep`` benchmark and trying the option out::

    with TcpCluster(n_workers=2) as address:      # tcp://127.0.0.1:PORT
        run_sweep(cfg, "runs/x", executor="dask", scheduler=address)

The scheduler (``python -m distributed.cli.dask_scheduler``) listens on a free port
(``--port 0``) and writes its address to a scheduler file; each worker
(``python -m distributed.cli.dask_worker``, one thread, no nanny) reads that file. Every
wait has a deadline, so nothing hangs: the scheduler file within ``timeout``, every
worker's ``Registered to`` line within ``timeout``; a process that exits early is an
error with the end of its log. :meth:`TcpCluster.stop` terminates the workers, then the
scheduler (SIGTERM, then SIGKILL after 5 s), and is safe to call twice. As a last
resort the scheduler closes itself after ``idle_timeout`` seconds without work and the
workers after ``death_timeout`` seconds without a scheduler, so even a killed parent
leaves nothing behind for long.

The parent runs no thread for this (the logs are files, polled), so a process pool
started afterwards in the same process still forks.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["TcpCluster"]


class TcpCluster:
    """A Dask scheduler and ``n_workers`` single-threaded workers, each its own process.

    Parameters
    ----------
    n_workers : int, optional
        Worker processes (one thread each). Default 2.
    host : str, optional
        Interface to listen on. Default ``127.0.0.1``.
    timeout : float, optional
        Seconds to wait for the scheduler, and then for all workers. Default 60.
    idle_timeout : float, optional
        Seconds without work after which the scheduler closes itself. Default 600.
    death_timeout : float, optional
        Seconds a worker waits for a lost scheduler before closing. Default 30.
    """

    def __init__(
        self,
        n_workers: int = 2,
        *,
        host: str = "127.0.0.1",
        timeout: float = 60.0,
        idle_timeout: float = 600.0,
        death_timeout: float = 30.0,
    ) -> None:
        self.n_workers = n_workers
        self.host = host
        self.timeout = timeout
        self.idle_timeout = idle_timeout
        self.death_timeout = death_timeout
        self.address: str | None = None
        self._procs: list[subprocess.Popen] = []
        self._logs: list[Path] = []
        self._dir: tempfile.TemporaryDirectory | None = None

    # ------------------------------------------------------------------ processes

    def _popen(self, args: list[str], name: str) -> subprocess.Popen:
        assert self._dir is not None
        log = Path(self._dir.name) / f"{name}.log"
        self._logs.append(log)
        with open(log, "wb") as fh:
            proc = subprocess.Popen(
                [sys.executable, "-m", *args],
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=self._dir.name,
            )
        self._procs.append(proc)
        return proc

    def _tail(self, log: Path) -> str:
        try:
            text = log.read_text(errors="replace")
        except OSError:
            return ""
        return " | ".join(text.strip().splitlines()[-3:])

    def _wait(self, what: str, proc: subprocess.Popen, log: Path, ready: Any) -> None:
        deadline = time.monotonic() + self.timeout
        while not ready():
            if proc.poll() is not None:
                raise RuntimeError(
                    f"the Dask {what} exited with {proc.returncode}: {self._tail(log)}"
                )
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"the Dask {what} was not ready within {self.timeout:g} s: {self._tail(log)}"
                )
            time.sleep(0.05)

    def start(self) -> str:
        """Start the scheduler and the workers; return the scheduler's ``tcp://`` address.

        Returns
        -------
        str
            ``tcp://HOST:PORT``.

        Raises
        ------
        RuntimeError, TimeoutError
            When a process exits early or is not ready in time (everything started
            is stopped first).
        """
        self._dir = tempfile.TemporaryDirectory(prefix="safefilter-dask-")
        sched_file = Path(self._dir.name) / "scheduler.json"
        try:
            proc = self._popen(
                [
                    "distributed.cli.dask_scheduler",
                    "--host",
                    self.host,
                    "--port",
                    "0",
                    "--no-dashboard",
                    "--idle-timeout",
                    f"{self.idle_timeout:g}s",
                    "--scheduler-file",
                    str(sched_file),
                ],
                "scheduler",
            )

            def address() -> bool:
                try:
                    self.address = json.loads(sched_file.read_text())["address"]
                except (OSError, ValueError, KeyError):
                    return False
                return True

            self._wait("scheduler", proc, self._logs[-1], address)
            workers = []
            for i in range(self.n_workers):
                w = self._popen(
                    [
                        "distributed.cli.dask_worker",
                        "--scheduler-file",
                        str(sched_file),
                        "--host",
                        self.host,
                        "--nthreads",
                        "1",
                        "--no-nanny",
                        "--no-dashboard",
                        "--death-timeout",
                        f"{self.death_timeout:g}",
                        "--local-directory",
                        str(Path(self._dir.name) / f"worker-{i}"),
                        "--name",
                        f"worker-{i}",
                    ],
                    f"worker-{i}",
                )
                workers.append((w, self._logs[-1]))
            for i, (w, log) in enumerate(workers):
                self._wait(
                    f"worker {i}",
                    w,
                    log,
                    lambda log=log: "Registered to" in log.read_text(errors="replace"),
                )
        except BaseException:
            self.stop()
            raise
        assert self.address is not None
        return self.address

    def stop(self) -> None:
        """Stop the workers, then the scheduler (SIGTERM, then SIGKILL); safe to repeat."""
        for proc in reversed(self._procs):  # workers first, the scheduler last
            if proc.poll() is None:
                proc.terminate()
        for proc in reversed(self._procs):
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10.0)
        self._procs = []
        if self._dir is not None:
            self._dir.cleanup()
            self._dir = None

    @property
    def pids(self) -> list[int]:
        """Process ids of the scheduler and the workers (empty once stopped)."""
        return [p.pid for p in self._procs]

    def __enter__(self) -> str:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

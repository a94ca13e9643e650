"""The report of a parallel sweep, written by a helper process that starts with the command.

``safefilter run SWEEP.yaml`` (process executor, with the report) spends a second or so
on the report after the cases: importing matplotlib, loading its fonts and backend on the
first figure, then drawing. All of that but the drawing can happen earlier, while the
command itself imports numpy and sympy and validates the file and one of the two cores
is idle. :class:`ReportHelper` forks a process at the very start of the command (before
the heavy imports, so the fork is cheap); it imports the report module and draws a
throw-away figure to memory, then waits. Once ``results.json`` is written, the command
hands it the run folder and the helper runs the same :func:`~.report.write_report` the
command would have run, so the files are the same byte for byte.

Nothing is lost when the helper cannot help: it is only started from the main thread of
a process with no other thread (forking copies only the calling thread), and when it
fails in any way (it died, the report raised, a reply does not arrive) the command writes
the report itself, in-process, as before; an error of the report then surfaces from that
second attempt, exactly as it would have. The warnings the helper's report gave are
issued again in the command (``warnings.warn_explicit``), through the command's own
filters and format.
"""

from __future__ import annotations

import io
import multiprocessing
import signal
import threading
import warnings
from pathlib import Path
from typing import Any

__all__ = ["ReportHelper"]


def _warm() -> None:
    """Import what a report needs and draw a throw-away figure (fonts, Agg, PNG writer)."""
    from matplotlib.figure import Figure

    from . import report  # noqa: F401 - the import is the point
    from .figures import common  # noqa: F401

    fig = Figure(figsize=(3.0, 2.0), dpi=40, layout="constrained")
    ax = fig.add_subplot()
    ax.plot([0.0, 1.0], [1.0, 0.0], marker="o", label="warm-up")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title("warm-up")
    ax.legend()
    fig.savefig(io.BytesIO(), format="png")


def _helper_main(conn: Any) -> None:  # pragma: no cover - runs in the helper process
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the command handles Ctrl-C and ends us
    try:
        _warm()
    except Exception:  # noqa: BLE001, S110 - warming is an optimisation only
        pass
    try:
        msg = conn.recv()
    except (EOFError, OSError):
        return
    if msg is None:
        return
    caught: list[Any] = []
    try:
        from .report import write_report

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            paths = write_report(Path(msg))
        reply: tuple[Any, ...] = (
            "ok",
            [str(p) for p in paths],
            [(str(w.message), w.category, w.filename, w.lineno) for w in caught],
        )
    except BaseException as exc:  # noqa: BLE001 - the command retries in-process
        reply = ("error", f"{type(exc).__name__}: {exc}", [])
    try:
        conn.send(reply)
    except Exception:  # noqa: BLE001 - e.g. a warning category that does not pickle
        try:
            conn.send(("error", "reply could not be sent", []))
        except Exception:  # noqa: BLE001, S110
            pass


class ReportHelper:
    """A forked helper process that writes one run folder's report (see the module)."""

    def __init__(self, proc: Any, conn: Any) -> None:
        self._proc = proc
        self._conn = conn

    @classmethod
    def start(cls) -> ReportHelper | None:
        """Fork the helper now; ``None`` where forking is not safe or not available."""
        if threading.current_thread() is not threading.main_thread():
            return None
        if threading.active_count() > 1 or "fork" not in multiprocessing.get_all_start_methods():
            return None
        try:
            ctx = multiprocessing.get_context("fork")
            mine, theirs = ctx.Pipe()
            proc = ctx.Process(
                target=_helper_main, args=(theirs,), name="safefilter-report", daemon=True
            )
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                proc.start()
            finally:
                signal.signal(signal.SIGINT, previous)
            theirs.close()
        except (OSError, ValueError):
            return None
        return cls(proc, mine)

    def write_report(self, run_dir: str | Path) -> list[Path]:
        """The report of ``run_dir`` by the helper; in this process if the helper fails."""
        reply = self._ask(str(run_dir))
        if reply is not None and reply[0] == "ok":
            _, paths, caught = reply
            registry: dict[Any, Any] = {}
            for message, category, filename, lineno in caught:
                warnings.warn_explicit(message, category, filename, lineno, registry=registry)
            return [Path(p) for p in paths]
        from .report import write_report

        return write_report(run_dir)

    def _ask(self, run_dir: str) -> tuple[Any, ...] | None:
        conn = self._conn
        if conn is None:
            return None
        reply: Any = None
        try:
            conn.send(run_dir)
            while not conn.poll(0.05):
                if not self._proc.is_alive():
                    break  # died without a reply (or replied just before: polled below)
            if conn.poll(0):
                reply = conn.recv()
        except (EOFError, OSError):
            reply = None
        self._conn = None
        try:
            conn.close()
        except OSError:
            pass
        self._proc.join(2.0)  # it ends once it replied
        if self._proc.is_alive():
            self._proc.terminate()
        return reply if isinstance(reply, tuple) and len(reply) == 3 else None

    def close(self) -> None:
        """End the helper if it was not used (it has written nothing then)."""
        if self._conn is None:
            return
        try:
            self._conn.close()
        except OSError:
            pass
        self._conn = None
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(1.0)

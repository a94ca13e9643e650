"""Issue 10, classes 5 and 7: interruptions, broken pipes and Dask scheduler faults.

Ctrl-C ends every command with exit status 130 and one line (no traceback, also
from the workers of a sweep); a plain run resumes after Ctrl-C as the message says;
a closed stdout is not an error; a bad, silent or garbage-speaking scheduler is a
one-line error within the connect time-out.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from safefilter import cli
from safefilter.errors import SchedulerError
from safefilter.experiment import executors
from safefilter.experiment.config import parse_config
from safefilter.experiment.executors import check_scheduler_address
from safefilter.experiment.sweep import run_sweep

ROOT = Path(__file__).resolve().parents[1]
PAPER = yaml.safe_load((ROOT / "configs" / "paper_counterexample.yaml").read_text())
CLI = [sys.executable, "-m", "safefilter.cli"]


def slow_config(sweep: bool) -> dict:
    data = copy.deepcopy(PAPER)
    data.pop("compare")
    data.pop("output")
    data["simulation"]["t_final"] = 3.0
    data["simulation"]["max_events"] = 1_000_000
    data["triggers"] = [
        {"label": "quick", "type": "periodic", "period": 0.1},
        {"label": "slow", "type": "periodic", "period": 0.00002},  # 150000 solves
    ]
    if sweep:
        data["sweep"] = {"values": {"triggers.quick.period": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]}}
    return data


def start(cfg: Path, out: Path, *extra: str) -> subprocess.Popen:
    cmd = [*CLI, "run", str(cfg), "--out", str(out), "--no-report", "-q", *extra]
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )


def wait_for(pred, proc: subprocess.Popen, timeout: float = 90) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no progress"
        time.sleep(0.02)


def interrupt(proc: subprocess.Popen) -> tuple[int, str, float]:
    t0 = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err, time.monotonic() - t0


def test_ctrl_c_of_a_plain_run_resumes(tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(slow_config(sweep=False)))
    out = tmp_path / "o"
    proc = start(cfg, out)
    wait_for(lambda: (out / "trajectories" / "quick.json").exists(), proc)
    time.sleep(0.2)
    rc, err, took = interrupt(proc)
    assert rc == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("interrupted:") and "resume" in err
    assert not (out / "results.json").exists()
    proc = start(cfg, out)
    proc.communicate(timeout=300)
    assert proc.returncode == 0
    data = json.loads((out / "results.json").read_text())
    assert data["resumed_runs"] == 1  # as the message promised


@pytest.mark.parametrize("executor", ["process", "dask"])
def test_ctrl_c_of_a_sweep_prints_one_line(executor: str, tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(slow_config(sweep=True)))
    out = tmp_path / "o"
    proc = start(cfg, out, "--executor", executor, "--workers", "2")
    time.sleep(6.0 if executor == "dask" else 3.0)  # workers are busy with the slow trigger
    rc, err, took = interrupt(proc)
    assert rc == 130, err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("warning:")]
    assert "Traceback" not in err, err
    assert lines == ["interrupted: finished sweep cases are kept; rerun the same command to resume"]
    assert took < 20


def test_keyboard_interrupt_inside_a_command_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def boom(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "cmd_validate", boom)
    previous = signal.getsignal(signal.SIGINT)
    try:
        rc = cli.main(["validate", "x.yaml"])
    finally:
        signal.signal(signal.SIGINT, previous)
    err = capsys.readouterr().err
    assert rc == 130 and err.strip() == "interrupted"


def test_broken_pipe_is_quiet() -> None:
    proc = subprocess.Popen(
        [*CLI, "list"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
    )
    proc.stdout.read(10)
    proc.stdout.close()  # like `| head -c 10`
    err = proc.stderr.read().decode()
    proc.wait(timeout=60)
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err


# ------------------------------------------------------------------ class 7: the scheduler


@pytest.mark.parametrize(
    "address",
    ["not a url", "", "tcp://", "tcp://host", "tcp://host:0", "tcp://host:70000",
     "http://host:8786", "tcp://ho st:1", "tcp://host:12ab", "tcp://[zz]:1", "x" * 400,
     "tcp://host:8786/path", "tcp://-bad:1", "\x00:1"],
)  # fmt: skip
def test_bad_scheduler_addresses(address: str) -> None:
    with pytest.raises(SchedulerError) as info:
        check_scheduler_address(address)
    assert info.value.key == "scheduler" and "\n" not in str(info.value)


@pytest.mark.parametrize(
    "address, normal",
    [("tcp://127.0.0.1:8786", "tcp://127.0.0.1:8786"), ("localhost:8786", "tcp://localhost:8786"),
     ("tls://sched.example.org:443", "tls://sched.example.org:443"), ("tcp://[::1]:8786", "tcp://[::1]:8786")],
)  # fmt: skip
def test_good_scheduler_addresses(address: str, normal: str) -> None:
    assert check_scheduler_address(address) == normal


class Server:
    """A TCP server that stays silent, or sends garbage, on every connection."""

    def __init__(self, reply: bytes | None) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = self.sock.getsockname()[1]
        self.reply = reply
        self.conns: list[socket.socket] = []
        threading.Thread(target=self.serve, daemon=True).start()

    def serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)
            if self.reply is not None:
                try:
                    conn.sendall(self.reply)
                except OSError:
                    pass

    def close(self) -> None:
        for c in self.conns:
            c.close()
        self.sock.close()


def small_sweep() -> object:
    data = copy.deepcopy(PAPER)
    data.pop("compare")
    data.pop("output")
    data["simulation"]["t_final"] = 0.2
    data["sweep"] = {"values": {"triggers.superset.b": [0.3, 0.5]}}
    return parse_config(data)


@pytest.mark.parametrize(
    "reply", [None, b"garbage" * 100, b"\x00" * 8], ids=["silent", "garbage", "zero"]
)
def test_silent_or_garbage_scheduler_is_a_bounded_error(
    reply, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT", 1.5)
    server = Server(reply)
    try:
        t0 = time.monotonic()
        with pytest.raises(SchedulerError, match="cannot connect to the Dask scheduler"):
            run_sweep(
                small_sweep(),
                tmp_path / "o",
                executor="dask",
                scheduler=f"tcp://127.0.0.1:{server.port}",
            )
        assert time.monotonic() - t0 < 15
    finally:
        server.close()
    assert not (tmp_path / "o" / "results.json").exists()


def test_refused_connection_is_a_one_line_error(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.run(
        [*CLI, "run", str(ROOT / "configs" / "paper_superset_b_sweep.yaml"), "--out",
         str(tmp_path / "o"), "--executor", "dask", "--scheduler", f"127.0.0.1:{port}"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("error:") == 1 and "Traceback" not in proc.stderr


def test_ctrl_c_during_startup_is_one_line_and_exit_130(tmp_path):
    """Interrupts sent 40-200 ms after start land in the package import, the deferred
    import of the compiled dependencies, or the run: always one line and 130."""
    import re
    import shutil
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    cfg = Path(__file__).resolve().parents[1] / "configs" / "paper_counterexample.yaml"
    exe = shutil.which("safefilter") or sys.executable
    cmd = [exe] if exe.endswith("safefilter") else [sys.executable, "-m", "safefilter.cli"]
    bad = []
    early = 0
    for k, delay in enumerate((0.04, 0.06, 0.08, 0.1, 0.15, 0.2)):
        out = tmp_path / f"o{k}"
        p = subprocess.Popen(
            [*cmd, "run", str(cfg), "--out", str(out)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
        if p.returncode == 0:
            continue  # finished before the signal (a fast machine)
        if err.startswith("Fatal Python error: init_import_site") or (
            "KeyboardInterrupt" in err and not re.search(r'File "[^"]*/safefilter/[^"]*\.py"', err)
        ):
            # (a loaded machine: the signal came while the interpreter imported its own
            # site module, or while it found and loaded safefilter.cli, before any line of
            # the package ran (no frame of it in the traceback); no program can handle it)
            early += 1
            continue
        if p.returncode != 130 or len(err.strip().splitlines()) != 1 or "Traceback" in err:
            bad.append((delay, p.returncode, err[:300]))
    assert not bad, bad
    assert early < 6, "every signal came before the interpreter started: nothing was tested"

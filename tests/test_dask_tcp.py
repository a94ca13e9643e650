"""Dask for real (issue 12, item 4): ``--scheduler tcp://...`` against separate processes.

A ``dask scheduler`` and two ``dask worker`` processes are started on 127.0.0.1 (free
ports: the scheduler listens on port 0 and writes its address to a file), a sweep runs
through the command line against that address, and its rows must be those of a serial
run. The fixture always stops the processes, and every wait has a deadline.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from safefilter.experiment.tcpcluster import TcpCluster

sys.path.insert(0, str(Path(__file__).parent))
from test_sweep import read_rows, small_config  # noqa: E402

#: 12 cases: 3 values of b times 4 initial states (chunked 2 per call on 2 workers)
CASES = {
    "x0": {"points": [[0.5, 0.0], [0.0, -0.7], [-0.3, 0.3], [0.2, 0.6]]},
    "values": {"triggers.superset.b": [0.3, 0.6, 0.9]},
}


@pytest.fixture
def tcp_cluster(request):
    cluster = TcpCluster(n_workers=2, host="127.0.0.1", timeout=30.0, idle_timeout=120.0)
    request.addfinalizer(cluster.stop)  # also when start() or the test fails
    address = cluster.start()
    pids = cluster.pids
    assert len(pids) == 3
    yield address, pids


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    try:  # a zombie (exited, not yet reaped) is not alive
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "safefilter.cli", *args],
        capture_output=True,
        text=True,
        timeout=90,
        cwd=cwd,
    )


def test_sweep_through_a_real_scheduler_matches_serial(tmp_path: Path, tcp_cluster):
    address, _ = tcp_cluster
    assert address.startswith("tcp://127.0.0.1:")
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(small_config(CASES)))
    serial = _run(["run", str(path), "--out", str(tmp_path / "serial"), "--executor", "serial",
                   "--no-report"], tmp_path)  # fmt: skip
    assert serial.returncode == 0, serial.stderr
    dask = _run(["run", str(path), "--out", str(tmp_path / "dask"), "--executor", "dask",
                 "--scheduler", address, "--no-report"], tmp_path)  # fmt: skip
    assert dask.returncode == 0, dask.stderr
    # same cases, same order, same numbers (timing columns aside)
    rows_serial = read_rows(tmp_path / "serial" / "runs.csv")
    rows_dask = read_rows(tmp_path / "dask" / "runs.csv")
    assert len(rows_serial) == 12 * 2
    assert rows_dask == rows_serial
    # the output says where the cases ran and how they were chunked
    line = [ln for ln in dask.stdout.splitlines() if ln.startswith("executor:")]
    assert line == [f"executor: dask at {address}, 2 worker thread(s), 2 case(s) per call"]
    # the cluster given by address is not the command's to close: a second run works
    again = _run(["run", str(path), "--out", str(tmp_path / "dask2"), "--executor", "dask",
                  "--scheduler", address, "--chunk-size", "5", "-q", "--no-report"], tmp_path)  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert read_rows(tmp_path / "dask2" / "runs.csv") == rows_serial


def test_the_cluster_is_stopped(tmp_path: Path):
    cluster = TcpCluster(n_workers=2, timeout=30.0)
    with cluster:
        pids = cluster.pids
        assert all(_alive(p) for p in pids)
    assert cluster.pids == []
    assert not any(_alive(p) for p in pids)
    cluster.stop()  # twice is harmless


def test_a_scheduler_that_cannot_start_is_an_error_and_leaves_nothing(tmp_path: Path):
    cluster = TcpCluster(n_workers=2, host="256.0.0.1", timeout=30.0)  # not an address
    with pytest.raises((RuntimeError, TimeoutError), match="the Dask scheduler"):
        cluster.start()
    assert cluster.pids == []

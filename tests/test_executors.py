"""Executors: the process pool's start method, chunked tasks, what a run says it did.

Issue 12, items 3 and 4. The start method of the process executor is chosen on purpose
(``fork`` with no other thread alive; ``forkserver`` once a Dask client or a Jupyter
kernel left threads running; never a silent ``spawn``) and stated in the log, in
``results.json`` and in the command's output. Chunking groups tasks per worker call;
the outcomes, and the rows of a sweep, must not depend on it.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from safefilter.errors import ConfigError
from safefilter.experiment import executors
from safefilter.experiment.config import parse_config
from safefilter.experiment.executors import (
    MAX_CHUNK,
    choose_start_method,
    default_chunk_size,
    run_tasks,
)
from safefilter.experiment.sweep import run_sweep

sys.path.insert(0, str(Path(__file__).parent))
from test_sweep import FOUR_CASES, read_rows, small_config, without_timing  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FORK = "fork" in __import__("multiprocessing").get_all_start_methods()


def _square_or_fail(x: int) -> int:
    if x == 4:
        raise ValueError("bad case")
    if x == 7:
        os._exit(3)  # the worker dies
    return x * x


# ------------------------------------------------------------------ the start method


@pytest.mark.skipif(not FORK, reason="fork is POSIX-only")
def test_no_other_thread_means_fork():
    # a fresh interpreter: the test session itself may run threads (of earlier Dask tests)
    code = "from safefilter.experiment.executors import choose_start_method as c; print(c())"
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert proc.stdout.startswith("('fork', 'no other thread")


@pytest.mark.skipif(not FORK, reason="fork is POSIX-only")
def test_a_live_thread_means_forkserver_not_spawn():
    stop = threading.Event()
    t = threading.Thread(target=stop.wait, name="busy-thread", daemon=True)
    t.start()
    try:
        method, why = choose_start_method()
    finally:
        stop.set()
        t.join()
    assert method == "forkserver"
    assert "busy-thread" in why and "thread" in why


def test_a_named_start_method_is_used_and_a_bad_one_is_a_config_error():
    assert choose_start_method("spawn") == ("spawn", "requested")
    with pytest.raises(ConfigError, match="unknown start method 'vfork'") as err:
        choose_start_method("vfork")
    assert err.value.key == "start_method"


@pytest.mark.skipif(not FORK, reason="fork is POSIX-only")
def test_after_a_dask_client_in_this_process_the_pool_uses_a_fork_server(tmp_path, caplog):
    """A Jupyter user ran Dask, then a process sweep: deliberate, stated, same rows."""
    import distributed

    with (
        distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=None) as c,
        distributed.Client(c) as client,
    ):
        assert client.submit(sum, [1, 2]).result() == 3
    # the client is closed, but distributed leaves threads behind (its offload thread)
    assert threading.active_count() > 1
    cfg = parse_config(small_config(FOUR_CASES))
    serial = run_sweep(cfg, tmp_path / "serial", executor="serial")
    with caplog.at_level(logging.INFO, logger="safefilter.experiment.executors"):
        data = run_sweep(cfg, tmp_path / "process", executor="process", workers=2)
    ex = data["execution"]
    assert ex["start_method"] == "forkserver"
    assert "thread" in ex["start_reason"]
    assert any("start method forkserver" in r.getMessage() for r in caplog.records)
    assert read_rows(tmp_path / "serial" / "runs.csv") == read_rows(
        tmp_path / "process" / "runs.csv"
    )
    assert without_timing(serial) == without_timing(data)


def test_the_command_line_states_the_start_method(tmp_path: Path):
    import yaml

    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(small_config(FOUR_CASES)))
    args = [sys.executable, "-m", "safefilter.cli", "run", str(path), "--out", str(tmp_path / "o")]
    proc = subprocess.run(
        [*args, "--executor", "process", "--workers", "2", "--no-report"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("executor:")]
    assert len(line) == 1
    expected = "fork (no other thread" if FORK else "spawn"
    assert line[0].startswith(f"executor: process, 2 worker(s), start method {expected}")
    # two triggers per case: one call per case and trigger (1 case(s) per call otherwise)
    assert line[0].endswith("one call per case and trigger")


def test_bad_chunk_size_and_start_method_are_one_line_errors(tmp_path: Path):
    import yaml

    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(small_config(FOUR_CASES)))
    base = [sys.executable, "-m", "safefilter.cli", "run", str(path), "--out", str(tmp_path / "o")]
    for extra, needle in (
        (["--chunk-size", "0"], "error: --chunk-size: must be a positive integer, got 0"),
        (["--start-method", "vfork"], "--start-method: invalid choice: 'vfork'"),
    ):
        proc = subprocess.run(
            [*base, *extra], capture_output=True, text=True, timeout=60, cwd=tmp_path
        )
        assert proc.returncode == 2
        assert proc.stderr.count("\n") == 1 and needle in proc.stderr
    cfg = parse_config(small_config(FOUR_CASES))
    with pytest.raises(ConfigError, match="got 0") as err:
        run_sweep(cfg, tmp_path / "p", chunk_size=0)
    assert err.value.key == "chunk_size"
    with pytest.raises(ConfigError) as err:
        run_sweep(cfg, tmp_path / "p", start_method="vfork")
    assert err.value.key == "start_method"


# ------------------------------------------------------------------ chunks


def test_default_chunk_size():
    assert default_chunk_size("process", 256, 2) == 1
    assert default_chunk_size("serial", 256, 2) == 1
    assert default_chunk_size("dask", 256, 2) == 32  # four calls per worker thread
    assert default_chunk_size("dask", 7, 2) == 1
    assert default_chunk_size("dask", 9, 2) == 2
    assert default_chunk_size("dask", 10**6, 2) == MAX_CHUNK
    assert default_chunk_size("dask", None, 2) == 1


@pytest.mark.parametrize("size", [1, 3, 20])
def test_chunked_process_tasks_give_one_outcome_per_task(size: int):
    tasks = [(i, (i,)) for i in range(10)]
    info: dict = {}
    out = {
        k: (r, e)
        for k, r, e in run_tasks(
            _square_or_fail, tasks, executor="process", workers=2, chunk_size=size, info=info
        )
    }
    assert info["chunk_size"] == size and info["start_method"] in executors.START_METHODS
    assert sorted(out) == list(range(10))
    # a task that raises fails alone; a task that kills its worker is found and fails alone
    assert out[4] == (None, "ValueError: bad case")
    assert out[7][0] is None and "died" in out[7][1]
    assert {k: r for k, (r, e) in out.items() if e is None} == {
        i: i * i for i in range(10) if i not in (4, 7)
    }


def test_chunked_sweep_rows_are_identical(tmp_path: Path):
    cfg = parse_config(small_config(FOUR_CASES))
    a = run_sweep(cfg, tmp_path / "serial", executor="serial")
    b = run_sweep(cfg, tmp_path / "chunked", executor="process", workers=2, chunk_size=3)
    assert b["execution"]["chunk_size"] == 3
    assert read_rows(tmp_path / "serial" / "runs.csv") == read_rows(
        tmp_path / "chunked" / "runs.csv"
    )
    assert without_timing(a) == without_timing(b)


def test_the_executor_line_of_the_output():
    from safefilter.cli import execution_line

    assert execution_line({"executor": "serial"}) == "executor: serial (in this process)"
    line = execution_line(
        {"executor": "dask", "scheduler": "tcp://127.0.0.1:8786", "workers": 2, "chunk_size": 32}
    )
    assert line == "executor: dask at tcp://127.0.0.1:8786, 2 worker thread(s), 32 case(s) per call"


def test_script_without_main_guard_is_not_needed_with_fork(tmp_path: Path):
    """The README's CLI use never needs a main guard: the command line forks (no threads)."""
    script = tmp_path / "s.py"
    script.write_text(
        textwrap.dedent(
            """
            from safefilter.experiment.executors import run_tasks
            import operator
            print(sorted(run_tasks(operator.neg, [(i, (i,)) for i in range(3)],
                                   executor="process", workers=2)))
            """
        )
    )
    if not FORK:
        pytest.skip("fork is POSIX-only")
    proc = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=60, check=True
    )
    assert proc.stdout.strip() == "[(0, 0, None), (1, -1, None), (2, -2, None)]"


def test_a_case_file_left_damaged_by_a_crash_is_recomputed(tmp_path: Path):
    """Case files are renamed into place without an fsync each: what a crash can leave
    (an empty or a truncated file) must read as missing and be recomputed."""
    cfg = parse_config(small_config(FOUR_CASES))
    run_sweep(cfg, tmp_path / "ref", executor="serial")
    out = tmp_path / "run"
    run_sweep(cfg, out, executor="serial")
    cases = sorted((out / "cases").iterdir())
    cases[0].write_text("")
    text = cases[2].read_text()
    cases[2].write_text(text[: len(text) // 2])
    again = run_sweep(cfg, out, executor="serial")
    assert again["resumed_cases"] == 2 and again["computed_cases"] == 2
    assert read_rows(out / "runs.csv") == read_rows(tmp_path / "ref" / "runs.csv")

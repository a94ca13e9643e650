"""An interrupted sweep resumes: nothing finished is lost, nothing is computed twice.

The sweep runs as a real ``safefilter run`` subprocess; it is interrupted twice, once
with Ctrl-C (SIGINT) and once with SIGKILL (no cleanup at all), each time after some
case files exist, then rerun to completion. The resumed runs.csv must equal that of
an uninterrupted run (apart from the timing columns), and the last run must have
computed exactly the cases that were missing.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from safefilter.experiment.config import parse_config
from safefilter.experiment.sweep import run_sweep

sys.path.insert(0, str(Path(__file__).parent))
from test_sweep import read_rows, small_config  # noqa: E402

N_CASES = 12


def sweep_file(tmp_path: Path) -> Path:
    bs = [round(0.1 + 0.05 * i, 2) for i in range(N_CASES)]
    cfg = small_config({"values": {"triggers.superset.b": bs}}, t_final=3.0)
    cfg["triggers"][1]["period"] = 0.00025  # 12000 scheduled solves: a case takes a while
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def case_files(out: Path) -> list[Path]:
    folder = out / "cases"
    return sorted(folder.glob("case_*.json")) if folder.is_dir() else []


def start(cfg: Path, out: Path) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "safefilter.cli",
        "run",
        str(cfg),
        "--executor",
        "serial",
        "--out",
        str(out),
        "--no-report",
        "-q",
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def interrupt_after(proc: subprocess.Popen, out: Path, n_files: int, sig: int) -> None:
    deadline = time.monotonic() + 60
    while len(case_files(out)) < n_files:
        assert proc.poll() is None, (
            f"the sweep ended before {n_files} case files: {proc.stderr.read()}"
        )
        assert time.monotonic() < deadline, "no progress"
        time.sleep(0.01)
    proc.send_signal(sig)
    proc.wait(timeout=30)


def test_interrupted_sweep_resumes_and_recomputes_only_missing_cases(tmp_path: Path):
    cfg = sweep_file(tmp_path)
    ref = tmp_path / "reference"
    reference = run_sweep(parse_config(yaml.safe_load(cfg.read_text())), ref, executor="serial")
    assert reference["failed_cases"] == [] and reference["computed_cases"] == N_CASES

    out = tmp_path / "run"
    # 1. Ctrl-C: the CLI says how to resume and exits with 130
    proc = start(cfg, out)
    interrupt_after(proc, out, 3, signal.SIGINT)
    assert proc.returncode == 130
    assert "rerun the same command to resume" in proc.stderr.read()
    assert not (out / "results.json").exists()
    after_int = len(case_files(out))
    assert 3 <= after_int < N_CASES

    # 2. SIGKILL: no handler runs; the finished cases are on disk, whole
    proc = start(cfg, out)
    interrupt_after(proc, out, after_int + 3, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    kept = case_files(out)
    assert after_int + 3 <= len(kept) < N_CASES
    for p in kept:  # each case file is complete JSON (written to a temporary file, then renamed)
        assert len(json.loads(p.read_text())["rows"]) == 2
    mtimes = {p.name: p.stat().st_mtime_ns for p in kept}
    results = out / "results.json"
    assert not results.exists() or json.loads(results.read_text())

    # 3. rerun the same command: only the missing cases are computed
    proc = start(cfg, out)
    proc.wait(timeout=120)
    assert proc.returncode == 0, proc.stderr.read()
    data = json.loads(results.read_text())
    assert data["resumed_cases"] == len(kept)
    assert data["computed_cases"] == N_CASES - len(kept)
    assert data["failed_cases"] == []
    assert {p.name: p.stat().st_mtime_ns for p in kept} == mtimes  # not rewritten
    assert len(case_files(out)) == N_CASES
    assert not list((out / "cases").glob(".*.tmp"))
    assert read_rows(out / "runs.csv") == read_rows(ref / "runs.csv")
    ref_data = json.loads((ref / "results.json").read_text())
    assert data["aggregate"] == ref_data["aggregate"]
    assert data["config"] == ref_data["config"] and data["safefilter_version"]

"""The ``safefilter`` command line: run, validate, list and the usage errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safefilter.cli import main

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper_counterexample.yaml"


def test_run_paper_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    rc = main(["run", str(PAPER), "--out", str(out), "--no-report"])
    stdout = capsys.readouterr().out
    assert rc == 0
    header = stdout.splitlines()[0].split()
    assert header[:4] == ["trigger", "type", "status", "solves"]
    for label in ("naive", "superset", "periodic-miet"):
        assert any(line.startswith(label + " ") for line in stdout.splitlines()), stdout
    assert f"results: {out / 'results.json'}" in stdout
    data = json.loads((out / "results.json").read_text())
    runs = {r["label"]: r for r in data["runs"]}
    assert set(runs) == {"naive", "superset", "periodic-miet"}
    assert all(r["status"] == "completed" and r["safe"] for r in runs.values())
    assert runs["superset"]["miet_respected"] is True
    assert runs["superset"]["solves"] < runs["naive"]["solves"]
    assert (out / "trajectories" / "superset.npz").is_file()


def test_run_quiet_prints_only_the_results_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "exp.yaml"
    text = PAPER.read_text().replace("t_final: 6.769", "t_final: 0.5")
    cfg.write_text(text)
    rc = main(["run", str(cfg), "--out", str(tmp_path / "o"), "--no-report", "--quiet"])
    lines = capsys.readouterr().out.splitlines()
    assert rc == 0
    assert lines == [f"results: {tmp_path / 'o' / 'results.json'}"]


def test_validate_ok(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["validate", str(PAPER)])
    out = capsys.readouterr()
    assert rc == 0
    assert out.err == ""
    assert "ok (paper-counterexample: 2 states, 1 inputs, 1 barrier(s), 3 trigger(s))" in out.out
    assert "superset: superset, MIET bound 0.004328" in out.out


def test_list(capsys: pytest.CaptureFixture[str]) -> None:
    from safefilter.qp import available_solvers

    rc = main(["list"])
    out = capsys.readouterr().out
    assert rc == 0
    sections = ["built-in systems:", "triggers:", "QP solvers:"]
    assert [line for line in out.splitlines() if line in sections] == sections
    assert "paper_counterexample" in out
    for trig in ("periodic", "naive", "strong", "superset", "direct"):
        assert f"  {trig} " in out
    solvers = out.split("QP solvers:")[1].split()
    assert solvers == available_solvers()


def test_workers_zero(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["run", str(PAPER), "--workers", "0"])
    err = capsys.readouterr().err.splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error: --workers:")


@pytest.mark.parametrize("out", ["", "  "])
def test_empty_out_is_refused(
    out: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)  # (a run into the default folder would land here)
    rc = main(["run", str(PAPER), "--out", out])
    err = capsys.readouterr().err.splitlines()
    assert rc == 2
    assert err == [f"error: --out: must be a folder path, got {out!r}"]
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("command", ["run", "validate"])
def test_missing_file(command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main([command, str(tmp_path / "nope.yaml")])
    err = capsys.readouterr().err.splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error: ") and "not found" in err[0]


def test_directory_instead_of_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["validate", str(tmp_path)])
    err = capsys.readouterr().err.splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ")


def test_no_command_prints_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage" in capsys.readouterr().out


def test_unknown_command_is_a_one_line_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["frobnicate"])
    assert info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")

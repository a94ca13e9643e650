"""Issue 10, class 4: the run-folder protocol.

Lock file, results removed first and written last, unique file names from labels,
a resumable plain run, and a sweep cache key that includes every swept path.
"""

from __future__ import annotations

import copy
import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from safefilter.errors import ConfigError, RunFolderBusyError
from safefilter.experiment import runner as runner_mod
from safefilter.experiment.config import parse_config
from safefilter.experiment.runner import run_experiment, run_folder_lock, trajectory_names
from safefilter.experiment.sweep import run_sweep

sys.path.insert(0, str(Path(__file__).parent))
from test_sweep import small_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAPER = yaml.safe_load((ROOT / "configs" / "paper_counterexample.yaml").read_text())


def quick(labels: list[str] | None = None) -> dict:
    data = copy.deepcopy(PAPER)
    data.pop("compare")
    data.pop("output")
    data["simulation"]["t_final"] = 0.3
    if labels is not None:
        data["triggers"] = [
            {"label": lab, "type": "periodic", "period": 0.01 * (i + 1)}
            for i, lab in enumerate(labels)
        ]
    return data


def assert_consistent(out: Path) -> dict:
    """Every record of results.json points at its own trajectory (same run_id, same solves)."""
    data = json.loads((out / "results.json").read_text())
    files = [r["trajectory"] for r in data["runs"]]
    assert len(set(files)) == len(files)
    assert len({f.casefold() for f in files}) == len(files)
    for r in data["runs"]:
        with np.load(out / r["trajectory"], allow_pickle=False) as npz:
            assert str(npz["run_id"]) == r["run_id"]
            assert npz["event_times"].size == r["solves"]
    return data


@pytest.mark.parametrize(
    "labels",
    [["a b", "a_b"], ["x", "X"], ["p.q", "p q", "p_q", "p,q"], ["run", "run "]],
)
def test_labels_with_the_same_safe_name_write_distinct_files(
    labels: list[str], tmp_path: Path
) -> None:
    try:
        cfg = parse_config(quick(labels))
    except ConfigError:
        pytest.skip("labels refused by validation")
    run_experiment(cfg, tmp_path / "o")
    data = assert_consistent(tmp_path / "o")
    assert [r["label"] for r in data["runs"]] == labels


def test_trajectory_names_keep_safe_labels_and_are_injective() -> None:
    names = trajectory_names(["superset", "periodic-miet", "a b", "a_b", "A_B"])
    assert names["superset"] == "superset" and names["periodic-miet"] == "periodic-miet"
    assert len({n.casefold() for n in names.values()}) == 5


class Boom(KeyboardInterrupt):
    pass


def test_killed_run_leaves_no_old_results_and_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "o"
    cfg = parse_config(quick())
    run_experiment(cfg, out)
    (out / "report.md").write_text("old report")
    real = runner_mod.run_trigger
    calls: list[str] = []

    def flaky(built, trig, *a, **k):
        calls.append(trig.label)
        if len(calls) == 2:
            raise Boom()
        return real(built, trig, *a, **k)

    monkeypatch.setattr(runner_mod, "run_trigger", flaky)
    # a changed file: nothing of the first run may be reused, and the old results go first
    data2 = quick()
    data2["simulation"]["t_final"] = 0.25
    with pytest.raises(Boom):
        run_experiment(parse_config(data2), out)
    assert not (out / "results.json").exists()
    assert not (out / "report.md").exists()
    monkeypatch.setattr(runner_mod, "run_trigger", real)
    data = run_experiment(parse_config(data2), out)
    assert data["resumed_runs"] == 1  # the run finished before the interrupt
    assert data["scenario"]["t_final"] == 0.25
    assert_consistent(out)
    for r in data["runs"]:
        with np.load(out / r["trajectory"]) as npz:
            assert npz["t"][-1] <= 0.25 + 1e-12


def test_second_run_into_a_locked_folder_fails_at_once(tmp_path: Path) -> None:
    out = tmp_path / "o"
    with run_folder_lock(out):
        with pytest.raises(RunFolderBusyError, match="in use"):
            run_experiment(parse_config(quick()), out)
        with pytest.raises(RunFolderBusyError):
            run_sweep(
                parse_config(small_config({"values": {"triggers.superset.b": [0.3]}})),
                out,
                executor="serial",
            )
    run_experiment(parse_config(quick()), out)  # released
    assert_consistent(out)


def test_lock_is_released_when_the_holder_dies(tmp_path: Path) -> None:
    import subprocess

    out = tmp_path / "o"
    code = (
        "import os, sys; from safefilter.experiment.runner import run_folder_lock\n"
        f"cm = run_folder_lock({str(out)!r}); cm.__enter__(); os._exit(0)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    with run_folder_lock(out):
        pass


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_sweep_resumed_after_adding_a_swept_key_has_its_column(tmp_path: Path) -> None:
    out = tmp_path / "s"
    first = small_config({"values": {"triggers.superset.b": [0.3, 0.6]}})
    run_sweep(parse_config(first), out, executor="serial")
    # the new key's value equals the file's own: same configuration, one more column
    second = small_config(
        {"values": {"triggers.superset.b": [0.3, 0.6], "triggers.periodic.period": [0.05]}}
    )
    data = run_sweep(parse_config(second), out, executor="serial")
    assert data["resumed_cases"] == 0 and data["computed_cases"] == 2
    rows = read_csv(out / "runs.csv")
    assert rows and all(r["triggers.periodic.period"] == "0.05" for r in rows)
    # and a third run of the same file reuses everything
    data = run_sweep(parse_config(second), out, executor="serial")
    assert data["resumed_cases"] == 2


def test_symlinked_subfolder_out_of_the_run_folder_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "o"
    outside = tmp_path / "outside"
    out.mkdir()
    outside.mkdir()
    (out / "trajectories").symlink_to(outside, target_is_directory=True)
    with pytest.raises(ConfigError, match="leads out of the run folder"):
        run_experiment(parse_config(quick()), out)
    assert list(outside.iterdir()) == []

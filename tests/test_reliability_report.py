"""Issue 10, class 6: ``report`` on a damaged run folder warns and skips, never a traceback."""

from __future__ import annotations

import copy
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from safefilter.errors import ConfigError, SafeFilterWarning
from safefilter.experiment.config import parse_config
from safefilter.experiment.report import write_report
from safefilter.experiment.runner import run_experiment

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data = yaml.safe_load((ROOT / "configs" / "paper_counterexample.yaml").read_text())
    data.pop("output")
    data["simulation"]["t_final"] = 0.3
    data["compare"] = {"periodic": {"guaranteed": True}}
    out = tmp_path_factory.mktemp("base") / "run"
    run_experiment(parse_config(data), out)
    return out


def edit_json(key_path: list, value):
    def mutate(d: Path) -> None:
        p = d / "results.json"
        data = json.loads(p.read_text())
        cur = data
        for k in key_path[:-1]:
            cur = cur[k]
        cur[key_path[-1]] = value
        p.write_text(json.dumps(data))

    return mutate


def npy_bytes() -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.arange(3))
    return buf.getvalue()


def npz(name: str, writer):
    def mutate(d: Path) -> None:
        writer(d / "trajectories" / f"{name}.npz")

    return mutate


DAMAGE = {
    "truncated npz": npz("naive", lambda p: p.write_bytes(p.read_bytes()[:100])),
    "empty npz": npz("naive", lambda p: p.write_bytes(b"")),
    "npy instead": npz("naive", lambda p: p.write_bytes(npy_bytes())),
    "text instead": npz("naive", lambda p: p.write_text("hello")),
    "object arrays": npz("naive", lambda p: np.savez(p, t=np.array(["a", "b"]))),
    "2-D times": npz("naive", lambda p: np.savez(p, t=np.zeros((3, 3)))),
    "short x": npz("superset", lambda p: np.savez(p, t=np.zeros(4), x=np.zeros((2, 2)))),
    "foreign npz": lambda d: shutil.copy(
        d / "trajectories" / "superset.npz", d / "trajectories" / "naive.npz"
    ),
    "npz is a folder": lambda d: (
        (d / "trajectories" / "naive.npz").unlink(),
        (d / "trajectories" / "naive.npz").mkdir(),
    ),
    "notes -1": edit_json(["notes"], -1),
    "notes dict": edit_json(["notes"], {"a": 1}),
    "runs number": edit_json(["runs"], 5),
    "runs of junk": edit_json(["runs"], [1, "a", None, []]),
    "scenario number": edit_json(["scenario"], 5),
    "states number": edit_json(["scenario", "states"], 5),
    "barriers number": edit_json(["scenario", "barriers"], 5),
    "x0 text": edit_json(["scenario", "x0"], "abc"),
    "comparison number": edit_json(["comparison"], 5),
    "periodic text": edit_json(["comparison", 0, "periodic_guaranteed"], "x"),
    "constants list": edit_json(["constants"], [1]),
    "sources number": edit_json(["constants", "sources"], 5),
    "label mapping": edit_json(["runs", 0, "label"], {"a": 1}),
    "solves text": edit_json(["runs", 0, "solves"], "many"),
    "interevent list": edit_json(["runs", 0, "interevent"], [1]),
    "trajectory number": edit_json(["runs", 0, "trajectory"], 5),
    "trajectory escapes": edit_json(["runs", 0, "trajectory"], "../../../etc/passwd"),
    "sweep number": edit_json(["sweep"], 5),
    "config number": edit_json(["config"], 5),
    "name list": edit_json(["name"], [1]),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_folder_gives_a_report_and_warnings(damage: str, base: Path, tmp_path: Path):
    d = tmp_path / "run"
    shutil.copytree(base, d)
    DAMAGE[damage](d)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        paths = write_report(d)
    assert (d / "report.md").is_file() and (d / "report.html").is_file()
    assert d / "report.html" in paths
    assert caught, "a damaged entry must be reported by a warning"
    assert all(issubclass(w.category, SafeFilterWarning) for w in caught), [
        str(w.message) for w in caught
    ]


@pytest.mark.parametrize(
    "text",
    ["", "[1, 2]", "{", '{"runs": []' + ', "x": ' + "[" * 50000 + "]" * 50000 + "}", "\xff"],
)
def test_unreadable_results_are_one_config_error(text: str, base: Path, tmp_path: Path):
    d = tmp_path / "run"
    shutil.copytree(base, d)
    (d / "results.json").write_text(text, encoding="latin-1")
    with pytest.raises(ConfigError):
        write_report(d)


def test_report_keeps_the_undamaged_runs(base: Path, tmp_path: Path):
    d = tmp_path / "run"
    shutil.copytree(base, d)
    DAMAGE["truncated npz"](d)
    with pytest.warns(SafeFilterWarning, match="naive skipped"):
        write_report(d)
    md = (d / "report.md").read_text()
    assert "superset" in md and "naive" in md
    assert copy.deepcopy(json.loads((d / "results.json").read_text()))["runs"]


def test_figures_loader_turns_deep_nesting_into_one_error(tmp_path):
    """The figures' results loader shares the report's reader: no RecursionError escapes."""
    from safefilter.errors import ConfigError
    from safefilter.experiment.figures import load_results

    (tmp_path / "results.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_results(tmp_path)

"""Reports and figures are rebuilt from the saved results alone, safely."""

from __future__ import annotations

import importlib
import json
import re
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.figure import Figure

from safefilter.cli import main as cli_main
from safefilter.errors import ConfigError, SafeFilterWarning
from safefilter.experiment import figures as F
from safefilter.experiment.config import load_config_mapping, parse_config
from safefilter.experiment.report import write_report
from safefilter.experiment.runner import run_experiment

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper_counterexample.yaml"
HOSTILE = '<script>alert("x")</script> $\\frac{ | **b** <img src=x onerror=alert(1)>'


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper's experiment, shortened to 2 s, run once for the module."""
    data = load_config_mapping(PAPER)
    data.pop("output", None)
    data.pop("compare", None)  # the tests add a comparison themselves where they need one
    data["simulation"]["t_final"] = 2.0
    out = tmp_path_factory.mktemp("paper") / "run"
    run_experiment(parse_config(data), out)
    return out


@pytest.fixture
def run_copy(paper_run: Path, tmp_path: Path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(paper_run, out)
    return out


def _edit_results(run_dir: Path, edit: Any) -> None:
    path = run_dir / "results.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _comparison(data: dict[str, Any]) -> None:
    data["comparison"] = [
        {
            "label": "naive",
            "solves": 100,
            "hold_error": 1e-6,
            "h_min": 0.1,
            "safe": True,
            "miet_bound": None,
            "periodic_guaranteed": None,
            "guaranteed_reason": "no MIET bound",
            "periodic_tuned": {
                "period": 0.5,
                "solves": 5,
                "h_min": 0.01,
                "safe": True,
                "hold_error": 1e-3,
                "status": "completed",
                "bracket": [0.001, 2.0],
                "rtol": 0.02,
                "iterations": 8,
                "note": "holds for this scenario only",
            },
            "ratio_guaranteed": None,
            "ratio_tuned": 20.0,
        },
        {
            "label": "superset",
            "solves": 30,
            "hold_error": 1e-6,
            "h_min": 0.1,
            "safe": True,
            "miet_bound": 0.0043,
            "periodic_guaranteed": {
                "period": 0.0043,
                "solves": 400,
                "h_min": 0.1,
                "safe": True,
                "hold_error": 1e-7,
                "status": "completed",
            },
            "periodic_tuned": None,
            "tuned_reason": "not requested",
            "ratio_guaranteed": 0.075,
            "ratio_tuned": None,
        },
    ]


# --------------------------------------------------------------------------- rebuild


def test_report_does_not_simulate(run_copy: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("write_report must not simulate")

    # the package re-exports the function ``simulate``, which shadows the submodule name
    monkeypatch.setattr(importlib.import_module("safefilter.simulate"), "simulate", boom)
    monkeypatch.setattr(importlib.import_module("safefilter.experiment.runner"), "simulate", boom)
    paths = write_report(run_copy)
    names = {p.name for p in paths}
    assert {"report.md", "report.html", "fig1_events.png", "fig2_phase_h_interevent.png"} <= names
    assert {"solves.png", "inputs.png"} <= names
    for p in paths:
        assert p.is_file() and p.stat().st_size > 0
    md = (run_copy / "report.md").read_text()
    for label in ("naive", "superset", "periodic-miet"):
        assert label in md
    assert "## Against periodic resampling" not in md  # no comparison in this results.json
    assert "## ISSf constants" in md and "given" in md


def test_cli_report_rebuilds(run_copy: Path, capsys: pytest.CaptureFixture[str]) -> None:
    shutil.rmtree(run_copy / "figures", ignore_errors=True)
    assert cli_main(["report", str(run_copy)]) == 0
    out = capsys.readouterr().out
    assert "report.html" in out and (run_copy / "figures" / "fig1_events.png").is_file()


def test_html_self_contained(run_copy: Path) -> None:
    paths = write_report(run_copy)
    text = (run_copy / "report.html").read_text()
    assert text.startswith("<!DOCTYPE html>")
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", text)
    assert "<link" not in text and "<script" not in text
    srcs = re.findall(r'<img src="([^"]*)"', text)
    pngs = [p for p in paths if p.suffix == ".png"]
    assert len(srcs) == len(pngs) > 0
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    md = (run_copy / "report.md").read_text()
    for p in pngs:
        assert f"](figures/{p.name})" in md


def test_hostile_strings_are_escaped(run_copy: Path) -> None:
    def edit(data: dict[str, Any]) -> None:
        data["description"] = HOSTILE
        data["name"] = HOSTILE
        data["notes"] = [HOSTILE]
        data["runs"][0]["label"] = HOSTILE
        data["runs"][0]["status"] = "max_events"
        data["runs"][0]["message"] = HOSTILE
        data["scenario"]["barriers"][0]["name"] = HOSTILE
        _comparison(data)
        data["comparison"][0]["label"] = HOSTILE

    _edit_results(run_copy, edit)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SafeFilterWarning)  # every figure is still drawn
        paths = write_report(run_copy)
    assert len([p for p in paths if p.suffix == ".png"]) == 4
    text = (run_copy / "report.html").read_text()
    assert "<script" not in text and "<img src=x" not in text
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in text
    md = (run_copy / "report.md").read_text()
    assert "<script" not in md
    # the failed run is listed with its message
    assert "status max_events" in md


def test_comparison_section(run_copy: Path) -> None:
    _edit_results(run_copy, _comparison)
    paths = write_report(run_copy)
    md = (run_copy / "report.md").read_text()
    assert "## Against periodic resampling" in md
    assert "this scenario only" in md
    assert "naive: no guaranteed period (no MIET bound)" in md
    assert "superset: no tuned period: not requested" in md
    assert "solves.png" in {p.name for p in paths}


def test_missing_optional_keys(tmp_path: Path) -> None:
    out = tmp_path / "bare"
    out.mkdir()
    (out / "results.json").write_text(json.dumps({"runs": [{"label": "a", "solves": 3}]}))
    paths = write_report(out)
    assert (out / "report.md").is_file() and (out / "report.html").is_file()
    assert [p.name for p in paths if p.suffix == ".png"] == ["solves.png"]


def test_missing_trajectory_is_tolerated(run_copy: Path) -> None:
    (run_copy / "trajectories" / "naive.npz").unlink()
    with pytest.warns(SafeFilterWarning, match="naive.npz"):
        paths = write_report(run_copy)
    assert "fig2_phase_h_interevent.png" in {p.name for p in paths}


def test_trajectory_outside_run_folder_is_ignored(run_copy: Path) -> None:
    _edit_results(run_copy, lambda d: d["runs"][0].update(trajectory="../../../etc/passwd"))
    with pytest.warns(SafeFilterWarning, match="outside the run folder"):
        trajs = F.load_trajectories(run_copy, F.load_results(run_copy))
    assert "naive" not in trajs and "superset" in trajs


# --------------------------------------------------------------------------- errors


def test_missing_results_is_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="results.json"):
        write_report(tmp_path)


@pytest.mark.parametrize("content", ["{not json", "[1, 2]", '{"name": "x"}', "\udcff"])
def test_corrupt_results_is_config_error(tmp_path: Path, content: str) -> None:
    (tmp_path / "results.json").write_bytes(content.encode("utf-8", "surrogateescape"))
    with pytest.raises(ConfigError) as exc:
        write_report(tmp_path)
    assert str(tmp_path / "results.json") in str(exc.value)
    assert "\n" not in str(exc.value)


def test_cli_missing_results_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["report", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "results.json" in err and "\n" not in err


# --------------------------------------------------------------------------- plot functions


def test_plot_functions_return_figures(paper_run: Path) -> None:
    data = F.load_results(paper_run)
    trajs = F.load_trajectories(paper_run, data)
    fig, axes = F.plot_events(data, trajs)
    assert isinstance(fig, Figure) and len(axes) == 2
    fig = Figure()
    ax = fig.add_subplot()
    for plot in (F.plot_phase, F.plot_h, F.plot_interevent):
        f, a = plot(data, trajs, ax=ax)
        assert f is fig and a is ax
        ax.clear()
    _, a = F.plot_interevent(data, trajs, first=10)
    assert max(len(line.get_xdata()) for line in a.get_lines()) <= 10
    f, a = F.plot_solves(data)
    assert len(a.patches) == len(data["runs"])
    f, axes = F.plot_inputs(data, trajs)
    assert len(axes) == 1


def _synthetic(run_dir: Path, states: list[str], h: str | None) -> None:
    """A hand-made results folder (no simulator): n states, a spiral, one barrier."""
    n = len(states)
    t = np.linspace(0.0, 3.0, 301)
    x = np.zeros((t.size, n))
    x[:, 0] = 0.5 * np.cos(t) * (1 + t / 6)
    if n > 1:
        x[:, 1] = 0.5 * np.sin(t) * (1 + t / 6)
    if n > 2:
        x[:, 2:] = 0.1 * t[:, None]
    hv = 1.0 - np.sum(x[:, : min(n, 2)] ** 2, axis=1)
    ev = t[::10]
    (run_dir / "trajectories").mkdir(parents=True)
    np.savez(
        run_dir / "trajectories" / "a.npz",
        t=t,
        x=x,
        h=hv[:, None],
        event_times=ev,
        inputs=np.cos(ev)[:, None],
        event_states=x[::10],
        solve_times=np.zeros(ev.size),
    )
    results = {
        "name": "synthetic",
        "scenario": {
            "states": states,
            "inputs": ["u"],
            "barriers": [{"name": "h", "h": h}],
            "x0": x[0].tolist(),
            "t_final": 3.0,
        },
        "runs": [
            {
                "label": "a",
                "type": "superset",
                "trigger": {"type": "superset", "b": 0.2},
                "status": "completed",
                "solves": ev.size,
                "miet_bound": 0.05,
                "t_end": 3.0,
                "trajectory": "trajectories/a.npz",
            }
        ],
    }
    (run_dir / "results.json").write_text(json.dumps(results))


@pytest.mark.parametrize(
    "states, h",
    [
        (["x"], "1 - x**2"),
        (["x1", "x2", "x3"], "1 - x1**2 - x2**2"),
        (["p", "q", "r", "s"], "1 - q**2 - s**2 - 0.1*r"),
        (["x1", "x2"], None),  # a Python barrier: no contour
        (["x1", "x2"], "__import__('os').system('false')"),  # refused by the parser
    ],
)
def test_other_state_dimensions(tmp_path: Path, states: list[str], h: str | None) -> None:
    _synthetic(tmp_path, states, h)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SafeFilterWarning)
        paths = write_report(tmp_path)
    assert "fig2_phase_h_interevent.png" in {p.name for p in paths}


def test_phase_pair_follows_the_barrier(tmp_path: Path) -> None:
    _synthetic(tmp_path, ["p", "q", "r", "s"], "1 - q**2 - s**2")
    data = F.load_results(tmp_path)
    _, ax = F.plot_phase(data, F.load_trajectories(tmp_path, data))
    assert ax.get_xlabel() == r"$\mathrm{q}$" and ax.get_ylabel() == r"$\mathrm{s}$"


# --------------------------------------------------------------------------- sweeps


def test_sweep_report_from_saved_rows(tmp_path: Path) -> None:
    key = "triggers.superset.b"
    rows = []
    for case, b in enumerate([0.1, 0.3, 0.5]):
        for label, typ, solves, ie, mb in (
            ("superset", "superset", int(200 / b), 0.03 * b, 0.008 * b),
            ("periodic-miet", "periodic", int(800 / b), 0.008 * b, 0.008 * b),
        ):
            rows.append(
                {
                    "case": case,
                    key: b,
                    "label": label,
                    "type": typ,
                    "status": "completed" if b < 0.5 or typ == "periodic" else "max_events",
                    "solves": solves,
                    "h_min": 0.003,
                    "safe": b < 0.5,
                    "interevent_min": ie,
                    "miet_bound": mb,
                    "message": HOSTILE,
                }
            )
    cols = list(rows[0])
    lines = [",".join(cols)] + [
        ",".join(json.dumps(r[c]) if c == "message" else str(r[c]) for c in cols) for r in rows
    ]
    (tmp_path / "runs.csv").write_text("\n".join(lines) + "\n")
    agg = [
        {"label": r["label"], key: r[key], "solves_mean": r["solves"], "unsafe": int(not r["safe"])}
        for r in rows
    ]
    results = {
        "name": "sweep",
        "kind": "sweep",
        "sweep": {"cases": 3, "keys": [key]},
        "aggregate": agg,
        "runs": [],
        "failed_cases": [{"case": 9, "x0": None, "values": {key: 2.0}, "error": HOSTILE}],
    }
    (tmp_path / "results.json").write_text(json.dumps(results))
    paths = write_report(tmp_path)
    assert f"sweep_{key}.png" in {p.name for p in paths}
    md = (tmp_path / "report.md").read_text()
    assert "Aggregate per trigger and swept value" in md
    assert "Sweep runs that did not complete" in md and "Failed cases" in md
    text = (tmp_path / "report.html").read_text()
    assert "<script" not in text
    fig, axes = F.plot_sweep(results, F.read_runs_csv(tmp_path), key)
    assert len(axes) == 2 and axes[0].get_xlabel() == key

"""Every shipped experiment file in ``configs/*.yaml`` runs, shortened, and gets a report.

The files are globbed, so a new config is covered as soon as it lands. Each one is
loaded as a mapping, its horizon capped (``simulation.t_final``) and, for sweeps, its
cases cut down to a few, then validated with ``parse_config`` and run into ``tmp_path``.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from safefilter.experiment.config import load_config, load_config_mapping, parse_config
from safefilter.experiment.report import write_report
from safefilter.experiment.runner import run_experiment
from safefilter.simulate import STATUSES

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
CONFIGS = sorted(CONFIG_DIR.glob("*.yaml"))

#: Horizon cap of the shortened runs, seconds.
T_CAP = 1.0
#: Event budget cap of the shortened runs.
EVENTS_CAP = 20_000
#: Values kept per swept key, and initial states kept per sweep.
SWEEP_VALUES = 2
SWEEP_X0 = 2

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _shorten(data: dict[str, Any]) -> dict[str, Any]:
    data = dict(data)
    data.pop("output", None)
    sim = dict(data.get("simulation") or {})
    t_final = sim.get("t_final")
    sim["t_final"] = min(float(t_final), T_CAP) if t_final is not None else T_CAP
    sim["max_events"] = min(int(sim.get("max_events", EVENTS_CAP)), EVENTS_CAP)
    data["simulation"] = sim
    compare = data.get("compare")
    if isinstance(compare, dict):
        periodic = dict(compare.get("periodic") or {})
        if isinstance(periodic.get("tuned"), dict):
            tuned = dict(periodic["tuned"])
            tuned["max_iter"] = min(int(tuned.get("max_iter", 6)), 6)
            tuned["rtol"] = max(float(tuned.get("rtol", 0.1)), 0.1)
            periodic["tuned"] = tuned
        compare = {**compare, "periodic": periodic}
        data["compare"] = compare
    sweep = data.get("sweep")
    if isinstance(sweep, dict):
        sweep = dict(sweep)
        if isinstance(sweep.get("values"), dict):
            sweep["values"] = {k: list(v)[:SWEEP_VALUES] for k, v in sweep["values"].items()}
        x0 = sweep.get("x0")
        if isinstance(x0, dict):
            x0 = dict(x0)
            if x0.get("points") is not None:
                x0["points"] = list(x0["points"])[:SWEEP_X0]
            if x0.get("grid") is not None:
                x0["grid"] = [list(axis)[:1] for axis in x0["grid"]]
                x0["grid"][0] = list(sweep["x0"]["grid"][0])[:SWEEP_X0]
            if x0.get("uniform") is not None:
                x0["n"] = min(int(x0.get("n") or SWEEP_X0), SWEEP_X0)
            sweep["x0"] = x0
        data["sweep"] = sweep
    return data


def _check_report(out: Path, paths: list[Path]) -> None:
    assert (out / "report.md").is_file()
    assert (out / "report.html").is_file()
    pngs = [p for p in paths if p.suffix == ".png"]
    assert pngs, "no figures were written"
    for p in pngs:
        assert p.parent == out / "figures"
        blob = p.read_bytes()
        assert blob.startswith(PNG_MAGIC) and len(blob) > 1000, p
    html_text = (out / "report.html").read_text()
    assert 'src="http' not in html_text
    assert html_text.count('src="data:image/png;base64,') == len(pngs)


def test_configs_exist() -> None:
    assert CONFIGS, f"no experiment files in {CONFIG_DIR}"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_validates(path: Path) -> None:
    cfg = load_config(path)
    assert cfg.triggers


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_runs_and_reports(path: Path, tmp_path: Path) -> None:
    cfg = parse_config(_shorten(load_config_mapping(path)), source=str(path))
    labels = [t.label or t.type for t in cfg.triggers]
    out = tmp_path / "run"
    if cfg.sweep is not None:
        from safefilter.experiment.sweep import run_sweep

        data = run_sweep(cfg, out, executor="serial")
        saved = json.loads((out / "results.json").read_text())
        assert "sweep" in saved and saved.get("aggregate")
        with open(out / "runs.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        assert rows
        assert {r["label"] for r in rows} == set(labels)
        assert all(r["status"] in STATUSES for r in rows)
        assert not data.get("failed_cases"), data.get("failed_cases")
    else:
        data = run_experiment(cfg, out)
        saved = json.loads((out / "results.json").read_text())
        assert [r["label"] for r in saved["runs"]] == labels
        for r in saved["runs"]:
            assert r["status"] in STATUSES, r["status"]
            assert (out / r["trajectory"]).is_file()
        if cfg.compare is not None:
            assert isinstance(saved.get("comparison"), list)
    paths = write_report(out)
    _check_report(out, paths)

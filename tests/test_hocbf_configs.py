"""The shipped high-order configs run from YAML with no hand-derived barrier, every guaranteed
trigger safe with its hypotheses held (issue 11: a double integrator and a pendulum)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from safefilter.errors import EstimatedConstantWarning
from safefilter.experiment.config import load_config
from safefilter.experiment.runner import run_experiment

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.parametrize("name", ["double_integrator_hocbf.yaml", "pendulum_hocbf.yaml"])
def test_high_order_config_runs_safe_with_its_guarantees(name):
    cfg = load_config(CONFIGS / name)
    assert cfg.barrier.relative_degree == 2
    sim = cfg.simulation.model_copy(update={"t_final": 2.0})
    cfg = cfg.model_copy(update={"compare": None, "simulation": sim})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EstimatedConstantWarning)
        data = run_experiment(cfg, write=False)
    for run in data["runs"]:
        # the original h and the composite psi_1 are both reported
        assert run["barrier_original"].count(True) == run["barrier_original"].count(False)
        if run["type"] == "periodic":
            continue
        assert run["status"] == "completed", run["message"]
        assert run["safe"] is True, run["label"]
        assert run["assumptions"]["held"] is True, (run["label"], run["assumptions"])
        assert run["miet_guaranteed"] is True
        assert run["interevent"] is None or run["interevent"]["min"] >= run["miet_bound"] * (
            1 - 1e-9
        )
        if run.get("sampled_data"):
            assert run["sampled_data"]["admissible"] is True

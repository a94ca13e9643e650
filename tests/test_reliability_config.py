"""Issue 10, classes 8, 9 and 10 in the config layer: hangs refused up front, the
output path checked on resolved paths, and messages that name the right key.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

import pytest
import yaml

from safefilter.errors import ConfigError
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import (
    MAX_SWEEP_COMBINATIONS,
    load_config,
    parse_config,
)
from safefilter.yamlio import load_yaml_text

ROOT = Path(__file__).resolve().parents[1]
PAPER = yaml.safe_load((ROOT / "configs" / "paper_counterexample.yaml").read_text())


def paper(**changes) -> dict:
    data = copy.deepcopy(PAPER)
    data.pop("compare", None)
    data.pop("output", None)
    for dotted, value in changes.items():
        parts = dotted.split("__")
        cur = data
        for p in parts[:-1]:
            cur = cur[p]
        cur[parts[-1]] = value
    return data


def config_error(data: dict) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        build_experiment(parse_config(data))
    return info.value


# ------------------------------------------------------------------ class 8: hangs


@pytest.mark.parametrize("max_step", [1e-300, 1e-12, 1e-9])
def test_tiny_max_step_is_refused_with_its_key(max_step: float) -> None:
    err = config_error(paper(simulation__max_step=max_step))
    assert err.key == "simulation.max_step"
    assert "step budget" in str(err)


def test_max_step_within_budget_is_fine() -> None:
    built = build_experiment(parse_config(paper(simulation__max_step=1e-3)))
    assert built.sim_options["max_step"] == 1e-3


def test_max_steps_raises_the_budget_and_is_range_checked() -> None:
    built = build_experiment(
        parse_config(paper(simulation__max_step=1e-7, simulation__max_steps=100_000_000))
    )
    assert built.sim_options["max_step"] == 1e-7
    err = config_error(paper(simulation__max_steps=10))
    assert err.key == "simulation.max_steps"


def test_max_step_of_a_builtin_horizon_is_checked_at_build() -> None:
    data = {
        "name": "acc",
        "system": {"type": "adaptive_cruise_control"},
        "triggers": [{"type": "periodic", "period": 0.1}],
        "simulation": {"max_step": 1e-300},
    }
    with pytest.raises(ConfigError) as info:
        build_experiment(parse_config(data))
    assert info.value.key == "simulation.max_step"


@pytest.mark.parametrize("rate", ["-1e9*x1", "-1e12*x1", "-3e8*x1 + x2"])
def test_stiff_drift_is_refused_under_system_f(rate: str) -> None:
    data = paper()
    data["system"]["f"] = [rate, "-x1"]
    err = config_error(data)
    assert err.key == "system.f" and "stiff" in str(err)


def test_mildly_fast_drift_still_runs() -> None:
    data = paper()
    data["system"]["f"] = ["-50*x1", "-x1"]
    build_experiment(parse_config(data))


@pytest.mark.parametrize("value", ["nan", "inf", 0, -1, 1.0])
def test_rtol_atol_ranges(value) -> None:
    v = float(value) if isinstance(value, str) else value
    with pytest.raises(ConfigError, match="simulation.rtol"):
        parse_config(paper(simulation__rtol=v))


def test_sweep_size_is_checked_by_arithmetic_before_expansion() -> None:
    values = {"triggers.naive.sigma": [0.1 + 0.01 * i for i in range(50)]}
    data = paper()
    data["sweep"] = {"values": values}
    parse_config(data)  # 50 combinations: fine
    data["sweep"] = {
        "values": {
            "triggers.naive.sigma": [0.1 + 0.01 * i for i in range(100)],
            "triggers.superset.sigma": [0.1 + 0.008 * i for i in range(100)],
            "triggers.superset.b": [0.1 + 0.01 * i for i in range(100)],
        }
    }
    with pytest.raises(ConfigError, match=f"at most {MAX_SWEEP_COMBINATIONS}") as info:
        parse_config(data)
    assert info.value.key == "sweep"
    data["sweep"] = {
        "x0": {"uniform": {"low": [0, 0], "high": [0.1, 0.1]}, "n": 1_000_000},
        "values": {"triggers.naive.sigma": [0.1, 0.2]},
    }
    with pytest.raises(ConfigError, match="cases; at most"):
        parse_config(data)


# ------------------------------------------------------------------ class 9: path policy


def test_output_through_a_symlink_out_of_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    work = tmp_path / "work"
    outside = tmp_path / "outside"
    work.mkdir()
    outside.mkdir()
    (work / "esc").symlink_to(outside, target_is_directory=True)
    (work / "inner").mkdir()
    (work / "ok").symlink_to(work / "inner", target_is_directory=True)
    monkeypatch.chdir(work)
    with pytest.raises(ConfigError, match="symbolic links") as info:
        parse_config(paper(output="esc/run1"))
    assert info.value.key == "output"
    with pytest.raises(ConfigError, match="symbolic links"):
        parse_config(paper(output="ok/../esc/run1"))
    assert parse_config(paper(output="ok/run1")).output == "ok/run1"  # stays inside
    assert parse_config(paper(output="runs/new")).output == "runs/new"
    assert not any(outside.iterdir())


# ------------------------------------------------------------------ class 10: messages


@pytest.mark.parametrize("bad", ["2bad", "sin", "pi", "_x", "lambda"])
def test_bad_state_name_is_reported_under_system_states(bad: str) -> None:
    data = paper()
    data["system"]["states"] = ["x1", bad]
    err = config_error(data)
    assert err.key == "system.states", str(err)
    assert repr(bad) in str(err)


def test_bad_input_name_is_reported_under_system_inputs() -> None:
    data = paper()
    data["system"]["inputs"] = ["2u"]
    err = config_error(data)
    assert err.key == "system.inputs" and "input name" in str(err)


@pytest.mark.parametrize("text, value", [("1e3", 1000.0), ("2E-1", 0.2), ("-1e+1", -10.0)])
def test_exponent_without_a_dot_is_a_number(text: str, value: float) -> None:
    assert load_yaml_text(f"t: {text}\n") == {"t": value}
    assert load_yaml_text(f"t: '{text}'\n") == {"t": text}  # quoted: a string


def test_t_final_1e3_runs_as_a_number(tmp_path: Path) -> None:
    text = (ROOT / "configs" / "paper_counterexample.yaml").read_text()
    path = tmp_path / "c.yaml"
    path.write_text(text.replace("t_final: 6.769", "t_final: 1e1"))
    assert load_config(path).simulation.t_final == 10.0
    path.write_text(text.replace("t_final: 6.769", "t_final: '1e1'"))
    with pytest.raises(ConfigError, match="without quotes"):
        load_config(path)


def test_nothing_written_by_validation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    parse_config(paper(output="runs/x"))
    assert os.listdir(tmp_path) == []

"""The README section "Your own system": its Python and YAML examples run and say what they claim."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import yaml

import safefilter as sf
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import parse_config

README = Path(__file__).resolve().parents[1] / "README.md"


def _section() -> str:
    text = README.read_text()
    start = text.index("## Your own system")
    return text[start : text.index("\n## ", start + 10)]


def test_python_example(capsys) -> None:
    (code,) = re.findall(r"```python\n(.*?)```", _section(), re.S)
    ns: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sf.EstimatedConstantWarning)
        exec(compile(code, "README.md", "exec"), ns)  # our own docs, not user input
    assert capsys.readouterr().out.split() == [
        "completed",
        ns["run"].solves.__str__(),
        "True",
        "True",
    ]
    run = ns["run"]
    assert run.interevent_times.min() >= run.miet_bound
    # the margin's cost: p settles toward x_max - d / (alpha k) = 0.8
    assert 0.75 < run.x[-1, 0] < 0.8


def test_yaml_example_and_the_numbers_quoted() -> None:
    (text,) = re.findall(r"```yaml\n(.*?)```", _section(), re.S)
    built = build_experiment(parse_config(yaml.safe_load(text)))
    (bar,) = built.barriers
    assert bar.relative_degree == 2 and bar.chain[0].expression == "1 - p"
    for trig in built.triggers:
        run = sf.simulate(
            built.system,
            built.controller,
            trig,
            built.x0,
            built.t_final,
            barriers=bar,
            issf=built.issf,
        )
        assert run.status == "completed" and run.h_min >= 0
        assert (1 - run.x[:, 0]).min() >= 0
    assert "(0.787 at `t = 10`)" in _section()
    # the built-in inverted pendulum settles at theta_max - d / (alpha k) = pi/6 - 0.25
    sc = sf.builtin_scenario("inverted_pendulum")
    k = sf.CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)
    run = sf.simulate(sc.system, k, sf.Strong(0.5), sc.x0, 10.0, barriers=sc.barriers, issf=sc.issf)
    assert round(run.x[-1, 0], 3) == 0.272

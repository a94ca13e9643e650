"""Validation of every key of the experiment file (issue 6).

Each case is a valid base config, one mutation, the expected key path and a fragment
of the message. The same case is checked through ``parse_config`` +
``build_experiment`` and through the CLI (``safefilter validate``): one line on
stderr, ``error: <key path>: ...``, exit code 2.
"""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from safefilter.cli import main
from safefilter.errors import ConfigError
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import check_output_path, parse_config

DELETE = object()
BUILTIN = "system: {type: paper_counterexample}\n"


def paper_config() -> dict[str, Any]:
    """The paper's counterexample (configs/paper_counterexample.yaml) as a dict."""
    return {
        "name": "paper-counterexample",
        "system": {
            "type": "expression",
            "states": ["x1", "x2"],
            "inputs": ["u"],
            "f": ["x2", "-x1"],
            "g": [["x1"], ["x2"]],
        },
        "barrier": {"h": "1 - x1**2 - x2**2"},
        "controller": {"nominal": ["(1 - x1**2 - x2**2)/2"]},
        "issf": {
            "alpha": {"type": "linear", "gain": 1.0},
            "iota": {"type": "linear", "gain": 16.0},
            "d": 0.0,
            "F": 3.61,
        },
        "triggers": [
            {"label": "naive", "type": "naive", "sigma": 0.5},
            {
                "label": "superset",
                "type": "superset",
                "sigma": 0.5,
                "b": 0.5,
                "beta": {"type": "linear", "gain": 1.0},
            },
            {"label": "periodic-miet", "type": "periodic", "period": "miet"},
        ],
        "simulation": {"x0": [0.5, 0.0], "t_final": 6.769, "max_events": 20000},
    }


def qp_config() -> dict[str, Any]:
    """A CBF-QP experiment: a single integrator passing a disk obstacle, strong margin."""
    return {
        "name": "disk",
        "system": {
            "type": "expression",
            "states": ["x", "y"],
            "inputs": ["ux", "uy"],
            "f": [0, 0],
            "g": [[1, 0], [0, 1]],
            "u_min": [-2, -2],
            "u_max": [2, 2],
        },
        "barrier": {"h": "(x - 2)**2 + y**2 - 1"},
        "controller": {
            "nominal": ["1", "0"],
            "filter": {"alpha": {"type": "linear", "gain": 1.0}, "margin": 0.1},
        },
        "issf": {"iota": {"type": "linear", "gain": 20.0}, "d": "margin", "F": 2.9},
        "triggers": [{"label": "strong", "type": "strong", "sigma": 0.5}],
        "simulation": {"x0": [0.0, 0.3], "t_final": 4.0},
    }


def mutate(cfg: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    """A copy of ``cfg`` with ``path`` (``a.b[1].c``) set to ``value`` (or deleted)."""
    out = copy.deepcopy(cfg)
    parts = re.findall(r"[^.\[\]]+|\[\d+\]", path)
    cur: Any = out
    for p in parts[:-1]:
        cur = cur[int(p[1:-1])] if p.startswith("[") else cur.setdefault(p, {})
    last = parts[-1]
    key: Any = int(last[1:-1]) if last.startswith("[") else last
    if value is DELETE:
        del cur[key]
    else:
        cur[key] = value
    return out


BASES = {"paper": paper_config, "qp": qp_config}

# (base, key to mutate, new value, expected key path, fragment of the message)
CASES: list[tuple[str, str, Any, str, str]] = [
    # trigger rules
    ("paper", "triggers[1].sigma", 0, "triggers[1].sigma", "(0, 1]"),
    ("paper", "triggers[1].sigma", 1.5, "triggers[1].sigma", "(0, 1]"),
    ("paper", "triggers[1].sigma", -0.2, "triggers[1].sigma", "got -0.2"),
    ("paper", "triggers[0].sigma", 1.0, "triggers[0].sigma", "(0, 1) for the naive"),
    ("paper", "triggers[0].sigma", 0.0, "triggers[0].sigma", "(0, 1)"),
    ("qp", "triggers[0].sigma", 1.01, "triggers[0].sigma", "(0, 1] for the strong"),
    ("paper", "triggers[1].sigma", "0.5", "triggers[1].sigma", "write the number without quotes"),
    ("paper", "triggers[1].sigma", True, "triggers[1].sigma", "a boolean"),
    ("paper", "triggers[1].sigma", math.nan, "triggers[1].sigma", "finite"),
    ("paper", "triggers[1].sigma", math.inf, "triggers[1].sigma", "finite"),
    ("paper", "triggers[1].sigma", 10**400, "triggers[1].sigma", "at most 1e+15"),
    ("paper", "triggers[1].sigma", None, "triggers[1].sigma", "expected a number"),
    ("paper", "triggers[1].sigma", [0.5], "triggers[1].sigma", "expected a number"),
    ("paper", "triggers[1].b", 0, "triggers[1].b", "b must be a positive number"),
    ("paper", "triggers[1].b", -1, "triggers[1].b", "got -1"),
    ("paper", "triggers[1].b", DELETE, "triggers[1].b", "required key is missing"),
    (
        "paper",
        "triggers[1].beta",
        {"type": "linear", "gain": 0.5},
        "triggers[1].beta",
        "beta(r) >= alpha(r)",
    ),
    (
        "paper",
        "triggers[1].beta",
        {"type": "cubic", "gain": 1},
        "triggers[1].beta",
        "beta(r) >= alpha(r)",
    ),
    ("paper", "triggers[1].beta.gain", 0, "triggers[1].beta.gain", "positive"),
    ("paper", "triggers[2].period", 0, "triggers[2].period", "positive"),
    ("paper", "triggers[2].period", -3, "triggers[2].period", "positive"),
    ("paper", "triggers[2].period", "mie", "triggers[2].period", "'miet'"),
    ("paper", "triggers[1].max_interval", -1, "triggers[1].max_interval", "positive"),
    ("paper", "triggers[0].sigmaa", 0.5, "triggers[0].sigmaa", "did you mean 'sigma'?"),
    ("paper", "triggers[2].sigma", 0.5, "triggers[2].sigma", "'periodic' trigger has no 'sigma'"),
    ("paper", "triggers[0].type", "naiv", "triggers[0].type", "did you mean 'naive'?"),
    ("paper", "triggers[0].type", DELETE, "triggers[0].type", "needs a 'type'"),
    ("paper", "triggers[0]", 5, "triggers[0]", "expected a mapping"),
    ("paper", "triggers[0]", "naive", "triggers[0]", "expected a mapping"),
    ("paper", "triggers", [], "triggers", "at least one trigger"),
    ("paper", "triggers", {"type": "naive"}, "triggers", "expected a list"),
    ("paper", "triggers[1].label", "naive", "triggers", "duplicate trigger label"),
    ("paper", "triggers[0].label", "a<b>", "triggers[0].label", "a label is"),
    (
        "paper",
        "triggers[0]",
        {"type": "any_of", "members": [{"type": "naive", "sigma": 2}]},
        "triggers[0].members[0].sigma",
        "(0, 1)",
    ),
    (
        "paper",
        "triggers[0]",
        {"type": "any_of", "members": [{"type": "naive", "sigmaa": 0.5}]},
        "triggers[0].members[0].sigmaa",
        "did you mean 'sigma'?",
    ),
    (
        "paper",
        "triggers[0]",
        {"type": "any_of", "members": []},
        "triggers[0].members",
        "at least one",
    ),
    ("paper", "triggers[1]", {"type": "strong", "sigma": 0.5}, "issf.d", "d > 0"),
    ("qp", "controller.filter.margin", 0.0, "issf.d", "d > 0"),
    ("paper", "triggers[0]", {"type": "self", "sigma": 0.5}, "triggers[0].lipschitz", "lipschitz"),
    # issf
    ("paper", "issf.F", -1, "issf.F", "F must be a positive number"),
    ("paper", "issf.F", 0, "issf.F", "positive"),
    ("paper", "issf.F", "x", "issf.F", "'estimate'"),
    ("paper", "issf.F", 1e300, "issf.F", "at most 1e+15"),
    ("paper", "issf.F", True, "issf.F", "a boolean"),
    ("paper", "issf.d", -1, "issf.d", "non-negative"),
    ("paper", "issf.Fx", 1, "issf.Fx", "did you mean 'F'?"),
    ("paper", "issf", 3, "issf", "expected a mapping"),
    ("paper", "issf", "F: 3", "issf", "expected a mapping"),
    ("paper", "issf.iota", {"type": "linear", "gain": 0}, "issf.iota.gain", "positive"),
    ("paper", "issf.iota", "est", "issf.iota", "'estimate'"),
    ("paper", "issf.alpha.gain", None, "issf.alpha.gain", "an empty value"),
    ("paper", "issf.alpha.type", "quadratic", "issf.alpha.type", "'linear'"),
    ("paper", "issf.alpha", {"type": "power"}, "issf.alpha", "needs a 'power'"),
    ("paper", "issf.estimate", {"region": "superset"}, "issf.estimate", "positive 'b'"),
    ("paper", "issf.d", "margin", "issf.d", "controller.filter"),
    # system
    ("paper", "system", "abc", "system", "expected a mapping"),
    ("paper", "system.g[1]", ["x1", "x2"], "system.g[1]", "1 entries (one per input), got 2"),
    ("paper", "system.g[1]", "x2", "system.g[1]", "expected a list"),
    ("paper", "system.g", [], "system.g", "2 rows"),
    ("paper", "system.g", [["x1"]], "system.g", "got 1"),
    ("paper", "system.f", ["x2"], "system.f", "2 entries"),
    ("paper", "system.f", [], "system.f", "got 0"),
    ("paper", "system.f", [math.nan, "x1"], "system.f[0]", "finite"),
    ("paper", "system.f[0]", "x3", "system.f[0]", "unknown name 'x3'"),
    ("paper", "system.f[0]", "u", "system.f[0]", "unknown name 'u'"),
    ("paper", "system.g[0][0]", "x1 +", "system.g[0][0]", "could not parse"),
    ("paper", "system.fx", ["x2", "-x1"], "system.fx", "did you mean 'f'?"),
    ("paper", "system.states", [], "system.states", "at least one state"),
    ("paper", "system.states", ["x1", "x1"], "system.states", "declared twice"),
    ("paper", "system.states", [1, 2], "system.states[0]", "expected a string"),
    ("paper", "system.inputs", ["x1"], "system.inputs", "declared twice"),
    ("paper", "system.inputs", [], "system.inputs", "at least one input"),
    ("paper", "system.type", "nosuch", "system.type", "unknown system type"),
    ("paper", "system.type", "paper_counterexampl", "system.type", "did you mean"),
    ("paper", "system.params", {"a": 1}, "system", "'params' is for built-in systems"),
    ("paper", "system.u_min", [1, 2], "system.u_min", "expected 1 entries"),
    ("paper", "system.u_min", "a", "system.u_min", "expected a list or a number"),
    ("paper", "system.u_min", [math.nan], "system.u_min[0]", "got nan"),
    ("qp", "system.u_min", [3, 3], "system.u_min", "above u_max"),
    # barrier
    ("paper", "barrier.h", "z", "barrier.h", "unknown name 'z'"),
    ("paper", "barrier.h", [], "barrier", "at least one expression"),
    ("paper", "barrier.names", ["a", "b"], "barrier", "names has 2 entries"),
    ("paper", "barrier", DELETE, "barrier", "needs a barrier"),
    ("paper", "barrier.h", ["1 - x1", "x9"], "barrier.h[1]", "unknown name 'x9'"),
    # controller
    ("paper", "controller.nominal", ["y"], "controller.nominal[0]", "unknown name 'y'"),
    ("paper", "controller.nominal", ["x1", "x2"], "controller.nominal", "needs 1 expressions"),
    ("paper", "controller", DELETE, "controller", "controller.nominal"),
    (
        "paper",
        "controller.filter",
        {"alpha": {"gain": -1}},
        "controller.filter.alpha.gain",
        "positive",
    ),
    (
        "paper",
        "controller.filter",
        {"alpha": {"gain": "1"}},
        "controller.filter.alpha.gain",
        "quotes",
    ),
    ("paper", "controller.filter", {"alpha": 3}, "controller.filter.alpha", "expected a mapping"),
    (
        "paper",
        "controller.filter",
        {"solver": "nope"},
        "controller.filter.solver",
        "unknown QP solver",
    ),
    ("paper", "controller.filter", {"solver": 5}, "controller.filter.solver", "expected a string"),
    (
        "paper",
        "controller.filter",
        {"on_infeasible": "skip"},
        "controller.filter.on_infeasible",
        "'relax'",
    ),
    (
        "paper",
        "controller.filter",
        {"relax_penalty": 0},
        "controller.filter.relax_penalty",
        "positive",
    ),
    (
        "paper",
        "controller.filter",
        {"relax_penalty": 1e14},
        "controller.filter.relax_penalty",
        "1e12",
    ),
    ("paper", "controller.filter", {"margin": -1}, "controller.filter.margin", "non-negative"),
    ("paper", "controller.filter", {"weight": [-1]}, "controller.filter.weight", "positive"),
    ("paper", "controller.filter", {"weight": [[1, 2]]}, "controller.filter.weight", "shape"),
    (
        "paper",
        "controller.filter",
        {"solver_options": {"foo": 1}},
        "controller.filter.solver_options",
        "'foo'",
    ),
    ("paper", "controller.filter", {"fallback": []}, "controller.filter.fallback", "at least one"),
    (
        "paper",
        "controller.filter",
        {"fallback": ["daqp", "nope"]},
        "controller.filter.fallback",
        "'nope'",
    ),
    (
        "paper",
        "controller.filter",
        {"fallback": ["fallback"]},
        "controller.filter.fallback",
        "cannot contain",
    ),
    (
        "paper",
        "controller.filter",
        {"fallback": ["daqp"], "solver": "osqp"},
        "controller.filter",
        "needs solver 'fallback'",
    ),
    ("paper", "controller.filtre", {}, "controller.filtre", "did you mean 'filter'?"),
    # simulation
    ("paper", "simulation.x0", [0.5], "simulation.x0", "expected 2 entries (one per state), got 1"),
    ("paper", "simulation.x0", [], "simulation.x0", "got 0"),
    ("paper", "simulation.x0", [0.1, 0.2, 0.3], "simulation.x0", "got 3"),
    ("paper", "simulation.x0", [math.inf, 0], "simulation.x0[0]", "finite"),
    ("paper", "simulation.x0", [10**400, 0], "simulation.x0[0]", "at most"),
    ("paper", "simulation.x0", "a", "simulation.x0", "expected a list"),
    ("paper", "simulation.x0", [True, 0], "simulation.x0[0]", "a boolean"),
    ("paper", "simulation.x0", DELETE, "simulation.x0", "required key is missing"),
    ("paper", "simulation.t_final", 0, "simulation.t_final", "positive"),
    ("paper", "simulation.t_final", -1, "simulation.t_final", "positive"),
    ("paper", "simulation.t_final", 1e300, "simulation.t_final", "got 1e+300"),
    ("paper", "simulation.t_final", DELETE, "simulation.t_final", "required key is missing"),
    ("paper", "simulation.max_events", 10**12, "simulation.max_events", "[1, 1e8]"),
    ("paper", "simulation.max_events", 0, "simulation.max_events", "[1, 1e8]"),
    ("paper", "simulation.max_events", 1.5, "simulation.max_events", "not a whole number"),
    ("paper", "simulation.rtol", 0, "simulation.rtol", "[1e-15, 1e-2]"),
    ("paper", "simulation.max_step", -1, "simulation.max_step", "positive"),
    ("paper", "simulation", None, "simulation", "expected a mapping"),
    ("paper", "simulatoin", {}, "simulatoin", "did you mean 'simulation'?"),
    # top level and misc
    ("paper", "name", "a b", "name", "name must be"),
    ("paper", "name", "x" * 500, "name", "..."),
    ("paper", "name", DELETE, "name", "required key is missing"),
    ("paper", "foo", 1, "foo", "valid keys: barrier"),
    ("paper", "description", ["a"], "description", "expected a string"),
    ("paper", "output", 5, "output", "expected a string"),
    ("paper", "output", "../../etc", "output", "inside the working directory"),
    ("paper", "output", "/etc/safefilter", "output", "relative path"),
    ("paper", "sweep", {"values": {"a": []}}, "sweep", "at least one value"),
    (
        "paper",
        "compare",
        {"periodic": {"tuned": {"low": 2, "high": 1}}},
        "compare.periodic.tuned",
        "0 < low < high",
    ),
]


def _id(case: tuple) -> str:
    base, key, value, _, _ = case
    text = repr(value) if value is not DELETE else "<deleted>"
    return f"{base}:{key}={text[:30]}"


def _error_of(cfg: dict[str, Any]) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        build_experiment(parse_config(cfg))
    return info.value


@pytest.mark.parametrize("name", sorted(BASES))
def test_bases_are_valid(name: str) -> None:
    built = build_experiment(parse_config(BASES[name]()))
    assert built.triggers


@pytest.mark.parametrize("case", CASES, ids=[_id(c) for c in CASES])
def test_rule_library(case: tuple) -> None:
    base, key, value, path, fragment = case
    err = _error_of(mutate(BASES[base](), key, value))
    assert err.key == path, str(err)
    assert fragment in err.reason, str(err)
    assert str(err).startswith(f"{path}: ")
    assert "\n" not in str(err)
    assert len(str(err)) < 600


@pytest.mark.parametrize("case", CASES, ids=[_id(c) for c in CASES])
def test_rule_cli(case: tuple, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base, key, value, path, fragment = case
    cfg_file = tmp_path / "exp.yaml"
    cfg_file.write_text(yaml.safe_dump(mutate(BASES[base](), key, value)))
    capsys.readouterr()
    rc = main(["validate", str(cfg_file)])
    out = capsys.readouterr()
    assert rc == 2
    lines = out.err.splitlines()
    assert len(lines) == 1, out.err
    assert lines[0].startswith(f"error: {path}: "), lines[0]
    assert fragment in lines[0]
    assert "Traceback" not in out.err + out.out


@pytest.mark.parametrize(
    "key, value, path, fragment",
    [
        ("triggers[1].sigma", 2, "triggers[1].sigma", "(0, 1]"),
        ("issf.F", -1, "issf.F", "positive"),
        ("output", "../../outside", "output", "inside the working directory"),
    ],
)
def test_run_gives_the_same_messages(
    key: str,
    value: Any,
    path: str,
    fragment: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    cfg_file = tmp_path / "exp.yaml"
    cfg_file.write_text(yaml.safe_dump(mutate(paper_config(), key, value)))
    rc = main(["run", str(cfg_file), "--out", str(tmp_path / "out"), "--no-report"])
    err = capsys.readouterr().err.splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith(f"error: {path}: ") and fragment in err[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "text, fragment",
    [
        (
            "name: x\ntriggers: [{type: naive, sigma: .nan}]\n" + BUILTIN,
            "finite",
        ),
        (
            "name: x\ntriggers: [{type: naive, sigma: .inf}]\n" + BUILTIN,
            "finite",
        ),
        (
            "name: x\ntriggers: [{type: naive, sigma: -.inf}]\n" + BUILTIN,
            "finite",
        ),
        (
            "name: x\ntriggers: [{type: naive, sigma: yes}]\n" + BUILTIN,
            "boolean",
        ),
        (
            "name: x\ntriggers: [{type: naive, sigma: '0.5'}]\n" + BUILTIN,
            "quotes",
        ),
        ("name: x\ntriggers: naive\n" + BUILTIN, "expected a list"),
        (
            "name: x\ntriggers: [{type: naive, sigma: 0.5}]\nsystem: paper_counterexample\n",
            "mapping",
        ),
        ("name: x\ntriggers: [{type: naive, sigma: 0.5}]\nsystem:\n", "mapping"),
        ("- a\n- b\n", "mapping"),
        ("just a string", "mapping"),
        ("", "empty"),
        ("name: x\nname: y\n", "duplicate key"),
        ("name: [unclosed\n", "could not read YAML"),
        ("name: x\n\tsystem: 1\n", "could not read YAML"),
    ],
)
def test_yaml_level_errors_are_one_line(
    text: str, fragment: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg_file = tmp_path / "exp.yaml"
    cfg_file.write_text(text)
    rc = main(["validate", str(cfg_file)])
    err = capsys.readouterr().err.splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error: ") and fragment in err[0], err


def test_builtin_system_needs_no_blocks() -> None:
    cfg = parse_config(
        {
            "name": "b",
            "system": {"type": "paper_counterexample"},
            "triggers": [{"type": "naive", "sigma": 0.5}],
        }
    )
    built = build_experiment(cfg)
    assert built.x0.tolist() == [0.5, 0.0]


@pytest.mark.parametrize(
    "params, path, fragment",
    [
        ({"r": -1}, "system.params.r", "positive"),
        ({"q": 1}, "system.params", "unexpected keyword"),
        ({"r": "two"}, "system.params.r", "positive"),
    ],
)
def test_builtin_params(params: dict, path: str, fragment: str) -> None:
    cfg = {
        "name": "b",
        "system": {"type": "paper_counterexample", "params": params},
        "triggers": [{"type": "naive", "sigma": 0.5}],
    }
    err = _error_of(cfg)
    assert err.key == path and fragment in err.reason, str(err)


def test_fallback_chain_option_reaches_the_filter() -> None:
    cfg = mutate(qp_config(), "controller.filter.fallback", ["osqp", "daqp"])
    built = build_experiment(parse_config(cfg))
    assert built.controller.solver_name == "fallback"
    assert [b.name for b in built.controller.backend.backends] == ["osqp", "daqp"]


def test_input_bounds_may_be_infinite() -> None:
    cfg = mutate(qp_config(), "system.u_min", [-math.inf, -2])
    built = build_experiment(parse_config(cfg))
    assert built.system.u_min[0] == -math.inf


@pytest.mark.parametrize("good", ["runs/x", "out", "./a/b", "a/../b", "runs/paper-counterexample"])
def test_output_policy_accepts_relative_paths_inside(good: str) -> None:
    assert check_output_path(good) == good


@pytest.mark.parametrize(
    "bad", ["/tmp/x", "~/x", "..", "../x", "a/../../x", "C:/x", "a\\..\\..\\x", "a\x00b", "", "."]
)
def test_output_policy_rejects_escapes(bad: str) -> None:
    with pytest.raises(ValueError):
        check_output_path(bad)

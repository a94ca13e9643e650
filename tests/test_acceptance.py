"""Acceptance: experiment files written from the documented format, not shipped in configs/.

Regression tests of the bugs found by the acceptance review, and a few of its novel
configurations run with short horizons, with assertions on the mathematics.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from safefilter.cli import main
from safefilter.errors import ConfigError, SafeFilterWarning
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import load_config
from safefilter.experiment.runner import run_experiment
from safefilter.experiment.sweep import run_sweep


def _write(tmp_path: Path, text: str, name: str = "exp.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _runs(data: dict) -> dict[str, dict]:
    return {r["label"]: r for r in data["runs"]}


SCALAR_1D = """
name: n1-closed-form
system:
  type: expression
  states: [x]
  inputs: [u]
  f: ["0"]
  g: [["1"]]
  {bounds}
barrier: {{h: "1 - x"}}
controller:
  nominal: "1"
  filter: {{margin: 0.2, solver: closed_form}}
issf: {{alpha: {{type: linear, gain: 1.0}}, iota: {{type: linear, gain: 1.0}}, d: margin, F: 1.0}}
triggers:
  - {{label: strong, type: strong, sigma: 0.5}}
  - {{label: direct, type: direct, sigma: 0.5, lipschitz: 1.0}}
  - {{label: self, type: self, sigma: 0.5, lipschitz: 1.0}}
  - {{label: naive, type: naive, sigma: 0.5}}
  - {{label: periodic-miet, type: periodic, period: miet}}
simulation: {{x0: [-1.0], t_final: {t_final}}}
"""


# --------------------------------------------------------------------- regressions


def test_scalar_input_bound_applies_to_every_input(tmp_path: Path) -> None:
    """``u_min: -2`` (a number, accepted by the schema) was rejected by the build."""
    text = """
name: scalar-bound
system:
  type: expression
  states: [x, y, z]
  inputs: [u1, u2, u3]
  f: ["0", "0", "0"]
  g: [["1","0","0"],["0","1","0"],["0","0","1"]]
  u_min: -2
  u_max: 2.5
barrier: {h: "4 - x**2 - y**2 - z**2"}
controller: {nominal: ["3", "1", "0.5"], filter: {margin: 0.1, solver: daqp}}
triggers: [{type: periodic, period: 0.1}]
simulation: {x0: [0, 0, 0], t_final: 1}
"""
    built = build_experiment(load_config(_write(tmp_path, text)))
    np.testing.assert_array_equal(built.system.u_min, [-2.0, -2.0, -2.0])
    np.testing.assert_array_equal(built.system.u_max, [2.5, 2.5, 2.5])


def test_validate_sweep_with_swept_x0_and_no_simulation_x0(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``validate`` failed with 'simulation.x0: required key is missing' though ``run`` works."""
    text = SCALAR_1D.format(bounds="", t_final=1.0).replace(
        "simulation: {x0: [-1.0], t_final: 1.0}",
        "simulation: {t_final: 1.0}\nsweep:\n  x0: {uniform: {low: [-2.0], high: [0.5]}, n: 3}\n"
        "  values: {triggers.strong.sigma: [0.3, 0.9]}",
    )
    assert "sweep:" in text
    rc = main(["validate", str(_write(tmp_path, text))])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "sweep: 6 case(s)" in out.out
    assert "strong: strong, MIET bound 0.06" in out.out  # sigma d / (L F) = 0.3 * 0.2 / 1


def test_closed_form_on_several_barriers_fails_at_validate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``solver: closed_form`` on a 3-row QP passed validate and failed at the first event."""
    text = """
name: cf-rows
system: {type: single_integrator}
controller: {filter: {solver: closed_form}}
triggers: [{type: strong, sigma: 0.5}]
"""
    rc = main(["validate", str(_write(tmp_path, text))])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1
    assert err.startswith("error: controller.filter.solver: closed_form does not apply")


def test_sweep_x0_conflict_is_keyed_under_sweep_values(tmp_path: Path) -> None:
    text = """
name: conflict
system: {type: double_integrator}
triggers: [{label: s, type: strong, sigma: 0.5}]
simulation: {x0: [0.0, 0.0]}
sweep: {x0: {points: [[0.1, 0.2]]}, values: {simulation.x0.0: [0.1]}}
"""
    with pytest.raises(ConfigError) as info:
        run_sweep(load_config(_write(tmp_path, text)), tmp_path / "o", executor="serial")
    assert info.value.key == "sweep.values.simulation.x0.0"


def test_initial_state_outside_the_safe_set_warns(tmp_path: Path) -> None:
    """theta_max = 0.3 puts the pendulum's default x0 = (-0.2, -0.2) outside h_lower >= 0."""
    text = """
name: outside
system: {type: inverted_pendulum, params: {theta_max: 0.3}}
triggers: [{type: strong, sigma: 0.5}]
"""
    with pytest.warns(SafeFilterWarning, match=r"simulation.x0: .*outside the safe set"):
        build_experiment(load_config(_write(tmp_path, text)))
    inside = text.replace("theta_max: 0.3}", "theta_max: 0.3, x0: [0.0, 0.0]}")
    with warnings.catch_warnings():
        warnings.simplefilter("error", SafeFilterWarning)
        build_experiment(load_config(_write(tmp_path, inside)))


def test_builtin_filter_with_only_a_solver_keeps_the_builtin_margin(tmp_path: Path) -> None:
    """``controller: {filter: {solver: daqp}}`` set margin 0 while the constants kept d = 0.2."""
    text = """
name: si-solver
system: {type: single_integrator}
controller: {filter: {solver: daqp}}
triggers: [{type: strong, sigma: 0.5}]
"""
    built = build_experiment(load_config(_write(tmp_path, text)))
    assert built.controller.margin == pytest.approx(0.2)
    assert built.issf.d == pytest.approx(built.controller.margin)


def test_builtin_filter_alpha_and_margin_reach_the_analytic_constants(tmp_path: Path) -> None:
    """A filter margin/alpha of a built-in used to keep the constants of the default filter."""
    text = """
name: si-margin
system: {type: single_integrator}
controller: {filter: {margin: 0.05, alpha: {type: linear, gain: 3.0}}}
triggers: [{type: strong, sigma: 0.5}]
"""
    built = build_experiment(load_config(_write(tmp_path, text)))
    assert built.controller.margin == pytest.approx(0.05)
    assert built.issf.d == pytest.approx(0.05)
    # L_iota_j = 2 sqrt(2) u_max + 2 alpha D_j, D_1 = max |x - (2, 0.3)| over [-1, 7] x [-3, 3]
    d1 = math.hypot(5.0, 3.3)
    assert built.issf.per_barrier(len(built.barriers))[0][1].gain == pytest.approx(
        2 * math.sqrt(2) + 2 * 3.0 * d1
    )
    conflict = text.replace(
        "{type: single_integrator}", "{type: single_integrator, params: {margin: 0.3}}"
    )
    with pytest.raises(ConfigError) as info:
        build_experiment(load_config(_write(tmp_path, conflict)))
    assert info.value.key == "controller.filter.margin"


def test_builtin_constants_dropped_when_the_controller_is_replaced(tmp_path: Path) -> None:
    """A nominal-only controller on a built-in used the constants of the built-in's filter."""
    text = """
name: si-nominal
system: {type: single_integrator}
controller: {nominal: ["1", "0"]}
triggers: [{type: periodic, period: 0.1}]
"""
    built = build_experiment(load_config(_write(tmp_path, text)))
    assert built.issf.F is None
    assert any("not used: the file drops the filter" in n for n in built.notes)


# --------------------------------------------------------------------- novel configs


def test_one_state_closed_form_exact_constants(tmp_path: Path) -> None:
    """x' = u, h = 1 - x, k(x) = min(1, 1 - x - d): iota(s) = s and F = 1 are exact."""
    cfg = load_config(_write(tmp_path, SCALAR_1D.format(bounds="", t_final=3.0)))
    data = run_experiment(cfg, tmp_path / "o")
    runs = _runs(data)
    tau = 0.5 * 0.2 / (1.0 * 1.0)
    for label in ("strong", "direct", "self", "periodic-miet"):
        r = runs[label]
        assert r["status"] == "completed"
        assert r["miet_bound"] == pytest.approx(tau)
        assert r["interevent"]["min"] >= tau * (1 - 1e-9)
        assert r["h_min"] >= 0
    # while k = 1 the error grows at speed 1: the strong trigger fires exactly at the MIET
    assert runs["strong"]["interevent"]["min"] == pytest.approx(tau, rel=1e-6)
    assert runs["periodic-miet"]["solves"] == round(3.0 / tau)
    assert runs["naive"]["safe"] and runs["naive"]["miet_bound"] is None
    assert runs["direct"]["solves"] <= runs["strong"]["solves"] <= runs["periodic-miet"]["solves"]


def test_planar_double_integrator_quadprog_two_ecbfs(tmp_path: Path) -> None:
    """n = 4, m = 2, two exponential CBFs; iota = sqrt(5) s from e_p + 2 e_v per row."""
    text = """
name: n4m2-quadprog
system:
  type: expression
  states: [px, py, vx, vy]
  inputs: [ax, ay]
  f: ["vx", "vy", "0", "0"]
  g: [["0","0"],["0","0"],["1","0"],["0","1"]]
  u_min: [-1, -1]
  u_max: [1, 1]
barrier: {h: ["1 - px - vx", "1 - py - vy"]}
controller:
  nominal: ["(2 - px) - 1.5*vx", "(2 - py) - 1.5*vy"]
  filter: {margin: 0.1, solver: quadprog}
issf: {d: 0.1, iota: {type: linear, gain: 2.24}, F: 2.5}
triggers:
  - {label: strong, type: strong, sigma: 0.5}
  - {label: capped, type: direct, sigma: 0.5, lipschitz: 2.24, max_interval: 0.3}
  - {label: periodic-miet, type: periodic, period: miet}
simulation: {x0: [0.0, -0.5, 0.0, 0.0], t_final: 3.0}
"""
    data = run_experiment(load_config(_write(tmp_path, text)), tmp_path / "o")
    tau = 0.5 * 0.1 / (2.24 * 2.5)
    for r in data["runs"]:
        assert r["status"] == "completed" and r["safe"]
        assert r["miet_bound"] == pytest.approx(tau)
        assert r["interevent"]["min"] >= tau * (1 - 1e-9)
    runs = _runs(data)
    assert runs["capped"]["interevent"]["max"] <= 0.3 + 1e-9
    assert runs["strong"]["solves"] < runs["periodic-miet"]["solves"]


def test_six_states_three_inputs_any_of_clarabel(tmp_path: Path) -> None:
    text = """
name: n6m3
system:
  type: expression
  states: [px, py, pz, vx, vy, vz]
  inputs: [ax, ay, az]
  f: ["vx", "vy", "vz", "0", "0", "0"]
  g: [["0","0","0"],["0","0","0"],["0","0","0"],["1","0","0"],["0","1","0"],["0","0","1"]]
  u_min: -2
  u_max: 2
barrier: {h: ["pz + vz", "2 - px - vx"], names: [floor, wall]}
controller:
  nominal: ["3 - px - 2*vx", "-vy", "-1 - pz - 2*vz"]
  filter: {margin: 0.1, solver: "qpsolvers:clarabel"}
issf: {d: margin, iota: {type: linear, gain: 2.24}, F: 4.5}
triggers:
  - {label: strong, type: strong, sigma: 0.5}
  - label: combo
    type: any_of
    members:
      - {type: direct, sigma: 0.5, lipschitz: 2.24}
      - {type: periodic, period: 0.25}
simulation: {x0: [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], t_final: 2.0}
"""
    data = run_experiment(load_config(_write(tmp_path, text)), tmp_path / "o")
    tau = 0.5 * 0.1 / (2.24 * 4.5)
    runs = _runs(data)
    assert [b["name"] for b in data["scenario"]["barriers"]] == ["floor", "wall"]
    for r in runs.values():
        assert r["status"] == "completed" and r["safe"] and r["h_min"] >= 0
        assert r["miet_bound"] == pytest.approx(tau)
        assert r["interevent"]["min"] >= tau * (1 - 1e-9)
    assert runs["combo"]["interevent"]["max"] <= 0.25 + 1e-9


def test_sweep_uniform_x0_and_two_dotted_keys(tmp_path: Path) -> None:
    """MIET bound of each values combination is sigma * margin (iota = s, F = 1)."""
    text = SCALAR_1D.format(bounds="", t_final=1.5).replace(
        "simulation: {x0: [-1.0], t_final: 1.5}",
        "simulation: {t_final: 1.5}\ncompare: {periodic: {guaranteed: true}}\nsweep:\n"
        "  x0: {uniform: {low: [-2.0], high: [0.5]}, n: 2, seed: 3}\n"
        "  values: {triggers.strong.sigma: [0.3, 0.9], controller.filter.margin: [0.1, 0.3]}",
    )
    data = run_sweep(load_config(_write(tmp_path, text)), tmp_path / "o", executor="serial")
    assert data["sweep"]["cases"] == 2 * 2 * 2
    assert data["failed_cases"] == []
    assert any("compare: ignored" in n for n in data["notes"])
    strong = [a for a in data["aggregate"] if a["label"] == "strong"]
    assert len(strong) == 4
    for a in strong:
        tau = a["triggers.strong.sigma"] * a["controller.filter.margin"]
        assert a["miet_bound"] == pytest.approx(tau)
        assert a["interevent_min"] >= tau * (1 - 1e-9)
        assert a["unsafe"] == 0 and a["h_min"] >= 0
    rows = (tmp_path / "o" / "runs.csv").read_text().splitlines()
    assert len(rows) == 1 + 8 * 5


def test_paper_builtin_with_params_superset_miet(tmp_path: Path) -> None:
    """paper_counterexample with r = 1.5: superset MIET = sigma b / (L_iota F) from its sources."""
    text = """
name: paper-builtin
system: {type: paper_counterexample, params: {r: 1.5}}
triggers:
  - {label: naive, type: naive, sigma: 0.5}
  - {label: superset, type: superset, sigma: 0.5, b: 0.3}
  - {label: periodic-miet, type: periodic, period: miet}
simulation: {t_final: 1.0, max_events: 20000}
"""
    cfg = load_config(_write(tmp_path, text))
    built = build_experiment(cfg)
    # independently of the build: iota = 2 r^3 s and F = r sqrt(1 + ((r^2 - 1) / 2)^2)
    r = 1.5
    L, F = 2.0 * r**3, r * math.sqrt(1.0 + ((r * r - 1.0) / 2.0) ** 2)
    assert built.issf.per_barrier(len(built.barriers))[0][1].gain == pytest.approx(L)
    assert built.issf.F == pytest.approx(F)
    data = run_experiment(cfg, tmp_path / "o")
    runs = _runs(data)
    assert runs["superset"]["miet_bound"] == pytest.approx(0.5 * 0.3 / (L * F))
    assert runs["periodic-miet"]["miet_bound"] == pytest.approx(runs["superset"]["miet_bound"])
    for r in runs.values():
        assert r["status"] == "completed" and r["safe"]
    assert runs["superset"]["interevent"]["min"] >= runs["superset"]["miet_bound"]


def test_naive_trigger_with_cubic_alpha_does_not_miss_an_event(tmp_path: Path) -> None:
    """Constant input and zero drift let the step grow 10x a step; the naive trigger function
    sigma |h|^3 - L |e| then dipped below 0 and came back inside one step, the event was
    missed and the state left the safe set (h_min = -80) with 2 solves."""
    text = """
name: n3m3-naive
system:
  type: expression
  states: [x, y, z]
  inputs: [u1, u2, u3]
  f: ["0", "0", "0"]
  g: [["1","0","0"],["0","1","0"],["0","0","1"]]
  u_min: -2
  u_max: 2
barrier: {h: "4 - x**2 - y**2 - z**2"}
controller:
  nominal: ["3 - x", "1", "0.5"]
  filter: {alpha: {type: cubic, gain: 1.0}, margin: 0.1, solver: osqp}
issf: {iota: {type: linear, gain: 24.0}, F: 2.5}
triggers: [{label: naive, type: naive, sigma: 0.3}]
simulation: {x0: [0.0, 0.0, 0.0], t_final: 4.0, max_events: 20000}
"""
    data = run_experiment(load_config(_write(tmp_path, text)), tmp_path / "o", write=False)
    r = _runs(data)["naive"]
    assert r["status"] == "completed"
    assert r["safe"] and r["h_min"] >= 0
    assert r["solves"] > 10


def test_issf_d_above_the_filter_margin_warns():
    """The QP gives the strong margin only up to its own margin: a larger issf.d is flagged."""
    import warnings as _w

    from safefilter.errors import SafeFilterWarning
    from safefilter.experiment.build import build_experiment
    from safefilter.experiment.config import parse_config

    doc = {
        "name": "margin-check",
        "system": {"type": "expression", "states": ["x"], "inputs": ["u"], "f": ["0"],
                   "g": [["1"]], "u_min": [-1], "u_max": [1]},
        "barrier": {"h": "x"},
        "controller": {"nominal": ["-1"], "filter": {"margin": 0.1}},
        "issf": {"iota": {"type": "linear", "gain": 1.0}, "d": 0.2, "F": 1.0},
        "triggers": [{"type": "strong", "sigma": 0.5}],
        "simulation": {"x0": [1.0], "t_final": 1.0},
    }  # fmt: skip
    with pytest.warns(SafeFilterWarning, match="exceeds the filter's margin"):
        built = build_experiment(parse_config(doc))
    assert any("exceeds the filter's margin" in n for n in built.notes)
    doc["issf"]["d"] = "margin"
    with _w.catch_warnings():
        _w.simplefilter("error", SafeFilterWarning)
        built = build_experiment(parse_config(doc))
    assert built.issf.d == 0.1

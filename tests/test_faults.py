"""Faults during a run are data (issue 6).

* an infeasible QP follows ``controller.filter.on_infeasible`` (``raise`` ends the run
  as ``infeasible``; ``hold`` keeps the previous input; ``relax`` adds one slack with
  penalty ``relax_penalty``), recorded per event and counted in results.json;
* a failed QP backend falls back along the chain and says so (SolverFallbackWarning);
* a non-finite state or input ends the run as ``diverged``;
* the naive trigger's pile-up ends as ``max_events`` with a ZenoWarning naming the
  smallest interevent time.

The infeasible scenario: ``x' = u``, ``|u| <= 0.1``, ``h = x``, ``alpha(r) = r``,
margin ``d = 1``; at ``x = 0.05`` the constraint needs ``u >= -0.05 + 1 = 0.95``.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from safefilter.barriers import Barrier
from safefilter.errors import InfeasibleError, SolverFallbackWarning, ZenoWarning
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import parse_config
from safefilter.experiment.runner import run_experiment, run_trigger
from safefilter.filter import CBFQPFilter
from safefilter.qp import available_solvers
from safefilter.simulate import simulate
from safefilter.systems import ControlAffineSystem
from safefilter.triggers import Periodic


def infeasible_config(policy: str, penalty: float | None = None) -> dict[str, Any]:
    """Single integrator with an input box that cannot meet the CBF constraint."""
    filt: dict[str, Any] = {"alpha": {"type": "linear", "gain": 1.0}, "margin": 1.0}
    filt["on_infeasible"] = policy
    if penalty is not None:
        filt["relax_penalty"] = penalty
    return {
        "name": "infeasible",
        "system": {
            "type": "expression",
            "states": ["x"],
            "inputs": ["u"],
            "f": [0],
            "g": [[1]],
            "u_min": [-0.1],
            "u_max": [0.1],
        },
        "barrier": {"h": "x"},
        "controller": {"nominal": ["0"], "filter": filt},
        "triggers": [{"label": "periodic", "type": "periodic", "period": 0.1}],
        "simulation": {"x0": [0.05], "t_final": 1.0},
    }


def _run(cfg: dict[str, Any]):
    built = build_experiment(parse_config(cfg))
    return run_trigger(built, built.triggers[0])


def test_infeasible_raise_ends_the_run() -> None:
    res, rec = _run(infeasible_config("raise"))
    assert res.status == "infeasible"
    assert "infeasible" in res.message and "0.05" in res.message
    assert rec["status"] == "infeasible"
    assert res.solves == 0


def test_infeasible_raise_from_the_filter_itself() -> None:
    built = build_experiment(parse_config(infeasible_config("raise")))
    with pytest.raises(InfeasibleError):
        built.controller.solve(np.array([0.05]))


def test_infeasible_hold_keeps_the_input_and_records_it() -> None:
    res, rec = _run(infeasible_config("hold"))
    assert res.status == "completed"
    assert set(res.qp_status) == {"held"}
    assert rec["qp_status_counts"] == {"held": res.solves}
    # nothing to hold at t = 0: the clipped nominal input (0) is held, then kept
    assert np.all(res.inputs == 0.0)


def test_hold_keeps_the_previous_input_after_a_solved_event() -> None:
    system = ControlAffineSystem(
        lambda x: np.zeros(1), lambda x: np.ones((1, 1)), 1, 1, u_min=[-0.1], u_max=[0.1]
    )
    bar = Barrier(lambda x: float(x[0]), lambda x: np.ones(1), 1, name="h")
    filt = CBFQPFilter(system, bar, lambda x: np.zeros(1), margin=1.0, on_infeasible="hold")
    prev = np.array([0.07])
    out = filt.solve(np.array([0.05]), prev)
    assert out.status == "held" and out.u.tolist() == [0.07]
    ok = filt.solve(np.array([2.0]), prev)  # u >= -2 + 1: feasible
    assert ok.status == "solved"


@pytest.mark.parametrize("penalty", [1e4, 10.0])
def test_infeasible_relax_uses_one_slack_with_the_stated_penalty(penalty: float) -> None:
    res, rec = _run(infeasible_config("relax", penalty))
    assert res.status == "completed"
    assert set(res.qp_status) == {"relaxed"}
    assert rec["qp_status_counts"] == {"relaxed": res.solves}
    # min 1/2 u^2 + p/2 s^2  s.t.  u + s >= 1 - x,  |u| <= 0.1,  s >= 0:
    # without the box u = p (1 - x) / (1 + p); with it u = min(0.1, that), s = 1 - x - u
    x = res.event_states[:, 0]
    u_free = penalty * (1.0 - x) / (1.0 + penalty)
    u = np.minimum(0.1, u_free)
    np.testing.assert_allclose(res.inputs[:, 0], u, atol=1e-6)
    np.testing.assert_allclose(res.slacks, 1.0 - x - u, atol=1e-6)


def test_relaxed_and_held_counts_in_results_json(tmp_path: Path) -> None:
    cfg = infeasible_config("relax")
    cfg["triggers"].append({"label": "slow", "type": "periodic", "period": 0.25})
    data = run_experiment(parse_config(cfg), tmp_path / "run")
    saved = json.loads((tmp_path / "run" / "results.json").read_text())
    for run in (data["runs"], saved["runs"]):
        assert [r["qp_status_counts"] for r in run] == [{"relaxed": r["solves"]} for r in run]
        assert run[1]["solves"] == 4  # events at 0, 0.25, 0.5, 0.75
    assert saved["scenario"]["filter"]["on_infeasible"] == "relax"


def _two_row_problem_filter(**kwargs: Any) -> tuple[CBFQPFilter, ControlAffineSystem]:
    system = ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2)
    b1 = Barrier(lambda x: float(x[0] + 1.0), lambda x: np.array([1.0, 0.0]), 2, name="h1")
    b2 = Barrier(lambda x: float(x[1] + 1.0), lambda x: np.array([0.0, 1.0]), 2, name="h2")
    nominal = lambda x: np.array([-3.0, -2.0])  # noqa: E731
    return CBFQPFilter(system, [b1, b2], nominal, margin=0.5, **kwargs), system


@pytest.mark.skipif(not {"osqp", "daqp"} <= set(available_solvers()), reason="needs osqp and daqp")
def test_failed_backend_falls_back_and_says_so() -> None:
    filt, _ = _two_row_problem_filter(
        solver="fallback",
        solver_options={
            "chain": ("osqp", "daqp"),
            "backend_options": {"osqp": {"max_iter": 1, "polishing": False}},
        },
    )
    with pytest.warns(SolverFallbackWarning, match=r"osqp.*falling back to 'daqp'"):
        out = filt.solve(np.array([0.0, 0.0]))
    assert out.status == "solved" and out.solver == "daqp"
    # rows: u_i >= -alpha(h_i) + d = -1 + 0.5
    np.testing.assert_allclose(out.u, [-0.5, -0.5], atol=1e-9)


@pytest.mark.skipif(not {"osqp", "daqp"} <= set(available_solvers()), reason="needs osqp and daqp")
def test_fallback_during_a_simulation_is_recorded() -> None:
    filt, system = _two_row_problem_filter(
        solver="fallback",
        solver_options={
            "chain": ("osqp", "daqp"),
            "backend_options": {"osqp": {"max_iter": 1, "polishing": False}},
        },
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = simulate(system, filt, Periodic(0.1), [0.0, 0.0], 0.5)
    assert res.status == "completed"
    assert set(res.qp_status) == {"solved"}
    assert any(issubclass(w.category, SolverFallbackWarning) for w in caught)


def test_divergence_in_finite_time() -> None:
    # x' = x^2 from x0 = 2 blows up at t = 1/2
    cfg = {
        "name": "blowup",
        "system": {
            "type": "expression",
            "states": ["x1"],
            "inputs": ["u"],
            "f": ["x1**2"],
            "g": [[0]],
        },
        "barrier": {"h": "100 - x1"},
        "controller": {"nominal": ["0"]},
        "triggers": [{"type": "periodic", "period": 0.1}],
        "simulation": {"x0": [2.0], "t_final": 1.0},
    }
    res, rec = _run(cfg)
    assert res.status == "diverged"
    assert res.t_end == pytest.approx(0.5, abs=1e-3)
    assert rec["status"] == "diverged"
    assert np.all(np.isfinite(res.x))


def test_non_finite_nominal_input_ends_as_non_finite() -> None:
    cfg = {
        "name": "nan-input",
        "system": {"type": "expression", "states": ["x1"], "inputs": ["u"], "f": [0], "g": [[1]]},
        "barrier": {"h": "10 - x1"},
        "controller": {"nominal": ["sqrt(x1)"]},
        "triggers": [{"type": "periodic", "period": 0.1}],
        "simulation": {"x0": [-1.0], "t_final": 1.0},
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy: invalid value in sqrt
        res, _ = _run(cfg)
    assert res.status == "non_finite"
    assert "nan" in res.message.lower()
    assert res.safe is None  # the run ended early: unknown, not safe


def test_non_finite_input_from_a_callable_controller() -> None:
    system = ControlAffineSystem(lambda x: np.zeros(1), lambda x: np.ones((1, 1)), 1, 1)
    calls = {"n": 0}

    def controller(x: np.ndarray) -> np.ndarray:
        calls["n"] += 1
        return np.array([np.inf if calls["n"] > 3 else 0.1])

    res = simulate(system, controller, Periodic(0.1), [0.0], 1.0)
    assert res.status == "non_finite"
    assert res.solves == 2  # the eager shape check, then events 0 and 1 are finite


def test_naive_pile_up_ends_as_max_events_with_a_zeno_warning() -> None:
    cfg = {
        "name": "zeno",
        "system": {"type": "paper_counterexample"},
        "triggers": [{"label": "naive", "type": "naive", "sigma": 0.5}],
        "simulation": {"max_events": 1500},
    }
    built = build_experiment(parse_config(cfg))
    with pytest.warns(ZenoWarning) as rec:
        res, summary = run_trigger(built, built.triggers[0], with_hold_error=False)
    assert res.status == "max_events"
    assert summary["status"] == "max_events"
    assert res.solves == 1500
    dmin = float(np.diff(res.event_times).min())
    text = str(rec[0].message)
    match = re.search(r"smallest interevent time ([0-9.e+-]+) s", text)
    assert match, text
    assert float(match.group(1)) == pytest.approx(dmin, rel=1e-2)
    assert "naive" in text

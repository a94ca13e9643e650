"""Built-in systems: parameters, analytic constants vs sampling, shipped configs, barriers."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from safefilter.constants import estimate_constants, estimate_direct_lipschitz
from safefilter.errors import ConfigError, EstimatedConstantWarning
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import BoxSpec, EstimateSpec, load_config, parse_config
from safefilter.experiment.runner import run_experiment
from safefilter.filter import CBFQPFilter
from safefilter.scenario import BUILTIN_SYSTEMS, builtin_scenario, describe_systems
from safefilter.simulate import simulate
from safefilter.triggers import Direct, Strong

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
NEW = [
    "adaptive_cruise_control",
    "unicycle",
    "double_integrator",
    "inverted_pendulum",
    "single_integrator",
]


def _filter(sc):
    return CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)


# ------------------------------------------------------------------ parameters


def test_all_registered_with_descriptions():
    desc = describe_systems()
    for name in NEW + ["paper_counterexample"]:
        assert name in BUILTIN_SYSTEMS and desc[name]


@pytest.mark.parametrize("name", NEW)
def test_unknown_parameter_names_the_key(name):
    with pytest.raises(ConfigError) as err:
        builtin_scenario(name, {"bogus_param": 1.0})
    assert err.value.key == "system.params"
    assert "'bogus_param'" in str(err.value) and "valid:" in str(err.value)


def test_bad_parameter_values_name_the_key():
    with pytest.raises(ConfigError) as err:
        builtin_scenario("adaptive_cruise_control", {"barrier": "nope"})
    assert err.value.key == "system.params.barrier"
    with pytest.raises(ConfigError) as err:
        builtin_scenario("unicycle", {"v": -1.0})
    assert err.value.key == "system.params.v"
    with pytest.raises(ConfigError) as err:  # the filter could not hold the limit
        builtin_scenario("inverted_pendulum", {"u_max": 4.0})
    assert err.value.key == "system.params.u_max"
    with pytest.raises(ConfigError) as err:
        builtin_scenario("single_integrator", {"obstacles": [1.0, 2.0]})
    assert err.value.key == "system.params.obstacles"


def test_unknown_parameter_from_a_file():
    data = {
        "name": "x",
        "system": {"type": "unicycle", "params": {"omega_maxx": 2.0}},
        "triggers": [{"type": "strong", "sigma": 0.5}],
    }
    with pytest.raises(ConfigError) as err:
        build_experiment(parse_config(data))
    assert err.value.key == "system.params" and "'omega_maxx'" in str(err.value)
    assert "did you mean 'omega_max'" in str(err.value)


def test_acc_literature_parameters_and_units():
    sc = builtin_scenario("adaptive_cruise_control")
    p = sc.params
    assert (p["m"], p["f0"], p["f1"], p["f2"]) == (1650.0, 0.1, 5.0, 0.25)
    assert (p["v0"], p["vd"], p["T_h"]) == (13.89, 24.0, 1.8)
    np.testing.assert_allclose(sc.system.u_max, [0.3 * 9.81])
    force = builtin_scenario("adaptive_cruise_control", {"input": "force"})
    np.testing.assert_allclose(force.system.u_max, [0.3 * 9.81 * 1650])
    # same QP in both units: the force solution is m times the acceleration one
    x = np.array([22.0, 45.0])
    ua, uf = _filter(sc)(x), _filter(force)(x)
    np.testing.assert_allclose(uf, 1650.0 * ua, rtol=1e-6)
    three = builtin_scenario("adaptive_cruise_control", {"position": True, "barrier": "braking"})
    assert three.system.nstates == 3 and three.x0.shape == (3,)


# ------------------------------------------------------------------ constants: analytic >= sampled

# sampling boxes inside each scenario's stated region
BOXES = {
    "adaptive_cruise_control": ([0.0, 0.0], [30.0, 150.0]),
    "unicycle": ([-1.0, -2.0, -math.pi], [13.0, 8.0, math.pi]),
    "double_integrator": ([-1.0, -2.0], [1.0, 2.0]),
    "inverted_pendulum": ([-0.53, -1.05], [0.53, 1.05]),
    "single_integrator": ([-1.0, -3.0], [7.0, 3.0]),
}


@pytest.mark.parametrize("name", NEW)
def test_analytic_constants_dominate_sampled_ratios(name):
    sc = builtin_scenario(name)
    assert all(s.startswith("analytic") for k, s in sc.issf.sources.items() if k in ("iota", "F"))
    low, high = BOXES[name]
    est = EstimateSpec(
        box=BoxSpec(low=low, high=high), error_max=0.3, samples=1500, seed=1, safety_factor=1.0
    )
    ctrl = _filter(sc)
    d = sc.issf.per_barrier(len(sc.barriers))[0][2]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EstimatedConstantWarning)
        values, info = estimate_constants(sc.system, sc.barriers, ctrl, sc.issf.alpha, est, d=d)
        L_est, msg = estimate_direct_lipschitz(sc.system, sc.barriers, ctrl, sc.issf, None, est)
    assert "estimated, not certified" in info["iota"] and "estimated, not certified" in msg
    iotas = sc.issf.iota if isinstance(sc.issf.iota, list) else [sc.issf.iota]
    assert values["iota"] <= max(i.gain for i in iotas) * (1 + 1e-9)
    assert values["F"] <= sc.issf.F * (1 + 1e-9)
    assert L_est <= sc.extra["direct_lipschitz"] * (1 + 1e-9)
    # the estimates are not vacuous: the bounds are within a modest factor of what sampling sees
    assert values["F"] >= 0.2 * sc.issf.F


@pytest.mark.parametrize("name", ["adaptive_cruise_control", "single_integrator"])
def test_estimated_constants_from_a_file(name):
    low, high = BOXES[name]
    data = {
        "name": "est",
        "system": {"type": name},
        "issf": {
            "iota": "estimate",
            "F": "estimate",
            "estimate": {"box": {"low": low, "high": high}, "samples": 800, "error_max": 0.2},
        },
        "triggers": [{"type": "strong", "sigma": 0.5}],
    }
    with pytest.warns(EstimatedConstantWarning):
        built = build_experiment(parse_config(data))
    assert "estimated, not certified" in built.issf.sources["iota"]
    assert "estimated, not certified" in built.issf.sources["F"]
    sc = builtin_scenario(name)
    gains = sc.issf.iota if isinstance(sc.issf.iota, list) else [sc.issf.iota]
    # safety factor 1.2 on a sampled worst ratio: below 1.2 x the certified bound
    assert built.issf.iota.gain <= 1.2 * max(g.gain for g in gains) * (1 + 1e-9)
    assert built.issf.F <= 1.2 * sc.issf.F * (1 + 1e-9)


# ------------------------------------------------------------------ closed loops


@pytest.mark.parametrize(
    "name,t_final",
    [
        ("adaptive_cruise_control", 8.0),
        ("unicycle", 6.0),
        ("double_integrator", 6.0),
        ("inverted_pendulum", 4.0),
        ("single_integrator", 5.0),
    ],
)
def test_guaranteed_triggers_safe_in_region_feasible(name, t_final):
    sc = builtin_scenario(name)
    ctrl = _filter(sc)
    L = sc.extra["direct_lipschitz"]
    for trig in (Strong(0.5), Direct(0.5, lipschitz=L, max_interval=0.5)):
        r = simulate(sc.system, ctrl, trig, sc.x0, t_final, issf=sc.issf)
        assert r.status == "completed", r.message
        assert r.h_min >= 0.0
        assert set(r.qp_status) == {"solved"}  # the QP stayed feasible
        assert np.all(sc.extra["in_region"](r.x))  # the constants' region held
        assert r.miet_bound is not None and r.interevent_times.min() >= r.miet_bound * (1 - 1e-9)
    if name == "double_integrator":  # the ECBF keeps the relative-degree-2 limit
        assert np.all(sc.extra["position_barrier"](r.x) >= 0)
    if name == "unicycle":  # the robot itself, not only the look-ahead point, stays out
        dist = np.linalg.norm(r.x[:, :2] - np.array([5.0, 4.0]), axis=1)
        assert dist.min() >= 2.0


# ------------------------------------------------------------------ shipped configs

SHORT = {
    "acc.yaml": 6.0,
    "unicycle.yaml": 4.0,
    "double_integrator.yaml": 5.0,
    "inverted_pendulum.yaml": 2.0,
    "single_integrator_obstacles.yaml": 4.0,
}
SYSTEM_OF = {
    "acc.yaml": "adaptive_cruise_control",
    "unicycle.yaml": "unicycle",
    "double_integrator.yaml": "double_integrator",
    "inverted_pendulum.yaml": "inverted_pendulum",
    "single_integrator_obstacles.yaml": "single_integrator",
}


def _lipschitz_values(specs):
    for s in specs:
        if s.type == "any_of":
            yield from _lipschitz_values(s.members)
        elif s.type in ("direct", "self") and isinstance(s.lipschitz, float):
            yield s.lipschitz


@pytest.mark.parametrize("fname", sorted(SHORT))
def test_shipped_config_runs_safe(fname):
    cfg = load_config(CONFIGS / fname)
    assert (
        cfg.compare is not None and cfg.compare.periodic.guaranteed and cfg.compare.periodic.tuned
    )
    kinds = {t.type for t in cfg.triggers}
    assert {"strong", "direct", "self", "periodic"} <= kinds
    sc = builtin_scenario(SYSTEM_OF[fname], cfg.system.params)
    for L in _lipschitz_values(
        cfg.triggers
    ):  # the file's numbers are the analytic bound, rounded up
        assert sc.extra["direct_lipschitz"] <= L <= sc.extra["direct_lipschitz"] * 1.001
    sim = cfg.simulation.model_copy(update={"t_final": SHORT[fname]})
    cfg = cfg.model_copy(update={"compare": None, "simulation": sim})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EstimatedConstantWarning)
        data = run_experiment(cfg, write=False)
    for run in data["runs"]:
        guaranteed = run["type"] in ("strong", "direct", "self", "any_of") or run["label"] == (
            "periodic-miet"
        )
        if guaranteed:
            assert run["status"] == "completed", run["message"]
            assert run["h_min"] >= 0.0, run["label"]
            assert run["miet_respected"] in (True, None), run["label"]
        # h_min is over the original barriers (a high-order barrier also reports its chain
        # and composite in h_min_each)
        orig = [v for v, o in zip(run["h_min_each"], run["barrier_original"]) if o]
        assert run["h_min"] == pytest.approx(min(orig))


# ------------------------------------------------------------------ several barriers


def _three_disks_file():
    return {
        "name": "disks",
        "system": {
            "type": "expression",
            "states": ["x", "y"],
            "inputs": ["ux", "uy"],
            "f": ["0", "0"],
            "g": [["1", "0"], ["0", "1"]],
            "u_min": [-1.0, -1.0],
            "u_max": [1.0, 1.0],
        },
        "barrier": {
            "h": [
                "(x - 2)**2 + (y - 0.3)**2 - 0.64",
                "(x - 4)**2 + (y + 0.5)**2 - 0.36",
                "(x - 3.2)**2 + (y - 1.8)**2 - 0.25",
            ],
            "names": ["a", "b", "c"],
        },
        "controller": {
            "nominal": ["-(x - 6)", "-y"],
            "filter": {"alpha": {"type": "linear", "gain": 1.0}, "margin": 0.2},
        },
        "issf": {"iota": {"type": "linear", "gain": 15.6}, "d": "margin", "F": 1.4142136},
        "triggers": [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {
                "label": "direct",
                "type": "direct",
                "sigma": 0.5,
                "lipschitz": 15.6,
                "max_interval": 0.5,
            },
        ],
        "simulation": {"x0": [0.0, 0.0], "t_final": 4.0},
    }


def test_several_barriers_in_a_file_match_the_builtin():
    built = build_experiment(parse_config(_three_disks_file()))
    assert [b.name for b in built.barriers] == ["a", "b", "c"]
    G, h = built.controller.constraints(np.array([1.0, -0.5]))
    assert G.shape == (3, 2) and h.shape == (3,)  # one QP row per barrier
    sc = builtin_scenario("single_integrator")
    ref = _filter(sc)
    for x in np.random.default_rng(0).uniform([-1, -2], [6, 2], size=(30, 2)):
        if min(b(x) for b in sc.barriers) < 0:
            continue
        np.testing.assert_allclose(built.controller(x), ref(x), atol=1e-7)
    data = run_experiment(parse_config(_three_disks_file()), write=False)
    for run in data["runs"]:
        assert len(run["h_min_each"]) == 3
        # h_min is over the original barriers (a high-order barrier also reports its chain
        # and composite in h_min_each)
        orig = [v for v, o in zip(run["h_min_each"], run["barrier_original"]) if o]
        assert run["h_min"] == pytest.approx(min(orig)) and run["h_min"] >= 0
    # MIET bound = min over barriers (here one iota for all: the same for all but d/iota F)
    strong = data["runs"][0]
    assert strong["miet_bound"] == pytest.approx(0.5 * 0.2 / (15.6 * 1.4142136))


def test_several_barriers_miet_is_min_over_barriers_and_fires_on_any():
    sc = builtin_scenario("single_integrator")
    ctx_bounds = [0.5 * 0.2 / (io.gain * sc.issf.F) for io in sc.issf.iota]
    r = simulate(sc.system, _filter(sc), Strong(0.5), sc.x0, 5.0, issf=sc.issf)
    assert r.miet_bound == pytest.approx(min(ctx_bounds))
    assert r.interevent_times.min() >= r.miet_bound * (1 - 1e-9)
    # the direct trigger fires when the condition of *some* barrier is met
    L = sc.extra["direct_lipschitz"]
    rd = simulate(
        sc.system, _filter(sc), Direct(0.5, lipschitz=L, max_interval=0.5), sc.x0, 5.0, issf=sc.issf
    )
    fired_by = set()
    for i in range(1, rd.solves):
        x, u = rd.event_states[i], rd.inputs[i - 1]
        vals = [float(b.gradient(x) @ (sc.system.g(x) @ u)) + b(x) - 0.5 * 0.2 for b in sc.barriers]
        if min(vals) < 1e-6:
            fired_by.add(int(np.argmin(vals)))
        else:  # otherwise the cap fired it
            assert rd.event_times[i] - rd.event_times[i - 1] == pytest.approx(0.5)
    assert fired_by  # some events came from a barrier condition

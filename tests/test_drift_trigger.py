"""The performance-aware drift trigger and the greedy co-designed input (safefilter.region)."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf
from safefilter.errors import ConfigError
from safefilter.experiment.config import parse_config
from safefilter.region import Drift, TransformedFilter, _DriftCheckMonitor
from safefilter.triggers import AnyOf, Direct, SelfTriggered, TriggerContext, make_trigger

L_SI = 15.585  # the single integrator's direct Lipschitz constant (configs/...obstacles.yaml)


def _si():
    sc = sf.builtin_scenario("single_integrator")
    k = sf.CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)
    return sc, k


def _run(trig, t_final=None):
    sc, k = _si()
    run = sf.simulate(
        sc.system, k, trig, sc.x0, t_final or sc.t_final, barriers=sc.barriers, issf=sc.issf
    )
    return sc, k, run


def test_continuous_drift_fires_when_the_input_has_drifted_by_epsilon():
    eps = 0.1
    sc, k, run = _run(AnyOf([Direct(0.5, lipschitz=L_SI), Drift(eps)]))
    _, _, alone = _run(Direct(0.5, lipschitz=L_SI))
    assert alone.solves == 1  # the direct trigger starves the nominal controller
    assert run.status == "completed" and run.safe is True
    assert run.solves > 20
    # at each event the held input is (at most, and here exactly) eps from k(x_{i+1})
    drift = [
        np.linalg.norm(u - k.solve(x).u) for u, x in zip(run.inputs[:-1], run.event_states[1:])
    ]
    assert max(drift) <= eps * (1 + 1e-6)
    assert np.median(drift) == pytest.approx(eps, rel=1e-6)
    assert sf.hold_error(run, k) < 0.01 * sf.hold_error(alone, k)
    assert run.monitoring["trigger"]["drift_evaluations"] > run.solves
    assert run.x[-1] == pytest.approx([6.0, 0.0], abs=0.05)  # reaches the goal now


def test_scheduled_drift_checks_on_its_grid():
    Tc, eps = 0.01, 0.1
    sc, k, run = _run(Drift(eps, check_period=Tc), t_final=5.0)  # alone: no safety claim
    assert run.status == "completed" and run.solves > 10
    d = run.interevent_times
    np.testing.assert_allclose(d / Tc, np.round(d / Tc), atol=1e-6)  # events only at checks
    assert d.min() >= Tc * (1 - 1e-9)
    n_eval = run.monitoring["trigger"]["drift_evaluations"]
    assert n_eval <= 5.0 / Tc + 1
    # the check that fired saw a drift >= eps; the one before it (one period earlier), < eps
    for t0, t1, u in zip(run.event_times[:-1], run.event_times[1:], run.inputs[:-1]):
        x1 = run.event_states[np.searchsorted(run.event_times, t1)]
        assert np.linalg.norm(u - k.solve(x1).u) >= eps
        if t1 - t0 > 1.5 * Tc:
            j = np.searchsorted(run.t, t1 - Tc - 1e-12)
            if abs(run.t[j] - (t1 - Tc)) < 1e-9:  # a stored point at the previous check
                assert np.linalg.norm(u - k.solve(run.x[j]).u) < eps
    trig = AnyOf([Direct(0.5, lipschitz=L_SI), Drift(eps, check_period=Tc)])
    _, _, both = _run(trig, t_final=5.0)
    assert both.safe is True and both.assumptions["held"] is True
    ctx = TriggerContext(sc.system, sc.barriers, sc.issf, controller=k)
    assert Drift(0.1, check_period=Tc).miet(ctx) == Tc
    assert trig.miet(TriggerContext(sc.system, sc.barriers, sc.issf)) == pytest.approx(
        min(Tc, 0.5 * 0.2 / (L_SI * sc.issf.F))
    )


def test_relative_threshold_and_zero_input():
    sc, k = _si()
    ctx = TriggerContext(sc.system, sc.barriers, sc.issf, controller=k)
    mon = Drift(0.5, relative=True, check_period=0.1).monitor(ctx)
    assert isinstance(mon, _DriftCheckMonitor)
    x = np.array([0.0, 0.0])
    u = k.solve(x).u
    mon.reset(0.0, x, u)
    assert mon.threshold == pytest.approx(0.5 * np.linalg.norm(u))
    assert not mon.check(0.1, x)
    assert mon.check(0.1, np.array([5.9, 0.0]))  # k -> 0 near the goal: drift ~ |u|
    mon.reset(0.0, x, np.zeros(2))  # a zero held input has no relative scale: inactive
    assert mon.threshold == 0.0 and not mon.check(0.1, np.array([5.9, 0.0]))
    mon = Drift(0.5, relative=True, floor=0.05, check_period=0.1).monitor(ctx)
    mon.reset(0.0, x, np.zeros(2))
    assert mon.threshold == 0.05 and mon.check(0.1, x)
    sc2, k2, run = _run(AnyOf([Direct(0.5, lipschitz=L_SI), Drift(0.2, relative=True)]), 5.0)
    assert run.status == "completed" and run.safe is True and run.solves > 5


def test_drift_validation_and_yaml():
    for bad in ({"epsilon": 0}, {"epsilon": 0.1, "relative": "yes"}, {"epsilon": 0.1, "floor": -1}):
        with pytest.raises(ConfigError):
            Drift(**bad)
    with pytest.raises(ConfigError, match="check_period"):
        Drift(0.1, check_period=0.0)
    sc, k = _si()
    with pytest.raises(ConfigError, match="controller"):
        Drift(0.1).monitor(TriggerContext(sc.system, sc.barriers, sc.issf))
    trig = make_trigger({"type": "drift", "epsilon": 0.2, "relative": True, "check_period": 0.05})
    assert trig.params() == {
        "label": "drift",
        "type": "drift",
        "epsilon": 0.2,
        "relative": True,
        "check_period": 0.05,
    }
    cfg = parse_config(
        {
            "name": "d",
            "system": {"type": "single_integrator"},
            "triggers": [
                {
                    "type": "any_of",
                    "members": [
                        {"type": "direct", "sigma": 0.5, "greedy": 0.1},
                        {"type": "drift", "epsilon": 0.1, "check_period": 0.01},
                    ],
                }
            ],
        }
    )
    assert cfg.triggers[0].members[1].check_period == 0.01
    with pytest.raises(ConfigError, match="epsilon"):
        parse_config(
            {
                "name": "d",
                "system": {"type": "single_integrator"},
                "triggers": [{"type": "drift", "epsilon": -0.1}],
            }
        )


# ---------------------------------------------------------------------------- greedy


def _direct_margin(k, x, u, sigma=0.5):
    """``min_j dh_j (f + g u) + alpha(h_j) - (1 - sigma) d`` (beta = alpha)."""
    return min(
        float(b.gradient(x) @ (k.system.f(x) + k.system.g(x) @ u))
        + float(a(b(x)))
        - (1 - sigma) * k.margin
        for b, a in zip(k.barriers, k.alphas)
    )


def test_greedy_input_enlarges_the_direct_margin_and_stays_a_qp():
    sc, k = _si()
    ctx = TriggerContext(sc.system, sc.barriers, sc.issf)
    kg = Direct(0.5, lipschitz=L_SI, greedy=0.3).wrap_controller(k, ctx)
    assert isinstance(kg, TransformedFilter) and kg.greedy == 0.3
    assert np.all(kg.tightening == 0)
    assert Direct(0.5).wrap_controller(k, ctx) is k  # no greedy: the filter itself
    better = 0
    for x in ([5.5, 0.5], [4.8, 1.2], [5.2, 0.0], [4.6, -0.6], [1.0, 0.3]):
        x = np.asarray(x)
        u, ug = k.solve(x).u, kg.solve(x).u
        G, h = k.constraints(x)
        assert np.all(G @ ug <= h + 1e-7)  # the CBF rows still hold
        assert np.all(np.abs(ug) <= 1 + 1e-9)  # and the box
        assert _direct_margin(k, x, ug) >= _direct_margin(k, x, u) - 1e-9
        better += _direct_margin(k, x, ug) > _direct_margin(k, x, u) + 1e-3
    assert better >= 3
    # one barrier, no box: the greedy QP still has the closed form (same P, same rows)
    system = sf.ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2)
    disk = sf.Barrier(lambda x: x @ x - 1.0, lambda x: 2 * x, 2)
    k1 = sf.CBFQPFilter(system, disk, nominal=lambda x: np.array([0.0, 1.0]), solver="closed_form")
    ctx1 = TriggerContext(system, [disk], sf.ISSfConstants())
    k1g = Direct(0.5, greedy=0.5).wrap_controller(k1, ctx1)
    x = np.array([2.0, 0.0])
    # optimum of 1/2 |u - (0, 1)|^2 - 0.5 (x / |x|).u (row 4 u_x >= -3 inactive): (0.5, 1)
    np.testing.assert_allclose(k1g.solve(x).u, [0.5, 1.0], atol=1e-12)
    assert k1g.solve(x).solver == k1.solve(x).solver


def test_greedy_self_triggered_needs_fewer_solves():
    _, _, plain = _run(SelfTriggered(0.5, lipschitz=L_SI))
    _, _, greedy = _run(SelfTriggered(0.5, lipschitz=L_SI, greedy=0.5))
    assert plain.safe is True and greedy.safe is True
    assert greedy.assumptions["held"] is True
    assert greedy.solves < 0.95 * plain.solves  # 1054 against 1143
    with pytest.raises(ConfigError, match="greedy"):
        Direct(0.5, greedy=-1.0)


def test_runtime_drives_a_scheduled_drift_check():
    from safefilter.runtime import EventTriggeredController

    sc, k = _si()
    etc = EventTriggeredController(
        k, AnyOf([Direct(0.5, lipschitz=L_SI), Drift(0.1, check_period=0.01)]), issf=sc.issf
    )
    x, dt = sc.x0.astype(float).copy(), 1e-3
    for i in range(5000):
        x = x + dt * etc.step(i * dt, x)
    assert 10 < etc.solves < 500  # the direct trigger alone would solve once
    assert np.linalg.norm(x - [6.0, 0.0]) < 2.5
    assert etc.h_min >= 0

"""The direct and self-triggered rules and the combinators (beyond the paper)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from safefilter.errors import ZenoWarning
from safefilter.filter import CBFQPFilter
from safefilter.scenario import builtin_scenario
from safefilter.simulate import simulate
from safefilter.triggers import (
    AnyOf,
    Direct,
    Periodic,
    SelfTriggered,
    Strong,
    TriggerContext,
    make_trigger,
)


def _setup(name):
    sc = builtin_scenario(name)
    return sc, CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)


def _first_event(sc, ctrl, trig, x, horizon):
    """Time of the first event after a reset at ``x`` (``inf`` if none within ``horizon``)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ZenoWarning)
        r = simulate(sc.system, ctrl, trig, x, horizon, issf=sc.issf, max_events=1)
    return r.t_end if r.status == "max_events" else math.inf


@pytest.mark.parametrize(
    "name,t_final",
    [
        ("double_integrator", 6.0),
        ("adaptive_cruise_control", 8.0),
        ("single_integrator", 4.0),
        ("inverted_pendulum", 3.0),
    ],
)
def test_direct_never_fires_before_strong_from_the_same_state(name, t_final):
    sc, ctrl = _setup(name)
    L = sc.extra["direct_lipschitz"]
    r = simulate(sc.system, ctrl, Strong(0.5), sc.x0, t_final, issf=sc.issf)
    states = r.event_states[:: max(1, r.solves // 12)]
    for x in states:
        t_strong = _first_event(sc, ctrl, Strong(0.5), x, 5.0)
        t_direct = _first_event(sc, ctrl, Direct(0.5, lipschitz=L), x, 5.0)
        assert t_direct >= t_strong * (1 - 1e-9)


def test_direct_lipschitz_of_double_integrator_is_exact():
    sc, ctrl = _setup("double_integrator")
    L = sc.extra["direct_lipschitz"]
    b = sc.barriers[0]
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(400):
        u = rng.uniform(-1, 1, size=1)
        x, y = rng.uniform(-2, 2, size=(2, 2))

        def V(z, u=u):
            return float(b.gradient(z) @ sc.system.dynamics(z, u)) + b(z)

        worst = max(worst, abs(V(x) - V(y)) / np.linalg.norm(x - y))
    assert worst <= L * (1 + 1e-12) and worst >= 0.98 * L  # affine: the bound is attained


@pytest.mark.parametrize(
    "name,t_final",
    [("double_integrator", 10.0), ("inverted_pendulum", 4.0), ("adaptive_cruise_control", 10.0)],
)
def test_direct_interevent_respects_its_miet(name, t_final):
    sc, ctrl = _setup(name)
    L = sc.extra["direct_lipschitz"]
    r = simulate(
        sc.system, ctrl, Direct(0.5, lipschitz=L, max_interval=1.0), sc.x0, t_final, issf=sc.issf
    )
    d = min(c[2] for c in sc.issf.per_barrier(len(sc.barriers)))
    assert r.miet_bound == pytest.approx(0.5 * d / (L * sc.issf.F))
    assert r.h_min >= 0 and r.solves > 3
    assert r.interevent_times.min() >= r.miet_bound * (1 - 1e-9)


def test_direct_without_lipschitz_has_no_miet_but_is_safe():
    sc, ctrl = _setup("double_integrator")
    r = simulate(sc.system, ctrl, Direct(0.5), sc.x0, 6.0, issf=sc.issf)
    assert r.miet_bound is None and r.h_min >= 0


@pytest.mark.parametrize("name", ["double_integrator", "single_integrator", "unicycle"])
def test_self_triggered_schedule_and_safety(name):
    sc, ctrl = _setup(name)
    L = sc.extra["direct_lipschitz"]
    trig = SelfTriggered(0.5, lipschitz=L)
    r = simulate(sc.system, ctrl, trig, sc.x0, 3.0, issf=sc.issf)
    assert r.status == "completed" and r.h_min >= 0
    assert r.interevent_times.min() >= r.miet_bound * (1 - 1e-9)
    # each interval is v(x_i) / (L F) with v the direct function (or the MIET when larger)
    mon = Direct(0.5, lipschitz=L).monitor(TriggerContext(sc.system, sc.barriers, sc.issf))
    for i in range(r.solves - 1):
        mon.reset(r.event_times[i], r.event_states[i], r.inputs[i])
        tau = max(mon.value(r.event_states[i]) / (L * sc.issf.F), r.miet_bound)
        assert r.event_times[i + 1] - r.event_times[i] == pytest.approx(tau, rel=1e-9, abs=1e-12)


def test_self_triggered_does_not_stretch_a_violated_row():
    sc, _ = _setup("double_integrator")
    L = sc.extra["direct_lipschitz"]
    mon = SelfTriggered(0.5, lipschitz=L).monitor(TriggerContext(sc.system, sc.barriers, sc.issf))
    x = np.array([0.5, 0.24])  # h = 0.01: the held input u = 1 violates the row
    mon.reset(0.0, x, np.array([1.0]))
    assert mon.next_time() < mon.miet_bound


def test_any_of_and_max_interval():
    sc, ctrl = _setup("single_integrator")
    L = sc.extra["direct_lipschitz"]
    spec = {
        "label": "capped",
        "type": "any_of",
        "members": [
            {"type": "direct", "sigma": 0.5, "lipschitz": L},
            {"type": "periodic", "period": 0.5},
        ],
    }
    capped = make_trigger(spec)
    assert isinstance(capped, AnyOf) and capped.guarantees_safety
    r1 = simulate(sc.system, ctrl, capped, sc.x0, 5.0, issf=sc.issf)
    r2 = simulate(
        sc.system, ctrl, Direct(0.5, lipschitz=L, max_interval=0.5), sc.x0, 5.0, issf=sc.issf
    )
    np.testing.assert_allclose(r1.event_times, r2.event_times, rtol=0, atol=1e-12)
    assert r1.interevent_times.max() <= 0.5 + 1e-12 and r1.h_min >= 0
    direct = simulate(sc.system, ctrl, Direct(0.5, lipschitz=L), sc.x0, 5.0, issf=sc.issf)
    assert r1.miet_bound == pytest.approx(min(direct.miet_bound, 0.5))
    # the cap only adds events: every event of the uncapped rule within the first interval is kept
    assert r1.solves > direct.solves
    # a member without a MIET bound removes the bound of the combination
    no_bound = AnyOf([Direct(0.5), Periodic(0.5)])
    assert no_bound.miet(TriggerContext(sc.system, sc.barriers, sc.issf)) is None

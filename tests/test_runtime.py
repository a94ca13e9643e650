"""The runtime API: EventTriggeredController in a control loop."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from safefilter.errors import ConfigError, ZenoWarning
from safefilter.filter import CBFQPFilter
from safefilter.runtime import EventTriggeredController
from safefilter.scenario import builtin_scenario
from safefilter.simulate import simulate
from safefilter.triggers import Direct, Periodic, SelfTriggered, Strong


@pytest.fixture(scope="module")
def di():
    sc = builtin_scenario("double_integrator")
    return sc, CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)


def _flow(sc, x, u, t0, t1):
    sol = solve_ivp(lambda t, y: sc.system.dynamics(y, u), (t0, t1), x, rtol=1e-11, atol=1e-13)
    return sol.y[:, -1]


TRIGGERS = {
    "strong": lambda L: Strong(0.5),
    "direct": lambda L: Direct(0.5, lipschitz=L),
    "direct-capped": lambda L: Direct(0.5, lipschitz=L, max_interval=0.3),
    "self": lambda L: SelfTriggered(0.5, lipschitz=L),
}


@pytest.mark.parametrize("kind", sorted(TRIGGERS))
def test_runtime_loop_events_match_the_simulator(di, kind):
    """Run the loop at dt; after each runtime event, the simulator from the same state gives the
    exact event time: the runtime's next event is the first sample at or after it."""
    sc, ctrl = di
    L = sc.extra["direct_lipschitz"]
    trig = TRIGGERS[kind](L)
    dt, T = 1e-3, 3.0
    etc = EventTriggeredController(ctrl, trig, issf=sc.issf)
    x = sc.x0.copy()
    reset_states = []
    n = int(round(T / dt))
    for j in range(n):
        t = j * dt
        before = etc.solves
        u = etc.step(t, x)
        if etc.solves > before:
            reset_states.append(x.copy())
        x = _flow(sc, x, u, t, t + dt)
    ev = np.array(etc.event_times)
    assert ev.size >= 3 and etc.solves == ev.size
    h = [sc.barriers[0](s) for s in reset_states]
    assert min(h) >= 0
    for k in range(ev.size - 1):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ZenoWarning)
            r = simulate(sc.system, ctrl, trig, reset_states[k], 2.0, issf=sc.issf, max_events=1)
        exact = r.t_end if r.status == "max_events" else math.inf
        gap = ev[k + 1] - ev[k]
        # a max_interval cap keeps its schedule anchored at the first event (events at the
        # first call at or after t0 + k T), so a scheduled event may come up to dt early
        # against a schedule restarted at the reset state
        slack = dt if kind == "direct-capped" else 0.0
        assert exact - slack - 1e-9 <= gap <= exact + dt + 1e-9
    # the runtime's intervals respect the MIET bound as well
    assert np.diff(ev).min() >= etc.miet_bound * (1 - 1e-9)


def test_runtime_on_simulator_dense_states_periodic(di):
    """Driven by the simulator's states at a fine rate, a scheduled trigger gives its events."""
    sc, ctrl = di
    period, dt, T = 2.0**-4, 2.0**-10, 2.0
    r = simulate(sc.system, ctrl, Periodic(period), sc.x0, T, issf=sc.issf)
    etc = EventTriggeredController(ctrl, Periodic(period), issf=sc.issf)
    ts = np.arange(0, T, dt)
    ends = np.append(r.event_times, T)
    for i in range(r.solves):
        for t in ts[(ts >= ends[i]) & (ts < ends[i + 1])]:
            x = (
                _flow(sc, r.event_states[i], r.inputs[i], ends[i], t)
                if t > ends[i]
                else r.event_states[i]
            )
            u = etc.step(t, x)
            np.testing.assert_allclose(u, r.inputs[i], atol=1e-8)
    assert etc.solves == r.solves
    for s in r.event_times:
        assert np.any(
            (np.array(etc.event_times) >= s - 1e-12) & (np.array(etc.event_times) <= s + dt)
        )


def test_runtime_counts_reset_and_holds(di):
    sc, ctrl = di
    etc = EventTriggeredController(ctrl, Periodic(0.1), issf=sc.issf)
    u0 = etc.step(0.0, sc.x0)
    assert etc.solves == 1 and etc.event_times == [0.0]
    np.testing.assert_allclose(etc.step(0.05, sc.x0 + 0.01), u0)  # held, no solve
    assert etc.solves == 1 and not etc.due(0.06, sc.x0)
    etc.step(0.1, sc.x0)
    assert etc.solves == 2
    etc.reset()
    assert etc.solves == 0 and etc.event_times == [] and etc.u is None
    etc.step(0.0, sc.x0)
    assert etc.solves == 1
    with pytest.raises(ConfigError):
        etc.step(-1.0, sc.x0)
    with pytest.raises(ConfigError):
        etc.step(1.0, np.zeros(3))


def test_runtime_plain_callable_needs_a_system(di):
    sc, _ = di
    with pytest.raises(ConfigError):
        EventTriggeredController(lambda x: np.zeros(1), Periodic(0.1))
    etc = EventTriggeredController(lambda x: np.array([0.5]), Periodic(0.1), system=sc.system)
    np.testing.assert_allclose(etc.step(0.0, sc.x0), [0.5])
    assert etc.miet_bound == 0.1


@pytest.mark.parametrize("T,dt,t_end", [(0.3, 0.1, 30.0), (0.25, 0.1, 20.0), (0.07, 0.03, 5.0)])
def test_runtime_periodic_schedule_is_anchored_at_the_first_event(di, T, dt, t_end):
    """Calls at t = i dt (not bit-equal to multiples of T): one event at the first call at or
    after each k T, never a hold longer than T + dt. The old schedule restarted from the call
    time (T = 0.3, dt = 0.1 over 30 s: 96 solves, holds of 0.4 s)."""
    sc, ctrl = di
    etc = EventTriggeredController(ctrl, Periodic(T), issf=sc.issf)
    calls = [i * dt for i in range(int(round(t_end / dt)) + 1)]
    for t in calls:
        etc.step(t, sc.x0)
    ev = np.array(etc.event_times)
    expected = [min(c for c in calls if c >= k * T - 1e-12) for k in range(int(t_end / T) + 1)]
    expected = sorted(set(c for c in expected if c <= calls[-1]))
    np.testing.assert_allclose(ev, expected)
    assert np.diff(ev).max() <= T + dt + 1e-12


def test_runtime_tracks_h_min_and_warns_when_called_slower_than_the_miet(di):
    from safefilter.errors import SampledDataWarning

    sc, ctrl = di
    etc = EventTriggeredController(ctrl, Strong(0.5), issf=sc.issf)
    tau = etc.miet_bound
    assert tau is not None
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        x = sc.x0.copy()
        for j in range(5):
            etc.step(j * 3 * tau, x)
    hits = [w for w in rec if issubclass(w.category, SampledDataWarning)]
    assert len(hits) == 1  # once, not at every call
    # h_min is about the set kept safe: the original h of the high-order barrier (review 6)
    assert etc.h_min == pytest.approx(sc.barriers[0].chain[0](sc.x0))
    etc2 = EventTriggeredController(ctrl, Strong(0.5), issf=sc.issf)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SampledDataWarning)
        for j in range(5):
            etc2.step(j * 0.5 * tau, sc.x0)


def test_runtime_rejects_non_finite_states_and_non_numeric_times(di):
    sc, ctrl = di
    etc = EventTriggeredController(ctrl, Strong(0.5), issf=sc.issf)
    etc.step(0.0, sc.x0)
    bad = sc.x0.copy()
    bad[0] = np.nan
    with pytest.raises(ConfigError, match="finite"):
        etc.step(0.1, bad)
    with pytest.raises(ConfigError, match="number"):
        etc.step("0.5", sc.x0)


def test_runtime_h_min_is_h_not_the_shifted_barrier(di):
    """A barrier with an offset (the superset shift b: ``bar(x) = h(x) + b``) is judged on
    ``h``, as the simulator's ``h_min`` (values minus offset): the runtime reported
    ``h + b``."""
    from safefilter.barriers import Barrier

    sc, _ = di
    b = 0.5
    h = Barrier(lambda x: float(1.0 - x[0] ** 2), lambda x: np.array([-2.0 * x[0], 0.0]), 2)
    shifted = h.shifted(b)
    etc = EventTriggeredController(
        lambda x: np.array([0.0]), Periodic(0.1), system=sc.system, barriers=[shifted]
    )
    xs = [np.array([0.2, 0.0]), np.array([0.9, 0.0]), np.array([0.5, 0.0])]
    for k, x in enumerate(xs):
        etc.step(0.1 * k, x)
    assert etc.h_min == pytest.approx(min(1.0 - x[0] ** 2 for x in xs), abs=1e-15)

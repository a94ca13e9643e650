"""Sampled-data triggers: checked at t_i + k T_s only, safe between samples when admissible."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import sympy
from hypothesis import given, settings
from hypothesis import strategies as st

from safefilter import bench
from safefilter.errors import ConfigError
from safefilter.interval import IntervalError, evaluate
from safefilter.runtime import EventTriggeredController
from safefilter.sampled import SampledMonitor, largest_admissible_period
from safefilter.simulate import simulate
from safefilter.triggers import AnyOf, Direct, Naive, Periodic, SelfTriggered, Strong

X, Y = sympy.symbols("x y")
EXPRS = [
    X**2 - 2 * X * Y,
    sympy.sin(3 * X) * Y + sympy.exp(-X * Y),
    sympy.sqrt(X**2 + 1) - sympy.cos(Y) ** 3,
    sympy.Abs(X - Y) / (1 + X**2),
    sympy.tanh(X) * sympy.Max(X, Y) - sympy.Min(X, 2 * Y),
    X**3 / (1 + Y**2) + sympy.atan(Y),
    sympy.cosh(X) - sympy.sinh(Y) * sympy.sign(X),
]
FUNCS = [sympy.lambdify((X, Y), e, "math") for e in EXPRS]


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    st.integers(0, len(EXPRS) - 1),
    st.floats(-3, 3),
    st.floats(0, 2),
    st.floats(-3, 3),
    st.floats(0, 2),
)
def test_interval_evaluation_encloses_every_value(k, a, wa, b, wb):
    box = {X: (a, a + wa), Y: (b, b + wb)}
    lo, hi = evaluate(EXPRS[k], box)
    rng = np.random.default_rng(k)
    for _ in range(200):
        v = FUNCS[k](rng.uniform(a, a + wa), rng.uniform(b, b + wb))
        assert lo <= v <= hi
    # the ends of the box too
    for xv in (a, a + wa):
        for yv in (b, b + wb):
            assert lo <= FUNCS[k](xv, yv) <= hi


def test_interval_evaluation_refuses_what_it_cannot_enclose():
    with pytest.raises(IntervalError):
        evaluate(sympy.log(X), {X: (-1.0, 1.0)})
    with pytest.raises(IntervalError):
        evaluate(X + Y, {X: (0.0, 1.0)})  # no interval for y


def _si(nbar=3):
    sc = bench.single_integrator(2, nbar, t_final=6.0)
    return sc


def _callable_builtin_si():
    """The built-in single integrator with its functions hidden behind Python callables.

    (The built-in is written as expressions, which give the local interval bound; these
    tests are about a system the library cannot look into.)
    """
    from safefilter import Barrier, ControlAffineSystem
    from safefilter.scenario import builtin_scenario

    sc = builtin_scenario("single_integrator")
    s0 = sc.system
    sc.system = ControlAffineSystem(
        lambda x: np.asarray(s0.f(x), dtype=float),
        lambda x: np.asarray(s0.g(x), dtype=float),
        2,
        2,
        u_min=s0.u_min,
        u_max=s0.u_max,
    )
    sc.barriers = [
        Barrier(lambda x, b=b: float(b(x)), lambda x, b=b: b.gradient(x), 2, name=b.name)
        for b in sc.barriers
    ]
    return sc


def test_global_bound_admits_exactly_the_periods_below_the_miet():
    """A Python-callable system: only the global bound R T_s exists (iota' F for strong with
    beta = alpha); it admits T_s below sigma d / (L F), the continuous MIET bound."""
    from safefilter import CBFQPFilter

    sc = _callable_builtin_si()
    ctrl = CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)
    cont = simulate(sc.system, ctrl, Strong(0.5), sc.x0, sc.t_final, issf=sc.issf)
    tau = cont.miet_bound
    below = simulate(
        sc.system, ctrl, Strong(0.5, sample_period=0.9 * tau), sc.x0, sc.t_final, issf=sc.issf
    )
    above = simulate(
        sc.system, ctrl, Strong(0.5, sample_period=2.0 * tau), sc.x0, sc.t_final, issf=sc.issf
    )
    assert below.sampled_data["bound"] == "global"
    assert below.sampled_data["admissible"] is True
    assert below.sampled_data["largest_period_global"] == pytest.approx(tau, rel=1e-9)
    assert below.safe is True and below.guaranteed is True
    assert above.sampled_data["admissible"] is False
    assert above.guaranteed is False
    # events only at samples: every interevent time is a multiple of T_s
    d = np.diff(below.event_times) / (0.9 * tau)
    np.testing.assert_allclose(d, np.round(d), atol=1e-6)
    # it saves solves against periodic resampling at the same period
    per = simulate(sc.system, ctrl, Periodic(0.9 * tau), sc.x0, sc.t_final, issf=sc.issf)
    assert below.solves < per.solves


def test_local_bound_admits_larger_periods_and_the_terms_stay_positive_between_samples():
    sc = _si()
    mon = Strong(0.5, sample_period=1e-3).monitor(
        __import__("safefilter").TriggerContext(sc.system, sc.barriers, sc.issf)
    )
    assert isinstance(mon, SampledMonitor) and mon.local is not None
    x0 = np.asarray(sc.x0, dtype=float)
    u0 = sc.controller.solve(x0).u
    T_local = largest_admissible_period(mon, x0, u0, hi=1.0)
    T_global = mon.report()["largest_period_global"]
    assert T_local > T_global  # the local bound is the point of it
    Ts = 0.5 * T_local
    trig = Strong(0.5, sample_period=Ts)
    r = simulate(
        sc.system, sc.controller, trig, sc.x0, sc.t_final, barriers=sc.barriers, issf=sc.issf
    )
    assert r.sampled_data["bound"].startswith("local")
    assert r.safe is True
    # check the guarantee against the continuous trigger terms along the trajectory: on
    # every interval that started admissible, the strong terms never reached 0
    from safefilter.triggers import TriggerContext

    inner = Strong(0.5).monitor(TriggerContext(sc.system, sc.barriers, sc.issf))
    adm = SampledMonitor(inner, Ts, mon.local)
    for i in range(r.solves):
        xi, ui = r.event_states[i], r.inputs[i]
        adm.reset(r.event_times[i], xi, ui)
        ok_here = adm.not_admissible == 0
        if not ok_here:
            break
        t_end = r.event_times[i + 1] if i + 1 < r.solves else r.t_end
        sel = (r.t >= r.event_times[i]) & (r.t <= t_end)
        if sel.any():
            V = inner.terms(r.x[sel])
            assert V.min() > -1e-9


def test_sampled_trigger_requires_a_rate_bound_and_a_monitored_law():
    from safefilter import ISSfConstants
    from safefilter.triggers import TriggerContext

    sc = _callable_builtin_si()
    no_F = TriggerContext(sc.system, sc.barriers, ISSfConstants(alpha=1.0, iota=1.0, d=0.2))
    with pytest.raises(ConfigError, match="bound on how fast"):
        Naive(0.5, sample_period=0.01).monitor(no_F)
    with pytest.raises(ConfigError, match="sample_period"):
        SelfTriggered(0.5, lipschitz=1.0, sample_period=0.01)
    with pytest.raises(ConfigError, match="positive"):
        Strong(0.5, sample_period=-1.0)


def test_runtime_and_simulator_agree_on_a_sampled_trigger():
    """Called exactly at the samples, the runtime fires at the simulator's event times."""
    sc = _si(1)
    Ts = 2.0**-7
    trig = Direct(0.5, sample_period=Ts)
    r = simulate(sc.system, sc.controller, trig, sc.x0, 2.0, barriers=sc.barriers, issf=sc.issf)
    etc = EventTriggeredController(sc.controller, trig, barriers=sc.barriers, issf=sc.issf)
    ts = np.arange(0.0, 2.0, Ts)
    ends = np.append(r.event_times, 2.0)
    from scipy.integrate import solve_ivp

    for i in range(r.solves):
        for t in ts[(ts >= ends[i] - 1e-12) & (ts < ends[i + 1] - 1e-12)]:
            if t > ends[i]:
                sol = solve_ivp(
                    lambda _s, y: sc.system.f(y) + sc.system.g(y) @ r.inputs[i],
                    (ends[i], t),
                    r.event_states[i],
                    rtol=1e-12,
                    atol=1e-14,
                )
                x = sol.y[:, -1]
            else:
                x = r.event_states[i]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                etc.step(float(t), x)
    np.testing.assert_allclose(
        etc.event_times, r.event_times[r.event_times < 2.0 - 1e-12], atol=1e-9
    )


def test_any_of_with_a_sampled_member_checks_only_the_due_member():
    sc = _si(1)
    trig = AnyOf([Strong(0.5, sample_period=0.01), Periodic(0.25)])
    r = simulate(sc.system, sc.controller, trig, sc.x0, 3.0, barriers=sc.barriers, issf=sc.issf)
    assert r.status == "completed"
    assert np.diff(r.event_times).max() <= 0.25 + 1e-9
    assert r.sampled_data is not None
    assert math.isfinite(r.h_min) and r.safe is True


def test_sample_period_from_yaml(tmp_path):
    from safefilter.experiment.config import load_config
    from safefilter.experiment.runner import run_experiment

    f = tmp_path / "si.yaml"
    f.write_text(
        "name: si-sampled\n"
        "system: {type: single_integrator}\n"
        "triggers:\n"
        "  - {type: strong, sigma: 0.5, sample_period: 0.002}\n"
        "  - {type: direct, sigma: 0.5, sample_period: 0.05, label: direct sampled}\n"
        "simulation: {t_final: 3.0}\n"
    )
    data = run_experiment(load_config(f), write=False)
    runs = {r["label"]: r for r in data["runs"]}
    s = runs["strong"]
    assert s["trigger"]["sample_period"] == 0.002
    assert s["sampled_data"]["sample_period"] == 0.002
    assert s["sampled_data"]["admissible"] is True and s["miet_guaranteed"] is True
    d = runs["direct sampled"]
    assert d["sampled_data"]["admissible"] is False and d["miet_guaranteed"] is False
    # a bad value is one error line under the key
    f.write_text(f.read_text().replace("sample_period: 0.002", "sample_period: -1"))
    with pytest.raises(ConfigError, match=r"triggers\[0\]\.sample_period"):
        load_config(f)

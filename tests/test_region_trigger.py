"""Region-based event triggering (safefilter.region.Region): tightening, exit times, audit."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import safefilter as sf
from safefilter.errors import ConfigError
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import load_config
from safefilter.region import Region, TransformedFilter
from safefilter.runtime import EventTriggeredController
from safefilter.triggers import AnyOf, TriggerContext, make_trigger


def _si():
    sc = sf.builtin_scenario("single_integrator")
    k = sf.CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)
    return sc, k


def _phi(bar, alpha, system, x, u):
    """``Lfh(x) + Lgh(x) u + alpha(h(x))``."""
    dh = bar.gradient(x)
    return float(dh @ (system.f(x) + system.g(x) @ u)) + float(alpha(bar(x)))


def test_with_margin_copies_the_filter():
    sc, k = _si()
    k2 = k.with_margin(0.7)
    assert k2.margin == 0.7 and k.margin == 0.2
    assert k2.backend is not k.backend and k2.barriers is k.barriers
    x = np.array([1.0, 0.0])
    G, h = k.constraints(x)
    G2, h2 = k2.constraints(x)
    np.testing.assert_allclose(G2, G)
    np.testing.assert_allclose(h2, h - 0.5)


def test_tightened_constraint_holds_on_the_whole_ball():
    """The proof of safefilter.region, checked on states where the constraint is active."""
    sc, k = _si()
    r = 0.05
    ctx = TriggerContext(sc.system, sc.barriers, sc.issf)
    kt = Region(r).wrap_controller(k, ctx)
    assert isinstance(kt, TransformedFilter) and kt is not k
    consts = sc.issf.per_barrier(len(sc.barriers))
    np.testing.assert_allclose(kt.tightening, [float(c[1](r)) for c in consts])
    rng = np.random.default_rng(0)
    # states near the first obstacle (centre (2, 0.3), radius 0.8), where its row is active
    ang = rng.uniform(np.pi / 2, 3 * np.pi / 2, 60)
    rad = rng.uniform(0.85, 1.2, 60)
    active = 0
    for a, rr in zip(ang, rad):
        xi = np.array([2.0, 0.3]) + rr * np.array([np.cos(a), np.sin(a)])
        res = kt.solve(xi)
        assert res.status == "solved"
        u = res.u
        for bar, (alpha, iota, d) in zip(sc.barriers, consts):
            at_xi = _phi(bar, alpha, sc.system, xi, u)
            assert at_xi >= d + float(iota(r)) - 1e-7
            active += at_xi <= d + float(iota(r)) + 1e-6
            # every point of the ball (boundary and inside)
            th = rng.uniform(0, 2 * np.pi, 200)
            s = r * np.sqrt(rng.uniform(0, 1, 200))
            for x in xi + np.column_stack([s * np.cos(th), s * np.sin(th)]):
                assert _phi(bar, alpha, sc.system, x, u) >= d - 1e-9
    assert active > 10  # the tightened row was binding at many of these states


def test_untightened_filter_violates_on_the_ball():
    """The reference of the test above: without the tightening the condition fails on the ball."""
    sc, k = _si()
    consts = sc.issf.per_barrier(len(sc.barriers))
    xi = np.array([2.0 - 0.85, 0.3])
    u = k.solve(xi).u
    bar, (alpha, _iota, d) = sc.barriers[0], consts[0]
    assert _phi(bar, alpha, sc.system, xi, u) == pytest.approx(d, abs=1e-7)
    worst = min(
        _phi(bar, alpha, sc.system, xi + 0.05 * np.array([math.cos(t), math.sin(t)]), u)
        for t in np.linspace(0, 2 * np.pi, 64)
    )
    assert worst < d - 1e-3


def _straight_line(u_nom, r, t_final=2.0):
    """x' = u in R^2, a far disk (never active): the input is the constant nominal."""
    system = sf.ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2)
    c = np.array([50.0, 50.0])
    bar = sf.Barrier(lambda x: (x - c) @ (x - c) - 1.0, lambda x: 2 * (x - c), 2, name="far")
    k = sf.CBFQPFilter(system, bar, nominal=lambda x: np.asarray(u_nom, float), margin=0.0)
    speed = float(np.linalg.norm(u_nom))
    # |grad(2 (x - c).u + (|x - c|^2 - 1))| <= 2 |u| + 2 |x - c| <= 2 speed + 2 * 80 here
    issf = sf.ISSfConstants(iota=sf.Linear(2 * speed + 160.0), d=0.0, F=speed)
    return sf.simulate(system, k, Region(r), x0=[0.0, 0.0], t_final=t_final, issf=issf)


@pytest.mark.parametrize("u_nom, r", [([1.0, 0.5], 0.1), ([-0.3, 0.2], 0.02)])
def test_exit_times_match_the_closed_form(u_nom, r):
    run = _straight_line(u_nom, r)
    assert run.status == "completed"
    exit_time = r / float(np.linalg.norm(u_nom))  # |x_i + t u - x_i| = r
    d = run.interevent_times
    assert d.size >= 9
    np.testing.assert_allclose(d, exit_time, rtol=1e-9)
    np.testing.assert_allclose(run.event_times, exit_time * np.arange(run.solves), rtol=1e-9)
    assert run.miet_bound == pytest.approx(exit_time)  # F = |u| exactly here
    assert run.assumptions["held"] is True
    assert "ball" in run.assumptions["checked"]
    assert run.assumptions["observed"]["ball_e_max"] <= r * (1 + 1e-6)


def test_single_integrator_safe_with_fewer_solves_than_periodic_at_the_bound():
    sc, k = _si()
    r = 0.05
    kw = dict(barriers=sc.barriers, issf=sc.issf, region=sc.extra["in_region"])
    run = sf.simulate(sc.system, k, Region(r), sc.x0, sc.t_final, **kw)
    F = sc.issf.F
    assert run.status == "completed" and run.safe is True
    assert run.h_min >= 0
    assert run.miet_bound == pytest.approx(r / F)
    assert run.interevent_times.min() >= r / F * (1 - 1e-9)
    a = run.assumptions
    assert a["held"] is True and a["first_violation"] is None
    assert {"speed", "issf", "ball", "inputs"} <= set(a["checked"])
    per = sf.simulate(sc.system, k, sf.Periodic(r / F), sc.x0, sc.t_final, **kw)
    assert per.safe is True
    assert run.solves < 0.7 * per.solves  # 146 against 283
    assert run.x[-1] == pytest.approx([6.0, 0.0], abs=0.05)  # the goal is still reached


def test_audit_flags_a_false_speed_bound_and_a_false_iota():
    sc, k = _si()
    slow = sf.ISSfConstants(alpha=sc.issf.alpha, iota=sc.issf.iota, d=0.2, F=1.0)
    run = sf.simulate(sc.system, k, Region(0.05), sc.x0, sc.t_final, issf=slow)
    assert run.assumptions["held"] is False
    assert "> F" in run.assumptions["first_violation"]["what"]
    weak = sf.ISSfConstants(alpha=sc.issf.alpha, iota=sf.Linear(0.5), d=0.2, F=sc.issf.F)
    run = sf.simulate(sc.system, k, Region(0.05), sc.x0, sc.t_final, issf=weak)
    assert run.assumptions["held"] is False
    assert "ISSf inequality" in run.assumptions["first_violation"]["what"]


def test_runtime_uses_the_tightened_filter():
    sc, k = _si()
    r = 0.05
    etc = EventTriggeredController(k, Region(r), issf=sc.issf)
    assert isinstance(etc.controller, TransformedFilter)
    assert etc.miet_bound == pytest.approx(r / sc.issf.F)
    x, dt = sc.x0.astype(float).copy(), 1e-3
    x_i = None
    for i in range(3000):
        u = etc.step(i * dt, x)
        if etc.event_times[-1] == i * dt:
            if x_i is not None:  # an event: the state had left the ball
                assert np.linalg.norm(x - x_i) >= r
            x_i = x.copy()
            assert np.allclose(u, etc.controller.solve(x).u)
        else:
            assert np.linalg.norm(x - x_i) < r
        x = x + dt * u
    assert 30 < etc.solves < 3000 * dt * sc.issf.F / r + 2


def test_validation_and_yaml():
    with pytest.raises(ConfigError, match="radius"):
        Region(0.0)
    with pytest.raises(ConfigError, match="radius"):
        make_trigger({"type": "region", "radius": -1})
    trig = make_trigger({"type": "region", "radius": 0.1, "label": "r"})
    assert isinstance(trig, Region) and trig.params() == {
        "label": "r",
        "type": "region",
        "radius": 0.1,
    }
    # a plain callable controller cannot be tightened
    sc, _k = _si()
    with pytest.raises(ConfigError, match="CBFQPFilter"):
        sf.simulate(sc.system, sc.nominal, Region(0.1), sc.x0, 1.0, barriers=sc.barriers)
    # any_of applies the member's transform
    ctx = TriggerContext(sc.system, sc.barriers, sc.issf)
    kt = AnyOf([Region(0.05), sf.Periodic(1.0)]).wrap_controller(_k, ctx)
    assert isinstance(kt, TransformedFilter)
    # two balls: the tightenings add up, so the condition holds on both
    kt2 = AnyOf([Region(0.05), Region(0.02)]).wrap_controller(_k, ctx)
    gains = np.array([c[1].gain for c in sc.issf.per_barrier(len(sc.barriers))])
    np.testing.assert_allclose(kt2.tightening, 0.07 * gains)
    assert _k.margin == 0.2 and not isinstance(_k, TransformedFilter)  # the original is intact


def test_shipped_config_builds_and_rejects_a_bad_radius(tmp_path):
    cfg = load_config(Path(__file__).parent.parent / "configs" / "single_integrator_region.yaml")
    built = build_experiment(cfg)
    regions = [t for t in built.triggers if isinstance(t, Region)]
    assert [t.radius for t in regions] == [0.02, 0.05, 0.1]
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "name: bad\nsystem: {type: single_integrator}\ntriggers:\n  - {type: region, radius: 0}\n"
    )
    with pytest.raises(ConfigError) as err:
        build_experiment(load_config(bad))
    assert "triggers[0].radius" in str(err.value)


def test_audit_flags_a_state_outside_the_ball():
    """The ``ball`` hypothesis, on a synthetic record whose second point left the ball."""
    from safefilter.simulate.audit import Audit

    sc, k = _si()
    ctx = TriggerContext(sc.system, sc.barriers, sc.issf, controller=k)
    mon = Region(0.05).monitor(ctx)
    ev_t, ev_x = np.array([0.0]), np.array([[0.0, 0.0]])
    ev_u = np.array([[0.6, 0.0]])
    for far, held in ((0.04, True), (0.06, False)):
        audit = Audit(mon, sc.system)
        T = np.array([0.0, far / 0.6])
        X = np.array([[0.0, 0.0], [far, 0.0]])
        audit.check_run(T, X, ev_t, ev_x, ev_u, ["solved"])
        res = audit.result()
        assert res["held"] is held
        assert res["observed"]["ball_e_max"] == pytest.approx(far)
        if not held:
            assert "radius" in res["first_violation"]["what"]

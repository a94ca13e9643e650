"""The paper, reproduced: event times against the closed-form flow, Lemma 1, Theorem 1, Corollary 1.

The counterexample's held flow has a closed form (proof of Lemma 1):
``x(t) = exp(h(x_i) dt / 2) R(dt) x_i`` with ``R`` the rotation by ``-dt``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from safefilter.barriers import Barrier
from safefilter.class_k import Linear
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import load_config
from safefilter.filter import CBFQPFilter
from safefilter.issf import ISSfConstants
from safefilter.simulate import simulate
from safefilter.systems import ControlAffineSystem
from safefilter.triggers import Naive, Strong, Superset

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper_counterexample.yaml"


def flow(xi: np.ndarray, dt: float) -> np.ndarray:
    """Closed-form held flow of the counterexample under k = h(x_i)/2."""
    hi = 1.0 - xi @ xi
    c, s = math.cos(dt), math.sin(dt)
    return math.exp(hi * dt / 2.0) * np.array([c * xi[0] + s * xi[1], -s * xi[0] + c * xi[1]])


def closed_form_naive_events(x0: np.ndarray, count: int, sigma=0.5, L=16.0) -> np.ndarray:
    """Event times of the naive trigger ``L |e| = sigma |h|`` from the closed-form flow."""
    t, x, times = 0.0, x0.copy(), [0.0]
    for _ in range(count):
        xi = x.copy()

        def gfun(dt: float) -> float:
            y = flow(xi, dt)
            return sigma * abs(1.0 - y @ y) - L * float(np.linalg.norm(xi - y))

        # the first crossing: scan on a fine grid, then Brent on the bracket
        grid = np.linspace(0.0, 0.1, 4001)[1:]
        vals = np.array([gfun(d) for d in grid])
        j = int(np.argmax(vals <= 0))
        assert vals[j] <= 0, "no event within 0.1 s"
        lo = grid[j - 1] if j > 0 else 1e-15
        dt = brentq(gfun, lo, grid[j], xtol=1e-16, rtol=8.9e-16)
        t += dt
        x = flow(xi, dt)
        times.append(t)
    return np.array(times)


@pytest.fixture(scope="module")
def paper():
    built = build_experiment(load_config(PAPER))
    runs = {}
    for trig in built.triggers:
        runs[trig.label] = simulate(
            built.system,
            built.controller,
            trig,
            built.x0,
            built.t_final,
            barriers=built.barriers,
            issf=built.issf,
            **built.sim_options,
        )
    return built, runs


def test_paper_config_parameters(paper):
    built, _ = paper
    assert built.t_final == pytest.approx(6.769)
    np.testing.assert_array_equal(built.x0, [0.5, 0.0])
    assert built.issf.iota == Linear(16.0)
    labels = [t.label for t in built.triggers]
    assert "naive" in labels and "superset" in labels


def test_naive_event_times_match_closed_form(paper):
    """(a) the first 200 naive event times agree with the closed-form flow to 1e-8 relative."""
    _, runs = paper
    ref = closed_form_naive_events(np.array([0.5, 0.0]), 200)
    sim = runs["naive"].event_times[:201]
    rel = np.abs(sim[1:] - ref[1:]) / ref[1:]
    assert rel.max() < 1e-8, rel.max()
    # the trajectory itself follows the flow: states at events
    x = np.array([0.5, 0.0])
    for i in range(1, 50):
        x = flow(x, ref[i] - ref[i - 1])
    np.testing.assert_allclose(runs["naive"].event_states[49], x, rtol=1e-7)


def test_naive_interevent_times_fall_toward_zero(paper):
    """(b) Lemma 1: the naive trigger's interevent times shrink as h -> 0 (no MIET)."""
    _, runs = paper
    r = runs["naive"]
    assert r.status == "completed"
    d = r.interevent_times
    # the paper's Fig. 1: ~1e-4 s at t = 6.769
    assert d[-100:].max() < 2e-4
    assert d[:10].min() > 1e-2
    # decreasing trend over windows of the run
    windows = np.array_split(d, 10)
    means = [w.mean() for w in windows]
    assert all(a > b for a, b in zip(means, means[1:]))
    # and h decreases toward 0 at the events, staying >= 0
    h_events = 1 - np.sum(r.event_states**2, axis=1)
    assert h_events[-1] < 0.01 and h_events.min() >= 0
    assert r.safe


def test_naive_pile_up_ends_as_max_events():
    """Run long enough, the naive trigger's pile-up spends the event budget."""
    built = build_experiment(load_config(PAPER))
    trig = next(t for t in built.triggers if t.label == "naive")
    with pytest.warns(Warning, match="smallest interevent time"):
        r = simulate(
            built.system,
            built.controller,
            trig,
            built.x0,
            20.0,
            barriers=built.barriers,
            issf=built.issf,
            max_events=12000,
        )
    assert r.status == "max_events"
    assert r.solves == 12000
    assert r.t_end < 20.0


def test_superset_respects_miet_and_safety(paper):
    """(c) Corollary 1: every superset interevent time >= tau = sigma d_b / (L_iota F), h >= 0."""
    _, runs = paper
    r = runs["superset"]
    assert r.status == "completed"
    tau = 0.5 * 0.5 / (16.0 * 3.61)
    assert r.miet_bound == pytest.approx(tau, rel=1e-12)
    assert r.interevent_times.min() >= tau
    assert r.h_min >= 0.0  # C itself stays safe here; C_b is what is guaranteed
    assert r.h_min >= -0.5
    # the plateau: interevent times level off well above the bound
    assert np.median(r.interevent_times[-50:]) > 2 * tau
    assert r.solves < runs["naive"].solves / 10


def test_periodic_at_miet_runs_exactly_on_schedule(paper):
    built, runs = paper
    r = runs["periodic-miet"]
    tau = runs["superset"].miet_bound
    np.testing.assert_allclose(np.diff(r.event_times), tau, rtol=1e-9)
    assert r.solves == math.floor(built.t_final / tau * (1 + 1e-12)) + 1 or r.solves == math.ceil(
        built.t_final / tau
    )
    assert r.safe


# ------------------------------------------------------------------ (d) strong trigger on a CBF-QP


def single_integrator_disk(umax: float = 2.0, margin: float = 0.2, a: float = 1.0):
    """x' = u in R^2, disk obstacle of radius 1 at the origin, goal (3, 0), box |u_i| <= umax.

    On the region R = {|x| <= rho} the closed loop satisfies the strong ISSf inequality with
    iota(s) = L s, L = 2 |u|max + a (2 rho + emax), from
    dh(x) u_i = 2 x.u_i = 2 x_i.u_i - 2 e.u_i >= -a h(x_i) + d - 2 |e| |u_i| and
    h(x_i) - h(x) = 2 x.e + |e|^2 <= (2 rho + emax) |e|; and F = |u|max.
    """
    system = ControlAffineSystem(
        lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2, u_min=[-umax, -umax], u_max=[umax, umax]
    )
    barrier = Barrier(lambda x: float(x @ x) - 1.0, lambda x: 2.0 * x, 2, name="disk")
    goal = np.array([3.0, 0.0])
    k = CBFQPFilter(
        system, barrier, nominal=lambda x: system.clip(goal - x), alpha=Linear(a), margin=margin
    )
    rho, emax = 4.0, 1.0
    unorm = umax * math.sqrt(2.0)
    L = 2 * unorm + a * (2 * rho + emax)
    issf = ISSfConstants(alpha=Linear(a), iota=Linear(L), d=margin, F=unorm)
    return system, barrier, k, issf, rho


@pytest.mark.parametrize("solver", ["auto", "closed_form", "daqp", "osqp"])
def test_strong_trigger_on_cbf_qp_keeps_h_and_miet(solver):
    """(d) Theorem 1 on a CBF-QP with margin d > 0: h >= 0 and every interevent time >= tau."""
    system, barrier, k, issf, rho = single_integrator_disk()
    k = CBFQPFilter(system, barrier, k.nominal, alpha=Linear(1.0), margin=0.2, solver=solver)
    trig = Strong(0.5, beta=Linear(1.0))
    r = simulate(system, k, trig, [-3.0, 0.05], 20.0, barriers=barrier, issf=issf)
    assert r.status == "completed"
    tau = 0.5 * 0.2 / (issf.iota.gain * issf.F)
    assert r.miet_bound == pytest.approx(tau)
    assert r.interevent_times.min() >= tau
    assert r.h_min >= 0.0
    assert np.max(np.linalg.norm(r.x, axis=1)) <= rho  # the constants' region held
    assert np.linalg.norm(r.x[-1] - [3.0, 0.0]) < 0.05  # it went around and reached the goal
    assert all(s == "solved" for s in r.qp_status)


def test_strong_trigger_needs_margin():
    system, barrier, k, issf, _ = single_integrator_disk()
    issf0 = ISSfConstants(alpha=Linear(1.0), iota=issf.iota, d=0.0, F=issf.F)
    with pytest.raises(ValueError, match="d > 0"):
        simulate(system, k, Strong(0.5), [-3.0, 0.05], 1.0, barriers=barrier, issf=issf0)


def test_superset_miet_grows_with_b():
    """The trade-off after Corollary 1: larger b, larger MIET bound."""
    built = build_experiment(load_config(PAPER))
    ctx = built.context
    bounds = [Superset(0.5, b).miet(ctx) for b in (0.1, 0.3, 0.5, 1.0)]
    assert all(x < y for x, y in zip(bounds, bounds[1:]))
    assert bounds[2] == pytest.approx(0.5 * 0.5 / (16 * 3.61))


def test_naive_needs_sigma_below_one():
    with pytest.raises(ValueError, match="sigma"):
        Naive(1.0)
    with pytest.raises(ValueError, match="sigma"):
        Strong(0.0)

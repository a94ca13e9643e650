"""The simulator's fast path and the QP hot path give the plain path's answers.

Correctness checks only (no timing): same statuses, event times to 1e-8 relative (in
practice ~1e-13), inputs and records; the paper's closed-form flow; MIET and h >= 0;
every QP backend agreeing with DAQP to 1e-6 on a recorded stream of CBF-QPs.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.optimize import brentq

from safefilter.bench import (
    Scenario,
    _CheckedFilter,
    paper_naive,
    record_qp_stream,
    single_integrator,
    solve_ivp_baseline,
)
from safefilter.errors import ConfigError, ExpressionError
from safefilter.expressions import MatrixExpression, ScalarExpression, VectorExpression
from safefilter.qp import QPProblem, closed_form_applies, get_solver
from safefilter.simulate import simulate
from safefilter.simulate.monitor import XTOL as _XTOL
from safefilter.simulate.monitor import brent as _brent
from safefilter.simulate.result import _Trajectory
from safefilter.systems import ControlAffineSystem
from safefilter.triggers import AnyOf, Direct, Periodic, Strong, Superset


def _flow(xi: np.ndarray, dt: float) -> np.ndarray:
    hi = 1.0 - xi @ xi
    c, s = math.cos(dt), math.sin(dt)
    return math.exp(hi * dt / 2.0) * np.array([c * xi[0] + s * xi[1], -s * xi[0] + c * xi[1]])


def _closed_form_naive(count: int, sigma=0.5, L=16.0) -> np.ndarray:
    t, x, times = 0.0, np.array([0.5, 0.0]), [0.0]
    for _ in range(count):
        xi = x.copy()

        def gfun(dt: float, xi=xi) -> float:
            y = _flow(xi, dt)
            return sigma * abs(1.0 - y @ y) - L * float(np.linalg.norm(xi - y))

        grid = np.linspace(0.0, 0.1, 2001)[1:]
        vals = np.array([gfun(d) for d in grid])
        j = int(np.argmax(vals <= 0))
        dt = brentq(gfun, grid[j - 1] if j else 1e-15, grid[j], xtol=1e-16, rtol=8.9e-16)
        t += dt
        x = _flow(xi, dt)
        times.append(t)
    return np.array(times)


def _assert_same(fast, plain, rtol=1e-8):
    assert fast.path == "fast" and plain.path == "plain"
    assert fast.status == plain.status
    assert fast.solves == plain.solves
    assert fast.qp_status == plain.qp_status
    rel = np.abs(fast.event_times[1:] - plain.event_times[1:]) / plain.event_times[1:]
    assert rel.max(initial=0.0) < rtol
    np.testing.assert_allclose(fast.inputs, plain.inputs, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.event_states, plain.event_states, rtol=1e-9, atol=1e-12)
    assert abs(fast.nsteps - plain.nsteps) <= 2
    assert fast.t.size == pytest.approx(plain.t.size, rel=0.01)
    assert fast.h_min == pytest.approx(plain.h_min, rel=1e-8, abs=1e-12)
    assert fast.miet_bound == plain.miet_bound


@pytest.fixture(scope="module")
def paper():
    return paper_naive(t_final=1.5)


def test_fast_path_paper_naive_matches_plain_and_closed_form(paper):
    fast, plain = paper.run(fast=True), paper.run(fast=False)
    _assert_same(fast, plain)
    ref = _closed_form_naive(40)
    rel = np.abs(fast.event_times[1:41] - ref[1:]) / ref[1:]
    assert rel.max() < 1e-8
    assert fast.safe


def test_fast_path_superset_and_periodic_on_paper(paper):
    for trig in (Superset(0.5, 0.5), Periodic(0.013), AnyOf([Superset(0.5, 0.5), Periodic(0.02)])):
        sc = Scenario(
            "p", paper.system, paper.controller, trig, paper.barriers, paper.issf, paper.x0, 2.0
        )
        fast, plain = sc.run(fast=True), sc.run(fast=False)
        _assert_same(fast, plain)
        if isinstance(trig, Superset):
            assert fast.interevent_times.min() >= fast.miet_bound
    sc = Scenario(
        "p",
        paper.system,
        paper.controller,
        Periodic(0.013),
        paper.barriers,
        paper.issf,
        paper.x0,
        2.0,
    )
    np.testing.assert_allclose(np.diff(sc.run(fast=True).event_times), 0.013, rtol=1e-9)


def test_fast_path_cbf_qp_with_box_matches_plain_and_solve_ivp():
    sc = single_integrator(2, 1, t_final=8.0)
    fast, plain = sc.run(fast=True), sc.run(fast=False)
    _assert_same(fast, plain)
    assert fast.h_min >= 0.0
    assert fast.interevent_times.min() >= fast.miet_bound
    assert all(s == "solved" for s in fast.qp_status)
    base_t, base_u = solve_ivp_baseline(sc)
    assert base_t.size == fast.solves
    rel = np.abs(fast.event_times[1:] - base_t[1:]) / base_t[1:]
    assert rel.max() < 1e-8
    np.testing.assert_allclose(fast.inputs, base_u, atol=1e-6)


def test_fast_path_three_barriers_direct_and_max_interval():
    sc = single_integrator(2, 3, t_final=3.0)
    for trig in (Strong(0.5), Direct(0.5, lipschitz=20.0), Strong(0.5, max_interval=0.05)):
        sc.trigger = trig
        _assert_same(sc.run(fast=True), sc.run(fast=False))


def test_plain_path_for_callables_and_fast_true_refuses():
    system = ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2)
    r = simulate(system, lambda x: -x, Periodic(0.1), [1.0, 0.0], 1.0)
    assert r.path == "plain" and r.status == "completed"
    with pytest.raises(ConfigError, match="fast=True"):
        simulate(system, lambda x: -x, Periodic(0.1), [1.0, 0.0], 1.0, fast=True)


def test_math_error_in_generated_code_reruns_plain_path():
    names = ["x1"]
    system = ControlAffineSystem(
        VectorExpression(["-sqrt(x1)"], names),
        MatrixExpression([["0"]], names),
        1,
        1,
        test_state=np.array([1.0]),
    )
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = simulate(system, lambda x: np.zeros(1), Periodic(0.5), [1.0], 3.0)
        p = simulate(system, lambda x: np.zeros(1), Periodic(0.5), [1.0], 3.0, fast=False)
    assert r.path == "plain"
    assert r.status == p.status
    np.testing.assert_array_equal(r.event_times, p.event_times)


def test_trajectory_buffer_stays_bounded_and_ordered():
    buf = _Trajectory(3, 1024)
    for i in range(20000):
        buf.append((float(i), 2.0 * i, -1.0 * i), force=i % 97 == 0)
    rows = buf.array()
    assert rows.shape[0] <= 1024 + 1
    assert np.all(np.diff(rows[:, 0]) > 0)
    np.testing.assert_array_equal(rows[:, 1], 2.0 * rows[:, 0])
    assert buf.last_time() == rows[-1, 0]


@pytest.mark.parametrize("lo,hi", [(0.0, 0.5), (0.5, 1.0)])
def test_brent_port_matches_scipy(lo, hi):
    for c in (0.11, 0.37, 0.49, 0.5, 0.77):

        def f(t, c=c):
            return math.cos(3 * t) - math.cos(3 * c) + 0.1 * (c - t)

        if not f(lo) * f(hi) < 0:
            continue
        ours = _brent(f, lo, hi, f(lo), f(hi))
        ref = brentq(f, lo, hi, xtol=_XTOL, rtol=8.9e-16, maxiter=200)
        assert ours == pytest.approx(ref, abs=2e-15)


def test_python_lines_refuses_non_sympy():
    from safefilter.expressions import python_lines

    e = ScalarExpression("x1**2 + sin(x2)", ["x1", "x2"])
    lines = python_lines([e.expr], e.symbols, ["a", "b"], ["out"])
    scope = {"sin": math.sin, "a": 0.3, "b": -1.2}
    exec("\n".join(lines), scope)
    assert scope["out"] == pytest.approx(e(np.array([0.3, -1.2])), rel=1e-15)
    with pytest.raises(ExpressionError):
        python_lines(["__import__('os')"], e.symbols[:1], ["a"], ["out"])


# ------------------------------------------------------------------ QP hot path


@pytest.fixture(scope="module")
def streams():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {
            (m, nb): record_qp_stream(m, nb, limit=40)
            for m, nb in ((1, 1), (2, 1), (2, 3), (10, 3))
        }


def test_every_backend_agrees_on_recorded_streams(streams):
    for (m, nb), probs in streams.items():
        ref = [get_solver("daqp").solve(p).x for p in probs]
        names = ["auto", "osqp", "quadprog", "cvxpy", "qpsolvers:osqp"]
        if all(closed_form_applies(p) for p in probs):
            names.append("closed_form")
        for name in names:
            be = get_solver(name)
            sub = probs if name not in ("cvxpy", "qpsolvers:osqp") else probs[::8]
            for p, x in zip(sub, ref if sub is probs else ref[::8], strict=False):
                sol = be.solve(p)
                assert sol.found, (name, m, nb, sol.message)
                assert np.max(np.abs(sol.x - x)) < 1e-6, (name, m, nb)
        assert (
            any(
                p.G is not None and np.max(p.G @ x - p.h) > -1e-9
                for p, x in zip(probs, ref, strict=False)
            )
            or m == 1
        )


def test_trusted_problem_equals_validated(streams):
    for probs in streams.values():
        for p in probs[:5]:
            t = QPProblem.trusted(p.P, p.q, p.G, p.h, p.lb, p.ub)
            assert t.structure == p.structure and t.has_box == p.has_box and t.nrows == p.nrows
            np.testing.assert_array_equal(
                get_solver("auto").solve(t).x, get_solver("auto").solve(p).x
            )


def test_filter_solve_trusted_equals_validating():
    sc = single_integrator(2, 3, t_final=3.0)
    k = sc.controller
    old = _CheckedFilter(k.system, k.barriers, k.nominal, alpha=k.alphas, margin=k.margin)
    for x in sc.run().event_states[:30]:
        np.testing.assert_array_equal(k.solve(x).u, old.solve(x).u)

"""The CBF-QP rows as generated float code (codegen.qp_rows) against the numpy rows.

``CBFQPFilter.constraints`` computes ``G = -Lgh`` and ``h = Lfh + alpha(h) - d`` from
generated code when the system and the barriers are expressions; the numpy loop stays
for the rest and for explaining non-finite values. These tests hold the two to each
other on systems where every part is nonzero (drift, a state-dependent ``g``, several
inputs), with offsets, several class-K kinds and a margin, and check that a copy with
another margin does not keep the old rows.
"""

from __future__ import annotations

import numpy as np
import pytest

from safefilter import ControlAffineSystem
from safefilter.barriers import Barrier
from safefilter.class_k import Asymmetric, Cubic, Linear, OddPower
from safefilter.filter import CBFQPFilter, NominalController
from safefilter.simulate.driver import unchecked_solve

STATES = ["x1", "x2", "x3"]


def _system(box: bool = False, bound: float = 3.0) -> ControlAffineSystem:
    return ControlAffineSystem.from_expressions(
        ["x2", "-sin(x1) + 0.3*x3", "-x3 + x1*x2"],
        [["1", "0"], ["cos(x1)", "x3"], ["0", "1 + x2**2"]],
        STATES,
        ["u1", "u2"],
        u_min=[-bound, -bound] if box else None,
        u_max=[bound, bound] if box else None,
    )


def _barriers() -> list[Barrier]:
    a = Barrier.from_expression("4 - x1**2 - x2**2 - x3**2", STATES, name="ball")
    b = Barrier.from_expression("(x1 - 1.5)**2 + x2**2 - 0.25", STATES, name="disk")
    c = Barrier.from_expression("exp(-x3) + x1", STATES, name="exp").shifted(0.5)
    return [a, b, c]


def _numpy_rows(k: CBFQPFilter, x: np.ndarray):
    saved, k._rows = k._rows, False  # the numpy loop
    try:
        return k.constraints(x)
    finally:
        k._rows = saved


@pytest.mark.parametrize(
    "alpha",
    [
        Linear(1.5),
        Cubic(0.7),
        OddPower(2.0, 1.5),
        Asymmetric(Linear(2.0), Linear(0.5)),
        [Linear(1.0), Cubic(2.0), Linear(0.25)],
    ],
    ids=["linear", "cubic", "power", "asymmetric", "per-barrier"],
)
def test_generated_rows_equal_the_numpy_rows(alpha):
    k = CBFQPFilter(
        _system(),
        _barriers(),
        nominal=lambda x: -x[:2],
        alpha=alpha,
        margin=0.3,
        check_degree=False,
    )
    rng = np.random.default_rng(7)
    for x in rng.uniform(-2.0, 2.0, size=(300, 3)):
        G, h = k.constraints(x)
        assert k._rows not in (None, False)  # the generated code ran
        G2, h2 = _numpy_rows(k, x)
        assert G.shape == G2.shape == (3, 2) and h.shape == h2.shape == (3,)
        np.testing.assert_allclose(G, G2, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(h, h2, rtol=1e-13, atol=1e-13)


def test_with_margin_copy_uses_its_own_margin():
    k = CBFQPFilter(
        _system(), _barriers(), nominal=lambda x: -x[:2], margin=0.3, check_degree=False
    )
    x = np.array([0.2, -0.4, 0.1])
    _, h = k.constraints(x)
    k2 = k.with_margin(0.8)
    _, h2 = k2.constraints(x)
    np.testing.assert_allclose(h - h2, 0.5, rtol=0, atol=1e-14)
    np.testing.assert_allclose(h2, _numpy_rows(k2, x)[1], rtol=0, atol=1e-14)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy's, in the checked path
def test_non_finite_rows_are_named_as_by_the_numpy_rows():
    """sqrt of a negative number: the generated code raises, the checked path names it."""
    bar = Barrier.from_expression("sqrt(x1) - 0.5", STATES, name="root")
    k = CBFQPFilter(_system(), [bar], nominal=lambda x: -x[:2], check_degree=False)
    res = k.solve(np.array([-1.0, 0.0, 0.0]))
    assert res.status == "non_finite"
    assert "root" in res.message
    # an overflow inside the generated code: the same answer as the numpy rows
    bar = Barrier.from_expression("exp(x1) - 1", STATES, name="big")
    k = CBFQPFilter(_system(), [bar], nominal=lambda x: -x[:2], check_degree=False)
    res = k.solve(np.array([800.0, 0.0, 0.0]))
    assert res.status == "non_finite" and "big" in res.message


def test_a_callable_barrier_keeps_the_numpy_rows():
    bar = Barrier(lambda x: 1.0 - x @ x, lambda x: -2.0 * x, 3, name="callable")
    k = CBFQPFilter(_system(), [bar], nominal=lambda x: -x[:2], check_degree=False)
    k.constraints(np.array([0.1, 0.2, 0.3]))
    assert k._rows is False


def test_simulator_solves_where_the_class_solve_is_the_librarys():
    sysm = _system(box=True)
    k = CBFQPFilter(sysm, _barriers(), nominal=lambda x: -x[:2], check_degree=False)
    assert unchecked_solve(k) == k._solve
    nom = NominalController(sysm, lambda x: -x[:2])
    assert unchecked_solve(nom) == nom._solve

    calls = []

    class Logged(CBFQPFilter):
        def solve(self, x, u_prev=None):
            calls.append(x)
            return super().solve(x, u_prev)

    lk = Logged(sysm, _barriers(), nominal=lambda x: -x[:2], check_degree=False)
    solve = unchecked_solve(lk)
    res = solve(np.array([0.1, 0.2, 0.3]), None)
    assert calls and res.ok  # an overridden solve is called as written
    x = np.array([0.3, -0.2, 0.5])
    a, b = k._solve(x, None), k.solve(x)
    assert a.status == b.status and np.array_equal(a.u, b.u)


# ---------------------------------------------------------------- the per-event (lean) path


def _general(k: CBFQPFilter, x: np.ndarray, u_prev: np.ndarray):
    """What the backend answers on problem(x): the path without the per-event one."""
    saved, k._lean = k._lean, False
    try:
        return k._solve(x, u_prev)
    finally:
        k._lean = saved


@pytest.mark.parametrize(
    "solver,nbar,box",
    [
        ("auto", 1, True),
        ("auto", 3, True),
        ("daqp", 1, True),
        ("daqp", 3, False),
        ("closed_form", 1, True),
        ("auto", 3, False),
    ],
)
@pytest.mark.parametrize("policy", ["relax", "hold"])
def test_lean_path_gives_the_backends_answer(solver, nbar, box, policy):
    """Every state, feasible or not: the same status, input (bit for bit) and solver."""
    k = CBFQPFilter(
        _system(box=box, bound=0.5),  # a small box: infeasible states are common
        _barriers()[:nbar],
        nominal=lambda x: np.array([2.0 * x[1], -x[0]]),
        alpha=Linear(0.8),
        margin=1.5,
        solver=solver,
        on_infeasible=policy,
        check_degree=False,
    )
    rng = np.random.default_rng(3 + nbar)
    u_prev = np.array([0.1, -0.1])
    statuses = set()
    for x in rng.uniform(-2.5, 2.5, size=(400, 3)):
        a = k._solve(x, u_prev)
        b = _general(k, x, u_prev)
        assert (a.status, a.solver, a.slack) == (b.status, b.solver, b.slack)
        assert np.array_equal(a.u, b.u), (x, a.u, b.u)
        statuses.add(a.status)
    assert callable(k._lean)  # the lean path applied
    assert "solved" in statuses and statuses & {"relaxed", "held"}  # both branches ran


def test_lean_path_is_not_taken_where_it_does_not_apply():
    bars = _barriers()[:1]
    full = CBFQPFilter(_system(box=True), bars, weight=[[2.0, 0.5], [0.5, 1.0]], check_degree=False)
    x = np.array([0.3, 0.2, 0.1])
    full._solve(x, None)
    assert full._lean is False  # a full weight: the backend's path
    # another backend: the per-event path makes the numbers, the backend solves the QP
    # (warm started: two filters, the same states in the same order)
    osqp = CBFQPFilter(_system(box=True), bars, solver="osqp", check_degree=False)
    ref = CBFQPFilter(_system(box=True), bars, solver="osqp", check_degree=False)
    for xi in np.random.default_rng(5).uniform(-2.0, 2.0, size=(30, 3)):
        a, b = osqp._solve(xi, None), _general(ref, xi, None)
        assert (a.status, a.solver, a.solve_time > 0) == (b.status, b.solver, True)
        assert np.array_equal(a.u, b.u) and np.array_equal(a.u_nominal, b.u_nominal)
    assert callable(osqp._lean)

    class Shifted(CBFQPFilter):
        def constraints(self, x):
            G, h = super().constraints(x)
            return G, h - 1.0

    sub = Shifted(_system(box=True), bars, check_degree=False)
    sub._solve(x, None)
    assert sub._lean is False


def test_copies_make_their_own_per_event_path():
    import copy

    k = CBFQPFilter(
        _system(box=True), _barriers()[:1], nominal=lambda x: -x[:2], check_degree=False
    )
    x = np.array([0.3, 0.2, 0.1])
    a = k.solve(x)
    assert callable(k._lean) and k._rows not in (None, False)
    for c in (copy.copy(k), copy.deepcopy(k), k.with_margin(0.0)):
        assert c._lean is None and c._rows is None  # made again, for the copy's backend
        assert np.array_equal(c.solve(x).u, a.u) and callable(c._lean)
        assert c._lean is not k._lean

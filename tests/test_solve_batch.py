"""CBFQPFilter.solve_batch: the same answers as a loop of solve(), for every kind of state."""

from __future__ import annotations

import numpy as np
import pytest

from safefilter import bench
from safefilter.class_k import Linear
from safefilter.filter import CBFQPFilter


def _loop(k, X):
    U, S = [], []
    from safefilter.errors import InfeasibleError

    for x in X:
        try:
            r = k.solve(x)
        except InfeasibleError:
            U.append(np.full(k.system.ninputs, np.nan))
            S.append("infeasible")
            continue
        U.append(r.u if r.ok else np.full(k.system.ninputs, np.nan))
        S.append(r.status)
    return np.array(U), S


@pytest.mark.parametrize("nbar,box", [(1, False), (1, True), (3, True), (3, False)])
def test_solve_batch_agrees_with_solve(nbar, box):
    sc = bench.single_integrator(2, nbar)
    k = sc.controller
    if not box:
        from safefilter import ControlAffineSystem

        sysnb = ControlAffineSystem(sc.system.f, sc.system.g, 2, 2, state_names=("x1", "x2"))
        k = CBFQPFilter(sysnb, sc.barriers, k.nominal.source, alpha=Linear(1.0), margin=0.2)
    rng = np.random.default_rng(nbar + 10 * box)
    X = rng.uniform(-3.5, 3.5, size=(400, 2))
    res = k.solve_batch(X)
    U, S = _loop(k, X)
    assert res.status == S
    np.testing.assert_allclose(res.u, U, atol=1e-7, equal_nan=True)
    if nbar == 1:
        assert res.path in ("closed_form", "mixed")
    else:
        assert res.path in ("active_set", "mixed")


@pytest.mark.parametrize("m,nbar,weight", [(2, 5, "full"), (3, 3, "diag"), (2, 4, "dup")])
def test_active_set_batch_agrees_with_solve(m, nbar, weight):
    """Several barriers, a box, a non-diagonal weight, a repeated row (degenerate sets)."""
    sc = bench.single_integrator(m, nbar)
    bars = list(sc.barriers) + ([sc.barriers[0]] if weight == "dup" else [])
    W = np.eye(m)
    if weight == "full":
        W = np.array([[2.0, 0.6], [0.6, 1.0]])
    elif weight == "diag":
        W = np.diag(np.arange(1.0, m + 1.0))
    k = CBFQPFilter(
        sc.system, bars, sc.controller.nominal.source, alpha=Linear(1.0), margin=0.2, weight=W
    )
    X = np.random.default_rng(m * 7 + nbar).uniform(-3.5, 3.5, size=(300, m))
    res = k.solve_batch(X)
    U, S = _loop(k, X)
    assert res.path in ("active_set", "mixed")
    assert res.status == S
    np.testing.assert_allclose(res.u, U, atol=1e-7, equal_nan=True)
    assert sum(s == "solved" for s in S) > 100
    # every feasible state was solved by the enumeration itself, not by the fallback
    assert all(S[i] != "solved" for i in res.redone)


def test_solve_batch_handles_non_finite_and_infeasible_states_like_solve():
    from safefilter import Barrier, ControlAffineSystem

    system = ControlAffineSystem(
        lambda x: np.zeros(1), lambda x: np.ones((1, 1)), 1, 1, u_min=[-0.1], u_max=[0.1]
    )
    bar = Barrier(
        lambda x: float(np.sqrt(2.0 - x[0])) - 0.5,
        lambda x: np.array([-0.5 / np.sqrt(2.0 - x[0]) if x[0] < 2 else -1.0]),
        1,
        validate=False,
    )
    k = CBFQPFilter(system, bar, lambda x: np.array([1.0]), margin=0.5, on_infeasible="hold")
    X = np.array([[0.0], [1.7], [3.0], [1.9], [-1.0]])
    with np.errstate(all="ignore"):
        res = k.solve_batch(X)
        U, S = _loop(k, X)
    assert res.status == S
    assert "non_finite" in S and ("held" in S or "infeasible" in S)
    np.testing.assert_allclose(res.u, U, equal_nan=True)


def test_solve_batch_rejects_a_wrong_shape():
    sc = bench.single_integrator(2, 1)
    from safefilter.errors import ArgumentShapeError

    with pytest.raises(ArgumentShapeError):
        sc.controller.solve_batch(np.zeros((3, 5)))

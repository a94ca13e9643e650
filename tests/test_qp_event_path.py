"""The per-event path of ``CBFQPFilter`` against the checked path, field by field.

``CBFQPFilter._solve`` computes an event on Python floats (the generated float code of
the nominal controller and of the rows, ``q`` entry by entry) and solves the QP with the
backend's own algorithm on buffers it keeps (DAQP's C routine through
:class:`safefilter.qp.DaqpFixed`, or the closed form on lists). The checked path builds
the QP with :meth:`CBFQPFilter.problem` and asks the backend. These tests hold the two
to each other bit for bit (``u``, ``u_nominal``, status, solver, slack, message) on
random states, feasible and not, with m = 1, 2 and 10 inputs, 1 to 5 barriers, with and
without a box, and where a user function gives NaN, an infinity or overflows; and
DaqpFixed to ``daqp.solve`` on random QPs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from safefilter import ControlAffineSystem
from safefilter.barriers import Barrier
from safefilter.class_k import Cubic, Linear
from safefilter.errors import ArgumentError, InfeasibleError
from safefilter.filter import CBFQPFilter
from safefilter.qp import _DAQP_C_VERSIONS, DaqpBackend, DaqpFixed, _daqp_version, daqp_c

daqp = pytest.importorskip("daqp")


def _names(n: int) -> list[str]:
    return [f"x{i + 1}" for i in range(n)]


def _expr_system(m: int, box: bool, bound: float = 1.0) -> ControlAffineSystem:
    """n = m + 1 states, a drift, and a ``g`` with state-dependent entries."""
    n = m + 1
    xs = _names(n)
    f = [f"{xs[(i + 1) % n]} - 0.3*sin({xs[i]})" for i in range(n)]
    g = [
        [
            f"1 + 0.2*cos({xs[i]})" if i == j else (f"0.1*{xs[n - 1]}" if i == j + 1 else "0")
            for j in range(m)
        ]
        for i in range(n)
    ]
    return ControlAffineSystem.from_expressions(
        f,
        g,
        xs,
        u_min=[-bound] * m if box else None,
        u_max=[bound * 1.5] * m if box else None,
    )


def _expr_barriers(n: int, nb: int) -> list[Barrier]:
    xs = _names(n)
    out = [Barrier.from_expression("4 - " + " - ".join(f"{x}**2" for x in xs), xs, name="ball")]
    for j in range(1, nb):
        c = 0.8 * math.cos(j)
        out.append(
            Barrier.from_expression(
                f"({xs[0]} - {c:.3f})**2 + ({xs[1 % n]} + 0.2*{j})**2 - 0.3", xs, name=f"disk{j}"
            )
        )
    return out


def _nominal_expr(m: int, n: int):
    from safefilter.expressions import VectorExpression

    xs = _names(n)
    return VectorExpression([f"min(max(2 - 3*{xs[i]}, -3), 3)" for i in range(m)], xs)


def _callable_system(m: int, box: bool, bound: float = 1.0) -> ControlAffineSystem:
    n = m + 1
    M = np.zeros((n, m))
    M[np.arange(m), np.arange(m)] = 1.0

    def g(x):
        G = M.copy()
        G[np.arange(m), np.arange(m)] += 0.2 * np.cos(x[:m])
        return G

    return ControlAffineSystem(
        lambda x: np.roll(x, -1) - 0.3 * np.sin(x),
        g,
        n,
        m,
        u_min=[-bound] * m if box else None,
        u_max=[bound * 1.5] * m if box else None,
    )


def _callable_barriers(n: int, nb: int) -> list[Barrier]:
    out = [Barrier(lambda x: 4.0 - x @ x, lambda x: -2.0 * x, n, name="ball")]
    for j in range(1, nb):
        c = np.zeros(n)
        c[0], c[1 % n] = 0.8 * math.cos(j), -0.2 * j
        out.append(
            Barrier(
                lambda x, c=c: float((x - c) @ (x - c)) - 0.3,
                lambda x, c=c: 2.0 * (x - c),
                n,
                name=f"disk{j}",
            )
        )
    return out


def _filter(kind: str, m: int, nb: int, box: bool, solver: str, policy: str, **kw):
    n = m + 1
    if kind == "expr":
        system, bars, nominal = _expr_system(m, box), _expr_barriers(n, nb), _nominal_expr(m, n)
    else:
        system, bars = _callable_system(m, box), _callable_barriers(n, nb)

        def nominal(x):
            return np.clip(2.0 - 3.0 * x[:m], -3.0, 3.0)

    kw.setdefault("margin", 0.8)  # with the small box: infeasible states are common
    return CBFQPFilter(
        system,
        bars,
        nominal=nominal,
        alpha=kw.pop("alpha", Linear(0.7)),
        solver=solver,
        on_infeasible=policy,
        check_degree=False,
        **kw,
    )


def _checked(k: CBFQPFilter, x: np.ndarray, u_prev) -> object:
    """The checked path: problem(x), then the backend (the path of a subclass)."""
    saved, k._lean = k._lean, False
    try:
        return k._solve(x, u_prev)
    finally:
        k._lean = saved


def _same(a, b) -> None:
    """Field by field, bit for bit (NaN equal to NaN); solve_time only where it is 0."""
    assert (a.status, a.solver, a.slack, a.message) == (b.status, b.solver, b.slack, b.message)
    assert a.u.dtype == b.u.dtype == np.float64 and a.u.shape == b.u.shape
    assert a.u.tobytes() == b.u.tobytes(), (a.u, b.u)
    if b.u_nominal is None:
        assert a.u_nominal is None
    else:
        assert a.u_nominal.tobytes() == b.u_nominal.tobytes()
    assert (a.solve_time == 0.0) == (b.solve_time == 0.0)


def _states(n: int, count: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-2.2, 2.2, size=(count, n))


CASES = [
    # (kind, m, nb, box, solver)
    ("expr", 1, 1, True, "auto"),
    ("expr", 1, 3, True, "auto"),
    ("expr", 2, 1, True, "auto"),  # the closed form on lists
    ("expr", 2, 1, False, "auto"),
    ("expr", 2, 3, True, "auto"),  # DAQP's C routine
    ("expr", 2, 5, False, "daqp"),
    ("expr", 10, 1, True, "auto"),  # m above closed_form_max_vars: DAQP
    ("expr", 10, 3, True, "auto"),
    ("expr", 10, 3, False, "daqp"),
    ("expr", 2, 1, True, "closed_form"),
    ("expr", 2, 3, True, "osqp"),  # fast numbers, the backend's QP
    ("callable", 1, 2, True, "auto"),
    ("callable", 2, 1, True, "auto"),
    ("callable", 2, 3, True, "daqp"),
    ("callable", 10, 3, True, "auto"),
    ("callable", 10, 2, False, "auto"),
]


@pytest.mark.parametrize("policy", ["hold", "relax"])
@pytest.mark.parametrize("kind,m,nb,box,solver", CASES)
def test_event_path_equals_the_checked_path(kind, m, nb, box, solver, policy):
    k = _filter(kind, m, nb, box, solver, policy)
    ref = _filter(kind, m, nb, box, solver, policy)  # (its own backend: OSQP warm starts)
    u_prev = np.linspace(-0.5, 0.5, m)
    statuses = []
    for x in _states(m + 1, 150, seed=10 * m + nb):
        a = k._solve(x, u_prev)
        b = _checked(ref, x, u_prev)
        _same(a, b)
        statuses.append(a.status)
    assert callable(k._lean)  # the per-event path ran
    assert "solved" in statuses
    if box and solver != "osqp":
        assert {"held", "relaxed"} & set(statuses)  # infeasible QPs were met
    # the QP solve of the per-event path: the one the backend would run
    lean = k._lean.lean
    if solver == "osqp" or (solver in ("auto", "closed_form") and nb == 1 and m < 2):
        assert lean is None  # (the backend solves it)
    elif solver in ("auto", "closed_form") and nb == 1 and m <= 6 and box:
        assert lean is not None and lean.__name__ == "lean_cf"
    elif solver == "daqp" or (solver == "auto" and (nb > 1 or m > 6)):
        assert lean is not None and getattr(lean, "__self__", None).__class__ is DaqpFixed


@pytest.mark.parametrize("kind,m,nb,box,solver", [c for c in CASES if c[4] != "osqp"])
def test_public_solve_and_raise_policy(kind, m, nb, box, solver):
    """``solve`` (validated) equals the checked path; ``raise`` raises the same error."""
    k = _filter(kind, m, nb, box, solver, "raise")
    for x in _states(m + 1, 60, seed=3 + m):
        try:
            b = _checked(k, x, None)
        except InfeasibleError as exc:
            with pytest.raises(InfeasibleError) as got:
                k.solve(x)
            assert str(got.value) == str(exc)
            continue
        _same(k.solve(x), b)
        _same(k.solve(x.tolist()), b)  # (a list: validated, then the same path)


def test_solve_still_validates_the_state():
    k = _filter("expr", 2, 3, True, "auto", "hold")
    for bad in (np.array([np.nan, 0.0, 0.0]), np.array([np.inf, 0.0, 0.0]), [0.0, math.nan, 1.0]):
        with pytest.raises(ArgumentError):
            k.solve(bad)
    with pytest.raises(ArgumentError):
        k.solve(np.zeros(4))
    # a sum that overflows with finite entries: validated and solved
    x = np.array([1e308, 1e308, 0.0])
    _same(k.solve(x), _checked(k, x, None))
    # u_prev is validated for hold
    with pytest.raises(ArgumentError):
        k.solve(np.zeros(3), u_prev=np.array([np.nan, 0.0]))


STATES3 = ["x1", "x2", "x3"]


def k_names(k: CBFQPFilter) -> list[str]:
    return [b.name for b in k.barriers]


def _sys3(box: bool = True) -> ControlAffineSystem:
    return ControlAffineSystem.from_expressions(
        ["x2", "-x1", "0.5*x3"],
        [["1", "0"], ["0", "1"], ["0.1", "x1"]],
        STATES3,
        u_min=[-2.0, -2.0] if box else None,
        u_max=[2.0, 2.0] if box else None,
    )


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy's, in the checked path
@pytest.mark.parametrize("solver", ["auto", "daqp"])
@pytest.mark.parametrize(
    "bad",
    [
        # an expression barrier: sqrt of a negative number (ValueError in the float code)
        lambda: Barrier.from_expression("sqrt(x1) - 0.5", STATES3, name="root"),
        # log of a negative number
        lambda: Barrier.from_expression("log(x2 + 1) + 1", STATES3, name="logb"),
        # an overflow (exp(800))
        lambda: Barrier.from_expression("exp(10*x1) - 1", STATES3, name="big"),
        # a callable barrier giving NaN
        lambda: Barrier(
            lambda x: float("nan") if x[0] < 0 else 1.0 - x @ x,
            lambda x: -2.0 * x,
            3,
            name="nanb",
        ),
        # a callable barrier with a NaN gradient
        lambda: Barrier(
            lambda x: 1.0 - x @ x,
            lambda x: np.array([np.nan, 0, 0]) if x[1] < 0 else -2.0 * x,
            3,
            name="nangrad",
        ),
        # an infinite value
        lambda: Barrier(
            lambda x: math.inf if x[2] > 0.5 else 1.0 - x @ x, lambda x: -2.0 * x, 3, name="infb"
        ),
    ],
    ids=["sqrt", "log", "overflow", "nan-h", "nan-grad", "inf-h"],
)
def test_non_finite_user_barrier(bad, solver):
    ok = Barrier.from_expression("9 - x1**2 - x2**2 - x3**2", STATES3, name="ok")
    # one barrier (auto: the closed form), or two, the bad one first or second (DAQP)
    sets = [[bad(), ok], [ok, bad()]] if solver == "daqp" else [[bad()]]
    for bars in sets:
        for policy in ("hold", "relax", "raise"):
            k = CBFQPFilter(
                _sys3(),
                bars,
                nominal=lambda x: -x[:2],
                solver=solver,
                on_infeasible=policy,
                check_degree=False,
            )
            seen = set()
            for x in _states(3, 80, seed=5):
                x = x * np.array([80.0, 1.0, 1.0]) if "big" in k_names(k) else x
                try:
                    b = _checked(k, x, None)
                except InfeasibleError:
                    continue
                a = k._solve(x, None)
                _same(a, b)
                seen.add(a.status)
                if a.status == "non_finite":
                    assert a.message and np.isnan(a.u).all() and a.u_nominal is None
            assert "non_finite" in seen


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_non_finite_nominal_and_q():
    from safefilter.expressions import VectorExpression

    bars = [Barrier.from_expression("9 - x1**2 - x2**2", STATES3, name="ok")]
    cases = [
        VectorExpression(["sqrt(x1)", "x2"], STATES3),  # the float code raises
        VectorExpression(["exp(1000*x1)", "x2"], STATES3),  # overflow
        # an infinity or a NaN from the float code, no exception
        VectorExpression(["exp(300*x1)*exp(300*x2)", "x2"], STATES3),
        VectorExpression(["x1", "exp(300*x1)*exp(300*x2) - exp(300*x1)*exp(300*x3)"], STATES3),
        lambda x: np.array([np.nan if x[0] > 0 else 1.0, 0.0]),  # a callable's NaN
        lambda x: np.array([1e300, 1e300]),  # finite; q overflows with the weight below
    ]
    for nominal in cases:
        for solver in ("auto", "daqp"):
            k = CBFQPFilter(
                _sys3(),
                bars,
                nominal=nominal,
                weight=[1e10, 1.0],
                solver=solver,
                on_infeasible="hold",
                check_degree=False,
            )
            seen = set()
            for x in _states(3, 60, seed=8):
                x = x * 2.0  # (exp(300 x1) exp(300 x2) overflows for x1 + x2 > 2.37)
                a, b = k._solve(x, None), _checked(k, x, None)
                _same(a, b)
                seen.add(a.status)
            assert "non_finite" in seen, nominal


def test_daqp_c_routine_is_used_on_the_known_versions():
    """Where the layouts are known, the checks pass and the C routine is the one used."""
    if _daqp_version(daqp) in _DAQP_C_VERSIONS:
        assert daqp_c() is not None
    fx = DaqpBackend().fixed(np.eye(2), 2, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    assert (fx is None) == (daqp_c() is None)


def _daqp_reference(P, q, G, h, lb, ub, be):
    m, p = P.shape[0], G.shape[0]
    box = lb is not None or ub is not None
    bu = np.concatenate([(np.full(m, np.inf) if ub is None else ub) if box else [], h])
    bl = np.concatenate([(np.full(m, -np.inf) if lb is None else lb) if box else [], [-np.inf] * p])
    o = be.options
    x, _, flag, info = daqp.solve(
        P,
        q,
        G,
        bu,
        bl,
        np.zeros(bu.size, dtype=np.int32),
        primal_tol=o["primal_tol"],
        dual_tol=o["dual_tol"],
        iter_limit=o["iter_limit"],
        time_limit=o["time_limit"],
    )
    return np.asarray(x), flag, info["iterations"]


def test_daqp_fixed_equals_daqp_solve():
    """Random QPs, m 1..10, p 1..8, boxes with infinite entries, infeasible ones: the same
    exit flag, iteration count and x, bit for bit."""
    if daqp_c() is None:
        pytest.skip("daqp's C routine is not usable with this daqp (daqp.solve is used)")
    rng = np.random.default_rng(2024)
    be = DaqpBackend()
    flags = set()
    for trial in range(600):
        m = int(rng.choice([1, 2, 3, 5, 10]))
        p = int(rng.integers(1, 9))
        kind = trial % 3
        lb = ub = None
        if kind == 1:
            lb, ub = -rng.uniform(0.1, 2.0, m), rng.uniform(0.1, 2.0, m)
            lb[rng.random(m) < 0.2] = -np.inf
        elif kind == 2:
            ub = rng.uniform(-0.5, 2.0, m)
        P = np.diag(rng.uniform(0.2, 3.0, m))
        if trial % 5 == 0:
            R = rng.normal(size=(m, m))
            P = R @ R.T + np.eye(m)
        fx = be.fixed(P, p, lb, ub)
        for _ in range(3):  # the same buffers, new numbers
            q = rng.normal(size=m) * 2.0
            G = rng.normal(size=(p, m))
            G[rng.random((p, m)) < 0.2] = 0.0
            h = rng.normal(size=p) * rng.choice([0.05, 1.0, 3.0])
            x, flag, iters = _daqp_reference(P, q, G, h, lb, ub, be)
            got = fx.run(q.tolist(), G.ravel().tolist(), h.tolist())
            assert fx.flag == flag and fx.iterations == iters
            flags.add(flag)
            if flag in (1, 2):
                assert got is not None and got[0].tobytes() == x.tobytes() and got[1] > 0
            else:
                assert got is None
    assert 1 in flags and -1 in flags  # solved and infeasible QPs were met


def test_daqp_fixed_options_are_the_backends():
    """An iteration limit of 1 through the backend's options: DAQP stops the same way."""
    if daqp_c() is None:
        pytest.skip("daqp's C routine is not usable with this daqp (daqp.solve is used)")
    be = DaqpBackend(iter_limit=1)
    rng = np.random.default_rng(4)
    P = np.eye(4)
    fx = be.fixed(P, 6, None, None)
    flags = set()
    for _ in range(40):
        q, G, h = rng.normal(size=4), rng.normal(size=(6, 4)), rng.normal(size=6)
        x, flag, _ = _daqp_reference(P, q, G, h, None, None, be)
        fx.run(q.tolist(), G.ravel().tolist(), h.tolist())
        assert fx.flag == flag
        flags.add(flag)
    assert -4 in flags  # the iteration limit was hit


def test_cubic_alpha_and_weight_and_copies():
    """Another class-K function, a diagonal weight, a copy with another margin."""
    for solver in ("auto", "daqp"):
        k = _filter("expr", 2, 3, True, solver, "relax", alpha=Cubic(0.5), weight=[2.0, 0.5])
        k2 = k.with_margin(0.1)
        for kk in (k, k2):
            for x in _states(3, 60, seed=11):
                _same(kk._solve(x, None), _checked(kk, x, None))


@pytest.mark.parametrize("solver,nb", [("auto", 1), ("auto", 3), ("daqp", 2)])
def test_results_do_not_share_buffers(solver, nb):
    """Each FilterResult owns its arrays: later events do not change earlier answers."""
    k = _filter("expr", 2, nb, True, solver, "hold")
    xs = _states(3, 40, seed=21)
    kept = [k._solve(x, None) for x in xs]
    copies = [(r.u.copy(), r.u_nominal.copy()) for r in kept]
    for x in xs[::-1]:
        k._solve(x, None)
    for r, (u, un) in zip(kept, copies):
        assert r.u.tobytes() == u.tobytes() and r.u_nominal.tobytes() == un.tobytes()
    assert len({id(r.u) for r in kept}) == len(kept)


def test_a_replaced_nominal_is_used():
    k = _filter("expr", 2, 3, True, "auto", "hold")
    x = np.array([0.3, -0.2, 0.4])
    first = k._solve(x, None)
    k.nominal = lambda x: np.array([0.25, -0.5])
    again = k._solve(x, None)
    assert again.u_nominal.tolist() == [0.25, -0.5] and first.u_nominal.tolist() != [0.25, -0.5]
    _same(again, _checked(k, x, None))


@pytest.mark.parametrize("kind,m,nb,box,solver", [c for c in CASES if c[4] in ("daqp", "auto")])
def test_without_the_c_routine_daqp_solve_gives_the_same(kind, m, nb, box, solver, monkeypatch):
    """Where DAQP's C routine cannot be used (another daqp): daqp.solve on kept arrays,
    the same answers as with it."""
    import safefilter.qp as qp

    with_c = _filter(kind, m, nb, box, solver, "relax")
    xs = _states(m + 1, 80, seed=40 + m)
    a = [with_c._solve(x, None) for x in xs]
    monkeypatch.setattr(qp, "_daqp_c", False)
    assert daqp_c() is None and DaqpBackend().fixed(np.eye(m), nb, None, None) is None
    without = _filter(kind, m, nb, box, solver, "relax")
    for x, ra in zip(xs, a):
        rb = without._solve(x, None)
        _same(rb, ra)
        _same(rb, _checked(without, x, None))
    lean = without._lean.lean
    assert lean is None or lean.__name__ in ("lean_cf", "lean_daqp")

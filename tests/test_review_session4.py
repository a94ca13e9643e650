"""Review of d36d165..HEAD (session 4): per-event fast paths, generated rows, compiled events.

Two kinds of tests, labelled in their names:

* ``test_bug_*``: a finding. Each FAILS on the code under review and passes once fixed
  (nothing here is marked xfail on purpose). The expected answer is the old / general
  code path's (``_rows = False``: the numpy rows, ``_lean = False``: the backend path),
  the library's documented contract, or the Python fast path for ``compiled=True``.
* ``test_pin_*``: behaviour verified during the review and worth keeping (they pass).

Run with ``SAFEFILTER_CACHE_DIR`` set (numba cache) for the compiled cases.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from test_compiled import assert_same_run, needs_numba

from safefilter import ControlAffineSystem
from safefilter.barriers import Barrier
from safefilter.class_k import Asymmetric, Cubic, Linear, OddPower, Shifted
from safefilter.errors import ConfigError
from safefilter.expressions import MatrixExpression, VectorExpression
from safefilter.filter import CBFQPFilter, NominalController
from safefilter.issf import ISSfConstants
from safefilter.qp import get_solver
from safefilter.simulate import simulate
from safefilter.triggers import (
    SCHEDULE_TOL,
    Direct,
    Naive,
    Periodic,
    Region,
    Strong,
    _PeriodicMonitor,
    make_trigger,
)

XY = ("x0", "x1")


def _integrator2(u_min=None, u_max=None) -> ControlAffineSystem:
    return ControlAffineSystem(
        VectorExpression(["0", "0"], XY),
        MatrixExpression([["1", "0"], ["0", "1"]], XY),
        2,
        2,
        u_min=u_min,
        u_max=u_max,
        state_names=XY,
    )


def _general_rows(k: CBFQPFilter, x, u_prev=None):
    """The backend path on the generated rows (``_lean = False`` only)."""
    saved, k._lean = k._lean, False
    try:
        return k._solve(np.asarray(x, dtype=float), u_prev)
    finally:
        k._lean = saved


def _general(k: CBFQPFilter, x, u_prev=None):
    """The filter's answer without the new per-event paths (numpy rows, backend solve)."""
    saved = k._rows, k._lean
    k._rows, k._lean = False, False
    try:
        return k._solve(np.asarray(x, dtype=float), u_prev)
    finally:
        k._rows, k._lean = saved


# =====================================================================================
# BUG 1: a nominal expression that is complex in Python floats (x**1.5 at x < 0)
# =====================================================================================


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_bug_nominal_expression_complex_value_is_non_finite_not_typeerror():
    """k_nom_expr checks isfinite(sum(vals)) outside its try: (-1.0)**1.5 is complex in
    Python, math.isfinite(complex) raises TypeError. Before (d36d165) the nominal went
    through _Compiled.point (TypeError caught, numpy NaN) and the status was non_finite."""
    k = NominalController(_integrator2(), VectorExpression(["x0**1.5", "-x1"], XY))
    res = k.solve(np.array([-1.0, 0.0]))  # TypeError: must be real number, not complex
    assert res.status == "non_finite" and "nominal controller" in res.message
    # the CBF-QP filter calls the same wrapped nominal
    bar = Barrier.from_expression("2 - x0 - x1", XY)
    f = CBFQPFilter(_integrator2(), bar, nominal=VectorExpression(["x0**1.5", "-x1"], XY))
    assert f.solve(np.array([-1.0, 0.0])).status == "non_finite"


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_bug_simulate_with_complex_nominal_ends_non_finite_not_crash():
    """The same through simulate (fast and plain kernels): the run used to end with
    status non_finite at t = 1.4; now TypeError escapes simulate()."""
    names = ("x",)
    system = ControlAffineSystem(
        VectorExpression(["0"], names), MatrixExpression([["1"]], names), 1, 1,
        state_names=names,
    )  # fmt: skip
    ctrl = NominalController(system, VectorExpression(["(x - 0.2)**1.5 - 1"], names))
    for fast in (None, False):
        r = simulate(system, ctrl, Periodic(0.1), [1.0], 3.0, fast=fast)
        assert r.status == "non_finite", r.message
        assert r.solves == 14 and "t = 1.4" in r.message


# =====================================================================================
# BUG 2: generated CBF-QP rows that are complex (x**2.5 at x < 0)
# =====================================================================================


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_bug_generated_rows_complex_value_is_non_finite_not_typeerror():
    """CBFQPFilter.constraints: math.isfinite(sum(v)) is outside the try around the
    generated rows, so a complex row value (x0**2.5 and its gradient 2.5*x0**1.5 at
    x0 = -1: no ValueError, a complex number) raises TypeError out of solve()."""
    bar = Barrier.from_expression("x0**2.5 + 2 - x1", XY, name="pow")
    f = CBFQPFilter(_integrator2(), bar, nominal=VectorExpression(["0", "0"], XY))
    x = np.array([-1.0, 0.0])
    ref = _general(f, x)
    assert ref.status == "non_finite" and "pow" in ref.message  # the numpy rows
    res = f.solve(x)  # TypeError: must be real number, not complex
    assert (res.status, res.message) == (ref.status, ref.message)


# =====================================================================================
# BUG 3: generated rows drop non-finite f / g entries where grad h is identically 0
# =====================================================================================


def test_bug_generated_rows_ignore_infinite_g_entry():
    """g[1][0] = x1**2 is inf at x1 = 1e200; the barrier 1 - x0 has d h/d x1 == 0, so
    qp_rows skips that term and returns finite rows: status 'solved'. The numpy rows (and
    d36d165) give 'non_finite' naming "system g(x)", as the module docstring promises
    (the system's f and g are checked before any backend sees the QP)."""
    system = ControlAffineSystem(
        VectorExpression(["0", "0"], XY), MatrixExpression([["1"], ["x1**2"]], XY), 2, 1,
        state_names=XY,
    )  # fmt: skip
    f = CBFQPFilter(system, Barrier.from_expression("1 - x0", XY), VectorExpression(["1"], XY))
    x = np.array([0.0, 1e200])
    ref = _general(f, x)
    assert ref.status == "non_finite" and "system g(x)" in ref.message
    res = f.solve(x)
    assert (res.status, res.message) == (ref.status, ref.message)


def test_bug_generated_rows_ignore_infinite_f_entry():
    """The same for f: f[1] = x1**2 = inf, barrier independent of x1."""
    system = ControlAffineSystem(
        VectorExpression(["0", "x1**2"], XY), MatrixExpression([["1"], ["0"]], XY), 2, 1,
        state_names=XY,
    )  # fmt: skip
    f = CBFQPFilter(system, Barrier.from_expression("1 - x0", XY), VectorExpression(["1"], XY))
    x = np.array([0.0, 1e200])
    ref = _general(f, x)
    assert ref.status == "non_finite" and "system f(x)" in ref.message
    res = f.solve(x)
    assert (res.status, res.message) == (ref.status, ref.message)


# =====================================================================================
# BUG 4: attributes read once (generated rows, _neg_diag, the lean solver's backend)
# =====================================================================================


def _coupled(**kw) -> CBFQPFilter:
    bar = Barrier.from_expression("1 - x0 - x1", XY)
    return CBFQPFilter(
        _integrator2([-5, -5], [5, 5]), bar, nominal=VectorExpression(["2", "1"], XY), **kw
    )


def test_bug_margin_and_alpha_set_after_first_solve_are_ignored():
    """filt.margin / filt.alphas are public and were read at every solve; the generated
    rows bake them in at the first call (only with_margin resets _rows)."""
    x = np.array([0.5, 0.0])
    f = _coupled()
    f.solve(x)
    f.margin = 0.4
    np.testing.assert_array_equal(f.solve(x).u, _coupled(margin=0.4).solve(x).u)
    g = _coupled()
    g.solve(x)
    g.alphas = [Linear(3.0)]
    np.testing.assert_array_equal(g.solve(x).u, _coupled(alpha=Linear(3.0)).solve(x).u)


@pytest.mark.parametrize("solver", ["auto", "daqp"])
def test_bug_weight_set_after_construction_gives_a_wrong_qp(solver):
    """filt.P = diag(4, 1): _q uses _neg_diag computed in __init__ (-I) while the backend
    gets the new P, so q and P disagree (u = [0.3, 0.2] instead of [1.5, -1]); problem()
    returns the stale q too. A non-diagonal P set later crashes diag_box (TypeError)."""
    x = np.array([0.5, 0.0])
    want = _coupled(weight=[4.0, 1.0], solver=solver).solve(x).u  # [1.5, -1.0]
    f = _coupled(solver=solver)
    f.P = np.diag([4.0, 1.0])
    np.testing.assert_allclose(f.problem(x)[0].q, [-8.0, -1.0])
    np.testing.assert_allclose(f.solve(x).u, want, atol=1e-9)
    full = [[2.0, 0.5], [0.5, 1.0]]
    g = _coupled(solver=solver)
    g.P = np.array(full)
    np.testing.assert_allclose(
        g.solve(x).u, _coupled(weight=full, solver=solver).solve(x).u, atol=1e-9
    )


def test_bug_backend_replaced_after_first_solve_is_not_used():
    """bench.record_qp_stream swaps filt.backend for a proxy; after one solve the lean
    path holds the old backend and the new one is never called."""
    x = np.array([0.5, 0.0])
    f = _coupled()
    f.solve(x)
    f.backend = get_solver("osqp")
    assert f.solve(x).solver == "osqp"


# =====================================================================================
# BUG 5: constraints() / problem() on array-likes
# =====================================================================================


def test_bug_constraints_and_problem_reject_a_list_state():
    """rows(*x.tolist()): a list or tuple state raises AttributeError; d36d165 returned
    the rows (the numpy loop converts through the expressions)."""
    f = _coupled()
    G0, h0 = f.constraints(np.array([0.5, 0.0]))
    for x in ([0.5, 0.0], (0.5, 0.0)):
        G, h = f.constraints(x)  # AttributeError: 'list' object has no attribute 'tolist'
        np.testing.assert_array_equal(G, G0)
        np.testing.assert_array_equal(h, h0)
        np.testing.assert_array_equal(f.problem(x)[0].h, h0)


# =====================================================================================
# BUG 6: Region with a keyword label that is a shape name
# =====================================================================================


def test_bug_region_keyword_label_named_like_a_shape_is_refused():
    """Region(r, label='box') names the label explicitly, yet raises "the second argument
    is the label ... shape is a keyword"; make_trigger({type: region, label: box}) (the
    experiment-file form, no shape: the default ball) fails the same way. Both built a
    ball region labelled 'box' before."""
    r = Region(0.1, label="box")
    assert (r.label, r.shape) == ("box", "ball")
    r = make_trigger({"type": "region", "radius": 0.1, "label": "ball"})
    assert (r.label, r.shape) == ("ball", "ball")


# =====================================================================================
# BUG 7: an instance-level solve is bypassed by the simulator
# =====================================================================================


@pytest.mark.parametrize("kind", ["cbf", "nominal"])
def test_bug_simulator_bypasses_a_solve_set_on_the_instance(kind):
    """unchecked_solve looks at type(ctrl).solve only: ctrl.solve = wrapper (a spy, a
    logger) is never called by simulate(); d36d165 called ctrl.solve for every event."""
    sysm = _integrator2()
    nom = VectorExpression(["-x0", "-x1"], XY)
    if kind == "cbf":
        ctrl = CBFQPFilter(sysm, Barrier.from_expression("1 - x0 - x1", XY), nominal=nom)
    else:
        ctrl = NominalController(sysm, nom)
    calls = []
    orig = ctrl.solve

    def spy(x, u_prev=None):
        calls.append(1)
        return orig(x, u_prev)

    ctrl.solve = spy
    r = simulate(sysm, ctrl, Periodic(0.1), [0.2, 0.1], 1.0)
    assert r.solves == 10
    assert len(calls) == r.solves


# =====================================================================================
# BUG 8: compiled=True, events in the segment: the nominal's integer powers in numba
# =====================================================================================

NAMES = ("x1", "x2")
PAPER_ISSF = ISSfConstants(alpha=Linear(1.0), iota=Linear(16.0), d=0.0, F=3.61)


def _paper(nominal: str, u_min=None, u_max=None, m: int = 1):
    g = [["x1"], ["x2"]] if m == 1 else [["x1", "0"], ["0", "x2"]]
    system = ControlAffineSystem(
        VectorExpression(["x2", "-x1"], NAMES), MatrixExpression(g, NAMES), 2, m,
        u_min=u_min, u_max=u_max, state_names=NAMES,
    )  # fmt: skip
    noms = [nominal] if isinstance(nominal, str) else list(nominal)
    ctrl = NominalController(system, VectorExpression(noms, NAMES))
    return system, ctrl, Barrier.from_expression("1 - x1**2 - x2**2", NAMES)


def _both(system, ctrl, trig, bar, t_final=2.0, issf=PAPER_ISSF, **kw):
    kw = dict(barriers=[bar], issf=issf, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = simulate(system, ctrl, trig, [0.5, 0.0], t_final, **kw)
        b = simulate(system, ctrl, trig, [0.5, 0.0], t_final, compiled=True, **kw)
    return a, b


@needs_numba
def test_bug_compiled_nominal_with_integer_power_differs_from_fast_path():
    """controller_lines compiles the nominal's python_lines with numba, which evaluates
    ``a**3`` by repeated multiplication while CPython calls pow(): the inputs differ in
    the last bits (25% of random a) and the runs drift apart (trajectory t off by 4e-11,
    event states). The system has no such power: with the events kept in Python
    (max_interval) the same closed loop agrees; the difference is the compiled nominal."""
    system, ctrl, bar = _paper("(1 - x1**2 - x2**2)**3/2")
    a, b = _both(system, ctrl, Naive(0.5, max_interval=100.0), bar)
    assert_same_run(a, b)  # control: events in Python, the nominal in Python
    a, b = _both(system, ctrl, Naive(0.5), bar)
    assert b.path == "compiled"
    np.testing.assert_array_equal(b.inputs, a.inputs)  # bit for bit, as documented
    assert_same_run(a, b)


# =====================================================================================
# PINNED behaviour (passes)
# =====================================================================================


def _box_system(m: int, box: str) -> ControlAffineSystem:
    S = ["x1", "x2", "x3"]
    f = ["x2", "-sin(x1) + 0.3*x3", "-x3 + x1*x2"]
    cols = [["1", "0", "0.5"], ["cos(x1)", "x3", "0"], ["0", "1 + x2**2", "1"]]
    lo = hi = None
    if box == "lo":
        lo = [-0.5] * m
    elif box == "hi":
        hi = [0.5] * m
    elif box == "inf":
        lo, hi = [-np.inf] + [-0.6] * (m - 1), [0.6] * (m - 1) + [np.inf]
    return ControlAffineSystem.from_expressions(
        f, [r[:m] for r in cols], S, [f"u{i}" for i in range(m)], u_min=lo, u_max=hi
    )


def _box_barriers():
    S = ["x1", "x2", "x3"]
    return [
        Barrier.from_expression("4 - x1**2 - x2**2 - x3**2", S, name="ball"),
        Barrier.from_expression("(x1 - 1.5)**2 + x2**2 - 0.25", S, name="disk").shifted(0.3),
        Barrier.from_expression("exp(-x3) + x1", S, name="exp"),
    ]


@pytest.mark.parametrize("box", ["lo", "hi", "inf"])
@pytest.mark.parametrize(
    "solver,nb,m,weight",
    [
        ("auto", 1, 2, None),
        ("auto", 1, 3, [0.5, 1.0, 2.0]),
        ("auto", 3, 3, None),
        ("daqp", 1, 2, [2.0, 0.7]),
        ("daqp", 3, 2, None),
        ("closed_form", 1, 3, None),
    ],
)
def test_pin_lean_path_equals_backend_path_on_one_sided_and_infinite_boxes(
    box, solver, nb, m, weight
):
    """One-sided boxes and boxes with infinite entries (not in tests/test_qp_rows.py):
    the lean per-event path gives the backend path's status, solver, slack and message,
    and the same input bit for bit, under relax and hold (d36d165 gave the same to 1e-8
    on 99,000 solves across m, nb, boxes, weights, solvers and policies)."""
    S = ["x1", "x2", "x3"]
    for policy in ("relax", "hold"):
        k = CBFQPFilter(
            _box_system(m, box), _box_barriers()[:nb],
            nominal=VectorExpression([f"{i + 1}*x{(i % 3) + 1}" for i in range(m)], S),
            alpha=Asymmetric(Linear(2.0), Linear(0.5)), margin=1.2, weight=weight,
            solver=solver, on_infeasible=policy, check_degree=False,
        )  # fmt: skip
        u_prev = np.full(m, 0.05)
        for x in np.random.default_rng(5).uniform(-2.5, 2.5, size=(60, 3)):
            a = k._solve(x, u_prev)
            b = _general(k, x, u_prev)
            assert (a.status, a.solver, a.message) == (b.status, b.solver, b.message)
            if a.status == "solved":  # (the lean path itself: bit for bit)
                np.testing.assert_array_equal(a.u, _general_rows(k, x, u_prev).u)
            # against the numpy rows as well: the same to round-off (relax: its QP)
            np.testing.assert_allclose(a.u, b.u, rtol=1e-9, atol=1e-9)
            assert a.slack == pytest.approx(b.slack, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize(
    "alpha",
    [Linear(1.0), Cubic(0.5), OddPower(1.0, 2.5), Asymmetric(Linear(2.0), Cubic(1.0)),
     Shifted(Cubic(1.0), 0.3)],
    ids=["linear", "cubic", "power", "asym", "shifted"],
)  # fmt: skip
def test_pin_generated_rows_of_high_order_and_shifted_barriers(alpha):
    """HOCBF (psi_1 as an expression) with and without a superset shift: the generated
    rows equal the numpy rows exactly (offset added before alpha, as Barrier.__call__)."""
    S = ["p", "v"]
    sysm = ControlAffineSystem.from_expressions(
        ["v", "-0.1*v"], [["0"], ["1"]], S, ["a"], u_min=[-2], u_max=[2]
    )
    hb = Barrier.high_order("1 - p", sysm, 2, alpha_chain=[Cubic(1.5)])
    for bar in (hb, hb.shifted(0.25)):
        k = CBFQPFilter(sysm, [bar], alpha=alpha, margin=0.2, check_degree=False)
        for x in np.random.default_rng(1).uniform(-3, 3, (100, 2)):
            G, h = k.constraints(x)
            assert callable(k._rows)
            saved, k._rows = k._rows, False
            G2, h2 = k.constraints(x)
            k._rows = saved
            np.testing.assert_allclose(G, G2, rtol=1e-14, atol=1e-14)
            np.testing.assert_allclose(h, h2, rtol=1e-14, atol=1e-14)


def test_pin_sum_overflow_of_finite_values_falls_back_without_changing_the_answer():
    """isfinite(sum(...)) of finite entries can overflow (1e308 + 1e308): the nominal, the
    rows and the lean path then fall back to the checked paths, which give the same
    finite answer (no spurious non_finite)."""
    k = NominalController(_integrator2(), VectorExpression(["1e308*x0", "1e308*x0"], XY))
    res = k.solve(np.array([1.0, 0.0]))
    assert res.status == "nominal" and res.u.tolist() == [1e308, 1e308]
    bar = Barrier.from_expression("1e308*x0 + 1e308*x1 + 1", XY)
    f = CBFQPFilter(
        _integrator2([-1, -1], [1, 1]), bar, VectorExpression(["0.5", "0.5"], XY),
        check_degree=False,
    )  # fmt: skip
    a, b = f.solve(np.array([0.0, 0.0])), _general(f, [0.0, 0.0])
    assert a.status == b.status == "solved"
    np.testing.assert_array_equal(a.u, b.u)


def _old_periodic_reset(mon, t):
    """_PeriodicMonitor.reset of d36d165 (without the t == next fast path)."""
    tol = SCHEDULE_TOL * max(1.0, abs(t))
    if t >= mon._next - tol:
        mon._count = max(mon._count + 1, math.floor((t - mon._anchor) / mon.period))
        while mon._anchor + (mon._count + 1) * mon.period <= t + tol:
            mon._count += 1
    else:
        mon._anchor, mon._count = t, 0
    mon._next = mon._anchor + (mon._count + 1) * mon.period


def test_pin_periodic_reset_fast_path_equals_the_general_count():
    """On schedule (t == next), one ulp either side, within the tolerance, late by
    several periods, and early (an any_of restart): the same anchor, count and next."""
    rng = np.random.default_rng(2)
    x, u = np.zeros(1), np.zeros(1)
    for period in (0.1, 1 / 3, 1e-3, 7.25, 0.01 * math.pi):
        new, old = _PeriodicMonitor(period), _PeriodicMonitor(period)
        # the first event anchors the schedule (review 7: the runtime's first call need not
        # be at t = 0); the simulator's is at t = 0, where the two rules agree
        new.reset(0.0, x, u)
        _old_periodic_reset(old, 0.0)
        for _ in range(400):
            nxt = new._next
            kind = rng.integers(6)
            t = {
                0: nxt, 1: math.nextafter(nxt, math.inf), 2: math.nextafter(nxt, -math.inf),
                3: nxt - 0.5 * SCHEDULE_TOL * max(1.0, nxt), 4: nxt + 3.2 * period,
                5: nxt - 0.4 * period,
            }[int(kind)]  # fmt: skip
            new.reset(t, x, u)
            _old_periodic_reset(old, t)
            assert (new._anchor, new._count, new._next) == (old._anchor, old._count, old._next)
            assert new.t_i == t


def test_pin_region_positional_shape_is_refused_and_keywords_work():
    with pytest.raises(ConfigError, match=r"shape='box'"):
        Region(0.2, "box")
    r = Region(0.2, "my region", 0.5, shape="box")
    assert (r.label, r.max_interval, r.shape) == ("my region", 0.5, "box")
    assert Region(0.2).shape == "ball"
    with pytest.raises(ConfigError):
        make_trigger({"type": "region", "radius": 0.2, "shape": None})
    assert make_trigger(Region(0.2, shape="box", label="r").params()).shape == "box"


@needs_numba
@pytest.mark.parametrize(
    "lo,hi", [([-0.1, -np.inf], None), (None, [0.05, np.inf]), ([-np.inf, -0.2], [0.3, np.inf])]
)
def test_pin_compiled_events_with_one_sided_and_infinite_boxes(lo, hi):
    """Two inputs, boxes with only u_min / only u_max / infinite entries, the clip in the
    segment: the same runs as the fast path under naive, strong and direct triggers."""
    system, ctrl, bar = _paper(["(1 - x1*x1 - x2*x2)/2 - 0.2", "0.3 - x1"], u_min=lo, u_max=hi, m=2)
    issf = ISSfConstants(alpha=Linear(1.0), iota=Linear(8.0), d=0.05, F=3.0)
    for trig in (Naive(0.5), Strong(0.5), Direct(0.5)):
        a, b = _both(system, ctrl, trig, bar, t_final=3.0, issf=issf, max_events=3000)
        assert_same_run(a, b)


@needs_numba
@pytest.mark.parametrize(
    "period,t_final,max_events",
    [(0.1, 3.0, 100000), (1 / 3, 2.0, 100), (0.01, 2.0, 57), (0.1, 0.30000000000000004, 100),
     (2.5, 2.0, 100)],
)  # fmt: skip
def test_pin_compiled_periodic_schedule_in_the_segment(period, t_final, max_events):
    """A plain periodic schedule kept in the segment (HEAD's 77766a7): periods that do
    not divide t_final, t_final one ulp past a multiple, the budget spent mid-segment,
    a period longer than the horizon: the same runs, event times bit for bit."""
    system, ctrl, bar = _paper("(1 - x1*x1 - x2*x2)/2 - 0.1", u_min=[-0.2])
    a, b = _both(system, ctrl, Periodic(period), bar, t_final=t_final, max_events=max_events)
    assert_same_run(a, b)
    np.testing.assert_array_equal(a.event_times, b.event_times)


@needs_numba
@pytest.mark.parametrize(
    "nominal", ["0.3", "max(x1, x2, 0.1)", "min(1, x1) + sign(x2)/10", "2**x1 - 1.5"]
)
def test_pin_compiled_constant_and_piecewise_nominals(nominal):
    """Constant nominals and min/max/sign/float powers compile in the segment and agree."""
    system, ctrl, bar = _paper(nominal)
    a, b = _both(system, ctrl, Naive(0.5), bar, max_events=500)
    assert b.path == "compiled"
    assert_same_run(a, b)

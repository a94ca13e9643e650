"""Min/Max printed as conditionals, the event's numbers in one function, ``run_rows``.

- :func:`safefilter.expressions.python_lines` prints ``Min``/``Max`` as conditionals:
  against the former printing (the builtins ``min``/``max``, the same sympy printer
  otherwise) on edge cases (NaN in every position, ties of ``0.0`` and ``-0.0``, ``int``
  and ``float`` ties, infinities), nested and with more than two arguments, inside other
  functions and powers: the same value, type and bits, the same errors. Inside a
  ``Piecewise`` the builtins stay (Python evaluates it lazily).
- :func:`safefilter.codegen.qp_event` gives the numbers of the separate functions (the
  nominal's float code, the rows, ``q``) bit for bit; the per-event path that runs it
  equals the checked path and ``daqp.solve`` on random states with m = 10.
- :meth:`safefilter.qp.DaqpFixed.run_rows` equals ``run`` and ``daqp.solve``.
"""

from __future__ import annotations

import ast
import math

import numpy as np
import pytest

from safefilter import exprcache
from safefilter.codegen import _run_source, float_function, qp_event, qp_rows
from safefilter.expressions import ScalarExpression, VectorExpression, python_lines
from safefilter.qp import DaqpBackend, daqp_c

sympy = pytest.importorskip("sympy")

NAMES = ["a", "b", "c"]
TEXTS = [
    "max(a, b)",
    "min(a, b)",
    "max(a, 0)",
    "min(0, a)",
    "max(a, b, c)",
    "min(a, b, c)",
    "min(max(a, -2), 2)",
    "max(min(b - a, 1), -1) + 2*a",
    "sqrt(max(a*a, 1e-3)) - min(b, c)**2",
    "max(a, b)**3 + min(a - 1, sin(b))",
    "abs(min(a, b - 1)) * max(c, -0.5, a)",
    "exp(min(a, 3)) + max(1, 2*b, c + a)",
]
SPECIAL = [0.0, -0.0, 1.0, -1.0, 0.5, 2.0, math.inf, -math.inf, math.nan, 1e308, -2.0, 3.0]


def _old_lines(exprs, symbols, args, outs, prefix):
    """The former python_lines: the same printer with the builtins min/max."""
    from sympy.printing.pycode import PythonCodePrinter

    mapping = {s: sympy.Symbol(a) for s, a in zip(symbols, args, strict=True)}
    trees = [e.xreplace(mapping) for e in exprs]
    temps, reduced = sympy.cse(trees, symbols=sympy.numbered_symbols(prefix))

    class _Printer(PythonCodePrinter):
        def _print_Pow(self, expr, rational=False):
            e = expr.exp
            if e.is_Integer and e != 1 and e != 0:
                b = self._print(expr.base)
                if not expr.base.is_Symbol:
                    b = f"({b})"
                return f"({b}*{b})" if e == 2 else f"pow({b}, {float(e)!r})"
            return super()._print_Pow(expr, rational=rational)

    printer = _Printer(
        {"fully_qualified_modules": False, "inline": True, "allow_unknown_functions": False}
    )
    lines = [f"{t} = {printer.doprint(v)}" for t, v in temps]
    for name, tree in zip(outs, reduced, strict=True):
        code = repr(float(tree)) if tree.is_number else printer.doprint(tree)
        lines.append(f"{name} = {code}")
    return lines


def _function(lines, args, outs):
    src = [f"def _f({', '.join(args)}):", *("    " + s for s in lines)]
    src.append("    return (" + ", ".join(outs) + ",)")
    return _run_source("\n".join(src) + "\n", "<test>", {})["_f"]


def _outcome(fn, point):
    """The values (type and repr), or ``"error"``: one of the errors every caller of the
    generated code catches alike (which one may differ where two parts of a line fail,
    e.g. ``sin(inf)`` and an overflow: a hoisted argument is computed first)."""
    try:
        return ("value", tuple((type(v).__name__, repr(v)) for v in fn(*point)))
    except (ArithmeticError, ValueError, TypeError):
        return ("error",)


def _points():
    rng = np.random.default_rng(7)
    pts = [(a, b, c) for a in SPECIAL for b in SPECIAL for c in (0.0, -0.0, math.nan, 1.0)]
    pts += [(0, 0, 0), (0, -0.0, 0), (2, 2.0, -2), (-2, -2.0, 2)]  # int ties
    pts += [tuple(v) for v in rng.uniform(-3, 3, size=(200, 3)).tolist()]
    return pts


@pytest.mark.parametrize("text", TEXTS)
def test_min_max_conditionals_equal_the_builtins(text):
    """The same value, type (an int argument returned as it is) and bits, or an error, at
    every point; conditionals, no call of min/max in the lines."""
    e = ScalarExpression(text, NAMES)
    args, outs = ["x0", "x1", "x2"], ["_o0"]
    new = python_lines([e.expr], NAMES, args, outs, prefix="_c")
    old = _old_lines([e.expr], _symbols(e), args, outs, "_c")
    assert not any("max(" in s or "min(" in s for s in new), new
    assert any("max(" in s or "min(" in s for s in old), old
    exprcache.check_lines(list(new), tuple(args), tuple(outs), "_c")  # (cacheable)
    f_new, f_old = _function(new, args, outs), _function(old, args, outs)
    for p in _points():
        assert _outcome(f_new, p) == _outcome(f_old, p), (text, p, new)


def _symbols(e):
    """The expression's state symbols, in the order of its names."""
    by_name = {s.name: s for s in e.expr.free_symbols}
    return [by_name.get(n, sympy.Symbol(n)) for n in NAMES]


def test_min_max_ties_and_nan_as_the_builtins():
    """The builtins' rule, spelled out: max(a, b) keeps a unless b > a."""
    e = ScalarExpression("max(a, b)", NAMES)
    lines = python_lines([e.expr], NAMES, ["x0", "x1", "x2"], ["_o0"], prefix="_c")
    fn = _function(lines, ["x0", "x1", "x2"], ["_o0"])
    # sympy orders Max's arguments; the printed order decides ties and NaN, as max() does
    printed = _old_lines([e.expr], _symbols(e), ["x0", "x1", "x2"], ["_o0"], "_c")[-1]
    first = "x0" if printed.index("x0") < printed.index("x1") else "x1"
    for a, b in ((0.0, -0.0), (-0.0, 0.0), (math.nan, 1.0), (1.0, math.nan), (2, 2.0)):
        got = fn(a, b, 0.0)[0]
        x = {"x0": a, "x1": b}
        want = max(x[first], x["x1" if first == "x0" else "x0"])
        assert repr(got) == repr(want) and type(got) is type(want)


def test_min_max_inside_piecewise_stay_lazy():
    """In a Piecewise branch (evaluated only when its condition holds) the builtins stay,
    so that nothing is computed that the lines did not compute before."""
    a, b = sympy.symbols("a b", real=True)
    tree = sympy.Piecewise((sympy.Max(a, sympy.sqrt(b)), b > 0), (sympy.Min(a, 0), True))
    lines = python_lines([tree], [a, b], ["x0", "x1"], ["_o0"], prefix="_c")
    assert any("max(" in s for s in lines) and len(lines) == 1, lines
    fn = _function(lines, ["x0", "x1"], ["_o0"])
    assert fn(1.0, -4.0) == (0,) or fn(1.0, -4.0) == (0.0,)  # (no sqrt of -4 computed)
    assert fn(1.0, 4.0) == (2.0,)


def test_compound_arguments_are_computed_once_in_order():
    """A compound argument goes to a temporary before the conditional (the builtins'
    order: the first argument first), a nested min/max too."""
    e = VectorExpression(["min(max(3 - a, -2), 2)", "max(a*b, sin(c), 0.5)"], NAMES)
    lines = python_lines(list(e.exprs), NAMES, ["x0", "x1", "x2"], ["_o0", "_o1"], prefix="_c")
    assert lines[-2].startswith("_o0 = (") and lines[-1].startswith("_o1 = (")
    assert all(" if " in s for s in lines[-2:])
    for s in lines:  # (a conditional only on names and numbers: no call, no operation
        for node in ast.walk(ast.parse(s)):  # but a number's sign or a fraction)
            if isinstance(node, ast.IfExp):
                for sub in ast.walk(node):
                    assert not isinstance(sub, ast.Call), s
                    if isinstance(sub, ast.BinOp):
                        assert isinstance(sub.left, ast.Constant), s
                        assert isinstance(sub.right, ast.Constant), s


def _event_filter(m: int, nb: int, box: bool = True):
    from safefilter import ControlAffineSystem
    from safefilter.barriers import Barrier
    from safefilter.class_k import Linear
    from safefilter.filter import CBFQPFilter

    n = m + 1
    xs = [f"x{i + 1}" for i in range(n)]
    f = [f"{xs[(i + 1) % n]} - 0.3*sin({xs[i]})" for i in range(n)]
    g = [
        [f"1 + 0.2*cos({xs[i]})" if i == j else ("0.1" if i == j + 1 else "0") for j in range(m)]
        for i in range(n)
    ]
    system = ControlAffineSystem.from_expressions(
        f, g, xs, u_min=[-1.0] * m if box else None, u_max=[1.5] * m if box else None
    )
    bars = [Barrier.from_expression("4 - " + " - ".join(f"{x}**2" for x in xs), xs, name="ball")]
    for j in range(1, nb):
        c = 0.8 * math.cos(j)
        bars.append(
            Barrier.from_expression(
                f"max({xs[0]} - {c:.3f}, -0.5)**2 + ({xs[1]} + 0.2*{j})**2 - 0.3", xs
            )
        )
    nominal = VectorExpression(
        [f"min(max(2 - 3*{xs[i]}, -3), 3) + 0.1*max({xs[-1]}, 0)" for i in range(m)], xs
    )
    return CBFQPFilter(
        system,
        bars,
        nominal=nominal,
        alpha=Linear(0.7),
        margin=0.3,
        weight=np.linspace(0.5, 1.0, m),
        solver="daqp",
        on_infeasible="hold",
        check_degree=False,
    )


@pytest.mark.parametrize("m,nb", [(2, 1), (2, 3), (10, 3)])
def test_qp_event_equals_the_separate_functions(m, nb):
    """(*h, *G, *q, *u, w) of qp_event = the rows, q = neg_diag * u and the nominal's
    float code, bit for bit and type for type."""
    k = _event_filter(m, nb)
    s = k.system
    nd = k._neg_diag.tolist()
    whole = qp_event(s, k.barriers, k.alphas, k.margin, k.nominal.source, nd)
    rows = qp_rows(s, k.barriers, k.alphas, k.margin)
    nom = float_function(k.nominal.source.refs, k.nominal.source.names)
    assert whole is not None and rows is not None and nom is not None
    kk = nb * m
    for x in np.random.default_rng(m + nb).uniform(-2.5, 2.5, size=(300, s.nstates)).tolist():
        v, r, u = whole(*x), rows(*x), nom(*x)
        want = (*r[kk : kk + nb], *r[:kk], *(d * ui for d, ui in zip(nd, u)), *u, r[-1])
        assert len(v) == len(want)
        assert [(type(a), repr(a)) for a in v] == [(type(b), repr(b)) for b in want]


@pytest.mark.parametrize("m,nb", [(2, 3), (10, 3), (10, 1)])
def test_event_with_one_function_equals_checked_path_and_daqp_solve(m, nb):
    """The per-event path (one generated function, run_rows) against the checked path
    and against daqp.solve on the checked path's QP, bit for bit, m = 10 included."""
    from test_qp_event_path import _checked, _daqp_reference, _same

    k = _event_filter(m, nb)
    ref = _event_filter(m, nb)
    be = DaqpBackend()
    statuses = set()
    kept = []
    for x in np.random.default_rng(3 * m + nb).uniform(-2.2, 2.2, size=(200, m + 1)):
        a = k.solve(x) if len(kept) % 2 else k._solve(x, None)
        b = _checked(ref, x, None)
        _same(a, b)
        kept.append((a, b))
        statuses.add(a.status)
        if a.status == "solved":
            p, _ = ref.problem(x)
            u, flag, _ = _daqp_reference(p.P, p.q, p.G, p.h, p.lb, p.ub, be)
            assert flag in (1, 2) and a.u.tobytes() == u.tobytes()
    for a, b in kept:  # (arrays of their own: no later event wrote into them)
        _same(a, b)
        assert a.u.flags.owndata and a.u_nominal.flags.owndata
    assert k._lean.whole is not None  # (the one function ran)
    assert "solved" in statuses


def test_event_falls_back_where_the_one_function_is_not_finite():
    """NaN from the nominal, the rows or an overflow: the stages one by one, the checked
    path's answers (status non_finite and its message)."""
    from test_qp_event_path import _checked, _same

    k = _event_filter(2, 3)
    ref = _event_filter(2, 3)
    k.solve(np.zeros(3))
    for x in (np.array([1e200, 1e200, 0.0]), np.array([1e155, 0.0, 1e155]), np.zeros(3)):
        _same(k._solve(x, None), _checked(ref, x, None))


def test_run_rows_equals_run_and_daqp_solve():
    """run_rows((*h, *G, *q, *extra)) = run(q, G, h) = daqp.solve, m up to 10."""
    if daqp_c() is None:
        pytest.skip("daqp's C routine is not usable with this daqp (daqp.solve is used)")
    from test_qp_event_path import _daqp_reference

    rng = np.random.default_rng(77)
    be = DaqpBackend()
    flags = set()
    for trial in range(300):
        m = int(rng.choice([1, 2, 5, 10]))
        p = int(rng.integers(1, 6))
        box = trial % 3 != 0
        lb = -rng.uniform(0.1, 2.0, m) if box else None
        ub = rng.uniform(0.1, 2.0, m) if box else None
        P = np.diag(rng.uniform(0.2, 3.0, m))
        extra = m + 1
        fa, fb = be.fixed(P, p, lb, ub, extra=extra), be.fixed(P, p, lb, ub)
        for _ in range(3):
            q, G = rng.normal(size=m) * 2.0, rng.normal(size=(p, m))
            h = rng.normal(size=p) * rng.choice([0.05, 1.0, 3.0])
            x, flag, iters = _daqp_reference(P, q, G, h, lb, ub, be)
            junk = rng.normal(size=extra).tolist()
            got = fa.run_rows((*h.tolist(), *G.ravel().tolist(), *q.tolist(), *junk))
            plain = fb.run(q.tolist(), G.ravel().tolist(), h.tolist())
            assert fa.flag == fb.flag == flag and fa.iterations == iters
            flags.add(flag)
            if flag in (1, 2):
                assert got[0].tobytes() == plain[0].tobytes() == x.tobytes()
            else:
                assert got is None and plain is None
    assert 1 in flags and -1 in flags


def test_solve_calls_the_event_itself_unless_solve_is_overridden():
    """solve() runs the per-event path with the list it made; a subclass's _solve is
    still called by solve()."""
    from test_qp_event_path import _checked, _same

    from safefilter.filter import CBFQPFilter

    k = _event_filter(10, 3)
    x = np.linspace(-0.5, 0.5, 11)
    _same(k.solve(x), _checked(k, x, None))
    assert k._lean.direct

    calls = []

    class Counting(CBFQPFilter):
        def _solve(self, x, u_prev):
            calls.append(1)
            return super()._solve(x, u_prev)

    base = _event_filter(10, 3)
    c = Counting(
        base.system,
        base.barriers,
        nominal=base.nominal.source,
        alpha=base.alphas,
        margin=base.margin,
        weight=np.linspace(0.5, 1.0, 10),
        solver="daqp",
        on_infeasible="hold",
        check_degree=False,
    )
    _same(c.solve(x), _checked(k, x, None))
    _same(c.solve(x), _checked(k, x, None))
    assert len(calls) == 2 and callable(c._lean) and not c._lean.direct

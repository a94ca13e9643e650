"""High-order control barrier functions (HOCBF, Xiao and Belta 2019/2022).

A barrier ``h`` of relative degree ``r`` (``Lg L_f^k h = 0`` for ``k < r - 1``, e.g. a
position limit of a mechanical system, ``r = 2``) cannot be used in the CBF-QP directly:
its row ``Lfh + 0 u >= -alpha(h) + d`` ignores the input. The HOCBF chain

    psi_0 = h,    psi_k = d psi_{k-1}/dt + alpha_k(psi_{k-1}),   k = 1 .. r - 1,

(derivatives along ``f``, since ``Lg psi_{k-1} = 0`` for ``k < r``) ends in
``psi_{r-1}``, which has relative degree 1; the CBF-QP constrains it with the filter's
``alpha`` (the last class-K function of the chain). If ``psi_k(x0) >= 0`` for all
``k < r``, keeping ``psi_{r-1} >= 0`` keeps every ``psi_{r-2}, ..., psi_0 = h`` non-negative
(each ``psi_{k-1}' >= -alpha_k(psi_{k-1})``), so the safe set is the intersection of the
``{psi_k >= 0}``. Exponential CBFs (Nguyen and Sreenath 2016) are the linear case
``alpha_k(r) = p_k r``: for the double integrator ``h = x_max - p``,
``psi_1 = -v + k (x_max - p)``.

Lie derivatives are exact: for expressions they are symbolic (the composite is itself a
:class:`~safefilter.expressions.ScalarExpression`, so generated code still applies);
for Python callables (relative degree 2 only) they come from the barrier's ``hessian``
and the system's ``f_jacobian``. Nothing here uses finite differences.

The composite is an ordinary :class:`~safefilter.barriers.Barrier` (``h``/``grad`` are
``psi_{r-1}``) with ``chain = (psi_0, ..., psi_{r-2})``; the ISSf constants, the
constant estimates and every trigger apply to it unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import sympy

from .barriers import Barrier, RelativeDegreeError, check_relative_degree
from .class_k import Asymmetric, ClassK, Cubic, Linear, OddPower, make_class_k
from .errors import ConfigError
from .systems import ControlAffineSystem, probe_states

__all__ = ["high_order_barrier", "class_k_sympy"]


def _num(v: float) -> sympy.Expr:
    return sympy.Rational(repr(float(v)))


def class_k_sympy(fn: ClassK, r: sympy.Expr) -> sympy.Expr:
    """``fn(r)`` as a sympy expression (linear, cubic, power and their asymmetric forms).

    Raises
    ------
    ConfigError
        For a class-K function without a symbolic form.
    """
    kind = type(fn)
    if kind is Linear:
        return _num(fn.gain) * r
    if kind is Cubic:
        return _num(fn.gain) * r**3
    if kind is OddPower:
        p = fn.power
        if float(p).is_integer() and int(p) % 2 == 1:
            return _num(fn.gain) * r ** int(p)
        return _num(fn.gain) * sympy.sign(r) * sympy.Abs(r) ** _num(p)
    if kind is Asymmetric:
        pos = class_k_sympy(fn.positive, sympy.Max(r, 0))
        neg = class_k_sympy(fn.negative, sympy.Min(r, 0))
        return pos + neg
    raise ConfigError(
        f"class-K function {fn!r} has no symbolic form; use linear, cubic or power "
        "(optionally with gain_negative)"
    )


def _symbolic_drift(system: ControlAffineSystem, drift: Any, names: tuple[str, ...]):
    from .expressions import VectorExpression

    if drift is None:
        drift = system.f
    if isinstance(drift, VectorExpression):
        if tuple(drift.names) != names:
            raise ConfigError(
                f"the drift's state names {list(drift.names)} differ from the barrier's {list(names)}"
            )
        return drift.exprs
    if isinstance(drift, (list, tuple)):
        return VectorExpression(list(drift), list(names), where="drift").exprs
    return None


def _symbolic_g(system: ControlAffineSystem, names: tuple[str, ...]):
    from .expressions import MatrixExpression

    g = system.g
    if isinstance(g, MatrixExpression) and tuple(g.names) == names:
        return g.exprs
    return None


def _lg_nonzero(grad_exprs, g_exprs, grad_fn, system, states) -> bool:
    """True when ``Lg psi`` is not identically 0 (symbolically if possible, else at test states)."""
    if g_exprs is not None:
        for j in range(len(g_exprs[0])):
            e = sympy.expand(sum(gi * row[j] for gi, row in zip(grad_exprs, g_exprs)))
            if e != 0 and sympy.simplify(e) != 0:
                return True
        return False
    for x in states:
        with np.errstate(all="ignore"):
            try:
                lg = np.asarray(grad_fn(x), float) @ np.asarray(system.g(x), float)
            except (ArithmeticError, ValueError, TypeError):
                continue
        if np.all(np.isfinite(lg)) and float(np.max(np.abs(lg))) > 1e-10:
            return True
    return False


def high_order_barrier(
    h: Any,
    system: ControlAffineSystem,
    relative_degree: int = 2,
    alpha_chain: Sequence[ClassK | dict | float] | None = None,
    *,
    states: Sequence[str] | None = None,
    drift: Any = None,
    name: str | None = None,
    expression: str | None = None,
    key: str | None = None,
) -> Barrier:
    """Build the HOCBF composite ``psi_{r-1}`` of ``h`` with ``chain = (psi_0, ..., psi_{r-2})``.

    Parameters
    ----------
    h : str, float, ScalarExpression or Barrier
        The barrier of relative degree ``r``. A string is parsed with ``states``
        (default: the system's state names). A :class:`Barrier` whose ``h`` is a
        ``ScalarExpression`` is handled symbolically; a Barrier of Python callables
        needs ``relative_degree = 2``, a ``hessian`` and ``system.f_jacobian``.
    system : ControlAffineSystem
        ``x' = f(x) + g(x) u``. Symbolic Lie derivatives need the drift as
        expressions: an expression system, or ``drift``.
    relative_degree : int
        ``r >= 1`` (1 returns the barrier itself, checked).
    alpha_chain : sequence of ClassK, dict or float, length r - 1
        ``alpha_1, ..., alpha_{r-1}`` (a number is a linear gain). The filter's
        ``alpha`` acts on ``psi_{r-1}``.
    states : sequence of str, optional
        State names of a string ``h``.
    drift : VectorExpression or sequence of str, optional
        Symbolic ``f`` for a system whose ``f`` is a Python callable (e.g. a built-in).
    name : str, optional
        Label of the composite (default ``"<h name>_hocbf"``).
    expression : str, optional
        Text of the composite for reports (default: the printed ``psi_{r-1}``).
    key : str, optional
        Error key (``"barrier"`` in an experiment file).

    Returns
    -------
    Barrier
        ``h``/``grad`` are ``psi_{r-1}`` and its gradient (shape ``(n,)``), ``chain``
        is ``(psi_0, ..., psi_{r-2})``.

    Raises
    ------
    RelativeDegreeError
        When ``Lg psi_{k-1}`` is not 0 for some ``k < r`` (the relative degree is
        lower than declared) or ``Lg psi_{r-1}`` is 0 at every test state (higher).

    Examples
    --------
    >>> import safefilter as sf
    >>> di = sf.ControlAffineSystem.from_expressions(["v", "0"], [["0"], ["1"]], ["p", "v"])
    >>> b = high_order_barrier("1 - p", di, 2, [{"type": "linear", "gain": 2.0}])
    >>> b([0.5, 0.3]), b.chain[0]([0.5, 0.3])   # psi_1 = -v + 2 (1 - p), psi_0 = 1 - p
    (0.7, 0.5)
    """
    from .expressions import ScalarExpression

    def fail(msg: str, sub: str | None = None) -> ConfigError:
        k = key if sub is None else (f"{key}.{sub}" if key else sub)
        return ConfigError(msg, key=k)

    if isinstance(relative_degree, bool) or not isinstance(relative_degree, (int, np.integer)):
        raise fail(f"expected an integer >= 1, got {relative_degree!r}", "relative_degree")
    r = int(relative_degree)
    if r < 1:
        raise fail(f"expected an integer >= 1, got {r}", "relative_degree")
    chain_spec = [] if alpha_chain is None else list(alpha_chain)
    if isinstance(alpha_chain, (str, dict)) or len(chain_spec) != r - 1:
        got = alpha_chain if isinstance(alpha_chain, (str, dict)) else f"{len(chain_spec)} entries"
        raise fail(
            f"relative_degree: {r} takes {r - 1} class-K functions (alpha_1 .. alpha_{r - 1}; "
            f"the filter's alpha is the last one), got {got}",
            "alpha_chain",
        )
    where = f"{key}.alpha_chain" if key else "alpha_chain"
    alphas = [make_class_k(a, where=f"{where}[{i}]") for i, a in enumerate(chain_spec)]
    n = system.nstates
    names = tuple(states) if states is not None else tuple(system.state_names)
    base = np.zeros(n) if system.test_state is None else np.asarray(system.test_state, float)
    probes = probe_states(base, count=8)

    # the user's h as an expression when possible
    expr: ScalarExpression | None = None
    user: Barrier | None = None
    if isinstance(h, ScalarExpression):
        expr = h
    elif isinstance(h, Barrier):
        user = h
        if isinstance(h.h, ScalarExpression) and h.offset == 0.0:
            expr = h.h
    elif isinstance(h, (str, int, float)) and not isinstance(h, bool):
        expr = ScalarExpression(h, list(names), where=f"{key}.h" if key else None)
    else:
        raise fail(
            f"expected h as an expression string, a ScalarExpression or a Barrier, "
            f"got {type(h).__name__}",
            "h",
        )
    label = name or f"{(user.name if user is not None else 'h')}_hocbf"
    if expr is not None and expr.n != n:
        raise fail(f"h has {expr.n} state names, expected {n} (the system's)", "h")

    if expr is not None:
        fexprs = _symbolic_drift(system, drift, tuple(expr.names))
        if fexprs is None:
            raise fail(
                "a high-order barrier needs the drift f as expressions for exact Lie derivatives: "
                "use ControlAffineSystem.from_expressions (or type: expression), or pass drift=[...]"
            )
        gexprs = _symbolic_g(system, tuple(expr.names))
        psis: list[ScalarExpression] = [expr]
        for k in range(1, r):
            prev = psis[-1]
            if _lg_nonzero(prev.gradient_exprs, gexprs, prev.gradient, system, probes):
                raise RelativeDegreeError(
                    f"Lg psi_{k - 1} is not 0: h has relative degree {k}, not {r}; "
                    f"use relative_degree: {k}",
                    key=f"{key}.relative_degree" if key else None,
                )
            lf = sum(gi * fi for gi, fi in zip(prev.gradient_exprs, fexprs))
            nxt = sympy.expand(lf + class_k_sympy(alphas[k - 1], prev.expr))
            psis.append(
                ScalarExpression.from_sympy(nxt, list(expr.names), text=f"psi_{k}", where=key)
            )
        first = user if user is not None else Barrier.from_scalar_expression(expr, name="h")
        chain = (first,) + tuple(
            Barrier.from_scalar_expression(p, name=f"{label}_psi{i}")
            for i, p in enumerate(psis[1:-1], start=1)
        )
        last = psis[-1]
        comp = Barrier(
            last,
            last.gradient,
            n,
            name=label if r > 1 else first.name,
            batch=last.batch,
            expression=expression or (str(last.expr) if r > 1 else first.expression),
            validate=False,
            chain=chain if r > 1 else (),
        )
    else:
        assert user is not None
        if r == 1:
            comp = user
        else:
            if r != 2 or user.hessian is None or system.f_jacobian is None:
                raise fail(
                    "a high-order barrier of Python callables needs relative_degree 2, the "
                    "barrier's hessian and the system's f_jacobian (exact Lie derivatives); "
                    "or build h with Barrier.from_expression and the system with "
                    "ControlAffineSystem.from_expressions"
                )
            if _lg_nonzero(None, None, user.gradient, system, probes):
                raise RelativeDegreeError(
                    f"Lg h is not 0: h has relative degree 1, not {r}; use relative_degree: 1",
                    key=f"{key}.relative_degree" if key else None,
                )
            a1, hess, fjac, f = alphas[0], user.hessian, system.f_jacobian, system.f

            def psi1(x: np.ndarray) -> float:
                return float(user.gradient(x) @ f(x)) + float(a1(user(x)))

            def grad_psi1(x: np.ndarray) -> np.ndarray:
                dh = user.gradient(x)
                return (
                    np.asarray(hess(x), float) @ np.asarray(f(x), float)
                    + np.asarray(fjac(x), float).T @ dh
                    + float(a1.derivative(user(x))) * dh
                )

            comp = Barrier(
                psi1,
                grad_psi1,
                n,
                name=label,
                expression=expression,
                validate=False,
                chain=(user,),
            )
    check_relative_degree(comp, system, probes, key=f"{key}.h" if key else None)
    return comp

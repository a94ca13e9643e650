"""Interval evaluation of whitelisted expression trees: rigorous bounds over a box.

Used by the sampled-data triggers (:mod:`safefilter.triggers`) to bound how much a
trigger term can fall within one sample period, *locally*, over the box the state can
reach from the sampled state. An interval ``[lo, hi]`` is a pair of floats; every
operation rounds its result outward by one unit in the last place
(``numpy.nextafter``), so the enclosure survives floating-point round-off.

Supported: numbers, the declared symbols, ``+ - * /``, powers (integer exponents, and
non-integer exponents of a positive base), and the functions the expression
whitelist allows (:data:`safefilter.expressions.ALLOWED_FUNCTIONS`). Anything else
raises :class:`IntervalError` and the caller falls back to a global bound (or fails
loudly): an enclosure is never guessed.

Examples
--------
>>> import sympy
>>> x = sympy.Symbol("x")
>>> lo, hi = evaluate(x**2 - 2 * x, {x: (0.0, 3.0)})
>>> lo <= -1.0 and hi >= 3.0
True
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from .errors import SafeFilterError

if TYPE_CHECKING:
    import sympy

__all__ = ["Interval", "IntervalError", "evaluate"]

Interval = tuple[float, float]
_INF = math.inf


class IntervalError(SafeFilterError, ValueError):
    """An expression has a part whose interval enclosure is not implemented (or is empty)."""


def _down(v: float) -> float:
    return float(np.nextafter(v, -_INF)) if math.isfinite(v) else v


def _up(v: float) -> float:
    return float(np.nextafter(v, _INF)) if math.isfinite(v) else v


def _out(lo: float, hi: float) -> Interval:
    if math.isnan(lo) or math.isnan(hi):
        return (-_INF, _INF)
    return (_down(lo), _up(hi))


def _add(a: Interval, b: Interval) -> Interval:
    return _out(a[0] + b[0], a[1] + b[1])


def _mul(a: Interval, b: Interval) -> Interval:
    if a == (0.0, 0.0) or b == (0.0, 0.0):
        return (0.0, 0.0)
    with np.errstate(invalid="ignore"):
        p = [a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]]
    p = [(0.0 if math.isnan(v) else v) for v in p]  # 0 * inf inside an unbounded factor
    return _out(min(p), max(p))


def _recip(a: Interval) -> Interval:
    lo, hi = a
    if lo > 0 or hi < 0:
        return _out(1.0 / hi, 1.0 / lo)
    if lo == 0 and hi > 0:
        return (_down(1.0 / hi), _INF)
    if hi == 0 and lo < 0:
        return (-_INF, _up(1.0 / lo))
    return (-_INF, _INF)


def _ipow(a: Interval, k: int) -> Interval:
    if k == 0:
        return (1.0, 1.0)
    if k < 0:
        return _recip(_ipow(a, -k))
    lo, hi = a
    try:
        plo, phi = lo**k, hi**k
    except OverflowError:
        plo = phi = _INF
    if k % 2 == 1:
        return _out(plo, phi)
    if lo >= 0:
        return _out(plo, phi)
    if hi <= 0:
        return _out(phi, plo)
    return (0.0, _up(max(plo, phi)))


def _monotone(f, a: Interval, increasing: bool = True) -> Interval:
    try:
        lo, hi = f(a[0]), f(a[1])
    except (OverflowError, ValueError):
        return (-_INF, _INF)
    return _out(lo, hi) if increasing else _out(hi, lo)


def _exp(v: float) -> float:
    try:
        return math.exp(v)
    except OverflowError:
        return _INF


def _periodic(a: Interval, f, peaks: tuple[float, float]) -> Interval:
    """sin/cos: monotone between the peaks ``peaks[0] + k pi`` (max at even k)."""
    lo, hi = a
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo >= 2 * math.pi:
        return (-1.0, 1.0)
    vals = [f(lo), f(hi)]
    k0 = math.ceil((lo - peaks[0]) / math.pi)
    k1 = math.floor((hi - peaks[0]) / math.pi)
    for k in range(k0, k1 + 1):
        vals.append(1.0 if k % 2 == 0 else -1.0)
    return (max(-1.0, _down(min(vals))), min(1.0, _up(max(vals))))


def _fn(name: str, args: list[Interval]) -> Interval:
    a = args[0]
    if name == "sin":
        return _periodic(a, math.sin, (math.pi / 2, 0))
    if name == "cos":
        return _periodic(a, math.cos, (0.0, 0))
    if name == "exp":
        return _out(_exp(a[0]), _exp(a[1]))
    if name == "log":
        if a[0] < 0:
            raise IntervalError("log of an interval reaching below 0")
        lo = math.log(a[0]) if a[0] > 0 else -_INF
        return _out(lo, math.log(a[1]))
    if name == "sqrt":
        if a[0] < 0:
            raise IntervalError("sqrt of an interval reaching below 0")
        return _out(math.sqrt(max(a[0], 0.0)), math.sqrt(a[1]))
    if name == "Abs":
        lo, hi = a
        if lo >= 0:
            return a
        if hi <= 0:
            return (-hi, -lo)
        return (0.0, max(-lo, hi))
    if name == "sign":  # nondecreasing
        return (
            math.copysign(1.0, a[0]) if a[0] != 0 else 0.0,
            math.copysign(1.0, a[1]) if a[1] != 0 else 0.0,
        )
    if name in ("tanh", "atan", "sinh", "asin"):
        f = {"tanh": math.tanh, "atan": math.atan, "sinh": math.sinh, "asin": math.asin}[name]
        if name == "asin" and (a[0] < -1 or a[1] > 1):
            raise IntervalError("asin outside [-1, 1]")
        return _monotone(f, a)
    if name == "acos":
        if a[0] < -1 or a[1] > 1:
            raise IntervalError("acos outside [-1, 1]")
        return _monotone(math.acos, a, increasing=False)
    if name == "cosh":  # decreasing on r < 0, increasing on r > 0
        try:
            top = max(math.cosh(a[0]), math.cosh(a[1]))
        except OverflowError:
            top = _INF
        if a[0] <= 0 <= a[1]:
            return (1.0, _up(top))
        low = min(abs(a[0]), abs(a[1]))
        return _out(math.cosh(low), top)
    if name == "Min":
        return (min(x[0] for x in args), min(x[1] for x in args))
    if name == "Max":
        return (max(x[0] for x in args), max(x[1] for x in args))
    raise IntervalError(f"no interval enclosure for {name}")


def evaluate(expr: sympy.Expr, box: Mapping[sympy.Symbol, Interval]) -> Interval:
    """An enclosure ``[lo, hi]`` of ``expr`` over the box ``{symbol: (lo, hi)}``.

    Parameters
    ----------
    expr : sympy.Expr
        A whitelisted expression tree (see :mod:`safefilter.expressions`).
    box : mapping
        The interval of each free symbol.

    Returns
    -------
    (float, float)

    Raises
    ------
    IntervalError
        A node without an implemented enclosure, or a symbol missing from ``box``.
    """
    import sympy  # (here: importing this module, e.g. for an isinstance check, needs none)

    cache: dict[sympy.Expr, Interval] = {}

    def ev(e: sympy.Expr) -> Interval:
        got = cache.get(e)
        if got is not None:
            return got
        if e.is_Symbol:
            if e not in box:
                raise IntervalError(f"no interval for symbol {e}")
            r = tuple(map(float, box[e]))
        elif e.is_Number:
            v = float(e)
            r = (_down(v), _up(v)) if not float(e).is_integer() else (v, v)
        elif e in (sympy.pi, sympy.E):
            v = float(e)
            r = (_down(v), _up(v))
        elif e.is_Add:
            r = (0.0, 0.0)
            for a in e.args:
                r = _add(r, ev(a))
        elif e.is_Mul:
            r = (1.0, 1.0)
            for a in e.args:
                r = _mul(r, ev(a))
        elif e.is_Pow:
            base, ex = e.args
            b = ev(base)
            if ex.is_Integer:
                r = _ipow(b, int(ex))
            elif ex.is_Number:
                p = float(ex)
                if b[0] < 0:
                    raise IntervalError(f"non-integer power {p} of a possibly negative base")
                lo = b[0] ** p if b[0] > 0 or p > 0 else _INF
                r = _out(*sorted((lo, b[1] ** p)))
            else:
                if b[0] <= 0:
                    raise IntervalError("variable exponent of a possibly non-positive base")
                # b**ex = exp(ex log b)
                r = _fn("exp", [_mul(ev(ex), _fn("log", [b]))])
        elif isinstance(e, (sympy.Min, sympy.Max)):
            r = _fn(type(e).__name__, [ev(a) for a in e.args])
        elif isinstance(e, sympy.Function):
            name = type(e).__name__
            r = _fn(name, [ev(a) for a in e.args])
        else:
            raise IntervalError(f"no interval enclosure for {type(e).__name__}")
        cache[e] = r
        return r

    return ev(sympy.sympify(expr))

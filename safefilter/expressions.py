"""Safe math expressions over declared state names.

Experiment files describe systems, barriers and controllers as math expression
strings such as ``"1 - x1**2 - x2**2"``.  A config file must never be able to run
code, so expression strings are **never** passed to ``eval``, ``exec``,
``sympy.sympify`` or ``parse_expr``.  Instead :func:`parse_expression`

1. parses the text with ``ast.parse(text, mode="eval")`` (which only builds a
   syntax tree and runs nothing),
2. walks the tree against a whitelist (numbers, declared names, ``pi``, ``e``,
   ``+ - * / **``, unary ``+ -`` and calls of :data:`ALLOWED_FUNCTIONS` by plain
   name) while checking size limits and folding constant subtrees in floats, in
   pure Python, so that hostile input such as ``9**9**9`` is refused before any
   sympy object exists, and
3. builds the sympy tree node by node (``Symbol``, ``Integer``, ``Rational``,
   ``Add``, ``Mul``, ``Pow`` and the whitelisted functions).

The classes :class:`ScalarExpression`, :class:`VectorExpression` and
:class:`MatrixExpression` wrap such trees with fast numeric evaluation and
symbolic derivatives.  Their sympy trees are public (``expr``, ``exprs``,
``gradient_exprs`` ...) so other code can differentiate further, e.g. a Lie
derivative ``sum(dh_i * f_i)``, and wrap the result again with ``from_sympy``.
"""

from __future__ import annotations

import ast
import functools
import importlib
import importlib.util
import itertools
import keyword
import math
import numbers
import re
import unicodedata
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from safefilter.errors import ConfigError, ExpressionError, ShapeError

if TYPE_CHECKING:
    import sympy
else:

    class _LazySympy:
        """``sympy``, imported on first use (then this global is the module itself).

        Importing sympy is ~0.25 s; a build whose printed code is in the disk cache
        (:mod:`safefilter.exprcache`) never needs it.
        """

        def __getattr__(self, name: str) -> Any:
            import sympy as module

            globals()["sympy"] = module
            return getattr(module, name)

    sympy = _LazySympy()

__all__ = [
    "ALLOWED_FUNCTIONS",
    "CONSTANTS",  # noqa: F822 - made on first use (module __getattr__)
    "MAX_TEXT_LENGTH",
    "MAX_NODES",
    "MAX_DEPTH",
    "MAX_FACTORS",
    "MAX_INT_LITERAL",
    "MAX_EXPONENT",
    "parse_expression",
    "validate_names",
    "make_symbols",
    "free_names",
    "ScalarExpression",
    "VectorExpression",
    "MatrixExpression",
    "python_lines",
]

#: Longest accepted expression text, in characters.
MAX_TEXT_LENGTH = 50_000
#: Largest number of expression nodes (names, numbers, operators, calls).
MAX_NODES = 10_000
#: Most factors in one product (the derivative of a product of k factors has k terms of
#: k - 1 factors each).
MAX_FACTORS = 64
#: Deepest nesting of operators, calls and parentheses.
MAX_DEPTH = 50
#: Largest absolute value of an integer literal.
MAX_INT_LITERAL = 10**15
#: Largest absolute value of a constant exponent.
MAX_EXPONENT = 64
#: Largest magnitude of any constant inside a constant exponent subtree.
MAX_EXPONENT_CONSTANT = 1e6
#: Bound on the size (bits of numerators and denominators) of the exact numbers
#: sympy may build; keeps e.g. ``((0.3*x)**64)**64`` from allocating huge integers.
MAX_CONSTANT_BITS = 20_000


def _sign(v: float) -> float:
    return 0.0 if v == 0 else math.copysign(1.0, v)


def _atan2(y: float, x: float) -> float:
    if x == 0 and y == 0:
        raise ValueError("atan2(0, 0) is undefined")
    return math.atan2(y, x)


def _sqrt(v: float) -> float:
    return math.sqrt(v)


def _log(v: float) -> float:
    if v == 0:
        raise ValueError("log(0) is not finite")
    return math.log(v)


@dataclass(frozen=True)
class _Function:
    sympy_name: str  # the sympy function (an attribute of the sympy module)
    float_func: Callable[..., float]
    min_args: int
    max_args: int | None  # None: no upper bound

    @property
    def sympy_func(self) -> Callable[..., Any]:
        return getattr(sympy, self.sympy_name)


_FUNCTIONS: dict[str, _Function] = {
    "sin": _Function("sin", math.sin, 1, 1),
    "cos": _Function("cos", math.cos, 1, 1),
    "tan": _Function("tan", math.tan, 1, 1),
    "asin": _Function("asin", math.asin, 1, 1),
    "acos": _Function("acos", math.acos, 1, 1),
    "atan": _Function("atan", math.atan, 1, 1),
    "atan2": _Function("atan2", _atan2, 2, 2),
    "sinh": _Function("sinh", math.sinh, 1, 1),
    "cosh": _Function("cosh", math.cosh, 1, 1),
    "tanh": _Function("tanh", math.tanh, 1, 1),
    "exp": _Function("exp", math.exp, 1, 1),
    "log": _Function("log", _log, 1, 1),
    "sqrt": _Function("sqrt", _sqrt, 1, 1),
    "abs": _Function("Abs", abs, 1, 1),
    "sign": _Function("sign", _sign, 1, 1),
    "min": _Function("Min", min, 2, None),
    "max": _Function("Max", max, 2, None),
}

#: Names of the functions an expression may call, sorted.
ALLOWED_FUNCTIONS: tuple[str, ...] = tuple(sorted(_FUNCTIONS))

_CONSTANT_VALUES: dict[str, float] = {"pi": math.pi, "e": math.e}
_CONSTANT_SYMPY: dict[str, str] = {"pi": "pi", "e": "E"}


def __getattr__(name: str) -> Any:
    # ``CONSTANTS`` (sympy objects) is made on first use, so that importing this module
    # does not import sympy
    if name == "CONSTANTS":
        #: Named constants an expression may use (they cannot be declared as names).
        value = {k: getattr(sympy, v) for k, v in _CONSTANT_SYMPY.items()}
        globals()["CONSTANTS"] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_BINOPS: dict[type, str] = {
    ast.Add: "+",
    ast.Sub: "-",
    ast.Mult: "*",
    ast.Div: "/",
    ast.Pow: "**",
}
_BAD_BINOPS: dict[type, str] = {
    ast.Mod: "%",
    ast.FloorDiv: "//",
    ast.MatMult: "@",
    ast.LShift: "<<",
    ast.RShift: ">>",
    ast.BitOr: "|",
    ast.BitXor: "^ (use ** for powers)",
    ast.BitAnd: "&",
}
_ALLOWED_OPERATORS = "+ - * / ** and unary + -"

# Human descriptions of rejected syntax.
_REJECTED: dict[type, str] = {
    ast.Attribute: "attribute access is",
    ast.Subscript: "subscripts (indexing) are",
    ast.Slice: "slices are",
    ast.Lambda: "lambda functions are",
    ast.ListComp: "comprehensions are",
    ast.SetComp: "comprehensions are",
    ast.DictComp: "comprehensions are",
    ast.GeneratorExp: "comprehensions are",
    ast.Starred: "starred expressions are",
    ast.Compare: "comparisons are",
    ast.BoolOp: "boolean operators (and/or) are",
    ast.IfExp: "conditional (if-else) expressions are",
    ast.NamedExpr: "assignment expressions (:=) are",
    ast.JoinedStr: "f-strings are",
    ast.FormattedValue: "f-strings are",
    ast.List: "lists are",
    ast.Tuple: "tuples are",
    ast.Set: "sets are",
    ast.Dict: "dictionaries are",
    ast.Await: "await is",
    ast.Yield: "yield is",
    ast.YieldFrom: "yield is",
}


def _snippet(text: str, limit: int = 60) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------
# names and symbols
# ---------------------------------------------------------------------------


def validate_names(names: Sequence[str], *, where: str | None = None) -> tuple[str, ...]:
    """Check declared state names and return them as a tuple.

    Parameters
    ----------
    names : sequence of str, length n
        Names the expressions may use, in state order.
    where : str, optional
        Dotted config path used as the error key.

    Returns
    -------
    tuple of str, length n

    Raises
    ------
    ConfigError
        If a name is not a string, not an identifier, a Python keyword, starts
        with ``_``, clashes with a function or constant name, or is repeated.
    """
    if isinstance(names, (str, bytes)) or not isinstance(names, Sequence):
        raise ConfigError(f"expected a list of state names, got {type(names).__name__}", key=where)
    seen: set[str] = set()
    for name in names:
        if not isinstance(name, str):
            raise ConfigError(
                f"state names must be strings, got {type(name).__name__} {name!r}", key=where
            )
        if not name.isidentifier() or unicodedata.normalize("NFKC", name) != name:
            raise ConfigError(
                f"state name {name!r} is not a valid identifier "
                "(letters, digits and '_', not starting with a digit)",
                key=where,
            )
        if keyword.iskeyword(name) or keyword.issoftkeyword(name):
            raise ConfigError(f"state name {name!r} is a Python keyword", key=where)
        if name.startswith("_"):
            raise ConfigError(f"state name {name!r} must not start with '_'", key=where)
        if name in _FUNCTIONS:
            raise ConfigError(f"state name {name!r} clashes with the function {name}()", key=where)
        if name in _CONSTANT_VALUES:
            raise ConfigError(f"state name {name!r} clashes with the constant {name}", key=where)
        if name in seen:
            raise ConfigError(f"state name {name!r} is declared twice", key=where)
        seen.add(name)
    return tuple(names)


def make_symbols(names: Sequence[str]) -> tuple[sympy.Symbol, ...]:
    """Return the sympy symbols used for ``names`` (real-valued).

    Parameters
    ----------
    names : sequence of str, length n

    Returns
    -------
    tuple of sympy.Symbol, length n
        ``sympy.Symbol(name, real=True)``; equal to the symbols inside every
        expression parsed with the same names.
    """
    return tuple(sympy.Symbol(name, real=True) for name in names)


def free_names(expr: sympy.Expr) -> tuple[str, ...]:
    """Names of the free symbols of ``expr``, sorted.

    Parameters
    ----------
    expr : sympy.Expr

    Returns
    -------
    tuple of str
    """
    return tuple(sorted(str(s) for s in expr.free_symbols))


# ---------------------------------------------------------------------------
# parsing
# ---------------------------------------------------------------------------


@dataclass
class _Info:
    """What the checking pass learned about a node."""

    value: float | None  # float value of a constant subtree, None otherwise
    bits: int  # bound on the size of the exact numbers sympy will build


class _Checker:
    """Pass 1: whitelist, limits and constant folding, in pure Python."""

    def __init__(self, text: str, names: tuple[str, ...], where: str | None) -> None:
        self.text = text
        self.names = frozenset(names)
        self.sorted_names = names
        self.where = where

    def fail(self, message: str) -> ExpressionError:
        return ExpressionError(message, key=self.where)

    def segment(self, node: ast.AST) -> str:
        seg = ast.get_source_segment(self.text, node)
        return _snippet(seg if seg is not None else ast.dump(node))

    def reject(self, node: ast.AST, what: str) -> ExpressionError:
        return self.fail(f"{what} not allowed in expressions, got {self.segment(node)!r}")

    def constant(self, node: ast.AST, compute: Callable[[], Any], bits: int) -> _Info:
        try:
            value = compute()
        except ZeroDivisionError:
            raise self.fail(f"division by zero in {self.segment(node)!r}") from None
        except OverflowError:
            raise self.fail(f"constant {self.segment(node)!r} is too large") from None
        except (ValueError, TypeError) as exc:
            raise self.fail(
                f"constant {self.segment(node)!r} is not a real number ({exc})"
            ) from None
        if isinstance(value, complex):
            raise self.fail(f"constant {self.segment(node)!r} is not a real number")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(f"constant {self.segment(node)!r} is not finite")
        return _Info(value, self.check_bits(node, bits))

    def check_bits(self, node: ast.AST, bits: int) -> int:
        if bits > MAX_CONSTANT_BITS:
            raise self.fail(
                f"the exact numbers in {self.segment(node)!r} grow too large "
                "(use smaller constants or exponents)"
            )
        return bits

    def check(self, node: ast.AST, depth: int, in_exponent: bool) -> _Info:
        if depth > MAX_DEPTH:
            raise self.fail(f"expression is nested too deeply (more than {MAX_DEPTH} levels)")
        info = self._check(node, depth, in_exponent)
        if in_exponent and info.value is not None and abs(info.value) > MAX_EXPONENT_CONSTANT:
            raise self.fail(
                f"constant {self.segment(node)!r} in an exponent is too large "
                f"(|value| <= {MAX_EXPONENT_CONSTANT:g} inside exponents)"
            )
        return info

    def _check(self, node: ast.AST, depth: int, in_exponent: bool) -> _Info:
        if isinstance(node, ast.Constant):
            return self.literal(node)
        if isinstance(node, ast.Name):
            return self.name(node)
        if isinstance(node, ast.UnaryOp):
            if isinstance(node.op, (ast.UAdd, ast.USub)):
                inner = self.check(node.operand, depth + 1, in_exponent)
                if inner.value is None:
                    return inner
                sign = -1.0 if isinstance(node.op, ast.USub) else 1.0
                return _Info(sign * inner.value, inner.bits)
            op = "not" if isinstance(node.op, ast.Not) else "~"
            raise self.fail(
                f"operator {op!r} is not allowed in expressions, got {self.segment(node)!r}; "
                f"allowed operators: {_ALLOWED_OPERATORS}"
            )
        if isinstance(node, ast.BinOp):
            return self.binop(node, depth, in_exponent)
        if isinstance(node, ast.Call):
            return self.call(node, depth, in_exponent)
        what = _REJECTED.get(type(node), f"syntax '{type(node).__name__}' is")
        raise self.reject(node, what)

    def literal(self, node: ast.Constant) -> _Info:
        value = node.value
        if isinstance(value, bool) or value is None or value is Ellipsis:
            raise self.reject(node, f"the literal {value!r} is")
        if isinstance(value, int):
            if abs(value) > MAX_INT_LITERAL:
                raise self.fail(
                    f"integer literal {self.segment(node)!r} is too large "
                    f"(|value| <= {MAX_INT_LITERAL:.0e})"
                )
            return _Info(float(value), value.bit_length() + 1)
        if isinstance(value, float):
            if not math.isfinite(value):
                raise self.fail(f"number {self.segment(node)!r} is not finite")
            # sympy gets the exact decimal Rational(repr(value)); bound its size
            num, den = value.as_integer_ratio()
            return _Info(value, self.check_bits(node, num.bit_length() + den.bit_length() + 4))
        if isinstance(value, complex):
            raise self.reject(node, "complex literals are")
        if isinstance(value, str):
            raise self.reject(node, "string literals are")
        if isinstance(value, bytes):
            raise self.reject(node, "bytes literals are")
        raise self.reject(node, f"literals of type {type(value).__name__} are")

    def name(self, node: ast.Name) -> _Info:
        ident = node.id
        if ident.startswith("_") or "__" in ident:
            raise self.fail(
                f"names starting with '_' or containing '__' are not allowed, got {ident!r}"
            )
        if ident in self.names:
            return _Info(None, 0)
        if ident in _CONSTANT_VALUES:
            return _Info(_CONSTANT_VALUES[ident], 0)
        if ident in _FUNCTIONS:
            raise self.fail(f"{ident!r} is a function and must be called, e.g. {ident}(x)")
        declared = ", ".join(self.sorted_names) if self.sorted_names else "(none)"
        raise self.fail(f"unknown name {ident!r}; declared names: {declared}")

    def chain(self, node: ast.BinOp, depth: int, in_exponent: bool) -> _Info:
        """A flat sum (``+ -``) or product (``* /``): one nesting level, however long."""
        ops, operands = _spine(node)
        if type(node.op) in (ast.Mult, ast.Div) and len(operands) > MAX_FACTORS:
            raise self.fail(
                f"product of {len(operands)} factors is too long (at most {MAX_FACTORS}: the "
                "derivatives of a product grow with the square of its length)"
            )
        infos = [self.check(o, depth + 1, in_exponent) for o in operands]
        bits = self.check_bits(node, sum(i.bits for i in infos) + len(infos))
        for op, info in zip(ops, infos[1:]):
            if op is ast.Div and info.value == 0:
                raise self.fail(f"division by zero in {self.segment(node)!r}")
        if any(i.value is None for i in infos):
            return _Info(None, bits)
        values = [i.value for i in infos]

        def fold() -> float:
            acc = values[0]
            for op, v in zip(ops, values[1:]):
                acc = (
                    acc + v
                    if op is ast.Add
                    else acc - v
                    if op is ast.Sub
                    else acc * v
                    if op is ast.Mult
                    else acc / v
                )
            return acc

        return self.constant(node, fold, bits)

    def binop(self, node: ast.BinOp, depth: int, in_exponent: bool) -> _Info:
        op_type = type(node.op)
        if op_type in (ast.Add, ast.Sub, ast.Mult, ast.Div):
            return self.chain(node, depth, in_exponent)
        if op_type not in _BINOPS:
            op = _BAD_BINOPS.get(op_type, op_type.__name__)
            raise self.fail(
                f"operator {op} is not allowed in expressions, got {self.segment(node)!r}; "
                f"allowed operators: {_ALLOWED_OPERATORS}"
            )
        left = self.check(node.left, depth + 1, in_exponent)
        is_pow = op_type is ast.Pow
        right = self.check(node.right, depth + 1, in_exponent or is_pow)
        a, b = left.value, right.value
        if is_pow:
            if b is not None:
                if abs(b) > MAX_EXPONENT:
                    raise self.fail(
                        f"exponent {self.segment(node.right)!r} is too large "
                        f"(|exponent| <= {MAX_EXPONENT}), got {b:g}"
                    )
                bits = self.check_bits(node, left.bits * max(1, math.ceil(abs(b))) + right.bits)
                if a is not None:
                    return self.constant(node, lambda: a**b, bits)
                return _Info(None, bits)
            return _Info(None, self.check_bits(node, left.bits + right.bits))
        bits = self.check_bits(node, left.bits + right.bits + 1)
        if op_type is ast.Div and b == 0:
            raise self.fail(f"division by zero in {self.segment(node)!r}")
        if a is None or b is None:
            return _Info(None, bits)
        if op_type is ast.Add:
            return self.constant(node, lambda: a + b, bits)
        if op_type is ast.Sub:
            return self.constant(node, lambda: a - b, bits)
        if op_type is ast.Mult:
            return self.constant(node, lambda: a * b, bits)
        return self.constant(node, lambda: a / b, bits)

    def call(self, node: ast.Call, depth: int, in_exponent: bool) -> _Info:
        allowed = ", ".join(ALLOWED_FUNCTIONS)
        if isinstance(node.func, ast.Attribute):
            raise self.reject(node.func, _REJECTED[ast.Attribute])
        if not isinstance(node.func, ast.Name):
            raise self.fail(
                f"only functions called by plain name are allowed, got {self.segment(node)!r}; "
                f"allowed functions: {allowed}"
            )
        fname = node.func.id
        if fname not in _FUNCTIONS:
            raise self.fail(f"call of {fname!r} is not allowed; allowed functions: {allowed}")
        if node.keywords:
            raise self.fail(
                f"keyword arguments are not allowed in calls, got {self.segment(node)!r}"
            )
        for arg in node.args:
            if isinstance(arg, ast.Starred):
                raise self.reject(arg, "starred arguments are")
        spec = _FUNCTIONS[fname]
        nargs = len(node.args)
        if spec.max_args is None:
            if nargs < spec.min_args:
                raise self.fail(
                    f"{fname}() takes at least {spec.min_args} arguments, got {nargs} "
                    f"in {self.segment(node)!r}"
                )
        elif not spec.min_args <= nargs <= spec.max_args:
            plural = "argument" if spec.min_args == 1 else "arguments"
            raise self.fail(
                f"{fname}() takes {spec.min_args} {plural}, got {nargs} in {self.segment(node)!r}"
            )
        infos = [self.check(arg, depth + 1, in_exponent) for arg in node.args]
        bits = self.check_bits(node, sum(i.bits for i in infos))
        values = [i.value for i in infos]
        if any(v is None for v in values):
            return _Info(None, bits)
        return self.constant(node, lambda: spec.float_func(*values), bits)


def _spine(node: ast.BinOp) -> tuple[list[type], list[ast.AST]]:
    """The operators and operands of a left-nested chain of ``+ -`` (or of ``* /``).

    ``a - b + c`` parses as ``((a - b) + c)``; the spine is ``[Sub, Add]`` and
    ``[a, b, c]``. Walked iteratively, so a sum of thousands of terms needs no recursion.
    """
    group = (ast.Add, ast.Sub) if type(node.op) in (ast.Add, ast.Sub) else (ast.Mult, ast.Div)
    ops: list[type] = []
    right: list[ast.AST] = []
    cur: ast.AST = node
    while isinstance(cur, ast.BinOp) and type(cur.op) in group:
        ops.append(type(cur.op))
        right.append(cur.right)
        cur = cur.left
    ops.reverse()
    right.reverse()
    return ops, [cur, *right]


def _build(node: ast.AST, symbols: dict[str, sympy.Symbol]) -> sympy.Expr:
    """Pass 2: build the sympy tree of a node that passed :class:`_Checker`."""
    if isinstance(node, ast.Constant):
        if isinstance(node.value, int):
            return sympy.Integer(node.value)
        # exact decimal value of the literal (repr round-trips to the same float)
        return sympy.Rational(repr(node.value))
    if isinstance(node, ast.Name):
        sym = symbols.get(node.id)
        return sym if sym is not None else getattr(sympy, _CONSTANT_SYMPY[node.id])
    if isinstance(node, ast.UnaryOp):
        inner = _build(node.operand, symbols)
        return -inner if isinstance(node.op, ast.USub) else inner
    if isinstance(node, ast.BinOp) and type(node.op) in (ast.Add, ast.Sub, ast.Mult, ast.Div):
        ops, operands = _spine(node)
        parts = [_build(operands[0], symbols)]
        for op, operand in zip(ops, operands[1:]):
            e = _build(operand, symbols)
            if op is ast.Sub:
                e = sympy.Mul(sympy.Integer(-1), e)
            elif op is ast.Div:
                e = sympy.Pow(e, sympy.Integer(-1))
            parts.append(e)
        return sympy.Add(*parts) if ops[0] in (ast.Add, ast.Sub) else sympy.Mul(*parts)
    if isinstance(node, ast.BinOp):
        left = _build(node.left, symbols)
        right = _build(node.right, symbols)
        op = type(node.op)
        if op is ast.Add:
            return sympy.Add(left, right)
        if op is ast.Sub:
            return sympy.Add(left, sympy.Mul(sympy.Integer(-1), right))
        if op is ast.Mult:
            return sympy.Mul(left, right)
        if op is ast.Div:
            return sympy.Mul(left, sympy.Pow(right, sympy.Integer(-1)))
        return sympy.Pow(left, right)
    if isinstance(node, ast.Call):
        assert isinstance(node.func, ast.Name)
        args = [_build(arg, symbols) for arg in node.args]
        return _FUNCTIONS[node.func.id].sympy_func(*args)
    raise AssertionError(f"unchecked node {type(node).__name__}")  # pragma: no cover


def _check_finite(expr: sympy.Expr, text: str, where: str | None) -> None:
    if expr.has(sympy.zoo, sympy.oo, -sympy.oo, sympy.nan, sympy.I):
        raise ExpressionError(
            f"expression {_snippet(text)!r} is not finite and real (it evaluates to {expr})",
            key=where,
        )


def _max_paren_depth(text: str) -> int:
    depth = deepest = 0
    for ch in text:
        if ch in "([{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in ")]}":
            depth -= 1
    return deepest


@functools.lru_cache(maxsize=4096)
def _parse_cached(text: str, names: tuple[str, ...]) -> sympy.Expr:
    return parse_expression(text, names)


def _parse_entry(text: Any, names: tuple[str, ...], where: str | None) -> sympy.Expr:
    """``parse_expression(text, names, where=where)``, each distinct text parsed once.

    A matrix over 200 states holds 40,000 entries, nearly all ``"0"`` or ``"1"``, and
    each parse validates all the names: cached, building it is linear in its size. A
    text that fails is parsed again uncached, so the error names ``where``.
    """
    if isinstance(text, str):
        try:
            return _parse_cached(text, names)
        except (ExpressionError, ConfigError):
            pass
    return parse_expression(text, names, where=where)


def parse_expression(
    text: str | int | float, names: Sequence[str], *, where: str | None = None
) -> sympy.Expr:
    """Parse a math expression string into a sympy expression, safely.

    Parameters
    ----------
    text : str or int or float
        The expression, e.g. ``"1 - x1**2 - x2**2"``.  A plain number (as YAML
        gives for ``h: 1.5``) becomes a constant.
    names : sequence of str, length n
        Declared names the expression may use.
    where : str, optional
        Dotted config path of the expression, used as the error key.

    Returns
    -------
    sympy.Expr
        Built only from ``make_symbols(names)``, exact numbers, ``pi``, ``E``,
        ``Add``/``Mul``/``Pow`` and the functions of :data:`ALLOWED_FUNCTIONS`.

    Raises
    ------
    ExpressionError
        If the text is not a string or number, cannot be parsed, uses anything
        outside the whitelist, or exceeds a size limit.
    ConfigError
        If ``names`` is invalid (see :func:`validate_names`).
    """
    names = validate_names(names, where=where)
    symbols = dict(zip(names, make_symbols(names), strict=True))
    if isinstance(text, numbers.Real) and not isinstance(text, bool):
        if isinstance(text, numbers.Integral):
            return parse_expression(str(int(text)), names, where=where)
        value = float(text)
        if not math.isfinite(value):
            raise ExpressionError(f"number {value!r} is not finite", key=where)
        return sympy.Rational(repr(value))
    if not isinstance(text, str):
        raise ExpressionError(
            f"expected an expression string, got {type(text).__name__}", key=where
        )
    if len(text) > MAX_TEXT_LENGTH:
        raise ExpressionError(
            f"expression is too long ({len(text)} characters, at most {MAX_TEXT_LENGTH})",
            key=where,
        )
    source = text.strip()
    if not source:
        raise ExpressionError("expression is empty", key=where)
    if "#" in source:
        raise ExpressionError("comments ('#') are not allowed in expressions", key=where)
    # YAML block scalars may span lines; an expression is one logical line.
    source = " ".join(source.splitlines())
    if _max_paren_depth(source) > MAX_DEPTH:
        raise ExpressionError(
            f"expression is nested too deeply (more than {MAX_DEPTH} levels)", key=where
        )
    try:
        tree = ast.parse(source, mode="eval")
    except SyntaxError as exc:
        reason = exc.msg or "invalid syntax"
        if exc.offset:
            reason += f" at column {exc.offset}"
        raise ExpressionError(
            f"could not parse expression {_snippet(source)!r}: {reason}", key=where
        ) from None
    except (ValueError, RecursionError, MemoryError) as exc:
        reason = str(exc) or type(exc).__name__
        if isinstance(exc, RecursionError):
            reason = "expression is nested too deeply"
        raise ExpressionError(
            f"could not parse expression {_snippet(source)!r}: {reason}", key=where
        ) from None
    count = sum(1 for node in ast.walk(tree.body) if isinstance(node, ast.expr))
    if count > MAX_NODES:
        raise ExpressionError(
            f"expression is too large ({count} nodes, at most {MAX_NODES})", key=where
        )
    _Checker(source, names, where).check(tree.body, 0, False)
    expr = _build(tree.body, symbols)
    _check_finite(expr, source, where)
    return expr


# ---------------------------------------------------------------------------
# numeric evaluation
# ---------------------------------------------------------------------------
#
# Numeric functions are made with ``sympy.lambdify``.  lambdify prints the sympy
# tree as Python source and compiles it; that is safe here because every tree
# passed to it was built by ``_build`` from a whitelisted syntax tree (or derived
# from such a tree by sympy differentiation, or checked by ``from_sympy``), so the
# printed code contains only the dummy argument names, numbers and calls of
# whitelisted math functions -- nothing from the config text is ever executed.
#
# Each expression gets two compiled functions: one for the ``math`` module, fed
# with Python floats (fastest for one point), and one for ``numpy`` used for
# batches and as a fallback when the ``math`` version raises (domain errors,
# overflow, division by zero), so that single points give the same inf/nan as
# batches do.

_FALLBACK_ERRORS = (ArithmeticError, ValueError, TypeError)


def _clean_derivative(expr: sympy.Expr) -> sympy.Expr:
    """Make a derivative printable and fast: drop Dirac deltas (zero almost
    everywhere), write Heaviside steps (from min/max) with sign."""
    if expr.has(sympy.DiracDelta):
        expr = expr.replace(sympy.DiracDelta, lambda *args: sympy.Integer(0))
    if expr.has(sympy.Heaviside):
        expr = expr.replace(sympy.Heaviside, lambda arg, *rest: (1 + sympy.sign(arg)) / 2)
    return expr


def _derivative(expr: sympy.Expr, sym: sympy.Symbol, where: str | None) -> sympy.Expr:
    d = _clean_derivative(sympy.diff(expr, sym))
    if d.has(sympy.Derivative, sympy.Subs):
        raise ExpressionError(f"could not differentiate {expr} with respect to {sym}", key=where)
    return d


def _gradient(
    expr: sympy.Expr, symbols: tuple[sympy.Symbol, ...], where: str | None
) -> tuple[sympy.Expr, ...]:
    """``tuple(_derivative(expr, s, where) for s in symbols)``, linear in the size of a sum.

    sympy differentiates a sum term by term, all of its terms for every symbol: a sum
    of ``k`` terms over ``n`` symbols costs ``n k`` term derivatives (a barrier over 200
    states, 40,000). A term without ``s`` among its free symbols has derivative 0, so
    each term is differentiated only with respect to its own symbols, and the sum of
    those derivatives is the same canonical ``Add`` as sympy's own result.
    """
    if not isinstance(expr, sympy.Add) or len(symbols) < 8:
        return tuple(_derivative(expr, s, where) for s in symbols)
    wanted = set(symbols)
    parts: dict[sympy.Symbol, list[sympy.Expr]] = {s: [] for s in symbols}
    for term in expr.args:
        for s in term.free_symbols & wanted:
            parts[s].append(term)
    out = []
    for s in symbols:
        d = _clean_derivative(sympy.Add(*[sympy.diff(t, s) for t in parts[s]]))
        if d.has(sympy.Derivative, sympy.Subs):
            raise ExpressionError(f"could not differentiate {expr} with respect to {s}", key=where)
        out.append(d)
    return tuple(out)


def _numpy_namespace() -> None:
    """Fill lambdify's numpy namespace as its ``from numpy import *`` would, but lazily.

    sympy builds the globals of every ``modules="numpy"`` function once per process by
    executing ``import numpy; from numpy import *; from numpy.linalg import *``. The
    star import touches every name of ``numpy.__all__``, and with numpy 2 that imports the
    submodules numpy loads on first access (``numpy.f2py``, ``numpy.testing``,
    ``numpy.ma``, ...): 45-130 ms of a command's start-up, for modules no generated
    function calls. Here the same names are bound to the same objects, in the same order
    (numpy, then numpy.linalg over it, then sympy's translations and ``Abs``), except those
    submodules while they are not loaded. A printed function is a call of numpy's
    functions, never of a submodule by a bare name, so it computes the same floats
    (``tests/test_startup_imports.py`` compares the namespaces object for object).
    """
    try:
        # the module (``sympy.utilities.lambdify`` as an attribute is the function)
        sympy_lambdify = importlib.import_module("sympy.utilities.lambdify")
        ns, default, translations, commands = sympy_lambdify.MODULES["numpy"]
    except (ImportError, AttributeError, KeyError, ValueError):  # another sympy: its way
        return
    if ns != default or commands != _NUMPY_COMMANDS:
        return  # already made, or made differently by this sympy
    import numpy.linalg

    loaded = vars(np)
    fill: dict[str, Any] = {"numpy": np}
    for name in np.__all__:
        if name not in loaded and importlib.util.find_spec(f"numpy.{name}") is not None:
            continue  # a submodule numpy would import on this first access
        fill[name] = getattr(np, name)
    for name in numpy.linalg.__all__:
        fill[name] = getattr(numpy.linalg, name)
    for sympyname, translation in translations.items():
        fill[sympyname] = fill[translation]
    fill.setdefault("Abs", abs)
    ns.update(fill)


_NUMPY_COMMANDS = ("import numpy; from numpy import *; from numpy.linalg import *",)


@functools.lru_cache(maxsize=512)
def _lambdify(
    symbols: tuple[sympy.Symbol, ...], exprs: tuple[sympy.Expr, ...], modules: str
) -> Callable[..., Any] | None:
    # Cached: a sweep rebuilds the same expressions for every case, and printing plus
    # compiling them is most of a short case's cost. The compiled functions are pure.
    # The arguments are renamed ``_sfx0, _sfx1, ...`` so that they never shadow module
    # names such as ``numpy``, in one pass over the trees (sympy's ``dummify`` makes one
    # pass per argument: quadratic in the number of states).
    if modules == "numpy":
        _numpy_namespace()
    args = tuple(sympy.Symbol(f"_sfx{i}") for i in range(len(symbols)))
    sub = dict(zip(symbols, args, strict=True))
    try:
        renamed = tuple(e.xreplace(sub) for e in exprs)
        return sympy.lambdify(args, renamed, modules=modules, dummify=False)
    except Exception:  # noqa: BLE001 - e.g. a function the math printer lacks
        if modules == "numpy":
            raise
        return None


class _Compiled:
    """Fast evaluation of a flat tuple of sympy expressions."""

    __slots__ = ("size", "n", "_math", "_np", "_all_const", "_const", "_sources")

    def __init__(self, symbols: tuple[sympy.Symbol, ...], exprs: tuple[sympy.Expr, ...]) -> None:
        self.size = len(exprs)
        self.n = len(symbols)
        self._np = _lambdify(symbols, exprs, "numpy")
        self._math = _lambdify(symbols, exprs, "math")
        self._all_const = all(not e.free_symbols for e in exprs)
        self._const = None
        if self._all_const:
            self._const = np.array([float(e) for e in exprs], dtype=float)
        self._sources: dict[str, Any] | None = None

    def entry(self) -> dict[str, Any] | None:
        """What :meth:`from_entry` rebuilds this from (the printed sources), or None."""
        fn_np = _function_entry(self._np, self.n)
        if fn_np is None:
            return None
        fn_math = None
        if self._math is not None:
            fn_math = _function_entry(self._math, self.n)
            if fn_math is None:
                return None
        const = None if self._const is None else [float(v) for v in self._const]
        return {"size": self.size, "const": const, "numpy": fn_np, "math": fn_math}

    @classmethod
    def from_entry(cls, data: Any, n: int, size: int) -> _Compiled:
        """The functions of a cache entry (checked; raises ``CacheFileError``)."""
        from .exprcache import CacheFileError, check_function

        if not isinstance(data, dict) or data.get("size") != size:
            raise CacheFileError("a function table of another size")
        const = data.get("const")
        if const is not None and not (
            isinstance(const, list)
            and len(const) == size
            and all(isinstance(v, float) for v in const)
        ):
            raise CacheFileError("the constant values are not floats")
        self = cls.__new__(cls)
        self.size, self.n = size, n
        self._np = _function_from_entry(data.get("numpy"), n, check_function)
        fm = data.get("math")
        self._math = None if fm is None else _function_from_entry(fm, n, check_function)
        self._all_const = const is not None
        self._const = None if const is None else np.array(const, dtype=float)
        self._sources = data
        return self

    def point(self, x: np.ndarray) -> np.ndarray:
        """Values at one point ``x`` (n,) as a new float array (size,)."""
        if self._const is not None:
            return self._const.copy()
        if self._math is not None:
            try:
                return np.array(self._math(*x.tolist()), dtype=float)
            except _FALLBACK_ERRORS:
                pass
        return np.array(self._np(*x), dtype=float)

    def scalar(self, x: np.ndarray) -> float:
        """Value of a one-entry tuple at ``x`` (n,)."""
        if self._const is not None:
            return float(self._const[0])
        if self._math is not None:
            try:
                return float(self._math(*x.tolist())[0])
            except _FALLBACK_ERRORS:
                pass
        return float(self._np(*x)[0])

    def batch(self, X: np.ndarray) -> np.ndarray:
        """Values at N points ``X`` (N, n) as an array (N, size)."""
        out = np.empty((X.shape[0], self.size), dtype=float)
        if self._const is not None:
            out[:] = self._const
            return out
        values = self._np(*X.T)
        for i, v in enumerate(values):
            out[:, i] = v  # constant entries broadcast
        return out


_LAMBDA_NAME = "_lambdifygenerated"


def _code_names(code: Any) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if hasattr(const, "co_names"):
            names |= _code_names(const)
    return names


def _function_entry(fn: Any, n: int) -> dict[str, Any] | None:
    """The source of a lambdified function and where each global it reads comes from.

    None when the source is not at hand or a global is not one the cache may bind (see
    :func:`safefilter.exprcache.check_function`, which is run on it here too, so that a
    stored entry is one a later run accepts).
    """
    import builtins
    import linecache

    from .exprcache import CacheFileError, check_function, provenance

    code = getattr(fn, "__code__", None)
    if code is None or fn.__name__ != _LAMBDA_NAME:
        return None
    cached = linecache.cache.get(code.co_filename)
    if not cached or not cached[2]:
        return None
    src = "".join(cached[2])
    names: dict[str, list[str]] = {}
    for name in sorted(_code_names(code)):
        if name in fn.__globals__:
            obj = fn.__globals__[name]
        elif hasattr(builtins, name):
            obj = getattr(builtins, name)
        else:
            return None
        where = provenance(obj, name)
        if where is None:
            return None
        names[name] = list(where)
    try:
        check_function(src, _LAMBDA_NAME, n, names)
    except CacheFileError:
        return None
    return {"src": src, "names": names}


def _function_from_entry(data: Any, n: int, check: Callable[..., Any]) -> Callable[..., Any]:
    from .exprcache import CacheFileError

    if not isinstance(data, dict):
        raise CacheFileError("a function entry is not a table")
    return check(data.get("src"), _LAMBDA_NAME, n, data.get("names"))["fn"]


class TreeRef:
    """One sympy tree of an expression, known by a digest, built only when asked for.

    The generated code (:func:`python_lines`, :mod:`safefilter.codegen`) needs of a tree
    only its identity (``id``: the SHA-256 of ``sympy.srepr``, equal for equal trees)
    and whether it is the number 0 or 1 (``zero``, ``one``: ``tree == 0``, ``tree ==
    1``); an expression read from the disk cache has them without sympy, and ``tree``
    builds the tree from the expression's text on first use.
    """

    __slots__ = ("_tree", "_make", "_id", "_zero", "_one")

    def __init__(
        self,
        tree: Any = None,
        *,
        make: Callable[[], Any] | None = None,
        id: str | None = None,  # noqa: A002 - the digest
        zero: bool | None = None,
        one: bool | None = None,
    ) -> None:
        self._tree, self._make = tree, make
        self._id, self._zero, self._one = id, zero, one

    @property
    def tree(self) -> sympy.Expr:
        if self._tree is None:
            assert self._make is not None
            self._tree = self._make()
            self._make = None
        return self._tree

    @property
    def id(self) -> str:  # noqa: A003
        if self._id is None:
            import hashlib

            self._id = hashlib.sha256(sympy.srepr(self.tree).encode("utf-8")).hexdigest()
        return self._id

    @property
    def zero(self) -> bool:
        if self._zero is None:
            self._zero = bool(self.tree == 0)
        return self._zero

    @property
    def one(self) -> bool:
        if self._one is None:
            self._one = bool(self.tree == 1)
        return self._one

    def entry(self) -> list[Any]:
        return [self.id, self.zero, self.one]

    @classmethod
    def from_entry(cls, data: Any, make: Callable[[], Any]) -> TreeRef:
        from .exprcache import CacheFileError

        if not (
            isinstance(data, list)
            and len(data) == 3
            and isinstance(data[0], str)
            and len(data[0]) == 64
            and all(c in "0123456789abcdef" for c in data[0])
            and isinstance(data[1], bool)
            and isinstance(data[2], bool)
        ):
            raise CacheFileError("a tree reference is not a digest and two flags")
        return cls(make=make, id=data[0], zero=data[1], one=data[2])

    def __repr__(self) -> str:
        return f"TreeRef({self._id or '?'})"


def _text_key(text: Any) -> list[str] | None:
    """A JSON key of one expression text (None: not a text or number, never cached)."""
    if isinstance(text, str):
        return ["s", text]
    if isinstance(text, bool) or not isinstance(text, numbers.Real):
        return None
    if isinstance(text, numbers.Integral):
        return ["i", str(int(text))]
    return ["f", repr(float(text))]


#: warm objects of this process by key (a sweep builds the same texts for every case)
_WARM: dict[str, Any] = {}


def _warm_lookup(kind: str, texts: Any, names: tuple[str, ...]) -> tuple[str | None, Any]:
    """``(key, entry)``: the disk cache's entry of these texts (None: not cached)."""
    from . import exprcache

    if not exprcache.enabled():
        return None, None
    key = exprcache.make_key(kind, [texts, list(names)])
    if key in _WARM:
        return key, None
    return key, exprcache.load(key, kind)


def _warm_state(key: str | None, entry: Any, build: Callable[[Any], Any]) -> Any:
    """The state of a warm object: this process's, or ``build(entry)`` (None: cold)."""
    if key is None:
        return None
    state = _WARM.get(key)
    if state is not None or entry is None:
        return state
    from .exprcache import CacheFileError

    try:
        state = build(entry)
    except CacheFileError as err:
        _warm_failed(key, err)
        return None
    _WARM[key] = state
    return state


def _warm_failed(key: str, err: Exception) -> None:
    import warnings

    from .errors import SafeFilterWarning
    from .exprcache import _path

    warnings.warn(
        f"ignoring the expression cache file {_path(key)} ({err}); rebuilding it",
        SafeFilterWarning,
        stacklevel=4,
    )


def _warm_store(key: str | None, kind: str, data: dict[str, Any] | None) -> None:
    if key is None or data is None:
        return
    from . import exprcache

    exprcache.store(key, kind, data)


def _as_point(x: Any, n: int) -> np.ndarray:
    if type(x) is not np.ndarray or x.dtype != np.float64:
        x = np.asarray(x, dtype=float)
    if x.shape != (n,):
        raise ShapeError(f"x has shape {x.shape}, expected ({n},)")
    return x


def _as_batch(X: Any, n: int) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != n:
        raise ShapeError(f"X has shape {X.shape}, expected (N, {n})")
    return X


def _check_from_sympy(
    expr: Any, symbols: tuple[sympy.Symbol, ...], where: str | None
) -> sympy.Expr:
    # never sympify here: sympify of a string evaluates it
    if isinstance(expr, numbers.Integral) and not isinstance(expr, bool):
        expr = sympy.Integer(int(expr))
    elif isinstance(expr, float):
        if not math.isfinite(expr):
            raise ExpressionError(f"number {expr!r} is not finite", key=where)
        expr = sympy.Rational(repr(expr))
    if not isinstance(expr, sympy.Expr):
        raise ExpressionError(f"expected a sympy expression, got {type(expr).__name__}", key=where)
    unknown = expr.free_symbols - set(symbols)
    if unknown:
        declared = ", ".join(str(s) for s in symbols) or "(none)"
        raise ExpressionError(
            f"unknown symbols {', '.join(sorted(map(str, unknown)))}; declared names: {declared}"
            " (use make_symbols(names) to build expressions)",
            key=where,
        )
    _check_finite(expr, str(expr), where)
    return expr


def _entry_key(where: str | None, *index: int) -> str:
    return (where or "") + "".join(f"[{i}]" for i in index)


def _check_list(value: Any, what: str, where: str | None) -> Sequence[Any]:
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
        raise ConfigError(f"expected a list of {what}, got {type(value).__name__}", key=where)
    if len(value) == 0:
        raise ConfigError(f"expected a non-empty list of {what}, got an empty list", key=where)
    return value


def _scalar_state(data: Any, text: Any, names: tuple[str, ...]) -> tuple:
    """The state of a ScalarExpression from its cache entry (raises ``CacheFileError``)."""
    from .exprcache import CacheFileError

    n = len(names)
    refs = data.get("refs")
    if not (isinstance(refs, list) and len(refs) == 2 and isinstance(refs[1], list)):
        raise CacheFileError("the tree references are not a value and a gradient")
    if len(refs[1]) != n:
        raise CacheFileError("a gradient of another length")
    made: list[Any] = []

    def expr() -> sympy.Expr:
        return parse_expression(text, names)

    def gradient(i: int) -> Callable[[], sympy.Expr]:
        def make() -> sympy.Expr:
            if not made:
                made.append(_gradient(ref.tree, make_symbols(names), None))
            return made[0][i]

        return make

    ref = TreeRef.from_entry(refs[0], expr)
    grefs = tuple(TreeRef.from_entry(r, gradient(i)) for i, r in enumerate(refs[1]))
    value = _Compiled.from_entry(data.get("value"), n, 1)
    grad = _Compiled.from_entry(data.get("gradient"), n, n)
    free = data.get("free")
    if not (isinstance(free, list) and set(free) <= set(names) and free == sorted(set(free))):
        raise CacheFileError("the free names are not sorted state names")
    return ref, grefs, value, grad, tuple(free)


def _vector_state(data: Any, texts: Any, names: tuple[str, ...]) -> tuple:
    """The state of a VectorExpression from its cache entry (raises ``CacheFileError``)."""
    from .exprcache import CacheFileError

    refs = data.get("refs")
    if not isinstance(refs, list) or len(refs) != len(texts):
        raise CacheFileError("the tree references are not one per entry")

    def entry(i: int) -> Callable[[], sympy.Expr]:
        return lambda: _parse_entry(texts[i], names, None)

    trefs = tuple(TreeRef.from_entry(r, entry(i)) for i, r in enumerate(refs))
    return trefs, _Compiled.from_entry(data.get("value"), len(names), len(texts))


def _matrix_state(data: Any, rows: Any, names: tuple[str, ...]) -> tuple:
    """The state of a MatrixExpression from its cache entry (raises ``CacheFileError``)."""
    from .exprcache import CacheFileError

    refs = data.get("refs")
    if not (
        isinstance(refs, list)
        and len(refs) == len(rows)
        and all(isinstance(r, list) and len(r) == len(row) for r, row in zip(refs, rows))
    ):
        raise CacheFileError("the tree references do not have the matrix's shape")

    def entry(i: int, j: int) -> Callable[[], sympy.Expr]:
        return lambda: _parse_entry(rows[i][j], names, None)

    trefs = tuple(
        tuple(TreeRef.from_entry(r, entry(i, j)) for j, r in enumerate(row))
        for i, row in enumerate(refs)
    )
    size = sum(len(row) for row in rows)
    return trefs, _Compiled.from_entry(data.get("value"), len(names), size)


class ScalarExpression:
    """A scalar function of the state, e.g. a barrier ``h(x)``.

    Parameters
    ----------
    text : str or int or float
        Expression text, see :func:`parse_expression`.
    names : sequence of str, length n
        State names, in the order of the entries of ``x``.
    where : str, optional
        Dotted config path, used as the error key.

    Attributes
    ----------
    expr : sympy.Expr
        The parsed expression.
    names : tuple of str, length n
    symbols : tuple of sympy.Symbol, length n
    text : str
    gradient_exprs : tuple of sympy.Expr, length n
        ``d expr / d x_i``.
    ref, gradient_refs : TreeRef, tuple of TreeRef
        The same trees by reference (what the generated code needs, without sympy).
    free_names : tuple of str
        The names ``expr`` depends on, sorted.
    hessian_exprs : tuple of tuple of sympy.Expr, shape (n, n)
        Second derivatives; built on first use.
    """

    def __init__(
        self, text: str | int | float, names: Sequence[str], *, where: str | None = None
    ) -> None:
        names = validate_names(names, where=where)
        tk = _text_key(text)
        key, entry = _warm_lookup("scalar", tk, names) if tk is not None else (None, None)
        state = _warm_state(key, entry, lambda d: _scalar_state(d, text, names))
        if state is not None:
            self._setup_state(state, names, str(text), where)
            return
        expr = parse_expression(text, names, where=where)
        self._setup(expr, names, str(text), where)
        _warm_store(key, "scalar", self._entry())

    @classmethod
    def from_sympy(
        cls,
        expr: sympy.Expr,
        names: Sequence[str],
        *,
        text: str | None = None,
        where: str | None = None,
    ) -> ScalarExpression:
        """Wrap a sympy expression built from this module's expressions.

        Parameters
        ----------
        expr : sympy.Expr
            Must only contain symbols of ``make_symbols(names)``, e.g. a Lie
            derivative ``sum(g * f for g, f in zip(h.gradient_exprs, f.exprs))``.
        names : sequence of str, length n
        text : str, optional
            Description; defaults to ``str(expr)``.
        where : str, optional
            Error key.
        """
        names = validate_names(names, where=where)
        expr = _check_from_sympy(expr, make_symbols(names), where)
        self = cls.__new__(cls)
        self._setup(expr, names, text if text is not None else str(expr), where)
        return self

    def _setup(
        self, expr: sympy.Expr, names: tuple[str, ...], text: str, where: str | None
    ) -> None:
        symbols = make_symbols(names)
        gradient = _gradient(expr, symbols, where)
        state = (
            TreeRef(expr),
            tuple(TreeRef(d) for d in gradient),
            _Compiled(symbols, (expr,)),
            _Compiled(symbols, gradient),
            None,
        )
        self._setup_state(state, names, text, where)
        self._symbols = symbols

    def _setup_state(self, state: tuple, names: tuple[str, ...], text: str, where: str | None):
        self.ref, self.gradient_refs, self._value, self._gradient, self._free = state
        self.names = names
        self._symbols: tuple[sympy.Symbol, ...] | None = None
        self.text = text
        self.where = where
        self.n = len(names)
        self._hessian: _Compiled | None = None
        self._hessian_exprs: tuple[tuple[sympy.Expr, ...], ...] | None = None

    def _entry(self) -> dict[str, Any] | None:
        value, gradient = self._value.entry(), self._gradient.entry()
        if value is None or gradient is None:
            return None
        refs = [self.ref.entry(), [r.entry() for r in self.gradient_refs]]
        return {"value": value, "gradient": gradient, "refs": refs, "free": list(self.free_names)}

    @property
    def free_names(self) -> tuple[str, ...]:
        """The names the expression depends on (``free_names(expr)``), sorted."""
        if self._free is None:
            self._free = free_names(self.expr)
        return self._free

    @property
    def expr(self) -> sympy.Expr:
        return self.ref.tree

    @property
    def gradient_exprs(self) -> tuple[sympy.Expr, ...]:
        return tuple(r.tree for r in self.gradient_refs)

    @property
    def symbols(self) -> tuple[sympy.Symbol, ...]:
        if self._symbols is None:
            self._symbols = make_symbols(self.names)
        return self._symbols

    @property
    def hessian_exprs(self) -> tuple[tuple[sympy.Expr, ...], ...]:
        if self._hessian_exprs is None:
            self._hessian_exprs = tuple(
                tuple(_derivative(g, s, self.where) for s in self.symbols)
                for g in self.gradient_exprs
            )
        return self._hessian_exprs

    def __call__(self, x: np.ndarray) -> float:
        """Value at ``x``.

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        float
        """
        return self._value.scalar(_as_point(x, self.n))

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """Gradient at ``x``.

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (n,)
        """
        return self._gradient.point(_as_point(x, self.n))

    def hessian(self, x: np.ndarray) -> np.ndarray:
        """Hessian at ``x``.

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (n, n)
        """
        if self._hessian is None:
            flat = tuple(e for row in self.hessian_exprs for e in row)
            self._hessian = _Compiled(self.symbols, flat)
        return self._hessian.point(_as_point(x, self.n)).reshape(self.n, self.n)

    def batch(self, X: np.ndarray) -> np.ndarray:
        """Values at many points.

        Parameters
        ----------
        X : ndarray, shape (N, n)

        Returns
        -------
        ndarray, shape (N,)
        """
        return self._value.batch(_as_batch(X, self.n))[:, 0]

    def gradient_batch(self, X: np.ndarray) -> np.ndarray:
        """Gradients at many points.

        Parameters
        ----------
        X : ndarray, shape (N, n)

        Returns
        -------
        ndarray, shape (N, n)
        """
        return self._gradient.batch(_as_batch(X, self.n))

    def __repr__(self) -> str:
        return f"ScalarExpression({self.text!r}, names={self.names!r})"


class VectorExpression:
    """A vector function of the state, e.g. a drift ``f(x)`` or ``k_nom(x)``.

    Parameters
    ----------
    texts : sequence of (str or int or float), length k
        One expression per entry.
    names : sequence of str, length n
    where : str, optional
        Dotted config path; entry ``i`` reports errors as ``f"{where}[{i}]"``.

    Attributes
    ----------
    exprs : tuple of sympy.Expr, length k
    refs : tuple of TreeRef, length k
        The same trees by reference (what the generated code needs, without sympy).
    names : tuple of str, length n
    symbols : tuple of sympy.Symbol, length n
    texts : tuple of str, length k
    jacobian_exprs : tuple of tuple of sympy.Expr, shape (k, n)
    size : int
        k.
    """

    def __init__(
        self, texts: Sequence[str | int | float], names: Sequence[str], *, where: str | None = None
    ) -> None:
        texts = tuple(_check_list(texts, "expressions", where))
        names = validate_names(names, where=where)
        tks = [_text_key(t) for t in texts]
        key, entry = (None, None) if None in tks else _warm_lookup("vector", tks, names)
        state = _warm_state(key, entry, lambda d: _vector_state(d, texts, names))
        if state is not None:
            self._setup_state(state, names, tuple(str(t) for t in texts), where)
            return
        exprs = tuple(_parse_entry(t, names, _entry_key(where, i)) for i, t in enumerate(texts))
        self._setup(exprs, names, tuple(str(t) for t in texts), where)
        _warm_store(key, "vector", self._entry())

    @classmethod
    def from_sympy(
        cls, exprs: Sequence[sympy.Expr], names: Sequence[str], *, where: str | None = None
    ) -> VectorExpression:
        """Wrap sympy expressions built from this module's expressions.

        Parameters
        ----------
        exprs : sequence of sympy.Expr, length k
        names : sequence of str, length n
        where : str, optional
        """
        exprs = _check_list(exprs, "expressions", where)
        names = validate_names(names, where=where)
        symbols = make_symbols(names)
        checked = tuple(
            _check_from_sympy(e, symbols, _entry_key(where, i)) for i, e in enumerate(exprs)
        )
        self = cls.__new__(cls)
        self._setup(checked, names, tuple(str(e) for e in checked), where)
        return self

    def _setup(
        self,
        exprs: tuple[sympy.Expr, ...],
        names: tuple[str, ...],
        texts: tuple[str, ...],
        where: str | None,
    ) -> None:
        symbols = make_symbols(names)
        state = (tuple(TreeRef(e) for e in exprs), _Compiled(symbols, exprs))
        self._setup_state(state, names, texts, where)
        self._symbols = symbols

    def _setup_state(
        self, state: tuple, names: tuple[str, ...], texts: tuple[str, ...], where: str | None
    ) -> None:
        self.refs, self._value = state
        self.names = names
        self._symbols: tuple[sympy.Symbol, ...] | None = None
        self.texts = texts
        self.where = where
        self.n = len(names)
        self.size = len(self.refs)
        self._jacobian: _Compiled | None = None
        self._jacobian_exprs: tuple[tuple[sympy.Expr, ...], ...] | None = None

    def _entry(self) -> dict[str, Any] | None:
        value = self._value.entry()
        if value is None:
            return None
        return {"value": value, "refs": [r.entry() for r in self.refs]}

    @property
    def exprs(self) -> tuple[sympy.Expr, ...]:
        return tuple(r.tree for r in self.refs)

    @property
    def symbols(self) -> tuple[sympy.Symbol, ...]:
        if self._symbols is None:
            self._symbols = make_symbols(self.names)
        return self._symbols

    @property
    def jacobian_exprs(self) -> tuple[tuple[sympy.Expr, ...], ...]:
        if self._jacobian_exprs is None:
            self._jacobian_exprs = tuple(
                tuple(_derivative(e, s, _entry_key(self.where, i)) for s in self.symbols)
                for i, e in enumerate(self.exprs)
            )
        return self._jacobian_exprs

    def __len__(self) -> int:
        return self.size

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Value at ``x``.

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (k,), float64
        """
        return self._value.point(_as_point(x, self.n))

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Jacobian at ``x``.

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (k, n)
        """
        if self._jacobian is None:
            flat = tuple(e for row in self.jacobian_exprs for e in row)
            self._jacobian = _Compiled(self.symbols, flat)
        return self._jacobian.point(_as_point(x, self.n)).reshape(self.size, self.n)

    def batch(self, X: np.ndarray) -> np.ndarray:
        """Values at many points.

        Parameters
        ----------
        X : ndarray, shape (N, n)

        Returns
        -------
        ndarray, shape (N, k)
        """
        return self._value.batch(_as_batch(X, self.n))

    def __repr__(self) -> str:
        return f"VectorExpression({list(self.texts)!r}, names={self.names!r})"


class MatrixExpression:
    """A matrix function of the state, e.g. an input matrix ``g(x)``.

    Parameters
    ----------
    rows : sequence of sequence of (str or int or float), shape (r, c)
        The entries, row by row; every row must have the same length.
    names : sequence of str, length n
    where : str, optional
        Dotted config path; entry ``(i, j)`` reports errors as
        ``f"{where}[{i}][{j}]"``.

    Attributes
    ----------
    exprs : tuple of tuple of sympy.Expr, shape (r, c)
    refs : tuple of tuple of TreeRef, shape (r, c)
        The same trees by reference.
    names : tuple of str, length n
    symbols : tuple of sympy.Symbol, length n
    shape : tuple of int
        ``(r, c)``.
    """

    def __init__(
        self,
        rows: Sequence[Sequence[str | int | float]],
        names: Sequence[str],
        *,
        where: str | None = None,
    ) -> None:
        rows = _check_list(rows, "matrix rows", where)
        names = validate_names(names, where=where)
        width: int | None = None
        for i, row in enumerate(rows):
            if isinstance(row, (str, bytes)) or not isinstance(row, (list, tuple)):
                raise ConfigError(
                    f"row {i} must be a list of entries, got {type(row).__name__} "
                    "(write a one-column matrix as [[a], [b], ...])",
                    key=_entry_key(where, i),
                )
            if width is None:
                width = len(row)
                if width == 0:
                    raise ConfigError(f"row {i} is empty", key=_entry_key(where, i))
            elif len(row) != width:
                raise ConfigError(
                    f"row {i} has {len(row)} entries but row 0 has {width}; "
                    "all rows must have the same length",
                    key=_entry_key(where, i),
                )
        assert width is not None
        rows = tuple(tuple(row) for row in rows)
        self.texts = tuple(tuple(str(t) for t in row) for row in rows)
        self.names = names
        self._symbols: tuple[sympy.Symbol, ...] | None = None
        self.where = where
        self.n = len(names)
        self.shape: tuple[int, int] = (len(rows), width)
        tks = [[_text_key(t) for t in row] for row in rows]
        bad = any(None in row for row in tks)
        key, entry = (None, None) if bad else _warm_lookup("matrix", tks, names)
        state = _warm_state(key, entry, lambda d: _matrix_state(d, rows, names))
        if state is not None:
            self.refs, self._value = state
            return
        exprs = tuple(
            tuple(_parse_entry(t, names, _entry_key(where, i, j)) for j, t in enumerate(row))
            for i, row in enumerate(rows)
        )
        self.refs = tuple(tuple(TreeRef(e) for e in row) for row in exprs)
        self._value = _Compiled(self.symbols, tuple(e for row in exprs for e in row))
        value = self._value.entry()
        if value is not None:
            refs = [[r.entry() for r in row] for row in self.refs]
            _warm_store(key, "matrix", {"value": value, "refs": refs})

    @property
    def exprs(self) -> tuple[tuple[sympy.Expr, ...], ...]:
        return tuple(tuple(r.tree for r in row) for row in self.refs)

    @property
    def symbols(self) -> tuple[sympy.Symbol, ...]:
        if self._symbols is None:
            self._symbols = make_symbols(self.names)
        return self._symbols

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Value at ``x``.

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (r, c), float64
        """
        return self._value.point(_as_point(x, self.n)).reshape(self.shape)

    def batch(self, X: np.ndarray) -> np.ndarray:
        """Values at many points.

        Parameters
        ----------
        X : ndarray, shape (N, n)

        Returns
        -------
        ndarray, shape (N, r, c)
        """
        X = _as_batch(X, self.n)
        return self._value.batch(X).reshape(X.shape[0], *self.shape)

    def __repr__(self) -> str:
        return f"MatrixExpression({[list(r) for r in self.texts]!r}, names={self.names!r})"


# ---------------------------------------------------------------------------
# straight-line Python source (the simulator's fast path)
# ---------------------------------------------------------------------------


def python_lines(
    exprs: Sequence[sympy.Expr],
    symbols: Sequence[sympy.Symbol],
    args: Sequence[str],
    outs: Sequence[str],
    *,
    prefix: str = "_c",
) -> list[str]:
    """Assignment lines computing ``exprs`` from plain float variables.

    The trees are printed by the printer ``sympy.lambdify`` uses for the ``math``
    module, after common-subexpression elimination, so the code is as safe as the
    lambdified functions (see the comment above :class:`_Compiled`): it contains only
    the variable names given here, numbers and calls of whitelisted math functions.
    It is meant to be compiled with the ``math`` module's names in scope.

    Parameters
    ----------
    exprs : sequence of (sympy.Expr or TreeRef), length k
        Trees over ``symbols`` (e.g. ``VectorExpression.exprs``), or references to them
        (``VectorExpression.refs``): with references only, the lines are read from the
        disk cache (:mod:`safefilter.exprcache`) when they are there, without sympy.
    symbols : sequence of (sympy.Symbol or str), length n
        The trees' state symbols, in state order (names: those of :func:`make_symbols`).
    args : sequence of str, length n
        Python names holding the state entries.
    outs : sequence of str, length k
        Python names to assign the values to.
    prefix : str
        Prefix of the temporaries (make it unique within one generated function).

    Returns
    -------
    list of str
        Lines ``name = code``, temporaries first.
    """
    exprs, args, outs = tuple(exprs), tuple(args), tuple(outs)
    refs = all(isinstance(e, TreeRef) for e in exprs)
    sym_keys = _symbol_keys(symbols)
    key = None
    if refs and sym_keys is not None:
        from . import exprcache

        if exprcache.enabled():
            payload = [[e.id for e in exprs], sym_keys, list(args), list(outs), prefix]
            key = exprcache.make_key("lines", payload)
            lines = _LINES.get(key)
            if lines is None:
                lines = _lines_from_cache(key, args, outs, prefix)
            if lines is not None:
                return list(lines)
    trees = tuple(e.tree if isinstance(e, TreeRef) else e for e in exprs)
    syms = tuple(make_symbols([s])[0] if isinstance(s, str) else s for s in symbols)
    lines = _python_lines(trees, syms, args, outs, prefix)
    if key is not None:
        from . import exprcache

        _LINES[key] = lines
        try:  # (stored only where a later run accepts it: no warning on every run)
            exprcache.check_lines(list(lines), args, outs, prefix)
        except exprcache.CacheFileError:
            return list(lines)
        exprcache.store(key, "lines", {"lines": list(lines)})
    return list(lines)


#: python_lines results of this process by cache key
_LINES: dict[str, tuple[str, ...]] = {}


def _symbol_keys(symbols: Sequence[Any]) -> list[str] | None:
    """The names of ``symbols`` (names, or the symbols of :func:`make_symbols`), else None."""
    out = []
    for s in symbols:
        if isinstance(s, str):
            if not s.isidentifier():
                return None
            out.append(s)
        elif isinstance(s, sympy.Symbol) and s == make_symbols([s.name])[0]:
            out.append(s.name)
        else:
            return None
    return out


def _lines_from_cache(
    key: str, args: tuple[str, ...], outs: tuple[str, ...], prefix: str
) -> tuple[str, ...] | None:
    from . import exprcache

    data = exprcache.load(key, "lines")
    if data is None:
        return None
    try:
        lines = exprcache.check_lines(data.get("lines"), args, outs, prefix)
    except exprcache.CacheFileError as err:
        _warm_failed(key, err)
        return None
    _LINES[key] = lines
    return lines


@functools.lru_cache(maxsize=1024)
def _python_lines(
    exprs: tuple[sympy.Expr, ...],
    symbols: tuple[sympy.Symbol, ...],
    args: tuple[str, ...],
    outs: tuple[str, ...],
    prefix: str,
) -> tuple[str, ...]:
    if len(symbols) != len(args) or len(exprs) != len(outs):
        raise ValueError("python_lines: symbols/args or exprs/outs lengths differ")
    for name in (*args, *outs):
        if not name.isidentifier() or keyword.iskeyword(name):
            raise ValueError(f"python_lines: {name!r} is not a Python identifier")
    for e in exprs:  # never sympify: sympify of a string evaluates it
        if not isinstance(e, sympy.Basic):
            raise ExpressionError(f"python_lines: expected sympy trees, got {type(e).__name__}")
    mapping = {s: sympy.Symbol(a) for s, a in zip(symbols, args, strict=False)}
    trees = [e.xreplace(mapping) for e in exprs]
    temps, reduced = sympy.cse(trees, symbols=sympy.numbered_symbols(prefix))
    # more temporaries, for min/max (see _line_printer): the numbers after cse's, none
    # of them a name already used
    used = {str(t) for t, _ in temps} | set(args) | set(outs)
    used |= {s.name for t in trees for s in t.free_symbols}
    fresh = (f"{prefix}{i}" for i in itertools.count(len(temps)) if f"{prefix}{i}" not in used)
    hoisted: list[str] = []

    def emit(code: str) -> str:
        name = next(fresh)
        hoisted.append(f"{name} = {code}")
        return name

    printer = _line_printer()(emit)
    lines = []
    for t, v in temps:
        code = printer.doprint(v)
        lines += hoisted
        hoisted.clear()
        lines.append(f"{t} = {code}")
    # the outputs last (exprcache.check_lines): their temporaries before the first
    out_lines = []
    for name, tree in zip(outs, reduced, strict=False):
        code = printer.doprint(tree)
        if tree.is_number:
            code = repr(float(tree))
            del hoisted[:]  # (nothing of the tree is printed)
        lines += hoisted
        hoisted.clear()
        out_lines.append(f"{name} = {code}")
    lines += out_lines
    return tuple(lines)


#: a number or a name, printed as it is inside a conditional (else in parentheses)
_PLAIN_ATOM = re.compile(r"-?[A-Za-z0-9_.]+\Z")


@functools.lru_cache(maxsize=1)
def _line_printer() -> Callable[[Callable[[str], str]], Any]:
    """The printer class of :func:`python_lines`: ``cls(emit)``, ``emit(code) -> name``
    the callback that assigns ``code`` to a new temporary and returns its name.

    It is the printer ``sympy.lambdify`` uses for ``math`` (``PythonCodePrinter``) with
    two changes, which keep every value and type the code computes:

    - integer powers as products or ``pow`` (see ``_print_Pow``);
    - ``Min`` and ``Max`` as conditionals instead of calls of the builtins, ~15x
      faster in CPython: ``max(a, b)`` is ``b if b > a else a`` and ``min(a, b)`` is
      ``b if b < a else a``, which is what the builtins compute (their loop keeps the
      first argument unless a later one compares greater, resp. less), so NaN, ties
      (``max(0.0, -0.0)`` is ``0.0``), infinities and the type of the result (an
      ``int`` argument returned as it is) are theirs; more arguments fold left to
      right, as the builtins' loop. An argument that is not a symbol or a number is
      assigned to a temporary first (``emit``), so that it is computed once, before the
      comparison, in the builtins' order (its first argument first). Inside a
      ``Piecewise``, ``and`` or ``or``, which Python evaluates lazily, the builtins are
      printed as before, so that nothing is computed that the lines did not compute.
      The lines compute the same operations on the same numbers, so they give the same
      values and raise where they raised; where two parts of one line fail (``sin(inf)``
      and an overflow) the error raised first may be the other one (an
      ``ArithmeticError``, ``ValueError`` or ``TypeError``, which every caller of the
      generated code catches alike).
    """
    from sympy.printing.pycode import PythonCodePrinter

    class _Printer(PythonCodePrinter):
        def __init__(self, emit: Callable[[str], str]) -> None:
            super().__init__(
                {"fully_qualified_modules": False, "inline": True, "allow_unknown_functions": False}
            )
            self._emit = emit
            self._lazy = 0

        def _print_Pow(self, expr, rational=False):
            # Integer powers written so that CPython and numba compute the same float:
            # b**2 as b*b (numba multiplies; CPython's pow() does not always round the
            # same), other integers as math.pow(b, n) (libm's pow in both, where numba
            # would multiply n times). Other exponents: as sympy prints them.
            e = expr.exp
            if e.is_Integer and e != 1 and e != 0:
                b = self._print(expr.base)
                if not expr.base.is_Symbol:
                    b = f"({b})"
                return f"({b}*{b})" if e == 2 else f"pow({b}, {float(e)!r})"
            return super()._print_Pow(expr, rational=rational)

        def _minmax(self, expr, op: str, builtin: Callable[[Any], str]) -> str:
            if self._lazy:
                return builtin(expr)
            args = []
            for a in expr.args:
                code = self._print(a)
                if not a.is_Atom:
                    code = self._emit(code)
                elif not _PLAIN_ATOM.match(code):
                    code = f"({code})"
                args.append(code)
            acc = args[0]
            for i, b in enumerate(args[1:], 2):
                text = f"({b} if {b} {op} {acc} else {acc})"
                acc = text if i == len(args) else self._emit(text)
            return acc

        def _print_Max(self, expr):
            return self._minmax(expr, ">", super()._print_Max)

        def _print_Min(self, expr):
            return self._minmax(expr, "<", super()._print_Min)

        def _lazily(self, method: Callable[[Any], str], expr) -> str:
            self._lazy += 1
            try:
                return method(expr)
            finally:
                self._lazy -= 1

        def _print_Piecewise(self, expr):
            return self._lazily(super()._print_Piecewise, expr)

        def _print_And(self, expr):
            return self._lazily(super()._print_And, expr)

        def _print_Or(self, expr):
            return self._lazily(super()._print_Or, expr)

    return _Printer

"""Tests of safefilter.expressions: values, derivatives, shapes and the whitelist."""

from __future__ import annotations

import math
import os
import uuid

import numpy as np
import pytest
import sympy

from safefilter.errors import ConfigError, ExpressionError, ShapeError
from safefilter.expressions import (
    ALLOWED_FUNCTIONS,
    MatrixExpression,
    ScalarExpression,
    VectorExpression,
    free_names,
    make_symbols,
    parse_expression,
    validate_names,
)

NAMES = ["x1", "x2"]

# ---------------------------------------------------------------------------
# values and derivatives
# ---------------------------------------------------------------------------


def test_scalar_value_gradient_hessian():
    h = ScalarExpression("1 - x1**2 - x2**2", NAMES)
    x = np.array([0.5, 0.0])
    assert h(x) == pytest.approx(0.75)
    assert isinstance(h(x), float)
    np.testing.assert_allclose(h.gradient(x), [-1.0, 0.0])
    np.testing.assert_allclose(h.hessian(x), [[-2.0, 0.0], [0.0, -2.0]])
    assert h.gradient(x).shape == (2,)
    assert h.hessian(x).shape == (2, 2)
    assert h.names == ("x1", "x2")
    assert h.text == "1 - x1**2 - x2**2"


def test_scalar_trig_and_mixed_terms():
    h = ScalarExpression("sin(x1)*x2 + exp(x2) - atan2(x2, x1)", NAMES)
    x1, x2 = 0.3, -0.7
    x = np.array([x1, x2])
    r2 = x1**2 + x2**2
    assert h(x) == pytest.approx(math.sin(x1) * x2 + math.exp(x2) - math.atan2(x2, x1))
    np.testing.assert_allclose(
        h.gradient(x),
        [math.cos(x1) * x2 + x2 / r2, math.sin(x1) + math.exp(x2) - x1 / r2],
    )
    hess = h.hessian(x)
    np.testing.assert_allclose(hess, hess.T)
    assert hess[0, 1] == pytest.approx(math.cos(x1) + (x1**2 - x2**2) / r2**2)


def test_constants_and_literals():
    h = ScalarExpression("pi*x1 + e + 0.1 + 2**0.5 + abs(-3) + sign(x2)", NAMES)
    x = np.array([1.0, -2.0])
    assert h(x) == pytest.approx(math.pi + math.e + 0.1 + math.sqrt(2) + 3 - 1)
    # float literals are exact decimals, not 15-digit floats
    assert parse_expression("0.1234567890123456", []) == sympy.Rational("0.1234567890123456")
    assert ScalarExpression("0.1234567890123456*x1", NAMES)(np.array([1.0, 0.0])) == (
        0.1234567890123456
    )


def test_min_max_and_their_gradients():
    h = ScalarExpression("max(x1, x2, 0) - min(x1, 2)", NAMES)
    assert h(np.array([3.0, 1.0])) == pytest.approx(3.0 - 2.0)
    np.testing.assert_allclose(h.gradient(np.array([3.0, 1.0])), [1.0, 0.0])
    np.testing.assert_allclose(h.gradient(np.array([1.0, 3.0])), [-1.0, 1.0])
    np.testing.assert_allclose(h.hessian(np.array([1.0, 3.0])), np.zeros((2, 2)))


def test_abs_gradient_and_hessian_are_numeric():
    h = ScalarExpression("abs(x1) + x2", NAMES)
    np.testing.assert_allclose(h.gradient(np.array([-2.0, 0.0])), [-1.0, 1.0])
    np.testing.assert_allclose(h.hessian(np.array([-2.0, 0.0])), np.zeros((2, 2)))


def test_numbers_instead_of_strings():
    assert parse_expression(1.5, NAMES) == sympy.Rational(3, 2)
    assert parse_expression(3, NAMES) == 3
    c = ScalarExpression(2.5, NAMES)
    assert c(np.zeros(2)) == 2.5
    np.testing.assert_array_equal(c.gradient(np.zeros(2)), [0.0, 0.0])
    with pytest.raises(ExpressionError, match="expected an expression string, got NoneType"):
        parse_expression(None, NAMES)
    with pytest.raises(ExpressionError, match="got bool"):
        parse_expression(True, NAMES)
    with pytest.raises(ExpressionError, match="got list"):
        parse_expression(["x1"], NAMES)


def test_domain_errors_give_nan_like_numpy():
    h = ScalarExpression("sqrt(x1) + log(x2)", NAMES)
    with np.errstate(invalid="ignore", divide="ignore"):
        assert math.isnan(h(np.array([-1.0, 1.0])))
        assert h(np.array([1.0, 0.0])) == -math.inf
        r = ScalarExpression("1/x1", NAMES)
        assert r(np.array([0.0, 0.0])) == math.inf


def test_sympy_exprs_are_exposed_for_lie_derivatives():
    h = ScalarExpression("1 - x1**2 - x2**2", NAMES)
    f = VectorExpression(["x2", "-x1"], NAMES)
    lie = sum(d * fi for d, fi in zip(h.gradient_exprs, f.exprs, strict=True))
    assert sympy.simplify(lie) == 0
    x1, x2 = make_symbols(NAMES)
    assert h.expr == 1 - x1**2 - x2**2
    lie2 = ScalarExpression.from_sympy(h.gradient_exprs[0] * x2, NAMES)
    assert lie2(np.array([0.5, 2.0])) == pytest.approx(-2.0)
    np.testing.assert_allclose(lie2.gradient(np.array([0.5, 2.0])), [-4.0, -1.0])
    with pytest.raises(ExpressionError, match="unknown symbols y"):
        ScalarExpression.from_sympy(sympy.Symbol("y") + x1, NAMES)
    with pytest.raises(ExpressionError, match="expected a sympy expression"):
        ScalarExpression.from_sympy("x1", NAMES)  # strings are never sympified
    assert free_names(h.expr) == ("x1", "x2")
    assert "sin" in ALLOWED_FUNCTIONS and list(ALLOWED_FUNCTIONS) == sorted(ALLOWED_FUNCTIONS)


def test_scalar_batch():
    h = ScalarExpression("1 - x1**2 - x2**2", NAMES)
    X = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(h.batch(X), [1.0, 0.75, -1.0])
    np.testing.assert_allclose(h.gradient_batch(X), -2 * X)
    np.testing.assert_allclose(ScalarExpression("3", NAMES).batch(X), [3.0, 3.0, 3.0])


def test_point_shape_is_checked():
    h = ScalarExpression("x1 + x2", NAMES)
    assert h([1, 2]) == 3.0
    with pytest.raises(ShapeError, match=r"\(3,\)"):
        h(np.zeros(3))
    with pytest.raises(ShapeError):
        h.batch(np.zeros((4, 3)))


# ---------------------------------------------------------------------------
# vectors and matrices
# ---------------------------------------------------------------------------


def test_vector_values_jacobian_and_constant_entries():
    f = VectorExpression(["x2", "-sin(x1) - 0.5*x2", 1, "0"], NAMES, where="system.f")
    x = np.array([0.2, -1.0])
    v = f(x)
    assert v.shape == (4,) and v.dtype == np.float64
    np.testing.assert_allclose(v, [-1.0, -math.sin(0.2) + 0.5, 1.0, 0.0])
    J = f.jacobian(x)
    assert J.shape == (4, 2)
    np.testing.assert_allclose(J, [[0, 1], [-math.cos(0.2), -0.5], [0, 0], [0, 0]])
    X = np.array([[0.2, -1.0], [0.0, 0.0], [1.0, 2.0]])
    B = f.batch(X)
    assert B.shape == (3, 4)
    np.testing.assert_allclose(B[0], v)
    np.testing.assert_allclose(B[:, 2], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(B[:, 3], [0.0, 0.0, 0.0])
    assert len(f) == 4


def test_vector_all_constant():
    k = VectorExpression([0, "1.5"], NAMES)
    out = k(np.zeros(2))
    assert out.shape == (2,) and out.dtype == np.float64
    out[0] = 99.0  # callers may modify the result
    np.testing.assert_array_equal(k(np.zeros(2)), [0.0, 1.5])
    np.testing.assert_array_equal(k.batch(np.zeros((3, 2))), [[0.0, 1.5]] * 3)


def test_vector_errors_are_keyed_by_entry():
    with pytest.raises(ExpressionError) as info:
        VectorExpression(["x1", "y"], NAMES, where="system.f")
    assert info.value.key == "system.f[1]"
    assert str(info.value) == "system.f[1]: unknown name 'y'; declared names: x1, x2"
    with pytest.raises(ConfigError, match="got str"):
        VectorExpression("x1", NAMES)
    with pytest.raises(ConfigError, match="empty"):
        VectorExpression([], NAMES)


def test_matrix_shape_constant_entries_and_batch():
    g = MatrixExpression([["0", 1], ["cos(x1)", "x2"]], NAMES, where="system.g")
    assert g.shape == (2, 2)
    x = np.array([0.0, 3.0])
    G = g(x)
    assert G.shape == (2, 2) and G.dtype == np.float64
    np.testing.assert_allclose(G, [[0.0, 1.0], [1.0, 3.0]])
    X = np.array([[0.0, 3.0], [math.pi, -1.0]])
    GB = g.batch(X)
    assert GB.shape == (2, 2, 2)
    np.testing.assert_allclose(GB[1], [[0.0, 1.0], [-1.0, -1.0]])
    col = MatrixExpression([["0"], ["1"]], NAMES)
    assert col.shape == (2, 1)
    np.testing.assert_array_equal(col(x), [[0.0], [1.0]])


def test_matrix_ragged_rows_name_the_row():
    with pytest.raises(ConfigError) as info:
        MatrixExpression([["0", "1"], ["x1"]], NAMES, where="system.g")
    assert info.value.key == "system.g[1]"
    assert "row 1 has 1 entries but row 0 has 2" in str(info.value)
    with pytest.raises(ConfigError, match=r"\[\[a\], \[b\]"):
        MatrixExpression(["0", "1"], NAMES)
    with pytest.raises(ExpressionError) as info:
        MatrixExpression([["0", "1"], ["x1", "x1.real"]], NAMES, where="g")
    assert info.value.key == "g[1][1]"


# ---------------------------------------------------------------------------
# names
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "names",
    [["x1", "x1"], ["pi"], ["e"], ["sin"], ["abs"], ["_x"], ["1a"], ["lambda"], ["a b"], [3], "x1"],
)
def test_bad_names_rejected(names):
    with pytest.raises(ConfigError):
        validate_names(names, where="system.states")
    with pytest.raises(ConfigError):
        parse_expression("1", names)


def test_unusual_but_valid_names():
    names = ["numpy", "math", "I", "E", "theta"]
    h = ScalarExpression("numpy + math*I - E + sin(theta)", names)
    assert h(np.array([1.0, 2.0, 3.0, 4.0, 0.0])) == pytest.approx(1 + 6 - 4)


# ---------------------------------------------------------------------------
# hostile input
# ---------------------------------------------------------------------------

PWNED = f"/tmp/safefilter_pwned_{uuid.uuid4().hex}"

HOSTILE = [
    f"__import__('os').system('touch {PWNED}')",
    f"__import__('os').system('touch {PWNED}') + x1",
    "().__class__.__bases__",
    "().__class__",
    "x1.real",
    "x1[0]",
    "lambda: 1",
    "(lambda: 1)()",
    "[x for x in y]",
    "(x1 for x1 in [1])",
    "9**9**9",
    "2**1000",
    "x1**(9**9)",
    "10**16**2",
    "'a'",
    "b'a'",
    "f'{x1}'",
    "open('f')",
    "eval('1')",
    "exec('1')",
    "sympify('x1')",
    "x1 if x1 else x2",
    "x1 < 2",
    "x1 == x2",
    "x1 and x2",
    "not x1",
    "(x1 := 2)",
    "x1 % 2",
    "x1 // 2",
    "x1 ^ 2",
    "~x1",
    "x1 @ x2",
    "[x1, x2]",
    "(x1, x2)",
    "{x1: 1}",
    "sin(*[x1])",
    "sin(x=x1)",
    "x1(2)",
    "sin",
    "y",
    "_x1",
    "x1__",
    "None",
    "True",
    "1j",
    "...",
    "1/0",
    "x1/0",
    "0**-1",
    "sqrt(-1)",
    "log(0)",
    "asin(2)",
    "exp(1000)",
    "tan(pi/2)",
    "(-8)**(1/3)",
    "1e999",
    "123456789012345678",
    "((0.3*x1)**64)**64",
    "sin(x1, x2)",
    "min(x1)",
    "atan2(x1)",
    "x1 +",
    "x1 x2",
    "",
    "   ",
    "x1 # comment",
    "\x00",
    "x" * 2001,
    "(" * 60 + "x1" + ")" * 60,
    "(" * 1000 + "x1" + ")" * 1000,
    "-" * 60 + "x1",
    "+".join(["x1"] * 6000),  # more nodes than MAX_NODES
    "*".join(["x1"] * 65),  # a product longer than MAX_FACTORS
    "sin(" * 55 + "x1" + ")" * 55,
]


@pytest.mark.parametrize("text", HOSTILE, ids=lambda t: repr(t[:40]))
def test_hostile_input_rejected(text):
    with pytest.raises(ExpressionError):
        parse_expression(text, NAMES, where="barrier.h")
    with pytest.raises(ExpressionError) as info:
        ScalarExpression(text, NAMES, where="barrier.h")
    assert info.value.key == "barrier.h"
    assert "\n" not in str(info.value)


def test_hostile_input_ran_nothing():
    for text in HOSTILE[:2]:
        with pytest.raises(ExpressionError):
            ScalarExpression(text, NAMES)
    assert not os.path.exists(PWNED)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("().__class__", "attribute access is not allowed in expressions, got '().__class__'"),
        ("y", "unknown name 'y'; declared names: x1, x2"),
        ("eval('1')", "call of 'eval' is not allowed; allowed functions: abs, acos, "),
        ("x1 +", "could not parse expression 'x1 +': "),
        ("", "expression is empty"),
        ("2**1000", "exponent '1000' is too large"),
        ("9**9**9", "too large"),
        ("x1 < 2", "comparisons are not allowed"),
        ("'a'", "string literals are not allowed"),
    ],
)
def test_error_messages(text, message):
    with pytest.raises(ExpressionError) as info:
        parse_expression(text, NAMES, where="barrier.h")
    assert info.value.reason.startswith(message) or message in info.value.reason
    assert str(info.value).startswith("barrier.h: ")


def test_allowed_edge_cases():
    x = np.array([2.0, 3.0])
    assert ScalarExpression("x1**x2", NAMES)(x) == pytest.approx(8.0)
    assert ScalarExpression("x1**64", NAMES)(x) == pytest.approx(2.0**64)
    assert ScalarExpression("x1**-64", NAMES)(x) == pytest.approx(2.0**-64)
    assert ScalarExpression("2**2**3", NAMES)(x) == 256.0
    assert ScalarExpression("10**15", NAMES)(x) == 1e15
    assert ScalarExpression("(x1 +\n x2)", NAMES)(x) == 5.0
    assert ScalarExpression("  -x1 + +x2  ", NAMES)(x) == 1.0
    assert ScalarExpression("(" * 50 + "x1" + ")" * 50, NAMES)(x) == 2.0
    assert ScalarExpression("tanh(sinh(cosh(acos(0.5) + asin(0.5) + atan(1))))", NAMES)(x) == (
        pytest.approx(math.tanh(math.sinh(math.cosh(math.pi / 2 + math.pi / 4))))
    )


def test_flat_sums_of_hundreds_of_terms_parse_without_deep_nesting():
    """A flat sum is one nesting level however long (the old checker counted each '+')."""
    names = [f"y{i}" for i in range(1, 201)]
    text = " + ".join(f"{n}**2" for n in names) + " - " + " - ".join(f"0.5*{n}" for n in names)
    e = ScalarExpression(text, names)
    x = np.linspace(-1.0, 1.0, 200)
    assert e(x) == pytest.approx(float(np.sum(x**2) - 0.5 * np.sum(x)))
    np.testing.assert_allclose(e.gradient(x), 2 * x - 0.5)
    # a chain mixing - and + keeps its signs; / inside a product chain divides
    f = ScalarExpression("x1 - x2 + x1 * x2 / x1 / 2", ["x1", "x2"])
    assert f(np.array([3.0, 4.0])) == pytest.approx(3.0 - 4.0 + 3.0 * 4.0 / 3.0 / 2.0)

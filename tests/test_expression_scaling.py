"""Expressions over many states build in time linear in their size, with the same trees.

sympy's own paths are quadratic here: ``lambdify(..., dummify=True)`` rewrites the whole
tuple once per argument, and ``diff`` of a sum visits every term for every symbol. The
library renames the arguments in one pass and differentiates each term of a sum only
with respect to its own symbols (:func:`safefilter.expressions._gradient`). These tests
check that the results are the ones sympy's paths give, not just close to them.
"""

from __future__ import annotations

import random

import numpy as np
import sympy

from safefilter.expressions import ScalarExpression, _derivative, _gradient

XS = sympy.symbols("x0:12", real=True)
FUNS = [
    lambda a: a**2,
    lambda a: sympy.sin(a),
    lambda a: sympy.Max(a, 0),
    lambda a: sympy.exp(-a) * a,
    lambda a: sympy.Abs(a),
    lambda a: sympy.Min(a, 1) ** 3,
    lambda a: sympy.sqrt(a**2 + 1),
]


def _random_sum(rnd: random.Random) -> sympy.Expr:
    terms = []
    for _ in range(rnd.randint(1, 15)):
        vs = rnd.sample(XS, rnd.randint(1, 3))
        t = rnd.choice(FUNS)(vs[0])
        for w in vs[1:]:
            t = t * rnd.choice(FUNS)(w)
        terms.append(rnd.randint(-3, 3) * t + rnd.random())
    return sympy.Add(*terms)


def test_gradient_of_a_sum_is_sympys_term_for_term():
    rnd = random.Random(7)
    sums = 0
    for _ in range(150):
        e = _random_sum(rnd)
        sums += isinstance(e, sympy.Add)
        assert _gradient(e, tuple(XS), None) == tuple(_derivative(e, s, None) for s in XS)
    assert sums > 100  # the term-by-term branch ran


def test_a_barrier_over_200_states_has_the_right_gradient_and_values():
    n = 200
    names = [f"x{i + 1}" for i in range(n)]
    c = np.array([(i % 7) - 3 for i in range(n)], dtype=float)
    text = " + ".join(f"(x{i + 1} - {int(c[i])})**2" for i in range(n)) + " - 1"
    e = ScalarExpression(text, names)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(5, n))
    np.testing.assert_allclose(e.batch(X), np.sum((X - c) ** 2, axis=1) - 1, rtol=1e-12)
    for x in X:
        np.testing.assert_allclose(e.gradient(x), 2 * (x - c), rtol=1e-12, atol=1e-12)
        assert float(e(x)) == float(e.batch(x[None, :])[0])

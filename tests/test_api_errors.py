"""Issue 10, class 11: wrong arguments of the filter / QP API give named SafeFilterErrors.

Every error is a :class:`SafeFilterError` whose message names the argument, what was
given and what was expected ("margin: got '0.2' (str), expected a real number"),
and is also the built-in class code already catches (ValueError / TypeError).
"""

from __future__ import annotations

import numpy as np
import pytest

from safefilter import Barrier, CBFQPFilter, ControlAffineSystem, Linear, NominalController
from safefilter.errors import (
    ArgumentError,
    ArgumentShapeError,
    ArgumentTypeError,
    ConfigError,
    SafeFilterError,
    ShapeError,
)


def _system(n: int = 2) -> ControlAffineSystem:
    return ControlAffineSystem(lambda x: np.zeros(n), lambda x: np.eye(n), nstates=n, ninputs=n)


def _disk() -> Barrier:
    return Barrier(lambda x: x @ x - 1.0, lambda x: 2 * x, nstates=2, name="disk")


def _filter(**kw) -> CBFQPFilter:
    kw.setdefault("alpha", Linear(1.0))
    return CBFQPFilter(_system(), _disk(), nominal=lambda x: -x, **kw)


def _check(exc: pytest.ExceptionInfo, name: str, got: str, expected: str) -> None:
    e = exc.value
    assert isinstance(e, SafeFilterError) and isinstance(e, ArgumentError)
    assert isinstance(e, ConfigError) and e.key == name
    assert e.name == name and got in e.got and expected in e.expected, (e.got, e.expected)
    assert str(e).startswith(f"{name}: got "), str(e)


# --------------------------------------------------------------------------- solve(x)


@pytest.mark.parametrize("ctrl", ["filter", "nominal"])
def test_solve_with_a_state_of_the_wrong_length(ctrl: str):
    k = _filter() if ctrl == "filter" else NominalController(_system(), lambda x: -x)
    with pytest.raises(ArgumentShapeError) as exc:
        k.solve(np.array([2.0, 0.0, 1.0]))
    _check(exc, "x", "shape (3,)", "shape (2,)")
    assert isinstance(exc.value, ShapeError) and isinstance(exc.value, ValueError)
    with pytest.raises(ArgumentShapeError, match=r"x: got shape \(2, 1\)"):
        k(np.array([[2.0], [0.0]]))


def test_solve_with_a_state_that_is_not_numbers():
    k = _filter()
    for bad in (None, "2.0, 0.0", ["a", "b"]):
        with pytest.raises(ArgumentTypeError) as exc:
            k.solve(bad)
        assert isinstance(exc.value, TypeError)
        _check(exc, "x", "", "an array of 2 real numbers")


def test_solve_with_a_non_finite_state():
    with pytest.raises(ArgumentError) as exc:
        _filter().solve(np.array([np.nan, 0.3]))
    _check(exc, "x", "[nan, 0.3]", "finite entries")


def test_solve_accepts_lists_and_checks_u_prev():
    k = _filter(on_infeasible="hold")
    np.testing.assert_allclose(k.solve([2.0, 0.0]).u, [-0.75, 0.0], atol=1e-9)
    with pytest.raises(ArgumentShapeError) as exc:
        k.solve([2.0, 0.0], u_prev=[1.0])
    _check(exc, "u_prev", "shape (1,)", "shape (2,) (one entry per input)")
    with pytest.raises(ArgumentError, match="u_prev: got"):
        k.solve([2.0, 0.0], u_prev=[np.inf, 0.0])


# --------------------------------------------------------------------------- construction


def test_barriers_none():
    with pytest.raises(ArgumentTypeError) as exc:
        CBFQPFilter(_system(), None)
    _check(exc, "barriers", "None", "a Barrier or a non-empty sequence of Barrier")


def test_barriers_with_a_wrong_member():
    with pytest.raises(ArgumentTypeError) as exc:
        CBFQPFilter(_system(), [_disk(), lambda x: x @ x - 1])
    _check(exc, "barriers[1]", "function", "a Barrier")
    with pytest.raises(ConfigError, match="barriers: a CBF-QP filter needs at least one"):
        CBFQPFilter(_system(), [])


def test_system_not_a_system():
    with pytest.raises(ArgumentTypeError) as exc:
        CBFQPFilter(None, _disk())
    _check(exc, "system", "None", "a ControlAffineSystem")


@pytest.mark.parametrize(
    ("value", "cls", "got", "expected"),
    [
        ("0.2", ArgumentTypeError, "'0.2' (str)", "a real number"),
        (None, ArgumentTypeError, "None", "a real number"),
        (True, ArgumentTypeError, "True", "a real number"),
        (-1.0, ArgumentError, "-1", "a number >= 0"),
        (np.nan, ArgumentError, "nan", "a number >= 0"),
        (np.inf, ArgumentError, "inf", "a number >= 0 (finite)"),
    ],
)
def test_margin(value, cls, got, expected):
    with pytest.raises(cls) as exc:
        _filter(margin=value)
    _check(exc, "margin", got, expected)


def test_margin_accepts_numpy_scalars_and_ints_not_bools():
    assert _filter(margin=np.float32(0.25)).margin == 0.25
    assert _filter(margin=1).margin == 1.0
    assert _filter(margin=np.array(0.5)).margin == 0.5
    with pytest.raises(ArgumentTypeError, match="margin: got True, expected a real number"):
        _filter(margin=True)


@pytest.mark.parametrize(
    ("value", "cls", "got"),
    [
        ("1e4", ArgumentTypeError, "'1e4' (str)"),
        (0.0, ArgumentError, "0"),
        (-5, ArgumentError, "-5"),
    ],
)
def test_relax_penalty(value, cls, got):
    with pytest.raises(cls) as exc:
        _filter(relax_penalty=value)
    _check(exc, "relax_penalty", got, "number > 0")


def test_on_infeasible():
    with pytest.raises(ArgumentError) as exc:
        _filter(on_infeasible="skip")
    _check(exc, "on_infeasible", "'skip'", "one of 'raise', 'relax', 'hold'")
    with pytest.raises(ArgumentTypeError) as exc:
        _filter(on_infeasible=None)
    _check(exc, "on_infeasible", "None", "one of 'raise', 'relax', 'hold'")


def test_nominal_not_callable():
    with pytest.raises(ArgumentTypeError) as exc:
        CBFQPFilter(_system(), _disk(), nominal=[1.0, 0.0])
    _check(exc, "nominal", "[1.0, 0.0] (list)", "a callable")


def test_nominal_of_the_wrong_shape_or_type_is_caught_at_construction():
    with pytest.raises(ShapeError, match=r"nominal controller returned shape \(3,\) at x = \["):
        CBFQPFilter(_system(), _disk(), nominal=lambda x: np.zeros(3))
    with pytest.raises(ShapeError, match=r"nominal controller returned 'go' \(str\) at x = "):
        CBFQPFilter(_system(), _disk(), nominal=lambda x: "go")


def test_alpha_and_weight():
    assert _filter(alpha=3).alphas[0](1.0) == 3.0  # a gain is a linear class-K function
    with pytest.raises(ArgumentTypeError) as exc:
        _filter(alpha=lambda r: r)
    _check(exc, "alpha", "function", "a class-K function")
    with pytest.raises(ConfigError, match="alpha: got 2 alpha functions, expected 1"):
        _filter(alpha=[Linear(1.0), Linear(2.0)])
    with pytest.raises(ArgumentTypeError) as exc:
        _filter(weight="abc")
    _check(exc, "weight", "'abc' (str)", "a positive number, a (2,) vector or an SPD matrix")
    with pytest.raises(ConfigError, match=r"(?s)weight: got .*nan.*, expected finite entries"):
        _filter(weight=np.array([[1.0, np.nan], [np.nan, 1.0]]))


def test_solver_options_not_a_dict():
    with pytest.raises(ArgumentTypeError) as exc:
        _filter(solver_options=[("tol", 1e-9)])
    _check(exc, "solver_options", "list", "a dict of backend options")


# --------------------------------------------------------------------------- reset


def test_filter_reset_gives_fresh_backend_state():
    k = _filter(solver="osqp")
    k.solve([2.0, 0.0])
    assert k.backend.setups == 1
    k.solve([2.0, 0.5])
    assert k.backend.setups == 1
    k.reset()
    np.testing.assert_allclose(k.solve([2.0, 0.0]).u, [-0.75, 0.0], atol=1e-6)
    assert k.backend.setups == 2
    NominalController(_system(), lambda x: -x).reset()  # the protocol has it too

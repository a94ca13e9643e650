"""safefilter.numeric: checked user-function output and checked API arguments.

The argument checkers are the ones the simulator / runtime owners call for the
class-11 cases of issue 10 (``max_step=0``, ``rtol=-1``, ``max_points=-1``,
``t="0.5"``, ``trigger=None``, NaN in ``x``); the messages below are the contract.
"""

from __future__ import annotations

import numpy as np
import pytest

from safefilter import numeric
from safefilter.errors import (
    ArgumentError,
    ArgumentShapeError,
    ArgumentTypeError,
    NonFiniteError,
    SafeFilterError,
    ShapeError,
)

# --------------------------------------------------------------------------- user output


def test_checked_array_names_the_function_and_the_state():
    with pytest.raises(NonFiniteError) as exc:
        numeric.checked_array([np.nan, 0.3], (2,), "nominal controller", at=[2.0, 0.0])
    e = exc.value
    assert str(e) == "nominal controller returned [nan, 0.3] at x = [2., 0.] (NaN or infinite)"
    assert e.what == "nominal controller" and isinstance(e, (SafeFilterError, ValueError))
    np.testing.assert_array_equal(e.at, [2.0, 0.0])


def test_checked_array_shapes_and_conversion():
    out = numeric.checked_array(np.float64(0.5), (1,), "k")
    assert out.shape == (1,) and out.dtype == np.float64
    assert numeric.checked_array(np.array([2.0]), (), "h").shape == ()
    a = np.arange(3.0)
    assert numeric.checked_array(a, (3,), "f") is a  # no copy on the hot path
    with pytest.raises(
        ShapeError, match=r"g\(x\) returned shape \(2,\) at x = \[1\.\], expected \(2, 1\)"
    ):
        numeric.checked_array([1.0, 2.0], (2, 1), "g(x)", at=[1.0])
    with pytest.raises(ShapeError, match=r"returned 'abc' \(str\), expected an array of real"):
        numeric.checked_array("abc", (1,), "k")
    assert np.isnan(numeric.checked_array([np.nan], (1,), "k", finite=False)).all()


def test_checked_float():
    assert numeric.checked_float(np.array([1.5]), "h") == 1.5
    assert numeric.checked_float(2, "h") == 2.0
    with pytest.raises(NonFiniteError, match=r"barrier 'disk' h\(x\) returned inf at x = \[3\.\]"):
        numeric.checked_float(np.inf, "barrier 'disk' h(x)", at=[3.0])
    with pytest.raises(ShapeError):
        numeric.checked_float([1.0, 2.0], "h")


def test_all_finite_is_exact():
    assert numeric.all_finite(np.array([1e308, 1e308]))  # no overflow trick
    assert not numeric.all_finite(np.array([[1.0, -np.inf]]))
    assert not numeric.all_finite(np.full(1000, np.nan))
    assert numeric.all_finite(np.ones(1000))
    assert not numeric.all_finite(float("nan"))


# --------------------------------------------------------------------------- arguments


def _msg(fn, *args, cls=ArgumentError, **kw) -> str:
    with pytest.raises(cls) as exc:
        fn(*args, **kw)
    assert isinstance(exc.value, (SafeFilterError, ValueError))
    return str(exc.value)


def test_positive_float_for_max_step_and_rtol():
    assert numeric.positive_float("max_step", 0.1) == 0.1
    assert numeric.positive_float("max_step", np.inf, allow_inf=True) == np.inf
    assert (
        _msg(numeric.positive_float, "max_step", 0)
        == "max_step: got 0, expected a number > 0 (finite)"
    )
    assert (
        _msg(numeric.positive_float, "rtol", -1) == "rtol: got -1, expected a number > 0 (finite)"
    )
    assert (
        _msg(numeric.positive_float, "rtol", "1e-6", cls=ArgumentTypeError)
        == "rtol: got '1e-6' (str), expected a real number > 0"
    )
    assert _msg(numeric.positive_float, "max_step", np.nan).startswith("max_step: got nan")


def test_nonnegative_float():
    assert numeric.nonnegative_float("margin", 0) == 0.0
    assert (
        _msg(numeric.nonnegative_float, "margin", -0.1)
        == "margin: got -0.1, expected a number >= 0 (finite)"
    )


def test_integers_for_max_points_and_max_events():
    assert numeric.positive_int("max_points", 5) == 5
    assert numeric.positive_int("max_points", 5.0) == 5
    assert numeric.nonnegative_int("max_events", np.int64(0)) == 0
    assert (
        _msg(numeric.positive_int, "max_points", -1)
        == "max_points: got -1, expected an integer >= 1"
    )
    assert _msg(numeric.nonnegative_int, "n", -1) == "n: got -1, expected an integer >= 0"
    assert (
        _msg(numeric.positive_int, "max_points", 2.5, cls=ArgumentTypeError)
        == "max_points: got 2.5, expected an integer"
    )
    assert _msg(numeric.positive_int, "max_points", True, cls=ArgumentTypeError).startswith(
        "max_points: got True"
    )


def test_time_value():
    assert numeric.time_value("t", np.float64(0.5)) == 0.5
    assert (
        _msg(numeric.time_value, "t", "0.5", cls=ArgumentTypeError)
        == "t: got '0.5' (str), expected a real number"
    )
    assert _msg(numeric.time_value, "t", np.nan) == "t: got nan, expected a finite number"


def test_state_vector():
    x = np.array([1.0, 2.0])
    assert numeric.state_vector("x", x, 2) is x
    np.testing.assert_array_equal(numeric.state_vector("x0", [1, 2], 2), [1.0, 2.0])
    assert numeric.state_vector("x", 3.0, 1).shape == (1,)
    m = _msg(numeric.state_vector, "x", [1.0, 2.0, 3.0], 2, cls=ArgumentShapeError)
    assert m == "x: got shape (3,), expected shape (2,) (one entry per state)"
    assert _msg(numeric.state_vector, "x", [np.nan, 0.3], 2) == (
        "x: got [nan, 0.3], expected finite entries (no NaN or infinity)"
    )
    assert _msg(numeric.state_vector, "x", None, 2, cls=ArgumentTypeError) == (
        "x: got None, expected an array of 2 real numbers"
    )
    assert np.isnan(numeric.state_vector("x", [np.nan], 1, finite=False)).all()
    assert isinstance(ArgumentShapeError("x", "a", "b"), ShapeError)


def test_choices_callables_instances_protocols():
    assert numeric.one_of("policy", "hold", ("raise", "hold")) == "hold"
    assert _msg(numeric.one_of, "policy", "skip", ("raise", "hold")) == (
        "policy: got 'skip', expected one of 'raise', 'hold'"
    )
    assert (
        _msg(numeric.callable_arg, "nominal", 3, cls=ArgumentTypeError)
        == "nominal: got 3, expected a callable"
    )
    assert _msg(numeric.instance_of, "system", None, int, "a system", cls=ArgumentTypeError) == (
        "system: got None, expected a system"
    )

    class Trig:
        def reset(self): ...
        def fire(self): ...

    assert isinstance(numeric.has_methods("trigger", Trig(), ["reset", "fire"], "a Trigger"), Trig)
    m = _msg(
        numeric.has_methods,
        "trigger",
        None,
        ["reset"],
        "a Trigger (Periodic, Strong, ...)",
        cls=TypeError,
    )
    assert m == "trigger: got None, expected a Trigger (Periodic, Strong, ...)"

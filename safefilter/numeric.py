"""Checked numbers: the one place where user output and user arguments become float64.

Two families of helpers, used by every module instead of bare ``np.asarray``:

* **user-function output** (nominal controller, ``h``, ``grad h``, ``f``, ``g``, ...):
  :func:`checked_array` and :func:`checked_float` convert to float64, check the shape
  (:class:`~safefilter.errors.ShapeError`) and finiteness
  (:class:`~safefilter.errors.NonFiniteError`, naming the function and the state:
  ``"nominal controller returned [nan, 0.3] at x = [2, 0]"``). :func:`all_finite` is the
  cheap test behind them, for hot loops that check first and explain on failure.
* **public-API arguments**: :func:`real_number`, :func:`positive_float`,
  :func:`nonnegative_float`, :func:`positive_int`, :func:`nonnegative_int`,
  :func:`state_vector`, :func:`time_value`, :func:`one_of`, :func:`callable_arg`,
  :func:`instance_of`, :func:`has_methods`. Each returns the converted value or raises an
  :class:`~safefilter.errors.ArgumentError` subclass whose message names the argument,
  what was given and what was expected, in the style of cbfpy::

      margin: got '0.2' (str), expected a real number
      max_step: got 0.0, expected a number > 0
      x: got shape (3,), expected shape (2,) (one entry per state)

  Type errors are :class:`~safefilter.errors.ArgumentTypeError` (also ``TypeError``),
  wrong lengths :class:`~safefilter.errors.ArgumentShapeError` (also ``ShapeError``),
  bad values :class:`~safefilter.errors.ArgumentError` (``ValueError``); all are
  :class:`~safefilter.errors.SafeFilterError`.

Strings are never numbers here (``margin='0.2'`` is a type error; the YAML layer parses
its own strings), nor are booleans (``True`` is an ``int`` in Python, never a margin).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from .errors import (
    ArgumentError,
    ArgumentShapeError,
    ArgumentTypeError,
    NonFiniteError,
    ShapeError,
)

__all__ = [
    "all_finite",
    "fmt",
    "describe",
    "non_finite_message",
    "checked_array",
    "checked_float",
    "real_number",
    "positive_float",
    "nonnegative_float",
    "positive_int",
    "nonnegative_int",
    "time_value",
    "state_vector",
    "one_of",
    "callable_arg",
    "instance_of",
    "has_methods",
]

_isfinite = math.isfinite
_F64 = np.dtype(np.float64)
_SMALL = 64  # up to this many entries, Python floats beat a numpy reduction (~0.2 us vs 1 us)


# --------------------------------------------------------------------------- formatting


def fmt(value: Any) -> str:
    """A short text of a value for messages: arrays with 6 significant digits."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "fciub":
        return np.array2string(value, precision=6, separator=", ", threshold=12)
    if isinstance(value, float):
        return f"{value:.6g}"
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def describe(value: Any) -> str:
    """What was given, for "got X": the value and, when it is not a plain number, its type."""
    if value is None or isinstance(value, (bool, np.bool_)):
        return repr(value)
    if isinstance(value, (int, float, np.integer, np.floating)):
        return fmt(float(value)) if isinstance(value, (float, np.floating)) else repr(int(value))
    if isinstance(value, np.ndarray):
        return f"array of shape {value.shape}"
    if isinstance(value, str):
        return f"{fmt(value)} (str)"
    return f"{fmt(value)} ({type(value).__name__})"


def non_finite_message(what: str, value: Any, at: Any = None) -> str:
    """``"<what> returned <value> at x = <at>"``: the text of a :class:`NonFiniteError`."""
    where = "" if at is None else f" at x = {fmt(np.asarray(at, dtype=float))}"
    return f"{what} returned {fmt(value)}{where} (NaN or infinite)"


# --------------------------------------------------------------------------- user-function output


def all_finite(a: Any) -> bool:
    """True when every entry of the float array (or float) ``a`` is finite.

    Exact (no overflow trick); ~0.2 us for the small arrays of a CBF-QP.
    """
    if isinstance(a, float):
        return _isfinite(a)
    if a.size <= _SMALL:
        if a.ndim == 1:
            # screen: a sum of finite floats is finite unless it overflows (then look closer)
            if _isfinite(sum(a.tolist())):
                return True
            return all(map(_isfinite, a.tolist()))
        return all(map(_isfinite, a.ravel().tolist()))
    return bool(np.isfinite(a).all())


def _to_float_array(value: Any, what: str, at: Any) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        where = "" if at is None else f" at x = {fmt(np.asarray(at, dtype=float))}"
        raise ShapeError(
            f"{what} returned {describe(value)}{where}, expected an array of real numbers ({exc})"
        ) from None


def checked_array(
    value: Any, shape: tuple[int, ...], what: str, *, at: Any = None, finite: bool = True
) -> np.ndarray:
    """``value`` as a float64 array of ``shape``, checked.

    Parameters
    ----------
    value : array_like
        What a user function returned.
    shape : tuple of int
        The expected shape; a scalar is accepted for ``(1,)`` and a length-1 array for
        ``()`` (reshaped).
    what : str
        The function, for messages (``"nominal controller"``).
    at : array_like, optional
        The state it was evaluated at, for messages.
    finite : bool
        Check that every entry is finite (default).

    Raises
    ------
    ShapeError
        Not convertible to a float array, or the wrong shape ("got (3,), expected (2,)").
    NonFiniteError
        An entry is NaN or infinite.
    """
    arr = value
    if type(arr) is not np.ndarray or arr.dtype is not _F64:
        arr = _to_float_array(value, what, at)
    if arr.shape != shape:
        if arr.size == 1 and (shape == (1,) or shape == ()):
            arr = arr.reshape(shape)
        else:
            where = "" if at is None else f" at x = {fmt(np.asarray(at, dtype=float))}"
            raise ShapeError(f"{what} returned shape {arr.shape}{where}, expected {shape}")
    if finite and not all_finite(arr):
        raise NonFiniteError(non_finite_message(what, arr, at), what, arr, at)
    return arr


def checked_float(value: Any, what: str, *, at: Any = None) -> float:
    """``value`` (a number or a one-entry array) as a finite Python float.

    Raises :class:`ShapeError` for anything else and :class:`NonFiniteError` for
    NaN or an infinity (naming ``what`` and the state ``at``).
    """
    if type(value) is float:
        v = value
    else:
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = float(checked_array(value, (), what, at=at, finite=False))
    if not _isfinite(v):
        raise NonFiniteError(non_finite_message(what, v, at), what, v, at)
    return v


# --------------------------------------------------------------------------- API arguments


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def real_number(
    name: str, value: Any, *, finite: bool = True, expected: str = "a real number"
) -> float:
    """``value`` as a float; an :class:`ArgumentTypeError` unless it is a real number
    (int, float, numpy scalar, a 0-d array; never a str or a bool), an
    :class:`ArgumentError` when ``finite`` and it is NaN or infinite."""
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "iuf":
        value = value.item()
    if not _is_real(value):
        raise ArgumentTypeError(name, describe(value), expected)
    v = float(value)
    if finite and not _isfinite(v):
        raise ArgumentError(name, describe(v), "a finite number")
    return v


def positive_float(name: str, value: Any, *, allow_inf: bool = False) -> float:
    """A real number ``> 0`` (``allow_inf``: ``+inf`` accepted, e.g. "no limit")."""
    v = real_number(name, value, finite=False, expected="a real number > 0")
    if not (v > 0) or (not allow_inf and not _isfinite(v)):
        raise ArgumentError(name, describe(v), "a number > 0" + ("" if allow_inf else " (finite)"))
    return v


def nonnegative_float(name: str, value: Any, *, allow_inf: bool = False) -> float:
    """A real number ``>= 0``."""
    v = real_number(name, value, finite=False, expected="a real number >= 0")
    if not (v >= 0) or (not allow_inf and not _isfinite(v)):
        raise ArgumentError(name, describe(v), "a number >= 0" + ("" if allow_inf else " (finite)"))
    return v


def _integer(name: str, value: Any) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral,)):
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            return int(value)
        raise ArgumentTypeError(name, describe(value), "an integer")
    return int(value)


def positive_int(name: str, value: Any) -> int:
    """An integer ``>= 1`` (a float with an integer value such as ``5.0`` is accepted)."""
    v = _integer(name, value)
    if v < 1:
        raise ArgumentError(name, repr(v), "an integer >= 1")
    return v


def nonnegative_int(name: str, value: Any) -> int:
    """An integer ``>= 0``."""
    v = _integer(name, value)
    if v < 0:
        raise ArgumentError(name, repr(v), "an integer >= 0")
    return v


def time_value(name: str, value: Any) -> float:
    """A finite real time (``t = "0.5"`` is a type error, ``t = nan`` a value error)."""
    return real_number(name, value, finite=True)


def state_vector(
    name: str, value: Any, n: int, *, finite: bool = True, what: str = "one entry per state"
) -> np.ndarray:
    """``value`` as a float64 array of shape ``(n,)``.

    A plain float64 array of the right shape is returned as is (no copy, ~0.4 us), so
    this can guard a hot path. A scalar is accepted when ``n == 1``.

    Raises
    ------
    ArgumentTypeError
        ``None``, a string, or anything not convertible to real numbers.
    ArgumentShapeError
        The wrong shape: ``"x: got shape (3,), expected shape (2,) (one entry per state)"``.
    ArgumentError
        ``finite`` and an entry is NaN or infinite.
    """
    arr = value
    if type(arr) is not np.ndarray or arr.dtype is not _F64:
        if value is None or isinstance(value, (str, bytes)):
            raise ArgumentTypeError(name, describe(value), f"an array of {n} real numbers")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ArgumentTypeError(
                name, describe(value), f"an array of {n} real numbers"
            ) from None
    if arr.shape != (n,):
        if arr.shape == () and n == 1:
            arr = arr.reshape(1)
        else:
            raise ArgumentShapeError(name, f"shape {arr.shape}", f"shape ({n},) ({what})")
    if finite and not all_finite(arr):
        raise ArgumentError(name, fmt(arr), "finite entries (no NaN or infinity)")
    return arr


def one_of(name: str, value: Any, choices: Sequence[str]) -> str:
    """``value`` if it is one of the strings ``choices``."""
    if not isinstance(value, str):
        raise ArgumentTypeError(name, describe(value), "one of " + ", ".join(map(repr, choices)))
    if value not in choices:
        raise ArgumentError(name, repr(value), "one of " + ", ".join(map(repr, choices)))
    return value


def callable_arg(name: str, value: Any, expected: str = "a callable") -> Callable:
    """``value`` if it is callable."""
    if not callable(value):
        raise ArgumentTypeError(name, describe(value), expected)
    return value


def instance_of(name: str, value: Any, cls: type | tuple[type, ...], expected: str) -> Any:
    """``value`` if ``isinstance(value, cls)``; ``expected`` says what in words."""
    if not isinstance(value, cls):
        raise ArgumentTypeError(name, describe(value), expected)
    return value


def has_methods(name: str, value: Any, methods: Iterable[str], expected: str) -> Any:
    """``value`` if it has every method of ``methods`` (a protocol check, e.g. a trigger)."""
    missing = [m for m in methods if not callable(getattr(value, m, None))]
    if value is None or missing:
        raise ArgumentTypeError(name, describe(value), expected)
    return value

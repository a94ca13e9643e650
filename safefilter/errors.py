"""Exception and warning classes of safefilter.

Every error the library raises on purpose derives from :class:`SafeFilterError`.
Errors about user input are also :class:`ValueError` (or :class:`TypeError`), so
code that catches the built-in classes keeps working.
"""

from __future__ import annotations

__all__ = [
    "SafeFilterError",
    "ConfigError",
    "ExpressionError",
    "ShapeError",
    "UnknownSolverError",
    "InfeasibleError",
    "SolverError",
    "SafeFilterWarning",
    "ZenoWarning",
    "SolverFallbackWarning",
    "EstimatedConstantWarning",
    "SampledDataWarning",
    "CompiledFallbackWarning",
    "RunFolderBusyError",
    "SchedulerError",
]


class SafeFilterError(Exception):
    """Base class of every error raised by safefilter."""


class ConfigError(SafeFilterError, ValueError):
    """An experiment file or a user argument is invalid.

    Parameters
    ----------
    message : str
        What is wrong and what was given.
    key : str, optional
        Dotted path of the offending key (``"triggers[1].sigma"``); it prefixes
        the string form of the error so the CLI can print one line.
    """

    def __init__(self, message: str, key: str | None = None) -> None:
        self.key = key
        self.reason = message
        super().__init__(f"{key}: {message}" if key else message)


class ExpressionError(ConfigError):
    """An expression string is malformed or uses something that is not allowed."""


class ShapeError(SafeFilterError, ValueError):
    """A user function returned an array of the wrong shape ("got (3,), expected (2, 1)")."""


class UnknownSolverError(SafeFilterError, ValueError):
    """A QP backend name is not registered or its package is not installed."""


class InfeasibleError(SafeFilterError, RuntimeError):
    """The safety-filter QP has no solution and the policy is ``raise``."""


class SolverError(SafeFilterError, RuntimeError):
    """A QP backend failed in a way that is not a plain infeasibility."""


class SafeFilterWarning(UserWarning):
    """Base class of every warning emitted by safefilter."""


class ZenoWarning(SafeFilterWarning):
    """Interevent times pile up toward zero (the run hit ``max_events``)."""


class SolverFallbackWarning(SafeFilterWarning):
    """A QP backend failed and the next backend of the fallback chain was used."""


class EstimatedConstantWarning(SafeFilterWarning):
    """A constant (L_iota, F, d) was estimated by sampling, not certified."""


class SampledDataWarning(SafeFilterWarning):
    """A sampled loop calls the trigger less often than its MIET bound: the guarantee lapses."""


class CompiledFallbackWarning(SafeFilterWarning):
    """``compiled=True`` was asked for, but the run took the Python path (the reason given)."""


# --------------------------------------------------------------------------- reliability, issue 10
# (classes added here, at the end, so the tree above stays as it was)


class NonFiniteError(SafeFilterError, ValueError):
    """A user function returned NaN or an infinity, or a computed quantity overflowed.

    Raised by :mod:`safefilter.numeric` (the one place that turns user-function output
    into checked floats). :class:`~safefilter.filter.CBFQPFilter` turns it into a
    :class:`~safefilter.filter.FilterResult` with status ``"non_finite"``.

    Attributes
    ----------
    what : str
        The function or quantity ("nominal controller", "barrier 'disk' h(x)", ...).
    value : object
        What it returned.
    at : ndarray or None
        The state it was evaluated at, when known.
    """

    def __init__(self, message: str, what: str = "", value: object = None, at: object = None):
        self.what = what
        self.value = value
        self.at = at
        super().__init__(message)


class ArgumentError(ConfigError):
    """An argument of a public function is invalid: ``"margin: got -1.0, expected a number >= 0"``.

    Also a :class:`ValueError` (through :class:`ConfigError`); ``key`` is the
    argument's name. Attributes ``name``, ``got`` (a short description of what was
    given) and ``expected``.
    """

    def __init__(self, name: str, got: str, expected: str) -> None:
        self.name = name
        self.got = got
        self.expected = expected
        super().__init__(f"got {got}, expected {expected}", key=name)


class ArgumentTypeError(ArgumentError, TypeError):
    """An argument has the wrong type (``margin='0.2'``, ``barriers=None``); also a TypeError."""


class ArgumentShapeError(ArgumentError, ShapeError):
    """An array argument has the wrong shape or length; also a :class:`ShapeError`."""


__all__ += ["NonFiniteError", "ArgumentError", "ArgumentTypeError", "ArgumentShapeError"]


class RunFolderBusyError(ConfigError):
    """Another safefilter process holds the lock of the run folder (``.safefilter.lock``)."""


class SchedulerError(ConfigError):
    """A Dask scheduler address is invalid, unreachable, silent, or answers with garbage."""

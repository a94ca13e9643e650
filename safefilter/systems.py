"""Control-affine systems ``x' = f(x) + g(x) u`` with an optional input box.

User functions are validated eagerly on a test state, in the manner of cbfpy:
a ``g`` that returns shape ``(3,)`` for a system with two states and one input
fails at construction with "g(x) returned shape (3,), expected (2, 1)".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import ConfigError, ShapeError

__all__ = ["ControlAffineSystem", "paper_counterexample", "check_shape"]

ArrayFn = Callable[[np.ndarray], np.ndarray]


def check_shape(value: Any, expected: tuple[int, ...], what: str) -> np.ndarray:
    """Return ``value`` as a float array of shape ``expected`` or raise :class:`ShapeError`.

    A length-``k`` vector is accepted where ``(k,)`` is expected; a scalar is
    accepted where ``()`` or ``(1,)`` is expected.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ShapeError(
            f"{what} returned {type(value).__name__}, expected an array: {exc}"
        ) from None
    if arr.shape != expected:
        if expected == (1,) and arr.shape == ():
            return arr.reshape(1)
        raise ShapeError(f"{what} returned shape {arr.shape}, expected {expected}")
    return arr


@dataclass
class ControlAffineSystem:
    """A control-affine system ``x' = f(x) + g(x) u``.

    Parameters
    ----------
    f : callable
        Drift, ``f(x) -> (n,)`` for ``x`` of shape ``(n,)``.
    g : callable
        Input matrix, ``g(x) -> (n, m)``.
    nstates, ninputs : int
        ``n`` and ``m``.
    u_min, u_max : array_like, optional
        Input box ``(m,)``; entries may be infinite. Either may be omitted.
    name : str
        A label for reports.
    state_names, input_names : sequence of str, optional
        Defaults ``x1..xn`` and ``u1..um``.
    test_state : array_like, optional
        State ``(n,)`` on which ``f`` and ``g`` are checked at construction
        (default: zeros). Pass ``validate=False`` to skip the check.
    f_jacobian, g_jacobian : callable, optional
        Exact Jacobians, ``(n, n)`` and ``(n, m, n)``, when known (expression
        systems provide them); used to compute Lipschitz estimates.

    Examples
    --------
    >>> import numpy as np
    >>> sys = ControlAffineSystem(lambda x: np.array([x[1], -x[0]]),
    ...                           lambda x: x.reshape(2, 1), nstates=2, ninputs=1)
    >>> sys.dynamics(np.array([0.5, 0.0]), np.array([0.1]))
    array([ 0.05, -0.5 ])
    """

    f: ArrayFn
    g: ArrayFn
    nstates: int
    ninputs: int
    u_min: np.ndarray | None = None
    u_max: np.ndarray | None = None
    name: str = "system"
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    test_state: np.ndarray | None = None
    validate: bool = True
    f_jacobian: ArrayFn | None = None
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for attr in ("nstates", "ninputs"):
            v = getattr(self, attr)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"{attr} must be a positive integer, got {v!r}", key=attr)
        self.nstates = int(self.nstates)
        self.ninputs = int(self.ninputs)
        if not callable(self.f) or not callable(self.g):
            raise ConfigError("f and g must be callables of the state")
        n, m = self.nstates, self.ninputs
        self.state_names = tuple(self.state_names) or tuple(f"x{i + 1}" for i in range(n))
        self.input_names = tuple(self.input_names) or tuple(f"u{i + 1}" for i in range(m))
        if len(self.state_names) != n:
            raise ConfigError(f"expected {n} state names, got {len(self.state_names)}")
        if len(self.input_names) != m:
            raise ConfigError(f"expected {m} input names, got {len(self.input_names)}")
        self.u_min = self._bound(self.u_min, "u_min", -np.inf)
        self.u_max = self._bound(self.u_max, "u_max", np.inf)
        if self.u_min is not None and self.u_max is not None and np.any(self.u_min > self.u_max):
            i = int(np.argmax(self.u_min > self.u_max))
            raise ConfigError(
                f"u_min[{i}] = {self.u_min[i]} is above u_max[{i}] = {self.u_max[i]}", key="u_min"
            )
        if self.validate:
            x = np.zeros(n) if self.test_state is None else np.asarray(self.test_state, float)
            if x.shape != (n,):
                raise ShapeError(f"test_state has shape {x.shape}, expected ({n},)")
            check_shape(self.f(x), (n,), "f(x)")
            check_shape(self.g(x), (n, m), "g(x)")

    def _bound(self, value: Any, key: str, fill: float) -> np.ndarray | None:
        if value is None:
            return None
        arr = np.asarray(value, dtype=float)
        if arr.ndim == 0:
            arr = np.full(self.ninputs, float(arr))
        if arr.shape != (self.ninputs,):
            raise ConfigError(
                f"expected {self.ninputs} entries (one per input), got {arr.shape[0] if arr.ndim else 1}",
                key=key,
            )
        if np.any(np.isnan(arr)):
            raise ConfigError(f"bounds must not be NaN, got {arr.tolist()}", key=key)
        if np.all(arr == fill):
            return None
        return arr

    @property
    def has_box(self) -> bool:
        """True when at least one input bound is finite."""
        return self.u_min is not None or self.u_max is not None

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x) + g(x) u``, shape ``(n,)``."""
        return self.f(x) + self.g(x) @ u

    def clip(self, u: np.ndarray) -> np.ndarray:
        """Project an input ``(m,)`` on the box."""
        if self.u_min is not None:
            u = np.maximum(u, self.u_min)
        if self.u_max is not None:
            u = np.minimum(u, self.u_max)
        return u

    def input_bound(self) -> float:
        """``max |u|`` (2-norm) over the box, ``inf`` without a full box."""
        if self.u_min is None or self.u_max is None:
            return float("inf")
        return float(np.linalg.norm(np.maximum(np.abs(self.u_min), np.abs(self.u_max))))


def paper_counterexample() -> ControlAffineSystem:
    """The counterexample of the paper (eq. ``cex``): ``x' = [x2, -x1] + [x1, x2] u``.

    With ``h(x) = 1 - |x|^2`` and ``k(x) = h(x)/2`` the held flow has the closed
    form ``x(t) = exp(h(x_i) dt / 2) R(dt) x_i`` (proof of Lemma 1).
    """

    def f(x: np.ndarray) -> np.ndarray:
        return np.array([x[1], -x[0]])

    def g(x: np.ndarray) -> np.ndarray:
        return np.array([[x[0]], [x[1]]])

    return ControlAffineSystem(
        f, g, 2, 1, name="paper_counterexample", state_names=("x1", "x2"), input_names=("u",)
    )


def as_state(x: Sequence[float] | np.ndarray, n: int, what: str = "x0") -> np.ndarray:
    """Return a state as a float array of shape ``(n,)`` or raise ConfigError."""
    arr = np.asarray(x, dtype=float)
    if arr.shape != (n,):
        raise ConfigError(f"expected {n} entries, got shape {arr.shape}", key=what)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"entries must be finite, got {arr.tolist()}", key=what)
    return arr

"""Barrier functions ``h(x)`` with gradients, Lie derivatives and the superset shift.

The safe set is ``C = {x : h(x) >= 0}``. The superset barrier of Theorem 2 is
``h_b = h + b`` with ``alpha_b(r) = alpha(r - b) - alpha(-b)`` and strong
margin ``d_b = -alpha(-b) > 0``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .class_k import ClassK, Shifted
from .errors import ConfigError, ShapeError
from .systems import ControlAffineSystem

__all__ = ["Barrier", "superset_constants", "lie_derivatives"]


@dataclass
class Barrier:
    """A continuously differentiable barrier ``h: R^n -> R``.

    Parameters
    ----------
    h : callable
        ``h(x) -> float`` for ``x`` of shape ``(n,)``.
    grad : callable
        ``grad(x) -> (n,)``, the gradient ``dh/dx``.
    nstates : int
        ``n``; ``h`` and ``grad`` are checked on ``test_state`` (default zeros).
    name : str
        Label for reports.
    offset : float
        Constant added to ``h`` (the superset shift ``b``); ``grad`` is unchanged.
    batch : callable, optional
        Vectorised ``h`` on states ``(N, n) -> (N,)``, used on dense trajectories.
    """

    h: Callable[[np.ndarray], float]
    grad: Callable[[np.ndarray], np.ndarray]
    nstates: int
    name: str = "h"
    offset: float = 0.0
    batch: Callable[[np.ndarray], np.ndarray] | None = None
    test_state: np.ndarray | None = None
    validate: bool = True
    expression: str | None = None

    def __post_init__(self) -> None:
        if not callable(self.h) or not callable(self.grad):
            raise ConfigError("a barrier needs callables h(x) and grad(x)")
        if self.validate:
            x = np.zeros(self.nstates) if self.test_state is None else np.asarray(self.test_state)
            val = np.asarray(self.h(x), dtype=float)
            if val.shape not in ((), (1,)):
                raise ShapeError(f"h(x) returned shape {val.shape}, expected () (a scalar)")
            gr = np.asarray(self.grad(x), dtype=float)
            if gr.shape != (self.nstates,):
                raise ShapeError(f"grad h(x) returned shape {gr.shape}, expected ({self.nstates},)")

    def __call__(self, x: np.ndarray) -> float:
        """``h(x) + offset``."""
        return float(self.h(x)) + self.offset

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """``dh/dx`` at ``x``, shape ``(n,)``."""
        return np.asarray(self.grad(x), dtype=float)

    def values(self, X: np.ndarray) -> np.ndarray:
        """``h`` on many states ``(N, n) -> (N,)``."""
        X = np.asarray(X, dtype=float)
        if self.batch is not None:
            return np.asarray(self.batch(X), dtype=float).reshape(-1) + self.offset
        return np.array([self.h(x) for x in X], dtype=float) + self.offset

    def shifted(self, b: float) -> Barrier:
        """The superset barrier ``h_b = h + b`` (Theorem 2)."""
        if not (np.isfinite(b) and b > 0):
            raise ConfigError(f"superset shift b must be positive, got {b!r}", key="b")
        return Barrier(
            self.h,
            self.grad,
            self.nstates,
            name=f"{self.name}+{b:g}",
            offset=self.offset + float(b),
            batch=self.batch,
            validate=False,
            expression=self.expression,
        )


def superset_constants(alpha: ClassK, b: float) -> tuple[ClassK, float]:
    """``(alpha_b, d_b)`` of Theorem 2: ``alpha_b(r) = alpha(r - b) - alpha(-b)``, ``d_b = -alpha(-b)``."""
    alpha_b = Shifted(alpha, b)
    return alpha_b, -float(alpha(-float(b)))


def lie_derivatives(
    barrier: Barrier, system: ControlAffineSystem, x: np.ndarray
) -> tuple[float, np.ndarray]:
    """``(Lfh(x), Lgh(x))``: ``dh f`` (float) and ``dh g`` (shape ``(m,)``)."""
    dh = barrier.gradient(x)
    return float(dh @ system.f(x)), dh @ system.g(x)

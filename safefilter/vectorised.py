"""Many-point evaluation of the closed loop's functions (one array call per function).

The simulator's monitoring evaluates every barrier and every trigger function at
several points of each integration step; this module gives the batched forms of
``f(x) + g(x) u``, ``h(x)`` and ``dh(x)``, using the vectorised functions of
expression systems (``batch``) and falling back to a loop over rows for plain
Python callables.
"""

from __future__ import annotations

import numpy as np

from .barriers import Barrier
from .systems import ControlAffineSystem

__all__ = ["flow_batch", "barrier_values", "barrier_gradients"]


def flow_batch(system: ControlAffineSystem, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``f(x_k) + g(x_k) u_k`` for rows of ``X``.

    Parameters
    ----------
    system : ControlAffineSystem
    X : ndarray, shape (N, n)
    U : ndarray, shape (m,) or (N, m)
        One input for every row, or a row each.

    Returns
    -------
    ndarray, shape (N, n)
    """
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float)
    fb = getattr(system.f, "batch", None)
    gb = getattr(system.g, "batch", None)
    if fb is not None and gb is not None:
        F = np.asarray(fb(X), dtype=float).reshape(X.shape[0], system.nstates)
        G = np.asarray(gb(X), dtype=float).reshape(X.shape[0], system.nstates, system.ninputs)
        if U.ndim == 1:
            return F + G @ U
        return F + np.einsum("knm,km->kn", G, U)
    out = np.empty((X.shape[0], system.nstates))
    for k, x in enumerate(X):
        u = U if U.ndim == 1 else U[k]
        out[k] = np.asarray(system.f(x), dtype=float) + np.asarray(system.g(x), dtype=float) @ u
    return out


def barrier_values(bar: Barrier, X: np.ndarray) -> np.ndarray:
    """``h(x_k) + offset`` for rows of ``X``, shape ``(N,)``."""
    return bar.values(X)


def barrier_gradients(bar: Barrier, X: np.ndarray) -> np.ndarray:
    """``dh(x_k)`` for rows of ``X``, shape ``(N, n)``."""
    X = np.asarray(X, dtype=float)
    h = bar.h
    gb = getattr(h, "gradient_batch", None)
    grad = bar.grad
    if gb is not None and getattr(grad, "__self__", None) is h:
        return np.asarray(gb(X), dtype=float).reshape(X.shape[0], -1)
    return np.array([bar.gradient(x) for x in X], dtype=float).reshape(X.shape[0], -1)

"""Dormand-Prince 5(4) steps with dense output, and the watched functions along them.

Two *kernels* implement one interface for the driver
(:mod:`safefilter.simulate.driver`), which never looks inside a state:

- :class:`PlainKernel` works with any Python callables, on numpy arrays; the samples
  of a step are evaluated as one batch (``Barrier.values``, ``Monitor.terms``).
- :class:`FastKernel` runs straight-line float code generated from the expression
  trees of the system, barriers and trigger (:mod:`safefilter.codegen`), with states
  as tuples of Python floats; the samples of a step are one call of a generated loop.

Both take the same steps (scipy's RK45 tableau, the same error norm and step-size
rule), so they give the same events to round-off.

Interface (``x``, ``u``, ``Q`` are the kernel's own representations):
``from_array(x) / to_array(x)``, ``input(u)``, ``reset(x_i, u_i)`` (the event state
and held input the trigger terms are relative to), ``begin(x, u, x_np, u_np)`` (``reset``
at an event, then ``(rhs(x, u), watch_at(x))``), ``rhs(x, u)``, ``step(h, rtol,
atol, x, xdot, u) -> (err, x_new, xdot_new, Q)`` (``x_new is None`` when rejected),
``dense(theta, h, x, Q)``, ``dense_many(thetas, h, x, Q)``, ``watch_at(x)``,
``watch_th(theta, h, x, Q)``, ``watch_fn(h, x, Q)`` (``theta -> row`` on one step),
``watch_col(h, x, Q, c, memo)`` (``theta -> row[c]``, each row kept in ``memo``),
``root(h, x, Q, c, memo, a, b, fa, fb)`` (the same as ``monitor.brent(watch_col(h, x, Q,
c, memo), a, b, fa, fb)``, evaluating only column ``c``),
``watch_many(thetas, h, x, Q)`` (rows: the watched barriers' ``h``, the trigger
terms, then the state they were evaluated at), ``norm(v)``, ``bad(x, bound)`` and
``row(t, x)`` (a stored trajectory row).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from math import isfinite
from typing import Any

import numpy as np

from ..barriers import Barrier
from ..codegen import NSTAGES, A, B, E, P, _Kernels, controller_function
from ..systems import ControlAffineSystem
from ..triggers import Monitor
from .monitor import brent

__all__ = ["PlainKernel", "FastKernel", "initial_step"]


class PlainKernel:
    """The numpy kernel: any callables ``f``, ``g``, barriers and trigger monitors."""

    path = "plain"

    def __init__(self, system: ControlAffineSystem, mon: Monitor, bars: Sequence[Barrier]):
        self.f, self.g = system.f, system.g
        self.n = system.nstates
        self.mon = mon
        self.bars = list(bars)
        self._K = np.empty((NSTAGES + 1, self.n))

    # representations
    def from_array(self, x: np.ndarray) -> np.ndarray:
        return np.array(x, dtype=float)

    def to_array(self, x: np.ndarray) -> np.ndarray:
        return x

    def input(self, u: np.ndarray) -> np.ndarray:
        return u

    def reset(self, x_i: np.ndarray, u_i: np.ndarray) -> None:
        """The monitor holds ``x_i``, ``u_i`` (``mon.reset`` is called by the driver)."""

    def begin(self, x, u, x_np: np.ndarray, u_np: np.ndarray):
        """An event at ``x`` with input ``u``: ``reset``, then ``(rhs(x, u), watch_at(x))``."""
        return self.rhs(x, u), self.watch_at(x)

    # the flow and one step
    def rhs(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(self.f(x), dtype=float) + np.asarray(self.g(x), dtype=float) @ u

    def step(self, h: float, rtol: float, atol: float, x, xdot, u):
        K = self._K
        f, g = self.f, self.g
        K[0] = xdot
        for s in range(1, NSTAGES):
            y = x + (K[:s].T @ A[s, :s]) * h
            K[s] = f(y) + g(y) @ u
        x_new = x + h * (K[:-1].T @ B)
        xdot_new = f(x_new) + g(x_new) @ u
        K[-1] = xdot_new
        scale = atol + rtol * np.maximum(np.abs(x), np.abs(x_new))
        err_vec = (K.T @ E) * h / scale
        err = math.sqrt(float(np.dot(err_vec, err_vec)) / self.n)
        if not err <= 1.0:
            return (err if math.isfinite(err) else math.inf), None, None, None
        return err, x_new, np.asarray(xdot_new, dtype=float), K.T @ P

    def dense(self, th: float, h: float, x, Q) -> np.ndarray:
        return x + h * (Q @ np.array([th, th * th, th**3, th**4]))

    def dense_many(self, ths: Sequence[float], h: float, x, Q) -> np.ndarray:
        T = np.asarray(ths, dtype=float)[:, None]
        powers = np.hstack([T, T * T, T**3, T**4])
        return x[None, :] + h * (powers @ Q.T)

    # watched functions
    def _rows(self, X: np.ndarray) -> list[list[float]]:
        N, n = X.shape
        nb = len(self.bars)
        nt = self.mon.nterms if self.mon.monitored else 0
        out = np.empty((N, nb + nt + n))
        for c, bar in enumerate(self.bars):
            out[:, c] = bar.values(X) - bar.offset
        if nt:
            out[:, nb : nb + nt] = np.asarray(self.mon.terms(X), dtype=float).reshape(N, nt)
        out[:, nb + nt :] = X
        return out.tolist()

    def watch_at(self, x) -> list[float]:
        return self._rows(np.asarray(x, dtype=float)[None, :])[0]

    def watch_th(self, th: float, h: float, x, Q) -> list[float]:
        return self._rows(self.dense(th, h, x, Q)[None, :])[0]

    def watch_many(self, ths: Sequence[float], h: float, x, Q) -> list[list[float]]:
        return self._rows(self.dense_many(ths, h, x, Q))

    def watch_fn(self, h: float, x, Q):
        return lambda th: self._rows(self.dense(th, h, x, Q)[None, :])[0]

    def watch_col(self, h: float, x, Q, c: int, memo: dict):
        def col(th: float) -> float:
            row = memo[th] = self._rows(self.dense(th, h, x, Q)[None, :])[0]
            return row[c]

        return col

    def root(self, h: float, x, Q, c: int, memo: dict, a: float, b: float, fa: float, fb: float):
        """``brent(watch_col(h, x, Q, c, memo), a, b, fa, fb)`` evaluating only column ``c``.

        The same values (the same batch calls on one row), so the same iterates.
        """
        nb = len(self.bars)
        dense = self.dense
        if c < nb:
            bar = self.bars[c]

            def f(th: float) -> float:
                return float((bar.values(dense(th, h, x, Q)[None, :]) - bar.offset)[0])
        else:
            term, j = self.mon.term, c - nb

            def f(th: float) -> float:
                return float(term(dense(th, h, x, Q)[None, :], j)[0])

        # (the row at the root is not kept: of the roots of a step only the earliest is
        # the event, and scan_step computes its row through watch_col, the same floats)
        return brent(f, a, b, fa, fb)

    def root_on(self, cur: list):
        """:meth:`root` on the step held in ``cur = [h, x, Q]``: ``(c, memo, a, b, fa, fb)
        -> theta``, the scan's root finder."""

        def root(c: int, memo: dict, a: float, b: float, fa: float, fb: float) -> float:
            return self.root(cur[0], cur[1], cur[2], c, memo, a, b, fa, fb)

        return root

    # small helpers
    def norm(self, v) -> float:
        return math.hypot(*v.tolist())

    def state(self, row, nw: int) -> np.ndarray:
        """The state part of a watch row."""
        return np.array(row[nw:], dtype=float)

    def bad(self, x, bound: float) -> bool:
        return not bool(np.all(np.isfinite(x))) or float(np.max(np.abs(x))) > bound

    def row(self, t: float, x) -> list[float]:
        return [t, *x.tolist()]


class FastKernel:
    """The generated-code kernel (expression systems, barriers and triggers)."""

    path = "fast"

    def __init__(self, kern: _Kernels, n: int, ctrl: Any = None):
        self.k = kern
        self.n = n
        #: the controller as generated float code on the state tuple (``None``: the
        #: controller is called; ``codegen.controller_function``)
        self.ctrl_t = None if ctrl is None else controller_function(ctrl, kern)
        self._targs: tuple[float, ...] = ()
        # the hot path: generated functions on tuples, no wrapper
        self.step = kern.step_t
        self.rhs = kern.rhs_t
        self.norm = kern.norm_t  # (sqrt of the sum in order: the compiled segment's norm)
        self.bad = kern.bad_t  # (outside |x_i| <= bound, or NaN)

    def from_array(self, x: np.ndarray) -> tuple[float, ...]:
        return tuple(np.asarray(x, dtype=float).tolist())

    def to_array(self, x) -> np.ndarray:
        return np.asarray(x)  # (a tuple of floats: a new float64 array)

    def input(self, u: np.ndarray) -> tuple[float, ...]:
        return tuple(u.tolist())

    def reset(self, x_i: np.ndarray, u_i: np.ndarray) -> None:
        self._targs = (*x_i.tolist(), *u_i.tolist())
        # the watched functions of this interval, (x_i, u_i) bound (same code as the methods)
        self.watch_at, self.watch_many = self.k.bind(*self._targs)

    def begin(self, x, u, x_np: np.ndarray, u_np: np.ndarray):
        """``reset(x_np, u_np)``, then ``(rhs(x, u), watch_at(x))``, in one generated call."""
        targs = self._targs = (*x, *u)  # (the floats of x_np and u_np)
        self.watch_at, self.watch_many, xdot, row0 = self.k.begin(*targs)
        return xdot, row0

    def begin_nominal(self, x):
        """The generated nominal controller at ``x`` (:attr:`ctrl_t`), then :meth:`begin`.

        Returns ``(u, xdot, row0)``, or ``None`` when ``u`` is not a finite float (then
        nothing is set: the controller itself reports it). Raises what the generated
        code raises (a math error), which means the same.
        """
        u = self.ctrl_t(x)
        if not isfinite(sum(u)):
            return None
        targs = self._targs = (*x, *u)
        self.watch_at, self.watch_many, xdot, row0 = self.k.begin(*targs)
        return u, xdot, row0

    def rhs(self, x, u):
        return self.k.rhs(*x, *u)

    def step(self, h: float, rtol: float, atol: float, x, xdot, u):
        r = self.k.step(h, rtol, atol, *x, *xdot, *u)
        if len(r) == 1:
            return r[0], None, None, None
        n = self.n
        return r[0], r[1 : 1 + n], r[1 + n : 1 + 2 * n], r[1 + 2 * n :]

    def dense(self, th: float, h: float, x, Q):
        return self.k.dense(th, h, *x, *Q)

    def dense_many(self, ths: Sequence[float], h: float, x, Q) -> list[tuple[float, ...]]:
        return self.k.dense_many(ths, h, *x, *Q)

    def watch_at(self, x) -> tuple[float, ...]:
        return self.k.watch(*x, *self._targs)

    def watch_th(self, th: float, h: float, x, Q) -> tuple[float, ...]:
        return self.k.th_t(th, h, x, Q, self._targs)

    def watch_many(self, ths: Sequence[float], h: float, x, Q) -> list[tuple[float, ...]]:
        return self.k.watch_many(ths, h, *x, *Q, *self._targs)

    def watch_fn(self, h: float, x, Q):
        return self.k.watch_fn(h, *x, *Q, *self._targs)

    def watch_col(self, h: float, x, Q, c: int, memo: dict):
        return self.k.col_t(h, x, Q, self._targs, c, memo)

    def watch_val(self, h: float, x, Q, c: int):
        """``theta -> row[c]`` on one step, computing only what column ``c`` needs (the
        values of :meth:`watch_col`, no row kept)."""
        return self.k.vals_t[c](h, x, Q, self._targs)

    def root(self, h: float, x, Q, c: int, memo: dict, a: float, b: float, fa: float, fb: float):
        """``brent(watch_col(h, x, Q, c, memo), a, b, fa, fb)``, generated with the rows inlined."""
        return self.k.root_t(h, x, Q, self._targs, c, memo, a, b, fa, fb)

    def root_on(self, cur: list):
        """:meth:`root` on the step held in ``cur = [h, x, Q]``: ``(c, memo, a, b, fa, fb)
        -> theta``, the scan's root finder (the generated function of column ``c``, called
        directly)."""
        roots = self.k.roots_t

        def root(c: int, memo: dict, a: float, b: float, fa: float, fb: float) -> float:
            return roots[c](cur[0], cur[1], cur[2], self._targs, memo, a, b, fa, fb)

        return root

    def state(self, row, nw: int) -> tuple[float, ...]:
        """The state part of a watch row."""
        return tuple(row[nw:])

    def row(self, t: float, x) -> tuple[float, ...]:
        return (t, *x)


def initial_step(
    x: np.ndarray, xdot: np.ndarray, t_final: float, rtol: float, atol: float
) -> float:
    """The first step size (the rule of scipy's ``select_initial_step``, first part)."""
    x = np.asarray(x, dtype=float)
    xdot = np.asarray(xdot, dtype=float)
    scale = atol + rtol * np.abs(x)
    d0 = float(np.sqrt(np.mean((x / scale) ** 2)))
    d1 = float(np.sqrt(np.mean((xdot / scale) ** 2)))
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    return min(h0, t_final)

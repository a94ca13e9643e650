"""The safe controller ``k(x)``: a CBF-QP safety filter around a nominal controller.

``k(x) = argmin_u 1/2 |u - k_nom(x)|_W^2  s.t.  Lfh_j(x) + Lgh_j(x) u >= -alpha_j(h_j(x)) + d``
for every barrier ``j``, and ``u_min <= u <= u_max`` when the system has a box.
The QP goes to a backend of :mod:`safefilter.qp` chosen by name.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .barriers import Barrier
from .class_k import ClassK, Linear, make_class_k
from .errors import ConfigError, InfeasibleError, ShapeError
from .qp import QPProblem, get_solver
from .systems import ControlAffineSystem

__all__ = ["FilterResult", "Controller", "NominalController", "CBFQPFilter", "INFEASIBLE_POLICIES"]

INFEASIBLE_POLICIES = ("raise", "relax", "hold")


@dataclass
class FilterResult:
    """One evaluation of the safe controller.

    Attributes
    ----------
    u : ndarray, shape (m,)
        The input to hold.
    status : str
        ``"solved"``, ``"nominal"`` (no filter), ``"relaxed"`` (slack used),
        ``"held"`` (infeasible, previous input kept), ``"infeasible"`` or ``"failed"``.
    solve_time : float
        Seconds spent in the QP backend (0 without a filter).
    solver : str
        Backend that produced ``u``.
    u_nominal : ndarray, shape (m,)
        ``k_nom(x)``.
    slack : float
        Constraint relaxation used by the ``relax`` policy (0 otherwise).
    """

    u: np.ndarray
    status: str
    solve_time: float = 0.0
    solver: str = ""
    u_nominal: np.ndarray | None = None
    slack: float = 0.0
    message: str = ""

    @property
    def ok(self) -> bool:
        """True when ``u`` is an input the run may hold."""
        return self.status in ("solved", "nominal", "relaxed", "held")


class Controller:
    """Protocol of the safe controller used by the simulator: ``solve(x, u_prev) -> FilterResult``."""

    system: ControlAffineSystem

    def solve(self, x: np.ndarray, u_prev: np.ndarray | None = None) -> FilterResult:
        raise NotImplementedError

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The input ``k(x)``, shape ``(m,)``."""
        return self.solve(np.asarray(x, dtype=float)).u


def _nominal_fn(
    nominal: Callable[[np.ndarray], Any] | None, system: ControlAffineSystem
) -> Callable[[np.ndarray], np.ndarray]:
    m = system.ninputs
    if nominal is None:
        zero = np.zeros(m)
        return lambda x: zero
    if not callable(nominal):
        raise ConfigError(f"nominal controller must be callable, got {type(nominal).__name__}")
    x = np.zeros(system.nstates) if system.test_state is None else np.asarray(system.test_state)
    out = np.asarray(nominal(x), dtype=float)
    if out.shape == () and m == 1:
        return lambda x: np.asarray(nominal(x), dtype=float).reshape(1)
    if out.shape != (m,):
        raise ShapeError(f"nominal controller returned shape {out.shape}, expected ({m},)")
    return lambda x: np.asarray(nominal(x), dtype=float)


class NominalController(Controller):
    """``k(x) = k_nom(x)`` with no filter, clipped to the input box when there is one."""

    def __init__(self, system: ControlAffineSystem, nominal: Callable[[np.ndarray], Any]) -> None:
        self.system = system
        self.nominal = _nominal_fn(nominal, system)
        self.barriers: list[Barrier] = []

    def solve(self, x: np.ndarray, u_prev: np.ndarray | None = None) -> FilterResult:
        un = self.nominal(x)
        return FilterResult(self.system.clip(un), "nominal", 0.0, "none", un)


class CBFQPFilter(Controller):
    """CBF-QP safety filter.

    Parameters
    ----------
    system : ControlAffineSystem
        The plant ``x' = f(x) + g(x) u`` (its box, if any, enters the QP).
    barriers : Barrier or sequence of Barrier
        One QP row per barrier.
    nominal : callable, optional
        ``k_nom(x) -> (m,)``; zero when omitted.
    alpha : ClassK or sequence of ClassK
        Extended class-K function of the constraint (one for all barriers or one each).
    margin : float
        ``d >= 0`` in ``-alpha(h) + d``, the strong margin.
    weight : array_like, optional
        ``W``: a positive vector (diagonal) or an SPD ``(m, m)`` matrix; identity by default.
    solver : str
        Backend name (``auto``, ``closed_form``, ``daqp``, ``osqp``, ``quadprog``,
        ``cvxpy``, ``qpsolvers:<name>``, ``fallback``).
    on_infeasible : {"raise", "relax", "hold"}
        What to do when the QP has no solution: raise :class:`InfeasibleError`;
        ``relax`` the barrier rows with one slack ``s >= 0`` penalised by
        ``relax_penalty * s**2 / 2``; or ``hold`` the previous input.
    relax_penalty : float
        Penalty of the slack for ``relax``.
    solver_options : dict, optional
        Passed to the backend.

    Examples
    --------
    >>> import numpy as np
    >>> from safefilter import systems, barriers
    >>> sys = systems.ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2)
    >>> disk = barriers.Barrier(lambda x: x @ x - 1.0, lambda x: 2 * x, 2)
    >>> k = CBFQPFilter(sys, disk, nominal=lambda x: -x, alpha=Linear(1.0))
    >>> k(np.array([2.0, 0.0])).round(6)
    array([-0.75,  0.  ])
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        barriers: Barrier | Sequence[Barrier],
        nominal: Callable[[np.ndarray], Any] | None = None,
        alpha: ClassK | Sequence[ClassK] | dict | None = None,
        margin: float = 0.0,
        weight: Any = None,
        solver: str = "auto",
        on_infeasible: str = "raise",
        relax_penalty: float = 1e4,
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        self.system = system
        self.barriers = [barriers] if isinstance(barriers, Barrier) else list(barriers)
        if not self.barriers:
            raise ConfigError("a CBF-QP filter needs at least one barrier")
        for b in self.barriers:
            if b.nstates != system.nstates:
                raise ShapeError(
                    f"barrier {b.name!r} is defined on {b.nstates} states, expected {system.nstates}"
                )
        nb = len(self.barriers)
        if alpha is None:
            alpha = Linear(1.0)
        if isinstance(alpha, (ClassK, dict)):
            self.alphas = [make_class_k(alpha)] * nb
        else:
            self.alphas = [make_class_k(a) for a in alpha]
            if len(self.alphas) != nb:
                raise ConfigError(
                    f"expected {nb} alpha functions (one per barrier), got {len(self.alphas)}"
                )
        if not (np.isfinite(margin) and margin >= 0):
            raise ConfigError(
                f"margin d must be a non-negative number, got {margin!r}", key="margin"
            )
        self.margin = float(margin)
        if on_infeasible not in INFEASIBLE_POLICIES:
            raise ConfigError(
                f"unknown policy {on_infeasible!r}; choose one of {', '.join(INFEASIBLE_POLICIES)}",
                key="on_infeasible",
            )
        self.on_infeasible = on_infeasible
        if not (np.isfinite(relax_penalty) and relax_penalty > 0):
            raise ConfigError(f"relax_penalty must be positive, got {relax_penalty!r}")
        self.relax_penalty = float(relax_penalty)
        m = system.ninputs
        self.P = self._weight(weight, m)
        self.nominal = _nominal_fn(nominal, system)
        self.solver_name = solver
        self.backend = get_solver(solver, **(solver_options or {}))
        self._relax_backend = None
        self._lb = system.u_min
        self._ub = system.u_max

    @staticmethod
    def _weight(weight: Any, m: int) -> np.ndarray:
        if weight is None:
            return np.eye(m)
        W = np.asarray(weight, dtype=float)
        if W.ndim == 0:
            W = np.full(m, float(W))
        if W.shape == (m,):
            if np.any(W <= 0) or not np.all(np.isfinite(W)):
                raise ConfigError(
                    f"weight entries must be positive, got {W.tolist()}", key="weight"
                )
            return np.diag(W)
        if W.shape != (m, m):
            raise ConfigError(
                f"weight has shape {W.shape}, expected ({m},) or ({m}, {m})", key="weight"
            )
        if not np.allclose(W, W.T) or np.linalg.eigvalsh(W).min() <= 0:
            raise ConfigError("weight matrix must be symmetric positive definite", key="weight")
        return W

    def constraints(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """QP rows at ``x`` in the form ``G u <= h``: ``G = -Lgh``, ``h = Lfh + alpha(h) - d``.

        Returns
        -------
        G : ndarray, shape (nbarriers, m)
        h : ndarray, shape (nbarriers,)
        """
        fx = self.system.f(x)
        gx = self.system.g(x)
        nb = len(self.barriers)
        G = np.empty((nb, self.system.ninputs))
        hv = np.empty(nb)
        for j, (bar, alpha) in enumerate(zip(self.barriers, self.alphas)):
            dh = bar.gradient(x)
            G[j] = -(dh @ gx)
            hv[j] = float(dh @ fx) + alpha(bar(x)) - self.margin
        return G, hv

    def problem(self, x: np.ndarray) -> tuple[QPProblem, np.ndarray]:
        """The QP at ``x`` and the nominal input ``(m,)``."""
        un = self.nominal(x)
        G, hv = self.constraints(x)
        q = -(self.P @ un)
        if q.shape == (self.P.shape[0],) and q.dtype == np.float64:
            # hot path: every array is float64 of the right shape (built here or validated
            # at construction), so skip QPProblem's re-validation (~3 us per event)
            return QPProblem.trusted(self.P, q, G, hv, self._lb, self._ub), un
        return QPProblem(self.P, q, G, hv, self._lb, self._ub), un

    def solve(self, x: np.ndarray, u_prev: np.ndarray | None = None) -> FilterResult:
        """Solve the QP at ``x``; apply the infeasibility policy when it has no solution."""
        prob, un = self.problem(x)
        sol = self.backend.solve(prob)
        if sol.found and sol.x is not None:
            return FilterResult(np.asarray(sol.x, float), "solved", sol.solve_time, sol.solver, un)
        if self.on_infeasible == "raise":
            raise InfeasibleError(
                f"CBF-QP {sol.status} at x = {np.array2string(x, precision=6)} "
                f"(solver {sol.solver}: {sol.message})"
            )
        if self.on_infeasible == "hold":
            u = self.system.clip(un) if u_prev is None else u_prev
            return FilterResult(u, "held", sol.solve_time, sol.solver, un, message=sol.status)
        return self._relaxed(prob, un, sol.solve_time)

    def _relaxed(self, prob: QPProblem, un: np.ndarray, spent: float) -> FilterResult:
        m = self.system.ninputs
        if self._relax_backend is None:
            self._relax_backend = get_solver("fallback")
        P = np.zeros((m + 1, m + 1))
        P[:m, :m] = self.P
        P[m, m] = self.relax_penalty
        q = np.concatenate([prob.q, [0.0]])
        G = np.hstack([prob.G, -np.ones((prob.G.shape[0], 1))])
        lb = np.concatenate([np.full(m, -np.inf) if prob.lb is None else prob.lb, [0.0]])
        ub = np.concatenate([np.full(m, np.inf) if prob.ub is None else prob.ub, [np.inf]])
        t0 = time.perf_counter()
        sol = self._relax_backend.solve(QPProblem(P, q, G, prob.h, lb, ub))
        spent += time.perf_counter() - t0 if sol.solve_time <= 0 else sol.solve_time
        if not sol.found or sol.x is None:
            return FilterResult(
                self.system.clip(un), "failed", spent, sol.solver, un, message=sol.message
            )
        z = np.asarray(sol.x, float)
        return FilterResult(z[:m], "relaxed", spent, sol.solver, un, slack=float(max(z[m], 0.0)))

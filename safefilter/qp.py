"""Small dense quadratic programs of a CBF safety filter, and the backends that solve them.

Every event of a safety filter solves

.. math::

    \\min_u \\tfrac12 u^\\top P u + q^\\top u
    \\quad\\text{s.t.}\\quad G u \\le h,\\; lb \\le u \\le ub

with ``m = 1..10`` inputs and ``p = 1..20`` rows, thousands of times with the same
structure and new numbers, so the per-call overhead of the backend matters.

The module is modelled on :mod:`qpsolvers`: one entry point (:func:`solve_qp`, or
:func:`get_solver` for a reusable backend) dispatching by name through a registry.

Backends (``available_solvers()`` lists those usable now):

``closed_form``
    Exact formulas, no iterations: no row, or one row with no box, or one row with a
    box when ``P`` is diagonal (exact breakpoint search). The floor of the per-call
    cost. Raises :class:`~safefilter.errors.SolverError` on a problem it does not
    apply to (a usage error, see :func:`closed_form_applies`).
``daqp``
    The dual active-set solver DAQP called directly. Exact; infeasibility is reliable.
``osqp``
    OSQP (ADMM), set up once per structure, then only updated (warm started).
``quadprog``
    Goldfarb-Idnani dual active set. Exact; infeasibility is reliable.
``cvxpy``
    A DPP-parameterised cvxpy problem built once per structure (Clarabel by default).
``qpsolvers:<name>``
    Any solver of :data:`qpsolvers.available_solvers`, through
    :func:`qpsolvers.solve_problem` (rebuilt every call; for comparisons, not speed).
``auto``
    ``closed_form`` when it applies, else ``daqp`` (else ``osqp``).
``fallback``
    A chain (default ``daqp -> osqp -> cvxpy``), see :class:`FallbackBackend`.

Statuses
--------
``QPSolution.status`` is ``"solved"``, ``"infeasible"`` or ``"failed"``; backends never
raise on non-convergence or infeasibility. Choices per backend:

* ``daqp``: exit flag 1 (optimal) and 2 (soft optimal; cannot occur since no soft
  constraints are passed) -> solved, -1 -> infeasible, any other flag (cycling,
  unbounded, iteration limit, non-convex, ...) -> failed.
* ``osqp``: ``solved`` -> solved; ``solved inaccurate`` -> solved only if the iterate
  is *verified*: constraint violation and stationarity residual ``|P x + q + A^T y|``
  both below ``verify_tol`` (default 1e-6), else failed; ``primal infeasible`` (also
  the inaccurate variant) -> infeasible; anything else -> failed.
* ``quadprog``: a returned solution -> solved; ``ValueError('constraints are
  inconsistent, no solution')`` -> infeasible; other errors (``P`` not positive
  definite) -> failed.
* ``cvxpy``: ``optimal`` -> solved; ``optimal_inaccurate`` -> solved only if the point
  satisfies the constraints to ``verify_tol`` (no dual check), else failed;
  ``infeasible`` / ``infeasible_inaccurate`` -> infeasible; anything else (or a
  ``cvxpy.error.SolverError``) -> failed.
* ``qpsolvers:<name>``: ``found`` -> solved; otherwise infeasible when the solver's own
  status says *primal* infeasible (osqp, clarabel, scs through ``Solution.extras`` or
  their warning), or for quadprog/daqp when qpsolvers swallowed their infeasibility
  verdict without a warning; anything else -> failed. For the solvers whose status
  qpsolvers hides (``highs``, ``scs``, ``cvxopt``, ``ecos``, ...), a "not found" answer
  is followed by a feasibility LP of the constraints (:func:`scipy.optimize.linprog`
  with HiGHS): when it proves them empty the status is ``"infeasible"``, so
  ``qpsolvers:highs`` says infeasible on infeasible problems. SCS often stops at
  ``solved inaccurate`` on them instead of "not found", so ``qpsolvers:scs`` may still
  report them as failed (``reports_infeasible`` is False for it only).

Non-finite numbers and backend state
------------------------------------
* :class:`QPProblem` rejects NaN anywhere and infinities in ``P``, ``q``, ``G``
  (:class:`~safefilter.errors.NonFiniteError`); ``h`` may hold ``+inf`` (a void row),
  ``lb``/``ub`` may hold infinities.
* Every backend's :meth:`~QPBackend.solve` is wrapped (by ``QPBackend.__init_subclass__``,
  so backends registered by users are too): a ``"solved"`` answer whose ``x`` is not a
  finite ``(m,)`` array becomes ``"failed"``; after a ``"failed"`` answer the backend
  resets itself (:meth:`~QPBackend.reset`: OSQP drops its workspace, cvxpy its problem), so a
  bad solve never poisons the next one. An ``"infeasible"`` answer keeps the state (a
  certificate, not a breakdown: the next solve after one matches a fresh backend).
* Problems built with :meth:`QPProblem.trusted` (unchecked) are checked for finiteness
  once by the wrapper: NaN data gives ``"failed"`` on every backend without calling the
  solver (a NaN written into OSQP's workspace would outlive the call, and the active-set
  and closed-form methods would return a finite but wrong "solved").
* :meth:`QPBackend.reset` gives fresh state on demand (a filter calls it at the start of
  each simulation run).

``QPBackend.reports_infeasible`` tells whether a backend reliably says ``"infeasible"``
(rather than ``"failed"``) on an infeasible problem; ``QPBackend.exact`` whether its
infeasibility verdict is exact (an active-set or closed-form method), which
:class:`FallbackBackend` trusts without retrying.

``QPSolution.solve_time`` is measured with :func:`time.perf_counter` around the
third-party solver calls only (``daqp.solve``; OSQP ``update`` + ``solve``;
``cvxpy.Problem.solve``; ...) and, for ``closed_form``, around the computation.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import math
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from time import perf_counter
from typing import Any, ClassVar

import numpy as np

from .errors import (
    ConfigError,
    NonFiniteError,
    ShapeError,
    SolverError,
    SolverFallbackWarning,
    UnknownSolverError,
)
from .numeric import all_finite, fmt

__all__ = [
    "QPProblem",
    "QPSolution",
    "QPBackend",
    "ClosedFormBackend",
    "DaqpBackend",
    "OsqpBackend",
    "QuadprogBackend",
    "CvxpyBackend",
    "QpsolversBackend",
    "AutoBackend",
    "FallbackBackend",
    "register_backend",
    "available_solvers",
    "get_solver",
    "solve_qp",
    "closed_form_applies",
    "SOLVED",
    "INFEASIBLE",
    "FAILED",
]

SOLVED = "solved"
INFEASIBLE = "infeasible"
FAILED = "failed"

_INF = math.inf
_isfinite = math.isfinite


# --------------------------------------------------------------------------- problem


def _as_vector(name: str, value: Any, m: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 and m == 1:
        arr = arr.reshape(1)
    if arr.shape != (m,):
        raise ShapeError(f"QPProblem.{name}: got {arr.shape}, expected ({m},)")
    return arr


def _reject(name: str, arr: np.ndarray, allow: str = "") -> None:
    """NonFiniteError unless ``arr`` is finite (``allow``: "+inf" or "inf" also accepted)."""
    if all_finite(arr):
        return
    bad = np.isnan(arr)
    if allow == "+inf":
        bad |= np.isneginf(arr)
    elif allow != "inf":
        bad |= np.isinf(arr)
    if bad.any():
        what = f"QPProblem.{name}"
        kind = {"": "finite", "+inf": "finite or +inf", "inf": "not NaN"}[allow]
        raise NonFiniteError(f"{what}: got {fmt(arr)}, expected entries that are {kind}", what, arr)


def _problem_finite(pr: QPProblem) -> bool:
    """True when ``pr`` holds no NaN and no infinity outside ``h`` (+inf) and the bounds."""
    if not (all_finite(pr.P) and all_finite(pr.q)):
        return False
    if pr.G is not None:
        if not all_finite(pr.G):
            return False
        if not all_finite(pr.h) and (np.isnan(pr.h).any() or np.isneginf(pr.h).any()):
            return False
    for v in (pr.lb, pr.ub):
        if v is not None and not all_finite(v) and np.isnan(v).any():
            return False
    return True


@dataclass(frozen=True)
class QPProblem:
    """``min 1/2 u^T P u + q^T u  s.t.  G u <= h, lb <= u <= ub``.

    Arrays are converted to float64 on construction (no copy when they already are).
    ``G``/``h`` with zero rows are normalised to ``None``; ``lb``/``ub`` may be ``None``
    or contain infinities. ``P`` must be symmetric positive definite (not checked).
    NaN anywhere, and infinities in ``P``, ``q``, ``G`` or ``-inf`` in ``h``, raise
    :class:`~safefilter.errors.NonFiniteError` naming the array.
    Do not mutate the arrays after construction: backends cache by value of ``P`` but
    properties such as :attr:`has_box` are computed once.
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray | None = None
    h: np.ndarray | None = None
    lb: np.ndarray | None = None
    ub: np.ndarray | None = None

    def __post_init__(self) -> None:
        P = np.asarray(self.P, dtype=float)
        if P.ndim == 0:
            P = P.reshape(1, 1)
        if P.ndim != 2 or P.shape[0] != P.shape[1]:
            raise ShapeError(f"QPProblem.P: got {P.shape}, expected a square (m, m) matrix")
        m = P.shape[0]
        if m == 0:
            raise ShapeError("QPProblem.P: got (0, 0), a QP needs at least one variable")
        s = object.__setattr__
        s(self, "P", P)
        s(self, "q", _as_vector("q", self.q, m))
        G, h = self.G, self.h
        if G is None:
            if h is not None and np.size(h) != 0:
                raise ShapeError("QPProblem.h given without G")
            G = h = None
        else:
            G = np.asarray(G, dtype=float)
            if G.ndim == 1 and G.shape[0] == m:
                G = G.reshape(1, m)
            if G.ndim != 2 or G.shape[1] != m:
                raise ShapeError(f"QPProblem.G: got {G.shape}, expected (p, {m})")
            if h is None:
                raise ShapeError("QPProblem.G given without h")
            h = _as_vector("h", h, G.shape[0]) if G.shape[0] else None
            if G.shape[0] == 0:
                G = None
        s(self, "G", G)
        s(self, "h", h)
        if self.lb is not None:
            s(self, "lb", _as_vector("lb", self.lb, m))
        if self.ub is not None:
            s(self, "ub", _as_vector("ub", self.ub, m))
        _reject("P", P)
        _reject("q", self.q)
        if G is not None:
            _reject("G", G)
            _reject("h", h, "+inf")
        if self.lb is not None:
            _reject("lb", self.lb, "inf")
        if self.ub is not None:
            _reject("ub", self.ub, "inf")
        s(self, "_checked", True)

    @classmethod
    def trusted(
        cls,
        P: np.ndarray,
        q: np.ndarray,
        G: np.ndarray | None = None,
        h: np.ndarray | None = None,
        lb: np.ndarray | None = None,
        ub: np.ndarray | None = None,
        *,
        finite: bool = False,
    ) -> QPProblem:
        """Build without conversions or checks (~0.3 us instead of ~3 us): for hot loops.

        The caller guarantees what the validating constructor would establish: float64
        arrays, ``P`` of shape ``(m, m)``, ``q``/``lb``/``ub`` of shape ``(m,)`` (or
        ``None``), and ``G`` ``(p, m)`` with ``h`` ``(p,)`` and ``p >= 1``, or both
        ``None``. :class:`~safefilter.filter.CBFQPFilter` uses it for the QP of every
        event, whose arrays it builds itself.

        Finiteness is the one property still checked, once, by the first backend that
        sees the problem (non-finite data -> ``"failed"``, solver not called), unless
        ``finite=True`` says the caller has checked it (the filter checks every user
        function first).
        """
        self = object.__new__(cls)
        self.__dict__.update(P=P, q=q, G=G, h=h, lb=lb, ub=ub, _checked=finite)
        return self

    @property
    def nvars(self) -> int:
        """Number of variables ``m``."""
        return self.P.shape[0]

    @property
    def nrows(self) -> int:
        """Number of general rows ``p`` (0 when there is none)."""
        return 0 if self.G is None else self.G.shape[0]

    @cached_property
    def has_box(self) -> bool:
        """True when some bound in ``lb``/``ub`` is finite."""
        return bool(
            (self.lb is not None and np.isfinite(self.lb).any())
            or (self.ub is not None and np.isfinite(self.ub).any())
        )

    @cached_property
    def structure(self) -> tuple:
        """``(m, p, finite-lb mask, finite-ub mask)``: what stateful backends set up for."""
        m = self.nvars
        lbm = (False,) * m if self.lb is None else tuple(np.isfinite(self.lb).tolist())
        ubm = (False,) * m if self.ub is None else tuple(np.isfinite(self.ub).tolist())
        return (m, self.nrows, lbm, ubm)

    def lb_or_inf(self) -> np.ndarray:
        return np.full(self.nvars, -_INF) if self.lb is None else self.lb

    def ub_or_inf(self) -> np.ndarray:
        return np.full(self.nvars, _INF) if self.ub is None else self.ub

    def max_violation(self, x: np.ndarray) -> float:
        """Largest violation of the rows and bounds at ``x`` (0 when feasible)."""
        v = 0.0
        if self.G is not None:
            v = max(v, float(np.max(self.G @ x - self.h)))
        if self.lb is not None:
            v = max(v, float(np.max(self.lb - x)))
        if self.ub is not None:
            v = max(v, float(np.max(x - self.ub)))
        return v


@dataclass
class QPSolution:
    """Result of one QP solve. ``x`` is ``None`` unless ``status == "solved"``."""

    x: np.ndarray | None
    status: str
    solver: str
    solve_time: float
    message: str = ""
    iterations: int | None = None

    @property
    def found(self) -> bool:
        return self.status == SOLVED


# --------------------------------------------------------------------------- backends


def _guarded(solve: Callable[[Any, QPProblem], QPSolution]) -> Callable:
    """Wrap a backend's ``solve``: a non-finite "solved" ``x`` is a failure, and a
    failure resets the backend (see the module docstring)."""

    @functools.wraps(solve)
    def solve_checked(self: QPBackend, problem: QPProblem) -> QPSolution:
        d = problem.__dict__
        if not d.get("_checked", False):  # a trusted problem: check its data once
            if not _problem_finite(problem):
                return QPSolution(
                    None,
                    FAILED,
                    self.name,
                    0.0,
                    f"{self.name}: non-finite problem data (NaN, or an infinity outside h "
                    "and the bounds); solver not called",
                )
            d["_checked"] = True
        sol = solve(self, problem)
        if sol.status == SOLVED:
            x = sol.x
            if x is not None and type(x) is not np.ndarray:
                x = sol.x = np.asarray(x, dtype=float)
            if x is not None and x.shape == (problem.P.shape[0],) and all_finite(x):
                return sol
            sol = QPSolution(
                None,
                FAILED,
                sol.solver,
                sol.solve_time,
                f"{sol.solver}: returned 'solved' with a non-finite or misshapen x = {fmt(x)}",
                sol.iterations,
            )
        self._recover(sol.status)
        return sol

    solve_checked._guarded = True  # type: ignore[attr-defined]
    return solve_checked


class QPBackend(ABC):
    """A QP solver. Instances may keep state (set-up workspaces): one per filter.

    :meth:`solve` never raises on non-convergence or infeasibility; it reports them in
    :attr:`QPSolution.status`. Every subclass's ``solve`` is wrapped so that a
    ``"solved"`` answer always has a finite ``x`` and a ``"failed"`` one resets the
    backend (:meth:`reset`).
    """

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        solve = cls.__dict__.get("solve")
        if solve is not None and not getattr(solve, "_guarded", False):
            cls.solve = _guarded(solve)  # type: ignore[method-assign]

    name: ClassVar[str] = "?"
    #: options accepted by the constructor, with their defaults
    options_defaults: ClassVar[Mapping[str, Any]] = {}
    #: reports "infeasible" (rather than "failed") on infeasible problems
    reports_infeasible: ClassVar[bool] = True
    #: the infeasibility verdict is exact (active-set / closed form): no need to retry
    exact: ClassVar[bool] = False

    def __init__(self, **options: Any) -> None:
        unknown = sorted(set(options) - set(self.options_defaults))
        if unknown:
            accepted = ", ".join(sorted(self.options_defaults)) or "none"
            raise ConfigError(
                f"unknown option(s) {', '.join(map(repr, unknown))} for QP solver "
                f"'{self.name}'; accepted: {accepted}"
            )
        self.options: dict[str, Any] = {**self.options_defaults, **options}

    @abstractmethod
    def solve(self, problem: QPProblem) -> QPSolution:
        """Solve ``problem``; see the module docstring for the status conventions."""

    def reset(self) -> None:
        """Drop every state kept between calls (workspaces, caches, warm starts).

        The next :meth:`solve` behaves as on a new instance. Called automatically after
        a ``"failed"`` solve; call it between independent runs. A stateless backend has
        nothing to drop.
        """
        return None

    def _recover(self, status: str) -> None:
        """After a non-solved answer: reset on ``"failed"``."""
        if status == FAILED:
            self.reset()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}>"


# ------------------------------------------------------------------ closed form


class _PCache:
    """Facts about the last ``P`` seen, keyed by its bytes (a cheap value check)."""

    __slots__ = ("key", "diag", "is_diag", "dinv", "Pinv", "bad", "ninf", "pinf")

    def __init__(self, P: np.ndarray) -> None:
        self.key = P.tobytes()
        d = np.diagonal(P)
        self.is_diag = bool(np.count_nonzero(P) == np.count_nonzero(d))
        self.diag = d.tolist()
        m = len(self.diag)
        self.ninf = [-_INF] * m
        self.pinf = [_INF] * m
        self.bad = False
        if self.is_diag:
            self.dinv = [1.0 / v if v > 0 else math.nan for v in self.diag]
            self.bad = any(v != v for v in self.dinv)
            self.Pinv = None
        else:
            self.dinv = None
            self.Pinv = np.linalg.inv(P)


class ClosedFormBackend(QPBackend):
    """Exact solution of the QPs that have one: see :func:`closed_form_applies`.

    * no row, no box: ``u = -P^{-1} q``;
    * no row, box, diagonal ``P``: ``u = clip(-P^{-1} q, lb, ub)``;
    * one row ``a^T u <= c``, no box: projection of ``-P^{-1} q`` on the half-space in
      the ``P``-metric (``a = 0``: feasible iff ``c >= 0``);
    * one row, box, diagonal ``P``: ``u(l) = clip(u0 - l P^{-1} a, lb, ub)``; the
      smallest ``l >= 0`` with ``a^T u(l) <= c`` is found exactly on the sorted
      breakpoints of the piecewise-linear ``a^T u(l)``.

    Options: ``tol`` (default 1e-12, relative): slack allowed when deciding that the
    box corner minimising ``a^T u`` meets ``a^T u <= c`` (rounding), and that a
    diagonal entry of ``P`` is positive.

    Calling :meth:`solve` on a problem it does not apply to raises
    :class:`~safefilter.errors.SolverError` (a usage error, not a solver outcome).
    """

    name = "closed_form"
    options_defaults = {"tol": 1e-12}
    exact = True

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self._tol = float(self.options["tol"])
        self._pc: _PCache | None = None

    def reset(self) -> None:
        self._pc = None

    # -- helpers
    def _pcache(self, P: np.ndarray) -> _PCache:
        pc = self._pc
        if pc is None or pc.key != P.tobytes():
            pc = self._pc = _PCache(P)
        return pc

    def applies(self, problem: QPProblem) -> bool:
        """Whether :meth:`solve` can handle ``problem`` (cheap; caches facts about P)."""
        p = problem.nrows
        if p > 1:
            return False
        if problem.lb is None and problem.ub is None:
            return True
        if problem.nvars == 1:
            return True
        return self._pcache(problem.P).is_diag or not problem.has_box

    def solve(self, problem: QPProblem) -> QPSolution:
        sol = self.try_solve(problem)
        if sol is None:
            raise SolverError(
                f"closed_form does not apply to this QP (m={problem.nvars}, "
                f"p={problem.nrows}, box={problem.has_box}): it needs at most one row, and "
                "a diagonal P when there is a box; use solver='auto' or 'daqp'"
            )
        return sol

    def try_solve(self, problem: QPProblem) -> QPSolution | None:
        """Like :meth:`solve` but returns ``None`` when the closed form does not apply."""
        t0 = perf_counter()
        P = problem.P
        m = P.shape[0]
        G = problem.G
        if G is not None and G.shape[0] > 1:
            return None
        if m == 1:
            res = self._scalar(problem)
        else:
            pc = self._pcache(P)
            lb, ub = problem.lb, problem.ub
            if pc.is_diag and (lb is not None or ub is not None):
                res = self._diag_box(problem, pc)
            elif lb is None and ub is None or not problem.has_box:
                res = self._no_box(problem, pc)
            else:
                return None
        x, status, msg = res
        return QPSolution(x, status, "closed_form", perf_counter() - t0, msg)

    def _scalar(self, pr: QPProblem) -> tuple:
        d = float(pr.P[0, 0])
        if not d > 0:
            return None, FAILED, f"P = {d} is not positive"
        u0 = -float(pr.q[0]) / d
        lo = -_INF if pr.lb is None else float(pr.lb[0])
        hi = _INF if pr.ub is None else float(pr.ub[0])
        if pr.G is not None:
            a = float(pr.G[0, 0])
            c = float(pr.h[0])
            if a > 0:
                hi = min(hi, c / a)
            elif a < 0:
                lo = max(lo, c / a)
            elif c < 0:
                return None, INFEASIBLE, "row 0 u <= c with c < 0"
        if lo > hi:
            if lo - hi > self._tol * (1.0 + abs(lo) + abs(hi)):
                return None, INFEASIBLE, "the row and the bounds leave no feasible u"
            lo = hi
        x = u0 if lo <= u0 <= hi else (lo if u0 < lo else hi)
        return np.array([x]), SOLVED, ""

    def _no_box(self, pr: QPProblem, pc: _PCache) -> tuple:
        if pc.is_diag:
            dinv = np.asarray(pc.dinv)
            if np.isnan(dinv).any():
                return None, FAILED, "P has a non-positive diagonal entry"
            u0 = -pr.q * dinv
        else:
            u0 = -(pc.Pinv @ pr.q)
        if pr.G is None:
            return u0, SOLVED, ""
        a = pr.G[0]
        c = float(pr.h[0])
        s = float(a @ u0) - c
        if s <= 0.0:
            return u0, SOLVED, ""
        Pa = a * dinv if pc.is_diag else pc.Pinv @ a
        den = float(a @ Pa)
        if not den > 0.0:
            return None, INFEASIBLE, "row 0 u <= c with c < 0"
        return u0 - Pa * (s / den), SOLVED, ""

    def _diag_box(self, pr: QPProblem, pc: _PCache) -> tuple:
        lb = pc.ninf if pr.lb is None else pr.lb.tolist()
        ub = pc.pinf if pr.ub is None else pr.ub.tolist()
        if pr.G is None:
            return self.diag_box(pr.q.tolist(), lb, ub, None, 0.0, pc)
        return self.diag_box(pr.q.tolist(), lb, ub, pr.G[0].tolist(), float(pr.h[0]), pc)

    def diag_box(
        self, q: list, lb: list, ub: list, a: list | None, c: float, pc: _PCache
    ) -> tuple[np.ndarray | None, str, str]:
        """The closed form on Python floats: diagonal ``P`` (``pc``), a box, one row or none.

        ``q``, ``lb``, ``ub`` and the row ``a`` (``a u <= c``; ``None``: no row) are
        sequences of ``m`` floats. Returns ``(x, status, message)``. Called by
        :meth:`try_solve`; :class:`~safefilter.filter.CBFQPFilter`'s per-event path
        checks ``P`` and the box once and calls :meth:`diag_box_checked` (the same
        floats in, the same answer out).
        """
        if pc.bad:
            return None, FAILED, "P has a non-positive diagonal entry"
        for lo, hi in zip(lb, ub):
            if lo > hi:
                return None, INFEASIBLE, "lb > ub"
        return self.diag_box_checked(q, lb, ub, a, c, pc.dinv)

    def diag_box_checked(
        self, q: Any, lb: list, ub: list, a: Any, c: float, dinv: list
    ) -> tuple[np.ndarray | None, str, str]:
        """:meth:`diag_box` where ``P`` is positive (``dinv``: ``1 / P_ii``) and ``lb <= ub``."""
        # Pure-Python floats: several times faster than numpy for m <= 10.
        u0 = [-qi * di for qi, di in zip(q, dinv)]
        x = [lo if u < lo else (hi if u > hi else u) for u, lo, hi in zip(u0, lb, ub)]
        if a is None:
            return np.array(x), SOLVED, ""
        g = 0.0
        for ai, xi in zip(a, x):
            g += ai * xi
        if g <= c:
            return np.array(x), SOLVED, ""
        # u_i(l) = clip(u0_i - l w_i, lb_i, ub_i), w = P^{-1} a. g(l) = a^T u(l) is
        # piecewise linear, non-increasing; its slope is -sum a_i w_i over the
        # coordinates strictly inside their bounds. Sweep the sorted breakpoints.
        w = [ai * di for ai, di in zip(a, dinv)]
        events = []
        slope = 0.0
        n_open = 0  # coordinates strictly inside their bounds (slope is exactly 0 at 0)
        for i, wi in enumerate(w):
            if wi == 0.0:
                continue
            aw = a[i] * wi  # > 0
            if wi > 0.0:
                t_in = (u0[i] - ub[i]) / wi
                t_out = (u0[i] - lb[i]) / wi
            else:
                t_in = (u0[i] - lb[i]) / wi
                t_out = (u0[i] - ub[i]) / wi
            if t_out <= 0.0 or t_in >= t_out:
                continue  # at its far bound for every l >= 0, or pinned (lb == ub)
            if t_in <= 0.0:
                slope += aw
                n_open += 1
            else:
                events.append((t_in, -1, aw))  # at equal t: enter before exit
            if t_out != _INF:
                events.append((t_out, 1, -aw))
        events.sort()
        t_prev = 0.0
        for t, ndn, daw in events:
            if n_open > 0:
                gt = g - slope * (t - t_prev)
                if gt <= c:
                    return self._at(u0, w, lb, ub, t_prev + (g - c) / slope), SOLVED, ""
                g = gt
            t_prev = t
            n_open -= ndn
            slope = slope + daw if n_open > 0 else 0.0
        if n_open > 0:
            return self._at(u0, w, lb, ub, t_prev + (g - c) / slope), SOLVED, ""
        # g is constant beyond the last breakpoint: the box corner minimising a^T u
        x = self._at(u0, w, lb, ub, t_prev)
        g = math.fsum(ai * xi for ai, xi in zip(a, x.tolist()))
        if g - c <= self._tol * (1.0 + abs(c) + math.fsum(abs(v) for v in a)):
            return x, SOLVED, ""
        return None, INFEASIBLE, f"min over the box of row 0 is {g:.6g} > h = {c:.6g}"

    @staticmethod
    def _at(u0: list, w: list, lb: list, ub: list, lam: float) -> np.ndarray:
        out = []
        for u, wi, lo, hi in zip(u0, w, lb, ub):
            v = u - lam * wi
            out.append(lo if v < lo else (hi if v > hi else v))
        return np.array(out)


_DEFAULT_CF = ClosedFormBackend()


def closed_form_applies(problem: QPProblem) -> bool:
    """Whether the ``closed_form`` backend solves ``problem`` exactly.

    True when there is at most one row and either no finite bound, or ``P`` diagonal
    (or ``m == 1``).
    """
    return _DEFAULT_CF.applies(problem)


# ------------------------------------------------------------------ daqp


class DaqpBackend(QPBackend):
    """DAQP (dual active set, exact) called directly through ``daqp.solve``.

    Bounds go in as DAQP *simple bounds* (the first ``m`` entries of
    ``bupper``/``blower``), rows as general constraints with ``blower = -inf``; all
    sense flags are 0 (inequality). Options are DAQP settings: ``primal_tol`` (1e-6),
    ``dual_tol`` (1e-12), ``iter_limit`` (1000), ``time_limit`` (0 = none).
    """

    name = "daqp"
    options_defaults = {
        "primal_tol": 1e-6,
        "dual_tol": 1e-12,
        "iter_limit": 1000,
        "time_limit": 0.0,
    }
    exact = True

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        import daqp

        self._solve = daqp.solve
        self._key: tuple | None = None

    def reset(self) -> None:
        # daqp.solve keeps no state between calls; drop the cached bound arrays
        self._key = None

    def _setup(self, m: int, p: int, box: bool) -> None:
        self._key = (m, p, box)
        n = p + (m if box else 0)
        self._bu = np.empty(n)
        self._bl = np.full(n, -_INF)
        self._sense = np.zeros(n, dtype=np.int32)
        self._A0 = np.zeros((0, m))
        self._empty = np.zeros(0)

    def solve(self, problem: QPProblem) -> QPSolution:
        m = problem.P.shape[0]
        p = problem.nrows
        box = problem.lb is not None or problem.ub is not None
        if self._key != (m, p, box):
            self._setup(m, p, box)
        bu, bl = self._bu, self._bl
        if box:
            if problem.ub is None:
                bu[:m] = _INF
            else:
                bu[:m] = problem.ub
            if problem.lb is None:
                bl[:m] = -_INF
            else:
                bl[:m] = problem.lb
            if p:
                bu[m:] = problem.h
        elif p:
            bu[:] = problem.h
        A = self._A0 if problem.G is None else problem.G
        # (daqp copies sense, checked: the cached zeros stay zero)
        return self.call(problem.P, problem.q, A, bu, bl, self._sense)

    def call(
        self,
        P: np.ndarray,
        q: np.ndarray,
        A: np.ndarray,
        bu: np.ndarray,
        bl: np.ndarray,
        sense: np.ndarray,
    ) -> QPSolution:
        """``daqp.solve`` on DAQP's own arrays, with this backend's settings.

        ``bu``/``bl`` hold the ``m`` bounds (when there is a box) then the ``p`` rows'
        ``h`` and ``-inf``; ``sense`` is int32 zeros of their size. :meth:`solve` fills
        them from a :class:`QPProblem`. The answer is unchecked (``solve`` checks it).
        """
        x, flag, info, dt = self.raw(P, q, A, bu, bl, sense)
        it = info.get("iterations")
        if flag == 1 or flag == 2:
            return QPSolution(np.array(x), SOLVED, "daqp", dt, "", it)
        if flag == -1:
            return QPSolution(None, INFEASIBLE, "daqp", dt, "daqp: infeasible (exit -1)", it)
        return QPSolution(None, FAILED, "daqp", dt, f"daqp: {_DAQP_FLAGS.get(flag, flag)}", it)

    def raw(
        self,
        P: np.ndarray,
        q: np.ndarray,
        A: np.ndarray,
        bu: np.ndarray,
        bl: np.ndarray,
        sense: np.ndarray,
    ) -> tuple[Any, int, dict, float]:
        """:meth:`call` without the :class:`QPSolution`: ``(x, exitflag, info, seconds)``.

        DAQP's exit flag 1 or 2 is solved. :class:`~safefilter.filter.CBFQPFilter`'s
        per-event path calls it on arrays it keeps where DAQP's C routine cannot be
        called directly (:func:`daqp_c`; else :class:`DaqpFixed`).
        """
        o = self.options
        t0 = perf_counter()
        x, _fval, flag, info = self._solve(
            P,
            q,
            A,
            bu,
            bl,
            sense,
            primal_tol=o["primal_tol"],
            dual_tol=o["dual_tol"],
            iter_limit=o["iter_limit"],
            time_limit=o["time_limit"],
        )
        return x, flag, info, perf_counter() - t0

    def settings(self) -> dict[str, Any]:
        """Every setting :meth:`raw` gives ``daqp.solve``: its defaults, then this backend's
        options (the settings of :class:`DaqpFixed`)."""
        import inspect

        out = {
            k: p.default
            for k, p in inspect.signature(self._solve).parameters.items()
            if k in _DAQP_SETTINGS
        }
        o = self.options
        for k in ("primal_tol", "dual_tol", "iter_limit", "time_limit"):
            out[k] = o[k]
        return out

    def fixed(
        self,
        P: np.ndarray,
        p: int,
        lb: np.ndarray | None,
        ub: np.ndarray | None,
        extra: int = 0,
    ) -> Any:
        """A :class:`DaqpFixed` for QPs of weight ``P``, ``p`` rows and the box ``lb``/``ub``
        (``extra``: the values after ``q`` that its ``run_rows`` ignores), or ``None`` where
        DAQP's C routine cannot be called directly (:func:`daqp_c`)."""
        if daqp_c() is None:
            return None
        return DaqpFixed(self.settings(), P, p, lb, ub, extra)


# ------------------------------------------------------------------ daqp's C routine
#
# ``daqp.solve`` (Cython) converts six memoryviews, parses 25 keyword arguments and
# builds a dict and two arrays per call: ~3 us of a ~5 us call on a CBF-QP. It then
# calls ``daqp_quadprog(&res, &problem, &settings)``, which the extension module
# exports. DaqpFixed calls that routine through ctypes on structs and buffers made
# once, with the settings daqp.solve would pass: the same C code on the same numbers,
# so the same answer bit for bit (daqp_c checks it before use). The struct layouts are
# those of daqp 0.11's ``types.h``/``api.h``; another version uses daqp.solve.

# the versions whose struct layouts are known (daqp.pxd of their sources)
_DAQP_C_VERSIONS = ("0.11.0",)
_DAQP_DOUBLES1 = ("primal_tol", "dual_tol", "zero_tol", "pivot_tol", "progress_tol")
_DAQP_DOUBLES2 = (
    "eps_prox",
    "eta_prox",
    "rho_soft",
    "rel_subopt",
    "abs_subopt",
    "sing_tol",
    "refactor_tol",
    "time_limit",
    "w_soft",
)
_DAQP_SETTINGS = (
    *_DAQP_DOUBLES1,
    "cycle_tol",
    "iter_limit",
    "fval_bound",
    *_DAQP_DOUBLES2,
    "eq_reduction",
    "presolve",
)
_daqp_c: Any = None  # the loaded routine (_DaqpC), or False; found at the first use


class _DaqpC:
    """``daqp_quadprog`` and the ctypes structs of its arguments."""

    def __init__(self, daqp: Any) -> None:
        import ctypes as C

        D, Int, PD, PI = C.c_double, C.c_int, C.POINTER(C.c_double), C.POINTER(C.c_int)

        class Problem(C.Structure):
            _fields_ = [
                ("n", Int),
                ("m", Int),
                ("ms", Int),
                ("H", PD),
                ("f", PD),
                ("A", PD),
                ("bupper", PD),
                ("blower", PD),
                ("sense", PI),
                ("break_points", PI),
                ("nh", Int),
                ("problem_type", Int),
            ]

        class Settings(C.Structure):
            _fields_ = [
                *((k, D) for k in _DAQP_DOUBLES1),
                ("cycle_tol", Int),
                ("iter_limit", Int),
                ("fval_bound", D),
                *((k, D) for k in _DAQP_DOUBLES2),
                ("eq_reduction", Int),
                ("presolve", Int),
            ]

        class Result(C.Structure):
            _fields_ = [
                ("x", PD),
                ("lam", PD),
                ("fval", D),
                ("soft_slack", D),
                ("exitflag", Int),
                ("iter", Int),
                ("nodes", Int),
                ("solve_time", D),
                ("setup_time", D),
            ]

        lib = C.CDLL(daqp.__file__)
        fn = lib.daqp_quadprog
        fn.restype = None
        # no argtypes: ctypes' conversion of three pointers costs ~0.6 us a call; the
        # only caller passes byref() of these three structs (DaqpFixed)
        dflt = lib.daqp_default_settings
        dflt.restype = None
        dflt.argtypes = [C.POINTER(Settings)]
        self.C, self.PD, self.PI = C, PD, PI
        self.Problem, self.Settings, self.Result = Problem, Settings, Result
        self.quadprog, self.default_settings = fn, dflt


def daqp_c() -> Any:
    """DAQP's C routine for :class:`DaqpFixed`, or ``None`` where it cannot be used.

    It is used when the installed daqp is a version whose struct layouts are known,
    its extension exports ``daqp_quadprog``, ``daqp_default_settings`` fills the
    settings struct with the defaults ``daqp.solve`` states, and :class:`DaqpFixed`
    gives ``daqp.solve``'s answers bit for bit on a set of small QPs (solved, infeasible,
    with and without a box). Checked once per process.
    """
    global _daqp_c
    if _daqp_c is None:
        _daqp_c = False
        try:
            _daqp_c = _load_daqp_c() or False
        except Exception:  # noqa: BLE001 - any failure: daqp.solve is used
            _daqp_c = False
    return _daqp_c or None


def _daqp_version(daqp: Any) -> str | None:
    """The installed daqp's version, from its dist-info beside the module (importlib's
    metadata scan of ``sys.path`` costs ~50 ms; it is the fallback)."""
    import os

    where = os.path.dirname(daqp.__file__)
    found = [f for f in os.listdir(where) if f.startswith("daqp-") and f.endswith(".dist-info")]
    if len(found) == 1:
        return found[0][len("daqp-") : -len(".dist-info")]
    import importlib.metadata

    return importlib.metadata.version("daqp")


def _load_daqp_c() -> _DaqpC | None:
    import daqp

    if _daqp_version(daqp) not in _DAQP_C_VERSIONS:
        return None
    lib = _DaqpC(daqp)
    be = DaqpBackend()
    want = be.settings()
    s = lib.Settings()
    lib.default_settings(s)
    import inspect

    dflt = inspect.signature(daqp.solve).parameters
    for k in _DAQP_SETTINGS:  # the layout: every field where daqp.solve's default says
        if getattr(s, k) != dflt[k].default:
            return None
    global _daqp_c
    _daqp_c = lib  # (for the check below)
    try:
        if not _daqp_c_agrees(be, want):
            return None
    finally:
        _daqp_c = False
    return lib


def _daqp_c_agrees(be: DaqpBackend, settings: dict[str, Any]) -> bool:
    """DaqpFixed against daqp.solve on small QPs: the same x, flag and iterations.

    (The numbers come from a small LCG, not numpy.random: importing it costs ~20-80 ms.)
    """
    seed = [12345]

    def normal(n: int, scale: float = 1.0) -> list[float]:
        out = []
        for _ in range(n):
            seed[0] = (seed[0] * 1103515245 + 12345) % 2147483648
            out.append(scale * (seed[0] / 1073741824.0 - 1.0) * 1.7)
        return out

    for trial in range(16):
        m, p = 1 + trial % 4, trial % 5
        box = trial % 3 != 0
        P = np.diag([1.25 + 0.5 * v for v in normal(m)]) if trial % 2 else np.eye(m) * 2.0
        lb = np.array([-0.1 - abs(v) for v in normal(m)]) if box else None
        ub = np.array([0.1 + abs(v) for v in normal(m)]) if box else None
        if p == 0 and not box:
            p = 1
        fx = DaqpFixed(settings, P, p, lb, ub)
        q, G = normal(m), normal(p * m)
        h = [v - (trial % 7 == 0) for v in normal(p, 3.0 if trial % 4 else 0.1)]
        got = fx.run(q, G, h)
        n = p + (m if box else 0)
        bu = np.concatenate([ub if box else [], h])
        bl = np.concatenate([lb if box else [], np.full(p, -_INF)])
        x, _fval, flag, info = be._solve(
            P,
            np.array(q),
            np.array(G).reshape(p, m),
            bu,
            bl,
            np.zeros(n, dtype=np.int32),
            **{k: settings[k] for k in ("primal_tol", "dual_tol", "iter_limit", "time_limit")},
        )
        if flag != fx.flag or fx.iterations != info["iterations"]:
            return False
        if (flag == 1 or flag == 2) != (got is not None):
            return False
        if got is not None and got[0].tobytes() != np.asarray(x).tobytes():
            return False
    return True


class DaqpFixed:
    """``daqp_quadprog`` on buffers kept here, for QPs of one shape: ``P`` and the box fixed.

    ``run(q, G, h)`` writes ``q`` (``m`` floats), the rows ``G`` (``p * m`` floats, row
    major) and ``h`` (``p`` floats) into the buffers, calls the routine and returns
    ``(x, seconds)`` for a solved QP (exit flag 1 or 2; ``x`` a new float64 array) or
    ``None`` (``flag`` keeps the exit flag). ``run_rows(v)`` is the same on one sequence
    ``v``: ``h``, ``G``, ``q``, then ``extra`` values the routine does not read (the
    order of :func:`safefilter.codegen.qp_event`), with no slicing; they are left in the
    view ``extra``. The buffers, bounds and
    settings are those :meth:`DaqpBackend.solve` gives ``daqp.solve`` for the same QP
    (box bounds first as DAQP simple bounds, rows with ``blower = -inf``, sense 0), so
    the answer is its own. Inputs are neither checked nor converted: the caller's
    floats, finite.
    """

    def __init__(
        self,
        settings: dict[str, Any],
        P: np.ndarray,
        p: int,
        lb: np.ndarray | None,
        ub: np.ndarray | None,
        extra: int = 0,
    ) -> None:
        import struct

        lib = daqp_c()
        if lib is None:
            raise SolverError("daqp's C routine is not available (daqp_c() is None)")
        C = lib.C
        m = P.shape[0]
        box = lb is not None or ub is not None
        ms = m if box else 0
        nc = ms + p
        self.m, self.p, self.box = m, p, box
        # one block: H (m*m) | bupper (nc: the box's ms, then the rows' p) | A (p*m) |
        # f (m) | extra | blower (nc) | x (m) | lam: bupper, A and f follow each other,
        # in the order of run_rows's sequence after the box's upper bounds
        offs = {}
        at = 0
        for name, size in (
            ("H", m * m),
            ("bu", nc),
            ("A", p * m),
            ("f", m),
            ("extra", extra),
            ("bl", nc),
            ("x", m),
            ("lam", max(nc, 1)),
        ):
            offs[name] = at
            at += size
        block = self._block = np.zeros(at)
        block[offs["H"] : offs["H"] + m * m] = np.ascontiguousarray(P, dtype=float).ravel()
        bu = block[offs["bu"] : offs["bu"] + nc]
        bl = block[offs["bl"] : offs["bl"] + nc]
        bl[:] = -_INF
        self._ub = []
        if box:
            bu[:m] = _INF if ub is None else ub
            bl[:m] = -_INF if lb is None else lb
            self._ub = bu[:m].tolist()
        self._x = block[offs["x"] : offs["x"] + m]
        #: the ``extra`` values of the last :meth:`run_rows` (as doubles), a view
        self.extra = block[offs["extra"] : offs["extra"] + extra]
        self._sense = np.zeros(max(nc, 1), dtype=np.intc)
        base = block.ctypes.data
        PD = lib.PD

        def ptr(name: str) -> Any:
            return C.cast(base + 8 * offs[name], PD)

        self._prob = lib.Problem(
            m,
            nc,
            ms,
            ptr("H"),
            ptr("f"),
            ptr("A") if p else None,
            ptr("bu") if nc else None,
            ptr("bl") if nc else None,
            self._sense.ctypes.data_as(lib.PI) if nc else None,
            None,
            0,
            0,
        )
        self._settings = lib.Settings(**{k: settings[k] for k in _DAQP_SETTINGS})
        self._res = lib.Result(ptr("x"), ptr("lam") if nc else None)
        self._fn = lib.quadprog
        self._args = (C.byref(self._res), C.byref(self._prob), C.byref(self._settings))
        # the box's upper bounds (written again each time, as daqp.solve is given them),
        # h, G, q (and the extra values) in one pack
        self._pack = struct.Struct(f"{nc + p * m + m}d").pack_into
        self._pack_rows = struct.Struct(f"{nc + p * m + m + extra}d").pack_into
        self._at = 8 * offs["bu"]
        self.flag = 0

    @property
    def iterations(self) -> int:
        """DAQP's iteration count of the last :meth:`run`."""
        return self._res.iter

    def run(self, q: Any, G: Any, h: Any) -> tuple[np.ndarray, float] | None:
        """``(x, seconds)`` of the QP with these ``q``, ``G`` and ``h``, or ``None`` when DAQP
        does not solve it (``flag``) or its ``x`` is not finite."""
        self._pack(self._block, self._at, *self._ub, *h, *G, *q)
        return self._solve()

    def run_rows(self, v: Any) -> tuple[np.ndarray, float] | None:
        """:meth:`run` on ``v = (*h, *G, *q, *more)``, ``more`` the ``extra`` values."""
        self._pack_rows(self._block, self._at, *self._ub, *v)
        return self._solve()

    def _solve(self) -> tuple[np.ndarray, float] | None:
        res = self._res
        res.iter = 0  # (not written when the set-up finds the QP infeasible, as daqp.solve's)
        t0 = perf_counter()
        self._fn(*self._args)  # daqp_quadprog(&res, &problem, &settings)
        dt = perf_counter() - t0
        flag = self.flag = res.exitflag
        if flag == 1 or flag == 2:
            x = self._x
            if _isfinite(sum(x.tolist())):
                return x.copy(), dt
        return None


_DAQP_FLAGS = {
    -2: "cycling (exit -2)",
    -3: "unbounded (exit -3)",
    -4: "iteration limit (exit -4)",
    -5: "non-convex (exit -5)",
    -6: "overdetermined initial working set (exit -6)",
    -7: "time limit (exit -7)",
    -8: "unsupported (exit -8)",
}


# ------------------------------------------------------------------ osqp


class OsqpBackend(QPBackend):
    """OSQP set up once per structure with ``A = [G; I]`` (dense pattern), then updated.

    The sparsity patterns of ``P`` (upper triangle) and ``A`` are dense and kept with
    explicit zeros, so updates with ``Px``/``Ax`` never change the structure. ``P`` and
    ``A`` are only updated (which refactors the KKT matrix) when their values changed.
    A new structure ``(m, p, has a bound)`` sets up again.

    Options: OSQP settings ``eps_abs`` (1e-9), ``eps_rel`` (1e-9), ``eps_prim_inf``
    (1e-9), ``eps_dual_inf`` (1e-9), ``max_iter`` (20000), ``polishing`` (False: OSQP 1.x's
    polish step prints "Polishing not needed" on the C-level stdout even with ``verbose``
    off; at these tolerances the answers agree with the exact backends to 1e-6 without it),
    ``warm_starting`` (True), ``adaptive_rho`` (True), ``rho`` (0.1), ``time_limit``
    (None: OSQP's default), ``polish_refine_iter`` (10); and ``verify_tol`` (1e-6)
    used to accept a ``solved inaccurate`` result (see the module docstring).
    """

    name = "osqp"
    options_defaults = {
        "eps_abs": 1e-9,
        "eps_rel": 1e-9,
        "eps_prim_inf": 1e-9,
        "eps_dual_inf": 1e-9,
        "max_iter": 20000,
        "polishing": False,
        "warm_starting": True,
        "adaptive_rho": True,
        "rho": 0.1,
        "time_limit": None,
        "polish_refine_iter": 10,
        "verify_tol": 1e-6,
    }

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        import osqp
        import scipy.sparse as sp

        self._osqp = osqp
        self._sp = sp
        st = osqp.SolverStatus
        self._SOLVED = int(st.OSQP_SOLVED)
        self._INACC = int(st.OSQP_SOLVED_INACCURATE)
        self._PINF = (int(st.OSQP_PRIMAL_INFEASIBLE), int(st.OSQP_PRIMAL_INFEASIBLE_INACCURATE))
        self._key: tuple | None = None
        self._solver: Any = None
        self.setups = 0  # number of set-ups performed (for tests and diagnostics)

    def reset(self) -> None:
        """Drop the OSQP workspace: the next solve sets up anew."""
        self._key = None
        self._solver = None

    def _settings(self) -> dict:
        s = {k: v for k, v in self.options.items() if k != "verify_tol" and v is not None}
        s["verbose"] = False
        return s

    def _setup(self, problem: QPProblem, key: tuple) -> None:
        sp = self._sp
        m, p, box = key
        # P: dense upper triangle, column-major data order
        rows, cols = [], []
        for j in range(m):
            for i in range(j + 1):
                rows.append(i)
                cols.append(j)
        self._P_rows = np.array(rows)
        self._P_cols = np.array(cols)
        Px = problem.P[self._P_rows, self._P_cols]
        P = sp.csc_matrix(
            (Px, self._P_rows.astype(np.int64), np.cumsum([0] + list(range(1, m + 1)))),
            shape=(m, m),
        )
        nr = p + (m if box else 0)
        # A: per column j, rows 0..p-1 (G) then row p+j (identity)
        per = p + (1 if box else 0)
        idx = np.empty((m, per), dtype=np.int64)
        idx[:, :p] = np.arange(p)
        if box:
            idx[:, p] = p + np.arange(m)
        self._Ax = np.ones((m, per))
        if p:
            self._Ax[:, :p] = problem.G.T
        indptr = np.arange(m + 1, dtype=np.int64) * per
        A = sp.csc_matrix((self._Ax.ravel(), idx.ravel(), indptr), (nr, m))
        self._l = np.full(nr, -_INF)
        self._u = np.empty(nr)
        self._fill_bounds(problem, p, box)
        solver = self._osqp.OSQP()
        solver.setup(P, problem.q, A, self._l, self._u, **self._settings())
        self._solver = solver
        self._key = key
        self._P_last = problem.P.copy()
        self._G_last = None if problem.G is None else problem.G.copy()
        self.setups += 1

    def _fill_bounds(self, problem: QPProblem, p: int, box: bool) -> None:
        if p:
            self._u[:p] = problem.h
        if box:
            self._l[p:] = -_INF if problem.lb is None else problem.lb
            self._u[p:] = _INF if problem.ub is None else problem.ub

    def solve(self, problem: QPProblem) -> QPSolution:
        m = problem.P.shape[0]
        p = problem.nrows
        box = problem.lb is not None or problem.ub is not None
        if box and problem.lb is not None and problem.ub is not None:
            if (problem.lb > problem.ub).any():  # OSQP refuses l > u: answer here
                return QPSolution(None, INFEASIBLE, "osqp", 0.0, "osqp: lb > ub, not called")
        key = (m, p, box)
        t_build = 0.0
        if key != self._key:
            t0 = perf_counter()
            try:
                self._setup(problem, key)
            except (self._osqp.OSQPException, ValueError) as exc:
                self._key = None
                return QPSolution(
                    None, FAILED, "osqp", perf_counter() - t0, f"osqp: setup failed ({exc!r})"
                )
            t_build = perf_counter() - t0
            upd: dict = {}
        else:
            self._fill_bounds(problem, p, box)
            upd = {"q": problem.q, "l": self._l, "u": self._u}
            if not np.array_equal(problem.P, self._P_last):
                self._P_last = problem.P.copy()
                upd["Px"] = problem.P[self._P_rows, self._P_cols]
            if p and not np.array_equal(problem.G, self._G_last):
                self._G_last = problem.G.copy()
                self._Ax[:, :p] = problem.G.T
                upd["Ax"] = self._Ax.ravel()
        t0 = perf_counter()
        if upd:
            self._solver.update(**upd)
        res = self._solver.solve(raise_error=False)
        dt = perf_counter() - t0 + t_build
        info = res.info
        sv = info.status_val
        it = info.iter
        if sv == self._SOLVED:
            return QPSolution(np.array(res.x), SOLVED, "osqp", dt, "", it)
        if sv == self._INACC:
            x = np.array(res.x)
            ok, why = self._verify(problem, x, np.asarray(res.y), p, box)
            if ok:
                return QPSolution(x, SOLVED, "osqp", dt, "osqp: solved inaccurate, verified", it)
            return QPSolution(None, FAILED, "osqp", dt, f"osqp: solved inaccurate ({why})", it)
        if sv in self._PINF:
            return QPSolution(None, INFEASIBLE, "osqp", dt, f"osqp: {info.status}", it)
        return QPSolution(None, FAILED, "osqp", dt, f"osqp: {info.status}", it)

    def _verify(self, problem: QPProblem, x, y, p: int, box: bool) -> tuple[bool, str]:
        tol = self.options["verify_tol"]
        viol = problem.max_violation(x)
        r = problem.P @ x + problem.q
        if p:
            r = r + problem.G.T @ y[:p]
        if box:
            r = r + y[p:]
        stat = float(np.max(np.abs(r)))
        if viol <= tol and stat <= tol * (1.0 + float(np.max(np.abs(problem.q)))):
            return True, ""
        return False, f"violation {viol:.2g}, stationarity residual {stat:.2g}"


# ------------------------------------------------------------------ quadprog


class QuadprogBackend(QPBackend):
    """quadprog (Goldfarb-Idnani dual active set): ``C^T x >= b`` with the rows
    ``-G u >= -h``, ``u >= lb`` and ``-u >= -ub`` (finite bounds only). No options."""

    name = "quadprog"
    exact = True

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        import quadprog

        self._qp = quadprog.solve_qp
        self._key: tuple | None = None

    def reset(self) -> None:
        # quadprog keeps no state between calls; drop the cached constraint arrays
        self._key = None

    def solve(self, problem: QPProblem) -> QPSolution:
        key = problem.structure
        if key != self._key:
            m, p, lbm, ubm = key
            self._lbi = np.flatnonzero(lbm)
            self._ubi = np.flatnonzero(ubm)
            n = p + len(self._lbi) + len(self._ubi)
            self._Ct = np.zeros((n, m))
            self._b = np.empty(n)
            self._Ct[p + np.arange(len(self._lbi)), self._lbi] = 1.0
            self._Ct[p + len(self._lbi) + np.arange(len(self._ubi)), self._ubi] = -1.0
            self._key = key
        p = key[1]
        nl = len(self._lbi)
        Ct, b = self._Ct, self._b
        if p:
            np.negative(problem.G, out=Ct[:p])
            np.negative(problem.h, out=b[:p])
        if nl:
            b[p : p + nl] = problem.lb[self._lbi]
        if len(self._ubi):
            b[p + nl :] = -problem.ub[self._ubi]
        t0 = perf_counter()
        try:
            if len(b):
                out = self._qp(problem.P, -problem.q, Ct.T, b, 0)
            else:
                out = self._qp(problem.P, -problem.q)
        except ValueError as exc:
            dt = perf_counter() - t0
            msg = str(exc)
            status = INFEASIBLE if "inconsistent" in msg else FAILED
            return QPSolution(None, status, "quadprog", dt, f"quadprog: {msg}")
        dt = perf_counter() - t0
        return QPSolution(np.array(out[0]), SOLVED, "quadprog", dt, "", int(out[3][0]))


# ------------------------------------------------------------------ cvxpy

#: tolerances set by default per cvxpy solver, so that they agree with the exact
#: backends to ~1e-6 (Clarabel's 1e-8 defaults give ~1e-5 errors in x on these QPs)
_TIGHT: dict[str, dict[str, Any]] = {
    # degenerate QPs (optimum on a bound with a zero multiplier, e.g. a nominal input that
    # saturates) leave an interior-point error ~ sqrt(gap): 1e-13 keeps it below 1e-6
    "CLARABEL": {
        "tol_gap_abs": 1e-13,
        "tol_gap_rel": 1e-13,
        "tol_feas": 1e-12,
        "tol_ktratio": 1e-10,
    },
    "OSQP": {"eps_abs": 1e-9, "eps_rel": 1e-9},
    "SCS": {"eps_abs": 1e-9, "eps_rel": 1e-9},
}


class CvxpyBackend(QPBackend):
    """A DPP-parameterised cvxpy problem, built once per structure.

    The objective is ``1/2 |L^T u|^2 + q^T u`` with ``P = L L^T`` (Cholesky, recomputed
    only when ``P`` changes), ``L``, ``q``, ``G``, ``h`` and the finite bounds are
    ``cp.Parameter``; a new structure ``(m, p, which bounds are finite)`` rebuilds it.

    Options: ``cvxpy_solver`` (default ``"CLARABEL"`` if installed, else ``"OSQP"``),
    ``solver_options`` (dict passed to ``Problem.solve``; tight tolerances are added by
    default for CLARABEL, OSQP and SCS), ``verify_tol`` (1e-6, to accept
    ``optimal_inaccurate``).
    """

    name = "cvxpy"
    options_defaults = {"cvxpy_solver": None, "solver_options": None, "verify_tol": 1e-6}

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        import cvxpy as cp

        self._cp = cp
        solver = self.options["cvxpy_solver"]
        if solver is None:
            solver = "CLARABEL" if "CLARABEL" in cp.installed_solvers() else "OSQP"
        self._cvx_solver = solver
        self._solver_options = dict(self.options["solver_options"] or {})
        for k, v in _TIGHT.get(solver, {}).items():
            self._solver_options.setdefault(k, v)
        self._key: tuple | None = None
        self._P_last: bytes | None = None
        self.setups = 0

    def reset(self) -> None:
        """Drop the cvxpy problem (and its solver cache): the next solve rebuilds it."""
        self._key = None
        self._P_last = None
        self._prob = None

    def _build(self, key: tuple) -> None:
        cp = self._cp
        m, p, lbm, ubm = key
        u = cp.Variable(m)
        self._L = cp.Parameter((m, m))
        self._q = cp.Parameter(m)
        cons = []
        self._G = self._h = None
        if p:
            self._G = cp.Parameter((p, m))
            self._h = cp.Parameter(p)
            cons.append(self._G @ u <= self._h)
        self._lbi = np.flatnonzero(lbm)
        self._ubi = np.flatnonzero(ubm)
        self._lbp = self._ubp = None
        if len(self._lbi):
            self._lbp = cp.Parameter(len(self._lbi))
            cons.append(u[self._lbi] >= self._lbp)
        if len(self._ubi):
            self._ubp = cp.Parameter(len(self._ubi))
            cons.append(u[self._ubi] <= self._ubp)
        obj = 0.5 * cp.sum_squares(self._L.T @ u) + self._q @ u
        self._prob = cp.Problem(cp.Minimize(obj), cons)
        self._u = u
        self._key = key
        self._P_last = None
        self.setups += 1

    def solve(self, problem: QPProblem) -> QPSolution:
        cp = self._cp
        key = problem.structure
        if key != self._key:
            self._build(key)
        pk = problem.P.tobytes()
        if pk != self._P_last:
            try:
                self._L.value = np.linalg.cholesky(problem.P)
            except np.linalg.LinAlgError:
                return QPSolution(None, FAILED, "cvxpy", 0.0, "P is not positive definite")
            self._P_last = pk
        try:
            self._q.value = problem.q
            if self._G is not None:
                self._G.value = problem.G
                self._h.value = problem.h
            if self._lbp is not None:
                self._lbp.value = problem.lb[self._lbi]
            if self._ubp is not None:
                self._ubp.value = problem.ub[self._ubi]
        except ValueError as exc:  # e.g. an infinite h: cvxpy parameters must be finite
            return QPSolution(None, FAILED, "cvxpy", 0.0, f"cvxpy: {exc}")
        t0 = perf_counter()
        try:
            self._prob.solve(solver=self._cvx_solver, **self._solver_options)
        except cp.error.SolverError as exc:
            return QPSolution(None, FAILED, "cvxpy", perf_counter() - t0, f"cvxpy: {exc}")
        dt = perf_counter() - t0
        status = self._prob.status
        it = getattr(self._prob.solver_stats, "num_iters", None)
        tag = f"cvxpy[{self._cvx_solver}]: {status}"
        if status == cp.OPTIMAL:
            return QPSolution(np.array(self._u.value), SOLVED, "cvxpy", dt, "", it)
        if status == cp.OPTIMAL_INACCURATE and self._u.value is not None:
            x = np.array(self._u.value)
            viol = problem.max_violation(x)
            if viol <= self.options["verify_tol"]:
                return QPSolution(x, SOLVED, "cvxpy", dt, tag + ", feasibility verified", it)
            return QPSolution(None, FAILED, "cvxpy", dt, f"{tag}, violation {viol:.2g}", it)
        if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            return QPSolution(None, INFEASIBLE, "cvxpy", dt, tag, it)
        return QPSolution(None, FAILED, "cvxpy", dt, tag, it)


# ------------------------------------------------------------------ qpsolvers


class QpsolversBackend(QPBackend):
    """One solver of :mod:`qpsolvers`, via ``qpsolvers.solve_problem``.

    Options are forwarded unchecked to the solver (their names depend on it); tight
    tolerances are set by default for osqp, scs and clarabel, and HiGHS' banner is silenced. The
    solver's warnings on failure are captured and put in ``QPSolution.message``.
    """

    name = "qpsolvers"
    options_defaults: ClassVar[Mapping[str, Any]] = {}
    _EXACT = frozenset({"daqp", "quadprog", "qpalm_exact"})
    _NO_STATUS = frozenset({"highs", "scs", "cvxopt", "ecos", "gurobi", "mosek", "hpipm", "kvxopt"})
    #: defaults so that every solver agrees with the exact ones to ~1e-6
    _DEFAULTS: ClassVar[dict[str, dict[str, Any]]] = {
        "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": False},
        "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9},
        "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
        "highs": {"output_flag": False},
    }

    def __init__(self, qpsolver: str, **options: Any) -> None:
        import qpsolvers

        if qpsolver not in qpsolvers.available_solvers:
            raise UnknownSolverError(
                f"unknown QP solver 'qpsolvers:{qpsolver}'; qpsolvers has: "
                f"{', '.join(qpsolvers.available_solvers)}; install it with "
                f"'pip install qpsolvers[{qpsolver}]'"
            )
        self._qps = qpsolvers
        self.qpsolver = qpsolver
        self.name = f"qpsolvers:{qpsolver}"
        self.options = {**self._DEFAULTS.get(qpsolver, {}), **options}
        self.exact = qpsolver in self._EXACT
        # solvers without a status get a feasibility LP after "not found" (see solve)
        self.reports_infeasible = qpsolver not in ("scs",)

    def solve(self, problem: QPProblem) -> QPSolution:
        qps = self._qps
        pr = qps.Problem(problem.P, problem.q, problem.G, problem.h, lb=problem.lb, ub=problem.ub)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            t0 = perf_counter()
            try:
                s = qps.solve_problem(pr, solver=self.qpsolver, **self.options)
            except Exception as exc:  # noqa: BLE001 - any solver crash is a failure
                return QPSolution(None, FAILED, self.name, perf_counter() - t0, f"{exc!r}")
            dt = perf_counter() - t0
        msg = "; ".join(
            str(w.message)
            for w in caught
            if not issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning))
            and not str(w.message).startswith("Converted matrix")
        )
        if s.found and s.x is not None:
            return QPSolution(np.array(s.x), SOLVED, self.name, dt, msg)
        if self._says_infeasible(s, msg):
            return QPSolution(None, INFEASIBLE, self.name, dt, msg or f"{self.name}: not found")
        msg = msg or f"{self.name}: not found"
        if self.qpsolver in self._NO_STATUS and _constraints_infeasible(problem):
            return QPSolution(
                None,
                INFEASIBLE,
                self.name,
                dt,
                f"{msg}; infeasible (the constraints admit no point: feasibility LP)",
            )
        return QPSolution(None, FAILED, self.name, dt, msg)

    def _says_infeasible(self, s: Any, msg: str) -> bool:
        if self.qpsolver in ("quadprog", "daqp") and not msg:
            # qpsolvers swallows quadprog's "no solution" error silently; daqp gives flag -1
            return True
        texts = [msg]
        for k in ("status", "info", "status_val"):
            v = s.extras.get(k) if isinstance(s.extras, dict) else None
            if v is not None:
                texts.append(str(getattr(v, "status", v)))
        if self.qpsolver == "scs":
            sv = s.extras.get("status_val") if isinstance(s.extras, dict) else None
            if sv in (-2, -7):
                return True
        text = " ".join(texts).lower().replace("_", " ")
        if "dual infeasible" in text:
            return False
        return "primal infeasible" in text or "primalinfeasible" in text.replace(" ", "")


def _constraints_infeasible(problem: QPProblem) -> bool:
    """True when ``G u <= h, lb <= u <= ub`` is proved empty by an LP (HiGHS via scipy).

    Phase one of a linear program, exact up to HiGHS' feasibility tolerance (1e-7); a
    strictly convex QP is infeasible iff its constraints are.
    """
    from scipy.optimize import linprog

    m = problem.nvars
    pairs = zip(problem.lb_or_inf().tolist(), problem.ub_or_inf().tolist(), strict=True)
    bounds = [(None if lo == -_INF else lo, None if hi == _INF else hi) for lo, hi in pairs]
    if any(lo is not None and hi is not None and lo > hi for lo, hi in bounds):
        return True
    try:
        res = linprog(np.zeros(m), A_ub=problem.G, b_ub=problem.h, bounds=bounds, method="highs")
    except ValueError:
        return False
    return res.status == 2


# ------------------------------------------------------------------ auto / fallback


class AutoBackend(QPBackend):
    """``closed_form`` when it applies, else ``daqp`` (else ``osqp``).

    The applicability check is cheap: at most one row, then the facts about ``P``
    (diagonal or not) cached by its bytes. ``general`` names the backend for the other
    problems (default ``"daqp"`` if installed); the other options go to it. Above
    :attr:`closed_form_max_vars` inputs the pure-Python closed form is slower than DAQP's
    compiled active-set method (21 us against 6.6 us at m = 10, BENCHMARKS.md), so DAQP
    takes those problems when it is the general backend; both are exact.
    """

    name = "auto"
    exact = True
    closed_form_max_vars = 6

    def __init__(self, general: str | None = None, **options: Any) -> None:
        self.options = dict(options)
        if general is None:
            general = "daqp" if _is_available("daqp") else "osqp"
        self._general = get_solver(general, **options)
        self.exact = self._general.exact
        self.reports_infeasible = self._general.reports_infeasible
        self._cf = ClosedFormBackend()

    def reset(self) -> None:
        self._cf.reset()
        self._general.reset()

    def solve(self, problem: QPProblem) -> QPSolution:
        if problem.nrows <= 1 and (
            problem.nvars <= self.closed_form_max_vars or self._general.name != "daqp"
        ):
            sol = self._cf.try_solve(problem)
            if sol is not None:
                return sol
        return self._general.solve(problem)


class FallbackBackend(QPBackend):
    """Try a chain of backends until one solves the QP.

    ``chain`` (default ``("daqp", "osqp", "cvxpy")``, unavailable ones dropped),
    ``backend_options`` (``{name: {option: value}}``). Rules:

    * ``solved`` -> returned (``QPSolution.solver`` names the backend that produced it);
    * ``infeasible`` from an *exact* backend (``daqp``, ``quadprog``, ``closed_form``)
      -> returned at once, not retried;
    * ``infeasible`` from an iterative backend, or ``failed`` -> a
      :class:`~safefilter.errors.SolverFallbackWarning` naming the backend and its
      status, and the next backend is tried;
    * when the chain is exhausted: ``infeasible`` if some backend said so, else
      ``failed``; the message gathers every backend's message.

    ``solve_time`` is the sum over the backends tried.
    """

    name = "fallback"
    options_defaults = {"chain": ("daqp", "osqp", "cvxpy"), "backend_options": None}

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        names = list(self.options["chain"])
        bopts = self.options["backend_options"] or {}
        unknown = set(bopts) - set(names)
        if unknown:
            raise ConfigError(f"backend_options for backends not in the chain: {sorted(unknown)}")
        self.backends: list[QPBackend] = []
        for n in names:
            if n in ("fallback",):
                raise ConfigError("a fallback chain cannot contain 'fallback'")
            try:
                self.backends.append(get_solver(n, **bopts.get(n, {})))
            except UnknownSolverError:
                if not _is_known(n):
                    raise
        if not self.backends:
            raise UnknownSolverError(f"no backend of the fallback chain {names} is installed")
        self.reports_infeasible = any(b.reports_infeasible for b in self.backends)
        self.exact = self.backends[0].exact

    def reset(self) -> None:
        for b in self.backends:
            b.reset()

    def solve(self, problem: QPProblem) -> QPSolution:
        total = 0.0
        msgs = []
        said_infeasible = False
        last = len(self.backends) - 1
        for k, b in enumerate(self.backends):
            sol = b.solve(problem)
            total += sol.solve_time
            if sol.status == SOLVED:
                sol.solve_time = total
                if msgs:
                    sol.message = "; ".join(msgs + ([sol.message] if sol.message else []))
                return sol
            if sol.status == INFEASIBLE:
                said_infeasible = True
                if b.exact:
                    sol.solve_time = total
                    return sol
            msgs.append(f"{b.name}: {sol.status}" + (f" ({sol.message})" if sol.message else ""))
            if k < last:
                warnings.warn(
                    f"QP backend '{b.name}' returned '{sol.status}'"
                    + (f" ({sol.message})" if sol.message else "")
                    + f"; falling back to '{self.backends[k + 1].name}'",
                    SolverFallbackWarning,
                    stacklevel=2,
                )
        return QPSolution(
            None,
            INFEASIBLE if said_infeasible else FAILED,
            self.backends[-1].name,
            total,
            "; ".join(msgs),
        )


# --------------------------------------------------------------------------- registry


@dataclass
class _Entry:
    name: str
    factory: Callable[..., QPBackend]
    requires: str | None = None
    extra: str | None = None
    pip: str | None = None
    _avail: bool | None = field(default=None, repr=False)


_REGISTRY: dict[str, _Entry] = {}
# availability record of qpsolvers itself ('qpsolvers:<x>' names), not a backend
_QPSOLVERS = _Entry("qpsolvers", QpsolversBackend, requires="qpsolvers", pip="qpsolvers")


def register_backend(
    name: str,
    factory: Callable[..., QPBackend],
    *,
    requires: str | None = None,
    extra: str | None = None,
    pip: str | None = None,
) -> None:
    """Register a QP backend under ``name``.

    ``factory(**options)`` returns a new backend. ``requires`` is the module that must
    be importable (checked with :func:`importlib.util.find_spec`, without importing
    it, so registering is cheap; the factory imports it); ``extra`` the optional
    dependency group ``safefilter[extra]`` providing it, ``pip`` its pip package name
    (default: ``requires``). Names containing ``':'`` are reserved for ``qpsolvers:``.
    """
    if ":" in name:
        raise ConfigError(f"QP backend names cannot contain ':' (got {name!r})")
    _REGISTRY[name] = _Entry(name, factory, requires, extra, pip or requires)


def _is_known(name: str) -> bool:
    return name in _REGISTRY or name.startswith("qpsolvers:")


def _is_available(name: str) -> bool:
    e = _QPSOLVERS if name == "qpsolvers" else _REGISTRY.get(name)
    if e is None:
        return False
    if e._avail is None:
        if e.requires is None:
            e._avail = True
        else:
            try:
                e._avail = importlib.util.find_spec(e.requires) is not None
            except (ImportError, ValueError):
                e._avail = False
    return e._avail


def _qpsolvers_names() -> list[str]:
    if not _is_available("qpsolvers"):
        return []
    try:
        import qpsolvers
    except ImportError:
        return []
    return [f"qpsolvers:{s}" for s in qpsolvers.available_solvers]


def available_solvers() -> list[str]:
    """Names accepted by :func:`get_solver` now: registered backends whose package is
    installed (``auto``, ``closed_form``, ...) then ``qpsolvers:<x>`` for each solver
    of :data:`qpsolvers.available_solvers`."""
    names = [n for n in _REGISTRY if _is_available(n)]
    return names + _qpsolvers_names()


def _install_hint(e: _Entry) -> str:
    if e.extra:
        return f"install 'safefilter[{e.extra}]' or the package '{e.pip}'"
    return f"install the package '{e.pip}' (pip install {e.pip})"


def get_solver(name: str, **options: Any) -> QPBackend:
    """A NEW backend instance for ``name`` (each filter owns one: some keep state).

    Raises :class:`~safefilter.errors.UnknownSolverError` for an unknown name (the
    message lists the available ones) or a known backend whose package is missing
    (the message names the package), and :class:`~safefilter.errors.ConfigError` for
    an option the backend does not accept (the message lists the accepted ones).
    """
    if not isinstance(name, str):
        raise UnknownSolverError(f"QP solver name must be a string, got {name!r}")
    key = name.strip().lower()
    if key.startswith("qpsolvers:"):
        if not _is_available("qpsolvers"):
            raise UnknownSolverError(
                f"QP solver '{name}' needs qpsolvers: {_install_hint(_QPSOLVERS)}"
            )
        return QpsolversBackend(key.split(":", 1)[1], **options)
    e = _REGISTRY.get(key)
    if e is None:
        missing = [
            f"'{n}' ({_install_hint(x)})" for n, x in _REGISTRY.items() if not _is_available(n)
        ]
        if not _is_available("qpsolvers"):
            missing.append(f"'qpsolvers:<x>' ({_install_hint(_QPSOLVERS)})")
        hint = f"; not installed: {', '.join(missing)}" if missing else ""
        raise UnknownSolverError(
            f"unknown QP solver {name!r}; available: {', '.join(available_solvers())}{hint}"
        )
    if not _is_available(key):
        raise UnknownSolverError(f"QP solver '{key}' is not installed: {_install_hint(e)}")
    try:
        return e.factory(**options)
    except ImportError as exc:
        raise UnknownSolverError(
            f"QP solver '{key}' could not be imported ({exc}): {_install_hint(e)}"
        ) from exc


def solve_qp(problem: QPProblem, solver: str = "auto", **options: Any) -> QPSolution:
    """Solve one QP with a fresh backend (convenience; reuse :func:`get_solver` in loops)."""
    return get_solver(solver, **options).solve(problem)


register_backend("auto", AutoBackend)
register_backend("closed_form", ClosedFormBackend)
register_backend("daqp", DaqpBackend, requires="daqp")
register_backend("osqp", OsqpBackend, requires="osqp")
register_backend("quadprog", QuadprogBackend, requires="quadprog")
register_backend("cvxpy", CvxpyBackend, requires="cvxpy")
register_backend("fallback", FallbackBackend)

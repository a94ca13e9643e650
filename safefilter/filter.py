"""The safe controller ``k(x)``: a CBF-QP safety filter around a nominal controller.

``k(x) = argmin_u 1/2 |u - k_nom(x)|_W^2  s.t.  Lfh_j(x) + Lgh_j(x) u >= -alpha_j(h_j(x)) + d``
for every barrier ``j``, and ``u_min <= u <= u_max`` when the system has a box.
The QP goes to a backend of :mod:`safefilter.qp` chosen by name.

Non-finite numbers
------------------
Before any backend sees the QP, the outputs of the user's functions at ``x`` (the
nominal controller, each barrier's ``h`` and ``grad h``, the system's ``f`` and ``g``,
through ``Lfh``, ``Lgh`` and ``alpha(h)``) are checked by :mod:`safefilter.numeric`.
A NaN or an infinity gives a :class:`FilterResult` with status ``"non_finite"``
(``ok`` False, ``u`` all NaN) whose message names the function and the state, the same
for every backend. No policy masks it: ``hold`` and ``relax`` are answers to an
*infeasible* QP, and at a state where the model itself is undefined there is no input
worth holding, so ``non_finite`` is returned under every ``on_infeasible`` policy
(``raise`` included: it is data, like ``infeasible`` from a backend, and
``k(x)``/``__call__`` raises :class:`~safefilter.errors.NonFiniteError`).
"""

from __future__ import annotations

import copy
import math
import numbers
import operator
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .barriers import Barrier
from .class_k import ClassK, Linear, make_class_k
from .errors import ArgumentTypeError, ConfigError, InfeasibleError, NonFiniteError, ShapeError
from .numeric import (
    all_finite,
    callable_arg,
    checked_array,
    describe,
    fmt,
    instance_of,
    non_finite_message,
    nonnegative_float,
    one_of,
    positive_float,
    state_vector,
)
from .qp import QPProblem, get_solver
from .systems import ControlAffineSystem

__all__ = [
    "FilterResult",
    "Controller",
    "NominalController",
    "CBFQPFilter",
    "INFEASIBLE_POLICIES",
    "NON_FINITE",
]

INFEASIBLE_POLICIES = ("raise", "relax", "hold")
_F64 = np.dtype(np.float64)
#: status of a :class:`FilterResult` when a user function gave NaN or an infinity
NON_FINITE = "non_finite"


@dataclass
class FilterResult:
    """One evaluation of the safe controller.

    Attributes
    ----------
    u : ndarray, shape (m,)
        The input to hold.
    status : str
        ``"solved"``, ``"nominal"`` (no filter), ``"relaxed"`` (slack used),
        ``"held"`` (infeasible, previous input kept), ``"infeasible"``, ``"failed"``,
        or ``"non_finite"`` (a user function returned NaN or an infinity at ``x``:
        ``u`` is all NaN and ``message`` names the function and the state).
    solve_time : float
        Seconds spent in the QP backend (0 without a filter).
    solver : str
        Backend that produced ``u``.
    u_nominal : ndarray, shape (m,) or None
        ``k_nom(x)`` (None for ``"non_finite"``).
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
    """Protocol of the safe controller used by the simulator: ``solve(x, u_prev) -> FilterResult``.

    ``reset()`` drops any state kept between calls (QP workspaces); a simulation calls
    it at the start of each run so that runs do not depend on each other.
    """

    system: ControlAffineSystem

    def solve(self, x: np.ndarray, u_prev: np.ndarray | None = None) -> FilterResult:
        raise NotImplementedError

    def _solve(self, x: np.ndarray, u_prev: np.ndarray | None) -> FilterResult:
        """``solve`` on arguments already validated: ``x`` a float64 ``(n,)`` array and
        ``u_prev`` ``None`` or a float64 ``(m,)`` array (the simulator's own states).

        The library's controllers validate in ``solve`` and compute here, so the
        simulator skips a second validation of its states (:func:`unchecked_solve`).
        """
        return self.solve(x, u_prev)

    def reset(self) -> None:
        """Forget state kept between calls (nothing here)."""

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The input ``k(x)``, shape ``(m,)``.

        Raises :class:`~safefilter.errors.NonFiniteError` when a user function returned
        NaN or an infinity at ``x`` (status ``"non_finite"``).
        """
        res = self.solve(x)
        if res.status == NON_FINITE:
            raise NonFiniteError(res.message)
        return res.u

    def _check_args(self, x: Any, u_prev: Any) -> tuple[np.ndarray, np.ndarray | None]:
        x = state_vector("x", x, self.system.nstates)
        if u_prev is not None and getattr(self, "on_infeasible", None) == "hold":  # used by it only
            u_prev = state_vector("u_prev", u_prev, self.system.ninputs, what="one entry per input")
        return x, u_prev

    def _non_finite(self, exc: NonFiniteError, un: np.ndarray | None) -> FilterResult:
        nan = np.full(self.system.ninputs, np.nan)
        return FilterResult(nan, NON_FINITE, 0.0, "", un, message=str(exc))


def _nominal_fn(
    nominal: Callable[[np.ndarray], Any] | None, system: ControlAffineSystem
) -> Callable[[np.ndarray], np.ndarray]:
    """``k_nom`` wrapped so that it returns a checked float64 ``(m,)`` array.

    The shape is checked eagerly on the system's test state (cbfpy style); at run time
    every output goes through :func:`~safefilter.numeric.checked_array` (shape, and NaN /
    infinity -> :class:`~safefilter.errors.NonFiniteError` naming the state).
    """
    m = system.ninputs
    if nominal is None:
        zero = np.zeros(m)
        return lambda x: zero
    callable_arg("nominal", nominal, "a callable k_nom(x) -> (m,) or None")
    x = np.zeros(system.nstates) if system.test_state is None else np.asarray(system.test_state)
    checked_array(nominal(x), (m,), "nominal controller", at=x, finite=False)
    shape = (m,)
    # (an expression exists only once safefilter.expressions, and sympy, were imported)
    expressions = sys.modules.get("safefilter.expressions")
    if (
        expressions is not None
        and isinstance(nominal, expressions.VectorExpression)
        and nominal.size == m
    ):
        # an expression of the right size (checked above) returns float64 (m,): only
        # finiteness is left to check, on the state the controller validated
        value, n = nominal._value, system.nstates
        point = value.point
        errors, isfinite = expressions._FALLBACK_ERRORS, math.isfinite
        F64 = np.dtype(np.float64)
        # the float code of the fast path (codegen.float_function, made at the first
        # call), so that the compiled kernel's controller gives the same inputs; else
        # the function point() calls first; on a tuple, checked before the array
        made: list[Any] = []  # [the function, whether it is the generated float code]

        def make() -> Any:
            if not made:
                from .codegen import float_function

                fn_ = (
                    None
                    if value._const is not None
                    else float_function(nominal.refs, nominal.names)
                )
                made.extend((fn_ if fn_ is not None else value._math, fn_ is not None))
            return made[0] if value._const is None else None

        def floats(xl: list) -> Any:
            """The float code's values at the state ``xl`` (a list), or ``None`` when it
            cannot give a finite value there (then :func:`k_nom_expr` asks ``point``)."""
            fn = made[0] if made and value._const is None else make()
            if fn is None:
                return None
            try:  # (a complex value, e.g. (-1.0)**1.5, is a TypeError in the sum)
                vals = fn(*xl)
                good = isfinite(sum(vals))
            except errors:
                return None
            return vals if good else None

        def k_nom_expr(x: np.ndarray) -> np.ndarray:
            if type(x) is not np.ndarray or x.dtype is not F64 or x.shape != (n,):
                x = state_vector("x", x, n)
            vals = floats(x.tolist())
            if vals is not None:
                return np.array(vals, dtype=float)  # (= point(x))
            out = point(x)
            if not all_finite(out):
                what = "nominal controller"
                raise NonFiniteError(non_finite_message(what, out, x), what, out, x)
            return out

        def float_code() -> Any:
            """The generated float code ``fn(x0, .., x_{n-1}) -> tuple`` of Python numbers
            that :func:`floats` calls, or ``None`` (lambdify's function, a constant):
            CBFQPFilter's per-event path calls it, and this function where it cannot
            give a finite value."""
            fn = make()
            return fn if made[1] else None

        k_nom_expr.float_code = float_code  # type: ignore[attr-defined]
        k_nom_expr.source = nominal  # type: ignore[attr-defined]
        return k_nom_expr

    def k_nom(x: np.ndarray) -> np.ndarray:
        return checked_array(nominal(x), shape, "nominal controller", at=x)

    k_nom.source = nominal  # type: ignore[attr-defined]  # (its batch form, for solve_batch)
    return k_nom


class NominalController(Controller):
    """``k(x) = k_nom(x)`` with no filter, clipped to the input box when there is one."""

    def __init__(self, system: ControlAffineSystem, nominal: Callable[[np.ndarray], Any]) -> None:
        self.system = system
        self.nominal = _nominal_fn(nominal, system)
        self.barriers: list[Barrier] = []

    def solve(self, x: np.ndarray, u_prev: np.ndarray | None = None) -> FilterResult:
        """``k_nom(x)`` clipped to the box; status ``"non_finite"`` when it is not finite."""
        x, u_prev = self._check_args(x, u_prev)
        return self._solve(x, u_prev)

    def _solve(self, x: np.ndarray, u_prev: np.ndarray | None) -> FilterResult:
        try:
            un = self.nominal(x)
        except NonFiniteError as exc:
            return self._non_finite(exc, None)
        return FilterResult(self.system.clip(un), "nominal", 0.0, "none", un)


def _generated_rows(filt: CBFQPFilter) -> Any:
    """``codegen.qp_rows`` of the filter's rows, or ``False`` where it does not apply."""
    from .codegen import qp_rows

    try:
        fn = qp_rows(filt.system, filt.barriers, filt.alphas, filt.margin)
    except Exception:  # noqa: BLE001 - an expression the printer cannot write: numpy rows
        fn = None
    return False if fn is None else fn


def _lean_qp(filt: CBFQPFilter) -> tuple[Any, Any, str] | None:
    """The backend's algorithm on the event's lists, or ``None`` where it does not apply.

    ``(lean, lean_rows, solver)``: ``lean(q, G, h) -> (u, solve_time)``, or ``None`` for
    anything but a solved, finite answer (the caller then asks the backend, which
    reports it); ``lean_rows(v)`` the same on ``v = (*h, *G, *q, ...)``, the tuple of
    :func:`~safefilter.codegen.qp_event`.
    ``q`` (``m`` floats), ``G`` (``nb * m``, row major) and ``h`` (``nb``) are the numbers
    of ``QPProblem(P, q, G, h, lb, ub)``; it runs exactly what the backend would run on
    that problem, the same floats in and out, without the problem and solution objects
    or the dispatch: the closed form of ``auto`` (one row, a diagonal ``W``, a box,
    ``m >= 2``; :meth:`~safefilter.qp.ClosedFormBackend.diag_box`) or DAQP (its C
    routine on buffers kept here, :class:`~safefilter.qp.DaqpFixed`, else
    :meth:`~safefilter.qp.DaqpBackend.raw` on arrays kept here). Other backends go
    through the backend.
    """
    from .qp import SOLVED, AutoBackend, ClosedFormBackend, DaqpBackend, _PCache

    be = filt.backend
    m, nb = filt.system.ninputs, len(filt.barriers)
    lb, ub = filt._lb, filt._ub
    box = lb is not None or ub is not None
    P = filt.P
    cf = dq = None
    if type(be) is AutoBackend:
        if nb <= 1 and (m <= be.closed_form_max_vars or be._general.name != "daqp"):
            cf = be._cf
        elif type(be._general) is DaqpBackend:
            dq = be._general
    elif type(be) is DaqpBackend:
        dq = be
    elif type(be) is ClosedFormBackend:
        cf = be
    isfinite = math.isfinite
    perf = time.perf_counter
    ga, qa = nb, nb + nb * m  # (where G and q start in qp_event's tuple)

    def on_rows(lean: Any) -> Any:
        def lean_rows(v: Any):
            return lean(v[qa : qa + m], v[ga:qa], v[:ga])

        return lean_rows

    if cf is not None:
        if not (nb == 1 and m >= 2 and box):
            return None  # (the other closed forms: through the backend)
        lbl = [-math.inf] * m if lb is None else lb.tolist()
        ubl = [math.inf] * m if ub is None else ub.tolist()
        pc = _PCache(P)  # (= cf._pcache(P): P is replaced, never changed, see CBFQPFilter.P)
        if pc.bad or any(lo > hi for lo, hi in zip(lbl, ubl)):
            return None  # (diag_box's checks, once: the backend reports it)
        diag_box, dinv = cf.diag_box_checked, pc.dinv

        def lean_cf(q: list, G: Any, hv: Any):
            t0 = perf()
            x, status, _ = diag_box(q, lbl, ubl, G, hv[0], dinv)
            if status != SOLVED or not isfinite(sum(x.tolist())):
                return None
            return x, perf() - t0

        return lean_cf, on_rows(lean_cf), "closed_form"
    if dq is None:
        return None
    fixed = dq.fixed(P, nb, lb, ub, extra=m + 1)  # (qp_event's u and w follow q)
    if fixed is not None:
        return fixed.run, fixed.run_rows, "daqp"
    # daqp.solve on arrays kept here
    n = nb + (m if box else 0)
    bu, bl = np.empty(n), np.full(n, -math.inf)
    if box:
        bu[:m] = math.inf if ub is None else ub
        bl[:m] = -math.inf if lb is None else lb
    rows = bu[m:] if box else bu
    sense = np.zeros(n, dtype=np.int32)
    raw = dq.raw

    def lean_daqp(q: list, G: Any, hv: Any):
        rows[:] = hv
        x, flag, _, dt = raw(P, np.array(q), np.array(G).reshape(nb, m), bu, bl, sense)
        if not (flag == 1 or flag == 2):
            return None
        if type(x) is not np.ndarray:  # (daqp returns a new float64 array)
            x = np.array(x, dtype=float)
        if x.shape != (m,) or not isfinite(sum(x.tolist())):
            return None
        return x, dt

    return lean_daqp, on_rows(lean_daqp), "daqp"


def _generated_event(filt: CBFQPFilter, nd: list[float]) -> Any:
    """``codegen.qp_event`` of the filter (rows, ``q`` and the nominal input in one
    function), or ``None`` where it does not apply."""
    from .codegen import qp_event

    source = getattr(filt.nominal, "source", None)
    try:
        return qp_event(filt.system, filt.barriers, filt.alphas, filt.margin, source, nd)
    except Exception:  # noqa: BLE001 - an expression the printer cannot write
        return None


def _event_path(filt: CBFQPFilter) -> Any:
    """The filter's per-event solve, or ``False`` where it does not apply.

    ``event(filt, x, u_prev) -> FilterResult`` computes what :meth:`CBFQPFilter.problem` and
    the backend would, on Python floats from one list of ``x``: the nominal input (its
    generated float code, ``float_code`` of :func:`_nominal_fn`), the rows (the
    generated float code, :func:`_generated_rows`), ``q = -W k_nom(x)`` for the
    diagonal ``W``, and the QP (:func:`_lean_qp`), with no QPProblem or QPSolution.
    Where the nominal input and the rows are both generated, one function computes
    them and ``q`` (:func:`_generated_event`, the same lines); where it cannot give
    finite values, the stages run one by one. Each fast stage is a guard: where it
    cannot give a finite value, the checked code of :class:`CBFQPFilter` (``nominal``,
    ``constraints``, ``_q``, the backend) runs instead, so the non-finite checks, their
    messages and the answers to an unsolved QP stay in one place. Subclasses that
    override ``problem`` or ``constraints`` and non-diagonal weights keep
    :meth:`CBFQPFilter.problem`.
    """
    from .qp import DaqpFixed, QPProblem

    cls = type(filt)
    if cls.problem is not CBFQPFilter.problem or cls.constraints is not CBFQPFilter.constraints:
        return False
    if filt._neg_diag is None:
        return False
    m, nb = filt.system.ninputs, len(filt.barriers)
    k = nb * m
    rows = filt._rows
    if rows is None:
        rows = filt._rows = _generated_rows(filt)
    code = getattr(filt.nominal, "float_code", None)
    nom = None if code is None else code()  # (values that are Python numbers)
    nominal = filt.nominal
    nd = filt._neg_diag.tolist()
    q_finite = all(abs(d) <= 1.0 for d in nd)
    # the whole event's numbers: (*h, *G, *q, *u, w) (codegen.qp_event)
    whole = None if nom is None or rows is False else _generated_event(filt, nd)
    qa = nb + k  # (where q starts in that tuple, then u)
    ua = qa + m
    lean_solver = _lean_qp(filt)
    lean, lean_rows, solver = (None, None, "") if lean_solver is None else lean_solver
    # DAQP's C routine on buffers: run_rows leaves u there (the doubles np.array makes)
    fixed = getattr(lean, "__self__", None)
    u_kept = fixed.extra[:m] if isinstance(fixed, DaqpFixed) and whole is not None else None
    P, lb, ub = filt.P, filt._lb, filt._ub
    isfinite = math.isfinite
    errors = (ArithmeticError, ValueError, TypeError)  # (= expressions._FALLBACK_ERRORS)
    mul = operator.mul
    trusted = QPProblem.trusted

    # (the filter is an argument, not a cell: no reference cycle filter -> event -> filter)
    def event(
        filt: CBFQPFilter, x: np.ndarray, u_prev: np.ndarray | None, xl: list | None = None
    ) -> FilterResult:
        if filt.nominal is not nominal:  # (replaced: a path made for the new one)
            filt._lean = None
            return filt._solve(x, u_prev)
        if xl is None:  # (else x.tolist(), from solve)
            xl = x.tolist()
        if whole is not None:
            try:  # (finite: every entry is; a complex value is a TypeError in the sum)
                v = whole(*xl)
                good = isfinite(sum(v))
            except errors:
                good = False
            if good:
                if u_kept is not None:
                    got = lean_rows(v)
                    un = u_kept.copy()  # (= nominal(x))
                else:
                    un = np.array(v[ua : ua + m], dtype=float)  # (= nominal(x))
                    got = None if lean_rows is None else lean_rows(v)
                if got is not None:
                    return FilterResult(got[0], "solved", got[1], solver, un)
                a = np.array(v[:qa], dtype=float)  # (G and h views of one array)
                G, hv = a[nb:].reshape(nb, m), a[:nb]
                prob = trusted(P, np.array(v[qa:ua]), G, hv, lb, ub, finite=True)
                return filt._finish(x, prob, un, u_prev)
        try:
            vals = None
            if nom is not None:
                try:  # (a complex value is a TypeError in the sum)
                    vals = nom(*xl)
                    if not isfinite(sum(vals)):
                        vals = None
                except errors:
                    vals = None
            if vals is None:
                un = nominal(x)  # (explains a non-finite value)
                vals = un.tolist()
            else:
                un = np.array(vals, dtype=float)  # (= nominal(x))
            v = None
            if rows is not False:
                # (the last entry sums every value computed, see codegen.qp_rows)
                try:
                    v = rows(*xl)
                    if not isfinite(sum(v)):
                        v = None
                except errors:
                    v = None
            if v is None:
                G, hv = filt.constraints(x)  # (explains a non-finite value)
                gl, hl = G.ravel().tolist(), hv.tolist()
            else:
                G = None
                gl, hl = v[:k], v[k : k + nb]
            # -(W un) for the diagonal W, as _q computes it (one product per entry);
            # finite where every |W_ii| <= 1, un being finite
            ql = list(map(mul, nd, vals))
            if not q_finite and not isfinite(sum(ql)):
                ql = filt._q(un, x).tolist()  # (explains a non-finite value)
        except NonFiniteError as exc:
            return filt._non_finite(exc, None)
        except OverflowError as exc:
            return filt._overflow(x, exc)
        if lean is not None:
            got = lean(ql, gl, hl)
            if got is not None:
                return FilterResult(got[0], "solved", got[1], solver, un)
        if G is None:
            a = np.array(v)  # (the arrays of constraints(): G and h are views of one)
            G, hv = a[:k].reshape(nb, m), a[k : k + nb]
        prob = trusted(P, np.array(ql), G, hv, lb, ub, finite=True)
        return filt._finish(x, prob, un, u_prev)

    event.lean = lean  # type: ignore[attr-defined]  # (which QP solve it runs, for tests)
    event.whole = whole  # type: ignore[attr-defined]  # (the one function, or None)
    # solve may call it itself where _solve is this class's (else through _solve)
    event.direct = cls._solve is CBFQPFilter._solve  # type: ignore[attr-defined]
    return event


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
        ``relax_penalty * s**2 / 2``; or ``hold`` the previous input. No policy
        applies to status ``"non_finite"`` (see the module docstring).
    relax_penalty : float
        Penalty of the slack for ``relax``.
    solver_options : dict, optional
        Passed to the backend.
    check_degree : bool
        Refuse, at construction, a barrier with ``Lgh = 0`` at every test state
        (relative degree >= 2: build it with ``Barrier.high_order``) or a system with
        ``g = 0`` (default True; :func:`~safefilter.barriers.check_relative_degree`).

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

    # The data the generated rows, the diagonal weight and the per-event path are made
    # from: replacing one drops them (they are made again at the next solve). Replace,
    # do not change in place (W is copied when set).
    @property
    def margin(self) -> float:
        """``d >= 0``, the strong margin."""
        return self._margin

    @margin.setter
    def margin(self, value: float) -> None:
        self._margin = nonnegative_float("margin", value)
        self._drop_made()

    @property
    def alphas(self) -> list[ClassK]:
        """The class-K function of each barrier's row (replace the list to change them)."""
        return self._alphas

    @alphas.setter
    def alphas(self, value: Sequence[ClassK]) -> None:
        self._alphas = list(value)
        self._drop_made()

    @property
    def barriers(self) -> list[Barrier]:
        """The barriers, one QP row each (replace the list to change them)."""
        return self._barriers

    @barriers.setter
    def barriers(self, value: Sequence[Barrier]) -> None:
        self._barriers = list(value)
        self._drop_made()

    @property
    def P(self) -> np.ndarray:
        """``W``, the QP's weight ``(m, m)`` (set a new one to change it, not its entries)."""
        return self._P

    @P.setter
    def P(self, value: Any) -> None:
        # (checked, a copy; not flagged read-only: some backends' C code wants writable data)
        P = np.array(self._weight(value, self.system.ninputs), dtype=float)
        self._P = P
        off = P - np.diag(np.diag(P)) if P.ndim == 2 else P
        self._neg_diag = -np.diag(P).copy() if P.ndim == 2 and not off.any() else None
        self._drop_made()

    @property
    def backend(self) -> Any:
        """The QP backend (:func:`~safefilter.qp.get_solver`)."""
        return self._backend

    @backend.setter
    def backend(self, value: Any) -> None:
        self._backend = value
        self._lean = None

    def __getstate__(self) -> dict[str, Any]:
        # copies and pickles make their own rows and per-event path (the path holds the
        # backend it was made for)
        state = self.__dict__.copy()
        state["_rows"] = state["_lean"] = None
        return state

    def _drop_made(self) -> None:
        self._rows: Any = None  # the generated rows (codegen.qp_rows); False: none
        self._lean: Any = None  # the per-event solve (_lean_solver); False: none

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
        check_degree: bool = True,
    ) -> None:
        self.system = instance_of("system", system, ControlAffineSystem, "a ControlAffineSystem")
        self.barriers = self._barrier_list(barriers)
        if check_degree:
            from .barriers import check_relative_degree

            for bar in self.barriers:
                check_relative_degree(bar, system)
        for b in self.barriers:
            if b.nstates != system.nstates:
                raise ShapeError(
                    f"barrier {b.name!r} is defined on {b.nstates} states, expected {system.nstates}"
                )
        nb = len(self.barriers)
        if alpha is None:
            alpha = Linear(1.0)
        if isinstance(alpha, (ClassK, dict, str)) or not hasattr(alpha, "__iter__"):
            if isinstance(alpha, (bool, np.bool_)) or not isinstance(
                alpha, (ClassK, dict, str, numbers.Real)
            ):
                raise ArgumentTypeError(
                    "alpha",
                    describe(alpha),
                    "a class-K function (Linear(1.0), a dict, a gain) or one per barrier",
                )
            self.alphas = [make_class_k(alpha)] * nb
        else:
            self.alphas = [make_class_k(a) for a in alpha]
            if len(self.alphas) != nb:
                raise ConfigError(
                    f"got {len(self.alphas)} alpha functions, expected {nb} (one per barrier)",
                    key="alpha",
                )
        self.margin = nonnegative_float("margin", margin)
        self.on_infeasible = one_of("on_infeasible", on_infeasible, INFEASIBLE_POLICIES)
        self.relax_penalty = positive_float("relax_penalty", relax_penalty)
        if solver_options is not None:
            instance_of("solver_options", solver_options, dict, "a dict of backend options")
        m = system.ninputs
        self.P = weight if weight is not None else np.eye(m)
        self.nominal = _nominal_fn(nominal, system)
        self.solver_name = solver
        self.solver_options = dict(solver_options or {})
        self.backend = get_solver(solver, **self.solver_options)
        self._relax_backend = None
        self._lb = system.u_min
        self._ub = system.u_max

    @staticmethod
    def _barrier_list(barriers: Any) -> list[Barrier]:
        expected = "a Barrier or a non-empty sequence of Barrier"
        if isinstance(barriers, Barrier):
            return [barriers]
        if (
            barriers is None
            or isinstance(barriers, (str, bytes))
            or not hasattr(barriers, "__iter__")
        ):
            raise ArgumentTypeError("barriers", describe(barriers), expected)
        out = list(barriers)
        if not out:
            raise ConfigError("a CBF-QP filter needs at least one barrier", key="barriers")
        for j, b in enumerate(out):
            instance_of(f"barriers[{j}]", b, Barrier, "a Barrier")
        return out

    def reset(self) -> None:
        """Fresh backend state: reset the QP backend (and the ``relax`` backend).

        Call it between independent runs so that no workspace (OSQP's factorisation and
        warm start, cvxpy's problem) carries over from one run to the next.
        """
        self.backend.reset()
        if self._relax_backend is not None:
            self._relax_backend.reset()

    def solve_batch(self, X: np.ndarray):
        """The filter at many states at once; see :mod:`safefilter.batch`.

        Parameters
        ----------
        X : array_like, shape (N, n)

        Returns
        -------
        BatchResult
            ``u (N, m)``, ``status`` per state (the same as :meth:`solve` would give).
        """
        from .batch import solve_batch

        return solve_batch(self, X)

    def with_margin(self, margin: float) -> CBFQPFilter:
        """A copy of this filter with another strong margin ``d`` (and its own QP workspace).

        Everything else (system, barriers, nominal, ``alpha``, weight, solver, policy) is
        shared; the copy gets a fresh backend of the same solver, so the two never share
        a warm start. Subclasses are copied as themselves (``copy.copy``).
        """
        new = copy.copy(self)
        new.margin = margin  # (checked; the generated rows are made again)
        new.backend = get_solver(self.solver_name, **self.solver_options)
        new._relax_backend = None
        return new

    @staticmethod
    def _weight(weight: Any, m: int) -> np.ndarray:
        if weight is None:
            return np.eye(m)
        try:
            W = np.asarray(weight, dtype=float)
        except (TypeError, ValueError):
            raise ArgumentTypeError(
                "weight", describe(weight), f"a positive number, a ({m},) vector or an SPD matrix"
            ) from None
        if not all_finite(W):
            raise ConfigError(f"got {fmt(W)}, expected finite entries", key="weight")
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

        Raises
        ------
        NonFiniteError
            A user function (``f``, ``g``, ``h``, ``grad h``) or ``alpha(h)`` gave NaN or
            an infinity at ``x``; the message names it and the state.
        """
        rows = self._rows
        if rows is None:
            rows = self._rows = _generated_rows(self)
        if rows is not False:
            # the generated float code (codegen.qp_rows); a value it cannot give, or
            # a non-finite one, is worked out again below, which names the function
            try:  # (a complex value is a TypeError in the sum; a list x has no tolist)
                v = rows(*(x.tolist() if type(x) is np.ndarray else np.ravel(x).tolist()))
                good = math.isfinite(sum(v))  # (the last entry sums every value computed)
            except (ArithmeticError, ValueError, TypeError):
                good = False
            if good:
                nb = len(self._barriers)
                k = nb * self.system.ninputs
                a = np.array(v)  # one array; G and h are views of it
                return a[:k].reshape(nb, self.system.ninputs), a[k : k + nb]
        fx = self.system.f(x)
        gx = self.system.g(x)
        nb = len(self.barriers)
        G = np.empty((nb, self.system.ninputs))
        hv = np.empty(nb)
        for j, (bar, alpha) in enumerate(zip(self.barriers, self.alphas)):
            dh = bar.gradient(x)
            G[j] = -(dh @ gx)
            hx = bar(x)
            if not math.isfinite(hx):
                what = f"barrier {bar.name!r} h(x)"
                raise NonFiniteError(non_finite_message(what, hx, x), what, hx, x)
            try:
                ah = alpha(hx)
            except OverflowError:
                what = f"barrier {bar.name!r}: alpha(h) with h = {hx:.6g}"
                msg = f"{what} overflowed at x = {fmt(x)}"
                raise NonFiniteError(msg, what, hx, x) from None
            v = float(dh @ fx) + ah - self.margin
            if not math.isfinite(v):
                raise self._explain(x, fx, gx)
            hv[j] = v
        if not all_finite(G):
            raise self._explain(x, fx, gx)
        return G, hv

    def _explain(self, x: np.ndarray, fx: Any, gx: Any) -> NonFiniteError:
        """Which function made a row of the QP non-finite (called on failure only)."""
        for what, v in (("system f(x)", fx), ("system g(x)", gx)):
            v = np.asarray(v, dtype=float)
            if not all_finite(v):
                return NonFiniteError(non_finite_message(what, v, x), what, v, x)
        for bar, alpha in zip(self.barriers, self.alphas):
            dh = bar.gradient(x)
            if not all_finite(dh):
                what = f"barrier {bar.name!r} grad h(x)"
                return NonFiniteError(non_finite_message(what, dh, x), what, dh, x)
            hx = bar(x)
            for what, v in (
                (f"barrier {bar.name!r}: Lfh = grad h . f", float(dh @ fx)),
                (f"barrier {bar.name!r}: Lgh = grad h . g", np.asarray(dh @ gx)),
                (f"barrier {bar.name!r}: alpha(h) with h = {hx:.6g}", float(alpha(hx))),
            ):
                if not all_finite(v):
                    return NonFiniteError(non_finite_message(what, v, x), what, v, x)
        what = "CBF-QP row (overflow)"
        return NonFiniteError(f"{what} at x = {fmt(x)} is not finite", what, None, x)

    def _q(self, un: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The QP's linear term ``-W k_nom(x)``, checked finite."""
        # -(P @ un), exactly, for a diagonal P (the common weight): no matrix product
        q = -(self.P @ un) if self._neg_diag is None else self._neg_diag * un
        if not all_finite(q):
            what = "W k_nom(x) (overflow)"
            raise NonFiniteError(non_finite_message(what, q, x), what, q, x)
        return q

    def problem(self, x: np.ndarray) -> tuple[QPProblem, np.ndarray]:
        """The QP at ``x`` and the nominal input ``(m,)``.

        Raises :class:`~safefilter.errors.NonFiniteError` when a user function is not
        finite at ``x`` (so a backend never sees a NaN).
        """
        un = self.nominal(x)
        G, hv = self.constraints(x)
        q = self._q(un, x)
        if q.shape == (self.P.shape[0],) and q.dtype == np.float64:
            # hot path: every array is float64 of the right shape (built here or validated
            # at construction), so skip QPProblem's re-validation (~3 us per event)
            return QPProblem.trusted(self.P, q, G, hv, self._lb, self._ub, finite=True), un
        return QPProblem(self.P, q, G, hv, self._lb, self._ub), un

    def solve(self, x: np.ndarray, u_prev: np.ndarray | None = None) -> FilterResult:
        """Solve the QP at ``x``; apply the infeasibility policy when it has no solution.

        Parameters
        ----------
        x : array_like, shape (n,)
            The state (finite; else :class:`~safefilter.errors.ArgumentError`).
        u_prev : array_like, shape (m,), optional
            The input held so far (for the ``hold`` policy).

        Returns
        -------
        FilterResult
            Status ``"non_finite"`` (under every policy) when a user function gave NaN
            or an infinity at ``x``.
        """
        if (
            type(x) is np.ndarray
            and x.dtype is _F64
            and x.shape == (self.system.nstates,)
            and (u_prev is None or self.on_infeasible != "hold")
        ):
            xl = x.tolist()
            if math.isfinite(sum(xl)):  # (finite: every entry is)
                event = self._lean
                if event is None:
                    event = self._lean = _event_path(self)
                if event is not False and event.direct:
                    return event(self, x, u_prev, xl)  # (= _solve, with the list made here)
                return self._solve(x, u_prev)
        x, u_prev = self._check_args(x, u_prev)  # (a state that is not plain)
        return self._solve(x, u_prev)

    def _solve(self, x: np.ndarray, u_prev: np.ndarray | None) -> FilterResult:
        event = self._lean
        if event is None:
            event = self._lean = _event_path(self)
        if event is not False:
            return event(self, x, u_prev)
        try:
            prob, un = self.problem(x)  # (a method subclasses override, e.g. in bench.py)
        except NonFiniteError as exc:
            return self._non_finite(exc, None)
        except OverflowError as exc:
            return self._overflow(x, exc)
        return self._finish(x, prob, un, u_prev)

    def _overflow(self, x: np.ndarray, exc: OverflowError) -> FilterResult:
        """Status ``"non_finite"`` for an OverflowError (``math.exp(1000)``) in a user function."""
        what = "a user function (OverflowError)"
        return self._non_finite(NonFiniteError(f"{what} at x = {fmt(x)}: {exc}", what), None)

    def _finish(
        self, x: np.ndarray, prob: QPProblem, un: np.ndarray, u_prev: np.ndarray | None
    ) -> FilterResult:
        """The backend's answer to ``prob``, and the infeasibility policy when it has none."""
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

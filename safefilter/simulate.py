"""The event-triggered hybrid simulator.

At each event ``t_i`` the safe controller is evaluated at ``x(t_i)``; its
output ``u_i`` is held while the flow ``x' = f(x) + g(x) u_i`` is integrated
with an adaptive Dormand-Prince 5(4) method with dense output. After every
accepted step the trigger function is checked at the step's midpoint and end;
when it has reached 0 the event time is located by Brent's method on the
dense output (never on a time grid). When both samples are positive but the
function has an interior minimum in the step (it falls at the start and rises
at the end, or the midpoint is below both ends), a golden-section search looks
for a dip below 0 and back between the samples: that is an event too. Scheduled events (periodic,
self-triggered) are landed on exactly by shortening the step.

Runs end with a named status (as ``scipy.integrate.solve_ivp`` results do):

- ``completed``: ``t_final`` reached;
- ``max_events``: the event budget ran out (the naive trigger's pile-up);
- ``diverged``: a non-finite or exploding state or input, or the step size underflowed;
- ``infeasible``: the QP had no solution under the ``raise`` policy;
- ``solver_failed``: the QP backend failed and no fallback produced an input.
"""

from __future__ import annotations

import math
import time
import warnings
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import brentq

from .barriers import Barrier
from .codegen import (  # noqa: F401  (FAST_MAX_STATES: public through this module)
    _FAST_ERRORS,
    _MAXITER,
    _RTOL,
    _XTOL,
    FAST_MAX_STATES,
    _Kernels,
    _kernels,
)
from .codegen import NSTAGES as _NSTAGES
from .codegen import A as _A
from .codegen import B as _B
from .codegen import E as _E
from .codegen import P as _P
from .errors import ConfigError, InfeasibleError, ZenoWarning
from .filter import Controller, FilterResult, NominalController
from .issf import ISSfConstants
from .systems import ControlAffineSystem, as_state
from .triggers import Monitor, Trigger, TriggerContext

__all__ = ["simulate", "SimulationResult", "STATUSES", "hold_error"]

STATUSES = ("completed", "max_events", "diverged", "infeasible", "solver_failed")


class _Buffer:
    """A growable float array of rows, decimated by 2 when it reaches ``max_rows``.

    ``on_drop(rows)``, when given, receives every row that is not kept (skipped by
    the stride or removed by decimation), in batches; :meth:`flush` sends the rest.
    """

    def __init__(
        self,
        width: int,
        max_rows: int,
        on_drop: Callable[[np.ndarray], None] | None = None,
    ) -> None:
        self.data = np.empty((1024, width))
        self.n = 0
        self.max_rows = max(int(max_rows), 16)
        self.stride = 1
        self._skip = 0
        self.on_drop = on_drop
        self._pending: list[np.ndarray] = []

    def flush(self) -> None:
        """Send the skipped rows still pending to ``on_drop``."""
        if self._pending and self.on_drop is not None:
            self.on_drop(np.array(self._pending, dtype=float))
        self._pending = []

    def append(self, row: np.ndarray, force: bool = False) -> None:
        if not force:
            self._skip += 1
            if self._skip < self.stride:
                if self.on_drop is not None:
                    self._pending.append(np.array(row, dtype=float))
                    if len(self._pending) >= 4096:
                        self.flush()
                return
        self._skip = 0
        if self.n == self.data.shape[0]:
            if self.n >= self.max_rows:
                # keep every other row: memory stays bounded however long the run
                if self.on_drop is not None:
                    self.on_drop(self.data[0 : self.n : 2].copy())
                self.data[: self.n // 2] = self.data[1 : self.n : 2]
                self.n //= 2
                self.stride *= 2
            else:
                grown = np.empty((min(2 * self.n, self.max_rows), self.data.shape[1]))
                grown[: self.n] = self.data[: self.n]
                self.data = grown
        self.data[self.n] = row
        self.n += 1

    def last_time(self) -> float:
        return float(self.data[self.n - 1, 0])

    def array(self) -> np.ndarray:
        return self.data[: self.n].copy()


@dataclass
class SimulationResult:
    """Everything recorded in one event-triggered run.

    Attributes
    ----------
    status : str
        One of :data:`STATUSES`.
    message : str
        Human-readable reason the run ended.
    event_times : ndarray, shape (E,)
        Times of the controller evaluations, starting with 0 (``t0``).
    inputs : ndarray, shape (E, m)
        Held inputs ``u_i``.
    event_states : ndarray, shape (E, n)
        ``x(t_i)``.
    qp_status : list of str, length E
        Status of each evaluation (``solved``, ``nominal``, ``relaxed``, ``held``, ...).
    solve_times : ndarray, shape (E,)
        Seconds spent in the QP backend at each event.
    t : ndarray, shape (N,)
        Dense trajectory times (step ends, step midpoints and events; decimated on long runs).
    x : ndarray, shape (N, n)
        Dense trajectory states.
    h : ndarray, shape (N, nbarriers)
        Original barriers along the dense trajectory.
    t_end : float
        Time the run stopped.
    miet_bound : float or None
        Guaranteed minimum interevent time of the trigger, when it has one.
    wall_time : float
        Seconds of wall-clock time of the run.
    path : str
        ``"fast"`` (generated float kernels) or ``"plain"`` (numpy loop), see :func:`simulate`.
    h_min_all : ndarray, shape (nbarriers,), optional
        Minimum of each original barrier over every trajectory point the integrator
        produced (step ends, midpoints, events), including the points that decimation
        dropped from ``t``/``x``/``h``; :attr:`h_min` uses it when present.
    """

    status: str
    message: str
    label: str
    trigger: dict[str, Any]
    event_times: np.ndarray
    inputs: np.ndarray
    event_states: np.ndarray
    qp_status: list[str]
    solve_times: np.ndarray
    t: np.ndarray
    x: np.ndarray
    h: np.ndarray
    t_end: float
    miet_bound: float | None
    wall_time: float
    barrier_names: list[str] = field(default_factory=list)
    state_names: list[str] = field(default_factory=list)
    nsteps: int = 0
    nrejected: int = 0
    slacks: np.ndarray | None = None
    path: str = "plain"
    h_min_all: np.ndarray | None = None

    @property
    def success(self) -> bool:
        """True when the run reached ``t_final``."""
        return self.status == "completed"

    @property
    def solves(self) -> int:
        """Number of controller evaluations, including the one at ``t = 0``."""
        return int(self.event_times.size)

    @property
    def interevent_times(self) -> np.ndarray:
        """``t_{i+1} - t_i`` for the completed intervals, shape ``(E - 1,)``."""
        return np.diff(self.event_times)

    @property
    def h_min(self) -> float:
        """Minimum of the original barrier(s) over the trajectory (decimated points included)."""
        each = self.h_min_each
        return float(min(each)) if each else math.nan

    @property
    def h_min_each(self) -> list[float]:
        """Minimum of each barrier over the trajectory (decimated points included)."""
        if self.h_min_all is not None and len(self.h_min_all):
            low = np.asarray(self.h_min_all, dtype=float)
            if self.h.size:
                low = np.minimum(low, np.min(self.h, axis=0))
            return [float(v) for v in low]
        return [float(v) for v in np.min(self.h, axis=0)] if self.h.size else []

    @property
    def safe(self) -> bool:
        """``h_min >= -1e-9``: the original safe set ``C = {h >= 0}`` was kept."""
        return bool(self.h_min >= -1e-9)

    @property
    def guaranteed_shift(self) -> float | None:
        """``b`` of the set ``{h >= -b}`` the trigger law guarantees (``None``: no guarantee).

        0 for the naive, strong, direct and self-triggered laws (``C`` itself), ``b``
        for the superset trigger (Corollary 1 guarantees only ``C_b = {h >= -b}``), the
        smallest over the members of an ``any_of`` (each member's condition holds).
        """
        return _guaranteed_shift(self.trigger)

    @property
    def guarantee_met(self) -> bool | None:
        """``h_min >= -b - 1e-9`` for the guaranteed set; ``None`` without a guarantee."""
        b = self.guaranteed_shift
        if b is None or math.isnan(self.h_min):
            return None
        return bool(self.h_min >= -b - 1e-9)

    def interevent_stats(self) -> dict[str, float] | None:
        """``{"min", "mean", "max", "median"}`` of the interevent times (``None``: < 2 events)."""
        d = self.interevent_times
        if d.size == 0:
            return None
        return {
            "min": float(d.min()),
            "mean": float(d.mean()),
            "max": float(d.max()),
            "median": float(np.median(d)),
        }

    def summary(self) -> dict[str, Any]:
        """The JSON record of the run (the ``runs`` entries of results.json), without arrays."""
        stats = self.interevent_stats()
        counts: dict[str, int] = {}
        for s in self.qp_status:
            counts[s] = counts.get(s, 0) + 1
        return {
            "label": self.label,
            "type": self.trigger.get("type"),
            "trigger": self.trigger,
            "status": self.status,
            "message": self.message,
            "solves": self.solves,
            "t_end": self.t_end,
            "interevent": stats,
            "miet_bound": self.miet_bound,
            "miet_respected": None
            if self.miet_bound is None or stats is None
            else bool(stats["min"] >= self.miet_bound * (1 - 1e-9)),
            "h_min": self.h_min,
            "h_min_each": self.h_min_each,
            "barriers": self.barrier_names,
            "safe": self.safe,
            "guaranteed_set": _guaranteed_set(self.guaranteed_shift),
            "guarantee_met": self.guarantee_met,
            "qp_status_counts": counts,
            "solve_time_s": float(self.solve_times.sum()),
            "wall_time_s": self.wall_time,
            "nsteps": self.nsteps,
            "nrejected": self.nrejected,
            "max_slack": float(self.slacks.max())
            if self.slacks is not None and self.slacks.size
            else 0.0,
        }

    def to_dict(self, arrays: bool = True) -> dict[str, Any]:
        """Summary plus event times (and, with ``arrays``, the event record)."""
        out = self.summary()
        out["event_times"] = self.event_times.tolist()
        if arrays:
            out["inputs"] = self.inputs.tolist()
            out["qp_status"] = list(self.qp_status)
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays to save (``np.savez``) for plots and reports."""
        return {
            "t": self.t,
            "x": self.x,
            "h": self.h,
            "event_times": self.event_times,
            "inputs": self.inputs,
            "event_states": self.event_states,
            "solve_times": self.solve_times,
        }

    def plot(self, ax=None, **kwargs):
        """Interevent times per event (log scale) with the MIET bound; returns the axes."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots()
        d = self.interevent_times
        ax.semilogy(np.arange(1, d.size + 1), d, ".", ms=2, label=self.label, **kwargs)
        if self.miet_bound is not None:
            ax.axhline(self.miet_bound, ls="--", color="k", lw=1, label="MIET bound")
        ax.set_xlabel("event")
        ax.set_ylabel("interevent time [s]")
        ax.legend()
        return ax


_SAFE_KINDS = ("naive", "strong", "direct", "self")


def _guaranteed_shift(params: dict[str, Any]) -> float | None:
    """``b`` of the set ``{h >= -b}`` a trigger (in its ``params()`` form) guarantees."""
    kind = params.get("type")
    if kind in _SAFE_KINDS:
        return 0.0
    if kind == "superset":
        return float(params["b"])
    if kind == "any_of":
        shifts = [_guaranteed_shift(m) for m in params.get("members", [])]
        known = [v for v in shifts if v is not None]
        return min(known) if known else None
    return None


def _guaranteed_set(b: float | None) -> str | None:
    if b is None:
        return None
    return "h >= 0" if b == 0 else f"h >= -{b:g}"


def _as_controller(controller: Any, system: ControlAffineSystem) -> Controller:
    if isinstance(controller, Controller):
        return controller
    if callable(controller):
        return NominalController(system, controller)
    raise ConfigError(
        "controller must be a Controller (e.g. CBFQPFilter) or a callable x -> u, "
        f"got {type(controller).__name__}"
    )


class _Run:
    """Records of one run, shared by the plain and the fast loop."""

    def __init__(
        self,
        ctrl: Controller,
        n: int,
        m: int,
        max_points: int,
        fast: bool,
        on_drop: Callable[[np.ndarray], None] | None = None,
    ) -> None:
        self.ctrl = ctrl
        self.n, self.m = n, m
        self.ev_t: list[float] = []
        self.ev_u: list[np.ndarray] = []
        self.ev_x: list[np.ndarray] = []
        self.ev_status: list[str] = []
        self.ev_time: list[float] = []
        self.ev_slack: list[float] = []
        self.dense: _Buffer | _FloatBuffer = (
            _FloatBuffer(n + 1, max_points, on_drop)
            if fast
            else _Buffer(n + 1, max_points, on_drop)
        )
        self.status, self.message = "completed", ""
        self.nsteps = self.nrejected = 0

    def evaluate(self, t: float, x: np.ndarray, u_prev: np.ndarray | None) -> FilterResult | None:
        """Solve the controller at ``x`` and record the event; ``None`` ends the run."""
        try:
            res = self.ctrl.solve(x, u_prev)
        except InfeasibleError as exc:
            self.status, self.message = "infeasible", f"at t = {t:.9g}: {exc}"
            return None
        if not res.ok:
            self.status = "infeasible" if res.status == "infeasible" else "solver_failed"
            self.message = (
                f"controller returned status {res.status!r} at t = {t:.9g}: {res.message}"
            )
            return None
        u = res.u
        if type(u) is not np.ndarray or u.dtype != np.float64 or u.shape != (self.m,):
            u = np.asarray(u, dtype=float).reshape(self.m)
        if not all(map(math.isfinite, u.tolist())):
            self.status, self.message = "diverged", f"non-finite input {u.tolist()} at t = {t:.9g}"
            return None
        res.u = u
        self.ev_t.append(t)
        self.ev_u.append(u)
        self.ev_x.append(x.copy())
        self.ev_status.append(res.status)
        self.ev_time.append(res.solve_time)
        self.ev_slack.append(res.slack)
        return res

    def budget_spent(self, fire_t: float, max_events: int, label: str) -> None:
        self.status = "max_events"
        d = np.diff(self.ev_t)
        dmin = float(d.min()) if d.size else math.nan
        self.message = (
            f"event budget max_events = {max_events} spent at t = {fire_t:.9g}; "
            f"smallest interevent time {dmin:.3g} s"
        )
        warnings.warn(f"{label}: {self.message}", ZenoWarning, stacklevel=4)


def simulate(
    system: ControlAffineSystem,
    controller: Controller | Callable[[np.ndarray], np.ndarray],
    trigger: Trigger,
    x0: Sequence[float] | np.ndarray,
    t_final: float,
    *,
    barriers: Barrier | Sequence[Barrier] | None = None,
    issf: ISSfConstants | None = None,
    max_events: int = 100_000,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_step: float = math.inf,
    max_points: int = 400_000,
    divergence_bound: float = 1e12,
    label: str | None = None,
    fast: bool | None = None,
) -> SimulationResult:
    """Simulate the sample-and-hold closed loop under a trigger law.

    Parameters
    ----------
    system : ControlAffineSystem
        The plant.
    controller : Controller or callable
        The safe controller ``k`` (e.g. :class:`~safefilter.filter.CBFQPFilter`), or
        a plain callable ``x -> u`` of shape ``(m,)``.
    trigger : Trigger
        The trigger law.
    x0 : array_like, shape (n,)
        Initial state.
    t_final : float
        End of the horizon.
    barriers : Barrier or sequence, optional
        Barriers watched by the trigger and recorded along the trajectory;
        defaults to the controller's barriers.
    issf : ISSfConstants, optional
        Constants of the ISSf-BF inequality (needed by every trigger but periodic).
    max_events : int
        Event budget including the solve at ``t = 0``; the run ends with
        status ``max_events`` when it is spent.
    rtol, atol : float
        Integrator tolerances.
    max_step : float
        Largest integration step.
    max_points : int
        Cap on stored dense-trajectory points (decimated beyond; the event
        record is never decimated).
    divergence_bound : float
        ``|x|`` above which the run ends as ``diverged``.
    label : str, optional
        Name of the run (default: the trigger's label).
    fast : bool, optional
        The integrator loop. ``None`` (default): the *fast path* when it applies,
        else the plain one; ``True``: the fast path or :class:`ConfigError`;
        ``False``: the plain path. The fast path applies when ``f`` and ``g`` are
        :class:`~safefilter.expressions.VectorExpression` /
        :class:`~safefilter.expressions.MatrixExpression` (experiment files) with
        ``n <= 12`` and the trigger function is built from expression barriers
        (every built-in trigger): the flow, the Dormand-Prince step, its dense
        output and the trigger function are then generated as straight-line
        float code, and Brent's method runs in pure Python, with the same steps,
        events and records as the plain path (event times agree to ~1e-12). The
        controller is always called with numpy arrays. A math error inside the
        generated code (domain error, overflow) reruns the plain path.

    Returns
    -------
    SimulationResult
        ``path`` says which loop ran (``"fast"`` or ``"plain"``).
    """
    wall0 = time.perf_counter()
    n, m = system.nstates, system.ninputs
    x = as_state(x0, n, "x0").copy()
    if not (isinstance(t_final, (int, float)) and math.isfinite(t_final) and t_final > 0):
        raise ConfigError(f"t_final must be a positive number, got {t_final!r}", key="t_final")
    if (
        isinstance(max_events, bool)
        or not isinstance(max_events, (int, np.integer))
        or max_events < 1
    ):
        raise ConfigError(
            f"max_events must be a positive integer, got {max_events!r}", key="max_events"
        )
    ctrl = _as_controller(controller, system)
    if barriers is None:
        bars = list(getattr(ctrl, "barriers", []))
    else:
        bars = [barriers] if isinstance(barriers, Barrier) else list(barriers)
    ctx = TriggerContext(system, bars, issf or ISSfConstants())
    if not bars and trigger.kind not in ("periodic",):
        raise ConfigError(f"the {trigger.kind} trigger needs at least one barrier")
    mon: Monitor = trigger.monitor(ctx)
    t_final = float(t_final)
    opts = (t_final, rtol, atol, max_step, divergence_bound, int(max_events), trigger.label)
    kernels = None if fast is False else _kernels(system, mon)
    if fast is True and kernels is None:
        raise ConfigError(
            "fast=True needs a system with expression f and g (n <= 12) and a trigger whose "
            "function comes from expression barriers; use fast=None to fall back"
        )
    # minimum of each barrier over the trajectory points that decimation does not keep
    dropped_min = np.full(len(bars), math.inf)

    def on_drop(rows: np.ndarray) -> None:
        X = rows[:, 1:]
        X = X[np.all(np.isfinite(X), axis=1)]
        if X.shape[0]:
            for j, b in enumerate(bars):
                dropped_min[j] = min(dropped_min[j], float(np.min(b.values(X) - b.offset)))

    drop = on_drop if bars else None
    x_start = x
    run = None
    if kernels is not None:
        run = _Run(ctrl, n, m, max_points, fast=True, on_drop=drop)
        try:
            t, x = _loop_fast(run, kernels, mon, x, *opts)
        except _FAST_ERRORS:
            run = None  # a math error in the generated code: redo the run on the plain path
            dropped_min[:] = math.inf
    if run is None:
        run = _Run(ctrl, n, m, max_points, fast=False, on_drop=drop)
        t, x = _loop_plain(run, system, mon, x_start, *opts)
    dense = run.dense
    dense.flush()
    if dense.last_time() != t and np.all(np.isfinite(x)):
        dense.append(np.concatenate([[t], x]), force=True)
    traj = dense.array()
    T, X = traj[:, 0], traj[:, 1:]
    finite = np.all(np.isfinite(X), axis=1)
    H = (
        np.column_stack([b.values(X[finite]) - b.offset for b in bars])
        if bars
        else np.zeros((int(finite.sum()), 0))
    )
    h_all = np.minimum(dropped_min, H.min(axis=0)) if H.shape[0] else dropped_min
    return SimulationResult(
        status=run.status,
        message=run.message or f"reached t_final = {t_final:g}",
        label=label or trigger.label,
        trigger=trigger.params(),
        event_times=np.asarray(run.ev_t, dtype=float),
        inputs=np.asarray(run.ev_u, dtype=float).reshape(-1, m),
        event_states=np.asarray(run.ev_x, dtype=float).reshape(-1, n),
        qp_status=run.ev_status,
        solve_times=np.asarray(run.ev_time, dtype=float),
        t=T[finite],
        x=X[finite],
        h=H,
        t_end=float(t),
        miet_bound=mon.miet_bound,
        wall_time=time.perf_counter() - wall0,
        barrier_names=[b.name for b in bars],
        state_names=list(system.state_names),
        nsteps=run.nsteps,
        nrejected=run.nrejected,
        slacks=np.asarray(run.ev_slack, dtype=float),
        path="fast" if isinstance(dense, _FloatBuffer) else "plain",
        h_min_all=h_all if bars and np.all(np.isfinite(h_all)) else None,
    )


def _loop_plain(
    run: _Run,
    system: ControlAffineSystem,
    mon: Monitor,
    x: np.ndarray,
    t_final: float,
    rtol: float,
    atol: float,
    max_step: float,
    divergence_bound: float,
    max_events: int,
    label: str,
) -> tuple[float, np.ndarray]:
    """The reference loop on numpy arrays; works with any callables. Returns ``(t, x)``."""
    n = run.n
    f, g = system.f, system.g
    dense = run.dense
    t = 0.0
    dense.append(np.concatenate([[t], x]), force=True)
    res = run.evaluate(t, x, None)
    if res is None:
        return t, x
    u = res.u
    mon.reset(t, x, u)
    xdot = f(x) + g(x) @ u
    # trigger function at the step start and its rate there (None: not known yet)
    v_start: float | None = mon.value(x) if mon.monitored else None
    rate: float | None = None
    K = np.empty((_NSTAGES + 1, n))
    hstep = _initial_step(x, xdot, t_final, rtol, atol)
    hmin_abs = 1e-15
    while True:
        t_sched = mon.next_time()
        t_stop = min(t_sched, t_final)
        if t >= t_final:
            break
        if t_stop <= t:  # scheduled now (zero-length interval): event at once
            fire_t, fire_x = t, x
        else:
            fire_t = None
            hstep = min(hstep, max_step, t_stop - t)
            # ---- one adaptive Dormand-Prince step, retried until accepted
            while True:
                K[0] = xdot
                for s in range(1, _NSTAGES):
                    dx = K[:s].T @ _A[s, :s] * hstep
                    y = x + dx
                    K[s] = f(y) + g(y) @ u
                x_new = x + hstep * (K[:-1].T @ _B)
                xdot_new = f(x_new) + g(x_new) @ u
                K[-1] = xdot_new
                scale = atol + rtol * np.maximum(np.abs(x), np.abs(x_new))
                err_vec = (K.T @ _E) * hstep / scale
                err = math.sqrt(float(np.dot(err_vec, err_vec)) / n)
                if not math.isfinite(err):
                    err = math.inf
                if err <= 1.0:
                    break
                run.nrejected += 1
                hstep *= max(0.2, 0.9 * err**-0.2) if math.isfinite(err) else 0.2
                if hstep < hmin_abs * max(1.0, abs(t)):
                    run.status = "diverged"
                    run.message = f"step size underflow at t = {t:.9g} (x = {x.tolist()})"
                    break
            if run.status != "completed":
                break
            run.nsteps += 1
            t_new = t + hstep
            landed = t_new >= t_stop * (1 - 1e-15) and hstep == t_stop - t
            if landed:
                t_new = t_stop
            Q = K.T @ _P  # (n, 4): x(theta) = x + h Q [theta, theta^2, theta^3, theta^4]

            def dense_at(theta: float, x=x, Q=Q, h=hstep) -> np.ndarray:
                return x + h * (Q @ np.array([theta, theta**2, theta**3, theta**4]))

            x_mid = dense_at(0.5)
            if mon.monitored:
                v_mid = mon.value(x_mid)
                v_end = mon.value(x_new) if v_mid > 0 else v_mid
                if v_mid <= 0 or v_end <= 0:
                    lo, hi = (0.0, 0.5) if v_mid <= 0 else (0.5, 1.0)
                    if mon.value(dense_at(lo)) <= 0:  # only at lo = 0 after a reset on the boundary
                        theta = lo
                    else:
                        theta = brentq(
                            lambda th: mon.value(dense_at(th)),
                            lo,
                            hi,
                            xtol=_XTOL,
                            rtol=_RTOL,
                            maxiter=_MAXITER,
                        )
                    fire_t = t + theta * hstep
                    fire_x = dense_at(theta)
                    if theta > 0.5:
                        dense.append(np.concatenate([[t + 0.5 * hstep], x_mid]))
                    dense.append(np.concatenate([[fire_t], fire_x]), force=True)
                else:
                    # every sample > 0: a dip below 0 and back between them is an event too
                    def phi(th: float) -> float:
                        return mon.value(dense_at(th))

                    v_pre = phi(1.0 - _FD)
                    dip = _dip(
                        phi, v_start, v_mid, v_end, v_pre, None if rate is None else rate * hstep
                    )
                    if dip is not None:
                        theta = brentq(phi, 0.0, dip[0], xtol=_XTOL, rtol=_RTOL, maxiter=_MAXITER)
                        fire_t = t + theta * hstep
                        fire_x = dense_at(theta)
                        if theta > 0.5:
                            dense.append(np.concatenate([[t + 0.5 * hstep], x_mid]))
                        dense.append(np.concatenate([[fire_t], fire_x]), force=True)
                    else:
                        v_start, rate = v_end, (v_end - v_pre) / hstep
            if fire_t is None:
                dense.append(np.concatenate([[t + 0.5 * hstep], x_mid]))
                dense.append(np.concatenate([[t_new], x_new]), force=landed)
                t, x, xdot = t_new, x_new, xdot_new
                if not np.all(np.isfinite(x)) or float(np.max(np.abs(x))) > divergence_bound:
                    run.status = "diverged"
                    run.message = f"state left |x| < {divergence_bound:g} at t = {t:.9g}"
                    break
                # next step size from the error estimate
                hstep *= min(10.0, max(0.2, 0.9 * err**-0.2)) if err > 0 else 10.0
                if landed and t_sched <= t_final and t >= t_sched:
                    fire_t, fire_x = t, x
                else:
                    continue
            else:
                hstep *= min(10.0, max(0.2, 0.9 * err**-0.2)) if err > 0 else 10.0
        # ---- an event at fire_t
        if fire_t >= t_final * (1.0 - 4e-16):  # a scheduled time one round-off short of the end
            t, x = fire_t, fire_x
            break
        if len(run.ev_t) >= max_events:
            t, x = fire_t, fire_x
            run.budget_spent(fire_t, max_events, label)
            break
        t, x = fire_t, np.array(fire_x, dtype=float)
        if not np.all(np.isfinite(x)):
            run.status, run.message = "diverged", f"non-finite state at t = {t:.9g}"
            break
        res = run.evaluate(t, x, u)
        if res is None:
            break
        u = res.u
        mon.reset(t, x, u)
        xdot = f(x) + g(x) @ u
        v_start, rate = (mon.value(x) if mon.monitored else None), None
    return t, x


def _loop_fast(
    run: _Run,
    kern: _Kernels,
    mon: Monitor,
    x0: np.ndarray,
    t_final: float,
    rtol: float,
    atol: float,
    max_step: float,
    divergence_bound: float,
    max_events: int,
    label: str,
) -> tuple[float, np.ndarray]:
    """The same loop as :func:`_loop_plain` on Python floats with generated kernels."""
    n = run.n
    step, rhs, dense_fn, tdense, trig = kern.step, kern.rhs, kern.dense, kern.tdense, kern.trig
    monitored = mon.monitored
    dense = run.dense
    inf = math.inf
    isfinite = math.isfinite
    t = 0.0
    x = tuple(x0.tolist())
    dense.append((t, *x), force=True)
    x_np = x0
    res = run.evaluate(t, x_np, None)
    if res is None:
        return t, x_np
    u_np = res.u
    u = tuple(u_np.tolist())
    mon.reset(t, x_np, u_np)
    targs = (*x, *u)  # (x_i, u_i) of the trigger function
    xdot = rhs(*x, *u)
    v_start = trig(*x, *targs) if monitored else None
    rate = None
    hstep = _initial_step(x_np, np.array(xdot), t_final, rtol, atol)
    hmin_abs = 1e-15
    i0, i1, i2 = 1, 1 + n, 1 + 2 * n
    while True:
        t_sched = mon.next_time()
        t_stop = t_sched if t_sched < t_final else t_final
        if t >= t_final:
            break
        if t_stop <= t:
            fire_t, fire_x = t, x
        else:
            fire_t = None
            hstep = min(hstep, max_step, t_stop - t)
            while True:
                r = step(hstep, rtol, atol, *x, *xdot, *u)
                err = r[0]
                if err <= 1.0:
                    break
                run.nrejected += 1
                hstep *= max(0.2, 0.9 * err**-0.2) if err != inf else 0.2
                if hstep < hmin_abs * max(1.0, abs(t)):
                    run.status = "diverged"
                    run.message = f"step size underflow at t = {t:.9g} (x = {list(x)})"
                    break
            if run.status != "completed":
                break
            run.nsteps += 1
            t_new = t + hstep
            landed = t_new >= t_stop * (1 - 1e-15) and hstep == t_stop - t
            if landed:
                t_new = t_stop
            x_new = r[i0:i1]
            dargs = (hstep, *x, *r[i2:])
            x_mid = dense_fn(0.5, *dargs)
            if monitored:
                v_mid = trig(*x_mid, *targs)
                v_end = trig(*x_new, *targs) if v_mid > 0 else v_mid
                if v_mid <= 0 or v_end <= 0:
                    ftheta = tdense(*dargs, *targs)
                    if v_mid <= 0:
                        lo, hi, fhi = 0.0, 0.5, v_mid
                        flo = ftheta(0.0)
                    else:
                        lo, hi, flo, fhi = 0.5, 1.0, v_mid, v_end
                    if flo <= 0:  # only at lo = 0 after a reset on the boundary
                        theta = lo
                    else:
                        theta = _brent(ftheta, lo, hi, flo, fhi)
                    fire_t = t + theta * hstep
                    fire_x = dense_fn(theta, *dargs)
                    if theta > 0.5:
                        dense.append((t + 0.5 * hstep, *x_mid))
                    dense.append((fire_t, *fire_x), force=True)
                else:
                    v_pre = trig(*dense_fn(1.0 - _FD, *dargs), *targs)
                    dip = _dip(
                        lambda th, dargs=dargs, targs=targs: trig(*dense_fn(th, *dargs), *targs),
                        v_start,
                        v_mid,
                        v_end,
                        v_pre,
                        None if rate is None else rate * hstep,
                    )
                    if dip is not None:
                        ftheta = tdense(*dargs, *targs)
                        theta = _brent(ftheta, 0.0, dip[0], v_start, dip[1])
                        fire_t = t + theta * hstep
                        fire_x = dense_fn(theta, *dargs)
                        if theta > 0.5:
                            dense.append((t + 0.5 * hstep, *x_mid))
                        dense.append((fire_t, *fire_x), force=True)
                    else:
                        v_start, rate = v_end, (v_end - v_pre) / hstep
            if fire_t is None:
                dense.append((t + 0.5 * hstep, *x_mid))
                dense.append((t_new, *x_new), force=landed)
                t, x, xdot = t_new, x_new, r[i1:i2]
                for v in x:
                    if not isfinite(v) or abs(v) > divergence_bound:
                        run.status = "diverged"
                        run.message = f"state left |x| < {divergence_bound:g} at t = {t:.9g}"
                        break
                if run.status != "completed":
                    break
                hstep *= min(10.0, max(0.2, 0.9 * err**-0.2)) if err > 0 else 10.0
                if landed and t_sched <= t_final and t >= t_sched:
                    fire_t, fire_x = t, x
                else:
                    continue
            else:
                hstep *= min(10.0, max(0.2, 0.9 * err**-0.2)) if err > 0 else 10.0
        # ---- an event at fire_t
        if fire_t >= t_final * (1.0 - 4e-16):  # a scheduled time one round-off short of the end
            t, x = fire_t, fire_x
            break
        if len(run.ev_t) >= max_events:
            t, x = fire_t, fire_x
            run.budget_spent(fire_t, max_events, label)
            break
        t, x = fire_t, fire_x
        if not all(isfinite(v) for v in x):
            run.status, run.message = "diverged", f"non-finite state at t = {t:.9g}"
            break
        x_np = np.array(x)
        res = run.evaluate(t, x_np, u_np)
        if res is None:
            break
        u_np = res.u
        u = tuple(u_np.tolist())
        mon.reset(t, x_np, u_np)
        targs = (*x, *u)
        xdot = rhs(*x, *u)
        v_start, rate = (trig(*x, *targs) if monitored else None), None
    return t, np.array(x, dtype=float)


def _brent(f: Callable[[float], float], xa: float, xb: float, fa: float, fb: float) -> float:
    """scipy's ``brentq`` (``Zeros/brentq.c``) in Python, with the end values given.

    Same iterates as ``brentq(f, xa, xb, xtol=_XTOL, rtol=_RTOL, maxiter=_MAXITER)``
    for the same function values, without re-evaluating the ends and without the
    per-call overhead of scipy's wrapper.
    """
    xpre, xcur, fpre, fcur = xa, xb, fa, fb
    _abs = abs
    if fpre == 0:
        return xpre
    if fcur == 0:
        return xcur
    xblk = fblk = spre = scur = 0.0
    for _ in range(_MAXITER):
        if fpre != 0 and fcur != 0 and ((fpre < 0) != (fcur < 0)):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if _abs(fblk) < _abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (_XTOL + _RTOL * _abs(xcur)) / 2
        sbis = (xblk - xcur) / 2
        if fcur == 0 or _abs(sbis) < delta:
            return xcur
        if _abs(spre) > delta and _abs(fcur) < _abs(fpre):
            if xpre == xblk:
                stry = -fcur * (xcur - xpre) / (fcur - fpre)  # interpolate
            else:
                dpre = (fpre - fcur) / (xpre - xcur)  # extrapolate
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2 * _abs(stry) < min(_abs(spre), 3 * _abs(sbis) - delta):
                spre, scur = scur, stry  # good short step
            else:
                spre = scur = sbis  # bisect
        else:
            spre = scur = sbis
        xpre, fpre = xcur, fcur
        if _abs(scur) > delta:
            xcur += scur
        else:
            xcur += delta if sbis > 0 else -delta
        fcur = f(xcur)
    return xcur


#: theta offset of the one-sided slope of the trigger function at a step's end
_FD = 1e-3
#: changes below this fraction of the trigger function's size count as flat (round-off)
_FLAT = 1e-10
_INVPHI = (math.sqrt(5.0) - 1.0) / 2.0


def _dip(
    phi: Callable[[float], float],
    v0: float | None,
    v_mid: float,
    v1: float,
    v1m: float,
    s0: float | None,
) -> tuple[float, float] | None:
    """A point of a step where the trigger function is ``<= 0`` although its samples are ``> 0``.

    ``phi(theta)`` is the trigger function on the step's dense output (``theta`` in
    ``[0, 1]``), ``v0``, ``v_mid``, ``v1`` its values at 0, 1/2, 1 (``v_mid, v1 > 0``),
    ``v1m`` its value at ``1 - _FD`` and ``s0`` its change over ``[0, _FD]`` when known
    (carried from the previous step; ``None``: computed here). Between positive samples
    the function can dip below 0 and come back only around an interior local minimum:
    there is one when it falls at the start and rises at the end, or when the midpoint
    is below both ends. Then a golden-section search looks for a value ``<= 0``.
    Returns ``(theta, phi(theta))`` or ``None``.
    """
    if v0 is None or not v0 > 0:
        return None  # a reset on the boundary: the loop's own checks handle theta = 0
    thr = _FLAT * max(abs(v0), abs(v_mid), abs(v1))
    interior = v_mid < min(v0, v1) - thr
    if not interior and v1 - v1m > thr:
        if s0 is None:
            s0 = phi(_FD) - v0
        interior = s0 < -thr
    if not interior:
        return None
    a, b = 0.0, 1.0
    c, d = b - _INVPHI, _INVPHI
    fc, fd = phi(c), phi(d)
    while True:
        if fc <= 0:
            return c, fc
        if fd <= 0:
            return d, fd
        if b - a < 1e-9:
            return None
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - _INVPHI * (b - a)
            fc = phi(c)
        else:
            a, c, fc = c, d, fd
            d = a + _INVPHI * (b - a)
            fd = phi(d)


class _FloatBuffer:
    """:class:`_Buffer` for rows of Python floats, stored flat in an ``array('d')``."""

    def __init__(
        self,
        width: int,
        max_rows: int,
        on_drop: Callable[[np.ndarray], None] | None = None,
    ) -> None:
        self.width = width
        self.data = array("d")
        self.n = 0
        # _Buffer decimates when its capacity (>= 1024 rows) is full and >= max_rows
        self.max_rows = max(int(max_rows), 1024)
        self.stride = 1
        self._skip = 0
        self.on_drop = on_drop
        self._pending = array("d")

    def flush(self) -> None:
        """Send the skipped rows still pending to ``on_drop``."""
        if len(self._pending) and self.on_drop is not None:
            self.on_drop(np.frombuffer(self._pending, dtype=float).reshape(-1, self.width).copy())
        self._pending = array("d")

    def append(self, row: Sequence[float], force: bool = False) -> None:
        if not force:
            self._skip += 1
            if self._skip < self.stride:
                if self.on_drop is not None:
                    self._pending.extend(row)
                    if len(self._pending) >= 4096 * self.width:
                        self.flush()
                return
        self._skip = 0
        if self.n >= self.max_rows:
            rows = np.frombuffer(self.data, dtype=float).reshape(self.n, self.width)
            if self.on_drop is not None:
                self.on_drop(rows[0 : self.n : 2].copy())
            self.data = array("d", rows[1 : self.n : 2].tobytes())
            self.n //= 2
            self.stride *= 2
        self.data.extend(row)
        self.n += 1

    def last_time(self) -> float:
        return self.data[(self.n - 1) * self.width]

    def array(self) -> np.ndarray:
        return np.frombuffer(self.data, dtype=float).reshape(self.n, self.width).copy()


def _initial_step(
    x: np.ndarray, xdot: np.ndarray, t_final: float, rtol: float, atol: float
) -> float:
    scale = atol + rtol * np.abs(x)
    d0 = float(np.sqrt(np.mean((x / scale) ** 2)))
    d1 = float(np.sqrt(np.mean((xdot / scale) ** 2)))
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    return min(h0, t_final)


def hold_error(result: SimulationResult, controller: Controller) -> float:
    """``int |u_held(t) - k(x(t))|^2 dt`` over the run (trapezoid on the dense trajectory).

    ``k`` is evaluated on the recorded states (not counted as solves). A trigger
    that saves solves by holding stale inputs shows a large hold error.

    Each trapezoid segment ``[t_a, t_b]`` is charged to the hold interval that contains
    it (the one holding at its midpoint), at both of its ends: at an event time
    ``t_{i+1}`` the segment ending there uses ``u_i`` (the left limit, where the error
    of the stale input is largest), the segment starting there uses ``u_{i+1}``.
    """
    if result.t.size < 2 or result.event_times.size == 0:
        return 0.0
    T = result.t
    kx = np.full((T.size, result.inputs.shape[1]), np.nan)
    for i, x in enumerate(result.x):
        try:
            kx[i] = controller.solve(x, None).u
        except Exception:  # an infeasible point along the trajectory: skip its segments
            continue
    mid = 0.5 * (T[:-1] + T[1:])
    seg = np.searchsorted(result.event_times, mid, side="right") - 1
    seg = np.clip(seg, 0, result.event_times.size - 1)
    held = result.inputs[seg]
    err_a = np.sum((held - kx[:-1]) ** 2, axis=1)
    err_b = np.sum((held - kx[1:]) ** 2, axis=1)
    area = 0.5 * np.diff(T) * (err_a + err_b)
    return float(np.sum(area[np.isfinite(area)]))

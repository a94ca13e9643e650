"""The event-triggered hybrid simulator.

At each event ``t_i`` the safe controller is evaluated at ``x(t_i)``; its
output ``u_i`` is held while the flow ``x' = f(x) + g(x) u_i`` is integrated
with an adaptive Dormand-Prince 5(4) method with dense output. After every
accepted step the trigger function is checked at the step's midpoint and end;
when it has reached 0 the event time is located by Brent's method on the
dense output (never on a time grid). Scheduled events (periodic,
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.integrate import RK45
from scipy.optimize import brentq

from .barriers import Barrier
from .errors import ConfigError, InfeasibleError, ZenoWarning
from .filter import Controller, FilterResult, NominalController
from .issf import ISSfConstants
from .systems import ControlAffineSystem, as_state
from .triggers import Monitor, Trigger, TriggerContext

__all__ = ["simulate", "SimulationResult", "STATUSES", "hold_error"]

STATUSES = ("completed", "max_events", "diverged", "infeasible", "solver_failed")

# Dormand-Prince 5(4) tableau and its dense-output matrix, as in scipy's RK45.
_C = RK45.C
_A = RK45.A
_B = RK45.B
_E = RK45.E
_P = RK45.P
_NSTAGES = RK45.n_stages


class _Buffer:
    """A growable float array of rows, decimated by 2 when it reaches ``max_rows``."""

    def __init__(self, width: int, max_rows: int) -> None:
        self.data = np.empty((1024, width))
        self.n = 0
        self.max_rows = max(int(max_rows), 16)
        self.stride = 1
        self._skip = 0

    def append(self, row: np.ndarray, force: bool = False) -> None:
        if not force:
            self._skip += 1
            if self._skip < self.stride:
                return
        self._skip = 0
        if self.n == self.data.shape[0]:
            if self.n >= self.max_rows:
                # keep every other row: memory stays bounded however long the run
                self.data[: self.n // 2] = self.data[1 : self.n : 2]
                self.n //= 2
                self.stride *= 2
            else:
                grown = np.empty((min(2 * self.n, self.max_rows), self.data.shape[1]))
                grown[: self.n] = self.data[: self.n]
                self.data = grown
        self.data[self.n] = row
        self.n += 1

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
        """Minimum of the original barrier(s) over the dense trajectory."""
        return float(np.min(self.h)) if self.h.size else math.nan

    @property
    def h_min_each(self) -> list[float]:
        """Minimum of each barrier over the dense trajectory."""
        return [float(v) for v in np.min(self.h, axis=0)] if self.h.size else []

    @property
    def safe(self) -> bool:
        """``h_min >= -1e-9``."""
        return bool(self.h_min >= -1e-9)

    def interevent_stats(self) -> dict[str, float] | None:
        """``{"min", "mean", "max", "median"}`` of the interevent times, ``None`` with < 2 events."""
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
            "qp_status_counts": counts,
            "solve_time_s": float(self.solve_times.sum()),
            "wall_time_s": self.wall_time,
            "nsteps": self.nsteps,
            "nrejected": self.nrejected,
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


def _as_controller(controller: Any, system: ControlAffineSystem) -> Controller:
    if isinstance(controller, Controller):
        return controller
    if callable(controller):
        return NominalController(system, controller)
    raise ConfigError(
        f"controller must be a Controller (e.g. CBFQPFilter) or a callable x -> u, got {type(controller).__name__}"
    )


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

    Returns
    -------
    SimulationResult
    """
    wall0 = time.perf_counter()
    n, m = system.nstates, system.ninputs
    x = as_state(x0, n, "x0").copy()
    if not (isinstance(t_final, (int, float)) and math.isfinite(t_final) and t_final > 0):
        raise ConfigError(f"t_final must be a positive number, got {t_final!r}", key="t_final")
    if isinstance(max_events, bool) or not isinstance(max_events, (int, np.integer)) or max_events < 1:
        raise ConfigError(f"max_events must be a positive integer, got {max_events!r}", key="max_events")
    ctrl = _as_controller(controller, system)
    if barriers is None:
        bars = list(getattr(ctrl, "barriers", []))
    else:
        bars = [barriers] if isinstance(barriers, Barrier) else list(barriers)
    ctx = TriggerContext(system, bars, issf or ISSfConstants())
    if not bars and trigger.kind not in ("periodic",):
        raise ConfigError(f"the {trigger.kind} trigger needs at least one barrier")
    mon: Monitor = trigger.monitor(ctx)
    f, g = system.f, system.g
    t_final = float(t_final)

    ev_t: list[float] = []
    ev_u: list[np.ndarray] = []
    ev_x: list[np.ndarray] = []
    ev_status: list[str] = []
    ev_time: list[float] = []
    ev_slack: list[float] = []
    dense = _Buffer(n + 1, max_points)
    status, message = "completed", ""

    def evaluate(t: float, x: np.ndarray, u_prev: np.ndarray | None) -> FilterResult | None:
        nonlocal status, message
        try:
            res = ctrl.solve(x, u_prev)
        except InfeasibleError as exc:
            status, message = "infeasible", f"at t = {t:.9g}: {exc}"
            return None
        if not res.ok:
            status = "infeasible" if res.status == "infeasible" else "solver_failed"
            message = f"controller returned status {res.status!r} at t = {t:.9g}: {res.message}"
            return None
        u = np.asarray(res.u, dtype=float).reshape(m)
        if not np.all(np.isfinite(u)):
            status, message = "diverged", f"non-finite input {u.tolist()} at t = {t:.9g}"
            return None
        res.u = u
        ev_t.append(t)
        ev_u.append(u)
        ev_x.append(x.copy())
        ev_status.append(res.status)
        ev_time.append(res.solve_time)
        ev_slack.append(res.slack)
        return res

    t = 0.0
    dense.append(np.concatenate([[t], x]), force=True)
    res = evaluate(t, x, None)
    nsteps = nrejected = 0
    if res is not None:
        u = res.u
        mon.reset(t, x, u)
        xdot = f(x) + g(x) @ u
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
                    nrejected += 1
                    hstep *= max(0.2, 0.9 * err ** -0.2) if math.isfinite(err) else 0.2
                    if hstep < hmin_abs * max(1.0, abs(t)):
                        status = "diverged"
                        message = f"step size underflow at t = {t:.9g} (x = {x.tolist()})"
                        break
                if status != "completed":
                    break
                nsteps += 1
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
                                xtol=1e-15,
                                rtol=8.9e-16,
                                maxiter=200,
                            )
                        fire_t = t + theta * hstep
                        fire_x = dense_at(theta)
                        if theta > 0.5:
                            dense.append(np.concatenate([[t + 0.5 * hstep], x_mid]))
                        dense.append(np.concatenate([[fire_t], fire_x]), force=True)
                if fire_t is None:
                    dense.append(np.concatenate([[t + 0.5 * hstep], x_mid]))
                    dense.append(np.concatenate([[t_new], x_new]), force=landed)
                    t, x, xdot = t_new, x_new, xdot_new
                    if not np.all(np.isfinite(x)) or float(np.max(np.abs(x))) > divergence_bound:
                        status, message = "diverged", f"state left |x| < {divergence_bound:g} at t = {t:.9g}"
                        break
                    # next step size from the error estimate
                    hstep *= min(10.0, max(0.2, 0.9 * err ** -0.2)) if err > 0 else 10.0
                    if landed and t_sched <= t_final and t >= t_sched:
                        fire_t, fire_x = t, x
                    else:
                        continue
                else:
                    hstep *= min(10.0, max(0.2, 0.9 * err ** -0.2)) if err > 0 else 10.0
            # ---- an event at fire_t
            if fire_t >= t_final:
                t, x = fire_t, fire_x
                break
            if len(ev_t) >= max_events:
                t, x = fire_t, fire_x
                status = "max_events"
                d = np.diff(ev_t)
                dmin = float(d.min()) if d.size else math.nan
                message = (
                    f"event budget max_events = {max_events} spent at t = {fire_t:.9g}; "
                    f"smallest interevent time {dmin:.3g} s"
                )
                warnings.warn(f"{trigger.label}: {message}", ZenoWarning, stacklevel=2)
                break
            t, x = fire_t, np.array(fire_x, dtype=float)
            if not np.all(np.isfinite(x)):
                status, message = "diverged", f"non-finite state at t = {t:.9g}"
                break
            res = evaluate(t, x, u)
            if res is None:
                break
            u = res.u
            mon.reset(t, x, u)
            xdot = f(x) + g(x) @ u
    if dense.data[dense.n - 1, 0] != t and np.all(np.isfinite(x)):
        dense.append(np.concatenate([[t], x]), force=True)
    traj = dense.array()
    T, X = traj[:, 0], traj[:, 1:]
    finite = np.all(np.isfinite(X), axis=1)
    H = (
        np.column_stack([b.values(X[finite]) - b.offset for b in bars])
        if bars
        else np.zeros((int(finite.sum()), 0))
    )
    return SimulationResult(
        status=status,
        message=message or f"reached t_final = {t_final:g}",
        label=label or trigger.label,
        trigger=trigger.params(),
        event_times=np.asarray(ev_t, dtype=float),
        inputs=np.asarray(ev_u, dtype=float).reshape(-1, m),
        event_states=np.asarray(ev_x, dtype=float).reshape(-1, n),
        qp_status=ev_status,
        solve_times=np.asarray(ev_time, dtype=float),
        t=T[finite],
        x=X[finite],
        h=H,
        t_end=float(t),
        miet_bound=mon.miet_bound,
        wall_time=time.perf_counter() - wall0,
        barrier_names=[b.name for b in bars],
        state_names=list(system.state_names),
        nsteps=nsteps,
        nrejected=nrejected,
        slacks=np.asarray(ev_slack, dtype=float),
    )


def _initial_step(x: np.ndarray, xdot: np.ndarray, t_final: float, rtol: float, atol: float) -> float:
    scale = atol + rtol * np.abs(x)
    d0 = float(np.sqrt(np.mean((x / scale) ** 2)))
    d1 = float(np.sqrt(np.mean((xdot / scale) ** 2)))
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    return min(h0, t_final)


def hold_error(result: SimulationResult, controller: Controller) -> float:
    """``int |u_held(t) - k(x(t))|^2 dt`` over the run (trapezoid on the dense trajectory).

    ``k`` is evaluated on the recorded states (not counted as solves). A trigger
    that saves solves by holding stale inputs shows a large hold error.
    """
    if result.t.size < 2 or result.event_times.size == 0:
        return 0.0
    idx = np.searchsorted(result.event_times, result.t, side="right") - 1
    idx = np.clip(idx, 0, result.event_times.size - 1)
    err = np.empty(result.t.size)
    for i, (x, j) in enumerate(zip(result.x, idx)):
        try:
            k = controller.solve(x, None).u
        except Exception:  # an infeasible point along the trajectory: skip its contribution
            err[i] = 0.0
            continue
        d = result.inputs[j] - k
        err[i] = float(d @ d)
    # an event point belongs to the new interval; trapezoid is fine at this resolution
    return float(np.trapezoid(err, result.t) if hasattr(np, "trapezoid") else np.trapz(err, result.t))

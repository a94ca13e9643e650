"""What one event-triggered run recorded, and the verdicts drawn from it.

Verdicts (``safe``, ``guarantee_met``) are three-valued, and name what happened:

- ``True`` only for a run that covered its horizon (status ``completed``) with the
  continuous-time minimum of every original barrier ``>= -SAFE_TOL`` (for
  ``guarantee_met``: ``>= -b - SAFE_TOL`` on the set the trigger guarantees);
- ``False`` as soon as a violation was reached, however the run ended;
- ``None`` ("unknown") for a run that ended early before any violation (infeasible,
  max_events, diverged, non_finite, stalled, solver failure, step budget): nothing is
  known about the rest of the horizon. ``verdict_reason`` says why.

The barrier minima come from the simulator's continuous monitoring (see
:mod:`safefilter.simulate.monitor`), not from the stored trajectory points.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SimulationResult", "STATUSES", "SAFE_TOL", "hold_error"]

STATUSES = (
    "completed",
    "max_events",
    "max_steps",
    "diverged",
    "non_finite",
    "stalled",
    "infeasible",
    "solver_failed",
)

#: ``h >= -SAFE_TOL`` counts as inside the safe set (round-off of the integrator)
SAFE_TOL = 1e-9

_SAFE_KINDS = ("naive", "strong", "direct", "self", "region")


class _Trajectory:
    """Stored trajectory rows ``(t, x_1..x_n)`` in a flat ``array('d')``.

    Rows beyond ``max_rows`` are decimated by 2 (every other row kept, and later rows
    are kept one in ``stride``), so memory stays bounded however long the run; rows
    appended with ``force=True`` (events, the end) are always kept when appended.
    The verdicts never depend on these rows: they come from the monitor.
    """

    def __init__(self, width: int, max_rows: int) -> None:
        self.width = width
        self.data = array("d")
        self.n = 0
        self.max_rows = max(int(max_rows), 1024)
        self.stride = 1
        self._skip = 0

    def append(self, row: Sequence[float], force: bool = False) -> None:
        if not force:
            self._skip += 1
            if self._skip < self.stride:
                return
        self._skip = 0
        if self.n >= self.max_rows:
            rows = np.frombuffer(self.data, dtype=float).reshape(self.n, self.width)
            self.data = array("d", rows[1 : self.n : 2].tobytes())
            self.n //= 2
            self.stride *= 2
        self.data.extend(row)
        self.n += 1

    def extend(self, rows: np.ndarray) -> None:
        """Append rows ``(t, x.., force)`` (an array of shape (k, width + 1)), as ``append``."""
        k = rows.shape[0]
        if self.stride == 1 and self.n + k <= self.max_rows:
            # (nothing is skipped at stride 1, and nothing is decimated below max_rows)
            self.data.frombytes(np.ascontiguousarray(rows[:, : self.width]).tobytes())
            self.n += k
            self._skip = 0
            return
        w = self.width
        for r in rows.tolist():
            self.append(r[:w], r[w] != 0.0)

    def last_time(self) -> float:
        return self.data[(self.n - 1) * self.width]

    def array(self) -> np.ndarray:
        return np.frombuffer(self.data, dtype=float).reshape(self.n, self.width).copy()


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
        Stored trajectory times (step midpoints and ends, events; decimated on long runs).
    x : ndarray, shape (N, n)
        Stored trajectory states.
    h : ndarray, shape (N, nbarriers)
        Watched barriers at the stored points (for plots; verdicts use the monitor's minima).
    t_end : float
        Time the run stopped.
    miet_bound : float or None
        Guaranteed minimum interevent time of the trigger, when it has one (valid where
        ``assumptions["held"]``).
    wall_time : float
        Seconds of wall-clock time of the run.
    path : str
        ``"fast"`` (generated float kernels) or ``"plain"`` (numpy), see ``simulate``.
    barrier_names : list of str
        Names of the watched barriers: every original barrier, and for a high-order
        barrier the members of its chain (``psi_0 = h`` first) and the composite.
    original : list of bool
        Which watched barriers are original safety constraints (the set ``safe`` is about).
    monitor_min : ndarray, shape (nbarriers,)
        Continuous-time minimum of each watched barrier over the run (refined by bounded
        scalar minimisation); ``monitor_min_t`` / ``monitor_min_x`` where it was reached.
    t_unsafe : float or None
        First time an original barrier was negative (root-found), ``None`` if never.
    time_unsafe : float
        Total time spent with some original barrier negative.
    assumptions : dict
        The audit of the theorem's hypotheses along the run (see
        :mod:`safefilter.simulate.audit`): ``held``, ``observed``, ``first_violation``.
    monitoring : dict
        How the functions were watched between step points (method, resolution, samples).
    sampled_data : dict or None
        For a sampled-data trigger (``sample_period``): the period, the bound used, and
        whether every event state admitted it (``admissible``; see :mod:`safefilter.sampled`).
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
    original: list[bool] = field(default_factory=list)
    monitor_min: np.ndarray | None = None
    monitor_min_t: np.ndarray | None = None
    monitor_min_x: np.ndarray | None = None
    t_unsafe: float | None = None
    time_unsafe: float = 0.0
    assumptions: dict[str, Any] = field(default_factory=dict)
    monitoring: dict[str, Any] = field(default_factory=dict)
    sampled_data: dict[str, Any] | None = None

    # ------------------------------------------------------------------ basic facts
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

    # ------------------------------------------------------------------ minima
    def _originals(self) -> list[int]:
        if self.original and len(self.original) == len(self.barrier_names):
            return [j for j, o in enumerate(self.original) if o]
        return list(range(len(self.barrier_names)))

    @property
    def h_min_each(self) -> list[float]:
        """Continuous-time minimum of each watched barrier (``barrier_names`` order)."""
        if self.monitor_min is not None and len(self.monitor_min):
            return [float(v) for v in self.monitor_min]
        return [float(v) for v in np.min(self.h, axis=0)] if self.h.size else []

    @property
    def h_min(self) -> float:
        """Minimum over the run of the original barrier(s) (``nan`` without barriers)."""
        each = self.h_min_each
        idx = [j for j in self._originals() if j < len(each)]
        return float(min(each[j] for j in idx)) if idx else math.nan

    @property
    def h_min_barrier(self) -> str | None:
        """Name of the original barrier that reached :attr:`h_min`."""
        each = self.h_min_each
        idx = [j for j in self._originals() if j < len(each)]
        if not idx:
            return None
        return self.barrier_names[min(idx, key=lambda j: each[j])]

    @property
    def h_min_t(self) -> float | None:
        """Time at which :attr:`h_min` was reached."""
        j = self._argmin()
        return None if j is None or self.monitor_min_t is None else float(self.monitor_min_t[j])

    @property
    def h_min_x(self) -> list[float] | None:
        """State at which :attr:`h_min` was reached."""
        j = self._argmin()
        if j is None or self.monitor_min_x is None:
            return None
        return [float(v) for v in self.monitor_min_x[j]]

    def _argmin(self) -> int | None:
        each = self.h_min_each
        idx = [j for j in self._originals() if j < len(each)]
        return min(idx, key=lambda j: each[j]) if idx else None

    # ------------------------------------------------------------------ verdicts
    @property
    def safe(self) -> bool | None:
        """``True``: horizon covered with ``h >= 0``; ``False``: ``h < 0`` reached; ``None``: unknown."""
        return self._verdict(0.0)

    @property
    def guaranteed_shift(self) -> float | None:
        """``b`` of the set ``{h >= -b}`` the trigger law guarantees (``None``: no guarantee).

        0 for the naive, strong, direct, self-triggered and region laws (``C`` itself), ``b``
        for the superset trigger (Corollary 1 guarantees only ``C_b = {h >= -b}``), the
        smallest over the members of an ``any_of`` (each member's condition holds).
        """
        return _guaranteed_shift(self.trigger)

    @property
    def guarantee_met(self) -> bool | None:
        """The verdict of :attr:`safe` on the guaranteed set ``{h >= -b}``; ``None`` without one."""
        b = self.guaranteed_shift
        if b is None:
            return None
        return self._verdict(b)

    def _verdict(self, b: float) -> bool | None:
        h = self.h_min
        if math.isnan(h):
            return None if self.status != "completed" else True
        if h < -b - SAFE_TOL:
            return False
        return True if self.status == "completed" else None

    @property
    def verdict_reason(self) -> str:
        """Why :attr:`safe` is what it is, in one line."""
        v = self.safe
        if v is False:
            return (
                f"h < 0 reached: {self.h_min_barrier} = {self.h_min:.6g} at t = {self.h_min_t:.9g}"
                f" (first below 0 at t = {self.t_unsafe:.9g})"
                if self.t_unsafe is not None and self.h_min_t is not None
                else f"h_min = {self.h_min:.6g}"
            )
        if v is None:
            return f"unknown: the run ended early ({self.status}) at t = {self.t_end:.9g}"
        return "covered the horizon with h >= 0 (continuous-time minimum)"

    @property
    def guaranteed(self) -> bool:
        """The trigger has a guarantee *and* its hypotheses held along the run.

        For a sampled-data trigger also: every event state admitted the sample period.
        """
        if self.sampled_data is not None and not self.sampled_data.get("admissible"):
            return False
        return self.guaranteed_shift is not None and self.assumptions.get("held") is True

    # ------------------------------------------------------------------ records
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
        safe = self.safe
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
            "miet_guaranteed": bool(self.miet_bound is not None and self.guaranteed),
            "miet_respected": None
            if self.miet_bound is None or stats is None
            else bool(stats["min"] >= self.miet_bound * (1 - 1e-9)),
            "h_min": self.h_min,
            "h_min_each": self.h_min_each,
            "h_min_barrier": self.h_min_barrier,
            "h_min_t": self.h_min_t,
            "h_min_x": self.h_min_x,
            "t_unsafe": self.t_unsafe,
            "time_unsafe": self.time_unsafe,
            "barriers": self.barrier_names,
            "barrier_original": [
                bool(self.original[j]) if j < len(self.original) else True
                for j in range(len(self.barrier_names))
            ],
            "safe": safe,
            "verdict": _verdict_word(safe),
            "verdict_reason": self.verdict_reason,
            "guaranteed_set": _guaranteed_set(self.guaranteed_shift),
            "guarantee_met": self.guarantee_met,
            "guaranteed": self.guaranteed,
            "assumptions": self.assumptions,
            "monitoring": self.monitoring,
            "sampled_data": self.sampled_data,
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

    def plot(self, ax=None, path=None, **kwargs):
        """Interevent times per event (log scale) with the MIET bound; returns the axes.

        ``path``, when given, saves the figure there.
        """
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots()
        d = self.interevent_times
        ax.semilogy(np.arange(1, d.size + 1), d, ".", ms=2, label=self.label, **kwargs)
        if self.miet_bound is not None:
            lab = "MIET bound" if self.guaranteed else "MIET bound (assumptions not met)"
            ax.axhline(self.miet_bound, ls="--", color="k", lw=1, label=lab)
        ax.set_xlabel("event")
        ax.set_ylabel("interevent time [s]")
        ax.legend()
        if path is not None:
            ax.figure.savefig(path)
        return ax


def _verdict_word(v: bool | None) -> str:
    return "safe" if v is True else ("unsafe" if v is False else "unknown")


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


def hold_error(result: SimulationResult, controller: Any) -> float:
    """``int |u_held(t) - k(x(t))|^2 dt`` over the run (Gauss-Legendre on the stored trajectory).

    ``k`` is evaluated along the run (not counted as solves). A trigger that saves
    solves by holding stale inputs shows a large hold error.

    Each segment ``[t_a, t_b]`` between stored points is charged to the hold interval
    that contains it (the one holding at its midpoint), with that interval's input
    ``u_i`` (so at an event time ``t_{i+1}`` the segment ending there uses ``u_i``, the
    segment starting there ``u_{i+1}``). The integral over a segment is the two-point
    Gauss-Legendre rule (exact for cubics), at states interpolated by the cubic Hermite
    polynomial through the stored ends and the held flow ``f(x) + g(x) u_i`` there: the
    stored points are the integrator's steps, which grow long under a held input, so
    the trapezoid rule on them overstates the error of a short hold (the integrand
    grows like ``(t - t_i)^2``; on the paper's naive run by 10%). Without the plant
    (a controller with no ``system``) it falls back to the trapezoid rule.
    """
    if result.t.size < 2 or result.event_times.size == 0:
        return 0.0
    T = result.t
    X = np.asarray(result.x, dtype=float)
    mid = 0.5 * (T[:-1] + T[1:])
    seg = np.searchsorted(result.event_times, mid, side="right") - 1
    seg = np.clip(seg, 0, result.event_times.size - 1)
    held = result.inputs[seg]
    system = getattr(controller, "system", None)

    def k_at(points: np.ndarray) -> np.ndarray:
        out = np.full((points.shape[0], result.inputs.shape[1]), np.nan)
        for i, x in enumerate(points):
            try:
                res = controller.solve(x, None)
            except Exception:  # an infeasible point along the trajectory: skip its segments
                continue
            if getattr(res, "ok", True):
                out[i] = res.u
        return out

    h = np.diff(T)
    if system is not None:
        from ..vectorised import flow_batch

        try:
            with np.errstate(all="ignore"):
                xd_a = flow_batch(system, X[:-1], held)
                xd_b = flow_batch(system, X[1:], held)
        except Exception:  # noqa: BLE001 - a flow the batch cannot evaluate: the trapezoid
            system = None
    if system is None:
        kx = k_at(X)
        err_a = np.sum((held - kx[:-1]) ** 2, axis=1)
        err_b = np.sum((held - kx[1:]) ** 2, axis=1)
        area = 0.5 * h * (err_a + err_b)
        return float(np.sum(area[np.isfinite(area)]))
    total = np.zeros(h.size)
    for s in (0.5 - 0.5 / math.sqrt(3.0), 0.5 + 0.5 / math.sqrt(3.0)):
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        with np.errstate(all="ignore"):
            nodes = (
                h00 * X[:-1] + (h10 * h)[:, None] * xd_a + h01 * X[1:] + (h11 * h)[:, None] * xd_b
            )
        total += np.sum((held - k_at(nodes)) ** 2, axis=1)
    area = 0.5 * h * total
    return float(np.sum(area[np.isfinite(area)]))

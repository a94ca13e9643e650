"""The one event loop of the event-triggered hybrid simulator.

At each event ``t_i`` the safe controller is evaluated at ``x(t_i)``; its output
``u_i`` is held while the flow ``x' = f(x) + g(x) u_i`` is integrated with an
adaptive Dormand-Prince 5(4) method with dense output (:mod:`.stepper`). Every
accepted step is *monitored* on its interpolant (:mod:`.monitor`): each barrier and
each trigger term on its own, the earliest crossing of a trigger term being the next
event (root-found on the dense output, never on a time grid), each barrier's
continuous minimum refined, its sign changes root-found. Scheduled events
(periodic, self-triggered, ``max_interval``) are landed on exactly by shortening the
step. The hypotheses of the trigger's guarantee are audited on the run's record
(:mod:`.audit`).

The loop is written once; the *kernel* decides how states are represented and how
the flow, the step and the watched functions are computed: generated float code for
expression systems (``path = "fast"``), numpy on any callables (``"plain"``).

Runs end with a named status (as ``scipy.integrate.solve_ivp`` results do):

- ``completed``: ``t_final`` reached;
- ``max_events``: the event budget ran out (the naive trigger's pile-up);
- ``max_steps``: the step budget ran out (a stiff system, a tiny ``max_step``);
- ``diverged``: the state left ``|x| < divergence_bound``, or the step size underflowed;
- ``non_finite``: a user function (``f``, ``g``, a barrier, the controller, a trigger
  term) returned NaN or infinity;
- ``stalled``: the trigger fired again at once after each of three resets at the
  same time (its function is ``<= 0`` at the event state: holding is never allowed);
- ``infeasible``: the QP had no solution under the ``raise`` policy;
- ``solver_failed``: the QP backend failed and no fallback produced an input.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from itertools import chain, islice
from typing import Any

import numpy as np

from ..barriers import Barrier
from ..codegen import _FAST_ERRORS, FAST_MAX_STATES, _kernels
from ..errors import CompiledFallbackWarning, ConfigError, InfeasibleError, ZenoWarning
from ..filter import CBFQPFilter, Controller, FilterResult, NominalController
from ..issf import ISSfConstants
from ..systems import ControlAffineSystem, as_state
from ..triggers import Monitor, Trigger, TriggerContext
from .audit import Audit
from .compiled import CompiledKernel, compiled_kernel
from .monitor import KAPPA, StepScan, brent, fminbound, scan_step
from .result import SimulationResult, _Trajectory
from .stepper import FastKernel, PlainKernel, initial_step

__all__ = ["simulate", "watched_barriers", "FAST_MAX_STATES"]

#: samples per step at most (a step's arc over the resolution, clipped)
MAX_SAMPLES = 2048
#: a step moves at most MAX_SAMPLES max(ell, ARC_REL |x|) (see _loop)
ARC_REL = 1e-5
#: theta offset of the one-sided slope samples at a step's ends
DELTA = 1e-3
#: the step-boundary test refines on this step's interpolant extended back to the last step's
#: slope sample when that is at most BACK_MAX of the step before the start (the extrapolation
#: stays short); farther back, the part before the start is refined on the last step's own
BACK_MAX = 0.1
#: consecutive zero-length intervals that end a run as ``stalled``
STALL_COUNT = 3


class _Rerun(Exception):
    """The compiled segment met a non-finite value: the run is redone on the Python path."""


def _as_controller(controller: Any, system: ControlAffineSystem) -> Controller:
    if isinstance(controller, Controller):
        return controller
    if callable(controller):
        return NominalController(system, controller)
    raise ConfigError(
        "controller must be a Controller (e.g. CBFQPFilter) or a callable x -> u, "
        f"got {type(controller).__name__}",
        key="controller",
    )


def unchecked_solve(ctrl: Controller) -> Callable[[np.ndarray, np.ndarray | None], FilterResult]:
    """``ctrl.solve``, without its argument validation where that is the library's own.

    The states the simulator passes are float64 ``(n,)`` arrays and the held inputs
    float64 ``(m,)`` arrays, so the library's controllers (whose ``solve`` validates,
    then calls ``_solve``) are called at ``_solve``. A class that overrides ``solve``
    is called there, as written, and so is a ``solve`` set on the instance.
    """
    own = "solve" in getattr(ctrl, "__dict__", {})
    if not own and type(ctrl).solve in (NominalController.solve, CBFQPFilter.solve):
        return ctrl._solve
    return ctrl.solve


def watched_barriers(bars: Sequence[Barrier]) -> tuple[list[Barrier], list[bool]]:
    """The barriers the monitor watches, and which of them are original constraints.

    A high-order barrier (one with a non-empty ``chain``: ``psi_0 = h``, ...,
    ``psi_{r-2}``) contributes its chain and then the composite ``psi_{r-1}``; the
    original is ``psi_0``. An ordinary barrier is its own original.
    """
    out: list[Barrier] = []
    orig: list[bool] = []
    for b in bars:
        chain = tuple(getattr(b, "chain", ()) or ())
        if chain:
            out += list(chain)
            orig += [True] + [False] * (len(chain) - 1)
            out.append(b)
            orig.append(False)
        else:
            out.append(b)
            orig.append(True)
    return out, orig


def _check_positive(name: str, value: Any, *, integer: bool = False, allow_inf: bool = False):
    ok = not isinstance(value, bool) and isinstance(
        value, (int, np.integer) if integer else (int, float, np.integer, np.floating)
    )
    if ok:
        v = float(value)
        ok = v > 0 and (math.isfinite(v) or (allow_inf and v == math.inf))
    if not ok:
        kind = "a positive integer" if integer else "a positive number"
        raise ConfigError(f"{name} must be {kind}, got {value!r}", key=name)
    return int(value) if integer else float(value)


class _Run:
    """The records of one run: events, stored trajectory, barrier statistics."""

    def __init__(
        self,
        ctrl: Controller,
        n: int,
        m: int,
        names: list[str],
        original: list[bool],
        max_points: int,
        label: str,
    ):
        nb = len(names)
        self.names = names
        self.original = original
        self.ctrl = ctrl
        self.solve = unchecked_solve(ctrl)
        self.n, self.m = n, m
        self.label = label
        self.ev_t: list[float] = []
        # inputs (m,) and states (n,) of the events recorded one by one since the last
        # block; blocks (k, m) / (k, n) of events recorded together (the compiled
        # segment's), in order with them: ``event_arrays`` joins both
        self.ev_u: list[np.ndarray] = []
        self.ev_x: list[np.ndarray] = []
        self._blocks_u: list[np.ndarray] = []
        self._blocks_x: list[np.ndarray] = []
        self.ev_status: list[str] = []
        self.ev_time: list[float] = []
        self.ev_slack: list[float] = []
        self.traj = _Trajectory(n + 1, max_points)
        self.copy_x = True  # False when the states given to evaluate are fresh arrays
        self.status, self.message = "completed", ""
        self.nsteps = self.nrejected = 0
        self.samples = self.refinements = 0
        # barrier statistics over the continuous trajectory
        self.min_v = [math.inf] * nb
        self.min_t = [math.nan] * nb
        self.min_x: list[Any] = [None] * nb  # a state, or (kernel, theta, h, x, Q) of a step
        self.t_unsafe: float | None = None
        self.time_unsafe = 0.0

    def end(self, status: str, message: str) -> None:
        self.status, self.message = status, message

    def evaluate(self, t: float, x: np.ndarray, u_prev: np.ndarray | None):
        """Solve the controller at ``x`` and record the event; ``None`` ends the run."""
        try:
            res = self.solve(x, u_prev)
        except InfeasibleError as exc:
            self.end("infeasible", f"at t = {t:.9g}: {exc}")
            return None
        if not res.ok:
            st = res.status
            status = st if st in ("infeasible", "non_finite") else "solver_failed"
            self.end(status, f"controller returned status {st!r} at t = {t:.9g}: {res.message}")
            return None
        u = res.u
        if type(u) is not np.ndarray or u.dtype != np.float64 or u.shape != (self.m,):
            u = np.asarray(u, dtype=float).reshape(self.m)
        if not all(map(math.isfinite, u.tolist())):
            self.end("non_finite", f"the controller returned {u.tolist()} at t = {t:.9g}")
            return None
        res.u = u
        self.record(t, x.copy() if self.copy_x else x, u, res.status, res.solve_time, res.slack)
        return res

    def record(
        self, t: float, x: np.ndarray, u: np.ndarray, status: str, solve_time: float, slack: float
    ) -> None:
        """Record an event: its time, state ``(n,)``, input ``(m,)`` and the solve's data."""
        self.ev_t.append(t)
        self.ev_u.append(u)
        self.ev_x.append(x)
        self.ev_status.append(status)
        self.ev_time.append(solve_time)
        self.ev_slack.append(slack)

    def record_block(self, T: np.ndarray, X: np.ndarray, U: np.ndarray, status: str) -> None:
        """Record ``k`` events at once: times ``T (k,)``, states ``X (k, n)``, inputs
        ``U (k, m)`` (arrays the run keeps), each with ``status``, no solve time or slack."""
        k = T.shape[0]
        self._flush_events()
        self._blocks_x.append(X)
        self._blocks_u.append(U)
        self.ev_t += T.tolist()
        self.ev_status += [status] * k
        self.ev_time += [0.0] * k
        self.ev_slack += [0.0] * k

    def _flush_events(self) -> None:
        if self.ev_x:
            self._blocks_x.append(np.asarray(self.ev_x, dtype=float).reshape(-1, self.n))
            self._blocks_u.append(np.asarray(self.ev_u, dtype=float).reshape(-1, self.m))
            self.ev_x, self.ev_u = [], []

    def event_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The states ``(E, n)`` and inputs ``(E, m)`` of every recorded event, in order."""
        self._flush_events()
        bx, bu = self._blocks_x, self._blocks_u
        if len(bx) == 1:
            return bx[0], bu[0]
        if not bx:
            return np.zeros((0, self.n)), np.zeros((0, self.m))
        return np.concatenate(bx), np.concatenate(bu)

    def budget_spent(self, fire_t: float, max_events: int) -> None:
        d = np.diff(self.ev_t)
        dmin = float(d.min()) if d.size else math.nan
        self.end(
            "max_events",
            f"event budget max_events = {max_events} spent at t = {fire_t:.9g}; "
            f"smallest interevent time {dmin:.3g} s",
        )
        warnings.warn(f"{self.label}: {self.message}", ZenoWarning, stacklevel=4)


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
    max_steps: int = 2_000_000,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_step: float = math.inf,
    max_points: int = 400_000,
    divergence_bound: float = 1e12,
    monitor_resolution: float = 1e-2,
    region: Callable[[np.ndarray], np.ndarray] | None = None,
    region_name: str | None = None,
    label: str | None = None,
    fast: bool | None = None,
    compiled: bool = False,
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
        Barriers watched by the trigger and monitored for safety; defaults to the
        controller's barriers.
    issf : ISSfConstants, optional
        Constants of the ISSf-BF inequality (needed by every trigger but periodic).
    max_events : int
        Event budget including the solve at ``t = 0``; status ``max_events`` when spent.
    max_steps : int
        Budget of accepted and rejected integration steps; status ``max_steps`` when
        spent (a stiff system, a tiny ``max_step``), so no run goes on without end.
    rtol, atol : float
        Integrator tolerances (``0 < rtol < 1``, ``atol > 0``).
    max_step : float
        Largest integration step (the monitoring does not need one).
    max_points : int
        Cap on stored trajectory points (decimated beyond; the event record is never
        decimated, and verdicts never depend on the stored points).
    divergence_bound : float
        ``|x|`` above which the run ends as ``diverged``.
    monitor_resolution : float
        Spacing of the monitor's samples along a step, relative to the state's scale
        ``max(1, |x0|_inf)`` (see :mod:`safefilter.simulate.monitor`).
    region : callable, optional
        ``X (N, n) -> bool (N,)``, the region the ISSf constants hold on; the audit
        records where the state left it.
    region_name : str, optional
        Its description in messages.
    label : str, optional
        Name of the run (default: the trigger's label).
    fast : bool, optional
        The kernel. ``None`` (default): generated float code when it applies, else
        numpy; ``True``: generated code or :class:`ConfigError`; ``False``: numpy.
        Generated code applies when ``f``, ``g`` and every barrier are expressions
        (experiment files), ``n <= 12``, and the trigger's terms come from expression
        barriers (every built-in trigger). Both kernels take the same steps and find
        the same events (to ~1e-12). A math error inside the generated code (domain
        error, overflow) reruns the run on the numpy kernel.
    compiled : bool
        Run the between-events segment compiled with numba (the extra ``fast``;
        :mod:`safefilter.simulate.compiled`): the same events as the generated-code
        kernel, many times faster; the compile is cached on disk, once per closed loop.
        Where numba or an expression form is missing, a
        :class:`~safefilter.errors.CompiledFallbackWarning` says why and the run takes
        the Python path.

    Returns
    -------
    SimulationResult
        ``path`` says which kernel ran (``"compiled"``, ``"fast"`` or ``"plain"``).
    """
    wall0 = time.perf_counter()
    if not isinstance(system, ControlAffineSystem):
        raise ConfigError(
            f"system must be a ControlAffineSystem, got {type(system).__name__}", key="system"
        )
    if not isinstance(trigger, Trigger):
        raise ConfigError(
            f"trigger must be a Trigger (e.g. Strong(0.5)), got {type(trigger).__name__}",
            key="trigger",
        )
    n, m = system.nstates, system.ninputs
    x = as_state(x0, n, "x0").copy()
    t_final = _check_positive("t_final", t_final)
    max_events = _check_positive("max_events", max_events, integer=True)
    max_steps = _check_positive("max_steps", max_steps, integer=True)
    rtol = _check_positive("rtol", rtol)
    if not rtol < 1:
        raise ConfigError(f"rtol must be below 1, got {rtol!r}", key="rtol")
    atol = _check_positive("atol", atol)
    max_step = _check_positive("max_step", max_step, allow_inf=True)
    if t_final / max_step > max_steps:
        raise ConfigError(
            f"max_step = {max_step!r} needs at least {t_final / max_step:.3g} steps, "
            f"more than max_steps = {max_steps}",
            key="max_step",
        )
    max_points = _check_positive("max_points", max_points, integer=True)
    divergence_bound = _check_positive("divergence_bound", divergence_bound, allow_inf=True)
    monitor_resolution = _check_positive("monitor_resolution", monitor_resolution)
    if not isinstance(compiled, (bool, np.bool_)):
        raise ConfigError(f"compiled must be True or False, got {compiled!r}", key="compiled")
    ctrl = _as_controller(controller, system)
    if barriers is None:
        bars = list(getattr(ctrl, "barriers", []))
    else:
        bars = [barriers] if isinstance(barriers, Barrier) else list(barriers)
        for i, b in enumerate(bars):
            if not isinstance(b, Barrier):
                raise ConfigError(
                    f"barriers[{i}] must be a Barrier, got {type(b).__name__}", key="barriers"
                )
    if issf is not None and not isinstance(issf, ISSfConstants):
        raise ConfigError(f"issf must be ISSfConstants, got {type(issf).__name__}", key="issf")
    ctx = TriggerContext(system, bars, issf or ISSfConstants())
    if not bars and trigger.kind not in ("periodic",):
        raise ConfigError(f"the {trigger.kind} trigger needs at least one barrier")
    # the controller the trigger needs in the loop (region: a tightened copy), then seen
    # by the monitors that evaluate it (drift)
    ctrl = ctx.controller = trigger.wrap_controller(ctrl, ctx)
    mon: Monitor = trigger.monitor(ctx)
    watched, original = watched_barriers(bars)
    label = label or trigger.label
    ell = monitor_resolution * max(1.0, float(np.max(np.abs(x))))
    opts = (t_final, rtol, atol, max_step, divergence_bound, max_events, max_steps, ell)

    gen = None if fast is False else _kernels(system, mon, watched)
    if fast is True and gen is None:
        raise ConfigError(
            "fast=True needs a system with expression f and g (n <= 12), expression "
            "barriers and a trigger whose terms come from them; use fast=None to fall back"
        )
    reset = getattr(ctrl, "reset", None)

    def attempt(kern, mon: Monitor):
        if callable(reset):
            reset()
        run = _Run(ctrl, n, m, [b.name for b in watched], original, max_points, label)
        _start_stats(run, watched, x)
        audit = Audit(mon, system, region, region_name)
        if kern.path == "compiled":
            kern.attach(run, opts, _duplicate_terms(mon) if mon.monitored else None, mon)
        t, x_end = _loop(run, kern, mon, audit, x, *opts)
        if kern.path == "compiled":
            kern.detach(run)
        return run, audit, t, x_end, kern.path

    done = None
    if compiled:
        if fast is False:
            ck, why = None, "fast=False asks for the numpy kernel"
        else:
            ck, why = compiled_kernel(gen, ctrl, mon)
        if ck is None:
            warnings.warn(
                f"{label}: compiled=True, but the run takes the Python path: {why}",
                CompiledFallbackWarning,
                stacklevel=2,
            )
        else:
            try:
                done = attempt(ck, mon)
            except (*_FAST_ERRORS, _Rerun):
                done = None  # a math error or a non-finite value: the Python path decides
                mon = trigger.monitor(ctx)
    if done is None and gen is not None:
        try:
            done = attempt(FastKernel(gen, n, ctrl), mon)
        except _FAST_ERRORS:
            done = None  # a math error in the generated code: redo the run with numpy
    if done is None:
        mon = trigger.monitor(ctx)
        done = attempt(PlainKernel(system, mon, watched), mon)
    run, audit, t, x_end, path = done
    result = _result(
        run,
        trigger,
        mon,
        audit,
        watched,
        original,
        system,
        t,
        x_end,
        t_final,
        label,
        path,
        wall0,
        ell,
    )
    stats = mon.stats()
    if stats:
        result.monitoring["trigger"] = stats
    return result


def _result(
    run, trigger, mon, audit, watched, original, system, t, x_end, t_final, label, path, wall0, ell
) -> SimulationResult:
    traj = run.traj
    if traj.n and traj.last_time() != t and np.all(np.isfinite(x_end)):
        traj.append([t, *np.asarray(x_end, dtype=float).tolist()], force=True)
    A = traj.array()
    T, X = A[:, 0], A[:, 1:]
    finite = np.all(np.isfinite(X), axis=1)
    T, X = T[finite], X[finite]
    with np.errstate(all="ignore"):
        H = (
            np.column_stack([b.values(X) - b.offset for b in watched])
            if watched and X.shape[0]
            else np.zeros((X.shape[0], len(watched)))
        )
    n = run.n
    ev_t = np.asarray(run.ev_t, dtype=float)
    ev_x, ev_u = run.event_arrays()
    with np.errstate(all="ignore"):
        audit.check_run(T, X, ev_t, ev_x, ev_u, run.ev_status)
    mins = np.array(run.min_v, dtype=float)
    mins[~np.isfinite(mins)] = np.nan
    mx = np.full((len(run.min_x), n), np.nan)
    for c, v in enumerate(run.min_x):
        if isinstance(v, tuple):
            kern, th, h, xs, Q = v
            mx[c] = np.asarray(kern.dense(th, h, xs, Q), dtype=float)
        elif v is not None:
            mx[c] = v
    return SimulationResult(
        status=run.status,
        message=run.message or f"reached t_final = {t_final:g}",
        label=label,
        trigger=trigger.params(),
        event_times=ev_t,
        inputs=ev_u,
        event_states=ev_x,
        qp_status=run.ev_status,
        solve_times=np.asarray(run.ev_time, dtype=float),
        t=T,
        x=X,
        h=H,
        t_end=float(t),
        miet_bound=mon.miet_bound,
        wall_time=time.perf_counter() - wall0,
        barrier_names=[b.name for b in watched],
        state_names=list(system.state_names),
        nsteps=run.nsteps,
        nrejected=run.nrejected,
        slacks=np.asarray(run.ev_slack, dtype=float),
        path=path,
        original=list(original),
        monitor_min=mins,
        monitor_min_t=np.array(run.min_t, dtype=float),
        monitor_min_x=mx,
        t_unsafe=run.t_unsafe,
        time_unsafe=float(run.time_unsafe),
        assumptions=audit.result(),
        monitoring={
            "method": "sampled by motion, local minima refined",
            "resolution": ell,
            "samples": run.samples,
            "refinements": run.refinements,
        },
        sampled_data=_sampled_report(mon),
    )


def _loop(
    run: _Run,
    kern: FastKernel | PlainKernel | CompiledKernel,
    mon: Monitor,
    audit: Audit,
    x0: np.ndarray,
    t_final: float,
    rtol: float,
    atol: float,
    max_step: float,
    divergence_bound: float,
    max_events: int,
    max_steps: int,
    ell: float,
) -> tuple[float, Any]:
    """The event loop. Returns the time and the state (kernel form) where the run ended."""
    nb = len(run.min_v)
    nt = mon.nterms if mon.monitored else 0
    nw = nb + nt
    traj = run.traj
    t = 0.0
    x = kern.from_array(x0)
    traj.append(kern.row(t, x), force=True)
    run.copy_x = kern.path == "plain"  # (the other kernels' states are fresh arrays)

    kern_begin = kern.begin
    # a nominal controller as generated code on the state tuple (the compiled segment's
    # controller, codegen.controller_lines): what is not a finite float goes to the
    # controller itself, which says what it is
    ctrl_t = getattr(kern, "ctrl_t", None)
    isfinite = math.isfinite

    def begin(t: float, x: Any, x_np: np.ndarray, u_prev: np.ndarray | None, where: str):
        """An event at ``(t, x)``: solve, reset the monitor, the watched functions there.

        Returns ``(u_np, u, xdot, row0, at_boundary)``, or ``None`` when the run ends.
        """
        got = None
        if ctrl_t is not None:
            try:
                got = kern.begin_nominal(x)
            except _FAST_ERRORS:
                got = None
        if got is not None:
            u, xdot, row0 = got
            u_np = np.asarray(u)
            run.record(t, x_np.copy() if run.copy_x else x_np, u_np, "nominal", 0.0, 0.0)
            mon.reset(t, x_np, u_np)
        else:
            res = run.evaluate(t, x_np, u_prev)
            if res is None:
                return None
            u_np = res.u
            u = kern.input(u_np)
            mon.reset(t, x_np, u_np)
            xdot, row0 = kern_begin(x, u, x_np, u_np)
        if not math.isfinite(sum(row0)) and not _finite_row(run, row0, t, nb, nt, mon, where):
            return None
        return u_np, u, xdot, row0, bool(nt) and min(row0[nb:nw]) <= 0

    x_np = kern.to_array(x)
    started = begin(t, x, x_np, None, "at the start")
    if started is None:
        return t, x
    u_np, u, xdot, row0, at_boundary = started
    v0 = kern.norm(xdot)  # |x'| at the step start (carried from step to step)
    # time-slopes of the watched functions at the step start: (last row, the one before,
    # their time spacing) of the step before
    slope: tuple | None = None
    prev: tuple | None = None
    hstep = initial_step(x_np, kern.to_array(xdot), t_final, rtol, atol)
    hmin_abs = 1e-15
    steps = 0
    zero_len = 0
    kstep, norm = kern.step, kern.norm
    append, row, next_time, min_v = traj.append, kern.row, mon.next_time, run.min_v
    isfinite, ceil = math.isfinite, math.ceil
    # the step being scanned (h, x, Q), for the scan's col and root functions
    cur: list[Any] = [0.0, x, None]
    watch_col = kern.watch_col
    watch_val = getattr(kern, "watch_val", None)
    row_at = None
    if watch_val is not None:  # (the refinements need one column, not the row)

        def col(c: int, memo: dict):
            return watch_val(cur[0], cur[1], cur[2], c)

        def row_at(th: float):
            return kern.watch_th(th, cur[0], cur[1], cur[2])

    else:

        def col(c: int, memo: dict):
            return watch_col(cur[0], cur[1], cur[2], c, memo)

    root = None if kern.root is None else kern.root_on(cur)
    dup = _duplicate_terms(mon) if nt else None
    ck = kern if kern.path == "compiled" else None
    if ck is not None:
        LANDED, EVENT, CONTINUE = ck.mod.LANDED, ck.mod.EVENT, ck.mod.CONTINUE
        MAXSTEPS, UNDERFLOW, DIVERGED = ck.mod.MAXSTEPS, ck.mod.UNDERFLOW, ck.mod.DIVERGED
        BOUNDARY = ck.mod.BOUNDARY
    while True:
        t_sched = next_time()
        t_stop = t_sched if t_sched < t_final else t_final
        if t >= t_final:
            break
        fire_t = fire_np = None  # (fire_np: the event state as an array, when made)
        if t_stop <= t:  # scheduled now: an event, unless a sampled-data check says no
            fire_np = kern.to_array(x)
            if mon.check(t, fire_np):
                fire_t, fire_x = t, x
            else:
                mon.skip(t)
                continue
        elif at_boundary:
            fire_t, fire_x = t, x  # the trigger is already at its boundary
        elif ck is not None:
            # the compiled segment: the steps of the branch below, up to an event, t_stop
            # or the end of a budget (safefilter.simulate.segment)
            code, t, hstep, steps = ck.advance(run, t, t_stop, hstep, steps)
            u_last = ck.drain(run, mon)  # the events the segment handled itself, if any
            if u_last is not None:
                u_np = u = u_last
                zero_len = 0  # (the segment hands zero-length intervals to Python)
                t_sched = next_time()  # (a periodic schedule the segment moved on)
            if code == EVENT:
                fire_t, fire_x = float(ck.F[ck.mod.I_FIRE]), ck.fire_state()
            else:
                x = ck.state_now()
                if code == LANDED and t_sched <= t_final and t >= t_sched:
                    fire_np = x
                    if mon.check(t, fire_np):  # a schedule fires; a sample checks
                        fire_t, fire_x = t, x
                        ck.end_hold()  # (unless the segment did, at its own schedule)
                    else:
                        mon.skip(t)
                        continue
                elif code in (LANDED, CONTINUE):
                    if code == LANDED and t >= t_final:
                        ck.end_hold()
                    continue
                elif code == BOUNDARY:  # an event handled there left the trigger at 0
                    row0, at_boundary = ck.row0(), True
                    continue
                elif code == MAXSTEPS:
                    run.end(
                        "max_steps", f"step budget max_steps = {max_steps} spent at t = {t:.9g}"
                    )
                    return t, x
                elif code == UNDERFLOW:
                    run.end("diverged", f"step size underflow at t = {t:.9g} (x = {x.tolist()})")
                    return t, x
                elif code == DIVERGED:
                    run.end("diverged", f"state left |x| < {divergence_bound:g} at t = {t:.9g}")
                    return t, x
                else:
                    raise _Rerun(ck.bad_value())
        else:
            hstep = min(hstep, max_step, t_stop - t)
            if v0 * hstep > MAX_SAMPLES * ell and v0 < math.inf:
                # at most MAX_SAMPLES parts of about ell (of ARC_REL |x| on a large state,
                # so that a finite-time blow-up is reached in a few hundred steps)
                hstep = MAX_SAMPLES * max(ell, ARC_REL * norm(x)) / v0
            while True:
                steps += 1
                if steps > max_steps:
                    run.end(
                        "max_steps", f"step budget max_steps = {max_steps} spent at t = {t:.9g}"
                    )
                    return t, x
                err, x_new, xdot_new, Q = kstep(hstep, rtol, atol, x, xdot, u)
                if x_new is not None:
                    break
                run.nrejected += 1
                hstep *= max(0.2, 0.9 * err**-0.2) if err != math.inf else 0.2
                if hstep < hmin_abs * max(1.0, abs(t)):
                    run.end(
                        "diverged",
                        f"step size underflow at t = {t:.9g} (x = {kern.to_array(x).tolist()})",
                    )
                    return t, x
            run.nsteps += 1
            t_new = t + hstep
            landed = t_new >= t_stop * (1 - 1e-15) and hstep == t_stop - t
            if landed:
                t_new = t_stop
            if err > 0:  # (the step factor 0.9 err^-1/5, kept in [0.2, 10])
                fac = 0.9 * err**-0.2
                hnext = hstep * (10.0 if fac > 10.0 else (fac if fac > 0.2 else 0.2))
            else:
                hnext = hstep * 10.0
            # ---- monitor the step on its dense output
            v1 = norm(xdot_new)
            arc = hstep * (v1 if v1 > v0 else v0)
            # parts of about ell in state space; a step shorter than ell needs only its
            # ends (and the one-sided slopes there)
            if arc == arc:
                q = arc / ell
                K = ceil(q) if q < MAX_SAMPLES else MAX_SAMPLES
                if K < 1:
                    K = 1
            else:
                K = 2
            past = None  # (the row at 1 + delta where the hold ends at this landing)
            if K == 1 or not nt:  # (K = 1: thetas are [delta,] 1 - delta, 1)
                delta, ths = _thetas(K, slope is None)
                if landed and ((t_sched <= t_final and t_new >= t_sched) or t_new >= t_final):
                    # the hold ends here (_end_hold): its right neighbour in the same call
                    rows = kern.watch_many([*ths, 1.0 + delta], hstep, x, Q)
                    past = rows.pop()
                else:
                    rows = kern.watch_many(ths, hstep, x, Q)
            else:
                # in chunks from the start: the earliest crossing is at or before the first
                # sample where a term is <= 0, so the rest of the step is never needed (nor
                # are its thetas made). The first chunk ends at 1/K (an event soon after
                # the last one, in a step sized for the flow, is found there), then 8, 16, ...
                first = slope is None
                if K <= 64:
                    delta, made = _thetas(K, first)
                    todo = None
                else:
                    delta, todo = _theta_iter(K, first)
                rows, ths, size, at = [], [], 2 if first else 1, 0
                while True:
                    if todo is None:
                        part_t = made[at : at + size]
                        at += size
                    else:
                        part_t = list(islice(todo, size))
                    if not part_t:
                        break
                    part = kern.watch_many(part_t, hstep, x, Q)
                    rows += part
                    ths += part_t
                    low = False
                    for r in part:
                        if min(r[nb:nw]) <= 0:
                            low = True
                            break
                    if low:
                        # one sample past the chunk: every sample up to the low one has
                        # its right neighbour (another term's local minimum there is
                        # tested as with the whole step sampled)
                        if todo is None:
                            part_t = made[at : at + 1]
                        else:
                            part_t = list(islice(todo, 1))
                        if part_t:
                            rows += kern.watch_many(part_t, hstep, x, Q)
                            ths += part_t
                        break
                    size = 8 if size < 8 else 2 * size
            if slope is not None:
                # a function falling into the step whose first sample is higher has a
                # minimum near the start: sample it (the slope is carried from the last step,
                # as the last two samples there and their spacing)
                first = rows[0]
                dt0 = delta * hstep
                s1, s0, dt1 = slope
                for c in range(nw):
                    sc = (s1[c] - s0[c]) / dt1
                    if sc < 0 and row0[c] + sc * dt0 < first[c]:
                        ths = [delta, *ths]
                        rows = [kern.watch_th(delta, hstep, x, Q), *rows]
                        break
            run.samples += len(ths)
            all_t = [0.0, *ths]
            all_r = [row0, *rows]
            if not isfinite(sum(map(sum, rows))) and not all(map(isfinite, chain(*rows))):
                if hstep > 1e-12 * (abs(t) if abs(t) > 1.0 else 1.0):
                    # a watched function undefined in the step (past the edge of its
                    # domain): what comes before happened; shorten the step towards it
                    hstep *= 0.5
                    continue
                _finite_rows(run, all_r, all_t, t, hstep, nb, nt, mon)
                return t, x
            cur[0], cur[1], cur[2] = hstep, x, Q
            # (where that sample is more than BACK_MAX of this step before its start, e.g. a
            # short step landing after a long one, the part before the start is refined on
            # the last step's own interpolant: this one's is not extrapolated far back)
            if slope is None:
                before = back = None
            elif slope[2] <= BACK_MAX * hstep:
                before, back = (slope[1], -slope[2] / hstep), None
            else:
                back = prev
                before = (slope[1], -slope[2] / hstep, _back_col(kern, back), 1.0 - back[3],
                          back[0] / hstep)  # fmt: skip
            scan = scan_step(all_t, all_r, nb, nt, col, min_v, root, dup, row_at, before)
            run.refinements += scan.refinements
            if scan.notable:
                _note_step(run, kern, scan, t, hstep, x, Q, nb, back)
            if scan.event is not None:
                theta = scan.event
                fire_t = t + theta * hstep
                fire_x = kern.state(scan.event_row, nw)
                if K > 1:  # (with one part every sample is a slope sample or the end)
                    for th, r in zip(ths, rows):  # the stored points before the event
                        if th < theta and th != delta and th != 1.0 - delta:
                            append((t + th * hstep, *r[nw:]))
                append(row(fire_t, fire_x), force=True)
                hstep = hnext
            else:
                if K > 1:
                    for th, r in zip(ths, rows):
                        if th != delta and th < 1.0 - delta:
                            append((t + th * hstep, *r[nw:]))
                append(row(t_new, x_new), force=landed)
                r1 = rows[-1]
                slope = (r1, rows[-2], delta * hstep)
                prev = (hstep, x, Q, delta, t)  # (the step: a short next one's start test, or
                # the end of the hold at a landing, _end_hold)
                t, x, xdot, row0, v0 = t_new, x_new, xdot_new, r1, v1
                hstep = hnext
                if kern.bad(x, divergence_bound):
                    run.end("diverged", f"state left |x| < {divergence_bound:g} at t = {t:.9g}")
                    return t, x
                if landed and t_sched <= t_final and t >= t_sched:
                    fire_np = kern.to_array(x)
                    if mon.check(t, fire_np):  # a schedule fires; a sample checks
                        fire_t, fire_x = t, x
                        _end_hold(run, kern, prev, slope, nb, past)
                    else:
                        mon.skip(t)
                        continue
                else:
                    if landed and t >= t_final:
                        _end_hold(run, kern, prev, slope, nb, past)
                    continue
        # ---- an event at fire_t
        if fire_t >= t_final * (1.0 - 4e-16):  # a scheduled time one round-off short of the end
            return fire_t, fire_x
        if len(run.ev_t) >= max_events:
            run.budget_spent(fire_t, max_events)
            return fire_t, fire_x
        zero_len = zero_len + 1 if fire_t == run.ev_t[-1] else 0
        if zero_len >= STALL_COUNT:
            if nt and row0 is not None:
                why = f"trigger function {min(row0[nb:nw]):.3g} <= 0 at the event state"
            else:  # (a scheduled trigger: self-triggered, periodic, a sampled-data check)
                why = "its schedule's next time was the event time itself"
            run.end(
                "stalled",
                f"the trigger fired again at once after {STALL_COUNT} resets at t = "
                f"{fire_t:.9g} ({why}): the held input is never allowed to act",
            )
            return fire_t, fire_x
        t, x = fire_t, fire_x
        x_np = kern.to_array(x) if fire_np is None else fire_np
        started = begin(t, x, x_np, u_np, "at the event state")
        if started is None:
            return t, x
        u_np, u, xdot, row0, at_boundary = started
        v0 = norm(xdot)
        slope = None
    return t, x


def _duplicate_terms(mon: Monitor) -> list[bool] | None:
    """Per trigger term: the same function as an earlier term (``Monitor.term_keys``)."""
    seen: set = set()
    out = []
    for key in mon.term_keys():
        out.append(key is not None and key in seen)
        if key is not None:
            seen.add(key)
    return out if any(out) else None


def _sampled_report(mon: Monitor) -> dict[str, Any] | None:
    """The sampled-data guarantee of the trigger (``None``: not a sampled-data trigger)."""
    from ..sampled import SampledMonitor

    stack = [mon]
    while stack:
        m = stack.pop()
        if isinstance(m, SampledMonitor):
            return m.report()
        stack += list(getattr(m, "members", []))
    return None


_THETAS: dict[tuple[int, bool], tuple[float, list[float]]] = {}


def _thetas(K: int, first: bool) -> tuple[float, list[float]]:
    """``(delta, thetas)`` of a step with ``K`` parts (``first``: with the sample at delta)."""
    key = (K, first)
    got = _THETAS.get(key)
    if got is None:
        delta = min(DELTA, 0.25 / K)
        ths = [k / K for k in range(1, K)] + [1.0 - delta, 1.0]
        got = (delta, [delta, *ths] if first else ths)
        if K <= 64:
            _THETAS[key] = got
    return got  # shared: never modified in place


def _theta_iter(K: int, first: bool):
    """``(delta, iterator over the thetas of _thetas(K, first))``, made as they are taken."""
    delta = min(DELTA, 0.25 / K)

    def it():
        if first:
            yield delta
        for k in range(1, K):
            yield k / K
        yield 1.0 - delta
        yield 1.0

    return delta, it()


def _names(run: _Run, nb: int, nt: int, mon: Monitor) -> list[str]:
    return (
        [f"barrier {nm!r}" for nm in run.names]
        + [f"trigger term {j}" for j in range(nt)]
        + [f"state x[{i}]" for i in range(run.n)]
    )


def _finite_row(run, row, t, nb, nt, mon, where) -> bool:
    for c, v in enumerate(row):
        if not math.isfinite(v):
            what = _names(run, nb, nt, mon)[c]
            run.end("non_finite", f"{what} is {v} {where} (t = {t:.9g})")
            return False
    return True


def _finite_rows(run, rows, ths, t, h, nb, nt, mon) -> bool:
    for r, th in zip(rows, ths):
        for c, v in enumerate(r):
            if not math.isfinite(v):
                what = _names(run, nb, nt, mon)[c]
                run.end("non_finite", f"{what} is {v} at t = {t + th * h:.9g}")
                return False
    return True


def _start_stats(run: _Run, watched: Sequence[Barrier], x0: np.ndarray) -> None:
    """Barrier statistics at ``x0``: known whatever happens to the run afterwards."""
    X = x0[None, :]
    for c, b in enumerate(watched):
        with np.errstate(all="ignore"):
            v = float(b.values(X)[0] - b.offset)
        if math.isfinite(v):
            run.min_v[c], run.min_t[c], run.min_x[c] = v, 0.0, x0.copy()
            if v < 0 and run.original[c] and run.t_unsafe is None:
                run.t_unsafe = 0.0


def _back_col(kern, back: tuple) -> Callable[[int], Callable[[float], float]]:
    """``c -> (theta -> row[c])`` on the step ``back = (h, x, Q, ...)`` (the last one)."""
    h, x, Q = back[0], back[1], back[2]
    watch_val = getattr(kern, "watch_val", None)
    if watch_val is not None:
        return lambda c: watch_val(h, x, Q, c)
    return lambda c: kern.watch_col(h, x, Q, c, {})


def _end_hold(run: _Run, kern, prev: tuple, slope: tuple, nb: int, past=None) -> None:
    """A hold that ends at a landing (``t_final``, or a scheduled event that fires).

    No step follows on the same interpolant, so the landing (the last sample, with
    ``slope[1]`` the slope sample before it) has no right neighbour in the run: as for an
    event, the one at ``1 + delta`` on the last step's interpolant ``prev = (h, x, Q, delta,
    t)`` is taken, and a discrete local minimum there (a dip just before the landing) is
    refined on the last step and its statistics noted. ``past``: that row, when the step's
    samples took it (the same values as a column's on the step).
    """
    h, x, Q, delta, t0 = prev
    v_end, v_pre = slope[0], slope[1]
    col = None  # (the last step's column functions, _back_col: made where needed)
    scan = None  # (made at the first refinement: nothing to note otherwise)
    for c in range(nb):
        vl, v = v_pre[c], v_end[c]
        if vl > v:  # (a tie: the step's own local minimum at 1 - delta, refined there)
            f = None
            # the right neighbour on the step's interpolant past the landing (as the event's)
            if past is not None:
                vr = past[c]
            else:
                col = col or _back_col(kern, prev)
                f = col(c)
                vr = f(1.0 + delta)
            var = vl - v if vl > vr else vr - v
            if vr >= v and (v <= KAPPA * var or v < run.min_v[c] + var):
                if f is None:
                    col = col or _back_col(kern, prev)
                    f = col(c)
                if scan is None:
                    scan = StepScan(None, -1, 1.0, [(1.0, w) for w in v_end[:nb]])
                    scan.negative = [[] for _ in range(nb)]
                run.refinements += 1
                pa = 1.0 - delta
                tm, vm = fminbound(f, pa, 1.0)
                scan.minima[c] = (tm, vm)
                if vm < 0 and vl >= 0 and v >= 0:  # (else the step's scan counted it)
                    scan.negative[c] = [(brent(f, pa, tm, vl, vm), brent(f, tm, 1.0, vm, v))]
    if scan is not None:
        _note_step(run, kern, scan, t0, h, x, Q, nb)


def _note_step(
    run: _Run, kern, scan, t: float, h: float, x, Q, nb: int, back: tuple | None = None
) -> None:
    """Barrier statistics of one step: continuous minima, first violation, time outside.

    ``back``: the last step ``(h, x, Q, delta)`` where the scan refined the part before
    this step's start on it (a minimum there, ``theta < 0``, is a state of that step).
    """
    stretches = []
    min_v, original, negative = run.min_v, run.original, scan.negative
    for c, (th, v) in enumerate(scan.minima):
        if v < min_v[c]:
            min_v[c], run.min_t[c] = v, t + th * h
            if back is not None and th < 0:
                run.min_x[c] = (kern, 1.0 + th * h / back[0], back[0], back[1], back[2])
            else:
                run.min_x[c] = (kern, th, h, x, Q)  # the state there, computed at the end
        if negative[c] and original[c]:
            stretches += negative[c]
    if stretches:
        stretches.sort()
        first = stretches[0][0]
        if run.t_unsafe is None:
            run.t_unsafe = t + first * h
        total, (a, b) = 0.0, stretches[0]
        for a2, b2 in stretches[1:]:
            if a2 > b:
                total += b - a
                a, b = a2, b2
            else:
                b = max(b, b2)
        total += b - a
        run.time_unsafe += total * h

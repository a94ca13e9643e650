"""An event-triggered safety filter for real control loops.

:class:`EventTriggeredController` wraps a safe controller (e.g. a
:class:`~safefilter.filter.CBFQPFilter`) and a trigger law. Call
``step(t, x)`` at whatever rate the loop runs: it evaluates the trigger's
monitor at the measured state and re-solves the QP only on an event, i.e.
when the monitor's function is ``<= 0`` or ``t`` has reached its scheduled
time (periodic, self-triggered, ``max_interval``); otherwise it returns the
held input. The guarantees of the trigger hold up to the loop's sampling: an
event is noticed at the first call at or after it, so run the loop faster
than the trigger's MIET bound (a :class:`~safefilter.errors.SampledDataWarning`
says so, once, when the calls are farther apart than the bound).

Scheduled triggers keep their schedule: a periodic trigger (or a
``max_interval`` cap) anchored at the first event ``t0`` fires at the first call
at or after each ``t0 + k T``, so no input is held longer than ``T`` plus one
call interval, whatever the call times' round-off; an earlier event of another
member of an ``any_of`` restarts the schedule from that event.

Examples
--------
>>> import numpy as np
>>> from safefilter.scenario import builtin_scenario
>>> from safefilter.filter import CBFQPFilter
>>> from safefilter.triggers import Strong
>>> sc = builtin_scenario("double_integrator")
>>> k = CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)
>>> etc = EventTriggeredController(k, Strong(0.5), issf=sc.issf)
>>> u = etc.step(0.0, sc.x0)
>>> etc.solves
1
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .barriers import Barrier
from .errors import ConfigError, InfeasibleError, NonFiniteError, SampledDataWarning
from .filter import Controller, FilterResult, NominalController
from .issf import ISSfConstants
from .systems import ControlAffineSystem
from .triggers import SCHEDULE_TOL, Monitor, Trigger, TriggerContext

__all__ = ["EventTriggeredController"]


class EventTriggeredController:
    """Hold a safe controller's output between the events of a trigger law.

    Parameters
    ----------
    controller : Controller or callable
        The safe controller ``k`` (``solve(x, u_prev) -> FilterResult``, e.g.
        :class:`~safefilter.filter.CBFQPFilter`), or a plain callable
        ``x (n,) -> u (m,)`` (then ``system`` is required).
    trigger : Trigger
        The trigger law (``Strong``, ``Direct``, ``SelfTriggered``, ``Periodic``,
        ``AnyOf``, ... with or without ``max_interval``).
    system : ControlAffineSystem, optional
        The plant; defaults to ``controller.system``.
    barriers : Barrier or sequence of Barrier, optional
        Barriers watched by the trigger; default: the controller's.
    issf : ISSfConstants, optional
        Constants of the ISSf-BF inequality (every trigger but periodic needs them).

    Attributes
    ----------
    solves : int
        Number of controller evaluations since the last :meth:`reset`.
    event_times : list of float
        Times of those evaluations.
    u : ndarray, shape (m,) or None
        The held input.
    last_result : FilterResult or None
        The last evaluation (status, solve time, slack).
    monitor : Monitor
        The trigger bound to the loop; ``monitor.miet_bound`` is its MIET bound.
    h_min : float
        Smallest barrier value seen at the calls since the last :meth:`reset` (``inf``
        before the first call, ``nan`` without barriers); ``h_min_each`` per barrier.
        For a high-order barrier it is the original ``h`` (``psi_0``, the set kept safe,
        as the simulator's ``h_min``), not the composite the QP constrains.
    max_call_interval : float
        Largest time between two consecutive calls.
    """

    def __init__(
        self,
        controller: Controller | Callable[[np.ndarray], np.ndarray],
        trigger: Trigger,
        *,
        system: ControlAffineSystem | None = None,
        barriers: Barrier | Sequence[Barrier] | None = None,
        issf: ISSfConstants | None = None,
    ) -> None:
        if not isinstance(trigger, Trigger):
            raise ConfigError(f"trigger must be a Trigger, got {type(trigger).__name__}")
        if isinstance(controller, Controller):
            ctrl = controller
            system = system or controller.system
        elif callable(controller):
            if system is None:
                raise ConfigError("a plain callable controller needs system=...", key="system")
            ctrl = NominalController(system, controller)
        else:
            raise ConfigError(
                "controller must be a Controller or a callable x -> u, "
                f"got {type(controller).__name__}"
            )
        self.system = system
        if barriers is None:
            bars = list(getattr(ctrl, "barriers", []))
        else:
            bars = [barriers] if isinstance(barriers, Barrier) else list(barriers)
        if not bars and trigger.kind != "periodic":
            raise ConfigError(f"the {trigger.kind} trigger needs at least one barrier")
        self.barriers = bars
        # what h_min is about: each barrier's original h (psi_0 of a high-order barrier)
        self._judged = [(tuple(getattr(b, "chain", ()) or ()) or (b,))[0] for b in bars]
        self.trigger = trigger
        self.issf = issf or ISSfConstants()
        self._ctx = TriggerContext(system, bars, self.issf)
        # the controller the trigger needs (region: a tightened copy of the filter)
        self.controller = self._ctx.controller = trigger.wrap_controller(ctrl, self._ctx)
        self.monitor: Monitor = trigger.monitor(self._ctx)
        self.reset()

    @property
    def miet_bound(self) -> float | None:
        """The trigger's guaranteed minimum interevent time in this loop, if any."""
        return self.monitor.miet_bound

    def reset(self) -> None:
        """Forget the held input, the counts and the schedule: the next :meth:`step` solves."""
        self.monitor = self.trigger.monitor(self._ctx)
        self.solves = 0
        self.event_times: list[float] = []
        self.u: np.ndarray | None = None
        self.last_result: FilterResult | None = None
        self._t_last = -math.inf
        self.h_min_each = [math.inf] * len(self.barriers)
        self.max_call_interval = 0.0
        self._warned = False

    @property
    def h_min(self) -> float:
        """Smallest barrier value over the calls (``nan`` without barriers)."""
        if not self.h_min_each or any(v != v for v in self.h_min_each):
            return math.nan
        return min(self.h_min_each)

    def due(self, t: float, x: np.ndarray) -> bool:
        """True when ``step(t, x)`` would re-solve (no side effects)."""
        if self.u is None:
            return True
        if self._scheduled(t) and self.monitor.check(t, x):
            return True
        return bool(self.monitor.monitored and self.monitor.value(x) <= 0.0)

    def _scheduled(self, t: float) -> bool:
        return t >= self.monitor.next_time() - SCHEDULE_TOL * max(1.0, abs(t))

    def step(self, t: float, x: Any) -> np.ndarray:
        """The input to apply at time ``t`` and measured state ``x``.

        Parameters
        ----------
        t : float
            Current time (non-decreasing between calls).
        x : array_like, shape (n,)
            Measured state.

        Returns
        -------
        ndarray, shape (m,)
            The held input, re-solved when the trigger fires.

        Raises
        ------
        InfeasibleError
            The controller returned no usable input (policy ``raise``, or a failed solve).
        """
        if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)):
            raise ConfigError(f"t must be a number, got {t!r}", key="t")
        t = float(t)
        if not math.isfinite(t):
            raise ConfigError(f"t must be finite, got {t!r}", key="t")
        if t < self._t_last:
            raise ConfigError(f"time went backwards: {t!r} after {self._t_last!r}", key="t")
        try:
            xv = np.asarray(x, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ConfigError(f"x must be an array of numbers, got {x!r}", key="x") from None
        if xv.shape != (self.system.nstates,):
            raise ConfigError(f"x has shape {xv.shape}, expected ({self.system.nstates},)", key="x")
        if not np.all(np.isfinite(xv)):
            raise ConfigError(f"x must be finite, got {xv.tolist()} at t = {t:.9g}", key="x")
        if self._t_last > -math.inf:
            gap = t - self._t_last
            self.max_call_interval = max(self.max_call_interval, gap)
            bound = self.monitor.miet_bound
            if bound is not None and gap > bound * (1 + 1e-9) and not self._warned:
                self._warned = True
                warnings.warn(
                    f"calls {gap:.3g} s apart exceed the trigger's MIET bound {bound:.3g} s: "
                    "its continuous-time guarantee does not apply at this rate",
                    SampledDataWarning,
                    stacklevel=2,
                )
        self._t_last = t
        for j, bar in enumerate(self._judged):
            hv = bar(xv) - bar.offset  # (h itself, as the simulator's h_min: no shift b)
            if hv < self.h_min_each[j] or hv != hv:  # (a NaN is kept: never a safe-looking min)
                self.h_min_each[j] = hv
        if not self.due(t, xv):
            if self._scheduled(t):
                self.monitor.skip(t)  # a sampled-data check that did not fire
        else:
            res = self.controller.solve(xv, self.u)
            if not res.ok:
                if res.status == "non_finite":
                    raise NonFiniteError(f"at t = {t:.9g}: {res.message}")
                raise InfeasibleError(
                    f"controller returned status {res.status!r} at t = {t:.9g}: {res.message}"
                )
            u = np.asarray(res.u, dtype=float).reshape(self.system.ninputs)
            self.u = u
            self.last_result = res
            self.solves += 1
            self.event_times.append(t)
            self.monitor.reset(t, xv.copy(), u)
        return self.u.copy()

    def __call__(self, t: float, x: Any) -> np.ndarray:
        """Same as :meth:`step`."""
        return self.step(t, x)

"""Trigger laws: when the held input must be recomputed.

A trigger is a specification (its parameters); ``trigger.monitor(context)``
binds it to a closed loop and returns a :class:`Monitor`, the object the
simulator (or :class:`safefilter.runtime.EventTriggeredController`) drives:

- ``reset(t_i, x_i, u_i)`` at every event;
- ``value(x)``, the trigger function, positive after a reset; the next event
  is the first time it reaches 0 (found by root finding, never on a grid);
- ``next_time()``, a scheduled event time (periodic, self-triggered), ``inf`` if none;
- ``miet_bound``, the guaranteed minimum interevent time, or ``None``.

With several barriers a monitored trigger fires when the condition of any
barrier is met (its function is the minimum over barriers) and its MIET bound
is the minimum over barriers.

==========  ======================================================  =========================
name        fires when                                              guarantee
==========  ======================================================  =========================
periodic    ``t - t_i = T``                                          none by itself
naive       ``iota(|e|) = sigma |alpha(h(x))|``                      safe, no MIET (Lemma 1)
strong      ``iota(|e|) = beta(h) - alpha(h) + sigma d``             safe, MIET (Theorem 1)
superset    strong for ``h_b = h + b``, ``alpha_b``, ``d_b``         ``C_b`` safe, MIET (Cor. 1)
direct      ``dh(x)(f(x) + g(x)u_i) = -beta(h) + (1 - sigma) d``     safe, MIET
self        scheduled at ``t_i + value_direct(x_i) / (L F)``          safe, interval >= MIET
region      leaves ``|x - x_i| <= r`` (ball or box); tightened QP     safe, MIET ``r / F``
drift       ``|u_i - k(x)| = eps`` (performance, not safety)          none (``check_period``)
any_of      any member fires                                         weakest MIET of members
==========  ======================================================  =========================

``region`` and ``drift`` live in :mod:`safefilter.region`. A trigger may transform the
controller it runs with (:meth:`Trigger.wrap_controller`: the region trigger's
tightened QP, the greedy direct input); the simulator and the runtime apply it.
"""

from __future__ import annotations

import math
import sys
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .barriers import Barrier, superset_constants
from .class_k import ClassK, Linear, Shifted, make_class_k
from .errors import ConfigError
from .issf import ISSfConstants, miet_bound
from .systems import ControlAffineSystem

__all__ = [
    "TriggerContext",
    "Trigger",
    "Monitor",
    "Periodic",
    "Naive",
    "Strong",
    "Superset",
    "Direct",
    "SelfTriggered",
    "AnyOf",
    "Region",
    "Drift",
    "TRIGGER_TYPES",
    "make_trigger",
    "check_beta_dominates",
]


@dataclass
class TriggerContext:
    """What a trigger needs to know about the closed loop.

    Parameters
    ----------
    system : ControlAffineSystem
    barriers : list of Barrier
        The barriers of the safety filter (the original ``h``, not shifted).
    issf : ISSfConstants
        ``alpha``, ``iota``, ``d``, ``F`` of the ISSf-BF inequality.
    controller : Controller, optional
        The safe controller in the loop, after :meth:`Trigger.wrap_controller` (the
        drift trigger evaluates it); set by the simulator and the runtime.
    """

    system: ControlAffineSystem
    barriers: list[Barrier]
    issf: ISSfConstants = field(default_factory=ISSfConstants)
    controller: Any = None

    def constants(self) -> list[tuple[ClassK, ClassK, float]]:
        """``[(alpha_j, iota_j, d_j)]``, one per barrier."""
        return self.issf.per_barrier(len(self.barriers))


class Monitor(ABC):
    """A trigger bound to a closed loop; see the module docstring."""

    monitored: bool = True
    miet_bound: float | None = None

    def __init__(self) -> None:
        self.t_i = 0.0
        self.x_i = np.zeros(0)
        self.u_i = np.zeros(0)

    def reset(self, t: float, x: np.ndarray, u: np.ndarray) -> None:
        """Start a new interval at the event ``(t_i, x_i, u_i)``."""
        self.t_i = t
        self.x_i = x
        self.u_i = u

    #: number of trigger terms (one per barrier, members concatenated for ``any_of``)
    nterms: int = 0

    def terms(self, X: np.ndarray) -> np.ndarray:
        """The trigger terms at many states, each barrier's term on its own.

        Parameters
        ----------
        X : ndarray, shape (N, n)

        Returns
        -------
        ndarray, shape (N, nterms)
            The trigger fires when any term reaches 0; :meth:`value` is their minimum.
        """
        return np.zeros((np.asarray(X).shape[0], 0))

    def term(self, X: np.ndarray, j: int) -> np.ndarray:
        """Term ``j`` alone at many states: ``terms(X)[:, j]``, the same floats.

        The simulator's root finder and minimiser need one term at one point at a time;
        monitors whose terms are computed one by one override this so that only term
        ``j`` is computed (a run's cost then grows linearly in the number of barriers).

        Parameters
        ----------
        X : ndarray, shape (N, n)
        j : int
            Column of :meth:`terms`.

        Returns
        -------
        ndarray, shape (N,)
        """
        return np.asarray(self.terms(X), dtype=float)[:, j]

    def term_keys(self) -> list[Any]:
        """Per term, ``None`` or a key: terms with equal keys are the same function of ``x``.

        The same floats at every state, so the simulator root-finds only the first of
        them (their crossings are the same). The default: every term its own.
        """
        return [None] * self.nterms

    def value(self, x: np.ndarray) -> float:
        """Trigger function at ``x`` (the minimum of the terms): > 0 while holding is allowed."""
        if not self.nterms:
            return math.inf
        return float(np.min(self.terms(np.asarray(x, dtype=float).reshape(1, -1))[0]))

    def rate_bounds(self) -> list[float | None]:
        """A bound on ``|d term / dt|`` per term when the constants give one (else ``None``).

        Used by the simulator to *certify* that no crossing was missed between the samples
        of a step (a term with value ``v`` and rate ``<= R`` stays positive for ``v / R``):
        the paper's MIET argument. Valid only while the constants' hypotheses hold, which
        the run's assumption audit checks.
        """
        return [None] * self.nterms

    def next_time(self) -> float:
        """Scheduled time of the next event (or check), ``inf`` when the trigger only monitors."""
        return math.inf

    def check(self, t: float, x: np.ndarray) -> bool:
        """At a scheduled time: fire? (a schedule fires; a sampled-data trigger decides)."""
        return True

    def skip(self, t: float) -> None:  # noqa: B027 - a default, not an interface
        """The scheduled check at ``t`` did not fire: move on to the next one."""

    def stats(self) -> dict[str, Any]:
        """Counters of the run for ``SimulationResult.monitoring["trigger"]`` (often empty)."""
        return {}


def _shifts(fn: ClassK) -> list[float]:
    """The superset shifts ``b`` inside ``fn`` (``Shifted`` bends at ``r = b``)."""
    return [fn.b, *_shifts(fn.base)] if isinstance(fn, Shifted) else []


def _eval_scale(fn: ClassK, r: np.ndarray) -> np.ndarray:
    """Size of the terms ``fn(r)`` is computed from: its round-off is ~ eps times this."""
    if isinstance(fn, Shifted):
        return _eval_scale(fn.base, r - fn.b) + abs(float(fn._offset))
    return np.abs(np.asarray(fn(r), dtype=float))


def check_beta_dominates(beta: ClassK, alpha: ClassK, key: str) -> None:
    """Raise ConfigError unless ``beta(r) >= alpha(r)`` (Assumption 4) on a wide grid of ``r``.

    The grid is logarithmic in ``|r|`` from 1e-6 to 1e6, refined around every superset
    shift ``b`` (where ``alpha_b`` bends); the tolerance is relative to the size of the
    terms (round-off only), not absolute, because a deficit of ``beta - alpha`` eats
    into ``sigma d``, which can itself be tiny (``d_b = -alpha(-b)`` for a small ``b``).
    """
    pos = [np.logspace(-6, 6, 600)]
    for b in _shifts(alpha) + _shifts(beta):
        pos.append(b * np.logspace(-4, 2, 300))
    rp = np.sort(np.concatenate(pos))
    rp = rp[np.concatenate(([True], rp[1:] != rp[:-1]))]  # (np.unique imports numpy.ma)
    r = np.concatenate([-rp[::-1], [0.0], rp])
    with np.errstate(over="ignore", invalid="ignore"):
        gap = np.asarray(beta(r), dtype=float) - np.asarray(alpha(r), dtype=float)
        tol = 1e-12 * (_eval_scale(beta, r) + _eval_scale(alpha, r))
    bad = np.nonzero(gap < -tol)[0]
    if bad.size:
        r0 = float(r[bad[0]])
        raise ConfigError(
            f"beta must satisfy beta(r) >= alpha(r) for all r (Theorem 1, Assumption 4); "
            f"fails at r = {r0:.3g}: beta = {float(beta(r0)):.6g} < alpha = {float(alpha(r0)):.6g}",
            key=key,
        )


class Trigger(ABC):
    """Base class of trigger specifications.

    Parameters
    ----------
    label : str, optional
        Name in results and reports (defaults to the type).
    max_interval : float, optional
        Never hold longer than this: shorthand for ``AnyOf([self, Periodic(T)])``.
    """

    kind: ClassVar[str] = ""
    guarantees_safety: ClassVar[bool] = False

    def __init__(
        self,
        label: str | None = None,
        max_interval: float | None = None,
        sample_period: float | None = None,
    ) -> None:
        self.label = label or self.kind
        if max_interval is not None and not (
            isinstance(max_interval, (int, float))
            and math.isfinite(max_interval)
            and max_interval > 0
        ):
            raise ConfigError(f"max_interval must be a positive number, got {max_interval!r}")
        self.max_interval = None if max_interval is None else float(max_interval)
        if sample_period is not None:
            if not self.sampled_ok:
                raise ConfigError(
                    f"sample_period applies to the naive, strong, superset and direct "
                    f"triggers, not to {self.kind}",
                    key="sample_period",
                )
            if isinstance(sample_period, bool) or not (
                isinstance(sample_period, (int, float))
                and math.isfinite(sample_period)
                and sample_period > 0
            ):
                raise ConfigError(
                    f"sample_period must be a positive number, got {sample_period!r}",
                    key="sample_period",
                )
        self.sample_period = None if sample_period is None else float(sample_period)

    #: whether ``sample_period`` (a sampled-data version) applies
    sampled_ok: ClassVar[bool] = False

    def monitor(self, ctx: TriggerContext) -> Monitor:
        """Bind to a closed loop (applies ``sample_period`` and ``max_interval`` when set)."""
        mon = self._monitor(ctx)
        if self.sample_period is not None:
            from .sampled import make_sampled

            mon = make_sampled(mon, self.sample_period, ctx)
        if self.max_interval is not None:
            return _AnyOfMonitor([mon, _PeriodicMonitor(self.max_interval)])
        return mon

    @abstractmethod
    def _monitor(self, ctx: TriggerContext) -> Monitor: ...

    def wrap_controller(self, controller: Any, ctx: TriggerContext) -> Any:
        """The controller this trigger needs in the loop (the identity for most triggers).

        :func:`~safefilter.simulate.simulate` and
        :class:`~safefilter.runtime.EventTriggeredController` call it once, before
        :meth:`monitor`. The region trigger returns a tightened copy of the CBF-QP
        filter, a greedy direct trigger one with its greedy term
        (:mod:`safefilter.region`).
        """
        return controller

    def miet(self, ctx: TriggerContext) -> float | None:
        """The guaranteed MIET bound in this closed loop (``None`` when there is none)."""
        return self.monitor(ctx).miet_bound

    def params(self) -> dict[str, Any]:
        """Parameters for reports."""
        out: dict[str, Any] = {"label": self.label, "type": self.kind}
        if self.max_interval is not None:
            out["max_interval"] = self.max_interval
        if getattr(self, "sample_period", None) is not None:
            out["sample_period"] = self.sample_period
        return out

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params().items() if k != "type")
        return f"{type(self).__name__}({args})"


def _check_sigma(sigma: Any, low_open: bool, high_closed: bool, kind: str) -> float:
    ok = isinstance(sigma, (int, float)) and not isinstance(sigma, bool) and math.isfinite(sigma)
    if ok:
        ok = sigma > 0 and (sigma <= 1 if high_closed else sigma < 1)
    if not ok:
        rng = "(0, 1]" if high_closed else "(0, 1)"
        raise ConfigError(
            f"sigma must be in {rng} for the {kind} trigger, got {sigma!r}", key="sigma"
        )
    return float(sigma)


# ---------------------------------------------------------------------------- periodic


#: a call within this relative round-off of a scheduled time is on schedule
SCHEDULE_TOL = 1e-12


def schedule_tol(t: float, period: float) -> float:
    """The round-off within which a call at ``t`` is on a schedule of period ``period``.

    ``SCHEDULE_TOL * max(1, |t|)``, but at most half a period: a period below the
    round-off (``period: 1e-300``) is still counted one period at a time, and the
    schedule's bookkeeping stays O(1) per event instead of ``tol / period`` steps.
    """
    tol = SCHEDULE_TOL * max(1.0, abs(t))
    half = 0.5 * period
    return tol if tol < half else half


def advance_schedule(next_t: float, t: float, period: float) -> float:
    """The first time ``next_t + k period`` (``k >= 0``) after ``t`` (up to round-off).

    Where ``period`` no longer moves a float as large as ``t``, the next representable
    time after ``t + tol`` (so that a loop over samples always moves on).
    """
    tol = schedule_tol(t, period)
    while next_t <= t + tol:
        nxt = next_t + period
        next_t = nxt if nxt > next_t else math.nextafter(t + tol, math.inf)
    return next_t


class _PeriodicMonitor(Monitor):
    monitored = False

    def __init__(self, period: float) -> None:
        super().__init__()
        self.period = period
        self.miet_bound = period
        self._anchor = 0.0
        self._count = 0
        self._next = period
        self._started = False

    def reset(self, t: float, x: np.ndarray, u: np.ndarray) -> None:
        self.t_i, self.x_i, self.u_i = t, x, u  # (Monitor.reset)
        tol = schedule_tol(t, self.period)
        if not self._started:
            # the first event anchors the schedule (a loop whose clock does not start at 0:
            # counted from 0, a first event at t0 >= T was "on schedule" and held short)
            self._started = True
            self._anchor, self._count = t, 0
        elif t == self._next:
            # landed on the schedule (the simulator's case): the floor below is count + 1
            self._count += 1
            while self._anchor + (self._count + 1) * self.period <= t + tol:
                self._count += 1
        elif t >= self._next - tol:
            # fired on schedule (the simulator lands on anchor + k T exactly; a sampled
            # loop calls at or after it): count periods from the anchor, so that event k
            # is at the first call at or after anchor + k T, instead of accumulating the
            # round-off (or the sampling lag) of t_i + T
            self._count = max(self._count + 1, math.floor((t - self._anchor) / self.period))
            while self._anchor + (self._count + 1) * self.period <= t + tol:
                self._count += 1
        else:
            # an event before the schedule (another member of an any_of): restart from it
            self._anchor, self._count = t, 0
        self._next = self._anchor + (self._count + 1) * self.period

    def next_time(self) -> float:
        return self._next


class Periodic(Trigger):
    """Resample every ``period`` seconds (scheduled exactly, no monitoring)."""

    kind = "periodic"

    def __init__(self, period: float, label: str | None = None, max_interval: float | None = None):
        super().__init__(label, max_interval)
        if (
            isinstance(period, bool)
            or not isinstance(period, (int, float))
            or not (math.isfinite(period) and period > 0)
        ):
            raise ConfigError(f"period must be a positive number, got {period!r}", key="period")
        self.period = float(period)

    def _monitor(self, ctx: TriggerContext) -> Monitor:
        return _PeriodicMonitor(self.period)

    def params(self) -> dict[str, Any]:
        return {**super().params(), "period": self.period}


# ---------------------------------------------------------------------------- naive


def _function_key(fn: Any) -> Any:
    """A key equal for class-K functions that compute the same floats (identity otherwise)."""
    from .class_k import Cubic, Linear, OddPower

    if type(fn) in (Linear, Cubic, OddPower):
        return (type(fn).__name__, tuple(sorted(fn.to_dict().items())))
    return ("id", id(fn))


def _error_norms(x_i: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``|e| = |x_i - x|`` for rows of ``X``, shape ``(N,)``."""
    D = np.asarray(x_i, dtype=float)[None, :] - np.asarray(X, dtype=float)
    return np.sqrt(np.einsum("ij,ij->i", D, D))


class _NaiveMonitor(Monitor):
    """``sigma |alpha_j(h_j)| - iota_j(|e|)`` per barrier."""

    def __init__(self, barriers, alphas, iotas, sigma, ds=None, F=None):
        super().__init__()
        self.terms_spec = list(zip(barriers, alphas, iotas))
        self.ds = list(ds) if ds is not None else [0.0] * len(self.terms_spec)
        self.sigma = sigma
        self.F = F
        self.nterms = len(self.terms_spec)

    def terms(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        e = _error_norms(self.x_i, X)
        out = np.empty((X.shape[0], self.nterms))
        for j, (bar, alpha, iota) in enumerate(self.terms_spec):
            out[:, j] = self.sigma * np.abs(alpha(bar.values(X))) - iota(e)
        return out

    def term(self, X: np.ndarray, j: int) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        bar, alpha, iota = self.terms_spec[j]
        return self.sigma * np.abs(alpha(bar.values(X))) - iota(_error_norms(self.x_i, X))


class Naive(Trigger):
    """The natural trigger (eq. ``cextrigger`` / ``safetriggerineqsigned``): no MIET (Lemma 1).

    Fires when ``iota(|e|) = sigma |alpha(h(x))|``, ``0 < sigma < 1``.
    """

    kind = "naive"
    guarantees_safety = True
    sampled_ok = True

    def __init__(
        self,
        sigma: float,
        label: str | None = None,
        max_interval: float | None = None,
        sample_period: float | None = None,
    ):
        super().__init__(label, max_interval, sample_period)
        self.sigma = _check_sigma(sigma, True, False, "naive")

    def _monitor(self, ctx: TriggerContext) -> Monitor:
        consts = ctx.constants()
        return _NaiveMonitor(
            ctx.barriers,
            [c[0] for c in consts],
            [c[1] for c in consts],
            self.sigma,
            ds=[c[2] for c in consts],
            F=ctx.issf.F,
        )

    def params(self) -> dict[str, Any]:
        return {**super().params(), "sigma": self.sigma}


# ---------------------------------------------------------------------------- strong / superset


class _StrongMonitor(Monitor):
    """``min_j beta_j(h_j) - alpha_j(h_j) + sigma d_j - iota_j(|e|)``."""

    def __init__(self, terms, sigma, miet, ds=None, F=None):
        super().__init__()
        # terms: (barrier (possibly shifted), alpha (possibly shifted), beta, iota, sigma*d)
        self.terms_spec = terms
        self.sigma = sigma
        self.ds = list(ds) if ds is not None else [sd / sigma for *_, sd in terms]
        self.F = F
        self.miet_bound = miet
        self.nterms = len(terms)

    def terms(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        e = _error_norms(self.x_i, X)
        out = np.empty((X.shape[0], self.nterms))
        for j, (bar, alpha, beta, iota, sd) in enumerate(self.terms_spec):
            hv = bar.values(X)
            out[:, j] = beta(hv) - alpha(hv) + sd - iota(e)
        return out

    def term(self, X: np.ndarray, j: int) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        bar, alpha, beta, iota, sd = self.terms_spec[j]
        hv = bar.values(X)
        return beta(hv) - alpha(hv) + sd - iota(_error_norms(self.x_i, X))

    def term_keys(self) -> list[Any]:
        # with beta the same function as alpha, beta(h) - alpha(h) is exactly 0: the term
        # is sigma d - iota(|e|), whatever the barrier
        out: list[Any] = []
        for _bar, alpha, beta, iota, sd in self.terms_spec:
            same = beta is alpha or _function_key(beta) == _function_key(alpha)
            out.append(("strong", _function_key(iota), float(sd)) if same else None)
        return out

    def rate_bounds(self) -> list[float | None]:
        # with beta = alpha the term is sigma d - iota(|e|), and |e|' <= |x'| <= F
        out: list[float | None] = []
        for _bar, alpha, beta, iota, _sd in self.terms_spec:
            ok = beta is alpha and iota.is_linear and self.F is not None
            out.append(float(iota.derivative(1.0)) * self.F if ok else None)
        return out


class Strong(Trigger):
    """The strong ISSf trigger of Theorem 1 (eq. ``correctrigger``).

    Fires when ``iota(|e|) = beta(h(x)) - alpha(h(x)) + sigma d``; needs the strong
    margin ``d > 0`` and ``beta >= alpha``. MIET ``tau = iota^{-1}(sigma d) / F``.

    Parameters
    ----------
    sigma : float
        In ``(0, 1]``.
    beta : ClassK or dict
        Tuning function, ``beta >= alpha`` (default: ``alpha``).
    """

    kind = "strong"
    guarantees_safety = True
    sampled_ok = True

    def __init__(
        self,
        sigma: float,
        beta: ClassK | dict | None = None,
        label: str | None = None,
        max_interval: float | None = None,
        sample_period: float | None = None,
    ):
        super().__init__(label, max_interval, sample_period)
        self.sigma = _check_sigma(sigma, True, True, self.kind)
        self.beta = None if beta is None else make_class_k(beta, where="beta")

    def _terms(self, ctx: TriggerContext, b: float | None):
        terms, bounds = [], []
        for bar, (alpha, iota, d) in zip(ctx.barriers, ctx.constants()):
            if b is not None:
                alpha_b, d_shift = superset_constants(alpha, b)
                bar, alpha, d = bar.shifted(b), alpha_b, d + d_shift
            beta = self.beta if self.beta is not None else alpha
            if self.beta is not None:
                check_beta_dominates(beta, alpha, key="beta")
            if not d > 0:
                raise ConfigError(
                    "the strong trigger needs the strong ISSf margin d > 0 (Theorem 1); "
                    f"got d = {d!r}: set issf.d > 0 or use the superset trigger",
                    key="issf.d",
                )
            terms.append((bar, alpha, beta, iota, self.sigma * d))
            bounds.append(miet_bound(iota, self.sigma, d, ctx.issf.F))
        miet = None if any(v is None for v in bounds) else min(bounds)
        return terms, miet

    def _monitor(self, ctx: TriggerContext) -> Monitor:
        terms, miet = self._terms(ctx, None)
        return _StrongMonitor(terms, self.sigma, miet, F=ctx.issf.F)

    def params(self) -> dict[str, Any]:
        out = {**super().params(), "sigma": self.sigma}
        if self.beta is not None:
            out["beta"] = self.beta.to_dict()
        return out


class Superset(Strong):
    """The superset trigger (Theorem 2, Corollary 1): the strong trigger for ``h_b = h + b``.

    ``alpha_b(r) = alpha(r - b) - alpha(-b)``, ``d_b = d - alpha(-b) > 0``; renders
    ``C_b = {h >= -b}`` safe with MIET ``iota^{-1}(sigma d_b) / F``. A larger ``b``
    gives a larger MIET and a larger safe set: the trade-off after Corollary 1.
    """

    kind = "superset"

    def __init__(
        self,
        sigma: float,
        b: float,
        beta: ClassK | dict | None = None,
        label: str | None = None,
        max_interval: float | None = None,
        sample_period: float | None = None,
    ):
        super().__init__(sigma, beta, label, max_interval, sample_period)
        if (
            isinstance(b, bool)
            or not isinstance(b, (int, float))
            or not (math.isfinite(b) and b > 0)
        ):
            raise ConfigError(f"b must be a positive number, got {b!r}", key="b")
        self.b = float(b)

    def _monitor(self, ctx: TriggerContext) -> Monitor:
        terms, miet = self._terms(ctx, self.b)
        return _StrongMonitor(terms, self.sigma, miet, F=ctx.issf.F)

    def params(self) -> dict[str, Any]:
        return {**super().params(), "b": self.b}


# ---------------------------------------------------------------------------- direct / self


class _DirectMonitor(Monitor):
    """``min_j dh_j(x)(f(x) + g(x)u_i) + beta_j(h_j(x)) - (1 - sigma) d_j``."""

    def __init__(self, system, terms, miet, lipschitz=None, F=None, ds=None, sigma=None):
        super().__init__()
        self.sigma = sigma
        self.system = system
        self.terms_spec = terms  # (barrier, beta, (1 - sigma) d)
        self.miet_bound = miet
        self.lipschitz = lipschitz
        self.F = F
        self.ds = list(ds) if ds is not None else [0.0] * len(terms)
        self.nterms = len(terms)

    def terms(self, X: np.ndarray) -> np.ndarray:
        from .vectorised import barrier_gradients, flow_batch

        X = np.asarray(X, dtype=float).reshape(-1, self.system.nstates)
        xdot = flow_batch(self.system, X, self.u_i)
        out = np.empty((X.shape[0], self.nterms))
        for j, (bar, beta, c) in enumerate(self.terms_spec):
            grad = barrier_gradients(bar, X)
            out[:, j] = np.einsum("ij,ij->i", grad, xdot) + beta(bar.values(X)) - c
        return out

    def term(self, X: np.ndarray, j: int) -> np.ndarray:
        from .vectorised import barrier_gradients, flow_batch

        X = np.asarray(X, dtype=float).reshape(-1, self.system.nstates)
        xdot = flow_batch(self.system, X, self.u_i)
        bar, beta, c = self.terms_spec[j]
        return np.einsum("ij,ij->i", barrier_gradients(bar, X), xdot) + beta(bar.values(X)) - c

    def rate_bounds(self) -> list[float | None]:
        if self.lipschitz is None or self.F is None:
            return [None] * self.nterms
        return [self.lipschitz * self.F] * self.nterms


class Direct(Trigger):
    """Watch the barrier derivative under the held input (beyond the paper).

    Fires when ``dh(x)(f(x) + g(x) u_i) = -beta(h(x)) + (1 - sigma) d``. While it
    has not fired, ``h' >= -beta(h) + (1 - sigma) d >= -beta(h)``: safe. At a reset
    the CBF-QP constraint gives a function value ``>= sigma d``; the function is
    Lipschitz with constant ``L`` in ``x`` and ``x`` moves at speed ``<= F``, so
    the MIET bound is ``sigma d / (L F)``. With a valid ``iota`` it never fires
    before the strong trigger from the same state.

    Parameters
    ----------
    sigma : float
        In ``(0, 1]``.
    beta : ClassK or dict, optional
        Default: ``alpha``.
    lipschitz : float, optional
        ``L``, Lipschitz constant of ``x -> dh(x)(f(x) + g(x)u) + beta(h(x))`` over the
        region and the inputs the filter can return; without it there is no MIET bound.
    greedy : float, optional
        ``w > 0``: the greedy co-designed input (:mod:`safefilter.region`): the QP
        objective gets ``-w c.u``, ``c`` the unit direction of ``Lgh`` of the row
        tightest at the nominal input, so the input enlarges the trigger's margin at
        the event (still the same QP). Needs a CBFQPFilter.
    """

    kind = "direct"
    guarantees_safety = True
    sampled_ok = True

    def __init__(
        self,
        sigma: float,
        beta: ClassK | dict | None = None,
        lipschitz: float | None = None,
        label: str | None = None,
        max_interval: float | None = None,
        sample_period: float | None = None,
        greedy: float | None = None,
    ):
        super().__init__(label, max_interval, sample_period)
        self.sigma = _check_sigma(sigma, True, True, self.kind)
        self.beta = None if beta is None else make_class_k(beta, where="beta")
        if lipschitz is not None and not (
            isinstance(lipschitz, (int, float)) and math.isfinite(lipschitz) and lipschitz > 0
        ):
            raise ConfigError(
                f"lipschitz must be a positive number, got {lipschitz!r}", key="lipschitz"
            )
        self.lipschitz = None if lipschitz is None else float(lipschitz)
        if greedy is not None and (
            isinstance(greedy, bool)
            or not isinstance(greedy, (int, float))
            or not (math.isfinite(greedy) and greedy > 0)
        ):
            raise ConfigError(f"greedy must be a positive number, got {greedy!r}", key="greedy")
        self.greedy = None if greedy is None else float(greedy)

    def wrap_controller(self, controller: Any, ctx: TriggerContext) -> Any:
        if self.greedy is None:
            return controller
        from .region import transformed_filter

        return transformed_filter(controller, greedy=self.greedy, who=f"greedy {self.kind} trigger")

    def _parts(self, ctx: TriggerContext):
        terms = []
        ds = []
        for bar, (alpha, _iota, d) in zip(ctx.barriers, ctx.constants(), strict=True):
            beta = self.beta if self.beta is not None else alpha
            if self.beta is not None:
                check_beta_dominates(beta, alpha, key="beta")
            terms.append((bar, beta, (1.0 - self.sigma) * d))
            ds.append(d)
        miet = None
        F = ctx.issf.F
        if self.lipschitz is not None and F is not None and min(ds) > 0:
            miet = self.sigma * min(ds) / (self.lipschitz * F)
        return terms, miet

    def _direct_monitor(self, ctx: TriggerContext) -> _DirectMonitor:
        terms, miet = self._parts(ctx)
        return _DirectMonitor(
            ctx.system,
            terms,
            miet,
            self.lipschitz,
            ctx.issf.F,
            [d for _a, _i, d in ctx.constants()],
            self.sigma,
        )

    def _monitor(self, ctx: TriggerContext) -> Monitor:
        return self._direct_monitor(ctx)

    def params(self) -> dict[str, Any]:
        out = {**super().params(), "sigma": self.sigma}
        if self.beta is not None:
            out["beta"] = self.beta.to_dict()
        if self.lipschitz is not None:
            out["lipschitz"] = self.lipschitz
        if getattr(self, "greedy", None) is not None:
            out["greedy"] = self.greedy
        return out


class _SelfMonitor(Monitor):
    monitored = False

    def __init__(
        self,
        direct: _DirectMonitor,
        lipschitz: float,
        F: float,
        miet: float | None,
        floor_value: float = 0.0,
    ):
        super().__init__()
        self.direct = direct
        self.rate = lipschitz * F
        self.miet_bound = miet
        self.floor_value = floor_value  # sigma min_j d_j: the direct function at x_i is >= this
        self.tau_i = 0.0
        self._next = math.inf

    def reset(self, t, x, u):
        super().reset(t, x, u)
        self.direct.reset(t, x, u)
        margin = self.direct.value(x)
        tau_i = max(margin, 0.0) / self.rate
        if self.miet_bound is not None and margin >= self.floor_value * (1.0 - 1e-9):
            # the QP row held at x_i (value >= sigma d up to round-off): the MIET applies.
            # A relaxed or held input (value < sigma d) gets only its own, shorter, interval.
            tau_i = max(tau_i, self.miet_bound)
        self.tau_i = tau_i
        self._next = t + tau_i

    def next_time(self) -> float:
        return self._next


class SelfTriggered(Direct):
    """Self-triggered rule built on the direct trigger's function (beyond the paper).

    At each solve the next one is scheduled at ``t_i + v(x_i) / (L F)`` where
    ``v`` is the direct trigger's function: it cannot reach 0 sooner because
    it is ``L``-Lipschitz and ``|x'| <= F``. No monitoring between solves; every
    interval is ``>= sigma d / (L F)`` (the direct MIET). Needs ``lipschitz``
    and ``issf.F``.
    """

    kind = "self"
    sampled_ok = False

    def _monitor(self, ctx: TriggerContext) -> Monitor:
        if self.lipschitz is None or ctx.issf.F is None:
            raise ConfigError(
                "the self-triggered rule needs the Lipschitz constant (lipschitz) and issf.F",
                key="lipschitz",
            )
        floor = self.sigma * min(d for _alpha, _iota, d in ctx.constants())
        direct = self._direct_monitor(ctx)
        return _SelfMonitor(direct, self.lipschitz, ctx.issf.F, direct.miet_bound, floor)


# ---------------------------------------------------------------------------- any_of


class _AnyOfMonitor(Monitor):
    def __init__(self, members: Sequence[Monitor]):
        super().__init__()
        self.members = list(members)
        self._watch = [m for m in self.members if m.monitored]
        self.monitored = bool(self._watch)
        bounds = [m.miet_bound for m in self.members]
        self.miet_bound = None if any(b is None for b in bounds) else min(bounds)
        self.nterms = sum(m.nterms for m in self._watch)

    def reset(self, t, x, u):
        super().reset(t, x, u)
        for m in self.members:
            m.reset(t, x, u)

    def terms(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        if not self._watch:
            return np.zeros((X.shape[0], 0))
        return np.concatenate([m.terms(X) for m in self._watch], axis=1)

    def term_keys(self) -> list[Any]:
        return [
            None if key is None else (k, key)
            for k, m in enumerate(self._watch)
            for key in m.term_keys()
        ]

    def term(self, X: np.ndarray, j: int) -> np.ndarray:
        for m in self._watch:
            if j < m.nterms:
                return m.term(X, j)
            j -= m.nterms
        raise IndexError("trigger term index out of range")

    def rate_bounds(self) -> list[float | None]:
        return [r for m in self._watch for r in m.rate_bounds()]

    def next_time(self):
        return min(m.next_time() for m in self.members)

    def _due(self, t: float) -> list[Monitor]:
        tol = SCHEDULE_TOL * max(1.0, abs(t))
        return [m for m in self.members if m.next_time() <= t + tol]

    def check(self, t: float, x: np.ndarray) -> bool:
        return any(m.check(t, x) for m in self._due(t))

    def skip(self, t: float) -> None:
        for m in self._due(t):
            m.skip(t)

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for m in self.members:
            for k, v in m.stats().items():
                out[k] = out.get(k, 0) + v if isinstance(v, (int, float)) else v
        return out


class AnyOf(Trigger):
    """Fire when any member fires. The MIET bound is the smallest of the members' bounds."""

    kind = "any_of"

    def __init__(self, members: Sequence[Trigger], label: str | None = None, max_interval=None):
        super().__init__(label, max_interval)
        self.members = list(members)
        if not self.members:
            raise ConfigError("any_of needs at least one member", key="members")
        self.guarantees_safety = any(m.guarantees_safety for m in self.members)

    def _monitor(self, ctx: TriggerContext) -> Monitor:
        return _AnyOfMonitor([m.monitor(ctx) for m in self.members])

    def wrap_controller(self, controller: Any, ctx: TriggerContext) -> Any:
        """Each member's transform in turn (region tightenings add up)."""
        for m in self.members:
            controller = m.wrap_controller(controller, ctx)
        return controller

    def miet(self, ctx: TriggerContext) -> float | None:
        """The smallest of the members' bounds (and ``max_interval``), without a controller."""
        bounds = [m.miet(ctx) for m in self.members]
        if self.max_interval is not None:
            bounds.append(self.max_interval)
        return None if any(b is None for b in bounds) else min(bounds)

    def params(self) -> dict[str, Any]:
        return {**super().params(), "members": [m.params() for m in self.members]}


TRIGGER_TYPES: dict[str, type[Trigger]] = {
    "periodic": Periodic,
    "naive": Naive,
    "strong": Strong,
    "superset": Superset,
    "direct": Direct,
    "self": SelfTriggered,
    "any_of": AnyOf,
}

# Region and Drift are defined on top of the classes above, in region.py, which registers
# them here (this module's names and TRIGGER_TYPES) at its end. When region.py is imported
# first it is mid-import now, and registers them once its classes exist.
if f"{__package__}.region" not in sys.modules:
    from .region import Drift, Region  # noqa: E402, F401


def make_trigger(spec: dict[str, Any] | Trigger) -> Trigger:
    """Build a trigger from its experiment-file form (``{type: strong, sigma: 0.5, ...}``)."""
    if isinstance(spec, Trigger):
        return spec
    spec = dict(spec)
    kind = spec.pop("type", None)
    if kind not in TRIGGER_TYPES:
        raise ConfigError(
            f"unknown trigger type {kind!r}; choose one of {', '.join(TRIGGER_TYPES)}", key="type"
        )
    if kind == "any_of":
        spec["members"] = [make_trigger(m) for m in spec.get("members", [])]
    if kind == "region" and "shape" in spec and spec["shape"] is None:
        # (None is the Python default; a file names its shape, as the YAML schema says)
        raise ConfigError("shape must be one of 'ball', 'box', got None", key="shape")
    return TRIGGER_TYPES[kind](**spec)


def default_beta() -> ClassK:
    """``beta = alpha`` is the default; this is the linear unit gain for reference."""
    return Linear(1.0)

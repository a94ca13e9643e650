"""Region-based event triggering, a performance-aware drift trigger, greedy inputs.

Region trigger (Xiao, Belta and Cassandras, arXiv 2103.15874)
-------------------------------------------------------------
At an event ``(t_i, x_i)`` the filter solves the CBF-QP *tightened* so that its
constraint holds on the whole region ``B_i`` around ``x_i``, and the next event is the
first time the state leaves ``B_i``. Two shapes:

- ``shape="ball"`` (default): ``B_i = {x : |x - x_i|_2 <= r}``. One trigger term
  ``r - |x - x_i|_2``, its rate is at most ``|x'|_2 <= F``, so every interval is at
  least ``r / F``. The error in ``B_i`` is ``|e|_2 <= r``: rows tightened by ``iota_j(r)``.
- ``shape="box"``: ``B_i = {x : |x - x_i|_inf <= r}``, the cube of half-width ``r``.
  One term per coordinate, ``r - |x_k - x_i,k|`` (``n`` terms, watched each on its
  own, so the simulator locates the exit through the face that is crossed, not a
  kink of a maximum); the rate of term ``k`` is at most ``|x'_k| <= |x'|_inf <=
  |x'|_2 <= F``. The error in ``B_i`` is ``|e|_2 <= sqrt(n) |e|_inf <= r sqrt(n)``, with
  equality at the corners ``x_i + r (+-1, ..., +-1)``, which belong to ``B_i``; ``iota_j``
  is a modulus of continuity in the Euclidean norm, so ``iota_j(r sqrt(n))`` is the
  smallest tightening the constants allow (a sharper one would need per-coordinate
  Lipschitz constants ``L_k``, giving ``r sum_k L_k``, which :class:`ISSfConstants`
  does not carry): rows tightened by ``iota_j(r sqrt(n))``. The MIET bound reported is
  ``r / F``: the exact argument gives ``r / F_inf`` with ``F_inf >= |x'|_inf``, and
  ``F_inf <= F`` always, so ``r / F`` is valid and at most ``sqrt(n)`` times
  conservative (on the single integrator with ``|u_k| <= 1``, ``F_inf = 1`` and
  ``F = sqrt(2)``); ``F`` is the one speed bound the constants carry and the audit
  checks. The box contains the ball of the same ``r`` (and is contained in the ball of
  radius ``r sqrt(n)``): longer holds for a ``sqrt(n)`` times larger tightening.

Below, ``r_e`` is the bound on ``|e|_2`` in the region: ``r`` for the ball,
``r sqrt(n)`` for the box.

**Tightening.** Write ``phi_j(x, u) = Lfh_j(x) + Lgh_j(x) u + alpha_j(h_j(x))``. The
ISSf constants' error gain ``iota_j`` is, by its derivation (``safefilter.issf``,
DESIGN section 2), a modulus of continuity of ``phi_j`` in ``x``, uniform over the
inputs the filter can return and over the region ``R`` of the constants:
``|phi_j(x, u) - phi_j(y, u)| <= iota_j(|x - y|)``; for ``iota_j(s) = L_iota s`` with
``L_iota >= L(Lfh) + L(Lgh) max|u| + L(alpha) L(h)`` this is the triangle inequality.
The tightened QP at ``x_i`` is the CBF-QP with margin ``d + iota_j(r_e)`` on row ``j``::

    Lfh_j(x_i) + Lgh_j(x_i) u >= -alpha_j(h_j(x_i)) + d + iota_j(r_e).

*Claim:* if ``u_i`` satisfies it, then for every ``x`` in ``B_i`` (with the segment
``[x_i, x]`` inside ``R``: true for a convex ``R`` that contains both ends, which the
audit's ``region`` check verifies at the visited states)
``dh_j(x)(f(x) + g(x) u_i) >= -alpha_j(h_j(x)) + d``.
*Proof:* ``phi_j(x, u_i) >= phi_j(x_i, u_i) - iota_j(|x - x_i|_2) >= d + iota_j(r_e) -
iota_j(r_e) = d``, because ``iota_j`` is increasing and ``|x - x_i|_2 <= r_e`` in
``B_i``. So along the hold, while the state is in ``B_i``, ``h_j' >= -alpha_j(h_j) + d
>= -alpha_j(h_j)`` and ``h_j`` cannot cross 0 (comparison lemma); the trigger resets
before the state leaves ``B_i``. Safety holds by construction, with no monitoring of
``h``, and the MIET is ``r / F`` (``|x(t) - x_i|_inf <= |x(t) - x_i|_2 <= F (t -
t_i)``). The price: the tightened QP is more conservative (it keeps ``phi_j >= d +
iota_j(r_e)`` at the samples) and may be infeasible near the boundary of ``C`` when
``iota_j(r_e)`` exceeds what the input box can supply. The simulator's audit checks the
hypotheses along the run: ``|x'| <= F``, that the state stayed in ``B_i`` (``ball``:
``|x - x_i|_2 <= r``; ``box``: ``|x - x_i|_inf <= r``), and the ISSf-style inequality
with margin ``d + iota_j(r_e)`` at the actual error (``phi_j(x, u_i) >= d + iota_j(r_e)
- iota_j(|e|_2)``), which is the premise of the proof.

:class:`Region` carries a *controller transform*: :meth:`Region.wrap_controller`
returns a copy of the :class:`~safefilter.filter.CBFQPFilter` whose rows are
tightened by ``iota_j(r_e)``; :func:`~safefilter.simulate.simulate` and
:class:`~safefilter.runtime.EventTriggeredController` apply it (every trigger has the
hook; it is the identity for the others).

Drift trigger (performance-aware)
---------------------------------
Fires when the held input has drifted from what the filter would return now:
``|u_i - k(x)| >= eps`` (absolute), or ``>= max(eps |u_i|, floor)`` (relative).
It keeps the nominal controller from being starved by a trigger that only watches
safety (the direct trigger can hold one input for seconds); combine it with a safe
trigger through ``any_of`` (firing early never hurts a safety guarantee: each event
re-solves the QP). Its term needs ``k(x)``, a QP solve, at the monitored state. Two
modes, chosen by ``check_period``:

- ``check_period = T_c`` (recommended): a *scheduled* check at ``t_i + k T_c``, one
  filter evaluation per check, like a real loop that runs the filter at its own rate
  and decides whether to apply the new input. Cheap and predictable (``t_final / T_c``
  evaluations at most); events only at checks, so its MIET is ``T_c``.
- ``check_period = None``: monitored continuously like every other term (root-found
  event times), at the cost of one QP per monitor sample (tens per integration step
  plus refinements); no rate bound, so no certificate between samples and no MIET.

Filter evaluations made by the drift trigger are not solves (no input is applied);
``SimulationResult.monitoring["trigger"]["drift_evaluations"]`` counts them.

Greedy co-designed input (direct / self-triggered)
--------------------------------------------------
``Direct(..., greedy=w)``: among inputs that satisfy the CBF constraint, prefer one
that enlarges the direct trigger's margin at the event, ``v(u) = Lfh + Lgh u +
beta(h) - (1 - sigma) d``, the quantity that sets the self-triggered interval
``v(x_i) / (L F)`` and the time to the direct trigger's event. ``v`` is affine in
``u``, so adding ``-w c^T u`` to the objective, ``c = Lgh_*^T / |Lgh_*|`` for the
row ``*`` that is tightest at the nominal input, keeps the same QP (same ``P``, same
rows: the closed form still applies); it is the CBF-QP with the nominal shifted by
``w W^{-1} c``, ``w`` in input units. The guaranteed MIET ``sigma d / (L F)`` does not
change; the actual intervals grow.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from .errors import ConfigError, InfeasibleError
from .filter import CBFQPFilter, Controller
from .qp import QPProblem
from .triggers import Monitor, Trigger, TriggerContext, advance_schedule

__all__ = ["Region", "Drift", "transformed_filter", "TransformedFilter", "REGION_SHAPES"]


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not (
        isinstance(value, (int, float, np.integer, np.floating))
        and math.isfinite(value)
        and value > 0
    ):
        raise ConfigError(f"{name} must be a positive number, got {value!r}", key=name)
    return float(value)


# ---------------------------------------------------------------------------- the filter transform


class TransformedFilter(CBFQPFilter):
    """A CBF-QP filter with rows tightened per barrier and an optional greedy term.

    Not built directly: :func:`transformed_filter` makes one from an existing filter.

    Attributes
    ----------
    tightening : ndarray, shape (nbarriers,)
        Added to the margin of each row (``iota_j(r)`` for the region trigger).
    greedy : float
        ``w >= 0`` of the greedy linear term (see the module docstring).
    """

    tightening: np.ndarray
    greedy: float

    def constraints(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        G, hv = super().constraints(x)
        return G, hv - self.tightening

    def problem(self, x: np.ndarray):
        prob, un = super().problem(x)
        if self.greedy > 0 and prob.G is not None:
            G = prob.G
            # the row tightest at the nominal input: smallest h_j - G_j un
            j = int(np.argmin(prob.h - G @ un))
            norm = float(np.linalg.norm(G[j]))
            if norm > 0:
                q = prob.q + self.greedy * (G[j] / norm)  # -w c.u with c = -G_j / |G_j|
                prob = QPProblem.trusted(prob.P, q, G, prob.h, prob.lb, prob.ub, finite=True)
        return prob, un


_CLASSES: dict[type, type] = {}


def transformed_filter(
    controller: Controller, tightening: Any = 0.0, greedy: float = 0.0, who: str = "trigger"
) -> TransformedFilter:
    """A copy of ``controller`` (a CBFQPFilter) with ``tightening`` and ``greedy`` added.

    Tightenings add up when transforms are composed (two region members of an
    ``any_of``): the constraint then holds on both balls. The copy has its own QP
    workspace (:meth:`CBFQPFilter.with_margin`).
    """
    if not isinstance(controller, CBFQPFilter):
        raise ConfigError(
            f"the {who} transforms the CBF-QP filter, so it needs a CBFQPFilter "
            f"controller, got {type(controller).__name__}",
            key="controller",
        )
    new = controller.with_margin(controller.margin)
    if not isinstance(new, TransformedFilter):
        base = type(new)
        cls = _CLASSES.get(base)
        if cls is None:
            cls = type(f"Transformed{base.__name__}", (TransformedFilter, base), {})
            _CLASSES[base] = cls
        new.__class__ = cls
        new.tightening = np.zeros(len(new.barriers))
        new.greedy = 0.0
    t = np.broadcast_to(np.asarray(tightening, dtype=float), (len(new.barriers),))
    new.tightening = new.tightening + t
    new.greedy = float(new.greedy) + float(greedy)
    return new


# ---------------------------------------------------------------------------- region


class _RegionMonitor(Monitor):
    """Exit from the region around ``x_i``; every term's rate is ``<= F``.

    ``shape="ball"``: one term ``r - |x - x_i|_2``. ``shape="box"``: ``n`` terms
    ``r - |x_k - x_i,k|``, one per coordinate (see the module docstring).
    """

    def __init__(
        self,
        radius: float,
        F: float | None,
        checks: list,
        tightening: list[float],
        shape: str = "ball",
        nstates: int = 1,
    ):
        super().__init__()
        self.radius = radius
        self.shape = shape
        self.F = F
        self.checks = checks  # (barrier, alpha, iota, d + iota(r_e)) for the audit
        self.tightening = tightening
        self.miet_bound = None if F is None else radius / F
        self.nterms = nstates if shape == "box" else 1

    def terms(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        D = X - np.asarray(self.x_i, dtype=float)[None, :]
        if self.shape == "box":
            return self.radius - np.abs(D)
        return (self.radius - np.sqrt(np.einsum("ij,ij->i", D, D)))[:, None]

    def rate_bounds(self) -> list[float | None]:
        return [self.F] * self.nterms


#: the region shapes of :class:`Region`
REGION_SHAPES = ("ball", "box")


class Region(Trigger):
    """Region-based event triggering (Xiao, Belta and Cassandras): tightened QP, exit from a region.

    The filter at each event solves the CBF-QP with margin ``d + iota_j(r_e)`` on row
    ``j``, so the CBF condition holds on the region of radius ``r`` around the event
    state (a Euclidean ball, or a box ``|x - x_i|_inf <= r``); the next event is when
    the state leaves it. Safe by construction; MIET ``r / F``. ``r_e`` bounds the
    Euclidean error in the region: ``r`` for the ball, ``r sqrt(n)`` for the box (the
    box's corners; the argument is in :mod:`safefilter.region`). Its terms are
    generated code on the fast path (expression systems and barriers,
    :mod:`safefilter.codegen`), numpy otherwise.

    Parameters
    ----------
    radius : float
        ``r > 0`` (state units): the ball's radius or the box's half-width. Larger:
        fewer events, a more conservative (possibly infeasible) tightened QP.
    label, max_interval
        As for every trigger (:class:`~safefilter.triggers.Trigger`).
    shape : {"ball", "box"}, keyword-only
        ``"ball"`` (default): ``|x - x_i|_2 <= r``, one trigger term, tightening ``iota_j(r)``.
        ``"box"``: ``|x - x_i|_inf <= r``, one term per state coordinate ``(n,)``,
        tightening ``iota_j(r sqrt(n))``.
    """

    kind = "region"
    guarantees_safety = True

    def __init__(
        self,
        radius: float,
        *args: Any,
        label: str | None = None,
        max_interval: float | None = None,
        shape: str | None = None,
    ):
        # Region(radius, label, max_interval) as every trigger; the positional form is read
        # here so that Region(r, "box") (a shape where the label goes) can be told from
        # Region(r, label="box")
        if len(args) > 2:
            raise TypeError(f"Region takes at most 3 positional arguments, got {1 + len(args)}")
        if args:
            if label is not None or (len(args) == 2 and max_interval is not None):
                raise TypeError("Region: label or max_interval given twice")
            if shape is None and isinstance(args[0], str) and args[0] in REGION_SHAPES:
                raise ConfigError(
                    f"Region(radius, {args[0]!r}): the second argument is the label, as for "
                    f"every trigger; the shape is a keyword: Region(radius, shape={args[0]!r})",
                    key="shape",
                )
            label = args[0]
            if len(args) == 2:
                max_interval = args[1]
        if shape is None:
            shape = "ball"
        super().__init__(label, max_interval)
        self.radius = _positive("radius", radius)
        if not isinstance(shape, str) or shape not in REGION_SHAPES:
            raise ConfigError(
                f"shape must be one of {', '.join(map(repr, REGION_SHAPES))}, got {shape!r}",
                key="shape",
            )
        self.shape = shape

    def error_radius(self, nstates: int) -> float:
        """``r_e``: the largest ``|x - x_i|_2`` in the region (``r``, or ``r sqrt(n)``)."""
        return self.radius * math.sqrt(nstates) if self.shape == "box" else self.radius

    def _tightening(self, ctx: TriggerContext) -> list[float]:
        re_ = self.error_radius(ctx.system.nstates)
        return [float(iota(re_)) for _alpha, iota, _d in ctx.constants()]

    def _monitor(self, ctx: TriggerContext) -> Monitor:
        tight = self._tightening(ctx)
        checks = [
            (bar, alpha, iota, d + t)
            for bar, (alpha, iota, d), t in zip(ctx.barriers, ctx.constants(), tight)
        ]
        return _RegionMonitor(
            self.radius, ctx.issf.F, checks, tight, self.shape, ctx.system.nstates
        )

    def wrap_controller(self, controller: Controller, ctx: TriggerContext) -> Controller:
        tight = self._tightening(ctx)
        nb = len(getattr(controller, "barriers", []))
        if nb != len(tight):  # the trigger watches other barriers than the QP rows
            tight = [max(tight)] * nb if tight else 0.0
        return transformed_filter(controller, tight, who="region trigger")

    def params(self) -> dict[str, Any]:
        out = {**super().params(), "radius": self.radius}
        if self.shape != "ball":  # the default is left out (the records of ball runs unchanged)
            out["shape"] = self.shape
        return out


# ---------------------------------------------------------------------------- drift


class _DriftBase(Monitor):
    def __init__(self, controller: Controller, epsilon: float, relative: bool, floor: float):
        super().__init__()
        self.controller = controller
        self.epsilon = epsilon
        self.relative = relative
        self.floor = floor
        self.threshold = epsilon
        self.evaluations = 0
        self.failed = 0

    def reset(self, t: float, x: np.ndarray, u: np.ndarray) -> None:
        super().reset(t, x, u)
        if self.relative:
            self.threshold = max(self.epsilon * float(np.linalg.norm(u)), self.floor)
        else:
            self.threshold = self.epsilon

    def _drift(self, x: np.ndarray) -> float:
        """``|u_i - k(x)|``; ``inf`` where the filter has no input (then fire)."""
        self.evaluations += 1
        try:
            res = self.controller.solve(np.asarray(x, dtype=float), None)
        except (InfeasibleError, ConfigError):
            self.failed += 1
            return math.inf
        if not res.ok:
            self.failed += 1
            return math.inf
        return float(np.linalg.norm(np.asarray(res.u, dtype=float) - self.u_i))

    def stats(self) -> dict[str, Any]:
        return {"drift_evaluations": self.evaluations, "drift_failed_evaluations": self.failed}


class _DriftMonitor(_DriftBase):
    """Continuous: ``threshold - |u_i - k(x)|`` (one QP per sample)."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.nterms = 1

    def terms(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        out = np.empty((X.shape[0], 1))
        if self.threshold <= 0:  # a held zero input has no relative scale: inactive
            out[:] = 1.0
            return out
        for i, x in enumerate(X):
            d = self._drift(x)
            out[i, 0] = self.threshold - d if math.isfinite(d) else -self.threshold
        return out


class _DriftCheckMonitor(_DriftBase):
    """Scheduled: at ``t_i + k T_c`` fire when ``|u_i - k(x)| >= threshold``."""

    monitored = False
    nterms = 0

    def __init__(self, *args, period: float) -> None:
        super().__init__(*args)
        self.period = period
        self.miet_bound = period
        self._next = period

    def reset(self, t: float, x: np.ndarray, u: np.ndarray) -> None:
        super().reset(t, x, u)
        self._next = t + self.period

    def next_time(self) -> float:
        return self._next

    def check(self, t: float, x: np.ndarray) -> bool:
        if self.threshold <= 0:
            return False
        return self._drift(x) >= self.threshold

    def skip(self, t: float) -> None:
        self._next = advance_schedule(self._next, t, self.period)


class Drift(Trigger):
    """Performance-aware trigger: fire when ``|u_i - k(x)|`` exceeds a threshold.

    See the module docstring. No safety guarantee of its own: combine it with a safe
    trigger, ``AnyOf([Direct(...), Drift(0.1, check_period=0.01)])``.

    Parameters
    ----------
    epsilon : float
        Threshold (input units), or a fraction of ``|u_i|`` with ``relative=True``.
    relative : bool
        Threshold ``max(epsilon |u_i|, floor)``.
    floor : float
        Absolute lower limit of the relative threshold (``>= 0``); with ``floor = 0`` a
        held zero input makes the drift trigger inactive until the next event.
    check_period : float, optional
        ``T_c``: check at ``t_i + k T_c`` (one filter evaluation each, MIET ``T_c``).
        ``None``: monitor continuously (one filter evaluation per monitor sample).
    """

    kind = "drift"
    guarantees_safety = False
    needs_controller: ClassVar[bool] = True

    def __init__(
        self,
        epsilon: float,
        relative: bool = False,
        floor: float = 0.0,
        check_period: float | None = None,
        label: str | None = None,
        max_interval: float | None = None,
    ):
        super().__init__(label, max_interval)
        self.epsilon = _positive("epsilon", epsilon)
        if not isinstance(relative, (bool, np.bool_)):
            raise ConfigError(f"relative must be true or false, got {relative!r}", key="relative")
        self.relative = bool(relative)
        if isinstance(floor, bool) or not (
            isinstance(floor, (int, float)) and math.isfinite(floor) and floor >= 0
        ):
            raise ConfigError(f"floor must be a number >= 0, got {floor!r}", key="floor")
        self.floor = float(floor)
        self.check_period = (
            None if check_period is None else _positive("check_period", check_period)
        )

    def miet(self, ctx: TriggerContext) -> float | None:
        mi = self.max_interval
        if self.check_period is None:
            return None
        return self.check_period if mi is None else min(self.check_period, mi)

    def _monitor(self, ctx: TriggerContext) -> Monitor:
        ctrl = ctx.controller
        if ctrl is None:
            raise ConfigError(
                "the drift trigger evaluates the filter at the monitored state: it needs the "
                "controller (simulate() and EventTriggeredController supply it)",
                key="controller",
            )
        if isinstance(ctrl, CBFQPFilter):
            ctrl = ctrl.with_margin(ctrl.margin)  # its own QP workspace
        args = (ctrl, self.epsilon, self.relative, self.floor)
        if self.check_period is None:
            return _DriftMonitor(*args)
        return _DriftCheckMonitor(*args, period=self.check_period)

    def params(self) -> dict[str, Any]:
        out = {**super().params(), "epsilon": self.epsilon, "relative": self.relative}
        if self.floor:
            out["floor"] = self.floor
        if self.check_period is not None:
            out["check_period"] = self.check_period
        return out


# registered in safefilter.triggers (see the import at the end of that module)
from . import triggers as _triggers  # noqa: E402

_triggers.Region = Region  # type: ignore[attr-defined]
_triggers.Drift = Drift  # type: ignore[attr-defined]
_triggers.TRIGGER_TYPES["region"] = Region
_triggers.TRIGGER_TYPES["drift"] = Drift

"""The audit of a guarantee's hypotheses along a run.

A trigger's guarantee (safety, and the MIET bound) is a theorem with hypotheses: the
constants ``F``, ``iota``, ``d`` and the direct trigger's Lipschitz constant ``L`` are
the user's claims over a region. The audit records, at the *audit points* (below),
what the run observed against what the theorem assumed:

- ``speed``: ``|f(x) + g(x) u_i|`` against ``F`` (Assumption 3 of Theorem 1);
- ``issf``: the ISSf-BF inequality ``dh(x)(f(x) + g(x) u_i) >= -alpha(h(x)) + d -
  iota(|e|)`` with the actual error ``e = x_i - x`` (for the naive, strong and
  superset triggers; the superset's on ``h_b``, ``alpha_b``, ``d_b``): the worst
  ratio of what the inequality needs, ``-alpha(h) + d - dh x'``, to what
  ``iota(|e|)`` supplies, and the largest excess;
- ``lipschitz``: for the direct and self-triggered rules, the growth
  ``|v(x_b) - v(x_a)| / |x_b - x_a|`` of the direct function ``v`` between
  consecutive audit points of one interval, against ``L``;
- ``region``: whether the state stayed in the region the constants were derived on,
  when one is declared (built-in systems declare theirs);
- ``inputs``: events whose input does not satisfy the CBF-QP constraint (relaxed,
  held), where the theorems' premise fails at ``e = 0``;
- ``ball`` / ``box``: for the region trigger, ``|x - x_i|_2 <= r`` (ball) or
  ``|x - x_i|_inf <= r`` (box) at every audit point (the state is reset before it
  leaves the region); its ``issf`` check uses the margin ``d + iota(r_e)`` of the
  tightened QP (``phi(x, u_i) >= d + iota(r_e) - iota(|e|_2)``, ``r_e = r`` for the
  ball and ``r sqrt(n)`` for the box: the premise of :mod:`safefilter.region`'s
  proof), and ``speed`` its ``F``.

The audit points are the stored trajectory points (step midpoints and ends, events;
on very long runs the decimated subset) and both sides of every event; the checks run
once, vectorised, after the run, so they cost the event loop nothing.

``assumptions = {"held": bool | None, "checked": [...], "observed": {...},
"first_violation": {"t", "what", "by"} | None}``; ``held`` is ``None`` when the
trigger has no guarantee (nothing to check).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from .. import triggers as tr
from ..vectorised import barrier_gradients, flow_batch

__all__ = ["Audit"]

#: relative tolerance of the inequality checks (QP solutions are accurate to ~1e-7)
TOL = 1e-6
#: points checked at once: about this many floats of state (at least 4096 points)
_CHUNK_FLOATS = 1 << 20


def _members(mon: tr.Monitor) -> list[tr.Monitor]:
    from ..sampled import SampledMonitor

    if isinstance(mon, tr._AnyOfMonitor):
        return [x for m in mon.members for x in _members(m)]
    if isinstance(mon, SampledMonitor):
        return _members(mon.inner)  # the same hypotheses, checked at samples
    return [mon]


class Audit:
    """Collects audit points during a run and checks them in vectorised chunks.

    Parameters
    ----------
    mon : Monitor
        The trigger bound to the loop.
    system : ControlAffineSystem
        The plant (``x' = f(x) + g(x) u_i`` at the audit points, in one batch).
    region : callable, optional
        ``X (N, n) -> bool (N,)``: inside the region of the constants.
    region_name : str, optional
        How the region is described in messages.
    """

    def __init__(
        self,
        mon: tr.Monitor,
        system: Any,
        region: Callable[[np.ndarray], np.ndarray] | None = None,
        region_name: str | None = None,
    ) -> None:
        self.system = system
        self.n = system.nstates
        self.region = region
        self.region_name = region_name or "the region of the constants"
        self.speed_F: float | None = None
        self.issf: list[tuple[Any, Any, Any, float]] = []  # (bar, alpha, iota, d)
        self.direct: list[tuple[Any, Any, float, float]] = []  # (bar, beta, c, L)
        self.radius: float | None = None  # region trigger: the ball
        self.box_radius: float | None = None  # region trigger: the box
        self.guarded = False
        from ..region import _RegionMonitor

        for m in _members(mon):
            if isinstance(m, tr._SelfMonitor):
                m = m.direct
            if isinstance(m, tr._NaiveMonitor):
                self.guarded = True
                for (bar, alpha, iota), d in zip(m.terms_spec, m.ds):
                    self.issf.append((bar, alpha, iota, d))
                self._take_F(m.F)
            elif isinstance(m, tr._StrongMonitor):
                self.guarded = True
                for (bar, alpha, _beta, iota, _sd), d in zip(m.terms_spec, m.ds):
                    self.issf.append((bar, alpha, iota, d))
                self._take_F(m.F)
            elif isinstance(m, _RegionMonitor):
                self.guarded = True
                self.issf += list(m.checks)
                if m.shape == "box":
                    b = self.box_radius
                    self.box_radius = m.radius if b is None else min(b, m.radius)
                else:
                    self.radius = m.radius if self.radius is None else min(self.radius, m.radius)
                self._take_F(m.F)
            elif isinstance(m, tr._DirectMonitor):
                self.guarded = True
                if m.lipschitz is not None:
                    for bar, beta, c in m.terms_spec:
                        self.direct.append((bar, beta, c, m.lipschitz))
                self._take_F(m.F)
        self._rows: Any = []  # rows t, x.., k
        self._ev_x: Any = []
        self._ev_u: Any = []
        self._prev: np.ndarray | None = None  # last row of the previous chunk
        self.obs: dict[str, Any] = {"points": 0}
        self.first: dict[str, Any] | None = None
        self.bad_inputs: list[tuple[float, str]] = []

    def _take_F(self, F: float | None) -> None:
        if F is not None:
            self.speed_F = F if self.speed_F is None else min(self.speed_F, F)

    @property
    def active(self) -> bool:
        return self.guarded or self.region is not None

    # ------------------------------------------------------------------ feeding
    def check_run(
        self,
        T: np.ndarray,
        X: np.ndarray,
        event_times: np.ndarray,
        event_states: np.ndarray,
        inputs: np.ndarray,
        statuses: list[str],
    ) -> None:
        """Audit a finished run at its stored trajectory points and events (vectorised).

        Each point is checked against the input held on its interval (``x_i``, ``u_i``);
        a point at an event time ``t_{i+1}`` is checked twice: at the end of interval
        ``i`` (the largest error of that hold) and at the start of interval ``i + 1``.
        """
        if not self.active or event_times.size == 0:
            return
        # (arrays, indexed by interval in each chunk)
        self._ev_x = np.asarray(event_states, dtype=float).reshape(-1, self.n)
        self._ev_u = np.asarray(inputs, dtype=float).reshape(event_times.size, -1)
        good = ("solved", "nominal", "closed_form")
        if self.guarded and not set(statuses) <= set(good):
            for t, st in zip(event_times.tolist(), statuses):
                if st not in good:
                    self.bad_inputs.append((t, st))
        T = np.asarray(T, dtype=float)
        X = np.asarray(X, dtype=float).reshape(T.size, self.n)
        K = np.searchsorted(event_times, T, side="right") - 1
        if K.size and K[0] < 0:  # (points before the first event: none in a run)
            ok = K >= 0
            T, X, K = T[ok], X[ok], K[ok]
        # (the points at t_1, t_2, ...: T and the event times are both sorted)
        later = event_times[1:]
        j = np.searchsorted(later, T)
        at_event = (j < later.size) & (K >= 1)
        at_event[at_event] = later[j[at_event]] == T[at_event]
        T = np.concatenate([T, T[at_event], event_times])
        X = np.vstack([X, X[at_event], event_states])
        K = np.concatenate([K, K[at_event] - 1, np.arange(event_times.size)])
        order = np.lexsort((T, K))
        T, X, K = T[order], X[order], K[order]
        chunk = max(4096, _CHUNK_FLOATS // (self.n + 2))
        for lo in range(0, T.size, chunk):
            sl = slice(lo, lo + chunk)
            self._check(T[sl], X[sl], K[sl])

    # ------------------------------------------------------------------ checking
    def _violation(self, t: float, what: str, by: float) -> None:
        if self.first is None or t < self.first["t"]:
            self.first = {"t": float(t), "what": what, "by": float(by)}

    def flush(self) -> None:
        """Check the collected points (vectorised)."""
        if len(self._rows) == 0:
            return
        R = np.asarray(self._rows, dtype=float)
        self._rows = []
        n = self.n
        self._check(R[:, 0], R[:, 1 : 1 + n], R[:, -1].astype(int))

    def _check(self, T: np.ndarray, X: np.ndarray, K: np.ndarray) -> None:
        """Check the points ``(T (N,), X (N, n))`` held on intervals ``K (N,)`` (ints)."""
        if not np.isfinite(X).all():
            ok = np.isfinite(X).all(axis=1)
            T, X, K = T[ok], X[ok], K[ok]
        if not T.size:
            return
        with np.errstate(all="ignore"):
            XD = flow_batch(self.system, X, np.asarray(self._ev_u)[K])
        if not np.isfinite(XD).all():
            ok = np.isfinite(XD).all(axis=1)
            T, X, K, XD = T[ok], X[ok], K[ok], XD[ok]
        if not T.size:
            return
        self.obs["points"] += int(T.size)
        speed = np.sqrt(np.einsum("ij,ij->i", XD, XD))
        j = int(np.argmax(speed))
        if speed[j] > self.obs.get("speed_max", -1.0):
            self.obs["speed_max"] = float(speed[j])
            self.obs["speed_max_t"] = float(T[j])
        if self.speed_F is not None:
            over = np.nonzero(speed > self.speed_F * (1 + TOL))[0]
            if over.size:
                i = over[0]
                self._violation(
                    T[i],
                    f"|f + g u| = {speed[i]:.6g} > F = {self.speed_F:.6g}",
                    speed[i] - self.speed_F,
                )
        if self.issf or self.radius is not None or self.box_radius is not None:
            Xi = np.asarray(self._ev_x)[K]
            D = Xi - X
            e = np.sqrt(np.einsum("ij,ij->i", D, D))
        if self.box_radius is not None:
            r = self.box_radius
            einf = np.max(np.abs(D), axis=1)
            i = int(np.argmax(einf))
            if einf[i] > self.obs.get("box_e_max", -1.0):
                self.obs["box_e_max"] = float(einf[i])
            out = np.nonzero(einf > r * (1 + TOL) + 1e-12)[0]
            if out.size:
                i = out[0]
                self._violation(
                    T[i], f"|x - x_i|_inf = {einf[i]:.6g} > box radius {r:.6g}", einf[i] - r
                )
        if self.radius is not None:
            r = self.radius
            i = int(np.argmax(e))
            if e[i] > self.obs.get("ball_e_max", -1.0):
                self.obs["ball_e_max"] = float(e[i])
            out = np.nonzero(e > r * (1 + TOL) + 1e-12)[0]
            if out.size:
                i = out[0]
                self._violation(T[i], f"|x - x_i| = {e[i]:.6g} > radius {r:.6g}", e[i] - r)
        if self.issf:
            worst_ratio = self.obs.get("issf_worst_ratio", 0.0)
            worst_excess = self.obs.get("issf_max_excess", -math.inf)
            for bar, alpha, iota, d in self.issf:
                hv = bar.values(X)
                dh = np.einsum("ij,ij->i", barrier_gradients(bar, X), XD)
                a = np.asarray(alpha(hv), dtype=float)
                need = -a + d - dh
                supply = np.asarray(iota(e), dtype=float)
                excess = need - supply
                tol = TOL * (1.0 + np.abs(a) + d + np.abs(dh))
                i = int(np.argmax(excess))
                if excess[i] > worst_excess:
                    worst_excess = float(excess[i])
                    self.obs["issf_max_excess_t"] = float(T[i])
                pos = (need > tol) & (supply > 0)
                if np.any(pos):
                    worst_ratio = max(worst_ratio, float(np.max(need[pos] / supply[pos])))
                bad = np.nonzero(excess > tol)[0]
                if bad.size:
                    i = bad[0]
                    self._violation(
                        T[i],
                        f"ISSf inequality of {bar.name}: needs {need[i]:.6g}, "
                        f"iota(|e| = {e[i]:.3g}) = {supply[i]:.6g}",
                        excess[i],
                    )
            self.obs["issf_worst_ratio"] = worst_ratio
            self.obs["issf_max_excess"] = worst_excess
        if self.direct:
            lmax = self.obs.get("lipschitz_observed", 0.0)
            for bar, beta, c, L in self.direct:
                v = np.einsum("ij,ij->i", barrier_gradients(bar, X), XD) + beta(bar.values(X)) - c
                Tv, Xv, Kv, Vv = T, X, K, v
                if self._prev is not None:
                    pt, px, pk, pv = self._prev_direct(bar, beta, c)
                    Tv = np.concatenate([[pt], T])
                    Xv = np.vstack([px[None, :], X])
                    Kv = np.concatenate([[pk], K])
                    Vv = np.concatenate([[pv], v])
                same = Kv[1:] == Kv[:-1]
                dx = np.sqrt(np.sum(np.diff(Xv, axis=0) ** 2, axis=1))
                use = same & (dx > 1e-9 * (1.0 + np.max(np.abs(Xv))))
                if np.any(use):
                    growth = np.abs(np.diff(Vv))[use] / dx[use]
                    i = int(np.argmax(growth))
                    lmax = max(lmax, float(growth[i]))
                    bad = np.nonzero(growth > L * (1 + 1e-3))[0]
                    if bad.size:
                        tt = Tv[1:][use][bad[0]]
                        self._violation(
                            tt,
                            f"direct function of {bar.name} grows at {growth[bad[0]]:.6g} "
                            f"per unit of state > lipschitz = {L:.6g}",
                            growth[bad[0]] - L,
                        )
            self.obs["lipschitz_observed"] = lmax
        if self.region is not None:
            inside = np.asarray(self.region(X), dtype=bool).reshape(-1)
            out = np.nonzero(~inside)[0]
            if out.size:
                i = out[0]
                self.obs.setdefault("region_left_t", float(T[i]))
                self._violation(T[i], f"the state left {self.region_name}", 0.0)
        self._prev = np.concatenate([[T[-1]], X[-1], XD[-1], [K[-1]]])

    def _prev_direct(self, bar, beta, c):
        n = self.n
        p = self._prev
        x, xd = p[1 : 1 + n], p[1 + n : 1 + 2 * n]
        v = float(bar.gradient(x) @ xd) + float(beta(bar(x))) - c
        return p[0], x, int(p[-1]), v

    def result(self) -> dict[str, Any]:
        """The ``assumptions`` record of the run."""
        self.flush()
        checked = []
        if self.speed_F is not None:
            checked.append("speed")
            self.obs["F"] = self.speed_F
        if self.issf:
            checked.append("issf")
        if self.direct:
            checked.append("lipschitz")
            self.obs["lipschitz"] = min(L for *_, L in self.direct)
        if self.region is not None:
            checked.append("region")
        if self.radius is not None:
            checked.append("ball")
            self.obs["radius"] = self.radius
        if self.box_radius is not None:
            checked.append("box")
            self.obs["box_radius"] = self.box_radius
        if self.guarded:
            checked.append("inputs")
            if self.bad_inputs:
                t, st = self.bad_inputs[0]
                self.obs["inputs_not_solved"] = len(self.bad_inputs)
                self._violation(
                    t,
                    f"the input at the event was {st!r}: the CBF-QP "
                    "constraint does not hold at x_i",
                    0.0,
                )
        if not self.active:
            return {"held": None, "checked": [], "observed": {}, "first_violation": None}
        return {
            "held": self.first is None,
            "checked": checked,
            "observed": dict(self.obs),
            "first_violation": self.first,
        }

"""Sampled-data (periodic event-triggered) versions of the trigger laws.

A real controller checks its trigger at sampling instants, not continuously. With
``sample_period = T_s`` a trigger is checked only at ``t_i + k T_s`` and fires at the
first sample where one of its terms ``v_j`` is at most the decrease ``D_j`` it can
suffer within one sample. Then safety holds *between* samples: at a sample where it
did not fire, ``v_j > D_j``, so ``v_j`` stays positive until the next sample, and the
continuous-time argument of the trigger (Theorem 1, or the direct trigger's) applies
on the whole interval. Right after an event the same must hold from the event state:
``v_j(x_i) > D_j(x_i)``; the monitor records whether it did (``admissible``).

Two bounds on ``D_j``:

- **global**, from the constants: a term with rate ``<= R_j`` (``iota'(.) F`` for the
  strong trigger with ``beta = alpha``, ``L F`` for the direct trigger, see
  :meth:`safefilter.triggers.Monitor.rate_bounds`) falls by at most ``R_j T_s``. This
  admits only ``T_s`` below ``sigma d / R``, the continuous MIET bound: there the
  sampled trigger still saves solves against periodic resampling at ``T_s``.
- **local**, for expression systems and barriers: the state cannot leave the box
  ``B = x_k + [-r, r]^n`` within ``T_s`` when ``T_s sup_B |x'|_inf <= r`` (an a-priori
  enclosure, found by a few fixed-point iterations); interval evaluation of the
  expression trees over ``B`` (:mod:`safefilter.interval`) bounds ``|x'|``,
  ``h'`` = ``dh . x'`` and, for the direct trigger, the derivative of
  ``dh . (f + g u_i)``, hence the rate of each term over the sample. This is rigorous
  (outward-rounded) and admits much larger ``T_s`` where the state moves slowly or
  the terms are far from 0.

The local bound is used when it applies (``bound: auto``), else the global one; a
trigger with neither raises :class:`~safefilter.errors.ConfigError`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import ConfigError
from .interval import Interval, IntervalError, evaluate
from .triggers import Monitor, advance_schedule

__all__ = ["SampledMonitor", "make_sampled", "largest_admissible_period"]

#: fixed-point iterations of the a-priori enclosure of one sample
_ENCLOSURE_ITERS = 8


def _expr_parts(system, bars) -> tuple[Any, list, list, list] | None:
    """Symbols, f, g and per-barrier (h, grad h) as sympy trees, or None."""
    from .expressions import MatrixExpression, ScalarExpression, VectorExpression

    f, g = system.f, system.g
    if not (isinstance(f, VectorExpression) and isinstance(g, MatrixExpression)):
        return None
    syms = f.symbols
    if g.symbols != syms:
        return None
    out = []
    for bar in bars:
        e = bar.h
        if not isinstance(e, ScalarExpression) or e.symbols != syms:
            return None
        out.append((e.expr, list(e.gradient_exprs), float(bar.offset)))
    return syms, list(f.exprs), [list(r) for r in g.exprs], out


class _LocalBound:
    """Interval bounds of the rate of every trigger term over one sample (see module)."""

    def __init__(self, kind: str, inner, system, parts) -> None:
        import sympy

        self.kind = kind
        self.inner = inner
        self.n, self.m = system.nstates, system.ninputs
        self.syms, self.f, self.g, self.bars = parts
        self.usyms = sympy.symbols(f"_u0:{self.m}")
        # the direct trigger's w_j = dh_j . (f + g u), and its gradient
        self.dw: list[list[Any]] = []
        if kind == "direct":
            xdot = [
                self.f[i] + sum(self.g[i][j] * self.usyms[j] for j in range(self.m))
                for i in range(self.n)
            ]
            for _h, grad, _off in self.bars:
                w = sum(gi * xi for gi, xi in zip(grad, xdot))
                self.dw.append([sympy.diff(w, s) for s in self.syms])

    def _flow(self, box: dict, u: np.ndarray) -> list[Interval]:
        from .interval import _add, _mul

        out = []
        for i in range(self.n):
            r = evaluate(self.f[i], box)
            for j in range(self.m):
                r = _add(r, _mul(evaluate(self.g[i][j], box), (float(u[j]), float(u[j]))))
            out.append(r)
        return out

    def rates(self, x: np.ndarray, x_i: np.ndarray, u: np.ndarray, T: float) -> list[float]:
        """Bounds on ``|d v_j / dt|`` over the sample from ``x`` (``inf`` when none)."""
        from .interval import _add, _mul

        nterm = len(self.bars)
        r = 1e-12 * (1.0 + float(np.max(np.abs(x))))
        xdot = None
        for _ in range(_ENCLOSURE_ITERS):
            box = {s: (float(x[k]) - r, float(x[k]) + r) for k, s in enumerate(self.syms)}
            try:
                xdot = self._flow(box, u)
            except IntervalError:
                return [math.inf] * nterm
            need = T * max(max(abs(a), abs(b)) for a, b in xdot)
            if need <= r:
                break
            r = max(2.0 * need, 1.01 * r)
        else:
            return [math.inf] * nterm
        speed = math.sqrt(sum(max(abs(a), abs(b)) ** 2 for a, b in xdot))
        emax = float(np.linalg.norm(np.asarray(x_i) - np.asarray(x))) + r * math.sqrt(self.n)
        for s, (a, b) in zip(self.usyms, [(float(v), float(v)) for v in u]):
            box[s] = (a, b)
        out = []
        for j, (hexpr, grad, off) in enumerate(self.bars):
            try:
                hi = evaluate(hexpr, box)
                hi = (hi[0] + off, hi[1] + off)
                hdot: Interval = (0.0, 0.0)
                for gk, xk in zip(grad, xdot):
                    hdot = _add(hdot, _mul(evaluate(gk, box), xk))
                hd = max(abs(hdot[0]), abs(hdot[1]))
                if self.kind == "direct":
                    wdot: Interval = (0.0, 0.0)
                    for dk, xk in zip(self.dw[j], xdot):
                        wdot = _add(wdot, _mul(evaluate(dk, box), xk))
                    _bar, beta, _c = self.inner.terms_spec[j]
                    rate = max(abs(wdot[0]), abs(wdot[1])) + beta.lipschitz(*hi) * hd
                elif self.kind == "strong":
                    _bar, alpha, beta, iota, _sd = self.inner.terms_spec[j]
                    dba = 0.0 if beta is alpha else alpha.lipschitz(*hi) + beta.lipschitz(*hi)
                    rate = dba * hd + iota.lipschitz(0.0, emax) * speed
                else:  # naive: sigma |alpha(h)| - iota(|e|)
                    _bar, alpha, iota = self.inner.terms_spec[j]
                    rate = self.inner.sigma * alpha.lipschitz(*hi) * hd + (
                        iota.lipschitz(0.0, emax) * speed
                    )
            except IntervalError:
                rate = math.inf
            out.append(rate if math.isfinite(rate) else math.inf)
        return out


class SampledMonitor(Monitor):
    """A trigger checked at ``t_i + k T_s`` only (see the module docstring).

    Parameters
    ----------
    inner : Monitor
        The continuous trigger (naive, strong, superset or direct).
    period : float
        ``T_s``.
    local : _LocalBound or None
        The interval bound; ``None``: the global rate bounds of ``inner``.
    """

    monitored = False
    nterms = 0

    def __init__(self, inner, period: float, local: _LocalBound | None) -> None:
        super().__init__()
        self.inner = inner
        self.period = float(period)
        self.local = local
        self.global_rates = inner.rate_bounds()
        self.miet_bound = self.period  # events happen at samples only
        self._next = self.period
        self.resets = 0
        self.not_admissible = 0
        self.first_not_admissible: float | None = None
        self.worst_ratio = 0.0  # max over resets of D_j / v_j

    # the Monitor protocol ------------------------------------------------------
    def reset(self, t: float, x: np.ndarray, u: np.ndarray) -> None:
        self.inner.reset(t, x, u)
        self.t_i, self.x_i, self.u_i = t, x, u
        self._next = t + self.period
        self.resets += 1
        v, D = self._values(x)
        ok = all(vj > dj for vj, dj in zip(v, D))
        ratio = max((dj / vj if vj > 0 else math.inf) for vj, dj in zip(v, D))
        self.worst_ratio = max(self.worst_ratio, ratio)
        if not ok:
            self.not_admissible += 1
            if self.first_not_admissible is None:
                self.first_not_admissible = t

    def value(self, x: np.ndarray) -> float:
        return math.inf

    def terms(self, X: np.ndarray) -> np.ndarray:
        return np.zeros((np.asarray(X).shape[0], 0))

    def rate_bounds(self) -> list[float | None]:
        return []

    def next_time(self) -> float:
        return self._next

    def check(self, t: float, x: np.ndarray) -> bool:
        """At a sample: fire when a term is at most the decrease it can suffer in one sample."""
        v, D = self._values(x)
        return any(vj <= dj for vj, dj in zip(v, D))

    def skip(self, t: float) -> None:
        """The sample at ``t`` did not fire: the next one."""
        self._next = advance_schedule(self._next, t, self.period)

    # ---------------------------------------------------------------------------
    def decrease(self, x: np.ndarray, period: float | None = None) -> list[float]:
        """``D_j``: the most each term can fall within one sample from ``x``."""
        T = self.period if period is None else period
        if self.local is not None:
            rates = self.local.rates(x, self.x_i, self.u_i, T)
            # never looser than the global bound where that exists
            rates = [min(r, g) if g is not None else r for r, g in zip(rates, self.global_rates)]
        else:
            rates = [math.inf if g is None else g for g in self.global_rates]
        return [r * T for r in rates]

    def _values(self, x: np.ndarray) -> tuple[list[float], list[float]]:
        v = self.inner.terms(np.asarray(x, dtype=float).reshape(1, -1))[0].tolist()
        return v, self.decrease(x)

    def report(self) -> dict[str, Any]:
        """What the run observed of the sampled-data guarantee."""
        glob = [g for g in self.global_rates if g is not None]
        sd = getattr(self.inner, "ds", None)
        sigma = getattr(self.inner, "sigma", None)
        largest_global = None
        if glob and len(glob) == len(self.global_rates) and sd and sigma is not None:
            largest_global = min(sigma * d / r for d, r in zip(sd, glob) if r > 0)
        return {
            "sample_period": self.period,
            "bound": "local (interval evaluation)" if self.local is not None else "global",
            "admissible": self.not_admissible == 0,
            "resets": self.resets,
            "resets_not_admissible": self.not_admissible,
            "first_not_admissible_t": self.first_not_admissible,
            "worst_decrease_ratio": self.worst_ratio,
            "largest_period_global": largest_global,
        }


def make_sampled(inner, period: float, ctx, bound: str = "auto") -> SampledMonitor:
    """Wrap a continuous monitor as a sampled-data one; see the module docstring."""
    from . import triggers as tr

    kind = {
        tr._StrongMonitor: "strong",
        tr._DirectMonitor: "direct",
        tr._NaiveMonitor: "naive",
    }.get(type(inner))
    if kind is None:
        raise ConfigError(
            f"sample_period applies to the naive, strong, superset and direct triggers, "
            f"got {type(inner).__name__}",
            key="sample_period",
        )
    local = None
    if bound in ("auto", "local"):
        bars = [t[0] for t in inner.terms_spec]
        parts = _expr_parts(ctx.system, bars)
        if parts is not None:
            local = _LocalBound(kind, inner, ctx.system, parts)
        elif bound == "local":
            raise ConfigError(
                "bound 'local' needs expression f, g and barriers (interval evaluation)",
                key="sample_period",
            )
    if local is None and any(r is None for r in inner.rate_bounds()):
        raise ConfigError(
            "a sampled-data trigger needs a bound on how fast its terms can fall: expression "
            "f, g and barriers (local interval bounds), or issf.F with a linear iota and "
            "beta = alpha (strong) or lipschitz (direct)",
            key="sample_period",
        )
    return SampledMonitor(inner, period, local)


def largest_admissible_period(
    mon: SampledMonitor, x: np.ndarray, u: np.ndarray, hi: float = 10.0, iters: int = 40
) -> float:
    """The largest ``T_s`` with ``v_j(x) > D_j(x; T_s)`` for every term, at the event ``(x, u)``.

    Bisection on ``T_s`` in ``(0, hi]`` (the decrease bound grows with ``T_s``); 0 when
    even the smallest period fails (the function is already at its boundary).
    """
    x = np.asarray(x, dtype=float)
    mon.inner.reset(0.0, x, u)
    mon.x_i, mon.u_i = x, u
    v = mon.inner.terms(x.reshape(1, -1))[0].tolist()

    def ok(T: float) -> bool:
        return all(vj > dj for vj, dj in zip(v, mon.decrease(x, T)))

    if ok(hi):
        return hi
    lo_t, hi_t = 0.0, hi
    for _ in range(iters):
        mid = 0.5 * (lo_t + hi_t)
        if ok(mid):
            lo_t = mid
        else:
            hi_t = mid
    return lo_t

"""The Pareto picture: QP solves against hold error (and ``h_min``) for each trigger family.

A ``compare: {pareto: {...}}`` block sweeps one parameter per trigger family (``sigma``,
``r``, ``epsilon``, ``max_interval``, ...) and periodic resampling over a set of
periods; :func:`run_pareto` runs them and classifies every point.

Definitions (the report states them with the numbers):

- **guaranteed point**: its verdict is ``safe is True`` (never ``None``: a run that ended
  early is not called safe), its trigger carries a MIET guarantee whose hypotheses held
  along the run (``miet_guaranteed``, and ``assumptions.held`` not false) and, for a
  sampled-data trigger, every event admitted the sample period
  (``sampled_data.admissible``). A *periodic* point is guaranteed when it is safe and its
  period is at most a guaranteed MIET bound observed in the same file (holding for at
  most ``tau`` keeps the ISSf-BF inequality: the argument of Theorem 1); every other
  periodic point is unguaranteed.
- **dominance**: a guaranteed setting ``G`` dominates a periodic period ``T`` when
  ``solves(G) <= solves(T)``, ``hold_error(G) <= hold_error(T)`` and ``T``'s verdict is
  not better than ``G``'s (order: safe > unknown > unsafe).
- **reference hold error** at ``s`` solves: the smallest hold error among the *safe*
  periodic points with at most ``s`` solves; when no safe periodic point uses that few,
  the hold error of the safe periodic point with the fewest solves.
- **best guaranteed trigger**: among the guaranteed event-triggered points (periodic ones
  excluded) whose hold error is at most ``hold_tolerance`` times the reference hold error
  at their solves, the one with the fewest solves (ties: smaller hold error). ``None``
  when no guaranteed point is within the tolerance (the reason says so).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from ..triggers import Periodic
from .build import BuiltExperiment, build_trigger
from .execute import run_trigger

__all__ = [
    "run_pareto",
    "classify",
    "dominance",
    "best_guaranteed",
    "reference_hold_error",
    "periodic_grid",
    "PARETO_DEFINITION",
]

PARETO_DEFINITION = (
    "A point is guaranteed when its verdict is safe (not unknown), its trigger's MIET "
    "guarantee held along the run (the audited hypotheses; for sampled-data triggers every "
    "event admitted the sample period) or, for periodic resampling, its period is at most "
    "such a guaranteed MIET bound. G dominates period T when solves(G) <= solves(T), "
    "hold err(G) <= hold err(T) and T's verdict is not better. The best guaranteed trigger "
    "has the fewest solves among guaranteed event-triggered points whose hold error is at most "
    "hold_tolerance times the reference: the smallest hold error of a safe periodic period "
    "using no more solves (or, when none does, of the safe period with the fewest solves)."
)

_VERDICT_RANK = {True: 2, None: 1, False: 0}
_REL = 1e-9

Progress = Callable[[int, int, str], None]


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def classify(
    point: dict[str, Any], guaranteed_bounds: list[float] | None = None
) -> tuple[bool, str]:
    """Whether a point is guaranteed, and why (or why not).

    Parameters
    ----------
    point : dict
        ``safe``, ``periodic`` (bool), ``period``, ``miet_bound``, ``miet_guaranteed``,
        ``assumptions_held``, ``sampled_admissible``.
    guaranteed_bounds : list of float, optional
        The guaranteed MIET bounds of the file (for periodic points).

    Returns
    -------
    (bool, str)
    """
    safe = point.get("safe")
    if safe is not True:
        return False, "verdict unsafe" if safe is False else "verdict unknown (the run ended early)"
    if point.get("periodic"):
        period = point.get("period")
        ok = [b for b in guaranteed_bounds or [] if _finite(b) and _finite(period)]
        if any(period <= b * (1 + _REL) for b in ok):
            return True, f"period <= a guaranteed MIET bound ({max(ok):.4g} s)"
        return False, "periodic, longer than every guaranteed MIET bound (no guarantee)"
    if point.get("miet_bound") is None:
        return False, "no MIET bound"
    if point.get("miet_guaranteed") is not True or point.get("assumptions_held") is False:
        return False, "the MIET hypotheses were violated along the run"
    if point.get("sampled_admissible") is False:
        return False, "a sampled-data event did not admit the sample period"
    return True, "safe, MIET guarantee held"


def reference_hold_error(solves: float, periodic: list[dict[str, Any]]) -> float | None:
    """The reference hold error at ``solves`` on the periodic curve (see the module doc)."""
    safe = [
        p
        for p in periodic
        if p.get("safe") is True and _finite(p.get("hold_error")) and _finite(p.get("solves"))
    ]
    if not safe:
        return None
    cheaper = [p["hold_error"] for p in safe if p["solves"] <= solves]
    if cheaper:
        return float(min(cheaper))
    fewest = min(safe, key=lambda p: (p["solves"], p["hold_error"]))
    return float(fewest["hold_error"])


def dominance(points: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Which guaranteed settings dominate which periodic periods.

    Returns
    -------
    list of dict
        One per guaranteed event-triggered point: ``label, solves, hold_error`` and
        ``dominates`` (the periods ``T`` it dominates, ascending).
    """
    periodic = [p for p in points if p.get("periodic")]
    out = []
    for g in points:
        if g.get("periodic") or not g.get("guaranteed"):
            continue
        if not (_finite(g.get("solves")) and _finite(g.get("hold_error"))):
            continue
        dom = []
        for t in periodic:
            if not (_finite(t.get("solves")) and _finite(t.get("hold_error"))):
                continue
            if (
                g["solves"] <= t["solves"]
                and g["hold_error"] <= t["hold_error"]
                and _VERDICT_RANK[t.get("safe")] <= _VERDICT_RANK[g.get("safe")]
            ):
                dom.append(float(t["period"]))
        out.append(
            {
                "label": g["label"],
                "solves": g["solves"],
                "hold_error": g["hold_error"],
                "dominates": sorted(dom),
            }
        )
    return out


def best_guaranteed(
    points: list[dict[str, Any]], hold_tolerance: float = 2.0
) -> tuple[dict[str, Any] | None, str]:
    """The best guaranteed trigger (definition in the module doc) and a sentence why.

    Returns
    -------
    (dict or None, str)
        The point (with ``reference_hold_error``) or None, and the reason.
    """
    periodic = [p for p in points if p.get("periodic")]
    cands = []
    for p in points:
        if p.get("periodic") or not p.get("guaranteed"):
            continue
        if not (_finite(p.get("solves")) and _finite(p.get("hold_error"))):
            continue
        ref = reference_hold_error(p["solves"], periodic)
        if ref is None:
            continue
        if p["hold_error"] <= hold_tolerance * ref + 1e-15:
            cands.append({**p, "reference_hold_error": ref})
    if not cands:
        if not any(p.get("guaranteed") and not p.get("periodic") for p in points):
            return None, "no guaranteed event-triggered point"
        if not any(p.get("safe") is True for p in periodic):
            return None, "no safe periodic point to compare the hold error with"
        return None, (
            f"no guaranteed event-triggered point has a hold error within {hold_tolerance:g}x "
            "of the periodic curve"
        )
    best = min(cands, key=lambda p: (p["solves"], p["hold_error"]))
    return best, (
        f"fewest solves among guaranteed points with hold error <= {hold_tolerance:g}x the "
        f"reference ({best['reference_hold_error']:.4g})"
    )


def periodic_grid(spec: Any, bounds: list[float], tuned: dict[str, Any] | None) -> list[float]:
    """The periods of the periodic curve asked for by ``compare.pareto.periodic``."""
    if spec is None:
        return []
    if spec.period is not None:
        return [float(v) for v in spec.period]
    tuned_period = (tuned or {}).get("period")
    low = spec.low
    if low is None:
        low = max(bounds) if bounds else float((tuned or {}).get("bracket", [1e-3])[0])
    high = spec.high
    if high is None:
        high = 2.0 * tuned_period if _finite(tuned_period) else 2.0
    low, high = float(low), float(high)
    if not low < high:
        high = 2.0 * low
    n = int(spec.count)
    if n == 1:
        return [math.sqrt(low * high)]
    return [low * (high / low) ** (i / (n - 1)) for i in range(n)]


def _point(
    record: dict[str, Any],
    *,
    label: str,
    family: str,
    param: str | None,
    value: float | None,
    source: str,
    periodic: bool,
    period: float | None = None,
) -> dict[str, Any]:
    sampled = record.get("sampled_data") if isinstance(record.get("sampled_data"), dict) else {}
    assumptions = record.get("assumptions") if isinstance(record.get("assumptions"), dict) else {}
    return {
        "label": label,
        "family": family,
        "param": param,
        "value": value,
        "source": source,
        "type": record.get("type", "periodic" if periodic else None),
        "periodic": periodic,
        "period": period,
        "status": record.get("status"),
        "solves": record.get("solves"),
        "hold_error": record.get("hold_error"),
        "h_min": record.get("h_min"),
        "safe": record.get("safe"),
        "miet_bound": None if periodic else record.get("miet_bound"),
        "miet_guaranteed": record.get("miet_guaranteed"),
        "assumptions_held": assumptions.get("held"),
        "sampled_admissible": sampled.get("admissible"),
    }


def run_pareto(
    built: BuiltExperiment,
    runs: list[dict[str, Any]],
    comparison: list[dict[str, Any]] | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run the ``compare.pareto`` block of a built experiment and classify every point.

    The points are the file's own runs (every trigger), the periodic baselines of the
    comparison (guaranteed and tuned periods), one run per value of each family and the
    periodic grid. Every run has its hold error.

    Parameters
    ----------
    built : BuiltExperiment
        With ``built.pareto`` resolved (:func:`~safefilter.experiment.build.pareto_specs`).
    runs : list of dict
        The run records of the file's triggers.
    comparison : list of dict, optional
        The entries of :func:`~safefilter.experiment.compare.run_comparison`.
    progress : callable, optional
        ``progress(done, total, label)`` after each run.

    Returns
    -------
    dict
        ``points, dominance, best, best_reason, tuned, hold_tolerance, definition,
        families`` (``family -> parameter``).
    """
    spec = built.config.compare.pareto
    comparison = comparison or []
    points: list[dict[str, Any]] = []
    by_label = {r["label"]: r for r in runs}
    periods_seen: dict[float, dict[str, Any]] = {}

    def add_periodic(record: dict[str, Any], period: float, label: str, source: str) -> None:
        key = float(f"{period:.12g}")
        if key in periods_seen:
            return
        p = _point(
            record,
            label=label,
            family="periodic",
            param="period",
            value=period,
            source=source,
            periodic=True,
            period=period,
        )
        periods_seen[key] = p
        points.append(p)

    for trig in built.triggers:
        rec = by_label.get(trig.label)
        if rec is None:
            continue
        if trig.kind == "periodic":
            add_periodic(rec, float(trig.period), trig.label, "run")
        else:
            points.append(
                _point(
                    rec,
                    label=trig.label,
                    family=trig.label,
                    param=None,
                    value=None,
                    source="run",
                    periodic=False,
                )
            )
    tuned = None
    for c in comparison:
        g = c.get("periodic_guaranteed")
        if g and g.get("period") is not None:
            add_periodic(
                {**g, "type": "periodic"}, float(g["period"]), "periodic at MIET", "comparison"
            )
        t = c.get("periodic_tuned")
        if t and t.get("period") is not None and tuned is None:
            tuned = {k: t.get(k) for k in ("period", "solves", "hold_error", "h_min", "safe")}
            add_periodic(
                {**t, "type": "periodic"}, float(t["period"]), "periodic tuned", "comparison"
            )

    bounds_all = [
        p["miet_bound"] for p in points if not p["periodic"] and _finite(p.get("miet_bound"))
    ]
    grid = periodic_grid(spec.periodic, bounds_all, tuned)
    total = len(built.pareto) + len(grid)
    done = 0
    for fam, param, value, tspec in built.pareto:
        trig = build_trigger(tspec, f"compare.pareto.{fam}", built.miet)
        _, rec = run_trigger(built, trig, with_hold_error=True)
        points.append(
            _point(
                rec,
                label=trig.label,
                family=fam,
                param=param,
                value=value,
                source="pareto",
                periodic=False,
            )
        )
        done += 1
        if progress is not None:
            progress(done, total, f"pareto {trig.label}")
    for period in grid:
        if float(f"{period:.12g}") in periods_seen:
            done += 1
            continue
        label = f"periodic T={period:.4g}"
        _, rec = run_trigger(built, Periodic(period, label=label), with_hold_error=True)
        add_periodic(rec, period, label, "pareto")
        done += 1
        if progress is not None:
            progress(done, total, f"pareto {label}")

    for p in points:
        if not p["periodic"]:
            p["guaranteed"], p["why"] = classify(p)
    guaranteed_bounds = [p["miet_bound"] for p in points if not p["periodic"] and p["guaranteed"]]
    for p in points:
        if p["periodic"]:
            p["guaranteed"], p["why"] = classify(p, guaranteed_bounds)
    points.sort(
        key=lambda p: (p["periodic"], p["family"], p["value"] if p["value"] is not None else -1)
    )
    tol = float(spec.hold_tolerance)
    best, reason = best_guaranteed(points, tol)
    return {
        "points": points,
        "dominance": dominance(points),
        "best": best,
        "best_reason": reason,
        "tuned": tuned,
        "hold_tolerance": tol,
        "definition": PARETO_DEFINITION,
        "families": {fam: param for fam, (param, _) in spec.families().items()},
    }

"""Fair comparison of event-triggered laws against periodic resampling.

For every event-triggered trigger of a file (every trigger that is not
``periodic``), :func:`run_comparison` reports two periodic baselines on the same
scenario (same system, controller, initial state, horizon and integrator):

- *guaranteed*: periodic resampling at the trigger's MIET bound ``tau``; safe by
  the argument of Theorem 1 (holding for at most ``tau`` keeps the ISSf-BF
  inequality). Triggers with no MIET bound (the naive trigger, Lemma 1) have no
  guaranteed period; the entry says why.
- *tuned*: the largest period ``T*`` that keeps *this scenario* safe, found by a
  bisection on the period (geometric midpoints, since brackets span decades).
  It does not depend on the trigger, so it is searched once per file.

Safety is judged the same way for every run: the run completed (reached
``t_final``) and the minimum of the original barrier(s) along the dense
trajectory is ``>= -1e-9``. A superset trigger only guarantees the larger set
``C_b = {h >= -b}``; it is still judged against the original ``h >= 0``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from ..triggers import Periodic, Trigger
from .build import BuiltExperiment
from .config import CompareSpec, TunedSpec
from .execute import run_trigger

__all__ = ["run_comparison", "tuned_period", "is_safe_run", "SAFE_TOL", "TUNED_NOTE"]

SAFE_TOL = 1e-9
"""A run is safe when ``min h >= -SAFE_TOL`` over its dense trajectory (and it completed)."""

TUNED_NOTE = (
    "holds for this scenario only (this initial state, horizon and controller); safety need "
    "not be monotone in the period: the bisection returns a period that is safe with the next "
    "larger probe unsafe, and a longer safe period may exist beyond an unsafe one"
)

Progress = Callable[[int, int, str], None]


def is_safe_run(record: dict[str, Any]) -> bool:
    """Whether a run record is *known* safe: its verdict ``safe`` is ``True``.

    The verdict (see :mod:`safefilter.simulate.result`) is true only for a run that
    covered its horizon with the continuous-time minimum of the original barriers
    ``>= -SAFE_TOL``; a run that ended early is ``None`` (unknown), which is not safe
    here: a bisection probe that could not run does not count as a safe period.

    Parameters
    ----------
    record : dict
        A run record (``SimulationResult.to_dict`` plus ``hold_error``).

    Returns
    -------
    bool
    """
    if "safe" in record:
        return record["safe"] is True
    h_min = record.get("h_min")  # a record written before the verdicts were three-valued
    if record.get("status") != "completed" or h_min is None:
        return False
    return bool(math.isfinite(h_min) and h_min >= -SAFE_TOL)


def _periodic_entry(record: dict[str, Any], period: float) -> dict[str, Any]:
    return {
        "period": period,
        "solves": record["solves"],
        "h_min": record["h_min"],
        "safe": record.get("safe", is_safe_run(record)),
        "hold_error": record.get("hold_error"),
        "status": record["status"],
    }


def _ratio(num: Any, den: Any) -> float | None:
    if num is None or den is None or den == 0:
        return None
    return float(num) / float(den)


def _tuned_spec(spec: CompareSpec) -> TunedSpec | None:
    tuned = spec.periodic.tuned
    if tuned is False:
        return None
    if tuned is None or tuned is True:
        return TunedSpec()
    return tuned


def tuned_period(
    built: BuiltExperiment,
    spec: TunedSpec,
    *,
    with_hold_error: bool = True,
    label: str = "periodic-tuned",
) -> dict[str, Any]:
    """The largest periodic resampling period that keeps this scenario safe (bisection).

    First checks that ``spec.low`` is safe (else the result has ``period = None`` and
    reason ``"unsafe even at low"``) and whether ``spec.high`` is already safe (then
    ``period = high`` with ``at_bracket_edge = True``). Otherwise it keeps a safe
    ``lo`` and an unsafe ``hi`` and probes the geometric midpoint until
    ``hi / lo - 1 <= rtol`` or ``max_iter`` probes. Probes run without the hold error;
    the final chosen period is rerun with it.

    Parameters
    ----------
    built : BuiltExperiment
        The scenario.
    spec : TunedSpec
        Bracket ``[low, high]`` (s), relative tolerance ``rtol`` and ``max_iter``.
    with_hold_error : bool
        Compute the hold error of the final run.
    label : str
        Label of the periodic runs.

    Returns
    -------
    dict
        ``period, solves, h_min, safe, hold_error, status, bracket, rtol, iterations,
        at_bracket_edge, unsafe_above, probes, note`` (and ``reason`` when ``period`` is None).
    """
    low, high, rtol = float(spec.low), float(spec.high), float(spec.rtol)
    probes: list[dict[str, Any]] = []

    def probe(period: float) -> dict[str, Any]:
        _, rec = run_trigger(built, Periodic(period, label=label), with_hold_error=False)
        probes.append(
            {
                "period": period,
                "safe": rec.get("safe", is_safe_run(rec)),
                "h_min": rec["h_min"],
                "status": rec["status"],
                "solves": rec["solves"],
            }
        )
        return rec

    base: dict[str, Any] = {
        "bracket": [low, high],
        "rtol": rtol,
        "iterations": 0,
        "at_bracket_edge": False,
        "unsafe_above": None,
        "note": TUNED_NOTE,
    }
    rec_low = probe(low)
    if not is_safe_run(rec_low):
        return {
            **base,
            "period": None,
            "solves": None,
            "h_min": rec_low["h_min"],
            "safe": rec_low.get("safe", False),
            "hold_error": None,
            "status": rec_low["status"],
            "reason": (
                ("unsafe" if rec_low.get("safe") is False else "not known safe")
                + f" even at low: period {low:g} s gives status {rec_low['status']}, "
                f"verdict {_word(rec_low.get('safe'))} and h_min = {rec_low['h_min']:.6g}"
            ),
            "probes": probes,
        }
    rec_high = probe(high)
    iterations = 0
    if is_safe_run(rec_high):
        best, best_rec, edge, unsafe_above = high, rec_high, True, None
    else:
        lo, hi = low, high
        best_rec = rec_low
        while hi / lo - 1.0 > rtol and iterations < spec.max_iter:
            mid = math.sqrt(lo * hi)
            rec = probe(mid)
            iterations += 1
            if is_safe_run(rec):
                lo, best_rec = mid, rec
            else:
                hi = mid
        best, edge, unsafe_above = lo, False, hi
    if with_hold_error:
        _, best_rec = run_trigger(built, Periodic(best, label=label), with_hold_error=True)
    return {
        **base,
        **_periodic_entry(best_rec, best),
        "iterations": iterations,
        "at_bracket_edge": edge,
        "unsafe_above": unsafe_above,
        "probes": probes,
    }


def _word(v: Any) -> str:
    return "safe" if v is True else ("unsafe" if v is False else "unknown")


def _safety_notion(trig: Trigger) -> str:
    base = (
        f"completed and the original h >= 0 (continuous-time h_min >= -{SAFE_TOL:g}) along "
        "the whole run; 'unknown' when the run ended early before any violation"
    )
    if trig.kind == "superset":
        b = getattr(trig, "b", None)
        return (
            f"the superset trigger guarantees only C_b = {{h >= -b}} (b = {b:g}); 'safe' here "
            f"is the same notion as for every other run: {base}"
        )
    return f"safe: {base}"


def run_comparison(
    built: BuiltExperiment,
    runs: list[dict[str, Any]],
    progress: Progress | None = None,
) -> list[dict[str, Any]]:
    """Compare every event-triggered trigger with guaranteed and tuned periodic resampling.

    Parameters
    ----------
    built : BuiltExperiment
        The built experiment (its ``config.compare`` selects what is compared; a
        missing block means the defaults: guaranteed and tuned with the default bracket).
    runs : list of dict
        The run records already computed for ``built.triggers`` (matched by label).
    progress : callable, optional
        ``progress(done, total, label)`` after each periodic baseline.

    Returns
    -------
    list of dict
        One entry per non-periodic trigger: ``label, type, status, solves, hold_error,
        h_min, safe, safety, miet_bound, periodic_guaranteed`` (or None with
        ``guaranteed_reason``), ``periodic_tuned`` (or None with ``tuned_reason``),
        ``ratio_guaranteed, ratio_tuned`` (``solves(trigger) / solves(periodic)``).
    """
    spec = built.config.compare if built.config.compare is not None else CompareSpec()
    with_hold = bool(spec.hold_error)
    by_label = {r["label"]: r for r in runs}
    ctx = built.context
    targets = [t for t in built.triggers if t.kind != "periodic" and t.label in by_label]
    bounds: dict[str, float | None] = {}
    for trig in targets:
        bound = by_label[trig.label].get("miet_bound")
        bounds[trig.label] = bound if bound is not None else trig.miet(ctx)
    tuned_spec = _tuned_spec(spec)
    guaranteed_periods = sorted(
        {b for b in bounds.values() if b is not None} if spec.periodic.guaranteed else set()
    )
    total = len(guaranteed_periods) + (1 if tuned_spec is not None and targets else 0)
    done = 0

    guaranteed: dict[float, dict[str, Any]] = {}
    for period in guaranteed_periods:
        _, rec = run_trigger(
            built, Periodic(period, label="periodic-guaranteed"), with_hold_error=with_hold
        )
        guaranteed[period] = _periodic_entry(rec, period)
        done += 1
        if progress is not None:
            progress(done, total, f"periodic at MIET {period:.3g} s")

    tuned: dict[str, Any] | None = None
    tuned_reason: str | None = None
    if tuned_spec is None:
        tuned_reason = "not requested (compare.periodic.tuned: false)"
    elif targets:
        tuned = tuned_period(built, tuned_spec, with_hold_error=with_hold)
        if tuned["period"] is None:
            tuned_reason = tuned["reason"]
        done += 1
        if progress is not None:
            progress(done, total, "periodic tuned")

    out: list[dict[str, Any]] = []
    for trig in targets:
        rec = by_label[trig.label]
        bound = bounds[trig.label]
        entry: dict[str, Any] = {
            "label": trig.label,
            "type": rec.get("type", trig.kind),
            "status": rec["status"],
            "solves": rec["solves"],
            "hold_error": rec.get("hold_error"),
            "h_min": rec["h_min"],
            "safe": rec.get("safe", is_safe_run(rec)),
            "safety": _safety_notion(trig),
            "miet_bound": bound,
            "miet_guaranteed": rec.get("miet_guaranteed"),
            "assumptions_held": (rec.get("assumptions") or {}).get("held"),
        }
        if not spec.periodic.guaranteed:
            entry["periodic_guaranteed"] = None
            entry["guaranteed_reason"] = "not requested (compare.periodic.guaranteed: false)"
        elif bound is None:
            entry["periodic_guaranteed"] = None
            entry["guaranteed_reason"] = (
                f"trigger {trig.label!r} ({trig.kind}) has no MIET bound"
                + (" (Lemma 1: the naive trigger has none)" if trig.kind == "naive" else "")
                + "; no guaranteed period to compare with"
            )
        else:
            entry["periodic_guaranteed"] = dict(guaranteed[bound])
        if tuned is not None and tuned["period"] is not None:
            entry["periodic_tuned"] = dict(tuned)
        else:
            entry["periodic_tuned"] = None
            entry["tuned_reason"] = tuned_reason
            if tuned is not None:
                entry["tuned_search"] = dict(tuned)
        g = entry["periodic_guaranteed"]
        t = entry["periodic_tuned"]
        entry["ratio_guaranteed"] = _ratio(rec["solves"], g["solves"] if g else None)
        entry["ratio_tuned"] = _ratio(rec["solves"], t["solves"] if t else None)
        out.append(entry)
    return out

"""Plain fixed-width tables of run results (the CLI's tables, the sweep summary).

The lowest layer of the experiment package's presentation: it imports nothing of
``safefilter`` beyond the standard library, so :mod:`safefilter.cli` and
:mod:`safefilter.experiment.sweep` both use it without importing each other.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = [
    "format_table",
    "runs_table",
    "comparison_table",
    "pareto_summary",
    "resume_note",
    "HOLD_ERROR_NOTE",
]

HOLD_ERROR_NOTE = (
    "hold err: the integral over the run of |u_held(t) - k(x(t))|^2 dt, how far the held "
    "input is from what the filter would give now (0 for a filter solved continuously)"
)
"""The definition of the ``hold err`` column, printed wherever the column appears."""


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    return str(v)


def format_table(rows: list[list[Any]], header: list[str]) -> str:
    """A plain fixed-width table."""
    cells = [header] + [[_fmt(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _verdict(v: Any) -> str:
    """A three-valued verdict: ``yes``, ``NO``, or ``unknown`` (the run ended early)."""
    return "yes" if v is True else ("NO" if v is False else "unknown")


def _bound(r: dict[str, Any]) -> Any:
    """The MIET bound, starred where the run's audit found its hypotheses violated."""
    b = r.get("miet_bound")
    held = (
        (r.get("assumptions") or {}).get("held") if isinstance(r.get("assumptions"), dict) else None
    )
    sampled = r.get("sampled_data") if isinstance(r.get("sampled_data"), dict) else None
    if b is not None and (held is False or (sampled and sampled.get("admissible") is False)):
        return f"{_fmt(b)}*"
    return b


def runs_table(data: dict[str, Any]) -> str:
    """The summary table of a results.json.

    ``safe``: ``yes`` (the horizon was covered with h >= 0 on the continuous trajectory),
    ``NO`` (h < 0 was reached) or ``unknown`` (the run ended early first). A MIET bound with
    ``*`` is not guaranteed for that run: the audit found the theorem's hypotheses violated
    (``assumptions.first_violation`` in results.json says where).
    """
    rows = []
    starred = []
    for r in data["runs"]:
        ie = r.get("interevent") or {}
        bound = _bound(r)
        if isinstance(bound, str):
            fv = (r.get("assumptions") or {}).get("first_violation") or {}
            starred.append(
                f"* {r['label']}: the MIET bound is not guaranteed here"
                + (f" ({fv.get('what')} at t = {_fmt(fv.get('t'))})" if fv.get("what") else "")
            )
        rows.append(
            [
                r["label"],
                r.get("type"),
                r["status"],
                r["solves"],
                ie.get("min"),
                ie.get("mean"),
                bound,
                r.get("h_min"),
                _verdict(r.get("safe")),
                r.get("hold_error"),
            ]
        )
    header = [
        "trigger",
        "type",
        "status",
        "solves",
        "min dt",
        "mean dt",
        "MIET bound",
        "h_min",
        "safe",
        "hold err",
    ]
    table = format_table(rows, header)
    return table + ("\n" + "\n".join(starred) if starred else "")


def comparison_table(data: dict[str, Any]) -> str | None:
    comp = data.get("comparison")
    if not comp:
        return None
    rows = []
    for c in comp:
        g = c.get("periodic_guaranteed") or {}
        t = c.get("periodic_tuned") or {}
        rows.append(
            [
                c["label"],
                c["solves"],
                g.get("period"),
                g.get("solves"),
                c.get("ratio_guaranteed"),
                t.get("period"),
                t.get("solves"),
                c.get("ratio_tuned"),
            ]
        )
    header = ["trigger", "solves", "T guar.", "solves", "ratio", "T tuned", "solves", "ratio"]
    return format_table(rows, header)


def pareto_summary(par: dict[str, Any]) -> str:
    """One sentence: the best guaranteed trigger (solves, hold error) beside the tuned period.

    ``par`` is ``results.json["pareto"]`` (see :mod:`safefilter.experiment.pareto` for the
    definitions).
    """
    best = par.get("best") if isinstance(par.get("best"), dict) else None
    tuned = par.get("tuned") if isinstance(par.get("tuned"), dict) else None
    if best is None:
        text = f"No best guaranteed trigger: {par.get('best_reason') or 'none qualifies'}."
    else:
        text = (
            f"Best guaranteed trigger: {best.get('label')} with {_fmt(best.get('solves'))} "
            f"solves and hold error {_fmt(best.get('hold_error'))} "
            f"(h_min {_fmt(best.get('h_min'))})."
        )
    if tuned is not None:
        text += (
            f" Tuned period T* = {_fmt(tuned.get('period'))} s (no guarantee, this scenario "
            f"only): {_fmt(tuned.get('solves'))} solves, hold error "
            f"{_fmt(tuned.get('hold_error'))}."
        )
        ts = tuned.get("solves")
        if best is not None and isinstance(ts, (int, float)) and ts:
            text += f" Solves ratio best / tuned = {_fmt(best['solves'] / ts)}."
    return text


def resume_note(data: dict[str, Any], out: Any) -> str | None:
    """``resumed 7 of 7 cases from DIR`` (a sweep) or ``resumed 2 of 6 trigger runs ...``."""
    if data.get("resumed_cases"):
        total = (data.get("sweep") or {}).get("cases")
        if not isinstance(total, int):
            total = data["resumed_cases"] + int(data.get("computed_cases") or 0)
        return f"resumed {data['resumed_cases']} of {total} cases from {out}"
    if data.get("resumed_runs"):
        total = len(data.get("runs") or [])
        return f"resumed {data['resumed_runs']} of {total} trigger runs from {out}"
    return None

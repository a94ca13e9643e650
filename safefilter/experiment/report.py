"""``report.md`` and a self-contained ``report.html`` of a run folder.

:func:`write_report` reads ``results.json`` (and the trajectory files, for the figures)
and nothing else: it never simulates, so ``safefilter report RUN_DIR`` rebuilds the
report of a finished run. The report is assembled once as a list of blocks
(headings, paragraphs, tables, figures ...) and rendered twice, to Markdown and to
HTML. In the HTML every string that comes from results.json is escaped (labels and
descriptions come from user files) and the figures are embedded as base64 data URIs,
so the file has no external assets.

A damaged run folder never gives a traceback: :func:`load_checked_results` reads
``results.json`` and checks the type of every entry the report and the figures use
(a list where a list is expected, numbers where numbers are, ...); an entry of the
wrong type is dropped (or, for a label, turned into text) with a
:class:`~safefilter.errors.SafeFilterWarning`. Every trajectory file is opened
and checked before a figure uses it (a zip archive of numeric arrays with
matching lengths, the ``run_id`` of its record); a damaged, truncated, empty or
foreign file is skipped with a warning.
"""

from __future__ import annotations

import base64
import copy
import html
import json
import math
import os
import re
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, SafeFilterWarning
from .config import resolves_inside
from .figures import read_runs_csv, write_figures
from .tables import pareto_summary

__all__ = [
    "write_report",
    "build_blocks",
    "render_markdown",
    "render_html",
    "fmt",
    "load_checked_results",
    "check_results",
]


# ----------------------------------------------------------------------------------------
# blocks
# ----------------------------------------------------------------------------------------
Cell = str | tuple[str, str]  # text, or (text, css class) e.g. ("NO", "bad")


@dataclass
class Heading:
    level: int
    text: str


@dataclass
class Para:
    text: str
    cls: str | None = None


@dataclass
class Table:
    header: list[str]
    rows: list[list[Cell]]


@dataclass
class Items:
    items: list[str]


@dataclass
class Code:
    text: str
    summary: str | None = None  # collapsible in HTML when given


@dataclass
class Image:
    path: Path
    caption: str


@dataclass
class _Doc:
    title: str
    blocks: list[Any] = field(default_factory=list)


# ----------------------------------------------------------------------------------------
# formatting
# ----------------------------------------------------------------------------------------
def fmt(v: Any, digits: int = 4) -> str:
    """A value of results.json as short text (``-`` for missing, ``inf`` kept)."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, str):
        if v in ("inf", "-inf"):
            return v
        return v
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if 1e3 <= abs(v) < 1e7:
            return str(int(v)) if v.is_integer() else f"{v:.1f}"
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e7):
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    if isinstance(v, dict):
        return _fmt_dict(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(fmt(x, digits) for x in v) + "]"
    return str(v)


def _fmt_dict(d: dict[str, Any]) -> str:
    """``{"type": "linear", "gain": 1}`` -> ``linear(gain=1)``; other dicts as ``k=v``."""
    if "type" in d:
        rest = ", ".join(f"{k}={fmt(v)}" for k, v in d.items() if k != "type")
        return f"{d['type']}({rest})"
    return ", ".join(f"{k}={fmt(v)}" for k, v in d.items())


def _verdict(v: Any) -> Cell:
    """``yes`` / ``NO`` / ``unknown`` (the run ended early before any violation)."""
    if v is True:
        return ("yes", "good")
    if v is False:
        return ("NO", "bad")
    return "unknown"


def _bound_cell(r: dict[str, Any]) -> Cell:
    """The MIET bound, marked where the run's audit found its hypotheses violated."""
    b = r.get("miet_bound")
    a = r.get("assumptions") if isinstance(r.get("assumptions"), dict) else {}
    sd = r.get("sampled_data") if isinstance(r.get("sampled_data"), dict) else {}
    if b is not None and (a.get("held") is False or sd.get("admissible") is False):
        return (f"{fmt(b)} (not guaranteed)", "bad")
    return fmt(b)


def _flag(v: Any, good: bool | None) -> Cell:
    text = fmt(v)
    if good is None:
        return text
    return (text, "good" if good else "bad")


def _params(trigger: Any) -> str:
    if not isinstance(trigger, dict):
        return "-"
    parts = [f"{k}={fmt(v)}" for k, v in trigger.items() if k not in ("label", "type")]
    return ", ".join(parts) or "-"


def _runs(data: dict[str, Any]) -> list[dict[str, Any]]:
    return [r for r in data.get("runs") or [] if isinstance(r, dict)]


_CAPTIONS = {
    "fig1_events.png": (
        "Number of events against time (left) and against the distance to the barrier h at "
        "the event states (right, log scale), as in the paper's Fig. 1."
    ),
    "fig2_phase_h_interevent.png": (
        "As in the paper's Fig. 2. Left: state trajectories; the safe set h >= 0 is shaded, "
        "its boundary h = 0 solid, the boundary h = -b of a superset trigger's set C_b dashed. "
        "Center: h over time. Right: interevent times (log scale) with the MIET bounds dashed."
    ),
    "solves.png": (
        "QP solves per trigger; with a periodic comparison, beside periodic resampling at the "
        "guaranteed period (the MIET bound) and at the tuned period, labelled with "
        "solves(trigger) / solves(periodic)."
    ),
    "inputs.png": "Held inputs u(t) = k(x(t_i)) over time.",
    "pareto.png": (
        "The Pareto picture. Left: QP solves against hold error; right: QP solves against "
        "h_min. One colour and marker per trigger family, filled where the point is "
        "guaranteed, hollow where not, a cross where the verdict is unsafe or unknown; the grey "
        "line is periodic resampling over its periods, the star the tuned period, the red ring "
        "the best guaranteed trigger."
    ),
    "sweep_x0.png": "Initial states of the cases coloured by QP solves; red crosses: unsafe.",
}


def _caption(path: Path) -> str:
    name = path.name
    if name in _CAPTIONS:
        return _CAPTIONS[name]
    if name.startswith("sweep_"):
        return (
            "Sweep: mean QP solves (band: min to max over the cases) and the smallest interevent "
            "time with the MIET bound (dashed), against the swept value."
        )
    return name


# ----------------------------------------------------------------------------------------
# content
# ----------------------------------------------------------------------------------------
def build_blocks(data: dict[str, Any], figures: Sequence[Path], run_dir: Path) -> _Doc:
    """The report of ``data`` as a list of blocks (see :func:`render_markdown`)."""
    name = str(data.get("name") or run_dir.name)
    doc = _Doc(title=f"safefilter report: {name}")
    b = doc.blocks
    if data.get("description"):
        b.append(Para(" ".join(str(data["description"]).split())))
    b.append(
        Para(
            f"safefilter {fmt(data.get('safefilter_version'))}; built from "
            f"{run_dir / 'results.json'} (no simulation at report time)."
        )
    )
    runs = _runs(data)
    figs = list(figures)
    _scenario(b, data)
    _constants(b, data)
    if runs:
        _runs_section(b, data, runs)
        _assumptions_section(b, runs)
    if data.get("comparison"):
        _comparison(b, data)
    if isinstance(data.get("pareto"), dict):
        pareto_fig = [p for p in figs if p.name == "pareto.png"]
        figs = [p for p in figs if p.name != "pareto.png"]
        _pareto(b, data, pareto_fig[0] if pareto_fig else None)
    if "sweep" in data:
        _sweep(b, data, run_dir)
    if figs:
        b.append(Heading(2, "Figures"))
        for p in figs:
            b.append(Image(p, _caption(p)))
    notes = [str(n) for n in data.get("notes") or []]
    if notes:
        b.append(Heading(2, "Notes"))
        b.append(Items(notes))
    bad = [r for r in runs if r.get("status") != "completed"]
    if runs:
        b.append(Heading(2, "Runs that did not complete"))
        if bad:
            items = [
                f"{r.get('label')}: status {r.get('status')}: {r.get('message') or '-'}"
                for r in bad
            ]
            b.append(Items(items))
        else:
            b.append(Para("None: every run reached t_final."))
    if data.get("config"):
        b.append(Heading(2, "Experiment file"))
        b.append(
            Code(_compact_json(data["config"]), summary="the validated experiment file (JSON)")
        )
    return doc


def _compact_json(obj: Any, indent: int = 0) -> str:
    """JSON with dicts one key per line and lists of scalars on one line."""
    pad = "  " * (indent + 1)
    if isinstance(obj, dict) and obj:
        items = [
            f"{pad}{json.dumps(str(k))}: {_compact_json(v, indent + 1)}" for k, v in obj.items()
        ]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(obj, list) and any(isinstance(v, (dict, list)) for v in obj):
        items = [pad + _compact_json(v, indent + 1) for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + "  " * indent + "]"
    return json.dumps(obj, default=str)


def _scenario(b: list[Any], data: dict[str, Any]) -> None:
    scen = data.get("scenario")
    if not isinstance(scen, dict):
        return
    b.append(Heading(2, "Scenario"))
    rows: list[list[Cell]] = []
    system = fmt(scen.get("system"))
    if scen.get("system_name") and scen.get("system_name") != scen.get("system"):
        system += f" ({scen.get('system_name')})"
    rows.append(["system", system])
    rows.append(["states", ", ".join(str(s) for s in scen.get("states") or []) or "-"])
    rows.append(["inputs", ", ".join(str(s) for s in scen.get("inputs") or []) or "-"])
    if scen.get("u_min") is not None or scen.get("u_max") is not None:
        rows.append(["input bounds", f"{fmt(scen.get('u_min'))} <= u <= {fmt(scen.get('u_max'))}"])
    for bar in scen.get("barriers") or []:
        if isinstance(bar, dict):
            expr = bar.get("h")
            rows.append(
                [
                    f"barrier {bar.get('name', 'h')}",
                    str(expr) if expr is not None else "(Python function)",
                ]
            )
    if scen.get("controller"):
        rows.append(["controller", fmt(scen.get("controller"))])
    filt = scen.get("filter")
    if isinstance(filt, dict):
        rows.append(["filter", ", ".join(f"{k}: {fmt(v)}" for k, v in filt.items())])
    rows.append(["x0", fmt(scen.get("x0"))])
    rows.append(["horizon t_final [s]", fmt(scen.get("t_final"))])
    sim = scen.get("simulation")
    if isinstance(sim, dict) and sim:
        rows.append(["simulation", ", ".join(f"{k}={fmt(v)}" for k, v in sim.items())])
    b.append(Table(["item", "value"], rows))


def _constants(b: list[Any], data: dict[str, Any]) -> None:
    const = data.get("constants")
    if not isinstance(const, dict):
        return
    sources = const.get("sources") if isinstance(const.get("sources"), dict) else {}
    b.append(Heading(2, "ISSf constants"))
    rows: list[list[Cell]] = []
    keys = [k for k in const if k != "sources"] + [k for k in sources if k not in const]
    for k in keys:
        src = str(sources.get(k, "-"))
        good = None if src == "-" else not ("estimated" in src or "not certified" in src)
        rows.append(
            [k, fmt(const.get(k)), (src, "good" if good else "warn") if good is not None else src]
        )
    b.append(Table(["constant", "value", "source"], rows))
    b.append(
        Para(
            "alpha: class-K function of the CBF condition; iota: error gain of the ISSf inequality;"
            " "
            "d: strong margin; F: bound on |f(x) + g(x) k(x+e)|. MIET bound of a strong/superset "
            "trigger: tau = sigma d / (L_iota F) (Theorem 1). A constant marked 'estimated' comes "
            "from sampling and is not certified."
        )
    )


def _runs_section(b: list[Any], data: dict[str, Any], runs: list[dict[str, Any]]) -> None:
    b.append(Heading(2, "Runs"))
    rows: list[list[Cell]] = []
    for r in runs:
        ie = r.get("interevent") if isinstance(r.get("interevent"), dict) else {}
        status = r.get("status")
        rows.append(
            [
                str(r.get("label")),
                fmt(r.get("type")),
                _params(r.get("trigger")),
                _flag(status, status == "completed"),
                fmt(r.get("solves")),
                fmt(ie.get("min")),
                fmt(ie.get("mean")),
                _bound_cell(r),
                _flag(r.get("miet_respected"), r.get("miet_respected")),
                fmt(r.get("h_min")),
                _verdict(r.get("safe")),
                fmt(r.get("guaranteed_set")),
                _verdict(r.get("guarantee_met")) if r.get("guaranteed_set") is not None else "-",
                fmt(r.get("hold_error")),
            ]
        )
    header = [
        "trigger", "type", "parameters", "status", "solves", "interevent min [s]",
        "interevent mean [s]", "MIET bound [s]", "MIET respected", "h_min", "safe",
        "guaranteed set", "guarantee met", "hold error",
    ]  # fmt: skip
    b.append(Table(header, rows))
    b.append(
        Para(
            "solves: controller (QP) evaluations including the one at t = 0; h_min: minimum of the "
            "original barrier(s) over the continuous trajectory (monitored between integrator "
            "steps, local minima refined); safe: yes when the run covered its horizon with "
            "h_min >= -1e-9, NO when h < 0 was reached, unknown when the run ended early before "
            "any violation; guaranteed set: what the trigger's theorem keeps invariant (h >= -b "
            "for the superset trigger, none for periodic), guarantee met: the same verdict on "
            "that set; a MIET bound marked 'not guaranteed' is one whose hypotheses (F, the ISSf "
            "inequality, L, the region of the constants) the run's audit found violated (see "
            "Assumptions below); hold error: the integral of |u_held - k(x(t))|^2 along the "
            "trajectory (how stale the held input is)."
        )
    )


def _assumptions_section(b: list[Any], runs: list[dict[str, Any]]) -> None:
    """What each run observed against the hypotheses of its trigger's guarantee."""
    rows: list[list[Cell]] = []
    for r in runs:
        a = r.get("assumptions") if isinstance(r.get("assumptions"), dict) else None
        if not a or a.get("held") is None:
            continue
        obs = a.get("observed") if isinstance(a.get("observed"), dict) else {}
        fv = a.get("first_violation") if isinstance(a.get("first_violation"), dict) else None
        sd = r.get("sampled_data") if isinstance(r.get("sampled_data"), dict) else None
        checked = a.get("checked") if isinstance(a.get("checked"), list) else []
        speed = obs.get("speed_max")
        F = obs.get("F")
        rows.append(
            [
                str(r.get("label")),
                _verdict(a.get("held")),
                ", ".join(str(c) for c in checked) or "-",
                f"{fmt(speed)} / {fmt(F)}" if F is not None else fmt(speed),
                fmt(obs.get("issf_worst_ratio")) if "issf" in checked else "-",
                f"{fmt(obs.get('lipschitz_observed'))} / {fmt(obs.get('lipschitz'))}"
                if "lipschitz" in checked
                else "-",
                "-"
                if sd is None
                else (
                    f"T_s = {fmt(sd.get('sample_period'))}: "
                    + (
                        "admissible"
                        if sd.get("admissible")
                        else f"{fmt(sd.get('resets_not_admissible'))} events not admissible"
                    )
                ),
                "-" if fv is None else f"t = {fmt(fv.get('t'))}: {fv.get('what')}",
            ]
        )
    if not rows:
        return
    b.append(Heading(2, "Assumptions"))
    header = [
        "trigger", "held", "checked", "max |f + g u| / F", "ISSf worst need / iota(|e|)",
        "growth / L", "sampled data", "first violation",
    ]  # fmt: skip
    b.append(Table(header, rows))
    b.append(
        Para(
            "A guarantee is a theorem with hypotheses; each run checks them on its record (the "
            "stored trajectory points and both sides of every event): the largest |f + g u| "
            "against F, the ISSf inequality with the actual error e against iota(|e|) (a worst "
            "ratio above 1 breaks it), the direct trigger's Lipschitz constant against the growth "
            "observed, the region the constants were derived on, and events whose input was "
            "relaxed or held. Where they failed, the MIET bound and the guarantee are not claimed "
            "for that run."
        )
    )


def _comparison(b: list[Any], data: dict[str, Any]) -> None:
    comp = [c for c in data.get("comparison") or [] if isinstance(c, dict)]
    if not comp:
        return
    b.append(Heading(2, "Against periodic resampling"))
    rows: list[list[Cell]] = []
    notes: list[str] = []
    for c in comp:
        g = c.get("periodic_guaranteed") if isinstance(c.get("periodic_guaranteed"), dict) else None
        t = c.get("periodic_tuned") if isinstance(c.get("periodic_tuned"), dict) else None
        lab = str(c.get("label"))
        row: list[Cell] = [
            lab,
            fmt(c.get("solves")),
            fmt(c.get("h_min")),
            _flag(c.get("safe"), c.get("safe")),
            fmt(c.get("miet_bound")),
        ]
        for p, rkey in ((g, "ratio_guaranteed"), (t, "ratio_tuned")):
            if p is None:
                row += ["-", "-", "-", "-"]
                continue
            ok = p.get("safe")
            if p.get("status") not in (None, "completed"):
                ok = False
            row += [
                fmt(p.get("period")),
                fmt(p.get("solves")),
                _flag(p.get("safe"), ok),
                fmt(c.get(rkey)),
            ]
        rows.append(row)
        if c.get("safety"):
            notes.append(f"{lab}: {c.get('safety')}.")
        if g is None:
            reason = c.get("guaranteed_reason") or "the trigger has no MIET bound"
            notes.append(f"{lab}: no guaranteed period ({reason}).")
        elif g.get("status") not in (None, "completed"):
            notes.append(f"{lab}: the guaranteed-period run ended with status {g.get('status')}.")
        if t is not None:
            extra = []
            if t.get("bracket") is not None:
                extra.append(f"bracket {fmt(t.get('bracket'))}")
            if t.get("rtol") is not None:
                extra.append(f"rtol {fmt(t.get('rtol'))}")
            if t.get("iterations") is not None:
                extra.append(f"{fmt(t.get('iterations'))} bisection steps")
            if t.get("unsafe_above") is not None:
                extra.append(f"unsafe at {fmt(t.get('unsafe_above'))} s")
            if t.get("at_bracket_edge"):
                extra.append("safe at the top of the bracket: a longer period may be safe too")
            line = f"{lab}: tuned period T* = {fmt(t.get('period'))} s"
            if t.get("period") is None and t.get("reason"):
                line = f"{lab}: no tuned period: {t.get('reason')}"
            if extra:
                line += " (" + ", ".join(extra) + ")"
            if t.get("note"):
                line += f"; {t.get('note')}"
            notes.append(line + ".")
        elif "periodic_tuned" in c:
            why = f": {c['tuned_reason']}" if c.get("tuned_reason") else ""
            notes.append(f"{lab}: no tuned period{why}.")
    header = [
        "trigger", "solves", "h_min", "safe", "MIET bound [s]",
        "T guaranteed [s]", "solves", "safe", "ratio",
        "T* tuned [s]", "solves", "safe", "ratio",
    ]  # fmt: skip
    b.append(Table(header, rows))
    b.append(
        Para(
            "ratio = solves(trigger) / solves(periodic): below 1 the trigger needs fewer solves. "
            "The guaranteed period is the trigger's MIET bound, for which periodic resampling is "
            "safe by the argument of Theorem 1. The tuned period T* is the largest period found by "
            "bisection for which periodic resampling kept this scenario safe: it holds for this "
            "scenario only (this initial state, horizon and parameters) and guarantees nothing "
            "elsewhere.",
            cls="note",
        )
    )
    if notes:
        b.append(Items(notes))


def _pareto(b: list[Any], data: dict[str, Any], figure: Path | None) -> None:
    par = data["pareto"]
    points = [p for p in par.get("points") or [] if isinstance(p, dict)]
    b.append(Heading(2, "The Pareto picture"))
    b.append(Para(pareto_summary(par)))
    if figure is not None:
        b.append(Image(figure, _caption(figure)))
    rows: list[list[Cell]] = []
    for p in points:
        value = p.get("period") if p.get("periodic") else p.get("value")
        rows.append(
            [
                str(p.get("label")),
                fmt(p.get("family")),
                f"{p.get('param')} = {fmt(value)}" if p.get("param") else "(as in the file)",
                fmt(p.get("solves")),
                fmt(p.get("hold_error")),
                fmt(p.get("h_min")),
                _verdict(p.get("safe")),
                fmt(p.get("miet_bound")),
                _flag(bool(p.get("guaranteed")), bool(p.get("guaranteed"))),
                fmt(p.get("why")),
            ]
        )
    header = [
        "setting", "family", "parameter", "solves", "hold error", "h_min", "safe",
        "MIET bound [s]", "guaranteed", "why",
    ]  # fmt: skip
    b.append(Table(header, rows))
    dom = [d for d in par.get("dominance") or [] if isinstance(d, dict)]
    if dom:
        b.append(Heading(3, "Which guaranteed settings dominate which periodic periods"))
        drows: list[list[Cell]] = []
        for d in dom:
            periods = [fmt(t) for t in d.get("dominates") or []]
            drows.append(
                [
                    str(d.get("label")),
                    fmt(d.get("solves")),
                    fmt(d.get("hold_error")),
                    ", ".join(periods) if periods else "none",
                ]
            )
        b.append(Table(["guaranteed setting", "solves", "hold error", "dominates T [s]"], drows))
    b.append(
        Para(
            f"{par.get('definition') or ''} Tolerance here: hold_tolerance = "
            f"{fmt(par.get('hold_tolerance'))}. Hold error: the integral of |u_held - k(x(t))|^2 "
            "along the trajectory.",
            cls="note",
        )
    )


def _flatten(row: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in row.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _sweep(b: list[Any], data: dict[str, Any], run_dir: Path) -> None:
    b.append(Heading(2, "Sweep"))
    sweep = data.get("sweep")
    rows = read_runs_csv(run_dir)
    if rows is not None:
        cases = {r.get("case") for r in rows}
        b.append(Para(f"{len(cases)} case(s), {len(rows)} run(s) (runs.csv)."))
    if sweep is not None:
        b.append(Code(_compact_json(sweep), summary="sweep definition"))
    agg = [a for a in data.get("aggregate") or [] if isinstance(a, dict)]
    if agg:
        flat = [_flatten(a) for a in agg]
        header: list[str] = []
        for f in flat:
            header += [k for k in f if k not in header]
        trows: list[list[Cell]] = []
        for f in flat:
            trow: list[Cell] = []
            for k in header:
                v = f.get(k)
                if k in ("unsafe", "unsafe_count", "unsafe_cases") and isinstance(v, (int, float)):
                    trow.append(_flag(v, v == 0))
                else:
                    trow.append(fmt(v))
            trows.append(trow)
        b.append(Heading(3, "Aggregate per trigger and swept value"))
        b.append(Table(header, trows))
    if rows:
        counts: dict[str, int] = {}
        for r in rows:
            counts[str(r.get("status"))] = counts.get(str(r.get("status")), 0) + 1
        unsafe = sum(1 for r in rows if r.get("safe") is False)
        b.append(
            Para(
                "status of the runs: "
                + ", ".join(f"{k}: {v}" for k, v in sorted(counts.items()))
                + f"; unsafe runs: {unsafe}."
            )
        )
        failed = [f for f in data.get("failed_cases") or [] if isinstance(f, dict)]
        if failed:
            b.append(Heading(3, "Failed cases (no rows)"))
            b.append(
                Items(
                    [
                        f"case {f.get('case')} (x0 {fmt(f.get('x0'))}, values "
                        f"{fmt(f.get('values'))}): {f.get('error')}"
                        for f in failed[:50]
                    ]
                )
            )
        bad = [r for r in rows if r.get("status") not in ("completed", None)]
        if bad:
            b.append(Heading(3, "Sweep runs that did not complete"))
            items = [
                f"case {r.get('case')}, {r.get('label')}: status {r.get('status')}"
                + (f": {r.get('message')}" if r.get("message") else "")
                for r in bad[:50]
            ]
            if len(bad) > 50:
                items.append(f"... and {len(bad) - 50} more (runs.csv)")
            b.append(Items(items))


# ----------------------------------------------------------------------------------------
# rendering
# ----------------------------------------------------------------------------------------
def _md(text: str) -> str:
    """Text safe inside a Markdown paragraph or table cell."""
    text = " ".join(str(text).split())
    return text.replace("<", "&lt;").replace("|", "\\|")


def _cell_text(c: Cell) -> str:
    return c[0] if isinstance(c, tuple) else c


def render_markdown(doc: _Doc, run_dir: Path) -> str:
    """Markdown text of a report (figures linked by relative path)."""
    out = [f"# {_md(doc.title)}", ""]
    for blk in doc.blocks:
        if isinstance(blk, Heading):
            out += ["#" * blk.level + " " + _md(blk.text), ""]
        elif isinstance(blk, Para):
            out += [("> " if blk.cls == "note" else "") + _md(blk.text), ""]
        elif isinstance(blk, Items):
            out += [f"- {_md(i)}" for i in blk.items] + [""]
        elif isinstance(blk, Table):
            header = [_md(h) or " " for h in blk.header]
            out.append("| " + " | ".join(header) + " |")
            out.append("|" + "|".join("---" for _ in header) + "|")
            for row in blk.rows:
                cells = []
                for c in row:
                    t = _md(_cell_text(c))
                    cells.append(f"**{t}**" if isinstance(c, tuple) and c[1] == "bad" else t)
                out.append("| " + " | ".join(cells) + " |")
            out.append("")
        elif isinstance(blk, Code):
            runs = [len(m) for m in re.findall(r"`+", blk.text)]
            fence = "`" * max(3, max(runs, default=0) + 1)
            if blk.summary:
                out += [_md(blk.summary) + ":", ""]
            out += [fence + "json", blk.text, fence, ""]
        elif isinstance(blk, Image):
            try:
                rel = blk.path.relative_to(run_dir).as_posix()
            except ValueError:
                rel = blk.path.as_posix()
            out += [f"![{_md(blk.path.stem)}]({rel})", "", f"*{_md(blk.caption)}*", ""]
    return "\n".join(out).rstrip() + "\n"


_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1200px; padding: 0 1.5em; color: #222; line-height: 1.45; }
h1 { font-size: 1.6em; border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { font-size: 1.25em; margin-top: 1.8em; border-bottom: 1px solid #ccc; }
h3 { font-size: 1.05em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .88em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: #f0f0f0; }
tr:nth-child(even) td { background: #fafafa; }
td.good { color: #1a7f37; }
td.bad { color: #fff; background: #c62828 !important; font-weight: bold; }
td.warn { color: #8a5a00; background: #fff4d6 !important; }
p.note { background: #eef4fb; border-left: 4px solid #1f77b4; padding: .5em .8em; }
figure { margin: 1.2em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: .9em; color: #444; }
pre { background: #f6f8fa; padding: .8em; overflow-x: auto; font-size: .82em; }
details summary { cursor: pointer; color: #1f4e79; }
"""


def _h(text: Any) -> str:
    return html.escape(str(text), quote=True)


def render_html(doc: _Doc) -> str:
    """A self-contained HTML page: inline CSS, figures as ``data:image/png;base64`` URIs."""
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_h(doc.title)}</title>",
        f"<style>{_CSS}</style>",
        "</head><body>",
        f"<h1>{_h(doc.title)}</h1>",
    ]
    for blk in doc.blocks:
        if isinstance(blk, Heading):
            lvl = min(max(blk.level, 2), 6)
            out.append(f"<h{lvl}>{_h(blk.text)}</h{lvl}>")
        elif isinstance(blk, Para):
            cls = f' class="{_h(blk.cls)}"' if blk.cls else ""
            out.append(f"<p{cls}>{_h(blk.text)}</p>")
        elif isinstance(blk, Items):
            out.append("<ul>" + "".join(f"<li>{_h(i)}</li>" for i in blk.items) + "</ul>")
        elif isinstance(blk, Table):
            head = "".join(f"<th>{_h(h)}</th>" for h in blk.header)
            body = []
            for row in blk.rows:
                tds = []
                for c in row:
                    if isinstance(c, tuple):
                        tds.append(f'<td class="{_h(c[1])}">{_h(c[0])}</td>')
                    else:
                        tds.append(f"<td>{_h(c)}</td>")
                body.append("<tr>" + "".join(tds) + "</tr>")
            thead = f"<thead><tr>{head}</tr></thead>" if any(blk.header) else ""
            out.append(f"<table>{thead}<tbody>{''.join(body)}</tbody></table>")
        elif isinstance(blk, Code):
            pre = f"<pre>{_h(blk.text)}</pre>"
            if blk.summary:
                pre = f"<details><summary>{_h(blk.summary)}</summary>{pre}</details>"
            out.append(pre)
        elif isinstance(blk, Image):
            try:
                b64 = base64.b64encode(blk.path.read_bytes()).decode("ascii")
            except OSError:
                continue
            out.append(
                f'<figure><img src="data:image/png;base64,{b64}" alt="{_h(blk.path.stem)}">'
                f"<figcaption>{_h(blk.caption)}</figcaption></figure>"
            )
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ----------------------------------------------------------------------------------------
# checked loading
# ----------------------------------------------------------------------------------------
def _warn(message: str) -> None:
    warnings.warn(" ".join(message.split()), SafeFilterWarning, stacklevel=4)


def _is_num(v: Any) -> bool:
    return (
        v is None
        or (isinstance(v, (int, float)) and not isinstance(v, bool))
        or v
        in (
            "inf",
            "-inf",
        )
    )


def _kind(v: Any) -> str:
    return "null" if v is None else type(v).__name__


_WANTS = {
    "str": "a string",
    "num": "a number",
    "int": "an integer",
    "bool": "true or false",
    "dict": "a mapping",
    "nums": "a list of numbers",
    "num_or_nums": "a number or a list of numbers",
    "strs": "a list",
    "dicts": "a list of mappings",
}


def _check_fields(rec: dict[str, Any], spec: dict[str, str], where: str) -> None:
    """Drop (or coerce) the entries of ``rec`` whose type does not match ``spec``.

    ``where`` is ``"<file>:"`` for the top level, else ``"<file>: runs[0]"``.
    """
    for key, want in spec.items():
        if key not in rec or rec[key] is None:
            continue
        v = rec[key]
        ok = {
            "str": isinstance(v, str),
            "text": True,
            "num": _is_num(v),
            "int": isinstance(v, int) and not isinstance(v, bool),
            "bool": isinstance(v, bool),
            "dict": isinstance(v, dict),
            "nums": isinstance(v, list) and all(_is_num(x) for x in v),
            "num_or_nums": _is_num(v) or (isinstance(v, list) and all(_is_num(x) for x in v)),
            "strs": isinstance(v, list),
            "dicts": isinstance(v, list),
        }[want]
        path = f"{where} {key}" if where.endswith(":") else f"{where}.{key}"
        if want == "text" and not isinstance(v, str):
            _warn(f"{path}: expected text, got {_kind(v)}; shown as text")
            rec[key] = json.dumps(v, default=str)[:200]
            continue
        if not ok:
            _warn(f"{path}: expected {_WANTS[want]}, got {_kind(v)}; ignored")
            rec[key] = None
            continue
        if want == "strs":
            rec[key] = [x if isinstance(x, str) else str(x) for x in v]
        elif want == "dicts":
            kept = [x for x in v if isinstance(x, dict)]
            if len(kept) != len(v):
                _warn(f"{path}: {len(v) - len(kept)} entries are not mappings; skipped")
            rec[key] = kept


_RUN_FIELDS = {
    "label": "text",
    "type": "str",
    "status": "str",
    "message": "text",
    "solves": "int",
    "h_min": "num",
    "miet_bound": "num",
    "hold_error": "num",
    "guaranteed_set": "text",
    "safe": "bool",
    "miet_respected": "bool",
    "guarantee_met": "bool",
    "interevent": "dict",
    "trigger": "dict",
    "trajectory": "str",
    "run_id": "str",
    "t_end": "num",
}
_SCENARIO_FIELDS = {
    "system": "text",
    "system_name": "text",
    "states": "strs",
    "inputs": "strs",
    "u_min": "num_or_nums",
    "u_max": "num_or_nums",
    "barriers": "dicts",
    "controller": "text",
    "filter": "dict",
    "x0": "nums",
    "t_final": "num",
    "simulation": "dict",
}
_TOP_FIELDS = {
    "name": "text",
    "description": "text",
    "safefilter_version": "text",
    "scenario": "dict",
    "constants": "dict",
    "notes": "strs",
    "runs": "dicts",
    "comparison": "dicts",
    "pareto": "dict",
    "sweep": "dict",
    "aggregate": "dicts",
    "failed_cases": "dicts",
    "summary_table": "text",
    "config": "dict",
}
_COMPARISON_FIELDS = {
    "label": "text",
    "solves": "int",
    "h_min": "num",
    "safe": "bool",
    "miet_bound": "num",
    "ratio_guaranteed": "num",
    "ratio_tuned": "num",
    "periodic_guaranteed": "dict",
    "periodic_tuned": "dict",
    "safety": "text",
    "guaranteed_reason": "text",
    "tuned_reason": "text",
}
_PERIODIC_FIELDS = {
    "period": "num",
    "solves": "int",
    "safe": "bool",
    "status": "str",
    "bracket": "nums",
    "rtol": "num",
    "iterations": "int",
    "unsafe_above": "num",
    "reason": "text",
    "note": "text",
}


def check_results(data: Any, where: str = "results.json") -> dict[str, Any]:
    """A copy of a results record whose entries have the types the report uses.

    Parameters
    ----------
    data : Any
        Parsed ``results.json``.
    where : str
        Name used in the warnings.

    Returns
    -------
    dict
        The checked copy; wrong entries are dropped (or turned into text) with a
        :class:`SafeFilterWarning` each.

    Raises
    ------
    ConfigError
        When ``data`` is not a mapping with a ``runs`` or ``sweep`` key.
    """
    if not isinstance(data, dict) or not ("runs" in data or "sweep" in data):
        raise ConfigError(f"{where}: not a safefilter results file (no 'runs' or 'sweep' key)")
    data = copy.deepcopy(data)
    data = {str(k): v for k, v in data.items()}
    top = f"{where}:"
    _check_fields(data, _TOP_FIELDS, top)
    if data.get("runs") is None and "runs" in data:
        data["runs"] = []
    if "sweep" in data and data["sweep"] is None:
        del data["sweep"]
    for i, run in enumerate(data.get("runs") or []):
        _check_fields(run, _RUN_FIELDS, f"{where}: runs[{i}]")
        ie = run.get("interevent")
        if isinstance(ie, dict):
            _check_fields(ie, {k: "num" for k in ie}, f"{where}: runs[{i}].interevent")
    scen = data.get("scenario")
    if isinstance(scen, dict):
        _check_fields(scen, _SCENARIO_FIELDS, f"{where}: scenario")
    const = data.get("constants")
    if isinstance(const, dict) and "sources" in const:
        _check_fields(const, {"sources": "dict"}, f"{where}: constants")
    for i, c in enumerate(data.get("comparison") or []):
        _check_fields(c, _COMPARISON_FIELDS, f"{where}: comparison[{i}]")
        for key in ("periodic_guaranteed", "periodic_tuned"):
            if isinstance(c.get(key), dict):
                _check_fields(c[key], _PERIODIC_FIELDS, f"{where}: comparison[{i}].{key}")
    par = data.get("pareto")
    if isinstance(par, dict):
        _check_fields(
            par,
            {"points": "dicts", "dominance": "dicts", "best": "dict", "tuned": "dict",
             "best_reason": "text", "definition": "text", "hold_tolerance": "num"},
            f"{where}: pareto",
        )  # fmt: skip
        par["points"] = [p for p in par.get("points") or [] if isinstance(p, dict)]
        for i, p in enumerate(par["points"]):
            _check_fields(
                p,
                {"label": "text", "solves": "int", "hold_error": "num", "h_min": "num",
                 "miet_bound": "num", "period": "num", "value": "num", "why": "text"},
                f"{where}: pareto.points[{i}]",
            )  # fmt: skip
    for i, a in enumerate(data.get("aggregate") or []):
        _check_fields(a, {"label": "text"}, f"{where}: aggregate[{i}]")
    sweep = data.get("sweep")
    if isinstance(sweep, dict):
        _check_fields(
            sweep, {"keys": "strs", "values": "dict", "columns": "strs"}, f"{where}: sweep"
        )
    return data


def load_checked_results(run_dir: str | Path) -> dict[str, Any]:
    """Read ``run_dir/results.json`` and check it (:func:`check_results`).

    Raises
    ------
    ConfigError
        When the file is missing, not JSON, nested too deeply, or not a results record.
    """
    from .figures.common import read_results_json

    path = Path(run_dir) / "results.json"
    return check_results(read_results_json(path), where=str(path))


#: Arrays of a trajectory file: name -> (allowed ndim, the array whose length it shares).
_TRAJ_ARRAYS = {
    "t": ((1,), None),
    "x": ((1, 2), "t"),
    "h": ((1, 2), "t"),
    "event_times": ((1,), None),
    "inputs": ((1, 2), "event_times"),
    "event_states": ((1, 2), "event_times"),
    "solve_times": ((1,), "event_times"),
}


def _trajectory_problem(path: Path, run_id: Any) -> str | None:
    """Why the trajectory file cannot be used, or None when it is sound."""
    try:
        if not path.is_file():
            return "missing or not a file"
        with open(path, "rb") as fh:  # numpy leaks its own handle on a bad zip
            loaded = np.load(fh, allow_pickle=False)
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                return "not an .npz archive (a single array)"
            with loaded as npz:
                arrays = {k: npz[k] for k in npz.files if k in _TRAJ_ARRAYS or k == "run_id"}
    except Exception as exc:  # noqa: BLE001 - truncated, empty, foreign: all mean skip
        return f"cannot read it ({type(exc).__name__}: {' '.join(str(exc).split())[:120]})"
    for name, (ndims, partner) in _TRAJ_ARRAYS.items():
        arr = arrays.get(name)
        if arr is None:
            continue
        if arr.dtype.kind not in "biuf":
            return f"array {name!r} is not numeric ({arr.dtype})"
        if arr.ndim not in ndims:
            return f"array {name!r} has {arr.ndim} dimensions"
        ref = arrays.get(partner) if partner else None
        if ref is not None and arr.shape[0] != ref.shape[0]:
            return f"array {name!r} has {arr.shape[0]} rows, {partner!r} has {ref.shape[0]}"
    if isinstance(run_id, str) and "run_id" in arrays and str(arrays["run_id"]) != run_id:
        return "it belongs to another run (run_id differs from results.json)"
    return None


def _check_trajectories(run_dir: Path, data: dict[str, Any]) -> None:
    """Drop the ``trajectory`` of every run whose file is damaged or foreign (with a warning)."""
    for run in data.get("runs") or []:
        rel = run.get("trajectory")
        if not isinstance(rel, str):
            continue
        if not resolves_inside(run_dir, Path(rel)):
            _warn(f"{rel}: trajectory path outside the run folder, skipped")
            run["trajectory"] = None
            continue
        problem = _trajectory_problem(run_dir / rel, run.get("run_id"))
        if problem is not None:
            _warn(f"{run_dir / rel}: trajectory of {run.get('label')!s} skipped: {problem}")
            run["trajectory"] = None


def write_report(run_dir: str | Path, *, first: int | None = None) -> list[Path]:
    """Write the figures, ``report.md`` and ``report.html`` of a run folder.

    Works from the saved results alone (``results.json``, ``trajectories/*.npz``,
    ``runs.csv`` of sweeps); nothing is simulated.

    Parameters
    ----------
    run_dir : path
        A run folder written by ``safefilter run``.
    first : int, optional
        Plot only the first ``first`` interevent times (the paper shows 999); all by default.

    Returns
    -------
    list of Path
        The figure files, then report.md and report.html.

    Damaged entries of results.json and damaged trajectory files are skipped with a
    :class:`~safefilter.errors.SafeFilterWarning` (see :func:`check_results`).

    Raises
    ------
    ConfigError
        When ``run_dir/results.json`` is missing or unreadable.
    RunFolderBusyError
        When a run is writing into the folder.
    """
    from .folders import checked_subdir, run_folder_lock

    run_dir = Path(run_dir)
    if not (run_dir / "results.json").is_file():
        load_checked_results(run_dir)  # the one-line error, before a lock file is made
    with run_folder_lock(run_dir):
        return _write_report_locked(run_dir, first, checked_subdir)


def _write_report_locked(run_dir: Path, first: int | None, checked_subdir: Any) -> list[Path]:
    data = load_checked_results(run_dir)
    _check_trajectories(run_dir, data)
    checked_subdir(run_dir, "figures")
    figures = write_figures(run_dir, first=first, data=data)
    doc = build_blocks(data, figures, run_dir)
    md_path = run_dir / "report.md"
    html_path = run_dir / "report.html"
    _write_text(md_path, render_markdown(doc, run_dir))
    _write_text(html_path, render_html(doc))
    return [*figures, md_path, html_path]

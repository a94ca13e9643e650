"""Sweep figures: solves and the smallest interevent time against a swept key, and the
initial states of an initial-state sweep coloured by solves."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from .common import _empty, _legend, _text, num, trigger_colours

# ----------------------------------------------------------------------------------------
# sweeps
# ----------------------------------------------------------------------------------------
_KNOWN_COLUMNS = {
    "case",
    "label",
    "type",
    "status",
    "message",
    "solves",
    "h_min",
    "safe",
    "interevent_min",
    "interevent_mean",
    "interevent_max",
    "interevent_median",
    "miet_bound",
    "miet_respected",
    "t_end",
    "hold_error",
    "wall_time_s",
    "error",
    "seed",
}


def sweep_keys(data: dict[str, Any], rows: list[dict[str, Any]] | None) -> list[str]:
    """The swept numeric keys of a sweep (columns of runs.csv), ``x0`` columns excluded."""
    if not rows:
        return []
    columns = list(rows[0].keys())
    sweep = data.get("sweep")
    declared: list[str] = []
    if isinstance(sweep, dict):
        vals = sweep.get("values")
        if isinstance(vals, dict):
            declared = [str(k) for k in vals]
        elif isinstance(sweep.get("keys"), list):
            declared = [str(k) for k in sweep["keys"]]
    keys = [k for k in declared if k in columns]
    if not keys:
        keys = [c for c in columns if c not in _KNOWN_COLUMNS and not c.startswith("x0")]
    out = []
    for k in keys:
        vals = [r.get(k) for r in rows]
        if any(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            out.append(k)
    return out


def _group(rows: list[dict[str, Any]], key: str) -> dict[str, dict[float, list[dict[str, Any]]]]:
    out: dict[str, dict[float, list[dict[str, Any]]]] = {}
    for r in rows:
        v = r.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        out.setdefault(str(r.get("label")), {}).setdefault(float(v), []).append(r)
    return out


def plot_sweep(
    data: dict[str, Any],
    rows: list[dict[str, Any]],
    key: str,
    ax: Sequence[Axes] | None = None,
) -> tuple[Figure, Sequence[Axes]]:
    """Solves and minimum interevent time against one swept key, one line per trigger.

    Left: mean solves over the cases with that value (band: min to max), unsafe cases
    marked with a red cross. Right: the smallest observed interevent time and the MIET
    bound (dashed) against the key, log scale.

    Parameters
    ----------
    data : dict
        results.json of the sweep.
    rows : list of dict
        Per-case rows (:func:`read_runs_csv`).
    key : str
        A swept key, a column of ``rows``.
    ax : pair of Axes, optional

    Returns
    -------
    (Figure, (Axes, Axes))
    """
    if ax is None:
        fig = Figure(figsize=(10.0, 3.8), layout="constrained")
        axes = fig.subplots(1, 2)
    else:
        axes = list(ax)
        fig = axes[0].figure
    a_s, a_m = axes[0], axes[1]
    groups = _group(rows, key)
    cols = trigger_colours(list(groups))
    types = {str(r.get("label")): r.get("type") for r in rows}
    allsolves: list[float] = []
    unsafe_label = False
    any_m = False
    for lab, by in groups.items():
        xs = np.array(sorted(by))
        c = cols[lab]
        s = [[num(r.get("solves")) for r in by[v]] for v in xs]
        mean = np.array([np.nanmean(v) if np.any(np.isfinite(v)) else np.nan for v in s])
        lo = np.array([np.nanmin(v) if np.any(np.isfinite(v)) else np.nan for v in s])
        hi = np.array([np.nanmax(v) if np.any(np.isfinite(v)) else np.nan for v in s])
        a_s.plot(xs, mean, "o-", color=c, ms=3.5, lw=1.3, label=_text(lab))
        allsolves += [v for v in np.concatenate([lo, hi]) if np.isfinite(v) and v > 0]
        if np.any(hi > lo):
            a_s.fill_between(xs, lo, hi, color=c, alpha=0.18, lw=0)
        bad = np.array([sum(1 for r in by[v] if r.get("safe") is False) for v in xs])
        if np.any(bad > 0):
            a_s.plot(
                xs[bad > 0],
                mean[bad > 0],
                "x",
                color="red",
                ms=8,
                mew=2,
                label=None if unsafe_label else "unsafe case(s)",
            )
            unsafe_label = True
        ie = np.array([_nanmin([num(r.get("interevent_min")) for r in by[v]]) for v in xs])
        mb = np.array([_nanmin([num(r.get("miet_bound")) for r in by[v]]) for v in xs])
        ok = np.isfinite(ie) & (ie > 0)
        if np.any(ok):
            a_m.plot(
                xs[ok], ie[ok], "o-", color=c, ms=3.5, lw=1.3, label=f"{_text(lab)}: min interevent"
            )
            any_m = True
        okb = np.isfinite(mb) & (mb > 0)
        if types.get(lab) == "periodic":
            okb[:] = False  # a period is its own bound: the solid line already shows it
        if np.any(okb):
            a_m.plot(
                xs[okb], mb[okb], "--", color=c, lw=1.4, zorder=4, label=f"{_text(lab)}: MIET bound"
            )
            any_m = True
    kname = _text(key, 60)
    a_s.set_xlabel(kname)
    a_s.set_ylabel("QP solves (mean, min-max band)")
    if allsolves and max(allsolves) / min(allsolves) > 20:
        a_s.set_yscale("log")
    a_s.set_title(f"solves against {kname}")
    a_s.grid(True, alpha=0.3)
    _legend(a_s)
    if any_m:
        a_m.set_yscale("log")
        _legend(a_m)
    else:
        _empty(a_m, "no interevent times")
    a_m.set_xlabel(kname)
    a_m.set_ylabel("time [s]")
    a_m.set_title("smallest interevent time and MIET bound")
    a_m.grid(True, which="both", alpha=0.3)
    return fig, axes


def _nanmin(v: Sequence[float]) -> float:
    a = np.asarray(v, dtype=float)
    return float(np.nanmin(a)) if np.any(np.isfinite(a)) else math.nan


def plot_sweep_x0(
    data: dict[str, Any], rows: list[dict[str, Any]], *, max_panels: int = 4
) -> tuple[Figure, Sequence[Axes]] | None:
    """For initial-state sweeps: the initial states of the cases coloured by solves, per trigger.

    Uses the first two numeric ``x0...`` columns of ``rows``; ``None`` when there are none.
    """
    if not rows:
        return None
    xcols = [c for c in rows[0] if c.startswith("x0") and isinstance(rows[0].get(c), (int, float))]
    if len(xcols) < 2:
        return None
    labels = list(dict.fromkeys(str(r.get("label")) for r in rows))[:max_panels]
    fig = Figure(figsize=(3.6 * len(labels) + 0.8, 3.5), layout="constrained")
    axes = list(np.atleast_1d(fig.subplots(1, len(labels), sharex=True, sharey=True)))
    allv = np.array([num(r.get("solves")) for r in rows if str(r.get("label")) in labels])
    fin = allv[np.isfinite(allv)]
    vmin, vmax = (float(fin.min()), float(fin.max())) if fin.size else (0.0, 1.0)
    sc = None
    for a, lab in zip(axes, labels, strict=False):
        rs = [r for r in rows if str(r.get("label")) == lab]
        X = np.array([[num(r.get(xcols[0])), num(r.get(xcols[1]))] for r in rs])
        v = np.array([num(r.get("solves")) for r in rs])
        sc = a.scatter(
            X[:, 0], X[:, 1], c=v, cmap="viridis", vmin=vmin, vmax=max(vmax, vmin + 1), s=14
        )
        bad = np.array([r.get("safe") is False for r in rs])
        if bad.any():
            a.plot(X[bad, 0], X[bad, 1], "x", color="red", ms=6, label="unsafe")
            _legend(a)
        a.set_title(_text(lab))
        a.set_xlabel(_text(xcols[0]))
        a.grid(True, alpha=0.3)
    axes[0].set_ylabel(_text(xcols[1]))
    if sc is not None:
        fig.colorbar(sc, ax=axes, label="QP solves")
    return fig, axes

"""Comparison figures of one run folder: solves per trigger against periodic resampling, and
the held inputs of every trigger."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from .common import (
    Trajectories,
    _colours,
    _empty,
    _legend,
    _math_name,
    _new_axes,
    _runs,
    _styles,
    _text,
    num,
)


# ----------------------------------------------------------------------------------------
# solves against periodic resampling
# ----------------------------------------------------------------------------------------
def _fmt_ratio(r: Any) -> str:
    v = num(r)
    if not math.isfinite(v):
        return ""
    return f"ratio {v:.2g}" if v < 10 else f"ratio {v:.0f}"


def plot_solves(data: dict[str, Any], ax: Axes | None = None) -> tuple[Figure, Axes]:
    """Solves per trigger, beside periodic resampling at the guaranteed and tuned periods.

    With a ``comparison`` in the results each non-periodic trigger gets three bars:
    its own solves, periodic resampling at its MIET bound (guaranteed) and at the
    tuned period (the largest safe one found for this scenario); the periodic bars
    are labelled with the ratio ``solves(trigger) / solves(periodic)``. Without it,
    one bar per run. Unsafe runs are hatched.

    Returns
    -------
    (Figure, Axes)
    """
    comp = [c for c in data.get("comparison") or [] if isinstance(c, dict)]
    cols = _colours(data)
    groups: list[tuple[str, list[tuple[str, float, str, bool, str]]]] = []
    if comp:
        for c in comp:
            lab = str(c.get("label"))
            bars = [
                (
                    "trigger",
                    num(c.get("solves")),
                    cols.get(lab, "C0"),
                    c.get("safe") is not False,
                    "",
                )
            ]
            for key, name, shade, rkey in (
                ("periodic_guaranteed", "periodic, guaranteed T", "0.45", "ratio_guaranteed"),
                ("periodic_tuned", "periodic, tuned T*", "0.75", "ratio_tuned"),
            ):
                p = c.get(key)
                if isinstance(p, dict):
                    safe = (
                        p.get("safe") is not False and p.get("status", "completed") == "completed"
                    )
                    bars.append((name, num(p.get("solves")), shade, safe, _fmt_ratio(c.get(rkey))))
                else:
                    bars.append((name, math.nan, shade, True, "n/a"))
            groups.append((lab, bars))
    else:
        for r in _runs(data):
            lab = str(r.get("label"))
            groups.append(
                (
                    lab,
                    [
                        (
                            "solves",
                            num(r.get("solves")),
                            cols.get(lab, "C0"),
                            r.get("safe") is not False,
                            "",
                        )
                    ],
                )
            )
    nb = max((len(b) for _, b in groups), default=1)
    fig, ax = _new_axes(ax, (max(4.5, 1.2 + 1.1 * len(groups) * (1 + 0.5 * (nb - 1))), 3.8))
    if not groups:
        _empty(ax, "no runs")
        return fig, ax
    width = 0.8 / nb
    vals = [v for _, bars in groups for _, v, *_ in bars if math.isfinite(v) and v > 0]
    logy = bool(vals) and max(vals) / min(vals) > 50
    seen: set[str] = set()
    for g, (_lab, bars) in enumerate(groups):
        for k, (name, v, colour, safe, ann) in enumerate(bars):
            xpos = g + (k - (len(bars) - 1) / 2) * width
            if not math.isfinite(v):
                ax.text(
                    xpos,
                    0.5,
                    "n/a",
                    ha="center",
                    va="bottom",
                    fontsize="x-small",
                    rotation=90,
                    transform=ax.get_xaxis_transform(),
                )
                continue
            legend = name if (comp and k > 0 and name not in seen) else None
            if legend:
                seen.add(name)
            ax.bar(
                xpos,
                v,
                width * 0.92,
                color=colour,
                edgecolor="k",
                linewidth=0.6,
                hatch=None if safe else "xx",
                label=legend,
            )
            txt = f"{v:.0f}" + (f"\n{ann}" if ann else "") + ("" if safe else "\nUNSAFE")
            ax.annotate(
                txt,
                (xpos, v),
                xytext=(0, 2),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize="x-small",
            )
    ax.set_xticks(range(len(groups)), [_text(g[0], 18) for g in groups])
    if logy:
        ax.set_yscale("log")
        ax.set_ylim(min(vals) / 2, max(vals) * 8)
    else:
        ax.set_ylim(0, (max(vals) if vals else 1) * 1.3)
    ax.set_ylabel("QP solves (controller evaluations)")
    ax.set_title("solves per trigger" + (" against periodic resampling" if comp else ""))
    ax.grid(True, axis="y", which="both", alpha=0.3)
    if comp:
        handles, names = ax.get_legend_handles_labels()
        order = sorted(range(len(names)), key=lambda k: "guaranteed" not in names[k])
        if handles:
            ax.legend(
                [handles[k] for k in order],
                [names[k] for k in order],
                fontsize="small",
                framealpha=0.85,
                loc="upper right",
            )
        ax.text(
            0.01,
            0.98,
            "ratio = solves(trigger) / solves(periodic)",
            transform=ax.transAxes,
            fontsize="x-small",
            va="top",
            color="0.3",
        )
    return fig, ax


def plot_inputs(
    data: dict[str, Any],
    trajs: Trajectories,
    ax: Sequence[Axes] | None = None,
    *,
    max_inputs: int = 4,
) -> tuple[Figure, Sequence[Axes]]:
    """Held inputs ``u_i`` over time (step plots), one panel per input (at most ``max_inputs``).

    Returns
    -------
    (Figure, list of Axes)
    """
    names = [str(s) for s in (data.get("scenario") or {}).get("inputs") or []]
    m = max(1, min(len(names) or 1, max_inputs))
    if ax is None:
        fig = Figure(figsize=(6.0, 2.2 + 1.6 * m), layout="constrained")
        axes = list(np.atleast_1d(fig.subplots(m, 1, sharex=True)))
    else:
        axes = list(ax) if isinstance(ax, Sequence) else [ax]
        fig = axes[0].figure
    sty = _styles(data)
    drawn = False
    for run in _runs(data):
        lab = str(run.get("label"))
        tr = trajs.get(lab)
        if tr is None or tr["inputs"].size == 0:
            continue
        ev, u = tr["event_times"], tr["inputs"]
        t_end = num(run.get("t_end"))
        t_end = t_end if math.isfinite(t_end) and t_end >= ev[-1] else ev[-1]
        tt = np.append(ev, t_end)
        for k, a in enumerate(axes[: u.shape[1]]):
            a.step(
                tt, np.append(u[:, k], u[-1, k]), where="post", label=_text(lab), **sty.get(lab, {})
            )
        drawn = True
    if not drawn:
        _empty(axes[0], "no inputs saved")
        return fig, axes
    for k, a in enumerate(axes):
        name = names[k] if k < len(names) else f"u{k + 1}"
        a.set_ylabel(f"${_math_name(name)}$ (held)")
        a.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time $t$ [s]")
    axes[0].set_title("held inputs $u(t) = k(x(t_i))$")
    _legend(axes[0])
    return fig, axes

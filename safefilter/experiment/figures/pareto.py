"""The Pareto picture of a run folder: QP solves against hold error and against ``h_min``.

Drawn from ``results.json["pareto"]`` only (see :mod:`safefilter.experiment.pareto`):
one colour and marker per trigger family, filled markers for guaranteed points and
hollow ones for unguaranteed points (a cross for an unsafe or unknown verdict),
periodic resampling as a line through its periods, the tuned period and the best
guaranteed trigger ringed.
"""

from __future__ import annotations

import math
from typing import Any

from matplotlib.axes import Axes
from matplotlib.figure import Figure

from .common import _PALETTE, _empty, _text, num

__all__ = ["plot_pareto", "pareto_points"]

_MARKERS = ("o", "s", "D", "^", "v", "P", "X", "<", ">", "h")


def pareto_points(data: dict[str, Any]) -> list[dict[str, Any]]:
    """The points of ``data["pareto"]`` that are mappings (an empty list when absent)."""
    par = data.get("pareto") if isinstance(data.get("pareto"), dict) else {}
    return [p for p in par.get("points") or [] if isinstance(p, dict)]


def _positive(v: Any) -> bool:
    x = num(v)
    return math.isfinite(x) and x > 0


def plot_pareto(
    data: dict[str, Any], axes: tuple[Axes, Axes] | None = None
) -> tuple[Figure, tuple[Axes, Axes]]:
    """Solves against hold error (left, log-log) and against ``h_min`` (right).

    Parameters
    ----------
    data : dict
        results.json content with a ``pareto`` entry.
    axes : (Axes, Axes), optional
        Where to draw; a new figure otherwise.

    Returns
    -------
    (Figure, (Axes, Axes))
    """
    if axes is None:
        fig = Figure(figsize=(11.0, 4.2), layout="constrained")
        ax_e, ax_h = fig.subplots(1, 2)
    else:
        ax_e, ax_h = axes
        fig = ax_e.figure
    points = pareto_points(data)
    if not points:
        _empty(ax_e, "no pareto block in this run")
        _empty(ax_h, "no pareto block in this run")
        return fig, (ax_e, ax_h)
    par = data["pareto"]
    best = par.get("best") if isinstance(par.get("best"), dict) else None
    tuned = par.get("tuned") if isinstance(par.get("tuned"), dict) else None
    families: list[str] = []
    for p in points:
        fam = str(p.get("family"))
        if not p.get("periodic") and fam not in families:
            families.append(fam)
    style = {
        fam: (_PALETTE[(i + 1) % len(_PALETTE)], _MARKERS[i % len(_MARKERS)])
        for i, fam in enumerate(families)
    }
    periodic = sorted(
        (p for p in points if p.get("periodic") and _positive(p.get("solves"))),
        key=lambda p: num(p.get("period")),
    )
    for ax, ykey in ((ax_e, "hold_error"), (ax_h, "h_min")):
        # the periodic curve
        xs = [num(p.get("solves")) for p in periodic]
        ys = [num(p.get(ykey)) for p in periodic]
        ax.plot(xs, ys, "-", color="0.45", lw=1.2, zorder=1, label="periodic resampling")
        for p, x, y in zip(periodic, xs, ys):
            _marker(ax, x, y, "0.3", "o", p)
        # the families
        for fam in families:
            colour, marker = style[fam]
            fam_pts = sorted(
                (p for p in points if not p.get("periodic") and str(p.get("family")) == fam),
                key=lambda p: num(p.get("solves")),
            )
            first = True
            for p in fam_pts:
                x, y = num(p.get("solves")), num(p.get(ykey))
                if not (math.isfinite(x) and math.isfinite(y)):
                    continue
                _marker(ax, x, y, colour, marker, p, label=_text(fam) if first else None)
                first = False
        if tuned is not None and _positive(tuned.get("solves")):
            ax.scatter(
                [num(tuned.get("solves"))], [num(tuned.get(ykey))], s=180, marker="*",
                facecolors="none", edgecolors="k", lw=1.2, zorder=5,
                label=f"tuned period T* = {num(tuned.get('period')):.3g} s",
            )  # fmt: skip
        if best is not None and _positive(best.get("solves")):
            ax.scatter(
                [num(best.get("solves"))], [num(best.get(ykey))], s=260, marker="o",
                facecolors="none", edgecolors="crimson", lw=1.8, zorder=6,
                label=f"best guaranteed: {_text(best.get('label'), 28)}",
            )  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlabel("QP solves")
        ax.grid(True, which="both", alpha=0.25)
    pos = [num(p.get("hold_error")) for p in points if _positive(p.get("hold_error"))]
    if pos:
        ax_e.set_yscale("log")
    ax_e.set_ylabel(r"hold error $\int |u_{held} - k(x)|^2\,dt$")
    ax_h.set_ylabel(r"$h_{\min}$ (continuous trajectory)")
    ax_h.axhline(0.0, color="k", lw=0.8, ls=":")
    ax_e.set_title("solves against hold error", fontsize="medium")
    ax_h.set_title("solves against h_min", fontsize="medium")
    # one legend: families, periodic, tuned, best, and the fill convention
    from matplotlib.lines import Line2D

    handles, labels = ax_e.get_legend_handles_labels()
    handles += [
        Line2D([], [], ls="", marker="o", color="0.3", mfc="0.3", label="guaranteed (filled)"),
        Line2D([], [], ls="", marker="o", color="0.3", mfc="none", label="not guaranteed (hollow)"),
        Line2D([], [], ls="", marker="x", color="0.3", label="unsafe or unknown verdict"),
    ]
    labels = [h.get_label() for h in handles]
    ax_h.legend(handles, labels, fontsize="x-small", framealpha=0.85, loc="best")
    return fig, (ax_e, ax_h)


def _marker(
    ax: Axes,
    x: float,
    y: float,
    colour: str,
    marker: str,
    p: dict[str, Any],
    label: str | None = None,
) -> None:
    if not (math.isfinite(x) and math.isfinite(y)):
        return
    if p.get("safe") is not True:
        ax.scatter([x], [y], marker="x", color=colour, s=40, zorder=4, label=label)
    elif p.get("guaranteed"):
        ax.scatter([x], [y], marker=marker, color=colour, s=36, zorder=4, label=label)
    else:
        ax.scatter(
            [x], [y], marker=marker, facecolors="none", edgecolors=colour, s=36, lw=1.3,
            zorder=4, label=label,
        )  # fmt: skip

"""The paper's figures: Fig. 1 (events) and the three panels of Fig. 2 (phase portrait with
the safe set, ``h`` over time, interevent times with the MIET bounds)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from .common import (
    _SAFE_FILL,
    Trajectories,
    _barrier_functions,
    _colours,
    _decimate,
    _empty,
    _h_at_events,
    _h_label,
    _h_min_rows,
    _legend,
    _math_name,
    _new_axes,
    _runs,
    _styles,
    _superset_b,
    _text,
    num,
)


# ----------------------------------------------------------------------------------------
# Fig. 1: events
# ----------------------------------------------------------------------------------------
def plot_events(
    data: dict[str, Any], trajs: Trajectories, ax: Sequence[Axes] | None = None
) -> tuple[Figure, Sequence[Axes]]:
    """The paper's Fig. 1: number of events against time and against ``h`` at the events.

    Parameters
    ----------
    data : dict
        results.json content.
    trajs : dict
        From :func:`load_trajectories`.
    ax : pair of Axes, optional
        Where to draw (time panel, distance panel); new figure when omitted.

    Returns
    -------
    (Figure, (Axes, Axes))
    """
    if ax is None:
        fig = Figure(figsize=(9.0, 3.6), layout="constrained")
        axes = fig.subplots(1, 2)
    else:
        axes = list(ax)
        fig = axes[0].figure
    a_t, a_h = axes[0], axes[1]
    sty = _styles(data)
    funcs = _barrier_functions(data)
    any_nonpos = False
    drawn = False
    for run in _runs(data):
        lab = str(run.get("label"))
        tr = trajs.get(lab)
        if tr is None or tr["event_times"].size == 0:
            continue
        ev = tr["event_times"]
        count = np.arange(1, ev.size + 1)
        t_end = num(run.get("t_end"))
        t_plot = np.append(ev, t_end if math.isfinite(t_end) and t_end >= ev[-1] else ev[-1])
        c_plot = np.append(count, count[-1])
        st = sty.get(lab, {})
        a_t.step(t_plot, c_plot, where="post", label=f"{_text(lab)} ({ev.size} events)", **st)
        hev = _h_at_events(tr, funcs)
        ok = np.isfinite(hev)
        any_nonpos |= bool(np.any(hev[ok] <= 0))
        a_h.plot(hev[ok], count[ok], label=_text(lab), **st)
        drawn = True
    if not drawn:
        _empty(a_t, "no trajectories saved")
        _empty(a_h, "no trajectories saved")
        return fig, axes
    a_t.set_xlabel("time $t$ [s]")
    a_t.set_ylabel("number of events")
    a_t.set_title("events over time")
    a_t.grid(True, alpha=0.3)
    _legend(a_t, loc="upper left")
    if any_nonpos:
        a_h.set_xscale("symlog", linthresh=1e-3)
        a_h.axvline(0.0, color="k", lw=0.8)
    else:
        a_h.set_xscale("log")
    a_h.set_xlabel(_h_label(data).replace("x)", r"x(t_i))") + " at the events")
    a_h.set_ylabel("number of events")
    a_h.set_title("events against the distance to the barrier")
    a_h.grid(True, which="both", alpha=0.3)
    _legend(a_h, loc="upper right")
    return fig, axes


# ----------------------------------------------------------------------------------------
# Fig. 2: phase portrait, h over time, interevent times
# ----------------------------------------------------------------------------------------
def _choose_pair(
    data: dict[str, Any], trajs: Trajectories, funcs: list[Any] | None
) -> tuple[int, int]:
    states = [str(s) for s in (data.get("scenario") or {}).get("states") or []]
    n = len(states)
    if n <= 2:
        return 0, min(1, max(n - 1, 0))
    chosen: list[int] = []
    if funcs is not None:
        used = set()
        for f in funcs:
            used |= set(f.free_names)
        chosen = [i for i, s in enumerate(states) if s in used][:2]
    if len(chosen) < 2:
        xs = [tr["x"] for tr in trajs.values() if tr["x"].ndim == 2 and tr["x"].shape[1] == n]
        spread = np.ptp(np.concatenate(xs), axis=0) if xs else np.zeros(n)
        for i in np.argsort(-spread, kind="stable"):
            if int(i) not in chosen:
                chosen.append(int(i))
            if len(chosen) == 2:
                break
    return chosen[0], chosen[1]


def plot_phase(
    data: dict[str, Any],
    trajs: Trajectories,
    ax: Axes | None = None,
    *,
    pair: tuple[int, int] | None = None,
    grid: int = 241,
) -> tuple[Figure, Axes]:
    """Phase portrait with the safe set (Fig. 2, left).

    Draws the trajectory of every trigger in the plane of two states, the boundary
    ``h = 0`` (from the barrier expressions of results.json, evaluated with
    :class:`~safefilter.expressions.ScalarExpression` on a grid; the safe set is shaded)
    and, for superset triggers, the boundary ``h = -b`` of the enlarged set ``C_b``
    (dashed). With one state, ``x`` is drawn against time with the levels where
    ``h = 0``.

    Parameters
    ----------
    data, trajs
        See :func:`plot_events`.
    ax : Axes, optional
    pair : (int, int), optional
        Indices of the states on the axes (default: the states the barriers depend on,
        else the two that vary most). Other states are fixed at ``x0`` for the contour.
    grid : int
        Grid points per axis for the contour.

    Returns
    -------
    (Figure, Axes)
    """
    fig, ax = _new_axes(ax, (4.4, 4.0))
    scen = data.get("scenario") or {}
    states = [str(s) for s in scen.get("states") or []]
    n = len(states)
    cols = _colours(data)
    sty = _styles(data)
    funcs = _barrier_functions(data)
    runs = [r for r in _runs(data) if str(r.get("label")) in trajs]
    if not runs or n == 0:
        _empty(ax, "no trajectories saved")
        return fig, ax
    if n == 1:
        return _plot_phase_1d(data, trajs, ax, funcs, cols)
    i, j = pair if pair is not None else _choose_pair(data, trajs, funcs)
    pts = []
    for run in runs:
        tr = trajs[str(run.get("label"))]
        x = tr["x"]
        if x.ndim != 2 or x.shape[1] != n or x.shape[0] == 0:
            continue
        idx = _decimate(x.shape[0])
        xs = x[idx]
        pts.append(xs[:, [i, j]])
        ax.plot(
            xs[:, i], xs[:, j], label=_text(run.get("label")), **sty.get(str(run.get("label")), {})
        )
    x0 = np.asarray([num(v) for v in scen.get("x0") or []], dtype=float)
    if x0.size == n and np.all(np.isfinite(x0)):
        ax.plot(x0[i], x0[j], "o", color="k", ms=4, zorder=5, label=r"$x_0$")
    note = None
    equal = False
    if pts:
        allp = np.concatenate(pts)
        lo, hi = np.nanmin(allp, axis=0), np.nanmax(allp, axis=0)
        span = np.where(hi - lo > 1e-9, hi - lo, 1.0)
        # equal axes when the two spans are comparable (likely the same units)
        equal = bool(0.4 < span[0] / span[1] < 2.5)
        if equal:
            mid, half = (lo + hi) / 2, np.full(2, span.max() / 2)
            lo, hi, span = mid - half, mid + half, 2 * half
        lo, hi = lo - 0.3 * span, hi + 0.3 * span
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    if funcs is not None and pts:
        gx = np.linspace(lo[0], hi[0], grid)
        gy = np.linspace(lo[1], hi[1], grid)
        X, Y = np.meshgrid(gx, gy)
        base = x0 if x0.size == n and np.all(np.isfinite(x0)) else np.zeros(n)
        P = np.tile(base, (X.size, 1))
        P[:, i] = X.ravel()
        P[:, j] = Y.ravel()
        try:
            with np.errstate(all="ignore"):
                H = np.min(np.stack([f.batch(P) for f in funcs], axis=1), axis=1).reshape(X.shape)
        except Exception:  # noqa: BLE001
            H = None
        if H is not None and np.any(np.isfinite(H)):
            Hf = np.where(np.isfinite(H), H, -np.inf)
            if np.nanmax(Hf) > 0:
                ax.contourf(X, Y, Hf, levels=[0.0, np.inf], colors=[_SAFE_FILL], zorder=0)
            if np.nanmin(H) < 0 < np.nanmax(H):
                ax.contour(X, Y, H, levels=[0.0], colors="k", linewidths=1.3, zorder=1)
                ax.plot([], [], color="k", lw=1.3, label=r"$h = 0$")
            for run in runs:
                b = _superset_b(run)
                if b is not None and np.nanmin(H) < -b < np.nanmax(H):
                    c = cols.get(str(run.get("label")))
                    ax.contour(X, Y, H, levels=[-b], colors=[c], linewidths=1.0, linestyles="--")
                    ax.plot(
                        [],
                        [],
                        color=c,
                        lw=1.0,
                        ls="--",
                        label=rf"$h = -b$ ({_text(run.get('label'), 20)})",
                    )
            others = {s for f in funcs for s in f.free_names} - {states[i], states[j]}
            if others:
                note = "slice at $x_0$ for " + ", ".join(_text(s, 12) for s in sorted(others))
    elif funcs is None:
        note = "safe set not drawn (barrier not given as an expression)"
    ax.set_xlabel(f"${_math_name(states[i])}$")
    ax.set_ylabel(f"${_math_name(states[j])}$")
    ax.set_title("state trajectories and the safe set")
    if note:
        ax.text(0.02, 0.02, note, transform=ax.transAxes, fontsize="x-small", color="0.35")
    if equal:
        ax.set_aspect("equal", adjustable="box")
    ax.grid(True, alpha=0.3)
    _legend(ax, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3)
    return fig, ax


def _plot_phase_1d(
    data: dict[str, Any],
    trajs: Trajectories,
    ax: Axes,
    funcs: list[Any] | None,
    cols: dict[str, str],
) -> tuple[Figure, Axes]:
    states = [str(s) for s in (data.get("scenario") or {}).get("states") or []]
    vals = []
    for run in _runs(data):
        lab = str(run.get("label"))
        tr = trajs.get(lab)
        if tr is None or tr["x"].size == 0:
            continue
        idx = _decimate(tr["t"].size)
        ax.plot(tr["t"][idx], tr["x"][idx, 0], color=cols.get(lab), lw=1.2, label=_text(lab))
        vals.append(tr["x"][:, 0])
    if funcs is not None and vals:
        v = np.concatenate(vals)
        lo, hi = float(np.nanmin(v)), float(np.nanmax(v))
        span = hi - lo if hi > lo else 1.0
        g = np.linspace(lo - 0.3 * span, hi + 0.3 * span, 2001).reshape(-1, 1)
        try:
            H = np.min(np.stack([f.batch(g) for f in funcs], axis=1), axis=1)
        except Exception:  # noqa: BLE001
            H = None
        if H is not None:
            s = np.sign(H)
            for k in np.nonzero(s[:-1] * s[1:] < 0)[0]:
                ax.axhline(float(g[k, 0]), color="k", lw=1.2)
            ax.plot([], [], color="k", lw=1.2, label=r"$h = 0$")
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel(f"${_math_name(states[0])}$")
    ax.set_title("state trajectory")
    ax.grid(True, alpha=0.3)
    _legend(ax)
    return ax.figure, ax


def plot_h(
    data: dict[str, Any], trajs: Trajectories, ax: Axes | None = None
) -> tuple[Figure, Axes]:
    """The barrier along each trajectory, with the zero line (Fig. 2, center).

    With several barriers their minimum is drawn. For superset triggers the level
    ``-b`` (the boundary of ``C_b``) is drawn dashed in the trigger's colour.

    Returns
    -------
    (Figure, Axes)
    """
    fig, ax = _new_axes(ax)
    cols = _colours(data)
    sty = _styles(data)
    drawn = False
    lo, hi = math.inf, -math.inf
    levels: list[tuple[float, str]] = []
    for run in _runs(data):
        lab = str(run.get("label"))
        tr = trajs.get(lab)
        if tr is None or tr["t"].size == 0 or tr["h"].size == 0:
            continue
        hm = _h_min_rows(tr["h"])
        keep = [int(np.nanargmin(hm))] if np.any(np.isfinite(hm)) else []
        idx = _decimate(tr["t"].size, keep=keep)
        ax.plot(tr["t"][idx], hm[idx], label=_text(lab), **sty.get(lab, {}))
        lo, hi = min(lo, float(np.nanmin(hm))), max(hi, float(np.nanmax(hm)))
        b = _superset_b(run)
        if b is not None:
            levels.append((-b, lab))
        drawn = True
    if not drawn:
        _empty(ax, "no trajectories saved")
        return fig, ax
    ax.axhline(0.0, color="k", lw=1.0)
    span = max(hi, 0.0) - min(lo, 0.0) or 1.0
    below = []
    for level, lab in levels:
        if level >= min(lo, 0.0) - 0.35 * span:
            ax.axhline(
                level, color=cols.get(lab), lw=0.9, ls="--", label=rf"$h = -b$ ({_text(lab, 20)})"
            )
        else:
            below.append(f"{_text(lab, 20)}: $-b$ = {level:.3g}")
    if below:
        ax.text(
            0.98,
            0.55,
            "off scale: " + "; ".join(below),
            transform=ax.transAxes,
            ha="right",
            fontsize="x-small",
            color="0.35",
        )
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel(_h_label(data))
    ax.set_title("barrier value")
    ax.grid(True, alpha=0.3)
    _legend(ax)
    return fig, ax


def plot_interevent(
    data: dict[str, Any],
    trajs: Trajectories,
    ax: Axes | None = None,
    *,
    first: int | None = None,
) -> tuple[Figure, Axes]:
    """Interevent time of each event on a log scale, with each MIET bound dashed (Fig. 2, right).

    Parameters
    ----------
    data, trajs
        See :func:`plot_events`.
    ax : Axes, optional
    first : int, optional
        Plot only the first ``first`` interevent times (the paper shows 999); all by default.

    Returns
    -------
    (Figure, Axes)
    """
    fig, ax = _new_axes(ax)
    cols = _colours(data)
    drawn = False
    bounds: dict[float, list[str]] = {}
    for run in _runs(data):
        lab = str(run.get("label"))
        tr = trajs.get(lab)
        ev = (
            tr["event_times"] if tr is not None else np.asarray(run.get("event_times") or [], float)
        )
        d = np.diff(ev)
        if first is not None:
            d = d[: max(int(first), 0)]
        if d.size:
            k = np.arange(1, d.size + 1)
            pos = d > 0
            style = {"marker": ".", "ms": 3, "ls": "none"} if d.size < 40 else {"lw": 1.0}
            ax.plot(k[pos], d[pos], color=cols.get(lab), label=_text(lab), **style)
            drawn = True
        mb = num(run.get("miet_bound"))
        if math.isfinite(mb) and mb > 0:
            bounds.setdefault(mb, []).append(lab)
    if not drawn:
        _empty(ax, "fewer than two events")
        return fig, ax
    for mb, labs in bounds.items():
        ax.axhline(
            mb,
            color=cols.get(labs[0]),
            lw=1.1,
            ls="--",
            label=f"MIET bound ({_text(', '.join(labs), 30)})",
        )
    ax.set_yscale("log")
    ax.set_xlabel("event $i$")
    ax.set_ylabel(r"interevent time $t_{i+1} - t_i$ [s]")
    ax.set_title("interevent times" + (f" (first {first})" if first is not None else ""))
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    return fig, ax


def plot_figure2(
    data: dict[str, Any], trajs: Trajectories, *, first: int | None = None
) -> tuple[Figure, Sequence[Axes]]:
    """The paper's Fig. 2: :func:`plot_phase`, :func:`plot_h`, :func:`plot_interevent` in a row."""
    fig = Figure(figsize=(14.0, 4.2), layout="constrained")
    axes = fig.subplots(1, 3, width_ratios=[1.0, 1.15, 1.15])
    plot_phase(data, trajs, axes[0])
    plot_h(data, trajs, axes[1])
    plot_interevent(data, trajs, axes[2], first=first)
    return fig, axes

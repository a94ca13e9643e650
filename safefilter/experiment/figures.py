"""Figures of a run folder, drawn from ``results.json`` and the trajectory files only.

Nothing here simulates: every plot reads the saved record of a run (see
:func:`load_results` and :func:`load_trajectories`), so ``safefilter report RUN_DIR``
can rebuild the figures of an old run.

The figures follow the paper (Taylor, Ong, Cortes, Ames 2021):

- :func:`plot_events` -- Fig. 1: cumulative number of events against time and against
  the distance to the barrier ``h(x(t_i))``;
- :func:`plot_phase`, :func:`plot_h`, :func:`plot_interevent` -- the three panels of
  Fig. 2: phase portrait with the safe set, ``h`` over time, interevent times with the
  MIET bounds (:func:`plot_figure2` draws all three side by side);
- :func:`plot_solves` -- solves per trigger beside periodic resampling (guaranteed and
  tuned periods), labelled with the ratios;
- :func:`plot_inputs` -- the held inputs;
- :func:`plot_sweep` -- for sweep folders: solves and minimum interevent time against a
  swept parameter.

Every ``plot_*`` function takes ``ax=None`` (or existing axes) and returns
``(figure, axes)``. New figures are :class:`matplotlib.figure.Figure` objects built
without ``pyplot``: no global state, no backend switch, nothing left open.
"""

from __future__ import annotations

import csv
import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..errors import ConfigError, SafeFilterWarning

__all__ = [
    "load_results",
    "load_trajectories",
    "read_runs_csv",
    "trigger_colours",
    "sweep_keys",
    "plot_events",
    "plot_phase",
    "plot_h",
    "plot_interevent",
    "plot_figure2",
    "plot_solves",
    "plot_inputs",
    "plot_sweep",
    "plot_sweep_x0",
    "write_figures",
    "DPI",
]

#: Resolution of the saved PNG files.
DPI = 150
#: Most points drawn per line of a dense trajectory (longer ones are decimated).
MAX_LINE_POINTS = 6000
#: Longest user string (label) shown in a legend.
MAX_LABEL = 40

_PALETTE = (
    "#1f77b4",
    "#d62728",
    "#2ca02c",
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#7f7f7f",
)
_SAFE_FILL = "#d9f0d3"

Trajectories = dict[str, dict[str, np.ndarray]]


# ----------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------
def load_results(run_dir: str | Path) -> dict[str, Any]:
    """Read ``run_dir/results.json``.

    Parameters
    ----------
    run_dir : path
        A run folder written by ``safefilter run``.

    Returns
    -------
    dict
        The content of results.json.

    Raises
    ------
    ConfigError
        When the file is missing, is not valid JSON or is not a results record.
    """
    path = Path(run_dir) / "results.json"
    if not path.is_file():
        raise ConfigError(f"{path}: no results.json here (is this a run folder?)")
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        msg = " ".join(str(exc).split())
        raise ConfigError(f"{path}: cannot read the results ({msg})") from None
    if not isinstance(data, dict) or not ("runs" in data or "sweep" in data):
        raise ConfigError(f"{path}: not a safefilter results file (no 'runs' or 'sweep' key)")
    if not isinstance(data.get("runs", []), list):
        raise ConfigError(f"{path}: 'runs' must be a list")
    return data


def load_trajectories(run_dir: str | Path, data: dict[str, Any]) -> Trajectories:
    """Load ``trajectories/<label>.npz`` of every run of ``data``.

    Parameters
    ----------
    run_dir : path
    data : dict
        From :func:`load_results`.

    Returns
    -------
    dict
        ``label -> {"t": (N,), "x": (N, n), "h": (N, nb), "event_times": (E,),
        "inputs": (E, m), "event_states": (E, n), "solve_times": (E,)}``. Runs whose
        file is missing or unreadable are left out (with a :class:`SafeFilterWarning`).
    """
    run_dir = Path(run_dir)
    out: Trajectories = {}
    for run in _runs(data):
        rel = run.get("trajectory")
        if not isinstance(rel, str):
            continue
        path = (run_dir / rel).resolve()
        if run_dir.resolve() not in path.parents:
            warnings.warn(
                f"{rel}: trajectory path outside the run folder, skipped",
                SafeFilterWarning,
                stacklevel=2,
            )
            continue
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrs = {k: np.asarray(npz[k]) for k in npz.files}
        except (OSError, ValueError, KeyError) as exc:
            warnings.warn(
                f"{path}: cannot read the trajectory ({exc})", SafeFilterWarning, stacklevel=2
            )
            continue
        out[str(run.get("label"))] = _normalise(arrs)
    return out


def _normalise(a: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    t = np.asarray(a.get("t", np.zeros(0)), dtype=float).ravel()
    x = np.asarray(a.get("x", np.zeros((t.size, 0))), dtype=float)
    if x.ndim == 1:
        x = x.reshape(t.size, -1) if t.size else x.reshape(0, 1)
    h = np.asarray(a.get("h", np.zeros((t.size, 0))), dtype=float)
    if h.ndim == 1:
        h = h.reshape(-1, 1)
    ev = np.asarray(a.get("event_times", np.zeros(0)), dtype=float).ravel()
    u = np.asarray(a.get("inputs", np.zeros((ev.size, 0))), dtype=float)
    if u.ndim == 1:
        u = u.reshape(ev.size, -1) if ev.size else u.reshape(0, 1)
    xs = np.asarray(a.get("event_states", np.zeros((ev.size, x.shape[1]))), dtype=float)
    if xs.ndim == 1:
        xs = xs.reshape(ev.size, -1) if ev.size else xs.reshape(0, 1)
    return {
        "t": t,
        "x": x,
        "h": h,
        "event_times": ev,
        "inputs": u,
        "event_states": xs,
        "solve_times": np.asarray(a.get("solve_times", np.zeros(ev.size)), dtype=float).ravel(),
    }


def read_runs_csv(run_dir: str | Path) -> list[dict[str, Any]] | None:
    """Rows of a sweep's ``runs.csv`` (numbers converted), or ``None`` when absent."""
    path = Path(run_dir) / "runs.csv"
    if not path.is_file():
        return None
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = [
                {k: _cell(v) for k, v in row.items() if k is not None} for row in csv.DictReader(fh)
            ]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        warnings.warn(f"{path}: cannot read ({exc})", SafeFilterWarning, stacklevel=2)
        return None
    return rows


def _cell(v: Any) -> Any:
    if not isinstance(v, str):
        return v
    s = v.strip()
    low = s.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("", "none", "null", "nan"):
        return None
    try:
        return int(s)
    except ValueError:
        pass
    try:
        return float(s)
    except ValueError:
        return v


# ----------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------
def _runs(data: dict[str, Any]) -> list[dict[str, Any]]:
    runs = data.get("runs") or []
    return [r for r in runs if isinstance(r, dict)]


def num(v: Any) -> float:
    """A JSON number of results.json as a float (``"inf"`` strings, ``None`` -> nan)."""
    if isinstance(v, bool) or v is None:
        return math.nan
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return math.nan
    return math.nan


def _text(s: Any, limit: int = MAX_LABEL) -> str:
    """A user string made safe for matplotlib (no mathtext, bounded length)."""
    s = " ".join(str(s).split())
    if len(s) > limit:
        s = s[: limit - 1] + "\u2026"
    return s.replace("$", r"\$")


def trigger_colours(labels: Sequence[str]) -> dict[str, str]:
    """One colour per trigger label, in the order given (the order of ``runs``)."""
    out: dict[str, str] = {}
    for lab in labels:
        if lab not in out:
            out[lab] = _PALETTE[len(out) % len(_PALETTE)]
    return out


_STYLES = (
    ("-", 2.2),
    ((0, (6, 2.5)), 1.6),
    ((0, (1.2, 1.6)), 1.9),
    ("-.", 1.4),
    ((0, (3, 1, 1, 1, 1, 1)), 1.3),
)


def _styles(data: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Colour, line style and width per trigger, so overlapping trajectories stay visible."""
    out = {}
    for k, (lab, c) in enumerate(_colours(data).items()):
        ls, lw = _STYLES[k % len(_STYLES)]
        out[lab] = {"color": c, "ls": ls, "lw": lw}
    return out


def _colours(data: dict[str, Any]) -> dict[str, str]:
    labels = [str(r.get("label")) for r in _runs(data)]
    for c in data.get("comparison") or []:
        if isinstance(c, dict):
            labels.append(str(c.get("label")))
    return trigger_colours(labels)


def _decimate(n: int, max_points: int = MAX_LINE_POINTS, keep: Sequence[int] = ()) -> np.ndarray:
    """Indices of at most about ``max_points`` evenly spread samples, plus ``keep``."""
    if n <= max_points:
        return np.arange(n)
    idx = np.linspace(0, n - 1, max_points).round().astype(int)
    if len(keep):
        idx = np.concatenate([idx, np.asarray(keep, dtype=int)])
    return np.unique(idx)


def _new_axes(ax: Axes | None, size: tuple[float, float] = (5.0, 3.6)) -> tuple[Figure, Axes]:
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=size, layout="constrained")
    return fig, fig.add_subplot()


def _superset_b(run: dict[str, Any]) -> float | None:
    trig = run.get("trigger") or {}
    if run.get("type") == "superset" or trig.get("type") == "superset":
        b = num(trig.get("b"))
        return b if math.isfinite(b) else None
    return None


def _barrier_functions(data: dict[str, Any]) -> list[Any] | None:
    """``ScalarExpression`` of every barrier, or ``None`` when one is not an expression."""
    from ..expressions import ScalarExpression

    scen = data.get("scenario") or {}
    states = [str(s) for s in scen.get("states") or []]
    bars = scen.get("barriers") or []
    if not states or not bars:
        return None
    out = []
    for b in bars:
        text = b.get("h") if isinstance(b, dict) else None
        if text is None:
            return None
        try:
            out.append(ScalarExpression(text, states))
        except Exception:  # noqa: BLE001 - a barrier we cannot parse is just not drawn
            return None
    return out


def _h_min_rows(h: np.ndarray) -> np.ndarray:
    if h.ndim == 2 and h.shape[1] > 0:
        return h.min(axis=1)
    return np.full(h.shape[0], np.nan)


def _h_at_events(tr: dict[str, np.ndarray], funcs: list[Any] | None) -> np.ndarray:
    """``min_j h_j(x(t_i))`` at the event states (expressions, else interpolated)."""
    ev, xs = tr["event_times"], tr["event_states"]
    if funcs is not None and xs.shape[0] == ev.size and xs.size:
        try:
            return np.min(np.stack([f.batch(xs) for f in funcs], axis=1), axis=1)
        except Exception:  # noqa: BLE001 - fall back to the dense record
            pass
    hm = _h_min_rows(tr["h"])
    if tr["t"].size == 0 or ev.size == 0:
        return np.full(ev.size, np.nan)
    return np.interp(ev, tr["t"], hm)


def _empty(ax: Axes, message: str) -> None:
    ax.text(0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _legend(ax: Axes, **kw: Any) -> None:
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(fontsize="small", framealpha=0.85, **kw)


def _h_label(data: dict[str, Any]) -> str:
    bars = (data.get("scenario") or {}).get("barriers") or []
    return r"$h(x)$" if len(bars) <= 1 else r"$\min_j\, h_j(x)$"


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
            used |= {str(s) for s in f.expr.free_symbols}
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
            others = {str(s) for f in funcs for s in f.expr.free_symbols} - {states[i], states[j]}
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


def _math_name(name: str) -> str:
    """``x1`` -> ``x_{1}`` for mathtext; anything unusual is shown as plain text."""
    import re

    m = re.fullmatch(r"([A-Za-z]+)_?(\d+)", name)
    if m:
        return f"{m.group(1)}_{{{m.group(2)}}}"
    if re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,20}", name):
        return r"\mathrm{" + name.replace("_", r"\_") + "}"
    return r"\mathrm{" + "".join(ch for ch in name if ch.isalnum())[:20] + "}"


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


# ----------------------------------------------------------------------------------------
# all figures of a folder
# ----------------------------------------------------------------------------------------
def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def write_figures(
    run_dir: str | Path,
    *,
    first: int | None = None,
    data: dict[str, Any] | None = None,
) -> list[Path]:
    """Draw every figure of a run folder into ``run_dir/figures/``.

    Parameters
    ----------
    run_dir : path
        A run folder (``results.json`` and ``trajectories/``).
    first : int, optional
        Interevent panel: plot only the first ``first`` interevent times (default all).
    data : dict, optional
        results.json content, when already loaded.

    Returns
    -------
    list of Path
        The PNG files written. A figure that cannot be drawn is skipped with a
        :class:`SafeFilterWarning`.

    Raises
    ------
    ConfigError
        When results.json is missing or unreadable.
    """
    run_dir = Path(run_dir)
    if data is None:
        data = load_results(run_dir)
    fdir = run_dir / "figures"
    written: list[Path] = []

    def attempt(name: str, draw: Any) -> None:
        try:
            out = draw()
            if out is None:
                return
            written.append(_save(out[0], fdir / name))
        except Exception as exc:  # noqa: BLE001 - one broken figure must not lose the report
            warnings.warn(
                f"figure {name} not drawn: {type(exc).__name__}: {exc}",
                SafeFilterWarning,
                stacklevel=3,
            )

    runs = _runs(data)
    if runs:
        trajs = load_trajectories(run_dir, data)
        if trajs:
            attempt("fig1_events.png", lambda: plot_events(data, trajs))
            attempt("fig2_phase_h_interevent.png", lambda: plot_figure2(data, trajs, first=first))
        attempt("solves.png", lambda: plot_solves(data))
        if trajs and any(t["inputs"].size for t in trajs.values()):
            attempt("inputs.png", lambda: plot_inputs(data, trajs))
    if "sweep" in data:
        rows = read_runs_csv(run_dir)
        if rows:
            from .runner import safe_name

            for key in sweep_keys(data, rows):
                attempt(f"sweep_{safe_name(key)}.png", lambda key=key: plot_sweep(data, rows, key))
            attempt("sweep_x0.png", lambda: plot_sweep_x0(data, rows))
    return written

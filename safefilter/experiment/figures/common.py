"""Loading a run folder, and the helpers every figure family shares (colours, styles,
decimation, labels)."""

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

from ...errors import ConfigError, SafeFilterWarning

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
def read_results_json(path: Path) -> Any:
    """The JSON content of a results file; :class:`ConfigError` (one line) when unreadable.

    The one reader of results.json: the figures and the report's checked loader share it.
    """
    if not path.is_file():
        raise ConfigError(f"{path}: no results.json here (is this a run folder?)")
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except RecursionError:
        raise ConfigError(f"{path}: cannot read the results (nested too deeply)") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        msg = " ".join(str(exc).split())
        raise ConfigError(f"{path}: cannot read the results ({msg})") from None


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
    data = read_results_json(path)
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
    from ...expressions import ScalarExpression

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


def _math_name(name: str) -> str:
    """``x1`` -> ``x_{1}`` for mathtext; anything unusual is shown as plain text."""
    import re

    m = re.fullmatch(r"([A-Za-z]+)_?(\d+)", name)
    if m:
        return f"{m.group(1)}_{{{m.group(2)}}}"
    if re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,20}", name):
        return r"\mathrm{" + name.replace("_", r"\_") + "}"
    return r"\mathrm{" + "".join(ch for ch in name if ch.isalnum())[:20] + "}"

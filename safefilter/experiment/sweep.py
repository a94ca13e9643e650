"""Sweeps: one scenario over many cases, run on any executor, resumable, aggregated.

A ``sweep:`` block of an experiment file makes cases from

- initial states, ``x0: {uniform: {low, high}, n, seed}`` (``n`` samples drawn with
  ``numpy.random.default_rng(seed)``), ``{grid: [[axis 1], [axis 2], ...]}`` (the
  cartesian product) or ``{points: [[...], ...]}``;
- numeric keys of the file, ``values: {"triggers.superset.b": [0.1, 0.3], ...}``:
  dotted paths into the file's mapping, where a list item of ``triggers`` (or of an
  ``any_of``'s ``members``) is named by its label and any other list item by its
  index; several keys form a cartesian product.

The cases are ``values combinations x initial states`` (case index
``combo * n_x0 + x0_index``). Each case is a pure function of its resolved
configuration (a plain mapping, re-validated and rebuilt in the worker), so the
rows are identical, apart from the timing columns :data:`TIMING_COLUMNS`, on every
executor and in every order.

The run folder holds

- ``cases/case_00012.json``: the rows of one case and its cache key, written atomically
  (a temporary file and a rename, without an fsync each: a file a crash leaves damaged
  is found unreadable and recomputed) as soon as the case finishes; the key
  (:func:`case_key`) hashes the resolved configuration *and* the case's columns: every
  swept path with its value and the initial state. A rerun of the same command reuses
  every case file whose key matches and whose rows have every column of this sweep, and
  recomputes the rest (missing, stale or unreadable), so an interrupted sweep resumes
  where it stopped, and a sweep that gained a swept key never reuses rows without it;
- ``runs.csv`` (and ``runs.parquet`` when pyarrow imports): one row per case and
  trigger, ordered by case then trigger;
- ``results.json``: the aggregate per trigger label and values combination, a
  printable ``summary_table``, the failed cases, the resolved configuration and
  the package version.

A ``compare:`` block is ignored by sweeps (a note says so): the periodic
comparison is per scenario and its bisection costs a dozen runs per case; run the
file without ``sweep:`` (or one case of it) to compare.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ConfigError
from .build import build_experiment
from .config import ExperimentConfig, load_config, parse_config, trigger_label
from .executors import (
    EXECUTORS,
    check_scheduler_address,
    choose_start_method,
    default_workers,
    run_tasks,
)
from .runner import (
    _jsonable,
    checked_folder,
    clear_results,
    refuse_folder_entry,
    run_folder_lock,
    run_trigger,
    write_json_atomic,
)
from .tables import format_table

__all__ = [
    "run_sweep",
    "run_case",
    "run_case_part",
    "sweep_cases",
    "SweepCase",
    "aggregate_rows",
    "summary_table",
    "config_hash",
    "case_key",
    "TIMING_COLUMNS",
    "ROW_COLUMNS",
]

TIMING_COLUMNS = ("wall_time_s", "solve_time_s")
"""Columns that differ between runs of the same case (everything else is reproducible)."""

ROW_COLUMNS = (
    "label",
    "type",
    "status",
    "solves",
    "h_min",
    "safe",
    "interevent_min",
    "interevent_mean",
    "interevent_max",
    "miet_bound",
    "miet_respected",
    "hold_error",
    "t_end",
    "message",
    "wall_time_s",
    "solve_time_s",
)
"""Per-run columns of runs.csv, after ``case`` and the swept values."""

_CASE_FILE = re.compile(r"^case_(\d+)\.json$")
_UNHASHED_KEYS = ("name", "description", "output")

Progress = Callable[[int, int, str], None]


class SweepCase(dict):
    """One case: ``{"case": index, "combo": combo index, "x0": list or None, "values": {...}}``."""


# --------------------------------------------------------------------------- dotted paths


def _is_trigger_list(items: list) -> bool:
    return bool(items) and all(isinstance(t, dict) and "type" in t for t in items)


def _locate(data: dict[str, Any], path: str) -> tuple[Any, Any]:
    """The container and key of a dotted path in a config mapping; ConfigError if none."""
    key = f"sweep.values.{path}"
    parts = path.split(".")
    if not path or any(not p for p in parts):
        raise ConfigError("no such key: empty part in the dotted path", key=key)
    if parts[0] in ("sweep", "name", "description", "output"):
        raise ConfigError(f"'{parts[0]}' cannot be swept", key=key)
    cur: Any = data
    parent: Any = None
    k: Any = None
    trail = ""
    for part in parts:
        where = trail or "the file"
        if isinstance(cur, dict):
            if part not in cur:
                keys = ", ".join(sorted(str(x) for x in cur))
                raise ConfigError(
                    f"no such key: {where} has no key {part!r} (keys: {keys})", key=key
                )
            parent, k = cur, part
        elif isinstance(cur, list):
            idx = None
            if _is_trigger_list(cur):
                labels = [t.get("label") or t.get("type") for t in cur]
                if part in labels:
                    idx = labels.index(part)
            if idx is None and part.isdigit() and int(part) < len(cur):
                idx = int(part)
            if idx is None:
                hint = (
                    f"trigger labels: {', '.join(t.get('label') or t.get('type') for t in cur)}"
                    if _is_trigger_list(cur)
                    else f"indices 0..{len(cur) - 1}"
                )
                raise ConfigError(f"no such key: {where} has no item {part!r} ({hint})", key=key)
            parent, k = cur, idx
        elif cur is None:
            raise ConfigError(f"no such key: {where} is not set in the file", key=key)
        else:
            raise ConfigError(f"no such key: {where} is a value ({cur!r}), not a mapping", key=key)
        cur = parent[k]
        trail = f"{trail}.{part}" if trail else part
    if isinstance(cur, (dict, list, str, bool)):
        raise ConfigError(f"not a numeric key: its value is {cur!r}", key=key)
    return parent, k


def _apply(data: dict[str, Any], values: dict[str, float]) -> dict[str, Any]:
    out = copy.deepcopy(data)
    for path, value in values.items():
        parent, k = _locate(out, path)
        parent[k] = value
    return out


def config_hash(resolved: dict[str, Any]) -> str:
    """SHA-256 of a resolved case configuration (without name, description and output).

    Parameters
    ----------
    resolved : dict
        JSON-mode mapping of an experiment file.

    Returns
    -------
    str
        64 hex digits.
    """
    body = {k: v for k, v in resolved.items() if k not in _UNHASHED_KEYS}
    text = json.dumps(_jsonable(body), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def case_key(config: dict[str, Any], case: dict[str, Any], keys: list[str]) -> str:
    """Cache key of one case file: its configuration and every column that names the case.

    Parameters
    ----------
    config : dict
        Resolved configuration of the case.
    case : dict
        The :class:`SweepCase` (its ``values`` and ``x0``).
    keys : list of str
        Every swept dotted path, in order (a path whose value equals the file's own
        still changes the key: its column must be in the rows).

    Returns
    -------
    str
        64 hex digits.
    """
    columns = {
        "keys": list(keys),
        "values": {k: case.get("values", {}).get(k) for k in keys},
        "x0": case.get("x0"),
    }
    text = json.dumps(_jsonable(columns), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256((config_hash(config) + text).encode()).hexdigest()


# --------------------------------------------------------------------------- cases


def _x0_samples(cfg: ExperimentConfig) -> tuple[list[list[float]] | None, str | None]:
    spec = cfg.sweep.x0 if cfg.sweep is not None else None
    if spec is None:
        return None, None
    if spec.uniform is not None:
        low = np.asarray(spec.uniform.low, dtype=float)
        high = np.asarray(spec.uniform.high, dtype=float)
        rng = np.random.default_rng(spec.seed)
        pts = rng.uniform(low, high, size=(int(spec.n), low.size))
        samples, mode = pts.tolist(), "uniform"
    elif spec.grid is not None:
        samples = [[float(v) for v in p] for p in itertools.product(*spec.grid)]
        mode = "grid"
    else:
        samples = [[float(v) for v in p] for p in spec.points]
        mode = "points"
    if not samples:
        raise ConfigError("no initial states to sweep", key="sweep.x0")
    for i, p in enumerate(samples):
        if not all(math.isfinite(v) for v in p):
            raise ConfigError(f"sample {i} has a non-finite entry: {p}", key=f"sweep.x0.{mode}")
        if len(p) != len(samples[0]):
            raise ConfigError(
                f"sample {i} has {len(p)} entries, sample 0 has {len(samples[0])}",
                key=f"sweep.x0.{mode}",
            )
    return samples, mode


def sweep_cases(
    cfg: ExperimentConfig,
) -> tuple[list[dict[str, Any]], list[SweepCase], dict[str, Any]]:
    """Resolve the cases of a sweep; every problem is a ConfigError before anything runs.

    Checks every dotted path, validates every values combination with
    :func:`~safefilter.experiment.config.parse_config` and builds it once (with the
    first initial state), so bad values fail up front with the key named.

    Parameters
    ----------
    cfg : ExperimentConfig
        A file with a ``sweep:`` block.

    Returns
    -------
    combos : list of dict
        Resolved JSON-mode configuration of each values combination (no ``sweep``,
        ``compare``; ``simulation.x0`` set per case later).
    cases : list of SweepCase
        All cases, in order.
    info : dict
        ``keys, x0_mode, x0_columns, n_x0, n_combos, cases``.
    """
    if cfg.sweep is None:
        raise ConfigError("the file has no sweep: block", key="sweep")
    full = cfg.model_dump()
    full["sweep"] = None
    full["compare"] = None
    keys = list(cfg.sweep.values)
    x0s, mode = _x0_samples(cfg)
    for path in keys:
        _locate(full, path)
        if x0s is not None and path.split(".")[:2] == ["simulation", "x0"]:
            raise ConfigError(
                "conflicts with sweep.x0 (the initial state is swept)", key=f"sweep.values.{path}"
            )
    value_lists = [cfg.sweep.values[p] for p in keys]
    combos: list[dict[str, Any]] = []
    combo_values: list[dict[str, float]] = []
    costs: list[list[tuple[float, bool]]] = []
    nstates: int | None = None
    for values in itertools.product(*value_lists):
        assign = dict(zip(keys, values, strict=True))
        data = _apply(full, assign)
        if x0s is not None:
            data["simulation"]["x0"] = list(x0s[0])
        try:
            parsed = parse_config(data)
            built = build_experiment(parsed)
        except ConfigError as err:
            raise _name_culprit(full, assign, x0s, err) from None
        nstates = built.system.nstates
        resolved = parsed.model_dump(mode="json", exclude_none=True)
        combos.append(resolved)
        combo_values.append(assign)
        costs.append(_part_costs(built))
    if x0s is not None and nstates is not None and len(x0s[0]) != nstates:
        raise ConfigError(
            f"initial states need {nstates} entries (one per state), got {len(x0s[0])}",
            key=f"sweep.x0.{mode}",
        )
    cases: list[SweepCase] = []
    for c, assign in enumerate(combo_values):
        for j, x0 in enumerate(x0s if x0s is not None else [None]):
            cases.append(
                SweepCase(case=len(cases), combo=c, x0_index=j, x0=x0, values=dict(assign))
            )
    info = {
        "cases": len(cases),
        "keys": keys,
        "x0_mode": mode,
        "x0_columns": [] if x0s is None else [f"x0[{i}]" for i in range(len(x0s[0]))],
        "n_x0": 1 if x0s is None else len(x0s),
        "n_combos": len(combos),
        "part_costs": costs,
    }
    return combos, cases, info


def _part_costs(built: Any) -> list[tuple[float, bool]]:
    """A rough cost of each trigger run of a case, to start the longest first.

    ``(estimate, exact)``: ``t_final`` over a periodic trigger's period (its number of
    solves: exact), else over the trigger's MIET bound (at most that many events: an upper
    bound); ``inf`` when there is no positive bound (a trigger without a MIET can be the
    longest). Only the order of the calls depends on it, never a result.
    """
    out = []
    for trig in built.triggers:
        period = getattr(trig, "period", None)
        exact = isinstance(period, (int, float)) and not isinstance(period, bool) and period > 0
        if exact:
            bound = float(period)
        else:
            try:
                bound = trig.miet(built.context)
            except Exception:  # noqa: BLE001 - no bound: the cost is unknown
                bound = None
        ok = isinstance(bound, (int, float)) and math.isfinite(bound) and bound > 0
        out.append((float(built.t_final) / float(bound) if ok else math.inf, bool(exact and ok)))
    return out


def _name_culprit(
    full: dict[str, Any], assign: dict[str, float], x0s: list | None, err: ConfigError
) -> ConfigError:
    """Re-key a validation error of a values combination to the swept key that causes it."""
    culprit = None
    for path, value in assign.items():
        data = _apply(full, {path: value})
        if x0s is not None:
            data["simulation"]["x0"] = list(x0s[0])
        try:
            build_experiment(parse_config(data))
        except ConfigError:
            culprit = path
            break
    given = ", ".join(f"{p} = {v!r}" for p, v in assign.items())
    if culprit is None and not assign and x0s is not None:
        return ConfigError(f"with x0 = {x0s[0]}: {err}", key="sweep.x0")
    key = f"sweep.values.{culprit}" if culprit is not None else "sweep.values"
    return ConfigError(f"with {given}: {err}", key=key)


def _case_config(combos: list[dict[str, Any]], case: SweepCase) -> dict[str, Any]:
    data = copy.deepcopy(combos[case["combo"]])
    if case["x0"] is not None:
        data.setdefault("simulation", {})["x0"] = list(case["x0"])
    return data


def _case_columns(case: dict[str, Any]) -> dict[str, Any]:
    cols: dict[str, Any] = {"case": case["case"]}
    if case.get("x0") is not None:
        for i, v in enumerate(case["x0"]):
            cols[f"x0[{i}]"] = v
    cols.update(case.get("values", {}))
    return cols


# --------------------------------------------------------------------------- worker


def run_case(config: dict[str, Any], case: dict[str, Any]) -> dict[str, Any]:
    """Run every trigger of one case; a pure function of its arguments (picklable).

    Parameters
    ----------
    config : dict
        Resolved configuration of the case (JSON-mode mapping, no ``sweep``).
    case : dict
        The :class:`SweepCase` (index, x0, swept values).

    Returns
    -------
    dict
        ``{"case": index, "rows": [one row per trigger]}``; a row has ``case``, the
        swept values and :data:`ROW_COLUMNS`.
    """
    built = build_experiment(parse_config(config))
    cols = _case_columns(case)
    return {"case": case["case"], "rows": [_row(built, trig, cols) for trig in built.triggers]}


def run_case_part(config: dict[str, Any], case: dict[str, Any], part: int) -> dict[str, Any]:
    """Run trigger ``part`` of one case alone: its row of :func:`run_case` (picklable).

    The process executor runs a case's triggers as separate calls, so that the longest
    trigger runs of a sweep spread over the workers; each call builds the case as
    :func:`run_case` does, and a trigger's run depends only on the built case, so the
    row is the same float for float.

    Returns
    -------
    dict
        ``{"case": index, "part": part, "rows": [the row]}``.
    """
    built = build_experiment(parse_config(config))
    if not 0 <= part < len(built.triggers):
        raise IndexError(f"case {case['case']} has {len(built.triggers)} trigger(s), no {part}")
    row = _row(built, built.triggers[part], _case_columns(case))
    return {"case": case["case"], "part": part, "rows": [row]}


def _row(built: Any, trig: Any, cols: dict[str, Any]) -> dict[str, Any]:
    """The runs.csv row of one trigger run of a built case."""
    _, rec = run_trigger(built, trig, with_hold_error=True)
    ie = rec.get("interevent") or {}
    row = dict(cols)
    row.update(
        {
            "label": rec["label"],
            "type": rec.get("type"),
            "status": rec["status"],
            "solves": rec["solves"],
            "h_min": rec["h_min"],
            "safe": rec["safe"],
            "interevent_min": ie.get("min"),
            "interevent_mean": ie.get("mean"),
            "interevent_max": ie.get("max"),
            "miet_bound": rec.get("miet_bound"),
            "miet_respected": rec.get("miet_respected"),
            "hold_error": rec.get("hold_error"),
            "t_end": rec["t_end"],
            "message": rec.get("message"),
            "wall_time_s": rec.get("wall_time_s"),
            "solve_time_s": rec.get("solve_time_s"),
        }
    )
    return row


# --------------------------------------------------------------------------- aggregate


def _num(v: Any) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            return None
    return float(v) if math.isfinite(float(v)) else None


def aggregate_rows(
    rows: list[dict[str, Any]],
    cases: list[SweepCase],
    keys: list[str],
    labels: list[str],
    failed: set[int] | None = None,
) -> list[dict[str, Any]]:
    """Aggregate the rows per values combination and trigger label (over initial states).

    Parameters
    ----------
    rows : list of dict
        Rows of runs.csv.
    cases : list of SweepCase
    keys : list of str
        Swept dotted keys.
    labels : list of str
        Trigger labels, in file order.
    failed : set of int, optional
        Indices of failed cases (counted per combination).

    Returns
    -------
    list of dict
        ``label, type, <keys>, cases, failed, solves_mean, solves_min, solves_max, unsafe,
        not_completed, h_min, interevent_min, miet_bound, miet_respected, hold_error_mean``.
    """
    failed = failed or set()
    combo_of = {c["case"]: c["combo"] for c in cases}
    values_of = {c["combo"]: c["values"] for c in cases}
    ncombos = len(values_of)
    failed_per_combo = [0] * ncombos
    for i in failed:
        failed_per_combo[combo_of[i]] += 1
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    types: dict[str, Any] = {}
    for r in rows:
        groups.setdefault((combo_of[r["case"]], r["label"]), []).append(r)
        types.setdefault(r["label"], r.get("type"))
    out = []
    for combo in range(ncombos):
        for label in labels:
            grp = groups.get((combo, label), [])
            solves = [int(r["solves"]) for r in grp]
            ie = [x for x in (_num(r["interevent_min"]) for r in grp) if x is not None]
            bounds = [x for x in (_num(r["miet_bound"]) for r in grp) if x is not None]
            hmins = [x for x in (_num(r["h_min"]) for r in grp) if x is not None]
            holds = [x for x in (_num(r["hold_error"]) for r in grp) if x is not None]
            resp = [r["miet_respected"] for r in grp if r.get("miet_respected") is not None]
            entry: dict[str, Any] = {"label": label, "type": types.get(label)}
            entry.update({k: values_of[combo].get(k) for k in keys})
            entry.update(
                {
                    "cases": len(grp),
                    "failed": failed_per_combo[combo],
                    "solves_mean": float(np.mean(solves)) if solves else None,
                    "solves_min": min(solves) if solves else None,
                    "solves_max": max(solves) if solves else None,
                    "unsafe": sum(1 for r in grp if _verdict_of(r.get("safe")) is False),
                    "unknown": sum(1 for r in grp if _verdict_of(r.get("safe")) is None),
                    "not_completed": sum(1 for r in grp if r["status"] != "completed"),
                    "h_min": min(hmins) if hmins else None,
                    "interevent_min": min(ie) if ie else None,
                    "miet_bound": min(bounds) if bounds else None,
                    "miet_respected": all(resp) if resp else None,
                    "hold_error_mean": float(np.mean(holds)) if holds else None,
                }
            )
            out.append(entry)
    return out


def _verdict_of(v: Any) -> bool | None:
    """A row's three-valued verdict, also when it was read back from runs.csv as text."""
    if isinstance(v, bool) or v is None:
        return v
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return None if v != v else bool(v)
    text = str(v).strip().lower()
    if text in ("true", "yes", "1"):
        return True
    if text in ("false", "no", "0"):
        return False
    return None  # "", "none", "nan", "unknown": the run ended early


def _mean_cell(v: float | None) -> Any:
    if v is None:
        return None
    return int(v) if float(v).is_integer() else f"{v:.1f}"


def summary_table(aggregate: list[dict[str, Any]], keys: list[str]) -> str:
    """The aggregate as a plain fixed-width table (:func:`~safefilter.experiment.tables.format_table`).

    Parameters
    ----------
    aggregate : list of dict
        From :func:`aggregate_rows`.
    keys : list of str
        Swept dotted keys (one column each).

    Returns
    -------
    str
    """
    header = ["trigger", *keys, "cases", "solves mean", "min", "max", "unsafe", "unknown"]
    header += ["not done"]
    header += ["h_min", "min dt", "MIET bound", "respected", "failed"]
    rows = [
        [
            a["label"],
            *[a[k] for k in keys],
            a["cases"],
            _mean_cell(a["solves_mean"]),
            a["solves_min"],
            a["solves_max"],
            a["unsafe"],
            a.get("unknown", 0),
            a["not_completed"],
            a["h_min"],
            a["interevent_min"],
            a["miet_bound"],
            a["miet_respected"],
            a["failed"],
        ]
        for a in aggregate
    ]
    return format_table(rows, header)


# --------------------------------------------------------------------------- files


def _case_path(out: Path, index: int) -> Path:
    return out / "cases" / f"case_{index:05d}.json"


def _load_case(path: Path, digest: str, columns: list[str]) -> list[dict[str, Any]] | None:
    """The rows of a case file, or None when it is missing, damaged, stale or lacks a column."""
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("config_hash") != digest:
        return None
    rows = data.get("rows")
    if not isinstance(rows, list) or not rows:
        return None
    for r in rows:
        if not isinstance(r, dict) or any(c not in r for c in columns):
            return None
    return rows


def _clean_cases_dir(out: Path, ncases: int) -> None:
    folder = out / "cases"
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        m = _CASE_FILE.match(p.name)
        if m is not None and int(m.group(1)) < ncases:
            refuse_folder_entry(p)
        stale_tmp = p.name.startswith(".case_") and p.name.endswith(".tmp")
        if stale_tmp or (m is not None and int(m.group(1)) >= ncases):
            try:
                p.unlink()
            except OSError:
                pass


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", newline="") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _csv_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _write_csv(path: Path, rows: list[dict[str, Any]], columns: list[str]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_csv_cell(r.get(c)) for c in columns])
    _write_text_atomic(path, buf.getvalue())


def _write_parquet(path: Path, rows: list[dict[str, Any]], columns: list[str]) -> bool:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    cols: dict[str, list[Any]] = {c: [] for c in columns}
    for r in rows:
        for c in columns:
            v = r.get(c)
            if isinstance(v, str) and v in ("inf", "-inf") and c != "message":
                v = float(v)
            cols[c].append(v)
    table = pa.table(cols)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return True


# --------------------------------------------------------------------------- driver


def run_sweep(
    cfg: ExperimentConfig | str | Path,
    out: str | Path,
    *,
    executor: str = "process",
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Progress | None = None,
    chunk_size: int | None = None,
    start_method: str | None = None,
) -> dict[str, Any]:
    """Run every case of a sweep, resuming from the case files already in ``out``.

    Parameters
    ----------
    cfg : ExperimentConfig or path
        A file with a ``sweep:`` block.
    out : path
        Run folder.
    executor : {"process", "serial", "dask"}
        Where the cases run (see :mod:`safefilter.experiment.executors`).
    workers : int, optional
        Worker processes (default: the CPU count).
    scheduler : str, optional
        Dask scheduler address (``dask`` only; default: a local cluster).
    progress : callable, optional
        ``progress(done, total, label)`` after each case.
    chunk_size : int, optional
        Cases per worker call (default
        :func:`~safefilter.experiment.executors.default_chunk_size`: 1 on ``process``,
        about four chunks per worker thread on ``dask``). The rows do not depend on it.
    start_method : {"auto", "fork", "forkserver", "spawn"}, optional
        Start method of the ``process`` executor (default
        :func:`~safefilter.experiment.executors.choose_start_method`).

    Returns
    -------
    dict
        The content of results.json: ``name, description, safefilter_version, sweep,
        aggregate, summary_table, runs`` (empty), ``failed_cases, resumed_cases,
        computed_cases, execution`` (executor, workers, scheduler, chunk size and, on
        ``process``, the start method and why), ``files, notes, config``.
    """
    cfg = cfg if isinstance(cfg, ExperimentConfig) else load_config(cfg)
    if executor not in EXECUTORS:
        raise ConfigError(
            f"unknown executor {executor!r}; choose one of {', '.join(EXECUTORS)}", key="executor"
        )
    if scheduler and executor != "dask":
        raise ConfigError("--scheduler is only used with --executor dask", key="scheduler")
    if scheduler:
        scheduler = check_scheduler_address(scheduler)
    if chunk_size is not None and (
        isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1
    ):
        raise ConfigError(f"must be a positive integer, got {chunk_size!r}", key="chunk_size")
    if start_method is not None and executor == "process":
        choose_start_method(start_method)  # an unknown or unavailable method fails here
    combos, cases, info = sweep_cases(cfg)
    out = Path(out)
    execution = {
        "executor": executor,
        "workers": workers,
        "scheduler": scheduler,
        "chunk_size": chunk_size,
        "start_method": start_method,
    }
    with run_folder_lock(out):
        # never leave results that do not match the case files beside them
        clear_results(out)
        return _run_locked(cfg, out, combos, cases, info, execution, progress)


def _joined(outcomes: Any, nparts: dict[int, int]) -> Any:
    """The outcomes of :func:`run_case_part` calls as :func:`run_case`'s, one per case.

    A case is yielded once every one of its trigger runs is back: its rows in trigger
    order, or the error of its first failing trigger (the one :func:`run_case` would
    have raised, since it runs the triggers in order).
    """
    got: dict[int, dict[int, tuple[Any, str | None]]] = {}
    for (index, part), result, error in outcomes:
        mine = got.setdefault(index, {})
        mine[part] = (result, error)
        if len(mine) < nparts[index]:
            continue
        del got[index]
        errors = [mine[j][1] for j in range(nparts[index]) if mine[j][1] is not None]
        if errors:
            yield index, None, errors[0]
        else:
            rows = [r for j in range(nparts[index]) for r in mine[j][0]["rows"]]
            yield index, {"case": index, "rows": rows}, None


def _run_locked(
    cfg: ExperimentConfig,
    out: Path,
    combos: list[dict[str, Any]],
    cases: list[SweepCase],
    info: dict[str, Any],
    execution: dict[str, Any],
    progress: Progress | None,
) -> dict[str, Any]:
    executor, workers = execution["executor"], execution["workers"]
    labels = [trigger_label(t) for t in cfg.triggers]
    checked_folder(out, "cases")
    _clean_cases_dir(out, len(cases))
    (out / "cases").mkdir(exist_ok=True)
    columns = ["case", *info["x0_columns"], *info["keys"], *ROW_COLUMNS]

    # configurations are made case by case (a large sweep never holds them all)
    digests = [case_key(_case_config(combos, c), c, info["keys"]) for c in cases]
    rows_of: dict[int, list[dict[str, Any]]] = {}
    for case, digest in zip(cases, digests, strict=True):
        rows = _load_case(_case_path(out, case["case"]), digest, columns)
        if rows is not None:
            rows_of[case["case"]] = rows
    resumed = len(rows_of)
    total = len(cases)
    if progress is not None and resumed:
        progress(resumed, total, f"resumed {resumed} case(s)")
    todo = [c["case"] for c in cases if c["case"] not in rows_of]
    failed: dict[int, str] = {}
    computed = 0
    done = resumed
    # never start more workers than there are cases left (none at all when nothing is left)
    n_workers = min(workers or default_workers(), max(len(todo), 1))
    decided: dict[str, Any] = {}
    costs = info.get("part_costs") or []
    split = (
        executor == "process"
        and execution["chunk_size"] in (None, 1)
        and n_workers > 1
        and len(costs) == len(combos)
        and any(len(c) > 1 for c in costs)
    )
    if split:
        # one call per case and trigger, the longest (estimated) first: a sweep whose
        # cost sits in a few trigger runs spreads them over the workers
        parts = sorted(
            ((i, j) for i in todo for j in range(len(costs[cases[i]["combo"]]))),
            # at equal estimates an exact count (periodic) before an upper bound
            key=lambda ij: (
                -costs[cases[ij[0]]["combo"]][ij[1]][0],
                not costs[cases[ij[0]]["combo"]][ij[1]][1],
            ),
        )
        fn: Callable[..., Any] = run_case_part
        tasks: Any = (
            (ij, (_case_config(combos, cases[ij[0]]), dict(cases[ij[0]]), ij[1])) for ij in parts
        )
        ntasks = len(parts)
    else:
        fn = run_case
        tasks = ((i, (_case_config(combos, cases[i]), dict(cases[i]))) for i in todo)
        ntasks = len(todo)
    outcomes = (
        run_tasks(
            fn,
            tasks,
            executor=executor,
            workers=n_workers,
            scheduler=execution["scheduler"],
            chunk_size=execution["chunk_size"],
            ntasks=ntasks,
            start_method=execution["start_method"],
            info=decided,
        )
        if todo
        else iter(())
    )
    if split:
        decided["calls"] = "one call per case and trigger"
        outcomes = _joined(outcomes, {i: len(costs[cases[i]["combo"]]) for i in todo})
    for index, result, error in outcomes:
        if error is not None:
            failed[index] = error
        else:
            rows = json.loads(json.dumps(_jsonable(result["rows"]), allow_nan=True))
            write_json_atomic(
                _case_path(out, index),
                {
                    "case": index,
                    "config_hash": digests[index],
                    "safefilter_version": __version__,
                    "spec": dict(cases[index]),
                    "config": _case_config(combos, cases[index]),
                    "rows": rows,
                },
                durable=False,  # a damaged case file is recomputed; results.json is fsynced
            )
            rows_of[index] = rows
            computed += 1
        done += 1
        if progress is not None:
            progress(done, total, f"case {index}" + (" FAILED" if error else ""))

    all_rows = [r for i in sorted(rows_of) for r in rows_of[i]]
    _write_csv(out / "runs.csv", all_rows, columns)
    files = {"cases": "cases/", "runs_csv": "runs.csv"}
    if _write_parquet(out / "runs.parquet", all_rows, columns):
        files["runs_parquet"] = "runs.parquet"
    agg = aggregate_rows(all_rows, cases, info["keys"], labels, set(failed))
    notes = []
    if cfg.compare is not None:
        notes.append(
            "compare: ignored for sweeps (the periodic comparison is per scenario and its "
            "bisection costs a dozen runs per case); run the file without sweep: to compare"
        )
    if failed:
        notes.append(
            f"{len(failed)} case(s) failed and have no rows; rerun the same command to retry them"
        )
    data: dict[str, Any] = {
        "name": cfg.name,
        "description": cfg.description,
        "kind": "sweep",
        "safefilter_version": __version__,
        "sweep": {
            "cases": info["cases"],
            "keys": info["keys"],
            "x0_mode": info["x0_mode"],
            "x0_samples": info["n_x0"],
            "combinations": info["n_combos"],
            "columns": columns,
            "timing_columns": list(TIMING_COLUMNS),
        },
        "aggregate": agg,
        "summary_table": summary_table(agg, info["keys"]),
        "runs": [],
        "failed_cases": [
            {"case": i, "x0": cases[i]["x0"], "values": cases[i]["values"], "error": failed[i]}
            for i in sorted(failed)
        ],
        "resumed_cases": resumed,
        "computed_cases": computed,
        "execution": {**execution, **decided},
        "files": files,
        "notes": notes,
        "config": cfg.model_dump(mode="json", exclude_none=True),
    }
    write_json_atomic(out / "results.json", data)  # last: the sweep is complete
    return data

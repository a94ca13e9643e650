"""Run an experiment file: every trigger on the same scenario, results to a run folder.

The run folder holds ``results.json`` (written atomically: a temporary file,
then a rename) and ``trajectories/<label>.npz`` with the dense trajectory and
the event record of each run.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..simulate import SimulationResult, hold_error, simulate
from ..triggers import Trigger
from .build import BuiltExperiment, build_experiment
from .config import ExperimentConfig, load_config

__all__ = [
    "run_trigger",
    "run_experiment",
    "scenario_record",
    "write_json_atomic",
    "save_trajectory",
    "safe_name",
    "default_output",
]


def safe_name(label: str) -> str:
    """A file-system-safe version of a label."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("._") or "run"


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write JSON to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(_jsonable(data), fh, indent=1, allow_nan=True)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        obj = float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def save_trajectory(path: str | Path, result: SimulationResult) -> None:
    """Save the arrays of a run (``np.savez_compressed``), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".npz", dir=path.parent)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **result.arrays())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def run_trigger(
    built: BuiltExperiment,
    trigger: Trigger,
    x0: np.ndarray | None = None,
    *,
    with_hold_error: bool = True,
    label: str | None = None,
) -> tuple[SimulationResult, dict[str, Any]]:
    """Simulate one trigger of a built experiment; returns the result and its JSON record."""
    region, region_name = built.region
    res = simulate(
        built.system,
        built.controller,
        trigger,
        built.x0 if x0 is None else x0,
        built.t_final,
        barriers=built.barriers,
        issf=built.issf,
        label=label or trigger.label,
        region=region,
        region_name=region_name,
        **built.sim_options,
    )
    record = res.to_dict(arrays=False)
    record["hold_error"] = hold_error(res, built.controller) if with_hold_error else None
    return res, record


def scenario_record(built: BuiltExperiment) -> dict[str, Any]:
    """What the scenario is, for results.json and reports."""
    s = built.system
    return {
        "system": built.config.system.type,
        "system_name": s.name,
        "states": list(s.state_names),
        "inputs": list(s.input_names),
        "u_min": None if s.u_min is None else s.u_min.tolist(),
        "u_max": None if s.u_max is None else s.u_max.tolist(),
        "barriers": [{"name": b.name, "h": b.expression} for b in built.barriers],
        "controller": type(built.controller).__name__,
        "filter": {
            "solver": getattr(built.controller, "solver_name", None),
            "margin": getattr(built.controller, "margin", None),
            "alpha": [a.to_dict() for a in getattr(built.controller, "alphas", [])],
            "on_infeasible": getattr(built.controller, "on_infeasible", None),
        }
        if hasattr(built.controller, "alphas")
        else None,
        "x0": built.x0.tolist(),
        "t_final": built.t_final,
        "simulation": dict(built.sim_options),
    }


def default_output(cfg: ExperimentConfig) -> Path:
    """``output:`` of the file, else ``runs/<name>``."""
    return Path(cfg.output) if cfg.output else Path("runs") / cfg.name


def run_experiment(
    config: ExperimentConfig | str | Path,
    out: str | Path | None = None,
    *,
    write: bool = True,
    progress: Any = None,
) -> dict[str, Any]:
    """Run every trigger of an experiment file on its scenario.

    Parameters
    ----------
    config : ExperimentConfig or path
    out : path, optional
        Run folder (default: the file's ``output`` or ``runs/<name>``).
    write : bool
        Write ``results.json`` and trajectories.
    progress : callable, optional
        ``progress(done, total, label)`` after each run.

    Returns
    -------
    dict
        The content of results.json.
    """
    cfg = config if isinstance(config, ExperimentConfig) else load_config(config)
    built = build_experiment(cfg)
    out_dir = Path(out) if out is not None else default_output(cfg)
    runs = []
    results: list[SimulationResult] = []
    for i, trig in enumerate(built.triggers):
        res, record = run_trigger(built, trig)
        record["trajectory"] = f"trajectories/{safe_name(trig.label)}.npz"
        runs.append(record)
        results.append(res)
        if write:
            save_trajectory(out_dir / record["trajectory"], res)
        if progress is not None:
            progress(i + 1, len(built.triggers), trig.label)
    data: dict[str, Any] = {
        "name": cfg.name,
        "description": cfg.description,
        "safefilter_version": __version__,
        "scenario": scenario_record(built),
        "constants": built.issf.to_dict(),
        "notes": list(built.notes),
        "runs": runs,
        "config": cfg.model_dump(mode="json", exclude_none=True),
    }
    if cfg.compare is not None:
        from .compare import run_comparison

        data["comparison"] = run_comparison(built, runs, progress=progress)
    if write:
        write_json_atomic(out_dir / "results.json", data)
    return data

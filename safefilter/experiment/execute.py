"""Run one trigger of a built experiment and describe its scenario.

The layer between building and comparing: :mod:`~safefilter.experiment.compare`
(the periodic baselines, the Pareto sweep) and :mod:`~safefilter.experiment.runner`
(the run folder) both call :func:`run_trigger`, and neither imports the other's
callers, so data flows one way: config -> build -> execute -> compare -> runner -> report.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..simulate import SimulationResult, hold_error, simulate
from ..triggers import Trigger
from .build import BuiltExperiment

__all__ = ["run_trigger", "scenario_record"]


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

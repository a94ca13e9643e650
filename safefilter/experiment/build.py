"""Turn a validated :class:`ExperimentConfig` into library objects.

Cross-key rules that the models cannot check alone are enforced here, each
with the key path in the error: lengths against the system's dimensions,
expressions only in declared names, ``strong`` requiring ``d > 0``,
``beta >= alpha``, ``period: miet`` needing a trigger with a MIET bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..barriers import Barrier
from ..class_k import ClassK, Linear, make_class_k
from ..errors import ConfigError, SafeFilterError, UnknownSolverError
from ..expressions import MatrixExpression, ScalarExpression, VectorExpression
from ..filter import CBFQPFilter, Controller, NominalController
from ..issf import ISSfConstants
from ..scenario import Scenario, builtin_scenario
from ..systems import ControlAffineSystem
from ..triggers import (
    AnyOf,
    Direct,
    Naive,
    Periodic,
    SelfTriggered,
    Strong,
    Superset,
    Trigger,
    TriggerContext,
)
from .config import ClassKSpec, ExperimentConfig, trigger_label

__all__ = ["BuiltExperiment", "build_experiment", "build_trigger"]


@dataclass
class BuiltExperiment:
    """Everything needed to run the experiment's triggers on one scenario."""

    config: ExperimentConfig
    system: ControlAffineSystem
    barriers: list[Barrier]
    controller: Controller
    issf: ISSfConstants
    triggers: list[Trigger]
    x0: np.ndarray
    t_final: float
    sim_options: dict[str, Any]
    notes: list[str] = field(default_factory=list)
    scenario: Scenario | None = None

    @property
    def context(self) -> TriggerContext:
        return TriggerContext(self.system, self.barriers, self.issf)


def _ck(spec: ClassKSpec | None, where: str, default: ClassK | None = None) -> ClassK | None:
    if spec is None:
        return default
    return make_class_k(spec.as_dict(), where=where)


def _vec(values: Any, n: int, key: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    if arr.shape != (n,):
        shown = [float(v) for v in arr.ravel()[:8]]
        more = ", ..." if arr.size > 8 else ""
        raise ConfigError(
            f"expected {n} entries (one per {'input' if 'u_' in key else 'state'}), "
            f"got {arr.size}: {str(shown)[:-1]}{more}]",
            key=key,
        )
    return arr


def _keyed(err: SafeFilterError, prefix: str, default: str | None = None) -> ConfigError:
    """Re-key an error of a library constructor under the file's key path ``prefix``."""
    key = getattr(err, "key", None)
    if key and not key.startswith(prefix.split(".")[0] + "."):
        key = f"{prefix}.{key}"
    elif not key:
        key = default or prefix
    return ConfigError(getattr(err, "reason", str(err)), key=key)


def _checked_system(*args: Any, **kwargs: Any) -> ControlAffineSystem:
    """:class:`ControlAffineSystem` with its errors keyed under ``system.``."""
    try:
        return ControlAffineSystem(*args, **kwargs)
    except ConfigError as err:
        raise _keyed(err, "system") from None


def _expression_system(cfg: ExperimentConfig) -> ControlAffineSystem:
    s = cfg.system
    states, inputs = list(s.states), list(s.inputs)
    if not states:
        raise ConfigError("at least one state name is needed", key="system.states")
    if not inputs:
        raise ConfigError("at least one input name is needed", key="system.inputs")
    dup = sorted({v for v in states + inputs if (states + inputs).count(v) > 1})
    if dup:
        where = "system.states" if states.count(dup[0]) > 1 else "system.inputs"
        raise ConfigError(
            f"name {dup[0]!r} is declared twice (states and inputs need distinct names)", key=where
        )
    n, m = len(states), len(inputs)
    if len(s.f) != n:
        raise ConfigError(f"f needs {n} entries (one per state), got {len(s.f)}", key="system.f")
    if len(s.g) != n:
        raise ConfigError(f"g needs {n} rows (one per state), got {len(s.g)}", key="system.g")
    for i, row in enumerate(s.g):
        if len(row) != m:
            raise ConfigError(
                f"every row of g needs {m} entries (one per input), got {len(row)}",
                key=f"system.g[{i}]",
            )
    f = VectorExpression(s.f, states, where="system.f")
    g = MatrixExpression(s.g, states, where="system.g")
    u_min = None if s.u_min is None else _vec(s.u_min, m, "system.u_min")
    u_max = None if s.u_max is None else _vec(s.u_max, m, "system.u_max")
    try:
        return ControlAffineSystem(
            f,
            g,
            n,
            m,
            u_min=u_min,
            u_max=u_max,
            name=s.name or cfg.name,
            state_names=tuple(states),
            input_names=tuple(inputs),
            test_state=np.full(n, 0.1),
        )
    except ConfigError as err:
        raise _keyed(err, "system") from None


def _barriers(cfg: ExperimentConfig, system: ControlAffineSystem) -> list[Barrier]:
    names = list(system.state_names)
    spec = cfg.barrier
    exprs = spec.expressions
    labels = spec.names or (["h"] if len(exprs) == 1 else [f"h{j + 1}" for j in range(len(exprs))])
    out = []
    for j, (text, label) in enumerate(zip(exprs, labels, strict=True)):
        where = "barrier.h" if not isinstance(spec.h, list) else f"barrier.h[{j}]"
        e = ScalarExpression(text, names, where=where)
        out.append(
            Barrier(
                e,
                e.gradient,
                system.nstates,
                name=label,
                batch=e.batch,
                expression=str(text),
                validate=False,
            )
        )
    return out


def _nominal(cfg: ExperimentConfig, system: ControlAffineSystem):
    nominal = cfg.controller.nominal if cfg.controller else None
    if nominal is None:
        return None
    texts = nominal if isinstance(nominal, list) else [nominal]
    if len(texts) != system.ninputs:
        raise ConfigError(
            f"needs {system.ninputs} expressions (one per input), got {len(texts)}",
            key="controller.nominal",
        )
    return VectorExpression(texts, list(system.state_names), where="controller.nominal")


def build_trigger(spec: Any, where: str, miet: float | None = None) -> Trigger:
    """Build one trigger from its validated spec; ``period: miet`` uses ``miet``."""
    label = trigger_label(spec)
    common = {"label": label, "max_interval": spec.max_interval}
    try:
        if spec.type == "periodic":
            period = spec.period
            if period == "miet":
                if miet is None:
                    raise ConfigError(
                        "period 'miet' needs a strong, superset or direct trigger with a MIET "
                        "bound "
                        "in the file (and issf.F)",
                        key="period",
                    )
                period = miet
            return Periodic(period, **common)
        if spec.type == "naive":
            return Naive(spec.sigma, **common)
        beta = _ck(spec.beta, "beta") if getattr(spec, "beta", None) is not None else None
        if spec.type == "strong":
            return Strong(spec.sigma, beta, **common)
        if spec.type == "superset":
            return Superset(spec.sigma, spec.b, beta, **common)
        if spec.type in ("direct", "self"):
            lip = spec.lipschitz
            if lip == "estimate":
                raise ConfigError("resolved by the caller", key="lipschitz")
            cls = Direct if spec.type == "direct" else SelfTriggered
            return cls(spec.sigma, beta, lip, **common)
        if spec.type == "any_of":
            members = [
                build_trigger(m, f"{where}.members[{i}]", miet) for i, m in enumerate(spec.members)
            ]
            return AnyOf(members, **common)
    except ConfigError as err:
        key = f"{where}.{err.key}" if err.key else where
        raise ConfigError(err.reason, key=key) from None
    raise ConfigError(f"unknown trigger type {spec.type!r}", key=f"{where}.type")


def _resolve_direct_lipschitz(spec: Any, built: BuiltExperiment, where: str) -> Any:
    """Replace ``lipschitz: estimate`` by an estimated constant (recursively in any_of)."""
    if spec.type in ("direct", "self") and spec.lipschitz == "estimate":
        from ..constants import estimate_direct_lipschitz

        est = cfg_estimate(built.config, where)
        beta = _ck(spec.beta, f"{where}.beta") if spec.beta is not None else None
        value, info = estimate_direct_lipschitz(
            built.system, built.barriers, built.controller, built.issf, beta, est
        )
        built.notes.append(f"{where}.lipschitz = {value:.6g}: {info}")
        return spec.model_copy(update={"lipschitz": value})
    if spec.type == "any_of":
        members = [
            _resolve_direct_lipschitz(m, built, f"{where}.members[{i}]")
            for i, m in enumerate(spec.members)
        ]
        return spec.model_copy(update={"members": members})
    return spec


def cfg_estimate(cfg: ExperimentConfig, where: str):
    """The ``issf.estimate`` block, required by any ``estimate`` constant."""
    from .config import EstimateSpec

    if cfg.issf is None or cfg.issf.estimate is None:
        raise ConfigError(
            "an 'estimate' constant needs an issf.estimate block "
            "(region, box, error_max, samples, seed)",
            key=where,
        )
    est: EstimateSpec = cfg.issf.estimate
    return est


def build_experiment(cfg: ExperimentConfig) -> BuiltExperiment:
    """Build system, barriers, safe controller, constants and triggers of an experiment file."""
    scenario: Scenario | None = None
    notes: list[str] = []
    if cfg.system.type == "expression":
        system = _expression_system(cfg)
    else:
        try:
            scenario = builtin_scenario(cfg.system.type, cfg.system.params)
        except ConfigError as err:
            raise _keyed(err, "system", "system.params") from None
        system = scenario.system
        if cfg.system.u_min is not None or cfg.system.u_max is not None:
            system = _checked_system(
                system.f,
                system.g,
                system.nstates,
                system.ninputs,
                u_min=system.u_min
                if cfg.system.u_min is None
                else _vec(cfg.system.u_min, system.ninputs, "system.u_min"),
                u_max=system.u_max
                if cfg.system.u_max is None
                else _vec(cfg.system.u_max, system.ninputs, "system.u_max"),
                name=system.name,
                state_names=system.state_names,
                input_names=system.input_names,
                validate=False,
            )
        notes.append(f"system {cfg.system.type}: {scenario.notes}")
    # barriers
    if cfg.barrier is not None:
        barriers = _barriers(cfg, system)
    elif scenario is not None:
        barriers = list(scenario.barriers)
    else:
        raise ConfigError("an expression system needs a barrier: {h: '...'}", key="barrier")
    # controller
    nominal = _nominal(cfg, system)
    if (
        nominal is None
        and scenario is not None
        and (cfg.controller is None or cfg.controller.nominal is None)
    ):
        nominal = scenario.nominal
    fspec = cfg.controller.filter if cfg.controller is not None else None
    filter_kwargs: dict[str, Any] | None
    if fspec is not None:
        solver_options: dict[str, Any] = dict(fspec.solver_options)
        solver = fspec.solver
        if fspec.fallback is not None:
            solver = "fallback"
            solver_options["chain"] = tuple(fspec.fallback)
        filter_kwargs = {
            "alpha": make_class_k(fspec.alpha.as_dict(), where="controller.filter.alpha"),
            "margin": fspec.margin,
            "weight": fspec.weight,
            "solver": solver,
            "on_infeasible": fspec.on_infeasible,
            "relax_penalty": fspec.relax_penalty,
            "solver_options": solver_options,
        }
    elif scenario is not None and cfg.controller is None:
        filter_kwargs = dict(scenario.filter) if scenario.filter is not None else None
    else:
        filter_kwargs = None
    if filter_kwargs is not None:
        try:
            controller: Controller = CBFQPFilter(system, barriers, nominal, **filter_kwargs)
        except UnknownSolverError as err:
            key = (
                "controller.filter.fallback"
                if fspec and fspec.fallback
                else "controller.filter.solver"
            )
            raise ConfigError(str(err), key=key) from None
        except ConfigError as err:
            if err.key:
                key = f"controller.filter.{err.key}"
            elif "option" in err.reason or "chain" in err.reason:
                key = "controller.filter.solver_options"
            elif "relax_penalty" in err.reason:
                key = "controller.filter.relax_penalty"
            else:
                key = "controller.filter"
            raise ConfigError(err.reason, key=key) from None
    else:
        if nominal is None:
            raise ConfigError(
                "give controller.nominal, controller.filter, or both", key="controller"
            )
        controller = NominalController(system, nominal)
    # ISSf constants
    issf = _issf(cfg, scenario, filter_kwargs, system, barriers, controller, notes)
    # simulation
    sim = cfg.simulation
    if sim.x0 is not None:
        x0 = _vec(sim.x0, system.nstates, "simulation.x0")
    elif scenario is not None:
        x0 = np.asarray(scenario.x0, dtype=float)
    else:
        raise ConfigError("required key is missing", key="simulation.x0")
    t_final = sim.t_final if sim.t_final is not None else (scenario.t_final if scenario else None)
    if t_final is None:
        raise ConfigError("required key is missing", key="simulation.t_final")
    built = BuiltExperiment(
        config=cfg,
        system=system,
        barriers=barriers,
        controller=controller,
        issf=issf,
        triggers=[],
        x0=x0,
        t_final=float(t_final),
        sim_options={
            "max_events": sim.max_events,
            "rtol": sim.rtol,
            "atol": sim.atol,
            "max_step": math.inf if sim.max_step is None else sim.max_step,
            "max_points": sim.max_points,
        },
        notes=notes,
        scenario=scenario,
    )
    specs = [
        _resolve_direct_lipschitz(s, built, f"triggers[{i}]") for i, s in enumerate(cfg.triggers)
    ]
    # triggers: first those that do not depend on `period: miet`
    ctx = built.context
    triggers: list[Trigger | None] = [None] * len(specs)
    mietable: list[float] = []
    for i, spec in enumerate(specs):
        if not _needs_miet(spec):
            trig = build_trigger(spec, f"triggers[{i}]")
            try:
                bound = trig.miet(ctx)
            except ConfigError as err:
                if err.key and err.key.startswith("issf"):
                    raise ConfigError(
                        f"{err.reason} (needed by triggers[{i}], {spec.type})", key=err.key
                    ) from None
                key = f"triggers[{i}].{err.key}" if err.key else f"triggers[{i}]"
                raise ConfigError(err.reason, key=key) from None
            triggers[i] = trig
            if spec.type in ("strong", "superset", "direct", "self") and bound is not None:
                mietable.append(bound)
    miet = min(mietable) if mietable else None
    for i, spec in enumerate(specs):
        if triggers[i] is None:
            triggers[i] = build_trigger(spec, f"triggers[{i}]", miet)
            if miet is not None:
                notes.append(
                    f"triggers[{i}] ({triggers[i].label}): period 'miet' = {miet:.6g} s, "
                    "the smallest MIET bound of the file's strong/superset/direct triggers"
                )
    built.triggers = [t for t in triggers if t is not None]
    return built


def _needs_miet(spec: Any) -> bool:
    if spec.type == "periodic":
        return spec.period == "miet"
    if spec.type == "any_of":
        return any(_needs_miet(m) for m in spec.members)
    return False


def _issf(cfg, scenario, filter_kwargs, system, barriers, controller, notes) -> ISSfConstants:
    spec = cfg.issf
    base = scenario.issf if scenario is not None else None
    sources: dict[str, str] = dict(base.sources) if base is not None else {}
    if spec is None:
        if base is not None:
            return base
        alpha = filter_kwargs["alpha"] if filter_kwargs else Linear(1.0)
        return ISSfConstants(
            alpha=alpha,
            iota=Linear(1.0),
            d=0.0,
            F=None,
            sources={
                "alpha": "the filter's alpha" if filter_kwargs else "default r",
                "iota": "not given (no MIET bound)",
                "d": "not given",
                "F": "not given (no MIET bound)",
            },
        )
    # alpha
    if spec.alpha is not None:
        alpha = make_class_k(spec.alpha.as_dict(), where="issf.alpha")
        sources["alpha"] = "given"
    elif base is not None:
        alpha = base.alpha
    elif filter_kwargs is not None:
        alpha = filter_kwargs["alpha"]
        sources["alpha"] = "the filter's alpha (controller.filter.alpha)"
    else:
        alpha = Linear(1.0)
        sources["alpha"] = "default: alpha(r) = r"
    # d
    d: Any = spec.d
    if d is None:
        d = base.d if base is not None else (filter_kwargs["margin"] if filter_kwargs else 0.0)
        if base is None:
            sources["d"] = "the filter's margin" if filter_kwargs else "default 0"
    elif d == "margin":
        if filter_kwargs is None:
            raise ConfigError("'margin' needs a controller.filter with a margin", key="issf.d")
        d = filter_kwargs["margin"]
        sources["d"] = "the filter's margin (the QP constraint holds with d at the sampled state)"
    else:
        if d != "estimate":
            sources["d"] = "given"
    iota: Any = spec.iota
    if iota is None:
        if base is not None:
            iota = base.iota
        else:
            iota = Linear(1.0)
            sources["iota"] = "not given: iota(s) = s (set issf.iota)"
    elif iota != "estimate":
        iota = make_class_k(iota.as_dict(), where="issf.iota")
        sources["iota"] = "given"
    F: Any = spec.F
    if F is None:
        F = base.F if base is not None else None
        if base is None:
            sources["F"] = "not given (no MIET bound)"
    elif F != "estimate":
        sources["F"] = "given"
    if "estimate" in (d, iota, F):
        from ..constants import estimate_constants

        est = cfg_estimate(cfg, "issf")
        values, info = estimate_constants(
            system,
            barriers,
            controller,
            alpha,
            est,
            d=None if d == "estimate" else float(d),
            estimate_iota=iota == "estimate",
            estimate_F=F == "estimate",
        )
        if d == "estimate":
            d = values["d"]
            sources["d"] = info["d"]
        if iota == "estimate":
            iota = Linear(values["iota"])
            sources["iota"] = info["iota"]
        if F == "estimate":
            F = values["F"]
            sources["F"] = info["F"]
        notes.append("estimated constants: " + "; ".join(f"{k}: {v}" for k, v in info.items()))
    try:
        return ISSfConstants(
            alpha=alpha, iota=iota, d=float(d), F=None if F is None else float(F), sources=sources
        )
    except SafeFilterError:
        raise

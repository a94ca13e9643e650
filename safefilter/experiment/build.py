"""Turn a validated :class:`ExperimentConfig` into library objects.

Cross-key rules that the models cannot check alone are enforced here, each
with the key path in the error: lengths against the system's dimensions,
expressions only in declared names, ``strong`` requiring ``d > 0``,
``beta >= alpha``, ``period: miet`` needing a trigger with a MIET bound.
"""

from __future__ import annotations

import inspect
import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..barriers import Barrier, check_relative_degree
from ..class_k import ClassK, Linear, make_class_k
from ..errors import ConfigError, SafeFilterError, SafeFilterWarning, UnknownSolverError
from ..expressions import (
    MatrixExpression,
    ScalarExpression,
    VectorExpression,
    validate_names,
)
from ..filter import CBFQPFilter, Controller, NominalController
from ..issf import ISSfConstants
from ..scenario import Scenario, builtin_scenario
from ..systems import ControlAffineSystem
from ..triggers import (
    AnyOf,
    Direct,
    Drift,
    Naive,
    Periodic,
    Region,
    SelfTriggered,
    Strong,
    Superset,
    Trigger,
    TriggerContext,
)
from .config import (
    DEFAULT_MAX_STEPS,
    ClassKSpec,
    ExperimentConfig,
    check_step_budget,
    trigger_label,
)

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
    #: The validated trigger specs (``lipschitz: estimate`` resolved), parallel to ``triggers``.
    trigger_specs: list[Any] = field(default_factory=list)
    #: The smallest MIET bound of the file's strong/superset/direct/self triggers (``period: miet``).
    miet: float | None = None
    #: ``compare.pareto`` resolved: ``(family, parameter, value, spec)`` per run.
    pareto: list[tuple[str, str, float, Any]] = field(default_factory=list)

    @property
    def context(self) -> TriggerContext:
        return TriggerContext(self.system, self.barriers, self.issf)

    @property
    def analytic(self) -> bool:
        """The built-in system's analytic constants are the ones in use (not replaced)."""
        sc = self.scenario
        return (
            sc is not None
            and sc.issf is not None
            and str(self.issf.sources.get("F", "")).startswith("analytic")
            and str(self.issf.sources.get("iota", "")).startswith("analytic")
        )

    @property
    def region(self) -> tuple[Any, str | None]:
        """``(in_region, description)`` of the region the analytic constants hold on.

        ``(None, None)`` unless the built-in's analytic constants are in use: the audit of
        every run then records where the state left that region.
        """
        if not self.analytic:
            return None, None
        extra = self.scenario.extra
        return extra.get("in_region"), extra.get("region")


def _ck(spec: ClassKSpec | None, where: str, default: ClassK | None = None) -> ClassK | None:
    if spec is None:
        return default
    return make_class_k(spec.as_dict(), where=where)


def _vec(values: Any, n: int, key: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    if "u_" in key and np.ndim(values) == 0:  # a scalar input bound applies to every input
        arr = np.full(n, float(values))
    if arr.shape != (n,):
        shown = [float(v) for v in arr.ravel()[:8]]
        more = ", ..." if arr.size > 8 else ""
        raise ConfigError(
            f"expected {n} entries (one per {'input' if 'u_' in key else 'state'}), "
            f"got {arr.size}: {str(shown)[:-1]}{more}]",
            key=key,
        )
    return arr


def _simulate_accepts(name: str) -> bool:
    """Whether :func:`safefilter.simulate` takes the keyword ``name`` (it grows new guards)."""
    from ..simulate import simulate as fn

    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


#: Stability limit |h lambda| of the explicit Dormand-Prince 5(4) pair (about 3.3).
_DOPRI_STABILITY = 3.3


def _check_sample_budget(trig: Trigger, key: str, t_final: float, max_steps: int | None) -> None:
    """Refuse a sample or check period with more samples over the horizon than the step budget.

    Every sample of a sampled-data trigger (``sample_period``) and every check of a
    drift trigger (``check_period``) ends an integrator step, so ``t_final / period``
    samples need at least as many steps: ``sample_period: 1e-300`` would validate and
    then never finish (the check of ``simulation.max_step``, applied to the samples).

    Parameters
    ----------
    trig : Trigger
        A built trigger (the members of an ``any_of`` are checked too).
    key : str
        Its key path, ``triggers[i]``.
    t_final : float
        The horizon [s].
    max_steps : int or None
        ``simulation.max_steps`` (:data:`DEFAULT_MAX_STEPS` when None).

    Raises
    ------
    ConfigError
        Keyed ``<key>.sample_period`` or ``<key>.check_period`` (``members[j]`` inside).
    """
    budget = DEFAULT_MAX_STEPS if max_steps is None else max_steps
    for name in ("sample_period", "check_period"):
        period = getattr(trig, name, None)
        if period is not None and not t_final / period <= budget:
            raise ConfigError(
                f"{name} = {period!r} means t_final / {name} = {t_final / period:.3g} samples, "
                f"each one integrator step at least, more than the step budget {budget} "
                f"({'max_steps' if max_steps is not None else 'the default; raise max_steps'}); "
                f"use {name} >= {t_final / budget:.3g}",
                key=f"{key}.{name}",
            )
    for j, member in enumerate(getattr(trig, "members", None) or ()):
        _check_sample_budget(member, f"{key}.members[{j}]", t_final, max_steps)


def _check_stiffness(
    system: ControlAffineSystem, x0: np.ndarray, t_final: float, max_steps: int | None
) -> None:
    """Refuse a drift so stiff at ``x0`` that an explicit integrator cannot reach ``t_final``.

    An explicit Runge-Kutta step is stable only for ``h |lambda| <~ 3.3``, so a drift
    whose Jacobian at ``x0`` has an eigenvalue of magnitude ``rho`` needs at least about
    ``rho t_final / 3.3`` steps (``f = -1e9 x`` over 10 s: 3e9 steps, hours). When that
    exceeds the step budget the file is refused up front, keyed ``system.f``.
    """
    budget = DEFAULT_MAX_STEPS if max_steps is None else max_steps
    n = system.nstates
    try:
        jac = None
        if system.f_jacobian is not None:
            jac = np.asarray(system.f_jacobian(x0), dtype=float).reshape(n, n)
        else:
            jac = np.empty((n, n))
            for j in range(n):
                step = 1e-6 * (1.0 + abs(float(x0[j])))
                e = np.zeros(n)
                e[j] = step
                jac[:, j] = (
                    np.asarray(system.f(x0 + e), dtype=float)
                    - np.asarray(system.f(x0 - e), dtype=float)
                ) / (2 * step)
        with np.errstate(all="ignore"):
            rho = float(np.max(np.abs(np.linalg.eigvals(jac)))) if np.all(np.isfinite(jac)) else 0.0
    except (ArithmeticError, ValueError, TypeError, np.linalg.LinAlgError, SafeFilterError):
        return  # not evaluable at x0: the run reports what happens
    needed = rho * t_final / _DOPRI_STABILITY
    if needed > budget:
        raise ConfigError(
            f"the system is stiff at x0 (its Jacobian has an eigenvalue of magnitude "
            f"{rho:.3g}): an explicit integrator needs about {needed:.3g} steps to reach "
            f"t_final = {t_final:g}, more than the step budget {budget} "
            "(simulation.max_steps); rescale time or shorten t_final",
            key="system.f",
        )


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
    # names first, under their own keys (they are checked again by the expressions)
    validate_names(states, where="system.states")
    try:
        validate_names(inputs, where="system.inputs")
    except ConfigError as err:
        raise ConfigError(err.reason.replace("state name", "input name"), key=err.key) from None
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


def _barriers(
    cfg: ExperimentConfig, system: ControlAffineSystem, check_degree: bool = True
) -> list[Barrier]:
    names = list(system.state_names)
    spec = cfg.barrier
    exprs = spec.expressions
    labels = spec.names or (["h"] if len(exprs) == 1 else [f"h{j + 1}" for j in range(len(exprs))])
    out = []
    for j, (text, label) in enumerate(zip(exprs, labels, strict=True)):
        where = "barrier.h" if not isinstance(spec.h, list) else f"barrier.h[{j}]"
        e = ScalarExpression(text, names, where=where)
        bar = Barrier(
            e,
            e.gradient,
            system.nstates,
            name=label,
            batch=e.batch,
            expression=str(text),
            validate=False,
        )
        if spec.relative_degree > 1:
            from ..hocbf import high_order_barrier  # (imports sympy: only where used)

            bar = high_order_barrier(
                bar,
                system,
                spec.relative_degree,
                [a.as_dict() for a in spec.alpha_chain or []],
                name=label,
                key="barrier",
            )
        elif check_degree:
            check_relative_degree(bar, system, key=where)
        out.append(bar)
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
        sampled = {"sample_period": getattr(spec, "sample_period", None)}
        if spec.type == "naive":
            return Naive(spec.sigma, **common, **sampled)
        beta = _ck(spec.beta, "beta") if getattr(spec, "beta", None) is not None else None
        if spec.type == "strong":
            return Strong(spec.sigma, beta, **common, **sampled)
        if spec.type == "superset":
            return Superset(spec.sigma, spec.b, beta, **common, **sampled)
        if spec.type in ("direct", "self"):
            lip = spec.lipschitz
            if lip == "estimate":
                raise ConfigError("resolved by the caller", key="lipschitz")
            cls = Direct if spec.type == "direct" else SelfTriggered
            return cls(spec.sigma, beta, lip, greedy=spec.greedy, **common, **sampled)
        if spec.type == "region":
            return Region(spec.radius, shape=spec.shape, **common)
        if spec.type == "drift":
            return Drift(spec.epsilon, spec.relative, spec.floor, spec.check_period, **common)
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
    """Replace ``lipschitz: estimate`` by an estimated constant (recursively in any_of).

    On a built-in system whose analytic constants are in use, a direct or self-triggered
    rule without ``lipschitz`` (and with ``beta = alpha``, the case the derivation covers)
    gets the built-in's analytic constant, with a note.
    """
    if (
        spec.type in ("direct", "self")
        and spec.lipschitz is None
        and spec.beta is None
        and built.analytic
        and built.scenario.extra.get("direct_lipschitz") is not None
    ):
        value = float(built.scenario.extra["direct_lipschitz"])
        src = built.scenario.extra.get("direct_lipschitz_source", "analytic")
        built.notes.append(f"{where}.lipschitz = {value:.6g}: the built-in's constant ({src})")
        return spec.model_copy(update={"lipschitz": value})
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
        params, moved = _filter_params(cfg)
        try:
            scenario = builtin_scenario(cfg.system.type, params)
        except ConfigError as err:
            for name in moved:  # a value taken from controller.filter: name that key
                if err.key == f"system.params.{name}":
                    raise ConfigError(err.reason, key=f"controller.filter.{name}") from None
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
        # the relative degree matters only where the barrier enters a CBF-QP row
        in_qp = (cfg.controller is not None and cfg.controller.filter is not None) or (
            cfg.controller is None and scenario is not None and scenario.filter is not None
        )
        barriers = _barriers(cfg, system, check_degree=in_qp)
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
        given = fspec.model_fields_set
        base_filter = scenario.filter if scenario is not None and scenario.filter else {}
        filter_kwargs = {
            # a built-in's own alpha and margin unless the file sets them
            "alpha": make_class_k(fspec.alpha.as_dict(), where="controller.filter.alpha")
            if "alpha" in given or "alpha" not in base_filter
            else base_filter["alpha"],
            "margin": fspec.margin
            if "margin" in given or "margin" not in base_filter
            else base_filter["margin"],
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
    _check_margin(issf, controller, notes)
    # simulation
    sim = cfg.simulation
    if sim.x0 is not None:
        x0 = _vec(sim.x0, system.nstates, "simulation.x0")
    elif scenario is not None:
        x0 = np.asarray(scenario.x0, dtype=float)
    else:
        raise ConfigError("required key is missing", key="simulation.x0")
    _check_closed_form(controller, x0)
    _warn_outside(barriers, x0)
    t_final = sim.t_final if sim.t_final is not None else (scenario.t_final if scenario else None)
    if t_final is None:
        raise ConfigError("required key is missing", key="simulation.t_final")
    if sim.max_step is not None:
        try:
            check_step_budget(float(t_final), sim.max_step, sim.max_steps)
        except ValueError as err:
            raise ConfigError(str(err), key="simulation.max_step") from None
    _check_stiffness(system, x0, float(t_final), sim.max_steps)
    sim_options = {
        "max_events": sim.max_events,
        "rtol": sim.rtol,
        "atol": sim.atol,
        "max_step": math.inf if sim.max_step is None else sim.max_step,
        "max_points": sim.max_points,
    }
    if sim.compiled:
        sim_options["compiled"] = True
    if _simulate_accepts("max_steps"):
        sim_options["max_steps"] = DEFAULT_MAX_STEPS if sim.max_steps is None else sim.max_steps
    elif sim.max_steps is not None:
        notes.append(
            "simulation.max_steps is checked against t_final / max_step and the stiffness at "
            "x0, but this version of the simulator does not stop a run at the step budget"
        )
    built = BuiltExperiment(
        config=cfg,
        system=system,
        barriers=barriers,
        controller=controller,
        issf=issf,
        triggers=[],
        x0=x0,
        t_final=float(t_final),
        sim_options=sim_options,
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
    for i, trig in enumerate(triggers):
        if trig is not None:
            _check_sample_budget(trig, f"triggers[{i}]", float(t_final), sim.max_steps)
    built.triggers = [t for t in triggers if t is not None]
    built.trigger_specs = list(specs)
    built.miet = miet
    if cfg.compare is not None and cfg.compare.pareto is not None:
        built.pareto = pareto_specs(cfg.compare.pareto, specs)
    return built


def pareto_specs(pareto: Any, specs: list[Any]) -> list[tuple[str, str, float, Any]]:
    """The trigger specs of a ``compare.pareto`` block, checked against the file's triggers.

    Each family key names a trigger (its label, else the first trigger of that type);
    each value replaces one parameter of that trigger's (resolved) spec, and the result
    is validated as a trigger of its type, so a bad value fails before anything runs.

    Returns
    -------
    list of (family, parameter, value, spec)
        ``family`` is the label of the trigger the key named (so its own run and its
        sweep share a colour); the spec's label is ``"<key> <parameter>=<value>"``.

    Raises
    ------
    ConfigError
        Keyed ``compare.pareto.<family>`` (no such trigger), ``...<family>.<parameter>``
        (not a parameter of that trigger) or ``...<family>.<parameter>[i]`` (a bad value).
    """
    from pydantic import ValidationError

    from .config import PARETO_ALIASES, TRIGGER_SPECS

    out: list[tuple[str, str, float, Any]] = []
    labels = [trigger_label(s) for s in specs]
    for fam, (param, values) in pareto.families().items():
        where = f"compare.pareto.{fam}"
        if fam in labels:
            base = specs[labels.index(fam)]
        else:
            of_type = [s for s in specs if s.type == fam]
            if not of_type:
                raise ConfigError(
                    f"no trigger labelled or of type {fam!r} in triggers (labels: "
                    f"{', '.join(labels)})",
                    key=where,
                )
            base = of_type[0]
        if base.type == "periodic":
            raise ConfigError(
                "the periodic curve is 'periodic: {period: [...]}' or '{count: N}'", key=where
            )
        field = PARETO_ALIASES.get(param, param)
        model = TRIGGER_SPECS[base.type]
        numeric = sorted(
            n
            for n, f in model.model_fields.items()
            if n not in ("label", "type", "members", "beta")
        )
        if field not in model.model_fields or field not in numeric:
            raise ConfigError(
                f"{param!r} is not a parameter of a {base.type} trigger; choose one of "
                f"{', '.join(numeric)}",
                key=f"{where}.{param}",
            )
        body = base.model_dump(mode="python", exclude_none=True)
        for i, value in enumerate(values):
            label = f"{fam} {param}={value:g}"
            try:
                spec = model.model_validate({**body, field: value, "label": label})
            except ValidationError as exc:
                msg = "; ".join(e.get("msg", "") for e in exc.errors())
                raise ConfigError(
                    f"{msg.removeprefix('Value error, ')} (got {value!r})",
                    key=f"{where}.{param}[{i}]",
                ) from None
            out.append((trigger_label(base), param, float(value), spec))
    return out


def _warn_outside(barriers: list[Barrier], x0: np.ndarray) -> None:
    """Warn when the initial state is outside the safe set (no guarantee starts there).

    For a high-order barrier the safe set is where every function of the chain is >= 0.
    """
    for bar in [c for b in barriers for c in (*b.chain, b)]:
        try:
            value = float(bar(x0))
        except Exception:  # an expression that fails at x0 is reported by the run
            continue
        if value < 0:
            warnings.warn(
                f"simulation.x0: x0 = {np.round(x0, 6).tolist()} is outside the safe set "
                f"({bar.name}(x0) = {value:.6g} < 0); the safety guarantees assume h(x0) >= 0",
                SafeFilterWarning,
                stacklevel=3,
            )
            return


def _check_closed_form(controller: Controller, x0: np.ndarray) -> None:
    """``solver: closed_form`` on a QP it cannot solve fails here, not at the first event."""
    applies = getattr(getattr(controller, "backend", None), "applies", None)
    if not isinstance(controller, CBFQPFilter) or applies is None:
        return
    try:
        prob, _ = controller.problem(x0)
    except Exception:  # a nominal controller that fails at x0 is reported by the run
        return
    if not applies(prob):
        raise ConfigError(
            f"closed_form does not apply to this QP ({prob.nrows} barrier rows, "
            f"box={prob.has_box}): it needs one barrier, and a diagonal weight with a box; "
            "use solver 'auto' or 'daqp'",
            key="controller.filter.solver",
        )


def _needs_miet(spec: Any) -> bool:
    if spec.type == "periodic":
        return spec.period == "miet"
    if spec.type == "any_of":
        return any(_needs_miet(m) for m in spec.members)
    return False


def _filter_params(cfg: ExperimentConfig) -> tuple[dict[str, Any], list[str]]:
    """``system.params`` plus the filter's explicit ``alpha``/``margin`` of a built-in.

    A built-in derives its constants for its own filter (parameters ``alpha``, a
    linear gain, and ``margin``); a file that sets them under ``controller.filter``
    gets them passed to the factory, so filter and analytic constants agree.
    """
    from ..scenario import BUILTIN_SYSTEMS

    params = dict(cfg.system.params)
    fspec = cfg.controller.filter if cfg.controller is not None else None
    factory = BUILTIN_SYSTEMS.get(cfg.system.type)
    if fspec is None or factory is None:
        return params, []
    import inspect

    accepted = inspect.signature(factory).parameters
    wanted: dict[str, Any] = {}
    if "margin" in fspec.model_fields_set:
        wanted["margin"] = fspec.margin
    if "alpha" in fspec.model_fields_set and fspec.alpha.type == "linear":
        wanted["alpha"] = fspec.alpha.gain
    moved = []
    for name, value in wanted.items():
        if name not in accepted:
            continue
        if name in params and params[name] != value:
            raise ConfigError(
                f"{value!r} conflicts with system.params.{name} = {params[name]!r}; "
                "set it in one place",
                key=f"controller.filter.{name}",
            )
        params[name] = value
        moved.append(name)
    return params, moved


def _builtin_constants_apply(cfg, scenario, filter_kwargs) -> str | None:
    """Why a built-in's analytic constants do not hold for the file's closed loop (or None)."""
    if cfg.barrier is not None:
        return "the file replaces the barrier"
    if cfg.system.u_min is not None or cfg.system.u_max is not None:
        return "the file changes the input bounds (set them in system.params instead)"
    if (scenario.filter is None) != (filter_kwargs is None):
        return (
            "the file adds a CBF-QP filter"
            if scenario.filter is None
            else "the file drops the filter"
        )
    if scenario.filter is None:
        if cfg.controller is not None and cfg.controller.nominal is not None:
            return "the file replaces the (unfiltered) nominal controller"
        return None
    for key in ("alpha", "margin"):
        mine, theirs = filter_kwargs.get(key), scenario.filter.get(key)
        if theirs is not None and repr(mine) != repr(theirs):
            return f"the file's filter {key} {mine!r} differs from the built-in's {theirs!r}"
    return None


def _issf(cfg, scenario, filter_kwargs, system, barriers, controller, notes) -> ISSfConstants:
    spec = cfg.issf
    base = scenario.issf if scenario is not None else None
    if base is not None:
        why = _builtin_constants_apply(cfg, scenario, filter_kwargs)
        if why is not None:
            notes.append(
                f"the analytic constants of {cfg.system.type} are not used: {why}; "
                "give them under issf (or estimate them)"
            )
            base = None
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


def _check_margin(issf: ISSfConstants, controller: Controller, notes: list[str]) -> None:
    """Warn when ``issf.d`` exceeds the CBF-QP's margin.

    At a sampled state where its constraint is active the QP gives exactly
    ``Lfh + Lgh u = -alpha(h) + margin``, so the ISSf inequality at ``e = 0`` holds with
    ``d <= margin`` only: a larger ``d`` makes every MIET bound computed from it (strong,
    direct, self-triggered) unfounded whenever the constraint becomes active.
    """
    margin = getattr(controller, "margin", None)
    if margin is None:
        return
    ds = issf.d if isinstance(issf.d, (list, tuple)) else [issf.d]
    worst = max(float(v) for v in ds)
    if worst > margin * (1 + 1e-12):
        msg = (
            f"issf.d = {worst:g} exceeds the filter's margin {margin:g}: the QP guarantees the "
            "strong ISSf margin only up to its own margin where its constraint is active, so MIET "
            "bounds computed from d may not hold (set issf.d: margin)"
        )
        notes.append(msg)
        warnings.warn(msg, SafeFilterWarning, stacklevel=3)

"""The reference of the experiment file, generated from the validated models.

:func:`render_markdown` walks :class:`~safefilter.experiment.config.ExperimentConfig`
and every model it reaches, and writes one table per model (one per trigger type):
key, type, default and description. Types and defaults come from the pydantic
models themselves, so the reference cannot drift from what ``safefilter validate``
accepts. A description is the field's own ``description`` when the model gives one,
else the entry of :data:`DESCRIPTIONS` (the models carry their rules in validators,
which this text summarises).

``python -m safefilter.experiment.yaml_reference`` prints the Markdown; the
documentation site renders it on its *YAML reference* page.
"""

from __future__ import annotations

import re
import types
import typing
from typing import Any, Literal

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from ..expressions import ALLOWED_FUNCTIONS
from . import config as C

__all__ = ["render_markdown", "models", "missing_descriptions", "DESCRIPTIONS", "TITLES"]

#: Section titles, and the order of the sections.
TITLES: dict[str, str] = {
    "ExperimentConfig": "Top level",
    "SystemSpec": "system",
    "BarrierSpec": "barrier",
    "ControllerSpec": "controller",
    "FilterSpec": "controller.filter",
    "ISSfSpec": "issf",
    "EstimateSpec": "issf.estimate",
    "BoxSpec": "issf.estimate.box",
    "ClassKSpec": "Class-K functions",
    "PeriodicSpec": "triggers: periodic",
    "NaiveSpec": "triggers: naive",
    "StrongSpec": "triggers: strong",
    "SupersetSpec": "triggers: superset",
    "DirectSpec": "triggers: direct",
    "SelfSpec": "triggers: self",
    "RegionSpec": "triggers: region",
    "DriftSpec": "triggers: drift",
    "AnyOfSpec": "triggers: any_of",
    "SimulationSpec": "simulation",
    "CompareSpec": "compare",
    "PeriodicCompareSpec": "compare.periodic",
    "TunedSpec": "compare.periodic.tuned",
    "SweepSpec": "sweep",
    "SweepX0Spec": "sweep.x0",
    "UniformSpec": "sweep.x0.uniform",
}

_LABEL = (
    "Name of the trigger in tables, figures and file names (default: its type); unique "
    "within the file. 1-64 letters, digits, spaces or `_ . , : + = ( ) [ ] -`."
)
_MAX_INTERVAL = (
    "Longest hold [s]: the trigger also fires when this much time has passed since the "
    "last event (a `max_interval` combinator around it). Positive."
)
_BETA = "The class-K function `beta >= alpha` of the trigger (default: `alpha`)."

#: Descriptions of the keys, ``"Model.field" -> text``, for fields without one of their own.
DESCRIPTIONS: dict[str, str] = {
    # top level
    "ExperimentConfig.name": (
        "Name of the experiment (report title, default output folder). 1-100 letters, "
        "digits, `_`, `-` or `.`, starting with a letter or digit."
    ),
    "ExperimentConfig.description": "Free text, shown at the top of the report.",
    "ExperimentConfig.system": "The control-affine system `x' = f(x) + g(x) u`.",
    "ExperimentConfig.barrier": (
        "The barrier function(s) `h`; required for an expression system, optional for a "
        "built-in one (which has its own)."
    ),
    "ExperimentConfig.controller": (
        "The nominal controller and the CBF-QP safety filter around it (default: the "
        "built-in system's controller)."
    ),
    "ExperimentConfig.issf": (
        "Constants of the closed loop's ISSf-BF inequality, which the trigger laws and the "
        "MIET bounds use."
    ),
    "ExperimentConfig.triggers": (
        "The trigger laws to compare, one run each; at least one, with distinct labels. "
        "Each item is a mapping with a `type` key, see the `triggers:` sections."
    ),
    "ExperimentConfig.simulation": "Initial state, horizon, budgets and integrator tolerances.",
    "ExperimentConfig.compare": (
        "Compare every event trigger with periodic resampling at its MIET bound and at the "
        "tuned period. Absent: no comparison."
    ),
    "ExperimentConfig.sweep": (
        "Run the experiment as a sweep: one case per initial state and/or per combination "
        "of values of dotted keys."
    ),
    "ExperimentConfig.output": (
        "Run folder, a relative path that stays below the working directory (no absolute "
        "path, `~` or `..` out); `--out` on the command line overrides it. Default "
        "`runs/<name>`."
    ),
    # system
    "SystemSpec.type": (
        "`expression`, or the name of a built-in system (`safefilter list` shows them: "
        "`paper_counterexample`, `adaptive_cruise_control`, `unicycle`, ...)."
    ),
    "SystemSpec.name": "Display name of the system.",
    "SystemSpec.states": "Names of the states, in order (expression systems; required there).",
    "SystemSpec.inputs": "Names of the inputs, in order (expression systems; required there).",
    "SystemSpec.f": (
        "Drift `f(x)`: one expression per state, in the declared state names "
        "(expression systems; required there)."
    ),
    "SystemSpec.g": (
        "Input matrix `g(x)`: one row per state, one expression per input "
        "(expression systems; required there)."
    ),
    "SystemSpec.u_min": (
        "Lower input bounds: one number for every input, or one per input; `-.inf` for "
        "none. Overrides a built-in system's bounds."
    ),
    "SystemSpec.u_max": "Upper input bounds, as `u_min`.",
    "SystemSpec.params": (
        "Parameters of a built-in system (`safefilter list` names them); not allowed for "
        "an expression system."
    ),
    # barrier
    "BarrierSpec.h": (
        "The barrier `h(x)` as an expression of the state names, safe set `{h >= 0}`; a "
        "list gives several barriers, one QP constraint each."
    ),
    "BarrierSpec.names": "Names of the barriers (as many as `h` has entries).",
    "BarrierSpec.relative_degree": (
        "Relative degree `r` of `h` (default 1). With `r >= 2` the barrier is the "
        "high-order CBF `psi_{r-1}` built from `h` (`psi_0 = h`, `psi_k = dpsi_{k-1}/dt + "
        "alpha_k(psi_{k-1})`); the filter's `alpha` is the last class-K function."
    ),
    "BarrierSpec.alpha_chain": (
        "The `r - 1` class-K functions `alpha_1 .. alpha_{r-1}` of a high-order barrier."
    ),
    # controller
    "ControllerSpec.nominal": (
        "The nominal controller `k_nom(x)`: one expression per input (a single expression "
        "for one input)."
    ),
    "ControllerSpec.filter": (
        "The CBF-QP safety filter around the nominal controller; without it the nominal "
        "controller is `k(x)` itself."
    ),
    "FilterSpec.alpha": "The extended class-K function `alpha` of the CBF condition.",
    "FilterSpec.margin": (
        "Strong margin `d >= 0` of the QP constraint `Lfh + Lgh u >= -alpha(h) + d`."
    ),
    "FilterSpec.solver": (
        "QP backend: `auto`, `closed_form`, `daqp`, `osqp`, `quadprog`, `cvxpy`, "
        "`qpsolvers:<name>` or `fallback` (`safefilter list` shows the installed ones)."
    ),
    "FilterSpec.weight": (
        "Weight `W` of the cost `1/2 |u - k_nom(x)|_W^2`: a number, a diagonal (one "
        "positive entry per input) or a full matrix (default: identity)."
    ),
    "FilterSpec.on_infeasible": (
        "What an infeasible QP does: `raise` (the run stops), `relax` (a slack on the "
        "barrier constraints, penalised by `relax_penalty`) or `hold` (keep the last input). "
        "Recorded per event."
    ),
    "FilterSpec.relax_penalty": "Penalty of the slack of `on_infeasible: relax`; in (0, 1e12].",
    "FilterSpec.solver_options": "Options passed to the QP backend.",
    "FilterSpec.fallback": (
        "The chain of backends tried in order by `solver: fallback` (1-8 distinct names, "
        "default `[daqp, osqp, cvxpy]`)."
    ),
    # issf
    "ISSfSpec.alpha": (
        "The class-K function `alpha` of the ISSf-BF inequality (default: the filter's "
        "`alpha`, else `alpha(r) = r`)."
    ),
    "ISSfSpec.iota": (
        "The error gain `iota` of the ISSf-BF inequality, a class-K function, or "
        "`estimate` (sampled, *estimated, not certified*)."
    ),
    "ISSfSpec.d": (
        "The strong margin `d >= 0`: a number, `margin` (the filter's margin) or "
        "`estimate`. Default: the filter's margin, else 0."
    ),
    "ISSfSpec.F": (
        "A bound on `|f(x) + g(x) k(x+e)|` over the region (Theorem 1, Assumption 3), "
        "positive, or `estimate`. Without it there is no MIET bound."
    ),
    "ISSfSpec.estimate": "How the `estimate` constants are sampled; required by any of them.",
    "EstimateSpec.region": (
        "Where states are sampled: the safe set `{h >= 0}` or the superset `{h >= -b}`."
    ),
    "EstimateSpec.b": "The shift of `region: superset`; positive, required there.",
    "EstimateSpec.box": "The box the states are sampled in (required to estimate).",
    "EstimateSpec.error_max": "Largest measurement error `|e|` sampled; positive.",
    "EstimateSpec.samples": "Number of sampled pairs; in [1, 1e7].",
    "EstimateSpec.seed": "Seed of the random generator (estimates are reproducible).",
    "EstimateSpec.safety_factor": "The sampled worst case is multiplied by this; at least 1.",
    "BoxSpec.low": "Lower corner, one entry per state.",
    "BoxSpec.high": "Upper corner, one entry per state; `low < high` in every entry.",
    # class-K
    "ClassKSpec.type": "`linear`: `a r`; `cubic`: `a r^3`; `power`: `a |r|^p sign(r)`.",
    "ClassKSpec.gain": "The gain `a`; positive.",
    "ClassKSpec.power": "The power `p >= 1` of `type: power` (only there).",
    "ClassKSpec.gain_negative": (
        "The gain on `r < 0` (default: `gain`): an asymmetric extended class-K function, "
        "so that `beta >= alpha` on all of R holds with `beta != alpha`."
    ),
    # triggers
    "PeriodicSpec.type": "`periodic`: an event every `period` seconds.",
    "PeriodicSpec.period": (
        "The period [s], positive, or `miet`: the smallest MIET bound of the file's "
        "strong, superset, direct and self triggers (the guaranteed period)."
    ),
    "NaiveSpec.type": (
        "`naive`: fires when `iota(|e|) = sigma |alpha(h(x))|` (safe, no MIET: Lemma 1)."
    ),
    "NaiveSpec.sigma": "The fraction `sigma`, in (0, 1).",
    "StrongSpec.type": (
        "`strong`: fires when `iota(|e|) = beta(h) - alpha(h) + sigma d` (Theorem 1: safe, "
        "MIET `sigma d / (L_iota F)`)."
    ),
    "StrongSpec.sigma": "The fraction `sigma`, in (0, 1].",
    "StrongSpec.beta": _BETA,
    "SupersetSpec.type": (
        "`superset`: the strong trigger for `h_b = h + b` (Theorem 2, Corollary 1): keeps "
        "`{h >= -b}` safe, with a MIET."
    ),
    "SupersetSpec.sigma": "The fraction `sigma`, in (0, 1].",
    "SupersetSpec.b": "The shift `b > 0` of the superset `{h >= -b}`.",
    "SupersetSpec.beta": _BETA,
    "DirectSpec.type": (
        "`direct`: fires when `dh(x)(f(x) + g(x) u_i) = -beta(h(x)) + (1 - sigma) d`, the "
        "barrier derivative under the held input."
    ),
    "DirectSpec.sigma": "The fraction `sigma`, in (0, 1].",
    "DirectSpec.beta": _BETA,
    "DirectSpec.lipschitz": (
        "Lipschitz constant of `x -> dh(x)(f + g u) + beta(h(x))`, for the MIET bound: a "
        "positive number or `estimate`; without it, no MIET bound."
    ),
    "SelfSpec.type": (
        "`self`: self-triggered; the next solve is scheduled at `t_i + tau_i` from bounds at "
        "`x_i`, no monitoring."
    ),
    "SelfSpec.sigma": "The fraction `sigma`, in (0, 1].",
    "SelfSpec.beta": _BETA,
    "SelfSpec.lipschitz": (
        "Lipschitz constant used to compute `tau_i`, as for `direct`: a positive number or "
        "`estimate`."
    ),
    "AnyOfSpec.type": "`any_of`: fires when any member fires.",
    "AnyOfSpec.members": "The member triggers (at least one), each a trigger mapping.",
    # simulation
    "SimulationSpec.max_steps": (
        "Budget of integration steps (accepted and rejected) of one run; the run ends with "
        "status `max_steps` when it is spent, so no run goes on without end (a stiff system, "
        "a tiny `max_step`)."
    ),
    "SimulationSpec.x0": (
        "Initial state, one finite number per state (required unless a built-in system or "
        "`sweep.x0` gives it)."
    ),
    "SimulationSpec.t_final": (
        "Horizon [s], in (0, 1e9] (required unless a built-in system gives it)."
    ),
    "SimulationSpec.max_events": (
        "Most events of a run; a run that reaches it ends with status `max_events` "
        "(the naive trigger's Zeno-like pile-up). In [1, 1e8]."
    ),
    "SimulationSpec.rtol": "Relative tolerance of the Dormand-Prince integrator; in [1e-15, 1e-2].",
    "SimulationSpec.atol": "Absolute tolerance of the integrator; in [1e-15, 1e-2].",
    "SimulationSpec.max_step": "Longest integrator step [s]; positive (default: unbounded).",
    "SimulationSpec.max_points": ("Most dense trajectory samples recorded per run; in [100, 1e8]."),
    "SimulationSpec.compiled": (
        "Run the between-events segment compiled with numba (`pip install "
        "'safefilter[fast]'`): the same events, several times faster; the first run of each "
        "closed loop pays a compile of a few seconds, cached on disk. Needs the system, the "
        "barriers and the triggers written as expressions; otherwise (or without numba) a "
        "warning says why and the run takes the Python path."
    ),
    # compare
    "CompareSpec.periodic": "Which periodic baselines to run.",
    "CompareSpec.hold_error": (
        "Also measure the hold error of the baselines (the deviation of the held input from "
        "the controller along the trajectory)."
    ),
    "PeriodicCompareSpec.guaranteed": (
        "Periodic resampling at each trigger's MIET bound (safe by the argument of Theorem 1)."
    ),
    "PeriodicCompareSpec.tuned": (
        "The tuned period: the largest period that keeps this scenario safe, by bisection. "
        "`true`/absent: the default bracket; a mapping sets it; `false`: skip."
    ),
    "TunedSpec.low": "Lower end of the bisection bracket [s]; `0 < low < high`.",
    "TunedSpec.high": "Upper end of the bisection bracket [s].",
    "TunedSpec.rtol": "Relative tolerance of the bisection; in (0, 1).",
    "TunedSpec.max_iter": "Most bisection steps; in [1, 200].",
    # sweep
    "SweepSpec.x0": "Sweep over initial states (one case per state).",
    "SweepSpec.values": (
        "Sweep over dotted keys of the file, e.g. `triggers.superset.b: [0.1, 0.5]` (a "
        "trigger is named by its label): one case per combination of values."
    ),
    "SweepX0Spec.uniform": "Sample `n` initial states uniformly in a box.",
    "SweepX0Spec.grid": "A grid: one list of values per state (at most 1e6 points).",
    "SweepX0Spec.n": "Number of uniform samples; in [1, 1e6], required with `uniform`.",
    "SweepX0Spec.seed": "Seed of the uniform samples.",
    "SweepX0Spec.points": "An explicit list of initial states.",
    "UniformSpec.low": "Lower corner, one entry per state.",
    "UniformSpec.high": "Upper corner, one entry per state.",
}


# ----------------------------------------------------------------------------------------
# walking the models
# ----------------------------------------------------------------------------------------
def _strip(tp: Any) -> Any:
    """``Annotated[X, ...]`` -> ``X``."""
    while typing.get_origin(tp) is typing.Annotated:
        tp = typing.get_args(tp)[0]
    return tp


def _union_args(tp: Any) -> list[Any] | None:
    tp = _strip(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return list(typing.get_args(tp))
    return None


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def _submodels(tp: Any) -> list[type[BaseModel]]:
    tp = _strip(tp)
    if _is_model(tp):
        return [tp]
    out: list[type[BaseModel]] = []
    for a in typing.get_args(tp):
        if a is not Ellipsis and not isinstance(a, (str, int, float, bool)):
            out += _submodels(a)
    return out


def models() -> list[type[BaseModel]]:
    """Every model reachable from :class:`ExperimentConfig`, in the order of :data:`TITLES`."""
    seen: list[type[BaseModel]] = []
    todo: list[type[BaseModel]] = [C.ExperimentConfig]
    while todo:
        m = todo.pop(0)
        if m in seen:
            continue
        seen.append(m)
        for f in m.model_fields.values():
            todo += [s for s in _submodels(f.annotation) if s not in seen]
    order = list(TITLES)
    return sorted(seen, key=lambda m: order.index(m.__name__) if m.__name__ in order else 999)


def _anchor(model: type[BaseModel]) -> str:
    return model.__name__.lower()


def _is_number(tp: Any) -> bool:
    args = _union_args(tp)
    return bool(args) and {_strip(a) for a in args} == {int, float}


def _is_expression(tp: Any) -> bool:
    """``Expr``: a string expression or a number."""
    args = _union_args(tp)
    return args is not None and len(args) == 2 and _strip(args[0]) is str and _is_number(args[1])


def _type_text(tp: Any) -> str:
    """A YAML-level name of a type, with links to the sections of models."""
    if tp is type(None):
        return "null"
    if _is_number(tp):
        return "number"
    if _is_expression(tp):
        return "[expression](#expressions)"
    args = _union_args(tp)
    if args is not None:
        if _is_trigger_union(args):
            return "[trigger](#triggers)"
        parts = [_type_text(a) for a in args if a is not type(None)]
        return " or ".join(dict.fromkeys(parts))
    tp = _strip(tp)
    if _is_model(tp):
        return f"[{TITLES.get(tp.__name__, tp.__name__)}](#{_anchor(tp)})"
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " or ".join(f"`{a}`" for a in typing.get_args(tp))
    if origin is list:
        (item,) = typing.get_args(tp)
        return f"list of {_type_text(item)}"
    if origin is dict:
        _, value = typing.get_args(tp)
        return f"mapping of string to {_type_text(value)}"
    return {str: "string", int: "integer", float: "number", bool: "boolean"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _is_trigger_union(args: list[Any]) -> bool:
    return bool(args) and all(
        _is_model(_strip(a)) and _strip(a) in C.TRIGGER_SPECS.values() for a in args
    )


def _field_type(f: FieldInfo) -> str:
    return _type_text(f.annotation)


def _default_text(f: FieldInfo) -> str:
    if f.is_required():
        return "**required**"
    if f.default is not PydanticUndefined:
        d = f.default
    elif f.default_factory is not None:
        d = f.default_factory()  # type: ignore[call-arg]
    else:
        return ""
    if isinstance(d, BaseModel):
        return "all defaults"
    if d is None:
        return "-"
    if isinstance(d, bool):
        return f"`{str(d).lower()}`"
    if isinstance(d, (dict, list)) and not d:
        return "`{}`" if isinstance(d, dict) else "`[]`"
    if isinstance(d, int) and abs(d) >= 10_000:
        return f"`{d:_}`".replace("_", " ")
    return f"`{d}`"


def _description(model: type[BaseModel], name: str, f: FieldInfo) -> str:
    return f.description or DESCRIPTIONS.get(f"{model.__name__}.{name}", "")


def missing_descriptions() -> list[str]:
    """``Model.field`` of every key without a description (a test keeps this empty)."""
    return [
        f"{m.__name__}.{name}"
        for m in models()
        for name, f in m.model_fields.items()
        if not _description(m, name, f)
    ]


_CODE_SPAN = re.compile(r"(`+)(?:.+?)\1")


def _cell(text: str) -> str:
    """One table cell: on one line, ``|`` escaped outside code spans (inside one,
    Python-Markdown does not split on it and would show the backslash)."""
    text = " ".join(text.split())
    out, pos = [], 0
    for m in _CODE_SPAN.finditer(text):
        out += [text[pos : m.start()].replace("|", "\\|"), m.group(0)]
        pos = m.end()
    return "".join([*out, text[pos:].replace("|", "\\|")])


def _table(model: type[BaseModel]) -> list[str]:
    rows = ["| key | type | default | description |", "|---|---|---|---|"]
    fields = model.model_fields
    # the discriminator first: ``type`` selects the table
    order = sorted(fields, key=lambda k: k != "type")
    for name in order:
        f = fields[name]
        key = f.alias or name
        rows.append(
            f"| `{key}` | {_cell(_field_type(f))} | {_cell(_default_text(f))} "
            f"| {_cell(_description(model, name, f))} |"
        )
    return rows


def _model_doc(model: type[BaseModel]) -> str:
    doc = model.__doc__ or ""
    if doc.startswith("Usage docs:") or model.__doc__ == BaseModel.__doc__:
        return ""
    return " ".join(doc.split())


def render_markdown(*, heading_level: int = 2) -> str:
    """The reference of every key of an experiment file, as Markdown.

    Parameters
    ----------
    heading_level : int
        Level of the section headings (``2`` gives ``##``).

    Returns
    -------
    str
        One section per model: a table of key, type, default and description. The
        trigger types share a *triggers* section. Headings carry explicit anchors
        (``{#model}``), so the Markdown needs the ``attr_list`` extension.
    """
    h = "#" * heading_level
    trig = set(C.TRIGGER_SPECS.values())
    out: list[str] = [
        f"{h} Expressions {{#expressions}}",
        "",
        'An *expression* is a string such as `"1 - x1**2 - x2**2"`, or a plain number, '
        "over the declared state names: numbers, the names, `pi`, `e`, `+ - * / **`, "
        "unary `+ -`, parentheses and calls of "
        + ", ".join(f"`{name}`" for name in ALLOWED_FUNCTIONS)
        + ". It is parsed into a whitelisted tree (never evaluated as Python) and "
        "differentiated exactly with sympy: a file cannot run code.",
        "",
    ]
    in_triggers = False
    for m in models():
        if m in trig and not in_triggers:
            in_triggers = True
            types_ = ", ".join(f"[`{t}`](#{_anchor(spec)})" for t, spec in C.TRIGGER_SPECS.items())
            out += [
                f"{h} triggers {{#triggers}}",
                "",
                "`triggers:` is a list; each item is a mapping whose `type` selects one of "
                f"{types_}. Every type also takes `label` and `max_interval`.",
                "",
            ]
        level = h + "#" if m in trig else h
        title = TITLES.get(m.__name__, m.__name__)
        out += [f"{level} {title} {{#{_anchor(m)}}}", ""]
        doc = _model_doc(m)
        if doc and m not in trig:
            out += [doc, ""]
        out += [*_table(m), ""]
    return "\n".join(out)


def _fill_trigger_base() -> None:
    for spec in C.TRIGGER_SPECS.values():
        DESCRIPTIONS.setdefault(f"{spec.__name__}.label", _LABEL)
        DESCRIPTIONS.setdefault(f"{spec.__name__}.max_interval", _MAX_INTERVAL)


_fill_trigger_base()


if __name__ == "__main__":  # pragma: no cover - a convenience
    print(render_markdown())

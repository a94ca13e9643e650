"""The experiment file: validated models of every key.

``load_config(path)`` reads YAML with a safe loader (no tags, no alias bombs),
validates it against the models below and returns an :class:`ExperimentConfig`;
every problem becomes a :class:`~safefilter.errors.ConfigError` whose string is
one line, ``<key path>: <what is wrong, what was given>``. Unknown keys are
errors that suggest the nearest valid key.
"""

from __future__ import annotations

import difflib
import math
import os
import posixpath
import re
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from ..errors import ConfigError
from ..yamlio import load_config_mapping

__all__ = [
    "ExperimentConfig",
    "load_config",
    "parse_config",
    "format_validation_error",
    "TRIGGER_SPECS",
    "check_step_budget",
    "resolves_inside",
    "DEFAULT_MAX_STEPS",
    "MAX_SWEEP_COMBINATIONS",
    "MAX_SWEEP_CASES",
]

#: Largest magnitude accepted for any number of the file (huge values are typos).
MAX_MAGNITUDE = 1e15
#: Default step budget of a run: ``t_final / max_step`` may not exceed it (nor ``max_steps``).
DEFAULT_MAX_STEPS = 2_000_000
#: Largest accepted ``simulation.max_steps``.
MAX_STEPS_LIMIT = 1_000_000_000
#: Largest number of values combinations of a sweep (each is validated and built up front).
MAX_SWEEP_COMBINATIONS = 10_000
#: Largest number of cases of a sweep (values combinations times initial states).
MAX_SWEEP_CASES = 1_000_000


def _finite_number(v: int | float) -> int | float:
    """Reject NaN, infinities and magnitudes above :data:`MAX_MAGNITUDE` (ints stay ints)."""
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"must be a finite number, got {v!r}")
    if abs(v) > MAX_MAGNITUDE:
        raise ValueError(f"must be at most {MAX_MAGNITUDE:g} in magnitude, got {_short(v)}")
    return v


def _bound_number(v: int | float) -> int | float:
    """An input bound: finite, or an infinity meaning "no bound on this input"; never NaN."""
    if isinstance(v, float) and math.isnan(v):
        raise ValueError(f"must be a number or .inf/-.inf (no bound), got {v!r}")
    if isinstance(v, float) and math.isinf(v):
        return v
    return _finite_number(v)


Number = Annotated[StrictInt | StrictFloat, AfterValidator(_finite_number)]
Bound = Annotated[StrictInt | StrictFloat, AfterValidator(_bound_number)]
Expr = Union[StrictStr, Number]  # noqa: UP007 (a runtime alias)


def _finite(v: float, what: str = "value") -> float:
    if not math.isfinite(v):
        raise ValueError(f"must be a finite number, got {v!r}")
    return v


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, validate_default=False)


class ClassKSpec(_Model):
    """``{type: linear|cubic|power, gain: a, power: p, gain_negative: a_-}``.

    ``gain_negative`` (optional) is the gain on ``r < 0`` (an asymmetric class-K
    function, so that ``beta >= alpha`` can hold with ``beta != alpha``).
    """

    type: Literal["linear", "cubic", "power"] = "linear"
    gain: Number = 1.0
    power: Number | None = None
    gain_negative: Number | None = None

    @field_validator("gain", "gain_negative")
    @classmethod
    def _gain(cls, v, info):
        if v is None:
            return v
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{info.field_name} must be a positive number, got {v!r}")
        return float(v)

    @model_validator(mode="after")
    def _power(self):
        if self.type == "power":
            if self.power is None:
                raise ValueError("type 'power' needs a 'power' >= 1")
            if not (math.isfinite(self.power) and self.power >= 1):
                raise ValueError(f"power must be >= 1, got {self.power!r}")
        elif self.power is not None:
            raise ValueError(f"'power' is only used with type 'power', not with type {self.type!r}")
        return self

    def as_dict(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


class SystemSpec(_Model):
    """``system:`` either ``type: expression`` with ``states, inputs, f, g`` or a built-in name."""

    type: StrictStr = "expression"
    name: StrictStr | None = None
    states: list[StrictStr] | None = None
    inputs: list[StrictStr] | None = None
    f: list[Expr] | None = None
    g: list[list[Expr]] | None = None
    u_min: list[Bound] | Bound | None = None
    u_max: list[Bound] | Bound | None = None
    params: dict[StrictStr, Number | StrictStr | StrictBool | list[Number] | None] = Field(
        default_factory=dict
    )

    @field_validator("type")
    @classmethod
    def _type(cls, v):
        if v == "expression":
            return v
        from ..scenario import BUILTIN_SYSTEMS, _load

        _load()
        if v not in BUILTIN_SYSTEMS:
            names = sorted(BUILTIN_SYSTEMS)
            near = difflib.get_close_matches(v, ["expression", *names], n=1, cutoff=0.6)
            hint = f"did you mean {near[0]!r}? " if near else ""
            raise ValueError(
                f"unknown system type {_short(v)}; {hint}choose 'expression' or a built-in: "
                f"{', '.join(names)}"
            )
        return v

    @model_validator(mode="after")
    def _expression_keys(self):
        if self.type == "expression":
            for key in ("states", "inputs", "f", "g"):
                if getattr(self, key) is None:
                    raise ValueError(f"type 'expression' needs the key '{key}'")
            if self.params:
                raise ValueError("'params' is for built-in systems; an expression system has none")
        else:
            for key in ("states", "inputs", "f", "g"):
                if getattr(self, key) is not None:
                    raise ValueError(
                        f"'{key}' is only for type 'expression'; a built-in system "
                        f"({self.type!r}) takes 'params'"
                    )
        return self


class BarrierSpec(_Model):
    """``barrier: {h: "expr"}`` or ``{h: ["expr1", "expr2"]}`` (one QP row each).

    ``relative_degree: r`` (default 1) with ``alpha_chain`` (``r - 1`` class-K
    functions) builds the high-order barrier (HOCBF) of every ``h``; the filter's
    ``alpha`` acts on the last function of the chain.
    """

    h: Expr | list[Expr]
    names: list[StrictStr] | None = None
    relative_degree: StrictInt = 1
    alpha_chain: list[ClassKSpec] | None = None

    @model_validator(mode="after")
    def _names(self):
        hs = self.h if isinstance(self.h, list) else [self.h]
        if not hs:
            raise ValueError("h needs at least one expression")
        if self.names is not None and len(self.names) != len(hs):
            raise ValueError(f"names has {len(self.names)} entries but h has {len(hs)}")
        r = self.relative_degree
        if not 1 <= r <= 10:
            raise ValueError(f"relative_degree must be an integer from 1 to 10, got {r!r}")
        chain = self.alpha_chain or []
        if len(chain) != r - 1:
            raise ValueError(
                f"relative_degree: {r} takes {r - 1} class-K functions in alpha_chain "
                f"(the filter's alpha is the last one), got {len(chain)}"
            )
        return self

    @property
    def expressions(self) -> list:
        return self.h if isinstance(self.h, list) else [self.h]


class FilterSpec(_Model):
    """The CBF-QP: ``Lfh + Lgh u >= -alpha(h) + margin``."""

    alpha: ClassKSpec = Field(default_factory=ClassKSpec)
    margin: Number = 0.0
    solver: StrictStr = "auto"
    weight: Number | list[Number] | list[list[Number]] | None = None
    on_infeasible: Literal["raise", "relax", "hold"] = "raise"
    relax_penalty: Number = 1e4
    solver_options: dict[StrictStr, Number | StrictStr | StrictBool] = Field(default_factory=dict)
    fallback: list[StrictStr] | None = None

    @field_validator("fallback")
    @classmethod
    def _fallback(cls, v):
        if v is None:
            return v
        if not v:
            raise ValueError(
                "fallback needs at least one QP backend name, e.g. [daqp, osqp, cvxpy]"
            )
        if len(v) > 8:
            raise ValueError(f"fallback takes at most 8 backends, got {len(v)}")
        for name in v:
            if name.strip().lower() == "fallback":
                raise ValueError("a fallback chain cannot contain 'fallback'")
        if len(set(v)) != len(v):
            raise ValueError(f"fallback names a backend twice: {v}")
        return v

    @model_validator(mode="after")
    def _fallback_solver(self):
        if self.fallback is not None and self.solver not in ("auto", "fallback"):
            raise ValueError(
                "'fallback' (a chain of backends) needs solver 'fallback', "
                f"got solver {self.solver!r}"
            )
        if self.fallback is not None and "chain" in self.solver_options:
            raise ValueError("give the chain once: 'fallback' or solver_options.chain, not both")
        return self

    @field_validator("margin")
    @classmethod
    def _margin(cls, v):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"margin must be a non-negative number, got {v!r}")
        return float(v)

    @field_validator("relax_penalty")
    @classmethod
    def _penalty(cls, v):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"relax_penalty must be a positive number, got {v!r}")
        if v > 1e12:
            raise ValueError(f"relax_penalty must be at most 1e12 (ill-conditioned QP), got {v!r}")
        return float(v)


class ControllerSpec(_Model):
    """``controller: {nominal: [...], filter: {...}}``."""

    nominal: list[Expr] | Expr | None = None
    filter: FilterSpec | None = None


class BoxSpec(_Model):
    low: list[Number]
    high: list[Number]

    @model_validator(mode="after")
    def _order(self):
        if len(self.low) != len(self.high):
            raise ValueError(f"low has {len(self.low)} entries but high has {len(self.high)}")
        for i, (lo, hi) in enumerate(zip(self.low, self.high, strict=True)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"need finite low[{i}] < high[{i}], got {lo!r} and {hi!r}")
        return self


class EstimateSpec(_Model):
    """How ``estimate`` constants are sampled: states in a region, errors up to a size."""

    region: Literal["safe_set", "superset"] = "safe_set"
    b: Number | None = None
    box: BoxSpec | None = None
    error_max: Number = 0.1
    samples: StrictInt = 20000
    seed: StrictInt = 0
    safety_factor: Number = 1.2

    @model_validator(mode="after")
    def _check(self):
        if not (math.isfinite(self.error_max) and self.error_max > 0):
            raise ValueError(f"error_max must be positive, got {self.error_max!r}")
        if not (1 <= self.samples <= 10_000_000):
            raise ValueError(f"samples must be in [1, 1e7], got {self.samples!r}")
        if not (math.isfinite(self.safety_factor) and self.safety_factor >= 1):
            raise ValueError(f"safety_factor must be >= 1, got {self.safety_factor!r}")
        if self.region == "superset" and (self.b is None or not self.b > 0):
            raise ValueError("region 'superset' needs a positive 'b'")
        return self


class ISSfSpec(_Model):
    """Constants of the closed loop's ISSf-BF inequality."""

    alpha: ClassKSpec | None = None
    iota: ClassKSpec | Literal["estimate"] | None = None
    d: Number | Literal["estimate", "margin"] | None = None
    F: Number | Literal["estimate"] | None = None
    estimate: EstimateSpec | None = None

    @field_validator("d")
    @classmethod
    def _d(cls, v):
        if isinstance(v, (int, float)) and not (math.isfinite(v) and v >= 0):
            raise ValueError(f"d must be a non-negative number, got {v!r}")
        return v

    @field_validator("F")
    @classmethod
    def _F(cls, v):
        if isinstance(v, (int, float)) and not (math.isfinite(v) and v > 0):
            raise ValueError(f"F must be a positive number, got {v!r}")
        return v


def _sigma_rule(v: float, closed: bool, kind: str) -> float:
    ok = math.isfinite(v) and v > 0 and (v <= 1 if closed else v < 1)
    if not ok:
        raise ValueError(
            f"sigma must be in {'(0, 1]' if closed else '(0, 1)'} for {kind}, got {v!r}"
        )
    return float(v)


def _positive_rule(v: float, name: str) -> float:
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive number, got {v!r}")
    return float(v)


#: Characters allowed in a trigger label (labels end up in file names, tables and HTML).
_LABEL_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9 _.,:+=()\[\]-]{0,63}")


class _TriggerBase(_Model):
    label: StrictStr | None = None
    max_interval: Number | None = None

    @field_validator("label")
    @classmethod
    def _label(cls, v):
        if v is not None and not _LABEL_RE.fullmatch(v):
            raise ValueError(
                "a label is 1-64 letters, digits, spaces or _ . , : + = ( ) [ ] -, starting "
                f"with a letter or digit, got {_short(v)}"
            )
        return v

    @field_validator("max_interval")
    @classmethod
    def _mi(cls, v):
        return None if v is None else _positive_rule(v, "max_interval")


class _SampledMixin(_Model):
    sample_period: Number | None = Field(
        None,
        description=(
            "Sampled-data version: the trigger is checked only at `t_i + k T_s` and fires at "
            "the first sample where a term is at most the decrease it can suffer within one "
            "sample (bounded locally by interval evaluation for expression systems, else by "
            "the constants); safe between samples where every event admits `T_s` "
            "(`sampled_data.admissible` in the results). Positive, seconds."
        ),
    )

    @field_validator("sample_period")
    @classmethod
    def _sp(cls, v):
        return None if v is None else _positive_rule(v, "sample_period")


class PeriodicSpec(_TriggerBase):
    type: Literal["periodic"]
    period: Number | Literal["miet"]

    @field_validator("period")
    @classmethod
    def _p(cls, v):
        return v if v == "miet" else _positive_rule(v, "period")


class NaiveSpec(_SampledMixin, _TriggerBase):
    type: Literal["naive"]
    sigma: Number

    @field_validator("sigma")
    @classmethod
    def _s(cls, v):
        return _sigma_rule(v, False, "the naive trigger")


class StrongSpec(_SampledMixin, _TriggerBase):
    type: Literal["strong"]
    sigma: Number
    beta: ClassKSpec | None = None

    @field_validator("sigma")
    @classmethod
    def _s(cls, v):
        return _sigma_rule(v, True, "the strong trigger")


class SupersetSpec(_SampledMixin, _TriggerBase):
    type: Literal["superset"]
    sigma: Number
    b: Number
    beta: ClassKSpec | None = None

    @field_validator("sigma")
    @classmethod
    def _s(cls, v):
        return _sigma_rule(v, True, "the superset trigger")

    @field_validator("b")
    @classmethod
    def _b(cls, v):
        return _positive_rule(v, "b")


class DirectSpec(_SampledMixin, _TriggerBase):
    type: Literal["direct"]
    sigma: Number
    beta: ClassKSpec | None = None
    lipschitz: Number | Literal["estimate"] | None = None
    greedy: Number | None = Field(
        None,
        description=(
            "Greedy co-designed input: the QP objective gets `-w c.u` (`c` the unit "
            "direction of `Lgh` of the row tightest at the nominal input), so the input "
            "enlarges the trigger's margin at the event; still the same QP. Positive."
        ),
    )

    @field_validator("sigma")
    @classmethod
    def _s(cls, v):
        return _sigma_rule(v, True, "the direct trigger")

    @field_validator("greedy")
    @classmethod
    def _g(cls, v):
        return None if v is None else _positive_rule(v, "greedy")

    @field_validator("lipschitz")
    @classmethod
    def _l(cls, v):
        return v if v in (None, "estimate") else _positive_rule(v, "lipschitz")


class SelfSpec(DirectSpec):
    type: Literal["self"]  # type: ignore[assignment]

    @field_validator("sigma")
    @classmethod
    def _s(cls, v):
        return _sigma_rule(v, True, "the self-triggered rule")


class RegionSpec(_TriggerBase):
    """``{type: region, radius: r, shape: ball | box}``: tightened QP on a region (safefilter.region)."""

    type: Literal["region"] = Field(
        description=(
            "`region` (Xiao, Belta and Cassandras): at each event the QP is tightened so "
            "that the CBF condition holds on the region of radius `r` around `x_i` (the "
            "ball `|x - x_i| <= r`, or the box `|x - x_i|_inf <= r`); fires when the state "
            "leaves it (safe by construction, MIET `r / F`)."
        )
    )
    radius: Number = Field(
        description="The radius `r` of the ball, or half-width of the box (state units); positive."
    )
    shape: Literal["ball", "box"] = Field(
        "ball",
        description=(
            "`ball`: the region `|x - x_i|_2 <= r`, one trigger term, rows tightened by "
            "`iota(r)`. `box`: `|x - x_i|_inf <= r`, one term per state coordinate "
            "(`r - |x_k - x_i,k|`), rows tightened by `iota(r sqrt(n))` (the box's corners "
            "are `r sqrt(n)` from `x_i`); same MIET bound `r / F`."
        ),
    )

    @field_validator("radius")
    @classmethod
    def _r(cls, v):
        return _positive_rule(v, "radius")


class DriftSpec(_TriggerBase):
    """``{type: drift, epsilon, relative, floor, check_period}``: |u_i - k(x)| >= threshold."""

    type: Literal["drift"] = Field(
        description=(
            "`drift` (performance-aware, no safety guarantee): fires when the held input is "
            "farther than a threshold from what the filter gives now, `|u_i - k(x)|`; "
            "combine it with a safe trigger in `any_of`."
        )
    )
    epsilon: Number = Field(
        description="The threshold (input units), or a fraction of `|u_i|` if `relative`."
    )
    relative: StrictBool = Field(
        False, description="Threshold `max(epsilon |u_i|, floor)` instead of `epsilon`."
    )
    floor: Number = Field(0.0, description="Smallest relative threshold (input units), `>= 0`.")
    check_period: Number | None = Field(
        None,
        description=(
            "Check at `t_i + k check_period` (one filter evaluation each; MIET "
            "`check_period`); without it the term is monitored continuously, one filter "
            "evaluation per monitor sample."
        ),
    )

    @field_validator("epsilon")
    @classmethod
    def _e(cls, v):
        return _positive_rule(v, "epsilon")

    @field_validator("floor")
    @classmethod
    def _f(cls, v):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"floor must be a number >= 0, got {v!r}")
        return float(v)

    @field_validator("check_period")
    @classmethod
    def _c(cls, v):
        return None if v is None else _positive_rule(v, "check_period")


class AnyOfSpec(_TriggerBase):
    type: Literal["any_of"]
    members: list[TriggerSpec]

    @field_validator("members")
    @classmethod
    def _m(cls, v):
        if not v:
            raise ValueError("any_of needs at least one member")
        return v


TriggerSpec = Annotated[
    PeriodicSpec
    | NaiveSpec
    | StrongSpec
    | SupersetSpec
    | DirectSpec
    | SelfSpec
    | RegionSpec
    | DriftSpec
    | AnyOfSpec,
    Field(discriminator="type"),
]
AnyOfSpec.model_rebuild()

TRIGGER_SPECS: dict[str, type[_TriggerBase]] = {
    "periodic": PeriodicSpec,
    "naive": NaiveSpec,
    "strong": StrongSpec,
    "superset": SupersetSpec,
    "direct": DirectSpec,
    "self": SelfSpec,
    "region": RegionSpec,
    "drift": DriftSpec,
    "any_of": AnyOfSpec,
}


class SimulationSpec(_Model):
    """``simulation:`` initial state, horizon, budgets and integrator tolerances."""

    x0: list[Number] | None = None
    t_final: Number | None = None
    max_events: StrictInt = 100_000
    rtol: Number = 1e-10
    atol: Number = 1e-12
    max_steps: StrictInt | None = None
    max_step: Number | None = None
    max_points: StrictInt = 400_000
    compiled: StrictBool = False

    @field_validator("max_steps")
    @classmethod
    def _msteps(cls, v):
        if v is not None and not (100 <= v <= MAX_STEPS_LIMIT):
            raise ValueError(f"max_steps must be in [100, {MAX_STEPS_LIMIT:.0e}], got {v!r}")
        return v

    @field_validator("t_final")
    @classmethod
    def _t(cls, v):
        if v is None:
            return v
        if not (math.isfinite(v) and 0 < v <= 1e9):
            raise ValueError(f"t_final must be a positive number of at most 1e+09 s, got {v!r}")
        return float(v)

    @field_validator("max_events")
    @classmethod
    def _me(cls, v):
        if not (1 <= v <= 100_000_000):
            raise ValueError(f"max_events must be in [1, 1e8], got {v!r}")
        return v

    @field_validator("max_points")
    @classmethod
    def _mp(cls, v):
        if not (100 <= v <= 100_000_000):
            raise ValueError(f"max_points must be in [100, 1e8], got {v!r}")
        return v

    @field_validator("rtol", "atol")
    @classmethod
    def _tol(cls, v):
        if not (math.isfinite(v) and 1e-15 <= v <= 1e-2):
            raise ValueError(f"tolerance must be in [1e-15, 1e-2], got {v!r}")
        return float(v)

    @field_validator("x0")
    @classmethod
    def _x0(cls, v):
        if v is not None:
            for i, xi in enumerate(v):
                if not math.isfinite(xi):
                    raise ValueError(f"x0[{i}] must be finite, got {xi!r}")
        return v

    @field_validator("max_step")
    @classmethod
    def _ms(cls, v, info: ValidationInfo):
        if v is None:
            return None
        v = _positive_rule(v, "max_step")
        t_final = info.data.get("t_final")
        if t_final is not None and "max_steps" in info.data:
            check_step_budget(t_final, v, info.data.get("max_steps"))
        return v


def check_step_budget(t_final: float, max_step: float, max_steps: int | None) -> None:
    """Refuse a ``max_step`` so small that the run needs more steps than its budget.

    Parameters
    ----------
    t_final, max_step : float
        Horizon and largest integrator step [s].
    max_steps : int or None
        The step budget (``simulation.max_steps``; :data:`DEFAULT_MAX_STEPS` when None).

    Raises
    ------
    ValueError
        When ``t_final / max_step`` exceeds the budget (``max_step: 1e-300`` would
        validate and then never finish).
    """
    budget = DEFAULT_MAX_STEPS if max_steps is None else max_steps
    needed = t_final / max_step
    if not needed <= budget:
        raise ValueError(
            f"max_step = {max_step!r} needs at least t_final / max_step = {needed:.3g} "
            f"integrator steps, more than the step budget {budget} "
            f"({'max_steps' if max_steps is not None else 'the default; raise max_steps'}); "
            f"use max_step >= {t_final / budget:.3g}"
        )


class TunedSpec(_Model):
    """Bisection bracket ``[low, high]`` on the period and its relative tolerance."""

    low: Number = 1e-3
    high: Number = 2.0
    rtol: Number = 0.02
    max_iter: StrictInt = 40

    @model_validator(mode="after")
    def _check(self):
        if not (math.isfinite(self.low) and math.isfinite(self.high) and 0 < self.low < self.high):
            raise ValueError(f"need 0 < low < high, got low = {self.low!r}, high = {self.high!r}")
        if not (0 < self.rtol < 1):
            raise ValueError(f"rtol must be in (0, 1), got {self.rtol!r}")
        if not (1 <= self.max_iter <= 200):
            raise ValueError(f"max_iter must be in [1, 200], got {self.max_iter!r}")
        return self


class PeriodicCompareSpec(_Model):
    guaranteed: StrictBool = True
    tuned: TunedSpec | StrictBool | None = None


#: At most this many extra runs in a ``compare.pareto`` block (every value of every family,
#: plus the periodic grid).
MAX_PARETO_RUNS = 200
#: Parameter names of ``compare.pareto`` families that are spelt differently in a trigger.
PARETO_ALIASES = {"r": "radius"}


class ParetoPeriodicSpec(_Model):
    """``compare.pareto.periodic``: the periodic curve, as ``period`` values or a ``count``.

    ``count`` periods are spaced geometrically on ``[low, high]``; by default ``low`` is
    the largest MIET bound of the file's triggers and ``high`` twice the tuned period
    (else the tuned bracket). The guaranteed periods and the tuned period of the
    comparison are always on the curve as well.
    """

    period: list[Number] | None = Field(
        None, description="The periods of the periodic curve [s]; or give `count`."
    )
    count: StrictInt | None = Field(
        None,
        description=(
            "Number of periods, spaced geometrically on `[low, high]` (1 to 50); or give "
            "`period`. The guaranteed and tuned periods of the comparison are added."
        ),
    )
    low: Number | None = Field(
        None,
        description="Shortest period of `count` [s]; default: the largest MIET bound of the file.",
    )
    high: Number | None = Field(
        None,
        description="Longest period of `count` [s]; default: twice the tuned period.",
    )

    @model_validator(mode="after")
    def _check(self):
        if (self.period is None) == (self.count is None):
            raise ValueError("give exactly one of 'period' (a list) or 'count'")
        if self.period is not None:
            if not self.period:
                raise ValueError("period needs at least one value")
            for i, v in enumerate(self.period):
                if not (math.isfinite(v) and v > 0):
                    raise ValueError(f"period[{i}] must be a positive number of seconds, got {v!r}")
        if self.count is not None and not 1 <= self.count <= 50:
            raise ValueError(f"count must be in [1, 50], got {self.count!r}")
        for name in ("low", "high"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"need low < high, got low = {self.low!r}, high = {self.high!r}")
        return self


class ParetoSpec(_Model):
    """``compare.pareto``: sweep one parameter per trigger family; the Pareto picture.

    Every key other than ``periodic`` and ``hold_tolerance`` names a trigger of the file
    (its label, else the first trigger of that type) and maps **one** of its numeric
    parameters (``sigma``, ``b``, ``r``/``radius``, ``epsilon``, ``max_interval``,
    ``sample_period``, ...) to a list of values; each value is a run of that trigger with
    the parameter replaced. ``hold_tolerance`` (a factor >= 1, default 2) is the tolerance
    of the "best guaranteed trigger" (see :func:`safefilter.experiment.pareto.best_guaranteed`).
    At most :data:`MAX_PARETO_RUNS` runs in all.
    """

    model_config = ConfigDict(extra="allow")

    periodic: ParetoPeriodicSpec | None = Field(
        None,
        description=(
            "The periodic curve: `{period: [...]}` or `{count: N}`. Every other key of "
            "`pareto` names a trigger (label, else type) and maps one of its parameters to a "
            "list of values, e.g. `strong: {sigma: [0.1, 0.5, 0.9]}`; at most 200 runs in all."
        ),
    )
    hold_tolerance: Number = Field(
        2.0,
        description=(
            "Best guaranteed trigger: fewest solves among guaranteed points whose hold error "
            "is at most this factor times the periodic curve's (>= 1)."
        ),
    )

    @field_validator("hold_tolerance")
    @classmethod
    def _tol(cls, v):
        if not (math.isfinite(v) and v >= 1):
            raise ValueError(f"hold_tolerance must be a factor >= 1, got {v!r}")
        return v

    @model_validator(mode="after")
    def _families(self):
        fams = self.model_extra or {}
        total = 0
        for fam, body in fams.items():
            if not isinstance(fam, str) or not _LABEL_RE.fullmatch(fam):
                raise ValueError(f"{_short(fam)}: not a trigger label or type")
            if not isinstance(body, dict) or len(body) != 1:
                raise ValueError(
                    f"{fam}: give one parameter and its values, e.g. {fam}: {{sigma: [0.1, 0.5]}}"
                )
            ((param, values),) = body.items()
            if not isinstance(param, str) or not re.fullmatch(r"[a-z_]{1,32}", param):
                raise ValueError(f"{fam}: {_short(param)} is not a parameter name")
            if not isinstance(values, list) or not values:
                raise ValueError(f"{fam}.{param}: give a non-empty list of values")
            for i, v in enumerate(values):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ValueError(
                        f"{fam}.{param}[{i}]: must be a finite number, got {_short(v)}"
                    )
            total += len(values)
        if self.periodic is not None:
            total += len(self.periodic.period) if self.periodic.period else self.periodic.count
        if total > MAX_PARETO_RUNS:
            raise ValueError(f"the pareto block asks for {total} runs; at most {MAX_PARETO_RUNS}")
        if not fams and self.periodic is None:
            raise ValueError("a pareto block needs at least one trigger family or 'periodic'")
        return self

    def families(self) -> dict[str, tuple[str, list[float]]]:
        """``{family: (parameter, values)}`` in file order (aliases such as ``r`` kept)."""
        out = {}
        for fam, body in (self.model_extra or {}).items():
            ((param, values),) = body.items()
            out[fam] = (param, [float(v) for v in values])
        return out


class CompareSpec(_Model):
    """``compare:`` periodic resampling at the MIET bound and at the tuned period; ``pareto``."""

    periodic: PeriodicCompareSpec = Field(default_factory=PeriodicCompareSpec)
    hold_error: StrictBool = True
    pareto: ParetoSpec | None = Field(
        None,
        description=(
            "The Pareto picture: sweep one parameter per trigger family and periodic "
            "resampling; solves against hold error and h_min, guaranteed points marked, the "
            "dominance table and the best guaranteed trigger in the report."
        ),
    )


class UniformSpec(_Model):
    low: list[Number]
    high: list[Number]


class SweepX0Spec(_Model):
    uniform: UniformSpec | None = None
    grid: list[list[Number]] | None = None
    n: StrictInt | None = None
    seed: StrictInt = 0
    points: list[list[Number]] | None = None

    @model_validator(mode="after")
    def _one(self):
        given = [k for k in ("uniform", "grid", "points") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of 'uniform', 'grid' or 'points'")
        if self.uniform is not None and (self.n is None or not 1 <= self.n <= 1_000_000):
            raise ValueError(f"'uniform' needs n in [1, 1e6], got {self.n!r}")
        if self.uniform is not None:
            BoxSpec(low=self.uniform.low, high=self.uniform.high)
        if self.grid is not None:
            total = 1
            for axis in self.grid:
                if not axis:
                    raise ValueError("every grid axis needs at least one value")
                total *= len(axis)
            if total > 1_000_000:
                raise ValueError(f"the grid has {total} points; at most 1e6")
        return self


class SweepSpec(_Model):
    """``sweep:`` cases over initial states and dotted keys of the file."""

    x0: SweepX0Spec | None = None
    values: dict[StrictStr, list[Number]] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _nonempty(self):
        if self.x0 is None and not self.values:
            raise ValueError("a sweep needs 'x0' or 'values'")
        for key, vals in self.values.items():
            if not vals:
                raise ValueError(f"values.{key} needs at least one value")
        # sizes by arithmetic, before anything is expanded (a few lines of YAML can
        # describe millions of combinations)
        combos = math.prod(len(v) for v in self.values.values())
        if combos > MAX_SWEEP_COMBINATIONS:
            sizes = " x ".join(str(len(v)) for v in self.values.values())
            raise ValueError(
                f"values make {sizes} = {combos} combinations; at most "
                f"{MAX_SWEEP_COMBINATIONS} (each is validated and built before the sweep runs)"
            )
        n_x0 = 1
        if self.x0 is not None:
            if self.x0.uniform is not None:
                n_x0 = self.x0.n or 1
            elif self.x0.grid is not None:
                n_x0 = math.prod(len(a) for a in self.x0.grid)
            elif self.x0.points is not None:
                n_x0 = len(self.x0.points)
        if combos * n_x0 > MAX_SWEEP_CASES:
            raise ValueError(
                f"the sweep has {combos} combinations x {n_x0} initial states = "
                f"{combos * n_x0} cases; at most {MAX_SWEEP_CASES}"
            )
        return self


class ExperimentConfig(_Model):
    """A whole experiment file."""

    name: StrictStr
    description: StrictStr | None = None
    system: SystemSpec
    barrier: BarrierSpec | None = None
    controller: ControllerSpec | None = None
    issf: ISSfSpec | None = None
    triggers: list[TriggerSpec]
    simulation: SimulationSpec = Field(default_factory=SimulationSpec)
    compare: CompareSpec | None = None
    sweep: SweepSpec | None = None
    output: StrictStr | None = None

    @field_validator("name")
    @classmethod
    def _name(cls, v):
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,99}", v):
            raise ValueError(
                "name must be 1-100 letters, digits, '_', '-' or '.', starting with a letter "
                f"or digit, got {_short(v)}"
            )
        return v

    @field_validator("triggers")
    @classmethod
    def _labels(cls, v):
        if not v:
            raise ValueError("at least one trigger is needed")
        seen: set[str] = set()
        for i, t in enumerate(v):
            label = t.label or t.type
            if label in seen:
                raise ValueError(
                    f"duplicate trigger label {label!r} (triggers[{i}]); "
                    "give each trigger a distinct label"
                )
            seen.add(label)
        return v

    @field_validator("output")
    @classmethod
    def _output(cls, v):
        return check_output_path(v)


def check_output_path(v: str | None) -> str | None:
    """The policy of the file's ``output:`` key: a relative path inside the working directory.

    An experiment file may come from someone else, so it may not choose where on the
    disk results are written: ``output`` must be a relative path that stays below the
    current directory once normalised (no absolute path, no ``~``, no ``..`` that
    climbs out, no NUL or control characters). The command line's ``--out`` is the
    user's own choice and is not restricted.
    """
    if v is None:
        return v
    if not v.strip():
        raise ValueError("output must be a non-empty relative path, got an empty string")
    if any(ord(c) < 32 or ord(c) == 127 for c in v):
        raise ValueError(f"output must not contain control characters, got {_short(v)}")
    if len(v) > 255:
        raise ValueError(f"output must be at most 255 characters, got {len(v)}")
    text = v.replace("\\", "/")
    if text.startswith(("/", "~")) or re.match(r"^[A-Za-z]:", text):
        raise ValueError(
            "output must be a relative path inside the working directory (use --out for "
            f"another place), got {_short(v)}"
        )
    norm = posixpath.normpath(text)
    if norm == ".." or norm.startswith("../"):
        raise ValueError(
            "output must stay inside the working directory ('..' climbs out; use --out for "
            f"another place), got {_short(v)}"
        )
    if norm == ".":
        raise ValueError("output must name a folder below the working directory, got '.'")
    if not resolves_inside(Path.cwd(), Path(norm)):
        raise ValueError(
            "output must stay inside the working directory once symbolic links are "
            f"followed (use --out for another place), got {_short(v)}"
        )
    return v


def resolves_inside(root: Path, path: Path) -> bool:
    """Whether ``path`` (relative to ``root``) stays below ``root`` with every symlink followed.

    Parameters
    ----------
    root : Path
        The folder that must contain the path.
    path : Path
        A relative path (or an absolute one, compared as it is).

    Returns
    -------
    bool
        ``True`` when ``realpath(root / path)`` is ``realpath(root)`` or below it. Parts
        that do not exist yet are taken lexically, as :func:`os.path.realpath` does.
    """
    base = os.path.realpath(root)
    target = os.path.realpath(os.path.join(base, os.fspath(path)))
    try:
        return os.path.commonpath([base, target]) == base
    except ValueError:  # different drives
        return False


def trigger_label(spec: Any) -> str:
    """The label of a trigger spec (its type when no label is given)."""
    return spec.label or spec.type


# ------------------------------------------------------------------ error formatting


def _unwrap(tp: Any) -> list[Any]:
    """The concrete types inside Optional/Union/Annotated/list."""
    origin = typing.get_origin(tp)
    if origin is Annotated:
        return _unwrap(typing.get_args(tp)[0])
    if origin in (Union, types.UnionType):
        out = []
        for a in typing.get_args(tp):
            out.extend(_unwrap(a))
        return out
    return [tp]


def _model_of(tp: Any) -> type[BaseModel] | None:
    for t in _unwrap(tp):
        if isinstance(t, type) and issubclass(t, BaseModel):
            return t
    return None


def _walk(loc: tuple) -> tuple[str, type[BaseModel] | None]:
    """Turn a pydantic loc into ``triggers[1].sigma`` and the model owning its last key."""
    path = ""
    current: Any = ExperimentConfig
    owner: type[BaseModel] | None = ExperimentConfig
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
            # descend into list item type
            nxt = None
            for t in _unwrap(current):
                if typing.get_origin(t) is list:
                    nxt = typing.get_args(t)[0]
            current = nxt if nxt is not None else current
            owner = _model_of(current)
            continue
        if isinstance(part, str) and part in TRIGGER_SPECS and owner is None:
            current = TRIGGER_SPECS[part]
            owner = current
            continue
        model = _model_of(current)
        if model is not None and part in model.model_fields:
            path += ("." if path else "") + part
            current = model.model_fields[part].annotation
            owner = model
            continue
        if model is not None and part in TRIGGER_SPECS:
            # discriminated-union tag
            current = TRIGGER_SPECS[part]
            owner = current
            continue
        dicts = [t for t in _unwrap(current) if typing.get_origin(t) is dict]
        if dicts:
            # a key of a free mapping (params, solver_options, sweep values); then its value
            path += ("." if path else "") + _key_text(part)
            current = typing.get_args(dicts[0])[1]
            owner = None
            continue
        # a union-branch label (e.g. 'float', "literal['estimate']"): not a key
        if model is None and owner is not None and part in owner.model_fields:
            path += ("." if path else "") + part
        continue
    return path, owner


def _key_text(part: Any) -> str:
    """A key as it appears in a key path: plain keys as they are, odd ones quoted."""
    text = str(part)
    if re.fullmatch(r"[A-Za-z0-9_\-]{1,40}", text):
        return text
    return _short(text)


def _container(loc: tuple) -> type[BaseModel] | None:
    """The model whose keys are valid at ``loc`` (the mapping an unknown key was found in)."""
    current: Any = ExperimentConfig
    for part in loc:
        if isinstance(part, int):
            nxt = None
            for t in _unwrap(current):
                if typing.get_origin(t) is list:
                    nxt = typing.get_args(t)[0]
            current = nxt if nxt is not None else current
            continue
        if part in TRIGGER_SPECS and any(
            isinstance(t, type) and issubclass(t, _TriggerBase) for t in _unwrap(current)
        ):
            current = TRIGGER_SPECS[part]
            continue
        model = _model_of(current)
        if model is not None and part in model.model_fields:
            current = model.model_fields[part].annotation
    return _model_of(current)


def _short(value: Any) -> str:
    try:
        text = repr(value)
    except ValueError:  # an int too long to print
        return f"<an integer of about {int(value.bit_length() * 0.30103)} digits>"
    return text if len(text) <= 60 else text[:57] + "..."


def format_validation_error(exc: ValidationError) -> ConfigError:
    """The first problem of a pydantic error as a one-line ConfigError with a key path."""
    errors = exc.errors(include_url=False)
    first = errors[0]
    if first["type"] == "missing":
        # a misspelt key is both missing and unknown: the unknown one says more
        parent = tuple(first["loc"][:-1])
        for e in errors:
            if e["type"] == "extra_forbidden" and tuple(e["loc"][:-1]) == parent:
                first = e
                break
    path, owner = _walk(tuple(first["loc"]))
    kind = first["type"]
    if kind == "extra_forbidden":
        key = str(first["loc"][-1])
        parent_path, _ = _walk(tuple(first["loc"][:-1]))
        parent = _container(tuple(first["loc"][:-1]))
        valid = sorted(parent.model_fields) if parent is not None else []
        near = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
        hint = (
            f"; did you mean {near[0]!r}?"
            if near
            else (f"; valid keys: {', '.join(valid)}" if valid else "")
        )
        if parent is not None and issubclass(parent, _TriggerBase) and not near:
            kind = typing.get_args(parent.model_fields["type"].annotation)
            owners = [t for t, m in TRIGGER_SPECS.items() if key in m.model_fields]
            if kind and owners:
                hint = (
                    f"; a {kind[0]!r} trigger has no {key!r} (it is a key of "
                    f"{', '.join(owners)} triggers); valid keys: {', '.join(valid)}"
                )
        return _clip(
            ConfigError(
                f"unknown key {_short(key)}{hint}",
                key=(parent_path + "." + _key_text(key)).lstrip("."),
            )
        )
    if kind == "missing":
        return ConfigError("required key is missing", key=path or "<file>")
    if kind == "union_tag_invalid":
        tag = first.get("ctx", {}).get("tag")
        near = difflib.get_close_matches(str(tag), list(TRIGGER_SPECS), n=1, cutoff=0.6)
        hint = f"did you mean {near[0]!r}? " if near else ""
        return _clip(
            ConfigError(
                f"unknown trigger type {_short(tag)}; {hint}"
                f"choose one of {', '.join(TRIGGER_SPECS)}",
                key=path + ".type",
            )
        )
    if kind == "union_tag_not_found":
        return ConfigError(
            f"a trigger needs a 'type', one of {', '.join(TRIGGER_SPECS)}", key=path + ".type"
        )
    same = [e for e in errors if _walk(tuple(e["loc"]))[0] == path]
    value = first.get("input")
    for e in same:  # a rule of a branch that matched the type says more than "expected ..."
        if e["type"] in ("value_error", "assertion_error"):
            msg = e["msg"].removeprefix("Value error, ").removeprefix("Assertion failed, ")
            return _clip(ConfigError(msg, key=path or "<file>"))
    expected = list(dict.fromkeys(x for x in (_expected(e) for e in same) if x))
    if "an integer" in expected and "a number" in expected:
        expected.remove("an integer")
    if expected:
        return _clip(
            ConfigError(
                f"expected {' or '.join(expected)}, got {_short(value)}"
                + _given_hint(value, expected),
                key=path or "<file>",
            )
        )
    return _clip(ConfigError(f"{first['msg']}, got {_short(value)}", key=path or "<file>"))


#: Longest message of a ConfigError made from a validation error (one readable line).
MAX_MESSAGE = 300


def _clip(err: ConfigError) -> ConfigError:
    """Keep the message on one line and at most :data:`MAX_MESSAGE` characters."""
    msg = " ".join(err.reason.split())
    if len(msg) > MAX_MESSAGE:
        msg = msg[: MAX_MESSAGE - 3] + "..."
    return ConfigError(msg, key=err.key)


def _given_hint(value: Any, expected: list[str]) -> str:
    """Why a given value has the wrong type, for the common YAML slips."""
    wants_number = any(x in ("a number", "an integer") for x in expected)
    if isinstance(value, bool) and wants_number:
        return " (a boolean, not a number)"
    if isinstance(value, str) and wants_number:
        try:
            float(value)
        except ValueError:
            return " (a string)"
        return " (a string: write the number without quotes)"
    if value is None:
        return " (an empty value)"
    if isinstance(value, float) and "an integer" in expected:
        return " (not a whole number)"
    return ""


def _expected(err: dict) -> str:
    kind = err["type"]
    table = {
        "int_type": "an integer",
        "float_type": "a number",
        "int_from_float": "an integer",
        "string_type": "a string",
        "bool_type": "true or false",
        "list_type": "a list",
        "dict_type": "a mapping",
        "model_type": "a mapping",
        "model_attributes_type": "a mapping",
        "none_required": "nothing (null)",
        "finite_number": "a finite number",
    }
    if kind == "literal_error":
        return "one of " + err.get("ctx", {}).get("expected", "")
    return table.get(kind, "")


def parse_config(data: Any, *, source: str = "<config>") -> ExperimentConfig:
    """Validate a mapping (already read from YAML) into an :class:`ExperimentConfig`."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"the experiment file must be a mapping of keys, got {type(data).__name__}"
        )
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as exc:
        raise format_validation_error(exc) from None


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate an experiment file (YAML, safe loader)."""
    import yaml

    try:
        data = load_config_mapping(path)
    except yaml.YAMLError as exc:  # e.g. a NUL byte, refused by the reader before parsing
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(
            f"could not read YAML: {' '.join(str(problem).split())}", key=str(path)
        ) from None
    except (RecursionError, UnicodeDecodeError) as exc:
        raise ConfigError(f"could not read YAML: {type(exc).__name__}", key=str(path)) from None
    return parse_config(data, source=str(path))

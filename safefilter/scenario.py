"""A scenario: system, barriers, safe controller and ISSf constants, ready to simulate.

Built-in systems register a factory ``name -> Scenario`` in :data:`BUILTIN_SYSTEMS`
(see :mod:`safefilter.builtins`); an experiment file that names a built-in may leave
out ``barrier``, ``controller``, ``issf`` and ``simulation.x0`` and gets the
scenario's defaults.
"""

from __future__ import annotations

from typing import Any

from . import builtins as _builtins  # noqa: F401  (registers the built-in systems)
from .errors import ConfigError
from .registry import _DESCRIPTIONS, BUILTIN_SYSTEMS, Scenario, paper_defaults, register_system

__all__ = [
    "Scenario",
    "BUILTIN_SYSTEMS",
    "register_system",
    "builtin_scenario",
    "describe_systems",
    "describe_system",
    "paper_defaults",
]


def describe_systems() -> dict[str, str]:
    """``{name: one-line description}`` of the built-in systems."""
    _load()
    return dict(sorted(_DESCRIPTIONS.items()))


def _load() -> None:
    """Kept for callers of the old API: the built-ins are registered at import now."""


def builtin_scenario(name: str, params: dict[str, Any] | None = None, /, **kwargs: Any) -> Scenario:
    """Build the built-in scenario ``name`` with parameters overridden.

    Parameters
    ----------
    name : str
        A built-in system (``safefilter list``), e.g. ``"double_integrator"``.
    params : dict, optional
        Parameters as a mapping (the form of an experiment file's ``system.params``).
    **kwargs
        Parameters as keywords: ``builtin_scenario("double_integrator", k=0.5)``.

    Examples
    --------
    >>> sc = builtin_scenario("double_integrator", x_max=2.0, margin=0.05)
    >>> sc.params["x_max"], sc.barriers[0].chain[0]([0.5, 0.0])
    (2.0, 1.5)
    """
    if params is not None and not isinstance(params, dict):
        raise ConfigError(
            f"expected parameters as keywords or a dict, got {type(params).__name__}",
            key="system.params",
        )
    both = sorted(set(params or {}) & set(kwargs))
    if both:
        raise ConfigError(
            f"parameter {both[0]!r} given twice (dict and keyword)", key="system.params"
        )
    params = {**(params or {}), **kwargs}
    _load()
    if name not in BUILTIN_SYSTEMS:
        raise ConfigError(
            f"unknown system type {name!r}; choose 'expression' or a built-in: "
            f"{', '.join(sorted(BUILTIN_SYSTEMS))}",
            key="system.type",
        )
    try:
        return BUILTIN_SYSTEMS[name](**(params or {}))
    except TypeError as exc:
        raise ConfigError(f"bad parameters for {name!r}: {exc}", key="system.params") from None


def _class_k_text(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_class_k_text(x) for x in v) + "]"
    d = v.to_dict() if hasattr(v, "to_dict") else {"value": v}
    kind = d.pop("type", "?")
    return (
        f"{kind}("
        + ", ".join(
            f"{k}={val:g}" if isinstance(val, float) else f"{k}={val}" for k, val in d.items()
        )
        + ")"
    )


def describe_system(name: str) -> str:
    """A readable description of the built-in ``name``: parameters, defaults and constants.

    Parameters
    ----------
    name : str
        A built-in system (``safefilter list``).

    Returns
    -------
    str
        Several lines: the one-line description, the factory's parameters with their
        defaults, the default scenario's states, inputs, input box, barriers, initial
        state, horizon and its ISSf constants (``alpha``, ``iota``, ``d``, ``F``) with
        their sources.

    Raises
    ------
    ConfigError
        For an unknown name (the message lists the built-ins).
    """
    import inspect

    if name not in BUILTIN_SYSTEMS:
        import difflib

        near = difflib.get_close_matches(name, sorted(BUILTIN_SYSTEMS), n=1, cutoff=0.6)
        hint = f"did you mean {near[0]!r}? " if near else ""
        raise ConfigError(
            f"unknown built-in system {name!r}; {hint}choose one of: "
            f"{', '.join(sorted(BUILTIN_SYSTEMS))}",
            key="system",
        )
    factory = BUILTIN_SYSTEMS[name]
    lines = [f"{name}: {_DESCRIPTIONS.get(name, '')}", "parameters (system.params) and defaults:"]
    for pname, par in inspect.signature(factory).parameters.items():
        if par.kind in (par.VAR_KEYWORD, par.VAR_POSITIONAL):
            continue
        default = "(required)" if par.default is par.empty else repr(par.default)
        lines.append(f"  {pname:<22} {default}")
    sc = factory()
    s = sc.system
    lines.append("default scenario:")
    lines.append(f"  states                 {', '.join(s.state_names)}")
    lines.append(f"  inputs                 {', '.join(s.input_names)}")
    if s.u_min is not None or s.u_max is not None:
        lo = "-inf" if s.u_min is None else ", ".join(f"{v:g}" for v in s.u_min)
        hi = "inf" if s.u_max is None else ", ".join(f"{v:g}" for v in s.u_max)
        lines.append(f"  input box              [{lo}] .. [{hi}]")
    for b in sc.barriers:
        lines.append(f"  barrier {b.name or 'h':<14} {b.expression or '(callable)'}")
    lines.append(f"  x0                     {', '.join(f'{v:g}' for v in sc.x0)}")
    lines.append(f"  t_final                {sc.t_final:g} s")
    if sc.filter:
        alpha = sc.filter.get("alpha")
        margin = sc.filter.get("margin")
        lines.append(
            f"  filter                 alpha = {_class_k_text(alpha) if alpha is not None else '-'}"
            f", margin d = {margin if margin is not None else '-'}"
        )
    else:
        lines.append("  filter                 none (the nominal controller is already safe)")
    c = sc.issf
    lines.append("constants (ISSf-BF inequality):")
    lines.append(f"  alpha                  {_class_k_text(c.alpha)}")
    lines.append(f"  iota                   {_class_k_text(c.iota)}")
    lines.append(f"  d                      {c.d:g}")
    lines.append(
        f"  F                      {c.F:g}" if c.F is not None else "  F                      -"
    )
    lip = sc.extra.get("direct_lipschitz")
    if lip is not None:
        lines.append(f"  direct lipschitz       {float(lip):g}")
    for key, src in (c.sources or {}).items():
        lines.append(f"  source of {key:<12} {' '.join(str(src).split())}")
    return "\n".join(lines)

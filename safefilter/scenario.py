"""A scenario: system, barriers, safe controller and ISSf constants, ready to simulate.

Built-in systems register a factory ``name -> Scenario`` in :data:`BUILTIN_SYSTEMS`
(see :mod:`safefilter.builtins`); an experiment file that names a built-in may leave
out ``barrier``, ``controller``, ``issf`` and ``simulation.x0`` and gets the
scenario's defaults.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .barriers import Barrier
from .class_k import ClassK, Linear
from .errors import ConfigError
from .issf import ISSfConstants
from .systems import ControlAffineSystem

__all__ = ["Scenario", "BUILTIN_SYSTEMS", "register_system", "builtin_scenario"]


@dataclass
class Scenario:
    """Defaults of a built-in system.

    Attributes
    ----------
    system : ControlAffineSystem
    barriers : list of Barrier
    nominal : callable
        ``k_nom(x) -> (m,)``.
    filter : dict or None
        Keyword arguments of :class:`~safefilter.filter.CBFQPFilter` (``alpha``,
        ``margin``, ...); ``None`` means the nominal controller is already safe
        (the paper's counterexample).
    issf : ISSfConstants
        Constants with their sources (``analytic`` where derived).
    x0 : ndarray, shape (n,)
    t_final : float
    notes : str
        Where the parameters and constants come from.
    """

    system: ControlAffineSystem
    barriers: list[Barrier]
    nominal: Callable[[np.ndarray], np.ndarray]
    filter: dict[str, Any] | None
    issf: ISSfConstants
    x0: np.ndarray
    t_final: float
    notes: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


BUILTIN_SYSTEMS: dict[str, Callable[..., Scenario]] = {}
_DESCRIPTIONS: dict[str, str] = {}


def register_system(name: str, description: str = "") -> Callable:
    """Decorator registering a scenario factory ``f(**params) -> Scenario`` under ``name``."""

    def deco(fn: Callable[..., Scenario]) -> Callable[..., Scenario]:
        BUILTIN_SYSTEMS[name] = fn
        _DESCRIPTIONS[name] = description or (fn.__doc__ or "").strip().splitlines()[0]
        return fn

    return deco


def describe_systems() -> dict[str, str]:
    """``{name: one-line description}`` of the built-in systems."""
    _load()
    return dict(sorted(_DESCRIPTIONS.items()))


def _load() -> None:
    from . import builtins  # noqa: F401  (registers the built-in systems)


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


def paper_defaults() -> tuple[ClassK, ClassK]:
    """``alpha(r) = r`` and ``iota(s) = 16 s`` of the paper's Fig. 1 legend (2 r^3 with r = 2)."""
    return Linear(1.0), Linear(16.0)

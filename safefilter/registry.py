"""The low layer of scenarios: the :class:`Scenario` record and the registry of built-ins.

:mod:`safefilter.builtins` registers its factories here; :mod:`safefilter.scenario`
imports both and builds scenarios by name. Nothing here imports either of them, so
the dependency runs one way: ``registry <- builtins <- scenario``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .barriers import Barrier
from .class_k import ClassK, Linear
from .issf import ISSfConstants
from .systems import ControlAffineSystem

__all__ = ["Scenario", "BUILTIN_SYSTEMS", "register_system", "paper_defaults"]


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


def paper_defaults() -> tuple[ClassK, ClassK]:
    """``alpha(r) = r`` and ``iota(s) = 16 s`` of the paper's Fig. 1 legend (2 r^3 with r = 2)."""
    return Linear(1.0), Linear(16.0)

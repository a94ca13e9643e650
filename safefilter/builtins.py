"""Built-in systems with their barriers, nominal controllers and constants.

Each factory takes keyword parameters (overridable from an experiment file's
``system.params``) and returns a :class:`~safefilter.scenario.Scenario`.
"""

from __future__ import annotations

import math

import numpy as np

from .barriers import Barrier
from .class_k import Linear
from .errors import ConfigError
from .issf import ISSfConstants
from .scenario import Scenario, register_system
from .systems import ControlAffineSystem

__all__ = ["paper_counterexample_scenario"]


def _positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ConfigError(f"must be a positive number, got {value!r}", key=f"system.params.{name}")
    return float(value)


@register_system("paper_counterexample", "the paper's counterexample (eq. cex): x' = [x2, -x1] + x u")
def paper_counterexample_scenario(r: float = 2.0, u_bound: float | None = None) -> Scenario:
    """The paper's counterexample with ``h = 1 - |x|^2`` and ``k(x) = h(x) / 2``.

    Constants (analytic, proof of Lemma 1 and Section IV): on ``|x| <= r``
    the closed loop satisfies ``h' >= -h - 2 r^3 |e|``, so ``alpha(s) = s``,
    ``iota(s) = 2 r^3 s`` (16 s for ``r = 2``); and
    ``|f + g k| = |x| sqrt(1 + k^2) <= r sqrt(1 + ((r^2 - 1)/2)^2)`` (3.61 for ``r = 2``).
    The strong margin is ``d = 0``: the superset trigger is needed for a MIET.
    """
    r = _positive("r", r)
    system = ControlAffineSystem(
        lambda x: np.array([x[1], -x[0]]),
        lambda x: np.array([[x[0]], [x[1]]]),
        2,
        1,
        u_min=None if u_bound is None else [-u_bound],
        u_max=None if u_bound is None else [u_bound],
        name="paper_counterexample",
        state_names=("x1", "x2"),
        input_names=("u",),
    )
    barrier = Barrier(
        lambda x: 1.0 - float(x @ x),
        lambda x: -2.0 * x,
        2,
        name="h",
        batch=lambda X: 1.0 - np.einsum("ij,ij->i", X, X),
        expression="1 - x1**2 - x2**2",
    )
    kmax = max(0.5, (r * r - 1.0) / 2.0)
    F = r * math.sqrt(1.0 + kmax * kmax)
    issf = ISSfConstants(
        alpha=Linear(1.0),
        iota=Linear(2.0 * r**3),
        d=0.0,
        F=F,
        sources={
            "alpha": "analytic (h' >= -h - 2 r^3 |e| on |x| <= r)",
            "iota": f"analytic: 2 r^3 with r = {r:g}",
            "d": "analytic: the counterexample has no strong margin",
            "F": f"analytic: r sqrt(1 + k_max^2) with r = {r:g}",
        },
    )
    return Scenario(
        system=system,
        barriers=[barrier],
        nominal=lambda x: np.array([(1.0 - float(x @ x)) / 2.0]),
        filter=None,
        issf=issf,
        x0=np.array([0.5, 0.0]),
        t_final=6.769,
        notes="Taylor, Ong, Cortes, Ames (2021), eq. (cex); k(x) = h(x)/2 is itself safe.",
        params={"r": r, "u_bound": u_bound},
    )

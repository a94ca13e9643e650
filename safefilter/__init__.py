"""safefilter: event-triggered safety filters with input-to-state safe barrier functions.

A CBF-QP turns a nominal controller into a safe controller ``k(x)``; its output is
held between events; a trigger law decides when to solve the QP again. The strong
ISSf trigger (Taylor, Ong, Cortes, Ames 2021, Theorem 1) keeps the system safe with
a guaranteed minimum interevent time ``tau = sigma d / (L_iota F)``.

Examples
--------
>>> import numpy as np
>>> import safefilter as sf
>>> system = sf.paper_counterexample()
>>> h = sf.Barrier(lambda x: 1 - x @ x, lambda x: -2 * x, 2)
>>> issf = sf.ISSfConstants(alpha=sf.Linear(1.0), iota=sf.Linear(16.0), d=0.0, F=3.61)
>>> run = sf.simulate(system, lambda x: np.array([(1 - x @ x) / 2]), sf.Superset(0.5, b=0.5),
...                   [0.5, 0.0], 6.769, barriers=h, issf=issf)
>>> run.status, run.solves, bool(run.interevent_times.min() >= run.miet_bound)
('completed', 385, True)
"""

__version__ = "0.1.0"

from .barriers import (
    Barrier,
    RelativeDegreeError,
    check_relative_degree,
    lie_derivatives,
    superset_constants,
)
from .class_k import Asymmetric, ClassK, Cubic, Linear, OddPower, make_class_k
from .constants import EstimateOptions, estimate_constants, estimate_issf
from .errors import (
    ConfigError,
    EstimatedConstantWarning,
    ExpressionError,
    InfeasibleError,
    SafeFilterError,
    SafeFilterWarning,
    ShapeError,
    SolverError,
    SolverFallbackWarning,
    UnknownSolverError,
    ZenoWarning,
)
from .filter import CBFQPFilter, FilterResult, NominalController
from .hocbf import high_order_barrier
from .issf import ISSfConstants, miet_bound
from .qp import QPProblem, QPSolution, available_solvers, get_solver, solve_qp
from .runtime import EventTriggeredController
from .scenario import Scenario, builtin_scenario, describe_systems
from .simulate import SimulationResult, hold_error, simulate
from .systems import ControlAffineSystem, DerivativeMismatchError, paper_counterexample
from .triggers import (
    AnyOf,
    Direct,
    Naive,
    Periodic,
    SelfTriggered,
    Strong,
    Superset,
    Trigger,
    TriggerContext,
    make_trigger,
)

__all__ = [
    "__version__",
    "AnyOf",
    "Asymmetric",
    "Barrier",
    "CBFQPFilter",
    "ClassK",
    "ConfigError",
    "ControlAffineSystem",
    "Cubic",
    "DerivativeMismatchError",
    "Direct",
    "EstimateOptions",
    "EstimatedConstantWarning",
    "EventTriggeredController",
    "ExpressionError",
    "FilterResult",
    "ISSfConstants",
    "InfeasibleError",
    "Linear",
    "Naive",
    "NominalController",
    "OddPower",
    "Periodic",
    "QPProblem",
    "QPSolution",
    "RelativeDegreeError",
    "SafeFilterError",
    "SafeFilterWarning",
    "Scenario",
    "SelfTriggered",
    "ShapeError",
    "SimulationResult",
    "SolverError",
    "SolverFallbackWarning",
    "Strong",
    "Superset",
    "Trigger",
    "TriggerContext",
    "UnknownSolverError",
    "ZenoWarning",
    "available_solvers",
    "builtin_scenario",
    "check_relative_degree",
    "describe_systems",
    "estimate_constants",
    "estimate_issf",
    "get_solver",
    "high_order_barrier",
    "hold_error",
    "lie_derivatives",
    "make_class_k",
    "make_trigger",
    "miet_bound",
    "paper_counterexample",
    "simulate",
    "solve_qp",
    "superset_constants",
]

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

# The public names and the module each lives in. Imports are lazy (PEP 562): `import
# safefilter` is instant and pulls in numpy, scipy, sympy or cvxpy only when a name that
# needs them is first used, so the command line starts fast and Ctrl-C is handled from its
# first line.
_EXPORTS: dict[str, str] = {
    "AnyOf": "triggers",
    "ArgumentError": "errors",
    "ArgumentShapeError": "errors",
    "ArgumentTypeError": "errors",
    "Asymmetric": "class_k",
    "available_solvers": "qp",
    "Barrier": "barriers",
    "builtin_scenario": "scenario",
    "CBFQPFilter": "filter",
    "check_relative_degree": "barriers",
    "ClassK": "class_k",
    "ConfigError": "errors",
    "ControlAffineSystem": "systems",
    "Cubic": "class_k",
    "DerivativeMismatchError": "systems",
    "describe_systems": "scenario",
    "Direct": "triggers",
    "Drift": "region",
    "estimate_constants": "constants",
    "estimate_issf": "constants",
    "EstimatedConstantWarning": "errors",
    "EstimateOptions": "constants",
    "EventTriggeredController": "runtime",
    "ExpressionError": "errors",
    "FilterResult": "filter",
    "get_solver": "qp",
    "high_order_barrier": "hocbf",
    "hold_error": "simulate",
    "InfeasibleError": "errors",
    "ISSfConstants": "issf",
    "largest_admissible_period": "sampled",
    "lie_derivatives": "barriers",
    "Linear": "class_k",
    "make_class_k": "class_k",
    "make_trigger": "triggers",
    "miet_bound": "issf",
    "Naive": "triggers",
    "NominalController": "filter",
    "NonFiniteError": "errors",
    "OddPower": "class_k",
    "paper_counterexample": "systems",
    "Periodic": "triggers",
    "QPProblem": "qp",
    "QPSolution": "qp",
    "Region": "region",
    "RelativeDegreeError": "barriers",
    "RunFolderBusyError": "errors",
    "SafeFilterError": "errors",
    "SafeFilterWarning": "errors",
    "SampledDataWarning": "errors",
    "CompiledFallbackWarning": "errors",
    "Scenario": "scenario",
    "SchedulerError": "errors",
    "SelfTriggered": "triggers",
    "ShapeError": "errors",
    "simulate": "simulate",
    "SimulationResult": "simulate",
    "solve_qp": "qp",
    "SolverError": "errors",
    "SolverFallbackWarning": "errors",
    "Strong": "triggers",
    "Superset": "triggers",
    "superset_constants": "barriers",
    "Trigger": "triggers",
    "TriggerContext": "triggers",
    "UnknownSolverError": "errors",
    "ZenoWarning": "errors",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'safefilter' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(__all__)

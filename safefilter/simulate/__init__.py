"""The event-triggered hybrid simulator, split as ``scipy.integrate._ivp`` is.

- :mod:`.stepper`: Dormand-Prince 5(4) steps with dense output, two kernels (generated
  float code for expression systems, numpy for any callables);
- :mod:`.monitor`: watching every barrier and trigger term on a step's interpolant:
  the earliest crossing, each barrier's continuous minimum;
- :mod:`.audit`: the hypotheses of a trigger's guarantee, checked along the run;
- :mod:`.driver`: the one event loop (:func:`simulate`);
- :mod:`.result`: :class:`SimulationResult` and its verdicts.
"""

import sys as _sys
import types as _types

from .driver import FAST_MAX_STATES, simulate, watched_barriers
from .result import SAFE_TOL, STATUSES, SimulationResult, hold_error

__all__ = [
    "simulate",
    "SimulationResult",
    "STATUSES",
    "SAFE_TOL",
    "hold_error",
    "watched_barriers",
    "FAST_MAX_STATES",
]


class _SimulateModule(_types.ModuleType):
    """This package, callable as :func:`simulate`.

    ``safefilter.simulate`` names both this package and the function (the public API
    re-exports the function lazily). Importing a submodule binds the package as the
    attribute ``safefilter.simulate``, so the package itself forwards calls: then
    ``sf.simulate(...)`` works whatever was imported first.
    """

    def __call__(self, *args, **kwargs):
        return simulate(*args, **kwargs)


_sys.modules[__name__].__class__ = _SimulateModule

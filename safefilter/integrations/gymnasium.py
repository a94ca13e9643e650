"""An event-triggered safety filter around a gymnasium environment.

:class:`SafetyFilterWrapper` sits between an agent and an environment. The agent's
action is the *nominal* input of a CBF-QP; an
:class:`~safefilter.runtime.EventTriggeredController` decides at every environment
step whether to re-solve the QP (the trigger fired, or nothing is held yet) or to keep
applying the held safe input. The wrapper sees observations (it is a
``gymnasium.Wrapper``, not an ``ActionWrapper``): a user function maps the latest
observation to the model state ``x`` of the :class:`~safefilter.systems.ControlAffineSystem`.

Semantics, stated plainly:

- The clock is the environment's: ``t = k dt`` at the ``k``-th step of an episode
  (``dt`` from ``env.unwrapped.dt`` unless given).
- The agent's action is consulted at events only; between events the held safe input is
  applied (that is what "event-triggered" means; cap the hold with ``max_interval``).
- The controller is reset at every ``reset()``; ``info["safefilter"]`` reports the
  episode's ``solves`` against its ``steps``, whether this step was an ``event``, the
  agent's ``action`` and the ``applied`` one, and the barrier values.
- The trigger's guarantees are continuous-time: they assume the trigger is watched
  continuously (or at least faster than its MIET bound). An environment that steps at
  ``dt`` notices an event only at the next step, so when ``dt`` exceeds the MIET bound
  (``wrapper.miet_bound``) the guarantee does not cover the loop; ``wrapper.covers_step``
  says which case holds. Sampled-data triggers are the remedy (not implemented here).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

try:
    import gymnasium as gym
except ImportError as exc:  # pragma: no cover - exercised without the extra only
    raise ImportError(
        "safefilter.integrations.gymnasium needs gymnasium: pip install 'safefilter[gym]'"
    ) from exc

from ..barriers import Barrier, check_relative_degree
from ..errors import ConfigError
from ..filter import CBFQPFilter
from ..issf import ISSfConstants
from ..runtime import EventTriggeredController
from ..systems import ControlAffineSystem
from ..triggers import Trigger

__all__ = ["SafetyFilterWrapper"]


class SafetyFilterWrapper(gym.Wrapper):
    """Filter an agent's actions through an event-triggered CBF-QP.

    Parameters
    ----------
    env : gymnasium.Env
        The environment; its action space should be a ``Box`` of shape ``(m,)``.
    system : ControlAffineSystem
        The model ``x' = f(x) + g(x) u`` of the environment, ``n`` states, ``m`` inputs.
    barriers : Barrier or sequence of Barrier
        Barriers of the model (high-order barriers included).
    trigger : Trigger
        The trigger law, e.g. ``Strong(0.5)``.
    state_fn : callable
        ``state_fn(obs) -> x``, shape ``(n,)``: the model state from an observation.
    issf : ISSfConstants, optional
        Constants of the trigger (needed by strong, superset, direct, self).
    filter_options : dict, optional
        Keyword arguments of :class:`~safefilter.filter.CBFQPFilter` (``alpha``,
        ``margin``, ``solver``, ``on_infeasible``, ...).
    action_to_input, input_to_action : callable, optional
        Maps between the agent's action and the model input ``(m,)`` (default: identity).
        The applied action is clipped to a ``Box`` action space.
    dt : float, optional
        The step of the environment's clock (default ``env.unwrapped.dt``).

    Attributes
    ----------
    controller : EventTriggeredController
    filter : CBFQPFilter
    dt : float
    """

    def __init__(
        self,
        env: gym.Env,
        system: ControlAffineSystem,
        barriers: Barrier | Sequence[Barrier],
        trigger: Trigger,
        state_fn: Callable[[Any], np.ndarray],
        *,
        issf: ISSfConstants | None = None,
        filter_options: dict[str, Any] | None = None,
        action_to_input: Callable[[Any], np.ndarray] | None = None,
        input_to_action: Callable[[np.ndarray], Any] | None = None,
        dt: float | None = None,
    ) -> None:
        super().__init__(env)
        if not isinstance(system, ControlAffineSystem):
            raise ConfigError(f"system must be a ControlAffineSystem, got {type(system).__name__}")
        if not callable(state_fn):
            raise ConfigError(
                f"state_fn must be a callable obs -> x, got {type(state_fn).__name__}"
            )
        if dt is None:
            dt = getattr(env.unwrapped, "dt", None)
            if dt is None:
                raise ConfigError("the environment has no attribute dt: pass dt=...", key="dt")
        if (
            isinstance(dt, bool)
            or not isinstance(dt, (int, float))
            or not (math.isfinite(dt) and dt > 0)
        ):
            raise ConfigError(f"dt must be a positive number, got {dt!r}", key="dt")
        self.dt = float(dt)
        self.system = system
        self.state_fn = state_fn
        self.action_to_input = action_to_input or (lambda a: np.asarray(a, dtype=float))
        self.input_to_action = input_to_action or (lambda u: np.asarray(u, dtype=np.float32))
        bars = [barriers] if isinstance(barriers, Barrier) else list(barriers)
        for bar in bars:  # a barrier the input cannot act on is a HOCBF in disguise
            check_relative_degree(bar, system)
        self.barriers = bars
        self._nominal_u = np.zeros(system.ninputs)
        self.filter = CBFQPFilter(system, bars, self._nominal, **(filter_options or {}))
        self.controller = EventTriggeredController(self.filter, trigger, issf=issf)
        self._obs: Any = None
        self._steps = 0

    def _nominal(self, x: np.ndarray) -> np.ndarray:
        return self._nominal_u

    @property
    def miet_bound(self) -> float | None:
        """The trigger's guaranteed minimum interevent time (continuous time), if any."""
        return self.controller.miet_bound

    @property
    def covers_step(self) -> bool:
        """Whether the trigger's guarantee covers a loop that acts every ``dt``.

        A continuous-time trigger: ``dt`` is at most its MIET bound. A sampled-data trigger
        (``sample_period``, see :mod:`safefilter.sampled`) checked at the env step: every
        event so far admitted the sample period (its decrease bound stayed below the
        trigger terms at the event state).
        """
        from ..sampled import SampledMonitor

        mon = self.controller.monitor
        if isinstance(mon, SampledMonitor):
            same = abs(mon.period - self.dt) <= 1e-9 * self.dt
            return same and mon.resets > 0 and mon.not_admissible == 0
        tau = self.miet_bound
        return tau is not None and self.dt <= tau

    @property
    def solves(self) -> int:
        """QP solves in the current episode."""
        return self.controller.solves

    def reset(self, **kwargs: Any):
        """Reset the environment and the controller (a new episode: no held input)."""
        obs, info = self.env.reset(**kwargs)
        self.controller.reset()
        self._obs = obs
        self._steps = 0
        info = dict(info)
        info["safefilter"] = {"solves": 0, "steps": 0, "h": self._barrier_values(obs)}
        return obs, info

    def _barrier_values(self, obs: Any) -> list[float]:
        x = np.asarray(self.state_fn(obs), dtype=float)
        return [float(b(x)) for b in self.barriers]

    def step(self, action: Any):
        """Filter ``action`` (re-solving on events only), step the environment, report in ``info``."""
        if self._obs is None:
            raise ConfigError("call reset() before step()")
        x = np.asarray(self.state_fn(self._obs), dtype=float).reshape(-1)
        u_nom = np.asarray(self.action_to_input(action), dtype=float).reshape(-1)
        if u_nom.shape != (self.system.ninputs,):
            raise ConfigError(
                f"action_to_input(action) has shape {u_nom.shape}, expected ({self.system.ninputs},)",
                key="action",
            )
        self._nominal_u = u_nom
        before = self.controller.solves
        t = self._steps * self.dt
        u = self.controller.step(t, x)
        applied = self.input_to_action(u)
        space = self.env.action_space
        if isinstance(space, gym.spaces.Box):
            applied = np.clip(applied, space.low, space.high).astype(space.dtype)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        self._obs = obs
        self._steps += 1
        info = dict(info)
        info["safefilter"] = {
            "solves": self.controller.solves,
            "steps": self._steps,
            "event": self.controller.solves > before,
            "t": t,
            "action": action,
            "applied": applied,
            "h": self._barrier_values(obs),
        }
        return obs, reward, terminated, truncated, info

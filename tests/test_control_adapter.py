"""python-control systems as control-affine systems: ``ControlAffineSystem.from_control``."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

import safefilter as sf
from safefilter.errors import ConfigError

RNG = np.random.default_rng(5)


def test_state_space_gives_f_Ax_g_B() -> None:
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    B = np.array([[0.0], [3.0]])
    sys = control.ss(A, B, np.eye(2), np.zeros((2, 1)), states=["p", "v"], inputs=["F"])
    s = sf.ControlAffineSystem.from_control(sys, u_min=[-1], u_max=[1])
    assert (s.nstates, s.ninputs, s.state_names, s.input_names) == (2, 1, ("p", "v"), ("F",))
    for x in RNG.normal(size=(5, 2)):
        np.testing.assert_allclose(s.f(x), A @ x)
        np.testing.assert_allclose(s.g(x), B)
        np.testing.assert_allclose(s.f_jacobian(x), A)
        u = RNG.normal(size=1)
        np.testing.assert_allclose(s.dynamics(x, u), sys.dynamics(0.0, x, u))
    assert s.u_max.tolist() == [1.0]


def test_discrete_time_and_other_objects_rejected() -> None:
    with pytest.raises(ConfigError, match="continuous-time"):
        sf.ControlAffineSystem.from_control(control.ss([[1.0]], [[1.0]], [[1.0]], [[0.0]], dt=0.1))
    with pytest.raises(ConfigError, match="expected a control.StateSpace"):
        sf.ControlAffineSystem.from_control(np.eye(2))


def _pendulum_rhs(t, x, u, params):
    g, l, b = params.get("g", 9.81), params.get("l", 1.0), params.get("b", 0.1)
    return np.array([x[1], g / l * np.sin(x[0]) - b * x[1] + (1 + 0.5 * np.cos(x[0])) * u[0]])


def test_nonlinear_system_recovers_f_and_g() -> None:
    nl = control.nlsys(
        _pendulum_rhs,
        None,
        states=["th", "w"],
        inputs=["tau"],
        outputs=2,
        params={"g": 9.81, "l": 1.0, "b": 0.1},
    )
    s = sf.ControlAffineSystem.from_control(nl)
    for x in RNG.normal(size=(5, 2)):
        np.testing.assert_allclose(s.f(x), [x[1], 9.81 * math.sin(x[0]) - 0.1 * x[1]], atol=1e-12)
        np.testing.assert_allclose(s.g(x), [[0.0], [1 + 0.5 * math.cos(x[0])]], atol=1e-12)


def test_non_affine_and_time_varying_rejected() -> None:
    quad = control.nlsys(
        lambda t, x, u, p: np.array([x[1], u[0] ** 2]), None, states=2, inputs=1, outputs=2
    )
    with pytest.raises(ConfigError, match="not control-affine at x = "):
        sf.ControlAffineSystem.from_control(quad)
    tv = control.nlsys(
        lambda t, x, u, p: np.array([x[1], math.sin(t) + u[0]]), None, states=2, inputs=1, outputs=2
    )
    with pytest.raises(ConfigError, match="time-varying"):
        sf.ControlAffineSystem.from_control(tv)


def test_hocbf_on_a_state_space_double_integrator_runs_safe() -> None:
    di = control.ss([[0, 1], [0, 0]], [[0], [1]], [[1, 0]], [[0]])
    system = sf.ControlAffineSystem.from_control(di, u_min=[-1], u_max=[1])
    # h = 1 - p from Python callables: relative degree 2 needs its Hessian and f_jacobian (= A)
    h = sf.Barrier(
        lambda x: 1.0 - x[0],
        lambda x: np.array([-1.0, 0.0]),
        2,
        hessian=lambda x: np.zeros((2, 2)),
        name="position",
    )
    with pytest.raises(sf.RelativeDegreeError, match="relative_degree: 2"):
        sf.check_relative_degree(h, system)
    psi = sf.high_order_barrier(h, system, 2, [0.5])
    for x in RNG.normal(size=(5, 2)):
        assert psi(x) == pytest.approx(-x[1] + 0.5 * (1 - x[0]))
    k = sf.CBFQPFilter(
        system,
        psi,
        nominal=lambda x: np.array([-(x[0] - 2) - 1.5 * x[1]]),
        alpha=sf.Linear(1.0),
        margin=0.1,
    )
    issf = sf.ISSfConstants(alpha=1.0, iota=0.5 + math.sqrt(1.25), d=0.1, F=math.sqrt(5.0))
    run = sf.simulate(system, k, sf.Strong(0.5), [0.0, 0.0], 10.0, barriers=psi, issf=issf)
    assert run.status == "completed" and run.h_min >= 0 and (1 - run.x[:, 0]).min() >= 0

"""The public API a Python user needs: expressions with exact derivatives, estimates by keyword."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import safefilter as sf
from safefilter.errors import ConfigError

RNG = np.random.default_rng(11)


def test_all_names_exist() -> None:
    for name in sf.__all__:
        assert hasattr(sf, name), name
    for name in (
        "high_order_barrier",
        "estimate_constants",
        "builtin_scenario",
        "Asymmetric",
        "EventTriggeredController",
        "make_class_k",
    ):
        assert name in sf.__all__


def test_barrier_from_expression_exact_gradient() -> None:
    b = sf.Barrier.from_expression("1 - x1**2 - x2**2", states=["x1", "x2"], name="disk")
    for x in RNG.normal(size=(10, 2)):
        assert b(x) == pytest.approx(1 - x @ x, abs=1e-14)
        np.testing.assert_array_equal(b.gradient(x), -2 * x)
    assert b.name == "disk" and b.chain == ()


def test_system_from_expressions_exact_jacobian() -> None:
    s = sf.ControlAffineSystem.from_expressions(
        f=["x2", "-sin(x1) - 0.1*x2"],
        g=[["0"], ["1 + x1**2"]],
        states=["x1", "x2"],
        inputs=["tau"],
        u_min=[-2],
        u_max=[2],
    )
    assert (s.nstates, s.ninputs, s.input_names) == (2, 1, ("tau",))
    for x in RNG.normal(size=(5, 2)):
        np.testing.assert_allclose(s.f_jacobian(x), [[0, 1], [-math.cos(x[0]), -0.1]], atol=1e-15)
        np.testing.assert_allclose(s.g(x), [[0], [1 + x[0] ** 2]], atol=1e-15)
    with pytest.raises(ConfigError, match="f needs 2 entries"):
        sf.ControlAffineSystem.from_expressions(["x2"], [["0"], ["1"]], ["x1", "x2"])


def test_make_class_k_from_a_number_and_builtin_keywords() -> None:
    assert sf.make_class_k(1.0) == sf.Linear(1.0)
    assert sf.make_class_k(2) == sf.Linear(2.0)
    sc = sf.builtin_scenario("double_integrator", x_max=2.0, margin=0.05)
    assert sc.params["x_max"] == 2.0 and sc.params["margin"] == 0.05
    assert sf.builtin_scenario("double_integrator", {"k": 0.25}).params["k"] == 0.25
    with pytest.raises(ConfigError, match="given twice"):
        sf.builtin_scenario("double_integrator", {"k": 0.25}, k=0.5)
    with pytest.raises(ConfigError, match="bogus"):
        sf.builtin_scenario("double_integrator", bogus=1.0)


def _di_hocbf():
    system = sf.ControlAffineSystem.from_expressions(
        ["v", "0"], [["0"], ["1"]], ["p", "v"], u_min=[-1], u_max=[1]
    )
    h = sf.Barrier.high_order("1 - p", system, relative_degree=2, alpha_chain=[0.5])
    k = sf.CBFQPFilter(
        system,
        h,
        nominal=lambda x: np.array([-(x[0] - 2) - 1.5 * x[1]]),
        alpha=sf.Linear(1.0),
        margin=0.1,
    )
    return system, h, k


def test_estimate_constants_with_plain_keywords_on_a_composite() -> None:
    system, h, k = _di_hocbf()
    with warnings.catch_warnings():
        warnings.simplefilter("error", sf.EstimatedConstantWarning)
        with pytest.raises(sf.EstimatedConstantWarning):
            sf.estimate_constants(system, h, k, box=([-1, -2], [1, 2]), d=0.1, samples=200)
    with pytest.warns(sf.EstimatedConstantWarning, match="not certified"):
        values, info = sf.estimate_constants(
            system, h, k, box=([-1, -2], [1, 2]), error_max=0.2, samples=3000, d=0.1
        )
    # analytic bounds over |v| <= 2 (builtins.double_integrator_scenario):
    # L_iota <= k + alpha sqrt(1 + k^2) = 1.618, F <= sqrt(2^2 + 1^2); estimates include x 1.2
    assert 0.3 < values["iota"] <= 1.2 * (0.5 + math.sqrt(1.25)) + 1e-9
    assert 0.5 < values["F"] <= 1.2 * math.sqrt(5.0) + 1e-9
    assert "estimated, not certified (3000 samples" in info["iota"]
    with pytest.warns(sf.EstimatedConstantWarning):
        issf = sf.estimate_issf(
            system, h, k, d=0.1, box={"low": [-1, -2], "high": [1, 2]}, samples=1000
        )
    assert issf.d == 0.1 and issf.sources["d"] == "given"
    assert issf.sources["F"].startswith("estimated, not certified")
    with pytest.raises(ConfigError, match="low < high"):
        sf.estimate_constants(system, h, k, box=([1, 2], [-1, -2]))
    with pytest.raises(ConfigError, match="needs a box"):
        sf.estimate_constants(system, h, k, samples=10)


def test_python_user_runs_a_hocbf_end_to_end() -> None:
    system, h, k = _di_hocbf()
    issf = sf.ISSfConstants(alpha=1.0, iota=0.5 + math.sqrt(1.25), d=0.1, F=math.sqrt(5.0))
    run = sf.simulate(system, k, sf.Strong(0.5), [0.0, 0.0], 10.0, barriers=h, issf=issf)
    assert run.status == "completed" and run.h_min >= 0
    assert (1 - run.x[:, 0]).min() >= 0
    assert run.interevent_times.min() >= run.miet_bound

"""High-order barriers (HOCBF) and the eager checks of user barriers, gradients and Jacobians."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import safefilter as sf
from safefilter import codegen
from safefilter.barriers import RelativeDegreeError, check_relative_degree
from safefilter.cli import main
from safefilter.errors import ConfigError, ShapeError
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import parse_config
from safefilter.hocbf import high_order_barrier
from safefilter.systems import DerivativeMismatchError

RNG = np.random.default_rng(3)


def pendulum() -> sf.ControlAffineSystem:
    """x1' = x2, x2' = -sin(x1) + u."""
    return sf.ControlAffineSystem.from_expressions(
        ["x2", "-sin(x1)"], [["0"], ["1"]], ["x1", "x2"], u_min=[-5], u_max=[5]
    )


def test_psi1_matches_hand_derivation() -> None:
    # h = 0.5 - x1^2: dh = (-2 x1, 0), Lgh = 0; psi_1 = -2 x1 x2 + a (0.5 - x1^2),
    # grad psi_1 = (-2 x2 - 2 a x1, -2 x1), Lg psi_1 = -2 x1.
    a = 1.7
    b = high_order_barrier("0.5 - x1**2", pendulum(), 2, [{"type": "linear", "gain": a}])
    assert b.relative_degree == 2 and len(b.chain) == 1
    for x in RNG.uniform(-2, 2, size=(20, 2)):
        x1, x2 = x
        assert b(x) == pytest.approx(-2 * x1 * x2 + a * (0.5 - x1**2), abs=1e-12)
        np.testing.assert_allclose(b.gradient(x), [-2 * x2 - 2 * a * x1, -2 * x1], atol=1e-12)
        assert b.chain[0](x) == pytest.approx(0.5 - x1**2, abs=1e-12)


def test_cubic_alpha_and_relative_degree_three() -> None:
    # triple integrator p' = v, v' = a, a' = u; h = 1 - p, alpha_1(r) = r^3, alpha_2(r) = 2 r
    sys3 = sf.ControlAffineSystem.from_expressions(
        ["v", "a", "0"], [["0"], ["0"], ["1"]], ["p", "v", "a"]
    )
    b = high_order_barrier("1 - p", sys3, 3, [{"type": "cubic", "gain": 1.0}, 2.0])
    # psi_1 = -v + (1 - p)^3; psi_2 = -a - 3 (1 - p)^2 v + 2 psi_1
    for x in RNG.uniform(-1, 1, size=(10, 3)):
        p, v, acc = x
        psi1 = -v + (1 - p) ** 3
        assert b.chain[1](x) == pytest.approx(psi1, abs=1e-12)
        assert b(x) == pytest.approx(-acc - 3 * (1 - p) ** 2 * v + 2 * psi1, abs=1e-12)
    assert len(b.chain) == 2 and b.chain[0](np.zeros(3)) == 1.0


def test_python_callables_path_matches_symbolic() -> None:
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    lin = sf.ControlAffineSystem(
        lambda x: A @ x, lambda x: np.array([[0.0], [1.0]]), 2, 1, f_jacobian=lambda x: A
    )
    h = sf.Barrier(
        lambda x: 1.0 - x[0] ** 2,
        lambda x: np.array([-2 * x[0], 0.0]),
        2,
        hessian=lambda x: np.array([[-2.0, 0.0], [0.0, 0.0]]),
    )
    num = sf.Barrier.high_order(h, lin, relative_degree=2, alpha_chain=[1.5])
    sym = high_order_barrier(
        "1 - x1**2",
        sf.ControlAffineSystem.from_expressions(
            ["x2", "-2*x1 - 0.3*x2"], [["0"], ["1"]], ["x1", "x2"]
        ),
        2,
        [1.5],
    )
    for x in RNG.normal(size=(10, 2)):
        assert num(x) == pytest.approx(sym(x), abs=1e-12)
        np.testing.assert_allclose(num.gradient(x), sym.gradient(x), atol=1e-12)
    assert num.chain == (h,)


def test_composite_is_an_expression_for_generated_code() -> None:
    b = high_order_barrier("0.5 - x1**2", pendulum(), 2, [1.0])
    assert codegen._barrier_expr(b, gradient=True) is b.h
    assert codegen._barrier_expr(b.chain[0], gradient=True) is b.chain[0].h


def test_builtins_use_the_hocbf_mechanism_unchanged() -> None:
    di = sf.scenario.builtin_scenario("double_integrator", {"k": 0.5, "x_max": 1.0})
    (bar,) = di.barriers
    assert len(bar.chain) == 1 and bar.chain[0].name == "h_position"
    for x in RNG.uniform(-2, 2, size=(10, 2)):
        assert bar(x) == pytest.approx(0.5 * (1.0 - x[0]) - x[1], abs=1e-14)
        assert bar.chain[0](x) == pytest.approx(1.0 - x[0], abs=1e-14)
    ip = sf.scenario.builtin_scenario("inverted_pendulum", {})
    th = math.pi / 6
    for x in RNG.uniform(-1, 1, size=(10, 2)):
        assert ip.barriers[0](x) == pytest.approx(th - x[0] - x[1], abs=1e-14)
        assert ip.barriers[1](x) == pytest.approx(th + x[0] + x[1], abs=1e-14)


def test_wrong_alpha_chain_length_and_declared_degree() -> None:
    with pytest.raises(ConfigError, match="takes 1 class-K functions"):
        high_order_barrier("1 - x1", pendulum(), 2, [])
    with pytest.raises(RelativeDegreeError, match="relative degree 1, not 2"):
        high_order_barrier("1 - x1 - x2", pendulum(), 2, [1.0])
    # a relative-degree-2 barrier declared as degree 1 is caught
    with pytest.raises(RelativeDegreeError, match="relative_degree: 2"):
        high_order_barrier("1 - x1", pendulum(), 1, [])
    with pytest.raises(RelativeDegreeError, match="relative degree >= 2"):
        sf.Barrier.from_expression("1 - x1", ["x1", "x2"], system=pendulum())


DI_YAML = {
    "name": "di-hocbf",
    "system": {
        "type": "expression",
        "states": ["p", "v"],
        "inputs": ["u"],
        "f": ["v", "0"],
        "g": [["0"], ["1"]],
        "u_min": [-1],
        "u_max": [1],
    },
    "barrier": {
        "h": "1 - p",
        "relative_degree": 2,
        "alpha_chain": [{"type": "linear", "gain": 0.5}],
    },
    "controller": {
        "nominal": ["-(p - 2) - 1.5*v"],
        "filter": {"alpha": {"type": "linear", "gain": 1.0}, "margin": 0.1},
    },
    # analytic (see builtins.double_integrator_scenario): L_iota = k + sqrt(1 + k^2),
    # F = sqrt(v_max^2 + u_max^2) on |v| <= 2; the direct trigger's L = sqrt(k^2 + (k + 1)^2)
    "issf": {"iota": {"type": "linear", "gain": 1.6181}, "d": 0.1, "F": 2.2361},
    "triggers": [
        {"label": "strong", "type": "strong", "sigma": 0.5},
        {"label": "superset", "type": "superset", "sigma": 0.5, "b": 0.2},
        {"label": "direct", "type": "direct", "sigma": 0.5, "lipschitz": 1.5812},
        {"label": "self", "type": "self", "sigma": 0.5, "lipschitz": 1.5812},
        {"label": "periodic-miet", "type": "periodic", "period": "miet"},
    ],
    "simulation": {"x0": [0.0, 0.0], "t_final": 10.0},
}


def test_yaml_double_integrator_hocbf_safe_under_every_guaranteed_trigger() -> None:
    built = build_experiment(parse_config(DI_YAML))
    (bar,) = built.barriers
    assert bar.chain[0].expression == "1 - p"
    for trig in built.triggers:
        run = sf.simulate(
            built.system,
            built.controller,
            trig,
            built.x0,
            built.t_final,
            barriers=bar,
            issf=built.issf,
        )
        assert run.status == "completed", (trig.label, run.message)
        assert run.path == "fast"  # the composite is an expression: generated kernels apply
        position = 1.0 - run.x[:, 0]
        if trig.kind == "superset":  # keeps psi_1 >= -b only; h itself is not guaranteed
            assert run.h_min >= -0.2
            continue
        assert run.h_min >= 0, trig.label
        assert position.min() >= 0, trig.label
        # the filter is active (the nominal PD would overshoot to p > 1) and the margin costs
        # d / (alpha k) = 0.1 / 0.5 = 0.2 of the position limit: p settles toward 1 - 0.2
        assert 0.2 - 1e-3 <= position.min() < 0.3, trig.label
        if run.miet_bound is not None:
            assert run.interevent_times.min() >= run.miet_bound * (1 - 1e-9)


def test_yaml_relative_degree_two_without_hocbf_is_a_config_error(tmp_path: Path, capsys) -> None:
    import yaml

    data = {**DI_YAML, "barrier": {"h": "1 - p"}}
    with pytest.raises(ConfigError, match="relative_degree: 2") as info:
        build_experiment(parse_config(data))
    assert info.value.key == "barrier.h"
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["validate", str(path)]) == 2
    assert "use relative_degree: 2 (HOCBF)" in capsys.readouterr().err


def test_yaml_alpha_chain_length_checked() -> None:
    data = {**DI_YAML, "barrier": {"h": "1 - p", "relative_degree": 3, "alpha_chain": [1.0]}}
    with pytest.raises(ConfigError, match="barrier"):
        build_experiment(parse_config(data))


# ---------------------------------------------------------------------------- derivative checks


def test_sign_flipped_gradient_rejected_naming_the_state() -> None:
    with pytest.raises(DerivativeMismatchError, match=r"grad of disk .* at x = \[") as info:
        sf.Barrier(lambda x: 1 - x @ x, lambda x: 2 * x, 2, name="disk")
    assert "finite differences give" in str(info.value)
    # the right gradient passes; so does a kink-free barrier at the origin
    sf.Barrier(lambda x: 1 - x @ x, lambda x: -2 * x, 2)


def test_wrong_jacobians_rejected() -> None:
    f = lambda x: np.array([x[1], -np.sin(x[0])])  # noqa: E731
    g = lambda x: np.array([[0.0], [1.0 + x[0] ** 2]])  # noqa: E731
    good_f = lambda x: np.array([[0.0, 1.0], [-np.cos(x[0]), 0.0]])  # noqa: E731
    good_g = lambda x: np.array([[[0.0, 0.0]], [[2 * x[0], 0.0]]])  # noqa: E731
    sf.ControlAffineSystem(f, g, 2, 1, f_jacobian=good_f, g_jacobian=good_g)
    with pytest.raises(DerivativeMismatchError, match="f_jacobian"):
        sf.ControlAffineSystem(f, g, 2, 1, f_jacobian=lambda x: good_f(x).T)
    with pytest.raises(DerivativeMismatchError, match="g_jacobian"):
        sf.ControlAffineSystem(f, g, 2, 1, g_jacobian=lambda x: -good_g(x))
    with pytest.raises(ShapeError, match="expected"):
        sf.ControlAffineSystem(f, g, 2, 1, f_jacobian=lambda x: np.zeros(2))
    with pytest.raises(DerivativeMismatchError, match="hessian"):
        sf.Barrier(
            lambda x: 1 - x[0] ** 2,
            lambda x: np.array([-2 * x[0], 0.0]),
            2,
            hessian=lambda x: np.diag([2.0, 0.0]),
        )


def test_relative_degree_check_accepts_a_barrier_vanishing_at_some_states() -> None:
    # Lgh = -2 |x|^2 for the paper's counterexample: 0 at the origin only
    h = sf.Barrier(lambda x: 1 - x @ x, lambda x: -2 * x, 2)
    check_relative_degree(h, sf.paper_counterexample())


def test_yaml_hocbf_warns_when_x0_violates_the_original_h() -> None:
    # psi_1(x0) = -v + 0.5 (1 - p) = 0.5 >= 0 at x0 = (1.2, -0.6), but h(x0) = 1 - p = -0.2 < 0
    data = {**DI_YAML, "simulation": {"x0": [1.2, -0.6], "t_final": 1.0}}
    with pytest.warns(sf.SafeFilterWarning, match=r"outside the safe set \(h\(x0\) = -0.2"):
        build_experiment(parse_config(data))


def test_python_filter_refuses_relative_degree_two_and_no_control_authority():
    """The eager check also guards CBFQPFilter built in Python (not only YAML files)."""
    import numpy as np

    import safefilter as sf
    from safefilter.barriers import RelativeDegreeError

    di = sf.ControlAffineSystem(
        lambda x: np.array([x[1], 0.0]), lambda x: np.array([[0.0], [1.0]]), 2, 1
    )
    wall = sf.Barrier(lambda x: 1 - x[0], lambda x: np.array([-1.0, 0.0]), 2, name="wall")
    with pytest.raises(RelativeDegreeError, match="relative_degree: 2"):
        sf.CBFQPFilter(di, wall, lambda x: np.array([1.0]), alpha=1.0)
    dead = sf.ControlAffineSystem(lambda x: np.zeros(1), lambda x: np.zeros((1, 1)), 1, 1)
    bar = sf.Barrier(lambda x: 4 - x[0], lambda x: np.array([-1.0]), 1)
    with pytest.raises(RelativeDegreeError, match="no control authority"):
        sf.CBFQPFilter(dead, bar, lambda x: np.array([1.0]))
    # the opt-out keeps the old behaviour for who needs it
    sf.CBFQPFilter(di, wall, lambda x: np.array([1.0]), alpha=1.0, check_degree=False)

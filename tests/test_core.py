"""Class-K functions, systems, barriers and the CBF-QP filter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safefilter.barriers import Barrier, superset_constants
from safefilter.class_k import Cubic, Linear, OddPower, Shifted, make_class_k
from safefilter.errors import ConfigError, InfeasibleError, ShapeError
from safefilter.filter import CBFQPFilter, NominalController
from safefilter.qp import available_solvers
from safefilter.systems import ControlAffineSystem, paper_counterexample

# ------------------------------------------------------------------ class K


def test_class_k_values_scalars_and_arrays():
    assert Linear(2.0)(0.5) == 1.0
    assert Cubic(2.0)(-0.5) == pytest.approx(-0.25)
    p = OddPower(1.5, 5)
    r = np.linspace(-2, 2, 9)
    np.testing.assert_allclose(p(r), 1.5 * r**5)
    assert p(r).shape == r.shape
    assert isinstance(Linear(1.0)(np.float64(0.3)), float)


@pytest.mark.parametrize("fn", [Linear(0.7), Cubic(1.3), OddPower(2.0, 5), OddPower(1.0, 1.5)])
def test_class_k_properties(fn):
    r = np.linspace(-3, 3, 601)
    v = fn(r)
    assert fn(0.0) == 0.0
    assert np.all(np.diff(v) > 0)  # strictly increasing
    np.testing.assert_allclose(fn(-r), -v)  # odd
    # Lipschitz constant on an interval bounds every secant slope there
    lo, hi = -1.0, 2.0
    L = fn.lipschitz(lo, hi)
    s = np.linspace(lo, hi, 400)
    slopes = np.abs(np.diff(fn(s)) / np.diff(s))
    assert slopes.max() <= L * (1 + 1e-9)
    assert slopes.max() >= 0.95 * L
    # inverse
    for y in (-2.0, 0.3, 5.0):
        assert fn(fn.inverse(y)) == pytest.approx(y, rel=1e-10)


@pytest.mark.parametrize("gain", [0.0, -1.0, float("nan"), float("inf"), True, "1"])
def test_class_k_rejects_bad_gain(gain):
    with pytest.raises(ConfigError, match="gain"):
        Linear(gain)


def test_make_class_k_and_errors():
    assert make_class_k({"type": "cubic", "gain": 2}) == Cubic(2.0)
    assert make_class_k(3.0) == Linear(3.0)
    with pytest.raises(ConfigError, match="unknown class-K type"):
        make_class_k({"type": "quartic", "gain": 1})
    with pytest.raises(ConfigError, match=r"beta\.gain"):
        make_class_k({"type": "linear", "gain": -1}, where="beta")


def test_shifted_alpha_of_theorem_2():
    alpha = Cubic(1.0)
    b = 0.4
    alpha_b, d_b = superset_constants(alpha, b)
    assert isinstance(alpha_b, Shifted)
    assert d_b == pytest.approx(b**3)
    r = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(alpha_b(r), alpha(r - b) - alpha(-b))
    assert alpha_b(0.0) == 0.0
    # -alpha(h) = -alpha_b(h_b) + d_b (the identity in the proof of Theorem 2)
    h = 0.37
    assert -alpha(h) == pytest.approx(-alpha_b(h + b) + d_b)


# ------------------------------------------------------------------ systems and barriers


def test_system_validates_shapes_eagerly():
    with pytest.raises(
        ShapeError,
        match=r"got shape \(3,\), expected \(2, 1\)|returned shape \(3,\), expected \(2, 1\)",
    ):
        ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.zeros(3), 2, 1)
    with pytest.raises(ShapeError, match=r"f\(x\) returned shape \(3,\), expected \(2,\)"):
        ControlAffineSystem(lambda x: np.zeros(3), lambda x: np.zeros((2, 1)), 2, 1)
    with pytest.raises(ConfigError, match="u_min"):
        ControlAffineSystem(
            lambda x: np.zeros(2), lambda x: np.zeros((2, 1)), 2, 1, u_min=[1], u_max=[0]
        )
    with pytest.raises(ConfigError, match="expected 1 entries"):
        ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.zeros((2, 1)), 2, 1, u_min=[1, 2])


def test_paper_system_dynamics():
    s = paper_counterexample()
    x = np.array([0.5, 0.2])
    np.testing.assert_allclose(s.dynamics(x, np.array([0.3])), [0.2 + 0.15, -0.5 + 0.06])


def test_barrier_superset_and_lie_derivatives():
    b = Barrier(lambda x: 1 - x @ x, lambda x: -2 * x, 2)
    hb = b.shifted(0.5)
    x = np.array([0.5, 0.0])
    assert b(x) == pytest.approx(0.75)
    assert hb(x) == pytest.approx(1.25)
    np.testing.assert_allclose(hb.gradient(x), b.gradient(x))
    with pytest.raises(ShapeError):
        Barrier(lambda x: 1.0, lambda x: np.zeros(3), 2)
    with pytest.raises(ConfigError):
        b.shifted(0.0)


# ------------------------------------------------------------------ filter


def _single_integrator(box=None):
    kw = {} if box is None else {"u_min": [-box, -box], "u_max": [box, box]}
    return ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2, **kw)


def test_filter_projection_is_exact():
    s = _single_integrator()
    disk = Barrier(lambda x: x @ x - 1.0, lambda x: 2 * x, 2)
    k = CBFQPFilter(s, disk, nominal=lambda x: -x, alpha=Linear(1.0))
    x = np.array([2.0, 0.0])
    # constraint 4 u1 >= -3  -> u1 >= -0.75; nominal -2 is projected to -0.75
    np.testing.assert_allclose(k(x), [-0.75, 0.0], atol=1e-12)
    res = k.solve(x)
    assert res.status == "solved" and res.solve_time >= 0
    # inactive constraint: nominal passes through
    away = CBFQPFilter(s, disk, nominal=lambda x: x, alpha=Linear(1.0))
    np.testing.assert_allclose(away(x), x, atol=1e-12)


@pytest.mark.parametrize("solver", [s for s in available_solvers() if s != "fallback"])
def test_filter_backends_agree_with_closed_form(solver):
    s = _single_integrator(box=1.0)
    bars = [Barrier(lambda x: x @ x - 1.0, lambda x: 2 * x, 2)]
    rng = np.random.default_rng(1)
    ref = CBFQPFilter(
        s, bars, nominal=lambda x: np.array([-2 * x[0], 0.3]), margin=0.1, solver="closed_form"
    )
    k = CBFQPFilter(
        s, bars, nominal=lambda x: np.array([-2 * x[0], 0.3]), margin=0.1, solver=solver
    )
    for _ in range(30):
        x = rng.uniform(-3, 3, 2)
        if x @ x < 1.2:
            continue
        a, b = ref.solve(x), k.solve(x)
        assert a.status == b.status == "solved"
        np.testing.assert_allclose(b.u, a.u, atol=1e-6)


def test_several_barriers_one_row_each():
    s = _single_integrator(box=2.0)
    centers = [np.array([2.0, 0.0]), np.array([0.0, 2.0]), np.array([-2.0, -2.0])]
    bars = [
        Barrier(lambda x, c=c: (x - c) @ (x - c) - 1.0, lambda x, c=c: 2 * (x - c), 2)
        for c in centers
    ]
    k = CBFQPFilter(s, bars, nominal=lambda x: np.array([2.0, 2.0]), solver="daqp")
    G, h = k.constraints(np.zeros(2))
    assert G.shape == (3, 2) and h.shape == (3,)
    u = k(np.array([0.5, 0.5]))
    for bar in bars:  # every row holds at the solution
        x = np.array([0.5, 0.5])
        assert bar.gradient(x) @ u >= -bar(x) - 1e-8
    assert np.all(np.abs(u) <= 2.0 + 1e-9)


def test_infeasible_policies():
    s = ControlAffineSystem(
        lambda x: np.zeros(1), lambda x: np.ones((1, 1)), 1, 1, u_min=[-0.1], u_max=[0.1]
    )
    h = Barrier(lambda x: float(x[0]), lambda x: np.ones(1), 1)
    x = np.array([0.05])  # needs u >= -0.05 + 1 = 0.95 > 0.1
    with pytest.raises(InfeasibleError):
        CBFQPFilter(s, h, margin=1.0).solve(x)
    held = CBFQPFilter(s, h, margin=1.0, on_infeasible="hold").solve(x, np.array([0.07]))
    assert held.status == "held" and held.u[0] == 0.07
    rel = CBFQPFilter(s, h, margin=1.0, on_infeasible="relax").solve(x)
    assert rel.status == "relaxed"
    assert rel.u[0] == pytest.approx(0.1, abs=1e-6)  # pushes to the box edge
    assert rel.slack == pytest.approx(0.95 - 0.1, abs=1e-5)


def test_nominal_controller_clips_to_box():
    s = ControlAffineSystem(
        lambda x: np.zeros(1), lambda x: np.ones((1, 1)), 1, 1, u_min=[-1], u_max=[1]
    )
    k = NominalController(s, lambda x: np.array([5.0]))
    assert k(np.zeros(1))[0] == 1.0
    with pytest.raises(ShapeError, match="expected"):
        NominalController(s, lambda x: np.zeros(3))


def test_weighted_filter():
    s = _single_integrator()
    half = Barrier(lambda x: float(x[0] + x[1]), lambda x: np.ones(2), 2)
    W = np.array([1.0, 4.0])
    k = CBFQPFilter(s, half, nominal=lambda x: np.array([-1.0, -1.0]), weight=W, alpha=Linear(1.0))
    x = np.array([0.0, 0.0])
    u = k(x)
    # min (u1+1)^2 + 4 (u2+1)^2 s.t. u1 + u2 >= 0 -> multiplier form u = un + lam W^-1 a
    lam = 2.0 / (1.0 + 0.25)
    np.testing.assert_allclose(u, [-1 + lam, -1 + lam / 4], atol=1e-9)
    assert math.isclose(u.sum(), 0.0, abs_tol=1e-9)


@pytest.mark.parametrize(
    ("period", "t_final", "solves"),
    [(0.1, 1.0, 10), (0.3, 0.9, 3), (0.01, 1.0, 100), (0.25, 1.1, 5)],
)
def test_periodic_events_land_on_k_times_T(period, t_final, solves):
    """Event k is at k T exactly (no accumulated round-off), and none is counted at t_final."""
    from safefilter.simulate import simulate
    from safefilter.triggers import Periodic

    s = ControlAffineSystem(lambda x: np.zeros(1), lambda x: np.ones((1, 1)), 1, 1)
    r = simulate(s, lambda x: np.array([1.0]), Periodic(period), [0.0], t_final)
    assert r.solves == solves
    np.testing.assert_allclose(r.event_times, period * np.arange(solves), rtol=0, atol=1e-15)
    assert r.x[-1, 0] == pytest.approx(t_final, rel=1e-12)  # x' = 1

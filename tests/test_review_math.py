"""Regression tests of the review of the mathematics and the simulator.

Each test pins one fixed bug (or one formula checked against the paper):

- an event is found when the trigger function dips below 0 and comes back between the
  samples of one integration step (midpoint and end), on both loops;
- ``h_min`` sees the minimum even when decimation drops it from the stored trajectory;
- the summary reports the set the trigger law guarantees (``h >= -b`` for the superset
  trigger, Corollary 1) and whether it was kept;
- ``hold_error`` charges each trapezoid segment to the input actually held on it;
- ``beta >= alpha_b`` is checked with a tolerance relative to round-off (a small ``b``
  gives a tiny ``d_b``) and a grid refined around ``b``;
- the superset margin ``d_b = d - alpha(-b)`` when the original ``d > 0``.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from safefilter.barriers import Barrier
from safefilter.bench import Scenario, paper_naive
from safefilter.class_k import Cubic, Linear
from safefilter.errors import ConfigError, ZenoWarning
from safefilter.expressions import MatrixExpression, ScalarExpression, VectorExpression
from safefilter.filter import NominalController
from safefilter.issf import ISSfConstants
from safefilter.simulate import hold_error, simulate
from safefilter.systems import ControlAffineSystem
from safefilter.triggers import AnyOf, Direct, Periodic, Strong, Superset, TriggerContext

NAMES = ["x1", "x2"]


def _oscillator() -> ControlAffineSystem:
    """``x' = (x2, -x1)``; the input does not enter (``g = 0``)."""
    return ControlAffineSystem(
        VectorExpression(["x2", "-x1"], NAMES), MatrixExpression([["0"], ["0"]], NAMES), 2, 1
    )


def _half_plane(offset: float) -> Barrier:
    e = ScalarExpression(f"x1 + {offset!r}", NAMES)
    return Barrier(e, e.gradient, 2, batch=e.batch)


@pytest.mark.parametrize("depth", [1e-4, 1e-6, 1e-9])
@pytest.mark.parametrize("fast", [False, True])
def test_direct_trigger_dip_inside_one_step_is_an_event(depth, fast):
    # Direct trigger, h = x1 + K, beta = alpha = eps r, d = 0, from x0 = (1, 0):
    # v(t) = dh (f + g u) + beta(h) = -sin t + eps cos t + eps K = A (1 - sin(t - phi)) - depth
    # with A = sqrt(1 + eps^2), phi = atan(eps): it dips to -depth around t = pi/2 + phi for a
    # time ~ sqrt(depth), far shorter than a step. Before the fix the run completed with no event.
    eps = 0.1
    amp = math.sqrt(1.0 + eps**2)
    bar = _half_plane((amp - depth) / eps)
    issf = ISSfConstants(alpha=Linear(eps), d=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ZenoWarning)
        res = simulate(
            _oscillator(),
            lambda x: np.zeros(1),
            Direct(0.5),
            [1.0, 0.0],
            6.0,
            barriers=bar,
            issf=issf,
            fast=fast,
            max_events=2,  # u cannot lift v back (g = 0): stop at the first event
        )
    assert res.path == ("fast" if fast else "plain")
    assert res.solves == 2
    t_cross = math.pi / 2 + math.atan(eps) - math.acos(1.0 - depth / amp)
    # the crossing is tangential: its time is as accurate as v (~1e-10) over v' ~ sqrt(2 depth)
    assert res.event_times[1] == pytest.approx(t_cross, abs=1e-9 / math.sqrt(depth))


def test_dip_detection_fast_and_plain_agree():
    bar = _half_plane((math.sqrt(1.01) - 1e-6) / 0.1)
    issf = ISSfConstants(alpha=Linear(0.1), d=0.0)
    runs = [
        simulate(
            _oscillator(),
            lambda x: np.zeros(1),
            Direct(0.5),
            [1.0, 0.0],
            20.0,
            barriers=bar,
            issf=issf,
            fast=fast,
        )
        for fast in (False, True)
    ]
    plain, fast = runs
    assert plain.solves == fast.solves == 4  # a dip every 2 pi
    np.testing.assert_allclose(fast.event_times, plain.event_times, rtol=1e-9)
    assert fast.nsteps == plain.nsteps


@pytest.mark.parametrize("fast", [False, True])
def test_h_min_sees_points_dropped_by_decimation(fast):
    # h = x1 + 2 on the oscillator: minimum 1 at t = pi (mod 2 pi), between events
    kw = dict(barriers=_half_plane(2.0), fast=fast)
    args = (_oscillator(), lambda x: np.zeros(1), Periodic(0.7), [1.0, 0.0], 300.0)
    full = simulate(*args, max_points=400_000, **kw)
    small = simulate(*args, max_points=1024, **kw)
    assert small.t.size < full.t.size / 10
    assert full.h_min == pytest.approx(1.0, abs=1e-6)
    # the stored (decimated) points miss the minimum; h_min does not
    assert float(small.h.min()) > full.h_min + 1e-6
    assert small.h_min == full.h_min
    assert small.summary()["h_min"] == full.h_min
    assert small.h_min_each == [full.h_min]


@pytest.fixture(scope="module")
def paper():
    return paper_naive(t_final=1.0)


def _run(paper, trig, t_final=1.0):
    sc = Scenario(
        "p", paper.system, paper.controller, trig, paper.barriers, paper.issf, paper.x0, t_final
    )
    return sc.run()


def test_summary_reports_the_guaranteed_set(paper):
    sup = _run(paper, Superset(0.5, 0.5)).summary()
    assert sup["guaranteed_set"] == "h >= -0.5" and sup["guarantee_met"] is True
    assert "safe" in sup and "h_min" in sup
    naive = _run(paper, paper.trigger).summary()
    assert naive["guaranteed_set"] == "h >= 0" and naive["guarantee_met"] is True
    per = _run(paper, Periodic(0.05)).summary()
    assert per["guaranteed_set"] is None and per["guarantee_met"] is None
    anyof = _run(paper, AnyOf([Superset(0.5, 0.5), Superset(0.5, 0.2)])).summary()
    assert anyof["guaranteed_set"] == "h >= -0.2"
    capped = _run(paper, Superset(0.5, 0.3, max_interval=0.1)).summary()
    assert capped["guaranteed_set"] == "h >= -0.3"


def test_superset_guarantee_is_h_above_minus_b_not_h_above_0(paper):
    res = _run(paper, Superset(0.5, 0.5))
    # a run that left C but stayed in C_b: not "safe" for C, yet Corollary 1's guarantee held
    low = res.h_min
    outside = dataclasses.replace(res, monitor_min=res.monitor_min - low - 0.3)
    s = outside.summary()
    assert s["h_min"] == pytest.approx(-0.3)
    assert s["safe"] is False
    assert s["guarantee_met"] is True and s["guaranteed_set"] == "h >= -0.5"
    beyond = dataclasses.replace(res, monitor_min=res.monitor_min - low - 0.6)
    assert beyond.summary()["guarantee_met"] is False


def test_hold_error_charges_the_held_input_up_to_the_event():
    # x' = 1 from 0, k(x) = x, periodic 0.5 on [0, 1]: u = 0 on [0, .5), 0.5 on [.5, 1)
    # int_0^.5 t^2 + int_.5^1 (t - .5)^2 = 1/12. Before the fix the point at t = 0.5 used the
    # new input (error 0 instead of 0.25) and the integral came out ~8% low.
    system = ControlAffineSystem(lambda x: np.array([1.0]), lambda x: np.zeros((1, 1)), 1, 1)
    ctrl = NominalController(system, lambda x: x.copy())
    res = simulate(system, ctrl, Periodic(0.5), [0.0], 1.0, max_step=0.1)
    assert res.solves == 2
    assert hold_error(res, ctrl) == pytest.approx(1.0 / 12.0, rel=1e-2)


def test_beta_check_for_the_superset_uses_round_off_tolerance_and_b_scaled_grid(paper):
    # alpha = r^3, b = 1e-3: alpha_b(r) = (r - b)^3 + b^3 and beta = r^3 gives
    # beta - alpha_b = 3 b r (r - b), down to -7.5e-10 on (0, b), larger than
    # sigma d_b = 0.5 b^3 = 5e-10: the trigger would fire at once there. It used to pass
    # (absolute tolerance 1e-9).
    ctx = TriggerContext(
        paper.system, paper.barriers, ISSfConstants(alpha=Cubic(1.0), iota=Linear(16.0), F=2.0)
    )
    with pytest.raises(ConfigError, match="beta"):
        Superset(0.5, 1e-3, beta=Cubic(1.0)).monitor(ctx)
    Superset(0.5, 1e-3).monitor(ctx)  # default beta = alpha_b
    # a beta equal to alpha_b up to round-off passes
    lin = TriggerContext(paper.system, paper.barriers, ISSfConstants(iota=Linear(16.0), F=2.0))
    Superset(0.5, 1e-7, beta=Linear(1.0)).monitor(lin)
    Strong(0.5, beta=Linear(1.0)).monitor(
        TriggerContext(paper.system, paper.barriers, ISSfConstants(d=0.1, F=2.0))
    )


def test_superset_margin_adds_to_a_positive_d(paper):
    # Theorem 2's proof with d > 0: dh f >= -alpha(h) + d - iota = -alpha_b(h_b) + d - alpha(-b) - iota
    issf = ISSfConstants(alpha=Linear(2.0), iota=Linear(16.0), d=0.1, F=3.0)
    ctx = TriggerContext(paper.system, paper.barriers, issf)
    mon = Superset(0.5, 0.25).monitor(ctx)
    d_b = 0.1 + 2.0 * 0.25
    assert mon.miet_bound == pytest.approx(0.5 * d_b / (16.0 * 3.0), rel=1e-12)
    # nonlinear iota: tau = iota^{-1}(sigma d) / F
    cub = ISSfConstants(alpha=Linear(1.0), iota=Cubic(8.0), d=0.2, F=2.0)
    mon = Strong(0.5).monitor(TriggerContext(paper.system, paper.barriers, cub))
    assert mon.miet_bound == pytest.approx((0.1 / 8.0) ** (1 / 3) / 2.0, rel=1e-12)

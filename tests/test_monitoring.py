"""Continuous-time monitoring: the failure classes of the verdicts issue, not its examples.

Every scene here is a planar single integrator ``p' = u`` with a held input, so the flow
between events is a straight line ``p(s) = p_i + u_i s`` and every barrier and trigger
term is an explicit function of ``s``. The references below scan those functions on a
grid 10^4 times finer than the simulator's samples, refine every discrete local minimum
with scipy's bounded minimiser and root-find with ``brentq``: an independent brute-force
answer. Under a held input the integrator's steps grow to seconds (the flow has no
curvature), which is exactly where the old simulator looked only at step points.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq, minimize_scalar

from safefilter import Barrier, CBFQPFilter, ControlAffineSystem
from safefilter.class_k import Linear
from safefilter.errors import ZenoWarning
from safefilter.expressions import MatrixExpression, ScalarExpression, VectorExpression
from safefilter.issf import ISSfConstants
from safefilter.simulate import simulate
from safefilter.triggers import Direct, Naive, Periodic

NAMES = ["p1", "p2"]
SETTINGS = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


def _system(expr: bool) -> ControlAffineSystem:
    if expr:
        f = VectorExpression(["0", "0"], NAMES)
        g = MatrixExpression([["1", "0"], ["0", "1"]], NAMES)
        return ControlAffineSystem(f, g, 2, 2, state_names=tuple(NAMES))
    return ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2)


def _disk(c: tuple[float, float], r: float, name: str, expr: bool) -> Barrier:
    if expr:
        e = ScalarExpression(f"(p1 - {c[0]!r})**2 + (p2 - {c[1]!r})**2 - {r * r!r}", NAMES)
        return Barrier(e, e.gradient, 2, name=name, batch=e.batch, validate=False)
    cc = np.array(c, dtype=float)
    return Barrier(
        lambda x: float((x - cc) @ (x - cc) - r * r),
        lambda x: 2.0 * (x - cc),
        2,
        name=name,
    )


# --------------------------------------------------------------------------- item 1


@pytest.mark.parametrize("expr", [True, False], ids=["fast", "plain"])
def test_the_issue_case_a_straight_pass_through_a_small_disk_is_unsafe(expr):
    """p' = (1, 0) from 0, h = (p1 - 2)^2 + p2^2 - 0.01, periodic 10 over [0, 4]: the old
    simulator reported h_min 0.2986 and 'safe'; the truth is -0.01 at t = 2."""
    system = _system(expr)
    bar = _disk((2.0, 0.0), 0.1, "h", expr)
    r = simulate(
        system, lambda x: np.array([1.0, 0.0]), Periodic(10.0), [0, 0], 4.0, barriers=[bar]
    )
    assert r.path == ("fast" if expr else "plain")
    assert r.status == "completed"
    assert r.h_min == pytest.approx(-0.01, abs=1e-9)
    assert r.safe is False
    assert r.h_min_t == pytest.approx(2.0, abs=1e-6)
    np.testing.assert_allclose(r.h_min_x, [2.0, 0.0], atol=1e-6)
    assert r.h_min_barrier == "h"
    assert r.t_unsafe == pytest.approx(1.9, abs=1e-9)
    assert r.time_unsafe == pytest.approx(0.2, abs=1e-9)
    s = r.summary()
    assert s["safe"] is False and s["verdict"] == "unsafe"


# --------------------------------------------------------------------------- property tests


@st.composite
def _passes(draw):
    """Random straight-line passes of 1-3 random disks with a random period."""
    nd = draw(st.integers(1, 3))
    disks = []
    for _ in range(nd):
        c = (draw(st.floats(-3, 3)), draw(st.floats(-3, 3)))
        r = draw(st.floats(0.01, 1.0))
        disks.append((c, r))
    ang = draw(st.floats(0, 2 * math.pi))
    speed = draw(st.floats(0.1, 3.0))
    v = (speed * math.cos(ang), speed * math.sin(ang))
    p0 = (draw(st.floats(-6, 6)), draw(st.floats(-6, 6)))
    period = draw(st.floats(0.05, 20.0))
    t_final = draw(st.floats(0.5, 8.0))
    return disks, v, p0, period, t_final


def _closest(p0, v, t_final, c):
    """Closest approach of p0 + v t, t in [0, t_final], to c: (distance^2, t)."""
    p0, v, c = (np.asarray(a, dtype=float) for a in (p0, v, c))
    ts = float(np.clip(-(p0 - c) @ v / (v @ v), 0.0, t_final))
    d = p0 + v * ts - c
    return float(d @ d), ts


@SETTINGS
@given(_passes(), st.booleans())
def test_random_straight_passes_are_unsafe_exactly_when_they_enter_a_disk(scene, expr):
    disks, v, p0, period, t_final = scene
    system = _system(expr)
    bars = [_disk(c, r, f"h{j}", expr) for j, (c, r) in enumerate(disks)]
    res = simulate(system, lambda x: np.array(v), Periodic(period), p0, t_final, barriers=bars)
    truth = []
    for (c, r), got in zip(disks, res.h_min_each):
        d2, _ = _closest(p0, v, t_final, c)
        truth.append(d2 - r * r)
        assert got == pytest.approx(d2 - r * r, abs=1e-6)
    h_true = min(truth)
    assert res.h_min == pytest.approx(h_true, abs=1e-6)
    if abs(h_true) > 1e-6:
        assert res.safe is (h_true > 0)
        assert (res.t_unsafe is None) is (h_true > 0)


# --------------------------------------------------------------------------- multi-barrier scenes


def _scene_filter(disks, expr, margin=0.1, gain=1.0):
    system = _system(expr)
    bars = [_disk(c, r, f"h{j}", expr) for j, (c, r) in enumerate(disks)]
    goal = np.array([4.0, 0.0])

    def nominal(x):
        return np.clip(goal - x, -1.0, 1.0)

    ctrl = CBFQPFilter(system, bars, nominal, alpha=Linear(gain), margin=margin)
    return system, bars, ctrl


def _direct_terms(s, p, u, disks, beta, c0):
    """Direct-trigger terms along p + u s: grad h_j . u + beta h_j - c0, shape (len(s), nd)."""
    P = p[None, :] + np.outer(s, u)
    out = []
    for c, r in disks:
        D = P - np.asarray(c)
        h = np.sum(D * D, axis=1) - r * r
        out.append(2.0 * D @ u + beta * h - c0)
    return np.column_stack(out)


def _reference_direct(disks, ctrl, sigma, beta, margin, p0, t_final, max_events, ds=2e-5):
    """Fine-scan reference of the direct trigger on the single integrator.

    The terms are scanned on a grid of ``ds`` in windows of 0.25 s from each event (the
    first window with a crossing holds the next event), every grid local minimum refined.
    Each window after the first starts one grid step early, so a crossing between two
    windows is bracketed and root-found (not put at the next window's first point).
    """
    c0 = (1.0 - sigma) * margin
    t, p = 0.0, np.asarray(p0, dtype=float)
    times = [0.0]
    u = ctrl.solve(p).u
    while len(times) < max_events:
        best = math.inf
        lo = 0.0
        while not math.isfinite(best) and lo < t_final - t:
            hi = min(lo + 0.25, t_final - t)
            s = np.arange(lo - ds if lo > 0 else lo, hi + ds, ds)
            s = s[s <= hi]
            if s.size < 3:
                break
            V = _direct_terms(s, p, u, disks, beta, c0)
            for j in range(V.shape[1]):
                col = V[:, j]

                def fj(q, j=j):
                    return float(_direct_terms(np.array([q]), p, u, disks, beta, c0)[0, j])

                cand = []
                neg = np.nonzero(col <= 0)[0]
                if neg.size and neg[0] > 0:
                    k = neg[0]
                    cand.append(brentq(fj, s[k - 1], s[k], xtol=1e-14, rtol=1e-14))
                elif neg.size:
                    cand.append(s[0])
                # local minima of the grid, refined: dips between grid points
                lm = np.nonzero((col[1:-1] <= col[:-2]) & (col[1:-1] <= col[2:]))[0] + 1
                for k in lm:
                    if cand and s[k - 1] > cand[0]:
                        break
                    m = minimize_scalar(
                        fj, bounds=(s[k - 1], s[k + 1]), method="bounded", options={"xatol": 1e-13}
                    )
                    if m.fun <= 0 and fj(s[k - 1]) > 0:
                        cand.append(brentq(fj, s[k - 1], m.x, xtol=1e-14, rtol=1e-14))
                        break
                if cand:
                    best = min(best, min(cand))
            lo = hi
        if not math.isfinite(best):
            break
        t = t + best
        p = p + u * best
        times.append(t)
        u = ctrl.solve(p, u).u
    return np.array(times)


@st.composite
def _direct_scenes(draw):
    """Several disks near the path of a single integrator heading to (4, 0)."""
    nd = draw(st.integers(2, 4))
    disks = []
    for _ in range(nd):
        c = (draw(st.floats(-2.5, 3.5)), draw(st.floats(-1.5, 1.5)))
        r = draw(st.floats(0.1, 0.6))
        disks.append((c, r))
    p0 = (-4.0, draw(st.floats(-0.5, 0.5)))
    for c, r in disks:  # start outside every disk, with room
        if (p0[0] - c[0]) ** 2 + (p0[1] - c[1]) ** 2 < (r + 0.3) ** 2:
            disks = [(cc, rr) for cc, rr in disks if (cc, rr) != (c, r)]
    if len(disks) < 2:
        disks = [((0.0, 0.8), 0.4), ((1.5, -0.7), 0.4)]
    gain = draw(st.floats(0.3, 3.0))  # alpha = beta = gain r (Assumption 4 in this family)
    return disks, p0, gain


def _check_direct(disks, p0, gain, expr, t_final=10.0):
    sigma, margin = 0.5, 0.1
    system, bars, ctrl = _scene_filter(disks, expr, margin, gain)
    trig = Direct(sigma)
    issf = ISSfConstants(alpha=Linear(gain), d=margin)
    res = simulate(system, ctrl, trig, p0, t_final, barriers=bars, issf=issf, max_events=400)
    _, _, ref_ctrl = _scene_filter(disks, expr, margin, gain)
    ref = _reference_direct(disks, ref_ctrl, sigma, gain, margin, p0, t_final, 400)
    assert res.solves == ref.size, (res.event_times[:10], ref[:10])
    np.testing.assert_allclose(res.event_times, ref, atol=1e-6, rtol=0)
    return res


@SETTINGS
@given(_direct_scenes())
def test_direct_trigger_among_several_disks_finds_every_event_fast_path(scene):
    disks, p0, gain = scene
    _check_direct(disks, p0, gain, expr=True)


@SETTINGS
@given(_direct_scenes())
def test_direct_trigger_among_several_disks_finds_every_event_plain_path(scene):
    disks, p0, gain = scene
    _check_direct(disks, p0, gain, expr=False)


@pytest.mark.parametrize("expr", [True, False], ids=["fast", "plain"])
@pytest.mark.parametrize(
    "disks,p0",
    [
        # two disks either side of the path: the minimum over barriers has two basins
        ([((0.0, 0.9), 0.5), ((2.0, -0.9), 0.5)], (-4.0, 0.0)),
        # a term dips early and another crosses near the end of one long step
        ([((-1.0, 0.75), 0.45), ((3.2, -0.3), 0.5)], (-4.0, 0.05)),
        # three disks, found by a random search where the old simulator went wrong
        # (old solves / true solves): 2 / 12, 1 / 3 and 3 / 42
        (
            [((-0.537, 0.533), 0.4535), ((2.858, -0.812), 0.1593), ((1.405, -0.685), 0.3473)],
            (-4.0, 0.2669),
        ),
        (
            [((3.220, 0.927), 0.19), ((-0.609, -1.122), 0.4408), ((2.991, 1.176), 0.3642)],
            (-4.0, 0.0996),
        ),
        (
            [((-0.894, 0.913), 0.3284), ((2.583, 0.335), 0.4096), ((-1.951, 0.0987), 0.3277)],
            (-4.0, 0.2228),
        ),
    ],
    ids=["two-basins", "early-dip-late-crossing", "three-a", "three-b", "three-c"],
)
def test_multi_barrier_failure_classes_fire_at_their_true_times(disks, p0, expr):
    res = _check_direct(disks, p0, 1.0, expr)
    assert res.solves >= 3
    assert res.safe is True


# --------------------------------------------------------------------------- verdict rules


def test_a_run_infeasible_at_t0_is_unknown_not_safe():
    system = _system(False)
    bar = _disk((0.0, 0.0), 1.0, "h", False)
    ctrl = CBFQPFilter(system, [bar], lambda x: np.zeros(2), margin=0.1, on_infeasible="raise")
    # g = I with the box |u| <= 0 would be needed for infeasibility; instead start where the
    # constraint needs a huge input under a tight box
    sysbox = ControlAffineSystem(
        lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2, u_min=[-1e-3, -1e-3], u_max=[1e-3, 1e-3]
    )
    ctrl = CBFQPFilter(sysbox, [bar], lambda x: np.zeros(2), margin=0.5, on_infeasible="raise")
    r = simulate(sysbox, ctrl, Periodic(0.1), [0.0, 1.01], 1.0)
    assert r.status == "infeasible" and r.solves == 0
    assert r.safe is None and r.guarantee_met is None
    assert r.summary()["verdict"] == "unknown"
    assert "unknown" in r.verdict_reason


def test_max_events_spent_at_t0_is_unknown_and_a_stall_ends_the_run():
    """The naive trigger started on the boundary fires at once after every reset: the run
    ends 'stalled' after three zero-length intervals instead of spinning to max_events."""
    system = _system(True)
    bar = _disk((0.0, 0.0), 1.0, "h", True)
    ctrl = CBFQPFilter(system, [bar], lambda x: np.array([-1.0, 0.0]), margin=0.0)
    issf = ISSfConstants(alpha=Linear(1.0), iota=Linear(1.0), d=0.0)
    r = simulate(system, ctrl, Naive(0.5), [1.0, 0.0], 1.0, issf=issf, max_events=100_000)
    assert r.status == "stalled"
    assert r.solves <= 4 and np.all(r.event_times == 0.0)
    assert r.safe is None and r.guarantee_met is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ZenoWarning)
        r2 = simulate(system, ctrl, Naive(0.5), [1.0, 0.0], 1.0, issf=issf, max_events=2)
    assert r2.status == "max_events" and r2.safe is None


@pytest.mark.parametrize("fast", [False, None])
def test_a_stalled_scheduled_trigger_says_what_stalled(fast):
    """A self-triggered rule whose next time is the event time itself (its function is 0
    on the boundary) stalls; the message names the schedule, not a "trigger function nan"
    of a trigger with no monitored function."""
    from safefilter.triggers import SelfTriggered

    system = _system(True)
    bar = _disk((0.0, 0.0), 1.0, "h", True)
    ctrl = CBFQPFilter(system, [bar], lambda x: np.array([-1.0, 0.0]), margin=0.0)
    issf = ISSfConstants(alpha=Linear(1.0), iota=Linear(1.0), d=0.0, F=2.0)
    r = simulate(
        system, ctrl, SelfTriggered(0.5, lipschitz=3.0), [1.0, 0.0], 1.0, issf=issf, fast=fast
    )
    assert r.status == "stalled" and r.safe is None
    assert "nan" not in r.message
    assert "schedule's next time was the event time itself" in r.message


def test_a_violation_is_false_even_when_the_run_ends_early():
    system = _system(False)
    bar = _disk((2.0, 0.0), 0.5, "h", False)
    calls = {"n": 0}

    def ctrl(x):
        calls["n"] += 1
        return np.array([1.0, 0.0]) if calls["n"] < 4 else np.array([np.nan, 0.0])

    r = simulate(system, ctrl, Periodic(1.0), [0.0, 0.0], 10.0, barriers=[bar])
    assert r.status == "non_finite"
    assert r.t_unsafe == pytest.approx(1.5, abs=1e-9)
    assert r.safe is False  # h < 0 was reached before the run ended


# --------------------------------------------------------------------------- assumptions


def test_audit_holds_on_a_correct_strong_setup_and_fails_when_F_is_too_small():
    from safefilter.triggers import Strong

    system = _system(True)
    bar = _disk((0.0, 0.0), 1.0, "h", True)
    sysbox = ControlAffineSystem(
        system.f, system.g, 2, 2, u_min=[-2, -2], u_max=[2, 2], state_names=tuple(NAMES)
    )
    goal = np.array([3.0, 0.0])
    ctrl = CBFQPFilter(sysbox, [bar], lambda x: np.clip(goal - x, -2, 2), margin=0.2)
    # tests/test_paper.py: L = 2 |u|max + a (2 rho + emax), F = |u|max on |x| <= rho = 4
    unorm = 2.0 * math.sqrt(2)
    L = 2 * unorm + (2 * 4.0 + 1.0)
    good = ISSfConstants(alpha=Linear(1.0), iota=Linear(L), d=0.2, F=unorm)
    r = simulate(sysbox, ctrl, Strong(0.5), [-3.0, 0.05], 8.0, issf=good)
    a = r.assumptions
    assert a["held"] is True, a
    assert {"speed", "issf", "inputs"} <= set(a["checked"])
    assert a["observed"]["speed_max"] <= unorm * (1 + 1e-9)
    assert r.summary()["miet_guaranteed"] is True
    bad = ISSfConstants(alpha=Linear(1.0), iota=Linear(L), d=0.2, F=0.5)
    r2 = simulate(sysbox, ctrl, Strong(0.5), [-3.0, 0.05], 8.0, issf=bad)
    a2 = r2.assumptions
    assert a2["held"] is False
    assert "F = 0.5" in a2["first_violation"]["what"]
    assert r2.summary()["miet_guaranteed"] is False
    # iota too small: the ISSf inequality fails with the actual error
    tiny = ISSfConstants(alpha=Linear(1.0), iota=Linear(0.01), d=0.2, F=unorm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ZenoWarning)
        r3 = simulate(sysbox, ctrl, Strong(0.5), [-3.0, 0.05], 8.0, issf=tiny, max_events=5000)
    assert r3.assumptions["held"] is False
    assert "ISSf inequality" in r3.assumptions["first_violation"]["what"]


def test_audit_reports_the_acc_direct_trigger_leaving_its_region():
    """The shipped ACC: the direct trigger holds full braking and the speed leaves the region
    the constants were derived on; the MIET bound is then not guaranteed."""
    from safefilter.scenario import builtin_scenario

    sc = builtin_scenario("adaptive_cruise_control")
    ctrl = CBFQPFilter(sc.system, sc.barriers, sc.nominal, **sc.filter)
    L = sc.extra["direct_lipschitz"]
    r = simulate(
        sc.system,
        ctrl,
        Direct(0.5, lipschitz=L),
        sc.x0,
        sc.t_final,
        issf=sc.issf,
        region=sc.extra["in_region"],
        region_name=sc.extra.get("region"),
    )
    a = r.assumptions
    assert a["held"] is False
    assert "region" in a["checked"]
    assert a["observed"].get("region_left_t") is not None
    assert r.summary()["miet_guaranteed"] is False


def test_built_in_direct_trigger_gets_its_lipschitz_and_its_region_audited(tmp_path):
    """`direct` on a built-in has a MIET bound without a hand-written `lipschitz:`; on the ACC
    the state leaves the constants' region, so the bound is reported as not guaranteed."""
    from safefilter.experiment.config import load_config
    from safefilter.experiment.runner import run_experiment

    cfg_file = tmp_path / "acc.yaml"
    cfg_file.write_text(
        "name: acc-direct\n"
        "system: {type: adaptive_cruise_control}\n"
        "triggers:\n"
        "  - {type: direct, sigma: 0.5}\n"
        "  - {type: strong, sigma: 0.5}\n"
    )
    data = run_experiment(load_config(cfg_file), write=False)
    runs = {r["label"]: r for r in data["runs"]}
    d, s = runs["direct"], runs["strong"]
    assert d["miet_bound"] is not None and d["trigger"]["lipschitz"] > 0
    assert "region" in d["assumptions"]["checked"]
    assert d["assumptions"]["held"] is False and d["miet_guaranteed"] is False
    assert "left" in d["assumptions"]["first_violation"]["what"]
    assert s["assumptions"]["held"] is True and s["miet_guaranteed"] is True
    assert any("built-in's constant" in n for n in data["notes"])


@pytest.mark.parametrize("path", ["plain", "fast", "compiled"])
def test_the_earliest_term_wins_when_another_term_is_lower_at_the_last_sample(path):
    """Two strong-trigger terms crossing in the same sample interval, the later one the
    steeper: ``0.2 - 19 |e|`` (crossing at ``|e| = 0.010526``) is the lower at the samples
    after both crossings, ``0.1 - 10 |e|`` crosses first (``|e| = 0.01``). Under the held
    ``u = (1, 0)`` (the filter inactive: the disks are far away) ``|e| = t - t_i``, so
    every interevent time is 0.01 exactly. The scan takes the lowest term first and then
    tests the other at that crossing (one evaluation): a scan that skipped it, or took
    the first term's crossing, gives 0.010526."""
    from safefilter.triggers import Strong

    expr = path != "plain"
    system = _system(expr)
    bars = [_disk((100.0, 50.0), 1.0, "a", expr), _disk((100.0, -50.0), 1.0, "b", expr)]
    ctrl = CBFQPFilter(system, bars, lambda x: np.array([1.0, 0.0]), margin=0.2)
    issf = ISSfConstants(alpha=Linear(1.0), iota=[Linear(19.0), Linear(10.0)], d=[0.4, 0.2])
    opts = {"fast": False} if path == "plain" else {"compiled": True} if path == "compiled" else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = simulate(system, ctrl, Strong(0.5), [0.0, 0.0], 0.5, issf=issf, **opts)
    if path == "compiled" and r.path != "compiled":
        pytest.skip("numba is not installed")
    assert r.status == "completed" and r.safe is True
    gaps = np.diff(r.event_times)
    assert r.solves == 50 and np.allclose(gaps, 0.01, rtol=0, atol=1e-12), gaps[:4]

"""Review session 7: held-out inputs against closed-form references.

As in review 6 (``tests/test_review_session6.py``), the single integrator ``x' = u``
with a held input moves on straight lines, so a disk barrier is a quadratic in time on
each hold and its minimum, first time below 0 and time outside are closed-form. Each
verdict of :func:`safefilter.simulate` (plain, fast and compiled paths) is compared
with it.

Run with ``SAFEFILTER_CACHE_DIR`` set (numba cache) for the compiled cases.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import safefilter as sf
from safefilter.expressions import VectorExpression

PATHS = ["plain", "fast", "compiled"]


def _si():
    return sf.ControlAffineSystem.from_expressions(
        f=["0", "0"], g=[["1", "0"], ["0", "1"]], states=["x", "y"], u_min=[-1, -1], u_max=[1, 1]
    )


def _kw(path: str) -> dict:
    if path == "compiled":
        pytest.importorskip("numba")
        return {"compiled": True}
    return {"fast": path == "fast"}


def _run(system, controller, trigger, x0, t_final, bars, path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = sf.simulate(
            system, controller, trigger, x0=x0, t_final=t_final, barriers=bars, **_kw(path), **kw
        )
    assert run.path == path
    return run


# =====================================================================================
# BUG 1: a dip at a step boundary, when the next step is short (a landing)
# =====================================================================================
#
# The held flow x' = (1, 0) is exact, so the integrator's steps grow tenfold and one
# ends at b = 1.111111 (the step [0.111111, 1.111111] has K = 100 parts and its slope
# sample before its end at 1 - 1e-3, 1 ms before b). With t_final = b + 1 ms the next
# step is 1 ms long (it lands on t_final). The step-boundary test (the last step's slope
# sample as the left neighbour of the start) was skipped there, since that sample is a
# whole step back on the short step's interpolant (BACK_MAX): a minimum 0.3 ms before b
# lies between a higher slope sample and a higher first sample of the short step, with
# no refinement. A disk reaching 1e-8 over the path was reported safe (h_min = +8e-8 at
# b). Now the left part is refined on the last step's own interpolant.

_B = 1.111111


def _boundary_disk_run(offset: float, path: str, r: float = 0.5, eps: float = 1e-8):
    system = _si()
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    cx = _B + offset
    disk = sf.Barrier.from_expression(
        f"(x - {cx!r})**2 + (y - {r - eps!r})**2 - {r!r}**2", states=["x", "y"]
    )
    run = _run(system, nominal, sf.Periodic(100.0), [0.0, 0.0], _B + 1e-3, disk, path)
    assert run.status == "completed" and run.solves == 1
    # the step boundary is where this test needs it
    assert np.min(np.abs(run.t - _B)) < 1e-9
    return run, cx


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("offset", [-3e-4, -7e-4, -1e-4, 2e-4])
def test_bug_grazing_dip_before_a_short_landing_step_is_unsafe(path, offset):
    r, eps = 0.5, 1e-8
    run, cx = _boundary_disk_run(offset, path, r, eps)
    true_min = (r - eps) ** 2 - r**2
    assert run.h_min == pytest.approx(true_min, abs=1e-12)
    assert run.h_min_t == pytest.approx(cx, abs=1e-6)
    assert run.safe is False
    half = math.sqrt(r**2 - (r - eps) ** 2)  # the chord's half length (speed 1)
    assert run.t_unsafe == pytest.approx(cx - half, abs=1e-9)
    assert run.time_unsafe == pytest.approx(2 * half, abs=1e-9)
    # the state at the minimum is on the path (not an extrapolated interpolant)
    np.testing.assert_allclose(run.monitor_min_x[0], [run.h_min_t, 0.0], atol=1e-9)


@pytest.mark.parametrize("path", PATHS)
def test_bug_small_disk_crossed_before_a_short_landing_step_is_unsafe(path):
    # radius 0.2 mm on the path, centred 0.3 ms before b: between the step's slope
    # sample (1 ms before b) and b, outside at both; a half-plane far away listed first
    r, cx = 2e-4, _B - 3e-4
    system = _si()
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    bars = [
        sf.Barrier.from_expression("5 - y", states=["x", "y"]),
        sf.Barrier.from_expression(
            f"((x - {cx!r})**2 + y**2 - {r!r}**2)/{r!r}**2", states=["x", "y"]
        ),
    ]
    run = _run(system, nominal, sf.Periodic(100.0), [0.0, 0.0], _B + 1e-3, bars, path)
    assert np.min(np.abs(run.t - _B)) < 1e-9
    assert run.safe is False
    assert run.h_min == pytest.approx(-1.0, abs=1e-9)
    assert run.h_min_each[0] == pytest.approx(5.0, abs=1e-12)
    assert run.t_unsafe == pytest.approx(cx - r, abs=1e-9)
    assert run.time_unsafe == pytest.approx(2 * r, abs=1e-9)
    np.testing.assert_allclose(run.monitor_min_x[1], [cx, 0.0], atol=1e-9)


# =====================================================================================
# BUG 2: the runtime's periodic schedule was anchored at t = 0, not at the first event
# =====================================================================================
#
# EventTriggeredController promises that a periodic trigger (or a max_interval cap) is
# anchored at the first event t0: events at the first call at or after t0 + k T. The
# monitor's schedule started at anchor 0 with its next time at T, so a loop whose clock
# does not start at 0 (t0 = 100.3, T = 0.5, calls every 10 ms) took its first event as
# "on schedule" and counted from 0: events at 100.3, 100.5, 101.0, ... (a first hold of
# 0.2 s, one solve too many over 2 s). The same after reset().


def _runtime_events(trigger, t0: float, dt: float, n: int, reset_at: int | None = None):
    from safefilter.runtime import EventTriggeredController

    system = _si()
    etc = EventTriggeredController(lambda x: np.array([1.0, 0.0]), trigger, system=system)
    before = []
    for i in range(n):
        if i == reset_at:
            before = list(etc.event_times)
            etc.reset()
        etc.step(t0 + i * dt, np.zeros(2))
    return before, etc.event_times


def _expected_schedule(calls: list[float], t0: float, T: float) -> list[float]:
    out = []
    k = 0
    while True:
        due = [c for c in calls if c >= t0 + k * T - 1e-12]
        if not due:
            return sorted(set(out))
        out.append(due[0])
        k += 1


@pytest.mark.parametrize("t0", [100.3, 0.7, 1.25, 0.3, -2.2])
def test_bug_runtime_periodic_schedule_is_anchored_at_the_first_call(t0):
    T, dt, n = 0.5, 0.01, 300
    _, ev = _runtime_events(sf.Periodic(T), t0, dt, n)
    calls = [t0 + i * dt for i in range(n)]
    np.testing.assert_allclose(ev, _expected_schedule(calls, t0, T), atol=1e-12)
    assert np.diff(ev).min() >= T - 1e-9


def test_bug_runtime_periodic_schedule_is_anchored_again_after_reset():
    T, dt, n, t0 = 0.5, 0.01, 400, 3.0
    before, ev = _runtime_events(sf.Periodic(T), t0, dt, n, reset_at=123)
    calls = [t0 + i * dt for i in range(n)]
    np.testing.assert_allclose(before, _expected_schedule(calls[:123], t0, T), atol=1e-12)
    np.testing.assert_allclose(ev, _expected_schedule(calls[123:], calls[123], T), atol=1e-12)


def test_bug_runtime_max_interval_cap_is_anchored_at_the_first_call():
    # a trigger that never fires on its own (its term stays positive: x' = 0) under a cap
    from safefilter.runtime import EventTriggeredController

    system = sf.ControlAffineSystem.from_expressions(
        f=["0", "0"], g=[["1", "0"], ["0", "1"]], states=["x", "y"], u_min=[-1, -1], u_max=[1, 1]
    )
    bar = sf.Barrier.from_expression("4 - x**2 - y**2", states=["x", "y"])
    issf = sf.ISSfConstants(alpha=sf.Linear(1.0), iota=sf.Linear(1.0), d=0.1, F=1.0)
    etc = EventTriggeredController(
        lambda x: np.zeros(2), sf.Strong(0.5, max_interval=0.5), system=system, barriers=bar,
        issf=issf,
    )  # fmt: skip
    t0, dt, n = 10.3, 0.01, 300
    calls = [t0 + i * dt for i in range(n)]
    for t in calls:
        etc.step(t, np.zeros(2))
    np.testing.assert_allclose(etc.event_times, _expected_schedule(calls, t0, 0.5), atol=1e-12)


# =====================================================================================
# BUG 3: a dip just before the end of a hold that ends at a landing (t_final, a schedule)
# =====================================================================================
#
# x' = (1, 0) held; the last step before a landing on t_final (or on a scheduled event)
# has its slope sample at 1 - delta, delta * h before the landing (2.5 ms on the step
# [1.111111, 5]). A minimum between that sample and the landing had the landing as the
# lowest sample with no right neighbour (the run ends there, or the next hold starts
# afresh at the event, with no step-boundary test): no refinement. A disk reaching 1e-8
# over the path 1 ms before t_final = 5 was reported safe (h_min = +9.9e-7), one 0.3 ms
# before the periodic event at t = 4 safe (h_min = +8e-8).


def _end_disk_run(cx: float, trigger, t_final: float, path: str, r: float = 0.5, eps=1e-8):
    system = _si()
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    disk = sf.Barrier.from_expression(
        f"(x - {cx!r})**2 + (y - {r - eps!r})**2 - {r!r}**2", states=["x", "y"]
    )
    return _run(system, nominal, trigger, [0.0, 0.0], t_final, disk, path)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize(
    "cx,period",
    [(4.999, 100.0), (4.9997, 100.0), (3.9997, 2.0), (3.999, 2.0), (1.9997, 2.0)],
)
def test_bug_grazing_dip_just_before_a_landing_is_unsafe(path, cx, period):
    r, eps = 0.5, 1e-8
    run = _end_disk_run(cx, sf.Periodic(period), 5.0, path, r, eps)
    assert run.status == "completed"
    np.testing.assert_allclose(run.event_times, np.arange(0.0, 5.0, period), atol=1e-12)
    true_min = (r - eps) ** 2 - r**2
    assert run.h_min == pytest.approx(true_min, abs=1e-12)
    assert run.h_min_t == pytest.approx(cx, abs=1e-6)
    assert run.safe is False
    half = math.sqrt(r**2 - (r - eps) ** 2)
    assert run.t_unsafe == pytest.approx(cx - half, abs=1e-9)
    assert run.time_unsafe == pytest.approx(2 * half, abs=1e-9)
    np.testing.assert_allclose(run.monitor_min_x[0], [run.h_min_t, 0.0], atol=1e-9)


@pytest.mark.parametrize("path", PATHS)
def test_a_barrier_falling_into_the_horizon_end_keeps_its_end_minimum(path):
    # no dip: h falls into t_final; the minimum is the end value (the end test refines
    # to the end itself and adds no negative stretch)
    r = 0.5
    run = _end_disk_run(6.0, sf.Periodic(100.0), 5.0, path, r, 0.0)
    assert run.safe is True and run.t_unsafe is None and run.time_unsafe == 0.0
    assert run.h_min == pytest.approx(1.0 - 0.0 - 0.0, abs=1e-12)  # (6 - 5)^2 + r^2 - r^2
    assert run.h_min_t == pytest.approx(5.0, abs=1e-12)


# =====================================================================================
# BUG 4: a local minimum between unevenly spaced samples was judged by its neighbours'
# difference alone
# =====================================================================================
#
# A discrete local minimum ``v`` between ``vl`` and ``vr`` is refined where it could dip
# below 0 (``v <= KAPPA var``) or below the running minimum (``v < min + var``), with
# ``var`` the larger difference to a neighbour. For a smooth dip the depth below ``v`` is
# at most about ``var`` when the two spacings are equal, but ``var rho / 4`` when one is
# ``rho`` times the other (a parabola through the three samples): after an event the
# samples are 0, the slope sample at ``delta`` and the event (rho ~ 500 on a hold of
# half the step), or the event just after a regular sample. x' = (1, 0) held, the strong
# trigger firing every 1 ms, h = min(disk 1, disk 2): disk 1 reaches +1e-7 at t = 10 ms
# (the running minimum), disk 2 reaches -1e-8 at t = 20.49 ms, mid-hold, where the
# samples are 2.3e-7 (start), 2.28e-7 (delta), 2.5e-7 (event): var = 2.2e-8, not
# refined. Reported safe with h_min = 1e-7.


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("t_final", [0.022, 0.03, 0.05])
def test_bug_dip_between_unevenly_spaced_samples_is_unsafe(path, t_final):
    tau, r = 1e-3, 0.5
    system = _si()
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    issf = sf.ISSfConstants(alpha=sf.Linear(1.0), iota=sf.Linear(0.05 / tau), d=0.1, F=1.0)
    c1, y1 = 10 * tau, math.sqrt(r * r + 1e-7)
    c2, y2 = 20.49 * tau, math.sqrt(r * r - 1e-8)
    bar = sf.Barrier.from_expression(
        f"min((x - {c1!r})**2 + (y - {y1!r})**2 - {r!r}**2,"
        f" (x - {c2!r})**2 + (y - {y2!r})**2 - {r!r}**2)",
        states=["x", "y"],
    )
    run = _run(system, nominal, sf.Strong(sigma=0.5), [0.0, 0.0], t_final, bar, path, issf=issf)
    np.testing.assert_allclose(np.diff(run.event_times), tau, rtol=1e-6)
    true_min = y2**2 - r**2  # -1e-8 at x = c2
    assert run.h_min == pytest.approx(true_min, abs=1e-12)
    assert run.h_min_t == pytest.approx(c2, abs=1e-6)
    assert run.safe is False
    half = math.sqrt(-true_min)
    assert run.t_unsafe == pytest.approx(c2 - half, abs=1e-9)
    assert run.time_unsafe == pytest.approx(2 * half, abs=1e-9)


def _disk_quadratic(disk, x, u):
    """``h(x + s u) = a s^2 + b s + c`` of a disk ``(cx, cy, r)``."""
    d = np.array([x[0] - disk[0], x[1] - disk[1]])
    return float(u @ u), float(2 * d @ u), float(d @ d - disk[2] ** 2)


@pytest.mark.parametrize("path", ["plain", "fast"])
def test_bug_cbf_qp_strong_run_h_min_matches_the_closed_form(path):
    # found by a random search (three disks, a CBF-QP, the strong trigger, 384 events): the
    # third disk's minimum, mid-hold at t = 6.3806, was between the samples at delta and
    # 1/K of a step cut 1 ms after 1/K (rho = 7.8): h_min 0.0390963 reported, 0.0390940 true
    disks = [
        (2.732013290720217, -0.10602462011173391, 0.4652418092758104),
        (0.9511737746680954, -0.08400376571860435, 0.28378166894503654),
        (2.8920640302800695, -0.2988009040022902, 0.41271761626794895),
    ]
    goal = np.array([4.1613057277056456, -0.14670099232748335])
    a, d, sigma = 3.271197758801921, 0.11902244197840355, 0.6407355279881425
    system = _si()
    bars = [
        sf.Barrier.from_expression(
            f"(x - {cx!r})**2 + (y - {cy!r})**2 - {r!r}**2", states=["x", "y"]
        )
        for cx, cy, r in disks
    ]
    ctrl = sf.CBFQPFilter(
        system, bars, nominal=lambda x: np.clip(goal - x, -1, 1), alpha=sf.Linear(a), margin=d,
        on_infeasible="relax",
    )  # fmt: skip
    issf = sf.ISSfConstants(alpha=sf.Linear(a), iota=sf.Linear(2 * 2**0.5 + 4), d=d, F=2**0.5)
    run = _run(system, ctrl, sf.Strong(sigma), [0.0, 0.0], 7.80092495923106, bars, path, issf=issf)
    assert run.status == "completed"
    ends = np.append(run.event_times[1:], run.t_end)
    ref = [math.inf] * 3
    for t0, t1, x, u in zip(run.event_times, ends, run.event_states, run.inputs):
        S = t1 - t0
        for j, disk in enumerate(disks):
            qa, qb, qc = _disk_quadratic(disk, x, u)
            cand = [0.0, S] + ([-qb / (2 * qa)] if qa > 0 and 0 < -qb / (2 * qa) < S else [])
            ref[j] = min(ref[j], *(qa * s * s + qb * s + qc for s in cand))
    np.testing.assert_allclose(run.h_min_each, ref, rtol=0, atol=1e-10)


# =====================================================================================
# a random family: a grazing disk anywhere on a held straight line, near the landings
# =====================================================================================

hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies


@hypothesis.settings(max_examples=40, deadline=None, derandomize=True)
@hypothesis.given(
    speed=st.floats(0.1, 10.0),
    t_final=st.floats(0.5, 30.0),
    period=st.sampled_from([0.7, 2.0, 1e3]),
    where=st.one_of(st.floats(0.0, 1.0), st.floats(-3e-3, 0.0)),
    r=st.floats(1e-3, 1.0),
    eps=st.floats(1e-10, 1e-6),
    path=st.sampled_from(["plain", "fast"]),
)
def test_grazing_disk_on_a_held_line_matches_the_closed_form(
    speed, t_final, period, where, r, eps, path
):
    # the dip at a fraction of the horizon, or within 3 ms before a landing (the end of a
    # period or the horizon); the closest approach is (r - eps)^2 - r^2 at t = t_c
    if where < 0:
        ends = [k * period for k in range(1, int(t_final / period) + 1)] + [t_final]
        t_c = ends[int(-where * 1e6) % len(ends)] + where
    else:
        t_c = where * t_final
    hypothesis.assume(0.0 < t_c < t_final)
    system = sf.ControlAffineSystem.from_expressions(
        f=["0", "0"], g=[["1", "0"], ["0", "1"]], states=["x", "y"]
    )  # (no input bounds: the nominal speed is held as it is)
    nominal = sf.NominalController(system, VectorExpression([repr(speed), "0"], ("x", "y")))
    disk = sf.Barrier.from_expression(
        f"(x - {speed * t_c!r})**2 + (y - {r - eps!r})**2 - {r!r}**2", states=["x", "y"]
    )
    run = _run(system, nominal, sf.Periodic(period), [0.0, 0.0], t_final, disk, path)
    true_min = (r - eps) ** 2 - r**2
    assert run.status == "completed"
    assert run.h_min == pytest.approx(true_min, abs=1e-12)
    assert run.safe is (true_min >= -1e-9)

"""Review session 6: held-out inputs against closed-form references.

The single integrator ``x' = u`` with a held input moves on straight lines, so every
disk barrier ``|x - c|^2 - r^2`` is a quadratic in time on each hold interval and a
half-plane a linear function: the minimum, the first time below 0 and the time spent
outside are then closed-form (:func:`closed_form`), on the run's own event record. Each
verdict of :func:`safefilter.simulate` (plain, fast and compiled paths) is compared with it.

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


# =====================================================================================
# the closed-form reference
# =====================================================================================


def _quad(kind: str, p, x, u) -> tuple[float, float, float]:
    """``h(x + s u) = a s^2 + b s + c`` of a disk ``(cx, cy, r)`` or half-plane ``(nx, ny, o)``."""
    if kind == "disk":
        d = np.array([x[0] - p[0], x[1] - p[1]])
        return float(u @ u), float(2 * d @ u), float(d @ d - p[2] ** 2)
    n = np.array([p[0], p[1]])
    return 0.0, float(-n @ u), float(p[2] - n @ x)


def _roots(a: float, b: float, c: float, S: float) -> list[float]:
    if a == 0:
        rs = [] if b == 0 else [-c / b]
    else:
        D = b * b - 4 * a * c
        rs = [] if D < 0 else [(-b - math.sqrt(D)) / (2 * a), (-b + math.sqrt(D)) / (2 * a)]
    return sorted(r for r in rs if 0 < r < S)


def closed_form(bars, x0, event_times, inputs, t_end) -> dict:
    """Minimum of each barrier, first time below 0 and time outside, on the held flow."""
    x = np.asarray(x0, float)
    T = np.asarray(event_times, float)
    U = np.asarray(inputs, float).reshape(len(T), -1)
    h_min = np.full(len(bars), np.inf)
    t_unsafe, time_unsafe = None, 0.0
    for i, t0 in enumerate(T):
        t1 = T[i + 1] if i + 1 < len(T) else t_end
        S, u = t1 - t0, U[i]
        if S <= 0:
            continue
        quads = [_quad(k, p, x, u) for k, p in bars]
        cuts = {0.0, S}
        for j, (a, b, c) in enumerate(quads):
            cand = [0.0, S] + ([-b / (2 * a)] if a > 0 and 0 < -b / (2 * a) < S else [])
            h_min[j] = min(h_min[j], *(a * s * s + b * s + c for s in cand))
            cuts.update(_roots(a, b, c, S))
        cuts = sorted(cuts)
        for sa, sb in zip(cuts, cuts[1:]):
            sm = 0.5 * (sa + sb)
            if min(a * sm * sm + b * sm + c for a, b, c in quads) < 0:
                time_unsafe += sb - sa
                if t_unsafe is None:
                    t_unsafe = t0 + sa
        x = x + S * u
    return {
        "h_min_each": h_min,
        "h_min": float(h_min.min()),
        "t_unsafe": t_unsafe,
        "time_unsafe": time_unsafe,
    }


def _expr(kind: str, p) -> str:
    if kind == "disk":
        return f"(x - ({p[0]!r}))**2 + (y - ({p[1]!r}))**2 - ({p[2]!r})**2"
    return f"({p[2]!r}) - ({p[0]!r})*x - ({p[1]!r})*y"


def _si():
    return sf.ControlAffineSystem.from_expressions(
        f=["0", "0"], g=[["1", "0"], ["0", "1"]], states=["x", "y"], u_min=[-1, -1], u_max=[1, 1]
    )


def _kw(path: str) -> dict:
    if path == "compiled":
        pytest.importorskip("numba")
        return {"compiled": True}
    return {"fast": path == "fast"}


def _check(run, bars, x0, *, tol=1e-9):
    """The run's minima and verdicts against the closed form on its own event record."""
    ref = closed_form(bars, x0, run.event_times, run.inputs, run.t_end)
    np.testing.assert_allclose(run.h_min_each, ref["h_min_each"], rtol=0, atol=tol)
    if ref["h_min"] < -1e-9 - tol:
        assert run.safe is False, (run.status, run.h_min, ref["h_min"])
    elif run.status == "completed" and ref["h_min"] > -1e-9 + tol:
        assert run.safe is True, (run.h_min, ref["h_min"])
    if ref["t_unsafe"] is None:
        assert run.t_unsafe is None
    else:
        assert run.t_unsafe == pytest.approx(ref["t_unsafe"], abs=1e-9)
        assert run.time_unsafe == pytest.approx(ref["time_unsafe"], abs=1e-9)
    return ref


# =====================================================================================
# BUG 1: a dip just after an event, in a hold shorter than the integrator's step
# =====================================================================================
#
# x' = (1, 0) held, the strong trigger with beta = alpha (term sigma d - L |e|): events
# every tau = sigma d / L = 1 ms along y = 0. After each event the integrator's step is
# ten times the flow's last step (the held flow is exact), and the step's slope sample
# at theta = delta is a thousandth of the *step*: as far from the event as the next
# event, or past it. A barrier minimum 0.3 ms after an event (with the barrier lower
# there than at the next event) was then between two samples that increase: no discrete
# local minimum, no refinement. A disk reaching 1e-8 over the path was reported safe
# (h_min = +8e-8 at the event); a disk of radius 0.2 mm crossed there was never seen.

_TAU = 1e-3


def _after_event_run(cx: float, r: float, cy: float, *, scaled: bool, path: str):
    system = _si()
    expr = f"((x - {cx!r})**2 + (y - {cy!r})**2 - {r!r}**2)" + (f"/{r!r}**2" if scaled else "")
    disk = sf.Barrier.from_expression(expr, states=["x", "y"])
    issf = sf.ISSfConstants(alpha=sf.Linear(1.0), iota=sf.Linear(0.05 / _TAU), d=0.1, F=1.0)
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = sf.simulate(
            system,
            nominal,
            sf.Strong(sigma=0.5),
            x0=[0.0, 0.0],
            t_final=1.0,
            barriers=disk,
            issf=issf,
            **_kw(path),
        )
    assert run.path == path
    np.testing.assert_allclose(np.diff(run.event_times), _TAU, rtol=1e-6)
    return run


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("k", [5, 20, 100])
def test_bug_grazing_dip_just_after_an_event_is_unsafe(path, k):
    r, eps = 0.5, 1e-8
    cx = (k + 0.3) * _TAU
    run = _after_event_run(cx, r, r - eps, scaled=False, path=path)
    true_min = (r - eps) ** 2 - r**2  # -1e-8, at t = cx
    assert run.h_min == pytest.approx(true_min, abs=1e-12)
    assert run.h_min_t == pytest.approx(cx, abs=1e-7)  # (a flat minimum: ~sqrt(eps))
    assert run.safe is False
    _check(run, [("disk", (cx, r - eps, r))], [0.0, 0.0], tol=1e-12)


@pytest.mark.parametrize("path", PATHS)
def test_bug_small_disk_crossed_just_after_an_event_is_unsafe(path):
    # radius 0.2 mm, centred on the path 0.4 ms after the event at t = 0.02: inside
    # the hold [0.02, 0.021] from t = 0.0202 to 0.0206 (h = -1 at its centre)
    cx, r = 0.0204, 2e-4
    run = _after_event_run(cx, r, 0.0, scaled=True, path=path)
    assert run.safe is False
    assert run.h_min == pytest.approx(-1.0, abs=1e-9)
    assert run.t_unsafe == pytest.approx(cx - r, abs=1e-9)
    assert run.time_unsafe == pytest.approx(2 * r, abs=1e-9)


# =====================================================================================
# BUG 2: a long, fast step was sampled at most MAX_SAMPLES times (spacing >> ell)
# =====================================================================================
#
# The monitor promises samples about ``ell`` apart in state space "however large the
# integrator's step is". A held flow that is exactly linear makes every step ten times
# the last, up to the whole horizon; the number of parts of a step was clipped at
# MAX_SAMPLES = 2048, so a step covering 1000 units of state (a clock at speed 50 for
# 20 s) was sampled every 0.49 units instead of every 0.01. A barrier that is flat
# except for a narrow dip (no discrete local minimum among the samples) was then
# missed although the dip is four resolutions wide, and the oscillating barrier of
# review 5 lost 40% of its peaks in ``time_unsafe``.


def _clock_run(h: str, speed: float, path: str, t_final: float = 20.0):
    system = sf.ControlAffineSystem.from_expressions(
        f=["0", repr(speed)], g=[["1"], ["0"]], states=["x", "z"]
    )
    bar = sf.Barrier.from_expression(h, states=["x", "z"])
    nominal = sf.NominalController(system, VectorExpression(["0"], ("x", "z")))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = sf.simulate(
            system,
            nominal,
            sf.Periodic(1000.0),
            x0=[1.0, 0.0],
            t_final=t_final,
            barriers=bar,
            **_kw(path),
        )
    assert run.path == path and run.solves == 1 and run.status == "completed"
    return run


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("z0", [537.3, 537.36, 537.42])
def test_bug_narrow_dip_on_a_long_fast_step_is_unsafe(path, z0):
    # h = 1 - 1.5 exp(-((z - z0) / 0.02)^2): -0.5 at z = z0, below 0 for
    # |z - z0| < 0.02 sqrt(ln 1.5) = 0.0127 (2.5 resolutions wide), 1 elsewhere
    run = _clock_run(f"x - 1.5*exp(-((z - {z0!r})/0.02)**2)", 50.0, path)
    assert run.safe is False
    assert run.h_min == pytest.approx(-0.5, abs=1e-9)
    assert run.h_min_t == pytest.approx(z0 / 50.0, abs=1e-8)
    half = 0.02 * math.sqrt(math.log(1.5)) / 50.0
    assert run.t_unsafe == pytest.approx(z0 / 50.0 - half, abs=1e-9)
    assert run.time_unsafe == pytest.approx(2 * half, rel=1e-6)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("speed", [10.0, 50.0])
def test_bug_fast_oscillating_barrier_counts_every_peak(path, speed):
    # review 5's h = x - 1.00001 sin(30 z), with the clock 10 and 50 times faster
    run = _clock_run("x - 1.00001*sin(30*z)", speed, path)
    zf = 20.0 * speed
    n_peaks = int((zf * 30 - math.pi / 2) // (2 * math.pi)) + 1
    width = 2 * math.acos(1 / 1.00001) / 30 / speed
    assert run.safe is False
    assert run.h_min == pytest.approx(-1e-5, abs=1e-9)
    assert run.time_unsafe == pytest.approx(n_peaks * width, rel=1e-6)


# =====================================================================================
# BUG 3: a barrier undefined past the end of a step hid the violation before it
# =====================================================================================
#
# x' = (1, 0) held, h = sqrt(1 - x) - 0.5: below 0 from t = 0.75, undefined (NaN) from
# t = 1. The integrator's step from t = 0.111 reached past t = 1; one monitor sample there
# was NaN and the run ended as non_finite at the step's *start*, t = 0.111, with
# h_min = 0.44 and the verdict unknown. The violation at t = 0.75 had been reached.
# Now a step with a non-finite sample is halved towards the first undefined point.


@pytest.mark.parametrize("path", PATHS)
def test_bug_violation_before_a_barrier_becomes_undefined_is_unsafe(path):
    system = _si()
    bars = [
        sf.Barrier.from_expression("2 - y", states=["x", "y"]),
        sf.Barrier.from_expression("sqrt(1 - x) - 0.5", states=["x", "y"]),
    ]
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = sf.simulate(
            system,
            nominal,
            sf.Periodic(10.0),
            x0=[0.0, 0.0],
            t_final=3.0,
            barriers=bars,
            **_kw(path),
        )
    assert run.status == "non_finite"
    assert run.t_end == pytest.approx(1.0, abs=1e-6)
    assert run.safe is False and run.guarantee_met is None
    assert run.t_unsafe == pytest.approx(0.75, abs=1e-9)
    assert run.time_unsafe == pytest.approx(run.t_end - 0.75, abs=1e-9)
    assert run.h_min == pytest.approx(math.sqrt(1 - run.t_end) - 0.5, abs=1e-9)
    assert run.h_min_barrier == "h_1" or run.h_min_barrier == run.barrier_names[1]


@pytest.mark.parametrize("path", PATHS)
def test_barrier_undefined_without_a_violation_is_unknown_at_the_edge(path):
    system = _si()
    bar = sf.Barrier.from_expression("sqrt(1 - x) + 0.5", states=["x", "y"])
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = sf.simulate(
            system,
            nominal,
            sf.Periodic(10.0),
            x0=[0.0, 0.0],
            t_final=3.0,
            barriers=bar,
            **_kw(path),
        )
    assert run.status == "non_finite" and run.safe is None and run.t_unsafe is None
    assert run.t_end == pytest.approx(1.0, abs=1e-6)
    assert run.h_min == pytest.approx(0.5, abs=1e-5)


# =====================================================================================
# BUG 4: the runtime's h_min of a high-order barrier was the composite, not h
# =====================================================================================
#
# EventTriggeredController.h_min watched ``self.barriers``: for a relative-degree-2
# barrier that is the composite psi_1 = -v + 0.5 (1 - p) the QP constrains, while the
# set kept safe (and the simulator's h_min) is h = 1 - p. From p = 1.2, v = -1 (outside
# the limit, moving back in) it reported h_min = 0.9 > 0: the violation h = -0.2 unseen.


def _hocbf_loop(trigger, x0, n=4000, dt=1e-3):
    from safefilter.runtime import EventTriggeredController

    system = sf.ControlAffineSystem.from_expressions(
        f=["v", "0"], g=[["0"], ["1"]], states=["p", "v"], u_min=[-1], u_max=[1]
    )
    limit = sf.Barrier.high_order("1 - p", system, relative_degree=2, alpha_chain=[sf.Linear(0.5)])
    k = sf.CBFQPFilter(
        system,
        limit,
        nominal=lambda x: np.array([-(x[0] - 2) - 1.5 * x[1]]),
        alpha=sf.Linear(1.0),
        margin=0.1,
        on_infeasible="relax",
    )
    issf = sf.ISSfConstants(alpha=sf.Linear(1.0), iota=sf.Linear(1.6181), d=0.1, F=2.2361)
    etc = EventTriggeredController(k, trigger, issf=issf)
    x = np.asarray(x0, float)
    hs = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i in range(n):
            u = etc.step(i * dt, x)
            hs.append(1 - x[0])
            x = x + dt * np.array([x[1], u[0]])
    return etc, min(hs)


@pytest.mark.parametrize("x0", [[1.2, -1.0], [0.0, 0.0]])
@pytest.mark.parametrize("trigger", [sf.Periodic(0.5), sf.Strong(0.5)], ids=["periodic", "strong"])
def test_bug_runtime_h_min_of_a_high_order_barrier_is_about_h(trigger, x0):
    etc, true_min = _hocbf_loop(trigger, x0)
    assert etc.h_min == pytest.approx(true_min, abs=1e-12)
    assert etc.h_min_each == [pytest.approx(true_min, abs=1e-12)]
    if x0[0] > 1:
        assert etc.h_min < 0


# =====================================================================================
# BUG 5: a dip at a step boundary (no event there) on a long step
# =====================================================================================
#
# The held flow x' = (1, 0) is exact, so the integrator's steps grow tenfold: 1e-6,
# 1e-5, ..., ending at t = 1.111111 and 11.11111 (step boundaries, not events). On a
# step of K parts the slope samples are delta = min(1e-3, 0.25 / K) of the step from
# its ends: 2.5 ms of motion on the step [11.1, 20]. A barrier minimum within about
# 1 ms of such a boundary had the boundary as the lowest sample, with its neighbours
# in two different steps: no discrete local minimum, no refinement. A disk reaching
# 1e-8 over the path was reported safe (h_min = +9.9e-7 at the boundary).


def _boundaries() -> list[float]:
    system = _si()
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    far = sf.Barrier.from_expression("(x - 100)**2 + y**2 - 1", states=["x", "y"])
    run = sf.simulate(
        system, nominal, sf.Periodic(100.0), x0=[0, 0], t_final=20.0, barriers=far, fast=False
    )
    h0 = float(run.t[1])  # the first step (one part: no stored samples inside)
    cands = [h0 * (10**k - 1) / 9 for k in range(2, 9)]
    got = [b for b in cands if 1.0 < b < 19.0 and np.min(np.abs(run.t - b)) < 1e-9]
    assert got, "the held flow's steps no longer grow tenfold: pick other boundaries"
    return got


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("offset", [3e-4, 1e-3, -3e-4, -1e-3])
def test_bug_grazing_dip_at_a_step_boundary_is_unsafe(path, offset):
    r, eps = 0.5, 1e-8
    system = _si()
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    for b in _boundaries():
        cx = float(b + offset)
        disk = sf.Barrier.from_expression(
            f"(x - {cx!r})**2 + (y - {r - eps!r})**2 - {r!r}**2", states=["x", "y"]
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run = sf.simulate(
                system,
                nominal,
                sf.Periodic(100.0),
                x0=[0.0, 0.0],
                t_final=20.0,
                barriers=disk,
                **_kw(path),
            )
        assert run.path == path
        true_min = (r - eps) ** 2 - r**2
        assert run.h_min == pytest.approx(true_min, abs=1e-12), (b, offset)
        assert run.safe is False
        assert run.t_unsafe is not None and run.time_unsafe > 0


@pytest.mark.parametrize("fast", [None, False])
def test_a_short_last_step_does_not_extrapolate_the_step_boundary_test(fast):
    """The step-boundary test (the last step's slope sample as the start's left neighbour)
    on a short step after a long one extrapolated the short step's interpolant a whole
    step back: the sampled-data tutorial's run reported ``h`` = -2.2 (fast) / -6.9 (plain)
    at t = 9.99999, on a room the straight-line replay never leaves (h_min 0.1958)."""
    import safefilter as sf

    system = sf.ControlAffineSystem.from_expressions(
        ["0", "0"], [["1", "0"], ["0", "1"]], ["x1", "x2"], u_min=[-1, -1], u_max=[1, 1]
    )
    room = sf.Barrier.from_expression("4 - x1**2 - x2**2", states=["x1", "x2"], name="room")
    goal = np.array([3.0, 0.0])
    k = sf.CBFQPFilter(
        system, room, nominal=lambda x: np.clip(goal - x, -1, 1), alpha=sf.Linear(1.0),
        margin=0.2,
    )  # fmt: skip
    issf = sf.ISSfConstants(alpha=sf.Linear(1.0), iota=sf.Linear(2 * 2**0.5 + 4), d=0.2, F=2**0.5)
    trig = sf.Direct(0.5, lipschitz=2 * 2**0.5 + 4, sample_period=0.01)
    run = sf.simulate(system, k, trig, x0=[-1.0, 0.5], t_final=10.0, issf=issf, fast=fast)
    # the replay: x' = u_i held on straight lines; 4 - |x|^2 is concave along a line, so
    # its minimum over a hold is at one of the hold's ends
    ends = np.append(run.event_times[1:], 10.0)
    ref = min(
        4.0 - float(np.sum((x + u * s) ** 2))
        for t0, t1, u, x in zip(run.event_times, ends, run.inputs, run.event_states)
        for s in (0.0, t1 - t0)
    )
    assert run.status == "completed" and run.safe is True
    assert run.t_unsafe is None
    assert float(np.min(run.monitor_min)) == pytest.approx(ref, abs=1e-9)

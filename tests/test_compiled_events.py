"""Events handled inside the compiled segment (a nominal controller written as expressions).

With ``compiled=True``, a :class:`~safefilter.filter.NominalController` whose nominal is an
expression, under a trigger that only watches (naive, strong, superset, direct) or a plain
periodic schedule, has its events handled in the segment itself (``segment._event``,
``segment._on_schedule``): the input from the compiled controller, the event recorded, the
trigger reset (the schedule's next time). What the driver decides (the end of
the horizon, the event budget, a zero-length interval, a non-finite input) goes back to
Python. Every test compares with the Python fast path field by field
(``tests/test_compiled.py``'s ``assert_same_run``) and checks that the segment handled
the events (few segment calls for thousands of events).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from test_compiled import _spy_segments, assert_same_run, needs_numba

from safefilter import ControlAffineSystem
from safefilter.bench import paper_naive
from safefilter.class_k import Linear
from safefilter.expressions import MatrixExpression, VectorExpression
from safefilter.filter import CBFQPFilter, NominalController
from safefilter.issf import ISSfConstants
from safefilter.simulate import compiled, simulate
from safefilter.simulate.driver import STALL_COUNT
from safefilter.triggers import Direct, Naive, Periodic, Strong

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
PAPER_ISSF = ISSfConstants(alpha=Linear(1.0), iota=Linear(16.0), d=0.0, F=3.61)
NAMES = ("x1", "x2")


@pytest.fixture(scope="module")
def naive():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return paper_naive(6.769)


def _paper(nominal: str = "(1 - x1**2 - x2**2)/2", box: float | None = None):
    """The paper's counterexample system, its barrier, and a nominal controller."""
    system = ControlAffineSystem(
        VectorExpression(["x2", "-x1"], NAMES),
        MatrixExpression([["x1"], ["x2"]], NAMES),
        2,
        1,
        u_min=None if box is None else [-box],
        u_max=None if box is None else [box],
        state_names=NAMES,
    )
    ctrl = NominalController(system, VectorExpression([nominal], NAMES))
    from safefilter.barriers import Barrier

    bar = Barrier.from_expression("1 - x1**2 - x2**2", NAMES)
    return system, ctrl, bar


def _both(system, ctrl, trig, bar, issf=PAPER_ISSF, t_final=6.769, **kw):
    a = simulate(system, ctrl, trig, [0.5, 0.0], t_final, barriers=[bar], issf=issf, **kw)
    b = simulate(
        system, ctrl, trig, [0.5, 0.0], t_final, barriers=[bar], issf=issf, compiled=True, **kw
    )
    return a, b


@needs_numba
def test_paper_naive_events_are_handled_in_the_segment(monkeypatch, naive):
    calls = _spy_segments(monkeypatch)
    a, b = naive.run(), naive.run(compiled=True)
    assert_same_run(a, b)
    assert b.solves == 9521
    # one call per full event buffer, and the last
    assert len(calls) <= b.solves // compiled._EV_CAP + 2, calls
    assert [code for code, _ in calls].count("FULL") == 0


@needs_numba
def test_a_small_event_buffer_is_drained_and_resumed(monkeypatch, naive):
    monkeypatch.setattr(compiled, "_EV_CAP", 64)
    calls = _spy_segments(monkeypatch)
    a, b = naive.run(), naive.run(compiled=True)
    assert_same_run(a, b)
    # the buffer fills every 64 events: that event goes to Python, then the segment resumes
    assert b.solves // 65 <= len(calls) <= b.solves // 64 + 2


@needs_numba
@pytest.mark.parametrize("budget", [2, 4097, 5000])
def test_the_event_budget_is_the_drivers(naive, budget):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, b = naive.run(max_events=budget), naive.run(max_events=budget, compiled=True)
    assert b.status == "max_events" and b.solves == budget
    assert_same_run(a, b)


@needs_numba
def test_zero_length_intervals_go_to_python_and_the_run_stalls(monkeypatch):
    """Direct trigger, d = 0.2, on the paper's system: the events pile up at t = 1.6287
    until two have the same float time; the segment hands that one over (a zero-length
    interval is the driver's to count) and the run ends 'stalled' as on the Python path."""
    system, ctrl, bar = _paper()
    issf = ISSfConstants(alpha=Linear(1.0), iota=Linear(16.0), d=0.2, F=3.61)
    calls = _spy_segments(monkeypatch)
    a, b = _both(system, ctrl, Direct(0.5), bar, issf=issf)
    assert b.status == "stalled" and b.t_end > 1.0 and b.solves > 50
    assert_same_run(a, b)
    # the events before were handled in the segment: it hands over only the zero-length
    # intervals at the pile-up's end (at most STALL_COUNT of them, then the run stalls)
    assert len(calls) <= 1 + STALL_COUNT < b.solves


@needs_numba
def test_a_reset_on_the_trigger_boundary_goes_to_python(monkeypatch):
    """x' = u, h = x, k(x) = x - 2, direct trigger (term u_i + x - (1 - sigma) d): from
    x0 = 1.5 the term falls to 0 at x = 0.6 (t = 1.8), where the new input -1.4 puts the
    term at -0.9: the segment records that event and returns BOUNDARY; Python fires at
    once and the run stalls, as on the Python path."""
    names = ("x",)
    system = ControlAffineSystem(
        VectorExpression(["0"], names), MatrixExpression([["1"]], names), 1, 1,
        state_names=names,
    )  # fmt: skip
    ctrl = NominalController(system, VectorExpression(["x - 2"], names))
    from safefilter.barriers import Barrier

    bar = Barrier.from_expression("x", names)
    issf = ISSfConstants(alpha=Linear(1.0), iota=Linear(1.0), d=0.2, F=2.0)
    calls = _spy_segments(monkeypatch)
    kw = dict(barriers=[bar], issf=issf)
    a = simulate(system, ctrl, Direct(0.5), [1.5], 4.0, **kw)
    b = simulate(system, ctrl, Direct(0.5), [1.5], 4.0, compiled=True, **kw)
    assert b.status == "stalled"
    assert b.event_times[1] == pytest.approx(1.8, abs=1e-9)
    assert np.all(b.event_times[1:] == b.event_times[1])
    assert_same_run(a, b)
    assert [code for code, _ in calls][0] == "BOUNDARY"


@needs_numba
def test_the_input_box_is_applied_as_clip(monkeypatch):
    system, ctrl, bar = _paper(box=0.1)  # h / 2 is up to 0.375: the bound is active
    calls = _spy_segments(monkeypatch)
    a, b = _both(system, ctrl, Naive(0.5), bar)
    assert_same_run(a, b)
    assert np.max(b.inputs) == 0.1 and np.min(b.inputs) < 0.1
    assert len(calls) < b.solves / 10


@needs_numba
def test_a_non_finite_input_in_the_segment_is_reported_by_python():
    """log of a negative number: NaN in the segment, the Python controller says non_finite."""
    system, ctrl, bar = _paper(nominal="log(x1 + 0.3)/10 + 0.2")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        a, b = _both(system, ctrl, Naive(0.5), bar)
    assert b.status == "non_finite" and "nominal controller" in b.message
    assert_same_run(a, b)


@needs_numba
@pytest.mark.parametrize("trig", [Strong(0.5), Naive(0.5)], ids=["strong", "naive"])
def test_other_watching_triggers(trig):
    system, ctrl, bar = _paper()
    issf = ISSfConstants(alpha=Linear(1.0), iota=Linear(16.0), d=0.05, F=3.61)
    a, b = _both(system, ctrl, trig, bar, issf=issf)
    assert_same_run(a, b)


@needs_numba
def test_where_the_segment_keeps_events_in_python():
    """A CBF-QP, a callable nominal, a trigger with a second schedule: events stay in Python."""
    system, ctrl, bar = _paper()
    filt = CBFQPFilter(system, [bar], VectorExpression(["(1 - x1**2 - x2**2)/2"], NAMES))
    made = []
    real = compiled.CompiledKernel.__init__

    def spy(self, *args, **kw):
        real(self, *args, **kw)
        made.append(self.events)

    cases = [
        (filt, Naive(0.5)),
        (NominalController(system, lambda x: np.array([0.5 * (1 - x @ x)])), Naive(0.5)),
        (filt, Periodic(0.01)),
        (ctrl, Naive(0.5, max_interval=0.05)),
        (ctrl, Periodic(0.01, max_interval=0.005)),
    ]
    for c, trig in cases:
        made.clear()
        compiled.CompiledKernel.__init__ = spy
        try:
            a, b = _both(system, c, trig, bar, t_final=2.0)
        finally:
            compiled.CompiledKernel.__init__ = real
        if b.path == "compiled":
            assert made == [False], (c, trig)
        assert_same_run(a, b, path_b=b.path)


@needs_numba
@pytest.mark.parametrize(
    "name, label",
    [
        ("unicycle.yaml", "direct-capped"),
        ("unicycle.yaml", "strong"),
        ("acc.yaml", "strong"),
        ("single_integrator_obstacles.yaml", "strong"),
        ("paper_counterexample.yaml", "superset"),
        ("paper_asymmetric_beta.yaml", "superset-beta2"),  # an asymmetric beta, inlined
        ("paper_asymmetric_beta.yaml", "superset-fig2"),
    ],
)
def test_shipped_configs_compiled_as_on_the_fast_path(name, label):
    from safefilter.experiment.build import build_experiment
    from safefilter.experiment.config import load_config

    built = build_experiment(load_config(CONFIGS / name))
    trig = next(t for t in built.triggers if t.label == label)
    region, rn = built.region
    kw = dict(
        barriers=built.barriers, issf=built.issf, region=region, region_name=rn,
        **built.sim_options,
    )  # fmt: skip
    a = simulate(built.system, built.controller, trig, built.x0, built.t_final, **kw)
    b = simulate(built.system, built.controller, trig, built.x0, built.t_final, compiled=True, **kw)
    assert_same_run(a, b)


@needs_numba
@pytest.mark.parametrize(
    "period, t_final",
    [(1e-3, 6.769), (0.3, 6.769), (0.0043287, 6.769), (0.25, 5.0), (0.1, 0.95)],
    ids=["1e-3", "0.3", "miet", "ends-on-schedule", "ten-periods-short"],
)
def test_periodic_schedules_are_kept_in_the_segment(monkeypatch, naive, period, t_final):
    """The schedule counted in the segment as _PeriodicMonitor.reset counts it: the same
    event times (k T from the anchor), the same run; the last scheduled time at t_final
    (5.0 = 20 x 0.25) goes to Python, which ends the run there."""
    from safefilter.bench import Scenario

    sc = Scenario(
        "per", naive.system, naive.controller, Periodic(period), naive.barriers, naive.issf,
        naive.x0, t_final,
    )  # fmt: skip
    calls = _spy_segments(monkeypatch)
    a, b = sc.run(), sc.run(compiled=True)
    assert_same_run(a, b)
    k = np.arange(b.solves)
    np.testing.assert_allclose(b.event_times, k * period, rtol=0, atol=1e-12 * t_final)
    assert len(calls) <= b.solves // compiled._EV_CAP + 2, calls


@needs_numba
def test_periodic_budget_and_a_monitor_synced_after_the_segment(naive):
    from safefilter.bench import Scenario

    sc = Scenario(
        "per", naive.system, naive.controller, Periodic(1e-3), naive.barriers, naive.issf,
        naive.x0, 6.769,
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, b = sc.run(max_events=5000), sc.run(max_events=5000, compiled=True)
    assert b.status == "max_events" and b.solves == 5000
    assert_same_run(a, b)


@needs_numba
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # (x1**-2 at x1 = 0: the eager check)
@pytest.mark.parametrize("power", ["x1**3", "x1**5", "(x1 + x2)**2", "x1**-2 + x1"])
def test_integer_powers_in_the_dynamics_and_the_nominal_agree(power):
    """CPython's ** calls pow(), numba multiplies: the printed code writes integer powers
    so that both compute the same float (b*b, or math.pow), in f and in the nominal."""
    system = ControlAffineSystem(
        VectorExpression(["x2", f"-0.5*({power})"], NAMES),
        MatrixExpression([["x1"], ["x2"]], NAMES),
        2, 1, state_names=NAMES,
    )  # fmt: skip
    ctrl = NominalController(
        system, VectorExpression([f"(1 - x1**2 - x2**2)**3/2 + 0.01*({power})"], NAMES)
    )
    from safefilter.barriers import Barrier

    bar = Barrier.from_expression("1 - x1**2 - x2**2", NAMES)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, b = _both(system, ctrl, Naive(0.5), bar, t_final=4.0)
    assert b.solves >= 5
    assert_same_run(a, b)


@needs_numba
def test_a_solve_set_on_the_instance_keeps_the_events_in_python():
    system, ctrl, bar = _paper()
    calls = []
    real = ctrl.solve

    def spy(x, u_prev=None):
        calls.append(1)
        return real(x, u_prev)

    ctrl.solve = spy
    b = simulate(
        system, ctrl, Naive(0.5), [0.5, 0.0], 1.0, barriers=[bar], issf=PAPER_ISSF, compiled=True
    )
    assert b.path == "compiled" and len(calls) == b.solves > 10

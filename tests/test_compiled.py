"""The compiled kernel (``simulate(..., compiled=True)``) against the Python fast path.

The compiled segment (``safefilter/simulate/segment.py``) is a line-by-line port, for numba, of the Python per-step loop
(the stepping branch of ``driver._loop``, ``monitor.scan_step`` with its root finder and
bounded minimiser, ``driver._note_step``). Nothing ties the two together but these
tests: a change made to one side and not the other shows up here as a difference in
the run's record.

Each compiled run is compared with the same run on the Python fast path
(``compiled=False``, the default) on everything the result reports: the path, status
and message, the event times (to 1e-12 relative; in practice bitwise equal), the held
inputs and event states, the verdicts (``safe``, ``guarantee_met``, ``verdict_reason``),
the monitor's continuous minima with their times and states, the first violation and
the time spent unsafe, the step counts (accepted, rejected), the monitor's sample and
refinement counts, the stored trajectory and the audit of the assumptions. The step and
sample counts are the sharpest of these: a port that took one sample or one step more
than the Python path differs there even when the events agree.

Cases: the paper's naive run (thousands of events); runs ending early (event budget,
step budget, divergence); the trajectory buffer filling mid-segment (``_TRAJ_CAP``
shrunk); a straight pass through a small disk (one long segment, periodic trigger);
direct triggers among several disks (also monitored coarsely, where the scan's
``KAPPA`` rule for refining near-zero local minima decides events); an ``any_of`` of
two strong triggers over three barriers (steps sampled in chunks); a shipped HOCBF
config through the experiment builder; barriers that become non-finite mid-run (the
compiled request reruns on the Python path and must end as the Python run does); and
the fallbacks (numba missing, no expression form), which run without numba.

Each distinct closed loop costs one numba compile (cached on disk under
``SAFEFILTER_CACHE_DIR``), so the cases reuse a few closed loops.
"""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

import safefilter.simulate.driver as driver
from safefilter import Barrier, CBFQPFilter, ControlAffineSystem
from safefilter.bench import paper_naive, single_integrator
from safefilter.class_k import Linear
from safefilter.errors import CompiledFallbackWarning
from safefilter.expressions import MatrixExpression, ScalarExpression, VectorExpression
from safefilter.issf import ISSfConstants
from safefilter.simulate import compiled, simulate
from safefilter.triggers import AnyOf, Direct, Periodic, Strong

needs_numba = pytest.mark.skipif(
    not compiled.available()[0], reason="the compiled kernel needs numba"
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
NAMES = ["p1", "p2"]
RTOL = 1e-12
ATOL = 1e-14


# --------------------------------------------------------------------------- comparison


def _close(a, b, what: str) -> None:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    assert a.shape == b.shape, f"{what}: shape {a.shape} (fast) vs {b.shape} (compiled)"
    np.testing.assert_allclose(b, a, rtol=RTOL, atol=ATOL, equal_nan=True, err_msg=what)


def _same_tree(a, b, what: str) -> None:
    """Dicts, lists and scalars equal, floats to RTOL (NaN equal to NaN)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{what}: keys {a} vs {b}"
        for k in a:
            _same_tree(a[k], b[k], f"{what}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), f"{what}: {a} vs {b}"
        for i, (va, vb) in enumerate(zip(a, b)):
            _same_tree(va, vb, f"{what}[{i}]")
    elif isinstance(a, np.ndarray):
        _close(a, b, what)
    elif isinstance(a, float) and not isinstance(b, bool) and isinstance(b, (int, float)):
        assert (math.isnan(a) and math.isnan(b)) or math.isclose(
            a, b, rel_tol=RTOL, abs_tol=ATOL
        ), f"{what}: {a!r} vs {b!r}"
    else:
        assert a == b, f"{what}: {a!r} (fast) vs {b!r} (compiled)"


def _opt_float(a, b, what: str) -> None:
    assert (a is None) == (b is None), f"{what}: {a!r} (fast) vs {b!r} (compiled)"
    if a is not None:
        _close(a, b, what)


def assert_same_run(a, b, path_a: str = "fast", path_b: str = "compiled") -> None:
    """Run ``b`` recorded what run ``a`` recorded (``a``: the Python fast path)."""
    assert a.path == path_a, f"reference path {a.path!r}"
    assert b.path == path_b, f"path {b.path!r}, expected {path_b!r}"
    assert (a.status, a.message) == (b.status, b.message)
    _close(a.event_times, b.event_times, "event_times")
    _close(a.inputs, b.inputs, "inputs")
    _close(a.event_states, b.event_states, "event_states")
    assert a.qp_status == b.qp_status
    _close(a.t_end, b.t_end, "t_end")
    assert a.safe is b.safe, f"safe {a.safe} vs {b.safe}"
    assert a.guarantee_met is b.guarantee_met, (
        f"guarantee_met {a.guarantee_met} vs {b.guarantee_met}"
    )
    assert getattr(a, "verdict_reason", None) == getattr(b, "verdict_reason", None)
    _close(a.h_min, b.h_min, "h_min")
    _close(a.monitor_min, b.monitor_min, "monitor_min")
    _close(a.monitor_min_t, b.monitor_min_t, "monitor_min_t")
    _close(a.monitor_min_x, b.monitor_min_x, "monitor_min_x")
    _opt_float(a.t_unsafe, b.t_unsafe, "t_unsafe")
    _close(a.time_unsafe, b.time_unsafe, "time_unsafe")
    assert (a.nsteps, a.nrejected) == (b.nsteps, b.nrejected), "nsteps, nrejected"
    for k in ("samples", "refinements"):
        assert a.monitoring[k] == b.monitoring[k], (
            f"monitoring[{k!r}] {a.monitoring[k]} vs {b.monitoring[k]}"
        )
    _close(a.t, b.t, "trajectory t")
    _close(a.x, b.x, "trajectory x")
    _same_tree(a.assumptions, b.assumptions, "assumptions")


_CODES = (
    "LANDED", "EVENT", "CONTINUE", "MAXSTEPS", "UNDERFLOW", "DIVERGED", "NONFINITE", "FULL",
    "BOUNDARY",
)  # fmt: skip


def _spy_segments(monkeypatch) -> list[tuple[str, int]]:
    """Per call of the compiled segment in the runs that follow: (code, rows drained).

    One call of the compiled ``_advance`` holds at most ``_TRAJ_CAP`` rows, so a call of
    ``CompiledKernel.advance`` that drained more rows than that went through FULL.
    """
    calls: list[tuple[str, int]] = []
    real = compiled.CompiledKernel.advance

    def advance(self, run, *args):
        n0 = run.traj.n
        out = real(self, run, *args)
        names = {getattr(self.mod, k): k for k in _CODES if hasattr(self.mod, k)}
        calls.append((names.get(out[0], str(out[0])), run.traj.n - n0))
        return out

    monkeypatch.setattr(compiled.CompiledKernel, "advance", advance)
    return calls


def _both(run):
    """``run(compiled)`` on the fast path, then compiled (no fallback warning allowed)."""
    a = run(False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CompiledFallbackWarning)
        b = run(True)
    return a, b


# --------------------------------------------------------------------------- closed loops


def _system(expr: bool = True) -> ControlAffineSystem:
    """``p' = u`` in the plane (as expressions, or as Python callables)."""
    if expr:
        f = VectorExpression(["0", "0"], NAMES)
        g = MatrixExpression([["1", "0"], ["0", "1"]], NAMES)
        return ControlAffineSystem(f, g, 2, 2, state_names=tuple(NAMES))
    return ControlAffineSystem(lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2)


def _barrier(text: str, name: str = "h") -> Barrier:
    e = ScalarExpression(text, NAMES)
    return Barrier(e, e.gradient, 2, name=name, batch=e.batch, validate=False)


def _disk(c: tuple[float, float], r: float, name: str) -> Barrier:
    return _barrier(f"(p1 - {c[0]!r})**2 + (p2 - {c[1]!r})**2 - {r * r!r}", name)


def _straight(x):
    return np.array([1.0, 0.0])


def _issue_run(compiled_: bool, **kw):
    """tests/test_monitoring.py's issue case: p' = (1, 0) through h = |p - (2, 0)|^2 - 0.01."""
    return simulate(
        _system(),
        _straight,
        Periodic(10.0),
        [0.0, 0.0],
        4.0,
        barriers=[_disk((2.0, 0.0), 0.1, "h")],
        compiled=compiled_,
        **kw,
    )


@pytest.fixture(scope="module")
def naive():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return paper_naive(6.769)


# --------------------------------------------------------------------------- 1, 2: paper naive


@needs_numba
def test_paper_naive_run_is_the_fast_paths(naive):
    a, b = naive.run(), naive.run(compiled=True)
    assert_same_run(a, b)
    assert b.status == "completed" and b.solves > 1000


@needs_numba
@pytest.mark.parametrize(
    "kw, status",
    [
        ({"max_events": 50}, "max_events"),
        ({"max_steps": 300}, "max_steps"),
        ({"divergence_bound": 0.5}, "diverged"),  # |x0| = 0.5: out at the first step
    ],
    ids=["max_events", "max_steps", "diverged"],
)
def test_paper_naive_runs_ending_early(naive, kw, status):
    a, b = naive.run(**kw), naive.run(compiled=True, **kw)
    assert b.status == status
    assert_same_run(a, b)


@needs_numba
@pytest.mark.parametrize(
    "kw, status",
    [({"divergence_bound": 3.0}, "diverged"), ({"max_steps": 5}, "max_steps")],
    ids=["diverged-mid-run", "max_steps"],
)
def test_issue_case_runs_ending_early(kw, status):
    a, b = _both(lambda c: _issue_run(c, **kw))
    assert b.status == status
    assert_same_run(a, b)


@needs_numba
def test_a_full_trajectory_buffer_is_drained_and_the_segment_resumed(monkeypatch, naive):
    cap = 2100
    assert driver.MAX_SAMPLES + 8 < cap  # (the segment needs room for one step's rows)
    monkeypatch.setattr(compiled, "_TRAJ_CAP", cap)
    calls = _spy_segments(monkeypatch)
    # one segment over the whole run (periodic 10 > t_final), eight steps of hundreds of
    # samples each: more rows than the buffer holds, so it fills and is drained on the way
    a, b = _both(lambda c: _issue_run(c, monitor_resolution=1e-3))
    assert any(rows > cap for _, rows in calls), calls
    assert_same_run(a, b)
    assert b.t[0] == 0.0 and b.t[-1] == 4.0 and b.t.size > cap
    assert np.all(np.diff(b.t) > 0)
    # the default resolution (about 400 rows: the buffer fills after the first long step)
    assert_same_run(*_both(_issue_run))
    # an event after about every step, handled in the segment (a nominal controller):
    # the segment returns only when its event buffer is full, or at the end
    calls.clear()
    b = naive.run(compiled=True)
    assert_same_run(naive.run(), b)
    assert len(calls) <= b.solves // compiled._EV_CAP + 2, calls


# --------------------------------------------------------------------------- 3: the issue case


@needs_numba
def test_issue_case_straight_pass_through_a_small_disk_is_unsafe():
    a, b = _both(_issue_run)
    assert b.status == "completed"
    assert b.h_min == pytest.approx(-0.01, abs=1e-6)
    assert b.safe is False
    assert b.t_unsafe == pytest.approx(1.9, abs=1e-9)
    assert b.time_unsafe == pytest.approx(0.2, abs=1e-9)
    np.testing.assert_allclose(b.h_min_x, [2.0, 0.0], atol=1e-6)
    assert_same_run(a, b)


# --------------------------------------------------------------------------- 4: several disks


def _direct_scene(disks, p0, compiled_: bool, resolution: float = 1e-2):
    """tests/test_monitoring.py's direct-trigger scenes (gain 1, sigma 0.5, margin 0.1)."""
    system = _system()
    bars = [_disk(c, r, f"h{j}") for j, (c, r) in enumerate(disks)]
    goal = np.array([4.0, 0.0])

    def nominal(x):
        return np.clip(goal - x, -1.0, 1.0)

    ctrl = CBFQPFilter(system, bars, nominal, alpha=Linear(1.0), margin=0.1)
    issf = ISSfConstants(alpha=Linear(1.0), d=0.1)
    return simulate(
        system,
        ctrl,
        Direct(0.5),
        p0,
        10.0,
        barriers=bars,
        issf=issf,
        max_events=400,
        monitor_resolution=resolution,
        compiled=compiled_,
    )


#: two disks either side of the path: the minimum over barriers has two basins
TWO_BASINS = [((0.0, 0.9), 0.5), ((2.0, -0.9), 0.5)]
#: three disks, where an old simulator found 2 of the 12 events
THREE_A = [((-0.537, 0.533), 0.4535), ((2.858, -0.812), 0.1593), ((1.405, -0.685), 0.3473)]


@needs_numba
@pytest.mark.parametrize(
    "disks, p0, resolution",
    [
        (TWO_BASINS, (-4.0, 0.0), 1e-2),
        (THREE_A, (-4.0, 0.2669), 1e-2),
        # coarse monitoring (the same closed loops): trigger terms with discrete local
        # minima a little above 0, refined or not by the KAPPA rule of the scan; here
        # that decision changes the events (found by comparing KAPPA = 1 and 2)
        (TWO_BASINS, (-4.0, -1.5), 0.2),
        (THREE_A, (-4.0, 0.0), 0.2),
    ],
    ids=["two-basins", "three-a", "two-basins-coarse", "three-a-coarse"],
)
def test_direct_trigger_among_several_disks(disks, p0, resolution):
    a, b = _both(lambda c: _direct_scene(disks, p0, c, resolution))
    assert b.solves >= 3 and b.monitoring["refinements"] > 0
    if resolution == 1e-2:
        assert b.safe is True
    assert_same_run(a, b)


# --------------------------------------------------------------------------- 5: any_of


@needs_numba
def test_any_of_two_strong_triggers_over_three_barriers(monkeypatch):
    sc = single_integrator(2, 3, t_final=5.0)
    trig = AnyOf([Strong(0.5, beta=Linear(1.0)), Strong(0.3, beta=Linear(1.0))])
    # the Python path's chunked sampling (a step of more than 8 parts, sampled 8, 16, ...
    # from its start until a trigger term is <= 0): seen stopping early in this run
    chunks: list[dict] = []
    real_iter = driver._theta_iter

    def theta_iter(K, first):
        delta, it = real_iter(K, first)
        rec = {"K": K, "exhausted": False}
        chunks.append(rec)

        def gen():
            yield from it
            rec["exhausted"] = True

        return delta, gen()

    monkeypatch.setattr(driver, "_theta_iter", theta_iter)

    def run(c):
        return simulate(
            sc.system,
            sc.controller,
            trig,
            sc.x0,
            sc.t_final,
            barriers=sc.barriers,
            issf=sc.issf,
            compiled=c,
        )

    a, b = _both(run)
    assert any(not r["exhausted"] for r in chunks), "no step stopped its chunked sampling"
    assert len(b.barrier_names) == 3 and b.solves > 100
    assert_same_run(a, b)


# --------------------------------------------------------------------------- 6: a shipped config


@needs_numba
def test_shipped_hocbf_config_strong_trigger():
    from safefilter.experiment.build import build_experiment
    from safefilter.experiment.config import load_config

    built = build_experiment(load_config(CONFIGS / "double_integrator_hocbf.yaml"))
    trig = next(t for t in built.triggers if t.label == "strong")
    region, region_name = built.region
    kw = dict(
        barriers=built.barriers,
        issf=built.issf,
        region=region,
        region_name=region_name,
        **built.sim_options,
    )

    def run(c):
        return simulate(
            built.system, built.controller, trig, built.x0, built.t_final, compiled=c, **kw
        )

    a, b = _both(run)
    assert len(b.barrier_names) >= 2  # the chain psi_0 and the composite
    assert b.solves > 1
    assert_same_run(a, b)


# --------------------------------------------------------------------------- 7: non-finite


@needs_numba
@pytest.mark.parametrize("text", ["sqrt(3 - p1) - 0.5", "log(3 - p1) + 1"], ids=["sqrt", "log"])
def test_a_barrier_non_finite_mid_run_reruns_on_the_python_path(monkeypatch, text):
    """Past p1 = 3 the barrier has no real value: the compiled segment meets a NaN (or
    -inf), the run is redone on the Python path and ends as the Python run does."""

    def run(c):
        return simulate(
            _system(),
            _straight,
            Periodic(0.5),
            [0.0, 0.0],
            4.0,
            barriers=[_barrier(text)],
            compiled=c,
        )

    calls = _spy_segments(monkeypatch)
    a, b = _both(run)
    # the compiled segment ran, and stopped at the non-finite value
    assert calls and calls[-1][0] == "NONFINITE", calls
    assert b.status == "non_finite" and "barrier 'h'" in b.message
    assert b.path in ("fast", "plain")
    assert_same_run(a, b, path_a=a.path, path_b=a.path)


# --------------------------------------------------------------------------- 8: fallbacks


def test_without_numba_compiled_warns_and_takes_the_fast_path(monkeypatch):
    reason = "numba is not installed (test)"
    monkeypatch.setattr(compiled, "available", lambda: (False, reason))
    a = _issue_run(False)
    with pytest.warns(CompiledFallbackWarning, match=re.escape(reason)):
        b = _issue_run(True)
    assert b.path == "fast"
    assert_same_run(a, b, path_b="fast")


def test_a_closed_loop_without_expression_form_warns_and_runs_plain():
    cc = np.array([2.0, 0.0])
    bar = Barrier(
        lambda x: float((x - cc) @ (x - cc) - 0.01), lambda x: 2.0 * (x - cc), 2, name="h"
    )

    def run(c):
        return simulate(
            _system(expr=False),
            _straight,
            Periodic(10.0),
            [0, 0],
            4.0,
            barriers=[bar],
            compiled=c,
        )

    a = run(False)
    ok, why = compiled.available()
    expected = "no expression form" if ok else why
    with pytest.warns(CompiledFallbackWarning, match=re.escape(expected)):
        b = run(True)
    assert b.path == "plain" and b.safe is False
    assert_same_run(a, b, path_a="plain", path_b="plain")


@needs_numba
def test_yaml_simulation_compiled_runs_every_trigger_compiled(tmp_path):
    """``simulation: {compiled: true}`` reaches ``simulate``; the records equal the Python run's."""
    from safefilter.experiment.build import build_experiment
    from safefilter.experiment.config import load_config
    from safefilter.experiment.execute import run_trigger

    src = (CONFIGS / "paper_counterexample.yaml").read_text()
    assert "simulation:\n" in src
    path = tmp_path / "paper_compiled.yaml"
    path.write_text(src.replace("simulation:\n", "simulation:\n  compiled: true\n", 1))
    ref_built = build_experiment(load_config(CONFIGS / "paper_counterexample.yaml"))
    built = build_experiment(load_config(path))
    assert built.sim_options.get("compiled") is True
    assert "compiled" not in ref_built.sim_options
    for trig, ref_trig in zip(built.triggers, ref_built.triggers, strict=True):
        with warnings.catch_warnings():
            warnings.simplefilter("error", CompiledFallbackWarning)
            res, rec = run_trigger(built, trig)
        ref, ref_rec = run_trigger(ref_built, ref_trig)
        assert_same_run(ref, res)
        assert rec["hold_error"] == ref_rec["hold_error"]


def test_compiled_must_be_a_bool_and_fast_false_wins():
    from safefilter.errors import ConfigError

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sc = paper_naive(0.1)
    kw = dict(barriers=sc.barriers, issf=sc.issf)
    with pytest.raises(ConfigError, match="compiled must be True or False"):
        simulate(sc.system, sc.controller, sc.trigger, sc.x0, 0.1, compiled="yes", **kw)
    with pytest.warns(CompiledFallbackWarning, match="fast=False"):
        r = simulate(
            sc.system, sc.controller, sc.trigger, sc.x0, 0.1, compiled=True, fast=False, **kw
        )
    assert r.path == "plain"


@needs_numba
def test_the_segment_uses_the_python_paths_constants():
    """The port's constants are the Python path's (a mismatch would split the two paths
    only on the rare steps where the constant decides)."""
    from safefilter.simulate import monitor, segment

    for name in ("KAPPA", "XTOL", "RTOL", "MAXITER"):
        assert getattr(segment, name) == getattr(monitor, name), name
    for name in ("MAX_SAMPLES", "DELTA", "BACK_MAX"):
        assert getattr(segment, name) == getattr(driver, name), name
    from safefilter import codegen

    # the generated root finders of the fast path too
    assert (codegen._XTOL, codegen._RTOL, codegen._MAXITER) == (
        monitor.XTOL,
        monitor.RTOL,
        monitor.MAXITER,
    )

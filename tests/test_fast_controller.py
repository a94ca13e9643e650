"""The Python fast path's controller at events: a nominal expression as generated code.

A :class:`~safefilter.filter.NominalController` (exactly that class, no ``solve`` set on
the instance) whose nominal is an expression is evaluated at each event by
``codegen.controller_function``: the lines the compiled segment runs
(``codegen.controller_lines``), on the state tuple. Whatever is not a finite float goes to
the controller itself, which reports it. These tests check that the runs are the runs the
controller gives (field by field, against the same kernel with the generated controller
switched off), that what the user wrote (a subclass, a ``solve`` on the instance) is
still called, and that non-finite values end the run as before.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from test_compiled import assert_same_run
from test_compiled_events import _paper

from safefilter.class_k import Linear
from safefilter.filter import FilterResult, NominalController
from safefilter.issf import ISSfConstants
from safefilter.simulate import simulate, stepper
from safefilter.triggers import Naive, Periodic, Strong

NAMES = ("x1", "x2")
ISSF = ISSfConstants(alpha=Linear(1.0), iota=Linear(16.0), d=0.0, F=3.61)


def _without_generated_controller(monkeypatch):
    real = stepper.FastKernel.__init__

    def init(self, kern, n, ctrl=None):
        real(self, kern, n, None)

    monkeypatch.setattr(stepper.FastKernel, "__init__", init)


@pytest.mark.parametrize(
    "nominal, box, trig",
    [
        ("(1 - x1**2 - x2**2)/2", None, Naive(0.5)),
        # a box that clips: the generated clip and ControlAffineSystem.clip agree
        ("3*(1 - x1**2 - x2**2) - x1*x2**3", 0.4, Strong(0.5)),
        ("x1**3 - 2*x2", 0.25, Periodic(0.01)),
    ],
    ids=["naive", "strong-box", "periodic-box"],
)
def test_the_generated_controller_gives_the_controllers_run(monkeypatch, nominal, box, trig):
    system, ctrl, bar = _paper(nominal, box)
    issf = ISSfConstants(alpha=Linear(1.0), iota=Linear(16.0), d=0.05, F=3.61)
    kw = dict(barriers=[bar], issf=issf)
    a = simulate(system, ctrl, trig, [0.5, 0.1], 3.0, **kw)
    with monkeypatch.context() as mp:
        _without_generated_controller(mp)
        b = simulate(system, ctrl, trig, [0.5, 0.1], 3.0, **kw)
    assert a.solves > 20
    if box is not None:  # (the box is active somewhere, or the test shows nothing)
        assert np.any(np.abs(a.inputs) == box)
    assert set(a.qp_status) == {"nominal"}
    assert_same_run(b, a, "fast", "fast")


def test_the_generated_controller_is_made_only_for_a_nominal_expression():
    from safefilter.codegen import _kernels

    system, ctrl, bar = _paper("(1 - x1**2 - x2**2)/2")
    mon = Naive(0.5).monitor(_ctx(system, bar))
    gen = _kernels(system, mon, [bar])
    assert stepper.FastKernel(gen, 2, ctrl).ctrl_t is not None
    as_callable = NominalController(system, lambda x: np.array([0.1]))
    assert stepper.FastKernel(gen, 2, as_callable).ctrl_t is None

    class Mine(NominalController):
        pass

    assert stepper.FastKernel(gen, 2, Mine(system, ctrl.nominal.source)).ctrl_t is None
    ctrl.solve = lambda x, u_prev=None: None
    assert stepper.FastKernel(gen, 2, ctrl).ctrl_t is None


def _ctx(system, bar):
    from safefilter.triggers import TriggerContext

    return TriggerContext(system, [bar], ISSF)


def test_a_solve_set_on_the_instance_is_called_on_the_fast_path():
    system, ctrl, bar = _paper("(1 - x1**2 - x2**2)/2")
    calls = []
    real = ctrl.solve

    def spy(x, u_prev=None):
        calls.append(1)
        return real(x, u_prev)

    ctrl.solve = spy
    r = simulate(system, ctrl, Naive(0.5), [0.5, 0.0], 1.0, barriers=[bar], issf=ISSF)
    assert r.path == "fast" and len(calls) == r.solves > 10


def test_a_subclass_solve_is_called_on_the_fast_path():
    system, ctrl, bar = _paper("(1 - x1**2 - x2**2)/2")

    class Halved(NominalController):
        def _solve(self, x, u_prev):
            res = super()._solve(x, u_prev)
            return FilterResult(res.u / 2, res.status, 0.0, "none", res.u_nominal)

    mine = Halved(system, ctrl.nominal.source)
    a = simulate(system, mine, Periodic(0.1), [0.5, 0.0], 1.0, barriers=[bar])
    assert a.path == "fast" and a.solves == 10
    x1, x2 = a.event_states[:, 0], a.event_states[:, 1]
    np.testing.assert_allclose(a.inputs[:, 0], (1 - x1**2 - x2**2) / 4, rtol=1e-14)


@pytest.mark.parametrize(
    "nominal",
    ["log(x1 + 0.3)/10 + 0.2", "(x1 + 0.3)**1.5 - 0.1"],  # NaN, then a complex value
    ids=["nan", "complex"],
)
def test_a_non_finite_nominal_ends_the_run_as_the_controller_says(nominal):
    system, ctrl, bar = _paper(nominal)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        fast = simulate(system, ctrl, Periodic(0.05), [0.5, 0.0], 6.0, barriers=[bar])
        plain = simulate(system, ctrl, Periodic(0.05), [0.5, 0.0], 6.0, barriers=[bar], fast=False)
    assert fast.path == "fast" and plain.path == "plain"
    assert fast.status == plain.status == "non_finite"
    assert "nominal controller" in fast.message
    assert fast.solves == plain.solves > 5
    assert fast.message == plain.message

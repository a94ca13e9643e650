"""The audit of the hypotheses checks each hold up to its end (the next event's state).

A stored point at an event time ``t_{i+1}`` belongs to two holds: it ends hold ``i``
(input ``u_i``, the largest measurement error of that hold) and starts hold ``i + 1``.
Steps shorter than the monitor's resolution store no point inside the hold, so the end
of the hold is the only place where ``|e| > 0`` is checked: dropping it would let a
false constant pass on every short-interval run.
"""

from __future__ import annotations

import numpy as np
import pytest

from safefilter import ControlAffineSystem
from safefilter.barriers import Barrier
from safefilter.class_k import Linear
from safefilter.expressions import MatrixExpression, VectorExpression
from safefilter.issf import ISSfConstants
from safefilter.simulate.audit import Audit
from safefilter.triggers import Naive, TriggerContext

NAMES = ("x1", "x2")


def _audit(F: float) -> Audit:
    system = ControlAffineSystem(
        VectorExpression(["x2", "-x1"], NAMES),
        MatrixExpression([["x1"], ["x2"]], NAMES),
        2,
        1,
        state_names=NAMES,
    )
    bar = Barrier.from_expression("1 - x1**2 - x2**2", NAMES)
    issf = ISSfConstants(alpha=Linear(1.0), iota=Linear(16.0), d=0.0, F=F)
    mon = Naive(0.5).monitor(TriggerContext(system, [bar], issf))
    return Audit(mon, system)


@pytest.mark.parametrize("stored_inside", [True, False], ids=["inside", "ends-only"])
def test_the_end_of_a_hold_is_checked_with_the_held_input(stored_inside):
    # |f + g u| = |x| sqrt(1 + u^2): with u_0 = 1 held, sqrt(2) * 0.8 = 1.13 at the end of
    # hold 0 (x = (0.8, 0)), below F = 1 everywhere else (0.71 at the start, 0.85 inside,
    # 0.8 at the same state under u_1 = 0)
    audit = _audit(F=1.0)
    T = [0.0, 0.5, 1.0] if stored_inside else [0.0, 1.0]
    X = [[0.5, 0.0], [0.6, 0.0], [0.8, 0.0]] if stored_inside else [[0.5, 0.0], [0.8, 0.0]]
    audit.check_run(
        np.array(T),
        np.array(X),
        np.array([0.0, 1.0]),
        np.array([[0.5, 0.0], [0.8, 0.0]]),
        np.array([[1.0], [0.0]]),
        ["nominal", "nominal"],
    )
    got = audit.result()
    assert got["held"] is False
    v = got["first_violation"]
    assert v["t"] == 1.0 and "F = 1" in v["what"]
    assert v["by"] == pytest.approx(0.8 * np.sqrt(2) - 1.0, rel=1e-12)
    assert got["observed"]["speed_max"] == pytest.approx(0.8 * np.sqrt(2), rel=1e-12)
    # the stored points, the end of hold 0 once more (under u_0), and the two events
    assert got["observed"]["points"] == len(T) + 1 + 2


def test_a_hold_that_stays_within_the_constants_holds():
    audit = _audit(F=1.2)
    audit.check_run(
        np.array([0.0, 1.0]),
        np.array([[0.5, 0.0], [0.8, 0.0]]),
        np.array([0.0, 1.0]),
        np.array([[0.5, 0.0], [0.8, 0.0]]),
        np.array([[1.0], [0.0]]),
        ["nominal", "nominal"],
    )
    got = audit.result()
    assert got["held"] is True and got["first_violation"] is None

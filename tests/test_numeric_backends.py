"""Issue 10, class 2: NaN / inf from user functions, the same answer on every backend.

Every case below makes one user function (or ``alpha(h)``) non-finite at ``x = 2``
(``x = 1`` for ``g``) on the scalar plant ``x' = f(x) + g(x) u``; at ``x = 0.5`` all
are finite and the CBF-QP constraint is active (``u = 0.5``). The filter must answer
``"non_finite"`` before any backend sees the numbers, under every infeasibility policy,
and a later good state must get the right input (no poisoned workspace).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from safefilter import Barrier, CBFQPFilter, ControlAffineSystem, Cubic, Linear, NominalController
from safefilter.errors import NonFiniteError, SolverFallbackWarning
from safefilter.qp import QPProblem, get_solver

FILTER_BACKENDS = [
    "closed_form",
    "daqp",
    "osqp",
    "quadprog",
    "cvxpy",
    "auto",
    "fallback",
    "qpsolvers:highs",
    "qpsolvers:osqp",
    "qpsolvers:clarabel",
]
POLICIES = ["raise", "hold", "relax"]


def _sqrt(v):
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.float64(v))


def _plant(*, f=None, g=None, box=False):
    f = f or (lambda x: np.zeros(1))
    g = g or (lambda x: np.eye(1))
    kw = {"u_min": [-2.0], "u_max": [2.0]} if box else {}
    return ControlAffineSystem(f, g, nstates=1, ninputs=1, **kw)


def _barrier(h=None, grad=None, validate=True):
    return Barrier(
        h or (lambda x: 1.0 - x[0]),
        grad or (lambda x: np.array([-1.0])),
        nstates=1,
        validate=validate,
    )


# name -> (system, barrier, nominal, alpha, bad state, words the message must contain)
def _cases(box: bool):
    nom = lambda x: np.array([_sqrt(1.0 - x[0])])  # noqa: E731 - NaN for x > 1
    ok_nom = lambda x: np.array([1.0])  # noqa: E731
    return {
        "nominal": (_plant(box=box), _barrier(), nom, Linear(1.0), 2.0, "nominal controller"),
        "h": (
            _plant(box=box),
            # grad -1 is not the gradient of this h (the eager finite-difference check would
            # say so): the case is about NaN values, so the check is switched off
            _barrier(h=lambda x: float(_sqrt(1.0 - x[0])) - 0.5, validate=False),
            ok_nom,
            Linear(1.0),
            2.0,
            "barrier 'h' h(x)",
        ),
        "grad": (
            _plant(box=box),
            _barrier(grad=lambda x: np.array([-1.0 if x[0] < 1 else np.nan])),
            ok_nom,
            Linear(1.0),
            2.0,
            "barrier 'h' grad h(x)",
        ),
        "f": (
            _plant(f=lambda x: np.array([_sqrt(1.0 - x[0]) - _sqrt(1.0 - x[0])]), box=box),
            _barrier(),
            ok_nom,
            Linear(1.0),
            2.0,
            "system f(x)",
        ),
        "g": (
            _plant(g=lambda x: np.eye(1) / np.float64(1.0 - x[0]) * (1.0 - x[0]), box=box),
            _barrier(),
            ok_nom,
            Linear(1.0),
            1.0,
            "system g(x)",
        ),
        "alpha_overflow": (
            _plant(box=box),
            _barrier(h=lambda x: 1e120 * (1.0 - x[0]) if x[0] > 1.5 else 1.0 - x[0]),
            ok_nom,
            Cubic(1.0),
            1.75,  # h = -7.5e119, alpha(h) = -inf
            "alpha(h)",
        ),
    }


CASES = list(_cases(False))


def _filter(
    case: str, solver: str, policy: str, box: bool = False
) -> tuple[CBFQPFilter, float, str]:
    system, bar, nom, alpha, x_bad, words = _cases(box)[case]
    k = CBFQPFilter(system, bar, nominal=nom, alpha=alpha, solver=solver, on_infeasible=policy)
    return k, x_bad, words


@pytest.mark.parametrize("box", [False, True], ids=["nobox", "box"])
@pytest.mark.parametrize("policy", POLICIES)
@pytest.mark.parametrize("solver", FILTER_BACKENDS)
@pytest.mark.parametrize("case", CASES)
def test_every_backend_says_non_finite(case: str, solver: str, policy: str, box: bool):
    k, x_bad, words = _filter(case, solver, policy, box)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SolverFallbackWarning)  # no backend was even tried
        with np.errstate(all="ignore"):
            res = k.solve(np.array([x_bad]), np.array([0.7]))
    assert res.status == "non_finite", (res.status, res.u, res.message)
    assert not res.ok
    assert np.isnan(res.u).all() and res.u.shape == (1,)
    assert res.solve_time == 0.0 and res.slack == 0.0
    assert words in res.message and f"x = [{x_bad:g}" in res.message, res.message


@pytest.mark.parametrize("case", CASES)
def test_the_message_is_the_same_for_every_backend(case: str):
    msgs = set()
    for solver in FILTER_BACKENDS:
        k, x_bad, _ = _filter(case, solver, "hold")
        with np.errstate(all="ignore"):
            msgs.add(k.solve(np.array([x_bad])).message)
    assert len(msgs) == 1, msgs


@pytest.mark.parametrize("solver", FILTER_BACKENDS)
@pytest.mark.parametrize("case", CASES)
def test_a_non_finite_state_does_not_poison_the_next_solve(case: str, solver: str):
    """NaN solve, then good solves: the right input every time (either order)."""
    k, x_bad, _ = _filter(case, solver, "raise")
    tol = 1e-5
    for x in (0.5, x_bad, 0.5, x_bad, 0.25, 0.5):
        with np.errstate(all="ignore"):
            res = k.solve(np.array([x]))
        if x == x_bad:
            assert res.status == "non_finite"
            continue
        assert res.status == "solved", (x, res.status, res.message)
        # f = 0, Lgh = grad h . g = -1 in every case: u <= alpha(h(x)), so u = min(k_nom, alpha(h))
        xa = np.array([x])
        expect = min(float(k.nominal(xa)[0]), float(k.alphas[0](k.barriers[0](xa))))
        np.testing.assert_allclose(res.u, [expect], atol=tol)
        assert expect < float(k.nominal(xa)[0])  # the constraint is active


@pytest.mark.parametrize("solver", FILTER_BACKENDS)
def test_call_raises_non_finite_error(solver: str):
    k, x_bad, _ = _filter("nominal", solver, "hold")
    with pytest.raises(NonFiniteError, match=r"nominal controller returned \[nan\] at x = \[2"):
        with np.errstate(all="ignore"):
            k(np.array([x_bad]))


def test_nominal_controller_without_filter_says_non_finite():
    k = NominalController(_plant(), lambda x: np.array([_sqrt(1.0 - x[0])]))
    res = k.solve(np.array([2.0]))
    assert res.status == "non_finite" and not res.ok and "nominal controller" in res.message
    assert k.solve(np.array([0.75])).u == pytest.approx([0.5])


# ----------------------------------------------------------------- the QP layer itself

QP_BACKENDS = [
    "closed_form",
    "daqp",
    "osqp",
    "quadprog",
    "cvxpy",
    "auto",
    "fallback",
    "qpsolvers:highs",
    "qpsolvers:osqp",
    "qpsolvers:daqp",
    "qpsolvers:quadprog",
    "qpsolvers:clarabel",
    "qpsolvers:scs",
]


def _bad_trusted(where: str) -> QPProblem:
    P, q = np.eye(2), np.array([-1.0, 0.0])
    G, h = np.array([[1.0, 1.0]]), np.array([0.5])
    lb, ub = np.array([-2.0, -2.0]), np.array([2.0, 2.0])
    arrays = {"q": q.copy(), "G": G.copy(), "h": h.copy()}
    arrays[where].flat[0] = np.nan
    return QPProblem.trusted(P, arrays["q"], arrays["G"], arrays["h"], lb, ub)


GOOD = QPProblem(
    np.eye(2),
    np.array([-1.0, 0.0]),
    np.array([[1.0, 1.0]]),
    np.array([0.5]),
    -2 * np.ones(2),
    2 * np.ones(2),
)
GOOD_X = np.array([0.75, -0.25])


@pytest.mark.parametrize("where", ["q", "G", "h"])
@pytest.mark.parametrize("solver", QP_BACKENDS)
def test_unchecked_nan_qp_fails_on_every_backend_and_poisons_nothing(solver: str, where: str):
    be = get_solver(solver)
    assert be.solve(GOOD).found
    with warnings.catch_warnings():
        warnings.simplefilter("error", SolverFallbackWarning)
        bad = be.solve(_bad_trusted(where))
    assert bad.status == "failed" and bad.x is None and not bad.found, (bad.status, bad.x)
    assert "non-finite problem data" in bad.message
    tol = 1e-6 if be.exact else 1e-4
    for _ in range(2):
        sol = be.solve(GOOD)
        assert sol.found, sol.message
        np.testing.assert_allclose(sol.x, GOOD_X, atol=tol)


@pytest.mark.parametrize("where", ["P", "q", "G", "h", "lb"])
def test_qpproblem_rejects_nan(where: str):
    arrays = {
        "P": np.eye(2),
        "q": np.zeros(2),
        "G": np.ones((1, 2)),
        "h": np.ones(1),
        "lb": -np.ones(2),
    }
    arrays[where] = arrays[where].copy()
    arrays[where].flat[0] = np.nan
    with pytest.raises(NonFiniteError, match=f"QPProblem.{where}: got"):
        QPProblem(arrays["P"], arrays["q"], arrays["G"], arrays["h"], arrays["lb"])


def test_qpproblem_keeps_meaningful_infinities():
    pr = QPProblem(np.eye(2), np.zeros(2), np.ones((1, 2)), [np.inf], [-np.inf, 0.0], [np.inf, 1.0])
    assert get_solver("daqp").solve(pr).found
    with pytest.raises(NonFiniteError, match="QPProblem.q"):
        QPProblem(np.eye(2), [np.inf, 0.0])
    with pytest.raises(NonFiniteError, match="QPProblem.h"):
        QPProblem(np.eye(2), np.zeros(2), np.ones((1, 2)), [-np.inf])


# ----------------------------------------------------------------- end to end: one file, two triggers


@pytest.mark.parametrize("solver", ["osqp", "cvxpy", "auto"])
def test_a_nan_run_does_not_break_the_next_trigger_of_the_file(solver: str):
    """The issue's report: after one trigger's run met a NaN nominal input, the shared
    OSQP workspace failed every later solve, so the next trigger died at t = 0 (and
    swapping the order broke the other one). Each run must give the same result in
    either order."""
    from safefilter.experiment.build import build_experiment
    from safefilter.experiment.config import parse_config
    from safefilter.experiment.runner import run_trigger

    def runs(periods):
        cfg = {
            "name": "nan-two-triggers",
            "system": {
                "type": "expression",
                "states": ["x1"],
                "inputs": ["u"],
                "f": [1],
                "g": [[1]],
            },
            "barrier": {"h": "10 - x1"},
            "controller": {"nominal": ["sqrt(1.5 - x1)"], "filter": {"solver": solver}},
            "triggers": [{"type": "periodic", "period": p, "label": f"T{p}"} for p in periods],
            "simulation": {"x0": [0.5], "t_final": 3.0},
        }
        built = build_experiment(parse_config(cfg))
        out = {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # numpy: invalid value in sqrt
            for trig in built.triggers:
                res, _ = run_trigger(built, trig)
                out[trig.label] = (res.status, res.solves, res.t[-1] if len(res.t) else 0.0)
                # until the simulator maps the filter status 'non_finite' to its own run
                # status 'non_finite', it reports the filter's status in the message
                assert res.status in ("non_finite", "solver_failed"), res.message
                assert "nominal controller returned [nan] at x = [1." in res.message
        return out

    a, b = runs((0.1, 0.25)), runs((0.25, 0.1))
    assert a == b
    assert a["T0.1"][1] == 6 and a["T0.25"][1] == 3  # solves up to x1 > 1.5, in both orders

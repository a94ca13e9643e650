"""Tests of safefilter.qp: every available backend against an independent reference."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from safefilter import qp
from safefilter.errors import (
    ConfigError,
    ShapeError,
    SolverError,
    SolverFallbackWarning,
    UnknownSolverError,
)
from safefilter.qp import (
    AutoBackend,
    ClosedFormBackend,
    QPBackend,
    QPProblem,
    QPSolution,
    available_solvers,
    closed_form_applies,
    get_solver,
    register_backend,
    solve_qp,
)

try:  # tests/ as a package or as a plain directory on sys.path
    from .problems import (
        EDGE_PROBLEMS,
        INFEASIBLE_PROBLEMS,
        PROBLEMS,
        SOLVED_PROBLEMS,
        NamedProblem,
        brute_force_solution,
        constraint_matrix,
        kkt_residuals,
        reference_solution,
    )
except ImportError:  # pragma: no cover
    from problems import (
        EDGE_PROBLEMS,
        INFEASIBLE_PROBLEMS,
        PROBLEMS,
        SOLVED_PROBLEMS,
        NamedProblem,
        brute_force_solution,
        constraint_matrix,
        kkt_residuals,
        reference_solution,
    )

BACKENDS = available_solvers()
TOL = 1e-6


def test_expected_backends_are_available():
    # everything the project depends on is installed in the test environment
    for name in ("auto", "closed_form", "daqp", "osqp", "quadprog", "cvxpy", "fallback"):
        assert name in BACKENDS
    assert any(n.startswith("qpsolvers:") for n in BACKENDS)


# --------------------------------------------------------------------------- reference


@pytest.mark.parametrize("case", PROBLEMS, ids=repr)
def test_reference_solution_is_exact(case: NamedProblem):
    x = reference_solution(case.problem)
    assert (x is None) == (case.expected_status == "infeasible")
    if case.expected_x is not None:
        np.testing.assert_allclose(x, case.expected_x, atol=1e-12)
    if x is not None:
        k = kkt_residuals(case.problem, x)
        assert k["violation"] <= 1e-9 and k["stationarity"] <= 1e-9
    A, _ = constraint_matrix(case.problem)
    if A.shape[0] <= 14:
        xb = brute_force_solution(case.problem)
        assert (xb is None) == (x is None)
        if x is not None:
            np.testing.assert_allclose(x, xb, atol=1e-8)


def test_problem_set_covers_the_classes():
    names = {c.name for c in PROBLEMS}
    for n in (
        "unconstrained",
        "one_row_inactive",
        "one_row_active",
        "one_row_box_clips",
        "one_row_box_infeasible",
        "three_rows_box_m2",
        "m10_rows5_box",
        "nondiag_P_one_row",
        "degenerate_row_feasible",
        "degenerate_row_infeasible",
    ):
        assert n in names
    for m in (1, 2, 3, 10):
        assert any(c.name.startswith(f"cbf_m{m}_") for c in SOLVED_PROBLEMS)
    # the box does clip some coordinate in the row+box case
    c = next(c for c in PROBLEMS if c.name == "one_row_box_clips")
    x = reference_solution(c.problem)
    assert abs(x[2] - c.problem.lb[2]) < 1e-12  # clipped at its lower bound
    assert c.problem.q[0] / -c.problem.P[0, 0] > c.problem.ub[0]  # u0 starts clipped


# --------------------------------------------------------------------------- all backends


def _check_solved(backend: QPBackend, name: str, case: NamedProblem, sol: QPSolution):
    assert isinstance(sol, QPSolution)
    assert sol.status == "solved", f"{name} on {case.name}: {sol.status} {sol.message}"
    assert sol.found
    assert sol.solve_time > 0
    x_ref = reference_solution(case.problem)
    assert sol.x.shape == (case.problem.nvars,)
    err = float(np.max(np.abs(sol.x - x_ref)))
    assert err <= TOL * (1.0 + float(np.max(np.abs(x_ref)))), f"{name} on {case.name}: {err:.2e}"
    if name == "auto":
        small = case.problem.nvars <= AutoBackend.closed_form_max_vars
        expect = "closed_form" if closed_form_applies(case.problem) and small else "daqp"
        assert sol.solver == expect
    elif name == "fallback":
        assert sol.solver in ("daqp", "osqp", "cvxpy")
    else:
        assert sol.solver == name


def _check_infeasible(backend: QPBackend, name: str, case: NamedProblem, sol: QPSolution):
    assert sol.x is None and not sol.found
    assert sol.solve_time >= 0
    if backend.reports_infeasible:
        assert sol.status == "infeasible", f"{name} on {case.name}: {sol.status} {sol.message}"
    else:
        assert sol.status in ("infeasible", "failed")


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("case", SOLVED_PROBLEMS, ids=repr)
def test_backend_agrees_with_reference(name: str, case: NamedProblem):
    backend = get_solver(name)
    if name == "closed_form" and not closed_form_applies(case.problem):
        # excluded by closed_form_applies, and refuses loudly (not a silent skip)
        assert case.problem.nrows > 1 or case.problem.has_box
        with pytest.raises(SolverError, match="closed_form does not apply"):
            backend.solve(case.problem)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("error", SolverFallbackWarning)
        sol = backend.solve(case.problem)
    _check_solved(backend, name, case, sol)


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("case", EDGE_PROBLEMS, ids=repr)
def test_backend_on_degenerate_problems(name: str, case: NamedProblem):
    """Exact backends to 1e-6; iterative ones (osqp, interior point) only reach about
    sqrt(tolerance) when a bound is weakly active, so they are held to 1e-3."""
    backend = get_solver(name)
    if name == "closed_form" and not closed_form_applies(case.problem):
        with pytest.raises(SolverError):
            backend.solve(case.problem)
        return
    sol = backend.solve(case.problem)
    assert sol.status == "solved", sol.message
    tol = TOL if backend.exact else 1e-3
    np.testing.assert_allclose(sol.x, case.expected_x, atol=tol)
    np.testing.assert_allclose(sol.x, reference_solution(case.problem), atol=tol)


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("case", INFEASIBLE_PROBLEMS, ids=repr)
def test_backend_reports_infeasible(name: str, case: NamedProblem):
    backend = get_solver(name)
    if name == "closed_form" and not closed_form_applies(case.problem):
        with pytest.raises(SolverError):
            backend.solve(case.problem)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SolverFallbackWarning)
        sol = backend.solve(case.problem)
    _check_infeasible(backend, name, case, sol)


@pytest.mark.parametrize("name", [n for n in BACKENDS if n != "closed_form"])
def test_one_instance_across_structure_changes(name: str):
    """A single backend object reused over every problem (structures change all the
    time, and come back) gives the same answers as the reference."""
    backend = get_solver(name)
    seq = PROBLEMS + PROBLEMS[::-1]
    for case in seq:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SolverFallbackWarning)
            sol = backend.solve(case.problem)
        if case.expected_status == "solved":
            _check_solved(backend, name, case, sol)
        else:
            _check_infeasible(backend, name, case, sol)


def test_closed_form_one_instance_across_problems():
    backend = get_solver("closed_form")
    for case in PROBLEMS + PROBLEMS[::-1]:
        if not closed_form_applies(case.problem):
            continue
        sol = backend.solve(case.problem)
        if case.expected_status == "solved":
            _check_solved(backend, "closed_form", case, sol)
        else:
            _check_infeasible(backend, "closed_form", case, sol)


# --------------------------------------------------------------------------- closed form


def test_closed_form_applies():
    d = np.diag([1.0, 2.0])
    nd = np.array([[2.0, 0.5], [0.5, 1.0]])
    q = np.zeros(2)
    row = (np.ones((1, 2)), np.ones(1))
    two = (np.ones((2, 2)), np.ones(2))
    box = (-np.ones(2), np.ones(2))
    assert closed_form_applies(QPProblem(nd, q))
    assert closed_form_applies(QPProblem(nd, q, *row))
    assert closed_form_applies(QPProblem(d, q, *row, *box))
    assert not closed_form_applies(QPProblem(nd, q, *row, *box))
    assert not closed_form_applies(QPProblem(d, q, *two))
    # infinite bounds are no box
    assert closed_form_applies(QPProblem(nd, q, *row, np.full(2, -np.inf), np.full(2, np.inf)))
    # m = 1 is always diagonal
    assert closed_form_applies(QPProblem(np.eye(1), np.zeros(1), np.ones((1, 1)), [1.0], [0], [1]))


def test_closed_form_caches_P_by_value():
    cf = ClosedFormBackend()
    G, h = np.array([[1.0, 1.0]]), np.array([0.0])
    for P in (np.diag([1.0, 2.0]), np.diag([3.0, 1.0]), np.array([[2.0, 0.5], [0.5, 1.0]])):
        pr = QPProblem(P, np.array([-1.0, -1.0]), G, h)
        sol = cf.solve(pr)
        np.testing.assert_allclose(sol.x, reference_solution(pr), atol=1e-12)
        assert sol.iterations is None


def test_closed_form_nonpositive_P_fails():
    sol = solve_qp(QPProblem(np.diag([1.0, 0.0]), np.ones(2), lb=-np.ones(2)), "closed_form")
    assert sol.status == "failed" and sol.x is None
    sol = solve_qp(QPProblem(np.array([[-1.0]]), np.ones(1)), "closed_form")
    assert sol.status == "failed"


def test_closed_form_breakpoints_exact_random():
    """One row + box with diagonal P, many random draws: exact to rounding."""
    rng = np.random.default_rng(7)
    cf = get_solver("closed_form")
    for _ in range(1000):
        m = int(rng.integers(1, 7))
        d = rng.uniform(0.2, 5.0, m)
        lb = np.where(rng.random(m) < 0.25, -np.inf, -rng.uniform(0.0, 2.0, m))
        ub = np.where(rng.random(m) < 0.25, np.inf, rng.uniform(0.0, 2.0, m))
        fixed = (rng.random(m) < 0.1) & np.isfinite(lb)
        ub[fixed] = lb[fixed]  # some coordinates pinned (lb == ub)
        a = rng.normal(size=(1, m))
        a[0, rng.random(m) < 0.15] = 0.0
        pr = QPProblem(np.diag(d), rng.normal(scale=3, size=m), a, rng.normal(size=1), lb, ub)
        ref = reference_solution(pr)
        sol = cf.solve(pr)
        if ref is None:
            assert sol.status == "infeasible"
        else:
            assert sol.status == "solved"
            np.testing.assert_allclose(sol.x, ref, atol=1e-9)


# --------------------------------------------------------------------------- stateful backends


def _sequence(rng, n=30, m=3, p=2, zero_some=True):
    """Problems of one structure with drifting numbers (P fixed, then changing)."""
    W = np.diag([1.0, 2.0, 0.5])[:m, :m]
    out = []
    for k in range(n):
        G = rng.normal(size=(p, m))
        if zero_some and k % 5 == 0:
            G[0, 0] = 0.0  # entries becoming zero must keep the dense pattern
        P = W if k < n // 2 else W + 0.2 * np.eye(m) * (k % 3)
        pr = QPProblem(
            P, rng.normal(size=m), G, rng.normal(size=p) - 0.3, -2 * np.ones(m), 2 * np.ones(m)
        )
        out.append(pr)
    return out


@pytest.mark.parametrize("name", ["osqp", "cvxpy", "daqp", "quadprog", "auto", "fallback"])
def test_reused_backend_matches_fresh(name: str):
    rng = np.random.default_rng(3)
    reused = get_solver(name)
    for pr in _sequence(rng):
        a = reused.solve(pr)
        b = get_solver(name).solve(pr)
        assert a.status == b.status
        ref = reference_solution(pr)
        if ref is None:
            assert a.status == "infeasible"
            continue
        np.testing.assert_allclose(a.x, b.x, atol=TOL)
        np.testing.assert_allclose(a.x, ref, atol=TOL)


def test_osqp_sets_up_once_per_structure():
    rng = np.random.default_rng(5)
    be = get_solver("osqp")
    seq = _sequence(rng, n=10)
    for pr in seq:
        be.solve(pr)
    assert be.setups == 1
    # structure change: another number of rows
    pr4 = QPProblem(
        np.eye(3), np.ones(3), rng.normal(size=(4, 3)), np.ones(4), -np.ones(3), np.ones(3)
    )
    sol = be.solve(pr4)
    assert be.setups == 2
    np.testing.assert_allclose(sol.x, reference_solution(pr4), atol=TOL)
    # structure change: no box any more
    pr5 = QPProblem(np.eye(3), np.ones(3), rng.normal(size=(4, 3)), np.ones(4))
    sol = be.solve(pr5)
    assert be.setups == 3
    np.testing.assert_allclose(sol.x, reference_solution(pr5), atol=TOL)
    # back to the first structure
    sol = be.solve(seq[0])
    assert be.setups == 4
    np.testing.assert_allclose(sol.x, reference_solution(seq[0]), atol=TOL)


def test_osqp_iterations_and_warm_start_reported():
    be = get_solver("osqp")
    pr = QPProblem(np.eye(2), np.array([-1.0, -1.0]), np.ones((1, 2)), np.array([0.5]))
    s1 = be.solve(pr)
    s2 = be.solve(pr)
    assert s1.iterations and s2.iterations
    assert s2.iterations <= s1.iterations


def test_cvxpy_builds_once_per_structure():
    rng = np.random.default_rng(9)
    be = get_solver("cvxpy")
    for pr in _sequence(rng, n=6):
        be.solve(pr)
    assert be.setups == 1
    pr = QPProblem(np.eye(3), 2 * np.ones(3), np.ones((1, 3)), np.ones(1), lb=-np.ones(3))
    sol = be.solve(pr)
    assert be.setups == 2
    np.testing.assert_allclose(sol.x, reference_solution(pr), atol=TOL)


def test_cvxpy_solver_option():
    pr = QPProblem(np.eye(2), np.array([-1.0, -1.0]), np.ones((1, 2)), np.array([0.5]))
    sol = get_solver("cvxpy", cvxpy_solver="OSQP").solve(pr)
    np.testing.assert_allclose(sol.x, [0.25, 0.25], atol=TOL)
    assert sol.solver == "cvxpy"


# --------------------------------------------------------------------------- fallback


def test_fallback_warns_and_records_backend():
    pr = next(c for c in SOLVED_PROBLEMS if c.name == "m10_rows5_box").problem
    fb = get_solver(
        "fallback",
        chain=("osqp", "daqp"),
        backend_options={"osqp": {"max_iter": 1, "polishing": False}},
    )
    with pytest.warns(SolverFallbackWarning, match="'osqp' returned 'failed'.*'daqp'"):
        sol = fb.solve(pr)
    assert sol.found and sol.solver == "daqp"
    assert "osqp: failed" in sol.message
    np.testing.assert_allclose(sol.x, reference_solution(pr), atol=TOL)


def test_fallback_trusts_exact_infeasible():
    pr = next(c for c in INFEASIBLE_PROBLEMS if c.name == "one_row_box_infeasible").problem
    with warnings.catch_warnings():
        warnings.simplefilter("error", SolverFallbackWarning)
        sol = get_solver("fallback").solve(pr)
    assert sol.status == "infeasible" and sol.solver == "daqp"


def test_fallback_retries_iterative_infeasible():
    pr = next(c for c in INFEASIBLE_PROBLEMS if c.name == "one_row_box_infeasible").problem
    fb = get_solver("fallback", chain=("osqp", "daqp"))
    with pytest.warns(SolverFallbackWarning, match="'osqp' returned 'infeasible'"):
        sol = fb.solve(pr)
    assert sol.status == "infeasible" and sol.solver == "daqp"


def test_fallback_all_fail():
    pr = next(c for c in SOLVED_PROBLEMS if c.name == "m10_rows5_box").problem
    fb = get_solver(
        "fallback",
        chain=("daqp", "osqp"),
        backend_options={"daqp": {"iter_limit": 1}, "osqp": {"max_iter": 1, "polishing": False}},
    )
    with pytest.warns(SolverFallbackWarning):
        sol = fb.solve(pr)
    assert sol.status == "failed" and sol.x is None
    assert "daqp: failed" in sol.message and "osqp: failed" in sol.message


def test_fallback_bad_config():
    with pytest.raises(ConfigError):
        get_solver("fallback", chain=("daqp",), backend_options={"osqp": {}})
    with pytest.raises(UnknownSolverError):
        get_solver("fallback", chain=("nope",))


# --------------------------------------------------------------------------- registry & errors


def test_unknown_solver_lists_available():
    with pytest.raises(UnknownSolverError) as ei:
        get_solver("foo")
    msg = str(ei.value)
    assert "unknown QP solver 'foo'" in msg
    for n in BACKENDS:
        assert n in msg
    assert isinstance(ei.value, ValueError)


def test_unknown_qpsolvers_solver():
    with pytest.raises(UnknownSolverError, match="pip install qpsolvers\\[nosuch\\]"):
        get_solver("qpsolvers:nosuch")


def test_unknown_option_lists_accepted():
    with pytest.raises(ConfigError, match="accepted: .*eps_abs"):
        get_solver("osqp", eps_abss=1e-3)
    with pytest.raises(ConfigError, match="'tolerance'.*accepted: tol"):
        get_solver("closed_form", tolerance=1.0)


def test_missing_package_names_it(monkeypatch):
    reg = dict(qp._REGISTRY)
    monkeypatch.setattr(qp, "_REGISTRY", reg)
    register_backend("ghost", ClosedFormBackend, requires="surely_not_a_module_xyz")
    assert "ghost" not in available_solvers()
    with pytest.raises(UnknownSolverError, match="surely_not_a_module_xyz"):
        get_solver("ghost")
    with pytest.raises(UnknownSolverError, match="not installed: 'ghost'"):
        get_solver("foo")


def test_register_custom_backend(monkeypatch):
    monkeypatch.setattr(qp, "_REGISTRY", dict(qp._REGISTRY))

    class Toy(ClosedFormBackend):
        name = "toy"

    register_backend("toy", Toy)
    assert "toy" in available_solvers()
    a, b = get_solver("toy"), get_solver("toy")
    assert isinstance(a, Toy) and a is not b


def test_get_solver_returns_new_instances():
    for n in BACKENDS:
        assert get_solver(n) is not get_solver(n)


def test_solve_qp_convenience_and_found():
    pr = QPProblem(np.eye(2), np.array([-1.0, -1.0]), np.ones((1, 2)), np.array([0.5]))
    sol = solve_qp(pr)
    assert sol.found and sol.solver == "closed_form" and sol.solve_time > 0
    sol = solve_qp(pr, "daqp", primal_tol=1e-9)
    assert sol.found and sol.iterations is not None
    np.testing.assert_allclose(sol.x, [0.25, 0.25], atol=1e-12)


def test_closed_form_misuse_raises():
    pr = QPProblem(np.eye(2), np.zeros(2), np.ones((2, 2)), np.ones(2))
    with pytest.raises(SolverError):
        solve_qp(pr, "closed_form")


# --------------------------------------------------------------------------- QPProblem


def test_problem_normalisation_and_properties():
    pr = QPProblem(np.eye(2), [1, 2], np.zeros((0, 2)), np.zeros(0), [-np.inf, -np.inf], None)
    assert pr.G is None and pr.h is None
    assert pr.nvars == 2 and pr.nrows == 0 and not pr.has_box
    assert pr.q.dtype == float
    pr = QPProblem(np.eye(2), np.zeros(2), [1.0, 1.0], [1.0], ub=[np.inf, 1.0])
    assert pr.G.shape == (1, 2) and pr.nrows == 1 and pr.has_box
    assert QPProblem(2.0, 1.0).P.shape == (1, 1)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(P=np.ones((2, 3)), q=np.zeros(2)),
        dict(P=np.eye(2), q=np.zeros(3)),
        dict(P=np.eye(2), q=np.zeros(2), G=np.ones((1, 3)), h=np.ones(1)),
        dict(P=np.eye(2), q=np.zeros(2), G=np.ones((2, 2)), h=np.ones(3)),
        dict(P=np.eye(2), q=np.zeros(2), G=np.ones((1, 2))),
        dict(P=np.eye(2), q=np.zeros(2), lb=np.zeros(3)),
    ],
)
def test_problem_shape_errors(kwargs):
    with pytest.raises(ShapeError):
        QPProblem(**kwargs)


def test_inconsistent_box_is_infeasible():
    pr = QPProblem(np.eye(2), np.zeros(2), np.ones((1, 2)), np.ones(1), [0.0, 1.0], [1.0, 0.0])
    for n in ("closed_form", "daqp", "quadprog", "osqp", "cvxpy"):
        sol = solve_qp(pr, n)
        assert sol.status == "infeasible", (n, sol.message)


# --------------------------------------------------------------------------- issue 10


def test_highs_tells_infeasible_from_solved():
    """qpsolvers hides HiGHS' status; a feasibility LP proves the constraints empty, and
    never calls a feasible problem infeasible."""
    be = get_solver("qpsolvers:highs")
    assert be.reports_infeasible
    for case in INFEASIBLE_PROBLEMS:
        sol = be.solve(case.problem)
        assert sol.status == "infeasible", (case.name, sol.message)
        assert "feasibility LP" in sol.message
    for case in SOLVED_PROBLEMS[:8]:
        sol = be.solve(case.problem)
        assert sol.status == "solved", (case.name, sol.message)


class _Counting(QPBackend):
    """A user backend that answers 'solved' with whatever it is told to."""

    name = "counting"

    def __init__(self, x):
        super().__init__()
        self.x = x
        self.resets = 0

    def solve(self, problem):
        return QPSolution(self.x, "solved", self.name, 0.0)

    def reset(self):
        self.resets += 1


@pytest.mark.parametrize("x", [np.array([np.nan, 0.0]), np.array([np.inf, 1.0]), np.zeros(3), None])
def test_a_non_finite_solution_is_never_found(x):
    """The guard wraps every subclass's solve, user backends included."""
    be = _Counting(x)
    pr = QPProblem(np.eye(2), np.zeros(2))
    sol = be.solve(pr)
    assert sol.status == "failed" and not sol.found and sol.x is None
    assert "non-finite or misshapen" in sol.message
    assert be.resets == 1  # a failure resets the backend
    be.x = [0.5, 0.25]  # a list is converted
    sol = be.solve(pr)
    assert sol.found and isinstance(sol.x, np.ndarray) and be.resets == 1


def test_osqp_resets_its_workspace_after_a_failure():
    """A failed OSQP solve (iteration limit) must not leave its iterate and rho behind."""
    be = get_solver("osqp", max_iter=2)
    pr = QPProblem(np.eye(2), np.array([-1.0, 0.0]), np.ones((1, 2)), np.array([0.5]))
    assert be.solve(pr).status == "failed"
    assert be.setups == 1 and be._solver is None
    be.solve(pr)
    assert be.setups == 2


@pytest.mark.parametrize(
    "name", ["closed_form", "daqp", "osqp", "quadprog", "cvxpy", "auto", "fallback"]
)
def test_reset_gives_a_backend_as_new(name: str):
    be = get_solver(name)
    pr = QPProblem(np.eye(2), np.array([-1.0, 0.0]), np.ones((1, 2)), np.array([0.5]))
    a = be.solve(pr)
    be.reset()
    b = be.solve(pr)
    np.testing.assert_allclose(b.x, a.x, atol=1e-6)
    np.testing.assert_allclose(b.x, [0.75, -0.25], atol=1e-6)
    if name in ("osqp", "cvxpy"):
        assert be.setups == 2

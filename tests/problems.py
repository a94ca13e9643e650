"""Shared QP test problems and independent reference solutions.

``reference_solution(problem)`` reduces the strictly convex QP to a least-distance
problem and solves it with Lawson-Hanson NNLS (``scipy.optimize.nnls``), an exact
active-set method independent of every backend of ``safefilter.qp``; it also detects
infeasibility. ``brute_force_solution`` enumerates active sets (small problems only)
and is used to check the reference itself. ``kkt_residuals`` certifies a candidate.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from safefilter.qp import QPProblem


@dataclass(frozen=True)
class NamedProblem:
    name: str
    problem: QPProblem
    expected_status: str  # "solved" | "infeasible"
    expected_x: np.ndarray | None = None  # known by hand, when it is

    def __repr__(self) -> str:  # pytest ids
        return self.name


def constraint_matrix(problem: QPProblem) -> tuple[np.ndarray, np.ndarray]:
    """All constraints as ``A x <= b``: the rows, then the finite bounds."""
    m = problem.nvars
    A = [np.zeros((0, m))]
    b = [np.zeros(0)]
    if problem.G is not None:
        A.append(problem.G)
        b.append(problem.h)
    eye = np.eye(m)
    if problem.lb is not None:
        f = np.isfinite(problem.lb)
        A.append(-eye[f])
        b.append(-problem.lb[f])
    if problem.ub is not None:
        f = np.isfinite(problem.ub)
        A.append(eye[f])
        b.append(problem.ub[f])
    return np.vstack(A), np.concatenate(b)


def reference_solution(problem: QPProblem, tol: float = 1e-10) -> np.ndarray | None:
    """Exact solution via the least-distance reduction, ``None`` when infeasible.

    With ``P = R^T R`` and ``y = R x + R^{-T} q`` the QP is ``min |y|^2`` subject to
    ``E y <= f`` (``E = A R^{-1}``, ``f = b + A P^{-1} q``). Lawson-Hanson: solve
    ``min |[E^T; f^T] w + e_{m+1}|`` over ``w >= 0`` (for ``-E y >= -f``); a zero
    residual means infeasible, else ``y = -r[:m] / r[m]`` with ``r = [E^T; f^T] w + e``.
    """
    P, q = problem.P, problem.q
    m = problem.nvars
    A, b = constraint_matrix(problem)
    R = np.linalg.cholesky(P).T  # P = R^T R
    x0 = -np.linalg.solve(P, q)
    if A.shape[0] == 0:
        return x0
    E = np.linalg.solve(R.T, A.T).T  # A R^{-1}
    f = b - A @ x0  # constraint on y = R (x - x0): E y <= f
    if np.all(f >= 0):
        return x0
    # LDP  min |y|  s.t.  E y <= f   <=>  (-E) y >= (-f)
    M = np.vstack([(-E).T, (-f)[None, :]])  # (m+1, n)
    e = np.zeros(m + 1)
    e[m] = 1.0
    w, _ = nnls(M, e, maxiter=100 * M.shape[1])
    r = M @ w - e
    if np.linalg.norm(r) <= tol * (1.0 + np.linalg.norm(M, np.inf)) or abs(r[m]) <= tol:
        return None
    y = -r[:m] / r[m]
    x = x0 + np.linalg.solve(R, y)
    return x


def brute_force_solution(problem: QPProblem, tol: float = 1e-9) -> np.ndarray | None:
    """Enumerate active sets of at most ``m`` constraints; ``None`` when none is a KKT
    point (infeasible). Exponential: only for a handful of constraints."""
    P, q = problem.P, problem.q
    m = problem.nvars
    A, b = constraint_matrix(problem)
    n = A.shape[0]
    assert n <= 14, "brute force is for small problems"
    scale = 1.0 + np.abs(b).max(initial=0.0)
    for k in range(0, min(m, n) + 1):
        for act in itertools.combinations(range(n), k):
            Aa = A[list(act)]
            K = np.block([[P, Aa.T], [Aa, np.zeros((k, k))]])
            rhs = np.concatenate([-q, b[list(act)]])
            try:
                z = np.linalg.solve(K, rhs)
            except np.linalg.LinAlgError:
                continue
            if not np.all(np.isfinite(z)):
                continue
            x, lam = z[:m], z[m:]
            if np.any(lam < -tol):
                continue
            if np.any(A @ x - b > tol * scale):
                continue
            return x
    return None


def kkt_residuals(problem: QPProblem, x: np.ndarray, act_tol: float = 1e-7) -> dict:
    """Primal violation, and the stationarity residual with multipliers ``>= 0`` on the
    constraints active at ``x`` (fitted by NNLS): both ~0 certify optimality."""
    A, b = constraint_matrix(problem)
    viol = float(np.max(A @ x - b, initial=0.0))
    grad = problem.P @ x + problem.q
    active = np.flatnonzero(A @ x - b >= -act_tol * (1.0 + np.abs(b)))
    if active.size:
        _, res = nnls(A[active].T, -grad)
    else:
        res = float(np.linalg.norm(grad))
    return {"violation": viol, "stationarity": float(res)}


# --------------------------------------------------------------------------- problems


def _P(*d: float) -> np.ndarray:
    return np.diag(np.asarray(d, dtype=float))


def _cbf_like(rng: np.random.Generator, m: int, p: int, name: str) -> NamedProblem:
    """A random CBF-QP: min |u - u_nom|_W^2 s.t. Lg h_i u >= -alpha h_i - Lf h_i, box."""
    W = np.diag(rng.uniform(0.5, 3.0, m))
    if m > 1 and rng.random() < 0.5:  # non-diagonal weighting
        B = rng.normal(size=(m, m))
        W = W + 0.3 * B @ B.T
    u_nom = rng.normal(scale=2.0, size=m)
    G = rng.normal(size=(p, m))
    h = rng.normal(scale=1.0, size=p) - 0.5  # often active at u_nom
    umax = rng.uniform(1.5, 4.0, m)
    pr = QPProblem(W, -W @ u_nom, G, h, -umax, umax)
    x = reference_solution(pr)
    return NamedProblem(name, pr, "solved" if x is not None else "infeasible", None)


def build_problems() -> list[NamedProblem]:
    inf = np.inf
    out = [
        NamedProblem(
            "unconstrained", QPProblem(_P(2.0, 4.0), np.array([-2.0, 4.0])), "solved", [1.0, -1.0]
        ),
        NamedProblem(
            "unconstrained_m1", QPProblem(_P(2.0), np.array([-3.0])), "solved", np.array([1.5])
        ),
        NamedProblem(
            "box_only_clips",
            QPProblem(_P(1.0, 1.0, 2.0), np.array([-5.0, 0.5, 1.0]), lb=-np.ones(3), ub=np.ones(3)),
            "solved",
            [1.0, -0.5, -0.5],
        ),
        NamedProblem(
            "one_row_inactive",
            QPProblem(
                _P(1.0, 1.0), np.array([-1.0, -1.0]), np.array([[1.0, 1.0]]), np.array([5.0])
            ),
            "solved",
            [1.0, 1.0],
        ),
        NamedProblem(
            "one_row_active",
            QPProblem(
                _P(1.0, 1.0), np.array([-1.0, -1.0]), np.array([[1.0, 1.0]]), np.array([1.0])
            ),
            "solved",
            [0.5, 0.5],
        ),
        NamedProblem(
            "one_row_active_m1",
            QPProblem(_P(2.0), np.array([-4.0]), np.array([[2.0]]), np.array([1.0]), [-3.0], [3.0]),
            "solved",
            [0.5],
        ),
        NamedProblem(
            "one_row_box_infeasible_m1",
            QPProblem(
                _P(1.0), np.array([0.0]), np.array([[-1.0]]), np.array([-5.0]), [-3.0], [3.0]
            ),
            "infeasible",
        ),
        NamedProblem(
            # u0 = (3, 3, -1); along the path u(l) = clip(u0 - l P^-1 a) the box clips u0
            # at 2 from above until l = 1, and u2 at 0 from below throughout
            "one_row_box_clips",
            QPProblem(
                _P(1.0, 2.0, 1.0),
                np.array([-3.0, -6.0, 1.0]),
                np.array([[1.0, 1.0, 1.0]]),
                np.array([1.0]),
                np.array([-inf, 0.6, 0.0]),
                np.array([2.0, inf, inf]),
            ),
            "solved",
            [-1.0 / 3.0, 4.0 / 3.0, 0.0],
        ),
        NamedProblem(
            "one_row_box_infeasible",
            QPProblem(
                _P(1.0, 2.0),
                np.array([-3.0, -3.0]),
                np.array([[1.0, 1.0]]),
                np.array([-5.0]),
                np.array([0.0, 0.0]),
                np.array([inf, 1.0]),
            ),
            "infeasible",
        ),
        NamedProblem(
            # the box corner meets the row exactly: feasible, solution at the corner
            "one_row_box_corner_exact",
            QPProblem(
                _P(1.0, 1.0),
                np.array([-3.0, -3.0]),
                np.array([[1.0, 1.0]]),
                np.array([0.0]),
                np.array([0.0, 0.0]),
                np.array([1.0, 1.0]),
            ),
            "solved",
            [0.0, 0.0],
        ),
        NamedProblem(
            "three_rows_box_m2",
            QPProblem(
                _P(1.0, 1.0),
                np.array([-2.0, -2.0]),
                np.array([[1.0, 2.0], [2.0, 1.0], [-1.0, 0.0]]),
                np.array([2.0, 2.0, 0.5]),
                np.array([-1.0, -1.0]),
                np.array([1.0, 0.5]),
            ),
            "solved",
        ),
        NamedProblem(
            "nondiag_P_one_row",
            QPProblem(
                np.array([[2.0, 0.5], [0.5, 1.0]]),
                np.array([-1.0, -2.0]),
                np.array([[1.0, 1.0]]),
                np.array([0.5]),
            ),
            "solved",
        ),
        NamedProblem(
            "nondiag_P_one_row_box",  # not closed-form
            QPProblem(
                np.array([[2.0, 0.5], [0.5, 1.0]]),
                np.array([-1.0, -2.0]),
                np.array([[1.0, 1.0]]),
                np.array([0.5]),
                np.array([-1.0, 0.6]),
                np.array([1.0, 1.0]),
            ),
            "solved",
        ),
        NamedProblem(
            "degenerate_row_feasible",
            QPProblem(_P(1.0, 3.0), np.array([-1.0, 3.0]), np.zeros((1, 2)), np.array([0.5])),
            "solved",
            [1.0, -1.0],
        ),
        NamedProblem(
            "degenerate_row_infeasible",
            QPProblem(_P(1.0, 3.0), np.array([-1.0, 3.0]), np.zeros((1, 2)), np.array([-0.5])),
            "infeasible",
        ),
        NamedProblem(
            "degenerate_row_box_infeasible",
            QPProblem(
                _P(1.0, 3.0),
                np.array([-1.0, 3.0]),
                np.zeros((1, 2)),
                [-0.5],
                -np.ones(2),
                np.ones(2),
            ),
            "infeasible",
        ),
    ]
    rng = np.random.default_rng(20240611)
    # m = 10 with 5 rows and a box
    m = 10
    W = np.diag(rng.uniform(0.5, 2.0, m))
    u_nom = rng.normal(scale=3.0, size=m)
    G = rng.normal(size=(5, m))
    h = rng.uniform(-1.0, 0.5, 5)
    out.append(
        NamedProblem(
            "m10_rows5_box",
            QPProblem(W, -W @ u_nom, G, h, -2.0 * np.ones(m), 2.0 * np.ones(m)),
            "solved",
        )
    )
    for m in (1, 2, 3, 10):
        for p in (1, 2, 3):
            for k in range(3):
                out.append(_cbf_like(rng, m, p, f"cbf_m{m}_p{p}_{k}"))
    # one-row + box + diagonal P random problems exercise the closed-form breakpoints
    for m in (2, 3, 5, 10):
        for k in range(4):
            d = rng.uniform(0.5, 3.0, m)
            u_nom = rng.normal(scale=3.0, size=m)
            a = rng.normal(size=(1, m))
            a[0, rng.random(m) < 0.2] = 0.0
            lb = np.where(rng.random(m) < 0.2, -inf, -rng.uniform(0.5, 2.0, m))
            ub = np.where(rng.random(m) < 0.2, inf, rng.uniform(0.5, 2.0, m))
            pr = QPProblem(np.diag(d), -d * u_nom, a, rng.normal(size=1) - 1.0, lb, ub)
            x = reference_solution(pr)
            out.append(
                NamedProblem(
                    f"diag_row_box_m{m}_{k}", pr, "solved" if x is not None else "infeasible"
                )
            )
    return out


def build_edge_problems() -> list[NamedProblem]:
    """Degenerate problems (a bound weakly active: zero multiplier at the solution).

    Interior-point and ADMM solvers only reach ~sqrt(tolerance) accuracy on these, so
    only the exact backends (closed form, active set) are held to 1e-6 on them.
    """
    inf = np.inf
    return [
        NamedProblem(
            # l* = 3.2 is exactly the breakpoint where u2 reaches its bound -0.2
            "one_row_box_breakpoint_degenerate",
            QPProblem(
                _P(1.0, 2.0, 1.0),
                np.array([-3.0, -6.0, -3.0]),
                np.array([[1.0, 1.0, 1.0]]),
                np.array([1.0]),
                np.array([-inf, 0.6, -0.2]),
                np.array([2.0, inf, inf]),
            ),
            "solved",
            [-0.2, 1.4, -0.2],
        ),
        NamedProblem(
            # the unconstrained optimum lies exactly on the row and on a bound
            "optimum_on_row_and_bound",
            QPProblem(
                _P(1.0, 1.0), np.array([-1.0, -1.0]), np.array([[1.0, 1.0]]), [2.0], ub=[1.0, 1.0]
            ),
            "solved",
            [1.0, 1.0],
        ),
    ]


PROBLEMS: list[NamedProblem] = build_problems()
EDGE_PROBLEMS: list[NamedProblem] = build_edge_problems()
SOLVED_PROBLEMS = [p for p in PROBLEMS if p.expected_status == "solved"]
INFEASIBLE_PROBLEMS = [p for p in PROBLEMS if p.expected_status == "infeasible"]

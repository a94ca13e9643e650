"""The CBF-QP filter at many states at once (``CBFQPFilter.solve_batch``).

The peers offer this through ``vmap``; here the QP data of all states are built in one
vectorised pass (the nominal controller, ``f``, ``g``, every ``h`` and ``dh`` through
their batch forms, :mod:`safefilter.vectorised`), and the QPs are solved

- in closed form, vectorised, for one barrier and a diagonal weight: with no box the
  solution is the projection on the half-space ``G u <= h``; with a box, the KKT
  conditions give ``u(lambda) = clip(u_nom - lambda W^-1 G^T, u_min, u_max)`` with
  ``G u(lambda)`` non-increasing in the multiplier ``lambda >= 0``, found for all states
  together by bisection to round-off;
- for several barriers and few inputs, by enumerating the candidate active sets for all
  states together (:func:`_active_set`: exact up to round-off, at most
  :data:`MAX_ACTIVE_SETS` sets);
- otherwise one backend call per state on the prebuilt problem.

Any state where this fast path does not apply as such (a non-finite value from a user
function, an infeasible QP, a backend that fails) is handed to
:meth:`~safefilter.filter.CBFQPFilter.solve` itself, so its status, message and
infeasibility policy are exactly those of a single solve; under the ``raise`` policy an
infeasible state is reported as status ``"infeasible"`` (a batch returns data).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .qp import QPProblem
from .vectorised import barrier_gradients

__all__ = ["BatchResult", "solve_batch"]


@dataclass
class BatchResult:
    """The filter at ``N`` states.

    Attributes
    ----------
    u : ndarray, shape (N, m)
        The inputs (NaN where the status is not ok).
    status : list of str, length N
        As :attr:`FilterResult.status` (``solved``, ``nominal``, ``relaxed``, ``held``,
        ``infeasible``, ``non_finite``, ...).
    u_nominal : ndarray, shape (N, m)
    path : str
        ``"closed_form"`` or ``"active_set"`` (vectorised), ``"backend"`` (a call per
        state) or ``"mixed"`` (vectorised, with some states handed to ``solve``).
    messages : dict
        Messages of the states that were not solved directly, by index.
    redone : list of int
        The states handed to :meth:`~safefilter.filter.CBFQPFilter.solve` (non-finite
        data, infeasible, or not solved by the vectorised path).
    """

    u: np.ndarray
    status: list[str]
    u_nominal: np.ndarray
    path: str
    messages: dict[int, str] = field(default_factory=dict)
    redone: list[int] = field(default_factory=list)

    @property
    def ok(self) -> np.ndarray:
        """Which states got an input the run may hold, shape ``(N,)``."""
        return np.array([s in ("solved", "nominal", "relaxed", "held") for s in self.status])


def _nominal_batch(filt, X: np.ndarray) -> np.ndarray:
    raw = getattr(filt.nominal, "source", None)
    fb = getattr(raw, "batch", None)
    m = filt.system.ninputs
    if fb is not None:
        return np.asarray(fb(X), dtype=float).reshape(X.shape[0], m)
    out = np.empty((X.shape[0], m))
    for k, x in enumerate(X):
        try:
            out[k] = filt.nominal(x)
        except Exception:  # noqa: BLE001 - the state is redone by solve() with its message
            out[k] = np.nan
    return out


def _rows(filt, X: np.ndarray):
    """``G (N, p, m)``, ``h (N, p)`` of all states (NaN where anything is not finite)."""
    sysm = filt.system
    N, n, m = X.shape[0], sysm.nstates, sysm.ninputs
    fb, gb = getattr(sysm.f, "batch", None), getattr(sysm.g, "batch", None)
    if fb is not None and gb is not None:
        F = np.asarray(fb(X), dtype=float).reshape(N, n)
        Gx = np.asarray(gb(X), dtype=float).reshape(N, n, m)
    else:
        F = np.empty((N, n))
        Gx = np.empty((N, n, m))
        for k, x in enumerate(X):
            F[k] = sysm.f(x)
            Gx[k] = sysm.g(x)
    p = len(filt.barriers)
    G = np.empty((N, p, m))
    h = np.empty((N, p))
    for j, (bar, alpha) in enumerate(zip(filt.barriers, filt.alphas)):
        D = barrier_gradients(bar, X)
        hv = bar.values(X)
        G[:, j, :] = -np.einsum("kn,knm->km", D, Gx)
        h[:, j] = np.einsum("kn,kn->k", D, F) + np.asarray(alpha(hv), dtype=float) - filt.margin
    return G, h


def _closed_form(un, g, hh, winv, lb, ub):
    """One row ``g u <= hh`` per state, weight ``diag(1 / winv)``, optional box (vectorised).

    Returns ``(u, feasible)``.
    """
    N, m = un.shape
    lo = np.full(m, -np.inf) if lb is None else lb
    hi = np.full(m, np.inf) if ub is None else ub
    u0 = np.clip(un, lo, hi)
    viol = np.einsum("km,km->k", g, u0) > hh
    u = u0.copy()
    feasible = np.ones(N, dtype=bool)
    if not viol.any():
        return u, feasible
    idx = np.nonzero(viol)[0]
    gi, ui, hi_ = g[idx], un[idx], hh[idx]
    d = gi * winv[None, :]  # W^-1 g^T
    if lb is None and ub is None:
        lam = (np.einsum("km,km->k", gi, ui) - hi_) / np.einsum("km,km->k", gi, d)
        u[idx] = ui - lam[:, None] * d
        return u, feasible

    def at(lam):
        return np.clip(ui - lam[..., None] * d, lo, hi)

    # g u(lambda) - hh is non-increasing and piecewise linear in lambda, with breakpoints
    # where a component reaches or leaves a bound: evaluate it at every breakpoint, find
    # the piece where it crosses 0 and interpolate there (exact up to round-off)
    with np.errstate(divide="ignore", invalid="ignore"):
        b1 = np.where(d != 0, (ui - lo) / d, np.nan)
        b2 = np.where(d != 0, (ui - hi) / d, np.nan)
    cand = np.concatenate([np.zeros((idx.size, 1)), b1, b2], axis=1)
    cand = np.where(np.isfinite(cand) & (cand > 0), cand, 0.0)
    cand.sort(axis=1)
    # beyond the last breakpoint the function is linear: one more point gives its slope
    cand = np.concatenate([cand, cand[:, -1:] + 1.0], axis=1)
    U_c = np.clip(ui[:, None, :] - cand[:, :, None] * d[:, None, :], lo, hi)  # (k, c, m)
    phi = np.einsum("km,kcm->kc", gi, U_c) - hi_[:, None]
    below = phi <= 0
    tail = phi[:, -2] - phi[:, -1]  # the fall per unit of lambda after the last breakpoint
    r = np.arange(idx.size)
    inside = below.any(axis=1)
    j = np.where(inside, below.argmax(axis=1), cand.shape[1] - 1)
    j0 = np.maximum(j - 1, 0)
    l0, l1 = cand[r, j0], cand[r, j]
    p0, p1 = phi[r, j0], phi[r, j]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(p0 > p1, l0 + (l1 - l0) * p0 / (p0 - p1), l1)
        beyond = cand[:, -2] + phi[:, -2] / tail
    slack = 1e-12 * (1.0 + np.abs(hi_))
    feas = inside | (tail > 0) | (phi[:, -1] <= slack)
    lam = np.where(inside, lam, np.where(tail > 0, beyond, cand[:, -2]))
    hi_l = np.where(np.isfinite(lam), lam, cand[:, -2])
    u[idx] = at(hi_l)
    feasible[idx] = feas
    return u, feasible


#: the active-set enumeration is used while it has at most this many candidate sets
MAX_ACTIVE_SETS = 256


def _candidate_sets(R: int, m: int) -> list[tuple[int, ...]]:
    from itertools import combinations

    return [c for k in range(min(m, R) + 1) for c in combinations(range(R), k)]


def _active_set(un, G, h, P, lb, ub):
    """Every state's QP ``min (u - un)' P (u - un) / 2, G u <= h, lb <= u <= ub`` at once.

    A strictly convex QP has one minimiser, and it satisfies the KKT conditions with some
    set of at most ``m`` linearly independent active rows (Caratheodory). So the
    candidate sets ``S`` (of the ``R = p + box`` rows; sizes 0, 1, ..., m in turn) are
    tried for all unsolved states together: ``u = un - P^-1 A_S' lam`` with
    ``(A_S P^-1 A_S') lam = A_S un - b_S``, accepted where ``lam >= 0`` and every row
    holds (to ``1e-9`` relative). An accepted point satisfies the KKT conditions, so it
    is the minimiser: the state is done. Exact up to round-off; states where no set is
    accepted (infeasible, degenerate) are left to the caller.

    Returns ``(u (N, m), found (N,))``.
    """
    N, p, m = G.shape
    rows = [G]
    rhs = [h]
    eye = np.eye(m)
    if ub is not None:
        fin = np.nonzero(np.isfinite(ub))[0]
        rows.append(np.broadcast_to(eye[fin], (N, fin.size, m)))
        rhs.append(np.broadcast_to(ub[fin], (N, fin.size)))
    if lb is not None:
        fin = np.nonzero(np.isfinite(lb))[0]
        rows.append(np.broadcast_to(-eye[fin], (N, fin.size, m)))
        rhs.append(np.broadcast_to(-lb[fin], (N, fin.size)))
    A = np.concatenate(rows, axis=1)  # (N, R, m)
    b = np.concatenate(rhs, axis=1)  # (N, R)
    Pinv = np.linalg.inv(P)
    U = np.full((N, m), np.nan)
    found = np.zeros(N, dtype=bool)
    todo = np.arange(N)
    An, bn, un_, tol = A, b, un, 1e-9 * (1.0 + np.abs(b))
    for S in _candidate_sets(A.shape[1], m):
        if not todo.size:
            break
        k = len(S)
        if k == 0:
            u = un_
            dual = True
        else:
            AS = An[:, list(S), :]  # (T, k, m)
            APi = AS @ Pinv  # (T, k, m), rows of A_S P^-1
            r = np.einsum("tkm,tm->tk", AS, un_) - bn[:, list(S)]
            M = APi @ np.swapaxes(AS, 1, 2)  # (T, k, k)
            if k == 1:
                den = M[:, 0, 0]
                ok = den > 1e-300
                lam = np.where(ok, r[:, 0] / np.where(ok, den, 1.0), -np.inf)[:, None]
            elif k == 2:
                a, b_, c, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1]
                det = a * d - b_ * c
                ok = np.abs(det) > 1e-12 * np.maximum(np.abs(a * d), np.abs(b_ * c)) + 1e-300
                det = np.where(ok, det, 1.0)
                lam = np.stack(
                    [(d * r[:, 0] - b_ * r[:, 1]) / det, (a * r[:, 1] - c * r[:, 0]) / det], axis=1
                )
                lam[~ok] = -np.inf
            else:
                cond = np.linalg.cond(M)
                ok = np.isfinite(cond) & (cond < 1e12)
                lam = np.full((todo.size, k), -np.inf)
                if ok.any():
                    lam[ok] = np.linalg.solve(M[ok], r[ok][..., None])[..., 0]
            u = un_ - np.einsum("tkm,tk->tm", APi, np.where(np.isfinite(lam), lam, 0.0))
            dual = np.all(lam >= -1e-12 * (1.0 + np.abs(lam)), axis=1)
        primal = np.all(np.einsum("trm,tm->tr", An, u) <= bn + tol, axis=1)
        acc = primal & dual
        if not np.any(acc):
            continue
        done = todo[acc]
        U[done] = u[acc]
        found[done] = True
        keep = ~acc
        todo = todo[keep]
        An, bn, un_, tol = An[keep], bn[keep], un_[keep], tol[keep]
    return U, found


def solve_batch(filt, X: np.ndarray) -> BatchResult:
    """The filter at the rows of ``X``; see the module docstring.

    Parameters
    ----------
    filt : CBFQPFilter
    X : array_like, shape (N, n)

    Returns
    -------
    BatchResult
    """
    from .errors import ArgumentShapeError, InfeasibleError

    X = np.asarray(X, dtype=float)
    n, m = filt.system.nstates, filt.system.ninputs
    if X.ndim != 2 or X.shape[1] != n:
        raise ArgumentShapeError("X", f"shape {X.shape}", f"shape (N, {n})")
    N = X.shape[0]
    with np.errstate(all="ignore"):
        un = _nominal_batch(filt, X)
        G, h = _rows(filt, X)
    good = (
        np.all(np.isfinite(X), axis=1)
        & np.all(np.isfinite(un), axis=1)
        & np.all(np.isfinite(G.reshape(N, -1)), axis=1)
        & np.all(np.isfinite(h), axis=1)
    )
    U = np.full((N, m), np.nan)
    status = ["solved"] * N
    P = filt.P
    diag = np.allclose(P, np.diag(np.diag(P)))
    redo: list[int] = list(np.nonzero(~good)[0])
    path = "backend"
    if len(filt.barriers) == 1 and diag and N:
        path = "closed_form"
        winv = 1.0 / np.diag(P)
        sel = np.nonzero(good)[0]
        with np.errstate(all="ignore"):
            u, feas = _closed_form(un[sel], G[sel, 0, :], h[sel, 0], winv, filt._lb, filt._ub)
        U[sel] = u
        redo += [int(k) for k, f in zip(sel, feas) if not f]
    elif N and len(_candidate_sets(len(filt.barriers) + 2 * m, m)) <= MAX_ACTIVE_SETS:
        path = "active_set"
        sel = np.nonzero(good)[0]
        with np.errstate(all="ignore"):
            u, found = _active_set(un[sel], G[sel], h[sel], P, filt._lb, filt._ub)
        U[sel] = u
        redo += [int(k) for k, f in zip(sel, found) if not f]
    else:
        for k in np.nonzero(good)[0]:
            q = -(P @ un[k])
            prob = QPProblem.trusted(P, q, G[k], h[k], filt._lb, filt._ub, finite=True)
            sol = filt.backend.solve(prob)
            if sol.found and sol.x is not None:
                U[k] = np.asarray(sol.x, dtype=float)
            else:
                redo.append(int(k))
    messages: dict[int, str] = {}
    for k in sorted(set(redo)):
        try:
            res = filt.solve(X[k])
        except InfeasibleError as exc:  # the raise policy: data here, as qpsolvers does
            U[k], status[k], messages[k] = np.nan, "infeasible", str(exc)
            continue
        U[k] = res.u if res.ok else np.nan
        status[k] = res.status
        if res.message:
            messages[k] = res.message
    if redo and path in ("closed_form", "active_set"):
        path = "mixed"
    return BatchResult(U, status, un, path, messages, sorted(set(redo)))

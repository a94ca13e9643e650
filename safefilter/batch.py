"""The CBF-QP filter at many states at once (``CBFQPFilter.solve_batch``).

The peers offer this through ``vmap``; here the QP data of all states are built in one
vectorised pass (the nominal controller, ``f``, ``g``, every ``h`` and ``dh`` through
their batch forms, :mod:`safefilter.vectorised`), and the QPs are solved

- in closed form, vectorised, for one barrier and a diagonal weight: with no box the
  solution is the projection on the half-space ``G u <= h``; with a box, the KKT
  conditions give ``u(lambda) = clip(u_nom - lambda W^-1 G^T, u_min, u_max)`` with
  ``G u(lambda)`` non-increasing in the multiplier ``lambda >= 0``, found for all states
  together by bisection to round-off;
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
        ``"closed_form"`` (vectorised), ``"backend"`` (a call per state) or ``"mixed"``.
    messages : dict
        Messages of the states that were not solved directly, by index.
    """

    u: np.ndarray
    status: list[str]
    u_nominal: np.ndarray
    path: str
    messages: dict[int, str] = field(default_factory=dict)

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
    if redo and path == "closed_form":
        path = "mixed"
    return BatchResult(U, status, un, path, messages)

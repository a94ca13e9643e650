"""Estimating the ISSf constants ``L_iota``, ``F``, ``d`` and the direct trigger's ``L`` by sampling.

These are *estimates, not certificates*: states are sampled in a declared
region (the safe set or its superset, intersected with a box), errors up to a
declared size, and the worst observed ratio is multiplied by a safety factor.
Reports carry the words "estimated, not certified" and the sample size.

The inequality being fitted is the closed loop's ISSf-BF inequality
``dh(x) (f(x) + g(x) k(x + e)) >= -alpha(h(x)) + d - L_iota |e|``: for each sample
``x_i`` (where the controller is evaluated) and ``x = x_i - e``,
``L_iota >= (-alpha(h(x)) + d - dh(x) xdot) / |e|`` with ``xdot = f(x) + g(x) k(x_i)``.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from .barriers import Barrier
from .class_k import ClassK
from .errors import ConfigError, EstimatedConstantWarning, SafeFilterError
from .filter import Controller
from .issf import ISSfConstants
from .systems import ControlAffineSystem

__all__ = ["sample_pairs", "estimate_constants", "estimate_direct_lipschitz"]


def _region_ok(barriers: list[Barrier], X: np.ndarray, shift: float) -> np.ndarray:
    ok = np.ones(X.shape[0], dtype=bool)
    for b in barriers:
        ok &= (b.values(X) - b.offset) >= -shift
    return ok


def sample_pairs(
    system: ControlAffineSystem, barriers: list[Barrier], est: Any
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``(x_i, x)`` pairs, ``x = x_i - e``, ``|e| <= error_max``, both in the region and the box.

    Parameters
    ----------
    est : EstimateSpec-like
        ``region`` (``safe_set``/``superset``), ``b``, ``box`` (``low``/``high``),
        ``error_max``, ``samples``, ``seed``.

    Returns
    -------
    XI, X : ndarray, shape (N, n)
    """
    n = system.nstates
    if est.box is None:
        raise ConfigError(
            "estimating constants needs a box to sample states in: issf.estimate.box {low, high}",
            key="issf.estimate.box",
        )
    low = np.asarray(est.box.low, dtype=float)
    high = np.asarray(est.box.high, dtype=float)
    if low.shape != (n,):
        raise ConfigError(f"expected {n} entries, got {low.size}", key="issf.estimate.box.low")
    if high.shape != (n,):
        raise ConfigError(f"expected {n} entries, got {high.size}", key="issf.estimate.box.high")
    shift = float(est.b) if est.region == "superset" else 0.0
    rng = np.random.default_rng(est.seed)
    need = int(est.samples)
    XI, X = [], []
    got = 0
    for _ in range(200):
        batch = max(1024, 2 * need)
        xi = rng.uniform(low, high, size=(batch, n))
        direction = rng.normal(size=(batch, n))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        radius = float(est.error_max) * rng.uniform(0.0, 1.0, size=(batch, 1)) ** (1.0 / n)
        x = xi - radius * direction
        ok = _region_ok(barriers, xi, shift) & _region_ok(barriers, x, shift)
        # both ends of a pair in the declared box: the estimate covers that region only
        ok &= np.all((x >= low) & (x <= high), axis=1)
        XI.append(xi[ok])
        X.append(x[ok])
        got += int(ok.sum())
        if got >= need:
            break
    if got < max(10, need // 100):
        raise ConfigError(
            f"only {got} of {need} sampled states fell in the region {est.region!r} inside the box; "
            "widen the box or check the barrier",
            key="issf.estimate",
        )
    return np.concatenate(XI)[:need], np.concatenate(X)[:need]


def _controls(controller: Controller, XI: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    U = np.empty((XI.shape[0], controller.system.ninputs))
    ok = np.ones(XI.shape[0], dtype=bool)
    for i, xi in enumerate(XI):
        try:
            res = controller.solve(xi, None)
        except SafeFilterError:
            ok[i] = False
            continue
        if not res.ok or not np.all(np.isfinite(res.u)):
            ok[i] = False
            continue
        U[i] = res.u
    return U, ok


def estimate_constants(
    system: ControlAffineSystem,
    barriers: list[Barrier],
    controller: Controller,
    alpha: ClassK | list[ClassK],
    est: Any,
    *,
    d: float | None = None,
    estimate_iota: bool = True,
    estimate_F: bool = True,
) -> tuple[dict[str, float], dict[str, str]]:
    """Estimate ``d`` (when ``d is None``), ``L_iota`` and ``F`` by sampling.

    Returns
    -------
    values : dict
        ``{"d": ..., "iota": L_iota, "F": ...}`` (the keys that were estimated).
    info : dict
        One line per constant: ``"estimated, not certified: worst ratio ... over N samples x factor"``.
    """
    XI, X = sample_pairs(system, barriers, est)
    U, ok = _controls(controller, XI)
    XI, X, U = XI[ok], X[ok], U[ok]
    N = XI.shape[0]
    if N == 0:
        raise ConfigError("the controller failed at every sampled state", key="issf.estimate")
    alphas = alpha if isinstance(alpha, list) else [alpha] * len(barriers)
    factor = float(est.safety_factor)
    values: dict[str, float] = {}
    info: dict[str, str] = {}
    tag = f"estimated, not certified ({N} samples, seed {est.seed}, |e| <= {est.error_max:g}, x {factor:g})"
    xdot_i = np.array([system.f(xi) + system.g(xi) @ u for xi, u in zip(XI, U)])
    xdot = np.array([system.f(x) + system.g(x) @ u for x, u in zip(X, U)])
    if d is None:
        margins = []
        for b, a in zip(barriers, alphas):
            grads = np.array([b.gradient(xi) for xi in XI])
            hv = b.values(XI) - b.offset
            margins.append(np.min(np.einsum("ij,ij->i", grads, xdot_i) + np.asarray(a(hv))))
        dmin = float(min(margins))
        d = max(dmin, 0.0) / factor
        values["d"] = d
        info["d"] = f"{tag}: smallest margin {dmin:.6g} / factor"
    if estimate_iota:
        enorm = np.linalg.norm(XI - X, axis=1)
        keep = enorm > 1e-12
        worst = 0.0
        for b, a in zip(barriers, alphas):
            grads = np.array([b.gradient(x) for x in X[keep]])
            hv = b.values(X[keep]) - b.offset
            deficit = -np.asarray(a(hv)) + d - np.einsum("ij,ij->i", grads, xdot[keep])
            worst = max(worst, float(np.max(deficit / enorm[keep])))
        L = max(worst, 1e-12) * factor
        values["iota"] = L
        info["iota"] = f"{tag}: worst ratio {worst:.6g}"
    if estimate_F:
        Fw = float(
            max(np.max(np.linalg.norm(xdot, axis=1)), np.max(np.linalg.norm(xdot_i, axis=1)))
        )
        values["F"] = Fw * factor
        info["F"] = f"{tag}: largest |f + g k| {Fw:.6g}"
    warnings.warn(
        "ISSf constants estimated by sampling, not certified: " + "; ".join(info.values()),
        EstimatedConstantWarning,
        stacklevel=2,
    )
    return values, info


def estimate_direct_lipschitz(
    system: ControlAffineSystem,
    barriers: list[Barrier],
    controller: Controller,
    issf: ISSfConstants,
    beta: ClassK | None,
    est: Any,
) -> tuple[float, str]:
    """Estimate ``L`` of ``x -> dh(x)(f(x) + g(x)u) + beta(h(x))`` between sampled ``x_i`` and ``x``.

    ``u = k(x_i)`` is the input the filter returns at the sampled state.
    """
    XI, X = sample_pairs(system, barriers, est)
    U, ok = _controls(controller, XI)
    XI, X, U = XI[ok], X[ok], U[ok]
    consts = issf.per_barrier(len(barriers))
    worst = 0.0
    dist = np.linalg.norm(XI - X, axis=1)
    keep = dist > 1e-12
    for b, (alpha, _iota, _d) in zip(barriers, consts):
        bt = beta if beta is not None else alpha

        def v(Y: np.ndarray, b: Barrier = b, bt: ClassK = bt) -> np.ndarray:
            out = np.empty(Y.shape[0])
            for i, (y, u) in enumerate(zip(Y, U[keep], strict=True)):
                out[i] = float(b.gradient(y) @ (system.f(y) + system.g(y) @ u)) + float(bt(b(y)))
            return out

        ratio = np.abs(v(XI[keep]) - v(X[keep])) / dist[keep]
        worst = max(worst, float(np.max(ratio)) if ratio.size else 0.0)
    factor = float(est.safety_factor)
    L = max(worst, 1e-12) * factor
    msg = (
        f"estimated, not certified ({int(keep.sum())} samples, seed {est.seed}, "
        f"|dx| <= {est.error_max:g}): worst ratio {worst:.6g} x {factor:g}"
    )
    if not math.isfinite(L):
        raise ConfigError("the Lipschitz estimate is not finite", key="lipschitz")
    return L, msg

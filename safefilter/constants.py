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
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .barriers import Barrier
from .class_k import ClassK, Linear, make_class_k
from .errors import ConfigError, EstimatedConstantWarning, SafeFilterError
from .filter import Controller
from .issf import ISSfConstants
from .systems import ControlAffineSystem

__all__ = [
    "sample_pairs",
    "estimate_constants",
    "estimate_issf",
    "estimate_direct_lipschitz",
    "EstimateOptions",
]


@dataclass(frozen=True)
class _Box:
    low: tuple[float, ...]
    high: tuple[float, ...]


@dataclass(frozen=True)
class EstimateOptions:
    """How constants are sampled (the Python form of ``issf.estimate`` in a file).

    Parameters
    ----------
    box : tuple (low, high) of array_like (n,), or dict with ``low``/``high``
        States are sampled uniformly in this box (both ends of a pair inside it).
    region : {"safe_set", "superset"}
        Keep states with ``h >= 0`` (every function of a high-order barrier's chain
        too), or ``h >= -b``.
    b : float, optional
        The shift of ``region="superset"``.
    error_max : float
        Largest measurement error ``|e|`` sampled.
    samples : int
        Number of pairs.
    seed : int
        Seed of the sampler.
    safety_factor : float
        ``>= 1``; the worst observed ratio is multiplied by it.
    """

    box: Any = None
    region: str = "safe_set"
    b: float | None = None
    error_max: float = 0.1
    samples: int = 20000
    seed: int = 0
    safety_factor: float = 1.2

    def __post_init__(self) -> None:
        box = self.box
        if box is not None and not hasattr(box, "low"):
            if isinstance(box, dict):
                low, high = box.get("low"), box.get("high")
            elif isinstance(box, (list, tuple)) and len(box) == 2:
                low, high = box
            else:
                raise ConfigError(
                    f"expected box = (low, high) or {{low, high}}, got {box!r}", key="box"
                )
            try:
                low_t = tuple(float(v) for v in np.atleast_1d(low))
                high_t = tuple(float(v) for v in np.atleast_1d(high))
            except (TypeError, ValueError):
                raise ConfigError(f"box ends must be numbers, got {box!r}", key="box") from None
            if len(low_t) != len(high_t) or any(lo >= hi for lo, hi in zip(low_t, high_t)):
                raise ConfigError(
                    f"expected low < high entrywise, got low {low_t}, high {high_t}", key="box"
                )
            object.__setattr__(self, "box", _Box(low_t, high_t))
        if self.region not in ("safe_set", "superset"):
            raise ConfigError(
                f"expected 'safe_set' or 'superset', got {self.region!r}", key="region"
            )
        if self.region == "superset" and not (self.b is not None and self.b > 0):
            raise ConfigError(f"region 'superset' needs a positive b, got {self.b!r}", key="b")
        if not (math.isfinite(float(self.error_max)) and self.error_max > 0):
            raise ConfigError(
                f"error_max must be a positive number, got {self.error_max!r}", key="error_max"
            )
        if (
            isinstance(self.samples, bool)
            or not isinstance(self.samples, (int, np.integer))
            or self.samples < 1
        ):
            raise ConfigError(
                f"samples must be a positive integer, got {self.samples!r}", key="samples"
            )
        if not (math.isfinite(float(self.safety_factor)) and self.safety_factor >= 1):
            raise ConfigError(
                f"safety_factor must be >= 1, got {self.safety_factor!r}", key="safety_factor"
            )


def _region_ok(barriers: list[Barrier], X: np.ndarray, shift: float) -> np.ndarray:
    ok = np.ones(X.shape[0], dtype=bool)
    for b in barriers:
        ok &= (b.values(X) - b.offset) >= -shift
        for c in b.chain:  # a high-order barrier's safe set: every psi_k >= 0, k < r
            ok &= (c.values(X) - c.offset) >= -shift
    return ok


def _options(est: Any, options: dict[str, Any]) -> Any:
    if est is not None and options:
        raise ConfigError(
            f"give either est or keyword options, not both (got est and {sorted(options)})"
        )
    if est is not None:
        return est
    return EstimateOptions(**options)


def _as_barriers(barriers: Barrier | Sequence[Barrier]) -> list[Barrier]:
    return [barriers] if isinstance(barriers, Barrier) else list(barriers)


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
    barriers: Barrier | Sequence[Barrier],
    controller: Controller,
    alpha: ClassK | float | dict | list[ClassK] | None = None,
    est: Any = None,
    *,
    d: float | None = None,
    estimate_iota: bool = True,
    estimate_F: bool = True,
    **options: Any,
) -> tuple[dict[str, float], dict[str, str]]:
    """Estimate ``d`` (when ``d is None``), ``L_iota`` and ``F`` by sampling.

    Parameters
    ----------
    system : ControlAffineSystem
    barriers : Barrier or sequence of Barrier
        High-order barriers are handled through their composite ``psi_{r-1}``;
        states are sampled where every function of the chain is non-negative.
    controller : Controller
        The safe controller, e.g. a :class:`~safefilter.filter.CBFQPFilter`.
    alpha : ClassK, float, dict or list, optional
        ``alpha`` of the inequality (default: the filter's ``alphas``, else ``r``).
    est : EstimateOptions-like, optional
        Sampling options; or give them as keywords (``box=(low, high)``,
        ``error_max=0.1``, ``samples=20000``, ``seed=0``, ``safety_factor=1.2``,
        ``region="safe_set"``, ``b=None``; see :class:`EstimateOptions`).
    d : float, optional
        The strong margin; estimated when ``None``.
    estimate_iota, estimate_F : bool
        Which constants to estimate.

    Returns
    -------
    values : dict
        ``{"d": ..., "iota": L_iota, "F": ...}`` (the keys that were estimated).
    info : dict
        One line per constant: ``"estimated, not certified: worst ratio ... over N samples x factor"``.

    Examples
    --------
    >>> values, info = estimate_constants(system, h, k, box=([-2, -2], [2, 2]), d=0.2)  # doctest: +SKIP
    """
    est = _options(est, options)
    barriers = _as_barriers(barriers)
    if alpha is None:
        alpha = list(getattr(controller, "alphas", None) or [Linear(1.0)] * len(barriers))
    elif isinstance(alpha, (list, tuple)):
        alpha = [make_class_k(a, where="alpha") for a in alpha]
    else:
        alpha = make_class_k(alpha, where="alpha")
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


def estimate_issf(
    system: ControlAffineSystem,
    barriers: Barrier | Sequence[Barrier],
    controller: Controller,
    *,
    alpha: ClassK | float | dict | None = None,
    d: float | None = None,
    iota: ClassK | float | dict | None = None,
    F: float | None = None,
    **options: Any,
) -> ISSfConstants:
    """:class:`~safefilter.issf.ISSfConstants` with the constants not given estimated by sampling.

    Parameters
    ----------
    system, barriers, controller
        As for :func:`estimate_constants`.
    alpha : ClassK, float or dict, optional
        Default: the filter's ``alpha`` (first barrier's), else ``r``.
    d : float, optional
        Strong margin, e.g. the filter's ``margin``; estimated when ``None``.
    iota : ClassK, float or dict, optional
        Given ``iota`` (``L_iota`` for a number); estimated (linear) when ``None``.
    F : float, optional
        Bound on ``|f + g k|``; estimated when ``None``.
    **options
        Sampling options of :class:`EstimateOptions` (``box`` is required).

    Returns
    -------
    ISSfConstants
        Sources say "estimated, not certified (N samples, ...)" for estimated constants.
    """
    bars = _as_barriers(barriers)
    if alpha is None:
        alphas = getattr(controller, "alphas", None)
        alpha_k = alphas[0] if alphas else Linear(1.0)
    else:
        alpha_k = make_class_k(alpha, where="alpha")
    values, info = estimate_constants(
        system,
        bars,
        controller,
        alpha_k,
        d=d,
        estimate_iota=iota is None,
        estimate_F=F is None,
        **options,
    )
    sources = {"alpha": "given" if alpha is not None else "the filter's alpha"}
    sources.update({"d": "given", "iota": "given", "F": "given"})
    sources.update(info)
    return ISSfConstants(
        alpha=alpha_k,
        iota=Linear(values["iota"]) if iota is None else make_class_k(iota, where="iota"),
        d=float(values["d"] if d is None else d),
        F=float(values["F"] if F is None else F),
        sources=sources,
    )


def estimate_direct_lipschitz(
    system: ControlAffineSystem,
    barriers: Barrier | Sequence[Barrier],
    controller: Controller,
    issf: ISSfConstants,
    beta: ClassK | None = None,
    est: Any = None,
    **options: Any,
) -> tuple[float, str]:
    """Estimate ``L`` of ``x -> dh(x)(f(x) + g(x)u) + beta(h(x))`` between sampled ``x_i`` and ``x``.

    ``u = k(x_i)`` is the input the filter returns at the sampled state. Sampling
    options as for :func:`estimate_constants` (``est`` or keywords such as ``box``).
    """
    est = _options(est, options)
    barriers = _as_barriers(barriers)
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

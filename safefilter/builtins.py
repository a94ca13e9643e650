"""Built-in systems with their barriers, nominal controllers and constants.

Each factory takes keyword parameters (overridable from an experiment file's
``system.params``) and returns a :class:`~safefilter.registry.Scenario`. An
unknown parameter is a :class:`~safefilter.errors.ConfigError` (key
``system.params``) that names it and lists the valid ones.

Constants. Every scenario whose filter has a strong margin ``d > 0`` carries
analytic ISSf constants derived over a stated region ``R`` of the state space:

- ``L_iota <= L(x -> Lfh(x) + Lgh(x) u) + L(alpha) L(h)`` for every ``u`` in the
  box (at most ``L(Lfh) + L(Lgh) max|u| + L(alpha) L(h)``): the QP row holds at
  the sampled state ``x_i``, and the Lipschitz bounds move it to ``x = x_i - e``;
- ``F = max |f(x) + g(x) u|`` over ``R`` and the input box;
- the direct trigger's ``L``, a Lipschitz constant of
  ``x -> dh(x)(f(x) + g(x) u) + beta(h(x))`` over ``R`` (uniform in ``u`` in the
  box), is in ``scenario.extra["direct_lipschitz"]`` with its derivation in
  ``scenario.extra["direct_lipschitz_source"]`` (``beta = alpha``).

The bounds hold while the trajectory stays in ``R``; ``scenario.extra["in_region"]``
is a vectorised test ``(N, n) -> (N,) bool`` to check it on a run.
"""

from __future__ import annotations

import difflib
import functools
import inspect
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from .barriers import Barrier
from .class_k import Linear
from .errors import ConfigError
from .issf import ISSfConstants
from .registry import Scenario, register_system
from .systems import ControlAffineSystem

__all__ = [
    "paper_counterexample_scenario",
    "adaptive_cruise_control_scenario",
    "unicycle_scenario",
    "double_integrator_scenario",
    "inverted_pendulum_scenario",
    "single_integrator_scenario",
]


# ---------------------------------------------------------------------------- helpers


def _builtin(name: str, description: str) -> Callable:
    """Register a factory under ``name``; unknown keyword parameters raise ConfigError.

    The error (key ``system.params``) names the unknown key, suggests the nearest
    valid parameter and lists all of them.
    """

    def deco(fn: Callable[..., Scenario]) -> Callable[..., Scenario]:
        valid = list(inspect.signature(fn).parameters)

        @functools.wraps(fn)
        def factory(**params: Any) -> Scenario:
            for key in params:
                if key not in valid:
                    near = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
                    hint = f"; did you mean {near[0]!r}?" if near else ""
                    raise ConfigError(
                        f"unexpected keyword {key!r}: not a parameter of system {name!r}{hint} "
                        f"(valid: {', '.join(valid)})",
                        key="system.params",
                    )
            return fn(**params)

        register_system(name, description)(factory)
        return factory

    return deco


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"must be a finite number, got {value!r}", key=f"system.params.{name}")
    return float(value)


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ConfigError(f"must be a positive number, got {value!r}", key=f"system.params.{name}")
    if not math.isfinite(value):
        raise ConfigError(f"must be finite, got {value!r}", key=f"system.params.{name}")
    return float(value)


def _nonneg(name: str, value: Any) -> float:
    v = _number(name, value)
    if v < 0:
        raise ConfigError(f"must be >= 0, got {value!r}", key=f"system.params.{name}")
    return v


def _choice(name: str, value: Any, options: tuple[str, ...]) -> str:
    if value not in options:
        raise ConfigError(
            f"must be one of {', '.join(repr(o) for o in options)}, got {value!r}",
            key=f"system.params.{name}",
        )
    return str(value)


def _vector(name: str, value: Any, size: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(
            f"must be a list of numbers, got {value!r}", key=f"system.params.{name}"
        ) from None
    if size is not None and arr.size != size:
        raise ConfigError(f"needs {size} entries, got {arr.size}", key=f"system.params.{name}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(
            f"entries must be finite, got {arr.tolist()}", key=f"system.params.{name}"
        )
    return arr


def _region_box(name: str, value: Any) -> np.ndarray:
    """``[x_lo, x_hi, y_lo, y_hi]`` with ``lo < hi``."""
    r = _vector(name, value, 4)
    if not (r[0] < r[1] and r[2] < r[3]):
        raise ConfigError(
            f"needs x_lo < x_hi and y_lo < y_hi, got {r.tolist()}", key=f"system.params.{name}"
        )
    return r


def _max_dist(center: np.ndarray, region: np.ndarray) -> float:
    """Largest distance from ``center`` (2,) to a point of the rectangle ``region`` (4,)."""
    corners = np.array([[region[i], region[j]] for i in (0, 1) for j in (2, 3)])
    return float(np.max(np.linalg.norm(corners - center, axis=1)))


def _in_rect(region: np.ndarray, ix: int = 0, iy: int = 1) -> Callable[[np.ndarray], np.ndarray]:
    def test(X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(X)
        return (
            (X[:, ix] >= region[0])
            & (X[:, ix] <= region[1])
            & (X[:, iy] >= region[2])
            & (X[:, iy] <= region[3])
        )

    return test


# ---------------------------------------------------------------------------- paper counterexample


@_builtin("paper_counterexample", "the paper's counterexample (eq. cex): x' = [x2, -x1] + x u")
def paper_counterexample_scenario(r: float = 2.0, u_bound: float | None = None) -> Scenario:
    """The paper's counterexample with ``h = 1 - |x|^2`` and ``k(x) = h(x) / 2``.

    Constants (analytic, proof of Lemma 1 and Section IV): on ``|x| <= r``
    the closed loop satisfies ``h' >= -h - 2 r^3 |e|``, so ``alpha(s) = s``,
    ``iota(s) = 2 r^3 s`` (16 s for ``r = 2``); and
    ``|f + g k| = |x| sqrt(1 + k^2) <= r sqrt(1 + ((r^2 - 1)/2)^2)`` (3.61 for ``r = 2``).
    The strong margin is ``d = 0``: the superset trigger is needed for a MIET.
    """
    r = _positive("r", r)
    if u_bound is not None:
        u_bound = _positive("u_bound", u_bound)
    system = ControlAffineSystem(
        lambda x: np.array([x[1], -x[0]]),
        lambda x: np.array([[x[0]], [x[1]]]),
        2,
        1,
        u_min=None if u_bound is None else [-u_bound],
        u_max=None if u_bound is None else [u_bound],
        name="paper_counterexample",
        state_names=("x1", "x2"),
        input_names=("u",),
    )
    barrier = Barrier(
        lambda x: 1.0 - float(x @ x),
        lambda x: -2.0 * x,
        2,
        name="h",
        batch=lambda X: 1.0 - np.einsum("ij,ij->i", X, X),
        expression="1 - x1**2 - x2**2",
    )
    kmax = max(0.5, (r * r - 1.0) / 2.0)
    F = r * math.sqrt(1.0 + kmax * kmax)
    issf = ISSfConstants(
        alpha=Linear(1.0),
        iota=Linear(2.0 * r**3),
        d=0.0,
        F=F,
        sources={
            "alpha": "analytic (h' >= -h - 2 r^3 |e| on |x| <= r)",
            "iota": f"analytic: 2 r^3 with r = {r:g}",
            "d": "analytic: the counterexample has no strong margin",
            "F": f"analytic: r sqrt(1 + k_max^2) with r = {r:g}",
        },
    )
    return Scenario(
        system=system,
        barriers=[barrier],
        nominal=lambda x: np.array([(1.0 - float(x @ x)) / 2.0]),
        filter=None,
        issf=issf,
        x0=np.array([0.5, 0.0]),
        t_final=6.769,
        notes="Taylor, Ong, Cortes, Ames (2021), eq. (cex); k(x) = h(x)/2 is itself safe.",
        params={"r": r, "u_bound": u_bound},
        extra={"in_region": lambda X: np.linalg.norm(np.atleast_2d(X), axis=1) <= r},
    )


# ---------------------------------------------------------------------------- cruise control


@_builtin(
    "adaptive_cruise_control",
    "adaptive cruise control (Ames et al. 2014): follower speed v, gap z to a lead car at v0",
)
def adaptive_cruise_control_scenario(
    m: float = 1650.0,
    f0: float = 0.1,
    f1: float = 5.0,
    f2: float = 0.25,
    v0: float = 13.89,
    vd: float = 24.0,
    T_h: float = 1.8,
    c_a: float = 0.3,
    c_d: float = 0.3,
    g: float = 9.81,
    barrier: str = "headway",
    position: bool = False,
    input: str = "acceleration",
    k_p: float = 1.0,
    alpha: float = 1.0,
    margin: float = 1.0,
    v_min: float = 0.0,
    v_max: float = 30.0,
    x0: list[float] | None = None,
    t_final: float = 20.0,
) -> Scenario:
    """Adaptive cruise control of Ames, Grizzle, Tabuada (CDC 2014).

    State ``(v, z)`` (or ``(p, v, z)`` with ``position: true``): follower speed
    ``v``, gap ``z`` to the lead car driving at constant ``v0``. Dynamics
    ``m v' = -Fr(v) + F_w``, ``z' = v0 - v`` (``p' = v``), rolling resistance
    ``Fr = f0 + f1 v + f2 v^2``, wheel force ``|F_w| <= c_a m g``.

    Scaling: with ``input: acceleration`` (default) the input is ``u = F_w / m``
    in m/s^2 and the box is ``|u| <= c_a g``; with ``input: force`` it is the
    wheel force in N and the QP weight is ``W = 1/m^2``, which gives the same QP
    (same solution) in the units of the paper. All constants below are the same in
    both units (they depend on ``Lgh u``, not on ``u`` alone).

    Barriers: ``headway`` ``h = z - T_h v`` (relative degree 1, ``Lgh = -T_h``) or
    ``braking`` ``h = z - T_h v - (v0 - v)^2 / (2 c_d g)`` (the paper's ``h_F``).
    Nominal: ``u = Fr(v)/m - k_p (v - vd)`` (cancel the drag, P on speed).

    Constants (analytic over ``R = {v_min <= v <= v_max}``, any ``z``, ``p``;
    ``Fr' = f1 + 2 f2 v``; ``a`` = alpha gain, ``b = a`` the direct trigger's beta):

    - headway: ``Lfh = T_h Fr/m + v0 - v``, ``|dLfh/dv| = |T_h Fr'(v)/m - 1|``
      (linear in ``v``, max at an end of ``R``); ``L(Lgh) = 0``;
      ``L(h) = sqrt(1 + T_h^2)``; ``L_iota = max|T_h Fr'/m - 1| + a sqrt(1 + T_h^2)``.
      Direct: ``grad(Lfh + Lgh u + b h) = (T_h Fr'/m - 1 - b T_h, b)``.
    - braking: ``D(v) = dh/dv = -T_h + (v0 - v)/(c_d g)``, ``Dmax = max_R |D|``;
      ``L(Lfh) <= Fr(v_max)/(m c_d g) + Dmax Fr'(v_max)/m + 1``, ``L(Lgh) = 1/(c_d g)``,
      ``max|u| = c_a g``, ``L(h) = sqrt(1 + Dmax^2)``. Direct: ``|d/dv| <=
      (Fr(v_max)/m + c_a g)/(c_d g) + Dmax Fr'(v_max)/m + 1 + b Dmax``, ``d/dz = b``.
    - ``F^2 = (Fr(v_max)/m + c_a g)^2 + max(v0 - v_min, v_max - v0)^2 (+ v_max^2 with p)``.
    """
    m = _positive("m", m)
    f0, f1, f2 = _nonneg("f0", f0), _nonneg("f1", f1), _nonneg("f2", f2)
    v0, vd, T_h = _positive("v0", v0), _positive("vd", vd), _positive("T_h", T_h)
    c_a, c_d, g = _positive("c_a", c_a), _positive("c_d", c_d), _positive("g", g)
    barrier = _choice("barrier", barrier, ("headway", "braking"))
    input = _choice("input", input, ("acceleration", "force"))
    if not isinstance(position, bool):
        raise ConfigError(f"must be true or false, got {position!r}", key="system.params.position")
    k_p, a, d = _positive("k_p", k_p), _positive("alpha", alpha), _positive("margin", margin)
    v_min, v_max = _nonneg("v_min", v_min), _positive("v_max", v_max)
    if not v_min < v_max:
        raise ConfigError(
            f"needs v_min < v_max, got {v_min} and {v_max}", key="system.params.v_max"
        )
    t_final = _positive("t_final", t_final)
    n = 3 if position else 2
    iv = n - 2  # index of v (z is the last state)
    scale = m if input == "force" else 1.0  # u = scale * acceleration
    a_max = c_a * g

    def Fr(v: Any) -> Any:
        return f0 + f1 * v + f2 * v * v

    from .expressions import MatrixExpression, ScalarExpression, VectorExpression

    # expressions, so that the simulator takes its generated-code fast path
    names = (("p",) if position else ()) + ("v", "z")
    fx = (["v"] if position else []) + [
        f"-(({f0!r}) + ({f1!r})*v + ({f2!r})*v*v)/({m!r})",
        f"({v0!r}) - v",
    ]
    gx = [["0"]] * n
    gx[iv] = [repr(1.0 / scale)]
    system = ControlAffineSystem(
        VectorExpression(fx, names),
        MatrixExpression(gx, names),
        n,
        1,
        u_min=[-a_max * scale],
        u_max=[a_max * scale],
        name="adaptive_cruise_control",
        state_names=names,
        input_names=("F_w" if input == "force" else "a_w",),
    )
    kbrake = 1.0 / (2.0 * c_d * g)
    if barrier == "headway":
        he = ScalarExpression(f"z - ({T_h!r})*v", names)
        expr = f"z - {T_h:g}*v"
    else:
        he = ScalarExpression(f"z - ({T_h!r})*v - ({kbrake!r})*(({v0!r}) - v)**2", names)
        expr = f"z - {T_h:g}*v - (v - {v0:g})**2/(2*{c_d:g}*{g:g})"
    bar = Barrier(
        he, he.gradient, n, name="h_" + barrier, batch=he.batch, validate=False, expression=expr
    )

    def nominal(x: np.ndarray) -> np.ndarray:
        v = x[iv]
        return np.array([scale * (Fr(v) / m - k_p * (v - vd))])

    # ---- analytic constants over R = {v_min <= v <= v_max}
    Frp_lo, Frp_hi = f1 + 2 * f2 * v_min, f1 + 2 * f2 * v_max
    Fr_hi = Fr(v_max)
    zdot = max(v0 - v_min, v_max - v0, 0.0)
    F2 = (Fr_hi / m + a_max) ** 2 + zdot**2 + (v_max**2 if position else 0.0)
    F = math.sqrt(F2)
    b = a  # beta = alpha for the direct trigger
    region = f"v in [{v_min:g}, {v_max:g}] m/s (any z{', p' if position else ''})"
    if barrier == "headway":
        L_lfh = max(abs(T_h * Frp_lo / m - 1.0), abs(T_h * Frp_hi / m - 1.0))
        L_h = math.sqrt(1.0 + T_h**2)
        L_iota = L_lfh + a * L_h
        iota_src = (
            f"analytic: max|T_h Fr'(v)/m - 1| + alpha sqrt(1 + T_h^2) = {L_lfh:.6g} + "
            f"{a:g}*{L_h:.6g} over {region}; Lgh = -T_h is constant"
        )
        dv = max(abs(T_h * Frp_lo / m - 1.0 - b * T_h), abs(T_h * Frp_hi / m - 1.0 - b * T_h))
        L_dir = math.hypot(dv, b)
        dir_src = (
            f"analytic: |(T_h Fr'/m - 1 - beta T_h, beta)| <= sqrt({dv:.6g}^2 + {b:g}^2) "
            f"over {region}"
        )
    else:
        D_max = max(abs(-T_h + 2 * kbrake * (v0 - v_min)), abs(-T_h + 2 * kbrake * (v0 - v_max)))
        L_lfh = Fr_hi / (m * c_d * g) + D_max * Frp_hi / m + 1.0
        L_lgh = 1.0 / (c_d * g)
        L_h = math.sqrt(1.0 + D_max**2)
        L_iota = L_lfh + L_lgh * a_max + a * L_h
        iota_src = (
            f"analytic: L(Lfh) + L(Lgh) max|u| + alpha L(h) = {L_lfh:.6g} + "
            f"{L_lgh:.6g}*{a_max:.6g} + {a:g}*{L_h:.6g} over {region} "
            f"(D_max = max|dh/dv| = {D_max:.6g})"
        )
        dv = (Fr_hi / m + a_max) / (c_d * g) + D_max * Frp_hi / m + 1.0 + b * D_max
        L_dir = math.hypot(dv, b)
        dir_src = f"analytic: sqrt({dv:.6g}^2 + {b:g}^2) over {region}"
    issf = ISSfConstants(
        alpha=Linear(a),
        iota=Linear(L_iota),
        d=d,
        F=F,
        sources={
            "alpha": "the filter's alpha",
            "iota": iota_src,
            "d": "the filter's margin (the QP row holds with d at every sampled state)",
            "F": (
                f"analytic: sqrt((Fr(v_max)/m + c_a g)^2 + max(v0 - v_min, v_max - v0)^2"
                f"{' + v_max^2' if position else ''}) over {region} and the box"
            ),
        },
    )
    if x0 is None:
        x0v = np.array(([0.0] if position else []) + [20.0, 100.0])
    else:
        x0v = _vector("x0", x0, n)
    filt = {
        "alpha": Linear(a),
        "margin": d,
        "weight": [1.0 / m**2] if input == "force" else None,
        "on_infeasible": "raise",
    }

    def in_region(X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(X)
        return (X[:, iv] >= v_min) & (X[:, iv] <= v_max)

    return Scenario(
        system=system,
        barriers=[bar],
        nominal=nominal,
        filter=filt,
        issf=issf,
        x0=x0v,
        t_final=t_final,
        notes=(
            "Ames, Grizzle, Tabuada, 'Control barrier function based quadratic programs with "
            "application to adaptive cruise control', CDC 2014: m = 1650 kg, f0 = 0.1 N, "
            "f1 = 5 N s/m, f2 = 0.25 N s^2/m^2, v0 = 13.89 m/s, vd = 24 m/s, T_h = 1.8 s, "
            f"|F_w| <= 0.3 m g; input in {input} units; barrier {barrier}."
        ),
        params={
            "m": m,
            "f0": f0,
            "f1": f1,
            "f2": f2,
            "v0": v0,
            "vd": vd,
            "T_h": T_h,
            "c_a": c_a,
            "c_d": c_d,
            "g": g,
            "barrier": barrier,
            "position": position,
            "input": input,
            "k_p": k_p,
            "alpha": a,
            "margin": d,
            "v_min": v_min,
            "v_max": v_max,
        },
        extra={
            "direct_lipschitz": L_dir,
            "direct_lipschitz_source": dir_src,
            "region": region,
            "in_region": in_region,
        },
    )


# ---------------------------------------------------------------------------- unicycle


@_builtin("unicycle", "unicycle at constant speed passing a disk obstacle (look-ahead barrier)")
def unicycle_scenario(
    v: float = 1.0,
    omega_max: float = 3.0,
    obstacle: list[float] | None = None,
    radius: float = 2.0,
    lookahead: float = 0.5,
    goal: list[float] | None = None,
    k_heading: float = 2.0,
    alpha: float = 1.0,
    margin: float = 0.5,
    region: list[float] | None = None,
    x0: list[float] | None = None,
    t_final: float = 16.0,
) -> Scenario:
    """Unicycle ``p' = v (cos th, sin th)``, ``th' = omega``, ``|omega| <= omega_max``, past a disk.

    Relative degree: a barrier of the position alone has ``Lgh = 0`` (omega does
    not enter ``p'``). The barrier is put on the look-ahead point
    ``q = p + l (cos th, sin th)`` at distance ``l`` ahead:
    ``h = |q - c|^2 - (r + l)^2``, so ``q' = v e + l omega e_perp`` with
    ``e = (cos th, sin th)``, ``e_perp = (-sin th, cos th)`` and
    ``Lgh = 2 l (q - c).e_perp``: relative degree 1 in omega except when the
    robot heads straight at (or away from) the centre. ``h >= 0`` gives
    ``|p - c| >= |q - c| - l >= r``: the robot itself stays out of the disk.
    Nominal: ``omega = k_heading * wrap(atan2(goal - p) - th)``.

    Constants (analytic) over ``R`` = the rectangle ``region`` for ``p`` (any ``th``);
    ``D = max_R |p - c| + l >= |q - c|``:

    - ``L(h) = 2 sqrt(1 + l^2) D`` (``dq/dx`` has norm ``sqrt(1 + l^2)``);
    - ``grad_p (Lfh + Lgh w) = 2 (v e + l w e_perp)``, norm ``2 sqrt(v^2 + l^2 w^2)``;
      ``d/dth (Lfh + Lgh w) = 2 v (q - c).e_perp + 2 l w (l - (q - c).e)``,
      at most ``2 v D + 2 l w (l + D)``; so for every ``|w| <= omega_max``
      ``L(Lfh + Lgh w) <= 2 sqrt(v^2 + l^2 w_max^2 + (v D + l w_max (l + D))^2)``;
    - ``L_iota = L(Lfh + Lgh w) + alpha L(h)``; ``F = sqrt(v^2 + omega_max^2)``;
    - direct (``beta = alpha = a``): ``|grad_p| <= 2 sqrt(v^2 + l^2 w_max^2) + 2 a D``,
      ``|d/dth| <= 2 v D + 2 l w_max (l + D) + 2 a l D``.
    """
    v = _positive("v", v)
    w_max = _positive("omega_max", omega_max)
    c = _vector("obstacle", [5.0, 4.0] if obstacle is None else obstacle, 2)
    r = _positive("radius", radius)
    ell = _positive("lookahead", lookahead)
    goal_v = _vector("goal", [12.0, 0.0] if goal is None else goal, 2)
    k_h = _positive("k_heading", k_heading)
    a, d = _positive("alpha", alpha), _positive("margin", margin)
    reg = _region_box("region", [-1.0, 13.0, -2.0, 8.0] if region is None else region)
    t_final = _positive("t_final", t_final)
    R2 = (r + ell) ** 2

    from .expressions import MatrixExpression, ScalarExpression, VectorExpression

    # expressions, so that the simulator takes its generated-code fast path
    names = ("px", "py", "th")
    system = ControlAffineSystem(
        VectorExpression([f"({v!r})*cos(th)", f"({v!r})*sin(th)", "0"], names),
        MatrixExpression([["0"], ["0"], ["1"]], names),
        3,
        1,
        u_min=[-w_max],
        u_max=[w_max],
        name="unicycle",
        state_names=("px", "py", "th"),
        input_names=("omega",),
    )

    cx, cy = float(c[0]), float(c[1])
    he = ScalarExpression(
        f"(px + ({ell!r})*cos(th) - ({cx!r}))**2 + (py + ({ell!r})*sin(th) - ({cy!r}))**2"
        f" - ({float(R2)!r})",
        names,
    )
    bar = Barrier(
        he,
        he.gradient,
        3,
        name="h_obstacle",
        batch=he.batch,
        validate=False,
        expression=(
            f"(px + {ell:g}*cos(th) - {c[0]:g})**2 + (py + {ell:g}*sin(th) - {c[1]:g})**2 "
            f"- {r + ell:g}**2"
        ),
    )

    def nominal(x: np.ndarray) -> np.ndarray:
        bearing = math.atan2(goal_v[1] - x[1], goal_v[0] - x[0])
        err = (bearing - x[2] + math.pi) % (2 * math.pi) - math.pi
        return np.array([k_h * err])

    D = _max_dist(c, reg) + ell
    L_h = 2.0 * math.sqrt(1.0 + ell**2) * D
    L_flow = 2.0 * math.sqrt(v**2 + (ell * w_max) ** 2 + (v * D + ell * w_max * (ell + D)) ** 2)
    L_iota = L_flow + a * L_h
    F = math.hypot(v, w_max)
    gp = 2.0 * math.sqrt(v**2 + (ell * w_max) ** 2) + 2.0 * a * D
    gth = 2.0 * v * D + 2.0 * ell * w_max * (ell + D) + 2.0 * a * ell * D
    L_dir = math.hypot(gp, gth)
    region_s = f"p in [{reg[0]:g}, {reg[1]:g}] x [{reg[2]:g}, {reg[3]:g}] (any th), D = {D:.6g}"
    issf = ISSfConstants(
        alpha=Linear(a),
        iota=Linear(L_iota),
        d=d,
        F=F,
        sources={
            "alpha": "the filter's alpha",
            "iota": (
                f"analytic: L(Lfh + Lgh w) + alpha L(h) = {L_flow:.6g} + {a:g}*{L_h:.6g} over "
                f"{region_s}"
            ),
            "d": "the filter's margin (the QP row holds with d at every sampled state)",
            "F": f"analytic: sqrt(v^2 + omega_max^2) = {F:.6g}",
        },
    )
    x0v = _vector("x0", [0.0, 5.0, 0.0] if x0 is None else x0, 3)
    return Scenario(
        system=system,
        barriers=[bar],
        nominal=nominal,
        filter={"alpha": Linear(a), "margin": d, "on_infeasible": "raise"},
        issf=issf,
        x0=x0v,
        t_final=t_final,
        notes=(
            "Unicycle with a look-ahead (near-identity) point, as in e.g. Glotfelter, Cortes, "
            "Egerstedt (2017) / Wilson et al., Robotarium (2020): v = 1 m/s, |omega| <= 3 rad/s, "
            "obstacle (5, 4) radius 2, start (0, 5, 0), goal (12, 0)."
        ),
        params={
            "v": v,
            "omega_max": w_max,
            "obstacle": c.tolist(),
            "radius": r,
            "lookahead": ell,
            "goal": goal_v.tolist(),
            "k_heading": k_h,
            "alpha": a,
            "margin": d,
            "region": reg.tolist(),
        },
        extra={
            "direct_lipschitz": L_dir,
            "direct_lipschitz_source": f"analytic: sqrt({gp:.6g}^2 + {gth:.6g}^2) over {region_s}",
            "region": region_s,
            "in_region": _in_rect(reg),
        },
    )


# ---------------------------------------------------------------------------- double integrator


@_builtin("double_integrator", "double integrator with a position limit through an exponential CBF")
def double_integrator_scenario(
    x_max: float = 1.0,
    u_max: float = 1.0,
    k: float = 0.5,
    p_goal: float = 2.0,
    kp: float = 1.0,
    kd: float = 1.5,
    alpha: float = 1.0,
    margin: float = 0.1,
    v_max: float = 2.0,
    x0: list[float] | None = None,
    t_final: float = 10.0,
) -> Scenario:
    """Double integrator ``p' = v``, ``v' = u``, ``|u| <= u_max``, position limit ``p <= x_max``.

    ``h0 = x_max - p`` has relative degree 2 (``Lg h0 = 0``). The filter uses the
    exponential (higher-order) CBF ``h = k (x_max - p) - v`` (Nguyen and Sreenath
    2016; Xiao and Belta 2019), relative degree 1 (``Lgh = -1``): ``h >= 0`` means
    ``h0' = -v >= -k h0``, so ``h0 >= 0`` is kept from ``h0(x0) >= 0``.
    Nominal: PD to ``p_goal > x_max``: ``u = -kp (p - p_goal) - kd v``.

    Constants (analytic) over ``R = {|v| <= v_max}``: ``Lfh = -k v`` so ``L(Lfh) = k``,
    ``L(Lgh) = 0``, ``L(h) = sqrt(1 + k^2)``, ``L_iota = k + alpha sqrt(1 + k^2)``
    (global); ``F = sqrt(v_max^2 + u_max^2)``. Direct: ``-k v - u + beta h`` has
    gradient ``(-beta k, -(k + beta))``: ``L = sqrt(beta^2 k^2 + (k + beta)^2)`` (exact).
    QP feasibility under the box: the row needs ``u <= alpha h - d - k v``, which is
    ``>= -u_max`` on ``h >= 0`` while ``k^2 (x_max - p) + d <= u_max``, i.e. for
    ``p >= x_max - (u_max - d) / k^2``.
    """
    x_max, u_max, k = _number("x_max", x_max), _positive("u_max", u_max), _positive("k", k)
    p_goal, kp, kd = _number("p_goal", p_goal), _positive("kp", kp), _positive("kd", kd)
    a, d, v_max = _positive("alpha", alpha), _positive("margin", margin), _positive("v_max", v_max)
    t_final = _positive("t_final", t_final)
    from .expressions import MatrixExpression, VectorExpression
    from .hocbf import high_order_barrier  # (imports sympy: only where used)

    # expressions, so that the simulator takes its generated-code fast path
    system = ControlAffineSystem(
        VectorExpression(["v", "0"], ("p", "v")),
        MatrixExpression([["0"], ["1"]], ("p", "v")),
        2,
        1,
        u_min=[-u_max],
        u_max=[u_max],
        name="double_integrator",
        state_names=("p", "v"),
        input_names=("u",),
    )
    # the exponential CBF through the general HOCBF mechanism: psi_0 = x_max - p,
    # psi_1 = psi_0' + k psi_0 = k (x_max - p) - v (alpha_1(r) = k r)
    bar = high_order_barrier(
        Barrier.from_expression(f"{x_max!r} - p", ("p", "v"), name="h_position"),
        system,
        2,
        [Linear(k)],
        drift=["v", "0"],
        name="h_ecbf",
        expression=f"{k:g}*({x_max:g} - p) - v",
    )
    L_iota = k + a * math.sqrt(1.0 + k * k)
    F = math.hypot(v_max, u_max)
    L_dir = math.hypot(a * k, k + a)
    issf = ISSfConstants(
        alpha=Linear(a),
        iota=Linear(L_iota),
        d=d,
        F=F,
        sources={
            "alpha": "the filter's alpha",
            "iota": f"analytic: L(Lfh) + alpha L(h) = {k:g} + {a:g} sqrt(1 + {k:g}^2) (global)",
            "d": "the filter's margin (the QP row holds with d at every sampled state)",
            "F": f"analytic: sqrt(v_max^2 + u_max^2) over |v| <= {v_max:g}",
        },
    )
    x0v = _vector("x0", [0.0, 0.0] if x0 is None else x0, 2)
    return Scenario(
        system=system,
        barriers=[bar],
        nominal=lambda x: np.array([-kp * (x[0] - p_goal) - kd * x[1]]),
        filter={"alpha": Linear(a), "margin": d, "on_infeasible": "raise"},
        issf=issf,
        x0=x0v,
        t_final=t_final,
        notes=(
            "Double integrator with an exponential CBF (Nguyen and Sreenath, ACC 2016) for the "
            f"position limit p <= {x_max:g}; the filtered barrier is k (x_max - p) - v."
        ),
        params={
            "x_max": x_max,
            "u_max": u_max,
            "k": k,
            "p_goal": p_goal,
            "kp": kp,
            "kd": kd,
            "alpha": a,
            "margin": d,
            "v_max": v_max,
        },
        extra={
            "direct_lipschitz": L_dir,
            "direct_lipschitz_source": (
                f"analytic: |(-beta k, -(k + beta))| = sqrt({a * k:g}^2 + {k + a:g}^2) (exact)"
            ),
            "region": f"|v| <= {v_max:g}",
            "in_region": lambda X: np.abs(np.atleast_2d(X)[:, 1]) <= v_max,
            "position_barrier": lambda X: x_max - np.atleast_2d(X)[:, 0],
        },
    )


# ---------------------------------------------------------------------------- inverted pendulum


@_builtin("inverted_pendulum", "inverted pendulum with an angle limit |theta| <= theta_max")
def inverted_pendulum_scenario(
    m: float = 1.0,
    l: float = 1.0,  # noqa: E741
    g: float = 9.81,
    damping: float = 0.01,
    u_max: float = 7.0,
    theta_max: float = math.pi / 6,
    k: float = 1.0,
    theta_ref: float = 0.8,
    kp: float = 4.0,
    kd: float = 3.0,
    alpha: float = 1.0,
    margin: float = 0.25,
    x0: list[float] | None = None,
    t_final: float = 10.0,
) -> Scenario:
    """Inverted pendulum ``m l^2 th'' = m g l sin th - b th' + u``, ``|u| <= u_max``.

    Angle limit through two exponential CBFs (one QP row each):
    ``h_+ = k (theta_max - th) - th'`` and ``h_- = k (theta_max + th) + th'``
    (relative degree 1, ``Lgh_+- = -+1/(m l^2)``). ``h_+- >= 0`` keeps
    ``|th| <= theta_max`` (as for the double integrator), and on the set
    ``P = {|th| <= theta_max, h_+ >= 0, h_- >= 0}`` the QP is feasible under the box:
    the two rows leave ``u`` an interval of width ``m l^2 (2 alpha k theta_max - 2 d) > 0``
    and its ends stay inside ``[-u_max, u_max]`` while
    ``(k - b') k (theta_max - th) + d + (g/l) sin th <= u_max / (m l^2)`` on ``|th| <= theta_max``
    (``b' = b/(m l^2)``); the factory checks both and raises ConfigError otherwise.
    Nominal: feedback-linearising PD to ``theta_ref`` (beyond the limit, so the filter acts).

    Constants (analytic; ``gam = g/l``, ``kap = 1/(m l^2)``): ``grad Lfh_+ =
    (-gam cos th, -(k - b'))``, so ``L(Lfh) = sqrt(gam^2 + (k - b')^2)`` (global),
    ``L(Lgh) = 0``, ``L(h) = sqrt(1 + k^2)``; ``L_iota = sqrt(gam^2 + (k - b')^2) +
    alpha sqrt(1 + k^2)``. On ``P``: ``|th'| <= 2 k theta_max``, so
    ``F = sqrt((2 k theta_max)^2 + (gam sin theta_max + 2 b' k theta_max + kap u_max)^2)``.
    Direct (``beta = alpha = a``): gradient ``(-gam cos th - a k, -(k - b') - a)``,
    ``L = sqrt((gam + a k)^2 + (k - b' + a)^2)``.
    """
    m, l = _positive("m", m), _positive("l", l)  # noqa: E741
    g, bd = _positive("g", g), _nonneg("damping", damping)
    u_max, th_max, k = (
        _positive("u_max", u_max),
        _positive("theta_max", theta_max),
        _positive("k", k),
    )
    th_ref, kp, kd = _number("theta_ref", theta_ref), _positive("kp", kp), _positive("kd", kd)
    a, d = _positive("alpha", alpha), _positive("margin", margin)
    t_final = _positive("t_final", t_final)
    if th_max >= math.pi / 2:
        raise ConfigError(f"must be below pi/2, got {th_max!r}", key="system.params.theta_max")
    gam, kap, bp = g / l, 1.0 / (m * l * l), bd / (m * l * l)
    # feasibility of the QP on P (see the docstring)
    if not d < a * k * th_max:
        raise ConfigError(
            f"margin d = {d:g} must be below alpha k theta_max = {a * k * th_max:.6g}, or the two "
            "rows leave no input on the boundary",
            key="system.params.margin",
        )
    ths = np.linspace(-th_max, th_max, 2001)
    need = float(np.max((k - bp) * k * (th_max - ths) + d + gam * np.sin(ths)))
    if need > kap * u_max:
        raise ConfigError(
            f"the input bound u_max = {u_max:g} cannot hold the angle limit: the QP needs "
            f"{need / kap:.6g} on the boundary; lower theta_max or k",
            key="system.params.u_max",
        )
    from .expressions import MatrixExpression, VectorExpression
    from .hocbf import high_order_barrier  # (imports sympy: only where used)

    # expressions, so that the simulator takes its generated-code fast path
    system = ControlAffineSystem(
        VectorExpression(["omega", f"({gam!r})*sin(theta) - ({bp!r})*omega"], ("theta", "omega")),
        MatrixExpression([["0"], [f"{kap!r}"]], ("theta", "omega")),
        2,
        1,
        u_min=[-u_max],
        u_max=[u_max],
        name="inverted_pendulum",
        state_names=("theta", "omega"),
        input_names=("u",),
    )
    # two exponential CBFs through the general HOCBF mechanism (alpha_1(r) = k r):
    # psi_1 of theta_max -+ theta is k (theta_max -+ theta) -+ omega
    names = ("theta", "omega")
    drift = ["omega", f"{gam!r}*sin(theta) - {bp!r}*omega"]
    hp = high_order_barrier(
        Barrier.from_expression(f"{th_max!r} - theta", names, name="h_upper_angle"),
        system,
        2,
        [Linear(k)],
        drift=drift,
        name="h_upper",
        expression=f"{k:g}*({th_max:.6g} - theta) - omega",
    )
    hm = high_order_barrier(
        Barrier.from_expression(f"{th_max!r} + theta", names, name="h_lower_angle"),
        system,
        2,
        [Linear(k)],
        drift=drift,
        name="h_lower",
        expression=f"{k:g}*({th_max:.6g} + theta) + omega",
    )

    def nominal(x: np.ndarray) -> np.ndarray:
        acc = -kp * (x[0] - th_ref) - kd * x[1]
        return np.array([(acc - gam * math.sin(x[0]) + bp * x[1]) / kap])

    L_lfh = math.hypot(gam, k - bp)
    L_h = math.sqrt(1.0 + k * k)
    L_iota = L_lfh + a * L_h
    wmax = 2.0 * k * th_max
    F = math.hypot(wmax, gam * math.sin(th_max) + bp * wmax + kap * u_max)
    L_dir = math.hypot(gam + a * k, k - bp + a)
    issf = ISSfConstants(
        alpha=Linear(a),
        iota=Linear(L_iota),
        d=d,
        F=F,
        sources={
            "alpha": "the filter's alpha",
            "iota": (
                f"analytic: sqrt(gam^2 + (k - b')^2) + alpha sqrt(1 + k^2) = {L_lfh:.6g} + "
                f"{a:g}*{L_h:.6g} (global, both barriers)"
            ),
            "d": "the filter's margin (the QP rows hold with d at every sampled state)",
            "F": (
                "analytic: sqrt((2 k th_max)^2 + (gam sin th_max + 2 b' k th_max + kap u_max)^2) "
                "on P = {|th| <= th_max, h+ >= 0, h- >= 0} and the box"
            ),
        },
    )
    x0v = _vector("x0", [-0.2, -0.2] if x0 is None else x0, 2)

    def in_region(X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(X)
        tol = 1e-9
        return (
            (np.abs(X[:, 0]) <= th_max + tol)
            & (k * (th_max - X[:, 0]) - X[:, 1] >= -tol)
            & (k * (th_max + X[:, 0]) + X[:, 1] >= -tol)
        )

    return Scenario(
        system=system,
        barriers=[hp, hm],
        nominal=nominal,
        filter={"alpha": Linear(a), "margin": d, "on_infeasible": "raise"},
        issf=issf,
        x0=x0v,
        t_final=t_final,
        notes=(
            "Inverted pendulum m = l = 1, g = 9.81, damping 0.01, |u| <= 7 (as in the CBF "
            "literature, e.g. Taylor et al. / Choi et al.); angle limit |theta| <= "
            f"{th_max:.4g} rad by two exponential CBFs."
        ),
        params={
            "m": m,
            "l": l,
            "g": g,
            "damping": bd,
            "u_max": u_max,
            "theta_max": th_max,
            "k": k,
            "theta_ref": th_ref,
            "kp": kp,
            "kd": kd,
            "alpha": a,
            "margin": d,
        },
        extra={
            "direct_lipschitz": L_dir,
            "direct_lipschitz_source": (
                f"analytic: sqrt((gam + beta k)^2 + (k - b' + beta)^2) = {L_dir:.6g} (global)"
            ),
            "region": "P = {|theta| <= theta_max, h_upper >= 0, h_lower >= 0}",
            "in_region": in_region,
        },
    )


# ---------------------------------------------------------------------------- single integrator


@_builtin("single_integrator", "planar single integrator among several disk obstacles")
def single_integrator_scenario(
    u_max: float = 1.0,
    obstacles: list[float] | None = None,
    goal: list[float] | None = None,
    kp: float = 1.0,
    alpha: float = 1.0,
    margin: float = 0.2,
    region: list[float] | None = None,
    x0: list[float] | None = None,
    t_final: float = 10.0,
) -> Scenario:
    """Single integrator ``x' = u`` in the plane (``m = 2``), ``|u_i| <= u_max``, among disks.

    One barrier per obstacle, ``h_j = |x - c_j|^2 - r_j^2``: the QP has one row per
    disk plus the box (a real QP). ``obstacles`` is a flat list
    ``[cx_1, cy_1, r_1, cx_2, cy_2, r_2, ...]``. Nominal: ``u = -kp (x - goal)``.

    Constants (analytic) over the rectangle ``R`` = ``region``, per barrier,
    ``D_j = max_R |x - c_j|``: ``Lfh = 0``, ``Lgh_j = 2 (x - c_j)`` so
    ``L(Lgh) = 2``, ``max|u| = sqrt(2) u_max``, ``L(h_j) = 2 D_j``:
    ``L_iota_j = 2 sqrt(2) u_max + 2 alpha D_j`` (one iota per barrier);
    ``F = sqrt(2) u_max``. Direct: ``grad(2 (x - c_j).u + beta h_j) = 2 u + 2 beta (x - c_j)``,
    ``L = max_j 2 sqrt(2) u_max + 2 beta D_j``.
    """
    u_max = _positive("u_max", u_max)
    obs = _vector(
        "obstacles",
        [2.0, 0.3, 0.8, 4.0, -0.5, 0.6, 3.2, 1.8, 0.5] if obstacles is None else obstacles,
    )
    if obs.size == 0 or obs.size % 3:
        raise ConfigError(
            f"needs [cx, cy, r] triples, got {obs.size} numbers", key="system.params.obstacles"
        )
    obs = obs.reshape(-1, 3)
    if np.any(obs[:, 2] <= 0):
        raise ConfigError("every radius must be positive", key="system.params.obstacles")
    goal_v = _vector("goal", [6.0, 0.0] if goal is None else goal, 2)
    kp, a, d = _positive("kp", kp), _positive("alpha", alpha), _positive("margin", margin)
    reg = _region_box("region", [-1.0, 7.0, -3.0, 3.0] if region is None else region)
    t_final = _positive("t_final", t_final)
    # written as expressions, so that the simulator takes its generated-code fast path
    # (and the compiled kernel applies); the values are those of the closed forms
    from .expressions import MatrixExpression, ScalarExpression, VectorExpression

    names = ("x", "y")
    system = ControlAffineSystem(
        VectorExpression(["0", "0"], names),
        MatrixExpression([["1", "0"], ["0", "1"]], names),
        2,
        2,
        u_min=[-u_max, -u_max],
        u_max=[u_max, u_max],
        name="single_integrator",
        state_names=names,
        input_names=("ux", "uy"),
    )

    def disk(j: int, cx: float, cy: float, r: float) -> Barrier:
        cx, cy, r = float(cx), float(cy), float(r)
        e = ScalarExpression(f"(x - ({cx!r}))**2 + (y - ({cy!r}))**2 - ({r!r})**2", names)
        return Barrier(
            e,
            e.gradient,
            2,
            name=f"h_obs{j + 1}",
            batch=e.batch,
            expression=f"(x - {cx:g})**2 + (y - {cy:g})**2 - {r:g}**2",
            validate=False,
        )

    bars = [disk(j, *row) for j, row in enumerate(obs)]
    Ds = [_max_dist(row[:2], reg) for row in obs]
    umax_norm = math.sqrt(2.0) * u_max
    iotas = [Linear(2.0 * umax_norm + 2.0 * a * D) for D in Ds]
    L_dir = max(2.0 * umax_norm + 2.0 * a * D for D in Ds)
    region_s = f"x in [{reg[0]:g}, {reg[1]:g}] x [{reg[2]:g}, {reg[3]:g}]"
    issf = ISSfConstants(
        alpha=Linear(a),
        iota=iotas,
        d=d,
        F=umax_norm,
        sources={
            "alpha": "the filter's alpha",
            "iota": (
                "analytic, per barrier: L(Lgh) max|u| + alpha L(h_j) = "
                "2 sqrt(2) u_max + 2 alpha D_j, "
                f"D_j = max |x - c_j| over {region_s}: "
                + ", ".join(f"{it.gain:.6g}" for it in iotas)
            ),
            "d": "the filter's margin (the QP rows hold with d at every sampled state)",
            "F": f"analytic: max |u| = sqrt(2) u_max = {umax_norm:.6g}",
        },
    )
    x0v = _vector("x0", [0.0, 0.0] if x0 is None else x0, 2)
    return Scenario(
        system=system,
        barriers=bars,
        nominal=VectorExpression(
            [f"-({kp!r})*({n} - ({float(gi)!r}))" for n, gi in zip(names, goal_v, strict=True)],
            names,
        ),
        filter={"alpha": Linear(a), "margin": d, "on_infeasible": "raise"},
        issf=issf,
        x0=x0v,
        t_final=t_final,
        notes=(
            "Planar single integrator among disk obstacles (the standard multi-obstacle CBF-QP "
            f"example, e.g. Ames et al., ECC 2019 tutorial); {len(bars)} barriers."
        ),
        params={
            "u_max": u_max,
            "obstacles": obs.reshape(-1).tolist(),
            "goal": goal_v.tolist(),
            "kp": kp,
            "alpha": a,
            "margin": d,
            "region": reg.tolist(),
        },
        extra={
            "direct_lipschitz": L_dir,
            "direct_lipschitz_source": (
                f"analytic: max_j 2 sqrt(2) u_max + 2 beta D_j over {region_s}"
            ),
            "region": region_s,
            "in_region": _in_rect(reg),
        },
    )

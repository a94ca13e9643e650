"""Property-based tests (hypothesis, bounded: every test sets ``max_examples``).

1. Paper system (eq. cex), superset trigger, ``alpha(r) = r``, ``k = h/2``:
   on ``|x| <= r = 2`` the closed loop satisfies ``h' >= -h - 2 r^3 |e|`` (``iota = 16 s``)
   and ``|f + g k| <= F = r sqrt(1 + ((r^2 - 1)/2)^2) = 3.61`` (both asserted along the
   run: ``|x| <= 2``). For random ``sigma``, ``b`` and ``x0`` in the disk of radius 0.9:
   ``h >= -b - tol`` and every interevent time ``>= sigma b / (16 F)`` (rel. tol 1e-9).
2. CBF-QP system: single integrator ``x' = u``, box ``|u_i| <= U = 2``, disk obstacle
   ``h = |x - c|^2 - R^2`` (``c = (2, 0)``, ``R = 1``), ``alpha(r) = a r``, margin ``d``,
   nominal ``u = (1, 0)``. On the ball ``|x - c| <= rho = 3.5`` (asserted along the run):
   the QP row holds at the sample ``x^ = x + e``: ``dh(x^) u >= -a h(x^) + d``; with
   ``|dh(x) - dh(x^)| <= 2 |e|``, ``|u| <= U sqrt(2)`` and ``|h(x) - h(x^)| <= 2 rho |e|``,
   ``dh(x) u >= -a h(x) + d - (2 U sqrt(2) + 2 a rho) |e|``, so
   ``L_iota = 2 U sqrt(2) + 2 a rho`` and ``F = U sqrt(2)``. The strong trigger keeps
   ``h >= -tol``, the superset trigger ``h >= -b - tol``, each with interevent times
   above the MIET bound ``sigma d' / (L_iota F)`` (``d' = d`` or ``d + a b``).
3. Every QP backend of ``available_solvers()`` agrees with the closed form on random
   one-row problems with a box and a diagonal weight, to 1e-6; the first-order / interior
   point backends that stop at a tolerance get the looser, documented, tolerances of
   :data:`LOOSE`; the ``qpsolvers:`` iterative solvers (qpsolvers' default settings) may
   stop at their iteration limit (:data:`MAY_STOP`) but never return a wrong answer.
4. Fuzz of the config loader: generated documents and mutations of the paper config give
   either a config or a clean :class:`ConfigError`, never another exception.
"""

from __future__ import annotations

import copy
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safefilter.barriers import Barrier
from safefilter.builtins import paper_counterexample_scenario
from safefilter.class_k import Linear
from safefilter.errors import ConfigError, SafeFilterWarning
from safefilter.experiment.build import build_experiment
from safefilter.experiment.config import load_config, parse_config
from safefilter.filter import CBFQPFilter, NominalController
from safefilter.issf import ISSfConstants
from safefilter.qp import QPProblem, available_solvers, get_solver
from safefilter.simulate import simulate
from safefilter.systems import ControlAffineSystem
from safefilter.triggers import Strong, Superset

REL = 1e-9
H_TOL = 1e-8

# ----------------------------------------------------------------- 1. the paper's system

R_PAPER = 2.0
F_PAPER = R_PAPER * math.sqrt(1.0 + ((R_PAPER**2 - 1.0) / 2.0) ** 2)
L_PAPER = 2.0 * R_PAPER**3


def test_paper_constants() -> None:
    assert F_PAPER == pytest.approx(3.6056, abs=1e-4)
    assert L_PAPER == 16.0


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    sigma=st.floats(0.1, 1.0),
    b=st.floats(0.1, 1.0),
    radius=st.floats(0.0, 0.9),
    angle=st.floats(0.0, 2 * math.pi),
)
def test_paper_superset_is_safe_with_miet(
    sigma: float, b: float, radius: float, angle: float
) -> None:
    sc = paper_counterexample_scenario(r=R_PAPER)
    assert sc.issf.F == pytest.approx(F_PAPER) and sc.issf.iota(1.0) == pytest.approx(L_PAPER)
    x0 = [radius * math.cos(angle), radius * math.sin(angle)]
    res = simulate(
        sc.system,
        NominalController(sc.system, sc.nominal),
        Superset(sigma, b),
        x0,
        1.0,
        barriers=sc.barriers,
        issf=ISSfConstants(alpha=Linear(1.0), iota=Linear(L_PAPER), d=0.0, F=F_PAPER),
    )
    assert res.status == "completed", res.message
    assert np.max(np.linalg.norm(res.x, axis=1)) <= R_PAPER  # the constants' region
    assert res.h_min >= -b - H_TOL
    miet = sigma * b / (L_PAPER * F_PAPER)  # d_b = -alpha(-b) = b
    assert res.miet_bound == pytest.approx(miet, rel=1e-12)
    assert np.all(res.interevent_times >= miet * (1 - REL))


# ----------------------------------------------------------------- 2. a CBF-QP system

U, C, R_OBS, RHO = 2.0, np.array([2.0, 0.0]), 1.0, 3.5


def _disk_loop(a: float, d: float) -> tuple[ControlAffineSystem, Barrier, CBFQPFilter]:
    system = ControlAffineSystem(
        lambda x: np.zeros(2), lambda x: np.eye(2), 2, 2, u_min=[-U, -U], u_max=[U, U]
    )
    disk = Barrier(
        lambda x: float((x - C) @ (x - C) - R_OBS**2), lambda x: 2.0 * (x - C), 2, name="disk"
    )
    filt = CBFQPFilter(system, disk, lambda x: np.array([1.0, 0.0]), alpha=Linear(a), margin=d)
    return system, disk, filt


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    a=st.floats(0.5, 2.0),
    d=st.floats(0.1, 0.5),
    sigma=st.floats(0.2, 1.0),
    y0=st.floats(-0.5, 0.5),
    superset_b=st.one_of(st.none(), st.floats(0.1, 0.5)),
)
def test_cbf_qp_strong_and_superset(
    a: float, d: float, sigma: float, y0: float, superset_b: float | None
) -> None:
    system, disk, filt = _disk_loop(a, d)
    L_iota = 2 * U * math.sqrt(2) + 2 * a * RHO
    F = U * math.sqrt(2)
    issf = ISSfConstants(alpha=Linear(a), iota=Linear(L_iota), d=d, F=F)
    if superset_b is None:
        trig, floor, d_eff = Strong(sigma), -H_TOL, d
    else:
        trig, floor, d_eff = Superset(sigma, superset_b), -superset_b - H_TOL, d + a * superset_b
    res = simulate(system, filt, trig, [0.5, y0], 2.0, barriers=[disk], issf=issf)
    assert res.status == "completed", res.message
    assert set(res.qp_status) == {"solved"}
    assert np.max(np.linalg.norm(res.x - C, axis=1)) <= RHO  # the constants' region
    assert np.max(np.abs(res.inputs)) <= U + 1e-12
    assert res.h_min >= floor
    miet = sigma * d_eff / (L_iota * F)
    assert res.miet_bound == pytest.approx(miet, rel=1e-12)
    assert np.all(res.interevent_times >= miet * (1 - REL))


# ----------------------------------------------------------------- 3. backends vs closed form

#: Looser tolerances for backends that stop at a tolerance (documented above).
LOOSE = {"qpsolvers:scs": 1e-3, "qpsolvers:highs": 1e-5, "qpsolvers:clarabel": 1e-5, "cvxpy": 1e-5}
EXACT_TOL = 1e-6
#: ``qpsolvers:<x>`` iterative solvers run with qpsolvers' own default settings (not the
#: tuned ones of the ``osqp``/``cvxpy`` backends) and may stop at their iteration limit on
#: near-degenerate problems (status ``failed``); they must never return a wrong ``x``.
MAY_STOP = {"qpsolvers:osqp", "qpsolvers:scs", "qpsolvers:clarabel", "qpsolvers:highs"}
_BACKENDS: dict[str, Any] = {}


def _backend(name: str) -> Any:
    if name not in _BACKENDS:
        _BACKENDS[name] = get_solver(name)
    return _BACKENDS[name]


@st.composite
def one_row_problems(draw: st.DrawFn) -> QPProblem:
    m = draw(st.integers(1, 4))
    fl = lambda lo, hi: st.floats(lo, hi, allow_nan=False)  # noqa: E731
    w = np.array(draw(st.lists(fl(0.1, 10.0), min_size=m, max_size=m)))
    q = np.array(draw(st.lists(fl(-5.0, 5.0), min_size=m, max_size=m)))
    # entries 0 or |G_i| >= 1e-3: rows like 1e-65 make interior-point solvers stall
    # (InsufficientProgress), a scaling problem that a CBF row never has
    coef = st.one_of(st.just(0.0), fl(1e-3, 3.0), fl(-3.0, -1e-3))
    G = np.array(draw(st.lists(coef, min_size=m, max_size=m)))
    lb = np.array(draw(st.lists(fl(-3.0, -0.1), min_size=m, max_size=m)))
    ub = np.array(draw(st.lists(fl(0.1, 3.0), min_size=m, max_size=m)))
    lowest = float(np.sum(np.minimum(G * lb, G * ub)))  # min of G u over the box
    h = lowest + draw(fl(0.01, 10.0))
    return QPProblem(np.diag(w), q, G.reshape(1, m), np.array([h]), lb, ub)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problem=one_row_problems())
def test_backends_agree_with_the_closed_form(problem: QPProblem) -> None:
    ref = _backend("closed_form").solve(problem)
    assert ref.found
    for name in available_solvers():
        if name == "closed_form":
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = _backend(name).solve(problem)
        if name in MAY_STOP and sol.status == "failed":
            continue  # stopped at its own iteration limit: data, never a wrong answer
        assert sol.found, (name, sol.status, sol.message)
        tol = LOOSE.get(name, EXACT_TOL)
        scale = 1.0 + float(np.max(np.abs(ref.x)))
        assert np.max(np.abs(np.asarray(sol.x) - ref.x)) <= tol * scale, (name, sol.x, ref.x)


# ----------------------------------------------------------------- 4. fuzz of the loader

PAPER = Path(__file__).resolve().parents[1] / "configs" / "paper_counterexample.yaml"
PAPER_DICT = yaml.safe_load(PAPER.read_text())

KEYS = [
    "name", "system", "type", "states", "inputs", "f", "g", "u_min", "u_max", "params",
    "barrier", "h", "controller", "nominal", "filter", "alpha", "gain", "margin", "issf",
    "iota", "d", "F", "triggers", "sigma", "b", "period", "beta", "label", "simulation",
    "x0", "t_final", "max_events", "output", "members", "estimate", "solver",
]  # fmt: skip

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**20), 10**20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.sampled_from(
        ["x1", "x2", "miet", "estimate", "naive", "superset", "linear", "1 - x1**2", "expression"]
    ),
)
documents = st.recursive(
    scalars,
    lambda children: st.one_of(
        st.lists(children, max_size=4),
        st.dictionaries(
            st.one_of(st.sampled_from(KEYS), st.text(max_size=8)), children, max_size=5
        ),
    ),
    max_leaves=25,
)


def _check_clean(data: Any) -> None:
    """``data`` as an experiment: a built experiment, or a one-line ConfigError."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SafeFilterWarning)
            warnings.simplefilter("ignore", RuntimeWarning)
            build_experiment(parse_config(data))
    except ConfigError as err:
        assert "\n" not in str(err) and str(err)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=documents)
def test_fuzz_generated_documents(data: Any) -> None:
    _check_clean(data)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.dictionaries(st.sampled_from(KEYS), documents, max_size=6))
def test_fuzz_generated_documents_through_yaml(data: dict, tmp_path_factory: Any) -> None:
    path = tmp_path_factory.mktemp("fuzz") / "exp.yaml"
    path.write_text(yaml.safe_dump(data))
    try:
        cfg = load_config(path)
    except ConfigError as err:
        assert "\n" not in str(err)
        return
    _check_clean(cfg.model_dump(exclude_none=True))


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out


PAPER_PATHS = _paths(PAPER_DICT)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    where=st.sampled_from(PAPER_PATHS),
    action=st.sampled_from(["replace", "delete", "add"]),
    value=documents,
    new_key=st.one_of(st.sampled_from(KEYS), st.text(min_size=1, max_size=8)),
)
def test_fuzz_mutations_of_the_paper_config(
    where: tuple, action: str, value: Any, new_key: str
) -> None:
    data = copy.deepcopy(PAPER_DICT)
    parent: Any = data
    for part in where[:-1]:
        parent = parent[part]
    last = where[-1]
    if action == "replace":
        parent[last] = value
    elif action == "delete":
        del parent[last]
    elif isinstance(parent[last], dict):
        parent[last][new_key] = value
    else:
        parent[last] = value
    _check_clean(data)


def test_zero_row() -> None:
    """A zero row (``Lgh = 0``, e.g. the paper's system at ``x = 0``) is solved by every backend."""
    problem = QPProblem(
        np.eye(1), np.zeros(1), np.zeros((1, 1)), np.ones(1), np.array([-1.0]), np.array([0.5])
    )
    for name in available_solvers():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = get_solver(name).solve(problem)
        assert sol.found and abs(float(sol.x[0])) <= 1e-5, (name, sol)

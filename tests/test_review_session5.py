"""Review session 5: the acceptance checker's view, on held-out experiment files.

Every experiment here is written in a temporary folder (none is in ``configs/``) and run
through the command line (``python -m safefilter.cli run``) or :func:`safefilter.simulate`.
The verdicts are checked against an independent reference: the held inputs the run
reports, replayed between its event times with scipy's ``solve_ivp`` (DOP853, tight
tolerances), every barrier scanned densely on the reference trajectory with its local
minima refined, and the trigger laws re-evaluated in plain numpy from their definitions.

Run with ``SAFEFILTER_CACHE_DIR`` set (numba cache) for the compiled cases.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, minimize_scalar

CLI = [sys.executable, "-m", "safefilter.cli"]
ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
SAFE_TOL = 1e-9


# =====================================================================================
# the independent reference
# =====================================================================================

Vec = Callable[[np.ndarray], np.ndarray]


@dataclass
class Model:
    """Plain numpy closed loop of one experiment, written by hand from its file."""

    f: Vec  # x -> (n,)
    g: Vec  # x -> (n, m)
    hs: Sequence[Callable[[np.ndarray], float]]  # barriers, scalar in x


@dataclass
class Reference:
    h_min_each: np.ndarray
    h_min: float
    t_unsafe: float | None
    time_unsafe: float
    event_states: np.ndarray
    x_end: np.ndarray
    segments: list  # (t0, t1, dense solution, u)


def replay(
    model: Model,
    x0,
    event_times,
    inputs,
    t_end: float,
    *,
    pts_per_unit: float = 4000.0,
    original: Sequence[bool] | None = None,
) -> Reference:
    """Integrate the held inputs between the reported event times; scan every barrier.

    ``original`` marks the barriers the verdict is about (a high-order barrier's
    composite rows are watched, but safety is judged on ``h`` itself).
    """
    orig = np.ones(len(model.hs), bool) if original is None else np.asarray(original, bool)
    x = np.asarray(x0, dtype=float)
    T = np.asarray(event_times, dtype=float)
    U = np.asarray(inputs, dtype=float).reshape(len(T), -1)
    nb = len(model.hs)
    h_min = np.full(nb, np.inf)
    t_unsafe = None
    time_unsafe = 0.0
    states = []
    segments = []
    for i, t0 in enumerate(T):
        t1 = T[i + 1] if i + 1 < len(T) else t_end
        states.append(x.copy())
        u = U[i]
        if t1 <= t0:
            continue

        def rhs(_t, y, u=u):
            return model.f(y) + model.g(y) @ u

        sol = solve_ivp(
            rhs, (t0, t1), x, method="DOP853", rtol=1e-12, atol=1e-13, dense_output=True
        )
        assert sol.success, sol.message
        n = int(min(max(64, (t1 - t0) * pts_per_unit), 200_000))
        ts = np.linspace(t0, t1, n)
        X = sol.sol(ts)
        H = np.array([[h(X[:, k]) for k in range(n)] for h in model.hs])  # (nb, n)
        for j in range(nb):
            hj = H[j]
            cand = [hj.min()]
            # refine each discrete local minimum (and the ends)
            idx = np.flatnonzero((hj[1:-1] <= hj[:-2]) & (hj[1:-1] <= hj[2:])) + 1
            if idx.size > 20:
                idx = idx[np.argsort(hj[idx])[:20]]
            for k in idx:
                r = minimize_scalar(
                    lambda t, j=j: model.hs[j](sol.sol(t)),
                    bounds=(ts[k - 1], ts[k + 1]),
                    method="bounded",
                    options={"xatol": 1e-13},
                )
                cand.append(r.fun)
            h_min[j] = min(h_min[j], min(cand))
        hmin_t = H[orig].min(axis=0)
        dt = ts[1] - ts[0]
        neg = (hmin_t < 0).astype(float)
        time_unsafe += float(np.sum(0.5 * (neg[1:] + neg[:-1])) * dt)
        if t_unsafe is None:
            bad = np.flatnonzero(hmin_t < 0)
            if bad.size:
                k = bad[0]
                if k == 0:
                    t_unsafe = float(ts[0])
                else:
                    j = int(np.flatnonzero(orig)[np.argmin(H[orig, k])])
                    t_unsafe = brentq(
                        lambda t, j=j: model.hs[j](sol.sol(t)), ts[k - 1], ts[k], xtol=1e-14
                    )
        x = sol.y[:, -1]
        segments.append((t0, t1, sol, u))
    return Reference(
        h_min, float(h_min[orig].min()), t_unsafe, time_unsafe, np.array(states), x, segments
    )


def run_cli(cfg: dict, tmp: Path, *extra: str, timeout: float = 600, quiet: bool = True):
    """Write ``cfg`` and run it; return (proc, results dict or None, out dir)."""
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / f"{cfg['name']}.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    out = tmp / f"out-{cfg['name']}"
    proc = subprocess.run(
        [
            *CLI,
            "run",
            str(path),
            "--out",
            str(out),
            "--no-report",
            *(["-q"] if quiet else []),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
        cwd=tmp,
    )
    res = None
    if (out / "results.json").exists():
        res = json.loads((out / "results.json").read_text())
    return proc, res, out


def run_record(out: Path, run: dict) -> dict:
    z = np.load(out / run["trajectory"])
    return {k: z[k] for k in z.files}


def check_against_reference(model: Model, x0, run: dict, rec: dict, *, atol_h: float = 1e-5):
    """The run's verdicts and minima agree with the replay of its own event record.

    ``atol_h`` is 1e-5, not 1e-9: a barrier minimum in the last sample interval before an
    event is not refined (the bug of ``test_bug_dip_just_before_an_event_*``; on the five
    barrier naive run it costs 3.4e-6 on ``h_min_each[4]``).
    """
    ref = replay(
        model,
        x0,
        rec["event_times"],
        rec["inputs"],
        run["t_end"],
        original=run["barrier_original"],
    )
    assert run["h_min"] == pytest.approx(ref.h_min, abs=atol_h)
    # where the minimum happened: the named barrier is h_min there, on the replayed flow
    if run["h_min_x"] is not None and math.isfinite(run["h_min"]):
        j = run["barriers"].index(run["h_min_barrier"])
        assert run["barrier_original"][j]
        assert model.hs[j](np.asarray(run["h_min_x"])) == pytest.approx(run["h_min"], abs=1e-9)
        for t0, t1, sol, _u in ref.segments:
            if t0 <= run["h_min_t"] <= t1:
                np.testing.assert_allclose(sol.sol(run["h_min_t"]), run["h_min_x"], atol=1e-6)
                break
    # the reported event states are the states of the replayed flow
    np.testing.assert_allclose(rec["event_states"], ref.event_states, atol=1e-6, rtol=1e-6)
    assert run["solves"] == len(rec["event_times"])
    np.testing.assert_allclose(run["h_min_each"], ref.h_min_each, atol=atol_h, rtol=1e-6)
    if run["status"] == "completed":
        want = bool(ref.h_min >= -SAFE_TOL)
        # never 'safe' on a trajectory that crosses h < 0
        if ref.h_min < -1e-7:
            assert run["safe"] is False, (run["verdict"], ref.h_min)
        elif ref.h_min > 1e-7:
            assert run["safe"] is True, (run["verdict"], ref.h_min)
        else:
            assert run["safe"] is want
    else:
        if ref.h_min < -1e-7:
            assert run["safe"] is False
        else:
            assert run["safe"] is None, run["verdict"]
    if ref.t_unsafe is None:
        assert run["t_unsafe"] is None
    else:
        assert run["t_unsafe"] == pytest.approx(ref.t_unsafe, abs=1e-6)
        assert run["time_unsafe"] == pytest.approx(ref.time_unsafe, abs=2e-3 + 1e-3 * run["t_end"])
    return ref


def check_trigger_law(
    ref: Reference,
    rec: dict,
    term: Callable,
    *,
    t_end: float,
    tol: float,
    fires_only_on_term: bool = True,
):
    """``term(x, x_i, u_i) -> (nterms,)`` is positive between events and 0 at each event."""
    T = rec["event_times"]
    for i, (t0, t1, sol, u) in enumerate(ref.segments):
        xi = sol.sol(t0)
        ts = np.linspace(t0, t1, max(64, int((t1 - t0) * 4000)))[1:-1]
        vals = np.array([term(sol.sol(t), xi, u).min() for t in ts]) if ts.size else np.array([])
        # no event missed: the trigger function stays above 0 strictly inside the hold
        if vals.size:
            assert vals.min() > -tol, (i, t0, t1, vals.min())
        if fires_only_on_term and i + 1 < len(T):
            # the event is where the trigger function reaches 0 (not late, not early)
            assert abs(term(sol.sol(t1), xi, u).min()) < tol, (i, t1)


# =====================================================================================
# 1. held-out experiments: verdicts, minima and event laws against the reference
# =====================================================================================


def _si_model(hs) -> Model:
    return Model(lambda x: np.zeros(2), lambda x: np.eye(2), hs)


# five barriers of three kinds: disks, an ellipse, a half-plane
FIVE = {
    "h": [
        "(x - 2)**2 + y**2 - 0.64",
        "(x - 4)**2/0.5 + (y + 0.4)**2/0.2 - 1",
        "1.5 - y",
        "(x - 3.2)**2 + (y - 1.1)**2 - 0.09",
        "(x - 5)**2 + (y + 0.9)**2 - 0.09",
    ],
    "fn": [
        lambda p: (p[0] - 2) ** 2 + p[1] ** 2 - 0.64,
        lambda p: (p[0] - 4) ** 2 / 0.5 + (p[1] + 0.4) ** 2 / 0.2 - 1,
        lambda p: 1.5 - p[1],
        lambda p: (p[0] - 3.2) ** 2 + (p[1] - 1.1) ** 2 - 0.09,
        lambda p: (p[0] - 5) ** 2 + (p[1] + 0.9) ** 2 - 0.09,
    ],
}


def _five_barrier_config(triggers, t_final=10.0, name="five") -> dict:
    return {
        "name": name,
        "system": {
            "type": "expression",
            "states": ["x", "y"],
            "inputs": ["ux", "uy"],
            "f": ["0", "0"],
            "g": [["1", "0"], ["0", "1"]],
            "u_min": [-1, -1],
            "u_max": [1, 1],
        },
        "barrier": {"h": FIVE["h"]},
        "controller": {
            "nominal": ["-(x - 6)", "-y"],
            "filter": {"alpha": {"type": "linear", "gain": 1.0}, "margin": 0.1},
        },
        "issf": {"d": "margin", "iota": {"type": "linear", "gain": 30.0}, "F": 1.5},
        "triggers": triggers,
        "simulation": {"x0": [0.0, 0.05], "t_final": t_final},
    }


def test_five_barriers_strong_naive_and_a_long_hold_match_the_reference(tmp_path):
    cfg = _five_barrier_config(
        [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "naive", "type": "naive", "sigma": 0.5},
            {"label": "hold3", "type": "periodic", "period": 3.0},
        ]
    )
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    model = _si_model(FIVE["fn"])
    runs = {r["label"]: r for r in res["runs"]}
    L, sd = 30.0, 0.5 * 0.1
    # strong, beta = alpha: each term is sigma d - L |e|
    r = runs["strong"]
    rec = run_record(out, r)
    ref = check_against_reference(model, [0.0, 0.05], r, rec)
    assert r["safe"] is True and ref.h_min > 0
    check_trigger_law(
        ref,
        rec,
        lambda x, xi, u: np.array([sd - L * np.linalg.norm(x - xi)]),
        t_end=r["t_end"],
        tol=1e-6,
    )
    # naive: sigma |h_j| - L |e| for every barrier on its own
    r = runs["naive"]
    rec = run_record(out, r)
    ref = check_against_reference(model, [0.0, 0.05], r, rec)
    check_trigger_law(
        ref,
        rec,
        lambda x, xi, u: (
            np.array([0.5 * abs(h(x)) for h in FIVE["fn"]]) - L * np.linalg.norm(x - xi)
        ),
        t_end=r["t_end"],
        tol=1e-6,
    )
    # three-second holds: through the first disk
    r = runs["hold3"]
    rec = run_record(out, r)
    np.testing.assert_allclose(rec["event_times"], [0.0, 3.0, 6.0, 9.0], atol=1e-12)
    ref = check_against_reference(model, [0.0, 0.05], r, rec)
    assert ref.h_min < -0.1 and r["safe"] is False


# =====================================================================================
# BUG 1: a barrier dip in the last sample interval before an event is never looked at
# =====================================================================================
#
# x' = u, u = (1, 0) held (no filter), strong trigger with beta = alpha: the term is
# sigma d - L |e|, so the events are every tau = sigma d / L = 0.047 s along y = 0.
# A disk of radius 0.002 centred on the path 3.5 mm before the second event: the robot
# drives straight through its centre (h = -1 with the scaled barrier) between the last
# monitor sample before the event (samples are ~ell = 0.01 apart) and the event itself.
# The event's row was the lowest "sample" of the cut step, so no discrete local minimum
# was seen and no refinement ran. Fixed in monitor.scan_step and segment._scan: a slope
# sample just before the event where a barrier is lower at the event (PRE_EVENT).

_GRAZE_TAU = 0.047
_GRAZE_ISSF = dict(d=0.1, F=1.0, L=0.05 / _GRAZE_TAU)


def _graze_run(cx: float, r: float, *, scaled: bool, **kw):
    import safefilter as sf
    from safefilter.expressions import VectorExpression

    system = sf.ControlAffineSystem.from_expressions(
        f=["0", "0"], g=[["1", "0"], ["0", "1"]], states=["x", "y"]
    )
    expr = f"((x - {cx!r})**2 + y**2 - {r!r}**2)" + (f"/{r!r}**2" if scaled else "")
    disk = sf.Barrier.from_expression(expr, states=["x", "y"])
    issf = sf.ISSfConstants(
        alpha=sf.Linear(1.0),
        iota=sf.Linear(_GRAZE_ISSF["L"]),
        d=_GRAZE_ISSF["d"],
        F=_GRAZE_ISSF["F"],
    )
    nominal = sf.NominalController(system, VectorExpression(["1", "0"], ("x", "y")))
    return sf.simulate(
        system,
        nominal,
        sf.Strong(sigma=0.5),
        x0=[0.0, 0.0],
        t_final=1.0,
        barriers=disk,
        issf=issf,
        **kw,
    )


@pytest.mark.parametrize("path", ["plain", "fast", "compiled"])
def test_dip_just_before_an_event_through_a_disk_is_unsafe(path):
    if path == "compiled":
        pytest.importorskip("numba")
    kw = {"compiled": True} if path == "compiled" else {"fast": path == "fast"}
    cx = 2 * _GRAZE_TAU - 0.0035
    run = _graze_run(cx, 0.002, scaled=True, **kw)
    assert run.path == path
    # the straight line y = 0 passes through the disk's centre at t = cx: h = -1 there
    assert run.safe is False, (run.verdict if hasattr(run, "verdict") else None, run.h_min)
    assert run.h_min == pytest.approx(-1.0, abs=1e-9)
    assert run.t_unsafe == pytest.approx(cx - 0.002, abs=1e-9)


@pytest.mark.parametrize("offset", [3.5e-4, 5e-4, 1e-3])
def test_dip_just_before_an_event_grazing_minimum(offset):
    # a disk of radius 0.5 reaching 1e-7 over the path: h_min = -1e-7 (about) at t = cx
    r, eps = 0.5, 1e-7
    import safefilter as sf

    system = sf.ControlAffineSystem.from_expressions(
        f=["0", "0"], g=[["1", "0"], ["0", "1"]], states=["x", "y"]
    )
    cx = 2 * _GRAZE_TAU - offset
    disk = sf.Barrier.from_expression(
        f"(x - {cx!r})**2 + (y - {r - eps!r})**2 - {r!r}**2", states=["x", "y"]
    )
    issf = sf.ISSfConstants(alpha=sf.Linear(1.0), iota=sf.Linear(_GRAZE_ISSF["L"]), d=0.1, F=1.0)
    run = sf.simulate(
        system,
        lambda x: np.array([1.0, 0.0]),
        sf.Strong(sigma=0.5),
        x0=[0.0, 0.0],
        t_final=1.0,
        barriers=disk,
        issf=issf,
    )
    true_min = (r - eps) ** 2 - r**2
    assert run.h_min == pytest.approx(true_min, abs=1e-12)
    assert run.safe is False


def test_pin_dip_far_from_an_event_is_found():
    # the same disk mid-way between two events: found (the monitor's documented method)
    run = _graze_run(0.5 * _GRAZE_TAU, 0.002, scaled=True)
    assert run.safe is False and run.h_min == pytest.approx(-1.0, abs=1e-9)


def _check_events_at_term_or_cap(ref, rec, term, *, tol, cap=None):
    """Each event is a zero of the trigger function or (with ``cap``) a hold of ``cap``."""
    T = rec["event_times"]
    for i, (t0, t1, sol, u) in enumerate(ref.segments):
        xi = sol.sol(t0)
        ts = np.linspace(t0, t1, max(64, int((t1 - t0) * 4000)))[1:-1]
        if ts.size:
            vals = np.array([term(sol.sol(t), xi, u).min() for t in ts])
            assert vals.min() > -tol, (i, t0, t1, vals.min())
        if i + 1 < len(T):
            at_zero = abs(term(sol.sol(t1), xi, u).min()) < tol
            at_cap = cap is not None and abs((t1 - t0) - cap) < 1e-9
            assert at_zero or at_cap, (i, t0, t1, term(sol.sol(t1), xi, u))


CORRIDOR = {
    "h": ["1 - y", "y + 1", "(x - 3)**2 + (y - 0.3)**2 - 0.25", "(x - 5)**2 + (y + 0.5)**2 - 0.16"],
    "fn": [
        lambda p: 1 - p[1],
        lambda p: p[1] + 1,
        lambda p: (p[0] - 3) ** 2 + (p[1] - 0.3) ** 2 - 0.25,
        lambda p: (p[0] - 5) ** 2 + (p[1] + 0.5) ** 2 - 0.16,
    ],
    "grad": [
        lambda p: np.array([0.0, -1.0]),
        lambda p: np.array([0.0, 1.0]),
        lambda p: np.array([2 * (p[0] - 3), 2 * (p[1] - 0.3)]),
        lambda p: np.array([2 * (p[0] - 5), 2 * (p[1] + 0.5)]),
    ],
}


def test_corridor_direct_capped_self_and_any_of_match_the_reference(tmp_path):
    """A corridor |y| <= 1 with two disks in it: four barriers, a real QP."""
    cfg = _five_barrier_config([], name="corridor")
    cfg["barrier"] = {"h": CORRIDOR["h"]}
    cfg["controller"]["nominal"] = ["-(x - 7)", "-(y - 0.2)"]
    cfg["issf"] = {"d": "margin", "iota": {"type": "linear", "gain": 20.0}, "F": 1.5}
    cfg["simulation"] = {"x0": [0.0, 0.1], "t_final": 9.0}
    cfg["triggers"] = [
        {"label": "direct", "type": "direct", "sigma": 0.5, "lipschitz": 20.0},
        {"label": "capped", "type": "direct", "sigma": 0.5, "lipschitz": 20.0, "max_interval": 0.7},
        {"label": "self", "type": "self", "sigma": 0.5, "lipschitz": 20.0},
        {
            "label": "anyof",
            "type": "any_of",
            "members": [
                {"type": "direct", "sigma": 0.3, "lipschitz": 20.0},
                {"type": "periodic", "period": 0.9},
            ],
        },
        {
            "label": "sampled",
            "type": "direct",
            "sigma": 0.5,
            "lipschitz": 20.0,
            "sample_period": 0.01,
        },
    ]
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    model = _si_model(CORRIDOR["fn"])
    runs = {r["label"]: r for r in res["runs"]}
    d = 0.1

    def direct(sigma):
        def term(x, xi, u):
            return np.array(
                [
                    g(x) @ u + h(x) - (1 - sigma) * d
                    for h, g in zip(CORRIDOR["fn"], CORRIDOR["grad"])
                ]
            )

        return term

    for label in ("direct", "capped", "self", "anyof", "sampled"):
        r = runs[label]
        rec = run_record(out, r)
        ref = check_against_reference(model, [0.0, 0.1], r, rec)
        assert r["status"] == "completed"
        # each of these keeps every barrier >= 0 here (their constants hold on this run)
        assert r["safe"] is True and ref.h_min > 0, (label, ref.h_min_each)
        if label == "direct":
            _check_events_at_term_or_cap(ref, rec, direct(0.5), tol=1e-6)
        elif label == "capped":
            _check_events_at_term_or_cap(ref, rec, direct(0.5), tol=1e-6, cap=0.7)
            assert np.diff(rec["event_times"]).max() <= 0.7 + 1e-9
        elif label == "anyof":
            _check_events_at_term_or_cap(ref, rec, direct(0.3), tol=1e-6, cap=0.9)
        elif label == "self":
            # no monitoring: every interval at least the MIET bound
            assert np.diff(rec["event_times"]).min() >= r["miet_bound"] * (1 - 1e-12)
        elif label == "sampled":
            # checked only on the sample grid t_i + k T_s
            steps = np.diff(rec["event_times"]) / 0.01
            np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)


def _unicycle_model(c=(6.0, 1.0), r=1.2, ell=0.5, v=1.0) -> Model:
    def h(x):
        qx = x[0] + ell * np.cos(x[2]) - c[0]
        qy = x[1] + ell * np.sin(x[2]) - c[1]
        return qx**2 + qy**2 - (r + ell) ** 2

    return Model(
        lambda x: np.array([v * np.cos(x[2]), v * np.sin(x[2]), 0.0]),
        lambda x: np.array([[0.0], [0.0], [1.0]]),
        [h],
    )


def test_builtin_unicycle_other_obstacle_matches_the_reference(tmp_path):
    cfg = {
        "name": "uni",
        "system": {
            "type": "unicycle",
            "params": {
                "obstacle": [6.0, 1.0],
                "radius": 1.2,
                "goal": [12, 0.5],
                "x0": [0.0, 0.6, 0.0],
                "t_final": 9.0,
            },
        },
        "triggers": [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "hold", "type": "periodic", "period": 2.5},
            {"label": "region", "type": "region", "radius": 0.05},
        ],
    }
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    model = _unicycle_model()
    runs = {r["label"]: r for r in res["runs"]}
    x0 = [0.0, 0.6, 0.0]
    for label in ("strong", "hold", "region"):
        r = runs[label]
        rec = run_record(out, r)
        check_against_reference(model, x0, r, rec)
    # a 2.5 s hold heading at the disk: the look-ahead point goes in
    assert runs["hold"]["safe"] is False
    assert runs["strong"]["safe"] is True
    # region: the next event is when the state leaves the ball of radius 0.05
    r = runs["region"]
    rec = run_record(out, r)
    ref = replay(model, x0, rec["event_times"], rec["inputs"], r["t_end"])
    _check_events_at_term_or_cap(
        ref, rec, lambda x, xi, u: np.array([0.05 - np.linalg.norm(x - xi)]), tol=1e-7
    )


def _double_integrator_model(x_max, k) -> Model:
    return Model(
        lambda x: np.array([x[1], 0.0]),
        lambda x: np.array([[0.0], [1.0]]),
        [lambda x: x_max - x[0], lambda x: k * (x_max - x[0]) - x[1]],
    )


def test_builtin_double_integrator_other_limit_and_an_infeasible_hold(tmp_path):
    cfg = {
        "name": "di",
        "system": {"type": "double_integrator", "params": {"x_max": 0.7, "k": 0.8, "p_goal": 1.5}},
        "triggers": [
            {"label": "direct", "type": "direct", "sigma": 0.5, "lipschitz": 2.0},
            {"label": "hold", "type": "periodic", "period": 4.0},
            {"label": "naive", "type": "naive", "sigma": 0.3},
        ],
        "simulation": {"t_final": 8.0},
    }
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    model = _double_integrator_model(0.7, 0.8)
    runs = {r["label"]: r for r in res["runs"]}
    assert runs["direct"]["barriers"] == ["h_position", "h_ecbf"]
    for label in ("direct", "hold", "naive"):
        r = runs[label]
        check_against_reference(model, [0.0, 0.0], r, run_record(out, r))
    # the 4 s hold drives through the limit, then the QP is infeasible: unsafe, not unknown
    assert runs["hold"]["status"] == "infeasible" and runs["hold"]["safe"] is False
    assert runs["direct"]["safe"] is True and runs["naive"]["safe"] is True


def test_user_nonlinear_system_superset_naive_and_hold(tmp_path):
    """A Van der Pol drift, a state-dependent g, an ellipse barrier, no strong margin."""
    cfg = {
        "name": "vdp",
        "system": {
            "type": "expression",
            "states": ["x1", "x2"],
            "inputs": ["u"],
            "f": ["x2", "-x1 + 0.5*(1 - x1**2)*x2"],
            "g": [["0"], ["1 + 0.2*x1**2"]],
            "u_min": [-3],
            "u_max": [3],
        },
        "barrier": {"h": ["1.5 - x1**2/4 - (x1 + x2)**2/2"]},
        "controller": {
            "nominal": ["-x1"],
            "filter": {"alpha": {"type": "linear", "gain": 2.0}, "margin": 0.0},
        },
        "issf": {
            "alpha": {"type": "linear", "gain": 2.0},
            "iota": {"type": "linear", "gain": 25.0},
            "d": 0.0,
            "F": 6.0,
        },
        "triggers": [
            {"label": "superset", "type": "superset", "sigma": 0.5, "b": 0.3},
            {"label": "naive", "type": "naive", "sigma": 0.5},
            {"label": "hold", "type": "periodic", "period": 1.3},
        ],
        "simulation": {"x0": [1.0, 0.5], "t_final": 12.0, "max_events": 50000},
    }
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr

    def h(x):
        return 1.5 - x[0] ** 2 / 4 - (x[0] + x[1]) ** 2 / 2

    model = Model(
        lambda x: np.array([x[1], -x[0] + 0.5 * (1 - x[0] ** 2) * x[1]]),
        lambda x: np.array([[0.0], [1 + 0.2 * x[0] ** 2]]),
        [h],
    )
    runs = {r["label"]: r for r in res["runs"]}
    x0 = [1.0, 0.5]
    # superset, b = 0.3: alpha_b(r) = 2 r, d_b = -alpha(-b) = 0.6, beta = alpha_b: the
    # term is sigma d_b - iota(|e|) = 0.3 - 25 |e|
    r = runs["superset"]
    rec = run_record(out, r)
    ref = check_against_reference(model, x0, r, rec)
    assert r["miet_bound"] == pytest.approx(0.3 / (25 * 6))
    check_trigger_law(
        ref,
        rec,
        lambda x, xi, u: np.array([0.3 - 25 * np.linalg.norm(x - xi)]),
        t_end=r["t_end"],
        tol=1e-6,
    )
    assert r["guarantee_met"] is True and ref.h_min >= -0.3
    r = runs["naive"]
    rec = run_record(out, r)
    ref = check_against_reference(model, x0, r, rec)
    check_trigger_law(
        ref,
        rec,
        lambda x, xi, u: np.array([0.5 * abs(2 * h(x)) - 25 * np.linalg.norm(x - xi)]),
        t_end=r["t_end"],
        tol=1e-6,
    )
    r = runs["hold"]
    assert r["status"] == "infeasible" and r["safe"] is False
    check_against_reference(model, x0, r, run_record(out, r))


def _clock_config(name, h, triggers, t_final, **sim) -> dict:
    """x' = u (held), z' = 1: a barrier that moves in time through the clock state z."""
    return {
        "name": name,
        "system": {
            "type": "expression",
            "states": ["x", "z"],
            "inputs": ["u"],
            "f": ["0", "1"],
            "g": [["1"], ["0"]],
            "u_min": [-0.1],
            "u_max": [0.1],
        },
        "barrier": {"h": h},
        "controller": {
            "nominal": ["0"],
            "filter": {
                "alpha": {"type": "linear", "gain": 1.0},
                "margin": 0.1,
                "on_infeasible": "raise",
            },
        },
        "issf": {"d": "margin", "iota": {"type": "linear", "gain": 5.0}, "F": 1.1},
        "triggers": triggers,
        "simulation": {"x0": [1.0, 0.0], "t_final": t_final, **sim},
    }


def test_long_hold_over_a_fast_oscillating_barrier(tmp_path):
    """One solve held for 20 s; h = x - 1.00001 sin(30 z) dips below 0 for ~0.3 ms a peak."""
    cfg = _clock_config(
        "osc",
        "x - 1.00001*sin(30*z)",
        [{"label": "hold", "type": "periodic", "period": 100.0}],
        20.0,
    )
    cfg["controller"].pop("filter")  # no QP: u = 0 held
    cfg["issf"] = None
    del cfg["issf"]
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    r = res["runs"][0]
    rec = run_record(out, r)
    assert r["solves"] == 1
    model = Model(
        lambda x: np.array([0.0, 1.0]),
        lambda x: np.array([[1.0], [0.0]]),
        [lambda x: x[0] - 1.00001 * np.sin(30 * x[1])],
    )
    ref = check_against_reference(model, [1.0, 0.0], r, rec, atol_h=1e-9)
    assert r["safe"] is False
    assert r["h_min"] == pytest.approx(-1e-5, abs=1e-9)
    assert r["t_unsafe"] == pytest.approx((math.pi / 2 - math.acos(1 / 1.00001)) / 30, abs=1e-9)
    # 20 s hold: peaks at z = (pi/2 + 2 pi k) / 30, k = 0 .. 95: every one is outside
    n_peaks = int((20 * 30 - math.pi / 2) // (2 * math.pi)) + 1
    width = 2 * math.acos(1 / 1.00001) / 30
    assert r["time_unsafe"] == pytest.approx(n_peaks * width, rel=1e-6)
    assert ref.h_min < 0


@pytest.mark.parametrize(
    "sim, status",
    [
        ({"max_events": 5}, "max_events"),
        ({}, "infeasible"),
    ],
)
def test_runs_that_end_early_are_unknown_never_safe(tmp_path, sim, status):
    # h = x - z + 2 falls at rate 1, the input can push it up by 0.1 at most: the QP
    # needs u >= 1 - h + d, infeasible once h < 1, while h is still > 0
    triggers = (
        [{"label": "naive", "type": "naive", "sigma": 0.5}]
        if sim
        else [{"label": "p", "type": "periodic", "period": 0.05}]
    )
    cfg = _clock_config("early", "x - z + 2", triggers, 5.0, **sim)
    if sim:  # a naive trigger on a tiny sigma piles up events
        cfg["triggers"][0]["sigma"] = 0.001
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    r = res["runs"][0]
    assert r["status"] == status
    assert r["safe"] is None and r["verdict"] == "unknown", (r["verdict"], r["verdict_reason"])
    assert r["guarantee_met"] is None
    model = Model(
        lambda x: np.array([0.0, 1.0]),
        lambda x: np.array([[1.0], [0.0]]),
        [lambda x: x[0] - x[1] + 2],
    )
    ref = check_against_reference(model, [1.0, 0.0], r, run_record(out, r))
    assert ref.h_min > 0


def test_diverged_run_is_unknown(tmp_path):
    cfg = {
        "name": "div",
        "system": {
            "type": "expression",
            "states": ["x", "y"],
            "inputs": ["u"],
            "f": ["x**2", "0"],
            "g": [["0"], ["1"]],
        },
        "barrier": {"h": "2 - y"},
        "controller": {"nominal": ["0"]},
        "triggers": [{"label": "p", "type": "periodic", "period": 0.25}],
        "simulation": {"x0": [1.0, 0.0], "t_final": 3.0},
    }
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    r = res["runs"][0]
    assert r["status"] == "diverged" and r["t_end"] < 1.0
    assert r["safe"] is None and r["verdict"] == "unknown"


@pytest.mark.parametrize("period, t_final, n", [(0.25, 1.0, 4), (0.3, 1.0, 4), (5.0, 1e-3, 1)])
def test_short_horizons_and_periods_landing_on_t_final(tmp_path, period, t_final, n):
    cfg = _five_barrier_config(
        [
            {"label": "p", "type": "periodic", "period": period},
            {"label": "s", "type": "strong", "sigma": 0.5},
        ],
        t_final=t_final,
        name="short",
    )
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    runs = {r["label"]: r for r in res["runs"]}
    rec = run_record(out, runs["p"])
    # events at k T < t_final only: no solve at the end of the horizon
    np.testing.assert_allclose(rec["event_times"], period * np.arange(n), atol=1e-12)
    assert runs["p"]["solves"] == n and runs["p"]["t_end"] == pytest.approx(t_final)
    model = _si_model(FIVE["fn"])
    for r in runs.values():
        assert r["status"] == "completed"
        check_against_reference(model, [0.0, 0.05], r, run_record(out, r))


# =====================================================================================
# 2. bad input through the command line
# =====================================================================================


def _validate(path: Path, cwd: Path, timeout: float = 60):
    return subprocess.run(
        [*CLI, "validate", str(path)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
        cwd=cwd,
    )


def _one_line_error(proc, *needles: str) -> None:
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-500:], err[-2000:])
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    for n in needles:
        assert n in err, (n, err)


_BAD_VALUES = [
    (["simulation", "x0"], [float("nan"), 0.0], ("simulation.x0[0]", "nan")),
    (["simulation", "t_final"], float("inf"), ("simulation.t_final", "inf")),
    (["simulation", "t_final"], "ten", ("simulation.t_final", "'ten'")),
    (["simulation", "t_final"], True, ("simulation.t_final", "True")),
    (["simulation", "tfinal"], 3.0, ("simulation.tfinal", "t_final")),
    (["barrier", "h"], "__import__('os').system('true')", ("barrier.h", "__import__")),
    (["barrier", "h"], "(lambda: 1)()", ("barrier.h", "lambda")),
    (["barrier", "h"], "x.real", ("barrier.h", "x.real")),
    (["barrier", "h"], "1 - q**2", ("barrier.h", "'q'")),
    (["barrier", "h"], "9**9**9**9", ("barrier.h", "9**9")),
    (["controller", "nominal"], ["x[0]", "0"], ("controller.nominal[0]", "x[0]")),
    (["controller", "filter", "margin"], float("nan"), ("controller.filter.margin", "nan")),
    (["issf", "F"], float("inf"), ("issf.F", "inf")),
    (["triggers"], [{"type": "bogus"}], ("triggers[0].type", "'bogus'")),
    (["triggers"], [{"type": "strong", "sigma": "half"}], ("triggers[0].sigma", "'half'")),
    (["simulation", "max_events"], 10**30, ("simulation.max_events", "10000000000")),
    (["system", "states"], ["x", "x"], ("system.states", "'x'")),
    (["system", "states"], ["__class__", "y"], ("system.states", "__class__")),
]


@pytest.mark.parametrize(
    "path, value, needles",
    _BAD_VALUES,
    ids=[".".join(p) + f"={v!r}"[:30] for p, v, _ in _BAD_VALUES],
)
def test_bad_values_are_one_line_errors_naming_key_and_value(tmp_path, path, value, needles):
    cfg = _five_barrier_config([{"label": "s", "type": "strong", "sigma": 0.5}], name="bad")
    cur = cfg
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(cfg, sort_keys=False, width=10**9))
    _one_line_error(_validate(f, tmp_path), *needles)


_BAD_FILES = {
    "empty": "",
    "comment": "# nothing\n",
    "list": "- a\n- b\n",
    "malformed": "name: [unclosed\n",
    "python_tag": "!!python/object/apply:os.system ['true']\n",
    "date": "name: x\nsimulation: {t_final: 2001-13-45}\n",
    "huge_int": "name: x\nsimulation: {t_final: " + "9" * 5000 + "}\n",
}


@pytest.mark.parametrize("kind", sorted(_BAD_FILES))
def test_bad_files_are_one_line_errors(tmp_path, kind):
    f = tmp_path / "f.yaml"
    f.write_text(_BAD_FILES[kind])
    _one_line_error(_validate(f, tmp_path))


def test_directory_and_missing_file_are_one_line_errors(tmp_path):
    (tmp_path / "d.yaml").mkdir()
    _one_line_error(_validate(tmp_path / "d.yaml", tmp_path), "d.yaml")
    _one_line_error(_validate(tmp_path / "nope.yaml", tmp_path), "nope.yaml")


def test_bug_t_final_above_the_limit_says_what_the_limit_is(tmp_path):
    # was: "t_final must be a positive number, got 1000000000000000.0" (it is positive)
    cfg = _five_barrier_config(
        [{"label": "s", "type": "strong", "sigma": 0.5}], t_final=1e12, name="big"
    )
    f = tmp_path / "big.yaml"
    f.write_text(yaml.safe_dump(cfg, sort_keys=False))
    proc = _validate(f, tmp_path)
    _one_line_error(proc, "simulation.t_final", "1e+09")


@pytest.mark.parametrize(
    "trigger",
    [
        {"label": "p", "type": "periodic", "period": 1e-300},
        {"label": "p", "type": "periodic", "period": 1e-17},
        {"label": "p", "type": "strong", "sigma": 0.5, "max_interval": 1e-300},
        {
            "label": "p",
            "type": "any_of",
            "members": [{"type": "periodic", "period": 1e-300}, {"type": "strong", "sigma": 0.5}],
        },
        {"label": "p", "type": "direct", "sigma": 0.5, "sample_period": 1e-300},
        {"label": "p", "type": "direct", "sigma": 0.5, "sample_period": 1e-17},
        {
            "label": "p",
            "type": "any_of",
            "members": [
                {"type": "direct", "sigma": 0.5},
                {"type": "drift", "epsilon": 0.1, "check_period": 1e-300},
            ],
        },
    ],
    ids=[
        "period-1e-300",
        "period-1e-17",
        "max_interval",
        "any_of",
        "sample-1e-300",
        "sample-1e-17",
        "drift-check",
    ],
)
def test_bug_tiny_periods_never_hang(tmp_path, trigger):
    """A tiny period ends the run (event budget, stalled) or is refused; it never hangs.

    Was: ``_PeriodicMonitor.reset`` counted periods one by one up to the schedule
    tolerance ``1e-12 max(1, |t|)`` (1e288 iterations for 1e-300), and the sampled and
    drift schedules added a period that does not move ``t`` any more.
    """
    cfg = _five_barrier_config([trigger], t_final=2.0, name="tiny")
    cfg["simulation"]["max_events"] = 2000
    t0 = time.monotonic()
    try:
        proc, res, _ = run_cli(cfg, tmp_path, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail(f"hung for 60 s on {trigger}")
    assert time.monotonic() - t0 < 60
    assert "Traceback" not in proc.stderr
    if proc.returncode == 2:
        _one_line_error(proc)
        return
    assert proc.returncode == 0, proc.stderr
    r = res["runs"][0]
    assert r["status"] != "completed" and r["safe"] is None


@pytest.mark.parametrize("period", [1e-13, 1e-15])
def test_bug_periods_below_the_schedule_tolerance_are_honoured(period):
    """Periodic resampling at T = 1e-15 resamples every 1e-15 s (was: every 1e-12 s)."""
    import safefilter as sf

    system = sf.ControlAffineSystem.from_expressions(
        f=["0", "0"], g=[["1", "0"], ["0", "1"]], states=["x", "y"]
    )
    disk = sf.Barrier.from_expression("(x - 2)**2 + y**2 - 0.64", states=["x", "y"])
    with pytest.warns(Warning):
        run = sf.simulate(
            system,
            lambda x: np.array([1.0, 0.0]),
            sf.Periodic(period),
            x0=[0.0, 0.0],
            t_final=1.0,
            barriers=disk,
            max_events=50,
        )
    assert run.status == "max_events" and run.safe is None
    np.testing.assert_allclose(np.diff(run.event_times), period, rtol=1e-3)


# =====================================================================================
# 3. signals and damaged run folders
# =====================================================================================

_TIMING = ("wall_time_s", "solve_time_s")


def _sweep_config(t_final: float, sigmas) -> dict:
    cfg = _five_barrier_config(
        [
            {"label": "s", "type": "strong", "sigma": 0.5},
            {"label": "p", "type": "periodic", "period": 0.5},
        ],
        t_final=t_final,
        name="sw",
    )
    cfg["barrier"] = {"h": FIVE["h"][:3]}
    cfg["sweep"] = {"values": {"triggers.s.sigma": list(sigmas)}}
    return cfg


def _rows(out: Path) -> list[dict]:
    import csv

    with open(out / "runs.csv", newline="") as fh:
        return [{k: v for k, v in r.items() if k not in _TIMING} for r in csv.DictReader(fh)]


def _cases(out: Path) -> list[Path]:
    return sorted((out / "cases").glob("case_*.json"))


@pytest.mark.slow
@pytest.mark.parametrize(
    "sig, executor",
    [(signal.SIGINT, "process"), (signal.SIGTERM, "process"), (signal.SIGINT, "serial")],
)
def test_signal_during_a_sweep_keeps_finished_cases_and_resumes(tmp_path, sig, executor):
    cfg = _sweep_config(30.0, [0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6])
    ref_proc, _, ref = run_cli(cfg, tmp_path / "ref", "--executor", "serial")
    assert ref_proc.returncode == 0, ref_proc.stderr
    path = tmp_path / "sw.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    out = tmp_path / "run"
    cmd = [*CLI, "run", str(path), "--out", str(out), "--no-report", "-q", "--executor", executor]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
        cwd=tmp_path,
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    while len(_cases(out)) < 3 if (out / "cases").is_dir() else True:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.02)
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    if sig == signal.SIGINT:
        assert proc.returncode == 130, err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    else:
        assert proc.returncode != 0
    kept = _cases(out)
    assert 3 <= len(kept) < 11
    for p in kept:  # whole files only
        assert json.loads(p.read_text())["rows"]
    assert not (out / "results.json").exists()
    # no worker is left behind (zombies waiting for init to reap them do not count)
    for _ in range(100):
        ps = subprocess.run(
            ["ps", "-o", "stat=", "-g", str(proc.pid)], capture_output=True, text=True
        ).stdout.split()
        if all(st.startswith("Z") for st in ps):
            break
        time.sleep(0.1)
    assert all(st.startswith("Z") for st in ps), ps
    again = subprocess.run(cmd, capture_output=True, text=True, env=ENV, cwd=tmp_path, timeout=300)
    assert again.returncode == 0, again.stderr
    data = json.loads((out / "results.json").read_text())
    assert data["resumed_cases"] == len(kept) and data["computed_cases"] == 11 - len(kept)
    assert _rows(out) == _rows(ref)


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    cfg = _sweep_config(4.0, [0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    proc, _, out = run_cli(cfg, tmp)
    assert proc.returncode == 0, proc.stderr
    return cfg, out


def _copy(out: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(out, dst)
    return dst


@pytest.mark.parametrize(
    "damage, recomputed",
    [
        ("truncate", 1),
        ("garbage", 1),
        ("empty", 1),
        ("foreign-list", 1),
        ("foreign-dict", 1),
        ("wrong-rows", 1),
        ("delete-results", 0),
        ("garbage-results", 0),
        ("extra-files", 0),
        ("garbage-csv", 0),
    ],
)
def test_damaged_sweep_folder_recomputes_only_the_damage(
    tmp_path, finished_sweep, damage, recomputed
):
    cfg, out0 = finished_sweep
    out = _copy(out0, tmp_path / f"out-{cfg['name']}")
    case = out / "cases" / "case_00002.json"
    if damage == "truncate":
        case.write_bytes(case.read_bytes()[:120])
    elif damage == "garbage":
        case.write_bytes(bytes(range(256)) * 10)
    elif damage == "empty":
        case.write_bytes(b"")
    elif damage == "foreign-list":
        case.write_text("[1, 2, 3]")
    elif damage == "foreign-dict":
        case.write_text('{"rows": 5, "case": 2}')
    elif damage == "wrong-rows":
        data = json.loads(case.read_text())
        data["rows"] = [{"case": 2}]
        case.write_text(json.dumps(data))
    elif damage == "delete-results":
        (out / "results.json").unlink()
    elif damage == "garbage-results":
        (out / "results.json").write_bytes(b"\x00\xff garbage")
    elif damage == "extra-files":
        (out / "cases" / "zzz.json").write_text("hello")
        (out / "cases" / "case_99999.json").write_text("junk")
        (out / "junk.bin").write_bytes(b"\x00" * 10)
    elif damage == "garbage-csv":
        (out / "runs.csv").write_bytes(b"\xff\xfe,,,\n\x00")
    proc, res, _ = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert res["computed_cases"] == recomputed and res["resumed_cases"] == 6 - recomputed
    assert _rows(out) == _rows(out0)
    assert len(_cases(out)) == 6


@pytest.mark.parametrize(
    "damage",
    [
        "case-is-folder",
        "cases-is-file",
        "traj-json-is-folder",
        "traj-npz-is-folder",
        "trajectories-is-file",
    ],
)
def test_bug_wrong_kind_of_entry_in_a_run_folder_is_a_one_line_error(
    tmp_path, damage, finished_sweep
):
    """A folder where the run writes a file (or a file where it needs a folder).

    Was: ``error: IsADirectoryError: [Errno 21] Is a directory: '.../.case_00002.json.x.tmp'
    -> ...`` with exit status 1, after the sweep's work was done (or ``FileExistsError``).
    """
    import shutil

    if damage.startswith("case"):
        cfg, out0 = finished_sweep
        out = _copy(out0, tmp_path / f"out-{cfg['name']}")
        if damage == "case-is-folder":
            (out / "cases" / "case_00002.json").unlink()
            (out / "cases" / "case_00002.json").mkdir()
        else:
            shutil.rmtree(out / "cases")
            (out / "cases").write_text("x")
    else:
        cfg = _five_barrier_config(
            [{"label": "s", "type": "strong", "sigma": 0.5}], t_final=2.0, name="plain"
        )
        proc, _, out = run_cli(cfg, tmp_path)
        assert proc.returncode == 0, proc.stderr
        traj = out / "trajectories"
        if damage == "trajectories-is-file":
            shutil.rmtree(traj)
            traj.write_text("x")
        else:
            p = traj / ("s.json" if "json" in damage else "s.npz")
            p.unlink()
            p.mkdir()
    proc, _, _ = run_cli(cfg, tmp_path)
    _one_line_error(proc, "output:", "the run folder is damaged")


# =====================================================================================
# 4. the compiled kernel against the Python path, on the held-out files
# =====================================================================================


def _held_out_configs() -> dict[str, dict]:
    five = _five_barrier_config(
        [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "naive", "type": "naive", "sigma": 0.5},
            {"label": "hold3", "type": "periodic", "period": 3.0},
        ],
        t_final=6.0,
        name="five",
    )
    corridor = _five_barrier_config(
        [
            {
                "label": "capped",
                "type": "direct",
                "sigma": 0.5,
                "lipschitz": 20.0,
                "max_interval": 0.7,
            },
            {
                "label": "anyof",
                "type": "any_of",
                "members": [
                    {"type": "direct", "sigma": 0.3, "lipschitz": 20.0},
                    {"type": "periodic", "period": 0.9},
                ],
            },
        ],
        t_final=6.0,
        name="corridor",
    )
    corridor["barrier"] = {"h": CORRIDOR["h"]}
    corridor["controller"]["nominal"] = ["-(x - 7)", "-(y - 0.2)"]
    nofilter = _five_barrier_config(
        [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "naive", "type": "naive", "sigma": 0.5},
            {"label": "p", "type": "periodic", "period": 0.37},
        ],
        t_final=6.0,
        name="nofilter",
    )
    nofilter["controller"] = {"nominal": ["1", "0.1*sin(x)"]}
    nofilter["issf"] = {"d": 0.1, "iota": {"type": "linear", "gain": 30.0}, "F": 1.5}
    osc = _clock_config(
        "osc",
        "x - 1.00001*sin(30*z)",
        [{"label": "hold", "type": "periodic", "period": 100.0}],
        20.0,
    )
    osc["controller"].pop("filter")
    del osc["issf"]
    early = _clock_config(
        "early", "x - z + 2", [{"label": "p", "type": "periodic", "period": 0.05}], 5.0
    )
    uni = {
        "name": "uni",
        "system": {
            "type": "unicycle",
            "params": {
                "obstacle": [6.0, 1.0],
                "radius": 1.2,
                "goal": [12, 0.5],
                "x0": [0.0, 0.6, 0.0],
                "t_final": 6.0,
            },
        },
        "triggers": [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "hold", "type": "periodic", "period": 2.5},
        ],
    }
    return {c["name"]: c for c in (five, corridor, nofilter, osc, early, uni)}


_SAME_KEYS = (
    "status",
    "solves",
    "safe",
    "verdict",
    "h_min",
    "h_min_each",
    "t_unsafe",
    "time_unsafe",
    "t_end",
    "guarantee_met",
    "miet_bound",
    "event_times",
)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["five", "corridor", "nofilter", "osc", "early", "uni"])
def test_compiled_path_gives_the_python_paths_events_and_verdicts(tmp_path, name):
    pytest.importorskip("numba")
    cfg = _held_out_configs()[name]
    out = {}
    for compiled in (False, True):
        c = json.loads(json.dumps(cfg))
        c["simulation"] = {**c.get("simulation", {}), "compiled": compiled}
        c["name"] = f"{name}-{'c' if compiled else 'p'}"
        proc, res, o = run_cli(c, tmp_path, quiet=False)
        assert proc.returncode == 0, proc.stderr
        if compiled:  # the compiled kernel ran (no CompiledFallbackWarning)
            assert "compiled" not in proc.stderr.lower(), proc.stderr
        out[compiled] = (res, o)
    (rp, op), (rc, oc) = out[False], out[True]
    for a, b in zip(rp["runs"], rc["runs"], strict=True):
        for k in _SAME_KEYS:
            assert a[k] == b[k], (a["label"], k, a[k], b[k])
        za, zb = run_record(op, a), run_record(oc, b)
        for k in ("event_times", "inputs", "event_states"):
            np.testing.assert_array_equal(za[k], zb[k], err_msg=f"{a['label']} {k}")


@pytest.mark.parametrize(
    "trigger",
    [
        {"label": "t", "type": "superset", "sigma": 0.5, "b": 0.2},
        {"label": "t", "type": "region", "radius": 0.01, "shape": "box"},
        {"label": "t", "type": "region", "radius": 0.04},
        {"label": "t", "type": "strong", "sigma": 0.5, "sample_period": 0.002},
        {"label": "t", "type": "naive", "sigma": 0.5, "sample_period": 0.002},
        {"label": "t", "type": "self", "sigma": 0.5, "lipschitz": 20.0, "greedy": 0.5},
        {
            "label": "t",
            "type": "any_of",
            "members": [
                {"type": "direct", "sigma": 0.5, "lipschitz": 20.0},
                {"type": "drift", "epsilon": 0.1, "check_period": 0.01},
            ],
        },
        {"label": "t", "type": "periodic", "period": 1.7},
    ],
    ids=[
        "superset",
        "region-box",
        "region-ball",
        "strong-sampled",
        "naive-sampled",
        "self-greedy",
        "direct+drift",
        "periodic-1.7",
    ],
)
def test_more_trigger_kinds_on_four_barriers_match_the_reference(tmp_path, trigger):
    """The corridor with two disks (four QP rows) under every other trigger kind."""
    cfg = _five_barrier_config([trigger], name="more", t_final=8.0)
    cfg["barrier"] = {"h": CORRIDOR["h"]}
    cfg["controller"]["nominal"] = ["-(x - 7)", "-(y - 0.2)"]
    cfg["issf"] = {"d": "margin", "iota": {"type": "linear", "gain": 20.0}, "F": 1.5}
    cfg["simulation"]["x0"] = [0.0, 0.1]
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    r = res["runs"][0]
    ref = check_against_reference(_si_model(CORRIDOR["fn"]), [0.0, 0.1], r, run_record(out, r))
    if trigger["type"] != "periodic":
        assert r["status"] == "completed" and r["safe"] is True and ref.h_min >= 0
    else:  # the 1.7 s hold runs into the upper corridor wall or a disk
        assert ref.h_min < 0 and r["safe"] is False


def test_user_high_order_barrier_direct_and_long_hold(tmp_path):
    """A user-written relative-degree-2 limit on a damped double integrator."""
    cfg = {
        "name": "hocbf",
        "system": {
            "type": "expression",
            "states": ["p", "v"],
            "inputs": ["u"],
            "f": ["v", "-0.2*v"],
            "g": [["0"], ["1"]],
            "u_min": [-2],
            "u_max": [2],
        },
        "barrier": {
            "h": "0.7 - p + 0.1*sin(p)",
            "relative_degree": 2,
            "alpha_chain": [{"type": "linear", "gain": 1.5}],
        },
        "controller": {
            "nominal": ["-(p - 2) - v"],
            "filter": {"alpha": {"type": "linear", "gain": 2.0}, "margin": 0.1},
        },
        "issf": {"d": "margin", "iota": {"type": "linear", "gain": 12.0}, "F": 3.0},
        "triggers": [
            {"label": "direct", "type": "direct", "sigma": 0.5, "lipschitz": 12.0},
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "hold", "type": "periodic", "period": 2.0},
        ],
        "simulation": {"x0": [0.0, 0.0], "t_final": 8.0},
    }
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr

    def h0(x):
        return 0.7 - x[0] + 0.1 * np.sin(x[0])

    def psi1(x):  # d/dt h0 + 1.5 h0
        return (-1 + 0.1 * np.cos(x[0])) * x[1] + 1.5 * h0(x)

    model = Model(
        lambda x: np.array([x[1], -0.2 * x[1]]), lambda x: np.array([[0.0], [1.0]]), [h0, psi1]
    )
    runs = {r["label"]: r for r in res["runs"]}
    assert runs["direct"]["barrier_original"] == [True, False]
    for r in runs.values():
        check_against_reference(model, [0.0, 0.0], r, run_record(out, r))
    assert runs["direct"]["safe"] is True and runs["strong"]["safe"] is True
    assert runs["hold"]["safe"] is False


@pytest.mark.parametrize(
    "trigger",
    [
        {"label": "s", "type": "strong", "sigma": 0.5},
        {"label": "p", "type": "periodic", "period": 0.37},
        {"label": "n", "type": "naive", "sigma": 0.5},
    ],
)
def test_hold_error_is_the_integral_of_the_stale_input(tmp_path, trigger):
    """``hold err = int |u_held(t) - k(x(t))|^2 dt``, with ``k`` the (unfiltered) nominal."""
    cfg = _five_barrier_config([trigger], t_final=6.0, name="hold")
    cfg["controller"] = {"nominal": ["1", "0.3*sin(3*x)"]}
    cfg["issf"] = {"d": 0.1, "iota": {"type": "linear", "gain": 30.0}, "F": 1.5}
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    r = res["runs"][0]
    rec = run_record(out, r)
    ref = check_against_reference(_si_model(FIVE["fn"]), [0.0, 0.05], r, rec)
    from scipy.integrate import quad

    total = 0.0
    for t0, t1, sol, u in ref.segments:

        def err(t, sol=sol, u=u):
            x = sol.sol(t)
            return float(np.sum((u - np.array([1.0, 0.3 * np.sin(3 * x[0])])) ** 2))

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # IntegrationWarning on the shortest holds
            total += quad(err, t0, t1, epsabs=1e-13, epsrel=1e-10, limit=200)[0]
    assert r["hold_error"] == pytest.approx(total, rel=1e-6, abs=1e-12)


def test_distance_and_min_barriers_with_functions(tmp_path):
    """Barriers written with sqrt, min and atan2: a distance, a union of two disks, a cone."""
    cfg = _five_barrier_config(
        [
            {"label": "strong", "type": "strong", "sigma": 0.5},
            {"label": "hold", "type": "periodic", "period": 2.2},
        ],
        t_final=8.0,
        name="funcs",
    )
    cfg["barrier"] = {
        "h": [
            "sqrt((x - 2)**2 + y**2) - 0.8",
            "min((x - 4)**2 + (y + 0.3)**2 - 0.25, (x - 4.6)**2 + (y + 0.3)**2 - 0.25)",
            "0.9 - abs(atan2(y, x + 1))",
        ]
    }
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    model = _si_model(
        [
            lambda p: math.hypot(p[0] - 2, p[1]) - 0.8,
            lambda p: min(
                (p[0] - 4) ** 2 + (p[1] + 0.3) ** 2 - 0.25,
                (p[0] - 4.6) ** 2 + (p[1] + 0.3) ** 2 - 0.25,
            ),
            lambda p: 0.9 - abs(math.atan2(p[1], p[0] + 1)),
        ]
    )
    runs = {r["label"]: r for r in res["runs"]}
    for r in runs.values():
        check_against_reference(model, [0.0, 0.05], r, run_record(out, r))
    assert runs["hold"]["safe"] is False


def test_step_budget_spent_is_unknown(tmp_path):
    cfg = _five_barrier_config([{"label": "s", "type": "strong", "sigma": 0.5}], name="budget")
    cfg["simulation"]["max_steps"] = 200
    proc, res, out = run_cli(cfg, tmp_path)
    assert proc.returncode == 0, proc.stderr
    r = res["runs"][0]
    assert r["status"] == "max_steps" and r["t_end"] < 10.0
    assert r["safe"] is None and r["verdict"] == "unknown"
    check_against_reference(_si_model(FIVE["fn"]), [0.0, 0.05], r, run_record(out, r))


@pytest.mark.parametrize("period", [1e-15, 1e-13, 0.01])
def test_compiled_schedule_below_the_tolerance_equals_the_python_schedule(period):
    pytest.importorskip("numba")
    import safefilter as sf
    from safefilter.expressions import VectorExpression

    system = sf.ControlAffineSystem.from_expressions(
        f=["0", "0"], g=[["1", "0"], ["0", "1"]], states=["x", "y"]
    )
    disk = sf.Barrier.from_expression("(x - 2)**2 + y**2 - 0.64", states=["x", "y"])
    nominal = sf.NominalController(system, VectorExpression(["1", "0.1*y"], ("x", "y")))
    kw = dict(x0=[0.0, 0.1], t_final=1.0, barriers=disk, max_events=300)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = sf.simulate(system, nominal, sf.Periodic(period), **kw)
        b = sf.simulate(system, nominal, sf.Periodic(period), compiled=True, **kw)
    assert b.path == "compiled"
    np.testing.assert_array_equal(a.event_times, b.event_times)
    np.testing.assert_allclose(np.diff(b.event_times), period, rtol=1e-3)

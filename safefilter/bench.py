"""Benchmarks of the hot paths: ``safefilter bench [--quick] [--json FILE]``.

Every comparison is measured side by side in one run, its repetitions interleaved
(the order rotates each round) and summarised by medians, because the machine is
shared and noisy: the *ratios* are the figures, not the absolute times. Sections:

``qp``
    The same stream of QPs, recorded from a simulated CBF-QP trajectory (single
    integrator in R^m, ``m = 1, 2, 10``, one or three barriers, box), solved by every
    backend; answers compared with DAQP's. Also the whole ``CBFQPFilter.solve`` with the
    validating ``QPProblem`` constructor against the trusted one it now uses.
``sim``
    Events per second of the simulator (fast path, plain path) against a plain
    ``scipy.integrate.solve_ivp``-per-interval loop (:func:`solve_ivp_baseline`),
    with the event times compared to 1e-8 relative.
``memory``
    Peak traced memory of a 100,000-event run (periodic trigger, tiny period).
``sweep``
    Sweeps from the command line (each run its own process): the README's b-sweep,
    serial against process on 2 workers; a 256-case initial-state sweep, serial against
    process and a real Dask cluster (a scheduler and 2 workers as separate processes),
    chunked and not. Whole-command and sweep-part ratios.
``scaling``
    Time per run against the number of events and of barriers, with the top of a
    cProfile.

Benchmarks are not tests: nothing here asserts a time.
"""

from __future__ import annotations

import contextlib
import cProfile
import gc
import io
import json
import math
import os
import platform
import pstats
import sys
import time
import tracemalloc
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .barriers import Barrier
from .class_k import Linear
from .expressions import MatrixExpression, ScalarExpression, VectorExpression
from .filter import CBFQPFilter
from .issf import ISSfConstants
from .qp import QPBackend, QPProblem, QPSolution, closed_form_applies, get_solver
from .simulate import SimulationResult, simulate
from .systems import ControlAffineSystem
from .triggers import Periodic, Strong, Trigger, TriggerContext

__all__ = [
    "run_benchmarks",
    "interleaved",
    "Scenario",
    "single_integrator",
    "paper_naive",
    "record_qp_stream",
    "solve_ivp_baseline",
    "SECTIONS",
]

SECTIONS = ("qp", "sim", "memory", "sweep", "scaling")


# --------------------------------------------------------------------------- timing


def interleaved(cases: dict[str, Callable[[], Any]], reps: int) -> dict[str, float]:
    """Median wall time of each case over ``reps`` interleaved rounds.

    Parameters
    ----------
    cases : dict of str to callable
        Zero-argument callables, all run once per round; the order rotates each round.
    reps : int
        Rounds.

    Returns
    -------
    dict of str to float
        Median seconds per call of each case.
    """
    names = list(cases)
    times: dict[str, list[float]] = {k: [] for k in names}
    for r in range(reps):
        order = names[r % len(names) :] + names[: r % len(names)]
        for k in order:
            gc.collect()
            t0 = time.perf_counter()
            cases[k]()
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


# --------------------------------------------------------------------------- scenarios


@dataclass
class Scenario:
    """A closed loop to simulate: what :func:`simulate` takes."""

    name: str
    system: ControlAffineSystem
    controller: Any
    trigger: Trigger
    barriers: list[Barrier]
    issf: ISSfConstants
    x0: np.ndarray
    t_final: float
    max_events: int = 100_000

    def run(self, fast: bool | None = None, **kw: Any) -> SimulationResult:
        """Simulate (``fast``, and ``compiled`` among ``kw``, as in :func:`simulate`)."""
        opts = {"max_events": self.max_events, **kw}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return simulate(
                self.system,
                self.controller,
                self.trigger,
                self.x0,
                self.t_final,
                barriers=self.barriers,
                issf=self.issf,
                fast=fast,
                **opts,
            )


def paper_naive(t_final: float = 6.769) -> Scenario:
    """The paper's counterexample under the naive trigger (configs/paper_counterexample.yaml)."""
    from .experiment.build import build_experiment
    from .experiment.config import load_config

    path = Path(__file__).resolve().parents[1] / "configs" / "paper_counterexample.yaml"
    built = build_experiment(load_config(path))
    trig = next(t for t in built.triggers if t.kind == "naive")
    return Scenario(
        "paper-naive",
        built.system,
        built.controller,
        trig,
        built.barriers,
        built.issf,
        built.x0,
        t_final,
        max_events=built.sim_options["max_events"],
    )


def _obstacles(m: int, nbar: int) -> list[str]:
    names = [f"x{i + 1}" for i in range(m)]
    if m == 1:
        walls = ["1.5 - x1", "x1 + 5", "4 - x1**2/2"]
        out = list(walls[: min(nbar, 3)])
        out += [f"{2.0 + 0.25 * k} - x1" for k in range(max(0, nbar - 3))]
        return out
    out = []
    for k in range(nbar):
        if k == 0:
            c, r = [0.0] * m, 1.0
        else:
            ang = 2 * math.pi * k / max(nbar - 1, 1)
            c = [1.6 + 0.6 * math.cos(ang), 1.5 * math.sin(ang)] + [0.0] * (m - 2)
            r = 0.3
        terms = " + ".join(
            f"({n} - {ci!r})**2" if ci else f"{n}**2" for n, ci in zip(names, c, strict=False)
        )
        out.append(f"{terms} - {r * r!r}")
    return out


def single_integrator(
    m: int = 2,
    nbar: int = 1,
    solver: str = "auto",
    umax: float = 2.0,
    margin: float = 0.2,
    t_final: float = 10.0,
    sigma: float = 0.5,
) -> Scenario:
    """``x' = u`` in R^m from expressions, ``nbar`` obstacles, box ``|u_i| <= umax``, strong.

    ``m >= 2``: a unit disk at the origin (the ``single_integrator_disk`` scenario of
    tests/test_paper.py for ``m = 2``) plus small disks; ``m = 1``: walls. Goal
    ``(3, 0, ...)``, start ``(-3, 0.05, 0.02, ...)``. ISSf constants as in the test:
    ``L = 2 |u|max + a (2 rho + emax)``, ``F = |u|max``.
    """
    names = [f"x{i + 1}" for i in range(m)]
    f = VectorExpression(["0"] * m, names)
    g = MatrixExpression([["1" if i == j else "0" for j in range(m)] for i in range(m)], names)
    system = ControlAffineSystem(
        f, g, m, m, u_min=[-umax] * m, u_max=[umax] * m, state_names=tuple(names)
    )
    bars = []
    for j, text in enumerate(_obstacles(m, nbar)):
        e = ScalarExpression(text, names)
        bars.append(Barrier(e, e.gradient, m, name=f"h{j + 1}", batch=e.batch, validate=False))
    goal = [3.0] + [0.0] * (m - 1)
    nominal = VectorExpression(
        [
            f"min(max({gi!r} - {n}, {-umax!r}), {umax!r})"
            for gi, n in zip(goal, names, strict=False)
        ],
        names,
    )
    k = CBFQPFilter(system, bars, nominal, alpha=Linear(1.0), margin=margin, solver=solver)
    rho, emax = 4.0, 1.0
    unorm = umax * math.sqrt(m)
    L = 2 * unorm + 1.0 * (2 * rho + emax)
    issf = ISSfConstants(alpha=Linear(1.0), iota=Linear(L), d=margin, F=unorm)
    x0 = np.array([-3.0, 0.05] + [0.02] * (m - 2))[:m]
    return Scenario(
        f"single-integrator m={m} barriers={nbar}",
        system,
        k,
        Strong(sigma, beta=Linear(1.0)),
        bars,
        issf,
        x0,
        t_final,
    )


# --------------------------------------------------------------------------- baseline


def solve_ivp_baseline(
    sc: Scenario, rtol: float = 1e-10, atol: float = 1e-12, max_events: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The straightforward simulator: one ``solve_ivp`` call per interevent interval.

    The trigger function is a terminal event (``direction=-1``), ``dense_output=True``,
    the same ``rtol``/``atol``; a scheduled (periodic) event is the end of ``t_span``.

    Returns
    -------
    event_times : ndarray, shape (E,)
    inputs : ndarray, shape (E, m)
    """
    from scipy.integrate import solve_ivp

    system, ctrl = sc.system, sc.controller
    mon = sc.trigger.monitor(TriggerContext(system, sc.barriers, sc.issf))
    f, g = system.f, system.g
    budget = sc.max_events if max_events is None else max_events
    t, x = 0.0, np.asarray(sc.x0, dtype=float)
    u = ctrl.solve(x).u
    times, inputs = [t], [u]
    mon.reset(t, x, u)
    while t < sc.t_final and len(times) < budget:
        t_end = min(mon.next_time(), sc.t_final)
        uu = u

        def fun(_s: float, y: np.ndarray, uu: np.ndarray = uu) -> np.ndarray:
            return f(y) + g(y) @ uu

        events = None
        if mon.monitored:

            def ev(_s: float, y: np.ndarray) -> float:
                return mon.value(y)

            ev.terminal = True  # type: ignore[attr-defined]
            ev.direction = -1  # type: ignore[attr-defined]
            events = ev
        sol = solve_ivp(fun, (t, t_end), x, rtol=rtol, atol=atol, events=events, dense_output=True)
        if events is not None and sol.t_events[0].size:
            t, x = float(sol.t_events[0][0]), sol.y_events[0][0]
        else:
            t, x = float(sol.t[-1]), sol.y[:, -1]
            if t >= sc.t_final:
                break
        u = ctrl.solve(x, u).u
        times.append(t)
        inputs.append(u)
        mon.reset(t, x, u)
    return np.array(times), np.array(inputs)


def _rel_err(a: np.ndarray, b: np.ndarray) -> float:
    n = min(a.size, b.size)
    if n < 2:
        return 0.0
    return float(np.max(np.abs(a[1:n] - b[1:n]) / np.abs(b[1:n])))


# --------------------------------------------------------------------------- QP streams


class _Recorder:
    """Backend proxy that records the problems a filter solves."""

    def __init__(self, inner: QPBackend) -> None:
        self.inner = inner
        self.problems: list[QPProblem] = []

    def solve(self, problem: QPProblem) -> QPSolution:
        self.problems.append(problem)
        return self.inner.solve(problem)

    def reset(self) -> None:
        """Fresh backend state (a new run), as every backend offers."""
        reset = getattr(self.inner, "reset", None)
        if callable(reset):
            reset()


def record_qp_stream(m: int, nbar: int, limit: int = 500) -> list[QPProblem]:
    """The QPs of a simulated CBF-QP trajectory (:func:`single_integrator`), at most ``limit``.

    Problems are re-built with the validating constructor (a copy independent of the run).
    """
    sc = single_integrator(m, nbar, t_final=12.0)
    rec = _Recorder(sc.controller.backend)
    sc.controller.backend = rec
    sc.max_events = limit
    sc.run()
    return [QPProblem(p.P.copy(), p.q.copy(), p.G, p.h, p.lb, p.ub) for p in rec.problems[:limit]]


class _DaqpDirect:
    """``daqp.solve`` on arrays prepared outside the timed loop: DAQP's own floor."""

    def __init__(self, problems: Sequence[QPProblem]) -> None:
        import daqp

        self._solve = daqp.solve
        self.args = []
        for p in problems:
            mm = p.nvars
            bu = np.concatenate([p.ub_or_inf(), p.h if p.G is not None else []])
            bl = np.concatenate([p.lb_or_inf(), np.full(p.nrows, -np.inf)])
            A = p.G if p.G is not None else np.zeros((0, mm))
            self.args.append((p.P, p.q, A, bu, bl, np.zeros(bu.size, dtype=np.int32)))

    def run(self) -> list[np.ndarray]:
        return [np.array(self._solve(*a)[0]) for a in self.args]


def _cvxpy_rebuilt(p: QPProblem) -> np.ndarray:
    """A fresh cvxpy problem for every QP (constants, no Parameters): the reference."""
    import cvxpy as cp

    u = cp.Variable(p.nvars)
    cons = []
    if p.G is not None:
        cons.append(p.G @ u <= p.h)
    if p.lb is not None:
        fin = np.isfinite(p.lb)
        if fin.any():
            cons.append(u[np.flatnonzero(fin)] >= p.lb[fin])
    if p.ub is not None:
        fin = np.isfinite(p.ub)
        if fin.any():
            cons.append(u[np.flatnonzero(fin)] <= p.ub[fin])
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(u, cp.psd_wrap(p.P)) + p.q @ u), cons)
    from .qp import _TIGHT

    prob.solve(solver="CLARABEL", **_TIGHT["CLARABEL"])
    return np.array(u.value)


def _solve_all(backend: QPBackend, problems: Sequence[QPProblem]) -> list[np.ndarray | None]:
    return [backend.solve(p).x for p in problems]


QP_BACKENDS = ("closed_form", "auto", "daqp", "osqp", "quadprog", "cvxpy", "qpsolvers:osqp")


def bench_qp(quick: bool = False) -> dict[str, Any]:
    """Per-solve times and agreement of every backend on recorded QP streams."""
    with _quiet_stdout():
        return _bench_qp(quick)


@contextlib.contextmanager
def _quiet_stdout():
    """Send file descriptor 1 to /dev/null (OSQP's C code prints 'Polishing not needed')."""
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def _bench_qp(quick: bool) -> dict[str, Any]:
    limit = 30 if quick else 400
    reps = 2 if quick else 7
    n_slow = 10 if quick else 80  # problems for the slow backends (cvxpy, qpsolvers)
    n_rebuilt = 1 if quick else 12
    streams: dict[str, Any] = {}
    shapes = ((2, 1), (2, 3)) if quick else ((1, 1), (2, 1), (10, 1), (1, 3), (2, 3), (10, 3))
    for m, nbar in shapes:
        probs = record_qp_stream(m, nbar, limit)
        name = f"m={m} barriers={nbar}"
        cf = all(closed_form_applies(p) for p in probs)
        ref = _solve_all(get_solver("daqp"), probs)
        backends = {b: get_solver(b) for b in QP_BACKENDS if b != "closed_form" or cf}
        direct = _DaqpDirect(probs)
        slow = {"cvxpy", "qpsolvers:osqp"}
        cases: dict[str, Callable[[], Any]] = {}
        for bname, be in backends.items():
            sub = probs[:n_slow] if bname in slow else probs
            cases[bname] = lambda be=be, sub=sub: _solve_all(be, sub)
        cases["daqp-direct"] = direct.run
        rebuilt_sub = probs[:n_rebuilt]
        cases["cvxpy-rebuilt"] = lambda sub=rebuilt_sub: [_cvxpy_rebuilt(p) for p in sub]
        for be in backends.values():  # warm up (set-ups, caches)
            _solve_all(be, probs[:3])
        med = interleaved(cases, reps)
        counts = {
            k: (n_slow if k in slow else n_rebuilt if k == "cvxpy-rebuilt" else len(probs))
            for k in cases
        }
        per = {k: med[k] / counts[k] for k in cases}
        # agreement with DAQP on every problem each backend solved
        agree: dict[str, float] = {}
        for bname, be in backends.items():
            sub = probs[:n_slow] if bname in slow else probs
            xs = _solve_all(be, sub)
            agree[bname] = max(float(np.max(np.abs(a - b))) for a, b in zip(xs, ref, strict=False))
        xs = direct.run()
        agree["daqp-direct"] = max(
            float(np.max(np.abs(a - b))) for a, b in zip(xs, ref, strict=False)
        )
        xs = [_cvxpy_rebuilt(p) for p in rebuilt_sub]
        agree["cvxpy-rebuilt"] = max(
            float(np.max(np.abs(a - b))) for a, b in zip(xs, ref, strict=False)
        )
        active = sum(
            1
            for p, x in zip(probs, ref, strict=False)
            if p.G is not None and np.max(p.G @ x - p.h) > -1e-9
        )
        streams[name] = {
            "problems": len(probs),
            "active_rows": active,
            "closed_form_applies": cf,
            "per_solve_us": {k: v * 1e6 for k, v in per.items()},
            "max_abs_diff_vs_daqp": agree,
            "auto_over_floor": per["auto"] / (per["closed_form"] if cf else per["daqp-direct"]),
            "floor": "closed_form" if cf else "daqp-direct",
            "cvxpy_over_auto": per["cvxpy"] / per["auto"],
            "cvxpy_rebuilt_over_auto": per["cvxpy-rebuilt"] / per["auto"],
        }
    return {
        "streams": streams,
        "filter_solve": bench_filter_solve(quick),
        "solve_batch": bench_solve_batch(quick),
    }


class _CheckedFilter(CBFQPFilter):
    """``CBFQPFilter`` building its QP with the validating constructor (the old path)."""

    def problem(self, x: np.ndarray) -> tuple[QPProblem, np.ndarray]:
        un = self.nominal(x)
        G, hv = self.constraints(x)
        return QPProblem(self.P, -(self.P @ un), G, hv, self._lb, self._ub), un


class _DaqpCFloor:
    """DAQP's C routine (:class:`~safefilter.qp.DaqpFixed`) on lists prepared outside the
    timed loop: the floor of the per-event path's QP solve."""

    def __init__(self, problems: Sequence[QPProblem]) -> None:
        p = problems[0]
        self.fixed = get_solver("daqp").fixed(p.P, p.nrows, p.lb, p.ub)
        self.args = [(p.q.tolist(), p.G.ravel().tolist(), p.h.tolist()) for p in problems]

    def run(self) -> list[Any]:
        run = self.fixed.run
        return [run(*a) for a in self.args]


def _event_qp(k: CBFQPFilter) -> str:
    """Which QP solve the filter's per-event path runs (the backend's, or its own)."""
    from .qp import DaqpFixed

    ev = k._lean
    lean = getattr(ev, "lean", None) if callable(ev) else None
    if lean is None:
        return "backend"
    if isinstance(getattr(lean, "__self__", None), DaqpFixed):
        return "daqp C routine"
    return lean.__name__


def bench_filter_solve(quick: bool = False) -> dict[str, Any]:
    """The whole ``CBFQPFilter.solve`` on recorded event states: the per-event path against
    the validating QP build, ``daqp.solve`` alone on prepared arrays and DAQP's C routine
    alone on prepared lists; and the cost of a barrier (m = 2, 2 to 8 barriers)."""
    from .qp import daqp_c

    out: dict[str, Any] = {}
    reps = 3 if quick else 7
    for m, nbar in ((2, 1), (2, 3), (10, 3)):
        sc = single_integrator(m, nbar, t_final=12.0)
        sc.max_events = 40 if quick else 400
        states = sc.run().event_states
        k = sc.controller
        old = _CheckedFilter(
            k.system, k.barriers, k.nominal, alpha=k.alphas, margin=k.margin, solver="auto"
        )
        probs = [k.problem(x)[0] for x in states]
        direct = _DaqpDirect(probs)
        cases = {
            "trusted": lambda k=k, xs=states: [k.solve(x) for x in xs],
            "validating": lambda old=old, xs=states: [old.solve(x) for x in xs],
            "backend only": lambda k=k, ps=probs: [k.backend.solve(p) for p in ps],
            "daqp-direct": direct.run,
        }
        if daqp_c() is not None:
            cases["daqp-c"] = _DaqpCFloor(probs).run
        med = interleaved(cases, reps)
        per = {key: v / len(states) * 1e6 for key, v in med.items()}
        # CPU time of this thread, the least over rounds: what the event costs when the
        # machine's other processes take the cores (the wall-clock medians above count
        # the time they hold them)
        cpu = _cpu_min(
            {k_: cases[k_] for k_ in ("trusted", "daqp-direct", "daqp-c") if k_ in cases}
        )
        cpu = {key: v / len(states) * 1e6 for key, v in cpu.items()}
        diff = max(
            float(np.max(np.abs(k.solve(x).u - old.solve(x).u)))
            for x in states[: min(50, len(states))]
        )
        out[f"m={m} barriers={nbar}"] = {
            "per_solve_us": per,
            "event_qp": _event_qp(k),
            "validating_over_trusted": per["validating"] / per["trusted"],
            # the whole event (nominal, rows, QP, result) against DAQP alone on its arrays
            "event_over_daqp_direct": per["trusted"] / per["daqp-direct"],
            # ... and against the C routine the event calls, alone (None without it)
            "event_over_daqp_c": per["trusted"] / per["daqp-c"] if "daqp-c" in per else None,
            "cpu_min_us": cpu,
            "event_over_daqp_direct_cpu": cpu["trusted"] / cpu["daqp-direct"],
            "max_abs_diff": diff,
        }
    out["per_barrier"] = _filter_per_barrier(quick)
    return out


def _cpu_min(cases: dict[str, Callable[[], Any]], reps: int = 25) -> dict[str, float]:
    """The least thread CPU time (``time.thread_time``) of each case over ``reps``
    interleaved rounds, seconds per call (the collector off while timing)."""
    best = {k: math.inf for k in cases}
    gc.collect()
    gc.disable()
    try:
        for _ in range(reps):
            for k, fn in cases.items():
                t0 = time.thread_time()
                fn()
                best[k] = min(best[k], time.thread_time() - t0)
    finally:
        gc.enable()
    return best


def _filter_per_barrier(quick: bool) -> dict[str, Any]:
    """Event cost against the number of barriers (m = 2, DAQP for every count): the
    least-squares slope in us per barrier, of the event and of daqp.solve alone (CPU
    time, the least over rounds)."""
    counts = (2, 4, 8) if quick else (2, 3, 4, 6, 8)
    cases, n_ev = {}, {}
    for nb in counts:
        sc = single_integrator(2, nb, t_final=12.0)
        sc.max_events = 40 if quick else 300
        states = sc.run().event_states
        k = sc.controller
        n_ev[nb] = len(states)
        cases[f"event {nb}"] = lambda k=k, xs=states: [k.solve(x) for x in xs]
        cases[f"daqp {nb}"] = _DaqpDirect([k.problem(x)[0] for x in states]).run
    med = _cpu_min(cases, 5 if quick else 15)  # (CPU time: the slope is small against load)
    us = {key: v / n_ev[int(key.split()[1])] * 1e6 for key, v in med.items()}

    def slope(kind: str) -> float:
        x = np.array(counts, dtype=float)
        y = np.array([us[f"{kind} {nb}"] for nb in counts])
        return float(np.polyfit(x, y, 1)[0])

    return {
        "barriers": list(counts),
        "event_us": [us[f"event {nb}"] for nb in counts],
        "daqp_direct_us": [us[f"daqp {nb}"] for nb in counts],
        "event_slope_us_per_barrier": slope("event"),
        "daqp_direct_slope_us_per_barrier": slope("daqp"),
    }


def bench_solve_batch(quick: bool = False) -> dict[str, Any]:
    """``CBFQPFilter.solve_batch`` against a loop of ``solve`` on the same states."""
    from .errors import InfeasibleError

    out = {}
    for m, nbar in ((2, 1), (2, 3), (2, 5), (3, 3)):
        k = single_integrator(m, nbar).controller
        X = np.random.default_rng(0).uniform(-3.5, 3.5, size=(200 if quick else 2000, m))

        def loop(k=k, X=X):
            U = np.full((X.shape[0], k.system.ninputs), np.nan)
            for i, x in enumerate(X):
                try:
                    U[i] = k.solve(x).u
                except InfeasibleError:
                    pass
            return U

        res = k.solve_batch(X)
        U = loop()
        med = interleaved(
            {"batch": lambda k=k, X=X: k.solve_batch(X), "loop": loop}, 3 if quick else 5
        )
        out[f"m={m} barriers={nbar}"] = {
            "path": res.path,
            "states": X.shape[0],
            "redone": len(res.redone),
            "per_state_us": {key: v / X.shape[0] * 1e6 for key, v in med.items()},
            "loop_over_batch": med["loop"] / med["batch"],
            "max_abs_diff": float(np.nanmax(np.abs(res.u - U))),
        }
    return out


# --------------------------------------------------------------------------- simulator


def bench_sim(quick: bool = False) -> dict[str, Any]:
    """Events per second: fast path, plain path and the solve_ivp baseline, same event times."""
    reps = 2 if quick else 5
    out = {}
    scenarios = [
        paper_naive(1.5 if quick else 6.769),
        single_integrator(2, 1, t_final=5.0 if quick else 20.0),
    ]
    scenarios.append(
        Scenario(
            "paper periodic T=1e-3",
            scenarios[0].system,
            scenarios[0].controller,
            Periodic(1e-3),
            scenarios[0].barriers,
            scenarios[0].issf,
            scenarios[0].x0,
            0.5 if quick else 6.769,
        )
    )
    from .simulate.compiled import available

    with_compiled = available()[0]
    for sc in scenarios:
        fast = sc.run(fast=None)
        plain = sc.run(fast=False)
        base_t, base_u = solve_ivp_baseline(sc)
        cases = {
            "fast": lambda sc=sc: sc.run(fast=None),
            "plain": lambda sc=sc: sc.run(fast=False),
            "solve_ivp": lambda sc=sc: solve_ivp_baseline(sc),
        }
        comp = None
        if with_compiled:
            comp = sc.run(compiled=True)  # (the compile, or its cache load, is not timed)
            if comp.path == "compiled":
                cases["compiled"] = lambda sc=sc: sc.run(compiled=True)
        med = interleaved(cases, reps)
        ev = fast.solves
        out[sc.name] = {
            "events": ev,
            "path": fast.path,
            "status": fast.status,
            "seconds": med,
            "events_per_s": {k: ev / v for k, v in med.items()},
            "baseline_over_fast": med["solve_ivp"] / med["fast"],
            "plain_over_fast": med["plain"] / med["fast"],
            "baseline_over_plain": med["solve_ivp"] / med["plain"],
            "same_event_count": bool(fast.solves == plain.solves == base_t.size),
            "event_time_rel_err_fast_vs_plain": _rel_err(fast.event_times, plain.event_times),
            "event_time_rel_err_fast_vs_baseline": _rel_err(fast.event_times, base_t),
            "inputs_max_abs_diff_fast_vs_plain": float(
                np.max(np.abs(fast.inputs[: plain.solves] - plain.inputs[: fast.solves]))
            ),
        }
        if "compiled" in med:
            out[sc.name].update(
                {
                    "fast_over_compiled": med["fast"] / med["compiled"],
                    "baseline_over_compiled": med["solve_ivp"] / med["compiled"],
                    "compiled_same_events": bool(
                        np.array_equal(comp.event_times, fast.event_times)
                        and np.array_equal(comp.inputs, fast.inputs)
                        and comp.safe == fast.safe
                    ),
                }
            )
    return out


# --------------------------------------------------------------------------- memory


def bench_memory(quick: bool = False) -> dict[str, Any]:
    """Peak traced memory of a long run: periodic trigger with a tiny period on the paper system."""
    import resource

    base = paper_naive()
    events = 1_000 if quick else 100_000
    period = 1e-4
    sc = Scenario(
        "periodic",
        base.system,
        base.controller,
        Periodic(period),
        base.barriers,
        base.issf,
        base.x0,
        period * (events - 0.5),
        max_events=events + 10,
    )
    out = {}
    for path in (None, False):
        gc.collect()
        tracemalloc.start()
        t0 = time.perf_counter()
        r = sc.run(fast=path)
        wall = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        out[r.path] = {
            "events": r.solves,
            "dense_points": int(r.t.size),
            "peak_traced_MB": peak / 2**20,
            "wall_s_traced": wall,
            "status": r.status,
        }
    out["maxrss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


# --------------------------------------------------------------------------- sweeps


#: run in a child process by :func:`bench_sweep`: the command line, with the time spent in
#: ``run_sweep`` (the sweep part alone) printed as the last line
_SWEEP_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from safefilter.cli import main
from safefilter.experiment import sweep
real, spent = sweep.run_sweep, {}
def timed(*a, **k):
    t = time.perf_counter()
    try:
        return real(*a, **k)
    finally:
        spent["sweep"] = time.perf_counter() - t
sweep.run_sweep = timed
rc = main(sys.argv[1:])
print(json.dumps({"rc": rc, "sweep_s": spent.get("sweep"), "main_s": time.perf_counter() - t0}))
"""


#: the control of :func:`bench_sweep`: a pure-Python loop twice in one process against
#: once in each of two processes; what two workers can gain on this machine right now
_CONTROL_CHILD = r"""
import json, multiprocessing as mp, statistics, time
def burn(n):
    s = 0
    for i in range(n):
        s += i * i
    return s
if __name__ == "__main__":
    n, ratios = 3_000_000, []
    with mp.get_context("fork").Pool(2) as pool:
        pool.map(burn, [10, 10])
        for _ in range(5):
            t = time.perf_counter(); burn(n); burn(n); one = time.perf_counter() - t
            t = time.perf_counter(); pool.map(burn, [n, n]); two = time.perf_counter() - t
            ratios.append(one / two)
    print(json.dumps(statistics.median(ratios)))
"""


def _parallel_control() -> float | None:
    """Serial / 2-process time of a pure-Python loop (median of 5): the machine's 2x."""
    import subprocess

    try:
        proc = subprocess.run(
            [sys.executable, "-c", _CONTROL_CHILD], capture_output=True, text=True, timeout=120
        )
        return float(json.loads(proc.stdout.strip().splitlines()[-1]))
    except (OSError, ValueError, IndexError, subprocess.TimeoutExpired):
        return None


def _sweep_command(config: Path, out: Path, executor: str, extra: Sequence[str]) -> dict:
    """Run ``safefilter run CONFIG`` in a fresh process; its wall time and sweep time."""
    import shutil
    import subprocess

    shutil.rmtree(out, ignore_errors=True)
    args = ["run", str(config), "--out", str(out), "--executor", executor, "--no-report", "-q"]
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", _SWEEP_CHILD, *args, *extra],
        capture_output=True,
        text=True,
        timeout=600,
    )
    wall = time.perf_counter() - t0
    try:
        child = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        child = {"rc": proc.returncode}
    if proc.returncode != 0 or child.get("rc") != 0:
        tail = " ".join(proc.stderr.strip().splitlines()[-1:])
        raise RuntimeError(f"{executor} {' '.join(extra)} exited {proc.returncode}: {tail}")
    return {"command_s": wall, "sweep_s": child["sweep_s"]}


def _rows_signature(out: Path) -> str:
    import csv

    from .experiment.sweep import TIMING_COLUMNS

    with open(out / "runs.csv", newline="") as fh:
        rows = [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in csv.DictReader(fh)]
    return json.dumps(rows)


def _compare_commands(
    config: Path, variants: dict[str, tuple[str, list[str]]], rounds: int, folder: Path
) -> dict[str, Any]:
    """Every variant once per round (order rotating): medians, ratios to serial, identity."""
    runs: dict[str, list[dict]] = {k: [] for k in variants}
    signature: dict[str, str] = {}
    names = list(variants)
    for r in range(rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        for name in order:
            executor, extra = variants[name]
            out = folder / name
            runs[name].append(_sweep_command(config, out, executor, extra))
            signature[name] = _rows_signature(out)
    med = {
        k: {m: float(np.median([x[m] for x in v])) for m in ("command_s", "sweep_s")}
        for k, v in runs.items()
    }
    out: dict[str, Any] = {"seconds": med, "rounds": rounds, "runs": runs}
    for name in names:
        if name == "serial":
            continue
        out[name] = {
            "serial_over_command": med["serial"]["command_s"] / med[name]["command_s"],
            "serial_over_sweep": med["serial"]["sweep_s"] / med[name]["sweep_s"],
            "identical": signature[name] == signature["serial"],
        }
    return out


def bench_sweep(quick: bool = False) -> dict[str, Any]:
    """Sweeps from the command line, serial against process and a real Dask cluster.

    Two sweeps, each variant a fresh ``safefilter run`` process, the variants of a
    round interleaved and the rounds' order rotated; medians of the whole command's
    wall time and of ``run_sweep`` alone:

    - the README's b-sweep (``configs/paper_superset_b_sweep.yaml``, 7 cases): serial
      against ``--executor process`` on 2 workers;
    - a 256-case initial-state sweep of the paper file (superset trigger only): serial
      against ``process`` (2 workers), ``dask`` on a :class:`~safefilter.experiment.
      tcpcluster.TcpCluster` (a scheduler and 2 workers, separate processes, started
      once, as a real cluster is) with the default chunks and with one case per task.

    Identical means the same runs.csv once the timing columns are removed. The load
    average before and after is recorded (the machine is shared), and so is a control:
    what two processes gain over one on a pure-Python loop at that moment (2x on two
    free cores).
    """
    import tempfile

    from .experiment.config import load_config

    root = Path(__file__).resolve().parents[1] / "configs"
    ncases = 4 if quick else 256
    rounds = 1 if quick else 3
    try:
        cfg = _sweep_config(load_config(root / "paper_counterexample.yaml"), ncases)
    except Exception as exc:  # noqa: BLE001 - the sweep config format is the other module's
        return {"skipped": f"could not build a sweep config: {exc!r}"}
    import yaml

    out: dict[str, Any] = {"cases": ncases, "load_before": os.getloadavg()}
    if not quick:
        out["control_before"] = _parallel_control()
    with tempfile.TemporaryDirectory(prefix="safefilter-bench-") as d:
        folder = Path(d)
        config = folder / "sweep256.yaml"
        raw = cfg.model_dump(mode="json", exclude_none=True)
        raw.pop("output", None)
        config.write_text(yaml.safe_dump(raw, sort_keys=False))
        process = ("process", ["--workers", "2"])
        if not quick:
            out["b_sweep"] = _compare_commands(
                root / "paper_superset_b_sweep.yaml",
                {"serial": ("serial", []), "process": process},
                5,  # a short sweep: more rounds
                folder / "b",
            )
        variants: dict[str, tuple[str, list[str]]] = {"serial": ("serial", []), "process": process}
        cluster = None
        if not quick:
            from .experiment.tcpcluster import TcpCluster

            cluster = TcpCluster(n_workers=2)
            t0 = time.perf_counter()
            try:
                address = cluster.start()
            except (RuntimeError, TimeoutError, OSError) as exc:
                out["dask-tcp"] = f"failed to start: {exc}"
                cluster = None
            else:
                out["tcp_cluster_start_s"] = time.perf_counter() - t0
                variants["dask-tcp"] = ("dask", ["--scheduler", address])
                variants["dask-tcp-chunk1"] = (
                    "dask",
                    ["--scheduler", address, "--chunk-size", "1"],
                )
        try:
            res = _compare_commands(config, variants, rounds, folder / "x")
        except (RuntimeError, OSError) as exc:
            out["failed"] = str(exc)
            return out
        finally:
            if cluster is not None:
                cluster.stop()
    out["seconds"] = {k: v["command_s"] for k, v in res["seconds"].items()}
    out["sweep_seconds"] = {k: v["sweep_s"] for k, v in res["seconds"].items()}
    for name in variants:
        if name != "serial":
            out[f"serial_over_{name}"] = res[name]["serial_over_command"]
            out[f"serial_over_{name}_sweep"] = res[name]["serial_over_sweep"]
            out[f"{name}_identical"] = res[name]["identical"]
    out["load_after"] = os.getloadavg()
    if not quick:
        out["control_after"] = _parallel_control()
    return out


def _sweep_config(cfg: Any, ncases: int) -> Any:
    """The paper file (superset trigger only) swept over ``ncases`` initial states."""
    from .experiment.config import ExperimentConfig

    raw = cfg.model_dump(exclude_none=True)
    raw["triggers"] = [t for t in raw["triggers"] if t.get("type") == "superset"]
    rng = np.random.default_rng(0)
    r = rng.uniform(0.2, 0.8, ncases)
    a = rng.uniform(0.0, 2 * math.pi, ncases)
    raw["sweep"] = {
        "x0": {
            "points": [
                [float(ri * math.cos(ai)), float(ri * math.sin(ai))]
                for ri, ai in zip(r, a, strict=False)
            ]
        }
    }
    return ExperimentConfig.model_validate(raw)


def _strip_times(v: Any) -> Any:
    if isinstance(v, dict):
        return {
            k: _strip_times(x)
            for k, x in v.items()
            if not any(
                w in str(k) for w in ("time", "wall", "seconds", "files", "computed", "resumed")
            )
        }
    if isinstance(v, list):
        return [_strip_times(x) for x in v]
    return v


def _sweep_signature(data: dict[str, Any]) -> str:
    return json.dumps(_strip_times(data.get("aggregate")), sort_keys=True, default=str)


# --------------------------------------------------------------------------- scaling


def _profile_top(fn: Callable[[], Any], k: int = 6) -> list[dict[str, Any]]:
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    st = pstats.Stats(prof, stream=io.StringIO())
    total = sum(v[2] for v in st.stats.values()) or 1.0
    rows = sorted(st.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:k]
    return [
        {
            "function": f"{Path(fn_[0]).name}:{fn_[2]}",
            "tottime_share": v[2] / total,
            "calls": v[1],
        }
        for fn_, v in rows
    ]


def bench_scaling(quick: bool = False) -> dict[str, Any]:
    """Time per run against events (paper naive, budgets) and barriers (1, 4, 16)."""
    reps = 2 if quick else 3
    out: dict[str, Any] = {}
    sc = paper_naive()
    budgets = (250, 500) if quick else (1000, 2000, 4000, 8000)
    cases = {}
    for b in budgets:
        sc_b = Scenario(
            sc.name, sc.system, sc.controller, sc.trigger, sc.barriers, sc.issf, sc.x0, 6.769, b
        )
        cases[str(b)] = lambda s=sc_b: s.run()
    med = interleaved(cases, reps)
    out["events"] = {k: {"seconds": v, "us_per_event": v / int(k) * 1e6} for k, v in med.items()}
    out["events_profile"] = _profile_top(lambda: sc.run())
    bars = (1, 4) if quick else (1, 4, 16)
    scs = {nb: single_integrator(2, nb, t_final=4.0 if quick else 10.0) for nb in bars}
    runs = {nb: s.run() for nb, s in scs.items()}
    med = interleaved({str(nb): (lambda s=s: s.run()) for nb, s in scs.items()}, reps)
    out["barriers"] = {
        str(nb): {
            "seconds": med[str(nb)],
            "events": runs[nb].solves,
            "steps": runs[nb].nsteps,
            "us_per_event": med[str(nb)] / runs[nb].solves * 1e6,
            "path": runs[nb].path,
        }
        for nb in bars
    }
    out["barriers_profile"] = _profile_top(lambda: scs[bars[-1]].run())
    out["grid"] = _scaling_grid(quick)
    return out


def _scaling_grid(quick: bool) -> dict[str, Any]:
    """Build time and time per event of ``x' = u`` in ``R^n`` among ``p`` obstacles.

    ``n`` states (2: fast path; 20 and 200: plain path, beyond ``FAST_MAX_STATES``) and
    ``p`` barriers, the strong trigger, 40 events each; with the growth exponents in
    ``p`` (at ``n = 20``) and in ``n`` (at ``p = 10``) from log-log slopes.
    """
    grid = [(2, 1), (2, 10), (20, 1), (20, 10)] if quick else [
        (n, p) for n in (2, 20, 200) for p in (1, 10, 100)
    ]  # fmt: skip
    cells: dict[str, Any] = {}
    for n, p in grid:
        t0 = time.perf_counter()
        sc = single_integrator(n, p, t_final=0.5)
        build = time.perf_counter() - t0
        sc.max_events = 40
        sc.run()  # (first run: lazy set-up)
        t0 = time.perf_counter()
        r = sc.run()
        run = time.perf_counter() - t0
        cells[f"n={n} p={p}"] = {
            "n": n,
            "p": p,
            "build_seconds": build,
            "events": r.solves,
            "us_per_event": run / max(r.solves, 1) * 1e6,
            "path": r.path,
        }

    def slope(key: str, fixed: str, value: int) -> float | None:
        pts = [(c[key], c["us_per_event"]) for c in cells.values() if c[fixed] == value]
        if len(pts) < 2:
            return None
        (a, ta), (b, tb) = min(pts), max(pts)
        return float(np.log(tb / ta) / np.log(b / a))

    return {
        "cells": cells,
        "exponent_in_p_at_n20": slope("p", "n", 20),
        "exponent_in_n_at_p10": slope("n", "p", 10),
    }


# --------------------------------------------------------------------------- driver


def run_benchmarks(
    quick: bool = False,
    sections: Sequence[str] | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the benchmark sections and return their figures (the ``--json`` document).

    Parameters
    ----------
    quick : bool
        A fast smoke run (fewer problems, events and repetitions).
    sections : sequence of str, optional
        Subset of :data:`SECTIONS` (default: all).
    log : callable, optional
        Called with a line of progress per section.
    """
    chosen = list(SECTIONS if not sections else sections)
    unknown = set(chosen) - set(SECTIONS)
    if unknown:
        raise ValueError(f"unknown benchmark section(s) {sorted(unknown)}; choose from {SECTIONS}")
    funcs = {
        "qp": bench_qp,
        "sim": bench_sim,
        "memory": bench_memory,
        "sweep": bench_sweep,
        "scaling": bench_scaling,
    }
    out: dict[str, Any] = {
        "quick": quick,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }
    for name in chosen:
        if log:
            log(f"bench: {name} ...")
        t0 = time.perf_counter()
        out[name] = funcs[name](quick)
        out[name]["_bench_seconds"] = time.perf_counter() - t0
    return out


def format_summary(data: dict[str, Any]) -> str:
    """The ratios of a benchmark document as a Markdown table."""
    rows: list[tuple[str, str, str]] = []
    qp = data.get("qp")
    if qp:
        for name, s in qp["streams"].items():
            per = s["per_solve_us"]
            rows.append(
                (
                    f"QP {name}: auto / {s['floor']}",
                    f"{s['auto_over_floor']:.2f}x",
                    f"auto {per['auto']:.1f} us; cvxpy(Param) / auto {s['cvxpy_over_auto']:.0f}x; "
                    f"rebuilt / auto {s['cvxpy_rebuilt_over_auto']:.0f}x; max diff "
                    f"{max(s['max_abs_diff_vs_daqp'].values()):.1e}",
                )
            )
        for name, s in qp.get("solve_batch", {}).items():
            rows.append(
                (
                    f"solve_batch {name}: loop of solve / batch",
                    f"{s['loop_over_batch']:.1f}x",
                    f"{s['path']}, {s['states']} states ({s['redone']} handed to solve), max "
                    f"diff {s['max_abs_diff']:.1e}",
                )
            )
        for name, s in qp["filter_solve"].items():
            if name == "per_barrier":
                rows.append(
                    (
                        "CBFQPFilter.solve: cost of a barrier (m = 2, "
                        f"{s['barriers'][0]}-{s['barriers'][-1]} barriers)",
                        f"{s['event_slope_us_per_barrier']:.2f} us",
                        f"daqp.solve alone {s['daqp_direct_slope_us_per_barrier']:.2f} us "
                        "per barrier",
                    )
                )
                continue
            rows.append(
                (
                    f"CBFQPFilter.solve {name}: validating / trusted",
                    f"{s['validating_over_trusted']:.2f}x",
                    f"trusted {s['per_solve_us']['trusted']:.1f} us, backend alone "
                    f"{s['per_solve_us']['backend only']:.1f} us",
                )
            )
            rows.append(
                (
                    f"CBFQPFilter.solve {name}: one event / daqp.solve direct",
                    f"{s['event_over_daqp_direct']:.2f}x (CPU {s['event_over_daqp_direct_cpu']:.2f}x)",
                    f"event {s['per_solve_us']['trusted']:.1f} us (nominal, rows, QP, result; "
                    f"QP: {s['event_qp']}), daqp.solve on prepared arrays "
                    f"{s['per_solve_us']['daqp-direct']:.1f} us"
                    + (
                        ""
                        if s["event_over_daqp_c"] is None
                        else f", DAQP's C routine alone {s['per_solve_us']['daqp-c']:.1f} us"
                    ),
                )
            )
    sim = data.get("sim")
    if sim:
        for name, s in sim.items():
            if name.startswith("_"):
                continue
            rows.append(
                (
                    f"sim {name}: solve_ivp / fast",
                    f"{s['baseline_over_fast']:.1f}x",
                    f"{s['events']} events, {s['events_per_s']['fast']:.0f} ev/s fast, plain/fast "
                    f"{s['plain_over_fast']:.1f}x, rel err vs baseline "
                    f"{s['event_time_rel_err_fast_vs_baseline']:.1e}",
                )
            )
            if "fast_over_compiled" in s:
                rows.append(
                    (
                        f"sim {name}: fast / compiled",
                        f"{s['fast_over_compiled']:.1f}x",
                        f"{s['events_per_s']['compiled']:.0f} ev/s compiled, solve_ivp / "
                        f"compiled {s['baseline_over_compiled']:.1f}x, same events and "
                        f"verdict: {s['compiled_same_events']}",
                    )
                )
    mem = data.get("memory")
    if mem:
        for k in ("fast", "plain"):
            if k in mem:
                rows.append(
                    (
                        f"memory {mem[k]['events']} events ({k})",
                        f"{mem[k]['peak_traced_MB']:.1f} MB",
                        f"{mem[k]['dense_points']} dense points kept",
                    )
                )
    sw = data.get("sweep")
    if sw:
        if "skipped" in sw:
            rows.append(("sweep", "skipped", sw["skipped"]))
        else:
            b = sw.get("b_sweep")
            if isinstance(b, dict) and "process" in b:
                rows.append(
                    (
                        "README b-sweep (7 cases): serial / process, whole command",
                        f"{b['process']['serial_over_command']:.2f}x",
                        f"sweep part alone {b['process']['serial_over_sweep']:.2f}x; "
                        f"identical: {b['process']['identical']}",
                    )
                )
            for ex in ("process", "dask-tcp", "dask-tcp-chunk1"):
                if f"serial_over_{ex}" in sw:
                    rows.append(
                        (
                            f"sweep {sw['cases']} cases: serial / {ex}, whole command",
                            f"{sw[f'serial_over_{ex}']:.2f}x",
                            f"sweep part alone {sw[f'serial_over_{ex}_sweep']:.2f}x; "
                            f"identical: {sw[f'{ex}_identical']}",
                        )
                    )
            if sw.get("control_before") or sw.get("control_after"):
                rows.append(
                    (
                        "sweep: control, a pure-Python loop on 2 processes / 1, before / after",
                        "-",
                        " / ".join(
                            f"{sw[k]:.2f}x" if sw.get(k) else "-"
                            for k in ("control_before", "control_after")
                        ),
                    )
                )
            if "load_before" in sw:
                rows.append(
                    (
                        "sweep: load average (1, 5, 15 min) before / after",
                        "-",
                        " / ".join(
                            ", ".join(f"{x:.2f}" for x in sw[k])
                            for k in ("load_before", "load_after")
                            if k in sw
                        ),
                    )
                )
    sc = data.get("scaling")
    if sc:
        ev = ", ".join(f"{k}: {v['us_per_event']:.0f}" for k, v in sc["events"].items())
        rows.append(("scaling: us/event by event budget", "-", ev))
        br = ", ".join(f"{k}: {v['us_per_event']:.0f}" for k, v in sc["barriers"].items())
        rows.append(("scaling: us/event by barriers", "-", br))
        gr = sc.get("grid")
        if gr:
            cells = ", ".join(
                f"{k}: {v['us_per_event']:.0f} us ({v['path']}, build {v['build_seconds']:.1f} s)"
                for k, v in gr["cells"].items()
            )
            ep, en = gr["exponent_in_p_at_n20"], gr["exponent_in_n_at_p10"]
            exps = ", ".join(
                f"{name} {v:.2f}" for name, v in (("p", ep), ("n", en)) if v is not None
            )
            rows.append((f"scaling: n states x p barriers (growth exponent {exps})", "-", cells))
    lines = ["| comparison | ratio | notes |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines)


def write_json(data: dict[str, Any], path: str | Path) -> None:
    """Write the benchmark document (floats rounded to 6 significant digits)."""

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        if isinstance(v, (float, np.floating)):
            f = float(v)
            return float(f"{f:.6g}") if math.isfinite(f) else str(f)
        if isinstance(v, np.integer):
            return int(v)
        return v

    Path(path).write_text(json.dumps(clean(data), indent=2) + "\n")

"""The simulator's hot-path code computes exactly what its Python reference computes.

The generated root finder (Brent's method with the watched functions inlined, only the
lines one column needs), the tuple-argument step and the interval-bound watch functions
of the fast kernel, and the plain kernel's one-column root finder are checked against
:func:`safefilter.simulate.monitor.brent` on ``watch_col`` and against the flat-argument
generated functions, on random steps: the same floats (bitwise), the same rows kept.
:func:`~safefilter.simulate.monitor.scan_step` with and without the inlined root finder
gives the same scan on random rows.
"""

from __future__ import annotations

import math
import random
import warnings

import numpy as np
import pytest

from safefilter.bench import paper_naive, single_integrator
from safefilter.class_k import Linear
from safefilter.codegen import _kernels, _needed
from safefilter.simulate.monitor import brent, scan_step
from safefilter.simulate.stepper import FastKernel, PlainKernel
from safefilter.triggers import AnyOf, Strong, TriggerContext


def _scenarios():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        naive = paper_naive(1.0)
        si3 = single_integrator(2, 3, t_final=1.0)
        si1 = single_integrator(2, 1, t_final=1.0)
    anyof = AnyOf([Strong(0.5, beta=Linear(1.0)), Strong(0.3, beta=Linear(1.0))])
    return [
        ("naive", naive, naive.trigger),
        ("si3", si3, si3.trigger),
        ("si1-anyof", si1, anyof),
    ]


def _setup(sc, trig):
    ctx = TriggerContext(sc.system, sc.barriers, sc.issf)
    mon = trig.monitor(ctx)
    gen = _kernels(sc.system, mon, sc.barriers)
    assert gen is not None
    n = sc.system.nstates
    fk = FastKernel(gen, n)
    pk = PlainKernel(sc.system, mon, sc.barriers)
    return mon, gen, fk, pk, n


def _random_step(rng, sc, fk, n, scale):
    """A random event state, held input and one accepted step from it."""
    while True:
        x_i = np.asarray(sc.x0, float) + rng.normal(0.0, scale, n)
        u_i = np.asarray(sc.controller.solve(x_i).u, float)
        x = tuple(x_i.tolist())
        u = tuple(u_i.tolist())
        xdot = fk.rhs(x, u)
        h = float(rng.uniform(0.01, 0.5))
        err, x_new, xdot_new, Q = fk.step(h, 1e-3, 1e-6, x, xdot, u)
        if x_new is not None:
            return x_i, u_i, x, u, h, Q


@pytest.mark.parametrize("name, sc, trig", _scenarios(), ids=lambda v: str(v)[:12])
def test_generated_hot_path_matches_flat_functions(name, sc, trig):
    mon, gen, fk, pk, n = _setup(sc, trig)
    rng = np.random.default_rng(1)
    for _ in range(30):
        x_i, u_i, x, u, h, Q = _random_step(rng, sc, fk, n, 0.3)
        mon.reset(0.0, x_i, u_i)
        fk.reset(x_i, u_i)
        targs = (*x_i.tolist(), *u_i.tolist())
        xdot = gen.rhs(*x, *u)
        assert fk.rhs(x, u) == xdot
        for hh, rtol in ((h, 1e-3), (10 * h, 1e-12)):
            flat = gen.step(hh, rtol, 1e-6, *x, *xdot, *u)
            got = fk.step(hh, rtol, 1e-6, x, xdot, u)
            if len(flat) == 1:
                assert got == (flat[0], None, None, None)
            else:
                assert got == (flat[0], flat[1 : 1 + n], flat[1 + n : 1 + 2 * n], flat[1 + 2 * n :])
        ths = sorted(rng.uniform(0, 1, 7).tolist())
        assert fk.watch_many(ths, h, x, Q) == gen.watch_many(ths, h, *x, *Q, *targs)
        assert fk.watch_at(x) == gen.watch(*x, *targs)
        for th in ths[:3]:
            assert fk.watch_th(th, h, x, Q) == gen.watch_th(th, h, *x, *Q, *targs)
            memo: dict = {}
            ref_memo: dict = {}
            nw = gen.nbarriers + gen.nterms
            for c in range(nw):
                assert fk.watch_col(h, x, Q, c, memo)(th) == gen.watch_col(
                    h, *x, *Q, *targs, c, ref_memo
                )(th)
                # the column alone (the refinements' function): the same float
                assert fk.watch_val(h, x, Q, c)(th) == memo[th][c]
            assert memo == ref_memo


def _brackets(rows, ths, c):
    """Sign changes of column ``c`` between consecutive samples."""
    out = []
    for k in range(1, len(ths)):
        fa, fb = rows[k - 1][c], rows[k][c]
        if (fa <= 0) != (fb <= 0) or fb == 0:
            out.append((ths[k - 1], ths[k], fa, fb))
    return out


@pytest.mark.parametrize("name, sc, trig", _scenarios(), ids=lambda v: str(v)[:12])
def test_root_finders_match_brent_on_watch_col(name, sc, trig):
    """Generated and plain one-column roots: brent's iterates on the full-row column."""
    mon, gen, fk, pk, n = _setup(sc, trig)
    rng = np.random.default_rng(2)
    nw = gen.nbarriers + gen.nterms
    checked = 0
    for _ in range(60):
        x_i, u_i, x, u, h, Q = _random_step(rng, sc, fk, n, 0.6)
        mon.reset(0.0, x_i, u_i)
        fk.reset(x_i, u_i)
        ths = [k / 64 for k in range(65)]
        rows = fk.watch_many(ths, h, x, Q)
        xp, Qp = np.array(x), np.array(Q).reshape(n, 4)
        for c in range(nw):
            for a, b, fa, fb in _brackets(rows, ths, c)[:2]:
                ref_memo: dict = {}
                ref = brent(fk.watch_col(h, x, Q, c, ref_memo), a, b, fa, fb)
                memo: dict = {}
                got = fk.root(h, x, Q, c, memo, a, b, fa, fb)
                assert got == ref
                assert memo[got] == fk.watch_th(got, h, x, Q)
                if got in ref_memo:
                    assert memo[got] == ref_memo[got]
                # the plain kernel on the same step: brent on its own watch_col
                pref: dict = {}
                pa, pb = pk.watch_th(a, h, xp, Qp)[c], pk.watch_th(b, h, xp, Qp)[c]
                pr = brent(pk.watch_col(h, xp, Qp, c, pref), a, b, pa, pb)
                pm: dict = {}
                assert pk.root(h, xp, Qp, c, pm, a, b, pa, pb) == pr
                # (the plain root keeps no row: scan_step computes the event's row itself)
                checked += 1
    assert checked >= 20


def _random_rows(rnd: random.Random, S: int, nb: int, nt: int):
    """Rows of ``nb + nt`` smooth-ish random functions at ``S`` sorted samples."""
    ths = sorted({0.0, 1.0, *(rnd.random() for _ in range(S - 2))})
    coef = [[rnd.uniform(-1, 1) for _ in range(4)] for _ in range(nb + nt)]
    off = [rnd.uniform(-0.05, 0.6) for _ in range(nb + nt)]

    def fn(c, th):
        a0, a1, a2, a3 = coef[c]
        return off[c] + a0 * th + a1 * math.sin(5 * th * a2) + a3 * th * th

    def row(th):
        return tuple(fn(c, th) for c in range(nb + nt)) + (th,)

    return ths, [row(t) for t in ths], row


def test_scan_step_with_inlined_root_equals_reference():
    """``scan_step`` with a ``root`` argument (the hot path) equals the reference scan."""
    rnd = random.Random(3)
    events = 0
    for trial in range(400):
        nb, nt = rnd.randint(0, 3), rnd.randint(0, 3)
        if nb + nt == 0:
            continue
        S = rnd.randint(3, 12)
        ths, rows, row = _random_rows(rnd, S, nb, nt)

        def col(c, memo, row=row):
            def g(th):
                r = memo[th] = row(th)
                return r[c]

            return g

        def root(c, memo, a, b, fa, fb, row=row):
            r = brent(lambda th: row(th)[c], a, b, fa, fb)
            memo[r] = row(r)
            return r

        run_min = [rnd.uniform(-0.1, 0.5) for _ in range(nb)]
        ref = scan_step(ths, rows, nb, nt, col, run_min)
        got = scan_step(ths, rows, nb, nt, col, run_min, root)
        assert got == ref, trial
        events += ref.event is not None
    assert events > 50


def test_needed_lines_keep_dependencies():
    lines = ["a = x0 + 1", "b = a * 2", "c = x1", "a = a + b", "d = a + c", "e = c * 3"]
    assert _needed(lines, ["d"]) == lines[:5]
    assert _needed(lines, ["e"]) == ["c = x1", "e = c * 3"]
    assert _needed(["if x: y = 1"], ["y"]) == ["if x: y = 1"]  # not an assignment: all kept

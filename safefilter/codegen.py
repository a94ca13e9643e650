"""Generated float code for the simulator's fast path.

For systems, barriers and triggers written as expressions, the closed loop's right-hand
side, one whole Dormand-Prince 5(4) step with its error estimate and dense output, and the
trigger function are printed as straight-line Python on floats from the sympy trees
(:func:`safefilter.expressions.python_lines`, given the expressions' tree references: its
lines come from the disk cache of :mod:`safefilter.exprcache` when they are there, without
sympy), compiled once and cached by their source.
Only whitelisted expression trees reach this code (no text of a config file is executed):
the generated source contains declared symbols, numbers and functions of ``math``.
Plain Python callables have no trees, and :func:`kernels` returns ``None`` for them: the
simulator then takes its plain path.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .barriers import Barrier
from .systems import ControlAffineSystem
from .triggers import Monitor

# Dormand-Prince 5(4) tableau and its dense-output matrix, written as in scipy's RK45
# (scipy/integrate/_ivp/rk.py, the same fractions, so the same floats: a test compares
# them bit for bit). Copied, not imported: ``scipy.integrate`` takes ~0.35 s to import,
# a third of a short sweep's start-up, and nothing else of it is used.
C = np.array([0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1])
A = np.array(
    [
        [0, 0, 0, 0, 0],
        [1 / 5, 0, 0, 0, 0],
        [3 / 40, 9 / 40, 0, 0, 0],
        [44 / 45, -56 / 15, 32 / 9, 0, 0],
        [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0],
        [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656],
    ]
)
B = np.array([35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
E = np.array([-71 / 57600, 0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])
# the optimum value of c_6 of Shampine (1986), as scipy
P = np.array(
    [
        [1, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
        [0, 0, 0, 0],
        [0, 131558114200 / 32700410799, -68118460800 / 10900136933, 87487479700 / 32700410799],
        [0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
        [0, 127303824393 / 49829197408, -318862633887 / 49829197408, 701980252875 / 199316789632],
        [0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
        [0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423],
    ]
)
NSTAGES = 6
_A, _B, _E, _P, _NSTAGES = A, B, E, P, NSTAGES


#: the root finder tolerances of safefilter.simulate.monitor (XTOL, RTOL, MAXITER; a test checks)
_XTOL, _RTOL, _MAXITER = 1e-14, 8.9e-16, 200
#: errors of the generated float code (math domain errors, overflow, complex powers)
_FAST_ERRORS = (ArithmeticError, ValueError, TypeError)
#: largest state dimension of the fast path (the generated code grows like 7 n)
FAST_MAX_STATES = 12
_CODE_CACHE: dict[str, Any] = {}
_ASSIGN = re.compile(r"^([A-Za-z_]\w*) = (.+)$")
_NAME = re.compile(r"[A-Za-z_]\w*")


@dataclass
class _Kernels:
    """Generated float functions of one closed loop (see :func:`_kernels`).

    ``rhs(x.., u..) -> xdot``; ``step(h, rtol, atol, x.., xdot.., u..) ->
    (err, x_new.., xdot_new.., Q..)`` (``(err,)`` when rejected); ``dense(theta, h, x.., Q..)
    -> x(theta)`` and ``dense_many(thetas, h, x.., Q..)`` the same at many thetas. The
    *watched functions* are the barriers (``h_j`` without offset) followed by the trigger
    terms; each row returned holds them and then the state ``y`` they were evaluated at:
    ``watch(y.., x_i.., u_i..)`` at one state, ``watch_th(theta, h, x.., Q.., x_i..,
    u_i..)`` at one point of a step's dense output, ``watch_many(thetas, ...)`` at many
    (a list of tuples, one call); ``watch_fn(h, ...)`` is ``theta -> row`` on one step and
    ``watch_col(h, ..., c, memo)`` is ``theta -> row[c]``, storing each row in ``memo``;
    The hot path has the same on tuples: ``step_t(h, rtol, atol, x, xdot, u) -> (err,
    x_new, xdot_new, Q)`` (``(err, None, None, None)`` when rejected), ``rhs_t(x, u)``, and
    ``bind(x_i.., u_i..) -> (at, many)``: ``at(y)`` and ``many(thetas, h, x, Q)`` as above
    for one interval; ``begin(x_i.., u_i..) -> (at, many, rhs(x_i, u_i), at(x_i))``; with ``t = (x_i.., u_i..)``: ``th_t(theta, h, x, Q, t)``,
    ``col_t(h, x, Q, t, c, memo)``, and ``root_t(h, x, Q, t, c, memo, a, b, fa, fb)``:
    Brent's root finder on ``row[c]`` with the watched functions inlined (only those
    ``row[c]`` needs), the iterates of :func:`safefilter.simulate.monitor.brent`; the
    row at the root it returns is kept in ``memo``; ``roots_t[c](h, x, Q, t, memo, a, b,
    fa, fb)`` is the same for column ``c``, and ``vals_t[c](h, x, Q, t)`` is ``theta ->
    row[c]`` with only the lines column ``c`` needs (no row kept).
    """

    rhs: Callable[..., tuple]
    step: Callable[..., tuple]
    dense: Callable[..., tuple]
    dense_many: Callable[..., list]
    watch: Callable[..., tuple]
    watch_th: Callable[..., tuple]
    watch_fn: Callable[..., Callable[[float], tuple]]
    watch_col: Callable[..., Callable[[float], float]]
    watch_many: Callable[..., list]
    step_t: Callable[..., tuple]
    rhs_t: Callable[..., tuple]
    norm_t: Callable[[tuple], float]
    bad_t: Callable[[tuple, float], bool]
    bind: Callable[..., tuple]
    begin: Callable[..., tuple]
    th_t: Callable[..., tuple]
    col_t: Callable[..., Callable[[float], float]]
    root_t: Callable[..., float]
    roots_t: tuple[Callable[..., float], ...]
    vals_t: tuple[Callable[..., Callable[[float], float]], ...]
    nbarriers: int
    nterms: int
    source: str
    #: the generated lines (rhs, step body, dense output, watched functions) and their
    #: names, from which :mod:`safefilter.simulate.compiled` prints its numba module
    parts: dict[str, Any] = field(default_factory=dict)


def _num(v: float) -> str:
    return repr(float(v))


def _rhs_lines(system: ControlAffineSystem, y: list[str], u: list[str], out: list[str], tag: str):
    """Lines ``out_i = f_i(y) + sum_j g_ij(y) u_j`` (zero terms dropped), or None."""
    from .expressions import MatrixExpression, VectorExpression, python_lines

    f, g = system.f, system.g
    n, m = system.nstates, system.ninputs
    if not (isinstance(f, VectorExpression) and isinstance(g, MatrixExpression)):
        return None
    if f.size != n or g.shape != (n, m) or f.n != n or g.n != n or f.names != g.names:
        return None
    fe = list(f.refs)
    exprs, names = _fg_entries(f, g, n, m, tag)
    lines = python_lines(exprs, f.names, y, names, prefix=f"{tag}c") if exprs else []
    for i in range(n):
        terms = []
        for j in range(m):
            e = g.refs[i][j]
            if e.zero:
                continue
            terms.append(u[j] if e.one else f"{tag}g{i * m + j}*{u[j]}")
        gu = " + ".join(terms)
        if fe[i].zero:
            lines.append(f"{out[i]} = {gu or '0.0'}" if len(terms) <= 1 else f"{out[i]} = ({gu})")
        else:
            lines.append(f"{out[i]} = {tag}f{i}" + (f" + ({gu})" if terms else ""))
    return lines


def _fg_entries(f: Any, g: Any, n: int, m: int, tag: str) -> tuple[list, list[str]]:
    """The entries of ``f`` and ``g`` that need code, and their names.

    ``f_i`` that are not identically 0 (``{tag}f{i}``), then ``g_ij`` that are neither 0 nor
    1 (``{tag}g{i * m + j}``): the zero entries drop out of the sums, the ones are the input.
    """
    exprs = [e for e in f.refs if not e.zero]
    names = [f"{tag}f{i}" for i, e in enumerate(f.refs) if not e.zero]
    for i in range(n):
        for j in range(m):
            e = g.refs[i][j]
            if not e.zero and not e.one:
                exprs.append(e)
                names.append(f"{tag}g{i * m + j}")
    return exprs, names


def _class_k_code(fn: Any, r: str, ns: dict[str, Any]) -> str:
    """Code of ``fn(r)`` for a float variable ``r``, as ``fn``'s float branch computes it."""
    from .class_k import Asymmetric, Cubic, Linear, OddPower, Shifted

    kind = type(fn)
    if kind is Asymmetric:  # (its float branch: positive(r) if r >= 0.0 else negative(r))
        pos = _class_k_code(fn.positive, r, ns)
        neg = _class_k_code(fn.negative, r, ns)
        return f"({pos} if {r} >= 0.0 else {neg})"
    if kind is Linear:
        return f"({_num(fn.gain)} * {r})"
    if kind is Cubic:
        return f"({_num(fn.gain)} * {r} * {r} * {r})"
    if kind is OddPower:
        return f"({_num(fn.gain)} * copysign(abs({r}) ** {_num(fn.power)}, {r}))"
    if kind is Shifted and isinstance(fn._offset, float):
        return f"(({_class_k_code(fn.base, f'({r} - {_num(fn.b)})', ns)}) - {_num(fn._offset)})"
    name = f"_k{len(ns)}"
    ns[name] = fn  # any other class-K object: called on the float
    return f"{name}({r})"


def _barrier_expr(bar: Barrier, gradient: bool):
    from .expressions import ScalarExpression

    e = bar.h
    if not isinstance(e, ScalarExpression):
        return None
    if gradient:
        gr = bar.grad
        if getattr(gr, "__self__", None) is not e or getattr(gr, "__func__", None) is not (
            ScalarExpression.gradient
        ):
            return None
    return e


def _region_monitor() -> type:
    from .region import _RegionMonitor

    return _RegionMonitor


def _monitor_lines(
    mon: Monitor,
    system: ControlAffineSystem,
    n: int,
    m: int,
    tag: str,
    ns: dict,
    known: dict | None = None,
) -> tuple[list[str], list[str]] | None:
    """Lines computing the trigger terms of ``mon`` at ``y*`` from ``xi*``, ``ui*``.

    Returns ``(lines, names)``: the names of the variables holding the terms, in the
    order of ``mon.terms`` (``None`` when a part has no expression form). ``known`` maps
    ``(tree digest, names)`` of a barrier already computed (without offset) to its
    variable: that value is reused (the same printed code, so the same float).
    """
    known = known or {}
    from . import triggers as tr
    from .expressions import python_lines

    y = [f"y{i}" for i in range(n)]
    kind = type(mon)
    lines: list[str] = []
    vals: list[str] = []
    if kind is tr._AnyOfMonitor:
        for k, member in enumerate(mon._watch):
            sub = _monitor_lines(member, system, n, m, f"{tag}m{k}_", ns, known)
            if sub is None:
                return None
            lines += sub[0]
            vals += sub[1]
    elif kind in (tr._NaiveMonitor, tr._StrongMonitor):
        diffs = [f"{tag}d{i}" for i in range(n)]
        lines += [f"{d} = xi{i} - y{i}" for i, d in enumerate(diffs)]
        lines.append(f"{tag}e = sqrt(" + " + ".join(f"{d}*{d}" for d in diffs) + ")")
        for j, term in enumerate(mon.terms_spec):
            bar = term[0]
            e = _barrier_expr(bar, gradient=False)
            if e is None or e.n != n:
                return None
            hv = f"{tag}h{j}"
            same = known.get((e.ref.id, tuple(e.names)))
            if same is not None:
                lines.append(f"{hv} = {same}")
            else:
                lines += python_lines([e.ref], e.names, y, [hv], prefix=f"{tag}b{j}c")
            if bar.offset != 0.0:
                lines.append(f"{hv} = {hv} + {_num(bar.offset)}")
            v = f"{tag}v{j}"
            ee = f"{tag}e"
            if kind is tr._NaiveMonitor:
                _, alpha, iota = term
                code = (
                    f"{_num(mon.sigma)} * abs({_class_k_code(alpha, hv, ns)})"
                    f" - {_class_k_code(iota, ee, ns)}"
                )
            else:
                _, alpha, beta, iota, sd = term
                code = (
                    f"{_class_k_code(beta, hv, ns)} - {_class_k_code(alpha, hv, ns)}"
                    f" + {_num(sd)} - {_class_k_code(iota, ee, ns)}"
                )
            lines.append(f"{v} = {code}")
            vals.append(v)
    elif kind is _region_monitor():
        # ball: r - |x - x_i|_2 (one term); box: r - |x_k - x_i,k| (one per coordinate)
        diffs = [f"{tag}d{i}" for i in range(n)]
        lines += [f"{d} = xi{i} - y{i}" for i, d in enumerate(diffs)]
        r = _num(mon.radius)
        if mon.shape == "box":
            for i, d in enumerate(diffs):
                lines.append(f"{tag}v{i} = {r} - abs({d})")
                vals.append(f"{tag}v{i}")
        else:
            lines.append(f"{tag}v = {r} - sqrt(" + " + ".join(f"{d}*{d}" for d in diffs) + ")")
            vals.append(f"{tag}v")
    elif kind is tr._DirectMonitor:
        if mon.system is not system:
            return None
        xd = [f"{tag}xd{i}" for i in range(n)]
        rl = _rhs_lines(system, y, [f"ui{j}" for j in range(m)], xd, f"{tag}r")
        if rl is None:
            return None
        lines += rl
        for j, (bar, beta, c) in enumerate(mon.terms_spec):
            e = _barrier_expr(bar, gradient=True)
            if e is None or e.n != n:
                return None
            hv, gr = f"{tag}h{j}", [f"{tag}g{j}_{i}" for i in range(n)]
            lines += python_lines(
                [e.ref, *e.gradient_refs], e.names, y, [hv, *gr], prefix=f"{tag}b{j}c"
            )
            if bar.offset != 0.0:
                lines.append(f"{hv} = {hv} + {_num(bar.offset)}")
            dot = " + ".join(f"{gi}*{xi}" for gi, xi in zip(gr, xd, strict=False))
            v = f"{tag}v{j}"
            lines.append(f"{v} = ({dot}) + {_class_k_code(beta, hv, ns)} - {_num(c)}")
            vals.append(v)
    else:
        return None
    if len(vals) != mon.nterms:
        return None
    return lines, vals


def _barrier_lines(
    bars: list[Barrier], n: int, tag: str, known: dict | None = None
) -> tuple[list[str], list[str]] | None:
    """Lines computing each barrier's ``h`` (without its offset) at ``y*``.

    ``known`` (filled here) maps each ``(tree digest, names)`` to its variable.
    """
    from .expressions import python_lines

    y = [f"y{i}" for i in range(n)]
    lines: list[str] = []
    names: list[str] = []
    for j, bar in enumerate(bars):
        e = _barrier_expr(bar, gradient=False)
        if e is None or e.n != n:
            return None
        hv = f"{tag}{j}"
        lines += python_lines([e.ref], e.names, y, [hv], prefix=f"{tag}{j}c")
        names.append(hv)
        if known is not None:
            known.setdefault((e.ref.id, tuple(e.names)), hv)
    return lines, names


#: :func:`safefilter.simulate.monitor.brent` with the function inlined: ``@EVAL@`` is
#: replaced by lines setting ``fcur`` from ``xcur``. The same floating-point operations
#: and comparisons, so the same iterates (``abs`` values computed once, ``min`` of two
#: written out as ``min`` picks: the second when it is smaller)
_BRENT_LINES = """\
xpre, xcur, fpre, fcur = xa, xb, fa, fb
if fpre == 0:
    return xpre
if fcur == 0:
    return xcur
xblk = fblk = spre = scur = 0.0
for _ in range(@MAXITER@):
    if fpre != 0 and fcur != 0 and ((fpre < 0) != (fcur < 0)):
        xblk, fblk = xpre, fpre
        spre = scur = xcur - xpre
    afcur = abs(fcur)
    if abs(fblk) < afcur:
        xpre, xcur, xblk = xcur, xblk, xcur
        fpre, fcur, fblk = fcur, fblk, fcur
        afcur = abs(fcur)
    delta = (@XTOL@ + @RTOL@ * abs(xcur)) / 2
    sbis = (xblk - xcur) / 2
    asbis = abs(sbis)
    if fcur == 0 or asbis < delta:
        return xcur
    aspre = abs(spre)
    if aspre > delta and afcur < abs(fpre):
        if xpre == xblk:
            stry = -fcur * (xcur - xpre) / (fcur - fpre)
        else:
            dpre = (fpre - fcur) / (xpre - xcur)
            dblk = (fblk - fcur) / (xblk - xcur)
            stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
        lim = 3 * asbis - delta
        if 2 * abs(stry) < (lim if lim < aspre else aspre):
            spre, scur = scur, stry
        else:
            spre = scur = sbis
    else:
        spre = scur = sbis
    xpre, fpre = xcur, fcur
    if abs(scur) > delta:
        xcur += scur
    else:
        xcur += delta if sbis > 0 else -delta
    @EVAL@
return xcur
"""


def _needed(lines: list[str], outs: list[str]) -> list[str]:
    """The lines (``name = code``) that ``outs`` depend on, in order (all when unsure)."""
    parsed = []
    for line in lines:
        mt = _ASSIGN.match(line)
        if mt is None:
            return list(lines)
        parsed.append((mt.group(1), set(_NAME.findall(mt.group(2)))))
    need = set(outs)
    keep = [False] * len(lines)
    for i in range(len(lines) - 1, -1, -1):
        name, deps = parsed[i]
        if name in need:
            keep[i] = True
            need |= deps
    return [line for line, k in zip(lines, keep, strict=True) if k]


def _brent_lines(eval_lines: list[str]) -> list[str]:
    """The lines of the inlined root finder (``eval_lines`` compute ``fcur`` at ``xcur``)."""
    out = []
    for line in _BRENT_LINES.splitlines():
        if line.strip() == "@EVAL@":
            pad = line[: len(line) - len(line.lstrip())]
            out += [pad + e for e in eval_lines]
            continue
        out.append(
            line.replace("@MAXITER@", str(_MAXITER))
            .replace("@XTOL@", repr(_XTOL))
            .replace("@RTOL@", repr(_RTOL))
        )
    return out


def _run_source(text: str, name: str, ns: dict[str, Any]) -> dict[str, Any]:
    """Compile (cached by its text) and run generated source; returns its namespace.

    The namespace holds ``math``'s names, ``ns`` (class-K objects the code calls) and only
    ``min``, ``max``, ``abs`` and ``range`` of the builtins.
    """
    code = _CODE_CACHE.get(text)
    if code is None:
        if len(_CODE_CACHE) > 256:
            _CODE_CACHE.clear()
        code = _CODE_CACHE[text] = compile(text, name, "exec")
    scope: dict[str, Any] = {k: getattr(math, k) for k in dir(math) if not k.startswith("_")}
    scope.update(ns)
    scope["__builtins__"] = {"min": min, "max": max, "abs": abs, "range": range}
    exec(code, scope)  # noqa: S102 - generated from whitelisted expression trees only
    return scope


def _kernels(
    system: ControlAffineSystem, mon: Monitor, barriers: list[Barrier] | None = None
) -> _Kernels | None:
    """Generate the fast-path kernels of ``system`` under ``mon`` (None: does not apply).

    ``barriers`` are the functions watched for safety (their ``h`` without offset), in
    the order of the simulator's watch list.
    """
    n, m = system.nstates, system.ninputs
    if n > FAST_MAX_STATES:
        return None
    try:
        return _generate(system, mon, n, m, list(barriers or []))
    except Exception:  # noqa: BLE001 - an expression the printer cannot write: plain path
        return None


def _generate(
    system: ControlAffineSystem, mon: Monitor, n: int, m: int, bars: list[Barrier]
) -> _Kernels | None:
    xs = [f"x{i}" for i in range(n)]
    us = [f"u{j}" for j in range(m)]
    ys = [f"y{i}" for i in range(n)]
    X, U = ", ".join(xs), ", ".join(us)
    ns: dict[str, Any] = {}
    # rhs
    rl = _rhs_lines(system, xs, us, [f"k{i}" for i in range(n)], "_r")
    if rl is None:
        return None
    src = [f"def _rhs({X}, {U}):", *("    " + s for s in rl)]
    src.append("    return (" + ", ".join(f"k{i}" for i in range(n)) + ",)")
    # one Dormand-Prince step (stage s has slopes k{s}_i; k0 = xdot given, k6 = xdot_new)
    k = [[f"k{s}_{i}" for i in range(n)] for s in range(_NSTAGES + 1)]
    src.append(f"def _step(h, rtol, atol, {X}, {', '.join(k[0])}, {U}):")
    body: list[str] = []
    for s in range(1, _NSTAGES):
        for i in range(n):
            terms = " + ".join(f"{_num(_A[s, r])}*{k[r][i]}" for r in range(s) if _A[s, r] != 0.0)
            body.append(f"y{i} = x{i} + ({terms}) * h")
        body += _rhs_lines(system, ys, us, k[s], f"_s{s}")
    for i in range(n):
        terms = " + ".join(f"{_num(_B[r])}*{k[r][i]}" for r in range(_NSTAGES) if _B[r] != 0.0)
        body.append(f"xn{i} = x{i} + h * ({terms})")
    body += _rhs_lines(system, [f"xn{i}" for i in range(n)], us, k[_NSTAGES], "_s6")
    for i in range(n):
        terms = " + ".join(f"{_num(_E[r])}*{k[r][i]}" for r in range(_NSTAGES + 1) if _E[r] != 0.0)
        body.append(f"e{i} = ({terms}) * h / (atol + rtol * max(abs(x{i}), abs(xn{i})))")
    body.append("err = sqrt((" + " + ".join(f"e{i}*e{i}" for i in range(n)) + f") / {n})")
    body.append("if not err <= 1.0:")
    body.append("    return (err if err == err else inf,)")
    qs = []
    for i in range(n):
        for j in range(4):
            terms = " + ".join(
                f"{k[r][i]}*{_num(_P[r, j])}" for r in range(_NSTAGES + 1) if _P[r, j] != 0.0
            )
            body.append(f"q{i}_{j} = {terms or '0.0'}")
            qs.append(f"q{i}_{j}")
    body.append(
        "return (err, "
        + ", ".join(f"xn{i}" for i in range(n))
        + ", "
        + ", ".join(k[_NSTAGES])
        + ", "
        + ", ".join(qs)
        + ")"
    )
    src += ["    " + s for s in body]
    # dense output (Horner form of x + h Q [t, t^2, t^3, t^4])
    Q = ", ".join(qs)
    dl = [
        f"y{i} = x{i} + h * (th * (q{i}_0 + th * (q{i}_1 + th * (q{i}_2 + th * q{i}_3))))"
        for i in range(n)
    ]
    src.append(f"def _dense(th, h, {X}, {Q}):")
    src += ["    " + s for s in dl]
    src.append("    return (" + ", ".join(ys) + ",)")
    XI = ", ".join(f"xi{i}" for i in range(n))
    UI = ", ".join(f"ui{j}" for j in range(m))
    known: dict = {}
    bl = _barrier_lines(bars, n, "_h", known)
    if bl is None:
        return None
    wl, wnames = list(bl[0]), list(bl[1])
    if mon.monitored:
        tl = _monitor_lines(mon, system, n, m, "_t", ns, known)
        if tl is None:
            return None
        wl += tl[0]
        wnames += tl[1]
    # rows: the watched functions, then the state they were evaluated at
    ret = "(" + ", ".join(wnames + ys) + ",)"
    # watched functions at one state, at one theta of a step, and at many thetas
    src.append(f"def _watch({', '.join(ys)}, {XI}, {UI}):")
    src += ["    " + s for s in wl]
    src.append(f"    return {ret}")
    src.append(f"def _watch_th(th, h, {X}, {Q}, {XI}, {UI}):")
    src += ["    " + s for s in dl + wl]
    src.append(f"    return {ret}")
    src.append(f"def _watch_fn(h, {X}, {Q}, {XI}, {UI}):")
    src.append("    def _f(th):")
    src += ["        " + s for s in dl + wl]
    src.append(f"        return {ret}")
    src.append("    return _f")
    src.append(f"def _watch_col(h, {X}, {Q}, {XI}, {UI}, _c, _memo):")
    src.append("    def _g(th):")
    src += ["        " + s for s in dl + wl]
    src.append(f"        _row = {ret}")
    src.append("        _memo[th] = _row")
    src.append("        return _row[_c]")
    src.append("    return _g")
    # the same on tuples, bound to one interval's (x_i, u_i): the simulator's hot path
    src.append("def _step_t(h, rtol, atol, _x, _xd, _u):")
    src.append(f"    ({X},) = _x")
    src.append(f"    ({', '.join(k[0])},) = _xd")
    src.append(f"    ({U},) = _u")
    for line in body:
        if line.startswith("    return (err if err"):
            line = "    return (err if err == err else inf), None, None, None"
        elif line.startswith("return (err, "):
            line = (
                "return err, ("
                + ", ".join(f"xn{i}" for i in range(n))
                + ",), ("
                + ", ".join(k[_NSTAGES])
                + ",), ("
                + ", ".join(qs)
                + ",)"
            )
        src.append("    " + line)
    src.append("def _rhs_t(_x, _u):")
    src.append("    return _rhs(*_x, *_u)")
    # |v| summed in order, as the compiled segment's _norm (math.hypot rounds otherwise)
    # the state outside |x_i| <= bound, or not a number (the driver's divergence check)
    src.append("def _bad_t(_x, bound):")
    src.append(f"    ({X},) = _x")
    src.append(
        "    return not (" + " and ".join(f"-bound <= x{i} <= bound" for i in range(n)) + ")"
    )
    src.append("def _norm_t(_v):")
    src.append(f"    ({X},) = _v")
    src.append("    return sqrt(" + " + ".join(f"x{i}*x{i}" for i in range(n)) + ")")
    src.append(f"def _bind({XI}, {UI}):")
    src.append("    def _at(_y):")
    src.append(f"        ({', '.join(ys)},) = _y")
    src += ["        " + s for s in wl]
    src.append(f"        return {ret}")
    src.append("    def _many(ths, h, _x, _q):")
    src.append(f"        ({X},) = _x")
    src.append(f"        ({Q},) = _q")
    src.append("        out = []")
    src.append("        for th in ths:")
    src += ["            " + s for s in dl + wl]
    src.append(f"            out.append({ret})")
    src.append("        return out")
    src.append("    return _at, _many")
    # an event: the interval's functions, x' and the watched row at (x_i, u_i), one call
    src.append(f"def _begin({XI}, {UI}):")
    src.append(f"    _at, _many = _bind({XI}, {UI})")
    src.append(f"    return _at, _many, _rhs({XI}, {UI}), _at(({XI},))")
    # the rest, rarely called, with (x_i, u_i) as a tuple (nothing to bind at each event)
    T = f"    ({XI}, {UI},) = _t"
    src.append("def _th_t(th, h, _x, _q, _t):")
    src += [f"    ({X},) = _x", f"    ({Q},) = _q", T]
    src += ["    " + s for s in dl + wl]
    src.append(f"    return {ret}")
    src.append("def _col_t(h, _x, _q, _t, _c, _memo):")
    src.append("    def _g(th):")
    src += [f"        ({X},) = _x", f"        ({Q},) = _q", "    " + T]
    src += ["        " + s for s in dl + wl]
    src.append(f"        _row = {ret}")
    src.append("        _memo[th] = _row")
    src.append("        return _row[_c]")
    src.append("    return _g")
    # Brent on one column: only the lines that column needs inside the iteration, the
    # whole row at the root (kept in memo)
    for c, name in enumerate(wnames):
        need = _needed(dl + wl, [name])
        src.append(f"def _root{c}_t(h, _x, _q, _t, _memo, xa, xb, fa, fb):")
        src += [f"    ({X},) = _x", f"    ({Q},) = _q", T]
        ev = ["th = xcur", *need, f"fcur = {name}"]
        # where the column needs every line, the row at the last point evaluated is at hand
        whole = len(need) == len(dl + wl)
        if whole:
            src.append("    th = None")
        for line in _brent_lines(ev):
            body_ = line.strip()
            if body_.startswith("return "):
                pad = line[: len(line) - len(line.lstrip())]
                src.append(f"    {pad}_r = {body_[7:]}")
                if whole:
                    src.append(
                        f"    {pad}_memo[_r] = {ret} if _r == th else _th_t(_r, h, _x, _q, _t)"
                    )
                else:
                    src.append(f"    {pad}_memo[_r] = _th_t(_r, h, _x, _q, _t)")
                line = f"{pad}return _r"
            src.append("    " + line)
    src.append("_roots_t = (" + "".join(f"_root{c}_t, " for c in range(len(wnames))) + ")")
    # theta -> row[c] on one step, with only the lines column c needs (refinements)
    for c, name in enumerate(wnames):
        need = _needed(dl + wl, [name])
        src.append(f"def _val{c}_t(h, _x, _q, _t):")
        src += [f"    ({X},) = _x", f"    ({Q},) = _q", T]
        src.append("    def _v(th):")
        src += ["        " + s for s in need]
        src.append(f"        return {name}")
        src.append("    return _v")
    src.append("_vals_t = (" + "".join(f"_val{c}_t, " for c in range(len(wnames))) + ")")
    src.append("def _root_t(h, _x, _q, _t, _c, _memo, xa, xb, fa, fb):")
    src.append("    return _roots_t[_c](h, _x, _q, _t, _memo, xa, xb, fa, fb)")
    src.append(f"def _watch_many(ths, h, {X}, {Q}, {XI}, {UI}):")
    src.append("    out = []")
    src.append("    for th in ths:")
    src += ["        " + s for s in dl + wl]
    src.append(f"        out.append({ret})")
    src.append("    return out")
    src.append(f"def _dense_many(ths, h, {X}, {Q}):")
    src.append("    out = []")
    src.append("    for th in ths:")
    src += ["        " + s for s in dl]
    src.append("        out.append((" + ", ".join(ys) + ",))")
    src.append("    return out")
    text = "\n".join(src) + "\n"
    scope = _run_source(text, "<safefilter-fast-path>", ns)
    return _Kernels(
        rhs=scope["_rhs"],
        step=scope["_step"],
        dense=scope["_dense"],
        dense_many=scope["_dense_many"],
        watch=scope["_watch"],
        watch_th=scope["_watch_th"],
        watch_fn=scope["_watch_fn"],
        watch_col=scope["_watch_col"],
        watch_many=scope["_watch_many"],
        step_t=scope["_step_t"],
        rhs_t=scope["_rhs_t"],
        norm_t=scope["_norm_t"],
        bad_t=scope["_bad_t"],
        bind=scope["_bind"],
        begin=scope["_begin"],
        th_t=scope["_th_t"],
        col_t=scope["_col_t"],
        root_t=scope["_root_t"],
        roots_t=scope["_roots_t"],
        vals_t=scope["_vals_t"],
        nbarriers=len(bars),
        nterms=len(wnames) - len(bars),
        source=text,
        parts={
            "n": n,
            "m": m,
            "rhs": rl,
            "body": body,
            "dense": dl,
            "watch": wl,
            "names": wnames,
            "q": qs,
            "k": k,
            "ns": dict(ns),
        },
    )


#: largest ``nbarriers * nstates`` of the generated CBF-QP rows (their code grows with it)
QP_ROWS_MAX = 20_000


def qp_rows(
    system: ControlAffineSystem, barriers: list[Barrier], alphas: list[Any], margin: float
) -> Callable[..., tuple[float, ...]] | None:
    """The CBF-QP's rows as one generated float function, or ``None`` where it does not apply.

    ``rows(x0, .., x_{n-1})`` returns the ``nb * m`` entries of ``G = -Lgh`` (row major),
    the ``nb`` entries of ``h = Lfh + alpha(h + offset) - d`` (the rows of
    :meth:`safefilter.filter.CBFQPFilter.constraints`), and the sum of every value it
    computed (``f``, ``g``, ``h``, ``grad h``: finite exactly when the numpy rows would not
    meet a NaN or an infinity, unless the sum overflows), computed as that method does:
    ``grad h . f`` and ``grad h . g`` summed left to right over the entries that are not
    identically zero, ``alpha`` as its float branch. It applies when ``f``, ``g`` and
    every barrier (value and gradient) are expressions over the same states. It raises
    what the float code raises (``OverflowError``, ``ValueError``) and returns NaN or
    infinities as they come: the caller checks, and explains through the checked path.
    """
    made = _qp_row_lines(system, barriers, alphas, margin)
    if made is None:
        return None
    xs, body, outs_g, outs_h, ns = made
    src = [f"def _qp_rows({', '.join(xs)}):", *("    " + s for s in body)]
    src.append("    return (" + ", ".join(outs_g + outs_h) + ", _w)")
    text = "\n".join(src) + "\n"
    fn = _run_source(text, "<safefilter-qp-rows>", ns)["_qp_rows"]
    fn.source = text
    return fn


def qp_event(
    system: ControlAffineSystem,
    barriers: list[Barrier],
    alphas: list[Any],
    margin: float,
    nominal: Any,
    neg_diag: list[float],
) -> Callable[..., tuple[float, ...]] | None:
    """The numbers of one CBF-QP event as one generated float function, or ``None``.

    ``event(x0, .., x_{n-1})`` returns ``(*h, *G, *q, *u, w)``: the rows of
    :func:`qp_rows` (``h`` first), ``q_i = neg_diag[i] * u_i`` (``q = -W u`` for the
    diagonal ``W``, one product per entry as ``CBFQPFilter._q``), the nominal input ``u``
    as :func:`float_function` computes it (its lines, temporaries renamed) and
    :func:`qp_rows`'s sum ``w``: every number is the one those functions give, in the
    order :meth:`safefilter.qp.DaqpFixed.run_rows` takes. It applies where
    :func:`qp_rows` does and ``nominal`` is a :class:`~safefilter.expressions.VectorExpression`
    of ``m`` entries over the system's states, in their order. The caller checks
    finiteness (the sum of the tuple) and takes the separate functions where it fails.
    """
    from .expressions import VectorExpression, python_lines

    made = _qp_row_lines(system, barriers, alphas, margin)
    m = system.ninputs
    if made is None or not isinstance(nominal, VectorExpression) or nominal.size != m:
        return None
    if tuple(nominal.names) != tuple(system.f.names) or len(neg_diag) != m:
        return None
    xs, body, outs_g, outs_h, ns = made
    outs_u = [f"_o{j}" for j in range(m)]
    try:  # (float_function's lines: the same arguments, so the same code)
        lines = python_lines(list(nominal.refs), nominal.names, xs, outs_u, prefix="_c")
    except Exception:  # noqa: BLE001 - a function the printer lacks
        return None
    # the nominal's temporaries renamed _c<i> -> _n<i> (the rows' are _c<i>): a rename
    # after printing, so the code is float_function's
    lines = [_NOMINAL_TEMP.sub(r"_n\1", s) for s in lines]
    outs_q = [f"_q{j}" for j in range(m)]
    lines += [f"{qj} = ({float(d)!r}) * {uj}" for qj, d, uj in zip(outs_q, neg_diag, outs_u)]
    src = [f"def _qp_event({', '.join(xs)}):", *("    " + s for s in lines + body)]
    src.append("    return (" + ", ".join(outs_h + outs_g + outs_q + outs_u) + ", _w)")
    text = "\n".join(src) + "\n"
    fn = _run_source(text, "<safefilter-qp-event>", ns)["_qp_event"]
    fn.source = text
    return fn


_NOMINAL_TEMP = re.compile(r"\b_c(\d+)\b")


def _qp_row_lines(
    system: ControlAffineSystem, barriers: list[Barrier], alphas: list[Any], margin: float
) -> tuple[list[str], list[str], list[str], list[str], dict[str, Any]] | None:
    """``(xs, body, outs_g, outs_h, ns)`` of :func:`qp_rows` (``None`` where it does not
    apply): the argument names, the lines (the sum ``_w`` last), the names of ``G``'s and
    ``h``'s entries and the objects the code calls."""
    from .expressions import MatrixExpression, VectorExpression, python_lines

    f, g = system.f, system.g
    n, m = system.nstates, system.ninputs
    if not (isinstance(f, VectorExpression) and isinstance(g, MatrixExpression)):
        return None
    if f.size != n or g.shape != (n, m) or f.names != g.names:
        return None
    if not barriers or len(barriers) * n > QP_ROWS_MAX:
        return None
    exprs_b = []
    for bar in barriers:
        e = _barrier_expr(bar, gradient=True)
        if e is None or tuple(e.names) != tuple(f.names):
            return None
        exprs_b.append(e)
    xs = [f"x{i}" for i in range(n)]
    fe = list(f.refs)
    exprs, names = _fg_entries(f, g, n, m, "_")
    for j, e in enumerate(exprs_b):
        exprs.append(e.ref)
        names.append(f"_h{j}")
        for i, d in enumerate(e.gradient_refs):
            if not d.zero:
                exprs.append(d)
                names.append(f"_d{j}_{i}")
    ns: dict[str, Any] = {}
    body = python_lines(exprs, f.names, xs, names, prefix="_c")
    outs_g, outs_h = [], []
    for j, (bar, e, alpha) in enumerate(zip(barriers, exprs_b, alphas, strict=True)):
        grad = e.gradient_refs
        for k in range(m):
            terms = []
            for i in range(n):
                gik = g.refs[i][k]
                if grad[i].zero or gik.zero:
                    continue
                terms.append(f"_d{j}_{i}" if gik.one else f"_d{j}_{i}*_g{i * m + k}")
            body.append(f"_G{j}_{k} = -({' + '.join(terms) or '0.0'})")
            outs_g.append(f"_G{j}_{k}")
        lf = [f"_d{j}_{i}*_f{i}" for i in range(n) if not grad[i].zero and not fe[i].zero]
        body.append(f"_hx{j} = _h{j} + {_num(bar.offset)}")
        ah = _class_k_code(alpha, f"_hx{j}", ns)
        body.append(f"_v{j} = ({' + '.join(lf) or '0.0'}) + {ah} - {_num(margin)}")
        outs_h.append(f"_v{j}")
    # a witness: the sum of every value computed (f, g, h, grad h), so that a NaN or an
    # infinity the rows do not multiply in (a zero gradient entry) is still seen, as
    # the numpy rows see it (0 * inf)
    body.append("_w = " + (" + ".join(names) if names else "0.0"))
    return xs, body, outs_g, outs_h, ns


def float_function(exprs: Any, symbols: Any) -> Callable[..., tuple] | None:
    """``exprs`` as one generated float function ``f(x0, .., x_{n-1}) -> tuple``, or ``None``.

    The code is :func:`~safefilter.expressions.python_lines`'s, the same the fast path and
    the compiled kernel run (``x**2`` as ``x*x``, which CPython's ``pow`` does not always
    round the same way), so a value computed here equals theirs bit for bit. ``None``
    where the printer cannot write an expression (the caller keeps ``lambdify``'s).
    """
    from .expressions import python_lines

    try:
        xs = [f"x{i}" for i in range(len(symbols))]
        outs = [f"_o{j}" for j in range(len(exprs))]
        body = python_lines(list(exprs), symbols, xs, outs, prefix="_c")
    except Exception:  # noqa: BLE001 - a function the printer lacks
        return None
    src = [f"def _f({', '.join(xs)}):", *("    " + s for s in body)]
    src.append("    return (" + ", ".join(outs) + ",)")
    text = "\n".join(src) + "\n"
    return _run_source(text, "<safefilter-float-function>", {})["_f"]


def controller_lines(ctrl: Any, gen: _Kernels) -> list[str] | None:
    """The lines of ``u = k(x)`` for the segment, or ``None`` where events stay in Python.

    A :class:`~safefilter.filter.NominalController` (not a subclass) whose nominal is an
    expression over the system's states, of the input's size: ``u_j`` from the
    expression's float code, clipped to the box as ``ControlAffineSystem.clip`` does.
    """
    from .expressions import VectorExpression, python_lines
    from .filter import NominalController

    if type(ctrl) is not NominalController or {"solve", "_solve"} & set(vars(ctrl)):
        return None  # (a subclass, or a solve set on the instance: called as written)
    src = getattr(ctrl.nominal, "source", None)
    system = ctrl.system
    n, m = gen.parts["n"], gen.parts["m"]
    if not isinstance(src, VectorExpression) or src.size != m or src.n != n:
        return None
    if tuple(src.names) != tuple(getattr(system.f, "names", ())):
        return None  # (the states in the order of the generated code's x)
    xs = [f"x{i}" for i in range(n)]
    lines = python_lines(list(src.refs), src.names, xs, [f"u{j}" for j in range(m)], prefix="_n")
    for j in range(m):
        if system.u_min is not None:
            lo = float(system.u_min[j])
            lines.append(f"u{j} = {lo!r} if u{j} < {lo!r} else u{j}")
        if system.u_max is not None:
            hi = float(system.u_max[j])
            lines.append(f"u{j} = {hi!r} if u{j} > {hi!r} else u{j}")
    return lines


def controller_function(ctrl: Any, gen: _Kernels) -> Callable[[tuple], tuple] | None:
    """:func:`controller_lines` as a float function on the state tuple: ``x -> u``.

    The fast path's controller at events (the compiled segment runs the same lines), or
    ``None`` where :func:`controller_lines` does not apply. A value that is not a finite
    float (NaN, an infinity, a complex number, a math error) is for the caller to hand to
    the controller itself, which reports it.
    """
    lines = controller_lines(ctrl, gen)
    if lines is None:
        return None
    n, m = gen.parts["n"], gen.parts["m"]
    xs = ", ".join(f"x{i}" for i in range(n))
    src = ["def _ctrl_t(_x):", f"    ({xs},) = _x", *("    " + s for s in lines)]
    src.append("    return (" + ", ".join(f"u{j}" for j in range(m)) + ",)")
    return _run_source("\n".join(src) + "\n", "<safefilter-controller>", {})["_ctrl_t"]

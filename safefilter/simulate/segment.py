"""The between-events segment of the event loop, compiled once with numba.

A line-by-line port of the Python path: one iteration of the stepping branch of
:func:`safefilter.simulate.driver._loop` (``_advance``), :func:`.monitor.scan_step`, its
``_barriers`` and ``_negative_stretches``, :func:`.monitor.brent`,
:func:`.monitor.fminbound` and :func:`.driver._note_step`, and for a compiled nominal
controller the driver's handling of an event (``_event``: its checks, ``_Run.evaluate``
and the reset of ``begin``; ``_on_schedule``: a periodic trigger's event and next time): the same floating-point operations in the same order and the
same comparisons, so the same samples, the same iterates and the same events (``tests/test_compiled.py`` compares the two paths on the
shipped configs and on scenes built to exercise every branch). **A change to any of
those functions must be made here too.**

Nothing here depends on the closed loop: its functions (one Dormand-Prince step, the
watched functions at a point of a step, at a state, the right-hand side, the dense
output) come in as ``numba.cfunc`` pointers printed per closed loop by
:mod:`safefilter.simulate.compiled`, and its sizes and offsets as the layout vector
``L``. So this module compiles once per machine (numba's on-disk cache) and a new closed
loop costs only the compile of its small printed functions. All state lives in one float
vector ``F`` (read and written in place); stored trajectory rows go to ``TRAJ`` (``t``,
the state, a force flag), which Python drains after each call. Imported only when numba
is installed (the extra ``fast``).
"""

# ruff: noqa: F841, E741 - every function unpacks the whole layout; names as in the Python path

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

KAPPA = 2.0
MIN_XTOL = 1e-10
XTOL = 1e-14
RTOL = 8.9e-16
MAXITER = 200
MAX_SAMPLES = 2048
#: driver.ARC_REL
ARC_REL = 1e-5
DELTA = 1e-3
#: driver.BACK_MAX
BACK_MAX = 0.1
#: monitor.POST_START
POST_START = 1e-3
GOLD = 0.5 * (3.0 - math.sqrt(5.0))
#: codes returned by ``_advance``
LANDED, EVENT, CONTINUE, MAXSTEPS, UNDERFLOW, DIVERGED, NONFINITE, FULL = 0, 1, 2, 3, 4, 5, 6, 7
#: (an event the segment handled left the trigger at its boundary: Python fires at once)
BOUNDARY = 8
#: scalar slots of F
I_T, I_H, I_SLOPE, I_DT1, I_STEPS, I_NSTEPS, I_NREJ, I_SAMPLES, I_REFS = 0, 1, 2, 3, 4, 5, 6, 7, 8
I_TUNSAFE, I_TIMEUNSAFE, I_TSTOP, I_FIRE, I_BADC, I_BADV, I_BADT, I_NTRAJ = range(9, 17)
I_RTOL, I_ATOL, I_MAXSTEP, I_ELL, I_BOUND, I_MAXSTEPS = 17, 18, 19, 20, 21, 22
#: events handled in the segment (a compiled controller, see _event): on (1) or off (0),
#: events in the buffer, how many more the budget allows, t_final, the last event's time
I_CTRL, I_NEV, I_EVLEFT, I_TFINAL, I_LASTEV = 23, 24, 25, 26, 27
#: a periodic schedule kept here (1) or in Python (0): its period, anchor, count, next time
I_SCHED, I_PER, I_ANCHOR, I_COUNT, I_NEXT = 28, 29, 30, 31, 32
#: triggers.SCHEDULE_TOL
SCHEDULE_TOL = 1e-12


# --------------------------------------------------------------------------- the closed loop's functions
# They are numba cfuncs printed per closed loop (safefilter.simulate.compiled); the segment
# receives their C addresses (in the layout vector) and calls them through these
# intrinsics, so nothing here depends on the closed loop and the module is cached once.


def _data(context, builder, aryty, ary):
    return context.make_array(aryty)(context, builder, value=ary).data


_DBL = ir.DoubleType()
_PTR = _DBL.as_pointer()


def _fn(builder, addr, ret, args):
    return builder.inttoptr(addr, ir.FunctionType(ret, args).as_pointer())


@intrinsic
def _call_step(typingctx, addr, h, F):
    """``step(h, F) -> err`` at the C address ``addr``."""

    def codegen(context, builder, sig, args):
        fn = _fn(builder, args[0], _DBL, [_DBL, _PTR])
        return builder.call(fn, [args[1], _data(context, builder, sig.args[2], args[2])])

    return types.float64(addr, h, F), codegen


@intrinsic
def _call_row(typingctx, addr, th, h, F, out):
    """``row(theta, h, F, out)``: the watched functions and the state at ``theta``."""

    def codegen(context, builder, sig, args):
        fn = _fn(builder, args[0], ir.VoidType(), [_DBL, _DBL, _PTR, _PTR])
        f = _data(context, builder, sig.args[3], args[3])
        o = _data(context, builder, sig.args[4], args[4])
        builder.call(fn, [args[1], args[2], f, o])
        return context.get_dummy_value()

    return types.void(addr, th, h, F, out), codegen


@intrinsic
def _call_at(typingctx, addr, F, out):
    """``row_at(F, out)``: the watched functions at the state ``F[OX]``."""

    def codegen(context, builder, sig, args):
        fn = _fn(builder, args[0], ir.VoidType(), [_PTR, _PTR])
        f = _data(context, builder, sig.args[1], args[1])
        o = _data(context, builder, sig.args[2], args[2])
        builder.call(fn, [f, o])
        return context.get_dummy_value()

    return types.void(addr, F, out), codegen


@intrinsic
def _call_ctrl(typingctx, addr, F):
    """``ctrl(F) -> ok``: the input at ``F[OX]`` into ``F[OU]``; 1.0 when it is finite."""

    def codegen(context, builder, sig, args):
        fn = _fn(builder, args[0], _DBL, [_PTR])
        return builder.call(fn, [_data(context, builder, sig.args[1], args[1])])

    return types.float64(addr, F), codegen


@intrinsic
def _call_rhs(typingctx, addr, F):
    """``rhs_into(F)``: ``F[OXD] = f(x) + g(x) u``."""

    def codegen(context, builder, sig, args):
        fn = _fn(builder, args[0], ir.VoidType(), [_PTR])
        builder.call(fn, [_data(context, builder, sig.args[1], args[1])])
        return context.get_dummy_value()

    return types.void(addr, F), codegen


@intrinsic
def _call_dense(typingctx, addr, th, h, F, out, o):
    """``dense_into(theta, h, F, out, o)``: the state at ``theta`` into ``out[o:o + n]``."""

    def codegen(context, builder, sig, args):
        fn = _fn(builder, args[0], ir.VoidType(), [_DBL, _DBL, _PTR, _PTR, ir.IntType(64)])
        f = _data(context, builder, sig.args[3], args[3])
        out_ = _data(context, builder, sig.args[4], args[4])
        builder.call(fn, [args[1], args[2], f, out_, args[5]])
        return context.get_dummy_value()

    return types.void(addr, th, h, F, out, o), codegen


@njit(cache=True)
def _lay(L):
    """The layout vector as named sizes and offsets (see compiled._layout)."""
    return (
        L[0], L[1], L[2], L[3], L[4], L[5], L[6], L[7], L[8], L[9], L[10],
        L[11], L[12], L[13], L[14], L[15], L[16], L[17], L[18], L[19], L[20], L[21],
    )  # fmt: skip


@njit(cache=True)
def _col(fr, th, h, F, c, buf):
    _call_row(fr, th, h, F, buf)
    return buf[c]


@njit(cache=True)
def _brent(fr, h, F, c, buf, xa, xb, fa, fb):
    xpre, xcur, fpre, fcur = xa, xb, fa, fb
    if fpre == 0:
        return xpre
    if fcur == 0:
        return xcur
    xblk = 0.0
    fblk = 0.0
    spre = 0.0
    scur = 0.0
    for _ in range(MAXITER):
        if fpre != 0 and fcur != 0 and ((fpre < 0) != (fcur < 0)):
            xblk, fblk = xpre, fpre
            spre = xcur - xpre
            scur = spre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (XTOL + RTOL * abs(xcur)) / 2
        sbis = (xblk - xcur) / 2
        if fcur == 0 or abs(sbis) < delta:
            return xcur
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:
                stry = -fcur * (xcur - xpre) / (fcur - fpre)
            else:
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            lim = 3 * abs(sbis) - delta
            aspre = abs(spre)
            if 2 * abs(stry) < (lim if lim < aspre else aspre):
                spre, scur = scur, stry
            else:
                spre = sbis
                scur = sbis
        else:
            spre = sbis
            scur = sbis
        xpre, fpre = xcur, fcur
        if abs(scur) > delta:
            xcur += scur
        else:
            xcur += delta if sbis > 0 else -delta
        fcur = _col(fr, xcur, h, F, c, buf)
    return xcur


@njit(cache=True)
def _fminbound(fr, h, F, c, buf, a, b):
    fa = _col(fr, a, h, F, c, buf)
    fb = _col(fr, b, h, F, c, buf)
    x = a + GOLD * (b - a)
    w = x
    v = x
    fx = _col(fr, x, h, F, c, buf)
    fw = fx
    fv = fx
    d = 0.0
    e = 0.0
    lo, hi = a, b
    for _ in range(200):
        xm = 0.5 * (lo + hi)
        tol1 = 1.5e-8 * abs(x) + MIN_XTOL / 3.0
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (hi - lo):
            break
        golden = True
        if abs(e) > tol1:
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            r = e
            e = d
            if abs(p) < abs(0.5 * q * r) and q * (lo - x) < p and p < q * (hi - x):
                d = p / q
                u = x + d
                if (u - lo) < tol2 or (hi - u) < tol2:
                    d = tol1 if xm >= x else -tol1
                golden = False
        if golden:
            e = (hi - x) if x < xm else (lo - x)
            d = GOLD * e
        u = x + (d if abs(d) >= tol1 else (tol1 if d > 0 else -tol1))
        fu = _col(fr, u, h, F, c, buf)
        if fu <= fx:
            if u >= x:
                lo = x
            else:
                hi = x
            v, fv, w, fw, x, fx = w, fw, x, fx, u, fu
        else:
            if u < x:
                lo = u
            else:
                hi = u
            if fu <= fw or w == x:
                v, fv, w, fw = w, fw, u, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu
    # min(((fx, x), (fa, a), (fb, b))): the smallest value, ties to the smaller theta
    bx, bf = x, fx
    if fa < bf or (fa == bf and a < bx):
        bx, bf = a, fa
    if fb < bf or (fb == bf and b < bx):
        bx, bf = b, fb
    return bx, bf


@njit(cache=True)
def _less(ta, va, tb, vb):
    return ta < tb or (ta == tb and va < vb)


@njit(cache=True)
def _negative(fr, st, sv, h, F, c, buf, cut, out):
    """The stretches where column ``c`` is < 0 (``_negative_stretches``), appended to out."""
    L = st.shape[0]
    has_start = sv[0] < 0
    start = st[0]
    for k in range(L - 1):
        ta, va, tb, vb = st[k], sv[k], st[k + 1], sv[k + 1]
        if (va < 0) == (vb < 0):
            continue
        if va == 0 or vb == 0 or ta == tb:
            root = ta if va == 0 else tb
        else:
            root = _brent(fr, h, F, c, buf, ta, tb, va, vb)
        if vb < 0:
            start = root
            has_start = True
        elif has_start:
            out.append((start, root))
            has_start = False
    if has_start:
        out.append((start, cut))


@njit(cache=True)
def _spread(vl, v, vr, ta, tb, tc):
    """``monitor.spread``: the neighbours' difference, weighed by their spacings."""
    var = vl - v if vl > vr else vr - v
    da = tb - ta
    db = tc - tb
    if da > 4.0 * db:
        return var * (da / (4.0 * db)) if db > 0 else math.inf
    if db > 4.0 * da:
        return var * (db / (4.0 * da)) if da > 0 else math.inf
    return var


@njit(cache=True)
def _swap_back(L, F):
    """Exchange the step's start and dense output with the last step's (compiled._layout's
    OXP, OQP after OSKIP): the row and dense functions then evaluate the last step."""
    N, NB, NT = L[0], L[2], L[3]
    OX, OQ, OSKIP = L[6], L[19], L[21]
    OXP = OSKIP + NT
    for i in range(N):
        a = F[OX + i]
        F[OX + i] = F[OXP + i]
        F[OXP + i] = a
    for i in range(4 * N):
        a = F[OQ + i]
        F[OQ + i] = F[OXP + N + i]
        F[OXP + N + i] = a


@njit(cache=True)
def _barriers(fr, L, bt, BV, h, F, buf, cut, minima, stretches, AR, ja, ta_after):
    """Per barrier: the minimum over the samples, refined, and the negative stretches.

    ``bt`` (S,) thetas, ``BV`` (S, NB) barrier values; writes ``minima`` (NB, 2) and
    appends the negative stretches of the original barriers to ``stretches``. With
    ``ja < AR.shape[0]``, ``AR[ja, c]`` is the last sample's right neighbour (a sample
    past the event, ``monitor._barriers``'s ``after``). Returns the number of refinements.
    """
    (
        N,
        M,
        NB,
        NT,
        NW,
        W,
        OX,
        OXD,
        OU,
        OTI,
        OR0,
        OS1,
        OS0,
        OMV,
        OMT,
        OORIG,
        OEV,
        OXN,
        OXDN,
        OQ,
        OMX,
        OSKIP,
    ) = _lay(L)
    S = bt.shape[0]
    nref = 0
    has_after = ja < AR.shape[0]
    for c in range(NB):
        best_v = BV[0, c]
        best_t = bt[0]
        for k in range(1, S):
            if BV[k, c] < best_v:
                best_v = BV[k, c]
                best_t = bt[k]
        extra = [(0.0, 0.0) for _ in range(0)]
        rm = F[OMV + c]
        if has_after and S >= 2:
            vl, v, vr = BV[S - 2, c], BV[S - 1, c], AR[ja, c]
            if vl >= v and v <= vr:
                var = _spread(vl, v, vr, bt[S - 2], bt[S - 1], ta_after)
                low = best_v if best_v < rm else rm
                if v <= KAPPA * var or v < low + var:
                    nref += 1
                    tm, vm = _fminbound(fr, h, F, c, buf, bt[S - 2], bt[S - 1])
                    extra.append((tm, vm))
                    if vm < best_v:
                        best_t, best_v = tm, vm
        if S > 2:
            for k in range(1, S - 1):
                vl, v, vr = BV[k - 1, c], BV[k, c], BV[k + 1, c]
                if vl >= v and v <= vr:
                    var = _spread(vl, v, vr, bt[k - 1], bt[k], bt[k + 1])
                    low = best_v if best_v < rm else rm
                    if v <= KAPPA * var or v < low + var:
                        nref += 1
                        tm, vm = _fminbound(fr, h, F, c, buf, bt[k - 1], bt[k + 1])
                        extra.append((tm, vm))
                        if vm < best_v:
                            best_t, best_v = tm, vm
        has_back = False
        back_a = back_b = 0.0
        if F[I_SLOPE] != 0.0 and S >= 2:
            # the step's start with the last step's slope sample as its left neighbour
            # (monitor._barriers, before)
            tb = -F[I_DT1] / h
            vl, v, vr = F[OS0 + c], BV[0, c], BV[1, c]
            if vl > v and v <= vr:  # (a tie: the last step's own, monitor)
                var = _spread(vl, v, vr, tb, 0.0, bt[1])
                low = best_v if best_v < rm else rm
                if v <= KAPPA * var or v < low + var:
                    if F[I_DT1] <= BACK_MAX * h:
                        nref += 1
                        tm, vm = _fminbound(fr, h, F, c, buf, tb, bt[1])
                        if vm < best_v:
                            best_t, best_v = tm, vm
                        if tm >= 0:
                            extra.append((tm, vm))
                        elif vl >= 0 and v >= 0:
                            extra.append((tb, vl))
                            extra.append((tm, vm))
                    else:
                        # the part before the start on the last step's own interpolant
                        nref += 2
                        tm, vm = _fminbound(fr, h, F, c, buf, 0.0, bt[1])
                        if vm < best_v:
                            best_t, best_v = tm, vm
                        extra.append((tm, vm))
                        OHP = OSKIP + NT + 5 * N
                        hp = F[OHP]
                        pa = 1.0 - F[OHP + 1]
                        scale = hp / h
                        _swap_back(L, F)
                        tp, vp = _fminbound(fr, hp, F, c, buf, pa, 1.0)
                        if vp < best_v:
                            best_t, best_v = (tp - 1.0) * scale, vp
                        if vp < 0 and vl >= 0 and v >= 0:
                            r1 = _brent(fr, hp, F, c, buf, pa, tp, vl, vp)
                            r2 = _brent(fr, hp, F, c, buf, tp, 1.0, vp, v)
                            back_a, back_b = (r1 - 1.0) * scale, (r2 - 1.0) * scale
                            has_back = True
                        _swap_back(L, F)
        minima[c, 0] = best_t
        minima[c, 1] = best_v
        if best_v >= 0 or F[OORIG + c] == 0.0:
            continue
        if has_back:
            stretches.append((back_a, back_b))
        # sorted(zip(ths, cv) + extra)
        LS = S + len(extra)
        st = np.empty(LS)
        sv = np.empty(LS)
        for k in range(S):
            st[k] = bt[k]
            sv[k] = BV[k, c]
        for k in range(len(extra)):
            st[S + k] = extra[k][0]
            sv[S + k] = extra[k][1]
        for i in range(1, LS):
            ti, vi = st[i], sv[i]
            j = i - 1
            while j >= 0 and _less(ti, vi, st[j], sv[j]):
                st[j + 1] = st[j]
                sv[j + 1] = sv[j]
                j -= 1
            st[j + 1] = ti
            sv[j + 1] = vi
        _negative(fr, st, sv, h, F, c, buf, cut, stretches)
    return nref


@njit(cache=True)
def _scan(fr, L, AT, AR, h, F, buf, minima, stretches):
    """``monitor.scan_step`` on the samples ``AT`` (S,), rows ``AR`` (S, W).

    Returns ``(event theta, nref)``: ``-1.0`` without an event (then the event row,
    ``F[OEV:OEV + W]``, is not set).
    """
    (
        N,
        M,
        NB,
        NT,
        NW,
        W,
        OX,
        OXD,
        OU,
        OTI,
        OR0,
        OS1,
        OS0,
        OMV,
        OMT,
        OORIG,
        OEV,
        OXN,
        OXDN,
        OQ,
        OMX,
        OSKIP,
    ) = _lay(L)
    S = AT.shape[0]
    nref = 0
    has_event = False
    event = 0.0
    last = S - 1
    # the terms, the lowest at the last sample first (monitor.scan_step's stable sort)
    order = np.empty(NT, np.int64)
    for j in range(NT):
        c = NB + j
        i = j
        while i > 0 and AR[last, order[i - 1]] > AR[last, c]:
            order[i] = order[i - 1]
            i -= 1
        order[i] = c
    for jj in range(NT):
        c = order[jj]
        if F[OSKIP + c - NB] != 0.0:  # the same function as an earlier term (dup)
            continue
        if AR[0, c] <= 0:
            for j in range(W):
                F[OEV + j] = AR[0, j]
            # (scan_step counts only these refinements here)
            return 0.0, _barriers(
                fr, L, AT[:1], AR[:1, :NB], h, F, buf, 0.0, minima, stretches, AR, S, 0.0
            )
        found = False
        ba = bb = bfa = bfb = 0.0
        vl = AR[0, c]
        v = AR[1, c] if S > 1 else 0.0
        for k in range(1, S):
            if has_event and AT[k - 1] >= event:
                break
            if v <= 0:
                ba, bb, bfa, bfb = AT[k - 1], AT[k], vl, v
                found = True
                break
            if k < last:
                vr = AR[k + 1, c]
                if (
                    vl >= v
                    and v <= vr
                    and v <= KAPPA * _spread(vl, v, vr, AT[k - 1], AT[k], AT[k + 1])
                ):
                    nref += 1
                    tm, vm = _fminbound(fr, h, F, c, buf, AT[k - 1], AT[k + 1])
                    if vm <= 0:
                        if tm > AT[k]:
                            ba, bfa = AT[k], v
                        else:
                            ba, bfa = AT[k - 1], vl
                        bb, bfb = tm, vm
                        found = True
                        break
                vl, v = v, vr
        if found:
            if has_event and bb > event:
                # an earlier term crosses inside this bracket: one evaluation, not a root
                # (monitor.scan_step)
                if ba >= event:
                    continue
                fe = _col(fr, event, h, F, c, buf)
                if fe > 0:
                    continue
                bb, bfb = event, fe
            r = _brent(fr, h, F, c, buf, ba, bb, bfa, bfb)
            if not has_event or r < event:
                event = r
                has_event = True
    if not has_event:
        nref += _barriers(fr, L, AT, AR[:, :NB], h, F, buf, 1.0, minima, stretches, AR, S, 0.0)
        return -1.0, nref
    _call_row(fr, event, h, F, buf)
    for j in range(W):
        F[OEV + j] = buf[j]
    keep = 0  # bisect_left(ths, event)
    while keep < S and AT[keep] < event:
        keep += 1
    # the first sample past the event: the event's right neighbour (monitor.scan_step)
    ja = keep if keep < S and AT[keep] > event else keep + 1
    # a slope sample at POST_START of the part that happened when the step's own is
    # farther than twice that from the start (monitor.scan_step)
    ins = 1 if event > 0 and (keep == 1 or AT[1] > 2 * POST_START * event) else 0
    if ins:  # (only where a barrier rises from the start to the next sample)
        ins = 0
        for c in range(NB):
            if (AR[1, c] if keep > 1 else F[OEV + c]) >= AR[0, c]:
                ins = 1
                break
    bt = np.empty(keep + 1 + ins)
    BV = np.empty((keep + 1 + ins, NB))
    for k in range(keep):
        bt[k + (ins if k > 0 else 0)] = AT[k]
        for c in range(NB):
            BV[k + (ins if k > 0 else 0), c] = AR[k, c]
    bt[keep + ins] = event
    for c in range(NB):
        BV[keep + ins, c] = F[OEV + c]
    if ins:
        _call_row(fr, POST_START * event, h, F, buf)
        bt[1] = POST_START * event
        for c in range(NB):
            BV[1, c] = buf[c]
    nref += _barriers(
        fr, L, bt, BV, h, F, buf, event, minima, stretches, AR, ja, AT[ja] if ja < S else 0.0
    )
    return event, nref


@njit(cache=True)
def _note(fd, L, t, h, F, minima, stretches):
    """``driver._note_step``: running minima, the first violation, the time outside."""
    (
        N,
        M,
        NB,
        NT,
        NW,
        W,
        OX,
        OXD,
        OU,
        OTI,
        OR0,
        OS1,
        OS0,
        OMV,
        OMT,
        OORIG,
        OEV,
        OXN,
        OXDN,
        OQ,
        OMX,
        OSKIP,
    ) = _lay(L)
    for c in range(NB):
        v = minima[c, 1]
        if v < F[OMV + c]:
            th = minima[c, 0]
            F[OMV + c] = v
            F[OMT + c] = t + th * h
            if th < 0 and F[I_SLOPE] != 0.0 and F[I_DT1] > BACK_MAX * h:
                # a minimum the scan found on the last step's interpolant (_barriers)
                hp = F[OSKIP + NT + 5 * N]
                _swap_back(L, F)
                _call_dense(fd, 1.0 + th * h / hp, hp, F, F, OMX + c * N)
                _swap_back(L, F)
            else:
                _call_dense(fd, th, h, F, F, OMX + c * N)
    LN = len(stretches)
    if LN == 0:
        return
    sa = np.empty(LN)
    sb = np.empty(LN)
    for k in range(LN):
        sa[k] = stretches[k][0]
        sb[k] = stretches[k][1]
    for i in range(1, LN):  # stretches.sort()
        ai, bi = sa[i], sb[i]
        j = i - 1
        while j >= 0 and _less(ai, bi, sa[j], sb[j]):
            sa[j + 1] = sa[j]
            sb[j + 1] = sb[j]
            j -= 1
        sa[j + 1] = ai
        sb[j + 1] = bi
    if F[I_TUNSAFE] != F[I_TUNSAFE]:
        F[I_TUNSAFE] = t + sa[0] * h
    total = 0.0
    a, b = sa[0], sb[0]
    for k in range(1, LN):
        if sa[k] > b:
            total += b - a
            a, b = sa[k], sb[k]
        elif sb[k] > b:
            b = sb[k]
    total += b - a
    F[I_TIMEUNSAFE] += total * h


@njit(cache=True)
def _end_hold(fr, fd, L, F, buf, minima):
    """``driver._end_hold``: a hold ends at a landing; a dip before it, on the last step."""
    (
        N,
        M,
        NB,
        NT,
        NW,
        W,
        OX,
        OXD,
        OU,
        OTI,
        OR0,
        OS1,
        OS0,
        OMV,
        OMT,
        OORIG,
        OEV,
        OXN,
        OXDN,
        OQ,
        OMX,
        OSKIP,
    ) = _lay(L)
    OHP = OSKIP + NT + 5 * N
    hp, pa, t0 = F[OHP], 1.0 - F[OHP + 1], F[OHP + 2]
    pb = 1.0 + F[OHP + 1]
    stretches = [(0.0, 0.0) for _ in range(0)]
    _swap_back(L, F)  # (the step's start and dense output: _note's states too)
    for c in range(NB):
        vl, v = F[OS0 + c], F[OS1 + c]
        minima[c, 0] = 1.0
        minima[c, 1] = v
        if vl > v:  # (a tie: the step's own, driver._end_hold)
            # the right neighbour past the landing, on the step's interpolant (driver)
            vr = _col(fr, pb, hp, F, c, buf)
            var = vl - v if vl > vr else vr - v
            if vr >= v and (v <= KAPPA * var or v < F[OMV + c] + var):
                F[I_REFS] += 1
                tm, vm = _fminbound(fr, hp, F, c, buf, pa, 1.0)
                minima[c, 0] = tm
                minima[c, 1] = vm
                if vm < 0 and vl >= 0 and v >= 0 and F[OORIG + c] != 0.0:
                    r1 = _brent(fr, hp, F, c, buf, pa, tm, vl, vm)
                    r2 = _brent(fr, hp, F, c, buf, tm, 1.0, vm, v)
                    stretches.append((r1, r2))
    _note(fd, L, t0, hp, F, minima, stretches)
    _swap_back(L, F)


@njit(cache=True)
def _norm(N, F, o):
    s = 0.0
    for i in range(N):
        s += F[o + i] * F[o + i]
    return math.sqrt(s)


@njit(cache=True)
def _put(N, TRAJ, j, t, F, o, force):
    TRAJ[j, 0] = t
    for i in range(N):
        TRAJ[j, 1 + i] = F[o + i]
    TRAJ[j, N + 1] = force


@njit(cache=True)
def _put_row(N, NW, TRAJ, j, t, WK, r):
    TRAJ[j, 0] = t
    for i in range(N):
        TRAJ[j, 1 + i] = WK[r, NW + i]
    TRAJ[j, N + 1] = 0.0


@njit(cache=True)
def _on_schedule(L, F, EV, t, buf):
    """A step landed on the periodic schedule at ``t``: the event (``_event``, the state
    at ``F[OX]``), then the schedule's next time as ``_PeriodicMonitor.reset`` counts it
    when the event is on schedule (``t == next``; anything else goes to Python)."""
    per, anchor, count = F[I_PER], F[I_ANCHOR], F[I_COUNT]
    if t != F[I_NEXT] or F[I_NEXT] > F[I_TFINAL]:
        return EVENT
    got = _event(L, F, EV, t, buf, False)
    if got != CONTINUE:
        return got
    tol = SCHEDULE_TOL * (abs(t) if abs(t) > 1.0 else 1.0)
    if tol > 0.5 * per:  # triggers.schedule_tol: at most half a period
        tol = 0.5 * per
    count += 1.0
    while anchor + (count + 1.0) * per <= t + tol:
        count += 1.0
    F[I_COUNT] = count
    F[I_NEXT] = anchor + (count + 1.0) * per
    return CONTINUE


@njit(cache=True)
def _event(L, F, EV, fire_t, buf, from_row):
    """An event at ``fire_t`` handled here, as the driver would with a nominal controller.

    The driver's checks first: the end of the horizon, the event budget (or a full
    buffer ``EV``) and a zero-length interval go to Python (``EVENT``). Else: the input
    at the event state from the compiled controller (not finite: ``EVENT``, Python's
    controller reports it), the event recorded in ``EV`` (``t``, ``x``, ``u``), the
    trigger reset there (``_begin``). Returns ``CONTINUE``, ``NONFINITE`` (a watched
    function is not finite there: the Python path reruns the run) or ``BOUNDARY``.
    """
    (
        N,
        M,
        NB,
        NT,
        NW,
        W,
        OX,
        OXD,
        OU,
        OTI,
        OR0,
        OS1,
        OS0,
        OMV,
        OMT,
        OORIG,
        OEV,
        OXN,
        OXDN,
        OQ,
        OMX,
        OSKIP,
    ) = _lay(L)
    nev = int(F[I_NEV])
    if fire_t >= F[I_TFINAL] * (1.0 - 4e-16) or fire_t == F[I_LASTEV]:
        return EVENT
    if nev >= EV.shape[0] or F[I_EVLEFT] < 1.0:
        return EVENT
    if from_row:  # (a crossing: the state at the event row; on a schedule it is F[OX])
        for i in range(N):
            F[OX + i] = F[OEV + NW + i]
    if _call_ctrl(L[A_CTRL], F) != 1.0:
        return EVENT
    EV[nev, 0] = fire_t
    for i in range(N):
        EV[nev, 1 + i] = F[OX + i]
    for j in range(M):
        EV[nev, 1 + N + j] = F[OU + j]
    F[I_NEV] = nev + 1
    F[I_EVLEFT] -= 1.0
    F[I_LASTEV] = fire_t
    _begin(L[A_RHS], L[A_AT], L, F, buf)
    low = False
    for c in range(W):
        v = F[OR0 + c]
        if not (v - v == 0.0):
            F[I_BADC] = c
            F[I_BADV] = v
            F[I_BADT] = fire_t
            return NONFINITE
        if NB <= c < NW and v <= 0:
            low = True
    return BOUNDARY if low else CONTINUE


@njit(cache=True)
def _advance(fs, fr, fd, L, F, TRAJ, WK, TH, EV):
    """Steps from ``F[I_T]`` until an event, ``F[I_TSTOP]`` or a budget; returns a code.

    ``WK`` (MAX_SAMPLES + 8, W) and ``TH`` (MAX_SAMPLES + 8,) are work space; ``EV``
    (cap, 1 + N + M) takes the events handled here (``_event``, when ``F[I_CTRL]``).
    """
    (
        N,
        M,
        NB,
        NT,
        NW,
        W,
        OX,
        OXD,
        OU,
        OTI,
        OR0,
        OS1,
        OS0,
        OMV,
        OMT,
        OORIG,
        OEV,
        OXN,
        OXDN,
        OQ,
        OMX,
        OSKIP,
    ) = _lay(L)
    t = F[I_T]
    hstep = F[I_H]
    t_stop = F[I_TSTOP]
    max_step, ell, bound = F[I_MAXSTEP], F[I_ELL], F[I_BOUND]
    max_steps = F[I_MAXSTEPS]
    steps = F[I_STEPS]
    ntraj = int(F[I_NTRAJ])
    cap = TRAJ.shape[0]
    buf = np.empty(W)
    minima = np.empty((NB, 2))
    code = CONTINUE
    while True:
        if ntraj + MAX_SAMPLES + 8 > cap:
            code = FULL
            break
        if max_step < hstep:
            hstep = max_step
        if t_stop - t < hstep:
            hstep = t_stop - t
        v0 = _norm(N, F, OXD)
        if v0 * hstep > MAX_SAMPLES * ell and v0 < math.inf:  # (driver._loop)
            vx = ARC_REL * _norm(N, F, OX)
            hstep = MAX_SAMPLES * (vx if vx > ell else ell) / v0
        err = 0.0
        stop = False
        while True:
            steps += 1
            if steps > max_steps:
                code = MAXSTEPS
                stop = True
                break
            err = _call_step(fs, hstep, F)
            if err <= 1.0:
                break
            F[I_NREJ] += 1
            if err != math.inf:
                y = 0.9 * err**-0.2
                hstep *= y if y > 0.2 else 0.2
            else:
                hstep *= 0.2
            if hstep < 1e-15 * (abs(t) if abs(t) > 1.0 else 1.0):
                code = UNDERFLOW
                stop = True
                break
        if stop:
            break
        F[I_NSTEPS] += 1
        t_new = t + hstep
        landed = t_new >= t_stop * (1 - 1e-15) and hstep == t_stop - t
        if landed:
            t_new = t_stop
        if err > 0:
            y = 0.9 * err**-0.2
            z = y if y > 0.2 else 0.2
            hnext = hstep * (z if z < 10.0 else 10.0)
        else:
            hnext = hstep * 10.0
        # ---- samples
        v0 = _norm(N, F, OXD)
        v1 = _norm(N, F, OXDN)
        arc = hstep * (v1 if v1 > v0 else v0)
        if arc == arc:
            q = arc / ell
            K = math.ceil(q) if q < MAX_SAMPLES else MAX_SAMPLES
            if K < 1:
                K = 1
        else:
            K = 2
        first = F[I_SLOPE] == 0.0
        delta = 0.25 / K if 0.25 / K < DELTA else DELTA
        # thetas (driver._thetas): [delta,] 1/K .. (K-1)/K, 1 - delta, 1; at 2.. of WK
        ns = K + 1 + (1 if first else 0)
        j = 2
        if first:
            TH[j] = delta
            j += 1
        for k in range(1, K):
            TH[j] = k / K
            j += 1
        TH[j] = 1.0 - delta
        TH[j + 1] = 1.0
        if K == 1 or NT == 0:
            for k in range(2, 2 + ns):
                _call_row(fr, TH[k], hstep, F, WK[k])
            end = 2 + ns
        else:
            # in chunks (the driver's): up to 1/K, then 8, 16, ... samples
            end = 2
            size = 2 if first else 1
            while end < 2 + ns:
                stop_at = end + size
                if stop_at > 2 + ns:
                    stop_at = 2 + ns
                low = False
                for k in range(end, stop_at):
                    _call_row(fr, TH[k], hstep, F, WK[k])
                    for c in range(NB, NW):
                        if WK[k, c] <= 0:
                            low = True
                end = stop_at
                if low:
                    if end < 2 + ns:  # one sample past the chunk (driver._loop)
                        _call_row(fr, TH[end], hstep, F, WK[end])
                        end += 1
                    break
                size = 8 if size < 8 else size * 2
        base = 1
        if not first:
            dt0 = delta * hstep
            dt1 = F[I_DT1]
            for c in range(NW):
                sc = (F[OS1 + c] - F[OS0 + c]) / dt1
                if sc < 0 and F[OR0 + c] + sc * dt0 < WK[2, c]:
                    TH[1] = delta
                    _call_row(fr, delta, hstep, F, WK[1])
                    base = 0
                    break
        TH[base] = 0.0
        for c in range(W):
            WK[base, c] = F[OR0 + c]
        F[I_SAMPLES] += end - base - 1
        for k in range(base + 1, end):
            for c in range(W):
                v = WK[k, c]
                if not (v - v == 0.0):
                    F[I_BADC] = c
                    F[I_BADV] = v
                    F[I_BADT] = t + TH[k] * hstep
                    code = NONFINITE
                    stop = True
                    break
            if stop:
                break
        if stop:
            break
        # ---- scan
        stretches = [(0.0, 0.0) for _ in range(0)]
        theta, nref = _scan(fr, L, TH[base:end], WK[base:end], hstep, F, buf, minima, stretches)
        F[I_REFS] += nref
        _note(fd, L, t, hstep, F, minima, stretches)
        if theta >= 0.0:
            fire_t = t + theta * hstep
            for k in range(base + 1, end):
                th = TH[k]
                if th < theta and th != delta and th != 1.0 - delta:
                    _put_row(N, NW, TRAJ, ntraj, t + th * hstep, WK, k)
                    ntraj += 1
            _put(N, TRAJ, ntraj, fire_t, F, OEV + NW, 1.0)
            ntraj += 1
            F[I_FIRE] = fire_t
            hstep = hnext
            code = EVENT
            if F[I_CTRL] != 0.0:
                got = _event(L, F, EV, fire_t, buf, True)
                if got == CONTINUE:
                    t = fire_t
                    continue
                if got != EVENT:
                    t = fire_t
                    code = got
            break
        for k in range(base + 1, end):
            th = TH[k]
            if th != delta and th < 1.0 - delta:
                _put_row(N, NW, TRAJ, ntraj, t + th * hstep, WK, k)
                ntraj += 1
        _put(N, TRAJ, ntraj, t_new, F, OXN, 1.0 if landed else 0.0)
        ntraj += 1
        for c in range(W):
            F[OS1 + c] = WK[end - 1, c]
            F[OS0 + c] = WK[end - 2, c]
            F[OR0 + c] = WK[end - 1, c]
        F[I_DT1] = delta * hstep
        F[I_SLOPE] = 1.0
        # the step (its start, dense output, duration, delta), for a short next one's
        # start test (_barriers)
        OXP = OSKIP + NT
        for i in range(N):
            F[OXP + i] = F[OX + i]
        for i in range(4 * N):
            F[OXP + N + i] = F[OQ + i]
        F[OXP + 5 * N] = hstep
        F[OXP + 5 * N + 1] = delta
        F[OXP + 5 * N + 2] = t
        for i in range(N):
            F[OX + i] = F[OXN + i]
            F[OXD + i] = F[OXDN + i]
        t = t_new
        hstep = hnext
        bad = False
        for i in range(N):
            if not (abs(F[OX + i]) <= bound):
                bad = True
        if bad:
            code = DIVERGED
            break
        if landed:
            code = LANDED
            if F[I_SCHED] != 0.0:
                if t == F[I_NEXT] and F[I_NEXT] <= F[I_TFINAL]:
                    # the schedule fires here: the hold ends (driver._end_hold); flagged for
                    # Python when the event is left to it
                    _end_hold(fr, fd, L, F, buf, minima)
                    F[OSKIP + NT + 5 * N + 3] = 1.0
                got = _on_schedule(L, F, EV, t, buf)
                if got != EVENT:
                    F[OSKIP + NT + 5 * N + 3] = 0.0
                if got == CONTINUE:
                    t_stop = F[I_NEXT] if F[I_NEXT] < F[I_TFINAL] else F[I_TFINAL]
                    F[I_TSTOP] = t_stop
                    continue
                if got != EVENT:
                    code = got
            break
        if t >= t_stop:
            code = CONTINUE
            break
    F[I_T] = t
    F[I_H] = hstep
    F[I_STEPS] = steps
    F[I_NTRAJ] = ntraj
    return code


@njit(cache=True)
def _begin(frhs, fat, L, F, out):
    """At an event: ``x_i, u_i`` into the trigger's slots, ``xdot`` and the watch row there."""
    (
        N,
        M,
        NB,
        NT,
        NW,
        W,
        OX,
        OXD,
        OU,
        OTI,
        OR0,
        OS1,
        OS0,
        OMV,
        OMT,
        OORIG,
        OEV,
        OXN,
        OXDN,
        OQ,
        OMX,
        OSKIP,
    ) = _lay(L)
    for i in range(N):
        F[OTI + i] = F[OX + i]
    for j in range(M):
        F[OTI + N + j] = F[OU + j]
    _call_rhs(frhs, F)
    _call_at(fat, F, out)
    for c in range(W):
        F[OR0 + c] = out[c]
    F[I_SLOPE] = 0.0


# --------------------------------------------------------------------------- entries from Python
#: where the closed loop's function addresses sit in the layout vector (after the 22 sizes
#: and offsets): step, row, dense, rhs, row_at, the controller (0: none)
A_STEP, A_ROW, A_DENSE, A_RHS, A_AT, A_CTRL = range(22, 28)


@njit(cache=True)
def advance(L, F, TRAJ, WK, TH, EV):
    """``_advance`` with the closed loop's functions taken from ``L``."""
    return _advance(L[22], L[23], L[24], L, F, TRAJ, WK, TH, EV)


@njit(cache=True)
def end_hold(L, F):
    """``_end_hold`` (a hold ends at a landing Python handles), unless the segment did."""
    flag = L[21] + L[3] + 5 * L[0] + 3  # (OSKIP + NT + 5 N + 3)
    if F[flag] != 0.0:
        F[flag] = 0.0
        return
    buf = np.empty(L[5])
    minima = np.empty((L[2], 2))
    _end_hold(L[23], L[24], L, F, buf, minima)


@njit(cache=True)
def begin(L, F, out):
    """``_begin`` with the closed loop's functions taken from ``L``."""
    _begin(L[25], L[26], L, F, out)

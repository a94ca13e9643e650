"""Watching functions on a step's dense output: the earliest crossing, and each minimum.

The integrator's step points are not the trajectory: with a held input the flow is
smooth and adaptive steps grow to seconds. So every *watched function* (each barrier
``h_j`` on its own, and each trigger term on its own: one per barrier, members of an
``any_of`` side by side, never only their minimum, whose several basins defeat a
one-dimensional search) is examined along the step's interpolant ``x(theta)``,
``theta in [0, 1]``, as follows.

1. **Samples whose density follows the state's motion.** A step of duration ``h``
   whose state moves at speed up to ``v`` (the larger of ``|x'|`` at its two ends)
   covers an arc of about ``s = h v``; it is sampled at ``K = ceil(s / ell)`` equal
   parts, so consecutive samples are at most about ``ell`` apart *in state space*,
   however large the integrator's step is (a step shorter than ``ell`` is sampled at
   its ends only; a step is at most ``MAX_SAMPLES max(ell, ARC_REL |x|) / |x'|`` long,
   so that the parts stay about ``ell`` on a long hold of a fast flow). ``ell`` is the
   monitor's resolution (``monitor_resolution`` times the initial state's scale). The
   resolution is relative, ``ARC_REL |x| = 1e-5 |x|``, where the state grows past
   ``ell / ARC_REL`` (a finite-time blow-up, a clock state run far): such a run is then
   followed in a few hundred steps, and a dip narrower than about ``1e-5 |x|`` there
   can be missed. One more sample at
   ``theta = 1 - delta`` gives the slope at the step's end, which the next step
   carries to its start; a real sample at ``theta = delta`` is taken after an event
   (where slopes jump) and wherever the carried slope says the function falls into
   the step and the first sample is higher (a minimum near the start). Without
   trigger terms, or with one part, all samples of a step are evaluated in one call;
   otherwise in chunks from the start (up to ``1/K``, then 8, 16, ... samples), up to
   the first chunk where a term is ``<= 0``: the earliest crossing is at or before
   that sample, and nothing after the event is used (an event soon after the last
   one, in a step the flow made long, is found in the first chunk).
2. **The earliest crossing.** The sample sequences of the trigger terms are scanned
   in time order. A term that is ``<= 0`` at a sample brackets a crossing with the
   sample before it. A *discrete local minimum* (a sample no higher than its two
   neighbours) whose value is within ``KAPPA`` times its local variation of 0 is a
   place where the function could dip below 0 and back between samples (its local
   variation is the larger difference to a neighbour, times ``rho / 4`` where one
   spacing is ``rho > 4`` times the other, :func:`spread`: a dip in a long interval next
   to a short one is deeper than the difference shows): it is
   refined by bounded scalar minimisation (Brent's method on the two intervals
   around it) and, when the minimum found is ``<= 0``, brackets a crossing too.
   Each bracket is solved by Brent's root finder; the earliest root of all terms is
   the event. The terms are taken lowest at the last sample first (the likeliest to
   cross first); a later term whose bracket ends past the crossing found so far is
   evaluated there once: only where it is ``<= 0`` already does it cross earlier (its
   root is then found on the bracket cut at that crossing), so terms that cross
   together cost one root, not one each. Terms are scanned only up to the earliest
   bracket found so far, and a term that is the same function as an earlier one (the
   strong trigger's terms with ``beta = alpha`` are all ``sigma d - iota(|e|)``) is
   not scanned again.
3. **Each barrier's minimum.** Up to the event (or the step's end), every discrete
   local minimum of a barrier that could be a new running minimum, or could dip
   below 0, is refined the same way, so the reported ``h_min`` is the minimum of the
   continuous trajectory (to the minimiser's tolerance, ``1e-10`` in ``theta``), not
   of sample points. In a step cut by an event, the event's row ends the samples, and
   the first sample past the event (on the step's interpolant) is its neighbour in the
   local-minimum test: a minimum between the last sample and the event is then refined
   on that interval (without it, a dip there was lost: a disk smaller than the sample
   spacing, crossed just before an event, was reported safe). When the step's own slope
   sample after its start is farther than ``2 POST_START`` of the part that happened (a
   hold shorter than the integrator's step, which grows tenfold under a held flow), one
   is taken at ``POST_START`` of that part, so that a dip just after an event is a
   discrete local minimum too. A step that starts where the last one ended (no event)
   tests its start with the last step's slope sample as the left neighbour (a step
   boundary is not a sample boundary), refined on this step's interpolant, or, where
   that sample is more than ``BACK_MAX`` of this step back (a short step landing on a
   scheduled time or the horizon after a long one), on the last step's own
   interpolant before the start. A hold that ends at a landing (``t_final``, or a
   scheduled event that fires) tests its last sample with the sample at ``1 + delta`` on
   the last step's interpolant as the right neighbour (the driver's ``_end_hold``: no
   step follows on that interpolant). Sign changes (and refined dips below 0) are
   root-found: they give the first time ``h < 0`` and the time spent outside the
   safe set.

What can still be missed: a function that dips below 0 and back within about
``ell`` of state-space motion *without* leaving a discrete local minimum among the
samples (a double dip narrower than the sample spacing). A smaller
``monitor_resolution`` shrinks that scale; so does knowing a bound on the
function's rate (:meth:`safefilter.triggers.Monitor.rate_bounds`), which the
simulator reports as a certificate: a term with value ``v`` and rate ``<= R``
cannot reach 0 sooner than ``v / R`` (the MIET argument of the paper), and the
audit of the constants checks that ``R`` held along the run.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

__all__ = ["KAPPA", "POST_START", "scan_step", "StepScan", "brent", "fminbound", "spread"]

#: a discrete local minimum within KAPPA times its variation of 0 is refined
KAPPA = 2.0
#: theta of the slope sample after a step's start, relative to the event, in a step cut by
#: an event whose own slope sample is farther than twice that from the start
POST_START = 1e-3
#: tolerance in theta of the refining minimisation
MIN_XTOL = 1e-10
#: Brent root finder tolerances (as scipy's brentq), in theta (the fraction of the step):
#: an event time to ``1e-14 h``, far below the integrator's error (``rtol`` 1e-10) and
#: within a few ulps of ``t`` for the steps of a run. (1e-15, the floor of theta's own
#: precision near 1, cost 1.5 more evaluations a root on the paper's naive run: 5.0 ->
#: 3.5, the same events, solves and verdicts on every shipped config, event times within
#: 1.5e-13 relative.) The compiled segment and the generated root finders use the same.
XTOL, RTOL, MAXITER = 1e-14, 8.9e-16, 200


def brent(f: Callable[[float], float], xa: float, xb: float, fa: float, fb: float) -> float:
    """scipy's ``brentq`` (``Zeros/brentq.c``) in Python, with the end values given.

    Same iterates as ``brentq(f, xa, xb, xtol=XTOL, rtol=RTOL, maxiter=MAXITER)`` for
    the same function values, without re-evaluating the ends and without the per-call
    overhead of scipy's wrapper.
    """
    xpre, xcur, fpre, fcur = xa, xb, fa, fb
    _abs = abs
    if fpre == 0:
        return xpre
    if fcur == 0:
        return xcur
    xblk = fblk = spre = scur = 0.0
    for _ in range(MAXITER):
        if fpre != 0 and fcur != 0 and ((fpre < 0) != (fcur < 0)):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if _abs(fblk) < _abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (XTOL + RTOL * _abs(xcur)) / 2
        sbis = (xblk - xcur) / 2
        if fcur == 0 or _abs(sbis) < delta:
            return xcur
        if _abs(spre) > delta and _abs(fcur) < _abs(fpre):
            if xpre == xblk:
                stry = -fcur * (xcur - xpre) / (fcur - fpre)  # interpolate
            else:
                dpre = (fpre - fcur) / (xpre - xcur)  # extrapolate
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2 * _abs(stry) < min(_abs(spre), 3 * _abs(sbis) - delta):
                spre, scur = scur, stry  # good short step
            else:
                spre = scur = sbis  # bisect
        else:
            spre = scur = sbis
        xpre, fpre = xcur, fcur
        if _abs(scur) > delta:
            xcur += scur
        else:
            xcur += delta if sbis > 0 else -delta
        fcur = f(xcur)
    return xcur


_GOLD = 0.5 * (3.0 - math.sqrt(5.0))


def spread(vl: float, v: float, vr: float, ta: float, tb: float, tc: float) -> float:
    """How far a smooth function can dip below a discrete local minimum ``v`` at ``tb``.

    The larger difference to a neighbour (``vl`` at ``ta``, ``vr`` at ``tc``), times
    ``rho / 4`` where one spacing is ``rho > 4`` times the other: the depth below ``v``
    of the parabola through the three samples is at most the difference for equal
    spacings (a quarter of it times ``rho`` in general), and a dip in the long interval
    next to a short one (the slope sample after an event, an event just after a sample)
    can be far deeper than the difference.
    """
    var = vl - v if vl > vr else vr - v
    da, db = tb - ta, tc - tb
    if da > 4.0 * db:
        return var * (da / (4.0 * db)) if db > 0 else math.inf
    if db > 4.0 * da:
        return var * (db / (4.0 * da)) if da > 0 else math.inf
    return var


def fminbound(
    f: Callable[[float], float], a: float, b: float, xatol: float = MIN_XTOL, maxiter: int = 200
) -> tuple[float, float]:
    """Minimise ``f`` on ``[a, b]`` (Brent's bounded method, as ``scipy.optimize.fminbound``).

    Returns ``(x, f(x))`` of the best point found, the ends included.
    """
    fa, fb = f(a), f(b)
    x = w = v = a + _GOLD * (b - a)
    fx = fw = fv = f(x)
    d = e = 0.0
    lo, hi = a, b
    for _ in range(maxiter):
        xm = 0.5 * (lo + hi)
        tol1 = 1.5e-8 * abs(x) + xatol / 3.0
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (hi - lo):
            break
        golden = True
        if abs(e) > tol1:
            # parabolic step
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            r, e = e, d
            if abs(p) < abs(0.5 * q * r) and q * (lo - x) < p < q * (hi - x):
                d = p / q
                u = x + d
                if (u - lo) < tol2 or (hi - u) < tol2:
                    d = tol1 if xm >= x else -tol1
                golden = False
        if golden:
            e = (hi - x) if x < xm else (lo - x)
            d = _GOLD * e
        u = x + (d if abs(d) >= tol1 else (tol1 if d > 0 else -tol1))
        fu = f(u)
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
    best = min(((fx, x), (fa, a), (fb, b)))
    return best[1], best[0]


@dataclass(slots=True)
class StepScan:
    """What :func:`scan_step` found in one step.

    Attributes
    ----------
    event : float or None
        ``theta`` of the earliest crossing of a trigger term (``None``: no event).
    event_term : int
        Column of the term that crossed first (``-1`` without an event).
    cut : float
        End of the part of the step that happened: ``event`` or 1.
    minima : list of (theta, value)
        Per barrier, its minimum over ``[0, cut]``.
    negative : list of list of (theta_a, theta_b)
        Per barrier, the stretches of ``[0, cut]`` where it is ``< 0``.
    refinements : int
        Minimisations run (for the monitoring statistics).
    event_row : row or None
        The watched functions (and the state) at the event.
    notable : bool
        Some barrier reached a new running minimum or was negative in this step.
    """

    event: float | None
    event_term: int
    cut: float
    minima: list[tuple[float, float]] = field(default_factory=list)
    negative: list[list[tuple[float, float]]] = field(default_factory=list)
    refinements: int = 0
    event_row: Sequence[float] | None = None
    notable: bool = False


def scan_step(
    ths: Sequence[float],
    rows: Sequence[Sequence[float]],
    nb: int,
    nt: int,
    col: Callable[[int, dict], Callable[[float], float]],
    run_min: Sequence[float],
    root: Callable[..., float] | None = None,
    dup: Sequence[bool] | None = None,
    row_at: Callable[[float], Sequence[float]] | None = None,
    before: tuple[Sequence[float], float] | None = None,
) -> StepScan:
    """Find the earliest trigger crossing and each barrier's minimum in one step.

    Parameters
    ----------
    ths : sequence of float, length S
        Sample points in ``[0, 1]``, increasing, ``ths[0] = 0``; ``ths[-1] = 1`` unless
        a trigger term is ``<= 0`` at the last sample (the step's rest is not needed).
    rows : sequence of rows, length S
        The watched functions at the samples: ``nb`` barriers, then ``nt`` trigger terms
        (then, ignored here, the state).
    nb, nt : int
        Numbers of barriers and trigger terms.
    col : callable
        ``col(c, memo)`` is ``theta -> row[c]`` on the step's dense output (refinement and
        root finding); without ``row_at``, every row it computes is stored in
        ``memo[theta]``.
    run_min : sequence of float, length nb
        Each barrier's running minimum before this step.
    root : callable, optional
        ``root(c, memo, a, b, fa, fb)``: the same as ``brent(col(c, memo), a, b, fa, fb)``
        (the fast kernel's generated root finder, with the function inlined); by default
        exactly that.
    dup : sequence of bool, length nt, optional
        ``dup[j]``: trigger term ``j`` is the same function as an earlier term
        (:meth:`~safefilter.triggers.Monitor.term_keys`), so its crossing is that term's
        and it is not scanned again.
    row_at : callable, optional
        ``theta -> row`` on the step's dense output (the event's row, when ``root`` did
        not keep it in ``memo``; the slope sample before an event); by default through
        ``col`` and ``memo``.
    before : (row, theta) or (row, theta, pcol, theta_p, scale), optional
        For a step that starts where the last one ended (not at an event): that step's
        slope sample before its end, and its ``theta < 0`` on this step. The step's start
        is then tested as a discrete local minimum with it as the left neighbour. With
        the three more entries (the sample is far back, see ``_barriers``): ``pcol(c)``,
        ``theta_p -> row[c]`` on the *last* step's dense output, the sample's
        ``theta_p`` there, and the last step's duration over this one's.

    Returns
    -------
    StepScan
    """
    S = len(ths)
    nref = 0
    event: float | None = None
    event_term = -1
    memo: dict[float, Sequence[float]] = {}
    if row_at is None:

        def row_at(th: float) -> Sequence[float]:
            col(0, memo)(th)
            return memo[th]

    cols = list(zip(*rows))
    last = S - 1
    # ---- trigger terms: the earliest crossing. The lowest at the last sample first: it
    # is the likeliest to cross first, and a term whose bracket ends past the crossing
    # found so far costs one evaluation there, not a root (below)
    terms: Sequence[int] = range(nb, nb + nt)
    if nt > 1:
        terms = sorted(terms, key=rows[-1].__getitem__)
    for c in terms:
        if dup is not None and dup[c - nb]:
            continue
        cv = cols[c]
        if cv[0] <= 0:
            minima, negative, n2 = _barriers(ths[:1], cols, nb, col, memo, run_min, 0.0)
            return StepScan(0.0, c, 0.0, minima, negative, n2, rows[0], True)
        bracket = None
        vl, v = cv[0], (cv[1] if S > 1 else 0.0)
        for k in range(1, S):
            if event is not None and ths[k - 1] >= event:
                break
            if v <= 0:
                bracket = (ths[k - 1], ths[k], vl, v)
                break
            if k < last:
                vr = cv[k + 1]
                if vl >= v <= vr and v <= KAPPA * spread(vl, v, vr, ths[k - 1], ths[k], ths[k + 1]):
                    # a discrete local minimum that could hide a dip below 0
                    nref += 1
                    tm, vm = fminbound(col(c, memo), ths[k - 1], ths[k + 1])
                    if vm <= 0:
                        a, fa = (ths[k], v) if tm > ths[k] else (ths[k - 1], vl)
                        bracket = (a, tm, fa, vm)
                        break
                vl, v = v, vr
        if bracket is not None:
            a, b, fa, fb = bracket
            if event is not None and b > event:
                # an earlier term crosses inside this bracket: this one comes first only
                # if it is <= 0 there already (one evaluation instead of a root)
                if a >= event:
                    continue
                fe = col(c, memo)(event)
                if fe > 0:
                    continue
                b, fb = event, fe
            if root is None:
                r = brent(col(c, memo), a, b, fa, fb)
            else:
                r = root(c, memo, a, b, fa, fb)
            if event is None or r < event:
                event, event_term = r, c
    if event is None:
        minima, negative, n2 = _barriers(ths, cols, nb, col, memo, run_min, 1.0, before=before)
        out = StepScan(None, -1, 1.0, minima, negative, nref + n2)
    else:
        at = memo.get(event)
        if at is None:
            at = row_at(event)
        # the samples before the event (ths is increasing), then the event; the first
        # sample after it (on the step's interpolant, which the run did not follow) is
        # the event's neighbour in the local-minimum test, so that a minimum between the
        # last sample and the event is refined (on that interval)
        keep = bisect_left(ths, event)
        j = keep if keep < S and ths[keep] > event else keep + 1
        tj = ths[j] if j < S else None
        bcols = cols
        if (
            event > 0
            and (keep == 1 or ths[1] > 2 * POST_START * event)
            and any((cv[1] if keep > 1 else at[c]) >= cv[0] for c, cv in enumerate(cols[:nb]))
        ):
            # the step's slope sample is not near the start of the part that happened (a
            # hold shorter than the step) and a barrier rises from the start to the next
            # sample: one at POST_START of that part, so that a dip just after the start
            # is a discrete local minimum (a barrier that falls there has one already)
            ts = POST_START * event
            rs = row_at(ts)
            sub_t = [0.0, ts, *ths[1:keep], event]
            bcols = [(cv[0], rs[c], *cv[1:]) for c, cv in enumerate(cols[:nb])]
            j += 1
            S += 1
        else:
            sub_t = [*ths[:keep], event]
        minima, negative, n2 = _barriers(
            sub_t, bcols, nb, col, memo, run_min, event, at, j if j < S else None, before, tj
        )
        out = StepScan(event, event_term, event, minima, negative, nref + n2, at)
    notable = False
    for c in range(nb):
        if negative[c] or minima[c][1] < run_min[c]:
            notable = True
            break
    out.notable = notable
    return out


def _barriers(
    ths: Sequence[float],
    cols: Sequence[Sequence[float]],
    nb: int,
    col: Callable[[int, dict], Callable[[float], float]],
    memo: dict,
    run_min: Sequence[float],
    cut: float,
    last: Sequence[float] | None = None,
    after: int | None = None,
    before: tuple | None = None,
    after_t: float | None = None,
) -> tuple[list[tuple[float, float]], list[list[tuple[float, float]]], int]:
    """Per barrier: the minimum over the samples (refined) and the negative stretches.

    ``cols[c]`` holds barrier ``c`` at the samples ``ths`` (entries beyond ``len(ths)``
    are ignored); with ``last`` (a row), the last sample's values are ``last[c]``
    instead (the event's row, ``cols`` holding the samples before it). With ``after``,
    ``cols[c][after]`` is the last sample's neighbour on the right (a sample past the
    event, at ``after_t``): where the last sample is a discrete local minimum with it, the
    minimum is refined between the sample before and the last (the part of the step that
    happened). Each test weighs the neighbours' difference by their spacings (:func:`spread`).
    With ``before = (row, theta_b)`` (``theta_b < 0``: the last step's slope sample before
    its end, which was this step's start), the first sample is tested as a discrete
    local minimum with ``row[c]`` as its left neighbour, and refined on
    ``[theta_b, ths[1]]`` (this step's interpolant, extended back over the short part
    before its start): a step boundary is not a sample boundary. With ``before = (row,
    theta_b, pcol, theta_p, scale)`` (the sample is more than ``BACK_MAX`` of this step
    back, e.g. a short step landing after a long one: this step's interpolant is not
    extrapolated that far), the part before the start is refined on the last step's own
    dense output (``pcol(c)`` on ``[theta_p, 1]``, ``scale`` its duration over this
    step's) and ``[0, ths[1]]`` on this step's. A dip below 0 found before the start
    counts towards the negative stretches only when neither end of that part was below
    0 (the last step's samples there: otherwise it counted them).
    """
    S = len(ths)
    minima: list[tuple[float, float]] = []
    negative: list[list[tuple[float, float]]] = []
    nref = 0
    for c in range(nb):
        cv = cols[c]
        vr_end = None if after is None else cv[after]
        if last is not None:
            cv = (*cv[: S - 1], last[c])
        elif len(cv) != S:
            cv = cv[:S]
        best_v = min(cv)
        best_t = ths[cv.index(best_v)]
        extra = None
        rm = run_min[c]
        if vr_end is not None and S >= 2:
            vl, v, vr = cv[S - 2], cv[S - 1], vr_end
            if vl >= v <= vr:
                var = spread(vl, v, vr, ths[S - 2], ths[S - 1], after_t)
                if v <= KAPPA * var or v < min(rm, best_v) + var:
                    nref += 1
                    tm, vm = fminbound(col(c, memo), ths[S - 2], ths[S - 1])
                    extra = [(tm, vm)]
                    if vm < best_v:
                        best_t, best_v = tm, vm
        if S > 2:
            k = 0
            for vl, v, vr in zip(cv, cv[1:], cv[2:]):
                k += 1
                if vl >= v <= vr:
                    var = spread(vl, v, vr, ths[k - 1], ths[k], ths[k + 1])
                    # refine where it could reach 0 between the samples, or be a new minimum
                    if v <= KAPPA * var or v < min(rm, best_v) + var:
                        nref += 1
                        tm, vm = fminbound(col(c, memo), ths[k - 1], ths[k + 1])
                        if extra is None:
                            extra = []
                        extra.append((tm, vm))
                        if vm < best_v:
                            best_t, best_v = tm, vm
        pre = None
        back = None
        if before is not None and S >= 2:
            vl, v, vr = before[0][c], cv[0], cv[1]
            if vl > v <= vr:  # (a tie: the last step's own local minimum, refined there)
                var = spread(vl, v, vr, before[1], 0.0, ths[1])
                if v <= KAPPA * var or v < min(rm, best_v) + var:
                    if len(before) == 2:
                        nref += 1
                        tm, vm = fminbound(col(c, memo), before[1], ths[1])
                        if vm < best_v:
                            best_t, best_v = tm, vm
                        if tm >= 0:
                            pre = [(tm, vm)]
                        elif vl >= 0 and v >= 0:
                            pre = [(before[1], vl), (tm, vm)]
                    else:
                        # the last sample is far back on this step's interpolant: the part
                        # before the start on the last step's own, the rest on this one's
                        nref += 2
                        tm, vm = fminbound(col(c, memo), 0.0, ths[1])
                        if vm < best_v:
                            best_t, best_v = tm, vm
                        pre = [(tm, vm)]
                        fp, pa, scale = before[2](c), before[3], before[4]
                        tp, vp = fminbound(fp, pa, 1.0)
                        if vp < best_v:
                            best_t, best_v = (tp - 1.0) * scale, vp
                        if vp < 0 and vl >= 0 and v >= 0:
                            r1 = brent(fp, pa, tp, vl, vp)
                            r2 = brent(fp, tp, 1.0, vp, v)
                            back = ((r1 - 1.0) * scale, (r2 - 1.0) * scale)
        minima.append((best_t, best_v))
        if best_v >= 0:
            negative.append([])
            continue
        seq = sorted(list(zip(ths, cv)) + (extra or []) + (pre or []))
        stretches = _negative_stretches(seq, col(c, memo), cut)
        negative.append(stretches if back is None else [back, *stretches])
    return minima, negative, nref


def _negative_stretches(
    seq: list[tuple[float, float]], f: Callable[[float], float], cut: float
) -> list[tuple[float, float]]:
    """The stretches of the step where ``f`` (sampled as ``seq``) is ``< 0``, ends root-found."""
    out: list[tuple[float, float]] = []
    start = seq[0][0] if seq[0][1] < 0 else None
    for (ta, va), (tb, vb) in zip(seq, seq[1:]):
        if (va < 0) == (vb < 0):
            continue
        if va == 0 or vb == 0 or ta == tb:
            root = ta if va == 0 else tb
        else:
            root = brent(f, ta, tb, va, vb)
        if vb < 0:
            start = root
        elif start is not None:
            out.append((start, root))
            start = None
    if start is not None:
        out.append((start, cut))
    return out

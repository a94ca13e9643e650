"""The compiled kernel: the between-events segment compiled with numba (extra ``fast``).

For a closed loop written as expressions (the fast path's condition), this module prints
six small ``numba.cfunc`` functions from the generated straight-line float code of the
system, the barriers and the trigger terms (:mod:`safefilter.codegen`): one
Dormand-Prince step, the watched functions at a point of a step and at a state, the
right-hand side, the dense output and the controller (:func:`controller_lines`; a stub
returning "no" where there is none), all reading and writing one state vector ``F``.
The module is written to the cache directory under the hash of its text and imported
from there, so numba's on-disk cache pays their compile once per closed loop
(``SAFEFILTER_CACHE_DIR``, default ``~/.cache/safefilter/compiled``). They are handed as
function pointers to :mod:`.segment`, the event-loop segment itself (stepping,
sampling, scanning, refining, root finding, the barrier statistics: a port of the Python
path), which is compiled once per machine. A CBF-QP controller, the event bookkeeping
and the audit stay in Python: the compiled segment runs from one event (or scheduled
time) to the next. A nominal controller written as an expression, under a trigger whose
monitor only keeps ``(t_i, x_i, u_i)`` and schedules nothing, or a plain periodic
schedule (:func:`events_in_segment`), is compiled too, and the segment handles its events
(``segment._event``), buffered in ``EV`` and recorded by :meth:`CompiledKernel.drain` as
``_Run.evaluate`` would.

Where numba is not installed, or the closed loop has no expression form, or a part of
it cannot be compiled, :func:`compiled_kernel` returns ``(None, reason)`` and the
simulator runs the Python fast path (the same events, see :mod:`.segment`). A
non-finite value inside the compiled segment (numba returns NaN where Python's ``math``
raises) makes the simulator rerun the run on the Python path, so the status and message
of such runs are the Python path's.
"""

from __future__ import annotations

import hashlib
import importlib.util
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..codegen import _Kernels, controller_lines

__all__ = ["available", "compiled_kernel", "CompiledKernel", "cache_dir"]

_MODULES: dict[str, Any] = {}
#: scalar slots of F before the vectors (see segment's I_* constants)
_NSCALARS = 33
_RTOL, _ATOL = 17, 18
#: trajectory rows buffered between drains
_TRAJ_CAP = 16384
#: events handled in the segment buffered between drains
_EV_CAP = 4096


def available() -> tuple[bool, str]:
    """Whether numba can be imported (and if not, the note to show)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False, "numba is not installed (pip install 'safefilter[fast]')"
    return True, ""


def cache_dir() -> Path:
    """Directory of the printed modules and numba's cache (``SAFEFILTER_CACHE_DIR``)."""
    env = os.environ.get("SAFEFILTER_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "safefilter" / "compiled"


def _layout(n: int, m: int, nb: int, nw: int) -> dict[str, int]:
    w = nw + n
    off = {}
    pos = _NSCALARS
    for name, size in (
        ("OX", n), ("OXD", n), ("OU", m), ("OTI", n + m), ("OR0", w), ("OS1", w),
        ("OS0", w), ("OMV", nb), ("OMT", nb), ("OORIG", nb), ("OEV", w), ("OXN", n),
        ("OXDN", n), ("OQ", 4 * n), ("OMX", nb * n), ("OSKIP", nw - nb),
        ("OXP", n), ("OQP", 4 * n), ("OHP", 4),
    ):  # fmt: skip
        off[name] = pos
        pos += size
    off["SIZE"] = pos
    return off


_LAYOUT_ORDER = (
    "OX", "OXD", "OU", "OTI", "OR0", "OS1", "OS0", "OMV", "OMT", "OORIG", "OEV", "OXN",
    "OXDN", "OQ", "OMX", "OSKIP",
)  # fmt: skip


def _source(
    gen: _Kernels, ctrl_lines: list[str] | None = None
) -> tuple[str, dict[str, int]] | None:
    """The module text of one closed loop, and its layout (None: no compiled form).

    Five ``numba.cfunc`` functions on pointers into ``F`` (and an output row): ``_step(h,
    F)`` (one Dormand-Prince step from ``F[OX]``, ``F[OXD]`` under ``F[OU]``; writes the new
    state, slope and dense-output coefficients, returns the error norm, ``inf`` for NaN),
    ``_row(theta, h, F, out)`` (the watched functions and the state at ``theta`` of the
    step), ``_row_at(F, out)`` (the same at ``F[OX]``), ``_rhs_into(F)`` and
    ``_dense_into(theta, h, F, out, o)``.
    """
    p = gen.parts
    if not p or p["ns"]:  # a class-K object called from the code: not compilable
        return None
    n, m = p["n"], p["m"]
    nb, names = gen.nbarriers, p["names"]
    nw = len(names)
    w = nw + n
    lay = _layout(n, m, nb, nw)
    size = lay["SIZE"]
    ox, oxd, ou, oti = lay["OX"], lay["OXD"], lay["OU"], lay["OTI"]
    read_x = [f"x{i} = F[{ox + i}]" for i in range(n)]
    read_u = [f"u{j} = F[{ou + j}]" for j in range(m)]
    read_q = [f"q{i}_{j} = F[{lay['OQ'] + 4 * i + j}]" for i in range(n) for j in range(4)]
    read_t = [f"xi{i} = F[{oti + i}]" for i in range(n)]
    read_t += [f"ui{j} = F[{oti + n + j}]" for j in range(m)]
    outs = [*names, *(f"y{i}" for i in range(n))]
    put_row = [f"out[{c}] = {v}" for c, v in enumerate(outs)]
    F_ = f"F = carray(Fp, ({size},))"
    out_ = f"out = carray(outp, ({w},))"
    P, D, I = "CPointer(float64)", "float64", "int64"  # noqa: E741
    src = [
        "import math",
        "from math import *  # noqa: F403",
        "from math import inf",
        "from numba import carray, cfunc",
        "from numba.types import CPointer, float64, int64, void",
        "OPTS = dict(cache=True, error_model='numpy')",
        f"@cfunc(void({P}), **OPTS)",
        "def _rhs_into(Fp):",
        *("    " + s for s in [F_, *read_x, *read_u, *p["rhs"]]),
        *(f"    F[{oxd + i}] = k{i}" for i in range(n)),
        f"@cfunc({D}({D}, {P}), **OPTS)",
        "def _step(h, Fp):",
        "    " + F_,
        f"    rtol = F[{_RTOL}]",
        f"    atol = F[{_ATOL}]",
        *("    " + s for s in read_x + [f"k0_{i} = F[{oxd + i}]" for i in range(n)] + read_u),
    ]
    k6 = p["k"][-1]
    for line in p["body"]:
        if line.startswith("    return (err if err"):
            line = "    return err if err == err else inf"
        elif line.startswith("return (err, "):
            for i in range(n):
                src.append(f"    F[{lay['OXN'] + i}] = xn{i}")
                src.append(f"    F[{lay['OXDN'] + i}] = {k6[i]}")
            for j, q in enumerate(p["q"]):
                src.append(f"    F[{lay['OQ'] + j}] = {q}")
            line = "return err"
        src.append("    " + line)
    src += [f"@cfunc(void({D}, {D}, {P}, {P}), **OPTS)", "def _row(th, h, Fp, outp):"]
    src += ["    " + s for s in [F_, out_, *read_x, *read_q, *read_t, *p["dense"]]]
    src += ["    " + s for s in p["watch"] + put_row]
    src += [f"@cfunc(void({P}, {P}), **OPTS)", "def _row_at(Fp, outp):"]
    src += ["    " + s for s in [F_, out_, *(f"y{i} = F[{ox + i}]" for i in range(n)), *read_t]]
    src += ["    " + s for s in p["watch"] + put_row]
    src += [f"@cfunc(void({D}, {D}, {P}, {P}, {I}), **OPTS)"]
    src += ["def _dense_into(th, h, Fp, outp, o):"]
    src += ["    " + s for s in [F_, f"out = carray(outp, ({size},))", *read_x, *read_q]]
    src += ["    " + s for s in p["dense"]]
    src += [f"    out[o + {i}] = y{i}" for i in range(n)]
    src += [f"@cfunc({D}({P}), **OPTS)", "def _ctrl(Fp):"]
    if ctrl_lines is None:
        src.append("    return 0.0")
    else:
        src += ["    " + s for s in [F_, *read_x, *ctrl_lines]]
        src += [f"    F[{ou + j}] = u{j}" for j in range(m)]
        fin = " and ".join(f"u{j} - u{j} == 0.0" for j in range(m))
        src.append(f"    return 1.0 if {fin} else 0.0")
    return "\n".join(src) + "\n", lay


def _load(text: str) -> Any:
    key = hashlib.sha256(text.encode()).hexdigest()[:24]
    mod = _MODULES.get(key)
    if mod is not None:
        return mod
    name = f"_safefilter_compiled_{key}"
    path = None
    for d in (cache_dir(), Path(tempfile.gettempdir()) / "safefilter-compiled"):
        try:
            d.mkdir(parents=True, exist_ok=True)
            path = d / f"{name}.py"
            if not path.exists() or path.read_text() != text:
                tmp = d / f".{name}.{os.getpid()}.tmp"
                tmp.write_text(text)
                os.replace(tmp, path)
            break
        except OSError:
            path = None
    if path is None:
        raise OSError("no writable cache directory for the compiled kernel")
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    _MODULES[key] = mod
    return mod


def compiled_kernel(
    gen: _Kernels | None, ctrl: Any = None, mon: Any = None
) -> tuple[CompiledKernel | None, str]:
    """The compiled kernel of a generated closed loop, or ``(None, why not)``.

    With ``ctrl`` and ``mon`` given, the segment also handles the events themselves
    where it can (:func:`controller_lines`, :func:`events_in_segment`).
    """
    ok, why = available()
    if not ok:
        return None, why
    if gen is None:
        return None, "the closed loop has no expression form (the fast path's condition)"
    lines = controller_lines(ctrl, gen) if events_in_segment(mon) else None
    made = _source(gen, lines)
    if made is None:
        return None, "a class-K function of the trigger has no compiled form"
    text, lay = made
    try:
        mod = _load(text)
        kern = CompiledKernel(mod, gen, lay, lines is not None)
        kern.warm_up()
    except Exception as exc:  # noqa: BLE001 - numba typing errors and the like
        return None, f"numba could not compile the closed loop ({type(exc).__name__}: {exc})"
    return kern, ""


def events_in_segment(mon: Any) -> bool:
    """Whether the segment may handle ``mon``'s events: a monitor whose reset only keeps
    ``(t_i, x_i, u_i)`` and that schedules nothing (naive, strong, superset, direct), or a
    plain periodic schedule (the segment counts it as ``_PeriodicMonitor.reset`` does)."""
    from ..triggers import Monitor, _PeriodicMonitor

    if type(mon) is _PeriodicMonitor:
        return True  # (its schedule is kept in the segment: segment._on_schedule)
    if mon is None or not mon.monitored:
        return False
    cls = type(mon)
    return (
        cls.reset is Monitor.reset
        and cls.next_time is Monitor.next_time
        and cls.check is Monitor.check
        and cls.skip is Monitor.skip
    )


class CompiledKernel:
    """The driver's kernel with the between-events segment compiled (``path = "compiled"``).

    States are numpy arrays of shape ``(n,)``. Besides the kernel interface the driver
    uses at events (``reset``, ``rhs``, ``watch_at``), :meth:`advance` runs the segment.
    """

    path = "compiled"
    #: the Python path's per-step entries (the segment replaces them)
    step = watch_col = root = None

    def __init__(self, fns: Any, gen: _Kernels, lay: dict[str, int], events: bool = False):
        from . import segment

        self.mod = mod = segment
        self.fns = fns
        p = gen.parts
        self.n, self.m = p["n"], p["m"]
        self.nb, self.nt = gen.nbarriers, gen.nterms
        self.nw = self.nb + self.nt
        self.W = self.nw + self.n
        self.lay = lay
        sizes = [self.n, self.m, self.nb, self.nt, self.nw, self.W]
        sizes += [lay[k] for k in _LAYOUT_ORDER]
        fns_ = (fns._step, fns._row, fns._dense_into, fns._rhs_into, fns._row_at, fns._ctrl)
        if len(sizes) != mod.A_STEP:
            raise RuntimeError("the layout vector and segment.A_* disagree")
        self.L = L = np.array(sizes + [f.address for f in fns_], dtype=np.int64)
        #: the segment handles events itself (a compiled controller, see segment._event)
        self.events = events
        #: the periodic monitor whose schedule the segment keeps (attach), if any
        self._sched: Any = None
        self.EV = np.empty((_EV_CAP if events else 1, 1 + self.n + self.m))
        self.F = np.zeros(lay["SIZE"])
        self.TRAJ = np.empty((_TRAJ_CAP, self.n + 2))
        self.WK = np.empty((mod.MAX_SAMPLES + 8, self.W))
        self.TH = np.empty(mod.MAX_SAMPLES + 8)
        self._out = np.empty(self.W)
        adv, beg = mod.advance, mod.begin
        EV = self.EV
        self._seg = lambda F, TRAJ, WK, TH: adv(L, F, TRAJ, WK, TH, EV)
        self._begin = lambda F, out: beg(L, F, out)
        end = mod.end_hold
        self._end_hold = lambda F: end(L, F)
        self._full = mod.FULL
        ix, iu = lay["OX"], lay["OU"]
        self._sx, self._su = slice(ix, ix + self.n), slice(iu, iu + self.m)
        if (mod.I_T, mod.I_H, mod.I_TSTOP, mod.I_STEPS, mod.I_NTRAJ) != (0, 1, 11, 4, 16):
            raise RuntimeError("segment's scalar slots moved: update CompiledKernel.advance")

    def warm_up(self) -> None:
        """Compile (or load from the cache) every function on a throw-away state."""
        from numba.core.errors import NumbaError

        mod, F = self.mod, self.F
        F[:] = 0.0
        F[mod.I_RTOL], F[mod.I_ATOL], F[mod.I_MAXSTEP] = 1e-6, 1e-9, 1e-3
        F[mod.I_ELL], F[mod.I_BOUND], F[mod.I_MAXSTEPS] = 1.0, 1e12, 3.0
        F[mod.I_TSTOP] = F[mod.I_H] = 1e-3
        F[self.lay["OX"] : self.lay["OX"] + self.n] = 0.5
        try:
            self._begin(F, self._out)
            self._seg(F, self.TRAJ, self.WK, self.TH)
        except NumbaError:
            raise
        except Exception:  # noqa: BLE001, S110 - a math error of this made-up state
            pass
        F[:] = 0.0

    # ---- the run's records in and out of F
    def attach(self, run: Any, opts: tuple, dup: list[bool] | None = None, mon: Any = None) -> None:
        """Start a run: the options, the barrier statistics known at ``x0``, and ``dup``.

        ``dup[j]``: trigger term ``j`` repeats an earlier one (``scan_step``'s ``dup``).
        ``mon``: the run's monitor (a periodic one's schedule is kept in the segment).
        """
        from ..triggers import _PeriodicMonitor

        self._sched = mon if self.events and type(mon) is _PeriodicMonitor else None
        t_final, rtol, atol, max_step, bound, max_events, max_steps, ell = opts
        mod, F, lay = self.mod, self.F, self.lay
        F[:] = 0.0
        F[mod.I_CTRL] = 1.0 if self.events else 0.0
        F[mod.I_TFINAL] = t_final
        self._max_events = max_events
        F[mod.I_RTOL], F[mod.I_ATOL], F[mod.I_MAXSTEP] = rtol, atol, max_step
        F[mod.I_ELL], F[mod.I_BOUND], F[mod.I_MAXSTEPS] = ell, bound, max_steps
        F[mod.I_TUNSAFE] = math.nan if run.t_unsafe is None else run.t_unsafe
        F[mod.I_TIMEUNSAFE] = run.time_unsafe
        nb, n = self.nb, self.n
        F[lay["OMV"] : lay["OMV"] + nb] = run.min_v
        F[lay["OMT"] : lay["OMT"] + nb] = run.min_t
        F[lay["OORIG"] : lay["OORIG"] + nb] = [1.0 if o else 0.0 for o in run.original]
        for c, v in enumerate(run.min_x):
            if v is not None:
                F[lay["OMX"] + c * n : lay["OMX"] + (c + 1) * n] = v
        if dup:
            F[lay["OSKIP"] : lay["OSKIP"] + self.nt] = [1.0 if d else 0.0 for d in dup]

    def detach(self, run: Any) -> None:
        """Copy the statistics kept in ``F`` back to the run."""
        mod, F, lay = self.mod, self.F, self.lay
        nb, n = self.nb, self.n
        run.nsteps = int(F[mod.I_NSTEPS])
        run.nrejected = int(F[mod.I_NREJ])
        run.samples = int(F[mod.I_SAMPLES])
        run.refinements = int(F[mod.I_REFS])
        tu = float(F[mod.I_TUNSAFE])
        run.t_unsafe = None if math.isnan(tu) else tu
        run.time_unsafe = float(F[mod.I_TIMEUNSAFE])
        mv = F[lay["OMV"] : lay["OMV"] + nb].tolist()
        mt = F[lay["OMT"] : lay["OMT"] + nb].tolist()
        for c in range(nb):
            if math.isfinite(mv[c]):  # (the state at x0 or where the minimum was found)
                run.min_v[c], run.min_t[c] = mv[c], mt[c]
                run.min_x[c] = F[lay["OMX"] + c * n : lay["OMX"] + (c + 1) * n].copy()

    # ---- the kernel interface used at events
    def from_array(self, x: np.ndarray) -> np.ndarray:
        return np.array(x, dtype=float)

    def to_array(self, x: np.ndarray) -> np.ndarray:
        return x

    def input(self, u: np.ndarray) -> np.ndarray:
        return u

    def reset(self, x_i: np.ndarray, u_i: np.ndarray) -> None:
        F = self.F
        F[self._sx] = x_i
        F[self._su] = u_i
        self._begin(F, self._out)

    def begin(self, x, u, x_np: np.ndarray, u_np: np.ndarray):
        """``reset(x_np, u_np)``, then ``(rhs(x, u), watch_at(x))``."""
        self.reset(x_np, u_np)
        return self.rhs(x, u), self.watch_at(x)

    def rhs(self, x, u) -> np.ndarray:
        o = self.lay["OXD"]
        return self.F[o : o + self.n].copy()

    def watch_at(self, x) -> list[float]:
        return self._out.tolist()

    def advance(self, run: Any, t: float, t_stop: float, hstep: float, steps: int):
        """Run the segment; returns ``(code, t, hstep, steps)``, the trajectory drained.

        Events the segment handled are left in ``EV`` for :meth:`drain`.
        """
        F, TRAJ, seg = self.F, self.TRAJ, self._seg
        F[0], F[1], F[11], F[4] = t, hstep, t_stop, steps  # I_T, I_H, I_TSTOP, I_STEPS
        if self.events:
            mod = self.mod
            F[mod.I_NEV] = 0.0
            F[mod.I_EVLEFT] = self._max_events - len(run.ev_t)
            F[mod.I_LASTEV] = run.ev_t[-1] if run.ev_t else -math.inf
            if self._sched is not None:  # the periodic schedule as Python has it now
                mon = self._sched
                F[mod.I_SCHED] = 1.0
                F[mod.I_PER], F[mod.I_ANCHOR] = mon.period, mon._anchor
                F[mod.I_COUNT], F[mod.I_NEXT] = float(mon._count), mon._next
        while True:
            F[16] = 0  # I_NTRAJ
            code = seg(F, TRAJ, self.WK, self.TH)
            k = int(F[16])
            if k:
                run.traj.extend(TRAJ[:k])
            if code != self._full:
                return code, float(F[0]), float(F[1]), int(F[4])

    def drain(self, run: Any, mon: Any) -> np.ndarray | None:
        """Record the events the segment handled (as ``_Run.evaluate`` would for a nominal
        controller) and reset ``mon`` at the last; returns its input, ``None`` if none."""
        if not self.events:
            return None
        k = int(self.F[self.mod.I_NEV])
        if not k:
            return None
        n, m = self.n, self.m
        E = self.EV[:k]
        X = E[:, 1 : 1 + n].copy()
        U = E[:, 1 + n : 1 + n + m].copy()
        run.record_block(E[:, 0], X, U, "nominal")
        mod, F = self.mod, self.F
        F[mod.I_NEV] = 0.0
        t_last = float(E[k - 1, 0])
        if self._sched is not None:  # the schedule the segment counted, and (t_i, x_i, u_i)
            mon.t_i, mon.x_i, mon.u_i = t_last, X[k - 1], U[k - 1]
            mon._anchor, mon._count = float(F[mod.I_ANCHOR]), int(F[mod.I_COUNT])
            mon._next = float(F[mod.I_NEXT])
        else:
            mon.reset(t_last, X[k - 1], U[k - 1])
        return U[k - 1]

    def end_hold(self) -> None:
        """A hold ends at a landing (``driver._end_hold``): the dip before it, in ``F``."""
        self._end_hold(self.F)

    def row0(self) -> list[float]:
        """The watched functions at the last event the segment handled."""
        o = self.lay["OR0"]
        return self.F[o : o + self.nw + self.n].tolist()

    def state_now(self) -> np.ndarray:
        o = self.lay["OX"]
        return self.F[o : o + self.n].copy()

    def fire_state(self) -> np.ndarray:
        o = self.lay["OEV"] + self.nw
        return self.F[o : o + self.n].copy()

    def bad_value(self) -> tuple[int, float, float]:
        mod, F = self.mod, self.F
        return int(F[mod.I_BADC]), float(F[mod.I_BADV]), float(F[mod.I_BADT])

    def norm(self, v) -> float:
        return math.hypot(*v)

    def row(self, t: float, x) -> list[float]:
        return [t, *x.tolist()]

    def dense(self, th, h, x, Q):  # pragma: no cover - minima are stored as states
        raise NotImplementedError

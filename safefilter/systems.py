"""Control-affine systems ``x' = f(x) + g(x) u`` with an optional input box.

User functions are validated eagerly on a test state, in the manner of cbfpy:
a ``g`` that returns shape ``(3,)`` for a system with two states and one input
fails at construction with "g(x) returned shape (3,), expected (2, 1)".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import ConfigError, ShapeError

__all__ = [
    "ControlAffineSystem",
    "paper_counterexample",
    "check_shape",
    "check_jacobian",
    "probe_states",
    "DerivativeMismatchError",
]

ArrayFn = Callable[[np.ndarray], np.ndarray]


class DerivativeMismatchError(ConfigError):
    """A user gradient or Jacobian disagrees with finite differences of its function."""


def probe_states(x: np.ndarray, count: int = 4, seed: int = 20210301) -> np.ndarray:
    """Test states for eager checks: ``x`` and ``count - 1`` seeded states around it.

    Parameters
    ----------
    x : ndarray, shape (n,)
    count : int
        Number of states, ``x`` first.
    seed : int
        The states are reproducible.

    Returns
    -------
    ndarray, shape (count, n)
        ``x`` and ``x + N(0, s^2)`` with ``s = 0.5 max(1, |x|_inf)``.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    rng = np.random.default_rng(seed)
    scale = 0.5 * max(1.0, float(np.max(np.abs(x))) if x.size else 1.0)
    return np.vstack([x, x + scale * rng.standard_normal((max(count, 1) - 1, x.size))])


def check_jacobian(
    fn: Callable[[np.ndarray], Any],
    jac: Callable[[np.ndarray], Any],
    states: np.ndarray,
    out_shape: tuple[int, ...],
    what: str,
    *,
    rtol: float = 1e-4,
) -> None:
    """Check ``jac`` (shape ``out_shape + (n,)``) against central differences of ``fn``.

    States where ``fn`` or ``jac`` fail or are not finite (outside a domain) are
    skipped. Raises :class:`DerivativeMismatchError` naming the state, the entry
    and both values when ``|jac - fd| > rtol * max(1, |fd|, |jac|)`` (max norms).

    Parameters
    ----------
    fn : callable
        ``fn(x) -> out_shape``.
    jac : callable
        ``jac(x) -> out_shape + (n,)``, the claimed derivative.
    states : ndarray, shape (N, n)
    out_shape : tuple of int
        ``()`` for a scalar function (a gradient), ``(n,)`` for a vector field.
    what : str
        Name in the message (``"grad of h"``).
    """
    states = np.atleast_2d(np.asarray(states, dtype=float))
    n = states.shape[1]
    for x in states:
        with np.errstate(all="ignore"):
            try:
                J = np.asarray(jac(x.copy()), dtype=float)
                f0 = np.asarray(fn(x.copy()), dtype=float)
            except (ArithmeticError, ValueError, TypeError):
                continue
            if J.shape != (*out_shape, n):
                raise ShapeError(f"{what} returned shape {J.shape}, expected {(*out_shape, n)}")
            if not (np.all(np.isfinite(J)) and np.all(np.isfinite(f0))):
                continue
            fd = np.empty_like(J)
            ok = True
            for i in range(n):
                step = 1e-6 * max(1.0, abs(float(x[i])))
                xp, xm = x.copy(), x.copy()
                xp[i] += step
                xm[i] -= step
                try:
                    d = (np.asarray(fn(xp), dtype=float) - np.asarray(fn(xm), dtype=float)) / (
                        2 * step
                    )
                except (ArithmeticError, ValueError, TypeError):
                    ok = False
                    break
                fd[..., i] = d
            if not ok or not np.all(np.isfinite(fd)):
                continue
        err = np.abs(J - fd)
        scale = max(1.0, float(np.max(np.abs(fd))), float(np.max(np.abs(J))))
        if float(np.max(err)) > rtol * scale:
            idx = np.unravel_index(int(np.argmax(err)), err.shape)
            raise DerivativeMismatchError(
                f"{what} does not match finite differences at x = {np.round(x, 6).tolist()}: "
                f"entry {list(map(int, idx))} is {J[idx]:.6g}, finite differences give "
                f"{fd[idx]:.6g} (max mismatch {float(np.max(err)):.3g}); got {np.round(J, 6).tolist()}, "
                f"expected about {np.round(fd, 6).tolist()}"
            )


def check_shape(value: Any, expected: tuple[int, ...], what: str) -> np.ndarray:
    """Return ``value`` as a float array of shape ``expected`` or raise :class:`ShapeError`.

    A length-``k`` vector is accepted where ``(k,)`` is expected; a scalar is
    accepted where ``()`` or ``(1,)`` is expected.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ShapeError(
            f"{what} returned {type(value).__name__}, expected an array: {exc}"
        ) from None
    if arr.shape != expected:
        if expected == (1,) and arr.shape == ():
            return arr.reshape(1)
        raise ShapeError(f"{what} returned shape {arr.shape}, expected {expected}")
    return arr


@dataclass
class ControlAffineSystem:
    """A control-affine system ``x' = f(x) + g(x) u``.

    Parameters
    ----------
    f : callable
        Drift, ``f(x) -> (n,)`` for ``x`` of shape ``(n,)``.
    g : callable
        Input matrix, ``g(x) -> (n, m)``.
    nstates, ninputs : int
        ``n`` and ``m``.
    u_min, u_max : array_like, optional
        Input box ``(m,)``; entries may be infinite. Either may be omitted.
    name : str
        A label for reports.
    state_names, input_names : sequence of str, optional
        Defaults ``x1..xn`` and ``u1..um``.
    test_state : array_like, optional
        State ``(n,)`` on which ``f`` and ``g`` are checked at construction
        (default: zeros). Pass ``validate=False`` to skip the check.
    f_jacobian, g_jacobian : callable, optional
        Exact Jacobians, ``(n, n)`` and ``(n, m, n)`` (``g_jacobian(x)[i, j, k] =
        d g_ij / d x_k``), when known. ``f_jacobian`` lets a relative-degree-2
        barrier be built from Python callables. Both are checked against finite
        differences at the test states.

    Examples
    --------
    >>> import numpy as np
    >>> sys = ControlAffineSystem(lambda x: np.array([x[1], -x[0]]),
    ...                           lambda x: x.reshape(2, 1), nstates=2, ninputs=1)
    >>> sys.dynamics(np.array([0.5, 0.0]), np.array([0.1]))
    array([ 0.05, -0.5 ])
    """

    f: ArrayFn
    g: ArrayFn
    nstates: int
    ninputs: int
    u_min: np.ndarray | None = None
    u_max: np.ndarray | None = None
    name: str = "system"
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    test_state: np.ndarray | None = None
    validate: bool = True
    f_jacobian: ArrayFn | None = None
    params: dict[str, Any] = field(default_factory=dict)
    g_jacobian: ArrayFn | None = None

    def __post_init__(self) -> None:
        for attr in ("nstates", "ninputs"):
            v = getattr(self, attr)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"{attr} must be a positive integer, got {v!r}", key=attr)
        self.nstates = int(self.nstates)
        self.ninputs = int(self.ninputs)
        if not callable(self.f) or not callable(self.g):
            raise ConfigError("f and g must be callables of the state")
        n, m = self.nstates, self.ninputs
        self.state_names = tuple(self.state_names) or tuple(f"x{i + 1}" for i in range(n))
        self.input_names = tuple(self.input_names) or tuple(f"u{i + 1}" for i in range(m))
        if len(self.state_names) != n:
            raise ConfigError(f"expected {n} state names, got {len(self.state_names)}")
        if len(self.input_names) != m:
            raise ConfigError(f"expected {m} input names, got {len(self.input_names)}")
        self.u_min = self._bound(self.u_min, "u_min", -np.inf)
        self.u_max = self._bound(self.u_max, "u_max", np.inf)
        if self.u_min is not None and self.u_max is not None and np.any(self.u_min > self.u_max):
            i = int(np.argmax(self.u_min > self.u_max))
            raise ConfigError(
                f"u_min[{i}] = {self.u_min[i]} is above u_max[{i}] = {self.u_max[i]}", key="u_min"
            )
        if self.validate:
            x = np.zeros(n) if self.test_state is None else np.asarray(self.test_state, float)
            if x.shape != (n,):
                raise ShapeError(f"test_state has shape {x.shape}, expected ({n},)")
            check_shape(self.f(x), (n,), "f(x)")
            check_shape(self.g(x), (n, m), "g(x)")
            if self.f_jacobian is not None:
                check_jacobian(self.f, self.f_jacobian, probe_states(x), (n,), "f_jacobian")
            if self.g_jacobian is not None:
                check_jacobian(self.g, self.g_jacobian, probe_states(x), (n, m), "g_jacobian")

    def _bound(self, value: Any, key: str, fill: float) -> np.ndarray | None:
        if value is None:
            return None
        arr = np.asarray(value, dtype=float)
        if arr.ndim == 0:
            arr = np.full(self.ninputs, float(arr))
        if arr.shape != (self.ninputs,):
            raise ConfigError(
                f"expected {self.ninputs} entries (one per input), got {arr.shape[0] if arr.ndim else 1}",
                key=key,
            )
        if np.any(np.isnan(arr)):
            raise ConfigError(f"bounds must not be NaN, got {arr.tolist()}", key=key)
        if np.all(arr == fill):
            return None
        return arr

    @property
    def has_box(self) -> bool:
        """True when at least one input bound is finite."""
        return self.u_min is not None or self.u_max is not None

    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x) + g(x) u``, shape ``(n,)``."""
        return self.f(x) + self.g(x) @ u

    def clip(self, u: np.ndarray) -> np.ndarray:
        """Project an input ``(m,)`` on the box."""
        if self.u_min is not None:
            u = np.maximum(u, self.u_min)
        if self.u_max is not None:
            u = np.minimum(u, self.u_max)
        return u

    @classmethod
    def from_expressions(
        cls,
        f: Sequence[str | float],
        g: Sequence[Sequence[str | float]],
        states: Sequence[str],
        inputs: Sequence[str] | None = None,
        *,
        u_min: Any = None,
        u_max: Any = None,
        name: str = "system",
        test_state: Any = None,
    ) -> ControlAffineSystem:
        """A system from expression strings, with exact (symbolic) Jacobians.

        Parameters
        ----------
        f : sequence of str, length n
            Drift entries, e.g. ``["x2", "-sin(x1)"]``.
        g : sequence of sequence of str, shape (n, m)
            Input matrix rows, e.g. ``[["0"], ["1"]]``.
        states : sequence of str, length n
            State names (the order of ``x``).
        inputs : sequence of str, length m, optional
            Input names (default ``u1..um``).
        u_min, u_max : array_like, optional
            Input box ``(m,)``.
        name : str
        test_state : array_like, optional
            State of the shape checks (default ``0.1`` everywhere, away from
            singular points like ``x = 0``).

        Examples
        --------
        >>> sys = ControlAffineSystem.from_expressions(["x2", "0"], [["0"], ["1"]], ["x1", "x2"])
        >>> sys.f_jacobian([0.0, 1.0]).tolist()
        [[0.0, 1.0], [0.0, 0.0]]
        """
        from .expressions import MatrixExpression, VectorExpression

        states = list(states)
        fe = VectorExpression(list(f), states, where="f")
        if fe.size != len(states):
            raise ConfigError(
                f"f needs {len(states)} entries (one per state), got {fe.size}", key="f"
            )
        ge = MatrixExpression([list(r) for r in g], states, where="g")
        if ge.shape[0] != len(states):
            raise ConfigError(
                f"g needs {len(states)} rows (one per state), got {ge.shape[0]}", key="g"
            )
        m = ge.shape[1]
        names = tuple(inputs) if inputs is not None else ()
        return cls(
            fe,
            ge,
            len(states),
            m,
            u_min=u_min,
            u_max=u_max,
            name=name,
            state_names=tuple(states),
            input_names=names,
            test_state=np.full(len(states), 0.1) if test_state is None else test_state,
            f_jacobian=fe.jacobian,
        )

    @classmethod
    def from_control(
        cls,
        sys: Any,
        *,
        u_min: Any = None,
        u_max: Any = None,
        name: str | None = None,
        test_state: Any = None,
        atol: float = 1e-8,
    ) -> ControlAffineSystem:
        """Adapt a python-control system (``control.ss`` or ``control.nlsys``).

        A linear ``StateSpace`` gives ``f(x) = A x``, ``g(x) = B`` (with
        ``f_jacobian = A``); outputs ``C, D`` are ignored. A ``NonlinearIOSystem``
        gives ``f(x) = updfcn(0, x, 0)`` and ``g(x)[:, j] = updfcn(0, x, e_j) - f(x)``;
        it must be control-affine and time-invariant, which is checked at seeded
        test states and random inputs (``|rhs - f - g u| <= atol (1 + |rhs|)``).

        Parameters
        ----------
        sys : control.StateSpace or control.NonlinearIOSystem
            Continuous-time (``dt == 0``).
        u_min, u_max : array_like, optional
            Input box ``(m,)``.
        name : str, optional
            Default: the system's name.
        test_state : array_like, optional
            Centre of the checks ``(n,)`` (default ``0.1`` everywhere).
        atol : float
            Tolerance of the affinity check.

        Examples
        --------
        >>> import control
        >>> di = control.ss([[0, 1], [0, 0]], [[0], [1]], [[1, 0]], [[0]])
        >>> sys = ControlAffineSystem.from_control(di, u_min=[-1], u_max=[1])
        >>> sys.dynamics(np.array([0.0, 2.0]), np.array([0.5])).tolist()
        [2.0, 0.5]
        """
        try:
            import control as ct
        except ImportError:  # pragma: no cover - exercised without the extra only
            raise ConfigError(
                "from_control needs python-control: pip install 'safefilter[control]'"
            ) from None
        if not isinstance(sys, ct.NonlinearIOSystem):
            raise ConfigError(
                f"expected a control.StateSpace or control.NonlinearIOSystem, got {type(sys).__name__}"
            )
        if sys.isdtime(strict=True):
            raise ConfigError(
                f"expected a continuous-time system (dt = 0), got dt = {sys.dt!r}; "
                "safefilter's flows are continuous"
            )
        n, m = int(sys.nstates), int(sys.ninputs)
        if n < 1 or m < 1:
            raise ConfigError(f"expected at least one state and one input, got {n} and {m}")

        def labels(values: Any, prefix: str, k: int) -> tuple[str, ...]:
            out = tuple(str(v) for v in (values or ()))
            return out if len(out) == k and all(v.isidentifier() for v in out) else ()

        snames = labels(getattr(sys, "state_labels", None), "x", n)
        inames = labels(getattr(sys, "input_labels", None), "u", m)
        label = name or str(getattr(sys, "name", None) or "control_system")
        x_test = np.full(n, 0.1) if test_state is None else np.asarray(test_state, dtype=float)
        if isinstance(sys, ct.StateSpace):
            A = np.array(sys.A, dtype=float)
            B = np.array(sys.B, dtype=float)
            return cls(
                lambda x: A @ x,
                lambda x: B,
                n,
                m,
                u_min=u_min,
                u_max=u_max,
                name=label,
                state_names=snames,
                input_names=inames,
                test_state=x_test,
                f_jacobian=lambda x: A,
                g_jacobian=lambda x: np.zeros((n, m, n)),
            )
        zero = np.zeros(m)
        eye = np.eye(m)

        def rhs(x: np.ndarray, u: np.ndarray) -> np.ndarray:
            return np.asarray(sys.dynamics(0.0, x, u), dtype=float).reshape(-1)

        def f(x: np.ndarray) -> np.ndarray:
            return rhs(np.asarray(x, dtype=float), zero)

        def g(x: np.ndarray) -> np.ndarray:
            x = np.asarray(x, dtype=float)
            f0 = rhs(x, zero)
            return np.column_stack([rhs(x, eye[j]) - f0 for j in range(m)])

        rng = np.random.default_rng(7)
        for x in probe_states(x_test, 4):
            out0 = rhs(x, zero)
            if out0.shape != (n,):
                raise ShapeError(
                    f"the system's dynamics returned shape {out0.shape}, expected ({n},)"
                )
            G = g(x)
            for scale in (0.5, 3.0):
                u = scale * rng.standard_normal(m)
                got = rhs(x, u)
                want = out0 + G @ u
                err = float(np.max(np.abs(got - want)))
                if err > atol * (1.0 + float(np.max(np.abs(got)))):
                    raise ConfigError(
                        f"the system is not control-affine at x = {np.round(x, 6).tolist()}, "
                        f"u = {np.round(u, 6).tolist()}: updfcn gives {np.round(got, 6).tolist()}, "
                        f"f(x) + g(x) u gives {np.round(want, 6).tolist()} (mismatch {err:.3g}); "
                        "expected x' = f(x) + g(x) u"
                    )
            t_out = np.asarray(sys.dynamics(1.0, x, zero), dtype=float).reshape(-1)
            if float(np.max(np.abs(t_out - out0))) > atol * (1.0 + float(np.max(np.abs(out0)))):
                raise ConfigError(
                    f"the system is time-varying (updfcn at t = 0 and t = 1 differ at x = "
                    f"{np.round(x, 6).tolist()}); expected a time-invariant x' = f(x) + g(x) u"
                )
        return cls(
            f,
            g,
            n,
            m,
            u_min=u_min,
            u_max=u_max,
            name=label,
            state_names=snames,
            input_names=inames,
            test_state=x_test,
        )

    def input_bound(self) -> float:
        """``max |u|`` (2-norm) over the box, ``inf`` without a full box."""
        if self.u_min is None or self.u_max is None:
            return float("inf")
        return float(np.linalg.norm(np.maximum(np.abs(self.u_min), np.abs(self.u_max))))


def paper_counterexample() -> ControlAffineSystem:
    """The counterexample of the paper (eq. ``cex``): ``x' = [x2, -x1] + [x1, x2] u``.

    With ``h(x) = 1 - |x|^2`` and ``k(x) = h(x)/2`` the held flow has the closed
    form ``x(t) = exp(h(x_i) dt / 2) R(dt) x_i`` (proof of Lemma 1).
    """

    def f(x: np.ndarray) -> np.ndarray:
        return np.array([x[1], -x[0]])

    def g(x: np.ndarray) -> np.ndarray:
        return np.array([[x[0]], [x[1]]])

    return ControlAffineSystem(
        f, g, 2, 1, name="paper_counterexample", state_names=("x1", "x2"), input_names=("u",)
    )


def as_state(x: Sequence[float] | np.ndarray, n: int, what: str = "x0") -> np.ndarray:
    """Return a state as a float array of shape ``(n,)`` or raise ConfigError."""
    arr = np.asarray(x, dtype=float)
    if arr.shape != (n,):
        raise ConfigError(f"expected {n} entries, got shape {arr.shape}", key=what)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"entries must be finite, got {arr.tolist()}", key=what)
    return arr

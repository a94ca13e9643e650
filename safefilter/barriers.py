"""Barrier functions ``h(x)`` with gradients, Lie derivatives and the superset shift.

The safe set is ``C = {x : h(x) >= 0}``. The superset barrier of Theorem 2 is
``h_b = h + b`` with ``alpha_b(r) = alpha(r - b) - alpha(-b)`` and strong
margin ``d_b = -alpha(-b) > 0``.

A high-order barrier (HOCBF, see :mod:`safefilter.hocbf`) is a :class:`Barrier`
whose ``h`` and ``grad`` are the last function ``psi_{r-1}`` of the chain; its
``chain`` holds ``(psi_0, ..., psi_{r-2})``, ``chain[0]`` being the user's ``h``.

User gradients are checked eagerly against central finite differences at a few
test states: a sign-flipped or mistyped gradient fails at construction, naming
the state and the mismatch.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .class_k import ClassK, Shifted
from .errors import ConfigError, ShapeError
from .systems import ControlAffineSystem, check_jacobian, probe_states

if TYPE_CHECKING:
    from .expressions import ScalarExpression

__all__ = [
    "Barrier",
    "superset_constants",
    "lie_derivatives",
    "check_relative_degree",
    "RelativeDegreeError",
]


class RelativeDegreeError(ConfigError):
    """A barrier's relative degree is not the one the CBF-QP needs (``Lgh = 0`` everywhere tested)."""


@dataclass
class Barrier:
    """A continuously differentiable barrier ``h: R^n -> R``.

    Parameters
    ----------
    h : callable
        ``h(x) -> float`` for ``x`` of shape ``(n,)``.
    grad : callable
        ``grad(x) -> (n,)``, the gradient ``dh/dx``.
    nstates : int
        ``n``; ``h`` and ``grad`` are checked on ``test_state`` (default zeros)
        and, for ``grad``, against central finite differences at that state and
        three more (seeded) states around it.
    name : str
        Label for reports.
    offset : float
        Constant added to ``h`` (the superset shift ``b``); ``grad`` is unchanged.
    batch : callable, optional
        Vectorised ``h`` on states ``(N, n) -> (N,)``, used on dense trajectories.
    test_state : array_like, optional
        State ``(n,)`` of the checks (default zeros).
    validate : bool
        Run the checks (default True).
    expression : str, optional
        Text of ``h`` for reports.
    chain : tuple of Barrier
        For a high-order barrier: ``(psi_0, ..., psi_{r-2})``, ``chain[0]`` the
        user's original ``h``; empty for an ordinary barrier.
    hessian : callable, optional
        ``hessian(x) -> (n, n)``, used to build a relative-degree-2 barrier from
        Python callables (checked against finite differences of ``grad``).
    """

    h: Callable[[np.ndarray], float]
    grad: Callable[[np.ndarray], np.ndarray]
    nstates: int
    name: str = "h"
    offset: float = 0.0
    batch: Callable[[np.ndarray], np.ndarray] | None = None
    test_state: np.ndarray | None = None
    validate: bool = True
    expression: str | None = None
    chain: tuple[Barrier, ...] = ()
    hessian: Callable[[np.ndarray], np.ndarray] | None = None

    def __post_init__(self) -> None:
        if not callable(self.h) or not callable(self.grad):
            raise ConfigError("a barrier needs callables h(x) and grad(x)")
        if self.hessian is not None and not callable(self.hessian):
            raise ConfigError(
                f"hessian must be a callable hessian(x) -> (n, n), got {type(self.hessian).__name__}"
            )
        self.chain = tuple(self.chain)
        for j, c in enumerate(self.chain):
            if not isinstance(c, Barrier):
                raise ConfigError(f"chain[{j}] must be a Barrier, got {type(c).__name__}")
        if self.validate:
            x = np.zeros(self.nstates) if self.test_state is None else np.asarray(self.test_state)
            if x.shape != (self.nstates,):
                raise ShapeError(f"test_state has shape {x.shape}, expected ({self.nstates},)")
            val = np.asarray(self.h(x), dtype=float)
            if val.shape not in ((), (1,)):
                raise ShapeError(f"h(x) returned shape {val.shape}, expected () (a scalar)")
            gr = np.asarray(self.grad(x), dtype=float)
            if gr.shape != (self.nstates,):
                raise ShapeError(f"grad h(x) returned shape {gr.shape}, expected ({self.nstates},)")
            if not _is_exact_gradient(self):
                check_jacobian(
                    lambda y: float(self.h(y)),
                    self.grad,
                    probe_states(x),
                    (),
                    f"grad of {self.name}",
                )
            if self.hessian is not None:
                hs = np.asarray(self.hessian(x), dtype=float)
                if hs.shape != (self.nstates, self.nstates):
                    raise ShapeError(
                        f"hessian of {self.name} returned shape {hs.shape}, "
                        f"expected ({self.nstates}, {self.nstates})"
                    )
                check_jacobian(
                    self.grad,
                    self.hessian,
                    probe_states(x),
                    (self.nstates,),
                    f"hessian of {self.name}",
                )

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_expression(
        cls,
        h: str | float,
        states: Sequence[str],
        *,
        name: str = "h",
        system: ControlAffineSystem | None = None,
    ) -> Barrier:
        """A barrier from an expression string, with its exact (symbolic) gradient.

        Parameters
        ----------
        h : str or float
            E.g. ``"1 - x1**2 - x2**2"``; the whitelisted syntax of
            :func:`safefilter.expressions.parse_expression`.
        states : sequence of str, length n
            State names, in the order of the entries of ``x``.
        name : str
            Label for reports.
        system : ControlAffineSystem, optional
            When given, the relative degree is checked (``Lgh`` must not vanish
            at every test state; see :func:`check_relative_degree`).

        Examples
        --------
        >>> b = Barrier.from_expression("1 - x1**2 - x2**2", states=["x1", "x2"])
        >>> b.gradient([0.5, 0.0]).tolist()
        [-1.0, -0.0]
        """
        from .expressions import ScalarExpression

        e = ScalarExpression(h, list(states))
        bar = cls.from_scalar_expression(e, name=name)
        if system is not None:
            check_relative_degree(bar, system)
        return bar

    @classmethod
    def from_scalar_expression(
        cls, e: ScalarExpression, *, name: str = "h", chain: tuple[Barrier, ...] = ()
    ) -> Barrier:
        """Wrap a :class:`~safefilter.expressions.ScalarExpression` (the codegen fast path sees it)."""
        return cls(
            e,
            e.gradient,
            e.n,
            name=name,
            batch=e.batch,
            expression=e.text,
            validate=False,
            chain=chain,
        )

    @classmethod
    def high_order(
        cls,
        h: str | float | Barrier | ScalarExpression,
        system: ControlAffineSystem,
        relative_degree: int = 2,
        alpha_chain: Sequence[ClassK | dict | float] | None = None,
        **kwargs: Any,
    ) -> Barrier:
        """A high-order barrier (Xiao and Belta HOCBF); see :func:`safefilter.hocbf.high_order_barrier`."""
        from .hocbf import high_order_barrier

        return high_order_barrier(h, system, relative_degree, alpha_chain, **kwargs)

    # ------------------------------------------------------------------ evaluation

    @property
    def relative_degree(self) -> int:
        """``r``: 1 for an ordinary barrier, ``len(chain) + 1`` for a high-order one."""
        return len(self.chain) + 1

    @property
    def original(self) -> Barrier:
        """The user's ``h``: ``chain[0]`` for a high-order barrier, else ``self``."""
        return self.chain[0] if self.chain else self

    def __call__(self, x: np.ndarray) -> float:
        """``h(x) + offset``."""
        return float(self.h(x)) + self.offset

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """``dh/dx`` at ``x``, shape ``(n,)``."""
        return np.asarray(self.grad(x), dtype=float)

    def values(self, X: np.ndarray) -> np.ndarray:
        """``h`` on many states ``(N, n) -> (N,)``."""
        X = np.asarray(X, dtype=float)
        if self.batch is not None:
            return np.asarray(self.batch(X), dtype=float).reshape(-1) + self.offset
        return np.array([self.h(x) for x in X], dtype=float) + self.offset

    def shifted(self, b: float) -> Barrier:
        """The superset barrier ``h_b = h + b`` (Theorem 2)."""
        if not (np.isfinite(b) and b > 0):
            raise ConfigError(f"superset shift b must be positive, got {b!r}", key="b")
        return Barrier(
            self.h,
            self.grad,
            self.nstates,
            name=f"{self.name}+{b:g}",
            offset=self.offset + float(b),
            batch=self.batch,
            validate=False,
            expression=self.expression,
            chain=self.chain,
            hessian=self.hessian,
        )


def _is_exact_gradient(bar: Barrier) -> bool:
    """True when ``grad`` is the symbolic gradient of an expression ``h`` (nothing to check)."""
    from .expressions import ScalarExpression

    e = bar.h
    return (
        isinstance(e, ScalarExpression)
        and getattr(bar.grad, "__self__", None) is e
        and getattr(bar.grad, "__func__", None) is ScalarExpression.gradient
    )


def superset_constants(alpha: ClassK, b: float) -> tuple[ClassK, float]:
    """``(alpha_b, d_b)`` of Theorem 2: ``alpha_b(r) = alpha(r - b) - alpha(-b)``, ``d_b = -alpha(-b)``."""
    alpha_b = Shifted(alpha, b)
    return alpha_b, -float(alpha(-float(b)))


def lie_derivatives(
    barrier: Barrier, system: ControlAffineSystem, x: np.ndarray
) -> tuple[float, np.ndarray]:
    """``(Lfh(x), Lgh(x))``: ``dh f`` (float) and ``dh g`` (shape ``(m,)``)."""
    dh = barrier.gradient(x)
    return float(dh @ system.f(x)), dh @ system.g(x)


def check_relative_degree(
    barrier: Barrier,
    system: ControlAffineSystem,
    states: np.ndarray | None = None,
    *,
    key: str | None = None,
) -> None:
    """Raise :class:`RelativeDegreeError` when ``Lgh = 0`` at every test state.

    A barrier with ``Lgh = 0`` (relative degree >= 2, e.g. a position limit of a
    mechanical system) gives the CBF-QP a row ``0 u >= -alpha(h) + d - Lfh`` that
    the input cannot influence: the filter is then either inactive or infeasible.
    Build a high-order barrier instead (``relative_degree: 2``).

    Parameters
    ----------
    barrier : Barrier
    system : ControlAffineSystem
        ``nstates`` must equal ``barrier.nstates``.
    states : ndarray, shape (N, n), optional
        Test states (default: the system's test state and seeded states around it).
    key : str, optional
        Error key (e.g. ``"barrier.h"``).
    """
    n = system.nstates
    if barrier.nstates != n:
        raise ShapeError(
            f"barrier {barrier.name!r} has nstates = {barrier.nstates}, expected {n} (the system's)"
        )
    if states is None:
        base = np.zeros(n) if system.test_state is None else np.asarray(system.test_state, float)
        states = probe_states(base, count=8)
    worst = 0.0
    gmax = 0.0
    tested = 0
    with np.errstate(all="ignore"):
        for x in np.atleast_2d(states):
            try:
                dh = barrier.gradient(x)
                gx = np.asarray(system.g(x), dtype=float)
                lg = dh @ gx
            except (ArithmeticError, ValueError, TypeError):
                continue
            if not np.all(np.isfinite(lg)):
                continue
            tested += 1
            gmax = max(gmax, float(np.max(np.abs(gx))) if gx.size else 0.0)
            scale = 1.0 + float(np.linalg.norm(dh)) * float(np.linalg.norm(gx))
            worst = max(worst, float(np.max(np.abs(lg))) / scale)
    if tested and gmax == 0.0:
        raise RelativeDegreeError(
            f"the system has no control authority: g(x) = 0 at all {tested} test states, so "
            f"no input can act on barrier {barrier.name!r}",
            key="system.g" if key is not None and key.startswith("barrier") else key,
        )
    if tested and worst <= 1e-10:
        r = barrier.relative_degree
        if r == 1:
            what = "relative degree >= 2: use relative_degree: 2 (HOCBF)"
        else:
            what = f"relative degree >= {r + 1}: use relative_degree: {r + 1} (HOCBF)"
        raise RelativeDegreeError(
            f"Lgh = dh/dx g(x) is 0 at all {tested} test states for barrier {barrier.name!r} "
            f"(the input cannot act on it): {what}",
            key=key,
        )

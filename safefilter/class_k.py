"""Extended class-K functions: ``alpha``, ``beta`` (extended class-K_inf) and ``iota`` (class-K).

Each function is odd, strictly increasing and zero at zero, so the same objects
serve as extended class-K functions (defined on all of R) and, restricted to
``r >= 0``, as class-K functions.

Examples
--------
>>> from safefilter.class_k import Linear, Cubic
>>> Linear(2.0)(0.5)
1.0
>>> Cubic(1.0).lipschitz(-1.0, 2.0)
12.0
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from .errors import ConfigError

__all__ = [
    "ClassK",
    "Linear",
    "Cubic",
    "OddPower",
    "Asymmetric",
    "Shifted",
    "make_class_k",
    "CLASS_K_TYPES",
]


def _check_gain(gain: Any, name: str) -> float:
    if isinstance(gain, bool) or not isinstance(gain, (int, float, np.floating, np.integer)):
        raise ConfigError(f"{name} gain must be a positive number, got {gain!r}", key="gain")
    g = float(gain)
    if not math.isfinite(g) or g <= 0.0:
        raise ConfigError(f"{name} gain must be a positive finite number, got {gain!r}", key="gain")
    return g


class ClassK(ABC):
    """An extended class-K function ``R -> R``: odd, strictly increasing, ``a(0) = 0``.

    Call it on a float or an array of any shape; the result has the same shape.
    """

    @abstractmethod
    def __call__(self, r: Any) -> Any:
        """Evaluate the function elementwise."""

    @abstractmethod
    def derivative(self, r: Any) -> Any:
        """Derivative ``a'(r)`` elementwise."""

    def inverse(self, y: float) -> float:
        """``a^{-1}(y)``: the ``r`` with ``a(r) = y`` (bisection unless a subclass knows better)."""
        y = float(y)
        if y == 0.0:
            return 0.0
        lo, hi = 0.0, 1.0
        sgn = 1.0 if y > 0 else -1.0
        while sgn * self(sgn * hi) < abs(y):
            hi *= 2.0
            if hi > 1e300:
                return sgn * math.inf
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if sgn * self(sgn * mid) < abs(y):
                lo = mid
            else:
                hi = mid
        return sgn * 0.5 * (lo + hi)

    def lipschitz(self, low: float, high: float) -> float:
        """Lipschitz constant of the function on the interval ``[low, high]``.

        Parameters
        ----------
        low, high : float
            Interval ends, ``low <= high``. Infinite ends are allowed and give
            ``inf`` for superlinear functions.

        Returns
        -------
        float
            ``max |a'(r)|`` over the interval (the functions here are convex on
            ``r >= 0`` and odd, so the maximum is at the end farthest from 0).
        """
        if not low <= high:
            raise ConfigError(f"interval must satisfy low <= high, got [{low}, {high}]")
        far = max(abs(low), abs(high))
        if math.isinf(far):
            return float(self.derivative(1.0)) if self.is_linear else math.inf
        return float(self.derivative(far))

    @property
    def is_linear(self) -> bool:
        """True for ``a r``: then the Lipschitz constant is global."""
        return False

    @abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """The experiment-file form, e.g. ``{"type": "linear", "gain": 1.0}``."""

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.to_dict().items() if k != "type")
        return f"{type(self).__name__}({args})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ClassK) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(tuple(sorted(self.to_dict().items())))


class OddPower(ClassK):
    """``a(r) = gain * sign(r) |r|**power`` with ``power >= 1``.

    For an odd integer power this is ``gain * r**power``; other real powers
    ``>= 1`` are extended oddly, so the function stays extended class-K.

    Parameters
    ----------
    gain : float
        Positive gain.
    power : float
        Exponent ``>= 1`` (1 is linear, 3 is cubic).
    """

    def __init__(self, gain: float = 1.0, power: float = 3.0) -> None:
        self.gain = _check_gain(gain, type(self).__name__)
        if isinstance(power, bool) or not isinstance(power, (int, float, np.integer, np.floating)):
            raise ConfigError(f"power must be a number >= 1, got {power!r}", key="power")
        if not math.isfinite(float(power)) or float(power) < 1.0:
            raise ConfigError(f"power must be a finite number >= 1, got {power!r}", key="power")
        self.power = float(power)

    def __call__(self, r: Any) -> Any:
        if isinstance(r, float):
            return self.gain * math.copysign(abs(r) ** self.power, r)
        r = np.asarray(r, dtype=float)
        out = self.gain * np.sign(r) * np.abs(r) ** self.power
        return float(out) if out.ndim == 0 else out

    def derivative(self, r: Any) -> Any:
        r = np.asarray(r, dtype=float)
        out = self.gain * self.power * np.abs(r) ** (self.power - 1.0)
        return float(out) if out.ndim == 0 else out

    @property
    def is_linear(self) -> bool:
        return self.power == 1.0

    def inverse(self, y: float) -> float:
        y = float(y)
        return math.copysign((abs(y) / self.gain) ** (1.0 / self.power), y)

    def to_dict(self) -> dict[str, Any]:
        return {"type": "power", "gain": self.gain, "power": self.power}


class Linear(OddPower):
    """``a(r) = gain * r``: globally Lipschitz with constant ``gain``."""

    def __init__(self, gain: float = 1.0) -> None:
        super().__init__(gain, 1.0)

    def __call__(self, r: Any) -> Any:
        if isinstance(r, float):
            return self.gain * r
        out = self.gain * np.asarray(r, dtype=float)
        return float(out) if out.ndim == 0 else out

    def derivative(self, r: Any) -> Any:
        r = np.asarray(r, dtype=float)
        out = np.full(r.shape, self.gain)
        return float(out) if out.ndim == 0 else out

    def to_dict(self) -> dict[str, Any]:
        return {"type": "linear", "gain": self.gain}


class Cubic(OddPower):
    """``a(r) = gain * r**3``."""

    def __init__(self, gain: float = 1.0) -> None:
        super().__init__(gain, 3.0)

    def __call__(self, r: Any) -> Any:
        if isinstance(r, float):
            return self.gain * r * r * r
        r = np.asarray(r, dtype=float)
        out = self.gain * r**3
        return float(out) if out.ndim == 0 else out

    def to_dict(self) -> dict[str, Any]:
        return {"type": "cubic", "gain": self.gain}


class Asymmetric(ClassK):
    """Different gains on the two sides of 0: ``a(r) = positive(r)`` for ``r >= 0``, ``negative(r)`` below.

    Still extended class-K (strictly increasing, ``a(0) = 0``) but not odd. It lets
    ``beta >= alpha`` hold on all of R with ``beta != alpha`` (Theorem 1,
    Assumption 4): an odd ``beta`` above an odd ``alpha`` for ``r > 0`` lies below it
    for ``r < 0``, so within one odd family ``beta >= alpha`` forces ``beta = alpha``.
    ``{type: linear, gain: 2.0, gain_negative: 1.0}`` is ``2 r`` above 0 and ``r`` below.

    Parameters
    ----------
    positive, negative : ClassK
        The branches, used on ``r >= 0`` and ``r < 0``; of the same family (linear,
        cubic or power with the same power) when the function comes from a file.

    Examples
    --------
    >>> a = Asymmetric(Linear(2.0), Linear(1.0))
    >>> a(1.0), a(-1.0), a.lipschitz(-1.0, 1.0), a.inverse(-0.5)
    (2.0, -1.0, 2.0, -0.5)
    """

    def __init__(self, positive: ClassK, negative: ClassK) -> None:
        for what, fn in (("positive", positive), ("negative", negative)):
            if not isinstance(fn, ClassK) or isinstance(fn, (Asymmetric, Shifted)):
                raise ConfigError(
                    f"{what} branch must be a linear, cubic or power class-K function, got {fn!r}"
                )
        self.positive = positive
        self.negative = negative

    def __call__(self, r: Any) -> Any:
        if isinstance(r, float):
            return self.positive(r) if r >= 0.0 else self.negative(r)
        r = np.asarray(r, dtype=float)
        out = np.where(
            r >= 0.0, self.positive(np.maximum(r, 0.0)), self.negative(np.minimum(r, 0.0))
        )
        return float(out) if out.ndim == 0 else out

    def derivative(self, r: Any) -> Any:
        """Derivative; at ``r = 0`` the right-hand one (the positive branch's)."""
        r = np.asarray(r, dtype=float)
        out = np.where(
            r >= 0.0,
            self.positive.derivative(np.maximum(r, 0.0)),
            self.negative.derivative(np.minimum(r, 0.0)),
        )
        return float(out) if out.ndim == 0 else out

    def inverse(self, y: float) -> float:
        y = float(y)
        return self.positive.inverse(y) if y >= 0.0 else self.negative.inverse(y)

    def lipschitz(self, low: float, high: float) -> float:
        """Largest Lipschitz constant of the branches over their parts of ``[low, high]``."""
        if not low <= high:
            raise ConfigError(f"interval must satisfy low <= high, got [{low}, {high}]")
        out = 0.0
        if high >= 0.0:
            out = max(out, self.positive.lipschitz(max(low, 0.0), high))
        if low < 0.0:
            out = max(out, self.negative.lipschitz(low, min(high, 0.0)))
        return out

    def to_dict(self) -> dict[str, Any]:
        pos, neg = self.positive.to_dict(), self.negative.to_dict()
        if {k: v for k, v in pos.items() if k != "gain"} == {
            k: v for k, v in neg.items() if k != "gain"
        }:
            return {**pos, "gain_negative": neg["gain"]}
        return {"type": "asymmetric", "positive": pos, "negative": neg}

    def __hash__(self) -> int:
        return hash(("asymmetric", self.positive, self.negative))


class Shifted(ClassK):
    """``a_b(r) = a(r - b) - a(-b)``: the class-K function of the superset barrier (Theorem 2).

    Parameters
    ----------
    base : ClassK
        The original ``alpha``.
    b : float
        The superset shift, ``b > 0``.
    """

    def __init__(self, base: ClassK, b: float) -> None:
        if not (isinstance(b, (int, float)) and math.isfinite(b) and b > 0):
            raise ConfigError(f"superset shift b must be a positive number, got {b!r}", key="b")
        self.base = base
        self.b = float(b)
        self._offset = base(-self.b)

    def __call__(self, r: Any) -> Any:
        if isinstance(r, float):
            return self.base(r - self.b) - self._offset
        return self.base(np.asarray(r, dtype=float) - self.b) - self._offset

    def derivative(self, r: Any) -> Any:
        return self.base.derivative(np.asarray(r, dtype=float) - self.b)

    def lipschitz(self, low: float, high: float) -> float:
        return self.base.lipschitz(low - self.b, high - self.b)

    @property
    def is_linear(self) -> bool:
        return self.base.is_linear

    def to_dict(self) -> dict[str, Any]:
        return {"type": "shifted", "base": self.base.to_dict(), "b": self.b}


CLASS_K_TYPES: dict[str, type[ClassK]] = {"linear": Linear, "cubic": Cubic, "power": OddPower}


def make_class_k(spec: ClassK | dict[str, Any] | float, *, where: str | None = None) -> ClassK:
    """Build a class-K function from its experiment-file form.

    Parameters
    ----------
    spec : ClassK, dict or float
        ``{"type": "linear", "gain": 1.0}``, ``{"type": "cubic", "gain": 2.0}``,
        ``{"type": "power", "gain": 1.0, "power": 5}``; a bare number is a linear gain
        (``make_class_k(1.0)`` is ``Linear(1.0)``). ``gain_negative`` gives the
        branch ``r < 0`` its own gain (:class:`Asymmetric`), e.g.
        ``{"type": "linear", "gain": 2.0, "gain_negative": 1.0}``.
    where : str, optional
        Dotted key path used in error messages.
    """
    if isinstance(spec, ClassK):
        return spec
    try:
        if isinstance(spec, (int, float)) and not isinstance(spec, bool):
            return Linear(spec)
        if not isinstance(spec, dict):
            raise ConfigError(
                f"expected a class-K function like {{type: linear, gain: 1.0}}, got {spec!r}"
            )
        kind = spec.get("type", "linear")
        if kind == "asymmetric":  # the to_dict form of branches from different families
            extra = set(spec) - {"type", "positive", "negative"}
            if extra or "positive" not in spec or "negative" not in spec:
                raise ConfigError(
                    f"type 'asymmetric' takes exactly 'positive' and 'negative', got {sorted(spec)}"
                )
            return Asymmetric(
                make_class_k(spec["positive"], where="positive"),
                make_class_k(spec["negative"], where="negative"),
            )
        if kind not in CLASS_K_TYPES:
            raise ConfigError(
                f"unknown class-K type {kind!r}; choose one of {', '.join(CLASS_K_TYPES)}",
                key="type",
            )
        allowed = {"type", "gain", "gain_negative"} | ({"power"} if kind == "power" else set())
        extra = set(spec) - allowed
        if extra:
            raise ConfigError(
                f"unknown key {sorted(extra)[0]!r} for class-K type {kind!r}; "
                f"allowed: {', '.join(sorted(allowed))}",
                key=sorted(extra)[0],
            )
        args = {k: v for k, v in spec.items() if k not in ("type", "gain_negative")}
        fn = CLASS_K_TYPES[kind](**args)
        if spec.get("gain_negative") is None:
            return fn
        try:
            neg = CLASS_K_TYPES[kind](**{**args, "gain": spec["gain_negative"]})
        except ConfigError as err:
            raise ConfigError(
                err.reason.replace("gain must", "gain_negative must"), key="gain_negative"
            ) from None
        if neg == fn:
            return fn
        return Asymmetric(fn, neg)
    except ConfigError as err:
        if where is None:
            raise
        key = f"{where}.{err.key}" if err.key else where
        raise ConfigError(err.reason, key=key) from None

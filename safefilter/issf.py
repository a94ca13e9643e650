"""Constants of the closed loop's ISSf-BF inequality.

``dh(x) (f(x) + g(x) k(x + e)) >= -alpha(h(x)) + d - iota(|e|)`` (eq. ``sbp``),
``|f(x) + g(x) k(x + e)| <= F`` (Assumption 3 of Theorem 1). The trigger laws
read these constants; the MIET bound is ``tau = iota^{-1}(sigma d) / F``,
which is ``sigma d / (L_iota F)`` for a linear ``iota(s) = L_iota s``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from .class_k import ClassK, Linear, make_class_k
from .errors import ConfigError

__all__ = ["ISSfConstants", "miet_bound"]


def miet_bound(iota: ClassK, sigma: float, d: float, F: float | None) -> float | None:
    """``tau = iota^{-1}(sigma d) / F``: a lower bound on every interevent time (Theorem 1).

    For ``iota(s) = L s`` this is the paper's ``sigma d / (L_iota F)``: the error
    grows no faster than ``F`` and the trigger cannot fire before
    ``iota(|e|) = sigma d``. Returns ``None`` when ``F`` is unknown or ``d <= 0``.
    """
    if F is None or not (d > 0) or not math.isfinite(F) or F <= 0:
        return None
    return float(iota.inverse(sigma * d)) / float(F)


@dataclass
class ISSfConstants:
    """The constants of the ISSf-BF inequality of the closed loop.

    Parameters
    ----------
    alpha : ClassK or list of ClassK
        Extended class-K function of the inequality (one, or one per barrier).
    iota : ClassK or list of ClassK
        Class-K gain of the measurement error (linear: ``L_iota s``).
    d : float or list of float
        Strong margin ``d >= 0`` (eq. ``sbp``); ``d > 0`` is the strong ISSf property.
    F : float, optional
        Bound on ``|f(x) + g(x) k(x + e)|`` over the region of interest.
    sources : dict
        Where each constant came from: ``"given"``, ``"analytic"``, or
        ``"estimated, not certified (N samples)"``; copied into reports.
    """

    alpha: ClassK | Sequence[ClassK] = field(default_factory=lambda: Linear(1.0))
    iota: ClassK | Sequence[ClassK] = field(default_factory=lambda: Linear(1.0))
    d: float | Sequence[float] = 0.0
    F: float | None = None
    sources: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.F is not None:
            if isinstance(self.F, bool) or not isinstance(self.F, (int, float)) or not self.F > 0:
                raise ConfigError(f"F must be a positive number, got {self.F!r}", key="issf.F")
            self.F = float(self.F)
        for name in ("alpha", "iota"):
            val = getattr(self, name)
            if isinstance(val, (list, tuple)):
                setattr(self, name, [make_class_k(v, where=f"issf.{name}") for v in val])
            else:
                setattr(self, name, make_class_k(val, where=f"issf.{name}"))
        ds = self.d if isinstance(self.d, (list, tuple)) else [self.d]
        for v in ds:
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not math.isfinite(v)
                or v < 0
            ):
                raise ConfigError(f"d must be a non-negative number, got {v!r}", key="issf.d")
        for key in ("alpha", "iota", "d", "F"):
            self.sources.setdefault(key, "given")

    def per_barrier(self, nbarriers: int) -> list[tuple[ClassK, ClassK, float]]:
        """``[(alpha_j, iota_j, d_j)]`` for ``j = 1..nbarriers``."""

        def expand(value, name):
            if isinstance(value, list):
                if len(value) != nbarriers:
                    raise ConfigError(
                        f"expected one entry per barrier ({nbarriers}), got {len(value)}",
                        key=f"issf.{name}",
                    )
                return value
            return [value] * nbarriers

        d = self.d if isinstance(self.d, (list, tuple)) else float(self.d)
        return list(
            zip(
                expand(self.alpha, "alpha"),
                expand(self.iota, "iota"),
                [float(v) for v in expand(list(d) if isinstance(d, tuple) else d, "d")],
            )
        )

    def to_dict(self) -> dict:
        """JSON form, with the sources."""

        def enc(v):
            return [x.to_dict() for x in v] if isinstance(v, list) else v.to_dict()

        return {
            "alpha": enc(self.alpha),
            "iota": enc(self.iota),
            "d": self.d,
            "F": self.F,
            "sources": dict(self.sources),
        }

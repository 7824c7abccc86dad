"""Type-1 piecewise-linear membership functions and the IT2 sets they induce under input uncertainty.

IT2 sets (DESIGN §4).  A type-1 membership function ``mu`` and an input
perturbation bound ``delta >= 0`` define the footprint of uncertainty (FOU)::

    upper(v) = max { mu(w) : w in [v - delta, v + delta] }
    lower(v) = min { mu(w) : w in [v - delta, v + delta] }

All type-1 sets here are continuous and piecewise linear, so the extremum over
an interval is attained at one of its two endpoints or at a breakpoint strictly
inside it.  :class:`IT2Set` evaluates exactly those candidates (no sampling).
Every set has the common form ``mu = clip(min(rising edge, falling edge), 0, 1)``
(its ``edges``), which :class:`~shieldkit.synthesis.fuzzy_rulebase.IT2RuleBase`
compiles into flat arrays.  Vectorized over any array shape.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from shieldkit.synthesis.errors import ConfigError

__all__ = ["MembershipFunction", "Tri", "ShoulderLeft", "ShoulderRight", "IT2Set", "edge_mf"]


# --------------------------------------------------------------------------- type-1 sets


class MembershipFunction(Protocol):
    """A continuous piecewise-linear type-1 MF with values in [0, 1].

    ``edges = (a, wa, c, wc)`` means ``mu(v) = clip(min((v - a) / wa, (c - v) / wc), 0, 1)``
    (a rising edge from ``a`` over width ``wa`` and a falling edge ending at ``c``
    over width ``wc``; ``a = -inf`` / ``c = +inf`` for a shoulder).  All sets of a
    rule base are evaluated together through this form.
    """

    @property
    def breakpoints(self) -> tuple[float, ...]: ...

    @property
    def edges(self) -> tuple[float, float, float, float]: ...

    def __call__(self, v: np.ndarray) -> np.ndarray: ...


def edge_mf(v, a, wa, c, wc):
    """``clip(min((v - a) / wa, (c - v) / wc), 0, 1)``; broadcasts over all arguments."""
    return np.maximum(np.minimum(np.minimum((v - a) / wa, (c - v) / wc), 1.0), 0.0)


def _check_increasing(name: str, *values: float) -> None:
    vals = [float(x) for x in values]
    if not all(np.isfinite(vals)):
        raise ConfigError(f"{name}: parameters must be finite, got {vals}")
    if any(b <= a for a, b in zip(vals, vals[1:], strict=False)):
        raise ConfigError(f"{name}: parameters must be strictly increasing, got {vals}")


@dataclass(frozen=True)
class Tri:
    """Triangle: 0 at ``a``, 1 at ``b``, 0 at ``c`` (``a < b < c``), 0 outside."""

    a: float
    b: float
    c: float

    def __post_init__(self) -> None:
        _check_increasing("Tri(a, b, c)", self.a, self.b, self.c)

    @property
    def breakpoints(self) -> tuple[float, ...]:
        return (self.a, self.b, self.c)

    @property
    def edges(self) -> tuple[float, float, float, float]:
        return (self.a, self.b - self.a, self.c, self.c - self.b)

    def __call__(self, v: np.ndarray) -> np.ndarray:
        return edge_mf(np.asarray(v, dtype=float), *self.edges)


@dataclass(frozen=True)
class ShoulderLeft:
    """1 for ``v <= a``, linear down to 0 at ``b`` (``a < b``), 0 beyond."""

    a: float
    b: float

    def __post_init__(self) -> None:
        _check_increasing("ShoulderLeft(a, b)", self.a, self.b)

    @property
    def breakpoints(self) -> tuple[float, ...]:
        return (self.a, self.b)

    @property
    def edges(self) -> tuple[float, float, float, float]:
        return (-np.inf, 1.0, self.b, self.b - self.a)

    def __call__(self, v: np.ndarray) -> np.ndarray:
        return edge_mf(np.asarray(v, dtype=float), *self.edges)


@dataclass(frozen=True)
class ShoulderRight:
    """0 for ``v <= a``, linear up to 1 at ``b`` (``a < b``), 1 beyond."""

    a: float
    b: float

    def __post_init__(self) -> None:
        _check_increasing("ShoulderRight(a, b)", self.a, self.b)

    @property
    def breakpoints(self) -> tuple[float, ...]:
        return (self.a, self.b)

    @property
    def edges(self) -> tuple[float, float, float, float]:
        return (self.a, self.b - self.a, np.inf, 1.0)

    def __call__(self, v: np.ndarray) -> np.ndarray:
        return edge_mf(np.asarray(v, dtype=float), *self.edges)


# --------------------------------------------------------------------------- IT2 sets


@dataclass(frozen=True)
class IT2Set:
    """IT2 set induced by input uncertainty ``+-delta`` on a type-1 MF.

    ``upper``/``lower`` are the exact max/min of ``mf`` over
    ``[v - delta, v + delta]``.  With ``delta = 0`` both equal ``mf``.
    """

    mf: MembershipFunction
    delta: float = 0.0
    _bp_values: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        d = float(self.delta)
        if not np.isfinite(d) or d < 0:
            raise ConfigError(f"IT2Set.delta must be a finite number >= 0, got {self.delta!r}")
        object.__setattr__(self, "delta", d)
        bps = np.asarray(self.mf.breakpoints, dtype=float)
        object.__setattr__(self, "_bp_values", np.asarray(self.mf(bps), dtype=float))

    def _extremum(self, v: np.ndarray, upper: bool) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        if self.delta == 0.0:
            return self.mf(v)
        lo, hi = v - self.delta, v + self.delta
        a, b = self.mf(lo), self.mf(hi)
        out = np.maximum(a, b) if upper else np.minimum(a, b)
        pick = np.maximum if upper else np.minimum
        for p, mp in zip(self.mf.breakpoints, self._bp_values, strict=True):
            inside = (lo < p) & (p < hi)
            out = np.where(inside, pick(out, mp), out)
        return out

    def upper(self, v: np.ndarray) -> np.ndarray:
        """Upper MF: max of ``mf`` over ``[v - delta, v + delta]``."""
        return self._extremum(v, upper=True)

    def lower(self, v: np.ndarray) -> np.ndarray:
        """Lower MF: min of ``mf`` over ``[v - delta, v + delta]``."""
        return self._extremum(v, upper=False)

    def bounds(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(lower(v), upper(v))``."""
        return self.lower(v), self.upper(v)

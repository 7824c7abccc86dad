"""Interval type-2 (IT2) fuzzy sets from input uncertainty, and type reduction.

Everything here is numpy and vectorized over a leading batch axis.

IT2 sets (DESIGN §4).  A type-1 membership function ``mu`` and an input
perturbation bound ``delta >= 0`` define the footprint of uncertainty (FOU)::

    upper(v) = max { mu(w) : w in [v - delta, v + delta] }
    lower(v) = min { mu(w) : w in [v - delta, v + delta] }

All type-1 sets here are continuous and piecewise linear, so the extremum over
an interval is attained at one of its two endpoints or at a breakpoint strictly
inside it.  :class:`IT2Set` evaluates exactly those candidates (no sampling).

Rule firing uses the **product t-norm**: for a rule with antecedent sets
``A_1 .. A_d`` the firing interval is
``[prod_j lower_j(x_j), prod_j upper_j(x_j)]`` (the product is monotone in
each factor, so this is the exact range of the type-1 firing over the FOU).

Type reduction of a system with crisp consequents ``y_k`` and firing intervals
``[f_lower_k, f_upper_k]`` (arrays ``(N, R)``):

* :func:`exact_interval` -- the exact centroid interval ``[y_l, y_r]`` that the
  Karnik-Mendel (KM) and Enhanced KM (EKM) iterations converge to.  It is not
  an iteration: it sorts the consequents and evaluates all ``R + 1`` switch
  points, taking the min (``y_l``) and max (``y_r``).  That is exact because
  every switch-point configuration is a feasible weighted average and the
  optimum is attained at one of them; it is ``O(N R log R)`` and vectorizes.
* :func:`nie_tan` -- the Nie-Tan closed form
  ``sum y_k (f_lower_k + f_upper_k) / sum (f_lower_k + f_upper_k)``.
* :func:`sampled_output` -- the paper's approximation: the mean type-1 output
  over ``n_samples = 20`` inputs perturbed uniformly within ``+-delta``.

**Zero firing.**  If every rule's upper firing is 0 for a sample (the input is
outside every support), the interval is ``[0, 0]`` and every crisp output is 0;
no NaN or warning is produced.  In :func:`sampled_output`, perturbed inputs that
fire no rule are left out of the mean; if none of the ``n_samples`` fires but
the IT2 interval is non-empty, the Nie-Tan value is returned instead, so the
output always stays inside ``[y_l, y_r]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from shieldkit.synthesis.errors import ConfigError

__all__ = [
    "MembershipFunction",
    "Tri",
    "ShoulderLeft",
    "ShoulderRight",
    "IT2Set",
    "exact_interval",
    "nie_tan",
    "weighted_average",
    "sampled_offsets",
    "sampled_output",
    "IT2RuleBase",
    "TypeReduction",
]

TypeReduction = Literal["nie-tan", "exact", "sampled"]


# --------------------------------------------------------------------------- type-1 sets


class MembershipFunction(Protocol):
    """A continuous piecewise-linear type-1 MF with values in [0, 1]."""

    @property
    def breakpoints(self) -> tuple[float, ...]: ...

    def __call__(self, v: np.ndarray) -> np.ndarray: ...


def _check_increasing(name: str, *values: float) -> None:
    vals = [float(x) for x in values]
    if not all(np.isfinite(vals)):
        raise ConfigError(f"{name}: parameters must be finite, got {vals}")
    if any(b <= a for a, b in zip(vals, vals[1:])):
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

    def __call__(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        rise = (v - self.a) / (self.b - self.a)
        fall = (self.c - v) / (self.c - self.b)
        return np.clip(np.minimum(rise, fall), 0.0, 1.0)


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

    def __call__(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        return np.clip((self.b - v) / (self.b - self.a), 0.0, 1.0)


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

    def __call__(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        return np.clip((v - self.a) / (self.b - self.a), 0.0, 1.0)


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
        for p, mp in zip(self.mf.breakpoints, self._bp_values):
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


# --------------------------------------------------------------------------- type reduction


def _prep(f_lower, f_upper, y):
    fl = np.asarray(f_lower, dtype=float)
    fu = np.asarray(f_upper, dtype=float)
    if fl.shape != fu.shape or fl.ndim == 0:
        raise ValueError(f"f_lower {fl.shape} and f_upper {fu.shape} must have equal shape (..., R)")
    yy = np.broadcast_to(np.asarray(y, dtype=float), fl.shape)
    return fl, fu, yy


def exact_interval(
    f_lower: np.ndarray, f_upper: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact centroid interval ``(y_l, y_r)`` of crisp consequents ``y``.

    Args:
        f_lower, f_upper: firing intervals, shape ``(..., R)``, ``0 <= f_lower <= f_upper``.
        y: rule consequents, shape ``(R,)`` or broadcastable to ``(..., R)``.

    Returns:
        ``y_l, y_r`` of shape ``(...)``: the min and max of
        ``sum f_k y_k / sum f_k`` over ``f_k in [f_lower_k, f_upper_k]`` -- the
        values KM/EKM converge to.  Computed by enumerating all ``R + 1`` switch
        points of the sorted consequents (exact, vectorized).  Where every upper
        firing is 0 both are 0.
    """
    fl, fu, yy = _prep(f_lower, f_upper, y)
    order = np.argsort(yy, axis=-1, kind="stable")
    ys = np.take_along_axis(yy, order, axis=-1)
    ls = np.take_along_axis(fl, order, axis=-1)
    us = np.take_along_axis(fu, order, axis=-1)
    pad = [(0, 0)] * (ys.ndim - 1) + [(1, 0)]

    def prefix(a):  # sum over i < k, k = 0..R
        return np.pad(np.cumsum(a, axis=-1), pad)

    def suffix(a):  # sum over i >= k, k = 0..R (computed directly: no cancellation)
        return np.pad(np.cumsum(a[..., ::-1], axis=-1), pad)[..., ::-1]

    yl_, yu_ = ys * ls, ys * us
    # y_l: upper weights on the smallest consequents, lower on the rest.
    num_l, den_l = prefix(yu_) + suffix(yl_), prefix(us) + suffix(ls)
    # y_r: lower weights on the smallest consequents, upper on the rest.
    num_r, den_r = prefix(yl_) + suffix(yu_), prefix(ls) + suffix(us)
    with np.errstate(divide="ignore", invalid="ignore"):
        cand_l = np.where(den_l > 0, num_l / den_l, np.inf)
        cand_r = np.where(den_r > 0, num_r / den_r, -np.inf)
    y_l, y_r = cand_l.min(axis=-1), cand_r.max(axis=-1)
    fired = fu.sum(axis=-1) > 0
    return np.where(fired, y_l, 0.0), np.where(fired, y_r, 0.0)


def weighted_average(f: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Type-1 output ``sum f_k y_k / sum f_k`` over the last axis; 0 where ``sum f = 0``."""
    f = np.asarray(f, dtype=float)
    y = np.asarray(y, dtype=float)
    den = f.sum(axis=-1)
    num = (f * y).sum(axis=-1)
    safe = np.where(den > 0, den, 1.0)
    return np.where(den > 0, num / safe, 0.0)


def nie_tan(f_lower: np.ndarray, f_upper: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Nie-Tan closed form ``sum y (f_l + f_u) / sum (f_l + f_u)``; 0 where nothing fires."""
    fl, fu, yy = _prep(f_lower, f_upper, y)
    return weighted_average(fl + fu, yy)


def sampled_offsets(
    delta: Sequence[float] | np.ndarray,
    n_samples: int = 20,
    rng: np.random.Generator | int | None = 0,
    batch: int | None = None,
    antithetic: bool = False,
) -> np.ndarray:
    """Input perturbations, each uniform in ``[-delta, delta]``.

    Shape ``(n_samples, d)``, or ``(batch, n_samples, d)`` if ``batch`` is given.
    ``rng`` is a Generator (consumed) or a seed (deterministic).  With
    ``antithetic=True`` half the offsets are drawn and the other half are their
    negatives (for odd ``n_samples`` the last draw is left unpaired), so the
    offsets have mean zero: a fixed set of offsets then adds no systematic bias.
    """
    n = int(n_samples)
    if n < 1:
        raise ConfigError(f"n_samples must be >= 1, got {n_samples}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    d = np.asarray(delta, dtype=float).reshape(-1)
    lead = () if batch is None else (int(batch),)
    if not antithetic:
        return gen.uniform(-1.0, 1.0, size=lead + (n, d.size)) * d
    half = gen.uniform(-1.0, 1.0, size=lead + ((n + 1) // 2, d.size))
    both = np.concatenate([half, -half[..., : n // 2, :]], axis=-2)
    return both * d


# --------------------------------------------------------------------------- rule base


@dataclass(frozen=True, eq=False)
class IT2RuleBase:
    """A zero-order (crisp-consequent) IT2 fuzzy system, product t-norm.

    Args:
        sets: for each input variable, its tuple of type-1 MFs.
        antecedents: ``(R, d)`` ints; rule ``k`` uses ``sets[j][antecedents[k, j]]``.
        consequents: ``(R,)`` crisp outputs ``y_k``.
        delta: ``(d,)`` input perturbation bounds (``0`` gives a type-1 system).
    """

    sets: tuple[tuple[MembershipFunction, ...], ...]
    antecedents: np.ndarray
    consequents: np.ndarray
    delta: np.ndarray
    _it2: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        sets = tuple(tuple(s) for s in self.sets)
        ante = np.asarray(self.antecedents, dtype=np.intp)
        cons = np.asarray(self.consequents, dtype=float).reshape(-1)
        delta = np.asarray(self.delta, dtype=float).reshape(-1)
        d = len(sets)
        if ante.ndim != 2 or ante.shape[1] != d:
            raise ConfigError(f"antecedents must have shape (R, {d}), got {ante.shape}")
        if cons.shape != (ante.shape[0],):
            raise ConfigError(
                f"consequents must have shape ({ante.shape[0]},), got {np.shape(self.consequents)}"
            )
        if not np.all(np.isfinite(cons)):
            raise ConfigError("consequents must be finite")
        if delta.shape != (d,):
            raise ConfigError(f"delta must have shape ({d},), got {delta.shape}")
        for j in range(d):
            if ante.shape[0] and (ante[:, j].min() < 0 or ante[:, j].max() >= len(sets[j])):
                raise ConfigError(f"antecedents[:, {j}] must index sets[{j}] (0..{len(sets[j]) - 1})")
        it2 = tuple(tuple(IT2Set(mf, float(delta[j])) for mf in sets[j]) for j in range(d))
        for name, value in (("sets", sets), ("antecedents", ante), ("consequents", cons),
                            ("delta", delta), ("_it2", it2)):
            object.__setattr__(self, name, value)
        for a in (ante, cons, delta):
            a.setflags(write=False)

    @property
    def n_inputs(self) -> int:
        return len(self.sets)

    @property
    def n_rules(self) -> int:
        return int(self.antecedents.shape[0])

    def _as_batch(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.n_inputs:
            raise ValueError(f"inputs must have shape (N, {self.n_inputs}), got {x.shape}")
        return x

    def firing(self, x: np.ndarray) -> np.ndarray:
        """Type-1 firing (no uncertainty), ``(N, R)``."""
        x = self._as_batch(x)
        f = np.ones((x.shape[0], self.n_rules))
        for j, sets in enumerate(self.sets):
            mu = np.stack([mf(x[:, j]) for mf in sets], axis=-1)
            f = f * mu[:, self.antecedents[:, j]]
        return f

    def firing_interval(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """IT2 firing interval ``(f_lower, f_upper)``, each ``(N, R)``."""
        x = self._as_batch(x)
        fl = np.ones((x.shape[0], self.n_rules))
        fu = np.ones_like(fl)
        for j, sets in enumerate(self._it2):
            lo = np.stack([s.lower(x[:, j]) for s in sets], axis=-1)
            up = np.stack([s.upper(x[:, j]) for s in sets], axis=-1)
            idx = self.antecedents[:, j]
            fl = fl * lo[:, idx]
            fu = fu * up[:, idx]
        return fl, fu

    def interval(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact type-reduced interval ``(y_l, y_r)``, each ``(N,)``."""
        return exact_interval(*self.firing_interval(x), self.consequents)

    def type1_output(self, x: np.ndarray) -> np.ndarray:
        """Output of the underlying type-1 system (``delta`` ignored), ``(N,)``."""
        return weighted_average(self.firing(x), self.consequents)

    def output(
        self,
        x: np.ndarray,
        method: TypeReduction = "nie-tan",
        *,
        n_samples: int = 20,
        rng: np.random.Generator | int | None = 0,
        offsets: np.ndarray | None = None,
    ) -> np.ndarray:
        """Crisp output ``(N,)``.

        ``method``: ``"nie-tan"``; ``"exact"`` (centre ``(y_l + y_r) / 2`` of the
        exact KM/EKM interval); ``"sampled"`` (see :func:`sampled_output`).
        """
        if method == "nie-tan":
            return nie_tan(*self.firing_interval(x), self.consequents)
        if method == "exact":
            y_l, y_r = self.interval(x)
            return 0.5 * (y_l + y_r)
        if method == "sampled":
            return sampled_output(self, x, n_samples=n_samples, rng=rng, offsets=offsets)
        raise ConfigError(f"type reduction method must be 'nie-tan', 'exact' or 'sampled', got {method!r}")


def sampled_output(
    rulebase: IT2RuleBase,
    x: np.ndarray,
    *,
    n_samples: int = 20,
    rng: np.random.Generator | int | None = 0,
    offsets: np.ndarray | None = None,
    shared: bool = True,
) -> np.ndarray:
    """The paper's approximation: mean type-1 output over perturbed inputs.

    Each input ``x`` (``(N, d)``) is perturbed by ``n_samples`` offsets drawn
    uniformly in ``[-delta, delta]`` (per input variable), the type-1 system is
    evaluated at each perturbed input, and the outputs are averaged.

    Args:
        offsets: explicit offsets ``(n, d)`` (shared by the batch) or ``(N, n, d)``;
            if given, ``rng``/``n_samples`` are ignored.
        rng: Generator (consumed) or seed; the result is deterministic given it.
        shared: if True (default) one set of ``n_samples`` offsets is drawn and
            used for every row (common random numbers: the output is then a
            deterministic function of ``x``, and a batch equals its rows one by
            one); if False, every row draws its own.

    Perturbed inputs that fire no rule are left out of the mean; rows where none
    fires fall back to Nie-Tan (0 if nothing fires in the FOU at all).  The result
    lies in ``[y_l, y_r]``: every perturbed input stays in the FOU, so its type-1
    firing lies in the firing interval.
    """
    x = rulebase._as_batch(x)
    n, d = x.shape
    if offsets is None:
        offsets = sampled_offsets(rulebase.delta, n_samples, rng, batch=None if shared else n)
    off = np.asarray(offsets, dtype=float)
    if off.ndim == 2:
        off = np.broadcast_to(off, (n,) + off.shape)
    if off.ndim != 3 or off.shape[0] != n or off.shape[2] != d:
        raise ValueError(f"offsets must have shape (n, {d}) or ({n}, n, {d}), got {np.shape(offsets)}")
    if np.any(np.abs(off) > rulebase.delta + 1e-15):
        raise ValueError("offsets must lie within [-delta, delta]")
    m = off.shape[1]
    xp = (x[:, None, :] + off).reshape(n * m, d)
    f = rulebase.firing(xp).reshape(n, m, rulebase.n_rules)
    den = f.sum(axis=-1)
    num = (f * rulebase.consequents).sum(axis=-1)
    fired = den > 0
    count = fired.sum(axis=-1)
    vals = np.where(fired, num / np.where(fired, den, 1.0), 0.0)
    mean = vals.sum(axis=-1) / np.maximum(count, 1)
    if np.all(count > 0):
        return mean
    fallback = nie_tan(*rulebase.firing_interval(x), rulebase.consequents)
    return np.where(count > 0, mean, fallback)

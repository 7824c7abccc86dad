"""Interval type-2 (IT2) fuzzy sets from input uncertainty, and type reduction.

Everything here is numpy and vectorized over a leading batch axis.

IT2 sets (DESIGN §4).  A type-1 membership function ``mu`` and an input
perturbation bound ``delta >= 0`` define the footprint of uncertainty (FOU)::

    upper(v) = max { mu(w) : w in [v - delta, v + delta] }
    lower(v) = min { mu(w) : w in [v - delta, v + delta] }

All type-1 sets here are continuous and piecewise linear, so the extremum over
an interval is attained at one of its two endpoints or at a breakpoint strictly
inside it.  :class:`IT2Set` evaluates exactly those candidates (no sampling).
:class:`IT2RuleBase` compiles all its sets into flat arrays and uses the same
rule specialised to ``mu = clip(min(rising edge, falling edge), 0, 1)``: the
min is at an endpoint and the max at an endpoint or at the peak (tested equal
to :class:`IT2Set`).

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

**Layout and speed.**  Batches are processed rules-major (``(R, N)``
internally, in chunks of ``IT2RuleBase.CHUNK`` rows); the public API is batch
first.  :meth:`IT2RuleBase.output_one` is a plain-float path for one input
(same mathematics, used by the teacher for a single state).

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


def _edge_mf(v, a, wa, c, wc):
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
        return _edge_mf(np.asarray(v, dtype=float), *self.edges)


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
        return _edge_mf(np.asarray(v, dtype=float), *self.edges)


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
        return _edge_mf(np.asarray(v, dtype=float), *self.edges)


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


# --------------------------------------------------------------------------- type reduction


# Internally the rule axis comes first ("rules-major", arrays (R, N)): cumulative
# sums and reductions over a short rule axis then run as whole-row numpy ops over
# the batch, which is much faster than reducing a short last axis N times.


def _rules_major(f_lower, f_upper):
    fl = np.asarray(f_lower, dtype=float)
    fu = np.asarray(f_upper, dtype=float)
    if fl.shape != fu.shape or fl.ndim == 0:
        raise ValueError(f"f_lower {fl.shape} and f_upper {fu.shape} must have equal shape (..., R)")
    return np.moveaxis(fl, -1, 0), np.moveaxis(fu, -1, 0)


def _y_rules_major(y, shape):
    """Consequents as (R,) if shared by the batch, else (R, ...) for per-sample ones."""
    y = np.asarray(y, dtype=float)
    if y.ndim <= 1:
        return np.broadcast_to(y, shape[:1])
    return np.moveaxis(np.broadcast_to(y, shape[1:] + shape[:1]), -1, 0)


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
    fl, fu = _rules_major(f_lower, f_upper)
    return _interval_rm(fl, fu, _y_rules_major(y, fl.shape))


def _interval_rm(fl, fu, y):
    """:func:`exact_interval` on rules-major arrays ``(R, ...)``; ``y`` is (R,) or (R, ...)."""
    if y.ndim == 1:  # shared consequents: one sort for the whole batch
        order = np.argsort(y, kind="stable")
        return _sorted_interval_rm(fl[order], fu[order], y[order])
    order = np.argsort(y, axis=0, kind="stable")
    return _sorted_interval_rm(np.take_along_axis(fl, order, 0), np.take_along_axis(fu, order, 0),
                               np.take_along_axis(y, order, 0))


def _sorted_interval_rm(ls, us, ys):
    """Exact interval for rules-major firing ``(R, ...)`` with consequents sorted ascending."""
    r = ls.shape[0]
    if ys.ndim == 1:
        ys = ys.reshape((r,) + (1,) * (ls.ndim - 1))
    # a[:, i] = (y*lower, y*upper, lower, upper) of rule i
    a = np.empty((4,) + ls.shape)
    np.multiply(ys, ls, out=a[0])
    np.multiply(ys, us, out=a[1])
    a[2] = ls
    a[3] = us
    # pre[:, k] = sum over i < k, suf[:, k] = sum over i >= k, for switch points k = 0..R.
    # Suffixes are summed directly (not total - prefix), so an empty or all-zero sum is
    # exactly 0.  Explicit loops over the short rule axis beat np.cumsum along axis 1.
    pre = np.empty((4, r + 1) + ls.shape[1:])
    suf = np.empty_like(pre)
    pre[:, 0] = 0.0
    suf[:, r] = 0.0
    for k in range(r):
        np.add(pre[:, k], a[:, k], out=pre[:, k + 1])
    for k in range(r - 1, -1, -1):
        np.add(suf[:, k + 1], a[:, k], out=suf[:, k])
    # y_l: upper weights on the smallest consequents, lower on the rest; y_r: the opposite.
    den_l = pre[3] + suf[2]
    den_r = pre[2] + suf[3]
    # candidates with a zero denominator are excluded (+inf for the min, -inf for the max)
    cand_l = np.divide(pre[1] + suf[0], den_l, out=np.full(den_l.shape, np.inf), where=den_l > 0)
    cand_r = np.divide(pre[0] + suf[1], den_r, out=np.full(den_r.shape, -np.inf), where=den_r > 0)
    fired = suf[3, 0] > 0
    return np.where(fired, cand_l.min(axis=0), 0.0), np.where(fired, cand_r.max(axis=0), 0.0)


def _wavg_rm(w, y):
    """Weighted average over the leading rule axis; 0 where the weights sum to 0."""
    den = w.sum(axis=0)
    if y.ndim == 1:
        num = np.tensordot(y, w, axes=(0, 0))
    else:
        num = (y * w).sum(axis=0)
    return np.divide(num, den, out=np.zeros(den.shape), where=den > 0)


def weighted_average(f: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Type-1 output ``sum f_k y_k / sum f_k`` over the last axis; 0 where ``sum f = 0``."""
    f = np.moveaxis(np.asarray(f, dtype=float), -1, 0)
    return _wavg_rm(f, _y_rules_major(y, f.shape))


def nie_tan(f_lower: np.ndarray, f_upper: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Nie-Tan closed form ``sum y (f_l + f_u) / sum (f_l + f_u)``; 0 where nothing fires."""
    fl, fu = _rules_major(f_lower, f_upper)
    return _wavg_rm(fl + fu, _y_rules_major(y, fl.shape))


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
    _c: dict = field(init=False, repr=False, compare=False)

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
        # Compile every (input, set) pair into flat arrays, so all memberships of a
        # batch are evaluated with a handful of numpy calls (K = total number of sets).
        flat = [(j, mf) for j in range(d) for mf in sets[j]]
        offsets = np.cumsum([0] + [len(sv) for sv in sets])[:-1]
        edges = np.array([mf.edges for _, mf in flat], dtype=float).reshape(-1, 4).T  # (4, K)
        compiled = {
            "input": np.array([j for j, _ in flat], dtype=np.intp),
            "edges": tuple(e[:, None] for e in edges),  # (K, 1) columns
            "delta": (delta[[j for j, _ in flat]] if flat else np.zeros(0))[:, None],
            "rule_sets": (ante + offsets[None, :]).T.copy(),  # (d, R) flat set index per input
            "order": np.argsort(cons, kind="stable"),  # consequents sorted once, for "exact"
        }
        compiled["sorted_y"] = cons[compiled["order"]]
        compiled["sorted_rule_sets"] = compiled["rule_sets"][:, compiled["order"]]
        # peak of g = where the two edges cross (Tri: its centre b, value 1); none for shoulders
        peak = np.full(len(flat), np.nan)
        peak_val = np.zeros(len(flat))
        for k, (_, mf) in enumerate(flat):
            a_, wa_, c_, wc_ = mf.edges
            if isinstance(mf, Tri):
                peak[k], peak_val[k] = mf.b, 1.0
            elif np.isfinite(a_) and np.isfinite(c_):
                peak[k] = (a_ * wc_ + c_ * wa_) / (wa_ + wc_)
                peak_val[k] = float(mf(np.array(peak[k])))
        compiled["peak"] = peak[:, None]
        compiled["peak_val"] = peak_val[:, None]
        compiled["has_peak"] = bool(np.isfinite(peak).any())
        # plain-float tables for the single-input path (output_one)
        compiled["py_sets"] = [
            (j, float(e[0]), float(e[1]), float(e[2]), float(e[3]), float(delta[j]),
             float(pk), float(pv))
            for (j, _), e, pk, pv in zip(flat, edges.T, peak, peak_val, strict=True)
        ]
        compiled["py_sorted_rules"] = [tuple(int(i) for i in col)
                                       for col in compiled["sorted_rule_sets"].T]
        compiled["py_sorted_y"] = [float(v) for v in compiled["sorted_y"]]
        for name, value in (("sets", sets), ("antecedents", ante), ("consequents", cons),
                            ("delta", delta), ("_c", compiled)):
            object.__setattr__(self, name, value)
        for a in (ante, cons, delta):
            a.setflags(write=False)

    #: rows per chunk in batched inference
    CHUNK = 2048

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

    # ---- rules-major internals: memberships (K, N), firing (R, N)

    def _values_rm(self, x: np.ndarray) -> np.ndarray:
        return x.T[self._c["input"]]  # (K, N): the input value each set sees

    def _mu_rm(self, x):
        return _edge_mf(self._values_rm(x), *self._c["edges"])

    def _bounds_rm(self, x):
        # Each set is mu = clip(g, 0, 1) with g = min(rising line, falling line) concave,
        # so over an interval [lo, hi]: the min of mu is at an endpoint, and the max is at
        # an endpoint unless g's peak (Tri: its centre) lies inside, where it is clip(g(peak)).
        # This is the breakpoint rule of IT2Set specialised to this family.
        c = self._c
        v = self._values_rm(x)
        d = c["delta"]
        lo, hi = v - d, v + d
        m = _edge_mf(np.stack((lo, hi)), *c["edges"])  # (2, K, N)
        lower, upper = np.minimum(m[0], m[1]), np.maximum(m[0], m[1])
        if c["has_peak"]:
            pk = c["peak"]  # (K, 1); NaN for shoulders: never inside
            upper = np.where((lo < pk) & (pk < hi), c["peak_val"], upper)
        return lower, upper

    def _fire_rm(self, mu, sorted_rules: bool = False):
        rs = self._c["sorted_rule_sets" if sorted_rules else "rule_sets"]
        f = mu[rs[0]]
        for j in range(1, rs.shape[0]):
            f = f * mu[rs[j]]
        return f

    def _firing_interval_rm(self, x):
        lower, upper = self._bounds_rm(x)
        return self._fire_rm(lower), self._fire_rm(upper)

    # ---- public API, batch first

    def memberships(self, x: np.ndarray) -> np.ndarray:
        """Type-1 memberships of every set, ``(N, K)`` (sets of input 0 first, ...)."""
        return self._mu_rm(self._as_batch(x)).T

    def membership_bounds(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """IT2 ``(lower, upper)`` memberships of every set, each ``(N, K)``.

        Exact: the extremum of each set over ``[v - delta, v + delta]`` is taken over
        the two endpoints and every breakpoint strictly inside (as in :class:`IT2Set`).
        """
        lower, upper = self._bounds_rm(self._as_batch(x))
        return lower.T, upper.T

    def firing(self, x: np.ndarray) -> np.ndarray:
        """Type-1 firing (no uncertainty), product t-norm, ``(N, R)``."""
        return self._fire_rm(self._mu_rm(self._as_batch(x))).T

    def firing_interval(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """IT2 firing interval ``(f_lower, f_upper)``, product t-norm, each ``(N, R)``."""
        fl, fu = self._firing_interval_rm(self._as_batch(x))
        return fl.T, fu.T

    def _interval_chunk(self, x):
        lower, upper = self._bounds_rm(x)
        # rules fired directly in consequent order: no per-call sort
        fl, fu = self._fire_rm(lower, True), self._fire_rm(upper, True)
        return _sorted_interval_rm(fl, fu, self._c["sorted_y"])

    def interval(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact type-reduced interval ``(y_l, y_r)``, each ``(N,)``.

        Large batches are processed in chunks of ``CHUNK`` rows (the temporaries
        then stay in cache; about 3x faster at 10 000 rows)."""
        x = self._as_batch(x)
        if x.shape[0] <= self.CHUNK:
            return self._interval_chunk(x)
        parts = [self._interval_chunk(x[i : i + self.CHUNK]) for i in range(0, x.shape[0], self.CHUNK)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def type1_output(self, x: np.ndarray) -> np.ndarray:
        """Output of the underlying type-1 system (``delta`` ignored), ``(N,)``."""
        return _wavg_rm(self._fire_rm(self._mu_rm(self._as_batch(x))), self.consequents)

    def output_one(self, x: Sequence[float], method: TypeReduction = "nie-tan") -> float:
        """Crisp output for one input vector ``(d,)``, as a float.

        Same mathematics as :meth:`output` (``"nie-tan"`` or ``"exact"``), written
        with Python floats: for a single decision this avoids numpy's per-call
        overhead.  Agrees with the batched path to rounding (tested to 1e-12).
        """
        if method not in ("nie-tan", "exact"):
            if method == "sampled":
                return float(self.output(np.asarray(x, dtype=float)[None, :], "sampled")[0])
            raise ConfigError(
                f"type reduction method must be 'nie-tan', 'exact' or 'sampled', got {method!r}")
        c = self._c
        if len(x) != self.n_inputs:
            raise ValueError(f"input must have {self.n_inputs} values, got {len(x)}")
        xs = [float(v) for v in x]
        lows, ups = [], []
        for j, a, wa, cc, wc, d, pk, pv in c["py_sets"]:
            v = xs[j]
            lo, hi = v - d, v + d
            m1 = max(min(min((lo - a) / wa, (cc - lo) / wc), 1.0), 0.0)
            m2 = max(min(min((hi - a) / wa, (cc - hi) / wc), 1.0), 0.0)
            low, up = (m1, m2) if m1 <= m2 else (m2, m1)
            if lo < pk < hi:  # False for NaN (shoulders)
                up = pv
            lows.append(low)
            ups.append(up)
        fl, fu = [], []
        for sets in c["py_sorted_rules"]:
            lo_, up_ = 1.0, 1.0
            for k in sets:
                lo_ *= lows[k]
                up_ *= ups[k]
            fl.append(lo_)
            fu.append(up_)
        ys = c["py_sorted_y"]
        if method == "nie-tan":
            den = sum(fl) + sum(fu)
            return sum(y * (a + b) for y, a, b in zip(ys, fl, fu, strict=True)) / den if den > 0 else 0.0
        if sum(fu) <= 0:
            return 0.0
        r = len(ys)
        # suffix sums over i >= k of y*lower, y*upper, lower, upper (direct sums)
        s_yl, s_yu, s_l, s_u = [0.0] * (r + 1), [0.0] * (r + 1), [0.0] * (r + 1), [0.0] * (r + 1)
        for i in range(r - 1, -1, -1):
            s_yl[i] = s_yl[i + 1] + ys[i] * fl[i]
            s_yu[i] = s_yu[i + 1] + ys[i] * fu[i]
            s_l[i] = s_l[i + 1] + fl[i]
            s_u[i] = s_u[i + 1] + fu[i]
        y_l, y_r = np.inf, -np.inf
        p_yl = p_yu = p_l = p_u = 0.0  # prefix sums over i < k
        for k in range(r + 1):
            den_l, den_r = p_u + s_l[k], p_l + s_u[k]
            if den_l > 0:
                y_l = min(y_l, (p_yu + s_yl[k]) / den_l)
            if den_r > 0:
                y_r = max(y_r, (p_yl + s_yu[k]) / den_r)
            if k < r:
                p_yl += ys[k] * fl[k]
                p_yu += ys[k] * fu[k]
                p_l += fl[k]
                p_u += fu[k]
        return 0.5 * (y_l + y_r)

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
            x = self._as_batch(x)
            out = np.empty(x.shape[0])
            for i in range(0, x.shape[0], self.CHUNK):
                fl, fu = self._firing_interval_rm(x[i : i + self.CHUNK])
                out[i : i + self.CHUNK] = _wavg_rm(fl + fu, self.consequents)
            return out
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
            one); if False, every row draws its own.  Note that a fixed set of
            offsets whose mean is not zero shifts the whole controller by that
            mean (for the cart-pole teacher, seed 0 gives a 0.01 rad bias, enough to drive
            the cart off the track); pass antithetic offsets from
            :func:`sampled_offsets` (``antithetic=True``), as the teacher does.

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
    f = rulebase._fire_rm(rulebase._mu_rm(xp)).reshape(rulebase.n_rules, n, m)
    den = f.sum(axis=0)
    fired = den > 0
    vals = _wavg_rm(f, rulebase.consequents)  # (n, m), 0 where nothing fires
    count = fired.sum(axis=-1)
    mean = vals.sum(axis=-1) / np.maximum(count, 1)
    if np.all(count > 0):
        return mean
    fallback = nie_tan(*rulebase.firing_interval(x), rulebase.consequents)
    return np.where(count > 0, mean, fallback)

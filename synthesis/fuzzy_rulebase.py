"""A zero-order IT2 fuzzy rule base: compiled memberships, product-t-norm firing intervals, inference.

Rule firing uses the **product t-norm**: for a rule with antecedent sets
``A_1 .. A_d`` the firing interval is
``[prod_j lower_j(x_j), prod_j upper_j(x_j)]`` (the product is monotone in
each factor, so this is the exact range of the type-1 firing over the FOU).
:class:`IT2RuleBase` compiles all its sets into flat arrays and uses the
breakpoint rule of :class:`~shieldkit.synthesis.fuzzy_sets.IT2Set` specialised to
``mu = clip(min(rising edge, falling edge), 0, 1)``: the min is at an endpoint and
the max at an endpoint or at the peak (tested equal to :class:`IT2Set`).  The
crisp output goes through :mod:`shieldkit.synthesis.type_reduction`.

**Layout and speed.**  Batches are processed rules-major (``(R, N)``
internally, in chunks of ``IT2RuleBase.CHUNK`` rows); the public API is batch
first.  :meth:`IT2RuleBase.output_one` is a plain-float path for one input
(same mathematics, used by the teacher for a single state).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.fuzzy_sets import MembershipFunction, Tri, edge_mf
from shieldkit.synthesis.type_reduction import (
    TypeReduction,
    sampled_output,
    sorted_interval_rm,
    wavg_rm,
)

__all__ = ["IT2RuleBase"]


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
        return edge_mf(self._values_rm(x), *self._c["edges"])

    def _bounds_rm(self, x):
        # Each set is mu = clip(g, 0, 1) with g = min(rising line, falling line) concave,
        # so over an interval [lo, hi]: the min of mu is at an endpoint, and the max is at
        # an endpoint unless g's peak (Tri: its centre) lies inside, where it is clip(g(peak)).
        # This is the breakpoint rule of IT2Set specialised to this family.
        c = self._c
        v = self._values_rm(x)
        d = c["delta"]
        lo, hi = v - d, v + d
        m = edge_mf(np.stack((lo, hi)), *c["edges"])  # (2, K, N)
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
        return sorted_interval_rm(fl, fu, self._c["sorted_y"])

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
        return wavg_rm(self._fire_rm(self._mu_rm(self._as_batch(x))), self.consequents)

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
                out[i : i + self.CHUNK] = wavg_rm(fl + fu, self.consequents)
            return out
        if method == "exact":
            y_l, y_r = self.interval(x)
            return 0.5 * (y_l + y_r)
        if method == "sampled":
            return sampled_output(self, x, n_samples=n_samples, rng=rng, offsets=offsets)
        raise ConfigError(f"type reduction method must be 'nie-tan', 'exact' or 'sampled', got {method!r}")

r"""The x-sliding shield: the plan certificate's ellipsoid E = V(c_n), carried along x.

**Why it is sound.**  x enters none of CartPole's dynamics (x⁺ = x + τẋ; nothing else reads
x), only the constraint |x| ≤ x_threshold.  A plan certificate built with ``x_shift_max`` =
s_max (:func:`shieldkit.safety.plans.certify_backup_plans`) keeps |x| ≤ x_threshold − s_max
mid-plan and ends in E, for every true start in E measured in the cell.  Translate a true
trajectory by −s along x (|s| ≤ s_max): it is the same trajectory of the same plant, so the
same plans, applied to the measurement x̂ − s·e₁, certify E_s = E + s·e₁, with
|x| ≤ |x − s| + |s| ≤ x_threshold mid-plan and x_k ∈ E_s at the end.  The certificate's noise
box already holds the float32 rounding at |x| ≤ s_max + E's x extent and the rounding of the
shield's own fl(x̂ − s).

**The shift rule (per row, memory s).**  s = 0 after a reset (the reset box is certified in
E_0).  At a decision with no plan running (and not an episode's first decision, whose reset
box claim is centred at s = 0), the candidate s* = clip(argmin_s V(x̂ − s·e₁), ±s_max), in
closed form s* = x̂₀ + (P[0,1:]·x̂[1:]) / P₀₀.  The shield switches s := s* only when the whole
box B = y ± r, y = fl(x̂ − s*·e₁) and r the measurement error bound (δ, the float32 casts, the
subtraction's rounding), lies in E: V(y) + 2|Py|ᵀr + rᵀ|P|r ≤ c_n(1 − SLACK) with the float
error of that bound proven ≤ ½ SLACK·c_n (:func:`~shieldkit.safety.plan_bounds.fp_covered`).
Every true state consistent with x̂ is in B, so the true state is in E_{s*}; else s is kept.
Then the shield decides exactly as for an unshifted artifact on x̂ − s·e₁.  While a plan runs,
s is fixed.  By induction the true state is in E_s for the shield's s at every decision.

:meth:`ShieldFilter.set_shift` / ``set_shift_batch`` set a row's s for starts not at a reset
(a falsifier starting in E_s): the caller asserts the true state is in E_s at the row's next
decision.  Setting it also drops the row's reset-box claim (that claim is about E_0's R).
"""

from __future__ import annotations

from math import isfinite

import numpy as np

from shieldkit.safety.plan_bounds import FP_GAMMA, FP_TERMS, SLACK, fp_covered
from shieldkit.synthesis.errors import ConfigError


class ShiftRule:
    """The per-artifact constants of the shift rule (module docstring).

    Args:
        P: (4, 4) SPD.  c_n: the certified level.  s_max: the certified shift bound (> 0).
        noise: (4,) δ of the artifact.
    """

    def __init__(self, P, c_n: float, s_max: float, noise):
        self.P = np.asarray(P, float)
        self.absP = np.abs(self.P)
        self.c_n = float(c_n)
        self.s_max = float(s_max)
        self.noise = np.asarray(noise, float)
        self._row = self.P[0, 1:] / self.P[0, 0]
        # the single-row path (plain Python floats, :meth:`apply1`)
        self._Pt = tuple(tuple(float(v) for v in r) for r in self.P)
        self._aPt = tuple(tuple(float(v) for v in r) for r in self.absP)
        self._rowt = tuple(float(v) for v in self._row)
        self._nt = tuple(float(v) for v in self.noise)
        self._level = self.c_n * (1 - SLACK)
        self._mag_max = 0.5 * SLACK * self.c_n / (FP_TERMS * FP_GAMMA)  # fp_covered's test, solved for mag

    @classmethod
    def from_artifact(cls, art) -> ShiftRule | None:
        s = float(getattr(art.manifest, "plans_x_shift_max", 0.0))
        if not s > 0 or art.cell_plan is None or art.cell_set is not None:
            return None
        return cls(art.P, art.c_n, s, art.noise_bound)

    def candidate(self, X: np.ndarray) -> np.ndarray:
        """(N,) s* = clip(x̂₀ + P[0,1:]·x̂[1:] / P₀₀, ±s_max) for measured states X (N, 4)."""
        r1, r2, r3 = self._rowt  # elementwise, in apply1's order (no BLAS dot): both paths agree bit for bit
        return np.clip(X[:, 0] + (X[:, 1] * r1 + X[:, 2] * r2 + X[:, 3] * r3), -self.s_max, self.s_max)

    def error_box(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """(N, 4) r ≥ |(x − s) − y| for every true x consistent with the measurement X, Y = fl(X − s e₁).

        |x̂ − x| ≤ δ + 2⁻²³(|x| + δ) (two float32 casts, each ≤ 2⁻²⁴ relative) and |x| ≤ |x̂| +
        δ + that, so 2⁻²¹(|x̂| + δ) bounds the cast part with a factor ≥ 2 to spare (it also
        covers the rounding of computing r); fl(x̂₀ − s) errs by ≤ 2⁻⁵³|x̂₀ − s| ≤ 2⁻⁵²|y₀|."""
        r = self.noise + 2.0**-21 * (np.abs(X) + self.noise)
        r[:, 0] += 2.0**-52 * np.abs(Y[:, 0])
        return r

    def box_inside(self, X: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(N,) True where every true state consistent with X (N, 4) is in E + s·e₁ (proven)."""
        Y = X.copy()
        Y[:, 0] = X[:, 0] - s
        r = self.error_box(X, Y)
        Py = Y @ self.P
        sup = np.einsum("ni,ni->n", Y, Py) + 2.0 * np.einsum("ni,ni->n", np.abs(Py), r) \
            + np.einsum("ni,ij,nj->n", r, self.absP, r)
        a = np.abs(Y) + r
        mag = np.einsum("ni,ij,nj->n", a, self.absP, a)
        return np.isfinite(sup) & (sup <= self.c_n * (1 - SLACK)) & fp_covered(mag, self.c_n)

    def update(self, X: np.ndarray, shift: np.ndarray, free: np.ndarray) -> None:
        """Rows ``free`` (N,) bool (no plan running, not a first decision) of finite X switch
        their ``shift`` (N,) in place to s* where the switch is proven sound."""
        rows = free & np.all(np.isfinite(X), axis=1)
        if not rows.any():
            return
        Xr = X[rows]
        s = self.candidate(Xr)
        ok = self.box_inside(Xr, s)
        cur = shift[rows]
        shift[rows] = np.where(ok, s, cur)

    def apply(self, X: np.ndarray, plans) -> np.ndarray:
        """The shield's hook: update the rows' shifts (``plans.shift``, :class:`PlanState`) and
        return X − s·e₁ (a copy; X untouched)."""
        free = ~plans.running() & ~plans.first
        self.update(X, plans.shift, free)
        Y = np.array(X, float, copy=True)
        Y[:, 0] = Y[:, 0] - plans.shift
        return Y

    def apply1(self, x, plans, row):
        """:meth:`apply` for :meth:`ShieldFilter.filter`'s row 0 (no plan running), in plain Python
        for a finite 4-d ndarray (the same bound as :meth:`box_inside`: any summation order is
        inside fp_covered's γ bound); other inputs take ``apply(row(x))``."""
        if type(x) is np.ndarray and x.shape == (4,) and x.dtype.kind in "fiub":
            xs = x.tolist()
            if isfinite(xs[0]) and isfinite(xs[1]) and isfinite(xs[2]) and isfinite(xs[3]):
                s = float(plans.shift[0])
                if not plans.first[0]:
                    s = self._switch1(xs, s)
                    plans.shift[0] = s
                return np.array((xs[0] - s, xs[1], xs[2], xs[3]))
        return self.apply(row(x), plans)[0]

    def _switch1(self, xs, s_cur: float) -> float:
        p1, p2, p3 = self._rowt
        s = xs[0] + (xs[1] * p1 + xs[2] * p2 + xs[3] * p3)
        s = -self.s_max if s < -self.s_max else self.s_max if s > self.s_max else s
        y = (xs[0] - s, xs[1], xs[2], xs[3])
        r = [n + 2.0**-21 * (abs(v) + n) for v, n in zip(xs, self._nt, strict=True)]
        r[0] += 2.0**-52 * abs(y[0])
        a = [abs(v) + w for v, w in zip(y, r, strict=True)]
        sup = mag = 0.0
        for i in range(4):
            Pi, Ai = self._Pt[i], self._aPt[i]
            py = Pi[0] * y[0] + Pi[1] * y[1] + Pi[2] * y[2] + Pi[3] * y[3]
            sup += y[i] * py + 2.0 * abs(py) * r[i] + r[i] * (Ai[0] * r[0] + Ai[1] * r[1] + Ai[2] * r[2] + Ai[3] * r[3])
            mag += a[i] * (Ai[0] * a[0] + Ai[1] * a[1] + Ai[2] * a[2] + Ai[3] * a[3])
        return s if sup <= self._level and mag <= self._mag_max else s_cur

    def check(self, s) -> np.ndarray:
        s = np.asarray(s, float)
        if not np.all(np.isfinite(s)) or np.any(np.abs(s) > self.s_max):
            raise ConfigError(f"set_shift: every shift must be finite with |s| <= plans_x_shift_max = "
                              f"{self.s_max:g}, got {s.tolist() if s.size < 8 else '...'}")
        return s


def shift_argmin(P, X) -> np.ndarray:
    """(N,) unclipped argmin_s V(x − s·e₁) for states X (N, 4): x₀ + P[0,1:]·x[1:] / P₀₀."""
    P = np.asarray(P, float)
    X = np.atleast_2d(np.asarray(X, float))
    return X[:, 0] + X[:, 1:] @ (P[0, 1:] / P[0, 0])


def shadow_matrix(P) -> np.ndarray:
    """(3, 3) Schur complement of P₀₀: min_s V(x − s·e₁) = zᵀ(P₁₁ − P₁₀P₀₁/P₀₀)z, z = x[1:]."""
    P = np.asarray(P, float)
    return P[1:, 1:] - np.outer(P[1:, 0], P[0, 1:]) / P[0, 0]


def sliding_volume(P, c: float, s_max: float) -> float:
    """vol(∪_{|s|≤s_max} (V(c) + s·e₁)) = 2 s_max · vol(shadow) + vol(V(c)) (Steiner along a
    segment: the union is V(c) swept along e₁; the swept part is the shadow, a 3-d ellipsoid
    {z : zᵀ S z ≤ c}, times the segment length)."""
    from shieldkit.synthesis.ellipsoid import ellipsoid_volume

    return 2.0 * float(s_max) * ellipsoid_volume(shadow_matrix(P), c) + ellipsoid_volume(P, c)


__all__ = ["ShiftRule", "shadow_matrix", "shift_argmin", "sliding_volume"]

"""The continuous-force decision of the shield: one function, the reference for both filter paths.

V(x⁺) ≤ (‖a + b u‖_P + r)² with x⁺_nom = a + b u (:func:`~shieldkit.safety.projection.cartpole_affine`)
and the artifact's ``cell_radius`` r: the admissible forces are an interval, the projection a clip
(or the QP of :func:`~shieldkit.safety.projection.project_qp` with ``solver="qp"``).

**One decision, two number types.**  :func:`_decision` (level → ρ → interval → clip → reason →
margin) is written once against a tiny operations table: :data:`_NP` runs it on (N,) arrays
(``filter_batch``, the reference), :data:`_PY` on Python floats.  A single finite row (what
``ShieldFilter.filter`` passes, or ``filter_batch`` with N = 1) gathers its inputs with plain
Python arithmetic (:class:`_OneRow`: cell, radius, membership, V, the affine step through
``plant.accelerations(lib=math)``, the backup law) and calls the same :func:`_decision` — numpy's
per-call overhead (~1–3 µs a call, ~80 calls) was the whole cost of a one-state decision.  Rows
that are not finite, the QP solver and a blended IT2 backup take the array path.  The two paths
agree to rounding (tests/test_falsify_continuous_shield.py, row by row on random states).
"""

from __future__ import annotations

import math
import weakref
from types import SimpleNamespace

import numpy as np

from shieldkit.safety.projection import affine_terms, cartpole_affine, project_qp
from shieldkit.safety.reasons import ADM, ALT, BAK, NAN_OBS, OUT, QPF
from shieldkit.synthesis.errors import ArtifactError, ConfigError


def init_continuous(self, art, mode, solver) -> None:
    """The continuous shield's constants (ShieldFilter.__init__ for a continuous artifact)."""
    self.m = art.action_dim
    self._low, self._high = art.low, art.high
    self._radius_np = np.asarray(art.arrays["cell_radius"], float)
    prm = art.manifest.plant.parameters
    missing = [k for k in ("gravity", "masscart", "masspole", "length", "tau") if k not in prm]
    if missing:
        raise ArtifactError(f"manifest.plant.parameters: missing {missing} for the continuous shield")
    self._params = dict(prm)
    if mode == "decrease" and art.manifest.decrease_margin is None:
        raise ArtifactError("manifest.decrease_margin: required for the continuous decrease mode")
    self._dmargin = float(art.manifest.decrease_margin or 0.0)
    self.solver = ("closed-form" if self.m == 1 else "qp") if solver == "auto" else solver
    if self.solver == "closed-form" and self.m != 1:
        raise ConfigError("shield.solver: the closed form needs a scalar input")
    if self.n != 4 or self.m != 1:
        raise ArtifactError(
            "manifest.action_space: the continuous cart-pole shield needs a 4-d state and one "
            f"force input, got {self.n}-d state and {self.m} inputs (project_qp handles m inputs "
            "given a, B)"
        )


def _np_div(a, b, ok):
    return np.divide(a, b, out=np.zeros(np.broadcast(a, b).shape), where=ok)


# the operations _decision needs: numpy on arrays, math / builtins on floats
_NP = SimpleNamespace(where=np.where, sqrt=np.sqrt, maximum=np.maximum, minimum=np.minimum,
                      copysign=np.copysign, div=_np_div, isfinite=np.isfinite)
_PY = SimpleNamespace(where=lambda c, a, b: a if c else b, sqrt=math.sqrt, maximum=max, minimum=min,
                      copysign=math.copysign, div=lambda a, b, ok: a / b if ok else 0.0, isfinite=math.isfinite)


def _level(sf, v, xp):
    """The level V(x⁺) must stay below: c_n (invariance), or a decrease below V(x) (decrease)."""
    if sf.mode == "invariance":
        return sf.c_n
    s = xp.maximum(0.0, xp.sqrt(v) - sf.noise_radius)
    return xp.where(v <= sf.v_inner, sf.c_n, xp.minimum(sf.c_n, s * s - sf._dmargin))


def _decision(sf, xp, fin, inside, v, r, aPa, aPb, bPb, uh, finp, ub):
    """The closed-form decision on arrays (xp = _NP) or floats (xp = _PY) → (u, reason code, margin).

    fin/inside: finite row / inside the certificate; v = V(x̂); r: the cell's radius (inf: no force
    but the backup's is proven admissible in the cell, so the certified backup runs, reason
    ``backup``); aPa, aPb, bPb: the quadratic forms of x⁺_nom = a + b u; uh: the proposal (finp:
    finite); ub: the backup's force.
    """
    low, high = float(sf._low[0]), float(sf._high[0])
    level = _level(sf, v, xp)
    rho = xp.where(level >= 0, xp.sqrt(xp.maximum(level, 0.0)) - r, -1.0)
    target = xp.where(finp, uh, ub)
    fine = bPb > 1e-300
    gamma = aPa - rho * rho
    disc = aPb * aPb - bPb * gamma
    sq = xp.sqrt(xp.maximum(disc, 0.0))
    q = -(aPb + xp.copysign(sq, aPb))  # numerically stable roots q/α and γ/q
    r1 = xp.div(q, bPb, (q != 0) & fine)
    r2 = xp.div(gamma, q, q != 0)
    lo = xp.maximum(xp.minimum(r1, r2), low)
    hi = xp.minimum(xp.maximum(r1, r2), high)
    ok = inside & (rho >= 0) & (disc >= 0) & (lo <= hi) & fine
    u = xp.where(ok, xp.minimum(xp.maximum(target, lo), hi), ub)
    code = _reason(xp, fin, inside, ok, finp, u == uh, xp.isfinite(r))
    qv = xp.sqrt(xp.maximum(0.0, aPa + 2 * aPb * u + bPb * u * u))
    margin = xp.where(ok, level - (qv + r) ** 2, math.nan)
    return u, code, margin


def _reason(xp, fin, inside, ok, finp, kept, has_radius):
    # inside a certified cell without a finite radius the backup is what the invariance
    # certificate covers (docs/artifact.md): a decision inside the certificate, not outside it
    return xp.where(fin, xp.where(inside, xp.where(ok, xp.where(finp, xp.where(kept, ADM, ALT), BAK),
                                                   xp.where(has_radius, QPF, BAK)), OUT), NAN_OBS)


def decide_continuous(sf, X, U):
    """The continuous decision of ``sf`` (a ShieldFilter) on (N, n) states and (N, 1) proposals (docs/shield.md)."""
    if X.shape[0] == 1 and sf.solver == "closed-form":
        one = _OneRow.of(sf)
        if one is not None:
            res = one.decide(sf, X, U)
            if res is not None:
                return res
    return _decide_rows(sf, X, U)


def _decide_rows(sf, X, U):
    """The array path: any N, any row (NaN, off-grid), both solvers."""
    art = sf.artifact
    N = X.shape[0]
    fin, Xs, cell, c0 = sf._prepare(X)
    r = np.where(cell >= 0, sf._radius_np[c0], np.nan)
    inside = sf._inside(Xs, fin, cell, cell >= 0)
    P = art.P
    v = np.einsum("ni,ij,nj->n", Xs, P, Xs)
    a, b = cartpole_affine(Xs, sf._params)
    aPa = np.einsum("ni,ij,nj->n", a, P, a)
    aPb = np.einsum("ni,ij,nj->n", a, P, b)
    bPb = np.einsum("ni,ij,nj->n", b, P, b)
    ub = art.backup_action(Xs).action[:, 0]
    uh = U[:, 0]
    finp = np.isfinite(uh)
    if sf.solver == "closed-form":
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            u, code, margin = _decision(sf, _NP, fin, inside, v, r, aPa, aPb, bPb, uh, finp, ub)
    else:
        with np.errstate(invalid="ignore"):
            level = _level(sf, v, _NP)
            rho = np.where(level >= 0, np.sqrt(np.maximum(level, 0)) - r, -1.0)
        target = np.where(finp, uh, ub)
        ok = np.zeros(N, bool)
        u = ub.copy()
        for i in np.flatnonzero(inside & (rho >= 0)):
            sol = project_qp(target[i], a[i], b[i][:, None], P, rho[i], sf._low, sf._high)
            if sol is not None:
                ok[i] = True
                # the solver's tolerance: a kept proposal is passed through unchanged
                u[i] = uh[i] if finp[i] and abs(sol[0] - uh[i]) <= 1e-7 else sol[0]
        code = _reason(_NP, fin, inside, ok, finp, u == uh, np.isfinite(r))
        qv = np.sqrt(np.maximum(0.0, aPa + 2 * aPb * u + bPb * u * u))
        margin = np.where(ok, level - (qv + r) ** 2, np.nan)
    ex = u[:, None]
    return ex, sf._records(U, ex, code != ADM, (code != ADM) & (code != ALT), margin, code)


def _dot4(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


class _OneRow:
    """Plain-Python inputs of :func:`_decision` for one finite 4-d state (built once per shield)."""

    _cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    @classmethod
    def of(cls, sf) -> _OneRow | None:
        try:
            return cls._cache[sf]
        except KeyError:
            one = cls(sf) if sf.n == 4 and sf.artifact.manifest.backup.kind != "it2-lmi" else None
            cls._cache[sf] = one
            return one

    def __init__(self, sf):
        art = sf.artifact
        g = art.grid
        self.lo = tuple(float(v) for v in g.lo)
        self.width = tuple(float(h - lo) for lo, h in zip(g.lo, g.hi, strict=True))
        self.shape = tuple(int(s) for s in g.shape)
        self.strides = tuple(int(s) for s in np.cumprod((1,) + self.shape[:0:-1])[::-1])
        T = art.transform
        self.T = None if T is None else tuple(tuple(float(v) for v in row) for row in T)
        self.P = tuple(tuple(float(v) for v in row) for row in art.P)
        self.K = tuple(float(v) for v in art.K[0])
        self.radius = memoryview(np.ascontiguousarray(sf._radius_np, float).ravel())
        self.inside_one = sf.membership.inside_one
        self.params = sf._params
        self.low, self.high = float(sf._low[0]), float(sf._high[0])

    def cell(self, xs) -> int:
        """Flat grid cell of ``xs`` (as Grid.cell_index on ``T x``), −1 off the grid."""
        ys = xs if self.T is None else [_dot4(row, xs) for row in self.T]
        flat = 0
        for y, lo, w, n, s in zip(ys, self.lo, self.width, self.shape, self.strides, strict=True):
            rel = (y - lo) / w
            if not 0.0 <= rel <= 1.0:
                return -1
            j = int(rel * n)
            flat += (j if j < n else n - 1) * s
        return flat

    def quad(self, p, q) -> float:
        """pᵀ P q, unrolled (4-d)."""
        r0, r1, r2, r3 = self.P
        return p[0] * _dot4(r0, q) + p[1] * _dot4(r1, q) + p[2] * _dot4(r2, q) + p[3] * _dot4(r3, q)

    def decide(self, sf, X, U):
        """:func:`_decision` on one row, or None when the row needs the array path (not finite)."""
        xs = X[0].tolist()
        uh = float(U[0, 0])
        if not all(math.isfinite(x) for x in xs):
            return None
        cell = self.cell(xs)
        r = self.radius[cell] if cell >= 0 else math.nan
        inside = cell >= 0 and bool(self.inside_one(xs, cell))
        try:
            a, b = affine_terms(*xs, self.params, math)
        except OverflowError:  # finite but huge (θ̇² beyond float range): numpy's inf semantics decide it
            return None
        ub = min(max(_dot4(self.K, xs), self.low), self.high)
        finp = math.isfinite(uh)
        u, code, margin = _decision(sf, _PY, True, inside, self.quad(xs, xs), r, self.quad(a, a), self.quad(a, b),
                                    self.quad(b, b), uh, finp, ub)
        ex = np.array([[u]])
        return ex, sf._records(U, ex, [code != ADM], [code != ADM and code != ALT], [margin], [code])

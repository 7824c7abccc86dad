r"""A layer of measured cells around the x-sliding plan set: plans that enter it from outside.

Why.  The sliding plan set K = ∪_{|s| ≤ s_max} V(c) + s·e₁ (:mod:`shieldkit.safety.plans` with
``x_shift_max``) is an ellipsoid in (ẋ, θ, θ̇); the loop is safe far outside it.  Pointwise, an
open-loop ±F plan of ≤ 10 steps brings every noise corner and both pole-mass ends from about
twice K's share of the (ẋ, θ, θ̇) box into K (README, issue 13).  The noise enters once, at the
plan's start, and x enters no dynamics, so the layer is a 3-d grid.

**Certificate.**  A grid over y = (ẋ, θ, θ̇); a measured cell m, a plan a_1 … a_k (k ≤ H)
and a shift t per cell.  The shield measured x̂ with y(x̂) ∈ m.  In relative coordinates
x_rel = x − x̂₀ · e₁ the true start lies in the zonotope {|x_rel,0| ≤ r_x} × (m ⊕ δ) ⊕ the
float32 rounding (r_x: the rounding of x̂₀ and of the shield's fl(x̂₀ + t)); x_rel follows the
same dynamics.  For every such start, every parameter in the box and the model error (the
plan certificate's kernels, :mod:`shieldkit.safety.plan_bounds`: first-order zonotope +
interval Lagrange remainder + the GP band):

    |θ_j| ≤ θ_max,  |x_rel,j| ≤ B   (j = 1 … k; the derivative-bound region too)
    x_rel,k − t·e₁ ∈ V(c).

So from a true state measured in m with |x̂₀| ≤ x_threshold − B − r_x and |x̂₀ + t| ≤ s_max the
plan never terminates and ends in V(c) + s·e₁ at s = fl(x̂₀ + t), a member of K: the plan
certificate's shield continues from there with shift s.  t is chosen per (cell, plan) from
the centre trajectory (the x that minimises V at the end centre); any t is sound, since the
bound is computed at that t.

**The set.**  T = {x : every measurement x̂ of x (|x̂ − x| ≤ δ + rounding) lies in a good cell
whose x range holds x̂₀}; with the core, S = K ∪ T (the shield knows K from its memory, as
after a reset or a layer plan, and T from the measurement alone).

**Search.**  Breadth first over plan prefixes, every cell keeping its ``beam`` prefixes with the
smallest bound of V at the shifted end (a heuristic: which plans are tried changes only the
cost and what is found, every found plan is checked as above); a cell stops at its first
certified plan (the shortest found).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from shieldkit.safety.backends import map_chunks
from shieldkit.safety.cells import prefix_sums
from shieldkit.safety.grid import Grid
from shieldkit.safety.layer_arrays import core_xrange, read_layer_arrays
from shieldkit.safety.layer_bounds import (  # noqa: F401
    VERTEX_RATIO,
    _end_box,
    _end_cells,
    _into_target,
    _Target,
    _vertex_bound,
)
from shieldkit.safety.layer_levels import collect_candidates, level_pass
from shieldkit.safety.layer_steps import STEP_MAX_SPAN, certify_steps
from shieldkit.safety.lipschitz import global_derivative_bound, hessian_enclosure
from shieldkit.safety.plan_bounds import (
    F32_REL,
    FP_FLOOR,
    SLACK,
    U64,
    ModelError,
    _box_ok,
    _node_checks,
    _param_subboxes,
    _PlanCtx,
    _start_generators,
    _step_node_all,
    step_rounding_bound,
)
from shieldkit.synthesis.errors import CertificationError, ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams


@dataclass(frozen=True)
class PlanLayer:
    """Outcome of :func:`certify_layer` (module docstring for the semantics).

    Attributes:
        grid: the 3-d cell grid over (ẋ, θ, θ̇).
        plan: (cells, H) int8 actions, −1 padded; length: (cells,) int8 (0: no plan).
        shift: (cells,) float64 t of the cell's plan (NaN: no plan).
        drift: (cells, 2) enclosure [lo, hi] of x_j − x̂₀ over the plan's steps (m).
        level: (cells,) int8, 0: no plan, 1: the plan ends in the core, k ≥ 2: every measurement of
            its end lies in a cell of a lower level, within that cell's x range.
        xrange: (cells, 2) the x̂₀ interval [lo, hi] for which the cell's plan is certified.
        P, c: the core V(c); x_shift_max: s_max of the core's slide.
        drift_bound: B, the search's cap on |x_j − x̂₀| (m); each cell's own enclosure is ``drift``.
        noise: (4,) δ + the float32 rounding of the observation (the start sets' noise box).
    """

    grid: Grid
    plan: np.ndarray
    length: np.ndarray
    shift: np.ndarray
    drift: np.ndarray
    level: np.ndarray
    xrange: np.ndarray
    P: np.ndarray
    c: float
    x_shift_max: float
    drift_bound: float
    noise: np.ndarray
    params: CartPoleParams = NOMINAL
    stats: dict = field(default_factory=dict)
    step_xrange: np.ndarray | None = None  # (cells, k, 2) I(m, a): one T step (safety/layer_steps.py)

    @cached_property
    def good(self) -> np.ndarray:
        """(cells,) bool: the cells with a plan (once: a per-decision recount cost ~20 µs)."""
        return self.length > 0

    def step_admissible(self, cells: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """(N, k) bool: action a is admissible in T at good cell ``cells`` for measured x̂₀ ``x0``
        (:mod:`shieldkit.safety.layer_steps`); needs ``step_xrange``."""
        iv = self.step_xrange[cells]  # (N, k, 2), NaN: none (every comparison False)
        x0 = np.asarray(x0, float)[:, None]
        return (x0 >= iv[..., 0]) & (x0 <= iv[..., 1])

    def x_range(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The x̂₀ interval [lo, hi] (per cell) for which the cell's plan is certified (lo > hi: none)."""
        g = self.good[cells]
        return np.where(g, self.xrange[cells, 0], np.inf), np.where(g, self.xrange[cells, 1], -np.inf)

    @cached_property
    def _x_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`x_range` of every cell, once (the arrays do not change after the read)."""
        return self.x_range(np.arange(self.grid.n_cells))

    def decide(self, X) -> tuple[np.ndarray, np.ndarray]:
        """For measured states X (N, 4): the cell (−1: not covered) and the core shift s = fl(x̂₀ + t)."""
        X = np.atleast_2d(np.asarray(X, float))
        cell = self.grid.cell_index(X[:, 1:])
        ok = cell >= 0
        lo, hi = self.x_range(np.where(ok, cell, 0))
        ok &= (X[:, 0] >= lo) & (X[:, 0] <= hi) & np.all(np.isfinite(X), axis=1)
        cell = np.where(ok, cell, -1)
        return cell, np.where(ok, X[:, 0] + self.shift[np.maximum(cell, 0)], np.nan)

    def contains(self, X) -> np.ndarray:
        """(N,) bool: true states in T — every measurement within the noise box is covered."""
        X = np.atleast_2d(np.asarray(X, float))
        out = np.ones(X.shape[0], bool)
        lo, hi = X - self.noise, X + self.noise
        span_lo = np.floor((lo[:, 1:] - self.grid.lo) / self.grid.spacing).astype(np.int64)
        span_hi = np.floor((hi[:, 1:] - self.grid.lo) / self.grid.spacing).astype(np.int64)
        shape = self.grid.shape.astype(np.int64)
        out &= np.all(span_lo >= 0, axis=1) & np.all(span_hi < shape, axis=1)
        span_lo, span_hi = np.clip(span_lo, 0, shape - 1), np.clip(span_hi, 0, shape - 1)
        xl_all, xh_all = self._x_bounds
        # the scan per axis: the noise box spans ~6 θ cells but only 1–2 in ẋ and θ̇
        widths = (span_hi - span_lo).max(axis=0, initial=0) + 1 if X.shape[0] else np.ones(3, np.int64)
        for off in np.ndindex(*(int(w) for w in widths)):
            ijk = span_lo + np.array(off)
            inside = np.all(ijk <= span_hi, axis=1)
            flat = np.ravel_multi_index(tuple(np.minimum(ijk, shape - 1).T), tuple(shape))
            ok = (lo[:, 0] >= xl_all[flat]) & (hi[:, 0] <= xh_all[flat])
            out &= ~inside | ok
        return out


    def in_core(self, X) -> np.ndarray:
        """(N,) bool: true states in the core K = ∪_{|s| ≤ s_max} V(c) + s·e₁ (exact, closed form)."""
        X = np.atleast_2d(np.asarray(X, float))
        P = self.P
        S = P[1:, 1:] - np.outer(P[1:, 0], P[0, 1:]) / P[0, 0]
        q = np.einsum("ni,ij,nj->n", X[:, 1:], S, X[:, 1:])
        xc = -(X[:, 1:] @ P[0, 1:]) / P[0, 0]
        r = np.sqrt(np.maximum(self.c - q, 0.0) / P[0, 0])
        return (q <= self.c) & (np.abs(X[:, 0] - xc) <= r + self.x_shift_max)

    def share_of(self, lo, hi, n: int = 100_000, seed: int = 0) -> dict:
        """Monte Carlo shares of the box [lo, hi] (4,) in T, in the core K and in K ∪ T (± one standard error)."""
        rng = np.random.default_rng(seed)
        X = rng.uniform(np.asarray(lo, float), np.asarray(hi, float), (int(n), 4))
        t, k = self.contains(X), self.in_core(X)
        u = t | k
        return {"T": float(t.mean()), "K": float(k.mean()), "K_or_T": float(u.mean()),
                "stderr": float(np.sqrt(u.mean() * (1 - u.mean()) / n)), "samples": int(n)}

    def summary(self, box_lo=None, box_hi=None) -> dict:
        """Stats and the shares of the reference box R (default: ±2.4, ±2.0, ±θ_max, ±2.0)."""
        th = self.params.theta_threshold
        lo = [-2.4, -2.0, -th, -2.0] if box_lo is None else box_lo
        hi = [2.4, 2.0, th, 2.0] if box_hi is None else box_hi
        return {**self.stats, "cells": [int(v) for v in self.grid.shape], "c": self.c,
                "x_shift_max": self.x_shift_max, "share_of_R": self.share_of(lo, hi)}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The artifact's ``layer_*`` arrays (docs/artifact.md), readable with numpy alone."""
        return {**self.grid.to_arrays("layer_grid_"), "layer_plan": self.plan, "layer_length": self.length,
                "layer_shift": self.shift, "layer_drift": self.drift, "layer_level": self.level,
                "layer_xrange": self.xrange, "layer_P": self.P, "layer_noise": self.noise,
                "layer_core": np.array([self.c, self.x_shift_max, self.drift_bound, self.params.x_threshold]),
                **({} if self.step_xrange is None else {"layer_step_xrange": self.step_xrange})}

    @classmethod
    def from_arrays(cls, arrays, P, c_n: float, s_max: float, params: CartPoleParams, n_actions: int,
                    error=ConfigError) -> PlanLayer:
        """Read and check the ``layer_*`` arrays against the artifact's core (P, c_n, s_max) and
        plant; any inconsistency raises ``error`` naming the array (:mod:`shieldkit.safety.layer_arrays`)."""
        return cls(**read_layer_arrays(arrays, P, c_n, s_max, params, n_actions, error))

def _row_shift(P: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(m,) the x translation that minimises V at the sub-box-mean end centre of each row (z (m, s, 4))."""
    zb = z.mean(axis=1)
    return zb[:, 0] + zb[:, 1:] @ P[0, 1:] / P[0, 0]


def _layer_chunk(ctx: _PlanCtx, xc: np.ndarray, beam: int, target: _Target | None = None, collect=None):
    """Plans for the cells with start centres ``xc`` (n, 4) (relative x = 0), ending in the core
    (``target`` None) or in the target's cells: (plan (n, H), length (n,), shift (n,), drift (n, 2),
    x̂₀ range (n, 2); NaN where no plan, shift NaN for a target plan).

    ``collect`` (the end measurement error bound (4,)): certify nothing, walk the whole beam of the
    target search (its rank does not depend on the target) and return, after the five arrays, every
    row whose end box could enter a target (:func:`shieldkit.safety.layer_levels.collect_candidates`)."""
    n, H, k = xc.shape[0], ctx.horizon, ctx.forces.size
    ns = ctx.S.shape[0]
    G = ctx.G
    q = G.shape[1]
    r0 = np.sqrt(np.ones(q) @ np.abs(G.T @ ctx.P @ G) @ np.ones(q))
    vmax0 = (np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", xc, ctx.P, xc), 0.0)) + r0) ** 2 * (1 + SLACK)
    plan = np.full((n, H), -1, np.int8)
    length = np.zeros(n, np.int8)
    shift = np.full(n, np.nan)
    drift = np.full((n, 2), np.nan)
    xrange = np.full((n, 2), np.nan)
    ok0 = np.all(np.abs(xc) + np.abs(G).sum(-1) <= ctx.valid, axis=1)
    cell = np.flatnonzero(ok0)
    pref = np.zeros((cell.size, 0), np.int8)
    z = np.broadcast_to(xc[cell, None, :], (cell.size, ns, 4)).copy()
    MG = np.broadcast_to(G, (cell.size, ns) + G.shape).copy()
    e = np.zeros((cell.size, ns, 4))
    g1 = np.abs(G[0]).sum()
    dlo, dhi = np.full(cell.size, -g1), np.full(cell.size, g1)
    found, n_rows = [], 0
    for depth in range(1, H + 1):
        if cell.size == 0:
            break
        m = cell.size
        zs, MGs, es = _step_node_all(ctx, z, MG, e)
        cells = np.concatenate([cell] * k)
        prefs = np.concatenate([np.concatenate([pref, np.full((m, 1), a, np.int8)], axis=1) for a in range(k)])
        box = _box_ok(ctx, xc[cells], zs, MGs, es)
        # the x enclosure of the true states, over every step so far (rounded outward)
        xr = np.abs(MGs[..., 0, :]).sum(-1) + es[..., 0]
        slack = FP_FLOOR * (1 + np.abs(zs[..., 0]) + xr)
        dlos = np.minimum(np.concatenate([dlo] * k), (zs[..., 0] - xr - slack).min(axis=1))
        dhis = np.maximum(np.concatenate([dhi] * k), (zs[..., 0] + xr + slack).max(axis=1))
        t = _row_shift(ctx.P, zs)
        zt = zs.copy()
        zt[..., 0] -= t[:, None]
        if target is None and collect is None:
            et = es.copy()
            et[..., 0] += 2 * U64 * np.abs(zt[..., 0])  # the translation's own rounding
            v = _node_checks(ctx, xc[cells], zt, MGs, et, vmax0[cells])
            rank = v.ratio
            ret = box & (v.next_v <= ctx.c * (1 - SLACK))
            # the exact vertex bound where the cheaper forms missed but came within a factor
            close = np.flatnonzero(box & ~ret & (v.ratio < VERTEX_RATIO) & (length[cells] == 0))
            if close.size:
                vb = _vertex_bound(ctx, zt[close], MGs[close], et[close])
                ret[close] = vb <= ctx.c * (1 - SLACK)
                rank = rank.copy()
                rank[close] = np.minimum(rank[close], vb / ctx.c)
        else:
            if collect is None:
                into, xr = _into_target(ctx, target, zs, MGs, es, dlos, dhis, max_span=STEP_MAX_SPAN)
                ret = box & into
            else:
                lo, hi = _end_box(collect, zs, MGs, es)
                okc, il, ih = _end_cells(ctx.grid, lo, hi, STEP_MAX_SPAN)
                sel = np.flatnonzero(box & okc)
                found.append((cells[sel], n_rows + sel, depth, prefs[sel], il[sel].astype(np.int16),
                              ih[sel].astype(np.int16), lo[sel, 0], hi[sel, 0], dlos[sel], dhis[sel]))
                n_rows += cells.size
                ret = np.zeros(cells.size, bool)
            # the beam's rank only (no bound): V at the shifted end centres, the core being T's thickest part
            rank = np.einsum("nsi,ij,nsj->ns", zt, ctx.P, zt).max(axis=1) / ctx.c
        # each cell takes its first certified row (rows are ordered by the beam's rank within an action)
        hit = np.flatnonzero(ret)
        if hit.size:
            cid, first = np.unique(cells[hit], return_index=True)
            rows = hit[first]
            plan[cid, :depth] = prefs[rows]
            length[cid] = depth
            drift[cid, 0], drift[cid, 1] = dlos[rows], dhis[rows]
            if target is None:
                shift[cid] = t[rows]
            else:
                xrange[cid] = xr[rows]
        live = box & (length[cells] == 0)
        if depth == H or not live.any():
            break
        r = np.flatnonzero(live)
        # the beam: per cell, the rows with the smallest bound of V at the shifted end
        order = r[np.lexsort((rank[r], cells[r]))]
        cs = cells[order]
        start = np.r_[0, np.flatnonzero(np.diff(cs)) + 1]
        rank = np.arange(cs.size) - np.repeat(start, np.diff(np.r_[start, cs.size]))
        keep = order[rank < beam]
        cell, pref, z, MG, e = cells[keep], prefs[keep], zs[keep], MGs[keep], es[keep]
        dlo, dhi = dlos[keep], dhis[keep]
    if collect is not None:
        return plan, length, shift, drift, xrange, found
    return plan, length, shift, drift, xrange


def _search_level(ctx: _PlanCtx, todo, beam: int, target: _Target, chunk_size, backend, n_workers, ray_address):
    """One level's search for the cells ``todo`` (the reference of the cached levels): (cells,
    plans, lengths, drift lo, drift hi, x̂₀ ranges) of those that got a plan into ``target``."""
    chunks = [todo[s0:s0 + chunk_size] for s0 in range(0, todo.size, chunk_size)]
    outs = map_chunks(_layer_job, ctx, [(idx, beam, target) for idx in chunks], backend, n_workers, ray_address)
    res = [(idx[L > 0], p[L > 0], L[L > 0], d[L > 0, 0], d[L > 0, 1], xr[L > 0])
           for idx, (p, L, _, d, xr) in zip(chunks, outs, strict=True)]
    if not res:
        return (np.zeros(0, np.int64), np.zeros((0, ctx.horizon), np.int8), np.zeros(0, np.int8),
                np.zeros(0), np.zeros(0), np.zeros((0, 2)))
    return tuple(np.concatenate(col) for col in zip(*res, strict=True))


def _layer_job(ctx: _PlanCtx, job):
    idx, beam, target = job
    xc = np.column_stack([np.zeros(idx.size), ctx.grid.centers(idx)])
    return _layer_chunk(ctx, xc, beam, target)


def certify_layer(
    P, c: float, x_shift_max: float, cells=(20, 42, 40), box=None, forces=(-10.0, 10.0),
    plant: CartPoleParams = NOMINAL, param_box=None, noise=(0.0, 0.0, 0.01, 0.01), horizon: int = 10,
    drift_bound: float = 2.4, beam: int = 8, model_error: ModelError | None = None, theta_dot_max: float = 3.2,
    theta_margin: float = 0.03, levels: int = 1, level_horizon: int | None = None, steps: bool = True,
    level_search: str = "cached", chunk_size: int = 2048, backend: str = "local",
    n_workers: int = 2, ray_address: str | None = None, progress=None,
) -> PlanLayer:
    """Certify layer plans into the sliding core K (module docstring).

    Args:
        P, c, x_shift_max: the core (the plan certificate's P, c_n and s_max).
        cells: cells per axis of the (ẋ, θ, θ̇) grid over ``box`` ((3, 2); default: ẋ, θ̇ in ±2.0,
            θ in ±θ_max — the reference box R's shadow).
        horizon: longest plan (steps); drift_bound: B (m); beam: prefixes kept per cell and depth.
        levels: 1: plans into the core only; k > 1: then plans into the cells of the lower levels.
        level_horizon: the longest plan of the levels k > 1 (default ``horizon``; shorter is cheaper:
            a plan into cells of T needs fewer steps than one into K).
        level_search: "cached" (one walk of the levels' beam, then a query per level,
            :mod:`shieldkit.safety.layer_levels`) or "per_level" (a search per level: the same
            plans, slower; the reference the tests compare against).
        steps: also certify the one-step moves inside T (:mod:`shieldkit.safety.layer_steps`), so
            that the shield lets the agent roam in K ∪ T; False: T is a recovery set only.
        model_error: the plan certificate's additive model error (the GP band), None: robust.
        theta_dot_max: the derivative bounds' |θ̇| region (plans whose true states leave it fail).
    """
    t0 = time.perf_counter()
    P = np.asarray(P, float)
    noise = np.asarray(noise, float)
    params = plant
    if not 1 <= int(horizon) <= 16:
        raise ConfigError(f"layer horizon: must be in 1..16, got {horizon}")
    if not 0.0 < float(drift_bound) <= 2 * params.x_threshold:
        raise ConfigError(f"layer drift_bound: must be in (0, 2 x_threshold], got {drift_bound}")
    th_max = params.theta_threshold
    if box is None:
        box = [(-2.0, 2.0), (-th_max, th_max), (-2.0, 2.0)]
    box = np.asarray(box, float)
    grid = Grid(box[:, 0], box[:, 1], np.asarray(cells, np.int64))
    # float32 observations: |x̂ − (x + n)| ≤ 2⁻²³(|x| + δ); the shield's fl(x̂₀ + t) errs by ≤ 2⁻⁵³|s|
    half = np.r_[params.x_threshold, np.abs(box).max(axis=1)]
    rounding = F32_REL * (half + noise)
    rounding[0] += 2.0**-52 * (x_shift_max + params.x_threshold)
    th_valid = th_max + float(theta_margin)
    thd_max = float(theta_dot_max) + noise[3] + rounding[3]
    S, pidx, rp = _param_subboxes(params, param_box, 1)
    deriv = global_derivative_bound((-th_valid, th_valid), (-thd_max, thd_max), np.asarray(forces, float), params,
                                    param_box)
    H1, H3 = hessian_enclosure(deriv.dE, pidx)
    if not 2 * step_rounding_bound(th_valid, thd_max, np.asarray(forces, float), params, param_box) <= FP_FLOOR:
        raise CertificationError("layer: the step's rounding over the region exceeds half of FP_FLOOR")
    hy = np.r_[0.0, grid.half_widths]
    G = _start_generators(np.eye(4), np.eye(4), hy, noise, rounding)
    G = np.concatenate([G, np.zeros((4, pidx.size))], axis=1)
    bound = np.array([float(drift_bound), np.inf, th_max, thd_max])
    valid = np.array([np.inf, np.inf, th_valid, thd_max])
    # a live true start has |θ₀| ≤ θ_max (else the env has terminated); x is relative (≈ 0)
    sb = np.array([np.inf, np.inf, th_max, np.inf])
    ctx = _PlanCtx(P=P, absP=np.abs(P), c=float(c), grid=grid, Tinv=np.eye(4), G=G,
                   forces=np.asarray(forces, float), params=params, S=S, pidx=pidx, rp=rp, H1=H1, H3=H3,
                   bound=bound, valid=valid, sb=sb, horizon=int(horizon), model_error=model_error)
    n = grid.n_cells
    plan = np.full((n, int(horizon)), -1, np.int8)
    length = np.zeros(n, np.int8)
    shift = np.full(n, np.nan)
    drift = np.full((n, 2), np.nan)
    level = np.zeros(n, np.int8)
    xrange = np.full((n, 2), np.nan)
    nobs = noise + rounding  # |x̂ − x| of an end state's measurement (inside the grid box, |x̂₀| ≤ 2.4)
    todo = np.arange(n)
    if level_horizon is not None and not 1 <= int(level_horizon) <= int(horizon):
        raise ConfigError(f"layer level_horizon: must be in 1..horizon ({horizon}), got {level_horizon}")
    ctx_up = ctx if level_horizon is None else replace(ctx, horizon=int(level_horizon))
    t_lev = time.perf_counter()
    chunks = [todo[s0:s0 + chunk_size] for s0 in range(0, todo.size, chunk_size)]
    per = 4 * max(1, int(n_workers))  # rounds of 4 chunks per worker, so that progress shows
    for r0 in range(0, len(chunks), per):
        part = chunks[r0:r0 + per]
        outs = map_chunks(_layer_job, ctx, [(idx, int(beam), None) for idx in part], backend, n_workers,
                          ray_address)
        for idx, (p, L, t, d, _) in zip(part, outs, strict=True):
            xr = core_xrange(t, d, float(x_shift_max), params.x_threshold)
            got = (L > 0) & (xr[:, 0] <= xr[:, 1])  # an empty x range certifies nothing
            g = idx[got]
            plan[g, :p.shape[1]], length[g], drift[g], xrange[g], level[g] = p[got], L[got], d[got], xr[got], 1
            shift[g] = t[got]
        if progress is not None:
            progress({"level": 1, "cells": int(part[-1][-1] + 1), "of": int(n), "good": int((level > 0).sum())})
    history = [int((level == 1).sum())]
    level_seconds = [round(time.perf_counter() - t_lev, 2)]
    todo = todo[level[todo] == 0]
    collect_s = 0.0
    if level_search not in ("cached", "per_level"):
        raise ConfigError(f"layer level_search: 'cached' or 'per_level', got {level_search!r}")
    if int(levels) >= 2 and todo.size and history[0]:
        # levels k >= 2: one walk of the target search's beam, then a prefix-sum query per level
        # (safety/layer_levels.py); "per_level" searches again at each level, the reference it equals
        t1 = time.perf_counter()
        if level_search == "cached":
            cand = collect_candidates(
                ctx_up, todo, int(beam), nobs, chunk_size, backend, n_workers, ray_address,
                None if progress is None else
                (lambda done: progress({"level": 2, "cells": int(done), "of": int(todo.size),
                                        "good": int((level > 0).sum())})))
        collect_s = time.perf_counter() - t1
        for lev in range(2, int(levels) + 1):
            t_lev = time.perf_counter()
            target = _Target(prefix_sums((level > 0).reshape(tuple(grid.shape))), xrange.copy(), nobs)
            if level_search == "cached":
                cand = cand.take(level[cand.cell] == 0)
                rows, rng = level_pass(ctx_up, cand, target)
                g, p, L, dl, dh = cand.cell[rows], cand.plan[rows], cand.length[rows], cand.dlo[rows], cand.dhi[rows]
            else:
                g, p, L, dl, dh, rng = _search_level(ctx_up, todo[level[todo] == 0], int(beam), target, chunk_size,
                                                     backend, n_workers, ray_address)
            plan[g, :p.shape[1]], length[g], level[g] = p, L, lev
            drift[g, 0], drift[g, 1], xrange[g] = dl, dh, rng
            history.append(int(g.size))
            level_seconds.append(round(time.perf_counter() - t_lev, 2))
            if progress is not None:
                progress({"level": lev, "cells": int(n), "of": int(n), "good": int((level > 0).sum())})
            if g.size == 0:
                break
    length[level == 0] = 0
    plan[level == 0] = -1
    step_xrange = None
    if steps:
        t1 = time.perf_counter()
        step_xrange = certify_steps(ctx, level > 0, xrange, nobs, chunk_size, backend, n_workers, ray_address)
        n_adm = (~np.isnan(step_xrange[..., 0])).sum(axis=1)
        step_stats = {"cells_with_a_step": int((n_adm > 0).sum()),
                      "cells_with_every_step": int((n_adm == ctx.forces.size).sum()),
                      "steps_seconds": time.perf_counter() - t1}
    stats = {"n_cells": int(n), "good": int((level > 0).sum()), "horizon": int(horizon), "beam": int(beam),
             "seconds": time.perf_counter() - t0, "new_per_level": history, "seconds_per_level": level_seconds,
             "level_search_seconds": round(collect_s, 2),
             "lengths": np.bincount(length, minlength=int(horizon) + 1)[1:].tolist(), **(step_stats if steps else {})}
    return PlanLayer(grid, plan, length, shift, drift, level, xrange, P, float(c), float(x_shift_max),
                     float(drift_bound), noise + rounding, params, stats, step_xrange)


__all__ = ["PlanLayer", "certify_layer", "core_xrange"]

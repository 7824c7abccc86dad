"""The recovery layer's end tests beyond the plan kernels (:mod:`shieldkit.safety.plan_layer`): the
vertex bound of V on an end zonotope, and the containment of an end box in lower-level cells."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from shieldkit.safety.cells import box_counts
from shieldkit.safety.plan_bounds import FP_FLOOR, SLACK, U64, _PlanCtx, fp_covered

#: the vertex bound (:func:`_vertex_bound`) is tried on rows whose cheaper bound of V / c is below this
VERTEX_RATIO = 1.5



class _Target(NamedTuple):
    """The cells of the lower levels (a level-k search's target): prefix sums of ``good`` over the
    grid, their x ranges, and the measurement error bound (4,) of an end state."""

    S: np.ndarray
    xrange: np.ndarray
    nobs: np.ndarray


def _end_box(nobs, zs, MGs, es):
    """(lo, hi) (m, 4): the hull of every measurement of every end state (rows (m, s, ...)), the
    hull's own rounding outward; x relative to x̂₀."""
    rad = np.abs(MGs).sum(-1) + es
    lo, hi = (zs - rad).min(axis=1), (zs + rad).max(axis=1)
    pad = FP_FLOOR * (1 + np.abs(lo) + np.abs(hi))
    return lo - nobs - pad, hi + nobs + pad


def _end_cells(grid, lo, hi, max_span: int):
    """(ok (m,), il (m, 3), ih (m, 3)): the grid index box of each end box's (ẋ, θ, θ̇) part; not ok
    where it leaves the grid or spans ``max_span`` or more cells along an axis (a cap on the x-range
    scan's cost, not a soundness limit).  Target-independent: a level search may cache it."""
    shape = grid.shape.astype(np.int64)
    il = np.floor((lo[:, 1:] - grid.lo) / grid.spacing).astype(np.int64)
    ih = np.floor((hi[:, 1:] - grid.lo) / grid.spacing).astype(np.int64)
    ok = np.all(il >= 0, axis=1) & np.all(ih < shape, axis=1) & np.all(ih - il < max_span, axis=1)
    return ok, np.clip(il, 0, shape - 1), np.clip(ih, 0, shape - 1)


def _target_query(ctx: _PlanCtx, target: _Target, ok, il, ih, xlo, xhi, dlos, dhis):
    """(ok (m,), x̂₀ range (m, 2)): rows whose index box [il, ih] is all target cells, and the x̂₀
    range for which every end measurement (x̂₀ + [xlo, xhi]) lies in each covered cell's x range
    and the plan's own drift [dlos, dhis] keeps |x| ≤ x_threshold."""
    shape = ctx.grid.shape.astype(np.int64)
    vol = np.prod(ih - il + 1, axis=1)
    ok = ok & (box_counts(target.S, il, ih) == vol)
    xl, xh = np.full(ok.shape[0], np.nan), np.full(ok.shape[0], np.nan)  # NaN: no range (not ok)
    r = np.flatnonzero(ok)  # the scan only for the rows whose box is all target cells
    if r.size:
        jl, jh = il[r], ih[r]
        sl, sh = np.full(r.size, -np.inf), np.full(r.size, np.inf)
        # the scan's width per axis: the widest of these rows
        for off in np.ndindex(*(int(v) for v in (jh - jl).max(axis=0) + 1)):
            ijk = jl + np.array(off)
            inside = np.all(ijk <= jh, axis=1)
            flat = np.ravel_multi_index(tuple(np.minimum(ijk, shape - 1).T), tuple(shape))
            sl = np.where(inside, np.maximum(sl, target.xrange[flat, 0]), sl)
            sh = np.where(inside, np.minimum(sh, target.xrange[flat, 1]), sh)
        xl[r], xh[r] = sl, sh
    xt = ctx.params.x_threshold * (1 - SLACK)
    # x̂'₀ = x̂₀ + x_end,rel + (measurement error) must lie in [xl, xh]; and the plan's own x limits
    rng = np.column_stack([np.maximum(xl - xlo, -xt - dlos), np.minimum(xh - xhi, xt - dhis)])
    rng[:, 0] += SLACK * (1 + np.abs(rng[:, 0]))
    rng[:, 1] -= SLACK * (1 + np.abs(rng[:, 1]))
    return ok & (rng[:, 0] <= rng[:, 1]), rng


def _into_target(ctx: _PlanCtx, target: _Target, zs, MGs, es, dlos, dhis, max_span: int = 6):
    """(ok (m,), x̂₀ range (m, 2)): every measurement of every end state lies in a target cell whose x
    range holds it, for the x̂₀ of the returned range (the rows' own drift limits included)."""
    lo, hi = _end_box(target.nobs, zs, MGs, es)
    ok, il, ih = _end_cells(ctx.grid, lo, hi, max_span)
    return _target_query(ctx, target, ok, il, ih, lo[:, 0], hi[:, 0], dlos, dhis)


#: vertices of the generator cube, per generator count (the vertex bound's table)
_VERTS: dict[int, np.ndarray] = {}


def _vertex_bound(ctx: _PlanCtx, z, MG, e, block: int = 2048) -> np.ndarray:
    """(m,) bound of sup V(z + MG d + ε) over |d| ≤ 1, |ε| ≤ e, worst sub-box (z (m, s, 4)).

    V is convex, so over the zonotope its norm ‖·‖_P peaks at a vertex y_v = z + MG d_v; with
    ‖ε‖_P ≤ (eᵀ|P|e)^½ the bound is (max_v ‖y_v‖_P + (ẽᵀ|P|ẽ)^½)², ẽ = e plus the rounding of
    forming y_v (≤ γ₁₆(|z| + |MG|1)).  Exact for the zonotope part, where the box sup of the
    direct form counts every generator pair; inf where the float error is not covered."""
    m, s_, _, q = MG.shape
    if q > 10:  # 2^q vertices: beyond that the direct and absolute forms stand alone
        return np.full(m, np.inf)
    if q not in _VERTS:
        _VERTS[q] = np.array(np.meshgrid(*[(-1.0, 1.0)] * q, indexing="ij")).reshape(q, -1).T.copy()
    D = _VERTS[q]
    out = np.empty(m)
    P, aP = ctx.P, ctx.absP
    g16 = 16 * U64 / (1 - 16 * U64)
    for b0 in range(0, m, block):
        zz, MM, ee = z[b0:b0 + block], MG[b0:b0 + block], e[b0:b0 + block]
        Y = zz[:, :, None, :] + np.einsum("nsiq,vq->nsvi", MM, D)  # (n, s, V, 4)
        vy = np.einsum("nsvi,ij,nsvj->nsv", Y, P, Y).max(axis=2)
        a1 = np.abs(MM).sum(-1)
        et = ee + g16 * (np.abs(zz) + a1)
        r = np.sqrt(np.maximum(np.einsum("nsi,ij,nsj->ns", et, aP, et), 0.0))
        bnd = (np.sqrt(np.maximum(vy, 0.0)) + r) ** 2
        mag = np.einsum("nsi,ij,nsj->ns", np.abs(zz) + a1 + et, aP, np.abs(zz) + a1 + et)
        out[b0:b0 + block] = np.where(fp_covered(mag, ctx.c), bnd, np.inf).max(axis=1)
    return out


__all__ = ["VERTEX_RATIO", "_Target", "_end_box", "_end_cells", "_into_target", "_target_query", "_vertex_bound"]

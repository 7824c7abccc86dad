r"""One-step moves inside the recovery layer T: which actions keep a measured layer cell in T.

Why.  The layer (:mod:`shieldkit.safety.plan_layer`) certifies, per measured cell m, a plan back
into the sliding core K.  As a recovery set only, the agent could never use T: every row in it
ran m's plan at once.  This module makes K ∪ T a set the agent may roam in, the way a cell
abstraction's shield works (keep an admissible proposal, else an admissible alternative, else
the plan): an action a is *admissible in T* at m for measured x̂₀ in the interval I(m, a) when
every true successor, for every true state measured in m, every parameter of the box and the
model error, has every measurement in a good cell of T within that cell's x range.  The next
decision then sees a covered measurement, so m's fallback plan (or the next T step) is
certified again, by induction.

**Bounds.**  The start zonotope of the layer's own search (cell ⊕ δ ⊕ the float32 rounding, x
relative to x̂₀), one step of the plan kernels (:func:`~shieldkit.safety.plan_bounds._step_node_all`:
first-order zonotope + interval Lagrange remainder + the GP band), the step's box test
(|θ₁| ≤ θ_max, the derivative region) and the measured end box against the prefix sums of the
good cells (:func:`~shieldkit.safety.layer_bounds._into_target`, which also keeps
|x̂₀ + x₁,rel| ≤ x_threshold).  I(m, a) is that test's x̂₀ interval; NaN where the test fails.
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.backends import map_chunks
from shieldkit.safety.cells import prefix_sums
from shieldkit.safety.layer_bounds import _into_target, _Target
from shieldkit.safety.plan_bounds import FP_FLOOR, _box_ok, _PlanCtx, _step_node_all

#: the widest measured successor box, in cells per axis, that the x-range scan takes (its cost)
STEP_MAX_SPAN = 24


def _step_chunk(ctx: _PlanCtx, xc: np.ndarray, target: _Target) -> np.ndarray:
    """(n, k, 2) the x̂₀ interval per action for the cells with start centres ``xc`` (n, 4), NaN: none."""
    n, k = xc.shape[0], ctx.forces.size
    ns = ctx.S.shape[0]
    G = ctx.G
    out = np.full((n, k, 2), np.nan)
    cell = np.flatnonzero(np.all(np.abs(xc) + np.abs(G).sum(-1) <= ctx.valid, axis=1))
    if cell.size == 0:
        return out
    m = cell.size
    z = np.broadcast_to(xc[cell, None, :], (m, ns, 4)).copy()
    MG = np.broadcast_to(G, (m, ns) + G.shape).copy()
    zs, MGs, es = _step_node_all(ctx, z, MG, e=np.zeros((m, ns, 4)))  # action-major (k m, s, ·)
    cells = np.concatenate([cell] * k)
    box = _box_ok(ctx, xc[cells], zs, MGs, es)
    # the x enclosure of the start and of the step, relative to x̂₀ (rounded outward)
    g1 = np.abs(G[0]).sum()
    xr = np.abs(MGs[..., 0, :]).sum(-1) + es[..., 0]
    slack = FP_FLOOR * (1 + np.abs(zs[..., 0]) + xr)
    dlo = np.minimum(-g1, (zs[..., 0] - xr - slack).min(axis=1))
    dhi = np.maximum(g1, (zs[..., 0] + xr + slack).max(axis=1))
    into, rng = _into_target(ctx, target, zs, MGs, es, dlo, dhi, max_span=STEP_MAX_SPAN)
    ok = box & into
    act = np.repeat(np.arange(k), m)
    out[cells[ok], act[ok]] = rng[ok]
    return out


def _step_job(ctx: _PlanCtx, job):
    idx, target = job
    xc = np.column_stack([np.zeros(idx.size), ctx.grid.centers(idx)])
    return _step_chunk(ctx, xc, target)


def certify_steps(ctx: _PlanCtx, good: np.ndarray, xrange: np.ndarray, nobs: np.ndarray, chunk_size: int = 2048,
                  backend: str = "local", n_workers: int = 2, ray_address: str | None = None) -> np.ndarray:
    """(cells, k, 2) I(m, a) for every good cell m of the layer's grid (module docstring); NaN elsewhere.

    ``good``: (cells,) the layer's cells with a plan; ``xrange``: (cells, 2) their x̂₀ ranges;
    ``nobs``: (4,) the measurement error bound of a successor (δ + the float32 rounding)."""
    grid = ctx.grid
    k = ctx.forces.size
    target = _Target(prefix_sums(good.reshape(tuple(grid.shape))), np.where(good[:, None], xrange, np.nan),
                     np.asarray(nobs, float))
    out = np.full((grid.n_cells, k, 2), np.nan)
    todo = np.flatnonzero(good)
    chunks = [todo[s0:s0 + chunk_size] for s0 in range(0, todo.size, chunk_size)]
    if chunks:
        res = map_chunks(_step_job, ctx, [(idx, target) for idx in chunks], backend, n_workers, ray_address)
        for idx, r in zip(chunks, res, strict=True):
            out[idx] = r
    # an interval is only used where the cell's own plan covers x̂₀ too (the fallback)
    lo = np.maximum(out[..., 0], xrange[:, None, 0])
    hi = np.minimum(out[..., 1], xrange[:, None, 1])
    bad = ~(lo <= hi)
    out[..., 0], out[..., 1] = np.where(bad, np.nan, lo), np.where(bad, np.nan, hi)
    return out


__all__ = ["STEP_MAX_SPAN", "certify_steps"]

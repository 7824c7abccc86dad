"""The recovery layer's levels k ≥ 2, searched once and queried per level.

Why.  A level-k plan must end, for every measurement of every true end state, in cells of the
levels below k, each within its x range (:func:`shieldkit.safety.layer_bounds._into_target`).  The
beam that searches it ranks prefixes by V at the shifted end centres, which does not depend on
the target, so a cell without a plan walks the same tree at every level; only the acceptance
test grows with the target.  Walking it once and keeping every row whose end box could enter
a target (in the grid, under the span cap) turns each further level into a prefix-sum query
over the kept rows: the same plans as a search per level, found in a fraction of the time.

Each kept row holds its plan prefix, the index box of its end measurements' (ẋ, θ, θ̇) hull,
that hull's x offset from x̂₀ and the plan's x drift — what
:func:`~shieldkit.safety.layer_bounds._target_query` needs.  A cell takes, per level, its first
certified row in the search's order (shortest plan first, then the beam's order), as the per
level search does.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from shieldkit.safety.backends import map_chunks
from shieldkit.safety.layer_bounds import _Target, _target_query
from shieldkit.safety.plan_bounds import _PlanCtx


class Candidates(NamedTuple):
    """The kept rows of the level search, sorted by (cell, order of the search); r rows."""

    cell: np.ndarray  # (r,) int32 flat layer cell index
    plan: np.ndarray  # (r, H) int8 action indices, −1 padded
    length: np.ndarray  # (r,) int8 plan length (steps)
    il: np.ndarray  # (r, 3) int16 lowest (ẋ, θ, θ̇) cell index of the end measurements
    ih: np.ndarray  # (r, 3) int16 highest
    xlo: np.ndarray  # (r,) float64 end measurements' x − x̂₀, lower (m)
    xhi: np.ndarray  # (r,) upper (m)
    dlo: np.ndarray  # (r,) the plan's x drift over every step, lower (m)
    dhi: np.ndarray  # (r,) upper (m)

    def take(self, rows) -> Candidates:
        return Candidates(*(a[rows] for a in self))


def _collect_job(ctx: _PlanCtx, job):
    from shieldkit.safety.plan_layer import _layer_chunk

    idx, beam, nobs = job
    xc = np.column_stack([np.zeros(idx.size), ctx.grid.centers(idx)])
    found = _layer_chunk(ctx, xc, beam, collect=nobs)[-1]
    H = ctx.horizon
    if not found:
        return Candidates(np.zeros(0, np.int32), np.zeros((0, H), np.int8), np.zeros(0, np.int8),
                          *(np.zeros((0, 3), np.int16),) * 2, *(np.zeros(0),) * 4), np.zeros(0, np.int64)
    cell = np.concatenate([idx[f[0]] for f in found]).astype(np.int32)
    order = np.concatenate([f[1] for f in found])
    plan = np.concatenate([np.pad(f[3], ((0, 0), (0, H - f[3].shape[1])), constant_values=-1) for f in found])
    length = np.concatenate([np.full(f[0].size, f[2], np.int8) for f in found])
    cols = [np.concatenate([f[j] for f in found]) for j in range(4, 10)]
    return Candidates(cell, plan, length, *cols), order


def collect_candidates(ctx: _PlanCtx, todo: np.ndarray, beam: int, nobs: np.ndarray, chunk_size: int,
                       backend: str, n_workers: int, ray_address: str | None, progress=None) -> Candidates:
    """Walk the target search's beam once for the cells ``todo`` (flat indices) and keep the rows
    that could enter a target; ``progress(cells_done)`` after each round of chunks."""
    chunks = [todo[s0:s0 + chunk_size] for s0 in range(0, todo.size, chunk_size)]
    per = 4 * max(1, int(n_workers))
    parts, orders = [], []
    for r0 in range(0, len(chunks), per):
        part = chunks[r0:r0 + per]
        for c, o in map_chunks(_collect_job, ctx, [(idx, int(beam), nobs) for idx in part], backend, n_workers,
                               ray_address):
            parts.append(c)
            orders.append(o)
        if progress is not None:
            progress(int(sum(p.size for p in chunks[:r0 + per])))
    cand = Candidates(*(np.concatenate([getattr(p, f) for p in parts]) for f in Candidates._fields))
    # the search's order within a cell: shorter plans first, then the row order of that depth
    order = np.concatenate(orders)
    return cand.take(np.lexsort((order, cand.length, cand.cell)))


def level_pass(ctx: _PlanCtx, cand: Candidates, target: _Target, block: int = 1 << 15):
    """(rows, x̂₀ ranges (len(rows), 2)): per cell of ``cand`` its first row certified into
    ``target`` (cells with none are absent)."""
    r = cand.cell.size
    ok, rng = np.zeros(r, bool), np.full((r, 2), np.nan)
    # the x-range scan costs the widest box of a block per row: blocks of rows with equal spans
    span = (cand.ih - cand.il).astype(np.int64)
    by_span = np.lexsort(span.T[::-1])
    for b0 in range(0, r, block):
        j = by_span[b0:b0 + block]
        ok[j], rng[j] = _target_query(ctx, target, np.ones(j.size, bool), cand.il[j].astype(np.int64),
                                      cand.ih[j].astype(np.int64), cand.xlo[j], cand.xhi[j], cand.dlo[j],
                                      cand.dhi[j])
    hit = np.flatnonzero(ok)
    _, first = np.unique(cand.cell[hit], return_index=True)
    rows = hit[first]
    return rows, rng[rows]


__all__ = ["Candidates", "collect_candidates", "level_pass"]

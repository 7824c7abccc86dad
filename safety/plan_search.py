"""The plan search of :mod:`shieldkit.safety.plans`: per chunk of measured cells, split the
start sets, drop the sub-starts that miss S, and find each cell's plan by depth-first search
over the action sequences (bounds: :mod:`shieldkit.safety.plan_bounds`)."""

from __future__ import annotations

import itertools
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from shieldkit.safety.plan_bounds import (
    EPS_GRID,
    SLACK,
    _node_checks,
    _PlanCtx,
    _quad,
    _step_node,
    decrease_requirement,
)


def sequences(k: int, horizon: int) -> list[tuple[int, ...]]:
    """Every action sequence of length 1..horizon, shortest first (the node order of the tables)."""
    return [seq for L in range(1, horizon + 1) for seq in itertools.product(range(k), repeat=L)]


class ChunkPlans(NamedTuple):
    """Per cell of one chunk (n,): the chosen plan, the one-step table, and the decrease figures.

    plan (n, H) −1 padded, length (n,) (0: none); one_step, one_step_decrease, upper_next_v
    (n, k); ratio: bound of V at the plan's end / c (for a cell without a plan: the best bound
    seen, a diagnostic); vacuous: no sub-start meets S ∪ R; c0_need: the smallest c_0 of the
    k-step decrease at ε = ctx.decrease_eps for the chosen plan (inf: no plan); c0_grid (n, e):
    the same at every ε of ``EPS_GRID``.
    """

    plan: np.ndarray
    length: np.ndarray
    one_step: np.ndarray
    one_step_decrease: np.ndarray
    upper_next_v: np.ndarray
    ratio: np.ndarray
    vacuous: np.ndarray
    c0_need: np.ndarray
    c0_grid: np.ndarray


def _plan_chunk(ctx: _PlanCtx, job) -> ChunkPlans:
    """Plans for the measured cells of ``job = (idx, split)``.

    Each cell's start set (cell ⊕ δ, a zonotope with generators G) is split into split^q
    sub-zonotopes; those that hold no state of S (V_min > c) are dropped and the plan must
    work for all the others.  The search is depth first, children scored before either is
    expanded: a cell takes the first plan that returns, and keeps looking below it (up to H)
    while that plan's c_0 need exceeds ``ctx.decrease_target``, taking any later returning plan
    whose need is smaller (``decrease_target = inf``: the first returning plan, no preference).
    """
    idx, split = job
    n = idx.size
    H, k = ctx.horizon, ctx.forces.size
    ns = ctx.S.shape[0]
    split = np.asarray(split, np.int64)
    G = ctx.G / split
    q = G.shape[1]
    offs = np.array(list(itertools.product(*[np.arange(s) * 2 - (s - 1) for s in split])), float)  # (m, q)
    xc_cell = ctx.grid.centers(idx) @ ctx.Tinv.T
    X = (xc_cell[:, None, :] + (offs @ G.T)[None]).reshape(-1, 4)
    owner = np.repeat(np.arange(n), offs.shape[0])
    r0 = np.sqrt(np.ones(q) @ np.abs(G.T @ ctx.P @ G) @ np.ones(q))
    nz = np.sqrt(np.maximum(_quad(ctx.P, X), 0.0))
    # keeping a sub-start that misses S is only conservative: slack towards "alive"
    alive = np.maximum(nz - r0, 0.0) ** 2 <= ctx.c * (1 + SLACK)
    # the start set must lie in the region of validity of the bounds (|x_0| <= S's box too),
    # and its center (the first Taylor point) in the derivative-bound region
    alive_in = (np.all(np.minimum(np.abs(X) + np.abs(G).sum(-1), ctx.sb) <= ctx.bound * (1 - SLACK), axis=1)
                & np.all(np.abs(X) <= ctx.valid, axis=1))
    vmax = (nz + r0) ** 2 * (1 + SLACK)
    vmin = np.maximum(nz - r0, 0.0) ** 2 * (1 - SLACK)
    cap0 = np.minimum(ctx.c, vmax)
    if ctx.reset > 0:
        # reset cells: the starts are (cell ⊕ δ) ∩ (S ∪ R); R-starts may lie outside S, so only
        # V ≤ V_max is known for them
        reset_cell = np.all(np.abs(xc_cell) - np.abs(ctx.G).sum(-1) <= ctx.reset * (1 + SLACK), axis=1)
        meets_r = reset_cell[owner] & np.all(np.abs(X) - np.abs(G).sum(-1) <= ctx.reset * (1 + SLACK), axis=1)
        alive |= meets_r
        # V ≤ max(c, max_R V) on S ∪ R (V convex: its max on R is at a vertex); sub-starts that
        # miss R hold states of S only
        cap0 = np.where(meets_r, np.minimum(vmax, ctx.reset_vmax * (1 + SLACK)), cap0)
    bad_cell = np.zeros(n, bool)
    np.logical_or.at(bad_cell, owner[alive & ~alive_in], True)
    X, owner, vmax0, vmin0 = X[alive], owner[alive], cap0[alive], vmin[alive]
    # a cell whose every sub-start misses S holds no measurement of a state of S
    vacuous = np.bincount(owner, minlength=n) == 0
    plan = np.full((n, H), -1, np.int8)
    length = np.zeros(n, np.int8)
    one = np.zeros((n, k), bool)
    one_dec = np.zeros((n, k), bool)
    up1 = np.full((n, k), np.inf)
    ratio = np.full(n, np.inf)
    need = np.full(n, np.inf)
    need_grid = np.full((n, len(EPS_GRID)), np.inf)
    # the parameter directions join the generators (zero in x_0): x_j = z_j + M_j [G, 0] d + ε_j
    ctx_sub = replace(ctx, G=np.concatenate([G, np.zeros((4, ctx.pidx.size))], axis=1))

    def cell_all(flag, own):
        bad = np.zeros(n, bool)
        np.logical_or.at(bad, own[~flag], True)
        return ~bad

    def cell_max(val, own, shape=(n,)):
        out = np.full(shape, -np.inf)
        np.maximum.at(out, own, val)
        return out

    def dfs(sel, z, MG, e, prefix):
        kids = []
        own = owner[sel]
        here = np.unique(own)
        for a in range(k):
            z1, MG1, e1 = _step_node(ctx_sub, z, MG, e, a)
            v = _node_checks(ctx_sub, X[sel], z1, MG1, e1, vmax0[sel])
            ret_c = cell_all(v.return_ok, own)
            rr_c = cell_max(v.ratio, own)
            seq = prefix + (a,)
            if len(seq) == 1:
                one[here, a] = ret_c[here]
                up1[here, a] = rr_c[here] * ctx.c
                one_dec[here, a] = ret_c[here] & cell_all(v.decrease_ok, own)[here]
            ret = here[ret_c[here]]
            if ret.size:
                req = decrease_requirement(v.increment, v.next_v, vmax0[sel], vmin0[sel], ctx.decrease_eps, ctx.c)
                req_c = cell_max(req, own)
                better = (length[ret] == 0) | ((need[ret] > ctx.decrease_target) & (req_c[ret] < need[ret]))
                hit = ret[better]
                if hit.size:
                    grid_c = cell_max(np.column_stack([
                        decrease_requirement(v.increment, v.next_v, vmax0[sel], vmin0[sel], eps, ctx.c)
                        for eps in EPS_GRID]), own, (n, len(EPS_GRID)))
                    length[hit] = len(seq)
                    plan[hit] = -1
                    plan[hit, : len(seq)] = seq
                    ratio[hit] = rr_c[hit]
                    need[hit] = req_c[hit]
                    need_grid[hit] = grid_c[hit]
            miss = here[length[here] == 0]
            ratio[miss] = np.minimum(ratio[miss], np.where(cell_all(v.box_ok, own)[miss], rr_c[miss], np.inf))
            kids.append((seq, z1, MG1, e1, cell_all(v.box_ok, own)))
        for seq, z1, MG1, e1, box_c in kids:
            if len(seq) >= H:
                continue
            done = (length > 0) & (need <= ctx.decrease_target)
            keep = box_c[own] & ~done[own]
            if keep.any():
                dfs(sel[keep], z1[keep], MG1[keep], e1[keep], seq)

    todo = np.flatnonzero(~bad_cell[owner])
    if todo.size:
        z0 = np.broadcast_to(X[todo, None, :], (todo.size, ns, 4)).copy()
        MG0 = np.broadcast_to(ctx_sub.G, (todo.size, ns) + ctx_sub.G.shape).copy()
        dfs(todo, z0, MG0, np.zeros((todo.size, ns, 4)), ())
    length[bad_cell] = 0
    plan[bad_cell] = -1
    one[bad_cell] = False
    one_dec[bad_cell] = False
    up1[bad_cell] = np.inf
    need[length == 0] = np.inf
    need_grid[length == 0] = np.inf
    return ChunkPlans(plan, length, one, one_dec, up1, ratio, vacuous, need, need_grid)


def _split_schedule(P, G, levels):
    """Generator-wise split counts, coarse to fine: the three generators with the largest P-norm
    are split one round ahead of the others (level L: 1 + ⌊(L + 1)/2⌋ for them, 1 + ⌊L/2⌋ else)."""
    size = np.sqrt(np.einsum("iq,ij,jq->q", G, P, G))
    top = np.zeros(G.shape[1], np.int64)
    top[np.argsort(-size)[:3]] = 1
    return [1 + (lev + top) // 2 for lev in range(levels + 1)]



def _needed_cells(P, grid, Tinv, G, c, reset=0.0, chunk=262_144):
    """Cells whose start set (cell ⊕ δ) may meet S, or the reset box R = [−reset, reset]⁴."""
    out = np.zeros(grid.n_cells, bool)
    q = G.shape[1]
    r0 = np.sqrt(np.ones(q) @ np.abs(G.T @ P @ G) @ np.ones(q))
    g1 = np.abs(G).sum(-1)
    for idx in grid.chunks(chunk):
        xc = grid.centers(idx) @ Tinv.T
        nz = np.sqrt(np.maximum(_quad(P, xc), 0.0))
        out[idx] = np.maximum(nz - r0, 0.0) ** 2 <= c * (1 + SLACK)  # more cells needed: conservative
        if reset > 0:
            out[idx] |= np.all(np.abs(xc) - g1 <= reset * (1 + SLACK), axis=1)
    return out

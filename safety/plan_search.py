"""The plan search of :mod:`shieldkit.safety.plans`: per chunk of measured cells, split the
start sets, drop the sub-starts that miss S, and find each cell's plan by depth-first search
over the action sequences (bounds: :mod:`shieldkit.safety.plan_bounds`)."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np

from shieldkit.safety.plan_bounds import SLACK, _node_checks, _PlanCtx, _quad, _step_node


def sequences(k: int, horizon: int) -> list[tuple[int, ...]]:
    """Every action sequence of length 1..horizon, shortest first (the node order of the tables)."""
    return [seq for L in range(1, horizon + 1) for seq in itertools.product(range(k), repeat=L)]


def _plan_chunk(ctx: _PlanCtx, job):
    """Plans for the measured cells of ``job = (idx, split)``.

    Each cell's start set (cell ⊕ δ, a zonotope with generators G) is split into split^q
    sub-zonotopes; those that hold no state of S (V_min > c) are dropped and the plan must
    work for all the others.  Returns (plan (n, H), length (n,), one_step (n, k),
    one_step_decrease (n, k), upper_next_v (n, k) (one-step bound of V), ratio (n,),
    vacuous (n,): no sub-start meets S, so no state of S is measured in the cell).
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
    X, owner, vmax0 = X[alive], owner[alive], cap0[alive]
    # a cell whose every sub-start misses S holds no measurement of a state of S
    vacuous = np.bincount(owner, minlength=n) == 0
    plan = np.full((n, H), -1, np.int8)
    length = np.zeros(n, np.int8)
    one = np.zeros((n, k), bool)
    one_dec = np.zeros((n, k), bool)
    up1 = np.full((n, k), np.inf)
    ratio = np.full(n, np.inf)
    # the parameter directions join the generators (zero in x_0): x_j = z_j + M_j [G, 0] d + ε_j
    ctx_sub = replace(ctx, G=np.concatenate([G, np.zeros((4, ctx.pidx.size))], axis=1))

    def cell_all(flag, own):
        bad = np.zeros(n, bool)
        np.logical_or.at(bad, own[~flag], True)
        return ~bad

    def dfs(sel, z, MG, e, prefix):
        # children are scored before either is expanded, so a plan ends at the first depth
        # where one exists along this branch
        kids = []
        for a in range(k):
            z1, MG1, e1 = _step_node(ctx_sub, z, MG, e, a)
            box_ok, ret_ok, rr, dec_ok = _node_checks(ctx_sub, X[sel], z1, MG1, e1, vmax0[sel])
            own = owner[sel]
            ret_c = cell_all(ret_ok, own)
            rr_c = np.full(n, -np.inf)
            np.maximum.at(rr_c, own, rr)
            seq = prefix + (a,)
            here = np.unique(own)
            if len(seq) == 1:
                one[here, a] = ret_c[here]
                up1[here, a] = rr_c[here] * ctx.c
                one_dec[here, a] = ret_c[here] & cell_all(dec_ok, own)[here]
            hit = here[ret_c[here] & (length[here] == 0)]
            length[hit] = len(seq)
            plan[hit, : len(seq)] = seq
            ratio[hit] = rr_c[hit]
            miss = here[length[here] == 0]
            ratio[miss] = np.minimum(ratio[miss], np.where(cell_all(box_ok, own)[miss], rr_c[miss], np.inf))
            kids.append((seq, z1, MG1, e1, cell_all(box_ok, own)))
        for seq, z1, MG1, e1, box_c in kids:
            if len(seq) >= H:
                continue
            own = owner[sel]
            keep = box_c[own] & (length[own] == 0)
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
    return plan, length, one, one_dec, up1, ratio, vacuous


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

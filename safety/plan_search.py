"""The plan search of :mod:`shieldkit.safety.plans`: per chunk of measured cells, split the
start sets, drop the sub-starts that miss S, and find each cell's plan by depth-first search
over the action sequences (bounds: :mod:`shieldkit.safety.plan_bounds`)."""

from __future__ import annotations

import itertools
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from shieldkit.safety.certify.bounds import box_quad_sup as _box_quad_sup
from shieldkit.safety.plan_bounds import (
    EPS_GRID,
    SLACK,
    NodeVerdict,
    _box_ok,
    _node_checks,
    _PlanCtx,
    _quad,
    _row_matmul,
    _step_node,
    _step_node_all,
    decrease_requirement,
    fp_covered,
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
    the same at every ε of ``EPS_GRID``; best (n, H): for a cell without a plan, the sequence
    whose bound gave ``ratio`` (−1 padded; the next, finer split tries it first), else −1.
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
    best: np.ndarray


class _Starts(NamedTuple):
    """The alive sub-starts of one chunk of cells (m of them), :func:`_sub_starts`."""

    X: np.ndarray  # (m, 4) sub-start centers
    owner: np.ndarray  # (m,) position of the sub-start's cell in the chunk
    vmax0: np.ndarray  # (m,) V(x_0) ≤ vmax0 for every start (the return test's cap)
    vmaxd: np.ndarray  # (m,) the tighter V bounds of the decrease tests (min / max of two sound forms)
    vmind: np.ndarray
    bad_cell: np.ndarray  # (n,) some sub-start leaves the region of the bounds: no plan
    vacuous: np.ndarray  # (n,) no sub-start meets S ∪ R
    ctx_sub: _PlanCtx  # ctx with the sub-start generators [G / split, 0_params]


def _sub_starts(ctx: _PlanCtx, idx, split) -> _Starts:
    """Split each cell's start set (cell ⊕ δ, a zonotope with generators G) into split^q
    sub-zonotopes and drop those that hold no state of S ∪ R (V_min > c and missing R).

    V on a sub-start x_c + G d: (‖x_c‖_P ∓ r0)² with r0² = 1ᵀ|GᵀPG|1 (the return test's
    form), and for the decrease tests also V(x_c) ± |2GᵀPx_c|ᵀ1 (+ the box sup of dᵀGᵀPGd
    above, ≥ 0 below), whichever is tighter; both are sound."""
    n = idx.size
    split = np.asarray(split, np.int64)
    G = ctx.G / split
    q = G.shape[1]
    offs = np.array(list(itertools.product(*[np.arange(s) * 2 - (s - 1) for s in split])), float)  # (m, q)
    xc_cell = _row_matmul(ctx.grid.centers(idx), ctx.Tinv.T)
    X = (xc_cell[:, None, :] + (offs @ G.T)[None]).reshape(-1, 4)
    owner = np.repeat(np.arange(n), offs.shape[0])
    GPG = G.T @ ctx.P @ G
    r0 = np.sqrt(np.ones(q) @ np.abs(GPG) @ np.ones(q))
    v_c = np.maximum(_quad(ctx.P, X), 0.0)
    nz = np.sqrt(v_c)
    # keeping a sub-start that misses S is only conservative: slack towards "alive"
    alive = np.maximum(nz - r0, 0.0) ** 2 <= ctx.c * (1 + SLACK)
    # the start set must lie in the region of validity of the bounds (|x_0| <= S's box too),
    # and its center (the first Taylor point) in the derivative-bound region
    alive_in = (np.all(np.minimum(np.abs(X) + np.abs(G).sum(-1), ctx.sb) <= ctx.bound * (1 - SLACK), axis=1)
                & np.all(np.abs(X) <= ctx.valid, axis=1))
    vmax = (nz + r0) ** 2 * (1 + SLACK)
    vmin = np.maximum(nz - r0, 0.0) ** 2 * (1 - SLACK)
    lin = 2 * np.abs(_row_matmul(X, ctx.P, G)).sum(-1)
    qsup = float(_box_quad_sup(GPG, np.ones(q)))
    vmaxd = np.minimum(vmax, (v_c + lin + qsup) * (1 + SLACK))
    vmind = np.maximum(vmin, (v_c - lin) * (1 - SLACK))
    # float error of these V bounds: Σ|terms| ≤ 2(|X|ᵀ|P||X| + |G|1ᵀ|P||G|1) (fp_covered); where
    # it is not covered by ½ SLACK·c take the conservative side: alive, V unbounded / 0
    fp_ok = fp_covered(_quad(ctx.absP, np.abs(X)) + _quad(ctx.absP, np.abs(G).sum(-1)), ctx.c)
    alive |= ~fp_ok
    vmax, vmaxd = np.where(fp_ok, vmax, np.inf), np.where(fp_ok, vmaxd, np.inf)
    vmind = np.where(fp_ok, vmind, 0.0)
    cap0 = np.minimum(ctx.c, vmax)
    capd = np.minimum(ctx.c, vmaxd)
    if ctx.reset > 0:
        # reset cells: the starts are (cell ⊕ δ) ∩ (S ∪ R); R-starts may lie outside S, so only
        # V ≤ V_max is known for them
        reset_cell = np.all(np.abs(xc_cell) - np.abs(ctx.G).sum(-1) <= ctx.reset * (1 + SLACK), axis=1)
        meets_r = reset_cell[owner] & np.all(np.abs(X) - np.abs(G).sum(-1) <= ctx.reset * (1 + SLACK), axis=1)
        # an uncovered float error counts as meeting R (the conservative side: more starts, cap V_max)
        meets_r |= ~np.all(fp_covered(np.abs(X) + np.abs(G).sum(-1), ctx.reset), axis=1)
        alive |= meets_r
        # V ≤ max(c, max_R V) on S ∪ R (V convex: its max on R is at a vertex); sub-starts that
        # miss R hold states of S only
        rv = ctx.reset_vmax * (1 + SLACK)
        cap0 = np.where(meets_r, np.minimum(vmax, rv), cap0)
        capd = np.where(meets_r, np.minimum(vmaxd, rv), capd)
    bad_cell = np.zeros(n, bool)
    np.logical_or.at(bad_cell, owner[alive & ~alive_in], True)
    # a cell whose every sub-start misses S holds no measurement of a state of S
    vacuous = np.bincount(owner[alive], minlength=n) == 0
    # the parameter directions join the generators (zero in x_0): x_j = z_j + M_j [G, 0] d + ε_j
    ctx_sub = replace(ctx, G=np.concatenate([G, np.zeros((4, ctx.pidx.size))], axis=1))
    return _Starts(X[alive], owner[alive], cap0[alive], capd[alive], vmind[alive], bad_cell,
                   vacuous, ctx_sub)


def _node0(st: _Starts, sel, ns):
    """The start node (z_0 = x_c, M_0 G = [G, 0], e_0 = 0) of the sub-starts ``sel``, per parameter sub-box."""
    z0 = np.broadcast_to(st.X[sel, None, :], (sel.size, ns, 4)).copy()
    MG0 = np.broadcast_to(st.ctx_sub.G, (sel.size, ns) + st.ctx_sub.G.shape).copy()
    return z0, MG0, np.zeros((sel.size, ns, 4))


def _plan_chunk(ctx: _PlanCtx, job) -> ChunkPlans:
    """Plans for the measured cells of ``job = (idx, split)`` or ``(idx, split, hint)``.

    Each cell's start set is split into sub-starts (:func:`_sub_starts`); the plan must work for
    every alive one.  The search is depth first, children scored before either is expanded: a
    cell takes the first plan that returns, and keeps looking below it (up to H) while that
    plan's c_0 need exceeds ``ctx.decrease_target``, taking any later returning plan whose need
    is smaller (``decrease_target = inf``: the first returning plan, no preference).

    ``hint`` (n, H) −1 padded: a sequence per cell tried first, along one path (the previous,
    coarser split's ``best``).  A hint that returns for every sub-start is the cell's plan, as
    the search would have certified it (the same checks, node by node); the search then still
    computes the cell's one-step bits and, while its need exceeds the decrease target, looks for
    a better plan.  A hint only changes which returning plan is found first, and the cost.
    """
    idx, split = job[:2]
    hint = job[2] if len(job) > 2 else None
    n = idx.size
    H, k = ctx.horizon, ctx.forces.size
    ns = ctx.S.shape[0]
    st = _sub_starts(ctx, idx, split)
    X, owner, vmax0, vmaxd, vmind = st.X, st.owner, st.vmax0, st.vmaxd, st.vmind
    bad_cell, vacuous, ctx_sub = st.bad_cell, st.vacuous, st.ctx_sub
    plan = np.full((n, H), -1, np.int8)
    length = np.zeros(n, np.int8)
    one = np.zeros((n, k), bool)
    one_dec = np.zeros((n, k), bool)
    up1 = np.full((n, k), np.inf)
    ratio = np.full(n, np.inf)
    need = np.full(n, np.inf)
    need_grid = np.full((n, len(EPS_GRID)), np.inf)
    best = np.full((n, H), -1, np.int8)
    if hint is not None:
        _take_hints(ctx, st, np.asarray(hint, np.int8)[:, :H], plan, length, ratio, need, need_grid)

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
        # both children in one call (row by row: the same floats as one call per action)
        m = sel.size
        zs, MGs, es = _step_node_all(ctx_sub, z, MG, e)
        vs = _node_checks(ctx_sub, np.concatenate([X[sel]] * k), zs, MGs, es, np.concatenate([vmax0[sel]] * k),
                          eps_if_returning=True)
        for a in range(k):
            rows = slice(a * m, (a + 1) * m)
            z1, MG1, e1 = zs[rows], MGs[rows], es[rows]
            v = NodeVerdict(*(f[rows] for f in vs))
            ret_c = cell_all(v.return_ok, own)
            rr_c = cell_max(v.ratio, own)
            seq = prefix + (a,)
            if len(seq) == 1:
                one[here, a] = ret_c[here]
                up1[here, a] = rr_c[here] * ctx.c
                one_dec[here, a] = ret_c[here] & cell_all(v.decrease_ok, own)[here]
            ret = here[ret_c[here]]
            if ret.size:
                req = decrease_requirement(v.increment, v.next_v, vmaxd[sel], vmind[sel], ctx.decrease_eps, ctx.c,
                                           v.increment_eps)
                req_c = cell_max(req, own)
                better = (length[ret] == 0) | ((need[ret] > ctx.decrease_target) & (req_c[ret] < need[ret]))
                hit = ret[better]
                if hit.size:
                    grid_c = cell_max(np.column_stack([
                        decrease_requirement(v.increment, v.next_v, vmaxd[sel], vmind[sel], eps, ctx.c)
                        for eps in EPS_GRID]), own, (n, len(EPS_GRID)))
                    length[hit] = len(seq)
                    plan[hit] = -1
                    plan[hit, : len(seq)] = seq
                    ratio[hit] = rr_c[hit]
                    need[hit] = req_c[hit]
                    need_grid[hit] = grid_c[hit]
            miss = here[length[here] == 0]
            seen = np.where(cell_all(v.box_ok, own)[miss], rr_c[miss], np.inf)
            imp = miss[seen < ratio[miss]]
            best[imp] = -1
            best[imp, : len(seq)] = seq
            ratio[miss] = np.minimum(ratio[miss], seen)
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
        dfs(todo, *_node0(st, todo, ns), ())
    length[bad_cell] = 0
    plan[bad_cell] = -1
    one[bad_cell] = False
    one_dec[bad_cell] = False
    up1[bad_cell] = np.inf
    need[length == 0] = np.inf
    need_grid[length == 0] = np.inf
    best[length > 0] = -1
    return ChunkPlans(plan, length, one, one_dec, up1, ratio, vacuous, need, need_grid, best)


def _follow_plans(ctx: _PlanCtx, st: _Starts, sel, plans, L, eps_if_returning: bool = False, grid: bool = False):
    """Advance the sub-starts ``sel`` (m,) of ``st`` along one plan each (``plans`` (m, H'), ``L`` (m,) ≥ 1 steps).

    Returns per sub-start: ``ok`` (the true states in X and the region at every step, the end's
    box check included), ``ret`` (ok and V(x_L) ≤ c, the search's return test), the end's ratio
    and decrease need at ``ctx.decrease_eps`` (and at every ε of EPS_GRID if ``grid``, else None).
    The same bounds, node by node, as the search's tree (:func:`_plan_chunk`).
    """
    m, k, ns = sel.size, ctx.forces.size, ctx.S.shape[0]
    z, MG, e = _node0(st, sel, ns)
    L = np.asarray(L, np.int64)
    ok, ret = np.ones(m, bool), np.zeros(m, bool)
    ratio, req = np.full(m, np.inf), np.full(m, np.inf)
    req_grid = np.full((m, len(EPS_GRID)), np.inf) if grid else None
    for j in range(int(L.max()) if m else 0):
        for a in range(k):
            r = np.flatnonzero((L > j) & (plans[:, j] == a) & ok)
            if r.size == 0:
                continue
            z1, MG1, e1 = _step_node(st.ctx_sub, z[r], MG[r], e[r], a)
            z[r], MG[r], e[r] = z1, MG1, e1
            end = L[r] == j + 1
            # the box / region check at every step (cheap); the full verdict at the plan's end
            ok[r[~end]] &= _box_ok(st.ctx_sub, st.X[sel[r[~end]]], z1[~end], MG1[~end], e1[~end])
            if end.any():
                re = r[end]
                v = _node_checks(st.ctx_sub, st.X[sel[re]], z1[end], MG1[end], e1[end], st.vmax0[sel[re]],
                                 eps_if_returning=eps_if_returning)
                ok[re] &= v.box_ok
                ret[re] = v.return_ok & ok[re]
                ratio[re] = v.ratio
                vmaxd, vmind = st.vmaxd[sel[re]], st.vmind[sel[re]]
                req[re] = decrease_requirement(v.increment, v.next_v, vmaxd, vmind, ctx.decrease_eps, ctx.c,
                                               v.increment_eps)
                if grid:
                    req_grid[re] = np.column_stack([decrease_requirement(v.increment, v.next_v, vmaxd, vmind, eps,
                                                                         ctx.c) for eps in EPS_GRID])
    return ok, ret, ratio, req, req_grid


def _take_hints(ctx: _PlanCtx, st: _Starts, hint, plan, length, ratio, need, need_grid) -> None:
    """Try each cell's ``hint`` (n, H) along one path (:func:`_follow_plans`); where it returns for
    every alive sub-start of the cell, it becomes the cell's plan (in place: plan, length, ratio,
    need, need_grid; cells with a bad sub-start are left alone, as the search leaves them)."""
    n = hint.shape[0]
    hl = (hint >= 0).sum(axis=1)
    sel = np.flatnonzero((hl[st.owner] > 0) & ~st.bad_cell[st.owner])
    if sel.size == 0:
        return
    own = st.owner[sel]
    ok, ret, rat, req, req_grid = _follow_plans(ctx, st, sel, hint[own], hl[own], eps_if_returning=True, grid=True)
    fail = np.zeros(n, bool)
    np.logical_or.at(fail, own, ~ret)
    tried = np.zeros(n, bool)
    tried[own] = True
    got = np.flatnonzero(tried & ~fail)
    if got.size == 0:
        return
    worst = np.full(n, -np.inf)
    np.maximum.at(worst, own, rat)
    w_req = np.full(n, -np.inf)
    np.maximum.at(w_req, own, req)
    w_grid = np.full((n, len(EPS_GRID)), -np.inf)
    np.maximum.at(w_grid, own, req_grid)
    plan[got] = hint[got]
    length[got] = hl[got]
    ratio[got], need[got], need_grid[got] = worst[got], w_req[got], w_grid[got]


def _plan_decrease_need(ctx: _PlanCtx, job) -> np.ndarray:
    """The k-step decrease need of each cell's *given* plan on a finer start-set split (n,).

    ``job = (idx, split, plan (n, H'), length (n,))``.  The plans already return (they were
    certified at a coarser split); here only the decrease figures are recomputed, on one path per
    sub-start instead of a search tree, so a fine split is affordable.  Sound for the same plan:
    every sub-start of the finer split is a subset of a coarse one, and each bound below is an
    enclosure for its own sub-start.  A cell gets ``inf`` (keep the coarse need) when some
    sub-start's node leaves X or the derivative-bound region at some step (then the fine bounds of
    that sub-start are not valid), and 0 when no sub-start meets S ∪ R.
    """
    idx, split, plan, length = job
    n = idx.size
    st = _sub_starts(ctx, idx, split)
    need = np.zeros(n)
    need[st.bad_cell] = np.inf
    sel = np.flatnonzero(~st.bad_cell[st.owner])
    if sel.size == 0:
        return need
    own = st.owner[sel]
    ok, _, _, req, _ = _follow_plans(ctx, st, sel, plan[own], length[own])
    np.maximum.at(need, own, np.where(ok, req, np.inf))
    return need


def _split_schedule(P, G, levels):
    """Generator-wise split counts, coarse to fine: the three generators with the largest P-norm
    are split one round ahead of the others (level L: 1 + ⌊(L + 1)/2⌋ for them, 1 + ⌊L/2⌋ else)."""
    size = np.sqrt(np.einsum("iq,ij,jq->q", G, P, G))
    top = np.zeros(G.shape[1], np.int64)
    top[np.argsort(-size)[:3]] = 1
    return [1 + (lev + top) // 2 for lev in range(levels + 1)]



def _cell_chunks(todo: np.ndarray, chunk_size: int, split, n_workers: int = 1) -> list[np.ndarray]:
    """``todo`` in chunks for :func:`_plan_chunk` over ``n_workers`` processes: each chunk's
    sub-start count (cells × prod(split)) stays near ``chunk_size``, and a round is never left to
    one process while another idles.

    The chunk count is rounded up to a multiple of ``n_workers`` (the last wave is full) and the
    cells are dealt out evenly: in contiguous blocks when there are many chunks per worker (the
    pool balances them dynamically, and neighbouring cells share their search tree), round-robin
    when there are few (neighbouring cells cost alike, so blocks would not balance).  Which
    cells share a chunk does not change any cell's result: each cell's plan, one-step bits and
    figures come from its own sub-starts' rows (the search prunes per cell)."""
    size = max(1, chunk_size // int(np.prod(split)))
    w = max(1, int(n_workers))
    n = -(-todo.size // size)
    n = min(todo.size, -(-max(n, w) // w) * w)
    if n <= 1:
        return [todo] if todo.size else []
    if n <= 2 * w:
        return [todo[i::n] for i in range(n)]
    return np.array_split(todo, n)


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
        # where the float error of V_min is not covered by ½ SLACK·c (fp_covered), the cell is needed
        out[idx] |= ~fp_covered(_quad(np.abs(P), np.abs(xc)) + _quad(np.abs(P), g1), c)
        if reset > 0:
            out[idx] |= np.all(np.abs(xc) - g1 <= reset * (1 + SLACK), axis=1)
    return out

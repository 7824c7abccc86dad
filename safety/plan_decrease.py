"""The decrease phase of the plan certificate (:mod:`shieldkit.safety.plans`, issue 8 §4): after
invariance is certified, lower the inner level c_0 of the k-step decrease
V(x_k) ≤ (1 − ε) V(x_0), c_0 < V(x_0) ≤ c, by working only on the cells whose plan needs more.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from shieldkit.safety.backends import map_chunks
from shieldkit.safety.plan_bounds import _PlanCtx
from shieldkit.safety.plan_search import (
    _cell_chunks,
    _plan_chunk,
    _plan_decrease_need,
    _split_schedule,
)


def _decrease_phase(ctx: _PlanCtx, needed, r, opts: dict, chunk_size, backend, n_workers, ray_address, progress):
    """Lower c_0 after invariance: a descending search over target levels t (fractions of c).

    For each t, only the cells whose chosen plan needs c_0 > t are worked on, with three levers
    in order of cost: (1) a plan search (depth ``horizon``, ≥ H) that keeps looking below the
    first returning plan until one needs ≤ t, at the coarse split and then at ``search_split``
    finer start-set splits; (2) the decrease figures of the cell's plan recomputed on
    ``split`` finer splits along that one plan (:func:`_plan_decrease_need`).  Every plan
    taken returns (the search only records returning plans), so invariance is unchanged.
    The search stops at the first t some cell cannot meet; c_0 is then the largest need.
    Works in place on ``r`` (plan, length, ratio, need); returns the levels tried."""
    c = ctx.c
    plan, length, need, ratio = r["plan"], r["length"], r["need"], r["ratio"]
    ctx_d = replace(ctx, horizon=int(opts["horizon"]))
    sched = _split_schedule(ctx.P, ctx.G, max(int(opts["split"]), int(opts["search_split"])))
    log = []

    for frac in opts["levels"]:
        t = float(frac) * c
        ctx_t = replace(ctx_d, decrease_target=t)
        t1 = time.perf_counter()
        has = needed & (length > 0)
        for lev in range(int(opts["search_split"]) + 1):
            todo = np.flatnonzero(has & (need > t))
            if todo.size == 0:
                break
            split = sched[lev]
            per_chunks = _cell_chunks(todo, chunk_size, split, n_workers)
            parts = map_chunks(_plan_chunk, ctx_t, [(ch, split) for ch in per_chunks], backend, n_workers, ray_address)
            for ch, p in zip(per_chunks, parts, strict=True):
                got = (p.length > 0) & (p.c0_need < need[ch])
                g = ch[got]
                plan[g] = -1
                plan[g, : p.plan.shape[1]] = p.plan[got]
                length[g], ratio[g], need[g] = p.length[got], p.ratio[got], p.c0_need[got]
                r["need_grid"][g] = p.c0_grid[got]  # the trade-off figures of the new plan
        for lev in range(1, int(opts["split"]) + 1):
            todo = np.flatnonzero(has & (need > t))
            if todo.size == 0:
                break
            split = sched[lev]
            per_chunks = _cell_chunks(todo, chunk_size, split, n_workers)
            parts = map_chunks(_plan_decrease_need, ctx_t, [(ch, split, plan[ch], length[ch]) for ch in per_chunks],
                               backend, n_workers, ray_address)
            for ch, nf in zip(per_chunks, parts, strict=True):
                need[ch] = np.minimum(need[ch], nf)
        left = int((has & (need > t)).sum())
        entry = {"decrease_target": t / c, "n_above": left, "c_0": float(min(c, need[has].max())) if has.any() else 0.0,
                 "seconds": time.perf_counter() - t1}
        log.append(entry)
        if progress is not None:
            progress(entry)
        if left:
            break
    return log

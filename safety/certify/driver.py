r"""The certification driver: evaluate every cell, refine the blocking ones, search the level, finish.

Works on any :class:`~shieldkit.safety.certify.models.ErrorModel`; per-cell work is chunked and
mapped over :mod:`shieldkit.safety.backends` (``true_chunk``/``refine_chunk`` are the worker
functions).  ``finish`` turns the final level into the tables of :class:`CertificateResult`
(semantics: the "c_0 and decrease tables" paragraph of :mod:`shieldkit.safety.certify`).
"""

from __future__ import annotations

import itertools
import time

import numpy as np

from shieldkit.safety.backends import map_chunks
from shieldkit.safety.certify.levels import LevelSearch, shift_reduce
from shieldkit.safety.certify.result import CertificateResult
from shieldkit.safety.lipschitz import lipschitz_constants
from shieldkit.synthesis.errors import CertificationError


def true_chunk(ctx, flat, c_cap=np.inf):
    """Bounds of every action on the true cells ``flat`` (worker function; see models.ErrorModel).

    With a finite ``c_cap`` the bounds are evaluated only on cells with V_min <= c_cap (the cheap
    :meth:`v_range` test first): a cell above the cap holds no state of any level the search can
    return (every use of req, U, D and dec is masked by V_min <= c <= c_cap), so its entries are
    filled with the conservative req = U = D = inf, dec = False and its V_min, V_max are exact.
    """
    g = ctx.grid
    idx = g.unravel(flat)
    z = g.centers(flat)
    h = g.half_widths
    if not np.isfinite(c_cap):
        return ctx.eval_cells(z, h, idx, None, 1, ctx.sub_index(idx))
    vmin, vmax = ctx.v_range(z, h)
    live = np.flatnonzero(vmin <= c_cap)
    n, k = flat.size, ctx.n_actions
    req, U, D = (np.full((n, k), np.inf) for _ in range(3))
    dec = np.zeros((n, k), bool)
    if live.size:
        il = idx[live]
        out = ctx.eval_cells(z[live], h, il, None, 1, ctx.sub_index(il))
        for arr, val in zip((req, U, D, dec, vmin, vmax), out, strict=True):
            arr[live] = val
    return req, U, D, dec, vmin, vmax


def _true_job(ctx, job):
    """Worker function of the first pass: ``job`` = (flat cells, c_cap)."""
    return true_chunk(ctx, job[0], job[1])


def split_jobs(n_items: int, per: int, n_workers: int) -> int:
    """Items per job: at most ``per``, and small enough that ``n_workers`` jobs exist when there are
    that many items (one job would leave the other workers idle; results do not depend on it)."""
    if n_workers > 1 and n_items > 1:
        per = min(per, -(-n_items // n_workers))
    return max(1, per)


def refine_chunk(ctx, job):
    """Refined requirement (n,) and decrease flag (n,) of (cell, action) pairs on kf^d sub-cells.

    ``job`` = (flat cells, action per cell or None (one column), kf[, c_cap]): sub-cells with
    V_min > c_cap hold no state of V(c_cap) and are dropped.
    """
    flat, act, kf = job[:3]
    c_cap = job[3] if len(job) > 3 else np.inf
    g = ctx.grid
    d = g.dim
    idx = g.unravel(flat)
    z = g.centers(flat)
    hs = g.half_widths / kf
    offs = np.array(list(itertools.product(range(kf), repeat=d)))  # (S, d)
    S = offs.shape[0]
    zs = (z - g.half_widths)[:, None, :] + (2 * offs[None] + 1) * hs  # (N, S, d)
    idx_s = np.repeat(idx, S, axis=0)
    acts = None if act is None else np.repeat(act, S)
    req, U, D, dec, vmin, vmax = ctx.eval_cells(zs.reshape(-1, d), hs, idx_s, acts, kf, ctx.sub_index(idx, offs, kf))
    n = flat.size
    out = np.where(vmin[:, None] > c_cap, 0.0, req)
    dec = dec | (vmin[:, None] > c_cap)
    return out[:, 0].reshape(n, S).max(1), dec[:, 0].reshape(n, S).all(1)


def run_certification(ctx, grid, radius, refine, backend, n_workers, ray_address, chunk_size, c_cap,
                       require_nonempty, action_sets=None, max_refine=200_000, timing=None, L_pi=0.0,
                       n_fail_report=10):
    timing = {} if timing is None else timing
    t0 = time.perf_counter()
    k = ctx.n_actions
    per = split_jobs(grid.n_cells, chunk_size // max(k, 1) or 1, n_workers)
    jobs = [(flat, c_cap) for flat in grid.chunks(per)]
    parts = map_chunks(_true_job, ctx, jobs, backend, n_workers, ray_address)
    req = np.concatenate([p[0] for p in parts])
    U = np.concatenate([p[1] for p in parts])
    D = np.concatenate([p[2] for p in parts])
    dec = np.concatenate([p[3] for p in parts])
    vmin_t = np.concatenate([p[4] for p in parts])
    vmax_t = np.concatenate([p[5] for p in parts])
    del parts, jobs  # the chunk copies: ~80 B per cell that would stay alive through the level search
    timing["cells_s"] = time.perf_counter() - t0
    n_evals = grid.n_cells * k

    t1 = time.perf_counter()
    lv = LevelSearch(grid.shape, radius, vmin_t, req, action_sets)
    c_n = lv.search(c_cap)
    levels = [c_n]
    refined = np.zeros(req.shape, bool)
    n_ref_evals = 0
    sat = ctx.continuous and np.isfinite(c_cap)

    def refine_round(kf, thr, c_n, cap):
        # cap: sub-cells with V_min > cap are dropped (they hold no state of V(cap)), so every
        # requirement refined here is valid for levels <= cap only; the search is capped at it
        nonlocal lv, n_ref_evals
        cand = (vmin_t[:, None] <= cap) & (req > thr)
        if action_sets is not None:
            # only actions the policy may take somewhere next to the cell matter
            near = shift_reduce(action_sets, grid.shape, radius, np.logical_or, False)
            cand &= near
        ti, ai = np.nonzero(cand)
        if ti.size == 0:
            return c_n, False
        order = np.argsort(vmin_t[ti], kind="stable")[:max_refine]
        ti, ai = ti[order], ai[order]
        per = split_jobs(ti.size, max(1, chunk_size // (kf**grid.dim)), n_workers)
        jobs = [(ti[s : s + per], None if ctx.continuous else ai[s : s + per], kf)
                + ((cap,) if ctx.continuous else ())
                for s in range(0, ti.size, per)]
        res = map_chunks(refine_chunk, ctx, jobs, backend, n_workers, ray_address)
        r_new = np.concatenate([r[0] for r in res])
        d_new = np.concatenate([r[1] for r in res])
        n_ref_evals += ti.size * kf**grid.dim
        better = r_new < req[ti, ai]
        req[ti, ai] = np.minimum(req[ti, ai], r_new)
        dec[ti, ai] |= d_new
        refined[ti[better], ai[better]] = True
        # the refined requirement bounds the next V where it is positive; a sub-cell with req 0
        # does not increase V (next V <= its V_max <= the parent's V_max): so max(r_new, V_max)
        U[ti, ai] = np.where(better, np.minimum(U[ti, ai], np.maximum(r_new, vmax_t[ti])), U[ti, ai])
        # lv holds req by reference (updated in place above) and vmin_t is unchanged, so its
        # neighbour minima and their sort stay valid: no new LevelSearch
        return lv.search(cap), True

    # saturated law: first refine only the cells that block the cap level (inner cells whose
    # requirement is already <= c_cap cannot block it) — fast; if the cap stays infeasible, retry
    # with descending targets ct, dropping sub-cells outside V(ct) and searching levels <= ct
    # (targets descend, so every requirement stays valid for every later, lower cap).
    fr = (0.97, 0.94, 0.9, 0.85, 0.8, 0.7, 0.6, 0.5, 0.35, 0.2)
    targets = [c_cap] + ([f * c_cap for f in fr] if sat else [])
    for ct in targets:
        if sat and c_n >= ct:
            break
        for level in range(1, refine + 1):
            thr = max(c_n, ct) if sat else c_n
            c_n, did = refine_round(2**level, thr, c_n, ct if sat else c_cap)
            if not did:
                break
            levels.append(c_n)
        if not sat:
            break
    timing["level_refine_s"] = time.perf_counter() - t1

    if require_nonempty and not c_n > 0:
        raise CertificationError(
            f"empty certificate: no level c > 0 is invariant (c_cap = {c_cap:.4g}); "
            "refine the grid, reduce the noise/uncertainty or choose P for the sampled loop"
        )
    t2 = time.perf_counter()
    out = finish(ctx, grid, lv, c_n, c_cap, U, D, dec, vmax_t, radius, action_sets, n_fail_report)
    timing["finish_s"] = time.perf_counter() - t2
    timing["total_s"] = time.perf_counter() - t0
    info = {"levels_per_refine": levels, "n_cell_action_evals": n_evals, "n_refine_subcell_evals": n_ref_evals,
            "n_cells_above_cap": int((vmin_t > c_cap).sum()),
            "n_refined_pairs": int(refined.sum()), "neighbour_radius": [int(r) for r in radius]}
    return out, info, L_pi


def finish(ctx, grid, lv, c_n, c_cap, U, D, dec, vmax_t, radius, action_sets, n_fail_report):
    shape = grid.shape
    vmin_t = lv.vmin_t
    need_t = vmin_t <= c_n
    R = lv.R(c_n)
    need_m = lv.vmin_m <= c_n
    admissible = (R <= c_n) & need_m[:, None]
    g_n = lv.g(R)
    del R  # (cells, k) temporaries are freed as soon as they are used: peak memory at 10^7 cells
    # next-V bound on true cells restricted to V(c_n): min(U, min(c_n, Vmax) + D), and <= c_n when req <= c_n
    Ueff = np.minimum(U, np.minimum(c_n, vmax_t)[:, None] + D)
    Ueff = np.where(lv.req <= c_n, np.minimum(Ueff, c_n), Ueff)
    upper = shift_reduce(np.where(need_t[:, None], Ueff, -np.inf), shape, radius, np.maximum, -np.inf)
    del Ueff
    upper = np.where(need_m[:, None], upper, np.inf)
    if action_sets is None:
        cand = np.where(admissible, upper, np.inf)
        best = np.argmin(cand, axis=1)
        ok = admissible.any(axis=1)
    else:
        ok = need_m & np.all(admissible | ~action_sets, axis=1) & action_sets.any(axis=1)
        best = np.argmin(np.where(admissible & action_sets, upper, np.inf), axis=1)
    backup = np.where(ok, best, -1).astype(np.int8)
    # c_0: true cells whose possible actions are not all decreasing
    k = U.shape[1]
    if action_sets is None:
        poss_m = np.zeros((grid.n_cells, k), bool)
        poss_m[np.flatnonzero(ok), backup[ok]] = True
    else:
        poss_m = action_sets & need_m[:, None]
    poss_t = shift_reduce(poss_m, shape, radius, np.logical_or, False)
    bad_t = need_t & np.any(poss_t & ~dec, axis=1)
    c_0 = float(min(c_n, vmax_t[bad_t].max())) if bad_t.any() else 0.0
    dec_ok_t = dec | (vmax_t <= c_0)[:, None]
    dec_m = shift_reduce(np.where(need_t[:, None], dec_ok_t, True), shape, radius, np.logical_and, True)
    admissible_dec = admissible & dec_m
    # margins and failures
    worst_margin = float((g_n[need_m] - c_n).max()) if need_m.any() else float("nan")
    Rcap = lv.R(c_cap)
    g_cap = lv.g(Rcap)
    need_cap = lv.vmin_m <= c_cap
    fail = need_cap & (g_cap > c_cap)
    fi = np.flatnonzero(fail)
    margins = g_cap[fi] - c_cap
    top = fi[np.argsort(-margins)[:n_fail_report]]
    failures = [(grid.centers(np.array([i]))[0], float(g_cap[i] - c_cap)) for i in top]
    return dict(c_n=float(c_n), c_0=c_0, cell_backup=backup, admissible=admissible,
                admissible_decrease=admissible_dec, upper_next_v=upper, v_min=lv.vmin_m,
                v_max=shift_reduce(vmax_t, shape, radius, np.maximum, -np.inf),
                n_inside=int(need_m.sum()), n_failing=int(fail.sum()), worst_margin=worst_margin,
                failures=failures, c_cap=float(c_cap))


def to_result(P, grid, noise, forces, out, info, timing, L_pi, abar_blocks, P_kind="table", T=None):
    J_bar = np.eye(P.shape[0]) + np.asarray(abar_blocks).reshape(-1, P.shape[0], P.shape[0]).max(axis=0)
    hx = grid.half_widths if T is None else np.abs(np.linalg.inv(T)) @ grid.half_widths
    lip = lipschitz_constants(P, out["c_n"], J_bar, hx, L_pi=L_pi)
    if T is not None:
        Tinv = np.linalg.inv(T)
        out["failures"] = [(Tinv @ z, m) for z, m in out["failures"]]
    return CertificateResult(
        c_n=out["c_n"], c_0=out["c_0"], cell_backup=out["cell_backup"], admissible=out["admissible"],
        admissible_decrease=out["admissible_decrease"], upper_next_v=out["upper_next_v"],
        v_min=out["v_min"], v_max=out["v_max"], lipschitz=lip, n_cells=grid.n_cells,
        n_inside=out["n_inside"], n_failing=out["n_failing"], worst_margin=out["worst_margin"],
        failures=out["failures"], timing=timing, grid=grid, P=P, noise=noise,
        forces=np.asarray(forces, float), c_cap=out["c_cap"], info={**info, "mode": P_kind}, transform=T,
    )

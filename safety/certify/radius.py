r"""The per-cell error radius of the continuous shield (``cell_radius``, docs/artifact.md)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from shieldkit.safety.backends import map_chunks
from shieldkit.safety.certify.driver import split_jobs, true_chunk
from shieldkit.safety.certify.fp import SLACK, up
from shieldkit.safety.certify.tables import _sub_params, cartpole_model
from shieldkit.safety.intervals import cartpole_step_enclosure, param_dict


def radius_raw(grid, flat, Ti, plo, phi, params, u_max, e_const, aPx, w=None):
    """r = √(eᵀ|P|e) per cell, e = e_const + max over the parameter sub-boxes and u = ±u_max of the
    interval enclosure of |f(x_c, u; p) − f_nom(x_c, u)| (outward rounding; no parameter sample)
    + w, the (n, 4) additive model-error bound of each cell's true states over every u (or None)."""
    xc = grid.centers(flat) @ Ti.T
    n, ns = xc.shape[0], plo.shape[0]
    xx = np.repeat(xc, ns, axis=0)
    sub = _sub_params(params, plo, phi, n)
    err = np.zeros((n, 4))
    for u in (-u_max, u_max):
        tlo, thi = cartpole_step_enclosure(xx, xx, u, sub)
        nlo, nhi = cartpole_step_enclosure(xc, xc, u, param_dict(params))
        nlo, nhi = np.repeat(nlo, ns, axis=0), np.repeat(nhi, ns, axis=0)
        d = up(np.maximum(np.abs(thi - nlo), np.abs(nhi - tlo))).reshape(n, ns, 4)
        err = np.maximum(err, d.max(axis=1))
    e = e_const + err if w is None else up(e_const + err + w)
    return up(np.sqrt(np.einsum("ni,ij,nj->n", e, aPx, e)) * (1 + SLACK))


@dataclass(frozen=True)
class _RadiusJob:
    """What a worker needs for the radius of a chunk of cells (picklable)."""

    nctx: object  # the nominal, noise-free saturated model of the backup check
    Ti: np.ndarray
    plo: np.ndarray
    phi: np.ndarray
    params: object
    u_max: float
    e_const: np.ndarray
    aPx: np.ndarray
    v_out: float
    c_n: float
    model_error: object | None = None  # (lo, hi, f_lo, force_hi=f_hi) -> (n, 4) >= 0, state coordinates
    hx: np.ndarray | None = None  # (4,) state-space half widths of a cell's bounding box
    delta: np.ndarray | None = None  # (4,) measurement error bound (noise + float32 rounding)


def _radius_chunk(job: _RadiusJob, flat):
    """(r, ok, rel) (n,) of the cells ``flat``: the raw radius, the backup check, V_min <= v_out.

    Cells with V_min > v_out (the cheap :meth:`v_range` test of the nominal model) are not
    relevant, so neither bound is evaluated there (r = inf, ok = rel = False); the others get
    exactly the per-cell computation of the full pass.
    """
    nctx, grid = job.nctx, job.nctx.grid
    vmin0, _ = nctx.v_range(grid.centers(flat), grid.half_widths)
    at = vmin0 <= job.v_out
    live = flat[at]
    n = flat.size
    r, ok, rel = np.full(n, np.inf), np.zeros(n, bool), np.zeros(n, bool)
    if live.size == 0:
        return r, ok, rel
    w = None
    if job.model_error is not None:
        # every true state of a measured cell: its bounding box ⊕ δ; every force the shield may pick
        from shieldkit.safety.certify.models import _checked_error

        xc = grid.centers(live) @ job.Ti.T
        reach = up(job.hx + job.delta)
        n_live = xc.shape[0]
        w = _checked_error(job.model_error, xc - reach, xc + reach,
                           (np.full(n_live, -job.u_max), np.full(n_live, job.u_max)))
    rl = radius_raw(grid, live, job.Ti, job.plo, job.phi, job.params, job.u_max, job.e_const, job.aPx, w)
    # backup admissibility on cell ∩ {V <= v_out}
    req, U, D, dec, vmin, vmax = true_chunk(nctx, live)
    unom = np.minimum(U[:, 0], np.minimum(vmax, job.v_out) + D[:, 0])  # min(U_abs, V_max + D)
    rl_rel = vmin <= job.v_out
    r[at] = rl
    rel[at] = rl_rel
    ok[at] = rl_rel & ((np.sqrt(np.maximum(unom, 0.0)) + rl) * (1 + SLACK) <= np.sqrt(job.c_n))
    return r, ok, rel


def continuous_radius(res, ctx, params, param_box, model_error, K, u_max, n_param, chunk_size,
                      backend: str = "local", n_workers: int = 1, ray_address: str | None = None):
    """Per-cell error radius of the continuous shield (docs/artifact.md) and the backup check.

    For a measured x̂ in the cell (state-space bounding box: center x_c, half widths h_x), the
    true state x = x̂ − n (|n| ≤ δ), any parameter p in the box and any u ∈ [−u_max, u_max]:
        f(x, u; p) − f_nom(x̂, u) = [f(x, u; p) − f(x̂, u; p)] + [f(x̂, u; p) − f_nom(x̂, u)],
    the first bounded by (I + Ā) δ (Ā: |∂f/∂x − I| over all blocks, forces, parameters; δ with
    the float32 rounding), the second by its interval enclosure at the cell center over every
    parameter sub-box (u = ±u_max — it is affine in u, so |·| is largest at an end) and its
    variation over the cell, ≤ 2 Ā_var h_x (the constant entries of the Jacobian cancel), plus
    the env's float64 rounding, and ``model_error`` (the GP band |μ| + βσ) over the cell's box ⊕ δ
    and the whole force range.  e = sum of them, r = √(eᵀ|P|e).

    The radius is kept finite only on cells where the certified backup u_b = clip(K x̂) is
    provably admissible for the shield, (‖f_nom(x̂, u_b)‖_P + r)² ≤ c_n for every x̂ of the cell
    with V(x̂) ≤ (√c_n + max_{|e|≤δ}‖e‖_P)² (the shield's inside test), bounded with the nominal,
    noise-free saturated certificate bounds of that cell; elsewhere r = inf (the shield then uses
    the backup, which the invariance certificate covers for every measurement within δ).
    """
    grid = res.grid
    n_cells = grid.n_cells
    info = {}
    rad = np.full(n_cells, np.inf)
    if not res.c_n > 0:
        return rad, info
    P = res.P
    aPx = np.abs(P)
    T = ctx.T
    Ti = np.eye(4) if T is None else ctx.Tinv
    delta = ctx.noise if ctx.noise_x is None else ctx.noise_x
    abx = np.asarray(res.lipschitz["J_bar"], float) - np.eye(4)  # global |∂f/∂x − I| bound (state coords)
    avar = abx.copy()
    avar[0, 1] = avar[2, 3] = 0.0
    hx = np.abs(Ti) @ grid.half_widths
    e_noise = (np.eye(4) + abx) @ delta
    e_var = 2 * avar @ hx
    nr = float(np.sqrt(max(0.0, max((np.array(sg) * delta) @ P @ (np.array(sg) * delta)
                                    for sg in itertools.product((-1, 1), repeat=4)))))
    v_out = (np.sqrt(res.c_n) + nr) ** 2
    # nominal, noise-free context for the backup check (same grid / coordinates)
    nctx, _, _ = cartpole_model(P, grid, (0.0,), params, None, None, np.zeros(4), n_param, 0, kind="saturated",
                               K=K, u_max=u_max, T=T)
    job = _RadiusJob(nctx, Ti, ctx.plo, ctx.phi, params, float(u_max), e_noise + e_var + ctx.fp_env, aPx,
                     float(v_out), float(res.c_n), model_error=model_error, hx=hx, delta=np.asarray(delta, float))
    flats = list(grid.chunks(split_jobs(n_cells, max(1, chunk_size // 4), n_workers)))
    n_adm = 0
    n_rel = 0
    for flat, (r, ok, rel) in zip(flats, map_chunks(_radius_chunk, job, flats, backend, n_workers, ray_address),
                                  strict=True):
        rad[flat] = np.where(ok, r, np.inf)
        n_adm += int(ok.sum())
        n_rel += int(rel.sum())
    info.update({"radius_cells_finite": n_adm, "radius_cells_relevant": n_rel,
                 "radius_noise_P": nr, "radius_min": float(rad[np.isfinite(rad)].min()) if n_adm else float("inf")})
    return rad, info

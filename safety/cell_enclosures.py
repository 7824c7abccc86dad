r"""Successor enclosures of the cart-pole's Euler step over grid cells, for the cell safe set.

Gymnasium's ``CartPole-v1`` step (explicit Euler, old velocities):

    x⁺ = x + τ ẋ,    ẋ⁺ = ẋ + τ ẍ(θ, θ̇, F, p),    θ⁺ = θ + τ θ̇,    θ̇⁺ = θ̇ + τ θ̈(θ, θ̇, F, p).

The pole part (θ, θ̇) is autonomous given the forces, and the cart part is affine in its own
start.  So the image of a cell under an open-loop plan of L constant actions (L = 1: one
step) is, coordinatewise, the exact interval sum of the cart's start interval and pole-cell
increments, and the pole's own box: everything that overestimates lives on a 2-D table over
(θ cell, θ̇ cell, plan), iterated with the centered (mean-value) interval enclosure of
:mod:`shieldkit.safety.intervals` over the whole parameter box (sound: outward rounding, and
Gymnasium's float64 evaluation is contained).  The rest is index arithmetic broadcast over the
4-D grid, each sum rounded outward.

These are *true-cell* successors (start set: the closed cell itself, no noise); the noise
enters in :func:`shieldkit.safety.cells.greatest_fixed_point` through the measured cells, with
the float32 rounding of the observation added to δ (:func:`observation_noise`).
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.cells import INDEX_SLACK
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams

#: float32 observation rounding: |fl32(v) − v| ≤ 2⁻²⁴ |v| (round to nearest), + subnormal floor
F32_REL = 2.0**-24
F32_ABS = 1e-38
#: outward rounding of the float64 sums (relative + absolute), far above the few ulps needed
ROUND_REL = 1e-12
ROUND_ABS = 1e-15

def observation_noise(noise, grid: Grid) -> np.ndarray:
    """δ plus the float32 rounding of an observation anywhere on the grid, (4,)."""
    amax = np.maximum(np.abs(grid.lo), np.abs(grid.hi))
    return np.asarray(noise, float) + F32_REL * (amax + np.asarray(noise, float)) + F32_ABS


def _down(v):
    return v - ROUND_REL * np.abs(v) - ROUND_ABS


def _up(v):
    return v + ROUND_REL * np.abs(v) + ROUND_ABS


def start_intervals(grid: Grid, k: int, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n_k,) lower/upper ends of the measured cells' start intervals C ⊕ δ along axis k."""
    e = grid.lo[k] + np.arange(grid.shape[k] + 1) * grid.spacing[k]
    lo = np.maximum(e[:-1] - noise[k], grid.lo[k])
    hi = np.minimum(e[1:] + noise[k], grid.hi[k])
    return _down(lo), _up(hi)


def offset_part(grid: Grid, k: int, lo: np.ndarray, hi: np.ndarray, o: int):
    """The part of each start interval [lo, hi] (n_k,) of axis k inside the cell i + o (cell i's
    own interval and its neighbour o's): (lo, hi, void), void where there is no such part (the
    interval is then returned unchanged and must never be used)."""
    e = grid.lo[k] + np.arange(grid.shape[k] + 1) * grid.spacing[k]
    i = np.arange(grid.shape[k]) + o
    ic = np.clip(i, 0, grid.shape[k] - 1)
    lo_o, hi_o = np.maximum(lo, _down(e[ic])), np.minimum(hi, _up(e[ic + 1]))
    void = (i < 0) | (i >= grid.shape[k]) | (lo_o > hi_o)
    return np.where(void, lo, lo_o), np.where(void, hi, hi_o), void


def axis_index(grid: Grid, k: int, lo: np.ndarray, hi: np.ndarray):
    """Inclusive cell-index bounds along axis k of intervals [lo, hi]; inside = within the grid."""
    rl = (lo - grid.lo[k]) / grid.spacing[k]
    rh = (hi - grid.lo[k]) / grid.spacing[k]
    inside = (lo >= grid.lo[k]) & (hi <= grid.hi[k])
    il = np.clip(np.floor(rl - INDEX_SLACK), 0, grid.shape[k] - 1).astype(np.int16)
    ih = np.clip(np.floor(rh + INDEX_SLACK), 0, grid.shape[k] - 1).astype(np.int16)
    return il, ih, inside


def pole_plan_boxes(tl, th, wl, wh, plans, forces, pd: dict, tau: float, theta_range, q_gain=None,
                    v_max: float = 0.0) -> dict:
    """The loop of :func:`pole_plan_tables` on m arbitrary (θ, θ̇) start boxes [tl, th] × [wl, wh].

    Returns arrays over (m, P): ``pole_lo``/``pole_hi`` (…, 2), ``theta_ok``, ``dv_lo/hi`` and
    ``dx_lo/hi`` (…, K + 1) (see :func:`pole_plan_tables`).

    ``q_gain`` k (the q = ẋ + k θ̇ coordinates of :mod:`shieldkit.safety.cells_qcoord`): ``dv``
    is then D_q(j) = q_j − q_0 and ``dx`` is x_j − x_0 − jτq_0 = τ Σ_{i<j} (D_q(i) − k θ̇_i);
    ``v_max`` bounds |ẋ| (for the float64 rounding of ẋ⁺).
    """
    from shieldkit.safety.cells_qcoord import q_step_increment
    from shieldkit.safety.intervals import Interval, cartpole_step_centered

    plans = np.atleast_2d(np.asarray(plans, np.int64))
    P, K = plans.shape
    length = (plans >= 0).sum(axis=1)
    m = np.size(tl)
    out = {k: np.empty((m, P) + s) for k, s in (("pole_lo", (2,)), ("pole_hi", (2,)),
                                                   ("dv_lo", (K + 1,)), ("dv_hi", (K + 1,)),
                                                   ("dx_lo", (K + 1,)), ("dx_hi", (K + 1,)))}
    out["theta_ok"] = np.ones((m, P), bool)
    zeros = np.zeros(m)
    for p in range(P):
        lo = np.stack([zeros, zeros, tl, wl], -1)
        hi = np.stack([zeros, zeros, th, wh], -1)
        dv = [np.zeros(m), np.zeros(m)]
        dx = [np.zeros(m), np.zeros(m)]
        out["dv_lo"][:, p, 0] = out["dv_hi"][:, p, 0] = 0.0
        out["dx_lo"][:, p, 0] = out["dx_hi"][:, p, 0] = 0.0
        ok = np.ones(m, bool)
        for j in range(K):
            if j < length[p] and q_gain is not None:
                # x_{j+1} − x_j − τq_0 = τ (D_q(j) − k θ̇_j);  D_q(j+1) = D_q(j) + (q_{j+1} − q_j)
                step_x = (Interval(dv[0], dv[1]) - Interval(lo[:, 3], hi[:, 3]) * q_gain) * tau
                nx = Interval(dx[0], dx[1]) + step_x
                dx = [nx.lo, nx.hi]
                f = forces[plans[p, j]] * np.ones(m)
                ql, qh = q_step_increment(lo[:, 2], hi[:, 2], lo[:, 3], hi[:, 3], f, pd, q_gain, v_max)
                nq = Interval(dv[0], dv[1]) + Interval(ql, qh)
                dv = [nq.lo, nq.hi]
                nlo, nhi = cartpole_step_centered(lo, hi, f, pd)
            elif j < length[p]:
                # x_{j+1} − x_j − τẋ_0 = τ D_v(j);  D_v(j+1) = D_v(j) + τẍ_j
                dx = [_down(dx[0] + _down(tau * dv[0])), _up(dx[1] + _up(tau * dv[1]))]
                nlo, nhi = cartpole_step_centered(lo, hi, forces[plans[p, j]] * np.ones(m), pd)
                dv = [_down(dv[0] + nlo[:, 1]), _up(dv[1] + nhi[:, 1])]  # ẋ-box was [0, 0]
            if j < length[p]:
                lo = np.stack([zeros, zeros, nlo[:, 2], nlo[:, 3]], -1)
                hi = np.stack([zeros, zeros, nhi[:, 2], nhi[:, 3]], -1)
                ok &= (nlo[:, 2] >= theta_range[0]) & (nhi[:, 2] <= theta_range[1]) & np.isfinite(nlo).all(1) & np.isfinite(nhi).all(1)
            out["dv_lo"][:, p, j + 1], out["dv_hi"][:, p, j + 1] = dv
            out["dx_lo"][:, p, j + 1], out["dx_hi"][:, p, j + 1] = dx
        out["pole_lo"][:, p, :] = lo[:, 2:]
        out["pole_hi"][:, p, :] = hi[:, 2:]
        out["theta_ok"][:, p] = ok
    return out


def pole_plan_tables(grid: Grid, plans, forces, param_box: dict, params: CartPoleParams = NOMINAL,
                     inflate=None, theta_offset: int | None = None, q_gain=None, v_max: float = 0.0,
                     w_offset: int | None = None, theta_range=None):
    """Pole boxes and cart increments of open-loop plans from every (θ, θ̇) cell.

    The pole part (θ, θ̇) of the Euler step is autonomous given the forces, so its k-step
    image of a (θ, θ̇) cell is a 2-d table, iterated with the centered interval enclosure of
    :mod:`shieldkit.safety.intervals`.  The cart part is affine in its own start:

        ẋ_j = ẋ_0 + Σ_{i<j} τẍ_i,    x_j = x_0 + j τ ẋ_0 + τ Σ_{i<j} (ẋ_i − ẋ_0),

    so only the increments D_v(j) = Σ_{i<j} τẍ_i and D_x(j) = τ Σ_{i<j} D_v(i) are tabled
    (each τẍ_i enclosed over the pole box of step i and the whole parameter box; sums are
    rounded outward).

    Args:
        plans: (P, K) int action indices, −1 padded (a plan of length L uses its first L).
        param_box: intervals for :func:`shieldkit.safety.intervals.param_dict`.
        inflate: (4,) start-box inflation (measured cells: C ⊕ δ, clipped to the grid); None: 0.
        theta_offset: o: the start θ interval is (C ⊕ δ) ∩ θ cell (k + o) (empty: never valid).
        q_gain, v_max: the q = ẋ + k θ̇ increments instead (:func:`pole_plan_boxes`).
        w_offset: as ``theta_offset``, on θ̇ (``theta_ok`` then also says the part exists).
        theta_range: (lo, hi) the θ constraint (default: the grid's θ range).

    Returns:
        dict of arrays over (nθ, nθ̇, P): ``pole_lo``/``pole_hi`` (…, 2) final (θ, θ̇) box,
        ``theta_ok`` (every intermediate θ within the grid's θ range), ``dv_lo/hi``, and
        ``dx_lo/hi`` (…, K + 1) increments after j steps, ``length`` (P,).
    """
    from shieldkit.safety.intervals import param_dict

    pd = param_dict(params, param_box)
    plans = np.atleast_2d(np.asarray(plans, np.int64))
    forces = np.asarray(forces, float)
    P, K = plans.shape
    length = (plans >= 0).sum(axis=1)
    tau = params.tau
    nt, nw = int(grid.shape[2]), int(grid.shape[3])
    infl = np.zeros(4) if inflate is None else np.asarray(inflate, float)
    (tl, th), (wl, wh) = (start_intervals(grid, k, infl) for k in (2, 3))
    if theta_offset is not None:  # the part of C ⊕ δ inside the true θ cell k + o
        tl, th, void = offset_part(grid, 2, tl, th, theta_offset)
    wvoid = None
    if w_offset is not None:  # likewise on θ̇
        wl, wh, wvoid = offset_part(grid, 3, wl, wh, w_offset)
    TL, WL = np.meshgrid(tl, wl, indexing="ij")
    TH, WH = np.meshgrid(th, wh, indexing="ij")
    flat = pole_plan_boxes(TL.ravel(), TH.ravel(), WL.ravel(), WH.ravel(), plans, forces, pd, tau,
                           (grid.lo[2], grid.hi[2]) if theta_range is None else theta_range, q_gain=q_gain,
                           v_max=v_max)
    out = {k: v.reshape((nt, nw) + v.shape[1:]) for k, v in flat.items()}
    if theta_offset is not None:
        out["theta_ok"] &= ~void[:, None, None]
    if wvoid is not None:
        out["theta_ok"] &= ~wvoid[None, :, None]
    out["length"] = length
    return out


def plan_end_box(grid: Grid, t: dict, p: int, x0, v0, tau: float) -> dict:
    """The 4-d end box of plan ``p`` from every cell of a 4-d grid (tables ``t`` of
    :func:`pole_plan_tables`, start intervals ``x0 = (xl, xh)`` (nx,) and ``v0 = (vl, vh)`` (nv,)).

    Returns ``box``: per coordinate the (lo, hi) float arrays, broadcastable to the grid's shape
    (x (nx, nv, nt, nw), ẋ (nv, nt, nw), θ and θ̇ (nt, nw)); ``index``: per coordinate the
    inclusive cell-index bounds (same shapes); ``valid`` (grid shape): every intermediate x in
    the grid's x range, θ in its θ range (``t["theta_ok"]``) and the end box in the grid;
    ``path_ok``: the same without the end box in the grid (the end may lie in any target).
    """
    (xl, xh), (vl, vh) = x0, v0
    Lp = int(t["length"][p])
    ok = np.broadcast_to(t["theta_ok"][None, None, :, :, p], tuple(int(s) for s in grid.shape)).copy()
    for j in range(1, Lp + 1):  # x_j − x_0 − jτẋ_0 = D_x(j): every x_j within the limits
        xa = _down(_down(xl[:, None] + _down(j * tau * vl)[None, :])[:, :, None, None]
                   + t["dx_lo"][None, None, :, :, p, j])
        xb = _up(_up(xh[:, None] + _up(j * tau * vh)[None, :])[:, :, None, None]
                 + t["dx_hi"][None, None, :, :, p, j])
        ok &= (xa >= grid.lo[0]) & (xb <= grid.hi[0])
    box = [(xa, xb),
           (_down(vl[:, None, None] + t["dv_lo"][None, :, :, p, Lp]), _up(vh[:, None, None] + t["dv_hi"][None, :, :, p, Lp])),
           (t["pole_lo"][..., p, 0], t["pole_hi"][..., p, 0]), (t["pole_lo"][..., p, 1], t["pole_hi"][..., p, 1])]
    index, inside = [], ok.copy()
    for k, (a, b) in enumerate(box):
        i0, i1, iok = axis_index(grid, k, a, b)
        index.append((i0, i1))
        inside &= iok
    return {"box": box, "index": index, "valid": inside, "path_ok": ok}


def cartpole_plan_successors(grid: Grid, plans, forces, param_box: dict, params: CartPoleParams = NOMINAL):
    """True-cell successor index boxes of every plan from every cell of a 4-d grid.

    A plan's successor is the cell box reached after its L steps; it is *valid* only if every
    intermediate state stays inside the grid's x and θ ranges (the constraints) and the end
    box lies in the grid.  Returns (succ_lo, succ_hi, valid) over (cells, P).
    """
    if grid.dim != 4:
        raise ConfigError(f"cells grid: the cart-pole needs a 4-d grid, got {grid.dim}")
    t = pole_plan_tables(grid, plans, forces, param_box, params)
    tau = params.tau
    L = t["length"]
    P = L.size
    n = tuple(int(s) for s in grid.shape)
    (xl, xh), (vl, vh) = (start_intervals(grid, k, np.zeros(4)) for k in (0, 1))
    lo = np.empty(n + (P, 4), np.int16)
    hi = np.empty(n + (P, 4), np.int16)
    valid = np.broadcast_to(t["theta_ok"][None, None], n + (P,)).copy()
    for p in range(P):
        b = plan_end_box(grid, t, p, (xl, xh), (vl, vh), tau)
        for k, (a0, a1) in enumerate(b["index"]):
            lo[..., p, k], hi[..., p, k] = a0, a1
        valid[..., p] &= b["valid"]
    cells = int(np.prod(n))
    return lo.reshape(cells, P, 4), hi.reshape(cells, P, 4), valid.reshape(cells, P)


def all_plans(n_actions: int, max_len: int) -> np.ndarray:
    """Every action sequence of length 1 … max_len, (P, max_len) int8, −1 padded, shortest first."""
    import itertools

    rows = []
    for L in range(1, max_len + 1):
        for seq in itertools.product(range(n_actions), repeat=L):
            rows.append(list(seq) + [-1] * (max_len - L))
    return np.array(rows, np.int8)


def cartpole_fiber_successors(zgrid: Grid, plans, forces, param_box: dict, x_limit: float = 2.4,
                              params: CartPoleParams = NOMINAL, inflate=None, theta_offset=None, starts=None,
                              q_gain=None, v_offset=None, w_offset=None, tables=None):
    """Successors of plans from every (ẋ, θ, θ̇) cell, with the cart position x kept exact.

    For :mod:`shieldkit.safety.cells_fibered`: the cart position never enters the dynamics, so a
    cell is a z-cell Z over (ẋ, θ, θ̇) and x is carried as a real number.  From x and any z ∈ Z,
    plan p ends in a z-cell of the index box [zlo, zhi] and at x + s with s ∈ [s_lo, s_hi], and
    every intermediate cart position lies in [−x_limit, x_limit] if x ∈ [c_lo, c_hi].

    ``theta_offset``: only the part of that start set in the true θ cell k + o (the shield's
    measured cell k, a true state in cell k + o; see :func:`pole_plan_tables`).

    ``inflate`` (3,): the start set of each z-cell is the cell ⊕ inflate (clipped to the grid):
    with the measurement bound δ (plus float32 rounding) these are the successors of every true
    state that can be *measured* in the cell.

    ``starts``: three (lo, hi) arrays, explicit start intervals per z axis (ẋ, θ, θ̇) instead
    of the cells (the start sets are their products, ``inflate`` unused; the result is over
    their (n_ẋ, n_θ, n_θ̇) product in C order; the index boxes still count ``zgrid``'s cells).

    ``tables``: the :func:`pole_plan_tables` of these arguments, computed once and reused across
    ``v_offset`` values (they do not depend on it).

    ``v_offset``, ``w_offset``: likewise, only the part in the true ẋ (or q) cell i + o, θ̇ cell
    j + o (``starts`` unused).

    ``q_gain`` k: ``zgrid`` is over (q, θ, θ̇), q = ẋ + k θ̇ (:mod:`shieldkit.safety.cells_qcoord`;
    the cart rows of the tables are then q's and x's increments, the same index arithmetic).

    Returns:
        dict of arrays over (z cells, P): ``zlo``/``zhi`` (…, 3) int16, ``valid`` (pole within
        θ limits and the end box inside the z-grid), ``s_lo``/``s_hi``, ``c_lo``/``c_hi``.
    """
    if zgrid.dim != 3:
        raise ConfigError(f"fiber grid: need a 3-d (x_dot, theta, theta_dot) grid, got {zgrid.dim}")
    g4 = Grid(np.r_[-x_limit, zgrid.lo], np.r_[x_limit, zgrid.hi], np.r_[1, zgrid.shape])
    infl = np.zeros(4) if inflate is None else np.r_[0.0, np.asarray(inflate, float)]
    v_max = 0.0 if q_gain is None else float(zgrid.hi[0] - zgrid.lo[0] + abs(q_gain) * (zgrid.hi[2] - zgrid.lo[2]))
    if starts is None:
        t = tables if tables is not None else pole_plan_tables(
            g4, plans, forces, param_box, params, inflate=infl, theta_offset=theta_offset, q_gain=q_gain,
            v_max=v_max, w_offset=w_offset)
        nv, nt, nw = (int(s) for s in zgrid.shape)
        vl, vh = start_intervals(g4, 1, infl)
        if v_offset is not None:  # the part of C ⊕ δ inside the true ẋ (q) cell i + o
            vl, vh, vvoid = offset_part(g4, 1, vl, vh, v_offset)
    else:
        from shieldkit.safety.intervals import param_dict

        (vl, vh), (tl, th), (wl, wh) = ((_down(np.asarray(a, float)), _up(np.asarray(b, float))) for a, b in starts)
        pa = np.atleast_2d(np.asarray(plans, np.int64))
        TL, WL = np.meshgrid(tl, wl, indexing="ij")
        TH, WH = np.meshgrid(th, wh, indexing="ij")
        flat = pole_plan_boxes(TL.ravel(), TH.ravel(), WL.ravel(), WH.ravel(), pa, np.asarray(forces, float),
                               param_dict(params, param_box), params.tau, (g4.lo[2], g4.hi[2]), q_gain=q_gain,
                               v_max=v_max)
        t = {k: v.reshape((tl.size, wl.size) + v.shape[1:]) for k, v in flat.items()}
        t["length"] = (pa >= 0).sum(axis=1)
        nv, nt, nw = vl.size, tl.size, wl.size
    tau = params.tau
    L = t["length"]
    P = L.size
    shape = (nv, nt, nw, P)
    out = {k: np.empty(shape + (3,), np.int16) for k in ("zlo", "zhi")}
    for k in ("s_lo", "s_hi", "c_lo", "c_hi"):
        out[k] = np.empty(shape)
    valid = np.broadcast_to(t["theta_ok"][None], shape).copy()
    if starts is None and v_offset is not None:
        valid &= ~vvoid[:, None, None, None]
    for p in range(P):
        Lp = int(L[p])
        # x_j − x ∈ [jτẋ_lo + D_x(j)_lo, jτẋ_hi + D_x(j)_hi]
        sj_lo = np.stack([_down(_down(j * tau * vl)[:, None, None] + t["dx_lo"][None, :, :, p, j])
                          for j in range(1, Lp + 1)])
        sj_hi = np.stack([_up(_up(j * tau * vh)[:, None, None] + t["dx_hi"][None, :, :, p, j])
                          for j in range(1, Lp + 1)])
        out["s_lo"][..., p], out["s_hi"][..., p] = sj_lo[-1], sj_hi[-1]
        out["c_lo"][..., p] = _up(-x_limit - sj_lo.min(axis=0))
        out["c_hi"][..., p] = _down(x_limit - sj_hi.max(axis=0))
        j0, j1, jok = axis_index(g4, 1, _down(vl[:, None, None] + t["dv_lo"][None, :, :, p, Lp]),
                                 _up(vh[:, None, None] + t["dv_hi"][None, :, :, p, Lp]))
        k0, k1, kok = axis_index(g4, 2, t["pole_lo"][..., p, 0], t["pole_hi"][..., p, 0])
        l0, l1, lok = axis_index(g4, 3, t["pole_lo"][..., p, 1], t["pole_hi"][..., p, 1])
        out["zlo"][..., p, 0], out["zhi"][..., p, 0] = j0, j1
        out["zlo"][..., p, 1], out["zhi"][..., p, 1] = k0[None], k1[None]
        out["zlo"][..., p, 2], out["zhi"][..., p, 2] = l0[None], l1[None]
        valid[..., p] &= jok & (kok & lok)[None]
    n = nv * nt * nw
    res = {k: v.reshape((n, P) + v.shape[4:]) for k, v in out.items()}
    res["valid"] = valid.reshape(n, P)
    return res

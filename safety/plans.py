r"""Backup plans: a k-step open-loop certificate for the sampled two-action loop.

Why.  Under ±10 N bang-bang at dt = 0.02 no quadratic V(c) is one-step invariant once the
sensor noise flips the action near the switching surface (DESIGN §7; measured: the best
pointwise worst-case V(x⁺)/c over a 10-parameter search of P is ≈ 1.01 with δθ = 0.01).
Two things break it: the chattering kick (a quadratic term u²bᵀPb per step that no
decrease beats near the surface) and the noise (it picks the wrong action there).  Both
go away over a few steps of an *open-loop* action sequence started from one measurement:
alternating pushes cancel their kicks, and the noise enters once, at the start, instead of
every step.  Pointwise, plans of 5–6 steps return from every sampled boundary state to
V ≤ 0.8·c (pole mass 0.08–0.12, δ = (0, 0, 0.01, 0.01)).

**Certificate.**  Safe set S = V(c) = {x : xᵀPx ≤ c} inside the state constraints X
(|x| ≤ 2.4 m, |θ| ≤ 0.2095 rad).  Every measured grid cell m that a true state of S can be
measured in carries a *plan* a_1 … a_k (k ≤ H, constant actions) such that for every true
start x_0 ∈ S whose measurement lies in m, every true parameter vector in the box:

    x_1, …, x_k ∈ X            (no termination mid-plan)
    x_k ∈ S                    (back in the safe set when the plan ends).

Plans of length 1 are the classic one-step table.  The runtime shield
(:mod:`shieldkit.safety.shield`) keeps the agent's proposal when it is one-step admissible
(``one_step[m, a]``: x⁺ ∈ S for every such start) and otherwise commits to the cell's plan,
executing it to the end without looking at the (noisy) measurements.  By induction the true
state is in S at every decision and in X at every step: zero terminations.

**Bounds (sound, per measured cell and action sequence; docs/soundness.md).**  The start
set is a zonotope x_0 = x_c + G d, d ∈ [−1, 1]^q, with G = [T⁻¹ diag(h_y), diag(δ + r)] (the
cell in grid coordinates y = T x, the noise box and the float32 rounding r of the
observation).  The parameter box is covered by sub-boxes p_s + diag(r_p) d_p, |d_p| ≤ 1; the
parameters are interval variables, not samples.  Per sub-box the center trajectory
z_j = F(z_{j−1}, a_j; p_s), z_0 = x_c, and M_j = J_j M_{j−1} + [0, ∂F/∂p·diag(r_p)]
(J_j = ∂F/∂x at (z_{j−1}, p_s); the last columns are the parameter directions) give

    x_j = z_j + M_j [d; d_p] + ε_j,   |ε_j| ≤ e_j := |J_j| e_{j−1} + ρ_j + η_j,

where ρ_j is the Lagrange remainder (rows 1 and 3: ½ Δᵀ H̄ Δ with Δ = (|M_{j−1}[G,0]|1 +
e_{j−1} in θ, θ̇; r_p) and H̄ the interval enclosure of the Hessian in (θ, θ̇, p) over the
region |θ| ≤ θ_max + m, |θ̇| ≤ θ̇_max, p in the box (:mod:`shieldkit.safety.lipschitz`)) and
η_j the stated floating-point floor.  The remainder needs the segment from (z_{j−1}, p_s) to
(x_{j−1}, p) in that region: the box check keeps the true states in it, and every z_j and
every start center is required to lie in it too.  Then

* **return**, the smallest of three sound bounds: (i) increment form (keeps the cell size out at
  first order, decisive at the boundary of S):
  V(x_k) − V(x_0) ≤ V(z_k) − V(x_c) + |w|ᵀ1 + sup_{|d|≤1} dᵀQd + 2|Pz_k|ᵀe_k
  + 2(|P||M_kG|1)ᵀe_k + e_kᵀ|P|e_k with w = 2(GᵀM_kᵀPz_k − GᵀPx_c),
  Q = GᵀM_kᵀPM_kG − GᵀPG; so V(x_k) ≤ min(c, V_max) + that ≤ c is required (V_max the
  largest V on the start zonotope).  The absolute bound (‖z_k‖_P + ‖|M_kG|1 + e_k‖_{|P|})²
  ≤ c and (iii) the direct form V(z_k) + |2GᵀM_kᵀPz_k|ᵀ1 + sup_{|d|≤1} dᵀGᵀM_kᵀPM_kGd + (the
  same ε terms), decisive inside S where V(x_0) is well below c, are used where tighter.
* **constraints**: |x_{j,i}| ≤ min(|z_{j,i}| + (|M_jG|1)_i + e_{j,i},
  b_i + |z_j − x_c|_i + (|(M_j − I)G|1)_i + e_{j,i}) with b_i = sqrt(c (P⁻¹)_ii) (x_0 ∈ S)
  must respect X, and (θ, θ̇) must stay in the region on which H̄ and D̄_p were computed.

Everything is checked for every parameter sub-box, the worst case taken; every final
comparison keeps the relative slack ``SLACK``.  No sampled constant or safety factor enters.
Plans are found by iterative deepening over the 2 + 4 + … + 2^H sequences with
the cells that already have a plan dropped, chunked over cells and mapped over
:mod:`shieldkit.safety.backends`.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field, replace

import numpy as np

from shieldkit.safety.backends import map_chunks
from shieldkit.safety.certify.bounds import box_quad_sup as _box_quad_sup
from shieldkit.safety.certify.geometry import (
    cartpole_state_bounds,
    certification_grid,
    constraint_level,
    resolve_transform,
)
from shieldkit.safety.grid import Grid
from shieldkit.safety.lipschitz import (
    _eval_point_entries,
    global_derivative_bound,
    hessian_enclosure,
)
from shieldkit.synthesis.errors import CertificationError, ConfigError
from shieldkit.synthesis.plan_lyapunov import PLAN_P  # noqa: F401  (re-exported: the plan certificate's default P)
from shieldkit.synthesis.plant import CartPoleParams, step
from shieldkit.synthesis.validate import check_noise as _noise
from shieldkit.synthesis.validate import check_P as _check_P
from shieldkit.synthesis.validate import param_intervals as _param_intervals
from shieldkit.synthesis.validate import params_of as _params_of

#: relative slack of every final float comparison (V ≤ c, |x_i| ≤ limit): the computed
#: quadratic forms and bounds carry a relative error below ~1e-13 (a few dozen flops on
#: terms of size ≤ 10²·c), so 1e-9 is a stated, generous margin (docs/soundness.md)
SLACK = 1e-9
#: absolute + relative floor added to the error e_j each step for the float computation of
#: z_j, J_j and M_j and for the env's own float64 step (≤ ~3e-13 for magnitudes ≤ 10²)
FP_FLOOR = 1e-12
#: float32 observations: |fl32(v) − v| ≤ 2⁻²⁴|v|, twice (env cast, then the noise wrapper's)
F32_REL = 2.0**-23



@dataclass(frozen=True)
class PlanCertificate:
    """Outcome of :func:`certify_backup_plans` (module docstring for the semantics).

    Attributes:
        P: (4, 4) Lyapunov matrix; c: the certified level (0 when not certified).
        grid: measured-cell grid in coordinates y = T x (``transform`` T, None = identity).
        plan: (cells, H) int8 action indices, −1 padded; plan_length: (cells,) int8, 0 where
            the cell is not needed (no state of S is measured there) or has no plan.
        one_step: (cells, k) bool, action a keeps every start of the cell in S for one step.
        one_step_decrease: (cells, k) bool, one_step and V strictly decreases (mode "decrease").
        upper_next_v: (cells, k) certified bound of V(x⁺) over the cell's starts in S (inf: none).
        plan_ratio: (cells,) certified bound of V at the end of the cell's plan, / c (inf: no plan).
        needed: (cells,) bool.  certified: every needed cell has a plan.
        reset_box: r of the extra start box R = [−r, r]⁴; in the cells a state of R can be
            measured in, plans and one-step bits hold for every start in S ∪ R.
            reset_covered: certified, and every measurement of R lies in the grid.
    """

    P: np.ndarray
    c: float
    c_tried: float
    grid: Grid
    transform: np.ndarray | None
    noise: np.ndarray
    forces: np.ndarray
    horizon: int
    plan: np.ndarray
    plan_length: np.ndarray
    one_step: np.ndarray
    one_step_decrease: np.ndarray
    needed: np.ndarray
    upper_next_v: np.ndarray
    plan_ratio: np.ndarray
    certified: bool
    worst_return_ratio: float
    n_needed: int
    n_failed: int
    failures: list
    region: dict
    levels_tried: list
    timing: dict = field(default_factory=dict)
    param_box: dict = field(default_factory=dict)
    reset_box: float = 0.0
    reset_covered: bool = False

    @property
    def empty(self) -> bool:
        return not self.c > 0

    def cell_of(self, states) -> np.ndarray:
        x = np.asarray(states, float)
        y = x if self.transform is None else x @ self.transform.T
        return self.grid.cell_index(y)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The artifact arrays of a plan-table backup (docs/artifact.md)."""
        k = self.forces.size
        bits = (1 << np.arange(k)).astype(np.uint8)
        has = self.plan_length > 0
        out = {
            "cell_plan": self.plan.astype(np.int8),
            "cell_plan_length": self.plan_length.astype(np.int8),
            "cell_backup": np.where(has, self.plan[:, 0], -1).astype(np.int8),
            "cell_admissible": (self.one_step.astype(np.uint8) * bits).sum(axis=1).astype(np.uint8),
            "cell_admissible_decrease": (self.one_step_decrease.astype(np.uint8) * bits).sum(axis=1).astype(np.uint8),
            "cell_upper_next_v": np.asarray(self.upper_next_v, float),
            "cell_plan_margin": np.where(has, self.c * (1.0 - self.plan_ratio), -np.inf),
            "noise_bound": np.asarray(self.noise, float),
            "P": np.asarray(self.P, float),
            **self.grid.to_arrays(),
        }
        if self.transform is not None:
            out["grid_transform"] = np.asarray(self.transform, float)
        return out

    def length_histogram(self) -> dict[str, int]:
        """Needed cells per plan length; string keys, as JSON (and the manifest) keeps them."""
        L = self.plan_length[self.needed]
        return {str(k): int((L == k).sum()) for k in range(0, self.horizon + 1) if (L == k).any()}

    def summary(self) -> dict:
        return {"c": self.c, "c_tried": self.c_tried, "certified": self.certified, "horizon": self.horizon,
                "n_cells": int(self.grid.n_cells), "n_needed": self.n_needed, "n_failed": self.n_failed,
                "worst_return_ratio": self.worst_return_ratio, "plan_lengths": self.length_histogram(),
                "one_step_fraction": float(self.one_step[self.needed].any(axis=1).mean()) if self.n_needed else 0.0,
                "levels_tried": self.levels_tried, "region": self.region, "timing": self.timing,
                "reset_box": self.reset_box, "reset_covered": self.reset_covered}


@dataclass(frozen=True)
class _PlanCtx:
    P: np.ndarray
    absP: np.ndarray
    c: float
    grid: Grid
    Tinv: np.ndarray
    G: np.ndarray  # (4, q) start-set generators per unit cell-offset (x coordinates)
    forces: np.ndarray
    params: CartPoleParams
    S: np.ndarray  # (ns, 4) parameter sub-box centers (all 4 parameters)
    pidx: np.ndarray  # (r,) indices of the uncertain parameters
    rp: np.ndarray  # (r,) sub-box half widths of the uncertain parameters
    H1: np.ndarray  # (2 + r, 2 + r) Hessian enclosure of row 1 in (θ, θ̇, p_unc)
    H3: np.ndarray
    bound: np.ndarray  # (4,) |x_i| limit of the true states (inf = none); includes the region
    valid: np.ndarray  # (4,) |z_i| limit of the Taylor points (the derivative-bound region)
    sb: np.ndarray  # (4,) half widths of the bounding box of the start region S ∪ R (outward)
    horizon: int
    reset: float = 0.0  # half width r of the extra start box R = [−r, r]⁴ (0: none)
    reset_vmax: float = np.inf  # max(c, max over R of V)


def _quad(P, x):
    return np.einsum("...i,ij,...j->...", x, P, x)


def _step_node(ctx, z, MG, e, a):
    """Advance (z (n, s, 4), MG (n, s, 4, q + r), e (n, s, 4)) by action a at every parameter sub-box.

    The last r columns of MG are the parameter directions: p = p_s + diag(rp) d_p.
    """
    n, ns = z.shape[:2]
    S = ctx.S
    u = float(ctx.forces[a])
    V7 = np.column_stack([
        z[..., 2].ravel(), z[..., 3].ravel(), np.full(n * ns, u),
        np.tile(S[:, 0], n), np.tile(S[:, 1], n), np.tile(S[:, 2], n), np.tile(S[:, 3], n),
    ])
    ent = _eval_point_entries(ctx.params.tau, ctx.params.gravity, V7).reshape(n, ns, 14)
    tau = ctx.params.tau
    J = np.broadcast_to(np.eye(4), (n, ns, 4, 4)).copy()
    J[..., 0, 1] = tau
    J[..., 2, 3] = tau
    J[..., 1, 2], J[..., 1, 3], J[..., 3, 2] = ent[..., 0], ent[..., 1], ent[..., 2]
    J[..., 3, 3] = 1.0 + ent[..., 3]
    q = MG.shape[-1] - ctx.pidx.size
    absMG1 = np.abs(MG).sum(-1)
    delta = absMG1 + e  # |x_{j-1} - z_{j-1}| bound
    # Lagrange remainder in (θ, θ̇, p_unc): the segment from (z, p_s) to (x, p) lies in the region
    D = np.concatenate([delta[..., 2:4], np.broadcast_to(ctx.rp, (n, ns, ctx.rp.size))], axis=-1)
    rho = np.zeros_like(e)
    rho[..., 1] = 0.5 * _quad(ctx.H1, D)
    rho[..., 3] = 0.5 * _quad(ctx.H3, D)
    z1 = step(z, u * S[None, :, 3], ctx.params, masspole=S[None, :, 0], length=S[None, :, 1], masscart=S[None, :, 2])
    absJ = np.abs(J)
    fp = FP_FLOOR * (1.0 + np.abs(z) + np.abs(z1) + np.matmul(absJ, (absMG1 + e)[..., None])[..., 0])
    e1 = np.matmul(absJ, e[..., None])[..., 0] + rho + fp
    MG1 = np.matmul(J, MG)
    # first-order parameter directions: ∂F/∂p (rows 1, 3) times the sub-box half widths
    MG1[..., 1, q:] += ent[..., 4 + ctx.pidx] * ctx.rp
    MG1[..., 3, q:] += ent[..., 8 + ctx.pidx] * ctx.rp
    return z1, MG1, e1


def _node_checks(ctx, xc, z, MG, e, vmax0):
    """(box_ok, return_ok, return_ratio, decrease_ok), each (n,), worst over parameter samples."""
    G = ctx.G
    absG1 = np.abs(MG).sum(-1)  # (n, s, 4)
    zlo, zhi = z - absG1 - e, z + absG1 + e
    # x_j = x_0 + (x_j - x_0) with x_0 in the start box ∩ S's bounding box
    g1 = np.abs(G).sum(-1)
    lo0 = np.maximum(xc - g1, -ctx.sb)[:, None, :]
    hi0 = np.minimum(xc + g1, ctx.sb)[:, None, :]
    dd = np.abs(MG - G).sum(-1) + e
    dz = z - xc[:, None, :]
    lo = np.maximum(zlo, lo0 + dz - dd)
    hi = np.minimum(zhi, hi0 + dz + dd)
    ub = np.maximum(np.abs(lo), np.abs(hi))
    # true states in X and in the region; the Taylor points z_j in the derivative-bound region
    box_ok = np.all(ub <= ctx.bound * (1 - SLACK), axis=(1, 2)) & np.all(np.abs(z) <= ctx.valid, axis=(1, 2))
    P, aP = ctx.P, ctx.absP
    Pz = z @ P
    PMG = np.matmul(P, MG)
    MGt = np.swapaxes(MG, -1, -2)
    w = 2 * (np.matmul(MGt, Pz[..., None])[..., 0] - (xc @ P @ G)[:, None, :])
    MPM = np.matmul(MGt, PMG)
    Q = MPM - (G.T @ P @ G)[None, None]
    Q = (Q + np.swapaxes(Q, -1, -2)) / 2
    q = G.shape[1]
    err = 2 * np.sum(np.abs(Pz) * e, -1) + 2 * np.sum((absG1 @ aP) * e, -1) + _quad(aP, e)
    base = _quad(P, z) - _quad(P, xc)[:, None] + np.abs(w).sum(-1) + err
    cap = vmax0[:, None]  # V(x_0) ≤ cap for every start (min(c, V_max) for starts in S)
    # sup of the quadratic part: the cheap elementwise bound first, the eigenvalue bound only
    # where it decides (both are sound; _box_quad_sup takes their minimum)
    eye = np.eye(q, dtype=bool)
    quad_b = np.where(eye, np.maximum(Q, 0.0), np.abs(Q)).sum(axis=(-1, -2))
    undecided = (cap + base + quad_b > ctx.c) & (cap + base <= ctx.c)
    if undecided.any():
        quad_b[undecided] = _box_quad_sup(Q[undecided], np.ones(q))
    nxt_inc = cap + base + quad_b
    nz = np.sqrt(np.maximum(_quad(P, z), 0.0))
    nxt_abs = (nz + np.sqrt(_quad(aP, absG1 + e))) ** 2
    # direct form: V(z + MG d + ε) with the exact linear term and the box sup of the quadratic
    # (tighter than the increment form on cells inside S, where V(x_0) is well below c)
    lin = 2 * np.abs(np.matmul(MGt, Pz[..., None])[..., 0]).sum(-1)
    q_b = np.abs(MPM).sum(axis=(-1, -2))
    nxt_q = _quad(P, z) + lin + q_b + err
    undecided = (nxt_q > ctx.c) & (_quad(P, z) + lin + err <= ctx.c)
    if undecided.any():
        nxt_q[undecided] = (_quad(P, z) + lin + err)[undecided] + _box_quad_sup(
            (MPM[undecided] + np.swapaxes(MPM[undecided], -1, -2)) / 2, np.ones(q))
    nxt = np.minimum(np.minimum(nxt_inc, nxt_abs), nxt_q).max(axis=1)
    dec = np.all(base + quad_b < -SLACK * ctx.c, axis=1)  # V(x_j) < V(x_0) for every start (stability, mode decrease)
    return box_ok, box_ok & (nxt <= ctx.c * (1 - SLACK)), nxt / ctx.c, box_ok & dec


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


def _box_vmax(P, r: float) -> float:
    """max of xᵀPx over the box [−r, r]⁴ (a convex function: the largest vertex value)."""
    corners = np.array(list(itertools.product((-r, r), repeat=P.shape[0])))
    return float(_quad(P, corners).max())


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


def _param_subboxes(params, param_box, n_param: int):
    """Sub-box centers S (ns, 4), uncertain indices (r,) and half widths (r,) covering the box."""
    if not 1 <= int(n_param) <= 16:
        raise ConfigError(f"n_param: sub-boxes per uncertain parameter must be in 1..16, got {n_param}")
    pint = _param_intervals(params, param_box)
    pidx = np.flatnonzero(pint[:, 1] > pint[:, 0])
    half = (pint[pidx, 1] - pint[pidx, 0]) / (2 * n_param) * (1 + 1e-12)  # cover the box despite rounding
    axes = [[(lo + hi) / 2] for lo, hi in pint]
    for k, i in enumerate(pidx):
        axes[i] = list(pint[i, 0] + (2 * np.arange(n_param) + 1) * (pint[i, 1] - pint[i, 0]) / (2 * n_param))
        assert half[k] > 0
    return np.array(list(itertools.product(*axes))), pidx, half


def _start_generators(Tinv, T, hy, noise, rounding):
    """Generators (4, q) of measured cell ⊕ noise box ⊕ float32 rounding box, in x coordinates.

    Components with noise get one generator δ_i + r_i; the rounding r_i of noise-free components
    is folded into the cell half widths (x = T⁻¹y + r ⇒ |Tx − y_c| ≤ h_y + |T| r), which adds no
    generator to split.
    """
    has = noise > 0
    fold = np.where(has, 0.0, rounding)
    hy = hy + np.abs(T) @ fold
    cols = [Tinv @ np.diag(hy)] + ([np.diag(noise + rounding)[:, has]] if has.any() else [])
    return np.concatenate(cols, axis=1)


def certify_backup_plans(
    P, c=None, cells=16, forces=(-10.0, 10.0), plant=CartPoleParams, param_box=None, noise=None,
    horizon: int = 6, level_fractions=(0.95, 0.9, 0.85, 0.8, 0.7, 0.6, 0.5), transform="cholesky",
    n_param: int = 1, backend: str = "local", n_workers: int = 2,
    ray_address: str | None = None, chunk_size: int = 4096, theta_dot_margin: float = 1.5,
    theta_margin: float = 0.03, float32_obs: bool = True, reset_box: float = 0.05,
    require_nonempty: bool = False, progress=None, n_fail_report: int = 10, max_split: int = 4,
) -> PlanCertificate:
    """Certify per-cell backup plans for V(c) (module docstring).

    Args:
        P: (4, 4) SPD.  c: level to certify; None tries ``level_fractions`` × the constraint
            level (largest first) and returns the first that certifies.
        cells: cells per dimension of the measured-cell grid (in coordinates y = T x).
        forces: force (N) of each discrete action.  plant: nominal parameters.
        param_box: true-parameter intervals (keys of ``PARAM_NAMES``).  noise: (4,) δ.
        horizon: longest plan H.  n_param: sub-boxes per uncertain parameter (each its own
            center trajectory; the parameter enters every bound as an interval).
        theta_dot_margin: the derivative bounds hold for |θ̇| up to this factor times S's θ̇
            half width (plus δ); theta_margin: and for |θ| ≤ θ_max + this (rad), so that the
            center trajectories (Taylor points) may lean past θ_max.  Plans whose true states
            or Taylor points leave that region fail.
        float32_obs: add the float32 rounding of the observation (Gymnasium returns float32)
            to the noise box.
        reset_box: half width r of the env's reset box R = [−r, r]⁴ (CartPole-v1: 0.05), an
            extra start set: cells that a reset state can be measured in get plans and
            one-step bits valid for every start in (cell ⊕ δ) ∩ (S ∪ R), so every episode
            starts covered even where R leaves S.  0 disables it.
    """
    t0 = time.perf_counter()
    P = _check_P(P, 4)
    noise = _noise(noise, 4)
    params = _params_of(plant)
    forces = np.asarray(forces, float).ravel()
    if not 1 <= forces.size <= 8:
        raise ConfigError(f"forces: need 1 to 8 discrete actions, got {forces.size}")
    if not 1 <= int(horizon) <= 10:
        raise ConfigError(f"horizon: must be in 1..10, got {horizon}")
    reset = float(reset_box)
    if not 0.0 <= reset <= 0.5:
        raise ConfigError(f"reset_box: half width must be in [0, 0.5], got {reset_box}")
    if not 0.0 <= float(theta_margin) <= 0.5:
        raise ConfigError(f"theta_margin: must be in [0, 0.5] rad, got {theta_margin}")
    T = resolve_transform(transform, P)
    Tm = np.eye(4) if T is None else T
    Tinv = np.linalg.inv(Tm)
    Pinv = np.linalg.inv(P)
    sbounds = cartpole_state_bounds(params)
    c_cap = constraint_level(P, sbounds)
    levels = [float(c)] if c is not None else [f * c_cap for f in level_fractions]
    if levels[0] > c_cap * (1 + 1e-12):
        raise ConfigError(f"c: {levels[0]:.4g} exceeds the constraint level {c_cap:.4g} (V(c) must fit X)")
    # float32 observation rounding: |obs − (x + n)| ≤ 2⁻²³ (|x| + δ), |x| ≤ S's box at c_cap
    rounding = F32_REL * (np.sqrt(c_cap * np.diag(Pinv)) + noise) if float32_obs else np.zeros(4)
    # region of the derivative bounds: |θ| ≤ θ_max + margin, a θ̇ band around V(c_cap), the box
    th_max = params.theta_threshold
    th_valid = th_max + float(theta_margin)
    thd_max = theta_dot_margin * float(np.sqrt(c_cap * Pinv[3, 3])) + noise[3] + rounding[3]
    S, pidx, rp = _param_subboxes(params, param_box, n_param)
    deriv = global_derivative_bound((-th_valid, th_valid), (-thd_max, thd_max), forces, params, param_box)
    H1, H3 = hessian_enclosure(deriv.dE, pidx)
    bound = np.full(4, np.inf)
    for i, b in sbounds.items():
        bound[i] = b
    bound[2] = min(bound[2], th_max)
    bound[3] = thd_max
    valid = np.array([np.inf, np.inf, th_valid, thd_max])
    timing = {"bounds_s": time.perf_counter() - t0}
    # numbers only (stored as floats); the Hessian is an interval enclosure, no safety factor
    region = {"theta_max": th_max, "theta_valid": th_valid, "theta_dot_max": thd_max,
              "param_subboxes": int(n_param), "obs_rounding_max": float(rounding.max()), "slack": SLACK}
    tried = []
    result = None
    for lev in levels:
        t1 = time.perf_counter()
        grid = certification_grid(P, noise + rounding, cells=cells, c_max=lev, params=params, transform=T)
        G = _start_generators(Tinv, Tm, grid.half_widths, noise, rounding)  # measured cell ⊕ noise box
        sb = np.maximum(np.sqrt(lev * np.diag(Pinv)), reset) * (1 + SLACK)
        ctx = _PlanCtx(P=P, absP=np.abs(P), c=float(lev), grid=grid, Tinv=Tinv, G=G, forces=forces, params=params,
                       S=S, pidx=pidx, rp=rp, H1=H1, H3=H3, bound=bound, valid=valid, sb=sb, horizon=int(horizon),
                       reset=reset, reset_vmax=max(float(lev), _box_vmax(P, reset)))
        # every measurement of a reset state must fall in the grid
        corners = np.array(list(itertools.product((-1.0, 1.0), repeat=4)))
        reset_meas = (corners * reset)[:, None, :] + (corners * (noise + rounding))[None]
        reset_in_grid = bool(np.all(grid.cell_index(reset_meas.reshape(-1, 4) @ Tm.T) >= 0)) if reset > 0 else True
        needed = _needed_cells(P, grid, Tinv, G, lev, reset)
        plan = np.full((grid.n_cells, horizon), -1, np.int8)
        length = np.zeros(grid.n_cells, np.int8)
        one = np.zeros((grid.n_cells, forces.size), bool)
        one_dec = np.zeros((grid.n_cells, forces.size), bool)
        upper = np.full((grid.n_cells, forces.size), np.inf)
        ratio = np.full(grid.n_cells, np.nan)
        todo = np.flatnonzero(needed)
        for split in _split_schedule(P, G, max_split):
            if todo.size == 0:
                break
            per = max(1, chunk_size // int(np.prod(split)))
            chunks = [todo[s : s + per] for s in range(0, todo.size, per)]
            parts = map_chunks(_plan_chunk, ctx, [(ch, split) for ch in chunks], backend, n_workers, ray_address)
            for ch, (p_, l_, o_, od_, u_, r_, v_) in zip(chunks, parts, strict=True):
                upper[ch] = np.minimum(upper[ch], u_)
                needed[ch[v_]] = False
                got = l_ > 0
                plan[ch[got]], length[ch[got]], ratio[ch[got]] = p_[got], l_[got], r_[got]
                one[ch] |= o_  # a finer split is a tighter (still sound) bound
                one_dec[ch] |= od_
                ratio[ch[~got]] = r_[~got]
            todo = todo[(length[todo] == 0) & needed[todo]]
            if progress is not None:
                progress({"c": float(lev), "split": [int(v) for v in split], "n_needed": int(needed.sum()), "n_left": int(todo.size)})
        failed = needed & (length == 0)
        ok = not failed.any()
        fi = np.flatnonzero(failed)
        order = fi[np.argsort(-np.nan_to_num(ratio[fi], posinf=1e9))[:n_fail_report]]
        failures = [((grid.centers(np.array([i]))[0] @ Tinv.T).tolist(), float(ratio[i])) for i in order]
        worst = float(np.nanmax(np.where(length > 0, ratio, np.nan))) if (length > 0).any() else float("nan")
        entry = {"c": float(lev), "n_needed": int(needed.sum()), "n_failed": int(failed.sum()),
                 "seconds": time.perf_counter() - t1}
        tried.append(entry)
        if progress is not None:
            progress(entry)
        result = dict(c=float(lev) if ok else 0.0, c_tried=float(lev), grid=grid, plan=plan, plan_length=length,
                      one_step=one & needed[:, None], one_step_decrease=one_dec & needed[:, None], needed=needed,
                      upper_next_v=upper, plan_ratio=np.where(length > 0, ratio, np.inf), certified=ok, worst_return_ratio=worst,
                      n_needed=int(needed.sum()), n_failed=int(failed.sum()), failures=failures,
                      reset_box=reset, reset_covered=bool(ok and reset > 0 and reset_in_grid))
        if ok:
            break
    timing["total_s"] = time.perf_counter() - t0
    if require_nonempty and not result["certified"]:
        raise CertificationError(
            f"no backup-plan certificate: at every level tried some measured cells have no plan of length "
            f"<= {horizon} (last: {result['n_failed']} of {result['n_needed']} at c = {result['c_tried']:.4g}); "
            "increase the horizon or the grid, or reduce the noise/uncertainty")
    return PlanCertificate(P=P, transform=T, noise=noise, forces=forces, horizon=int(horizon), region=region,
                           levels_tried=tried, timing=timing, param_box={k: list(v) for k, v in (param_box or {}).items()},
                           **result)


__all__ = ["PlanCertificate", "certify_backup_plans"]

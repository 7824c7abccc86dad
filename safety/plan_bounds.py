r"""Sound per-node bounds of the plan certificate (the kernels of :mod:`shieldkit.safety.plans`).

One *node* is a start zonotope pushed through a prefix of an action sequence, per parameter
sub-box: center trajectory z_j, generator matrix M_j G (cell, noise and parameter directions)
and the componentwise error bound e_j (Lagrange remainder, float floor, and the additive
model-error set w_j when one is given).  :func:`_step_node` advances a node by one constant
action; :func:`_node_checks` turns a node into the box, return and one-step decrease verdicts
and the bounds the k-step decrease needs (:func:`decrease_requirement`).  The argument is in :mod:`shieldkit.safety.plans` and
docs/soundness.md; every bound here is an enclosure, every final comparison keeps ``SLACK``.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from shieldkit.safety.certify.bounds import box_quad_sup as _box_quad_sup
from shieldkit.safety.grid import Grid
from shieldkit.safety.lipschitz import _eval_point_entries
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import CartPoleParams, step
from shieldkit.synthesis.validate import param_intervals as _param_intervals

#: relative slack of every final float comparison (V ≤ c, |x_i| ≤ limit): the computed
#: quadratic forms and bounds carry a relative error below ~1e-13 (a few dozen flops on
#: terms of size ≤ 10²·c), so 1e-9 is a stated, generous margin (docs/soundness.md)
SLACK = 1e-9
#: absolute + relative floor added to the error e_j each step for the float computation of
#: z_j, J_j and M_j and for the env's own float64 step (≤ ~3e-13 for magnitudes ≤ 10²)
FP_FLOOR = 1e-12
#: float32 observations: |fl32(v) − v| ≤ 2⁻²⁴|v|, twice (env cast, then the noise wrapper's)
F32_REL = 2.0**-23
#: ε of the k-step decrease trade-off reported with every certificate (c_0 for each, on the
#: plans the search chose)
EPS_GRID = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2)

#: the additive one-step model error: ``w(lo (n, 4), hi (n, 4), force) -> (n, 4)``, an upper
#: bound of |x⁺ − F(x, u; p)| componentwise for every x in [lo, hi] (force: the commanded
#: action force, N); e.g. the GP band |μ| + βσ enclosed over the box (docs/soundness.md)
ModelError = Callable[[np.ndarray, np.ndarray, float], np.ndarray]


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
    model_error: ModelError | None = None  # additive per-step error set (None: the parameter box only)
    decrease_eps: float = 0.0  # ε of the k-step decrease the search prefers
    decrease_target: float = np.inf  # the search looks further for cells whose c_0 need exceeds this


def _quad(P, x):
    return np.einsum("...i,ij,...j->...", x, P, x)


def _model_error(ctx, lo, hi, u: float) -> np.ndarray:
    """w(enclosure of x_{j−1}) (n, s, 4), the box clipped to |x_i| ≤ bound_i: the true states
    of every node that is advanced satisfy it (the start region check for x_0, the parent's
    box check for later states)."""
    b = ctx.bound
    lo = np.clip(lo, -b, b)
    hi = np.clip(hi, -b, b)
    n, ns = lo.shape[:2]
    w = np.asarray(ctx.model_error(lo.reshape(-1, 4), hi.reshape(-1, 4), u), float)
    if w.shape != (n * ns, 4):
        raise ConfigError(f"model_error: must return ({n * ns}, 4) for {n * ns} boxes, got {w.shape}")
    if not np.all(np.isfinite(w) & (w >= 0)):
        raise ConfigError("model_error: must return finite bounds >= 0")
    return w.reshape(n, ns, 4)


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
    if ctx.model_error is not None:
        # x_j = F(x_{j−1}, u; p) + g with |g| ≤ w(enclosure of x_{j−1}): w joins e_j, so it
        # propagates through |J| and into the next step's Lagrange remainder (Δ = |MG|1 + e)
        e1 = e1 + _model_error(ctx, z - delta, z + delta, u)
    MG1 = np.matmul(J, MG)
    # first-order parameter directions: ∂F/∂p (rows 1, 3) times the sub-box half widths
    MG1[..., 1, q:] += ent[..., 4 + ctx.pidx] * ctx.rp
    MG1[..., 3, q:] += ent[..., 8 + ctx.pidx] * ctx.rp
    return z1, MG1, e1


class NodeVerdict(NamedTuple):
    """What one node certifies, per start (sub-)zonotope, worst case over the parameter sub-boxes.

    box_ok: true states in X and in the region at this step, Taylor points in the region;
    return_ok: box_ok and V(x_j) ≤ c; ratio: the bound of V(x_j) / c; decrease_ok: box_ok
    and V(x_j) < V(x_0) for every start; increment: bound of sup V(x_j) − V(x_0); next_v:
    bound of V(x_j).  All (n,).
    """

    box_ok: np.ndarray
    return_ok: np.ndarray
    ratio: np.ndarray
    decrease_ok: np.ndarray
    increment: np.ndarray
    next_v: np.ndarray


def _node_checks(ctx, xc, z, MG, e, vmax0) -> NodeVerdict:
    """The verdicts of the node (z, MG, e) (n, s, ·) whose starts have centers xc (n, 4) and
    V(x_0) ≤ vmax0 (n,) (:class:`NodeVerdict`)."""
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
    if np.isfinite(ctx.decrease_target):
        # the k-step decrease test inc + ε·V_max ≤ 0 (decrease_requirement) decides here too
        vm = np.minimum(cap, ctx.c)
        dec_need = -SLACK * ctx.c - ctx.decrease_eps * vm
        undecided |= (base + quad_b > dec_need) & (base <= dec_need) & (vm > ctx.decrease_target)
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
    inc = (base + quad_b).max(axis=1)
    dec = inc < -SLACK * ctx.c  # V(x_j) < V(x_0) for every start (stability, mode decrease)
    return NodeVerdict(box_ok, box_ok & (nxt <= ctx.c * (1 - SLACK)), nxt / ctx.c, box_ok & dec, inc, nxt)


def decrease_requirement(inc, next_v, vmax, vmin, eps: float, c: float) -> np.ndarray:
    """Smallest c_0 such that V(x_k) ≤ (1 − ε) V(x_0) for every start of the node with
    c_0 < V(x_0) ≤ c (n,); inc, next_v from :class:`NodeVerdict`, vmax / vmin (n,) bounds of V
    over the start (sub-)zonotope (vmax ≥ V ≥ vmin).  0 when the decrease holds for every start.

    Sound, each case: (a) inc + ε·min(vmax, c) ≤ 0 ⇒ V(x_k) ≤ V(x_0) − ε V(x_0) for every start
    with V(x_0) ≤ c; (b) next_v ≤ (1 − ε) vmin ⇒ V(x_k) ≤ (1 − ε) V(x_0); (c) else with
    c_0 ≥ next_v / (1 − ε), V(x_0) > c_0 gives (1 − ε) V(x_0) > next_v ≥ V(x_k), and with
    c_0 ≥ min(vmax, c) no start of the node has c_0 < V(x_0) ≤ c.  Comparisons keep SLACK.
    """
    if not 0.0 <= eps < 1.0:
        raise ConfigError(f"decrease_epsilon: must be in [0, 1), got {eps}")
    vm = np.minimum(vmax, c)
    keep = (1.0 - eps) * (1.0 - SLACK)
    ok = (inc + eps * vm <= -SLACK * c) | (next_v <= keep * vmin) | (vmin > c * (1 + SLACK))
    return np.where(ok, 0.0, np.minimum(vm, next_v / keep))



def _box_vmax(P, r: float) -> float:
    """max of xᵀPx over the box [−r, r]⁴ (a convex function: the largest vertex value)."""
    corners = np.array(list(itertools.product((-r, r), repeat=P.shape[0])))
    return float(_quad(P, corners).max())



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

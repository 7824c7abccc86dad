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
from shieldkit.safety.float_partials import point_entries
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import CartPoleParams, step
from shieldkit.synthesis.validate import param_intervals as _param_intervals

#: relative slack of every final float comparison (V ≤ c, |x_i| ≤ limit).  Half of it is the
#: proven float margin: :func:`fp_covered` checks, per node, that the float error of every
#: compared quantity is ≤ ½ SLACK · level (else the node is refused); the other half keeps
#: the comparison strict (docs/soundness.md §2 (e))
SLACK = 1e-9
#: unit roundoff of IEEE double (round to nearest)
U64 = 2.0**-53
#: bound on the roundings along any path of a compared quantity's computation: matmuls and
#: quadratic forms over ≤ 4 states × ≤ 16 generators, the ℓ1 sums, the box sup's ≤ 16² terms (a
#: few hundred; the box sup's eigenvalue part is itself a proven upper bound,
#: :mod:`shieldkit.safety.eigbound`, so it needs no solver constant)
FP_CHAIN = 1000
#: γ_N = N u / (1 − N u) (Higham, Accuracy and Stability, Lemma 3.1): a computed polynomial
#: expression whose every path has ≤ N roundings errs by ≤ γ_N · Σ|terms|
FP_GAMMA = FP_CHAIN * U64 / (1 - FP_CHAIN * U64)
#: Σ|terms| of every V-type bound of a node (the increment, absolute and direct forms, the ε
#: increment, err, cap) is ≤ FP_TERMS · (aᵀ|P|a + bᵀ|P|b + cap) with a = |z| + |MG|1 + e and
#: b = |x_c| + |G|1 (each monomial p_ij u_i v_j with |u| ≤ a or b appears in ≤ 8 of the sums)
FP_TERMS = 8.0
#: absolute + relative floor added to the error e_j each step, FP_FLOOR·(1 + |z| + |z⁺| +
#: |J|(|MG|1 + e)), for the float computation of z_j, J_j and M_j and for the env's own float64
#: step.  The two step roundings (the center's and the env's) are bounded rigorously over the
#: region by :func:`step_rounding_bound` (running error analysis, ~1e-15), and the certificate
#: refuses to run unless twice that is ≤ FP_FLOOR; M_j = fl(J M) errs by ≤ γ_4 |J||M| ≪ the
#: relative term; the float J and ∂F/∂p entries' rounding is bounded separately (``_entry_error``)
FP_FLOOR = 1e-12
#: float32 observations: |fl32(v) − v| ≤ 2⁻²⁴|v|, twice (env cast, then the noise wrapper's)
F32_REL = 2.0**-23
#: ε of the k-step decrease trade-off reported with every certificate (c_0 for each, on the
#: plans the search chose)
EPS_GRID = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2)

#: the additive one-step model error ``w(lo (n, 4), hi (n, 4), force)`` (force: the commanded
#: action force, N), one of two forms, each an enclosure of g = x⁺ − F(x, u; p) for every x in
#: [lo, hi]:
#:   * symmetric: an (n, 4) array U ≥ 0 with |g| ≤ U componentwise; U joins e_j;
#:   * signed: a pair (g_lo, g_hi) of (n, 4) arrays, g_lo ≤ g ≤ g_hi; the centre z_j moves by
#:     the computed midpoint m and e_j takes the half width r ≥ max(g_hi − m, m − g_lo) plus the
#:     shift's rounding U64·|z_j| (:func:`_apply_model_error`).
#: e.g. the GP band enclosed over the box: |μ| + βσ (``gp_enclosure.band_upper``) or the signed
#: μ ∓ βσ interval (``gp_enclosure.band_interval``; docs/soundness.md)
ModelError = Callable[[np.ndarray, np.ndarray, float], "np.ndarray | tuple[np.ndarray, np.ndarray]"]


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
    #: (14,) proven bound of the float point entries' rounding over the region ``valid`` × forces ×
    #: the parameter box (:func:`shieldkit.safety.float_partials.entry_rounding_bound`); computed
    #: once when None (``dataclasses.replace`` copies it)
    entry_round: np.ndarray | None = None

    def __post_init__(self):
        if self.entry_round is None:
            from shieldkit.safety.float_partials import entry_rounding_bound

            p = self.params
            nominal = np.array([p.masspole, p.length, p.masscart, 1.0])
            lo, hi = nominal.copy(), nominal.copy()
            lo[self.pidx] = self.S[:, self.pidx].min(0) - self.rp
            hi[self.pidx] = self.S[:, self.pidx].max(0) + self.rp
            lo, hi = np.minimum(lo, self.S.min(0)), np.maximum(hi, self.S.max(0))
            th, thd = float(self.valid[2]), float(self.valid[3])
            # no region, no bound: the entries' rounding is then unbounded and nothing certifies
            r = (entry_rounding_bound(th, thd, self.forces, lo, hi, p.tau, p.gravity)
                 if np.isfinite(th) and np.isfinite(thd) else np.full(14, np.inf))
            object.__setattr__(self, "entry_round", r)


def step_rounding_bound(theta, theta_dot, forces, params, param_box, blocks: int = 16) -> float:
    """Rigorous bound of |float64 step − exact step| in the velocity rows (ẋ⁺, θ̇⁺), over
    |θ| ≤ theta, |θ̇| ≤ theta_dot, every force and the parameter box, at x = ẋ = 0: the
    accelerations do not depend on x, ẋ, and the remaining Euler additions (x + τẋ, ẋ + τẍ, …)
    round by ≤ 2u relative to their operands, inside FP_FLOOR's relative term.
    (:func:`shieldkit.safety.intervals.cartpole_rounding_bound`, 16 × 16 blocks.)"""
    from shieldkit.safety.intervals import cartpole_rounding_bound, param_dict

    th = np.linspace(-theta, theta, blocks + 1)
    thd = np.linspace(-theta_dot, theta_dot, blocks + 1)
    A, B = np.meshgrid(np.arange(blocks), np.arange(blocks), indexing="ij")
    lo = np.column_stack([np.zeros(A.size), np.zeros(A.size), th[A.ravel()], thd[B.ravel()]])
    hi = np.column_stack([np.zeros(A.size), np.zeros(A.size), th[A.ravel() + 1], thd[B.ravel() + 1]])
    pd = param_dict(params, param_box)
    return float(max(cartpole_rounding_bound(lo, hi, float(f), pd)[:, [1, 3]].max() for f in forces))


def _quad(P, x):
    return np.einsum("...i,ij,...j->...", x, P, x)


def _row_matmul(x, *mats) -> np.ndarray:
    """``x (n, d) @ mats[0] @ mats[1] …`` with every row computed as in an n ≥ 2 product.

    numpy sends a one-row product to BLAS gemv, whose rounding differs from gemm's in the last
    bit; a single row is padded to two, so a row's value does not depend on how many rows share
    the call (which cells share a chunk, which sub-starts are still alive at a node)."""
    out = np.concatenate([x, x]) if x.shape[0] == 1 else x
    for m in mats:
        out = out @ m
    return out[:1] if x.shape[0] == 1 else out


def fp_covered(mag, level) -> np.ndarray:
    """True where the float error of a compared quantity with Σ|terms| ≤ FP_TERMS · ``mag`` is at
    most ½ SLACK · ``level``, so ``computed ≤ level (1 − SLACK)`` proves ``exact ≤ level``
    (and ``computed ≥ level (1 + SLACK)`` proves ``exact > level``).  Where False the caller must
    take the conservative side (refuse a return, keep a start alive)."""
    return FP_TERMS * FP_GAMMA * np.asarray(mag, float) <= 0.5 * SLACK * np.asarray(level, float)


def _model_error(ctx, lo, hi, u: float) -> tuple[np.ndarray | None, np.ndarray]:
    """The model error over the enclosure [lo, hi] of x_{j−1} (n, s, 4), the box clipped to
    |x_i| ≤ bound_i: the true states of every node that is advanced satisfy it (the start region
    check for x_0, the parent's box check for later states).

    Returns ``(m, r)`` (n, s, 4) with m − r ≤ g ≤ m + r: a symmetric bound gives m = None (no
    shift) and r = U; a signed pair gives the computed midpoint m ≈ (g_lo + g_hi) / 2 (any float
    m is sound) and r = next_up(max(fl(g_hi − m), fl(m − g_lo))): each difference is rounded
    once, by ≤ ½ ulp, so the exact differences are < r."""
    b = ctx.bound
    lo = np.clip(lo, -b, b)
    hi = np.clip(hi, -b, b)
    n, ns = lo.shape[:2]
    out = ctx.model_error(lo.reshape(-1, 4), hi.reshape(-1, 4), u)
    pair = isinstance(out, tuple)
    parts = [np.asarray(v, float) for v in (out if pair else (out,))]
    if len(parts) not in (1, 2) or any(v.shape != (n * ns, 4) for v in parts):
        raise ConfigError(f"model_error: must return ({n * ns}, 4) or a (lo, hi) pair of them for {n * ns} boxes, "
                          f"got {[v.shape for v in parts]}")
    if not all(np.all(np.isfinite(v)) for v in parts):
        raise ConfigError("model_error: must return finite bounds >= 0 (or a finite pair lo <= hi)")
    if not pair:
        if not np.all(parts[0] >= 0):
            raise ConfigError("model_error: must return finite bounds >= 0 (or a finite pair lo <= hi)")
        return None, parts[0].reshape(n, ns, 4)
    g_lo, g_hi = parts
    if not np.all(g_lo <= g_hi):
        raise ConfigError("model_error: a (lo, hi) pair must have lo <= hi")
    m = 0.5 * g_lo + 0.5 * g_hi  # only r has to be a bound, m is whatever float this gives
    r = np.nextafter(np.maximum(g_hi - m, m - g_lo), np.inf)
    return m.reshape(n, ns, 4), r.reshape(n, ns, 4)


def _apply_model_error(ctx, z, delta, u: float, z1, e1):
    """(z_j, e_j) with the model error of the box z ± delta of x_{j−1} (:func:`_model_error`).

    x_j = F(x_{j−1}) + g and g = m + (g − m), |g − m| ≤ r: the centre takes m, e_j takes r.
    The shift's own rounding: ẑ = fl(z_j + m) = (z_j + m) / (1 + θ) with |θ| ≤ U64 (round to
    nearest, Higham (2.5)), so |ẑ − (z_j + m)| ≤ U64·|ẑ|, added to e_j (U64 is a power of two: the product is exact).  The roundings of the sums into
    e_j are ≤ a few U64·e_j, inside η_j's absolute floor FP_FLOOR as for e_j's other terms.  A
    symmetric bound leaves z_j as it is (bit for bit)."""
    m, r = _model_error(ctx, z - delta, z + delta, u)
    if m is None:
        return z1, e1 + r
    z1 = z1 + m
    return z1, e1 + r + U64 * np.abs(z1)


def _entry_error(ctx, delta) -> np.ndarray:
    """(n, s, 4) the float entries' share of the error: the propagation uses the float J and ∂F/∂p,
    the exact step has J* and ∂F*/∂p with |J − J*| ≤ r (``ctx.entry_round``), so
    |(J* − J)(x − z)| ≤ r_J δ and the parameter directions err by ≤ r_p · rp (|d_p| ≤ 1)."""
    r = ctx.entry_round
    out = np.zeros_like(delta)
    out[..., 1] = r[0] * delta[..., 2] + r[1] * delta[..., 3] + float(r[4 + ctx.pidx] @ ctx.rp)
    out[..., 3] = r[2] * delta[..., 2] + r[3] * delta[..., 3] + float(r[8 + ctx.pidx] @ ctx.rp)
    return out


def _step_core(ctx, z, MG, e, forces):
    """The step without the model error, for each force in ``forces`` (k,): (z1, MG1, e1)
    stacked action-major along the first axis (k n, s, ·), and δ = |MG|1 + e (n, s, 4).

    Every operation is row by row, so one force gives the same floats as one row block of k;
    the remainder ρ, which does not depend on the action, is computed once.
    """
    k = forces.size
    n, ns = z.shape[:2]
    S = ctx.S
    u = np.repeat(forces.astype(float), n * ns)  # (k n ns,) action-major
    zk = np.concatenate([z] * k) if k > 1 else z
    V7 = np.column_stack([
        zk[..., 2].ravel(), zk[..., 3].ravel(), u,
        np.tile(S[:, 0], k * n), np.tile(S[:, 1], k * n), np.tile(S[:, 2], k * n), np.tile(S[:, 3], k * n),
    ])
    ent = point_entries(ctx.params.tau, ctx.params.gravity, V7).reshape(k * n, ns, 14)
    tau = ctx.params.tau
    J = np.broadcast_to(np.eye(4), (k * n, ns, 4, 4)).copy()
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
    # the float entries' rounding (proven, ctx.entry_round) does not depend on the action either
    rho = rho + _entry_error(ctx, delta)
    z1 = step(zk, u.reshape(k * n, ns) * S[None, :, 3], ctx.params, masspole=S[None, :, 0], length=S[None, :, 1],
              masscart=S[None, :, 2])
    absJ = np.abs(J)
    tile = (lambda a: np.concatenate([a] * k)) if k > 1 else (lambda a: a)
    fp = FP_FLOOR * (1.0 + np.abs(zk) + np.abs(z1) + np.matmul(absJ, tile(delta)[..., None])[..., 0])
    e1 = np.matmul(absJ, tile(e)[..., None])[..., 0] + tile(rho) + fp
    MG1 = np.matmul(J, tile(MG))
    # first-order parameter directions: ∂F/∂p (rows 1, 3) times the sub-box half widths
    MG1[..., 1, q:] += ent[..., 4 + ctx.pidx] * ctx.rp
    MG1[..., 3, q:] += ent[..., 8 + ctx.pidx] * ctx.rp
    return z1, MG1, e1, delta


def _step_node(ctx, z, MG, e, a):
    """Advance (z (n, s, 4), MG (n, s, 4, q + r), e (n, s, 4)) by action a at every parameter sub-box.

    The last r columns of MG are the parameter directions: p = p_s + diag(rp) d_p.
    """
    z1, MG1, e1, delta = _step_core(ctx, z, MG, e, ctx.forces[a : a + 1])
    if ctx.model_error is not None:
        # x_j = F(x_{j−1}, u; p) + g, g enclosed over the box of x_{j−1}: its half width joins e_j
        # (propagated through |J| and the next Lagrange remainder, Δ = |MG|1 + e), a signed
        # enclosure's midpoint moves z_j (so every later check sees the shifted centre)
        z1, e1 = _apply_model_error(ctx, z, delta, float(ctx.forces[a]), z1, e1)
    return z1, MG1, e1


def _step_node_all(ctx, z, MG, e):
    """:func:`_step_node` for every action at once: (z1, MG1, e1) with the k actions stacked
    action-major along the first axis (k n, s, ·), the same floats as k calls.  With a model
    error, the k calls themselves (its block lives in :func:`_step_node`)."""
    if ctx.model_error is not None:
        k = ctx.forces.size
        return tuple(np.concatenate(part) for part in zip(*(_step_node(ctx, z, MG, e, a) for a in range(k)),
                                                            strict=True))
    return _step_core(ctx, z, MG, e, ctx.forces)[:3]


class NodeVerdict(NamedTuple):
    """What one node certifies, per start (sub-)zonotope, worst case over the parameter sub-boxes.

    box_ok: true states in X and in the region at this step, Taylor points in the region;
    return_ok: box_ok and V(x_j) ≤ c; ratio: the bound of V(x_j) / c; decrease_ok: box_ok
    and V(x_j) < V(x_0) for every start; increment: bound of sup V(x_j) − V(x_0); next_v:
    bound of V(x_j); increment_eps: bound of sup V(x_j) − (1 − ε) V(x_0) at ε =
    ``ctx.decrease_eps`` (the exact quadratic form in the start offset d, so tighter than
    increment + ε V on thick start sets).  All (n,).
    """

    box_ok: np.ndarray
    return_ok: np.ndarray
    ratio: np.ndarray
    decrease_ok: np.ndarray
    increment: np.ndarray
    next_v: np.ndarray
    increment_eps: np.ndarray


def _box_ok(ctx, xc, z, MG, e, absG1=None) -> np.ndarray:
    """(n,) true states of the node in X and in the derivative-bound region, and its Taylor
    points z_j in that region, for every parameter sub-box."""
    absG1 = np.abs(MG).sum(-1) if absG1 is None else absG1
    zlo, zhi = z - absG1 - e, z + absG1 + e
    # x_j = x_0 + (x_j - x_0) with x_0 in the start box ∩ S's bounding box
    g1 = np.abs(ctx.G).sum(-1)
    lo0 = np.maximum(xc - g1, -ctx.sb)[:, None, :]
    hi0 = np.minimum(xc + g1, ctx.sb)[:, None, :]
    dd = np.abs(MG - ctx.G).sum(-1) + e
    dz = z - xc[:, None, :]
    lo = np.maximum(zlo, lo0 + dz - dd)
    hi = np.minimum(zhi, hi0 + dz + dd)
    ub = np.maximum(np.abs(lo), np.abs(hi))
    # each of lo, hi is (a max / min of) sums of ≤ 4 terms bounded by |z|, |MG|1, e or by
    # |lo0| ≤ |x_c| + |G|1, |dz| ≤ |z| + |x_c|, dd (max and min are exact): its float error is
    # covered by ½ SLACK · bound where fp_covered holds (FP_TERMS ≥ 4 covers it)
    mag = 2 * (np.abs(z) + (np.abs(xc) + g1)[:, None, :]) + absG1 + e + dd
    fp_ok = np.all(fp_covered(mag, ctx.bound), axis=(1, 2))
    return fp_ok & np.all(ub <= ctx.bound * (1 - SLACK), axis=(1, 2)) & np.all(np.abs(z) <= ctx.valid, axis=(1, 2))


def _node_checks(ctx, xc, z, MG, e, vmax0, eps_if_returning: bool = False) -> NodeVerdict:
    """The verdicts of the node (z, MG, e) (n, s, ·) whose starts have centers xc (n, 4) and
    V(x_0) ≤ vmax0 (n,) (:class:`NodeVerdict`).  ``eps_if_returning``: increment_eps only
    where return_ok (inf elsewhere; the search reads it for returning cells alone)."""
    G = ctx.G
    absG1 = np.abs(MG).sum(-1)  # (n, s, 4)
    box_ok = _box_ok(ctx, xc, z, MG, e, absG1)
    P, aP = ctx.P, ctx.absP
    # the terms several bounds share are computed once (the same operations: the same floats)
    Pz = z @ P
    vz = _quad(P, z)
    vxc = _quad(P, xc)
    xPG = _row_matmul(xc, P, G)
    GPG = G.T @ P @ G
    PMG = np.matmul(P, MG)
    MGt = np.swapaxes(MG, -1, -2)
    MtPz = np.matmul(MGt, Pz[..., None])[..., 0]
    w = 2 * (MtPz - xPG[:, None, :])
    MPM = np.matmul(MGt, PMG)
    Q = MPM - GPG[None, None]
    Q = (Q + np.swapaxes(Q, -1, -2)) / 2
    q = G.shape[1]
    err = 2 * np.sum(np.abs(Pz) * e, -1) + 2 * np.sum((absG1 @ aP) * e, -1) + _quad(aP, e)
    base = vz - vxc[:, None] + np.abs(w).sum(-1) + err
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
    nz = np.sqrt(np.maximum(vz, 0.0))
    nxt_abs = (nz + np.sqrt(_quad(aP, absG1 + e))) ** 2
    # direct form: V(z + MG d + ε) with the exact linear term and the box sup of the quadratic
    # (tighter than the increment form on cells inside S, where V(x_0) is well below c)
    lin = 2 * np.abs(MtPz).sum(-1)
    q_b = np.abs(MPM).sum(axis=(-1, -2))
    nxt_q = vz + lin + q_b + err
    dlin = vz + lin + err
    undecided = (nxt_q > ctx.c) & (dlin <= ctx.c)
    if undecided.any():
        nxt_q[undecided] = dlin[undecided] + _box_quad_sup(
            (MPM[undecided] + np.swapaxes(MPM[undecided], -1, -2)) / 2, np.ones(q))
    # the float error of every V-type bound below is ≤ ½ SLACK·c where fp_covered holds (the
    # magnitudes a = |z| + |MG|1 + e, b = |x_c| + |G|1); elsewhere the node proves nothing
    b = np.abs(xc) + np.abs(G).sum(-1)
    mag = _quad(aP, np.abs(z) + absG1 + e) + _quad(aP, b)[:, None] + cap
    fp_ok = fp_covered(mag, ctx.c)
    nxt = np.where(fp_ok, np.minimum(np.minimum(nxt_inc, nxt_abs), nxt_q), np.inf).max(axis=1)
    inc = np.where(fp_ok, base + quad_b, np.inf).max(axis=1)
    dec = inc < -SLACK * ctx.c  # V(x_j) < V(x_0) for every start (stability, mode decrease)
    ret = box_ok & (nxt <= ctx.c * (1 - SLACK))
    inc_eps = inc
    if ctx.decrease_eps > 0:
        # row by row, so only the rows that need it (the same values as over all rows)
        r = np.flatnonzero(fp_ok.all(axis=1) & ret) if eps_if_returning else np.flatnonzero(fp_ok.all(axis=1))
        inc_eps = np.full(inc.shape, np.inf)
        if r.size:
            inc_eps[r] = _increment_eps(ctx, vz[r], vxc[r], MtPz[r], xPG[r], GPG, MPM[r], err[r], q)
    return NodeVerdict(box_ok, ret, nxt / ctx.c, box_ok & dec, inc, nxt, inc_eps)


def _increment_eps(ctx, vz, vxc, MtPz, xPG, GPG, MPM, err, q) -> np.ndarray:
    """(n,) bound of sup_d V(x_j) − (1 − ε) V(x_0) over the start zonotope x_0 = x_c + G d.

    x_j = z + M G d + ε_j, so V(x_j) − (1 − ε)V(x_0) = V(z) − (1 − ε)V(x_c)
    + 2 dᵀ(GᵀMᵀPz − (1 − ε)GᵀPx_c) + dᵀ(GᵀMᵀPMG − (1 − ε)GᵀPG)d + [ε_j terms ≤ err]: the
    linear part is bounded by its ℓ1 norm, the quadratic part by the box sup (the cheap
    elementwise bound, the eigenvalue bound where it decides the sign test).  Exact in d, so it
    is the tight k-step decrease test on thick start sets where vmax − vmin is large.
    The shared terms come from :func:`_node_checks`: vz = V(z), vxc = V(x_c), MtPz = GᵀMᵀPz,
    xPG = x_cᵀPG, GPG = GᵀPG, MPM = GᵀMᵀPMG.
    """
    a = 1.0 - ctx.decrease_eps
    w = 2 * (MtPz - a * xPG[:, None, :])
    Q = MPM - a * GPG[None, None]
    Q = (Q + np.swapaxes(Q, -1, -2)) / 2
    base = vz - a * vxc[:, None] + np.abs(w).sum(-1) + err
    eye = np.eye(q, dtype=bool)
    qb = np.where(eye, np.maximum(Q, 0.0), np.abs(Q)).sum(axis=(-1, -2))
    undecided = (base + qb > -SLACK * ctx.c) & (base <= -SLACK * ctx.c)
    if undecided.any():
        qb[undecided] = _box_quad_sup(Q[undecided], np.ones(q))
    return (base + qb).max(axis=1)


def decrease_requirement(inc, next_v, vmax, vmin, eps: float, c: float, inc_eps=None) -> np.ndarray:
    """Smallest c_0 such that V(x_k) ≤ (1 − ε) V(x_0) for every start of the node with
    c_0 < V(x_0) ≤ c (n,); inc, next_v from :class:`NodeVerdict`, vmax / vmin (n,) bounds of V
    over the start (sub-)zonotope (vmax ≥ V ≥ vmin); inc_eps (n,) optional: a bound of
    sup V(x_k) − (1 − ε) V(x_0) at this ε (``NodeVerdict.increment_eps``).  0 when the decrease
    holds for every start.

    Sound, each case: (a) inc + ε·min(vmax, c) ≤ 0 ⇒ V(x_k) ≤ V(x_0) − ε V(x_0) for every start
    with V(x_0) ≤ c; (a') inc_eps ≤ 0 ⇒ the same for every start; (b) next_v ≤ (1 − ε) vmin ⇒
    V(x_k) ≤ (1 − ε) V(x_0); (c) else with c_0 ≥ next_v / (1 − ε), V(x_0) > c_0 gives
    (1 − ε) V(x_0) > next_v ≥ V(x_k), and with c_0 ≥ min(vmax, c) no start of the node has
    c_0 < V(x_0) ≤ c.  Comparisons keep SLACK.
    """
    if not 0.0 <= eps < 1.0:
        raise ConfigError(f"decrease_epsilon: must be in [0, 1), got {eps}")
    vm = np.minimum(vmax, c)
    keep = (1.0 - eps) * (1.0 - SLACK)
    ok = (inc + eps * vm <= -SLACK * c) | (next_v <= keep * vmin) | (vmin > c * (1 + SLACK))
    if inc_eps is not None:
        ok |= np.asarray(inc_eps) <= -SLACK * c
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

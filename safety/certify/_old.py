r"""Grid certification of a quadratic Lyapunov level set under a sampled backup.

Certificate (discrete actions, e.g. CartPole-v1 with forces ±10 N · gain, Euler
dt = 0.02): V(x) = xᵀPx.  The **safety statement is invariance** of the level set
V(c_n) = {x : V(x) ≤ c_n} under a per-cell constant-action backup table that is
looked up at the *measured* state m = x + n, |n| ≤ δ componentwise, for every
true parameter vector in the uncertainty box (and, with a GP band, every model
error |g − μ| ≤ βσ).  Decrease of V outside an inner level V(c_0) is the
stability statement on top of it.

Notation. A *true cell* C (center z, half widths h, from :class:`Grid`) holds the
true state; a *measured cell* holds the measurement and carries the table entry.
A true state in true cell t can produce a measurement in measured cell m only if
m is a neighbour of t: |index offset_k| ≤ ceil(δ_k / s_k) in every dimension
(s = cell widths; the half-open cell convention of :class:`Grid` makes this
exact).  Certifying the table therefore means: for every measured cell m, its
action a_m, and every neighbour true cell t that meets V(c), sup over x in
t ∩ V(c) of V(f(x, a_m)) ≤ c.  This is the "inflated cell" condition (the true
state is within δ of the measured cell) but evaluated on the small true cells
instead of one big box of half width h + δ, which is much tighter.

**Bounds on one true cell and one action** (all vectors componentwise, |P| the
elementwise absolute value, ‖y‖_P = sqrt(yᵀPy)):

1. Center prediction: f(z, a; p) ∈ [ŷ − ε, ŷ + ε] for every admissible truth.
   * no GP (``gp=None``): robust worst case over the parameter box.  f is
     evaluated at a regular sample grid of the box (corners included) at the cell
     center; ŷ = mid-range, ε = half-range + Σ_j (s_j/2)·D̄_j where s_j is the
     parameter sample spacing and D̄_j a sound bound of |∂f/∂p_j| over the block
     (see :mod:`shieldkit.safety.lipschitz`): every parameter is within s_j/2 of
     a sample, so the mean value theorem gives the margin;
   * GP band: ŷ = h_nom(z, u_a) + μ(z, u_a), ε = β σ(z, u_a).
2. Variation inside the cell: f(x) = f(z) + (x − z) + η with
   |η| ≤ ē := Ā h, Ā a sound bound of |∂f/∂x − I| over the cell's
   (θ, θ̇) block, all forces and parameters (mean value theorem per component).
   Equivalently |f(x) − f(z)| ≤ J̄ h with J̄ = I + Ā.
3. Absolute bound (the classic one): with e = ε + J̄ h,
   U_abs = (‖ŷ‖_P + sqrt(eᵀ|P|e))²  ≥  sup_C V(f(x))   (‖e‖_P² ≤ |e|ᵀ|P||e|).
4. Increment bound.  With d = x − z and f(z) = ŷ + ε',
   V(f(x)) − V(x) = [V(f(z)) − V(z)] + 2(f(z) − z)ᵀPd + 2f(z)ᵀPη + 2dᵀPη + ηᵀPη, so
   D = V(ŷ) + 2|Pŷ|ᵀε + εᵀ|P|ε − V(z) + 2(|P(ŷ−z)| + |P|ε)ᵀh
       + 2(|Pŷ| + |P|ε)ᵀē + 2hᵀ|P|ē + ēᵀ|P|ē  ≥  sup_C [V(f(x)) − V(x)].
   Every term except the first carries a factor dt (f − x = dt·φ), so unlike
   U_abs this bound does not lose the cell's own size: it is what makes a
   certificate possible at all for a one-step discrete loop.
4'. (cart-pole) Exact-gradient increment bound, used as min(D, D'): write
   η = G(z)d + ρ with G = ∂f/∂x − I at the center and ρ the second-order
   remainder; then the linear part of V(f(x)) − V(x) is w·d with
   w = 2[P(f(z) − z) + GᵀP f(z)] (the exact gradient of ΔV at z), bounded by
   |w|ᵀh — this keeps the cancellation between the drift and Jacobian parts
   that item 4 loses term by term.  w is taken at every parameter sample, with
   f(z) ∈ ŷ ± ε, plus the parameter-sampling margin of G (from the sound
   derivative bound of the Jacobian entries); |ρ_i| ≤ ½ hᵀH̄_i h with H̄ the
   (safety-factored) Hessian bound of :mod:`shieldkit.safety.lipschitz`.
   The remaining quadratic terms are those of item 4.

**Grid coordinates.**  ``transform=T`` (or ``"cholesky"``: T = Lᵀ, P = LLᵀ)
states the grid in y = T x; everything above is done in y with P_y = T⁻ᵀPT⁻¹,
noise |T|δ, Ā_y = |T| Ā_x |T⁻¹| (sound: |ABC| ≤ |A||B||C|) from one global
(θ, θ̇) bound, and centers mapped back to x for the dynamics.  A state-space
box grid is a poor fit for the thin, tilted ellipsoids of the sampled-loop P
(a bounding-box cell has P-radius² ≈ κ/n² · c with κ = Σ|P_ij|√(P⁻¹_ii P⁻¹_jj)
≈ 190 for the SAMPLED_LOOP P, versus 4/n² in Cholesky coordinates).  The
result carries ``transform`` and ``cell_of(states)``; ``to_arrays`` adds
``grid_transform`` — a reader must look cells up at T·m (not in the v1
artifact contract yet; the default ``transform=None`` keeps the contract).
5. Cell values of V: with r = sqrt(hᵀ|P|h), V_min = max(0, ‖z‖_P − r)²,
   V_max = (‖z‖_P + r)².
6. Requirement.  For x in C ∩ V(c): V(f(x)) ≤ min(U_abs, min(c, V_max) + D).
   Hence C passes at level c iff c ≥ req with
   req = 0 if D ≤ 0 or U ≤ V_min  (V does not increase / lands below V_min ≤ c),
   req = U := min(U_abs, V_max + D) otherwise.
   Decrease on C (V(f(x)) < V(x) for all x in C): D < 0 or U_abs < V_min.

**Adaptive refinement.**  A (true cell, action) pair that blocks the level is
re-checked on its k^d sub-cells (k = 2, 4, … for refine levels 1, 2, …) with the
same action: req = max over sub-cells (sound: the cell passes iff every sub-cell
passes; sub-cells use the parent's block bound Ā).  The table stays one action
per measured cell, so the shield stays a lookup.

**Level search.**  A measured cell m is *needed* at c if some neighbour true cell
has V_min ≤ c; its bound is R(m, a, c) = max over needed neighbours of req.  Level
c is feasible iff (i) every needed measured cell has min_a R(m, a, c) ≤ c,
(ii) V(c) lies in the state constraints (sqrt(c (P⁻¹)_kk) ≤ bound_k) and (iii)
the grid box contains the bounding box of V(c) inflated by δ (so every possible
measurement of a state in V(c) has a table entry).  For fixed R the largest
feasible c is found exactly by sorting measured cells by V_min and a running
max of min_a R (no bisection).  R grows with c, so we iterate
c_{j+1} = sortsearch(R(·, ·, c_j)) from c_0 = c_cap: whenever c_{j+1} ≤ c_j it is
feasible (R(c_{j+1}) ≤ R(c_j)); a larger value is accepted only after an exact
feasibility check.  The returned c_n is always verified feasible; it is the
largest feasible level found, not a proven global maximum.

**c_0 and decrease tables.**  With the table fixed, every true cell t sees the
action set A_t = {a_m : m needed neighbour of t}.  c_0 = max V_max over needed
true cells where some a ∈ A_t is not decreasing (0 if none; ≤ c_n): every true
x ∈ V(c_n) with V(x) > c_0 strictly decreases V in one step under the table.
``admissible[m, a]``: R(m, a, c_n) ≤ c_n (invariance, the safety bit).
``admissible_decrease[m, a]``: admissible and, for every needed neighbour t,
decreasing on t or V_max(t) ≤ c_0 (inside the inner set invariance suffices).
The certified table action always satisfies both.  ``cell_backup[m]`` = the
admissible action with the smallest next-V bound, −1 where m is not needed or
not certified.  ``v_min``/``v_max`` per measured cell are min/max over its
neighbour true cells (so ``v_min[m] ≤ c_n`` ⇔ m is needed).

**Continuous force** (:func:`certify_saturated_linear`, u = clip(K m, ±u_max)):
one "action"; the input on true cell C is within du of u_c = clip(Kz) with
du from clip(Kz ± |K|(h + δ)) (clip is monotone, the measurement is within
h + δ of z), so ē = Ā h + B̄_u du, with B̄_u a sound bound of |∂f/∂u|; the
measurement noise enters only through the input, no neighbour search needed.
4''. Exact closed-loop increment bound (:func:`_increment_saturated`, used as min(D, D'')).
   f is affine in u and u − u_c = θ(K d + K n) with θ ∈ [0, 1] (θ = 1 on cells that
   cannot saturate, 0 on cells saturated on one side throughout).  For fixed remainder,
   V(f) is convex in θ, so the sup is over the two branches J_0 = I + G (saturated)
   and J_1 = I + G + bK (the closed-loop Jacobian) with the noise input bKn.  Per
   branch, exactly in d: ΔV(z) + 2(JᵀPF0 − Pz)·d + dᵀ(JᵀPJ − P)d + noise and remainder
   terms; the quadratic part is bounded by :func:`_box_quad_sup` (≤ 0 when the stable
   closed loop makes JᵀPJ − P ⪯ 0), which the term-by-term bound of item 4 cannot see.
   Transform T ("cholesky") is supported (Jacobians mapped to y = T x).
   Refinement of this law first targets the cap level, then descending targets ct,
   dropping sub-cells outside V(ct) (no state of V(ct) lies there) and capping the
   level search at ct.
   ``cell_radius`` (continuous shield, docs/artifact.md) is :func:`_continuous_radius`;
   it is finite only where the backup clip(K x̂) is provably admissible under it.
   The quadratic V of the continuous-time IT2 LMI is not one-step invariant under the
   measurement noise (the noise enters as the input disturbance K n: an O(√c) term per
   step against an O(dt·decay·c) decrease); :func:`noise_invariant_lyapunov` designs P
   for the fixed gain K with the noise as a bounded input disturbance.

**Computation.**  Per-cell work is chunked (``chunk_size`` cells × actions at a
time; the parameter-sample axis multiplies the temporary size) and mapped over
:mod:`shieldkit.safety.backends`.  Outputs are per-cell arrays (a few float64 per
cell and action); for very large grids they dominate memory — that is the
output, not a temporary.  The GP is evaluated once per unique (θ, θ̇, u) when its
features are a subset of (θ, θ̇, u) (the default), on the (θ, θ̇) axis grid ×
actions, and broadcast; so are the parameter-robust accelerations and the
Jacobian entries at the parameter samples (they depend on (θ, θ̇, u, p) only),
at every refinement resolution.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field, replace

import numpy as np

from shieldkit.safety.backends import map_chunks
from shieldkit.safety.grid import Grid
from shieldkit.safety.lipschitz import (
    _axis,
    _param_intervals,
    block_entry_bounds,
    entries_to_abar,
    entries_to_input_bound,
    entries_to_param_bound,
    global_derivative_bound,
    hessian_bounds,
    lipschitz_constants,
)
from shieldkit.synthesis.errors import CertificationError, ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams, step

# --------------------------------------------------------------------------- result


@dataclass(frozen=True)
class CertificateResult:
    """Outcome of a grid certification (see the module docstring for the semantics)."""

    c_n: float
    c_0: float
    cell_backup: np.ndarray  # (cells,) int8, -1 = not certified / not needed
    admissible: np.ndarray  # (cells, k) bool, invariance
    admissible_decrease: np.ndarray  # (cells, k) bool
    upper_next_v: np.ndarray  # (cells, k) float, sup of V(x+) over true x in V(c_n) (inf if not needed)
    v_min: np.ndarray  # (cells,)
    v_max: np.ndarray  # (cells,)
    lipschitz: dict
    n_cells: int
    n_inside: int
    n_failing: int
    worst_margin: float
    failures: list
    timing: dict
    grid: Grid
    P: np.ndarray
    noise: np.ndarray
    forces: np.ndarray
    c_cap: float = 0.0
    info: dict = field(default_factory=dict)
    transform: np.ndarray | None = None  # cells live in y = T x (None: state coordinates)
    cell_radius: np.ndarray | None = None  # (cells,) continuous shield error radius (inf = not certified)

    def cell_of(self, states) -> np.ndarray:
        """Cell index of (…, 4) measured states (−1 outside the grid), honouring ``transform``."""
        x = np.asarray(states, float)
        return self.grid.cell_index(x if self.transform is None else x @ self.transform.T)

    @property
    def empty(self) -> bool:
        return not self.c_n > 0.0

    def to_arrays(self) -> dict[str, np.ndarray]:
        k = self.admissible.shape[1]
        if k > 8:
            raise ConfigError(f"to_arrays: at most 8 actions fit the uint8 bit table, got {k}")
        bits = (1 << np.arange(k)).astype(np.uint8)
        out = {
            "cell_backup": self.cell_backup.astype(np.int8),
            "cell_admissible": (self.admissible.astype(np.uint8) * bits).sum(axis=1).astype(np.uint8),
            "cell_admissible_decrease": (self.admissible_decrease.astype(np.uint8) * bits).sum(axis=1).astype(np.uint8),
            "noise_bound": np.asarray(self.noise, float),
            "P": np.asarray(self.P, float),
        }
        out.update(self.grid.to_arrays())
        if self.transform is not None:
            out["grid_transform"] = np.asarray(self.transform, float)
        if self.cell_radius is not None:
            out["cell_radius"] = np.asarray(self.cell_radius, np.float64)
        return out

    def summary(self) -> dict:
        return {
            "c_n": self.c_n, "c_0": self.c_0, "c_cap": self.c_cap, "n_cells": self.n_cells,
            "n_inside": self.n_inside, "n_failing": self.n_failing, "worst_margin": self.worst_margin,
            "timing": self.timing, **{k: v for k, v in self.info.items() if np.isscalar(v)},
        }


# --------------------------------------------------------------------------- bounds


def _quad(P, x):
    return np.einsum("...i,ij,...j->...", x, P, x)


def cell_bounds(P, absP, z, h, yhat, eps, eta):
    """Bounds of one action on cells (module docstring, items 3–5).

    All arrays (N, d) (``h`` may be (d,)).  Returns U_abs, D, V_min, V_max (N,).
    """
    h = np.broadcast_to(h, z.shape)
    nz = np.sqrt(np.maximum(_quad(P, z), 0.0))
    ny = np.sqrt(np.maximum(_quad(P, yhat), 0.0))
    e = eps + h + eta
    U_abs = (ny + np.sqrt(_quad(absP, e))) ** 2
    Py = np.abs(yhat @ P)
    Pe = eps @ absP
    D = (
        _quad(P, yhat) - _quad(P, z)
        + 2 * np.sum(Py * eps, -1) + _quad(absP, eps)
        + 2 * np.sum((np.abs((yhat - z) @ P) + Pe) * h, -1)
        + 2 * np.sum((Py + Pe) * eta, -1)
        + 2 * np.sum((h @ absP) * eta, -1)
        + _quad(absP, eta)
    )
    r = np.sqrt(_quad(absP, h))
    vmin = np.maximum(nz - r, 0.0) ** 2
    vmax = (nz + r) ** 2
    return U_abs, D, vmin, vmax


def requirement(U_abs, D, vmin, vmax):
    """(req, U, decreasing): level needed for invariance, next-V bound, decrease flag."""
    U = np.minimum(U_abs, vmax + D)
    req = np.where((D <= 0) | (U <= vmin), 0.0, U)
    dec = (D < 0) | (U_abs < vmin)
    return req, U, dec


# --------------------------------------------------------------------------- context & workers


@dataclass(frozen=True)
class _Ctx:
    kind: str  # "cartpole" | "saturated" | "generic"
    P: np.ndarray
    absP: np.ndarray
    forces: np.ndarray  # (k,) nominal forces (cartpole/generic); unused for saturated
    lo: np.ndarray
    hi: np.ndarray
    shape: np.ndarray
    noise: np.ndarray
    params: CartPoleParams | None = None
    psamples: np.ndarray | None = None  # (Np, 4) over PARAM_NAMES
    pspacing: np.ndarray | None = None  # (4,)
    abar: np.ndarray | None = None  # (nth, nthd, d, d) blocks, or (1, 1, d, d) generic
    dpar: np.ndarray | None = None  # (nth, nthd, 4, 4)
    dinp: np.ndarray | None = None  # (nth, nthd, 4)
    gp: object | None = None
    gp_tables: dict | None = None  # refine factor -> (mu (nth*f, nthd*f, k, 4), sig)
    step_fn: object | None = None
    model_error: object | None = None
    K: np.ndarray | None = None
    u_max: float = 0.0
    T: np.ndarray | None = None  # grid coordinates y = T x (None = identity)
    Tinv: np.ndarray | None = None
    dE: np.ndarray | None = None  # (14, 7) global derivative bound of the Jacobian entries (lipschitz)
    acc_tables: dict | None = None  # refine factor -> (mid (nth, nthd, k, 4), half, e4 (nth, nthd, k, ns, 4))
    noise_x: np.ndarray | None = None  # δ in state coordinates (saturated law: the input noise is K n)


def _grid_of(ctx):
    return Grid(ctx.lo, ctx.hi, ctx.shape)


def _gp_lookup(ctx, z, a_force, f, sub_idx):
    """GP mean/std at centers z for one action force; ``sub_idx`` (N, 2) (θ, θ̇) indices at factor f."""
    if ctx.gp_tables is not None and f in ctx.gp_tables:
        mu_t, sig_t, forces = ctx.gp_tables[f]
        ai = int(np.flatnonzero(np.isclose(forces, a_force))[0])
        return mu_t[sub_idx[:, 0], sub_idx[:, 1], ai], sig_t[sub_idx[:, 0], sub_idx[:, 1], ai]
    Z = np.column_stack([z, np.broadcast_to(a_force, z.shape[:1])])
    feats = list(getattr(ctx.gp, "feature_index", range(Z.shape[1])))
    uniq, inv = np.unique(Z[:, feats], axis=0, return_inverse=True)
    Zu = np.zeros((uniq.shape[0], Z.shape[1]))
    Zu[:, feats] = uniq
    mu, sig = ctx.gp.predict(Zu)
    inv = np.asarray(inv).ravel()
    return np.asarray(mu)[inv], np.asarray(sig)[inv]


def _center_prediction(ctx, z, force, blk, f=1, sub_idx=None):
    """(ŷ, ε) at centers z (N, d) (grid coordinates) for per-row commanded forces ``force`` (N,)."""
    if ctx.T is not None:
        y, eps = _center_prediction_x(ctx, z @ ctx.Tinv.T, force, blk, f, sub_idx)
        return y @ ctx.T.T, eps @ np.abs(ctx.T).T
    return _center_prediction_x(ctx, z, force, blk, f, sub_idx)


def _center_prediction_x(ctx, z, force, blk, f=1, sub_idx=None):
    if ctx.kind == "generic":
        y = np.asarray(ctx.step_fn(z, force), float)
        eps = np.zeros_like(y) if ctx.model_error is None else np.asarray(ctx.model_error(z, force), float)
        return y, eps
    p = ctx.params
    if ctx.gp is not None or ctx.gp_tables is not None:
        y = step(z, force, p)
        # the GP band is per action force (discrete) or evaluated directly (continuous)
        if ctx.kind == "cartpole":
            mu = np.empty_like(y)
            sig = np.empty_like(y)
            for fv in np.unique(force):
                sel = force == fv
                mu[sel], sig[sel] = _gp_lookup(ctx, z[sel], fv, f, sub_idx[sel] if sub_idx is not None else None)
        else:
            Z = np.column_stack([z, force])
            mu, sig = ctx.gp.predict(Z)
        return y + mu, float(ctx.gp.beta if ctx.gp is not None else ctx.gp_tables["beta"]) * np.asarray(sig)
    if ctx.acc_tables is not None and sub_idx is not None and f in ctx.acc_tables:
        mid, half, _ = ctx.acc_tables[f]
        ai = np.argmax(force[:, None] == ctx.forces[None, :], axis=1)
        tau = p.tau
        y = z.copy()
        y[:, 0] += tau * z[:, 1]
        y[:, 2] += tau * z[:, 3]
        y += mid[sub_idx[:, 0], sub_idx[:, 1], ai]
        return y, half[sub_idx[:, 0], sub_idx[:, 1], ai]
    S = ctx.psamples  # (Np, 4)
    zz = z[:, None, :]
    ff = force[:, None] * S[None, :, 3]
    ys = step(np.broadcast_to(zz, (z.shape[0], S.shape[0], z.shape[1])), ff, p,
              masspole=S[None, :, 0], length=S[None, :, 1], masscart=S[None, :, 2])
    ymin, ymax = ys.min(axis=1), ys.max(axis=1)
    dpar = ctx.dpar[blk[:, 0], blk[:, 1]]  # (N, 4, 4)
    eps = (ymax - ymin) / 2 + (dpar * (ctx.pspacing / 2)[None, None, :]).sum(-1)
    return (ymax + ymin) / 2, eps


def _blocks_of(ctx, idx):
    if ctx.kind == "generic" or ctx.T is not None:
        return np.zeros((idx.shape[0], 2), np.int64)
    return idx[:, [2, 3]]


def _eval_cells(ctx, z, h, idx, actions, f=1, sub_idx=None):
    """Bounds for centers z (N, d), half widths h (d,), grid multi-indices idx (parents), per action.

    ``actions``: (N,) action index per row, or None for every action → arrays (N, k).
    Returns req, U, D, dec, vmin, vmax.
    """
    blk = _blocks_of(ctx, idx)
    abar = ctx.abar[blk[:, 0], blk[:, 1]]  # (N, d, d)
    eta_x = np.einsum("nij,j->ni", abar, h)
    if ctx.kind == "saturated":
        K = ctx.K  # state coordinates
        Ky = K if ctx.T is None else K @ ctx.Tinv
        nx = ctx.noise if ctx.noise_x is None else ctx.noise_x
        kz = z @ Ky
        w = np.abs(Ky) @ h + np.abs(K) @ nx
        uc = np.clip(kz, -ctx.u_max, ctx.u_max)
        du = np.maximum(uc - np.clip(kz - w, -ctx.u_max, ctx.u_max), np.clip(kz + w, -ctx.u_max, ctx.u_max) - uc)
        eta = eta_x + ctx.dinp[blk[:, 0], blk[:, 1]] * du[:, None]
        y, eps = _center_prediction(ctx, z, uc, blk, f, sub_idx)
        U_abs, D, vmin, vmax = cell_bounds(ctx.P, ctx.absP, z, h, y, eps, eta)
        if ctx.dE is not None:
            D = np.minimum(D, _increment_saturated(ctx, z, h, kz, uc, du, y, eps, eta))
        req, U, dec = requirement(U_abs, D, vmin, vmax)
        return req[:, None], U[:, None], D[:, None], dec[:, None], vmin, vmax
    k = ctx.forces.size
    acts = range(k) if actions is None else [None]
    outs = []
    for a in acts:
        force = ctx.forces[actions] if a is None else np.full(z.shape[0], ctx.forces[a])
        y, eps = _center_prediction(ctx, z, force, blk, f, sub_idx)
        U_abs, D, vmin, vmax = cell_bounds(ctx.P, ctx.absP, z, h, y, eps, eta_x)
        if ctx.kind == "cartpole" and ctx.dE is not None:
            D = np.minimum(D, _increment_first_order(ctx, z, h, force, y, eps, eta_x, f, sub_idx))
        outs.append((*requirement(U_abs, D, vmin, vmax), D))
    req = np.stack([o[0] for o in outs], 1)
    U = np.stack([o[1] for o in outs], 1)
    dec = np.stack([o[2] for o in outs], 1)
    D = np.stack([o[3] for o in outs], 1)
    return req, U, D, dec, vmin, vmax


def _increment_first_order(ctx, z, h, force, y, eps, eta, f=1, sub_idx=None):
    """Tighter increment bound with the exact gradient of ΔV at the center (module docstring, item 4').

    V(f(x)) − V(x) = ΔV(z) + w·d + 2 f(z)ᵀPρ + 2dᵀPη + ηᵀPη with w = 2[P(f(z) − z) + GᵀP f(z)],
    G = ∂f/∂x − I at the center (in grid coordinates), ρ the second-order remainder of f.
    The linear term is bounded exactly over the cell (|w|ᵀh) instead of term by term, which keeps
    the cancellation between the drift and the Jacobian parts.  w is evaluated at every parameter
    sample (plus the parameter-sampling margin of G) and with f(z) ∈ [ŷ − ε, ŷ + ε].
    """
    from shieldkit.safety.lipschitz import _eval_jac_entries

    d = z.shape[1]
    T = np.eye(d) if ctx.T is None else ctx.T
    Ti = np.eye(d) if ctx.Tinv is None else ctx.Tinv
    aT, aTi = np.abs(T), np.abs(Ti)
    P, aP = ctx.P, ctx.absP
    tau = ctx.params.tau
    xc = z @ Ti.T
    S = ctx.psamples
    n, ns = z.shape[0], S.shape[0]
    if ctx.acc_tables is not None and sub_idx is not None and f in ctx.acc_tables:
        ai = np.argmax(force[:, None] == ctx.forces[None, :], axis=1)
        e4 = ctx.acc_tables[f][2][sub_idx[:, 0], sub_idx[:, 1], ai]
    else:
        V7 = np.column_stack([
            np.repeat(xc[:, 2], ns), np.repeat(xc[:, 3], ns), np.repeat(force, ns),
            np.tile(S[:, 0], n), np.tile(S[:, 1], n), np.tile(S[:, 2], n), np.tile(S[:, 3], n),
        ])
        e4 = _eval_jac_entries(tau, ctx.params.gravity, V7).reshape(n, ns, 4)
    Py = y @ P  # (n, d)
    Pe = eps @ aP
    if ctx.T is None:
        # G has the fixed sparsity of the cart-pole step: write Gᵀv out (hot path)
        def gt(v, e):
            out = np.zeros((n, ns, 4))
            out[..., 1] = tau * v[:, None, 0]
            out[..., 2] = e[..., 0] * v[:, None, 1] + e[..., 2] * v[:, None, 3]
            out[..., 3] = e[..., 1] * v[:, None, 1] + tau * v[:, None, 2] + e[..., 3] * v[:, None, 3]
            return out

        w = 2 * ((y - z) @ P)[:, None, :] + 2 * gt(Py, e4)
        wb = np.abs(w) + 2 * Pe[:, None, :] + 2 * gt(Pe, np.abs(e4))
    else:
        Gx = np.zeros((n, ns, 4, 4))
        Gx[..., 0, 1] = tau
        Gx[..., 2, 3] = tau
        Gx[..., 1, 2], Gx[..., 1, 3], Gx[..., 3, 2], Gx[..., 3, 3] = e4[..., 0], e4[..., 1], e4[..., 2], e4[..., 3]
        G = np.einsum("ij,nsjk,kl->nsil", T, Gx, Ti)  # grid coordinates
        w = 2 * ((y - z) @ P)[:, None, :] + 2 * np.einsum("nsji,nj->nsi", G, Py)  # (n, s, d)
        wb = np.abs(w) + 2 * Pe[:, None, :] + 2 * np.einsum("nsji,nj->nsi", np.abs(G), Pe)
    # parameter-sampling margin of G: |dG| <= |T| (sum_j s_j/2 |d entries / d p_j|) |T^-1|
    dEp = (ctx.dE[:4, 3:7] * (ctx.pspacing / 2)).sum(axis=1)
    dGx = np.zeros((4, 4))
    dGx[1, 2], dGx[1, 3], dGx[3, 2], dGx[3, 3] = dEp
    dG = aT @ dGx @ aTi
    W = wb.max(axis=1) + 2 * (np.abs(Py) + Pe) @ dG  # (n, d)
    # second-order remainder of f: |rho_i| <= 1/2 sum_a |T_ia| hxᵀ H_a hx, hx = |T^-1| h
    dE = ctx.dE
    hx = aTi @ h if h.ndim == 1 else h @ aTi.T
    hx = np.broadcast_to(hx, z.shape)
    H1, H3 = hessian_bounds(dE)
    r_x = np.zeros(z.shape)
    r_x[:, 1] = _quad(H1, hx)
    r_x[:, 3] = _quad(H3, hx)
    rho = 0.5 * r_x @ aT.T
    hb = np.broadcast_to(h, z.shape)
    D = (
        _quad(P, y) - _quad(P, z) + 2 * np.sum(np.abs(Py) * eps, -1) + _quad(aP, eps)
        + np.sum(W * hb, -1)
        + 2 * np.sum((np.abs(Py) + Pe) * rho, -1)
        + 2 * np.sum((hb @ aP) * eta, -1) + _quad(aP, eta)
    )
    return D


_DEBUG = None  # dict: per-branch term breakdown of _increment_saturated (diagnostics)


def _box_quad_sup(M, h):
    """Sound upper bound of sup_{|d| <= h} dᵀMd for symmetric M (…, d, d), h (d,): ≥ 0.

    min of (i) Σ_i max(M_ii, 0) h_i² + Σ_{i≠j} |M_ij| h_i h_j and
    (ii) max(λ_max(H M H), 0) · d with H = diag(h) (|e|² ≤ d for |e_i| ≤ 1); 0 when M ⪯ 0.
    """
    dd = M.shape[-1]
    eye = np.eye(dd, dtype=bool)
    Mt = np.where(eye, np.maximum(M, 0.0), np.abs(M))
    b1 = np.einsum("...ij,i,j->...", Mt, h, h)
    HMH = M * np.outer(h, h)
    lam = np.linalg.eigvalsh(HMH)[..., -1]
    b2 = np.maximum(lam, 0.0) * dd
    return np.minimum(b1, b2)


def _increment_saturated(ctx, z, h, kz, uc, du, y, eps, eta):
    """Exact closed-loop increment bound for u = clip(K m, ±u_max) (module docstring, item 4'').

    With d = x − z, s = K d + K n, u_c = clip(K z): u − u_c = θ s for some θ ∈ [0, 1] (clip is
    monotone and 1-Lipschitz; θ = 1 where the cell's input range cannot saturate, θ = 0 where
    it is saturated on one side throughout).  f is affine in u, so with F0 = f(z, u_c) and
    G = ∂f/∂x − I at (z, u_c):
        f(x, u) = F0 + (I + G) d + θ b(z) s + ρ,
        |ρ| ≤ ρ̄ = ½ hᵀH̄ h + |∂G/∂u| du h      (Hessian in (θ, θ̇) at fixed u; u–x cross term).
    For fixed ρ, V(f) is convex in θ, so sup over θ ∈ [0, 1] is at θ ∈ {0, 1}: the branches
    J_0 = I + G (saturated) and J_1 = I + G + bK with the noise input bKn (unsaturated, the
    closed-loop Jacobian).  For each branch, exactly in d:
        V(F0 + J d + βbKn + ρ) − V(z + d) = ΔV(z) + 2(JᵀPF0 − Pz)·d + dᵀ(JᵀPJ − P)d
                                             + [noise terms] + [ρ terms],
    the linear part bounded by |·|ᵀh and the quadratic part by :func:`_box_quad_sup` — the
    stable closed loop makes it ≤ 0, which the term-by-term bound (item 4) cannot see.  All at
    every parameter sample, with F0 ∈ ŷ ± ε, plus the parameter-sampling margins of G and b.
    """
    from shieldkit.safety.lipschitz import _eval_jac_entries

    P, aP = ctx.P, ctx.absP
    p = ctx.params
    tau = p.tau
    d = z.shape[1]
    T = np.eye(d) if ctx.T is None else ctx.T
    Ti = np.eye(d) if ctx.Tinv is None else ctx.Tinv
    aT, aTi = np.abs(T), np.abs(Ti)
    Kx = ctx.K
    K = Kx @ Ti  # grid coordinates: u = K y
    aK = np.abs(K)
    nx = ctx.noise if ctx.noise_x is None else ctx.noise_x
    xc = z @ Ti.T  # centers in state coordinates
    hx = aTi @ h  # half widths of the cell's state-space bounding box
    S = ctx.psamples
    n, ns = z.shape[0], S.shape[0]
    V7 = np.column_stack([
        np.repeat(xc[:, 2], ns), np.repeat(xc[:, 3], ns), np.repeat(uc, ns),
        np.tile(S[:, 0], n), np.tile(S[:, 1], n), np.tile(S[:, 2], n), np.tile(S[:, 3], n),
    ])
    e4 = _eval_jac_entries(tau, p.gravity, V7).reshape(n, ns, 4)
    zz = np.broadcast_to(xc[:, None, :], (n, ns, 4))
    kw = dict(masspole=S[None, :, 0], length=S[None, :, 1], masscart=S[None, :, 2])
    b = step(zz, np.broadcast_to(S[None, :, 3], (n, ns)), p, **kw) - step(zz, np.zeros((n, ns)), p, **kw)
    b[..., 0] = 0.0
    b[..., 2] = 0.0
    J0 = np.broadcast_to(np.eye(4), (n, ns, 4, 4)).copy()
    J0[..., 0, 1] += tau
    J0[..., 2, 3] += tau
    J0[..., 1, 2], J0[..., 1, 3], J0[..., 3, 2], J0[..., 3, 3] = e4[..., 0], e4[..., 1], e4[..., 2], 1 + e4[..., 3]
    J0[..., 1, 1] = 1.0
    if ctx.T is not None:
        J0 = np.einsum("ij,nsjk,kl->nsil", T, J0, Ti)
        b = b @ T.T
    J1 = J0 + b[..., :, None] * K[None, None, None, :]
    # parameter-sampling margins: |ΔG| <= Σ_j s_j/2 |dE/dp_j|, |Δb| likewise (rows 1, 3)
    half = ctx.pspacing / 2
    dEp = (ctx.dE[:4, 3:7] * half).sum(axis=1)
    dG = np.zeros((4, 4))
    dG[1, 2], dG[1, 3], dG[3, 2], dG[3, 3] = dEp
    db = np.zeros(4)
    db[1], db[3] = (ctx.dE[12:14, 3:7] * half).sum(axis=1)
    dG = aT @ dG @ aTi
    db = aT @ db
    Py = y @ P
    Pe = eps @ aP
    aPy = np.abs(Py) + Pe  # bound of |P F0|
    kd = float(np.abs(Kx) @ nx)  # |K n| <= |K| δ (state coordinates)
    # remainder of f beyond the branch's affine model
    dE = ctx.dE
    H1, H3 = hessian_bounds(dE)
    rho = np.zeros(z.shape)
    rho[:, 1] = 0.5 * (hx @ H1 @ hx) + (dE[0, 2] * hx[2] + dE[1, 2] * hx[3]) * du
    rho[:, 3] = 0.5 * (hx @ H3 @ hx) + (dE[2, 2] * hx[2] + dE[3, 2] * hx[3]) * du
    rho = rho @ aT.T  # grid coordinates: |T ρ_x| <= |T| |ρ_x|
    base = _quad(P, y) - _quad(P, z) + 2 * np.sum(np.abs(Py) * eps, -1) + _quad(aP, eps)  # >= ΔV(z)
    Pz = z @ P
    outs = []
    for beta, J in ((0, J0), (1, J1)):
        dJ = dG if beta == 0 else dG + np.outer(db, aK)
        aJ = np.abs(J) + dJ  # bound of |J| over the parameter box
        # linear part 2(JᵀPF0 − Pz)·d
        g = 2 * (np.einsum("nsji,nj->nsi", J, Py) - Pz[:, None, :])
        lin = (np.einsum("nsi,i->ns", np.abs(g) + 2 * np.einsum("nsji,nj->nsi", aJ, Pe), h)
               + (2 * (aPy @ dJ) @ h)[:, None])
        # quadratic part dᵀ(JᵀPJ − P)d (+ parameter margin of J)
        M = np.einsum("nsji,jk,nskl->nsil", J, P, J) - P
        quad = _box_quad_sup(M, h)
        Jh = np.abs(J) @ h + dJ @ h  # (n, s, 4) bound of |J d|
        quad = quad + 2 * np.einsum("nsi,ij,j->ns", Jh, aP, dJ @ h) + _quad(aP, dJ @ h)
        # ρ terms: 2(F0 + J d + βbKn)ᵀPρ + ρᵀPρ
        nb = beta * (np.abs(b) + db) * kd  # bound of |b K n|
        rr = 2 * np.einsum("nsi,ni->ns", aPy[:, None, :] + (Jh + nb) @ aP, rho) + _quad(aP, rho)[:, None]
        tot = lin + quad + rr
        if beta == 1:
            bv = np.abs(np.einsum("nsi,ni->ns", b, Py)) + np.einsum("nsi,ni->ns", np.abs(b), Pe) + (aPy @ db)[:, None]
            tot = tot + 2 * bv * kd + 2 * np.einsum("nsi,ij,nsj->ns", Jh, aP, nb) + _quad(aP, nb)
        outs.append(tot.max(axis=1))
        if _DEBUG is not None:
            _DEBUG[beta] = dict(lin=lin.max(1), quad=quad.max(1), rr=rr.max(1), tot=tot.max(1), base=base)
    wu = aK @ (h + ctx.noise)
    um = ctx.u_max
    unsat = (np.abs(kz) + wu) <= um
    fullsat = (kz - wu >= um) | (kz + wu <= -um)
    inc = np.where(unsat, outs[1], np.where(fullsat, outs[0], np.maximum(outs[0], outs[1])))
    return base + inc


def _true_chunk(ctx, flat):
    g = _grid_of(ctx)
    idx = g.unravel(flat)
    z = g.centers(flat)
    sub_idx = idx[:, [2, 3]] if ctx.kind == "cartpole" else None
    req, U, D, dec, vmin, vmax = _eval_cells(ctx, z, g.half_widths, idx, None, 1, sub_idx)
    return req, U, D, dec, vmin, vmax


def _refine_chunk(ctx, job):
    flat, act, kf = job[:3]
    c_cap = job[3] if len(job) > 3 else np.inf  # sub-cells with V_min > c_cap hold no state of V(c_cap)
    g = _grid_of(ctx)
    d = g.dim
    idx = g.unravel(flat)
    z = g.centers(flat)
    hs = g.half_widths / kf
    offs = np.array(list(itertools.product(range(kf), repeat=d)))  # (S, d)
    S = offs.shape[0]
    zs = (z - g.half_widths)[:, None, :] + (2 * offs[None] + 1) * hs  # (N, S, d)
    idx_s = np.repeat(idx, S, axis=0)
    sub_idx = None
    if ctx.kind == "cartpole":
        sub_idx = (idx[:, None, [2, 3]] * kf + offs[None][:, :, [2, 3]]).reshape(-1, 2)
    acts = None if act is None else np.repeat(act, S)
    req, U, D, dec, vmin, vmax = _eval_cells(ctx, zs.reshape(-1, d), hs, idx_s, acts, kf, sub_idx)
    n = flat.size
    out = np.where(vmin[:, None] > c_cap, 0.0, req)
    dec = dec | (vmin[:, None] > c_cap)
    return out[:, 0].reshape(n, S).max(1), dec[:, 0].reshape(n, S).all(1)


# --------------------------------------------------------------------------- neighbour filters


def _shift_reduce(arr, shape, radius, op, fill):
    """out[m] = op over neighbours t with |t_k - m_k| <= radius_k of arr[t] (out-of-grid ignored)."""
    shape = tuple(int(s) for s in shape)
    extra = arr.shape[1:]
    a = arr.reshape(shape + extra)
    if not np.any(np.asarray(radius) > 0):
        return arr.copy()
    out = np.full(a.shape, fill, dtype=a.dtype)
    for off in itertools.product(*[range(-r, r + 1) for r in radius]):
        dst, src = [], []
        for o, n in zip(off, shape, strict=False):
            dst.append(slice(max(0, -o), n - max(0, o)))
            src.append(slice(max(0, o), n - max(0, -o)))
        dst, src = tuple(dst), tuple(src)
        out[dst] = op(out[dst], a[src])
    return out.reshape(arr.shape)


# --------------------------------------------------------------------------- level search


def _sortsearch(g, vmin_m, c_cap):
    """Largest c <= c_cap with g[m] <= c for every m with vmin_m[m] <= c (g fixed). 0.0 if none."""
    if not c_cap > 0:
        return 0.0
    o = np.argsort(vmin_m, kind="stable")
    vs = vmin_m[o]
    G = np.maximum.accumulate(g[o])
    nxt = np.append(vs[1:], np.inf)
    upper = np.minimum(c_cap, np.nextafter(nxt, -np.inf))
    lower = np.maximum(G, vs)
    valid = (lower <= upper) & np.isfinite(lower)
    # prefix must be a real prefix: cells with equal vmin enter together
    valid &= vs < nxt
    if not valid.any():
        return 0.0
    return float(upper[valid].max())


class _Level:
    """Level-search state on the full arrays (main process)."""

    def __init__(self, shape, radius, vmin_t, req, action_sets=None):
        self.shape, self.radius = shape, radius
        self.vmin_t = vmin_t
        self.req = req
        self.sets = action_sets  # None = table mode (min over actions), else (cells, k) bool
        self.vmin_m = _shift_reduce(vmin_t, shape, radius, np.minimum, np.inf)

    def R(self, c):
        masked = np.where((self.vmin_t <= c)[:, None], self.req, -np.inf)
        return _shift_reduce(masked, self.shape, self.radius, np.maximum, -np.inf)

    def g(self, R):
        if self.sets is None:
            return R.min(axis=1)
        return np.where(self.sets, R, -np.inf).max(axis=1)

    def feasible(self, c, c_cap):
        if c > c_cap:
            return False
        gg = self.g(self.R(c))
        need = self.vmin_m <= c
        return bool(np.all(gg[need] <= c))

    def search(self, c_cap, max_iter=12):
        best, c = 0.0, c_cap
        for _ in range(max_iter):
            cn = _sortsearch(self.g(self.R(c)), self.vmin_m, c_cap)
            if cn <= c:
                verified = True
            else:
                verified = self.feasible(cn, c_cap)
            if not verified:
                break
            if cn > best:
                best = cn
            if cn == c:
                break
            c = cn
        return best


# --------------------------------------------------------------------------- public helpers


def constraint_level(P, state_bounds: dict) -> float:
    """Largest c with the bounding box of V(c) inside |x_k| <= bound_k (condition ii)."""
    Pinv = np.linalg.inv(np.asarray(P, float))
    cs = [b**2 / Pinv[k, k] for k, b in state_bounds.items()]
    return float(min(cs)) if cs else np.inf


def grid_level(P, grid: Grid, noise) -> float:
    """Largest c with the bounding box of V(c), inflated by δ, inside the grid box (condition iii)."""
    Pinv = np.linalg.inv(np.asarray(P, float))
    room = np.minimum(grid.hi, -grid.lo) - np.asarray(noise, float)
    if np.any(room <= 0):
        return 0.0
    return float(np.min(room**2 / np.diag(Pinv)))


def cartpole_state_bounds(params: CartPoleParams = NOMINAL) -> dict:
    return {0: params.x_threshold, 2: params.theta_threshold}


def certification_grid(P, noise=None, cells=32, c_max=None, params: CartPoleParams = NOMINAL,
                       state_bounds=None, pad: float = 1e-9, transform=None) -> Grid:
    """Grid box = bounding box of the candidate ellipsoid V(c_max) inflated by δ.

    ``c_max`` defaults to the constraint level (ii); ``cells`` is an int or (d,) cells per dimension.
    With ``transform`` T the box is in grid coordinates y = T x (ellipsoid yᵀ T⁻ᵀPT⁻¹ y ≤ c, noise |T|δ).
    """
    P = np.asarray(P, float)
    d = P.shape[0]
    noise = np.zeros(d) if noise is None else np.asarray(noise, float)
    sb = cartpole_state_bounds(params) if state_bounds is None else state_bounds
    c = constraint_level(P, sb) if c_max is None else min(c_max, constraint_level(P, sb))
    T = resolve_transform(transform, P)
    if T is not None:
        Tinv = np.linalg.inv(T)
        P, noise = Tinv.T @ P @ Tinv, np.abs(T) @ noise
    half = np.sqrt(c * np.diag(np.linalg.inv(P))) + noise
    half = half * (1 + pad) + pad
    shape = np.broadcast_to(np.asarray(cells, np.int64), (d,))
    return Grid(-half, half, shape)


def ellipsoid_volume(P, c: float) -> float:
    """Volume of {xᵀPx <= c}."""
    from math import gamma, pi

    P = np.asarray(P, float)
    d = P.shape[0]
    if not c > 0:
        return 0.0
    return float(pi ** (d / 2) / gamma(d / 2 + 1) * c ** (d / 2) / np.sqrt(np.linalg.det(P)))


def linear_policy_action_sets(K, grid: Grid) -> np.ndarray:
    """Exact action sets of sign(Kx) per cell: (cells, 2) bool, action 1 = Kx >= 0 side.

    Kx is linear, so its range over a cell is [Kz - |K|h, Kz + |K|h] — the values at
    the 2^d corners.  Action 1 (push +x) is possible iff the max is >= 0, action 0
    iff the min is <= 0 (both on the switching surface).
    """
    K = np.asarray(K, float).ravel()
    z = grid.centers(np.arange(grid.n_cells))
    kz = z @ K
    w = np.abs(K) @ grid.half_widths
    return np.column_stack([kz - w <= 0, kz + w >= 0])


# --------------------------------------------------------------------------- drivers


def _check_P(P, d):
    P = np.asarray(P, float)
    if P.shape != (d, d):
        raise ConfigError(f"P: expected a ({d}, {d}) matrix, got {P.shape}")
    if not np.allclose(P, P.T, rtol=1e-9, atol=1e-12):
        raise ConfigError("P: must be symmetric")
    P = (P + P.T) / 2
    if np.linalg.eigvalsh(P).min() <= 0:
        raise ConfigError("P: must be positive definite")
    return P


def _noise(noise, d):
    n = np.zeros(d) if noise is None else np.asarray(noise, float).ravel()
    if n.shape != (d,) or np.any(n < 0) or not np.all(np.isfinite(n)):
        raise ConfigError(f"noise: expected ({d},) non-negative finite bounds, got {noise!r}")
    return n


def _params_of(plant):
    if plant is None or plant is CartPoleParams:
        return NOMINAL
    if isinstance(plant, CartPoleParams):
        return plant
    raise ConfigError(f"plant: expected CartPoleParams (class or instance), got {plant!r}")


def _param_samples(params, param_box, n_param):
    pint = _param_intervals(params, param_box)
    axes = [_axis(lo, hi, n_param) for lo, hi in pint]
    S = np.array(list(itertools.product(*[a for a, _ in axes])))
    return S, np.array([s for _, s in axes]), pint


def _gp_tables(gp, grid, forces, factors):
    feats = tuple(getattr(gp, "feature_index", (0, 1, 2, 3, 4)))
    if not set(feats) <= {2, 3, 4}:
        return None
    tabs = {"beta": float(gp.beta)}
    for f in factors:
        th = grid.lo[2] + (np.arange(grid.shape[2] * f) + 0.5) * grid.spacing[2] / f
        td = grid.lo[3] + (np.arange(grid.shape[3] * f) + 0.5) * grid.spacing[3] / f
        T, D, F = np.meshgrid(th, td, forces, indexing="ij")
        Z = np.zeros((T.size, 5))
        Z[:, 2], Z[:, 3], Z[:, 4] = T.ravel(), D.ravel(), F.ravel()
        mu, sig = gp.predict(Z)
        sh = (th.size, td.size, len(forces), 4)
        tabs[f] = (np.asarray(mu).reshape(sh), np.asarray(sig).reshape(sh), np.asarray(forces, float))
    return tabs


def _acc_tables(grid, forces, params, S, sp, dpar, factors):
    """Per (θ, θ̇) sub-axis center × action: the parameter-robust velocity update and Jacobian entries.

    The cart-pole step is x⁺ = x + τ(ẋ, a_x, θ̇, a_θ) with the accelerations depending on
    (θ, θ̇, u, p) only, so the center prediction of every cell is the exact position rows plus
    a table lookup (evaluated once per unique (θ, θ̇, u), like the GP).
    """
    from shieldkit.safety.lipschitz import _eval_jac_entries

    out = {}
    tau = params.tau
    ns = S.shape[0]
    for f in factors:
        th = grid.lo[2] + (np.arange(grid.shape[2] * f) + 0.5) * grid.spacing[2] / f
        td = grid.lo[3] + (np.arange(grid.shape[3] * f) + 0.5) * grid.spacing[3] / f
        TH, TD = np.meshgrid(th, td, indexing="ij")
        pts = np.zeros((TH.size, 4))
        pts[:, 2], pts[:, 3] = TH.ravel(), TD.ravel()
        mids, halfs, e4s = [], [], []
        for fv in forces:
            ys = step(np.broadcast_to(pts[:, None], (pts.shape[0], ns, 4)), fv * S[None, :, 3], params,
                      masspole=S[None, :, 0], length=S[None, :, 1], masscart=S[None, :, 2])
            ys = ys - pts[:, None, :]
            ys[..., 0] = 0.0  # position rows are exact: x + τ ẋ, θ + τ θ̇ (added per cell)
            ys[..., 2] = 0.0
            lo, hi = ys.min(1), ys.max(1)
            pi, pj = np.meshgrid(np.arange(th.size) // f, np.arange(td.size) // f, indexing="ij")
            dp = dpar[pi.ravel(), pj.ravel()]  # parent block's |df/dp| bound
            mids.append((lo + hi) / 2)
            halfs.append((hi - lo) / 2 + (dp * (sp / 2)[None, None, :]).sum(-1))
            V7 = np.column_stack([np.repeat(pts[:, 2], ns), np.repeat(pts[:, 3], ns), np.full(pts.shape[0] * ns, fv),
                                  np.tile(S[:, 0], pts.shape[0]), np.tile(S[:, 1], pts.shape[0]),
                                  np.tile(S[:, 2], pts.shape[0]), np.tile(S[:, 3], pts.shape[0])])
            e4s.append(_eval_jac_entries(tau, params.gravity, V7).reshape(pts.shape[0], ns, 4))
        sh = (th.size, td.size, len(forces))
        out[f] = (np.stack(mids, 1).reshape(sh + (4,)), np.stack(halfs, 1).reshape(sh + (4,)),
                  np.stack(e4s, 1).reshape(sh + (ns, 4)))
    return out


def _cartpole_blocks(grid, noise, forces_or_range, params, param_box, n_block=3, n_param_block=3, safety=2.0,
                     continuous=False, edges=None):
    if edges is None:
        te = grid.lo[2] + np.arange(grid.shape[2] + 1) * grid.spacing[2]
        de = grid.lo[3] + np.arange(grid.shape[3] + 1) * grid.spacing[3]
    else:
        te, de = edges
    if continuous:
        forces = np.linspace(forces_or_range[0], forces_or_range[1], 9)
    else:
        forces = np.asarray(forces_or_range, float)
    deriv = global_derivative_bound((te[0], te[-1]), (de[0], de[-1]), forces, params, param_box, safety=safety)
    if continuous:
        # u is a continuous coordinate: bound with a u-grid and the u-derivative margin
        E = block_entry_bounds(te, de, forces, params, param_box, n_block, n_param_block, deriv)
        E = E + (np.diff(forces)[0] / 2) * deriv.dE[:, 2][None, None, :]
    else:
        E = block_entry_bounds(te, de, forces, params, param_box, n_block, n_param_block, deriv)
    return entries_to_abar(E, params.tau), entries_to_param_bound(E), entries_to_input_bound(E), deriv.dE


def _run_certification(ctx, grid, radius, refine, backend, n_workers, ray_address, chunk_size, c_cap,
                       require_nonempty, action_sets=None, max_refine=200_000, timing=None, L_pi=0.0,
                       n_fail_report=10):
    timing = {} if timing is None else timing
    t0 = time.perf_counter()
    k = 1 if ctx.kind == "saturated" else ctx.forces.size
    chunks = list(grid.chunks(chunk_size // max(k, 1) or 1))
    parts = map_chunks(_true_chunk, ctx, chunks, backend, n_workers, ray_address)
    req = np.concatenate([p[0] for p in parts])
    U = np.concatenate([p[1] for p in parts])
    D = np.concatenate([p[2] for p in parts])
    dec = np.concatenate([p[3] for p in parts])
    vmin_t = np.concatenate([p[4] for p in parts])
    vmax_t = np.concatenate([p[5] for p in parts])
    timing["cells_s"] = time.perf_counter() - t0
    n_evals = grid.n_cells * k

    t1 = time.perf_counter()
    lv = _Level(grid.shape, radius, vmin_t, req, action_sets)
    c_n = lv.search(c_cap)
    levels = [c_n]
    refined = np.zeros(req.shape, bool)
    n_ref_evals = 0
    sat = ctx.kind == "saturated" and np.isfinite(c_cap)

    def refine_round(kf, thr, c_n, cap):
        # cap: sub-cells with V_min > cap are dropped (they hold no state of V(cap)), so every
        # requirement refined here is valid for levels <= cap only; the search is capped at it
        nonlocal lv, n_ref_evals
        cand = (vmin_t[:, None] <= cap) & (req > thr)
        if action_sets is not None:
            # only actions the policy may take somewhere next to the cell matter
            near = _shift_reduce(action_sets, grid.shape, radius, np.logical_or, False)
            cand &= near
        ti, ai = np.nonzero(cand)
        if ti.size == 0:
            return c_n, False
        order = np.argsort(vmin_t[ti], kind="stable")[:max_refine]
        ti, ai = ti[order], ai[order]
        per = max(1, chunk_size // (kf**grid.dim))
        jobs = [(ti[s : s + per], None if ctx.kind == "saturated" else ai[s : s + per], kf)
                + ((cap,) if ctx.kind == "saturated" else ())
                for s in range(0, ti.size, per)]
        res = map_chunks(_refine_chunk, ctx, jobs, backend, n_workers, ray_address)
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
        lv = _Level(grid.shape, radius, vmin_t, req, action_sets)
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
    out = _finish(ctx, grid, lv, c_n, c_cap, U, D, dec, vmax_t, radius, action_sets, n_fail_report)
    timing["finish_s"] = time.perf_counter() - t2
    timing["total_s"] = time.perf_counter() - t0
    info = {"levels_per_refine": levels, "n_cell_action_evals": n_evals, "n_refine_subcell_evals": n_ref_evals,
            "n_refined_pairs": int(refined.sum()), "neighbour_radius": [int(r) for r in radius]}
    return out, info, L_pi


def _finish(ctx, grid, lv, c_n, c_cap, U, D, dec, vmax_t, radius, action_sets, n_fail_report):
    shape = grid.shape
    vmin_t = lv.vmin_t
    need_t = vmin_t <= c_n
    R = lv.R(c_n)
    need_m = lv.vmin_m <= c_n
    admissible = (R <= c_n) & need_m[:, None]
    # next-V bound on true cells restricted to V(c_n): min(U, min(c_n, Vmax) + D), and <= c_n when req <= c_n
    Ueff = np.minimum(U, np.minimum(c_n, vmax_t)[:, None] + D)
    Ueff = np.where(lv.req <= c_n, np.minimum(Ueff, c_n), Ueff)
    upper = _shift_reduce(np.where(need_t[:, None], Ueff, -np.inf), shape, radius, np.maximum, -np.inf)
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
    poss_t = _shift_reduce(poss_m, shape, radius, np.logical_or, False)
    bad_t = need_t & np.any(poss_t & ~dec, axis=1)
    c_0 = float(min(c_n, vmax_t[bad_t].max())) if bad_t.any() else 0.0
    dec_ok_t = dec | (vmax_t <= c_0)[:, None]
    dec_m = _shift_reduce(np.where(need_t[:, None], dec_ok_t, True), shape, radius, np.logical_and, True)
    admissible_dec = admissible & dec_m
    # margins and failures
    g_n = lv.g(R)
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
                v_max=_shift_reduce(vmax_t, shape, radius, np.maximum, -np.inf),
                n_inside=int(need_m.sum()), n_failing=int(fail.sum()), worst_margin=worst_margin,
                failures=failures, c_cap=float(c_cap))


def _result(P, grid, noise, forces, out, info, timing, L_pi, abar_blocks, P_kind="table", T=None):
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


def _radius(grid, noise):
    # measured cells reachable from a true cell: |offset_k| <= ceil(δ_k / s_k)
    # (no epsilon shaving: one neighbour too many is only conservative)
    return tuple(int(np.ceil(n / s)) if n > 0 else 0 for n, s in zip(noise, grid.spacing, strict=False))


def resolve_transform(transform, P):
    """None → None; "cholesky" → Lᵀ with P = L Lᵀ (V = |y|² in grid coordinates); else a (4, 4) matrix."""
    if transform is None:
        return None
    if isinstance(transform, str):
        if transform != "cholesky":
            raise ConfigError(f"transform: expected None, 'cholesky' or a matrix, got {transform!r}")
        return np.linalg.cholesky(np.asarray(P, float)).T
    T = np.asarray(transform, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or abs(np.linalg.det(T)) < 1e-12:
        raise ConfigError("transform: must be an invertible (4, 4) matrix")
    return T


def _cartpole_ctx(P, grid, forces, plant, param_box, gp, noise, n_param, refine, kind="cartpole",
                  K=None, u_max=0.0, safety=2.0, T=None):
    params = _params_of(plant)
    if grid.dim != 4:
        raise ConfigError(f"grid: the cart-pole certificate needs a 4-D grid, got {grid.dim}-D")
    S, sp, _ = _param_samples(params, param_box, n_param)
    if T is not None:
        if kind not in ("cartpole", "saturated"):
            raise ConfigError("transform: only supported for the cart-pole certificates")
        Tinv = np.linalg.inv(T)
        c, hw = (grid.lo + grid.hi) / 2, (grid.hi - grid.lo) / 2
        rng_x = [(Tinv[k] @ c - np.abs(Tinv[k]) @ hw - noise[k], Tinv[k] @ c + np.abs(Tinv[k]) @ hw + noise[k])
                 for k in (2, 3)]
        nb = 24
        te = np.linspace(*rng_x[0], nb + 1)
        de = np.linspace(*rng_x[1], nb + 1)
        if kind == "saturated":
            ab_x, dpar, dinp_x, dE = _cartpole_blocks(grid, noise, (-u_max, u_max), params, param_box,
                                                      safety=safety, continuous=True, edges=(te, de))
            dinp = (np.abs(T) @ dinp_x.max(axis=(0, 1)))[None, None]
        else:
            ab_x, dpar, _, dE = _cartpole_blocks(grid, noise, forces, params, param_box, safety=safety,
                                                 edges=(te, de))
            dinp = None
        ab_x = ab_x.max(axis=(0, 1))
        abar = (np.abs(T) @ ab_x @ np.abs(Tinv))[None, None]
        dpar = dpar.max(axis=(0, 1))[None, None]
        Py = Tinv.T @ P @ Tinv
        Py = (Py + Py.T) / 2
        ctx = _Ctx(kind=kind, P=Py, absP=np.abs(Py), forces=np.asarray(forces, float), lo=grid.lo, hi=grid.hi,
                   shape=grid.shape, noise=np.abs(T) @ noise, params=params, psamples=S, pspacing=sp, abar=abar,
                   dpar=dpar, dinp=dinp, gp=gp, gp_tables=None, T=T, Tinv=Tinv, dE=dE,
                   K=None if K is None else np.asarray(K, float).ravel(), u_max=float(u_max), noise_x=noise)
        ctx_abar_x = ab_x
        return ctx, params, ctx_abar_x
    if kind == "saturated":
        gmax = _param_intervals(params, param_box)[3, 1]
        abar, dpar, dinp, dE = _cartpole_blocks(grid, noise, (-u_max, u_max), params, param_box, safety=safety,
                                            continuous=True)
        del gmax
    else:
        abar, dpar, dinp, dE = _cartpole_blocks(grid, noise, forces, params, param_box, safety=safety)
    tables = None
    if gp is not None and kind == "cartpole":
        tables = _gp_tables(gp, grid, np.asarray(forces, float), [2**lv for lv in range(refine + 1)])
    acc = None
    if kind == "cartpole":
        acc = _acc_tables(grid, np.asarray(forces, float), params, S, sp, dpar, [2**lv for lv in range(refine + 1)])
    ctx = _Ctx(kind=kind, P=P, absP=np.abs(P), forces=np.asarray(forces, float), lo=grid.lo, hi=grid.hi,
               shape=grid.shape, noise=noise, params=params, psamples=S, pspacing=sp, abar=abar, dpar=dpar,
               dinp=dinp, gp=None if tables is not None else gp, gp_tables=tables,
               K=None if K is None else np.asarray(K, float).ravel(), u_max=float(u_max), dE=dE, acc_tables=acc)
    return ctx, params, abar


def certify_discrete(
    P, grid: Grid, forces=(-10.0, 10.0), plant=CartPoleParams, param_box=None, gp=None, noise=None,
    c_max=None, refine: int = 2, backend: str = "local", n_workers: int = 2, ray_address: str | None = None,
    chunk_size: int = 65_536, require_nonempty: bool = False, n_param: int = 5, state_bounds=None,
    max_refine: int = 200_000, safety: float = 2.0, transform=None,
) -> CertificateResult:
    """Certify invariance of V(c_n) under a per-cell constant-action table (module docstring).

    Args:
        P: (4, 4) Lyapunov matrix.  grid: the cell grid (see :func:`certification_grid`).
        forces: nominal force of each discrete action (action a ↔ forces[a]; default 0 = −10 N).
        plant: :class:`CartPoleParams` (class → nominal) — the nominal model h.
        param_box: intervals of the true parameters, keys in ``PARAM_NAMES``
            (``force_gain`` multiplies the force).  gp: band with ``predict``/``beta``/
            ``feature_index`` or None (then the parameter worst case is the model error).
        noise: (4,) sensor-noise bound δ.  c_max: optional cap on the level.
        refine: adaptive refinement levels.  backend/n_workers/ray_address: see backends.
        require_nonempty: raise :class:`CertificationError` instead of returning c_n = 0.
    """
    t0 = time.perf_counter()
    P = _check_P(P, 4)
    noise = _noise(noise, 4)
    forces = np.asarray(forces, float).ravel()
    if forces.size < 1 or forces.size > 8:
        raise ConfigError(f"forces: need 1 to 8 discrete actions, got {forces.size}")
    T = resolve_transform(transform, P)
    ctx, params, abar_x = _cartpole_ctx(P, grid, forces, plant, param_box, gp, noise, n_param, refine,
                                        safety=safety, T=T)
    timing = {"bounds_s": time.perf_counter() - t0}
    sb = cartpole_state_bounds(params) if state_bounds is None else state_bounds
    c_cap = min(constraint_level(P, sb), grid_level(ctx.P, grid, ctx.noise), np.inf if c_max is None else float(c_max))
    radius = _radius(grid, ctx.noise)
    out, info, L_pi = _run_certification(ctx, grid, radius, refine, backend, n_workers, ray_address, chunk_size,
                                         c_cap, require_nonempty, max_refine=max_refine, timing=timing)
    info["param_box"] = {k: list(v) for k, v in (param_box or {}).items()}
    return _result(P, grid, noise, forces, out, info, timing, 0.0, abar_x, T=T)


def certify_policy(
    P, grid: Grid, policy_action_sets, forces=(-10.0, 10.0), plant=CartPoleParams, param_box=None, gp=None,
    noise=None, c_max=None, refine: int = 1, backend: str = "local", n_workers: int = 2, ray_address=None,
    chunk_size: int = 65_536, require_nonempty: bool = False, n_param: int = 5, state_bounds=None,
    L_pi: float = 0.0, max_refine: int = 200_000, transform=None,
) -> CertificateResult:
    """Certify a given policy: measured cell m passes iff EVERY action in its set keeps V(c) invariant.

    ``policy_action_sets``: (cells, k) bool, the actions the policy may take on measured states
    in each cell (e.g. :func:`linear_policy_action_sets`).
    """
    t0 = time.perf_counter()
    P = _check_P(P, 4)
    noise = _noise(noise, 4)
    forces = np.asarray(forces, float).ravel()
    sets = np.asarray(policy_action_sets, bool)
    if sets.shape != (grid.n_cells, forces.size):
        raise ConfigError(f"policy_action_sets: expected shape {(grid.n_cells, forces.size)}, got {sets.shape}")
    T = resolve_transform(transform, P)
    ctx, params, abar_x = _cartpole_ctx(P, grid, forces, plant, param_box, gp, noise, n_param, refine, T=T)
    timing = {"bounds_s": time.perf_counter() - t0}
    sb = cartpole_state_bounds(params) if state_bounds is None else state_bounds
    c_cap = min(constraint_level(P, sb), grid_level(ctx.P, grid, ctx.noise), np.inf if c_max is None else float(c_max))
    radius = _radius(grid, ctx.noise)
    out, info, _ = _run_certification(ctx, grid, radius, refine, backend, n_workers, ray_address, chunk_size, c_cap,
                                      require_nonempty, action_sets=sets, max_refine=max_refine, timing=timing)
    info["param_box"] = {k: list(v) for k, v in (param_box or {}).items()}
    return _result(P, grid, noise, forces, out, info, timing, L_pi, abar_x, P_kind="policy", T=T)


def certify_saturated_linear(
    P, K, u_max: float, grid: Grid, plant=CartPoleParams, param_box=None, gp=None, noise=None, c_max=None,
    refine: int = 1, backend: str = "local", n_workers: int = 2, ray_address=None, chunk_size: int = 65_536,
    require_nonempty: bool = False, n_param: int = 5, state_bounds=None, max_refine: int = 200_000,
    transform=None, safety: float = 2.0, radius: bool = True,
) -> CertificateResult:
    """Continuous-force variant: invariance of V(c_n) under u = clip(K m, ±u_max), m the measured state.

    The result has one action column (index 0 = the saturated linear law).  ``transform``
    ("cholesky" recommended, or a matrix T) states the grid in y = T x (build it with
    ``certification_grid(P, noise, cells, transform="cholesky")``).  ``radius``: also compute
    the per-cell error radius of the continuous shield (``cell_radius``, docs/artifact.md).
    """
    t0 = time.perf_counter()
    P = _check_P(P, 4)
    noise = _noise(noise, 4)
    if not u_max > 0:
        raise ConfigError(f"u_max: must be positive, got {u_max}")
    T = resolve_transform(transform, P)
    ctx, params, abar_x = _cartpole_ctx(P, grid, (0.0,), plant, param_box, gp, noise, n_param, refine,
                                        kind="saturated", K=K, u_max=u_max, safety=safety, T=T)
    timing = {"bounds_s": time.perf_counter() - t0}
    sb = cartpole_state_bounds(params) if state_bounds is None else state_bounds
    c_cap = min(constraint_level(P, sb), grid_level(ctx.P, grid, ctx.noise),
                np.inf if c_max is None else float(c_max))
    radius = (0,) * 4
    out, info, _ = _run_certification(ctx, grid, radius, refine, backend, n_workers, ray_address, chunk_size, c_cap,
                                      require_nonempty, max_refine=max_refine, timing=timing)
    info["param_box"] = {k: list(v) for k, v in (param_box or {}).items()}
    res = _result(P, grid, noise, (0.0,), out, info, timing, float(np.linalg.norm(np.asarray(K, float), 2)),
                  abar_x, P_kind="saturated-linear", T=T)
    if radius:
        t3 = time.perf_counter()
        rad, rinfo = _continuous_radius(res, ctx, params, param_box, gp, K, u_max, n_param, safety, chunk_size)
        timing["radius_s"] = time.perf_counter() - t3
        res = replace(res, cell_radius=rad, info={**res.info, **rinfo})
    return res


def _radius_raw(grid, flat, Ti, S, params, u_max, e_const, aPx):
    """r = √(eᵀ|P|e) per cell, e = e_const + max over samples, u = ±u_max of |f(x_c, u; p) − f_nom(x_c, u)|."""
    xc = grid.centers(flat) @ Ti.T
    n, ns = xc.shape[0], S.shape[0]
    xx = np.broadcast_to(xc[:, None, :], (n, ns, 4))
    kw = dict(masspole=S[None, :, 0], length=S[None, :, 1], masscart=S[None, :, 2])
    err = np.zeros((n, 4))
    for u in (-u_max, u_max):
        ft = step(xx, u * np.broadcast_to(S[None, :, 3], (n, ns)), params, **kw)
        fn = step(xc, np.full(n, u), params)
        err = np.maximum(err, np.abs(ft - fn[:, None, :]).max(axis=1))
    e = e_const + err
    return np.sqrt(np.einsum("ni,ij,nj->n", e, aPx, e))


def _continuous_radius(res, ctx, params, param_box, gp, K, u_max, n_param, safety, chunk_size):
    """Per-cell error radius of the continuous shield (docs/artifact.md) and the backup check.

    For a measured x̂ in the cell (state-space bounding box: center x_c, half widths h_x), the
    true state x = x̂ − n (|n| ≤ δ), any parameter p in the box and any u ∈ [−u_max, u_max]:
        f(x, u; p) − f_nom(x̂, u) = [f(x, u; p) − f(x̂, u; p)] + [f(x̂, u; p) − f_nom(x̂, u)],
    the first bounded by (I + Ā) δ (Ā: |∂f/∂x − I| over all blocks, forces, parameters), the second
    by its value at the cell center (parameter samples, u = ±u_max — it is affine in u), the
    parameter-sampling margin Σ_j s_j/2 |∂f/∂p_j| and its variation over the cell, ≤ 2 Ā_var h_x
    (the constant entries of the Jacobian cancel).  e = sum of the three, r = √(eᵀ|P|e).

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
    if gp is not None:
        info["cell_radius_note"] = "not computed with a GP band (the band is not affine in u); all inf"
        return rad, info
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
    dpar = ctx.dpar.max(axis=(0, 1))  # (4, 4) |∂f/∂p| bound over all blocks
    pmargin = (dpar * (ctx.pspacing / 2)[None, :]).sum(-1)
    hx = np.abs(Ti) @ grid.half_widths
    S = ctx.psamples
    e_noise = (np.eye(4) + abx) @ delta
    e_var = 2 * avar @ hx
    nr = float(np.sqrt(max(0.0, max((np.array(sg) * delta) @ P @ (np.array(sg) * delta)
                                    for sg in itertools.product((-1, 1), repeat=4)))))
    v_out = (np.sqrt(res.c_n) + nr) ** 2
    # nominal, noise-free context for the backup check (same grid / coordinates)
    nctx, _, _ = _cartpole_ctx(P, grid, (0.0,), params, None, None, np.zeros(4), n_param, 0, kind="saturated",
                               K=K, u_max=u_max, safety=safety, T=T)
    n_adm = 0
    n_rel = 0
    for flat in grid.chunks(max(1, chunk_size // 4)):
        r = _radius_raw(grid, flat, Ti, S, params, u_max, e_noise + pmargin + e_var, aPx)
        # backup admissibility on cell ∩ {V <= v_out}
        req, U, D, dec, vmin, vmax = _true_chunk(nctx, flat)
        U_abs = U[:, 0]  # min(U_abs, V_max + D)
        unom = np.minimum(U_abs, np.minimum(vmax, v_out) + D[:, 0])
        rel = vmin <= v_out
        ok = rel & (np.sqrt(np.maximum(unom, 0.0)) + r <= np.sqrt(res.c_n))
        rad[flat] = np.where(ok, r, np.inf)
        n_adm += int(ok.sum())
        n_rel += int(rel.sum())
    info.update({"radius_cells_finite": n_adm, "radius_cells_relevant": n_rel,
                 "radius_noise_P": nr, "radius_min": float(rad[np.isfinite(rad)].min()) if n_adm else float("inf")})
    return rad, info


def certify_generic(
    P, grid: Grid, step_fn, forces, abar, noise=None, model_error=None, state_bounds=None, c_max=None,
    refine: int = 1, chunk_size: int = 65_536, require_nonempty: bool = False, action_sets=None,
    backend: str = "local", n_workers: int = 1,
) -> CertificateResult:
    """Same certificate for any discrete system x⁺ = step_fn(x, u) (batch (N, d), (N,) → (N, d)).

    ``abar``: (d, d) sound bound of |∂step/∂x − I| over the grid box; ``model_error``:
    optional (states, forces) → (N, d) bound of |f_true − step_fn| at the given points.
    Used by the exact small-case tests and by other plants.
    """
    t0 = time.perf_counter()
    P = np.atleast_2d(np.asarray(P, float))
    d = grid.dim
    P = _check_P(P, d)
    noise = _noise(noise, d)
    forces = np.asarray(forces, float).ravel()
    ab = np.asarray(abar, float).reshape(1, 1, d, d)
    ctx = _Ctx(kind="generic", P=P, absP=np.abs(P), forces=forces, lo=grid.lo, hi=grid.hi, shape=grid.shape,
               noise=noise, abar=ab, step_fn=step_fn, model_error=model_error)
    timing = {"bounds_s": time.perf_counter() - t0}
    sb = {} if state_bounds is None else state_bounds
    c_cap = min(constraint_level(P, sb), grid_level(P, grid, noise), np.inf if c_max is None else float(c_max))
    radius = _radius(grid, noise)
    sets = None if action_sets is None else np.asarray(action_sets, bool)
    out, info, _ = _run_certification(ctx, grid, radius, refine, backend, n_workers, None, chunk_size, c_cap,
                                      require_nonempty, action_sets=sets, timing=timing)
    return _result(P, grid, noise, forces, out, info, timing, 0.0, ab)


# --------------------------------------------------------------------------- P for the sampled loop


def noise_invariant_lyapunov(K, noise, u_max: float = 10.0, params: CartPoleParams = NOMINAL, param_box=None,
                             lams=(0.96, 0.97, 0.975, 0.98, 0.985, 0.99), theta_range=0.21, theta_dot_range=1.5,
                             bounds=None, solver: str = "CLARABEL") -> dict:
    """P for the sampled continuous loop u = clip(K(x + n)): a discrete-time invariant-ellipsoid LMI.

    The continuous-time IT2 LMI's P is not one-step invariant under the measurement noise
    (the noise enters as the input disturbance w = K n, |w| ≤ |K|δ, and its effect is O(√c)
    per step against an O(dt·decay·c) decrease).  For the fixed gain K this solves, for each
    λ in ``lams``, the S-procedure LMI (linear in P, ν, μ)
        [JᵀPJ − λP, JᵀPb; bᵀPJ, bᵀPb − ν] ⪯ 0,   λ + ν w̄² ≤ 1 − μ,   max μ,
    over the closed-loop Euler Jacobians J = ∂f/∂x + bK of the cart-pole sampled on
    θ ∈ ±theta_range, θ̇ ∈ ±theta_dot_range, u ∈ [−u_max, u_max], the parameter-box corners,
    with the ellipsoid xᵀPx ≤ 1 inside ``bounds`` (default |x| ≤ 2.4, |θ| ≤ 0.2) and
    |Kx| ≤ u_max − w̄ (no saturation).  Then V(x⁺) ≤ 1 − μ on the boundary for every Jacobian
    sample (a design step, not a proof: the grid certificate decides).  Returns
    dict(P, mu, lam, wbar).  Raises ConfigError if no λ is feasible.
    """
    import cvxpy as cp

    K = np.asarray(K, float).ravel()
    noise = _noise(noise, 4)
    params = _params_of(params)
    wbar = float(np.abs(K) @ noise)
    if not wbar > 0:
        wbar = 1e-9
    pint = _param_intervals(params, param_box)
    corners = list(itertools.product(*[np.unique(r) for r in pint]))
    ths = np.linspace(-theta_range, theta_range, 9)
    thds = np.linspace(-theta_dot_range, theta_dot_range, 5)
    us = np.linspace(-u_max, u_max, 5)
    Js, bs = [], []
    eye = np.eye(4) * 1e-6
    for th, thd, u, (mp, ln, mc, gn) in itertools.product(ths, thds, us, corners):
        x = np.array([0.0, 0.0, th, thd])
        kw = dict(masspole=mp, length=ln, masscart=mc)
        J = ((step(x + eye, np.full(4, u * gn), params, **kw) - step(x - eye, np.full(4, u * gn), params, **kw))
             / 2e-6).T
        b = step(x, (u + 1.0) * gn, params, **kw) - step(x, u * gn, params, **kw)
        Js.append(J + np.outer(b, K))
        bs.append(b)
    cons_b = bounds if bounds is not None else ((np.eye(4)[0], 2.4), (np.eye(4)[2], 0.2))
    best = None
    for lam in lams:
        P = cp.Variable((4, 4), symmetric=True)
        nu = cp.Variable(nonneg=True)
        mu = cp.Variable()
        cons = [P >> 1e-6 * np.eye(4), lam + nu * wbar**2 <= 1 - mu]
        for J, b in zip(Js, bs, strict=True):
            Jb = np.column_stack([J, b])
            M = cp.bmat([[lam * P, np.zeros((4, 1))], [np.zeros((1, 4)), cp.reshape(nu, (1, 1), order="C")]])
            cons.append(Jb.T @ P @ Jb - M << 0)
        for c, bnd in (*cons_b, (K, u_max - wbar)):
            cons.append(cp.bmat([[P, np.asarray(c, float)[:, None]], [np.asarray(c, float)[None, :],
                                                                       np.array([[bnd**2]])]]) >> 0)
        prob = cp.Problem(cp.Maximize(mu), cons)
        try:
            prob.solve(solver=solver)
        except Exception:  # noqa: BLE001 - a failed λ is skipped
            continue
        if prob.status == "optimal" and mu.value is not None and mu.value > 0:
            if best is None or mu.value > best["mu"]:
                Pv = (P.value + P.value.T) / 2
                best = {"P": Pv, "mu": float(mu.value), "lam": float(lam), "wbar": wbar}
    if best is None:
        raise ConfigError("noise_invariant_lyapunov: no λ gives a feasible invariant ellipsoid for this K and δ")
    return best



def sampled_invariance_score(P, forces=(-10.0, 10.0), params: CartPoleParams = NOMINAL, param_box=None,
                             noise=None, n_samples: int = 20_000, fracs=(1.0, 0.85, 0.7, 0.55, 0.4), seed: int = 0,
                             state_bounds=None):
    """Sampled (not certified) invariance check of V(c) under the greedy table with noise.

    For states sampled uniformly in V(c_cap) the possible actions are the nominal-greedy
    argmin_a V(h(m, a)) at the measurements m = x ± δ (corners of the θ/θ̇ noise box),
    and each is scored by its worst next V over the parameter-box corners.  Returns
    ``(overshoot, frac, c)``: the smallest max V(x⁺)/c over the candidate levels
    c = frac·c_cap (a state counts only when V increases), and that level.  An overshoot
    < 1 is necessary (not sufficient) for a non-empty certificate at that level.
    """
    from shieldkit.safety.lipschitz import _param_intervals as _pi

    P = np.asarray(P, float)
    noise = np.zeros(4) if noise is None else np.asarray(noise, float)
    sb = cartpole_state_bounds(params) if state_bounds is None else state_bounds
    c_cap = constraint_level(P, sb)
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n_samples, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u *= rng.random((n_samples, 1)) ** 0.25
    X = np.sqrt(c_cap) * np.linalg.solve(np.linalg.cholesky(P).T, u.T).T
    v0 = _quad(P, X)
    pint = _pi(params, param_box)
    corners = list(itertools.product(*[np.unique(r) for r in pint]))
    forces = np.asarray(forces, float)
    worst = np.full((n_samples, forces.size), -np.inf)
    for mp, ln, mc, gn in corners:
        nxt = np.stack([_quad(P, step(X, f * gn, params, masspole=mp, length=ln, masscart=mc)) for f in forces], 1)
        worst = np.maximum(worst, nxt)
    acts = np.zeros((n_samples, forces.size), bool)
    offs = itertools.product(*[(-1, 1) if n > 0 else (0,) for n in noise])
    for o in offs:
        M = X + np.array(o) * noise
        vm = np.stack([_quad(P, step(M, f, params)) for f in forces], 1)
        acts[np.arange(n_samples), vm.argmin(1)] = True
    w = np.where(acts, worst, -np.inf).max(1)
    req = np.where(w <= v0, 0.0, w)
    best = (np.inf, 0.0, 0.0)
    for f in fracs:
        c = f * c_cap
        ov = float(req[v0 <= c].max() / c)
        if ov < best[0]:
            best = (ov, f, c)
    return best


@dataclass(frozen=True)
class LyapunovSelection:
    """Result of :func:`select_sampled_loop_lyapunov` (also readable as a mapping: sel["P"])."""

    P: np.ndarray
    K: np.ndarray
    Q: np.ndarray
    R: float
    overshoot: float
    frac: float
    c_sampled: float
    history: list
    how: str
    certificate: CertificateResult | None = None

    @property
    def record(self) -> dict:
        """JSON-safe summary of how P was chosen."""
        return {"Q": [float(q) for q in self.Q], "R": float(self.R), "sampled_overshoot": float(self.overshoot),
                "sampled_frac": float(self.frac), "c_sampled": float(self.c_sampled),
                "n_evaluated": len(self.history), "how": self.how}

    def __getitem__(self, key):
        if key == "record":
            return self.history
        return getattr(self, key)


def select_sampled_loop_lyapunov(A=None, B=None, q0=None, r0=None, n_iter: int = 60, seed: int = 0,
                                 step_size: float = 0.3, forces=(-10.0, 10.0), params: CartPoleParams = NOMINAL,
                                 param_box=None, noise=None, n_samples: int = 10_000, grid_cells: int | None = None,
                                 transform=None, certify_kwargs=None, budget: int | None = None
                                 ) -> LyapunovSelection:
    """Outer (1+1) random search over LQR weights (log-space around q0, r0) for the sampled loop.

    Objective: minimize the sampled invariance overshoot (:func:`sampled_invariance_score`);
    among candidates with overshoot < 1 prefer the larger volume of V(c).  If
    ``grid_cells`` is given, the chosen P is then certified on a grid of that size
    (``certify_discrete``) and the result is returned under ``"certificate"``.
    Returns dict(P, K, Q, R, overshoot, frac, c_sampled, record).
    """
    from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
    from shieldkit.synthesis.plant import linearize_upright

    params = _params_of(params)
    if A is None or B is None:
        A, B = linearize_upright(params)
    if budget is not None:
        n_iter = int(budget)
    q0 = np.asarray(SAMPLED_LOOP_Q if q0 is None else q0, float)
    r0 = float(SAMPLED_LOOP_R if r0 is None else r0)
    rng = np.random.default_rng(seed)

    def key(P, sc):
        ov, _, c = sc
        vol = ellipsoid_volume(P, c)
        return (ov, 0.0) if ov >= 1.0 else (0.0, -vol)

    lq, lr = np.log(q0), np.log(r0)
    des = lqr_design(A, B, np.exp(lq), np.exp(lr))
    sc = sampled_invariance_score(des.P, forces, params, param_box, noise, n_samples, seed=seed)
    best = (key(des.P, sc), lq, lr, des, sc)
    record = [{"iter": 0, "q": np.exp(lq).tolist(), "r": float(np.exp(lr)), "overshoot": sc[0], "frac": sc[1]}]
    for it in range(1, n_iter + 1):
        cq = best[1] + rng.normal(0, step_size, lq.size)
        cr = best[2] + rng.normal(0, step_size)
        try:
            d = lqr_design(A, B, np.exp(cq), np.exp(cr))
        except Exception:  # noqa: BLE001 - an unstabilizable candidate is just skipped
            continue
        s = sampled_invariance_score(d.P, forces, params, param_box, noise, n_samples, seed=seed)
        record.append({"iter": it, "q": np.exp(cq).tolist(), "r": float(np.exp(cr)), "overshoot": s[0], "frac": s[1]})
        k = key(d.P, s)
        if k < best[0]:
            best = (k, cq, cr, d, s)
    _, lq, lr, des, sc = best
    cert = None
    if grid_cells is not None:
        grid = certification_grid(des.P, noise, cells=grid_cells, params=params, transform=transform)
        cert = certify_discrete(des.P, grid, forces=forces, plant=params, param_box=param_box,
                                noise=noise, transform=transform, **(certify_kwargs or {}))
    return LyapunovSelection(
        P=des.P, K=des.K, Q=np.exp(lq), R=float(np.exp(lr)), overshoot=float(sc[0]), frac=float(sc[1]),
        c_sampled=float(sc[2]) if sc[0] < 1 else 0.0, history=record,
        how=("seeded (1+1) random search over log LQR weights around SAMPLED_LOOP_Q/R; objective = sampled "
             "invariance overshoot of the greedy table under noise and parameter-box corners (necessary, not "
             "sufficient: the grid certificate decides)"),
        certificate=cert,
    )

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

**Model error** (``model_error``, issue 8 §3): the true step may be F(x, u; p) + g with
|g| ≤ w(box of x), or g_lo ≤ g ≤ g_hi over the box (the signed form: the centre trajectory
takes the midpoint, e_j the half width), e.g. the GP band μ ∓ βσ of a friction plant enclosed
over the box.  Then
the claim holds under w's own assumption (for the GP: with its confidence, under the GP
model); the parameter box, the noise, the float32 rounding and the float floor stay worst
case.  None: the parameter box is the whole model error (the robust certificate).

**Decrease** (issue 8 §4): for every true start measured in m with c_0 < V(x_0) ≤ c, the
plan's end satisfies V(x_k) ≤ (1 − ε) V(x_0); c_0 is the smallest level the chosen plans
allow (``c_0 = c``: no decrease is stated, invariance only).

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

    x_j = z_j + M_j [d; d_p] + ε_j,   |ε_j| ≤ e_j := |J_j| e_{j−1} + ρ_j + η_j + w_j,

where ρ_j is the Lagrange remainder (rows 1 and 3: ½ Δᵀ H̄ Δ with Δ = (|M_{j−1}[G,0]|1 +
e_{j−1} in θ, θ̇; r_p) and H̄ the interval enclosure of the Hessian in (θ, θ̇, p) over the
region |θ| ≤ θ_max + m, |θ̇| ≤ θ̇_max, p in the box (:mod:`shieldkit.safety.lipschitz`)) and
η_j the stated floating-point floor, w_j = model_error of the box z_{j−1} ± (|M_{j−1}|1 + e_{j−1})
(every generator column, parameter directions included; 0 without a model error; for a
signed (g_lo, g_hi) its half width plus the rounding of z_j += the midpoint).  The remainder needs the segment from (z_{j−1}, p_s) to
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
:mod:`shieldkit.safety.backends`.  A cell left without a plan is re-searched on a finer split
of its start set, trying first (along one path) the sequence whose bound came closest on the
coarser split: the same checks, so only the cost and which returning plan is found change.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np

from shieldkit.safety.backends import map_chunks
from shieldkit.safety.certify.geometry import (
    cartpole_state_bounds,
    certification_grid,
    constraint_level,
    resolve_transform,
)
from shieldkit.safety.grid import Grid
from shieldkit.safety.lipschitz import global_derivative_bound, hessian_enclosure

# the kernels and the search live in their own modules; their names stay importable from here
from shieldkit.safety.plan_bounds import (  # noqa: F401
    EPS_GRID,
    F32_REL,
    FP_FLOOR,
    SLACK,
    ModelError,
    _box_vmax,
    _node_checks,
    _param_subboxes,
    _PlanCtx,
    _quad,
    _start_generators,
    _step_node,
    step_rounding_bound,
)
from shieldkit.safety.plan_decrease import _decrease_phase
from shieldkit.safety.plan_search import (
    _cell_chunks,
    _needed_cells,
    _plan_chunk,
    _split_schedule,
    sequences,
)
from shieldkit.synthesis.errors import CertificationError, ConfigError
from shieldkit.synthesis.plan_lyapunov import PLAN_P  # noqa: F401  (re-exported: the plan certificate's default P)
from shieldkit.synthesis.plant import CartPoleParams
from shieldkit.synthesis.validate import check_noise as _noise
from shieldkit.synthesis.validate import check_P as _check_P
from shieldkit.synthesis.validate import params_of as _params_of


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
        c_0, decrease_epsilon: the k-step decrease: every cell's plan ends with
            V(x_k) ≤ (1 − ε) V(x_0) for every true start with c_0 < V(x_0) ≤ c (c_0 = c: none).
        c0_need: (cells,) the smallest c_0 each cell's plan allows at ε (inf: no plan).
        decrease_tradeoff: {ε: c_0} on the chosen plans, for every ε of ``EPS_GRID``.
        model_error: whether an additive model-error set (e.g. the GP band) entered e_j.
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
    c_0: float = 0.0
    decrease_epsilon: float = 0.0
    c0_need: np.ndarray | None = None
    decrease_tradeoff: dict = field(default_factory=dict)
    model_error: bool = False
    invariance_horizon: int = 0  # the invariance search's H (``horizon`` is the widest plan, ≥ it)
    x_shift_max: float = 0.0  # s_max: V(c) + s·e₁ is certified for |s| ≤ s_max (shield_shift)

    @property
    def decrease_certified(self) -> bool:
        """A decrease statement on top of invariance: c_0 < c (c_0 = c says nothing)."""
        return self.certified and self.c_0 < self.c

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
            # plan_ratio is inf where there is no plan: keep it out of the product (0·inf at c = 0)
            "cell_plan_margin": np.where(has, self.c * (1.0 - np.where(has, self.plan_ratio, 0.0)), -np.inf),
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
                "invariance_horizon": self.invariance_horizon,
                "reset_box": self.reset_box, "reset_covered": self.reset_covered,
                "c_0": self.c_0, "decrease_epsilon": self.decrease_epsilon,
                "decrease_certified": self.decrease_certified, "decrease_tradeoff": self.decrease_tradeoff,
                "model_error": self.model_error, "x_shift_max": self.x_shift_max}


def _shift_bound(x_shift_max, params) -> float:
    """The validated s_max: finite, ≥ 0 and below x_threshold (else no x room is left)."""
    try:
        xs = float(x_shift_max)
    except (TypeError, ValueError):
        raise ConfigError(f"x_shift_max: must be a number, got {x_shift_max!r}") from None
    if not (np.isfinite(xs) and 0.0 <= xs < params.x_threshold):
        raise ConfigError(f"x_shift_max: must be finite and in [0, x_threshold = {params.x_threshold:g}), got "
                          f"{x_shift_max!r}")
    return xs


def _obs_rounding(c_cap, Pinv, noise, xs: float, x_bound: float) -> np.ndarray:
    """(4,) bound of |x̂ − (x + n)| in the certificate's frame.

    float32 observations: |obs − (x + n)| ≤ 2⁻²³ (|x| + δ), |x| ≤ S's box at c_cap, the x entry
    at |x| ≤ s_max + S's x extent (the true x of V(c) + s·e₁).  With s_max > 0 the shield
    computes fl(x̂ − s), which errs by ≤ 2⁻⁵³|x̂ − s| (round to nearest); |x̂ − s| ≤ the reduced
    x bound + δ_x + the float32 term (the true x − s is in V(c), inside that bound), and
    2⁻⁵²(…) keeps a factor 2 of margin."""
    r = F32_REL * (np.sqrt(c_cap * np.diag(Pinv)) + noise)
    if xs > 0:
        r[0] = F32_REL * (xs + np.sqrt(c_cap * Pinv[0, 0]) + noise[0])
        r[0] += 2.0**-52 * (x_bound + noise[0] + r[0])
    return r


def _certify_level(ctx: _PlanCtx, needed, max_split, chunk_size, backend, n_workers, ray_address, progress):
    """Plans for every needed cell of one level: rounds of finer start-set splits for the cells
    without a plan (the decrease preference acts inside each round's search; re-splitting the
    cells that only miss the decrease target cost more than it gained, docs/soundness.md).
    Returns the arrays."""
    n, k, H = ctx.grid.n_cells, ctx.forces.size, ctx.horizon
    out = {"plan": np.full((n, H), -1, np.int8), "length": np.zeros(n, np.int8),
           "one": np.zeros((n, k), bool), "one_dec": np.zeros((n, k), bool), "upper": np.full((n, k), np.inf),
           "ratio": np.full(n, np.nan), "need": np.full(n, np.inf), "need_grid": np.full((n, len(EPS_GRID)), np.inf)}
    plan, length, ratio, need = out["plan"], out["length"], out["ratio"], out["need"]
    todo = np.flatnonzero(needed)
    # a cell left without a plan tries its best sequence of the coarser split first: one path
    # instead of the whole tree, and that sequence usually returns on the finer split
    hint = np.full((n, H), -1, np.int8)
    for split in _split_schedule(ctx.P, ctx.G, max_split):
        if todo.size == 0:
            break
        chunks = _cell_chunks(todo, chunk_size, split, n_workers)
        parts = map_chunks(_plan_chunk, ctx, [(ch, split, hint[ch]) for ch in chunks], backend, n_workers,
                           ray_address)
        for ch, r in zip(chunks, parts, strict=True):
            out["upper"][ch] = np.minimum(out["upper"][ch], r.upper_next_v)
            needed[ch[r.vacuous]] = False
            # a finer split is a tighter (still sound) bound: take its plan where there was none,
            # or where it allows a smaller c_0
            got = (r.length > 0) & ((length[ch] == 0) | (r.c0_need < need[ch]))
            g = ch[got]
            plan[g], length[g], ratio[g] = r.plan[got], r.length[got], r.ratio[got]
            need[g], out["need_grid"][g] = r.c0_need[got], r.c0_grid[got]
            out["one"][ch] |= r.one_step
            out["one_dec"][ch] |= r.one_step_decrease
            none = length[ch] == 0
            ratio[ch[none]] = r.ratio[none]
            hint[ch[none]] = r.best[none]
        todo = todo[needed[todo] & (length[todo] == 0)]
        if progress is not None:
            progress({"c": ctx.c, "split": [int(v) for v in split], "n_needed": int(needed.sum()),
                      "n_left": int(todo.size)})
    return out


def certify_backup_plans(
    P, c=None, cells=16, forces=(-10.0, 10.0), plant=CartPoleParams, param_box=None, noise=None,
    horizon: int = 6, level_fractions=(0.95, 0.9, 0.85, 0.8, 0.7, 0.6, 0.5), transform="cholesky",
    n_param: int = 1, backend: str = "local", n_workers: int = 2,
    ray_address: str | None = None, chunk_size: int = 4096, theta_dot_margin: float = 1.5,
    theta_margin: float = 0.03, float32_obs: bool = True, reset_box: float = 0.05,
    require_nonempty: bool = False, progress=None, n_fail_report: int = 10, max_split: int = 4,
    model_error: ModelError | None = None, decrease_epsilon: float = 0.05, decrease_c0: float | None = None,
    decrease_levels=(), decrease_split: int = 0, decrease_search_split: int = 0, decrease_horizon: int | None = None,
    x_shift_max: float = 0.0,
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
        model_error: the additive per-step model-error set ``w(lo (n, 4), hi (n, 4), force)``
            evaluated each step on the enclosure of x_{j−1}: an (n, 4) bound ≥ |x⁺ − F(x, u; p)|
            on the box, added to e_j (e.g. shieldkit.safety.gp_enclosure.band_upper), or a
            pair (g_lo, g_hi) enclosing x⁺ − F(x, u; p): the centre z_j moves by the midpoint
            and e_j takes the half width (gp_enclosure.band_interval; plan_bounds.ModelError).
            None: the parameter box is the whole model error (the robust certificate).
        decrease_epsilon: ε of the k-step decrease V(x_k) ≤ (1 − ε) V(x_0); the certificate
            reports the smallest c_0 the chosen plans allow (and the trade-off over EPS_GRID).
        decrease_c0: None: each cell takes its first returning plan (no preference).  A
            fraction f of c: the search looks deeper for cells whose plan needs c_0 > f·c,
            taking a returning plan that needs less.
        decrease_levels: after invariance, the descending targets t (fractions of c) of the
            decrease phase (:func:`_decrease_phase`); () skips it.  decrease_search_split: the
            finer start-set splits its plan search also tries; decrease_split: the finer splits
            on which a plan's decrease figures are recomputed; decrease_horizon: the depth of its
            plan search (≥ horizon, ≤ 10; None: horizon).
        x_shift_max: s_max ≥ 0 of the x-sliding certificate (:mod:`shieldkit.safety.shield_shift`):
            x enters no dynamics, so the plans certified here with |x| ≤ x_threshold − s_max also
            certify V(c) + s·e₁ for every |s| ≤ s_max, applied to x̂ − s·e₁.  The float32
            observation rounding then sees |x| ≤ s_max + S's x extent, and the shield's own
            fl(x̂ − s) adds ≤ 2⁻⁵³|x̂ − s| to the x noise.  ``model_error`` must not read x
            then (the GP band's features exclude it by default).  0: the unshifted certificate.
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
    eps = float(decrease_epsilon)
    if not 0.0 <= eps < 1.0:
        raise ConfigError(f"decrease_epsilon: must be in [0, 1), got {decrease_epsilon}")
    if decrease_c0 is not None and not 0.0 <= float(decrease_c0) <= 1.0:
        raise ConfigError(f"decrease_c0: a fraction of c in [0, 1], got {decrease_c0}")
    levels_d = tuple(float(f) for f in decrease_levels)
    if any(not 0.0 <= f <= 1.0 for f in levels_d) or list(levels_d) != sorted(levels_d, reverse=True):
        raise ConfigError(f"decrease_levels: descending fractions of c in [0, 1], got {list(decrease_levels)}")
    H_d = int(horizon) if decrease_horizon is None else int(decrease_horizon)
    if not int(horizon) <= H_d <= 10:
        raise ConfigError(f"decrease_horizon: must be in horizon..10 = {int(horizon)}..10, got {decrease_horizon}")
    for name, v in (("decrease_split", decrease_split), ("decrease_search_split", decrease_search_split)):
        if not 0 <= int(v) <= 6:
            raise ConfigError(f"{name}: splitting rounds must be in 0..6, got {v}")
    if model_error is not None and not callable(model_error):
        raise ConfigError(f"model_error: must be a callable (lo, hi, force) -> (n, 4) or (lo, hi), or None, "
                          f"got {model_error!r}")
    xs = _shift_bound(x_shift_max, params)
    T = resolve_transform(transform, P)
    Tm = np.eye(4) if T is None else T
    Tinv = np.linalg.inv(Tm)
    Pinv = np.linalg.inv(P)
    sbounds = cartpole_state_bounds(params)
    sbounds[0] = params.x_threshold - xs  # the sliding frame: |x − s| ≤ x_threshold − s_max keeps |x| ≤ 2.4
    c_cap = constraint_level(P, sbounds)
    levels = [float(c)] if c is not None else [f * c_cap for f in level_fractions]
    if levels[0] > c_cap * (1 + 1e-12):
        raise ConfigError(f"c: {levels[0]:.4g} exceeds the constraint level {c_cap:.4g} (V(c) must fit X)")
    # float32 observation rounding: |obs − (x + n)| ≤ 2⁻²³ (|x| + δ), |x| ≤ S's box at c_cap
    rounding = _obs_rounding(c_cap, Pinv, noise, xs, sbounds[0]) if float32_obs else np.zeros(4)
    # region of the derivative bounds: |θ| ≤ θ_max + margin, a θ̇ band around V(c_cap), the box
    th_max = params.theta_threshold
    th_valid = th_max + float(theta_margin)
    thd_max = theta_dot_margin * float(np.sqrt(c_cap * Pinv[3, 3])) + noise[3] + rounding[3]
    S, pidx, rp = _param_subboxes(params, param_box, n_param)
    deriv = global_derivative_bound((-th_valid, th_valid), (-thd_max, thd_max), forces, params, param_box)
    H1, H3 = hessian_enclosure(deriv.dE, pidx)
    # the float floor must cover the two step roundings (center and env), bounded rigorously
    step_round = step_rounding_bound(th_valid, thd_max, forces, params, param_box)
    # with s_max > 0 the env's own x⁺ = x + τẋ runs at |x| ≤ 2.4 while z lives in the shifted
    # frame (|z_x| ≤ x_threshold − s_max): its rounding ≤ 2u(|x| + τ|ẋ|) ≤ 2⁻⁵²·2.5 ≈ 6e-16 at
    # |ẋ| ≤ 5, far inside FP_FLOOR's absolute part 1e-12 (x enters no other row)
    if not 2 * step_round <= FP_FLOOR:
        raise CertificationError(f"float floor: the step's rounding {step_round:.3g} over the region exceeds half of "
                                 f"FP_FLOOR = {FP_FLOOR:g}; the per-step floor would not cover it")
    bound = np.full(4, np.inf)
    for i, b in sbounds.items():
        bound[i] = b
    bound[2] = min(bound[2], th_max)
    bound[3] = thd_max
    valid = np.array([np.inf, np.inf, th_valid, thd_max])
    timing = {"bounds_s": time.perf_counter() - t0}
    # numbers only (stored as floats); the Hessian is an interval enclosure, no safety factor
    region = {"theta_max": th_max, "theta_valid": th_valid, "theta_dot_max": thd_max,
              "param_subboxes": int(n_param), "obs_rounding_max": float(rounding.max()), "slack": SLACK,
              "step_rounding": step_round, "x_bound": float(sbounds[0])}
    tried = []
    result = None
    for lev in levels:
        t1 = time.perf_counter()
        grid = certification_grid(P, noise + rounding, cells=cells, c_max=lev, params=params, transform=T)
        G = _start_generators(Tinv, Tm, grid.half_widths, noise, rounding)  # measured cell ⊕ noise box
        sb = np.maximum(np.sqrt(lev * np.diag(Pinv)), reset) * (1 + SLACK)
        ctx = _PlanCtx(P=P, absP=np.abs(P), c=float(lev), grid=grid, Tinv=Tinv, G=G, forces=forces, params=params,
                       S=S, pidx=pidx, rp=rp, H1=H1, H3=H3, bound=bound, valid=valid, sb=sb, horizon=int(horizon),
                       reset=reset, reset_vmax=max(float(lev), _box_vmax(P, reset)), model_error=model_error,
                       decrease_eps=eps, decrease_target=np.inf if decrease_c0 is None else float(decrease_c0) * lev)
        # every measurement of a reset state must fall in the grid
        corners = np.array(list(itertools.product((-1.0, 1.0), repeat=4)))
        reset_meas = (corners * reset)[:, None, :] + (corners * (noise + rounding))[None]
        reset_in_grid = bool(np.all(grid.cell_index(reset_meas.reshape(-1, 4) @ Tm.T) >= 0)) if reset > 0 else True
        needed = _needed_cells(P, grid, Tinv, G, lev, reset)
        r = _certify_level(ctx, needed, max_split, chunk_size, backend, n_workers, ray_address, progress)
        failed = needed & (r["length"] == 0)
        ok = not failed.any()
        dec_log = []
        if ok and levels_d and eps > 0:
            if H_d > r["plan"].shape[1]:
                r["plan"] = np.concatenate([r["plan"], np.full((r["plan"].shape[0], H_d - r["plan"].shape[1]), -1,
                                                               np.int8)], axis=1)
            opts = {"levels": levels_d, "split": decrease_split, "search_split": decrease_search_split, "horizon": H_d}
            dec_log = _decrease_phase(ctx, needed, r, opts, chunk_size, backend, n_workers, ray_address, progress)
        plan, length, ratio = r["plan"], r["length"], r["ratio"]
        fi = np.flatnonzero(failed)
        order = fi[np.argsort(-np.nan_to_num(ratio[fi], posinf=1e9))[:n_fail_report]]
        failures = [((grid.centers(np.array([i]))[0] @ Tinv.T).tolist(), float(ratio[i])) for i in order]
        worst = float(np.nanmax(np.where(length > 0, ratio, np.nan))) if (length > 0).any() else float("nan")
        # the decrease claim covers the starts in S measured in needed cells: c_0 is the largest
        # need over those cells' plans (cells needed for R alone have need 0 for R \ S starts)
        has = needed & (length > 0)
        c_0 = float(min(lev, r["need"][has].max())) if ok and has.any() else float(lev)
        # the trade-off grid uses the tests (a), (b), (c); at ε' ≤ ε the need at ε holds too
        grid_need = np.where(np.asarray(EPS_GRID)[None, :] <= eps, np.minimum(r["need_grid"], r["need"][:, None]),
                             r["need_grid"])
        trade = {str(e): float(min(lev, grid_need[has, i].max())) if ok and has.any() else float(lev)
                 for i, e in enumerate(EPS_GRID)}
        entry = {"c": float(lev), "n_needed": int(needed.sum()), "n_failed": int(failed.sum()), "c_0": c_0,
                 "seconds": time.perf_counter() - t1, "decrease_phase": dec_log}
        tried.append(entry)
        if progress is not None:
            progress(entry)
        result = dict(c=float(lev) if ok else 0.0, c_tried=float(lev), grid=grid, plan=plan, plan_length=length,
                      one_step=r["one"] & needed[:, None], one_step_decrease=r["one_dec"] & needed[:, None],
                      needed=needed, upper_next_v=r["upper"], plan_ratio=np.where(length > 0, ratio, np.inf),
                      certified=ok, worst_return_ratio=worst, n_needed=int(needed.sum()), n_failed=int(failed.sum()),
                      failures=failures, reset_box=reset, reset_covered=bool(ok and reset > 0 and reset_in_grid),
                      c_0=c_0 if ok else 0.0, c0_need=np.where(has, r["need"], np.inf), decrease_tradeoff=trade)
        if ok:
            break
    timing["total_s"] = time.perf_counter() - t0
    if require_nonempty and not result["certified"]:
        raise CertificationError(
            f"no backup-plan certificate: at every level tried some measured cells have no plan of length "
            f"<= {horizon} (last: {result['n_failed']} of {result['n_needed']} at c = {result['c_tried']:.4g}); "
            "increase the horizon or the grid, or reduce the noise/uncertainty")
    return PlanCertificate(P=P, transform=T, noise=noise, forces=forces, horizon=int(result["plan"].shape[1]), region=region,
                           levels_tried=tried, timing=timing, param_box={k: list(v) for k, v in (param_box or {}).items()},
                           decrease_epsilon=eps, model_error=model_error is not None, invariance_horizon=int(horizon),
                           x_shift_max=xs, **result)


__all__ = ["PLAN_P", "PlanCertificate", "certify_backup_plans", "sequences"]

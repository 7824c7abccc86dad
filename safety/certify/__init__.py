r"""Grid certification of a quadratic Lyapunov level set under a sampled backup.

Certificate (discrete actions, e.g. CartPole-v1 with forces ±10 N · gain, Euler
dt = 0.02): V(x) = xᵀPx.  The **safety statement is invariance** of the level set
V(c_n) = {x : V(x) ≤ c_n} under a per-cell constant-action backup table that is
looked up at the *measured* state m = x + n, |n| ≤ δ componentwise, for every
true parameter vector in the uncertainty box (and, with an additive model-error bound such
as the GP band, every model error |g| ≤ |μ| + βσ).  Decrease of V outside an inner level V(c_0) is the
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

1. Center prediction: f(z, a; p) + g ∈ [ŷ − ε, ŷ + ε] for every admissible truth.
   * the parameter box: the parameters are interval variables.  The box is covered by
     ``n_param`` sub-boxes per uncertain axis (union = the box exactly); on each, the
     accelerations at the centre are enclosed by interval forward-mode AD with outward
     rounding (:mod:`shieldkit.safety.intervals`); ŷ ± ε is the hull over the sub-boxes.  No
     parameter sample and no margin;
   * ⊕ the additive model error g (``model_error=None``: none, the robust certificate): a
     callable ``model_error(lo, hi, force) -> (n, 4)`` bounding |g| over the cell's state box
     (CONTRACTS I1: the GP band's |μ| + βσ, enclosed rigorously by G1's ``band_upper``);
   * ⊕ the float terms of :mod:`.fp`: the env's float64 rounding (enclosed over the region by
     running error analysis) and the floor of our own centre arithmetic.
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
   that item 4 loses term by term.  G's entries are the interval enclosures of each parameter
   sub-box; w is linear in them, so its sup is |w(mid)| + 2·rad·|P f(z)|, with
   f(z) ∈ ŷ ± ε; |ρ_i| ≤ ½ hᵀH̄_i h with H̄ the interval-enclosed Hessian bound of
   :mod:`shieldkit.safety.lipschitz` over the region and the parameter box (no safety factor).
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
4''. Exact closed-loop increment bound (:func:`.bounds.increment_saturated`, used as min(D, D'')).
   f is affine in u and u − u_c = θ(K d + K n) with θ ∈ [0, 1] (θ = 1 on cells that
   cannot saturate, 0 on cells saturated on one side throughout).  For fixed remainder,
   V(f) is convex in θ, so the sup is over the two branches J_0 = I + G (saturated)
   and J_1 = I + G + bK (the closed-loop Jacobian) with the noise input bKn.  Per
   branch, exactly in d: ΔV(z) + 2(JᵀPF0 − Pz)·d + dᵀ(JᵀPJ − P)d + noise and remainder
   terms; the quadratic part is bounded by :func:`.bounds.box_quad_sup` (≤ 0 when the stable
   closed loop makes JᵀPJ − P ⪯ 0), which the term-by-term bound of item 4 cannot see.  G and
   b are interval enclosures per parameter sub-box (their radii enter as |ΔJ|).  The additive
   model error is called with the pair (u_lo, u_hi) of every input the law applies on the cell.
   Transform T ("cholesky") is supported (Jacobians mapped to y = T x).
   Refinement of this law first targets the cap level, then descending targets ct,
   dropping sub-cells outside V(ct) (no state of V(ct) lies there) and capping the
   level search at ct.
   ``cell_radius`` (continuous shield, docs/artifact.md) is :func:`.radius.continuous_radius`;
   it is finite only where the backup clip(K x̂) is provably admissible under it.
   The quadratic V of the continuous-time IT2 LMI is not one-step invariant under the
   measurement noise (the noise enters as the input disturbance K n: an O(√c) term per
   step against an O(dt·decay·c) decrease); :func:`shieldkit.synthesis.sampled_lyapunov.noise_invariant_lyapunov` designs P
   for the fixed gain K with the noise as a bounded input disturbance.

**Modules** (one concept each): :mod:`.result` (the result and its arrays), :mod:`.bounds`
(the bound kernels, items 3–5, 4', 4''), :mod:`.models` (the plant error models behind the
``ErrorModel`` Protocol: generic step, cart-pole box ⊕ model error, saturated law),
:mod:`.tables` (parameter sub-boxes, interval enclosures, building the cart-pole models),
:mod:`.fp` (slack, float floor, float32 observations), :mod:`.geometry` (grid box, coordinates,
conditions ii/iii), :mod:`.levels` (the level search), :mod:`.driver` (evaluate, refine,
search, finish), :mod:`.radius` (the continuous shield's radius), :mod:`.api` (entry points).
P design lives in :mod:`shieldkit.synthesis.sampled_lyapunov` and
:mod:`shieldkit.synthesis.plan_lyapunov`.

**Floating point** (:mod:`.fp`).  Observations are float32: their rounding joins δ (in the
neighbour search for a noisy component, as a widening of every true cell for a noise-free one,
so it adds no neighbours).  Every final comparison keeps the relative slack ``SLACK``: U_abs
and V_max are raised, V_min lowered, D raised by SLACK·V_max, the level cap lowered.  The env's
float64 step error is in ε.

**Computation.**  Per-cell work is chunked (``chunk_size`` cells × actions at a
time; the parameter sub-box axis multiplies the size of the (n, ns) temporaries) and mapped
over :mod:`shieldkit.safety.backends`.  Outputs are per-cell arrays (a few float64 per
cell and action); for very large grids they dominate memory — that is the
output, not a temporary.  For the discrete table the interval enclosures of the accelerations
and the Jacobian entries (they depend on (θ, θ̇, u, p) only) are computed once per (θ, θ̇) axis
centre × action × sub-box at every refinement resolution and looked up; the additive model
error is called once per chunk and action on the cells' state boxes.
"""


from shieldkit.safety.certify.api import (
    certify_discrete,
    certify_generic,
    certify_policy,
    certify_saturated_linear,
)
from shieldkit.safety.certify.bounds import cell_bounds, requirement
from shieldkit.safety.certify.geometry import (
    cartpole_state_bounds,
    certification_grid,
    constraint_level,
    ellipsoid_volume,
    grid_level,
    linear_policy_action_sets,
    resolve_transform,
)
from shieldkit.safety.certify.models import ErrorModel
from shieldkit.safety.certify.result import CertificateResult

__all__ = [
    "CertificateResult", "ErrorModel", "cartpole_state_bounds", "cell_bounds", "certification_grid",
    "certify_discrete", "certify_generic", "certify_policy", "certify_saturated_linear", "constraint_level",
    "ellipsoid_volume", "grid_level", "linear_policy_action_sets", "requirement", "resolve_transform",
]

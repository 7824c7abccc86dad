r"""Rigorous enclosure of the GP band ``|μ| + β σ`` over state boxes (interface I1, issue 8 §2–3).

For a box ``[lo, hi]`` of states (x, ẋ, θ, θ̇) and a force ``u`` (a point, or an interval with
``force_hi``), :func:`band_upper` returns per output ``j`` a number ``U_j`` with
``|μ_j(z)| + β σ_j(z) ≤ U_j`` for **every** z in the box — no sampling.  What is enclosed:

* the *exact* GP posterior (real arithmetic) of the stored model: kernel ``c exp(−½ |q − q'|²)
  + ν [q = q']`` on the scaled features ``q = ((z_F − x_mean) / x_scale) / ℓ``, training inputs
  ``xs = fl(x_train / ℓ)`` and normalized targets ``y_n = fl((y − y_mean) / y_std)`` (these two
  float arrays, which every consumer computes the same way, *define* the stored model), jitter
  included in the noise of ``K = c R + (ν + jitter) I``.  σ is the band's predictive std
  (scikit-learn's ``return_std``: it includes the white noise ν).

**Feature box.**  ``q`` over the box is enclosed with the project's outward-rounded
:class:`~shieldkit.safety.interval_core.Interval`; ``a`` is its float midpoint, ``h`` the
half-widths (rounded up), ``r = |h|``.  With the derived feature ``s = sgn(ẋ)`` (index 5) a box
becomes one feature box per sign value its ẋ range attains (``{−1}``, ``{+1}``, or up to
``{−1, 0, +1}`` when it straddles 0), ``s`` a point in each, and the box's bound is the maximum
over them (:mod:`~shieldkit.safety.gp_features`: sound for every true state of the box).  Boxes
with the same feature box (e.g. cells that differ only in x, which the features do not see) are
evaluated once.  A box wider
than ``2 max_halfwidth`` length scales (default 0.25) in some feature is evaluated as up to
``max_parts`` (32) equal parts: σ's Lipschitz step and the Taylor remainders shrink with the part
(measured on certificate-size cells: bound / sampled max 1.21 unsplit → 1.07 at 0.25, 1.9× the cost).

**Mean** ``μ_n(q) = Σ_i β_i e_i(q)``, ``β_i = c α_i``, ``e_i = exp(−½ |q − xs_i|²)`` (normalized
units); the intersection of sound enclosures, with ``v = q − a``, ``|v| ≤ r``:

1. *Taylor, 3rd order* at ``a``: ``μ_n(a) ± (Σ_d |∂_d μ_n(a)| h_d + ½ Σ_dd' |H_dd'(a)| h_d h_d'
   + r³/6 · ‖μ_n‖_H √(15 c))``.  The value, gradient and Hessian at ``a`` come from one GEMM
   of ``e(a)`` with the moments ``[β, β x_d, β x_d x_d']``.  The remainder uses the reproducing
   property of derivatives: ``|D³μ_n(ξ)[v]³| ≤ ‖μ_n‖_H ‖D³_v k_ξ‖_H = ‖μ_n‖_H √(15 c) |v|³``
   (15 = |φ⁽⁶⁾(0)| of φ = e^{−s²/2}), with ``‖μ_n‖_H² = αᵀ(cR)α`` enclosed once per band;
2. *Taylor, 2nd order*: ``μ_n(a) ± (Σ_d |∂_d μ_n(a)| h_d + ½ r² min(‖μ_n‖_H √(3c), Σ_i |β_i| G_i))``,
   where ``vᵀ∇²e_i v = ((s·v)² − |v|²) e_i`` gives ``|vᵀ∇²e_i(ξ) v| ≤ |v|² g(|s|²)``,
   ``g(u) = max(1, u − 1) e^{−u/2}`` (≤ 2 e^{−3/2}, decreasing for u ≥ 3), ``G_i`` = g's
   maximum over ``u ≥ u_lo,i`` = the box's minimum of |ξ − xs_i|²;
3. *global*: ``|μ_n(q)| ≤ ‖μ_n‖_H √k(q, q) = ‖μ_n‖_H √c`` everywhere;
4. *natural* (boxes with r² > 0.25 only, where it can win): each term's range over the box,
   ``e_i ∈ [e^{−dmax²/2}, e^{−dmin²/2}]`` with the exact per-dimension distance range, summed
   with the signs of β_i.

``α`` is the float solve; the exact ``α* = K⁻¹ y_n`` differs by ``K⁻¹ ρ`` with the residual
``ρ = y_n − K α`` (enclosed once per band), and ``|k(q)ᵀ K⁻¹ ρ| ≤ √(kᵀK⁻¹k) √(ρᵀK⁻¹ρ)
≤ √c |ρ| / √(ν + jitter)`` is added (λ_min(K) ≥ ν + jitter, kᵀK⁻¹k ≤ c).

**Std.**  The latent posterior std ``s(q) = √(c − kᵀK⁻¹k)`` is 1-Lipschitz in the kernel
metric: ``|s(q) − s(a)| ≤ sd(f(q) − f(a) | data) ≤ d_k(q, a) = √(2c (1 − e^{−|q−a|²/2}))
≤ √c |q − a| ≤ √c r`` (conditioning only lowers variance); the band's ``σ = y_std √(ν + s²)``
and ``t ↦ √(ν + t²)`` is increasing, so ``σ(q) ≤ y_std √(ν + min(s̄(a) + √c r, √c)²)``.
``s̄(a)²`` is a rigorous upper bound of ``s(a)²`` whatever the float error of the factorization:
for *any* vector ``v``, ``kᵀK⁻¹k ≥ 2 vᵀk − vᵀKv``.  With ``v = W p̃``, ``p̃ = fl(Wᵀ k(a))`` and a
fixed ``W`` (``rank=None``: ``W = L⁻ᵀ``, then v ≈ K⁻¹k and the bound is tight; ``rank=r``:
``W = U_r / √λ_r``, the top-r eigenpairs, O(n r) per box, slightly looser), it is
``2 p̃ᵀ(Wᵀk) − p̃ᵀ M p̃``, ``M = WᵀKW`` enclosed once per band.

**Rounding.**  Quantities computed once per band (M, ρ, ‖μ_n‖_H) are bounded with Higham's
``γ_m = m u / (1 − m u)`` (u = 2⁻⁵³; BLAS sums of m terms, any order) and libm's exp taken as
≤ 4 ulps, the same assumption as :mod:`~shieldkit.safety.interval_core`.  Per box, each float
``e_i(a)`` has relative error ``ε_e ≤ ((2k + 6) D̄² / 2 + 10) u`` (the GEMM distance, D̄ =
|a| + max_i |xs_i|); the mean bounds get ``E = 1.01 Σ|β_i| (ε_e + (n + 12) u) (1 + 2 D̄ Σh +
2 (1 + D̄²)(Σh)² + r²)`` (value, gradient and Hessian sums), the std's ``p̃`` and quadratic forms
the analogous terms; exponents are clamped at −600 (no subnormals; a clamped value only errs
up, by < e⁻⁶⁰⁰ Σ|β|, also added).  Final combinations are rounded up with ``np.nextafter``.
``exact_zero`` outputs (μ = σ = 0 by the model's definition) give exactly 0.

:func:`shieldkit.safety.gp_band.band_violations` is the pointwise check of observed transitions against the band.
"""

from __future__ import annotations

import numpy as np
from threadpoolctl import ThreadpoolController

from shieldkit.safety.gp_band import GPBand
from shieldkit.safety.gp_features import feature_boxes
from shieldkit.safety.gp_posterior import OutputModel, eigen_weights
from shieldkit.safety.interval_core import Interval, _dn, _up
from shieldkit.synthesis.errors import ConfigError

__all__ = ["band_interval", "band_upper", "band_upper_global", "mean_enclosure", "std_upper"]

_U = 2.0**-53
_G_PEAK = 2.0 * np.exp(-1.5) * (1 + 1e-15)  # max_u g(u), at u = 3
_EXP_REL = 8 * _U  # 4 ulps of libm exp, as a relative bound
_POOLS: ThreadpoolController | None = None


def one_thread():
    """A context that runs BLAS on one thread (many small GEMMs: no spinning on a shared machine).

    The controller that finds the loaded BLAS libraries is built once per process (a fresh
    ``threadpool_limits(1)`` re-scans them: 3.9 ms a call measured, vs 0.02 ms for ``limit``); a
    forked worker inherits it."""
    global _POOLS
    if _POOLS is None:
        _POOLS = ThreadpoolController()
    return _POOLS.limit(limits=1)


# --------------------------------------------------------------------------- inputs


def _state_boxes(lo, hi, force, force_hi):
    lo = np.atleast_2d(np.asarray(lo, dtype=float))
    hi = np.atleast_2d(np.asarray(hi, dtype=float))
    if lo.ndim != 2 or lo.shape[1] != 4 or hi.shape != lo.shape:
        raise ConfigError(f"band_upper: lo, hi must be (n, 4) boxes, got {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
        raise ConfigError("band_upper: boxes need finite lo <= hi")
    n = lo.shape[0]
    f_lo = np.broadcast_to(np.asarray(force, dtype=float), (n,)).astype(float)
    f_hi = f_lo if force_hi is None else np.broadcast_to(np.asarray(force_hi, float), (n,)).astype(float)
    if not (np.all(np.isfinite(f_lo)) and np.all(np.isfinite(f_hi))) or np.any(f_lo > f_hi):
        raise ConfigError("band_upper: force must be finite (and force <= force_hi)")
    return lo, hi, f_lo, f_hi


def _feature_box(band: GPBand, lo, hi, f_lo, f_hi) -> tuple[Interval, np.ndarray]:
    """Standardized features (m, k) as outward-rounded intervals, and the state box of each row
    (m = n without ``sgn(ẋ)``; with it one row per attained sign, :func:`gp_features.feature_boxes`)."""
    if band.input_dim != 5:
        raise ConfigError(f"band_upper: the band's inputs must be [x, u] (5 columns), not {band.input_dim}")
    raw, owner = feature_boxes(band.feature_index, lo, hi, f_lo, f_hi)
    return (raw - band.x_mean) / band.x_scale, owner


# --------------------------------------------------------------------------- per-band constants


def _band_consts(band: GPBand, mod: OutputModel, rank: int | None) -> dict:
    """Once per output: |β|, the exact-α correction, W and the enclosure of M = WᵀKW."""
    key = ("enclosure", rank)
    cache = mod.__dict__.setdefault("_enc_cache", {})
    if key in cache:
        return cache[key]
    n, k = mod.xs.shape
    c, nu = mod.constant, mod.noise + mod.jitter
    beta = c * mod.alpha
    from scipy.spatial.distance import cdist

    kf = c * np.exp(-0.5 * cdist(mod.xs, mod.xs, "sqeuclidean"))
    np.fill_diagonal(kf, c)
    kf[np.diag_indices(n)] += nu
    # |K_float − K| entrywise: exp (4 ulps) relative, the distance's rounding at most e⁻¹ (k + 3) u c
    dk = 12 * _U * np.abs(kf) + (k + 4) * _U * c
    y = (band.y_train[:, _index_of(band, mod)] - mod.y_mean) / mod.y_std  # as gp_posterior
    res = y - kf @ mod.alpha
    gam = (n + 4) * _U / (1 - (n + 4) * _U)
    res_bound = np.abs(res) * (1 + 2 * _U) + gam * (np.abs(kf) @ np.abs(mod.alpha) + np.abs(y)) \
        + dk @ np.abs(mod.alpha)
    ss = float(np.sum(res_bound**2)) * (1 + (n + 2) * _U)
    dalpha = float(_up(np.sqrt(_up(c * ss / nu * (1 + 4 * _U)))))
    if rank is None:
        W = np.ascontiguousarray(mod.low_inv.T)
    else:
        W = eigen_weights(mod, int(rank))
    M = W.T @ kf @ W
    aW = np.abs(W)
    gam2 = (2 * n + 4) * _U / (1 - (2 * n + 4) * _U)
    EM = gam2 * (aW.T @ np.abs(kf) @ aW) + aW.T @ dk @ aW
    EM = EM * (1 + 4 * n * _U) + 1e-300
    colsum = aW.sum(axis=0) * (1 + (n + 2) * _U)
    # ‖μ̃‖_H² = α̃ᵀ (c R) α̃ (the model mean's RKHS norm), rounded up
    cr = kf.copy()
    np.fill_diagonal(cr, c)
    aa = np.abs(mod.alpha)
    q2 = float(mod.alpha @ cr @ mod.alpha) + float(aa @ dk @ aa) + gam2 * float(aa @ np.abs(cr) @ aa)
    hnorm = float(_up(np.sqrt(max(q2, 0.0) * (1 + 4 * _U))))
    out = {"beta": beta, "abs_beta": np.abs(beta), "S1": float(np.abs(beta).sum() * (1 + (n + 2) * _U)),
           "dalpha": dalpha, "cap": float(_up(hnorm * np.sqrt(c) * (1 + 4 * _U) + dalpha)), "rk2": float(_up(hnorm * np.sqrt(3 * c) * (1 + 4 * _U))),
           "rk3": float(_up(hnorm * np.sqrt(15 * c) * (1 + 4 * _U))), "W": W, "M": M, "EM": EM, "absM": np.abs(M), "colsum": colsum,
           "xs_norm": float(np.sqrt(mod.xs_sq.max()) * (1 + 4 * _U)),
           "xs_aug": np.ascontiguousarray(np.column_stack([mod.xs, -0.5 * mod.xs_sq, np.full(n, -0.5)]).T),
           "moments": np.ascontiguousarray(np.column_stack(
               [beta] + [beta * mod.xs[:, d] for d in range(k)]
               + [beta * mod.xs[:, d] * mod.xs[:, d2] for d in range(k) for d2 in range(d, k)] + [c * W]))}
    cache[key] = out
    return out


def _index_of(band: GPBand, mod: OutputModel) -> int:
    for j, m in enumerate(band._models):
        if m is mod:
            return j
    raise ConfigError("band_upper: output model not in band")


# --------------------------------------------------------------------------- the core


def _output_bounds(band: GPBand, mod: OutputModel, q: Interval, rank: int | None, chunk: int,
                   natural_above: float = 0.25):
    """Per feature box: (mean lo, mean hi) in normalized units and the std upper bound (raw)."""
    k = q.shape[1]
    cst = _band_consts(band, mod, rank)
    qd = Interval(q.lo, q.hi) / mod.length_scale  # outward: contains the exact scaled box
    a = qd.mid()
    h = _up(np.maximum(a - qd.lo, qd.hi - a))
    r2 = _up(np.einsum("ij,ij->i", h, h) * (1 + (k + 2) * _U))
    m = a.shape[0]
    n = mod.xs.shape[0]
    c, nu = mod.constant, mod.noise
    mu_lo = np.empty(m)
    mu_hi = np.empty(m)
    s_up = np.empty(m)
    W = cst["W"]
    mom, n_mom = cst["moments"], 1 + k + k * (k + 1) // 2
    pairs = [(d, d2) for d in range(k) for d2 in range(d, k)]
    for s in range(0, m, chunk):
        sl = slice(s, s + chunk)
        aa, hh, rr2 = a[sl], h[sl], r2[sl]
        # −½ |a − xs_i|² by one GEMM [a, 1, |a|²] [xs, −½|xs|², −½]ᵀ; absolute error
        # <= (2k + 6) u D̄² / 2 with D̄ = |a| + max_i |xs_i| (the xs_sq rounding included)
        aug = np.column_stack([aa, np.ones(aa.shape[0]), np.einsum("ij,ij->i", aa, aa)])
        t = aug @ cst["xs_aug"]
        np.clip(t, -600.0, 0.0, out=t)  # −600: no subnormals (100x slower); ea then errs up by < e⁻⁶⁰⁰
        ea = np.exp(t, out=t)
        # every point quantity at a from one GEMM: Σβe, Σβ x_d e, Σβ x_d x_d' e and p = Wᵀ k(a)
        S = ea @ mom
        mu_a = S[:, 0]
        lin = np.zeros(aa.shape[0])
        quad = np.zeros(aa.shape[0])  # ½ Σ_dd' |H_dd'(a)| h_d h_d', H = Σ β_i (D Dᵀ − I) e_i
        for d in range(k):
            lin += np.abs(aa[:, d] * mu_a - S[:, 1 + d]) * hh[:, d]
        for col, (d, d2) in enumerate(pairs):
            hdd = aa[:, d] * aa[:, d2] * mu_a - aa[:, d] * S[:, 1 + d2] - aa[:, d2] * S[:, 1 + d] \
                + S[:, 1 + k + col] - (mu_a if d2 == d else 0.0)
            quad += (0.5 if d2 == d else 1.0) * np.abs(hdd) * hh[:, d] * hh[:, d2]
        if rr2.max() > natural_above:
            nat_lo, nat_hi, g_sum = _natural(mod, cst, aa, hh, rr2)
        else:  # small boxes: the Taylor forms alone (the natural form only wins on large boxes)
            nat_lo, nat_hi = np.full(aa.shape[0], -np.inf), np.full(aa.shape[0], np.inf)
            g_sum = np.full(aa.shape[0], np.inf)
        rem2 = 0.5 * rr2 * np.minimum(g_sum, cst["rk2"])  # second-order remainder
        rem3 = rr2 * np.sqrt(rr2) * (1 + 4 * _U) / 6.0 * cst["rk3"]  # third-order (RKHS) remainder
        d1 = np.sqrt(np.einsum("ij,ij->i", aa, aa)) + cst["xs_norm"]
        eps_e = ((2 * k + 6) * 0.5 * d1**2 + 10) * _U  # relative error of each float e_i(a)
        hs = hh.sum(axis=1)
        E = cst["S1"] * (eps_e + (n + 12) * _U) * 1.01 * (1 + 2 * d1 * hs + 2 * (1 + d1**2) * hs**2 + rr2) \
            + cst["dalpha"] + 1e-250 * cst["S1"] * (1 + d1 * hs + (1 + d1**2) * hs**2)
        tay = np.minimum(lin + rem2, lin + quad + rem3)
        tay = _up(_up(tay * (1 + 8 * _U)) + E)
        mu_lo[sl] = np.maximum(np.maximum(_dn(mu_a - tay), _dn(nat_lo - E)), -cst["cap"])
        mu_hi[sl] = np.minimum(np.minimum(_up(mu_a + tay), _up(nat_hi + E)), cst["cap"])
        # std: s(a)² <= c − (2 p̃ᵀp − p̃ᵀ M p̃), p = Wᵀ k(a)
        p = S[:, n_mom:]
        ap = np.abs(p)
        # |Wᵀk − p̃| <= (eps_e + γ_n) c |W|ᵀ1 (k's float error + GEMM rounding)
        ep_dot = (ap @ cst["colsum"]) * c * (eps_e + (n + 4) * _U) * 1.01
        pp = np.einsum("ij,ij->i", p, p)
        pMp = np.einsum("ij,ij->i", p @ cst["M"], p)
        slack = 2 * ep_dot + np.einsum("ij,ij->i", ap @ cst["EM"], ap) \
            + (2 * W.shape[1] + 4) * _U * (2 * pp + np.einsum("ij,ij->i", ap @ cst["absM"], ap))
        quad_lo = 2 * pp - pMp - _up(slack * (1 + 8 * _U))
        var_lat = np.maximum(_up(_up(c - quad_lo) * (1 + 4 * _U)), 0.0)
        s_lat = np.minimum(_up(_up(np.sqrt(var_lat)) + _up(np.sqrt(c) * _up(np.sqrt(rr2)) * (1 + 2 * _U))),
                           _up(np.sqrt(c)))
        s_up[sl] = _up(_up(np.sqrt(_up(_up(nu + _up(s_lat * s_lat)) * (1 + 2 * _U)))) * mod.y_std * (1 + 2 * _U))
    return mu_lo, mu_hi, s_up


def _natural(mod: OutputModel, cst: dict, aa, hh, rr2):
    """Natural enclosure of μ_n over the boxes and the Σ|β_i| G_i of the second-order remainder.

    Per term the exact distance range over the box: ``dmin² = Σ_d (|D_d| − h_d)_+²`` and
    ``dmax² = Σ_d (|D_d| + h_d)²``; each exponent's absolute float error is at most
    ``2 u Σ_d (|D_d| + h_d)² (k + 4)``, so every e is widened by its own relative bound.
    """
    k, n = aa.shape[1], mod.xs.shape[0]
    beta, abs_beta = cst["beta"], cst["abs_beta"]
    dmin2 = np.zeros((aa.shape[0], n))
    dmax2 = np.zeros_like(dmin2)
    for d in range(k):
        D = np.abs(aa[:, d:d + 1] - mod.xs[None, :, d])
        g = np.maximum(D - hh[:, d:d + 1], 0.0)
        dmin2 += g * g
        D += hh[:, d:d + 1]
        dmax2 += D * D
    slack = dmax2 * ((k + 6) * 2 * _U)  # >= the absolute error of both exponents (×2: ½ taken below)
    e_hi = np.minimum(np.exp(np.maximum(-0.5 * dmin2 + slack, -600.0)) * (1 + 2 * _EXP_REL), 1.0)
    e_lo = np.exp(np.maximum(-0.5 * dmax2 - slack, -700.0)) * (1 - 2 * _EXP_REL)
    e_lo[dmax2 * 0.5 + slack > 590.0] = 0.0  # clamped: no lower bound but 0
    bpos, bneg = np.maximum(beta, 0.0), np.minimum(beta, 0.0)
    nat_lo = e_lo @ bpos + e_hi @ bneg
    nat_hi = e_hi @ bpos + e_lo @ bneg
    # G_i = max of g(u) = max(1, u − 1) e^{−u/2} over u >= u_lo (the box's min distance²), e_hi >= e^{−u_lo/2}
    u_lo = np.maximum(dmin2 - 2 * slack, 0.0)
    g_lo = np.maximum(1.0, u_lo - 1.0) * (1 + 4 * _U) * e_hi
    G = np.where(u_lo >= 3.0, g_lo, np.maximum(g_lo, _G_PEAK))
    return nat_lo, nat_hi, G @ abs_beta


def _unique_boxes(q: Interval):
    key = np.concatenate([q.lo, q.hi], axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    k = q.shape[1]
    return Interval._raw(uniq[:, :k], uniq[:, k:]), inv.reshape(-1)


def _split(q: Interval, scale: np.ndarray, max_halfwidth: float, max_parts: int):
    """Sub-boxes of each box, equal parts along the dimensions wider than ``2 max_halfwidth``
    (in units of ``scale``), at most ``max_parts`` per box.  Returns (sub-boxes, owner index).

    Consecutive parts share the same float edge and the outer edges are the box's own, so the
    parts cover the box exactly.
    """
    half = (q.hi - q.lo) / (2.0 * scale)
    parts = np.maximum(np.ceil(half / max_halfwidth), 1.0)
    total = parts.prod(axis=1)
    over = total > max_parts
    if over.any():  # shrink every split dimension by the same factor, then floor
        k_split = np.maximum((parts[over] > 1).sum(axis=1), 1)
        f = (max_parts / total[over]) ** (1.0 / k_split)
        parts[over] = np.maximum(np.floor(parts[over] * f[:, None]), 1.0)
    parts = parts.astype(np.int64)
    if np.all(parts == 1):
        return q, np.arange(q.shape[0])
    los, his, owners = [], [], []
    keys, groups = np.unique(parts, axis=0, return_inverse=True)
    for g, m in enumerate(keys):
        idx = np.flatnonzero(groups.reshape(-1) == g)
        grid = np.stack(np.meshgrid(*[np.arange(v) for v in m], indexing="ij"), -1).reshape(-1, len(m))
        lo, hi = q.lo[idx][:, None, :], q.hi[idx][:, None, :]
        frac_lo, frac_hi = grid / m, (grid + 1) / m
        sub_lo = np.where(grid == 0, lo, lo + (hi - lo) * frac_lo)
        sub_hi = np.where(grid + 1 == m, hi, lo + (hi - lo) * frac_hi)
        los.append(sub_lo.reshape(-1, len(m)))
        his.append(sub_hi.reshape(-1, len(m)))
        owners.append(np.repeat(idx, grid.shape[0]))
    return Interval._raw(np.concatenate(los), np.concatenate(his)), np.concatenate(owners)


def _enclose(band: GPBand, lo, hi, force, force_hi, rank, chunk, max_halfwidth=0.25, max_parts=32):
    lo, hi, f_lo, f_hi = _state_boxes(lo, hi, force, force_hi)
    n_box, d = lo.shape[0], band.n_outputs
    mu_abs = np.zeros((n_box, d))
    s_up = np.zeros((n_box, d))
    mu_iv = (np.zeros((n_box, d)), np.zeros((n_box, d)))
    if n_box == 0:
        return mu_iv, mu_abs, s_up
    fb, rep_owner = _feature_box(band, lo, hi, f_lo, f_hi)
    q, inv = _unique_boxes(fb)
    one = rep_owner.size == n_box  # no replicas: every state box has exactly one feature box
    for j, mod in enumerate(band._models):
        if mod.exact_zero:
            continue
        sub, owner = _split(q, mod.length_scale, max_halfwidth, max_parts)
        sl, sh, ss = _output_bounds(band, mod, sub, rank, chunk)
        ml, mh, su = (np.full(q.shape[0], np.inf), np.full(q.shape[0], -np.inf), np.zeros(q.shape[0]))
        np.minimum.at(ml, owner, sl)
        np.maximum.at(mh, owner, sh)
        np.maximum.at(su, owner, ss)
        raw = Interval._raw(ml, mh) * mod.y_std + mod.y_mean  # outward
        r_lo, r_hi, r_mag, r_s = raw.lo[inv], raw.hi[inv], raw.mag()[inv], su[inv]
        if one:
            mu_iv[0][rep_owner, j], mu_iv[1][rep_owner, j] = r_lo, r_hi
            mu_abs[rep_owner, j], s_up[rep_owner, j] = r_mag, r_s
            continue
        # replicas (one per attained sgn ẋ): the state box's bound is the max over them
        m_lo, m_hi = np.full(n_box, np.inf), np.full(n_box, -np.inf)
        np.minimum.at(m_lo, rep_owner, r_lo)
        np.maximum.at(m_hi, rep_owner, r_hi)
        np.maximum.at(mu_abs[:, j], rep_owner, r_mag)
        np.maximum.at(s_up[:, j], rep_owner, r_s)
        mu_iv[0][:, j], mu_iv[1][:, j] = m_lo, m_hi
    return mu_iv, mu_abs, s_up


# --------------------------------------------------------------------------- public API


def mean_enclosure(band: GPBand, lo, hi, force, force_hi=None, rank: int | None = 32,
                   chunk: int = 1024, max_halfwidth: float = 0.25, max_parts: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """``(μ_lo, μ_hi)`` (n, d): the exact posterior mean of every output over each box."""
    (ml, mh), _, _ = _enclose(band, lo, hi, force, force_hi, rank, chunk, max_halfwidth, max_parts)
    return ml, mh


def std_upper(band: GPBand, lo, hi, force, force_hi=None, rank: int | None = 32,
              chunk: int = 1024, max_halfwidth: float = 0.25, max_parts: int = 32) -> np.ndarray:
    """(n, d) upper bounds of the band's predictive σ over each box."""
    return _enclose(band, lo, hi, force, force_hi, rank, chunk, max_halfwidth, max_parts)[2]


def band_upper(band: GPBand, lo, hi, force, force_hi=None, rank: int | None = 32,
               chunk: int = 1024, max_halfwidth: float = 0.25, max_parts: int = 32,
               table: bool = True) -> np.ndarray:
    """(n, 4) ``U`` with ``|μ_j(z, u)| + β σ_j(z, u) <= U_j`` for every z in ``[lo, hi]``.

    Args:
        band: the fitted band (β = ``band.beta``).
        lo, hi: (n, 4) state boxes (x, ẋ, θ, θ̇), lo <= hi.
        force: scalar or (n,) force in N; with ``force_hi`` the force interval's lower end.
        rank: ``W`` of the std bound (module docstring): None = the full ``L⁻ᵀ`` (tightest,
            O(n_train²) per distinct feature box), an int = top eigenpairs (O(n_train · rank)).
        chunk: boxes per vectorized block (memory ≈ 8 · chunk · n_train · (k + 6) bytes).
        max_halfwidth, max_parts: a box wider than ``2 max_halfwidth`` length scales in some
            feature is evaluated as up to ``max_parts`` equal parts (tighter; sound either way).
        table: serve scalar point forces from the band's lazily built table of these bounds over
            (θ, θ̇) cells (:mod:`~shieldkit.safety.gp_table`: the maximum over the cells that cover
            the box, sound; boxes it does not cover take this function's direct path).  Only with
            the default rank / chunk / splitting, which the table entries use.
    """
    defaults = rank == 32 and max_halfwidth == 0.25 and max_parts == 32
    if table and defaults and force_hi is None and np.ndim(force) == 0:
        from shieldkit.safety.gp_table import tabulated_band_upper

        lo_, hi_, _, _ = _state_boxes(lo, hi, force, None)
        with one_thread():
            out = tabulated_band_upper(band, lo_, hi_, float(force))
        if out is not None:
            return out
    with one_thread():  # many small GEMMs: one thread, no spinning on a shared machine
        _, mu_abs, s_up = _enclose(band, lo, hi, force, force_hi, rank, chunk, max_halfwidth, max_parts)
    out = _up(mu_abs + _up(band.beta * s_up))
    out[:, band.exact_zero] = 0.0  # μ = σ = 0 by the model's definition (not one ulp above)
    return out


def band_interval(band: GPBand, lo, hi, force, force_hi=None, table: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(g_lo, g_hi)`` (n, 4): the band as a signed interval over each box, ``μ_lo − βσ_up <= g <=
    μ_hi + βσ_up`` for every z in ``[lo, hi]`` (same enclosures and table as :func:`band_upper`).

    The centre ``(g_lo + g_hi) / 2`` is the mean's drift and the half width ``(μ_hi − μ_lo)/2 + βσ_up``
    the symmetric part, for a certificate that shifts its centre trajectory by the drift.
    """
    if table and force_hi is None and np.ndim(force) == 0:
        from shieldkit.safety.gp_table import tabulated_band_interval

        lo_, hi_, _, _ = _state_boxes(lo, hi, force, None)
        out = tabulated_band_interval(band, lo_, hi_, float(force))
        if out is not None:
            return out
    with one_thread():
        (ml, mh), _, su = _enclose(band, lo, hi, force, force_hi, 32, 1024)
    bs = _up(band.beta * su)
    g_lo, g_hi = _dn(ml - bs), _up(mh + bs)
    g_lo[:, band.exact_zero] = 0.0
    g_hi[:, band.exact_zero] = 0.0
    return g_lo, g_hi


def band_interval_or_nominal(band: GPBand, lo, hi, force, force_hi=None, table: bool = True):
    """``(min(g_lo, 0), max(g_hi, 0))``: the hull of :func:`band_interval` and 0.

    Why: the band is fitted on a variant (e.g. friction) whose residual need not contain 0, yet
    the shipped certificate must also hold on the nominal plant itself (CartPole-v1, g = 0
    exactly), the env users train on.  With 0 in the model-error set it holds there worst case,
    and on the variant with the band's confidence.  (|μ| + βσ of :func:`band_upper` contains 0
    already.)
    """
    g_lo, g_hi = band_interval(band, lo, hi, force, force_hi=force_hi, table=table)
    return np.minimum(g_lo, 0.0), np.maximum(g_hi, 0.0)


def band_upper_global(band: GPBand, lo, hi, force, force_hi=None, splits: int = 8,
                      rank: int | None = 32) -> np.ndarray:
    """(d,) one bound of ``|μ| + β σ`` over one box ``lo, hi`` (4,) × the force (point or interval).

    The box is split into ``splits`` parts along every dimension the GP sees (state features and
    a force interval) and the maximum of :func:`band_upper` over the parts is returned.
    """
    lo = np.asarray(lo, float).reshape(4)
    hi = np.asarray(hi, float).reshape(4)
    f_lo = float(force)
    f_hi = f_lo if force_hi is None else float(force_hi)
    if int(splits) < 1:
        raise ConfigError(f"band_upper_global: splits must be >= 1, got {splits!r}")
    edges = []
    for dim in range(5):
        a, b = (lo[dim], hi[dim]) if dim < 4 else (f_lo, f_hi)
        seen = dim in band.feature_index and b > a
        edges.append(np.linspace(a, b, int(splits) + 1) if seen else np.array([a, b]))
    grids = np.meshgrid(*[np.arange(len(e) - 1) for e in edges], indexing="ij")
    idx = np.stack([g.reshape(-1) for g in grids], axis=1)
    blo = np.column_stack([edges[d][idx[:, d]] for d in range(5)])
    bhi = np.column_stack([edges[d][idx[:, d] + 1] for d in range(5)])
    # the last edge is the box's own end exactly (linspace), so the parts cover the box
    return band_upper(band, blo[:, :4], bhi[:, :4], blo[:, 4], bhi[:, 4], rank=rank).max(axis=0)

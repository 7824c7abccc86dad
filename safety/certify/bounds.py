r"""The bound kernels of the grid certificate: items 3–5, 4' and 4'' of :mod:`shieldkit.safety.certify`.

Pure functions of arrays (shapes in each docstring).  The two increment bounds take the plant
error model (:mod:`.models`) for its matrices and derivative enclosure (fields ``P``, ``absP``,
``T``, ``Tinv``, ``params``, ``dE`` and, for the saturated law, ``K``, ``u_max``, ``noise``,
``noise_x``) and the interval Jacobian entries of each parameter sub-box as arguments.
:func:`cell_bounds` returns U_abs and V_max raised and V_min lowered by the relative slack
``fp.SLACK``, so every comparison made with them downstream keeps it.
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.certify.fp import SLACK
from shieldkit.safety.eigbound import gamma, lambda_max_upper
from shieldkit.safety.lipschitz import hessian_bounds

#: γ_4 (Higham): the roundings of the symmetrization and the products by h in box_quad_sup
_GAMMA4 = gamma(4)


def _dot(a, b):
    """Row-wise inner product over the last axis (einsum: no (…, d) product temporary)."""
    return np.einsum("...i,...i->...", a, b)


def quad_form(P, x):
    """xᵀPx over the last axis of x (…, d): one matmul and a row-wise dot (6x faster than a 3-operand einsum)."""
    x = np.asarray(x, float)
    return _dot(x @ P, x)


def v_range(P, absP, z, h):
    """(V_min, V_max) (N,) of V over the cells z ± h (z (N, d), h (d,) or (N, d)), with the slack.

    The same operations as :func:`cell_bounds` (so the same floats): the cheap first test of
    the driver, which evaluates the expensive bounds only on cells that meet the level cap.
    """
    nz = np.sqrt(np.maximum(_dot(z @ P, z), 0.0))
    r = np.sqrt(quad_form(absP, h))
    return np.maximum(nz - r, 0.0) ** 2 * (1 - SLACK), (nz + r) ** 2 * (1 + SLACK)


def cell_bounds(P, absP, z, h, yhat, eps, eta, parts=None):
    """Bounds of one action on cells (module docstring, items 3–5).

    ``z``, ``yhat``, ``eps``, ``eta`` (N, d); ``h`` (d,) or (N, d).  Returns U_abs, D, V_min, V_max
    (N,).  ``parts``: a dict that receives the shared terms (P z, P ŷ, |P| ε, the ε and η terms of
    D) for the increment bounds, which then need not recompute them.
    """
    Pz, Py = z @ P, yhat @ P
    Pe = eps @ absP
    Vz, Vy = _dot(Pz, z), _dot(Py, yhat)
    nz = np.sqrt(np.maximum(Vz, 0.0))
    ny = np.sqrt(np.maximum(Vy, 0.0))
    U_abs = (ny + np.sqrt(quad_form(absP, eps + h + eta))) ** 2
    aPy = np.abs(Py)
    base = Vy - Vz + 2 * _dot(aPy, eps) + _dot(Pe, eps)  # >= ΔV(z) for f(z) ∈ ŷ ± ε
    tail = 2 * _dot(h @ absP, eta) + quad_form(absP, eta)
    D = base + 2 * _dot(np.abs(Py - Pz) + Pe, h) + 2 * _dot(aPy + Pe, eta) + tail
    r = np.sqrt(quad_form(absP, h))
    vmin = np.maximum(nz - r, 0.0) ** 2 * (1 - SLACK)
    vmax = (nz + r) ** 2 * (1 + SLACK)
    if parts is not None:
        parts.update(Pz=Pz, Py=Py, Pe=Pe, base=base, tail=tail)
    return U_abs * (1 + SLACK), D, vmin, vmax


def requirement(U_abs, D, vmin, vmax):
    """(req, U, decreasing): level needed for invariance, next-V bound, decrease flag."""
    U = np.minimum(U_abs, vmax + D)
    req = np.where((D <= 0) | (U <= vmin), 0.0, U)
    dec = (D < 0) | (U_abs < vmin)
    return req, U, dec


def _jacobian_minus_eye(e4m, e4r, tau):
    """(G, |ΔG|) (n, ns, 4, 4) in state coordinates: ∂f/∂x − I of the cart-pole step at the interval
    centres e4m (n, ns, 4) of its variable entries (lipschitz.VARIABLE_ENTRIES), and the radii."""
    G = np.zeros(e4m.shape[:2] + (4, 4))
    R = np.zeros_like(G)
    G[..., 0, 1] = G[..., 2, 3] = tau
    for k, (i, j) in enumerate(((1, 2), (1, 3), (3, 2), (3, 3))):
        G[..., i, j], R[..., i, j] = e4m[..., k], e4r[..., k]
    return G, R


def increment_first_order(ctx, z, h, y, eps, eta, e4m, e4r, parts=None):
    """Tighter increment bound with the exact gradient of ΔV at the center (module docstring, item 4').

    V(f(x)) − V(x) = ΔV(z) + w·d + 2 f(z)ᵀPρ + 2dᵀPη + ηᵀPη with w = 2[P(f(z) − z) + GᵀP f(z)],
    G = ∂f/∂x − I at the center (in grid coordinates), ρ the second-order remainder of f.
    The linear term is bounded exactly over the cell (|w|ᵀh) instead of term by term, which keeps
    the cancellation between the drift and the Jacobian parts.  G's variable entries are the
    intervals e4m ± e4r (n, ns, 4) of each parameter sub-box (interval AD, :mod:`.tables`); w is
    linear in them, so sup |w| over a sub-box is |w(e4m)| + 2 e4r·|P f(z)|, with f(z) ∈ ŷ ± ε.
    ``parts``: the shared terms from :func:`cell_bounds` (computed here when None).
    """
    d = z.shape[1]
    P, aP = ctx.P, ctx.absP
    tau = ctx.params.tau
    if parts is None:
        parts = {}
        cell_bounds(P, aP, z, h, y, eps, eta, parts)
    Py, Pe = parts["Py"], parts["Pe"]
    aPy = np.abs(Py)
    a = 2 * (Py - parts["Pz"])
    e4a = np.abs(e4m) + e4r  # bound of |entries| over each sub-box
    if ctx.T is None:
        # G has the fixed sparsity of the cart-pole step: only w_2, w_3 depend on the sub-box,
        # so the temporaries are (n, ns) columns (the hot path; no (n, ns, 4) arrays)
        y1, y3, e1, e3 = Py[:, 1:2], Py[:, 3:4], Pe[:, 1:2], Pe[:, 3:4]
        w2 = np.abs(a[:, 2:3] + 2 * (e4m[..., 0] * y1 + e4m[..., 2] * y3))
        w2 += 2 * (e4a[..., 0] * e1 + e4a[..., 2] * e3) + 2 * (e4r[..., 0] * np.abs(y1) + e4r[..., 2] * np.abs(y3))
        w3 = np.abs(a[:, 3:4] + 2 * (e4m[..., 1] * y1 + e4m[..., 3] * y3) + 2 * tau * Py[:, 2:3])
        w3 += 2 * (e4a[..., 1] * e1 + e4a[..., 3] * e3) + 2 * (e4r[..., 1] * np.abs(y1) + e4r[..., 3] * np.abs(y3))
        W = np.empty_like(a)
        W[:, 0] = np.abs(a[:, 0])
        W[:, 1] = np.abs(a[:, 1] + 2 * tau * Py[:, 0]) + 2 * tau * Pe[:, 0]
        W[:, 2] = w2.max(axis=1)
        W[:, 3] = w3.max(axis=1) + 2 * tau * Pe[:, 2]
        W += 2 * Pe
    else:
        T, Ti = ctx.T, ctx.Tinv
        aT, aTi = np.abs(T), np.abs(Ti)
        Gm, Gr = _jacobian_minus_eye(e4m, e4r, tau)
        G = np.einsum("ij,nsjk,kl->nsil", T, Gm, Ti)  # grid coordinates
        Gr = np.einsum("ij,nsjk,kl->nsil", aT, Gr, aTi)  # |G − G(e4m)| bound
        w = a[:, None, :] + 2 * np.einsum("nsji,nj->nsi", G, Py)  # (n, s, d)
        wb = (np.abs(w) + 2 * Pe[:, None, :] + 2 * np.einsum("nsji,nj->nsi", np.abs(G) + Gr, Pe)
              + 2 * np.einsum("nsji,nj->nsi", Gr, aPy))
        W = wb.max(axis=1)
    # second-order remainder of f: |rho_i| <= 1/2 sum_a |T_ia| hxᵀ H_a hx, hx = |T^-1| h
    aT = np.eye(d) if ctx.T is None else np.abs(ctx.T)
    aTi = np.eye(d) if ctx.T is None else np.abs(ctx.Tinv)
    hx = h @ aTi.T  # (d,) or (n, d)
    H1, H3 = hessian_bounds(ctx.dE)
    r_x = np.zeros(hx.shape)
    r_x[..., 1] = quad_form(H1, hx)
    r_x[..., 3] = quad_form(H3, hx)
    rho = 0.5 * r_x @ aT.T
    return parts["base"] + _dot(W, h) + 2 * _dot(aPy + Pe, rho) + parts["tail"]


def box_quad_sup(M, h):
    """Sound upper bound of sup_{|d| <= h} dᵀMd for symmetric M (…, d, d), h (d,): ≥ 0.

    min of (i) Σ_i max(M_ii, 0) h_i² + Σ_{i≠j} |M_ij| h_i h_j and
    (ii) max(λ_max(H M_s H), 0) · d with H = diag(h), M_s = (M + Mᵀ)/2 (dᵀMd = dᵀM_s d,
    |e|² ≤ d for |e_i| ≤ 1); 0 when M ⪯ 0.  λ_max is the proven bound of
    :func:`shieldkit.safety.eigbound.lambda_max_upper` on the float matrix fl(H M_s H), plus ‖Δ‖_F for its
    rounding |Δ| ≤ γ_4 |fl(H M_s H)| (the symmetrization and the two products by h), so (ii)
    holds for the exact M — no stated solver constant.
    """
    dd = M.shape[-1]
    eye = np.eye(dd, dtype=bool)
    Mt = np.where(eye, np.maximum(M, 0.0), np.abs(M))
    b1 = np.einsum("...ij,i,j->...", Mt, h, h)
    HMH = 0.5 * (M + np.swapaxes(M, -1, -2)) * np.outer(h, h)
    # the proof costs ~4 eigvalsh: run it only where the float eigenvalue says (ii) would win
    use = np.maximum(np.linalg.eigvalsh(HMH)[..., -1], 0.0) * dd < b1
    b2 = np.full(b1.shape, np.inf)
    if use.any():
        H = HMH[use]
        rnd = _GAMMA4 * np.sqrt((H * H).sum(axis=(-2, -1)))
        b2[use] = (lambda_max_upper(H) + rnd * (1 + _GAMMA4)) * (dd * (1 + _GAMMA4))
    return np.minimum(b1, b2)


def increment_saturated(ctx, z, h, kz, uc, du, y, eps, eta, e4m, e4r, bm, br):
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
    the linear part bounded by |·|ᵀh and the quadratic part by :func:`box_quad_sup` — the
    stable closed loop makes it ≤ 0, which the term-by-term bound (item 4) cannot see.  G and b
    are the interval enclosures e4m ± e4r, bm ± br (n, ns, ·) of each parameter sub-box at
    (z, u_c); the branch is taken at their centres and the radii enter as |ΔJ| (dJ, per cell and
    sub-box), with F0 ∈ ŷ ± ε.
    """
    P, aP = ctx.P, ctx.absP
    tau = ctx.params.tau
    d = z.shape[1]
    T = np.eye(d) if ctx.T is None else ctx.T
    Ti = np.eye(d) if ctx.T is None else ctx.Tinv
    aT, aTi = np.abs(T), np.abs(Ti)
    Kx = ctx.K
    K = Kx @ Ti  # grid coordinates: u = K y
    aK = np.abs(K)
    nx = ctx.noise if ctx.noise_x is None else ctx.noise_x
    hx = aTi @ h  # half widths of the cell's state-space bounding box
    n, ns = e4m.shape[:2]
    J0, dGx = _jacobian_minus_eye(e4m, e4r, tau)
    J0 += np.eye(4)
    b = np.zeros((n, ns, 4))
    dbx = np.zeros((n, ns, 4))
    b[..., 1], b[..., 3], dbx[..., 1], dbx[..., 3] = bm[..., 0], bm[..., 1], br[..., 0], br[..., 1]
    if ctx.T is not None:
        J0 = np.einsum("ij,nsjk,kl->nsil", T, J0, Ti)
        b = b @ T.T
        dG = np.einsum("ij,nsjk,kl->nsil", aT, dGx, aTi)
        db = dbx @ aT.T
    else:
        dG, db = dGx, dbx
    J1 = J0 + b[..., :, None] * K[None, None, None, :]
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
    base = quad_form(P, y) - quad_form(P, z) + 2 * np.sum(np.abs(Py) * eps, -1) + quad_form(aP, eps)  # >= ΔV(z)
    Pz = z @ P
    outs = []
    for beta, J in ((0, J0), (1, J1)):
        dJ = dG if beta == 0 else dG + db[..., :, None] * aK[None, None, None, :]
        aJ = np.abs(J) + dJ  # bound of |J| over the sub-box
        # linear part 2(JᵀPF0 − Pz)·d
        g = 2 * (np.einsum("nsji,nj->nsi", J, Py) - Pz[:, None, :])
        lin = (np.einsum("nsi,i->ns", np.abs(g) + 2 * np.einsum("nsji,nj->nsi", aJ, Pe), h)
               + 2 * np.einsum("nj,nsji,i->ns", aPy, dJ, h))
        # quadratic part dᵀ(JᵀPJ − P)d (+ the sub-box radius of J)
        M = np.einsum("nsji,jk,nskl->nsil", J, P, J) - P
        quad = box_quad_sup(M, h)
        dJh = dJ @ h
        Jh = np.abs(J) @ h + dJh  # (n, s, 4) bound of |J d|
        quad = quad + 2 * np.einsum("nsi,ij,nsj->ns", Jh, aP, dJh) + quad_form(aP, dJh)
        # ρ terms: 2(F0 + J d + βbKn)ᵀPρ + ρᵀPρ
        nb = beta * (np.abs(b) + db) * kd  # bound of |b K n|
        rr = 2 * np.einsum("nsi,ni->ns", aPy[:, None, :] + (Jh + nb) @ aP, rho) + quad_form(aP, rho)[:, None]
        tot = lin + quad + rr
        if beta == 1:
            bv = (np.abs(np.einsum("nsi,ni->ns", b, Py)) + np.einsum("nsi,ni->ns", np.abs(b) + db, Pe)
                  + np.einsum("ni,nsi->ns", np.abs(Py), db))
            tot = tot + 2 * bv * kd + 2 * np.einsum("nsi,ij,nsj->ns", Jh, aP, nb) + quad_form(aP, nb)
        outs.append(tot.max(axis=1))
    wu = aK @ (h + ctx.noise)
    um = ctx.u_max
    # the branch classification is a final comparison: it keeps the slack (fp.SLACK)
    unsat = np.abs(kz) + wu <= um * (1 - SLACK)
    fullsat = (kz - wu >= um * (1 + SLACK)) | (kz + wu <= -um * (1 + SLACK))
    inc = np.where(unsat, outs[1], np.where(fullsat, outs[0], np.maximum(outs[0], outs[1])))
    return base + inc

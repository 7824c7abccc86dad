r"""The bound kernels of the grid certificate: items 3–5, 4' and 4'' of :mod:`shieldkit.safety.certify`.

Pure functions of arrays (shapes in each docstring).  The two increment bounds take the plant
error model (:mod:`.models`) for its matrices, parameter samples and derivative bounds
(fields ``P``, ``absP``, ``T``, ``Tinv``, ``params``, ``psamples``, ``pspacing``, ``dE`` and,
for the saturated law, ``K``, ``u_max``, ``noise``, ``noise_x``; the discrete one also reads
``forces`` and ``acc_tables``).
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.lipschitz import _eval_jac_entries, hessian_bounds
from shieldkit.synthesis.plant import step


def quad_form(P, x):
    return np.einsum("...i,ij,...j->...", x, P, x)


def cell_bounds(P, absP, z, h, yhat, eps, eta):
    """Bounds of one action on cells (module docstring, items 3–5).

    All arrays (N, d) (``h`` may be (d,)).  Returns U_abs, D, V_min, V_max (N,).
    """
    h = np.broadcast_to(h, z.shape)
    nz = np.sqrt(np.maximum(quad_form(P, z), 0.0))
    ny = np.sqrt(np.maximum(quad_form(P, yhat), 0.0))
    e = eps + h + eta
    U_abs = (ny + np.sqrt(quad_form(absP, e))) ** 2
    Py = np.abs(yhat @ P)
    Pe = eps @ absP
    D = (
        quad_form(P, yhat) - quad_form(P, z)
        + 2 * np.sum(Py * eps, -1) + quad_form(absP, eps)
        + 2 * np.sum((np.abs((yhat - z) @ P) + Pe) * h, -1)
        + 2 * np.sum((Py + Pe) * eta, -1)
        + 2 * np.sum((h @ absP) * eta, -1)
        + quad_form(absP, eta)
    )
    r = np.sqrt(quad_form(absP, h))
    vmin = np.maximum(nz - r, 0.0) ** 2
    vmax = (nz + r) ** 2
    return U_abs, D, vmin, vmax


def requirement(U_abs, D, vmin, vmax):
    """(req, U, decreasing): level needed for invariance, next-V bound, decrease flag."""
    U = np.minimum(U_abs, vmax + D)
    req = np.where((D <= 0) | (U <= vmin), 0.0, U)
    dec = (D < 0) | (U_abs < vmin)
    return req, U, dec


def increment_first_order(ctx, z, h, force, y, eps, eta, f=1, sub_idx=None):
    """Tighter increment bound with the exact gradient of ΔV at the center (module docstring, item 4').

    V(f(x)) − V(x) = ΔV(z) + w·d + 2 f(z)ᵀPρ + 2dᵀPη + ηᵀPη with w = 2[P(f(z) − z) + GᵀP f(z)],
    G = ∂f/∂x − I at the center (in grid coordinates), ρ the second-order remainder of f.
    The linear term is bounded exactly over the cell (|w|ᵀh) instead of term by term, which keeps
    the cancellation between the drift and the Jacobian parts.  w is evaluated at every parameter
    sample (plus the parameter-sampling margin of G) and with f(z) ∈ [ŷ − ε, ŷ + ε].
    """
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
    r_x[:, 1] = quad_form(H1, hx)
    r_x[:, 3] = quad_form(H3, hx)
    rho = 0.5 * r_x @ aT.T
    hb = np.broadcast_to(h, z.shape)
    D = (
        quad_form(P, y) - quad_form(P, z) + 2 * np.sum(np.abs(Py) * eps, -1) + quad_form(aP, eps)
        + np.sum(W * hb, -1)
        + 2 * np.sum((np.abs(Py) + Pe) * rho, -1)
        + 2 * np.sum((hb @ aP) * eta, -1) + quad_form(aP, eta)
    )
    return D


def box_quad_sup(M, h):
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


def increment_saturated(ctx, z, h, kz, uc, du, y, eps, eta):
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
    stable closed loop makes it ≤ 0, which the term-by-term bound (item 4) cannot see.  All at
    every parameter sample, with F0 ∈ ŷ ± ε, plus the parameter-sampling margins of G and b.
    """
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
    base = quad_form(P, y) - quad_form(P, z) + 2 * np.sum(np.abs(Py) * eps, -1) + quad_form(aP, eps)  # >= ΔV(z)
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
        quad = box_quad_sup(M, h)
        Jh = np.abs(J) @ h + dJ @ h  # (n, s, 4) bound of |J d|
        quad = quad + 2 * np.einsum("nsi,ij,j->ns", Jh, aP, dJ @ h) + quad_form(aP, dJ @ h)
        # ρ terms: 2(F0 + J d + βbKn)ᵀPρ + ρᵀPρ
        nb = beta * (np.abs(b) + db) * kd  # bound of |b K n|
        rr = 2 * np.einsum("nsi,ni->ns", aPy[:, None, :] + (Jh + nb) @ aP, rho) + quad_form(aP, rho)[:, None]
        tot = lin + quad + rr
        if beta == 1:
            bv = np.abs(np.einsum("nsi,ni->ns", b, Py)) + np.einsum("nsi,ni->ns", np.abs(b), Pe) + (aPy @ db)[:, None]
            tot = tot + 2 * bv * kd + 2 * np.einsum("nsi,ij,nsj->ns", Jh, aP, nb) + quad_form(aP, nb)
        outs.append(tot.max(axis=1))
    wu = aK @ (h + ctx.noise)
    um = ctx.u_max
    unsat = (np.abs(kz) + wu) <= um
    fullsat = (kz - wu >= um) | (kz + wu <= -um)
    inc = np.where(unsat, outs[1], np.where(fullsat, outs[0], np.maximum(outs[0], outs[1])))
    return base + inc


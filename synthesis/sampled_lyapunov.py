r"""Lyapunov matrices P for the sampled loops (design steps, not proofs: the grid certificate decides).

* :func:`noise_invariant_lyapunov` — for the continuous law u = clip(K(x + n)): the
  continuous-time IT2 LMI's P is not one-step invariant under the measurement noise (the
  noise enters as the input disturbance K n, an O(√c) term per step against an O(dt·decay·c)
  decrease); this LMI designs P for the fixed gain K with the noise as a bounded input.
* :func:`select_sampled_loop_lyapunov` — for the ±10 N table: a seeded (1+1) search over LQR
  weights scored by :func:`sampled_invariance_score`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from shieldkit.synthesis.ellipsoid import cartpole_state_bounds, constraint_level, ellipsoid_volume
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams, linearize_upright, step
from shieldkit.synthesis.validate import check_noise, param_intervals, params_of


def _quad(P, x):
    return np.einsum("...i,ij,...j->...", x, P, x)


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
    sample (a design step, not a proof: the grid certificate decides).  ``solver`` "CLARABEL"
    passes the conic data straight to Clarabel; any other name goes through cvxpy.  Returns
    dict(P, mu, lam, wbar).  Raises ConfigError if no λ is feasible.
    """
    K = np.asarray(K, float).ravel()
    noise = check_noise(noise, 4)
    params = params_of(params)
    wbar = float(np.abs(K) @ noise)
    if not wbar > 0:
        wbar = 1e-9
    pint = param_intervals(params, param_box)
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
    cons_b = (*cons_b, (K, u_max - wbar))
    solve = _solve_clarabel if solver == "CLARABEL" else _solve_cvxpy
    best = None
    for lam in lams:
        try:
            out = solve(Js, bs, wbar, float(lam), cons_b, solver)
        except Exception:  # noqa: BLE001 - a failed λ is skipped
            continue
        if out is not None and out[1] > 0 and (best is None or out[1] > best["mu"]):
            best = {"P": out[0], "mu": float(out[1]), "lam": float(lam), "wbar": wbar}
    if best is None:
        raise ConfigError("noise_invariant_lyapunov: no λ gives a feasible invariant ellipsoid for this K and δ")
    return best


def _sym_basis(n: int) -> np.ndarray:
    """(n(n+1)/2, n, n): E_ab = e_a e_bᵀ + e_b e_aᵀ (a < b) and e_a e_aᵀ, so P = Σ_k p_k E_k over a ≤ b."""
    E = np.zeros((n * (n + 1) // 2, n, n))
    rows, cols = np.triu_indices(n)
    E[np.arange(rows.size), rows, cols] = E[np.arange(rows.size), cols, rows] = 1.0
    return E


_E4 = _sym_basis(4)


def _svec(M: np.ndarray) -> np.ndarray:
    """(..., n, n) -> (..., n(n+1)/2): Clarabel's PSD-triangle order (upper triangle by columns, off-diagonal × √2)."""
    n = M.shape[-1]
    r, c = np.array([(i, j) for j in range(n) for i in range(j + 1)]).T
    return M[..., r, c] * np.where(r == c, 1.0, np.sqrt(2.0))


def _solve_clarabel(Js, bs, wbar: float, lam: float, cons_b, solver: str):
    """The λ-LMI of :func:`noise_invariant_lyapunov` as conic data for Clarabel, built with numpy.

    Variables z = (p (10, the upper triangle of P), ν, μ); minimize −μ subject to b − A z ∈ K with
    K = PSD(4) × R₊² × PSD(5)^(N + len(cons_b)).  The same constraints as :func:`_solve_cvxpy`
    (cvxpy's canonicalization of the 450 5×5 LMIs cost ~4 CPU-s per λ; this takes milliseconds).
    Returns (P (4, 4), μ) or None unless Clarabel reports Solved.
    """
    import clarabel
    import scipy.sparse as sp

    Jb = np.concatenate([np.asarray(Js, float), np.asarray(bs, float)[:, :, None]], axis=2)  # (N, 4, 5)
    n = Jb.shape[0]
    pad = np.zeros((10, 5, 5))
    pad[:, :4, :4] = _E4
    nu5 = np.zeros((5, 5))
    nu5[4, 4] = 1.0
    # P ⪰ 1e-6 I
    rows = [np.hstack([-_svec(_E4).T, np.zeros((10, 2))])]
    rhs = [-_svec(1e-6 * np.eye(4))]
    # λ + ν w̄² ≤ 1 − μ and ν ≥ 0
    rows.append(np.array([[0.0] * 10 + [wbar**2, 1.0], [0.0] * 10 + [-1.0, 0.0]]))
    rhs.append(np.array([1.0 - lam, 0.0]))
    # [JᵀPJ − λP, JᵀPb; bᵀPJ, bᵀPb − ν] ⪯ 0, i.e. svec(blkdiag(λP, ν) − Jbᵀ P Jb) in PSD(5)
    g = _svec(lam * pad[None] - np.einsum("nai,kab,nbj->nkij", Jb, _E4, Jb))  # (N, 10, 15)
    cols = np.concatenate([g, np.broadcast_to(_svec(nu5), (n, 1, 15)), np.zeros((n, 1, 15))], axis=1)
    rows.append(-cols.transpose(0, 2, 1).reshape(n * 15, 12))
    rhs.append(np.zeros(n * 15))
    # [[P, c], [cᵀ, bnd²]] ⪰ 0: xᵀPx ≤ 1 inside |c x| ≤ bnd
    for c, bnd in cons_b:
        c = np.asarray(c, float)
        f0 = np.zeros((5, 5))
        f0[:4, 4] = f0[4, :4] = c
        f0[4, 4] = bnd**2
        rows.append(np.hstack([-_svec(pad).T, np.zeros((15, 2))]))
        rhs.append(_svec(f0))
    cones = [clarabel.PSDTriangleConeT(4), clarabel.NonnegativeConeT(2)]
    cones += [clarabel.PSDTriangleConeT(5)] * (n + len(cons_b))
    q = np.zeros(12)
    q[11] = -1.0
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    sol = clarabel.DefaultSolver(sp.csc_matrix((12, 12)), q, sp.csc_matrix(np.vstack(rows)), np.concatenate(rhs),
                                 cones, settings).solve()
    if str(sol.status) != "Solved":
        return None
    x = np.asarray(sol.x, float)
    return np.einsum("k,kab->ab", x[:10], _E4), float(x[11])


def _solve_cvxpy(Js, bs, wbar: float, lam: float, cons_b, solver: str):
    """The same λ-LMI through cvxpy (any installed SDP solver, e.g. SCS); (P, μ) or None unless optimal."""
    P = cp.Variable((4, 4), symmetric=True)
    nu = cp.Variable(nonneg=True)
    mu = cp.Variable()
    cons = [P >> 1e-6 * np.eye(4), lam + nu * wbar**2 <= 1 - mu]
    for J, b in zip(Js, bs, strict=True):
        Jb = np.column_stack([J, b])
        M = cp.bmat([[lam * P, np.zeros((4, 1))], [np.zeros((1, 4)), cp.reshape(nu, (1, 1), order="C")]])
        cons.append(Jb.T @ P @ Jb - M << 0)
    for c, bnd in cons_b:
        cons.append(cp.bmat([[P, np.asarray(c, float)[:, None]], [np.asarray(c, float)[None, :],
                                                                   np.array([[bnd**2]])]]) >> 0)
    prob = cp.Problem(cp.Maximize(mu), cons)
    prob.solve(solver=solver)
    if prob.status != "optimal" or mu.value is None:
        return None
    return (P.value + P.value.T) / 2, float(mu.value)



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
    pint = param_intervals(params, param_box)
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
                                 param_box=None, noise=None, n_samples: int = 10_000, budget: int | None = None
                                 ) -> LyapunovSelection:
    """Outer (1+1) random search over LQR weights (log-space around q0, r0) for the sampled loop.

    Objective: minimize the sampled invariance overshoot (:func:`sampled_invariance_score`);
    among candidates with overshoot < 1 prefer the larger volume of V(c).  The grid certificate
    (:func:`shieldkit.safety.certify.certify_discrete`) decides afterwards.
    """
    params = params_of(params)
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
    return LyapunovSelection(
        P=des.P, K=des.K, Q=np.exp(lq), R=float(np.exp(lr)), overshoot=float(sc[0]), frac=float(sc[1]),
        c_sampled=float(sc[2]) if sc[0] < 1 else 0.0, history=record,
        how=("seeded (1+1) random search over log LQR weights around SAMPLED_LOOP_Q/R; objective = sampled "
             "invariance overshoot of the greedy table under noise and parameter-box corners (necessary, not "
             "sufficient: the grid certificate decides)"),
    )

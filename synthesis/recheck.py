"""Independent numpy re-check of a sub-FOU LMI solution (no cvxpy here).

:func:`recheck_lmi` never trusts the solver.  It recomputes, from ``X`` and ``N`` alone
(plus ``M``, ``W`` when given), with ``Q_ij = A_i X + X A_i^T + B_i N_j + N_j^T B_i^T + 2 alpha X``:

1. **Blocks.**  Eigenvalues of ``X`` and of every LMI block of :mod:`.lmi` with the stated
   margin eps.  Strict blocks pass when ``lambda_min(X), lambda_min(Q+W+M) >= eps/2`` and
   ``lambda_max(S_l) <= -eps/2`` (half the margin is left for solver tolerance); the
   semidefinite ones (``W >= 0``, the input-bound block) pass when
   ``lambda_min >= -1e-8 * scale``; state bounds ``c^T X c <= b^2 (1 + 1e-6)``.
   Reported as the minimum eigenvalue margins.
2. **Random admissible memberships.**  Per sub-region, ``n_random`` vectors h with
   ``dl <= h <= du`` and ``sum h = 1``: half are vertices of that polytope (random
   greedy fill: start at dl, visit the coordinates in a random order, raise each to its
   upper bound until the mass 1 - sum dl is used — every vertex of a box-cut-by-a-
   hyperplane polytope arises this way), half are Dirichlet(1) mixtures of random
   vertices (interior points).  Since ``lambda_max(sum h Q)`` is convex in h, the vertices
   are the worst case.  Pass: ``lambda_max(sum_ij h_ij Q_ij) < 0`` for all samples.
3. **Pointwise memberships** (independent of the partition): premise values uniform in the
   region, model grades sampled the same way in ``[lower(z), upper(z)]`` with sum one
   (and the true grade at random parameters when the model provides ``grade``),
   controller grades at z; ``h = w (x) m``; pass when ``lambda_max < 0``.
4. **Closed-loop simulation** (when ``simulate`` is given): starts on the boundary of
   ``E = {x^T X^-1 x <= 1}`` and inside it; a trajectory passes when it never leaves E
   (``V <= 1 + v_tol``), V never rises above ``V(0) (1 + v_tol)`` and
   ``V(T) <= converge_ratio V(0)``.  Reported: fraction passing, worst ``max_t V/V(0)``.

``certified`` is True only when every check that ran passed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .ts_model import IT2TSModel, PiecewiseLinearMF, SubFOUBounds


@dataclass(frozen=True, eq=False)
class RecheckReport:
    certified: bool
    checks: dict  # name -> bool (only checks that ran)
    min_eig_X: float
    margin: float
    block_min_margin: float | None  # min_l,ij lambda_min(Q+W+M) - eps
    sum_max: float | None  # max_l lambda_max(S_l)  (must be <= -eps)
    w_min_eig: float | None
    input_min_eig: float | None
    state_bound_max_ratio: float | None  # max_k c^T X c / b^2
    random_worst: np.ndarray  # (tau+1,) worst lambda_max(sum h Q) per region
    random_worst_overall: float
    n_random_per_region: int
    pointwise_worst: float
    sim_fraction_pass: float | None = None
    sim_worst_v_ratio: float | None = None  # max over trajectories of max_t V(t)/V(0)
    sim_worst_final_ratio: float | None = None  # max of V(T)/V(0)
    sim_max_v: float | None = None  # max V over all trajectories (E is V <= 1)
    n_sim: int = 0
    messages: list = field(default_factory=list)

    def summary(self) -> dict:
        """JSON-safe summary (for manifests and benchmarks)."""
        out = {k: (float(v) if isinstance(v, (float, np.floating)) else v)
               for k, v in self.__dict__.items() if k not in ("random_worst", "messages", "checks")}
        out["random_worst"] = [float(v) for v in self.random_worst]
        out["checks"] = {k: bool(v) for k, v in self.checks.items()}
        out["messages"] = list(self.messages)
        return out


def q_blocks(model: IT2TSModel, X: np.ndarray, N: np.ndarray, decay: float) -> np.ndarray:
    """``Q[i, j] = A_i X + X A_i^T + B_i N_j + N_j^T B_i^T + 2 alpha X``, shape (p, c, n, n)."""
    AX = np.einsum("pab,bc->pac", model.A, X)  # (p, n, n)
    BN = np.einsum("pam,jmb->pjab", model.B, N)  # (p, c, n, n)
    Q = AX[:, None] + np.swapaxes(AX, -1, -2)[:, None] + BN + np.swapaxes(BN, -1, -2)
    return Q + 2.0 * decay * X


def sample_box_simplex(lo: np.ndarray, hi: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points of ``{lo <= h <= hi, sum h = 1}`` (half vertices, half vertex mixtures).

    ``lo``/``hi`` are (d,) or (n, d) (one box per sample).  Raises ValueError when the
    set is empty (``sum lo > 1`` or ``sum hi < 1``).
    """
    lo = np.broadcast_to(np.asarray(lo, float), (n,) + np.shape(lo)[-1:])
    hi = np.broadcast_to(np.asarray(hi, float), lo.shape)
    d = lo.shape[1]
    rest = 1.0 - lo.sum(axis=1)
    cap = hi - lo
    if np.any(rest < -1e-12) or np.any(cap.sum(axis=1) < rest - 1e-12):
        raise ValueError("empty membership polytope: sum(lower) > 1 or sum(upper) < 1")

    def vertices(k_per: int) -> np.ndarray:
        # (n, k_per, d) greedy-fill vertices
        perm = np.argsort(rng.random((n, k_per, d)), axis=-1)
        capp = np.take_along_axis(np.broadcast_to(cap[:, None], perm.shape), perm, axis=-1)
        before = np.cumsum(capp, axis=-1) - capp
        add = np.clip(rest[:, None, None] - before, 0.0, capp)
        out = np.empty_like(add)
        np.put_along_axis(out, perm, add, axis=-1)
        return lo[:, None] + out

    n_vert = n - n // 2
    k_mix = max(2, min(d, 4))
    V = vertices(k_mix)  # (n, k_mix, d)
    lam = rng.dirichlet(np.ones(k_mix), size=n)  # (n, k_mix)
    mix = np.einsum("nk,nkd->nd", lam, V)
    h = np.where((np.arange(n) < n_vert)[:, None], V[:, 0], mix)
    return np.clip(h, lo, hi)


def _lam_max(H: np.ndarray, Q: np.ndarray) -> np.ndarray:
    S = np.einsum("kd,dab->kab", H, Q.reshape((-1,) + Q.shape[-2:]))
    return np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, -1, -2)))[:, -1]


def recheck_lmi(
    model: IT2TSModel,
    controller: PiecewiseLinearMF,
    bounds: SubFOUBounds,
    X: np.ndarray,
    N: np.ndarray,
    decay: float = 0.0,
    margin: float = 1e-6,
    n_random: int = 1000,
    rng: np.random.Generator | int | None = 0,
    simulate: Callable | None = None,
    M: np.ndarray | None = None,
    W: np.ndarray | None = None,
    u_max: float | None = None,
    state_bounds: list | None = None,
    n_sim: int = 64,
    v_tol: float = 1e-3,
    converge_ratio: float = 0.5,
) -> RecheckReport:
    """Re-check an LMI solution with numpy only; see the module docstring for the checks.

    ``simulate(x0 (K, n), G (c, m, n), rng) -> (K, T + 1, n)`` trajectories (e.g.
    :func:`make_cartpole_simulator`).
    """
    rng = np.random.default_rng(rng)
    X = 0.5 * (np.asarray(X, float) + np.asarray(X, float).T)
    N = np.asarray(N, float)
    p, c, n = model.p, controller.c, model.n
    checks: dict[str, bool] = {}
    msgs: list[str] = []
    eps = float(margin)
    evX = np.linalg.eigvalsh(X)
    checks["X_positive"] = bool(evX[0] >= 0.5 * eps)
    if not checks["X_positive"]:
        msgs.append(f"lambda_min(X) = {evX[0]:.3e} < eps/2")
    Q = q_blocks(model, X, N, decay)  # (p, c, n, n)
    scale = max(1.0, float(np.abs(Q).max()), float(np.abs(X).max()))
    psd_tol = -1e-8 * scale

    block_min = sum_max = w_min = in_min = sb_ratio = None
    if M is not None and W is not None:
        M = np.asarray(M, float)
        W = np.asarray(W, float)
        T = Q[None] + W + M[:, None, None]  # (L, p, c, n, n)
        block_min = float(np.linalg.eigvalsh(0.5 * (T + np.swapaxes(T, -1, -2)))[..., 0].min() - eps)
        du, dl = bounds.delta_upper, bounds.delta_lower
        S = np.einsum("lij,lijab->lab", du, T) - np.einsum("lij,lijab->lab", dl, W) - M
        sum_max = float(np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, -1, -2)))[:, -1].max())
        w_min = float(np.linalg.eigvalsh(0.5 * (W + np.swapaxes(W, -1, -2)))[..., 0].min())
        checks["blocks_Q+W+M"] = block_min >= -0.5 * eps
        checks["blocks_sum"] = sum_max <= -0.5 * eps
        checks["W_psd"] = w_min >= psd_tol
        for k in ("blocks_Q+W+M", "blocks_sum", "W_psd"):
            if not checks[k]:
                msgs.append(f"LMI block check {k} failed")
    if u_max is not None:
        m = model.m
        mins = []
        for j in range(c):
            blk = np.block([[X, N[j].T], [N[j], u_max**2 * np.eye(m)]])
            mins.append(np.linalg.eigvalsh(blk)[0])
        in_min = float(min(mins))
        checks["input_bound"] = in_min >= psd_tol * max(1.0, u_max**2)
        if not checks["input_bound"]:
            msgs.append(f"input-bound block lambda_min = {in_min:.3e} < 0")
    if state_bounds:
        ratios = [float(cv @ X @ cv) / b**2 for cv, b in state_bounds]
        sb_ratio = max(ratios)
        checks["state_bounds"] = sb_ratio <= 1 + 1e-6
        if not checks["state_bounds"]:
            msgs.append(f"state bound violated: max c^T X c / b^2 = {sb_ratio:.6f}")

    # 2. random admissible membership vectors per sub-region
    worst = np.empty(bounds.tau + 1)
    for l in range(bounds.tau + 1):
        H = sample_box_simplex(bounds.delta_lower[l].ravel(), bounds.delta_upper[l].ravel(),
                               n_random, rng)
        worst[l] = _lam_max(H, Q).max()
    checks["random_memberships"] = bool(worst.max() < 0)
    if not checks["random_memberships"]:
        bad = [int(l) for l in np.nonzero(worst >= 0)[0]]
        msgs.append(f"sum h Q not negative definite for sampled memberships in region(s) {bad}")

    # 3. pointwise memberships from the model's own grades (partition-independent)
    qpos = model.premise_index.index(controller.premise) if controller.premise in model.premise_index else 0
    pb = model.premise_bounds
    z = rng.uniform(pb[:, 0], pb[:, 1], size=(n_random, pb.shape[0]))
    wl, wu = np.asarray(model.lower(z)), np.asarray(model.upper(z))
    w = sample_box_simplex(wl, wu, n_random, rng)
    if model.grade is not None and model.uncertain is not None:
        half = n_random // 2
        par = rng.uniform(model.uncertain[1], model.uncertain[2], size=half)
        w[:half] = model.grade(z[:half, qpos], par)
    ml, mu = controller.lower_at(z[:, qpos]), controller.upper_at(z[:, qpos])
    mm = sample_box_simplex(ml, mu, n_random, rng)
    H = (w[:, :, None] * mm[:, None, :]).reshape(n_random, p * c)
    pw = float(_lam_max(H, Q).max())
    checks["pointwise_memberships"] = pw < 0
    if not checks["pointwise_memberships"]:
        msgs.append(f"sum h Q not negative definite at sampled states (lambda_max = {pw:.3e})")

    rep = dict(min_eig_X=float(evX[0]), margin=eps, block_min_margin=block_min, sum_max=sum_max,
               w_min_eig=w_min, input_min_eig=in_min, state_bound_max_ratio=sb_ratio,
               random_worst=worst, random_worst_overall=float(worst.max()),
               n_random_per_region=int(n_random), pointwise_worst=pw)

    # 4. closed-loop simulation from E
    if simulate is not None and checks["X_positive"]:
        L = np.linalg.cholesky(X)
        y = rng.standard_normal((n_sim, n))
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        r = np.ones(n_sim)
        r[n_sim // 2:] = rng.uniform(0.2, 1.0, size=n_sim - n_sim // 2)
        x0 = (y * r[:, None]) @ L.T  # x0^T X^-1 x0 = r^2
        P = np.linalg.inv(X)
        G = np.einsum("jmn,nk->jmk", N, P)
        traj = np.asarray(simulate(x0, G, rng), float)
        V = np.einsum("kti,ij,ktj->kt", traj, P, traj)
        V0 = V[:, :1]
        ok_finite = np.all(np.isfinite(V), axis=1)
        Vs = np.where(np.isfinite(V), V, np.inf)
        inside = Vs.max(axis=1) <= 1.0 + v_tol
        ratio = Vs.max(axis=1) / V0[:, 0]
        final = Vs[:, -1] / V0[:, 0]
        passed = ok_finite & inside & (ratio <= 1 + v_tol) & (final <= converge_ratio)
        frac = float(passed.mean())
        checks["simulation"] = bool(frac == 1.0)
        if not checks["simulation"]:
            msgs.append(f"closed-loop simulation: {int((~passed).sum())}/{n_sim} trajectories failed "
                        f"(worst V ratio {ratio.max():.4f}, worst final ratio {final.max():.4f})")
        rep.update(sim_fraction_pass=frac, sim_worst_v_ratio=float(ratio.max()),
                   sim_worst_final_ratio=float(final.max()), sim_max_v=float(Vs.max()), n_sim=int(n_sim))
    return RecheckReport(certified=all(checks.values()), checks=checks, messages=msgs, **rep)


def make_cartpole_simulator(
    model: IT2TSModel,
    controller: PiecewiseLinearMF,
    params=None,
    dt: float = 0.005,
    horizon: float = 6.0,
    masspole_interval: tuple[float, float] | None = None,
) -> Callable:
    """Closed-loop simulator of the nonlinear cart-pole under the blended IT2 law.

    Continuous force ``u = sum_j m_j(theta) G_j x`` (no clipping: the LMI input bound keeps
    ``|u| <= u_max`` on E), explicit Euler steps of ``plant.step`` with step ``dt``, the
    pole mass of each trajectory drawn uniformly from the model's interval.
    """
    from .plant import NOMINAL, CartPoleParams, step

    base = CartPoleParams(**model.meta["params"]) if params is None and "params" in model.meta else (params or NOMINAL)
    prm = base.with_(tau=dt)
    if masspole_interval is None:
        masspole_interval = (model.uncertain[1], model.uncertain[2]) if model.uncertain else (base.masspole,) * 2
    n_steps = int(round(horizon / dt))

    def simulate(x0: np.ndarray, G: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = np.array(x0, float)
        mp = rng.uniform(masspole_interval[0], masspole_interval[1], size=x.shape[0])
        out = np.empty((x.shape[0], n_steps + 1, x.shape[1]))
        out[:, 0] = x
        for k in range(n_steps):
            u = controller.control(x, G)[:, 0]
            x = step(x, u, prm, masspole=mp)
            out[:, k + 1] = x
        return out

    return simulate

r"""P for the sampled two-action loop of the backup-plan certificate (a design step, not a proof).

:data:`PLAN_P` is the stored result of :func:`select_plan_lyapunov` used by the default
config (``lyapunov.source = "plan-fixed"``); :data:`PLAN_P_WIDE` trades the k-step decrease for
a larger sliding set (``"plan-wide"``); ``"plan-search"`` runs the search.  The plan
certificate (:mod:`shieldkit.safety.plans`) decides.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.optimize import minimize

from shieldkit.synthesis.ellipsoid import cartpole_state_bounds
from shieldkit.synthesis.plant import step
from shieldkit.synthesis.validate import check_noise, check_P, param_intervals, params_of

#: P for the ±10 N CartPole-v1 loop (pole mass 0.08–0.12, δ = (0, 0, 0.01, 0.01)), found offline
#: by a Nelder–Mead search of the kind :func:`select_plan_lyapunov` runs (Cholesky factor of P
#: started at the sampled-loop LQR P, 6000 boundary samples, 3 restarts judged on 50 000 fresh
#: samples; pointwise worst one-step ratio 1.008 on fresh samples).  Like
#: ``SAMPLED_LOOP_Q/R`` it is a design choice, not a result: the grid certificate decides
#: (with it: 20⁴ cells, plans of ≤ 7 steps, c = 0.8 × the constraint level, every needed
#: cell certified).  ``lyapunov.source = "plan-search"`` runs the search instead.
PLAN_P = np.array([
    [9.550644104312516, 5.202062664852535, 13.804626745486035, 3.784881527538948],
    [5.202062664852535, 4.400930994550018, 11.541909397385025, 3.315262039243934],
    [13.804626745486035, 11.541909397385025, 40.78513616567625, 9.243904415057797],
    [3.784881527538948, 3.315262039243934, 9.243904415057797, 2.6322268146542545],
])
PLAN_P.setflags(write=False)

#: A wider P for the x-sliding plan set (``lyapunov.source = "plan-wide"``), found by
#: ``python -m bench.plan_union --alone --members 1 --iters 800 --certify`` (seed 1: 800
#: random-search proposals over the Cholesky factor from PLAN_P, maximizing the Monte Carlo
#: volume of the sliding set inside R with a pointwise plan screen < 0.85 on 600 boundary states;
#: 0.924 on 3 000 fresh ones).  Measured with the default config otherwise: c_n = 0.4226 (0.8 ×
#: c_box), 84 792 needed cells, 0 failing (GP band on; robust: 84 802, 0 failing); the sliding
#: set is 8.66 % of R against PLAN_P's 6.49 % (11.26 % at 0.95 × c_box with plans of ≤ 10 steps,
#: configs/cartpole_wide.toml).  The price: no k-step decrease at ε ≥ 0.01 (c_0 = c_n; 0.90 c_n
#: at ε = 0), where PLAN_P certifies c_0 = 0.892 c_n at ε = 0.02.  A design choice; the
#: certificate decides.
PLAN_P_WIDE = np.array([
    [11.300642720145984, 5.6715781434024315, 17.150501439529304, 4.2683629422268075],
    [5.6715781434024315, 4.49333443227885, 11.525926725602393, 3.493517694542998],
    [17.150501439529304, 11.525926725602393, 45.894781573750585, 9.510884327751139],
    [4.2683629422268075, 3.493517694542998, 9.510884327751139, 2.874641091182516],
])
PLAN_P_WIDE.setflags(write=False)

#: the stored P of each ``lyapunov.source`` that names one
STORED_P = {"plan-fixed": PLAN_P, "plan-wide": PLAN_P_WIDE}


def _quad(P, x):
    return np.einsum("...i,ij,...j->...", x, P, x)


def _chol_P(p, S):
    L = np.zeros((4, 4))
    L[np.tril_indices(4)] = p
    L[np.diag_indices(4)] = np.exp(np.diag(L))
    return S @ L @ L.T @ S


def select_plan_lyapunov(P0, forces=(-10.0, 10.0), plant=None, param_box=None, noise=None,
                         n_samples: int = 6000, seed: int = 0, maxiter: int = 3000, restarts: int = 3,
                         ) -> tuple[np.ndarray, dict]:
    """Reshape P for the sampled two-action loop by a seeded Nelder–Mead search (not a certificate).

    P = S L Lᵀ S (L lower triangular, log diagonal; S = diag of the state scales) starts from
    ``P0``.  Objective: a soft maximum over states sampled near the boundary of
    V(c_cap(P)) of min_a max over {noise box corners and center} × {parameter-box corners} of
    V(x⁺)/c — the pointwise one-step invariance the grid certificate needs most of the time
    (plans take the rest).  Returns (P, record); the grid certificate decides.
    """
    params = params_of(plant)
    noise = check_noise(noise, 4)
    forces = np.asarray(forces, float)
    scale = np.diag(1.0 / np.array([params.x_threshold, 1.5, params.theta_threshold, 1.5]))
    Si = np.linalg.inv(scale)
    L0 = np.linalg.cholesky(Si @ check_P(P0, 4) @ Si)
    L0[np.diag_indices(4)] = np.log(np.diag(L0))
    p0 = L0[np.tril_indices(4)]
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n_samples, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u *= rng.random((n_samples, 1)) ** 0.05
    offs = np.array(list(itertools.product(*[(-1.0, 0.0, 1.0) if d > 0 else (0.0,) for d in noise])))
    corners = list(itertools.product(*[np.unique(r) for r in param_intervals(params, param_box)]))
    sb = cartpole_state_bounds(params)

    def ratios(p):
        P = _chol_P(p, scale)
        Pinv = np.linalg.inv(P)
        c = min((b - noise[i]) ** 2 / Pinv[i, i] for i, b in sb.items())
        m = np.sqrt(c) * np.linalg.solve(np.linalg.cholesky(P).T, u.T).T
        X = m[:, None, :] + offs[None] * noise
        inS = _quad(P, X) <= c
        best = np.full(X.shape[0], np.inf)
        for f in forces:
            w = np.full(X.shape[:2], -np.inf)
            for mp, ln, mc, gn in corners:
                w = np.maximum(w, _quad(P, step(X, f * gn, params, masspole=mp, length=ln, masscart=mc)))
            best = np.minimum(best, np.where(inS, w, -np.inf).max(1))
        return best / c

    def obj(p):
        r = ratios(p)
        return float(np.log(np.mean(np.exp(200 * (r - 1)))) / 200 + 1)

    # restarts from the best point so far, perturbed; the winner is judged on fresh samples
    # (the fit samples overfit: the soft max sits on them)
    fresh = np.random.default_rng(seed + 1)
    u_fit = u
    u = fresh.normal(size=(8 * n_samples, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u *= fresh.random((8 * n_samples, 1)) ** 0.05
    u_fresh = u
    u = u_fresh
    best_p, best_fresh = p0, float(ratios(p0).max())  # the start is a candidate too
    start_fresh = best_fresh
    iters = 0
    for r in range(max(1, int(restarts))):
        start = best_p + (rng.normal(0, 0.05, p0.size) if r else 0.0)
        u = u_fit
        res = minimize(obj, start, method="Nelder-Mead",
                       options={"maxiter": int(maxiter), "xatol": 1e-5, "fatol": 1e-7})
        iters += int(res.nit)
        u = u_fresh
        f = float(ratios(res.x).max())
        if f < best_fresh:
            best_p, best_fresh = res.x, f
    u = u_fresh
    P = _chol_P(best_p, scale)
    P = (P + P.T) / 2
    record = {"how": "seeded Nelder-Mead over a Cholesky factor of P, pointwise one-step worst case (noise box, "
                     "parameter corners) near the boundary of the largest in-constraint level; restarts judged "
                     "on fresh samples",
              "start_worst_ratio_fresh": start_fresh, "worst_ratio_fresh": best_fresh,
              "n_samples": int(n_samples), "seed": int(seed), "iterations": iters, "restarts": int(restarts)}
    return P, record

"""Falsification: an adversarial search against the unshielded policy and against the shield.

The search variables are the start (anywhere in V(c_n): the certificate's claim covers
it), the pole mass (inside the certified box) and a piecewise-constant noise sequence
inside ±δ (``n_segments`` pieces over the first ``segment`` · n_segments steps, the last
piece held).  The objective, maximized with ``scipy.optimize.differential_evolution``
(``vectorized=True``: a whole population is one batched :func:`simulate` run), is

    score = max_t max(|x_t|/2.4, |θ_t|/θ_thr)          (≤ 1: never terminated)
          + (1 − t_term/H)  if the episode terminated (earlier is worse),

so a score > 1 is a counterexample.  Against the shield the same search drives the real
``ShieldFilter.filter_batch``; the plan-table certificate says no score can exceed 1.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.optimize import differential_evolution

from shieldkit.safety.shield import ShieldFilter
from shieldkit.verify.robustness import simulate
from shieldkit.verify.schema import WorstCaseModel as WorstCase


def _decode(z, art, n_seg):
    """z (M, D) in [−1, 1] → starts (M, 4), masspole (M,), noise (M, n_seg, 4)."""
    d = art.state_dim
    v = z[:, :d]
    nrm = np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1.0)
    y = math.sqrt(art.c_n) * v / nrm * (1 - 1e-9)  # in the ball V ≤ c_n of grid coordinates
    T = np.eye(d) if art.transform is None else np.asarray(art.transform)
    starts = np.linalg.solve(T, y.T).T
    lo, hi = art.manifest.uncertainty.get("masspole", (0.1, 0.1))
    mp = lo + (z[:, d] + 1) / 2 * (hi - lo)
    noise = z[:, d + 1:].reshape(len(z), n_seg, d) * art.noise_bound
    return starts, mp, noise


def falsify_policy(policy, art, *, shielded: bool, seed: int = 0, horizon: int = 500, n_segments: int = 10,
                   segment: int = 20, popsize: int = 8, maxiter: int = 15) -> WorstCase:
    """Search the worst case (module docstring); returns the best one found."""
    t0 = time.perf_counter()
    d = art.state_dim
    D = d + 1 + n_segments * d
    shield = ShieldFilter(art) if shielded else None
    length = 0.5
    count = [0]
    best: dict = {}

    def score_pop(zT):
        z = np.clip(np.atleast_2d(zT.T), -1, 1)  # scipy passes (D, M)
        starts, mp, noise = _decode(z, art, n_segments)

        def noise_at(t):
            return noise[:, min(t // segment, n_segments - 1)]

        ep = simulate(policy, art, starts, mp, np.full(len(z), length), noise_at, shield=shield, horizon=horizon)
        s = ep.max_limit_ratio + np.where(ep.terminated, 1.0 - ep.length / horizon, 0.0)
        count[0] += len(z)
        i = int(np.argmax(s))
        if not best or s[i] > best["score"]:
            best.update(score=float(s[i]), terminated=bool(ep.terminated[i]), length=int(ep.length[i]),
                        vmax=float(ep.max_v_ratio[i]), start=starts[i].tolist(), mp=float(mp[i]),
                        noise=noise[i].tolist())
        return -s

    differential_evolution(score_pop, [(-1.0, 1.0)] * D, vectorized=True, updating="deferred",
                           popsize=popsize, maxiter=maxiter, seed=seed, polish=False, tol=0.0)
    return WorstCase(target="shielded" if shielded else "unshielded", score=best["score"],
                     terminated=best["terminated"], length=best["length"], max_v_ratio=best["vmax"],
                     start=best["start"], masspole=best["mp"], noise_segments=best["noise"], segment=segment,
                     length_m=length, evaluations=count[0], seconds=time.perf_counter() - t0)

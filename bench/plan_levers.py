"""Which lever would grow the x-sliding plan set (issue 13)?  A pointwise study, not a certificate.

    .venv/bin/python -m bench.plan_levers            # PLAN_P at levels 0.8 / 0.9 / 1.0 x c_cap, H 7 / 9, δ on / off
    .venv/bin/python -m bench.plan_levers --quick    # 400 samples per row
    .venv/bin/python -m bench.plan_levers --samples 3000 --out-name plan_levers_3000

Why.  The shipped set S = ∪_{|s| ≤ s_max} V(c_n) + s·e₁ has volume 2·s_max·vol(shadow) + vol(V(c_n)),
the shadow being V(c_n)'s (ẋ, θ, θ̇) projection.  With s_max = 2.0 it is 6.49 % of the reference
box R; the level c_n = 0.8 c_cap is what the plan certificate accepts (c_cap: V(c) touches
|θ| = θ_max or |x| = 2.4 − s_max).  Before spending certificate runs (minutes each), this asks
pointwise what each lever could give: for states m sampled near the boundary of V(c), the best
open-loop ±F plan of ≤ H steps (every sequence is enumerated) is scored by its worst
V(x_k)/c over the noise corners of m (θ, θ̇ ± δ and the centre) and the pole-mass corners, with
|θ_j| ≤ θ_max and |x_j| ≤ 2.4 − s_max along the plan.  The certificate needs that ratio below 1
for *every* state, with the enclosure widths on top; a ratio > 1 here means the level cannot
certify, < 1 only that it might.

Writes ``bench/results/plan_levers.json``: per row the level, H, noise, the swept fraction of R
the level would give, and the worst / 99th-percentile ratio over the samples.
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from bench.common import write_result
from shieldkit.synthesis.ellipsoid import constraint_level
from shieldkit.synthesis.plan_lyapunov import PLAN_P
from shieldkit.synthesis.plant import NOMINAL, step

#: the reference box R of issue 13 in (x, ẋ, θ, θ̇): half widths
R_HALF = np.array([2.4, 2.0, 0.2095, 2.0])


def swept_fraction(P: np.ndarray, c: float, s_max: float) -> float:
    """vol(∪_{|s| ≤ s_max} V(c) + s·e₁) / vol(R) = (2 s_max vol(shadow) + vol(V(c))) / vol(R)."""
    Pinv = np.linalg.inv(P)
    shadow = 4.0 / 3.0 * np.pi * np.sqrt(np.linalg.det(c * Pinv[1:, 1:]))
    ellipsoid = np.pi**2 / 2.0 * c**2 / np.sqrt(np.linalg.det(P))
    return float((2.0 * s_max * shadow + ellipsoid) / np.prod(2 * R_HALF))


def best_plan_ratio(P, c, m, horizon, noise, masses, x_bound, params=NOMINAL) -> np.ndarray:
    """(n,) min over ±F plans of ≤ ``horizon`` steps of max over the true states of V(x_k)/c.

    m: (n, 4) measured states.  True states: m + every corner/centre of the (θ, θ̇) noise box,
    at every pole mass in ``masses``.  A plan counts only while every true state keeps
    |θ| ≤ θ_max and |x| ≤ ``x_bound``; inf where no plan does.  The plan tree is expanded
    breadth first (2 + 4 + … + 2^H nodes), each node one batched Gymnasium-equivalent step.
    """
    offs = np.array(list(itertools.product((0.0,), (0.0,), (-1.0, 0.0, 1.0), (-1.0, 0.0, 1.0)))) * noise
    n, k = m.shape[0], offs.shape[0]
    layer = np.broadcast_to((m[:, None, :] + offs[None])[:, :, None, :], (n, k, len(masses), 4))[None]
    mp = np.broadcast_to(np.asarray(masses, float)[None, None, :], (n, k, len(masses)))
    alive = np.ones((1, n), bool)
    best = np.full(n, np.inf)
    for _ in range(horizon):
        layer = np.concatenate([step(layer, f, params, masspole=mp) for f in (-params.force_mag, params.force_mag)])
        alive = np.concatenate([alive, alive])
        alive &= ((np.abs(layer[..., 2]) <= params.theta_threshold) & (np.abs(layer[..., 0]) <= x_bound)).all(axis=(2, 3))
        ratio = np.einsum("...i,ij,...j->...", layer, P, layer).max(axis=(2, 3)) / c
        best = np.minimum(best, np.where(alive, ratio, np.inf).min(0))
    return best


def boundary_samples(P, c, n, rng) -> np.ndarray:
    """(n, 4) states of V(c), concentrated near its boundary (radius u^0.05 in Cholesky coordinates)."""
    u = rng.normal(size=(n, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u *= rng.random((n, 1)) ** 0.05
    return np.sqrt(c) * np.linalg.solve(np.linalg.cholesky(P).T, u.T).T


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="400 samples per row")
    ap.add_argument("--samples", type=int, default=1500, help="boundary samples per row")
    ap.add_argument("--s-max", type=float, default=2.0, help="the sliding range s_max in m")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-name", default=None, help="results file stem (default plan_levers)")
    a = ap.parse_args(argv)
    n = 400 if a.quick else a.samples
    params = NOMINAL
    x_bound = params.x_threshold - a.s_max
    c_cap = constraint_level(PLAN_P, {0: x_bound, 2: params.theta_threshold})
    rows = []
    for level, horizon, dtheta in [(0.8, 7, 0.01), (0.9, 7, 0.01), (1.0, 7, 0.01), (1.0, 7, 0.0),
                                   (1.0, 9, 0.01)]:
        rng = np.random.default_rng(a.seed)
        c = level * c_cap
        t0 = time.perf_counter()
        r = best_plan_ratio(PLAN_P, c, boundary_samples(PLAN_P, c, n, rng), horizon,
                            np.array([0.0, 0.0, dtheta, dtheta]), (0.08, 0.12), x_bound, params)
        rows.append({"level": level, "c": c, "horizon": horizon, "noise_theta": dtheta,
                     "swept_fraction_of_R": swept_fraction(PLAN_P, c, a.s_max), "worst_ratio": float(r.max()),
                     "q99_ratio": float(np.quantile(r, 0.99)), "n_samples": n,
                     "seconds": time.perf_counter() - t0})
        print(f"level {level:.2f} x c_cap, H {horizon}, dθ {dtheta:g}: S would be "
              f"{100 * rows[-1]['swept_fraction_of_R']:.2f} % of R; worst ratio {r.max():.3f}")
    write_result(a.out_name or ("plan_levers_quick" if a.quick else "plan_levers"),
                 {"P": "synthesis.plan_lyapunov.PLAN_P", "c_cap": c_cap, "s_max": a.s_max, "rows": rows})


if __name__ == "__main__":
    main()

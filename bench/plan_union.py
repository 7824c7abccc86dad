"""Would a union of x-sliding plan ellipsoids with different P grow the set (issue 13)?  A lever study.

    .venv/bin/python -m bench.plan_union                      # 3 members, pointwise screen 0.85
    .venv/bin/python -m bench.plan_union --certify            # and the real (robust) plan certificate per member
    .venv/bin/python -m bench.plan_union --members 2 --iters 60 --out-name plan_union_quick

Why.  A union of controlled-invariant sets is controlled invariant for a shield that remembers
which member it is in and switches member only when the whole box of true states consistent
with x̂ is proven inside the other one (the rule the x-shift switch already follows,
docs/soundness.md §5).  Each member E_i(s) = V_i(c_i) + s·e₁ would carry its own plan
certificate.  Before building that shield, this measures what the union could give: starting
from the shipped PLAN_P at 0.8 × its constraint level, each new member is a seeded random
search over a Cholesky factor of P (``synthesis.plan_lyapunov._chol_P``) that maximizes the
Monte Carlo volume of the union of the sliding sets inside R, accepting only P whose pointwise
plan score (``bench.plan_levers.best_plan_ratio``: best ±F plan of ≤ 7 steps over the noise
corners and both pole-mass ends, from 600 states near the boundary) is below ``--screen``.
``--certify`` then runs the real robust plan certificate (20⁴ cells, H = 7, level 0.8, 7 split
rounds, s_max = 2.0) on each member: the pointwise screen is only a necessary condition.

Writes ``bench/results/plan_union.json``: per member its P, the union fraction of R after it,
the pointwise worst ratio on 3 000 fresh samples, and (with --certify) needed / failing cells
and time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench.common import write_result
from bench.plan_levers import R_HALF, best_plan_ratio, boundary_samples
from shieldkit.synthesis.ellipsoid import constraint_level
from shieldkit.synthesis.plan_lyapunov import PLAN_P, _chol_P
from shieldkit.synthesis.plant import NOMINAL

NOISE = np.array([0.0, 0.0, 0.01, 0.01])
MASSES = (0.08, 0.12)
#: the state scales of plan_lyapunov's Cholesky parameterization (x, ẋ, θ, θ̇)
SCALE = np.diag(1.0 / np.array([NOMINAL.x_threshold, 1.5, NOMINAL.theta_threshold, 1.5]))


def cholesky_params(P: np.ndarray) -> np.ndarray:
    """The inverse of ``_chol_P(·, SCALE)``: the lower triangle of L with log diagonal, (10,)."""
    Si = np.linalg.inv(SCALE)
    L = np.linalg.cholesky(Si @ P @ Si)
    L[np.diag_indices(4)] = np.log(np.diag(L))
    return L[np.tril_indices(4)]


class UnionVolume:
    """Monte Carlo vol(∪_i ∪_{|s|≤s_max} V_i(c_i) + s·e₁ ∩ R) / vol(R), the ends left out.

    The sliding set of one member is shadow_i × [−s_max, s_max] up to its two end caps, the
    shadow being V_i(c_i)'s (ẋ, θ, θ̇) projection {y : yᵀ (P⁻¹)_{rr}⁻¹ y ≤ c}; the union's
    volume is 2 s_max · vol(∪ shadows ∩ R's (ẋ, θ, θ̇) box), sampled uniformly there.
    """

    def __init__(self, s_max: float, n: int = 400_000, seed: int = 7):
        half = R_HALF[1:]
        self.y = (np.random.default_rng(seed).random((n, 3)) * 2 - 1) * half
        self.scale = 2.0 * s_max * float(np.prod(2 * half)) / float(np.prod(2 * R_HALF))

    def members(self, P: np.ndarray, c: float) -> np.ndarray:
        W = np.linalg.inv(np.linalg.inv(P)[1:, 1:])
        return np.einsum("ni,ij,nj->n", self.y, W, self.y) <= c

    def fraction(self, covered: np.ndarray) -> float:
        return float(covered.mean() * self.scale)


def screen(P, c, n, seed, x_bound) -> float:
    """Worst pointwise plan ratio (bench.plan_levers) over ``n`` states near V(c)'s boundary."""
    m = boundary_samples(P, c, n, np.random.default_rng(seed))
    return float(best_plan_ratio(P, c, m, 7, NOISE, MASSES, x_bound, NOMINAL).max())


def certify_member(P, level: float, s_max: float) -> dict:
    """The real robust plan certificate at ``level`` × c_cap, as the default config runs it."""
    from shieldkit.config import parse_config
    from shieldkit.offline import param_box, plant_params
    from shieldkit.safety.plans import certify_backup_plans

    cfg = parse_config({"gp": {"enabled": False}})
    t0 = time.perf_counter()
    res = certify_backup_plans(np.array(P), cells=cfg.certify.plan_cells, forces=(-10.0, 10.0),
                               plant=plant_params(cfg), param_box=param_box(cfg),
                               noise=np.array(cfg.uncertainty.noise), horizon=7, level_fractions=(level,),
                               max_split=cfg.certify.plan_split, x_shift_max=s_max, reset_box=0.0, n_workers=2)
    return {"certified": bool(res.certified), "n_needed": int(res.n_needed), "n_failing": int(res.n_failed),
            "seconds": time.perf_counter() - t0,
            "failures": [[list(map(float, s)), float(m)] for s, m in res.failures[:5]]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=3, help="members added to PLAN_P")
    ap.add_argument("--iters", type=int, default=300, help="random-search proposals per member")
    ap.add_argument("--sigma", type=float, default=0.12, help="proposal step in the Cholesky parameters")
    ap.add_argument("--screen", type=float, default=0.85, help="accept only a pointwise worst ratio below this")
    ap.add_argument("--level", type=float, default=0.8, help="each member's level, x its constraint level")
    ap.add_argument("--s-max", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--certify", action="store_true", help="run the real robust plan certificate per member")
    ap.add_argument("--alone", action="store_true",
                    help="judge each proposal on its own sliding set, not on the union (a single better P)")
    ap.add_argument("--start", default=None,
                    help="a bench/results/*.json of this script: start the search from its last member's P")
    ap.add_argument("--out-name", default="plan_union")
    a = ap.parse_args(argv)
    x_bound = NOMINAL.x_threshold - a.s_max

    def level(P):
        return a.level * constraint_level(P, {0: x_bound, 2: NOMINAL.theta_threshold})

    vol = UnionVolume(a.s_max)
    rng = np.random.default_rng(a.seed)
    covered = vol.members(PLAN_P, level(PLAN_P))
    rows = [{"member": 0, "P": PLAN_P.tolist(), "c": level(PLAN_P), "union_fraction_of_R": vol.fraction(covered),
             "worst_ratio_fresh": screen(PLAN_P, level(PLAN_P), 3000, 5, x_bound)}]
    print(f"PLAN_P alone: {100 * rows[0]['union_fraction_of_R']:.2f} % of R (end caps left out)", flush=True)
    P_start = np.array(PLAN_P)
    if a.start:
        import json

        try:
            with open(a.start) as fh:
                P_start = np.array(json.load(fh)["results"]["rows"][-1]["P"], float).reshape(4, 4)
            cholesky_params(P_start)
        except (OSError, ValueError, KeyError, IndexError, TypeError, np.linalg.LinAlgError) as err:
            raise SystemExit(f"--start {a.start}: not a plan_union result with an SPD 4x4 P in its last row ({err})") from None
    p0 = cholesky_params(P_start)
    for k in range(1, a.members + 1):
        t0 = time.perf_counter()
        base = np.zeros_like(covered) if a.alone else covered
        start = base | vol.members(P_start, level(P_start)) if a.alone else base
        best_p, best_f = p0, vol.fraction(start)
        start_f = best_f
        for _ in range(a.iters):
            q = best_p + rng.normal(0.0, a.sigma, p0.size)
            P = _chol_P(q, SCALE)
            f = vol.fraction(base | vol.members(P, level(P)))
            if f > best_f + 1e-4 and screen(P, level(P), 600, 0, x_bound) < a.screen:
                best_p, best_f = q, f
        if best_f <= start_f + 1e-4:
            print(f"member {k}: no proposal adds volume", flush=True)
            break
        P = _chol_P(best_p, SCALE)
        covered |= vol.members(P, level(P))
        row = {"member": k, "P": P.tolist(), "c": level(P), "union_fraction_of_R": vol.fraction(covered),
               "own_fraction_of_R": vol.fraction(vol.members(P, level(P))),
               "worst_ratio_fresh": screen(P, level(P), 3000, 5, x_bound), "search_seconds": time.perf_counter() - t0}
        print(f"member {k}: union {100 * row['union_fraction_of_R']:.2f} % of R, alone "
              f"{100 * row['own_fraction_of_R']:.2f} %, fresh pointwise worst {row['worst_ratio_fresh']:.3f}",
              flush=True)
        if a.certify:
            row["certificate"] = certify_member(P, a.level, a.s_max)
            print(f"  certificate: {row['certificate']['n_failing']} of {row['certificate']['n_needed']} needed "
                  f"cells failing ({row['certificate']['seconds']:.0f} s)", flush=True)
        rows.append(row)
    write_result(a.out_name, {"s_max": a.s_max, "level": a.level, "screen": a.screen, "sigma": a.sigma,
                              "iters": a.iters, "seed": a.seed, "alone": a.alone, "start": a.start, "rows": rows})


if __name__ == "__main__":
    main()

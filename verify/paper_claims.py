"""The seed paper's claims, each checked by a measurement (DESIGN §14 and the experiment).

:func:`paper_claims` returns rows ``{"claim", "paper", "measured", "verdict"}`` with verdict
"reproduced", "not reproduced" or "not decided" (our budget cannot settle it). Facts about
the plant and the paper's gain are measured here (Gymnasium, python-control); learning
claims come from the experiment's Table 4 numbers.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

PAPER_K = np.array([0.1000, 0.4583, 1.9925, 0.3549])


def _episode_lengths(act, n: int = 20, seed: int = 0) -> np.ndarray:
    from shieldkit.agents.evaluation import evaluate_greedy

    return np.asarray(evaluate_greedy(act, n_episodes=n, seed=seed).lengths)


def sign_check(n: int = 20) -> dict:
    """The teacher as built (push +x when the pole leans toward +x) against the paper's
    Table 1 taken literally on Gymnasium (the same rules with the push inverted)."""
    from shieldkit.synthesis.teacher import FuzzyTeacher

    t = FuzzyTeacher()
    ours = _episode_lengths(lambda o: t.act(o.astype(float)), n)
    paper = _episode_lengths(lambda o: 1 - np.asarray(t.act(o.astype(float))), n)
    return {"ours_mean_length": float(ours.mean()), "paper_sign_mean_length": float(paper.mean()),
            "action_at_theta_plus": int(t.act(np.array([0.0, 0.0, 0.1, 0.0])))}


def lqr_check() -> dict:
    """python-control's LQR gain for the paper's Q, R on the linearized plant, and the
    closed-loop eigenvalues of the paper's printed gain under both sign conventions."""
    from shieldkit.synthesis.lqr import PAPER_Q, PAPER_R, lqr_design
    from shieldkit.synthesis.plant import linearize_upright

    A, B = linearize_upright()
    lq = lqr_design(A, B, PAPER_Q, PAPER_R)
    eig_plus = np.linalg.eigvals(A + B @ PAPER_K[None, :])
    eig_minus = np.linalg.eigvals(A - B @ PAPER_K[None, :])
    # python-control's own convention u = -K x (lqr_design stores K for u = +K x)
    return {"K_lqr": [float(-v) for v in lq.K.ravel()],
            "max_real_pole_paper_K": float(min(eig_plus.real.max(), eig_minus.real.max())),
            "lqr_stable": lq.stable}


def shaping_check() -> float:
    """Eq. 14 summed over a perfect 500-step episode (the state at rest, success bonus paid)."""
    from shieldkit.agents.shaping import ShapingConfig, shape

    cfg, s = ShapingConfig(), np.zeros(4)
    return float(sum(shape(cfg, s, s, 1.0, False, t == 500, t) for t in range(1, 501)))


def paper_claims(t4: dict, t3: dict, stats_train, art_meta: dict | None) -> list[dict]:
    """Claim rows from measured facts and the experiment's numbers (``t4``/``t3`` = the
    per-row numbers of :func:`~shieldkit.verify.experiment_tables.table4` / ``table3``)."""
    rows = []
    sg = sign_check()
    rows.append({"claim": "Table 1 push direction (\"Left → Push Right\")",
                 "paper": "θ < 0 → push right",
                 "measured": f"Gymnasium: θ > 0 leans toward +x; the rules as printed keep the pole up "
                             f"{sg['paper_sign_mean_length']:.0f} steps on average, the sign-corrected "
                             f"teacher {sg['ours_mean_length']:.0f} (20 episodes)",
                 "verdict": "not reproduced (sign inverted)"})
    lq = lqr_check()
    rows.append({"claim": "LQR gain K_opt for Q = diag(0.01, 0.01, 1, 0.1), R = 1e-4",
                 "paper": "[0.1000, 0.4583, 1.9925, 0.3549], \"max eigenvalue 0.0732 … asymptotically stable\"",
                 "measured": "python-control: K = [" + ", ".join(f"{v:.1f}" for v in lq["K_lqr"]) + "] (u = −Kx); the "
                             f"paper's K leaves a closed-loop pole at Re = {lq['max_real_pole_paper_K']:+.2f} "
                             "(unstable either sign); a positive eigenvalue is instability in continuous time",
                 "verdict": "not reproduced"})
    env = gym.make("CartPole-v1")
    thr, obs_hi = float(env.unwrapped.theta_threshold_radians), float(env.observation_space.high[2])
    env.close()
    rows.append({"claim": "termination angle", "paper": "|θ| > 0.418 rad",
                 "measured": f"CartPole-v1 terminates at |θ| > {thr:.4f} rad; {obs_hi:.3f} is the observation bound",
                 "verdict": "not reproduced"})
    perfect = shaping_check()
    hy = t4.get("hybrid-d3qn")
    hy = hy if hy is not None and hy["n"] > 0 else None
    got = "" if hy is None or not math.isfinite(hy["max_return"][0]) else \
        f"; our hybrid's max episode reward {hy['max_return'][0]:.0f}"
    rows.append({"claim": "shaped episode rewards", "paper": "650–700 for a stable 500-step episode",
                 "measured": f"Eq. 14 over a perfect 500-step episode sums to {perfect:.0f}{got}",
                 "verdict": "not reproduced (Eq. 14 cannot give 650–700 over 500 steps)"})
    for m in ("ppo", "qrdqn"):
        n = t4.get(m)
        if n is None or n["n"] == 0:  # not run (or not finished) in this experiment
            continue
        sc = n["greedy_success"][0]
        ok = n["n_converged"] > 0 or sc > 0
        rows.append({"claim": f"\"{m.upper()} fails with 0 % success\"", "paper": "0 % success, negative rewards",
                     "measured": f"greedy success {sc:.0f} %, max reward {n['max_return'][0]:.0f}, "
                                 f"{n['n_converged']}/{n['n']} seeds converged within {n['episodes']} episodes",
                     "verdict": "not reproduced (it converges)" if n["n_converged"] else
                     ("not reproduced (non-zero success, positive rewards; not converged within "
                      f"{n['episodes']} episodes)" if ok else
                      f"not decided (no success within our {n['episodes']}-episode budget)")})
    if art_meta is not None and art_meta.get("plans"):
        p = art_meta["plans"]
        rows.append({"claim": "one-step Lyapunov certificate of the bang-bang backup",
                     "paper": "decrease condition on a 1000-point grid certifies V(c_n)",
                     "measured": f"with sensor noise only {100 * p['one_step_fraction']:.1f} % of the needed cells "
                                 f"have a one-step admissible action; the certificate needs backup plans of up "
                                 f"to {p['horizon']} steps ({art_meta['n_inside']:,} cells, 0 failing)",
                     "verdict": "not reproduced (one-step certificate empty; k-step plans certify)"})
    if hy is not None:
        med = hy["conv_median"]
        rows.append({"claim": "hybrid converges in about 20 episodes (100 % success)",
                     "paper": "21 ± 3 episodes", "measured": f"median convergence episode "
                     f"{'never' if not math.isfinite(med) else f'{med:.0f}'} ({hy['n_converged']}/{hy['n']} "
                     f"seeds within {hy['episodes']}); learned policy alone {hy['greedy_success'][0]:.0f} % greedy success",
                     "verdict": "reproduced" if math.isfinite(med) and med <= 25 else
                     ("not reproduced" if hy["episodes"] >= 25 else "not decided")})
        own = t3.get("w/o teacher margin (paper's loss)")
        if own is not None and own["n"] > 0:  # our hybrid adds a DQfD margin; the paper's loss alone
            om = own["conv_median"]
            rows.append({"claim": "hybrid with the paper's own loss (no DQfD teacher margin) converges in about 20 episodes", "paper": "21 ± 3 episodes",
                         "measured": f"median convergence episode {'never' if not math.isfinite(om) else f'{om:.0f}'} "
                                     f"({own['n_converged']}/{own['n']} seeds within {own['episodes']}); greedy "
                                     f"success {own['greedy_success'][0]:.0f} %",
                         "verdict": "reproduced" if math.isfinite(om) and om <= 25 else
                         ("not reproduced" if own["episodes"] >= 25 else "not decided (budget below 25 episodes)")})
        base = [t4[m]["conv_median"] for m in t4 if m != "hybrid-d3qn" and math.isfinite(t4[m]["conv_median"])]
        if math.isfinite(med) and base:
            rows.append({"claim": "4–5× faster convergence than the best baseline", "paper": "21 vs 95 episodes",
                         "measured": f"{min(base) / med:.1f}× (best baseline median {min(base):.0f})",
                         "verdict": "reproduced" if min(base) / med >= 4 else "not reproduced"})
    if stats_train is not None and not stats_train.note:
        rows.append({"claim": "ANOVA over methods (final 50 training episodes) significant",
                     "paper": "F(7, 392) = 186.42, p < 0.0001",
                     "measured": f"F({stats_train.df_between}, {stats_train.df_within}) = {stats_train.anova_f:.2f}, "
                                 f"p = {stats_train.anova_p:.2g} (shaped training returns, seeds pooled)",
                     "verdict": "reproduced" if stats_train.anova_p < 0.05 else "not reproduced"})
    rows.append({"claim": "α schedule start (Fig. 11 says 0.5, the text 0.8)", "paper": "0.5 / 0.8",
                 "measured": "we use 0.8 (configurable: train.gate.alpha0)", "verdict": "paper inconsistent"})
    return rows

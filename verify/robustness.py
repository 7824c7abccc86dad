"""Monte Carlo robustness of a greedy policy, shielded and unshielded.

Episodes run vectorized across rows on the numpy CartPole-v1 step
(``shieldkit.synthesis.plant.step``, tested equal to Gymnasium's ``env.step``), with a
pole mass and half-length per row: that is what lets one batch hold many parameter
settings.  Starts follow CartPole-v1's reset (uniform ±0.05); the policy and the shield
see the float32 measurement x + e with e uniform in ±k·δ, drawn fresh every step.  The
shield is the real :class:`~shieldkit.safety.shield.ShieldFilter` (``filter_batch``, one
plan per row).  Success = 500 steps without termination; intervals are Wilson (and
Clopper–Pearson) 95 % from ``scipy.stats.binomtest``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest

from shieldkit.safety.shield import ShieldFilter
from shieldkit.synthesis.plant import NOMINAL, action_to_force, is_terminal, step
from shieldkit.verify.schema import RobustRow


@dataclass(frozen=True)
class Episodes:
    """Per-row outcome of :func:`simulate` (all arrays (N,))."""

    length: np.ndarray  # steps survived (≤ horizon)
    terminated: np.ndarray  # bool: hit the Gymnasium termination test
    max_limit_ratio: np.ndarray  # max over t of max(|x|/2.4, |θ|/θ_thr) (> 1 ⇔ terminated)
    max_v_ratio: np.ndarray  # max over t of V(x_t)/c_n (true state)
    interventions: np.ndarray  # shield interventions per row (0 unshielded)


def simulate(policy, art, starts: np.ndarray, masspole: np.ndarray, length: np.ndarray,
             noise: Callable[[int], np.ndarray], *, shield: ShieldFilter | None = None,
             horizon: int = 500, trace: list | None = None) -> Episodes:
    """Roll N episodes in lockstep; rows freeze at termination.

    Args:
        policy: has ``act(obs (N, 4) float32) -> (N,) int``.
        starts: (N, 4) true initial states.
        masspole, length: (N,) plant parameters per row.
        noise: t ↦ (N, 4) measurement noise at step t.
        shield: filter every proposal through ``shield.filter_batch`` (reset first).
        trace: if a list, the true states (N, 4) of every step are appended to it.
    """
    x = np.array(starts, float)
    N = len(x)
    alive = np.ones(N, bool)
    length_ = np.zeros(N, np.int64)
    thr = np.array([NOMINAL.x_threshold, NOMINAL.theta_threshold])
    lim = np.max(np.abs(x[:, [0, 2]]) / thr, axis=1)  # the start counts too
    vmax = art.V(x) / art.c_n
    inter = np.zeros(N, np.int64)
    if shield is not None:
        shield.reset()  # also drops the batched plan state of earlier calls
    for t in range(horizon):
        obs = (x + noise(t)).astype(np.float32)
        a = policy.act(obs)
        if shield is not None:
            ex, rec = shield.filter_batch(obs.astype(float), a)
            inter += np.asarray(rec["intervened"], bool) & alive
            a = np.asarray(ex, np.int64)
        nx = step(x, action_to_force(a), masspole=masspole, length=length)
        x = np.where(alive[:, None], nx, x)
        if trace is not None:
            trace.append(x.copy())
        length_ += alive
        ratio = np.max(np.abs(x[:, [0, 2]]) / thr, axis=1)
        lim = np.where(alive, np.maximum(lim, ratio), lim)
        vmax = np.where(alive, np.maximum(vmax, art.V(x) / art.c_n), vmax)
        alive &= ~is_terminal(x)
        if not alive.any():
            break
    return Episodes(length_, ~alive, lim, vmax, inter)


def proportion_ci(k: int, n: int) -> tuple[float, float, float, float]:
    """(Wilson lo, hi, Clopper–Pearson lo, hi), 95 %."""
    r = binomtest(int(k), int(n))
    w, cp = r.proportion_ci(0.95, "wilson"), r.proportion_ci(0.95, "exact")
    return float(w.low), float(w.high), float(cp.low), float(cp.high)


def settings(art, noise_levels=(0.0, 0.5, 1.0, 2.0, 3.0), masspoles=None, lengths=None) -> list[tuple]:
    """(kind, value, in_box, noise multiple, masspole, length) of every sweep point.

    Parameter sweeps run at the certified noise (1 δ); the noise sweep at nominal parameters.
    """
    box = {k: tuple(v) for k, v in art.manifest.uncertainty.items()}
    mlo, mhi = box.get("masspole", (NOMINAL.masspole, NOMINAL.masspole))
    llo, lhi = box.get("length", (NOMINAL.length, NOMINAL.length))
    masspoles = masspoles or (mlo, NOMINAL.masspole, mhi, 2 * mhi, 5 * mhi)
    lengths = lengths or (NOMINAL.length, 1.2 * lhi, 1.6 * lhi)
    out = [("noise", k, k <= 1.0, k, NOMINAL.masspole, NOMINAL.length) for k in noise_levels]
    out += [("masspole", m, mlo <= m <= mhi, 1.0, m, NOMINAL.length) for m in masspoles]
    out += [("length", L, llo <= L <= lhi, 1.0, NOMINAL.masspole, L) for L in lengths]
    return out


def robustness_sweep(policy, art, *, n_episodes: int = 100, seed: int = 0, horizon: int = 500,
                     noise_levels=(0.0, 0.5, 1.0, 2.0, 3.0), masspoles=None, lengths=None,
                     progress: Callable[[str], None] | None = None) -> list[RobustRow]:
    """Every sweep point × {unshielded, shielded} in two batched runs (one per shield setting)."""
    pts = settings(art, noise_levels, masspoles, lengths)
    n = n_episodes
    rows_noise = np.repeat([p[3] for p in pts], n)
    mp = np.repeat([p[4] for p in pts], n)
    ln = np.repeat([p[5] for p in pts], n)
    delta = art.noise_bound
    rng0 = np.random.default_rng(seed)
    starts = rng0.uniform(-0.05, 0.05, (len(mp), art.state_dim))
    out = []
    for shielded in (False, True):
        rng = np.random.default_rng([seed, 1])  # same noise stream with and without the shield

        def noise(t, rng=rng):
            return rng.uniform(-1, 1, (len(mp), art.state_dim)) * delta * rows_noise[:, None]

        sh = ShieldFilter(art) if shielded else None
        ep = simulate(policy, art, starts, mp, ln, noise, shield=sh, horizon=horizon)
        for i, (kind, value, in_box, *_rest) in enumerate(pts):
            sl = slice(i * n, (i + 1) * n)
            succ = int(np.sum(ep.length[sl] >= horizon))
            term = int(np.sum(ep.terminated[sl]))
            wl, wh, cl, ch = proportion_ci(succ, n)
            out.append(RobustRow(kind=kind, value=float(value), in_box=bool(in_box), shielded=shielded, n=n,
                                 successes=succ, terminations=term, success_rate=succ / n, wilson_lo=wl,
                                 wilson_hi=wh, cp_lo=cl, cp_hi=ch, mean_length=float(ep.length[sl].mean()),
                                 intervention_rate=float(ep.interventions[sl].sum() / max(1, ep.length[sl].sum()))))
        if progress is not None:
            progress("shielded" if shielded else "unshielded")
    return out

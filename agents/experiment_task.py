"""One run of the experiment: train, then judge the learned policy alone (DESIGN §10).

:func:`run_task` is what a pool worker or a Ray task executes. After ``train`` it adds, in
``task.json`` next to the run's own files:

* ``final_eval``: greedy episodes of the learned policy alone (no teacher, no shield), with
  every episode's length, so the statistics can compare methods on them;
* ``overestimation``: mean max_a Q(s, a) over the states the greedy policy visits against
  the discounted shaped return actually collected from those states (Fig. 13's question,
  answered with a measured return instead of a second curve);
* ``timing``: per-step decision time of the network (batch of one), and of the teacher and
  the shield where the run used them (Table 6).
"""

from __future__ import annotations

import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from shieldkit.agents.experiment import atomic_json, spec_from_dict, task_done

__all__ = ["run_task", "overestimation", "decision_times"]

#: states closer than this to a time-limit truncation are not scored: their measured return
#: misses the tail that the Q-value (which bootstraps through truncations) includes; γ^300 ≈ 5 %.
TAIL_STEPS = 300


def overestimation(q_fn, shaping, gamma: float, n_episodes: int, seed: int,
                   env_id: str = "CartPole-v1", max_steps: int = 500) -> dict:
    """Roll the greedy policy of ``q_fn`` (obs (N, 4) → Q (N, A)) out for ``n_episodes``.

    Returns mean max-Q and mean measured discounted shaped return over the scored states,
    their difference ``bias`` (> 0: the network overestimates) and ``n_states``.
    """
    from shieldkit.agents.shaping import shape_batch

    n = n_episodes
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.make(env_id, max_episode_steps=max_steps) for _ in range(n)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    qs, rs, alive_t = [], [], []
    try:
        obs, _ = envs.reset(seed=[seed + i for i in range(n)])
        alive = np.ones(n, bool)
        lengths = np.zeros(n, int)
        truncated = np.zeros(n, bool)
        t = 0
        while alive.any():
            q = np.asarray(q_fn(obs.astype(np.float32)), float)
            act = q.argmax(axis=1)
            nxt, r, term, trunc, info = envs.step(act)
            t += 1
            # the vector env autoresets in the same step; the state reached is in info
            real_next = nxt.copy()
            for i in np.flatnonzero(info.get("_final_obs", np.zeros(n, bool))):
                real_next[i] = info["final_obs"][i]
            shaped = shape_batch(shaping, obs, real_next, r, term, trunc, np.full(n, t))
            qs.append(q.max(axis=1))
            rs.append(np.where(alive, shaped, 0.0))
            alive_t.append(alive.copy())
            lengths += alive
            truncated |= alive & trunc
            alive &= ~(term | trunc)
            obs = nxt
    finally:
        envs.close()
    Q, R, A = np.array(qs), np.array(rs), np.array(alive_t)  # (T, N)
    G = np.zeros_like(R)
    acc = np.zeros(n)
    for k in range(len(R) - 1, -1, -1):
        acc = R[k] + gamma * acc * A[k]
        G[k] = acc
    steps = np.arange(len(R))[:, None]
    scored = A & ~(truncated[None, :] & (steps >= lengths[None, :] - TAIL_STEPS))
    if not scored.any():
        return {"mean_max_q": None, "mean_return": None, "bias": None, "n_states": 0,
                "episode_lengths": lengths.tolist()}
    mq, mg = float(Q[scored].mean()), float(G[scored].mean())
    return {"mean_max_q": mq, "mean_return": mg, "bias": mq - mg, "n_states": int(scored.sum()),
            "episode_lengths": lengths.tolist()}


def _median_us(fn, x, n: int) -> float:
    for _ in range(20):  # warm-up (allocations, lazy init)
        fn(x)
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(x)
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6)


def decision_times(policy, teacher: str | None, artifact: str | None, n: int = 500,
                   seed: int = 0) -> dict:
    """Median µs per single decision: network, teacher, shield (None where not used)."""
    rng = np.random.default_rng(seed)
    obs = (rng.uniform(-0.05, 0.05, 4)).astype(np.float32)
    out = {"network_us": _median_us(policy.act, obs, n), "teacher_us": None, "shield_us": None}
    if teacher in ("it2", "type1"):
        from shieldkit.synthesis.teacher import FuzzyTeacher

        t = FuzzyTeacher() if teacher == "it2" else FuzzyTeacher.type1()
        out["teacher_us"] = _median_us(t.act, obs.astype(float), n)
    if artifact is not None:
        from shieldkit.safety.shield import ShieldFilter

        sh = ShieldFilter.from_artifact(artifact)
        out["shield_us"] = _median_us(lambda o: sh.filter(o, 1), obs.astype(float), n)
    out["total_us"] = sum(v for k, v in out.items() if k.endswith("_us") and v is not None)
    return out


def run_task(spec_dict: dict, root: str, artifact: str | None) -> dict:
    """Train one run (resuming its checkpoint if any), judge it, write ``task.json``."""
    from shieldkit.agents.config import TrainConfig, resolve
    from shieldkit.agents.evaluation import evaluate_greedy
    from shieldkit.agents.policy import load_policy
    from shieldkit.agents.train import train

    spec = spec_from_dict(spec_dict)
    done = task_done(Path(root), spec)
    if done is not None:
        return done
    run_dir = Path(root) / "runs" / spec.run_id
    cfg = TrainConfig.model_validate(spec.overrides)
    art = artifact if spec.shield else None
    t0 = time.perf_counter()
    res = train(method=spec.method, artifact=art, cfg=cfg, episodes=spec.episodes, seed=spec.seed,
                out=run_dir, resume=True, progress=False)
    train_s = time.perf_counter() - t0
    policy = load_policy(run_dir)
    n_eval = int(spec.post.get("final_eval_episodes", cfg.eval.final_episodes))
    # the same episodes as train()'s final evaluation, now with every length kept
    ev = evaluate_greedy(policy.act, n_episodes=n_eval, seed=spec.seed + 2 * cfg.eval.seed_offset,
                         env_id=cfg.env_id, max_steps=cfg.max_steps)
    rcfg = resolve(spec.method, cfg)
    over = None
    if policy.spec.get("kind") != "actor-critic" and spec.post.get("overestimation_episodes", 0):
        over = overestimation(policy.q_values, cfg.shaping, cfg.agent.gamma,
                              int(spec.post["overestimation_episodes"]), seed=spec.seed + 200_000,
                              env_id=cfg.env_id, max_steps=cfg.max_steps)
    teacher = None if rcfg.teacher == "none" else rcfg.teacher
    rec = {
        "key": spec.key,
        "spec": spec.to_dict(),
        "summary": res.summary,
        "train_call_s": train_s,
        "final_eval": {"episodes": n_eval, "success_rate": ev.success_rate,
                       "mean_length": ev.mean_length, "lengths": list(ev.lengths)},
        "overestimation": over,
        "timing": decision_times(policy, teacher, art),
    }
    atomic_json(run_dir / "task.json", rec)
    return rec

"""Greedy evaluation of a learned policy alone: no teacher, no shield (DESIGN §10).

Episode i runs on Gymnasium's own ``env_id`` reset with seed ``seed + i``; the N episodes
step together in a ``SyncVectorEnv`` so the policy is called once per time step on an
(N, 4) batch. Success means reaching ``max_steps``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import gymnasium as gym
import numpy as np

__all__ = ["EvalResult", "evaluate_greedy"]


class EvalResult(NamedTuple):
    success_rate: float
    mean_length: float
    lengths: tuple


def evaluate_greedy(act_fn: Callable[[np.ndarray], np.ndarray], n_episodes: int = 20,
                    seed: int = 0, env_id: str = "CartPole-v1",
                    max_steps: int = 500) -> EvalResult:
    """Run ``n_episodes`` greedy episodes; ``act_fn`` maps obs (N, 4) float32 → actions (N,)
    (discrete) or (N, m) forces (continuous-force envs, e.g. residual mode)."""
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.make(env_id, max_episode_steps=max_steps) for _ in range(n_episodes)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    try:
        discrete = isinstance(envs.single_action_space, gym.spaces.Discrete)
        obs, _ = envs.reset(seed=[seed + i for i in range(n_episodes)])
        lengths = np.zeros(n_episodes, dtype=np.int64)
        alive = np.ones(n_episodes, dtype=bool)
        while alive.any():
            actions = np.asarray(act_fn(obs.astype(np.float32)))
            actions = (actions.astype(np.int64).reshape(-1) if discrete
                       else actions.astype(np.float32).reshape(envs.action_space.shape))
            obs, _, term, trunc, _ = envs.step(actions)
            lengths += alive
            alive &= ~(term | trunc)
    finally:
        envs.close()
    lengths_t = tuple(int(v) for v in lengths)
    return EvalResult(float(np.mean(lengths >= max_steps)), float(lengths.mean()), lengths_t)


def convergence_episode(evals: list[dict], low: float = 0.95) -> int | None:
    """DESIGN §10: the first episode E whose eval is 100 % and after which every later eval
    is ≥ ``low``; ``evals`` are rows {"episode", "success_rate"} in episode order."""
    best = None
    for row in reversed(evals):
        if row["success_rate"] < low:
            break
        if row["success_rate"] >= 1.0:
            best = row["episode"]
    return best

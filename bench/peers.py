"""Stable-Baselines3 peers of the training benchmarks (P1, P1b, P6), built in one place.

* :func:`sb3_dqn_matched` — SB3 DQN on P1's settings: the same 256-256 MLP, batch, replay
  size, learning rate, γ, learning_starts and update ratio (one gradient step per env step,
  ``gradient_steps=-1`` with N envs means N per vector step), Polyak τ every step like ours.
* :func:`sb3_dqn_zoo` / :func:`sb3_ppo_zoo` — RL-Zoo's tuned CartPole-v1 hyper-parameters
  (``hyperparams/dqn.yml`` and ``ppo.yml``).
* :class:`GreedyEvalCallback` — evaluates the peer's greedy policy every ``every`` env steps
  with *our* protocol (:func:`shieldkit.agents.evaluation.evaluate_greedy`: 20 episodes,
  Gymnasium's own env, no teacher, no shield) and counts training episodes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sb3_dqn_matched", "sb3_dqn_zoo", "sb3_ppo_zoo", "GreedyEvalCallback", "linear"]


def linear(start: float):
    """RL-Zoo's ``lin_<start>`` schedule: start → 0 over training (SB3 passes progress 1 → 0)."""
    return lambda progress: progress * start


def sb3_dqn_matched(seed: int, n_envs: int = 1, learning_starts: int = 500, batch_size: int = 128,
                    lr: float = 5e-4, buffer_size: int = 50_000, tau: float = 0.005):
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env("CartPole-v1", n_envs=n_envs, seed=seed)
    return DQN("MlpPolicy", env, learning_rate=lr, buffer_size=buffer_size,
               learning_starts=learning_starts, batch_size=batch_size, tau=tau, gamma=0.99,
               train_freq=1, gradient_steps=-1 if n_envs > 1 else 1, target_update_interval=1,
               max_grad_norm=10.0, policy_kwargs={"net_arch": [256, 256]}, seed=seed,
               device="cpu", verbose=0)


def sb3_dqn_zoo(seed: int):
    """RL-Zoo DQN CartPole-v1 (n_timesteps 5e4)."""
    from stable_baselines3 import DQN

    return DQN("MlpPolicy", "CartPole-v1", learning_rate=2.3e-3, batch_size=64, buffer_size=100_000,
               learning_starts=1000, gamma=0.99, target_update_interval=10, train_freq=256,
               gradient_steps=128, exploration_fraction=0.16, exploration_final_eps=0.04,
               policy_kwargs={"net_arch": [256, 256]}, seed=seed, device="cpu", verbose=0)


def sb3_ppo_zoo(seed: int):
    """RL-Zoo PPO CartPole-v1 (8 envs, n_timesteps 1e5)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env("CartPole-v1", n_envs=8, seed=seed)
    return PPO("MlpPolicy", env, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98,
               n_epochs=20, ent_coef=0.0, learning_rate=linear(1e-3), clip_range=linear(0.2),
               seed=seed, device="cpu", verbose=0)


def _callback_base():
    from stable_baselines3.common.callbacks import BaseCallback
    return BaseCallback


class GreedyEvalCallback(_callback_base()):
    """Greedy eval (our protocol) → ``self.evals`` rows {"env_steps", "episodes",
    "success_rate", "mean_length"}; ``episodes`` counts finished training episodes over all envs.

    ``every``: evaluate every that many env steps; ``None``: on ``agents.train``'s episode
    schedule (DESIGN §10) — after each of the first ``every_until`` training episodes, then
    after every ``every_episodes``-th (once per vector step in which a schedule point was
    passed) — reusing the last result while the policy has not been updated
    (``model._n_updates`` unchanged; the eval seeds are fixed, so the result would be the
    same). ``eval_cpu_s`` / ``eval_wall_s`` sum the time spent evaluating, so a throughput
    can leave it out.
    """

    def __init__(self, every: int | None, n_episodes: int = 20, eval_seed: int = 100_000,
                 every_until: int = 100, every_episodes: int = 10):
        super().__init__(verbose=0)
        self.every = None if every is None else int(every)
        self.every_until, self.every_episodes = int(every_until), int(every_episodes)
        self.n_episodes, self.eval_seed = int(n_episodes), int(eval_seed)
        self.evals: list[dict] = []
        self.episodes = 0
        self.eval_cpu_s = self.eval_wall_s = 0.0
        self._next = self.every
        self._cache: tuple[int, object] | None = None

    def _act(self, obs: np.ndarray) -> np.ndarray:
        a, _ = self.model.predict(obs, deterministic=True)
        return np.asarray(a)

    def _evaluate(self):
        import time

        from shieldkit.agents.evaluation import evaluate_greedy

        n_up = int(getattr(self.model, "_n_updates", -1))
        if self._cache is None or self._cache[0] != n_up or self.every is not None:
            c0, w0 = time.process_time(), time.perf_counter()
            self._cache = (n_up, evaluate_greedy(self._act, self.n_episodes, self.eval_seed))
            self.eval_cpu_s += time.process_time() - c0
            self.eval_wall_s += time.perf_counter() - w0
        return self._cache[1]

    def _on_step(self) -> bool:
        ended = int(np.sum(self.locals.get("dones", 0)))
        before, self.episodes = self.episodes, self.episodes + ended
        if self.every is None:
            # a schedule point in (before, episodes]: one of the first N, or a multiple of k
            due = ended > 0 and (before < self.every_until
                                 or self.episodes // self.every_episodes > before // self.every_episodes)
        else:
            due = self.num_timesteps >= self._next
            if due:
                self._next += self.every
        if due:
            r = self._evaluate()
            self.evals.append({"env_steps": int(self.num_timesteps), "episodes": self.episodes,
                               "success_rate": r.success_rate, "mean_length": r.mean_length})
        return True

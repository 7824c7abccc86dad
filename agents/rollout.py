"""On-policy rollout storage and generalized advantage estimation (Schulman et al. 2016).

Arrays are (T, E): T steps of E vector envs.  Episode ends are of two kinds and GAE
treats them differently:

* **termination** (pole fell, cart left the track): the future is worth 0, so the TD error
  is δ_t = r_t − V(s_t);
* **truncation** (time limit): the state still has a future, so δ_t bootstraps with the
  value of the *final* observation, δ_t = r_t + γ V(s_T) − V(s_t), even though the env has
  already been reset.

Either way the advantage recursion stops at the episode end:
A_t = δ_t + γ λ (1 − end_t) A_{t+1}; the last row bootstraps with V(s after the rollout).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["compute_gae", "RolloutBuffer"]


def compute_gae(rewards, values, next_values, terminated, truncated, gamma: float,
                lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and value targets of a (T, E) rollout.

    Args:
        rewards: (T, E) rewards r_t.
        values: (T, E) V(s_t).
        next_values: (T, E) V of the observation that followed step t: V(s_{t+1}) inside an
            episode, V(final observation) on a truncation, anything on a termination (ignored).
        terminated, truncated: (T, E) bool episode ends at step t.
        gamma, lam: discount γ and GAE λ.

    Returns:
        (advantages, returns) both (T, E) float32, returns = advantages + values.
    """
    r = np.asarray(rewards, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    nv = np.asarray(next_values, dtype=np.float64)
    term = np.asarray(terminated, dtype=bool)
    end = term | np.asarray(truncated, dtype=bool)
    if not (r.shape == v.shape == nv.shape == term.shape == end.shape) or r.ndim != 2:
        raise ValueError(f"compute_gae: expected equal (T, E) arrays, got {r.shape}, {v.shape}, "
                         f"{nv.shape}, {term.shape}, {end.shape}")
    delta = r + gamma * np.where(term, 0.0, nv) - v
    carry = gamma * lam * (~end)
    adv = np.zeros_like(r)
    acc = np.zeros(r.shape[1])
    for t in range(r.shape[0] - 1, -1, -1):
        acc = delta[t] + carry[t] * acc
        adv[t] = acc
    return adv.astype(np.float32), (adv + v).astype(np.float32)


class RolloutBuffer:
    """Fixed-size (n_steps, n_envs) rollout of a discrete-action policy.

    ``add`` one vector step at a time (the **executed** actions and their log-probabilities
    under the rollout policy), then ``finish(last_values)`` computes GAE; ``minibatches``
    yields flat index arrays for the update epochs.
    """

    def __init__(self, n_steps: int, n_envs: int, obs_dim: int = 4):
        if n_steps < 1 or n_envs < 1:
            raise ValueError(f"RolloutBuffer needs n_steps, n_envs >= 1, got {n_steps}, {n_envs}")
        self.n_steps, self.n_envs, self.obs_dim = int(n_steps), int(n_envs), int(obs_dim)
        shape = (self.n_steps, self.n_envs)
        self.obs = np.zeros(shape + (self.obs_dim,), np.float32)
        self.actions = np.zeros(shape, np.int64)
        self.logprobs = np.zeros(shape, np.float32)
        self.values = np.zeros(shape, np.float32)
        self.rewards = np.zeros(shape, np.float32)
        self.terminated = np.zeros(shape, bool)
        self.truncated = np.zeros(shape, bool)
        self.final_values = np.zeros(shape, np.float32)  # V(final obs) where truncated
        self.advantages = np.zeros(shape, np.float32)
        self.returns = np.zeros(shape, np.float32)
        self.t = 0

    @property
    def full(self) -> bool:
        return self.t == self.n_steps

    def add(self, obs, actions, logprobs, values, rewards, terminated, truncated,
            final_values=None) -> None:
        """Store one vector step (each argument (E,) or (E, obs_dim)); ``final_values``
        (E,) holds V(final observation), read only where ``truncated``."""
        if self.full:
            raise IndexError("RolloutBuffer is full; call finish() and reset()")
        t = self.t
        self.obs[t] = obs
        self.actions[t] = actions
        self.logprobs[t] = logprobs
        self.values[t] = values
        self.rewards[t] = rewards
        self.terminated[t] = terminated
        self.truncated[t] = truncated
        self.final_values[t] = 0.0 if final_values is None else final_values
        self.t += 1

    def finish(self, last_values, gamma: float, lam: float) -> None:
        """GAE over the full buffer; ``last_values`` (E,) = V(observation after the last step)."""
        if not self.full:
            raise ValueError(f"RolloutBuffer.finish: only {self.t} of {self.n_steps} steps stored")
        next_values = np.concatenate([self.values[1:], np.asarray(last_values, np.float32)[None]], axis=0)
        next_values = np.where(self.truncated, self.final_values, next_values)
        self.advantages, self.returns = compute_gae(self.rewards, self.values, next_values,
                                                    self.terminated, self.truncated, gamma, lam)

    def reset(self) -> None:
        self.t = 0

    def flat(self) -> dict[str, torch.Tensor]:
        """The rollout flattened to (T·E, ...) torch tensors (obs, actions, logprobs, values,
        advantages, returns)."""
        n = self.n_steps * self.n_envs
        return {"obs": torch.from_numpy(self.obs.reshape(n, self.obs_dim)),
                "actions": torch.from_numpy(self.actions.reshape(n)),
                "logprobs": torch.from_numpy(self.logprobs.reshape(n)),
                "values": torch.from_numpy(self.values.reshape(n)),
                "advantages": torch.from_numpy(self.advantages.reshape(n)),
                "returns": torch.from_numpy(self.returns.reshape(n))}

    def minibatches(self, batch_size: int, rng: torch.Generator):
        """Yield index tensors of a random permutation of T·E in chunks of ``batch_size``
        (the last may be smaller)."""
        n = self.n_steps * self.n_envs
        perm = torch.randperm(n, generator=rng)
        for i in range(0, n, batch_size):
            yield perm[i:i + batch_size]

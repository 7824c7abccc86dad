"""On-policy rollout storage and generalized advantage estimation (Schulman et al. 2016).

:func:`compute_gae` works on (T, E) arrays: T steps of E envs.  Episode ends are of two kinds and GAE
treats them differently:

* **termination** (pole fell, cart left the track): the future is worth 0, so the TD error
  is δ_t = r_t − V(s_t);
* **truncation** (time limit): the state still has a future, so δ_t bootstraps with the
  value of the *final* observation, δ_t = r_t + γ V(s_T) − V(s_t) (the observation the
  time limit cut, not the next episode's reset observation).

Either way the advantage recursion stops at the episode end:
A_t = δ_t + γ λ (1 − end_t) A_{t+1}.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["compute_gae", "EpisodeRollout", "RewardScaler"]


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


class EpisodeRollout:
    """On-policy rollout of whole episodes from E envs stepped together.

    Each env's current episode grows by :meth:`add`; :meth:`end_episode` closes it (with the
    kind of end and, for a truncation, V of the final observation).  :meth:`finish` runs GAE
    over the closed episodes and returns them flat.  Because every rollout ends at episode
    boundaries, no env is mid-episode when the agent updates or checkpoints, so a resumed run
    needs no environment snapshot.
    """

    _FIELDS = ("obs", "actions", "logprobs", "values", "rewards")

    def __init__(self, n_envs: int, obs_dim: int = 4):
        if n_envs < 1:
            raise ValueError(f"EpisodeRollout needs n_envs >= 1, got {n_envs}")
        self.n_envs, self.obs_dim = int(n_envs), int(obs_dim)
        self._open = [{k: [] for k in self._FIELDS} for _ in range(self.n_envs)]
        self._closed: list[dict[str, np.ndarray]] = []
        self.n_closed_steps = 0

    def add(self, rows, obs, actions, logprobs, values, rewards) -> None:
        """Append one step to the open episodes of env ``rows`` (k,); other args (k, ...):
        the **executed** actions and their log-probabilities under the rollout policy."""
        for j, i in enumerate(np.asarray(rows, dtype=np.int64)):
            ep = self._open[i]
            ep["obs"].append(np.asarray(obs[j], np.float32))
            ep["actions"].append(int(actions[j]))
            ep["logprobs"].append(float(logprobs[j]))
            ep["values"].append(float(values[j]))
            ep["rewards"].append(float(rewards[j]))

    def end_episode(self, row: int, terminated: bool, final_value: float = 0.0) -> int:
        """Close env ``row``'s episode: ``terminated`` (no bootstrap) or truncated (bootstrap
        with ``final_value`` = V(final observation)). Returns its length."""
        ep = self._open[row]
        n = len(ep["rewards"])
        if n == 0:
            raise ValueError(f"EpisodeRollout: env {row} has no open episode")
        closed = {"obs": np.stack(ep["obs"]).reshape(n, self.obs_dim),
                  "actions": np.asarray(ep["actions"], np.int64),
                  "logprobs": np.asarray(ep["logprobs"], np.float32),
                  "values": np.asarray(ep["values"], np.float32),
                  "rewards": np.asarray(ep["rewards"], np.float32)}
        closed["next_values"] = np.append(closed["values"][1:], np.float32(final_value))
        closed["terminated"] = np.zeros(n, bool)
        closed["truncated"] = np.zeros(n, bool)
        (closed["terminated"] if terminated else closed["truncated"])[-1] = True
        self._closed.append(closed)
        self.n_closed_steps += n
        self._open[row] = {k: [] for k in self._FIELDS}
        return n

    @property
    def open_rows(self) -> list[int]:
        return [i for i, ep in enumerate(self._open) if ep["rewards"]]

    def finish(self, gamma: float, lam: float) -> dict[str, torch.Tensor]:
        """GAE over every closed episode; returns flat tensors obs (N, obs_dim), actions,
        logprobs, values, advantages, returns (N,) and empties the rollout."""
        if self.open_rows:
            raise ValueError(f"EpisodeRollout.finish: envs {self.open_rows} are mid-episode")
        if not self._closed:
            raise ValueError("EpisodeRollout.finish: no closed episode")
        cat = {k: np.concatenate([ep[k] for ep in self._closed]) for k in self._closed[0]}
        adv, ret = compute_gae(*(cat[k][:, None] for k in ("rewards", "values", "next_values",
                                                            "terminated", "truncated")), gamma, lam)
        self._closed, self.n_closed_steps = [], 0
        return {"obs": torch.from_numpy(cat["obs"]), "actions": torch.from_numpy(cat["actions"]),
                "logprobs": torch.from_numpy(cat["logprobs"]), "values": torch.from_numpy(cat["values"]),
                "advantages": torch.from_numpy(adv[:, 0]), "returns": torch.from_numpy(ret[:, 0])}


class RewardScaler:
    """Divide rewards by the running standard deviation of the discounted return.

    The usual PPO reward scaling (SB3's ``VecNormalize(norm_reward=True)``; Engstrom et al.
    2020): each env keeps R_t = γ R_{t−1} + r_t (reset at episode ends), the running variance
    of R over all steps seen is updated with every step's batch (Chan et al.'s parallel
    formula), and r_t / sqrt(var + eps) is returned, clipped to ±``clip``. The scale is
    the same for every reward of a batch, so advantages keep their sign and ordering; only
    the learning signal's magnitude is tamed (Eq. 14 returns are in the hundreds).
    """

    def __init__(self, n_envs: int, gamma: float, eps: float = 1e-8, clip: float = 10.0):
        self.gamma, self.eps, self.clip = float(gamma), float(eps), float(clip)
        self.ret = np.zeros(int(n_envs))
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def __call__(self, rows, rewards, ended) -> np.ndarray:
        """Scaled rewards (k,) of env ``rows`` (k,); ``ended`` (k,) bool resets those returns."""
        rows = np.asarray(rows, dtype=np.int64)
        r = np.asarray(rewards, dtype=np.float64)
        self.ret[rows] = self.ret[rows] * self.gamma + r
        x = self.ret[rows]
        n, m, v = x.size, float(x.mean()), float(x.var())
        tot = self.count + n
        delta = m - self.mean
        self.var = (self.var * self.count + v * n + delta ** 2 * self.count * n / tot) / tot
        self.mean += delta * n / tot
        self.count = tot
        self.ret[rows[np.asarray(ended, bool)]] = 0.0
        return np.clip(r / np.sqrt(self.var + self.eps), -self.clip, self.clip)

    def state_dict(self) -> dict:
        return {"mean": self.mean, "var": self.var, "count": self.count, "ret": self.ret.tolist()}

    def load_state_dict(self, s: dict) -> None:
        self.mean, self.var, self.count = float(s["mean"]), float(s["var"]), float(s["count"])
        self.ret = np.asarray(s["ret"], dtype=np.float64)

"""Prioritized experience replay (Schaul et al. 2016), proportional variant, on a sum tree.

:class:`PrioritizedReplay` is a :class:`~shieldkit.agents.buffers.ReplayBuffer` (same
storage, same ``add``, same :class:`~shieldkit.agents.buffers.Batch`) whose ``sample`` draws
slot i with probability P(i) = p_i / Σ_k p_k, p_i = (|δ_i| + ε)^α, and fills
``Batch.weights`` with the importance weights

    w_i = (n · P(i))^(−β) / max_k w_k,

the max taken over every stored transition (the one of least priority), so weights are in
(0, 1] and comparable between batches.  β anneals linearly from ``beta0`` to 1 over
``beta_steps`` calls of ``sample``.  A new transition gets the largest priority seen so far,
so it is replayed at least once soon.

Value-agent usage::

    buf = PrioritizedReplay(capacity, obs_dim, alpha=0.6, beta0=0.4, beta_steps=total_updates)
    batch = buf.sample(batch_size, rng)                    # same call as ReplayBuffer
    loss = (batch.weights * per_sample_loss).mean()
    buf.update_priorities(batch.indices, td_errors)        # |δ| (or per-sample C51/QR loss)
"""

from __future__ import annotations

import numpy as np
import torch

from shieldkit.agents.buffers import Batch, ReplayBuffer

__all__ = ["SumTree", "PrioritizedReplay"]


class SumTree:
    """Binary tree over ``capacity`` leaves; each inner node holds the sum of its children.

    Stored as one float64 array of size 2L (L = capacity rounded up to a power of two):
    node 1 is the root, node k has children 2k and 2k+1, leaves are nodes L..L+capacity−1.
    ``update`` and ``find`` are vectorized over a batch: one numpy pass per tree level.
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"SumTree capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.leaf0 = 1 << max(0, (self.capacity - 1).bit_length())
        self.depth = self.leaf0.bit_length() - 1
        self.nodes = np.zeros(2 * self.leaf0, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.nodes[1])

    @property
    def leaves(self) -> np.ndarray:
        """Priorities of slots 0..capacity−1 (a view)."""
        return self.nodes[self.leaf0:self.leaf0 + self.capacity]

    def update(self, indices, priorities) -> None:
        """Set leaf ``indices`` (B,) to ``priorities`` (B,) ≥ 0 and refresh their ancestors."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        pri = np.asarray(priorities, dtype=np.float64).reshape(-1)
        if idx.size == 0:
            return
        if idx.min() < 0 or idx.max() >= self.capacity:
            raise IndexError(f"SumTree slot out of range 0..{self.capacity - 1}")
        if not np.all(np.isfinite(pri)) or (pri < 0).any():
            raise ValueError("SumTree priorities must be finite and >= 0")
        node = idx + self.leaf0
        self.nodes[node] = pri  # a repeated slot keeps its last priority
        for _ in range(self.depth):
            node = np.unique(node >> 1)
            self.nodes[node] = self.nodes[2 * node] + self.nodes[2 * node + 1]

    def find(self, values) -> np.ndarray:
        """Slots whose cumulative-priority interval holds each of ``values`` (B,) in [0, total).

        Slot i owns [Σ_{k<i} p_k, Σ_{k≤i} p_k), so a uniform value picks slot i with
        probability p_i / total; zero-priority slots are never returned.
        """
        v = np.asarray(values, dtype=np.float64).reshape(-1).copy()
        node = np.ones(v.shape[0], dtype=np.int64)
        for _ in range(self.depth):
            left = self.nodes[2 * node]
            right = v >= left
            # Round-off can leave v a hair above a subtree's sum; never step into an empty child.
            right &= self.nodes[2 * node + 1] > 0
            right |= left <= 0
            v = np.where(right, v - left, v)
            node = 2 * node + right
        return np.minimum(node - self.leaf0, self.capacity - 1)


class PrioritizedReplay(ReplayBuffer):
    """Proportional prioritized replay with importance weights (see the module docstring).

    Args:
        capacity, obs_dim: as :class:`ReplayBuffer`.
        alpha: priority exponent α (0 = uniform).
        beta0: initial importance exponent β, annealed linearly to 1.
        beta_steps: number of ``sample`` calls over which β reaches 1.
        eps: added to |δ| so no transition gets zero priority.
    """

    def __init__(self, capacity: int, obs_dim: int = 4, alpha: float = 0.6, beta0: float = 0.4,
                 beta_steps: int = 100_000, eps: float = 1e-6):
        super().__init__(capacity, obs_dim)
        if not 0 <= alpha <= 1 or not 0 <= beta0 <= 1 or beta_steps < 1 or eps <= 0:
            raise ValueError(f"PER: need 0<=alpha<=1, 0<=beta0<=1, beta_steps>=1, eps>0; got "
                             f"alpha={alpha}, beta0={beta0}, beta_steps={beta_steps}, eps={eps}")
        self.alpha, self.beta0, self.beta_steps, self.eps = float(alpha), float(beta0), int(beta_steps), float(eps)
        self.tree = SumTree(capacity)
        self.max_priority = 1.0  # largest |δ| + ε seen so far (before the exponent α)
        self.n_sampled = 0

    @property
    def beta(self) -> float:
        """Current β: beta0 + (1 − beta0) · min(1, samples drawn / beta_steps)."""
        frac = min(1.0, self.n_sampled / self.beta_steps)
        return self.beta0 + (1.0 - self.beta0) * frac

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool,
            source: int | str = 0) -> int:
        i = super().add(obs, action, reward, next_obs, terminated, source)
        self.tree.update([i], [self.max_priority ** self.alpha])
        return i

    def _uniforms(self, batch_size: int, rng) -> np.ndarray:
        if isinstance(rng, np.random.Generator):
            return rng.random(batch_size)
        return torch.rand(batch_size, generator=rng, dtype=torch.float64).numpy()

    def sample(self, batch_size: int, rng: np.random.Generator | torch.Generator | None = None,
               beta: float | None = None) -> Batch:
        """Stratified proportional sample: one draw from each of ``batch_size`` equal slices
        of the total priority (lower variance than i.i.d. draws, same marginal P(i)).

        ``beta`` overrides the annealed β for this call; every call advances the schedule.
        """
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        total = self.tree.total
        u = self._uniforms(batch_size, rng)
        values = (np.arange(batch_size) + u) * (total / batch_size)
        idx = self.tree.find(np.minimum(values, np.nextafter(total, 0.0)))
        b = self.beta if beta is None else float(beta)
        self.n_sampled += 1
        weights = self.importance_weights(idx, b)
        return self.gather(torch.from_numpy(idx), torch.from_numpy(weights))

    def importance_weights(self, indices, beta: float) -> np.ndarray:
        """w_i = (n P(i))^(−β) / max_k (n P(k))^(−β) over the n stored slots, float32 (B,)."""
        p = self.tree.leaves[np.asarray(indices, dtype=np.int64)]
        total = self.tree.total
        p_min = float(self.tree.leaves[: self.size].min())
        # (n P)^(-β) / (n P_min)^(-β) = (P_min / P)^β: n and the total cancel
        w = (p_min / total / (p / total)) ** beta
        return w.astype(np.float32)

    def update_priorities(self, indices, td_errors) -> None:
        """Set p_i = (|δ_i| + ε)^α for the sampled slots (``indices``, ``td_errors`` (B,))."""
        idx = indices.numpy() if isinstance(indices, torch.Tensor) else np.asarray(indices)
        err = td_errors.detach().cpu().numpy() if isinstance(td_errors, torch.Tensor) else np.asarray(td_errors)
        raw = np.abs(err.astype(np.float64).reshape(-1)) + self.eps
        if not np.all(np.isfinite(raw)):
            raise ValueError("PER: non-finite TD error; refusing to corrupt the priorities")
        self.max_priority = max(self.max_priority, float(raw.max()))
        self.tree.update(idx, raw ** self.alpha)

    def state_dict(self) -> dict:
        out = super().state_dict()
        out["per"] = {"priorities": torch.from_numpy(self.tree.leaves[: self.size].copy()),
                      "max_priority": self.max_priority, "n_sampled": self.n_sampled,
                      "alpha": self.alpha, "beta0": self.beta0, "beta_steps": self.beta_steps}
        return out

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        per = state["per"]
        self.tree = SumTree(self.capacity)
        n = int(state["size"])
        self.tree.update(np.arange(n), per["priorities"].numpy())
        self.max_priority = float(per["max_priority"])
        self.n_sampled = int(per["n_sampled"])

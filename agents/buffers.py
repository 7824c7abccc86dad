"""Uniform replay in preallocated arrays (no per-step Python objects on the hot path).

Storage is numpy arrays with torch tensors viewing the same memory (``torch.from_numpy``):
``add`` is a handful of numpy scalar writes, ``sample`` one ``torch.randint`` and six
gathers. Each transition keeps the **executed** action and the code of its action source
(:data:`SOURCES`), so a running shield plan's actions are learned as what happened.
``dones`` holds ``terminated`` only: a time-limit truncation bootstraps.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

__all__ = ["SOURCES", "SOURCE_CODE", "Batch", "ReplayBuffer"]

#: action source of a step, by code (int8 in the buffer)
SOURCES = ("teacher", "greedy", "random", "shield_alternative", "shield_plan", "shield_backup")
SOURCE_CODE = {name: i for i, name in enumerate(SOURCES)}


class Batch(NamedTuple):
    """A sampled minibatch; B = batch size, all torch tensors on CPU."""

    obs: torch.Tensor  # (B, obs_dim) float32
    actions: torch.Tensor  # (B,) int64, the executed actions
    rewards: torch.Tensor  # (B,) float32, shaped
    next_obs: torch.Tensor  # (B, obs_dim) float32
    dones: torch.Tensor  # (B,) float32, 1 = terminated (truncation bootstraps)
    weights: torch.Tensor  # (B,) float32 importance weights (ones for uniform)
    indices: torch.Tensor  # (B,) int64 buffer slots (PER updates priorities there)


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions of ``obs_dim``-dimensional observations."""

    def __init__(self, capacity: int, obs_dim: int = 4):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity, self.obs_dim = int(capacity), int(obs_dim)
        self._obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self._next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self._actions = np.zeros(capacity, dtype=np.int64)
        self._rewards = np.zeros(capacity, dtype=np.float32)
        self._dones = np.zeros(capacity, dtype=np.float32)
        self.sources = np.zeros(capacity, dtype=np.int8)
        # torch views of the same memory: sampling gathers without copying the storage
        self.t_obs = torch.from_numpy(self._obs)
        self.t_next_obs = torch.from_numpy(self._next_obs)
        self.t_actions = torch.from_numpy(self._actions)
        self.t_rewards = torch.from_numpy(self._rewards)
        self.t_dones = torch.from_numpy(self._dones)
        self.pos = 0
        self.size = 0
        self._ones: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.size

    @property
    def actions(self) -> np.ndarray:
        """Executed actions of the stored transitions, oldest first when not yet wrapped."""
        return self._actions[: self.size]

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool,
            source: int | str = 0) -> int:
        """Store one transition; returns its slot. ``source``: code or name in SOURCES."""
        i = self.pos
        self._obs[i] = obs
        self._next_obs[i] = next_obs
        self._actions[i] = action
        self._rewards[i] = reward
        self._dones[i] = 1.0 if terminated else 0.0
        self.sources[i] = SOURCE_CODE[source] if isinstance(source, str) else source
        self.pos = (i + 1) % self.capacity
        if self.size < self.capacity:
            self.size += 1
        return i

    def _draw(self, batch_size: int, rng) -> torch.Tensor:
        if isinstance(rng, np.random.Generator):
            return torch.from_numpy(rng.integers(0, self.size, size=batch_size, dtype=np.int64))
        return torch.randint(0, self.size, (batch_size,), generator=rng)

    def gather(self, idx: torch.Tensor, weights: torch.Tensor | None = None) -> Batch:
        """The Batch at slots ``idx`` (B,) int64; uniform weights unless given."""
        if weights is None:
            if self._ones is None or self._ones.shape[0] != idx.shape[0]:
                self._ones = torch.ones(idx.shape[0])
            weights = self._ones
        return Batch(self.t_obs[idx], self.t_actions[idx], self.t_rewards[idx],
                     self.t_next_obs[idx], self.t_dones[idx], weights, idx)

    def sample(self, batch_size: int, rng: np.random.Generator | torch.Generator | None = None) -> Batch:
        """Uniform sample with replacement; ``rng`` a numpy Generator or torch Generator."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self.gather(self._draw(batch_size, rng))

    def state_dict(self) -> dict:
        """Filled part of the storage + ring position (plain tensors, weights_only-safe)."""
        n = self.size
        return {"capacity": self.capacity, "obs_dim": self.obs_dim, "pos": self.pos, "size": n,
                "obs": torch.from_numpy(self._obs[:n].copy()),
                "next_obs": torch.from_numpy(self._next_obs[:n].copy()),
                "actions": torch.from_numpy(self._actions[:n].copy()),
                "rewards": torch.from_numpy(self._rewards[:n].copy()),
                "dones": torch.from_numpy(self._dones[:n].copy()),
                "sources": torch.from_numpy(self.sources[:n].copy())}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` output into this (same-capacity) buffer."""
        if int(state["capacity"]) != self.capacity or int(state["obs_dim"]) != self.obs_dim:
            raise ValueError(f"buffer state of capacity {state['capacity']} x {state['obs_dim']} "
                             f"does not fit a buffer of {self.capacity} x {self.obs_dim}")
        n = int(state["size"])
        self._obs[:n] = state["obs"].numpy()
        self._next_obs[:n] = state["next_obs"].numpy()
        self._actions[:n] = state["actions"].numpy()
        self._rewards[:n] = state["rewards"].numpy()
        self._dones[:n] = state["dones"].numpy()
        self.sources[:n] = state["sources"].numpy()
        self.size, self.pos = n, int(state["pos"])

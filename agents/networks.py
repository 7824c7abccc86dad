"""Q-networks built from the ``policy.json`` "network" spec (CONTRACTS §C).

Layer names are part of the contract (verify's bound propagation walks them): every
network has ``trunk`` = Sequential(Linear, ReLU, Linear, ReLU, ...); then

* ``"q"``: ``head`` Linear(h, A);
* ``"dueling"``: ``value`` = Sequential(Linear(h, s), ReLU, Linear(s, 1)) and ``advantage`` =
  Sequential(Linear(h, s), ReLU, Linear(s, A)); Q = V + A − mean_a A;
* ``"c51"``: ``head`` Linear(h, A·n_atoms); Q = Σ softmax(logits)·support;
* ``"qr"``: ``head`` Linear(h, A·n_quantiles); Q = mean over quantiles.

``q_values(obs (N, obs_dim)) → (N, A)`` on every network; the distributional ones also
have ``dist(obs) → (N, A, n)`` (logits for c51, quantiles for qr).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["build_network", "default_spec", "dueling_aggregate", "QNetwork", "DuelingQNetwork",
           "C51Network", "QRNetwork"]

KINDS = ("q", "dueling", "c51", "qr")


def _trunk(obs_dim: int, hidden) -> nn.Sequential:
    layers, d = [], obs_dim
    for h in hidden:
        layers += [nn.Linear(d, int(h)), nn.ReLU()]
        d = int(h)
    return nn.Sequential(*layers)


def dueling_aggregate(value: torch.Tensor, advantage: torch.Tensor) -> torch.Tensor:
    """Q = V + A − mean_a A; value (N, 1), advantage (N, A) → (N, A)."""
    return value + advantage - advantage.mean(dim=-1, keepdim=True)


class QNetwork(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, hidden=(256, 256)):
        super().__init__()
        self.trunk = _trunk(obs_dim, hidden)
        self.head = nn.Linear(int(hidden[-1]), n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(obs))

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward(obs)


class DuelingQNetwork(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, hidden=(256, 256), stream_hidden: int = 128):
        super().__init__()
        h = int(hidden[-1])
        self.trunk = _trunk(obs_dim, hidden)
        self.value = nn.Sequential(nn.Linear(h, stream_hidden), nn.ReLU(), nn.Linear(stream_hidden, 1))
        self.advantage = nn.Sequential(nn.Linear(h, stream_hidden), nn.ReLU(),
                                       nn.Linear(stream_hidden, n_actions))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        z = self.trunk(obs)
        return dueling_aggregate(self.value(z), self.advantage(z))

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward(obs)


class C51Network(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, hidden, n_atoms: int, v_min: float, v_max: float):
        super().__init__()
        self.n_actions, self.n_atoms = n_actions, n_atoms
        self.trunk = _trunk(obs_dim, hidden)
        self.head = nn.Linear(int(hidden[-1]), n_actions * n_atoms)
        self.register_buffer("support", torch.linspace(float(v_min), float(v_max), n_atoms))

    def dist(self, obs: torch.Tensor) -> torch.Tensor:
        """Logits (N, A, n_atoms)."""
        return self.head(self.trunk(obs)).view(-1, self.n_actions, self.n_atoms)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (torch.softmax(self.dist(obs), dim=-1) * self.support).sum(-1)

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward(obs)


class QRNetwork(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, hidden, n_quantiles: int):
        super().__init__()
        self.n_actions, self.n_quantiles = n_actions, n_quantiles
        self.trunk = _trunk(obs_dim, hidden)
        self.head = nn.Linear(int(hidden[-1]), n_actions * n_quantiles)

    def dist(self, obs: torch.Tensor) -> torch.Tensor:
        """Quantiles (N, A, n_quantiles)."""
        return self.head(self.trunk(obs)).view(-1, self.n_actions, self.n_quantiles)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.dist(obs).mean(-1)

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward(obs)


def default_spec(kind: str = "dueling", obs_dim: int = 4, n_actions: int = 2, hidden=(256, 256),
                 stream_hidden: int = 128, n_atoms=None, v_min=None, v_max=None,
                 n_quantiles=None) -> dict:
    """A complete "network" dict of policy.json."""
    return {"kind": kind, "obs_dim": int(obs_dim), "n_actions": int(n_actions),
            "hidden": [int(h) for h in hidden], "stream_hidden": int(stream_hidden),
            "n_atoms": n_atoms, "v_min": v_min, "v_max": v_max, "n_quantiles": n_quantiles}


def build_network(spec: dict) -> nn.Module:
    """The network of a policy.json "network" dict; ValueError names a bad or missing key."""
    try:
        kind, obs_dim, n_actions = spec["kind"], int(spec["obs_dim"]), int(spec["n_actions"])
        hidden = [int(h) for h in spec["hidden"]]
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"network spec needs kind, obs_dim, n_actions and hidden: {err!r}") from None
    if not hidden or min(hidden) < 1 or obs_dim < 1 or n_actions < 1:
        raise ValueError(f"network spec has empty or non-positive sizes: {spec}")
    if kind == "q":
        return QNetwork(obs_dim, n_actions, hidden)
    if kind == "dueling":
        return DuelingQNetwork(obs_dim, n_actions, hidden, int(spec.get("stream_hidden") or 128))
    if kind == "c51":
        return C51Network(obs_dim, n_actions, hidden, int(spec["n_atoms"]), float(spec["v_min"]),
                          float(spec["v_max"]))
    if kind == "qr":
        return QRNetwork(obs_dim, n_actions, hidden, int(spec["n_quantiles"]))
    if kind == "actor-critic":
        from shieldkit.agents.ppo import build_actor_critic  # H2's module, loaded on demand
        return build_actor_critic(spec)
    raise ValueError(f"unknown network kind {kind!r}; expected one of {KINDS + ('actor-critic',)}")

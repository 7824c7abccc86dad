"""Load a trained policy from a run directory (CONTRACTS §C): ``policy.json`` + ``policy.pt``.

``load_policy(run_dir).act(obs)`` is the greedy learned policy alone (no teacher, no
shield), what verification and evaluation consume.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from shieldkit.agents.networks import build_network
from shieldkit.synthesis.errors import ShieldkitError

__all__ = ["PolicyError", "GreedyPolicy", "load_policy"]


class PolicyError(ShieldkitError):
    """A policy directory is missing, malformed or its weights do not fit its network spec."""


class GreedyPolicy:
    """Greedy policy of a Q- (or actor-critic) network in eval mode."""

    def __init__(self, network: torch.nn.Module, spec: dict, method: str = "unknown",
                 residual: dict | None = None):
        self.network = network.eval()
        self.spec = dict(spec)
        self.method = method
        #: residual mode: {"deltas", "max_force", "teacher"}; act() then returns the index k
        #: of the force correction Δu_k added to the fuzzy controller's force
        self.residual = residual
        self.obs_dim, self.n_actions = int(spec["obs_dim"]), int(spec["n_actions"])

    def q_values(self, obs) -> np.ndarray:
        """Q-values (N, A) (logits for actor-critic) of observations (N, obs_dim)."""
        o = np.asarray(obs, dtype=np.float32).reshape(-1, self.obs_dim)
        with torch.inference_mode():
            return self.network.q_values(torch.from_numpy(o)).numpy()

    def act(self, obs):
        """Greedy actions (N,) int64 of (N, obs_dim); an int for a single (obs_dim,) obs."""
        a = self.q_values(obs).argmax(axis=1)
        return int(a[0]) if np.ndim(obs) == 1 else a

    __call__ = act


def load_policy(run_dir: str | os.PathLike) -> GreedyPolicy:
    """Read ``run_dir/policy.json`` and ``run_dir/policy.pt`` (``weights_only=True``)."""
    d = Path(run_dir)
    pj, pt = d / "policy.json", d / "policy.pt"
    for p in (pj, pt):
        if not p.is_file():
            raise PolicyError(f"{p} not found: is {d} a finished training run?")
    try:
        meta = json.loads(pj.read_text(encoding="utf-8"))
        spec = meta["network"]
        net = build_network(spec)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise PolicyError(f"{pj} is not a valid policy description: {err}") from None
    try:
        state = torch.load(pt, map_location="cpu", weights_only=True)
        net.load_state_dict(state)
    except Exception as err:  # truncated file, wrong shapes or keys
        raise PolicyError(f"{pt} cannot be loaded into the network of {pj}: "
                          f"{str(err).splitlines()[0][:300]}") from None
    return GreedyPolicy(net, spec, str(meta.get("method", "unknown")), meta.get("residual"))

"""Proximal policy optimization (Schulman et al. 2017), clipped surrogate + GAE, SB3-shaped.

* :class:`PPOConfig` — hyper-parameters; defaults are the seed paper's Table 5 (lr 3e-4,
  minibatch 64, γ 0.99, λ 0.95, clip 0.2, 10 epochs, hidden 256).
* :class:`ActorCritic` — network kind ``"actor-critic"`` of CONTRACTS §C: ``trunk`` +
  ``actor`` (logits) and a separate ``critic_trunk`` + ``critic`` (V); greedy = argmax logits.
* :func:`ppo_losses` — the three loss terms of one minibatch (pure function).
* :class:`PPO` — network, optimizer and ``update`` over a finished rollout; ``predict``,
  ``save``, ``load``, ``learn``.  The training loop (episodes, teacher, shield, shaping,
  metrics, checkpoints) is :mod:`shieldkit.agents.ppo_train`; :func:`train_ppo` is its entry.

The actor and the critic share no parameters, and their gradients are clipped separately:
a shaped return of several hundred makes the value gradient orders of magnitude larger than
the policy gradient, and one joint clip would shrink the policy step to nothing.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from shieldkit.agents.checkpoints import CheckpointError, load_checkpoint, save_checkpoint
from shieldkit.agents.networks import _trunk, default_spec
from shieldkit.agents.ppo_config import PPOConfig

__all__ = ["PPOConfig", "ActorCritic", "build_actor_critic", "PPOLosses", "ppo_losses", "PPO",
           "train_ppo"]


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs with the contract's layer names."""

    def __init__(self, obs_dim: int, n_actions: int, hidden=(256, 256)):
        super().__init__()
        h = int(hidden[-1])
        self.trunk = _trunk(obs_dim, hidden)
        self.actor = nn.Linear(h, n_actions)
        self.critic_trunk = _trunk(obs_dim, hidden)
        self.critic = nn.Linear(h, 1)
        # Orthogonal init with a small policy head (Engstrom et al. 2020): the first policy is
        # near uniform and the first value estimates near zero.
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight, np.sqrt(2))
                nn.init.zeros_(m.bias)
        nn.init.orthogonal_(self.actor.weight, 0.01)
        nn.init.orthogonal_(self.critic.weight, 1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(self.trunk(obs))

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """Action logits (N, A) (CONTRACTS §C: greedy action = argmax)."""
        return self.forward(obs)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """V(s) (N,)."""
        return self.critic(self.critic_trunk(obs)).squeeze(-1)

    def logits_and_value(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward(obs), self.value(obs)


def build_actor_critic(spec: dict) -> ActorCritic:
    """The network of a policy.json ``{"kind": "actor-critic", ...}`` spec."""
    return ActorCritic(int(spec["obs_dim"]), int(spec["n_actions"]), [int(h) for h in spec["hidden"]])


class PPOLosses(NamedTuple):
    total: torch.Tensor  # scalar to minimize
    policy: torch.Tensor  # −E[min(ρA, clip(ρ, 1−ε, 1+ε)A)]
    value: torch.Tensor  # ½ E[(V − R)²]
    entropy: torch.Tensor  # E[H(π(·|s))]
    approx_kl: torch.Tensor  # E[(ρ − 1) − log ρ] (Schulman's low-variance estimator)
    clip_fraction: torch.Tensor  # share of samples with |ρ − 1| > ε


def ppo_losses(new_logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor,
               values: torch.Tensor, returns: torch.Tensor, entropy: torch.Tensor, clip: float,
               vf_coef: float = 0.5, ent_coef: float = 0.0) -> PPOLosses:
    """PPO's minibatch objective; every input (B,), ``advantages`` already normalized if wanted.

    total = policy + vf_coef · value − ent_coef · entropy.
    """
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    surr = torch.min(ratio * advantages, ratio.clamp(1.0 - clip, 1.0 + clip) * advantages)
    policy = -surr.mean()
    value = 0.5 * (values - returns).pow(2).mean()
    ent = entropy.mean()
    with torch.no_grad():
        kl = ((ratio - 1.0) - log_ratio).mean()
        frac = ((ratio - 1.0).abs() > clip).float().mean()
    total = policy + vf_coef * value - ent_coef * ent
    return PPOLosses(total, policy, value, ent, kl, frac)


class PPO:
    """PPO agent for ``obs_dim``-d observations and ``n_actions`` discrete actions."""

    def __init__(self, cfg: PPOConfig | None = None, obs_dim: int = 4, n_actions: int = 2, seed: int = 0):
        self.cfg = cfg = cfg or PPOConfig()
        self.obs_dim, self.n_actions = int(obs_dim), int(n_actions)
        torch.manual_seed(seed)
        self.spec = default_spec("actor-critic", obs_dim, n_actions, cfg.hidden)
        self.online = ActorCritic(obs_dim, n_actions, cfg.hidden)  # "online": the name train._finish reads
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr, eps=1e-5)
        self._actor_params = [*self.online.trunk.parameters(), *self.online.actor.parameters()]
        self._critic_params = [*self.online.critic_trunk.parameters(), *self.online.critic.parameters()]
        self.generator = torch.Generator().manual_seed(seed)
        self.n_updates = 0

    # ------------------------------------------------------------------ acting
    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Sample actions for a batch (N, obs_dim): (actions, argmax actions, logits, values)."""
        with torch.inference_mode():
            logits, v = self.online.logits_and_value(torch.as_tensor(obs, dtype=torch.float32))
            a = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.generator).squeeze(-1)
        return a.numpy(), logits.argmax(-1).numpy(), logits.numpy(), v.numpy()

    def values(self, obs: np.ndarray) -> np.ndarray:
        """V (N,) of observations (N, obs_dim)."""
        with torch.inference_mode():
            return self.online.value(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Greedy actions (N,) (evaluation)."""
        with torch.inference_mode():
            return self.online(torch.as_tensor(np.asarray(obs, np.float32))).argmax(-1).numpy()

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        """SB3 shape: ``(actions, None)``; a single (obs_dim,) observation gives a scalar action."""
        o = np.asarray(obs, np.float32)
        batch = o.reshape(-1, self.obs_dim)
        a = self.act_batch(batch) if deterministic else self.act(batch)[0]
        return (a[0] if o.ndim == 1 else a), None

    # ------------------------------------------------------------------ learning
    def update(self, data: dict[str, torch.Tensor], progress: float = 0.0) -> dict[str, float]:
        """``n_epochs`` passes of minibatch SGD over one rollout (dict of flat tensors: obs,
        actions, logprobs, advantages, returns). ``progress`` ∈ [0, 1] drives the linear
        schedules. Returns mean loss terms of the last epoch."""
        cfg = self.cfg
        frac = 1.0 - min(max(progress, 0.0), 1.0)
        lr = cfg.lr * (frac if cfg.lr_schedule == "linear" else 1.0)
        clip = cfg.clip * (frac if cfg.clip_schedule == "linear" else 1.0)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        n = data["obs"].shape[0]
        stats: dict[str, list] = {}
        for _ in range(cfg.n_epochs):
            stats = {k: [] for k in PPOLosses._fields}
            perm = torch.randperm(n, generator=self.generator)
            for i in range(0, n, cfg.batch_size):
                mb = perm[i:i + cfg.batch_size]
                logits, v = self.online.logits_and_value(data["obs"][mb])
                logp_all = torch.log_softmax(logits, -1)
                new_logp = logp_all.gather(1, data["actions"][mb, None]).squeeze(1)
                entropy = -(logp_all.exp() * logp_all).sum(-1)
                adv = data["advantages"][mb]
                if cfg.normalize_advantages and len(mb) > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                out = ppo_losses(new_logp, data["logprobs"][mb], adv, v, data["returns"][mb],
                                 entropy, clip, cfg.vf_coef, cfg.ent_coef)
                self.optimizer.zero_grad(set_to_none=True)
                out.total.backward()
                if cfg.max_grad_norm is not None:
                    nn.utils.clip_grad_norm_(self._actor_params, cfg.max_grad_norm)
                    nn.utils.clip_grad_norm_(self._critic_params, cfg.max_grad_norm)
                self.optimizer.step()
                for k, val in zip(PPOLosses._fields, out, strict=True):
                    stats[k].append(val.item())
            if cfg.target_kl is not None and np.mean(stats["approx_kl"]) > cfg.target_kl:
                break
        self.n_updates += 1
        return {k: float(np.mean(v)) for k, v in stats.items()}

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {"spec": json.dumps(self.spec), "cfg": self.cfg.model_dump_json(),
                "online": self.online.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state(), "n_updates": self.n_updates}

    def load_state_dict(self, s: dict) -> None:
        if json.loads(s["spec"]) != self.spec:
            raise CheckpointError(f"checkpoint network {s['spec']} does not fit this agent's "
                                  f"{json.dumps(self.spec)}")
        self.online.load_state_dict(s["online"])
        self.optimizer.load_state_dict(s["optimizer"])
        self.generator.set_state(s["generator"])
        self.n_updates = int(s["n_updates"])

    def save(self, path: str | os.PathLike) -> Path:
        """Atomic save of network, optimizer and sampler state."""
        return save_checkpoint(path, self.state_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> PPO:
        """Rebuild an agent from :meth:`save` (``torch.load(weights_only=True)``)."""
        s = load_checkpoint(path)
        try:
            cfg = PPOConfig.model_validate_json(s["cfg"])
            spec = json.loads(s["spec"])
        except (KeyError, ValueError) as err:
            raise CheckpointError(f"{path} is not a PPO save: {err}") from None
        agent = cls(cfg, spec["obs_dim"], spec["n_actions"])
        agent.load_state_dict(s)
        return agent

    def learn(self, episodes: int, artifact=None, out="runs/ppo", seed: int = 0,
              progress: bool = False, train_cfg=None):
        """Train this agent for ``episodes`` episodes into run directory ``out``."""
        from shieldkit.agents.ppo_train import run_ppo
        return run_ppo(artifact, train_cfg, episodes, seed, out, resume=False, progress=progress, agent=self)


def train_ppo(artifact=None, cfg=None, episodes: int = 100, seed: int = 42, out="runs/ppo",
              resume: bool = True, progress: bool = True):
    """``train(method="ppo", ...)`` (CONTRACTS §D); see :func:`shieldkit.agents.ppo_train.run_ppo`."""
    from shieldkit.agents.ppo_train import run_ppo
    return run_ppo(artifact, cfg, episodes, seed, out, resume=resume, progress=progress)

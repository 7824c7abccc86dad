"""One value-based agent; DQN, DDQN, dueling DDQN, PER, C51, QR-DQN and the hybrid D3QN are
presets of its flags (:data:`shieldkit.agents.config.PRESETS`). SB3-shaped API:
``learn``, ``predict``, ``save``, ``load``.

Hot path: ``greedy`` writes the observation into a preallocated (1, obs_dim) tensor and runs
one forward pass; ``update`` samples a Batch, makes one AdamW step and a Polyak update. For
the "q" and "dueling" networks without the Lyapunov/Lipschitz terms the gradient is computed
without autograd (:mod:`shieldkit.agents.mlp_grad`, bit-identical), and the clip and the
fused AdamW kernel are called directly (the same kernels as ``clip_grad_norm_`` and
``AdamW.step``, without their per-call Python bookkeeping).
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from shieldkit.agents import distributional as dist
from shieldkit.agents.buffers import SOURCE_CODE, ReplayBuffer
from shieldkit.agents.checkpoints import CheckpointError, load_checkpoint, save_checkpoint
from shieldkit.agents.config import AgentConfig, LossConfig
from shieldkit.agents.losses import (
    double_dqn_target,
    dqn_target,
    huber_td,
    lyapunov_hinge,
    soft_update_,
    spectral_penalty,
    teacher_margin_loss,
)
from shieldkit.agents.mlp_grad import MLPGrad
from shieldkit.agents.networks import build_network, default_spec

__all__ = ["ValueAgent"]

_TEACHER = SOURCE_CODE["teacher"]


class ValueAgent:
    """Value agent on ``obs_dim``-d observations and ``n_actions`` discrete actions.

    ``cfg`` must be resolved (no ``None`` flags; see ``config.resolve``). ``admissible_fn``
    maps obs (B, obs_dim) ndarray → (B, A) bool (the artifact's cell tables); it is only
    used by the Lyapunov hinge.
    """

    def __init__(self, cfg: AgentConfig, obs_dim: int = 4, n_actions: int = 2, seed: int = 0,
                 losses: LossConfig | None = None, admissible_fn=None):
        if None in (cfg.double, cfg.dueling, cfg.per, cfg.distributional):
            raise ValueError("AgentConfig has unresolved flags; call config.resolve(method, cfg)")
        self.cfg, self.losses = cfg, losses or LossConfig()
        self.obs_dim, self.n_actions = int(obs_dim), int(n_actions)
        self.admissible_fn = admissible_fn
        torch.manual_seed(seed)
        kind = {"c51": "c51", "qr": "qr"}.get(cfg.distributional, "dueling" if cfg.dueling else "q")
        self.spec = default_spec(kind, obs_dim, n_actions, cfg.hidden, cfg.stream_hidden,
                                 n_atoms=cfg.n_atoms if kind == "c51" else None,
                                 v_min=cfg.v_min if kind == "c51" else None,
                                 v_max=cfg.v_max if kind == "c51" else None,
                                 n_quantiles=cfg.n_quantiles if kind == "qr" else None)
        self.online = build_network(self.spec)
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.optimizer = torch.optim.AdamW(self.online.parameters(), lr=cfg.lr,
                                           weight_decay=cfg.weight_decay, fused=True)
        self._online_params = list(self.online.parameters())
        self._target_params = list(self.target.parameters())
        fast = MLPGrad.supports(self.online)
        self._grad_online = MLPGrad(self.online) if fast else None
        self._grad_target = MLPGrad(self.target) if fast else None
        if cfg.per:
            from shieldkit.agents.per import PrioritizedReplay
            self.buffer = PrioritizedReplay(cfg.buffer_size, obs_dim, alpha=cfg.per_alpha,
                                            beta0=cfg.per_beta0, beta_steps=cfg.per_beta_steps)
        else:
            self.buffer = ReplayBuffer(cfg.buffer_size, obs_dim)
        self.generator = torch.Generator().manual_seed(seed)
        self._obs_t = torch.zeros(1, obs_dim)
        self._obs_np = self._obs_t.numpy()  # same memory: writing here feeds the network
        if kind == "qr":
            self._taus = dist.quantile_midpoints(cfg.n_quantiles)
        self.n_updates = 0

    # ------------------------------------------------------------------ acting
    def greedy(self, obs: np.ndarray) -> int:
        """argmax_a Q(obs, a) for one observation (obs_dim,)."""
        self._obs_np[0] = obs
        if self._grad_online is not None:  # the same kernels without the module calls (~30 µs less)
            with torch.no_grad():
                return int(self._grad_online.q(self._obs_t).argmax())
        with torch.inference_mode():
            return int(self.online(self._obs_t).argmax())

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q (N, A) of observations (N, obs_dim)."""
        with torch.inference_mode():
            return self.online.q_values(torch.as_tensor(np.asarray(obs, np.float32))).numpy()

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Greedy actions (N,) int64 of observations (N, obs_dim) (evaluation)."""
        return self.q_values(obs).argmax(axis=1)

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        """SB3 shape: ``(actions, None)``; a single (obs_dim,) observation gives an int array."""
        o = np.asarray(obs, np.float32)
        a = self.act_batch(o.reshape(-1, self.obs_dim))
        return (a[0] if o.ndim == 1 else a), None

    # ------------------------------------------------------------------ learning
    def _loss(self, b):
        cfg = self.cfg
        kind = self.spec["kind"]
        r, d = b.rewards, b.dones
        ar = torch.arange(b.actions.shape[0])
        if kind in ("q", "dueling"):
            q = self.online(b.obs)
            with torch.no_grad():
                nt = self.target(b.next_obs)
                y = (double_dqn_target(r, d, self.online(b.next_obs), nt, cfg.gamma) if cfg.double
                     else dqn_target(r, d, nt, cfg.gamma))
            per_sample, td = huber_td(q[ar, b.actions], y)
            prio = td.abs()
        elif kind == "c51":
            logits = self.online.dist(b.obs)
            q = (torch.softmax(logits, -1) * self.online.support).sum(-1)
            with torch.no_grad():
                nl = self.target.dist(b.next_obs)
                nq = self.online(b.next_obs) if cfg.double else (torch.softmax(nl, -1) * self.target.support).sum(-1)
                probs = torch.softmax(nl[ar, nq.argmax(1)], -1)
                tgt = dist.c51_project(probs, r, d, cfg.gamma, self.online.support)
            per_sample = dist.c51_loss(logits[ar, b.actions], tgt, reduction="none")
            prio = per_sample.detach()
        else:  # qr
            quant = self.online.dist(b.obs)
            q = quant.mean(-1)
            with torch.no_grad():
                nquant = self.target.dist(b.next_obs)
                nq = self.online(b.next_obs) if cfg.double else nquant.mean(-1)
                tgt = dist.quantile_target(nquant[ar, nq.argmax(1)], r, d, cfg.gamma)
            per_sample = dist.quantile_huber_loss(quant[ar, b.actions], tgt, self._taus,
                                                  reduction="none")
            prio = per_sample.detach()
        loss = (b.weights * per_sample).mean()
        lc = self.losses
        if lc.teacher_margin > 0:
            src = torch.from_numpy(self.buffer.sources[b.indices.numpy()])
            mask = (src == _TEACHER).to(q.dtype)
            loss = loss + lc.teacher_margin * teacher_margin_loss(q, b.actions, mask, lc.margin)
        if lc.lyapunov > 0 and self.admissible_fn is not None:
            adm = torch.from_numpy(self.admissible_fn(b.obs.numpy()))
            loss = loss + lc.lyapunov * lyapunov_hinge(q, adm, lc.lyapunov_margin)
        if lc.lipschitz > 0:
            loss = loss + lc.lipschitz * spectral_penalty(self.online)
        return loss, q, prio

    def _manual_ok(self) -> bool:
        """The autograd-free step covers the plain losses (TD Huber + teacher margin)."""
        lc = self.losses
        return (self._grad_online is not None and lc.lipschitz == 0
                and not (lc.lyapunov > 0 and self.admissible_fn is not None))

    @torch.no_grad()
    def _manual_grads(self, b):
        """Loss, Q (B, A) and |TD| (B,) of batch ``b``; writes the online ``.grad`` directly.

        Same numbers as ``_loss`` + ``backward`` (module doc of mlp_grad): the Huber term's
        gradient is clamp(q_a − y, ±1) · w/B at the taken action, the margin term's is
        +c at argmax_a(Q + l) and −c at the teacher action, c = λ·mask/Σmask.
        """
        cfg, lc = self.cfg, self.losses
        saved = {}
        n = b.obs.shape[0]
        if cfg.double:  # one online pass on [obs; next_obs]: row blocks do not mix in a matmul
            q_both = self._grad_online.q(torch.cat((b.obs, b.next_obs)), saved)
            q = q_both[:n]
            y = double_dqn_target(b.rewards, b.dones, q_both[n:], self._grad_target.q(b.next_obs),
                                  cfg.gamma)
        else:
            q = self._grad_online.q(b.obs, saved)
            y = dqn_target(b.rewards, b.dones, self._grad_target.q(b.next_obs), cfg.gamma)
        ai = b.actions.unsqueeze(1)
        qa = q.gather(1, ai).squeeze(1)
        loss = (b.weights * F.smooth_l1_loss(qa, y, reduction="none")).mean()
        x = qa - y
        # autograd: mean → 1/B, times the weights, smooth_l1_backward → x·g inside ±1, ±g outside
        g_a = x.clamp(-1.0, 1.0).mul_(b.weights * (1.0 / n)).unsqueeze(1)
        gq = torch.zeros_like(q)
        if lc.teacher_margin > 0:
            src = torch.from_numpy(self.buffer.sources[b.indices.numpy()])
            mask = (src == _TEACHER).to(q.dtype)
            l = torch.full_like(q, lc.margin).scatter_(1, ai, 0.0)
            mv, mi = (q + l).max(dim=1, keepdim=True)
            den = mask.sum().clamp(min=1.0)
            loss = loss + lc.teacher_margin * (((mv.squeeze(1) - qa) * mask).sum() / den)
            c = ((torch.full((), lc.teacher_margin) / den) * mask).unsqueeze(1)
            # autograd sums the gather's (−c), the max's (+c) and the Huber term's, in this order
            gq.scatter_add_(1, ai, -c).scatter_add_(1, mi, c)
        gq.scatter_add_(1, ai, g_a)
        self._grad_online.backward_(gq, saved)
        return loss, q, (x.abs() if cfg.per else None)

    @torch.no_grad()
    def _clip_and_step(self) -> None:
        """``clip_grad_norm_(foreach)`` and one fused AdamW step, as the library computes them."""
        params = self._online_params
        grads = [p.grad for p in params]
        if self.cfg.max_grad_norm is not None:
            total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
            torch._foreach_mul_(grads, torch.clamp(self.cfg.max_grad_norm / (total + 1e-6), max=1.0))
        opt = self.optimizer
        if len(opt.state) < len(params):  # first step (or a reset state): let AdamW build it
            opt.step()
            return
        g = opt.param_groups[0]
        states = [opt.state[p] for p in params]
        steps = [s["step"] for s in states]
        torch._foreach_add_(steps, 1)
        torch._fused_adamw_(params, grads, [s["exp_avg"] for s in states],
                            [s["exp_avg_sq"] for s in states], [], steps, amsgrad=False,
                            lr=g["lr"], beta1=g["betas"][0], beta2=g["betas"][1],
                            weight_decay=g["weight_decay"], eps=g["eps"], maximize=False,
                            grad_scale=None, found_inf=None)

    def update(self) -> tuple[torch.Tensor, torch.Tensor]:
        """One gradient step on a sampled batch and a soft target update.

        Returns (loss, mean Q of the batch) as 0-d tensors (no sync to Python here).
        """
        b = self.buffer.sample(self.cfg.batch_size, self.generator)
        if self._manual_ok():
            loss, q, prio = self._manual_grads(b)
        else:
            loss, q, prio = self._loss(b)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        self._clip_and_step()
        soft_update_(self._target_params, self._online_params, self.cfg.tau)
        if self.cfg.per:
            self.buffer.update_priorities(b.indices, prio.numpy())
        self.n_updates += 1
        return loss.detach(), q.detach().mean()

    # ------------------------------------------------------------------ state
    def state_dict(self, include_buffer: bool = True) -> dict:
        s = {"spec": json.dumps(self.spec), "cfg": self.cfg.model_dump_json(),
             "online": self.online.state_dict(), "target": self.target.state_dict(),
             "optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state(),
             "n_updates": self.n_updates}
        if include_buffer:
            s["buffer"] = self.buffer.state_dict()
        return s

    def load_state_dict(self, s: dict) -> None:
        if json.loads(s["spec"]) != self.spec:
            raise CheckpointError(f"checkpoint network {s['spec']} does not fit this agent's "
                                  f"{json.dumps(self.spec)}")
        self.online.load_state_dict(s["online"])
        self.target.load_state_dict(s["target"])
        self.optimizer.load_state_dict(s["optimizer"])
        self.generator.set_state(s["generator"])
        self.n_updates = int(s["n_updates"])
        if "buffer" in s:
            self.buffer.load_state_dict(s["buffer"])

    def save(self, path: str | os.PathLike, include_buffer: bool = False) -> Path:
        """Atomic save of networks, optimizer, sampler state and (optionally) the buffer."""
        return save_checkpoint(path, self.state_dict(include_buffer))

    @classmethod
    def load(cls, path: str | os.PathLike, losses: LossConfig | None = None) -> ValueAgent:
        """Rebuild an agent from :meth:`save` (``torch.load(weights_only=True)``)."""
        s = load_checkpoint(path)
        try:
            cfg = AgentConfig.model_validate_json(s["cfg"])
            spec = json.loads(s["spec"])
        except (KeyError, ValueError) as err:
            raise CheckpointError(f"{path} is not a value-agent save: {err}") from None
        agent = cls(cfg, spec["obs_dim"], spec["n_actions"], losses=losses)
        agent.load_state_dict(s)
        return agent

    def learn(self, episodes: int, artifact=None, out=None, seed: int = 0, progress: bool = False,
              method: str = "custom", train_cfg=None):
        """Train this agent for ``episodes`` episodes (see :func:`shieldkit.agents.train.train`)."""
        from shieldkit.agents.train import train
        return train(method=method, artifact=artifact, cfg=train_cfg, episodes=episodes, seed=seed,
                     out=out, resume=False, progress=progress, agent=self)

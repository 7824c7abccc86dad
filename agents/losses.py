"""TD targets and loss terms of the value agent: pure torch functions, no state.

Shapes: B = batch, A = actions. ``dones`` is 1 for a termination only (a truncation
bootstraps). Every target is computed without gradient by the caller.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.nn.functional as F

__all__ = ["dqn_target", "double_dqn_target", "huber_td", "soft_update_", "teacher_margin_loss",
           "lyapunov_hinge", "spectral_penalty"]


def dqn_target(rewards, dones, next_q_target, gamma: float) -> torch.Tensor:
    """y = r + γ(1 − d) max_a Q_target(s′, a); (B,), (B,), (B, A) → (B,)."""
    return rewards + gamma * (1.0 - dones) * next_q_target.max(dim=1).values


def double_dqn_target(rewards, dones, next_q_online, next_q_target, gamma: float) -> torch.Tensor:
    """y = r + γ(1 − d) Q_target(s′, argmax_a Q_online(s′, a)) (van Hasselt et al. 2016)."""
    a_star = next_q_online.argmax(dim=1, keepdim=True)
    return rewards + gamma * (1.0 - dones) * next_q_target.gather(1, a_star).squeeze(1)


def huber_td(q_taken, target) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample Huber loss (δ = 1) and TD error target − Q; both (B,)."""
    return F.smooth_l1_loss(q_taken, target, reduction="none"), (target - q_taken).detach()


@torch.no_grad()
def soft_update_(target_params: Iterable[torch.Tensor], online_params: Iterable[torch.Tensor],
                 tau: float) -> None:
    """In place θ_target ← (1 − τ) θ_target + τ θ_online (Polyak averaging)."""
    t, o = list(target_params), list(online_params)
    torch._foreach_mul_(t, 1.0 - tau)
    torch._foreach_add_(t, o, alpha=tau)


def teacher_margin_loss(q, teacher_actions, mask, margin: float) -> torch.Tensor:
    """DQfD large-margin loss (Hester et al. 2018) on teacher transitions.

    J_E = max_a [Q(s, a) + l(a_E, a)] − Q(s, a_E), l = ``margin`` for a ≠ a_E and 0 for a_E;
    averaged over rows with ``mask`` = 1 (B,) float; 0 when no row is a teacher row.
    q (B, A), teacher_actions (B,) int64.
    """
    l = torch.full_like(q, margin)
    l.scatter_(1, teacher_actions.unsqueeze(1), 0.0)
    j = (q + l).max(dim=1).values - q.gather(1, teacher_actions.unsqueeze(1)).squeeze(1)
    return (j * mask).sum() / mask.sum().clamp(min=1.0)


def lyapunov_hinge(q, admissible, margin: float) -> torch.Tensor:
    """Hinge pushing every non-admissible action's value ``margin`` below the best admissible one.

    q (B, A); admissible (B, A) bool from the artifact's cell tables. Rows where every or no
    action is admissible contribute 0. Returns the mean over the batch.
    """
    neg_inf = torch.finfo(q.dtype).min
    best_ok = torch.where(admissible, q, neg_inf).max(dim=1, keepdim=True).values
    viol = torch.relu(q - best_ok + margin) * (~admissible)
    both = admissible.any(dim=1, keepdim=True) & (~admissible).any(dim=1, keepdim=True)
    return (viol * both).sum(dim=1).mean()


def spectral_penalty(module: torch.nn.Module) -> torch.Tensor:
    """Σ ‖W‖₂² over the Linear layers (the product of the ‖W‖₂ bounds the Lipschitz constant)."""
    norms = [torch.linalg.matrix_norm(m.weight, ord=2) ** 2
             for m in module.modules() if isinstance(m, torch.nn.Linear)]
    return torch.stack(norms).sum()

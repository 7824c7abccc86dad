"""Distributional value targets and losses: C51 (Bellemare et al. 2017) and QR-DQN (Dabney et al. 2018).

Pure torch functions with plain arguments; no state, no networks.  The value agent
computes the next-state distribution of the greedy action (online or target net,
Double-DQN style or not — its choice) and hands it here.

C51 usage (one gradient step)::

    support = c51_support(v_min, v_max, n_atoms)                  # (N,)
    with torch.no_grad():
        target = c51_project(next_probs, rewards, dones, gamma, support)   # (B, N)
    loss_b = c51_loss(logits_taken, target, reduction="none")     # (B,) cross-entropy
    loss = (weights * loss_b).mean()                              # PER weights, or plain .mean()

QR-DQN usage::

    taus = quantile_midpoints(n_quantiles)                        # (N,)
    with torch.no_grad():
        target = quantile_target(next_quantiles, rewards, dones, gamma)    # (B, N')
    loss_b = quantile_huber_loss(pred_taken, target, taus, kappa=1.0, reduction="none")

``dones`` means *termination* only (a truncated episode still has a future, so the
caller bootstraps it).  For n-step returns pass ``gamma ** n`` and the n-step reward.
The per-sample losses (``reduction="none"``) are the PER priorities for these methods.
"""

from __future__ import annotations

import torch

__all__ = [
    "c51_support",
    "c51_project",
    "c51_loss",
    "quantile_midpoints",
    "quantile_target",
    "quantile_huber_loss",
]


def _reduce(loss: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "mean":
        return loss.mean()
    if reduction == "sum":
        return loss.sum()
    if reduction == "none":
        return loss
    raise ValueError(f"reduction: expected 'mean', 'sum' or 'none', got {reduction!r}")


def c51_support(v_min: float, v_max: float, n_atoms: int = 51) -> torch.Tensor:
    """Atom locations z_i = v_min + i Δz, Δz = (v_max − v_min)/(N − 1); shape (N,) float32."""
    if not v_max > v_min or n_atoms < 2:
        raise ValueError(f"c51_support: need v_max > v_min and n_atoms >= 2, got {v_min}, {v_max}, {n_atoms}")
    return torch.linspace(float(v_min), float(v_max), int(n_atoms), dtype=torch.float32)


def c51_project(next_probs: torch.Tensor, rewards: torch.Tensor, dones: torch.Tensor,
                gamma: float, support: torch.Tensor) -> torch.Tensor:
    """Projected distributional Bellman target Φ T̂ Z (Bellemare et al. 2017, Algorithm 1).

    Each atom z_j of the next-state distribution moves to T̂z_j = r + γ (1 − done) z_j,
    clipped to [v_min, v_max], and its probability p_j is split between the two
    neighbouring atoms of the fixed support in proportion to closeness
    (b = (T̂z_j − v_min)/Δz, l = ⌊b⌋, u = ⌈b⌉: m_l += p_j (u − b), m_u += p_j (b − l);
    when b lands exactly on an atom, l = u and the whole p_j goes there).

    Args:
        next_probs: (B, N) probabilities of the next state's chosen action (rows sum to 1).
        rewards: (B,) rewards.
        dones: (B,) 1 for termination (no bootstrap), 0 otherwise.
        gamma: discount.
        support: (N,) equally spaced atoms (see :func:`c51_support`).

    Returns:
        (B, N) target probabilities; every row keeps the mass of ``next_probs``.
    """
    p = torch.as_tensor(next_probs)
    z = torch.as_tensor(support, dtype=p.dtype)
    B, N = p.shape
    if z.shape != (N,):
        raise ValueError(f"c51_project: support has shape {tuple(z.shape)}, expected ({N},)")
    r = torch.as_tensor(rewards, dtype=p.dtype).reshape(B, 1)
    d = torch.as_tensor(dones, dtype=p.dtype).reshape(B, 1)
    v_min, v_max = float(z[0]), float(z[-1])
    dz = (v_max - v_min) / (N - 1)
    tz = (r + gamma * (1.0 - d) * z.reshape(1, N)).clamp(v_min, v_max)
    b = (tz - v_min) / dz
    # Rounding can put b a hair outside [0, N-1]; the clamp keeps l, u valid indices.
    b = b.clamp(0.0, N - 1)
    lo = b.floor().long()
    up = b.ceil().long()
    w_up = b - lo.to(p.dtype)  # 0 when b is an atom, then lo == up and w_lo = 1 takes it all
    w_lo = 1.0 - w_up
    out = torch.zeros_like(p)
    # Flatten to one index space so a single scatter_add handles every row at once.
    offset = (torch.arange(B) * N).reshape(B, 1)
    out.view(-1).scatter_add_(0, (lo + offset).view(-1), (p * w_lo).reshape(-1))
    out.view(-1).scatter_add_(0, (up + offset).view(-1), (p * w_up).reshape(-1))
    return out


def c51_loss(logits: torch.Tensor, target_probs: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """Cross-entropy −Σ_i m_i log p_i between the projected target and the predicted distribution.

    Args:
        logits: (B, N) unnormalized log-probabilities of the taken action (gradient flows here).
        target_probs: (B, N) the projected target (treated as a constant).
        reduction: "mean" (scalar), "sum", or "none" ((B,) per-sample; PER priorities).
    """
    logp = torch.log_softmax(logits, dim=-1)
    loss = -(target_probs.detach() * logp).sum(dim=-1)
    return _reduce(loss, reduction)


def quantile_midpoints(n_quantiles: int) -> torch.Tensor:
    """Quantile fractions τ̂_i = (2i + 1) / (2N), i = 0..N−1; shape (N,) float32."""
    if n_quantiles < 1:
        raise ValueError(f"quantile_midpoints: n_quantiles must be >= 1, got {n_quantiles}")
    i = torch.arange(int(n_quantiles), dtype=torch.float32)
    return (2 * i + 1) / (2 * n_quantiles)


def quantile_target(next_quantiles: torch.Tensor, rewards: torch.Tensor, dones: torch.Tensor,
                    gamma: float) -> torch.Tensor:
    """Bellman target quantiles r + γ (1 − done) θ_j(s′, a*): (B, N′) from (B, N′), (B,), (B,)."""
    q = torch.as_tensor(next_quantiles)
    r = torch.as_tensor(rewards, dtype=q.dtype).reshape(-1, 1)
    d = torch.as_tensor(dones, dtype=q.dtype).reshape(-1, 1)
    return r + gamma * (1.0 - d) * q


def quantile_huber_loss(pred: torch.Tensor, target: torch.Tensor, taus: torch.Tensor,
                        kappa: float = 1.0, reduction: str = "mean") -> torch.Tensor:
    """Quantile Huber loss of QR-DQN (Dabney et al. 2018, eq. 10).

    With u_ij = target_j − pred_i and the Huber loss
    L_κ(u) = ½u² if |u| ≤ κ else κ(|u| − ½κ), the per-sample loss is
    Σ_i (1/N′) Σ_j |τ_i − 1{u_ij < 0}| · L_κ(u_ij) / κ.
    (κ = 0 gives the plain quantile regression loss |τ − 1{u<0}| |u|.)

    Args:
        pred: (B, N) predicted quantiles of the taken action (gradient flows here).
        target: (B, N′) target quantiles (treated as a constant).
        taus: (N,) quantile fractions of ``pred`` (see :func:`quantile_midpoints`).
        kappa: Huber threshold ≥ 0.
        reduction: "mean" over the batch (scalar), "sum", or "none" ((B,)).
    """
    if kappa < 0:
        raise ValueError(f"quantile_huber_loss: kappa must be >= 0, got {kappa}")
    tau = torch.as_tensor(taus, dtype=pred.dtype).reshape(1, -1, 1)
    if tau.shape[1] != pred.shape[1]:
        raise ValueError(f"quantile_huber_loss: {tau.shape[1]} taus for {pred.shape[1]} quantiles")
    u = target.detach().unsqueeze(1) - pred.unsqueeze(2)  # (B, N, N')
    abs_u = u.abs()
    if kappa > 0:
        huber = torch.where(abs_u <= kappa, 0.5 * u.pow(2), kappa * (abs_u - 0.5 * kappa)) / kappa
    else:
        huber = abs_u
    weight = (tau - (u.detach() < 0).to(pred.dtype)).abs()
    loss = (weight * huber).mean(dim=2).sum(dim=1)  # mean over targets j, sum over quantiles i
    return _reduce(loss, reduction)

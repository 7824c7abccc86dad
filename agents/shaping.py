"""Reward shaping: the paper's Eq. 14 and a true potential-based mode (DESIGN §9).

Eq. 14 (``mode="eq14"``), on the state reached s' = (x, ẋ, θ, θ̇) at step t (1-based)::

    r = r_base·r_env + w_θ(1 − |θ|/θ_s) + w_θ̇(1 − |θ̇|/θ̇_s) + w_x(1 − |x|/x_s) + w_t·t
        + penalty·[terminated] + success_bonus·[t == success_steps]

The penalty is paid on a termination only (pole fell or cart left the track), never on a
time-limit truncation. ``r_env`` is CartPole's +1, so the first term is r_base.

Potential mode (``mode="potential"``): r = r_env + γΦ(s')·(1 − terminated) − Φ(s) with
Φ(s) = w_θ(1 − |θ|/θ_s) + w_θ̇(1 − |θ̇|/θ̇_s) + w_x(1 − |x|/x_s). A terminal state has
Φ = 0, so over an episode Σ γ^k F_k = γ^T Φ(s_T) − Φ(s_0) (Ng et al. 1999), and the optimal
policy is unchanged. ``mode="none"`` returns the env reward.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["ShapingConfig", "shape", "shape_batch", "potential"]


class ShapingConfig(BaseModel):
    """Coefficients of Eq. 14 (DESIGN §9 defaults); every one configurable."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Literal["eq14", "potential", "none"] = "eq14"
    r_base: float = 1.0
    w_theta: float = 2.0
    theta_scale: float = Field(0.5, gt=0, description="rad")
    w_theta_dot: float = 1.5
    theta_dot_scale: float = Field(2.0, gt=0, description="rad/s")
    w_pos: float = 0.5
    pos_scale: float = Field(1.0, gt=0, description="m")
    w_time: float = 0.005
    penalty: float = -20.0
    success_bonus: float = 100.0
    success_steps: int = Field(500, ge=1)
    gamma: float = Field(0.99, gt=0, le=1)


def potential(cfg: ShapingConfig, obs: np.ndarray) -> np.ndarray:
    """Φ(s) of obs (..., 4) → (...,): the three state terms of Eq. 14 (dimensionless)."""
    obs = np.asarray(obs, dtype=np.float64)
    x, th, thd = obs[..., 0], obs[..., 2], obs[..., 3]
    return (cfg.w_theta * (1.0 - np.abs(th) / cfg.theta_scale)
            + cfg.w_theta_dot * (1.0 - np.abs(thd) / cfg.theta_dot_scale)
            + cfg.w_pos * (1.0 - np.abs(x) / cfg.pos_scale))


def shape_batch(cfg: ShapingConfig, obs, next_obs, reward, terminated, truncated, t) -> np.ndarray:
    """Shaped rewards of N transitions: obs, next_obs (N, 4); reward, terminated, truncated,
    t (N,) with t the 1-based step index of the transition. Returns (N,) float64.

    ``truncated`` is accepted for symmetry: truncation changes nothing (no penalty).
    """
    reward = np.asarray(reward, dtype=np.float64)
    term = np.asarray(terminated, dtype=bool)
    t = np.asarray(t)
    if cfg.mode == "none":
        return reward.copy()
    if cfg.mode == "potential":
        phi_next = np.where(term, 0.0, potential(cfg, next_obs))
        return reward + cfg.gamma * phi_next - potential(cfg, obs)
    r = cfg.r_base * reward + potential(cfg, next_obs) + cfg.w_time * t
    r = r + np.where(term, cfg.penalty, 0.0)
    return r + np.where(t == cfg.success_steps, cfg.success_bonus, 0.0)


def shape(cfg: ShapingConfig, obs, next_obs, reward: float, terminated: bool, truncated: bool,
          t: int) -> float:
    """One transition's shaped reward (scalar loop version of :func:`shape_batch`)."""
    if cfg.mode == "none":
        return float(reward)
    x, th, thd = float(next_obs[0]), float(next_obs[2]), float(next_obs[3])
    phi_next = (cfg.w_theta * (1.0 - abs(th) / cfg.theta_scale)
                + cfg.w_theta_dot * (1.0 - abs(thd) / cfg.theta_dot_scale)
                + cfg.w_pos * (1.0 - abs(x) / cfg.pos_scale))
    if cfg.mode == "potential":
        phi = (cfg.w_theta * (1.0 - abs(float(obs[2])) / cfg.theta_scale)
               + cfg.w_theta_dot * (1.0 - abs(float(obs[3])) / cfg.theta_dot_scale)
               + cfg.w_pos * (1.0 - abs(float(obs[0])) / cfg.pos_scale))
        return float(reward) + (0.0 if terminated else cfg.gamma * phi_next) - phi
    r = cfg.r_base * float(reward) + phi_next + cfg.w_time * t
    if terminated:
        r += cfg.penalty
    if t == cfg.success_steps:
        r += cfg.success_bonus
    return r

"""PPO hyper-parameters (``[train.ppo]``), free of torch so that reading a config does not load it."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class PPOConfig(BaseModel):
    """PPO hyper-parameters (``[train.ppo]``); Table 5 of the seed paper by default."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    lr: float = Field(3e-4, gt=0)
    lr_schedule: Literal["constant", "linear"] = Field("constant", description="linear: to 0 over the run's episodes")
    batch_size: int = Field(64, ge=1, description="minibatch size")
    n_epochs: int = Field(10, ge=1)
    gamma: float = Field(0.99, gt=0, le=1)
    gae_lambda: float = Field(0.95, ge=0, le=1)
    clip: float = Field(0.2, gt=0)
    clip_schedule: Literal["constant", "linear"] = "constant"
    ent_coef: float = Field(0.0, ge=0)
    vf_coef: float = Field(0.5, ge=0)
    max_grad_norm: float | None = Field(0.5, gt=0, description="per network (actor, critic)")
    normalize_advantages: bool = True
    normalize_rewards: bool = Field(True, description="divide rewards by the running std of the "
                                    "discounted return (rollout.RewardScaler)")
    target_kl: float | None = Field(None, gt=0, description="stop the epochs early above this KL")
    hidden: tuple[int, ...] = Field((256, 256), min_length=1)
    n_envs: int = Field(4, ge=1, description="envs stepped together (one batched forward pass)")
    n_steps: int = Field(256, ge=1, description="min transitions per rollout (whole episodes)")


__all__ = ["PPOConfig"]

"""Teacher gate: who proposes the action of a step (DESIGN §9).

α_e = max(α_min, α_0 · decay^e) for training episode e (0-based); with probability α_e the
fuzzy teacher proposes, otherwise the ε-greedy learner. ``adaptive=False`` keeps α = α_0
(the "without adaptive α" ablation).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["TeacherGate"]


class TeacherGate(BaseModel):
    """α schedule of the teacher (frozen; also the ``[train.gate]`` config section)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    alpha0: float = Field(0.8, ge=0, le=1)
    alpha_min: float = Field(0.1, ge=0, le=1)
    decay: float = Field(0.997, gt=0, le=1, description="per episode")
    adaptive: bool = True

    def alpha(self, episode: int) -> float:
        """Teacher probability in episode ``episode`` (0-based)."""
        if not self.adaptive:
            return float(self.alpha0)
        return float(max(self.alpha_min, self.alpha0 * self.decay ** episode))

    def use_teacher(self, rng: np.random.Generator, episode: int) -> bool:
        """One Bernoulli(α_episode) draw from ``rng``."""
        return bool(rng.random() < self.alpha(episode))

"""Residual mode (DESIGN §9): u = u_IT2(x) + Δu_k on the continuous-force cart-pole.

The value agent picks an index k into a small set of force corrections Δu (N); the force
sent to the shield is clip(F·level_IT2(x) + Δu_k, −F, F) with F the env's force bound. The
continuous shield projects u; replay stores the index whose force is nearest to the
**executed** force (the projection may land between two corrections). The teacher's
proposal is the correction nearest to 0, i.e. the IT2 controller itself.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ResidualActions"]


class ResidualActions:
    """Map correction indices ↔ forces around the fuzzy controller ``teacher``."""

    def __init__(self, teacher, deltas, max_force: float = 10.0):
        self.teacher = teacher
        self.deltas = np.asarray(deltas, dtype=np.float64)
        self.max_force = float(max_force)
        self.n = len(self.deltas)
        self.zero = int(np.argmin(np.abs(self.deltas)))  # the teacher's own action
        self._u = np.zeros(1, dtype=np.float32)

    def base(self, obs) -> float:
        """u_IT2(x) in N for one observation (4,)."""
        return self.max_force * float(self.teacher.force_level(obs))

    def force(self, obs, k: int) -> np.ndarray:
        """The (1,) float32 force of correction ``k`` at ``obs``."""
        u = self.base(obs) + float(self.deltas[k])
        self._u[0] = min(self.max_force, max(-self.max_force, u))
        return self._u.copy()

    def index(self, obs, executed) -> int:
        """Index of the correction whose force is nearest to the executed force."""
        u = float(np.asarray(executed, dtype=np.float64).reshape(-1)[0])
        forces = np.clip(self.base(obs) + self.deltas, -self.max_force, self.max_force)
        return int(np.argmin(np.abs(forces - u)))

    def forces_batch(self, obs: np.ndarray, k: np.ndarray) -> np.ndarray:
        """Forces (N, 1) float32 of corrections k (N,) at observations (N, 4) (evaluation)."""
        u = self.max_force * np.asarray(self.teacher.force_level(obs), dtype=np.float64)
        return np.clip(u + self.deltas[k], -self.max_force, self.max_force).astype(np.float32)[:, None]

    def spec(self) -> dict:
        """policy.json "residual" entry."""
        return {"deltas": self.deltas.tolist(), "max_force": self.max_force,
                "teacher": "type1" if getattr(self.teacher, "is_type1", False) else "it2"}

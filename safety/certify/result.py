"""The result of a grid certification and its artifact arrays (docs/artifact.md)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shieldkit.safety.bits import MAX_ACTIONS, pack_admissible
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ConfigError


@dataclass(frozen=True)
class CertificateResult:
    """Outcome of a grid certification (see the module docstring for the semantics)."""

    c_n: float
    c_0: float
    cell_backup: np.ndarray  # (cells,) int8, -1 = not certified / not needed
    admissible: np.ndarray  # (cells, k) bool, invariance
    admissible_decrease: np.ndarray  # (cells, k) bool
    upper_next_v: np.ndarray  # (cells, k) float, sup of V(x+) over true x in V(c_n) (inf if not needed)
    v_min: np.ndarray  # (cells,)
    v_max: np.ndarray  # (cells,)
    lipschitz: dict
    n_cells: int
    n_inside: int
    n_failing: int
    worst_margin: float
    failures: list
    timing: dict
    grid: Grid
    P: np.ndarray
    noise: np.ndarray
    forces: np.ndarray
    c_cap: float = 0.0
    info: dict = field(default_factory=dict)
    transform: np.ndarray | None = None  # cells live in y = T x (None: state coordinates)
    cell_radius: np.ndarray | None = None  # (cells,) continuous shield error radius (inf = not certified)

    def cell_of(self, states) -> np.ndarray:
        """Cell index of (…, 4) measured states (−1 outside the grid), honouring ``transform``."""
        x = np.asarray(states, float)
        return self.grid.cell_index(x if self.transform is None else x @ self.transform.T)

    @property
    def empty(self) -> bool:
        return not self.c_n > 0.0

    def to_arrays(self) -> dict[str, np.ndarray]:
        k = self.admissible.shape[1]
        if k > MAX_ACTIONS:
            raise ConfigError(f"to_arrays: at most {MAX_ACTIONS} actions fit the uint8 bit table, got {k}")
        out = {
            "cell_backup": self.cell_backup.astype(np.int8),
            "cell_admissible": pack_admissible(self.admissible),
            "cell_admissible_decrease": pack_admissible(self.admissible_decrease),
            "noise_bound": np.asarray(self.noise, float),
            "P": np.asarray(self.P, float),
        }
        out.update(self.grid.to_arrays())
        if self.transform is not None:
            out["grid_transform"] = np.asarray(self.transform, float)
        if self.cell_radius is not None:
            out["cell_radius"] = np.asarray(self.cell_radius, np.float64)
        return out

    def summary(self) -> dict:
        return {
            "c_n": self.c_n, "c_0": self.c_0, "c_cap": self.c_cap, "n_cells": self.n_cells,
            "n_inside": self.n_inside, "n_failing": self.n_failing, "worst_margin": self.worst_margin,
            "timing": self.timing, **{k: v for k, v in self.info.items() if np.isscalar(v)},
        }

"""Regular state grid: the cells the certificate is stated on.

One class serves certification (cell centers and half widths, in chunks) and the
runtime shield and artifact readers (state → cell lookup), so that both sides
of the artifact agree on what a cell is.

Cells are indexed in C order over ``shape``. A state ``x`` lies in the cell
``floor((x - lo) / (hi - lo) * shape)``; a state on the upper face ``hi``
belongs to the last cell; a state outside ``[lo, hi]`` (or NaN) lies in no cell.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from shieldkit.synthesis.errors import ConfigError


@dataclass(frozen=True)
class Grid:
    """Axis-aligned box ``[lo, hi]`` split into ``shape`` equal cells.

    Attributes:
        lo, hi: (d,) box corners, in state units.
        shape: (d,) number of cells per dimension.
    """

    lo: np.ndarray
    hi: np.ndarray
    shape: np.ndarray

    def __post_init__(self):
        lo = np.asarray(self.lo, float).ravel()
        hi = np.asarray(self.hi, float).ravel()
        shape = np.asarray(self.shape, np.int64).ravel()
        if not (lo.shape == hi.shape == shape.shape):
            raise ConfigError(
                f"grid: lo, hi and shape must have the same length, got {lo.size}, {hi.size}, {shape.size}"
            )
        if not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ConfigError("grid: lo and hi must be finite")
        if np.any(hi <= lo):
            raise ConfigError(f"grid: need hi > lo in every dimension, got lo={lo}, hi={hi}")
        if np.any(shape < 1):
            raise ConfigError(f"grid.shape: every entry must be >= 1, got {shape}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        object.__setattr__(self, "shape", shape)

    @property
    def dim(self) -> int:
        return int(self.lo.size)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def spacing(self) -> np.ndarray:
        """(d,) cell widths."""
        return (self.hi - self.lo) / self.shape

    @property
    def half_widths(self) -> np.ndarray:
        """(d,) cell half widths."""
        return self.spacing / 2

    def unravel(self, flat: np.ndarray) -> np.ndarray:
        """Flat cell indices (N,) → integer multi-indices (N, d)."""
        return np.stack(np.unravel_index(np.asarray(flat, np.int64), tuple(self.shape)), axis=-1)

    def centers(self, flat: np.ndarray) -> np.ndarray:
        """Centers (N, d) of the cells with flat indices (N,)."""
        return self.lo + (self.unravel(flat) + 0.5) * self.spacing

    def axis_centers(self, k: int) -> np.ndarray:
        """Cell-center coordinates along dimension ``k``: (shape[k],)."""
        return self.lo[k] + (np.arange(self.shape[k]) + 0.5) * self.spacing[k]

    def chunks(self, chunk_size: int) -> Iterator[np.ndarray]:
        """Flat index ranges of at most ``chunk_size`` cells, in order."""
        for start in range(0, self.n_cells, chunk_size):
            yield np.arange(start, min(start + chunk_size, self.n_cells), dtype=np.int64)

    def cell_index(self, states: np.ndarray) -> np.ndarray:
        """Flat cell index of each state (…, d) → (…,) int64, −1 outside the grid or NaN."""
        x = np.asarray(states, float)
        rel = (x - self.lo) / (self.hi - self.lo)
        inside = np.all((rel >= 0.0) & (rel <= 1.0), axis=-1)  # NaN compares False
        idx = np.floor(np.where(np.isfinite(rel), rel, 0.0) * self.shape).astype(np.int64)
        idx = np.clip(idx, 0, self.shape - 1)
        flat = np.ravel_multi_index(tuple(np.moveaxis(idx, -1, 0)), tuple(self.shape))
        return np.where(inside, flat, -1)

    def to_arrays(self, prefix: str = "grid_") -> dict[str, np.ndarray]:
        return {f"{prefix}lo": self.lo, f"{prefix}hi": self.hi, f"{prefix}shape": self.shape}

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "grid_") -> Grid:
        return cls(arrays[f"{prefix}lo"], arrays[f"{prefix}hi"], arrays[f"{prefix}shape"])

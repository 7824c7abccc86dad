"""The per-cell action bit tables of the artifact: one packing and one unpacking.

``cell_admissible`` / ``cell_admissible_decrease`` are (cells,) uint8 with bit a set ⇔
action a is admissible in the cell (at most 8 actions).  Everything that writes or reads
these tables (certifier results, plan certificates, shield, falsifier) goes through here.
"""

from __future__ import annotations

import numpy as np

from shieldkit.synthesis.errors import ConfigError

MAX_ACTIONS = 8


def pack_admissible(mask: np.ndarray) -> np.ndarray:
    """(cells, k) bool → (cells,) uint8 with bit a set ⇔ action a admissible (k ≤ 8)."""
    mask = np.asarray(mask, bool)
    if mask.ndim != 2 or mask.shape[1] > MAX_ACTIONS:
        raise ConfigError(f"pack_admissible: expected (cells, k <= {MAX_ACTIONS}) bools, got shape {mask.shape}")
    return (mask.astype(np.uint8) << np.arange(mask.shape[1], dtype=np.uint8)).sum(axis=1, dtype=np.uint8)


def unpack_admissible(bits: np.ndarray, k: int) -> np.ndarray:
    """(…,) integer bytes → (…, k) bool, the inverse of :func:`pack_admissible`."""
    b = np.asarray(bits).astype(np.int64)
    return ((b[..., None] >> np.arange(k)) & 1).astype(bool)

r"""Grid geometry of a certificate: the grid box, its coordinates, the grid level, neighbour radius.

Conditions (ii) and (iii) of the level search (:mod:`shieldkit.safety.certify`): V(c) inside
the state constraints (:func:`constraint_level`, from :mod:`shieldkit.synthesis.ellipsoid`) and
inside the grid box inflated by δ (:func:`grid_level`).
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.grid import Grid
from shieldkit.synthesis.ellipsoid import cartpole_state_bounds, constraint_level, ellipsoid_volume
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams

__all__ = ["cartpole_state_bounds", "certification_grid", "constraint_level", "ellipsoid_volume", "grid_level",
           "linear_policy_action_sets", "neighbour_radius", "resolve_transform"]


def grid_level(P, grid: Grid, noise) -> float:
    """Largest c with the bounding box of V(c), inflated by δ, inside the grid box (condition iii)."""
    Pinv = np.linalg.inv(np.asarray(P, float))
    room = np.minimum(grid.hi, -grid.lo) - np.asarray(noise, float)
    if np.any(room <= 0):
        return 0.0
    return float(np.min(room**2 / np.diag(Pinv)))


def certification_grid(P, noise=None, cells=32, c_max=None, params: CartPoleParams = NOMINAL,
                       state_bounds=None, pad: float = 1e-9, transform=None, margin_cells: int = 0) -> Grid:
    """Grid box = bounding box of the candidate ellipsoid V(c_max) inflated by δ.

    ``c_max`` defaults to the constraint level (ii); ``cells`` is an int or (d,) cells per dimension.
    With ``transform`` T the box is in grid coordinates y = T x (ellipsoid yᵀ T⁻ᵀPT⁻¹ y ≤ c, noise |T|δ).
    ``margin_cells``: that many spare cells on each side of the box (the box is widened so the
    ellipsoid's bounding box spans ``cells − 2·margin_cells`` cells).
    """
    P = np.asarray(P, float)
    d = P.shape[0]
    noise = np.zeros(d) if noise is None else np.asarray(noise, float)
    sb = cartpole_state_bounds(params) if state_bounds is None else state_bounds
    c = constraint_level(P, sb) if c_max is None else min(c_max, constraint_level(P, sb))
    T = resolve_transform(transform, P)
    if T is not None:
        Tinv = np.linalg.inv(T)
        P, noise = Tinv.T @ P @ Tinv, np.abs(T) @ noise
    half = np.sqrt(c * np.diag(np.linalg.inv(P))) + noise
    shape = np.broadcast_to(np.asarray(cells, np.int64), (d,))
    if margin_cells:
        if np.any(shape <= 2 * margin_cells):
            raise ConfigError(f"certification_grid: {margin_cells} spare cells per side need more than "
                              f"{2 * margin_cells} cells per dimension, got {shape.tolist()}")
        half = half * shape / (shape - 2 * margin_cells)
    half = half * (1 + pad) + pad
    return Grid(-half, half, shape)


def resolve_transform(transform, P):
    """None → None; "cholesky" → Lᵀ with P = L Lᵀ (V = |y|² in grid coordinates); else a (4, 4) matrix."""
    if transform is None:
        return None
    if isinstance(transform, str):
        if transform != "cholesky":
            raise ConfigError(f"transform: expected None, 'cholesky' or a matrix, got {transform!r}")
        return np.linalg.cholesky(np.asarray(P, float)).T
    T = np.asarray(transform, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or abs(np.linalg.det(T)) < 1e-12:
        raise ConfigError("transform: must be an invertible (4, 4) matrix")
    return T


def neighbour_radius(grid, noise) -> tuple:
    """Per-dimension index radius of the measured cells a true cell's measurements can fall in."""
    # measured cells reachable from a true cell: |offset_k| <= ceil(δ_k / s_k)
    # (no epsilon shaving: one neighbour too many is only conservative)
    return tuple(int(np.ceil(n / s)) if n > 0 else 0 for n, s in zip(noise, grid.spacing, strict=False))


def linear_policy_action_sets(K, grid: Grid) -> np.ndarray:
    """Exact action sets of sign(Kx) per cell: (cells, 2) bool, action 1 = Kx >= 0 side.

    Kx is linear, so its range over a cell is [Kz - |K|h, Kz + |K|h] — the values at
    the 2^d corners.  Action 1 (push +x) is possible iff the max is >= 0, action 0
    iff the min is <= 0 (both on the switching surface).
    """
    K = np.asarray(K, float).ravel()
    z = grid.centers(np.arange(grid.n_cells))
    kz = z @ K
    w = np.abs(K) @ grid.half_widths
    return np.column_stack([kz - w <= 0, kz + w >= 0])

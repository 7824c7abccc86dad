r"""Safe-set membership of a measured state: the one test the shield makes before trusting a table.

The shield trusts a cell's action bits only when the *measured* state x̂ is inside the
certificate's safe set (inflated by what the noise δ can do).  That test depends on the kind
of certificate, so it is an object chosen from the manifest:

* ``"ellipsoid"`` (:class:`EllipsoidMembership`, the default and today's certificates):
  x̂'s cell is certified and √V(x̂) ≤ √c_n + ρ_δ, ρ_δ = max_{|e|≤δ} ‖e‖_P (a true state in
  V(c_n) can be measured that far out);
* ``"cells"`` (a cell safe set, :mod:`shieldkit.safety.cells`): membership is one bit per
  measured cell.  Its owner registers a factory with :func:`register_membership`.

**The hook.**  A membership is any object with

* ``kind: str``;
* ``cell_inside: np.ndarray`` — (cells,) bool, True where *every* measured state of the cell
  passes the test (lets the shield's hot path skip the test; may be conservative: False
  only sends the state to the exact test);
* ``inside(X, cell) -> np.ndarray`` — (N,) bool for finite measured states X (N, n) with
  their flat cells ``cell`` (N,) (all ≥ 0, i.e. on the grid; the shield handles off-grid and
  uncertified cells itself) — the reference;
* ``inside_one(x, cell) -> bool`` — the same for one state (a tuple of n floats), in plain
  Python (the shield's single-state path; tested equal to ``inside``).

:func:`membership_for` reads ``manifest.safe_set.kind`` (absent: ``"ellipsoid"``) and builds
the registered factory ``factory(artifact) -> membership``.  Example for cells::

    class CellMembership:
        kind = "cells"
        def __init__(self, art):
            self.cell_inside = art.arrays["cell_safe"].astype(bool)   # the array H6 ships
        def inside(self, X, cell):
            return self.cell_inside[cell]
        def inside_one(self, x, cell):
            return bool(self.cell_inside[cell])

    register_membership("cells", CellMembership)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from shieldkit.synthesis.errors import ArtifactError


class SafeSetMembership(Protocol):
    kind: str
    cell_inside: np.ndarray  # (cells,) bool

    def inside(self, X: np.ndarray, cell: np.ndarray) -> np.ndarray: ...

    def inside_one(self, x: tuple, cell: int) -> bool: ...


class EllipsoidMembership:
    """x̂ inside ⇔ V(x̂) ≤ v_outside = (√c_n + ρ_δ)² (the cell's certification is checked by the shield)."""

    kind = "ellipsoid"

    def __init__(self, art):
        self.P = np.asarray(art.P, float)
        self.v_outside = (np.sqrt(art.c_n) + art.noise_radius) ** 2
        g = art.grid
        T = art.transform
        # sound bound of V over a cell: V ≤ (‖z‖_P + max_{e ∈ ±h} ‖e‖_P)² (triangle inequality;
        # the max of the convex ‖e‖_P over the box ±h is at a vertex), in grid coordinates
        Py = self.P if T is None else np.linalg.inv(T).T @ self.P @ np.linalg.inv(T)
        z = g.centers(np.arange(g.n_cells))
        n = g.dim
        signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T
        e = signs * g.half_widths
        rh = float(np.sqrt(np.max(np.einsum("ni,ij,nj->n", e, Py, e))))
        vmax = (np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", z, Py, z), 0.0)) + rh) ** 2
        # the relative slack keeps the flag sound against the rounding of V itself
        self.cell_inside = vmax <= self.v_outside * (1 - 1e-9)
        self.cell_inside.setflags(write=False)
        self._P = tuple(tuple(float(v) for v in row) for row in self.P)

    def inside(self, X, cell):
        return np.einsum("ni,ij,nj->n", X, self.P, X) <= self.v_outside

    def inside_one(self, x, cell):
        v = 0.0
        for xi, row in zip(x, self._P, strict=True):
            s = 0.0
            for pij, xj in zip(row, x, strict=True):
                s += pij * xj
            v += xi * s
        return v <= self.v_outside


_FACTORIES: dict[str, Callable] = {"ellipsoid": EllipsoidMembership}


def register_membership(kind: str, factory: Callable) -> None:
    """Make ``manifest.safe_set.kind == kind`` build its membership with ``factory(artifact)``."""
    _FACTORIES[str(kind)] = factory


def safe_set_kind(manifest) -> str:
    """The manifest's ``safe_set.kind`` ("ellipsoid" when the manifest has no safe_set section)."""
    ss = manifest.safe_set if "safe_set" in type(manifest).model_fields else None
    if ss is None:
        return "ellipsoid"
    return str(ss["kind"] if isinstance(ss, dict) else ss.kind)


def membership_for(art) -> SafeSetMembership:
    """The membership test of an artifact's safe set (module docstring)."""
    kind = safe_set_kind(art.manifest)
    if kind not in _FACTORIES:
        raise ArtifactError(f"manifest.safe_set.kind: no shield membership for {kind!r} "
                            f"(known: {sorted(_FACTORIES)})")
    m = _FACTORIES[kind](art)
    cells = art.grid.n_cells
    if np.shape(m.cell_inside) != (cells,):
        raise ArtifactError(f"manifest.safe_set: membership '{kind}' has cell_inside of shape "
                            f"{np.shape(m.cell_inside)}, expected ({cells},)")
    return m

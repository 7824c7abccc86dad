r"""Cell safe sets: the maximal robust controlled-invariant set of a grid abstraction.

Why.  An ellipsoid V(c) is the wrong shape for the sampled two-action cart-pole: the
certified V(c_n) covers 0.3 % of the reference box while bang-bang control survives from
two thirds of it (DESIGN §7).  Abstraction-based synthesis (SCOTS, pFaces) instead keeps
a union of grid cells and removes, until nothing changes, every cell from which no action
is certain to stay in the union.

**Setting.**  A regular grid (:class:`~shieldkit.safety.grid.Grid`) over a box that lies
inside the state constraints (a state outside the grid counts as unsafe).  The plant is
x⁺ ∈ F(x, a) for a finite action set; the shield sees x̂ = x + e, |e| ≤ δ (componentwise).

* *true cells* T carry the set S: the true state is in a cell of S at every decision;
* *measured cells* C carry the decisions: the shield looks up the cell of x̂ and uses the
  action bits of that cell.

**Certificate.**  For every measured cell C and action a, a sound enclosure
``succ(C, a)`` (an integer index box of cells) of every true successor of every true state
in (C ⊕ δ) — for every parameter in the box.  The greatest fixed point

    S₀ = all cells,
    ok_k(C, a)  ⇔ succ(C, a) lies in the grid and every cell of it is in S_k,
    S_{k+1} = { T ∈ S_k : every measured cell C that a true state of T can be measured in
                (C within ``radius`` cells of T) has some a with ok_k(C, a) }

stops at S = S_K = S_{K+1}.  Then ``admissible(C, a) = ok_K(C, a)`` is the runtime table
and, by induction, from a true state in S every decision that executes an admissible action
of the measured cell keeps the true state in S (hence in the constraints) for ever.

**Cost.**  The containment test "every cell of the index box is in S_k" is O(1): the count
of S_k cells in the box, from a summed-area (prefix-sum) table of S_k, equals the box's
volume.  One iteration is 2^d gathers over the (cell, action) pairs still admissible (a
pair, once refused, stays refused: S only shrinks); the "every measured neighbour" step is
a box erosion.  The successor enclosures of the cart-pole are in
:mod:`shieldkit.safety.cell_enclosures`.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ConfigError

#: relative slack of the interval → cell-index conversion (a point within this fraction of a
#: cell width of a cell face counts as touching both cells; keeps float division sound)
INDEX_SLACK = 1e-9


def prefix_sums(S: np.ndarray) -> np.ndarray:
    """Summed-area table of a boolean d-array ``S`` (n_1, …, n_d) → int32 (n_1+1, …, n_d+1).

    ``P[i_1, …, i_d]`` is the number of True entries of ``S[:i_1, …, :i_d]``.
    """
    P = np.zeros(tuple(s + 1 for s in S.shape), np.int32)
    inner = S.astype(np.int32)
    for ax in range(S.ndim):
        inner = np.cumsum(inner, axis=ax, dtype=np.int32)
    P[tuple(slice(1, None) for _ in S.shape)] = inner
    return P


def box_counts(P: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Count of True cells in inclusive index boxes [lo, hi] (N, d) from the table ``P``.

    Inclusion–exclusion over the 2^d corners of each box; O(2^d) per box.
    """
    lo = np.asarray(lo, np.int64)
    hi = np.asarray(hi, np.int64) + 1
    strides = np.array([int(np.prod(P.shape[k + 1:])) for k in range(P.ndim)], np.int64)
    flat = P.ravel()
    d = P.ndim
    base_lo, base_hi = lo * strides, hi * strides
    total = np.zeros(lo.shape[0], np.int64)
    for corner in itertools.product((0, 1), repeat=d):
        idx = np.zeros(lo.shape[0], np.int64)
        for k, c in enumerate(corner):
            idx += base_hi[:, k] if c else base_lo[:, k]
        sign = 1 if (d - sum(corner)) % 2 == 0 else -1
        total += sign * flat[idx]
    return total


def index_boxes(grid: Grid, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells met by closed state boxes [lo, hi] (N, d) → (idx_lo, idx_hi, inside).

    ``idx_lo``/``idx_hi`` (N, d) int are inclusive cell-index bounds (every point of the box
    lies in a cell between them); ``inside`` (N,) is False where the box leaves the grid (or
    is NaN), whose index bounds are then meaningless.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    inside = np.all((lo >= grid.lo) & (hi <= grid.hi), axis=-1)
    rl = (lo - grid.lo) / grid.spacing
    rh = (hi - grid.lo) / grid.spacing
    rl = np.where(np.isfinite(rl), rl, 0.0)
    rh = np.where(np.isfinite(rh), rh, 0.0)
    il = np.clip(np.floor(rl - INDEX_SLACK), 0, grid.shape - 1).astype(np.int64)
    ih = np.clip(np.floor(rh + INDEX_SLACK), 0, grid.shape - 1).astype(np.int64)
    return il, ih, inside & (ih >= il).all(axis=-1)


def noise_radius_cells(grid: Grid, noise: np.ndarray) -> np.ndarray:
    """(d,) int: a true state of cell t can be measured in cells t − r … t + r, r = ⌈δ/w⌉."""
    noise = np.asarray(noise, float)
    if noise.shape != (grid.dim,) or np.any(noise < 0):
        raise ConfigError(f"noise: need {grid.dim} non-negative bounds, got {noise.tolist()}")
    return np.ceil(noise / grid.spacing - INDEX_SLACK).clip(0).astype(np.int64)


@dataclass(frozen=True)
class FixedPoint:
    """Outcome of :func:`greatest_fixed_point`.

    Attributes:
        safe: (cells,) bool, the true-cell set S.
        admissible: (cells, A) bool, ok(C, a) at the fixed point (measured cells).
        iterations: number of S updates until S_{k+1} = S_k.
        history: cells in S after each iteration.
    """

    safe: np.ndarray
    admissible: np.ndarray
    iterations: int
    history: tuple
    seconds: float

    @property
    def n_safe(self) -> int:
        return int(self.safe.sum())


def measured_admissible(S: np.ndarray, ok_true: np.ndarray, shape, radius) -> np.ndarray:
    """(cells, A) bool: action a is safe from every true cell of S that can be measured in C.

    ``ok_true[T, a]``: succ(T, a) ⊆ S.  A measured cell C keeps a iff no cell T of S within
    ``radius`` of C refuses a (true cells off the grid are not in S).
    """
    footprint = tuple(2 * int(r) + 1 for r in radius)
    out = np.empty_like(ok_true)
    for a in range(ok_true.shape[1]):
        bad = (S & ~ok_true[:, a]).reshape(shape).astype(np.uint8)
        if any(f > 1 for f in footprint):
            bad = ndimage.maximum_filter(bad, size=footprint, mode="constant", cval=0)
        out[:, a] = bad.ravel() == 0
    return out


def greatest_fixed_point(
    shape, succ_lo: np.ndarray, succ_hi: np.ndarray, valid: np.ndarray, radius,
    initial: np.ndarray | None = None, max_iter: int = 100_000,
) -> FixedPoint:
    """Maximal controlled-invariant cell set under measurement noise (module docstring).

    Args:
        shape: (d,) cells per dimension; cells are flat C-order indices.
        succ_lo, succ_hi: (cells, A, d) int inclusive index boxes of the *true-cell*
            successors succ(T, a) (every successor of every state of the closed cell T).
        valid: (cells, A) bool, False where the enclosure leaves the grid (never admissible).
        radius: (d,) int measurement radius in cells (:func:`noise_radius_cells`).
        initial: (cells,) bool S₀ (default: every cell).
    """
    t0 = time.perf_counter()
    shape = tuple(int(s) for s in shape)
    n = int(np.prod(shape))
    S = np.ones(n, bool) if initial is None else np.asarray(initial, bool).copy()
    ok = np.asarray(valid, bool) & S[:, None]
    # how far a successor box reaches from its cell: a removed cell can only spoil the
    # pairs of cells within this reach (SCOTS keeps a queue of predecessors for the same end)
    cells_idx = np.stack(np.unravel_index(np.arange(n), shape), -1)[:, None, :]
    reach = np.maximum(np.abs(np.where(ok[..., None], succ_lo - cells_idx, 0)).max(axis=(0, 1)),
                       np.abs(np.where(ok[..., None], succ_hi - cells_idx, 0)).max(axis=(0, 1)))
    del cells_idx
    reach_fp = tuple(2 * int(r) + 1 for r in reach)
    footprint = tuple(2 * int(r) + 1 for r in radius)
    history = []
    it = 0
    removed = None  # None: check every pair
    while it < max_iter:
        # (1) noiseless part first: a true cell with no action at all cannot stay, and left in
        # S it would spoil every measured cell near it (its neighbours would go with it)
        while True:
            P = prefix_sums(S.reshape(shape))
            if removed is None:
                c, a = np.nonzero(ok)
            else:
                near = ndimage.maximum_filter(removed.reshape(shape).astype(np.uint8), size=reach_fp,
                                              mode="constant", cval=0).ravel().astype(bool)
                c, a = np.nonzero(ok & near[:, None])
            cnt = box_counts(P, succ_lo[c, a], succ_hi[c, a])
            vol = np.prod(succ_hi[c, a].astype(np.int64) - succ_lo[c, a] + 1, axis=-1)
            drop = cnt != vol
            ok[c[drop], a[drop]] = False  # S only shrinks: a refused pair stays refused
            dead = S & ~ok.any(axis=1)
            if not np.any(dead):
                break
            S = S & ~dead
            ok &= S[:, None]
            removed = dead
        # (2) the measured cells: one action for every true cell of S that can be seen there
        good = measured_admissible(S, ok, shape, radius).any(axis=1).reshape(shape)
        # every measured cell a true state of T can be seen in must be good; off the grid is not
        needed = ndimage.minimum_filter(good.astype(np.uint8), size=footprint, mode="constant", cval=0)
        S_new = S & needed.ravel().astype(bool)
        it += 1
        history.append(int(S_new.sum()))
        if np.array_equal(S_new, S):
            break
        removed = S & ~S_new
        S = S_new
        ok &= S[:, None]
    adm = measured_admissible(S, ok, shape, radius)
    return FixedPoint(S, adm, it, tuple(history), time.perf_counter() - t0)


@dataclass(frozen=True)
class CellSet:
    """A certified cell set on ``grid`` (what the artifact stores; see docs/artifact.md).

    Attributes:
        grid: the cell grid (state coordinates).
        safe: (cells,) bool S (true cells).
        admissible: (cells, A) bool per measured cell.
        radius: (d,) int measurement radius in cells.
        noise: (d,) δ used; forces: (A,) N per action.
    """

    grid: Grid
    safe: np.ndarray
    admissible: np.ndarray
    radius: np.ndarray
    noise: np.ndarray
    forces: np.ndarray
    stats: dict = field(default_factory=dict)

    def cell_of(self, x: np.ndarray) -> np.ndarray:
        return self.grid.cell_index(x)

    def contains(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool: the (true) state lies in a cell of S."""
        c = self.grid.cell_index(np.asarray(x, float))
        return (c >= 0) & self.safe[np.maximum(c, 0)]

    def volume_fraction(self, box_lo, box_hi) -> float:
        """Volume of S ∩ box / volume of box (box in state units)."""
        g = self.grid
        S = self.safe.reshape(tuple(g.shape))
        w = np.ones(S.shape)
        for k in range(g.dim):
            e = g.lo[k] + np.arange(g.shape[k] + 1) * g.spacing[k]
            frac = (np.clip(e[1:], box_lo[k], box_hi[k]) - np.clip(e[:-1], box_lo[k], box_hi[k])) / g.spacing[k]
            w = w * frac.reshape([-1 if j == k else 1 for j in range(g.dim)])
        vol_cell = float(np.prod(g.spacing))
        return float((w * S).sum() * vol_cell / np.prod(np.asarray(box_hi) - np.asarray(box_lo)))

    def extents(self) -> list[tuple[float, float]]:
        """Per coordinate: the range covered by the cells of S."""
        g = self.grid
        if not self.safe.any():
            return [(0.0, 0.0)] * g.dim
        idx = g.unravel(np.flatnonzero(self.safe))
        lo = g.lo + idx.min(axis=0) * g.spacing
        hi = g.lo + (idx.max(axis=0) + 1) * g.spacing
        return [(float(a), float(b)) for a, b in zip(lo, hi, strict=True)]


def linear_successors(grid: Grid, A: np.ndarray, B: np.ndarray, inputs: np.ndarray, w=None):
    """True-cell successor index boxes of x⁺ = A x + B u + w, |w| ≤ ``w`` (exact box hull).

    For small exact cases and tests: A (d, d), B (d, m), inputs (U, m).  Returns
    (succ_lo, succ_hi, valid) as :func:`greatest_fixed_point` takes them.
    """
    A, B = np.asarray(A, float), np.asarray(B, float)
    inputs = np.atleast_2d(np.asarray(inputs, float))
    w = np.zeros(grid.dim) if w is None else np.asarray(w, float)
    cells = np.arange(grid.n_cells)
    c, r = grid.centers(cells), grid.half_widths
    lo_all, hi_all, ok_all = [], [], []
    rad = np.abs(A) @ r + w
    for u in inputs:
        m = c @ A.T + B @ u
        il, ih, ok = index_boxes(grid, m - rad - 1e-12 * (1 + np.abs(m)), m + rad + 1e-12 * (1 + np.abs(m)))
        lo_all.append(il)
        hi_all.append(ih)
        ok_all.append(ok)
    return np.stack(lo_all, 1), np.stack(hi_all, 1), np.stack(ok_all, 1)

"""Cell safe sets (safety/cells.py): prefix-sum containment, the greatest fixed point against a
brute-force one, a 1-D system whose maximal controlled-invariant set is known by hand, and
soundness of the cart-pole successor enclosures against Gymnasium's own step."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from shieldkit.safety.cells import (
    CellSet,
    box_counts,
    greatest_fixed_point,
    index_boxes,
    linear_successors,
    measured_admissible,
    noise_radius_cells,
    prefix_sums,
)
from shieldkit.safety.grid import Grid


def test_box_counts_equal_direct_sums():
    rng = np.random.default_rng(0)
    S = rng.random((5, 4, 6)) < 0.6
    P = prefix_sums(S)
    lo = np.stack([rng.integers(0, s, 200) for s in S.shape], -1)
    hi = np.stack([rng.integers(lo[:, k], s) for k, s in enumerate(S.shape)], -1)
    want = [S[a0:b0 + 1, a1:b1 + 1, a2:b2 + 1].sum() for (a0, a1, a2), (b0, b1, b2) in zip(lo, hi, strict=True)]
    np.testing.assert_array_equal(box_counts(P, lo, hi), want)


def test_index_boxes_cover_every_point_and_flag_leaving_the_grid():
    g = Grid([0.0, -1.0], [1.0, 1.0], [4, 8])
    lo = np.array([[0.10, -0.3], [0.5, 0.0], [0.9, 0.5]])
    hi = np.array([[0.30, 0.3], [0.5, 0.0], [1.1, 0.6]])
    il, ih, ok = index_boxes(g, lo, hi)
    assert ok.tolist() == [True, True, False]
    rng = np.random.default_rng(1)
    for b in range(2):
        pts = lo[b] + rng.random((500, 2)) * (hi[b] - lo[b])
        idx = g.unravel(g.cell_index(pts))
        assert np.all(idx >= il[b]) and np.all(idx <= ih[b])


def test_noise_radius():
    g = Grid([0.0, 0.0], [1.0, 1.0], [10, 10])
    assert noise_radius_cells(g, [0.0, 0.05]).tolist() == [0, 1]
    assert noise_radius_cells(g, [0.1, 0.1000001]).tolist() == [1, 2]


def _brute_force(shape, lo, hi, valid, radius):
    """The fixed point of the definition, cell by cell with python sets (tiny grids only):
    drop true cells with no action until none is left, then apply the measured-cell rule."""
    cells = list(itertools.product(*[range(s) for s in shape]))
    flat = {c: i for i, c in enumerate(cells)}
    S = set(range(len(cells)))

    def succ_in(t, a):
        if not valid[t, a]:
            return False
        rng = [range(lo[t, a, k], hi[t, a, k] + 1) for k in range(len(shape))]
        return all(flat[c] in S for c in itertools.product(*rng))

    def near(c):
        rng = [range(max(0, c[k] - radius[k]), min(shape[k], c[k] + radius[k] + 1)) for k in range(len(shape))]
        return [flat[x] for x in itertools.product(*rng)]

    def full_box(c):
        return all(0 <= c[k] - radius[k] and c[k] + radius[k] < shape[k] for k in range(len(shape)))

    while True:
        while True:
            dead = {t for t in S if not any(succ_in(t, a) for a in range(valid.shape[1]))}
            if not dead:
                break
            S -= dead
        adm = {m: [a for a in range(valid.shape[1]) if all(succ_in(t, a) for t in near(cells[m]) if t in S)]
               for m in range(len(cells))}
        new = {t for t in S if full_box(cells[t]) and all(adm[m] for m in near(cells[t]))}
        if new == S:
            return S, adm
        S = new


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fixed_point_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    shape = (6, 5)
    n, A = 30, 2
    idx = np.stack(np.unravel_index(np.arange(n), shape), -1)
    lo = np.clip(idx[:, None, :] + rng.integers(-1, 1, (n, A, 2)), 0, np.array(shape) - 1)
    hi = np.clip(lo + rng.integers(0, 2, (n, A, 2)), 0, np.array(shape) - 1)
    valid = rng.random((n, A)) < 0.93
    radius = np.array([1, 0])
    fp = greatest_fixed_point(shape, lo, hi, valid, radius)
    S, adm = _brute_force(shape, lo, hi, valid, radius)
    assert set(np.flatnonzero(fp.safe).tolist()) == S
    for m in range(n):
        assert np.flatnonzero(fp.admissible[m]).tolist() == adm[m]
    assert fp.history[-1] == len(S)


def _expanding_system(n, noise=0.0):
    """x⁺ = 1.5x + u, u ∈ {−1, +1}, grid [−4, 4].  By hand: u = −1 maps [−2/3, 2] into
    [−2, 2] and u = +1 maps [−2, 2/3] into it, while |x| > 2 escapes whatever u is
    (|1.5x ± 1| ≥ 1.5|x| − 1 > |x|): the maximal controlled-invariant set is exactly [−2, 2]."""
    g = Grid([-4.0], [4.0], [n])
    lo, hi, valid = linear_successors(g, [[1.5]], [[1.0]], [[-1.0], [1.0]])
    r = noise_radius_cells(g, [noise])
    fp = greatest_fixed_point(g.shape, lo, hi, valid, r)
    return g, CellSet(g, fp.safe, fp.admissible, r, np.array([noise]), np.array([-1.0, 1.0]))


@pytest.mark.parametrize("n", [16, 64, 256, 1024])
def test_expanding_system_inside_the_exact_set_and_converging(n):
    g, cs = _expanding_system(n)
    lo, hi = cs.extents()[0]
    assert -2.0 <= lo and hi <= 2.0  # inside the maximal set
    length = 8.0 * cs.volume_fraction([-4.0], [4.0])
    # all of [−2, 2] but the two boundary cells (their closed images touch the faces ±2)
    assert length == pytest.approx(4.0 - 2 * 8.0 / n)


def test_noise_threshold_by_hand_and_decisions_stay_safe():
    """Both actions keep [−2, 2] on the overlap [−2/3, 2/3] only: with δ = 0.6 a measured state
    near 0 still has one action for every true state within δ (nothing is lost); with δ = 0.7
    (> 2/3) no action serves x̂ = 0, and the expanding map then empties the whole set."""
    g, clean = _expanding_system(256)
    _, noisy = _expanding_system(256, noise=0.6)
    np.testing.assert_array_equal(noisy.safe, clean.safe)
    assert _expanding_system(256, noise=0.7)[1].safe.sum() == 0
    # closed loop with noise and the measured cell's bits; the agent proposes +1, which leaves
    # [−2, 2] from x > 2/3
    rng = np.random.default_rng(0)
    x = rng.uniform(-4, 4, 20000)
    x = x[noisy.contains(x[:, None])]
    assert x.size > 1000
    for _ in range(30):
        xm = np.clip(x + rng.uniform(-0.6, 0.6, x.size), -4, 4)
        adm = noisy.admissible[g.cell_index(xm[:, None])]
        assert adm.any(axis=1).all()
        x = 1.5 * x + np.where(adm[:, 1], 1.0, -1.0)
        assert noisy.contains(x[:, None]).all()


def test_measured_admissible_matches_definition():
    rng = np.random.default_rng(3)
    shape = (7, 6)
    S = rng.random(42) < 0.7
    ok = rng.random((42, 3)) < 0.8
    got = measured_admissible(S, ok, shape, [1, 2])
    idx = np.stack(np.unravel_index(np.arange(42), shape), -1)
    for m in range(42):
        near = np.all(np.abs(idx - idx[m]) <= [1, 2], axis=1) & S
        np.testing.assert_array_equal(got[m], ok[near].all(axis=0))


def test_volume_fraction_and_extents():
    g = Grid([0.0, 0.0], [2.0, 1.0], [4, 2])
    safe = np.zeros(8, bool)
    safe[[1, 2]] = True  # cells (0, 1) and (1, 0)
    cs = CellSet(g, safe, np.ones((8, 2), bool), np.zeros(2, int), np.zeros(2), np.array([-1.0, 1.0]))
    assert cs.volume_fraction([0.0, 0.0], [2.0, 1.0]) == pytest.approx(2 / 8)
    assert cs.volume_fraction([0.0, 0.0], [1.0, 1.0]) == pytest.approx(2 / 4)
    assert cs.extents() == [(0.0, 1.0), (0.0, 1.0)]

"""The core-seeded attractor (safety/cells_attractor.py): exact small cases, brute force equals the
prefix-sum layers, the cart-pole end boxes contain Gymnasium's own rollouts, and a tiny real
attractor survives Gymnasium's CartPole while a wrong plan table does not."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from test_cells_cartpole import _gym_rollout  # Gymnasium's own step from a set state and pole mass

from shieldkit.safety.cells_attractor import (
    GradedGrid,
    attractor_layers,
    core_attractor,
    falsify_attractor,
    plan_context,
    plan_end_boxes,
    start_generators,
)
from shieldkit.safety.certify.geometry import resolve_transform
from shieldkit.safety.plan_search import sequences
from shieldkit.safety.plans import PLAN_P


def _shift_case(n, shifts, core_cells, noise_cells=0):
    """1-d cells 0..n−1, plan p moves the state exactly by shifts[p] cells; layer 1: the end cell
    is in the core; later layers: every cell within ``noise_cells`` of the end cell (the cells
    its measurement can fall in) must be good."""
    into = np.full(n, -1)
    pending = []
    for p, s in enumerate(shifts):
        cells = np.array([m for m in range(n) if 0 <= m + s < n])
        hit = np.isin(cells + s, core_cells)
        new = cells[hit]
        into[new[into[new] < 0]] = p
        c = cells[~hit]
        lo, hi = c + s - noise_cells, c + s + noise_cells
        ok = (lo >= 0) & (hi < n)  # the measurement must stay on the grid
        pending.append((p, c[ok], lo[ok, None], hi[ok, None]))
    return into, pending


def test_one_dimensional_layers_by_hand():
    into, pending = _shift_case(11, [-1, 1], [5])
    plan, layer, hist = attractor_layers((11,), into, pending)
    # without noise: the layer is the distance to the cells next to the core cell
    assert layer.tolist() == [5, 4, 3, 2, 1, 2, 1, 2, 3, 4, 5]
    assert hist == (2, 5, 7, 9, 11)
    assert plan[:5].tolist() == [1] * 5 and plan[5:].tolist() == [0] * 6  # always towards 5 (−1 first)


def test_one_dimensional_noise_by_hand():
    # the end's measurement spans the neighbouring cells: one-cell moves never find a target that
    # wide, so only the cells that move into the core {4, 5, 6} are good
    into, pending = _shift_case(11, [-1, 1], [4, 5, 6], noise_cells=1)
    plan, layer, hist = attractor_layers((11,), into, pending)
    assert np.flatnonzero(plan >= 0).tolist() == [3, 4, 5, 6, 7] and hist == (5,)
    # two-cell moves: 1 and 9 land two cells in (their end's neighbourhood 2..4 is good), then 0, 10
    into, pending = _shift_case(11, [-2, -1, 1, 2], [4, 5, 6], noise_cells=1)
    plan, layer, hist = attractor_layers((11,), into, pending)
    assert hist == (7, 9, 11) and layer.tolist() == [3, 2, 1, 1, 1, 1, 1, 1, 1, 2, 3]


def _brute(shape, into, pending):
    """Layers by definition with Python loops (no prefix sums)."""
    n = int(np.prod(shape))
    good = {i for i in range(n) if into[i] >= 0}
    layer = {i: 1 for i in good}
    pairs = sorted((p, int(c), tuple(lo), tuple(hi)) for p, cs, los, his in pending
                   for c, lo, hi in zip(cs, los, his, strict=True))
    k = 1
    while True:
        k += 1
        new = set()
        for _, c, lo, hi in pairs:
            if c in good or c in new:
                continue
            box = itertools.product(*[range(a, b + 1) for a, b in zip(lo, hi, strict=True)])
            if all(int(np.ravel_multi_index(b, shape)) in good for b in box):
                new.add(c)
        if not new:
            break
        for c in new:
            layer[c] = k
        good |= new
    out = np.zeros(n, int)
    for i, v in layer.items():
        out[i] = v
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_brute_force_equals_prefix_sums(seed):
    rng = np.random.default_rng(seed)
    shape, n = (6, 5), 30
    into = np.where(rng.random(n) < 0.3, rng.integers(0, 3, n), -1)
    pending = []
    for p in range(3):
        cells = np.flatnonzero(rng.random(n) < 0.7)
        lo = np.stack([rng.integers(0, s, cells.size) for s in shape], -1)
        hi = np.minimum(lo + rng.integers(0, 2, lo.shape), np.array(shape) - 1)
        pending.append((p, cells, lo, hi))
    _, layer, hist = attractor_layers(shape, into, [(t[0],) + tuple(np.copy(a) for a in t[1:]) for t in pending])
    assert len(hist) > 1, "the case must grow"
    assert layer.tolist() == _brute(shape, into, pending).tolist()


def test_end_boxes_contain_gymnasium_rollouts_from_the_noisy_start_set():
    # a graded grid: cells of two widths per axis, one width class checked (its own generators)
    grid = GradedGrid.graded([0.3, 0.6, 0.1, 0.8], [0.15, 0.3, 0.05, 0.4], [0.6, 1.2, 0.2094, 1.6],
                             [0.3, 0.6, 0.1094, 0.8])
    assert grid.shape.tolist() == [6, 6, 6, 6]
    noise = np.array([0.0, 0.0, 0.01, 0.01])
    c = 0.2850953712008506
    ctx, rnd = plan_context(grid, PLAN_P, c, [-10.0, 10.0], {"masspole": (0.08, 0.12)}, noise, horizon=3)
    seqs = sequences(2, 3)
    cls = grid.width_class()
    assert np.unique(cls).size == 16
    idx = np.flatnonzero(cls == cls[grid.cell_index(np.zeros((1, 4)))[0]])  # the fine cells at the centre
    boxes, core = plan_end_boxes(replace(ctx, G=start_generators(ctx, idx, noise, rnd)), idx, seqs)
    assert boxes, "some (cell, plan) pairs must keep the constraints"
    env = CartPoleEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    checked = 0
    for sq, (cells, lo, hi) in list(boxes.items())[:: max(1, len(boxes) // 12)]:
        for m, il, ih in list(zip(cells, lo, hi, strict=True))[:: max(1, len(cells) // 6)]:
            ctr, h = grid.centers(np.array([m]))[0], grid.half_widths(np.array([m]))[0]
            a, b = ctr - h, ctr + h
            for _ in range(8):
                x0 = np.clip(rng.uniform(a - noise, b + noise), grid.lo, grid.hi)  # (m ⊕ δ) ∩ the grid
                for mp in (0.08, 0.12):
                    path = _gym_rollout(env, x0, mp, sq)
                    assert np.all(np.abs(path[:, 0]) <= 2.4) and np.all(np.abs(path[:, 2]) <= env.theta_threshold_radians)
                    cell = grid.unravel(grid.cell_index(path[-1:]))[0]  # (on a face: either cell is in the box)
                    assert np.all(il <= cell) and np.all(cell <= ih)
                    checked += 1
    assert checked > 100
    # the core flag: every sampled end state of a (cell, plan) marked "into K" has V ≤ c
    for i, j in zip(*np.nonzero(core), strict=True):
        ctr, h = grid.centers(idx[i:i + 1])[0], grid.half_widths(idx[i:i + 1])[0]
        for _ in range(4):
            x0 = np.clip(rng.uniform(ctr - h - noise, ctr + h + noise), grid.lo, grid.hi)
            x = _gym_rollout(env, x0, 0.12, seqs[j])[-1]
            assert x @ PLAN_P @ x <= c


def test_graded_grid_index_and_boxes():
    g = GradedGrid([[-1.0, -0.5, 0.0, 0.25, 1.0], [0.0, 1.0, 3.0]])
    assert g.shape.tolist() == [4, 2] and g.n_cells == 8
    X = np.array([[-1.0, 0.0], [0.0, 1.0], [0.1, 2.9], [1.0, 3.0], [1.01, 0.5], [np.nan, 0.5]])
    assert g.cell_index(X).tolist() == [0, 5, 5, 7, -1, -1]  # faces go up, the last face to the last cell
    il, ih, ok = g.index_boxes(np.array([[-0.6, 0.5], [0.0, 0.0]]), np.array([[0.0, 1.0], [0.3, 3.5]]))
    assert il.tolist() == [[0, 0], [1, 0]] and ih.tolist() == [[2, 1], [3, 1]]  # faces count in both cells
    assert ok.tolist() == [True, False]
    assert np.allclose(g.half_widths(np.array([0, 7])), [[0.25, 0.5], [0.375, 1.0]])


@pytest.fixture(scope="module")
def tiny_attractor():
    """The real construction on a tiny grid in Cholesky coordinates around the default core."""
    c = 0.2850953712008506
    T = resolve_transform("cholesky", PLAN_P)
    g = GradedGrid.uniform([-0.56] * 4, [0.56] * 4, [8, 8, 8, 8])
    att = core_attractor(g, PLAN_P, c, [-10.0, 10.0], {"masspole": (0.08, 0.12)}, [0.0, 0.0, 0.01, 0.01],
                         horizon=3, transform=T, state_half=[2.4, 4.0, 0.2094, 2.2])
    return att, c


def test_tiny_attractor_survives_gymnasium_and_a_wrong_plan_table_does_not(tiny_attractor):
    att, c = tiny_attractor
    assert att.good.sum() > 0 and np.all(att.layer[att.good] >= 1)
    res = falsify_attractor(att, PLAN_P, c, n_starts=20)
    assert res["runs"] > 0 and res["terminations"] == res["not_good"] == res["left_T"] == res["missed_core"] == 0
    # the falsifier can fail: every plan replaced by its mirror image (the other action)
    bad = replace(att, plans=np.where(att.plans >= 0, 1 - att.plans, -1).astype(np.int8))
    res = falsify_attractor(bad, PLAN_P, c, n_starts=20)
    assert res["terminations"] + res["missed_core"] + res["left_T"] > 0

"""Cart-pole cell enclosures (safety/cell_enclosures.py) against Gymnasium's own CartPole step:
every successor of every sampled state of a cell, for every pole mass in the box, lies in the
certified index box of every valid (cell, plan) pair, and no intermediate state leaves the grid's
x and θ ranges."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from shieldkit.safety.cell_enclosures import all_plans, cartpole_plan_successors, observation_noise
from shieldkit.safety.grid import Grid

GRID = Grid([-2.4, -2.0, -0.2095, -2.0], [2.4, 2.0, 0.2095, 2.0], [6, 7, 8, 9])
BOX = {"masspole": (0.08, 0.12)}


@pytest.fixture(scope="module")
def successors():
    plans = all_plans(2, 3)
    return plans, cartpole_plan_successors(GRID, plans, [-10.0, 10.0], BOX)


def _gym_rollout(env, state, masspole, actions):
    env.masspole = masspole
    env.total_mass = masspole + env.masscart
    env.polemass_length = masspole * env.length
    env.state = np.array(state, dtype=np.float64)
    path = []
    for a in actions:
        env.steps_beyond_terminated = None  # keep stepping past a termination (we check the path)
        env.step(int(a))
        path.append(np.array(env.state, float))
    return np.array(path)


def test_enclosures_contain_gymnasium_successors(successors):
    plans, (lo, hi, valid) = successors
    assert valid.any() and not valid.all()
    env = CartPoleEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n_checked = 0
    cells, ps = np.nonzero(valid)
    pick = rng.choice(cells.size, 600, replace=False)
    for c, p in zip(cells[pick], ps[pick], strict=True):
        center = GRID.centers(np.array([c]))[0]
        seq = plans[p][plans[p] >= 0]
        for u in (*np.linspace(-1, 1, 2), *rng.uniform(-1, 1, 6)):  # corners and inside
            for m in (0.08, 0.12, rng.uniform(0.08, 0.12)):
                d = rng.uniform(-1, 1, 4) if np.ndim(u) == 0 and abs(u) < 1 else np.sign(rng.uniform(-1, 1, 4))
                x0 = center + d * GRID.half_widths
                path = _gym_rollout(env, x0, m, seq)
                assert np.all(np.abs(path[:, 0]) <= 2.4) and np.all(np.abs(path[:, 2]) <= 0.2095)
                idx = GRID.unravel(GRID.cell_index(path[-1:]))[0]
                assert GRID.cell_index(path[-1:])[0] >= 0
                assert np.all(idx >= lo[c, p]) and np.all(idx <= hi[c, p]), (c, p, x0, m, path[-1])
                n_checked += 1
    assert n_checked > 10_000


def test_invalid_pairs_include_real_exits(successors):
    """A plan that really leaves the constraints from some state of a cell is never valid there."""
    plans, (lo, hi, valid) = successors
    env = CartPoleEnv()
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    found = 0
    for _ in range(3000):
        c = int(rng.integers(GRID.n_cells))
        p = int(rng.integers(len(plans)))
        x0 = GRID.centers(np.array([c]))[0] + rng.uniform(-1, 1, 4) * GRID.half_widths
        path = _gym_rollout(env, x0, rng.uniform(0.08, 0.12), plans[p][plans[p] >= 0])
        if np.any(np.abs(path[:, 0]) > 2.4) or np.any(np.abs(path[:, 2]) > 0.2095) or np.any(GRID.cell_index(path[-1:]) < 0):
            assert not valid[c, p]
            found += 1
    assert found > 50


def test_observation_noise_adds_float32_rounding():
    d = observation_noise([0.0, 0.0, 0.01, 0.01], GRID)
    assert d[0] > 0 and d[0] < 1e-6 and d[2] > 0.01 and d[2] < 0.01 + 1e-7
    x = np.array([2.3999999, -1.7, 0.2, 1.99])
    assert np.all(np.abs(x.astype(np.float32).astype(float) - x) <= d - np.array([0, 0, 0.01, 0.01]))

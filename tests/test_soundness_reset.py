"""The reset premise: every CartPole-v1 reset state (uniform in ±0.05) starts covered.

The plan certificate takes the reset box R as an extra start set (safety/plans.py): in every
cell a state of R can be measured in, the cell's plan and one-step bits hold for S ∪ R.  A
convex V is largest on R at its 16 vertices, and the box constraint is linear, so the vertices
(with the noise corners and both ends of the mass box) are the cases to check.
"""

import itertools

import numpy as np
import pytest
from test_shield import real_art  # noqa: F401  (the session's one build of the real plan artifact)

from shieldkit.safety.plans import PLAN_P, certify_backup_plans
from shieldkit.synthesis.plant import NOMINAL, action_to_force, is_terminal, step

R = 0.05
VERTICES = np.array(list(itertools.product((-R, R), repeat=4)))
MASSES = (0.08, 0.12)


def _noise_corners(delta):
    return np.array(list(itertools.product(*[(-d, d) if d > 0 else (0.0,) for d in delta])))


def _check_vertex(P, c, cell_of, plan, length, admissible_at, delta):
    """Simulate every vertex × noise corner × mass: the measured cell's plan (and every
    one-step admissible action) from the true vertex state.  Returns the number of cases."""
    n = 0
    for v, dn, mp in itertools.product(VERTICES, _noise_corners(delta), MASSES):
        m = cell_of((v + dn)[None])[0]
        assert m >= 0, f"the measurement of reset vertex {v} is outside the grid"
        L = int(length[m])
        assert L > 0, f"reset vertex {v} (measured {v + dn}) lies in a cell without a plan"
        x = v[None].copy()
        for a in plan[m, :L]:
            x = step(x, action_to_force(a), NOMINAL, masspole=mp)
            assert not is_terminal(x)[0]
        assert x[0] @ P @ x[0] <= c, "the plan must end in the safe set"
        for a in np.flatnonzero(admissible_at((v + dn)[None])[0]):
            x1 = step(v[None], action_to_force(a), NOMINAL, masspole=mp)[0]
            assert x1 @ P @ x1 <= c, "a one-step admissible action must keep a reset state in S"
        n += 1
    return n


@pytest.fixture(scope="module")
def small():
    # the default P and level on a coarse grid (R reaches V = 1.33 c there, as on the default)
    return certify_backup_plans(PLAN_P, cells=8, horizon=5, param_box={"masspole": MASSES},
                                noise=np.array([0.0, 0.0, 0.01, 0.01]), level_fractions=(0.8,), n_workers=1,
                                max_split=1)


def test_reset_cells_are_needed_even_outside_the_safe_set(small):
    P, c = small.P, small.c_tried
    outside = [v for v in VERTICES if v @ P @ v > c]
    assert outside, "the case must be one where R leaves S"
    cells = small.cell_of(VERTICES)
    assert np.all(cells >= 0) and np.all(small.needed[cells])
    # the cell of an outside vertex must have R-starts in its start set: its plan (if any) is
    # checked from the vertex below, and its one-step bits hold there
    for v in outside:
        m = small.cell_of(v[None])[0]
        for a in np.flatnonzero(small.one_step[m]):
            for mp in MASSES:
                x1 = step(v[None], small.forces[a], NOMINAL, masspole=mp)[0]
                assert x1 @ P @ x1 <= c


def test_small_certificate_plans_hold_from_the_reset_vertices(small):
    planned = small.plan_length[small.cell_of(VERTICES)] > 0
    assert planned.sum() >= 8, "most reset vertices must lie in cells with a plan on this grid"
    has = np.flatnonzero(planned)
    for i in has:  # only the vertices whose cells have plans (the coarse grid leaves some)
        v = VERTICES[i]
        m = small.cell_of(v[None])[0]
        for mp in MASSES:
            x = v[None].copy()
            for a in small.plan[m, : small.plan_length[m]]:
                x = step(x, small.forces[a], NOMINAL, masspole=mp)
                assert not is_terminal(x)[0]
            assert x[0] @ small.P @ x[0] <= small.c_tried


def test_real_artifact_covers_every_reset_vertex(real_art):  # noqa: F811
    art = real_art
    n = _check_vertex(art.P, art.c_n, art.cell_index, art.cell_plan, art.cell_plan_length,
                      art.admissible_mask, art.noise_bound)
    assert n == 16 * 4 * 2
    outside = sum(v @ art.P @ v > art.c_n for v in VERTICES)
    assert outside > 0, "R leaves V(c_n) on the default config: the extra start set is what covers it"

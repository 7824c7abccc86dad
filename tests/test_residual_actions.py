"""Residual mode's action map (agents/residual.py): u = clip(F·level_IT2(x) + Δu_k, ±F), by hand."""

import numpy as np
import pytest

from shieldkit.agents.residual import ResidualActions
from shieldkit.synthesis.teacher import FuzzyTeacher


class _Level:
    """A teacher whose force level is θ / 0.1 (so u_IT2 = 100 θ N before the clip)."""

    is_type1 = False

    def force_level(self, obs):
        return np.asarray(obs, float)[..., 2] / 0.1


DELTAS = (-3.0, -1.0, 0.0, 1.0, 3.0)


def test_forces_are_the_clipped_sum_and_zero_is_the_teacher():
    ra = ResidualActions(_Level(), DELTAS, max_force=10.0)
    obs = np.array([0.0, 0.0, 0.05, 0.0])  # u_IT2 = 5 N
    assert ra.n == 5 and ra.zero == 2
    assert [float(ra.force(obs, k)[0]) for k in range(5)] == [2.0, 4.0, 5.0, 6.0, 8.0]
    high = np.array([0.0, 0.0, 0.09, 0.0])  # u_IT2 = 9 N: +1 and +3 clip to 10
    assert [float(ra.force(high, k)[0]) for k in range(5)] == pytest.approx([6.0, 8.0, 9.0, 10.0, 10.0])
    assert ra.force(obs, 0).dtype == np.float32 and ra.force(obs, 0).shape == (1,)


def test_index_maps_an_executed_force_to_the_nearest_correction():
    ra = ResidualActions(_Level(), DELTAS, max_force=10.0)
    obs = np.array([0.0, 0.0, 0.05, 0.0])  # candidate forces 2, 4, 5, 6, 8
    assert [ra.index(obs, np.array([u])) for u in (2.0, 3.2, 4.6, 5.4, 7.9, -10.0, 10.0)] == [0, 1, 2, 2, 4, 0, 4]
    high = np.array([0.0, 0.0, 0.09, 0.0])  # 10 N is +1 (first of the two clipped candidates)
    assert ra.index(high, np.array([10.0])) == 3


def test_batch_forces_equal_the_single_ones_with_the_real_teacher():
    ra = ResidualActions(FuzzyTeacher(), DELTAS, max_force=10.0)
    obs = np.random.default_rng(0).uniform(-0.2, 0.2, (16, 4)).astype(np.float32)
    k = np.arange(16) % 5
    batch = ra.forces_batch(obs, k)
    assert batch.shape == (16, 1) and batch.dtype == np.float32
    single = np.array([ra.force(o, int(i))[0] for o, i in zip(obs, k, strict=True)])
    np.testing.assert_allclose(batch[:, 0], single, rtol=0, atol=1e-5)
    assert ra.spec() == {"deltas": list(DELTAS), "max_force": 10.0, "teacher": "it2"}

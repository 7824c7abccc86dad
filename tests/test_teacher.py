"""The 9-rule IT2 fuzzy teacher: sign convention, exact cases, batching, CartPole-v1."""

import gymnasium as gym
import numpy as np
import pyit2fls
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.teacher import FuzzyTeacher, TeacherConfig

METHODS = ["nie-tan", "exact", "sampled"]


def S(theta, theta_dot, x=0.0, x_dot=0.0):
    return np.array([x, x_dot, theta, theta_dot])


# --------------------------------------------------------------------------- sign convention


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("theta,theta_dot", [(0.1, 0.5), (0.05, 0.2), (0.15, 0.0), (0.0, 0.5),
                                             (0.01, 0.01), (0.3, 2.0)])
def test_leaning_or_falling_toward_plus_x_pushes_plus_x(method, theta, theta_dot):
    t = FuzzyTeacher(TeacherConfig(method=method))
    assert t.force_level(S(theta, theta_dot)) > 0
    assert t.act(S(theta, theta_dot)) == 1
    # mirrored state -> push -x, with the mirrored level
    assert t.act(S(-theta, -theta_dot)) == 0
    assert t.force_level(S(-theta, -theta_dot)) == pytest.approx(-t.force_level(S(theta, theta_dot)),
                                                                 abs=1e-12)


@pytest.mark.parametrize("method", METHODS)
def test_saturated_corners_give_full_push(method):
    t = FuzzyTeacher(TeacherConfig(method=method))
    # theta = 0.3: only Right fires (lower = upper = 1); theta_dot = 1.5: only Positive
    assert t.force_level(S(0.3, 1.5)) == pytest.approx(1.0, abs=1e-12)
    assert t.force_level(S(-0.3, -1.5)) == pytest.approx(-1.0, abs=1e-12)
    # far outside every peak a rule still fires (shoulders saturate)
    assert t.force_level(S(5.0, 50.0)) == pytest.approx(1.0, abs=1e-12)


def test_centered_and_still_gives_zero():
    for method in METHODS:
        assert FuzzyTeacher(TeacherConfig(method=method)).force_level(S(0.0, 0.0)) == pytest.approx(
            0.0, abs=1e-12)


def test_type1_level_by_hand():
    # theta = 0.05: Left = (0.1-0.05)/0.3 = 1/6, Center = 0.75, Right = 0.15/0.3 = 0.5;
    # theta_dot = 0: Zero = 1, others 0. Consequents (L,Z) = -0.7, (C,Z) = 0, (R,Z) = 0.7.
    t = FuzzyTeacher.type1()
    assert t.is_type1
    expected = (1 / 6 * -0.7 + 0.75 * 0.0 + 0.5 * 0.7) / (1 / 6 + 0.75 + 0.5)
    assert t.force_level(S(0.05, 0.0)) == pytest.approx(expected, abs=1e-12)


def _hand_intervals():
    """theta = 0.05 (delta 0.05 -> [0, 0.1]), theta_dot = 0 (delta 0.02 -> [-0.02, 0.02])."""
    ang = {"L": (0.0, 1 / 3), "C": (0.5, 1.0), "R": (1 / 3, 2 / 3)}
    vel = {"N": (0.0, 0.02), "Z": (0.98, 1.0), "P": (0.0, 0.02)}
    cons = {("L", "N"): -1.0, ("L", "Z"): -0.7, ("L", "P"): -0.5,
            ("C", "N"): -0.2, ("C", "Z"): 0.0, ("C", "P"): 0.2,
            ("R", "N"): 0.5, ("R", "Z"): 0.7, ("R", "P"): 1.0}
    rows = [(ang[a][0] * vel[v][0], ang[a][1] * vel[v][1], y) for (a, v), y in cons.items()]
    return np.array(rows)


def test_it2_nie_tan_level_by_hand():
    r = _hand_intervals()
    expected = (r[:, 2] * (r[:, 0] + r[:, 1])).sum() / (r[:, 0] + r[:, 1]).sum()
    got = FuzzyTeacher(TeacherConfig(method="nie-tan")).force_level(S(0.05, 0.0))
    assert got == pytest.approx(expected, abs=1e-12)


def test_it2_exact_level_matches_pyit2fls_km_by_hand():
    r = _hand_intervals()
    kl, kr = pyit2fls.KM_algorithm(np.c_[r[:, 2], r[:, 2], r[:, 0], r[:, 1]])
    got = FuzzyTeacher(TeacherConfig(method="ekm")).force_level(S(0.05, 0.0))
    assert got == pytest.approx((kl + kr) / 2, abs=1e-9)


def test_ties_go_to_theta_dot_then_theta_then_one():
    zero = ((0.0, 0.0, 0.0),) * 3
    t = FuzzyTeacher(TeacherConfig(consequents=zero))
    states = np.array([S(-0.1, 0.3), S(0.1, -0.3), S(0.1, 0.0), S(-0.1, 0.0), S(0.0, 0.0)])
    np.testing.assert_array_equal(t.force_level(states), 0.0)
    np.testing.assert_array_equal(t.act(states), [1, 0, 1, 0, 1])


def test_single_state_returns_scalars_and_batch_returns_arrays():
    t = FuzzyTeacher()
    assert isinstance(t.force_level(S(0.1, 0.0)), float)
    assert isinstance(t.act(S(0.1, 0.0)), int)
    out = t.act(np.array([S(0.1, 0.0), S(-0.1, 0.0)]))
    assert out.shape == (2,) and out.dtype.kind == "i"
    with pytest.raises(ValueError, match="shape"):
        t.act(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        t.act(np.array([0.0, 0.0, np.nan, 0.0]))


@pytest.mark.parametrize("method", METHODS + ["type1"])
def test_batched_equals_per_sample(method):
    t = FuzzyTeacher.type1() if method == "type1" else FuzzyTeacher(TeacherConfig(method=method))
    states = np.random.default_rng(0).uniform([-2, -2, -0.4, -3], [2, 2, 0.4, 3], (300, 4))
    batch_level, batch_act = t.force_level(states), t.act(states)
    single_level = np.array([t.force_level(s) for s in states])
    single_act = np.array([t.act(s) for s in states])
    np.testing.assert_allclose(batch_level, single_level, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(batch_act, single_act)
    assert np.all(np.abs(batch_level) <= 1.0)


@settings(max_examples=200, deadline=None)
@given(theta=st.floats(-1, 1), theta_dot=st.floats(-5, 5), method=st.sampled_from(METHODS))
def test_level_in_unit_interval_and_antisymmetric(theta, theta_dot, method):
    t = FuzzyTeacher(TeacherConfig(method=method))
    lv = t.force_level(S(theta, theta_dot))
    assert -1.0 <= lv <= 1.0
    assert t.force_level(S(-theta, -theta_dot)) == pytest.approx(-lv, abs=1e-12)


def test_centering_term_sign_and_clipping():
    t = FuzzyTeacher(TeacherConfig(centering_x=0.1, centering_x_dot=0.0))
    base = FuzzyTeacher().force_level(S(0.02, 0.0))
    assert t.force_level(S(0.02, 0.0, x=1.0)) == pytest.approx(base + 0.1)
    assert t.force_level(S(0.3, 1.5, x=2.0)) == 1.0  # clipped


def test_config_is_validated():
    with pytest.raises(ValidationError):
        TeacherConfig(angle_center=(0.2, 0.0, -0.2))
    with pytest.raises(ValidationError):
        TeacherConfig(consequents=((2.0, 0, 0), (0, 0, 0), (0, 0, 0)))
    with pytest.raises(ValidationError):
        TeacherConfig(delta_theta=-0.1)
    with pytest.raises(ValidationError):
        TeacherConfig(method="centroid")
    with pytest.raises(ConfigError, match="delta_theta"):
        FuzzyTeacher(delta_theta=-1.0)
    assert TeacherConfig(method="EKM").method == "exact"
    assert TeacherConfig().type1().delta_theta == 0.0


def test_type1_variant_differs_from_it2():
    states = np.random.default_rng(1).uniform([-1, -1, -0.2, -1], [1, 1, 0.2, 1], (200, 4))
    it2 = FuzzyTeacher().force_level(states)
    t1 = FuzzyTeacher.type1().force_level(states)
    assert np.abs(it2 - t1).max() > 1e-3


# --------------------------------------------------------------------------- CartPole-v1


def run_cartpole(teacher: FuzzyTeacher, seeds=range(100), max_steps=500) -> np.ndarray:
    """Episode lengths in the real Gymnasium env, one env per seed stepped in lockstep
    (the teacher is called once per step on the batch of live observations)."""
    envs = [gym.make("CartPole-v1") for _ in seeds]
    obs = np.array([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds, strict=True)], dtype=float)
    alive = np.ones(len(envs), bool)
    lengths = np.zeros(len(envs), int)
    for _ in range(max_steps):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        actions = teacher.act(obs[idx])
        for i, a in zip(idx, actions, strict=True):
            o, _, terminated, truncated, _ = envs[i].step(int(a))
            obs[i] = o
            lengths[i] += 1
            if terminated or truncated:
                alive[i] = False
    for env in envs:
        env.close()
    return lengths


@pytest.mark.parametrize("method", METHODS + ["type1"])
def test_teacher_alone_balances_cartpole_v1(method):
    t = FuzzyTeacher.type1() if method == "type1" else FuzzyTeacher(TeacherConfig(method=method))
    lengths = run_cartpole(t)
    assert (lengths >= 500).sum() >= 95, np.bincount(np.minimum(lengths, 500) // 100)


def test_cartpole_check_can_fail_with_inverted_rules():
    """The paper's sign-inverted table must fail the same check."""
    inverted = tuple(tuple(-c for c in row) for row in TeacherConfig().consequents)
    lengths = run_cartpole(FuzzyTeacher(TeacherConfig(consequents=inverted)), seeds=range(10))
    assert (lengths >= 500).sum() == 0 and lengths.max() < 100

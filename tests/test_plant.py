"""The plant equals Gymnasium's CartPole-v1, and casadi's Jacobians are right."""

import gymnasium as gym
import numpy as np
import pytest

from shieldkit.synthesis import plant


def test_numpy_step_matches_env_step_1000_random_steps():
    env = gym.make("CartPole-v1").unwrapped
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(1000):
        s = rng.uniform([-2.4, -3, -0.21, -3], [2.4, 3, 0.21, 3])
        a = int(rng.integers(2))
        env.state = s.copy()
        env.step(a)
        mine = plant.step(s, plant.action_to_force(a))
        worst = max(worst, float(np.abs(np.asarray(env.state) - mine).max()))
    assert worst <= 1e-9


def test_casadi_step_matches_numpy_step():
    sym = plant.symbolic(plant.NOMINAL.tau)
    rng = np.random.default_rng(1)
    pv = plant.param_vector()
    for _ in range(50):
        s = rng.uniform(-1, 1, 4)
        u = float(rng.uniform(-10, 10))
        np.testing.assert_allclose(
            np.array(sym.step(s, u, pv)).ravel(), plant.step(s, u), atol=1e-12
        )


def test_termination_matches_env():
    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    for theta, expected in [(0.2094, False), (0.2096, True), (-0.2096, True)]:
        env.state = np.array([0.0, 0.0, theta, 0.0])
        _, _, terminated, _, _ = env.step(0)
        # the env tests the *next* state
        nxt = plant.step(np.array([0.0, 0.0, theta, 0.0]), -10.0)
        assert bool(plant.is_terminal(nxt)) == terminated
        assert bool(plant.is_terminal(np.array([0.0, 0.0, theta, 0.0]))) == expected


@pytest.mark.parametrize("force", [0.0, 7.5])
def test_jacobians_match_finite_differences(force):
    rng = np.random.default_rng(2)
    for _ in range(10):
        s = rng.uniform([-1, -1, -0.3, -2], [1, 1, 0.3, 2])
        a, b = plant.jacobians(s, force)
        eps = 1e-6
        fd_a = np.empty((4, 4))
        for j in range(4):
            d = np.zeros(4)
            d[j] = eps
            fd_a[:, j] = (plant.continuous_rhs(s + d, force) - plant.continuous_rhs(s - d, force)) / (
                2 * eps
            )
        fd_b = (plant.continuous_rhs(s, force + eps) - plant.continuous_rhs(s, force - eps)) / (2 * eps)
        np.testing.assert_allclose(a, fd_a, atol=1e-6)
        np.testing.assert_allclose(b.ravel(), fd_b, atol=1e-6)


def test_upright_linearization_values():
    a, b = plant.linearize_upright()
    # Known closed form: theta_acc/theta = g / (l (4/3 - m/M)), theta_acc/u = -1/(M l (4/3 - m/M))
    m, mt, l, g = 0.1, 1.1, 0.5, 9.8
    denom = l * (4 / 3 - m / mt)
    assert a[3, 2] == pytest.approx(g / denom)
    assert b[3, 0] == pytest.approx(-1 / (mt * denom))
    assert a[0, 1] == 1 and a[2, 3] == 1


def test_step_jacobian_batch_matches_finite_differences():
    rng = np.random.default_rng(3)
    s = rng.uniform(-0.5, 0.5, (5, 4))
    u = rng.uniform(-10, 10, 5)
    jac = plant.step_jacobian_batch(s, u)
    eps = 1e-6
    for j in range(4):
        d = np.zeros(4)
        d[j] = eps
        fd = (plant.step(s + d, u) - plant.step(s - d, u)) / (2 * eps)
        np.testing.assert_allclose(jac[:, :, j], fd, atol=1e-7)


def test_parameter_overrides_broadcast():
    s = np.zeros((3, 4))
    s[:, 2] = 0.1
    out = plant.step(s, np.zeros(3), masspole=np.array([0.08, 0.1, 0.12]))
    assert out.shape == (3, 4)
    assert len(set(np.round(out[:, 3], 12))) == 3

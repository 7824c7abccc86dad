"""True-plant variants: parameter mismatch, sensor noise, continuous-force CartPole."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from shieldkit.safety import variants as V
from shieldkit.synthesis import plant
from shieldkit.synthesis.errors import ConfigError


def _random_states(rng, n):
    return rng.uniform([-2.0, -2, -0.2, -2], [2.0, 2, 0.2, 2], (n, 4))


def test_mismatch_step_matches_plant_step_with_overrides():
    env = V.ParameterMismatch(gym.make("CartPole-v1"), masspole=0.12, length=0.6, masscart=1.3,
                              force_gain=1.1)
    env.reset(seed=0)
    base = env.unwrapped
    rng = np.random.default_rng(0)
    worst, worst_nominal_gap = 0.0, np.inf
    for s in _random_states(rng, 200):
        a = int(rng.integers(2))
        base.state = s.copy()
        env.step(a)
        f = (1 if a == 1 else -1) * 10.0 * 1.1
        expect = plant.step(s, f, masspole=0.12, length=0.6, masscart=1.3)
        worst = max(worst, float(np.abs(base.state - expect).max()))
        nominal = plant.step(s, plant.action_to_force(a))
        worst_nominal_gap = min(worst_nominal_gap, float(np.abs(base.state - nominal)[[1, 3]].max()))
    assert worst <= 1e-9
    assert worst_nominal_gap > 1e-5  # the dynamics really changed, at every sample


def test_mismatch_touches_documented_attributes_only():
    env = V.ParameterMismatch(gym.make("CartPole-v1"), masspole=0.2, length=0.4)
    b = env.unwrapped
    assert (b.masspole, b.length, b.masscart, b.force_mag) == (0.2, 0.4, 1.0, 10.0)
    assert b.total_mass == pytest.approx(1.2) and b.polemass_length == pytest.approx(0.08)
    assert (b.gravity, b.tau) == (9.8, 0.02)


def test_mismatch_resamples_per_episode_reproducibly():
    def draws(seed):
        env = V.ParameterMismatch(gym.make("CartPole-v1"), masspole=(0.08, 0.12), length=(0.45, 0.55))
        out = [env.reset(seed=seed)[1]["plant_params"]]
        out += [env.reset()[1]["plant_params"] for _ in range(20)]
        return np.array([[p["masspole"], p["length"]] for p in out])

    a, b, c = draws(3), draws(3), draws(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all((a[:, 0] >= 0.08) & (a[:, 0] <= 0.12))
    assert np.all((a[:, 1] >= 0.45) & (a[:, 1] <= 0.55))
    assert np.unique(a[:, 0]).size == len(a)  # a new value every episode


def test_mismatch_resampled_value_is_the_one_in_force():
    env = V.ParameterMismatch(gym.make("CartPole-v1"), masspole=(0.08, 0.12))
    _, info = env.reset(seed=7)
    mp = info["plant_params"]["masspole"]
    s = np.array([0.1, -0.2, 0.05, 0.3])
    env.unwrapped.state = s.copy()
    env.step(1)
    np.testing.assert_allclose(env.unwrapped.state, plant.step(s, 10.0, masspole=mp), atol=1e-12)


@pytest.mark.parametrize("bad", [(0.12, 0.08), (-0.1, 0.1), (0.1,), -1.0, float("nan")])
def test_mismatch_rejects_bad_values(bad):
    with pytest.raises(ConfigError, match="masspole"):
        V.ParameterMismatch(gym.make("CartPole-v1"), masspole=bad)


def _noisy_run(seed, bound=V.PAPER_NOISE, n=200):
    env = V.SensorNoise(gym.make("CartPole-v1"), bound=bound, seed=11)
    obs, _ = env.reset(seed=seed)
    obs_l, true_l = [obs], [np.array(env.unwrapped.state)]
    for t in range(n):
        obs, _, term, trunc, info = env.step(t % 2)
        obs_l.append(obs)
        true_l.append(np.array(env.unwrapped.state))
        np.testing.assert_array_equal(info["true_state"], env.unwrapped.state)
        if term or trunc:
            obs, _ = env.reset()
            obs_l.append(obs)
            true_l.append(np.array(env.unwrapped.state))
    return np.array(obs_l, dtype=float), np.array(true_l)


def test_sensor_noise_bounded_and_deterministic():
    obs, true = _noisy_run(5)
    err = np.abs(obs - true)
    delta = np.array(V.PAPER_NOISE)
    assert np.all(err <= delta + 1e-6)  # 1e-6: float32 observations
    # the noise is really there and fills most of the interval
    assert err[:, 2].max() > 0.9 * 0.05 and err[:, 3].max() > 0.9 * 0.02
    assert err[:, 0].max() < 1e-6 and err[:, 1].max() < 1e-5  # δ = 0: only float32 rounding
    obs2, true2 = _noisy_run(5)
    np.testing.assert_array_equal(obs, obs2)
    obs3, _ = _noisy_run(6)
    assert not np.array_equal(obs, obs3)


def test_sensor_noise_does_not_touch_the_true_dynamics():
    _, true = _noisy_run(5)
    env = gym.make("CartPole-v1")
    env.reset(seed=5)
    plain = [np.array(env.unwrapped.state)]
    for t in range(200):
        _, _, term, trunc, _ = env.step(t % 2)
        plain.append(np.array(env.unwrapped.state))
        if term or trunc:
            env.reset()
            plain.append(np.array(env.unwrapped.state))
    np.testing.assert_array_equal(true, np.array(plain))


def test_sensor_noise_rejects_bad_bound():
    with pytest.raises(ConfigError, match="noise"):
        V.SensorNoise(gym.make("CartPole-v1"), bound=(0.1, 0.1), seed=0)
    with pytest.raises(ConfigError, match="noise"):
        V.SensorNoise(gym.make("CartPole-v1"), bound=(0, 0, -0.1, 0), seed=0)


def test_continuous_env_passes_check_env():
    env = gym.make(V.CONTINUOUS_ID)
    assert env.action_space == gym.spaces.Box(-10, 10, (1,), np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # pygame is not installed here; rendering is Gymnasium's own CartPole code
        check_env(env.unwrapped, skip_render_check=True)


def test_continuous_step_equals_plant_step():
    env = gym.make(V.CONTINUOUS_ID)
    env.reset(seed=0)
    base = env.unwrapped
    rng = np.random.default_rng(1)
    for s in _random_states(rng, 200):
        u = np.float32(rng.uniform(-14, 14))  # includes out-of-box commands (clipped)
        base.state = s.copy()
        _, _, term, _, _ = env.step(np.array([u], np.float32))
        expect = plant.step(s, float(np.clip(u, -10, 10)))
        np.testing.assert_allclose(base.state, expect, rtol=0, atol=1e-12)
        assert term == bool(plant.is_terminal(expect))
        env.reset()
    assert base.force_mag == 10.0  # restored after each step


def test_continuous_truncates_at_500_under_a_stabilizing_law():
    env = gym.make(V.CONTINUOUS_ID)
    assert env.spec.max_episode_steps == 500
    obs, _ = env.reset(seed=0)
    k = np.array([22.4, 23.5, 122.4, 28.8])  # LQR gain of the sampled-loop weights
    steps, trunc = 0, False
    while not trunc and steps < 600:
        obs, _, term, trunc, _ = env.step(np.clip([k @ obs], -10, 10).astype(np.float32))
        steps += 1
        assert not term
    assert trunc and steps == 500


def test_continuous_with_force_gain():
    env = V.ParameterMismatch(gym.make(V.CONTINUOUS_ID), force_gain=0.8)
    env.reset(seed=0)
    s = np.array([0.0, 0.1, 0.02, -0.1])
    env.unwrapped.state = s.copy()
    env.step(np.array([5.0], np.float32))
    np.testing.assert_allclose(env.unwrapped.state, plant.step(s, 4.0), atol=1e-12)


def test_registration_is_idempotent():
    V.register_envs()
    V.register_envs()
    assert V.CONTINUOUS_ID in gym.registry


def test_make_true_plant_builds_the_stack_and_names_bad_fields():
    env = V.make_true_plant({"continuous": True, "masspole": [0.08, 0.12], "noise": V.PAPER_NOISE,
                             "noise_seed": 1})
    assert isinstance(env, V.SensorNoise) and isinstance(env.env, V.ParameterMismatch)
    assert isinstance(env.unwrapped, V.CartPoleContinuousEnv)
    plain = V.make_true_plant(None)
    assert plain.spec.id == "CartPole-v1" and not isinstance(plain, V.ParameterMismatch)
    with pytest.raises(ConfigError, match="massspole"):
        V.make_true_plant({"massspole": 0.1})

"""The friction plant (safety/friction.py, Florian 2007): exact at zero friction, hand-computed
steps with friction, the N_c sign branch, registration and make_true_plant, the safe data."""

from fractions import Fraction as Fr

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from shieldkit.safety import variants as V
from shieldkit.safety.data import collect_model_errors, model_error_targets
from shieldkit.safety.friction import CartPoleFriction, friction_accelerations, friction_step
from shieldkit.synthesis import plant
from shieldkit.synthesis.errors import ConfigError


def _pair(mu_c=0.0, mu_p=0.0):
    ref, fr = CartPoleEnv(), CartPoleFriction(friction_cart=mu_c, friction_pole=mu_p)
    ref.reset(seed=0)
    fr.reset(seed=0)
    return ref, fr


def test_zero_friction_is_bit_identical_to_gymnasium_step():
    ref, fr = _pair()
    rng = np.random.default_rng(0)
    for i in range(3000):
        s = rng.uniform([-3, -5, -0.5, -20], [3, 5, 0.5, 20])
        if i % 5 == 0:
            s[1] = 0.0  # sgn(ẋ) = 0 branch
        a = int(rng.integers(2))
        ref.state, fr.state = s.copy(), s.copy()
        ref.steps_beyond_terminated = fr.steps_beyond_terminated = None
        r0, r1 = ref.step(a), fr.step(a)
        assert np.array_equal(ref.state, fr.state), (s, a)
        assert np.array_equal(r0[0], r1[0]) and r0[1:4] == r1[1:4]


def test_zero_friction_through_the_registered_env_matches_cartpole_v1_episode():
    e0, e1 = gym.make("CartPole-v1"), gym.make(V.FRICTION_ID, friction_cart=0.0, friction_pole=0.0)
    o0, _ = e0.reset(seed=5)
    o1, _ = e1.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = int(rng.integers(2))
        r0, r1 = e0.step(a), e1.step(a)
        assert np.array_equal(r0[0], r1[0]) and r0[1:4] == r1[1:4]
        if r0[2] or r0[3]:
            break


def _exact_upright(F, xdot_sign, mu_c, mu_p=Fr(0)):
    """Florian's equations at θ = θ̇ = 0 in rationals (sin 0 = 0, cos 0 = 1 exactly)."""
    g, mc, mp, l = Fr(98, 10), Fr(1), Fr(1, 10), Fr(1, 2)
    M = mc + mp
    s = xdot_sign  # N_c = M g > 0 here
    thacc = ((-F) / M + mu_c * g * s) / (l * (Fr(4, 3) - mp * (1 - mu_c * s) / M))
    normal = M * g  # θ̈ sin 0 + θ̇² cos 0 = 0
    xacc = (F + mp * l * (-thacc) - mu_c * normal * s) / M
    return xacc, thacc, normal


@pytest.mark.parametrize("F,xdot", [(10, 1.0), (-10, 1.0), (10, -0.5)])
def test_hand_computed_step_with_cart_friction_at_the_upright(F, xdot):
    mu_c = 0.02  # 0.02 = 1/50 is not a binary fraction: compare with a few-ulp tolerance
    xacc, thacc, normal = _exact_upright(Fr(F), int(np.sign(xdot)), Fr(mu_c))
    xa, ta, nc = friction_accelerations(0.0, 0.0, xdot, float(F), mu_c, 0.0)
    assert float(nc) == pytest.approx(float(normal), rel=1e-15)
    assert float(ta) == pytest.approx(float(thacc), rel=4e-16 * 8)
    assert float(xa) == pytest.approx(float(xacc), rel=4e-16 * 8)
    # the env's step: Euler with τ = 0.02 from x = 0.3, ẋ, θ = θ̇ = 0
    env = CartPoleFriction(friction_cart=mu_c, friction_pole=0.0)
    env.reset(seed=0)
    env.state = np.array([0.3, xdot, 0.0, 0.0])
    env.step(1 if F > 0 else 0)
    expect = [0.3 + 0.02 * xdot, xdot + 0.02 * float(xacc), 0.0, 0.02 * float(thacc)]
    np.testing.assert_allclose(env.state, expect, rtol=1e-14, atol=1e-16)
    assert env.normal_force == pytest.approx(10.78, rel=1e-15)


def test_friction_opposes_motion_and_pole_friction_opposes_rotation():
    # cart: with F = 0 at the upright the cart decelerates (not exactly antisymmetric in ẋ: the
    # friction torque changes θ̈'s denominator l (4/3 − m_p cos θ (cos θ − μ_c s) / M))
    for xdot in (1.0, -1.0):
        xa, _, _ = friction_accelerations(0.0, 0.0, xdot, 0.0, 0.05, 0.0)
        assert np.sign(xa) == -np.sign(xdot)
        assert float(xa) == pytest.approx(float(_exact_upright(Fr(0), int(xdot), Fr(5, 100))[0]), rel=1e-14)
    # pole: at θ = 0, ẋ = 0, F = 0, θ̇ = 1, θ̈ = −μ_p θ̇ / (m_p l) / (l (4/3 − m_p / M)) exactly
    _, ta, _ = friction_accelerations(0.0, 1.0, 0.0, 0.0, 0.0, 1e-3)
    expect = -(1e-3 * 1.0 / 0.05) / (0.5 * (4 / 3 - 0.1 / 1.1))
    assert float(ta) == pytest.approx(expect, rel=1e-14)


def test_normal_force_sign_branch():
    # |θ̇| = 20 rad/s at θ = 0: the first guess N_c = M g − m_p l θ̇² < 0, so s flips
    xa, ta, nc = friction_accelerations(0.0, 20.0, 1.0, 0.0, 0.05, 0.0)
    assert float(nc) < 0
    g, mc, mp, l, mu = Fr(98, 10), Fr(1), Fr(1, 10), Fr(1, 2), Fr(5, 100)
    M, s = mc + mp, -1  # sgn(N_c ẋ) with N_c < 0, ẋ > 0
    temp = mp * l * 400 * (mu * s) / M  # sin 0 = 0, cos 0 = 1, F = 0
    thacc = -(temp - mu * g * s) / (l * (Fr(4, 3) - mp * (1 - mu * s) / M))
    normal = M * g - mp * l * 400
    assert float(nc) == pytest.approx(float(normal), rel=1e-14)
    assert float(ta) == pytest.approx(float(thacc), rel=1e-14)


def test_batch_step_matches_env_and_default_size():
    env = CartPoleFriction()
    env.reset(seed=0)
    assert (env.friction_cart, env.friction_pole) == (0.01, 0.0005)
    rng = np.random.default_rng(2)
    S = rng.uniform([-2, -2, -0.2, -2], [2, 2, 0.2, 2], (50, 4))
    A = rng.integers(2, size=50)
    nxt = friction_step(S, np.where(A == 1, 10.0, -10.0), 0.01, 0.0005)
    for s, a, n in zip(S, A, nxt, strict=True):
        env.state = s.copy()
        env.step(int(a))
        np.testing.assert_array_equal(env.state, n)
    # non-negligible: the friction force μ_c N_c is >= 1 % of the 10 N push
    assert 0.01 * 10.78 >= 0.1


def test_registration_and_make_true_plant():
    env = gym.make(V.FRICTION_ID)
    assert env.spec.max_episode_steps == 500
    e = V.make_true_plant({"friction_cart": 0.03, "masspole": [0.08, 0.12], "noise": [0, 0, 0.01, 0.01]})
    assert isinstance(e.unwrapped, CartPoleFriction)
    assert (e.unwrapped.friction_cart, e.unwrapped.friction_pole) == (0.03, 0.0)
    ec = V.make_true_plant({"friction_pole": 1e-3, "continuous": True})
    assert isinstance(ec.unwrapped, V.CartPoleContinuousFrictionEnv) and ec.unwrapped.friction_pole == 1e-3
    ec.reset(seed=0)
    ec.unwrapped.state = np.array([0.0, 1.0, 0.0, 0.0])
    ec.step(np.array([4.0], np.float32))
    xa, _, _ = friction_accelerations(0.0, 0.0, 1.0, 4.0, 0.0, 1e-3)
    assert ec.unwrapped.state[1] == 1.0 + 0.02 * float(xa)
    assert type(V.make_true_plant({}).unwrapped) is CartPoleEnv  # no friction keys: CartPole-v1
    for bad in ({"friction_cart": -0.1}, {"friction_pole": float("nan")}, {"friction_cart": "x"},
                {"friction_cart": 0.01, "env_id": "CartPole-v1"}):
        with pytest.raises(ConfigError, match="friction|variant"):
            V.make_true_plant(bad)


def test_safe_data_targets_use_each_transitions_own_pole_mass():
    P, K = np.diag([1.0, 1.0, 20.0, 1.0]), np.array([1.0, 2.0, 30.0, 5.0])
    base = {"masspole": [0.08, 0.12], "noise": [0, 0, 0.01, 0.01], "noise_seed": 0}
    Z, Xn, G, info = collect_model_errors({**base, "friction_cart": 0.0}, K, 300, (P, 0.05), seed=0)
    assert np.unique(info["params"]["masspole"]).size >= 2 and np.abs(G).max() == 0.0  # mass box only
    assert np.abs(model_error_targets(Z, Xn)).max() > 1e-4  # the nominal-mass targets would carry it
    Z, Xn, G, info = collect_model_errors({**base, "friction_cart": 0.01}, K, 300, (P, 0.05), seed=0)
    expect = Xn - plant.step(Z[:, :4], Z[:, 4], masspole=info["params"]["masspole"])
    np.testing.assert_array_equal(G, expect)
    assert np.all(G[:, [0, 2]] == 0) and 1e-4 < np.abs(G[:, 1]).max() < 5e-3
    with pytest.raises(ConfigError, match="per_transition"):
        model_error_targets(Z, Xn, per_transition={"masspole": np.zeros(3)})

"""GAE against hand and direct computations, truncation bootstrapping vs termination."""

import numpy as np
import pytest

from shieldkit.agents.rollout import EpisodeRollout, compute_gae

# One env, 5 steps, γ = λ = 0.5 (γλ = 0.25), every reward 1, V(s_t) = 1, 2, 3, 4, 5.
# Step 1 terminates; step 3 is truncated with V(final obs) = 8; step 4 bootstraps with 2.
#   δ0 = 1 + .5·2 − 1 = 1     δ1 = 1 − 2 = −1 (terminal: no bootstrap)
#   δ2 = 1 + .5·4 − 3 = 0     δ3 = 1 + .5·8 − 4 = 1 (truncated: bootstrap V(final))
#   δ4 = 1 + .5·2 − 5 = −3
#   A4 = −3, A3 = 1, A2 = 0 + .25·1 = .25, A1 = −1, A0 = 1 + .25·(−1) = .75
REWARDS = np.ones(5)
VALUES = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
TERM = np.array([False, True, False, False, False])
TRUNC = np.array([False, False, False, True, False])
ADV = np.array([0.75, -1.0, 0.25, 1.0, -3.0])


def test_gae_hand_example_through_the_episode_rollout():
    # the same numbers as whole episodes of two envs stepped together:
    # env 0: steps 0-1 (terminated); env 1: steps 2-3 (truncated, V(final) = 8);
    # env 0 again: step 4 alone (truncated, V(final) = 2, the value the rollout ended on)
    ro = EpisodeRollout(2)
    for t in (0, 1):
        ro.add([0, 1], np.zeros((2, 4)), [0, 1], [0.0, 0.0], [VALUES[t], VALUES[t + 2]], [1.0, 1.0])
    assert ro.end_episode(0, terminated=True, final_value=-99.0) == 2  # ignored: terminal
    ro.end_episode(1, terminated=False, final_value=8.0)
    ro.add([0], np.zeros((1, 4)), [1], [0.0], [VALUES[4]], [1.0])
    with pytest.raises(ValueError):
        ro.finish(0.5, 0.5)  # env 0 is mid-episode
    ro.end_episode(0, terminated=False, final_value=2.0)
    out = ro.finish(gamma=0.5, lam=0.5)
    assert out["advantages"].numpy() == pytest.approx(ADV)
    assert out["returns"].numpy() == pytest.approx(ADV + VALUES)
    assert out["actions"].tolist() == [0, 0, 1, 1, 1]
    assert ro.n_closed_steps == 0 and ro.open_rows == []


def test_truncation_differs_from_termination():
    nv = np.array([2.0, 0.0, 4.0, 8.0, 2.0])[:, None]
    as_trunc, _ = compute_gae(REWARDS[:, None], VALUES[:, None], nv, TERM[:, None], TRUNC[:, None], 0.5, 0.5)
    as_term, _ = compute_gae(REWARDS[:, None], VALUES[:, None], nv, (TERM | TRUNC)[:, None],
                             np.zeros((5, 1), bool), 0.5, 0.5)
    assert as_trunc[3, 0] == pytest.approx(1.0)
    assert as_term[3, 0] == pytest.approx(1.0 - 4.0)  # the terminal step loses γ V(final) = 4
    assert as_term[2, 0] == pytest.approx(0.25 * -3.0)


def _direct_gae(r, v, nv, term, trunc, gamma, lam):
    """A_t = Σ_k (γλ)^k δ_{t+k}, summed forward until the episode's end (no recursion)."""
    T = len(r)
    delta = [r[t] + (0.0 if term[t] else gamma * nv[t]) - v[t] for t in range(T)]
    out = []
    for t in range(T):
        a, k = 0.0, 0
        while t + k < T:
            a += (gamma * lam) ** k * delta[t + k]
            if term[t + k] or trunc[t + k]:
                break
            k += 1
        out.append(a)
    return np.array(out)


@pytest.mark.parametrize("lam", [0.0, 0.95, 1.0])
def test_gae_matches_direct_sum_on_random_vector_rollout(lam):
    rng = np.random.default_rng(0)
    T, E = 12, 3
    r, v, nv = rng.normal(size=(T, E)), rng.normal(size=(T, E)), rng.normal(size=(T, E))
    ends = rng.random((T, E)) < 0.25
    term = ends & (rng.random((T, E)) < 0.5)
    trunc = ends & ~term
    adv, ret = compute_gae(r, v, nv, term, trunc, 0.99, lam)
    for e in range(E):
        want = _direct_gae(r[:, e], v[:, e], nv[:, e], term[:, e], trunc[:, e], 0.99, lam)
        assert adv[:, e] == pytest.approx(want, rel=1e-5, abs=1e-5)
    assert ret == pytest.approx(adv + v, abs=1e-5)


def test_lambda_one_is_bootstrapped_discounted_return():
    # λ = 1 and no episode end: A_0 + V_0 = r0 + γ r1 + γ² r2 + γ³ V(s_3)
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.array([[0.5], [-1.0], [2.0]])
    nv = np.array([[-1.0], [2.0], [10.0]])
    _, ret = compute_gae(r, v, nv, np.zeros((3, 1), bool), np.zeros((3, 1), bool), 0.9, 1.0)
    assert ret[0, 0] == pytest.approx(1 + 0.9 * 2 + 0.81 * 3 + 0.729 * 10)


def test_reward_scaler_tracks_return_variance_and_resets_at_episode_ends():
    from shieldkit.agents.rollout import RewardScaler
    rng = np.random.default_rng(1)
    sc = RewardScaler(2, gamma=0.9, clip=1e9)
    ret, seen = np.zeros(2), []
    for _ in range(400):
        r = rng.normal(3.0, 1.0, size=2)
        ends = rng.random(2) < 0.1
        ret = ret * 0.9 + r
        seen.extend(ret)
        out = sc([0, 1], r, ends)
        ret[ends] = 0.0
        # every reward of the batch is divided by the same current scale
        assert out == pytest.approx(r / np.sqrt(sc.var + 1e-8))
    assert sc.var == pytest.approx(np.var(seen), rel=1e-3)
    assert sc.mean == pytest.approx(np.mean(seen), rel=1e-3)
    assert sc.ret == pytest.approx(ret)
    back = RewardScaler(2, 0.9, clip=1e9)
    back.load_state_dict(sc.state_dict())
    assert back([1], [2.0], [False]) == pytest.approx(sc([1], [2.0], [False]))
    # the first rewards, before any variance is known, are clipped to ±clip
    assert RewardScaler(1, 0.9, clip=10.0)([0], [50.0], [False]).tolist() == [10.0]

"""The benchmark helpers that decide figures: convergence judging, FLOP counts, peer settings,
derived configs. Exact expected answers; no timings."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # bench/ is a top-level folder of the repo, not part of the package

from bench.bench_p6 import _judge, convergence_index  # noqa: E402
from bench.bench_pipeline import CONFIG, derived_config, dump_toml  # noqa: E402
from bench.bench_train import forward_flops, step_flops  # noqa: E402
from bench.plan_levers import R_HALF, best_plan_ratio, swept_fraction  # noqa: E402


@pytest.mark.parametrize("rates, expected", [
    ([0.5, 1.0, 0.9, 1.0, 0.95, 1.0], 3),  # the 0.9 after the first 100 % resets it
    ([1.0, 1.0], 0),
    ([0.5, 0.8], None),
    ([1.0, 0.94], None),  # fell back below 95 % at the end of the budget
    ([], None),
])
def test_convergence_index(rates, expected):
    assert convergence_index(rates) == expected


def test_judge_reports_env_steps_and_episodes_of_the_two_points():
    evals = [{"env_steps": s, "episodes": e, "success_rate": r}
             for s, e, r in [(500, 1, 0.2), (1000, 2, 1.0), (1500, 3, 0.5), (2000, 4, 1.0), (2500, 5, 1.0)]]
    j = _judge(evals)
    assert (j["first_100_episode"], j["first_100_env_steps"]) == (2, 1000)
    assert (j["convergence_episode"], j["convergence_env_steps"]) == (4, 2000)
    assert j["final_eval"] == 1.0 and j["n_evals"] == 5


def test_step_flops_of_the_p1_networks():
    # 4→256→256→2: 2·(4·256 + 256·256 + 256·2) per sample
    q = 2 * (4 * 256 + 256 * 256 + 256 * 2)
    assert step_flops("q", False, 128) == q * (1 + 128 * 4)  # act + online fwd/bwd (3) + target (1)
    # dueling: trunk + value 256→128→1 + advantage 256→128→2; double adds online(next)
    d = 2 * (4 * 256 + 256 * 256 + 256 * 128 + 128 + 256 * 128 + 128 * 2)
    assert step_flops("dueling", True, 128) == d * (1 + 128 * 5) == 169_839_360


def test_forward_flops_counts_linear_layers_only():
    from torch import nn

    assert forward_flops(nn.Sequential(nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 2))) == 2 * (15 + 10)


def test_dump_toml_round_trips_the_shipped_config(tmp_path):
    cfg = tomllib.loads(CONFIG.read_text())
    assert tomllib.loads(dump_toml(cfg)) == cfg
    d = tomllib.loads(derived_config(tmp_path / "c.toml", 32, False).read_text())
    assert d["certify"]["continuous"] is False
    assert d["certify"]["plan_cells"] == [32] * 4 and d["certify"]["cells"] == [32] * 4
    assert d["lmi"] == cfg["lmi"]


def test_rl_zoo_settings_of_the_peers():
    from bench.peers import sb3_dqn_zoo, sb3_ppo_zoo

    dqn = sb3_dqn_zoo(0)
    assert (dqn.learning_rate, dqn.batch_size, dqn.buffer_size, dqn.learning_starts) == (2.3e-3, 64, 100_000, 1000)
    assert (dqn.train_freq.frequency, dqn.gradient_steps, dqn.target_update_interval) == (256, 128, 10)
    assert (dqn.exploration_fraction, dqn.exploration_final_eps, dqn.gamma) == (0.16, 0.04, 0.99)
    assert dqn.policy_kwargs["net_arch"] == [256, 256]
    ppo = sb3_ppo_zoo(0)
    assert (ppo.n_envs, ppo.n_steps, ppo.batch_size, ppo.n_epochs) == (8, 32, 256, 20)
    assert (ppo.gae_lambda, ppo.gamma, ppo.ent_coef) == (0.8, 0.98, 0.0)
    assert ppo.learning_rate(1.0) == pytest.approx(1e-3) and ppo.learning_rate(0.5) == pytest.approx(5e-4)
    assert ppo.clip_range(1.0) == pytest.approx(0.2)


def test_swept_fraction_of_a_unit_ball_by_hand():
    import numpy as np

    vol_r = float(np.prod(2 * R_HALF))
    # V(1) of P = I: the unit 4-ball (π²/2); its (ẋ, θ, θ̇) shadow the unit 3-ball (4π/3)
    assert swept_fraction(np.eye(4), 1.0, 0.0) == pytest.approx(np.pi**2 / 2 / vol_r, rel=1e-12)
    assert swept_fraction(np.eye(4), 1.0, 1.5) == pytest.approx((3.0 * 4 * np.pi / 3 + np.pi**2 / 2) / vol_r,
                                                                rel=1e-12)


def test_best_plan_ratio_one_step_is_the_better_push():
    import numpy as np

    from shieldkit.synthesis.plant import NOMINAL, step

    P = np.diag([1.0, 1.0, 10.0, 1.0])
    m = np.array([[0.1, 0.2, 0.05, -0.3], [0.0, -0.5, -0.1, 0.4]])
    got = best_plan_ratio(P, 2.0, m, 1, np.zeros(4), (0.1,), 2.4)
    want = np.min([[x @ P @ x / 2.0 for x in step(m, f, NOMINAL)] for f in (-10.0, 10.0)], axis=0)
    assert got == pytest.approx(want, rel=1e-12)
    # a state whose every push leaves |x| <= 0.05 has no plan
    assert np.isinf(best_plan_ratio(P, 2.0, m[:1] + [0.0, 5.0, 0, 0], 1, np.zeros(4), (0.1,), 0.1)).all()


def test_plan_union_cholesky_params_round_trip_and_union_volume_by_hand():
    import numpy as np

    from bench.plan_union import SCALE, UnionVolume, cholesky_params
    from shieldkit.synthesis.plan_lyapunov import PLAN_P, _chol_P

    assert _chol_P(cholesky_params(np.array(PLAN_P)), SCALE) == pytest.approx(np.array(PLAN_P), rel=1e-12)
    vol = UnionVolume(s_max=1.0, n=400_000, seed=0)
    # P = I at c = 0.04: the shadow is the 3-ball of radius 0.2, inside R's (ẋ, θ, θ̇) box;
    # ~2 000 of the samples fall in it (2.2 % standard error, the tolerance is 4.5 of those)
    ball = vol.members(np.eye(4), 0.04)
    want = 2.0 * 4 * np.pi / 3 * 0.2**3 / float(np.prod(2 * R_HALF))
    assert vol.fraction(ball) == pytest.approx(want, rel=0.1)
    # a union never has less volume than its members, and a set with itself is itself
    other = vol.members(np.diag([1.0, 4.0, 1.0, 0.25]), 0.04)
    assert vol.fraction(ball | other) >= max(vol.fraction(ball), vol.fraction(other))
    assert vol.fraction(ball | ball) == vol.fraction(ball)


def test_plan_grid_refuses_an_unknown_config_by_name():
    from bench.plan_grid import main

    with pytest.raises(SystemExit, match=r"--configs: unknown \['nope'\]"):
        main(["--configs", "default,nope", "--sizes", "4"])


def test_layer_grid_refuses_an_artifact_without_the_sliding_plans(CONT):  # noqa: N803
    from bench.layer_grid import main

    with pytest.raises(SystemExit, match="not a discrete x-sliding plan artifact"):
        main(["--artifact", str(CONT)])


def test_layer_pointwise_refuses_a_horizon_it_cannot_enumerate():
    from bench.layer_pointwise import main

    with pytest.raises(SystemExit, match="--horizon"):
        main(["--horizon", "20", "--n", "10"])

"""Every value-based baseline learns: a short seeded run on CartPole-v1 (no teacher, no shield,
raw reward) whose greedy policy alone outlasts the uniform random policy by a wide margin.

PPO's own learning test (to 500) is in test_baselines_ppo.py. The settings are small (64-64,
6000 env steps, ε decaying to its floor within ~20 episodes) so each run takes seconds; the
paper's schedule (ε ×0.995 per episode) would still be exploring after 100 episodes.
"""

import pytest
import torch

from shieldkit.agents.config import parse_train_config
from shieldkit.agents.train import train

torch.set_num_threads(1)
RANDOM_MEAN_LENGTH = 22.4  # mean CartPole-v1 episode length of the uniform random policy

FAST = {"agent": {"hidden": [64, 64], "stream_hidden": 32, "lr": 1e-3, "tau": 0.01,
                  "learning_starts": 300, "batch_size": 64, "eps_decay": 0.85, "buffer_size": 10_000},
        "shaping": {"mode": "none"}, "max_env_steps": 6000,
        "eval": {"every_until": 0, "every": 10_000, "final_episodes": 20}}


@pytest.mark.parametrize("method", ["dqn", "ddqn", "dueling-ddqn", "per", "c51", "qrdqn"])
def test_value_baseline_beats_random_with_its_greedy_policy(method, tmp_path):
    s = train(method, None, parse_train_config(FAST), 400, seed=0, out=tmp_path / method,
              resume=False, progress=False).summary
    assert s["env_steps"] <= 6000 + 500  # stopped by max_env_steps, within the last episode
    # measured at seed 0: 108 (ddqn) to 279 (per) steps; random: 22.4
    assert s["final_greedy_mean_length"] > 3 * RANDOM_MEAN_LENGTH, s

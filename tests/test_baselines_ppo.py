"""PPO: clip objective by hand, network contract, executed actions under the shield,
learning CartPole-v1 to 500, determinism, and resume after SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from shieldkit.agents.config import TrainConfig
from shieldkit.agents.metrics import read_jsonl
from shieldkit.agents.networks import build_network
from shieldkit.agents.policy import load_policy
from shieldkit.agents.ppo import PPO, ActorCritic, PPOConfig, ppo_losses
from shieldkit.agents.ppo_train import run_ppo
from shieldkit.agents.train import train

torch.set_num_threads(1)


def test_clip_objective_hand_case():
    # ρ = 1.5, 0.5, 1.5, 0.5 with A = +1, +1, −1, −1 and ε = 0.2:
    # min(ρA, clip(ρ)A) = min(1.5, 1.2) = 1.2, min(0.5, 0.8) = 0.5, min(−1.5, −1.2) = −1.5,
    # min(−0.5, −0.8) = −0.8; mean −0.15 -> policy loss 0.15.
    ratio = torch.tensor([1.5, 0.5, 1.5, 0.5])
    new_logp = ratio.log().requires_grad_(True)
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    values, returns = torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([0.0, 2.0, 5.0, 4.0])
    ent = torch.tensor([0.1, 0.2, 0.3, 0.4])
    out = ppo_losses(new_logp, torch.zeros(4), adv, values, returns, ent, clip=0.2, vf_coef=0.5,
                     ent_coef=0.01)
    assert out.policy.item() == pytest.approx(0.15)
    assert out.value.item() == pytest.approx(0.5 * (1 + 0 + 4 + 0) / 4)
    assert out.entropy.item() == pytest.approx(0.25)
    assert out.total.item() == pytest.approx(0.15 + 0.5 * 0.625 - 0.01 * 0.25)
    assert out.clip_fraction.item() == 1.0
    # gradient flows only where the unclipped term is the min: d/dlogρ of −ρA/4
    out.policy.backward()
    assert new_logp.grad.tolist() == pytest.approx([0.0, -0.125, 0.375, 0.0])


def test_actor_critic_contract_and_save_load(tmp_path):
    agent = PPO(PPOConfig(hidden=(32, 16)), seed=3)
    net = agent.online
    assert isinstance(net.trunk, torch.nn.Sequential) and [type(m).__name__ for m in net.trunk] == [
        "Linear", "ReLU", "Linear", "ReLU"]
    assert net.actor.out_features == 2 and net.critic.out_features == 1
    assert net.critic_trunk[0].in_features == 4
    rebuilt = build_network(agent.spec)  # CONTRACTS §C through H1's builder
    rebuilt.load_state_dict(net.state_dict())
    obs = np.random.default_rng(0).normal(size=(7, 4)).astype(np.float32)
    assert torch.equal(rebuilt.q_values(torch.from_numpy(obs)), net.q_values(torch.from_numpy(obs)))
    path = agent.save(tmp_path / "ppo.pt")
    back = PPO.load(path)
    assert np.array_equal(back.predict(obs)[0], agent.predict(obs)[0])
    assert isinstance(back.predict(obs[0])[0], np.integer)
    assert isinstance(build_network({**agent.spec}), ActorCritic)


def _spy_rollout(monkeypatch):
    from shieldkit.agents import ppo_train
    stored = []
    orig = ppo_train.EpisodeRollout.add

    def add(self, rows, obs, actions, *a):
        stored.extend(int(x) for x in actions)
        return orig(self, rows, obs, actions, *a)

    monkeypatch.setattr(ppo_train.EpisodeRollout, "add", add)
    return stored


def test_shielded_teacher_run_stores_executed_actions(tmp_path, monkeypatch):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_shield import synthetic_discrete

    from shieldkit.safety.wrapper import ShieldWrapper

    art = synthetic_discrete(tmp_path)
    stored = _spy_rollout(monkeypatch)
    sent, proposed = [], []
    orig_step = ShieldWrapper.step

    def step(self, action):
        out = orig_step(self, action)
        proposed.append(int(action))
        sent.append(int(out[4]["shield"].executed))
        return out

    monkeypatch.setattr(ShieldWrapper, "step", step)
    cfg = TrainConfig(teacher="it2", eval={"n_episodes": 2, "final_episodes": 2})
    agent = PPO(PPOConfig(n_envs=1, n_steps=64, hidden=(16, 16)), seed=0)
    res = run_ppo(art, cfg, episodes=3, seed=0, out=tmp_path / "run", progress=False, agent=agent)
    assert stored == sent  # the rollout learns what the plant received
    assert proposed != sent  # and the shield did change some proposals
    rows = read_jsonl(res.run_dir / "metrics.jsonl")
    assert sum(r["interventions"] for r in rows) > 0
    assert sum(r["src_teacher"] for r in rows) > 0
    assert all(r["epsilon"] is None for r in rows)
    assert json.loads((res.run_dir / "run.json").read_text())["shield"] is True


# Fast learner for the test, from a small sweep (seed 42: first 100 % greedy eval after ~10k
# env steps, stable after): raw reward, 64-unit layers, lr 1e-3, rollouts of >= 512 steps.
# The Table 5 defaults also solve CartPole, more slowly (bench/bench_ppo.py measures them).
FAST = dict(hidden=(64, 64), lr=1e-3, n_envs=4, n_steps=512, batch_size=128)


def _cfg(max_env_steps=None, **eval_kw):
    return TrainConfig(shaping={"mode": "none"}, checkpoint_every=5, max_env_steps=max_env_steps,
                       eval={"every_until": 0, "every": 1, **eval_kw})


def test_ppo_learns_cartpole_to_500(tmp_path):
    agent = PPO(PPOConfig(**FAST), seed=42)
    res = agent.learn(1000, out=tmp_path / "run", seed=42, train_cfg=_cfg(max_env_steps=20_000))
    s = res.summary
    assert s["first_100_episode"] is not None  # a 20-episode greedy eval with all 500 steps
    assert s["final_greedy_success"] >= 0.9  # 100 greedy episodes of the final policy
    pol = load_policy(res.run_dir)  # the run dir's policy is the same greedy policy
    from shieldkit.agents.evaluation import evaluate_greedy
    assert evaluate_greedy(pol.act, 5, seed=7).mean_length > 400


_CHILD = textwrap.dedent("""
    import os, signal, sys, torch
    torch.set_num_threads(1)
    from shieldkit.agents import ppo_train
    from shieldkit.agents.metrics import MetricsLogger
    from shieldkit.agents.ppo import PPO, PPOConfig
    from shieldkit.agents.config import TrainConfig
    orig = MetricsLogger.log_episode
    def log_episode(self, row):
        out = orig(self, row)
        if row["episode"] == int(sys.argv[2]):  # die between two checkpoints
            os.kill(os.getpid(), signal.SIGKILL)
        return out
    MetricsLogger.log_episode = log_episode
    cfg = TrainConfig.model_validate_json(sys.argv[3])
    agent = PPO(PPOConfig.model_validate_json(sys.argv[4]), seed=5)
    ppo_train.run_ppo(None, cfg, int(sys.argv[5]), 5, sys.argv[1], progress=False, agent=agent)
""")

SMALL = PPOConfig(hidden=(32, 32), n_envs=3, n_steps=96, batch_size=32, n_epochs=4)


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def _run_files(d: Path):
    s = json.loads((d / "summary.json").read_text())
    for k in ("wall_s", "steps_per_s"):
        s.pop(k)
    return _strip(read_jsonl(d / "metrics.jsonl")), read_jsonl(d / "evals.jsonl"), s


def test_determinism_and_resume_after_sigkill(tmp_path):
    episodes, cfg = 40, _cfg(final_episodes=5, n_episodes=5)
    a = run_ppo(None, cfg, episodes, 5, tmp_path / "a", progress=False, agent=PPO(SMALL, seed=5))
    b = run_ppo(None, cfg, episodes, 5, tmp_path / "b", progress=False, agent=PPO(SMALL, seed=5))
    assert _run_files(a.run_dir) == _run_files(b.run_dir)  # same seed, same numbers

    killed = tmp_path / "k"
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(killed), "23", cfg.model_dump_json(),
                           SMALL.model_dump_json(), str(episodes)], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONHASHSEED": "0"})
    assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stdout[-1000:], proc.stderr[-3000:])
    rows = read_jsonl(killed / "metrics.jsonl")
    ck = torch.load(killed / "checkpoints" / "last.pt", weights_only=True)["episode"]
    assert len(rows) == 23 and 0 < ck < 23  # killed after rows the checkpoint does not cover
    c = run_ppo(None, cfg, episodes, 5, killed, resume=True, progress=False, agent=PPO(SMALL, seed=5))
    assert _run_files(c.run_dir) == _run_files(a.run_dir)
    pa = torch.load(a.run_dir / "policy.pt", weights_only=True)
    pc = torch.load(c.run_dir / "policy.pt", weights_only=True)
    assert all(torch.equal(pa[k], pc[k]) for k in pa)


def test_dispatch_and_bad_input(tmp_path):
    from shieldkit.synthesis.errors import ConfigError
    with pytest.raises(ConfigError):
        run_ppo(None, TrainConfig(), 0, 1, tmp_path / "x", progress=False)
    with pytest.raises(ConfigError):
        run_ppo(None, TrainConfig(teacher_only=True), 1, 1, tmp_path / "x", progress=False)
    # train(method="ppo") goes through H1's dispatch and writes a complete run directory
    res = train(method="ppo", artifact=None, cfg=TrainConfig(eval={"n_episodes": 2, "final_episodes": 2}),
                episodes=2, seed=1, out=tmp_path / "d", progress=False)
    for f in ("run.json", "metrics.jsonl", "metrics.csv", "evals.jsonl", "policy.pt", "policy.json",
              "summary.json", "checkpoints/last.pt"):
        assert (res.run_dir / f).is_file(), f
    assert json.loads((res.run_dir / "policy.json").read_text())["network"]["kind"] == "actor-critic"

"""Agents: the training loop under the real plan certificate — determinism, a real SIGKILL
resume, executed plan actions in replay, learning, and clear errors on bad input."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from shieldkit.agents.buffers import SOURCE_CODE
from shieldkit.agents.checkpoints import CheckpointError
from shieldkit.agents.config import parse_train_config, resolve
from shieldkit.agents.metrics import read_jsonl
from shieldkit.agents.policy import PolicyError, load_policy
from shieldkit.agents.train import action_source, train
from shieldkit.agents.value import ValueAgent
from shieldkit.safety.shield import ShieldFilter
from shieldkit.synthesis.errors import ArtifactError, ConfigError

torch.set_num_threads(1)
# ART / CONT: the session's real discrete / continuous artifacts (tests/conftest.py)

# small network and evaluation: the properties here do not need 256-256
TINY = {"agent": {"hidden": [16, 16], "stream_hidden": 8, "learning_starts": 64, "batch_size": 32,
                  "buffer_size": 5000},
        "eval": {"n_episodes": 2, "every_until": 100, "final_episodes": 2},
        "checkpoint_every": 1}
EPISODES = 4


def _rows(run: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_jsonl(run / "metrics.jsonl")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, ART):
    out = tmp_path_factory.mktemp("ref") / "run"
    train("hybrid-d3qn", ART, parse_train_config(TINY), EPISODES, seed=3, out=out, resume=False,
          progress=False)
    return out


def test_same_seed_same_metrics(reference, tmp_path, ART):
    train("hybrid-d3qn", ART, parse_train_config(TINY), EPISODES, seed=3, out=tmp_path / "b",
          resume=False, progress=False)
    assert _rows(tmp_path / "b") == _rows(reference)
    assert read_jsonl(tmp_path / "b" / "evals.jsonl") == read_jsonl(reference / "evals.jsonl")
    s = json.loads((reference / "summary.json").read_text())
    assert s["train_terminations"] == 0  # shielded, on the real certificate
    run = json.loads((reference / "run.json").read_text())
    assert run["artifact"]["backup_kind"] == "plan-table" and len(run["artifact"]["manifest_digest"]) == 64
    assert run["shield"] is True and run["teacher"] == "it2"


_CHILD = """
import sys, torch
from pathlib import Path
from shieldkit.agents.config import parse_train_config
from shieldkit.agents.train import train
cfg = parse_train_config({tiny!r})
train("hybrid-d3qn", {art!r}, cfg, {episodes}, seed=3, out=Path({out!r}), resume=True, progress=False)
"""


def test_sigkill_then_resume_equals_uninterrupted(reference, tmp_path, ART):
    out = tmp_path / "killed"
    code = _CHILD.format(tiny=TINY, art=str(ART), episodes=EPISODES, out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    ckpt = out / "checkpoints" / "last.pt"
    deadline = time.time() + 240
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, f"child ended before it could be killed: {proc.stderr.read()[-2000:]}"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(read_jsonl(out / "metrics.jsonl"))
    assert done < EPISODES  # really interrupted
    train("hybrid-d3qn", ART, parse_train_config(TINY), EPISODES, seed=3, out=out, resume=True,
          progress=False)
    assert _rows(out) == _rows(reference)
    assert read_jsonl(out / "evals.jsonl") == read_jsonl(reference / "evals.jsonl")
    ref_pol, pol = load_policy(reference), load_policy(out)
    x = np.random.default_rng(0).normal(size=(50, 4))
    assert np.array_equal(ref_pol.q_values(x), pol.q_values(x))


class _PlanStart(CartPoleEnv):
    """CartPole started in a cell where action 0 is not certified and a backup plan starts."""

    START = np.array([0.09149776, 0.22468348, 0.04431938, -0.35148597])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.START.copy()
        return np.array(self.state, dtype=np.float32), {}


class _PushLeft(ValueAgent):
    def greedy(self, obs):
        return 0


def test_plan_actions_are_replayed_and_logged_as_shield_plan(tmp_path, ART):
    gym.register("ShieldkitTestPlanStart-v0", entry_point=_PlanStart, max_episode_steps=500)
    cfg = resolve("dqn", parse_train_config(
        {"env_id": "ShieldkitTestPlanStart-v0", "agent": {"hidden": [8, 8], "eps_start": 0.0,
                                                          "eps_end": 0.0, "learning_starts": 10**6},
         "eval": {"every_until": 0, "every": 1000, "final_episodes": 1}}))
    agent = _PushLeft(cfg.agent, 4, 2, 0)
    train("custom", ART, cfg, 1, seed=0, out=tmp_path / "p", resume=False, progress=False, agent=agent)
    row = read_jsonl(tmp_path / "p" / "metrics.jsonl")[0]
    buf, n = agent.buffer, len(agent.buffer)
    plan = buf.sources[:n] == SOURCE_CODE["shield_plan"]
    assert plan.sum() >= 1 and row["src_shield_plan"] == plan.sum()
    # replay the stored measured states through a fresh shield with the same proposals
    shield = ShieldFilter.from_artifact(ART)
    for i in range(n):
        executed, rec = shield.filter(buf._obs[i].copy(), 0)
        assert buf.actions[i] == executed
        assert buf.sources[i] == action_source(SOURCE_CODE["greedy"], rec.reason, shield.plan_running)
    assert (buf.actions[:n][plan] == 1).any()  # the plan overrode the proposal 0


# ---------------------------------------------------------------- bad input
def test_bad_config_and_unknown_method(tmp_path, ART):
    with pytest.raises(ConfigError, match="unknown method"):
        train("sarsa", ART, None, 1, out=tmp_path / "x", progress=False)
    with pytest.raises(ConfigError, match="teacher_only"):
        train("dqn", None, parse_train_config({"teacher_only": True}), 1, out=tmp_path / "x",
              progress=False)
    bad = tmp_path / "bad.toml"
    bad.write_text("[train.agent]\nbatch_size = 0\n")
    r = subprocess.run([sys.executable, "-m", "shieldkit.cli", "train", "--config", str(bad),
                        "--episodes", "1", "--out", str(tmp_path / "y"), "--no-progress"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "train.agent.batch_size" in r.stderr
    assert not (tmp_path / "y").exists()


def test_missing_tampered_and_mismatched_artifact(tmp_path, ART, CONT):
    with pytest.raises(ArtifactError, match="does not exist"):
        train("hybrid-d3qn", tmp_path / "nope", None, 1, out=tmp_path / "x", progress=False)
    bad = tmp_path / "tampered"
    shutil.copytree(ART, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["c_n"] = m["c_n"] * 2  # a larger certified level than was proven
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactError):
        train("hybrid-d3qn", bad, None, 1, out=tmp_path / "x", progress=False)
    with pytest.raises(ArtifactError, match="(?i)action"):
        train("hybrid-d3qn", CONT, None, 1, out=tmp_path / "x", progress=False)
    assert not (tmp_path / "x").exists()  # nothing was written


def test_corrupt_checkpoint_and_other_run_refused_without_loss(reference, tmp_path, ART):
    run = tmp_path / "r"
    shutil.copytree(reference, run)
    before = (run / "metrics.jsonl").read_bytes()
    ckpt = run / "checkpoints" / "last.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="last.pt"):
        train("hybrid-d3qn", ART, parse_train_config(TINY), EPISODES + 1, seed=3, out=run,
              resume=True, progress=False)
    assert (run / "metrics.jsonl").read_bytes() == before and ckpt.stat().st_size == 1000
    shutil.copy(reference / "checkpoints" / "last.pt", ckpt)
    with pytest.raises(CheckpointError, match="seed differs"):
        train("hybrid-d3qn", ART, parse_train_config(TINY), EPISODES + 1, seed=4, out=run,
              resume=True, progress=False)
    assert (run / "metrics.jsonl").read_bytes() == before


def test_policy_loader_errors(reference, tmp_path):
    with pytest.raises(PolicyError, match="not found"):
        load_policy(tmp_path)
    shutil.copy(reference / "policy.json", tmp_path / "policy.json")
    (tmp_path / "policy.pt").write_bytes(b"garbage")
    with pytest.raises(PolicyError, match="cannot be loaded"):
        load_policy(tmp_path)
    p = load_policy(reference)
    assert isinstance(p.act(np.zeros(4)), int) and p.act(np.zeros((3, 4))).shape == (3,)


def test_short_hybrid_run_learns_with_zero_terminations(tmp_path, ART):
    """3 shielded episodes: the greedy policy alone (no teacher, no shield) beats random by
    far; the training run never terminates on the real plan certificate."""
    cfg = parse_train_config({"agent": {"hidden": [64, 64], "stream_hidden": 32},
                              "eval": {"every_until": 0, "every": 1000, "final_episodes": 20}})
    s = train("hybrid-d3qn", ART, cfg, 3, seed=42, out=tmp_path / "l", resume=False,
              progress=False).summary
    assert s["train_terminations"] == 0
    random_len = 22.4  # mean CartPole-v1 episode length of the uniform random policy
    assert s["final_greedy_mean_length"] > 10 * random_len, s


def test_residual_mode_on_the_continuous_certificate(tmp_path, CONT):
    cont = CONT
    cfg = parse_train_config({"env_id": "shieldkit/CartPoleContinuous-v0", "residual": True,
                              "agent": {"hidden": [8, 8], "stream_hidden": 4, "learning_starts": 32,
                                        "batch_size": 16},
                              "eval": {"n_episodes": 2, "every_until": 1, "final_episodes": 2}})
    s = train("hybrid-d3qn", cont, cfg, 1, seed=0, out=tmp_path / "r", resume=False,
              progress=False).summary
    assert s["train_terminations"] == 0
    pol = load_policy(tmp_path / "r")
    assert pol.residual["deltas"] == [-3.0, -1.0, 0.0, 1.0, 3.0] and pol.n_actions == 5
    with pytest.raises(ConfigError, match="residual"):
        parse_train_config({"residual": True})
    with pytest.raises(ConfigError, match="continuous action space"):
        train("dqn", None, parse_train_config({"env_id": "shieldkit/CartPoleContinuous-v0"}), 1,
              out=tmp_path / "x", progress=False)

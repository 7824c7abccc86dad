"""Agents: pure pieces with exact expected answers (losses, networks, shaping, gate, replay,
checkpoints, metrics, config, evaluation)."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from shieldkit.agents.buffers import SOURCE_CODE, ReplayBuffer
from shieldkit.agents.checkpoints import (
    CheckpointError,
    load_checkpoint,
    rng_states,
    save_checkpoint,
    set_rng_states,
)
from shieldkit.agents.config import TrainConfig, parse_train_config, resolve
from shieldkit.agents.evaluation import convergence_episode, evaluate_greedy
from shieldkit.agents.gate import TeacherGate
from shieldkit.agents.losses import (
    double_dqn_target,
    dqn_target,
    huber_td,
    lyapunov_hinge,
    soft_update_,
    teacher_margin_loss,
)
from shieldkit.agents.metrics import EPISODE_COLUMNS, MetricsLogger, read_jsonl
from shieldkit.agents.networks import DuelingQNetwork, build_network, default_spec
from shieldkit.agents.shaping import ShapingConfig, potential, shape, shape_batch
from shieldkit.synthesis.errors import ConfigError

torch.set_num_threads(1)


# ---------------------------------------------------------------- targets and losses
def test_double_dqn_target_uses_online_argmax_and_target_value():
    r = torch.tensor([1.0, 0.5])
    d = torch.tensor([0.0, 1.0])
    q_online = torch.tensor([[3.0, 1.0], [2.0, 0.0]])  # argmax 0, 0
    q_target = torch.tensor([[10.0, 20.0], [30.0, 40.0]])
    y = double_dqn_target(r, d, q_online, q_target, gamma=0.5)
    assert y.tolist() == [1.0 + 0.5 * 10.0, 0.5]  # Q_target(s', 0), not max = 20; done: no bootstrap
    assert dqn_target(r, d, q_target, 0.5).tolist() == [1.0 + 0.5 * 20.0, 0.5]


def test_huber_and_td_sign():
    loss, td = huber_td(torch.tensor([0.0, 0.0]), torch.tensor([0.5, 2.0]))
    assert loss.tolist() == [0.125, 1.5]
    assert td.tolist() == [0.5, 2.0]


def test_soft_update_is_exact_polyak():
    t = [torch.full((3,), 1.0), torch.full((2, 2), -4.0)]
    o = [torch.full((3,), 5.0), torch.full((2, 2), 4.0)]
    soft_update_(t, o, tau=0.25)
    assert t[0].tolist() == [2.0, 2.0, 2.0]  # 0.75 * 1 + 0.25 * 5
    assert t[1].tolist() == [[-2.0, -2.0], [-2.0, -2.0]]
    assert o[0].tolist() == [5.0] * 3  # online untouched


def test_teacher_margin_loss_hand_values():
    q = torch.tensor([[1.0, 2.0], [1.0, 2.0]])
    a = torch.tensor([0, 1])
    # row 0: max(1 + 0, 2 + 0.8) - 1 = 1.8; row 1: max(1 + 0.8, 2) - 2 = 0
    assert teacher_margin_loss(q, a, torch.tensor([1.0, 1.0]), 0.8).item() == pytest.approx(0.9)
    assert teacher_margin_loss(q, a, torch.tensor([1.0, 0.0]), 0.8).item() == pytest.approx(1.8)
    assert teacher_margin_loss(q, a, torch.tensor([0.0, 0.0]), 0.8).item() == 0.0


def test_lyapunov_hinge_only_on_mixed_rows():
    q = torch.tensor([[1.0, 2.0], [1.0, 2.0], [5.0, 0.0]])
    adm = torch.tensor([[True, False], [True, True], [True, False]])
    # row 0: relu(2 - 1 + 0.1) = 1.1; row 1 all admissible: 0; row 2: relu(0 - 5 + 0.1) = 0
    assert lyapunov_hinge(q, adm, 0.1).item() == pytest.approx(1.1 / 3)


# ---------------------------------------------------------------- networks
def test_dueling_identity_and_layer_names():
    torch.manual_seed(0)
    net = DuelingQNetwork(4, 3, hidden=(8, 8), stream_hidden=5)
    x = torch.randn(6, 4)
    z = net.trunk(x)
    v, a = net.value(z), net.advantage(z)
    q = net.q_values(x)
    assert torch.allclose(q, v + a - a.mean(dim=1, keepdim=True))
    assert torch.allclose(q.mean(dim=1, keepdim=True), v, atol=1e-6)  # mean-subtracted: mean Q = V
    assert [type(m).__name__ for m in net.trunk] == ["Linear", "ReLU", "Linear", "ReLU"]
    assert net.value[0].out_features == 5 and net.advantage[2].out_features == 3


@pytest.mark.parametrize("kind,extra", [("q", {}), ("dueling", {}),
                                        ("c51", dict(n_atoms=11, v_min=0.0, v_max=10.0)),
                                        ("qr", dict(n_quantiles=7))])
def test_build_network_kinds(kind, extra):
    net = build_network(default_spec(kind, 4, 2, (16, 16), 8, **extra))
    assert net.q_values(torch.zeros(3, 4)).shape == (3, 2)
    assert net.trunk[0].in_features == 4 and net.trunk[2].out_features == 16


def test_build_network_refuses_bad_spec():
    with pytest.raises(ValueError, match="kind"):
        build_network({"obs_dim": 4})
    with pytest.raises(ValueError, match="unknown network kind"):
        build_network(default_spec("transformer"))


# ---------------------------------------------------------------- shaping
CFG = ShapingConfig()
S0 = np.array([0.0, 0.0, 0.0, 0.0])
S1 = np.array([0.5, 0.3, 0.25, 1.0])  # |x|/1 = .5, |θ|/.5 = .5, |θ̇|/2 = .5


def test_eq14_terms_by_hand():
    base = 1.0 + 2.0 * 0.5 + 1.5 * 0.5 + 0.5 * 0.5  # r_base + θ + θ̇ + x terms = 3.0
    assert shape(CFG, S0, S1, 1.0, False, False, 10) == pytest.approx(base + 0.005 * 10)
    only_theta = ShapingConfig(w_theta_dot=0, w_pos=0, w_time=0, r_base=0)
    assert shape(only_theta, S0, S1, 1.0, False, False, 3) == pytest.approx(1.0)
    only_time = ShapingConfig(w_theta=0, w_theta_dot=0, w_pos=0, r_base=0, w_time=0.5)
    assert shape(only_time, S0, S1, 1.0, False, False, 4) == pytest.approx(2.0)


def test_termination_penalty_and_truncation_bonus():
    base = 3.0
    term = shape(CFG, S0, S1, 1.0, True, False, 37)
    assert term == pytest.approx(base + 0.005 * 37 - 20.0)
    trunc = shape(CFG, S0, S1, 1.0, False, True, 500)
    assert trunc == pytest.approx(base + 0.005 * 500 + 100.0)  # no penalty at the time limit
    assert shape(ShapingConfig(mode="none"), S0, S1, 1.0, True, False, 3) == 1.0


def test_shape_batch_equals_scalar():
    rng = np.random.default_rng(0)
    o, o2 = rng.normal(size=(20, 4)), rng.normal(size=(20, 4))
    term = rng.random(20) < 0.3
    t = rng.integers(1, 501, size=20)
    t[0] = 500
    for mode in ("eq14", "potential", "none"):
        c = ShapingConfig(mode=mode)
        vec = shape_batch(c, o, o2, np.ones(20), term, ~term, t)
        one = [shape(c, o[i], o2[i], 1.0, bool(term[i]), not term[i], int(t[i])) for i in range(20)]
        assert np.allclose(vec, one)


def test_potential_mode_telescopes():
    c = ShapingConfig(mode="potential", gamma=0.9)
    rng = np.random.default_rng(1)
    states = rng.normal(scale=0.3, size=(13, 4))
    for terminated_end in (False, True):
        T = len(states) - 1
        f = [shape(c, states[k], states[k + 1], 0.0, terminated_end and k == T - 1, False, k + 1)
             for k in range(T)]
        disc = sum(c.gamma ** k * f[k] for k in range(T))
        phi_T = 0.0 if terminated_end else potential(c, states[T])
        assert disc == pytest.approx(c.gamma ** T * phi_T - potential(c, states[0]))


# ---------------------------------------------------------------- gate
def test_gate_schedule_and_draws():
    g = TeacherGate()
    assert g.alpha(0) == 0.8 and g.alpha(1) == pytest.approx(0.8 * 0.997)
    assert g.alpha(10_000) == 0.1
    assert TeacherGate(adaptive=False).alpha(500) == 0.8
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    draws = [g.use_teacher(r1, 3) for _ in range(200)]
    assert draws == [bool(u < g.alpha(3)) for u in r2.random(200)]


# ---------------------------------------------------------------- replay
def test_replay_ring_sample_and_state():
    b = ReplayBuffer(4, obs_dim=4)
    for i in range(6):
        b.add(np.full(4, i), i % 2, float(i), np.full(4, i + 0.5), i == 5, "shield_plan" if i == 4 else 1)
    assert len(b) == 4 and b.pos == 2
    assert b._rewards.tolist() == [4.0, 5.0, 2.0, 3.0]  # slots 0, 1 overwritten by 4, 5
    assert b.sources.tolist() == [SOURCE_CODE["shield_plan"], 1, 1, 1]
    batch = b.sample(16, torch.Generator().manual_seed(0))
    assert batch.obs.shape == (16, 4) and batch.actions.dtype == torch.int64
    assert batch.weights.tolist() == [1.0] * 16
    assert torch.equal(batch.rewards, batch.obs[:, 0])  # each transition stays together
    assert torch.equal(batch.dones, (batch.rewards == 5.0).float())
    b2 = ReplayBuffer(4)
    b2.load_state_dict(b.state_dict())
    assert torch.equal(b2.sample(16, torch.Generator().manual_seed(0)).obs, batch.obs)
    with pytest.raises(ValueError, match="does not fit"):
        ReplayBuffer(8).load_state_dict(b.state_dict())


# ---------------------------------------------------------------- checkpoints
def test_checkpoint_roundtrip_and_rng(tmp_path):
    rng = np.random.default_rng(9)
    rng.random()
    torch.manual_seed(3)
    p = save_checkpoint(tmp_path / "c.pt", {"rng": rng_states(rng), "x": torch.arange(3), "s": "a"})
    want = (rng.random(), torch.rand(1).item())
    s = load_checkpoint(p)
    other = np.random.default_rng(0)
    set_rng_states(s["rng"], other)
    assert (other.random(), torch.rand(1).item()) == want
    assert not (tmp_path / "c.pt.tmp").exists()


def test_checkpoint_corrupt_or_truncated(tmp_path):
    p = save_checkpoint(tmp_path / "c.pt", {"w": torch.zeros(1000)})
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="c.pt"):
        load_checkpoint(p)
    p.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(p)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


# ---------------------------------------------------------------- metrics
def test_metrics_columns_and_resume_truncation(tmp_path):
    log = MetricsLogger(tmp_path)
    for e in (1, 2, 3):
        log.log_episode({"episode": e, "loss": float("nan")})
        log.log_eval({"episode": e, "success_rate": 0.5})
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == EPISODE_COLUMNS
    assert read_jsonl(tmp_path / "metrics.jsonl")[0]["loss"] is None
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"episode": 4, "len')  # a writer killed mid-line
    MetricsLogger(tmp_path, resume_episode=2)
    assert [r["episode"] for r in read_jsonl(tmp_path / "metrics.jsonl")] == [1, 2]
    assert [r["episode"] for r in read_jsonl(tmp_path / "evals.jsonl")] == [1, 2]
    assert len((tmp_path / "metrics.csv").read_text().splitlines()) == 3
    with pytest.raises(KeyError, match="bogus"):
        log.log_episode({"episode": 5, "bogus": 1})


# ---------------------------------------------------------------- config
def test_config_presets_and_errors():
    c = resolve("hybrid-d3qn", TrainConfig())
    assert (c.agent.double, c.agent.dueling, c.teacher) == (True, True, "it2")
    ablated = resolve("hybrid-d3qn", parse_train_config({"agent": {"double": False}, "teacher": "type1"}))
    assert (ablated.agent.double, ablated.agent.dueling, ablated.teacher) == (False, True, "type1")
    assert resolve("dqn", TrainConfig()).agent.dueling is False
    with pytest.raises(ConfigError, match="train.agent.lrr: unknown field"):
        parse_train_config({"agent": {"lrr": 1e-3}})
    with pytest.raises(ConfigError, match="train.gate.alpha0"):
        parse_train_config({"gate": {"alpha0": 2.0}})
    with pytest.raises(ConfigError, match="unknown method"):
        resolve("sarsa", TrainConfig())


# ---------------------------------------------------------------- evaluation
def test_evaluate_greedy_matches_single_env_runs():
    def policy(o):
        return (o[:, 2] + 0.1 * o[:, 3] > 0).astype(np.int64)
    res = evaluate_greedy(policy, n_episodes=3, seed=7, max_steps=60)
    for i in range(3):
        env = gym.make("CartPole-v1", max_episode_steps=60)
        o, _ = env.reset(seed=7 + i)
        n, done = 0, False
        while not done:
            o, _, te, tr, _ = env.step(int(policy(o[None].astype(np.float32))[0]))
            n, done = n + 1, te or tr
        assert res.lengths[i] == n
    assert res.success_rate == np.mean(np.array(res.lengths) >= 60)


def test_convergence_episode():
    ev = [{"episode": e, "success_rate": s} for e, s in
          enumerate([0.0, 1.0, 0.9, 1.0, 0.95, 1.0, 1.0], start=1)]
    assert convergence_episode(ev) == 4  # episode 2 is followed by a 90 % eval
    assert convergence_episode(ev[:3]) is None
    assert convergence_episode([]) is None
    assert json.dumps(convergence_episode(ev)) == "4"

"""Agents: the one value agent — every preset updates, optional loss terms act, SB3-shaped
save/load/predict."""

import numpy as np
import pytest
import torch

from shieldkit.agents.checkpoints import CheckpointError
from shieldkit.agents.config import METHODS, AgentConfig, LossConfig, TrainConfig, resolve
from shieldkit.agents.per import PrioritizedReplay
from shieldkit.agents.value import ValueAgent

torch.set_num_threads(1)
SMALL = dict(hidden=(16, 16), stream_hidden=8, batch_size=32, buffer_size=256, n_atoms=11,
             v_min=0.0, v_max=50.0, n_quantiles=9)


def _agent(method, seed=0, losses=None, admissible_fn=None, **kw):
    cfg = resolve(method, TrainConfig(agent=AgentConfig(**{**SMALL, **kw}))).agent
    a = ValueAgent(cfg, 4, 2, seed, losses or LossConfig(teacher_margin=0.0), admissible_fn)
    rng = np.random.default_rng(seed)
    for i in range(100):
        a.buffer.add(rng.normal(size=4), i % 2, 1.0, rng.normal(size=4), i % 17 == 0, i % 3)
    return a


@pytest.mark.parametrize("method", [m for m in METHODS if m != "ppo"])
def test_every_preset_updates_and_is_deterministic(method):
    a, b = _agent(method), _agent(method)
    expected_kind = {"c51": "c51", "qrdqn": "qr", "dueling-ddqn": "dueling",
                     "hybrid-d3qn": "dueling"}.get(method, "q")
    assert a.spec["kind"] == expected_kind
    assert isinstance(a.buffer, PrioritizedReplay) == (method == "per")
    before = [p.clone() for p in a.target.parameters()]
    for _ in range(3):
        la, _ = a.update()
        lb, _ = b.update()
        assert torch.isfinite(la) and la.item() == lb.item()
    assert any(not torch.equal(p, q) for p, q in zip(before, a.target.parameters(), strict=True))
    x = np.random.default_rng(1).normal(size=(5, 4)).astype(np.float32)
    assert np.array_equal(a.q_values(x), b.q_values(x))


def test_optional_loss_terms_change_the_loss():
    def adm(obs):  # action 1 uncertified everywhere
        return np.tile(np.array([True, False]), (len(obs), 1))
    a0 = _agent("hybrid-d3qn")
    base = a0._loss(a0.buffer.sample(32, torch.Generator().manual_seed(0)))[0]
    for lc in (LossConfig(teacher_margin=1.0), LossConfig(teacher_margin=0.0, lyapunov=1.0, lyapunov_margin=10.0),
               LossConfig(teacher_margin=0.0, lipschitz=0.1)):
        a = _agent("hybrid-d3qn", losses=lc, admissible_fn=adm)
        loss = a._loss(a.buffer.sample(32, torch.Generator().manual_seed(0)))[0]
        assert loss.item() > base.item()


def test_teacher_margin_makes_greedy_imitate_teacher():
    a = _agent("hybrid-d3qn", losses=LossConfig(teacher_margin=5.0), lr=3e-3)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(256, 4)).astype(np.float32)
    teacher = (obs[:, 2] > 0).astype(int)
    for o, t in zip(obs, teacher, strict=True):
        a.buffer.add(o, t, 0.0, o, False, "teacher")
    for _ in range(300):
        a.update()
    assert (a.act_batch(obs) == teacher).mean() > 0.9


def test_save_load_predict(tmp_path):
    a = _agent("hybrid-d3qn")
    a.update()
    p = a.save(tmp_path / "agent.pt", include_buffer=True)
    b = ValueAgent.load(p)
    x = np.random.default_rng(2).normal(size=(4, 4))
    assert np.array_equal(a.q_values(x), b.q_values(x)) and len(b.buffer) == 100
    act, state = b.predict(x[0])
    assert state is None and int(act) in (0, 1) and b.predict(x)[0].shape == (4,)
    with pytest.raises(CheckpointError, match="does not fit"):
        _agent("dqn").load_state_dict(a.state_dict())
    (tmp_path / "bad.pt").write_bytes(p.read_bytes()[:50])
    with pytest.raises(CheckpointError, match="bad.pt"):
        ValueAgent.load(tmp_path / "bad.pt")


def test_learn_is_the_training_loop(tmp_path):
    from shieldkit.agents.config import parse_train_config
    a = _agent("dqn", learning_starts=16)
    cfg = parse_train_config({"eval": {"n_episodes": 2, "every_until": 2, "final_episodes": 2}})
    res = a.learn(2, out=tmp_path / "run", train_cfg=cfg)
    assert res.summary["env_steps"] > 0 and a.n_updates > 0
    run = (tmp_path / "run" / "run.json").read_text()
    assert '"teacher": "none"' in run and '"shield": false' in run


# ---------------------------------------------------------------- the autograd-free step
def _seeded(method, kw, losses, n_fill=100):
    """The agent of the recorded trajectories: seed 7, ``n_fill`` N(0, 1) transitions."""
    cfg = resolve(method, TrainConfig(agent=AgentConfig(**kw))).agent
    a = ValueAgent(cfg, 4, 2, 7, losses)
    rng = np.random.default_rng(7)
    for i in range(n_fill):
        a.buffer.add(rng.normal(size=4), i % 2, float(rng.normal()), rng.normal(size=4), i % 17 == 0, i % 3)
    return a


# recorded with the autograd-only update (before agents/mlp_grad.py), torch 2.13 CPU
RECORDED = {
    ("dqn", "small"): [0.430733323097229, 0.4224323630332947, 0.36637064814567566,
                       0.5134614706039429, 0.6472536325454712],
    ("per", "small"): [0.402215838432312, 0.1964263617992401, 0.15811292827129364,
                       0.15836507081985474, 0.17424547672271729],
    ("dueling-ddqn", "small"): [0.3813386857509613, 0.3971273899078369, 0.2875210642814636,
                                0.4834628999233246, 0.6508503556251526],
    ("hybrid-d3qn", "full"): [1.249480962753296, 1.1907165050506592, 1.2507717609405518,
                              1.2260541915893555, 1.2051702737808228],
}


@pytest.mark.parametrize("method,size", list(RECORDED))
def test_fixed_seed_reproduces_the_recorded_loss_trajectory(method, size):
    if size == "small":
        a = _seeded(method, SMALL, LossConfig(teacher_margin=0.0))
    else:  # 256-256, batch 128, teacher margin on: the P1 hybrid's step
        a = _seeded(method, dict(batch_size=128, buffer_size=5000), LossConfig(), n_fill=1000)
    losses = [a.update()[0].item() for _ in range(5)]
    # exact on the machine that recorded them; the tolerance only admits another CPU's
    # matmul rounding (a changed loss or gradient moves these by far more)
    assert losses == pytest.approx(RECORDED[method, size], rel=1e-6, abs=1e-7)


@pytest.mark.parametrize("method,losses", [
    ("dqn", LossConfig(teacher_margin=0.0)), ("ddqn", LossConfig(teacher_margin=0.0)),
    ("per", LossConfig(teacher_margin=0.0)), ("dueling-ddqn", LossConfig(teacher_margin=0.0)),
    ("hybrid-d3qn", LossConfig(teacher_margin=2.0, margin=0.8))])
def test_manual_gradients_equal_autograd_bit_for_bit(method, losses):
    a, b = _agent(method, losses=losses), _agent(method, losses=losses)
    assert a._manual_ok()
    b._grad_online = None  # b takes the autograd path
    assert not b._manual_ok()
    # each from its own buffer: a PER sample advances that buffer's beta schedule
    loss_m, q_m, prio_m = a._manual_grads(a.buffer.sample(32, torch.Generator().manual_seed(3)))
    loss_a, q_a, prio_a = b._loss(b.buffer.sample(32, torch.Generator().manual_seed(3)))
    loss_a.backward()
    assert loss_m.item() == loss_a.item() and torch.equal(q_m, q_a.detach())
    assert torch.equal(prio_m, prio_a) if a.cfg.per else prio_m is None  # |TD| only for PER
    for (name, p), r in zip(a.online.named_parameters(), b.online.parameters(), strict=True):
        assert torch.equal(p.grad, r.grad), name
    x = np.random.default_rng(4).normal(size=(20, 4)).astype(np.float32)
    assert [a.greedy(o) for o in x] == [b.greedy(o) for o in x] == list(b.act_batch(x))
    for _ in range(5):  # whole updates (clip + direct fused AdamW + Polyak) stay identical
        assert a.update()[0].item() == b.update()[0].item()
    for p, r in zip([*a.online.parameters(), *a.target.parameters()],
                    [*b.online.parameters(), *b.target.parameters()], strict=True):
        assert torch.equal(p, r)
    assert all(torch.equal(a.optimizer.state[p]["exp_avg_sq"], b.optimizer.state[r]["exp_avg_sq"])
               for p, r in zip(a.online.parameters(), b.online.parameters(), strict=True))


def test_manual_step_resumes_after_load_state_dict(tmp_path):
    a = _agent("hybrid-d3qn", losses=LossConfig())
    for _ in range(3):
        a.update()
    b = ValueAgent.load(a.save(tmp_path / "a.pt", include_buffer=True), losses=LossConfig())
    assert b._manual_ok()  # its optimizer state tensors are the loaded ones, not a's
    assert [a.update()[0].item() for _ in range(3)] == [b.update()[0].item() for _ in range(3)]

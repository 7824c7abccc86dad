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

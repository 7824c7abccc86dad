"""Loading policies to verify: SB3 zips (without unpickling), shieldkit run dirs, refusals."""

from __future__ import annotations

import io
import json
import pickle
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch
from verify_cases import TinyQ

from shieldkit.agents.networks import build_network, default_spec
from shieldkit.safety.artifact import read_artifact
from shieldkit.verify.policy_io import PolicyFileError, check_spaces, load_any, load_sb3_zip

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def sb3_dqn(tmp_path_factory):
    from stable_baselines3 import DQN

    model = DQN("MlpPolicy", gym.make("CartPole-v1"), learning_starts=50, train_freq=4, buffer_size=1000,
                policy_kwargs={"net_arch": [16, 16]}, seed=0, device="cpu")
    model.learn(200)
    path = tmp_path_factory.mktemp("sb3") / "dqn.zip"
    model.save(path)
    return model, path


def test_sb3_dqn_zip_matches_the_model(sb3_dqn):
    model, path = sb3_dqn
    pol = load_sb3_zip(path)
    assert pol.kind == "sb3-dqn" and pol.obs_dim == 4 and pol.n_actions == 2
    assert [tuple(w.shape) for w in pol.chain.weights] == [(16, 4), (16, 16), (2, 16)]
    obs = np.random.default_rng(0).normal(size=(300, 4)).astype(np.float32) * 0.5
    with torch.no_grad():
        q = model.q_net(torch.as_tensor(obs)).numpy()
    assert np.allclose(pol.q_values(obs), q, atol=1e-5)
    assert (pol.act(obs) == model.predict(obs, deterministic=True)[0]).all()


@pytest.mark.parametrize("activation", [None, torch.nn.ReLU])
def test_sb3_ppo_zip_matches_with_default_and_named_activation(tmp_path, activation):
    from stable_baselines3 import PPO

    kw = {"net_arch": [8, 8]} | ({"activation_fn": activation} if activation else {})
    model = PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=32, batch_size=32, n_epochs=1,
                policy_kwargs=kw, seed=0, device="cpu")
    model.learn(32)
    model.save(tmp_path / "ppo.zip")
    pol = load_any(tmp_path / "ppo.zip")
    # Tanh is SB3's default for PPO; a named one is read from the readable repr, not unpickled
    assert pol.kind == "sb3-ppo" and pol.chain.activation == ("relu" if activation else "tanh")
    obs = np.random.default_rng(1).normal(size=(200, 4)).astype(np.float32) * 3
    with torch.no_grad():  # log-probabilities differ from the logits by a per-row constant
        logp = model.policy.get_distribution(torch.as_tensor(obs)).distribution.logits.numpy()
    q = pol.q_values(obs)
    assert np.allclose(q[:, 1] - q[:, 0], logp[:, 1] - logp[:, 0], atol=1e-4)
    assert (pol.act(obs) == model.predict(obs, deterministic=True)[0]).all()


def test_pickled_payload_is_never_executed(tmp_path):
    class Boom:
        def __reduce__(self):
            return (print, ("pwned",))

    bad = tmp_path / "evil.zip"
    with zipfile.ZipFile(bad, "w") as zf:
        zf.writestr("data", json.dumps({}))
        zf.writestr("policy.pth", pickle.dumps({"q_net.q_net.0.weight": Boom()}, protocol=2))
    with pytest.raises(PolicyFileError, match="weights_only"):
        load_sb3_zip(bad)


def test_bad_files_get_clear_errors(tmp_path, sb3_dqn):
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(PolicyFileError, match="not a run directory and not"):
        load_any(tmp_path / "junk.zip")
    with pytest.raises(PolicyFileError, match="no such file"):
        load_any(tmp_path / "missing")
    with zipfile.ZipFile(tmp_path / "empty.zip", "w") as zf:
        zf.writestr("data", "{}")
    with pytest.raises(PolicyFileError, match="no policy.pth"):
        load_any(tmp_path / "empty.zip")
    buf = io.BytesIO()
    torch.save({"foo.weight": torch.zeros(2, 2)}, buf)
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as zf:
        zf.writestr("data", "{}")
        zf.writestr("policy.pth", buf.getvalue())
    with pytest.raises(PolicyFileError, match="neither a DQN"):
        load_any(tmp_path / "other.zip")
    d = tmp_path / "vn"
    d.mkdir()
    (d / "dqn.zip").write_bytes(sb3_dqn[1].read_bytes())
    (d / "vecnormalize.pkl").write_bytes(b"x")
    with pytest.raises(PolicyFileError, match="normalization"):
        load_any(d / "dqn.zip")
    (tmp_path / "notarun").mkdir()
    with pytest.raises(PolicyFileError, match="policy.json"):
        load_any(tmp_path / "notarun")


def test_run_directory_through_the_agents_loader(tmp_path):
    spec = default_spec("dueling", hidden=(16, 16), stream_hidden=8)
    net = build_network(spec)
    torch.save(net.state_dict(), tmp_path / "policy.pt")
    (tmp_path / "policy.json").write_text(json.dumps({"method": "hybrid-d3qn", "network": spec}))
    pol = load_any(tmp_path)
    x = torch.randn(50, 4)
    assert np.allclose(pol.q_values(x.numpy()), net.q_values(x).detach().numpy(), atol=1e-5)
    assert len(pol.chain.weights) == 4  # trunk 2 + stacked streams + folded dueling read-out


def test_space_mismatch_is_refused(tmp_path):
    from verify_cases import sampled_artifact

    from shieldkit.verify.policy_io import policy_from_network

    art = read_artifact(sampled_artifact(tmp_path / "a", shape=(4, 4, 4, 4)))
    with pytest.raises(PolicyFileError, match="observation dimension 3"):
        check_spaces(policy_from_network(TinyQ(obs_dim=3), {"kind": "q", "obs_dim": 3}), art)
    with pytest.raises(PolicyFileError, match="3 actions"):
        check_spaces(policy_from_network(TinyQ(n_actions=3), {"kind": "q", "n_actions": 3}), art)

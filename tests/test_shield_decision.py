"""One shield decision: the single-state path equals the vectorized reference; plans only from
inside the certificate; rows reset themselves; the membership hook; exact plant checks."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from test_shield import HI, LO, synthetic_discrete
from test_shield_plans import _arrays, _write

from shieldkit.safety import membership as M
from shieldkit.safety.artifact import read_artifact
from shieldkit.safety.bits import pack_admissible, unpack_admissible
from shieldkit.safety.shield import ShieldFilter
from shieldkit.safety.variants import ParameterMismatch, SensorNoise
from shieldkit.safety.wrapper import ShieldVectorWrapper, ShieldWrapper
from shieldkit.synthesis.errors import ArtifactError, ConfigError
from shieldkit.synthesis.plant import step


@pytest.fixture(scope="module")
def arts(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("decision")
    _, _, arrays = _arrays()
    return {"plans": read_artifact(_write(tmp, arrays)),
            "table": read_artifact(synthetic_discrete(tmp, name="t")),
            "table_no_upper": read_artifact(synthetic_discrete(tmp, name="u", with_upper=False))}


def _observation(rng, x):
    r = rng.random()
    if r < 0.03:
        return np.array([np.nan, 0.0, 0.0, 0.0])
    if r < 0.06:
        return rng.uniform(LO, HI) * 1.5  # often off the grid
    return x


@pytest.mark.parametrize("name", ["plans", "table", "table_no_upper"])
def test_single_state_path_equals_the_vectorized_reference(arts, name):
    """N independent single-state shields and one batched shield see the same closed loop."""
    art = arts[name]
    rng = np.random.default_rng(1)
    N = 24
    singles = [ShieldFilter(art) for _ in range(N)]
    batch = ShieldFilter(art)
    X = rng.uniform(LO, HI, (N, 4)) * rng.choice([0.02, 0.3, 1.0], (N, 1))
    seen = set()
    for _ in range(80):
        obs = np.stack([_observation(rng, x) for x in X]).astype(float)
        obs[::3] = obs[::3].astype(np.float32)  # CartPole's float32 observations, same values for both paths
        prop = rng.choice([0, 1, 1, 0, -1, 5], N)
        exb, recb = batch.filter_batch(obs, prop)
        for i in range(N):
            x_in = (obs[i].astype(np.float32), obs[i], obs[i].tolist())[i % 3]  # float32, float64, list
            ex, rec = singles[i].filter(x_in, int(prop[i]))
            assert ex == exb[i]
            assert rec.reason == recb["reason"][i]
            assert rec.intervened == recb["intervened"][i] and rec.backup_used == recb["backup_used"][i]
            np.testing.assert_equal(rec.margin, recb["margin"][i])
            seen.add(rec.reason)
        if art.cell_plan is not None:
            assert [s.plan_running for s in singles] == batch._planN.running().tolist()
        X = np.clip(step(X, art.forces[exb]), LO * 0.999, HI * 0.999)
        X = np.where(rng.random((N, 1)) < 0.1, rng.uniform(LO, HI, (N, 4)) * 0.05, X)
    assert {"admissible", "outside_certificate", "nan_observation"} <= seen
    if art.cell_plan is not None:
        assert "backup_plan" in seen


def test_no_plan_starts_outside_the_certificate(tmp_path):
    """A cell with a plan, a measured state beyond the safe set: decide again every step, flagged."""
    lq, _, arrays = _arrays()
    x = np.array([0.05, 0.0, 0.0, 0.0])  # in the center cell (40), which has a 3-step plan
    c_n = 0.5 * float(x @ lq.P @ x)  # x is beyond V(c_n)
    from test_shield import _base_fields

    from shieldkit.safety.artifact import write_artifact
    backup = {"kind": "plan-table", "table": "cell_backup", "plan_horizon": 4, "action_map": {"0": -10.0, "1": 10.0}}
    art = read_artifact(write_artifact(tmp_path / "o", arrays, **_base_fields(
        c_n, backup=backup, action_space={"kind": "discrete", "n": 2})))
    sh = ShieldFilter(art)
    for _ in range(3):
        ex, rec = sh.filter(x, 0)
        assert (rec.reason, rec.backup_used, sh.plan_running) == ("outside_certificate", True, False)
        assert ex == 1  # the cell's table action (its plan's first action)
    exb, recb = sh.filter_batch(np.stack([x, x]), [0, 0])
    assert recb["reason"].tolist() == ["outside_certificate"] * 2 and not sh._planN.running().any()


def test_filter_batch_reset_rows_and_a_changed_batch_size(arts):
    sh = ShieldFilter(arts["plans"])
    X = np.zeros((3, 4))
    rec = sh.filter_batch(X, [0, 0, 0])[1]
    assert rec["reason"].tolist() == ["backup"] * 3
    rec = sh.filter_batch(X, [0, 0, 0], reset=[1])[1]  # row 1 starts a new episode
    assert rec["reason"].tolist() == ["backup_plan", "backup", "backup_plan"]
    with pytest.raises(ConfigError, match="batch size changed"):
        sh.filter_batch(np.zeros((2, 4)), [0, 0])
    sh.reset_batch()
    assert sh.filter_batch(np.zeros((2, 4)), [0, 0])[1]["reason"].tolist() == ["backup"] * 2


@pytest.mark.parametrize("autoreset", [gym.vector.AutoresetMode.NEXT_STEP, gym.vector.AutoresetMode.SAME_STEP])
def test_vector_wrapper_resets_rows_on_done(arts, autoreset):
    """No row ever carries a plan into its next episode (the reset step included)."""
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(4)], autoreset_mode=autoreset)
    env = ShieldVectorWrapper(envs, arts["plans"])
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n_done = n_plan = 0
    prev_done = np.zeros(4, bool)
    for _ in range(300):
        obs, r, term, trunc, info = env.step(rng.integers(0, 2, 4))
        running = env.shield._planN.running()
        reset_now = prev_done if autoreset == gym.vector.AutoresetMode.NEXT_STEP else np.zeros(4, bool)
        assert not running[reset_now].any()
        done = term | trunc
        n_done += int(done.sum())
        n_plan += int((info["shield"]["reason"] == "backup_plan").sum())
        if autoreset == gym.vector.AutoresetMode.SAME_STEP and prev_done.any():  # a new episode's first step
            assert not (info["shield"]["reason"][prev_done] == "backup_plan").any()
        prev_done = done
    assert n_done > 0 and n_plan > 0  # both events happen, so the checks above are not vacuous
    with pytest.raises(ArtifactError, match="autoreset_mode"):
        ShieldVectorWrapper(gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")],
                                                     autoreset_mode=gym.vector.AutoresetMode.DISABLED), arts["plans"])


def test_membership_hook_decides_inside(arts, monkeypatch):
    """A registered membership (e.g. a cell safe set) replaces the ellipsoid test in both paths."""
    art = arts["table"]

    class Half:
        kind = "half"

        def __init__(self, a):
            self.cell_inside = np.arange(a.grid.n_cells) % 2 == 0

        def inside(self, X, cell):
            return self.cell_inside[cell]

        def inside_one(self, x, cell):
            return bool(self.cell_inside[cell])

    M.register_membership("half", Half)
    monkeypatch.setattr(M, "safe_set_kind", lambda manifest: "half")
    sh = ShieldFilter(art)
    rng = np.random.default_rng(3)
    X = rng.uniform(LO, HI, (400, 4)) * 0.3
    cells = art.cell_index(X)
    ok = (cells >= 0) & (art.cell_backup[np.maximum(cells, 0)] >= 0)
    exb, recb = sh.filter_batch(X, np.zeros(400, int))
    odd = ok & (cells % 2 == 1)
    assert odd.any() and (recb["reason"][odd] == "outside_certificate").all()
    assert (recb["reason"][ok & (cells % 2 == 0)] != "outside_certificate").all()
    for i in range(400):
        assert sh.filter(X[i], 0)[1].reason == recb["reason"][i]
    monkeypatch.setattr(M, "safe_set_kind", lambda manifest: "unknown-kind")
    with pytest.raises(ArtifactError, match="safe_set.kind"):
        ShieldFilter(art)


def test_bits_pack_and_unpack_are_inverse():
    rng = np.random.default_rng(0)
    for k in (1, 2, 5, 8):
        m = rng.random((50, k)) < 0.5
        np.testing.assert_array_equal(unpack_admissible(pack_admissible(m), k), m)
    with pytest.raises(ConfigError):
        pack_admissible(np.zeros((3, 9), bool))


def test_wrapper_plant_check_is_exact(arts):
    art = arts["table"]  # certified: masspole [0.08, 0.12], noise 0, tau 0.02, gravity 9.8, force 10
    env = gym.make("CartPole-v1")
    env.unwrapped.tau = 0.02 * (1 + 1e-12)  # np.isclose accepted this
    with pytest.raises(ArtifactError, match="tau"):
        ShieldWrapper(env, art)
    with pytest.raises(ArtifactError, match="masspole"):
        ShieldWrapper(ParameterMismatch(gym.make("CartPole-v1"), masspole=0.12 + 1e-12), art)
    ShieldWrapper(ParameterMismatch(gym.make("CartPole-v1"), masspole=0.12), art)  # the box is closed
    env = gym.make("CartPole-v1")
    env.unwrapped.force_mag = 10.0 * (1 + 1e-12)
    with pytest.raises(ArtifactError, match="force_gain"):
        ShieldWrapper(env, art)
    with pytest.raises(ArtifactError, match="noise_bound"):
        ShieldWrapper(SensorNoise(gym.make("CartPole-v1"), [0.0, 0.0, 1e-13, 0.0]), art)


# --------------------------------------------------------------------------- falsification through the real shield

from test_shield import real_art  # noqa: E402, F401  (the session's real plan artifact)

from shieldkit.verify.falsify_shield import falsify_shield  # noqa: E402


@pytest.mark.parametrize("agent, noise_mode", [("backup", "uniform"), ("random", "uniform"),
                                               ("adversarial", "vertex")])
def test_real_certificate_survives_1e4_starts_through_the_shield(real_art, agent, noise_mode):  # noqa: F811
    rep = falsify_shield(real_art, agent=agent, n_starts=10_000, horizon=200, seed=7, noise_mode=noise_mode)
    assert rep.n_starts == 10_000 and rep.reasons  # it ran, through filter_batch
    assert rep.n_terminated == 0 and rep.n_decision_exits == 0 and rep.n_outside_decisions == 0, rep.summary()
    assert rep.max_v_ratio_decisions <= 1.0
    if agent != "backup":
        assert rep.intervention_rate > 0  # the shield had to act, so the zeros above say something


def test_falsifier_catches_a_table_that_is_not_a_certificate(arts):
    """Sampled (uncertified) tables and a heavier pole than the box: the falsifier must say so."""
    rep = falsify_shield(arts["table"], agent="adversarial", n_starts=2000, horizon=100, seed=0,
                         param_box={"masspole": (0.3, 0.5)}, noise_mode="vertex")
    assert not rep.sound and (rep.n_decision_exits > 0 or rep.n_terminated > 0 or rep.n_outside_decisions > 0)

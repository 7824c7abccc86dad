"""Re-certification hook (agents/recertify.py and train(recertify=...)) on a tiny real plan artifact.

The artifact: the default plan P on a 10⁴ grid, horizon 5, no noise, no parameter box,
certified at 0.5 × the constraint level (≈ 2 s). On this grid the same certificate holds
at 0.6 and 0.7 but not at 0.8 (20 of ~6 000 cells without a plan), which gives an exact
accept case (0.8 → 0.6) and an exact reject case (0.8 alone).
"""

import json
from pathlib import Path

import numpy as np
import pytest

from shieldkit.agents.config import TrainConfig
from shieldkit.agents.recertify import RecertifyConfig, TransitionLog, recertify
from shieldkit.agents.train import train
from shieldkit.safety.artifact import read_artifact, write_artifact
from shieldkit.safety.certify.geometry import cartpole_state_bounds, constraint_level
from shieldkit.safety.plans import PLAN_P, certify_backup_plans
from shieldkit.synthesis.plant import NOMINAL

TINY = dict(cells=10, horizon=5, noise=np.zeros(4), max_split=2, reset_box=0.0, n_workers=1)
C_BOX = constraint_level(np.array(PLAN_P), cartpole_state_bounds(NOMINAL))


def _write(res, path):
    fields = dict(
        plant={"name": "cartpole", "parameters": NOMINAL.as_dict()}, uncertainty={},
        backup={"kind": "plan-table", "gain": "K", "table": "cell_backup", "plan_horizon": 5,
                "action_map": {"0": -10.0, "1": 10.0}},
        action_space={"kind": "discrete", "n": 2}, c_n=res.c, c_0=res.c,
        solver={"name": "none", "status": "test"}, certificate={"plans": {"reset_box": 0.0}})
    return write_artifact(path, {**res.to_arrays(), "K": np.array([[1.0, 1.5, 30.0, 5.0]])}, created=None, **fields)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    res = certify_backup_plans(PLAN_P, level_fractions=(0.5,), **TINY)
    assert res.certified
    return read_artifact(_write(res, tmp_path_factory.mktemp("tiny") / "art"))


def _transitions(n=300, seed=0):
    rng = np.random.default_rng(seed)
    log = TransitionLog(capacity=16)  # forces the doubling
    for _ in range(n):
        x = rng.uniform(-0.05, 0.05, 4)
        log.add(x, 10.0 * rng.choice([-1, 1]), x + 0.01)
    return log


def test_transition_log_grows_and_round_trips():
    log = _transitions(40)
    z, xn = log.arrays()
    assert z.shape == (40, 5) and xn.shape == (40, 4)
    assert np.array_equal(xn, z[:, :4] + 0.01) and set(np.abs(z[:, 4])) == {10.0}
    back = TransitionLog()
    back.load_state_dict(log.state_dict())
    assert back.n == 40 and np.array_equal(back.arrays()[0], z) and np.array_equal(back.arrays()[1], xn)


def test_robust_recert_grows_the_level_and_writes_a_verified_artifact(tiny, tmp_path):
    z, xn = _transitions().arrays()
    r = recertify(tiny, z, xn, RecertifyConfig(levels=(0.8, 0.6), max_split=2), tmp_path / "new")
    assert r.accepted, r.reason
    assert r.c_old == pytest.approx(0.5 * C_BOX) and r.c_new == pytest.approx(0.6 * C_BOX)
    new = read_artifact(r.artifact_dir)  # hashes and consistency checks pass
    assert new.manifest.c_n == pytest.approx(0.6 * C_BOX)
    assert new.manifest.certificate["recertified"]["from_c_n"] == pytest.approx(0.5 * C_BOX)
    assert new.manifest.certificate["recertified"]["n_transitions"] == 300
    assert r.row(3)["volume_ratio"] == pytest.approx(1.44)  # (0.6 / 0.5)² in 4-D
    # the safe set grew: every state of the old V(c) is inside the new one, same P
    x = np.random.default_rng(1).normal(size=(2000, 4))
    assert np.all(new.in_safe_set(x)[tiny.in_safe_set(x)])


def test_recert_rejects_an_uncertified_level_and_too_little_data(tiny, tmp_path):
    z, xn = _transitions().arrays()
    r = recertify(tiny, z, xn, RecertifyConfig(levels=(0.8,), max_split=2), tmp_path / "no")
    assert not r.accepted and r.artifact_dir is None and "not certified" in r.reason
    assert not (tmp_path / "no").exists()
    r = recertify(tiny, z[:50], xn[:50], RecertifyConfig(min_transitions=100), tmp_path / "few")
    assert not r.accepted and "only 50 transitions" in r.reason and r.certify_s == 0.0


RUN_CFG = {"max_steps": 80, "checkpoint_every": 1,
           "agent": {"hidden": [16], "stream_hidden": 8, "learning_starts": 32, "batch_size": 16},
           "eval": {"n_episodes": 2, "every_until": 3, "final_episodes": 2}}
RUN_RC = RecertifyConfig(every=1, levels=(0.6,), min_transitions=50, max_split=2)


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def recert_run(tiny, tmp_path_factory):
    """3 episodes, re-certified after episodes 1 and 2 (not after the last), uninterrupted."""
    out = tmp_path_factory.mktemp("recert") / "run"
    res = train("hybrid-d3qn", tiny, TrainConfig.model_validate(RUN_CFG), episodes=3, seed=0, out=out,
                progress=False, recertify=RUN_RC)
    return out, res.summary


def test_train_swaps_the_shield_to_the_recertified_artifact(recert_run):
    out, s = recert_run
    rows = _lines(out / "recert.jsonl")
    assert [r["episode"] for r in rows] == [1, 2]  # every episode but the last
    steps = [r["env_steps"] for r in _lines(out / "metrics.jsonl")]
    assert all(r["accepted"] for r in rows)
    assert [r["n_transitions"] for r in rows] == steps[:2]  # every executed step, no more
    assert rows[0]["c_old"] == pytest.approx(0.5 * C_BOX) and rows[1]["c_old"] == pytest.approx(0.6 * C_BOX)
    assert s["recert_accepted"] == 2 and s["final_artifact"].endswith("ep0002")
    run = json.loads((out / "run.json").read_text())
    assert run["recertify"]["every"] == 1 and run["config"]["recertify"] == run["recertify"]


def test_run_killed_after_a_recert_resumes_exactly(recert_run, tiny, tmp_path, monkeypatch):
    # killed in the worst window: episode 2's new artifact is written and in use, but the
    # checkpoint still says episode 1 (shield: ep0001's artifact, 1 logged attempt)
    import shieldkit.agents.train as tr

    real = tr._recertify_step

    def dies_after_episode_2(*a, **kw):
        out = real(*a, **kw)
        if a[8] == 2:  # _recertify_step(env, art, tlog, rc, cfg, agent, n_actions, out, ep, ...)
            raise KeyboardInterrupt("killed")
        return out

    run, cfg = tmp_path / "run", TrainConfig.model_validate(RUN_CFG)
    monkeypatch.setattr(tr, "_recertify_step", dies_after_episode_2)
    with pytest.raises(KeyboardInterrupt):
        train("hybrid-d3qn", tiny, cfg, episodes=3, seed=0, out=run, progress=False, recertify=RUN_RC)
    assert len(_lines(run / "recert.jsonl")) == 2 and (run / "recert" / "ep0002").is_dir()
    monkeypatch.setattr(tr, "_recertify_step", real)
    s = train("hybrid-d3qn", tiny, cfg, episodes=3, seed=0, out=run, progress=False, resume=True,
              recertify=RUN_RC).summary
    ref, _ = recert_run

    def strip(rows, drop=("wall_s", "gp_s", "certify_s")):
        return [{k: Path(v).name if k == "artifact" and v else v for k, v in r.items() if k not in drop}
                for r in rows]
    for name in ("metrics.jsonl", "evals.jsonl", "recert.jsonl"):
        assert strip(_lines(run / name)) == strip(_lines(ref / name)), name
    same = ("convergence_episode", "final_greedy_success", "train_terminations", "intervention_rate",
            "env_steps", "recertifications", "recert_accepted")
    assert {k: s[k] for k in same} == {k: recert_run[1][k] for k in same}
    assert Path(s["final_artifact"]) == run / "recert" / "ep0002"
    # a resume must not change the hook: another RecertifyConfig is another run
    from shieldkit.agents.checkpoints import CheckpointError
    with pytest.raises(CheckpointError, match="differs"):
        train("hybrid-d3qn", tiny, cfg, episodes=4, seed=0, out=run, progress=False, resume=True,
              recertify=RUN_RC.model_copy(update={"every": 2}))


def test_gp_recert_fits_the_band_on_the_data_and_the_band_enters_the_certificate(tiny, tmp_path):
    # transitions of a plant 5 % heavier in the pole than the nominal: the band is not zero, and
    # on this coarse grid it costs 0.6 its certificate (4 cells), which the robust re-check passes
    from shieldkit.synthesis import plant

    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (400, 4)) * np.array([0.5, 0.5, 0.1, 0.5])
    u = 10.0 * rng.choice([-1.0, 1.0], 400)
    xn = plant.step(x, u, NOMINAL.with_(masspole=0.105))
    cfg = RecertifyConfig(model="gp", levels=(0.6,), max_split=2, max_points=300)
    r = recertify(tiny, np.column_stack([x, u]), xn, cfg, tmp_path / "gp")
    assert not r.accepted and "not certified" in r.reason and "of 6030 cells" in r.reason
    assert r.gp_s > 0 and r.certify_s > 0 and not (tmp_path / "gp").exists()

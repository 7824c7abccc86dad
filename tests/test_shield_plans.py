"""Plan-table artifacts: the shield's plan state machine, batching, wrapper reset, refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_shield import HI, LO, _base_fields, _lqr

from shieldkit.safety.artifact import pack_admissible, read_artifact, write_artifact
from shieldkit.safety.grid import Grid
from shieldkit.safety.shield import ShieldFilter
from shieldkit.synthesis.errors import ArtifactError

SHAPE = (3, 3, 3, 3)
PLAN = (1, 0, 1)  # cell 40 (the center cell): a 3-step plan, no one-step bit


def _arrays():
    lq = _lqr()
    grid = Grid(lo=LO, hi=HI, shape=SHAPE)
    n = grid.n_cells
    plan = np.full((n, 4), -1, np.int8)
    length = np.zeros(n, np.int8)
    adm = np.zeros((n, 2), bool)
    plan[:, 0] = 0
    length[:] = 1
    adm[:, 0] = True  # elsewhere: action 0 is one-step admissible, a length-1 plan
    plan[40, :3] = PLAN
    length[40] = 3
    adm[40] = False
    return lq, grid, {
        "P": lq.P, "K": lq.K, **grid.to_arrays(), "noise_bound": np.zeros(4),
        "cell_plan": plan, "cell_plan_length": length, "cell_backup": plan[:, 0].copy(),
        "cell_admissible": pack_admissible(adm), "cell_admissible_decrease": pack_admissible(adm),
    }


def _write(tmp, arrays, name="p", **backup_over):
    backup = {"kind": "plan-table", "table": "cell_backup", "plan_horizon": 4,
              "action_map": {"0": -10.0, "1": 10.0}, **backup_over}
    fields = _base_fields(1e9, backup=backup, action_space={"kind": "discrete", "n": 2})
    return write_artifact(tmp / name, arrays, **fields)


@pytest.fixture()
def art(tmp_path):
    _, _, arrays = _arrays()
    return read_artifact(_write(tmp_path, arrays))


def test_plan_runs_to_its_end_whatever_the_measurement(art):
    sh = ShieldFilter(art)
    center = np.zeros(4)
    ex, rec = sh.filter(center, 0)
    assert (ex, rec.reason, rec.backup_used, rec.intervened) == (1, "backup", True, True)
    assert sh.plan_running
    ex2, rec2 = sh.filter(np.array([np.nan] * 4), 1)  # even a NaN observation does not stop it
    assert (ex2, rec2.reason, rec2.intervened) == (0, "backup_plan", True)
    ex3, rec3 = sh.filter(np.array([2.0, 2.0, 0.2, 2.0]), 1)
    assert (ex3, rec3.reason, rec3.intervened) == (1, "backup_plan", False)
    assert not sh.plan_running
    ex4, rec4 = sh.filter(np.array([2.0, 2.0, 0.2, 2.0]), 1)  # decisions resume: action 0 is admissible
    assert (ex4, rec4.reason) == (0, "alternative")


def test_admissible_proposal_does_not_start_a_plan(art):
    sh = ShieldFilter(art)
    x = np.array([2.0, 2.0, 0.2, 2.0])
    ex, rec = sh.filter(x, 0)
    assert (ex, rec.reason, sh.plan_running) == (0, "admissible", False)


def test_reset_drops_a_running_plan(art):
    sh = ShieldFilter(art)
    sh.filter(np.zeros(4), 0)
    assert sh.plan_running
    sh.reset()
    assert not sh.plan_running
    assert sh.filter(np.zeros(4), 1)[1].reason == "backup"  # the plan starts afresh


def test_batch_keeps_one_plan_per_row(art):
    sh = ShieldFilter(art)
    X = np.array([np.zeros(4), [2.0, 2.0, 0.2, 2.0]])
    seq = []
    for _ in range(4):
        ex, rec = sh.filter_batch(X, np.array([0, 0]))
        seq.append((ex.tolist(), rec["reason"].tolist()))
    assert [s[0][0] for s in seq[:3]] == list(PLAN)
    assert seq[1][1][0] == seq[2][1][0] == "backup_plan"
    assert seq[3][1][0] == "backup"  # the plan ended; the next decision starts it again
    assert all(s[0][1] == 0 and s[1][1] == "admissible" for s in seq)
    sh.filter_batch(X, np.array([0, 0]))
    sh.reset_batch([0])
    assert sh.filter_batch(X, np.array([0, 0]))[1]["reason"][0] == "backup"


def test_single_and_batch_plans_agree(art):
    rng = np.random.default_rng(0)
    single, batch = ShieldFilter(art), ShieldFilter(art)
    for _ in range(60):
        x = rng.uniform(LO, HI) * rng.choice([0.0, 1.0])
        a = int(rng.integers(0, 2))
        ex1, r1 = single.filter(x, a)
        ex2, r2 = batch.filter_batch(x[None], np.array([a]))
        assert ex1 == int(ex2[0]) and r1.reason == r2["reason"][0]


@pytest.mark.parametrize("mutate, msg", [
    (lambda a: a["cell_plan"].__setitem__((0, 2), 1), "cell_plan"),
    (lambda a: a["cell_plan_length"].__setitem__(0, 9), "cell_plan_length"),
    (lambda a: a["cell_backup"].__setitem__(40, 0), "cell_backup"),
    (lambda a: a.pop("cell_plan"), "cell_plan"),
])
def test_inconsistent_plans_are_refused(tmp_path, mutate, msg):
    _, _, arrays = _arrays()
    mutate(arrays)
    with pytest.raises(ArtifactError, match=msg):
        _write(tmp_path, arrays)


def test_plan_horizon_required(tmp_path):
    _, _, arrays = _arrays()
    with pytest.raises(ArtifactError, match="plan_horizon"):
        _write(tmp_path, arrays, plan_horizon=None)


def test_tampered_plan_array_is_refused(tmp_path):
    _, _, arrays = _arrays()
    path = _write(tmp_path, arrays)
    with np.load(path / "arrays.npz", allow_pickle=False) as z:
        d = {k: z[k].copy() for k in z.files}
    d["cell_plan"][40, 0] = 0
    np.savez(path / "arrays.npz", **d)
    with pytest.raises(ArtifactError, match="cell_plan"):
        read_artifact(path)
    json.loads((path / "manifest.json").read_text())

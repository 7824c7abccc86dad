"""agents.experiment: task list of a profile, pool execution, resume, failures (fake task fn)."""

import json
import os
from dataclasses import replace
from pathlib import Path

import pytest

from shieldkit.agents.experiment import (
    ABLATIONS,
    PROFILES,
    SENSITIVITY,
    ExperimentError,
    atomic_json,
    run_experiment,
    spec_from_dict,
    task_list,
)
from shieldkit.synthesis.errors import ConfigError


def fake_task(spec: dict, root: str, artifact):
    """A trivial run: one line per call in calls.log, then task.json with the spec's key."""
    spec_obj = spec_from_dict(spec)
    run_dir = Path(root) / "runs" / spec["run_id"]
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(Path(root) / "calls.log", "a") as f:
        f.write(spec["run_id"] + "\n")
    if spec["seed"] == 123 and os.environ.get("FAKE_FAIL") == "1":
        raise RuntimeError("boom")
    rec = {"key": spec_obj.key, "spec": spec, "value": spec["seed"] * 2 + len(spec["run_id"])}
    atomic_json(run_dir / "task.json", rec)
    return rec


SMALL = replace(PROFILES["tiny"], name="small")


def test_task_list_covers_the_protocol_once():
    paper = task_list(PROFILES["paper"])
    roles = [r for s in paper for r in s.roles]
    # Table 4: 8 methods x 5 seeds; Table 3: the paper's 8 rows + ours (the paper's loss) x 5
    assert sum(t == "table4" for t, _ in roles) == 40
    assert sum(t == "table3" for t, _ in roles) == len(ABLATIONS) * 5 == 45
    assert sum(t == "sensitivity" for t, _ in roles) == len(SENSITIVITY) * 5
    # the complete hybrid is Table 4's hybrid: trained once, feeding both tables
    assert len(paper) == 40 + 40 + 15
    hyb = [s for s in paper if s.run_id == "hybrid-d3qn/s42"][0]
    assert hyb.roles == (("table4", "hybrid-d3qn"), ("table3", "Complete hybrid"))
    assert hyb.shield and not [s for s in paper if s.run_id == "dqn/s42"][0].shield
    assert len({s.run_id for s in paper}) == len(paper) == len({s.key for s in paper})
    nodbl = [s for s in paper if s.run_id == "hybrid-d3qn-w-o-double/s42"][0]
    assert nodbl.overrides["agent"]["double"] is False
    bal = [s for s in paper if s.run_id == "hybrid-d3qn-balanced/s999"][0]
    assert bal.overrides["shaping"] == {"w_theta": 10.0, "w_theta_dot": 1.0, "w_pos": 0.5}
    assert spec_from_dict(bal.to_dict()) == bal


def test_bad_profile_and_backend_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="unknown profile"):
        run_experiment("huge", tmp_path, None, task_fn=fake_task, progress=False)
    with pytest.raises(ConfigError, match="backend"):
        run_experiment("tiny", tmp_path, None, backend="mpi", task_fn=fake_task, progress=False)
    with pytest.raises(ConfigError, match="unknown method"):
        task_list(replace(SMALL, methods=("dqn", "sarsa")))


def test_pool_runs_each_task_once_and_resumes_failures(tmp_path, monkeypatch):
    n = len(task_list(SMALL))
    monkeypatch.setenv("FAKE_FAIL", "1")  # the spawned workers inherit the environment
    with pytest.raises(ExperimentError, match="runs failed") as err:
        run_experiment(SMALL, tmp_path, None, workers=2, task_fn=fake_task, progress=False)
    failed = [s for s in task_list(SMALL) if s.seed == 123]
    assert f"{len(failed)} of {n} runs failed" in str(err.value)
    calls = (tmp_path / "calls.log").read_text().split()
    assert sorted(calls) == sorted(s.run_id for s in task_list(SMALL))
    monkeypatch.setenv("FAKE_FAIL", "0")
    res = run_experiment(SMALL, tmp_path, None, workers=2, task_fn=fake_task, progress=False)
    calls = (tmp_path / "calls.log").read_text().split()
    assert len(calls) == n + len(failed)  # only the failed runs were redone
    assert set(res["runs"]) == {s.run_id for s in task_list(SMALL)}
    assert res["runs"]["dqn/s42"]["value"] == 84 + len("dqn/s42")
    meta = json.loads((tmp_path / "experiment.json").read_text())
    assert [s["failed"] for s in meta["sessions"]] == [len(failed), 0]
    run_experiment(SMALL, tmp_path, None, task_fn=fake_task, progress=False)
    assert len((tmp_path / "calls.log").read_text().split()) == n + len(failed)
    with pytest.raises(ConfigError, match="another --out"):
        run_experiment("tiny", tmp_path, None, task_fn=fake_task, progress=False)

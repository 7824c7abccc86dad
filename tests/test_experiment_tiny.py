"""The tiny profile end to end on the real plan certificate: every table and figure, numbers
consistent with the runs' own files, Ray equal to the local pool, SIGKILL + resume equal to
an uninterrupted experiment."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.stats as st

from shieldkit.agents.experiment import PROFILES, run_experiment, task_list
from shieldkit.agents.metrics import read_jsonl
from shieldkit.verify.experiment_report import write_report
from shieldkit.verify.experiment_tables import ExperimentData, table3, table4

# ART: the session's real discrete plan artifact (tests/conftest.py builds it once)
FIGURES = ("reward_curves", "success_curves", "loss", "action_sources", "schedules",
           "reward_sensitivity", "overestimation", "ablations", "intervention_rate", "lmi_tau",
           "certified_slices")


@pytest.fixture(scope="module")
def reference(tmp_path_factory, ART):
    root = tmp_path_factory.mktemp("exp") / "local"
    run_experiment("tiny", root, ART, workers=2, progress=False)
    return root, write_report(root, root / "report")


def _runs(root: Path) -> dict:
    """Every run's metric rows (without wall time), evaluations and judged numbers."""
    out = {}
    for s in task_list(PROFILES["tiny"]):
        d = root / "runs" / s.run_id
        rec = json.loads((d / "task.json").read_text())
        out[s.run_id] = ([{k: v for k, v in r.items() if k != "wall_s"} for r in read_jsonl(d / "metrics.jsonl")],
                         read_jsonl(d / "evals.jsonl"), rec["final_eval"], rec["overestimation"])
    return out


def _tables(root: Path):
    data = ExperimentData(root)
    return table4(data)[1], table3(data)[1]


def test_tiny_profile_writes_every_table_and_figure(reference):
    root, rep = reference
    out = root / "report"
    for f in ["README.md", "report.html", "results.json"] + [f"tables/{t}.csv" for t in
                                                             ("table3", "table4", "table6", "sensitivity")]:
        assert (out / f).stat().st_size > 0, f
    for name in FIGURES:
        assert (out / "figures" / f"{name}.png").stat().st_size > 1000, name
    page = rep.report_html.read_text()
    assert page.count("data:image/png;base64,") == len(FIGURES) and "src='figures/" not in page
    md = rep.report_md.read_text()
    assert "## Paper claims: reproduced or not" in md and "figures/overestimation.png" in md
    with open(out / "tables" / "table4.csv") as f:
        rows = list(csv.reader(f))
    assert [r[0] for r in rows[1:]] == ["dqn", "hybrid-d3qn"] and "paper: max reward" in rows[0]


def test_numbers_are_those_of_the_run_files(reference):
    root, rep = reference
    t4 = rep.summary["table4"]
    groups = {}
    for m in ("dqn", "hybrid-d3qn"):
        dirs = [root / "runs" / m / f"s{s}" for s in (42, 123)]
        rows = [read_jsonl(d / "metrics.jsonl") for d in dirs]
        summ = [json.loads((d / "summary.json").read_text()) for d in dirs]
        maxes = [max(r["return_shaped"] for r in rr) for rr in rows]
        assert maxes == pytest.approx([s["max_episode_return_shaped"] for s in summ])
        assert t4[m]["max_return"][0] == pytest.approx(np.mean(maxes))
        assert t4[m]["max_return"][1] == pytest.approx(np.std(maxes, ddof=1))
        # our final greedy evaluation replays train()'s final one, episode for episode
        assert t4[m]["greedy_success"][0] == pytest.approx(100 * np.mean([s["final_greedy_success"] for s in summ]))
        assert t4[m]["train_success"][0] == pytest.approx(100 * np.mean([np.mean([r["success"] for r in rr]) for rr in rows]))
        assert t4[m]["n"] == 2 and t4[m]["episodes"] == 2
        groups[m] = np.concatenate([[r["return_shaped"] for r in rr][-50:] for rr in rows])
    an = st.f_oneway(*groups.values())
    assert rep.summary["stats"]["table4_train"]["anova_f"] == pytest.approx(an.statistic)
    # the complete hybrid of Table 3 (seed 42 only in tiny) is Table 4's hybrid run of seed 42
    full = rep.summary["table3"]["Complete hybrid"]
    s42 = read_jsonl(root / "runs" / "hybrid-d3qn" / "s42" / "metrics.jsonl")
    assert full["seeds"] == [42] and full["max_return"][0] == max(r["return_shaped"] for r in s42)
    assert not (root / "runs" / "hybrid-d3qn-complete-hybrid").exists()
    assert t4["hybrid-d3qn"]["terminations"] == 0  # shielded on the real certificate
    claims = {c["claim"]: c["verdict"] for c in rep.summary["claims"]}
    assert claims["termination angle"] == "not reproduced"


def test_ray_equals_local(reference, tmp_path, ART):
    pytest.importorskip("ray")
    root, _ = reference
    run_experiment("tiny", tmp_path / "ray", ART, backend="ray", workers=2, progress=False)
    assert _runs(tmp_path / "ray") == _runs(root)
    assert _tables(tmp_path / "ray") == _tables(root)


def test_sigkill_then_resume_equals_uninterrupted(reference, tmp_path, ART):
    root, _ = reference
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "shieldkit.cli", "experiment", "--profile", "tiny", "--out", str(out),
           "--artifact", str(ART), "--no-report", "--no-progress"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    runs = out / "runs"
    deadline = time.monotonic() + 120
    try:
        # kill once one run is finished and another has a checkpoint but no task.json
        while time.monotonic() < deadline and proc.poll() is None:
            done = list(runs.glob("*/*/task.json")) if runs.exists() else []
            mid = [c for c in runs.glob("*/*/checkpoints/last.pt") if not (c.parent.parent / "task.json").exists()] \
                if runs.exists() else []
            if done and mid:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the experiment and its pool workers
        proc.wait()
    finished = len(list(runs.glob("*/*/task.json")))
    assert 0 < finished < len(task_list(PROFILES["tiny"])), "the kill did not land mid-experiment"
    run_experiment("tiny", out, ART, workers=2, progress=False)
    assert _runs(out) == _runs(root)
    assert _tables(out) == _tables(root)

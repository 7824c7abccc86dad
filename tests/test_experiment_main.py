"""The main job's closing summary: a few lines of numbers and the HTML report's path."""

from rich.console import Console

from shieldkit.main_online import print_summary

ONLINE = {
    "run_dir": "runs/cartpole/hybrid-d3qn", "train_s": 61.0, "verify_s": 42.0,
    "report_html": "runs/cartpole/report/report.html", "report_md": "runs/cartpole/report/report.md",
    "train": {"convergence_episode": 4, "final_greedy_success": 1.0, "train_terminations": 0,
              "intervention_rate": 0.023, "env_steps": 10000, "steps_per_s": 180.0},
    "verify": {"check": {"certified_share": 0.721, "flagged_cells": 17, "invariant_level_ratio": None},
               "robustness": [{"in_box": True, "shielded": False, "successes": 9, "n": 10, "terminations": 1},
                              {"in_box": True, "shielded": True, "successes": 10, "n": 10, "terminations": 0},
                              {"in_box": False, "shielded": True, "successes": 0, "n": 10, "terminations": 10}],
               "falsification": [{"target": "unshielded", "score": 0.99, "terminated": False}]},
}
SYNTH = {"discrete": {"artifact": "a", "falsification": {"n_starts": 100, "n_exits": 0, "n_terminated": 0},
                      "random_agent": {"n_starts": 50, "n_exits": 0, "n_terminated": 0}}}


def test_summary_names_the_numbers_and_the_report():
    con = Console(record=True, width=200)
    print_summary(ONLINE, SYNTH, 300.0, con)
    text = con.export_text()
    assert "report: runs/cartpole/report/report.html" in text
    assert "0 terminations, 0 exits from V(c_n) in 150 starts (2 searches)" in text
    assert "greedy success 100 % (100 episodes); convergence episode 4" in text
    assert "9/10 episodes reach the horizon, 1 terminations" in text  # out-of-box rows excluded
    assert "invariant level none" in text and "5.0 min" in text
    assert "{" not in text  # no JSON dumps


def test_summary_without_verification_details():
    bare = {**ONLINE, "verify": {}, "train": {**ONLINE["train"], "convergence_episode": None}}
    con = Console(record=True, width=200)
    print_summary(bare, {}, 60.0, con)
    assert "convergence episode never" in con.export_text()

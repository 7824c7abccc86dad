"""The experiment's numbers: per-run data, Tables 3, 4 and 6, the statistics (DESIGN §10).

Everything here is computed from the run folders (``metrics.jsonl``, ``evals.jsonl``,
``task.json``), never typed in; the paper's own numbers sit beside ours in separate
columns (``PAPER_*``, transcribed from the seed paper's Tables 3, 4 and 6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shieldkit.agents.experiment import read_results
from shieldkit.agents.metrics import read_jsonl
from shieldkit.verify.stats import compare_groups, final_window

# (success %, max episode reward, convergence episode); None = "never converged"
PAPER_TABLE4 = {
    "dqn": ("98.0 ± 1.2", "587.3 ± 42.1", "112 ± 15"),
    "ppo": ("0.0 ± 0.0", "−115.4 ± 8.2", "never"),
    "c51": ("96.0 ± 2.1", "592.7 ± 38.5", "95 ± 12"),
    "qrdqn": ("0.0 ± 0.0", "−112.8 ± 7.6", "never"),
    "per": ("97.0 ± 1.8", "578.2 ± 45.3", "104 ± 14"),
    "dueling-ddqn": ("95.0 ± 2.3", "562.4 ± 40.8", "108 ± 16"),
    "ddqn": ("96.5 ± 1.9", "575.8 ± 39.2", "102 ± 13"),
    "hybrid-d3qn": ("100.0 ± 0.0", "678.2 ± 21.5", "21 ± 3"),
}
PAPER_TABLE3 = {  # max episode reward, success %, convergence episodes
    "Complete hybrid": (678.2, 100.0, 21),
    "w/o IT2 (type-1 teacher)": (542.3, 92.0, 53),
    "w/o Double": (518.7, 88.0, 65),
    "w/o Dueling": (502.4, 85.0, 72),
    "w/o reward shaping": (287.1, 65.0, 148),
    "w/o adaptive alpha": (598.6, 97.0, 35),
    "Teacher only": (567.3, 93.0, 47),
    "D3QN + shaping, no teacher": (551.3, 95.0, 53),
}
PAPER_TABLE6 = {"dqn": ("0.8 ms", "1.5 min"), "hybrid-d3qn": ("1.2 ms", "4.8 min")}
PAPER_ANOVA = "F(7, 392) = 186.42, p < 0.0001"


@dataclass
class RunData:
    """One finished run: its ``task.json`` record, metric rows and evaluations."""

    run_id: str
    method: str
    seed: int
    roles: tuple
    rec: dict
    rows: list
    evals: list

    def col(self, name: str) -> np.ndarray:
        """A metrics column as float (null → NaN), one entry per training episode."""
        return np.array([math.nan if r.get(name) is None else float(r[name]) for r in self.rows])


class ExperimentData:
    """All finished runs of an experiment folder, grouped by the table rows they feed."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        res = read_results(self.root)
        self.meta = {k: v for k, v in res.items() if k != "runs"}
        self.runs: dict[str, RunData] = {}
        for d in res["tasks"]:
            rec = res["runs"].get(d["run_id"])
            if rec is None:
                continue
            rd = self.root / "runs" / d["run_id"]
            self.runs[d["run_id"]] = RunData(d["run_id"], d["method"], int(d["seed"]),
                                             tuple(tuple(r) for r in d["roles"]), rec,
                                             read_jsonl(rd / "metrics.jsonl"), read_jsonl(rd / "evals.jsonl"))
        self.missing = [d["run_id"] for d in res["tasks"] if d["run_id"] not in self.runs]

    def labels(self, table: str) -> list[str]:
        """Row labels of ``table`` in task-list order."""
        out: list[str] = []
        for d in self.meta["tasks"]:
            for t, lab in d["roles"]:
                if t == table and lab not in out:
                    out.append(lab)
        return out

    def group(self, table: str, label: str) -> list[RunData]:
        """Finished runs of one table row, by seed."""
        return sorted((r for r in self.runs.values() if (table, label) in r.roles), key=lambda r: r.seed)


# --------------------------------------------------------------------------- per-row numbers


def _ms(values) -> tuple[float, float]:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    if a.size == 0:
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def row_numbers(runs: list[RunData], window: int = 50) -> dict:
    """Numbers of one table row over its seeds (means, stds, convergence)."""
    conv = [r.rec["summary"]["convergence_episode"] for r in runs]
    conv_steps = [r.rec["summary"]["convergence_env_steps"] for r in runs]
    hit = [c for c in conv if c is not None]
    # median over all seeds with "never" = +inf: the median is "never" when most seeds never converge
    med = float(np.median([math.inf if c is None else c for c in conv])) if conv else math.nan
    steps_hit = [s for s in conv_steps if s is not None]
    return {
        "n": len(runs),
        "seeds": [r.seed for r in runs],
        "greedy_success": _ms([100 * r.rec["final_eval"]["success_rate"] for r in runs]),
        "eval_episodes": runs[0].rec["final_eval"]["episodes"] if runs else 0,
        "train_success": _ms([100 * float(np.nanmean(final_window(r.col("success"), window)))
                              for r in runs]),
        "max_return": _ms([float(np.nanmax(r.col("return_shaped"))) for r in runs]),
        "last_return": _ms([float(np.nanmean(final_window(r.col("return_shaped"), window))) for r in runs]),
        "conv_median": med,
        "conv": _ms(hit),
        "n_converged": len(hit),
        "conv_steps_median": float(np.median(steps_hit)) if len(steps_hit) * 2 > len(conv) else math.inf,
        "terminations": int(sum(r.rec["summary"]["train_terminations"] for r in runs)),
        "intervention_rate": _ms([100 * r.rec["summary"]["intervention_rate"] for r in runs]),
        "episodes": runs[0].rec["spec"]["episodes"] if runs else 0,
    }


def fmt(ms: tuple[float, float], digits: int = 1) -> str:
    m, s = ms
    return "n/a" if not math.isfinite(m) else f"{m:.{digits}f} ± {s:.{digits}f}"


def fmt_conv(n: dict) -> str:
    if n["n"] == 0:
        return "n/a"
    med = "never" if not math.isfinite(n["conv_median"]) else f"{n['conv_median']:.0f}"
    extra = f"; {fmt(n['conv'], 0)} over those" if n["n_converged"] else ""
    return f"{med} (median; {n['n_converged']}/{n['n']} converged{extra})"


# --------------------------------------------------------------------------- tables


def table4(data: ExperimentData) -> tuple[list[str], list[list[str]], dict]:
    """Table 4: every method, ours beside the paper's."""
    head = ["method", "episodes", "greedy success % (learned policy alone)", "training success % (last 50)",
            "max episode reward (Eq. 14)", "mean reward, last 50", "convergence episode",
            "env steps to converge (median)", "paper: success %", "paper: max reward",
            "paper: convergence"]
    rows, nums = [], {}
    for lab in data.labels("table4"):
        n = nums[lab] = row_numbers(data.group("table4", lab))
        p = PAPER_TABLE4.get(lab, ("", "", ""))
        st = "never" if not math.isfinite(n["conv_steps_median"]) else f"{n['conv_steps_median']:.0f}"
        rows.append([lab, str(n["episodes"]), fmt(n["greedy_success"]), fmt(n["train_success"]), fmt(n["max_return"]),
                     fmt(n["last_return"]), fmt_conv(n), st, *p])
    return head, rows, nums


def table3(data: ExperimentData) -> tuple[list[str], list[list[str]], dict]:
    """Table 3: the ablations, ours beside the paper's."""
    head = ["configuration", "max episode reward", "greedy success %", "training success % (last 50)",
            "convergence episode", "training terminations", "paper: max reward", "paper: success %",
            "paper: convergence"]
    rows, nums = [], {}
    for lab in data.labels("table3"):
        n = nums[lab] = row_numbers(data.group("table3", lab))
        p = PAPER_TABLE3.get(lab, ("", "", ""))
        rows.append([lab, fmt(n["max_return"]), fmt(n["greedy_success"]), fmt(n["train_success"]),
                     fmt_conv(n), str(n["terminations"]), *map(str, p)])
    return head, rows, nums


def sensitivity_table(data: ExperimentData) -> tuple[list[str], list[list[str]], dict]:
    from shieldkit.agents.experiment import SENSITIVITY

    head = ["scenario (w_θ, w_θ̇, w_x)", "max episode reward", "mean reward, last 50",
            "greedy success %", "convergence episode"]
    rows, nums = [], {}
    for lab in data.labels("sensitivity"):
        n = nums[lab] = row_numbers(data.group("sensitivity", lab))
        rows.append([f"{lab} {SENSITIVITY.get(lab, '')}", fmt(n["max_return"]), fmt(n["last_return"]),
                     fmt(n["greedy_success"]), fmt_conv(n)])
    return head, rows, nums


def table6(data: ExperimentData) -> tuple[list[str], list[list[str]], dict]:
    """Table 6: per-step decision time and training time (medians / means over seeds)."""
    head = ["method", "network ms/step", "teacher ms/step", "shield ms/step", "decision ms/step",
            "training wall s (mean)", "episodes", "env steps/s", "s per 500 episodes (linear extrapolation)",
            "paper: inference/step", "paper: 500 episodes"]
    rows, nums = [], {}

    def med(runs, k):
        v = [r.rec["timing"][k] for r in runs if r.rec["timing"].get(k) is not None]
        return float(np.median(v)) / 1000 if v else math.nan

    for lab in data.labels("table4"):
        runs = data.group("table4", lab)
        if not runs:
            continue
        wall = _ms([r.rec["summary"]["wall_s"] for r in runs])
        sps = _ms([r.rec["summary"]["steps_per_s"] for r in runs])
        eps = runs[0].rec["spec"]["episodes"]
        n = nums[lab] = {k: med(runs, f"{k}_us") for k in ("network", "teacher", "shield", "total")}
        n.update(wall_s=wall[0], steps_per_s=sps[0], episodes=eps, per500=wall[0] / eps * 500)
        p = PAPER_TABLE6.get(lab, ("", ""))
        cell = [("n/a" if not math.isfinite(n[k]) else f"{n[k]:.3f}") for k in ("network", "teacher", "shield", "total")]
        rows.append([lab, *cell, f"{wall[0]:.1f}", str(eps), f"{sps[0]:.0f}", f"{n['per500']:.0f}", *p])
    return head, rows, nums


# --------------------------------------------------------------------------- statistics


def statistics(data: ExperimentData, table: str = "table4", window: int = 50) -> dict:
    """ANOVA/Tukey/Levene on (a) the final ``window`` training episodes' shaped returns and
    (b) the episode lengths of the final greedy evaluation, pooled over seeds per row."""
    train, evals = {}, {}
    for lab in data.labels(table):
        runs = data.group(table, lab)
        train[lab] = np.concatenate([final_window(r.col("return_shaped"), window) for r in runs]) if runs else []
        evals[lab] = np.concatenate([np.asarray(r.rec["final_eval"]["lengths"], float) for r in runs]) if runs else []
    return {"train_final": compare_groups(train), "eval_lengths": compare_groups(evals)}

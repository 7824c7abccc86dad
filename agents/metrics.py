"""Per-episode metrics in ``metrics.jsonl`` + ``metrics.csv`` and evaluations in ``evals.jsonl``.

The columns are fixed (CONTRACTS §B), so every run's CSV has the same header. On resume the
files are cut back to the checkpoint's episode, so a resumed run's files equal an
uninterrupted run's.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

__all__ = ["EPISODE_COLUMNS", "EVAL_COLUMNS", "MetricsLogger", "read_jsonl"]

EPISODE_COLUMNS = (
    "episode", "env_steps", "length", "return_raw", "return_shaped", "success", "terminated",
    "truncated", "alpha", "epsilon", "interventions", "intervention_rate", "src_teacher",
    "src_greedy", "src_random", "src_shield_alternative", "src_shield_plan",
    "src_shield_backup", "loss", "q_mean", "eval_success", "eval_mean_length", "wall_s",
)
EVAL_COLUMNS = ("episode", "env_steps", "success_rate", "mean_length")


def _clean(v):
    # JSON has no NaN: a missing loss (no update yet) is null
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Rows of a JSONL file; a half-written last line (killed writer) is dropped."""
    rows = []
    p = Path(path)
    if not p.is_file():
        return rows
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


class MetricsLogger:
    """Append-only metric files in ``run_dir``.

    ``resume_episode``: when resuming from a checkpoint taken after that (1-based) episode,
    rows of later episodes (written after the checkpoint, before the kill) are removed.
    ``None`` starts fresh files.
    """

    def __init__(self, run_dir: str | os.PathLike, resume_episode: int | None = None):
        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.jsonl = self.dir / "metrics.jsonl"
        self.csv = self.dir / "metrics.csv"
        self.evals = self.dir / "evals.jsonl"
        keep = [] if resume_episode is None else [
            r for r in read_jsonl(self.jsonl) if r["episode"] <= resume_episode]
        keep_ev = [] if resume_episode is None else [
            r for r in read_jsonl(self.evals) if r["episode"] <= resume_episode]
        self.jsonl.write_text("".join(json.dumps(r) + "\n" for r in keep), encoding="utf-8")
        self.evals.write_text("".join(json.dumps(r) + "\n" for r in keep_ev), encoding="utf-8")
        with open(self.csv, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(EPISODE_COLUMNS)
            for r in keep:
                w.writerow(self._csv_row(r))

    @staticmethod
    def _csv_row(row: dict) -> list:
        return ["" if row.get(c) is None else row.get(c) for c in EPISODE_COLUMNS]

    def log_episode(self, row: dict) -> dict:
        """Append one episode row (missing columns are null; unknown keys are refused)."""
        extra = set(row) - set(EPISODE_COLUMNS)
        if extra:
            raise KeyError(f"unknown metric columns {sorted(extra)}")
        row = {c: _clean(row.get(c)) for c in EPISODE_COLUMNS}
        with open(self.jsonl, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
        with open(self.csv, "a", newline="", encoding="utf-8") as f:
            csv.writer(f).writerow(self._csv_row(row))
        return row

    def log_eval(self, row: dict) -> dict:
        """Append one evaluation row (episode, env_steps, success_rate, mean_length)."""
        row = {c: _clean(row.get(c)) for c in EVAL_COLUMNS}
        with open(self.evals, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
        return row

"""``shieldkit experiment``: the paper's comparison (all methods x seeds, ablations, reward
sensitivity, overestimation, timing) and its report (agents/experiment.py + verify/experiment_report.py)."""

from __future__ import annotations

import math
import time
from enum import StrEnum
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from shieldkit.synthesis.errors import ConfigError

console = Console()
DEFAULT_ARTIFACT = Path("artifacts/cartpole/discrete")


class ProfileName(StrEnum):
    tiny = "tiny"
    quick = "quick"
    paper = "paper"
    full = "full"


class Backend(StrEnum):
    local = "local"
    ray = "ray"


def ensure_artifact(artifact: Path | None, console: Console) -> Path:
    """The discrete artifact to train under; the default one is synthesized when absent."""
    if artifact is not None:
        if not (artifact / "manifest.json").is_file():
            raise ConfigError(f"--artifact {artifact}: no manifest.json there (run `shieldkit synthesize`)")
        return artifact
    if not (DEFAULT_ARTIFACT / "manifest.json").is_file():
        from shieldkit.cli import DEFAULT_CONFIG
        from shieldkit.config import load_config
        from shieldkit.pipeline import synthesize

        console.print(f"[bold]no artifact at {DEFAULT_ARTIFACT}: synthesizing it first[/]")
        cfg = load_config(DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
        synthesize(cfg, DEFAULT_ARTIFACT.parent, "all", console)
    return DEFAULT_ARTIFACT


def print_headline(summary: dict, console: Console) -> None:
    """The short Table 4 (ours) on the terminal."""
    t = Table(title="Table 4 (ours; mean over seeds)")
    for c in ("method", "greedy success %", "max reward", "convergence (median)", "seeds"):
        t.add_column(c)
    for m, n in summary["table4"].items():
        med = n["conv_median"]
        t.add_row(m, f"{n['greedy_success'][0]:.0f}", f"{n['max_return'][0]:.0f}",
                  "never" if med is None or not math.isfinite(med) else f"{med:.0f}", str(n["n"]))
    console.print(t)


def experiment(
    profile: ProfileName = typer.Option(
        ProfileName.quick, "--profile", "-p",
        help="tiny (tests, < 1 min), quick (<= 15 min on 2 cores), paper (full protocol sized to "
             "<= 90 min on 2 cores), full (the paper's 500-episode budgets; Ray or a bigger machine)."),
    out: Path | None = typer.Option(None, "--out", "-o",
                                    help="Experiment folder (default runs/experiment-<profile>)."),
    artifact: Path | None = typer.Option(
        None, "--artifact", "-a", help="Discrete artifact of the shielded runs "
        f"(default {DEFAULT_ARTIFACT}, synthesized when absent)."),
    backend: Backend = typer.Option(Backend.local, "--backend", help="local process pool or Ray tasks."),
    ray_address: str | None = typer.Option(None, "--ray-address",
                                           help="Existing Ray cluster (default: a local ray.init)."),
    workers: int = typer.Option(2, "--workers", "-w", help="Parallel runs (local pool / local Ray CPUs)."),
    report: Path | None = typer.Option(None, "--report", "-r",
                                       help="Report folder (default <out>/report)."),
    run_report: bool = typer.Option(True, "--report-after/--no-report", help="Write the report at the end."),
    report_only: bool = typer.Option(False, "--report-only",
                                     help="Only write the report from the runs finished so far (no training)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Rich progress bars."),
) -> None:
    """Run the paper's experiment (resumable: finished runs are never redone) and write its report."""
    from shieldkit.agents.experiment import PROFILES, run_experiment, task_list

    if ray_address and backend != Backend.ray:
        raise ConfigError("--ray-address needs --backend ray")
    out = out or Path("runs") / f"experiment-{profile.value}"
    if report_only:
        if not (out / "experiment.json").is_file():
            raise ConfigError(f"--report-only: {out} holds no experiment (no experiment.json)")
        return _report(out, report, artifact)
    art = ensure_artifact(artifact, console)
    prof = PROFILES[profile.value]
    console.print(f"[bold]experiment {prof.name}[/]: {len(task_list(prof))} runs into {out} "
                  f"({backend.value}, {workers} workers); {prof.note}")
    t0 = time.perf_counter()
    run_experiment(prof, out, art, backend=backend.value, workers=workers, ray_address=ray_address,
                   progress=progress, console=console)
    console.print(f"runs finished in {(time.perf_counter() - t0) / 60:.1f} min")
    if run_report:
        _report(out, report, art)


def _report(out: Path, report: Path | None, artifact: Path | None) -> None:
    from shieldkit.verify.experiment_report import write_report

    t0 = time.perf_counter()
    res = write_report(out, report or out / "report", artifact, console=console)
    print_headline(res.summary, console)
    console.print(f"[bold]report[/] ({time.perf_counter() - t0:.0f} s): {res.report_html} "
                  f"(Markdown: {res.report_md})")

"""The offline pipeline and the main job: LMI/LQR → GP band → grid certificates → artifact → checks.

**Stage interface** (to add a stage, e.g. a cell certificate: write one function and add one line):

* a stage is ``run_<name>(cfg: RunConfig, inp: StageInputs) -> StageResult``
  (:mod:`shieldkit.offline`); it reads earlier results with ``inp.get("lmi")`` (from memory
  or, when run alone, from ``<out>/stages/<name>.json|npz``), reports long steps with
  ``with inp.report.step("text"):`` and notes with ``inp.report.note(...)``, never prints,
  and returns ``StageResult(name, meta: JSON-safe dict, arrays: dict of numeric arrays)``;
* :data:`STAGES` maps the stage name to its function, in run order; :func:`planned` drops
  the stages this config does not need; :func:`synthesize` runs them, writes each result with
  :func:`shieldkit.stages.write_stage` (except ``artifact``, which writes the artifacts
  themselves) and prints its summary (:mod:`shieldkit.summaries`);
* ``shieldkit synthesize --stage X`` runs the stages ``COMMAND_STAGES[X]``.

The artifact (``<out>/<kind>/manifest.json`` + ``arrays.npz``, docs/artifact.md) is the only
thing the online side reads.  :func:`main_job` is ``make run``: synthesize, then for each
artifact inspect, falsify through the real shield and a shielded random agent
(:mod:`shieldkit.checks`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from rich.console import Console

from shieldkit import __version__
from shieldkit.checks import falsify_artifact, shield_demo
from shieldkit.config import RunConfig
from shieldkit.offline import (
    StageInputs,
    StageResult,
    param_box,
    plant_params,
    run_artifact,
    run_certify,
    run_certify_continuous,
    run_gp,
    run_lmi,
)
from shieldkit.report import ConsoleReporter
from shieldkit.stages import write_stage
from shieldkit.summaries import (
    inspect_artifact,
    print_certificate_summary,
    print_gp_summary,
    print_lmi_summary,
)
from shieldkit.synthesis.errors import CertificationError, ConfigError

__all__ = ["COMMAND_STAGES", "STAGES", "StageInputs", "StageResult", "falsify_artifact", "inspect_artifact",
           "main_job", "param_box", "planned", "plant_params", "shield_demo", "synthesize"]

#: the offline stages in run order
STAGES = {
    "lmi": run_lmi,
    "gp": run_gp,
    "certify": run_certify,
    "certify_continuous": run_certify_continuous,
    "artifact": run_artifact,
}
#: ``--stage`` choices of ``shieldkit synthesize`` → stages
COMMAND_STAGES = {"lmi": ("lmi",), "gp": ("gp",), "certify": ("certify", "certify_continuous"),
                  "artifact": ("artifact",), "all": tuple(STAGES)}


def planned(cfg: RunConfig, stage: str = "all") -> list[str]:
    """The stages ``synthesize --stage`` runs for this config (a stage nobody consumes is dropped)."""
    if stage not in COMMAND_STAGES:
        raise ConfigError(f"--stage: unknown step {stage!r}; choose one of {sorted(COMMAND_STAGES)}")
    names = list(COMMAND_STAGES[stage])
    if not cfg.certify.continuous:
        names = [n for n in names if n != "certify_continuous"]
    return names


def _summary(res: StageResult, console: Console) -> None:
    if res.name == "lmi":
        print_lmi_summary(res.meta, console)
    elif res.name == "gp":
        print_gp_summary(res.meta, console)
    elif res.name in ("certify", "certify_continuous"):
        print_certificate_summary("discrete" if res.name == "certify" else "continuous", res.meta, console)
    elif res.name == "artifact":
        for kind, path in res.meta["written"].items():
            console.print(f"[green]{kind} artifact written:[/] {path}")


def synthesize(cfg: RunConfig, out: Path, stage: str = "all", console: Console | None = None) -> Path:
    """Run one offline step or all of them (module docstring); print what was certified."""
    console = console or Console()
    out = Path(out)
    inp = StageInputs(out, ConsoleReporter(console))
    for name in planned(cfg, stage):
        res = STAGES[name](cfg, inp)
        if name != "artifact":
            write_stage(out, name, res.meta, res.arrays)
        inp.results[name] = res
        _summary(res, console)
    return out


def main_job(cfg: RunConfig, out: Path, console: Console | None = None) -> dict:
    """``make run``: synthesize -> certify -> artifacts -> falsify -> train the hybrid D3QN under
    the shield -> verify the trained policy -> report (shieldkit/main_online.py)."""
    console = console or Console()
    t0 = time.perf_counter()
    results: dict = {"version": __version__}
    try:
        synthesize(cfg, out, "all", console)
    except CertificationError as exc:
        # An empty certificate is a measured result, not a crash: report it and stop here.
        results["no_artifact"] = str(exc)
        console.print("[bold yellow]no certified safe set: the online stages have nothing to run on[/]")
    for kind in ("discrete", "continuous"):
        path = Path(out) / kind
        if not (path / "manifest.json").is_file():
            continue
        inspect_artifact(path, console)
        results[kind] = {
            "artifact": str(path),
            **falsify_artifact(path, n_starts=cfg.falsify.n_starts, horizon=cfg.falsify.horizon,
                               seed=cfg.seed, console=console, show_json=False),
            "shield_demo": shield_demo(path, seed=cfg.seed, console=console, show_json=False),
        }
    if (Path(out) / "discrete" / "manifest.json").is_file():
        from shieldkit.main_online import print_summary, train_verify_report

        results["online"] = train_verify_report(cfg, Path(out) / "discrete", console=console)
    (Path(out) / "run_summary.json").write_text(json.dumps(results, indent=2, default=float))
    if "online" in results:
        print_summary(results["online"], results, time.perf_counter() - t0, console)
        return results
    console.print(f"[bold]main job finished in {time.perf_counter() - t0:.1f} s[/]; "
                  f"summary in {Path(out) / 'run_summary.json'}")
    return results

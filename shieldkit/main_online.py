"""The online half of the main job: train the hybrid D3QN under the shield, verify the trained
policy, write its report, print a short summary (``shieldkit run`` / ``make run``).

``pipeline.main_job`` calls :func:`train_verify_report` after synthesis. The run folder is
``runs/<name>/hybrid-d3qn`` (CONTRACTS §B), the report ``runs/<name>/report``. A second
``make run`` resumes the finished run from its checkpoint instead of training again.
"""

from __future__ import annotations

import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from shieldkit.config import RunConfig

#: training episodes of the main job: the hybrid's learned policy alone reaches 100 % greedy
#: success within a few episodes (DQfD margin on); 20 leave room for the convergence rule
MAIN_EPISODES = 20


def train_verify_report(cfg: RunConfig, artifact: Path, runs: Path = Path("runs"),
                        episodes: int = MAIN_EPISODES, console: Console | None = None) -> dict:
    """Train ``hybrid-d3qn`` on ``artifact`` (discrete), verify it, return the headline numbers."""
    from shieldkit.agents.checkpoints import CheckpointError
    from shieldkit.agents.train import train
    from shieldkit.verify.report import verify_policy

    console = console or Console()
    run_dir = runs / cfg.name / "hybrid-d3qn"
    console.rule(f"[bold]train hybrid-d3qn under the shield ({episodes} episodes) → {run_dir}")
    t0 = time.perf_counter()
    try:
        res = train("hybrid-d3qn", artifact, cfg.train, episodes, seed=cfg.seed, out=run_dir,
                    resume=True, progress=True)
    except CheckpointError as exc:  # a run of another config or artifact: start it again
        console.print(f"[yellow]{exc}; training from scratch[/]")
        res = train("hybrid-d3qn", artifact, cfg.train, episodes, seed=cfg.seed, out=run_dir,
                    resume=False, progress=True)
    t_train = time.perf_counter() - t0
    console.rule("[bold]verify the trained policy (learned network alone, then under the shield)")
    t0 = time.perf_counter()
    ver = verify_policy(artifact=artifact, policy=run_dir, out=runs / cfg.name / "report", quick=True,
                        progress=True, seed=cfg.seed)
    t_verify = time.perf_counter() - t0
    s = res.summary
    out = {"run_dir": str(run_dir), "train_s": t_train, "verify_s": t_verify,
           "report_html": str(ver.report_html), "report_md": str(ver.report_md),
           "train": {k: s[k] for k in ("convergence_episode", "final_greedy_success", "train_terminations",
                                       "intervention_rate", "env_steps", "steps_per_s")},
           "verify": ver.summary}
    return out


def safe_set_line(artifact: str | None) -> str | None:
    """The certified discrete safe set's share of the reference box R, from the manifest's layer
    stats (None when the artifact has no recovery layer)."""
    if not artifact or not (Path(artifact) / "manifest.json").is_file():
        return None
    import json

    layer = json.loads((Path(artifact) / "manifest.json").read_text()).get("certificate", {}).get("layer") or {}
    share = layer.get("share_of_R") or {}
    if "K_or_T" not in share:
        return None
    return (f"K u T = {100 * share['K_or_T']:.1f} % of R (the sliding set K {100 * share['K']:.1f} %, "
            f"{layer['good']:,} layer cells of {layer['n_cells']:,})")


def print_summary(online: dict, synth: dict, wall_s: float, console: Console) -> None:
    """The main job's last words: a few lines, then where the HTML report is."""
    t = Table(title="shieldkit run: summary", show_header=False)
    safe = safe_set_line(synth.get("discrete", {}).get("artifact"))
    if safe:
        t.add_row("discrete safe set", safe)
    for kind in ("discrete", "continuous"):
        # every falsification of the artifact (backup, random and adversarial agents via the shield)
        runs = [v for v in synth.get(kind, {}).values() if isinstance(v, dict) and "n_terminated" in v]
        if runs:
            t.add_row(f"{kind} certificate", f"falsification: {sum(r['n_terminated'] for r in runs)} "
                      f"terminations, {sum(r.get('n_exits', 0) for r in runs)} exits from V(c_n) in "
                      f"{sum(r['n_starts'] for r in runs):,} starts ({len(runs)} searches)")
    tr = online["train"]
    conv = tr["convergence_episode"]
    t.add_row("training (teacher + shield)", f"{tr['env_steps']:,} env steps, {tr['train_terminations']} "
              f"terminations, shield interventions {100 * tr['intervention_rate']:.1f} % of steps, "
              f"{online['train_s']:.0f} s")
    t.add_row("learned policy alone", f"greedy success {100 * tr['final_greedy_success']:.0f} % (100 episodes); "
              f"convergence episode {'never' if conv is None else conv}")
    v = online["verify"]
    ck = v.get("check") or {}
    if ck:
        lvl = ck.get("invariant_level_ratio")
        t.add_row("formal check (policy alone)", f"shield never needed on {100 * ck['certified_share']:.1f} % of "
                  f"V(c_n); {ck['flagged_cells']} cells flagged; invariant level "
                  f"{'none' if lvl is None else f'{lvl:.2f} c_n'}")
    rob = [r for r in v.get("robustness", []) if r.get("in_box")]
    for shielded in (False, True):
        rows = [r for r in rob if r["shielded"] == shielded]
        if rows:
            t.add_row(f"Monte Carlo in the certified box ({'shielded' if shielded else 'alone'})",
                      f"{sum(r['successes'] for r in rows)}/{sum(r['n'] for r in rows)} episodes reach the "
                      f"horizon, {sum(r['terminations'] for r in rows)} terminations")
    for w in v.get("falsification", []):
        t.add_row(f"falsification ({w['target']})", f"worst score {w['score']:.2f}, "
                  f"{'terminated' if w['terminated'] else 'no termination'}")
    t.add_row("wall time", f"{wall_s / 60:.1f} min (verify {online['verify_s']:.0f} s)")
    console.print(t)
    console.print(f"[bold]report:[/] {online['report_html']}")

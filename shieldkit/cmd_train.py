"""``shieldkit train``: train an agent under the certified shield (agents/train.py)."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console

from shieldkit.synthesis.errors import ConfigError

console = Console()


def train(
    artifact: Path | None = typer.Option(
        None, "--artifact", "-a", help="Certificate directory; omit to train without a shield."),
    config: Path | None = typer.Option(
        None, "--config", "-c", help="TOML config; its \\[train] section is used "
        "(default: the packaged shieldkit/configs/cartpole.toml)."),
    method: str | None = typer.Option(
        None, "--method", "-m", help="dqn, ddqn, dueling-ddqn, per, c51, qrdqn, ppo or "
        "hybrid-d3qn (default hybrid-d3qn)."),
    episodes: int | None = typer.Option(None, "--episodes", "-n", help="Training episodes."),
    seed: int | None = typer.Option(None, "--seed", "-s", help="Seed (default 42)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Run directory."),
    resume: Path | None = typer.Option(
        None, "--resume", help="Continue the run in this directory from its last checkpoint "
        "(method, seed, episodes and artifact default to the run's own)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Rich progress bar."),
    recertify: bool | None = typer.Option(
        None, "--recertify/--no-recertify", help="Re-certify the shield every K episodes on the "
        "run's own executed transitions and swap to the new certificate only when it verifies "
        "(RUN/recert.jsonl logs each attempt). Settings: the config's \\[train.recertify] table, "
        "else the defaults (every 10, robust, levels 0.9 0.8). Default: on exactly when the "
        "config has that table. Costs about 30 CPU-s per robust attempt on the default artifact."),
    recertify_every: int | None = typer.Option(
        None, "--recertify-every", help="Episodes between re-certifications (implies --recertify)."),
    recertify_model: str | None = typer.Option(
        None, "--recertify-model", help="robust (the artifact's parameter box) or gp (a GP band "
        "refit on the run's data; implies --recertify)."),
) -> None:
    """Train METHOD for N episodes into RUN: metrics, evaluations, checkpoints, final policy."""
    from shieldkit.agents.train import train as run_train
    from shieldkit.config import load_config

    prev: dict = {}
    if resume is not None:
        if out is not None and out != resume:
            raise ConfigError("give either --out (new run) or --resume RUN, not both")
        rj = resume / "run.json"
        if not rj.is_file():
            raise ConfigError(f"--resume {resume}: no run.json there, not a training run")
        prev = json.loads(rj.read_text(encoding="utf-8"))
        out = resume
        if artifact is None and prev.get("artifact"):
            artifact = Path(prev["artifact"]["path"])
    if out is None:
        raise ConfigError("--out RUN is required (or --resume RUN)")
    if resume is None and (out / "checkpoints" / "last.pt").exists():
        raise ConfigError(f"{out} already holds a training run; use --resume {out} or another --out")
    if prev.get("config") is not None and config is None:
        from shieldkit.agents.config import parse_train_config
        cfg = parse_train_config(prev["config"], f"{resume}/run.json")
    else:
        if config is None:  # the packaged default, whatever the working directory holds
            from shieldkit.resources import default_config_path
            config = default_config_path()
        cfg = load_config(config).train
    cfg = _apply_recertify(cfg, recertify, recertify_every, recertify_model, resumed=resume is not None)
    episodes = episodes if episodes is not None else prev.get("episodes")
    if episodes is None:
        raise ConfigError("--episodes N is required")
    res = run_train(method=method or prev.get("method", "hybrid-d3qn"), artifact=artifact, cfg=cfg,
                    episodes=episodes, seed=seed if seed is not None else prev.get("seed", 42),
                    out=out, resume=resume is not None, progress=progress)
    s = res.summary
    console.print(f"[bold]run[/] {res.run_dir}: convergence episode {s['convergence_episode']}, "
                  f"final greedy success {s['final_greedy_success']:.0%}, "
                  f"training terminations {s['train_terminations']}, "
                  f"intervention rate {s['intervention_rate']:.2%}, {s['steps_per_s']:.0f} env steps/s")
    if "recertifications" in s:
        console.print(f"re-certifications {s['recertifications']} ({s['recert_accepted']} accepted, "
                      f"{s['recert_s']:.0f} s; log {res.run_dir / 'recert.jsonl'}); final certificate "
                      f"{s['final_artifact'] or 'the original artifact'}")


def _apply_recertify(cfg, on: bool | None, every: int | None, model: str | None, resumed: bool):
    """``cfg`` with the --recertify options applied; a bad value raises ConfigError naming
    ``train.recertify.<field>``. A resumed run keeps its own settings (changing them would
    make it another run)."""
    given = every is not None or model is not None
    if not given and on is None:
        return cfg
    if resumed:
        raise ConfigError("--recertify/--no-recertify/--recertify-every/--recertify-model cannot change a "
                          "resumed run; it keeps the settings in its run.json")
    if on is False:
        if given:
            raise ConfigError("--no-recertify contradicts --recertify-every/--recertify-model")
        return cfg.model_copy(update={"recertify": None})
    from shieldkit.agents.config import parse_train_config
    rc = cfg.recertify.model_dump(mode="json") if cfg.recertify is not None else {}
    rc.update({k: v for k, v in (("every", every), ("model", model)) if v is not None})
    return parse_train_config({**cfg.model_dump(mode="json"), "recertify": rc}, "(--recertify options)")

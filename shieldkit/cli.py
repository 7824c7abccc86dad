"""Command line: ``shieldkit synthesize | inspect | falsify | run | schema``.

Every user error (bad config, infeasible LMI, tampered artifact, GP that will
not fit) is printed as a short message with exit code 2, never a traceback.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from enum import StrEnum
from functools import wraps
from pathlib import Path

import typer
from rich.console import Console

from shieldkit.synthesis.errors import InfeasibleError, ShieldkitError

app = typer.Typer(
    help="shieldkit: certified backup controllers, safe sets and runtime shields for learning agents.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


class Stage(StrEnum):
    lmi = "lmi"
    gp = "gp"
    certify = "certify"
    artifact = "artifact"
    all = "all"


def _user_errors(fn: Callable) -> Callable:
    @wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except ShieldkitError as exc:
            err_console.print(f"[bold red]error:[/] {exc}", highlight=False)
            diag = getattr(exc, "diagnostic", None)
            if isinstance(exc, InfeasibleError) and diag:
                err_console.print(json.dumps(diag, indent=2, default=str), highlight=False)
            raise typer.Exit(code=2) from None
        except KeyboardInterrupt:
            err_console.print("interrupted")
            raise typer.Exit(code=130) from None

    return wrapper


def _config_path(config: Path | None) -> Path:
    """``--config``, else the packaged default (the same in every working directory)."""
    from shieldkit.resources import default_config_path

    path = config if config is not None else default_config_path()
    console.print(f"config: {path}", highlight=False)
    return path


@app.command()
@_user_errors
def synthesize(
    config: Path | None = typer.Option(
        None, "--config", "-c", help="TOML config (default: the packaged shieldkit/configs/cartpole.toml)."
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Artifact directory (default: artifacts/<name>)."
    ),
    stage: Stage = typer.Option(
        Stage.all,
        "--stage",
        help="Run one offline step (lmi, gp, certify, artifact) or all four. "
        "A later step reads the earlier steps' outputs from --out.",
    ),
) -> None:
    """Synthesize the backup controller, GP band and certificate; write the artifact."""
    from shieldkit.config import load_config
    from shieldkit.pipeline import synthesize as run_synthesis

    cfg = load_config(_config_path(config))
    out_dir = out or Path("artifacts") / cfg.name
    run_synthesis(cfg, out_dir, stage=stage.value, console=console)


@app.command()
@_user_errors
def inspect(
    artifact: Path = typer.Argument(..., help="Artifact directory (manifest.json + arrays.npz)."),
    as_json: bool = typer.Option(False, "--json", help="Print the manifest as JSON."),
) -> None:
    """Validate an artifact (schema, hashes) and print a human summary."""
    from shieldkit.pipeline import inspect_artifact

    inspect_artifact(artifact, console=console, as_json=as_json)


class PlantChoice(StrEnum):
    nominal = "nominal"
    friction = "friction"


@app.command()
@_user_errors
def falsify(
    artifact: Path = typer.Option(..., "--artifact", "-a", help="Artifact directory."),
    n_starts: int = typer.Option(10_000, help="Starts sampled uniformly in the certified set."),
    horizon: int = typer.Option(500, help="Steps per start."),
    seed: int = typer.Option(0, help="RNG seed."),
    masspole: tuple[float, float] | None = typer.Option(
        None, help="Pole-mass interval of the plant under test (default: the certified one)."
    ),
    adversarial: bool = typer.Option(True, help="Also run a random and an adversarial agent through the shield."),
    plant: PlantChoice = typer.Option(
        PlantChoice.nominal, "--plant",
        help="True plant: the frictionless cart-pole, or the friction variant (shieldkit/CartPoleFriction-v0).",
    ),
    friction_cart: float | None = typer.Option(
        None, help="Cart Coulomb friction mu_c of --plant friction (default: the certified variant's, else 0.01)."
    ),
    friction_pole: float | None = typer.Option(
        None, help="Pole viscous friction mu_p in N m s of --plant friction (default: certified, else 5e-4)."
    ),
    n_band: int = typer.Option(20_000, help="Transitions per run checked against the artifact's GP band."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Also write the result as JSON to this file."),
) -> None:
    """Try to break the certificate on the true plant, through the real shield (ShieldFilter.filter_batch).

    Counts terminations, decisions outside the set, interventions; with a GP band in the artifact,
    the fraction of observed transitions outside it; with a stated decrease, the plans whose end
    misses V(x_k) <= (1 - eps) V(x_0).  What it finds is listed under "flags".
    """
    from shieldkit.pipeline import falsify_artifact

    falsify_artifact(
        artifact,
        n_starts=n_starts,
        horizon=horizon,
        seed=seed,
        masspole=masspole,
        adversarial=adversarial,
        console=console,
        plant=plant.value,
        friction_cart=friction_cart,
        friction_pole=friction_pole,
        n_band=n_band,
        out=out,
    )


@app.command()
@_user_errors
def run(
    config: Path | None = typer.Option(None, "--config", "-c",
                                       help="TOML config (default: the packaged shieldkit/configs/cartpole.toml)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Artifact directory."),
) -> None:
    """The main job: synthesize -> certify -> falsify -> train the hybrid D3QN under the shield -> verify -> report."""
    from shieldkit.config import load_config
    from shieldkit.pipeline import main_job

    cfg = load_config(_config_path(config))
    main_job(cfg, out or Path("artifacts") / cfg.name, console=console)


@app.command()
def schema() -> None:
    """Print the artifact manifest's JSON Schema."""
    from shieldkit.safety.artifact import Manifest

    sys.stdout.write(json.dumps(Manifest.model_json_schema(), indent=2) + "\n")


from shieldkit.cmd_train import train as _train  # noqa: E402, I001
app.command("train")(_user_errors(_train))
from shieldkit.cmd_experiment import experiment as _experiment  # noqa: E402, I001
app.command("experiment")(_user_errors(_experiment))
from shieldkit.cmd_verify import verify as _verify  # noqa: E402, I001
app.command("verify")(_user_errors(_verify))

if __name__ == "__main__":  # pragma: no cover
    app()

"""``shieldkit verify``: formal check, robustness, falsification and attribution of a policy."""

from __future__ import annotations

import tomllib
from pathlib import Path

import typer
from pydantic import ValidationError
from rich.console import Console

from shieldkit.synthesis.errors import ConfigError

console = Console()


def load_verify_config(path: Path | None):
    """The ``[verify]`` table of a TOML config (other tables ignored), validated by pydantic."""
    from shieldkit.verify.schema import VerifyConfig

    if path is None:
        return VerifyConfig()
    try:
        raw = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"--config {path}: not valid TOML ({exc})") from None
    try:
        return VerifyConfig.model_validate(raw.get("verify", {}))
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise ConfigError(f"verify.{loc}: {err['msg']}") from None


def verify(
    artifact: Path = typer.Option(..., "--artifact", "-a", help="Discrete certificate directory."),
    policy: Path = typer.Option(..., "--policy", "-p",
                                help="A shieldkit run directory (policy.json + policy.pt) or a "
                                "Stable-Baselines3 DQN/PPO .zip."),
    config: Path | None = typer.Option(None, "--config", "-c", help="TOML config; its \\[verify] table is used."),
    out: Path = typer.Option(..., "--out", "-o", help="Report directory (report.md, report.html, summary.json)."),
    quick: bool = typer.Option(False, "--quick", help="Fewer splits, episodes and search iterations."),
    seed: int = typer.Option(0, "--seed", "-s", help="Seed of the Monte Carlo and the search."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Rich progress bar."),
) -> None:
    """Verify POLICY against ARTIFACT: what the policy alone is certified for, how it fares under
    noise and parameter mismatch, shielded and unshielded, the worst cases found, attribution."""
    from shieldkit.verify.report import verify_policy

    cfg = load_verify_config(config)
    res = verify_policy(artifact, policy, out, quick=quick, progress=progress, seed=seed, config=cfg)
    ck = res.summary["check"]
    inv = ck["invariant_level"]
    console.print(f"certified share (policy alone): {ck['certified_share']:.4f}   "
                  f"flagged {ck['flagged_share']:.4f}   plan-only {ck['plan_share']:.4f}   "
                  f"invariant level: {'none' if inv is None else f'{inv:.4g}'}")
    console.print(f"report: {res.report_md}  {res.report_html}  ({res.summary['timing']['total_s']:.1f} s)")

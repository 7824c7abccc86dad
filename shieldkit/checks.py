"""The online checks of an artifact: falsification through the real shield, and a shielded random agent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from rich.console import Console

from shieldkit.report import ConsoleReporter


def falsify_artifact(
    path: Path,
    n_starts: int = 10_000,
    horizon: int = 500,
    seed: int = 0,
    masspole=None,
    adversarial: bool = True,
    console: Console | None = None,
) -> dict:
    """Try to break an artifact's certificate on the true plant (mismatch and noise in bounds)."""
    from shieldkit.safety.artifact import read_artifact
    from shieldkit.verify import falsify as fz
    from shieldkit.verify.falsify_shield import falsify_shield

    console = console or Console()
    report = ConsoleReporter(console)
    art = read_artifact(path)
    box = {k: tuple(v) for k, v in art.manifest.uncertainty.items()}
    within = True
    if masspole is not None:
        lo, hi = art.manifest.uncertainty.get("masspole", (np.nan, np.nan))
        within = bool(lo <= masspole[0] <= masspole[1] <= hi)
        if not within:
            console.print(f"[bold red]the plant under test (pole mass {tuple(masspole)}) is outside "
                          f"the certified bounds [{lo}, {hi}]: the certificate does not apply, "
                          "and no exit found below proves anything[/]")
        box["masspole"] = tuple(masspole)
    continuous = art.manifest.action_space.kind == "continuous"
    out = {"plant_within_certified_bounds": within}
    if continuous:  # the certified backup law alone (the certificate's own claim)
        law = dict(P=art.P, c_n=art.c_n, K=art.K, u_max=float(art.high[0]), param_box=box, noise=art.noise_bound,
                   n_starts=n_starts, horizon=horizon, noise_mode="worst")
        with report.step(f"backup law: {n_starts:,} starts x {horizon} steps"):
            out["falsification"] = fz.falsify_saturated_linear(seed=seed, **law).summary()
        if adversarial:  # starts on the boundary of V(c_n), worst noise vertex chosen greedily each step
            with report.step("backup law from the boundary, worst noise"):
                out["adversarial"] = fz.falsify_saturated_linear(seed=seed + 1, start="shell", **law).summary()
    # the shield users run, through ShieldFilter.filter_batch: the backup proposing, then a random
    # and an adversarial agent (noise at the vertices of the δ box)
    pre = "shield_" if continuous else ""
    runs = [(f"{pre}backup" if continuous else "falsification", "backup", "uniform", seed)]
    if adversarial:
        runs += [(f"{pre}random_agent", "random", "uniform", seed + 2),
                 (f"{pre}adversarial", "adversarial", "vertex", seed + 1)]
    for key, agent, noise_mode, sd in runs:
        with report.step(f"shield, {agent} agent: {n_starts:,} starts x {horizon} steps"):
            out[key] = falsify_shield(art, agent=agent, n_starts=n_starts, horizon=horizon, seed=sd,
                                      param_box=box, noise_mode=noise_mode).summary()
    console.print_json(json.dumps(out, default=float))
    return out


def shield_demo(path: Path, episodes: int = 20, seed: int = 0, console: Console | None = None) -> dict:
    """A random agent on the true plant variant, with and without the shield built from ``path``."""

    from shieldkit.safety.artifact import read_artifact
    from shieldkit.safety.variants import make_true_plant
    from shieldkit.safety.wrapper import ShieldWrapper

    console = console or Console()
    report = ConsoleReporter(console)
    art = read_artifact(path)
    continuous = art.manifest.action_space.kind == "continuous"
    variant = {"continuous": continuous, "masspole": list(art.manifest.uncertainty["masspole"]),
               "noise": list(art.manifest.noise_bound), "noise_seed": seed}

    def run(shielded: bool) -> dict:
        env = make_true_plant(variant)
        if shielded:
            env = ShieldWrapper(env, art)
        env.action_space.seed(seed)
        lengths, terms = [], 0
        for ep in range(episodes):
            env.reset(seed=seed + ep)
            steps, done = 0, False
            while not done:
                _, _, term, trunc, _ = env.step(env.action_space.sample())
                steps += 1
                done = term or trunc
                terms += int(term)
            lengths.append(steps)
        rate = getattr(env, "intervention_rate", None)
        env.close()
        return {"episodes": episodes, "terminations": terms, "mean_length": float(np.mean(lengths)),
                "intervention_rate": rate}

    with report.step(f"random agent, {episodes} episodes, with and without the shield"):
        res = {"shielded": run(True), "unshielded": run(False), "variant": variant}
    console.print_json(json.dumps(res, default=float))
    return res

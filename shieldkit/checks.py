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
    plant: str = "nominal",
    friction_cart: float | None = None,
    friction_pole: float | None = None,
    n_band: int = 20_000,
    out: Path | None = None,
    show_json: bool = True,
) -> dict:
    """Try to break an artifact's certificate on the true plant (mismatch and noise in bounds).

    ``plant``: ``"nominal"`` (frictionless) or ``"friction"`` (``shieldkit/CartPoleFriction-v0``'s
    step at ``friction_cart`` / ``friction_pole``, default the certified variant's).  The result's
    ``flags`` list says in words what was found: terminations or decisions outside the set, a
    plant outside the certified bounds (pole mass, friction), transitions outside the GP band,
    k-step decrease violations.  ``out``: also write the result as JSON there.
    """
    from shieldkit.safety.artifact import read_artifact
    from shieldkit.verify import falsify as fz
    from shieldkit.verify.falsify_plant import falsify_plan_decrease, plant_from_option
    from shieldkit.verify.falsify_shield import artifact_decrease, falsify_shield

    console = console or Console()
    report = ConsoleReporter(console)
    art = read_artifact(path)
    box = {k: tuple(v) for k, v in art.manifest.uncertainty.items()}
    certified_variant = dict(art.manifest.plant_variant or {})
    pl = plant_from_option(plant, friction_cart, friction_pole, certified_variant)
    flags = []
    within = True
    if masspole is not None:
        lo, hi = art.manifest.uncertainty.get("masspole", (np.nan, np.nan))
        within = bool(lo <= masspole[0] <= masspole[1] <= hi)
        if not within:
            flags.append(f"the plant under test (pole mass {tuple(masspole)}) is outside the certified bounds "
                         f"[{lo}, {hi}]: the certificate does not apply, and no exit found below proves anything")
        box["masspole"] = tuple(masspole)
    beyond = [f"{k} {getattr(pl, k)} > certified {certified_variant.get(k) or 0.0}"
              for k in ("friction_cart", "friction_pole") if getattr(pl, k) > float(certified_variant.get(k) or 0.0)]
    if beyond:
        within = False
        flags.append("the plant under test has more friction than the certified variant (" + "; ".join(beyond)
                     + "): outside the certified model unless the GP band covers it (see 'band')")
    continuous = art.manifest.action_space.kind == "continuous"
    res = {"plant": pl.describe(), "certified_variant": certified_variant, "plant_within_certified_bounds": within}
    if continuous:  # the certified backup law alone (the certificate's own claim)
        law = dict(param_box=box, n_starts=n_starts, horizon=horizon, noise_mode="worst", plant=pl)
        with report.step(f"backup law: {n_starts:,} starts x {horizon} steps"):
            res["falsification"] = fz.falsify_saturated_linear(art, seed=seed, **law).summary()
        if adversarial:  # starts on the boundary of V(c_n), worst noise vertex chosen greedily each step
            with report.step("backup law from the boundary, worst noise"):
                res["adversarial"] = fz.falsify_saturated_linear(art, seed=seed + 1, start="shell", **law).summary()
    # the shield users run, through ShieldFilter.filter_batch: the backup proposing, then a random,
    # an adversarial and a wrong-sign agent (noise at the vertices of the δ box for the last two)
    pre = "shield_" if continuous else ""
    runs = [(f"{pre}backup" if continuous else "falsification", "backup", "uniform", seed)]
    if adversarial:
        runs += [(f"{pre}random_agent", "random", "uniform", seed + 2),
                 (f"{pre}adversarial", "adversarial", "vertex", seed + 1),
                 (f"{pre}wrong_sign", "wrong-sign", "vertex", seed + 5)]
    for key, agent, noise_mode, sd in runs:
        with report.step(f"shield, {agent} agent: {n_starts:,} starts x {horizon} steps"):
            rep = falsify_shield(art, agent=agent, n_starts=n_starts, horizon=horizon, seed=sd, param_box=box,
                                 noise_mode=noise_mode, plant=pl, n_band=n_band)
        res[key] = rep.summary()
        flags += falsify_flags(agent, rep)
    if not continuous and getattr(art, "layer", None) is not None:
        # the recovery layer: starts uniform in its set T, every row lost, so the shield must find
        # and run the layer plan into the sliding core itself (verify/falsify_shield.py)
        for key, agent, noise_mode, sd in runs:
            with report.step(f"shield from the recovery layer, {agent} agent: {n_starts:,} starts x {horizon} steps"):
                rep = falsify_shield(art, agent=agent, n_starts=n_starts, horizon=horizon, seed=sd + 10,
                                     param_box=box, noise_mode=noise_mode, plant=pl, n_band=n_band, start_set="layer")
            res[f"layer_{key}"] = rep.summary()
            flags += falsify_flags(f"{agent} (layer starts)", rep)
    if not continuous and artifact_decrease(art) is not None:
        # the stated k-step decrease, tested directly: one plan per true start in the annulus
        # c_0 < V <= c_n (the shield runs above start only a few hundred plans there per 10^4 episodes)
        for mode, sd in (("uniform", seed + 3), ("vertex", seed + 4)):
            with report.step(f"k-step decrease: {n_starts:,} plan ends from the annulus, {mode} noise"):
                dec = falsify_plan_decrease(art, n_starts=n_starts, seed=sd, noise_mode=mode, plant=pl,
                                            param_box=box)
            res[f"plan_decrease_{mode}"] = dec
            if not dec["sound"]:
                flags.append(f"k-step decrease ({mode} noise): {dec['n_violations']} of {dec['n_starts']} plan ends "
                             f"above (1 - eps) V(x_0), {dec['n_terminated']} terminations, {dec['n_outside_set']} ends "
                             f"outside V(c_n), {dec['n_without_plan']} starts without a plan: the stated decrease fails")
    res["flags"] = flags
    for f in flags:
        console.print(f"[bold red]{f}[/]", highlight=False)
    if show_json:
        console.print_json(json.dumps(res, default=float))
    else:  # the main job: one line per run, the whole result goes to run_summary.json
        for key, r in res.items():
            if isinstance(r, dict) and key.startswith("plan_decrease"):
                console.print(f"  {key}: {r['n_violations']} decrease violations in {r['n_starts']:,} plan ends",
                              highlight=False)
            elif isinstance(r, dict) and "n_terminated" in r:
                console.print(f"  {key}: {r['n_terminated']} terminations in {r.get('n_starts', '?'):,} starts",
                              highlight=False)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(res, indent=2, default=float) + "\n")
    return res


def falsify_flags(agent: str, rep) -> list[str]:
    """What one shield run found, in words (nothing when it found nothing)."""
    flags = []
    if rep.n_terminated or rep.n_decision_exits or rep.n_outside_decisions:
        flags.append(f"{agent} agent: {rep.n_terminated} terminations, {rep.n_decision_exits} decisions outside "
                     f"V(c_n), {rep.n_outside_decisions} decisions outside the certificate")
    if rep.outside_band:
        b = rep.band
        flags.append(f"{agent} agent: {b['n_outside']} of {b['n_checked']} transitions "
                     f"({100 * b['fraction_outside']:.1f} %) are outside the GP band (allowed "
                     f"{100 * b['allowed_fraction']:.1f} % at confidence {b['confidence']}): the plant is beyond "
                     "the data the band was fitted on, and the certificate's model-error assumption fails")
    if rep.n_decrease_violations:
        d = rep.decrease
        flags.append(f"{agent} agent: {d['n_violations']} of {d['n_checked']} plans end above (1 - eps) V(x_0) "
                     f"(eps = {d['epsilon']}, starts outside c_0 = {d['c_0']:.4g}): the k-step decrease fails")
    return flags


def shield_demo(path: Path, episodes: int = 20, seed: int = 0, console: Console | None = None,
                show_json: bool = True) -> dict:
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
    if show_json:
        console.print_json(json.dumps(res, default=float))
    else:
        console.print(f"  random agent: {res['shielded']['terminations']}/{episodes} terminations shielded, "
                      f"{res['unshielded']['terminations']}/{episodes} unshielded", highlight=False)
    return res

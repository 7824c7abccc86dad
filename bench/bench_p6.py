"""P6: episodes and env steps until the learned policy alone reaches 100 % and stays there.

Run: ``.venv/bin/python -m bench.bench_p6 [--part ours|sb3_dqn|sb3_ppo|merge|all] [--workers 2] [--quick]``.
Each part writes ``bench/results/p6_<part>.json``; ``merge`` (run last by ``all``) writes
``bench/results/p6.json`` and the figure ``bench/results/p6_curves.png``. Parts can run in
separate processes (one per core) and be merged afterwards; within one call the (part, seed)
runs go ``--workers`` at a time to spawned processes.

One protocol for every side: :func:`shieldkit.agents.evaluation.evaluate_greedy` — 20 episodes
of Gymnasium's own CartPole-v1, eval seeds 100000+seed+i, greedy, no teacher, no shield;
success = 500 steps. Convergence (DESIGN §10): the first eval that is 100 % after which
every later eval in the budget is ≥ 95 %.

* ``ours``: ``train("hybrid-d3qn")`` on the real discrete artifact, default config (eval after
  every episode up to 100, then every 10), a fixed episode budget;
* ``sb3_dqn``: SB3 DQN with RL-Zoo's CartPole-v1 settings, 5·10⁴ steps, eval every
  ``--dqn-every`` env steps (:class:`bench.peers.GreedyEvalCallback`);
* ``sb3_ppo``: SB3 PPO with RL-Zoo's settings (8 envs), 10⁵ steps, eval every ``--ppo-every``.

The counts (episodes, env steps) do not depend on machine load; wall times do.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import DEFAULT_ARTIFACT, RESULTS_DIR, ensure_artifact, write_result

SEEDS = (42, 123, 456, 789, 999)
EVAL_SEED_OFFSET = 100_000


def convergence_index(rates: list[float], low: float = 0.95) -> int | None:
    """Index of the first 100 % eval after which every later eval is ≥ ``low`` (or None)."""
    best = None
    for i in range(len(rates) - 1, -1, -1):
        if rates[i] < low:
            break
        if rates[i] >= 1.0:
            best = i
    return best


def _judge(evals: list[dict]) -> dict:
    """First-100 % and stable-convergence points of an eval sequence (rows with env_steps, episodes)."""
    rates = [r["success_rate"] for r in evals]
    first = next((i for i, v in enumerate(rates) if v >= 1.0), None)
    conv = convergence_index(rates)

    def at(i, key):
        return None if i is None else evals[i][key]
    return {"first_100_episode": at(first, "episodes"), "first_100_env_steps": at(first, "env_steps"),
            "convergence_episode": at(conv, "episodes"), "convergence_env_steps": at(conv, "env_steps"),
            "final_eval": rates[-1] if rates else None, "n_evals": len(rates)}


def run_ours(seed: int, episodes: int, artifact: Path) -> dict:
    from shieldkit.agents.metrics import read_jsonl
    from shieldkit.agents.train import TrainConfig, train

    cfg = TrainConfig.model_validate({"checkpoint_every": 10**9, "checkpoint_buffer": False,
                                      "eval": {"seed_offset": EVAL_SEED_OFFSET, "final_episodes": 20}})
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        res = train("hybrid-d3qn", artifact=artifact, cfg=cfg, episodes=episodes, seed=seed,
                    out=Path(tmp) / "run", resume=False, progress=False)
        rows = read_jsonl(res.run_dir / "evals.jsonl")
    evals = [{"env_steps": r["env_steps"], "episodes": r["episode"], "success_rate": r["success_rate"],
              "mean_length": r["mean_length"]} for r in rows]
    s = res.summary
    return {"seed": seed, "evals": evals, **_judge(evals), "wall_s": time.perf_counter() - t,
            "budget_episodes": episodes, "env_steps": s["env_steps"],
            "train_terminations": s["train_terminations"], "summary_convergence_episode": s["convergence_episode"]}


def run_sb3(kind: str, seed: int, steps: int, every: int) -> dict:
    import torch

    from bench.peers import GreedyEvalCallback, sb3_dqn_zoo, sb3_ppo_zoo

    torch.manual_seed(seed)
    model = (sb3_dqn_zoo if kind == "dqn" else sb3_ppo_zoo)(seed)
    cb = GreedyEvalCallback(every, eval_seed=seed + EVAL_SEED_OFFSET)
    t = time.perf_counter()
    model.learn(total_timesteps=steps, callback=cb)
    return {"seed": seed, "evals": cb.evals, **_judge(cb.evals), "wall_s": time.perf_counter() - t,
            "budget_env_steps": steps, "eval_every_env_steps": every}


def _stats(runs: list[dict], key: str) -> dict:
    vals = [r[key] for r in runs]
    got = [v for v in vals if v is not None]
    return {"median_of_reached": statistics.median(got) if got else None, "reached": len(got),
            "of": len(vals), "values": vals,
            # a seed that never gets there counts as +inf: the median over all seeds
            "median_all_seeds": (statistics.median([v if v is not None else float("inf") for v in vals])
                                 if vals else None)}


def run_one(name: str, seed: int, args) -> dict:
    """One seed of one part (the unit of work of the worker pool)."""
    import torch

    torch.set_num_threads(1)
    if name == "ours":
        return run_ours(seed, args.ours_episodes, ensure_artifact(args.artifact))
    if name == "sb3_dqn":
        return run_sb3("dqn", seed, args.dqn_steps, args.dqn_every)
    return run_sb3("ppo", seed, args.ppo_steps, args.ppo_every)


def _write_part(name: str, seeds, runs: list[dict], args) -> dict:
    runs = sorted(runs, key=lambda r: list(seeds).index(r["seed"]))
    out = {"part": name, "seeds": [x["seed"] for x in runs], "seeds_planned": list(seeds), "runs": runs,
           "quick": args.quick, "load_avg_end": os.getloadavg(),
           **{k: _stats(runs, k) for k in ("first_100_episode", "first_100_env_steps",
                                           "convergence_episode", "convergence_env_steps")}}
    # written after every seed: a part cut short keeps the seeds it finished
    tag = f"_{args.tag}" if args.tag else ""
    write_result(f"p6_{name}{tag}{'_quick' if args.quick else ''}", out)
    return out


def _report(name: str, r: dict) -> None:
    print(f"  {name} seed {r['seed']}: first 100 % at episode {r['first_100_episode']} / "
          f"{r['first_100_env_steps']} steps; stable from episode {r['convergence_episode']} / "
          f"{r['convergence_env_steps']} steps; {r['wall_s']:.0f} s", flush=True)


def run_parts(names, args) -> dict:
    """Every (part, seed) run, ``args.workers`` at a time in spawned processes (1 torch thread
    each; the counts do not depend on it, wall times do); each part's file is rewritten as its
    seeds finish.  ``workers`` 1 runs them in this process, in order."""
    jobs = [(n, s) for n in names for s in (args.seeds if n == "ours" else args.peer_seeds)]
    done: dict = {n: [] for n in names}
    out: dict = {}

    def finish(name, r):
        _report(name, r)
        done[name].append(r)
        out[name] = _write_part(name, args.seeds if name == "ours" else args.peer_seeds, done[name], args)

    if args.workers <= 1:
        for n, s in jobs:
            finish(n, run_one(n, s, args))
        return out
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if "ours" in names:
        ensure_artifact(args.artifact)  # once, before the workers need it
    with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
        futs = {pool.submit(run_one, n, s, args): n for n, s in jobs}
        for f in as_completed(futs):
            finish(futs[f], f.result())
    return out


def _load(name: str, quick: bool, max_episodes: int | None = None) -> dict | None:
    """One part's result, the runs of its tagged files (``p6_<name>_<tag>.json``, one process
    per seed group) joined in; ``max_episodes`` judges ours on its first N episodes only."""
    q = "_quick" if quick else ""
    files = [f for f in sorted(RESULTS_DIR.glob(f"p6_{name}*{q}.json"))
             if f.stem == f"p6_{name}{q}" or (f.stem.startswith(f"p6_{name}_") and (quick or "_quick" not in f.stem))]
    runs = {}
    for f in files:
        for r in json.loads(f.read_text())["results"]["runs"]:
            runs.setdefault(r["seed"], r)
    if not runs:
        return None
    runs = [runs[k] for k in sorted(runs)]
    if max_episodes is not None:
        for r in runs:
            r["evals"] = [e for e in r["evals"] if e["episodes"] <= max_episodes]
            r.update(_judge(r["evals"]), budget_episodes=min(max_episodes, r.get("budget_episodes", max_episodes)))
    return {"part": name, "seeds": [r["seed"] for r in runs], "runs": runs, "files": [f.name for f in files],
            **{k: _stats(runs, k) for k in ("first_100_episode", "first_100_env_steps",
                                            "convergence_episode", "convergence_env_steps")}}


def _ratio(peer: dict | None, ours: dict, key: str):
    if peer is None:
        return None
    p, o = peer[key]["median_all_seeds"], ours[key]["median_all_seeds"]
    if o in (None, float("inf")):
        return None
    return "peer never reached it" if p == float("inf") else p / o


def merge(quick: bool, ours_episodes: int | None = None) -> dict:
    parts = {n: _load(n, quick, ours_episodes if n == "ours" else None) for n in ("ours", "sb3_dqn", "sb3_ppo")}
    ours = parts["ours"]
    if ours is None:
        raise FileNotFoundError("p6_ours result missing: run --part ours first")
    summary = {}
    for peer in ("sb3_dqn", "sb3_ppo"):
        summary[peer] = {k: _ratio(parts[peer], ours, k) for k in ("first_100_env_steps", "convergence_env_steps")}
    med_ep = ours["convergence_episode"]["median_all_seeds"]
    payload = {"parts": {n: (None if p is None else {k: v for k, v in p.items() if k != "runs"})
                         for n, p in parts.items()},
               "env_step_ratio_peer_over_ours": summary,
               "targets": {"median_convergence_episode_max": 20, "env_step_ratio_min": 3.0},
               "met": {"median_convergence_episode_le_20": med_ep is not None and med_ep <= 20,
                       "ratio_ge_3": {p: {k: (v == "peer never reached it" or (v is not None and v >= 3.0))
                                          for k, v in s.items()} for p, s in summary.items()}},
               "figure": "p6_curves.png", "ours_judged_on_first_episodes": ours_episodes}
    plot(parts, RESULTS_DIR / f"p6_curves{'_quick' if quick else ''}.png")
    write_result(f"p6{'_quick' if quick else ''}", payload)
    return payload


def plot_band(ax, runs: list[dict], label: str) -> None:
    """One method's greedy success (%) against env steps on a log grid: the median over its
    seeds and the min–max band; a seed's curve holds its last eval at or before each x."""
    runs = [r for r in runs if r["evals"]]
    if not runs:
        return
    end = max(r["evals"][-1]["env_steps"] for r in runs)
    grid = np.geomspace(100, max(end, 200), 400)
    curves = []
    for r in runs:
        x = np.array([e["env_steps"] for e in r["evals"]])
        y = np.array([e["success_rate"] for e in r["evals"]])
        idx = np.searchsorted(x, grid, side="right") - 1
        curves.append(np.where(idx >= 0, y[np.maximum(idx, 0)], 0.0))
    c = np.array(curves) * 100
    line, = ax.plot(grid, np.median(c, 0), label=f"{label} ({len(curves)} seeds)")
    ax.fill_between(grid, c.min(0), c.max(0), color=line.get_color(), alpha=0.2)


def style_success_axes(ax, title: str, legend_loc: str) -> None:
    """Log env-step x axis, greedy success (%) y axis, grid and legend of a P6-style figure."""
    ax.set_xscale("log")
    ax.set_xlabel("training env steps (log)")
    ax.set_ylabel("greedy success, 20 episodes (%)")
    ax.set_title(title)
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(loc=legend_loc, fontsize=8)


def plot(parts: dict, path: Path) -> None:
    """Greedy success rate vs env steps: median over seeds and the min–max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    labels = {"ours": "hybrid D3QN (ours, shielded training)", "sb3_dqn": "SB3 DQN (RL-Zoo)",
              "sb3_ppo": "SB3 PPO (RL-Zoo)"}
    for name, res in parts.items():
        if res:
            plot_band(ax, res["runs"], labels[name])
    style_success_axes(ax, "P6: the learned policy alone (no teacher, no shield); median and min–max band",
                       "lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("ours", "sb3_dqn", "sb3_ppo", "merge", "all"), default="all")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS), help="seeds of ours")
    ap.add_argument("--peer-seeds", type=int, nargs="+", default=list(SEEDS), help="seeds of the SB3 peers")
    ap.add_argument("--ours-episodes", type=int, default=25, help="episode budget of ours (merge: judged on these first episodes)")
    ap.add_argument("--dqn-steps", type=int, default=50_000)
    ap.add_argument("--ppo-steps", type=int, default=100_000)
    ap.add_argument("--dqn-every", type=int, default=500, help="env steps between SB3 DQN evals")
    ap.add_argument("--ppo-every", type=int, default=1024, help="env steps between SB3 PPO evals")
    ap.add_argument("--artifact", type=Path, default=DEFAULT_ARTIFACT)
    ap.add_argument("--tag", default="", help="suffix of the part's result file (one process per seed group)")
    ap.add_argument("--workers", type=int, default=2, help="runs in parallel processes (one per core)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 1 seed, tiny budgets")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.peer_seeds = args.seeds[:1], args.peer_seeds[:1]
        args.ours_episodes, args.dqn_steps, args.ppo_steps = 3, 2000, 2048
        args.dqn_every, args.ppo_every = 500, 512
    import torch

    torch.set_num_threads(1)
    names = ("ours", "sb3_dqn", "sb3_ppo") if args.part == "all" else (args.part,)
    out = run_parts([n for n in names if n != "merge"], args)
    if args.part in ("merge", "all"):
        out["merge"] = merge(args.quick, args.ours_episodes)
        print(json.dumps(out["merge"]["env_step_ratio_peer_over_ours"]), flush=True)
    return out


if __name__ == "__main__":
    main()

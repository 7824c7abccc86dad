"""PPO on CartPole-v1: episodes and env steps to the first 100 % greedy evaluation, and steps/s.

Run: ``.venv/bin/python -m bench.bench_ppo [--seeds 42 123 ...] [--episodes 300] [--reward eq14|none]
[--sb3] [--quick]``. Writes ``bench/results/ppo.json``.

Ours: :func:`shieldkit.agents.ppo_train.run_ppo` with the seed paper's Table 5 settings
(:class:`PPOConfig` defaults: lr 3e-4, minibatch 64, γ 0.99, λ 0.95, clip 0.2, 10 epochs,
256-unit layers; 4 envs, rollouts of ≥ 256 steps of whole episodes), no teacher, no shield,
the chosen reward (Eq. 14 shaping by default, the paper's protocol). Greedy evaluation of 20
episodes after every episode up to 100, then every 10 (DESIGN §10); convergence episode as
CONTRACTS §B.

``--sb3``: Stable-Baselines3 PPO with RL-Zoo's CartPole-v1 hyper-parameters (8 envs, n_steps
32, batch 256, λ 0.8, γ 0.98, 20 epochs, ent 0, lr and clip linear from 1e-3 and 0.2, 1e5
steps, raw reward), run by ``bench.bench_p6.run_sb3`` (``bench.peers``) and judged by the same
evaluation (``evaluate_greedy``, same seeds) every ``--sb3-every`` env steps. Our throughput
excludes evaluation time; torch on 1 thread. The result file is rewritten after every seed.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import write_result
from shieldkit.agents.config import TrainConfig
from shieldkit.agents.metrics import read_jsonl
from shieldkit.agents.ppo import PPO, PPOConfig
from shieldkit.agents.ppo_train import run_ppo

SEEDS = (42, 123, 456, 789, 999)
KEYS = ("first_100_episode", "first_100_env_steps", "convergence_episode", "convergence_env_steps")
EVAL_OFFSET = 100_000  # TrainConfig.eval.seed_offset default: both sides use the same eval seeds


def ours(seed: int, episodes: int, reward: str, out: Path, ppo: PPOConfig) -> dict:
    torch.set_num_threads(1)
    cfg = TrainConfig(shaping={"mode": reward})  # DESIGN §10 eval schedule: every episode to 100, then every 10
    res = run_ppo(None, cfg, episodes, seed, out, resume=False, progress=False, agent=PPO(ppo, seed=seed))
    evals = read_jsonl(out / "evals.jsonl")
    first = next((r for r in evals if r["success_rate"] >= 1.0), None)
    s = res.summary
    return {"seed": seed, "episodes": episodes, "first_100_episode": s["first_100_episode"],
            "first_100_env_steps": first and first["env_steps"],
            "convergence_episode": s["convergence_episode"],
            "convergence_env_steps": s["convergence_env_steps"],
            "final_greedy_success": s["final_greedy_success"], "env_steps": s["env_steps"],
            "wall_s_with_evals": s["wall_s"]}


def ours_throughput(seed: int, steps: int, reward: str, out: Path, ppo: PPOConfig) -> dict:
    """Training env steps per wall second and per CPU second (this process: env, policy and
    updates; the cores are shared, so CPU seconds are the comparable clock), no evaluation."""
    cfg = TrainConfig(shaping={"mode": reward}, max_env_steps=steps,
                      eval={"every_until": 0, "every": 10**6, "final_episodes": 1})
    c0, w0 = time.process_time(), time.perf_counter()
    s = run_ppo(None, cfg, 10**6, seed, out, resume=False, progress=False, agent=PPO(ppo, seed=seed)).summary
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return {"env_steps": s["env_steps"], "cpu_s": cpu, "wall_s": wall,
            "steps_per_cpu_s": s["env_steps"] / cpu, "steps_per_wall_s": s["env_steps"] / wall}


def sb3(seed: int, total_steps: int, every: int) -> dict:
    """SB3 PPO, RL-Zoo settings, judged by our greedy eval every ``every`` steps (bench_p6's peer run)."""
    from bench.bench_p6 import run_sb3

    torch.set_num_threads(1)
    r = run_sb3("ppo", seed, total_steps, every)
    return {k: v for k, v in r.items() if k != "evals"}


def _median(rows, key):
    vals = [r[key] for r in rows if r[key] is not None]
    return {"median": float(np.median(vals)) if vals else None, "n_reached": len(vals), "n": len(rows)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    ap.add_argument("--episodes", type=int, default=250, help="episodes per run of ours")
    ap.add_argument("--workers", type=int, default=2, help="seeds run in parallel processes")
    ap.add_argument("--reward", choices=("eq14", "potential", "none"), default="eq14")
    ap.add_argument("--sb3", action="store_true", help="also SB3 PPO with RL-Zoo settings")
    ap.add_argument("--sb3-steps", type=int, default=100_000)
    ap.add_argument("--sb3-every", type=int, default=1024, help="env steps between SB3 evals")
    ap.add_argument("--quick", action="store_true", help="2 seeds, 60 episodes (smoke run)")
    ap.add_argument("--throughput-steps", type=int, default=8000)
    ap.add_argument("--throughput-only", action="store_true", help="only the steps/s measurement "
                    "(bench/results/ppo_throughput.json)")
    args = ap.parse_args(argv)
    if args.throughput_only:
        torch.set_num_threads(1)
        with tempfile.TemporaryDirectory() as tmp:
            thr = {name: ours_throughput(args.seeds[0], args.throughput_steps, args.reward, Path(tmp) / name, cfg)
                   for name, cfg in (("table5", PPOConfig()), ("test_fast64", PPOConfig(
                       hidden=(64, 64), lr=1e-3, n_envs=4, n_steps=512, batch_size=128)))}
        print(thr)
        write_result("ppo_throughput", {"seed": args.seeds[0], "reward": args.reward, **thr,
                                        "load_average_1_5_15": os.getloadavg()})
        return thr
    result_name = "ppo_quick" if args.quick else "ppo"  # a smoke run never overwrites the measured file
    if args.quick:
        args.seeds, args.episodes, args.sb3_steps, args.sb3_every = args.seeds[:2], 60, 10_000, 512
    torch.set_num_threads(1)
    ppo = PPOConfig()
    out: dict = {"config": {"ours": ppo.model_dump(mode="json"), "reward": args.reward,
                            "episodes": args.episodes, "seeds": args.seeds},
                 "load_average_1_5_15_at_start": os.getloadavg()}  # 2 shared cores: read steps/s with it
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    # seeds in parallel worker processes (spawn: fresh torch thread pools), one thread each
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(
            args.workers, mp_context=mp.get_context("spawn")) as pool:
        parts = {"ours": [pool.submit(ours, s, args.episodes, args.reward, Path(tmp) / f"ours{s}", ppo)
                          for s in args.seeds]}
        if args.sb3:
            parts["sb3_rlzoo"] = [pool.submit(sb3, s, args.sb3_steps, args.sb3_every) for s in args.seeds]
        for name, futs in parts.items():
            rows = []
            for f in futs:  # the result file is rewritten as each seed finishes
                rows.append(f.result())
                print(f"{name}:", rows[-1], flush=True)
                out[name] = {"runs": rows, **{k: _median(rows, k) for k in KEYS}}
                write_result(result_name, {**out, "load_average_1_5_15_now": os.getloadavg()})
        out["ours"]["throughput"] = ours_throughput(args.seeds[0], args.throughput_steps, args.reward,
                                                    Path(tmp) / "thr", ppo)
        print("ours throughput:", out["ours"]["throughput"], flush=True)
    path = write_result(result_name, {**out, "load_average_1_5_15_now": os.getloadavg()})
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main()

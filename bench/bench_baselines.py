"""Issue 11 side by side: our DQN and PPO against Stable-Baselines3's DQN and PPO (RL-Zoo).

Run: ``nice -n 5 .venv/bin/python -m bench.bench_baselines [--pairs dqn ppo] [--seeds ...]
[--workers 2] [--start-deadline 20:20] [--quick]``. Writes ``bench/results/baselines_vs_sb3.json``
(rewritten after every trial) and ``bench/results/baselines_vs_sb3.png`` (greedy success
against env steps, median and min–max band over seeds).

One run, four sides, the same seeds, one evaluation protocol:

* ``ours_dqn``: ``train("dqn")`` — the plain DQN preset with its default config (256-256 MLP,
  lr 5e-4, batch 128, buffer 50k, Polyak τ 0.005, one gradient step per env step, ε ×0.995 per
  episode, Eq. 14 shaping: the experiment's baseline protocol), no teacher, no shield, stopped
  after the episode in which it reaches ``--dqn-steps`` env steps;
* ``sb3_dqn``: SB3 DQN with RL-Zoo's CartPole-v1 settings (:func:`bench.peers.sb3_dqn_zoo`,
  raw reward), ``--dqn-steps`` env steps (RL-Zoo's n_timesteps 5e4);
* ``ours_ppo``: ``run_ppo`` with the Table 5 defaults (:class:`PPOConfig`), Eq. 14, no teacher,
  no shield, ``--ppo-steps`` env steps;
* ``sb3_ppo``: SB3 PPO with RL-Zoo's settings (8 envs, lr/clip annealed), ``--ppo-steps``.

Evaluation, identical on every side: :func:`shieldkit.agents.evaluation.evaluate_greedy`, 20
episodes of Gymnasium's CartPole-v1 with seeds seed+100000+i, greedy, no teacher, no shield,
on DESIGN §10's schedule of training episodes: after each of the first 100, then after every
10th (SB3: :class:`bench.peers.GreedyEvalCallback` with ``every=None``; a policy that has not
changed since the last eval keeps its result; with 8 envs, once per vector step that passes a
schedule point). So the env-step resolution of a figure is the length of ~10 training
episodes once past episode 100 — the same rule on both sides, not the same step count. First
100 % and stable ("100 % and ≥ 95 % at every later eval", DESIGN §10) come from
:func:`bench.bench_p6._judge`. Final greedy success: 100 episodes, seeds seed+200000+i.
Throughput: training env steps per CPU second of the trial's process, evaluation time left
out (ours: a timing wrapper around ``evaluate_greedy``; SB3: the callback's clock), torch on
one thread; the wall-clock figure is given too but depends on the shared machine's load.

Trials run on a spawn process pool in the order DQN pair by seed, then PPO pair by seed; a
trial not started by ``--start-deadline`` (local HH:MM) is recorded as skipped, so a tight
budget cuts seeds from the end instead of leaving a half-written file.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import tempfile
import time
from pathlib import Path

from bench.bench_p6 import _judge, plot_band, style_success_axes
from bench.common import RESULTS_DIR, write_result

SEEDS = (42, 123, 456, 789, 999)
EVAL_OFFSET = 100_000  # TrainConfig.eval.seed_offset; final eval uses 2 × this (agents.train._finish)
SIDES = {"dqn": ("ours_dqn", "sb3_dqn"), "ppo": ("ours_ppo", "sb3_ppo")}
LABELS = {"ours_dqn": "our DQN preset (Eq. 14)", "sb3_dqn": "SB3 DQN (RL-Zoo)",
          "ours_ppo": "our PPO, Table 5 (Eq. 14)", "sb3_ppo": "SB3 PPO (RL-Zoo)"}
NAME = "baselines_vs_sb3"


class _EvalClock:
    """Wraps ``evaluate_greedy`` in a module's namespace and sums the CPU/wall time spent in it."""

    def __init__(self, *modules):
        from shieldkit.agents import evaluation

        self.cpu_s = self.wall_s = 0.0
        inner = evaluation.evaluate_greedy

        def timed(*a, **k):
            c0, w0 = time.process_time(), time.perf_counter()
            try:
                return inner(*a, **k)
            finally:
                self.cpu_s += time.process_time() - c0
                self.wall_s += time.perf_counter() - w0
        for m in modules:
            m.evaluate_greedy = timed


def _ours(side: str, seed: int, steps: int) -> dict:
    from shieldkit.agents import ppo_train
    from shieldkit.agents import train as train_mod
    from shieldkit.agents.config import TrainConfig
    from shieldkit.agents.metrics import read_jsonl

    clock = _EvalClock(train_mod, ppo_train)
    cfg = TrainConfig.model_validate({
        "max_env_steps": steps, "checkpoint_every": 10**9, "checkpoint_buffer": False,
        "eval": {"every_until": 100, "every": 10, "seed_offset": EVAL_OFFSET, "final_episodes": 100}})
    with tempfile.TemporaryDirectory() as tmp:
        c0, w0 = time.process_time(), time.perf_counter()
        res = train_mod.train("dqn" if side == "ours_dqn" else "ppo", artifact=None, cfg=cfg,
                              episodes=10**7, seed=seed, out=Path(tmp) / "run", resume=False, progress=False)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        rows = read_jsonl(res.run_dir / "evals.jsonl")
    evals = [{"env_steps": r["env_steps"], "episodes": r["episode"], "success_rate": r["success_rate"],
              "mean_length": r["mean_length"]} for r in rows]
    s = res.summary
    return {"final_greedy_success": s["final_greedy_success"], "env_steps": s["env_steps"],
            "episodes": evals[-1]["episodes"] if evals else None, "evals": evals,
            "cpu_s": cpu, "wall_s": wall, "eval_cpu_s": clock.cpu_s, "eval_wall_s": clock.wall_s}


def _sb3(side: str, seed: int, steps: int) -> dict:
    import torch

    from bench.peers import GreedyEvalCallback, sb3_dqn_zoo, sb3_ppo_zoo
    from shieldkit.agents.evaluation import evaluate_greedy

    torch.manual_seed(seed)
    model = (sb3_dqn_zoo if side == "sb3_dqn" else sb3_ppo_zoo)(seed)
    cb = GreedyEvalCallback(None, eval_seed=seed + EVAL_OFFSET)
    c0, w0 = time.process_time(), time.perf_counter()
    model.learn(total_timesteps=steps, callback=cb)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    c1, w1 = time.process_time(), time.perf_counter()
    final = evaluate_greedy(lambda o: model.predict(o, deterministic=True)[0], 100, seed + 2 * EVAL_OFFSET)
    return {"final_greedy_success": final.success_rate, "env_steps": int(model.num_timesteps),
            "episodes": cb.episodes, "evals": cb.evals, "cpu_s": cpu, "wall_s": wall,
            "eval_cpu_s": cb.eval_cpu_s, "eval_wall_s": cb.eval_wall_s,
            "final_eval_cpu_s": time.process_time() - c1, "final_eval_wall_s": time.perf_counter() - w1}


def trial(side: str, seed: int, steps: int, deadline: float | None) -> dict:
    """One side × seed in a fresh process; skipped when started after ``deadline`` (epoch s)."""
    if deadline is not None and time.time() > deadline:
        return {"side": side, "seed": seed, "skipped": "not started before --start-deadline"}
    import torch

    torch.set_num_threads(1)
    t = dt.datetime.now().isoformat(timespec="seconds")
    r = (_ours if side.startswith("ours") else _sb3)(side, seed, steps)
    # the final 100-episode eval is outside the training clock for SB3, inside train() for ours
    train_cpu = r["cpu_s"] - r["eval_cpu_s"]
    train_wall = r["wall_s"] - r["eval_wall_s"]
    return {"side": side, "seed": seed, "budget_env_steps": steps, "started": t, **_judge(r["evals"]), **r,
            "steps_per_cpu_s": r["env_steps"] / train_cpu, "steps_per_wall_s": r["env_steps"] / train_wall,
            "load_avg_end": os.getloadavg()}


def _median(rows: list[dict], key: str) -> dict:
    vals = [r[key] for r in rows]
    got = [v for v in vals if v is not None]
    inf = [float("inf") if v is None else v for v in vals]
    return {"values": vals, "reached": len(got), "of": len(vals),
            "median_of_reached": statistics.median(got) if got else None,
            # a seed that never gets there counts as +inf
            "median_all_seeds": statistics.median(inf) if vals else None}


KEYS = ("first_100_env_steps", "convergence_env_steps", "first_100_episode", "convergence_episode",
        "final_greedy_success", "steps_per_cpu_s", "steps_per_wall_s")


def summarize(runs: list[dict]) -> dict:
    """Per side: medians over seeds; per pair: ratios ours / SB3 of the medians, and per seed."""
    done = [r for r in runs if "skipped" not in r]
    sides = {s: [r for r in done if r["side"] == s] for p in SIDES.values() for s in p}
    out: dict = {"sides": {s: {"seeds": [r["seed"] for r in rows], **{k: _median(rows, k) for k in KEYS}}
                           for s, rows in sides.items() if rows}, "ratios_ours_over_sb3": {}}
    for pair, (ours, peer) in SIDES.items():
        if ours not in out["sides"] or peer not in out["sides"]:
            continue
        # medians over the seeds both sides finished (a never-reached point counts as +inf);
        # throughput over the trials that measured it
        common = sorted({r["seed"] for r in sides[ours]} & {r["seed"] for r in sides[peer]})
        a = {k: _median([r for r in sides[ours] if r["seed"] in common], k) for k in KEYS}
        b = {k: _median([r for r in sides[peer] if r["seed"] in common], k) for k in KEYS}
        rat = {"seeds": common}
        for k in ("first_100_env_steps", "convergence_env_steps", "steps_per_cpu_s", "steps_per_wall_s"):
            pick = "median_of_reached" if k.startswith("steps_per") else "median_all_seeds"
            x, y = a[k][pick], b[k][pick]
            rat[k] = (None if x is None or y is None or y == 0 or (x, y) == (float("inf"),) * 2
                      else "ours never reached it" if x == float("inf")
                      else "peer never reached it" if y == float("inf") else x / y)
        by_seed = {}
        for r in sides[ours]:
            q = next((p for p in sides[peer] if p["seed"] == r["seed"]), None)
            if q is not None:
                by_seed[r["seed"]] = {k: (r[k] / q[k] if r[k] is not None and q[k] else None)
                                      for k in ("first_100_env_steps", "convergence_env_steps", "steps_per_cpu_s")}
        out["ratios_ours_over_sb3"][pair] = {"of_medians": rat, "by_seed": by_seed,
                                             "note": "env-step ratios < 1: ours needs fewer steps; "
                                                     "steps/s ratios > 1: ours is faster; inf median = "
                                                     "a majority of seeds never reached it"}
    return out


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = [p for p, sides in SIDES.items() if any(r["side"] in sides and "evals" in r for r in runs)]
    fig, axes = plt.subplots(1, max(len(pairs), 1), figsize=(6.5 * max(len(pairs), 1), 4.2), squeeze=False)
    for ax, pair in zip(axes[0], pairs, strict=False):
        for side in SIDES[pair]:
            plot_band(ax, [r for r in runs if r["side"] == side and "evals" in r], LABELS[side])
        style_success_axes(ax, f"{pair.upper()}: learned policy alone (DESIGN §10 eval schedule)", "upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def reused_ppo() -> dict | None:
    """The earlier PPO side by side (``bench/results/ppo.json``, ``bench.bench_ppo --sb3``), for a
    run whose budget left the PPO pair out. Its protocol differs in one point: SB3 PPO was
    evaluated every 1024 env steps there, not on the episode schedule."""
    import json

    path = RESULTS_DIR / "ppo.json"
    if not path.exists():
        return None
    doc = json.loads(path.read_text())
    r = doc["results"]
    keys = ("first_100_env_steps", "convergence_env_steps", "final_greedy_success", "first_100_episode",
            "convergence_episode")
    sides = {"ours_ppo": r.get("ours", {}).get("runs", []), "sb3_ppo": r.get("sb3_rlzoo", {}).get("runs", [])}
    out = {"source": "bench/results/ppo.json", "timestamp": doc["timestamp"],
           "protocol_difference": "SB3 PPO evaluated every 1024 env steps (ours: episode schedule)",
           "sides": {s: {"seeds": [x["seed"] for x in rows],
                         **{k: _median([{k: _old_field(x, k)} for x in rows], k) for k in keys}}
                     for s, rows in sides.items()}}
    a, b = out["sides"]["ours_ppo"], out["sides"]["sb3_ppo"]
    out["ratios_ours_over_sb3"] = {k: (a[k]["median_all_seeds"] / b[k]["median_all_seeds"]
                                       if b[k]["median_all_seeds"] not in (None, 0, float("inf")) else None)
                                   for k in ("first_100_env_steps", "convergence_env_steps")}
    thr = RESULTS_DIR / "ppo_throughput.json"
    if thr.exists():
        out["ours_throughput"] = json.loads(thr.read_text())["results"].get("table5")
    return out


def _old_field(row: dict, key: str):
    # ppo.json's SB3 rows have no 100-episode final eval: their last 20-episode eval stands in
    if key == "final_greedy_success" and key not in row:
        return row.get("final_eval")
    return row.get(key)


def partial_run(side: str, seed: int, run_dir: Path) -> dict:
    """A trial of ours cut before its budget (the process killed; its run directory kept): judged
    on the evaluations it wrote, with no final eval and no throughput (its clock includes evals)."""
    from shieldkit.agents.metrics import read_jsonl

    evals = [{"env_steps": r["env_steps"], "episodes": r["episode"], "success_rate": r["success_rate"],
              "mean_length": r["mean_length"]} for r in read_jsonl(Path(run_dir) / "evals.jsonl")]
    rows = read_jsonl(Path(run_dir) / "metrics.jsonl")
    return {"side": side, "seed": seed, "partial": True, "cut_at_env_steps": rows[-1]["env_steps"] if rows else 0,
            "episodes": rows[-1]["episode"] if rows else 0, **_judge(evals), "evals": evals,
            "final_greedy_success": None, "steps_per_cpu_s": None, "steps_per_wall_s": None}


def merge_only(partials=()) -> dict:
    """Re-summarize the written runs, add ``partials`` ((side, seed, run_dir) of cut trials) and
    the reused PPO figures when the run has none."""
    import json

    doc = json.loads((RESULTS_DIR / f"{NAME}.json").read_text())["results"]
    runs = [r for r in doc["runs"] if not r.get("partial")]
    runs += [partial_run(side, int(seed), Path(d)) for side, seed, d in partials]
    runs.sort(key=lambda x: (x["side"], x["seed"]))
    payload = {**doc, **summarize(runs), "runs": runs}
    if not any(r["side"] in SIDES["ppo"] and "skipped" not in r for r in runs):
        payload["ppo_reused"] = reused_ppo()
    write_result(NAME, payload)
    plot(runs, RESULTS_DIR / f"{NAME}.png")
    return payload


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", nargs="+", choices=tuple(SIDES), default=list(SIDES))
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    ap.add_argument("--dqn-steps", type=int, default=50_000, help="env steps per DQN trial (RL-Zoo: 5e4)")
    ap.add_argument("--ppo-steps", type=int, default=100_000, help="env steps per PPO trial (RL-Zoo: 1e5)")
    ap.add_argument("--workers", type=int, default=2, help="trials in parallel processes")
    ap.add_argument("--start-deadline", default=None, help="local HH:MM after which no trial starts")
    ap.add_argument("--quick", action="store_true", help="smoke run: 1 seed, 3000 / 4096 steps, _quick files")
    ap.add_argument("--merge-only", action="store_true", help="re-summarize the written result (no training)")
    ap.add_argument("--partial", nargs=3, action="append", default=[], metavar=("SIDE", "SEED", "RUN_DIR"),
                    help="with --merge-only: add a cut trial of ours from its run directory")
    args = ap.parse_args(argv)
    if args.merge_only:
        return merge_only(args.partial)
    if args.quick:
        args.seeds, args.dqn_steps, args.ppo_steps = args.seeds[:1], 3000, 4096
    deadline = None
    if args.start_deadline:
        h, m = (int(x) for x in args.start_deadline.split(":"))
        deadline = dt.datetime.now().replace(hour=h, minute=m, second=0, microsecond=0).timestamp()
    name = NAME + ("_quick" if args.quick else "")
    jobs = [(side, seed, args.dqn_steps if pair == "dqn" else args.ppo_steps)
            for pair in args.pairs for seed in args.seeds for side in SIDES[pair]]
    meta = {"seeds": args.seeds, "pairs": args.pairs, "dqn_steps": args.dqn_steps, "ppo_steps": args.ppo_steps,
            "workers": args.workers, "start_deadline": args.start_deadline,
            "load_avg_start": os.getloadavg(), "protocol": __doc__}
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    runs: list[dict] = []
    with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
        futs = [pool.submit(trial, *j, deadline) for j in jobs]
        for f in as_completed(futs):
            r = f.result()
            runs.append(r)
            brief = {k: r.get(k) for k in ("side", "seed", "skipped", "first_100_env_steps",
                                           "convergence_env_steps", "final_greedy_success",
                                           "steps_per_cpu_s", "wall_s")}
            print(brief, flush=True)
            runs.sort(key=lambda x: (x["side"], x["seed"]))
            write_result(name, {**meta, **summarize(runs), "runs": runs, "load_avg_now": os.getloadavg(),
                                "figure": f"{name}.png"})
            plot(runs, RESULTS_DIR / f"{name}.png")
    return summarize(runs)


if __name__ == "__main__":
    main()

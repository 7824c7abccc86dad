"""P1 / P1b: training env steps/s against Stable-Baselines3 DQN, side by side in one run.

Run: ``.venv/bin/python -m bench.bench_train [--steps 20000] [--repeats 3] [--quick]``.
Writes ``bench/results/train.json``.

P1 — one env, 256-256 MLP, batch 128, one gradient step per env step, learning_starts 500,
torch on 1 thread for every side, evaluation and checkpoints off (SB3's ``learn`` has
neither); the trials of all sides are interleaved so they see the same machine load:

* ``sb3_dqn``: SB3 DQN with the same settings (:func:`bench.peers.sb3_dqn_matched`);
* ``dqn``: our plain DQN preset through ``shieldkit.agents.train.train`` (unshielded);
* ``hybrid_d3qn``: the shielded hybrid D3QN (dueling, double, IT2 teacher, shield on the
  real discrete artifact) through the same ``train``.

Compute limit: the FLOPs of one env step (the acting forward pass plus one gradient step:
online forward + backward ≈ 3 forwards of the batch, the target forward, and for double
DQN the online forward of the next states) over the machine's 1-thread matmul GFLOP/s
(128×256 @ 256×256, measured next to every trial).

P1b — the training loop has no vector-env mode, so the scaling curve is measured on a
loop composed here from the shipped parts: ``gymnasium`` ``SyncVectorEnv`` with N envs,
the IT2 teacher and ε-greedy proposals on the batch, ``ShieldFilter.filter_batch``,
``shape_batch``, ``ValueAgent.update`` N times per vector step (gradient steps per env step
kept at 1) — against SB3 DQN with the same N envs (``gradient_steps=-1``: N per step).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

DEFAULT_ARTIFACT = Path("/work/shared_art/cartpole/discrete")
LEARNING_STARTS = 500


# ------------------------------------------------------------------ compute limit
def matmul_gflops(seconds: float = 0.5) -> float:
    """1-thread float32 GFLOP/s of a 128×256 @ 256×256 matmul (median of 5 timed blocks)."""
    import torch

    a, b = torch.randn(128, 256), torch.randn(256, 256)
    out = torch.empty(128, 256)
    flops = 2 * 128 * 256 * 256
    n = 50
    t = time.perf_counter()
    while time.perf_counter() - t < seconds / 5:
        for _ in range(n):
            torch.mm(a, b, out=out)
    reps = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n):
            torch.mm(a, b, out=out)
        reps.append(n * flops / (time.perf_counter() - t) / 1e9)
    return statistics.median(reps)


def forward_flops(net) -> int:
    """FLOPs of one sample's forward pass: 2·in·out per Linear layer."""
    from torch import nn

    return sum(2 * m.in_features * m.out_features for m in net.modules() if isinstance(m, nn.Linear))


def step_flops(kind: str, double: bool, batch: int = 128) -> int:
    """FLOPs of one env step with one gradient step (acting forward + update)."""
    from shieldkit.agents.networks import build_network, default_spec

    f = forward_flops(build_network(default_spec(kind, 4, 2, (256, 256), 128)))
    return f * (1 + batch * (3 + 1 + int(double)))


# ------------------------------------------------------------------ trials
def sb3_trial(steps: int, seed: int, n_envs: int = 1) -> float:
    from bench.peers import sb3_dqn_matched

    model = sb3_dqn_matched(seed, n_envs=n_envs, learning_starts=LEARNING_STARTS)
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    return model.num_timesteps / (time.perf_counter() - t)


def ours_trial(method: str, steps: int, seed: int, artifact) -> tuple[float, dict]:
    from shieldkit.agents.train import TrainConfig, train

    cfg = TrainConfig.model_validate({
        "max_env_steps": steps, "shield": artifact is not None, "checkpoint_every": 10**9,
        "checkpoint_buffer": False, "threads": 1,
        "agent": {"learning_starts": LEARNING_STARTS, "batch_size": 128, "train_freq": 1,
                  "gradient_steps": 1, "hidden": [256, 256]},
        "eval": {"every_until": 0, "every": 10**9, "final_episodes": 1}})
    with tempfile.TemporaryDirectory() as tmp:
        res = train(method, artifact=artifact, cfg=cfg, episodes=10**6, seed=seed,
                    out=Path(tmp) / "run", resume=False, progress=False)
    s = res.summary
    return s["env_steps"] / s["wall_s"], {"env_steps": s["env_steps"],
                                          "intervention_rate": s["intervention_rate"],
                                          "train_terminations": s["train_terminations"]}


def vector_trial(n_envs: int, steps: int, seed: int, art) -> float:
    """Shielded hybrid loop on N vector envs, N gradient steps per vector step (module doc)."""
    import gymnasium as gym

    from shieldkit.agents.config import TrainConfig, resolve
    from shieldkit.agents.shaping import shape_batch
    from shieldkit.agents.value import ValueAgent
    from shieldkit.safety.shield import ShieldFilter
    from shieldkit.synthesis.teacher import FuzzyTeacher

    cfg = resolve("hybrid-d3qn", TrainConfig())
    agent = ValueAgent(cfg.agent, 4, 2, seed)
    shield, teacher = ShieldFilter(art), FuzzyTeacher()
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(n_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    rng = np.random.default_rng(seed)
    obs, _ = envs.reset(seed=seed)
    done = np.zeros(n_envs, bool)
    t_ep = np.zeros(n_envs, np.int64)
    n = 0
    t0 = time.perf_counter()
    while n < steps:
        # fixed α = 0.7, ε = 0.1: the single-env run's mix in its first 20k steps
        u = rng.random(n_envs)
        prop = np.where(u < 0.7, teacher.act(obs), np.where(u < 0.8, rng.integers(0, 2, n_envs),
                                                              agent.act_batch(obs)))
        ex, _ = shield.filter_batch(obs, prop, reset=done)
        nobs, r, term, trunc, info = envs.step(ex)
        done = term | trunc
        t_ep += 1
        real_next = nobs.copy()
        if done.any():
            real_next[done] = np.stack(info["final_obs"][done])
        rs = shape_batch(cfg.shaping, obs, real_next, r, term, trunc, t_ep)
        for i in range(n_envs):
            agent.buffer.add(obs[i], int(ex[i]), float(rs[i]), real_next[i], bool(term[i]), 0)
        t_ep[done] = 0
        n += n_envs
        if n >= LEARNING_STARTS:
            for _ in range(n_envs):
                agent.update()
        obs = nobs
    envs.close()
    return n / (time.perf_counter() - t0)


# ------------------------------------------------------------------ main
def _med(xs):
    return statistics.median(xs) if xs else None


def p1(steps: int, repeats: int, artifact) -> dict:
    from shieldkit.safety.artifact import read_artifact

    art = read_artifact(artifact)
    runs = {"sb3_dqn": [], "dqn": [], "hybrid_d3qn": []}
    gflops, extra = [], {}
    for rep in range(repeats):
        seed = 42 + rep
        gflops.append(matmul_gflops())
        runs["sb3_dqn"].append(sb3_trial(steps, seed))
        runs["dqn"].append(ours_trial("dqn", steps, seed, None)[0])
        sps, extra = ours_trial("hybrid-d3qn", steps, seed, art)
        runs["hybrid_d3qn"].append(sps)
        gflops.append(matmul_gflops())
        print(f"  P1 rep {rep}: " + ", ".join(f"{k} {v[-1]:.0f}" for k, v in runs.items())
              + f" steps/s; matmul {gflops[-1]:.1f} GFLOP/s; load {os.getloadavg()[0]:.1f}", flush=True)
    g = _med(gflops)
    flops = {"sb3_dqn": step_flops("q", False), "dqn": step_flops("q", False),
             "hybrid_d3qn": step_flops("dueling", True)}
    med = {k: _med(v) for k, v in runs.items()}
    limit = {k: g * 1e9 / flops[k] for k in runs}
    return {
        "steps_per_trial": steps, "repeats": repeats, "torch_threads": 1,
        "learning_starts": LEARNING_STARTS, "artifact": str(artifact),
        "steps_per_s_median": med, "steps_per_s_all": runs,
        "ratio_dqn_over_sb3": med["dqn"] / med["sb3_dqn"],
        "ratio_hybrid_over_sb3": med["hybrid_d3qn"] / med["sb3_dqn"],
        "matmul_gflops_1thread": g, "matmul_gflops_all": gflops, "step_mflop": {k: v / 1e6 for k, v in flops.items()},
        "compute_limit_steps_per_s": limit,
        "fraction_of_compute_limit": {k: med[k] / limit[k] for k in runs},
        "hybrid_last_trial": extra,
        "targets": {"a_dqn_over_sb3": 2.0, "b_hybrid_over_sb3": 1.5},
        "met": {"a": med["dqn"] / med["sb3_dqn"] >= 2.0, "b": med["hybrid_d3qn"] / med["sb3_dqn"] >= 1.5},
    }


def p1b(steps: int, repeats: int, artifact, ns=(1, 2, 4, 8)) -> dict:
    from shieldkit.safety.artifact import read_artifact

    art = read_artifact(artifact)
    ours = {n: [] for n in ns}
    sb3 = {n: [] for n in ns}
    for rep in range(repeats):
        for n in ns:
            ours[n].append(vector_trial(n, steps, 42 + rep, art))
            sb3[n].append(sb3_trial(steps, 42 + rep, n_envs=n))
            print(f"  P1b rep {rep} N={n}: ours {ours[n][-1]:.0f}, sb3 {sb3[n][-1]:.0f} steps/s", flush=True)
    mo, ms = {n: _med(v) for n, v in ours.items()}, {n: _med(v) for n, v in sb3.items()}
    return {"steps_per_trial": steps, "repeats": repeats, "gradient_steps_per_env_step": 1,
            "loop": "bench-composed vector loop (agents.train has no vector-env mode)",
            "ours_steps_per_s": mo, "sb3_steps_per_s": ms,
            "ratio_ours_over_sb3": {n: mo[n] / ms[n] for n in ns},
            "ours_scaling_vs_1_env": {n: mo[n] / mo[ns[0]] for n in ns},
            "sb3_scaling_vs_1_env": {n: ms[n] / ms[ns[0]] for n in ns},
            "ours_all": ours, "sb3_all": sb3}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000, help="env steps per P1 trial")
    ap.add_argument("--repeats", type=int, default=3, help="trials per side (medians)")
    ap.add_argument("--vec-steps", type=int, default=8_000, help="env steps per P1b trial")
    ap.add_argument("--vec-repeats", type=int, default=1)
    ap.add_argument("--artifact", type=Path, default=DEFAULT_ARTIFACT)
    ap.add_argument("--quick", action="store_true", help="smoke run: 1500 steps, 1 repeat")
    ap.add_argument("--skip-p1b", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.repeats, args.vec_steps, args.vec_repeats = 1500, 1, 1000, 1
    import torch

    torch.set_num_threads(1)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    payload = {"load_avg_start": load0, "p1": p1(args.steps, args.repeats, args.artifact)}
    if not args.skip_p1b:
        payload["p1b"] = p1b(args.vec_steps, args.vec_repeats, args.artifact)
    payload.update(load_avg_end=os.getloadavg(), seconds=time.perf_counter() - t0, quick=args.quick)
    from bench.common import write_result

    print(write_result("train_quick" if args.quick else "train", payload))
    r = payload["p1"]
    print(f"P1: sb3 {r['steps_per_s_median']['sb3_dqn']:.0f}, dqn {r['steps_per_s_median']['dqn']:.0f} "
          f"({r['ratio_dqn_over_sb3']:.2f}x), hybrid {r['steps_per_s_median']['hybrid_d3qn']:.0f} "
          f"({r['ratio_hybrid_over_sb3']:.2f}x) steps/s; compute-limit fractions "
          + ", ".join(f"{k} {v:.1%}" for k, v in r["fraction_of_compute_limit"].items()))
    return payload


if __name__ == "__main__":
    main()

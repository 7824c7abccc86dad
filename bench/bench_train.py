"""P1 / P1b: training env steps/s against Stable-Baselines3 DQN, side by side in one run.

Run: ``.venv/bin/python -m bench.bench_train [--steps 20000] [--repeats 3] [--quick]``.
Writes ``bench/results/p1.json`` (``--name`` to change).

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

from bench.common import DEFAULT_ARTIFACT

LEARNING_STARTS = 500


# ------------------------------------------------------------------ compute limit
def matmul_gflops(seconds: float = 0.5) -> tuple[float, float]:
    """1-thread float32 GFLOP/s of a 128×256 @ 256×256 matmul, by wall clock and by process
    CPU time (medians of 5 timed blocks; on a loaded machine the CPU-time figure is what
    one core does while this process runs)."""
    import torch

    a, b = torch.randn(128, 256), torch.randn(256, 256)
    out = torch.empty(128, 256)
    flops = 2 * 128 * 256 * 256
    n = 50
    t = time.perf_counter()
    while time.perf_counter() - t < seconds / 5:
        for _ in range(n):
            torch.mm(a, b, out=out)
    wall, cpu = [], []
    for _ in range(5):
        t, c = time.perf_counter(), time.process_time()
        for _ in range(n):
            torch.mm(a, b, out=out)
        wall.append(n * flops / (time.perf_counter() - t) / 1e9)
        cpu.append(n * flops / max(time.process_time() - c, 1e-9) / 1e9)
    return statistics.median(wall), statistics.median(cpu)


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
class _Clock:
    """Wall and process-CPU seconds of a block (CPU time is robust to other processes' load)."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c


def sb3_trial(steps: int, seed: int, n_envs: int = 1) -> tuple[float, float]:
    """(wall, CPU) env steps/s of SB3 DQN's ``learn``."""
    import warnings

    from bench.peers import sb3_dqn_matched

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # target update per vector step: intended
        model = sb3_dqn_matched(seed, n_envs=n_envs, learning_starts=LEARNING_STARTS)
        with _Clock() as clk:
            model.learn(total_timesteps=steps)
    return model.num_timesteps / clk.wall, model.num_timesteps / clk.cpu


def ours_trial(method: str, steps: int, seed: int, artifact) -> tuple[float, float, dict]:
    """(wall, CPU) env steps/s of ``train`` (wall: its own loop clock) and run facts."""
    from shieldkit.agents.train import TrainConfig, train

    cfg = TrainConfig.model_validate({
        "max_env_steps": steps, "shield": artifact is not None, "checkpoint_every": 10**9,
        "checkpoint_buffer": False, "threads": 1,
        "agent": {"learning_starts": LEARNING_STARTS, "batch_size": 128, "train_freq": 1,
                  "gradient_steps": 1, "hidden": [256, 256]},
        "eval": {"every_until": 0, "every": 10**9, "final_episodes": 1}})
    with tempfile.TemporaryDirectory() as tmp, _Clock() as clk:
        res = train(method, artifact=artifact, cfg=cfg, episodes=10**6, seed=seed,
                    out=Path(tmp) / "run", resume=False, progress=False)
    s = res.summary
    return s["env_steps"] / s["wall_s"], s["env_steps"] / clk.cpu, {"env_steps": s["env_steps"],
                                          "intervention_rate": s["intervention_rate"],
                                          "train_terminations": s["train_terminations"]}


def vector_trial(n_envs: int, steps: int, seed: int, art) -> tuple[float, float]:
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
    clk = _Clock().__enter__()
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
    clk.__exit__()
    envs.close()
    return n / clk.wall, n / clk.cpu


# ------------------------------------------------------------------ one gradient step
def _filled_agent(method: str, seed: int = 0):
    """Our agent on P1's settings with 5000 N(0, 1) transitions (a third of them teacher's)."""
    from shieldkit.agents.config import AgentConfig, LossConfig, TrainConfig, resolve
    from shieldkit.agents.value import ValueAgent

    cfg = resolve(method, TrainConfig(agent=AgentConfig(batch_size=128, hidden=(256, 256)))).agent
    agent = ValueAgent(cfg, 4, 2, seed, LossConfig() if method == "hybrid-d3qn" else LossConfig(teacher_margin=0.0))
    rng = np.random.default_rng(seed)
    for i in range(5000):
        agent.buffer.add(rng.normal(size=4), i % 2, 1.0, rng.normal(size=4), i % 17 == 0, i % 3)
    return agent


def _cpu_ms(fn, n: int, blocks: int = 5) -> float:
    """Median CPU ms per call of ``fn`` over ``blocks`` blocks of ``n`` calls (after a warm-up)."""
    for _ in range(max(n // 5, 10)):
        fn()
    out = []
    for _ in range(blocks):
        c = time.process_time()
        for _ in range(n):
            fn()
        out.append((time.process_time() - c) / n * 1e3)
    return statistics.median(out)


def gradient_step_ms(n: int = 200, repeats: int = 3) -> dict:
    """CPU ms of one gradient step (batch 128, 256-256), the sides interleaved: our
    ``ValueAgent.update`` (dqn, hybrid-d3qn with the teacher margin) and SB3's
    ``DQN.train(gradient_steps=1)`` on the same network, batch and replay contents' shape."""
    import warnings

    from bench.peers import sb3_dqn_matched

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        sb3 = sb3_dqn_matched(0, learning_starts=100)
        sb3.learn(total_timesteps=1000)
    dqn, hybrid = _filled_agent("dqn"), _filled_agent("hybrid-d3qn")
    runs = {"sb3_dqn": [], "dqn": [], "hybrid_d3qn": []}
    for _ in range(repeats):
        runs["sb3_dqn"].append(_cpu_ms(lambda: sb3.train(gradient_steps=1, batch_size=128), n))
        runs["dqn"].append(_cpu_ms(dqn.update, n))
        runs["hybrid_d3qn"].append(_cpu_ms(hybrid.update, n))
    med = {k: _med(v) for k, v in runs.items()}
    return {"cpu_ms_median": med, "cpu_ms_all": runs, "calls_per_block": n,
            "ratio_sb3_over_ours": {k: med["sb3_dqn"] / med[k] for k in ("dqn", "hybrid_d3qn")},
            "load_avg": os.getloadavg()}


# ------------------------------------------------------------------ main
def _warm_up() -> None:
    """Import-time costs out of the first timed trial (fused AdamW pulls in torch._dynamo)."""
    from shieldkit.agents.config import TrainConfig, resolve
    from shieldkit.agents.value import ValueAgent

    ValueAgent(resolve("dqn", TrainConfig()).agent, 4, 2, 0)
    import stable_baselines3  # noqa: F401


def _med(xs):
    return statistics.median(xs) if xs else None


def _summary(runs: dict) -> dict:
    """Medians of (wall, CPU) steps/s per side."""
    return {clock: {k: _med([r[i] for r in v]) for k, v in runs.items()}
            for i, clock in enumerate(("wall", "cpu"))}


def p1(steps: int, repeats: int, artifact, on_rep=None) -> dict:
    """P1 trials, interleaved; ``on_rep(partial_result)`` after every repeat (a run cut short
    keeps the repeats it finished)."""
    from shieldkit.safety.artifact import read_artifact

    art = read_artifact(artifact)
    runs = {"sb3_dqn": [], "dqn": [], "hybrid_d3qn": []}
    gflops, extra = [], {}
    for rep in range(repeats):  # interleaved: every side sees the same load
        seed = 42 + rep
        gflops.append(matmul_gflops())
        runs["sb3_dqn"].append(sb3_trial(steps, seed))
        runs["dqn"].append(ours_trial("dqn", steps, seed, None)[:2])
        *sps, extra = ours_trial("hybrid-d3qn", steps, seed, art)
        runs["hybrid_d3qn"].append(tuple(sps))
        gflops.append(matmul_gflops())
        print(f"  P1 rep {rep} (wall/cpu steps/s): " + ", ".join(
            f"{k} {v[-1][0]:.0f}/{v[-1][1]:.0f}" for k, v in runs.items())
            + f"; matmul {gflops[-1][0]:.0f}/{gflops[-1][1]:.0f} GFLOP/s; load {os.getloadavg()[0]:.1f}",
            flush=True)
        if on_rep is not None:
            on_rep(_p1_result(runs, gflops, extra, steps, rep + 1, artifact))
    return _p1_result(runs, gflops, extra, steps, repeats, artifact)


def _p1_result(runs, gflops, extra, steps, repeats, artifact) -> dict:
    med = _summary(runs)
    g = {"wall": _med([x[0] for x in gflops]), "cpu": _med([x[1] for x in gflops])}
    flops = {"sb3_dqn": step_flops("q", False), "dqn": step_flops("q", False),
             "hybrid_d3qn": step_flops("dueling", True)}
    limit = {clock: {k: g[clock] * 1e9 / flops[k] for k in runs} for clock in g}
    ratio = {clock: {"dqn_over_sb3": m["dqn"] / m["sb3_dqn"], "hybrid_over_sb3": m["hybrid_d3qn"] / m["sb3_dqn"]}
             for clock, m in med.items()}
    return {
        "steps_per_trial": steps, "repeats": repeats, "torch_threads": 1,
        "learning_starts": LEARNING_STARTS, "artifact": str(artifact), "eval_during_training": False,
        "steps_per_s_median": med, "steps_per_s_all_wall_cpu": runs, "ratios": ratio,
        "matmul_gflops_1thread": g, "matmul_gflops_all_wall_cpu": gflops,
        "step_mflop": {k: v / 1e6 for k, v in flops.items()},
        "compute_limit_steps_per_s": limit,
        "fraction_of_compute_limit": {c: {k: med[c][k] / limit[c][k] for k in runs} for c in g},
        "hybrid_last_trial": extra,
        "targets": {"a_dqn_over_sb3": 2.0, "b_hybrid_over_sb3": 1.5},
        "met_wall": {"a": ratio["wall"]["dqn_over_sb3"] >= 2.0, "b": ratio["wall"]["hybrid_over_sb3"] >= 1.5},
        "met_cpu": {"a": ratio["cpu"]["dqn_over_sb3"] >= 2.0, "b": ratio["cpu"]["hybrid_over_sb3"] >= 1.5},
        "cpu_ms_per_env_step": {k: 1e3 / v for k, v in med["cpu"].items()},
    }


def p1b(steps: int, repeats: int, artifact, ns=(1, 2, 4, 8)) -> dict:
    from shieldkit.safety.artifact import read_artifact

    art = read_artifact(artifact)
    runs = {f"ours_{n}": [] for n in ns} | {f"sb3_{n}": [] for n in ns}
    for rep in range(repeats):
        for n in ns:
            runs[f"ours_{n}"].append(vector_trial(n, steps, 42 + rep, art))
            runs[f"sb3_{n}"].append(sb3_trial(steps, 42 + rep, n_envs=n))
            print(f"  P1b rep {rep} N={n} (wall/cpu): ours {runs[f'ours_{n}'][-1][0]:.0f}/"
                  f"{runs[f'ours_{n}'][-1][1]:.0f}, sb3 {runs[f'sb3_{n}'][-1][0]:.0f}/"
                  f"{runs[f'sb3_{n}'][-1][1]:.0f} steps/s", flush=True)
    med = _summary(runs)
    out = {"steps_per_trial": steps, "repeats": repeats, "gradient_steps_per_env_step": 1,
           "loop": "bench-composed vector loop (agents.train has no vector-env mode)",
           "steps_per_s_median": med, "steps_per_s_all_wall_cpu": runs}
    for c, m in med.items():
        out[f"ratio_ours_over_sb3_{c}"] = {n: m[f"ours_{n}"] / m[f"sb3_{n}"] for n in ns}
        out[f"ours_scaling_vs_1_env_{c}"] = {n: m[f"ours_{n}"] / m[f"ours_{ns[0]}"] for n in ns}
        out[f"sb3_scaling_vs_1_env_{c}"] = {n: m[f"sb3_{n}"] / m[f"sb3_{ns[0]}"] for n in ns}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000, help="env steps per P1 trial")
    ap.add_argument("--repeats", type=int, default=3, help="trials per side (medians)")
    ap.add_argument("--vec-steps", type=int, default=8_000, help="env steps per P1b trial")
    ap.add_argument("--vec-repeats", type=int, default=1)
    ap.add_argument("--artifact", type=Path, default=DEFAULT_ARTIFACT)
    ap.add_argument("--quick", action="store_true", help="smoke run: 1500 steps, 1 repeat")
    ap.add_argument("--skip-p1b", action="store_true")
    ap.add_argument("--name", default="p1", help="result file stem under bench/results/")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.repeats, args.vec_steps, args.vec_repeats = 1500, 1, 1000, 1
    import torch

    torch.set_num_threads(1)
    _warm_up()
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    from bench.common import ensure_artifact, write_result

    name = f"{args.name}_quick" if args.quick else args.name
    payload = {"load_avg_start": load0}
    payload["gradient_step"] = gradient_step_ms(60 if args.quick else 200, 1 if args.quick else 3)
    print("  gradient step CPU ms: " + ", ".join(
        f"{k} {v:.2f}" for k, v in payload["gradient_step"]["cpu_ms_median"].items()), flush=True)

    def partial(res):
        write_result(name, {**payload, "p1": res, "partial": "P1 repeats done so far; P1b not yet run"})
    args.artifact = ensure_artifact(args.artifact)
    payload["p1"] = p1(args.steps, args.repeats, args.artifact, on_rep=partial)
    if not args.skip_p1b:
        payload["p1b"] = p1b(args.vec_steps, args.vec_repeats, args.artifact)
    payload.update(load_avg_end=os.getloadavg(), seconds=time.perf_counter() - t0, quick=args.quick)
    print(write_result(name, payload))
    r = payload["p1"]
    for c in ("wall", "cpu"):
        m = r["steps_per_s_median"][c]
        if c == "cpu":
            print("P1 [cpu ms per env step]: " + ", ".join(f"{k} {1e3 / v:.2f}" for k, v in m.items()))
        print(f"P1 [{c}]: sb3 {m['sb3_dqn']:.0f}, dqn {m['dqn']:.0f} ({r['ratios'][c]['dqn_over_sb3']:.2f}x), "
              f"hybrid {m['hybrid_d3qn']:.0f} ({r['ratios'][c]['hybrid_over_sb3']:.2f}x) steps/s; "
              "compute-limit fractions " + ", ".join(f"{k} {v:.1%}" for k, v in r["fraction_of_compute_limit"][c].items()))
    return payload


if __name__ == "__main__":
    main()

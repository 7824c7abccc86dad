"""P2: runtime-shield cost against a D3QN-size policy forward pass and on a training-like loop.

Run: ``.venv/bin/python -m bench.bench_shield [--artifact DIR] [--quick]``.
Writes ``bench/results/shield.json``.

Measured:
- shield decision latency, one state per call (``ShieldFilter.filter``) and batched
  (``filter_batch``, per state);
- one forward pass of the D3QN-size MLP (torch, 4→256→256→(128→1, 128→2)) on one
  state, with and without the numpy→tensor conversion and the argmax a policy does;
- env steps/s of a training-like loop (``env.step`` + policy forward + replay append)
  without and with :class:`ShieldWrapper`, and the overhead in %.

The shield's cost does not depend on the table contents (one cell lookup), so without
``--artifact`` the benchmark uses a synthetic table artifact with ~10⁶ cells, the
size of a real certificate grid.  Torch runs on 1 thread (the machine has 2 shared
cores); the same thread count is used for both sides.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np


def synthetic_artifact(directory: Path, shape=(25, 25, 41, 41)) -> Path:
    """Discrete table artifact with LQR P/K and tables from the nominal model at cell centres."""
    from shieldkit.safety.artifact import pack_admissible, write_artifact
    from shieldkit.safety.grid import Grid
    from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
    from shieldkit.synthesis.plant import NOMINAL, action_to_force, linearize_upright, step

    A, B = linearize_upright()
    lq = lqr_design(A, B, SAMPLED_LOOP_Q, SAMPLED_LOOP_R)
    lo = np.array([-2.4, -3.0, -0.21, -3.0])
    grid = Grid(lo=lo, hi=-lo, shape=shape)
    cells = np.arange(grid.n_cells)
    c = grid.centers(cells)
    V = np.einsum("ni,ij,nj->n", c, lq.P, c)
    Pinv = np.linalg.inv(lq.P)
    c_n = 0.9 * min(2.4**2 / Pinv[0, 0], 0.2095**2 / Pinv[2, 2])
    vn = np.stack(
        [np.einsum("ni,ij,nj->n", x, lq.P, x)
         for x in (step(c, action_to_force(np.full(grid.n_cells, a))) for a in (0, 1))], 1)
    adm = vn <= c_n
    backup = np.where(adm.any(1), np.argmin(vn, 1), -1).astype(np.int8)
    backup[V > 2 * c_n] = -1
    arrays = {"P": lq.P, "K": lq.K, **grid.to_arrays(), "noise_bound": np.zeros(4),
              "cell_backup": backup, "cell_admissible": pack_admissible(adm),
              "cell_admissible_decrease": pack_admissible(vn < V[:, None]),
              "cell_upper_next_v": vn.astype(np.float32)}
    return write_artifact(
        directory, arrays, plant={"name": "cartpole", "parameters": NOMINAL.as_dict()},
        uncertainty={"masspole": (0.08, 0.12)},
        backup={"kind": "table", "table": "cell_backup", "action_map": {"0": -10.0, "1": 10.0}},
        action_space={"kind": "discrete", "n": 2}, c_n=c_n, c_0=c_n / 10,
        solver={"name": "python-control care", "status": "optimal"},
        certificate={"synthetic": "bench: tables from cell centres, not a certificate"},
    )


def d3qn_net(n_actions: int = 2):
    import torch
    from torch import nn

    class D3QN(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = nn.Sequential(nn.Linear(4, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU())
            self.value = nn.Sequential(nn.Linear(256, 128), nn.ReLU(), nn.Linear(128, 1))
            self.adv = nn.Sequential(nn.Linear(256, 128), nn.ReLU(), nn.Linear(128, n_actions))

        def forward(self, x):
            h = self.body(x)
            a = self.adv(h)
            return self.value(h) + a - a.mean(dim=-1, keepdim=True)

    torch.manual_seed(0)
    return D3QN().eval()


def _time_per_call(fn, n: int, repeats: int = 5) -> float:
    """Median over repeats of the mean seconds per call."""
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t) / n)
    return statistics.median(out)


def bench_latency(art, n_single: int, n_batch: int):
    import torch

    from shieldkit.safety.shield import ShieldFilter

    f = ShieldFilter(art)
    rng = np.random.default_rng(0)
    states = (rng.uniform(-1, 1, (4096, 4)) * [0.5, 0.5, 0.05, 0.5]).astype(np.float32)
    acts = rng.integers(0, 2, 4096)
    it = iter(range(10**12))

    def one():
        i = next(it) & 4095
        f.filter(states[i], int(acts[i]))

    single = _time_per_call(one, n_single)
    Xb = rng.uniform(-1, 1, (n_batch, 4)) * [0.5, 0.5, 0.05, 0.5]
    Ab = rng.integers(0, 2, n_batch)
    batch_call = _time_per_call(lambda: f.filter_batch(Xb, Ab), 20)
    net = d3qn_net()
    x1 = torch.as_tensor(states[:1])

    def fwd():
        with torch.no_grad():
            net(x1)

    def policy():
        with torch.no_grad():
            int(net(torch.as_tensor(states[next(it) & 4095]).unsqueeze(0)).argmax())

    fwd_t = _time_per_call(fwd, max(200, n_single // 10))
    pol_t = _time_per_call(policy, max(200, n_single // 10))
    xb_t = torch.as_tensor(Xb, dtype=torch.float32)

    def fwd_batch():
        with torch.no_grad():
            net(xb_t)

    fwd_b = _time_per_call(fwd_batch, 10)
    return {
        "shield_single_us": single * 1e6,
        "shield_batched_us_per_state": batch_call / n_batch * 1e6,
        "batch_size": n_batch,
        "mlp_forward_one_state_us": fwd_t * 1e6,
        "mlp_policy_one_state_us": pol_t * 1e6,
        "mlp_forward_batched_us_per_state": fwd_b / n_batch * 1e6,
        "shield_over_mlp_forward_single": single / fwd_t,
        "shield_over_mlp_forward_batched": (batch_call / n_batch) / (fwd_b / n_batch),
    }


def _loop(env, net, n_steps: int, seed: int, train: bool = False) -> tuple[float, dict]:
    """env.step + ε-greedy policy forward + replay append (+ one DQN gradient step per env
    step on a batch of 128 when ``train``); returns (steps/s, stats)."""
    import torch

    if train:
        import copy

        net = copy.deepcopy(net).train()
        target = copy.deepcopy(net).eval()
        opt = torch.optim.AdamW(net.parameters(), lr=5e-4)
        gen = np.random.default_rng(seed + 100)

    rng = np.random.default_rng(seed)
    obs_buf = np.zeros((n_steps, 4), np.float32)
    nxt_buf = np.zeros((n_steps, 4), np.float32)
    act_buf = np.zeros(n_steps, np.int64)
    rew_buf = np.zeros(n_steps, np.float32)
    done_buf = np.zeros(n_steps, np.bool_)
    obs, _ = env.reset(seed=seed)
    episodes = terminations = 0
    eps = 0.5
    t = time.perf_counter()
    for i in range(n_steps):
        with torch.no_grad():
            q = net(torch.as_tensor(obs).unsqueeze(0))
        a = int(rng.integers(2)) if rng.random() < eps else int(q.argmax())
        nobs, r, term, trunc, info = env.step(a)
        obs_buf[i], nxt_buf[i], act_buf[i], rew_buf[i], done_buf[i] = obs, nobs, a, r, term
        obs = nobs
        if train and i >= 128:
            j = gen.integers(0, i + 1, 128)
            s_b, a_b = torch.as_tensor(obs_buf[j]), torch.as_tensor(act_buf[j])
            r_b, d_b, n_b = torch.as_tensor(rew_buf[j]), torch.as_tensor(done_buf[j]), torch.as_tensor(nxt_buf[j])
            with torch.no_grad():
                y = r_b + 0.99 * (~d_b) * target(n_b).max(1).values
            q_sa = net(s_b).gather(1, a_b[:, None])[:, 0]
            loss = torch.nn.functional.smooth_l1_loss(q_sa, y)
            opt.zero_grad()
            loss.backward()
            opt.step()
        if term or trunc:
            episodes += 1
            terminations += bool(term)
            obs, _ = env.reset()
    dt = time.perf_counter() - t
    return n_steps / dt, {"episodes": episodes, "terminations": terminations}


def _env_only(env, n_steps: int) -> float:
    env.reset(seed=0)
    t = time.perf_counter()
    for i in range(n_steps):
        _, _, term, trunc, _ = env.step(i & 1)
        if term or trunc:
            env.reset()
    return (time.perf_counter() - t) / n_steps


def bench_train_loop(art, n_steps: int, repeats: int):
    """The same loop with one gradient step per env step (the P1/P2 training setting)."""
    from shieldkit.safety.wrapper import ShieldWrapper

    net = d3qn_net()
    plain, shielded = [], []
    for rep in range(repeats):
        plain.append(_loop(gym.make("CartPole-v1"), net, n_steps, seed=rep, train=True)[0])
        shielded.append(_loop(ShieldWrapper(gym.make("CartPole-v1"), art), net, n_steps, seed=rep, train=True)[0])
    p, s = statistics.median(plain), statistics.median(shielded)
    return {"steps": n_steps, "repeats": repeats, "plain_steps_per_s": p, "shielded_steps_per_s": s,
            "overhead_percent": (p / s - 1) * 100, "plain_all": plain, "shielded_all": shielded}


def bench_loop(art, n_steps: int, repeats: int):
    from shieldkit.safety.wrapper import ShieldWrapper

    net = d3qn_net()
    plain, shielded, stats = [], [], {}
    for rep in range(repeats):  # interleaved: both sides see the same machine load
        sps, st = _loop(gym.make("CartPole-v1"), net, n_steps, seed=rep)
        plain.append(sps)
        stats["plain"] = st
        env = ShieldWrapper(gym.make("CartPole-v1"), art)
        sps, st = _loop(env, net, n_steps, seed=rep)
        shielded.append(sps)
        stats["shielded"] = dict(st, intervention_rate=env.intervention_rate)
    p, s = statistics.median(plain), statistics.median(shielded)
    # the env step alone (alternating actions), to isolate the wrapper's added µs per step
    env_plain, env_shield = [], []
    for _ in range(repeats):
        env_plain.append(_env_only(gym.make("CartPole-v1"), n_steps))
        env_shield.append(_env_only(ShieldWrapper(gym.make("CartPole-v1"), art), n_steps))
    ep, es = statistics.median(env_plain), statistics.median(env_shield)
    return {
        "env_step_only_plain_us": ep * 1e6,
        "env_step_only_shielded_us": es * 1e6,
        "wrapper_added_us_per_step": (es - ep) * 1e6,
        # the isolated wrapper cost as a share of the plain loop step (the loop's own
        # comparison also differs in episode structure: the unshielded agent resets every
        # ~20 steps, the shielded one runs 500-step episodes)
        "overhead_from_isolated_wrapper_cost_percent": (es - ep) * p * 100,
        "loop_added_us_per_step": (1 / s - 1 / p) * 1e6,
        "steps": n_steps,
        "repeats": repeats,
        "plain_steps_per_s": p,
        "shielded_steps_per_s": s,
        "overhead_percent": (p / s - 1) * 100,
        "plain_all": plain,
        "shielded_all": shielded,
        "last_run_stats": stats,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifact", type=Path, default=None, help="artifact directory (default: synthetic)")
    ap.add_argument("--quick", action="store_true", help="fewer iterations (smoke run)")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from shieldkit.safety.artifact import read_artifact

    with tempfile.TemporaryDirectory() as tmp:
        path = args.artifact or synthetic_artifact(Path(tmp) / "art")
        art = read_artifact(path)
        lat = bench_latency(art, n_single=2000 if args.quick else 20000, n_batch=1024)
        loop = bench_loop(art, n_steps=2000 if args.quick else 20000, repeats=2 if args.quick else 7)
        train = bench_train_loop(art, n_steps=300 if args.quick else 2000, repeats=1 if args.quick else 3)
    payload = {
        "artifact": str(args.artifact) if args.artifact else "synthetic",
        "cells": art.grid.n_cells,
        "torch_threads": torch.get_num_threads(),
        "latency": lat,
        "training_loop": loop,
        "training_loop_with_updates": train,
        "targets": {"P2_overhead_percent_max": 10.0, "P2_decision_le_forward": True},
        "met": {
            "overhead_no_updates": loop["overhead_percent"] <= 10.0,
            "overhead_with_updates": train["overhead_percent"] <= 10.0,
            "decision_le_forward": lat["shield_single_us"] <= lat["mlp_forward_one_state_us"],
        },
    }
    try:
        from bench.common import write_result

        out = write_result("shield_quick" if args.quick else "shield", {**payload, "quick": args.quick})
    except ImportError:  # pragma: no cover
        import json

        out = Path(__file__).resolve().parent / "results" / "shield.json"
        out.write_text(json.dumps(payload, indent=2))
    print(f"shield single {lat['shield_single_us']:.2f} us, batched {lat['shield_batched_us_per_state']:.3f} us/state; "
          f"MLP forward {lat['mlp_forward_one_state_us']:.1f} us (policy {lat['mlp_policy_one_state_us']:.1f} us)")
    print(f"loop: plain {loop['plain_steps_per_s']:.0f} steps/s, shielded {loop['shielded_steps_per_s']:.0f} "
          f"steps/s, overhead {loop['overhead_percent']:.1f} %")
    print(f"env step alone: plain {loop['env_step_only_plain_us']:.1f} us, shielded "
          f"{loop['env_step_only_shielded_us']:.1f} us (+{loop['wrapper_added_us_per_step']:.1f} us)")
    print(f"with one gradient step per env step: plain {train['plain_steps_per_s']:.0f} steps/s, shielded "
          f"{train['shielded_steps_per_s']:.0f} steps/s, overhead {train['overhead_percent']:.1f} %")
    print(f"wrote {out}")
    return payload


if __name__ == "__main__":
    main()

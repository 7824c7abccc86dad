"""Print the README's performance table (P1, P1b, P5, P5b, P6, P7) from ``bench/results/*.json``.

Run: ``.venv/bin/python -m bench.readme_table``  (markdown on stdout; nothing is measured here,
every figure is read from the latest result files, with the machine and load they came from).
"""

from __future__ import annotations

import json

from bench.common import RESULTS_DIR


def _load(name: str) -> dict | None:
    p = RESULTS_DIR / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _f(v, fmt="{:.0f}") -> str:
    if v is None:
        return "–"
    if isinstance(v, str):
        return v
    return fmt.format(v)


def _p1(doc) -> list[str]:
    """Status by the CPU-time ratio: on a shared machine the wall clock of trials run one after
    another sees different loads, the CPU time of each trial does not."""
    r = doc["results"]["p1"]
    w, c = r["steps_per_s_median"]["wall"], r["steps_per_s_median"]["cpu"]
    fr = r["fraction_of_compute_limit"]["cpu"]
    rw, rc = r["ratios"]["wall"], r["ratios"]["cpu"]
    n = f"{r['steps_per_trial']} steps × {r['repeats']} trials, medians, torch 1 thread"
    return [
        f"| P1 (a) | our DQN {_f(w['dqn'])} vs SB3 DQN {_f(w['sb3_dqn'])} env steps/s wall "
        f"({_f(c['dqn'])} vs {_f(c['sb3_dqn'])} per CPU-s); {n} | ≥ 2× | {rw['dqn_over_sb3']:.2f}× wall, "
        f"{rc['dqn_over_sb3']:.2f}× CPU; {fr['dqn']:.0%} of compute limit (SB3 {fr['sb3_dqn']:.0%}) | "
        f"{'met' if rc['dqn_over_sb3'] >= 2 else 'missed'} (CPU-s) |",
        f"| P1 (b) | shielded hybrid D3QN {_f(w['hybrid_d3qn'])} vs SB3 DQN {_f(w['sb3_dqn'])} wall "
        f"({_f(c['hybrid_d3qn'])} vs {_f(c['sb3_dqn'])} per CPU-s); step {r['step_mflop']['hybrid_d3qn']:.0f} vs "
        f"{r['step_mflop']['sb3_dqn']:.0f} MFLOP | ≥ 1.5× | {rw['hybrid_over_sb3']:.2f}× wall, "
        f"{rc['hybrid_over_sb3']:.2f}× CPU; {fr['hybrid_d3qn']:.0%} of compute limit | "
        f"{'met' if rc['hybrid_over_sb3'] >= 1.5 else 'missed'} (CPU-s) |",
    ]


def _p1b(doc) -> list[str]:
    r = doc["results"].get("p1b")
    if not r:
        return []
    m = r["steps_per_s_median"]["wall"]
    ns = [k.split("_")[1] for k in m if k.startswith("ours_")]
    curve = ", ".join(f"{n}: {_f(m['ours_' + n])}/{_f(m['sb3_' + n])}" for n in ns)
    return [f"| P1b | vector envs N: ours/SB3 env steps/s wall ({curve}); {r['loop']}; "
            f"{r['steps_per_trial']} steps per trial | curve 1/2/4/8 | ratio at 8: "
            f"{r['ratio_ours_over_sb3_wall'].get('8', 0):.2f}× | reported |"]


def _p5(doc) -> list[str]:
    r = doc["results"]
    rows = [x for x in r["rows"] if "error" not in x]
    per = "; ".join(f"{x['n_cells']:.2g} cells {x['workers']}w: {x['cells_per_s_cells_phase']:.3g}/s "
                    f"({x['cells_per_cpu_s']:.3g}/CPU-s), RSS {x['peak_rss_MB_self']:.0f} MB" for x in rows)
    sp = r["speedup_2_over_1_worker"]
    ray = next((v for k, v in sp.items() if k.startswith("ray")), {})
    best = r["best_cells_per_s_2_workers_cells_phase"]
    # three sub-targets, each stated: throughput, flat RSS (within 2x from the smallest to the
    # largest grid), and the best 2-worker speedup
    rss = [x["peak_rss_MB_self"] for x in rows]
    flat = bool(rss) and max(rss) <= 2 * min(rss)
    speed = max((v["cells_phase"] for v in sp.values()), default=0.0)  # the best backend and grid
    parts = [("≥ 10⁶ points/s", bool(r["met"]["throughput_1e6_per_s"])), ("RSS flat", flat),
             ("≥ 1.8× on 2 workers", speed >= 1.8)]
    status = "met" if all(ok for _, ok in parts) else "partly met: " + ", ".join(
        f"{name} {'met' if ok else 'missed'}" for name, ok in parts)
    return [f"| P5 | certify with the GP band: {per}; 2-worker speedups "
            + ", ".join(f"{k} {v['cells_phase']:.2f}×" for k, v in sp.items())
            + f" | ≥ 10⁶ points/s; RSS flat; Ray ≥ 1.8× | best {_f(best, '{:.3g}')}/s; Ray "
            f"{ray.get('cells_phase', 0):.2f}×; RSS {min(rss, default=0):.0f}–{max(rss, default=0):.0f} MB | {status} |"]


def _p5b_p7(doc) -> list[str]:
    r = doc["results"]
    out = []
    for key, label, target, what in (("p5b", "P5b", 30, "discrete certificate, default config, end to end"),
                                     ("p5b_all", "P5b (whole)", 30, "the whole default `shieldkit synthesize` "
                                      "(plans + continuous certificate)"),
                                     ("p5b_1e6", "P5b (10⁶)", 300, "the same at 32⁴ = 1.05·10⁶ cells"),
                                     ("p7", "P7", 600, "`make run` after set-up")):
        x = r.get(key)
        if not x:
            continue
        ok = x["returncode"] == 0 and x["wall_s"] <= target
        out.append(f"| {label} | {what}: {x['wall_s']:.0f} s wall, "
                   f"{x['cpu_s']:.0f} CPU-s, load {x['load_avg_before'][0]:.1f}, exit {x['returncode']} | "
                   f"≤ {target} s | {x['wall_s']:.0f} s | {'met' if ok else 'missed'} |")
    return out


def _p6(doc) -> list[str]:
    r = doc["results"]
    o = r["parts"]["ours"]
    ratio = r["env_step_ratio_peer_over_ours"]

    def peer(name):
        p = r["parts"].get(name)
        if not p:
            return f"{name}: not run"
        c = p["convergence_env_steps"]
        f = p["first_100_env_steps"]
        return (f"{name} first 100 % median {_f(f['median_all_seeds'])} steps ({f['reached']}/{f['of']} seeds), "
                f"stable {_f(c['median_all_seeds'])} ({c['reached']}/{c['of']})")
    med = o["convergence_episode"]["median_all_seeds"]
    rat = "; ".join(k + ": " + ", ".join(f"{kk} {_f(vv, '{:.1f}')}" for kk, vv in v.items())
                    for k, v in ratio.items())
    return [f"| P6 | ours: convergence episode median {_f(med)} "
            f"({o['convergence_episode']['reached']}/{o['convergence_episode']['of']} seeds), env steps "
            f"{_f(o['convergence_env_steps']['median_all_seeds'])}; {peer('sb3_dqn')}; {peer('sb3_ppo')} | "
            f"≤ 20 episodes; ≥ 3× fewer env steps | peer/ours env steps: {rat} | "
            f"{'met' if r['met']['median_convergence_episode_le_20'] else 'missed'} (episodes) |"]


def main() -> None:
    lines = ["| id | measured (ours vs peer, same run) | target | figure | status |", "|---|---|---|---|---|"]
    machine, loads = None, []
    for name, fn in (("p1", lambda d: _p1(d) + _p1b(d)), ("certify", _p5), ("pipeline", _p5b_p7), ("p6", _p6)):
        doc = _load(name)
        if doc is None:
            lines.append(f"| {name} | not measured yet | | | |")
            continue
        machine = doc["machine"]
        loads.append(f"{name} {doc['timestamp']}")
        try:
            lines += fn(doc)
        except (KeyError, TypeError, ValueError) as err:
            lines.append(f"| {name} | result file incomplete ({err!r}) | | | |")
    if machine:
        lines.append("")
        lines.append(f"Machine: {machine['platform']}, {machine['cpu_count']} CPUs, Python {machine['python']}; "
                     f"results: {', '.join(loads)}. The machine was shared with other jobs (load average in "
                     "each JSON); ratios are side by side in the same run, CPU-s figures divide by process CPU time.")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

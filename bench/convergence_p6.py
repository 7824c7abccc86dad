"""P6: convergence episode of the hybrid D3QN's greedy policy alone, 5 seeds, default artifact.

Run: ``.venv/bin/python -m bench.convergence_p6 [--episodes 30] [--seeds 42 123 456 789 999]
[--artifact DIR] [--sb3-zoo]``. Writes ``bench/results/convergence.json``.
``--study terms|recert|residual`` runs one of issue 10's leftover measurements instead
(:func:`study`; ``bench/results/baselines_issue10_<study>.json``).

Per seed: ``shieldkit.agents.train.train("hybrid-d3qn", artifact, TrainConfig())`` with the
default config (256-256 dueling, Double DQN, IT2 teacher gate, DQfD margin, shield, Eq. 14),
greedy evaluation (20 episodes, no teacher, no shield) after every episode; reported: the
DESIGN §10 convergence episode and its env steps, final greedy success over 100 episodes,
training terminations, intervention rate, env steps/s.

``--sb3-zoo`` also trains Stable-Baselines3 DQN with RL-Zoo's CartPole-v1 hyper-parameters
(unshielded, no shaping) for 50k steps, evaluating the greedy policy the same way every
1000 env steps, and reports the env steps at which the same criterion is met.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import torch

ZOO_DQN = dict(learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1000,
               gamma=0.99, target_update_interval=10, train_freq=256, gradient_steps=128,
               exploration_fraction=0.16, exploration_final_eps=0.04,
               policy_kwargs=dict(net_arch=[256, 256]))


def hybrid(seed: int, episodes: int, artifact: str, out: Path) -> dict:
    from shieldkit.agents.train import TrainConfig, train
    s = train("hybrid-d3qn", artifact, TrainConfig(), episodes, seed, out / f"hybrid_{seed}",
              resume=False, progress=False).summary
    return {k: s[k] for k in ("convergence_episode", "convergence_env_steps", "final_greedy_success",
                              "train_terminations", "intervention_rate", "env_steps", "steps_per_s")}


def sb3_zoo(seed: int, steps: int = 50_000, every: int = 1000) -> dict:
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    from shieldkit.agents.evaluation import convergence_episode, evaluate_greedy

    evals: list[dict] = []

    class Eval(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % every == 0:
                res = evaluate_greedy(lambda o: self.model.predict(o, deterministic=True)[0], 20,
                                      seed + 100_000)
                evals.append({"episode": self.num_timesteps, "success_rate": res.success_rate})
            return True

    model = DQN("MlpPolicy", "CartPole-v1", seed=seed, device="cpu", verbose=0, **ZOO_DQN)
    model.learn(total_timesteps=steps, callback=Eval())
    final = evaluate_greedy(lambda o: model.predict(o, deterministic=True)[0], 100, seed + 200_000)
    return {"convergence_env_steps": convergence_episode(evals), "final_greedy_success": final.success_rate,
            "evals": evals}


#: issue 10's optional loss terms, each against the default hybrid ("off") in the same run
TERMS = {"off": {}, "lipschitz": {"losses": {"lipschitz": 1e-3}}, "lyapunov": {"losses": {"lyapunov": 1.0}}}
SUMMARY_KEYS = ("convergence_episode", "convergence_env_steps", "first_100_episode", "final_greedy_success",
                "train_terminations", "intervention_rate", "env_steps", "steps_per_s", "wall_s")


def _run(seed: int, episodes: int, artifact: str, overrides: dict, out: Path, **kw) -> dict:
    """One hybrid run with TrainConfig overrides; the summary's keys, CPU seconds and the recert log."""
    import time

    from shieldkit.agents.train import TrainConfig, train
    c0 = time.process_time()
    s = train("hybrid-d3qn", artifact, TrainConfig.model_validate(overrides), episodes, seed, out,
              resume=False, progress=False, **kw).summary
    cpu = time.process_time() - c0  # the whole train(): episodes, evals, checkpoints, final eval, recerts
    row = {k: s.get(k) for k in SUMMARY_KEYS} | {"cpu_s": cpu, "steps_per_cpu_s": s["env_steps"] / cpu}
    for k in ("recertifications", "recert_accepted", "recert_s", "final_artifact"):
        if k in s:
            row[k] = s[k]
    if (out / "recert.jsonl").exists():
        from shieldkit.agents.metrics import read_jsonl
        row["recert"] = read_jsonl(out / "recert.jsonl")
    return row


def study(name: str, args, out: Path) -> dict:
    """Issue 10 leftovers, 25 episodes by default: ``terms`` (Lipschitz / Lyapunov on and off),
    ``recert`` (re-certification every K episodes against training time; ``--recert-model gp``
    on ``--env-id shieldkit/CartPoleFriction-v0`` asks whether the data grow the set), ``residual``
    (residual mode on the continuous-force env). Writes ``bench/results/baselines_issue10_<name>.json``."""
    import os

    from bench.common import write_result
    from shieldkit.agents.recertify import RecertifyConfig

    payload: dict = {"study": name, "episodes": args.episodes, "seeds": args.seeds, "runs": {},
                     "load_avg_start": os.getloadavg()}
    for seed in args.seeds:
        if name == "terms":
            for term, ov in ((t, TERMS[t]) for t in args.terms):
                payload["runs"][f"{term}/{seed}"] = r = _run(seed, args.episodes, args.artifact, ov, out / f"{term}{seed}")
                print(name, term, seed, r, flush=True)
                write_result(f"baselines_issue10_{name}{args.tag}", payload | {"terms": TERMS})
        elif name == "recert":
            rc = RecertifyConfig(every=args.recert_every, model=args.recert_model, levels=tuple(args.recert_levels),
                                 param_box=args.recert_param_box)
            payload["recertify"], payload["env_id"] = rc.model_dump(mode="json"), args.env_id
            payload["runs"][str(seed)] = r = _run(seed, args.episodes, args.artifact, {"env_id": args.env_id},
                                                  out / f"recert{seed}", recertify=rc)
            print(name, seed, {k: v for k, v in r.items() if k != "recert"}, r.get("recert"), flush=True)
            write_result(f"baselines_issue10_{name}{args.tag}", payload)
        else:
            ov = {"env_id": "shieldkit/CartPoleContinuous-v0", "residual": True}
            payload["runs"][str(seed)] = r = _run(seed, args.episodes, args.continuous_artifact, ov,
                                                  out / f"residual{seed}")
            import json

            from shieldkit.agents.metrics import read_jsonl
            r["evals"] = [{k: e[k] for k in ("episode", "success_rate", "mean_length")}
                          for e in read_jsonl(out / f"residual{seed}" / "evals.jsonl")]
            r["action_sources"] = json.loads(json.dumps(_sources(out / f"residual{seed}")))
            print(name, seed, r, flush=True)
            write_result(f"baselines_issue10_{name}{args.tag}", payload)
    payload["load_avg_end"] = os.getloadavg()
    write_result(f"baselines_issue10_{name}{args.tag}", payload | ({"terms": TERMS} if name == "terms" else {}))
    return payload


def collect(runs: list[Path]) -> dict:
    """Judge run directories as far as they got (a run cut by the time budget has no summary):
    convergence episode over the evals written so far, terminations, interventions, recerts.
    Writes ``bench/results/baselines_issue10_partial.json``."""
    import json

    from bench.common import write_result
    from shieldkit.agents.evaluation import convergence_episode
    from shieldkit.agents.metrics import read_jsonl

    out = {}
    for run in map(Path, runs):
        rows, evals = read_jsonl(run / "metrics.jsonl"), read_jsonl(run / "evals.jsonl")
        if not rows:
            continue
        steps = rows[-1]["env_steps"]
        out[run.name] = {
            "episodes_done": rows[-1]["episode"], "env_steps": steps, "wall_s": rows[-1]["wall_s"],
            "convergence_episode_so_far": convergence_episode(evals),
            "first_100_episode": next((e["episode"] for e in evals if e["success_rate"] >= 1.0), None),
            "evals": [[e["episode"], e["success_rate"]] for e in evals],
            "train_terminations": sum(r["terminated"] for r in rows),
            "intervention_rate": sum(r["interventions"] for r in rows) / steps,
            "summary": json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else None,
            "recert": read_jsonl(run / "recert.jsonl") if (run / "recert.jsonl").exists() else None,
            "config": json.loads((run / "run.json").read_text())["config"]["losses"]}
        print(run.name, {k: v for k, v in out[run.name].items() if k not in ("evals", "config")}, flush=True)
    write_result("baselines_issue10_partial", {"runs": out, "note": "runs cut by the session's time budget are "
                                               "judged on the episodes they finished"})
    return out


def _sources(run: Path) -> dict:
    """Total steps per action source over the run (metrics.jsonl's src_* columns)."""
    from shieldkit.agents.metrics import read_jsonl
    tot: dict = {}
    for row in read_jsonl(run / "metrics.jsonl"):
        for k, v in row.items():
            if k.startswith("src_"):
                tot[k[4:]] = tot.get(k[4:], 0) + int(v)
    return tot


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", choices=("terms", "recert", "residual"), default=None,
                    help="issue 10 leftovers instead of the 5-seed convergence run (see study())")
    ap.add_argument("--collect", type=Path, nargs="+", default=None, help="judge these run dirs as far as "
                    "they got (collect()) and exit")
    ap.add_argument("--terms", nargs="+", choices=tuple(TERMS), default=list(TERMS), help="terms study: which")
    ap.add_argument("--tag", default="", help="suffix of the study's result file (one process per part)")
    ap.add_argument("--recert-every", type=int, default=10)
    ap.add_argument("--recert-model", choices=("robust", "gp"), default="robust")
    ap.add_argument("--recert-levels", type=float, nargs="+", default=[0.8])
    ap.add_argument("--recert-param-box", choices=("nominal", "artifact"), default="nominal",
                    help="gp: the band replaces the artifact's parameter box, or adds to it")
    ap.add_argument("--env-id", default="CartPole-v1", help="recert study: the training plant "
                    "(e.g. shieldkit/CartPoleFriction-v0, whose friction the GP band learns)")
    ap.add_argument("--continuous-artifact", default="artifacts/cartpole/continuous")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seeds", type=int, nargs="+", default=[42, 123, 456, 789, 999])
    ap.add_argument("--artifact", default="artifacts/cartpole/discrete")
    ap.add_argument("--sb3-zoo", action="store_true")
    ap.add_argument("--skip-hybrid", action="store_true", help="only the SB3 runs")
    ap.add_argument("--out", type=Path, default=None, help="keep the run directories here")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if args.collect:
        return collect(args.collect)
    torch.set_num_threads(1)
    tmp = None if args.out else tempfile.TemporaryDirectory()
    out = args.out or Path(tmp.name)
    if args.study:
        return study(args.study, args, out)
    payload: dict = {"episodes": args.episodes, "seeds": args.seeds, "hybrid": {}, "sb3_zoo": {}}
    for seed in args.seeds:
        if not args.skip_hybrid:
            payload["hybrid"][seed] = r = hybrid(seed, args.episodes, args.artifact, out)
            print("hybrid", seed, r, flush=True)
        if args.sb3_zoo:
            payload["sb3_zoo"][seed] = z = sb3_zoo(seed)
            print("sb3-zoo", seed, {k: v for k, v in z.items() if k != "evals"},
                  "evals (env steps: success)", {e["episode"]: e["success_rate"] for e in z["evals"]},
                  flush=True)
    conv = [r["convergence_episode"] for r in payload["hybrid"].values()]
    payload["median_convergence_episode"] = (statistics.median(conv) if conv and None not in conv
                                             else None)
    print("convergence episodes", conv, "median", payload["median_convergence_episode"])
    if not args.no_write:
        from bench.common import write_result
        write_result("convergence_sb3" if args.skip_hybrid else "convergence", payload)
    return payload


if __name__ == "__main__":
    main()

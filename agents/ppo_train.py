"""PPO's training loop: E envs → (teacher gate) → policy sample → shield → shaping → rollout → update.

The same pieces as the value agent's loop (:mod:`shieldkit.agents.train`): its env/shield
construction, teacher, action-source mapping, per-episode reset seeds, metrics, evaluation
schedule, checkpoints, run directory and summary. What differs is on-policy:

* a rollout is ``n_steps`` or more transitions of **whole** episodes from ``n_envs`` envs
  stepped together (one batched forward pass per step); an env whose episode ends starts a
  new one only while the rollout is short. So every update and checkpoint falls on an episode
  boundary of every env, and resume needs no environment snapshot;
* the rollout stores the **executed** action (after teacher and shield) with its
  log-probability under the current policy; teacher and shield steps thus enter the update
  as off-policy samples whose importance ratio the clip bounds;
* an episode's row is logged when it ends, in order of ending; its evaluation is of the
  policy in force then (cached per update: the policy only changes at updates).

Episode rows: ``epsilon`` is null (no ε-greedy); ``loss`` is the last update's total loss;
``q_mean`` the mean V(s) over the episode; a sampled action equal to the argmax counts as
``greedy``, any other as ``random``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from shieldkit.agents.buffers import SOURCE_CODE, SOURCES
from shieldkit.agents.checkpoints import (
    check_same_run,
    load_checkpoint,
    rng_states,
    save_checkpoint,
    set_rng_states,
)
from shieldkit.agents.config import TrainConfig, resolve
from shieldkit.agents.evaluation import evaluate_greedy
from shieldkit.agents.metrics import MetricsLogger, read_jsonl
from shieldkit.agents.ppo import PPO, PPOConfig
from shieldkit.agents.rollout import EpisodeRollout, RewardScaler
from shieldkit.agents.shaping import shape
from shieldkit.agents.train import (
    TrainResult,
    _finish,
    _make_env,
    _make_teacher,
    _Progress,
    _run_json,
    action_source,
    episode_seed,
)
from shieldkit.synthesis.errors import ConfigError

__all__ = ["run_ppo"]

_T, _G, _R = SOURCE_CODE["teacher"], SOURCE_CODE["greedy"], SOURCE_CODE["random"]


def _log_softmax(logits: np.ndarray) -> np.ndarray:
    z = logits - logits.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))


class _Episode:
    """Counters of one env's running episode."""

    __slots__ = ("index", "obs", "t", "alpha", "ret_raw", "ret_shaped", "interventions", "counts", "v_sum")

    def __init__(self, index: int, obs: np.ndarray, alpha: float):
        self.index, self.obs, self.alpha = index, obs, alpha
        self.t, self.ret_raw, self.ret_shaped, self.interventions, self.v_sum = 0, 0.0, 0.0, 0, 0.0
        self.counts = [0] * len(SOURCES)


def run_ppo(artifact=None, cfg: TrainConfig | None = None, episodes: int = 100, seed: int = 42,
            out: str | Path = "runs/ppo", resume: bool = True, progress: bool = True,
            agent: PPO | None = None) -> TrainResult:
    """Train PPO for ``episodes`` episodes into run directory ``out`` (CONTRACTS §B, §D).

    PPO hyper-parameters: ``agent.cfg`` when an agent is given, else ``cfg.ppo`` (when the
    TrainConfig has that section), else :class:`PPOConfig` defaults. ``artifact`` with ``cfg.shield``
    filters every action through the artifact's shield; ``cfg.teacher`` ("it2", "type1")
    proposes with probability α_e of the gate. ``cfg.max_env_steps``: once reached, the
    running episodes finish, the agent makes its last update and the run ends.
    """
    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    cfg = resolve("ppo", cfg or TrainConfig())
    pc: PPOConfig = agent.cfg if agent is not None else (getattr(cfg, "ppo", None) or PPOConfig())
    torch.set_num_threads(cfg.threads)
    art = None
    if artifact is not None and cfg.shield:
        from shieldkit.safety.artifact import Artifact, read_artifact
        art = artifact if isinstance(artifact, Artifact) else read_artifact(artifact)
    envs = [_make_env(cfg, art)[0] for _ in range(pc.n_envs)]
    obs_dim, n_actions = envs[0].observation_space.shape[0], int(envs[0].action_space.n)
    out = Path(out)
    ckpt_path = out / "checkpoints" / "last.pt"
    run_info = _run_json("ppo", seed, episodes, cfg, art, art is not None)
    run_info["ppo"] = pc.model_dump(mode="json")

    np_rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    agent = agent or PPO(pc, obs_dim, n_actions, seed)
    teacher = _make_teacher(cfg.teacher)
    if cfg.teacher_only and teacher is None:
        raise ConfigError("train.teacher_only needs a teacher (train.teacher = 'it2' or 'type1')")
    done, c = 0, {"env_steps": 0, "terminations": 0, "interventions": 0, "wall_s": 0.0,
                  "max_shaped": -np.inf, "shaped": [], "loss": None, "last_ckpt": 0}
    if resume and ckpt_path.exists():
        st = load_checkpoint(ckpt_path)
        check_same_run(ckpt_path, st, run_info, ("method", "seed", "config", "ppo"))
        agent.load_state_dict(st["agent"])
        set_rng_states(st["rng"], np_rng)
        done, c = int(st["episode"]), json.loads(st["counters"])
    scaler = RewardScaler(pc.n_envs, pc.gamma) if pc.normalize_rewards else None
    if scaler is not None and "reward_scaler" in c:
        scaler.load_state_dict(c["reward_scaler"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps(run_info, indent=2), encoding="utf-8")
    log = MetricsLogger(out, resume_episode=done if done else None)
    evals = read_jsonl(out / "evals.jsonl")
    ev, shaping = cfg.eval, cfg.shaping
    shields = [env.shield if art is not None else None for env in envs]
    bar = _Progress(episodes, done, progress)
    t0 = time.perf_counter() - c["wall_s"]
    eval_cache: dict[int, object] = {}

    def evaluate():
        if agent.n_updates not in eval_cache:  # the policy changes only at updates
            eval_cache.clear()
            eval_cache[agent.n_updates] = evaluate_greedy(agent.act_batch, ev.n_episodes,
                                                          seed + ev.seed_offset, cfg.env_id, cfg.max_steps)
        return eval_cache[agent.n_updates]

    running: list[_Episode | None] = [None] * pc.n_envs
    started = done

    def start(i: int) -> None:
        nonlocal started
        o, _ = envs[i].reset(seed=episode_seed(seed, started))
        running[i] = _Episode(started, np.asarray(o, np.float32),
                              cfg.gate.alpha(started) if teacher is not None else 0.0)
        started += 1

    budget = episodes if cfg.max_env_steps is None or c["env_steps"] < cfg.max_env_steps else done
    while done < budget:
        ro = EpisodeRollout(pc.n_envs, obs_dim)
        for i in range(pc.n_envs):
            if started < budget:
                start(i)
        while any(e is not None for e in running):
            rows = [i for i, e in enumerate(running) if e is not None]
            obs = np.stack([running[i].obs for i in rows])
            sampled, argmax, logits, values = agent.act(obs)
            logp_all = _log_softmax(logits)
            executed = np.empty(len(rows), np.int64)
            rewards = np.empty(len(rows), np.float64)
            ended = []
            for j, i in enumerate(rows):
                e = running[i]
                if teacher is not None and (cfg.teacher_only or np_rng.random() < e.alpha):
                    prop, src = int(teacher.act(e.obs)), _T
                else:
                    prop = int(sampled[j])
                    src = _G if prop == argmax[j] else _R
                nxt, r, term, trunc, info = envs[i].step(prop)
                e.t += 1
                if shields[i] is not None:
                    rec = info["shield"]
                    executed[j] = rec.executed
                    e.interventions += bool(rec.intervened)
                    src = action_source(src, rec.reason, shields[i].plan_running)
                else:
                    executed[j] = prop
                e.counts[src] += 1
                rewards[j] = shape(shaping, e.obs, nxt, r, term, trunc, e.t)
                e.ret_raw += float(r)
                e.ret_shaped += rewards[j]
                e.v_sum += float(values[j])
                e.obs = np.asarray(nxt, np.float32)
                if term or trunc:
                    ended.append((i, bool(term), bool(trunc)))
            if scaler is not None:
                ends = np.isin(rows, [i for i, _, _ in ended])
                rewards = scaler(rows, rewards, ends)  # metrics keep the unscaled returns
            ro.add(rows, obs, executed, logp_all[np.arange(len(rows)), executed], values, rewards)
            c["env_steps"] += len(rows)
            cut = [i for i, term, _ in ended if not term]
            final_v = dict(zip(cut, agent.values(np.stack([running[i].obs for i in cut])), strict=True)) if cut else {}
            for i, term, trunc in ended:
                e = running[i]
                ro.end_episode(i, term, float(final_v.get(i, 0.0)))
                done += 1
                row = _episode_row(e, done, c, term, trunc, cfg.max_steps)
                if done <= ev.every_until or done % ev.every == 0:
                    res = evaluate()
                    evals.append(log.log_eval({"episode": done, "env_steps": c["env_steps"],
                                               "success_rate": res.success_rate,
                                               "mean_length": res.mean_length}))
                    row["eval_success"], row["eval_mean_length"] = res.success_rate, res.mean_length
                c["wall_s"] = row["wall_s"] = time.perf_counter() - t0
                log.log_episode(row)
                bar.update({**row, "epsilon": 0.0})
                running[i] = None
                if started < budget and ro.n_closed_steps + sum(
                        x.t for x in running if x is not None) < pc.n_steps:
                    start(i)
            if cfg.max_env_steps is not None and c["env_steps"] >= cfg.max_env_steps:
                budget = started  # finish the running episodes, start no new one
        stats = agent.update(ro.finish(pc.gamma, pc.gae_lambda), progress=done / episodes)
        c["loss"] = stats["total"]
        last = done >= budget
        if done - c["last_ckpt"] >= cfg.checkpoint_every or last:
            c["last_ckpt"] = done
            if scaler is not None:
                c["reward_scaler"] = scaler.state_dict()
            c["wall_s"] = time.perf_counter() - t0
            save_checkpoint(ckpt_path, {"run": json.dumps(run_info), "episode": done,
                                        "counters": json.dumps(c), "agent": agent.state_dict(),
                                        "rng": rng_states(np_rng)})
    bar.close()
    for env in envs:
        env.close()
    return TrainResult(out, _finish(out, agent, "ppo", cfg, seed, c, evals))


def _episode_row(e: _Episode, episode: int, c: dict, term: bool, trunc: bool, max_steps: int) -> dict:
    """The metrics.jsonl row of a finished episode; updates the run counters ``c``."""
    c["terminations"] += term
    c["interventions"] += e.interventions
    c["max_shaped"] = max(c["max_shaped"], e.ret_shaped)
    c["shaped"] = (c["shaped"] + [e.ret_shaped])[-50:]
    row = {"episode": episode, "env_steps": c["env_steps"], "length": e.t, "return_raw": e.ret_raw,
           "return_shaped": e.ret_shaped, "success": e.t >= max_steps and not term,
           "terminated": term, "truncated": trunc, "alpha": e.alpha, "epsilon": None,
           "interventions": e.interventions, "intervention_rate": e.interventions / e.t,
           "loss": c["loss"], "q_mean": e.v_sum / e.t}
    row.update({f"src_{name}": e.counts[k] for k, name in enumerate(SOURCES)})
    return row

"""The training loop, top to bottom: gate → proposer → shield → env → shaping → replay → update.

``train(method, artifact, cfg, episodes, seed, out)`` writes the run directory of
CONTRACTS §B. A step: the gate picks the proposer (teacher with probability α_e, else
ε-greedy learner), the shield (``ShieldWrapper`` on the artifact) filters, the env runs the
**executed** action, replay stores it with its action source. Checkpoints every
``checkpoint_every`` episodes hold the agent, the buffer, every RNG and the counters, so a
killed run resumed with ``resume=True`` ends identical to an uninterrupted one.

Optional, off by default: ``cfg.recertify`` (``[train.recertify]``, or the ``recertify=``
argument, which wins) re-certifies the shield every K
episodes on the run's own executed transitions (:mod:`shieldkit.agents.recertify`) and swaps
the shield to the new artifact (``OUT/recert/ep<E>``) only when it is certified and reads back;
``OUT/recert.jsonl`` logs every attempt.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from shieldkit.agents.buffers import SOURCE_CODE, SOURCES
from shieldkit.agents.checkpoints import (
    CheckpointError,
    check_same_run,
    load_checkpoint,
    rng_states,
    save_checkpoint,
    set_rng_states,
)
from shieldkit.agents.config import METHODS, TrainConfig, resolve
from shieldkit.agents.evaluation import convergence_episode, evaluate_greedy
from shieldkit.agents.metrics import MetricsLogger, read_jsonl
from shieldkit.agents.recertify import RecertifyConfig, TransitionLog
from shieldkit.agents.shaping import shape
from shieldkit.agents.value import ValueAgent
from shieldkit.synthesis.errors import ConfigError

__all__ = ["TrainConfig", "TrainResult", "train", "action_source", "episode_seed"]

_T, _G, _R = SOURCE_CODE["teacher"], SOURCE_CODE["greedy"], SOURCE_CODE["random"]
_ALT, _PLAN, _BACK = (SOURCE_CODE[k] for k in ("shield_alternative", "shield_plan", "shield_backup"))


@dataclass(frozen=True)
class TrainResult:
    run_dir: Path
    summary: dict


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of training episode ``episode`` (0-based): independent of how the run was cut."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def action_source(proposer: int, reason: str, plan_running: bool) -> int:
    """Map a shield reason to the step's action source (CONTRACTS §F)."""
    if reason in ("admissible", "layer_admissible"):
        return proposer
    if reason in ("alternative", "layer_alternative"):
        return _ALT
    if reason == "backup_plan" or plan_running:
        return _PLAN
    return _BACK


def _make_teacher(kind: str):
    from shieldkit.synthesis.teacher import FuzzyTeacher
    return None if kind == "none" else (FuzzyTeacher() if kind == "it2" else FuzzyTeacher.type1())


def _make_env(cfg: TrainConfig, artifact):
    if cfg.env_id.startswith("shieldkit/"):
        import shieldkit.safety.variants  # noqa: F401  (registers the continuous-force env)
    env = gym.make(cfg.env_id, max_episode_steps=cfg.max_steps)
    if artifact is None or not cfg.shield:
        return env, None
    from shieldkit.safety.wrapper import ShieldWrapper
    return ShieldWrapper(env, artifact, mode=cfg.shield_mode), artifact


def _admissible_fn(art, n_actions: int):
    # admissibility bits from the artifact's cell tables (no second model)
    table = art.arrays["cell_admissible"]
    bits = np.arange(n_actions)

    def fn(obs: np.ndarray) -> np.ndarray:
        cells = art.cell_index(obs)
        b = np.where(cells >= 0, table[np.maximum(cells, 0)], 0).astype(np.int64)
        return ((b[:, None] >> bits) & 1).astype(bool)
    return fn


def _run_json(method, seed, episodes, cfg, art, shielded) -> dict:
    from shieldkit.safety.artifact import _toolkit_version, manifest_digest
    a = None if art is None else {"path": str(art.path), "manifest_digest": manifest_digest(art.manifest),
                                  "backup_kind": art.manifest.backup.kind}
    return {"method": method, "seed": seed, "episodes": episodes,
            # recertify off: left out, so runs (and checkpoints) from before the field resume
            "config": cfg.model_dump(mode="json", exclude={"recertify"} if cfg.recertify is None else None),
            "artifact": a, "shield": shielded,
            "teacher": cfg.teacher, "toolkit_version": _toolkit_version()}


def train(method: str = "hybrid-d3qn", artifact=None, cfg: TrainConfig | None = None,
          episodes: int = 100, seed: int = 42, out: str | Path = "runs/run", resume: bool = True,
          progress: bool = True, agent: ValueAgent | None = None,
          recertify: RecertifyConfig | None = None) -> TrainResult:
    """Train ``method`` for ``episodes`` episodes into run directory ``out`` (CONTRACTS §D).

    ``artifact``: directory (or Artifact) of the certificate; ``None`` trains unshielded.
    ``resume``: continue from ``out/checkpoints/last.pt`` when it exists (same method, seed
    and config required). ``recertify``: the optional re-certification hook (module doc;
    needs the shield and a plan-table artifact); given, it replaces ``cfg.recertify``. Raises ConfigError, ArtifactError or
    CheckpointError on bad input.
    """
    if method == "ppo":
        if recertify is not None or (cfg is not None and cfg.recertify is not None):
            raise ConfigError("train.recertify is for the value agents; method 'ppo' has no re-certification hook")
        try:
            from shieldkit.agents.ppo import train_ppo
        except ImportError as err:
            raise ConfigError(f"method 'ppo' is not available: shieldkit.agents.ppo has no "
                              f"train_ppo ({err})") from None
        return train_ppo(artifact=artifact, cfg=cfg, episodes=episodes, seed=seed, out=out,
                         resume=resume, progress=progress)
    if method not in METHODS and not (method == "custom" and agent is not None):
        raise ConfigError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    cfg = cfg or TrainConfig()
    if agent is not None:
        cfg = cfg.model_copy(update={"agent": agent.cfg})
    cfg = resolve("dqn" if method == "custom" else method, cfg)  # custom: no teacher unless set
    if recertify is not None:  # one source of truth: run.json's config holds what ran
        cfg = cfg.model_copy(update={"recertify": recertify})
    recertify = cfg.recertify
    torch.set_num_threads(cfg.threads)
    art = None
    if artifact is not None and cfg.shield:
        from shieldkit.safety.artifact import Artifact, read_artifact
        art = artifact if isinstance(artifact, Artifact) else read_artifact(artifact)
    env, art = _make_env(cfg, art)
    res = None
    if cfg.residual:
        from shieldkit.agents.residual import ResidualActions
        res = ResidualActions(_make_teacher(cfg.teacher if cfg.teacher == "type1" else "it2"),
                              cfg.residual_deltas, float(env.action_space.high[0]))
        n_actions = res.n
    elif not isinstance(env.action_space, gym.spaces.Discrete):
        raise ConfigError(f"{cfg.env_id} has a continuous action space: set train.residual = true")
    else:
        n_actions = int(env.action_space.n)
    out = Path(out)
    ckpt_path = out / "checkpoints" / "last.pt"
    run_info = _run_json(method, seed, episodes, cfg, art, art is not None)
    tlog = forces = None
    run_info["recertify"] = None
    if recertify is not None:
        if art is None or res is not None or art.manifest.backup.kind != "plan-table":
            raise ConfigError("recertify needs the shield (an artifact, train.shield = true) with a discrete "
                              "plan-table backup, and no residual mode")
        amap = art.manifest.backup.action_map
        forces = np.array([float(amap[str(i)]) for i in range(n_actions)])
        tlog = TransitionLog()
        run_info["recertify"] = recertify.model_dump(mode="json")

    np_rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    if agent is None:
        adm = _admissible_fn(art, n_actions) if (art is not None and cfg.losses.lyapunov > 0) else None
        agent = ValueAgent(cfg.agent, env.observation_space.shape[0], n_actions, seed, cfg.losses, adm)
    teacher = _make_teacher(cfg.teacher)
    if cfg.teacher_only and teacher is None:
        raise ConfigError("train.teacher_only needs a teacher (train.teacher = 'it2' or 'type1')")

    start, c = 0, {"env_steps": 0, "terminations": 0, "interventions": 0, "wall_s": 0.0,
                   "max_shaped": -np.inf, "shaped": []}
    if resume and ckpt_path.exists():
        st = load_checkpoint(ckpt_path)
        check_same_run(ckpt_path, st, run_info, ("method", "seed", "config", "recertify"))
        agent.load_state_dict(st["agent"])
        set_rng_states(st["rng"], np_rng)
        start, c = int(st["episode"]), json.loads(st["counters"])
        if tlog is not None:
            tlog.load_state_dict(st["transitions"])
            _write_recert_log(out, c.get("recert", []))  # drop attempts after the checkpoint
            if c.get("artifact_dir"):
                env, art = _swap_shield(env, c["artifact_dir"], cfg, agent, n_actions)
        if "buffer" not in st["agent"]:
            raise CheckpointError(f"checkpoint {ckpt_path} has no replay buffer; exact resume needs it")
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps(run_info, indent=2), encoding="utf-8")
    log = MetricsLogger(out, resume_episode=start if start else None)
    evals = read_jsonl(out / "evals.jsonl")

    ac, gate, shaping, ev = cfg.agent, cfg.gate, cfg.shaping, cfg.eval
    shield = env.shield if art is not None else None
    act_fn = agent.act_batch if res is None else (lambda o: res.forces_batch(o, agent.act_batch(o)))
    bar = _Progress(episodes, start, progress)
    t0 = time.perf_counter() - c["wall_s"]
    for e in range(start, episodes):
        obs, _ = env.reset(seed=episode_seed(seed, e))
        alpha = gate.alpha(e) if teacher is not None else 0.0
        eps = max(ac.eps_end, ac.eps_start * ac.eps_decay ** e)
        counts = [0] * len(SOURCES)
        ret_raw = ret_shaped = 0.0
        interventions = 0
        loss_sum, q_sum, n_up = torch.zeros(()), torch.zeros(()), 0
        t = 0
        while True:
            if tlog is not None:
                x_true = np.array(env.unwrapped.state, dtype=float)
            if teacher is not None and (cfg.teacher_only or np_rng.random() < alpha):
                prop, src = (teacher.act(obs) if res is None else res.zero), _T
            elif np_rng.random() < eps:
                prop, src = int(np_rng.integers(n_actions)), _R
            else:
                prop, src = agent.greedy(obs), _G
            next_obs, r, term, trunc, info = env.step(prop if res is None else res.force(obs, prop))
            t += 1
            if shield is not None:
                rec = info["shield"]
                executed = rec.executed if res is None else res.index(obs, rec.executed)
                interventions += rec.intervened
                src = action_source(src, rec.reason, shield.plan_running)
            else:
                executed = prop
            counts[src] += 1
            rs = shape(shaping, obs, next_obs, r, term, trunc, t)
            ret_raw += r
            ret_shaped += rs
            agent.buffer.add(obs, executed, rs, next_obs, term, src)
            if tlog is not None:
                tlog.add(x_true, forces[executed], np.asarray(env.unwrapped.state, dtype=float))
            c["env_steps"] += 1
            if c["env_steps"] >= ac.learning_starts and c["env_steps"] % ac.train_freq == 0:
                for _ in range(ac.gradient_steps):
                    loss, qm = agent.update()
                    loss_sum += loss
                    q_sum += qm
                    n_up += 1
            obs = next_obs
            if term or trunc:
                break
        ep = e + 1  # metrics are 1-based
        c["terminations"] += bool(term)
        c["interventions"] += interventions
        c["max_shaped"] = max(c["max_shaped"], ret_shaped)
        c["shaped"] = (c["shaped"] + [ret_shaped])[-50:]
        row = {"episode": ep, "env_steps": c["env_steps"], "length": t, "return_raw": ret_raw,
               "return_shaped": ret_shaped, "success": t >= cfg.max_steps and not term,
               "terminated": bool(term), "truncated": bool(trunc), "alpha": alpha, "epsilon": eps,
               "interventions": interventions, "intervention_rate": interventions / t,
               "loss": float(loss_sum / n_up) if n_up else None,
               "q_mean": float(q_sum / n_up) if n_up else None}
        row.update({f"src_{name}": counts[i] for i, name in enumerate(SOURCES)})
        if ep <= ev.every_until or ep % ev.every == 0:
            r_ev = evaluate_greedy(act_fn, ev.n_episodes, seed + ev.seed_offset, cfg.env_id,
                                   cfg.max_steps)
            evals.append(log.log_eval({"episode": ep, "env_steps": c["env_steps"],
                                       "success_rate": r_ev.success_rate,
                                       "mean_length": r_ev.mean_length}))
            row["eval_success"], row["eval_mean_length"] = r_ev.success_rate, r_ev.mean_length
        c["wall_s"] = time.perf_counter() - t0
        row["wall_s"] = c["wall_s"]
        log.log_episode(row)
        bar.update(row)
        last = ep == episodes or (cfg.max_env_steps is not None and c["env_steps"] >= cfg.max_env_steps)
        if tlog is not None and ep % recertify.every == 0 and not last:
            env, art = _recertify_step(env, art, tlog, recertify, cfg, agent, n_actions, out, ep, seed, c)
            shield = env.shield
        if ep % cfg.checkpoint_every == 0 or last:
            save_checkpoint(ckpt_path, {
                "run": json.dumps(run_info), "episode": ep, "counters": json.dumps(c),
                "agent": agent.state_dict(include_buffer=cfg.checkpoint_buffer),
                "rng": rng_states(np_rng), **({"transitions": tlog.state_dict()} if tlog is not None else {})})
        if last:
            break
    bar.close()
    env.close()
    return TrainResult(out, _finish(out, agent, method, cfg, seed, c, evals, act_fn,
                                    None if res is None else res.spec()))


def _swap_shield(env, artifact_dir, cfg: TrainConfig, agent: ValueAgent, n_actions: int):
    """The same env under the shield of the artifact in ``artifact_dir`` (read and verified)."""
    from shieldkit.safety.artifact import read_artifact
    from shieldkit.safety.wrapper import ShieldWrapper

    art = read_artifact(artifact_dir)
    if agent.admissible_fn is not None:  # the Lyapunov hinge reads the new tables too
        agent.admissible_fn = _admissible_fn(art, n_actions)
    return ShieldWrapper(env.env, art, mode=cfg.shield_mode), art


def _recertify_step(env, art, tlog: TransitionLog, rc: RecertifyConfig, cfg: TrainConfig, agent: ValueAgent,
                    n_actions: int, out: Path, ep: int, seed: int, c: dict):
    """One re-certification after episode ``ep``; logs it in ``c`` and ``OUT/recert.jsonl``."""
    from shieldkit.agents.recertify import recertify

    t = time.perf_counter()
    r = recertify(art, *tlog.arrays(), rc, out / "recert" / f"ep{ep:04d}", seed=seed)
    c["recert_s"] = c.get("recert_s", 0.0) + time.perf_counter() - t
    c.setdefault("recert", []).append(r.row(ep))
    _write_recert_log(out, c["recert"])
    if r.accepted:
        c["artifact_dir"] = str(r.artifact_dir)
        env, art = _swap_shield(env, r.artifact_dir, cfg, agent, n_actions)
    return env, art


def _write_recert_log(out: Path, rows: list[dict]) -> None:
    """``OUT/recert.jsonl``, rewritten whole: it always equals the attempts the state holds."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "recert.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows), encoding="utf-8")


def _finish(out: Path, agent: ValueAgent, method: str, cfg: TrainConfig, seed: int, c: dict,
            evals: list[dict], act_fn=None, residual: dict | None = None) -> dict:
    """Final 100-episode greedy eval, policy.pt/.json and summary.json."""
    from shieldkit.agents.checkpoints import save_checkpoint as _save
    _save(out / "policy.pt", agent.online.state_dict())
    meta = {"method": method, "network": agent.spec}
    if residual is not None:
        meta["residual"] = residual
    (out / "policy.json").write_text(json.dumps(meta, indent=2), encoding="utf-8")
    final = evaluate_greedy(act_fn or agent.act_batch, cfg.eval.final_episodes, seed + 2 * cfg.eval.seed_offset,
                            cfg.env_id, cfg.max_steps)
    conv = convergence_episode(evals)
    conv_steps = next((r["env_steps"] for r in evals if r["episode"] == conv), None)
    rows = read_jsonl(out / "metrics.jsonl")
    first100 = next((r["episode"] for r in rows if r["eval_success"] is not None
                     and r["eval_success"] >= 1.0), None)
    steps = c["env_steps"]
    summary = {"convergence_episode": conv, "convergence_env_steps": conv_steps,
               "first_100_episode": first100, "final_greedy_success": final.success_rate,
               "final_greedy_mean_length": final.mean_length,
               "train_terminations": c["terminations"],
               "intervention_rate": c["interventions"] / steps if steps else 0.0,
               "env_steps": steps, "steps_per_s": steps / c["wall_s"] if c["wall_s"] else None,
               "wall_s": c["wall_s"], "max_episode_return_shaped": c["max_shaped"],
               "mean_last50_return_shaped": float(np.mean(c["shaped"])) if c["shaped"] else None}
    if "recert" in c:
        summary.update(recertifications=len(c["recert"]), recert_accepted=sum(r["accepted"] for r in c["recert"]),
                       recert_s=c["recert_s"], final_artifact=c.get("artifact_dir"))
    (out / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return summary


class _Progress:
    """Rich progress bar with reward, success, α, ε, intervention rate and steps/s."""

    def __init__(self, total: int, done: int, enabled: bool):
        self.prog = None
        if not enabled:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )
        self.prog = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), TextColumn("{task.fields[info]}"))
        self.prog.start()
        self.task = self.prog.add_task("train", total=total, completed=done, info="")

    def update(self, row: dict) -> None:
        if self.prog is None:
            return
        ev = "-" if row["eval_success"] is None else f"{row['eval_success']:.0%}"
        info = (f"R {row['return_raw']:.0f} shaped {row['return_shaped']:.0f} eval {ev} "
                f"α {row['alpha']:.2f} ε {row['epsilon']:.2f} int {row['intervention_rate']:.1%} "
                f"{row['env_steps'] / max(row['wall_s'], 1e-9):.0f} steps/s")
        self.prog.update(self.task, completed=row["episode"], info=info)

    def close(self) -> None:
        if self.prog is not None:
            self.prog.stop()

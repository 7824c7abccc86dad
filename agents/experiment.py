"""The paper's experiment as a list of independent training runs (DESIGN §10, §11).

A *profile* sizes the protocol: which methods, seeds and episodes. :func:`task_list` turns it
into unique :class:`RunSpec` s — the Table 4 methods × seeds, the Table 3 ablations, the
reward-sensitivity runs — each with the table rows ("roles") it feeds. A run that two tables
share (the complete hybrid is both Table 4's "hybrid-d3qn" and Table 3's first row) is
trained once.

:func:`run_experiment` executes the pending runs on a local process pool (default) or as Ray
tasks, one folder per run (``OUT/runs/<run_id>/``, CONTRACTS §B plus ``task.json``). A run
whose ``task.json`` holds the same key is finished and never redone; an interrupted run
resumes from its own checkpoint. Progress: one overall bar and one bar per running run,
read from the runs' ``metrics.jsonl`` (the run folder is the only channel between processes).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

from shieldkit.agents.experiment_backends import Display, local_pool, ray_tasks
from shieldkit.synthesis.errors import ConfigError, ShieldkitError

__all__ = ["PROFILES", "SEEDS", "METHODS", "ABLATIONS", "SENSITIVITY", "Profile", "RunSpec",
           "ExperimentError", "task_list", "spec_from_dict", "task_done", "run_experiment", "read_results", "atomic_json"]

SEEDS = (42, 123, 456, 789, 999)
METHODS = ("dqn", "ddqn", "dueling-ddqn", "per", "c51", "qrdqn", "ppo", "hybrid-d3qn")
SHIELDED = frozenset({"hybrid-d3qn"})  # the baselines train as the paper's: no teacher, no shield

#: Table 3 row → TrainConfig overrides of the hybrid (teacher + shield + D3QN + Eq. 14).
ABLATIONS: dict[str, dict] = {
    "Complete hybrid": {},
    "w/o IT2 (type-1 teacher)": {"teacher": "type1"},
    "w/o Double": {"agent": {"double": False}},
    "w/o Dueling": {"agent": {"dueling": False}},
    "w/o reward shaping": {"shaping": {"mode": "none"}},
    "w/o adaptive alpha": {"gate": {"adaptive": False}},
    "Teacher only": {"teacher_only": True},
    "D3QN + shaping, no teacher": {"teacher": "none"},
    # beyond the paper: our hybrid adds a DQfD large-margin loss on teacher steps (DESIGN §9);
    # this row is the paper's own loss
    "w/o teacher margin (paper's loss)": {"losses": {"teacher_margin": 0.0}},
}

#: Reward-sensitivity scenarios (paper §3, Fig. 12): (w_θ, w_θ̇, w_x) of Eq. 14.
SENSITIVITY: dict[str, tuple[float, float, float]] = {
    "angle-dominant": (15.0, 0.5, 0.1),
    "balanced": (10.0, 1.0, 0.5),
    "velocity-dominant": (5.0, 5.0, 0.5),
}


class ExperimentError(ShieldkitError):
    """Some runs of an experiment failed; the others are kept and a re-run resumes."""


@dataclass(frozen=True)
class Profile:
    """Size of one experiment. ``train`` holds TrainConfig overrides shared by every run
    (e.g. the evaluation schedule); episodes are per run."""

    name: str
    episodes: int  # shielded runs (the hybrid, its ablations and sensitivity runs): 500 steps each
    baseline_episodes: int | None = None  # Table 4's unshielded baselines (None: ``episodes``)
    seeds: tuple[int, ...] = SEEDS
    methods: tuple[str, ...] = METHODS
    ablations: tuple[str, ...] = tuple(ABLATIONS)
    ablation_seeds: tuple[int, ...] = SEEDS
    sensitivity: tuple[str, ...] = tuple(SENSITIVITY)
    sensitivity_seeds: tuple[int, ...] = SEEDS
    final_eval_episodes: int = 100  # greedy episodes of the learned policy after training
    overestimation_episodes: int = 5  # greedy roll-outs for max-Q vs measured return
    train: Mapping = field(default_factory=dict)
    lmi_taus: tuple[int, ...] = (0, 1, 2, 3, 5, 7)  # the report's LMI sweep against τ
    lmi_bisect: int = 6  # bisection steps for the largest certified decay rate
    note: str = ""


PROFILES: dict[str, Profile] = {
    "tiny": Profile(
        "tiny", episodes=2, seeds=(42, 123), methods=("dqn", "hybrid-d3qn"),
        ablations=("Complete hybrid", "w/o Double"), ablation_seeds=(42,),
        sensitivity=("balanced",), sensitivity_seeds=(42,),
        final_eval_episodes=4, overestimation_episodes=2, lmi_taus=(0, 1), lmi_bisect=1,
        train={"max_steps": 60, "checkpoint_every": 1,
               "agent": {"hidden": [32, 32], "stream_hidden": 16, "buffer_size": 5000,
                         "learning_starts": 32, "batch_size": 32},
               "eval": {"n_episodes": 2, "every_until": 2, "every": 1}},
        note="for tests: two methods, two seeds, two 60-step episodes per run, a 32-32 network"),
    "quick": Profile(
        "quick", episodes=15, baseline_episodes=100, seeds=(42, 123, 456), ablation_seeds=(42,),
        sensitivity_seeds=(42,), final_eval_episodes=50, overestimation_episodes=3,
        train={"eval": {"n_episodes": 10, "every_until": 100, "every": 10}},
        note="<= 15 min on 2 idle cores: 15 episodes per shielded run (hybrid, ablations, sensitivity), "
             "100 per unshielded baseline (they do not update before 500 env steps), 3 seeds for "
             "Table 4, seed 42 only for the ablations and the sensitivity runs, 10-episode greedy evaluations"),
    "paper": Profile(
        "paper", episodes=40, baseline_episodes=200, final_eval_episodes=100,
        train={"eval": {"n_episodes": 20, "every_until": 100, "every": 10}},
        note="the full protocol (all methods, ablations and sensitivity runs x 5 seeds, DESIGN's "
             "evaluation schedule) sized to <= 90 min on 2 idle cores (about 1.5 M env steps at the "
             "3 ms per step measured): 40 episodes per shielded run (500 steps each), 200 per "
             "unshielded baseline"),
    "full": Profile(
        "full", episodes=500, final_eval_episodes=100,
        train={"eval": {"n_episodes": 20, "every_until": 100, "every": 10}},
        note="the paper's budget, 500 episodes per run (its Table 6); about 20 M env steps, "
             "for Ray or a bigger machine"),
}


@dataclass(frozen=True)
class RunSpec:
    """One training run. ``roles``: (table, row label) pairs it feeds; ``key``: identity."""

    run_id: str  # folder under OUT/runs/
    method: str
    seed: int
    episodes: int
    overrides: Mapping  # TrainConfig overrides (nested dict, JSON-able)
    shield: bool
    roles: tuple[tuple[str, str], ...]
    post: Mapping = field(default_factory=dict)  # after training: final_eval / overestimation episodes

    @property
    def key(self) -> str:
        body = json.dumps({"method": self.method, "seed": self.seed, "episodes": self.episodes,
                           "overrides": self.overrides, "shield": self.shield, "post": self.post},
                          sort_keys=True)
        return hashlib.sha256(body.encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["roles"] = [list(r) for r in self.roles]
        d["overrides"] = json.loads(json.dumps(self.overrides))
        d["post"] = dict(self.post)
        d["key"] = self.key
        return d


def _merge(base: Mapping, extra: Mapping) -> dict:
    """Deep merge of nested dicts (``extra`` wins)."""
    out = json.loads(json.dumps(base))
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def _slug(text: str) -> str:
    keep = "".join(c.lower() if c.isalnum() else "-" for c in text)
    return "-".join(p for p in keep.split("-") if p)


def task_list(profile: Profile) -> list[RunSpec]:
    """Every unique run of ``profile``, seed by seed (Table 4, Table 3, sensitivity within a seed)."""
    for m in profile.methods:
        if m not in METHODS:
            raise ConfigError(f"profile {profile.name!r}: unknown method {m!r}; known: {', '.join(METHODS)}")
    for a in profile.ablations:
        if a not in ABLATIONS:
            raise ConfigError(f"profile {profile.name!r}: unknown ablation {a!r}")
    for s in profile.sensitivity:
        if s not in SENSITIVITY:
            raise ConfigError(f"profile {profile.name!r}: unknown sensitivity scenario {s!r}")
    wanted: list[tuple[str, str, str, int, dict]] = []  # (table, label, method, seed, overrides)
    wanted += [("table4", m, m, s, {}) for m in profile.methods for s in profile.seeds]
    wanted += [("table3", a, "hybrid-d3qn", s, ABLATIONS[a])
               for a in profile.ablations for s in profile.ablation_seeds]
    for name in profile.sensitivity:
        w_t, w_td, w_x = SENSITIVITY[name]
        ov = {"shaping": {"w_theta": w_t, "w_theta_dot": w_td, "w_pos": w_x}}
        wanted += [("sensitivity", name, "hybrid-d3qn", s, ov) for s in profile.sensitivity_seeds]
    # seed-major order: an experiment cut short holds whole seeds of every table, not whole
    # tables of some; the pool runs tasks in this order
    order = {sd: i for i, sd in enumerate(dict.fromkeys(profile.seeds + profile.ablation_seeds
                                                        + profile.sensitivity_seeds))}
    wanted = sorted(wanted, key=lambda w: order[w[3]])  # stable: table order within a seed
    post = {"final_eval_episodes": profile.final_eval_episodes,
            "overestimation_episodes": profile.overestimation_episodes}
    specs: dict[str, RunSpec] = {}
    for table, label, method, seed, ov in wanted:
        # the final greedy evaluation of train() and ours use the same episode count
        base = _merge(profile.train, {"shield": method in SHIELDED,
                                      "eval": {"final_episodes": profile.final_eval_episodes}})
        overrides = _merge(base, ov)
        folder = method if not ov else f"{method}-{_slug(label)}"
        shield = method in SHIELDED
        # a shielded episode lasts 500 steps from the start; a failing baseline's ~20, and a
        # baseline does not update before learning_starts env steps: it gets more episodes
        episodes = profile.episodes if shield else (profile.baseline_episodes or profile.episodes)
        spec = RunSpec(f"{folder}/s{seed}", method, seed, episodes, overrides, shield,
                       ((table, label),), post)
        old = specs.get(spec.key)
        if old is not None:  # the same run feeds another table row: train it once
            spec = RunSpec(old.run_id, method, seed, episodes, overrides, shield,
                           old.roles + spec.roles, post)
        specs[spec.key] = spec
    return list(specs.values())


# --------------------------------------------------------------------------- files


def atomic_json(path: Path, data) -> None:
    """Write JSON via a temporary file + ``os.replace`` (a kill never leaves half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float), encoding="utf-8")
    os.replace(tmp, path)


def spec_from_dict(d: Mapping) -> RunSpec:
    """Inverse of :meth:`RunSpec.to_dict`."""
    return RunSpec(d["run_id"], d["method"], int(d["seed"]), int(d["episodes"]), d["overrides"],
                   bool(d["shield"]), tuple(tuple(r) for r in d["roles"]), d.get("post", {}))


def task_done(root: Path, spec: RunSpec) -> dict | None:
    """The run's ``task.json`` if it finished with the same key, else None."""
    p = Path(root) / "runs" / spec.run_id / "task.json"
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return rec if rec.get("key") == spec.key else None


def read_results(root: str | os.PathLike) -> dict:
    """``experiment.json`` plus every finished run's ``task.json`` (by run_id)."""
    root = Path(root)
    exp = json.loads((root / "experiment.json").read_text(encoding="utf-8"))
    runs = {}
    for d in exp["tasks"]:
        rec = task_done(root, spec_from_dict(d))
        if rec is not None:
            runs[d["run_id"]] = rec
    exp["runs"] = runs
    return exp


# --------------------------------------------------------------------------- runner


def _machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "python": platform.python_version()}


def _commit() -> str | None:
    """The source commit the runs were made with (None outside a git checkout)."""
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent,
                              capture_output=True, text=True, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _children_cpu_s() -> float:
    """CPU seconds of reaped child processes (the local pool's workers)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_experiment(profile: Profile | str, out: str | os.PathLike, artifact: str | os.PathLike | None,
                   backend: str = "local", workers: int = 2, ray_address: str | None = None,
                   task_fn: Callable | None = None, progress: bool = True, console=None) -> dict:
    """Run every pending run of ``profile`` into ``out``; return :func:`read_results`.

    ``artifact``: the discrete artifact the shielded runs train under. ``task_fn(spec_dict,
    root, artifact) -> dict`` does one run (default :func:`shieldkit.agents.experiment_task.run_task`);
    it must write ``runs/<run_id>/task.json`` with the spec's key. Failed runs are listed in
    an :class:`ExperimentError` after the others finish; re-running resumes them.
    """
    if isinstance(profile, str):
        if profile not in PROFILES:
            raise ConfigError(f"unknown profile {profile!r}; choose one of {', '.join(PROFILES)}")
        profile = PROFILES[profile]
    if backend not in ("local", "ray"):
        raise ConfigError(f"backend must be 'local' or 'ray', got {backend!r}")
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if task_fn is None:
        from shieldkit.agents.experiment_task import run_task as task_fn
    root = Path(out)
    specs = task_list(profile)
    art = None if artifact is None else str(Path(artifact).resolve())
    meta_path = root / "experiment.json"
    old = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    if old and old.get("profile", {}).get("name") != profile.name:
        raise ConfigError(f"{root} holds a {old['profile']['name']!r} experiment; "
                          f"use another --out for profile {profile.name!r}")
    meta = {"profile": json.loads(json.dumps(asdict(profile))), "backend": backend,
            "workers": workers, "artifact": art, "machine": _machine(),
            "tasks": [s.to_dict() for s in specs], "sessions": old.get("sessions", [])}
    atomic_json(meta_path, meta)
    pending = [s for s in specs if task_done(root, s) is None]
    t0, cpu0, load0 = time.perf_counter(), _children_cpu_s(), os.getloadavg()[0]
    failures: dict[str, str] = {}
    gen = (local_pool(task_fn, pending, root, art, workers) if backend == "local"
           else ray_tasks(task_fn, pending, root, art, workers, ray_address))
    ran, interrupted = 0, True
    try:
        with Display(progress, console, profile, len(specs), len(specs) - len(pending)) as disp:
            for spec, res in gen:
                if spec is not None:
                    ran += 1
                    if isinstance(res, BaseException):
                        failures[spec.run_id] = f"{type(res).__name__}: {res}"
                    disp.finished(spec, failed=isinstance(res, BaseException))
                disp.poll(root, pending)
        interrupted = False
    finally:  # an interrupted session (Ctrl-C) is recorded too, with what it finished
        # the pool's workers are reaped children: their CPU time is the load-independent cost
        # (Ray's workers are not our children, so a Ray session records none)
        meta["sessions"].append({"ran": ran, "failed": len(failures), "interrupted": interrupted,
                                 "wall_s": time.perf_counter() - t0,
                                 "cpu_s": _children_cpu_s() - cpu0 if backend == "local" else None,
                                 "load_avg": [load0, os.getloadavg()[0]], "commit": _commit(),
                                 "finished_at": time.strftime("%Y-%m-%d %H:%M:%S")})
        atomic_json(meta_path, meta)
    if failures:
        raise ExperimentError(f"{len(failures)} of {len(specs)} runs failed (re-run to resume them): "
                              + "; ".join(f"{k}: {v}" for k, v in failures.items()))
    return read_results(root)

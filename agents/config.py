"""Training configuration (``[train]`` in the TOML), validated by pydantic.

One value agent serves every value-based method; a method is a *preset* of its flags
(:data:`PRESETS`). Flags left ``None`` in the config take the method's preset, flags set
explicitly win, so an ablation is "hybrid-d3qn with double = false" (H7's Table 3).
Unknown fields are refused, so a typo cannot fall back to a default silently.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shieldkit.agents.gate import TeacherGate
from shieldkit.agents.ppo_config import PPOConfig
from shieldkit.agents.recertify import RecertifyConfig
from shieldkit.agents.shaping import ShapingConfig
from shieldkit.synthesis.errors import ConfigError

__all__ = ["METHODS", "PRESETS", "AgentConfig", "LossConfig", "EvalConfig", "TrainConfig",
           "resolve", "parse_train_config"]

METHODS = ("dqn", "ddqn", "dueling-ddqn", "per", "c51", "qrdqn", "ppo", "hybrid-d3qn")

#: flags each method fixes unless the config sets them (teacher "none" = no teacher)
PRESETS: dict[str, dict] = {
    "dqn": dict(double=False, dueling=False, per=False, distributional="none", teacher="none"),
    "ddqn": dict(double=True, dueling=False, per=False, distributional="none", teacher="none"),
    "dueling-ddqn": dict(double=True, dueling=True, per=False, distributional="none", teacher="none"),
    "per": dict(double=True, dueling=False, per=True, distributional="none", teacher="none"),
    "c51": dict(double=False, dueling=False, per=False, distributional="c51", teacher="none"),
    "qrdqn": dict(double=False, dueling=False, per=False, distributional="qr", teacher="none"),
    "ppo": dict(double=False, dueling=False, per=False, distributional="none", teacher="none"),
    "hybrid-d3qn": dict(double=True, dueling=True, per=False, distributional="none", teacher="it2"),
}


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AgentConfig(_Section):
    """Value agent hyper-parameters (DESIGN §9 defaults)."""

    hidden: tuple[int, ...] = Field((256, 256), min_length=1)
    stream_hidden: int = Field(128, ge=1, description="dueling value/advantage stream width")
    lr: float = Field(5e-4, gt=0)
    weight_decay: float = Field(0.0, ge=0, description="AdamW decoupled weight decay")
    batch_size: int = Field(128, ge=1)
    buffer_size: int = Field(50_000, ge=1)
    gamma: float = Field(0.99, gt=0, le=1)
    tau: float = Field(0.005, gt=0, le=1, description="soft target update rate")
    learning_starts: int = Field(500, ge=1, description="env steps before the first update")
    train_freq: int = Field(1, ge=1, description="env steps per update")
    gradient_steps: int = Field(1, ge=1, description="gradient steps per update")
    max_grad_norm: float | None = Field(10.0, gt=0)
    eps_start: float = Field(1.0, ge=0, le=1)
    eps_end: float = Field(0.05, ge=0, le=1)
    eps_decay: float = Field(0.995, gt=0, le=1, description="per episode")
    double: bool | None = None
    dueling: bool | None = None
    per: bool | None = None
    per_alpha: float = Field(0.6, ge=0)
    per_beta0: float = Field(0.4, ge=0, le=1)
    per_beta_steps: int = Field(50_000, ge=1, description="env steps for beta to reach 1")
    distributional: Literal["none", "c51", "qr"] | None = None
    n_atoms: int = Field(51, ge=2)
    # C51 support: an Eq. 14 step pays up to ~7.5 (and a termination -20), so discounted
    # returns span about [-100, 850] at gamma = 0.99; a narrower support saturates the top atom
    v_min: float = -100.0
    v_max: float = 1000.0
    n_quantiles: int = Field(50, ge=1)


class LossConfig(_Section):
    """Optional loss terms (all off by default; ablatable)."""

    # on by default: it measurably helps (seed 42, 256-256: greedy eval 100 % from episode 3
    # with it, 0 % after 30 episodes without); it acts only on teacher transitions
    teacher_margin: float = Field(1.0, ge=0, description="weight of the DQfD large-margin loss")
    margin: float = Field(0.8, ge=0, description="DQfD margin l(a_E, a) for a != a_E")
    lipschitz: float = Field(0.0, ge=0, description="weight of the spectral-norm product penalty")
    lyapunov: float = Field(0.0, ge=0, description="weight of the admissibility hinge")
    lyapunov_margin: float = Field(0.1, ge=0)


class EvalConfig(_Section):
    """Greedy evaluation of the learned policy alone (DESIGN §10)."""

    n_episodes: int = Field(20, ge=1)
    every_until: int = Field(100, ge=0, description="evaluate after every episode up to this one")
    every: int = Field(10, ge=1, description="then every this many episodes")
    final_episodes: int = Field(100, ge=1, description="final greedy evaluation")
    seed_offset: int = Field(100_000, ge=0, description="eval env seeds: seed + offset + i")


class TrainConfig(_Section):
    """Everything ``train`` needs besides method, artifact, episodes and seed."""

    env_id: str = "CartPole-v1"
    max_steps: int = Field(500, ge=1)
    max_env_steps: int | None = Field(None, ge=1, description="also stop after the episode in "
                                      "which the env-step count reaches this")
    teacher: Literal["it2", "type1", "none"] | None = None
    teacher_only: bool = Field(False, description="execute the teacher always (no learner actions)")
    shield: bool = Field(True, description="filter actions through the artifact's shield")
    shield_mode: Literal["invariance", "decrease"] = "invariance"
    agent: AgentConfig = AgentConfig()
    gate: TeacherGate = TeacherGate()
    shaping: ShapingConfig = ShapingConfig()
    losses: LossConfig = LossConfig()
    eval: EvalConfig = EvalConfig()
    ppo: PPOConfig = Field(PPOConfig(), description="method 'ppo' only: its hyper-parameters")
    residual: bool = Field(False, description="residual mode: u = u_IT2(x) + Δu_k on "
                           "shieldkit/CartPoleContinuous-v0, the agent picks k")
    residual_deltas: tuple[float, ...] = Field((-3.0, -1.0, 0.0, 1.0, 3.0), min_length=2,
                                               description="force corrections Δu_k (N)")
    checkpoint_every: int = Field(10, ge=1, description="episodes between checkpoints")
    checkpoint_buffer: bool = Field(True, description="include the replay buffer (exact resume)")
    threads: int = Field(1, ge=1, description="torch threads")
    # a [train.recertify] table switches it on (TOML has no null: absent = off, the default,
    # since one robust attempt costs about as much CPU as the whole 30-episode run)
    recertify: RecertifyConfig | None = Field(
        None, description="re-certify the shield every K episodes on the run's own transitions "
        "(agents/recertify.py); absent = off")

    @model_validator(mode="after")
    def _eps(self):
        if self.agent.eps_end > self.agent.eps_start:
            raise ValueError("agent.eps_end must be <= agent.eps_start")
        if self.residual and self.env_id != "shieldkit/CartPoleContinuous-v0":
            raise ValueError("residual = true needs env_id = 'shieldkit/CartPoleContinuous-v0'")
        if self.recertify is not None and (self.residual or not self.shield):
            raise ValueError("recertify needs shield = true and residual = false (it re-certifies the "
                             "discrete plan-table shield)")
        return self


def resolve(method: str, cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with every ``None`` flag filled from ``method``'s preset."""
    if method not in PRESETS:
        raise ConfigError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    p = PRESETS[method]
    agent = cfg.agent.model_copy(update={k: p[k] for k in ("double", "dueling", "per", "distributional")
                                         if getattr(cfg.agent, k) is None})
    teacher = cfg.teacher if cfg.teacher is not None else p["teacher"]
    return cfg.model_copy(update={"agent": agent, "teacher": teacher})


def parse_train_config(data: dict, source: str = "<dict>") -> TrainConfig:
    """Validate a ``[train]`` mapping; :class:`ConfigError` names each bad field."""
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as err:
        lines = []
        for e in err.errors():
            loc = "train." + ".".join(str(p) for p in e["loc"])
            msg = "unknown field (typo?)" if e["type"] == "extra_forbid" or e["type"] == "extra_forbidden" else e["msg"]
            lines.append(f"  {loc}: {msg}")
        raise ConfigError(f"invalid configuration {source}:\n" + "\n".join(lines)) from None

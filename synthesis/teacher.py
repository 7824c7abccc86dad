"""The 9-rule IT2 fuzzy teacher for the cart-pole (DESIGN §3, §4).

Sign convention (Gymnasium's ``CartPole-v1``): ``theta > 0`` means the pole
leans toward +x, and a positive force pushes the cart toward +x.  To recover a
pole leaning or falling toward +x the cart must move under it, so the teacher
pushes **+x**.  (The paper's Table 1, "Left -> Push Right", is inverted for this
convention; this module implements the physically correct rule base.)

Inputs are ``theta`` and ``theta_dot``.  Sets (defaults, all configurable):

* angle: Left = 1 for ``theta <= -0.2`` falling to 0 at ``+0.1``;
  Center = tri(-0.2, 0, 0.2); Right = 0 at ``-0.1`` rising to 1 at ``+0.2``;
* angular velocity: Negative = tri(-2, -1, 0), Zero = tri(-1, 0, 1),
  Positive = tri(0, 1, 2); the outer two saturate as shoulders beyond -+1
  (so Negative = 1 for ``theta_dot <= -1``), so a fast pole still fires a rule.

Input uncertainty ``delta_theta = 0.05`` rad, ``delta_theta_dot = 0.02`` rad/s
turns each set into an IT2 set (see :mod:`shieldkit.synthesis.fuzzy`).  Rule
firing uses the product t-norm.

Rules (rows: angle Left/Center/Right, columns: velocity Negative/Zero/Positive),
consequent = signed force level, +1 = full push toward +x::

                 theta_dot<0   ~0     >0
    Left  (-x)     -1.0      -0.7   -0.5
    Center         -0.2       0.0   +0.2
    Right (+x)     +0.5      +0.7   +1.0

i.e. leaning +x -> push +x, strongest when also falling +x (weakest when already
swinging back); centered and still -> 0; centered and moving -> push toward the
motion.  The table is mirror antisymmetric; any table may be configured.  These
defaults were tuned on the numpy plant: with theta/theta_dot alone the teacher
keeps 1000/1000 Gymnasium-style starts upright for 500 steps, with the cart's
99th-percentile excursion about 0.6 m (the first table tried, with +-0.6 for
"centered and moving" and +-0.3 for "leaning but swinging back", also balanced
but drifted to about 2.2 m, close to the 2.4 m termination).  Under uniform
sensor noise of 0.05 rad / 0.02 rad/s on the observation, about 95 % of starts
survive 500 steps without centering and about 100 % with
``centering_x = centering_x_dot = 0.02`` (numpy plant, 1000 starts).

Optional cart-centering term (``centering_x``, ``centering_x_dot``): the level
becomes ``clip(fuzzy + cx * x + cv * x_dot, -1, 1)``.  Note its sign: to bring
the cart back toward ``x = 0`` a balancing controller first pushes *away* (the
pole then tilts toward the centre and the rules push the cart back), so the
gains are positive, as in the LQR gain of this plant.  Both default to 0.

Discrete mapping (CartPole has no "no force" action): action 1 (push +x) if the
level is > 0, 0 if < 0; an exact tie (level == 0) goes to the sign of
``theta_dot``; if ``theta_dot == 0`` as well, to the sign of ``theta``; if both
are 0, action 1.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.fuzzy import (
    IT2RuleBase,
    ShoulderLeft,
    ShoulderRight,
    Tri,
    sampled_offsets,
)

__all__ = ["TeacherConfig", "FuzzyTeacher", "ANGLE_SETS", "VELOCITY_SETS", "RULE_ANTECEDENTS"]

ANGLE_SETS = ("left", "center", "right")
VELOCITY_SETS = ("negative", "zero", "positive")
#: (angle index, velocity index) of rule k = 3 * angle + velocity.
RULE_ANTECEDENTS = np.array([(i, j) for i in range(3) for j in range(3)], dtype=np.intp)

_DEFAULT_CONSEQUENTS = (
    (-1.0, -0.7, -0.5),
    (-0.2, 0.0, 0.2),
    (0.5, 0.7, 1.0),
)

_METHOD_ALIASES = {"nie-tan": "nie-tan", "nietan": "nie-tan", "nt": "nie-tan",
                   "exact": "exact", "ekm": "exact", "km": "exact", "sampled": "sampled"}


class TeacherConfig(BaseModel):
    """All parameters of the fuzzy teacher.

    ``method``: type reduction, ``"nie-tan"`` (default), ``"ekm"`` (the centre of
    the exact KM/EKM interval; also accepted as ``"exact"``/``"km"`` and stored
    as ``"exact"``) or ``"sampled"`` (paper's 20-sample approximation, with
    antithetic offsets drawn once from ``seed`` and shared by every state, so the
    teacher is a deterministic, mirror-antisymmetric function of the state).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    angle_left: tuple[float, float] = (-0.2, 0.1)  # ShoulderLeft(a, b)
    angle_center: tuple[float, float, float] = (-0.2, 0.0, 0.2)  # Tri
    angle_right: tuple[float, float] = (-0.1, 0.2)  # ShoulderRight(a, b)
    velocity_negative: tuple[float, float, float] = (-2.0, -1.0, 0.0)
    velocity_zero: tuple[float, float, float] = (-1.0, 0.0, 1.0)
    velocity_positive: tuple[float, float, float] = (0.0, 1.0, 2.0)
    saturate_velocity: bool = True  # outer velocity sets become shoulders beyond their peaks
    delta_theta: float = Field(0.05, ge=0.0)
    delta_theta_dot: float = Field(0.02, ge=0.0)
    method: Literal["nie-tan", "exact", "sampled"] = "nie-tan"
    n_samples: int = Field(20, ge=1)
    seed: int = 0
    consequents: tuple[
        tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]
    ] = _DEFAULT_CONSEQUENTS
    centering_x: float = 0.0
    centering_x_dot: float = 0.0

    @field_validator("method", mode="before")
    @classmethod
    def _alias_method(cls, v):
        if isinstance(v, str) and v.lower() in _METHOD_ALIASES:
            return _METHOD_ALIASES[v.lower()]
        return v

    @field_validator("consequents")
    @classmethod
    def _check_consequents(cls, v):
        flat = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(flat)) or np.any(np.abs(flat) > 1.0):
            raise ValueError("consequents must be finite force levels in [-1, 1]")
        return v

    @model_validator(mode="after")
    def _check_sets(self):
        try:
            self.rulebase_sets()
        except ConfigError as e:  # re-raised by pydantic as a ValidationError naming the model
            raise ValueError(str(e)) from e
        return self

    def rulebase_sets(self):
        """The type-1 MFs ``(angle_sets, velocity_sets)``."""
        angle = (ShoulderLeft(*self.angle_left), Tri(*self.angle_center),
                 ShoulderRight(*self.angle_right))
        neg, zero, pos = self.velocity_negative, self.velocity_zero, self.velocity_positive
        if self.saturate_velocity:
            velocity = (ShoulderLeft(neg[1], neg[2]), Tri(*zero), ShoulderRight(pos[0], pos[1]))
        else:
            velocity = (Tri(*neg), Tri(*zero), Tri(*pos))
        return angle, velocity

    def type1(self) -> TeacherConfig:
        """The same configuration without input uncertainty (the "without IT2" ablation)."""
        return self.model_copy(update={"delta_theta": 0.0, "delta_theta_dot": 0.0})


class FuzzyTeacher:
    """The 9-rule IT2 fuzzy teacher.

    ``FuzzyTeacher(config, **overrides)``: keyword overrides are validated as a
    :class:`TeacherConfig` and a bad value raises :class:`ConfigError` naming the
    field (constructing ``TeacherConfig`` directly raises pydantic's
    ``ValidationError``).

    ``force_level(states)`` maps ``(N, 4)`` states ``[x, x_dot, theta, theta_dot]``
    to ``(N,)`` levels in ``[-1, 1]`` (+1 = full push toward +x); ``act(states)``
    to ``(N,)`` discrete actions (1 = push +x).  A single state ``(4,)`` gives a
    Python float / int.  Batched output equals row-by-row output for every method.
    """

    def __init__(self, config: TeacherConfig | None = None, **overrides):
        cfg = config if config is not None else TeacherConfig()
        if overrides:
            try:
                cfg = TeacherConfig(**{**cfg.model_dump(), **overrides})
            except ValidationError as e:
                fields = ", ".join(".".join(map(str, err["loc"])) for err in e.errors())
                raise ConfigError(f"invalid teacher configuration ({fields}): {e}") from e
        self.config = cfg
        angle, velocity = cfg.rulebase_sets()
        self.rulebase = IT2RuleBase(
            sets=(angle, velocity),
            antecedents=RULE_ANTECEDENTS,
            consequents=np.asarray(cfg.consequents, dtype=float).reshape(9),
            delta=np.array([cfg.delta_theta, cfg.delta_theta_dot]),
        )
        self._offsets = (
            sampled_offsets(self.rulebase.delta, cfg.n_samples, cfg.seed, antithetic=True)
            if cfg.method == "sampled"
            else None
        )

    @classmethod
    def type1(cls, config: TeacherConfig | None = None) -> FuzzyTeacher:
        """Type-1 variant (``delta = 0``): the "without IT2" ablation."""
        return cls((config or TeacherConfig()).type1())

    @property
    def is_type1(self) -> bool:
        return bool(np.all(self.rulebase.delta == 0))

    @staticmethod
    def _states(states) -> tuple[np.ndarray, bool]:
        s = np.asarray(states, dtype=float)
        single = s.ndim == 1
        s = np.atleast_2d(s)
        if s.ndim != 2 or s.shape[1] != 4:
            raise ValueError(f"states must have shape (4,) or (N, 4), got {np.shape(states)}")
        if not np.isfinite(s).all():
            raise ValueError("states must be finite (got NaN or inf)")
        return s, single

    def _level(self, s: np.ndarray) -> np.ndarray:
        cfg = self.config
        level = self.rulebase.output(s[:, 2:4], cfg.method, offsets=self._offsets)
        if cfg.centering_x or cfg.centering_x_dot:
            level = np.clip(level + cfg.centering_x * s[:, 0] + cfg.centering_x_dot * s[:, 1],
                            -1.0, 1.0)
        return level

    def _level_one(self, s: np.ndarray) -> float:
        cfg = self.config
        if cfg.method == "sampled":
            return float(self._level(s[None, :])[0])
        level = self.rulebase.output_one((s[2], s[3]), cfg.method)
        if cfg.centering_x or cfg.centering_x_dot:
            level = min(1.0, max(-1.0, level + cfg.centering_x * s[0] + cfg.centering_x_dot * s[1]))
        return float(level)

    def force_level(self, states):
        """Signed force level in ``[-1, 1]``: ``(N,)`` for ``(N, 4)``, float for ``(4,)``.

        A single state takes a plain-float path (same rules, no numpy overhead)."""
        s, single = self._states(states)
        if single:
            return self._level_one(s[0])
        return self._level(s)

    def act(self, states):
        """Discrete action (1 = push +x, 0 = push -x): ``(N,)`` ints, or int for ``(4,)``.

        Ties (level exactly 0) go to the sign of ``theta_dot``, then of ``theta``,
        then to 1.
        """
        s, single = self._states(states)
        if single:
            lv, th, thd = self._level_one(s[0]), s[0, 2], s[0, 3]
            key = lv if lv != 0 else (thd if thd != 0 else (th if th != 0 else 1.0))
            return int(key > 0)
        level = self._level(s)
        if np.all(level != 0):
            a = (level > 0).astype(np.int64)
        else:
            tie = np.where(s[:, 3] != 0, s[:, 3], np.where(s[:, 2] != 0, s[:, 2], 1.0))
            a = (np.where(level != 0, level, tie) > 0).astype(np.int64)
        return int(a[0]) if single else a

    def __call__(self, states):
        return self.act(states)

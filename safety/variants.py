"""The "true plant" variants of CartPole (DESIGN §3).

All variants wrap or subclass Gymnasium's own ``CartPoleEnv``.  The frictionless ones
reuse its physics unchanged; the friction plant cannot (Gymnasium's step has no friction),
so :class:`~shieldkit.safety.friction.CartPoleFriction` has its own step, tested
bit-identical to Gymnasium's at zero friction.

* :class:`ParameterMismatch` — sets the unwrapped env's physical attributes
  (optionally resampled per episode).
* :class:`SensorNoise` — bounded uniform observation noise; the true state stays
  in ``env.unwrapped.state``.
* :class:`CartPoleContinuousEnv` — a ``Box(-10, 10, (1,))`` force action, same
  dynamics / termination, registered as ``shieldkit/CartPoleContinuous-v0``
  (500-step time limit) when this module is imported.
* :class:`~shieldkit.safety.friction.CartPoleFriction` — cart Coulomb and pole viscous
  friction (Florian 2007), registered as ``shieldkit/CartPoleFriction-v0``; with the
  continuous force action, :class:`CartPoleContinuousFrictionEnv` /
  ``shieldkit/CartPoleContinuousFriction-v0``.  All registrations have a 500-step limit.
* :func:`make_true_plant` — builds a variant from a config mapping.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from shieldkit.safety.friction import DEFAULT_FRICTION, CartPoleFriction, check_friction
from shieldkit.synthesis.errors import ConfigError

__all__ = [
    "CONTINUOUS_FRICTION_ID",
    "CONTINUOUS_ID",
    "FRICTION_ID",
    "CartPoleContinuousEnv",
    "CartPoleContinuousFrictionEnv",
    "CartPoleFriction",
    "ParameterMismatch",
    "SensorNoise",
    "make_true_plant",
    "register_envs",
]

CONTINUOUS_ID = "shieldkit/CartPoleContinuous-v0"
FRICTION_ID = "shieldkit/CartPoleFriction-v0"
CONTINUOUS_FRICTION_ID = "shieldkit/CartPoleContinuousFriction-v0"
PARAM_NAMES = ("masspole", "length", "masscart", "force_gain")
PAPER_NOISE = (0.0, 0.0, 0.05, 0.02)  # δx, δẋ, δθ, δθ̇ (paper: δθ = 0.05 rad, δθ̇ = 0.02 rad/s)


# --------------------------------------------------------------------------- continuous env


class CartPoleContinuousEnv(CartPoleEnv):
    """CartPole with a continuous force action ``Box(-10, 10, (1,), float32)``.

    The action is the commanded force in N.  It is clipped to ``[-max_force,
    max_force]`` and scaled by ``force_mag / nominal_force_mag`` (1 unless a
    :class:`ParameterMismatch` changed ``force_mag``), which is the force that
    enters the dynamics: see :meth:`applied_force`.

    Physics, termination, rewards and the ``steps_beyond_terminated`` logic are
    Gymnasium's ``CartPoleEnv.step`` itself: for the duration of one call the
    action space is viewed as the discrete one and ``force_mag`` is set to
    ``|applied force|`` with the matching direction.  Truncation at 500 steps
    comes from the registration (``max_episode_steps=500``).
    """

    nominal_force_mag = 10.0

    def __init__(self, sutton_barto_reward: bool = False, render_mode: str | None = None,
                 max_force: float = 10.0):
        super().__init__(sutton_barto_reward=sutton_barto_reward, render_mode=render_mode)
        self.max_force = float(max_force)
        self.action_space = spaces.Box(-self.max_force, self.max_force, (1,), np.float32)
        self._discrete_space = spaces.Discrete(2)

    def applied_force(self, action) -> float:
        """Force in N that the dynamics receive for ``action`` (clipped, force-gain scaled)."""
        a = float(np.clip(np.asarray(action, dtype=float).reshape(-1)[0], -self.max_force,
                          self.max_force))
        return a * self.force_mag / self.nominal_force_mag

    def step(self, action):
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        assert a.shape == (1,) and np.isfinite(a).all(), f"{action!r} invalid"
        force = self.applied_force(a)
        box, mag = self.action_space, self.force_mag
        self.action_space, self.force_mag = self._discrete_space, abs(force)
        try:
            return super().step(1 if force >= 0 else 0)
        finally:
            self.action_space, self.force_mag = box, mag


class CartPoleContinuousFrictionEnv(CartPoleContinuousEnv, CartPoleFriction):
    """The continuous force action on the friction plant: ``CartPoleContinuousEnv.step``
    hands the signed force to ``CartPoleFriction.step`` (method resolution order)."""

    def __init__(self, sutton_barto_reward: bool = False, render_mode: str | None = None,
                 max_force: float = 10.0, friction_cart: float = DEFAULT_FRICTION[0],
                 friction_pole: float = DEFAULT_FRICTION[1]):
        super().__init__(sutton_barto_reward=sutton_barto_reward, render_mode=render_mode,
                         max_force=max_force)
        self.friction_cart = check_friction("friction_cart", friction_cart)
        self.friction_pole = check_friction("friction_pole", friction_pole)


_REGISTERED = {
    CONTINUOUS_ID: "CartPoleContinuousEnv",
    FRICTION_ID: "CartPoleFriction",
    CONTINUOUS_FRICTION_ID: "CartPoleContinuousFrictionEnv",
}


def register_envs() -> None:
    """Register the continuous-force and friction variants (idempotent, 500-step limit)."""
    for env_id, cls in _REGISTERED.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"shieldkit.safety.variants:{cls}",
                         max_episode_steps=500, reward_threshold=475.0)


register_envs()


# --------------------------------------------------------------------------- parameter mismatch


def _check_param(name: str, value):
    """A fixed positive float or an interval ``(lo, hi)`` with 0 < lo <= hi."""
    if value is None:
        return None
    if isinstance(value, Sequence) and not isinstance(value, str):
        if len(value) != 2:
            raise ConfigError(f"variant.{name}: an interval must be (lo, hi), got {value!r}")
        lo, hi = float(value[0]), float(value[1])
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
            raise ConfigError(f"variant.{name}: need 0 < lo <= hi, got {value!r}")
        return (lo, hi)
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ConfigError(f"variant.{name}: must be a positive number, got {value!r}")
    return v


class ParameterMismatch(gym.Wrapper):
    """Changes the physical constants of the wrapped CartPole (the "true" plant).

    Each of ``masspole``, ``length`` (half-length), ``masscart`` and
    ``force_gain`` is ``None`` (keep the env's value), a float (fixed), or an
    interval ``(lo, hi)``, resampled uniformly at every ``reset`` from the env's
    own seeded ``np_random`` (after the wrapped reset, so ``reset(seed=s)``
    makes the sequence reproducible).  Before the first reset an interval
    parameter takes its midpoint.

    Attributes touched on ``env.unwrapped``: ``masspole``, ``length``,
    ``masscart``, ``force_mag`` (= nominal force_mag × force_gain), and the
    derived ``total_mass`` = masspole + masscart and ``polemass_length`` =
    masspole × length.  ``gravity``, ``tau`` and the thresholds are untouched.
    The values in force are in :attr:`current_params` and in the reset info
    under ``"plant_params"``.
    """

    def __init__(self, env: gym.Env, masspole=None, length=None, masscart=None, force_gain=None):
        super().__init__(env)
        base = env.unwrapped
        for attr in ("masspole", "length", "masscart", "force_mag"):
            if not hasattr(base, attr):
                raise ConfigError(f"variant: env {base!r} has no attribute '{attr}' (not a CartPole)")
        self._nominal = {"masspole": float(base.masspole), "length": float(base.length),
                         "masscart": float(base.masscart), "force_mag": float(base.force_mag)}
        self._spec = {
            "masspole": _check_param("masspole", masspole),
            "length": _check_param("length", length),
            "masscart": _check_param("masscart", masscart),
            "force_gain": _check_param("force_gain", force_gain),
        }
        self.current_params: dict[str, float] = {}
        self._apply({k: (v if not isinstance(v, tuple) else 0.5 * (v[0] + v[1]))
                     for k, v in self._spec.items()})

    @property
    def resampled(self) -> bool:
        return any(isinstance(v, tuple) for v in self._spec.values())

    def _apply(self, values: Mapping[str, float | None]) -> None:
        base = self.env.unwrapped
        mp = values["masspole"] if values["masspole"] is not None else self._nominal["masspole"]
        ln = values["length"] if values["length"] is not None else self._nominal["length"]
        mc = values["masscart"] if values["masscart"] is not None else self._nominal["masscart"]
        fg = values["force_gain"] if values["force_gain"] is not None else 1.0
        base.masspole = float(mp)
        base.length = float(ln)
        base.masscart = float(mc)
        base.force_mag = float(self._nominal["force_mag"] * fg)
        base.total_mass = base.masspole + base.masscart
        base.polemass_length = base.masspole * base.length
        self.current_params = {"masspole": base.masspole, "length": base.length,
                               "masscart": base.masscart, "force_gain": float(fg),
                               "force_mag": base.force_mag}

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        if self.resampled:
            rng = self.env.unwrapped.np_random
            vals = {}
            for k in PARAM_NAMES:  # fixed order: reproducible draws
                v = self._spec[k]
                vals[k] = float(rng.uniform(v[0], v[1])) if isinstance(v, tuple) else v
            self._apply(vals)
        info = dict(info)
        info["plant_params"] = dict(self.current_params)
        return obs, info


# --------------------------------------------------------------------------- sensor noise


class SensorNoise(gym.ObservationWrapper):
    """Adds uniform noise in ``[-δ, δ]`` to each observation component.

    ``bound`` = (δx, δẋ, δθ, δθ̇) (default: the paper's 0, 0, 0.05 rad, 0.02 rad/s).
    The noise has its own generator, seeded from ``seed`` and re-seeded from
    ``reset(seed=s)`` (then from ``(s, seed)``), so a seeded run is
    deterministic.  The observation space is widened by δ.  The true state is
    ``env.unwrapped.state`` (float64); the step info also carries it as
    ``"true_state"``.
    """

    def __init__(self, env: gym.Env, bound: Sequence[float] = PAPER_NOISE, seed: int | None = None):
        super().__init__(env)
        b = np.asarray(bound, dtype=float).reshape(-1)
        obs_space = env.observation_space
        if not isinstance(obs_space, spaces.Box) or b.shape != obs_space.shape:
            raise ConfigError(
                f"variant.noise: need one bound per observation component "
                f"{getattr(obs_space, 'shape', None)}, got {b.shape}"
            )
        if not np.all(np.isfinite(b)) or np.any(b < 0):
            raise ConfigError(f"variant.noise: bounds must be finite and >= 0, got {b.tolist()}")
        self.bound = b
        self._base_seed = seed
        self._rng = np.random.default_rng(seed)
        self.observation_space = spaces.Box(
            (obs_space.low - b).astype(obs_space.dtype), (obs_space.high + b).astype(obs_space.dtype),
            dtype=obs_space.dtype,
        )

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            entropy = [int(seed)] if self._base_seed is None else [int(seed), int(self._base_seed)]
            self._rng = np.random.default_rng(entropy)
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        info["true_state"] = np.array(self.env.unwrapped.state, dtype=float)
        return self.observation(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["true_state"] = np.array(self.env.unwrapped.state, dtype=float)
        return self.observation(obs), reward, terminated, truncated, info

    def observation(self, observation):
        o = np.asarray(observation, dtype=float)
        noisy = o + self._rng.uniform(-self.bound, self.bound)
        return noisy.astype(self.observation_space.dtype)


# --------------------------------------------------------------------------- builder

_CFG_KEYS = {"continuous", "masspole", "length", "masscart", "force_gain", "noise", "noise_seed",
             "render_mode", "env_id", "friction_cart", "friction_pole"}
_FRICTION_IDS = {False: FRICTION_ID, True: CONTINUOUS_FRICTION_ID}


def make_true_plant(variant_cfg: Mapping | None = None) -> gym.Env:
    """Build a true-plant variant.

    ``variant_cfg`` keys (all optional): ``continuous`` (bool, default False →
    ``CartPole-v1``, True → ``shieldkit/CartPoleContinuous-v0``), or ``env_id``;
    ``masspole`` / ``length`` / ``masscart`` / ``force_gain`` (float or
    ``[lo, hi]`` per-episode interval); ``friction_cart`` (μ_c) / ``friction_pole``
    (μ_p, N·m·s): either one present (not None) selects the friction plant
    (``shieldkit/CartPoleFriction-v0``, or the continuous one), a missing one is 0;
    ``noise`` (4 bounds or None); ``noise_seed`` (int); ``render_mode``.  Order of
    wrapping: ``SensorNoise(ParameterMismatch(gym.make(id)))``.  Unknown keys raise
    ``ConfigError`` naming them.
    """
    cfg = dict(variant_cfg or {})
    unknown = sorted(set(cfg) - _CFG_KEYS)
    if unknown:
        raise ConfigError(f"variant: unknown field(s) {unknown}; allowed {sorted(_CFG_KEYS)}")
    continuous = bool(cfg.get("continuous", False))
    env_id = cfg.get("env_id") or (CONTINUOUS_ID if continuous else "CartPole-v1")
    kwargs = {"render_mode": cfg["render_mode"]} if cfg.get("render_mode") else {}
    friction = {k: cfg[k] for k in ("friction_cart", "friction_pole") if cfg.get(k) is not None}
    if friction:
        if cfg.get("env_id") not in (None, _FRICTION_IDS[continuous]):
            raise ConfigError(f"variant: friction_cart / friction_pole need the friction plant "
                              f"{_FRICTION_IDS[continuous]!r}, not env_id={cfg['env_id']!r}")
        env_id = _FRICTION_IDS[continuous]
        kwargs.update({k: check_friction(k, friction.get(k, 0.0)) for k in ("friction_cart", "friction_pole")})
    env = gym.make(env_id, **kwargs)
    params = {k: cfg.get(k) for k in PARAM_NAMES}
    if any(v is not None for v in params.values()):
        env = ParameterMismatch(env, **params)
    if cfg.get("noise") is not None:
        env = SensorNoise(env, bound=cfg["noise"], seed=cfg.get("noise_seed"))
    return env

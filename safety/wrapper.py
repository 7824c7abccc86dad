"""Gymnasium wrapper that runs every action through the certified shield.

``ShieldWrapper(env, artifact)`` filters the agent's action with the env's last
observation (under a ``SensorNoise`` wrapper inside it, that is the *measured*
state, which is what the certificate's δ margin is for), executes the filtered
action, and reports the :class:`~shieldkit.safety.shield.ShieldRecord` in
``info["shield"]`` (and the executed action in ``info["executed_action"]`` with
``expose_executed=True``).

A third-party agent (e.g. Stable-Baselines3) stores the action it *proposed* in its
replay buffer; read ``info["executed_action"]`` (or ``info["shield"].executed``) to
get what the plant actually received.  See ``docs/shield.md``.
"""

from __future__ import annotations

import os
from fractions import Fraction
from types import SimpleNamespace

import gymnasium as gym
import numpy as np

from shieldkit.safety.artifact import Artifact, read_artifact
from shieldkit.safety.shield import ShieldFilter
from shieldkit.synthesis.errors import ArtifactError

# Physical constants of the plant that the wrapper checks against the artifact when the
# unwrapped env exposes them (CartPole does).  Masses/length are deliberately not
# compared to the nominal values: a "true" plant may differ inside the certified box.
_EXACT_ATTRS = ("tau", "gravity")
_BOXED_ATTRS = ("masspole", "masscart", "length")


class ShieldWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Shield a Gymnasium env with the certificate in ``artifact``.

    Args:
        env: the environment (discrete ``CartPole-v1`` or a continuous-force variant).
        artifact: artifact directory or :class:`Artifact`.
        mode: ``"invariance"`` or ``"decrease"`` (see :class:`ShieldFilter`).
        expose_executed: also put the executed action in ``info["executed_action"]``.
        check_plant: refuse an env whose exposed physical constants (tau, gravity,
            force magnitude; masses and length against the certified intervals) do not
            match the artifact.  Turn off to study plants outside the certificate.

    Raises:
        ArtifactError: corrupted artifact, or one that does not fit the env (action
            space kind or size, observation dimension, force magnitude, plant constants).
    """

    def __init__(
        self,
        env: gym.Env,
        artifact: str | os.PathLike | Artifact,
        mode: str = "invariance",
        expose_executed: bool = False,
        check_plant: bool = True,
    ):
        # The artifact is immutable: record it by reference (no deepcopy of large tables).
        gym.utils.RecordConstructorArgs.__init__(
            self, _disable_deepcopy=True, artifact=artifact, mode=mode,
            expose_executed=expose_executed, check_plant=check_plant,
        )
        gym.Wrapper.__init__(self, env)
        art = artifact if isinstance(artifact, Artifact) else read_artifact(artifact)
        _check_compatible(env, art, check_plant)
        self.artifact = art
        self.check_plant = bool(check_plant)
        self.shield = ShieldFilter(art, mode=mode)
        self._box = env.action_space if isinstance(env.action_space, gym.spaces.Box) else None
        self.expose_executed = bool(expose_executed)
        self._obs = None
        self.n_steps = 0
        self.n_interventions = 0
        self.n_backup = 0

    @property
    def intervention_rate(self) -> float:
        return self.n_interventions / self.n_steps if self.n_steps else 0.0

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.shield.reset()  # a backup plan never carries over into a new episode
        if self.check_plant:
            # a per-episode parameter draw (ParameterMismatch) happens inside reset
            check_plant_within_certificate(self.env, self.artifact)
        self._obs = obs
        return obs, info

    def step(self, action):
        obs_prev = self._obs if self._obs is not None else np.full(self.artifact.state_dim, np.nan)
        executed, record = self.shield.filter(obs_prev, action)
        if self._box is not None:
            executed = np.asarray(executed, dtype=self._box.dtype).reshape(self._box.shape)
        obs, reward, terminated, truncated, info = self.env.step(executed)
        self._obs = obs
        self.n_steps += 1
        self.n_interventions += bool(record.intervened)
        self.n_backup += bool(record.backup_used)
        info = dict(info)
        info["shield"] = record
        if self.shield.x_shift_max:  # the x-sliding certificate: the shift s of this decision
            info["shield_shift"] = self.shield.shift
        if self.expose_executed:
            info["executed_action"] = executed
        return obs, reward, terminated, truncated, info


def _check_compatible(env: gym.Env, art: Artifact, check_plant: bool) -> None:
    osp, asp = env.observation_space, env.action_space
    if not isinstance(osp, gym.spaces.Box) or osp.shape != (art.state_dim,):
        raise ArtifactError(
            f"observation space {osp} does not match the artifact's {art.state_dim}-d state "
            "(manifest.grid)"
        )
    if art.discrete:
        if not isinstance(asp, gym.spaces.Discrete):
            raise ArtifactError(
                f"manifest.action_space.kind: artifact is 'discrete' but the env's action space is {asp}"
            )
        if int(asp.n) != art.n_actions:
            raise ArtifactError(
                f"manifest.action_space.n: artifact has {art.n_actions} actions, env has {int(asp.n)}"
            )
    else:
        if not isinstance(asp, gym.spaces.Box):
            raise ArtifactError(
                f"manifest.action_space.kind: artifact is 'continuous' but the env's action space is {asp}"
            )
        if asp.shape != (art.action_dim,):
            raise ArtifactError(
                f"manifest.action_space.low: artifact has {art.action_dim} inputs, env has shape {asp.shape}"
            )
        if not (np.allclose(asp.low, art.low) and np.allclose(asp.high, art.high)):
            raise ArtifactError(
                f"manifest.action_space.low/high: artifact bounds [{art.low}, {art.high}] differ from "
                f"the env's [{asp.low}, {asp.high}]"
            )
    if check_plant:
        check_plant_within_certificate(env, art)


def check_plant_within_certificate(env: gym.Env, art: Artifact) -> None:
    """Refuse an env whose exposed plant lies outside what ``art`` certifies.

    Checks the unwrapped env's constants (tau, gravity, Euler integrator), its
    current masses/length and force magnitude against the certified intervals,
    and every :class:`~shieldkit.safety.variants.SensorNoise` bound in the wrapper
    chain against the certified noise bound.  The wrapper runs this at construction
    and after every reset, so a per-episode parameter draw outside the box is caught
    before the episode starts.  Raises :class:`ArtifactError` naming the field.
    """
    from shieldkit.safety.variants import SensorNoise

    m = art.manifest
    u = env.unwrapped
    prm = m.plant.parameters
    # exact comparisons: the certificate's numbers are the plant's numbers, or the plant is not certified
    for attr in _EXACT_ATTRS:
        if hasattr(u, attr) and attr in prm and float(getattr(u, attr)) != float(prm[attr]):
            raise ArtifactError(
                f"manifest.plant.parameters.{attr}: artifact {prm[attr]!r} != env {getattr(u, attr)!r}"
            )
    if getattr(u, "kinematics_integrator", "euler") != "euler":
        raise ArtifactError("env kinematics_integrator is not 'euler'; the certificate assumes Euler")
    if hasattr(u, "force_mag"):
        fm = float(u.force_mag)
        if art.discrete and art.n_actions == 2:
            f0, f1 = (float(f) for f in art.forces)
            if not (f0 < 0 < f1 and -f0 == f1):
                raise ArtifactError(
                    f"manifest.backup.action_map: forces {art.forces.tolist()} do not match a CartPole "
                    "(action 0 = -F, action 1 = +F)"
                )
            nominal = f1
        else:
            nominal = float(prm.get("force_mag", fm))
        glo, ghi = m.uncertainty.get("force_gain", (1.0, 1.0))
        gain = Fraction(fm) / Fraction(nominal)  # exact rational: no rounding in the test
        if not (Fraction(float(glo)) <= gain <= Fraction(float(ghi))):
            raise ArtifactError(
                f"manifest.uncertainty.force_gain: the env's force_mag {fm} is a force gain of "
                f"{float(gain):.17g}, outside the certified [{glo}, {ghi}]"
            )
    for attr in _BOXED_ATTRS:
        if not hasattr(u, attr) or attr not in prm:
            continue
        val = float(getattr(u, attr))
        lo, hi = m.uncertainty.get(attr, (prm[attr], prm[attr]))
        if not (float(lo) <= val <= float(hi)):
            raise ArtifactError(
                f"manifest.uncertainty.{attr}: env value {val!r} is outside the certified interval "
                f"[{lo}, {hi}] (pass check_plant=False to run it anyway)"
            )
    certified = np.asarray(art.noise_bound, float)
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, SensorNoise):
            bound = np.asarray(e.bound, float).reshape(-1)
            if bound.shape != certified.shape or np.any(bound > certified):
                raise ArtifactError(
                    f"manifest.noise_bound: the env's sensor-noise bound {bound.tolist()} exceeds the "
                    f"certified {certified.tolist()}"
                )
        e = e.env


class ShieldVectorWrapper(gym.vector.VectorWrapper):
    """Shield a Gymnasium vector env with :meth:`ShieldFilter.filter_batch`.

    Rows reset themselves: a row whose episode ended drops its running backup plan before its
    next decision (``filter_batch(..., reset=done)``), in both autoreset modes (``NEXT_STEP``,
    Gymnasium's default: the step after ``done`` is the reset step and its action is ignored,
    so a plan the shield would start there is dropped too; ``SAME_STEP``: the observation
    returned with ``done`` already starts the new episode).  ``DISABLED`` is refused (the
    wrapper could not see the resets).  ``info["shield"]`` holds the records dict of arrays.

    ``check_plant`` needs the sub-envs (a ``SyncVectorEnv``); they are checked at construction
    and after every reset, as :class:`ShieldWrapper` does.
    """

    def __init__(self, env, artifact: str | os.PathLike | Artifact, mode: str = "invariance",
                 check_plant: bool = True):
        super().__init__(env)
        art = artifact if isinstance(artifact, Artifact) else read_artifact(artifact)
        mode_ar = env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        if mode_ar not in (gym.vector.AutoresetMode.NEXT_STEP, gym.vector.AutoresetMode.SAME_STEP):
            raise ArtifactError(f"ShieldVectorWrapper: autoreset_mode {mode_ar} is not supported "
                                "(NEXT_STEP or SAME_STEP: the wrapper must see every reset)")
        self._next_step = mode_ar == gym.vector.AutoresetMode.NEXT_STEP
        self._subenvs = getattr(env, "envs", None)
        if check_plant and self._subenvs is None:
            raise ArtifactError("ShieldVectorWrapper: check_plant needs a SyncVectorEnv (its sub-envs); "
                                "pass check_plant=False to run without the plant check")
        spaces = SimpleNamespace(observation_space=env.single_observation_space, action_space=env.single_action_space)
        _check_compatible(spaces, art, False)
        for e in self._subenvs or ():
            _check_compatible(e, art, check_plant)
        self.artifact = art
        self.check_plant = bool(check_plant)
        self.shield = ShieldFilter(art, mode=mode)
        self._box = env.single_action_space if isinstance(env.single_action_space, gym.spaces.Box) else None
        self._obs = None
        self._done = np.zeros(env.num_envs, bool)

    def _check_rows(self, rows) -> None:
        if self.check_plant:
            for i in np.flatnonzero(rows):
                check_plant_within_certificate(self._subenvs[i], self.artifact)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.shield.reset_batch()
        self._check_rows(np.ones(self.num_envs, bool))
        self._obs = obs
        self._done = np.zeros(self.num_envs, bool)
        return obs, info

    def step(self, actions):
        if self._obs is None:
            raise ArtifactError("ShieldVectorWrapper.step before reset()")
        resetting = self._done if self._next_step else np.zeros(self.num_envs, bool)
        executed, records = self.shield.filter_batch(self._obs, actions, reset=self._done)
        if self._box is not None:
            executed = np.asarray(executed, dtype=self._box.dtype).reshape((self.num_envs,) + self._box.shape)
        obs, reward, terminated, truncated, info = self.env.step(executed)
        if resetting.any():  # this step reset those rows: whatever the shield decided there is void
            self.shield.reset_batch(resetting)
            self._check_rows(resetting)
        done = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        if not self._next_step and done.any():  # SAME_STEP: reset happened now
            self._check_rows(done)
        self._done = done
        self._obs = obs
        info = dict(info)
        info["shield"] = records
        return obs, reward, terminated, truncated, info

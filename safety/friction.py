r"""Cart-pole with cart and pole friction (Barto, Sutton & Anderson 1983, corrected by Florian 2007).

The nominal model of every certificate is frictionless (Gymnasium's ``CartPoleEnv``); this
plant carries the effect that model lacks, for the GP model-error band to learn (DESIGN §6,
issue 8 §3).  Gymnasium's step has no friction, so this class has its own step: the same
explicit-Euler update, termination, reward and ``steps_beyond_terminated`` logic as
``CartPoleEnv.step`` (Gymnasium 1.x), with the accelerations of Florian (2007, eqs. 21–23),
``l`` = half pole length, ``M = m_c + m_p``, ``s = sgn(N_c ẋ)``:

.. math::
    \ddot\theta = \frac{g \sin\theta - \cos\theta\,\big(\frac{F + m_p l \dot\theta^2
        (\sin\theta + \mu_c s \cos\theta)}{M} - \mu_c g s\big) - \frac{\mu_p \dot\theta}{m_p l}}
        {l\,\big(\frac43 - \frac{m_p \cos\theta (\cos\theta - \mu_c s)}{M}\big)}, \qquad
    N_c = M g - m_p l (\ddot\theta \sin\theta + \dot\theta^2 \cos\theta),

.. math::
    \ddot x = \frac{F + m_p l (\dot\theta^2 \sin\theta - \ddot\theta \cos\theta) - \mu_c N_c s}{M}.

* ``μ_c`` (``friction_cart``, dimensionless): Coulomb friction of the cart on the track; its
  force is ``μ_c |N_c|`` against ``ẋ``.  ``N_c`` is the track's normal force, which the pole's
  motion changes, so ``θ̈`` and ``N_c`` are coupled through ``s``: ``θ̈`` is computed assuming
  ``N_c > 0``, and recomputed with the other sign where the resulting ``N_c`` is negative
  (Florian's procedure; ``N_c < 0`` needs ``θ̇² ≳ M g / (m_p l)``, i.e. ``|θ̇| > 14.7 rad/s``
  at the default masses, far outside the operating region).  The step is stateless: it does
  not remember the previous sign of ``N_c``.
* ``μ_p`` (``friction_pole``, N·m·s): viscous friction torque ``μ_p θ̇`` at the pivot.
* ``ẋ = 0`` gives ``s = 0``: kinetic friction only, no stiction (a sticking cart would need
  the static-friction case analysis of Florian §4; under a ±10 N push ≫ μ_c N_c it does not
  arise).

**Exactness at μ = 0.**  The expressions are arranged so that with ``μ_c = μ_p = 0`` every
floating-point operation is Gymnasium's own, in its order (the friction terms enter as
``− 0.0``, ``+ 0.0``, which are exact): the step is bit-identical to ``CartPole-v1``'s
(tested).  ``ẍ`` is written as ``temp − m_p l θ̈ cosθ / M − μ_c N_c s / M`` with Gymnasium's
``temp = (F + m_p l θ̇² sinθ) / M``, which equals Florian's ẍ.

**Sizes.**  The shipped config (``[gp]``) certifies Barto, Sutton & Anderson's (1983) constants
``μ_c = 5e-4``, ``μ_p = 2e-6`` N·m·s: per-step model error max |g_ẋ| ≈ 1.1e-4 m/s, max |g_θ̇| ≈
1.7e-4 rad/s, where the plans certify invariance and a k-step decrease.  The env's own default
(:data:`DEFAULT_FRICTION`, used when neither a config nor a certificate names the friction, e.g.
``falsify --plant friction`` on a robust artifact) is 20× larger: ``μ_c = 0.01``,
``μ_p = 0.0005`` N·m·s, where the GP plans certify invariance only.  The cart
friction force is ``μ_c N_c ≈ 0.01 × 10.8 N = 0.108 N``, 1.1 % of the 10 N push; the pole
torque at |θ̇| = 1 rad/s is 5e-4 N·m (0.5 % of the gravity torque ``m_p g l sin θ`` at
θ = 0.2 rad).  Measured per-step model error against the frictionless nominal step at each
transition's own pole mass (4000 safe transitions under sign(Kx) of the default artifact,
pole mass 0.08–0.12 per episode, δθ = δθ̇ = 0.01 on the policy input): max |g_ẋ| = 2.1e-3 m/s,
max |g_θ̇| = 3.7e-3 rad/s per step — the size of the pole-mass box's own effect on θ̇
(≈ ±5e-3 rad/s per step), so non-negligible, yet small enough that the plan certificate can
plausibly absorb the band.  ``μ_c = 0.02`` doubles both (4.3e-3, 7.2e-3) and gives a fitted
band max |μ| + βσ of 1.1e-2 / 1.7e-2 (β = 2.5); a config can choose it.
"""

from __future__ import annotations

import numpy as np
from gymnasium import logger
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from shieldkit.synthesis.errors import ConfigError

__all__ = ["DEFAULT_FRICTION", "CartPoleFriction", "friction_accelerations", "friction_step"]

#: (μ_c, μ_p in N·m·s) of the friction plant when a config does not give them
DEFAULT_FRICTION = (0.01, 0.0005)


def check_friction(name: str, value) -> float:
    """A finite friction coefficient ``>= 0`` (``ConfigError`` naming ``variant.<name>``)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"variant.{name}: must be a number >= 0, got {value!r}") from None
    if not (np.isfinite(v) and v >= 0):
        raise ConfigError(f"variant.{name}: must be a finite number >= 0, got {value!r}")
    return v


def _theta_acc(sintheta, costheta, theta_dot, force, s, mu_c, mu_p, gravity, masspole, length,
               total_mass, polemass_length):
    # Gymnasium's operation order at mu = 0 (module docstring)
    temp = (force + polemass_length * np.square(theta_dot) * (sintheta + mu_c * s * costheta)) / total_mass
    num = gravity * sintheta - costheta * (temp - mu_c * gravity * s) - mu_p * theta_dot / polemass_length
    return num / (length * (4.0 / 3.0 - masspole * (costheta * (costheta - mu_c * s)) / total_mass))


def friction_accelerations(theta, theta_dot, x_dot, force, mu_c: float, mu_p: float,
                           gravity=9.8, masscart=1.0, masspole=0.1, length=0.5):
    """``(x_acc, theta_acc, normal_force)`` of Florian's friction model; all arguments broadcast.

    Units: rad, rad/s, m/s, N; ``mu_c`` dimensionless, ``mu_p`` in N·m·s; ``length`` is the
    half-length.  Returns m/s², rad/s², N.
    """
    theta, theta_dot, x_dot, force = (np.asarray(a, dtype=float) for a in (theta, theta_dot, x_dot, force))
    total_mass = masspole + masscart
    polemass_length = masspole * length
    costheta, sintheta = np.cos(theta), np.sin(theta)
    sx = np.sign(x_dot)
    args = (mu_c, mu_p, gravity, masspole, length, total_mass, polemass_length)
    thetaacc = _theta_acc(sintheta, costheta, theta_dot, force, sx, *args)
    normal = total_mass * gravity - polemass_length * (thetaacc * sintheta + np.square(theta_dot) * costheta)
    flip = normal < 0
    if np.any(flip):  # the assumed sign of N_c was wrong: recompute with s = −sgn(ẋ)
        t2 = _theta_acc(sintheta, costheta, theta_dot, force, -sx, *args)
        n2 = total_mass * gravity - polemass_length * (t2 * sintheta + np.square(theta_dot) * costheta)
        thetaacc, normal = np.where(flip, t2, thetaacc), np.where(flip, n2, normal)
    s = np.sign(normal * x_dot)
    temp = (force + polemass_length * np.square(theta_dot) * sintheta) / total_mass
    xacc = temp - polemass_length * thetaacc * costheta / total_mass - mu_c * normal * s / total_mass
    return xacc, thetaacc, normal


def friction_step(states, force, mu_c: float, mu_p: float, tau: float = 0.02, **params) -> np.ndarray:
    """One explicit-Euler step ``(..., 4) → (..., 4)`` of the friction plant (params as
    :func:`friction_accelerations`; per-sample arrays broadcast against ``states[..., 0]``)."""
    s = np.asarray(states, dtype=float)
    x, x_dot, theta, theta_dot = np.moveaxis(s, -1, 0)
    xacc, thetaacc, _ = friction_accelerations(theta, theta_dot, x_dot, force, mu_c, mu_p, **params)
    return np.stack([x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot,
                     theta_dot + tau * thetaacc], axis=-1)


class CartPoleFriction(CartPoleEnv):
    """``CartPole-v1`` with cart Coulomb friction ``friction_cart`` (μ_c) and pole viscous
    friction ``friction_pole`` (μ_p); registered as ``shieldkit/CartPoleFriction-v0``.

    Same spaces, thresholds, rewards and termination as ``CartPoleEnv``; only the
    accelerations differ (module docstring).  ``μ_c = μ_p = 0`` reproduces Gymnasium's step
    bit for bit.  The physical attributes (``masspole``, ``length``, ...) are read at every
    step, so :class:`~shieldkit.safety.variants.ParameterMismatch` works on it.
    ``normal_force`` is the last step's N_c in N.
    """

    def __init__(self, sutton_barto_reward: bool = False, render_mode: str | None = None,
                 friction_cart: float = DEFAULT_FRICTION[0], friction_pole: float = DEFAULT_FRICTION[1]):
        super().__init__(sutton_barto_reward=sutton_barto_reward, render_mode=render_mode)
        self.friction_cart = check_friction("friction_cart", friction_cart)
        self.friction_pole = check_friction("friction_pole", friction_pole)
        self.normal_force = float("nan")

    def step(self, action):
        assert self.action_space.contains(action), f"{action!r} ({type(action)}) invalid"
        assert self.state is not None, "Call reset before using step method."
        x, x_dot, theta, theta_dot = self.state
        force = self.force_mag if action == 1 else -self.force_mag
        xacc, thetaacc, normal = friction_accelerations(
            theta, theta_dot, x_dot, force, self.friction_cart, self.friction_pole,
            gravity=self.gravity, masscart=self.masscart, masspole=self.masspole, length=self.length)
        self.normal_force = float(normal)
        if self.kinematics_integrator == "euler":
            x = x + self.tau * x_dot
            x_dot = x_dot + self.tau * xacc
            theta = theta + self.tau * theta_dot
            theta_dot = theta_dot + self.tau * thetaacc
        else:  # semi-implicit euler
            x_dot = x_dot + self.tau * xacc
            x = x + self.tau * x_dot
            theta_dot = theta_dot + self.tau * thetaacc
            theta = theta + self.tau * theta_dot
        self.state = np.array((x, x_dot, theta, theta_dot), dtype=np.float64)
        terminated = bool(x < -self.x_threshold or x > self.x_threshold
                          or theta < -self.theta_threshold_radians or theta > self.theta_threshold_radians)
        # reward and steps_beyond_terminated: as Gymnasium's CartPoleEnv.step
        if not terminated:
            reward = 0.0 if self._sutton_barto_reward else 1.0
        elif self.steps_beyond_terminated is None:
            self.steps_beyond_terminated = 0
            reward = -1.0 if self._sutton_barto_reward else 1.0
        else:
            if self.steps_beyond_terminated == 0:
                logger.warn("You are calling 'step()' even though this environment has already returned "
                            "terminated = True. You should always call 'reset()' once you receive "
                            "'terminated = True' -- any further steps are undefined behavior.")
            self.steps_beyond_terminated += 1
            reward = -1.0 if self._sutton_barto_reward else 0.0
        if self.render_mode == "human":
            self.render()
        return np.array(self.state, dtype=np.float32), reward, terminated, False, {}

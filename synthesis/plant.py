"""Cart-pole plant, identical to Gymnasium ``CartPole-v1``.

State ``x = [x, x_dot, theta, theta_dot]`` in (m, m/s, rad, rad/s); input is the
horizontal force ``u`` in N.  Sign convention (Gymnasium's): ``theta > 0`` means
the pole leans toward +x, and a positive force pushes the cart toward +x.  To
recover a pole leaning toward +x the cart must be pushed toward +x.

Two implementations of the same equations live here:

* casadi expressions, for exact Jacobians and the upright linearization;
* a numpy batch step, for the hot paths (certification grids, data collection).

They are tested equal to each other and to ``env.step``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from functools import lru_cache

import casadi as ca
import numpy as np

STATE_NAMES = ("x", "x_dot", "theta", "theta_dot")
STATE_DIM = 4


@dataclass(frozen=True)
class CartPoleParams:
    """Physical constants of ``CartPole-v1`` (SI units).

    ``length`` is the pole's half-length, as in Gymnasium.  ``force_mag`` is the
    magnitude of the discrete push; ``tau`` the Euler step in seconds.
    """

    gravity: float = 9.8
    masscart: float = 1.0
    masspole: float = 0.1
    length: float = 0.5
    force_mag: float = 10.0
    tau: float = 0.02
    x_threshold: float = 2.4
    theta_threshold: float = 12 * 2 * np.pi / 360  # 0.2095 rad: termination, not 0.418

    @property
    def total_mass(self) -> float:
        return self.masspole + self.masscart

    def with_(self, **changes: float) -> CartPoleParams:
        return replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


NOMINAL = CartPoleParams()


def action_to_force(action: np.ndarray | int, params: CartPoleParams = NOMINAL) -> np.ndarray:
    """Discrete action (0 = push -x, 1 = push +x) to force in N."""
    a = np.asarray(action)
    return np.where(a == 1, params.force_mag, -params.force_mag).astype(float)


def accelerations(
    theta: np.ndarray,
    theta_dot: np.ndarray,
    force: np.ndarray,
    gravity: float | np.ndarray = NOMINAL.gravity,
    masscart: float | np.ndarray = NOMINAL.masscart,
    masspole: float | np.ndarray = NOMINAL.masspole,
    length: float | np.ndarray = NOMINAL.length,
    lib=np,
):
    """Cart and pole accelerations ``(x_acc, theta_acc)`` of Gymnasium's model.

    Written once for numpy and casadi (``lib=ca``) so both share one formula,
    in the env's own operation order.  All arguments broadcast.
    """
    total_mass = masspole + masscart
    polemass_length = masspole * length
    costheta = lib.cos(theta)
    sintheta = lib.sin(theta)
    temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
    thetaacc = (gravity * sintheta - costheta * temp) / (
        length * (4.0 / 3.0 - masspole * costheta**2 / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    return xacc, thetaacc


def _param_kwargs(params: CartPoleParams) -> dict[str, float]:
    return dict(
        gravity=params.gravity,
        masscart=params.masscart,
        masspole=params.masspole,
        length=params.length,
    )


def step(
    states: np.ndarray, force: np.ndarray, params: CartPoleParams = NOMINAL, **overrides
) -> np.ndarray:
    """One explicit-Euler step of ``CartPole-v1`` on a batch.

    Args:
        states: ``(..., 4)`` states.
        force: ``(...)`` force in N (already scaled; see :func:`action_to_force`).
        params: plant constants.
        overrides: per-sample arrays for ``masspole``, ``length``, ``masscart`` or
            ``gravity`` that broadcast against ``states[..., 0]`` (parameter sweeps).

    Returns:
        ``(..., 4)`` next states, in the env's update order (positions use the
        old velocities).
    """
    s = np.asarray(states, dtype=float)
    kw = _param_kwargs(params)
    kw.update(overrides)
    x, x_dot, theta, theta_dot = np.moveaxis(s, -1, 0)
    xacc, thetaacc = accelerations(theta, theta_dot, np.asarray(force, dtype=float), **kw)
    tau = params.tau
    return np.stack(
        [x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot, theta_dot + tau * thetaacc],
        axis=-1,
    )


def continuous_rhs(states: np.ndarray, force: np.ndarray, params: CartPoleParams = NOMINAL):
    """Continuous-time vector field ``dx/dt``, batch ``(..., 4)``."""
    s = np.asarray(states, dtype=float)
    x, x_dot, theta, theta_dot = np.moveaxis(s, -1, 0)
    xacc, thetaacc = accelerations(theta, theta_dot, np.asarray(force, float), **_param_kwargs(params))
    return np.stack([x_dot, xacc, theta_dot, thetaacc], axis=-1)


def is_terminal(states: np.ndarray, params: CartPoleParams = NOMINAL) -> np.ndarray:
    """Gymnasium's termination test on a batch ``(..., 4)``."""
    s = np.asarray(states, dtype=float)
    return (np.abs(s[..., 0]) > params.x_threshold) | (np.abs(s[..., 2]) > params.theta_threshold)


# --------------------------------------------------------------------------- casadi


@dataclass(frozen=True)
class SymbolicCartPole:
    """casadi functions of the plant.

    ``f(x, u, p)`` is the continuous vector field, ``step(x, u, p)`` the Euler
    step, and ``jac_x``/``jac_u`` their Jacobians (continuous time); the
    ``step_jac_x`` / ``step_jac_u`` are the discrete-step Jacobians.
    ``p = [gravity, masscart, masspole, length]``.
    """

    f: ca.Function
    step: ca.Function
    jac_x: ca.Function
    jac_u: ca.Function
    step_jac_x: ca.Function
    step_jac_u: ca.Function


@lru_cache(maxsize=8)
def symbolic(tau: float = NOMINAL.tau) -> SymbolicCartPole:
    """Build (and cache) the casadi model for Euler step ``tau``."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", 4)
    xacc, thetaacc = accelerations(
        x[2], x[3], u, gravity=p[0], masscart=p[1], masspole=p[2], length=p[3], lib=ca
    )
    rhs = ca.vertcat(x[1], xacc, x[3], thetaacc)
    nxt = ca.vertcat(x[0] + tau * x[1], x[1] + tau * xacc, x[2] + tau * x[3], x[3] + tau * thetaacc)
    return SymbolicCartPole(
        f=ca.Function("f", [x, u, p], [rhs]),
        step=ca.Function("step", [x, u, p], [nxt]),
        jac_x=ca.Function("jac_x", [x, u, p], [ca.jacobian(rhs, x)]),
        jac_u=ca.Function("jac_u", [x, u, p], [ca.jacobian(rhs, u)]),
        step_jac_x=ca.Function("step_jac_x", [x, u, p], [ca.jacobian(nxt, x)]),
        step_jac_u=ca.Function("step_jac_u", [x, u, p], [ca.jacobian(nxt, u)]),
    )


def param_vector(params: CartPoleParams = NOMINAL) -> np.ndarray:
    return np.array([params.gravity, params.masscart, params.masspole, params.length])


def jacobians(
    state: np.ndarray, force: float = 0.0, params: CartPoleParams = NOMINAL
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time Jacobians ``(A, B)`` = (df/dx (4, 4), df/du (4, 1)) at a point."""
    sym = symbolic(params.tau)
    pv = param_vector(params)
    a = np.array(sym.jac_x(state, force, pv), dtype=float)
    b = np.array(sym.jac_u(state, force, pv), dtype=float).reshape(4, 1)
    return a, b


def linearize_upright(params: CartPoleParams = NOMINAL) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time ``(A, B)`` at the upright equilibrium, zero force."""
    return jacobians(np.zeros(4), 0.0, params)


def step_jacobian_batch(
    states: np.ndarray, force: np.ndarray, params: CartPoleParams = NOMINAL
) -> np.ndarray:
    """Discrete-step Jacobians ``d step / d x`` on a batch: ``(N, 4, 4)``.

    Uses casadi's ``map`` so the batch is evaluated in C, not a Python loop.
    """
    sym = symbolic(params.tau)
    s = np.atleast_2d(np.asarray(states, float))
    n = s.shape[0]
    u = np.broadcast_to(np.asarray(force, float), (n,))
    pv = np.tile(param_vector(params)[:, None], (1, n))
    out = np.array(sym.step_jac_x.map(n)(s.T, u[None, :], pv), dtype=float)  # (4, 4n)
    return out.reshape(4, n, 4).transpose(1, 0, 2)

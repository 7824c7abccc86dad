"""Safe transition collection on a true-plant variant, and model-error targets (DESIGN §6).

Data are collected with the backup policy plus bounded exploration, from starts
inside the ellipsoid ``E = {x : xᵀ P x ≤ c}``.  The recorded states are the
*true* states (``env.unwrapped.state``, float64) before and after each step,
whatever sensor noise the policy sees.

**Which force goes into ``Z``.**  ``force="commanded"`` (default) records the
force the controller commands through the nominal action map: ``±10 N`` for a
discrete action (``action_to_force`` at the nominal parameters) or the clipped
continuous action.  ``force="applied"`` records the force that actually entered
the dynamics (``sign × env.unwrapped.force_mag``, i.e. including a force-gain
mismatch).  The certificate evaluates the band at the commanded forces
(``certify_discrete(forces=(-10, 10))``), so only the commanded convention puts
a force-gain error into the model error ``g``; with ``"applied"`` a pure
force-gain mismatch gives ``g ≡ 0`` and the band is blind to it.  Both agree
when ``force_gain = 1``.

**Which model the targets are errors of.**  ``model_error_targets(..., per_transition=
info["params"])`` subtracts the nominal step at *each transition's own* physical
parameters (e.g. the pole mass ParameterMismatch drew for that episode).  The
certificate covers the parameter box with interval arithmetic, so the GP then only
carries what the parametric model lacks (e.g. friction, DESIGN §6 / issue 8 §3) and the
two error sources are not counted twice.  :func:`collect_model_errors` is the whole
recipe in one call.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shieldkit.synthesis import plant
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams

__all__ = ["collect_model_errors", "collect_transitions", "model_error_targets", "linear_backup",
           "sample_in_ellipsoid"]

#: the recorded parameters that :func:`model_error_targets` may take per transition
PER_TRANSITION_KEYS = ("masspole", "length", "masscart")


def linear_backup(K, continuous: bool = False, max_force: float = 10.0) -> Callable:
    """Backup policy from a linear law ``u = K x``.

    Discrete: action 1 (push +x) when ``K x > 0`` else 0 (the bang-bang ``sign(Kx)``).
    Continuous: ``clip(K x, −max_force, max_force)`` as a ``(1,)`` float32 action.
    """
    k = np.asarray(K, dtype=float).reshape(-1)
    if k.shape != (4,):
        raise ConfigError(f"backup.K: expected 4 gains, got shape {np.shape(K)}")

    if continuous:
        def policy(obs):
            u = float(k @ np.asarray(obs, float))
            return np.array([np.clip(u, -max_force, max_force)], dtype=np.float32)
    else:
        def policy(obs):
            return int(k @ np.asarray(obs, float) > 0)
    return policy


def sample_in_ellipsoid(P, c: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform in ``{x : xᵀ P x ≤ c}`` (P symmetric positive definite)."""
    pm = np.asarray(P, float)
    if pm.shape != (4, 4) or not np.allclose(pm, pm.T, atol=1e-10 * max(1.0, np.abs(pm).max())):
        raise ConfigError(f"collect.ellipsoid.P: must be a symmetric (4, 4) matrix, got {pm.shape}")
    if not (np.isfinite(c) and c > 0):
        raise ConfigError(f"collect.ellipsoid.c: must be positive, got {c!r}")
    try:
        low = np.linalg.cholesky(pm)
    except np.linalg.LinAlgError:
        raise ConfigError("collect.ellipsoid.P: must be positive definite") from None
    y = rng.normal(size=(n, 4))
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    y *= rng.uniform(size=(n, 1)) ** 0.25
    # P = L Lᵀ, x = sqrt(c) L⁻ᵀ y  =>  xᵀ P x = c |y|²
    return np.sqrt(c) * np.linalg.solve(low.T, y.T).T


def _observation_of(env: gym.Env, state: np.ndarray):
    """The observation the wrapper chain would emit for ``state`` (after a state override)."""
    chain = []
    e = env
    while isinstance(e, gym.Wrapper):
        chain.append(e)
        e = e.env
    obs = np.array(state, dtype=np.float32)
    for w in reversed(chain):  # innermost first
        if isinstance(w, gym.ObservationWrapper):
            obs = w.observation(obs)
    return obs


def collect_transitions(
    env_factory: Callable[[], gym.Env] | gym.Env,
    policy: Callable,
    n_steps: int,
    starts_in_ellipsoid: tuple | None = None,
    exploration: float = 0.1,
    seed: int = 0,
    force: str = "commanded",
    policy_input: str = "observation",
    return_info: bool = False,
    zero_velocity_probes: float = 0.0,
):
    """Collect ``n_steps`` transitions from a true-plant variant.

    Args:
        env_factory: a callable returning the env (or an env instance).
        policy: ``policy(obs) -> action`` (the backup); sees the observation
            (noisy if the env has :class:`SensorNoise`) or, with
            ``policy_input="state"``, the true state.
        n_steps: number of transitions.
        starts_in_ellipsoid: ``(P, c)``: every episode starts at a point drawn
            uniformly in ``{xᵀ P x ≤ c}`` (non-terminal), set through
            ``env.unwrapped.state`` after ``reset``; the episode is reset as soon
            as the true state leaves the ellipsoid.  ``None``: Gymnasium's own
            initial states, reset only on termination / truncation.
        exploration: in [0, 1].  Discrete actions: probability of taking the
            other action.  Continuous: uniform force noise of at most
            ``exploration × max_force``, then clipped to the action box.
        seed: seeds the env (first reset) and the exploration / start draws.
        force: ``"commanded"`` (default) or ``"applied"``; see the module doc.
        return_info: also return ``{"episode": (N,), "params": {name: (N,)}, "n_episodes"}``.
        zero_velocity_probes: in [0, 1), the fraction of the ``n_steps`` transitions that are
            one-step probes from a state with ``ẋ = 0`` exactly (drawn in the ellipsoid, ẋ set
            to 0, kept if still inside it and non-terminal; needs ``starts_in_ellipsoid``): the
            feature ``sgn(ẋ)`` of :mod:`~shieldkit.safety.gp_features` takes the value 0 there,
            where a Coulomb friction vanishes, and a band asserted at ``sgn(ẋ) = 0`` needs data
            at it.  The probes are the last rows, one episode each.

    Returns:
        ``Z`` (N, 5) = ``[x, u]`` with x the true state, and ``X_next`` (N, 4) true
        next states (float64).  Transitions that end in termination or outside
        the ellipsoid are kept (they are valid dynamics samples).
    """
    if not (isinstance(n_steps, int | np.integer) and n_steps > 0):
        raise ConfigError(f"collect.n_steps: must be a positive integer, got {n_steps!r}")
    if not (0.0 <= float(exploration) <= 1.0):
        raise ConfigError(f"collect.exploration: must lie in [0, 1], got {exploration!r}")
    if force not in ("commanded", "applied"):
        raise ConfigError(f"collect.force: 'commanded' or 'applied', got {force!r}")
    if not (0.0 <= float(zero_velocity_probes) < 1.0):
        raise ConfigError(f"collect.zero_velocity_probes: must lie in [0, 1), got {zero_velocity_probes!r}")
    if zero_velocity_probes > 0 and starts_in_ellipsoid is None:
        raise ConfigError("collect.zero_velocity_probes: needs starts_in_ellipsoid (the probes start in it)")
    if policy_input not in ("observation", "state"):
        raise ConfigError(f"collect.policy_input: 'observation' or 'state', got {policy_input!r}")
    env = env_factory if isinstance(env_factory, gym.Env) else env_factory()
    base = env.unwrapped
    continuous = isinstance(env.action_space, spaces.Box)
    if continuous:
        max_force = float(np.asarray(env.action_space.high).reshape(-1)[0])
    rng = np.random.default_rng(seed)
    ell = None
    if starts_in_ellipsoid is not None:
        P, c = starts_in_ellipsoid
        P = np.asarray(P, float)
        c = float(c)
        sample_in_ellipsoid(P, c, 1, np.random.default_rng(0))  # validates P, c
        ell = (P, c)
    thresholds = CartPoleParams(x_threshold=float(base.x_threshold),
                                theta_threshold=float(base.theta_threshold_radians))

    def start(first: bool, zero_xdot: bool = False):
        obs, _ = env.reset(seed=int(seed) if first else None)
        if ell is None:
            return obs
        for _ in range(1000):
            x0 = sample_in_ellipsoid(ell[0], ell[1], 1, rng)[0]
            if zero_xdot:
                x0[1] = 0.0
                if float(x0 @ ell[0] @ x0) > ell[1]:
                    continue
            if not plant.is_terminal(x0, thresholds):
                base.state = x0.astype(np.float64)
                return _observation_of(env, base.state)
        raise ConfigError("collect.ellipsoid: no non-terminal start found in 1000 draws; "
                          "the ellipsoid lies outside the state constraints")

    Z = np.empty((n_steps, 5))
    X_next = np.empty((n_steps, 4))
    episode = np.empty(n_steps, dtype=np.int64)
    pnames = ("masspole", "length", "masscart", "force_mag")
    params = {k: np.empty(n_steps) for k in pnames}
    ep = 0
    obs = start(True)
    n_main = n_steps - int(round(float(zero_velocity_probes) * n_steps))
    for t in range(n_steps):
        if t >= n_main:  # a one-step probe from ẋ = 0 (its own episode)
            ep += int(t > 0)
            obs = start(t == 0, zero_xdot=True)
        s = np.array(base.state, dtype=np.float64)
        a = policy(s.copy() if policy_input == "state" else obs)
        if continuous:
            a = np.asarray(a, dtype=np.float64).reshape(-1)
            if exploration > 0:
                a = a + rng.uniform(-exploration * max_force, exploration * max_force, a.shape)
            a = np.clip(a, -max_force, max_force).astype(np.float32)
            commanded = float(a[0])
            applied = float(base.applied_force(a)) if hasattr(base, "applied_force") else commanded
        else:
            a = int(np.asarray(a).reshape(-1)[0])
            if exploration > 0 and rng.uniform() < exploration:
                a = 1 - a
            commanded = float(plant.action_to_force(a, NOMINAL))
            applied = float(base.force_mag if a == 1 else -base.force_mag)
        for k in pnames:
            params[k][t] = float(getattr(base, k))
        obs, _, terminated, truncated, _ = env.step(a)
        s_next = np.array(base.state, dtype=np.float64)
        Z[t, :4] = s
        Z[t, 4] = commanded if force == "commanded" else applied
        X_next[t] = s_next
        episode[t] = ep
        left = ell is not None and float(s_next @ ell[0] @ s_next) > ell[1]
        if t + 1 >= n_main:
            continue  # the probes restart themselves
        if terminated or truncated or left:
            ep += 1
            if t + 1 < n_steps:
                obs = start(False)
    if return_info:
        return Z, X_next, {"episode": episode, "params": params, "n_episodes": int(np.unique(episode).size)}
    return Z, X_next


def model_error_targets(
    Z: np.ndarray, X_next: np.ndarray, nominal_params: CartPoleParams = NOMINAL,
    per_transition: dict | None = None,
) -> np.ndarray:
    """``G = x⁺ − h(x, u)`` with ``h = plant.step``: (N, 4).

    ``h`` is at ``nominal_params``, except for the keys of ``per_transition`` among
    ``PER_TRANSITION_KEYS`` (``masspole``, ``length``, ``masscart``: (N,) arrays, e.g.
    ``collect_transitions(..., return_info=True)[2]["params"]``), which are taken per row;
    other keys (``force_mag``) are ignored (the force in ``Z`` already fixes the input).
    """
    z = np.asarray(Z, dtype=float)
    xn = np.asarray(X_next, dtype=float)
    if z.ndim != 2 or z.shape[1] != 5:
        raise ConfigError(f"model_error_targets: Z must be (N, 5) = [x, u], got {z.shape}")
    if xn.shape != (z.shape[0], 4):
        raise ConfigError(
            f"model_error_targets: X_next must be ({z.shape[0]}, 4), got {xn.shape}"
        )
    overrides = {}
    for k in PER_TRANSITION_KEYS:
        if per_transition is not None and k in per_transition:
            v = np.asarray(per_transition[k], dtype=float)
            if v.shape != (z.shape[0],) or not (np.all(np.isfinite(v)) and np.all(v > 0)):
                raise ConfigError(f"model_error_targets: per_transition[{k!r}] must be ({z.shape[0]},) "
                                  f"positive finite values, got shape {v.shape}")
            overrides[k] = v
    return xn - plant.step(z[:, :4], z[:, 4], nominal_params, **overrides)


def collect_model_errors(variant: dict, K, n_steps: int, starts_in_ellipsoid: tuple,
                         exploration: float = 0.1, seed: int = 0,
                         nominal_params: CartPoleParams = NOMINAL, policy_input: str = "observation",
                         zero_velocity_probes: float = 0.0):
    """Safe data on a true-plant variant and its model errors, in one call.

    ``variant``: a :func:`~shieldkit.safety.variants.make_true_plant` mapping (e.g.
    ``{"friction_cart": 0.02, "friction_pole": 5e-4, "masspole": [0.08, 0.12],
    "noise": [0, 0, 0.01, 0.01], "noise_seed": 0}``: pole mass drawn per episode, the
    linear backup ``sign(K x)`` acting on the noisy observation).  Returns ``(Z (N, 5),
    X_next (N, 4), G (N, 4), info)`` with ``G`` the errors against the nominal step at each
    transition's own parameters (module doc) and ``info`` as ``collect_transitions``'s.
    ``zero_velocity_probes``: the fraction of one-step probes from ``ẋ = 0`` (``collect_transitions``).
    """
    from shieldkit.safety.variants import make_true_plant

    cfg = dict(variant)
    Z, Xn, info = collect_transitions(
        lambda: make_true_plant(cfg), linear_backup(K, continuous=bool(cfg.get("continuous", False))),
        n_steps, starts_in_ellipsoid=starts_in_ellipsoid, exploration=exploration, seed=seed,
        policy_input=policy_input, return_info=True, zero_velocity_probes=zero_velocity_probes)
    G = model_error_targets(Z, Xn, nominal_params, per_transition=info["params"])
    return Z, Xn, G, info

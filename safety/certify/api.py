r"""Entry points of the grid certificate (semantics: :mod:`shieldkit.safety.certify`).

``certify_discrete`` (per-cell constant-action table), ``certify_policy`` (a given policy's
action sets), ``certify_saturated_linear`` (u = clip(K m, ±u_max), with the continuous
shield's radius) and ``certify_generic`` (any x⁺ = step_fn(x, u)).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from shieldkit.safety.certify.driver import run_certification, to_result
from shieldkit.safety.certify.geometry import (
    cartpole_state_bounds,
    constraint_level,
    grid_level,
    neighbour_radius,
    resolve_transform,
)
from shieldkit.safety.certify.models import GenericStep
from shieldkit.safety.certify.radius import continuous_radius
from shieldkit.safety.certify.result import CertificateResult
from shieldkit.safety.certify.tables import cartpole_model
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import CartPoleParams
from shieldkit.synthesis.validate import check_noise, check_P


def certify_discrete(
    P, grid: Grid, forces=(-10.0, 10.0), plant=CartPoleParams, param_box=None, gp=None, noise=None,
    c_max=None, refine: int = 2, backend: str = "local", n_workers: int = 2, ray_address: str | None = None,
    chunk_size: int = 65_536, require_nonempty: bool = False, n_param: int = 5, state_bounds=None,
    max_refine: int = 200_000, transform=None,
) -> CertificateResult:
    """Certify invariance of V(c_n) under a per-cell constant-action table (module docstring).

    Args:
        P: (4, 4) Lyapunov matrix.  grid: the cell grid (see :func:`certification_grid`).
        forces: nominal force of each discrete action (action a ↔ forces[a]; default 0 = −10 N).
        plant: :class:`CartPoleParams` (class → nominal) — the nominal model h.
        param_box: intervals of the true parameters, keys in ``PARAM_NAMES``
            (``force_gain`` multiplies the force).  gp: band with ``predict``/``beta``/
            ``feature_index`` or None (then the parameter worst case is the model error).
        noise: (4,) sensor-noise bound δ.  c_max: optional cap on the level.
        refine: adaptive refinement levels.  backend/n_workers/ray_address: see backends.
        require_nonempty: raise :class:`CertificationError` instead of returning c_n = 0.
    """
    t0 = time.perf_counter()
    P = check_P(P, 4)
    noise = check_noise(noise, 4)
    forces = np.asarray(forces, float).ravel()
    if forces.size < 1 or forces.size > 8:
        raise ConfigError(f"forces: need 1 to 8 discrete actions, got {forces.size}")
    T = resolve_transform(transform, P)
    ctx, params, abar_x = cartpole_model(P, grid, forces, plant, param_box, gp, noise, n_param, refine,
                                        T=T)
    timing = {"bounds_s": time.perf_counter() - t0}
    sb = cartpole_state_bounds(params) if state_bounds is None else state_bounds
    c_cap = min(constraint_level(P, sb), grid_level(ctx.P, grid, ctx.noise), np.inf if c_max is None else float(c_max))
    nbr = neighbour_radius(grid, ctx.noise)
    out, info, L_pi = run_certification(ctx, grid, nbr, refine, backend, n_workers, ray_address, chunk_size,
                                         c_cap, require_nonempty, max_refine=max_refine, timing=timing)
    info["param_box"] = {k: list(v) for k, v in (param_box or {}).items()}
    return to_result(P, grid, noise, forces, out, info, timing, 0.0, abar_x, T=T)


def certify_policy(
    P, grid: Grid, policy_action_sets, forces=(-10.0, 10.0), plant=CartPoleParams, param_box=None, gp=None,
    noise=None, c_max=None, refine: int = 1, backend: str = "local", n_workers: int = 2, ray_address=None,
    chunk_size: int = 65_536, require_nonempty: bool = False, n_param: int = 5, state_bounds=None,
    L_pi: float = 0.0, max_refine: int = 200_000, transform=None,
) -> CertificateResult:
    """Certify a given policy: measured cell m passes iff EVERY action in its set keeps V(c) invariant.

    ``policy_action_sets``: (cells, k) bool, the actions the policy may take on measured states
    in each cell (e.g. :func:`linear_policy_action_sets`).
    """
    t0 = time.perf_counter()
    P = check_P(P, 4)
    noise = check_noise(noise, 4)
    forces = np.asarray(forces, float).ravel()
    sets = np.asarray(policy_action_sets, bool)
    if sets.shape != (grid.n_cells, forces.size):
        raise ConfigError(f"policy_action_sets: expected shape {(grid.n_cells, forces.size)}, got {sets.shape}")
    T = resolve_transform(transform, P)
    ctx, params, abar_x = cartpole_model(P, grid, forces, plant, param_box, gp, noise, n_param, refine, T=T)
    timing = {"bounds_s": time.perf_counter() - t0}
    sb = cartpole_state_bounds(params) if state_bounds is None else state_bounds
    c_cap = min(constraint_level(P, sb), grid_level(ctx.P, grid, ctx.noise), np.inf if c_max is None else float(c_max))
    nbr = neighbour_radius(grid, ctx.noise)
    out, info, _ = run_certification(ctx, grid, nbr, refine, backend, n_workers, ray_address, chunk_size, c_cap,
                                      require_nonempty, action_sets=sets, max_refine=max_refine, timing=timing)
    info["param_box"] = {k: list(v) for k, v in (param_box or {}).items()}
    return to_result(P, grid, noise, forces, out, info, timing, L_pi, abar_x, P_kind="policy", T=T)


def certify_saturated_linear(
    P, K, u_max: float, grid: Grid, plant=CartPoleParams, param_box=None, gp=None, noise=None, c_max=None,
    refine: int = 1, backend: str = "local", n_workers: int = 2, ray_address=None, chunk_size: int = 65_536,
    require_nonempty: bool = False, n_param: int = 5, state_bounds=None, max_refine: int = 200_000,
    transform=None, radius: bool = True,
) -> CertificateResult:
    """Continuous-force variant: invariance of V(c_n) under u = clip(K m, ±u_max), m the measured state.

    The result has one action column (index 0 = the saturated linear law).  ``transform``
    ("cholesky" recommended, or a matrix T) states the grid in y = T x (build it with
    ``certification_grid(P, noise, cells, transform="cholesky")``).  ``radius``: also compute
    the per-cell error radius of the continuous shield (``cell_radius``, docs/artifact.md).
    """
    t0 = time.perf_counter()
    P = check_P(P, 4)
    noise = check_noise(noise, 4)
    if not u_max > 0:
        raise ConfigError(f"u_max: must be positive, got {u_max}")
    T = resolve_transform(transform, P)
    ctx, params, abar_x = cartpole_model(P, grid, (0.0,), plant, param_box, gp, noise, n_param, refine,
                                        kind="saturated", K=K, u_max=u_max, T=T)
    timing = {"bounds_s": time.perf_counter() - t0}
    sb = cartpole_state_bounds(params) if state_bounds is None else state_bounds
    c_cap = min(constraint_level(P, sb), grid_level(ctx.P, grid, ctx.noise),
                np.inf if c_max is None else float(c_max))
    nbr = (0,) * 4  # the noise enters through the input: no neighbour search
    out, info, _ = run_certification(ctx, grid, nbr, refine, backend, n_workers, ray_address, chunk_size, c_cap,
                                      require_nonempty, max_refine=max_refine, timing=timing)
    info["param_box"] = {k: list(v) for k, v in (param_box or {}).items()}
    res = to_result(P, grid, noise, (0.0,), out, info, timing, float(np.linalg.norm(np.asarray(K, float), 2)),
                  abar_x, P_kind="saturated-linear", T=T)
    if radius:
        t3 = time.perf_counter()
        rad, rinfo = continuous_radius(res, ctx, params, param_box, gp, K, u_max, n_param, chunk_size)
        timing["radius_s"] = time.perf_counter() - t3
        res = replace(res, cell_radius=rad, info={**res.info, **rinfo})
    return res




def certify_generic(
    P, grid: Grid, step_fn, forces, abar, noise=None, model_error=None, state_bounds=None, c_max=None,
    refine: int = 1, chunk_size: int = 65_536, require_nonempty: bool = False, action_sets=None,
    backend: str = "local", n_workers: int = 1,
) -> CertificateResult:
    """Same certificate for any discrete system x⁺ = step_fn(x, u) (batch (N, d), (N,) → (N, d)).

    ``abar``: (d, d) sound bound of |∂step/∂x − I| over the grid box; ``model_error``:
    optional (states, forces) → (N, d) bound of |f_true − step_fn| at the given points.
    Used by the exact small-case tests and by other plants.
    """
    t0 = time.perf_counter()
    P = np.atleast_2d(np.asarray(P, float))
    d = grid.dim
    P = check_P(P, d)
    noise = check_noise(noise, d)
    forces = np.asarray(forces, float).ravel()
    ab = np.asarray(abar, float).reshape(1, 1, d, d)
    ctx = GenericStep(P=P, absP=np.abs(P), lo=grid.lo, hi=grid.hi, shape=grid.shape, noise=noise, abar=ab,
                      forces=forces, step_fn=step_fn, model_error=model_error)
    timing = {"bounds_s": time.perf_counter() - t0}
    sb = {} if state_bounds is None else state_bounds
    c_cap = min(constraint_level(P, sb), grid_level(P, grid, noise), np.inf if c_max is None else float(c_max))
    nbr = neighbour_radius(grid, noise)
    sets = None if action_sets is None else np.asarray(action_sets, bool)
    out, info, _ = run_certification(ctx, grid, nbr, refine, backend, n_workers, None, chunk_size, c_cap,
                                      require_nonempty, action_sets=sets, timing=timing)
    return to_result(P, grid, noise, forces, out, info, timing, 0.0, ab)

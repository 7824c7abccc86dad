r"""Entry points of the grid certificate (semantics: :mod:`shieldkit.safety.certify`).

The core is :func:`certify` on two small frozen dataclasses: a :class:`CertificationProblem`
(what is certified: P, grid, plant, uncertainty, noise, level cap, coordinates) and
:class:`ExecutionOptions` (how: refinement, chunking, backend).  The keyword functions are
thin conveniences that build them:

``certify_discrete`` (per-cell constant-action table), ``certify_policy`` (a given policy's
action sets), ``certify_saturated_linear`` (u = clip(K m, ±u_max), with the continuous
shield's radius) and ``certify_generic`` (any x⁺ = step_fn(x, u)).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from shieldkit.safety.certify.driver import run_certification, to_result
from shieldkit.safety.certify.fp import FP_FLOOR, SLACK, observation_rounding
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


@dataclass(frozen=True)
class CertificationProblem:
    """What a cart-pole certificate is about.

    Args:
        P: (4, 4) Lyapunov matrix.  grid: the cell grid (see :func:`certification_grid`).
        forces: nominal force of each discrete action (action a ↔ forces[a]); unused by the
            saturated law.
        plant: the nominal model h (None = CartPole-v1's constants).
        param_box: intervals of the true parameters, keys in ``PARAM_NAMES`` (``force_gain``
            multiplies the force); they enter every bound as intervals.
        model_error: None (robust: the parameter box is the whole model error) or the additive
            per-step bound ``model_error(lo (n, 4), hi (n, 4), force) -> (n, 4)`` ≥ |x⁺ − step(x,
            u; p)| for every x in the state box [lo, hi] (CONTRACTS I1: the GP band's rigorous
            |μ| + βσ); the model error is then the parameter box ⊕ this bound.  ``force`` is the
            (n,) commanded force of a discrete action; the saturated law calls
            ``model_error(lo, hi, f_lo, force_hi=f_hi)`` with every input it can apply on the
            cell in [f_lo, f_hi] (``functools.partial(band_upper, band)`` fits both).
        gp: deprecated spelling: a GP band object, turned into ``model_error`` with
            :func:`shieldkit.safety.gp_enclosure.band_upper` (G1); not both.
        noise: (4,) sensor-noise bound δ.  c_max: optional cap on the level.
        state_bounds: {index: bound} constraints (None = CartPole-v1's termination box).
        n_param: parameter sub-boxes per uncertain axis.  transform: grid coordinates
            (None, "cholesky" or a (4, 4) matrix).
        float32_obs: add the float32 rounding of the observation to δ (Gymnasium returns float32).
    """

    P: np.ndarray
    grid: Grid
    forces: tuple = (-10.0, 10.0)
    plant: CartPoleParams | None = None
    param_box: dict | None = None
    gp: object | None = None
    noise: np.ndarray | None = None
    c_max: float | None = None
    state_bounds: dict | None = None
    n_param: int = 2
    transform: object | None = None
    model_error: object | None = None
    float32_obs: bool = True


@dataclass(frozen=True)
class ExecutionOptions:
    """How a certificate is computed (results do not depend on backend, workers or chunk size)."""

    refine: int = 2
    max_refine: int = 200_000
    backend: str = "local"
    n_workers: int = 2
    ray_address: str | None = None
    chunk_size: int = 32_768
    require_nonempty: bool = False


@dataclass(frozen=True)
class _Law:
    """The backup being certified: a table (``sets`` None), a policy's action sets, or clip(K m)."""

    kind: str = "table"  # "table" | "policy" | "saturated-linear"
    sets: np.ndarray | None = None
    K: np.ndarray | None = None
    u_max: float = 0.0
    L_pi: float = 0.0
    radius: bool = True
    extra: dict = field(default_factory=dict)


def _model_error(model_error, gp):
    """The additive model-error callable (or None = robust); a GP band object is adapted via G1's enclosure."""
    if model_error is not None and gp is not None:
        raise ConfigError("model_error and gp: give one of them (gp is turned into a model_error)")
    if gp is None:
        return model_error
    try:
        from shieldkit.safety.gp_enclosure import band_upper
    except ImportError as exc:  # pragma: no cover - depends on the GP enclosure module being present
        raise ConfigError("gp: the certificates need the GP band's rigorous box enclosure "
                          "(shieldkit.safety.gp_enclosure.band_upper); pass model_error=... instead") from exc
    return _BandError(gp, band_upper)


@dataclass(frozen=True)
class _BandError:
    """model_error from a GP band: |μ| + βσ enclosed over the cell's state box (picklable)."""

    band: object
    fn: object

    def __call__(self, lo, hi, force, force_hi=None):
        return self.fn(self.band, lo, hi, force, force_hi=force_hi)


def observation_terms(grid: Grid, T, noise, float32_obs: bool, saturated: bool):
    """(noise_x, noise_grid, hpad, rounding): the measurement-error terms of a certificate.

    rounding (4,): float32 rounding of an observation of a state in the grid box (:mod:`.fp`).
    Saturated law: the measurement enters through the input only, noise_x = δ + rounding.
    Table: a component with noise gets δ + rounding in the neighbour search; the rounding of a
    noise-free component (grid coordinates) widens every true cell instead (``hpad``), so it adds
    no neighbours.  ``hpad`` also carries the float floor of the cell geometry (FP_FLOOR).
    """
    Tm = np.eye(4) if T is None else np.asarray(T, float)
    Ti = np.linalg.inv(Tm)
    c, hw = (grid.lo + grid.hi) / 2, (grid.hi - grid.lo) / 2
    xmax = np.abs(Ti @ c) + np.abs(Ti) @ hw + noise
    rounding = observation_rounding(xmax, noise) if float32_obs else np.zeros(4)
    geom = FP_FLOOR * (1 + np.maximum(np.abs(grid.lo), np.abs(grid.hi)))
    if saturated:
        noise_x = noise + rounding
        return noise_x, np.abs(Tm) @ noise_x, geom, rounding
    ny, ry = np.abs(Tm) @ noise, np.abs(Tm) @ rounding
    noise_g = np.where(ny > 0, ny + ry, 0.0)
    hpad = np.where(ny > 0, 0.0, ry) + geom
    return noise + rounding, noise_g, hpad, rounding


def certify(problem: CertificationProblem, options: ExecutionOptions = ExecutionOptions(),
            law: _Law = _Law()) -> CertificateResult:
    """Certify a cart-pole problem (the one preamble of every cart-pole entry point)."""
    t0 = time.perf_counter()
    pr, op = problem, options
    P = check_P(pr.P, 4)
    noise = check_noise(pr.noise, 4)
    grid = pr.grid
    saturated = law.kind == "saturated-linear"
    forces = (0.0,) if saturated else np.asarray(pr.forces, float).ravel()
    if not saturated and not 1 <= forces.size <= 8:
        raise ConfigError(f"forces: need 1 to 8 discrete actions, got {forces.size}")
    if saturated and not law.u_max > 0:
        raise ConfigError(f"u_max: must be positive, got {law.u_max}")
    if law.sets is not None and law.sets.shape != (grid.n_cells, forces.size):
        raise ConfigError(f"policy_action_sets: expected shape {(grid.n_cells, forces.size)}, got {law.sets.shape}")
    T = resolve_transform(pr.transform, P)
    me = _model_error(pr.model_error, pr.gp)
    noise_x, noise_g, hpad, rounding = observation_terms(grid, T, noise, pr.float32_obs, saturated)
    ctx, params, abar_x = cartpole_model(P, grid, forces, pr.plant, pr.param_box, me, noise_x, pr.n_param,
                                         op.refine, kind="saturated" if saturated else "cartpole", K=law.K,
                                         u_max=law.u_max, T=T, noise_grid=noise_g, hpad=hpad)
    timing = {"bounds_s": time.perf_counter() - t0}
    sb = cartpole_state_bounds(params) if pr.state_bounds is None else pr.state_bounds
    c_cap = min(constraint_level(P, sb), grid_level(ctx.P, grid, ctx.noise + hpad),
                np.inf if pr.c_max is None else float(pr.c_max)) * (1 - SLACK)
    # the saturated law's noise enters through the input (K n): no neighbour search
    nbr = (0,) * 4 if saturated else neighbour_radius(grid, ctx.noise)
    out, info, _ = run_certification(ctx, grid, nbr, op.refine, op.backend, op.n_workers, op.ray_address,
                                     op.chunk_size, c_cap, op.require_nonempty, action_sets=law.sets,
                                     max_refine=op.max_refine, timing=timing)
    info["param_box"] = {k: list(v) for k, v in (pr.param_box or {}).items()}
    info.update(param_subboxes=int(pr.n_param), obs_rounding=[float(v) for v in rounding], slack=SLACK,
                env_rounding=[float(v) for v in ctx.fp_env], model_error="robust" if me is None else "box + additive bound")
    res = to_result(P, grid, noise, forces, out, info, timing, law.L_pi, abar_x, P_kind=law.kind, T=T)
    if saturated and law.radius:
        t3 = time.perf_counter()
        rad, rinfo = continuous_radius(res, ctx, params, pr.param_box, me, law.K, law.u_max, pr.n_param,
                                       op.chunk_size, op.backend, op.n_workers, op.ray_address)
        timing["radius_s"] = time.perf_counter() - t3
        res = replace(res, cell_radius=rad, info={**res.info, **rinfo})
    return res


def certify_discrete(P, grid: Grid, forces=(-10.0, 10.0), plant=None, param_box=None, gp=None, noise=None,
                     c_max=None, refine: int = 2, n_param: int = 2, state_bounds=None, transform=None,
                     model_error=None, float32_obs: bool = True, **execution) -> CertificateResult:
    """Certify invariance of V(c_n) under a per-cell constant-action table.

    Problem fields as in :class:`CertificationProblem`; ``execution``: the other fields of
    :class:`ExecutionOptions` (backend, n_workers, ray_address, chunk_size, max_refine,
    require_nonempty — raise :class:`CertificationError` instead of returning c_n = 0).
    """
    pr = CertificationProblem(P, grid, forces, plant, param_box, gp, noise, c_max, state_bounds, n_param, transform,
                              model_error, float32_obs)
    return certify(pr, ExecutionOptions(refine=refine, **execution))


def certify_policy(P, grid: Grid, policy_action_sets, forces=(-10.0, 10.0), plant=None, param_box=None, gp=None,
                   noise=None, c_max=None, refine: int = 1, n_param: int = 2, state_bounds=None, L_pi: float = 0.0,
                   transform=None, model_error=None, float32_obs: bool = True, **execution) -> CertificateResult:
    """Certify a given policy: measured cell m passes iff EVERY action in its set keeps V(c) invariant.

    ``policy_action_sets``: (cells, k) bool, the actions the policy may take on measured states
    in each cell (e.g. :func:`linear_policy_action_sets`).
    """
    pr = CertificationProblem(P, grid, forces, plant, param_box, gp, noise, c_max, state_bounds, n_param, transform,
                              model_error, float32_obs)
    law = _Law("policy", sets=np.asarray(policy_action_sets, bool), L_pi=L_pi)
    return certify(pr, ExecutionOptions(refine=refine, **execution), law)


def certify_saturated_linear(P, K, u_max: float, grid: Grid, plant=None, param_box=None, gp=None, noise=None,
                             c_max=None, refine: int = 1, n_param: int = 2, state_bounds=None, transform=None,
                             radius: bool = True, model_error=None, float32_obs: bool = True,
                             **execution) -> CertificateResult:
    """Continuous-force variant: invariance of V(c_n) under u = clip(K m, ±u_max), m the measured state.

    The result has one action column (index 0 = the saturated linear law).  ``transform``
    ("cholesky" recommended, or a matrix T) states the grid in y = T x (build it with
    ``certification_grid(P, noise, cells, transform="cholesky")``).  ``radius``: also compute
    the per-cell error radius of the continuous shield (``cell_radius``, docs/artifact.md).
    """
    pr = CertificationProblem(P, grid, (0.0,), plant, param_box, gp, noise, c_max, state_bounds, n_param, transform,
                              model_error, float32_obs)
    law = _Law("saturated-linear", K=K, u_max=u_max, L_pi=float(np.linalg.norm(np.asarray(K, float), 2)),
               radius=radius)
    return certify(pr, ExecutionOptions(refine=refine, **execution), law)


def certify_generic(
    P, grid: Grid, step_fn, forces, abar, noise=None, model_error=None, state_bounds=None, c_max=None,
    refine: int = 1, chunk_size: int = 32_768, require_nonempty: bool = False, action_sets=None,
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

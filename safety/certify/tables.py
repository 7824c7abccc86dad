r"""Construction of the cart-pole error models: derivative blocks, parameter samples, lookup tables.

:func:`cartpole_model` is the one entry point (the certify entry points and the radius call it);
the tables make the centre prediction a lookup per unique (θ, θ̇, u) at every refinement factor
(the cart-pole accelerations depend on (θ, θ̇, u, p) only).
"""

from __future__ import annotations

import itertools

import numpy as np

from shieldkit.safety.certify.models import CartPoleBox, CartPoleGPBand, SaturatedLaw
from shieldkit.safety.lipschitz import (
    _axis,
    _eval_jac_entries,
    _param_intervals,
    block_entry_bounds,
    entries_to_abar,
    entries_to_input_bound,
    entries_to_param_bound,
    global_derivative_bound,
)
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import step
from shieldkit.synthesis.validate import params_of


def param_samples(params, param_box, n_param):
    pint = _param_intervals(params, param_box)
    axes = [_axis(lo, hi, n_param) for lo, hi in pint]
    S = np.array(list(itertools.product(*[a for a, _ in axes])))
    return S, np.array([s for _, s in axes]), pint


def gp_tables(gp, grid, forces, factors):
    feats = tuple(getattr(gp, "feature_index", (0, 1, 2, 3, 4)))
    if not set(feats) <= {2, 3, 4}:
        return None
    tabs = {"beta": float(gp.beta)}
    for f in factors:
        th = grid.lo[2] + (np.arange(grid.shape[2] * f) + 0.5) * grid.spacing[2] / f
        td = grid.lo[3] + (np.arange(grid.shape[3] * f) + 0.5) * grid.spacing[3] / f
        T, D, F = np.meshgrid(th, td, forces, indexing="ij")
        Z = np.zeros((T.size, 5))
        Z[:, 2], Z[:, 3], Z[:, 4] = T.ravel(), D.ravel(), F.ravel()
        mu, sig = gp.predict(Z)
        sh = (th.size, td.size, len(forces), 4)
        tabs[f] = (np.asarray(mu).reshape(sh), np.asarray(sig).reshape(sh), np.asarray(forces, float))
    return tabs


def acc_tables(grid, forces, params, S, sp, dpar, factors):
    """Per (θ, θ̇) sub-axis center × action: the parameter-robust velocity update and Jacobian entries.

    The cart-pole step is x⁺ = x + τ(ẋ, a_x, θ̇, a_θ) with the accelerations depending on
    (θ, θ̇, u, p) only, so the center prediction of every cell is the exact position rows plus
    a table lookup (evaluated once per unique (θ, θ̇, u), like the GP).
    """
    out = {}
    tau = params.tau
    ns = S.shape[0]
    for f in factors:
        th = grid.lo[2] + (np.arange(grid.shape[2] * f) + 0.5) * grid.spacing[2] / f
        td = grid.lo[3] + (np.arange(grid.shape[3] * f) + 0.5) * grid.spacing[3] / f
        TH, TD = np.meshgrid(th, td, indexing="ij")
        pts = np.zeros((TH.size, 4))
        pts[:, 2], pts[:, 3] = TH.ravel(), TD.ravel()
        mids, halfs, e4s = [], [], []
        for fv in forces:
            ys = step(np.broadcast_to(pts[:, None], (pts.shape[0], ns, 4)), fv * S[None, :, 3], params,
                      masspole=S[None, :, 0], length=S[None, :, 1], masscart=S[None, :, 2])
            ys = ys - pts[:, None, :]
            ys[..., 0] = 0.0  # position rows are exact: x + τ ẋ, θ + τ θ̇ (added per cell)
            ys[..., 2] = 0.0
            lo, hi = ys.min(1), ys.max(1)
            pi, pj = np.meshgrid(np.arange(th.size) // f, np.arange(td.size) // f, indexing="ij")
            dp = dpar[pi.ravel(), pj.ravel()]  # parent block's |df/dp| bound
            mids.append((lo + hi) / 2)
            halfs.append((hi - lo) / 2 + (dp * (sp / 2)[None, None, :]).sum(-1))
            V7 = np.column_stack([np.repeat(pts[:, 2], ns), np.repeat(pts[:, 3], ns), np.full(pts.shape[0] * ns, fv),
                                  np.tile(S[:, 0], pts.shape[0]), np.tile(S[:, 1], pts.shape[0]),
                                  np.tile(S[:, 2], pts.shape[0]), np.tile(S[:, 3], pts.shape[0])])
            e4s.append(_eval_jac_entries(tau, params.gravity, V7).reshape(pts.shape[0], ns, 4))
        sh = (th.size, td.size, len(forces))
        out[f] = (np.stack(mids, 1).reshape(sh + (4,)), np.stack(halfs, 1).reshape(sh + (4,)),
                  np.stack(e4s, 1).reshape(sh + (ns, 4)))
    return out


def cartpole_blocks(grid, noise, forces_or_range, params, param_box, continuous=False, edges=None):
    """Interval enclosures per (θ, θ̇) grid block: |∂f/∂x − I|, |∂f/∂p|, |∂f/∂u| and the region's dE.

    ``forces_or_range``: the discrete forces, or (lo, hi) of a continuous force (``continuous``).
    """
    if edges is None:
        te = grid.lo[2] + np.arange(grid.shape[2] + 1) * grid.spacing[2]
        de = grid.lo[3] + np.arange(grid.shape[3] + 1) * grid.spacing[3]
    else:
        te, de = edges
    forces = np.asarray(forces_or_range, float)
    deriv = global_derivative_bound((te[0], te[-1]), (de[0], de[-1]), forces, params, param_box,
                                    continuous=continuous)
    E = block_entry_bounds(te, de, forces, params, param_box, continuous=continuous)
    return entries_to_abar(E, params.tau), entries_to_param_bound(E), entries_to_input_bound(E), deriv.dE


def cartpole_model(P, grid, forces, plant, param_box, gp, noise, n_param, refine, kind="cartpole",
                   K=None, u_max=0.0, T=None):
    """The cart-pole error model for a certificate and the (d, d) state-coordinate |∂f/∂x − I| bound.

    ``kind``: "cartpole" (discrete ``forces``; box, or GP band when ``gp`` is given) or
    "saturated" (u = clip(K m, ±u_max)).  ``T``: grid coordinates y = T x (None = identity).
    Returns (model, params, abar_x) with abar_x the blocks (nth, nthd, 4, 4) or, with T, one (4, 4).
    """
    params = params_of(plant)
    if grid.dim != 4:
        raise ConfigError(f"grid: the cart-pole certificate needs a 4-D grid, got {grid.dim}-D")
    if kind not in ("cartpole", "saturated"):
        raise ConfigError(f"kind: expected 'cartpole' or 'saturated', got {kind!r}")
    S, sp, _ = param_samples(params, param_box, n_param)
    forces = np.asarray(forces, float)
    Kv = None if K is None else np.asarray(K, float).ravel()
    if T is not None:
        Tinv = np.linalg.inv(T)
        c, hw = (grid.lo + grid.hi) / 2, (grid.hi - grid.lo) / 2
        rng_x = [(Tinv[k] @ c - np.abs(Tinv[k]) @ hw - noise[k], Tinv[k] @ c + np.abs(Tinv[k]) @ hw + noise[k])
                 for k in (2, 3)]
        nb = 24
        te = np.linspace(*rng_x[0], nb + 1)
        de = np.linspace(*rng_x[1], nb + 1)
        if kind == "saturated":
            ab_x, dpar, dinp_x, dE = cartpole_blocks(grid, noise, (-u_max, u_max), params, param_box,
                                                     continuous=True, edges=(te, de))
            dinp = (np.abs(T) @ dinp_x.max(axis=(0, 1)))[None, None]
        else:
            ab_x, dpar, _, dE = cartpole_blocks(grid, noise, forces, params, param_box,
                                                edges=(te, de))
            dinp = None
        ab_x = ab_x.max(axis=(0, 1))
        abar = (np.abs(T) @ ab_x @ np.abs(Tinv))[None, None]
        dpar = dpar.max(axis=(0, 1))[None, None]
        Py = Tinv.T @ P @ Tinv
        Py = (Py + Py.T) / 2
        common = dict(P=Py, absP=np.abs(Py), lo=grid.lo, hi=grid.hi, shape=grid.shape, noise=np.abs(T) @ noise,
                      abar=abar, forces=forces, params=params, psamples=S, pspacing=sp, dpar=dpar, dE=dE,
                      T=T, Tinv=Tinv, gp=gp)
        if kind == "saturated":
            return SaturatedLaw(**common, K=Kv, u_max=float(u_max), dinp=dinp, noise_x=noise), params, ab_x
        return (CartPoleBox if gp is None else CartPoleGPBand)(**common), params, ab_x
    common = dict(P=P, absP=np.abs(P), lo=grid.lo, hi=grid.hi, shape=grid.shape, noise=noise, forces=forces,
                  params=params, psamples=S, pspacing=sp)
    if kind == "saturated":
        abar, dpar, dinp, dE = cartpole_blocks(grid, noise, (-u_max, u_max), params, param_box,
                                               continuous=True)
        model = SaturatedLaw(**common, abar=abar, dpar=dpar, dE=dE, gp=gp, K=Kv, u_max=float(u_max), dinp=dinp)
        return model, params, abar
    abar, dpar, _, dE = cartpole_blocks(grid, noise, forces, params, param_box)
    factors = [2**lv for lv in range(refine + 1)]
    tables = None if gp is None else gp_tables(gp, grid, forces, factors)
    acc = acc_tables(grid, forces, params, S, sp, dpar, factors)
    if gp is None:
        return CartPoleBox(**common, abar=abar, dpar=dpar, dE=dE, acc_tables=acc), params, abar
    model = CartPoleGPBand(**common, abar=abar, dpar=dpar, dE=dE, gp=None if tables is not None else gp,
                           gp_tables=tables, acc_tables=acc)
    return model, params, abar

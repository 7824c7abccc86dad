r"""Construction of the cart-pole error models: parameter sub-boxes, interval enclosures, lookup tables.

:func:`cartpole_model` is the one entry point (the certify entry points and the radius call it).

**Parameters are interval variables.**  The parameter box (``PARAM_NAMES``: pole mass, length,
cart mass, force gain; an axis is uncertain when the config gives it an interval) is covered by
``n_param`` sub-boxes per uncertain axis whose union is the box exactly (shared float edges, first
and last edge = the box's).  On each sub-box the accelerations and their derivatives at a point
(θ, θ̇, force) are enclosed by interval forward-mode AD on the plant's own formula
(:func:`shieldkit.safety.intervals.cartpole_derivative_enclosure`, outward rounding): no sampled
parameter and no margin.  The cart-pole accelerations depend on (θ, θ̇, u, p) only, so for the
discrete table they are evaluated once per (θ, θ̇) axis centre × action at every refinement
factor (:func:`acc_tables`) and looked up per cell.

**The env's float64 step.**  :func:`step_rounding_bound` encloses |fl64(step) − step| over the
whole region (running error analysis, :mod:`shieldkit.safety.interval_core`); it joins the
prediction error.  ``param_samples`` (the old sample grid) stays for
:func:`shieldkit.verify.falsify.model_error_bound`; no certificate bound uses it.
"""

from __future__ import annotations

import itertools

import numpy as np

from shieldkit.safety.certify.fp import interval_mid_rad
from shieldkit.safety.certify.models import CartPoleBox, SaturatedLaw
from shieldkit.safety.interval_core import Interval, _Err, _Lib
from shieldkit.safety.intervals import (
    PARAM_KEYS,
    _params,
    cartpole_derivative_enclosure,
    param_dict,
)
from shieldkit.safety.lipschitz import (
    _axis,
    _param_intervals,
    block_entry_bounds,
    entries_to_abar,
    entries_to_input_bound,
    entries_to_param_bound,
    global_derivative_bound,
)
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import accelerations
from shieldkit.synthesis.validate import params_of


def param_samples(params, param_box, n_param):
    """Regular sample grid of the parameter box (corners included) and its spacing.

    Not used by any certificate bound (they take :func:`param_subboxes`); kept for the
    falsifier's model-error check (:func:`shieldkit.verify.falsify.model_error_bound`).
    """
    pint = _param_intervals(params, param_box)
    axes = [_axis(lo, hi, n_param) for lo, hi in pint]
    S = np.array(list(itertools.product(*[a for a, _ in axes])))
    return S, np.array([s for _, s in axes]), pint


def param_subboxes(params, param_box, n_param: int) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (ns, 4) over ``PARAM_NAMES``: sub-boxes whose union is the parameter box.

    ``n_param`` sub-boxes per uncertain axis (ns = n_param^r for r uncertain axes); adjacent
    sub-boxes share their float edge, the outer edges are the box's own, so nothing is lost to
    rounding.
    """
    if not 1 <= int(n_param) <= 16:
        raise ConfigError(f"n_param: sub-boxes per uncertain parameter must be in 1..16, got {n_param}")
    axes = []
    for lo, hi in _param_intervals(params, param_box):
        if hi > lo:
            e = np.linspace(lo, hi, int(n_param) + 1)
            e[0], e[-1] = lo, hi
            axes.append(list(zip(e[:-1], e[1:], strict=True)))
        else:
            axes.append([(lo, hi)])
    combos = list(itertools.product(*axes))
    return (np.array([[c[k][0] for k in range(4)] for c in combos]),
            np.array([[c[k][1] for k in range(4)] for c in combos]))


def _sub_params(params, plo, phi, n):
    """``params`` dict of the enclosure functions with every sub-box repeated for n points (θ-major)."""
    pd = param_dict(params)
    for k, name in enumerate(PARAM_KEYS):
        pd[name] = (np.tile(plo[:, k], n), np.tile(phi[:, k], n))
    return pd


def _jets(th, thd, force, params, plo, phi, wrt):
    """Interval AD of (ẍ, θ̈) at the points (n,) over every sub-box (ns): Jets over n·ns rows, θ-major."""
    n, ns = th.size, plo.shape[0]
    X = np.zeros((n * ns, 4))
    X[:, 2], X[:, 3] = np.repeat(th, ns), np.repeat(thd, ns)
    f = np.repeat(np.broadcast_to(np.asarray(force, float), (n,)), ns)
    return cartpole_derivative_enclosure(X, X, f, _sub_params(params, plo, phi, n), order=1, wrt=wrt)


def point_jets(th, thd, force, params, plo, phi, dE=None):
    """Enclosures at the points (θ, θ̇, force) (n,) over every parameter sub-box (ns).

    Returns (lo, hi) pairs: ``tacc`` (n, ns, 2) of τ·(ẍ, θ̈) (the velocity increments),
    ``e4`` (n, ns, 4) of the variable Jacobian entries τ ∂(ẍ, ẍ, θ̈, θ̈)/∂(θ, θ̇, θ, θ̇) and
    ``b`` (n, ns, 2) of τ ∂(ẍ, θ̈)/∂force (the input direction, force gain included).  Each
    holds for every parameter in its sub-box.  Two interval enclosures are intersected (both
    sound): the natural one (interval AD over the sub-box) and the mean-value form in the
    parameters around the sub-box centre p_c, v(p_c) + ∂v/∂p(sub-box)·(p − p_c) for the
    accelerations (their parameter gradient from the same AD) and, given ``dE`` (the region's
    (14, 7) derivative enclosure, :mod:`shieldkit.safety.lipschitz`), e(p_c) ± Σ_j dE_j r_j for
    the Jacobian entries and b.  The mean-value form is second-order tight in the sub-box width.
    """
    th, thd = np.asarray(th, float).ravel(), np.asarray(thd, float).ravel()
    n, ns = th.size, plo.shape[0]
    unc = [k for k in range(4) if np.any(phi[:, k] > plo[:, k])]
    base = ("theta", "theta_dot", "force")
    wrt = base + tuple(PARAM_KEYS[k] for k in unc)
    pc, pr = interval_mid_rad(plo, phi)  # sub-box centres and (outward) radii
    nat = _jets(th, thd, force, params, plo, phi, wrt)
    cen = _jets(th, thd, force, params, pc, pc, base) if unc else nat
    tau = params.tau
    sh = (n, ns)
    prr = np.tile(pr, (n, 1))  # (n·ns, 4)

    def value(k):  # τ·acc_k: natural ∩ mean-value form in the parameters
        v = nat[k].v * tau
        if not unc:
            return v
        dp = Interval(-prr[:, unc], prr[:, unc])
        mv = cen[k].v * tau + (nat[k].g[:, 3:] * tau * dp).sum(axis=-1)
        return Interval._raw(np.maximum(v.lo, mv.lo), np.minimum(v.hi, mv.hi))

    def entry(k, i, row):  # τ·∂acc_k/∂(θ, θ̇, force)[i]: natural ∩ centre ± dE·r
        e = nat[k].g[:, i] * tau
        if not unc or dE is None:
            return e
        m = cen[k].g[:, i] * tau
        r = (prr * dE[row, 3:7]).sum(axis=-1) * (1 + 2.0**-50)
        lo, hi = np.nextafter(m.lo - r, -np.inf), np.nextafter(m.hi + r, np.inf)  # outward
        return Interval._raw(np.maximum(e.lo, lo), np.minimum(e.hi, hi))

    def pair(parts):
        return (np.stack([p.lo for p in parts], -1).reshape(sh + (len(parts),)),
                np.stack([p.hi for p in parts], -1).reshape(sh + (len(parts),)))

    # rows of dE (lipschitz._ENTRY_VARS): 0..3 the Jacobian entries, 12, 13 ∂acc/∂force
    return {"tacc": pair([value(0), value(1)]),
            "e4": pair([entry(0, 0, 0), entry(0, 1, 1), entry(1, 0, 2), entry(1, 1, 3)]),
            "b": pair([entry(0, 2, 12), entry(1, 2, 13)])}


def hull_increment(tacc):
    """(n, ns, 2) lo/hi of the velocity increments → (mid, rad) (n, 4) of the step minus the position rows."""
    lo, hi = tacc
    m, r = interval_mid_rad(lo.min(axis=1), hi.max(axis=1))
    mid, rad = np.zeros(m.shape[:1] + (4,)), np.zeros(m.shape[:1] + (4,))
    mid[:, 1], mid[:, 3], rad[:, 1], rad[:, 3] = m[:, 0], m[:, 1], r[:, 0], r[:, 1]
    return mid, rad


def step_rounding_bound(lo, hi, force_lo, force_hi, params, param_box) -> np.ndarray:
    """(4,) bound of |fl64(step) − step| for every state in [lo, hi] (4,), force in [force_lo, force_hi]
    (before the gain) and parameter in the box: running error analysis of the env's own formula."""
    p, tau, g = _params(param_dict(params, param_box))
    X = Interval(np.asarray(lo, float)[None], np.asarray(hi, float)[None])
    pe = {k: _Err(v, Interval(0.0)) for k, v in p.items()}
    cols = [_Err(X[:, i], Interval(0.0)) for i in range(4)]
    F = _Err(Interval(float(force_lo), float(force_hi)), Interval(0.0)) * pe["force_gain"]
    xacc, thacc = accelerations(cols[2], cols[3], F, gravity=g, masscart=pe["masscart"], masspole=pe["masspole"],
                                length=pe["length"], lib=_Lib)
    out = [cols[0] + tau * cols[1], cols[1] + tau * xacc, cols[2] + tau * cols[3], cols[3] + tau * thacc]
    return np.stack([q.E.mag() for q in out], -1)[0]


def acc_tables(grid, forces, params, plo, phi, factors, dE=None):
    """Per (θ, θ̇) sub-axis centre × action: the interval velocity increment and Jacobian entries.

    The cart-pole step is x⁺ = x + τ(ẋ, ẍ, θ̇, θ̈) with the accelerations depending on
    (θ, θ̇, u, p) only, so the centre prediction of every cell is the exact position rows plus
    a table lookup.  factor f → (mid (nth, nthd, k, 4), rad (…, 4), e4 mid (nth, nthd, k, ns, 4),
    e4 rad (…)); mid ± rad encloses the increment for every parameter in the box.
    """
    out = {}
    for f in factors:
        th = grid.lo[2] + (np.arange(grid.shape[2] * f) + 0.5) * grid.spacing[2] / f
        td = grid.lo[3] + (np.arange(grid.shape[3] * f) + 0.5) * grid.spacing[3] / f
        TH, TD = np.meshgrid(th, td, indexing="ij")
        mids, rads, em, er = [], [], [], []
        for fv in forces:
            jets = point_jets(TH.ravel(), TD.ravel(), fv, params, plo, phi, dE)
            m, r = hull_increment(jets["tacc"])
            mids.append(m)
            rads.append(r)
            a, b = interval_mid_rad(*jets["e4"])
            em.append(a)
            er.append(b)
        sh = (th.size, td.size, len(forces))
        out[f] = (np.stack(mids, 1).reshape(sh + (4,)), np.stack(rads, 1).reshape(sh + (4,)),
                  np.stack(em, 1).reshape(sh + em[0].shape[1:]), np.stack(er, 1).reshape(sh + er[0].shape[1:]))
    return out


def _padded_block_entries(te, de, forces, params, param_box, continuous, pad):
    """Entry bounds per block, each block widened by ``pad`` (θ, θ̇): the max over the four
    shifted block grids (their union covers every widened block while pad ≤ half a block)."""
    E = None
    for st, sd in itertools.product(*[(-p, p) if p > 0 else (0.0,) for p in pad]):
        Ei = block_entry_bounds(te + st, de + sd, forces, params, param_box, continuous=continuous)
        E = Ei if E is None else np.maximum(E, Ei)
    return E


def cartpole_blocks(grid, noise, forces_or_range, params, param_box, continuous=False, edges=None, pad=(0.0, 0.0)):
    """Interval enclosures per (θ, θ̇) grid block: |∂f/∂x − I|, |∂f/∂p|, |∂f/∂u| and the region's dE.

    ``forces_or_range``: the discrete forces, or (lo, hi) of a continuous force (``continuous``).
    ``pad``: (θ, θ̇) widening of every block and of the region (true states up to that far
    outside their grid cell, e.g. by the float32 rounding of a noise-free observation).
    """
    if edges is None:
        te = grid.lo[2] + np.arange(grid.shape[2] + 1) * grid.spacing[2]
        de = grid.lo[3] + np.arange(grid.shape[3] + 1) * grid.spacing[3]
    else:
        te, de = edges
    pad = tuple(float(p) for p in pad)
    forces = np.asarray(forces_or_range, float)
    deriv = global_derivative_bound((te[0] - pad[0], te[-1] + pad[0]), (de[0] - pad[1], de[-1] + pad[1]), forces,
                                    params, param_box, continuous=continuous)
    E = _padded_block_entries(te, de, forces, params, param_box, continuous, pad)
    return entries_to_abar(E, params.tau), entries_to_param_bound(E), entries_to_input_bound(E), deriv.dE


def _x_box(grid, T):
    """(lo, hi) (4,) of the grid box in state coordinates (its bounding box when T is given)."""
    if T is None:
        return grid.lo.copy(), grid.hi.copy()
    Tinv = np.linalg.inv(T)
    c, hw = (grid.lo + grid.hi) / 2, (grid.hi - grid.lo) / 2
    return Tinv @ c - np.abs(Tinv) @ hw, Tinv @ c + np.abs(Tinv) @ hw


def cartpole_model(P, grid, forces, plant, param_box, model_error, noise, n_param, refine, kind="cartpole",
                   K=None, u_max=0.0, T=None, noise_grid=None, hpad=None):
    """The cart-pole error model for a certificate and the (d, d) state-coordinate |∂f/∂x − I| bound.

    ``kind``: "cartpole" (discrete ``forces``) or "saturated" (u = clip(K m, ±u_max)).
    ``model_error``: None (robust: the parameter box alone) or the additive per-step bound
    ``model_error(lo (n, 4), hi (n, 4), force) -> (n, 4)`` over a cell's state box (CONTRACTS I1).
    ``noise``: (4,) bound of |measured − true| in state coordinates (δ plus the float32
    rounding; the saturated law's input noise).  ``noise_grid``: the same in grid coordinates
    for the neighbour search (default |T| noise).  ``hpad``: (4,) grid-coordinate widening of
    every true cell.  ``T``: grid coordinates y = T x (None = identity).
    Returns (model, params, abar_x) with abar_x the blocks (nth, nthd, 4, 4) or, with T, one (4, 4).
    """
    params = params_of(plant)
    if grid.dim != 4:
        raise ConfigError(f"grid: the cart-pole certificate needs a 4-D grid, got {grid.dim}-D")
    if kind not in ("cartpole", "saturated"):
        raise ConfigError(f"kind: expected 'cartpole' or 'saturated', got {kind!r}")
    if model_error is not None and not callable(model_error):
        raise ConfigError("model_error: expected a callable (lo, hi, force) -> (n, 4) or None")
    plo, phi = param_subboxes(params, param_box, n_param)
    forces = np.asarray(forces, float)
    noise = np.asarray(noise, float)
    Kv = None if K is None else np.asarray(K, float).ravel()
    hpad = np.zeros(4) if hpad is None else np.asarray(hpad, float)
    aT = np.eye(4) if T is None else np.abs(T)
    xpad = hpad if T is None else np.abs(np.linalg.inv(T)) @ hpad  # state-space widening of the cells
    xlo, xhi = _x_box(grid, T)
    xlo, xhi = xlo - noise - xpad, xhi + noise + xpad
    flo, fhi = (-u_max, u_max) if kind == "saturated" else (forces.min(), forces.max())
    fp_env = step_rounding_bound(xlo, xhi, min(flo, 0.0), max(fhi, 0.0), params, param_box)
    ng = aT @ noise if noise_grid is None else np.asarray(noise_grid, float)
    common = dict(lo=grid.lo, hi=grid.hi, shape=grid.shape, noise=ng, forces=forces, hpad=hpad, params=params,
                  plo=plo, phi=phi, model_error=model_error, fp_env=fp_env)
    cont = kind == "saturated"
    frange = (-u_max, u_max) if cont else forces
    if T is not None:
        Tinv = np.linalg.inv(T)
        nb = 24
        te = np.linspace(xlo[2], xhi[2], nb + 1)
        de = np.linspace(xlo[3], xhi[3], nb + 1)
        ab_x, _, dinp_x, dE = cartpole_blocks(grid, noise, frange, params, param_box, continuous=cont, edges=(te, de))
        ab_x = ab_x.max(axis=(0, 1))
        abar = (np.abs(T) @ ab_x @ np.abs(Tinv))[None, None]
        Py = Tinv.T @ P @ Tinv
        Py = (Py + Py.T) / 2
        common.update(P=Py, absP=np.abs(Py), abar=abar, dE=dE, T=T, Tinv=Tinv)
        if cont:
            dinp = (np.abs(T) @ dinp_x.max(axis=(0, 1)))[None, None]
            return SaturatedLaw(**common, K=Kv, u_max=float(u_max), dinp=dinp, noise_x=noise), params, ab_x
        return CartPoleBox(**common), params, ab_x
    pad = (hpad[2], hpad[3])
    abar, _, dinp, dE = cartpole_blocks(grid, noise, frange, params, param_box, continuous=cont, pad=pad)
    common.update(P=P, absP=np.abs(P), abar=abar, dE=dE)
    if cont:
        return SaturatedLaw(**common, K=Kv, u_max=float(u_max), dinp=dinp, noise_x=noise), params, abar
    factors = [2**lv for lv in range(refine + 1)]
    acc = acc_tables(grid, forces, params, plo, phi, factors, dE)
    return CartPoleBox(**common, acc_tables=acc), params, abar

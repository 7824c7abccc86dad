"""The discrete plan certificate stage (safety/plans.py) of :mod:`shieldkit.offline`: P, the
model error (parameter box ⊕ the GP band when it is consumed), the plans and the k-step decrease."""

from __future__ import annotations

import json
import time

import numpy as np

from shieldkit.config import RunConfig
from shieldkit.report import Reporter
from shieldkit.synthesis.ellipsoid import cartpole_state_bounds, constraint_level


def certify_plans(cfg: RunConfig, report: Reporter, lmi_arrays: dict, common: dict) -> tuple[dict, dict]:
    """Discrete ±F backup plans (safety/plans.py): P reshaped for the sampled loop, then certified.

    The model error is the parameter box (worst case) ⊕ the GP band when ``common`` carries
    one (``gp.enabled``); the noise enters once per plan, at its start.  The plans also
    certify the k-step decrease outside c_0 (``certify.decrease_epsilon``).  Returns the
    certify stage's (meta, arrays).
    """
    from shieldkit.offline import choose_lyapunov
    from shieldkit.safety.plans import certify_backup_plans
    from shieldkit.synthesis.plan_lyapunov import STORED_P, select_plan_lyapunov

    cc = cfg.certify
    params = common["plant"]
    forces = (-params.force_mag, params.force_mag)
    P0, K = lmi_arrays["P_lqr"], lmi_arrays["K_lqr"]
    if cfg.lyapunov.source == "plan-search":
        with report.step("P for the sampled two-action loop (seeded Nelder-Mead, pointwise)"):
            P, rec = select_plan_lyapunov(P0, forces, params, common["param_box"], common["noise"],
                                          seed=cfg.seed, maxiter=100 * cfg.lyapunov.search_budget)
        how = {"source": "plan-search", "start": "sampled-loop LQR P", **rec}
    elif cfg.lyapunov.source in STORED_P:
        P = np.array(STORED_P[cfg.lyapunov.source])
        how = {"source": cfg.lyapunov.source, "how": {
            "plan-fixed": "synthesis.plan_lyapunov.PLAN_P: stored result of an offline Nelder-Mead search over a "
                          "Cholesky factor of P (pointwise one-step worst case under noise and mass)",
            "plan-wide": "synthesis.plan_lyapunov.PLAN_P_WIDE: stored result of bench/plan_union.py --alone (random "
                         "search for the x-sliding set's volume under a pointwise plan screen)"}[cfg.lyapunov.source]}
    else:
        P, K, how = choose_lyapunov(cfg, lmi_arrays)
    c_box = constraint_level(P, cartpole_state_bounds(params))
    used_gp = common["model_error"] is not None
    err = "parameter box + GP band" if used_gp else "parameter box"
    with report.step(f"discrete backup plans ({int(np.prod(cc.plan_cells)):,} cells, horizon "
                         f"{cc.plan_horizon}, levels {list(cc.plan_levels)} x c_box, model error: {err})"):
        t0 = time.perf_counter()
        res = certify_backup_plans(
            P, cells=cc.plan_cells, forces=forces, plant=params, param_box=common["param_box"],
            noise=common["noise"], horizon=cc.plan_horizon, level_fractions=cc.plan_levels,
            backend=cc.backend, n_workers=cc.workers, ray_address=cc.ray_address, max_split=cc.plan_split,
            model_error=common["model_error"], decrease_epsilon=cc.decrease_epsilon, decrease_c0=cc.decrease_c0,
            decrease_levels=cc.decrease_levels, decrease_split=cc.decrease_split,
            decrease_search_split=cc.decrease_search_split, decrease_horizon=cc.decrease_horizon,
            x_shift_max=cc.x_shift_max, progress=lambda e: report.note(f"    {json.dumps(e, default=float)}"))
    summ = res.summary()
    meta = {
        "kind": "plans", "lyapunov": how, "c_box": c_box, "c_n": res.c, "c_0": res.c_0 if res.certified else 0.0,
        "decrease_epsilon": res.decrease_epsilon if res.decrease_certified else None,
        "model_error": err, "reset_box": res.reset_box if res.reset_covered else 0.0,
        "x_shift_max": res.x_shift_max if res.certified else 0.0,
        "n_cells": int(res.grid.n_cells), "n_inside": res.n_needed, "n_failing": res.n_failed,
        "worst_margin": None if not np.isfinite(res.worst_return_ratio) else float(res.worst_return_ratio - 1.0),
        "lipschitz": {k: float(v) for k, v in res.region.items()},
        "failures": [[list(map(float, s)), float(m)] for s, m in res.failures[:10]],
        "time_s": time.perf_counter() - t0,
        "plans": {k: v for k, v in summ.items() if k not in ("region",)},
    }
    arrays = {**res.to_arrays(), "K": np.atleast_2d(np.asarray(K, float))}
    if cc.layer and res.certified and res.x_shift_max > 0:
        layer = certify_recovery_layer(cfg, report, res, common)
        meta["layer"] = layer.summary()
        arrays.update(layer.to_arrays())
    return meta, arrays


def certify_recovery_layer(cfg: RunConfig, report: Reporter, res, common: dict):
    """The recovery layer (safety/plan_layer.py) into the certified sliding set of ``res``."""
    from shieldkit.safety.plan_layer import certify_layer

    cc, params = cfg.certify, common["plant"]
    with report.step(f"recovery layer ({int(np.prod(cc.layer_cells)):,} cells, horizon {cc.layer_horizon})"):
        return certify_layer(
            res.P, res.c, res.x_shift_max, cells=cc.layer_cells, forces=(-params.force_mag, params.force_mag),
            plant=params, param_box=common["param_box"], noise=common["noise"], horizon=cc.layer_horizon,
            beam=cc.layer_beam, levels=cc.layer_levels, steps=cc.layer_steps, model_error=common["model_error"],
            backend=cc.backend, n_workers=cc.workers, ray_address=cc.ray_address,
            progress=lambda e: report.note(f"    layer: {e['cells']:,} of {e['of']:,} cells, {e['good']:,} with a plan"))


def decrease_statement(meta: dict) -> str | None:
    eps = meta.get("decrease_epsilon")
    if eps is None:
        return None
    return (f"every backup plan started at c_0 = {meta['c_0']:.4g} < V(x_0) <= c_n = {meta['c_n']:.4g} ends with "
            f"V(x_k) <= (1 - {eps:g}) V(x_0)")

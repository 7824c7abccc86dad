"""Reading the recovery layer's ``layer_*`` arrays (docs/artifact.md): every shape, dtype and
consistency check against the artifact's core, each refusal naming the array."""

from __future__ import annotations

import numpy as np

from shieldkit.safety.artifact_validate import check_plan_arrays
from shieldkit.safety.grid import Grid
from shieldkit.safety.plan_bounds import SLACK
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import CartPoleParams


def read_layer_arrays(arrays, P, c_n: float, s_max: float, params: CartPoleParams, n_actions: int,
                      error=ConfigError) -> dict:
    """The :class:`~shieldkit.safety.plan_layer.PlanLayer` fields from ``arrays``, checked against the
    artifact's core (P, c_n, s_max) and plant; any inconsistency raises ``error`` naming the array."""
    need = ["layer_grid_lo", "layer_grid_hi", "layer_grid_shape", "layer_plan", "layer_length", "layer_shift",
            "layer_drift", "layer_level", "layer_xrange", "layer_P", "layer_noise", "layer_core"]
    missing = [k for k in need if k not in arrays]
    if missing:
        raise error(f"layer: arrays {missing} are missing")
    try:
        grid = Grid.from_arrays(arrays, "layer_grid_")
    except ConfigError as e:
        raise error(f"array 'layer_grid_*': {e}") from None
    if grid.dim != 3:
        raise error(f"array 'layer_grid_shape': the layer grid is 3-d (xdot, theta, theta_dot), got {grid.dim}")
    n = grid.n_cells
    plan, length = np.asarray(arrays["layer_plan"]), np.asarray(arrays["layer_length"])
    shift, drift = np.asarray(arrays["layer_shift"]), np.asarray(arrays["layer_drift"])
    core, noise = np.asarray(arrays["layer_core"]), np.asarray(arrays["layer_noise"])
    level, xrange = np.asarray(arrays["layer_level"]), np.asarray(arrays["layer_xrange"])
    if plan.ndim != 2 or plan.shape[0] != n or plan.dtype.kind != "i":
        raise error(f"array 'layer_plan': expected ({n}, H) integers, got {plan.shape} {plan.dtype}")
    for name, a, shape, kind in (("layer_length", length, (n,), "i"), ("layer_shift", shift, (n,), "f"),
                                 ("layer_drift", drift, (n, 2), "f"), ("layer_core", core, (4,), "f"),
                                 ("layer_level", level, (n,), "i"), ("layer_xrange", xrange, (n, 2), "f"),
                                 ("layer_noise", noise, (4,), "f"), ("layer_P", arrays["layer_P"], (4, 4), "f")):
        if a.shape != shape or a.dtype.kind != kind:
            raise error(f"array '{name}': expected shape {shape} of kind '{kind}', got {a.shape} {a.dtype}")
    if not (np.all(np.isfinite(noise)) and np.all(noise >= 0)):
        raise error("array 'layer_noise': the noise box must be finite and >= 0")
    L = check_plan_arrays(plan, length, n_actions, "layer_plan", "layer_length", error)
    good = L > 0
    lv = level.astype(np.int64)
    one = lv == 1
    if np.any(lv < 0) or np.any((lv > 0) != good):
        raise error("array 'layer_level': must be >= 1 exactly where a cell has a plan, 0 elsewhere")
    if not (np.all(np.isfinite(shift[one])) and np.all(np.isfinite(drift[good]))
            and np.all(drift[good, 0] <= drift[good, 1])):
        raise error("arrays 'layer_shift', 'layer_drift': a level-1 plan needs a finite shift, every plan a "
                    "finite drift with lo <= hi")
    c, s_lay, B, xt = (float(v) for v in core)
    xr = xrange[good]
    xs = xt * (1 - SLACK)
    own = (xr[:, 0] >= -xs - drift[good, 0]) & (xr[:, 1] <= xs - drift[good, 1]) & (xr[:, 0] <= xr[:, 1])
    cr = core_xrange(shift[one], drift[one], s_lay, xt)
    if not (np.all(own) and np.all(xrange[one, 0] >= cr[:, 0]) and np.all(xrange[one, 1] <= cr[:, 1])):
        raise error("array 'layer_xrange': a cell's x range must be non-empty and keep its plan's drift inside "
                    "the track (level 1: and its end shift within the layer's s_max)")
    if not np.array_equal(np.asarray(arrays["layer_P"], float), np.asarray(P, float)) or c != float(c_n):
        raise error("array 'layer_P' / 'layer_core': the layer was certified for another core than the artifact's "
                    "P and c_n")
    if not (0 < s_lay <= float(s_max) and xt == float(params.x_threshold) and 0 < B):
        raise error(f"array 'layer_core': its shift bound {s_lay} must be in (0, plans_x_shift_max = {s_max}] and "
                    f"its x_threshold {xt} the plant's {params.x_threshold}")
    steps = arrays.get("layer_step_xrange")  # optional: without it T is a recovery set only
    if steps is not None:
        steps = np.asarray(steps)
        if steps.shape != (n, n_actions, 2) or steps.dtype.kind != "f":
            raise error(f"array 'layer_step_xrange': expected shape {(n, n_actions, 2)} floats, got "
                        f"{steps.shape} {steps.dtype}")
        lo, hi = steps[..., 0], steps[..., 1]
        some = ~np.isnan(lo)
        if not (np.array_equal(some, ~np.isnan(hi)) and not some[~good].any()
                and np.all(lo[some] <= hi[some]) and np.all(lo[some] >= np.repeat(xrange[:, :1], n_actions, 1)[some])
                and np.all(hi[some] <= np.repeat(xrange[:, 1:], n_actions, 1)[some])):
            raise error("array 'layer_step_xrange': an interval must be NaN or lo <= hi inside its cell's x range, "
                        "and NaN at cells without a plan")
    return {"grid": grid, "plan": plan, "length": length, "shift": shift, "drift": drift, "level": level,
            "xrange": xrange, "P": np.asarray(P, float), "c": c, "x_shift_max": s_lay, "drift_bound": B,
            "noise": noise, "params": params, "step_xrange": steps}



def core_xrange(shift, drift, s_max: float, x_threshold: float) -> np.ndarray:
    """(n, 2) the x̂₀ range of level-1 plans: x̂₀ + drift keeps |x_j| ≤ x_threshold, the end shift
    |x̂₀ + t| ≤ s_max (both shrunk by the relative slack)."""
    xt = x_threshold * (1 - SLACK)
    lo = np.maximum(-xt - drift[:, 0], -s_max * (1 - SLACK) - shift)
    hi = np.minimum(xt - drift[:, 1], s_max * (1 - SLACK) - shift)
    return np.column_stack([lo, hi])


__all__ = ["core_xrange", "read_layer_arrays"]

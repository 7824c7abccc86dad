"""Consistency checks of an artifact's manifest against its arrays, shared by the writer and
the reader (:mod:`shieldkit.safety.artifact`); every failure names the field or array."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from shieldkit.safety.grid import Grid
from shieldkit.safety.manifest import (
    _ALLOWED_KINDS,
    ARRAYS_FILE,
    BackupSpec,
    Manifest,
    array_sha256,
)
from shieldkit.synthesis.errors import ArtifactError, ConfigError


def _require(manifest: Manifest, arrays: Mapping[str, np.ndarray], name: str, why: str):
    if name not in arrays:
        raise ArtifactError(f"manifest.arrays: required array '{name}' is missing ({why})")
    return arrays[name]


def _expect_shape(name: str, a: np.ndarray, shape: tuple, kinds: str = "biuf") -> None:
    if a.shape != tuple(shape):
        raise ArtifactError(f"array '{name}': shape {a.shape}, expected {tuple(shape)}")
    if a.dtype.kind not in kinds:
        raise ArtifactError(f"array '{name}': dtype {a.dtype}, expected kind in '{kinds}'")


def validate_artifact(manifest: Manifest, arrays: Mapping[str, np.ndarray]) -> None:
    """Integrity and sanity checks shared by the writer and the reader."""
    listed, present = set(manifest.arrays), set(arrays)
    for name in sorted(present - listed):
        raise ArtifactError(f"array '{name}': present in {ARRAYS_FILE} but not listed in manifest.arrays")
    for name in sorted(listed - present):
        raise ArtifactError(f"array '{name}': listed in manifest.arrays but missing from {ARRAYS_FILE}")
    for name, info in manifest.arrays.items():
        a = arrays[name]
        if a.dtype.kind not in _ALLOWED_KINDS or a.dtype.fields is not None:
            raise ArtifactError(f"array '{name}': dtype {a.dtype} not allowed")
        if list(a.shape) != info.shape:
            raise ArtifactError(f"array '{name}': shape {list(a.shape)} != manifest {info.shape}")
        if a.dtype.str != info.dtype:
            raise ArtifactError(f"array '{name}': dtype {a.dtype.str} != manifest {info.dtype}")
        if array_sha256(a) != info.sha256:
            raise ArtifactError(f"array '{name}': SHA-256 mismatch (tampered or corrupted)")

    # ---- grid
    for k in ("lo", "hi", "shape"):
        _require(manifest, arrays, f"grid_{k}", "the certification grid")
    try:
        grid = Grid.from_arrays(arrays)
    except ConfigError as exc:
        raise ArtifactError(f"arrays grid_*: {exc}") from None
    n = grid.dim
    if arrays["grid_shape"].dtype.kind not in "iu":
        raise ArtifactError("array 'grid_shape': must be an integer array")
    g = manifest.grid
    if g.shape != grid.shape.tolist():
        raise ArtifactError(f"manifest.grid.shape {g.shape} != array grid_shape {grid.shape.tolist()}")
    for key, val in (("lo", grid.lo), ("hi", grid.hi), ("spacing", grid.spacing)):
        mv = np.asarray(getattr(g, key), float)
        if mv.shape != val.shape or not np.allclose(mv, val, rtol=1e-12, atol=0.0):
            raise ArtifactError(f"manifest.grid.{key} {mv.tolist()} != grid arrays {val.tolist()}")
    cells = grid.n_cells
    has_t = "grid_transform" in arrays
    if g.transform != has_t:
        raise ArtifactError(
            f"manifest.grid.transform is {g.transform} but array 'grid_transform' is "
            f"{'present' if has_t else 'absent'}"
        )
    if has_t:
        T = arrays["grid_transform"]
        _expect_shape("grid_transform", T, (n, n), "f")
        if not np.all(np.isfinite(T)) or abs(float(np.linalg.det(T))) < 1e-12:
            raise ArtifactError("array 'grid_transform': must be a finite invertible matrix")
    if len(manifest.plant.state_names) != n:
        raise ArtifactError(
            f"manifest.plant.state_names: {len(manifest.plant.state_names)} names for a {n}-d grid"
        )

    # ---- noise bound
    nb = _require(manifest, arrays, "noise_bound", "the sensor-noise bound δ")
    _expect_shape("noise_bound", nb, (n,), "f")
    if len(manifest.noise_bound) != n or not np.array_equal(
        np.asarray(manifest.noise_bound, float), nb.astype(float)
    ):
        raise ArtifactError(
            f"manifest.noise_bound {manifest.noise_bound} != array noise_bound {nb.tolist()}"
        )

    # ---- Lyapunov function
    P = _require(manifest, arrays, manifest.P, "the Lyapunov matrix (manifest.P)")
    _expect_shape(manifest.P, P, (n, n), "f")
    if not np.all(np.isfinite(P)):
        raise ArtifactError(f"array '{manifest.P}': P has non-finite entries")
    if not np.allclose(P, P.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(P).max()))):
        raise ArtifactError(f"array '{manifest.P}': P is not symmetric")
    if float(np.linalg.eigvalsh((P + P.T) / 2).min()) <= 0:
        raise ArtifactError(f"array '{manifest.P}': P is not positive definite")
    if not manifest.c_n >= 0:
        raise ArtifactError(f"manifest.c_n: must be >= 0, got {manifest.c_n}")
    if not 0 <= manifest.c_0 <= manifest.c_n:
        raise ArtifactError(f"manifest.c_0: need 0 <= c_0 <= c_n, got c_0={manifest.c_0}, c_n={manifest.c_n}")

    # ---- action space and backup
    asp, bk = manifest.action_space, manifest.backup
    if asp.kind == "discrete":
        if asp.n is None:
            raise ArtifactError("manifest.action_space.n: required for a discrete action space")
        m = 1
        k = asp.n
        if bk.action_map is None:
            raise ArtifactError("manifest.backup.action_map: required for a discrete action space")
        if sorted(bk.action_map) != [str(i) for i in range(k)]:
            raise ArtifactError(
                f"manifest.backup.action_map: keys must be '0'..'{k - 1}', got {sorted(bk.action_map)}"
            )
        if k > 8:
            raise ArtifactError(f"manifest.action_space.n: at most 8 actions (uint8 bit tables), got {k}")
    else:
        if asp.low is None or asp.high is None or len(asp.low) != len(asp.high) or not asp.low:
            raise ArtifactError("manifest.action_space.low/high: required, same non-zero length")
        if any(lo > hi for lo, hi in zip(asp.low, asp.high, strict=True)):
            raise ArtifactError("manifest.action_space.low: exceeds high")
        m = len(asp.low)
        if bk.kind == "table":
            raise ArtifactError("manifest.backup.kind: 'table' needs a discrete action space")
    K = _require(manifest, arrays, bk.gain, "the linear backup gain (manifest.backup.gain)")
    _expect_shape(bk.gain, K, (m, n), "f")
    if not np.all(np.isfinite(K)):
        raise ArtifactError(f"array '{bk.gain}': non-finite gain")

    if asp.kind == "discrete":
        table = bk.table or "cell_backup"
        tb = _require(manifest, arrays, table, "the per-cell backup action table")
        _expect_shape(table, tb, (cells,), "i")
        if tb.size and (tb.min() < -1 or tb.max() >= k):
            raise ArtifactError(f"array '{table}': actions must lie in -1..{k - 1}")
        adm = _require(manifest, arrays, "cell_admissible", "the invariance admissibility bits")
        for name in ("cell_admissible", "cell_admissible_decrease"):
            if name in arrays:
                a = arrays[name]
                _expect_shape(name, a, (cells,), "u")
                if a.size and int(a.max()) >= (1 << k):
                    raise ArtifactError(f"array '{name}': bits beyond action {k - 1} are set")
        cert = tb >= 0
        if bk.kind == "plan-table":
            _validate_plans(bk, arrays, tb, cells, k)
        elif np.any(cert) and np.any(((adm[cert].astype(np.int64) >> tb[cert].astype(np.int64)) & 1) == 0):
            bad = int(np.flatnonzero(cert)[np.flatnonzero(
                ((adm[cert].astype(np.int64) >> tb[cert].astype(np.int64)) & 1) == 0)[0]])
            raise ArtifactError(
                f"array '{table}': cell {bad} has backup action {int(tb[bad])} whose bit is not set in "
                "cell_admissible (the certified backup must be admissible)"
            )
        if "cell_upper_next_v" in arrays:
            _expect_shape("cell_upper_next_v", arrays["cell_upper_next_v"], (cells, k), "f")
    else:
        rad = _require(manifest, arrays, "cell_radius", "the per-cell error radius")
        _expect_shape("cell_radius", rad, (cells,), "f")
        if np.any(rad < 0):
            raise ArtifactError("array 'cell_radius': negative radius")
        if manifest.plant.name != "cartpole":
            raise ArtifactError(
                f"manifest.plant.name: continuous projection supports 'cartpole', got "
                f"'{manifest.plant.name}'"
            )

    if manifest.safe_set is not None and manifest.safe_set.kind == "cells":
        _cell_set(manifest, arrays)
    if manifest.reset_box > 0:
        _validate_reset_box(manifest)
    if manifest.plans_x_shift_max > 0:
        _validate_x_shift(manifest)

    if bk.kind == "it2-lmi":
        c = manifest.controller
        for fld in ("gains", "breakpoints", "lower", "upper", "premise_index"):
            if getattr(c, fld) is None:
                raise ArtifactError(f"manifest.controller.{fld}: required for an it2-lmi backup")
        G = _require(manifest, arrays, c.gains, "IT2 gains")
        bp = _require(manifest, arrays, c.breakpoints, "controller breakpoints")
        lw = _require(manifest, arrays, c.lower, "lower memberships")
        up = _require(manifest, arrays, c.upper, "upper memberships")
        if G.ndim != 3 or G.shape[1:] != (m, n):
            raise ArtifactError(f"array '{c.gains}': shape {G.shape}, expected (c, {m}, {n})")
        nc = G.shape[0]
        if bp.ndim != 1 or bp.size < 1 or np.any(np.diff(bp) <= 0):
            raise ArtifactError(f"array '{c.breakpoints}': must be 1-d and strictly increasing")
        for nm, a in ((c.lower, lw), (c.upper, up)):
            _expect_shape(nm, a, (nc, bp.size), "f")
        if np.any(lw > up + 1e-12) or np.any(lw < 0):
            raise ArtifactError(f"array '{c.lower}': need 0 <= lower <= upper")
        if np.any(up.sum(axis=0) <= 0):
            raise ArtifactError(f"array '{c.upper}': memberships vanish at some breakpoint")
        if not 0 <= c.premise_index < n:
            raise ArtifactError(f"manifest.controller.premise_index: must be in 0..{n - 1}")


def check_plan_arrays(plan: np.ndarray, length: np.ndarray, k: int, plan_name: str, length_name: str,
                      error=ArtifactError) -> np.ndarray:
    """A plan table (cells, H) of ``k`` actions, −1 padded after ``length`` (cells,) ∈ 0..H; returns
    the lengths as int64, or raises ``error`` naming the array."""
    H = plan.shape[1]
    L = length.astype(np.int64)
    if L.size and (L.min() < 0 or L.max() > H):
        raise error(f"array '{length_name}': lengths must lie in 0..{H}")
    inside = np.arange(H)[None, :] < L[:, None]
    p = plan.astype(np.int64)
    if np.any(inside & ((p < 0) | (p >= k))) or np.any(~inside & (p != -1)):
        raise error(f"array '{plan_name}': actions must lie in 0..{k - 1} within the plan length and be -1 after it")
    return L


def _validate_plans(bk: BackupSpec, arrays: Mapping[str, np.ndarray], tb: np.ndarray, cells: int, k: int) -> None:
    """plan-table: cell_plan (cells, H) int, −1 padded after cell_plan_length actions; the table
    action is the plan's first action; a cell has a plan iff it has a table action."""
    if bk.plan_horizon is None:
        raise ArtifactError("manifest.backup.plan_horizon: required for a plan-table backup")
    H = bk.plan_horizon
    plan = _require(None, arrays, "cell_plan", "the per-cell backup plans")
    length = _require(None, arrays, "cell_plan_length", "the per-cell plan lengths")
    _expect_shape("cell_plan", plan, (cells, H), "i")
    _expect_shape("cell_plan_length", length, (cells,), "i")
    L = check_plan_arrays(plan, length, k, "cell_plan", "cell_plan_length")
    p = plan.astype(np.int64)
    has = L > 0
    if "cell_plan_margin" in arrays:
        _expect_shape("cell_plan_margin", arrays["cell_plan_margin"], (cells,), "f")
        if np.any(arrays["cell_plan_margin"][has] < 0):
            raise ArtifactError("array 'cell_plan_margin': a certified plan has a negative margin")
    if np.any(has != (tb >= 0)) or np.any(tb[has] != p[has, 0]):
        raise ArtifactError("array 'cell_backup': must be the first plan action where a plan exists, -1 elsewhere")


def _validate_reset_box(manifest: Manifest) -> None:
    """reset_box > 0: the shield treats a first-step measurement of R = [−r, r]^n as covered,
    so the plan certificate must have certified exactly that start set (certificate.plans)."""
    r = manifest.reset_box
    if manifest.backup.kind != "plan-table":
        raise ArtifactError(f"manifest.reset_box: {r} needs a plan-table backup that certifies the reset "
                            f"box, got backup.kind '{manifest.backup.kind}'")
    st = manifest.certificate.get("plans")
    if not isinstance(st, dict) or st.get("certified") is not True or st.get("reset_covered") is not True:
        raise ArtifactError(f"manifest.reset_box: {r}, but certificate.plans does not state a certified "
                            "plan table with reset_covered = true")
    cert_r = st.get("reset_box")
    if not isinstance(cert_r, int | float) or isinstance(cert_r, bool) or not float(cert_r) >= r:
        raise ArtifactError(f"manifest.reset_box: {r} exceeds the box the plans certify "
                            f"(certificate.plans.reset_box = {cert_r})")


def _validate_x_shift(manifest: Manifest) -> None:
    """plans_x_shift_max > 0: the shield slides V(c_n) along x by |s| ≤ s_max, so the plan
    certificate must have been built with at least that s_max, and s_max < x_threshold."""
    s = manifest.plans_x_shift_max
    if manifest.backup.kind != "plan-table" or manifest.safe_set is not None:
        raise ArtifactError(f"manifest.plans_x_shift_max: {s} needs an ellipsoid plan-table backup, got backup.kind "
                            f"'{manifest.backup.kind}'")
    xt = manifest.plant.parameters.get("x_threshold", 2.4)
    if not s < xt:
        raise ArtifactError(f"manifest.plans_x_shift_max: {s} must be below the plant's x_threshold {xt}")
    st = manifest.certificate.get("plans")
    cert_s = st.get("x_shift_max") if isinstance(st, dict) else None
    if (not isinstance(st, dict) or st.get("certified") is not True or not isinstance(cert_s, int | float)
            or isinstance(cert_s, bool) or not float(cert_s) >= s):
        raise ArtifactError(f"manifest.plans_x_shift_max: {s} exceeds the shift the plans certify "
                            f"(certificate.plans.x_shift_max = {cert_s})")


def _cell_set(manifest: Manifest, arrays: Mapping[str, np.ndarray]):
    """Validate and build the fibered cell set of a ``safe_set.kind = "cells"`` artifact."""
    from shieldkit.safety.cells_fibered import fiber_set_from_arrays

    ss = manifest.safe_set
    if manifest.action_space.kind != "discrete":
        raise ArtifactError("manifest.safe_set.kind: 'cells' needs a discrete action space")
    return fiber_set_from_arrays(
        arrays, manifest.noise_bound, ss.fiber_axis, ss.radius, ss.fiber_eps, int(manifest.action_space.n),
        float(manifest.plant.parameters.get("x_threshold", 2.4)), ArtifactError)



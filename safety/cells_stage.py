"""The cart-pole cell certificate in one call: grid, plans, successors, fixed point, statistics.

Used by ``bench/bench_cells.py`` and by the pipeline stage ``certify.discrete_backup = "cells"``.
"""

from __future__ import annotations

import itertools
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shieldkit.safety.cell_enclosures import (
    cartpole_fiber_successors,
    observation_noise,
    pole_plan_tables,
)
from shieldkit.safety.cells import noise_radius_cells
from shieldkit.safety.cells_fibered import FiberSet, fibered_fixed_point
from shieldkit.safety.grid import Grid

#: the reference box R of the volume figure: |x| ≤ 2.4, |ẋ| ≤ 2, |θ| ≤ 0.2095, |θ̇| ≤ 2
REFERENCE_BOX = np.array([2.4, 2.0, 0.2095, 2.0])


def plan_family(lengths, n_actions: int = 2) -> np.ndarray:
    """Every action sequence of each length in ``lengths``, (P, max) int8, −1 padded."""
    H = max(lengths)
    rows = [list(s) + [-1] * (H - L) for L in lengths for s in itertools.product(range(n_actions), repeat=L)]
    return np.array(rows, np.int8)


@dataclass(frozen=True)
class CellCertificate:
    """Outcome of :func:`certify_cartpole_cells`: the set, its plans and the measured figures."""

    cells: FiberSet
    plans: np.ndarray
    stats: dict = field(default_factory=dict)

    @property
    def empty(self) -> bool:
        return not np.any(self.cells.a <= self.cells.b)


def certify_cartpole_cells(shape=(60, 40, 40), xdot_max: float = 2.2, thetadot_max: float = 2.2,
                           plan_lengths=(1, 5), noise=(0.0, 0.0, 0.01, 0.01), masspole=(0.08, 0.12),
                           x_limit: float = 2.4, theta_limit: float = 0.2095, forces=(-10.0, 10.0),
                           progress=None, coords: str = "xdot", q_max: float = 3.0,
                           split_v: bool = False, split_w: bool = False, fiber_aware: bool = False,
                           pad: bool = False, prune: bool = False) -> CellCertificate:
    """Certify the fibered cell set of CartPole-v1 (±10 N) under noise ``noise`` and the mass box.

    Measured cells are split by the true θ cell they can hide (``theta_offset`` parts), the other
    axes are inflated by δ (+ float32 rounding).  Returns the set and figures: volume fraction
    of :data:`REFERENCE_BOX`, extents, cells, iterations, seconds, peak memory.

    ``coords``: "xdot" (the z grid over (ẋ, θ, θ̇), |ẋ| ≤ ``xdot_max``) or "q" (over
    (q, θ, θ̇), q = ẋ + k θ̇, |q| ≤ ``q_max``, :mod:`shieldkit.safety.cells_qcoord`; the noise
    in q is δẋ + k δθ̇).  ``split_v``: the measured cells are also split by the true ẋ (q) cell
    (parts of M ⊕ δ in the neighbouring cells serve only those cells' states); ``split_w``:
    likewise by the true θ̇ cell; ``fiber_aware``: a true cell near M constrains M's decision only
    near its own fiber (:func:`shieldkit.safety.cells_fibered.fibered_fixed_point`); ``pad``: one
    ring of cells beyond the box on every z axis, never in S, where measured states of the border
    cells still find a decision (without it a state of a border cell measurable off the grid has
    none); θ's constraint stays ±``theta_limit``.
    """
    from shieldkit.safety.cells_qcoord import action_gain, q_map, q_noise

    t0 = time.perf_counter()
    if coords not in ("xdot", "q"):
        raise ValueError(f"coords: 'xdot' or 'q', got {coords!r}")
    k = action_gain() if coords == "q" else None
    vmax = xdot_max if k is None else q_max + k * thetadot_max  # |ẋ| on the grid (float32 rounding)
    zg = Grid([-(xdot_max if k is None else q_max), -theta_limit, -thetadot_max],
              [xdot_max if k is None else q_max, theta_limit, thetadot_max], shape)
    ring = None
    if pad:  # the same cells, one more on each side of each axis
        zg = Grid(zg.lo - zg.spacing, zg.hi + zg.spacing, zg.shape + 2)
        inner = np.zeros(tuple(zg.shape), bool)
        inner[1:-1, 1:-1, 1:-1] = True
        ring = ~inner.ravel()
    g4 = Grid([-x_limit, -vmax, -theta_limit, -thetadot_max], [x_limit, vmax, theta_limit, thetadot_max],
              np.r_[1, zg.shape])
    d = observation_noise(noise, g4)
    dz = d[1:] if k is None else q_noise(d, k)
    r = noise_radius_cells(zg, dz)
    plans = plan_family(plan_lengths)
    box = {"masspole": tuple(masspole)}
    parts = []
    offs = [range(-int(r[j]), int(r[j]) + 1) if sp else (None,) for j, sp in ((2, split_w), (0, split_v))]
    for ow, o in itertools.product(offs[0], range(-int(r[1]), int(r[1]) + 1)):
        g4z = Grid(np.r_[-x_limit, zg.lo], np.r_[x_limit, zg.hi], np.r_[1, zg.shape])
        vm = 0.0 if k is None else float(zg.hi[0] - zg.lo[0] + k * (zg.hi[2] - zg.lo[2]))
        t = pole_plan_tables(g4z, plans, forces, box, inflate=np.r_[0.0, dz], theta_offset=o, q_gain=k, v_max=vm,
                             w_offset=ow, theta_range=(-theta_limit, theta_limit))  # shared by the v_offset parts
        for ov in offs[1]:
            p = cartpole_fiber_successors(zg, plans, forces, box, x_limit=x_limit, inflate=dz, theta_offset=o,
                                          q_gain=k, v_offset=ov, w_offset=ow, tables=t)
            p["theta_offset"] = o
            p.update({key: val for key, val in (("v_offset", ov), ("w_offset", ow)) if val is not None})
            parts.append(p)
    centre = [i for i, p in enumerate(parts) if p["theta_offset"] == 0 and p.get("v_offset", 0) == 0
              and p.get("w_offset", 0) == 0][0]
    t1 = time.perf_counter()
    fs = fibered_fixed_point(zg, parts[centre], r, x_limit=x_limit, x_eps=float(d[0]), measured=parts,
                             progress=progress, zmap=None if k is None else q_map(k), fiber_aware=fiber_aware, prune=prune,
                             init=None if ring is None else (np.where(ring, np.inf, -x_limit),
                                                             np.where(ring, -np.inf, x_limit)))
    R = REFERENCE_BOX
    stats = {
        "grid_shape": [int(s) for s in zg.shape], "z_cells": int(zg.n_cells),
        "nonempty_cells": int((fs.a <= fs.b).sum()), "volume_fraction_R": fs.volume_fraction(-R, R),
        "extents": fs.extents(), "plans": int(len(plans)), "plan_lengths": list(plan_lengths),
        "noise": list(map(float, noise)), "radius": r.tolist(), "iterations": fs.stats["iterations"],
        "seconds_successors": t1 - t0, "seconds_fixed_point": fs.stats["seconds"],
        "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time(), "coords": coords, "split_v": split_v, "split_w": split_w, "fiber_aware": fiber_aware, "pad": pad, "prune": prune,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if k is not None:
        stats["q_gain"] = k
    return CellCertificate(fs, plans, stats)


def certify_cartpole_anchored(shape=(60, 40, 40), xdot_max: float = 2.2, thetadot_max: float = 2.2,
                              plan_lengths=(1, 5), noise=(0.0, 0.0, 0.01, 0.01), masspole=(0.08, 0.12),
                              x_limit: float = 2.4, theta_limit: float = 0.2095, forces=(-10.0, 10.0),
                              face=None, quantum: float = 1e-3, progress=None) -> CellCertificate:
    """The class-indexed fibered set (:mod:`shieldkit.safety.cells_anchored`) of CartPole-v1.

    ``face`` (3,) bool per z axis (ẋ, θ, θ̇): face classes, else anchored windows (default:
    face classes wherever 2δ'' < w, i.e. where a cell has an interior class).
    """
    from shieldkit.safety.cells_anchored import (
        anchor_width,
        anchored_fixed_point,
        enclosure_starts,
        runtime_delta,
    )

    t0 = time.perf_counter()
    zg = Grid([-xdot_max, -theta_limit, -thetadot_max], [xdot_max, theta_limit, thetadot_max], shape)
    g4 = Grid(np.r_[-x_limit, zg.lo], np.r_[x_limit, zg.hi], np.r_[1, zg.shape])
    d = observation_noise(noise, g4)
    dz = runtime_delta(d[1:])
    fa = (2 * dz < zg.spacing) if face is None else np.asarray(face, bool)
    if np.any(fa & (2 * dz >= zg.spacing)):
        raise ValueError(f"face: face classes need 2δ'' < w, got δ'' = {dz.tolist()}, w = {zg.spacing.tolist()}")
    m = np.where(fa, 1, anchor_width(dz, zg.spacing))
    plans = plan_family(plan_lengths)
    succ = cartpole_fiber_successors(zg, plans, forces, {"masspole": tuple(masspole)}, x_limit=x_limit,
                                     starts=enclosure_starts(zg, fa, dz))
    t1 = time.perf_counter()
    fs = anchored_fixed_point(zg, succ, m, fa, x_limit=x_limit, x_eps=float(d[0]), quantum=quantum, delta=dz,
                              progress=progress)
    del succ
    R = REFERENCE_BOX
    stats = {
        "rule": "classes", "grid_shape": [int(s) for s in zg.shape], "z_cells": int(zg.n_cells),
        "classes": int(fs.stats["classes"]), "anchor_width": m.tolist(), "face": fa.tolist(),
        "nonempty_cells": int((fs.a <= fs.b).sum()), "volume_fraction_R": fs.volume_fraction(-R, R),
        "extents": fs.extents(), "plans": int(len(plans)), "plan_lengths": list(plan_lengths),
        "noise": list(map(float, noise)), "iterations": fs.stats["iterations"], "converged": fs.stats["converged"],
        "seconds_successors": t1 - t0, "seconds_fixed_point": fs.stats["seconds"],
        "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time(),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    return CellCertificate(fs, plans, stats)


def write_cell_artifact(cert: CellCertificate, base, out) -> Path:
    """The discrete artifact ``base`` (its ellipsoid, tables and plans stay, for comparison) with
    the cell set as its safe set (``safe_set.kind = "cells"``), written to ``out``."""
    from shieldkit.safety.artifact import read_artifact, write_artifact
    from shieldkit.safety.cells_fibered import fiber_arrays

    art = read_artifact(base)
    plans = None if (cert.plans[:, 1:] < 0).all() and len(cert.plans) == art.n_actions else cert.plans
    arrays = {k: np.asarray(v) for k, v in art.arrays.items() if not k.startswith("cells_")}
    if getattr(cert.cells, "width", None) is not None:  # anchored classes (cells_anchored.py)
        from shieldkit.safety.cells_anchored import anchored_arrays

        if not cert.stats.get("converged", False):
            raise ValueError("write_cell_artifact: the anchored fixed point did not converge (tables unsound)")
        arrays.update(anchored_arrays(cert.cells, plans))
    else:
        arrays.update(fiber_arrays(cert.cells, plans))
    fields = art.manifest.model_dump(mode="python", exclude={"arrays", "integrity", "created", "grid", "safe_set",
                                                             "schema_version", "toolkit_version"})
    # δ of the whole artifact: the cell set's (tables certified for a larger δ hold for it too)
    noise = np.asarray(cert.stats.get("noise", art.noise_bound), float)
    arrays["noise_bound"] = noise
    fields["noise_bound"] = noise.tolist()
    fields["safe_set"] = {"kind": "cells", "fiber_axis": 0, "radius": [int(r) for r in cert.cells.radius],
                          "fiber_eps": float(cert.cells.x_eps), "certificate": json_safe(cert.stats)}
    return write_artifact(out, arrays, **fields)


def json_safe(d: dict) -> dict:
    """The statistics as plain JSON values (floats, ints, lists)."""
    import json

    return json.loads(json.dumps(d, default=float))


def _starts_in_set(art, n_starts: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4) true starts uniform in the artifact's cell set S and (n,) pole masses in its box,
    a third at each end of the box (where the model error is largest)."""
    from shieldkit.synthesis.plant import NOMINAL

    box = np.array([1.0, 1.1, 1.0, 1.1]) * REFERENCE_BOX
    X = np.empty((0, 4))
    while len(X) < n_starts:
        Y = rng.uniform(-box, box, (20 * n_starts, 4))
        X = np.r_[X, Y[art.cell_set.contains(Y)]][:n_starts]
    lo, hi = art.manifest.uncertainty.get("masspole", (NOMINAL.masspole, NOMINAL.masspole))
    m = rng.uniform(lo, hi, n_starts)
    m[: n_starts // 3] = lo
    m[n_starts // 3: 2 * n_starts // 3] = hi
    return X, m


def falsify_cells_shield(art, agent: str = "random", n_starts: int = 10_000, horizon: int = 500, seed: int = 0,
                         noise_mode: str = "uniform", K=(2.0, 4.0, 50.0, 10.0)) -> dict:
    """The real :class:`~shieldkit.safety.shield.ShieldFilter` on a cells artifact, on the true plant.

    Starts uniform in S (rejection from a box around R), pole mass (and the other intervals of
    ``uncertainty``) drawn per start, sensor noise in ±δ every step (``"vertex"``: a random corner),
    proposals from ``agent``: "random", "wrong-sign" (−sign(Kx̂): pushes the pole over) or
    "adversarial" (the action whose nominal next state is nearest the set's x edge, with vertex
    noise).  The plant is :func:`shieldkit.synthesis.plant.step`, tested equal to Gymnasium's
    ``CartPole-v1`` step (tests/test_plant.py).  Counts terminations and decisions (steps that
    are not ``backup_plan``) with the true state outside S or flagged outside the certificate.
    """
    from shieldkit.safety.shield import REASON_CODE, ShieldFilter
    from shieldkit.synthesis.plant import NOMINAL, is_terminal, step

    rng = np.random.default_rng(seed)
    shield = ShieldFilter(art)
    fs = art.cell_set
    X, m = _starts_in_set(art, n_starts, rng)
    alive = np.ones(n_starts, bool)
    noise = art.noise_bound
    Kv = np.asarray(K, float)
    plan_code, out_codes = REASON_CODE["backup_plan"], (REASON_CODE["outside_certificate"], REASON_CODE["nan_observation"])
    res = {"agent": agent, "starts": n_starts, "horizon": horizon, "terminations": 0, "decisions_outside_S": 0,
           "decisions_flagged_outside": 0, "decisions": 0, "interventions": 0, "steps": 0}
    t0 = time.perf_counter()
    for _ in range(horizon):
        if not alive.any():
            break
        e = rng.uniform(-1, 1, X.shape) if noise_mode == "uniform" and agent != "adversarial" else rng.choice([-1.0, 1.0], X.shape)
        M = (X + e * noise).astype(np.float32).astype(float)
        if agent == "random":
            a = rng.integers(0, 2, n_starts)
        elif agent == "wrong-sign":
            a = (M @ Kv < 0).astype(int)
        else:  # adversarial: push toward the nearer x limit's side the set cares about most
            a = (M[:, 0] + 0.5 * M[:, 1] > 0).astype(int)
        ex, rec = shield.filter_batch(M, a)
        dec = alive & (rec["reason_code"] != plan_code)
        res["decisions"] += int(dec.sum())
        res["decisions_outside_S"] += int((dec & ~fs.contains(X)).sum())
        res["decisions_flagged_outside"] += int((dec & np.isin(rec["reason_code"], out_codes)).sum())
        res["interventions"] += int((alive & rec["intervened"]).sum())
        res["steps"] += int(alive.sum())
        Xn = step(X, art.forces[ex], NOMINAL, masspole=m)
        X = np.where(alive[:, None], Xn, X)
        term = alive & is_terminal(X)
        res["terminations"] += int(term.sum())
        alive &= ~term
    res["seconds"] = time.perf_counter() - t0
    return res


def falsify_cells(art, agent: str, n_starts: int = 10_000, horizon: int = 500, seed: int = 0,
                  noise=(0.0, 0.0, 0.01, 0.01), masspole=(0.08, 0.12), K=(2.0, 4.0, 50.0, 10.0)) -> dict:
    """Gymnasium's own CartPole from starts uniform in S, through the real
    :class:`~shieldkit.safety.shield.ShieldFilter` of the cells artifact ``art``.

    ``agent``: "random", "wrong-sign" (the negated bang-bang sign(Kx̂), pushes the pole over) or
    "adversarial" (random proposals with the noise at the δ-box vertices).  Pole mass drawn per
    episode from ``masspole``'s ends and inside, noise uniform in ±δ.  Counts terminations and
    decisions made while the true state is outside S.
    """
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    from shieldkit.safety.artifact import read_artifact
    from shieldkit.safety.shield import ShieldFilter

    art = art if not isinstance(art, str | Path) else read_artifact(art)
    rng = np.random.default_rng(seed)
    fs = art.cell_set
    lo, hi = -REFERENCE_BOX * np.array([1, 1.1, 1, 1.1]), REFERENCE_BOX * np.array([1, 1.1, 1, 1.1])
    starts = []
    while len(starts) < n_starts:
        X = rng.uniform(lo, hi, (20 * n_starts, 4))
        starts.extend(X[fs.contains(X)][: n_starts - len(starts)])
    env = CartPoleEnv()
    env.reset(seed=seed)
    shield = ShieldFilter.from_artifact(art)
    d = np.asarray(noise, float)
    Kv = np.asarray(K, float)
    out = {"agent": agent, "starts": n_starts, "horizon": horizon, "terminations": 0, "decisions_outside": 0,
           "decisions": 0, "interventions": 0, "steps": 0}
    for s0 in starts:
        m = float(rng.choice([masspole[0], masspole[1], rng.uniform(*masspole)]))
        env.masspole, env.total_mass, env.polemass_length = m, m + env.masscart, m * env.length
        env.state = np.array(s0, np.float64)
        env.steps_beyond_terminated = None
        shield.reset()
        for _ in range(horizon):
            x = np.array(env.state, float)
            e = (np.sign(rng.uniform(-1, 1, 4)) if agent == "adversarial" else rng.uniform(-1, 1, 4)) * d
            obs = (x + e).astype(np.float32)
            a = {"random": int(rng.integers(2)), "wrong-sign": int(Kv @ obs < 0),
                 "adversarial": int(rng.integers(2))}[agent]
            if not shield.plan_running:
                out["decisions"] += 1
                out["decisions_outside"] += int(not fs.contains(x[None])[0])
            ex, _ = shield.filter(obs, a)
            out["interventions"] += int(ex != a)
            _, _, term, _, _ = env.step(ex)
            out["steps"] += 1
            if term:
                out["terminations"] += 1
                break
    return out


def falsify_cells_gym_vector(art, agent: str = "random", n_starts: int = 10_000, horizon: int = 500,
                             seed: int = 0, K=(2.0, 4.0, 50.0, 10.0)) -> dict:
    """:func:`falsify_cells_shield` on Gymnasium's own batched cart-pole
    (``gymnasium.envs.classic_control.cartpole.CartPoleVectorEnv``, the CartPole-v1 formula and
    Euler step, one pole mass per env as an (N,) parameter array): starts uniform in S, noise
    uniform in ±δ (``"adversarial"``: δ-box vertices) on the float32 observation the env returns
    (the env's float64 state + noise, cast), the real batched shield, 0 terminations and 0
    decisions outside S wanted.  An env is no longer counted after its first termination."""
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    from shieldkit.safety.shield import REASON_CODE, ShieldFilter

    rng = np.random.default_rng(seed)
    shield = ShieldFilter(art)
    fs = art.cell_set
    X, m = _starts_in_set(art, n_starts, rng)
    env = CartPoleVectorEnv(num_envs=n_starts, max_episode_steps=horizon + 1)
    env.reset(seed=seed)
    env.masspole = m
    env.total_mass = m + env.masscart
    env.polemass_length = m * env.length
    env.state = X.T.copy()
    noise = np.asarray(art.noise_bound, float)
    Kv = np.asarray(K, float)
    alive = np.ones(n_starts, bool)
    plan_code = REASON_CODE["backup_plan"]
    res = {"agent": agent, "env": "gymnasium CartPoleVectorEnv", "starts": n_starts, "horizon": horizon,
           "terminations": 0, "decisions_outside_S": 0, "decisions": 0, "interventions": 0, "steps": 0}
    t0 = time.perf_counter()
    shield.reset_batch()
    for _ in range(horizon):
        if not alive.any():
            break
        Xt = np.asarray(env.state, float).T.copy()
        e = rng.choice([-1.0, 1.0], Xt.shape) if agent == "adversarial" else rng.uniform(-1, 1, Xt.shape)
        M = (Xt + e * noise).astype(np.float32).astype(float)
        if agent == "random":
            a = rng.integers(0, 2, n_starts)
        elif agent == "wrong-sign":
            a = (M @ Kv < 0).astype(int)
        else:
            a = (M[:, 0] + 0.5 * M[:, 1] > 0).astype(int)
        ex, rec = shield.filter_batch(M, a)
        dec = alive & (rec["reason_code"] != plan_code)
        res["decisions"] += int(dec.sum())
        res["decisions_outside_S"] += int((dec & ~fs.contains(Xt)).sum())
        res["interventions"] += int((alive & rec["intervened"]).sum())
        res["steps"] += int(alive.sum())
        _, _, term, _, _ = env.step(np.asarray(ex, np.int64))
        res["terminations"] += int((alive & term).sum())
        alive &= ~term
    res["seconds"] = time.perf_counter() - t0
    return res

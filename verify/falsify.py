"""Falsification of a grid certificate's backup table: Monte Carlo, adversarial search, bound checks.

The shield itself (keep / alternative / backup / plans) is falsified by
:mod:`shieldkit.verify.falsify_shield`, which drives ``ShieldFilter.filter_batch``; this module
tests the *certificate's claims* about its backup table and plant bounds.

* :func:`falsify_backup` simulates many starts sampled uniformly in V(c_n) under
  the certified per-cell backup, looked up at the *measured* state, with the true
  parameters drawn per start from the certified box and sensor noise uniform in
  ±δ at every step.  It counts exits from V(c_n), terminations and lookups that
  found no certified action.  A sound certificate gives zero of all three.
* :func:`adversarial_search` maximizes V(x_k)/c_n over starts in V(c_n),
  parameters in the box and noise sequences in ±δ (batch random search, then a
  vectorized hill climb, then scipy Powell polishing on the best candidates).
* :func:`falsify_saturated_linear` does the Monte Carlo run for the continuous-force backup
  u = clip(K m, ±u_max) (uniform or greedy worst-vertex noise).
* :func:`check_plant_within_bounds` (:mod:`~shieldkit.verify.falsify_bounds`, re-exported) tests whether a plant's transitions lie in
  the model-error bound the certificate was built on (parameter box or GP
  band): a certificate used on a plant outside its stated bounds is detected.

**One input shape.**  Every entry point takes the certificate as its first argument, ``source``:
an :class:`~shieldkit.safety.artifact.Artifact` (the documented contract), a
:class:`~shieldkit.safety.certify.CertificateResult` (straight from the certifier, before an
artifact is written) or the typed view itself (:class:`BackupTable` for the table backup,
:class:`SaturatedLaw` for the continuous law), resolved by :func:`backup_table` /
:func:`saturated_law`.  The nominal plant ``params`` defaults to the artifact's own
(``manifest.plant``), and the parameter box to the certified one; ``plant`` (a
:class:`~shieldkit.verify.falsify_plant.PlantUnderTest`) adds friction to the true plant.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.optimize as so

from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams, is_terminal
from shieldkit.synthesis.validate import PARAM_NAMES, param_intervals
from shieldkit.verify.falsify_bounds import (
    BoundCheckReport,
    check_plant_within_bounds,
    model_error_bound,
)
from shieldkit.verify.falsify_plant import PlantUnderTest
from shieldkit.verify.falsify_shield import sample_ellipsoid, sample_params
from shieldkit.verify.falsify_source import (
    BackupTable,
    SaturatedLaw,
    Source,
    backup_table,
    saturated_law,
    table_and_box,
)

__all__ = ["AdversarialReport", "BackupTable", "BoundCheckReport", "FalsificationReport", "SaturatedLaw", "Source",
           "adversarial_search", "backup_table", "check_plant_within_bounds", "falsify_backup",
           "falsify_saturated_linear", "model_error_bound", "sample_ellipsoid", "saturated_law"]


@dataclass(frozen=True)
class FalsificationReport:
    n_starts: int
    horizon: int
    n_exits: int  # trajectories that left V(c_n) at some step
    n_terminated: int  # trajectories that hit the Gymnasium termination test
    n_uncertified_lookups: int  # steps whose measured state had no certified action
    max_v_ratio: float  # max V(x_t) / c_n over all starts and steps
    worst_start: np.ndarray
    worst_params: dict
    seconds: float
    extra: dict = field(default_factory=dict)

    @property
    def sound(self) -> bool:
        return self.n_exits == 0 and self.n_terminated == 0 and self.n_uncertified_lookups == 0

    def summary(self) -> dict:
        return {"n_starts": self.n_starts, "horizon": self.horizon, "n_exits": self.n_exits,
                "n_terminated": self.n_terminated, "n_uncertified_lookups": self.n_uncertified_lookups,
                "max_v_ratio": self.max_v_ratio, "sound": self.sound, "seconds": self.seconds,
                "worst_start": [float(v) for v in self.worst_start], "worst_params": dict(self.worst_params)}


def _lookup_step(x, noise_t, grid, cell_backup, forces, params, pv, T=None, step_fn=None,
                 plant: PlantUnderTest | None = None):
    m = x + noise_t
    cell = grid.cell_index(m if T is None else m @ T.T)
    a = np.where(cell >= 0, cell_backup[np.maximum(cell, 0)], -1)
    missing = a < 0
    a_used = np.where(missing, 0, a)
    if step_fn is not None:
        return np.asarray(step_fn(x, forces[a_used], pv), float), missing
    return (plant or PlantUnderTest()).step(x, forces[a_used] * pv["force_gain"], params, pv), missing


def falsify_backup(source: Source, *, params: CartPoleParams | None = None, param_box=None, n_starts: int = 10_000,
                   horizon: int = 500, seed: int = 0, step_fn=None, terminal_fn=None,
                   plant: PlantUnderTest | None = None) -> FalsificationReport:
    """Monte Carlo falsification of a certified backup table (see module docstring).

    ``source``: a table :class:`Artifact`, a :class:`CertificateResult` or a :class:`BackupTable`;
    ``params`` (nominal plant) and ``param_box`` default to the certified ones; ``plant`` adds
    friction.  ``step_fn(states, forces, param_values) -> next_states`` replaces the cart-pole
    (``param_values``: dict of per-start arrays of PARAM_NAMES); ``terminal_fn(states)`` then
    replaces the Gymnasium termination test (default: never terminal).
    """
    import time

    t0 = time.perf_counter()
    tab, param_box, params = table_and_box(source, param_box, params)
    grid, P, c_n, backup, forces, noise, T = (tab.grid, tab.P, tab.c_n, tab.cell_backup, tab.forces, tab.noise,
                                              tab.transform)
    if step_fn is not None and terminal_fn is None:
        terminal_fn = lambda s: np.zeros(s.shape[0], bool)  # noqa: E731
    if step_fn is None:
        terminal_fn = lambda s: is_terminal(s, params)  # noqa: E731
    rng = np.random.default_rng(seed)
    x = sample_ellipsoid(P, c_n, n_starts, rng)
    x0 = x.copy()
    pv = sample_params(params, param_box, n_starts, rng)
    exited = np.zeros(n_starts, bool)
    term = np.zeros(n_starts, bool)
    n_missing = 0
    vmax = np.einsum("ni,ij,nj->n", x, P, x)
    for _ in range(horizon):
        nt = rng.uniform(-1, 1, x.shape) * noise
        x, missing = _lookup_step(x, nt, grid, backup, forces, params, pv, T, step_fn, plant)
        n_missing += int(missing.sum())
        v = np.einsum("ni,ij,nj->n", x, P, x)
        vmax = np.maximum(vmax, v)
        exited |= v > c_n
        term |= terminal_fn(x)
    i = int(np.argmax(vmax))
    return FalsificationReport(
        n_starts=n_starts, horizon=horizon, n_exits=int(exited.sum()), n_terminated=int(term.sum()),
        n_uncertified_lookups=n_missing, max_v_ratio=float(vmax.max() / c_n), worst_start=x0[i],
        worst_params={k: float(v[i]) for k, v in pv.items()}, seconds=time.perf_counter() - t0,
    )


def falsify_saturated_linear(source: Source | None = None, *, P=None, c_n=None, K=None, u_max: float | None = None,
                              params: CartPoleParams | None = None, param_box=None, noise=None,
                              n_starts: int = 10_000, horizon: int = 500, seed: int = 0, noise_mode: str = "uniform",
                              start: str = "uniform", plant: PlantUnderTest | None = None) -> FalsificationReport:
    """Monte Carlo falsification of the continuous backup u = clip(K m, ±u_max), m = x + n.

    Starts uniform in V(c_n) (``start="shell"``: on its boundary), true parameters drawn per
    start from the box, noise per step uniform in ±δ (``noise_mode="uniform"``) or a greedy
    adversary (``"worst"``: of the 2^k vertices of the δ box on the noisy coordinates, the one
    that maximizes the true V(x⁺)).  Counts exits from V(c_n) and Gymnasium terminations;
    ``extra`` holds the saturated-step fraction.  ``source`` (a continuous :class:`Artifact`, a
    saturated-linear :class:`CertificateResult` with ``K`` given, or a :class:`SaturatedLaw`)
    supplies P, c_n, K, u_max, δ, the box and the plant; keywords override it (or give it all
    without a source).  ``plant`` adds friction to the true plant.
    """
    import itertools
    import time

    t0 = time.perf_counter()
    if source is not None:
        law = saturated_law(source, K)
        P = law.P if P is None else P
        c_n = law.c_n if c_n is None else c_n
        K = law.K if K is None else K
        u_max = law.u_max if u_max is None else u_max
        noise = law.noise if noise is None else noise
        param_box = law.param_box if param_box is None else param_box
        params = law.params if params is None else params
    params = NOMINAL if params is None else params
    u_max = 10.0 if u_max is None else float(u_max)
    plant = PlantUnderTest() if plant is None else plant
    if P is None or c_n is None or K is None:
        raise ConfigError("falsify_saturated_linear: need P, c_n and K (or a source)")
    if noise_mode not in ("uniform", "worst"):
        raise ConfigError(f"noise_mode: expected 'uniform' or 'worst', got {noise_mode!r}")
    P = np.asarray(P, float)
    K = np.asarray(K, float).ravel()
    noise = np.zeros(4) if noise is None else np.asarray(noise, float)
    if not c_n > 0:
        raise ConfigError("falsify_saturated_linear: empty certificate (c_n = 0)")
    rng = np.random.default_rng(seed)
    x = sample_ellipsoid(P, c_n, n_starts, rng)
    if start == "shell":
        x *= np.sqrt(c_n / np.maximum(np.einsum("ni,ij,nj->n", x, P, x), 1e-300))[:, None]
    x0 = x.copy()
    pv = sample_params(params, param_box, n_starts, rng)
    nz = np.flatnonzero(noise > 0)
    verts = np.array(list(itertools.product((-1.0, 1.0), repeat=nz.size))) if nz.size else np.zeros((1, 0))
    exited = np.zeros(n_starts, bool)
    term = np.zeros(n_starts, bool)
    n_sat = 0
    vmax = np.einsum("ni,ij,nj->n", x, P, x)
    for _ in range(horizon):
        if noise_mode == "uniform":
            nt = rng.uniform(-1, 1, x.shape) * noise
            u = np.clip((x + nt) @ K, -u_max, u_max)
            n_sat += int((np.abs((x + nt) @ K) > u_max).sum())
            x = plant.step(x, u * pv["force_gain"], params, pv)
        else:
            best, bv = None, np.full(n_starts, -np.inf)
            for vt in verts:
                nt = np.zeros(4)
                nt[nz] = vt * noise[nz]
                u = np.clip((x + nt) @ K, -u_max, u_max)
                xn = plant.step(x, u * pv["force_gain"], params, pv)
                v = np.einsum("ni,ij,nj->n", xn, P, xn)
                sel = v > bv
                best = xn if best is None else np.where(sel[:, None], xn, best)
                bv = np.maximum(bv, v)
            x = best
        v = np.einsum("ni,ij,nj->n", x, P, x)
        vmax = np.maximum(vmax, v)
        exited |= v > c_n
        term |= is_terminal(x, params)
    i = int(np.argmax(vmax))
    return FalsificationReport(
        n_starts=n_starts, horizon=horizon, n_exits=int(exited.sum()), n_terminated=int(term.sum()),
        n_uncertified_lookups=0, max_v_ratio=float(vmax.max() / c_n), worst_start=x0[i],
        worst_params={k: float(v[i]) for k, v in pv.items()}, seconds=time.perf_counter() - t0,
        extra={"noise_mode": noise_mode, "start": start, "plant": plant.describe(),
               "saturated_step_fraction": n_sat / float(n_starts * horizon) if noise_mode == "uniform" else None},
    )


@dataclass(frozen=True)
class AdversarialReport:
    worst_v_ratio: float
    worst_k: int
    worst_start: np.ndarray
    worst_params: dict
    per_k: dict  # k -> worst V/c_n found
    n_evaluations: int

    def summary(self) -> dict:
        return {"worst_v_ratio": self.worst_v_ratio, "worst_k": self.worst_k,
                "worst_start": [float(v) for v in self.worst_start], "worst_params": dict(self.worst_params),
                "per_k": {str(k): v for k, v in self.per_k.items()}, "n_evaluations": self.n_evaluations,
                "exceeds_level": bool(self.worst_v_ratio > 1.0)}


def _rollout(z, k, grid, backup, forces, params, pint, noise, P, c_n, T=None, step_fn=None, plant=None):
    """z (N, 4 + 4 + 4k) in [-1, 1]: start (unit-ball coords), params, noise seq → V(x_k)/c_n (N,)."""
    n, d = z.shape[0], P.shape[0]
    u = z[:, :d]
    nu = np.linalg.norm(u, axis=1, keepdims=True)
    u = np.where(nu > 1, u / np.maximum(nu, 1e-300), u)
    L = np.linalg.cholesky(P)
    x = np.sqrt(c_n) * np.linalg.solve(L.T, u.T).T
    pz = (z[:, d : d + 4] + 1) / 2
    pv = {name: pint[j, 0] + pz[:, j] * (pint[j, 1] - pint[j, 0]) for j, name in enumerate(PARAM_NAMES)}
    worst = np.zeros(n)
    for t in range(k):
        nt = z[:, d + 4 + d * t : d + 4 + d * (t + 1)] * noise
        x, _ = _lookup_step(x, nt, grid, backup, forces, params, pv, T, step_fn, plant)
        worst = np.maximum(worst, np.einsum("ni,ij,nj->n", x, P, x) / c_n)
    return worst, x


def adversarial_search(source: Source, *, params: CartPoleParams | None = None, param_box=None,
                       ks=(1, 2, 5, 10, 20), n_random: int = 20_000, n_climb: int = 60, n_polish: int = 3,
                       seed: int = 0, step_fn=None, plant: PlantUnderTest | None = None) -> AdversarialReport:
    """Maximize max_{t<=k} V(x_t)/c_n over starts, parameters and noise sequences (module docstring).

    ``source``, ``params``, ``param_box``, ``step_fn`` and ``plant`` as in :func:`falsify_backup`.
    """
    tab, param_box, params = table_and_box(source, param_box, params)
    grid, P, c_n, backup, forces, noise, T = (tab.grid, tab.P, tab.c_n, tab.cell_backup, tab.forces, tab.noise,
                                              tab.transform)
    pint = param_intervals(params, param_box)
    roll = lambda Z, k: _rollout(Z, k, grid, backup, forces, params, pint, noise, P, c_n, T, step_fn,  # noqa: E731
                                 plant)
    rng = np.random.default_rng(seed)
    per_k, best = {}, (-np.inf, None, None, None)
    n_eval = 0
    for k in ks:
        d = P.shape[0]
        dim = d + 4 + d * k
        Z = rng.uniform(-1, 1, (n_random, dim))
        # bias half the starts to the boundary shell, where exits happen; push noise to its bounds
        Z[: n_random // 2, :d] /= np.linalg.norm(Z[: n_random // 2, :d], axis=1, keepdims=True)
        Z[:, d + 4 :] = np.where(np.abs(Z[:, d + 4 :]) > 0.3, np.sign(Z[:, d + 4 :]), Z[:, d + 4 :])
        f, _ = roll(Z, k)
        n_eval += n_random
        top = np.argsort(-f)[:256]
        Zt, ft = Z[top], f[top]
        step_sz = 0.1
        for _ in range(n_climb):
            cand = np.clip(Zt + rng.normal(0, step_sz, Zt.shape), -1, 1)
            fc, _ = roll(cand, k)
            n_eval += cand.shape[0]
            imp = fc > ft
            Zt[imp], ft[imp] = cand[imp], fc[imp]
            step_sz = max(0.01, step_sz * 0.97)
        for i in np.argsort(-ft)[:n_polish]:
            obj = lambda v, k=k: -roll(np.clip(v, -1, 1)[None], k)[0][0]  # noqa: E731
            r = so.minimize(obj, Zt[i], method="Powell", bounds=[(-1, 1)] * dim,
                            options={"maxfev": 400 + 20 * dim, "xtol": 1e-3, "ftol": 1e-6})
            n_eval += int(r.nfev)
            if -r.fun > ft[i]:
                Zt[i], ft[i] = np.clip(r.x, -1, 1), -r.fun
        j = int(np.argmax(ft))
        per_k[int(k)] = float(ft[j])
        if ft[j] > best[0]:
            zj = Zt[j]
            u = zj[:d] / max(1.0, np.linalg.norm(zj[:d]))
            x0 = np.sqrt(c_n) * np.linalg.solve(np.linalg.cholesky(P).T, u)
            pz = (zj[d : d + 4] + 1) / 2
            pv = {name: float(pint[m, 0] + pz[m] * (pint[m, 1] - pint[m, 0])) for m, name in enumerate(PARAM_NAMES)}
            best = (float(ft[j]), int(k), x0, pv)
    return AdversarialReport(worst_v_ratio=best[0], worst_k=best[1], worst_start=best[2], worst_params=best[3],
                             per_k=per_k, n_evaluations=n_eval)

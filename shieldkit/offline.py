"""The offline stages: LMI/LQR → GP band → grid certificates → artifact (interface: :mod:`shieldkit.pipeline`).

Every stage is ``run_<name>(cfg, inp) -> StageResult``: it reads earlier results with
``inp.get(name)``, reports progress through ``inp.report`` and never prints; the driver
(:func:`shieldkit.pipeline.synthesize`) writes each result to ``<out>/stages/``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shieldkit.assumptions import assumption, plant_variant
from shieldkit.config import RunConfig
from shieldkit.offline_plans import decrease_statement
from shieldkit.report import QUIET, Reporter
from shieldkit.stages import read_stage
from shieldkit.synthesis import plant
from shieldkit.synthesis.ellipsoid import cartpole_state_bounds, constraint_level
from shieldkit.synthesis.errors import CertificationError


@dataclass(frozen=True)
class StageResult:
    """One stage's output: JSON-safe ``meta`` (stages/<name>.json) and numeric ``arrays`` (.npz)."""

    name: str
    meta: dict
    arrays: dict = field(default_factory=dict)


@dataclass
class StageInputs:
    """What a stage may read: earlier results (from memory, else from ``<out>/stages/``) and the reporter."""

    out: Path
    report: Reporter = QUIET
    results: dict = field(default_factory=dict)

    def get(self, name: str) -> StageResult:
        if name not in self.results:
            meta, arrays = read_stage(self.out, name)
            self.results[name] = StageResult(name, meta, arrays)
        return self.results[name]


def plant_params(cfg: RunConfig) -> plant.CartPoleParams:
    p = cfg.plant
    return plant.CartPoleParams(gravity=p.gravity, masscart=p.masscart, masspole=p.masspole, length=p.length,
                                force_mag=p.force_mag, tau=p.tau)


def param_box(cfg: RunConfig) -> dict[str, tuple[float, float]]:
    """Certified parameter intervals, as ``{name: (lo, hi)}``."""
    u = cfg.uncertainty
    box = {"masspole": tuple(u.masspole)}
    if u.length is not None:
        box["length"] = tuple(u.length)
    if u.force_gain is not None:
        box["force_gain"] = tuple(u.force_gain)
    return box


def run_lmi(cfg: RunConfig, inp: StageInputs) -> StageResult:
    """IT2 T-S model + sub-FOU LMIs (re-checked), and the LQR alternative."""
    from shieldkit.synthesis.lmi import synthesize_it2_lmi
    from shieldkit.synthesis.lqr import lqr_design
    from shieldkit.synthesis.ts_model import (
        cartpole_ts_model,
        default_cartpole_controller,
        model_residual,
    )

    params = plant_params(cfg)
    lc = cfg.lmi
    with inp.report.step(f"IT2 T-S model + sub-FOU LMIs (tau = {lc.tau})"):
        model = cartpole_ts_model(
            params,
            theta_max=lc.theta_max,
            masspole_interval=tuple(cfg.uncertainty.masspole),
            rules=lc.model_rules,
        )
        controller = default_cartpole_controller(lc.theta_max, c=lc.controller_rules)
        res = synthesize_it2_lmi(
            model,
            controller,
            tau=lc.tau,
            decay=lc.decay,
            u_max=lc.u_max,
            state_bounds=np.asarray(lc.state_bounds, float),
            solver=lc.solver,
            n_random=lc.n_recheck,
            rng=cfg.seed,
        )
        lo, hi = cfg.uncertainty.masspole
        region = np.array([[-1.0, 1.0], [-1.5, 1.5], [-lc.theta_max, lc.theta_max], [-2.0, 2.0]])
        residual = model_residual(
            model,
            [params.with_(masspole=m) for m in np.linspace(lo, hi, 5)],
            region,
            u_max=params.force_mag,
            rng=cfg.seed,
        )
    A, B = plant.linearize_upright(params)
    q, r = cfg.lqr.resolved()
    lq = lqr_design(A, B, q, r)
    k_lmi = res.blended_gain(controller, 0.0)
    meta = {
        "lmi": {
            "status": res.status,
            "solver": res.solver,
            "certified": bool(res.certified),
            "tau": res.tau,
            "decay": res.decay,
            "solve_time_s": res.solve_time,
            "recheck_time_s": res.recheck_time,
            "recheck": res.recheck.summary() if res.recheck is not None else None,
            "gains": res.G.tolist(),
            "model_residual": residual,
            "theta_max": lc.theta_max,
            "model_rules": lc.model_rules,
            "controller_rules": lc.controller_rules,
        },
        "lqr": {
            "Q": list(q),
            "R": r,
            "weights": cfg.lqr.weights,
            "K": lq.K.tolist(),
            "poles": [[float(p.real), float(p.imag)] for p in lq.poles],
            "stable": lq.stable,
        },
    }
    ctrl_arrays = controller.to_arrays()
    arrays = {
        "X_lmi": res.X,
        "P_lmi": res.P,
        "G": res.G,
        "K_lmi": k_lmi,
        "K_lqr": lq.K,
        "P_lqr": lq.P,
        **ctrl_arrays,
    }
    return StageResult("lmi", meta, arrays)


def choose_lyapunov(cfg: RunConfig, lmi_arrays: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    """P and K of the discrete certificate (DESIGN §7 item 2)."""
    if cfg.lyapunov.source == "lqr":
        return (
            lmi_arrays["P_lqr"],
            lmi_arrays["K_lqr"],
            {"source": "lqr", "weights": cfg.lqr.weights, "Q": list(cfg.lqr.resolved()[0]),
             "R": cfg.lqr.resolved()[1]},
        )
    from shieldkit.synthesis.sampled_lyapunov import select_sampled_loop_lyapunov

    sel = select_sampled_loop_lyapunov(
        params=plant_params(cfg),
        param_box=param_box(cfg),
        noise=np.asarray(cfg.uncertainty.noise, float),
        budget=cfg.lyapunov.search_budget,
        seed=cfg.seed,
    )
    return sel.P, sel.K, {"source": "search", **sel.record}


def gp_consumed(cfg: RunConfig) -> bool:
    """Whether a certificate of this config uses the GP band: the discrete one (plans or table)
    takes it as its additive model error when ``gp.enabled``; ``enabled = false`` is robust."""
    return cfg.gp.enabled


def _data_lyapunov(cfg: RunConfig, lmi_arrays: dict) -> tuple[np.ndarray, np.ndarray]:
    """(P, K) of the data collection: starts in V_P(c_box), the backup sign(K x) on the noisy
    observation.  For the plans it is the plan certificate's own P (plan-fixed, plan-wide) or the
    sampled-loop LQR P the plan search starts from, so no search runs before the GP."""
    src = cfg.lyapunov.source
    from shieldkit.synthesis.plan_lyapunov import STORED_P

    if src in STORED_P and cfg.certify.discrete_backup == "plans":
        return np.array(STORED_P[src]), lmi_arrays["K_lqr"]
    if src in (*STORED_P, "plan-search", "lqr"):
        return lmi_arrays["P_lqr"], lmi_arrays["K_lqr"]
    P, K, _ = choose_lyapunov(cfg, lmi_arrays)
    return P, K


def run_gp(cfg: RunConfig, inp: StageInputs) -> StageResult:
    """Safe data on the true plant variant → GP model-error band (skipped when nothing consumes it)."""
    from shieldkit.safety.data import collect_model_errors
    from shieldkit.safety.gp import fit_gp_band

    gc = cfg.gp
    if not gp_consumed(cfg):
        return StageResult("gp", {"enabled": False}, {})
    t0 = time.perf_counter()
    P, K = _data_lyapunov(cfg, inp.get("lmi").arrays)
    params = plant_params(cfg)
    c_box = constraint_level(P, cartpole_state_bounds(params))
    variant = {**gc.variant(cfg.uncertainty.masspole, cfg.uncertainty.noise), "noise_seed": cfg.seed}
    with inp.report.step(f"safe data: {gc.n_transitions} transitions on the {gc.plant} plant"):
        Z, _, G, info = collect_model_errors(variant, K, gc.n_transitions, (P, c_box), seed=cfg.seed,
                                             nominal_params=params, **gc.collect_kwargs())
    n_cont = gc.continuous_transitions if cfg.certify.continuous else 0
    if n_cont:
        # the continuous certificate's law applies every force in [-F, F]: data there too, from the
        # same starts, with force noise over the whole range (exploration 1, then clipped)
        with inp.report.step(f"safe data: {n_cont} continuous-force transitions on the {gc.plant} plant"):
            Zc, _, Gc, info_c = collect_model_errors({**variant, "continuous": True}, K, n_cont, (P, c_box),
                                                     exploration=1.0, seed=cfg.seed + 1, nominal_params=params)
        Z, G = np.vstack([Z, Zc]), np.vstack([G, Gc])
        info = {**info, "n_episodes": int(info["n_episodes"]) + int(info_c["n_episodes"])}
    t1 = time.perf_counter()
    with inp.report.step(f"GP model-error band ({min(gc.max_points, len(Z))} points x 4 outputs)"):
        band = fit_gp_band(Z, G, seed=cfg.seed, **gc.fit_kwargs())
    meta = {"enabled": True, "n_transitions": int(len(Z)), "n_continuous_transitions": int(n_cont),
            "n_episodes": int(info["n_episodes"]),
            "plant_variant": {k: v for k, v in variant.items() if k != "noise_seed"},
            "max_abs_error": [float(v) for v in np.abs(G).max(axis=0)],
            "time_s": {"data": t1 - t0, "fit": time.perf_counter() - t1}, **band.hyperparameters()}
    return StageResult("gp", meta, band.to_arrays(prefix="gp_"))


def band_model_error(band, signed: bool = True):
    """The certificates' additive per-step model error from a GP band (a partial, so it pickles
    to the workers); None for no band (the robust certificate).

    signed (the plan certificate): ``(g_lo, g_hi) = w(lo, hi, force)``, μ ∓ βσ enclosed over the
    state box and joined with 0 (shieldkit.safety.gp_enclosure.band_interval_or_nominal: the
    certificate holds on the nominal plant too, g = 0): the plans' centre trajectory takes the
    drift, e_j the half width (safety/plan_bounds.py, ModelError).  Not signed (the one-step
    table and the continuous certificate, which take a symmetric bound only): |μ| + βσ
    (band_upper, which contains 0)."""
    if band is None:
        return None
    from functools import partial

    from shieldkit.safety.gp_enclosure import band_interval_or_nominal, band_upper

    return partial(band_interval_or_nominal if signed else band_upper, band)


def _certify_common(cfg: RunConfig, band, signed: bool = True) -> dict:
    cc = cfg.certify
    return dict(plant=plant_params(cfg), param_box=param_box(cfg), model_error=band_model_error(band, signed),
                noise=np.asarray(cfg.uncertainty.noise, float),
                backend=cc.backend, n_workers=cc.workers, ray_address=cc.ray_address, chunk_size=cc.chunk_size)


def run_certify(cfg: RunConfig, inp: StageInputs) -> StageResult:
    """The discrete grid certificate: backup plans (default) or the one-step +/-F table."""
    from shieldkit.safety.certify import certification_grid, certify_discrete

    lmi_arrays = inp.get("lmi").arrays
    band = load_gp(inp.get("gp")) if gp_consumed(cfg) else None
    if cfg.certify.discrete_backup == "plans":
        from shieldkit.offline_plans import certify_plans

        meta, arrays = certify_plans(cfg, inp.report, lmi_arrays, _certify_common(cfg, band))
        return StageResult("certify", meta, arrays)
    P, K, how = choose_lyapunov(cfg, lmi_arrays)
    common = _certify_common(cfg, band, signed=False)
    params, cc = common["plant"], cfg.certify
    # one spare cell on each side so the level search is never limited by the grid edge
    grid = certification_grid(P, common["noise"], cells=cc.cells, params=params, margin_cells=1)
    c_box = constraint_level(P, cartpole_state_bounds(params))
    with inp.report.step(f"discrete certificate ({grid.n_cells:,} cells x 2 actions)"):
        t0 = time.perf_counter()
        res = certify_discrete(P, grid, forces=(-params.force_mag, params.force_mag), refine=cc.refine, **common)
        meta = _certificate_meta(res, how, c_box, time.perf_counter() - t0)
    return StageResult("certify", meta, _certificate_arrays(res, P, K))


def load_gp(gp: StageResult):
    """The fitted GP band of the gp stage, or None when it is disabled or skipped."""
    from shieldkit.safety.gp import GPBand

    return GPBand.from_arrays(gp.arrays, prefix="gp_") if gp.meta.get("enabled", False) else None


def _certificate_meta(res, how: dict, c_box: float, elapsed: float) -> dict:
    return {
        "lyapunov": how,
        "c_box": c_box,
        "c_n": float(res.c_n),
        "c_0": float(res.c_0),
        "n_cells": int(res.n_cells),
        "n_inside": int(res.n_inside),
        "n_failing": int(res.n_failing),
        "worst_margin": float(res.worst_margin) if np.isfinite(res.worst_margin) else None,
        "lipschitz": {k: float(v) for k, v in res.lipschitz.items() if np.ndim(v) == 0},
        "failures": [[list(map(float, s)), float(m)] for s, m in list(res.failures)[:10]],
        "time_s": elapsed,
    }


def _certificate_arrays(res, P, K) -> dict:
    arrays = {**res.to_arrays(), "P": np.asarray(P, float), "K": np.atleast_2d(np.asarray(K, float))}
    arrays["cell_upper_next_v"] = np.asarray(res.upper_next_v, float)
    if "J_bar" in res.lipschitz:
        arrays["J_bar"] = np.asarray(res.lipschitz["J_bar"], float)
    return arrays


def run_certify_continuous(cfg: RunConfig, inp: StageInputs) -> StageResult:
    """Continuous-force variant: u = clip(K x̂, ±F) with K the re-checked IT2 gain at θ = 0.

    The continuous-time LMI's P is not one-step invariant under measurement noise (the
    noise acts as an input disturbance K n), so P is re-designed for the sampled loop with
    the same K by a discrete-time invariant-ellipsoid LMI; only the grid certificate decides.
    The model error is the parameter box (worst case) ⊕, with ``gp.enabled``, the GP band
    |μ| + βσ enclosed over each cell's state box × the law's force interval on it (symmetric:
    this certificate takes a symmetric additive bound only).
    """
    from shieldkit.safety.certify import certification_grid, certify_saturated_linear
    from shieldkit.synthesis.sampled_lyapunov import noise_invariant_lyapunov

    lmi = inp.get("lmi")
    lmi_arrays = lmi.arrays
    if not lmi.meta["lmi"]["certified"]:
        return StageResult("certify_continuous", {"skipped": "the LMI controller was not certified by the re-check"}, {})
    band = load_gp(inp.get("gp")) if gp_consumed(cfg) else None
    common = _certify_common(cfg, band, signed=False)
    cc = cfg.certify
    params = common["plant"]
    noise = common["noise"]
    K = np.asarray(lmi_arrays["K_lmi"], float).ravel()
    with inp.report.step("P for the sampled continuous loop (invariant-ellipsoid LMI)"):
        des = noise_invariant_lyapunov(K, noise, u_max=params.force_mag, params=params,
                                       param_box=common["param_box"])
    P = des["P"]
    grid = certification_grid(P, noise, cells=cc.continuous_cells, params=params, transform="cholesky")
    kw = common
    with inp.report.step(f"continuous certificate ({grid.n_cells:,} cells, u = clip(K x))"):
        t0 = time.perf_counter()
        res = certify_saturated_linear(P, K, params.force_mag, grid, refine=max(cc.refine, 2),
                                       transform="cholesky", **kw)
        how = {"source": "noise-invariant-lmi", "K": "IT2 LMI gains at theta = 0",
               "lmi_decay": cfg.lmi.decay, "lam": float(des["lam"]), "mu": float(des["mu"]),
               "u_max": params.force_mag,
               "model_error": "robust over the parameter box" if band is None else
               "parameter box + GP band |mu| + beta sigma over each cell's state box and force interval"}
        meta = _certificate_meta(res, how, float(res.c_cap), time.perf_counter() - t0)
    return StageResult("certify_continuous", meta, _certificate_arrays(res, P, K))


def _common_fields(cfg: RunConfig, lmi_meta: dict, gp_meta: dict, cert_meta: dict) -> dict:
    params = plant_params(cfg)
    return dict(
        plant={"name": "cartpole", "parameters": params.as_dict()},
        uncertainty={k: list(v) for k, v in param_box(cfg).items()},
        ts_model={
            "kind": "cartpole-sector",
            "premise": "theta",
            "theta_max": cfg.lmi.theta_max,
            "rules": cfg.lmi.model_rules,
            "tau": cfg.lmi.tau,
            "lmi_certified": lmi_meta["lmi"]["certified"],
            "model_residual": lmi_meta["lmi"]["model_residual"],
        },
        c_n=cert_meta["c_n"],
        c_0=cert_meta["c_0"],
        lipschitz=cert_meta["lipschitz"],
        beta=gp_meta.get("beta"),
        confidence=gp_meta.get("confidence"),
        gp_hyperparameters=gp_meta,
        solver={
            "name": lmi_meta["lmi"]["solver"],
            "status": lmi_meta["lmi"]["status"],
            "recheck_margins": {
                k: float(v)
                for k, v in (lmi_meta["lmi"]["recheck"] or {}).items()
                if isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)
            },
            "details": {"lmi": lmi_meta["lmi"], "lqr": lmi_meta["lqr"]},
        },
        certificate={k: v for k, v in cert_meta.items() if k != "lyapunov"},
    )


def _empty_message(kind: str, meta: dict) -> str:
    return (
        f"the {kind} certificate is empty (c_n = 0): {meta['n_failing']:,} needed cells fail, "
        f"worst margin {meta['worst_margin']}. Try a finer grid (certify.cells), more "
        "refinement (certify.refine), a smaller uncertainty or noise, or lyapunov.source = 'search'."
    )


def run_artifact(cfg: RunConfig, inp: StageInputs) -> StageResult:
    """Write ``<out>/discrete`` and ``<out>/continuous``: one artifact per non-empty certificate."""
    from shieldkit.safety.artifact import write_artifact

    out = inp.out
    lmi_meta = inp.get("lmi").meta
    used_gp = gp_consumed(cfg)
    gp = inp.get("gp") if used_gp else StageResult("gp", {}, {})
    gp_meta, gp_arrays = gp.meta, gp.arrays
    params = plant_params(cfg)
    fm = params.force_mag
    noise = np.asarray(cfg.uncertainty.noise, float)
    written: dict[str, Path] = {}
    refused: dict[str, str] = {}

    cert = inp.get("certify")
    cert_meta, cert_arrays = cert.meta, cert.arrays
    plans = cert_meta.get("kind") == "plans"
    if cert_meta["c_n"] > 0:
        # the GP arrays travel with the certificate that consumed them (and only then)
        arrays = {"noise_bound": noise, **cert_arrays, **gp_arrays}
        fields = _common_fields(cfg, lmi_meta, gp_meta, cert_meta)
        what = ("V(c_n) is invariant under the backup plans (limits kept mid-plan)" if plans
                else "V(c_n) is invariant under the one-step backup table")
        if plans and cert_meta.get("x_shift_max", 0.0) > 0:  # the x-sliding certificate (safety/shield_shift.py)
            what = (f"V(c_n) shifted along x by any |s| <= {cert_meta['x_shift_max']:g} is invariant under the "
                    "backup plans applied to x - s (limits kept mid-plan), the shield holding s")
        fields.update(
            assumption=assumption(cfg, gp_meta if used_gp else None, certificate=what,
                                  decrease=decrease_statement(cert_meta) if plans else None),
            plant_variant=plant_variant(cfg, used_gp),
            action_space={"kind": "discrete", "n": 2},
        )
        if plans:
            fields.update(
                backup={"kind": "plan-table", "gain": "K", "table": "cell_backup",
                        "plan_horizon": int(cert_arrays["cell_plan"].shape[1]),
                        "action_map": {"0": -fm, "1": fm}, "design": cert_meta["lyapunov"]},
                reset_box=float(cert_meta.get("reset_box", 0.0)),
                plans_x_shift_max=float(cert_meta.get("x_shift_max", 0.0)),
                decrease_epsilon=cert_meta.get("decrease_epsilon"),
            )
        else:
            fields["backup"] = {"kind": "table", "gain": "K", "table": "cell_backup",
                                "action_map": {"0": -fm, "1": fm}, "design": cert_meta["lyapunov"]}
        written["discrete"] = write_artifact(out / "discrete", arrays, **fields)
    else:
        kind = "discrete (+/-10 N backup plans)" if plans else "discrete (+/-10 N table backup)"
        refused["discrete"] = _empty_message(kind, cert_meta)

    if cfg.certify.continuous and "skipped" not in inp.get("certify_continuous").meta:
        cc = inp.get("certify_continuous")
        cmeta, carrays = cc.meta, cc.arrays
        if cmeta["c_n"] > 0:
            # the GP arrays travel with it when its model error took the band (gp.enabled)
            arrays = {"noise_bound": noise, **carrays, **gp_arrays}
            fields = _common_fields(cfg, lmi_meta, gp_meta, cmeta)
            fields.update(
                assumption=assumption(cfg, gp_meta if used_gp else None,
                                      certificate="V(c_n) is invariant under u = clip(K x)"),
                plant_variant=plant_variant(cfg, used_gp, continuous=True),
                backup={"kind": "lqr", "gain": "K", "design": {
                    **cmeta["lyapunov"], "law": "u = clip(K x, -u_max, u_max), K = IT2 gains at theta = 0"}},
                action_space={"kind": "continuous", "low": [-fm], "high": [fm]},
            )
            written["continuous"] = write_artifact(out / "continuous", arrays, **fields)
        else:
            refused["continuous"] = _empty_message("continuous (saturated linear law)", cmeta)
    for kind, msg in refused.items():
        inp.report.note(f"[yellow]no {kind} artifact:[/] {msg}")
    if not written:
        raise CertificationError("no artifact written: " + " ".join(refused.values()))
    return StageResult("artifact", {"written": {k: str(v) for k, v in written.items()}, "refused": refused}, {})

"""The offline pipeline: LMI/LQR → GP band → grid certificate → artifact.

Each step reads only what the earlier steps wrote (``<out>/stages/``), so
``shieldkit synthesize --stage X`` can run one step alone. The final artifact
(``<out>/manifest.json`` + ``<out>/arrays.npz``) is the only thing the online
side reads.
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from shieldkit import __version__
from shieldkit.config import RunConfig
from shieldkit.stages import read_stage, write_stage
from shieldkit.synthesis import plant
from shieldkit.synthesis.errors import CertificationError, ConfigError

# --------------------------------------------------------------------------- helpers


def plant_params(cfg: RunConfig) -> plant.CartPoleParams:
    p = cfg.plant
    return plant.CartPoleParams(
        gravity=p.gravity,
        masscart=p.masscart,
        masspole=p.masspole,
        length=p.length,
        force_mag=p.force_mag,
        tau=p.tau,
    )


def param_box(cfg: RunConfig) -> dict[str, tuple[float, float]]:
    """Certified parameter intervals, as ``{name: (lo, hi)}``."""
    u = cfg.uncertainty
    box = {"masspole": tuple(u.masspole)}
    if u.length is not None:
        box["length"] = tuple(u.length)
    if u.force_gain is not None:
        box["force_gain"] = tuple(u.force_gain)
    return box


def largest_box_level(P: np.ndarray, params: plant.CartPoleParams) -> float:
    """Largest c with the bounding box of {xᵀPx ≤ c} inside |x| ≤ 2.4, |θ| ≤ 0.2095."""
    Xinv = np.linalg.inv(P)
    return float(
        min(params.x_threshold**2 / Xinv[0, 0], params.theta_threshold**2 / Xinv[2, 2])
    )


@contextmanager
def _step(console: Console, text: str):
    """A progress line for one long step (spinner + elapsed time)."""
    with Progress(
        SpinnerColumn(),
        TextColumn("[bold]{task.description}"),
        BarColumn(bar_width=None),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as prog:
        task = prog.add_task(text, total=None)
        yield prog
        prog.update(task, total=1, completed=1)


# --------------------------------------------------------------------------- step 1: LMI + LQR


def stage_lmi(cfg: RunConfig, out: Path, console: Console) -> dict:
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
    with _step(console, f"IT2 T-S model + sub-FOU LMIs (tau = {lc.tau})"):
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
    write_stage(out, "lmi", meta, arrays)
    return meta


# --------------------------------------------------------------------------- step 2: GP band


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


def stage_gp(cfg: RunConfig, out: Path, console: Console) -> dict:
    """Safe data on the true plant variant → GP model-error band."""
    from shieldkit.safety.data import collect_transitions, linear_backup, model_error_targets
    from shieldkit.safety.gp import fit_gp_band
    from shieldkit.safety.variants import make_true_plant

    _, lmi_arrays = read_stage(out, "lmi")
    P, K, _ = choose_lyapunov(cfg, lmi_arrays)
    params = plant_params(cfg)
    c_box = largest_box_level(P, params)
    gc = cfg.gp
    if not gc.enabled:
        write_stage(out, "gp", {"enabled": False}, {})
        return {"enabled": False}
    with _step(console, f"safe data: {gc.n_transitions} transitions on the true plant"):
        Z, Xn = collect_transitions(
            lambda: make_true_plant({"masspole": list(cfg.uncertainty.masspole)}),
            linear_backup(K),
            gc.n_transitions,
            starts_in_ellipsoid=(P, c_box),
            exploration=gc.exploration,
            seed=cfg.seed,
            policy_input="state",
        )
        G = model_error_targets(Z, Xn, params)
    with _step(console, f"GP model-error band ({min(gc.max_points, len(Z))} points x 4 outputs)"):
        band = fit_gp_band(
            Z,
            G,
            feature_index=gc.feature_index,
            beta=gc.beta,
            confidence=None if gc.beta is not None else gc.confidence,
            seed=cfg.seed,
            max_points=gc.max_points,
        )
    meta = {"enabled": True, "n_transitions": int(len(Z)), **band.hyperparameters()}
    write_stage(out, "gp", meta, band.to_arrays(prefix="gp_"))
    return meta


def load_gp(out: Path):
    from shieldkit.safety.gp import GPBand

    meta, arrays = read_stage(out, "gp")
    if not meta.get("enabled", False):
        return None
    return GPBand.from_arrays(arrays, prefix="gp_")


# --------------------------------------------------------------------------- step 3: certificate


def certification_grid(cfg: RunConfig, P: np.ndarray, cells=None):
    """Grid box: the bounding box of the largest in-constraint ellipsoid, inflated by δ."""
    from shieldkit.safety.grid import Grid

    params = plant_params(cfg)
    c_box = largest_box_level(P, params)
    half = np.sqrt(c_box * np.diag(np.linalg.inv(P)))
    noise = np.asarray(cfg.uncertainty.noise, float)
    # one spare cell of margin so the level search is never limited by the grid edge
    cells = np.asarray(cfg.certify.cells if cells is None else cells)
    span = half + noise
    span = span * cells / np.maximum(cells - 2, 1)
    return Grid(lo=-span, hi=span, shape=cells), c_box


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


def _certify_continuous(cfg: RunConfig, out: Path, lmi_meta: dict, lmi_arrays: dict, common: dict,
                        console: Console) -> dict:
    """Continuous-force variant: u = clip(K x̂, ±F) with K the re-checked IT2 gain at θ = 0.

    The continuous-time LMI's P is not one-step invariant under measurement noise (the
    noise acts as an input disturbance K n), so P is re-designed for the sampled loop with
    the same K by a discrete-time invariant-ellipsoid LMI; only the grid certificate decides.
    The model error is the robust worst case over the parameter box (no GP band here).
    """
    from shieldkit.safety.certify import certification_grid as cert_grid
    from shieldkit.safety.certify import certify_saturated_linear
    from shieldkit.synthesis.sampled_lyapunov import noise_invariant_lyapunov

    if not lmi_meta["lmi"]["certified"]:
        return {"skipped": "the LMI controller was not certified by the re-check"}
    cc = cfg.certify
    params = common["plant"]
    noise = common["noise"]
    K = np.asarray(lmi_arrays["K_lmi"], float).ravel()
    with _step(console, "P for the sampled continuous loop (invariant-ellipsoid LMI)"):
        des = noise_invariant_lyapunov(K, noise, u_max=params.force_mag, params=params,
                                       param_box=common["param_box"])
    P = des["P"]
    grid = cert_grid(P, noise, cells=cc.continuous_cells, params=params, transform="cholesky")
    kw = {**common, "gp": None}
    with _step(console, f"continuous certificate ({grid.n_cells:,} cells, u = clip(K x))"):
        t0 = time.perf_counter()
        res = certify_saturated_linear(P, K, params.force_mag, grid, refine=max(cc.refine, 2),
                                       transform="cholesky", **kw)
        how = {"source": "noise-invariant-lmi", "K": "IT2 LMI gains at theta = 0",
               "lmi_decay": cfg.lmi.decay, "lam": float(des["lam"]), "mu": float(des["mu"]),
               "u_max": params.force_mag, "model_error": "robust over the parameter box"}
        meta = _certificate_meta(res, how, float(res.c_cap), time.perf_counter() - t0)
    write_stage(out, "certify_continuous", meta, _certificate_arrays(res, P, K))
    return meta


def _certify_plans(cfg: RunConfig, out: Path, lmi_arrays: dict, common: dict, console: Console) -> dict:
    """Discrete ±F backup plans (safety/plans.py): P reshaped for the sampled loop, then certified.

    The model error is the robust worst case over the parameter box (the GP band is not used
    by this certificate); the noise enters once per plan, at its start.
    """
    from shieldkit.safety.plans import PLAN_P, certify_backup_plans, select_plan_lyapunov

    cc = cfg.certify
    params = common["plant"]
    forces = (-params.force_mag, params.force_mag)
    P0, K = lmi_arrays["P_lqr"], lmi_arrays["K_lqr"]
    if cfg.lyapunov.source == "plan-search":
        with _step(console, "P for the sampled two-action loop (seeded Nelder-Mead, pointwise)"):
            P, rec = select_plan_lyapunov(P0, forces, params, common["param_box"], common["noise"],
                                          seed=cfg.seed, maxiter=100 * cfg.lyapunov.search_budget)
        how = {"source": "plan-search", "start": "sampled-loop LQR P", **rec}
    elif cfg.lyapunov.source == "plan-fixed":
        P = np.array(PLAN_P)
        how = {"source": "plan-fixed", "how": "safety.plans.PLAN_P: stored result of an offline Nelder-Mead "
               "search over a Cholesky factor of P (pointwise one-step worst case under noise and mass)"}
    else:
        P, K, how = choose_lyapunov(cfg, lmi_arrays)
    c_box = largest_box_level(P, params)
    with _step(console, f"discrete backup plans ({int(np.prod(cc.plan_cells)):,} cells, horizon "
                        f"{cc.plan_horizon}, levels {list(cc.plan_levels)} x c_box)"):
        t0 = time.perf_counter()
        res = certify_backup_plans(
            P, cells=cc.plan_cells, forces=forces, plant=params, param_box=common["param_box"],
            noise=common["noise"], horizon=cc.plan_horizon, level_fractions=cc.plan_levels,
            backend=cc.backend, n_workers=cc.workers, ray_address=cc.ray_address, max_split=cc.plan_split,
            progress=lambda e: console.print(f"    {json.dumps(e, default=float)}"))
    summ = res.summary()
    meta = {
        "kind": "plans", "lyapunov": how, "c_box": c_box, "c_n": res.c, "c_0": res.c,
        "n_cells": int(res.grid.n_cells), "n_inside": res.n_needed, "n_failing": res.n_failed,
        "worst_margin": None if not np.isfinite(res.worst_return_ratio) else float(res.worst_return_ratio - 1.0),
        "lipschitz": {k: float(v) for k, v in res.region.items()},
        "failures": [[list(map(float, s)), float(m)] for s, m in res.failures[:10]],
        "time_s": time.perf_counter() - t0,
        "plans": {k: v for k, v in summ.items() if k not in ("region",)},
    }
    arrays = {**res.to_arrays(), "K": np.atleast_2d(np.asarray(K, float))}
    write_stage(out, "certify", meta, arrays)
    return meta


def stage_certify(cfg: RunConfig, out: Path, console: Console) -> dict:
    """Grid certificates: the discrete +/-10 N table backup and the continuous saturated law."""
    from shieldkit.safety.certify import certify_discrete

    lmi_meta, lmi_arrays = read_stage(out, "lmi")
    plans = cfg.certify.discrete_backup == "plans"
    P, K, how = (lmi_arrays["P_lqr"], lmi_arrays["K_lqr"], {}) if plans else choose_lyapunov(cfg, lmi_arrays)
    band = None if plans else load_gp(out)
    params = plant_params(cfg)
    noise = np.asarray(cfg.uncertainty.noise, float)
    cc = cfg.certify
    grid, c_box = certification_grid(cfg, P)
    common = dict(plant=params, param_box=param_box(cfg), gp=band, noise=noise, backend=cc.backend,
                  n_workers=cc.workers, ray_address=cc.ray_address, chunk_size=cc.chunk_size)
    if cc.discrete_backup == "plans":
        metas = {"discrete": _certify_plans(cfg, out, lmi_arrays, common, console)}
    else:
        with _step(console, f"discrete certificate ({grid.n_cells:,} cells x 2 actions)"):
            t0 = time.perf_counter()
            res = certify_discrete(P, grid, forces=(-params.force_mag, params.force_mag),
                                   refine=cc.refine, **common)
            meta = _certificate_meta(res, how, c_box, time.perf_counter() - t0)
        write_stage(out, "certify", meta, _certificate_arrays(res, P, K))
        metas = {"discrete": meta}
    if cc.continuous:
        metas["continuous"] = _certify_continuous(cfg, out, lmi_meta, lmi_arrays, common, console)
    return metas


# --------------------------------------------------------------------------- step 4: artifact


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


def stage_artifact(cfg: RunConfig, out: Path, console: Console) -> dict[str, Path]:
    """Write ``<out>/discrete`` and ``<out>/continuous``: one artifact per non-empty certificate."""
    from shieldkit.safety.artifact import write_artifact

    lmi_meta, lmi_arrays = read_stage(out, "lmi")
    gp_meta, gp_arrays = read_stage(out, "gp")
    params = plant_params(cfg)
    fm = params.force_mag
    noise = np.asarray(cfg.uncertainty.noise, float)
    written: dict[str, Path] = {}
    refused: dict[str, str] = {}

    cert_meta, cert_arrays = read_stage(out, "certify")
    if cert_meta["c_n"] > 0 and cert_meta.get("kind") == "plans":
        # the plan certificate covers the model error by the parameter-box worst case: no GP arrays
        arrays = {"noise_bound": noise, **cert_arrays}
        fields = _common_fields(cfg, lmi_meta, {}, cert_meta)
        fields.update(
            backup={"kind": "plan-table", "gain": "K", "table": "cell_backup",
                    "plan_horizon": int(cert_arrays["cell_plan"].shape[1]),
                    "action_map": {"0": -fm, "1": fm}, "design": cert_meta["lyapunov"]},
            action_space={"kind": "discrete", "n": 2},
        )
        written["discrete"] = write_artifact(out / "discrete", arrays, **fields)
    elif cert_meta["c_n"] > 0:
        arrays = {"noise_bound": noise, **cert_arrays, **gp_arrays}
        fields = _common_fields(cfg, lmi_meta, gp_meta, cert_meta)
        fields.update(
            backup={"kind": "table", "gain": "K", "table": "cell_backup",
                    "action_map": {"0": -fm, "1": fm}, "design": cert_meta["lyapunov"]},
            action_space={"kind": "discrete", "n": 2},
        )
        written["discrete"] = write_artifact(out / "discrete", arrays, **fields)
    else:
        refused["discrete"] = _empty_message("discrete (+/-10 N table backup)", cert_meta)

    if cfg.certify.continuous and (out / "stages" / "certify_continuous.json").is_file():
        cmeta, carrays = read_stage(out, "certify_continuous")
        if cmeta["c_n"] > 0:
            # this certificate covers the model error by the robust parameter-box worst case,
            # so the GP band is not part of its contract
            arrays = {"noise_bound": noise, **carrays}
            fields = _common_fields(cfg, lmi_meta, {}, cmeta)
            fields.update(
                backup={"kind": "lqr", "gain": "K", "design": {
                    **cmeta["lyapunov"], "law": "u = clip(K x, -u_max, u_max), K = IT2 gains at theta = 0"}},
                action_space={"kind": "continuous", "low": [-fm], "high": [fm]},
            )
            written["continuous"] = write_artifact(out / "continuous", arrays, **fields)
        else:
            refused["continuous"] = _empty_message("continuous (saturated linear law)", cmeta)
    for kind, msg in refused.items():
        console.print(f"[yellow]no {kind} artifact:[/] {msg}")
    if not written:
        raise CertificationError("no artifact written: " + " ".join(refused.values()))
    for kind, path in written.items():
        console.print(f"[green]{kind} artifact written:[/] {path}")
    return written


# --------------------------------------------------------------------------- commands


def synthesize(cfg: RunConfig, out: Path, stage: str = "all", console: Console | None = None):
    """Run one offline step or all four; print what was certified."""
    console = console or Console()
    out = Path(out)
    steps = ["lmi", "gp", "certify", "artifact"] if stage == "all" else [stage]
    for s in steps:
        if s == "lmi":
            meta = stage_lmi(cfg, out, console)
            print_lmi_summary(meta, console)
        elif s == "gp":
            meta = stage_gp(cfg, out, console)
            print_gp_summary(meta, console)
        elif s == "certify":
            metas = stage_certify(cfg, out, console)
            for kind, meta in metas.items():
                print_certificate_summary(kind, meta, console)
        elif s == "artifact":
            stage_artifact(cfg, out, console)
        else:  # pragma: no cover - typer restricts the choices
            raise ConfigError(f"--stage: unknown step {s!r}")
    return out


def print_lmi_summary(meta: dict, console: Console) -> None:
    lm = meta["lmi"]
    rc = lm["recheck"] or {}
    t = Table(title=f"IT2 sub-FOU LMI (tau = {lm['tau']}, {lm['solver']})", show_header=False)
    t.add_row("solver status", lm["status"])
    verdict = "[green]CERTIFIED[/]" if lm["certified"] else "[red]NOT certified[/]"
    t.add_row("independent re-check", verdict)
    for key in ("min_eig_X", "block_min_margin", "sum_max", "random_worst_overall",
                "sim_fraction_pass", "sim_worst_v_ratio"):
        if rc.get(key) is not None:
            t.add_row(f"  {key}", f"{rc[key]:.4g}")
    for msg in rc.get("messages", []):
        t.add_row("  note", str(msg))
    t.add_row("solve / re-check time", f"{lm['solve_time_s']:.2f} s / {lm['recheck_time_s']:.2f} s")
    for j, g in enumerate(lm["gains"]):
        t.add_row(f"G_{j + 1}", np.array2string(np.asarray(g).ravel(), precision=3))
    t.add_row("model residual", json.dumps({k: round(v, 4) for k, v in lm["model_residual"].items()
                                            if isinstance(v, float)}))
    lq = meta["lqr"]
    t.add_row(f"LQR K ({lq['weights']})", np.array2string(np.asarray(lq["K"]).ravel(), precision=3))
    t.add_row("LQR closed loop stable", str(lq["stable"]))
    console.print(t)


def print_gp_summary(meta: dict, console: Console) -> None:
    if not meta.get("enabled"):
        console.print("GP band disabled: model error covered by the robust worst case.")
        return
    console.print(
        f"GP band: {meta.get('n_train', '?')} training points of {meta['n_transitions']}, "
        f"beta = {meta['beta']:.3f} (confidence {meta['confidence']:.3f})"
    )


def print_certificate_summary(kind: str, meta: dict, console: Console) -> None:
    if "skipped" in meta:
        console.print(f"{kind} certificate skipped: {meta['skipped']}")
        return
    verdict = "[green]non-empty[/]" if meta["c_n"] > 0 else "[red]EMPTY[/]"
    what = ("V <= c_n at every decision, limits kept mid-plan, under the backup plans"
            if meta.get("kind") == "plans" else "invariance of V <= c_n under the backup")
    t = Table(title=f"{kind} grid certificate: {what} ({verdict})", show_header=False)
    t.add_row("P from", json.dumps(meta["lyapunov"]))
    t.add_row("c_n / c_box", f"{meta['c_n']:.5g} / {meta['c_box']:.5g} "
              f"({meta['c_n'] / meta['c_box']:.1%} of the largest in-box level)")
    t.add_row("c_0 (decrease outside)", f"{meta['c_0']:.5g}")
    t.add_row("cells: total / needed / failing",
              f"{meta['n_cells']:,} / {meta['n_inside']:,} / {meta['n_failing']:,}")
    if meta.get("kind") == "plans":
        p = meta["plans"]
        t.add_row("backup plans", f"horizon {p['horizon']}; cells per plan length {p['plan_lengths']}; "
                  f"one-step admissible in {p['one_step_fraction']:.1%} of needed cells")
        t.add_row("worst end-of-plan bound V/c_n - 1", str(meta["worst_margin"]))
    else:
        t.add_row("worst margin (U* - c_n, needed cells)", str(meta["worst_margin"]))
    t.add_row("time", f"{meta['time_s']:.1f} s")
    for k, v in meta["lipschitz"].items():
        t.add_row(f"  {k}", f"{v:.4g}")
    console.print(t)


def inspect_artifact(path: Path, console: Console | None = None, as_json: bool = False) -> None:
    from shieldkit.safety.artifact import read_artifact

    console = console or Console()
    art = read_artifact(path)
    m = art.manifest
    if as_json:
        console.print_json(m.model_dump_json())
        return
    t = Table(title=f"artifact {path}", show_header=False)
    t.add_row("schema / toolkit", f"v{m.schema_version} / {m.toolkit_version}")
    t.add_row("plant", f"{m.plant.name} {json.dumps(m.plant.parameters)}")
    t.add_row("uncertainty", json.dumps(m.uncertainty))
    t.add_row("noise bound", str(m.noise_bound))
    t.add_row("backup", f"{m.backup.kind} (action map {m.backup.action_map})")
    if art.cell_plan is not None:
        L = art.cell_plan_length.astype(int)
        hist = {int(k): int((L == k).sum()) for k in range(1, int(m.backup.plan_horizon) + 1) if (L == k).any()}
        t.add_row("backup plans", f"horizon {m.backup.plan_horizon}; cells per plan length {hist}")
    t.add_row("c_n / c_0", f"{m.c_n:.5g} / {m.c_0:.5g}")
    t.add_row("grid", f"{m.grid.shape} cells over {np.round(m.grid.lo, 3).tolist()} .. "
              f"{np.round(m.grid.hi, 3).tolist()}")
    cert = m.certificate
    if cert:
        t.add_row("cells needed / failing", f"{cert.get('n_inside')} / {cert.get('n_failing')}")
    t.add_row("beta / confidence", f"{m.beta} / {m.confidence}")
    t.add_row("LMI", f"{m.solver.name}: {m.solver.status}, certified="
              f"{m.ts_model.get('lmi_certified')}")
    t.add_row("arrays", ", ".join(f"{k}{tuple(v.shape)}" for k, v in m.arrays.items()))
    console.print(t)
    console.print("[green]hashes and schema verified[/]")


def falsify_artifact(
    path: Path,
    n_starts: int = 10_000,
    horizon: int = 500,
    seed: int = 0,
    masspole=None,
    adversarial: bool = True,
    console: Console | None = None,
) -> dict:
    """Try to break an artifact's certificate on the true plant (mismatch and noise in bounds)."""
    from shieldkit.safety.artifact import read_artifact
    from shieldkit.verify import falsify as fz

    console = console or Console()
    art = read_artifact(path)
    box = {k: tuple(v) for k, v in art.manifest.uncertainty.items()}
    within = True
    if masspole is not None:
        lo, hi = art.manifest.uncertainty.get("masspole", (np.nan, np.nan))
        within = bool(lo <= masspole[0] <= masspole[1] <= hi)
        if not within:
            console.print(f"[bold red]the plant under test (pole mass {tuple(masspole)}) is outside "
                          f"the certified bounds [{lo}, {hi}]: the certificate does not apply, "
                          "and no exit found below proves anything[/]")
        box["masspole"] = tuple(masspole)
    continuous = art.manifest.action_space.kind == "continuous"
    with _step(console, f"falsification: {n_starts:,} starts x {horizon} steps"):
        if continuous:
            rep = fz.falsify_saturated_linear(
                P=art.P, c_n=art.c_n, K=art.K, u_max=float(art.high[0]), param_box=box,
                noise=art.noise_bound, n_starts=n_starts, horizon=horizon, seed=seed,
                noise_mode="worst")
        elif art.cell_plan is not None:
            rep = fz.falsify_artifact_plans(art, param_box=box, n_starts=n_starts, horizon=horizon,
                                            seed=seed, agent="backup")
        else:
            rep = fz.falsify_artifact_backup(art, param_box=box, n_starts=n_starts,
                                             horizon=horizon, seed=seed)
    out = {"falsification": rep.summary(), "plant_within_certified_bounds": within}
    if adversarial:
        with _step(console, "adversarial worst-start search"):
            if continuous:
                # starts on the boundary of V(c_n), worst noise vertex chosen greedily each step
                out["adversarial"] = fz.falsify_saturated_linear(
                    P=art.P, c_n=art.c_n, K=art.K, u_max=float(art.high[0]), param_box=box,
                    noise=art.noise_bound, n_starts=n_starts, horizon=horizon, seed=seed + 1,
                    noise_mode="worst", start="shell").summary()
            elif art.cell_plan is not None:
                # the agent that always proposes the action maximizing the nominal next V, with
                # noise at the vertices of the δ box
                out["adversarial"] = fz.falsify_artifact_plans(
                    art, param_box=box, n_starts=n_starts, horizon=horizon, seed=seed + 1,
                    agent="adversarial", noise_mode="vertex").summary()
                out["random_agent"] = fz.falsify_artifact_plans(
                    art, param_box=box, n_starts=n_starts, horizon=horizon, seed=seed + 2,
                    agent="random").summary()
            else:
                out["adversarial"] = fz.adversarial_search(art, param_box=box, seed=seed).summary()
    console.print_json(json.dumps(out, default=float))
    return out


def shield_demo(path: Path, episodes: int = 20, seed: int = 0, console: Console | None = None) -> dict:
    """A random agent on the true plant variant, with and without the shield built from ``path``."""

    from shieldkit.safety.artifact import read_artifact
    from shieldkit.safety.variants import make_true_plant
    from shieldkit.safety.wrapper import ShieldWrapper

    console = console or Console()
    art = read_artifact(path)
    continuous = art.manifest.action_space.kind == "continuous"
    variant = {"continuous": continuous, "masspole": list(art.manifest.uncertainty["masspole"]),
               "noise": list(art.manifest.noise_bound), "noise_seed": seed}

    def run(shielded: bool) -> dict:
        env = make_true_plant(variant)
        if shielded:
            env = ShieldWrapper(env, art)
        env.action_space.seed(seed)
        lengths, terms = [], 0
        for ep in range(episodes):
            env.reset(seed=seed + ep)
            steps, done = 0, False
            while not done:
                _, _, term, trunc, _ = env.step(env.action_space.sample())
                steps += 1
                done = term or trunc
                terms += int(term)
            lengths.append(steps)
        rate = getattr(env, "intervention_rate", None)
        env.close()
        return {"episodes": episodes, "terminations": terms, "mean_length": float(np.mean(lengths)),
                "intervention_rate": rate}

    with _step(console, f"random agent, {episodes} episodes, with and without the shield"):
        res = {"shielded": run(True), "unshielded": run(False), "variant": variant}
    console.print_json(json.dumps(res, default=float))
    return res


def main_job(cfg: RunConfig, out: Path, console: Console | None = None) -> dict:
    """``make run``: synthesize -> certify -> artifacts -> falsify -> shielded random agent."""
    console = console or Console()
    t0 = time.perf_counter()
    results: dict = {"version": __version__}
    try:
        synthesize(cfg, out, "all", console)
    except CertificationError as exc:
        # An empty certificate is a measured result, not a crash: report it and stop here.
        results["no_artifact"] = str(exc)
        console.print("[bold yellow]no certified safe set: the online stages have nothing to run on[/]")
    for kind in ("discrete", "continuous"):
        path = Path(out) / kind
        if not (path / "manifest.json").is_file():
            continue
        inspect_artifact(path, console)
        results[kind] = {
            "artifact": str(path),
            **falsify_artifact(path, n_starts=cfg.falsify.n_starts, horizon=cfg.falsify.horizon,
                               seed=cfg.seed, console=console),
            "shield_demo": shield_demo(path, seed=cfg.seed, console=console),
        }
    (Path(out) / "run_summary.json").write_text(json.dumps(results, indent=2, default=float))
    console.print(f"[bold]main job finished in {time.perf_counter() - t0:.1f} s[/]; "
                  f"summary in {Path(out) / 'run_summary.json'}")
    return results

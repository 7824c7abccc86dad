"""Human summaries of the offline stages and of an artifact (the console side of the commands)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table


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
    t = meta.get("time_s", {})
    console.print(
        f"GP band on the {meta.get('plant_variant', {})} plant: {meta.get('n_train', '?')} training points of "
        f"{meta['n_transitions']}, beta = {meta['beta']:.3f} (confidence {meta['confidence']:.3f}, "
        f"{meta.get('beta_mode', '?')}); max |g| per output {np.round(meta.get('max_abs_error', []), 5).tolist()}; "
        f"data {t.get('data', float('nan')):.1f} s, fit {t.get('fit', float('nan')):.1f} s",
        highlight=False,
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
    if meta.get("kind") == "plans":
        eps = meta.get("decrease_epsilon")
        t.add_row("c_0 / c_n (k-step decrease outside c_0)",
                  f"{meta['c_0']:.5g} ({meta['c_0'] / meta['c_n']:.1%}), epsilon = {eps}" if eps is not None and
                  meta["c_n"] > 0 else "no decrease certified (c_0 = c_n)")
        trade = meta["plans"].get("decrease_tradeoff", {})
        if trade and meta["c_n"] > 0:
            t.add_row("  c_0 / c_n per epsilon", ", ".join(f"{e}: {v / meta['c_n']:.2f}" for e, v in trade.items()))
        t.add_row("model error", str(meta.get("model_error", "parameter box")))
    else:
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
    if m.decrease_epsilon is not None:
        t.add_row("k-step decrease", f"V(x_k) <= (1 - {m.decrease_epsilon:g}) V(x_0) at every plan end from "
                  f"c_0 < V(x_0) <= c_n (c_0 / c_n = {m.c_0 / m.c_n:.1%})")
    elif art.cell_plan is not None:
        t.add_row("k-step decrease", "not certified (c_0 = c_n: invariance only)")
    if m.reset_box:
        t.add_row("reset box", f"[-{m.reset_box:g}, {m.reset_box:g}]^4 certified as extra start set")
    if m.plans_x_shift_max:
        from shieldkit.safety.shield_shift import sliding_volume

        s = m.plans_x_shift_max
        t.add_row("x-sliding safe set", f"V(c_n) shifted along x by any |s| <= {s:g} m, the shield holding s per "
                  f"row (switching only when the measured box is proven in the shifted ellipsoid); plans keep "
                  f"|x - s| <= {m.plant.parameters.get('x_threshold', 2.4) - s:g}; volume "
                  f"{sliding_volume(art.P, m.c_n, s):.4g}")
    lay = getattr(art, "layer", None)
    if lay is not None:
        share = (m.certificate.get("layer") or {}).get("share_of_R") or {}
        top = int(lay.level.max()) if lay.good.any() else 0
        t.add_row("layer of cells T", f"{int(lay.good.sum()):,} of {lay.grid.n_cells:,} (xdot, theta, theta_dot) cells "
                  f"{lay.grid.shape.tolist()} with a plan of <= {lay.plan.shape[1]} steps into the sliding set"
                  + (f" (level 1) or into a lower level's cells (levels 2..{top})" if top > 1 else "")
                  + (f"; K u T = {share['K_or_T']:.1%} of R (K alone {share['K']:.1%})" if share else ""))
        if lay.step_xrange is not None:
            n_adm = (~np.isnan(lay.step_xrange[..., 0])).sum(axis=1)
            t.add_row("  steps inside T", f"{int((n_adm > 0).sum()):,} cells with a certified one-step move inside T "
                      f"({int((n_adm == lay.step_xrange.shape[1]).sum()):,} with every "
                      "action): the agent may roam in K u T")
        else:
            t.add_row("  steps inside T", "none: T is a recovery set only (the agent roams in K)")
    t.add_row("grid", f"{m.grid.shape} cells over {np.round(m.grid.lo, 3).tolist()} .. "
              f"{np.round(m.grid.hi, 3).tolist()}")
    cert = m.certificate
    if cert:
        t.add_row("cells needed / failing", f"{cert.get('n_inside')} / {cert.get('n_failing')}")
    t.add_row("beta / confidence", f"{m.beta} / {m.confidence}")
    a = m.assumption
    if a:
        t.add_row("assumption", f"[bold]{a.get('kind')}[/]: {a.get('statement')}")
        for w in a.get("worst_case", []):
            t.add_row("  worst case", str(w))
        for w in a.get("probabilistic", []):
            t.add_row("  probabilistic", str(w))
    else:
        t.add_row("assumption", "not stated (artifact written before the assumption field)")
    if m.plant_variant:
        t.add_row("plant variant (GP data)", json.dumps(m.plant_variant))
    t.add_row("LMI", f"{m.solver.name}: {m.solver.status}, certified="
              f"{m.ts_model.get('lmi_certified')}")
    t.add_row("arrays", ", ".join(f"{k}{tuple(v.shape)}" for k, v in m.arrays.items()))
    console.print(t)
    console.print("[green]hashes and schema verified[/]")

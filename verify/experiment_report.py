"""The comparison report of an experiment: Markdown + self-contained HTML (DESIGN §10).

``write_report(experiment_dir, out)`` reads the finished runs and writes::

    out/README.md        tables 3, 4, 6 beside the paper's numbers, statistics, the
                         certificate summary, the paper's claims (reproduced or not), figures
    out/report.html      the same page with the figures embedded (base64)
    out/figures/*.png    every DESIGN §10 figure, with seed bands
    out/tables/*.csv     the tables as CSV
    out/results.json     every number of the tables and the statistics

The LMI sweep against τ (``shieldkit.synthesis``) is cached in the experiment folder.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shieldkit.agents.experiment import atomic_json
from shieldkit.verify import experiment_figures as figs
from shieldkit.verify.experiment_tables import (
    PAPER_ANOVA,
    ExperimentData,
    sensitivity_table,
    statistics,
    table3,
    table4,
    table6,
)
from shieldkit.verify.paper_claims import paper_claims
from shieldkit.verify.stats import markdown as stats_md

__all__ = ["ReportResult", "write_report", "lmi_sweep"]


@dataclass(frozen=True)
class ReportResult:
    report_md: Path
    report_html: Path
    summary: dict


def lmi_sweep(taus=(0, 1, 2, 3, 5, 7), bisect_steps: int = 6, theta_max: float = 0.2,
              decay: float = 0.5) -> list[dict]:
    """Sub-FOU LMI (the default cart-pole design) for each τ: re-check verdict, log det X at
    ``decay`` and the largest certified decay rate found by bisection on [0, 8] 1/s."""
    from shieldkit.synthesis import plant
    from shieldkit.synthesis.errors import InfeasibleError
    from shieldkit.synthesis.lmi import synthesize_it2_lmi
    from shieldkit.synthesis.ts_model import cartpole_ts_model, default_cartpole_controller

    model = cartpole_ts_model(plant.NOMINAL, theta_max=theta_max, masspole_interval=(0.08, 0.12), rules=2)
    ctrl = default_cartpole_controller(theta_max, c=2)

    def solve(tau, a):
        try:
            return synthesize_it2_lmi(model, ctrl, tau=tau, decay=a, u_max=10.0,
                                      state_bounds=np.array([2.4, 3.0, 0.2095, 3.0]), rng=0, diagnose=False)
        except InfeasibleError:
            return None

    out = []
    for tau in taus:
        t0 = time.perf_counter()
        r = solve(tau, decay)
        ok = r is not None and r.certified
        lo, hi = (decay, 8.0) if ok else (0.0, decay)
        for _ in range(bisect_steps):
            mid = (lo + hi) / 2
            s = solve(tau, mid)
            lo, hi = (mid, hi) if s is not None and s.certified else (lo, mid)
        out.append({"tau": int(tau), "certified": bool(ok), "status": None if r is None else r.status,
                    "logdet_X": None if r is None else float(np.linalg.slogdet(r.X)[1]),
                    "max_decay": lo if (ok or lo > 0) else None, "seconds": time.perf_counter() - t0})
    return out


def _cached_sweep(root: Path, taus, steps) -> list[dict]:
    p = root / "lmi_sweep.json"
    if p.is_file():
        d = json.loads(p.read_text())
        if d.get("taus") == list(taus) and d.get("bisect_steps") == steps:
            return d["sweep"]
    sweep = lmi_sweep(taus, steps)
    atomic_json(p, {"taus": list(taus), "bisect_steps": steps, "sweep": sweep})
    return sweep


# --------------------------------------------------------------------------- rendering


def _md_table(head, rows) -> str:
    esc = [[str(c).replace("|", "\\|") for c in r] for r in [head, *rows]]
    return "\n".join(["| " + " | ".join(esc[0]) + " |", "|" + "---|" * len(head)]
                     + ["| " + " | ".join(r) + " |" for r in esc[1:]]) + "\n"


def _html_table(head, rows) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in head)
    b = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{b}</tbody></table>"


def _write_csv(path: Path, head, rows) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows(rows)


class _Doc:
    """Blocks rendered to both Markdown and HTML (one source, two outputs)."""

    def __init__(self, out: Path):
        self.out, self.md, self.html = out, [], []

    def h(self, level: int, text: str):
        self.md.append("#" * level + " " + text + "\n")
        self.html.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def p(self, text: str):
        self.md.append(text + "\n")
        self.html.append(f"<p>{html.escape(text)}</p>")

    def ul(self, items):
        self.md.append("\n".join(f"- {i}" for i in items) + "\n")
        self.html.append("<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in items) + "</ul>")

    def table(self, head, rows):
        self.md.append(_md_table(head, rows))
        self.html.append(_html_table(head, rows))

    def raw_md(self, text: str):
        self.md.append(text)
        self.html.append(f"<pre>{html.escape(text)}</pre>")

    def img(self, path: Path, caption: str):
        rel = path.relative_to(self.out).as_posix()
        self.md.append(f"![{caption}]({rel})\n\n*{caption}*\n")
        b64 = base64.b64encode(path.read_bytes()).decode()
        self.html.append(f"<figure><img src='data:image/png;base64,{b64}' alt='{html.escape(caption)}'>"
                         f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    def write(self, title: str) -> tuple[Path, Path]:
        md = self.out / "README.md"
        md.write_text("\n".join(self.md), encoding="utf-8")
        style = ("body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}"
                 "table{border-collapse:collapse;font-size:12px;margin:1em 0}"
                 "td,th{border:1px solid #bbb;padding:3px 6px}th{background:#eee}"
                 "img{max-width:100%}pre{background:#f6f6f6;padding:.5em;white-space:pre-wrap}")
        page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
                f"<style>{style}</style></head><body>" + "\n".join(self.html) + "</body></html>")
        hp = self.out / "report.html"
        hp.write_text(page, encoding="utf-8")
        return md, hp


# --------------------------------------------------------------------------- the report


def _figures(data: ExperimentData, fig: Path, art, sweep) -> list[tuple[Path, str]]:
    made = [
        (figs.curves(data, "table4", "return_shaped", fig / "reward_curves.png",
                     "shaped episode reward (Eq. 14), mean ± std over seeds", "episode reward"),
         "Reward curves of every method (Table 4 runs)."),
        (figs.success_curves(data, "table4", fig / "success_curves.png", "success per method"),
         "Success: training episodes (left) and the learned policy alone, greedy (right)."),
        (figs.curves(data, "table4", "loss", fig / "loss.png", "training loss (mean per episode)", "loss",
                     log=True), "Training loss."),
        (figs.action_sources(data.group("table4", "hybrid-d3qn"), fig / "action_sources.png",
                             "hybrid-d3qn: action source per episode"), "Action-source distribution of the hybrid."),
        (figs.schedules(data, fig / "schedules.png"), "ε and α schedules."),
        (figs.curves(data, "sensitivity", "return_shaped", fig / "reward_sensitivity.png",
                     "reward sensitivity (w_θ, w_θ̇, w_x)", "episode reward (each scenario's own Eq. 14)"),
         "Reward-sensitivity runs."),
        (figs.overestimation(data, fig / "overestimation.png"),
         "Overestimation: Q during training, and max-Q against the measured discounted return."),
        (figs.curves(data, "table3", "return_shaped", fig / "ablations.png", "ablations (Table 3)",
                     "episode reward"), "Reward curves of the ablations."),
        (figs.intervention_rate(data, fig / "intervention_rate.png"), "Shield intervention rate over training."),
        (figs.lmi_tau(sweep, fig / "lmi_tau.png"), "LMI feasibility against τ."),
    ]
    if art is not None:
        made.append((figs.certified_slices(art, fig / "certified_slices.png", x_vals=(0.0, 0.2)),
                     "Certified set on (θ, θ̇) slices with grid pass/fail."))
    return made


def _certificate(art) -> tuple[list[str], dict | None]:
    if art is None:
        return ["no artifact: the runs trained unshielded"], None
    m = art.manifest
    cert = dict(m.certificate or {})
    items = [f"artifact {art.path} (backup {m.backup.kind}, {m.action_space.kind} actions)",
             f"c_n = {m.c_n:.5g}, c_0 = {m.c_0:.5g}; noise bound {list(m.noise_bound)}; "
             f"uncertainty {json.dumps(m.uncertainty)}"]
    if cert:
        items.append(f"cells: {cert.get('n_cells', 0):,} total, {cert.get('n_inside', 0):,} needed, "
                     f"{cert.get('n_failing', 0):,} failing")
    if cert.get("plans"):
        p = cert["plans"]
        items.append(f"backup plans up to {p['horizon']} steps; one-step admissible in "
                     f"{100 * p['one_step_fraction']:.1f} % of needed cells; plan lengths {p['plan_lengths']}")
    return items, cert


def _file_span(data: ExperimentData) -> float:
    """Seconds from the first run's start (its task.json time minus its training time) to the
    last task.json: the experiment's wall time even when a session was killed unrecorded."""
    ends = [((data.root / "runs" / r.run_id / "task.json").stat().st_mtime, r.rec["train_call_s"])
            for r in data.runs.values()]
    return max(e for e, _ in ends) - min(e - d for e, d in ends) if ends else 0.0


def _estimate(data: ExperimentData) -> str:
    """Wall time of the other profiles, scaled by env steps: a shielded episode is 500 steps,
    a baseline episode as long as this run's baselines averaged (a lower bound: longer runs
    learn, and a learned baseline's episodes are longer)."""
    from shieldkit.agents.experiment import PROFILES, task_list

    sessions = data.meta.get("sessions", [])
    wall = sum(s["wall_s"] for s in sessions) or _file_span(data)  # killed, unrecorded sessions
    cpu = [s.get("cpu_s") for s in sessions]
    runs = list(data.runs.values())
    steps = sum(r.rec["summary"]["env_steps"] for r in runs)
    base = [r for r in runs if not r.rec["spec"]["shield"]]
    per_base_ep = (sum(r.rec["summary"]["env_steps"] for r in base) / max(1, sum(len(r.rows) for r in base))
                   if base else 50.0)
    if not wall or not steps:
        return "no timing to extrapolate from."
    # CPU time only when the recorded sessions ran every finished run (killed ones record none)
    covered = cpu and None not in cpu and sum(s.get("ran", 0) for s in sessions) >= len(runs)
    basis = "CPU time on dedicated cores" if covered else "wall time of the run files, on this shared machine"
    rate = (sum(cpu) / data.meta["workers"] if covered else _file_span(data)) / steps
    parts = []
    for name in ("paper", "full"):
        need = sum(s.episodes * (500 if s.shield else per_base_ep) for s in task_list(PROFILES[name]))
        parts.append(f"'{name}' ≈ {rate * need / 60:.0f} min on {data.meta['workers']} cores "
                     f"({need / 1e6:.1f} M env steps)")
    return (f"scaled by env steps from this run ({steps:,} steps; baselines averaged {per_base_ep:.0f} steps "
            f"per episode; basis: {basis}) that is " + " and ".join(parts) + ", lower bounds in steps "
            "(learned baselines run longer episodes).")


def write_report(experiment: str | Path, out: str | Path, artifact: str | Path | None = None,
                 console=None) -> ReportResult:
    """Render the report of experiment folder ``experiment`` into ``out``."""
    from shieldkit.safety.artifact import read_artifact

    t0 = time.perf_counter()
    root, out = Path(experiment), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = ExperimentData(root)
    prof = data.meta["profile"]
    art_path = artifact or data.meta.get("artifact")
    art = read_artifact(art_path) if art_path and Path(art_path).is_dir() else None
    tabs = {"table4": table4(data), "table3": table3(data), "sensitivity": sensitivity_table(data),
            "table6": table6(data)}
    for name, (head, rows, _) in tabs.items():
        _write_csv(out / "tables" / f"{name}.csv", head, rows)
    st4, st3 = statistics(data, "table4"), statistics(data, "table3")
    sweep = _cached_sweep(root, prof.get("lmi_taus", (0, 1, 2, 3, 5, 7)), int(prof.get("lmi_bisect", 6)))
    cert_items, cert = _certificate(art)
    claims = paper_claims(tabs["table4"][2], tabs["table3"][2], st4["train_final"], cert)
    figures = _figures(data, out / "figures", art, sweep)

    sessions = data.meta.get("sessions", [])
    run_wall = sum(s["wall_s"] for s in sessions)
    mach = data.meta["machine"]
    doc = _Doc(out)
    doc.h(1, f"shieldkit reproduction of the hybrid IT2-fuzzy D3QN paper — profile '{prof['name']}'")
    doc.p(f"Profile '{prof['name']}': {prof['note']}. {prof['episodes']} training episodes per shielded run, "
          f"{prof.get('baseline_episodes') or prof['episodes']} per unshielded baseline; seeds "
          f"{prof['seeds']} for Table 4, {prof['ablation_seeds']} for the ablations, {prof['sensitivity_seeds']} "
          f"for the sensitivity runs; the learned policy is evaluated greedily (no teacher, no shield) on "
          f"{prof['final_eval_episodes']} episodes at the end. {len(data.runs)} runs finished"
          + (f", {len(data.missing)} missing: {', '.join(data.missing)}" if data.missing else "") + ".")
    cpu = [s.get("cpu_s") for s in sessions]
    cpu_txt = (f"; CPU time of the runs {sum(cpu) / 60:.1f} min, i.e. {sum(cpu) / 60 / data.meta['workers']:.1f} "
               f"min on {data.meta['workers']} dedicated cores" if cpu and None not in cpu else "")
    loads = ", ".join(f"{a:.1f}→{b:.1f}" for a, b in (s.get("load_avg", (0, 0)) for s in sessions))
    commits = sorted({s.get("commit") or "?" for s in sessions}) or ["not recorded"]
    span = _file_span(data)
    doc.p(f"Experiment wall time {run_wall / 60:.1f} min over {len(sessions)} recorded session(s); the run "
          f"files span {span / 60:.1f} min (first run's start to last run's end, killed sessions included); "
          f"on {mach['cpu_count']} "
          f"CPUs ({mach['processor']}, {mach['platform']}, Python {mach['python']}), backend "
          f"{data.meta['backend']} with {data.meta['workers']} workers{cpu_txt}. The machine was shared with "
          f"other jobs (load average at start→end of each session: {loads or 'not recorded'}), so wall times are upper bounds. "
          f"Source commit(s): {', '.join(commits)}.")
    doc.p("Two kinds of success are reported separately. Training success (teacher and shield on for the "
          "hybrid) is near 100 % from the first episode because of the shield; it is not evidence of learning. "
          "Greedy success is the learned network alone.")
    if prof["name"] != "paper":
        doc.p(f"This report comes from the '{prof['name']}' profile, not the 'paper' profile: fewer episodes "
              f"and seeds than the paper's protocol, so learning-speed claims are judged within that budget "
              f"only. `make report` regenerates it from the 'paper' profile; {_estimate(data)}")
    doc.h(2, "Paper claims: reproduced or not")
    for verdict in ("reproduced", "not reproduced", "not decided"):
        hits = [c["claim"] for c in claims if c["verdict"].split(" (")[0] == verdict]
        if hits:
            doc.p(f"{verdict.capitalize()}: " + "; ".join(hits) + ".")
    doc.table(["claim", "paper", "measured here", "verdict"],
              [[c["claim"], c["paper"], c["measured"], c["verdict"]] for c in claims])
    for key, title in (("table4", "Table 4 — all methods (mean ± std over seeds)"),
                       ("table3", "Table 3 — ablations"),
                       ("sensitivity", "Reward sensitivity"),
                       ("table6", "Table 6 — computation")):
        doc.h(2, title)
        doc.table(*tabs[key][:2])
    doc.p("Convergence episode (DESIGN §10): the first training episode whose greedy evaluation is 100 % "
          "and after which every evaluation stays >= 95 %; 'never' = not within the run's episodes. The paper's "
          "rewards are its printed values; ours are Eq. 14 as the paper defines it (see the claims).")
    doc.h(2, "Statistics")
    doc.p(f"Paper: {PAPER_ANOVA} on the final 50 training episodes; Tukey HSD significant against every "
          "baseline; Levene p < 0.05. Ours, seeds pooled per method:")
    doc.raw_md(stats_md(st4["train_final"], "Table 4 methods, shaped return of the final 50 training episodes"))
    doc.raw_md(stats_md(st4["eval_lengths"], "Table 4 methods, episode length of the final greedy evaluation"))
    doc.raw_md(stats_md(st3["train_final"], "Table 3 ablations, shaped return of the final 50 training episodes"))
    doc.h(2, "Certificate")
    doc.ul(cert_items)
    doc.h(2, "LMI feasibility against τ")
    doc.p("Sub-FOU LMIs of the default design (θ_max = 0.2, pole mass 0.08–0.12 kg, |u| <= 10 N), every "
          "solution re-checked in numpy. Refining the partition can only enlarge the feasible set "
          "(synthesis/lmi.py), so a τ whose largest certified decay falls below a smaller τ's marks a "
          "solver failure at that decay (Clarabel often ends 'optimal_inaccurate' here), not a property of τ.")
    doc.table(["τ", "re-check certified", "log det X", "largest certified decay (1/s)", "s"],
              [[s["tau"], s["certified"], "n/a" if s["logdet_X"] is None else f"{s['logdet_X']:.4f}",
                "n/a" if s["max_decay"] is None else f"{s['max_decay']:.3f}", f"{s['seconds']:.1f}"] for s in sweep])
    doc.h(2, "Figures")
    for path, caption in figures:
        doc.img(path, caption)
    report_s = time.perf_counter() - t0
    doc.p(f"Report generated in {report_s:.0f} s on {time.strftime('%Y-%m-%d %H:%M')}.")
    md, hp = doc.write(f"shieldkit experiment {prof['name']}")

    summary = {
        "profile": prof["name"], "runs": len(data.runs), "missing": data.missing,
        "table4": _finite(tabs["table4"][2]), "table3": _finite(tabs["table3"][2]),
        "sensitivity": _finite(tabs["sensitivity"][2]),
        "stats": {k: v.to_dict() for k, v in {"table4_train": st4["train_final"], "table4_eval": st4["eval_lengths"],
                                              "table3_train": st3["train_final"]}.items()},
        "claims": claims, "lmi_sweep": [{k: v for k, v in s.items() if k != "seconds"} for s in sweep],
        "timing": {"table6": _finite(tabs["table6"][2]), "experiment_wall_s": run_wall, "report_s": report_s},
        "figures": [p.name for p, _ in figures],
    }
    atomic_json(out / "results.json", _finite(summary))
    return ReportResult(md, hp, summary)


def _finite(obj):
    """NaN/inf → None for strict JSON."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj

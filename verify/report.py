"""``verify_policy``: the verification report of one policy against one artifact (CONTRACTS E).

Writes ``REPORT/report.md`` (figures as PNG files next to it), ``REPORT/report.html``
(self-contained: figures as PNG data URIs, inline CSS, no network), ``REPORT/summary.json``
(every number, schema :class:`~shieldkit.verify.schema.VerifySummary`) and
``REPORT/summary.schema.json``.

    res = verify_policy(artifact="artifacts/cartpole/discrete", policy="runs/x" | "model.zip",
                        out=Path("reports/x"), quick=False, progress=True, seed=0)
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from shieldkit.safety.artifact import Artifact, read_artifact
from shieldkit.safety.shield import ShieldFilter
from shieldkit.verify import figures
from shieldkit.verify.adversarial import falsify_policy
from shieldkit.verify.attribution import attribution
from shieldkit.verify.policy_check import check_policy, failing_table
from shieldkit.verify.policy_io import VerifiedPolicy, check_spaces, load_any
from shieldkit.verify.robustness import robustness_sweep, simulate
from shieldkit.verify.schema import (
    AttributionModel,
    CertificateInfo,
    CheckSummary,
    PolicyInfo,
    Timing,
    VerifyConfig,
    VerifySummary,
)

QUICK = {"depth": 1, "inflate_noise_check": False, "episodes": 20, "falsify_popsize": 5, "falsify_maxiter": 3,
         "falsify_horizon": 200, "attribution_states": 1000}
REFERENCE_BOX = np.array([2.4, 2.0, 0.2095, 2.0])  # DESIGN §7: R = [±2.4] × [±2.0] × [±0.2095] × [±2.0]


@dataclass(frozen=True)
class VerifyResult:
    report_md: Path
    report_html: Path
    summary: dict


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("shieldkit")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        return "unknown"


def _certificate_info(art: Artifact) -> CertificateInfo:
    m = art.manifest
    d = art.state_dim
    ell = math.pi ** (d / 2) / math.gamma(d / 2 + 1) * art.c_n ** (d / 2) / math.sqrt(np.linalg.det(art.P))
    assumption = (f"GP band, β = {m.beta}, confidence {m.confidence}" if m.beta is not None and m.confidence
                  else "worst case over the parameter box (no GP band)")
    return CertificateInfo(
        path=str(art.path), backup_kind=m.backup.kind, c_n=art.c_n, c_0=art.c_0,
        grid_shape=[int(v) for v in art.grid.shape], grid_transform=art.transform is not None,
        cells=art.grid.n_cells, certified_cells=int(np.sum(art.cell_backup >= 0)),
        noise_bound=[float(v) for v in art.noise_bound],
        uncertainty={k: [float(a) for a in v] for k, v in m.uncertainty.items()}, assumption=assumption,
        beta=m.beta, confidence=m.confidence,
        volume_share_of_reference_box=float(ell / np.prod(2 * REFERENCE_BOX)) if d == 4 else float("nan"),
        manifest_integrity=m.integrity, array_sha256={k: v.sha256 for k, v in m.arrays.items()},
        toolkit_version=m.toolkit_version)


def _check_summary(check, art) -> CheckSummary:
    return CheckSummary(
        method="CROWN (forward-linear intermediate bounds) + branch and bound, witnesses by evaluation",
        depth=check.depth, inflate_noise=check.inflate_noise, cells=len(check.cells),
        certified_cells=int(np.sum(check.status == 0)), flagged_cells=int(np.sum(check.status == 1)),
        plan_only_cells=int(np.sum(check.status == 2)), certified_share=check.certified_share,
        flagged_share=check.flagged_share, plan_share=check.plan_share, exact_cells=check.exact_cells,
        invariant_level=check.invariant_level,
        invariant_level_ratio=None if check.invariant_level is None else check.invariant_level / art.c_n,
        invariant_reason=check.invariant_reason, failing_at_cn=len(check.failing_at_cn),
        failing_cells=failing_table(check, art), seconds=check.seconds)


def _progress(enabled: bool):
    if not enabled:
        return nullcontext(None)
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn())


def verify_policy(artifact, policy, out, quick: bool = False, progress: bool = True, seed: int = 0,
                  config: VerifyConfig | None = None) -> VerifyResult:
    """Verify ``policy`` (run dir, SB3 .zip or a VerifiedPolicy) against ``artifact``; write the report."""
    t_all = time.perf_counter()
    torch.set_num_threads(1)
    cfg = config or VerifyConfig()
    if quick:
        cfg = cfg.model_copy(update=QUICK)
    art = artifact if isinstance(artifact, Artifact) else read_artifact(artifact)
    pol = policy if isinstance(policy, VerifiedPolicy) else load_any(policy)
    check_spaces(pol, art)
    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    t = {"load_s": time.perf_counter() - t_all}
    with _progress(progress) as prog:
        task = prog.add_task("formal check", total=6, info="") if prog else None

        def tick(desc, info=""):
            if prog:
                prog.update(task, advance=1, description=desc, info=info)

        def level(lv, und):
            if prog:
                prog.update(task, info=f"{lv}: {und} undecided")

        t0 = time.perf_counter()
        check = check_policy(pol, art, depth=cfg.depth, seed=seed, progress=level)
        check_inf = (check_policy(pol, art, depth=min(cfg.depth, 2), inflate_noise=True, seed=seed)
                     if cfg.inflate_noise_check and pol.chain is not None and np.any(art.noise_bound > 0) else None)
        t["check_s"] = time.perf_counter() - t0
        tick("robustness", f"certified share {check.certified_share:.3f}")
        t0 = time.perf_counter()
        rob = robustness_sweep(pol, art, n_episodes=cfg.episodes, seed=seed, horizon=cfg.horizon,
                               noise_levels=tuple(cfg.noise_levels), masspoles=cfg.masspoles, lengths=cfg.lengths)
        t["robustness_s"] = time.perf_counter() - t0
        tick("falsification")
        t0 = time.perf_counter()
        worst = [falsify_policy(pol, art, shielded=s, seed=seed, horizon=cfg.falsify_horizon,
                                popsize=cfg.falsify_popsize, maxiter=cfg.falsify_maxiter) for s in (False, True)]
        t["falsify_s"] = time.perf_counter() - t0
        tick("attribution")
        t0 = time.perf_counter()
        attr = attribution(pol, art, n=cfg.attribution_states, seed=seed)
        t["attribution_s"] = time.perf_counter() - t0
        tick("figures")
        t0 = time.perf_counter()
        figs = _figures(pol, art, check, rob, worst, attr)
        for name, png in figs.items():
            (out / "figures" / f"{name}.png").write_bytes(png)
        t["figures_s"] = time.perf_counter() - t0
        tick("report")
        t["total_s"] = time.perf_counter() - t_all
        summary = VerifySummary(
            toolkit_version=_version(), seed=seed, quick=quick, config=cfg, certificate=_certificate_info(art),
            policy=PolicyInfo(source=pol.name, kind=pol.kind, obs_dim=pol.obs_dim, n_actions=pol.n_actions,
                              layers=[list(w.shape) for w in pol.chain.weights] if pol.chain else [],
                              activation=pol.chain.activation if pol.chain else "none"),
            check=_check_summary(check, art), check_inflated=_check_summary(check_inf, art) if check_inf else None,
            robustness=rob, falsification=worst,
            attribution=None if attr is None else AttributionModel(
                names=list(attr.names), phi=attr.phi.tolist(), raw=attr.raw.tolist(), n_states=len(attr.states)),
            timing=Timing(**t))
        _atomic_write(out / "summary.json", summary.model_dump_json(indent=2))
        _atomic_write(out / "summary.schema.json", json.dumps(VerifySummary.model_json_schema(), indent=2))
        blocks = _blocks(summary, figs)
        _atomic_write(out / "report.md", _markdown(blocks))
        _atomic_write(out / "report.html", _html(blocks))
        tick("done", f"{t['total_s']:.1f} s")
    return VerifyResult(out / "report.md", out / "report.html", json.loads(summary.model_dump_json()))


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _figures(pol, art, check, rob, worst, attr) -> dict[str, bytes]:
    figs = {"certified_slices": figures.fig_slices(art, check), "robustness": figures.fig_robustness(rob)}
    traces = {}
    for w in worst:  # replay each worst case to plot it
        noise = np.asarray(w.noise_segments)[None]
        tr: list = [np.asarray(w.start)[None]]
        simulate(pol, art, np.asarray(w.start)[None], np.array([w.masspole]), np.array([w.length_m]),
                 lambda t, noise=noise, seg=w.segment: noise[:, min(t // seg, noise.shape[1] - 1)],
                 shield=None if w.target == "unshielded" else ShieldFilter(art), horizon=w.length, trace=tr)
        traces[f"{w.target} (score {w.score:.2f})"] = np.concatenate(tr)
    figs["worst_cases"] = figures.fig_worst(traces)
    if attr is not None:
        figs["attribution"] = figures.fig_attribution(attr)
        figs["dependence"] = figures.fig_dependence(attr)
    return figs


# --------------------------------------------------------------------------- rendering


def _f(v, digits=4):
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _blocks(s: VerifySummary, figs: dict[str, bytes]) -> list[tuple]:
    c, k = s.certificate, s.check
    b: list[tuple] = [("h1", f"Verification report: {s.policy.source}")]
    b.append(("p", f"Policy kind {s.policy.kind}, layers {s.policy.layers}, activation {s.policy.activation}. "
                   f"Artifact {c.path}. Seed {s.seed}{', quick mode' if s.quick else ''}. "
                   f"Wall time {s.timing.total_s:.1f} s."))
    b.append(("h2", "Certificate"))
    b.append(("table", ["field", "value"], [
        ["backup", c.backup_kind], ["c_n / c_0", f"{_f(c.c_n)} / {_f(c.c_0)}"],
        ["grid", f"{c.grid_shape} cells{' in y = T x' if c.grid_transform else ''}"],
        ["certified measured cells", f"{c.certified_cells} of {c.cells}"],
        ["V(c_n) share of the reference box", _f(c.volume_share_of_reference_box)],
        ["noise bound δ", str(c.noise_bound)], ["uncertainty", json.dumps(c.uncertainty)],
        ["assumption", c.assumption], ["manifest integrity", str(c.manifest_integrity)]]))
    for title, ck in (("Formal check of the policy alone", k), ("Same check on δ-inflated cells", s.check_inflated)):
        if ck is None:
            continue
        b.append(("h2", title))
        inv = ("none" if ck.invariant_level is None
               else f"c = {_f(ck.invariant_level)} ({_f(ck.invariant_level_ratio)} · c_n)")
        b.append(("table", ["quantity", "value"], [
            ["share of V(c_n) where every possible action is admissible (shield never intervenes)",
             _f(ck.certified_share)],
            ["share where an inadmissible action is possible", _f(ck.flagged_share)],
            ["share in plan-only cells (no single action certified)", _f(ck.plan_share)],
            ["cells certified / flagged / plan-only", f"{ck.certified_cells} / {ck.flagged_cells} / {ck.plan_only_cells}"],
            ["cells whose action set is exact (bounds = witnesses)", _f(ck.exact_cells)],
            ["largest level invariant under the policy alone", inv], ["why", ck.invariant_reason],
            ["cells breaking invariance of V(c_n)", str(ck.failing_at_cn)],
            ["method", f"{ck.method}, depth {ck.depth}"], ["seconds", _f(ck.seconds, 3)]]))
        if ck.failing_cells and ck is k:
            b.append(("table", ["cell", "center (x, ẋ, θ, θ̇)", "V", "possible", "admissible", "proved"],
                      [[str(f.cell), ", ".join(f"{v:.3f}" for v in f.center), _f(f.V_center, 3), str(f.possible),
                        str(f.admissible), "yes" if f.proved else "bound"] for f in ck.failing_cells]))
    if "certified_slices" in figs:
        b.append(("img", "certified_slices", "Certified set on slices: where the policy alone is certified, "
                  "where the shield is needed, and outside V(c_n) (black: V = c_n)."))
    b.append(("h2", "Monte Carlo robustness"))
    b.append(("table", ["sweep", "value", "certified", "shield", "success", "95 % Wilson", "terminations",
                        "mean length", "intervention rate"],
              [[r.kind, _f(r.value, 3), "yes" if r.in_box else "no", "on" if r.shielded else "off",
                f"{r.successes}/{r.n}", f"[{r.wilson_lo:.3f}, {r.wilson_hi:.3f}]", str(r.terminations),
                f"{r.mean_length:.1f}", f"{r.intervention_rate:.3f}"] for r in s.robustness]))
    b.append(("img", "robustness", "Success rate with 95 % Wilson intervals; green: the certified range."))
    b.append(("h2", "Falsification"))
    b.append(("table", ["target", "score (> 1 = counterexample)", "terminated", "length", "max V/c_n",
                        "start", "pole mass", "evaluations", "seconds"],
              [[w.target, f"{w.score:.4f}", "yes" if w.terminated else "no", str(w.length), f"{w.max_v_ratio:.3f}",
                ", ".join(f"{v:.3f}" for v in w.start), f"{w.masspole:.3f}", str(w.evaluations), f"{w.seconds:.1f}"]
               for w in s.falsification]))
    b.append(("img", "worst_cases", "Worst trajectories found (true states)."))
    if s.attribution is not None:
        b.append(("h2", "Attribution"))
        b.append(("table", ["state", "φ (normalized)", "E|∂Q/∂s|"],
                  [[n, f"{p:.3f}", f"{r:.4g}"] for n, p, r in zip(s.attribution.names, s.attribution.phi,
                                                                 s.attribution.raw, strict=True)]))
        b.append(("img", "attribution", "φ_i = E|∂Q/∂s_i| over uniform states of V(c_n)."))
        b.append(("img", "dependence", "Q(s, push +x) against θ, coloured by θ̇."))
    b.append(("p", "All numbers are in summary.json (schema summary.schema.json)."))
    return [x if x[0] != "img" else (*x, figs[x[1]]) for x in b if x[0] != "img" or x[1] in figs]


def _markdown(blocks) -> str:
    out = []
    for blk in blocks:
        if blk[0] in ("h1", "h2"):
            out.append(("# " if blk[0] == "h1" else "## ") + blk[1])
        elif blk[0] == "p":
            out.append(blk[1])
        elif blk[0] == "table":
            out.append("| " + " | ".join(blk[1]) + " |")
            out.append("|" + "---|" * len(blk[1]))
            out += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in blk[2]]
        elif blk[0] == "img":
            out.append(f"![{blk[2]}](figures/{blk[1]}.png)")
        out.append("")
    return "\n".join(out)


_CSS = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0;font-size:0.9em}"
        "td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}th{background:#f2f2f2}"
        "img{max-width:100%;display:block;margin:1em 0}figcaption{font-size:0.85em;color:#555}")


def _html(blocks) -> str:
    e = html.escape
    out = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>shieldkit verify</title>"
           f"<style>{_CSS}</style></head><body>"]
    for blk in blocks:
        if blk[0] in ("h1", "h2"):
            out.append(f"<{blk[0]}>{e(blk[1])}</{blk[0]}>")
        elif blk[0] == "p":
            out.append(f"<p>{e(blk[1])}</p>")
        elif blk[0] == "table":
            out.append("<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in blk[1]) + "</tr>")
            out += ["<tr>" + "".join(f"<td>{e(c)}</td>" for c in row) + "</tr>" for row in blk[2]]
            out.append("</table>")
        elif blk[0] == "img":
            data = base64.b64encode(blk[3]).decode()
            out.append(f"<figure><img alt='{e(blk[1])}' src='data:image/png;base64,{data}'>"
                       f"<figcaption>{e(blk[2])}</figcaption></figure>")
    # marks each image that decoded (a browser check can read it back from the DOM)
    out.append("<script>window.addEventListener('load',()=>{for(const i of document.images)"
               "{i.dataset.loaded=String(i.complete&&i.naturalWidth>0)}});</script>")
    out.append("</body></html>")
    return "\n".join(out)

"""Figures of the experiment report (DESIGN §10 "Figures"), PNG via matplotlib (Agg).

Curves are means over seeds with a ±1 std band; runs of different length are padded with
NaN, so a band narrows to the seeds still present. Every function takes the loaded
:class:`~shieldkit.verify.experiment_tables.ExperimentData` (or plain arrays) and an output
path, writes one small PNG and returns its path.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

DPI = 80
SOURCES = ("teacher", "greedy", "random", "shield_alternative", "shield_plan", "shield_backup")


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _legend(ax, **kw) -> None:
    if ax.get_legend_handles_labels()[0]:  # an empty legend only warns
        ax.legend(**kw)


def _stack(series: list[np.ndarray]) -> np.ndarray:
    n = max((len(s) for s in series), default=0)
    out = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        out[i, : len(s)] = s
    return out


def band(ax, series: list[np.ndarray], label: str, x0: int = 1) -> None:
    """Mean ± std over seeds of equally indexed series (episode x0, x0 + 1, ...)."""
    if not series or not max(len(s) for s in series):
        return
    a = _stack(series)
    ok = np.isfinite(a).any(axis=0)
    if not ok.any():
        return
    with np.errstate(invalid="ignore"):
        m = np.nanmean(np.where(ok, a, 0.0), axis=0)
        s = np.nanstd(np.where(ok, a, 0.0), axis=0)
    x = np.arange(x0, x0 + a.shape[1])
    m, s = np.where(ok, m, np.nan), np.where(ok, s, np.nan)
    (line,) = ax.plot(x, m, label=f"{label} (n={len(series)})", lw=1.4)
    ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.18, lw=0)


def _eval_series(run) -> np.ndarray:
    """Greedy-eval success per training episode (NaN where no eval ran), forward-filled."""
    n = len(run.rows)
    out = np.full(n, np.nan)
    for e in run.evals:
        if 1 <= e["episode"] <= n:
            out[e["episode"] - 1] = e["success_rate"]
    last = np.nan
    for i in range(n):  # between sparse evals the last measured value holds
        last = out[i] if np.isfinite(out[i]) else last
        out[i] = last
    return out


def curves(data, table: str, column: str, path: Path, title: str, ylabel: str,
           log: bool = False, labels: list[str] | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for lab in labels or data.labels(table):
        band(ax, [r.col(column) for r in data.group(table, lab)], lab)
    if log:
        ax.set_yscale("log")
    ax.set(xlabel="training episode", ylabel=ylabel, title=title)
    _legend(ax, fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def success_curves(data, table: str, path: Path, title: str) -> Path:
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for lab in data.labels(table):
        runs = data.group(table, lab)
        band(a1, [r.col("success") for r in runs], lab)
        band(a2, [_eval_series(r) for r in runs], lab)
    a1.set(title="training episodes (teacher and shield on where used)", xlabel="training episode",
           ylabel="success (reached 500 steps)")
    a2.set(title="learned policy alone: greedy evaluation", xlabel="training episode")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.set_ylim(-0.05, 1.05)
    _legend(a2, fontsize=7, ncol=2)
    fig.suptitle(title)
    return _save(fig, path)


def action_sources(runs, path: Path, title: str) -> Path:
    """Stacked share of each action source per episode (mean over seeds)."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    if runs:
        lengths = [r.col("length") for r in runs]
        shares = [np.nanmean(_stack([r.col(f"src_{s}") / ln for r, ln in zip(runs, lengths, strict=True)]),
                             axis=0) for s in SOURCES]
        x = np.arange(1, len(shares[0]) + 1)
        ax.stackplot(x, np.nan_to_num(np.array(shares)), labels=SOURCES, alpha=0.85)
    ax.set(xlabel="training episode", ylabel="share of steps", title=title, ylim=(0, 1))
    _legend(ax, fontsize=7, loc="lower right")
    return _save(fig, path)


def schedules(data, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for table, lab in (("table4", "hybrid-d3qn"), ("table4", "dqn"), ("table3", "w/o adaptive alpha")):
        runs = data.group(table, lab)
        if not runs:
            continue
        band(ax, [r.col("epsilon") for r in runs], f"ε {lab}")
        if lab != "dqn":
            band(ax, [r.col("alpha") for r in runs], f"α {lab}")
    ax.set(xlabel="training episode", ylabel="probability", title="exploration ε and teacher share α",
           ylim=(0, 1.05))
    _legend(ax, fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def overestimation(data, path: Path) -> Path:
    """Left: mean Q of replay batches during training; right: final policy, mean max-Q on the
    states it visits against the discounted shaped return measured from those states."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for lab in ("dqn", "dueling-ddqn", "hybrid-d3qn"):
        band(a1, [r.col("q_mean") for r in data.group("table4", lab)], lab)
    a1.set(xlabel="training episode", ylabel="mean Q (replay batches)", title="Q estimates during training")
    _legend(a1, fontsize=7)
    a1.grid(alpha=0.3)
    labs, q, g = [], [], []
    for lab in data.labels("table4"):
        ov = [r.rec.get("overestimation") for r in data.group("table4", lab)]
        ov = [o for o in ov if o and o.get("mean_max_q") is not None]
        if ov:
            labs.append(lab)
            q.append([o["mean_max_q"] for o in ov])
            g.append([o["mean_return"] for o in ov])
    x = np.arange(len(labs))
    a2.bar(x - 0.2, [np.mean(v) for v in q], 0.4, yerr=[np.std(v) for v in q], label="mean max-Q")
    a2.bar(x + 0.2, [np.mean(v) for v in g], 0.4, yerr=[np.std(v) for v in g],
           label="measured discounted return")
    a2.set_xticks(x, labs, rotation=30, fontsize=7)
    a2.set(title="final greedy policy: estimate vs measured", ylabel="shaped return (γ = 0.99)")
    _legend(a2, fontsize=7)
    return _save(fig, path)


def lmi_tau(sweep: list[dict], path: Path) -> Path:
    """LMI feasibility against τ: re-check certified, log det X, largest feasible decay rate."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    taus = [s["tau"] for s in sweep]
    ok = [bool(s["certified"]) for s in sweep]
    ld = [s["logdet_X"] if s["logdet_X"] is not None else np.nan for s in sweep]
    a1.plot(taus, ld, "o-")
    for t, v, c in zip(taus, ld, ok, strict=True):
        a1.annotate("certified" if c else "not certified", (t, v), fontsize=7,
                    textcoords="offset points", xytext=(3, 4))
    a1.set(xlabel="τ (τ + 1 sub-FOU regions)", ylabel="log det X (ellipsoid size)",
           title="sub-FOU LMI at the configured decay")
    a2.plot(taus, [s["max_decay"] if s["max_decay"] is not None else np.nan for s in sweep], "s-")
    a2.set(xlabel="τ", ylabel="largest certified decay α (1/s)", title="feasibility margin against τ")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    return _save(fig, path)


def certified_slices(art, path: Path, x_vals=(0.0,), n: int = 161) -> Path:
    """The certified set on (θ, θ̇) slices at x = x_vals, ẋ = 0: V ≤ c_n (contour) and the
    grid cells with a certified backup (pass) or without (fail)."""
    fig, axes = plt.subplots(1, len(x_vals), figsize=(5.2 * len(x_vals), 4.2), squeeze=False)
    th = np.linspace(-0.25, 0.25, n)
    thd = np.linspace(-2.0, 2.0, n)
    T, D = np.meshgrid(th, thd)
    for ax, x0 in zip(axes[0], x_vals, strict=True):
        X = np.stack([np.full_like(T, x0), np.zeros_like(T), T, D], axis=-1).reshape(-1, 4)
        cell = art.cell_index(X)
        certified = np.zeros(len(X), bool) if art.cell_backup is None else (
            (cell >= 0) & (art.cell_backup[np.maximum(cell, 0)] >= 0))
        code = np.where(cell < 0, 0, np.where(certified, 2, 1)).reshape(T.shape)
        ax.pcolormesh(T, D, code, cmap=matplotlib.colors.ListedColormap(["white", "#f4b6b6", "#a8d8a8"]),
                      vmin=0, vmax=2, shading="auto")
        ax.contour(T, D, art.V(X).reshape(T.shape), levels=[art.c_n], colors="k", linewidths=1.2)
        ax.axvline(0.2095, color="r", ls="--", lw=0.8)
        ax.axvline(-0.2095, color="r", ls="--", lw=0.8)
        ax.set(xlabel="θ (rad)", ylabel="θ̇ (rad/s)", title=f"x = {x0:g} m, ẋ = 0: green = cell with a certified "
               "backup, pink = grid cell without one, black = V = c_n")
        ax.title.set_fontsize(8)
    return _save(fig, path)


def intervention_rate(data, path: Path) -> Path:
    labels = [("table3", lab) for lab in data.labels("table3")] or [("table4", "hybrid-d3qn")]
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for table, lab in labels:
        band(ax, [100 * r.col("intervention_rate") for r in data.group(table, lab)], lab)
    ax.set(xlabel="training episode", ylabel="shield interventions (% of steps)",
           title="shield intervention rate over training")
    _legend(ax, fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def finite(v) -> bool:
    return v is not None and math.isfinite(v)

"""Report figures (matplotlib, Agg backend, PNG bytes): DESIGN §10 "Figures".

* the certified set on (θ, θ̇) and (x, ẋ) slices, coloured by where the policy alone is
  certified, where the shield is needed (an inadmissible action is possible, or only a
  plan is certified) and where neither holds (outside V(c_n));
* robustness curves with 95 % Wilson intervals;
* the attribution φ and the dependence plot of Q(s, push +x) against θ coloured by θ̇;
* the worst falsification trajectories.
"""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

from shieldkit.synthesis.plant import NOMINAL  # noqa: E402

CATEGORIES = ("policy certified", "shield needed (inadmissible action possible)",
              "shield plan (no single action certified)", "outside V(c_n)")
COLORS = ("#2ca02c", "#ff7f0e", "#1f77b4", "#eeeeee")


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def slice_categories(art, check, dims, n: int = 220):
    """Category index (n, n) on the slice through 0 spanned by ``dims``; axes (2, n)."""
    i, j = dims
    Ps = art.P[np.ix_([i, j], [i, j])]
    ext = 1.15 * np.sqrt(art.c_n * np.diag(np.linalg.inv(Ps)))
    a, b = np.linspace(-ext[0], ext[0], n), np.linspace(-ext[1], ext[1], n)
    A, B = np.meshgrid(a, b, indexing="xy")
    X = np.zeros((n * n, art.state_dim))
    X[:, i], X[:, j] = A.ravel(), B.ravel()
    status = np.full(art.grid.n_cells, 3, np.int64)
    status[check.cells] = check.status
    cell = art.cell_index(X)
    cat = np.where(cell >= 0, status[np.maximum(cell, 0)], 3)
    cat = np.where(art.in_safe_set(X), cat, 3)
    return cat.reshape(n, n), (a, b), art.V(X).reshape(n, n)


def fig_slices(art, check) -> bytes:
    names = art.manifest.plant.state_names
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    cmap = ListedColormap(COLORS)
    for ax, dims in zip(axes, [(2, 3), (0, 1)], strict=True):
        cat, (a, b), V = slice_categories(art, check, dims)
        ax.imshow(cat, origin="lower", extent=(a[0], a[-1], b[0], b[-1]), aspect="auto", cmap=cmap,
                  vmin=-0.5, vmax=3.5, interpolation="nearest")
        ax.contour(a, b, V, levels=[art.c_n], colors="k", linewidths=1)
        ax.set_xlabel(names[dims[0]])
        ax.set_ylabel(names[dims[1]])
        ax.set_title(f"slice ({names[dims[0]]}, {names[dims[1]]}), other states 0")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in COLORS]
    fig.legend(handles, CATEGORIES, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    return _png(fig)


def fig_robustness(rows) -> bytes:
    kinds = [("noise", "sensor noise (multiple of δ)"), ("masspole", "pole mass (kg)"),
             ("length", "pole half-length (m)")]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    for ax, (kind, label) in zip(axes, kinds, strict=True):
        for shielded, color in ((False, "#d62728"), (True, "#1f77b4")):
            rs = sorted((r for r in rows if r.kind == kind and r.shielded == shielded), key=lambda r: r.value)
            if not rs:
                continue
            v = np.array([r.value for r in rs])
            p = np.array([r.success_rate for r in rs])
            err = np.array([[r.success_rate - r.wilson_lo for r in rs], [r.wilson_hi - r.success_rate for r in rs]])
            ax.errorbar(v, p, yerr=err, marker="o", capsize=3, color=color,
                        label="shielded" if shielded else "unshielded")
        inside = [r.value for r in rows if r.kind == kind and r.in_box]
        if inside:
            ax.axvspan(min(inside), max(inside) + 1e-9, color="#2ca02c", alpha=0.12, label="certified")
        ax.set_xlabel(label)
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate (500 steps), 95 % Wilson")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return _png(fig)


def fig_attribution(attr) -> bytes:
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.bar(attr.names, attr.phi, color="#1f77b4")
    ax.set_ylabel("φ_i = E|∂Q/∂s_i| (normalized)")
    ax.set_title("attribution over V(c_n)")
    fig.tight_layout()
    return _png(fig)


def fig_dependence(attr) -> bytes:
    fig, ax = plt.subplots(figsize=(6, 4))
    sc = ax.scatter(attr.states[:, 2], attr.q_push, c=attr.states[:, 3], s=5, cmap="coolwarm")
    fig.colorbar(sc, ax=ax, label="θ̇ (rad/s)")
    ax.set_xlabel("θ (rad)")
    ax.set_ylabel("Q(s, push +x)")
    ax.set_title("dependence of the push-+x value on θ")
    fig.tight_layout()
    return _png(fig)


def fig_worst(traces: dict) -> bytes:
    """traces: label → (T, 4) true states of a worst case."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for label, tr in traces.items():
        t = np.arange(len(tr))
        axes[0].plot(t, tr[:, 2], label=label)
        axes[1].plot(t, tr[:, 0], label=label)
    for ax, lim, name in ((axes[0], NOMINAL.theta_threshold, "θ (rad)"), (axes[1], NOMINAL.x_threshold, "x (m)")):
        ax.axhline(lim, color="k", ls="--", lw=0.8)
        ax.axhline(-lim, color="k", ls="--", lw=0.8)
        ax.set_xlabel("step")
        ax.set_ylabel(name)
        ax.legend(fontsize=8)
    fig.suptitle("worst falsification cases (dashed: termination limits)")
    fig.tight_layout()
    return _png(fig)

"""Cell safe set of CartPole-v1 (±10 N): volume, extents, cells, iterations, time, memory at
several grid sizes, with and without sensor noise; slices beside the ellipsoid V(c_n).

    .venv/bin/python -m bench.bench_cells                      # default sizes, δ = (0, 0, 0.01, 0.01) and δ = 0
    .venv/bin/python -m bench.bench_cells --sizes 60,40,40 --noise 0.01
    .venv/bin/python -m bench.bench_cells --plot-only          # redraw from bench/results/cells_*.npz
    .venv/bin/python -m bench.bench_cells --attractor coarse,fine --artifact DIR   # the core-seeded attractor
    .venv/bin/python -m bench.bench_cells --sliding-core --artifact DIR            # V(c_n) swept along x
    .venv/bin/python -m bench.bench_cells --classes --sizes 60,40,40 --noise 0.01 --artifact DIR  # face classes

Writes bench/results/cells.json (one row per run), bench/results/cells_<grid>_<noise>.npz (the
fibers) and bench/results/cells_slices.png.  ``--attractor`` (safety/cells_attractor.py, seeded
with the ``--artifact``'s V(c_n)) writes bench/results/cells_attractor.json and
cells_attractor_slices.png instead.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from shieldkit.safety.artifact import read_artifact
from shieldkit.safety.cells_fibered import FiberSet
from shieldkit.safety.cells_stage import (
    REFERENCE_BOX,
    certify_cartpole_anchored,
    certify_cartpole_cells,
    falsify_cells,
    falsify_cells_gym_vector,
    falsify_cells_shield,
    write_cell_artifact,
)
from shieldkit.safety.grid import Grid

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_SIZES = ("40,30,30", "50,36,36", "60,40,40")


def decision_cost(art, n: int = 2000, seed: int = 0) -> dict:
    """Mean seconds per single-state decision of the real ShieldFilter on the cells artifact
    ``art``, and per state of a 1000-row ``filter_batch``."""
    from shieldkit.safety.shield import ShieldFilter

    rng = np.random.default_rng(seed)
    X = rng.uniform(-REFERENCE_BOX, REFERENCE_BOX, (n, 4))
    sh = ShieldFilter.from_artifact(art)
    t = time.perf_counter()
    for x in X:
        sh.reset()
        sh.filter(x, 1)
    single = (time.perf_counter() - t) / n
    sh.reset_batch()
    t = time.perf_counter()
    sh.filter_batch(X[:1000], np.ones(1000, np.int64))
    return {"single_s": single, "batch_per_state_s": (time.perf_counter() - t) / 1000}


def plot(fs: FiberSet, out: Path, title: str, artifact: str | None = None) -> Path:
    """(θ, θ̇) slice at x = 0, ẋ = 0 and (x, ẋ) slice at θ = 0, θ̇ = 0, beside V(c_n) if given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    th, thd = np.meshgrid(np.linspace(-0.2095, 0.2095, 300), np.linspace(-2.2, 2.2, 300))
    X1 = np.stack([np.zeros(th.size), np.zeros(th.size), th.ravel(), thd.ravel()], 1)
    x, xd = np.meshgrid(np.linspace(-2.4, 2.4, 300), np.linspace(-2.2, 2.2, 300))
    X2 = np.stack([x.ravel(), xd.ravel(), np.zeros(x.size), np.zeros(x.size)], 1)
    P = c_n = None
    if artifact:
        from shieldkit.safety.artifact import read_artifact

        art = read_artifact(artifact)
        P, c_n = art.P, art.c_n
    for ax, X, (a, b), labels in ((axes[0], X1, (th, thd), ("θ (rad)", "θ̇ (rad/s)")),
                                  (axes[1], X2, (x, xd), ("x (m)", "ẋ (m/s)"))):
        ax.contourf(a, b, fs.contains(X).reshape(a.shape).astype(float), levels=[0.5, 1.5], colors=["tab:blue"],
                    alpha=0.6)
        if P is not None:
            V = np.einsum("ni,ij,nj->n", X, P, X).reshape(a.shape)
            ax.contour(a, b, V, levels=[c_n], colors=["tab:red"])
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
    axes[0].set_title("cell set S (blue), V(c_n) (red): x = ẋ = 0")
    axes[1].set_title("θ = θ̇ = 0")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


#: graded grids of the attractor bench (GradedGrid.graded arguments; R's box, fine near V(c_n))
ATTRACTOR_GRIDS = {
    "coarse": dict(fine_half=[0.36, 0.72, 0.2094395102, 0.96], fine_width=[0.12, 0.24, 0.02, 0.24],
                   half=[2.4, 2.0, 0.2094395102, 2.0], coarse_width=[0.4, 0.5, 0.02, 0.5]),
    "medium": dict(fine_half=[0.36, 0.72, 0.2094395102, 0.96], fine_width=[0.09, 0.18, 0.014, 0.16],
                   half=[2.4, 2.0, 0.2094395102, 2.0], coarse_width=[0.3, 0.35, 0.014, 0.35]),
    "fine": dict(fine_half=[0.36, 0.72, 0.2094395102, 0.96], fine_width=[0.06, 0.12, 0.01, 0.12],
                 half=[2.4, 2.0, 0.2094395102, 2.0], coarse_width=[0.2, 0.25, 0.01, 0.25]),
}


class _CoreOrT:
    """K ∪ T of an attractor, with the ``contains`` the slice plot reads."""

    def __init__(self, att, P, c):
        self.att, self.P, self.c = att, P, c

    def contains(self, X):
        return self.att.contains(X, self.P, self.c)


def attractor_bench(names, artifact: str, horizon: int, noise) -> list[dict]:
    """Run :func:`core_attractor` on the named grids; rows of volume, extents, cells, layers,
    time and peak memory; the slice figure of the largest set."""
    import resource

    from shieldkit.safety.cells_attractor import (
        GradedGrid,
        core_attractor,
        falsify_attractor,
        volume_fraction,
    )

    art = read_artifact(artifact)
    box = {k: list(v) for k, v in art.manifest.uncertainty.items()}
    rows, best = [], None
    for name in names:
        g = GradedGrid.graded(**ATTRACTOR_GRIDS[name])
        att = core_attractor(g, art.P, art.c_n, art.forces, box, noise, horizon=horizon)
        vf = volume_fraction(att, -REFERENCE_BOX, REFERENCE_BOX, art.P, art.c_n, n_samples=200_000)
        X = np.random.default_rng(1).uniform(-REFERENCE_BOX, REFERENCE_BOX, (200_000, 4))
        inS = att.contains(X, art.P, art.c_n)
        ext = [(float(X[inS, k].min()), float(X[inS, k].max())) if inS.any() else (0.0, 0.0) for k in range(4)]
        row = {"grid": name, "shape": g.shape.tolist(), "cells": g.n_cells, "noise": list(map(float, noise)),
               **att.stats, "history": list(att.history), **vf, "extents_mc": ext,
               "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
        if att.good.any():
            row["falsification"] = falsify_attractor(att, art.P, art.c_n, noise=noise)
        rows.append(row)
        print(json.dumps({k: row[k] for k in ("grid", "shape", "good_measured", "layers", "K_or_T_mc", "seconds",
                                              "peak_rss_mb")}), flush=True)
        if best is None or vf["K_or_T_mc"] > best[0]:
            best = (vf["K_or_T_mc"], name, att)
    (RESULTS / "cells_attractor.json").write_text(json.dumps(rows, indent=2) + "\n")
    if best is not None:
        plot(_CoreOrT(best[2], art.P, art.c_n), RESULTS / "cells_attractor_slices.png",
             f"attractor '{best[1]}': K ∪ T ≈ {100 * best[0]:.2f} % of R (Monte Carlo)", artifact)
    return rows


class _SlidingCore:
    """∪_{|s| ≤ s_max} (V(c_n) + s e₁): the core shifted along x (geometry only, not certified;
    the next lever of issue 13, notes in bench/results/cells_sliding_core.json)."""

    def __init__(self, P, c, s_max):
        self.P, self.c, self.s_max = np.asarray(P, float), float(c), float(s_max)

    def contains(self, X):
        X = np.atleast_2d(np.asarray(X, float))
        # the shift minimising V(x − s e₁), clipped to the allowed range (V is convex in s)
        s = np.clip(X[:, 0] + X[:, 1:] @ self.P[0, 1:] / self.P[0, 0], -self.s_max, self.s_max)
        Y = X.copy()
        Y[:, 0] -= s
        return np.einsum("ni,ij,nj->n", Y, self.P, Y) <= self.c


def sliding_core(artifact: str, s_values=(0.0, 1.0, 1.5, 1.9), n: int = 2_000_000, seed: int = 0) -> list[dict]:
    """Volume fraction of R of the shifted-core union per s_max (Monte Carlo), and its slices."""
    art = read_artifact(artifact)
    X = np.random.default_rng(seed).uniform(-REFERENCE_BOX, REFERENCE_BOX, (n, 4))
    rows = [{"s_max": float(v), "fraction_R_mc": float(_SlidingCore(art.P, art.c_n, v).contains(X).mean()),
             "samples": n} for v in s_values]
    (RESULTS / "cells_sliding_core.json").write_text(json.dumps(rows, indent=2) + "\n")
    best = rows[-1]
    plot(_SlidingCore(art.P, art.c_n, best["s_max"]), RESULTS / "cells_sliding_core.png",
         f"V(c_n) shifted along x, |s| ≤ {best['s_max']:g} m: {100 * best['fraction_R_mc']:.1f} % of R "
         "(geometry, not certified)", artifact)
    return rows


def _save(fs: FiberSet, path: Path) -> None:
    extra = {} if fs.zmap is None else {"zmap": fs.zmap}
    np.savez(path, lo=fs.zgrid.lo, hi=fs.zgrid.hi, shape=fs.zgrid.shape, a=fs.a, b=fs.b,
             adm_lo=fs.adm_lo, adm_hi=fs.adm_hi, radius=fs.radius, x_eps=fs.x_eps, **extra)


def _load(path: Path) -> FiberSet:
    with np.load(path, allow_pickle=False) as z:
        return FiberSet(Grid(z["lo"], z["hi"], z["shape"]), z["a"], z["b"], z["adm_lo"], z["adm_hi"], z["radius"],
                        float(z["x_eps"]), zmap=z["zmap"] if "zmap" in z.files else None)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=list(DEFAULT_SIZES), help="z grids 'n_xdot,n_theta,n_thetadot'")
    ap.add_argument("--noise", nargs="*", type=float, default=[0.01, 0.0], help="δθ = δθ̇ values")
    ap.add_argument("--plans", default="1,5", help="plan lengths")
    ap.add_argument("--falsify", type=int, default=10_000, help="starts per agent where S is not empty")
    ap.add_argument("--artifact", default=None, help="base discrete artifact: its V(c_n) is drawn beside S, and the cell set is written onto it for the shield cost and the falsification")
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument("--attractor", default=None, help=f"comma-separated attractor grids ({', '.join(ATTRACTOR_GRIDS)}); needs --artifact")
    ap.add_argument("--horizon", type=int, default=5, help="attractor: longest plan H")
    ap.add_argument("--sliding-core", action="store_true", help="volume of V(c_n) swept along x (needs --artifact)")
    ap.add_argument("--classes", action="store_true", help="the class-indexed rule (safety/cells_anchored.py): "
                    "face classes / anchored windows; writes cells_classes.json")
    ap.add_argument("--gym-starts", type=int, default=300, help="--classes: starts of the Gymnasium-env check")
    ap.add_argument("--coords", choices=("xdot", "q"), default="xdot", help="z grid over (ẋ, θ, θ̇) or (q, θ, θ̇), "
                    "q = ẋ + (4l/3) θ̇ (safety/cells_qcoord.py)")
    ap.add_argument("--split", default="", help="cut the measured cells ⊕ δ into parts per true cell along "
                    "'v' (ẋ or q) and/or 'w' (θ̇), e.g. --split w (θ always)")
    args = ap.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    if args.sliding_core:
        if not args.artifact:
            ap.error("--sliding-core needs --artifact")
        print(json.dumps(sliding_core(args.artifact)))
        return
    if args.attractor:
        if not args.artifact:
            ap.error("--attractor needs --artifact (its V(c_n) is the core)")
        d = args.noise[0]
        attractor_bench(args.attractor.split(","), args.artifact, args.horizon, (0.0, 0.0, d, d))
        return
    rows = []
    best = None
    for size in ([] if args.plot_only else args.sizes):
        for d in args.noise:
            shape = tuple(int(s) for s in size.split(","))
            kw = {} if args.classes else {"coords": args.coords, "split_v": "v" in args.split,
                                          "split_w": "w" in args.split}
            certify = certify_cartpole_anchored if args.classes else certify_cartpole_cells
            cert = certify(shape, plan_lengths=tuple(int(p) for p in args.plans.split(",")), noise=(0.0, 0.0, d, d),
                           **kw)
            row = dict(cert.stats)
            if not cert.empty and args.artifact:
                # the real shield on a real cells artifact (the --artifact base plus this set)
                with tempfile.TemporaryDirectory() as tmp:
                    art = read_artifact(write_cell_artifact(cert, args.artifact, Path(tmp) / "cells"))
                    row["decision_cost"] = decision_cost(art)
                    agents = ("random", "wrong-sign", "adversarial")
                    if args.falsify and args.classes:  # batched real shield on the plant step (= Gymnasium's)
                        row["falsification"] = [falsify_cells_shield(art, ag, n_starts=args.falsify) for ag in agents]
                        row["gymnasium"] = [falsify_cells(art, ag, n_starts=args.gym_starts, noise=(0.0, 0.0, d, d))
                                            for ag in agents]
                    elif args.falsify:  # Gymnasium's own batched CartPole (per-env pole mass), the real shield
                        row["falsification"] = [falsify_cells_gym_vector(art, ag, n_starts=args.falsify)
                                                for ag in agents]
            rows.append(row)
            print(json.dumps({k: row[k] for k in ("grid_shape", "noise", "volume_fraction_R", "iterations",
                                                  "seconds", "peak_rss_mb")}), flush=True)
            tag = "" if args.coords == "xdot" and not args.split else f"_{args.coords}{args.split}"
            _save(cert.cells, RESULTS / f"cells_{'classes_' if args.classes else ''}{size.replace(',', 'x')}_{d:g}{tag}.npz")
            if best is None or row["volume_fraction_R"] > best[0]:
                best = (row["volume_fraction_R"], size, d)
    if rows:
        name = "cells_classes.json" if args.classes else "cells.json"
        (RESULTS / name).write_text(json.dumps(rows, indent=2, default=float) + "\n")
    files = sorted(f for f in RESULTS.glob("cells_*.npz") if f.name.startswith("cells_classes_") == args.classes)
    if files:
        fs_best = max(((f, _load(f)) for f in files), key=lambda t: t[1].volume_fraction(-REFERENCE_BOX, REFERENCE_BOX))
        frac = fs_best[1].volume_fraction(-REFERENCE_BOX, REFERENCE_BOX)
        plot(fs_best[1], RESULTS / ("cells_classes_slices.png" if args.classes else "cells_slices.png"), f"{fs_best[0].stem}: {100 * frac:.1f} % of R", args.artifact)


if __name__ == "__main__":
    main()

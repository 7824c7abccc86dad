"""The layer of cells T (safety/plan_layer.py) at three grid sizes, its shield decision cost, and a
figure of slices beside the sliding ellipsoid (issue 13's table).

Run: ``.venv/bin/python -m bench.layer_grid --artifact DIR`` (DIR: a discrete x-sliding plan
artifact with its GP band, e.g. the default ``artifacts/cartpole/discrete``; ~15 min on 2 idle
cores).  Writes ``bench/results/layer_grid.json`` and ``bench/results/layer_slices.png``.

For each grid over (ẋ, θ, θ̇) the layer is certified into the artifact's core (its P, c_n and
s_max; the model error the artifact's GP band, as the pipeline does) in a child process, so the
peak resident memory (``ru_maxrss`` of the child's children, the pool workers included) is the
layer's own.  Shares of the reference box R are Monte Carlo (10⁵ states, ± one standard error):
K the sliding plan set alone, T the layer's set, K ∪ T.  The decision cost is the single-row
``ShieldFilter.filter`` per call, on the artifact with the middle grid's layer, for a row in the
core and for a lost row that starts a layer plan.  There is no peer that certifies plans into a
sliding core; the comparison is against our own core alone (the ratio K ∪ T / K).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import write_result
from shieldkit.config import CertifyConfig

ROOT = Path(__file__).resolve().parent.parent
SIZES = ((20, 42, 40), (40, 84, 80), (40, 168, 80))
_PEAK = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
         "print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r.returncode)")


def _layer(art, cells, horizon: int, workers: int, levels: int = 1):
    from shieldkit.offline import band_model_error
    from shieldkit.safety.plan_layer import certify_layer
    from shieldkit.verify.falsify_plant import artifact_band

    m = art.manifest
    params = art.layer.params if art.layer is not None else None
    if params is None:
        from shieldkit.synthesis.plant import CartPoleParams

        known = set(CartPoleParams.__dataclass_fields__)
        params = CartPoleParams(**{k: float(v) for k, v in m.plant.parameters.items() if k in known})
    return certify_layer(art.P, art.c_n, art.x_shift_max, cells=cells, plant=params,
                         param_box={k: tuple(v) for k, v in m.uncertainty.items()}, noise=art.noise_bound,
                         horizon=horizon, levels=levels, model_error=band_model_error(artifact_band(art)),
                         n_workers=workers)


def one(artifact: Path, cells, horizon: int, workers: int, out: Path, save: Path | None, levels: int = 1) -> None:
    """The child: one layer, its summary to ``out`` (JSON) and its arrays to ``save`` (npz)."""
    from shieldkit.safety.artifact import read_artifact

    art = read_artifact(artifact)
    t0, c0 = time.perf_counter(), os.times()
    lay = _layer(art, cells, horizon, workers, levels)
    c1 = os.times()
    row = {**lay.summary(), "wall_s": time.perf_counter() - t0,
           "cpu_s": (c1.user + c1.system + c1.children_user + c1.children_system)
           - (c0.user + c0.system + c0.children_user + c0.children_system)}
    out.write_text(json.dumps(row, default=float))
    if save is not None:
        np.savez(save, **lay.to_arrays())


def decision_cost(art_dir: Path, n: int = 20_000) -> dict:
    """µs per single-row ``filter`` call: a row in the core (consecutive calls, no plan running), and a
    lost row starting a layer plan (each call after ``reset`` + ``mark_lost``, whose own cost is
    measured alone and subtracted)."""
    from shieldkit.safety.artifact import read_artifact
    from shieldkit.safety.shield import ShieldFilter
    from shieldkit.verify.falsify_shield import sample_layer

    art = read_artifact(art_dir)
    rng = np.random.default_rng(0)
    X = sample_layer(art.layer, n, rng).astype(np.float32).astype(np.float64)
    sh = ShieldFilter(art)
    core = (np.zeros((n, 4)) + rng.uniform(-0.01, 0.01, (n, 4))).astype(np.float32).astype(np.float64)
    sh.filter(core[0], 0)
    t = time.perf_counter()
    for x in core:
        if not sh.plan_running:
            sh.filter(x, 0)
    core_us = (time.perf_counter() - t) / n * 1e6
    t = time.perf_counter()
    for _ in X:
        sh.reset()
        sh.mark_lost()
    base = time.perf_counter() - t
    t = time.perf_counter()
    for x in X:
        sh.reset()
        sh.mark_lost()
        sh.filter(x, 0)
    lost_us = (time.perf_counter() - t - base) / n * 1e6
    out = {"core_us": core_us, "lost_layer_us": lost_us, "n": n}
    lay = art.layer
    if lay.step_xrange is not None:  # a lost row in T whose proposal is admissible there (no plan starts)
        cell, _ = lay.decide(X)
        A = np.argmax(lay.step_admissible(np.maximum(cell, 0), X[:, 0]), axis=1)
        ok = (cell >= 0) & lay.step_admissible(np.maximum(cell, 0), X[:, 0]).any(axis=1)
        Xs, As = X[ok], A[ok]
        t = time.perf_counter()
        for x, a in zip(Xs, As, strict=True):
            sh.reset()
            sh.mark_lost()
            sh.filter(x, int(a))
        out["lost_step_us"] = (time.perf_counter() - t - base * Xs.shape[0] / n) / max(Xs.shape[0], 1) * 1e6
    return out


def figure(art, path: Path) -> None:
    """(θ, θ̇) slices at x = 0 and ẋ ∈ {−1, 0, 1}: the sliding core K, T \\ K, neither."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lay = art.layer
    th = lay.params.theta_threshold
    g = np.linspace(-1, 1, 241)
    TH, THD = np.meshgrid(g * th, g * 2.0)
    fig, axes = plt.subplots(1, 3, figsize=(12, 4), sharey=True)
    for ax, xd in zip(axes, (-1.0, 0.0, 1.0), strict=True):
        X = np.column_stack([np.zeros(TH.size), np.full(TH.size, xd), TH.ravel(), THD.ravel()])
        k, t = lay.in_core(X), lay.contains(X)
        img = np.where(k, 2, np.where(t, 1, 0)).reshape(TH.shape)
        ax.contourf(TH, THD, img, levels=[-0.5, 0.5, 1.5, 2.5], colors=["white", "#f4a259", "#5b8e7d"])
        ax.set_title(f"x = 0, ẋ = {xd:+.0f} m/s")
        ax.set_xlabel("θ (rad)")
    axes[0].set_ylabel("θ̇ (rad/s)")
    from matplotlib.patches import Patch

    fig.legend(handles=[Patch(color="#5b8e7d", label="sliding plan set K (ellipsoid)"),
                        Patch(color="#f4a259", label="layer of cells T \\ K (certified moves and plans)")], loc="upper center", ncol=2)
    fig.tight_layout(rect=(0, 0, 1, 0.92))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifact", type=Path, required=True, help="discrete x-sliding plan artifact directory")
    ap.add_argument("--horizon", type=int, default=12, help="longest layer plan (steps)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--levels", type=int, default=CertifyConfig().layer_levels,
                    help="layer levels (plans into lower levels' cells; default: the config's)")
    ap.add_argument("--cost-only", action="store_true", help="only re-measure the decision cost (--artifact with a layer)")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json-out", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--save", type=Path, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.cost_only:  # re-measure the decision cost on an artifact that has a layer, into the stored result
        path = ROOT / "bench" / "results" / "layer_grid.json"
        out = json.loads(path.read_text())["results"]
        out["decision_cost"] = decision_cost(a.artifact)
        print(write_result("layer_grid", out))
        return out
    if a.one:
        one(a.artifact, tuple(int(v) for v in a.one.split(",")), a.horizon, a.workers, a.json_out, a.save, a.levels)
        return {}
    from shieldkit.safety.artifact import read_artifact

    art = read_artifact(a.artifact)
    if not (art.discrete and art.cell_plan is not None and art.x_shift_max > 0):
        raise SystemExit(f"--artifact: {a.artifact} is not a discrete x-sliding plan artifact")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for i, cells in enumerate(SIZES):
            js = tmp / f"{i}.json"
            save = tmp / "mid.npz" if i == 1 else None
            cmd = [sys.executable, "-c", _PEAK, sys.executable, "-m", "bench.layer_grid", "--artifact",
                   str(a.artifact), "--one", ",".join(map(str, cells)), "--horizon", str(a.horizon),
                   "--workers", str(a.workers), "--levels", str(a.levels), "--json-out", str(js)] + (["--save", str(save)] if save else [])
            res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=False)
            if res.returncode != 0:
                raise SystemExit(f"layer at {cells}: {res.stderr[-2000:]}")
            peak = [int(w.split()[1]) for w in res.stdout.splitlines() if w.startswith("PEAK_RSS_KB")]
            row = {**json.loads(js.read_text()), "peak_rss_mb": peak[-1] / 1024 if peak else None}
            rows.append(row)
            print(json.dumps({k: row[k] for k in ("cells", "good", "wall_s", "peak_rss_mb", "share_of_R")},
                             default=float), flush=True)
        # the middle grid's layer joins the artifact (as certify.layer would write it)
        from shieldkit.safety.artifact import write_artifact

        fields = json.loads(art.manifest.model_dump_json())
        for k in ("arrays", "integrity", "created"):
            fields.pop(k, None)
        mid = dict(np.load(tmp / "mid.npz", allow_pickle=False))
        write_artifact(tmp / "art", {**dict(art.arrays), **mid}, created=None, **fields)
        cost = decision_cost(tmp / "art")
        figure(read_artifact(tmp / "art"), ROOT / "bench" / "results" / "layer_slices.png")
    out = {"artifact": str(a.artifact), "c_n": art.c_n, "x_shift_max": art.x_shift_max, "horizon": a.horizon,
           "levels": a.levels,
           "rows": rows, "decision_cost": cost}
    print(write_result("layer_grid", out))
    return out


if __name__ == "__main__":
    main()

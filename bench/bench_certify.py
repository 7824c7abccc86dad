"""P5: grid-certification throughput, peak memory and parallel speedup.

Run: ``.venv/bin/python -m bench.bench_certify``  (about 3–5 minutes on 2 cores).

* throughput (cells/s and cell×action evaluations/s) of ``certify_discrete`` at three
  grid sizes that differ by 10× in cell count (refinement off, so every size does the
  same work per cell);
* peak traced memory (tracemalloc; numpy buffers are traced) per size — the per-cell
  output arrays grow with the grid, the temporaries do not;
* process-pool speedup, 2 workers vs 1, and Ray 2 workers vs 1 (if Ray is installed);
* the same with a fitted GP band (evaluated once on the (θ, θ̇) × action table).
"""

from __future__ import annotations

import time
import tracemalloc

import numpy as np

from shieldkit.safety.certify import certification_grid, certify_discrete
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plant import NOMINAL, linearize_upright, step

NOISE = np.array([0.0, 0.0, 0.01, 0.01])
BOX = {"masspole": (0.08, 0.12)}


def _P():
    A, B = linearize_upright()
    return lqr_design(A, B, SAMPLED_LOOP_Q, SAMPLED_LOOP_R).P


def _run(P, cells, **kw):
    g = certification_grid(P, NOISE, cells=cells)
    t = time.perf_counter()
    r = certify_discrete(P, g, param_box=BOX, noise=NOISE, refine=0, **kw)
    return r, time.perf_counter() - t


def _band():
    from shieldkit.safety.gp import fit_gp_band

    rng = np.random.default_rng(0)
    n = 300
    X = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-0.22, 0.22, n),
                         rng.uniform(-2, 2, n)])
    u = rng.choice([-10.0, 10.0], n)
    G = step(X, u, NOMINAL, masspole=0.11) - step(X, u, NOMINAL)
    return fit_gp_band(np.column_stack([X, u]), G, beta=2.0, seed=0, n_restarts=0)


def main() -> dict:
    P = _P()
    sizes = [10, 18, 32]  # 1e4, 1.05e5, 1.05e6 cells
    rows = []
    for n in sizes:
        tracemalloc.start()
        r, dt = _run(P, n, n_workers=1)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        k = r.admissible.shape[1]
        cell_s = r.timing["cells_s"]
        rows.append({
            "cells_per_dim": n, "n_cells": r.n_cells, "seconds_total": dt, "seconds_cells": cell_s,
            "cells_per_s": r.n_cells / cell_s, "cell_action_evals_per_s": r.n_cells * k / cell_s,
            "cells_per_s_end_to_end": r.n_cells / dt,
            "peak_traced_MB": peak / 2**20, "peak_bytes_per_cell": peak / r.n_cells, "c_n": r.c_n,
            "timing": r.timing,
        })
        print(rows[-1], flush=True)
    # parallel speedup on the largest grid (cell evaluation phase and end to end)
    n = sizes[-1]
    r1, t1 = _run(P, n, n_workers=1)
    r2, t2 = _run(P, n, n_workers=2, backend="local")
    same = bool(np.array_equal(r1.upper_next_v, r2.upper_next_v))
    par = {"cells_per_dim": n, "local_1_s": t1, "local_2_s": t2, "local_speedup": t1 / t2,
           "local_cells_phase_speedup": r1.timing["cells_s"] / r2.timing["cells_s"], "identical": same}
    try:
        import ray

        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        try:
            ra, ta = _run(P, n, backend="ray", n_workers=1)
            rb, tb = _run(P, n, backend="ray", n_workers=2)
        finally:
            ray.shutdown()
        par.update({"ray_1_s": ta, "ray_2_s": tb, "ray_speedup": ta / tb,
                    "ray_cells_phase_speedup": ra.timing["cells_s"] / rb.timing["cells_s"],
                    "ray_identical": bool(np.array_equal(ra.upper_next_v, r1.upper_next_v))})
    except ImportError:
        par["ray"] = "not installed"
    print(par, flush=True)
    # with the GP band (mid grid)
    band = _band()
    g = certification_grid(P, NOISE, cells=sizes[1])
    t = time.perf_counter()
    rg = certify_discrete(P, g, param_box=BOX, noise=NOISE, gp=band, refine=0, n_workers=1)
    dtg = time.perf_counter() - t
    gp = {"cells_per_dim": sizes[1], "n_cells": rg.n_cells, "seconds_total": dtg,
          "cells_per_s": rg.n_cells / rg.timing["cells_s"], "n_train": int(getattr(band, "n_train", 0) or 0)}
    print(gp, flush=True)
    payload = {
        "what": "certify_discrete, cart-pole, 2 actions ±10 N, pole mass 0.08–0.12, δ=(0,0,0.01,0.01), refine=0",
        "sizes": rows, "parallel": par, "gp_band": gp,
        "target_P5": "1e6 points/s over 2 cores; memory flat in grid size; Ray >= 1.8x on 2 workers",
        "note": "peak memory includes the per-cell outputs (a few float64 per cell and action); "
                "temporaries are bounded by chunk_size",
    }
    try:
        from bench.common import write_result

        write_result("certify", payload)
    except ImportError:  # pragma: no cover
        import json
        from pathlib import Path

        Path("bench/results").mkdir(parents=True, exist_ok=True)
        Path("bench/results/certify.json").write_text(json.dumps(payload, indent=2, default=float))
    return payload


if __name__ == "__main__":
    main()

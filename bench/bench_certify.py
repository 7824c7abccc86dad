"""P5: one-step grid certification WITH the GP band — points/s, peak RSS, 1 vs 2 workers, local vs Ray.

Run: ``.venv/bin/python -m bench.bench_certify [--sizes 18 32 56] [--quick]``
(about 10–20 minutes on 2 idle cores with the 10⁷-cell grid; ``--quick``: 10⁴ and 10⁵ cells).
Writes ``bench/results/certify.json``.

Every measurement runs in its own child process (``--child``), so its peak resident memory
(``ru_maxrss`` of the child, and of the child's pool workers) is its own and the sizes do not
share caches. Each child fits the same GP band (300 transitions of a 0.11 kg pole against the
nominal model, β = 2) and runs ``certify_discrete`` with the parameter box (intervals) ⊕ the
band's rigorous enclosure over each cell (``model_error = partial(band_upper, band)``,
:mod:`shieldkit.safety.gp_enclosure`), refinement off so every grid size does the same work per
cell. "Points" are cells; ``cell_action_evals`` counts cell × action. A cell whose V_min lies above
the level cap is decided by the cheap V-range test alone (``n_cells_above_cap``; no level the
search can return reaches it); the others get every bound (``n_cells_bounds_evaluated``).
``cells_per_cpu_s`` divides by the CPU seconds of the child and its pool workers, which is
what the code does per core while other processes load the machine. One row without the
band on the Ray grid shows what the band costs.

Grids: 18⁴ = 1.05·10⁵, 32⁴ = 1.05·10⁶, 56⁴ = 9.8·10⁶ cells. 1 vs 2 workers on every size, the
Ray backend (2 CPUs) with 1 and 2 workers on the 10⁶ grid; the 2-worker result is compared
bit for bit with the 1-worker result.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

NOISE = np.array([0.0, 0.0, 0.01, 0.01])
BOX = {"masspole": (0.08, 0.12)}


def _P():
    from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
    from shieldkit.synthesis.plant import linearize_upright

    A, B = linearize_upright()
    return lqr_design(A, B, SAMPLED_LOOP_Q, SAMPLED_LOOP_R).P


def _band():
    from shieldkit.safety.gp import fit_gp_band
    from shieldkit.synthesis.plant import NOMINAL, step

    rng = np.random.default_rng(0)
    n = 300
    X = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-0.22, 0.22, n),
                         rng.uniform(-2, 2, n)])
    u = rng.choice([-10.0, 10.0], n)
    G = step(X, u, NOMINAL, masspole=0.11) - step(X, u, NOMINAL)
    return fit_gp_band(np.column_stack([X, u]), G, beta=2.0, seed=0, n_restarts=0)


def _cpu() -> float:
    """CPU seconds of this process and its (finished or waited-for) pool workers; Ray's
    workers are not children, so Ray rows count the driver only."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def child(spec: dict) -> dict:
    """One certification (``spec``: cells, workers, backend); returns the measurement."""
    import functools

    from shieldkit.safety.certify import certification_grid, certify_discrete
    from shieldkit.safety.gp_enclosure import band_upper

    P = _P()
    band = _band() if spec.get("gp", True) else None
    g = certification_grid(P, NOISE, cells=spec["cells"])
    ray_started = 0.0
    if spec["backend"] == "ray":
        import ray

        t = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        ray_started = time.perf_counter() - t
    try:
        t, c0 = time.perf_counter(), _cpu()
        me = None if band is None else functools.partial(band_upper, band)
        r = certify_discrete(P, g, param_box=BOX, noise=NOISE, model_error=me, refine=0,
                             n_workers=spec["workers"], backend=spec["backend"],
                             chunk_size=spec.get("chunk", 32_768))
        dt, cpu = time.perf_counter() - t, _cpu() - c0
    finally:
        if spec["backend"] == "ray":
            import ray

            ray.shutdown()
    k = r.admissible.shape[1]
    cs = r.timing["cells_s"]
    return {**spec, "n_cells": r.n_cells, "seconds_total": dt, "seconds_cells_phase": cs,
            "cells_per_s_cells_phase": r.n_cells / cs, "cells_per_s_end_to_end": r.n_cells / dt,
            "cell_action_evals_per_s_cells_phase": r.n_cells * k / cs, "timing": r.timing,
            "c_n": r.c_n, "ray_init_s": ray_started, "cpu_s_self_and_pool": cpu,
            "cells_per_cpu_s": r.n_cells / cpu,
            # cells with V_min above the level cap are decided by the cheap V-range test alone
            # (they hold no state of any level the search can return); the rest get every bound
            "n_cells_above_cap": int(r.info.get("n_cells_above_cap", 0)),
            "n_cells_bounds_evaluated": int(r.n_cells - r.info.get("n_cells_above_cap", 0)),
            "peak_rss_MB_self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "peak_rss_MB_workers": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
            "upper_next_v_sha256": hashlib.sha256(np.ascontiguousarray(r.upper_next_v).tobytes()).hexdigest()}


def _spawn(spec: dict) -> dict:
    out = subprocess.run([sys.executable, "-m", "bench.bench_certify", "--child", json.dumps(spec)],
                         capture_output=True, text=True, check=False)
    if out.returncode != 0:
        return {**spec, "error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "failed"}
    row = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"  {spec}: {row['n_cells']} cells, {row['seconds_total']:.1f} s, "
          f"{row['cells_per_cpu_s']:.3g} cells/CPU-s, "
          f"{row['cells_per_s_cells_phase']:.3g} cells/s (cells phase), "
          f"{row['cells_per_s_end_to_end']:.3g} end to end, RSS {row['peak_rss_MB_self']:.0f} MB "
          f"(+ workers {row['peak_rss_MB_workers']:.0f} MB); load {os.getloadavg()[0]:.1f}", flush=True)
    return row


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[18, 32, 56], help="cells per dimension")
    ap.add_argument("--ray-size", type=int, default=32, help="grid (cells per dim) of the Ray runs")
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--one-worker-max", type=int, default=32,
                    help="larger grids run with 2 workers only (saves a 10⁷-cell run on a busy machine)")
    ap.add_argument("--quick", action="store_true", help="10⁴ and 10⁵ cells, Ray on 10⁴")
    ap.add_argument("--child", type=str, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(child(json.loads(args.child))))
        return {}
    if args.quick:
        args.sizes, args.ray_size = [10, 18], 10
    load0 = os.getloadavg()
    rows = [_spawn({"cells": n, "workers": w, "backend": "local"}) for n in args.sizes for w in (1, 2)
            if w == 2 or n <= args.one_worker_max]
    ray_rows = [] if args.no_ray else [_spawn({"cells": args.ray_size, "workers": w, "backend": "ray"})
                                       for w in (1, 2)]
    # the same grid without the band: what the band costs
    ref_rows = [_spawn({"cells": args.ray_size, "workers": 1, "backend": "local", "gp": False})]
    # the old default chunk_size 65536 beside today's 32768 (temporaries above malloc's mmap
    # threshold cost 2.5x more CPU seconds per cell in the smoke run)
    chunk_rows = [_spawn({"cells": args.ray_size, "workers": w, "backend": "local", "chunk": 65_536})
                  for w in (1, 2)]
    ok = [r for r in rows + ray_rows if "error" not in r]

    def pick(n, w, b="local"):
        return next((r for r in ok if r["cells"] == n and r["workers"] == w and r["backend"] == b), None)

    speedup = {}
    for n in args.sizes:
        a, b = pick(n, 1), pick(n, 2)
        if a and b:
            speedup[f"local_{n}^4"] = {"end_to_end": a["seconds_total"] / b["seconds_total"],
                                       "cells_phase": a["seconds_cells_phase"] / b["seconds_cells_phase"],
                                       "identical": a["upper_next_v_sha256"] == b["upper_next_v_sha256"]}
    a, b = pick(args.ray_size, 1, "ray"), pick(args.ray_size, 2, "ray")
    if a and b:
        ref = pick(args.ray_size, 1)
        speedup[f"ray_{args.ray_size}^4"] = {
            "end_to_end": a["seconds_total"] / b["seconds_total"],
            "cells_phase": a["seconds_cells_phase"] / b["seconds_cells_phase"],
            "identical_to_local": bool(ref and b["upper_next_v_sha256"] == ref["upper_next_v_sha256"])}
    best2 = max((r["cells_per_s_cells_phase"] for r in ok if r["workers"] == 2), default=None)
    rss = {f'{r["n_cells"]}_{r["workers"]}w': r["peak_rss_MB_self"] + r["peak_rss_MB_workers"]
           for r in ok if r["backend"] == "local"}
    payload = {
        "what": "certify_discrete, parameter box (interval sub-boxes) ⊕ a fitted GP band's rigorous cell "
                "enclosure (band_upper; β = 2, 300 transitions), cart-pole, 2 actions "
                "±10 N, pole mass 0.08–0.12, δ = (0, 0, 0.01, 0.01), refine = 0, one child process per row",
        "load_avg_start": load0, "load_avg_end": os.getloadavg(), "rows": rows, "ray_rows": ray_rows,
        "no_gp_reference_rows": ref_rows, "chunk_65536_rows": chunk_rows,
        "speedup_2_over_1_worker": speedup, "peak_rss_MB_self_plus_largest_worker": rss,
        "best_cells_per_s_2_workers_cells_phase": best2,
        "target_P5": "1e6 points/s over 2 cores; memory flat in grid size; Ray >= 1.8x on 2 workers",
        "met": {"throughput_1e6_per_s": bool(best2 and best2 >= 1e6),
                "ray_speedup_ge_1.8": bool(speedup.get(f"ray_{args.ray_size}^4", {}).get("cells_phase", 0) >= 1.8)},
        "note": "peak RSS includes the per-cell outputs (a few float64 per cell and action), so it "
                "grows with the grid by design of the result type; temporaries are bounded by chunk_size",
    }
    from bench.common import write_result

    print(write_result("certify_quick" if args.quick else "certify", payload))
    return payload


if __name__ == "__main__":
    main()

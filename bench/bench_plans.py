"""Backup-plan certification (safety/plans.py): throughput, peak memory, pool speedup.

Run: ``.venv/bin/python -m bench.bench_plans [--quick] [--skip-full]``  (about 6–8 minutes on 2 cores; ``--quick``:
first pass at 6⁴ and 8⁴, the full certificate and the pool at 8⁴; ``plans_quick.json``).

* first pass only (no start-set splitting, ``max_split=0``) at three grid sizes, so every
  size does the same work per cell: needed cells/s, (cell × parameter sample × tree node)
  evaluations are not counted separately;
* peak traced memory (tracemalloc) per size;
* the full default certificate (20⁴, horizon 7, c = 0.8 c_box, splitting on): time and
  whether every needed cell is certified;
* process pool, 2 workers vs 1, first pass at 16⁴.

There is no peer that certifies k-step plans; the one-step table certifier's numbers are in
``bench/results/certify.json``.
"""

from __future__ import annotations

import time
import tracemalloc

import numpy as np

from shieldkit.safety.plans import PLAN_P, certify_backup_plans

NOISE = np.array([0.0, 0.0, 0.01, 0.01])
BOX = {"masspole": (0.08, 0.12)}


def _run(cells, **kw):
    t = time.perf_counter()
    r = certify_backup_plans(PLAN_P, cells=cells, param_box=BOX, noise=NOISE, level_fractions=(0.8,), **kw)
    return r, time.perf_counter() - t


def main(quick: bool = False, skip_full: bool = False) -> dict:
    sizes, full_n, pool_n = ((6, 8), 8, 8) if quick else ((10, 14, 18), 20, 16)
    rows = []
    for n in sizes:  # default: 1.0e4, 3.8e4, 1.05e5 cells
        tracemalloc.start()
        r, dt = _run(n, horizon=7, max_split=0, n_workers=1)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rows.append({"cells": int(r.grid.n_cells), "needed": r.n_needed, "left_without_plan": r.n_failed,
                     "seconds": dt, "needed_cells_per_s": r.n_needed / dt, "peak_mb": peak / 2**20})
        print(rows[-1], flush=True)
    if skip_full:  # bench_pipeline's p5b runs the same certificate through shieldkit synthesize
        full_row = {"skipped": "--skip-full (see bench/results/pipeline.json, p5b)"}
    else:
        # quick: one splitting round (a coarse 8^4 grid needs many rounds: > 100 CPU-s at 5)
        full, dt_full = _run(full_n, horizon=7, max_split=1 if quick else 5, n_workers=2)
        full_row = {"cells": int(full.grid.n_cells), "needed": full.n_needed, "certified": full.certified,
                    "n_failed": full.n_failed, "seconds": dt_full, "plan_lengths": full.length_histogram()}
    print(full_row, flush=True)
    _, t1 = _run(pool_n, horizon=7, max_split=0, n_workers=1)
    _, t2 = _run(pool_n, horizon=7, max_split=0, n_workers=2)
    pool = {"cells": pool_n**4, "one_worker_s": t1, "two_workers_s": t2, "speedup": t1 / t2}
    print(pool, flush=True)
    return {"first_pass": rows, "full_default" if not quick else "full_quick": full_row, "pool": pool,
            "quick": quick}


if __name__ == "__main__":
    import argparse

    from bench.common import write_result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small grids (smoke run)")
    ap.add_argument("--skip-full", action="store_true", help="no full default certificate (make bench's default run)")
    a = ap.parse_args()
    print(write_result("plans_quick" if a.quick else "plans", main(a.quick, a.skip_full)))

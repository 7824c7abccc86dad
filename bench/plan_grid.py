"""The shipped x-sliding plan certificate at three measured-cell grid sizes (issue 13's table).

Run: ``.venv/bin/python -m bench.plan_grid [--sizes 16,20,24] [--configs default,wide]`` (~10 min
on 2 idle cores).  Writes ``bench/results/plan_grid.json``.

For each config (the packaged default, ``configs/cartpole_wide.toml``) and each size n, the whole
``shieldkit synthesize`` runs in a child process with ``certify.plan_cells = [n] * 4`` and the
continuous certificate off, so the figures are the discrete certificate's: wall and CPU time,
the peak resident memory of the largest process (``ru_maxrss`` of the child's children, the pool
workers included), the split rounds run (the search's "iterations": each round re-searches the
cells still without a plan on a finer start-set split), needed / failing cells, c_n, and the
sliding set's share of the reference box R when certified (``bench.plan_levers.swept_fraction``).
There is no peer that certifies k-step plans; this is a scaling table, not a comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from bench.bench_pipeline import SHIELDKIT, dump_toml
from bench.common import write_result
from bench.plan_levers import swept_fraction

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = {"default": ROOT / "configs" / "cartpole.toml", "wide": ROOT / "configs" / "cartpole_wide.toml"}
# runs the command and prints the peak RSS (kB) of its largest descendant that was waited for
_PEAK = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
         "print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r.returncode)")


def one(config: Path, cells: int, timeout: float) -> dict:
    """One ``shieldkit synthesize`` at ``cells``⁴ plan cells (continuous certificate off)."""
    cfg = tomllib.loads(config.read_text())
    cert = cfg.setdefault("certify", {})
    cert["plan_cells"] = [int(cells)] * 4
    cert["continuous"] = False
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "config.toml").write_text(dump_toml(cfg) + "\n")
        cmd = [sys.executable, "-c", _PEAK, str(SHIELDKIT), "synthesize", "--config", str(tmp / "config.toml"),
               "--out", str(tmp / "art")]
        t, load = time.perf_counter(), os.getloadavg()
        c0 = os.times()
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
        c1 = os.times()
        wall = time.perf_counter() - t
        text = out.stdout + out.stderr
        peak = [int(w.split()[1]) for w in text.splitlines() if w.startswith("PEAK_RSS_KB")]
        row = {"config": config.name, "plan_cells": [int(cells)] * 4, "n_cells": int(cells) ** 4,
               "returncode": out.returncode, "wall_s": wall,
               "cpu_s": (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system),
               "peak_rss_mb": peak[0] / 1024 if peak else None, "load_avg_before": load,
               "split_rounds": sum('"n_left"' in w for w in text.splitlines())}
        f = tmp / "art" / "stages" / "certify.json"
        if f.exists():
            meta = json.loads(f.read_text())["meta"]
            row.update({"c_n": meta["c_n"], "c_0": meta["c_0"], "n_needed": meta["n_inside"],
                        "n_failing": meta["n_failing"], "plan_certificate_s": meta["time_s"],
                        "x_shift_max": meta.get("x_shift_max")})
            P = np.load(tmp / "art" / "stages" / "certify.npz", allow_pickle=False)["P"]
            row["fraction_of_R"] = (swept_fraction(P, meta["c_n"], meta["x_shift_max"]) if meta["c_n"] > 0
                                    else 0.0)
        else:
            row["output_tail"] = text.strip().splitlines()[-15:]
    return row


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="16,20,24", help="plan cells per dimension, comma separated")
    ap.add_argument("--configs", default="default,wide", help=f"comma separated, of {sorted(CONFIGS)}")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per synthesize")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    names = args.configs.split(",")
    bad = [n for n in names if n not in CONFIGS]
    if bad:
        raise SystemExit(f"--configs: unknown {bad}; choose from {sorted(CONFIGS)}")
    rows = []
    for name in names:
        for n in sizes:
            r = one(CONFIGS[name], n, args.timeout)
            rows.append(r)
            print(f"  {name} {n}^4: rc {r['returncode']}, wall {r['wall_s']:.0f} s, peak {r['peak_rss_mb']} MB, "
                  f"rounds {r['split_rounds']}, needed {r.get('n_needed')}, failing {r.get('n_failing')}, "
                  f"share {r.get('fraction_of_R')}", flush=True)
    print(write_result("plan_grid", {"rows": rows}))
    return {"rows": rows}


if __name__ == "__main__":
    main()

"""Run every benchmark in ``bench/`` one after another (``make bench``).

Run: ``.venv/bin/python -m bench.run_all [NAME ...] [--quick | --full]``.

Each benchmark runs exactly as its own ``python -m bench.<name>`` (its peer side by side in
the same run, its JSON in ``bench/results/``), in a child process: memory, torch thread
settings and Ray sessions do not leak from one into the next, and one failing benchmark
does not hide the others.

Budgets (wall times measured on the 2-core machine, see the README):

* default (``make bench``): each benchmark with the arguments in :data:`STANDARD` — the whole
  run fits in about an hour on 2 idle cores (P1 with 2 trials per side, P6 with ours on 5 seeds
  and each SB3 peer on 3 seeds at their full budgets, two seeds at a time);
* ``--full``: every benchmark with its own defaults (P1 3 trials, P6 5 peer seeds, PPO 5
  seeds x 250 episodes: several hours);
* ``--quick``: ``--quick`` to every benchmark (smoke run, ``*_quick.json``; a few minutes each).

The runner writes ``bench/results/run_all.json`` (``run_all_quick.json``): return code, wall
seconds, CPU seconds of the benchmark and its children, and the load, per benchmark.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time
from pathlib import Path

#: in run order: the cheap ones first, P6 (the longest) last
BENCHMARKS = ("bench_fuzzy", "bench_lmi", "bench_shield", "bench_certify", "bench_plans", "bench_pipeline",
              "bench_train", "bench_ppo", "bench_p6")

#: the default run's arguments (``--full`` drops them: each benchmark's own, longer defaults)
STANDARD = {
    "bench_plans": ["--skip-full"],  # the full default plan certificate is bench_pipeline's p5b
    "bench_train": ["--repeats", "2"],
    "bench_ppo": ["--seeds", "42", "123", "--episodes", "150", "--sb3", "--sb3-steps", "50000"],
    "bench_p6": ["--peer-seeds", "42", "123", "456", "--workers", "2"],
}


def _takes_quick(name: str) -> bool:
    """Whether the benchmark's command line has ``--quick`` (read from its source: running
    ``--help`` would run a benchmark without a parser)."""
    src = Path(__file__).with_name(f"{name}.py")
    return src.is_file() and '"--quick"' in src.read_text()


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def command(name: str, quick: bool, full: bool) -> list[str]:
    """The child command of one benchmark under the chosen budget."""
    cmd = [sys.executable, "-m", f"bench.{name}"]
    if quick:
        return cmd + (["--quick"] if _takes_quick(name) else [])
    return cmd + ([] if full else STANDARD.get(name, []))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    quick, full = "--quick" in argv, "--full" in argv
    if quick and full:
        print("--quick and --full: choose one", file=sys.stderr)
        return 2
    names = [a for a in argv if not a.startswith("--")] or [
        n for n in BENCHMARKS if os.path.exists(os.path.join(os.path.dirname(__file__), f"{n}.py"))]
    unknown = [n for n in names if not Path(__file__).with_name(f"{n}.py").is_file()]
    if unknown:
        print(f"unknown benchmark(s): {', '.join(unknown)}; choose from {', '.join(BENCHMARKS)}", file=sys.stderr)
        return 2
    rows, failed = {}, []
    t_all = time.perf_counter()
    for name in names:
        cmd = command(name, quick, full)
        print(f"== {name}: {' '.join(cmd[2:])}", flush=True)
        load0, c0, t0 = os.getloadavg(), _cpu_children(), time.perf_counter()
        rc = subprocess.run(cmd, check=False).returncode
        dt, cpu = time.perf_counter() - t0, _cpu_children() - c0
        rows[name] = {"returncode": rc, "seconds": dt, "cpu_s": cpu, "args": cmd[3:], "load_avg_start": load0,
                      "load_avg_end": os.getloadavg()}
        if rc != 0:
            failed.append(name)
            print(f"!! {name} failed with exit code {rc}", flush=True)
        print(f"== {name} done in {dt:.1f} s ({cpu:.1f} CPU-s)", flush=True)
    from bench.common import write_result

    budget = "quick" if quick else ("full" if full else "standard")
    write_result("run_all_quick" if quick else "run_all",
                 {"budget": budget, "benchmarks": rows, "failed": failed,
                  "seconds_total": time.perf_counter() - t_all, "load_avg_end": os.getloadavg()})
    if failed:
        print("failed:", ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

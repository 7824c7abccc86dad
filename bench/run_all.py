"""Run every benchmark in ``bench/`` one after another (``make bench``).

Run: ``.venv/bin/python -m bench.run_all [NAME ...] [--quick]``.

Each benchmark runs exactly as its own ``python -m bench.<name>`` (its peer side by side in
the same run, its JSON in ``bench/results/``), in a child process: memory, torch thread
settings and Ray sessions do not leak from one into the next, and one failing benchmark
does not hide the others. ``--quick`` passes ``--quick`` to the benchmarks that take it
(smoke run; they write ``*_quick.json``). The runner writes ``bench/results/run_all.json``
(return code and seconds per benchmark).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

#: in run order: the cheap ones first, P6 (the longest) last but one
BENCHMARKS = ("bench_fuzzy", "bench_lmi", "bench_shield", "bench_certify", "bench_plans", "bench_pipeline",
              "bench_train", "bench_ppo", "bench_p6")


def _takes_quick(name: str) -> bool:
    out = subprocess.run([sys.executable, "-m", f"bench.{name}", "--help"], capture_output=True, text=True,
                         check=False)
    return out.returncode == 0 and "--quick" in out.stdout


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    quick = "--quick" in argv
    names = [a for a in argv if a != "--quick"] or [
        n for n in BENCHMARKS if os.path.exists(os.path.join(os.path.dirname(__file__), f"{n}.py"))]
    rows, failed = {}, []
    for name in names:
        cmd = [sys.executable, "-m", f"bench.{name}"] + (["--quick"] if quick and _takes_quick(name) else [])
        print(f"== {name}: {' '.join(cmd[2:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, check=False).returncode
        dt = time.perf_counter() - t0
        rows[name] = {"returncode": rc, "seconds": dt, "quick": "--quick" in cmd}
        if rc != 0:
            failed.append(name)
            print(f"!! {name} failed with exit code {rc}", flush=True)
        print(f"== {name} done in {dt:.1f} s", flush=True)
    from bench.common import write_result

    write_result("run_all_quick" if quick else "run_all", {"benchmarks": rows, "failed": failed,
                                                            "load_avg_end": os.getloadavg()})
    if failed:
        print("failed:", ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""Run every benchmark in ``bench/`` one after another (``make bench``).

Each benchmark runs its peer side by side in the same process and writes
``bench/results/<name>.json``; this runner only sequences them and reports
which ones failed, so one broken benchmark does not hide the others.
"""

from __future__ import annotations

import importlib
import sys
import time

BENCHMARKS = ("bench_fuzzy", "bench_lmi", "bench_certify", "bench_plans", "bench_shield")


def main(names: list[str] | None = None) -> int:
    failed = []
    for name in names or BENCHMARKS:
        t0 = time.perf_counter()
        print(f"== {name}", flush=True)
        try:
            mod = importlib.import_module(f"bench.{name}")
            mod.main()
        except Exception as exc:  # report and go on: the other benchmarks still run
            failed.append(name)
            print(f"!! {name} failed: {exc!r}", flush=True)
        print(f"== {name} done in {time.perf_counter() - t0:.1f} s", flush=True)
    if failed:
        print("failed:", ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or None))

"""bench.run_all: the budgets' command lines (nothing is run or timed here)."""

import sys

from bench import run_all


def test_every_benchmark_takes_quick_and_standard_names_exist():
    for name in run_all.BENCHMARKS:
        assert run_all._takes_quick(name), name
    assert set(run_all.STANDARD) <= set(run_all.BENCHMARKS)


def test_commands_per_budget():
    q = run_all.command("bench_p6", quick=True, full=False)
    assert q[:3] == [sys.executable, "-m", "bench.bench_p6"] and q[3:] == ["--quick"]
    assert run_all.command("bench_p6", quick=False, full=True)[3:] == []
    assert run_all.command("bench_p6", quick=False, full=False)[3:] == run_all.STANDARD["bench_p6"]
    assert run_all.command("bench_fuzzy", quick=False, full=False)[3:] == []


def test_bad_invocations_are_refused(capsys):
    assert run_all.main(["--quick", "--full"]) == 2
    assert run_all.main(["bench_nonexistent"]) == 2
    assert "unknown benchmark" in capsys.readouterr().err

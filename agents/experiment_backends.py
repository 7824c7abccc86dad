"""Where the experiment's runs execute, and how their progress is shown (DESIGN §11).

``local_pool`` (a spawn process pool) and ``ray_tasks`` (plain Ray tasks, local
``ray.init(num_cpus=workers)`` or an existing cluster) both yield ``(spec, result or
exception)`` as runs finish, and ``(None, None)`` ticks in between for the display.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from shieldkit.synthesis.errors import ConfigError

__all__ = ["local_pool", "ray_tasks", "Display"]


def _episodes_logged(run_dir: Path) -> int:
    try:
        with open(run_dir / "metrics.jsonl", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def _init_worker() -> None:
    # one BLAS/torch thread per worker: the workers are the parallelism
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a hard dependency
        pass


def _call(task_fn: Callable, spec: dict, root: str, artifact: str | None) -> dict:
    _init_worker()
    return task_fn(spec, root, artifact)


def local_pool(task_fn, jobs, root, artifact, workers):
    """Yield (spec, result | exception) as runs finish on a spawn process pool."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: a fresh interpreter per worker; torch's thread pools do not survive fork
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
    try:
        futs = {pool.submit(_call, task_fn, s.to_dict(), str(root), artifact): s for s in jobs}
        while futs:
            done, _ = wait(futs, timeout=0.5, return_when=FIRST_COMPLETED)
            for f in done:
                spec = futs.pop(f)
                exc = f.exception()
                yield spec, exc if exc is not None else f.result()
            if not done:
                yield None, None  # a tick for the progress display
    finally:  # interrupted: the running runs finish (task.json written), the queued ones are dropped
        pool.shutdown(wait=True, cancel_futures=True)


def ray_tasks(task_fn, jobs, root, artifact, workers, address):
    """Yield (spec, result | exception) as Ray tasks finish (Ray's own scheduling)."""
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("--backend ray needs the optional extra: pip install 'shieldkit[ray]'") from exc
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=1, max_retries=0)(_call)
    refs = {remote.remote(task_fn, s.to_dict(), str(root), artifact): s for s in jobs}
    try:
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
            for r in done:
                spec = refs.pop(r)
                try:
                    yield spec, ray.get(r)
                except Exception as exc:  # noqa: BLE001 - reported per run, never lost
                    yield spec, getattr(exc, "cause", None) or exc
            if not done:
                yield None, None
    finally:
        if started:
            ray.shutdown()


class Display:
    """Overall bar + one bar per running run (rich); silent when ``enabled`` is False."""

    def __init__(self, enabled, console, profile, total, done):
        self.enabled, self.bars, self.gone = enabled, {}, set()
        if not enabled:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.prog = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), TimeRemainingColumn(), console=console)
        self.overall = self.prog.add_task(f"[bold]experiment {profile.name}: runs", total=total,
                                          completed=done)

    def __enter__(self):
        if self.enabled:
            self.prog.__enter__()
        return self

    def __exit__(self, *exc):
        if self.enabled:
            self.prog.__exit__(*exc)

    def finished(self, spec, failed: bool) -> None:
        self.gone.add(spec.run_id)
        if not self.enabled:
            return
        self.prog.advance(self.overall)
        bar = self.bars.pop(spec.run_id, None)
        if bar is not None:
            self.prog.remove_task(bar)
        if failed:
            self.prog.console.print(f"[red]run {spec.run_id} failed[/]")

    def poll(self, root: Path, pending: list) -> None:
        if not self.enabled:
            return
        for s in pending:
            if s.run_id in self.gone:
                continue
            n = _episodes_logged(root / "runs" / s.run_id)
            if n and s.run_id not in self.bars:
                self.bars[s.run_id] = self.prog.add_task(f"  {s.run_id}", total=s.episodes)
            if s.run_id in self.bars:
                self.prog.update(self.bars[s.run_id], completed=min(n, s.episodes))

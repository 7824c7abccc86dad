"""Execution backends for chunked certification work: in-process, process pool, Ray.

``map_chunks(fn, ctx, chunks, backend=..., n_workers=...)`` returns
``[fn(ctx, chunk) for chunk in chunks]`` in order, whatever the backend, so the
results are identical across backends (every chunk is computed by the same pure
numpy function; only the place it runs changes).

* ``"local"``: ``concurrent.futures.ProcessPoolExecutor`` (fork context on Linux) with the
  context shipped once per worker through the pool initializer; ``n_workers=1``
  runs in-process without a pool.
* ``"ray"``: plain ``ray.remote`` tasks, the context stored once with ``ray.put``.
  Ray is imported lazily; ``ray_address`` connects to an existing cluster, else
  a local instance is started (and shut down again if we started it).

``fn`` must be a module-level function (picklable) for the pool and Ray.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor

from shieldkit.synthesis.errors import ConfigError

BACKENDS = ("local", "ray")
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

_WORKER_CTX = None
# fork starts a worker in milliseconds where spawn re-imports numpy, casadi and scipy
# (about a second each, as long as the work itself at 10^6 cells); spawn elsewhere
_START_METHOD = "fork" if "fork" in mp.get_all_start_methods() else "spawn"


def _init_worker(ctx):
    global _WORKER_CTX
    _WORKER_CTX = ctx
    # a forked worker inherits the parent's BLAS thread pool: cap it so that
    # n_workers processes do not oversubscribe the cores
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # pragma: no cover - threadpoolctl ships with scikit-learn
        pass


def _run_in_worker(fn, chunk):
    return fn(_WORKER_CTX, chunk)


def map_chunks(fn, ctx, chunks, backend: str = "local", n_workers: int = 2, ray_address: str | None = None):
    chunks = list(chunks)
    if backend not in BACKENDS:
        raise ConfigError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if not isinstance(n_workers, int) or n_workers < 1:
        raise ConfigError(f"n_workers: must be a positive integer, got {n_workers!r}")
    if backend == "local":
        if n_workers == 1 or len(chunks) <= 1:
            return [fn(ctx, c) for c in chunks]
        # one BLAS thread per worker: the chunks are many small matmuls, and n_workers
        # processes x BLAS threads would oversubscribe the cores
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        os.environ.update({k: "1" for k in _THREAD_VARS})
        try:
            with ProcessPoolExecutor(
                max_workers=n_workers, mp_context=mp.get_context(_START_METHOD), initializer=_init_worker, initargs=(ctx,)
            ) as ex:
                return list(ex.map(_run_in_worker, [fn] * len(chunks), chunks))
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ConfigError(
            "backend='ray' needs the optional dependency ray: pip install 'shieldkit[ray]'"
        ) from exc
    started = False
    if not ray.is_initialized():
        if ray_address:
            ray.init(address=ray_address)
        else:
            ray.init(num_cpus=n_workers, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(fn)
        ctx_ref = ray.put(ctx)
        return ray.get([remote.remote(ctx_ref, c) for c in chunks])
    finally:
        if started:
            ray.shutdown()

"""Running many independent filter runs: in this process, in local processes, or on Ray.

Monte Carlo evaluation and parameter sweeps are embarrassingly parallel: every task is one
seeded, deterministic run. This module maps a picklable function over tasks and returns the
results *in task order*, whatever the executor, so that a sweep on a Ray cluster and the same
sweep run sequentially give identical tables.

Executors:

* ``"sequential"`` — this process (debugging, tests, one core);
* ``"process"`` — ``concurrent.futures.ProcessPoolExecutor`` with ``workers`` *spawned*
  processes (a script calling it needs the usual ``if __name__ == "__main__":`` guard, as on
  macOS and Windows and with Python ≥ 3.14's default everywhere);
* ``"ray"`` — a Ray cluster: ``ray_address="auto"`` (or None) starts a local Ray for this call and
  shuts it down afterwards; any other address connects to an existing cluster (which must have
  lineslam installed in its Python environment). Ray is an optional extra, imported lazily.

Every worker runs BLAS single-threaded (``OPENBLAS_NUM_THREADS=1`` …): EKF updates are small
products where extra BLAS threads only cost time, and a fixed thread count keeps floating-point
summation order, hence results, identical across executors.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

from lineslam.errors import ConfigError, require

T = TypeVar("T")
R = TypeVar("R")

ExecutorKind = Literal["sequential", "process", "ray"]

BLAS_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class ExecutorSpec:
    """Where tasks run. ``workers`` None: one per CPU (process) or the cluster's (Ray)."""

    kind: ExecutorKind = "process"
    workers: int | None = None
    ray_address: str | None = None  # "auto"/None: a local Ray started for the call
    chunk_size: int = 1  # tasks per Ray task / process submission (amortizes overhead)

    def describe(self) -> str:
        if self.kind == "ray":
            where = "local Ray" if self.ray_address in (None, "auto", "local") else "Ray"
            return f"{where} {self.ray_address or 'auto'}"
        if self.kind == "process":
            return f"{self.workers or os.cpu_count()} local processes"
        return "sequential"


def _limit_blas() -> None:
    for key, value in BLAS_ENV.items():
        os.environ.setdefault(key, value)


def _run_chunk(fn: Callable[[T], R], chunk: Sequence[T]) -> list[R]:
    return [fn(item) for item in chunk]


def _chunks(items: Sequence[T], size: int) -> list[Sequence[T]]:
    size = max(1, size)
    return [items[i : i + size] for i in range(0, len(items), size)]


def map_tasks(
    fn: Callable[[T], R],
    items: Sequence[T],
    spec: ExecutorSpec | None = None,
    on_done: Callable[[int], None] | None = None,
) -> list[R]:
    """``[fn(item) for item in items]`` on the chosen executor, in the order of ``items``.

    ``fn`` must be a module-level function (picklable) for the process and Ray executors.
    ``on_done(n)`` is called with the number of tasks finished so far (progress bars).
    """
    spec = spec or ExecutorSpec()
    items = list(items)
    if spec.workers is not None and spec.workers < 1:
        raise ConfigError(f"workers must be ≥ 1, got {spec.workers}")
    if spec.kind == "sequential" or not items:
        out: list[R] = []
        for item in items:
            out.append(fn(item))
            if on_done is not None:
                on_done(len(out))
        return out
    if spec.kind == "process":
        return _map_processes(fn, items, spec, on_done)
    if spec.kind == "ray":
        return _map_ray(fn, items, spec, on_done)
    raise ConfigError(f"unknown executor {spec.kind!r}: expected sequential, process or ray")


def _map_processes(
    fn: Callable[[T], R],
    items: list[T],
    spec: ExecutorSpec,
    on_done: Callable[[int], None] | None,
) -> list[R]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # Spawned, not forked: a forked worker inherits this process's already started BLAS
    # thread pool, and N workers × M BLAS threads on N cores made runs ~10× slower. A spawned
    # worker imports numpy afresh, after the single-thread setting it inherits from here.
    _limit_blas()
    context = multiprocessing.get_context("spawn")
    chunks = _chunks(items, spec.chunk_size)
    results: list[list[R] | None] = [None] * len(chunks)
    done = 0
    with ProcessPoolExecutor(max_workers=spec.workers, mp_context=context) as pool:
        futures = {pool.submit(_run_chunk, fn, chunk): i for i, chunk in enumerate(chunks)}
        for future in as_completed(futures):
            i = futures[future]
            results[i] = future.result()
            done += len(chunks[i])
            if on_done is not None:
                on_done(done)
    return [r for chunk in results if chunk is not None for r in chunk]


def _ray_is_local(address: str | None) -> bool:
    return address in (None, "", "auto", "local")


def _map_ray(
    fn: Callable[[T], R],
    items: list[T],
    spec: ExecutorSpec,
    on_done: Callable[[int], None] | None,
) -> list[R]:
    ray: Any = require("ray", "ray")
    started_here = False
    if not ray.is_initialized():
        runtime_env = {"env_vars": dict(BLAS_ENV)}
        if _ray_is_local(spec.ray_address):
            ray.init(
                num_cpus=spec.workers or os.cpu_count() or 1,
                include_dashboard=False,
                log_to_driver=False,
                runtime_env=runtime_env,
            )
        else:
            try:
                ray.init(address=spec.ray_address, runtime_env=runtime_env, log_to_driver=False)
            except ConnectionError as err:
                raise ConfigError(f"cannot connect to Ray at {spec.ray_address}: {err}") from err
        started_here = True
    try:
        remote_chunk = ray.remote(num_cpus=1)(_run_chunk)
        fn_ref = ray.put(fn)
        chunks = _chunks(items, spec.chunk_size)
        refs = [remote_chunk.remote(fn_ref, chunk) for chunk in chunks]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[list[R] | None] = [None] * len(chunks)
        pending = list(refs)
        done = 0
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                i = index[ref]
                results[i] = ray.get(ref)
                done += len(chunks[i])
                if on_done is not None:
                    on_done(done)
        return [r for chunk in results if chunk is not None for r in chunk]
    finally:
        if started_here:
            ray.shutdown()

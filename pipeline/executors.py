"""Executors run independent tasks and yield results as they finish; they know nothing of stages.

``LocalExecutor`` runs tasks one after another in this process. ``DaskExecutor`` runs them on a
LocalCluster of processes (one per core by default) or on an existing cluster started with
``dask scheduler`` / ``dask worker``. Tasks receive small arguments and return small records: the
big arrays go to files under the output folder, never through the scheduler.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

# single-threaded kernels per worker process: parallelism comes from the workers
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


@dataclass
class TaskDied:
    """A task whose worker died more often than the scheduler allows (Dask's KilledWorker)."""

    reason: str


class LocalExecutor:
    n_workers = 1
    dashboard = None

    def map_unordered(self, fn: Callable, items: Iterable, *args, key: Callable = str) -> Iterator[tuple[Any, Any]]:
        for item in items:
            yield item, fn(item, *args)

    def close(self) -> None:
        pass


class DaskExecutor:
    """Dask distributed; ``scheduler`` is an address (tcp://host:port) or None for a LocalCluster."""

    def __init__(self, n_workers: int | None = None, scheduler: str | None = None, window_per_worker: int = 4):
        from distributed import Client, LocalCluster

        self.cluster = None
        if scheduler:
            self.client = Client(scheduler, timeout="30s")
        else:
            for name in _THREAD_ENV:
                os.environ.setdefault(name, "1")
            self.cluster = LocalCluster(n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1,
                                        processes=True, dashboard_address=":0", silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
        # before any task: heavy imports in each worker's main thread (see _preload_plugin)
        self.client.register_plugin(_preload_plugin(), name="lato-preload")
        self.n_workers = max(1, len(self.client.scheduler_info().get("workers", {})))
        self.dashboard = self.client.dashboard_link
        self.window = window_per_worker

    def map_unordered(self, fn: Callable, items: Iterable, *args, key: Callable = str) -> Iterator[tuple[Any, Any]]:
        """Submit with a bounded window (the scheduler never holds a million futures) and yield as done.

        ``key(item)`` names each task, so a task resubmitted after a crash is the same task.
        """
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        pending = iter(items)
        futures: dict = {}
        done = as_completed()

        def submit_next() -> bool:
            item = next(pending, _END)
            if item is _END:
                return False
            fut = self.client.submit(fn, item, *args, key=f"{fn.__name__}-{key(item)}", pure=False, retries=0)
            futures[fut.key] = item
            done.add(fut)
            return True

        for _ in range(self.window * max(self.n_workers, 1)):
            if not submit_next():
                break
        for fut in done:
            item = futures.pop(fut.key)
            try:
                result = fut.result()
            except KilledWorker as err:
                result = TaskDied(f"worker process died while processing it, {_allowed_failures()} times in a row ({type(err).__name__})")
            fut.release()
            submit_next()
            yield item, result

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _preload_plugin():
    """A WorkerPlugin that runs ``pipeline.normalize.preload`` in the worker process's main thread.

    Tasks run in the worker's executor thread, and whichever thread first imports pymeshlab owns
    the Qt objects its plugin loader creates (Qt's per-thread data, QThreadData). When the worker
    closes, that thread exits and Qt frees its QThreadData; at process exit pymeshlab's static
    PluginManager destructor then decrements the freed block's refcount (a use-after-free that
    corrupts glibc's free lists: "malloc_consolidate(): unaligned fastbin chunk detected", SIGABRT).
    Plugin setup runs on the worker's event loop, in the main thread, which lives until exit; the
    tasks' own ``preload()`` is then a no-op. Also applies to workers that join or restart later.
    """
    from distributed import WorkerPlugin

    class Preload(WorkerPlugin):
        name = "lato-preload"

        def setup(self, worker) -> None:
            from pipeline.normalize import preload

            preload()

    return Preload()


def _allowed_failures() -> int:
    import dask

    return int(dask.config.get("distributed.scheduler.allowed-failures", 3)) + 1


_END = object()


def make_executor(workers: int | None, scheduler: str | None):
    """--workers 0 runs in this process; otherwise Dask (LocalCluster or --scheduler)."""
    if scheduler is None and workers == 0:
        return LocalExecutor()
    return DaskExecutor(n_workers=workers, scheduler=scheduler)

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


_STOP: dict[str, int | None] = {"status": None}


def request_stop(status: int) -> None:
    """Ask every running map to stop at its next task boundary and exit with ``status`` (a SIGTERM
    handler's request: the exception it raises can be swallowed by code it interrupts, this cannot)."""
    _STOP["status"] = status


def stop_requested() -> int | None:
    """The exit status a stop was requested with, or None."""
    return _STOP["status"]


def check_stop() -> None:
    """Raise SystemExit when a stop was requested (``request_stop``)."""
    if _STOP["status"] is not None:
        raise SystemExit(_STOP["status"])


class LocalExecutor:
    n_workers = 1
    dashboard = None

    def map_unordered(self, fn: Callable, items: Iterable, *args, key: Callable = str) -> Iterator[tuple[Any, Any]]:
        for item in items:
            check_stop()
            result = fn(item, *args)
            check_stop()
            yield item, result

    def map_dynamic(self, fn: Callable, next_item: Callable[[], Any], *args,
                    key: Callable = str) -> Iterator[tuple[Any, Any]]:
        """Like ``map_unordered`` over items that appear while results arrive: ``next_item()``
        returns the next item or None (nothing to submit now); it is asked again after each result."""
        while (item := next_item()) is not None:
            check_stop()
            result = fn(item, *args)
            check_stop()
            yield item, result

    def close(self) -> None:
        pass


DASHBOARD_ENV = "LATO_DASHBOARD_ADDRESS"


def dashboard_address() -> str:
    """Where a LocalCluster's dashboard listens: loopback on a free port, unless ``LATO_DASHBOARD_ADDRESS``
    names another address (``:8787`` serves every interface, on purpose)."""
    return os.environ.get(DASHBOARD_ENV) or "127.0.0.1:0"


class DaskExecutor:
    """Dask distributed; ``scheduler`` is an address (tcp://host:port) or None for a LocalCluster (its
    scheduler and workers on loopback, its dashboard at :func:`dashboard_address`).

    ``worker_setup`` (a picklable module-level function) runs once in each worker's main thread
    before any task, also on workers that join or restart later (see ``_setup_plugin``).
    """

    def __init__(self, n_workers: int | None = None, scheduler: str | None = None, window_per_worker: int = 4,
                 worker_setup: Callable[[], None] | None = None):
        from distributed import Client, LocalCluster

        self.cluster = self._quiet = None
        if scheduler:
            self.client = Client(scheduler, timeout="30s")
        else:
            for name in _THREAD_ENV:
                os.environ.setdefault(name, "1")
            self._quiet = quiet_monitoring()
            self._quiet.__enter__()
            try:
                self.cluster = LocalCluster(n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1,
                                            processes=True, host="127.0.0.1", dashboard_address=dashboard_address(),
                                            silence_logs=logging.ERROR)
                self.client = Client(self.cluster)
            except BaseException:
                if self.cluster is not None:
                    self.cluster.close()
                self._quiet.__exit__(None, None, None)
                raise
        if worker_setup is not None or self.cluster is not None:
            self._register(_setup_plugin(worker_setup, local=self.cluster is not None))
        self.n_workers = max(1, len(self.client.scheduler_info().get("workers", {})))
        self.dashboard = self.client.dashboard_link
        self.window = window_per_worker

    def _register(self, plugin, tries: int = 5) -> None:
        """Register the worker-setup plugin. The scheduler keeps it and runs it on every worker that
        joins, but its broadcast to the workers already there fails when one of them dies meanwhile
        (a preempted worker in its first seconds): the broadcast is then tried again once the
        scheduler has let the dead worker go; a worker that comes back gets the plugin on joining."""
        import time

        from distributed.comm.core import CommClosedError

        for attempt in range(tries):
            try:
                self.client.register_plugin(plugin, name="lato-worker-setup")
                return
            except (CommClosedError, OSError) as err:  # a worker lost during the broadcast
                if attempt == tries - 1:
                    raise RuntimeError(f"cannot set up the Dask workers: {type(err).__name__}: {err}") from None
                time.sleep(1.0 * (attempt + 1))

    def map_unordered(self, fn: Callable, items: Iterable, *args, key: Callable = str) -> Iterator[tuple[Any, Any]]:
        """Submit with a bounded window (the scheduler never holds a million futures) and yield as done.

        ``key(item)`` names each task, so a task resubmitted after a crash is the same task.
        """
        from distributed import as_completed

        pending = iter(items)
        futures: dict = {}
        done = as_completed()

        def submit_next() -> bool:
            item = next(pending, _END)
            if item is _END:
                return False
            fut = self._submit(fn, item, args, key)
            futures[fut.key] = item
            done.add(fut)
            return True

        for _ in range(self.window * max(self.n_workers, 1)):
            if not submit_next():
                break
        for fut in done:
            item, result = futures.pop(fut.key), _outcome(fut)
            check_stop()
            submit_next()
            yield item, result

    def map_dynamic(self, fn: Callable, next_item: Callable[[], Any], *args,
                    key: Callable = str) -> Iterator[tuple[Any, Any]]:
        """``map_unordered`` over items that appear while results arrive: ``next_item()`` returns
        the next item or None (nothing now); it is asked again after the consumer saw each result,
        and the run ends when nothing is in flight and it returns None."""
        from distributed import as_completed

        futures: dict = {}
        done = as_completed()
        limit = self.window * max(self.n_workers, 1)

        def fill() -> None:
            while len(futures) < limit:
                item = next_item()
                if item is None:
                    return
                fut = self._submit(fn, item, args, key)
                futures[fut.key] = item
                done.add(fut)

        fill()
        while futures:
            fut = next(done)
            check_stop()
            yield futures.pop(fut.key), _outcome(fut)
            fill()

    def _submit(self, fn: Callable, item, args: tuple, key: Callable):
        """One task, named by ``key(item)`` (a task resubmitted after a crash is the same task)."""
        return self.client.submit(fn, item, *args, key=f"{fn.__name__}-{key(item)}", pure=False, retries=0)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        if self._quiet is not None:
            self._quiet.__exit__(None, None, None)
            self._quiet = None


# What Dask's background monitoring takes from a run at its default rates (a stack sampler every 10 ms
# in each worker for the dashboard's profile, an event-loop tick every 20 ms in every server, psutil
# polls of the system every 500 ms and of each worker's memory every 100 ms): about 15 % of one core
# on an idle 2-worker LocalCluster (bench/bench_guard.py prints it); the rates a LocalCluster of this
# project runs with instead.
QUIET_MONITORING = {"distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "500ms",
                    "distributed.admin.system-monitor.interval": "2s",
                    "distributed.worker.memory.monitor-interval": "500ms"}


def quiet_monitoring():
    """``dask.config.set`` of ``QUIET_MONITORING`` for the keys the user's Dask config (its YAML files
    and ``DASK_*`` variables) leaves unset: what the user sets wins."""
    import dask

    user, unset = dask.config.collect(), object()
    return dask.config.set({key: value for key, value in QUIET_MONITORING.items()
                            if dask.config.get(key, unset, config=user) is unset})


def _setup_plugin(setup: Callable[[], None] | None, local: bool = False):
    """A WorkerPlugin that calls ``setup()`` (when given) in the worker process's main thread; with
    ``local`` (a LocalCluster's workers, whose log is the driver's stderr) it also drops the worker's
    'Compute Failed' log of a task that raised and its log of a heartbeat that found the scheduler
    closing (``_DropComputeFailed``).

    Tasks run in the worker's executor thread. Setup code that must own thread-bound state should
    run here instead: for example whichever thread first imports pymeshlab owns the Qt objects its
    plugin loader creates (Qt's per-thread data, QThreadData); when a task thread exits, Qt frees
    that data and pymeshlab's static destructor at process exit then touches the freed block
    ("malloc_consolidate(): unaligned fastbin chunk detected", SIGABRT). Plugin setup runs on the
    worker's event loop, in the main thread, which lives until exit.
    """
    from distributed import WorkerPlugin

    class Setup(WorkerPlugin):
        name = "lato-worker-setup"

        def setup(self, worker) -> None:
            if local:
                log = logging.getLogger("distributed.worker")
                if not any(isinstance(f, _DropComputeFailed) for f in log.filters):
                    log.addFilter(_DropComputeFailed())
            if setup is not None:
                setup()

    return Setup()


class _DropComputeFailed(logging.Filter):
    """What a LocalCluster's worker would print on the driver's terminal that the driver says itself:

    - a task's exception reaches the driver, which reports it (one line for a store or a disk that
      failed, the traceback for anything else): the worker's multi-line 'Compute Failed' log of it;
    - a heartbeat that finds the scheduler gone, with its traceback: the driver owns that scheduler,
      so it is gone only when the driver closes the cluster (a worker beats once more while the
      scheduler closes) or has died itself."""

    _DROPPED = ("Compute Failed", "Failed to communicate with scheduler during heartbeat")

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self._DROPPED)


def _outcome(fut):
    """A finished future's result, or ``TaskDied`` when its worker died more often than the scheduler
    allows (Dask's KilledWorker); the future is released."""
    from distributed.scheduler import KilledWorker

    try:
        result = fut.result()
    except KilledWorker as err:
        result = TaskDied(f"worker process died while processing it, {_allowed_failures()} times in a row "
                          f"({type(err).__name__})")
    fut.release()
    return result


def _allowed_failures() -> int:
    import dask

    return int(dask.config.get("distributed.scheduler.allowed-failures", 3)) + 1


_END = object()


def make_executor(workers: int | None, scheduler: str | None, worker_setup: Callable[[], None] | None = None):
    """--workers 0 runs in this process; otherwise Dask (LocalCluster or --scheduler)."""
    if workers is not None and workers < 0:
        raise ValueError(f"workers must be >= 0 (got {workers}); a LocalCluster of {workers} workers never starts")
    if scheduler is None and workers == 0:
        return LocalExecutor()
    return DaskExecutor(n_workers=workers, scheduler=scheduler, worker_setup=worker_setup)

"""Shared helpers of the parallel and long-running jobs: progress bars, process pools and Dask
clients."""

from __future__ import annotations

import functools
import signal
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any

from .errors import ConfigurationError


def progress_bar(enabled: bool, total: int, *, unit: str, desc: str, initial: int = 0) -> Any:
    """A tqdm bar on stderr, or None when ``enabled`` is False."""
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit=unit, desc=desc, leave=False, file=sys.stderr)


def child_processes() -> set[int]:
    """The pids of this process's multiprocessing children (none when it is not loaded)."""
    mp = sys.modules.get("multiprocessing")
    return {c.pid for c in mp.active_children() if c.pid is not None} if mp is not None else set()


_CLUSTER_WORKERS: set[int] = set()
"""pids of the worker processes of the local Dask clusters open now: :func:`dask_client` ends
them itself (their nannies would restart a worker ended under them)."""


def stop_child_processes(before: set[int]) -> None:
    """Terminate the multiprocessing children whose pids are not in ``before`` (nor a local
    Dask cluster's workers) and wait for them (at most 5 s each)."""
    mp = sys.modules.get("multiprocessing")
    if mp is None:
        return
    skip = before | _CLUSTER_WORKERS
    started = [c for c in mp.active_children() if c.pid not in skip]
    for child in started:
        child.terminate()
    for child in started:
        child.join(timeout=5.0)


def _quiet_worker(initializer: Callable[..., None] | None, *initargs: Any) -> None:
    """Worker start: Ctrl-C is the parent's to handle (no traceback per worker), one BLAS
    thread (the workers are the parallelism), then the job's own initializer."""
    from ._threads import limit_blas_threads

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    limit_blas_threads()
    if initializer is not None:
        initializer(*initargs)


@contextmanager
def process_pool(
    workers: int, initializer: Callable[..., None] | None = None, initargs: tuple[Any, ...] = ()
) -> Iterator[ProcessPoolExecutor]:
    """A process pool of ``workers`` processes that ignore SIGINT. Left normally, it waits for
    its tasks; left by an exception (Ctrl-C, an error, a consumer that stopped), it cancels the
    queued tasks and ends its workers instead of running every task first."""
    before = child_processes()
    # a partial (picklable: a module-level function and its arguments), not initargs: the
    # executor's typed signature ties initargs to the initializer's own parameters
    start = functools.partial(_quiet_worker, initializer, *initargs)
    pool = ProcessPoolExecutor(max_workers=workers, initializer=start)
    try:
        yield pool
    except BaseException:
        stop_child_processes(before)  # the running tasks' results would be dropped anyway
        # quick now (the pool is broken): its manager thread ends before the interpreter exits
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


LOCAL_CLUSTER_CONFIG: dict[str, Any] = {
    # Dask's default environment for worker processes also sets MALLOC_TRIM_THRESHOLD_=65536,
    # which makes glibc hand freed memory back to the system at once: the solvers' many small
    # allocations then cost more CPU time per frame (docs/benchmarks.md, "Per-frame estimates
    # in parallel"). The BLAS limits are kept.
    "distributed.nanny.pre-spawn-environ": {
        "OMP_NUM_THREADS": 1,
        "MKL_NUM_THREADS": 1,
        "OPENBLAS_NUM_THREADS": 1,
    },
    # the statistical profiler samples every worker thread every 10 ms (for a dashboard the
    # local cluster does not serve)
    "distributed.worker.profile.enabled": False,
    # every process checks its event loop every 20 ms and its memory every 100 ms: wake-ups
    # that take the GIL from the estimating thread
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
}
if sys.platform.startswith("linux"):
    # forked workers start with this process's imports (numpy, torch, CasADi) instead of
    # importing them again: 1.5 s less start-up and 0.6 s less shut-down with 2 workers; each
    # worker then limits its own BLAS and torch threads (ctcr_est.frames). Spawned elsewhere
    # (macOS and Windows cannot fork safely).
    LOCAL_CLUSTER_CONFIG["distributed.worker.multiprocessing-method"] = "fork"
"""Dask settings of the ``LocalCluster`` that :func:`dask_client` starts (one BLAS thread per
worker, glibc's own trimming, no statistical profiler, forked workers on Linux)."""


@contextmanager
def dask_client(workers: int, scheduler: str) -> Iterator[Any]:
    """A Dask client: a ``LocalCluster`` of ``workers`` single-threaded processes with one BLAS
    thread each for ``scheduler="local"`` (settings :data:`LOCAL_CLUSTER_CONFIG`), else the
    scheduler at that address (its workers' settings are the cluster's); closed (with the
    cluster) on exit.

    Raises
    ------
    ConfigurationError
        The ``cluster`` extra is not installed.
    """
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as err:
        raise ConfigurationError(
            "the Dask backend needs the 'cluster' extra: pip install 'ctcr-est[cluster]'"
        ) from err
    cluster = None
    ours: set[int] = set()
    if scheduler == "local":
        import dask

        before = child_processes()
        with dask.config.set(LOCAL_CLUSTER_CONFIG):
            cluster = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
            )
        ours = child_processes() - before
        _CLUSTER_WORKERS.update(ours)
        client = Client(cluster)
        # as a pool's workers: Ctrl-C is this process's, one BLAS thread (forked workers keep
        # ours)
        client.run(_quiet_worker, None)
    else:
        client = Client(scheduler)
    try:
        yield client
    except BaseException:
        if cluster is not None:
            # Ctrl-C, an error, a consumer that stopped: the running tasks' results would be
            # dropped anyway, and a graceful close waits 4 s for busy workers
            with _quiet_shutdown():
                for nanny in cluster.workers.values():
                    nanny.close_gracefully(reason="ctcr-est: stopped")  # no restarts
                client.close()  # the scheduler forgets the tasks: none "lost" with the workers
                _CLUSTER_WORKERS.difference_update(ours)
                stop_child_processes(set())
                cluster.close()
        raise
    finally:
        _CLUSTER_WORKERS.difference_update(ours)
        client.close()
        if cluster is not None:
            cluster.close()


@contextmanager
def _quiet_shutdown() -> Iterator[None]:
    """While a local cluster is taken down on purpose: no Ctrl-C (a repeated one would cut the
    shutdown short and leave Dask's tasks to fail at exit) and none of Dask's messages about
    the workers and results it loses."""
    import logging
    import threading

    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    # Dask's loggers carry levels of their own (tornado.application, distributed.client, ...):
    # all logging is off for the second this takes, until the cluster's event loop has stopped
    disabled = logging.root.manager.disable
    logging.disable(logging.CRITICAL)
    try:
        yield
    finally:
        logging.disable(disabled)
        if main:
            signal.signal(signal.SIGINT, previous)

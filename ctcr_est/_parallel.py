"""Shared helpers of the parallel and long-running jobs: progress bars and Dask clients."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from .errors import ConfigurationError


def progress_bar(enabled: bool, total: int, *, unit: str, desc: str, initial: int = 0) -> Any:
    """A tqdm bar on stderr, or None when ``enabled`` is False."""
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit=unit, desc=desc, leave=False, file=sys.stderr)


@contextmanager
def dask_client(workers: int, scheduler: str) -> Iterator[Any]:
    """A Dask client: a ``LocalCluster`` of ``workers`` single-threaded processes for
    ``scheduler="local"``, else the scheduler at that address; closed (with the cluster) on
    exit.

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
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()

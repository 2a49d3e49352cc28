"""Synthetic datasets: (markers, configuration) -> force profile samples from the forward model.

On disk a dataset is a folder with ``manifest.json`` (the resolved scenario, the full robot,
versions, counts, every failed sample with its parameters and reason, and per shard its file,
sample range, counts and the sha256 of its bytes) and ``shards/*.npz``. Sample ``i`` depends only
on ``(scenario.seed, i)``, so the data are the same whatever the number of workers or the shard
size. Shards are written atomically as they finish; a killed run restarted with the same command
reuses the finished shards (after checking them).

:func:`load_dataset` checks the manifest's structure, every shard's sha256, the arrays' shapes
against the manifest (n rows, K markers, m tubes, N loads, 50 profile points) and that ``q``,
``loads``, ``f_body`` and ``f_world`` are finite (markers may hold NaN rows: hidden or missing
markers). A dataset written before the digests were recorded loads after the same checks with a
logged warning; :func:`seal_dataset` records them.

The package, one job per module (every name below is importable from here):

``samples``
    :class:`Dataset`, the arrays of a shard (:data:`FIELDS`, ``ShardLayout``).
``generation``
    :func:`generate_dataset`: sampling, worker processes or Dask, shards, resume.
``reading``
    :func:`load_dataset`, :func:`seal_dataset`: the manifest and shard integrity checks.
"""

from __future__ import annotations

from ..estimate import N_PROFILE
from .generation import generate_dataset
from .reading import load_dataset, seal_dataset
from .samples import FIELDS, FORMAT_VERSION, Dataset

__all__ = [
    "Dataset",
    "generate_dataset",
    "load_dataset",
    "seal_dataset",
    "N_PROFILE",
    "FORMAT_VERSION",
    "FIELDS",
]

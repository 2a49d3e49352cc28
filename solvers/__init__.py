"""Numerical solvers for ctcr-est: the forward models (shooting reference, collocation) and the
inverse problems. They depend only on the domain types of :mod:`ctcr_est`.

Expensive built objects are kept in bounded least-recently-used caches (:class:`LRUCache`), one
per kind of object; :func:`clear_caches` empties all of them at once:

=====================================  =========  ============================================
cache                                  entries    holds
=====================================  =========  ============================================
``solvers.collocation.MODEL_CACHE``    64         collocation models (CasADi functions and
                                                  the KINSOL/Newton rootfinder, ~1-5 MB each)
``solvers.inverse.PROBLEM_CACHE``      128        Ipopt NLPs, one per model and options (the
                                                  symbolic problem, two Ipopt instances, the
                                                  Laplace Jacobian, a few MB)
``solvers.inverse.RESPONSE_CACHE``     256        linear-response functions of the unloaded
                                                  robot (one CasADi function each, smaller)
=====================================  =========  ============================================

Beside these in-memory caches, the NLPs' derivative functions are compiled to C once and kept in
a disk cache (:mod:`solvers.compiled`: ``~/.cache/ctcr-est/casadi``, ``$CTCR_EST_COMPILE`` and
``$CTCR_EST_CACHE_DIR``), so that Ipopt evaluates them 4-6 times faster.

This module holds the cache helper itself (it imports only the standard library, so
``import solvers.shooting`` stays light): every solver module may import it, and it imports none
of them — a cache registers itself when it is made.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from collections.abc import Hashable
from typing import Generic, TypeVar

__all__ = ["LRUCache", "clear_caches", "baseline", "collocation", "compiled", "inverse",
           "shooting"]  # fmt: skip

V = TypeVar("V")

_REGISTRY: weakref.WeakSet[LRUCache] = weakref.WeakSet()


class LRUCache(Generic[V]):
    """A bounded mapping that forgets its least recently used entry beyond ``maxsize``.

    Thread-safe (one lock per cache). Every cache made registers itself, so that
    :func:`clear_caches` reaches it.

    Parameters
    ----------
    maxsize : int
        Most entries kept (>= 1). A plain attribute: lowering it takes effect at the next
        :meth:`put` (tests set a tiny one to watch eviction).
    name : str
        What it holds, for ``repr`` and the docs.
    """

    def __init__(self, maxsize: int, name: str = "") -> None:
        if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
            raise ValueError(f"LRUCache maxsize must be an int >= 1, got {maxsize!r}")
        self.maxsize = maxsize
        self.name = name
        self._data: OrderedDict[Hashable, V] = OrderedDict()
        self._lock = threading.Lock()
        _REGISTRY.add(self)

    def get(self, key: Hashable) -> V | None:
        """The entry of ``key`` (now the most recently used), or None."""
        with self._lock:
            value = self._data.get(key)
            if value is not None:
                self._data.move_to_end(key)
            return value

    def put(self, key: Hashable, value: V) -> None:
        """Store ``value`` under ``key`` as the most recently used; evict the oldest beyond
        ``maxsize``."""
        with self._lock:
            self._data[key] = value
            self._data.move_to_end(key)
            while len(self._data) > self.maxsize:
                self._data.popitem(last=False)

    def clear(self) -> None:
        """Forget every entry."""
        with self._lock:
            self._data.clear()

    def values(self) -> list[V]:
        """The entries, least recently used first (a snapshot; their use is not recorded)."""
        with self._lock:
            return list(self._data.values())

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, key: object) -> bool:
        return key in self._data

    def __repr__(self) -> str:
        return f"LRUCache({self.name!r}, {len(self)}/{self.maxsize})"


def clear_caches() -> None:
    """Forget every built model, NLP and response function of every solver cache.

    Later calls rebuild what they need (the same objects: results do not change).
    """
    for cache in list(_REGISTRY):
        cache.clear()

"""One BLAS thread while the library solves small problems.

numpy's and scipy's OpenBLAS start one thread per core and, after a call, keep those threads
spinning for a while in case another call follows. The hybrid refinement alternates small
numpy linear algebra (a 100 x 100 solve, eigendecompositions) with single-threaded CasADi/Ipopt
solves; the spinning threads then take the cores the solver needs: on 2 cores a hybrid estimate
took about twice as long with OpenBLAS's default threads as with one, and two worker processes
were slower together than one process alone, CasADi's own OpenBLAS (which Ipopt uses) running
two threads in each (``benchmarks/blas_threads.py``). :func:`one_blas_thread` limits numpy's,
scipy's and CasADi's BLAS to one thread for the duration of a call and restores the caller's
setting afterwards (threadpoolctl); :func:`limit_blas_threads` does it for the rest of a worker
process the library started.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")

_LOCK = threading.Lock()
_STATE: dict[str, Any] = {"depth": 0, "saved": [], "libraries": None}


def _load_casadi_blas() -> None:
    """Load CasADi's own OpenBLAS (Ipopt and MUMPS use it; CasADi loads it at the first
    solve) so that its threads can be limited like numpy's."""
    import ctypes
    from pathlib import Path

    import casadi

    for path in sorted(Path(casadi.__file__).parent.glob("libcasadi-tp-openblas*"),
                       key=lambda p: len(p.name)):  # fmt: skip
        try:
            ctypes.CDLL(str(path))
        except OSError:  # another platform's file name or a broken wheel: nothing to limit
            continue
        return


def _blas_libraries() -> list[Any]:
    """threadpoolctl's controllers of numpy's, scipy's and CasADi's OpenBLAS (found once;
    scipy's is loaded first, as a spawned worker may not have imported it yet)."""
    if _STATE["libraries"] is None:
        import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS)
        import threadpoolctl

        if hasattr(threadpoolctl, "register"):  # a threadpoolctl that takes custom libraries

            class CasadiOpenBLASController(threadpoolctl.OpenBLASController):
                filename_prefixes = ("libcasadi-tp-openblas",)

            threadpoolctl.register(CasadiOpenBLASController)
            _load_casadi_blas()
        controller = threadpoolctl.ThreadpoolController().select(user_api="blas")
        _STATE["libraries"] = list(controller.lib_controllers)
    return list(_STATE["libraries"])


def _set_threads(lib: Any, n: int) -> None:
    """Set a library's thread count from this thread (recent threadpoolctl lets only the
    thread that set an OpenBLAS limit first change it again; ``_LOCK`` serialises ours)."""
    clear = getattr(type(lib), "clear_controlling_thread", None)
    if clear is not None:
        clear(force=True)
    lib.set_num_threads(n)


@contextmanager
def single_blas_thread() -> Iterator[None]:
    """numpy's, scipy's and CasADi's BLAS on one thread inside the block; the thread counts
    they had are restored when the outermost such block is left (nested and concurrent blocks
    share one limit)."""
    with _LOCK:
        if _STATE["depth"] == 0:
            saved = [(lib, lib.num_threads) for lib in _blas_libraries()]
            for lib, n in saved:
                if n != 1:
                    _set_threads(lib, 1)
            _STATE["saved"] = saved
        _STATE["depth"] += 1
    try:
        yield
    finally:
        with _LOCK:
            _STATE["depth"] -= 1
            if _STATE["depth"] == 0:
                for lib, n in _STATE["saved"]:
                    if n != 1:
                        _set_threads(lib, n)
                _STATE["saved"] = []


def one_blas_thread(func: Callable[P, R]) -> Callable[P, R]:
    """Decorator: run ``func`` inside :func:`single_blas_thread`."""

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        with single_blas_thread():
            return func(*args, **kwargs)

    return wrapper


def limit_blas_threads() -> None:
    """numpy's, scipy's and CasADi's BLAS on one thread for the rest of this process (a worker
    process the library started: the workers are the parallelism)."""
    with _LOCK:
        for lib in _blas_libraries():
            _set_threads(lib, 1)

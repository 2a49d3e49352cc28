"""One BLAS thread while the library solves: in the hybrid's refinement (restored afterwards)
and for good in the worker processes it starts (pool and local Dask cluster)."""

from __future__ import annotations

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est import _threads
from ctcr_est._parallel import dask_client, process_pool


def _counts() -> dict[str, int]:
    """Thread count of each BLAS library the library limits, by file name."""
    return {lib.filepath.rsplit("/", 1)[-1]: lib.num_threads for lib in _threads._blas_libraries()}


@pytest.fixture
def two_blas_threads():
    """numpy's, scipy's and CasADi's BLAS at two threads. OpenBLAS caps its threads at the
    cores it found: on a one-core machine there is no second thread to limit, and the tests
    that need the real libraries are skipped (the limit-and-restore logic is tested on
    stand-ins below, everywhere)."""
    libs = _threads._blas_libraries()
    saved = [lib.num_threads for lib in libs]
    for lib in libs:
        _threads._set_threads(lib, 2)
    if any(lib.num_threads != 2 for lib in libs):
        for lib, n in zip(libs, saved):
            _threads._set_threads(lib, n)
        pytest.skip("a BLAS library here cannot run two threads")
    yield
    for lib, n in zip(libs, saved):
        _threads._set_threads(lib, n)


def test_numpy_scipy_and_casadi_blas_are_found():
    names = list(_counts())
    assert any("scipy_openblas" in n for n in names)
    assert any("casadi-tp-openblas" in n for n in names), names


class _StandIn:
    """A BLAS library controller with a thread count and nothing else."""

    def __init__(self, n: int) -> None:
        self.num_threads = n

    def set_num_threads(self, n: int) -> None:
        self.num_threads = n


def test_single_blas_thread_limits_inside_and_restores_after_nested_blocks(monkeypatch):
    libs = [_StandIn(4), _StandIn(2), _StandIn(1)]
    monkeypatch.setitem(_threads._STATE, "libraries", libs)
    with _threads.single_blas_thread():
        assert [lib.num_threads for lib in libs] == [1, 1, 1]
        with _threads.single_blas_thread():
            assert [lib.num_threads for lib in libs] == [1, 1, 1]
        assert [lib.num_threads for lib in libs] == [1, 1, 1]  # still inside the outer block
    assert [lib.num_threads for lib in libs] == [4, 2, 1]


def test_the_real_libraries_are_limited_and_restored(two_blas_threads):
    with _threads.single_blas_thread():
        assert set(_counts().values()) == {1}
    assert set(_counts().values()) == {2}


def test_the_hybrid_refinement_runs_on_one_blas_thread(two_blas_threads, monkeypatch):
    import ctcr_est.hybrid as hybrid_module

    seen: list[set[int]] = []
    real = hybrid_module.estimate_loads

    def recording(*args, **kwargs):
        seen.append(set(_counts().values()))
        return real(*args, **kwargs)

    monkeypatch.setattr(hybrid_module, "estimate_loads", recording)
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration((0.3, 0.9), (0.0, 0.0))
    s = robot.length(q) * np.arange(1, 13) / 12
    loads = ce.GaussianLoads((0.5,), (0.0,), (0.55 * robot.length(q),), (1000.0,))
    y = ce.solve_shape(robot, q, loads).position(s)
    r = ce.Estimator.pretrained("paper_2tube", mode="hybrid", n_loads=1).estimate(y, q)
    assert r.converged and seen and all(c == {1} for c in seen)
    assert set(_counts().values()) == {2}  # the caller's setting is back


def _worker_counts() -> dict[str, int]:
    return _counts()


def test_pool_workers_run_on_one_blas_thread(two_blas_threads):
    with process_pool(1) as pool:
        assert set(pool.submit(_worker_counts).result().values()) == {1}


def test_local_dask_workers_run_on_one_blas_thread(two_blas_threads):
    pytest.importorskip("dask.distributed")
    with dask_client(1, "local") as client:
        assert set(client.submit(_worker_counts, pure=False).result().values()) == {1}

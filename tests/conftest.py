"""Shared fixtures: seeded randomness and small robots built in code (no files needed)."""

from __future__ import annotations

import os

# The solves in this suite are small: multi-threaded BLAS (numpy's and CasADi's bundled
# OpenBLAS) only adds contention on a loaded 2-core machine. Must be set before they load.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# Compiling the NLPs' derivatives (solvers.compiled) takes 5-30 s per NLP: the suite runs them
# in CasADi's virtual machine (the same results), test_compiled.py compiles its own.
os.environ.setdefault("CTCR_EST_COMPILE", "off")
import random
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import ctcr_est as ce

_HYPOTHESIS_HOME: str | None = None
_COMPILE_CACHE: str | None = None


def pytest_configure(config: pytest.Config) -> None:
    """Keep hypothesis's storage (example database, constants cache) out of the working dir and
    the compiled NLP libraries out of the user's cache."""
    global _HYPOTHESIS_HOME, _COMPILE_CACHE
    if "CTCR_EST_CACHE_DIR" not in os.environ:  # compiled libraries: not the user's cache
        _COMPILE_CACHE = tempfile.mkdtemp(prefix="ctcr-est-compiled-")
        os.environ["CTCR_EST_CACHE_DIR"] = _COMPILE_CACHE
    if "HYPOTHESIS_STORAGE_DIRECTORY" not in os.environ:
        _HYPOTHESIS_HOME = tempfile.mkdtemp(prefix="ctcr-est-hypothesis-")
        os.environ["HYPOTHESIS_STORAGE_DIRECTORY"] = _HYPOTHESIS_HOME


def pytest_unconfigure(config: pytest.Config) -> None:
    if _COMPILE_CACHE is not None:
        os.environ.pop("CTCR_EST_CACHE_DIR", None)
        shutil.rmtree(_COMPILE_CACHE, ignore_errors=True)
    if _HYPOTHESIS_HOME is not None:
        os.environ.pop("HYPOTHESIS_STORAGE_DIRECTORY", None)
        shutil.rmtree(_HYPOTHESIS_HOME, ignore_errors=True)


@pytest.fixture(autouse=True)
def _compile_settings() -> Iterator[None]:
    """No test leaves a compile mode, cache directory or flags behind (a benchmark's ``main``
    sets its ``--compile``); the suite's own cache is a temporary folder (pytest_configure)."""
    from solvers import compiled

    saved = dict(compiled._settings)
    yield
    compiled._settings.update(saved)


@pytest.fixture(autouse=True)
def _seeded() -> Iterator[None]:
    """Seed every random generator the suite may touch, before each test.

    torch is seeded only when something already imported it, so the suite starts fast.
    """
    np.random.seed(0)  # noqa: NPY002 - seeds the legacy global RNG for code that uses it
    random.seed(0)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(0)
    yield


def import_benchmark(name: str) -> Any:
    """The script ``benchmarks/NAME.py`` as a module (the folder is not a package)."""
    import importlib

    bench = str(Path(__file__).resolve().parent.parent / "benchmarks")
    sys.path.insert(0, bench)
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(bench)


def make_rod(length: float = 1.0, diameter: float = 0.01, E: float = 200e9) -> ce.Robot:
    """A straight solid rod (m = 1): L = 1 m, 10 mm, E = 200 GPa gives EI = 98.17 N m^2."""
    tube = ce.Tube(L_s=length, L_c=0.0, kappa=0.0, d_out=diameter, d_in=0.0, E=E, nu=0.3)
    return ce.Robot(tubes=(tube,), name="test_rod")


def make_nitinol_3tube() -> ce.Robot:
    """The 3-tube Nitinol cross-implementation robot (issue #2), inner to outer.

    E = 58 GPa, nu = 0.3, radii (0.65, 0.762), (0.81, 0.9), (1.03, 1.175) mm, kappa (10, 5, 7)
    1/m, total lengths (0.463, 0.3305, 0.199) m, each with a 0.05 m curved tip.
    """
    radii = ((0.65e-3, 0.762e-3), (0.81e-3, 0.9e-3), (1.03e-3, 1.175e-3))
    kappas = (10.0, 5.0, 7.0)
    lengths = (0.463, 0.3305, 0.199)
    tubes = tuple(
        ce.Tube(L_s=L - 0.05, L_c=0.05, kappa=k, d_out=2 * r_out, d_in=2 * r_in, E=58e9, nu=0.3)
        for (r_in, r_out), k, L in zip(radii, kappas, lengths)
    )
    return ce.Robot(tubes=tubes, name="test_nitinol_3tube")


def make_overlapped_pair(
    kappa1: float,
    kappa2: float,
    length: float = 0.1,
    nu: float = 0.3,
    G_factor: float | None = None,
    E2: float = 50e9,
) -> ce.Robot:
    """Two fully curved tubes of the same length, no straight part (no transmission length).

    ``G_factor`` replaces the Poisson ratio by ``G = G_factor * E`` (torsionally rigid limit).
    """
    dims = ((0.0, 1.0e-3, 60e9), (1.2e-3, 2.0e-3, E2))
    tubes = []
    for (d_in, d_out, E), kappa in zip(dims, (kappa1, kappa2)):
        extra = {"nu": nu} if G_factor is None else {"G": G_factor * E}
        tubes.append(
            ce.Tube(L_s=0.0, L_c=length, kappa=kappa, d_out=d_out, d_in=d_in, E=E, **extra)
        )
    return ce.Robot(tubes=tuple(tubes), name="test_pair")


@pytest.fixture
def rod() -> ce.Robot:
    """Straight 1 m steel rod, EI = 98.17 N m^2."""
    return make_rod()


@pytest.fixture
def nitinol_3tube() -> ce.Robot:
    """The 3-tube Nitinol benchmark robot built in code."""
    return make_nitinol_3tube()


@pytest.fixture
def paper_2tube() -> ce.Robot:
    """The seed paper's 2-tube robot (from configs/robots/paper_2tube.toml)."""
    return ce.load_robot("paper_2tube")


@pytest.fixture
def overlapped_pair() -> Callable[..., ce.Robot]:
    """Factory of two fully overlapped curved tubes (see :func:`make_overlapped_pair`)."""
    return make_overlapped_pair

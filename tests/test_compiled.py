"""Compiled CasADi functions (solvers.compiled): the disk cache, the modes, the fall-backs, and
the inverse problem's Ipopt on compiled derivatives giving the uncompiled solution."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import ctcr_est as ce
import solvers
from ctcr_est.errors import ConfigurationError
from solvers import compiled

pytestmark = pytest.mark.skipif(compiled.compiler() is None, reason="no C compiler")


@pytest.fixture()
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A private cache directory, the quick ``-O0`` and a clean state of the module."""
    saved = dict(compiled._settings)
    for name in ("_failed", "_broken", "_unusable", "_warned_mode"):
        monkeypatch.setattr(compiled, name, set())
    compiled.configure(mode="wait", cache_dir=tmp_path / "cache", flags="-O0")
    yield tmp_path / "cache"
    compiled._settings.update(saved)


def _functions(scale: float = 2.0) -> list[ca.Function]:
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p")
    f = ca.Function("f_test", [x, p], [scale * ca.sin(x) * p + ca.sumsqr(x)])
    g = ca.Function("g_test", [x], [ca.jacobian(ca.exp(x) * x[0], x)])
    return [f, g]


def _equal_outputs(a: ca.Function, b: ca.Function) -> None:
    args = [np.linspace(0.1, 0.7, a.size1_in(i)) for i in range(a.n_in())]
    outs_a, outs_b = a.call([ca.DM(v) for v in args]), b.call([ca.DM(v) for v in args])
    assert len(outs_a) == len(outs_b) == a.n_out()
    for u, v in zip(outs_a, outs_b):
        np.testing.assert_array_equal(u.full(), v.full())


def test_compiled_functions_equal_the_virtual_machine_and_come_back_from_the_cache(cache):
    fns = _functions()
    lib = compiled.compile_functions(fns, "unit")
    assert lib is not None and lib.ready() and not lib.from_cache and lib.compile_s > 0
    out = lib.functions()
    assert out is not None and set(out) == {"f_test", "g_test"}
    assert all(out[f.name()].class_name() == "External" for f in fns)
    for f in fns:
        _equal_outputs(f, out[f.name()])
    libs = sorted(cache.glob("unit-*.so"))
    assert len(libs) == 1 and not list(cache.glob(".*.tmp"))
    assert libs[0].with_suffix(".sha256").read_text() == compiled._digest(libs[0])
    again = compiled.compile_functions(_functions(), "unit")
    assert again is not None and again.from_cache and again.ready() and again.compile_s == 0
    other = compiled.compile_functions(_functions(scale=3.0), "unit")  # another source: its own
    assert other is not None and not other.from_cache
    assert len(list(cache.glob("unit-*.so"))) == 2


def test_a_truncated_library_in_the_cache_is_compiled_again(cache, tmp_path):
    lib = compiled.compile_functions(_functions(), "unit")
    assert lib is not None and lib.ready()
    # the same library name in another cache, cut short, beside the whole library's digest
    # (loading it could crash the process: its digest keeps it from being loaded)
    other = tmp_path / "other"
    other.mkdir()
    (other / lib.path.name).write_bytes(lib.path.read_bytes()[:1000])
    digest = lib.path.with_suffix(".sha256")
    (other / digest.name).write_text(digest.read_text())
    compiled.configure(cache_dir=other)
    again = compiled.compile_functions(_functions(), "unit")
    assert again is not None and not again.from_cache and again.ready() and again.compile_s > 0
    assert again.path == other / lib.path.name and compiled._intact(again.path)
    _equal_outputs(_functions()[0], again.functions()["f_test"])


def test_a_library_that_does_not_load_is_reported_and_compiled_again(cache, caplog):
    lib = compiled.compile_functions(_functions(), "unit")
    assert lib is not None and lib.ready()
    compiled.configure(cache_dir=cache / "other")
    path = cache / "other" / lib.path.name
    path.parent.mkdir()
    path.write_bytes(b"not a shared library")  # with its own digest: passes the digest check
    path.with_suffix(".sha256").write_text(compiled._digest(path))
    with caplog.at_level(logging.WARNING, logger="solvers.compiled"):
        again = compiled.compile_functions(_functions(), "unit")
    assert "could not be loaded" in caplog.text
    assert again is not None and again.ready() and again.compile_s > 0
    _equal_outputs(_functions()[1], again.functions()["g_test"])


def test_time_budgets_do_not_count_a_wait_for_a_compile(cache):
    """A "wait" compile (seconds) must not spend an estimate's max_time_s: the budget's clock
    stands still while the caller waits."""
    import time

    from solvers.inverse import budget_clock

    b0, t0 = budget_clock(), time.perf_counter()
    lib = compiled.compile_functions(_functions(scale=5.0), "unit")
    wall = time.perf_counter() - t0
    assert lib is not None and lib.ready() and lib.compile_s > 0.05
    assert budget_clock() - b0 < wall - 0.9 * lib.compile_s
    assert compiled.stats()["waited_s"] >= lib.compile_s


def test_the_cache_keeps_under_its_size_limit_dropping_the_least_recently_used(cache, monkeypatch):
    libs = [compiled.compile_functions(_functions(scale=k), "unit") for k in (11.0, 12.0)]
    assert all(lib is not None and lib.ready() for lib in libs)
    old, recent = libs[0].path, libs[1].path
    os.utime(old, (1e9, 1e9))  # used long ago
    size = max(old.stat().st_size, recent.stat().st_size)
    monkeypatch.setenv("CTCR_EST_CACHE_MAX_MB", str(2.5 * size / 2**20))
    new = compiled.compile_functions(_functions(scale=13.0), "unit")
    assert new is not None and new.ready()
    assert not old.exists() and not old.with_suffix(".sha256").exists()
    assert recent.exists() and new.path.exists()


def test_background_mode_compiles_while_the_caller_goes_on(cache):
    compiled.configure(mode="background")
    lib = compiled.compile_functions(_functions(), "unit")
    assert lib is not None
    assert compiled.wait_pending(timeout=120) == 0
    assert lib.ready() and not lib.failed


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork")
def test_a_forked_child_gives_up_its_parents_pending_compiles_and_compiles_its_own(cache):
    """A forked worker has none of the parent's threads: what the parent was compiling stays
    uncompiled there (nothing waits forever), and the child compiles what it needs itself."""
    compiled.configure(mode="background")
    import threading

    gate = threading.Event()
    real = compiled._run_compiler
    compiled._run_compiler = lambda lib, path: (gate.wait(30), real(lib, path))[1]
    try:
        lib = compiled.compile_functions(_functions(scale=21.0), "unit")
        assert lib is not None and not lib.ready()
        pid = os.fork()
        if pid == 0:  # the child: report through the exit status
            ok = lib.failed and compiled.wait_pending(timeout=5) == 0
            compiled._run_compiler = real
            own = compiled.compile_functions(_functions(scale=22.0), "unit")
            ok = ok and own is not None and own.wait(60) and not compiled._running
            os._exit(0 if ok else 1)
        _, status = os.waitpid(pid, 0)
        gate.set()
        assert os.waitstatus_to_exitcode(status) == 0
        assert lib.wait(60) and compiled.wait_pending(timeout=60) == 0
    finally:
        compiled._run_compiler = real
        gate.set()


def test_without_a_compiler_or_with_compiling_off_nothing_is_compiled(cache, monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    assert compiled.compiler() is None and compiled.compile_mode() == "off"
    assert compiled.compile_functions(_functions(), "unit") is None
    monkeypatch.delenv("CC")
    compiled.configure(mode="off")
    assert compiled.compile_functions(_functions(), "unit") is None
    assert not cache.exists()


def test_a_failing_compiler_is_reported_once_and_not_tried_again(cache, monkeypatch, caplog,
                                                                 tmp_path):  # fmt: skip
    bad = tmp_path / "badcc"
    bad.write_text("#!/bin/sh\necho 'bad-cc: cannot compile' >&2\nexit 1\n")
    bad.chmod(0o755)
    monkeypatch.setenv("CC", str(bad))
    with caplog.at_level(logging.WARNING, logger="solvers.compiled"):
        lib = compiled.compile_functions(_functions(), "unit")
    assert lib is not None and lib.failed and lib.functions() is None
    assert "bad-cc: cannot compile" in caplog.text
    assert compiled.compile_functions(_functions(), "unit") is None
    assert not list(cache.glob("*.so")) and not list(cache.glob(".*.tmp"))
    # bad flags or a broken compiler fail every library alike: compiling is off, said once
    assert compiled.compile_mode() == "off"
    assert compiled.compile_functions(_functions(scale=9.0), "unit") is None
    assert caplog.text.count("bad-cc: cannot compile") == 1


def test_a_code_generator_failure_in_the_background_leaves_the_nlp_uncompiled(
    cache, monkeypatch, caplog
):
    """Whatever fails in a compile (here CasADi's code generator, a RuntimeError) ends that
    library as failed with one warning; the worker thread lives on."""
    compiled.configure(mode="background")

    def broken(functions, label):
        raise RuntimeError("codegen: not supported")

    monkeypatch.setattr(compiled, "_generate", broken)
    with caplog.at_level(logging.WARNING, logger="solvers.compiled"):
        lib = compiled.compile_functions(_functions(), "unit", identity="x")
        assert lib is not None and compiled.wait_pending(timeout=60) == 0
    assert lib.failed and lib.functions() is None
    assert "codegen: not supported" in caplog.text
    assert compiled._worker is not None and compiled._worker.is_alive()


def test_compiling_works_without_a_cross_process_lock(cache, monkeypatch):
    monkeypatch.setitem(sys.modules, "fcntl", None)  # as on Windows: import fcntl fails
    lib = compiled.compile_functions(_functions(scale=31.0), "unit")
    assert lib is not None and lib.ready()


def test_stopping_a_compiler_that_has_ended_is_harmless():
    import subprocess

    proc = subprocess.Popen(["true"], start_new_session=True)
    proc.wait()
    compiled._kill(proc)  # its process group is gone: no error
    assert proc.returncode == 0


def test_a_bad_cache_size_limit_is_warned_once_and_the_default_kept(cache, monkeypatch, caplog):
    lib = compiled.compile_functions(_functions(scale=41.0), "unit")
    assert lib is not None and lib.ready()
    monkeypatch.setenv("CTCR_EST_CACHE_MAX_MB", "-3")
    with caplog.at_level(logging.WARNING, logger="solvers.compiled"):
        for k in (42.0, 43.0):
            assert compiled.compile_functions(_functions(scale=k), "unit") is not None
    assert caplog.text.count("CTCR_EST_CACHE_MAX_MB='-3'") == 1
    assert lib.path.exists() and len(list(cache.glob("unit-*.so"))) == 3  # nothing pruned


def test_a_cache_folder_that_cannot_be_written_turns_compiling_off_with_one_warning(
    cache, tmp_path, caplog, monkeypatch
):
    monkeypatch.setattr(compiled, "_unusable", set())
    blocked = tmp_path / "a_file"
    blocked.write_text("not a folder")
    compiled.configure(cache_dir=blocked / "cache")
    with caplog.at_level(logging.WARNING, logger="solvers.compiled"):
        lib = compiled.compile_functions(_functions(), "unit")
        assert lib is not None and lib.failed and lib.functions() is None
        assert compiled.compile_mode() == "off"
        assert compiled.compile_functions(_functions(scale=7.0), "unit") is None
    assert caplog.text.count("is not writable") == 1
    compiled.configure(cache_dir=cache)  # another folder: compiling again
    assert compiled.compile_mode() == "wait"


def test_bad_settings_are_refused_by_name(monkeypatch, caplog):
    with pytest.raises(ConfigurationError, match="compile mode.*'fast'"):
        compiled.configure(mode="fast")
    monkeypatch.setattr(compiled, "_settings", dict(compiled._settings, mode=None))
    monkeypatch.setenv("CTCR_EST_COMPILE", "sometimes")
    monkeypatch.setattr(compiled, "_warned_mode", set())
    with caplog.at_level(logging.WARNING, logger="solvers.compiled"):
        assert compiled.compile_mode() == "off"
        assert compiled.compile_mode() == "off"
    assert caplog.text.count("CTCR_EST_COMPILE='sometimes'") == 1


def test_the_inverse_problem_on_compiled_derivatives_gives_the_same_solution(cache):
    """The same single-load fit with the NLP's derivatives in the virtual machine and compiled:
    the same iterates (the generated code does the same operations), so the same estimate."""
    from solvers.inverse import InverseOptions, estimate_loads, get_problem

    robot = ce.load_robot("paper_2tube")
    q, loads, _ = ce.load_scenario("scenario2").replace(n_peaks=1).sample(robot, 101)
    s_m = robot.length(q) * np.arange(1, 13) / 12
    y = ce.solve_shape(robot, q, loads, method="shooting").position(s_m)
    y = y + np.random.default_rng(0).normal(0.0, 1e-4, y.shape)
    opts = InverseOptions(marker_offset="none")
    results = {}
    for mode in ("off", "wait"):
        solvers.clear_caches()
        compiled.configure(mode=mode)
        results[mode] = estimate_loads(robot, q, y, 1, options=opts)
        prob = get_problem(robot, q, 1, s_m, opts)[0]
        assert prob.compiled == (mode == "wait")
    solvers.clear_caches()  # built again: named by the NLP itself, found in the cache
    before = compiled.stats()
    again = estimate_loads(robot, q, y, 1, options=opts)
    assert get_problem(robot, q, 1, s_m, opts)[0].compiled
    after = compiled.stats()
    assert after["loaded"] == before["loaded"] + 1 and after["compiled"] == before["compiled"]
    np.testing.assert_array_equal(again.f_body, results["wait"].f_body)
    solvers.clear_caches()
    a, b = results["off"], results["wait"]
    assert a.converged and b.converged
    np.testing.assert_allclose(b.f_body, a.f_body, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.resultant, a.resultant, rtol=0, atol=1e-12)
    assert len(list(cache.glob("ctcr_inverse_n1-*.so"))) == 1


def test_the_suite_runs_uncompiled_unless_told():
    # conftest sets the mode off for speed; this file's tests switch it on themselves
    assert os.environ.get("CTCR_EST_COMPILE") == "off" or compiled._settings["mode"] is not None

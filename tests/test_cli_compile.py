"""``ctcr-est compile``: the NLPs a robot's configurations need, compiled into the cache once."""

from __future__ import annotations

import pytest

import solvers
from ctcr_est.cli import main
from solvers import compiled

ARGV = ["compile", "--scenario", "scenario2", "--samples", "2", "--n-loads", "1", "--modes",
        "ipopt", "--marker-offset", "none"]  # fmt: skip


@pytest.mark.skipif(compiled.compiler() is None, reason="no C compiler")
def test_compile_fills_the_cache_once(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("CTCR_EST_CFLAGS", "-O0")  # quick; the libraries are named by the flags
    monkeypatch.setattr(compiled, "_settings", dict(compiled._settings, cache_dir=tmp_path))
    solvers.clear_caches()
    assert main(ARGV) == 0
    out = capsys.readouterr().out
    assert "N = 1: 1 NLPs, 1 compiled" in out, out  # scenario 2: one topology, no retraction
    assert len(list(tmp_path.glob("ctcr_inverse_n1-*.so"))) == 1
    solvers.clear_caches()
    assert main(ARGV) == 0
    assert "N = 1: 1 NLPs, 0 compiled (0 s), 1 from the cache" in capsys.readouterr().out
    solvers.clear_caches()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--n-loads", "1.5"], "--n-loads must be integers in 1..7, got '1.5'"),
        (["--n-loads", "nan"], "--n-loads must be integers in 1..7, got 'nan'"),
        (["--n-loads", "1e300"], "--n-loads must be integers in 1..7, got '1e300'"),
        (["--modes", "ddca"], "--modes must list hybrid and/or ipopt, got 'ddca'"),
        (["--samples", "0"], "--samples must be >= 1, got 0"),
    ],
)
def test_bad_options_exit_2_naming_them(extra, message, capsys):
    assert main([*ARGV, *extra]) == 2
    assert message in capsys.readouterr().err

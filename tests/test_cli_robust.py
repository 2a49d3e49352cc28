"""The command line on bad input (issue #15): every failure is one line on stderr with the exit
code of the contract (1 data or solver, 2 usage or configuration, 130 interrupted), outputs are
checked before any work, missing folders are never created, Ctrl-C says what was kept."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import ctcr_est as ce
import ctcr_est.bench
import ctcr_est.dataset
import ctcr_est.experiments
from ctcr_est.cli import EXIT_INTERRUPTED, main


def _run(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = main(argv)
    except KeyboardInterrupt:  # would end the whole test session
        pytest.fail("KeyboardInterrupt escaped ctcr_est.cli.main")
    err = capsys.readouterr().err
    return code, err


def _one_line(err: str) -> str:
    assert err.count("\n") == 1 and err.endswith("\n"), f"not one line: {err!r}"
    assert "Traceback" not in err
    return err


@pytest.fixture
def no_work(monkeypatch):
    """Make any start of real work fail loudly: outputs must be refused before it."""

    def boom(*args, **kwargs):
        raise AssertionError("work started before the outputs were checked")

    for name in ("load_robot", "read_markers", "solve_shape"):
        monkeypatch.setattr(ce, name, boom)
    monkeypatch.setattr(ctcr_est.dataset, "generate_dataset", boom)
    monkeypatch.setattr(ctcr_est.experiments, "train_model", boom)
    monkeypatch.setattr(ctcr_est.experiments, "train_from_config", boom)
    monkeypatch.setattr(ctcr_est.experiments, "run_table", boom)
    monkeypatch.setattr(ctcr_est.experiments, "adapt_checkpoint", boom)
    monkeypatch.setattr("ctcr_est.demo.run_demo", boom)


# ------------------------------------------------------------------------ output paths
needs_proc = pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc")


@needs_proc
def test_simulate_to_unwritable_path_is_one_line_exit_1_before_work(capsys, no_work) -> None:
    code, err = _run(["simulate", "--out", "/proc/x.csv"], capsys)
    assert code == 1
    assert "/proc/x.csv" in _one_line(err) and "cannot create files" in err


@needs_proc
@pytest.mark.parametrize(
    "argv",
    [
        ["generate", "scenario1", "-n", "4", "--out", "/proc/g"],
        ["track", "rec.npz", "--alpha", "0,0", "--rerun", "/proc/x.rrd"],
        ["demo", "--out", "/proc/demo"],
        ["evaluate", "--table", "2", "--data", "/proc/cache/a"],
    ],
    ids=["generate", "track-rerun", "demo", "evaluate-data"],
)
def test_unwritable_outputs_are_one_line_exit_1_before_work(argv, capsys, no_work) -> None:
    code, err = _run(argv, capsys)
    assert code == 1
    assert "/proc/" in _one_line(err)


def _missing_outputs(m: Path) -> list[list[str]]:
    return [
        ["simulate", "--out", f"{m}/x.csv"],
        ["generate", "scenario1", "-n", "4", "--out", f"{m}/ds"],
        ["estimate", "--markers", "m.npz", "--alpha", "0,0", "--out", f"{m}/r.npz"],
        ["track", "rec.npz", "--alpha", "0,0", "--out", f"{m}/t.npz"],
        ["track", "rec.npz", "--alpha", "0,0", "--rerun", f"{m}/t.rrd"],
        ["track", "rec.npz", "--alpha", "0,0", "--plot", f"{m}/t.png"],
        ["track", "rec.npz", "--alpha", "0,0", "--workers", "2", "--frames-dir", f"{m}/f"],
        ["train", "--dataset", "d", "--out", f"{m}/m.safetensors"],
        ["train", "--config", "configs/training/paper_2tube_default.toml", "--out", f"{m}/m"],
        ["evaluate", "--table", "2", "--out", f"{m}/t.md"],
        ["evaluate", "--table", "2", "--plots", f"{m}/figs"],
        ["evaluate", "--table", "3", "--save-models", f"{m}/models"],
        ["adapt", "--checkpoint", "c", "--recorded", "r", "--out", f"{m}/c.safetensors"],
        ["demo", "--out", f"{m}/demo"],
    ]


@pytest.mark.parametrize("index", range(len(_missing_outputs(Path("m")))))
def test_out_in_missing_directory_is_refused_not_created(
    index, tmp_path, capsys, no_work, monkeypatch
) -> None:
    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # the training TOML's folder
    missing = tmp_path / "missing"
    argv = _missing_outputs(missing / "sub")[index]
    code, err = _run(argv, capsys)
    assert code == 2, err
    assert str(missing / "sub") in _one_line(err) and "does not exist" in err
    assert not missing.exists()


def test_dataset_cache_may_lack_parents(tmp_path, capsys, monkeypatch) -> None:
    """``evaluate --data`` is a cache made on demand: its missing parents are made, as before
    (only results need an existing folder)."""
    seen = {}

    def table(*args, **kwargs):
        seen.update(kwargs)
        raise ce.ConfigurationError("stop here")

    monkeypatch.setattr(ctcr_est.experiments, "run_table", table)
    code, err = _run(["evaluate", "--table", "2", "--data", str(tmp_path / "a" / "b")], capsys)
    assert code == 2 and "stop here" in err and seen["data_dir"] == str(tmp_path / "a" / "b")


def test_generate_out_existing_file_is_usage_error(tmp_path, capsys, no_work) -> None:
    out = tmp_path / "ds"
    out.write_text("not a folder")
    code, err = _run(["generate", "scenario1", "-n", "4", "--out", str(out)], capsys)
    assert code == 2
    assert "is a file" in _one_line(err) and str(out) in err


def test_file_output_that_is_a_folder_is_usage_error(tmp_path, capsys, no_work) -> None:
    code, err = _run(["simulate", "--out", str(tmp_path)], capsys)
    assert code == 2 and "is a folder" in _one_line(err)


def test_plot_without_matplotlib_is_refused_before_work(tmp_path, capsys, no_work, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "matplotlib" else real(name)
    )
    argv = ["track", "rec.npz", "--alpha", "0,0", "--plot", str(tmp_path / "p.png")]
    code, err = _run(argv, capsys)
    assert code == 2 and "ctcr-est[plot]" in _one_line(err)


@pytest.mark.parametrize("option", [["--gate", "-1"], ["--gate", "nan"], ["--workers", "0"]])
def test_track_bad_gate_or_workers_is_refused_before_work(option, capsys, no_work) -> None:
    code, err = _run(["track", "rec.npz", "--alpha", "0,0", *option], capsys)
    assert code == 2 and option[0] in _one_line(err)


# ---------------------------------------------------------------- unexpected exceptions
def test_internal_error_is_one_line_exit_1_and_verbose_shows_traceback(
    tmp_path, capsys, monkeypatch
) -> None:
    def broken(*args, **kwargs):
        raise RuntimeError("something\nunexpected")

    monkeypatch.setattr(ce, "solve_shape", broken)
    argv = ["simulate", "--out", str(tmp_path / "s.csv")]
    code, err = _run(argv, capsys)
    assert code == 1
    assert "internal error: RuntimeError: something unexpected" in _one_line(err)
    assert "--verbose" in err
    code, err = _run(["--verbose", *argv], capsys)
    assert code == 1 and "Traceback" in err and "RuntimeError" in err


def test_oserror_during_work_is_one_line_exit_1_naming_the_path(
    tmp_path, capsys, monkeypatch
) -> None:
    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied", "/some/where/x.toml")

    monkeypatch.setattr(ce, "load_robot", denied)
    code, err = _run(["simulate", "--out", str(tmp_path / "s.csv")], capsys)
    assert code == 1
    assert "Permission denied: /some/where/x.toml" in _one_line(err)


# ----------------------------------------------------------------------------- Ctrl-C
def test_generate_interrupted_says_what_was_kept(tmp_path, capsys, monkeypatch) -> None:
    out = tmp_path / "ds"

    def interrupted(*args, **kwargs):
        (out / "shards").mkdir(parents=True)
        for a in (0, 20):
            (out / "shards" / f"shard-{a:07d}-{a + 20:07d}.npz").write_bytes(b"")
        raise KeyboardInterrupt

    monkeypatch.setattr(ctcr_est.dataset, "generate_dataset", interrupted)
    argv = ["generate", "scenario1", "-n", "100", "--shard-size", "20", "--out", str(out)]
    code, err = _run(argv, capsys)
    assert code == EXIT_INTERRUPTED
    assert "interrupted: 2 of 5 shards (20 samples each) kept in" in _one_line(err)
    assert str(out) in err and "run the same command again to resume" in err


def test_track_interrupted_says_what_was_kept(tmp_path, capsys, monkeypatch) -> None:
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ce, "read_markers", interrupted)
    out = tmp_path / "t.npz"
    code, err = _run(["track", "rec.npz", "--alpha", "0,0", "--out", str(out)], capsys)
    assert code == EXIT_INTERRUPTED and "nothing was written" in _one_line(err)
    frames = tmp_path / "t.frames"
    frames.mkdir()
    for a in (0, 50, 100):
        (frames / f"chunk_{a:08d}.npz").write_bytes(b"")
    argv = ["track", "rec.npz", "--alpha", "0,0", "--workers", "2", "--out", str(out)]
    code, err = _run(argv, capsys)
    assert code == EXIT_INTERRUPTED
    assert f"3 finished chunks of per-frame estimates kept in {frames}" in _one_line(err)


def test_train_and_bench_interrupted_say_nothing_was_kept(tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ctcr_est.experiments, "train_model", interrupted)
    monkeypatch.setattr(ctcr_est.bench, "run_bench", interrupted)
    argv = ["train", "--dataset", "d", "--out", str(tmp_path / "m.safetensors")]
    code, err = _run(argv, capsys)
    assert code == EXIT_INTERRUPTED and "no checkpoint written" in _one_line(err)
    code, err = _run(["bench"], capsys)
    assert code == EXIT_INTERRUPTED and "nothing was written" in _one_line(err)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT to a process group")
@pytest.mark.parametrize("workers", ["1", "2", "2 --scheduler local"])
def test_generate_sigint_is_one_line_exit_130_and_keeps_the_shards(tmp_path, workers) -> None:
    """A real Ctrl-C (SIGINT to the process group, as a terminal sends it) after the first
    shard: one line, exit 130 at once (the pipes close, so no worker outlives it), the
    finished shards left for the rerun. With a local Dask cluster too: its workers are not
    restarted under it, and none of Dask's logging reaches the terminal."""
    if "local" in workers:
        pytest.importorskip("dask.distributed")
    out = tmp_path / "ds"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "ctcr_est.cli", "generate", "scenario1", "-n", "100000",
         "--shard-size", "10", "--workers", *workers.split(), "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        start_new_session=True,
        # a shell starts background jobs with SIGINT ignored; a terminal's Ctrl-C is not
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not list((out / "shards").glob("shard-*.npz")) and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        try:  # the command and any worker it left
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if proc.returncode is None:
            proc.communicate()
    assert proc.returncode == EXIT_INTERRUPTED, err
    assert "interrupted:" in _one_line(err) and "of 10000 shards" in err and "resume" in err
    kept = int(err.split("interrupted: ")[1].split(" of ")[0])
    assert kept >= 1 and kept == len(list((out / "shards").glob("shard-*.npz")))
    data = np.load(sorted((out / "shards").glob("shard-*.npz"))[0])
    assert data["markers"].shape[1:] == (12, 3)


@pytest.fixture
def sigint_default():
    """Python's own SIGINT handler for the test (a shell may start pytest with SIGINT
    ignored, and the guard only replaces the default handler)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_swallowed_by_a_c_extension_is_sent_again(capsys, monkeypatch, sigint_default):
    """CasADi swallows about half of the KeyboardInterrupts raised while it runs; a command
    must still end at once with the interrupted line, not run on."""

    def swallowing_bench(**kwargs):
        threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGINT)).start()
        try:
            _busy(1.0)
        except KeyboardInterrupt:
            pass  # lost, as in CasADi
        _busy(5.0)
        raise AssertionError("the interrupt was lost")

    monkeypatch.setattr(ctcr_est.bench, "run_bench", swallowing_bench)
    t0 = time.monotonic()
    code, err = _run(["bench"], capsys)
    assert code == EXIT_INTERRUPTED and "interrupted" in _one_line(err)
    assert time.monotonic() - t0 < 3.0
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_interrupt_wrapped_by_a_c_extension_is_an_interrupt(capsys, monkeypatch) -> None:
    def wrapped(**kwargs):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as err:
            raise SystemError(
                "<function DM.__array__> returned a result with an exception set"
            ) from err

    monkeypatch.setattr(ctcr_est.bench, "run_bench", wrapped)
    code, err = _run(["bench"], capsys)
    assert code == EXIT_INTERRUPTED and "interrupted: nothing was written" in _one_line(err)


def _busy(seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(0.001)

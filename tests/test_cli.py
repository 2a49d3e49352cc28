"""The command line: exit codes, printed table and written files."""

from __future__ import annotations

import numpy as np
import pytest

from ctcr_est.cli import main


def test_simulate_writes_npz_and_prints_tip(tmp_path, capsys):
    out = tmp_path / "shape.npz"
    code = main(
        [
            "simulate",
            "--robot",
            "paper_2tube",
            "--alpha",
            "0,0.5",
            "--beta",
            "0,0",
            "--load",
            "0.6,-0.2,0.12,1000",
            "--tip-force",
            "0,0.01,0",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "tip x, y, z (mm)" in text and "boundary residual" in text
    data = np.load(out, allow_pickle=False)
    assert data["p"].shape[1] == 3 and data["R"].shape[1:] == (3, 3)
    tip_mm = [float(v) for v in text.split("tip x, y, z (mm)")[1].splitlines()[0].split(",")]
    np.testing.assert_allclose(tip_mm, data["p"][-1] * 1e3, atol=1e-4)
    assert bool(data["converged"])


def test_simulate_csv_default_robot(tmp_path, capsys):
    out = tmp_path / "shape.csv"
    assert main(["simulate", "--out", str(out)]) == 0
    header = out.read_text().splitlines()[0].split(",")
    assert header[:4] == ["s_m", "px_m", "py_m", "pz_m"]


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["simulate", "--alpha", "0,0.5,1"], "--alpha"),
        (["simulate", "--beta", "0.1,0"], "q.beta[0]"),
        (["simulate", "--load", "1,0,5,1000"], "loads.mu[0]"),
        (["simulate", "--robot", "no_such_robot"], "no_such_robot"),
        (["simulate", "--out", "shape.txt"], "--out"),
    ],
)
def test_simulate_bad_input_exit_code_2_or_1(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = main(argv)
    err = capsys.readouterr().err
    assert code in (1, 2)
    assert needle in err
    if needle != "no_such_robot":
        assert code == 2


def test_no_command_is_usage_error(capsys):
    assert main([]) == 2

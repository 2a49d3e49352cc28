"""The example scripts run (small sizes) and print what they promise."""

from __future__ import annotations

import csv
import runpy
from pathlib import Path

import pytest

import ctcr_est as ce
import learn  # noqa: F401 - first party: a broken package fails, not skips

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def example_main(name: str):
    """The ``main(argv)`` of an example script, loaded without running it."""
    return runpy.run_path(str(EXAMPLES / name), run_name="example")["main"]


def test_quickstart_compares_the_three_modes(capsys):
    example_main("quickstart.py")(["--seed", "1"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("contact: 0.6 N/m at 120 mm")
    rows = {ln.split()[0]: ln.split()[1:] for ln in lines[2:]}
    assert sorted(rows) == ["ddca", "hybrid", "ipopt"]
    for mode, cells in rows.items():
        prof, res, cen, resid, ms = (float(v) for v in cells[:5])
        assert all(v >= 0 for v in (prof, res, cen, resid, ms)), (mode, cells)
        assert cells[5] == "True", mode
    # the refinement is the point of the hybrid mode: it beats the network's profile here
    assert float(rows["hybrid"][0]) < float(rows["ddca"][0])


def test_batch_experiment_generated_and_given_dataset_agree(tmp_path, capsys):
    run = example_main("batch_experiment.py")
    out = tmp_path / "generated.csv"
    run(["--n", "3", "--peaks", "1", "--seed", "50", "--out", str(out)])
    capsys.readouterr()
    generated = list(csv.DictReader(out.open()))
    assert [r["mode"] for r in generated] == ["ddca", "hybrid", "ipopt"]
    for r in generated:
        assert r["N"] == "1" and r["samples"] == "3"
        assert 0.0 <= float(r["converged_fraction"]) <= 1.0
        assert float(r["profile_err_p95"]) >= 0.0 and float(r["latency_median_ms"]) > 0.0

    # the same data written to a folder, then read back with --dataset: the same errors
    folder = tmp_path / "ds"
    ce.generate_dataset(
        "paper_2tube", "scenario2", n=3, seed=51, out=folder, n_peaks=1, marker_noise=1e-4,
        progress=False,
    )  # fmt: skip
    out2 = tmp_path / "given.csv"
    run(["--dataset", str(folder), "--out", str(out2)])
    text = capsys.readouterr().out
    assert "hybrid" in text and "written to" in text
    given = list(csv.DictReader(out2.open()))
    for a, b in zip(generated, given, strict=True):
        assert a["mode"] == b["mode"]
        assert float(a["profile_err_mean"]) == pytest.approx(float(b["profile_err_mean"]), rel=1e-9)

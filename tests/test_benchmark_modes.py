"""benchmarks/modes.py runs end to end on a tiny set and reports what issue #13 asks for."""

from __future__ import annotations

from conftest import import_benchmark


def test_modes_benchmark_reports_efficiency_coverage_and_model_selection(tmp_path, capsys):
    modes = import_benchmark("modes")
    out = tmp_path / "modes.md"
    args = ["--n", "2", "--peaks", "1", "--sets", "offset", "--baseline-n", "0",
            "--data", str(tmp_path / "data"), "--out", str(out), "--compile", "off"]  # fmt: skip
    assert modes.main(args) == 0
    text = capsys.readouterr().out
    assert "efficiency" in text and "+-1 sigma" in text and "F in 68/95 %" in text
    assert "ipopt (N chosen): chosen N = 1 in" in text and "hybrid prior:" in text
    assert "offset N=1: hybrid profile err <= 1.05 x min(DDCA, Ipopt)" in text
    report = out.read_text()
    assert "## Goals of issue #13" in report and "## Goals of issue #6" not in report
    # the offset set shifts every marker by 0.5 mm
    ds = __import__("ctcr_est").load_dataset(next((tmp_path / "data").iterdir()))
    shifted = modes.measured_markers("offset", ds, 1)
    dist = shifted - ds.markers
    assert abs(float(dist.std())) > 0 and abs(float(abs(dist).max())) <= 5e-4 + 1e-12
    import numpy as np

    np.testing.assert_allclose(np.linalg.norm(dist, axis=2), 5e-4, rtol=1e-9)
    # the ghost set moves one seen marker per sample 5-20 cm; the estimators drop it
    ghost = modes.measured_markers("ghost", ds, 1)
    moved = np.linalg.norm(np.nan_to_num(ghost - ds.markers), axis=2)
    assert ((moved > 0).sum(axis=1) == 1).all()
    assert ((moved.max(axis=1) >= 0.05) & (moved.max(axis=1) <= 0.2)).all()
    est = __import__("ctcr_est").Estimator.pretrained("paper_2tube", mode="ddca")
    q = __import__("ctcr_est").Configuration.from_vector(ds.q[0])
    assert est.estimate(ghost[0], q, ds.s_markers[0]).rejected_markers == (
        int(np.argmax(moved[0])),
    )


def test_compare_modes_finds_changed_accuracy_and_reports_latency_ratios(tmp_path, capsys):
    compare_modes = import_benchmark("compare_modes")
    head = "## d1, N = 1\nmode  n  a  b  c  d  e  f  g  h  latency median (ms)  p95 (ms)  x\n"
    row = "hybrid  70  {err}  0.1  0.1  0.01  0.01  0.6  11  0.16  {lat}  {p95}  78 %\n"
    old, new = tmp_path / "old.txt", tmp_path / "new.txt"
    old.write_text(head + row.format(err="0.0466", lat="20.0", p95="40.0"))
    new.write_text(head + row.format(err="0.0466", lat="25.0", p95="40.0"))
    assert compare_modes.main([str(old), str(new)]) == 0
    text = capsys.readouterr().out
    assert "(1.25x)" in text and "0 with other columns differing" in text
    new.write_text(head + row.format(err="0.0467", lat="20.0", p95="40.0"))
    compare_modes.main([str(old), str(new)])
    assert "1 with other columns differing" in capsys.readouterr().out


def test_compare_modes_reads_the_markdown_tables_too(tmp_path, capsys):
    compare_modes = import_benchmark("compare_modes")
    head = "## d1, N = 1\n\n| mode | n | a | b | c | d | e | f | g | h | median | p95 | x |\n"
    row = (
        "| hybrid | 70 | {err} | 0.1 | 0.1 | 0.01 | 0.01 | 0.6 | 11 | 0.16 | {lat} | 40 | 78 % |\n"
    )
    old, new = tmp_path / "old.md", tmp_path / "new.md"
    old.write_text(head + row.format(err="0.0466", lat="20.0"))
    new.write_text(head + row.format(err="0.0467", lat="25.0"))
    assert compare_modes.main([str(old), str(new)]) == 0
    text = capsys.readouterr().out
    assert "(1.25x)" in text and "1 rows, 1 with other columns differing" in text


def test_the_paired_latency_benchmark_compares_two_checkouts(tmp_path, capsys):
    """benchmarks/hybrid_latency_ab.py against this same checkout: every sample's estimate
    agrees (no sample differing), and the table has both medians."""
    from pathlib import Path

    ab = import_benchmark("hybrid_latency_ab")
    here = Path(ab.__file__).resolve().parents[1]
    args = ["--baseline-tree", str(here), "--sets", "d1", "--peaks", "1", "--n", "2",
            "--reps", "1", "--data", str(tmp_path / "data"), "--compile", "off"]  # fmt: skip
    assert ab.main(args) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| d1 |")]
    assert len(lines) == 1
    cells = [c.strip() for c in lines[0].strip("|").split("|")]
    assert float(cells[1]) > 0 and float(cells[2]) > 0 and cells[5] == "0"


def test_the_paired_latency_benchmark_refuses_a_folder_that_is_no_checkout(tmp_path):
    from pathlib import Path

    import pytest

    ab = import_benchmark("hybrid_latency_ab")
    with pytest.raises(SystemExit):
        ab.main(["--baseline-tree", str(tmp_path)])
    here = str(Path(ab.__file__).resolve().parents[1])
    for bad in (["--n", "0"], ["--reps", "0"], ["--peaks", "1,x"], ["--peaks", "4"]):
        with pytest.raises(SystemExit):
            ab.main(["--baseline-tree", here, *bad])

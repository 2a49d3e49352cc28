"""benchmarks/tracking.py runs end to end: a fixed, a chosen (auto) and an adapted (live)
process noise on a turning contact."""

from __future__ import annotations

import sys

from conftest import import_benchmark


def test_tracking_benchmark_reports_fixed_auto_and_adapted_rows(capsys, monkeypatch):
    tracking = import_benchmark("tracking")
    monkeypatch.setattr(sys, "argv", [
        "tracking.py", "--duration", "2", "--rate", "30", "--estimator", "ddca", "--turn", "90",
        "--period", "1", "--solve-every", "0.1", "--process-noise", "0.01", "auto", "adapt",
    ])  # fmt: skip
    tracking.main()
    text = capsys.readouterr().out
    assert "turning 90 deg from d1 towards d2" in text
    rows = [line for line in text.splitlines() if line.startswith("| random_walk")]
    assert len(rows) == 3
    assert "| auto -> " in rows[1] and "| adapt (live) -> " in rows[2]
    raw = {float(r.split("|")[4]) for r in rows}
    assert len(raw) == 1  # the same per-frame estimates under every process noise

"""``ctcr-est evaluate`` end to end on a tiny table (30 samples per dataset)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ctcr_est.cli import main


def test_evaluate_table_2_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t2.md"
    argv = ["--quiet", "evaluate", "--table", "2", "--n", "30", "--workers", "1",
            "--data", str(tmp_path / "data"), "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "Table II" in text and "| DDCA |" in text
    assert out.read_text().strip() and "l = 12" in out.read_text()
    results = json.loads(out.with_suffix(".json").read_text())
    assert results  # the figures behind the table, for other tools
    # the datasets are cached: a second run reuses them
    shards = sorted((tmp_path / "data").rglob("*.npz"))
    assert shards
    stamps = [p.stat().st_mtime_ns for p in shards]
    assert main(argv) == 0
    assert [p.stat().st_mtime_ns for p in shards] == stamps

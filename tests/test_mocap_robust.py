"""Marker-file readers on bad input and big input (issue #15): a missing extra is a CtcrError
that names it, a Motive CSV is streamed (memory bounded by the file size), damaged files give
a DataFileError, never a traceback of another type."""

from __future__ import annotations

import random
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from test_mocap_motive import M1, M2, RB, U1, motive_csv

import ctcr_est as ce
import ctcr_est.mocap as mc
from ctcr_est.cli import main
from ctcr_est.errors import ConfigurationError, CtcrError, DataFileError


# ------------------------------------------------------------------------------------- C3D
def test_c3d_without_ezc3d_names_the_extra(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "take.c3d"
    path.write_bytes(b"\x02\x50" + bytes(510))  # any content: the reader stops at the import
    monkeypatch.setitem(sys.modules, "ezc3d", None)  # `import ezc3d` raises ImportError
    with pytest.raises(DataFileError, match=r"pip install 'ctcr-est\[mocap\]'"):
        ce.read_markers(path)
    with pytest.raises(DataFileError, match="ezc3d"):
        mc.read_c3d(path)


def test_c3d_missing_file_says_missing_even_without_ezc3d(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "ezc3d", None)
    with pytest.raises(DataFileError, match="does not exist"):
        ce.read_markers(tmp_path / "nope.c3d")


def test_track_c3d_without_ezc3d_is_one_line_exit_1(tmp_path: Path, monkeypatch, capsys) -> None:
    path = tmp_path / "take.c3d"
    path.write_bytes(bytes(512))
    monkeypatch.setitem(sys.modules, "ezc3d", None)
    code = main(["track", str(path), "--alpha", "0,0", "--out", str(tmp_path / "t.npz")])
    err = capsys.readouterr().err
    assert code == 1
    assert err.count("\n") == 1 and "ctcr-est[mocap]" in err and "Traceback" not in err


# ------------------------------------------------------------------------------ Motive CSV
def _take(path: Path, frames: int, seed: int = 0) -> Path:
    """A Motive export with a rigid body (skipped columns), two labeled markers and a mostly
    empty unlabeled column; 5 % dropouts."""
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(frames):
        rb = list(rng.normal(size=4))
        m1, m2 = (None if rng.random() < 0.05 else rng.normal(scale=100.0) for _ in range(2))
        u = [None] * 3 if rng.random() < 0.9 else list(rng.normal(scale=100.0, size=3))
        values.append([rb, [m1, 1.0, 2.0] if m1 is not None else [None] * 3,
                       [m2, 3.0, 4.0] if m2 is not None else [None] * 3, u])  # fmt: skip
    return motive_csv(path, [RB, M1, M2, U1], values)


def test_motive_reader_memory_is_bounded_by_the_file_size(tmp_path: Path) -> None:
    """The old reader held every row as lists of strings (11-17x the file); the streaming one
    holds the float arrays (here about 0.6x the file) and MarkerTrajectory's copy of them:
    about 1.9x at any size. 3x is the issue's bound."""
    path = _take(tmp_path / "big.csv", 6000)
    size = path.stat().st_size
    tracemalloc.start()
    try:
        traj = mc.read_motive_csv(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(traj) == 6000 and traj.n_markers == 3
    assert peak < 3 * size, f"peak {peak / 1e6:.1f} MB for a {size / 1e6:.1f} MB file"


@pytest.mark.parametrize("newline", ["\r\n", "\r"])
def test_motive_line_ends_read_alike(tmp_path: Path, newline: str) -> None:
    """Windows (CRLF, Motive's own) and bare-CR files give the same take as LF; a bare-CR
    file has fewer newlines than rows, so its arrays grow while reading."""
    ref_path = _take(tmp_path / "lf.csv", 300)
    other = tmp_path / "other.csv"
    other.write_bytes(ref_path.read_bytes().replace(b"\n", newline.encode()))
    ref, traj = mc.read_motive_csv(ref_path), mc.read_motive_csv(other)
    np.testing.assert_array_equal(traj.times, ref.times)
    np.testing.assert_array_equal(traj.positions, ref.positions)
    assert traj.labels == ref.labels


def test_motive_blank_rows_inside_are_counted_trailing_ones_ignored(tmp_path: Path) -> None:
    path = motive_csv(tmp_path / "b.csv", [M1], [[[1, 2, 3]]] * 4)
    lines = path.read_text().splitlines()
    lines.insert(9, "")
    path.write_text("\n".join(lines) + "\n\n\n,,,\n")
    traj = mc.read_motive_csv(path)
    assert len(traj) == 4 and traj.source["blank_rows"] == 1


def test_motive_short_row_before_trailing_blanks_is_the_last_one(tmp_path: Path) -> None:
    path = motive_csv(tmp_path / "t.csv", [M1, M2], [[[1, 2, 3], [4, 5, 6]]] * 3)
    lines = path.read_text().splitlines()
    lines[-1] = ",".join(lines[-1].split(",")[:4])
    path.write_text("\n".join(lines) + "\n\n\n")
    traj = mc.read_motive_csv(path)
    assert len(traj) == 2 and traj.source["dropped_partial_rows"] == 1
    lines.append(lines[-2].replace("0.008333", "0.030000", 1).replace("1,", "9,", 1))
    path.write_text("\n".join(lines[:-1]) + "\n\n" + lines[-1] + "\n")
    with pytest.raises(DataFileError, match=r"line 10 .*truncated"):
        mc.read_motive_csv(path)


def test_motive_infinite_and_bad_cells_name_line_and_column(tmp_path: Path) -> None:
    path = motive_csv(tmp_path / "i.csv", [M1, M2], [[[1, 2, 3], [4, 5, 6]]] * 3)
    text = path.read_text()
    path.write_text(text.replace("5.000000", "inf", 1))
    with pytest.raises(DataFileError, match=r"line 8, column 7 \('Robot:Marker2'\): infinite"):
        mc.read_motive_csv(path)
    path.write_text(text.replace("5.000000", " ", 1))  # a blank cell with a space: missing
    traj = mc.read_motive_csv(path)
    assert np.isnan(traj.positions[0, 1]).all() and np.isfinite(traj.positions[0, 0]).all()


def test_motive_mutated_files_give_a_trajectory_or_one_ctcr_error(tmp_path: Path) -> None:
    """Seeded byte-level damage (cuts, deletions, inserted separators, line ends, NUL, bad
    UTF-8, duplicated or swapped lines): every outcome is a trajectory or a CtcrError."""
    rng = random.Random(15)
    base = _take(tmp_path / "base.csv", 8).read_bytes()
    path = tmp_path / "m.csv"
    outcomes = {"ok": 0, "error": 0}
    for _ in range(300):
        b = bytearray(base)
        for _ in range(rng.randint(1, 3)):
            pos = rng.randrange(len(b)) if b else 0
            op = rng.randrange(5)
            if op == 0:
                del b[pos:]
            elif op == 1:
                del b[pos : pos + rng.randint(1, 8)]
            elif op == 2:
                b[pos:pos] = rng.choice([b",", b"\n", b"\r", b'"', b"\x00", b"\xff", b"inf", b"x"])
            else:
                lines = bytes(b).split(b"\n")
                i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
                if op == 3:
                    lines.insert(i, lines[j])
                else:
                    lines[i], lines[j] = lines[j], lines[i]
                b = bytearray(b"\n".join(lines))
        path.write_bytes(bytes(b))
        try:
            traj = mc.read_motive_csv(path)
        except (DataFileError, ConfigurationError, CtcrError):
            outcomes["error"] += 1
        else:
            outcomes["ok"] += 1
            assert traj.positions.shape == (len(traj), traj.n_markers, 3)
    assert outcomes["ok"] > 20 and outcomes["error"] > 20, outcomes

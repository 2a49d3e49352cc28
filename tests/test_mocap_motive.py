"""Motive CSV exports (format versions 1.21-1.25): layouts, units, selection and damaged files."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

import ctcr_est.mocap as mc
from ctcr_est.errors import ConfigurationError, DataFileError

# A column group: (Type, Name, ID, kind, axes). Values are given per frame, per group.
RB = ("Rigid Body", "RB", "1", "Rotation", ["X", "Y", "Z", "W"])
RB_POS = ("Rigid Body", "RB", "1", "Position", ["X", "Y", "Z"])
RB_ERR = ("Rigid Body", "RB", "1", "Mean Marker Error", [""])
M1 = ("Marker", "Robot:Marker1", "1:1", "Position", ["X", "Y", "Z"])
M2 = ("Marker", "Robot:Marker2", "1:2", "Position", ["X", "Y", "Z"])
B1 = ("Marker", "Base:B1", "2:1", "Position", ["X", "Y", "Z"])
U1 = ("Marker", "Unlabeled 1000", "1000", "Position", ["X", "Y", "Z"])
RBM = ("Rigid Body Marker", "RB:Marker1", "1:1", "Position", ["X", "Y", "Z"])
RBM_Q = ("Rigid Body Marker", "RB:Marker1", "1:1", "Marker Quality", [""])


def fmt(v: float | None) -> str:
    return "" if v is None else f"{v:.6f}"


def motive_csv(
    path: Path,
    groups: list[tuple],
    values: list[list[list[float | None]]],
    *,
    version: str = "1.23",
    units: str = "Millimeters",
    frames: list[int] | None = None,
    times: list[float] | None = None,
    timecode: bool = False,
    parent: bool = False,
    header: bool = True,
    rate: float = 120.0,
) -> Path:
    """Write a Motive-style export: values[frame][group] lists the group's cells."""
    n = len(values)
    frames = list(range(n)) if frames is None else frames
    times = [f / rate for f in frames] if times is None else times
    lead = ["Frame", "Time (Seconds)"] + (["TimeCode"] if timecode else [])
    cols = {k: [] for k in ("type", "name", "id", "kind", "axis")}
    for typ, name, mid, kind, axes in groups:
        for ax in axes:
            cols["type"].append(typ)
            cols["name"].append(name)
            cols["id"].append(mid)
            cols["kind"].append(kind)
            cols["axis"].append(ax)
    pad = [""] * (len(lead) - 2)
    lines = []
    if header:
        lines.append(
            f"Format Version,{version},Take Name,Take 1,Take Notes,,Capture Frame Rate,"
            f"{rate:.6f},Export Frame Rate,{rate:.6f},Capture Start Time,2024-05-01 10.00.00.000 AM,"
            f"Capture Start Frame,17,Total Frames in Take,{n},Total Exported Frames,{n},"
            f"Rotation Type,Quaternion,Length Units,{units},Coordinate Space,Global"
        )
        lines.append("")
    lines.append(",".join(["", "Type", *pad, *cols["type"]]))
    lines.append(",".join(["", "Name", *pad, *cols["name"]]))
    lines.append(",".join(["", "ID", *pad, *cols["id"]]))
    if parent:
        lines.append(",".join(["", "Parent", *pad, *["" for _ in cols["id"]]]))
    lines.append(",".join(["", "", *pad, *cols["kind"]]))
    lines.append(",".join([*lead, *cols["axis"]]))
    for i in range(n):
        cells = [str(frames[i]), f"{times[i]:.6f}"]
        if timecode:
            cells.append(f"00:00:00:{i:02d}")
        for gvals in values[i]:
            cells += [fmt(v) for v in gvals]
        lines.append(",".join(cells))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def rb_cells(i: int) -> list[list[float | None]]:
    return [[0.0, 0.0, 0.0, 1.0], [100.0 + i, 200.0, 300.0], [0.0005]]


@pytest.mark.parametrize(
    ("version", "timecode", "parent"),
    [("1.21", False, False), ("1.22", True, False), ("1.23", False, False),
     ("1.24", True, False), ("1.25", False, True)],
)  # fmt: skip
def test_layouts_read_exactly(tmp_path: Path, version: str, timecode: bool, parent: bool) -> None:
    groups = [RB, RB_POS, RB_ERR, M1, RBM, RBM_Q, M2, U1]
    values = []
    for i in range(4):
        values.append(
            [*rb_cells(i), [1.0 + i, 2.0, 3.0], [9.0, 9.0, 9.0], [0.9],
             [4.0, 5.0 + i, 6.0], [-7.0, 8.5, 0.25 * i]]
        )  # fmt: skip
    path = motive_csv(
        tmp_path / f"v{version}.csv", groups, values, version=version,
        timecode=timecode, parent=parent,
    )  # fmt: skip
    traj = mc.read_motive_csv(path)
    assert traj.labels == ("Robot:Marker1", "Robot:Marker2", "Unlabeled 1000")
    assert traj.positions.shape == (4, 3, 3)
    np.testing.assert_allclose(traj.times, np.arange(4) / 120.0, atol=1e-6)
    np.testing.assert_allclose(traj.positions[2, 0], [0.003, 0.002, 0.003], rtol=1e-12)
    np.testing.assert_allclose(traj.positions[3, 1], [0.004, 0.008, 0.006], rtol=1e-12)
    np.testing.assert_allclose(traj.positions[1, 2], [-0.007, 0.0085, 0.00025], rtol=1e-12)
    src = traj.source
    assert src["format_version"] == version
    assert src["has_timecode"] is timecode
    assert src["export_frame_rate"] == 120.0
    assert traj.frame_rate == 120.0
    assert src["original_units"] == "Millimeters"
    assert src["skipped_columns"]["Rigid Body Rotation"] == 4
    assert src["skipped_columns"]["Rigid Body Position"] == 3
    assert src["missing_cells"] == 0
    assert ("parents" in src) is parent


@pytest.mark.parametrize(("units", "scale"), [("Meters", 1.0), ("Centimeters", 0.01),
                                               ("Millimeters", 0.001)])  # fmt: skip
def test_length_units_converted(tmp_path: Path, units: str, scale: float) -> None:
    path = motive_csv(tmp_path / "u.csv", [M1], [[[1.5, -2.0, 4.0]], [[1.0, 1.0, 1.0]]],
                      units=units)  # fmt: skip
    traj = mc.read_markers(path)
    np.testing.assert_allclose(traj.positions[0, 0], np.array([1.5, -2.0, 4.0]) * scale)
    assert traj.source["length_scale_to_m"] == scale


def test_unknown_unit_rejected(tmp_path: Path) -> None:
    path = motive_csv(tmp_path / "u.csv", [M1], [[[1.0, 2.0, 3.0]]], units="Inches")
    with pytest.raises(DataFileError, match="Inches"):
        mc.read_motive_csv(path)


def test_start_frame_and_time_kept(tmp_path: Path) -> None:
    frames = [500, 501, 503]
    path = motive_csv(tmp_path / "s.csv", [M1], [[[1, 2, 3]]] * 3, frames=frames)
    traj = mc.read_motive_csv(path)
    np.testing.assert_allclose(traj.times, np.array(frames) / 120.0, atol=1e-6)
    assert traj.source["first_frame"] == 500
    assert traj.source["last_frame"] == 503
    assert traj.source["frame_gaps"] == 1


def test_empty_cells_are_missing_and_empty_frames_counted(tmp_path: Path) -> None:
    values = [
        [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
        [[None, None, None], [4.0, 5.0, 6.0]],
        [[None, None, None], [None, None, None]],
        [[1.0, None, 3.0], [4.0, 5.0, 6.0]],  # a partial triplet -> missing
    ]
    traj = mc.read_motive_csv(motive_csv(tmp_path / "e.csv", [M1, M2], values))
    assert traj.positions.shape == (4, 2, 3)
    assert np.isnan(traj.positions[1, 0]).all() and np.isfinite(traj.positions[1, 1]).all()
    assert np.isnan(traj.positions[2]).all()
    assert np.isnan(traj.positions[3, 0]).all()
    assert traj.source["empty_frames"] == 1
    assert traj.source["missing_cells"] == 4
    assert traj.source["partial_triplets"] == 1


def test_selection_options(tmp_path: Path) -> None:
    groups = [M1, B1, U1, RB, RBM]
    row = [[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [3.0, 3.0, 3.0], [0, 0, 0, 1], [4.0, 4.0, 4.0]]
    path = motive_csv(tmp_path / "sel.csv", groups, [row, row])
    assert mc.read_motive_csv(path).labels == ("Robot:Marker1", "Base:B1", "Unlabeled 1000")
    assert mc.read_motive_csv(path, marker_sets=["Base"], unlabeled=False).labels == ("Base:B1",)
    assert mc.read_motive_csv(path, marker_sets=[]).labels == ("Unlabeled 1000",)
    assert mc.read_motive_csv(path, label_prefix="Robot:").labels == ("Robot:Marker1",)
    t = mc.read_motive_csv(path, rigid_body_markers=True, unlabeled=False, marker_sets=["RB"])
    assert t.labels == ("RB:Marker1 [rigid body]",)
    np.testing.assert_allclose(t.positions[0, 0], [0.004] * 3)
    with pytest.raises(ConfigurationError, match="Nope"):
        mc.read_motive_csv(path, marker_sets=["Nope"])
    with pytest.raises(ConfigurationError, match="keeps no marker"):
        mc.read_motive_csv(path, label_prefix="zzz")
    with pytest.raises(ConfigurationError, match="bogus"):
        mc.read_markers(path, bogus=1)


def test_no_header_information_names_the_export_option(tmp_path: Path) -> None:
    path = motive_csv(tmp_path / "nh.csv", [M1], [[[1, 2, 3]]], header=False)
    with pytest.raises(DataFileError, match="Header information"):
        mc.read_motive_csv(path)


def test_truncated_last_row_dropped_and_counted(tmp_path: Path, caplog) -> None:
    path = motive_csv(tmp_path / "t.csv", [M1, M2], [[[1, 2, 3], [4, 5, 6]]] * 3)
    text = path.read_text().rstrip("\n")
    path.write_text(text[: text.rfind(",") - 3])  # cut the last row mid-way
    with caplog.at_level(logging.WARNING):
        traj = mc.read_motive_csv(path)
    assert len(traj) == 2
    assert traj.source["dropped_partial_rows"] == 1
    assert "truncated" in caplog.text
    with pytest.raises(DataFileError, match=r"line 10 .*truncated"):
        mc.read_motive_csv(path, partial_last_row="error")


def test_short_row_mid_file_names_the_line(tmp_path: Path) -> None:
    path = motive_csv(tmp_path / "m.csv", [M1, M2], [[[1, 2, 3], [4, 5, 6]]] * 3)
    lines = path.read_text().splitlines()
    lines[8] = ",".join(lines[8].split(",")[:5])
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFileError, match="line 9 "):
        mc.read_motive_csv(path)


def test_marker_count_change_names_the_line(tmp_path: Path) -> None:
    path = motive_csv(tmp_path / "c.csv", [M1], [[[1, 2, 3]]] * 3)
    lines = path.read_text().splitlines()
    lines[9] += ",7.0,8.0,9.0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFileError, match=r"line 10 .*number of markers changed"):
        mc.read_motive_csv(path)


def test_time_going_backwards_names_the_frame(tmp_path: Path) -> None:
    path = motive_csv(tmp_path / "b.csv", [M1], [[[1, 2, 3]]] * 3, frames=[10, 11, 12],
                      times=[0.5, 0.6, 0.55])  # fmt: skip
    with pytest.raises(DataFileError, match="frame 12"):
        mc.read_motive_csv(path)


def test_unparsable_cell_names_line_and_marker(tmp_path: Path) -> None:
    path = motive_csv(tmp_path / "x.csv", [M1], [[[1, 2, 3]]] * 2)
    path.write_text(path.read_text().replace("2.000000", "2.0a0000", 1))
    with pytest.raises(DataFileError, match=r"line 8, column 4 \('Robot:Marker1' Y\)"):
        mc.read_motive_csv(path)

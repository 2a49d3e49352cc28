"""MarkerTrajectory, its npz format, read_markers dispatch, C3D via ezc3d and replaying sources."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import ctcr_est.mocap as mc
from ctcr_est.errors import ConfigurationError, DataFileError, MeasurementError


def make_traj(seed: int = 0, T: int = 6, K: int = 4) -> mc.MarkerTrajectory:
    rng = np.random.default_rng(seed)
    pos = rng.normal(scale=0.05, size=(T, K, 3))
    pos[2, 1] = np.nan
    times = 3.0 + np.arange(T) / 100.0
    return mc.MarkerTrajectory(
        times, pos, [f"m{k}" for k in range(K)], {"export_frame_rate": 100.0}
    )


def test_trajectory_basics() -> None:
    tr = make_traj()
    assert len(tr) == 6 and tr.n_markers == 4
    assert tr.frame_rate == 100.0
    assert tr.missing.sum() == 1
    assert not tr.positions.flags.writeable
    sl = tr.slice(1, 4)
    assert len(sl) == 3 and sl.times[0] == tr.times[1] and sl.source["slice"] == [1, 4, 1]
    assert len(tr.between(3.015, 3.035)) == 2
    sel = tr.select(["m2", "m0"])
    np.testing.assert_array_equal(sel.positions[:, 1], tr.positions[:, 0])
    with pytest.raises(ConfigurationError, match="'zz'"):
        tr.select(["zz"])
    no_rate = mc.MarkerTrajectory(tr.times, tr.positions, tr.labels)
    assert no_rate.frame_rate == pytest.approx(100.0)


def test_trajectory_validation() -> None:
    tr = make_traj()
    with pytest.raises(MeasurementError, match="strictly increasing: frame 3"):
        t = tr.times.copy()
        t[3] = t[2]
        mc.MarkerTrajectory(t, tr.positions, tr.labels)
    with pytest.raises(MeasurementError, match=r"shape \(T, K, 3\)"):
        mc.MarkerTrajectory(tr.times, tr.positions[:, :, :2], tr.labels)
    with pytest.raises(MeasurementError, match="labels has 3"):
        mc.MarkerTrajectory(tr.times, tr.positions, tr.labels[:3])
    with pytest.raises(MeasurementError, match="unique"):
        mc.MarkerTrajectory(tr.times, tr.positions, ["a", "b", "a", "c"])
    bad = tr.positions.copy()
    bad[0, 0, 1] = np.nan
    with pytest.raises(MeasurementError, match=r"positions\[0, 0\].*partly NaN"):
        mc.MarkerTrajectory(tr.times, bad, tr.labels)
    bad[0, 0] = [np.inf, 0, 0]
    with pytest.raises(MeasurementError, match="finite"):
        mc.MarkerTrajectory(tr.times, bad, tr.labels)


def test_npz_round_trip(tmp_path: Path) -> None:
    tr = make_traj(seed=3)
    out = tr.to_npz(tmp_path / "sub" / "take")
    assert out.name == "take.npz"
    back = mc.read_markers(out)
    np.testing.assert_array_equal(back.times, tr.times)
    np.testing.assert_array_equal(back.positions, tr.positions)  # NaN compares equal here
    assert back.labels == tr.labels
    assert back.source["export_frame_rate"] == 100.0
    assert not list(tmp_path.glob("sub/.*tmp"))  # atomic write left nothing behind


def test_npz_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "x.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(DataFileError, match="cannot read"):
        mc.read_markers(p)
    np.savez(tmp_path / "y.npz", times=np.zeros(2))
    with pytest.raises(DataFileError, match="missing keys"):
        mc.read_markers(tmp_path / "y.npz")
    with pytest.raises(DataFileError, match="does not exist"):
        mc.read_markers(tmp_path / "none.npz")


def test_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(DataFileError, match=r"'\.trc'"):
        mc.read_markers(tmp_path / "take.trc")


def test_c3d_round_trip(tmp_path: Path) -> None:
    ezc3d = pytest.importorskip("ezc3d")
    rng = np.random.default_rng(7)
    T, K = 5, 3
    xyz_mm = rng.uniform(-500, 500, size=(T, K, 3))
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [200.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("Robot:M1", "Robot:M2", "Robot:M3")
    pts = np.ones((4, K, T))
    pts[:3] = np.transpose(xyz_mm, (2, 1, 0))
    pts[:3, 2, 4] = 0.0  # an all-zero point: a gap
    c["data"]["points"] = pts
    residuals = np.zeros((1, K, T))
    residuals[0, 1, 2] = -1.0  # negative residual: missing
    c["data"]["meta_points"] = {"residuals": residuals, "camera_masks": np.zeros((7, K, T), bool)}
    c.add_parameter("POINT", "UNITS", "mm")
    path = tmp_path / "take.c3d"
    c.write(str(path))

    tr = mc.read_markers(path)
    assert tr.labels == ("Robot:M1", "Robot:M2", "Robot:M3")
    assert tr.positions.shape == (T, K, 3)
    np.testing.assert_allclose(tr.times, np.arange(T) / 200.0)
    expect = xyz_mm / 1000.0
    expect[2, 1] = np.nan
    expect[4, 2] = np.nan
    np.testing.assert_allclose(tr.positions, expect, rtol=1e-6, atol=1e-7)  # float32 in file
    assert tr.source["original_units"] == "mm" and tr.source["frame_rate"] == 200.0
    assert tr.source["missing_cells"] == 2
    kept = mc.read_markers(path, zero_is_missing=False)
    np.testing.assert_allclose(kept.positions[4, 2], [0.0, 0.0, 0.0])


def test_trajectory_source_replay_and_realtime() -> None:
    tr = make_traj(T=5)
    with mc.TrajectorySource(tr) as src:
        assert isinstance(src, mc.MarkerSource)
        frames = list(src)
    assert [f.time_s for f in frames] == list(tr.times)
    np.testing.assert_array_equal(frames[3].positions, tr.positions[3])
    assert frames[0].labels == tr.labels

    now = [0.0]
    slept: list[float] = []

    def sleep(dt: float) -> None:
        slept.append(dt)
        now[0] += dt

    src = mc.TrajectorySource(tr, realtime=True, speed=2.0, clock=lambda: now[0], sleep=sleep)
    times = [f.time_s for f in src]
    assert len(times) == 5
    np.testing.assert_allclose(slept, [0.005] * 4)  # 10 ms frames at double speed
    src = mc.TrajectorySource(tr)
    it = iter(src)
    next(it)
    src.close()
    assert list(it) == []


def test_record_collects_varying_labels() -> None:
    frames = [
        mc.MarkerFrame(0.0, np.array([[0.0, 0.0, 1.0]]), ("a",)),
        mc.MarkerFrame(0.1, np.array([[0.0, 0.0, 2.0], [1.0, 1.0, 1.0]]), ("a", "b")),
        mc.MarkerFrame(0.1, np.array([[9.0, 9.0, 9.0]]), ("a",)),  # repeated time: dropped
        mc.MarkerFrame(0.2, np.array([[2.0, 2.0, 2.0]]), ("b",)),
    ]

    class ListSource:
        def __iter__(self):
            return iter(frames)

    tr = mc.record(ListSource(), note="x")
    assert tr.labels == ("a", "b") and tr.positions.shape == (3, 2, 3)
    assert np.isnan(tr.positions[0, 1]).all() and np.isnan(tr.positions[2, 0]).all()
    assert tr.source["dropped_frames"] == 1 and tr.source["note"] == "x"
    assert len(mc.record(ListSource(), max_frames=2)) == 2

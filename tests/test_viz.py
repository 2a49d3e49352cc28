"""ctcr_est.viz: log to a .rrd, read it back with rerun's chunk reader, check paths and counts."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est import viz

rrc = pytest.importorskip("rerun.chunk")

Q = ce.Configuration(alpha=(0.0, 0.5), beta=(-0.02, -0.01))
LOADS = ce.GaussianLoads(ax=[0.6, -0.3], ay=[-0.2, 0.4], mu=[0.06, 0.12], c=[1000.0, 1000.0])
K = 12


@pytest.fixture(scope="module")
def scene() -> dict[str, Any]:
    """One solved shape (the only forward solve of this file) and a matching estimate."""
    robot = ce.load_robot("paper_2tube")
    shape = ce.solve_shape(robot, Q, LOADS, method="shooting")
    s = np.linspace(0.0, shape.length, 50)
    f_body = LOADS.profile(s)
    f_world = np.einsum("nij,nj->ni", shape.frames(s)[:, :, :2], f_body)
    s_markers = np.linspace(shape.length / K, shape.length, K)
    predicted = shape.position(s_markers)
    est = ce.ForceEstimate(
        s=s,
        f_body=f_body,
        f_world=f_world,
        loads=LOADS,
        mode="ipopt",
        converged=True,
        residual=0.0,
        elapsed_s=0.0,
        markers_model=predicted,
    )
    rng = np.random.default_rng(1)
    measured = predicted + rng.normal(scale=2e-4, size=predicted.shape)
    measured[3] = np.nan
    return {"robot": robot, "shape": shape, "est": est, "measured": measured}


def _read(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Entity path (without the leading '/') -> temporal rows sorted by frame; static rows under
    the key ``'static:' + path``."""
    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for chunk in rrc.RrdReader(str(path)).store().stream():
        batch = chunk.to_record_batch()
        cols = {}
        for name in batch.schema.names:
            if name in ("log_time", "rerun.controls.RowId"):
                continue
            column = batch.column(name)
            if name == "time":  # duration[ns] -> seconds
                cols[name] = [ns / 1e9 for ns in column.cast("int64").to_pylist()]
            else:
                cols[name] = column.to_pylist()
        entity = chunk.entity_path.lstrip("/")
        key = f"static:{entity}" if chunk.is_static else entity
        for k in range(chunk.num_rows):
            rows[key].append({name: values[k] for name, values in cols.items()})
    for key in rows:
        if not key.startswith("static:"):
            rows[key].sort(key=lambda row: row["frame"])
    return dict(rows)


def _log_frames(path: Path, scene: dict[str, Any], n_frames: int = 3) -> None:
    rec = viz.open_recording(path, application_id="ctcr-est-test")
    assert rec is not None
    est = scene["est"]
    for i in range(n_frames):
        viz.log_frame(
            rec,
            i,
            0.05 * i,
            scene["robot"],
            Q,
            scene["shape"],
            scene["measured"],
            estimate=est,
            tracked=0.5 * est.f_body * (i + 1),  # body components, (50, 2)
            truth=est.f_world,  # world vectors, (50, 3)
        )
    viz.close_recording(rec)  # rec stays referenced: the footer must come from closing


def test_rrd_paths_frames_and_counts(tmp_path: Path, scene: dict[str, Any]) -> None:
    path = tmp_path / "out" / "run.rrd"
    _log_frames(path, scene, n_frames=3)
    assert path.stat().st_size > 0
    rows = _read(path)
    temporal = {key for key in rows if not key.startswith("static:") and key != "__properties"}
    kinds = ("estimate", "tracked", "truth")
    expected = {
        "robot/backbone",
        "robot/tubes/tube_1",
        "robot/tubes/tube_2",
        "robot/markers/measured",
        "robot/markers/predicted",
        "robot/markers/residual",
        *(f"robot/forces/{k}" for k in kinds),
        *(f"force/resultant/{k}" for k in kinds),
        *(f"force/centroid_mm/{k}" for k in kinds),
    }
    assert temporal == expected
    for entity in expected:
        assert [row["frame"] for row in rows[entity]] == [0, 1, 2], entity
        times = [row["time"] for row in rows[entity]]
        np.testing.assert_allclose(times, [0.0, 0.05, 0.1], atol=1e-9)

    measured = rows["robot/markers/measured"][0]["Points3D:positions"]
    assert len(measured) == K - 1  # the NaN row is skipped
    np.testing.assert_allclose(
        measured[3], scene["measured"][4], atol=1e-6
    )  # rows after the gap shift up
    assert len(rows["robot/markers/predicted"][0]["Points3D:positions"]) == K
    assert len(rows["robot/markers/residual"][0]["LineStrips3D:strips"]) == K - 1
    for k in kinds:
        row = rows[f"robot/forces/{k}"][0]
        assert len(row["Arrows3D:origins"]) == 50
        assert len(row["Arrows3D:vectors"]) == 50


def test_tubes_cover_their_arc_length_with_real_radii(
    tmp_path: Path, scene: dict[str, Any]
) -> None:
    path = tmp_path / "tubes.rrd"
    _log_frames(path, scene, n_frames=1)
    rows = _read(path)
    robot, shape = scene["robot"], scene["shape"]
    for i, (tube, beta) in enumerate(zip(robot.tubes, Q.beta), start=1):
        row = rows[f"robot/tubes/tube_{i}"][0]
        strips = row["LineStrips3D:strips"]
        assert len(strips) == 1  # one strip per tube
        pts = np.asarray(strips[0])
        np.testing.assert_allclose(pts[0], shape.p[0], atol=1e-6)
        np.testing.assert_allclose(pts[-1], shape.position(tube.L + beta)[0], atol=1e-6)
        assert row["LineStrips3D:radii"] == [pytest.approx(tube.d_out / 2, rel=1e-6)]
    # tube 2 ends well before the tip; tube 1 reaches it
    end2 = np.asarray(rows["robot/tubes/tube_2"][0]["LineStrips3D:strips"][0])[-1]
    assert np.linalg.norm(end2 - shape.tip) > 0.03
    colours = {rows[f"robot/tubes/tube_{i}"][0]["LineStrips3D:colors"][0] for i in (1, 2)}
    assert len(colours) == 2


def test_force_arrows_scale_is_fixed_per_recording(tmp_path: Path, scene: dict[str, Any]) -> None:
    path = tmp_path / "forces.rrd"
    _log_frames(path, scene, n_frames=2)
    rows = _read(path)
    shape, est = scene["shape"], scene["est"]
    S = shape.length
    # frame 0: the largest of the three profiles (the estimate = truth) spans 20 % of S
    frame0 = {
        k: np.asarray(rows[f"robot/forces/{k}"][0]["Arrows3D:vectors"])
        for k in ("estimate", "truth", "tracked")
    }
    longest = max(np.linalg.norm(v, axis=1).max() for v in frame0.values())
    assert longest == pytest.approx(viz.ARROW_FRACTION * S, rel=1e-5)
    scale = longest / np.linalg.norm(est.f_world, axis=1).max()
    np.testing.assert_allclose(frame0["estimate"], est.f_world * scale, atol=1e-7)
    np.testing.assert_allclose(frame0["truth"], est.f_world * scale, atol=1e-7)
    origins = np.asarray(rows["robot/forces/estimate"][0]["Arrows3D:origins"])
    np.testing.assert_allclose(origins, shape.position(est.s), atol=1e-6)
    # the tracked profile doubles from frame 0 to 1 and so do its arrows (same scale)
    t0 = np.linalg.norm(frame0["tracked"], axis=1)
    t1 = np.linalg.norm(np.asarray(rows["robot/forces/tracked"][1]["Arrows3D:vectors"]), axis=1)
    np.testing.assert_allclose(t1, 2 * t0, rtol=1e-5, atol=1e-9)
    # body components were rotated into the world frame
    np.testing.assert_allclose(frame0["tracked"], 0.5 * est.f_world * scale, atol=1e-7)
    colours = {rows[f"robot/forces/{k}"][0]["Arrows3D:colors"][0] for k in frame0}
    assert len(colours) == 3


def test_scalars_are_resultant_and_centroid(tmp_path: Path, scene: dict[str, Any]) -> None:
    path = tmp_path / "scalars.rrd"
    _log_frames(path, scene, n_frames=2)
    rows = _read(path)
    est = scene["est"]
    res = [row["Scalars:scalars"][0] for row in rows["force/resultant/estimate"]]
    np.testing.assert_allclose(res, [np.linalg.norm(est.resultant)] * 2, rtol=1e-9)
    cen = [row["Scalars:scalars"][0] for row in rows["force/centroid_mm/estimate"]]
    np.testing.assert_allclose(cen, [1000 * est.centroid] * 2, rtol=1e-9)
    assert 0 < cen[0] < 1000 * scene["shape"].length
    tracked = [row["Scalars:scalars"][0] for row in rows["force/resultant/tracked"]]
    np.testing.assert_allclose(tracked, np.array([0.5, 1.0]) * res[0], rtol=1e-9)
    styled = rows["static:force/resultant/truth"][0]
    assert styled["SeriesLines:names"] == ["|F| truth (N)"]


def test_first_zero_profile_fixes_no_scale(tmp_path: Path, scene: dict[str, Any]) -> None:
    rec = viz.open_recording(tmp_path / "zero.rrd")
    shape, est = scene["shape"], scene["est"]
    assert viz.log_forces(rec, shape, np.zeros((50, 3)), "truth") is None
    used = viz.log_forces(rec, shape, est, "estimate")
    peak = np.linalg.norm(est.f_world, axis=1).max()
    assert used == pytest.approx(viz.ARROW_FRACTION * shape.length / peak)
    assert viz.log_forces(rec, shape, 3 * est.f_world, "truth") == used
    assert viz.log_forces(rec, shape, est, "estimate", scale=0.01) == 0.01
    viz.set_force_scale(rec, 0.02)
    assert viz.log_forces(rec, shape, est, "estimate") == 0.02
    # origins may be given directly
    origins = shape.position(est.s)
    assert viz.log_forces(rec, origins, est.f_world, "estimate", s=est.s) == 0.02


def test_none_recording_does_nothing_but_still_checks(scene: dict[str, Any]) -> None:
    robot, shape, est = scene["robot"], scene["shape"], scene["est"]
    viz.log_frame(None, 0, 0.0, robot, Q, shape, scene["measured"], estimate=est)
    viz.log_robot(None, robot, Q, shape)
    viz.log_markers(None, scene["measured"])
    assert viz.log_forces(None, shape, est) is None
    viz.log_scalars(None, est, "truth")
    with pytest.raises(ce.MeasurementError, match="measured"):
        viz.log_markers(None, np.zeros((4, 2)))


def test_bad_input_raises_naming_the_field(tmp_path: Path, scene: dict[str, Any]) -> None:
    robot, shape, est = scene["robot"], scene["shape"], scene["est"]
    bad = scene["measured"].copy()
    bad[0, 1] = np.nan
    with pytest.raises(ce.MeasurementError, match=r"measured\[0\]"):
        viz.log_markers(None, bad)
    with pytest.raises(ce.MeasurementError, match="predicted"):
        viz.log_markers(None, scene["measured"], scene["measured"][:5])
    with pytest.raises(ce.ConfigurationError, match="kind"):
        viz.log_forces(None, shape, est, "forces/estimate")
    with pytest.raises(ce.LoadError, match="Shape"):
        viz.log_forces(None, shape.position(est.s), est.f_body, s=est.s)
    with pytest.raises(ce.LoadError, match=r"force\[2\]"):
        f = est.f_world.copy()
        f[2, 0] = np.inf
        viz.log_forces(None, shape, f)
    with pytest.raises(ce.ConfigurationError, match="scale"):
        viz.log_forces(None, shape, est, scale=-1.0)
    other_q = ce.Configuration(alpha=(0.0, 0.5), beta=(0.0, 0.0))
    with pytest.raises(ce.ConfigurationError, match="another configuration"):
        viz.log_robot(None, robot, other_q, shape)
    with pytest.raises(ce.ConfigurationError, match="frame"):
        viz.set_frame(None, 1.5, 0.0)  # type: ignore[arg-type]
    with pytest.raises(ce.ConfigurationError, match="time_s"):
        viz.set_frame(None, 1, float("nan"))


def test_close_recording_completes_file_while_stream_alive(tmp_path: Path) -> None:
    """flush() alone leaves an .rrd without its footer; close_recording writes it."""
    rec = viz.open_recording(tmp_path / "alive.rrd")
    viz.set_frame(rec, 0, 0.0)
    rec.log("robot/probe", __import__("rerun").Points3D([[0.0, 0.0, 0.0]]))
    viz.close_recording(rec)
    paths = {c.entity_path for c in rrc.RrdReader(str(tmp_path / "alive.rrd")).store().stream()}
    assert "/robot/probe" in paths
    viz.close_recording(None)  # nothing to close


def test_open_recording(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert viz.open_recording() is None  # nothing to record to
    with pytest.raises(ce.ConfigurationError, match=r"\.rrd"):
        viz.open_recording(tmp_path / "run.txt")
    monkeypatch.setattr(viz.shutil, "which", lambda name: None)
    with pytest.raises(ce.ConfigurationError, match="viewer"):
        viz.open_recording(tmp_path / "run.rrd", spawn=True)
    assert not (tmp_path / "run.rrd").exists()


def test_open_recording_spawn_tees_viewer_and_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With spawn=True the stream goes to the viewer and the file (no viewer started here)."""
    import rerun as rr

    calls: dict[str, Any] = {}
    monkeypatch.setattr(viz.shutil, "which", lambda name: "/usr/bin/rerun")
    monkeypatch.setattr(
        rr.RecordingStream, "spawn", lambda self, **kw: calls.setdefault("spawn", kw)
    )
    monkeypatch.setattr(
        rr.RecordingStream, "set_sinks", lambda self, *sinks: calls.setdefault("sinks", sinks)
    )
    rec = viz.open_recording(tmp_path / "tee.rrd", spawn=True)
    assert rec is not None
    assert calls["spawn"] == {"connect": False}
    kinds = sorted(type(sink).__name__ for sink in calls["sinks"])
    assert kinds == ["FileSink", "GrpcSink"]

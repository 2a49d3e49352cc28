"""Registration (tracker -> base frame) and assignment of unlabeled points to backbone slots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import ctcr_est.mocap as mc
from ctcr_est.errors import ConfigurationError, MeasurementError


def random_transform(rng: np.random.Generator) -> mc.RigidTransform:
    R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    return mc.RigidTransform(R, rng.uniform(-1, 1, 3))


def test_fit_recovers_transform_and_reports_rms() -> None:
    rng = np.random.default_rng(1)
    T = random_transform(rng)
    base = rng.uniform(-0.1, 0.1, size=(5, 3))
    tracker = T.inverse().apply(base)
    reg = mc.RigidTransform.fit(tracker, base)
    np.testing.assert_allclose(reg.transform.R, T.R, atol=1e-10)
    np.testing.assert_allclose(reg.transform.t, T.t, atol=1e-10)
    assert reg.rms < 1e-12
    noisy = tracker + rng.normal(scale=1e-4, size=tracker.shape)
    noisy[4] = np.nan  # a base marker not seen
    reg = mc.RigidTransform.fit(noisy, base, labels=list("abcde"))
    assert 1e-5 < reg.rms < 3e-4
    assert np.isnan(reg.residuals[4]) and np.isfinite(reg.residuals[:4]).all()


def test_fit_rejects_too_few_or_collinear() -> None:
    base = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]])
    with pytest.raises(MeasurementError, match="collinear"):
        mc.RigidTransform.fit(base, base)
    pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [np.nan] * 3])
    with pytest.raises(MeasurementError, match="at least 3"):
        mc.RigidTransform.fit(pts[[0, 1, 3]], pts[[0, 1, 2]])


def test_toml_matrix_and_quaternion(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    T = random_transform(rng)
    path = T.to_toml(tmp_path / "reg.toml", description="lab A")
    back = mc.RigidTransform.from_toml(path)
    np.testing.assert_allclose(back.R, T.R, atol=1e-15)
    np.testing.assert_allclose(back.t, T.t, atol=1e-15)
    q = Rotation.from_matrix(T.R).as_quat()  # x, y, z, w
    (tmp_path / "q.toml").write_text(
        f"quaternion = {[float(v) for v in q]}\nquaternion_order = 'xyzw'\n"
        "translation = [10.0, -20.0, 5.0]\nunits = 'mm'\n"
    )
    Tq = mc.RigidTransform.from_toml(tmp_path / "q.toml")
    np.testing.assert_allclose(Tq.R, T.R, atol=1e-12)
    np.testing.assert_allclose(Tq.t, [0.01, -0.02, 0.005])
    (tmp_path / "bad.toml").write_text("rotaton = [[1,0,0],[0,1,0],[0,0,1]]\ntranslation=[0,0,0]\n")
    with pytest.raises(ConfigurationError, match="rotaton"):
        mc.RigidTransform.from_toml(tmp_path / "bad.toml")
    (tmp_path / "skew.toml").write_text(
        "rotation = [[1,0,0],[0,1,0],[0,0,-1]]\ntranslation=[0,0,0]\n"
    )
    with pytest.raises(ConfigurationError, match="det"):
        mc.RigidTransform.from_toml(tmp_path / "skew.toml")


def test_apply_to_trajectory_keeps_nan() -> None:
    rng = np.random.default_rng(3)
    T = random_transform(rng)
    pos = rng.normal(size=(4, 2, 3))
    pos[1, 0] = np.nan
    tr = mc.MarkerTrajectory(np.arange(4.0), pos, ["a", "b"])
    out = T.apply(tr)
    np.testing.assert_allclose(out.positions[2, 1], T.R @ pos[2, 1] + T.t)
    assert np.isnan(out.positions[1, 0]).all()
    assert out.source["registration"]["t"] == T.t.tolist()
    np.testing.assert_allclose((T.inverse() @ T).R, np.eye(3), atol=1e-12)


def test_register_from_trajectory() -> None:
    rng = np.random.default_rng(4)
    T = random_transform(rng)
    base = {"B1": [0.0, 0.0, 0.0], "B2": [0.1, 0.0, 0.0], "B3": [0.0, 0.08, 0.0]}
    pts = T.inverse().apply(np.array(list(base.values())))
    pos = np.repeat(pts[None], 3, axis=0)
    pos[0, 1] = np.nan
    tr = mc.MarkerTrajectory([0.0, 0.1, 0.2], pos, list(base))
    reg = mc.register_from_trajectory(tr, base)
    np.testing.assert_allclose(reg.transform.R, T.R, atol=1e-9)
    assert reg.rms < 1e-9


def test_assign_markers_with_ghosts_and_missing() -> None:
    pred = np.array([[0, 0, 0.01], [0, 0, 0.02], [0, 0, 0.03], [0, 0, 0.04]], dtype=float)
    pts = np.array(
        [
            [0.0005, 0, 0.0302],  # slot 2
            [0.2, 0.2, 0.2],  # ghost far away
            [0, 0.0004, 0.0098],  # slot 0
            [np.nan] * 3,  # ignored
            [0, 0, 0.0405],  # slot 3
            [0, 0, 0.0207],  # slot 1 (0.7 mm off) -- competes with nothing
        ]
    )
    a = mc.assign_markers(pts, pred, gate=0.003)
    np.testing.assert_array_equal(a.indices, [2, 5, 0, 4])
    assert (a.assigned, a.dropped, a.ghosts) == (4, 0, 1)
    a = mc.assign_markers(pts[[0, 1, 2]], pred, gate=0.003)
    np.testing.assert_array_equal(a.indices, [2, -1, 0, -1])
    assert (a.assigned, a.dropped, a.ghosts) == (2, 2, 1)
    assert np.isnan(a.positions[1]).all()
    # Hungarian, not greedy: p0 is nearest to slot 0 but must go to slot 1 to fill both.
    two = mc.assign_markers([[0, 0, 0.012], [0, 0, 0.005]], pred[:2], gate=0.009)
    np.testing.assert_array_equal(two.indices, [1, 0])
    with pytest.raises(ConfigurationError, match="gate"):
        mc.assign_markers(pts, pred, gate=0.0)


def test_order_along_backbone() -> None:
    rng = np.random.default_rng(5)
    s = np.linspace(0.01, 0.12, 12)
    backbone = np.stack([0.2 * s**2, np.zeros_like(s), s], axis=1)
    ghost = np.array([[0.3, 0.3, 0.3]])
    pts = np.concatenate([backbone, ghost])[rng.permutation(13)]
    a = mc.order_along_backbone(pts, 12, max_step=0.03)
    np.testing.assert_allclose(a.positions, backbone)
    assert (a.assigned, a.dropped, a.ghosts) == (12, 0, 1)
    # With slot arc lengths, a missing middle marker leaves a hole instead of shifting.
    missing = np.delete(backbone, 5, axis=0)
    a = mc.order_along_backbone(missing, 12, s_slots=s)
    assert np.isnan(a.positions[5]).all()
    np.testing.assert_allclose(a.positions[6:], backbone[6:])


def test_assign_trajectory_tracks_shuffled_points() -> None:
    rng = np.random.default_rng(6)
    T, K = 30, 6
    s = np.linspace(0.02, 0.12, K)
    frames, truth = [], []
    for i in range(T):
        bend = 0.5 + 0.02 * i
        p = np.stack([bend * s**2, 0.1 * bend * s**2, s], axis=1)
        truth.append(p)
        q = p.copy()
        if i == 10:
            q = np.delete(q, 2, axis=0)  # a dropout
        q = np.concatenate([q, rng.uniform(0.2, 0.3, size=(1, 3))])  # a ghost every frame
        q = q[rng.permutation(len(q))]
        pad = np.full((K + 2, 3), np.nan)
        pad[: len(q)] = q
        frames.append(pad)
    tr = mc.MarkerTrajectory(
        np.arange(T) / 100.0, np.array(frames), [f"u{j}" for j in range(K + 2)]
    )
    out = mc.assign_trajectory(tr, K, gate=0.005, s_slots=s)
    expect = np.array(truth)
    expect[10, 2] = np.nan
    np.testing.assert_allclose(out.positions, expect)
    totals = out.source["assignment"]
    assert totals["assigned"] == T * K - 1
    assert totals["dropped"] == 1
    assert totals["ghosts"] == T
    assert totals["initialised_frames"] == 1
    assert out.labels[0] == "slot_1"

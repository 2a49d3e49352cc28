"""Simulated recordings of a sliding contact: truth, forward-model markers, noise and sources."""

from __future__ import annotations

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est.mocap import MarkerSource, record
from ctcr_est.mocap.simulate import (
    GHOST_DISTANCE,
    RotationSweep,
    SimulatedSource,
    SlidingContact,
    simulate_recording,
)

DURATION, RATE, EVERY = 2.0, 60.0, 0.5  # 120 frames, 5 key frames


@pytest.fixture(scope="module")
def robot() -> ce.Robot:
    return ce.load_robot("paper_2tube")


@pytest.fixture(scope="module")
def sim(robot: ce.Robot) -> tuple[ce.MarkerTrajectory, object]:
    q = robot.default_configuration()
    return simulate_recording(
        robot, q, DURATION, RATE, solve_every=EVERY, dropout=0.05, ghost_rate=0.01, seed=3
    )


def test_shapes_labels_and_truth_profile(sim, robot) -> None:
    traj, truth = sim
    T, K = 120, 12
    S = robot.length(robot.default_configuration())
    assert traj.positions.shape == (T, K, 3) and len(truth) == T
    assert traj.labels == tuple(f"slot_{k + 1}" for k in range(K))
    np.testing.assert_allclose(traj.times, np.arange(T) / RATE)
    assert traj.frame_rate == RATE
    assert truth.f_body.shape == (T, 50, 2) and truth.loads.shape == (T, 1, 4)
    assert truth.q.shape == (T, 4)
    np.testing.assert_allclose(truth.s_markers, S * np.arange(1, K + 1) / K)
    for i in (0, 37, 119):
        np.testing.assert_allclose(
            truth.f_body[i], truth.loads_at(i).profile(np.linspace(0, S, 50)), rtol=1e-12
        )
    mu = truth.loads[:, 0, 2]
    assert mu[0] == pytest.approx(0.2 * S) and mu.max() == pytest.approx(0.9 * S, rel=1e-3)
    assert np.argmax(mu) in (59, 60) and mu[-1] < 0.22 * S  # there and back
    np.testing.assert_allclose(truth.loads[:, 0, :2], [[0.5, 0.0]] * T)


def test_markers_follow_the_forward_model(robot) -> None:
    """Key frames are the forward model; cubic in-between frames stay far below 0.1 mm noise.

    Here 80 key frames per period of the contact's motion (the 60 s spec recording with the
    default solve_every = 0.05 s has 1200).
    """
    q = robot.default_configuration()
    contact = SlidingContact(period_s=20.0)
    traj, truth = simulate_recording(robot, q, 2.0, 60.0, contact=contact, solve_every=0.25)
    np.testing.assert_allclose(truth.key_times, np.linspace(0.0, traj.times[-1], 9))
    shape = ce.solve_shape(robot, truth.configuration_at(0), truth.loads_at(0))
    np.testing.assert_allclose(truth.markers_clean[0], shape.position(truth.s_markers), atol=1e-12)
    for i in (8, 23, 100):  # between key frames
        shape = ce.solve_shape(robot, truth.configuration_at(i), truth.loads_at(i))
        err = np.abs(truth.markers_clean[i] - shape.position(truth.s_markers)).max()
        assert err < 1e-6
    assert truth.meta["interpolation"] == "cubic" and truth.meta["n_key_frames"] == 9
    _, every = simulate_recording(robot, q, 0.1, 30.0, solve_every=0.0)
    np.testing.assert_array_equal(every.key_times, every.times)
    assert every.meta["interpolation"] == "none"


def test_noise_dropouts_and_ghosts(sim) -> None:
    traj, truth = sim
    nan = np.isnan(traj.positions[:, :, 0])
    np.testing.assert_array_equal(nan, truth.dropped)
    n_cells = nan.size
    assert abs(nan.mean() - 0.05) < 4 * np.sqrt(0.05 * 0.95 / n_cells)
    ok = ~truth.dropped & ~truth.ghost
    resid = (traj.positions - truth.markers_clean)[ok]
    assert resid.std() == pytest.approx(1e-4, rel=0.05)
    assert truth.ghost.sum() > 0 and not (truth.ghost & truth.dropped).any()
    far = np.linalg.norm((traj.positions - truth.markers_clean)[truth.ghost], axis=1)
    assert far.min() >= GHOST_DISTANCE[0] and far.max() <= GHOST_DISTANCE[1]
    assert traj.source["n_ghosts"] == truth.ghost.sum()


def test_seeded(robot) -> None:
    q = robot.default_configuration()
    kw = dict(solve_every=1.0, dropout=0.1)
    a, _ = simulate_recording(robot, q, 1.0, 20.0, seed=5, **kw)
    b, _ = simulate_recording(robot, q, 1.0, 20.0, seed=5, **kw)
    c, _ = simulate_recording(robot, q, 1.0, 20.0, seed=6, **kw)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.array_equal(np.isnan(a.positions), np.isnan(c.positions))


def test_second_force_and_rotation_sweep(robot) -> None:
    q = robot.default_configuration()
    second = ce.GaussianLoads(ax=[0.0], ay=[0.3], mu=[0.15], c=[2000.0])
    sweep = RotationSweep(amplitude=0.4, period_s=2.0)
    traj, truth = simulate_recording(
        robot,
        q,
        1.0,
        20.0,
        second_force=second,
        rotation_sweep=sweep,
        solve_every=0.25,
        marker_noise=0.0,
        dropout=0.0,
        ghost_rate=0.0,
        contact=SlidingContact(amplitude=(0.3, 0.1), period_s=4.0),
    )
    assert truth.loads.shape == (20, 2, 4)
    np.testing.assert_allclose(truth.loads[:, 1], [[0.0, 0.3, 0.15, 2000.0]] * 20)
    alpha2 = truth.q[:, 1]
    np.testing.assert_allclose(alpha2, 0.4 * np.sin(np.pi * traj.times), atol=1e-12)
    np.testing.assert_array_equal(truth.q[:, 0], 0.0)
    i = 10
    shape = ce.solve_shape(robot, truth.configuration_at(i), truth.loads_at(i))
    np.testing.assert_allclose(traj.positions[i], shape.position(truth.s_markers), atol=2e-5)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"dropout": 1.5}, "dropout"),
        ({"ghost_rate": -0.1}, "ghost_rate"),
        ({"marker_noise": -1.0}, "marker_noise"),
        ({"s_markers": [0.05, 0.5]}, r"s_markers\[1\]"),
        ({"rotation_sweep": RotationSweep(tubes=(3,))}, "tube 3"),
        ({"solve_every": -1.0}, "solve_every"),
        ({"seed": -2}, "seed"),
        ({"second_force": ce.GaussianLoads(ax=[1.0], ay=[0.0], mu=[0.5], c=[1e3])}, "mu"),
    ],
)
def test_bad_input(robot, kwargs, match) -> None:
    with pytest.raises(ce.CtcrError, match=match):
        simulate_recording(robot, robot.default_configuration(), 1.0, 10.0, **kwargs)


def test_bad_contact() -> None:
    with pytest.raises(ce.LoadError, match="mu_range"):
        SlidingContact(mu_range=(0.9, 0.2))
    with pytest.raises(ce.LoadError, match="contact.c"):
        SlidingContact(c=0.0)


def test_simulated_source_labelled_and_unlabeled(sim) -> None:
    traj, truth = sim
    src = SimulatedSource(traj, truth)
    assert isinstance(src, MarkerSource)
    with src:
        back = record(src)
    np.testing.assert_array_equal(back.positions, traj.positions)
    cloud = SimulatedSource(traj, unlabeled=True, ghost_points=0.5, seed=1)
    frames = list(cloud)
    assert len(frames) == len(traj)
    present = (~np.isnan(traj.positions[:, :, 0])).sum(axis=1)
    counts = np.array([f.positions.shape[0] for f in frames])
    assert (counts >= present).all() and (counts > present).any()
    assert not any(np.isnan(f.positions).any() for f in frames)
    labels = [lab for f in frames for lab in f.labels]
    assert len(set(labels)) == len(labels) and labels[0].startswith("Unlabeled ")
    # the present markers are all in the cloud, in some order
    for f, row in zip(frames[:10], traj.positions[:10]):
        for p in row[~np.isnan(row[:, 0])]:
            assert np.min(np.linalg.norm(f.positions - p, axis=1)) == 0.0


def test_simulated_source_realtime_pacing(sim) -> None:
    traj, _ = sim
    now = [0.0]
    waits: list[float] = []

    def sleep(dt: float) -> None:
        waits.append(dt)
        now[0] += dt

    src = SimulatedSource(
        traj.slice(0, 5), realtime=True, speed=2.0, clock=lambda: now[0], sleep=sleep
    )
    list(src)
    np.testing.assert_allclose(waits, [0.5 / RATE] * 4)

"""ForceTracker: Kalman filter and RTS smoother over force profiles, with a fake estimator."""

from __future__ import annotations

import logging
import tracemalloc

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

import ctcr_est as ce
from ctcr_est.metrics import profile_error
from ctcr_est.mocap import TrajectorySource
from ctcr_est.tracker import (
    PROFILE_DIM,
    ForceTracker,
    ProfileEstimator,
    TrackedProfile,
    TrackerOptions,
)

S_LEN = 0.185


def smooth_covariance(sigma: float = 0.08, length: float = 0.1, nugget: float = 0.1) -> np.ndarray:
    """A spatially correlated (100, 100) covariance: SE kernel over j / 49 plus a nugget."""
    u = np.linspace(0.0, 1.0, 50)
    k = (1 - nugget) * np.exp(-0.5 * ((u[:, None] - u[None, :]) / length) ** 2)
    k += nugget * np.eye(50)
    return sigma**2 * np.kron(k, np.eye(2))


def truth_profiles(times: np.ndarray, period: float) -> np.ndarray:
    """A Gaussian bump sliding along the robot and back once per ``period`` (s), (T, 50, 2) N/m."""
    s = np.linspace(0.0, S_LEN, 50)
    mu = S_LEN * (0.2 + 0.7 * 0.5 * (1 - np.cos(2 * np.pi * times / period)))
    w = np.exp(-1000.0 * (s[None, :] - mu[:, None]) ** 2)
    return np.stack([0.5 * w, -0.2 * w], axis=-1)


class FakeEstimator:
    """Returns the true profile of the frame plus seeded N(0, R) noise.

    Frames are looked up by their marker bytes (each frame's markers are unique). Fewer than
    ``min_markers`` present markers raise MeasurementError, like a real estimator.
    """

    mode = "fake"

    def __init__(self, traj: ce.MarkerTrajectory, truth: np.ndarray, R: np.ndarray, seed: int = 1):
        self.R = R
        self.measurement_covariance = R
        self._index = {traj.positions[i].tobytes(): i for i in range(len(traj))}
        rng = np.random.default_rng(seed)
        noise = rng.multivariate_normal(np.zeros(PROFILE_DIM), R, size=len(traj), method="cholesky")
        self.z = truth + noise.reshape(len(traj), 50, 2)
        self.calls: list[int] = []
        self.qs: list[ce.Configuration] = []
        self.outliers: dict[int, float] = {}
        self.min_markers = 3

    def estimate(self, markers: np.ndarray, q: ce.Configuration) -> ce.ForceEstimate:
        i = self._index[np.asarray(markers).tobytes()]
        self.calls.append(i)
        self.qs.append(q)
        if int((~np.isnan(markers[:, 0])).sum()) < self.min_markers:
            raise ce.MeasurementError(f"only {(~np.isnan(markers[:, 0])).sum()} markers")
        f = self.z[i] + self.outliers.get(i, 0.0)
        s = np.linspace(0.0, S_LEN, 50)
        return ce.ForceEstimate(
            s=s,
            f_body=f,
            f_world=np.concatenate([f, np.zeros((50, 1))], axis=1),
            loads=None,
            mode="fake",
            converged=True,
            residual=0.0,
            elapsed_s=0.0,
            f_body_std=np.sqrt(np.diag(self.R)).reshape(50, 2),
        )


def make_problem(
    n: int = 400,
    rate: float = 100.0,
    seed: int = 0,
    jitter: bool = False,
    period: float | None = None,
) -> tuple[ce.MarkerTrajectory, np.ndarray, FakeEstimator]:
    """Random unique markers, a sliding-bump truth (one there-and-back by default), a fake."""
    rng = np.random.default_rng(seed)
    dt = np.full(n, 1.0 / rate)
    if jitter:
        dt *= rng.uniform(0.5, 1.5, size=n)
    times = np.cumsum(dt)
    pos = rng.normal(size=(n, 12, 3)) * 0.05
    traj = ce.MarkerTrajectory(times, pos, [f"slot_{k + 1}" for k in range(12)])
    truth = truth_profiles(times, times[-1] if period is None else period)
    return traj, truth, FakeEstimator(traj, truth, smooth_covariance(), seed=seed + 1)


Q0 = ce.Configuration(alpha=(0.0, 0.0), beta=(0.0, 0.0))


# ------------------------------------------------------------------------------ options
def test_options_reject_unknown_and_bad_values() -> None:
    traj, truth, est = make_problem(10)
    with pytest.raises(ce.ConfigurationError, match="proces_noise"):
        ForceTracker.from_estimator(est, proces_noise=0.1)
    with pytest.raises(ce.ConfigurationError, match="model"):
        TrackerOptions(model="kinematic")
    with pytest.raises(ce.ConfigurationError, match="process_noise"):
        TrackerOptions(process_noise=-1.0)
    with pytest.raises(ce.ConfigurationError, match="gate_probability"):
        TrackerOptions(gate_probability=1.0)
    with pytest.raises(ce.ConfigurationError, match="max_gated_run"):
        TrackerOptions(max_gated_run=0)
    with pytest.raises(ce.ConfigurationError, match="structure"):
        ForceTracker(est, measurement_covariance="band", options=TrackerOptions(structure="x"))
    with pytest.raises(ce.ConfigurationError, match="decoupled"):
        ForceTracker(est, TrackerOptions(structure="decoupled"), measurement_covariance="band")


def test_estimator_without_covariance_is_rejected() -> None:
    class Bare:
        def estimate(self, markers, q):  # pragma: no cover - never called
            raise AssertionError

    with pytest.raises(ce.ConfigurationError, match="measurement_covariance"):
        ForceTracker(Bare())
    with pytest.raises(ce.MeasurementError, match=r"shape \(100, 100\)"):
        ForceTracker(Bare(), measurement_covariance=np.eye(3))
    bad = np.eye(PROFILE_DIM)
    bad[3, 3] = -1.0
    with pytest.raises(ce.MeasurementError, match=r"\[3, 3\]"):
        ForceTracker(Bare(), measurement_covariance=bad)


def test_fake_satisfies_protocol() -> None:
    _, _, est = make_problem(5)
    assert isinstance(est, ProfileEstimator)


# ------------------------------------------------------------------------------ basic run
def test_run_shapes_missing_and_raw() -> None:
    traj, truth, est = make_problem(60)
    pos = np.array(traj.positions)
    pos[5] = np.nan  # no markers at all: the estimator is not called
    pos[9, 2:] = np.nan  # two markers left: the estimator raises MeasurementError
    traj = traj.with_positions(pos)
    est = FakeEstimator(traj, truth, est.R)
    out = ForceTracker.from_estimator(est).run(traj, Q0)
    assert out.mean.shape == out.std.shape == out.raw.shape == (60, 50, 2)
    assert out.times.shape == out.gated.shape == out.missing.shape == out.latency_s.shape == (60,)
    assert np.flatnonzero(out.missing).tolist() == [5, 9]
    assert 5 not in est.calls and 9 in est.calls
    assert np.isnan(out.raw[[5, 9]]).all() and np.isfinite(np.delete(out.raw, [5, 9], 0)).all()
    assert np.isfinite(out.mean).all() and (out.std > 0).all()
    assert out.latency_s[5] == 0.0 and (np.delete(out.latency_s, 5) > 0).all()
    assert out.metadata["n_missing"] == 2 and out.metadata["structure"] == "decoupled"
    np.testing.assert_array_equal(out.raw[0], est.z[0])


def test_first_update_is_exact_and_state_stays_a_column() -> None:
    """One update from the prior with R = r I: x = P0 / (P0 + r) z (catches z broadcasting)."""
    traj, truth, est = make_problem(3)
    r = 0.01
    for structure in ("dense", "decoupled"):
        for model in ("random_walk", "constant_velocity"):
            opts = TrackerOptions(structure=structure, model=model, initial_std=2.0)
            tr = ForceTracker(est, opts, measurement_covariance=r * np.eye(PROFILE_DIM))
            mean, std, flags = tr.step(0.0, traj.positions[0], Q0)
            assert not flags.missing and not flags.gated
            np.testing.assert_allclose(mean, 4.0 / (4.0 + r) * est.z[0], rtol=1e-12)
            np.testing.assert_allclose(std, np.sqrt(4.0 * r / (4.0 + r)), rtol=1e-12)
            if structure == "dense":
                d = 200 if model == "constant_velocity" else 100
                assert tr._filter.kf.x.shape == (d, 1)


def test_random_walk_reaches_riccati_steady_state() -> None:
    """Scalar Riccati: p- = p+ + q dt, p+ = p- r / (p- + r) at the fixed point."""
    traj, truth, est = make_problem(600, rate=100.0)
    q, r, dt = 0.05, 0.02, 0.01
    tr = ForceTracker(
        est,
        TrackerOptions(process_noise=q, gate_probability=None),
        measurement_covariance=r * np.eye(PROFILE_DIM),
    )
    out = tr.run(traj, Q0)
    qd = q * dt
    p_minus = 0.5 * (qd + np.sqrt(qd * qd + 4 * qd * r))  # p-^2 - qd p- - qd r = 0
    p_plus = p_minus * r / (p_minus + r)
    np.testing.assert_allclose(out.std[-1], np.sqrt(p_plus), rtol=1e-9)


# ------------------------------------------------------------------------------ equivalences
@pytest.mark.parametrize("model", ["random_walk", "constant_velocity"])
def test_decoupled_equals_dense_filterpy(model: str) -> None:
    traj, truth, est = make_problem(120, jitter=True)
    est.outliers = {30: 3.0, 31: 3.0}
    pos = np.array(traj.positions)
    pos[50, 1:] = np.nan
    traj = traj.with_positions(pos)
    est = FakeEstimator(traj, truth, est.R)
    est.outliers = {30: 3.0, 31: 3.0}
    qn = 0.05 if model == "random_walk" else 0.5
    outs = {}
    for structure in ("dense", "decoupled"):
        opts = TrackerOptions(
            model=model, structure=structure, process_noise=qn, process_length=0.05
        )
        outs[structure] = ForceTracker(est, opts).run(traj, Q0, smooth=True)
    a, b = outs["dense"], outs["decoupled"]
    assert a.gated[[30, 31]].all() and a.missing[50]
    np.testing.assert_array_equal(a.gated, b.gated)
    np.testing.assert_array_equal(a.missing, b.missing)
    for name in ("filtered_mean", "filtered_std", "mean", "std"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(a.mahalanobis_sq, b.mahalanobis_sq, rtol=1e-7)


@pytest.mark.parametrize("model", ["random_walk", "constant_velocity"])
def test_smoother_matches_filterpy_rts(model: str) -> None:
    """The reference: filterpy's predict/update by hand, then its rts_smoother with per-step F, Q."""
    traj, truth, est = make_problem(40, jitter=True)
    R = est.R
    qn = 0.05 if model == "random_walk" else 0.5
    opts = TrackerOptions(model=model, process_noise=qn, gate_probability=None)
    n = PROFILE_DIM
    d = 2 * n if model == "constant_velocity" else n
    kf = KalmanFilter(dim_x=d, dim_z=n)
    kf.H = np.hstack([np.eye(n), np.zeros((n, d - n))])
    kf.x = np.zeros((d, 1))
    kf.P = np.eye(d) * opts.initial_std**2
    if d == 2 * n:
        kf.P[n:, n:] = np.eye(n) * opts.initial_velocity_std**2
    Fs, Qs, xs, Ps = [], [], [], []
    for k, t in enumerate(traj.times):
        dt = t - traj.times[k - 1] if k else 0.0
        if d == n:
            F, Q = np.eye(n), qn * dt * np.eye(n)
        else:
            F = np.block([[np.eye(n), dt * np.eye(n)], [np.zeros((n, n)), np.eye(n)]])
            Q = qn * np.kron(np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), np.eye(n))
        if k:
            kf.predict(F=F, Q=Q)
        kf.update(est.z[k].reshape(n, 1), R=R)
        Fs.append(F)
        Qs.append(Q)
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    xs_s, Ps_s, _, _ = kf.rts_smoother(np.array(xs), np.array(Ps), Fs, Qs)
    for structure in ("dense", "decoupled"):
        out = ForceTracker(est, TrackerOptions(**{**opts.to_dict(), "structure": structure})).run(
            traj, Q0, smooth=True
        )
        np.testing.assert_allclose(
            out.filtered_mean.reshape(-1, n), np.array(xs)[:, :n, 0], rtol=1e-8, atol=1e-10
        )
        np.testing.assert_allclose(out.mean.reshape(-1, n), xs_s[:, :n, 0], rtol=1e-7, atol=1e-9)
        std_ref = np.sqrt(np.diagonal(Ps_s, axis1=1, axis2=2)[:, :n])
        np.testing.assert_allclose(out.std.reshape(-1, n), std_ref, rtol=1e-7)


def test_step_equals_run() -> None:
    traj, truth, est = make_problem(50, jitter=True)
    out = ForceTracker.from_estimator(est).run(traj, Q0)
    tr = ForceTracker.from_estimator(est, keep_history=True)
    with TrajectorySource(traj) as src:
        results = list(tr.stream(src, Q0))
    np.testing.assert_allclose(np.array([r.mean for r in results]), out.mean, rtol=1e-12)
    hist = tr.history()
    np.testing.assert_allclose(hist.std, out.std, rtol=1e-12)
    np.testing.assert_array_equal(hist.raw, out.raw)


# ------------------------------------------------------------------------------ behaviour
def test_tracking_and_smoothing_reduce_error() -> None:
    traj, truth, est = make_problem(800, rate=100.0)
    tr = ForceTracker.from_estimator(est, process_noise=0.02, process_length=0.05)
    out = tr.run(traj, Q0, smooth=True)
    raw = profile_error(out.raw, truth)[100:].mean()
    filt = profile_error(out.filtered_mean, truth)[100:].mean()
    smooth = profile_error(out.mean, truth)[100:].mean()
    assert filt < 0.8 * raw
    assert smooth < filt


def test_gate_rejects_outliers_then_forces_after_a_run() -> None:
    traj, truth, est = make_problem(40, period=1e3)  # a nearly static load
    est.outliers = {10: 5.0, **{i: 5.0 for i in range(20, 40)}}
    opts = TrackerOptions(max_gated_run=5)
    out = ForceTracker(est, opts).run(traj, Q0)
    assert np.flatnonzero(out.gated[:20]).tolist() == [10]
    # a persistent change: 5 gated frames, then re-acquired (forced) and tracked
    assert out.gated[20:25].all() and not out.gated[25:].any()
    assert out.metadata["n_forced"] == 1 and out.metadata["n_gated"] == 6 == out.gated.sum()
    assert profile_error(out.mean[30:], truth[30:] + 5.0).max() < 0.08  # raw noise: ~0.1
    # a gated frame is predict-only: the mean does not move (random walk)
    np.testing.assert_array_equal(out.mean[10], out.mean[9])
    assert out.mahalanobis_sq[10] > opts.gate_threshold
    off = ForceTracker(est, TrackerOptions(gate_probability=None)).run(traj, Q0)
    assert not off.gated.any()


def test_stream_survives_bad_frames(caplog: pytest.LogCaptureFixture) -> None:
    traj, truth, est = make_problem(20)

    class Flaky(FakeEstimator):
        def estimate(self, markers, q):
            if len(self.calls) == 3:
                self.calls.append(-1)
                raise RuntimeError("boom")
            return super().estimate(markers, q)

    flaky = Flaky(traj, truth, est.R)
    tr = ForceTracker.from_estimator(flaky)
    with caplog.at_level(logging.INFO, logger="ctcr_est.tracker"):
        flags = [tr.step(t, traj.positions[i], Q0).flags for i, t in enumerate(traj.times[:10])]
        bad_time = tr.step(traj.times[5], traj.positions[10], Q0).flags
        bad_shape = tr.step(traj.times[10], np.zeros((4, 2)), Q0).flags
        bad_q = tr.step(traj.times[11], traj.positions[11], [0.0, 0.0, 0.1, 0.0]).flags
        nan_time = tr.step(float("nan"), traj.positions[12], Q0).flags
    assert flags[3].missing and "RuntimeError: boom" in flags[3].reason
    assert bad_time.missing and "does not increase" in bad_time.reason
    assert bad_shape.missing and "shape" in bad_shape.reason
    assert bad_q.missing and "beta" in bad_q.reason
    assert nan_time.missing
    assert tr.counts["rejected"] == 3 and tr.counts["missing"] == 2
    assert "RuntimeError" in caplog.text
    mean, std, ok = tr.step(traj.times[13], traj.positions[13], Q0)
    assert not ok.missing and np.isfinite(mean).all()


def test_streaming_memory_is_flat() -> None:
    traj, truth, est = make_problem(3000, rate=240.0)
    tr = ForceTracker.from_estimator(est)
    with pytest.raises(ce.ConfigurationError, match="keep_history"):
        tr.history()
    pos, times = traj.positions, traj.times
    for i in range(300):
        tr.step(times[i], pos[i], Q0)
    tracemalloc.start()
    try:
        for i in range(300, 1000):
            tr.step(times[i], pos[i], Q0)
        before, _ = tracemalloc.get_traced_memory()
        for i in range(1000, 3000):
            tr.step(times[i], pos[i], Q0)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # the fake's call log grows by 2 list slots per frame; allow that, nothing per-frame bigger
    assert after - before < 2000 * 64 + 32_000


def test_per_frame_q_and_bad_q() -> None:
    traj, truth, est = make_problem(20)
    qs = np.zeros((20, 4))
    qs[:, 1] = np.linspace(0.0, 0.5, 20)
    ForceTracker.from_estimator(est).run(traj, qs)
    np.testing.assert_allclose([q.alpha[1] for q in est.qs], qs[:, 1])
    with pytest.raises(ce.ConfigurationError, match=r"\(20, 2m\)"):
        ForceTracker.from_estimator(est).run(traj, np.zeros((19, 4)))
    qs[7, 2] = 0.01
    with pytest.raises(ce.ConfigurationError, match="frame 7"):
        ForceTracker.from_estimator(est).run(traj, qs)


def test_band_and_callable_covariance_use_dense_filter() -> None:
    traj, truth, est = make_problem(30)
    band = ForceTracker(est, measurement_covariance="band").run(traj, Q0)
    assert band.metadata["structure"] == "dense"
    diag = np.diag(np.diag(est.R))
    const = ForceTracker(est, measurement_covariance=diag).run(traj, Q0)
    np.testing.assert_allclose(band.mean, const.mean, rtol=1e-8)
    calls = []

    def per_frame(e: ce.ForceEstimate) -> np.ndarray:
        calls.append(1)
        return np.full((3, 3), 1.0) if len(calls) == 4 else diag

    out = ForceTracker(est, measurement_covariance=per_frame).run(traj, Q0)
    assert np.flatnonzero(out.missing).tolist() == [3]


def test_smoother_memory_guard() -> None:
    traj, truth, est = make_problem(30)
    tr = ForceTracker(est, TrackerOptions(structure="dense", max_smoother_bytes=1000))
    with pytest.raises(ce.ConfigurationError, match="max_smoother_bytes"):
        tr.run(traj, Q0, smooth=True)


def test_save_load_round_trip(tmp_path) -> None:
    traj, truth, est = make_problem(25)
    pos = np.array(traj.positions)
    pos[4] = np.nan
    traj = traj.with_positions(pos)
    est = FakeEstimator(traj, truth, est.R)
    out = ForceTracker.from_estimator(est).run(traj, Q0, smooth=True)
    path = out.save(tmp_path / "tracked")
    assert path.name == "tracked.npz"
    back = TrackedProfile.load(path)
    for name in ("times", "mean", "std", "gated", "missing", "raw", "filtered_mean"):
        np.testing.assert_array_equal(getattr(back, name), getattr(out, name))
    assert back.smoothed and back.metadata["n_missing"] == 1
    with pytest.raises(ce.DataFileError):
        TrackedProfile.load(tmp_path / "nope.npz")


def test_whitening_adapter_raises_a_lagging_process_noise_and_lowers_a_jittery_one():
    from ctcr_est.tracker import PROCESS_NOISE_GRID, WhiteningAdapter

    opts = TrackerOptions(process_noise=0.01)
    rng = np.random.default_rng(3)
    t = np.arange(300) / 30.0
    for innovations, up in ((np.cumsum(rng.normal(size=(300, 100)), axis=0), True),
                            (np.diff(rng.normal(size=(301, 100)), axis=0), False)):  # fmt: skip
        adapter, q = WhiteningAdapter(opts), 0.01
        for ti, nu in zip(t, innovations):
            q = adapter.update(float(ti), nu, q)
        assert (q > 0.05) if up else (q < 0.002)
        assert 0.01 * PROCESS_NOISE_GRID[0] <= q <= 0.01 * PROCESS_NOISE_GRID[-1]
    with pytest.raises(ce.ConfigurationError, match="adapt_process_noise"):
        TrackerOptions(adapt_process_noise=1)


def test_live_adaptation_follows_a_sliding_contact_better_than_the_fixed_default():
    """A contact sliding 0.2 S -> 0.9 S and back every 5 s, 20 s at 30 Hz, frame by frame as a
    live stream: the fixed default lags; the adapted process noise rises and tracks closer."""
    from ctcr_est.mocap.simulate import SlidingContact, simulate_recording

    robot = ce.load_robot("paper_2tube")
    q = robot.default_configuration()
    traj, truth = simulate_recording(robot, q, 20.0, 30.0, contact=SlidingContact(period_s=5.0),
                                     seed=10, ghost_rate=0.0, solve_every=0.1)  # fmt: skip
    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    keep = traj.times >= 5.0
    errors = {}
    for adapt in (False, True):
        tracker = ce.ForceTracker(est, TrackerOptions(adapt_process_noise=adapt),
                                  keep_history=True)  # fmt: skip
        for i in range(len(traj)):
            tracker.step(float(traj.times[i]), traj.positions[i], q)
        errors[adapt] = profile_error(tracker.history().mean[keep], truth.f_body[keep]).mean()
        if adapt:
            assert tracker.history().metadata["process_noise"] > 0.05
    assert errors[True] < 0.9 * errors[False]

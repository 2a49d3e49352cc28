"""From a recording file to forces on the command line (issue #14, first part): negative list
values, the backbone markers of a take with extra columns, refusals before any solve (marker
count, millimetres, configuration), no silent zeros, and the force figures of the result."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import import_benchmark

import ctcr_est as ce
from ctcr_est.cli import _join_negative_values, main
from ctcr_est.mocap.simulate import simulate_recording

ROBOT = ce.load_robot("paper_2tube")
Q = ce.Configuration((0.3, 0.9), (-0.01, 0.0))


@pytest.fixture(scope="module")
def recording() -> ce.MarkerTrajectory:
    traj, _ = simulate_recording(ROBOT, Q, 0.5, 30.0, solve_every=0.25, seed=4)
    return traj


def _write(path, times, positions, labels=None):
    arrays = {"times": times, "positions": positions}
    if labels is not None:
        arrays["labels"] = np.array(labels)
    np.savez(path, **arrays)
    return str(path)


def test_negative_list_values_are_values_not_options():
    argv = ["track", "r.npz", "--beta", "-0.01,0", "--alpha=0.3,0.9", "--load", "-.6,0,0.1,1e3"]
    assert _join_negative_values(argv) == [
        "track", "r.npz", "--beta=-0.01,0", "--alpha=0.3,0.9", "--load=-.6,0,0.1,1e3"
    ]  # fmt: skip
    assert _join_negative_values(["--quiet", "simulate"]) == ["--quiet", "simulate"]


def test_track_a_plain_npz_with_a_retracted_configuration(recording, tmp_path, capsys):
    rec = _write(tmp_path / "take.npz", recording.times, recording.positions)  # README layout
    out = tmp_path / "tracked.npz"
    code = main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "peak |F| (N)" in text and "mean |F| (N)" in text and "all 12 columns" in text
    T = len(recording)
    with np.load(out) as z:
        assert z["f_world"].shape == (T, 50, 3) and z["resultant"].shape == (T, 3)
        assert z["centroid"].shape == (T,) and z["q"].shape == (T, 4)
        np.testing.assert_allclose(z["q"][0], Q.as_vector())
        # the world profile has the tracked body profile's magnitude
        np.testing.assert_allclose(np.linalg.norm(z["f_world"], axis=2),
                                   np.linalg.norm(z["mean"], axis=2), rtol=1e-9, atol=1e-12)  # fmt: skip
    tracked = ce.TrackedProfile.load(out)
    assert tracked.resultant.shape == (T, 3) and np.isfinite(tracked.resultant).all()


def test_the_labeled_columns_of_a_take_with_ghosts_are_the_backbone(recording, tmp_path, capsys):
    T = len(recording)
    ghosts = recording.positions[:, :2] + 0.02  # two unlabeled points near the robot
    pos = np.concatenate([recording.positions, ghosts], axis=1)
    labels = [f"Robot:M{k + 1:02d}" for k in range(12)] + ["Unlabeled 1000", "Unlabeled 1001"]
    rec = _write(tmp_path / "take.npz", recording.times, pos, labels)
    out = tmp_path / "t.npz"
    code = main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and "the 12 labeled columns (2 unlabeled ignored)" in text
    # --labels picks and orders columns explicitly
    chosen = ",".join(labels[:12])
    code = main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--labels", chosen,
                 "--out", str(out)])  # fmt: skip
    assert code == 0 and "12 given by --labels" in capsys.readouterr().out
    assert ce.TrackedProfile.load(out).mean.shape == (T, 50, 2)


def test_a_marker_count_the_model_cannot_use_is_an_error_not_zeros(recording):
    pos = np.concatenate([recording.positions, recording.positions[:, :2] + 0.02], axis=1)
    traj = ce.MarkerTrajectory(recording.times, pos, [f"M{k + 1:02d}" for k in range(14)])
    tracker = ce.ForceTracker.from_estimator(ce.Estimator.pretrained("paper_2tube"))
    with pytest.raises(ce.MeasurementError, match=r"14 markers per frame.*K = 12"):
        tracker.run(traj, Q)


def test_unordered_columns_with_ghosts_are_assigned_to_the_backbone(recording, tmp_path,
                                                                    capsys):  # fmt: skip
    rng = np.random.default_rng(8)
    T = len(recording)
    ghosts = recording.positions[:, [2, 9]] + rng.normal(0.0, 0.03, (T, 2, 3))  # 3 cm off
    pos = np.concatenate([recording.positions, ghosts], axis=1)[:, rng.permutation(14)]
    labels = [f"Unlabeled {1000 + k}" for k in range(14)]
    rec = _write(tmp_path / "take.npz", recording.times, pos, labels)
    out = tmp_path / "t.npz"
    code = main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and "12 slots assigned from 14 columns" in text
    ref = ce.ForceTracker.from_estimator(ce.Estimator.pretrained("paper_2tube")).run(
        recording,
        Q,
        process_noise="auto",  # the CLI's default
    )
    np.testing.assert_allclose(ce.TrackedProfile.load(out).mean, ref.mean, atol=1e-6)
    # --register model needs the backbone first
    code = main(["track", rec, "--alpha", "0.3,0.9", "--register", "model", "--out", str(out)])
    assert code == 2 and "needs them first" in capsys.readouterr().err


def test_markers_in_millimetres_are_refused_before_any_solve(
    recording, tmp_path, capsys, monkeypatch
):
    def no_tracker(*args, **kwargs):
        raise AssertionError("the take is checked before the tracker is built")

    rec = _write(tmp_path / "mm.npz", recording.times, recording.positions * 1e3)
    with monkeypatch.context() as m:  # its filter's imports are half of the 2 s to the error
        m.setattr(ce.ForceTracker, "from_estimator", no_tracker)
        code = main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0",
                     "--out", str(tmp_path / "t.npz")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "look like millimetres" in err
    y = recording.positions[0] * 1e3
    for mode in ("ddca", "hybrid"):
        with pytest.raises(ce.MeasurementError, match="millimetres"):
            ce.Estimator.pretrained("paper_2tube", mode=mode).estimate(y, Q)
    with pytest.raises(ce.MeasurementError, match="millimetres"):
        ce.Estimator(ROBOT, "ipopt", n_loads=1).estimate(y, Q)
    with pytest.raises(ce.MeasurementError, match="millimetres"):  # the vectorised path too
        ce.Estimator.pretrained("paper_2tube").estimate_batch(np.stack([y, y]), Q)


def test_alpha_without_beta_names_the_alpha_count(recording, tmp_path, capsys):
    rec = _write(tmp_path / "take.npz", recording.times, recording.positions)
    code = main(["track", rec, "--alpha", "0.3", "--out", str(tmp_path / "t.npz")])
    err = capsys.readouterr().err
    assert code == 2 and "--alpha: expected 2" in err and "beta" not in err


def test_tracker_run_refuses_a_mostly_unusable_recording(recording):
    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    tracker = ce.ForceTracker.from_estimator(est)
    pos = recording.positions.copy()
    pos[: int(0.7 * len(pos))] = np.nan  # 70 % of the frames without markers
    bad = ce.MarkerTrajectory(recording.times, pos, recording.labels)
    with pytest.raises(ce.MeasurementError, match=r"frames gave no estimate.*no markers"):
        tracker.run(bad, Q)
    with pytest.raises(ce.ConfigurationError, match="3 tubes|tubes"):
        tracker.run(recording, np.zeros(6))
    ok = tracker.run(recording, Q)
    assert ok.metadata["missing_reasons"] == {} and not ok.missing.any()
    relaxed = ce.ForceTracker.from_estimator(est, max_missing_fraction=1.0).run(bad, Q)
    assert relaxed.missing.sum() == int(0.7 * len(pos))
    assert relaxed.metadata["missing_reasons"] == {"no markers in this frame": int(0.7 * len(pos))}


def test_q_log_is_read_checked_and_interpolated_with_unwrapped_rotations(tmp_path):
    from ctcr_est.mocap import read_q_log

    p = tmp_path / "q.csv"
    p.write_text("time,alpha_1,alpha_2,beta_1,beta_2\n0,3.0,0.1,-0.01,0\n1,-3.0,0.3,-0.03,0\n")
    log = read_q_log(p, 2)
    q = log.at(np.array([0.0, 0.5, 1.0]))
    # 3.0 -> -3.0 rad wraps through pi (0.28 rad apart), not through 0 (6 rad apart)
    assert q[1, 0] == pytest.approx(3.0 + (2 * np.pi - 6.0) / 2)
    np.testing.assert_allclose(q[:, 1], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(q[:, 2], [-0.01, -0.02, -0.03])
    with pytest.raises(ce.MeasurementError, match="q log only"):
        log.at(np.array([0.0, 2.0]))
    with pytest.raises(ce.DataFileError, match="2 tube"):
        read_q_log(p, 3)
    bad = tmp_path / "bad.csv"
    for text, needle in (("t,a,b\n0,1\n", "line 2: 2 values"),
                         ("time,a1,a2,b1,b2\n0,0,0,0,0\n0,0,0,0,0\n", "line 3: times"),
                         ("alpha,beta\n", "line 1"), ("time,a,b\n0,x,0\n", "not a number")):  # fmt: skip
        bad.write_text(text)
        with pytest.raises(ce.DataFileError, match=needle):
            read_q_log(bad)


def test_registration_to_the_model_shape_recovers_the_transform_and_drops_an_outlier(recording):
    from ctcr_est.mocap import register_to_shape

    S = ROBOT.length(Q)
    model = ce.solve_shape(ROBOT, Q).position(S * np.arange(1, 13) / 12)
    R = ce.RigidTransform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
                          np.array([0.3, 0.1, -0.2]))  # fmt: skip
    still = np.repeat(model[None], 5, axis=0)
    still[:, 7] += np.array([0.0, 0.006, 0.0])  # one knocked marker, 6 mm off
    tracker = np.einsum("ij,tkj->tki", R.R.T, still - R.t)  # base = R tracker + t
    traj = ce.MarkerTrajectory(np.arange(5) / 30.0, tracker, [f"M{k}" for k in range(12)])
    reg = register_to_shape(traj, model)
    assert np.isnan(reg.residuals[7]) and np.nanmax(reg.residuals) < 1e-9
    np.testing.assert_allclose(reg.transform.apply(tracker[0])[[0, 11]], model[[0, 11]],
                               atol=1e-9)  # fmt: skip


def test_a_raw_take_through_the_command_line_matches_registered_markers(capsys):
    track_workflow = import_benchmark("track_workflow")
    assert track_workflow.main(["--duration", "1", "--rate", "30"]) == 0
    out = capsys.readouterr().out
    ratio = float(out.split("ratio take / reference:")[1].split()[0])
    assert 0.8 < ratio < 1.2, out
    assert "RMS" in out and "over 12 markers" in out


def test_the_recording_draws_the_shape_under_the_tracked_profile(recording):
    from ctcr_est.cli_track import _tracked_shape

    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    tracked = ce.ForceTracker.from_estimator(est).run(recording, Q)
    i = len(tracked) - 1
    shape = _tracked_shape(ROBOT, tracked, i, None)
    S = ROBOT.length(Q)
    tip = shape.position(np.array([S]))[0]
    unloaded = ce.solve_shape(ROBOT, Q).position(np.array([S]))[0]
    measured = np.nanmean(recording.positions[-5:, -1], axis=0)
    assert np.linalg.norm(tip - unloaded) > 1e-4  # deformed, not the unloaded robot
    assert np.linalg.norm(tip - measured) < 0.8 * np.linalg.norm(unloaded - measured)


def test_track_plot_keeps_its_axes_despite_an_outlier_frame(recording, tmp_path, capsys,
                                                            monkeypatch):  # fmt: skip
    from ctcr_est import figures

    pos = recording.positions.copy()
    pos[5] = np.nan  # a frame without markers: a gap, not an error
    rec = _write(tmp_path / "take.npz", recording.times, pos)
    png = tmp_path / "t.png"
    code = main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--plot", str(png),
                 "--out", str(tmp_path / "t.npz")])  # fmt: skip
    assert code == 0 and png.stat().st_size > 0 and str(png) in capsys.readouterr().out
    captured = []
    monkeypatch.setattr(figures, "_save", lambda fig, target: captured.append(fig) or target)
    t = np.arange(20) / 10.0
    raw = np.full(20, 0.05)
    raw[7] = 50.0  # one wild frame
    figures.plot_tracking(t, raw, np.full(20, 0.05), None, None, path=tmp_path / "x.png")
    ax = captured[0].axes[0]
    assert ax.get_ylim()[1] < 1.0
    assert any("off scale" in txt.get_text() for txt in ax.texts)


def test_a_robot_or_scenario_not_found_is_a_usage_error(tmp_path, capsys):
    assert main(["simulate", "--robot", "no_such_robot"]) == 2
    assert "no_such_robot" in capsys.readouterr().err
    assert main(["generate", "nope", "-n", "2", "--out", str(tmp_path / "g")]) == 2
    with pytest.raises(ce.DataFileError):  # and still a data-file error for the API
        ce.load_robot("no_such_robot")
    with pytest.raises(ce.ConfigNotFoundError):
        ce.load_scenario("nope")


def test_process_noise_auto_whitens_the_innovations(recording, tmp_path, capsys):
    from ctcr_est.tracker import PROCESS_NOISE_GRID

    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    tracker = ce.ForceTracker.from_estimator(est)
    auto = tracker.run(recording, Q, process_noise="auto")
    cands = {float(k): v for k, v in auto.metadata["process_noise_candidates"].items()}
    assert len(cands) == len(PROCESS_NOISE_GRID)
    chosen = auto.metadata["process_noise"]
    qs = sorted(cands)
    below = [q for q in qs if q <= chosen * (1 + 1e-9)]
    above = [q for q in qs if q >= chosen * (1 - 1e-9)]
    # the chosen value lies where the lag-1 autocorrelation falls through zero
    assert cands[below[-1]] >= 0.0 >= cands[above[0]] or chosen in (qs[0], qs[-1])
    # the same value given explicitly reproduces the run
    fixed = ce.ForceTracker.from_estimator(est).run(recording, Q, process_noise=chosen)
    np.testing.assert_allclose(fixed.mean, auto.mean, atol=1e-12)
    rec = _write(tmp_path / "take.npz", recording.times, recording.positions)
    code = main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--out",
                 str(tmp_path / "t.npz")])  # fmt: skip
    assert code == 0 and "(auto: the innovations white" in capsys.readouterr().out  # the default


def test_auto_process_noise_follows_a_sliding_contact_better_than_the_fixed_default():
    """A contact sliding 0.2 S -> 0.9 S and back in 4 s at 30 Hz: the fixed default lags, the
    innovations' likelihood would pick a filter that barely moves (1.7x the per-frame error on
    such recordings); the whitened choice tracks below the per-frame error."""
    from ctcr_est.metrics import profile_error

    robot = ce.load_robot("paper_2tube")
    q = robot.default_configuration()
    traj, truth = simulate_recording(robot, q, 4.0, 30.0, seed=10, ghost_rate=0.0, solve_every=0.1)
    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    keep = traj.times >= 1.0
    auto = ce.ForceTracker.from_estimator(est).run(traj, q, process_noise="auto")
    fixed = ce.ForceTracker.from_estimator(est).run(traj, q)
    has = keep & ~auto.missing
    e_raw = profile_error(auto.raw[has], truth.f_body[has]).mean()
    e_auto = profile_error(auto.mean[keep], truth.f_body[keep]).mean()
    e_fixed = profile_error(fixed.mean[keep], truth.f_body[keep]).mean()
    assert e_auto < 0.9 * e_raw and e_auto < e_fixed


def test_auto_smooths_at_a_fraction_of_the_white_point_and_leaves_the_filter_alone():
    """Noise-dominated (0.5 mm) sliding contact, 4 s at 30 Hz: the smoother's own pass at
    ``smoother_noise_ratio`` of the chosen process noise smooths better than the filter's value
    would; the filtered profile and the chosen value are those of ``smoother_noise_ratio=1``."""
    from ctcr_est.metrics import profile_error

    robot = ce.load_robot("paper_2tube")
    q = robot.default_configuration()
    traj, truth = simulate_recording(robot, q, 4.0, 30.0, seed=11, marker_noise=5e-4,
                                     ghost_rate=0.0, solve_every=0.1)  # fmt: skip
    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    keep = traj.times >= 1.0

    def run(ratio):
        options = ce.TrackerOptions(smoother_noise_ratio=ratio)
        return ce.ForceTracker(est, options).run(traj, q, smooth=True, process_noise="auto")

    own, same = run(0.2), run(1.0)
    chosen = own.metadata["process_noise"]
    assert chosen == same.metadata["process_noise"]
    assert own.metadata["smoother_process_noise"] == pytest.approx(0.2 * chosen)
    assert same.metadata["smoother_process_noise"] == pytest.approx(chosen)
    np.testing.assert_array_equal(own.filtered_mean, same.filtered_mean)
    has = keep & ~own.missing
    e_raw = profile_error(own.raw[has], truth.f_body[has]).mean()
    e_own = profile_error(own.mean[keep], truth.f_body[keep]).mean()
    e_same = profile_error(same.mean[keep], truth.f_body[keep]).mean()
    assert e_own < 0.95 * e_same and e_own < 0.5 * e_raw


def test_innovation_whiteness_and_its_zero_crossing():
    from ctcr_est.tracker.force_tracker import _zero_crossing, innovation_whiteness

    rng = np.random.default_rng(0)
    t = np.arange(400) / 30.0
    white = rng.normal(size=(400, 100))
    lagging = np.cumsum(rng.normal(size=(400, 100)), axis=0)  # keeps its sign: a lagging filter
    jittery = np.diff(rng.normal(size=(401, 100)), axis=0)  # follows the noise
    assert abs(innovation_whiteness(list(zip(t, white)))) < 0.05
    assert innovation_whiteness(list(zip(t, lagging))) > 0.8
    assert innovation_whiteness(list(zip(t, jittery))) < -0.4
    assert np.isnan(innovation_whiteness([]))
    assert _zero_crossing([0.1, 1.0, 10.0], [0.4, 0.2, -0.2]) == pytest.approx(10**0.5)
    assert _zero_crossing([0.1, 1.0], [0.5, 0.1]) == 1.0  # still lagging: the largest
    assert _zero_crossing([0.1, 1.0], [-0.1, -0.3]) == 0.1


def test_frames_estimated_on_workers_are_identical_and_resume(recording, tmp_path):
    from ctcr_est.frames import EstimatorSpec, estimate_frames

    spec = EstimatorSpec(mode="ddca")
    pos = recording.positions.copy()
    pos[3] = np.nan  # a frame without markers: an error string, not an estimate
    qs = np.tile(Q.as_vector(), (len(pos), 1))
    folder = tmp_path / "frames"
    par = estimate_frames(spec, pos, qs, workers=2, chunk=4, folder=folder)
    ser = estimate_frames(spec, pos, qs, workers=1, chunk=7)
    assert isinstance(par[3], str) and "no markers" in par[3]
    for a, b in zip(par, ser):
        if isinstance(a, str):
            assert a == b
        else:
            np.testing.assert_array_equal(a.f_body, b.f_body)
            np.testing.assert_array_equal(a.f_body_std, b.f_body_std)
    chunks = sorted(folder.glob("chunk_*.npz"))
    assert len(chunks) == -(-len(pos) // 4)
    # resume: a missing and a truncated chunk are recomputed, the others read back
    chunks[0].unlink()
    chunks[1].write_bytes(b"cut short")
    again = estimate_frames(spec, pos, qs, workers=1, chunk=4, folder=folder)
    np.testing.assert_array_equal(again[-1].f_body, par[-1].f_body)
    with pytest.raises(ce.ConfigurationError, match="other inputs"):
        estimate_frames(spec, pos + 1e-4, qs, chunk=4, folder=folder)
    with pytest.raises(ce.ConfigurationError, match="other inputs"):  # other chunk boundaries
        estimate_frames(spec, pos, qs, chunk=5, folder=folder)
    # the tracker on the gathered estimates is the tracker that estimates itself
    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    traj = ce.MarkerTrajectory(recording.times, pos, recording.labels)
    direct = ce.ForceTracker.from_estimator(est).run(traj, Q)
    gathered = ce.ForceTracker.from_estimator(est).run(traj, Q, estimates=par)
    np.testing.assert_allclose(gathered.mean, direct.mean, atol=1e-12)
    assert gathered.missing.sum() == direct.missing.sum() == 1


def test_track_with_workers_on_the_command_line(recording, tmp_path, capsys):
    rec = _write(tmp_path / "take.npz", recording.times, recording.positions)
    out = tmp_path / "t.npz"
    # --band-width-std reaches the workers' estimators and the serial one alike (a DDCA
    # tracker: it does not use it, the results stay identical)
    code = main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--workers", "2",
                 "--band-width-std", "0.5", "--out", str(out)])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "t.frames").is_dir() and list((tmp_path / "t.frames").glob("chunk_*"))
    serial = tmp_path / "s.npz"
    assert main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--out",
                 str(serial), "--band-width-std", "0.5"]) == 0  # fmt: skip
    np.testing.assert_allclose(ce.TrackedProfile.load(out).mean,
                               ce.TrackedProfile.load(serial).mean, atol=1e-12)  # fmt: skip


def test_auto_process_noise_on_too_few_frames_keeps_the_options_value_and_saves(
    recording, tmp_path
):
    short = ce.MarkerTrajectory(recording.times[:2], recording.positions[:2], recording.labels)
    tracked = ce.ForceTracker.from_estimator(ce.Estimator.pretrained("paper_2tube")).run(
        short, Q, process_noise="auto"
    )
    assert tracked.metadata["process_noise"] == pytest.approx(0.01)  # nothing to tell from
    assert all(v is None for v in tracked.metadata["process_noise_candidates"].values())
    tracked.save(tmp_path / "t.npz")  # JSON metadata: no NaN
    assert ce.TrackedProfile.load(tmp_path / "t.npz").metadata["process_noise"] == 0.01

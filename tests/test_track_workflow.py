"""From a recording file to forces on the command line (issue #14, first part): negative list
values, the backbone markers of a take with extra columns, refusals before any solve (marker
count, millimetres, configuration), no silent zeros, and the force figures of the result."""

from __future__ import annotations

import numpy as np
import pytest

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


def test_a_marker_count_the_model_cannot_use_is_an_error_not_zeros(recording, tmp_path, capsys):
    pos = np.concatenate([recording.positions, recording.positions[:, :2] + 0.02], axis=1)
    labels = [f"M{k + 1:02d}" for k in range(14)]  # all labeled: which 12 is unknown
    rec = _write(tmp_path / "take.npz", recording.times, pos, labels)
    out = tmp_path / "t.npz"
    code = main(["track", rec, "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "14 markers per frame" in err and "K = 12" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_markers_in_millimetres_are_refused_before_any_solve(recording, tmp_path, capsys):
    rec = _write(tmp_path / "mm.npz", recording.times, recording.positions * 1e3)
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

"""The ``"deflection"`` encoding: unloaded kinematics, features, training, prediction paths.

Physical checks use the paper robot and the collocation model; the learned models are tiny
(few epochs, 16 hidden units): what is checked is the plumbing (the library computes the unloaded
shape itself, every prediction path agrees), not accuracy.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import ctcr_est as ce
from ctcr_est.errors import ConfigurationError, MeasurementError
from ctcr_est.kinematics import UnloadedKinematics, default_marker_arc_lengths
from learn import (
    NetworkOptions,
    TrainingData,
    TrainingOptions,
    UnloadedReference,
    deflection_features,
    encode,
    encoding_width,
    load_checkpoint,
    read_checkpoint_metadata,
    save_checkpoint,
    train_ddca,
    unloaded_reference,
)

K = 12


@pytest.fixture(scope="module")
def robot() -> ce.Robot:
    return ce.load_robot("paper_2tube")


def _markers(robot: ce.Robot, q: ce.Configuration, loads: ce.GaussianLoads | None) -> np.ndarray:
    shape = ce.solve_shape(robot, q, loads)
    return shape.position(default_marker_arc_lengths(robot.length(q), K))


def test_unloaded_markers_give_zero_and_a_known_shift_its_frame_components(robot):
    q = np.array([0.3, 1.1, -0.02, -0.01])
    ref = unloaded_reference(robot, q, K)
    assert ref.p0.shape == (1, K, 3) and ref.R0.shape == (1, K, 3, 3)
    # frames are rotations
    RtR = np.einsum("nkji,nkjl->nkil", ref.R0, ref.R0)
    np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-12)
    np.testing.assert_allclose(deflection_features(ref.p0, ref), 0.0, atol=1e-12)
    # 0.1 mm along d1 and 0.2 mm along d2 of every marker's own frame -> (0.1, 0.2, 0) mm
    shifted = ref.p0 + 1e-4 * ref.R0[..., 0] + 2e-4 * ref.R0[..., 1]
    d = deflection_features(shifted, ref).reshape(K, 3)
    np.testing.assert_allclose(d, np.tile([0.1, 0.2, 0.0], (K, 1)), atol=1e-12)
    x = encode(shifted, q[None], "deflection", reference=ref)
    assert x.shape == (1, encoding_width("deflection", K, 2)) == (1, 3 * K + 4)
    rel = q[1] - q[0]
    np.testing.assert_allclose(x[0, 3 * K :], [np.sin(rel), np.cos(rel), q[2], q[3]])


def test_deflection_features_are_invariant_to_a_common_rotation(robot):
    """Rotating every tube by the same angle turns the loaded robot rigidly about z (the base
    twist and the follower load turn with it), so the features must not change. Tolerance
    1e-5 mm: the two collocation solves are of the same discretised equations, rotated."""
    loads = ce.GaussianLoads(ax=[0.6, -0.3], ay=[0.2, 0.4], mu=[0.07, 0.14], c=[1000.0, 1500.0])
    feats = []
    for phi in (0.0, 1.3, -2.5):
        q = ce.Configuration(alpha=(0.2 + phi, 0.9 + phi), beta=(-0.01, 0.0))
        y = _markers(robot, q, loads)
        x = encode(
            y, q.as_vector(), "deflection", reference=unloaded_reference(robot, q.as_vector(), K)
        )
        feats.append(x[0])
    assert np.abs(feats[0][: 3 * K]).max() > 0.05  # a visible deflection (mm)
    np.testing.assert_allclose(feats[1], feats[0], atol=1e-5)
    np.testing.assert_allclose(feats[2], feats[0], atol=1e-5)


def test_numpy_and_torch_features_agree(robot):
    rng = np.random.default_rng(3)
    q = np.array([[0.1, 0.5, 0.0, 0.0], [1.0, 0.2, -0.03, -0.01]])
    ref = unloaded_reference(robot, q, K)
    mk = ref.p0 + rng.normal(0.0, 1e-3, ref.p0.shape)
    a = encode(mk, q, "deflection", reference=ref)
    b = encode(torch.from_numpy(mk), torch.from_numpy(q), "deflection", reference=ref)
    np.testing.assert_allclose(b.numpy(), a, rtol=1e-12, atol=1e-12)


def test_bad_references_are_named(robot):
    q = np.zeros((1, 4))
    ref = unloaded_reference(robot, q, K)
    with pytest.raises(ConfigurationError, match="unloaded reference"):
        encode(ref.p0, q, "deflection")
    with pytest.raises(MeasurementError, match="unloaded reference"):
        deflection_features(ref.p0[:, :6], ref)
    with pytest.raises(MeasurementError, match="R0"):
        UnloadedReference(ref.p0, ref.R0[:, :6])
    with pytest.raises(MeasurementError, match="non-finite"):
        deflection_features(ref.p0, UnloadedReference(np.full_like(ref.p0, np.nan), ref.R0))


def test_kinematics_caches_and_marks_unexposed_markers(robot):
    kin = UnloadedKinematics(robot)
    q = np.array([[0.2, 0.4, 0.0, 0.0]] * 3)
    s = np.tile(default_marker_arc_lengths(robot.lengths[0], K), (3, 1))
    s[1, 4] = np.nan
    p0, R0, M = kin.at_markers(q, s_markers=s)
    assert M is None
    assert len(kin._shapes) == 1  # one solve for three samples at one q
    assert np.isnan(p0[1, 4]).all() and np.isnan(R0[1, 4]).all()
    np.testing.assert_allclose(p0[0], p0[2])
    with pytest.raises(ConfigurationError, match="n_markers"):
        kin.at_markers(q)
    with pytest.raises(ConfigurationError):
        kin.at_markers(np.array([0.0, 0.0, 0.01, 0.0]), n_markers=K)  # beta > 0


@pytest.fixture(scope="module", params=["deflection", "response"])
def deflection_model(robot, tmp_path_factory, request):
    """Linear cascade + one ReLU cascade per dataset (transfer): every kind of learner."""
    ds = ce.generate_dataset(robot, "scenario3", n=40, seed=5, marker_noise=1e-4)
    td = TrainingData.from_dataset(ds, name="s3")
    assert td.unloaded is None  # the library computes it, the user does not
    keys = ("markers", "q", "f_body", "markers_clean")
    halves = [dataclasses.replace(td, **{k: getattr(td, k)[rows] for k in keys}, f_world=None)
              for rows in (slice(0, 20), slice(20, 40))]  # fmt: skip
    model = train_ddca(
        halves,
        robot=robot,
        mode="transfer",
        network=NetworkOptions(hidden=16, encoding=request.param, linear_cascade=True),
        training=TrainingOptions(max_epochs=5, progress=False, seed=1),
    )
    assert model.n_cascades == 3 and model.net.linear is not None
    path = save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "defl.safetensors")
    return model, path, ds


def test_checkpoint_records_the_encoding_and_round_trips(deflection_model):
    model, path, ds = deflection_model
    meta = read_checkpoint_metadata(path)
    enc = model.network.encoding
    assert meta["network"]["encoding"] == enc and meta["network"]["linear_cascade"]
    assert meta["architecture"]["linear_cascade"]["n_geo"] == 3 * K + (
        96 if enc == "response" else 0
    )
    loaded = load_checkpoint(path)
    a = model.predict_all(ds.markers[:5], ds.q[:5])
    b = loaded.predict_all(ds.markers[:5], ds.q[:5])
    np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-7)


def test_linear_cascade_is_the_ridge_solution_it_claims(robot):
    """Noise-free linear data (profile = a fixed linear map of the deflections): the linear
    cascade alone must reproduce it to the float32 round-off of the network."""
    rng = np.random.default_rng(0)
    n = 400  # more samples than the cascade's 184 features
    # varying rotations: the configuration products (and the cascade's bias) matter
    q = np.column_stack([rng.uniform(0, 1.5, (n, 2)), np.zeros((n, 2))])
    ref = unloaded_reference(robot, q, K)
    d = rng.normal(0.0, 1e-3, (n, K, 3))
    mk = ref.p0 + d
    A = rng.normal(size=(3 * K, 100))
    f = (1e3 * np.einsum("nkji,nkj->nki", ref.R0, d).reshape(n, -1) @ A / 30).reshape(n, 50, 2)
    td = TrainingData(mk, q, f, unloaded=ref)
    model = train_ddca(
        td, robot=robot,
        network=NetworkOptions(hidden=8, encoding="deflection", linear_cascade=True, max_cascades=1),
        training=TrainingOptions(max_epochs=3, progress=False),
    )  # fmt: skip
    pred = model.predict_all(mk, q, reference=ref)[0]
    assert np.abs(pred - f).max() < 1e-3 * np.abs(f).max()
    assert model.history[0]["kind"] == "linear"


def test_every_prediction_path_agrees(deflection_model):
    model, path, ds = deflection_model
    est = ce.Estimator.load(path, mode="ddca")
    ref = model.predict(ds.markers[:8], ds.q[:8])  # torch, references from the model's cache
    single = np.stack([est.estimate(ds.markers[i], ds.q[i]).f_body for i in range(8)])
    fast = np.stack([model.predictor()(ds.markers[i], ds.q[i]) for i in range(8)])
    batch = est.estimate_batch(ds.markers[:8], ds.q[:8])
    # float32 networks: 1e-5 N/m against profiles of ~0.1-1 N/m
    np.testing.assert_allclose(single, ref, atol=1e-5)
    np.testing.assert_allclose(fast, ref, atol=1e-5)
    np.testing.assert_allclose(np.stack([r.f_body for r in batch]), ref, atol=1e-5)
    for r, s in zip(batch, (est.estimate(ds.markers[i], ds.q[i]) for i in range(8)), strict=True):
        np.testing.assert_allclose(r.f_world, s.f_world, atol=1e-5)
        np.testing.assert_allclose(r.s, s.s)


def test_batch_with_missing_markers_and_one_configuration(deflection_model):
    model, path, ds = deflection_model
    est = ce.Estimator.load(path, mode="ddca")
    q = ds.q[3]
    mk = np.repeat(ds.markers[3:4], 4, axis=0) + np.random.default_rng(0).normal(0, 1e-4, (4, K, 3))
    mk[1, 5] = np.nan
    mk[2, [0, 7]] = np.nan
    batch = est.estimate_batch(mk, q)
    for i in range(4):
        one = est.estimate(mk[i], q)
        np.testing.assert_allclose(batch[i].f_body, one.f_body, atol=1e-5)
        assert batch[i].extra["n_missing"] == one.extra["n_missing"]
    assert [r.extra["n_missing"] for r in batch] == [0, 1, 2, 0]
    bad = mk.copy()
    bad[3, 2, 1] = np.inf
    with pytest.raises(MeasurementError):
        est.estimate_batch(bad, q)


def test_tracker_runs_on_a_deflection_model(deflection_model):
    model, path, ds = deflection_model
    est = ce.Estimator.load(path, mode="ddca")
    tracker = ce.ForceTracker.from_estimator(est)
    traj = ce.MarkerTrajectory(
        times=np.arange(5) / 100.0,
        positions=np.repeat(ds.markers[:1], 5, axis=0),
        labels=[f"m{k}" for k in range(K)],
    )
    tracked = tracker.run(traj, ds.q[0])
    assert tracked.mean.shape == (5, 50, 2) and np.isfinite(tracked.mean).all()
    direct = est.estimate(ds.markers[0], ds.q[0]).f_body
    # the same measurement every frame: the filter mean closes in on it, frame after frame
    gap = np.abs(tracked.mean - direct).max(axis=(1, 2))
    assert np.all(np.diff(gap) <= 1e-9) and gap[-1] < gap[0]


def test_training_data_validates_a_given_reference(robot):
    q = np.zeros((3, 4))
    ref = unloaded_reference(robot, q, K)
    f = np.zeros((3, 50, 2))
    td = TrainingData(ref.p0, q, f, unloaded=ref)
    assert td.with_unloaded(robot) is td
    with pytest.raises(MeasurementError, match="unloaded"):
        TrainingData(ref.p0, q, f, unloaded=ref.subset(slice(0, 2)))
    with pytest.raises(MeasurementError, match="UnloadedReference"):
        dataclasses.replace(td, unloaded=(ref.p0, ref.R0))


def test_cli_estimate_track_and_adapt_take_a_deflection_checkpoint(
    deflection_model, tmp_path, capsys
):
    from ctcr_est import experiments as ex
    from ctcr_est.cli import main

    model, path, ds = deflection_model
    q = ds.q[2]
    args = [f"--alpha={q[0]},{q[1]}", f"--beta={q[2]},{q[3]}"]  # scenario 3: beta < 0
    frame = tmp_path / "m.npz"
    np.savez(frame, markers=ds.markers[2])
    out = tmp_path / "r.npz"
    argv = ["estimate", "--checkpoint", str(path), "--markers", str(frame), "--mode", "ddca"]
    assert main([*argv, *args, "--out", str(out)]) == 0
    with np.load(out) as r:
        np.testing.assert_allclose(r["f_body"], model.predict(ds.markers[2], q), atol=1e-5)
    rec = tmp_path / "rec.npz"
    ce.MarkerTrajectory(
        times=np.arange(4) / 50.0,
        positions=np.repeat(ds.markers[2:3], 4, axis=0),
        labels=[f"m{k}" for k in range(K)],
    ).to_npz(rec)
    tracked = tmp_path / "t.npz"
    assert main(["track", str(rec), "--checkpoint", str(path), *args, "--out", str(tracked)]) == 0
    with np.load(tracked) as t:
        assert t["mean"].shape == (4, 50, 2) and np.isfinite(t["mean"]).all()
    recorded = ex.simulate_recorded(tmp_path / "recorded.npz", n=20, seed=5)
    adapted = tmp_path / "ad.safetensors"
    argv = ["adapt", "--checkpoint", str(path), "--recorded", str(recorded), "--out", str(adapted)]
    assert main(argv) == 0
    after = load_checkpoint(adapted)
    assert after.network.encoding == model.network.encoding
    assert after.n_cascades == model.n_cascades + 1
    capsys.readouterr()


def test_response_features_invert_the_linear_response(robot):
    """A small load: the response features are the ridge amplitudes of the dictionary, whose
    profile must put the load where it is (the largest amplitude next to mu)."""
    from ctcr_est.kinematics import UnloadedKinematics
    from learn import RESPONSE, response_features

    q = ce.Configuration(alpha=(0.4, 1.0), beta=(-0.02, -0.01))
    S = robot.length(q)
    loads = ce.GaussianLoads(ax=[0.05], ay=[0.0], mu=[0.6 * S], c=[1000.0])
    y = _markers(robot, q, loads)
    ref = unloaded_reference(
        robot, q.as_vector(), K, kinematics=UnloadedKinematics(robot), response=True
    )
    assert ref.response.shape == (1, 96, 3 * K)
    c = response_features(y[None], ref)[0]
    G = RESPONSE["n_grid"]
    d1 = c[:G]  # the clean-marker penalty's d1 amplitudes
    mus = np.linspace(0.01, 0.99, G) * S
    assert abs(mus[int(np.argmax(d1))] - 0.6 * S) < 2 * (mus[1] - mus[0])
    assert np.abs(c[G : 2 * G]).max() < 0.2 * d1.max()  # almost nothing along d2


def test_absurd_markers_raise_instead_of_returning_nan(deflection_model):
    model, path, ds = deflection_model
    est = ce.Estimator.load(path, mode="ddca")
    huge = np.full((K, 3), 1e300)
    # the estimator refuses them before any work (the robot cannot reach them)
    with pytest.raises(MeasurementError, match=r"1e\+300 m from the robot base"):
        est.estimate(huge, ds.q[0])
    with pytest.raises(MeasurementError, match=r"1e\+300 m from the robot base"):
        est.estimate_batch(huge[None], ds.q[0])
    with pytest.raises(MeasurementError, match="absurdly far"):
        model.predict(huge, ds.q[0])

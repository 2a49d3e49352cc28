"""learn/: encodings, options, metrics, the DDCA/MLP networks, training protocols, fast path.

Data are a tiny synthetic smooth map (no solver): Gaussian-bump profiles, markers a smooth
function of the profile and the configuration.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import ctcr_est as ce
from ctcr_est.errors import ConfigurationError, MeasurementError
from learn import (
    DDCA,
    MLP,
    NetworkOptions,
    TrainingData,
    TrainingOptions,
    adapt,
    encode,
    encode_q,
    encoding_width,
    extend_ddca,
    invariant_features,
    mean_profile_error,
    mean_profile_rms,
    train_ddca,
    train_mlp,
)

K = 6
N_S = 50


def make_data(n: int, peaks: int, seed: int, K: int = K, world: bool = False) -> TrainingData:
    """Profiles with ``peaks`` Gaussian bumps; markers a fixed smooth map of their moments and q."""
    rng = np.random.default_rng(seed)
    q = np.concatenate([rng.uniform(0.0, 1.5, (n, 2)), rng.uniform(-0.01, 0.0, (n, 2))], 1)
    s = np.linspace(0.0, 1.0, N_S)
    amp = rng.uniform(-1.0, 1.0, (n, peaks, 2))
    mu = rng.uniform(0.2, 1.0, (n, peaks))
    bumps = np.exp(-30.0 * (s[None, None, :, None] - mu[:, :, None, None]) ** 2)
    f = (amp[:, :, None, :] * bumps).sum(1)
    basis = np.stack([s**k for k in range(3)])  # (3, n_s)
    moments = np.einsum("ks,nsc->nkc", basis, f).reshape(n, -1) / N_S  # (n, 6)
    A = np.random.default_rng(1234).normal(size=(10, 3 * K))
    latent = np.concatenate([5.0 * moments, np.cos(q[:, :2]), 100.0 * q[:, 2:]], 1)
    t = np.linspace(0.0, 1.0, K + 1)[1:]
    straight = np.stack([0.0 * t, 0.0 * t, t], -1)
    markers = 0.05 * np.tanh(latent @ A).reshape(n, K, 3) + straight
    f_world = None
    if world:
        ang = q[:, :1, None]  # a toy body->world rotation about z
        f_world = np.concatenate(
            [
                np.cos(ang) * f[..., :1] - np.sin(ang) * f[..., 1:],
                np.sin(ang) * f[..., :1] + np.cos(ang) * f[..., 1:],
                np.zeros_like(f[..., :1]),
            ],
            -1,
        )
    return TrainingData(markers, q, f, f_world=f_world, name=f"{peaks} peaks")


@pytest.fixture(scope="module")
def robot() -> ce.Robot:
    return ce.load_robot("paper_2tube")


def fast_opts(**kw: object) -> TrainingOptions:
    base = dict(max_epochs=30, progress=False, num_threads=1, batch_size=32)
    base.update(kw)
    return TrainingOptions(**base)  # type: ignore[arg-type]


NET = NetworkOptions(hidden=32, max_cascades=3)


# ------------------------------------------------------------------------------------ options
def test_options_reject_unknown_keys_naming_them() -> None:
    with pytest.raises(ConfigurationError, match="hiden"):
        NetworkOptions.from_dict({"hiden": 10}, origin="train.toml [network]")
    with pytest.raises(ConfigurationError, match=r"train\.toml.*lr"):
        TrainingOptions.from_dict({"lr": 1e-3}, origin="train.toml")
    opts = TrainingOptions.from_dict({"learning_rate": 0.01, "max_epochs": 5})
    assert opts.learning_rate == 0.01 and opts.max_epochs == 5
    assert NetworkOptions.from_dict(NET.to_dict()) == NET


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"hidden": 0}, "hidden"),
        ({"hidden": True}, "hidden"),
        ({"encoding": "pixels"}, "encoding"),
        ({"target_frame": "tip"}, "target_frame"),
        ({"cascade_tol": -1.0}, "cascade_tol"),
        ({"dtype": "float16"}, "dtype"),
    ],
)
def test_network_options_reject_bad_values(kw: dict, field: str) -> None:
    with pytest.raises(ConfigurationError, match=field):
        NetworkOptions(**kw)


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"max_epochs": 2.5}, "max_epochs"),
        ({"validation_fraction": 1.0}, "validation_fraction"),
        ({"beta2": 1.0}, "beta2"),
        ({"device": "tpu"}, "device"),
        ({"alpha": "0.1"}, "alpha"),
    ],
)
def test_training_options_reject_bad_values(kw: dict, field: str) -> None:
    with pytest.raises(ConfigurationError, match=field):
        TrainingOptions(**kw)


def test_defaults_are_the_papers() -> None:
    t, n = TrainingOptions(), NetworkOptions()
    assert (t.learning_rate, t.max_epochs, t.tol, t.beta1, t.beta2, t.eps, t.alpha) == (
        1e-3,
        200,
        1e-4,
        0.9,
        0.999,
        1e-8,
        0.1,
    )
    assert (n.hidden, n.cascade_tol, n.target_frame, n.encoding) == (480, 0.01, "body", "raw")


# ------------------------------------------------------------------------------------ features
def test_q_encoding_and_raw_width() -> None:
    q = np.array([[0.3, -2.0, -0.01, 0.0]])
    e = encode_q(q)
    np.testing.assert_allclose(
        e, [[math.sin(0.3), math.sin(-2.0), math.cos(0.3), math.cos(-2.0), -0.01, 0.0]]
    )
    np.testing.assert_allclose(encode_q(q + np.array([2 * np.pi, 0, 0, 0])), e, atol=1e-12)
    markers = np.arange(K * 3, dtype=float).reshape(K, 3)
    x = encode(markers, q[0], "raw")
    assert x.shape == (1, encoding_width("raw", K, 2)) == (1, 3 * K + 6)
    np.testing.assert_array_equal(x[0, : 3 * K], markers.ravel())


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(size=(3, 3))
    Q, R = np.linalg.qr(A)
    Q = Q * np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    return Q


def test_invariant_features_are_rigid_motion_invariant_and_not_trivial() -> None:
    rng = np.random.default_rng(1)
    data = make_data(8, 2, seed=3)
    feats = invariant_features(data.markers)
    assert feats.shape == (8, (K - 1) + (K - 2) + 2 * (K - 3))
    Rm, t = _random_rotation(rng), rng.normal(size=3)
    moved = data.markers @ Rm.T + t
    np.testing.assert_allclose(invariant_features(moved), feats, atol=1e-9)
    # not invariant to a non-rigid change: bend one marker
    bent = data.markers.copy()
    bent[:, 3, 0] += 0.01
    assert np.abs(invariant_features(bent) - feats).max() > 1e-3
    # the raw encoding does change under the rigid motion
    assert np.abs(encode(moved, data.q, "raw") - encode(data.markers, data.q, "raw")).max() > 1e-3


def test_invariant_features_on_a_helix_match_its_curvature_and_torsion() -> None:
    # helix radius r, pitch 2 pi c: curvature r/(r^2+c^2), torsion c/(r^2+c^2)
    r, c = 0.05, 0.02
    t = np.linspace(0, 2.0, 200)
    pts = np.stack([r * np.cos(t), r * np.sin(t), c * t], -1)[None]
    f = invariant_features(pts)
    Kp = pts.shape[1]
    kappa = f[0, Kp - 1 : 2 * Kp - 3]
    tc, ts = f[0, 2 * Kp - 3 : 3 * Kp - 6], f[0, 3 * Kp - 6 :]
    np.testing.assert_allclose(kappa, r / (r * r + c * c), rtol=1e-3)
    phi = np.arctan2(ts, tc)
    ds = np.sqrt(r * r + c * c) * (t[1] - t[0])
    np.testing.assert_allclose(phi / ds, c / (r * r + c * c), rtol=1e-3)


def test_features_numpy_and_torch_agree() -> None:
    data = make_data(5, 1, seed=4)
    for enc in ("raw", "invariant"):
        a = encode(data.markers, data.q, enc)
        b = encode(torch.from_numpy(data.markers), torch.from_numpy(data.q), enc)
        assert isinstance(b, torch.Tensor)
        np.testing.assert_allclose(b.numpy(), a, atol=1e-12)


def test_bad_markers_raise_measurement_error() -> None:
    data = make_data(3, 1, seed=5)
    bad = data.markers.copy()
    bad[1, 2] = np.nan
    with pytest.raises(MeasurementError, match=r"markers\[1, 2, 0\]"):
        encode(bad, data.q, "raw")
    with pytest.raises(MeasurementError, match=r"\(K, 3\)"):
        encode(data.markers[..., :2], data.q)
    with pytest.raises(MeasurementError, match="K >= 3"):
        encode(data.markers[:, :2], data.q, "invariant")
    dup = data.markers.copy()
    dup[:, 1] = dup[:, 0]
    with pytest.raises(MeasurementError, match="coincide"):
        invariant_features(dup)
    with pytest.raises(MeasurementError, match="samples"):
        encode(data.markers, data.q[:2])


# ------------------------------------------------------------------------------------- metrics
def test_profile_error_and_rms_by_hand() -> None:
    target = np.zeros((2, 50, 2))
    pred = np.zeros((2, 50, 2))
    pred[0, :, 0] = 3.0
    pred[0, :, 1] = 4.0  # norm 5 on every point of sample 0, 0 on sample 1
    assert mean_profile_error(pred, target) == pytest.approx(2.5)
    assert mean_profile_rms(pred, target) == pytest.approx(math.sqrt(12.5))
    with pytest.raises(MeasurementError, match="same shape"):
        mean_profile_error(pred, target[:, :, :1])
    pred[1, 3, 1] = np.nan
    with pytest.raises(MeasurementError, match="non-finite"):
        mean_profile_rms(pred, target)


def test_training_data_validation() -> None:
    d = make_data(4, 1, seed=0)
    with pytest.raises(MeasurementError, match="f_body"):
        TrainingData(d.markers, d.q, d.f_body[:, :, :1])
    with pytest.raises(MeasurementError, match=r"q must have shape \(4, 2m\)"):
        TrainingData(d.markers, d.q[:3], d.f_body)
    mk = d.markers.copy()
    mk[2, 0, 1] = np.inf
    with pytest.raises(MeasurementError, match=r"markers\[2, 0, 1\]"):
        TrainingData(mk, d.q, d.f_body)

    class DS:  # duck-typed dataset with one sample whose marker is not exposed
        markers = mk.copy()
        q, f_body, f_world = d.q, d.f_body, None

    DS.markers[2, 0] = np.nan
    with pytest.raises(MeasurementError):
        TrainingData.from_dataset(DS)
    assert TrainingData.from_dataset(DS, missing="drop").n == 3


# ------------------------------------------------------------------------------------ networks
def test_ddca_forward_shapes_and_frozen_cascades() -> None:
    gen = torch.Generator().manual_seed(0)
    net = DDCA(10, 100, hidden=16)
    with pytest.raises(ConfigurationError, match="no cascade"):
        net(torch.zeros(3, 10))
    for _ in range(3):
        net.append(net.new_cascade(gen))
    assert [c.hidden.in_features for c in net.cascades] == [10, 110, 210]
    out = net(torch.randn(7, 10, generator=gen))
    assert out.shape == (3, 7, 100)
    assert not any(p.requires_grad for p in net.parameters())
    # cascade n sees (x, z_1..z_{n-1}): its output equals the cascade applied to that input
    x = torch.randn(4, 10, generator=gen)
    z = net(x)
    inp = torch.cat([x, z[0], z[1]], -1)
    torch.testing.assert_close(net.cascades[2](inp), z[2])
    mlp = MLP(10, 100, depth=3, hidden=16)
    assert mlp(x).shape == (4, 100) and mlp.depth == 3


def test_single_mode_learns_and_is_deterministic(robot: ce.Robot) -> None:
    data = make_data(300, 1, seed=10)
    m1 = train_ddca(data, robot=robot, network=NET, training=fast_opts())
    m2 = train_ddca(data, robot=robot, network=NET, training=fast_opts())
    assert 1 <= m1.n_cascades <= NET.max_cascades
    for a, b in zip(m1.net.state_dict().values(), m2.net.state_dict().values()):
        assert torch.equal(a, b)
    test = make_data(100, 1, seed=11)
    pred = m1.predict(test.markers, test.q)
    assert pred.shape == (100, N_S, 2)
    baseline = mean_profile_error(
        np.broadcast_to(data.f_body.mean(0), test.f_body.shape), test.f_body
    )
    assert mean_profile_error(pred, test.f_body) < 0.85 * baseline
    kept = [h for h in m1.history if h["kept"]]
    assert [h["cascade"] for h in kept] == list(range(m1.n_cascades))
    assert all(len(h["train_loss"]) == h["epochs"] <= 30 for h in m1.history)
    # every kept cascade improved the validation error
    errs = [h["val_error"] for h in kept]
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert m1.predict_all(test.markers, test.q).shape == (m1.n_cascades, 100, N_S, 2)
    # single sample keeps the (n_s, c) shape
    assert m1.predict(test.markers[0], test.q[0]).shape == (N_S, 2)


def test_cascade_tolerance_stops_growth(robot: ce.Robot) -> None:
    data = make_data(200, 1, seed=12)
    m = train_ddca(
        data,
        robot=robot,
        network=NetworkOptions(hidden=16, cascade_tol=1e9, max_cascades=5),
        training=fast_opts(max_epochs=10),
    )
    # the first cascade always stays; the second is trained, then growth stops
    assert len(m.history) == 2 and m.n_cascades in (1, 2)
    m1 = train_ddca(
        data,
        robot=robot,
        network=NetworkOptions(hidden=16, cascade_tol=0.0, max_cascades=1),
        training=fast_opts(max_epochs=5),
    )
    assert m1.n_cascades == 1 and len(m1.history) == 1


def test_early_stopping_patience(robot: ce.Robot) -> None:
    data = make_data(100, 1, seed=13)
    m = train_ddca(
        data,
        robot=robot,
        network=NetworkOptions(hidden=16, max_cascades=1),
        training=fast_opts(max_epochs=200, tol=1e6, n_iter_no_change=3),
    )
    # tol so large that no epoch after the first counts as progress: the first sets the best,
    # then n_iter_no_change + 1 epochs without progress stop the run
    assert m.history[0]["epochs"] == 5 and m.history[0]["stop"] == "no_improvement"


def test_transfer_modes(robot: ce.Robot) -> None:
    sets = [make_data(200, p, seed=20 + p) for p in (1, 2, 3)]
    tr = train_ddca(sets, robot=robot, mode="transfer", network=NET, training=fast_opts())
    assert tr.n_cascades == 3
    assert [h["dataset"] for h in tr.history] == [0, 1, 2]
    opt = train_ddca(sets, robot=robot, mode="transfer_opt", network=NET, training=fast_opts())
    per_set = [sum(h["kept"] for h in opt.history if h["dataset"] == i) for i in range(3)]
    assert all(1 <= c <= NET.max_cascades for c in per_set)
    assert sum(per_set) == opt.n_cascades
    with pytest.raises(ConfigurationError, match="one dataset"):
        train_ddca(sets, robot=robot, mode="single", network=NET, training=fast_opts())
    with pytest.raises(ConfigurationError, match="mode"):
        train_ddca(sets, robot=robot, mode="stacked", network=NET)  # type: ignore[arg-type]


def test_extend_and_adapt_keep_earlier_cascades_frozen(robot: ce.Robot) -> None:
    base = train_ddca(make_data(200, 1, seed=30), robot=robot, network=NET, training=fast_opts())
    before = {k: v.clone() for k, v in base.net.state_dict().items()}
    recorded = make_data(40, 2, seed=31)
    adapted = adapt(base, recorded, training=fast_opts(max_epochs=200, batch_size=8))
    assert adapted.n_cascades == base.n_cascades + 1
    after = adapted.net.state_dict()
    for k, v in before.items():
        assert torch.equal(after[k], v), k
        assert torch.equal(base.net.state_dict()[k], v)  # the original is untouched
    assert adapted.history[-1]["round"] == 1
    # the new cascade is fitted to the recorded data
    err_base = mean_profile_error(base.predict(recorded.markers, recorded.q), recorded.f_body)
    err_new = mean_profile_error(adapted.predict(recorded.markers, recorded.q), recorded.f_body)
    assert err_new < err_base
    more = extend_ddca(adapted, [make_data(60, 3, seed=32)], mode="transfer", training=fast_opts())
    assert more.n_cascades == adapted.n_cascades + 1
    with pytest.raises(MeasurementError, match="K, m, n_s"):
        adapt(base, make_data(40, 1, seed=33, K=K + 1), training=fast_opts())


def test_mlp_baseline_union_and_l2(robot: ce.Robot) -> None:
    sets = [make_data(150, p, seed=40 + p) for p in (1, 2)]
    m = train_mlp(sets, robot=robot, depth=2, network=NET, training=fast_opts())
    assert m.kind == "mlp" and m.net.depth == 2 and m.n_outputs == 1
    assert m.predict_all(sets[1].markers[:3], sets[1].q[:3]).shape == (1, 3, N_S, 2)
    assert m.training["datasets"] == [{"name": "1 peaks", "n": 150}, {"name": "2 peaks", "n": 150}]

    def wnorm(alpha: float) -> float:
        mm = train_mlp(sets[0], robot=robot, depth=1, network=NET, training=fast_opts(alpha=alpha))
        return sum(
            float((p.detach() ** 2).sum()) for n, p in mm.net.named_parameters() if "weight" in n
        )

    assert wnorm(50.0) < 0.7 * wnorm(0.0)
    with pytest.raises(ConfigurationError, match="depth"):
        train_mlp(sets, robot=robot, depth=0)


def test_world_frame_target(robot: ce.Robot) -> None:
    data = make_data(100, 1, seed=50, world=True)
    net = NetworkOptions(hidden=16, max_cascades=1, target_frame="world")
    m = train_ddca(data, robot=robot, network=net, training=fast_opts(max_epochs=5))
    assert m.predict(data.markers[:2], data.q[:2]).shape == (2, N_S, 3)
    assert m.residual_cov.shape == (1, 150, 150)
    with pytest.raises(ConfigurationError, match="f_world"):
        train_ddca(make_data(50, 1, seed=51), robot=robot, network=net, training=fast_opts())


def test_predictor_matches_torch_and_checks_input(robot: ce.Robot) -> None:
    data = make_data(150, 1, seed=60)
    for enc in ("raw", "invariant"):
        net = NetworkOptions(hidden=32, max_cascades=2, encoding=enc)
        m = train_ddca(data, robot=robot, network=net, training=fast_opts(max_epochs=10))
        fast = m.predictor()
        ref = m.predict_all(data.markers[:4], data.q[:4])
        for i in range(4):
            np.testing.assert_allclose(
                fast.predict_all(data.markers[i], data.q[i]), ref[:, i], atol=1e-5
            )
            np.testing.assert_allclose(fast(data.markers[i], data.q[i]), ref[-1, i], atol=1e-5)
        q0 = ce.Configuration.from_vector(data.q[0])
        np.testing.assert_allclose(fast(data.markers[0], q0), ref[-1, 0], atol=1e-5)
    mk = data.markers[0].copy()
    mk[4, 2] = np.nan
    with pytest.raises(MeasurementError, match=r"markers\[0, 4, 2\]"):
        fast(mk, data.q[0])
    with pytest.raises(MeasurementError, match=r"\(6, 3\)"):
        fast(data.markers[0, :5], data.q[0])
    with pytest.raises(MeasurementError, match=r"\(4,\)"):
        fast(data.markers[0], data.q[0, :3])
    mlp = train_mlp(data, robot=robot, depth=2, network=NET, training=fast_opts(max_epochs=5))
    np.testing.assert_allclose(
        mlp.predictor()(data.markers[0], data.q[0]),
        mlp.predict(data.markers[0], data.q[0]),
        atol=1e-5,
    )


def test_training_restores_torch_state_and_shows_progress(
    robot: ce.Robot, capsys: pytest.CaptureFixture[str]
) -> None:
    threads = torch.get_num_threads()
    det = torch.are_deterministic_algorithms_enabled()
    data = make_data(60, 1, seed=70)
    train_ddca(
        data,
        robot=robot,
        network=NetworkOptions(hidden=8, max_cascades=1),
        training=TrainingOptions(max_epochs=3, num_threads=1, progress=True),
    )
    assert torch.get_num_threads() == threads
    assert torch.are_deterministic_algorithms_enabled() == det
    assert "loss=" in capsys.readouterr().err


def test_cuda_request_without_cuda_is_a_configuration_error(robot: ce.Robot) -> None:
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(ConfigurationError, match="cuda"):
        train_ddca(make_data(20, 1, seed=0), robot=robot, training=fast_opts(device="cuda"))


def test_robot_with_other_tube_count_is_rejected() -> None:
    rod = ce.load_robot("rod")
    with pytest.raises(MeasurementError, match="tubes"):
        train_ddca(make_data(20, 1, seed=0), robot=rod, training=fast_opts())


@pytest.mark.slow
def test_paper_sized_ddca_beats_linear_regression(robot: ce.Robot) -> None:
    data = make_data(1000, 2, seed=80, K=12)
    test = make_data(300, 2, seed=81, K=12)
    m = train_ddca(data, robot=robot, training=fast_opts(max_epochs=200, batch_size=200))
    A = np.c_[encode(data.markers, data.q), np.ones(data.n)]
    W = np.linalg.lstsq(A, data.f_body.reshape(data.n, -1), rcond=None)[0]
    linear = (np.c_[encode(test.markers, test.q), np.ones(test.n)] @ W).reshape(test.f_body.shape)
    err = mean_profile_error(m.predict(test.markers, test.q), test.f_body)
    assert err < 0.95 * mean_profile_error(linear, test.f_body)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_training_on_cuda_returns_a_cpu_model(robot: ce.Robot) -> None:
    data = make_data(200, 1, seed=90)
    m = train_ddca(data, robot=robot, network=NET, training=fast_opts(device="cuda"))
    assert m.device.type == "cpu"
    cpu = train_ddca(data, robot=robot, network=NET, training=fast_opts(device="cpu"))
    test = make_data(50, 1, seed=91)
    err_gpu = mean_profile_error(m.predict(test.markers, test.q), test.f_body)
    err_cpu = mean_profile_error(cpu.predict(test.markers, test.q), test.f_body)
    assert err_gpu < 1.2 * err_cpu

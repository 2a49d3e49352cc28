"""The workspace model (issue #12): scenario, masked encoding, uncertainty head, training domain,
kinematics table, and the estimator and tracker on top of them."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
import torch

import ctcr_est as ce
from ctcr_est import experiments as ex
from ctcr_est.errors import ConfigurationError, MeasurementError
from ctcr_est.kinematics_table import KinematicsTable
from ctcr_est.scenario import load_scenario
from learn import (
    NetworkOptions,
    TrainingData,
    TrainingOptions,
    encode,
    encoding_width,
    fit_uncertainty,
    load_checkpoint,
    save_checkpoint,
    train_ddca,
)
from learn.domain import domain_messages, training_domain
from learn.features import unloaded_reference


@pytest.fixture(scope="module")
def robot() -> ce.Robot:
    return ce.load_robot("paper_2tube")


@pytest.fixture(scope="module")
def data() -> ce.Dataset:
    return ce.generate_dataset("paper_2tube", "workspace", n=160, seed=5, progress=False)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data) -> tuple[object, object]:
    """A small masked model with an uncertainty head, domain and a coarse table, saved."""
    cal = ce.generate_dataset("paper_2tube", "workspace", n=60, seed=6, progress=False)
    res = ex.train_model(
        [data],
        mode="single",
        network=NetworkOptions(encoding="masked", linear_cascade=True, hidden=16, max_cascades=1),
        training=TrainingOptions(max_epochs=3, progress=False),
        uncertainty={"hidden": 8, "max_epochs": 3},
        calibration=[cal],
        kinematics_table={"n_delta": 8, "n_beta": 4, "n_u": 4, "tolerance_mm": 1e9},
        out=tmp_path_factory.mktemp("ws") / "ws.safetensors",
    )
    return res.model, res.checkpoint


# ----------------------------------------------------------------------------------- scenario
def test_workspace_scenario_draws_mixed_counts_widths_and_dropout(data) -> None:
    sc = load_scenario("workspace")
    assert sc.peak_counts == (1, 3) and sc.max_missing == 3
    amp = np.hypot(data.loads[:, :, 0], data.loads[:, :, 1])
    counts = (amp > 0).sum(axis=1)
    assert set(counts.tolist()) == {1, 2, 3}
    used = amp > 0
    c = data.loads[:, :, 3][used]
    assert c.min() >= 500.0 and c.max() <= 3000.0 and c.std() > 100.0
    assert (np.abs(data.loads[:, :, 1][used]) > 0).all()  # any direction: ay != 0
    missing = np.isnan(data.markers[:, :, 0]).sum(axis=1)
    assert set(missing.tolist()) <= {0, 1, 2, 3} and missing.max() == 3
    assert np.isfinite(data.markers_clean).all()  # the clean markers keep every marker
    assert np.isnan(data.markers[np.isnan(data.markers[:, :, 0])]).all()  # whole rows


def test_seed_scenarios_keep_their_manifest_keys() -> None:
    d = load_scenario("scenario2").to_dict()
    assert not {"n_peaks_min", "c_range", "max_missing"} & set(d)
    assert load_scenario("scenario2").peak_counts == (1, 1)


def test_peaks_override_fixes_the_count(robot) -> None:
    ds = ce.generate_dataset(robot, "workspace", n=12, seed=3, n_peaks=2, progress=False)
    amp = np.hypot(ds.loads[:, :, 0], ds.loads[:, :, 1])
    assert ((amp > 0).sum(axis=1) == 2).all()


@pytest.mark.parametrize(
    "change", [{"n_peaks_min": 4}, {"c_range": (0.0, 10.0)}, {"max_missing": 12}]
)
def test_bad_workspace_options_name_the_field(change) -> None:
    with pytest.raises(ConfigurationError, match=next(iter(change))):
        load_scenario("workspace").replace(**change)


# ----------------------------------------------------------------------------------- encoding
def test_masked_encoding_zeroes_missing_markers_and_flags_them(robot, data) -> None:
    i = int(np.flatnonzero(np.isnan(data.markers[:, :, 0]).any(axis=1))[0])
    ref = unloaded_reference(robot, data.q[i], 12)
    x = encode(data.markers[i], data.q[i], "masked", reference=ref)
    assert x.shape == (1, encoding_width("masked", 12, 2)) == (1, 52)
    miss = np.isnan(data.markers[i, :, 0])
    d = x[0, :36].reshape(12, 3)
    assert (d[miss] == 0).all() and (x[0, 36:48] == miss).all()
    full = encode(np.where(miss[:, None], ref.p0[0], data.markers[i]), data.q[i],
                  "deflection", reference=ref)  # fmt: skip
    np.testing.assert_allclose(x[0, :36], full[0, :36], atol=1e-12)
    xt = encode(torch.from_numpy(data.markers[i]), torch.from_numpy(data.q[i]), "masked",
                reference=ref)  # fmt: skip
    np.testing.assert_allclose(xt.numpy(), x, atol=1e-9)
    partly = data.markers[i].copy()
    partly[~miss] = partly[~miss]
    partly[np.flatnonzero(~miss)[0], 1] = np.nan
    with pytest.raises(MeasurementError, match="all three coordinates"):
        encode(partly, data.q[i], "masked", reference=ref)
    with pytest.raises(MeasurementError, match="not finite"):
        encode(data.markers[i], data.q[i], "deflection", reference=ref)


def test_other_encodings_refuse_training_data_with_missing_markers(robot, data) -> None:
    td = TrainingData.from_dataset(data, missing="keep")
    with pytest.raises(MeasurementError, match="masked"):
        train_ddca(td, robot=robot, mode="single", network=NetworkOptions(encoding="deflection"),
                   training=TrainingOptions(max_epochs=1, progress=False))  # fmt: skip
    with pytest.raises(MeasurementError, match="missing='drop'"):
        TrainingData.from_dataset(data)


def test_fast_path_batch_and_torch_agree_on_missing_markers(trained, data) -> None:
    model, _ = trained
    rows = np.flatnonzero(np.isnan(data.markers[:, :, 0]).any(axis=1))[:4]
    pred = model.predictor()
    ref = model.reference(data.q[rows])
    torch_out = model.predict(data.markers[rows], data.q[rows], reference=ref)
    batch = pred.batch(data.markers[rows], data.q[rows], ref)
    one = np.stack([pred(data.markers[i], data.q[i]) for i in rows])
    np.testing.assert_allclose(batch, torch_out, atol=1e-4)
    np.testing.assert_allclose(one, torch_out, atol=1e-4)


def test_augmentation_redraws_noise_and_dropout(robot, data) -> None:
    from learn.train.splits import augmenter

    td = TrainingData.from_dataset(data, missing="keep").with_unloaded(robot)
    assert td.marker_noise == 1e-4 and td.max_missing == 3 and td.markers_clean is not None
    draw = augmenter(td, np.arange(50), "masked")
    a, b = draw(np.random.default_rng(0)), draw(np.random.default_rng(1))
    assert a.shape == (50, 52) and not np.allclose(a, b)
    mask = a[:, 36:48]
    assert set(mask.sum(axis=1).astype(int).tolist()) <= {0, 1, 2, 3}
    # deflections of seen markers differ from the clean ones by noise of about 0.1 mm
    clean = encode(td.markers_clean[:50], td.q[:50], "masked", reference=td.unloaded.subset(
        np.arange(50)))  # fmt: skip
    seen = mask == 0
    d = (a[:, :36] - clean[:, :36]).reshape(50, 12, 3)[seen]
    assert 0.07 < d.std() < 0.13
    fm = train_ddca(td, robot=robot, mode="single",
                    network=NetworkOptions(encoding="masked", hidden=8, max_cascades=1),
                    training=TrainingOptions(max_epochs=3, progress=False, augment=True))  # fmt: skip
    assert fm.history[0]["epochs"] == 3


# ----------------------------------------------------------------------------------- uncertainty
def test_uncertainty_head_follows_heteroscedastic_noise(robot) -> None:
    """Targets whose noise grows with one input: the head's sigma must grow with it and the
    calibration must hold 68 % within +-1 sigma on held-out samples."""
    rng = np.random.default_rng(0)
    ds = ce.generate_dataset(robot, "scenario2", n=400, seed=9, progress=False)
    td = TrainingData.from_dataset(ds)
    fm = train_ddca(td, robot=robot, mode="single",
                    network=NetworkOptions(encoding="raw", linear_cascade=True, max_cascades=1),
                    training=TrainingOptions(max_epochs=1, progress=False))  # fmt: skip
    scale = 0.05 + 0.5 * (np.sin(ds.q[:, 0]) > 0.5)  # two noise levels set by alpha_1
    noisy = ds.f_body + rng.normal(size=ds.f_body.shape) * scale[:, None, None]
    fit = TrainingData(ds.markers[:300], ds.q[:300], noisy[:300])
    cal = TrainingData(ds.markers[300:], ds.q[300:], noisy[300:])
    info = fit_uncertainty(
        fm,
        fit,
        cal,
        hidden=16,
        max_epochs=100,
        batch_size=32,
        learning_rate=3e-3,
        n_iter_no_change=15,
    )
    assert abs(info["coverage_1sigma"] - 0.683) < 0.02
    sig = fm.predict_std(ds.markers, ds.q).mean(axis=(1, 2))
    hi, lo = scale > 0.3, scale < 0.3
    assert sig[hi].mean() > 2.0 * sig[lo].mean()  # a constant head gives 1
    mean, std = fm.predictor().with_std(ds.markers[0], ds.q[0])
    # the raw encoding's float32 fast path differs from torch by ~1e-3 N/m in the mean, which
    # the head sees as input
    np.testing.assert_allclose(std, fm.predict_std(ds.markers[0], ds.q[0]), rtol=3e-2)
    np.testing.assert_allclose(mean, fm.predictor()(ds.markers[0], ds.q[0]), atol=1e-6)


def test_checkpoint_keeps_head_domain_and_table(trained, data) -> None:
    model, path = trained
    back = load_checkpoint(path)
    assert back.uncertainty is not None and back.uncertainty_info["scale"] > 0
    np.testing.assert_allclose(back.predict_std(data.markers[:3], data.q[:3]),
                               model.predict_std(data.markers[:3], data.q[:3]), rtol=1e-5)  # fmt: skip
    assert back.domain["n_peaks"] == [1, 3] and back.domain["max_missing"] == 3
    assert back.domain["directions"] == "d1d2" and back.domain["c_range"] == [500.0, 3000.0]
    assert len(back.domain["deflection_mm"]["per_marker_max"]) == 12
    assert back.kinematics_table is not None
    np.testing.assert_array_equal(back.kinematics_table.values, model.kinematics_table.values)


# ----------------------------------------------------------------------------------- domain
def test_domain_messages_flag_units_and_missing_markers(data) -> None:
    dom = training_domain([load_scenario("workspace").to_dict()], data.markers_clean,
                          data.markers_clean)  # fmt: skip
    assert domain_messages(dom, 0, np.zeros(12)) == []
    dom["deflection_mm"]["per_marker_max"] = [1.0] * 12
    msgs = domain_messages(dom, 5, np.array([0.1] * 11 + [1e3]))
    assert any("5 markers missing" in m for m in msgs)
    assert any("marker 11" in m and "units" in m for m in msgs)


def test_estimator_warns_once_and_lists_the_reason(trained, data, caplog) -> None:
    _, path = trained
    est = ce.Estimator.load(path, mode="ddca")
    i = int(np.flatnonzero(~np.isnan(data.markers[:, :, 0]).any(axis=1))[0])
    ok = est.estimate(data.markers[i], data.q[i])
    assert "outside_domain" not in ok.extra and ok.extra["uncertainty"] == "network"
    with pytest.raises(MeasurementError, match="look like millimetres"):
        est.estimate(data.markers[i] * 1000.0, data.q[i])  # mm read as m: refused before work
    shifted = data.markers[i] + np.array([0.0, 0.02, 0.0])  # a 20 mm registration error
    with caplog.at_level(logging.WARNING, logger="ctcr_est.estimator"):
        for _ in range(3):
            bad = est.estimate(shifted, data.q[i])
    assert any("units" in m for m in bad.extra["outside_domain"])
    # the same as typed fields of the result
    assert ok.outside_domain == () and ok.uncertainty == "network"
    assert bad.outside_domain == tuple(bad.extra["outside_domain"])
    assert sum("outside the training domain" in r.message for r in caplog.records) == 1
    assert np.isfinite(bad.f_body).all() and np.isfinite(bad.f_body_std).all()


def test_estimator_takes_missing_markers_without_filling(trained, data) -> None:
    _, path = trained
    model = load_checkpoint(path)
    model.kinematics_table = None  # exact references, as model.predict
    est = ce.Estimator(model.robot, "ddca", model=model)
    i = int(np.flatnonzero(np.isnan(data.markers[:, :, 0]).sum(axis=1) == 3)[0])
    r = est.estimate(data.markers[i], data.q[i])
    assert r.extra["n_missing"] == 3
    expect = model.predict(data.markers[i], data.q[i])
    np.testing.assert_allclose(r.f_body, expect, atol=1e-4)
    gone = data.markers[i].copy()
    gone[:7] = np.nan
    with pytest.raises(MeasurementError, match="at least half"):
        est.estimate(gone, data.q[i])
    batch = est.estimate_batch(data.markers[:6], data.q[:6])
    for j, b in enumerate(batch):
        np.testing.assert_allclose(b.f_body, est.estimate(data.markers[j], data.q[j]).f_body,
                                   atol=1e-4)  # fmt: skip
        assert b.f_body_std is not None


def test_estimator_serves_covered_configurations_from_the_table(trained, data) -> None:
    """A table as fine as the shipped one: the estimate at a covered q matches the exact-reference
    estimate to a small fraction of its own uncertainty."""
    _, path = trained
    model = load_checkpoint(path)
    model.kinematics_table = KinematicsTable.build(
        model.robot, 12, 0.5, n_delta=48, n_beta=6, n_u=6, tolerance_mm=0.05, workers=1
    )
    covered = [i for i in range(len(data))
               if model.kinematics_table.covers(ce.Configuration.from_vector(data.q[i]))]  # fmt: skip
    assert covered
    with_table = ce.Estimator(model.robot, "ddca", model=model)
    exact = load_checkpoint(path)
    exact.kinematics_table = None
    no_table = ce.Estimator(exact.robot, "ddca", model=exact)
    for i in covered[:5]:
        a = with_table.estimate(data.markers[i], data.q[i])
        b = no_table.estimate(data.markers[i], data.q[i])
        assert np.abs(a.f_body - b.f_body).max() < 0.05 * b.f_body_std.mean()
        np.testing.assert_allclose(a.f_world, b.f_world, atol=0.05 * b.f_body_std.mean())


def test_hybrid_and_ipopt_say_how_they_got_there(trained, data) -> None:
    _, path = trained
    i = int(np.flatnonzero(~np.isnan(data.markers[:, :, 0]).any(axis=1))[0])
    hybrid = ce.Estimator.load(path, mode="hybrid", n_loads=1)
    r = hybrid.estimate(data.markers[i], data.q[i])
    assert r.prior in ("kept", "weakened", "dropped", "fallback")
    assert np.isfinite(r.ddca_residual)
    assert (r.prior != "fallback") == r.converged
    assert r.ipopt_status and np.isfinite(r.prior_statistic)
    ipopt = ce.Estimator(hybrid.robot, "ipopt", n_loads=1)
    r2 = ipopt.estimate(data.markers[i], data.q[i])
    assert r2.prior == "" and r2.outside_domain == ()
    assert r2.uncertainty == ("laplace" if r2.f_body_std is not None else "")


def test_tracker_uses_the_per_frame_sigma(trained, data) -> None:
    _, path = trained
    est = ce.Estimator.load(path, mode="ddca")
    cov_fn = est.measurement_covariance
    assert callable(cov_fn)
    r = est.estimate(data.markers[0], data.q[0])
    R = cov_fn(r)
    np.testing.assert_allclose(np.sqrt(np.diag(R)), r.f_body_std.reshape(-1), rtol=2e-3)
    tracker = ce.ForceTracker.from_estimator(est)
    for t in range(3):
        step = tracker.step(0.01 * (t + 1), data.markers[t], data.q[t])
        assert not step.flags.missing


# ----------------------------------------------------------------------------------- table
def test_kinematics_table_is_exact_at_nodes_and_rotates_rigidly(robot) -> None:
    tab = KinematicsTable.build(robot, 6, 0.5, n_delta=6, n_beta=3, n_u=3, tolerance_mm=1e9)
    q = ce.Configuration((0.0, 2 * np.pi / 6), (-0.5 * robot.lengths[0], -0.5 * robot.lengths[1]))
    shape = ce.solve_shape(robot, q, None)
    s = robot.length(q) * np.arange(1, 7) / 6
    p0, R0, Rp = tab.at_markers(q)
    np.testing.assert_allclose(p0, shape.position(s), atol=1e-7)
    np.testing.assert_allclose(R0, shape.frames(s), atol=1e-6)
    np.testing.assert_allclose(Rp, shape.frames(np.linspace(0, robot.length(q), 50)), atol=2e-3)
    turned = ce.Configuration((0.7, 0.7 + 2 * np.pi / 6), q.beta)
    p1, R1, _ = tab.at_markers(turned)
    c, sn = np.cos(0.7), np.sin(0.7)
    Rz = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(p1, p0 @ Rz.T, atol=1e-9)
    np.testing.assert_allclose(R1, Rz @ R0, atol=1e-9)
    outside = ce.Configuration((0.0, 0.0), (-0.6 * robot.lengths[0], 0.0))
    assert not tab.covers(outside)
    with pytest.raises(ConfigurationError, match="outside the kinematics table"):
        tab.at_markers(outside)
    strict = KinematicsTable(
        robot, 6, 0.5, tab.values, tab.n_profile, trusted=np.zeros_like(tab.trusted)
    )
    assert not strict.covers(q)


def test_training_toml_rebuilds_the_shipped_recipe() -> None:
    cfg = ex.load_train_config("configs/training/paper_2tube_default.toml")
    assert cfg.network.encoding == "masked" and cfg.network.linear_cascade
    assert cfg.datasets[0].n >= 100_000 and cfg.datasets[0].n_peaks is None
    assert cfg.uncertainty is not None and cfg.calibration and cfg.kinematics_table
    seeds = {s.seed for s in cfg.datasets} | {s.seed for s in cfg.calibration}
    assert not seeds & {s.seed for s in cfg.tests}
    with pytest.raises(ConfigurationError, match="uncertainty"):
        ex.TrainConfig(uncertainty={"bogus": 1})


def test_unused_save_roundtrip_without_extras(trained, tmp_path) -> None:
    model, _ = trained
    model2 = load_checkpoint(trained[1])
    model2.uncertainty = None
    model2.kinematics_table = None
    model2.domain = {}
    back = load_checkpoint(save_checkpoint(model2, tmp_path / "plain"))
    assert back.uncertainty is None and back.kinematics_table is None and back.domain == {}


def test_options_used_after_training_are_checked_before_it(data) -> None:
    net = NetworkOptions(encoding="raw")
    with pytest.raises(ConfigurationError, match="hiden"):
        ex.train_model([data], mode="single", network=net, uncertainty={"hiden": 3})
    with pytest.raises(ConfigurationError, match="unloaded reference"):
        ex.train_model([data], mode="single", network=net, kinematics_table={"n_delta": 8})


def test_calibrated_scale_is_the_one_the_model_uses(robot) -> None:
    """The coverage fit_uncertainty reports is that of the stored head (its scale applied)."""
    ds = ce.generate_dataset(robot, "scenario2", n=200, seed=19, marker_noise=1e-4,
                             progress=False)  # fmt: skip
    td = TrainingData.from_dataset(ds)
    fm = train_ddca(td, robot=robot, mode="single",
                    network=NetworkOptions(encoding="raw", linear_cascade=True, max_cascades=1),
                    training=TrainingOptions(max_epochs=1, progress=False))  # fmt: skip
    cal = TrainingData(ds.markers[150:], ds.q[150:], ds.f_body[150:])
    fit_uncertainty(fm, TrainingData(ds.markers[:150], ds.q[:150], ds.f_body[:150]), cal,
                    hidden=8, max_epochs=5)  # fmt: skip
    sigma = fm.predict_std(cal.markers, cal.q)
    err = np.abs(fm.predict(cal.markers, cal.q) - cal.f_body)
    assert abs(float(np.mean(err <= sigma)) - 0.683) < 0.02


def test_augmentation_drops_markers_and_redraws_every_epoch(robot, data, monkeypatch) -> None:
    import learn.train.splits as ls

    td = TrainingData.from_dataset(data, missing="keep").with_unloaded(robot)
    draw = ls.augmenter(td, np.arange(100), "masked")
    mask = draw(np.random.default_rng(3))[:, 36:48]
    assert mask.sum(axis=1).max() == 3 and (mask.sum(axis=1) == 0).any()
    calls = []
    real = ls.Split.augmented

    def counted(self, norm, rng):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(self, norm, rng)

    monkeypatch.setattr(ls.Split, "augmented", counted)
    train_ddca(td, robot=robot, mode="single",
               network=NetworkOptions(encoding="masked", hidden=8, max_cascades=1),
               training=TrainingOptions(max_epochs=4, n_iter_no_change=10, progress=False,
                                        augment=True))  # fmt: skip
    assert len(calls) == 3  # fresh inputs for every epoch after the first


def test_trusted_cells_need_their_rotation_neighbours() -> None:
    from ctcr_est.kinematics_table import trusted_cells

    err = np.zeros((6, 2, 2))
    err[3, 1, 0] = 1.0  # one failed centre
    ok = trusted_cells(err, 0.05)
    assert not ok[2, 1, 0] and not ok[3, 1, 0] and not ok[4, 1, 0]
    assert ok[1, 1, 0] and ok[3, 0, 0] and ok[3, 1, 1]
    err[0, 0, 0] = 1.0  # periodic in the rotation
    assert not trusted_cells(err, 0.05)[5, 0, 0]


def test_covered_configurations_need_no_solve(trained, data, monkeypatch) -> None:
    _, path = trained
    model = load_checkpoint(path)
    model.kinematics_table = KinematicsTable.build(
        model.robot, 12, 0.5, n_delta=8, n_beta=3, n_u=3, tolerance_mm=1e9
    )
    est = ce.Estimator(model.robot, "ddca", model=model)

    def no_solve(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise AssertionError("the exact unloaded solve ran for a covered configuration")

    monkeypatch.setattr("ctcr_est.kinematics.UnloadedKinematics.shape", no_solve)
    monkeypatch.setattr("ctcr_est.estimator.Estimator._unloaded", no_solve)
    r = est.estimate(data.markers[0], data.q[0])
    assert np.isfinite(r.f_world).all()


def test_saved_estimate_keeps_the_typed_diagnostics(trained, data, tmp_path) -> None:
    import json

    _, path = trained
    est = ce.Estimator.load(path, mode="ddca")
    r = est.estimate(data.markers[0] + np.array([0.0, 0.02, 0.0]), data.q[0])  # far deflected
    with np.load(r.save(tmp_path / "e.npz")) as z:
        info = json.loads(str(z["info_json"]))
    assert info["outside_domain"] == list(r.outside_domain) and info["outside_domain"]
    assert info["uncertainty"] == "network" and info["prior"] == ""


def test_unloaded_shapes_in_parallel_and_cached_in_the_dataset(
    robot, tmp_path, monkeypatch
) -> None:
    from ctcr_est.kinematics import UnloadedKinematics

    ds = ce.generate_dataset(robot, "workspace", n=24, seed=8, out=tmp_path / "d", progress=False)
    ds = ce.load_dataset(tmp_path / "d")
    item = ex.training_data(ds, "d", True)
    kin = UnloadedKinematics(robot)
    first = ex.with_cached_reference(item, ds, robot, kin, False, False, 2)
    serial = unloaded_reference(robot, item.q, 12)
    np.testing.assert_allclose(first.unloaded.p0, serial.p0, atol=1e-12)
    assert (tmp_path / "d" / "unloaded.npz").is_file()

    def no_solve(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise AssertionError("solved again although the shapes are cached")

    monkeypatch.setattr("ctcr_est.kinematics.UnloadedKinematics.shape", no_solve)
    again = ex.with_cached_reference(item, ds, robot, kin, False, False, 1)
    np.testing.assert_array_equal(again.unloaded.p0, first.unloaded.p0)
    other = dataclasses.replace(item, q=item.q + 1e-3, unloaded=None)
    with pytest.raises(AssertionError, match="solved again"):  # another q: not from the cache
        ex.with_cached_reference(other, ds, robot, kin, False, False, 1)


def test_a_cut_unloaded_cache_is_recomputed(robot, tmp_path) -> None:
    from ctcr_est.kinematics import UnloadedKinematics

    ce.generate_dataset(robot, "workspace", n=8, seed=9, out=tmp_path / "d", progress=False)
    ds = ce.load_dataset(tmp_path / "d")
    item = ex.training_data(ds, "d", True)
    kin = UnloadedKinematics(robot)
    full = ex.with_cached_reference(item, ds, robot, kin, False, False, 1)
    cache = tmp_path / "d" / "unloaded.npz"
    cache.write_bytes(cache.read_bytes()[:500])  # an interrupted write
    again = ex.with_cached_reference(item, ds, robot, kin, False, False, 1)
    np.testing.assert_array_equal(again.unloaded.p0, full.unloaded.p0)

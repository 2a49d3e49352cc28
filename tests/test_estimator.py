"""The Estimator: modes, fallbacks, bad input, batch use, the tracker protocol."""

from __future__ import annotations

import logging

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est.errors import CheckpointMismatchError, ConfigurationError, MeasurementError

ROBOT = ce.load_robot("paper_2tube")


@pytest.fixture(scope="module")
def ddca():
    return ce.Estimator.pretrained("paper_2tube", mode="ddca")


def _frame(n_peaks=1, index=0, noise=1e-4):
    sc = ce.load_scenario("scenario2").replace(n_peaks=n_peaks)
    q, loads, _ = sc.sample(ROBOT, 900 + index)
    S = ROBOT.length(q)
    y = ce.solve_shape(ROBOT, q, loads).position(S * np.arange(1, 13) / 12)
    y = y + np.random.default_rng(index).normal(0.0, noise, y.shape)
    return q, loads, y


def test_ddca_mode_shapes_and_determinism(ddca):
    q, loads, y = _frame()
    a = ddca.estimate(y, q)
    b = ddca.estimate(y, q)
    assert a.mode == "ddca" and a.converged and a.status == "learned"
    assert a.s.shape == (50,) and a.f_body.shape == (50, 2) and a.f_world.shape == (50, 3)
    np.testing.assert_array_equal(a.f_body, b.f_body)
    assert np.all(np.isfinite(a.f_world))
    # world vectors have the body components' magnitude
    np.testing.assert_allclose(
        np.linalg.norm(a.f_world, axis=1), np.linalg.norm(a.f_body, axis=1), rtol=1e-6
    )
    cov = ddca.measurement_covariance
    if callable(cov):  # a model with an uncertainty head: per frame, from its sigma
        cov = cov(a)
    assert cov.shape == (100, 100) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_ddca_best_fit_cascade_reports_a_residual():
    est = ce.Estimator.pretrained(
        "paper_2tube", mode="ddca", options=ce.EstimatorOptions(cascade="best_fit")
    )
    q, loads, y = _frame()
    r = est.estimate(y, q)
    assert 0 <= r.extra["cascade"] < est.model.n_outputs
    assert np.isfinite(r.residual) and r.residual < 2e-3


def test_hybrid_fits_markers_at_least_as_well_as_ddca(ddca):
    hybrid = ddca.with_mode("hybrid")
    for index in range(2):
        q, loads, y = _frame(1, index)
        r = hybrid.estimate(y, q)
        assert r.mode == "hybrid"
        assert r.converged, r.status  # a benign frame: the refinement must not fall back
        assert np.isfinite(r.residual) and r.residual <= r.ddca_residual + 1e-12
        assert r.loads is not None and r.f_body_std is not None


def test_hybrid_falls_back_to_ddca_when_ipopt_fails(ddca, monkeypatch):
    import ctcr_est.hybrid as hybrid

    def broken(*args, **kwargs):
        raise ce.SolverError("synthetic failure", status="test")

    monkeypatch.setattr(hybrid, "estimate_loads", broken)  # what the refinement calls
    q, loads, y = _frame()
    r = ddca.with_mode("hybrid").estimate(y, q)
    assert not r.converged and "fallback" in r.status and "synthetic failure" in r.status
    np.testing.assert_allclose(r.f_body, ddca.estimate(y, q).f_body)


def test_ipopt_mode_needs_no_checkpoint():
    est = ce.Estimator(ROBOT, mode="ipopt", n_loads=1)
    q, loads, y = _frame(1, 1, noise=0.0)
    r = est.estimate(y, q)
    assert r.mode == "ipopt" and r.converged and r.residual < 1e-5


def test_missing_markers(ddca):
    q, loads, y = _frame()
    y1 = y.copy()
    y1[[3, 8]] = np.nan
    r = ddca.estimate(y1, q)
    assert r.extra["n_missing"] == 2 and np.all(np.isfinite(r.f_body))
    assert "outside_domain" not in r.extra  # the shipped model was trained with 0-3 missing
    y1[[1, 5]] = np.nan
    r4 = ddca.estimate(y1, q)  # more than trained: estimated, and said so
    assert r4.extra["n_missing"] == 4 and np.all(np.isfinite(r4.f_body))
    assert any("4 markers missing" in m for m in r4.extra["outside_domain"])
    y1[[0, 2, 4]] = np.nan
    with pytest.raises(MeasurementError, match="7 of 12 markers are missing"):
        ddca.estimate(y1, q)


def test_bad_input(ddca):
    q, loads, y = _frame()
    with pytest.raises(MeasurementError, match="K = 12"):
        ddca.estimate(y[:10], q)
    with pytest.raises(MeasurementError, match=r"shape \(K, 3\)"):
        ddca.estimate(y[:, :2], q)
    with pytest.raises(ConfigurationError, match="3 tubes"):
        ddca.estimate(y, np.zeros(6))
    with pytest.raises(ConfigurationError, match="mode"):
        ce.Estimator(ROBOT, mode="fast")
    with pytest.raises(ConfigurationError, match="learned model"):
        ce.Estimator(ROBOT, mode="ddca")
    other = ce.load_robot("nitinol_3tube")
    with pytest.raises(CheckpointMismatchError, match="hash"):
        ce.Estimator(other, mode="ddca", model=ddca.model)


def test_extrapolation_is_flagged(ddca, caplog):
    q, loads, y = _frame()
    # the shipped model covers every rotation and up to half retraction: retract more
    L1, L2 = ROBOT.lengths
    far = ce.Configuration(alpha=(2.5, 0.1), beta=(-0.6 * L1, -0.6 * L2))
    S = ROBOT.length(far)
    y = ce.solve_shape(ROBOT, far, loads).position(S * np.arange(1, 13) / 12)
    with caplog.at_level(logging.WARNING, logger="ctcr_est.estimator"):
        r = ddca.estimate(y, far)
    assert "extrapolation" in r.extra and "q.beta[0]" in r.extra["extrapolation"][0]
    assert any("extrapolation" in rec.message for rec in caplog.records)


def test_estimate_batch(ddca):
    q, loads, y = _frame()
    out = ddca.estimate_batch(np.stack([y, y]), np.stack([q.as_vector(), q.as_vector()]))
    assert len(out) == 2
    np.testing.assert_array_equal(out[0].f_body, out[1].f_body)
    with pytest.raises(MeasurementError, match=r"\(n, K, 3\)"):
        ddca.estimate_batch(y, q)


def test_fit_mixture_starts_from_the_strongest_peaks():
    # the weaker peak comes first along the backbone: one component goes to the stronger one
    s = np.linspace(0.0, 0.2, 100)
    two = ce.GaussianLoads((0.3, 0.9), (0.0, 0.0), (0.05, 0.15), (4000.0, 4000.0))
    one = ce.fit_mixture(s, two.profile(s), 1, c=4000.0)
    assert abs(one.mu[0] - 0.15) < 0.01 and one.ax[0] > 0.6


def test_fit_mixture_recovers_a_clean_mixture():
    s = np.linspace(0, 0.185, 50)
    truth = ce.GaussianLoads(ax=(0.5, -0.3), ay=(0.1, 0.0), mu=(0.05, 0.13), c=(1000.0, 1000.0))
    fit = ce.fit_mixture(s, truth.profile(s), 2)
    np.testing.assert_allclose(fit.mu, truth.mu, atol=1e-4)
    np.testing.assert_allclose(fit.ax, truth.ax, atol=1e-3)


def test_prior_scale_per_number_of_loads():
    o = ce.EstimatorOptions(prior_scale=(16.0, 1.0, 8.0))
    assert [o.prior_scale_for(n) for n in (1, 2, 3, 5)] == [16.0, 1.0, 8.0, 8.0]
    assert ce.EstimatorOptions(prior_scale=2.5).prior_scale_for(3) == 2.5
    for bad in (0.0, -1.0, (), (1.0, float("nan")), (1.0, True), "2"):
        with pytest.raises(ce.CtcrError, match="prior_scale"):
            ce.EstimatorOptions(prior_scale=bad)


def test_hybrid_with_best_fit_starts_from_the_chosen_cascade():
    """``cascade="best_fit"``: the hybrid's start and prior are the cascade whose mixture fits
    the markers best (its residual is the hybrid's ``ddca_residual``), not the deepest one."""
    options = ce.EstimatorOptions(cascade="best_fit")
    learned = ce.Estimator.pretrained("paper_2tube", mode="ddca", options=options)
    hybrid = learned.with_mode("hybrid")
    q, loads, y = _frame(1, 0)
    chosen = learned.estimate(y, q)
    r = hybrid.estimate(y, q)
    assert r.converged, r.status
    assert r.ddca_residual == pytest.approx(chosen.residual, rel=1e-9)
    assert r.residual <= r.ddca_residual


def test_the_unloaded_shape_starts_from_the_learned_models_one(ddca):
    """Tubes turned far apart (the workspace): the inverse-mesh unloaded shape starts from the
    learned model's unloaded shape at q (cached for the features) instead of turning the tubes
    in again; the same equilibrium, in a few Newton steps."""
    q = ce.Configuration.from_vector([4.9361, 2.5406, -0.0707, -0.0352])  # 4 steps from aligned
    est = ce.Estimator(ROBOT, "ddca", model=ddca.model)
    cold = est._unloaded(q)
    est._unloaded_cache.clear()
    ddca.model.kinematics.shape(q)
    warm = est._unloaded(q)
    assert warm.info.continuation_steps == 1 < cold.info.continuation_steps
    s = ROBOT.length(q) * np.linspace(0.05, 1.0, 20)
    np.testing.assert_allclose(warm.position(s), cold.position(s), atol=1e-9)


def test_mixture_solve_starts_from_the_models_unloaded_shape(ddca, monkeypatch):
    """At a new q the DDCA mixture's forward solve starts from the learned model's unloaded
    shape (no unloaded solve on the inverse mesh), with the same result as from the unloaded
    shape on the inverse mesh; when Newton fails from the model's shape, it is solved again
    from the inverse mesh's."""
    import ctcr_est.forward as forward

    opts = ce.EstimatorOptions(ddca_frames="fit")
    q, _, y = _frame(index=3)
    key = q.alpha + q.beta
    # the default layout's features come from the model's kinematics table (no shape solved):
    # the model's unloaded shape at q exists once its kinematics solved it (any other layout)
    nearby = ddca.model.kinematics.shape(q)
    direct = ce.Estimator(ROBOT, "ddca", model=ddca.model, options=opts)
    a = direct.estimate(y, q)
    assert key not in direct._unloaded_cache and np.isfinite(a.residual)
    exact = ce.Estimator(ROBOT, "ddca", model=ddca.model, options=opts)
    exact._unloaded(q)  # the unloaded shape on the inverse mesh cached first
    b = exact.estimate(y, q)
    np.testing.assert_allclose(a.residual, b.residual, rtol=1e-8)
    np.testing.assert_allclose(a.loads.to_vector(), b.loads.to_vector(), rtol=1e-12)
    solve = forward.solve_shape

    def failing_from_nearby(*args, **kw):
        if kw.get("warm") is nearby:
            raise ce.SolverError("no convergence")
        return solve(*args, **kw)

    monkeypatch.setattr(forward, "solve_shape", failing_from_nearby)
    again = ce.Estimator(ROBOT, "ddca", model=ddca.model, options=opts)
    c = again.estimate(y, q)
    assert key in again._unloaded_cache  # solved from the inverse mesh's unloaded shape
    np.testing.assert_allclose(c.residual, b.residual, rtol=1e-8)

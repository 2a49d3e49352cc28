"""Ipopt inverse problem: markers from the *shooting* reference, loads recovered.

Goals (issue #4): noise-free, N = 1 profile error <= 1 % of the amplitude; marker residual
<= 1 um, resultant force within 2 % and force centroid within 2 mm. Failure rates over larger
samples are measured by benchmarks/inverse_speed.py, not here.
"""

from __future__ import annotations

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est.errors import ConfigurationError, MeasurementError
from ctcr_est.metrics import force_centroid, profile_error, resultant_force
from solvers.inverse import InverseOptions, estimate_loads, get_problem

ROBOT = ce.load_robot("paper_2tube")
# noise-free markers: the model error (~0.3 um) is the noise; sigma = 1 um weights the misfit
# against the Tikhonov penalty accordingly
# the markers registered exactly (as in benchmarks/inverse_speed.py, the figures of issue #4);
# the marker offset has its own tests (test_marker_offset.py)
NOISE_FREE = InverseOptions(marker_noise=1e-6, fit_tolerance=1e-6, marker_offset="none")


def _case(n_peaks: int, index: int):
    sc = ce.load_scenario("scenario2").replace(n_peaks=n_peaks)
    q, loads, _ = sc.sample(ROBOT, 100 + index)
    S = ROBOT.length(q)
    s_m = S * np.arange(1, 13) / 12
    shape = ce.solve_shape(ROBOT, q, loads, method="shooting")
    return q, loads, shape, shape.position(s_m)


def _truth_world(shape, loads, s):
    return np.einsum("kij,kj->ki", shape.frames(s)[:, :, :2], loads.profile(s))


@pytest.mark.parametrize("index", range(4))
def test_single_load_recovered_noise_free(index):
    q, loads, shape, y = _case(1, index)
    est = estimate_loads(ROBOT, q, y, 1, options=NOISE_FREE)
    assert est.converged and est.mode == "ipopt"
    assert est.residual <= 1e-6
    amp = float(np.hypot(loads.ax[0], loads.ay[0]))
    assert profile_error(est.f_body, loads.profile(est.s)) <= 0.01 * amp
    fw = _truth_world(shape, loads, est.s)
    F = resultant_force(est.s, fw)
    assert np.linalg.norm(est.resultant - F) <= 0.02 * np.linalg.norm(F)
    assert abs(est.centroid - float(force_centroid(est.s, fw))) <= 2e-3
    # the Laplace band exists, is finite and positive
    assert est.f_body_std is not None and np.all(np.isfinite(est.f_body_std))
    assert est.covariance.shape == (3, 3)


@pytest.mark.parametrize("n_peaks, index", [(2, 0), (2, 2), (3, 2)])
def test_multi_load_fits_markers_and_resultant(n_peaks, index):
    q, loads, shape, y = _case(n_peaks, index)
    est = estimate_loads(ROBOT, q, y, n_peaks, options=NOISE_FREE)
    assert est.converged
    assert est.residual <= 1e-6
    fw = _truth_world(shape, loads, est.s)
    F = resultant_force(est.s, fw)
    assert np.linalg.norm(est.resultant - F) <= 0.02 * np.linalg.norm(F)
    assert abs(est.centroid - float(force_centroid(est.s, fw))) <= 2e-3
    assert list(est.loads.mu) == sorted(est.loads.mu)


def test_noisy_markers_fit_at_noise_level():
    q, loads, shape, y = _case(1, 1)
    sigma = 1e-4
    rng = np.random.default_rng(3)
    noisy = y + rng.normal(0.0, sigma, y.shape)
    est = estimate_loads(ROBOT, q, noisy, 1, options=InverseOptions(marker_noise=sigma))
    assert est.converged
    # RMS distance of 3-D noise is sigma * sqrt(3); 3 fitted parameters barely lower it
    assert 0.5 * sigma < est.residual < 2.5 * sigma
    assert np.all(est.f_body_std > 0)


def test_missing_markers_leave_the_objective():
    """NaN rows are left out: the same estimate as without those markers at all, while the
    same row with a finite outlier would change the fit."""
    q, loads, shape, y = _case(1, 0)
    s = ROBOT.length(q) * np.arange(1, 13) / 12
    y_nan = y.copy()
    y_nan[[2, 7]] = np.nan
    with_nan = estimate_loads(ROBOT, q, y_nan, 1, options=NOISE_FREE)
    keep = ~np.isnan(y_nan[:, 0])
    without = estimate_loads(ROBOT, q, y[keep], 1, s_markers=s[keep], options=NOISE_FREE)
    assert with_nan.converged and with_nan.residual <= 1e-6
    np.testing.assert_allclose(with_nan.loads.to_vector(), without.loads.to_vector(),
                               rtol=1e-6, atol=1e-9)  # fmt: skip
    y_out = y_nan.copy()
    y_out[2] = y[2] + [0.0, 3e-3, 0.0]  # the same row, finite and 3 mm off: it is used
    used = estimate_loads(ROBOT, q, y_out, 1, options=NOISE_FREE)
    assert used.residual > 100 * with_nan.residual


def test_prior_pulls_the_estimate():
    q, loads, shape, y = _case(1, 0)
    rng = np.random.default_rng(0)
    noisy = y + rng.normal(0.0, 1e-4, y.shape)
    free = estimate_loads(ROBOT, q, noisy, 1)
    target = np.array([loads.ax[0] + 0.3, 0.0, loads.mu[0] + 0.01])
    tight = estimate_loads(ROBOT, q, noisy, 1, prior=(target, np.diag([1e-6, 1e-6, 1e-8])))
    assert abs(tight.loads.ax[0] - target[0]) < abs(free.loads.ax[0] - target[0])
    assert abs(tight.loads.mu[0] - target[2]) < 1e-3


def test_number_of_loads_selected_by_bic():
    q, loads, shape, y = _case(1, 3)
    est = estimate_loads(ROBOT, q, y, None, max_loads=2)
    assert est.loads.n == 1
    assert set(est.extra["bic"]) == {1, 2}


def test_warm_start_from_a_perturbed_truth():
    q, loads, shape, y = _case(1, 2)
    guess = ce.GaussianLoads(
        ax=(1.2 * loads.ax[0],), ay=(0.0,), mu=(loads.mu[0] + 0.01,), c=loads.c
    )
    est = estimate_loads(ROBOT, q, y, 1, guess=guess, options=NOISE_FREE)
    assert est.converged and est.extra["starts"] == 1
    assert profile_error(est.f_body, loads.profile(est.s)) <= 0.01 * abs(loads.ax[0])


def test_bad_input():
    q, loads, shape, y = _case(1, 0)
    with pytest.raises(MeasurementError, match=r"shape \(K, 3\)"):
        estimate_loads(ROBOT, q, y[:, :2], 1)
    few = np.full_like(y, np.nan)
    few[5] = y[5]
    with pytest.raises(MeasurementError, match="usable markers"):
        estimate_loads(ROBOT, q, few, 1)
    far = y.copy()
    far[4] = [0.5, 0.5, 0.5]
    with pytest.raises(MeasurementError, match=r"markers\[4\]"):
        estimate_loads(ROBOT, q, far, 1)
    partial = y.copy()
    partial[3, 1] = np.nan
    with pytest.raises(MeasurementError, match="partly NaN"):
        estimate_loads(ROBOT, q, partial, 1)
    with pytest.raises(ConfigurationError, match="non-nested"):
        estimate_loads(ROBOT, ce.Configuration(alpha=(0, 0), beta=(0.0, -0.01)), y, 1)
    with pytest.raises(ConfigurationError, match="n_loads"):
        estimate_loads(ROBOT, q, y, 0)
    with pytest.raises(ConfigurationError, match="mu_bounds"):
        InverseOptions(mu_bounds=(0.5, 0.2))


def test_marker_information_matches_finite_differences_of_shooting_markers():
    """J^T J of marker_information against central differences of the shooting reference."""
    from solvers.inverse import marker_information

    q, loads, _, _ = _case(1, 7)
    S = ROBOT.length(q)
    s_m = S * np.arange(1, 13) / 12
    sigma = 1e-4
    info = marker_information(ROBOT, q, loads, s_m,
                              InverseOptions(marker_noise=sigma, marker_offset="none"))  # fmt: skip
    info_offset = marker_information(ROBOT, q, loads, s_m,
                                     InverseOptions(marker_noise=sigma, marker_offset="estimate"))  # fmt: skip
    theta = np.array([loads.ax[0], loads.ay[0], loads.mu[0]])
    steps = np.array([2e-3, 2e-3, 2e-4])  # N/m, N/m, m
    cols = []
    for k in range(3):
        sides = []
        for sign in (1, -1):
            t = theta.copy()
            t[k] += sign * steps[k]
            g = ce.GaussianLoads((t[0],), (t[1],), (t[2],), loads.c)
            sides.append(ce.solve_shape(ROBOT, q, g, method="shooting").position(s_m))
        cols.append(((sides[0] - sides[1]) / (2 * steps[k])).ravel() / sigma)
    J = np.column_stack(cols)
    ref = J.T @ J
    assert info.shape == (3, 3)
    scale = np.sqrt(np.outer(np.diag(ref), np.diag(ref)))
    assert np.max(np.abs(info - ref) / scale) < 2e-3
    # with the marker offset unknown: the information of the loads' part no offset explains
    J3 = J.reshape(12, 3, 3)
    Jp = (J3 - J3.mean(axis=0, keepdims=True)).reshape(36, 3)
    ref_p = Jp.T @ Jp
    scale_p = np.sqrt(np.outer(np.diag(ref_p), np.diag(ref_p)))
    assert np.max(np.abs(info_offset - ref_p) / scale_p) < 2e-3
    assert np.all(np.diag(info_offset) < np.diag(info))
    with pytest.raises(ce.CtcrError, match="s_markers"):
        marker_information(ROBOT, q, loads, [0.0, 2 * S])


def test_noise_level_is_a_parameter_of_the_cached_nlp():
    """Two noise levels share one built NLP; each solve uses its own: with no penalty the
    Laplace covariance scales with sigma^2 and the chi^2 with 1 / sigma^2."""
    q, loads, _, y = _case(1, 2)
    a = estimate_loads(ROBOT, q, y, 1, options=InverseOptions(marker_noise=1e-4, tikhonov=0.0))
    b = estimate_loads(ROBOT, q, y, 1, options=InverseOptions(marker_noise=2e-4, tikhonov=0.0))
    s = ROBOT.length(q) * np.arange(1, 13) / 12
    nlp_a = get_problem(ROBOT, q, 1, s, InverseOptions(marker_noise=1e-4, tikhonov=0.0))[0]
    nlp_b = get_problem(ROBOT, q, 1, s, InverseOptions(marker_noise=2e-4, tikhonov=0.0))[0]
    assert nlp_a is nlp_b  # the same cached NLP
    np.testing.assert_allclose(b.covariance, 4.0 * a.covariance, rtol=1e-3)
    assert b.objective == pytest.approx(a.objective / 4.0, rel=1e-3)


def test_estimate_c_recovers_the_contact_width():
    """``estimate_c``: c is a decision variable (within ``c_bounds``), started from ``c``."""
    q, loads, shape, y = _case(1, 1)
    opts = InverseOptions(marker_noise=1e-6, fit_tolerance=1e-6, estimate_c=True, c=500.0)
    est = estimate_loads(ROBOT, q, y, 1, options=opts)
    fixed = estimate_loads(ROBOT, q, y, 1, options=InverseOptions(
        marker_noise=1e-6, fit_tolerance=1e-6, c=500.0))  # fmt: skip
    assert est.converged and est.residual <= 1e-6
    # the markers see the width weakly (they integrate the load), but noise-free they pin it
    # down: c / C_REF is of order one in the NLP (in 1/m^2 Ipopt stopped 10 % short)
    assert abs(est.loads.c[0] - loads.c[0]) < 0.02 * loads.c[0]
    s = np.linspace(0.0, ROBOT.length(q), 50)
    truth = loads.profile(s)
    assert profile_error(est.loads.profile(s), truth).mean() < 0.5 * profile_error(
        fixed.loads.profile(s), truth).mean()  # fmt: skip


def test_gauss_newton_hessian_recovers_the_load_like_the_exact_one():
    q, loads, shape, y = _case(1, 0)
    exact = estimate_loads(ROBOT, q, y, 1, options=NOISE_FREE)
    opts = InverseOptions(marker_noise=1e-6, fit_tolerance=1e-6, hessian="gauss-newton")
    gn = estimate_loads(ROBOT, q, y, 1, options=opts)
    s = ROBOT.length(q) * np.arange(1, 13) / 12
    assert get_problem(ROBOT, q, 1, s, opts)[0] is not get_problem(ROBOT, q, 1, s, NOISE_FREE)[0]
    assert gn.converged and gn.residual <= 1e-6
    np.testing.assert_allclose(gn.loads.to_vector(), exact.loads.to_vector(), rtol=1e-3, atol=1e-4)


def test_a_failed_laplace_covariance_keeps_the_estimate_without_a_band(monkeypatch, caplog):
    import logging

    import solvers.inverse.solve as solve_mod

    def singular(*args, **kwargs):
        raise np.linalg.LinAlgError("Singular matrix")

    q, loads, _, y = _case(1, 0)
    monkeypatch.setattr(solve_mod, "laplace_covariance", singular)
    with caplog.at_level(logging.WARNING, logger=solve_mod.log.name):
        est = estimate_loads(ROBOT, q, y, 1, options=NOISE_FREE)
    assert est.converged and est.residual <= 1e-6  # the fit itself is kept
    assert est.f_body_std is None and est.resultant_cov is None
    assert "Laplace covariance failed: Singular matrix" in caplog.text


def test_markers_at_1e300_are_refused_by_name_without_a_numpy_warning():
    import warnings

    q, _, _, y = _case(1, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow warning would be an error here
        with pytest.raises(MeasurementError, match=r"markers\[0\].*1e\+300 m or more"):
            estimate_loads(ROBOT, q, np.ones_like(y) * 1e300, 1)


@pytest.mark.parametrize("n_markers", [12, 60])
def test_folded_misfit_equals_the_markers_misfit(paper_2tube: ce.Robot, n_markers: int) -> None:
    """The NLP's misfit, each interval's markers folded into at most d + 1 residuals (QR when
    an interval holds more markers than that, the markers themselves when not), equals the
    sum of the used markers' squared distances to the model's markers, missing ones left out."""
    import casadi as ca

    from solvers.inverse.options import SIGMA_REF

    q = ce.Configuration(alpha=(0.3, -0.4), beta=(-0.03, -0.01))
    S = paper_2tube.length(q)
    s_m = S * np.arange(1, n_markers + 1) / n_markers
    opts = InverseOptions(marker_offset="none")
    prob, layout, params0 = get_problem(paper_2tube, q, 1, s_m, opts)
    counts = np.bincount(layout.intervals)
    d1 = prob.model.layout.degree + 1
    assert (counts > d1).any() == (n_markers == 60)  # both paths: QR only with 60 markers
    loads = ce.GaussianLoads((0.5,), (-0.3,), (0.5 * S,), (1000.0,))
    sol = prob.model.solve(q, loads)
    x = prob.initial_x(sol.w, sol.params, prob.theta_from_loads(loads, S))
    rng = np.random.default_rng(3)
    y = prob.model.positions(sol, s_m) + rng.normal(0.0, 2e-4, (n_markers, 3))
    mask = np.ones(n_markers)
    mask[[1, 5, n_markers - 2]] = 0.0
    y[[1, 5, n_markers - 2]] = np.nan
    p = prob.pack(params0, y, mask, layout, None, opts.c, 0.0, SIGMA_REF)  # rho = 1
    f = ca.Function("f", [prob._nlp["x"], prob._nlp["p"]], [prob._nlp["f"]])
    folded = 2 * SIGMA_REF**2 * float(f(x, p))  # no Tikhonov, no prior: 0.5 misfit / SIGMA_REF^2
    used = mask > 0
    direct = np.sum((prob.model_markers(x, p, layout)[used] - y[used]) ** 2)
    np.testing.assert_allclose(folded, direct, rtol=1e-9)

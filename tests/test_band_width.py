"""The contact width as a nuisance parameter of the band (``InverseOptions.band_width_std``):
the widths' columns of the Laplace Jacobians against finite differences of forward solves, the
joint covariance against the fixed-width one, and the estimate left as it was."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from inverse_setup import loaded_problem

import ctcr_est as ce
from ctcr_est.errors import ConfigurationError
from ctcr_est.loads import GaussianLoads
from ctcr_est.metrics import resultant_force
from solvers.inverse import InverseOptions, band_options, estimate_loads, resultant_jacobian

C = 1000.0


def test_the_width_columns_are_the_markers_and_resultants_change_with_c() -> None:
    """``d markers / d c`` and ``d F / d c`` (frames turning included) against central
    differences of forward solves with the width changed."""
    lp = loaded_problem(InverseOptions(marker_offset="none", band_width_std=0.5))
    prob, q, s_m, loads, opts, grid = lp.prob, lp.q, lp.s_markers, lp.loads, lp.options, lp.grid
    x, p, layout = lp.x, lp.p, lp.layout
    assert prob.n_width == 1
    J = prob.residual_jacobian(x, p, layout, np.ones(12), widths=True)
    assert J.shape == (36, 4)
    np.testing.assert_allclose(J[:, :3], prob.residual_jacobian(x, p, layout, np.ones(12)),
                               rtol=1e-9, atol=1e-9 * np.abs(J).max())  # fmt: skip

    def at_width(c: float) -> tuple[np.ndarray, np.ndarray]:
        g = GaussianLoads(loads.ax, loads.ay, loads.mu, (c,))
        s2 = prob.model.solve(q, g)
        frames = prob.model.to_shape(s2).frames(grid)
        F = resultant_force(grid, np.einsum("kij,kj->ki", frames[:, :, :2], g.profile(grid)))
        return prob.model.positions(s2, s_m).ravel(), F

    h = 1.0
    (m_hi, F_hi), (m_lo, F_lo) = at_width(C + h), at_width(C - h)
    fd = (m_hi - m_lo) / (2 * h) / opts.marker_noise
    np.testing.assert_allclose(J[:, 3], fd, rtol=0, atol=2e-3 * np.abs(fd).max())
    G = resultant_jacobian(loads, grid, lp.frames(), band_options(opts), lp.turning(widths=True))
    assert G.shape == (3, 4)
    fd_F = (F_hi - F_lo) / (2 * h)
    np.testing.assert_allclose(G[:, 3], fd_F, rtol=0, atol=2e-3 * np.abs(fd_F).max())


def test_an_unknown_width_widens_the_band_and_leaves_the_estimate() -> None:
    robot = ce.load_robot("paper_2tube")
    q, _, _ = ce.load_scenario("scenario2").sample(robot, 3)
    S_q = robot.length(q)
    s_m = S_q * np.arange(1, 13) / 12
    loads = GaussianLoads((0.6,), (0.3,), (0.6 * S_q,), (C,))
    clean = ce.solve_shape(robot, q, loads).position(s_m)
    noisy = clean + np.random.default_rng(0).normal(scale=1e-4, size=clean.shape)
    fixed = InverseOptions(band="linear", marker_offset="none")
    free = dataclasses.replace(fixed, band_width_std=0.5)
    a = estimate_loads(robot, q, noisy, 1, s_markers=s_m, options=fixed)
    b = estimate_loads(robot, q, noisy, 1, s_markers=s_m, options=free)
    np.testing.assert_array_equal(a.f_body, b.f_body)  # the fit is the same
    assert a.covariance.shape == (3, 3) and b.covariance.shape == (4, 4)
    assert b.resultant_jacobian.shape == (3, 4)
    # the loads' marginal is wider than their covariance at a known width
    gap = np.linalg.eigvalsh(b.covariance[:3, :3] - a.covariance)
    assert gap.min() > -1e-12 * np.abs(a.covariance).max()
    # the markers say little about c: its posterior sd close to, and below, the prior's
    sd_log_c = np.sqrt(b.covariance[3, 3]) / C
    assert 0.05 < sd_log_c <= 0.5 + 1e-9
    # the linear band: J Cov_joint J^T >= J_theta Cov_fixed J_theta^T point by point
    assert np.all(b.f_body_std >= a.f_body_std - 1e-12)
    # most in the load's flanks, where the profile's slope in c is (s - mu)^2 c f
    flanks = (np.abs(a.s - loads.mu[0]) > 0.03) & (np.abs(a.s - loads.mu[0]) < 0.06)
    assert np.median(b.f_body_std[flanks, 0] / a.f_body_std[flanks, 0]) > 1.5
    gap_F = np.linalg.eigvalsh(b.resultant_cov - a.resultant_cov)
    assert gap_F.min() > -1e-12 * np.abs(a.resultant_cov).max()


def test_the_hybrid_takes_the_width_as_unknown_too() -> None:
    est = ce.Estimator.pretrained("paper_2tube")
    robot = est.robot
    q, loads, _ = ce.load_scenario("scenario2").sample(robot, 5)
    s_m = robot.length(q) * np.arange(1, 13) / 12
    y = ce.solve_shape(robot, q, loads).position(s_m)
    y = y + np.random.default_rng(1).normal(scale=1e-4, size=y.shape)
    plain = ce.Estimator(robot, "hybrid", model=est.model)
    wide = ce.Estimator(robot, "hybrid", model=est.model,
                        options=ce.EstimatorOptions(band_width_std=0.5))  # fmt: skip
    assert wide.inverse_options.band_width_std == 0.5
    r0, r1 = plain.estimate(y, q, s_m), wide.estimate(y, q, s_m)
    assert r0.converged and r1.converged and r1.prior == r0.prior == "kept"
    np.testing.assert_allclose(r1.loads.mu, r0.loads.mu, rtol=0, atol=1e-9)
    assert r1.covariance.shape[0] == r0.covariance.shape[0] + 1
    assert r1.resultant_cov.shape == (3, 3) and np.all(np.isfinite(r1.resultant_cov))
    assert np.trace(r1.resultant_cov) >= np.trace(r0.resultant_cov)


@pytest.mark.parametrize("value", [-0.1, float("nan"), float("inf"), True, "0.5", 3.5])
def test_a_bad_width_sd_is_refused_by_name(value: object) -> None:
    with pytest.raises(ConfigurationError, match="band_width_std"):
        InverseOptions(band_width_std=value)  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="band_width_std"):
        ce.EstimatorOptions(band_width_std=value)  # type: ignore[arg-type]


def test_band_options_switch_the_layout_only_with_fixed_widths() -> None:
    assert band_options(InverseOptions()) == InverseOptions()
    assert band_options(InverseOptions(band_width_std=0.3)).estimate_c
    own = InverseOptions(estimate_c=True, band_width_std=0.3)
    assert band_options(own) is own

"""The resultant's covariance from the band's posterior draws (``InverseOptions.resultant_cov =
"sampled"``): the linearised one where the posterior is small, wider than it along the
backbone where the resultant is nonlinear in the loads, the band untouched."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from inverse_setup import loaded_problem

import ctcr_est as ce
from ctcr_est.errors import ConfigurationError
from ctcr_est.loads import GaussianLoads
from solvers.inverse import (
    InverseOptions,
    estimate_loads,
    resultant_jacobian,
    sampled_profile_band,
    sampled_uncertainty,
)


def _frames_and_turning() -> tuple[GaussianLoads, np.ndarray, np.ndarray, tuple, InverseOptions]:
    lp = loaded_problem(InverseOptions(marker_offset="none", band_samples=16384))
    return lp.loads, lp.grid, lp.frames(), lp.turning(), lp.options


def test_a_small_posterior_gives_the_linearised_covariance() -> None:
    loads, grid, frames, turning, opts = _frames_and_turning()
    cov = np.diag([1e-6, 1e-6, 1e-9])  # (N/m)^2, (N/m)^2, m^2: 1 mN/m, 0.03 mm
    band, res_cov = sampled_uncertainty(loads, cov, grid, frames, opts, turning)
    G = resultant_jacobian(loads, grid, frames, opts, turning)
    lin = G @ cov @ G.T
    np.testing.assert_allclose(np.linalg.eigvalsh(res_cov), np.linalg.eigvalsh(lin), rtol=0.06)
    np.testing.assert_array_equal(band, sampled_profile_band(loads, cov, grid, opts))


def test_the_turning_is_the_frames_sensitivity_interpolated_linearly() -> None:
    from ctcr_est.metrics import resultant_force
    from solvers.inverse.uncertainty import _turning_on

    loads, grid, frames, turning, opts = _frames_and_turning()
    s_pts, dphi = turning
    for s in (grid, np.linspace(-0.01, s_pts[-1] + 0.01, 37)):  # outside: the end values held
        ref = np.stack([[np.interp(s, s_pts, dphi[:, c, t]) for c in range(3)]
                        for t in range(dphi.shape[2])])  # fmt: skip
        np.testing.assert_allclose(_turning_on(s, turning), ref, rtol=0, atol=1e-12)
    # the Jacobian's rule is Simpson's (metrics.resultant_force) of its world profile change
    J = loads.profile_jacobian(grid, opts.directions)  # (n, 2, P)
    dF = np.einsum("kij,kjp->pki", frames[:, :, :2], J)
    G = resultant_jacobian(loads, grid, frames, opts)
    np.testing.assert_allclose(G, resultant_force(grid, dF).T, rtol=1e-12, atol=1e-15)


def test_without_turning_the_frames_stay() -> None:
    loads, grid, frames, turning, opts = _frames_and_turning()
    cov = np.diag([1e-6, 1e-6, 1e-9])
    _, res_cov = sampled_uncertainty(loads, cov, grid, frames, opts)
    G = resultant_jacobian(loads, grid, frames, opts)  # the profile's part only
    np.testing.assert_allclose(res_cov, G @ cov @ G.T, rtol=0.06, atol=1e-3 * np.abs(res_cov).max())


def test_the_estimate_gets_the_sampled_covariance_and_the_same_band() -> None:
    robot = ce.load_robot("paper_2tube")
    q, _, _ = ce.load_scenario("scenario2").sample(robot, 3)
    S_q = robot.length(q)
    s_m = S_q * np.arange(1, 13) / 12
    loads = GaussianLoads((0.6,), (0.3,), (0.6 * S_q,), (1000.0,))
    y = ce.solve_shape(robot, q, loads).position(s_m)
    # 0.5 mm noise: a posterior wide enough for the resultant's nonlinearity to show
    y = y + np.random.default_rng(0).normal(scale=5e-4, size=y.shape)
    sampled = InverseOptions(marker_offset="none", marker_noise=5e-4)
    assert sampled.resultant_cov == "sampled"
    linear = dataclasses.replace(sampled, resultant_cov="linear")
    a = estimate_loads(robot, q, y, 1, s_markers=s_m, options=linear)
    b = estimate_loads(robot, q, y, 1, s_markers=s_m, options=sampled)
    np.testing.assert_array_equal(a.f_body, b.f_body)
    np.testing.assert_array_equal(a.f_body_std, b.f_body_std)  # one set of draws for both
    np.testing.assert_allclose(a.resultant_cov, a.resultant_jacobian @ a.covariance
                               @ a.resultant_jacobian.T)  # fmt: skip
    # along the backbone the linearised covariance has next to nothing; the draws do not
    ev_a, ev_b = np.linalg.eigvalsh(a.resultant_cov), np.linalg.eigvalsh(b.resultant_cov)
    assert ev_b[0] > 2.5 * ev_a[0]
    np.testing.assert_allclose(ev_b[-1], ev_a[-1], rtol=0.3)  # the main direction: alike


def test_a_bad_resultant_cov_option_is_refused_by_name() -> None:
    with pytest.raises(ConfigurationError, match="InverseOptions.resultant_cov"):
        InverseOptions(resultant_cov="exact")

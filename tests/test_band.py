"""The profile band of the Laplace posterior (issue #13): sampled through the profile, not
linearised. The coverage on held-out estimates is measured by benchmarks/modes.py; here the band
is checked against the posterior it stands for."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ctcr_est.errors import ConfigurationError
from ctcr_est.loads import GaussianLoads
from solvers.inverse import (
    InverseOptions,
    linear_profile_band,
    misfit_inflation,
    misfit_rejects_noise,
    profile_band,
    profile_grid,
    sampled_profile_band,
)
from solvers.inverse.uncertainty import _mixture_profiles, _theta_box

S = 0.25
GRID = profile_grid(S)
OPTS = InverseOptions()


def _posterior_coverage(loads: GaussianLoads, cov: np.ndarray, band: np.ndarray,
                        opts: InverseOptions, n: int = 4000,
                        oversample: int = 4) -> tuple[float, float]:  # fmt: skip
    """Fractions of profile deviations of fresh posterior draws (inside the NLP's bounds)
    within +-1 and +-2 band, over the points where the profile can move."""
    theta, lo, hi = _theta_box(loads, GRID, opts)
    draws = np.random.default_rng(1).multivariate_normal(theta, cov, size=oversample * n)
    draws = draws[np.all((draws >= lo) & (draws <= hi), axis=1)][:n]
    dev = np.abs(_mixture_profiles(draws, loads, GRID, opts) - loads.profile(GRID)[None])
    moving = band > 1e-9
    z = dev[:, moving] / band[moving]
    return float(np.mean(z <= 1.0)), float(np.mean(z <= 2.0))


def test_small_posterior_gives_the_linearised_band() -> None:
    loads = GaussianLoads((0.5, -0.3, 0.2), (0.1, 0.2, -0.1), (0.05, 0.12, 0.2), (1000.0,) * 3)
    cov = np.diag([1e-4] * 6 + [1e-8] * 3)
    lin = linear_profile_band(loads, cov, GRID, OPTS)
    smp = sampled_profile_band(loads, cov, GRID, OPTS)
    where = lin > 1e-3 * lin.max()
    ratio = smp[where] / lin[where]
    assert abs(np.median(ratio) - 1.0) < 0.05
    assert np.percentile(ratio, 5) > 0.85 and np.percentile(ratio, 95) < 1.15


def test_uncertain_position_band_covers_its_posterior_where_the_linear_one_does_not() -> None:
    # a load whose position is known to +-1 cm (the Gaussian's own width is 2.2 cm): the
    # profile is far from linear in mu away from the peak
    loads = GaussianLoads((0.4,), (0.1,), (0.12,), (1000.0,))
    cov = np.diag([0.02**2, 0.02**2, 0.01**2])
    smp = sampled_profile_band(loads, cov, GRID, OPTS)
    lin = linear_profile_band(loads, cov, GRID, OPTS)
    # the deviations are heavy-tailed: one sigma per point cannot give 68.3 and 95.4 % at
    # once; the band matches both points in the log (78.0 / 91.6 % of its own posterior with
    # the default 256 draws, 76.5 / 90.6 % with 512)
    c1, c2 = _posterior_coverage(loads, cov, smp, OPTS)
    assert 0.60 <= c1 <= 0.80 and 0.90 <= c2 <= 0.98, (c1, c2)
    l1, l2 = _posterior_coverage(loads, cov, lin, OPTS)
    assert l2 < 0.88, (l1, l2)  # the linearised band misses the tails (87.1 %)


def test_draws_outside_the_bounds_do_not_widen_the_band() -> None:
    loads = GaussianLoads((0.5,), (0.0,), (0.1,), (1000.0,))
    cov = np.diag([100.0**2, 100.0**2, 1e-8])  # an amplitude the markers do not see
    smp = sampled_profile_band(loads, cov, GRID, OPTS)
    lin = linear_profile_band(loads, cov, GRID, OPTS)
    assert smp.max() <= OPTS.amplitude_max + 0.5  # |a| <= amplitude_max in every draw
    assert lin.max() > 50.0


def test_a_posterior_mostly_outside_the_bounds_gets_the_band_of_its_truncation() -> None:
    # two overlapping loads whose amplitudes trade (6 % of the Gaussian inside |a| <= 3 N/m,
    # as cold Ipopt's N = 2 posteriors): the band is that of the posterior restricted to the
    # bounds, not widened by draws moved onto them (clipped: 85 / 96 %, 1.8x as wide)
    loads = GaussianLoads((0.5, 0.4), (0.1, 0.0), (0.10, 0.115), (1000.0,) * 2)
    sd = np.array([8.0, 8.0, 8.0, 8.0, 0.01, 0.01])
    corr = np.eye(6)
    corr[0, 1] = corr[1, 0] = corr[2, 3] = corr[3, 2] = -0.99
    cov = corr * np.outer(sd, sd)
    band = sampled_profile_band(loads, cov, GRID, OPTS)
    c1, c2 = _posterior_coverage(loads, cov, band, OPTS, n=4000, oversample=64)
    assert 0.68 <= c1 <= 0.80 and 0.90 <= c2 <= 0.96, (c1, c2)  # 75.1 / 91.1 %


def test_band_is_deterministic_and_follows_the_options() -> None:
    loads = GaussianLoads((0.4,), (0.1,), (0.12,), (1000.0,))
    cov = np.diag([0.02**2, 0.02**2, 0.01**2])
    a = sampled_profile_band(loads, cov, GRID, OPTS)
    np.testing.assert_array_equal(a, sampled_profile_band(loads, cov, GRID, OPTS))
    np.testing.assert_array_equal(a, profile_band(loads, cov, GRID, OPTS))
    linear = dataclasses.replace(OPTS, band="linear")
    np.testing.assert_array_equal(
        profile_band(loads, cov, GRID, linear), linear_profile_band(loads, cov, GRID, OPTS)
    )
    # d1: ay is not estimated (no band); estimate_c: the c block counts
    d1 = dataclasses.replace(OPTS, directions="d1")
    along_d1 = GaussianLoads((0.4,), (0.0,), (0.12,), (1000.0,))
    band_d1 = sampled_profile_band(along_d1, cov[np.ix_([0, 2], [0, 2])], GRID, d1)
    assert np.all(band_d1[:, 1] == 0.0) and band_d1[:, 0].max() > 0
    with_c = dataclasses.replace(OPTS, estimate_c=True)
    tight_c = sampled_profile_band(loads, np.diag([0.02**2, 0.02**2, 0.01**2, 1.0]), GRID, with_c)
    loose_c = sampled_profile_band(loads, np.diag([0.02**2, 0.02**2, 0.01**2, 4e5]), GRID, with_c)
    assert loose_c.sum() > 1.2 * tight_c.sum()


def test_a_covariance_of_the_wrong_size_is_refused() -> None:
    loads = GaussianLoads((0.4,), (0.1,), (0.12,), (1000.0,))
    with pytest.raises(ValueError, match="3 load parameters"):
        sampled_profile_band(loads, np.eye(2), GRID, OPTS)
    with pytest.raises(ValueError, match="3 load parameters"):
        sampled_profile_band(loads, np.full((3, 3), np.nan), GRID, OPTS)


BAD_OPTIONS = [("band", "quantile"), ("band_samples", 10), ("band_samples", True),
               ("band_samples", 512.0), ("misfit_level", 1.0), ("misfit_level", -0.1),
               ("misfit_level", float("nan")), ("misfit_level", True), ("constr_viol_tol", 0.0),
               ("constr_viol_tol", 1.0), ("band_samples", 10**9), ("ipopt_tol", 1.0)]  # fmt: skip


@pytest.mark.parametrize("field, value", BAD_OPTIONS)
def test_band_options_are_checked(field: str, value: object) -> None:
    with pytest.raises(ConfigurationError, match=f"InverseOptions.{field}"):
        InverseOptions(**{field: value})


def test_a_misfit_the_noise_cannot_explain_widens_the_covariance() -> None:
    opts = InverseOptions(marker_noise=1e-4)
    # 12 markers, 3 free parameters: chi^2(33) has its 1 % point at 54.8
    at_noise = 1e-4 * np.sqrt(33 / 12)  # chi^2 = dof
    assert misfit_inflation(at_noise, 12, 3, opts) == 1.0
    assert not misfit_rejects_noise(at_noise, 12, 3, 1e-4, 0.01)
    above = 1e-4 * np.sqrt(60 / 12)  # chi^2 = 60 > 54.8
    assert misfit_rejects_noise(above, 12, 3, 1e-4, 0.01)
    assert misfit_inflation(above, 12, 3, opts) == pytest.approx(60 / 33)
    off = dataclasses.replace(opts, misfit_level=0.0)
    assert misfit_inflation(above, 12, 3, off) == 1.0
    assert misfit_inflation(float("nan"), 12, 3, opts) == 1.0
    assert misfit_inflation(above, 1, 3, opts) == 1.0  # no degree of freedom left


def test_estimate_with_a_registration_offset_gets_the_inflated_band() -> None:
    import ctcr_est as ce
    from solvers.inverse import estimate_loads

    robot = ce.load_robot("paper_2tube")
    q, loads, _ = ce.load_scenario("scenario2").sample(robot, 3)
    s_m = robot.length(q) * np.arange(1, 13) / 12
    clean = ce.solve_shape(robot, q, loads).position(s_m)
    noisy = clean + np.random.default_rng(0).normal(scale=1e-4, size=clean.shape)
    shifted = noisy + np.array([4e-4, -3e-4, 0.0])  # 0.5 mm: no load explains it
    # the band scales with the covariance; the offset not estimated, so the misfit stays
    linear = dataclasses.replace(OPTS, band="linear", marker_offset="none")
    plain = dataclasses.replace(linear, misfit_level=0.0)
    fits = estimate_loads(robot, q, noisy, 1, s_markers=s_m, options=linear)
    fits_plain = estimate_loads(robot, q, noisy, 1, s_markers=s_m, options=plain)
    np.testing.assert_array_equal(fits.covariance, fits_plain.covariance)  # at the noise
    off = estimate_loads(robot, q, shifted, 1, s_markers=s_m, options=linear)
    off_plain = estimate_loads(robot, q, shifted, 1, s_markers=s_m, options=plain)
    factor = 12 * (off.residual / 1e-4) ** 2 / 33
    assert factor > 2.0
    np.testing.assert_allclose(off.covariance, factor * off_plain.covariance, rtol=1e-9)
    np.testing.assert_allclose(off.f_body_std, np.sqrt(factor) * off_plain.f_body_std, rtol=1e-9)


def test_the_resultant_jacobian_includes_the_frames_turning() -> None:
    """``G = dF / d theta`` against central differences of forward solves: the frames turn
    with the loads, and across the loads' plane that is all the resultant's change there is."""
    from inverse_setup import loaded_problem

    from ctcr_est.metrics import resultant_force
    from solvers.inverse import resultant_jacobian

    opts = InverseOptions(marker_offset="none")
    lp = loaded_problem(opts)
    prob, q, S_q, loads, grid = lp.prob, lp.q, lp.S, lp.loads, lp.grid

    def resultant(theta: np.ndarray) -> np.ndarray:
        g = GaussianLoads((theta[0],), (theta[1],), (theta[2],), (1000.0,))
        frames = prob.model.to_shape(prob.model.solve(q, g)).frames(grid)
        return resultant_force(grid, np.einsum("kij,kj->ki", frames[:, :, :2], g.profile(grid)))

    theta0 = np.array([0.8, -0.5, 0.6 * S_q])
    h = np.array([1e-4, 1e-4, 1e-6])
    fd = np.column_stack([(resultant(theta0 + h[k] * e) - resultant(theta0 - h[k] * e)) / (2 * h[k])
                          for k, e in enumerate(np.eye(3))])  # fmt: skip
    G = resultant_jacobian(loads, grid, lp.frames(), opts, lp.turning())
    np.testing.assert_allclose(G, fd, rtol=0, atol=1e-3 * np.abs(fd).max())
    plain = resultant_jacobian(loads, grid, lp.frames(), opts)
    assert np.abs(plain - fd).max() > 0.02 * np.abs(fd).max()  # the frames' part matters


def test_the_profile_resultant_jacobian_is_the_resultant_of_a_profile_change() -> None:
    from ctcr_est.metrics import resultant_force
    from ctcr_est.shape import body_to_world
    from solvers.inverse import profile_resultant_jacobian

    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(len(GRID), 3, 3)))  # any frames
    delta = rng.normal(size=(len(GRID), 2))  # a body-frame profile change, N/m
    weight = rng.uniform(size=(len(GRID), 2))
    G = profile_resultant_jacobian(GRID, q, weight)
    assert G.shape == (3, 2 * len(GRID))
    expected = resultant_force(GRID, body_to_world(q, weight * delta))
    np.testing.assert_allclose(G @ delta.reshape(-1), expected, rtol=1e-12, atol=1e-14)


def test_a_profile_weight_scales_the_profile_part_of_the_resultant_jacobian() -> None:
    from solvers.inverse import resultant_jacobian

    loads = GaussianLoads((0.4, -0.2), (0.1, 0.3), (0.08, 0.17), (1000.0,) * 2)
    frames = np.broadcast_to(np.eye(3), (len(GRID), 3, 3))
    full = resultant_jacobian(loads, GRID, frames, OPTS)
    ones = resultant_jacobian(loads, GRID, frames, OPTS, profile_weight=np.ones((len(GRID), 2)))
    half = resultant_jacobian(
        loads, GRID, frames, OPTS, profile_weight=np.full((len(GRID), 2), 0.5)
    )
    np.testing.assert_allclose(ones, full)
    np.testing.assert_allclose(half, 0.5 * full)
    # the x and y components weighted apart: each its own row
    wy = np.column_stack([np.ones(len(GRID)), np.zeros(len(GRID))])
    only_x = resultant_jacobian(loads, GRID, frames, OPTS, profile_weight=wy)
    np.testing.assert_allclose(only_x[0], full[0])
    np.testing.assert_allclose(only_x[1], 0.0, atol=1e-15)


@pytest.mark.parametrize(
    ("weight", "message"),
    [
        (np.ones((len(GRID) - 1, 2)), "shape"),
        (np.full((len(GRID), 2), np.nan), "nan"),
        (np.full((len(GRID), 2), 1e300), "1e+300"),
        (np.full((len(GRID), 2), -0.5), "-0.5"),
    ],
)
def test_a_bad_profile_weight_is_refused(weight: np.ndarray, message: str) -> None:
    from ctcr_est.errors import CtcrError
    from solvers.inverse import profile_resultant_jacobian, resultant_jacobian

    loads = GaussianLoads((0.4,), (0.1,), (0.1,), (1000.0,))
    frames = np.broadcast_to(np.eye(3), (len(GRID), 3, 3))
    with pytest.raises(CtcrError, match=r"profile_weight.*" + message.replace("+", r"\+")):
        resultant_jacobian(loads, GRID, frames, OPTS, profile_weight=weight)
    with pytest.raises(CtcrError, match=r"profile_weight.*" + message.replace("+", r"\+")):
        profile_resultant_jacobian(GRID, frames, weight)
    with pytest.raises(CtcrError, match="frames"):
        profile_resultant_jacobian(GRID, frames[:10])


def test_truncated_draws_search_further_and_top_up_only_a_posterior_far_outside() -> None:
    from solvers.inverse.uncertainty import _truncated_draws

    loads = GaussianLoads((0.5, 0.4), (0.1, 0.0), (0.10, 0.115), (1000.0,) * 2)
    theta, lo, hi = _theta_box(loads, GRID, OPTS)
    corr = np.eye(6)
    corr[0, 1] = corr[1, 0] = corr[2, 3] = corr[3, 2] = -0.99
    for sd, n_expected in ((8.0, 256), (1e4, 32)):
        scale = np.array([sd, sd, sd, sd, 0.01, 0.01])
        ev, vecs = np.linalg.eigh(corr * np.outer(scale, scale))
        kept = _truncated_draws(theta, vecs * np.sqrt(ev), lo, hi, 256)
        # 6 % inside: 256 found among more draws; ~0 inside: 256 / 8 clipped onto the bounds
        assert kept.shape == (n_expected, 6), (sd, kept.shape)
        assert np.all((kept >= lo) & (kept <= hi))

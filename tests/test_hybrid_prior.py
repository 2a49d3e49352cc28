"""The hybrid's robust prior (issue #13): the markers' evidence keeps, weakens or drops the
learned prior; typed diagnostics; the Laplace covariance of the resultant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

import ctcr_est as ce
from ctcr_est.hybrid import PriorWeight
from ctcr_est.metrics import profile_error
from solvers.inverse import InverseOptions, estimate_loads, fit_tol_of, marker_linearisation

ROBOT = ce.load_robot("paper_2tube")
Q = ce.Configuration((0.3, 0.9), (0.0, 0.0))
S = ROBOT.length(Q)
S_MARKERS = S * np.arange(1, 13) / 12


def _markers(loads, noise=1e-4, seed=0):
    y = ce.solve_shape(ROBOT, Q, loads).position(S_MARKERS)
    return y + np.random.default_rng(seed).normal(0.0, noise, y.shape)


@pytest.fixture(scope="module")
def shipped():
    return ce.Estimator.pretrained("paper_2tube", mode="ddca")


class _Negated:
    """A predictor whose profile is the negative of the real one: a prior the markers contradict."""

    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def __call__(self, *args, **kwargs):
        return -self._inner(*args, **kwargs)

    def with_std(self, *args, **kwargs):
        f, std = self._inner.with_std(*args, **kwargs)
        return -f, std


def test_marker_linearisation_matches_finite_differences():
    loads = ce.GaussianLoads((0.4,), (-0.2,), (0.6 * S,), (1000.0,))
    y = _markers(loads, noise=1e-4)
    opts = InverseOptions()
    r, J = marker_linearisation(ROBOT, Q, loads, y, S_MARKERS, options=opts)
    assert r.shape == (36,) and J.shape == (36, 3)
    theta = np.array([0.4, -0.2, 0.6 * S])
    fd = np.empty_like(J)
    for j, h in enumerate((1e-4, 1e-4, 1e-5)):
        up, dn = theta.copy(), theta.copy()
        up[j] += h
        dn[j] -= h
        r_up = marker_linearisation(ROBOT, Q, _loads(up), y, S_MARKERS, options=opts)[0]
        r_dn = marker_linearisation(ROBOT, Q, _loads(dn), y, S_MARKERS, options=opts)[0]
        fd[:, j] = (r_up - r_dn) / (2 * h)
    np.testing.assert_allclose(J, fd, rtol=2e-3, atol=1e-3 * np.abs(fd).max())
    # a missing marker has no residual and no Jacobian row
    y2 = y.copy()
    y2[4] = np.nan
    r2, J2 = marker_linearisation(ROBOT, Q, loads, y2, S_MARKERS, options=opts)
    assert np.all(r2[12:15] == 0) and np.all(J2[12:15] == 0)


def _loads(theta):
    return ce.GaussianLoads((theta[0],), (theta[1],), (theta[2],), (1000.0,))


def test_a_prior_the_markers_agree_with_is_kept(shipped):
    loads = ce.GaussianLoads((0.5,), (0.0,), (0.55 * S,), (1000.0,))
    y = _markers(loads, seed=1)
    hybrid = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1)
    r = hybrid.estimate(y, Q)
    assert r.converged and r.prior == "kept"
    assert r.prior_scale == hybrid.options.prior_scale_for(1)
    assert np.isfinite(r.prior_statistic) and r.prior_statistic <= chi2.isf(0.01 / 3, 1)
    assert r.ipopt_status == "Solve_Succeeded" and r.marker_noise >= 1e-4
    assert r.resultant_cov is not None and r.resultant_cov.shape == (3, 3)


def test_a_contradicted_prior_is_weakened_or_dropped_and_the_markers_win(shipped, monkeypatch):
    loads = ce.GaussianLoads((0.9,), (0.4,), (0.6 * S,), (1000.0,))
    y = _markers(loads, seed=2)
    f_true = loads.profile(np.linspace(0.0, S, 50))
    robust = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1)
    gaussian = ce.Estimator(
        ROBOT, "hybrid", model=shipped.model,
        options=ce.EstimatorOptions(n_loads=1, prior_conflict=0.0),
    )  # fmt: skip
    for est in (robust, gaussian):
        monkeypatch.setattr(est, "_predictor", _Negated(est._predictor))
    r = robust.estimate(y, Q)
    r_gauss = gaussian.estimate(y, Q)
    ipopt = ce.Estimator(ROBOT, "ipopt", n_loads=1).estimate(y, Q)
    assert r_gauss.prior == "kept"  # the plain Gaussian prior never notices
    assert r.prior in ("weakened", "dropped") and r.converged
    assert r.prior_statistic > chi2.isf(0.01 / 3, 1)
    assert r.prior_scale > robust.options.prior_scale_for(1)
    err = profile_error(r.f_body, f_true)
    assert err < 0.5 * profile_error(r_gauss.f_body, f_true)
    assert err <= 1.5 * profile_error(ipopt.f_body, f_true) + 0.02


# with the marker offset not estimated a registration offset is a misfit no load explains
FIXED_REGISTRATION = ce.EstimatorOptions(n_loads=1, marker_offset="none")


def test_markers_no_load_explains_inflate_the_noise_not_the_forces(shipped):
    loads = ce.GaussianLoads((0.5,), (0.0,), (0.55 * S,), (1000.0,))
    y = _markers(loads, seed=3)
    hybrid = ce.Estimator(ROBOT, "hybrid", model=shipped.model, options=FIXED_REGISTRATION)
    plain = hybrid.estimate(y, Q)
    shifted = hybrid.estimate(y + np.array([5e-4, 0.0, 0.0]), Q)  # a registration offset
    assert shifted.marker_noise > 1.5 * plain.marker_noise
    assert shifted.prior == "kept" and shifted.uncertainty == "fused"  # the prior is not blamed
    assert shifted.f_body_std.mean() > 1.3 * plain.f_body_std.mean()  # the band widens


def test_an_estimated_marker_offset_explains_a_registration_offset(shipped):
    loads = ce.GaussianLoads((0.5,), (0.0,), (0.55 * S,), (1000.0,))
    y = _markers(loads, seed=3)
    hybrid = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1)  # the default
    plain = hybrid.estimate(y, Q)
    shifted = hybrid.estimate(y + np.array([5e-4, 0.0, 0.0]), Q)
    assert shifted.marker_noise == plain.marker_noise == hybrid.options.marker_noise
    assert shifted.prior == "kept" and shifted.converged
    # the learned prior saw the shifted markers (its loads moved a little): the offset is found
    # to within the noise, not exactly as by Ipopt alone (test_marker_offset.py)
    np.testing.assert_allclose(shifted.marker_offset - plain.marker_offset, [5e-4, 0.0, 0.0],
                               atol=1e-4)  # fmt: skip
    # ... and its forces are closer to the truth than with the registration taken as given
    # (still short of Ipopt's, which is exactly invariant to the shift: the learned prior is
    # computed from the shifted markers; docs/hybrid.md, "The marker offset")
    fixed = ce.Estimator(ROBOT, "hybrid", model=shipped.model, options=FIXED_REGISTRATION)
    shifted_fixed = fixed.estimate(y + np.array([5e-4, 0.0, 0.0]), Q)
    f_true = loads.profile(plain.s)
    assert profile_error(shifted.f_body, f_true) < 0.8 * profile_error(shifted_fixed.f_body, f_true)


def test_the_resultant_covariance_matches_the_spread_over_noise():
    loads = ce.GaussianLoads((0.6,), (0.3,), (0.5 * S,), (1000.0,))
    clean = ce.solve_shape(ROBOT, Q, loads).position(S_MARKERS)
    est = ce.Estimator(ROBOT, "ipopt", n_loads=1)
    rng = np.random.default_rng(5)
    results = [est.estimate(clean + rng.normal(0.0, 1e-4, clean.shape), Q) for _ in range(30)]
    F = np.array([r.resultant for r in results])
    predicted = np.mean([r.resultant_cov for r in results], axis=0)
    ratio = np.trace(np.cov(F.T)) / np.trace(predicted)
    assert 0.5 < ratio < 2.0, ratio


def test_the_fused_resultant_gets_the_covariance_of_both_its_parts(shipped):
    from ctcr_est.hybrid import _psd_sqrt
    from solvers.inverse import profile_resultant_jacobian, resultant_jacobian

    loads = ce.GaussianLoads((0.5,), (0.2,), (0.55 * S,), (1000.0,))
    plain = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1)
    # the MAP's own resultant_cov linearised, so that its Jacobian reproduces it exactly
    linear = dataclasses.replace(plain.inverse_options, resultant_cov="linear")
    est = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1, inverse_options=linear)
    seen: dict = {}
    fuse = est._refiner.fuse

    def spy(ddca, map_est, fit):
        seen.update(ddca=ddca, map=map_est, fit=fit)
        return fuse(ddca, map_est, fit)

    est._refiner.fuse = spy
    r = est.estimate(_markers(loads), Q)
    assert r.uncertainty == "fused" and r.prior == "kept"
    m, ddca, fit = seen["map"], seen["ddca"], seen["fit"]
    # the MAP mixture's Jacobian gives its own covariance
    np.testing.assert_allclose(m.resultant_jacobian @ m.covariance @ m.resultant_jacobian.T,
                               m.resultant_cov, rtol=1e-10, atol=1e-16)  # fmt: skip
    var_d, var_h = ddca.f_body_std**2, m.f_body_std**2
    w = var_h / (var_d + var_h)
    opts = est._refiner.inverse_options
    G = m.resultant_jacobian - resultant_jacobian(m.loads, ddca.s, fit.frames, opts,
                                                  profile_weight=w)  # fmt: skip
    G_d = profile_resultant_jacobian(ddca.s, fit.frames, w)
    root = _psd_sqrt(G @ m.covariance @ G.T) + _psd_sqrt(
        G_d @ est._refiner.prior_profile_cov(ddca) @ G_d.T
    )
    np.testing.assert_allclose(r.resultant_cov, root @ root, rtol=1e-10, atol=1e-16)
    assert not np.allclose(r.resultant_cov, m.resultant_cov)
    assert np.all(np.linalg.eigvalsh(r.resultant_cov) >= 0.0)


def test_diagnostics_are_saved(shipped, tmp_path):
    import json

    loads = ce.GaussianLoads((0.5,), (0.0,), (0.55 * S,), (1000.0,))
    r = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1).estimate(_markers(loads), Q)
    with np.load(r.save(tmp_path / "r.npz")) as z:
        info = json.loads(str(z["info_json"]))
        assert z["resultant_cov"].shape == (3, 3)
        assert z["resultant_jacobian"].shape == (3, 3)  # one load: (ax, ay, mu)
    assert info["prior"] == r.prior and info["ipopt_status"] == r.ipopt_status
    assert info["prior_scale"] == r.prior_scale and info["marker_noise"] == r.marker_noise


def test_bad_prior_options_are_refused():
    for kw in ({"prior_conflict": -1.0}, {"prior_conflict": 1.5}, {"prior_drop_scale": 0.0}, {"prior_scale_min": -2.0},
               {"prior_covariance": "magic"}):  # fmt: skip
        with pytest.raises(ce.CtcrError, match=next(iter(kw))):
            ce.EstimatorOptions(**kw)


def test_hybrid_with_the_network_prior_covariance(shipped):
    loads = ce.GaussianLoads((0.5,), (0.0,), (0.55 * S,), (1000.0,))
    opts = dataclasses.replace(ce.EstimatorOptions(n_loads=1), prior_covariance="network")
    r = ce.Estimator(ROBOT, "hybrid", model=shipped.model, options=opts).estimate(
        _markers(loads), Q
    )
    assert r.converged and r.prior in ("kept", "weakened")


def test_fusion_combines_the_map_and_the_learned_profile_by_precision(shipped):
    # a contact wider than the mixture's c: neither the MAP mixture nor the network is exact
    loads = ce.GaussianLoads((0.6,), (0.2,), (0.5 * S,), (400.0,))
    y = _markers(loads, seed=4)
    fused = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1).estimate(y, Q)
    opts = ce.EstimatorOptions(n_loads=1, hybrid_fusion=False)
    plain = ce.Estimator(ROBOT, "hybrid", model=shipped.model, options=opts).estimate(y, Q)
    learned = shipped.estimate(y, Q)
    assert plain.prior == fused.prior == "kept"
    assert plain.uncertainty == "laplace" and fused.uncertainty == "fused"
    np.testing.assert_allclose(plain.f_body, plain.loads.profile(plain.s), atol=1e-12)
    var_h, var_d = plain.f_body_std**2, learned.f_body_std**2
    w = var_h / (var_h + var_d)
    np.testing.assert_allclose(fused.f_body, plain.f_body + w * (learned.f_body - plain.f_body),
                               rtol=1e-9, atol=1e-12)  # fmt: skip
    lo = np.minimum(plain.f_body_std, learned.f_body_std)
    hi = np.maximum(plain.f_body_std, learned.f_body_std)
    assert np.all(fused.f_body_std >= lo - 1e-15) and np.all(fused.f_body_std <= hi + 1e-15)
    # the fusion leaves the MAP mixture alone. Two estimates of one frame agree to the solvers'
    # tolerance, not bit for bit: CasADi's KINSOL carries state from one forward solve to the
    # next (the same solve, repeated, alternates between two answers 1e-12 apart)
    for name in ("ax", "ay", "mu", "c"):
        np.testing.assert_allclose(getattr(fused.loads, name), getattr(plain.loads, name),
                                   rtol=1e-9, atol=1e-12, err_msg=name)  # fmt: skip
    assert fused.residual == pytest.approx(plain.residual, rel=1e-9)
    # the world profile carries the same change, rotated into the robot's frames
    np.testing.assert_allclose(np.linalg.norm(fused.f_world, axis=1),
                               np.linalg.norm(fused.f_body, axis=1), rtol=1e-3, atol=1e-6)  # fmt: skip


def _hybrid_with_a_weakened_prior(shipped, monkeypatch, tau=None):
    """A hybrid whose evidence check always weakens the prior 50x (``tau``: the marker noise
    scale, default the check's own)."""
    hybrid = ce.Estimator(ROBOT, "hybrid", model=shipped.model, options=FIXED_REGISTRATION)
    refiner = hybrid._refiner
    real = refiner.prior_weight

    def weakened(fit, cov, *args):
        w = real(fit, cov, *args)
        return PriorWeight("weakened", 50.0 * cov, 50.0 * w.scale,
                           w.tau if tau is None else tau, 99.0)  # fmt: skip

    monkeypatch.setattr(refiner, "prior_weight", weakened)
    return hybrid


def test_a_weakened_fit_at_the_amplitude_bound_falls_back_to_the_default_prior(
    shipped, monkeypatch
):
    loads = ce.GaussianLoads((0.5,), (0.0,), (0.55 * S,), (1000.0,))
    y = _markers(loads, seed=6)
    hybrid = _hybrid_with_a_weakened_prior(shipped, monkeypatch)
    calls = []
    monkeypatch.setattr(hybrid._refiner, "at_amplitude_bound",
                        lambda est: calls.append(est) or True)  # fmt: skip
    r = hybrid.estimate(y, Q)
    assert len(calls) == 1 and r.extra["starts_hybrid"] == 2
    assert r.prior == "kept" and r.prior_scale == hybrid.options.prior_scale_for(1)
    assert r.uncertainty == "fused"


def test_explicit_default_arc_lengths_use_the_kinematics_table(shipped, monkeypatch):
    kin = shipped.model.kinematics

    def no_solve(*args, **kwargs):
        raise AssertionError("the unloaded shape was solved although the table covers q")

    q = ce.Configuration((0.41, 1.23), (0.0, 0.0))
    assert shipped.model.kinematics_table.covers(q)
    y = ce.solve_shape(ROBOT, q, None).position(S_MARKERS)
    monkeypatch.setattr(kin, "shape", no_solve)
    est = ce.Estimator(ROBOT, "ddca", model=shipped.model)
    a = est.estimate(y, q, s_markers=S_MARKERS)
    b = est.estimate(y, q)
    np.testing.assert_array_equal(a.f_body, b.f_body)


def test_a_weakened_fit_that_misses_the_markers_keeps_the_default_prior(shipped, monkeypatch):
    loads = ce.GaussianLoads((0.5,), (0.0,), (0.55 * S,), (1000.0,))
    y = _markers(loads, seed=7)
    hybrid = _hybrid_with_a_weakened_prior(shipped, monkeypatch, tau=1.0)  # the stated noise
    fitting = hybrid.estimate(y, Q)  # the weakened fit explains the markers: it stays
    assert fitting.prior == "weakened" and fitting.extra["starts_hybrid"] == 1
    assert fitting.uncertainty == "laplace"  # a contradicted learned profile is not mixed in
    offset = hybrid.estimate(y + np.array([0.0, 6e-4, 0.0]), Q)  # no load explains a shift
    assert offset.prior == "kept" and offset.extra["starts_hybrid"] >= 2
    assert offset.uncertainty == "fused"


def test_a_weakened_fit_above_the_noise_but_within_fit_tolerance_keeps_the_default_prior(
    shipped, monkeypatch
):
    """The chi-square test at the stated noise, not ``fit_factor * sigma`` (3 sigma), decides
    whether a weakened fit explains the markers: a 0.25 mm shift (1.5x the noise level of the
    RMS residual, within 0.3 mm) is absorbed by the weakened loads and must be overruled."""
    loads = ce.GaussianLoads((0.5,), (0.0,), (0.55 * S,), (1000.0,))
    y = _markers(loads, seed=7)
    hybrid = _hybrid_with_a_weakened_prior(shipped, monkeypatch, tau=1.0)
    refiner = hybrid._refiner
    shifted = y + np.array([0.0, 2.5e-4, 0.0])
    seen = []
    real = refiner.fits_at_noise
    monkeypatch.setattr(refiner, "fits_at_noise", lambda est, yy: seen.append(est) or real(est, yy))
    r = hybrid.estimate(shifted, Q)
    first = seen[0]
    assert first.residual < fit_tol_of(refiner.inverse_options)  # the old rule kept it
    assert not real(first, shifted)
    assert r.prior == "kept" and r.extra["starts_hybrid"] >= 2


def test_fits_at_noise_is_a_chi_square_test_at_the_stated_noise(shipped):
    refiner = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1)._refiner
    sigma = refiner.inverse_options.marker_noise
    y = np.zeros((12, 3))
    y[3] = np.nan  # 11 markers seen: chi^2(33 - 3) at 0.01 is 50.9
    at = dataclasses.replace(_est_stub(), residual=math.sqrt(3) * sigma, n_free=3)
    assert refiner.fits_at_noise(at, y)  # a fit at the noise: chi^2 = 33
    above = dataclasses.replace(at, residual=1.5 * math.sqrt(3) * sigma)  # chi^2 = 74
    assert not refiner.fits_at_noise(above, y)
    assert refiner.fits_at_noise(dataclasses.replace(at, residual=2.1 * sigma), y)  # 48.5
    assert not refiner.fits_at_noise(dataclasses.replace(at, residual=2.2 * sigma), y)  # 53.2


def _est_stub() -> ce.ForceEstimate:
    s = np.linspace(0.0, S, 50)
    return ce.ForceEstimate(s=s, f_body=np.zeros((50, 2)), f_world=np.zeros((50, 3)), loads=None,
                            mode="hybrid", converged=True, residual=0.0, elapsed_s=0.0, status="")  # fmt: skip


def _refine_with_learned_profile(shipped, y, learned):
    """The N-free hybrid refining a learned estimate of ``y`` whose profile is ``learned (50,
    2)`` (N/m)."""
    import time

    hybrid = ce.Estimator(ROBOT, "hybrid", model=shipped.model)  # N free
    ddca = dataclasses.replace(hybrid.with_mode("ddca").estimate(y, Q), f_body=learned)
    fit = hybrid._forward_fit(learned, Q, ddca.s, y, S_MARKERS)
    return fit, hybrid._refiner.refine(ddca, fit, y, Q, S_MARKERS, time.perf_counter())


def test_with_n_free_a_peak_the_markers_do_not_need_is_dropped(shipped):
    loads = ce.GaussianLoads((0.5,), (0.0,), (0.7 * S,), (1000.0,))
    y = _markers(loads, seed=11)
    s = np.linspace(0.0, S, 50)
    bump = ce.GaussianLoads((0.4,), (0.0,), (0.2 * S,), (1000.0,)).profile(s)
    fit, r = _refine_with_learned_profile(shipped, y, loads.profile(s) + bump)
    assert fit.loads.n == 2  # the learned profile shows two peaks
    assert r.converged and r.loads.n == 1 and r.extra["starts_hybrid"] >= 2
    assert abs(r.loads.mu[0] - 0.7 * S) < 0.01


def test_with_n_free_two_loads_the_markers_see_are_kept(shipped):
    loads = ce.GaussianLoads((0.8, -0.8), (0.0, 0.0), (0.45 * S, 0.85 * S), (1000.0, 1000.0))
    y = _markers(loads, seed=12)
    fit, r = _refine_with_learned_profile(shipped, y, loads.profile(np.linspace(0.0, S, 50)))
    assert fit.loads.n == 2
    assert r.converged and r.loads.n == 2
    refiner = ce.Estimator(ROBOT, "hybrid", model=shipped.model)._refiner
    one = estimate_loads(ROBOT, Q, y, 1, s_markers=S_MARKERS, options=refiner.inverse_options)
    assert refiner.marker_bic(r, y) < refiner.marker_bic(one, y)


def test_the_ddca_mixture_is_solved_directly_and_from_the_unloaded_shape_when_that_fails(
    shipped, monkeypatch
):
    """At a q the kinematics table serves, the DDCA mixture's forward solve is one direct
    Newton solve (no unloaded solve on the inverse mesh first); when that fails, the unloaded
    shape is solved and Newton starts from it, with the same answer to the solver's tolerance."""
    import ctcr_est.forward as forward

    q = ce.Configuration((0.52, 1.31), (0.0, 0.0))
    assert shipped.model.kinematics_table.covers(q) and shipped.model.kinematics.cached(q) is None
    loads = ce.GaussianLoads((0.5,), (0.1,), (0.55 * ROBOT.length(q),), (1000.0,))
    y = ce.solve_shape(ROBOT, q, loads).position(S_MARKERS)
    y = y + np.random.default_rng(3).normal(0.0, 1e-4, y.shape)
    real = forward.solve_shape
    calls: list[tuple[bool, str]] = []

    def spy(robot, q_, loads_=None, *args, **kw):
        calls.append((loads_ is None, kw.get("continuation", "auto")))
        return real(robot, q_, loads_, *args, **kw)

    monkeypatch.setattr(forward, "solve_shape", spy)
    direct = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1).estimate(y, q)
    assert calls == [(False, "never")]  # the mixture only, directly

    def failing(robot, q_, loads_=None, *args, **kw):
        if kw.get("continuation") == "never":
            raise ce.SolverError("no convergence (test)", status="failed")
        return spy(robot, q_, loads_, *args, **kw)

    calls.clear()
    monkeypatch.setattr(forward, "solve_shape", failing)
    fallback = ce.Estimator(ROBOT, "hybrid", model=shipped.model, n_loads=1).estimate(y, q)
    assert calls == [(True, "auto"), (False, "auto")]  # the unloaded shape, then from it
    assert direct.converged and fallback.converged
    np.testing.assert_allclose(fallback.f_body, direct.f_body, rtol=0, atol=1e-6)

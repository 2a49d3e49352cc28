"""The marker offset (issue #13): one translation of every marker (a registration error of the
tracker's frame) estimated with the loads. Its effect on held-out data (efficiency, model
selection, coverage) is measured by benchmarks/modes.py; here: the fit is exactly invariant to
the offset, recovers it, its covariance is the joint one's load block, and bad options and too
few markers are refused."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est.errors import ConfigurationError, MeasurementError
from ctcr_est.metrics import profile_error
from solvers.inverse import InverseOptions, estimate_loads, get_problem, marker_linearisation

ROBOT = ce.load_robot("paper_2tube")
SHIFT = np.array([3e-4, -4e-4, 1.5e-4])  # m, about 0.5 mm
ESTIMATE = InverseOptions(marker_offset="estimate")


def _case(index: int, noise: float = 1e-4, n_peaks: int = 1):
    q, loads, _ = ce.load_scenario("scenario2").replace(n_peaks=n_peaks).sample(ROBOT, 40 + index)
    s_m = ROBOT.length(q) * np.arange(1, 13) / 12
    y = ce.solve_shape(ROBOT, q, loads).position(s_m)
    if noise:
        y = y + np.random.default_rng(index).normal(0.0, noise, y.shape)
    return q, loads, s_m, y


@pytest.mark.parametrize("index", [0, 1])
def test_a_shifted_frame_gives_the_same_loads_and_the_shift(index: int) -> None:
    q, loads, s_m, y = _case(index)
    a = estimate_loads(ROBOT, q, y, 1, s_markers=s_m, options=ESTIMATE)
    b = estimate_loads(ROBOT, q, y + SHIFT, 1, s_markers=s_m, options=ESTIMATE)
    assert a.converged and b.converged
    assert a.marker_offset is not None and b.marker_offset is not None
    np.testing.assert_allclose(b.marker_offset - a.marker_offset, SHIFT, atol=2e-7)
    np.testing.assert_allclose(b.f_body, a.f_body, atol=1e-4 * np.abs(a.f_body).max())
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-3, atol=1e-12)
    assert b.residual == pytest.approx(a.residual, rel=1e-4)
    np.testing.assert_allclose(b.markers_model, a.markers_model + SHIFT, atol=2e-7)
    assert b.n_free == a.n_free == 6  # ax, ay, mu and the offset


def test_the_offset_is_recovered_and_not_fitted_with_loads() -> None:
    q, loads, s_m, y = _case(2, noise=0.0)
    opts = InverseOptions(marker_noise=1e-6, fit_tolerance=1e-6, marker_offset="estimate")
    est = estimate_loads(ROBOT, q, y + SHIFT, 1, s_markers=s_m, options=opts)
    assert est.converged and est.residual <= 1e-6
    np.testing.assert_allclose(est.marker_offset, SHIFT, atol=2e-6)
    amp = float(np.hypot(loads.ax[0], loads.ay[0]))
    assert profile_error(est.f_body, loads.profile(est.s)) <= 0.01 * amp
    # without it the loads take the shift: a misfit and a wrong profile
    plain = estimate_loads(ROBOT, q, y + SHIFT, 1, s_markers=s_m,
                           options=dataclasses.replace(opts, marker_offset="none"))  # fmt: skip
    assert plain.marker_offset is None and plain.n_free == 3
    assert plain.residual > 50 * est.residual
    assert profile_error(plain.f_body, loads.profile(plain.s)) > 0.05 * amp


def test_missing_markers_are_left_out_of_the_offset() -> None:
    q, loads, s_m, y = _case(3)
    y_missing = y + SHIFT
    y_missing[[0, 5]] = np.nan
    ref = np.array(y)
    ref[[0, 5]] = np.nan
    a = estimate_loads(ROBOT, q, ref, 1, s_markers=s_m, options=ESTIMATE)
    b = estimate_loads(ROBOT, q, y_missing, 1, s_markers=s_m, options=ESTIMATE)
    np.testing.assert_allclose(b.marker_offset - a.marker_offset, SHIFT, atol=2e-7)
    np.testing.assert_allclose(b.f_body, a.f_body, atol=1e-4 * np.abs(a.f_body).max())


def test_the_profiled_covariance_is_the_joint_ones_load_block() -> None:
    q, loads, s_m, y = _case(0)
    prob, _, _ = get_problem(ROBOT, q, 1, s_m, ESTIMATE)
    rng = np.random.default_rng(0)
    mask = np.ones(12)
    mask[[2, 9]] = 0.0
    J = rng.normal(size=(36, 3)) * np.repeat(mask, 3)[:, None]
    J_offset = np.kron(np.sqrt(mask)[:, None], np.eye(3))  # d residual / d offset
    prec = np.diag([1.0, 2.0, 3.0])
    H = np.hstack([J, J_offset]).T @ np.hstack([J, J_offset])
    H[:3, :3] += prec
    joint = np.linalg.inv(H)[:3, :3]
    Jp = prob.profile_offset(J, mask)
    np.testing.assert_allclose(np.linalg.inv(Jp.T @ Jp + prec), joint, rtol=1e-9)
    r = rng.normal(size=36) * np.repeat(mask, 3)
    rp = prob.profile_offset(r, mask)
    best = np.linalg.lstsq(J_offset, r, rcond=None)[0]
    np.testing.assert_allclose(rp, r - J_offset @ best, atol=1e-12)


def test_the_linearisation_has_the_offset_profiled_out() -> None:
    q, loads, s_m, y = _case(1)
    r, J = marker_linearisation(ROBOT, q, loads, y + SHIFT, s_m, options=ESTIMATE)
    r0, J0 = marker_linearisation(ROBOT, q, loads, y, s_m, options=ESTIMATE)
    np.testing.assert_allclose(r, r0, atol=1e-6)  # the shift is no residual
    np.testing.assert_allclose(J, J0, atol=1e-9)
    np.testing.assert_allclose(r.reshape(12, 3).sum(axis=0), 0.0, atol=1e-9)
    fixed = InverseOptions(marker_offset="none")
    r1, _ = marker_linearisation(ROBOT, q, loads, y + SHIFT, s_m, options=fixed)
    r2, _ = marker_linearisation(ROBOT, q, loads, y, s_m, options=fixed)
    np.testing.assert_allclose((r2 - r1).reshape(12, 3), np.tile(SHIFT / 1e-4, (12, 1)),
                               atol=1e-6)  # not estimated: the shift is residual  # fmt: skip


def test_estimator_modes_report_the_offset() -> None:
    q, loads, s_m, y = _case(0)
    ddca = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    assert ddca.estimate(y + SHIFT, q).marker_offset is None
    for mode in ("hybrid", "ipopt"):
        r = ddca.with_mode(mode).estimate(y + SHIFT, q)
        assert r.marker_offset is not None and r.marker_offset.shape == (3,)
        np.testing.assert_allclose(r.marker_offset, SHIFT, atol=1.5e-4)  # within the noise
    off = ce.Estimator(ROBOT, "ipopt", options=ce.EstimatorOptions(marker_offset="none"))
    assert off.estimate(y, q).marker_offset is None


def test_saved_estimates_keep_the_offset(tmp_path) -> None:
    q, loads, s_m, y = _case(0)
    est = estimate_loads(ROBOT, q, y + SHIFT, 1, s_markers=s_m, options=ESTIMATE)
    path = est.save(tmp_path / "est.npz")
    with np.load(path) as f:
        np.testing.assert_array_equal(f["marker_offset"], est.marker_offset)


@pytest.mark.parametrize("field, value", [("offset_max", 0.0), ("offset_max", 0.1),
                                          ("offset_max", float("nan")),
                                          ("marker_offset", "yes"),
                                          ("marker_offset", True)])  # fmt: skip
def test_offset_options_are_checked(field: str, value: object) -> None:
    with pytest.raises(ConfigurationError, match=field):
        InverseOptions(**{field: value})


def test_estimator_offset_option_is_checked() -> None:
    with pytest.raises(ConfigurationError, match="marker_offset"):
        ce.EstimatorOptions(marker_offset="yes")


def test_auto_is_estimate_for_the_hybrid_and_select_for_ipopt() -> None:
    ddca = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    assert ddca.with_mode("hybrid").inverse_options.marker_offset == "estimate"
    assert ce.Estimator(ROBOT, "ipopt").inverse_options.marker_offset == "select"
    fixed = ce.EstimatorOptions(marker_offset="none")
    assert ce.Estimator(ROBOT, "ipopt", options=fixed).inverse_options.marker_offset == "none"


def test_select_keeps_the_offset_only_where_the_markers_call_for_it() -> None:
    opts = InverseOptions()  # the default
    kept, dropped = 0, 0
    for index in range(3):
        q, loads, s_m, y = _case(index)
        shifted = estimate_loads(ROBOT, q, y + SHIFT, 1, s_markers=s_m, options=opts)
        bic = shifted.extra["offset_bic"]
        assert bic["estimate"] < bic["none"] and shifted.marker_offset is not None
        np.testing.assert_allclose(shifted.marker_offset, SHIFT, atol=1.5e-4)  # the noise
        plain = estimate_loads(ROBOT, q, y, 1, s_markers=s_m, options=opts)
        bic = plain.extra["offset_bic"]
        chose_none = plain.marker_offset is None
        assert chose_none == (bic["none"] <= bic["estimate"])
        assert plain.n_free == (3 if chose_none else 6)
        kept += 1
        dropped += chose_none
    assert dropped >= 2  # registered markers: the 3 parameters rarely pay for themselves


def test_too_few_markers_for_the_loads_and_the_offset() -> None:
    q, loads, s_m, y = _case(0)
    y3 = np.array(y)
    y3[3:] = np.nan  # 3 markers: 9 coordinates for 3 + 3 (N = 2, d1d2) + 3 offset + 1
    estimate_loads(ROBOT, q, y3, 2, s_markers=s_m, options=InverseOptions(marker_offset="none"))
    with pytest.raises(MeasurementError, match="marker offset"):
        estimate_loads(ROBOT, q, y3, 2, s_markers=s_m, options=ESTIMATE)
    # "select" falls back to the fit without the offset
    est = estimate_loads(
        ROBOT, q, y3, 2, s_markers=s_m, options=InverseOptions(marker_offset="select")
    )
    assert est.marker_offset is None and est.n_free == 6


def test_select_and_none_share_one_nlp() -> None:
    q, loads, s_m, y = _case(0)
    plain = get_problem(ROBOT, q, 1, s_m, InverseOptions(marker_offset="none"))[0]
    assert get_problem(ROBOT, q, 1, s_m, InverseOptions(marker_offset="select"))[0] is plain
    shifted = get_problem(ROBOT, q, 1, s_m, ESTIMATE)[0]
    assert shifted is not plain and shifted.n_offset == 3 and plain.n_offset == 0

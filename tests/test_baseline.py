"""The least-squares single-shooting baseline (solvers/baseline.py) and shooting's warm start."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est.metrics import force_centroid, resultant_force
from solvers.baseline import BaselineOptions, estimate_baseline
from solvers.shooting import solve_shooting

Q = ce.Configuration(alpha=(0.3, 1.0), beta=(0.0, 0.0))
TRUTH_1 = ce.GaussianLoads(ax=(0.6,), ay=(0.0,), mu=(0.11,), c=(1000.0,))
TRUTH_2 = ce.GaussianLoads(ax=(0.5, -0.3), ay=(0.1, 0.3), mu=(0.06, 0.14), c=(1000.0,) * 2)


@dataclass(frozen=True)
class Case:
    robot: ce.Robot
    loads: ce.GaussianLoads
    shape: ce.Shape
    s_markers: np.ndarray  # (12,) m
    markers: np.ndarray  # (12, 3) m, noise-free
    resultant: np.ndarray  # (3,) N
    centroid: float  # m


def _case(loads: ce.GaussianLoads) -> Case:
    robot = ce.load_robot("paper_2tube")
    shape = solve_shooting(robot, Q, loads)
    S = robot.length(Q)
    s_m = S * np.arange(1, 13) / 12
    s_grid = np.linspace(0.0, S, 50)
    f_world = np.einsum("kij,kj->ki", shape.frames(s_grid)[:, :, :2], loads.profile(s_grid))
    return Case(
        robot,
        loads,
        shape,
        s_m,
        shape.position(s_m),
        resultant_force(s_grid, f_world),
        float(force_centroid(s_grid, f_world)),
    )


@pytest.fixture(scope="module")
def case1() -> Case:
    return _case(TRUTH_1)


@pytest.fixture(scope="module")
def cold1(case1: Case) -> ce.ForceEstimate:
    """The cold-started (linear-response guess) N = 1 estimate, computed once."""
    return estimate_baseline(case1.robot, Q, case1.markers, 1, options=BaselineOptions(max_nfev=30))


def _check_recovery(est: ce.ForceEstimate, case: Case) -> None:
    F_err = np.linalg.norm(est.resultant - case.resultant) / np.linalg.norm(case.resultant)
    assert F_err <= 0.02
    assert abs(est.centroid - case.centroid) <= 2e-3
    assert est.residual <= 1e-6


# ------------------------------------------------------------------ the estimate
def test_cold_start_recovers_single_load(cold1: ce.ForceEstimate, case1: Case) -> None:
    est = cold1
    assert est.mode == "baseline"
    assert est.converged, est.status
    _check_recovery(est, case1)
    assert est.loads is not None and est.loads.n == 1
    assert abs(est.loads.mu[0] - 0.11) <= 1e-4
    assert abs(est.loads.ax[0] - 0.6) <= 1e-3
    assert abs(est.loads.ay[0]) <= 1e-3
    assert est.loads.c == (1000.0,)


def test_result_shapes_and_diagnostics(cold1: ce.ForceEstimate, case1: Case) -> None:
    est = cold1
    S = case1.robot.length(Q)
    np.testing.assert_allclose(est.s, np.linspace(0.0, S, 50))
    assert est.f_body.shape == (50, 2) and est.f_world.shape == (50, 3)
    assert est.loads is not None
    np.testing.assert_allclose(est.f_body, est.loads.profile(est.s))
    # world profile = body profile turned by the solved frames (follower load, |f| preserved)
    np.testing.assert_allclose(
        np.linalg.norm(est.f_world, axis=1), np.linalg.norm(est.f_body, axis=1), atol=1e-12
    )
    assert est.markers_model is not None and est.markers_model.shape == (12, 3)
    np.testing.assert_allclose(est.markers_model, case1.markers, atol=1e-6)
    assert est.covariance is not None and est.covariance.shape == (3, 3)
    assert est.f_body_std is not None and est.f_body_std.shape == (50, 2)
    e = est.extra
    assert est.iterations == e["nfev"] >= 1
    # one solve per residual evaluation, one per parameter per Jacobian (+1 if the solution fell
    # out of the small cache of evaluated points)
    n_min = e["nfev"] + 3 * e["njev"]
    assert n_min <= e["n_shooting"] <= n_min + 1
    # inner solves are warm-started: only the initial point needs continuation
    assert e["n_continuation"] == 1
    assert e["unknowns"].shape == (5 + case1.robot.n_tubes,)
    # the cost is the documented one: 1/2 (chi^2 + lambda sum a^2)
    lam = BaselineOptions().tikhonov
    a2 = float(np.sum(np.square(est.loads.ax)) + np.sum(np.square(est.loads.ay)))
    assert e["cost"] == pytest.approx(0.5 * (e["chi2"] + lam * a2), rel=1e-9)


def test_iteration_budget_exhausted_is_not_converged(case1: Case) -> None:
    est = estimate_baseline(case1.robot, Q, case1.markers, 1, options=BaselineOptions(max_nfev=1))
    assert not est.converged
    assert "maximum number of function evaluations" in est.status
    assert est.extra["nfev"] == 1


# ------------------------------------------------------------------ shooting warm start
def test_shooting_warm_start_matches_continuation(case1: Case) -> None:
    nearby = ce.GaussianLoads(ax=(0.66,), ay=(0.02,), mu=(0.115,), c=(1000.0,))
    cold = solve_shooting(case1.robot, Q, nearby)
    warm = solve_shooting(case1.robot, Q, nearby, warm=case1.shape.info.unknowns)
    assert warm.info.extra["warm_started"] and not cold.info.extra["warm_started"]
    assert warm.info.continuation_steps == 1
    assert warm.info.iterations < cold.info.iterations
    np.testing.assert_allclose(warm.p, cold.p, atol=1e-9)
    np.testing.assert_allclose(warm.info.unknowns, cold.info.unknowns, atol=1e-7)


@pytest.mark.parametrize(
    "value",
    [
        1e3,  # beyond the plausibility limit: ignored without integrating
        pytest.param(5.0, marks=pytest.mark.slow),  # Newton fails from it (about 2 s)
    ],
)
def test_shooting_bad_warm_start_falls_back(case1: Case, value: float) -> None:
    cold = case1.shape
    wild = np.full(5 + case1.robot.n_tubes, value)
    shape = solve_shooting(case1.robot, Q, case1.loads, warm=wild)
    assert not shape.info.extra["warm_started"]
    np.testing.assert_allclose(shape.p, cold.p, atol=1e-9)


@pytest.mark.parametrize("bad", [np.zeros(3), [np.nan] * 7, "abc"])
def test_shooting_warm_start_rejects_bad_input(case1: Case, bad: object) -> None:
    with pytest.raises(ce.ConfigurationError, match="warm"):
        solve_shooting(case1.robot, Q, case1.loads, warm=bad)  # type: ignore[arg-type]


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"fd_step": 0.0}, "fd_step"),
        ({"marker_noise": -1e-4}, "marker_noise"),
        ({"tikhonov": float("nan")}, "tikhonov"),
        ({"mu_bounds": (0.6, 0.2)}, "mu_bounds"),
        ({"directions": "d3"}, "directions"),
        ({"max_nfev": 0}, "max_nfev"),
        ({"shooting": {"rtol": 1e-9}}, "shooting"),
    ],
)
def test_options_reject_bad_values(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ce.ConfigurationError, match=field):
        BaselineOptions(**kwargs)  # type: ignore[arg-type]


def test_options_reject_unknown_key() -> None:
    with pytest.raises(TypeError):
        BaselineOptions(max_iter=5)  # type: ignore[call-arg]


def test_bad_measurements_and_arguments(case1: Case) -> None:
    robot, y = case1.robot, case1.markers
    with pytest.raises(ce.MeasurementError, match="markers"):
        estimate_baseline(robot, Q, y[:, :2], 1)
    sparse = np.full_like(y, np.nan)
    sparse[-1] = y[-1]
    with pytest.raises(ce.MeasurementError, match="usable markers"):
        estimate_baseline(robot, Q, sparse, 1)
    with pytest.raises(ce.MeasurementError, match="no shape"):
        estimate_baseline(robot, Q, y * 1000.0, 1)  # mm passed as m
    with pytest.raises(ce.ConfigurationError, match="n_loads"):
        estimate_baseline(robot, Q, y, 0)
    with pytest.raises(ce.ConfigurationError, match="guess"):
        estimate_baseline(robot, Q, y, 2, guess=TRUTH_1)
    with pytest.raises(ce.ConfigurationError, match="options"):
        estimate_baseline(robot, Q, y, 1, options=ce.GaussianLoads())  # type: ignore[arg-type]


# ------------------------------------------------------------------ heavier cases
@pytest.mark.slow
def test_missing_markers_and_d1(case1: Case) -> None:
    y = case1.markers.copy()
    y[[2, 7]] = np.nan
    guess = ce.GaussianLoads(ax=(0.72,), ay=(0.0,), mu=(0.12,), c=(1000.0,))
    est = estimate_baseline(
        case1.robot, Q, y, 1, guess=guess, options=BaselineOptions(directions="d1")
    )
    assert est.converged, est.status
    _check_recovery(est, case1)
    assert est.loads is not None and est.loads.ay == (0.0,)
    assert est.markers_model is not None
    assert np.isnan(est.markers_model[[2, 7]]).all()
    assert np.isfinite(np.delete(est.markers_model, [2, 7], axis=0)).all()
    assert est.covariance is not None and est.covariance.shape == (2, 2)


@pytest.mark.slow
def test_two_loads_from_perturbed_truth() -> None:
    case = _case(TRUTH_2)
    L = case.loads
    guess = ce.GaussianLoads(
        ax=tuple(1.2 * np.array(L.ax)),
        ay=tuple(1.2 * np.array(L.ay)),
        mu=(L.mu[0] + 0.01, L.mu[1] - 0.01),
        c=L.c,
    )
    est = estimate_baseline(case.robot, Q, case.markers, 2, guess=guess)
    assert est.converged, est.status
    _check_recovery(est, case)
    assert est.loads is not None
    np.testing.assert_allclose(est.loads.mu, L.mu, atol=1e-3)
    assert list(est.loads.mu) == sorted(est.loads.mu)

"""Regression tests of issue #15: every entry point refuses bad input with one CtcrError, fast,
and every solver path gives up within its budget (the reproducers of the issue, one each)."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import pytest

import ctcr_est as ce
from solvers.inverse import InverseOptions, estimate_loads

Q = ce.Configuration((0.3, 0.9), (0.0, 0.0))
LOADS = ce.GaussianLoads(ax=[0.5], ay=[0.0], mu=[0.1], c=[1000.0])


@pytest.fixture(scope="module")
def markers() -> np.ndarray:
    """12 markers evenly spaced on (0, S] of the paper robot at Q under LOADS, (12, 3) m."""
    shape = ce.solve_shape(ce.load_robot("paper_2tube"), Q, LOADS)
    return shape.position(np.linspace(0.0, shape.length, 13)[1:])


@pytest.fixture(scope="module")
def estimators() -> dict[str, ce.Estimator]:
    return {mode: ce.Estimator.pretrained(mode=mode) for mode in ("ddca", "hybrid", "ipopt")}


# ---------------------------------------------------------------- item 1: single-tube robots
def test_single_tube_robot_solves_by_the_default_method(rod: ce.Robot) -> None:
    """The shipped ``rod`` (m = 1) by collocation, against the shooting reference."""
    q = ce.Configuration((0.3,), (-0.05,))
    loads = ce.GaussianLoads(ax=[50.0], ay=[20.0], mu=[0.5], c=[10.0])
    colloc = ce.solve_shape(rod, q, loads)
    shoot = ce.solve_shape(rod, q, loads, method="shooting")
    assert colloc.info.converged
    assert np.abs(colloc.tip - shoot.tip).max() < 1e-8
    unloaded = ce.solve_shape(ce.load_robot("rod"), ce.Configuration((0.0,), (0.0,)))
    assert np.allclose(unloaded.tip, [0.0, 0.0, 1.0], atol=1e-12)


# ---------------------------------------------------------------- item 2 and deliverable 2: budgets
HUGE = ce.GaussianLoads(ax=[0.0], ay=[1e6], mu=[0.5], c=[1.0])


def test_shooting_gives_up_within_its_time_budget(rod: ce.Robot) -> None:
    start = time.perf_counter()
    with pytest.raises(ce.SolverError, match="max_time_s") as info:
        ce.solve_shape(rod, rod.default_configuration(), HUGE, method="shooting", max_time_s=0.5)
    assert time.perf_counter() - start < 3.0
    assert info.value.status == "time_budget"


def test_shooting_gives_up_after_its_newton_iteration_budget(rod: ce.Robot) -> None:
    P = 30.0 * rod.bending_stiffness[0] / rod.tubes[0].L ** 2  # continuation takes many steps
    with pytest.raises(ce.SolverError, match="max_iterations") as info:
        ce.solve_shape(rod, rod.default_configuration(), None, method="shooting",
                       tip_force=(P, 0.0, 0.0), max_iterations=3)  # fmt: skip
    assert info.value.status == "iteration_budget"
    assert info.value.iterations > 3


def test_collocation_gives_up_within_its_time_budget(rod: ce.Robot) -> None:
    """Direct Newton, continuation and the shooting fallback share one budget."""
    ce.solve_shape(rod, rod.default_configuration())  # builds the model (not counted)
    start = time.perf_counter()
    with pytest.raises(ce.SolverError, match="budget") as info:
        ce.solve_shape(rod, rod.default_configuration(), HUGE, max_time_s=0.5)
    assert time.perf_counter() - start < 3.0
    assert info.value.status == "time_budget"
    assert "tried direct Newton, continuation" in str(info.value)


def test_ipopt_gives_up_within_its_time_budget(paper_2tube: ce.Robot, markers: np.ndarray) -> None:
    with pytest.raises(ce.SolverError, match="max_time_s") as info:
        estimate_loads(paper_2tube, Q, markers, 1, options=InverseOptions(max_time_s=1e-6))
    assert info.value.status == "time_budget"


def test_hybrid_gives_up_within_its_time_budget(markers: np.ndarray) -> None:
    est = ce.Estimator.pretrained(mode="hybrid", options=ce.EstimatorOptions(max_time_s=1e-6))
    with pytest.raises(ce.SolverError, match="EstimatorOptions.max_time_s") as info:
        est.estimate(markers, Q)
    assert info.value.status == "time_budget"


@pytest.mark.parametrize("field", ["max_time_s"])
def test_budget_options_must_be_positive(field: str) -> None:
    from solvers.collocation import CollocationOptions
    from solvers.shooting import ShootingOptions

    for cls in (ShootingOptions, CollocationOptions, InverseOptions, ce.EstimatorOptions):
        for bad in (0.0, -1.0, float("nan"), True):
            with pytest.raises(ce.ConfigurationError, match=field):
                cls(**{field: bad})


# ---------------------------------------------------------------- items 3, 4, 13: markers
@pytest.mark.parametrize("mode", ["ddca", "hybrid", "ipopt"])
def test_markers_in_millimetres_raise_naming_the_unit_before_any_work(
    estimators: dict[str, ce.Estimator], markers: np.ndarray, mode: str
) -> None:
    est = estimators[mode]
    start = time.perf_counter()
    with pytest.raises(ce.MeasurementError, match="millimetres"):
        est.estimate(markers * 1000.0, Q)
    assert time.perf_counter() - start < 1.0


@pytest.mark.parametrize("mode", ["ddca", "hybrid", "ipopt"])
def test_reversed_markers_raise_naming_the_order(
    estimators: dict[str, ce.Estimator], markers: np.ndarray, mode: str
) -> None:
    with pytest.raises(ce.MeasurementError, match=r"markers\[0\].*backbone order"):
        estimators[mode].estimate(markers[::-1], Q)


@pytest.mark.parametrize("mode", ["ddca", "hybrid", "ipopt"])
@pytest.mark.parametrize("scale", [1e200, None])
def test_huge_markers_raise_not_nan(
    estimators: dict[str, ce.Estimator], markers: np.ndarray, mode: str, scale: float | None
) -> None:
    bad = markers * scale if scale is not None else markers.copy()
    if scale is None:
        bad[3, 1] = 1e300
    with pytest.raises(ce.MeasurementError, match="from the robot base"):
        estimators[mode].estimate(bad, Q)


@pytest.mark.parametrize("mode", ["ddca", "hybrid", "ipopt"])
def test_complex_markers_are_refused_not_truncated(
    estimators: dict[str, ce.Estimator], markers: np.ndarray, mode: str
) -> None:
    with pytest.raises(ce.MeasurementError, match="complex"):
        estimators[mode].estimate(markers.astype(complex) + 1e-3j, Q)


def test_complex_markers_are_refused_by_estimate_batch(
    estimators: dict[str, ce.Estimator], markers: np.ndarray
) -> None:
    with pytest.raises(ce.MeasurementError, match="complex"):
        estimators["ddca"].estimate_batch(np.stack([markers, markers]).astype(complex), Q)


def test_ipopt_without_n_loads_reports_the_real_reason(
    estimators: dict[str, ce.Estimator], markers: np.ndarray
) -> None:
    """Not "too few markers" for markers no shape reaches (per-marker reach)."""
    bad = markers.copy()
    bad[0] = [0.0, 0.0, 0.06]  # 60 mm from the base at arc length 15 mm
    with pytest.raises(ce.MeasurementError, match=r"markers\[0\]") as info:
        estimate_loads(ce.load_robot("paper_2tube"), Q, bad, None)
    assert "too few" not in str(info.value)


# ---------------------------------------------------------------- item 5: estimate_batch
def test_estimate_batch_takes_a_list_of_configurations(
    estimators: dict[str, ce.Estimator], markers: np.ndarray
) -> None:
    est = estimators["ddca"]
    q2 = ce.Configuration((0.3, 0.9), (-0.01, 0.0))
    batch = est.estimate_batch(np.stack([markers, markers]), [Q, q2])
    assert np.allclose(batch[0].f_body, est.estimate(markers, Q).f_body, atol=1e-4)
    assert np.allclose(batch[1].f_body, est.estimate(markers, q2).f_body, atol=1e-4)
    with pytest.raises(ce.ConfigurationError, match="2 configurations for 3 frames"):
        est.estimate_batch(np.stack([markers] * 3), [Q, q2])


@pytest.mark.parametrize(
    ("mk", "q", "error", "pattern"),
    [
        ("ragged", Q, ce.MeasurementError, "markers must be an"),
        ("ok", "abc", ce.ConfigurationError, "q must be"),
        ("ok", [[0.3, "x", 0.0, 0.0]] * 2, ce.ConfigurationError, "q must be"),
        ("ok", np.zeros((3, 4)), ce.ConfigurationError, r"shape \(4,\) or \(2, 4\)"),
        ("flat", Q, ce.MeasurementError, r"shape \(n, K, 3\)"),
    ],
)
def test_estimate_batch_bad_input_is_one_ctcr_error(
    estimators: dict[str, ce.Estimator],
    markers: np.ndarray,
    mk: str,
    q: Any,
    error: type[ce.CtcrError],
    pattern: str,
) -> None:
    data: Any = {"ragged": [markers, markers[:5]], "ok": np.stack([markers, markers]),
                 "flat": markers}[mk]  # fmt: skip
    with pytest.raises(error, match=pattern):
        estimators["ddca"].estimate_batch(data, q)


# ---------------------------------------------------------------- item 7: degenerate tubes
@pytest.mark.parametrize(
    ("field", "value", "pattern"),
    [
        ("d_out", 1e-300, "d_out"),
        ("L_s", 1e-300, "L_s"),
        ("E", 1e-300, "tube.E"),
        ("G", 1e-300, "tube.G"),
        ("kappa", 1e9, "tube.kappa"),
        ("d_in", 0.0024999999, "wall"),
    ],
)
def test_degenerate_tubes_are_refused_when_made(field: str, value: float, pattern: str) -> None:
    tube = ce.load_robot("paper_2tube").tubes[0]
    changes: dict[str, Any] = {field: value}
    if field == "G":
        changes["nu"] = None
    with pytest.raises(ce.ConfigurationError, match=pattern):
        dataclasses.replace(tube, **changes)


# ---------------------------------------------------------------- item 14: load overflow
def test_load_amplitudes_that_would_overflow_are_refused() -> None:
    with pytest.raises(ce.LoadError, match=r"loads.ax\[0\].*N/m"):
        ce.GaussianLoads(ax=[1e308, 1e308], ay=[0, 0], mu=[0.1, 0.1], c=[1e3, 1e3])
    with pytest.raises(ce.LoadError, match=r"loads.c\[0\]"):
        ce.GaussianLoads(ax=[1.0], ay=[0.0], mu=[0.1], c=[1e300])
    big = ce.GaussianLoads(ax=[ce.loads.AMPLITUDE_LIMIT] * 3, ay=[0] * 3, mu=[0.1] * 3, c=[1e3] * 3)
    assert np.isfinite(big.profile(np.linspace(0.0, 0.2, 50))).all()


def test_single_tube_robot_inverse_problem(rod: ce.Robot) -> None:
    """Ipopt's NLP for a robot of one segment (the rod): the load is recovered."""
    q = rod.default_configuration()
    truth = ce.GaussianLoads(ax=[20.0], ay=[-30.0], mu=[0.4], c=[30.0])
    shape = ce.solve_shape(rod, q, truth)
    markers = shape.position(np.linspace(0.0, 1.0, 13)[1:])
    opts = InverseOptions(c=30.0, amplitude_max=100.0, marker_offset="none")
    est = estimate_loads(rod, q, markers, 1, options=opts)
    assert est.converged
    assert est.loads is not None
    assert abs(est.loads.mu[0] - 0.4) < 0.01
    assert abs(est.loads.ay[0] + 30.0) < 1.5
    # with the marker offset estimated the load is less well identified (sigma_mu 5 cm), so
    # the amplitude penalty's bias grows (mu 0.414); without the penalty it is exact
    with_offset = dataclasses.replace(opts, marker_offset="estimate", tikhonov=0.0)
    est = estimate_loads(rod, q, markers, 1, options=with_offset)
    assert est.converged and est.loads is not None and est.marker_offset is not None
    assert abs(est.loads.mu[0] - 0.4) < 1e-4
    assert abs(est.loads.ay[0] + 30.0) < 1e-2
    assert np.abs(est.marker_offset).max() < 1e-8


def test_estimate_batch_of_no_frames_is_empty(
    estimators: dict[str, ce.Estimator], markers: np.ndarray
) -> None:
    assert estimators["ddca"].estimate_batch(np.zeros((0, 12, 3)), Q) == []


# ---------------------------------------------------------------- item 6: tracker input
@pytest.mark.parametrize("K", [3, 11, 13])
def test_tracker_with_another_marker_count_raises_not_zeros(markers: np.ndarray, K: int) -> None:
    frames = np.resize(markers, (K, 3))[None].repeat(4, axis=0)
    traj = ce.MarkerTrajectory(np.arange(4) / 100.0, frames, [f"M{k}" for k in range(K)])
    tracker = ce.ForceTracker.from_estimator(ce.Estimator.pretrained("paper_2tube"))
    with pytest.raises(ce.MeasurementError, match=rf"{K} markers per frame.*K = 12"):
        tracker.run(traj, Q)


@pytest.mark.parametrize("q", [np.zeros(3), np.zeros(6), "abc"])
def test_tracker_with_a_q_of_the_wrong_length_raises(markers: np.ndarray, q: Any) -> None:
    traj = ce.MarkerTrajectory(np.arange(4) / 100.0, markers[None].repeat(4, axis=0),
                               [f"M{k}" for k in range(12)])  # fmt: skip
    tracker = ce.ForceTracker.from_estimator(ce.Estimator.pretrained("paper_2tube"))
    with pytest.raises(ce.ConfigurationError, match="q"):
        tracker.run(traj, q)


def test_cli_estimate_of_millimetre_markers_is_one_line_fast(
    markers: np.ndarray, tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    from ctcr_est.cli import main

    path = tmp_path / "mm.npz"
    np.savez(path, markers=markers * 1000.0)
    start = time.perf_counter()
    code = main(["estimate", "--pretrained", "paper_2tube", "--markers", str(path),
                 "--alpha", "0.3,0.9", "--mode", "ddca"])  # fmt: skip
    err = capsys.readouterr().err
    assert time.perf_counter() - start < 10.0  # loading the checkpoint included
    assert code == 1
    assert "millimetres" in err and len(err.strip().splitlines()) == 1


def test_both_methods_take_warm_from_a_previous_shape(paper_2tube: ce.Robot) -> None:
    """One name for the warm start: ``solve_shape(..., warm=shape)`` for either method."""
    near = ce.GaussianLoads(ax=[0.55], ay=[0.0], mu=[0.1], c=[1000.0])
    for method in ("shooting", "collocation"):
        first = ce.solve_shape(paper_2tube, Q, LOADS, method=method)
        again = ce.solve_shape(paper_2tube, Q, near, method=method, warm=first)
        cold = ce.solve_shape(paper_2tube, Q, near, method=method)
        assert np.abs(again.tip - cold.tip).max() < 1e-8
    assert again.info.extra["status"] == "warm"
    shoot = ce.solve_shape(paper_2tube, Q, near, method="shooting",
                           warm=ce.solve_shape(paper_2tube, Q, LOADS, method="shooting"))  # fmt: skip
    assert shoot.info.extra["warm_started"]

"""Outlier markers (ghosts, swapped labels): the chord test and the Estimator's use of it."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est.outliers import chord_outliers

ROBOT = ce.load_robot("paper_2tube")
GATE = 0.01


@pytest.fixture(scope="module")
def frame():
    """A loaded frame of the default layout: ``(q, s (12,), markers (12, 3))``."""
    sc = ce.load_scenario("scenario2").replace(n_peaks=1)
    q, loads, _ = sc.sample(ROBOT, 905)
    S = ROBOT.length(q)
    s = S * np.arange(1, 13) / 12
    y = ce.solve_shape(ROBOT, q, loads).position(s)
    return q, s, y + np.random.default_rng(5).normal(0.0, 1e-4, y.shape)


def _ghost(y: np.ndarray, k: int, distance: float, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=3)
    out = y.copy()
    out[k] += distance * d / np.linalg.norm(d)
    return out


def test_a_consistent_frame_has_none(frame) -> None:
    q, s, y = frame
    assert chord_outliers(y, s, GATE) == ()
    # a registration error moves every marker alike: chords unchanged
    assert chord_outliers(y + np.array([0.02, -0.03, 0.01]), s, GATE) == ()
    assert chord_outliers(y[:1], s[:1], GATE) == ()


@pytest.mark.parametrize("k", [0, 5, 11])
@pytest.mark.parametrize("distance", [0.05, 0.2])
def test_a_ghost_anywhere_is_found(frame, k: int, distance: float) -> None:
    _, s, y = frame
    for seed in range(5):
        assert chord_outliers(_ghost(y, k, distance, seed), s, GATE) == (k,)


def test_a_ghost_beside_a_missing_marker_and_two_ghosts(frame) -> None:
    _, s, y = frame
    g = _ghost(y, 11, 0.08)
    g[10] = np.nan
    assert chord_outliers(g, s, GATE) == (11,)
    g = _ghost(_ghost(y, 3, 0.1, 1), 8, 0.1, 2)
    assert chord_outliers(g, s, GATE) == (3, 8)


def test_markers_that_contradict_their_arc_lengths_raise(frame) -> None:
    q, s, y = frame
    with pytest.raises(ce.MeasurementError, match=r"markers: more than half .* check s_markers"):
        chord_outliers(3.0 * y, s, GATE)  # the markers span three times their arc lengths
    ddca = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    with pytest.raises(ce.MeasurementError, match="millimetres"):
        ddca.estimate(1e3 * y, q)  # in mm: the unit named, not the chord test
    with pytest.raises(ce.MeasurementError, match=r"markers\[\d+\] lies .* arc length"):
        ddca.estimate(y, q, s_markers=s / 3)  # arc lengths a third of the markers' span


def test_the_estimator_treats_a_ghost_as_missing(frame) -> None:
    q, s, y = frame
    ddca = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    g = y.copy()
    g[6] += [0.05, 0.05, 0.0]  # 71 mm sideways: within the reach check's limits
    r = ddca.estimate(g, q)
    assert r.rejected_markers == (6,)
    missing = g.copy()
    missing[6] = np.nan
    np.testing.assert_array_equal(r.f_body, ddca.estimate(missing, q).f_body)
    assert ddca.estimate(y, q).rejected_markers == ()
    # the batch reports the same, the clean frames vectorised
    batch = ddca.estimate_batch(np.stack([y, g, y]), q)
    assert [b.rejected_markers for b in batch] == [(), (6,), ()]
    np.testing.assert_array_equal(batch[1].f_body, r.f_body)
    # the gate off: the ghost reaches the network
    keep = ce.Estimator(
        ROBOT, "ddca", model=ddca.model, options=ce.EstimatorOptions(marker_gate=None)
    )
    kept = keep.estimate(g, q)
    assert kept.rejected_markers == () and not np.allclose(kept.f_body, r.f_body)


def test_hybrid_and_ipopt_report_the_rejected_marker(frame, tmp_path) -> None:
    q, s, y = frame
    g = _ghost(y, 2, 0.06)
    opts = ce.EstimatorOptions(n_loads=1)
    for mode in ("hybrid", "ipopt"):
        est = ce.Estimator.pretrained("paper_2tube", mode=mode, options=opts)
        r = est.estimate(g, q)
        assert r.rejected_markers == (2,) and r.converged
        assert r.residual < 5e-4  # the other markers fitted at the noise level
    path = r.save(tmp_path / "r.npz")
    with np.load(path) as data:
        assert json.loads(str(data["info_json"]))["rejected_markers"] == [2]


@pytest.mark.parametrize("gate", [-0.01, float("nan"), "10 mm", True])
def test_bad_gate_is_a_configuration_error(gate) -> None:
    with pytest.raises(ce.ConfigurationError, match="marker_gate must be None or a length"):
        ce.EstimatorOptions(marker_gate=gate)


@pytest.mark.parametrize("k", [0, 11])
def test_an_end_ghost_on_the_backbone_itself_is_the_one_dropped(frame, k: int) -> None:
    """A ghost of an end marker that lands on the backbone 5 cm inwards fails only against its
    neighbour, which fails only against it; the neighbour lies where its other neighbours put
    it, the ghost does not."""
    q, s, y = frame
    sc = ce.load_scenario("scenario2").replace(n_peaks=1)
    _, loads, _ = sc.sample(ROBOT, 905)
    shape = ce.solve_shape(ROBOT, q, loads)
    g = y.copy()
    g[k] = shape.position(np.array([s[k] + (0.05 if k == 0 else -0.05)]))[0]
    assert chord_outliers(g, s, GATE) == (k,)

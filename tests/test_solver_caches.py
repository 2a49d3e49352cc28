"""The solver caches: bounded (least recently used evicted first), cleared together by
``solvers.clear_caches()``, and a solve after clearing repeats the cached solve bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

import ctcr_est as ce
import solvers
from solvers import LRUCache, clear_caches
from solvers.collocation import MODEL_CACHE, get_model, solve_collocation
from solvers.inverse import (
    PROBLEM_CACHE,
    RESPONSE_CACHE,
    InverseOptions,
    estimate_loads,
    get_problem,
    unloaded_response,
)

ROBOT = ce.load_robot("paper_2tube")
Q = ce.Configuration(alpha=(0.0, 0.7), beta=(0.0, 0.0))
LOADS = ce.GaussianLoads(ax=[0.6], ay=[-0.2], mu=[0.12], c=[1000.0])
S_MARKERS = ROBOT.length(Q) * np.arange(1, 13) / 12


def _markers() -> np.ndarray:
    return solve_collocation(ROBOT, Q, LOADS).position(S_MARKERS)


def test_lru_cache_evicts_the_least_recently_used() -> None:
    cache: LRUCache[int] = LRUCache(2, "test")
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1  # "a" is now the most recently used
    cache.put("c", 3)
    assert len(cache) == 2 and "b" not in cache
    assert cache.get("b") is None and cache.get("a") == 1 and cache.get("c") == 3
    cache.clear()
    assert len(cache) == 0 and cache.get("a") is None


@pytest.mark.parametrize("maxsize", [0, -1, 1.5, True, None])
def test_lru_cache_rejects_a_bad_size(maxsize) -> None:
    with pytest.raises(ValueError, match="maxsize"):
        LRUCache(maxsize)


def test_the_caches_are_bounded_by_the_documented_sizes() -> None:
    assert MODEL_CACHE.maxsize == solvers.collocation.MODEL_CACHE_SIZE == 64
    assert PROBLEM_CACHE.maxsize == solvers.inverse.PROBLEM_CACHE_SIZE == 128
    assert RESPONSE_CACHE.maxsize == solvers.inverse.RESPONSE_CACHE_SIZE == 256


def test_model_cache_evicts_beyond_its_size(monkeypatch: pytest.MonkeyPatch) -> None:
    clear_caches()
    monkeypatch.setattr(MODEL_CACHE, "maxsize", 2)
    first = get_model(ROBOT, Q, 0)
    assert get_model(ROBOT, Q, 0) is first  # cached
    get_model(ROBOT, Q, 1)
    get_model(ROBOT, Q, 2)
    assert len(MODEL_CACHE) == 2
    assert get_model(ROBOT, Q, 0) is not first  # evicted, so built again


def test_problem_cache_evicts_beyond_its_size(monkeypatch: pytest.MonkeyPatch) -> None:
    clear_caches()
    monkeypatch.setattr(PROBLEM_CACHE, "maxsize", 1)
    opts = InverseOptions()
    first, _, _ = get_problem(ROBOT, Q, 1, S_MARKERS, opts)
    assert get_problem(ROBOT, Q, 1, S_MARKERS, opts)[0] is first
    get_problem(ROBOT, Q, 2, S_MARKERS, opts)  # another N: another NLP
    assert len(PROBLEM_CACHE) == 1
    assert get_problem(ROBOT, Q, 1, S_MARKERS, opts)[0] is not first


def test_one_nlp_serves_every_marker_layout() -> None:
    """Markers in other intervals, fewer markers, missing ones: the same built NLP (the
    layout is a parameter), each recovering the load."""
    clear_caches()
    opts = InverseOptions(marker_noise=1e-6, fit_tolerance=1e-6)
    layouts = (S_MARKERS, 0.85 * S_MARKERS, S_MARKERS[::2])
    found = [get_problem(ROBOT, Q, 1, s, opts) for s in layouts]
    assert all(prob is found[0][0] for prob, _, _ in found) and len(PROBLEM_CACHE) == 1
    assert tuple(found[0][1].intervals) != tuple(found[1][1].intervals)
    shape = solve_collocation(ROBOT, Q, LOADS)
    for s in layouts:
        y = shape.position(s)
        if len(s) == 12:
            y[3] = np.nan  # a missing marker
        est = estimate_loads(ROBOT, Q, y, 1, s_markers=s, options=opts)
        assert est.converged and est.residual <= 1e-6
        np.testing.assert_allclose(est.loads.to_vector(), LOADS.to_vector(), atol=2e-3)
        assert np.all(np.isfinite(est.f_body_std))


def test_the_folded_misfit_is_the_markers_chi_square() -> None:
    """The objective the NLP reports is the marker chi-square itself (the interval terms and
    their constant), with a missing marker and more markers in an interval than its d + 1
    points (the constant is the part no point positions reach): it is what the BIC and the
    hybrid's posterior comparison read."""
    opts = InverseOptions(marker_noise=1e-4, tikhonov=0.0)
    s = ROBOT.length(Q) * np.arange(1, 31) / 30
    assert np.bincount(get_problem(ROBOT, Q, 1, s, opts)[1].intervals).max() > 6
    y = solve_collocation(ROBOT, Q, LOADS).position(s)
    y = y + np.random.default_rng(3).normal(scale=1e-4, size=y.shape)
    y[5] = np.nan
    est = estimate_loads(ROBOT, Q, y, 1, s_markers=s, options=opts)
    used = ~np.isnan(y).any(axis=1)
    chi2 = float(np.sum((est.markers_model[used] - y[used]) ** 2)) / 1e-4**2
    assert est.objective == pytest.approx(chi2, rel=1e-6)
    assert est.objective == pytest.approx(used.sum() * (est.residual / 1e-4) ** 2, rel=1e-6)


def test_response_cache_evicts_beyond_its_size(monkeypatch: pytest.MonkeyPatch) -> None:
    clear_caches()
    monkeypatch.setattr(RESPONSE_CACHE, "maxsize", 1)
    S = ROBOT.length(Q)
    for n_grid in (4, 5):  # one response function per grid size
        unloaded_response(ROBOT, Q, S_MARKERS, np.linspace(0.1, 0.9, n_grid) * S, 1000.0)
    assert len(RESPONSE_CACHE) == 1


def test_clear_caches_empties_all_three_and_the_next_solve_is_identical() -> None:
    y = _markers()
    first = estimate_loads(ROBOT, Q, y, 1)  # a cold start: fills all three caches
    shape = solve_collocation(ROBOT, Q, LOADS)
    assert len(MODEL_CACHE) and len(PROBLEM_CACHE) and len(RESPONSE_CACHE)
    clear_caches()
    assert len(MODEL_CACHE) == len(PROBLEM_CACHE) == len(RESPONSE_CACHE) == 0
    again = estimate_loads(ROBOT, Q, y, 1)
    for name in ("f_body", "f_world", "covariance", "f_body_std", "markers_model"):
        a, b = getattr(first, name), getattr(again, name)
        assert a.tobytes() == b.tobytes(), name
    assert first.residual == again.residual and first.iterations == again.iterations
    assert first.loads == again.loads
    rebuilt = solve_collocation(ROBOT, Q, LOADS)
    for name in ("s", "p", "R", "n", "m"):
        assert getattr(shape, name).tobytes() == getattr(rebuilt, name).tobytes(), name


def test_the_deprecated_clear_cache_clears_every_cache() -> None:
    from solvers.collocation import clear_cache

    get_model(ROBOT, Q, 0)
    get_problem(ROBOT, Q, 1, S_MARKERS, InverseOptions())
    with pytest.warns(DeprecationWarning, match="clear_caches"):
        clear_cache()
    assert len(MODEL_CACHE) == len(PROBLEM_CACHE) == 0


def test_get_problem_asked_again_gives_the_same_nlp_and_its_own_parameters() -> None:
    opts = InverseOptions()
    prob, layout, params = get_problem(ROBOT, Q, 1, S_MARKERS, opts)
    params[:] = np.nan  # the caller's copy
    again, layout2, params2 = get_problem(ROBOT, Q, 1, S_MARKERS, opts)
    assert again is prob and np.all(np.isfinite(params2))
    assert np.array_equal(layout2.intervals, layout.intervals)
    other_q = ce.Configuration(alpha=(0.0, 0.9), beta=(0.0, 0.0))
    _, _, params3 = get_problem(ROBOT, other_q, 1, S_MARKERS, opts)
    assert not np.array_equal(params3, params2)  # another q: its own parameters
    moved = get_problem(ROBOT, Q, 1, S_MARKERS * 0.9, opts)[1]
    assert not np.array_equal(moved.weights, layout.weights)  # other markers: their layout
    clear_caches()
    assert get_problem(ROBOT, Q, 1, S_MARKERS, opts)[0] is not prob  # built again

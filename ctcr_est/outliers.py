"""Outlier markers no backbone can carry (ghosts, swapped labels), found before any estimate.

The backbone is inextensible: two of its points at arc lengths ``s_j < s_k`` lie at most
``s_k - s_j`` apart (a chord is never longer than its arc), whatever the loads and the
configuration, and whatever a common registration error of the markers. A tracked marker
that is farther from its neighbour than their arc-length difference plus a slack (marker
mounting, arc-length errors, noise) is not on the robot: an optical tracker's ghost, a
reflection, a label swapped with another marker. Such a marker is treated as missing (its
row set to NaN) instead of pulling every estimate mode to a wrong answer.

The test looks at consecutive seen markers (a few microseconds a frame); where a pair fails,
every pair of seen markers is checked and the marker in the most failing pairs is dropped,
again until every consecutive pair passes: a ghost fails against nearly every other marker, a
good marker only against the ghost. A tie (an end marker and its neighbour failing only with
each other) goes against the one farther from the line through the two markers nearest to it
that it passes with: a good marker lies where its neighbours put it, a ghost does not. When
more than half of the seen markers would have to go, the markers as a whole contradict the
arc lengths (``s_markers`` or the units wrong) and that is an error.
"""

from __future__ import annotations

import numpy as np

from .errors import MeasurementError

__all__ = ["TRACKING_VOLUME", "chord_outliers"]

TRACKING_VOLUME = 10.0
"""A coordinate beyond this (m) is not a tracker's ghost but corrupt data or a unit error: the
estimator leaves it to the reach check, which refuses the frame naming it."""


def chord_outliers(markers: np.ndarray, s_markers: np.ndarray, slack: float) -> tuple[int, ...]:
    """Indices of the markers that fail the chord test (see the module docstring).

    Parameters
    ----------
    markers : ndarray, shape (K, 3)
        Positions (m); NaN rows are missing (never outliers).
    s_markers : ndarray, shape (K,)
        Arc lengths (m) of the markers, increasing.
    slack : float
        What a chord may exceed its arc by (m) before the pair fails.

    Returns
    -------
    tuple of int
        The outliers, in increasing order; empty for a consistent frame.

    Raises
    ------
    MeasurementError
        More than half of the seen markers fail: the arc lengths or units do not fit the
        markers at all (the message names the worst pair).
    """
    if _consecutive_pass(markers, s_markers, slack):
        return ()
    with np.errstate(over="ignore", invalid="ignore"):  # absurd values: the reach check's
        return _drop_outliers(markers, s_markers, slack)


def _consecutive_pass(markers: np.ndarray, s_markers: np.ndarray, slack: float) -> bool:
    """Whether every pair of consecutive seen markers passes (missing rows skipped: the pair
    across them is checked). Plain Python: for a dozen markers several times faster than numpy's
    per-call overhead, and this runs on every frame of a stream."""
    prev: tuple[float, float, float, float] | None = None
    for (x, y, z), sk in zip(markers.tolist(), s_markers.tolist(), strict=True):
        if x != x:  # NaN: a missing marker
            continue
        if prev is not None:
            dx, dy, dz = x - prev[0], y - prev[1], z - prev[2]
            limit = sk - prev[3] + slack
            if dx * dx + dy * dy + dz * dz > limit * limit:  # overflow: inf, no exception
                return False
        prev = (x, y, z, sk)
    return True


def _drop_outliers(markers: np.ndarray, s_markers: np.ndarray, slack: float) -> tuple[int, ...]:
    """:func:`chord_outliers` of a frame whose consecutive markers failed the quick test."""
    seen = np.flatnonzero(~np.isnan(markers[:, 0]))
    if seen.size < 2:
        return ()
    p, s = markers[seen], s_markers[seen]
    excess = np.sqrt(np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=2))
    excess -= np.abs(s[:, None] - s[None, :]) + slack  # > 0: the pair fails
    keep = np.ones(seen.size, dtype=bool)
    dropped: list[int] = []
    while True:
        idx = np.flatnonzero(keep)
        consecutive = excess[idx[:-1], idx[1:]] > 0
        if not consecutive.any():
            break
        if 2 * (len(dropped) + 1) > seen.size:
            j = int(np.argmax(excess[idx[:-1], idx[1:]]))
            a, b = int(seen[idx[j]]), int(seen[idx[j + 1]])
            gap = excess[idx[j], idx[j + 1]] + abs(s[idx[j + 1]] - s[idx[j]]) + slack
            raise MeasurementError(
                f"markers: more than half of the {seen.size} seen markers are farther apart "
                f"than the backbone allows (markers {a} and {b}: {1e3 * gap:.1f} mm apart, "
                f"arc lengths {1e3 * s_markers[a]:.1f} and {1e3 * s_markers[b]:.1f} mm); "
                "check s_markers, the marker order and the units (m)"
            )
        failing = excess[np.ix_(idx, idx)] > 0
        fails = failing.sum(axis=1)
        # most failing pairs; ties (two markers failing only with each other, e.g. at an end)
        # the one farther from where the markers it passes with put it
        off = _deviation(p[idx], s[idx], failing)
        worst = np.lexsort((off, fails))[-1]
        keep[idx[worst]] = False
        dropped.append(int(seen[idx[worst]]))
    return tuple(sorted(dropped))


def _deviation(p: np.ndarray, s: np.ndarray, failing: np.ndarray) -> np.ndarray:
    """Per marker ``(n,)``, m: its distance from the line through the two markers nearest
    to it in arc length among those it passes with (``failing (n, n)``: the pairs that fail),
    evaluated at its arc length; 0 where fewer than two are left."""
    n = len(s)
    out = np.zeros(n)
    for c in range(n):
        ok = np.flatnonzero(~failing[c] & (np.arange(n) != c))
        if ok.size < 2:
            continue
        a, b = ok[np.argsort(np.abs(s[ok] - s[c]), kind="stable")[:2]]
        t = (s[c] - s[a]) / (s[b] - s[a])
        out[c] = float(np.linalg.norm(p[c] - (p[a] + t * (p[b] - p[a]))))
    return out

"""The seed paper's profile error ("RMSE") and the true RMS, as training and validation use
them (floats over a whole set, N/m)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ctcr_est.errors import MeasurementError

__all__ = ["mean_profile_error", "mean_profile_rms", "profile_error", "profile_rms"]


def _diff(pred: Any, target: Any) -> np.ndarray:
    p = np.asarray(pred, dtype=float)
    t = np.asarray(target, dtype=float)
    if p.shape != t.shape or p.ndim < 2:
        raise MeasurementError(
            f"pred and target must have the same shape (..., n_s, c), got {p.shape} and {t.shape}"
        )
    d = p - t
    if not np.isfinite(d).all():
        raise MeasurementError("pred or target holds non-finite values")
    return d


def mean_profile_error(pred: Any, target: Any) -> float:
    """The paper's "RMSE": mean over samples and grid points of the Euclidean error norm.

    ``E = 1/N sum_k 1/I sum_i ||pred_k(i) - target_k(i)||_2``: the mean over the set of
    :func:`ctcr_est.metrics.profile_error` (which gives one value per sample).

    Parameters
    ----------
    pred, target : array_like, shape (n, n_s, c) or (n_s, c)
        Profiles in N/m.

    Returns
    -------
    float, N/m
    """
    d = _diff(pred, target)
    return float(np.sqrt((d * d).sum(-1)).mean())


def mean_profile_rms(pred: Any, target: Any) -> float:
    """True root-mean-square of the error norm, ``sqrt(mean ||pred - target||^2)`` (N/m).

    Same shapes as :func:`mean_profile_error`.
    """
    d = _diff(pred, target)
    return float(np.sqrt((d * d).sum(-1).mean()))


profile_error = mean_profile_error
"""Old name of :func:`mean_profile_error` (kept for scripts that import it from ``learn``)."""
profile_rms = mean_profile_rms
"""Old name of :func:`mean_profile_rms`."""

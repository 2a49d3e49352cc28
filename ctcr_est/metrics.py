"""Error measures of force profiles (all in SI: N/m for profiles, N, m).

``profile_error`` is the seed paper's "RMSE": the mean over samples of the Euclidean norm of the
difference of two profiles (N/m). The resultant force and the force centroid are the quantities
marker data determine well even when the profile's shape is ill-posed.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import simpson

from .errors import CtcrError

__all__ = ["profile_error", "profile_rms", "resultant_force", "force_centroid"]


def _check(name: str, a: np.ndarray) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim < 2:
        raise CtcrError(f"{name} must have shape (..., n, d), got {arr.shape}")
    return arr


def profile_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Mean over the samples of ``|estimate - truth|`` (N/m), the seed paper's metric.

    Parameters
    ----------
    estimate, truth : ndarray, shape (..., n, d)
        Profiles (``d`` = 2 body components or 3 world components).

    Returns
    -------
    ndarray, shape (...)
    """
    a, b = _check("estimate", estimate), _check("truth", truth)
    if a.shape != b.shape:
        raise CtcrError(f"estimate shape {a.shape} != truth shape {b.shape}")
    return np.linalg.norm(a - b, axis=-1).mean(axis=-1)


def profile_rms(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """True root-mean-square over samples of ``|estimate - truth|`` (N/m), shape (...)."""
    a, b = _check("estimate", estimate), _check("truth", truth)
    if a.shape != b.shape:
        raise CtcrError(f"estimate shape {a.shape} != truth shape {b.shape}")
    return np.sqrt((np.linalg.norm(a - b, axis=-1) ** 2).mean(axis=-1))


def resultant_force(s: np.ndarray, profile: np.ndarray) -> np.ndarray:
    """Integral of the profile over ``s`` (Simpson's rule).

    Parameters
    ----------
    s : ndarray, shape (..., n)
        Arc lengths (m).
    profile : ndarray, shape (..., n, d)
        Force density (N/m), world-frame vectors for a physical resultant.

    Returns
    -------
    ndarray, shape (..., d)
        Resultant force (N).
    """
    s = np.asarray(s, dtype=float)
    f = _check("profile", profile)
    if s.ndim == 1:
        return simpson(f, x=s, axis=-2)
    return simpson(f, x=np.broadcast_to(s[..., :, None], f.shape), axis=-2)


def force_centroid(s: np.ndarray, profile: np.ndarray) -> np.ndarray:
    """Arc length of the force's centroid: ``int s |f| ds / int |f| ds`` (m), shape (...).

    A profile that is zero everywhere has no centroid: NaN is returned for it (and only then).
    """
    s = np.asarray(s, dtype=float)
    mag = np.linalg.norm(_check("profile", profile), axis=-1)
    x = s if s.ndim == 1 else np.broadcast_to(s, mag.shape)
    total = simpson(mag, x=x, axis=-1)
    moment = simpson(mag * s, x=x, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, moment / np.where(total > 0, total, 1.0), np.nan)

"""Training statistics of inputs and targets (:class:`Normalization`), and the check that
standardised network inputs are finite (:func:`check_features`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ctcr_est.errors import MeasurementError

__all__ = ["Normalization", "check_features"]


@dataclass(frozen=True, eq=False)
class Normalization:
    """Training statistics of inputs and targets.

    Attributes
    ----------
    x_mean, x_std : np.ndarray, shape (d,)
        Mean and standard deviation of the encoded input (constant features get std 1).
    y_mean : np.ndarray, shape (P,)
        Mean of the flat target profile (N/m).
    y_scale : float
        Root-mean-square of the centred target (N/m), one value for all entries.
    """

    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_scale: float

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray) -> Normalization:
        """Statistics of ``x (n, d)`` and ``y (n, P)``."""
        x_mean = x.mean(axis=0)
        x_std = x.std(axis=0)
        tiny = 1e-9 * np.maximum(1.0, np.abs(x_mean))
        x_std = np.where(x_std > tiny, x_std, 1.0)
        y_mean = y.mean(axis=0)
        y_scale = float(np.sqrt(np.mean((y - y_mean) ** 2)))
        if not y_scale > 1e-12:
            y_scale = 1.0
        return cls(x_mean, x_std, y_mean, y_scale)

    def x(self, x: np.ndarray) -> np.ndarray:
        """Standardise inputs ``(n, d)``; subnormal-sized entries (< 1e-30) are set to 0."""
        z = (x - self.x_mean) / self.x_std
        z[np.abs(z) < 1e-30] = 0.0  # float32 subnormals slow the matrix products down
        return z

    def y(self, y: np.ndarray) -> np.ndarray:
        """Standardise targets ``(n, P)`` (N/m -> dimensionless)."""
        return (y - self.y_mean) / self.y_scale

    def y_inverse(self, z: np.ndarray) -> np.ndarray:
        """Standardised outputs ``(..., P)`` back to N/m."""
        return z * self.y_scale + self.y_mean


def check_features(x: np.ndarray, limit: float = np.inf) -> None:
    """Raise when encoded inputs overflow (markers absurdly far from the robot, e.g. 1e300);
    ``limit``: the largest magnitude the network's dtype holds."""
    ok = np.isfinite(x) & (np.abs(x) < limit)
    if not ok.all():
        row = int(np.argwhere(~np.atleast_2d(ok))[0][0])
        raise MeasurementError(
            f"markers of sample {row} give non-finite network inputs: they lie absurdly far "
            "from the robot (check units: metres, and the registration to the base frame)"
        )

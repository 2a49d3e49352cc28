"""The joint configuration ``q = (alpha_1..alpha_m, beta_1..beta_m)`` of a concentric tube robot."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._checks import finite_vector
from .errors import ConfigurationError

__all__ = ["Configuration"]


@dataclass(frozen=True)
class Configuration:
    """Rotations and translations of the tube bases.

    Parameters
    ----------
    alpha : sequence of float, shape (m,)
        Rotation of tube i about the base z axis (rad, right-handed).
    beta : sequence of float, shape (m,)
        Translation (m), ``beta_i <= 0``: where tube i's proximal end sits behind the base plate.

    Whether the configuration keeps the tubes nested depends on the tube lengths and is checked by
    :meth:`ctcr_est.Robot.check_configuration` (every solver calls it).
    """

    alpha: tuple[float, ...]
    beta: tuple[float, ...]

    def __post_init__(self) -> None:
        alpha = finite_vector("q.alpha", self.alpha)
        beta = finite_vector("q.beta", self.beta)
        if alpha.shape != beta.shape:
            raise ConfigurationError(f"q.alpha has {alpha.size} entries but q.beta has {beta.size}")
        if alpha.size < 1:
            raise ConfigurationError("q needs at least one tube, got alpha=()")
        for i, b in enumerate(beta):
            if b > 0.0:
                raise ConfigurationError(f"q.beta[{i}] must be <= 0 m, got {float(b)!r}")
        object.__setattr__(self, "alpha", tuple(float(a) for a in alpha))
        object.__setattr__(self, "beta", tuple(float(b) for b in beta))

    @property
    def n_tubes(self) -> int:
        """Number of tubes ``m``."""
        return len(self.alpha)

    def as_vector(self) -> np.ndarray:
        """``(alpha_1..alpha_m, beta_1..beta_m)`` as an array of shape (2m,)."""
        return np.array(self.alpha + self.beta)

    @classmethod
    def from_vector(cls, q: Sequence[float] | np.ndarray) -> Configuration:
        """Inverse of :meth:`as_vector`; ``q`` has shape (2m,)."""
        vec = finite_vector("q", q)
        if vec.size % 2 or vec.size == 0:
            raise ConfigurationError(f"q must have 2m entries (alpha then beta), got {vec.size}")
        m = vec.size // 2
        return cls(alpha=tuple(vec[:m]), beta=tuple(vec[m:]))

    @classmethod
    def coerce(cls, q: Any) -> Configuration:
        """Accept a Configuration or a flat (2m,) vector."""
        if isinstance(q, Configuration):
            return q
        return cls.from_vector(q)

    def relative_rotations(self) -> np.ndarray:
        """``alpha_i - alpha_1`` wrapped to ``(-pi, pi]`` (rad), shape (m,)."""
        rel = np.asarray(self.alpha) - self.alpha[0]
        return np.pi - np.mod(np.pi - rel, 2.0 * np.pi)

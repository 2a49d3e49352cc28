"""The tracker's options: :class:`TrackerOptions` and the candidates of ``process_noise="auto"``."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from .kalman import PROFILE_DIM

__all__ = ["PROCESS_NOISE_GRID", "TrackerOptions"]

_MODELS = ("random_walk", "constant_velocity")
_STRUCTURES = ("auto", "dense", "decoupled")

PROCESS_NOISE_GRID = tuple(float(v) for v in np.geomspace(1e-3, 1e3, 13))
"""Factors on ``TrackerOptions.process_noise`` tried by ``run(..., process_noise="auto")``."""


@dataclass(frozen=True)
class TrackerOptions:
    """Options of :class:`ForceTracker` (frozen; unknown keys are an error).

    Attributes
    ----------
    model : {"random_walk", "constant_velocity"}
        Motion model of the profile.
    process_noise : float
        Spectral density ``q`` of the process noise, > 0: (N/m)^2/s for the random walk (the
        profile's variance grows by ``q`` per second), (N/m)^2/s^3 for constant velocity.
    process_length : float
        Correlation length of the process noise along the profile, as a fraction of S
        (squared-exponential kernel); 0 (default) makes the 50 samples independent.
    initial_std : float
        Prior standard deviation of the profile before the first frame (N/m), > 0.
    initial_velocity_std : float
        Prior standard deviation of its rate (N/m/s), > 0; constant velocity only.
    gate_probability : float or None
        Chi-square probability of the innovation gate, in (0, 1); ``None`` disables gating.
    max_gated_run : int
        After this many gated frames in a row the next frame is accepted (flagged ``forced``)
        with the covariance reset to the prior, so the filter re-acquires a changed load.
    structure : {"auto", "dense", "decoupled"}
        Filter implementation (see :mod:`ctcr_est.tracker.kalman`); ``"auto"`` takes
        ``"decoupled"`` when the measurement covariance is constant, else ``"dense"``.
    max_smoother_bytes : int
        Memory the dense smoother may use for stored covariances (bytes).
    max_missing_fraction : float
        :meth:`ForceTracker.run` raises when more than this fraction of the frames gave no
        estimate (a marker layout, unit or frame the estimator cannot use), naming the most
        common reasons, instead of returning a profile that is mostly the prior. In [0, 1].
    adapt_process_noise : bool
        Live frames (:meth:`ForceTracker.step`, ``stream``) adapt the process noise, starting
        from ``process_noise``, so that the filter's innovations stay white
        (:class:`~ctcr_est.tracker.force_tracker.WhiteningAdapter`; offline, ``run`` chooses it
        with ``process_noise="auto"`` instead). Default False.
    smoother_noise_ratio : float
        With ``run(..., smooth=True, process_noise="auto")``, the RTS smoother's pass runs at
        this fraction of the chosen (white-innovation) process noise, > 0; 1 smooths at the
        filter's value. The white point is where a filter's gain is right for errors that are
        white from frame to frame; a learned estimator's errors persist, the filter then also
        follows part of them, and a smoother, which sees the future frames too, does better
        with less: on validation recordings (0.1-1 mm noise, contacts along d1 and turning,
        ``docs/benchmarks.md``) its error was lowest at 0.2-0.3 times the white point. A
        process noise given as a number is used by filter and smoother alike.
    """

    model: str = "random_walk"
    process_noise: float = 0.01
    process_length: float = 0.0
    initial_std: float = 2.0
    initial_velocity_std: float = 1.0
    gate_probability: float | None = 0.9999
    max_gated_run: int = 12
    structure: str = "auto"
    max_smoother_bytes: int = 1 << 30
    max_missing_fraction: float = 0.5
    adapt_process_noise: bool = False
    smoother_noise_ratio: float = 0.2

    def __post_init__(self) -> None:
        if self.model not in _MODELS:
            raise ConfigurationError(f"tracker model must be one of {_MODELS}, got {self.model!r}")
        if self.structure not in _STRUCTURES:
            raise ConfigurationError(
                f"tracker structure must be one of {_STRUCTURES}, got {self.structure!r}"
            )
        for name in (
            "process_noise",
            "initial_std",
            "initial_velocity_std",
            "smoother_noise_ratio",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigurationError(f"tracker {name} must be a number, got {value!r}")
            if not (math.isfinite(value) and value > 0):
                raise ConfigurationError(f"tracker {name} must be finite and > 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        pl = self.process_length
        if isinstance(pl, bool) or not isinstance(pl, (int, float)) or not (0 <= pl < math.inf):
            raise ConfigurationError(f"tracker process_length must be >= 0, got {pl!r}")
        object.__setattr__(self, "process_length", float(pl))
        gp = self.gate_probability
        if gp is not None:
            if isinstance(gp, bool) or not isinstance(gp, (int, float)) or not 0.0 < gp < 1.0:
                raise ConfigurationError(
                    f"tracker gate_probability must be in (0, 1) or None, got {gp!r}"
                )
            object.__setattr__(self, "gate_probability", float(gp))
        mf = self.max_missing_fraction
        if isinstance(mf, bool) or not isinstance(mf, (int, float)) or not 0.0 <= mf <= 1.0:
            raise ConfigurationError(f"tracker max_missing_fraction must be in [0, 1], got {mf!r}")
        object.__setattr__(self, "max_missing_fraction", float(mf))
        if not isinstance(self.adapt_process_noise, bool):
            raise ConfigurationError(
                "tracker adapt_process_noise must be true or false, got "
                f"{self.adapt_process_noise!r}"
            )
        for name in ("max_gated_run", "max_smoother_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigurationError(f"tracker {name} must be an integer >= 1, got {value!r}")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], origin: str = "tracker") -> TrackerOptions:
        """Options from a mapping (e.g. a TOML table); unknown keys raise naming ``origin``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigurationError(
                f"{origin}: unknown tracker option(s) {sorted(unknown)}; known: {sorted(known)}"
            )
        return cls(**dict(data))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-serialisable)."""
        return dataclasses.asdict(self)

    @property
    def gate_threshold(self) -> float:
        """Squared Mahalanobis distance above which a frame is gated (inf without gating)."""
        if self.gate_probability is None:
            return math.inf
        from scipy.stats import chi2

        return float(chi2.ppf(self.gate_probability, PROFILE_DIM))

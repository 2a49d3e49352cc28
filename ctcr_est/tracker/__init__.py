"""Kalman tracking of force profiles over a marker stream: :class:`ForceTracker`.

The state is the flattened body-frame profile ``x = f_body.ravel()`` (:data:`PROFILE_DIM` = 100
entries, index ``2 j + c`` for sample ``j`` of ``linspace(0, S, N_PROFILE)`` and component ``c``
in ``(fx, fy)``), in N/m; the constant-velocity model appends its rate of change (N/m/s), 200
states. Every frame, the estimator's profile is the measurement (``H = [I 0]``) with the
estimator's measurement noise covariance ``R`` (100 x 100, (N/m)^2). The result of a recording
is a :class:`TrackedProfile`: ``times (T,)``, ``mean``/``std (T, 50, 2)`` N/m.

Modules, by job:

:mod:`~ctcr_est.tracker.kalman`
    the Kalman core: process-noise models, the dense (filterpy) and decoupled filters, their
    RTS smoothers, measurement-covariance checks;
:mod:`~ctcr_est.tracker.options`
    :class:`TrackerOptions` and :data:`PROCESS_NOISE_GRID`;
:mod:`~ctcr_est.tracker.tracked`
    the results: :class:`FrameFlags`, :class:`StepResult`, :class:`TrackedProfile` and its file;
:mod:`~ctcr_est.tracker.force_tracker`
    :class:`ForceTracker` (gating, missing frames, ``step``/``stream``/``run``,
    ``process_noise="auto"`` by :func:`innovation_whiteness`, the online
    :class:`WhiteningAdapter`, ``check_recording``) and the :class:`ProfileEstimator` protocol.
"""

from __future__ import annotations

from ..estimate import N_PROFILE
from .force_tracker import (
    CovarianceSource,
    ForceTracker,
    ProfileEstimator,
    WhiteningAdapter,
    innovation_whiteness,
)
from .kalman import PROFILE_DIM
from .options import PROCESS_NOISE_GRID, TrackerOptions
from .tracked import FrameFlags, StepResult, TrackedProfile

N_SAMPLES = N_PROFILE
"""The old spelling of :data:`ctcr_est.estimate.N_PROFILE` (50), kept so that
``from ctcr_est.tracker import N_SAMPLES`` still works."""

__all__ = [
    "N_SAMPLES",
    "PROCESS_NOISE_GRID",
    "PROFILE_DIM",
    "CovarianceSource",
    "FrameFlags",
    "ForceTracker",
    "ProfileEstimator",
    "StepResult",
    "TrackedProfile",
    "TrackerOptions",
    "WhiteningAdapter",
    "innovation_whiteness",
]

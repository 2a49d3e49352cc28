"""Kalman tracking of force profiles over a marker stream: :class:`ForceTracker`.

The state is the flattened body-frame profile ``x = f_body.ravel()`` (100 entries, index
``2 j + c`` for sample ``j`` of ``linspace(0, S, 50)`` and component ``c`` in ``(fx, fy)``), in
N/m; the constant-velocity model appends its rate of change (N/m/s), 200 states. Every frame,
the estimator's profile is the measurement (``H = [I 0]``) with the estimator's measurement
noise covariance ``R`` (100 x 100, (N/m)^2).

Models (continuous white noise, so variable frame intervals ``dt`` work):

``"random_walk"``
    ``x_{k+1} = x_k + w``, ``Q = q dt C``; ``q = process_noise`` in (N/m)^2/s.
``"constant_velocity"``
    ``F = [[I, dt I], [0, I]]``, ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) C``;
    ``q = process_noise`` in (N/m)^2/s^3 (the spectral density of the profile's acceleration).

``C`` (100 x 100) is the spatial correlation of the process noise along the profile: the identity
by default, or a squared-exponential kernel of length ``process_length`` (a fraction of S) with
``fx`` and ``fy`` independent. The prior at the first frame is ``x = 0`` with covariance
``initial_std^2 C`` (and ``initial_velocity_std^2 C`` for the velocity).

Two implementations give the same numbers (the tests check it to 1e-8):

``"dense"``
    A :class:`filterpy.kalman.KalmanFilter` with its generic ``predict(F, Q)`` and
    ``update(z, R)`` (100 x 100 or 200 x 200 matrix work per frame, about 0.7 ms or 2.6 ms on one
    core). It is the only choice when ``R`` changes from frame to frame (hybrid estimates with a
    Laplace band).
``"decoupled"``
    When ``R`` is constant (a learned estimator's validation residual covariance), ``C`` and
    ``R`` are diagonalised together once: with ``C = L L^T`` and ``L^-1 R L^-T = U D U^T`` the
    modal coordinates ``a = (L U)^-1 x`` see process noise ``~ I`` and measurement noise ``D``
    (diagonal), so the filter splits exactly into 100 independent scalar (random walk) or 2 x 2
    (constant velocity) filters: one 100 x 100 matrix-vector product per frame for the
    measurement, one for the mean and one for the variances (tens of microseconds).
    ``structure="auto"`` (default) picks it whenever ``R`` is constant.

Outliers: a frame whose innovation ``y = z - H x`` has a squared Mahalanobis distance
``y^T S^-1 y`` above the chi-square quantile ``gate_probability`` (100 degrees of freedom) is
*gated*: predict only, flagged. After ``max_gated_run`` gated frames in a row the next frame is
accepted anyway (flagged ``forced``) with the covariance reset to the prior (the mean is kept),
so a real sudden change of the load cannot lock the filter out: it re-acquires in one frame. Frames without an estimate (every marker missing, the estimator raised, a non-finite
profile) are *missing*: predict only, counted, the reason logged (level INFO; unexpected
exception types at WARNING, once per type). Nothing raised by the estimator stops a stream.

Smoothing: :meth:`ForceTracker.run` with ``smooth=True`` runs a Rauch-Tung-Striebel pass over the
whole recording with each step's own ``F`` and ``Q``. The decoupled smoother stores 1 or 3
numbers per mode per frame; the dense one stores a full covariance per frame (``T d^2`` floats)
and refuses recordings that would need more than ``max_smoother_bytes``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from ._checks import check_marker_reach, positive_float
from ._io import atomic_savez
from ._parallel import progress_bar
from .configuration import Configuration
from .errors import ConfigurationError, CtcrError, DataFileError, MeasurementError
from .estimate import ForceEstimate
from .mocap.sources import MarkerSource
from .mocap.trajectory import MarkerTrajectory

__all__ = [
    "N_SAMPLES",
    "PROFILE_DIM",
    "FrameFlags",
    "ForceTracker",
    "ProfileEstimator",
    "StepResult",
    "TrackedProfile",
    "TrackerOptions",
]

logger = logging.getLogger(__name__)

N_SAMPLES = 50
"""Samples of the force profile along ``linspace(0, S, 50)``."""
PROFILE_DIM = 2 * N_SAMPLES
"""Length of the flattened body-frame profile ``f_body.ravel()``."""

_MODELS = ("random_walk", "constant_velocity")
_STRUCTURES = ("auto", "dense", "decoupled")
_TRACKED_FORMAT = "ctcr-est/tracked-profile"
_TRACKED_VERSION = 1

CovarianceSource = np.ndarray | Callable[[ForceEstimate], np.ndarray] | str


# ---------------------------------------------------------------------------------- protocol
@runtime_checkable
class ProfileEstimator(Protocol):
    """What the tracker needs from an estimator (``ctcr_est.Estimator`` or any other object).

    Attributes
    ----------
    measurement_covariance : ndarray, shape (100, 100), or callable
        Measurement noise covariance of the flattened body-frame profile
        ``estimate.f_body.ravel()`` ((N/m)^2, index ``2 j + c``). Either a constant array (a
        learned estimator's validation residual covariance; enables the fast decoupled filter)
        or a method ``measurement_covariance(estimate) -> ndarray (100, 100)`` evaluated per
        frame (e.g. from the Laplace covariance of a hybrid estimate).
    """

    measurement_covariance: Any

    def estimate(self, markers: np.ndarray, q: Configuration) -> ForceEstimate:
        """Estimate the profile from ``markers (K, 3)`` m (NaN rows missing) at ``q``.

        Raises :class:`ctcr_est.MeasurementError` (or another :class:`ctcr_est.CtcrError`) when
        the frame admits no estimate; the tracker treats that frame as missing.
        """
        ...


# ---------------------------------------------------------------------------------- options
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
        Filter implementation (see the module docstring); ``"auto"`` takes ``"decoupled"`` when
        the measurement covariance is constant, else ``"dense"``.
    max_smoother_bytes : int
        Memory the dense smoother may use for stored covariances (bytes).
    max_missing_fraction : float
        :meth:`ForceTracker.run` raises when more than this fraction of the frames gave no
        estimate (a marker layout, unit or frame the estimator cannot use), naming the most
        common reasons, instead of returning a profile that is mostly the prior. In [0, 1].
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

    def __post_init__(self) -> None:
        if self.model not in _MODELS:
            raise ConfigurationError(f"tracker model must be one of {_MODELS}, got {self.model!r}")
        if self.structure not in _STRUCTURES:
            raise ConfigurationError(
                f"tracker structure must be one of {_STRUCTURES}, got {self.structure!r}"
            )
        for name in ("process_noise", "initial_std", "initial_velocity_std"):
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


# ---------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class FrameFlags:
    """What happened to one frame.

    Attributes
    ----------
    missing : bool
        No estimate this frame (predict only); ``reason`` says why.
    gated : bool
        The estimate failed the innovation gate (predict only).
    forced : bool
        The estimate failed the gate but was accepted after ``max_gated_run`` gated frames, with
        the covariance reset to the prior (re-acquisition).
    reason : str
        Why the frame was missing or gated; ``""`` for an accepted frame.
    mahalanobis_sq : float
        Squared Mahalanobis distance of the innovation; NaN when there was no estimate.
    latency_s : float
        Wall time of the estimator call (s); 0 when it was not called.
    estimate : ForceEstimate or None
        The estimator's output, when there was one.
    """

    missing: bool = False
    gated: bool = False
    forced: bool = False
    reason: str = ""
    mahalanobis_sq: float = float("nan")
    latency_s: float = 0.0
    estimate: ForceEstimate | None = None


class StepResult(NamedTuple):
    """Output of :meth:`ForceTracker.step`: unpacks as ``mean, std, flags``.

    Attributes
    ----------
    mean, std : ndarray, shape (50, 2)
        Filtered body-frame profile and its one-sigma band (N/m), after this frame.
    flags : FrameFlags
    """

    mean: np.ndarray
    std: np.ndarray
    flags: FrameFlags


@dataclass(frozen=True)
class TrackedProfile:
    """A tracked force profile over a recording.

    Attributes
    ----------
    times : ndarray, shape (T,)
        Frame times (s).
    mean, std : ndarray, shape (T, 50, 2)
        Body-frame profile and its one-sigma band (N/m) on ``linspace(0, S, 50)``: filtered,
        or RTS-smoothed when ``smoothed`` is True.
    gated, missing : ndarray of bool, shape (T,)
        Frames whose estimate failed the gate / frames without an estimate (both predict only).
    raw : ndarray, shape (T, 50, 2)
        The per-frame estimates (N/m); all NaN on frames without one (``missing``). These NaN
        are the only non-finite values of the object (besides ``mahalanobis_sq``).
    latency_s : ndarray, shape (T,)
        Wall time of each frame's estimator call (s); 0 where it was not called.
    mahalanobis_sq : ndarray, shape (T,)
        Squared Mahalanobis distance of each innovation; NaN on missing frames.
    metadata : dict
        Options, structure, counts (``n_missing``, ``n_gated``, ``n_forced``), timing
        (``estimator_s``, ``filter_s``, ``smoother_s``), the estimator's name and mode.
    smoothed : bool
        True when ``mean``/``std`` are RTS-smoothed.
    filtered_mean, filtered_std : ndarray, shape (T, 50, 2), optional
        The causal (filtered) profile and band when ``smoothed``; None otherwise.
    s : ndarray, shape (T, 50), optional
        Profile arc lengths of each frame (m), when the estimator gives its frames.
    f_world : ndarray, shape (T, 50, 3), optional
        ``mean`` in the base frame (N/m), rotated by the robot's unloaded frames at each frame's
        configuration (:meth:`Estimator.profile_frames`); with ``s``, the source of
        :attr:`resultant` and :attr:`centroid`.
    q : ndarray, shape (T, 2m), optional
        The configuration used at each frame (rad, m).
    """

    times: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    gated: np.ndarray
    missing: np.ndarray
    raw: np.ndarray
    latency_s: np.ndarray
    mahalanobis_sq: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    smoothed: bool = False
    filtered_mean: np.ndarray | None = None
    filtered_std: np.ndarray | None = None
    s: np.ndarray | None = None
    f_world: np.ndarray | None = None
    q: np.ndarray | None = None

    def __len__(self) -> int:
        """Number of frames ``T``."""
        return int(self.times.shape[0])

    @property
    def resultant(self) -> np.ndarray | None:
        """Base-frame resultant of the tracked profile per frame (N), ``(T, 3)``; None without
        ``f_world``."""
        if self.f_world is None or self.s is None:
            return None
        from .metrics import resultant_force

        return resultant_force(self.s, self.f_world)

    @property
    def centroid(self) -> np.ndarray | None:
        """Arc length of the tracked force's centroid per frame (m), ``(T,)``; NaN for a zero
        profile; None without ``f_world``."""
        if self.f_world is None or self.s is None:
            return None
        from .metrics import force_centroid

        return np.asarray(force_centroid(self.s, self.f_world), dtype=float)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write every array and the metadata (JSON) to ``path`` (``.npz``), atomically."""
        arrays: dict[str, Any] = {
            name: getattr(self, name)
            for name in (
                "times",
                "mean",
                "std",
                "gated",
                "missing",
                "raw",
                "latency_s",
                "mahalanobis_sq",
            )
        }
        if self.filtered_mean is not None and self.filtered_std is not None:
            arrays["filtered_mean"] = self.filtered_mean
            arrays["filtered_std"] = self.filtered_std
        for name in ("s", "f_world", "q"):
            if getattr(self, name) is not None:
                arrays[name] = getattr(self, name)
        if self.f_world is not None and self.s is not None:
            arrays["resultant"] = self.resultant
            arrays["centroid"] = self.centroid
        info = {
            "format": _TRACKED_FORMAT,
            "format_version": _TRACKED_VERSION,
            "smoothed": self.smoothed,
            "metadata": self.metadata,
        }
        try:
            arrays["info_json"] = np.array(json.dumps(info, allow_nan=False, default=_jsonable))
        except (TypeError, ValueError) as err:
            raise DataFileError(
                f"tracked-profile metadata is not JSON-serialisable: {err}"
            ) from err
        return atomic_savez(path, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TrackedProfile:
        """Read a file written by :meth:`save` (no pickles).

        Raises
        ------
        DataFileError
            Missing file, not an npz, missing keys, or another format/version.
        """
        import zipfile

        p = Path(path)
        if not p.is_file():
            raise DataFileError(f"tracked-profile file {str(p)!r} does not exist")
        keys = ("times", "mean", "std", "gated", "missing", "raw", "latency_s", "mahalanobis_sq")
        try:
            with np.load(p, allow_pickle=False) as data:
                missing = [k for k in (*keys, "info_json") if k not in data]
                if missing:
                    raise DataFileError(f"{p}: not a tracked-profile file, missing keys {missing}")
                arrays = {k: data[k] for k in keys}
                optional = ("filtered_mean", "filtered_std", "s", "f_world", "q")
                extra = {k: data[k] for k in optional if k in data}
                info = json.loads(str(data["info_json"]))
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
            if isinstance(err, DataFileError):
                raise
            raise DataFileError(f"{p}: cannot read as a tracked-profile .npz ({err})") from err
        if info.get("format") != _TRACKED_FORMAT or info.get("format_version") != _TRACKED_VERSION:
            raise DataFileError(
                f"{p}: format {info.get('format')!r} version {info.get('format_version')!r} is "
                f"not {_TRACKED_FORMAT!r} version {_TRACKED_VERSION}"
            )
        return cls(
            **arrays,
            metadata=dict(info.get("metadata") or {}),
            smoothed=bool(info.get("smoothed", False)),
            filtered_mean=extra.get("filtered_mean"),
            filtered_std=extra.get("filtered_std"),
            s=extra.get("s"),
            f_world=extra.get("f_world"),
            q=extra.get("q"),
        )


def _in_world(mean: np.ndarray, world: Any) -> dict[str, Any]:
    """``s`` and ``f_world`` of a body-frame ``mean (T, 50, 2)`` for the frames ``world``."""
    if world is None:
        return {}
    s, R = world
    return {"s": s, "f_world": np.einsum("tkij,tkj->tki", R[:, :, :, :2], mean)}


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


# ---------------------------------------------------------------------------------- models
def _spatial_correlation(length: float) -> np.ndarray:
    """``C`` (100, 100): squared-exponential over ``j / 49`` per component, or the identity."""
    if length == 0.0:
        return np.eye(PROFILE_DIM)
    u = np.linspace(0.0, 1.0, N_SAMPLES)
    k = np.exp(-0.5 * ((u[:, None] - u[None, :]) / length) ** 2)
    k += 1e-6 * np.eye(N_SAMPLES)  # keeps C positive definite for long correlation lengths
    return np.kron(k, np.eye(2))


def _check_covariance(name: str, R: Any) -> np.ndarray:
    """``R`` as a symmetric (100, 100) float array with a non-negative diagonal."""
    try:
        arr = np.asarray(R, dtype=float)
    except (TypeError, ValueError) as err:
        raise MeasurementError(f"{name} must be a numeric (100, 100) array: {err}") from err
    if arr.shape != (PROFILE_DIM, PROFILE_DIM):
        raise MeasurementError(f"{name} must have shape (100, 100), got {arr.shape}")
    if not np.isfinite(arr).all():
        i, j = np.argwhere(~np.isfinite(arr))[0]
        raise MeasurementError(f"{name}[{i}, {j}] must be finite, got {arr[i, j]!r}")
    diag = np.diag(arr)
    if (diag < 0).any():
        i = int(np.flatnonzero(diag < 0)[0])
        raise MeasurementError(f"{name}[{i}, {i}] must be >= 0 (N/m)^2, got {diag[i]!r}")
    scale = max(float(np.abs(arr).max()), 1e-300)
    asym = float(np.abs(arr - arr.T).max())
    if asym > 1e-8 * scale:
        raise MeasurementError(f"{name} must be symmetric, max |R - R^T| = {asym:.3g}")
    return 0.5 * (arr + arr.T)


class _Decoupled:
    """Exact modal decomposition for constant ``R`` (see the module docstring)."""

    def __init__(self, opts: TrackerOptions, C: np.ndarray, R: np.ndarray) -> None:
        self.cv = opts.model == "constant_velocity"
        self.q = opts.process_noise
        L = np.linalg.cholesky(C)
        Linv = np.linalg.inv(L)
        M = Linv @ R @ Linv.T
        d, U = np.linalg.eigh(0.5 * (M + M.T))
        tol = 1e-9 * max(float(np.abs(d).max()), 1e-300)
        if d.min() < -tol:
            raise MeasurementError(
                f"measurement covariance is not positive semi-definite (eigenvalue {d.min():.3g})"
            )
        self.D = np.clip(d, 0.0, None)
        self.T = L @ U  # x = T a
        self.Tinv = U.T @ Linv  # a = Tinv x
        self.T2 = self.T**2
        self.p0 = opts.initial_std**2
        self.pv0 = opts.initial_velocity_std**2
        self.reset()

    def reinflate(self) -> None:
        """Covariance back to the prior, mean kept (re-acquisition after a gated run)."""
        self.pxx = np.full(PROFILE_DIM, self.p0)
        if self.cv:
            self.pxv = np.zeros(PROFILE_DIM)
            self.pvv = np.full(PROFILE_DIM, self.pv0)

    def reset(self) -> None:
        n = PROFILE_DIM
        self.a = np.zeros(n)
        self.pxx = np.full(n, self.p0)
        if self.cv:
            self.v = np.zeros(n)
            self.pxv = np.zeros(n)
            self.pvv = np.full(n, self.pv0)

    def predict(self, dt: float) -> None:
        q = self.q
        if not self.cv:
            self.pxx = self.pxx + q * dt
            return
        self.a = self.a + dt * self.v
        pxx, pxv, pvv = self.pxx, self.pxv, self.pvv
        self.pxx = pxx + 2.0 * dt * pxv + dt * dt * pvv + q * dt**3 / 3.0
        self.pxv = pxv + dt * pvv + q * dt * dt / 2.0
        self.pvv = pvv + q * dt

    def innovation(self, z: np.ndarray, R: np.ndarray | None) -> tuple[Any, float]:
        y = self.Tinv @ z - self.a
        S = self.pxx + self.D
        return (y, S), float(np.dot(y * y, 1.0 / S))

    def log_det(self, state: tuple[np.ndarray, np.ndarray]) -> float:
        """log det of the innovation covariance (modal coordinates; a constant offset from
        the profile coordinates, the same for every process noise)."""
        return float(np.sum(np.log(state[1])))

    def update(self, state: tuple[np.ndarray, np.ndarray]) -> None:
        y, S = state
        kx = self.pxx / S
        self.a = self.a + kx * y
        if self.cv:
            kv = self.pxv / S
            self.v = self.v + kv * y
            self.pvv = self.pvv - self.pxv * kv
            self.pxv = self.pxv * self.D / S
        self.pxx = self.pxx * self.D / S

    def mean(self) -> np.ndarray:
        return self.T @ self.a

    def std(self) -> np.ndarray:
        return np.sqrt(self.T2 @ self.pxx)

    def snapshot(self) -> tuple[np.ndarray, ...]:
        if self.cv:
            return (self.a, self.v, self.pxx, self.pxv, self.pvv)
        return (self.a, self.pxx)

    def snapshot_bytes(self) -> int:
        return (5 if self.cv else 2) * PROFILE_DIM * 8

    def smooth(
        self, dts: np.ndarray, snaps: list[tuple[np.ndarray, ...]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """RTS over stored snapshots; ``dts[k]`` is the interval from frame k-1 to k."""
        n = len(snaps)
        means = np.empty((n, PROFILE_DIM))
        stds = np.empty((n, PROFILE_DIM))
        q = self.q
        if not self.cv:
            a_s, p_s = snaps[-1]
            means[-1], stds[-1] = self.T @ a_s, np.sqrt(self.T2 @ p_s)
            for k in range(n - 2, -1, -1):
                a_f, p_f = snaps[k]
                p_pred = p_f + q * dts[k + 1]
                g = p_f / p_pred
                a_s = a_f + g * (a_s - a_f)
                p_s = p_f + g * g * (p_s - p_pred)
                means[k], stds[k] = self.T @ a_s, np.sqrt(self.T2 @ p_s)
            return means, stds
        a_s, v_s, sxx, sxv, svv = snaps[-1]
        means[-1], stds[-1] = self.T @ a_s, np.sqrt(self.T2 @ sxx)
        for k in range(n - 2, -1, -1):
            a_f, v_f, fxx, fxv, fvv = snaps[k]
            dt = dts[k + 1]
            # predicted moments (F P F^T + Q) and mean
            pxx = fxx + 2.0 * dt * fxv + dt * dt * fvv + q * dt**3 / 3.0
            pxv = fxv + dt * fvv + q * dt * dt / 2.0
            pvv = fvv + q * dt
            a_p = a_f + dt * v_f
            det = pxx * pvv - pxv * pxv
            # C_f F^T = [[fxx + dt fxv, fxv], [fxv + dt fvv, fvv]]; G = C_f F^T Pp^-1
            m11, m12 = fxx + dt * fxv, fxv
            m21, m22 = fxv + dt * fvv, fvv
            g11 = (m11 * pvv - m12 * pxv) / det
            g12 = (-m11 * pxv + m12 * pxx) / det
            g21 = (m21 * pvv - m22 * pxv) / det
            g22 = (-m21 * pxv + m22 * pxx) / det
            da, dv = a_s - a_p, v_s - v_f
            a_s = a_f + g11 * da + g12 * dv
            v_s = v_f + g21 * da + g22 * dv
            # P_s = P_f + G (P_s+1 - P_pred) G^T
            exx, exv, evv = sxx - pxx, sxv - pxv, svv - pvv
            t11 = g11 * exx + g12 * exv
            t12 = g11 * exv + g12 * evv
            t21 = g21 * exx + g22 * exv
            t22 = g21 * exv + g22 * evv
            sxx = fxx + t11 * g11 + t12 * g12
            sxv = fxv + t11 * g21 + t12 * g22
            svv = fvv + t21 * g21 + t22 * g22
            means[k], stds[k] = self.T @ a_s, np.sqrt(self.T2 @ np.clip(sxx, 0.0, None))
        return means, stds


class _Dense:
    """A :class:`filterpy.kalman.KalmanFilter` with column state ``x (d, 1)``."""

    def __init__(self, opts: TrackerOptions, C: np.ndarray, R: np.ndarray | None) -> None:
        from filterpy.kalman import KalmanFilter

        self.cv = opts.model == "constant_velocity"
        self.q = opts.process_noise
        self.C = C
        n = PROFILE_DIM
        self.d = 2 * n if self.cv else n
        self.kf = KalmanFilter(dim_x=self.d, dim_z=n)
        self.kf.H = np.hstack([np.eye(n), np.zeros((n, self.d - n))])
        self.kf.R = np.eye(n) if R is None else R  # used when a frame brings no R of its own
        self.P0 = C * opts.initial_std**2
        if self.cv:
            self.P0 = np.block(
                [[self.P0, np.zeros((n, n))], [np.zeros((n, n)), C * opts.initial_velocity_std**2]]
            )
        self._F_rw = np.eye(n)
        self.reset()

    def reinflate(self) -> None:
        """Covariance back to the prior, mean kept (re-acquisition after a gated run)."""
        self.kf.P = self.P0.copy()

    def reset(self) -> None:
        self.kf.x = np.zeros((self.d, 1))
        self.kf.P = self.P0.copy()

    def FQ(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        q, C = self.q, self.C
        if not self.cv:
            return self._F_rw, (q * dt) * C
        n = PROFILE_DIM
        eye = np.eye(n)
        F = np.block([[eye, dt * eye], [np.zeros((n, n)), eye]])
        Q = q * np.block([[dt**3 / 3.0 * C, dt * dt / 2.0 * C], [dt * dt / 2.0 * C, dt * C]])
        return F, Q

    def predict(self, dt: float) -> None:
        F, Q = self.FQ(dt)
        self.kf.predict(F=F, Q=Q)

    def innovation(self, z: np.ndarray, R: np.ndarray | None) -> tuple[Any, float]:
        # filterpy's update computes S^-1 once; a gated frame is rolled back to the prior.
        kf = self.kf
        x_prior, P_prior = kf.x.copy(), kf.P.copy()
        kf.update(z.reshape(PROFILE_DIM, 1), R=R)
        if kf.x.shape != (self.d, 1):  # the broadcasting pitfall of filterpy 2.0.0
            raise MeasurementError(f"internal: filter state has shape {kf.x.shape}")
        d2 = float(kf.mahalanobis**2)
        kf.x, kf.P = x_prior, P_prior
        return kf, d2

    def log_det(self, state: Any) -> float:
        """log det of the innovation covariance of the last :meth:`innovation`."""
        sign, value = np.linalg.slogdet(state.S)
        return float(value) if sign > 0 else math.inf

    def update(self, state: Any) -> None:
        kf = self.kf
        kf.x, kf.P = kf.x_post, kf.P_post

    def mean(self) -> np.ndarray:
        return self.kf.x[:PROFILE_DIM, 0].copy()

    def std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.kf.P)[:PROFILE_DIM], 0.0, None))

    def snapshot(self) -> tuple[np.ndarray, ...]:
        return (self.kf.x[:, 0].copy(), self.kf.P.copy())

    def snapshot_bytes(self) -> int:
        return (self.d + self.d * self.d) * 8

    def smooth(
        self, dts: np.ndarray, snaps: list[tuple[np.ndarray, ...]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """RTS with per-step ``F`` and ``Q``, in place over the stored snapshots."""
        n = len(snaps)
        means = np.empty((n, PROFILE_DIM))
        stds = np.empty((n, PROFILE_DIM))
        x_s, P_s = snaps[-1]
        means[-1] = x_s[:PROFILE_DIM]
        stds[-1] = np.sqrt(np.clip(np.diag(P_s)[:PROFILE_DIM], 0.0, None))
        for k in range(n - 2, -1, -1):
            x_f, P_f = snaps[k]
            F, Q = self.FQ(float(dts[k + 1]))
            P_pred = F @ P_f @ F.T + Q
            PfFt = P_f @ F.T
            G = np.linalg.solve(P_pred, PfFt.T).T  # P_f F^T P_pred^-1 (P_pred symmetric)
            x_s = x_f + G @ (x_s - F @ x_f)
            P_s = P_f + G @ (P_s - P_pred) @ G.T
            snaps[k] = (x_s, P_s)  # frees the filtered covariance as we go
            means[k] = x_s[:PROFILE_DIM]
            stds[k] = np.sqrt(np.clip(np.diag(P_s)[:PROFILE_DIM], 0.0, None))
        return means, stds


# ---------------------------------------------------------------------------------- tracker
class ForceTracker:
    """Kalman filter (and RTS smoother) over the body-frame force profile.

    Parameters
    ----------
    estimator : ProfileEstimator
        Anything with ``estimate(markers, q) -> ForceEstimate``; its ``measurement_covariance``
        is used unless ``measurement_covariance`` is given here.
    options : TrackerOptions, optional
        Defaults to ``TrackerOptions()``.
    measurement_covariance : ndarray (100, 100), callable or "band", optional
        Overrides the estimator's: a constant array ((N/m)^2), a callable
        ``(ForceEstimate) -> ndarray (100, 100)``, or ``"band"`` for
        ``diag(estimate.f_body_std.ravel()**2)`` per frame.
    s_markers : array_like, shape (K,), optional
        Marker arc lengths (m), passed to ``estimator.estimate(..., s_markers=...)`` when given.
    keep_history : bool
        Keep every streamed frame for :meth:`history` (memory grows with the stream); default
        False: :meth:`step` keeps nothing per frame.

    Raises
    ------
    ConfigurationError
        No measurement covariance is available, or the options are inconsistent.
    MeasurementError
        A constant measurement covariance is malformed (shape, non-finite, not PSD).
    """

    def __init__(
        self,
        estimator: Any,
        options: TrackerOptions | None = None,
        *,
        measurement_covariance: CovarianceSource | None = None,
        s_markers: Any = None,
        keep_history: bool = False,
    ) -> None:
        if not callable(getattr(estimator, "estimate", None)):
            raise ConfigurationError(
                f"estimator must have an estimate(markers, q) method, got {type(estimator).__name__}"
            )
        if options is None:
            options = TrackerOptions()
        if not isinstance(options, TrackerOptions):
            raise ConfigurationError(
                f"options must be TrackerOptions, got {type(options).__name__}"
            )
        self.estimator = estimator
        self.options = options
        self.s_markers = None if s_markers is None else np.asarray(s_markers, dtype=float)
        self.keep_history = bool(keep_history)
        source = measurement_covariance
        if source is None:
            source = getattr(estimator, "measurement_covariance", None)
        if source is None:
            raise ConfigurationError(
                f"{type(estimator).__name__} has no measurement_covariance; pass "
                "measurement_covariance= (an array (100, 100), a callable or 'band')"
            )
        self._R_const: np.ndarray | None = None
        self._R_fn: Callable[[ForceEstimate], np.ndarray] | None = None
        if isinstance(source, str):
            if source != "band":
                raise ConfigurationError(
                    f"measurement_covariance must be an array, a callable or 'band', got {source!r}"
                )
            self._R_fn = _band_covariance
        elif callable(source):
            self._R_fn = source
        else:
            self._R_const = _check_covariance("measurement_covariance", source)
        structure = options.structure
        if structure == "auto":
            structure = "decoupled" if self._R_const is not None else "dense"
        if structure == "decoupled" and self._R_const is None:
            raise ConfigurationError(
                "structure='decoupled' needs a constant measurement covariance (an array), "
                "got a per-frame one"
            )
        self.structure = structure
        C = _spatial_correlation(options.process_length)
        self._filter: _Decoupled | _Dense
        if structure == "decoupled" and self._R_const is not None:
            self._filter = _Decoupled(options, C, self._R_const)
        else:
            self._filter = _Dense(options, C, self._R_const)
        self._threshold = options.gate_threshold
        self._warned: set[str] = set()
        self.reset()

    @classmethod
    def from_estimator(cls, estimator: Any, **options: Any) -> ForceTracker:
        """A tracker for ``estimator``.

        Parameters
        ----------
        estimator : ProfileEstimator
        **options
            Fields of :class:`TrackerOptions`, plus the keyword arguments of the constructor
            (``measurement_covariance``, ``s_markers``, ``keep_history``). Unknown names raise
            :class:`ConfigurationError`.
        """
        ctor = {
            k: options.pop(k)
            for k in ("measurement_covariance", "s_markers", "keep_history")
            if k in options
        }
        return cls(estimator, TrackerOptions.from_mapping(options), **ctor)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the stream: back to the prior, counters and history cleared."""
        self._filter.reset()
        self._last_time: float | None = None
        self._gated_run = 0
        self.counts = {"frames": 0, "missing": 0, "gated": 0, "forced": 0, "rejected": 0}
        self._log_likelihood = 0.0
        self.timing = {"estimator_s": 0.0, "filter_s": 0.0}
        self._history: list[tuple[float, np.ndarray, np.ndarray, FrameFlags]] = []

    @property
    def mean(self) -> np.ndarray:
        """Current profile estimate (N/m), shape (50, 2)."""
        return self._filter.mean().reshape(N_SAMPLES, 2)

    @property
    def std(self) -> np.ndarray:
        """Current one-sigma band (N/m), shape (50, 2)."""
        return self._filter.std().reshape(N_SAMPLES, 2)

    # ------------------------------------------------------------------ per frame
    def _estimate(self, markers: Any, q: Any) -> tuple[np.ndarray | None, Any, FrameFlags]:
        """Estimator call; returns (z, R, flags) with z None on a missing frame."""
        try:
            pts = np.asarray(markers, dtype=float)
        except (TypeError, ValueError) as err:
            return None, None, FrameFlags(missing=True, reason=f"markers not numeric: {err}")
        if pts.ndim != 2 or pts.shape[-1] != 3:
            return None, None, FrameFlags(missing=True, reason=f"markers shape {pts.shape}")
        if np.isnan(pts).all():
            return None, None, FrameFlags(missing=True, reason="no markers in this frame")
        t0 = time.perf_counter()
        try:
            if self.s_markers is None:
                est = self.estimator.estimate(pts, q)
            else:
                est = self.estimator.estimate(pts, q, s_markers=self.s_markers)
        except CtcrError as err:
            latency = time.perf_counter() - t0
            return None, None, FrameFlags(missing=True, reason=str(err), latency_s=latency)
        except Exception as err:  # noqa: BLE001 - a stream must survive any bad frame
            latency = time.perf_counter() - t0
            kind = type(err).__name__
            if kind not in self._warned:
                self._warned.add(kind)
                logger.warning("estimator raised %s (frame skipped): %s", kind, err, exc_info=True)
            reason = f"{kind}: {err}"
            return None, None, FrameFlags(missing=True, reason=reason, latency_s=latency)
        return self._accept(est, time.perf_counter() - t0)

    def _accept(self, est: Any, latency: float) -> tuple[np.ndarray | None, Any, FrameFlags]:
        """An estimate as the filter's measurement ``(z, R, flags)``, or a missing frame."""
        if isinstance(est, str):  # a frame estimated elsewhere that admitted no estimate
            return None, None, FrameFlags(missing=True, reason=est, latency_s=latency)
        try:
            z = np.asarray(est.f_body, dtype=float)
            if z.shape != (N_SAMPLES, 2):
                raise MeasurementError(f"estimate f_body has shape {z.shape}, expected (50, 2)")
            if not np.isfinite(z).all():
                raise MeasurementError("estimate f_body is not finite")
            z = z.reshape(PROFILE_DIM)
            R = None
            if self._R_fn is not None:
                R = _check_covariance("measurement_covariance(estimate)", self._R_fn(est))
        except CtcrError as err:
            return None, None, FrameFlags(missing=True, reason=str(err), latency_s=latency)
        return z, R, FrameFlags(latency_s=latency, estimate=est)

    def _advance(self, time_s: float, markers: Any, q: Any, cached: Any = None) -> FrameFlags:
        """One frame: predict to ``time_s``, estimate (or take ``cached = (z, R, flags)``),
        gate, update; adds the frame's innovation log-likelihood to ``self._log_likelihood``."""
        self.counts["frames"] += 1
        z, R, flags = self._estimate(markers, q) if cached is None else cached
        self.timing["estimator_s"] += flags.latency_s
        t0 = time.perf_counter()
        f = self._filter
        if self._last_time is not None:
            f.predict(time_s - self._last_time)
        self._last_time = time_s
        if z is None:
            self.counts["missing"] += 1
            logger.info("frame at %.6f s has no estimate: %s", time_s, flags.reason)
            self.timing["filter_s"] += time.perf_counter() - t0
            return flags
        try:
            state, d2 = f.innovation(z, R)
        except (np.linalg.LinAlgError, CtcrError) as err:
            self.counts["missing"] += 1
            reason = f"innovation failed: {err}"
            logger.info("frame at %.6f s skipped: %s", time_s, reason)
            self.timing["filter_s"] += time.perf_counter() - t0
            return dataclasses.replace(flags, missing=True, reason=reason)
        forced = False
        # the innovation log-likelihood (gated frames included: a process noise too small to
        # follow the load makes them many): what process_noise="auto" maximises
        self._log_likelihood -= 0.5 * (d2 + f.log_det(state))
        if d2 > self._threshold:
            if self._gated_run < self.options.max_gated_run:
                self._gated_run += 1
                self.counts["gated"] += 1
                reason = f"gated: Mahalanobis^2 {d2:.1f} > {self._threshold:.1f}"
                logger.debug("frame at %.6f s %s", time_s, reason)
                self.timing["filter_s"] += time.perf_counter() - t0
                return dataclasses.replace(flags, gated=True, reason=reason, mahalanobis_sq=d2)
            forced = True
            self.counts["forced"] += 1
            logger.info(
                "frame at %.6f s accepted after %d gated frames; covariance re-inflated",
                time_s,
                self._gated_run,
            )
            f.reinflate()
            state, _ = f.innovation(z, R)
        self._gated_run = 0
        f.update(state)
        self.timing["filter_s"] += time.perf_counter() - t0
        return dataclasses.replace(flags, forced=forced, mahalanobis_sq=d2)

    def step(self, time_s: float, markers: Any, q: Configuration | Any) -> StepResult:
        """Process one live frame.

        Parameters
        ----------
        time_s : float
            Frame time (s); must increase from frame to frame.
        markers : array_like, shape (K, 3)
            Marker positions (m) in the robot base frame, NaN rows missing.
        q : Configuration or array_like, shape (2m,)
            The configuration at this frame.

        Returns
        -------
        StepResult
            ``(mean (50, 2), std (50, 2), flags)``. A frame whose time does not increase, or
            whose ``q`` is invalid, is rejected (state unchanged, ``flags.missing`` with the
            reason, counted in ``counts["rejected"]``); a frame without an estimate is predicted
            only. Nothing about the frame's content raises.
        """
        try:
            t = float(time_s)
            if not math.isfinite(t):
                raise MeasurementError(f"frame time must be finite, got {time_s!r}")
            if self._last_time is not None and t <= self._last_time:
                raise MeasurementError(
                    f"frame time {t!r} s does not increase (last frame at {self._last_time!r} s)"
                )
            qc = Configuration.coerce(q)
        except (CtcrError, TypeError, ValueError) as err:
            self.counts["rejected"] += 1
            logger.info("frame rejected: %s", err)
            flags = FrameFlags(missing=True, reason=f"rejected: {err}")
            return StepResult(self.mean, self.std, flags)
        flags = self._advance(t, markers, qc)
        out = StepResult(self.mean, self.std, flags)
        if self.keep_history:
            self._history.append((t, out.mean, out.std, flags))
        return out

    def stream(self, source: MarkerSource, q: Configuration | Any) -> Iterator[StepResult]:
        """Track a live :class:`ctcr_est.mocap.MarkerSource` frame by frame.

        ``q`` is one configuration for the whole stream, or a callable ``q(time_s)`` returning
        the configuration at each frame time. Yields a :class:`StepResult` per frame; the source
        is not closed here.
        """
        q_of = q if callable(q) else (lambda _t, _q=q: _q)
        for time_s, positions, _labels in source:
            yield self.step(time_s, positions, q_of(time_s))

    def history(self) -> TrackedProfile:
        """The streamed frames as a :class:`TrackedProfile` (needs ``keep_history=True``)."""
        if not self.keep_history:
            raise ConfigurationError("history() needs ForceTracker(..., keep_history=True)")
        h = self._history
        raw = np.full((len(h), N_SAMPLES, 2), np.nan)
        for i, (_, _, _, fl) in enumerate(h):
            if fl.estimate is not None and not fl.missing:
                raw[i] = fl.estimate.f_body
        return TrackedProfile(
            times=np.array([e[0] for e in h]),
            mean=np.array([e[1] for e in h]).reshape(len(h), N_SAMPLES, 2),
            std=np.array([e[2] for e in h]).reshape(len(h), N_SAMPLES, 2),
            gated=np.array([e[3].gated for e in h], dtype=bool),
            missing=np.array([e[3].missing for e in h], dtype=bool),
            raw=raw,
            latency_s=np.array([e[3].latency_s for e in h]),
            mahalanobis_sq=np.array([e[3].mahalanobis_sq for e in h]),
            metadata=self._metadata(),
        )

    # ------------------------------------------------------------------ offline
    def run(
        self,
        traj: MarkerTrajectory,
        q: Configuration | Any,
        smooth: bool = False,
        progress: bool = False,
        process_noise: float | str | None = None,
        estimates: Sequence[ForceEstimate | str] | None = None,
    ) -> TrackedProfile:
        """Track a whole recording (the tracker is reset first).

        Parameters
        ----------
        traj : MarkerTrajectory
            ``positions (T, K, 3)`` m in the robot base frame, in the estimator's marker order.
        q : Configuration, array_like (2m,) or array_like (T, 2m)
            One configuration for the recording, or one per frame (rad, m).
        smooth : bool
            Also run the RTS smoother; ``mean``/``std`` are then smoothed and the causal ones are
            kept in ``filtered_mean``/``filtered_std``.
        progress : bool
            Show a progress bar on stderr (tqdm).
        process_noise : float or "auto", optional
            The process noise for this run (default the options'). ``"auto"`` chooses it from
            the recording: every frame is estimated once, the filter is run for each of
            :data:`PROCESS_NOISE_GRID` times the options' value, and the one whose innovations
            are most likely (the sum over frames of ``-1/2 (d^2 + log det S)``) is kept; the metadata lists the candidates' log-likelihoods. The
            tracker keeps the chosen value.
        estimates : sequence of ForceEstimate or str, length T, optional
            The frames' estimates made elsewhere (``ctcr_est.frames.estimate_frames``: in
            parallel, resumable); a string is a frame without one (its reason). The estimator
            is then not called.

        Returns
        -------
        TrackedProfile

        Raises
        ------
        ConfigurationError
            ``q`` has the wrong shape or an invalid row (the frame is named), or smoothing with
            the dense filter would need more than ``max_smoother_bytes``.
        """
        if not isinstance(traj, MarkerTrajectory):
            raise ConfigurationError(f"traj must be a MarkerTrajectory, got {type(traj).__name__}")
        n = len(traj)
        q_at = self.check_recording(traj, q)
        if smooth:
            need = n * self._filter.snapshot_bytes()
            if need > self.options.max_smoother_bytes:
                raise ConfigurationError(
                    f"smoothing {n} frames with the {self.structure} filter needs {need / 2**20:.0f}"
                    f" MiB > max_smoother_bytes = {self.options.max_smoother_bytes / 2**20:.0f} MiB"
                    "; use a constant measurement covariance (decoupled filter) or fewer frames"
                )
        cached: list[Any] | None = None
        if estimates is not None:
            if len(estimates) != n:
                raise ConfigurationError(f"estimates has {len(estimates)} entries for {n} frames")
            cached = [self._accept(e, getattr(e, "elapsed_s", 0.0)) for e in estimates]
        tuning: dict[str, float] = {}
        if process_noise is not None:
            if process_noise == "auto":
                if cached is None:
                    cached = [self._estimate(traj.positions[i], q_at(i)) for i in range(n)]
                tuning = self._tune_process_noise(traj.times, cached)
            else:
                self._filter.q = positive_float("process_noise", process_noise)
        self.reset()
        mean = np.empty((n, N_SAMPLES, 2))
        std = np.empty((n, N_SAMPLES, 2))
        raw = np.full((n, N_SAMPLES, 2), np.nan)
        gated = np.zeros(n, dtype=bool)
        missing = np.zeros(n, dtype=bool)
        latency = np.zeros(n)
        d2 = np.full(n, np.nan)
        snaps: list[tuple[np.ndarray, ...]] = []
        reasons: Counter[str] = Counter()
        bar = progress_bar(progress, n, unit="frame", desc="track")
        times = traj.times
        positions = traj.positions
        for i in range(n):
            c = None if cached is None else cached[i]
            flags = self._advance(float(times[i]), positions[i], q_at(i), c)
            mean[i] = self._filter.mean().reshape(N_SAMPLES, 2)
            std[i] = self._filter.std().reshape(N_SAMPLES, 2)
            gated[i], missing[i] = flags.gated, flags.missing
            latency[i], d2[i] = flags.latency_s, flags.mahalanobis_sq
            if flags.estimate is not None and not flags.missing:
                raw[i] = flags.estimate.f_body
            elif flags.missing:
                reasons[flags.reason[:160]] += 1
            if smooth:
                snaps.append(self._filter.snapshot())
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        n_missing = int(missing.sum())
        if n and n_missing > self.options.max_missing_fraction * n:
            top = "; ".join(f"{why} (x{k})" for why, k in reasons.most_common(3))
            raise MeasurementError(
                f"{n_missing} of {n} frames gave no estimate (more than max_missing_fraction = "
                f"{self.options.max_missing_fraction:g}): {top}"
            )
        meta = self._metadata()
        meta["missing_reasons"] = dict(reasons.most_common(10))
        meta["process_noise"] = self._filter.q
        meta["log_likelihood"] = self._log_likelihood
        if tuning:
            meta["process_noise_candidates"] = tuning
        qs = np.stack([q_at(i).as_vector() for i in range(n)]) if n else None
        world = self._world_frames(q_at, n)
        if not smooth or n == 0:
            return TrackedProfile(times.copy(), mean, std, gated, missing, raw, latency, d2, meta,
                                  **_in_world(mean, world), q=qs)  # fmt: skip
        t0 = time.perf_counter()
        dts = np.concatenate([[0.0], np.diff(times)])
        s_mean, s_std = self._filter.smooth(dts, snaps)
        meta["smoother_s"] = time.perf_counter() - t0
        return TrackedProfile(
            times.copy(),
            s_mean.reshape(n, N_SAMPLES, 2),
            s_std.reshape(n, N_SAMPLES, 2),
            gated,
            missing,
            raw,
            latency,
            d2,
            meta,
            smoothed=True,
            filtered_mean=mean,
            filtered_std=std,
            **_in_world(s_mean.reshape(n, N_SAMPLES, 2), world),
            q=qs,
        )

    def _tune_process_noise(self, times: np.ndarray, cached: list[Any]) -> dict[str, float]:
        """Filter the cached estimates with each candidate process noise; keep the most likely
        one in the filter. Returns ``{candidate: log-likelihood}``."""
        base = self.options.process_noise
        scores: dict[str, float] = {}
        best = (-math.inf, base)
        for factor in PROCESS_NOISE_GRID:
            qv = base * factor
            self._filter.q = qv
            self.reset()
            for i, c in enumerate(cached):
                self._advance(float(times[i]), None, None, c)
            ll = self._log_likelihood
            scores[f"{qv:.6g}"] = ll
            if ll > best[0]:
                best = (ll, qv)
        self._filter.q = best[1]
        logger.info("process noise %.3g (N/m)^2/s chosen from %d candidates", best[1], len(scores))
        return scores

    def _world_frames(self, q_at: Callable[[int], Configuration], n: int) -> Any:
        """``(s (T, 50), R (T, 50, 3, 3))`` from the estimator's ``profile_frames`` (one call
        per distinct configuration), or None for an estimator without them."""
        frames_of = getattr(self.estimator, "profile_frames", None)
        if frames_of is None or n == 0:
            return None
        s = np.empty((n, N_SAMPLES))
        R = np.empty((n, N_SAMPLES, 3, 3))
        last: tuple[Any, Any] = (None, None)
        try:
            for i in range(n):
                qi = q_at(i)
                if qi is not last[0]:
                    last = (qi, frames_of(qi))
                s[i], R[i] = last[1]
        except CtcrError as err:
            logger.warning("tracked profile kept in body components only: %s", err)
            return None
        return s, R

    def check_recording(
        self, traj: MarkerTrajectory, q: Configuration | Any
    ) -> Callable[[int], Configuration]:
        """What can be checked before any estimate (``run`` does it first; call it before
        estimating the frames elsewhere): ``q`` (one or one per frame) against the robot, the
        marker count against the learned model, and the markers' distance from the base (mm or
        an unregistered frame). Returns ``frame index -> Configuration``.

        Raises
        ------
        ConfigurationError, MeasurementError
            Naming what is wrong.
        """
        if not isinstance(traj, MarkerTrajectory):
            raise ConfigurationError(f"traj must be a MarkerTrajectory, got {type(traj).__name__}")
        q_at = _per_frame_configurations(q, len(traj))
        est = self.estimator
        robot = getattr(est, "robot", None)
        if robot is None or len(traj) == 0:
            return q_at
        q0 = q_at(0)
        robot.check_configuration(q0)
        K = traj.positions.shape[1]
        model = getattr(est, "model", None)
        if model is not None and getattr(est, "mode", "") != "ipopt" and K != model.n_markers:
            labels = ", ".join(traj.labels[:4]) + (", ..." if K > 4 else "")
            raise MeasurementError(
                f"the recording has {K} markers per frame ({labels}) but the model was trained "
                f"with K = {model.n_markers}: select the {model.n_markers} backbone markers in "
                "order (MarkerTrajectory.select(labels), or `ctcr-est track --labels`)"
            )
        seen = np.flatnonzero(~np.isnan(traj.positions[:, :, 0]).all(axis=1))
        for i in seen[:10]:
            check_marker_reach(traj.positions[i], robot.length(q_at(int(i))),
                               name=f"recording frame {int(i)} (t = {traj.times[i]:.4g} s)")  # fmt: skip
        return q_at

    def _metadata(self) -> dict[str, Any]:
        est = self.estimator
        return {
            "options": self.options.to_dict(),
            "structure": self.structure,
            "estimator": type(est).__name__,
            "estimator_mode": str(getattr(est, "mode", "")),
            "estimator_label": str(getattr(est, "label", "")),
            "gate_threshold": self._threshold if math.isfinite(self._threshold) else None,
            **{f"n_{k}": v for k, v in self.counts.items()},
            **self.timing,
        }


def _band_covariance(estimate: ForceEstimate) -> np.ndarray:
    if estimate.f_body_std is None:
        raise MeasurementError(
            f"measurement_covariance='band' needs estimate.f_body_std; the {estimate.mode!r} "
            "estimate has none"
        )
    return np.diag(np.asarray(estimate.f_body_std, dtype=float).reshape(PROFILE_DIM) ** 2)


def _per_frame_configurations(q: Any, n: int) -> Callable[[int], Configuration]:
    """``i -> Configuration`` for one q or a (T, 2m) array (validated up front)."""
    if isinstance(q, Configuration):
        return lambda _i: q
    try:
        arr = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as err:
        raise ConfigurationError(f"q must be a Configuration or an array, got {q!r:.80}") from err
    if arr.ndim == 1:
        one = Configuration.from_vector(arr)
        return lambda _i: one
    if arr.ndim != 2 or arr.shape[0] != n:
        raise ConfigurationError(
            f"q must be a Configuration, (2m,) or (T, 2m) = ({n}, 2m), got shape {arr.shape}"
        )
    if arr.shape[1] % 2 or arr.shape[1] == 0:
        raise ConfigurationError(f"q must have 2m columns (alpha then beta), got {arr.shape[1]}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ConfigurationError(f"q[{i}, {j}] (frame {i}) must be finite, got {arr[i, j]!r}")
    m = arr.shape[1] // 2
    if (arr[:, m:] > 0).any():
        i, j = np.argwhere(arr[:, m:] > 0)[0]
        raise ConfigurationError(
            f"q[{i}, {m + j}] (frame {i}: beta[{j}]) must be <= 0 m, got {arr[i, m + j]!r}"
        )
    last: list[Any] = [None, None]  # (row bytes, configuration): consecutive frames share q

    def at(i: int) -> Configuration:
        key = arr[i].tobytes()
        if last[0] != key:
            last[0], last[1] = key, Configuration.from_vector(arr[i])
        return last[1]

    return at

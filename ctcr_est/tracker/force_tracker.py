"""The tracker: :class:`ForceTracker` runs an estimator frame by frame into the Kalman filter of
:mod:`ctcr_est.tracker.kalman`, live (:meth:`~ForceTracker.step`, :meth:`~ForceTracker.stream`)
or over a whole recording (:meth:`~ForceTracker.run`, optionally smoothed, the process noise
optionally chosen from the data).

Outliers: a frame whose innovation ``y = z - H x`` has a squared Mahalanobis distance
``y^T S^-1 y`` above the chi-square quantile ``gate_probability`` (100 degrees of freedom) is
*gated*: predict only, flagged. After ``max_gated_run`` gated frames in a row the next frame is
accepted anyway (flagged ``forced``) with the covariance reset to the prior (the mean is kept),
so a real sudden change of the load cannot lock the filter out: it re-acquires in one frame.
Frames without an estimate (every marker missing, the estimator raised, a non-finite profile)
are *missing*: predict only, counted, the reason logged (level INFO; unexpected exception types
at WARNING, once per type). Nothing raised by the estimator stops a stream.

Smoothing: :meth:`ForceTracker.run` with ``smooth=True`` runs the filter's Rauch-Tung-Striebel
pass over the whole recording; the dense filter refuses recordings whose stored covariances
would need more than ``max_smoother_bytes``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from .._checks import check_marker_reach, positive_float
from .._parallel import progress_bar
from ..configuration import Configuration
from ..errors import ConfigurationError, CtcrError, MeasurementError
from ..estimate import N_PROFILE, ForceEstimate
from ..mocap.sources import MarkerSource
from ..mocap.trajectory import MarkerTrajectory
from .kalman import (
    PROFILE_DIM,
    DecoupledFilter,
    DenseFilter,
    band_covariance,
    check_covariance,
    spatial_correlation,
)
from .options import PROCESS_NOISE_GRID, TrackerOptions
from .tracked import FrameFlags, StepResult, TrackedProfile

__all__ = [
    "CovarianceSource",
    "ForceTracker",
    "ProfileEstimator",
    "WhiteningAdapter",
    "innovation_whiteness",
]

logger = logging.getLogger(__name__)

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


# ---------------------------------------------------------------------------------- tracker
class _FilterPass(NamedTuple):
    """The per-frame arrays of one pass of the filter over a recording (``T`` frames)."""

    mean: np.ndarray  # (T, 50, 2) N/m, filtered
    std: np.ndarray  # (T, 50, 2) N/m
    raw: np.ndarray  # (T, 50, 2) N/m, the estimates, NaN where missing
    gated: np.ndarray  # (T,) bool
    missing: np.ndarray  # (T,) bool
    latency: np.ndarray  # (T,) s
    d2: np.ndarray  # (T,) squared Mahalanobis distances
    snapshots: list[tuple[np.ndarray, ...]]  # the filter's, for the smoother (when smoothing)
    reasons: Counter[str]  # why frames were missing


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
            self._R_fn = band_covariance
        elif callable(source):
            self._R_fn = source
        else:
            self._R_const = check_covariance("measurement_covariance", source)
        structure = options.structure
        if structure == "auto":
            structure = "decoupled" if self._R_const is not None else "dense"
        if structure == "decoupled" and self._R_const is None:
            raise ConfigurationError(
                "structure='decoupled' needs a constant measurement covariance (an array), "
                "got a per-frame one"
            )
        self.structure = structure
        C = spatial_correlation(options.process_length)
        self._filter: DecoupledFilter | DenseFilter
        if structure == "decoupled" and self._R_const is not None:
            self._filter = DecoupledFilter(options, C, self._R_const)
        else:
            self._filter = DenseFilter(options, C, self._R_const)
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
        self._history: list[tuple[float, np.ndarray, np.ndarray, FrameFlags, np.ndarray]] = []
        self._innovations: list[tuple[float, np.ndarray]] | None = None  # while tuning
        # the adapted process noise (the filter's q) is kept; the adapter's statistics restart
        self._adapter = WhiteningAdapter(self.options) if self.options.adapt_process_noise else None

    @property
    def mean(self) -> np.ndarray:
        """Current profile estimate (N/m), shape (50, 2)."""
        return self._filter.mean().reshape(N_PROFILE, 2)

    @property
    def std(self) -> np.ndarray:
        """Current one-sigma band (N/m), shape (50, 2)."""
        return self._filter.std().reshape(N_PROFILE, 2)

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
            if z.shape != (N_PROFILE, 2):
                raise MeasurementError(f"estimate f_body has shape {z.shape}, expected (50, 2)")
            if not np.isfinite(z).all():
                raise MeasurementError("estimate f_body is not finite")
            z = z.reshape(PROFILE_DIM)
            R = None
            if self._R_fn is not None:
                R = check_covariance("measurement_covariance(estimate)", self._R_fn(est))
        except CtcrError as err:
            return None, None, FrameFlags(missing=True, reason=str(err), latency_s=latency)
        return z, R, FrameFlags(latency_s=latency, estimate=est)

    def _advance(self, time_s: float, markers: Any, q: Any, cached: Any = None,
                 adapt: bool = False) -> FrameFlags:  # fmt: skip
        """One frame: predict to ``time_s``, estimate (or take ``cached = (z, R, flags)``),
        gate, update; adds the frame's innovation log-likelihood to ``self._log_likelihood``.
        With ``adapt`` (a live frame, ``TrackerOptions.adapt_process_noise``) the innovation
        also moves the process noise (:class:`WhiteningAdapter`)."""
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
        if self._innovations is not None:
            self._innovations.append((time_s, z - f.mean()))  # against the predicted profile
        elif adapt and self._adapter is not None:
            f.q = self._adapter.update(time_s, z - f.mean(), f.q)
        try:
            state, d2 = f.innovation(z, R)
        except (np.linalg.LinAlgError, CtcrError) as err:
            self.counts["missing"] += 1
            reason = f"innovation failed: {err}"
            logger.info("frame at %.6f s skipped: %s", time_s, reason)
            self.timing["filter_s"] += time.perf_counter() - t0
            return dataclasses.replace(flags, missing=True, reason=reason)
        forced = False
        # the innovation log-likelihood (gated frames included), reported in the metadata; not
        # while tuning (a log-determinant per frame that no candidate's choice uses)
        if self._innovations is None:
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
        flags = self._advance(t, markers, qc, adapt=True)
        out = StepResult(self.mean, self.std, flags)
        if self.keep_history:
            self._history.append((t, out.mean, out.std, flags, qc.as_vector()))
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
        n = len(h)
        raw = np.full((n, N_PROFILE, 2), np.nan)
        for i, (_, _, _, fl, _) in enumerate(h):
            if fl.estimate is not None and not fl.missing:
                raw[i] = fl.estimate.f_body
        mean = np.array([e[1] for e in h]).reshape(n, N_PROFILE, 2)
        qs = np.array([e[4] for e in h]) if n else None
        world = None
        if qs is not None:
            configs: dict[bytes, Configuration] = {}  # one object per distinct q: one call each
            per_frame = [configs.setdefault(v.tobytes(), Configuration.from_vector(v)) for v in qs]
            world = self._world_frames(per_frame.__getitem__, n)
        return TrackedProfile(
            times=np.array([e[0] for e in h]),
            mean=mean,
            std=np.array([e[2] for e in h]).reshape(len(h), N_PROFILE, 2),
            gated=np.array([e[3].gated for e in h], dtype=bool),
            missing=np.array([e[3].missing for e in h], dtype=bool),
            raw=raw,
            latency_s=np.array([e[3].latency_s for e in h]),
            mahalanobis_sq=np.array([e[3].mahalanobis_sq for e in h]),
            metadata=self._metadata(),
            **_in_world(mean, world),
            q=qs,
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
            :data:`PROCESS_NOISE_GRID` times the options' value, and the value at which the
            innovations become white is kept (:func:`innovation_whiteness`: their lag-1
            autocorrelation crosses zero); the metadata lists each candidate's autocorrelation.
            The tracker keeps the chosen value. (Not the innovations' likelihood: the learned
            estimators' errors persist from frame to frame, which makes the likelihood favour
            a filter that barely moves; see ``docs/benchmarks.md``.)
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
        cached, tuning = self._measurements(traj, q_at, process_noise, estimates)
        smoother_pass, smoother_s = None, 0.0
        q_filter = self._filter.q
        if smooth and tuning and self.options.smoother_noise_ratio != 1.0:
            # the smoother's own pass at a fraction of the white point (options docstring);
            # first, so that the tracker ends in the filter's state
            t0 = time.perf_counter()
            self._filter.q = q_filter * self.options.smoother_noise_ratio
            self.reset()
            smoother_pass = self._filter_recording(traj, q_at, cached, True, False)
            self._filter.q = q_filter
            smoother_s = time.perf_counter() - t0
        self.reset()
        p = self._filter_recording(traj, q_at, cached, smooth and smoother_pass is None, progress)
        error = self.missing_error(n, int(p.missing.sum()), p.reasons)
        if error is not None:
            raise error
        meta = self._metadata()
        meta["missing_reasons"] = dict(p.reasons.most_common(10))
        meta["process_noise"] = self._filter.q
        meta["log_likelihood"] = self._log_likelihood
        if tuning:
            meta["process_noise_candidates"] = tuning
        if smooth:
            meta["smoother_process_noise"] = q_filter * (
                self.options.smoother_noise_ratio if smoother_pass is not None else 1.0
            )
        qs = np.stack([q_at(i).as_vector() for i in range(n)]) if n else None
        world = self._world_frames(q_at, n)
        if not smooth:
            return self._tracked(traj.times, p, meta, qs, world, None)
        snapshots = (smoother_pass or p).snapshots
        return self._tracked(traj.times, p, meta, qs, world, snapshots, smoother_s)

    def missing_error(
        self, n: int, n_missing: int, reasons: Counter[str]
    ) -> MeasurementError | None:
        """The error for ``n_missing`` of ``n`` frames without an estimate when that is more
        than ``options.max_missing_fraction`` of them, naming the most common ``reasons``; None
        when fewer are missing. :meth:`run` raises it; a live stream checks its frames with
        it."""
        limit = self.options.max_missing_fraction
        if not n or n_missing <= limit * n:
            return None
        return MeasurementError(
            f"{n_missing} of {n} frames gave no estimate (more than max_missing_fraction = "
            f"{limit:g}): {top_reasons(reasons)}"
        )

    def _tracked(
        self,
        times: np.ndarray,
        p: _FilterPass,
        meta: dict[str, Any],
        qs: np.ndarray | None,
        world: Any,
        snapshots: list[tuple[np.ndarray, ...]] | None,
        smoother_s: float = 0.0,
    ) -> TrackedProfile:
        """The filter's pass as a :class:`TrackedProfile`, RTS-smoothed from ``snapshots`` (a
        filter pass's, at the smoother's process noise) unless they are None; the smoother's
        wall time (plus ``smoother_s``, its own pass) goes into ``meta``."""
        n = len(times)
        if snapshots is None or n == 0:
            return TrackedProfile(times.copy(), p.mean, p.std, p.gated, p.missing, p.raw,
                                  p.latency, p.d2, meta, **_in_world(p.mean, world),
                                  q=qs)  # fmt: skip
        t0 = time.perf_counter()
        dts = np.concatenate([[0.0], np.diff(times)])
        q_filter = self._filter.q
        self._filter.q = meta["smoother_process_noise"]  # the process noise of the snapshots
        try:
            s_mean, s_std = self._filter.smooth(dts, snapshots)
        finally:
            self._filter.q = q_filter
        meta["smoother_s"] = smoother_s + time.perf_counter() - t0
        return TrackedProfile(
            times.copy(),
            s_mean.reshape(n, N_PROFILE, 2),
            s_std.reshape(n, N_PROFILE, 2),
            p.gated,
            p.missing,
            p.raw,
            p.latency,
            p.d2,
            meta,
            smoothed=True,
            filtered_mean=p.mean,
            filtered_std=p.std,
            **_in_world(s_mean.reshape(n, N_PROFILE, 2), world),
            q=qs,
        )

    def _measurements(
        self,
        traj: MarkerTrajectory,
        q_at: Callable[[int], Configuration],
        process_noise: float | str | None,
        estimates: Sequence[ForceEstimate | str] | None,
    ) -> tuple[list[Any] | None, dict[str, float | None]]:
        """The frames' measurements made before the pass (``estimates``, or every frame
        estimated once for ``process_noise="auto"``; None: estimated during the pass) and the
        process noise set for the run: ``(cached, {candidate: log-likelihood})``."""
        n = len(traj)
        cached: list[Any] | None = None
        if estimates is not None:
            if len(estimates) != n:
                raise ConfigurationError(f"estimates has {len(estimates)} entries for {n} frames")
            cached = [self._accept(e, getattr(e, "elapsed_s", 0.0)) for e in estimates]
        tuning: dict[str, float | None] = {}
        if process_noise is not None:
            if process_noise == "auto":
                if cached is None:
                    cached = [self._estimate(traj.positions[i], q_at(i)) for i in range(n)]
                tuning = self._tune_process_noise(traj.times, cached)
            else:
                self._filter.q = positive_float("process_noise", process_noise)
        return cached, tuning

    def _filter_recording(
        self,
        traj: MarkerTrajectory,
        q_at: Callable[[int], Configuration],
        cached: list[Any] | None,
        smooth: bool,
        progress: bool,
    ) -> _FilterPass:
        """One causal pass of the filter over the recording, frame by frame."""
        n = len(traj)
        mean = np.empty((n, N_PROFILE, 2))
        std = np.empty((n, N_PROFILE, 2))
        raw = np.full((n, N_PROFILE, 2), np.nan)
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
            mean[i] = self._filter.mean().reshape(N_PROFILE, 2)
            std[i] = self._filter.std().reshape(N_PROFILE, 2)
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
        return _FilterPass(mean, std, raw, gated, missing, latency, d2, snaps, reasons)

    def _tune_process_noise(self, times: np.ndarray, cached: list[Any]) -> dict[str, float | None]:
        """Filter the cached estimates with each candidate process noise and keep, in the
        filter, the one whose innovations are white (:func:`innovation_whiteness` crosses
        zero; log-interpolated between the candidates that bracket it). Returns
        ``{candidate: lag-1 autocorrelation of the innovations}`` (None where too few frames
        had estimates to tell)."""
        base = self.options.process_noise
        scores: dict[str, float | None] = {}
        candidates = [base * factor for factor in PROCESS_NOISE_GRID]
        rho = []
        for qv in candidates:
            self._filter.q = qv
            self.reset()
            self._innovations = []
            for i, c in enumerate(cached):
                self._advance(float(times[i]), None, None, c)
            rho.append(innovation_whiteness(self._innovations, burn_in_s=1.0))
            scores[f"{qv:.6g}"] = rho[-1] if math.isfinite(rho[-1]) else None  # JSON metadata
        self._innovations = None
        chosen = _zero_crossing(candidates, rho)
        self._filter.q = chosen
        logger.info("process noise %.3g (N/m)^2/s chosen from %d candidates", chosen, len(scores))
        return scores

    def _world_frames(self, q_at: Callable[[int], Configuration], n: int) -> Any:
        """``(s (T, 50), R (T, 50, 3, 3))`` from the estimator's ``profile_frames`` (one call
        per distinct configuration), or None for an estimator without them."""
        frames_of = getattr(self.estimator, "profile_frames", None)
        if frames_of is None or n == 0:
            return None
        s = np.empty((n, N_PROFILE))
        R = np.empty((n, N_PROFILE, 3, 3))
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
        """:func:`check_recording` for this tracker's estimator (``run`` does it first; call it
        before estimating the frames elsewhere). Returns ``frame index -> Configuration``."""
        return check_recording(self.estimator, traj, q)

    def _metadata(self) -> dict[str, Any]:
        est = self.estimator
        return {
            "options": self.options.to_dict(),
            "structure": self.structure,
            "estimator": type(est).__name__,
            "estimator_mode": str(getattr(est, "mode", "")),
            "estimator_label": str(getattr(est, "label", "")),
            "gate_threshold": self._threshold if math.isfinite(self._threshold) else None,
            "process_noise": self._filter.q,
            **{f"n_{k}": v for k, v in self.counts.items()},
            **self.timing,
        }


def check_recording(
    estimator: Any, traj: MarkerTrajectory, q: Configuration | Any
) -> Callable[[int], Configuration]:
    """What can be checked before any estimate, with the estimator alone (no tracker: the CLI
    checks a take before it builds one): ``q`` (one or one per frame) against the robot, the
    marker count against the learned model, and the markers' distance from the base (mm or an
    unregistered frame). Returns ``frame index -> Configuration``.

    Raises
    ------
    ConfigurationError, MeasurementError
        Naming what is wrong.
    """
    if not isinstance(traj, MarkerTrajectory):
        raise ConfigurationError(f"traj must be a MarkerTrajectory, got {type(traj).__name__}")
    q_at = _per_frame_configurations(q, len(traj))
    est = estimator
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


def top_reasons(reasons: Counter[str], k: int = 3) -> str:
    """The ``k`` most common reasons frames gave no estimate, with their counts, on one line."""
    return "; ".join(f"{why} (x{count})" for why, count in reasons.most_common(k))


def innovation_whiteness(
    innovations: Sequence[tuple[float, np.ndarray]], burn_in_s: float = 1.0
) -> float:
    """Lag-1 autocorrelation of a filter's innovations: ``sum_k nu_k . nu_(k-1) / sum_k
    nu_k . nu_k`` over consecutive measured frames after the first ``burn_in_s`` seconds.

    ``innovations`` are ``(time_s, nu (100,))``, ``nu = z - predicted profile`` (N/m). The
    innovations of a filter whose process noise fits the data are white (Mehra 1970): with too
    little process noise the filter lags a moving load and its innovations keep their sign from
    frame to frame (positive correlation); with too much it follows the measurement noise
    (negative correlation). NaN when fewer than two pairs remain.
    """
    if not innovations:
        return math.nan
    start = innovations[0][0] + burn_in_s
    kept = [nu for t, nu in innovations if t >= start]
    if len(kept) < 3:
        kept = [nu for _, nu in innovations]
    if len(kept) < 3:
        return math.nan
    nu = np.asarray(kept)
    den = float(np.einsum("ij,ij->", nu[1:], nu[1:]))
    return float(np.einsum("ij,ij->", nu[1:], nu[:-1]) / den) if den > 0 else math.nan


class WhiteningAdapter:
    """The process noise adapted frame by frame (``TrackerOptions.adapt_process_noise``, live
    streams): the online counterpart of ``run(process_noise="auto")``.

    The lag-1 autocorrelation of the innovations (:func:`innovation_whiteness`), exponentially
    weighted over :attr:`WINDOW_S`, drives ``log q``: ``d log q / dt = RATE * rho`` after a
    :attr:`BURN_IN_S` of frames, within :data:`PROCESS_NOISE_GRID` times the options' value. A
    lagging filter (positive correlation) raises ``q``, one that follows the noise lowers it.
    """

    WINDOW_S = 1.0
    RATE = 1.0
    BURN_IN_S = 1.0

    def __init__(self, options: TrackerOptions) -> None:
        base = options.process_noise
        self.lo, self.hi = base * PROCESS_NOISE_GRID[0], base * PROCESS_NOISE_GRID[-1]
        self.start: float | None = None
        self.last: tuple[float, np.ndarray] | None = None
        self.c0 = self.c1 = 0.0

    def update(self, time_s: float, nu: np.ndarray, q: float) -> float:
        """Take the innovation ``nu (100,)`` (N/m) of the frame at ``time_s`` (s); returns the
        process noise for the next frame."""
        if self.start is None:
            self.start = time_s
        if self.last is not None:
            t0, nu0 = self.last
            dt = max(time_s - t0, 0.0)
            decay = math.exp(-dt / self.WINDOW_S)
            self.c1 = decay * self.c1 + float(nu @ nu0)
            self.c0 = decay * self.c0 + float(nu @ nu)
            if time_s - self.start >= self.BURN_IN_S and self.c0 > 0.0:
                q = q * math.exp(self.RATE * (self.c1 / self.c0) * dt)
                q = min(max(q, self.lo), self.hi)
        self.last = (time_s, nu)
        return q


def _zero_crossing(candidates: list[float], rho: list[float]) -> float:
    """The process noise where the whiteness ``rho`` (one per increasing candidate) first
    falls through zero, log-interpolated; the largest candidate when it never does (still
    lagging), the smallest when it starts at or below zero, the middle one (the options' value)
    when no candidate has a finite ``rho`` (too few frames with estimates)."""
    pairs = [(q, r) for q, r in zip(candidates, rho, strict=True) if math.isfinite(r)]
    if not pairs:
        return candidates[len(candidates) // 2]
    if pairs[0][1] <= 0.0:
        return pairs[0][0]
    for (q0, r0), (q1, r1) in zip(pairs, pairs[1:]):
        if r0 > 0.0 >= r1:
            w = r0 / (r0 - r1)
            return float(math.exp((1.0 - w) * math.log(q0) + w * math.log(q1)))
    return pairs[-1][0]


def _in_world(mean: np.ndarray, world: Any) -> dict[str, Any]:
    """``s`` and ``f_world`` of a body-frame ``mean (T, 50, 2)`` for the frames ``world``."""
    if world is None:
        return {}
    s, R = world
    return {"s": s, "f_world": np.einsum("tkij,tkj->tki", R[:, :, :, :2], mean)}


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

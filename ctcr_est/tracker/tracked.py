"""What the tracker returns: per-frame :class:`FrameFlags` and :class:`StepResult`, and the
:class:`TrackedProfile` of a recording with its ``.npz`` file (:meth:`TrackedProfile.save`,
:meth:`TrackedProfile.load`; no pickles)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .._io import atomic_savez
from ..errors import DataFileError
from ..estimate import ForceEstimate

__all__ = ["FrameFlags", "StepResult", "TrackedProfile"]

_TRACKED_FORMAT = "ctcr-est/tracked-profile"
_TRACKED_VERSION = 1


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
        from ..metrics import resultant_force

        return resultant_force(self.s, self.f_world)

    @property
    def centroid(self) -> np.ndarray | None:
        """Arc length of the tracked force's centroid per frame (m), ``(T,)``; NaN for a zero
        profile; None without ``f_world``."""
        if self.f_world is None or self.s is None:
            return None
        from ..metrics import force_centroid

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


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")

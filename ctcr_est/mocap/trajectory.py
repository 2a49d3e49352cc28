"""A recorded stream of marker positions: :class:`MarkerTrajectory`.

Positions are in metres, in whatever frame the source gives (the tracker frame for motion capture,
the robot base frame after :meth:`ctcr_est.mocap.RigidTransform.apply`). A missing marker is a row
of three NaN; no other non-finite value is allowed.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_savez
from ..errors import ConfigurationError, DataFileError, MeasurementError

__all__ = ["MarkerTrajectory", "NPZ_FORMAT", "NPZ_FORMAT_VERSION"]

NPZ_FORMAT = "ctcr-est/markers"
NPZ_FORMAT_VERSION = 1


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class MarkerTrajectory:
    """Marker positions over time.

    Parameters
    ----------
    times : array_like, shape (T,)
        Frame times (s), finite and strictly increasing. They need not start at 0.
    positions : array_like, shape (T, K, 3)
        Marker positions (m). A missing marker is a row of three NaN; a row with only some
        coordinates NaN, or any infinite value, is rejected.
    labels : sequence of str, length K
        Unique marker labels, stored as a tuple (e.g. ``"Robot:Marker1"``, ``"Unlabeled 1000"``, ``"slot_3"``).
    source : mapping, optional
        Metadata: where the data came from (``file``, ``format``, ``format_version``,
        ``export_frame_rate`` in Hz, ``original_units``, counts of dropped cells or rows...).
        Values must be JSON-serialisable for :meth:`to_npz`.

    Raises
    ------
    MeasurementError
        Shapes disagree, times are not strictly increasing, labels repeat, or positions hold
        non-finite values other than whole-NaN rows.
    """

    times: np.ndarray
    positions: np.ndarray
    labels: Sequence[str]
    source: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        try:
            times = np.array(self.times, dtype=float)
            positions = np.array(self.positions, dtype=float)
        except (TypeError, ValueError) as err:
            raise MeasurementError(f"times and positions must be numeric arrays: {err}") from err
        if times.ndim != 1:
            raise MeasurementError(f"times must have shape (T,), got {times.shape}")
        n = times.shape[0]
        if positions.ndim == 2 and positions.shape == (0, 0):
            positions = positions.reshape(0, 0, 3)
        if positions.ndim != 3 or positions.shape[2] != 3:
            raise MeasurementError(f"positions must have shape (T, K, 3), got {positions.shape}")
        if positions.shape[0] != n:
            raise MeasurementError(
                f"positions has {positions.shape[0]} frames but times has {n} (shapes "
                f"{positions.shape} and {times.shape})"
            )
        if isinstance(self.labels, str):
            raise MeasurementError(f"labels must be a sequence of str, got {self.labels!r}")
        labels = tuple(self.labels)
        for k, lab in enumerate(labels):
            if not isinstance(lab, str):
                raise MeasurementError(f"labels[{k}] must be a str, got {lab!r}")
        if len(labels) != positions.shape[1]:
            raise MeasurementError(
                f"labels has {len(labels)} entries but positions has {positions.shape[1]} markers"
            )
        if len(set(labels)) != len(labels):
            seen: set[str] = set()
            dup = next(lab for lab in labels if lab in seen or seen.add(lab))  # type: ignore[func-returns-value]
            raise MeasurementError(f"labels must be unique, {dup!r} appears more than once")
        bad_t = ~np.isfinite(times)
        if bad_t.any():
            i = int(np.flatnonzero(bad_t)[0])
            raise MeasurementError(f"times[{i}] must be finite, got {times[i]!r}")
        if n > 1:
            dt = np.diff(times)
            if (dt <= 0).any():
                i = int(np.flatnonzero(dt <= 0)[0]) + 1
                raise MeasurementError(
                    f"times must be strictly increasing: frame {i} has time {times[i]!r} s "
                    f"<= frame {i - 1}'s {times[i - 1]!r} s"
                )
        if np.isinf(positions).any():
            t, k, _ = np.argwhere(np.isinf(positions))[0]
            raise MeasurementError(
                f"positions[{t}, {k}] ({labels[k]!r}) must be finite or a NaN row, "
                f"got {positions[t, k].tolist()}"
            )
        nan = np.isnan(positions)
        partial = nan.any(axis=2) & ~nan.all(axis=2)
        if partial.any():
            t, k = np.argwhere(partial)[0]
            raise MeasurementError(
                f"positions[{t}, {k}] ({labels[k]!r}) is partly NaN: {positions[t, k].tolist()}; "
                "a missing marker must be a whole NaN row"
            )
        if not isinstance(self.source, Mapping):
            raise MeasurementError(f"source must be a mapping, got {type(self.source).__name__}")
        set_(self, "times", _frozen(times))
        set_(self, "positions", _frozen(positions))
        set_(self, "labels", labels)
        set_(self, "source", dict(self.source))

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        """Number of frames ``T``."""
        return int(self.times.shape[0])

    @property
    def n_markers(self) -> int:
        """Number of markers ``K``."""
        return int(self.positions.shape[1])

    @property
    def missing(self) -> np.ndarray:
        """Boolean mask of missing markers, shape (T, K)."""
        return np.isnan(self.positions[:, :, 0])

    @property
    def frame_rate(self) -> float:
        """Nominal frame rate (Hz).

        The export (or capture) frame rate recorded in :attr:`source` when there is one, else
        ``1 / median(diff(times))``.

        Raises
        ------
        MeasurementError
            Fewer than two frames and no recorded rate.
        """
        for key in ("export_frame_rate", "frame_rate", "capture_frame_rate"):
            rate = self.source.get(key)
            if isinstance(rate, (int, float)) and not isinstance(rate, bool) and rate > 0:
                return float(rate)
        if len(self) < 2:
            raise MeasurementError(
                f"frame_rate needs two frames or a recorded rate; this trajectory has {len(self)}"
            )
        return float(1.0 / np.median(np.diff(self.times)))

    @property
    def duration(self) -> float:
        """``times[-1] - times[0]`` (s); 0 for fewer than two frames."""
        return float(self.times[-1] - self.times[0]) if len(self) > 1 else 0.0

    # ------------------------------------------------------------------ views
    def slice(
        self, start: int | None = None, stop: int | None = None, step: int = 1
    ) -> MarkerTrajectory:
        """Frames ``start:stop:step`` (frame indices, Python slice semantics).

        Returns
        -------
        MarkerTrajectory
            A new trajectory; :attr:`source` gains ``"slice": [start, stop, step]``.
        """
        if not isinstance(step, int) or isinstance(step, bool) or step < 1:
            raise ConfigurationError(f"slice step must be an int >= 1, got {step!r}")
        sl = slice(start, stop, step)
        meta = dict(self.source)
        meta["slice"] = list(sl.indices(len(self)))
        return MarkerTrajectory(self.times[sl], self.positions[sl], self.labels, meta)

    def between(self, t0: float, t1: float) -> MarkerTrajectory:
        """Frames with ``t0 <= time <= t1`` (s)."""
        if not t0 <= t1:
            raise ConfigurationError(f"between needs t0 <= t1, got t0={t0!r}, t1={t1!r}")
        idx = np.flatnonzero((self.times >= t0) & (self.times <= t1))
        if idx.size == 0:
            return MarkerTrajectory(
                np.empty(0), np.empty((0, self.n_markers, 3)), self.labels, dict(self.source)
            )
        return self.slice(int(idx[0]), int(idx[-1]) + 1)

    def select(self, labels: Iterable[str]) -> MarkerTrajectory:
        """The markers named by ``labels``, in that order.

        Raises
        ------
        ConfigurationError
            A label is not in this trajectory.
        """
        wanted = [labels] if isinstance(labels, str) else list(labels)
        index = {lab: k for k, lab in enumerate(self.labels)}
        cols = []
        for lab in wanted:
            if lab not in index:
                raise ConfigurationError(
                    f"marker label {lab!r} is not in this trajectory; labels: {list(self.labels)}"
                )
            cols.append(index[lab])
        return MarkerTrajectory(self.times, self.positions[:, cols], tuple(wanted), self.source)

    def with_positions(
        self, positions: np.ndarray, labels: Sequence[str] | None = None, **meta: Any
    ) -> MarkerTrajectory:
        """Same times, new positions (T, K', 3) m and optionally labels; ``meta`` updates source."""
        src = dict(self.source)
        src.update(meta)
        return MarkerTrajectory(
            self.times, positions, self.labels if labels is None else tuple(labels), src
        )

    # ------------------------------------------------------------------ files
    def to_npz(self, path: str | os.PathLike[str]) -> Path:
        """Write the trajectory to ``path`` (``.npz`` appended if missing), atomically.

        The file holds ``times (T,)`` s, ``positions (T, K, 3)`` m, ``labels (K,)`` unicode,
        and ``meta``, a JSON string with ``format``, ``format_version`` and :attr:`source`.
        It loads without pickles (:func:`ctcr_est.read_markers` or :meth:`from_npz`).

        Raises
        ------
        DataFileError
            :attr:`source` is not JSON-serialisable.
        """
        meta = {"format": NPZ_FORMAT, "format_version": NPZ_FORMAT_VERSION, "source": self.source}
        try:
            meta_text = json.dumps(meta, allow_nan=False)
        except (TypeError, ValueError) as err:
            raise DataFileError(
                f"trajectory source metadata is not JSON-serialisable: {err}"
            ) from err
        return atomic_savez(
            path,
            times=self.times,
            positions=self.positions,
            labels=np.array(self.labels, dtype=np.str_).reshape(len(self.labels)),
            meta=np.array(meta_text),
        )

    @classmethod
    def from_npz(cls, path: str | os.PathLike[str]) -> MarkerTrajectory:
        """Read a file written by :meth:`to_npz`, or any ``.npz`` with ``times (T,)`` s and
        ``positions (T, K, 3)`` m (NaN rows missing), optionally ``labels (K,)`` (default
        ``marker_1..K``) and a JSON ``meta`` (no pickles).

        Raises
        ------
        DataFileError
            The file is missing, not an npz, lacks a key, or is of another format/version.
        """
        p = Path(path)
        if not p.is_file():
            raise DataFileError(f"marker file {str(p)!r} does not exist")
        try:
            with np.load(p, allow_pickle=False) as data:
                missing = [k for k in ("times", "positions") if k not in data]
                if missing:
                    raise DataFileError(
                        f"{p}: not a marker file, missing keys {missing} (expected times (T,) s "
                        f"and positions (T, K, 3) m, optionally labels (K,)); found "
                        f"{sorted(data.files)}"
                    )
                times = data["times"]
                positions = data["positions"]
                labels = [str(x) for x in data["labels"].tolist()] if "labels" in data else None
                meta_text = str(data["meta"]) if "meta" in data else None
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
            if isinstance(err, DataFileError):
                raise
            raise DataFileError(f"{p}: cannot read as .npz ({err})") from err
        if labels is None:
            k = positions.shape[1] if positions.ndim == 3 else 0
            labels = [f"marker_{i + 1}" for i in range(k)]
        if meta_text is None:  # the plain layout: times, positions[, labels]
            try:
                return cls(times, positions, labels, {"loaded_from": str(p), "format": "npz"})
            except MeasurementError as err:
                raise DataFileError(f"{p}: {err}") from err
        try:
            meta = json.loads(meta_text)
        except json.JSONDecodeError as err:
            raise DataFileError(f"{p}: 'meta' is not valid JSON ({err})") from err
        if not isinstance(meta, dict) or meta.get("format") != NPZ_FORMAT:
            raise DataFileError(f"{p}: meta.format must be {NPZ_FORMAT!r}, got {meta!r:.120}")
        if meta.get("format_version") != NPZ_FORMAT_VERSION:
            raise DataFileError(
                f"{p}: meta.format_version {meta.get('format_version')!r} is not supported "
                f"(this version reads {NPZ_FORMAT_VERSION})"
            )
        source = dict(meta.get("source") or {})
        source["loaded_from"] = str(p)
        try:
            return cls(times, positions, labels, source)
        except MeasurementError as err:
            raise DataFileError(f"{p}: {err}") from err

"""Live marker streams: the :class:`MarkerSource` protocol and a replaying source.

A source is an iterator of :class:`MarkerFrame` ``(time_s, positions (K, 3) m, labels)`` that can
be closed and used as a context manager::

    with TrajectorySource(traj, realtime=True) as src:
        for time_s, positions, labels in src:
            ...
"""

from __future__ import annotations

import abc
import time
from collections.abc import Callable, Iterator
from types import TracebackType
from typing import Any, NamedTuple, Protocol, TypeVar, runtime_checkable

import numpy as np

from .._checks import positive_float
from ..errors import ConfigurationError, MeasurementError
from .trajectory import MarkerTrajectory

_S = TypeVar("_S", bound="ClosingSource")

__all__ = ["MarkerFrame", "MarkerSource", "TrajectorySource", "record"]


class MarkerFrame(NamedTuple):
    """One frame of a marker stream.

    Attributes
    ----------
    time_s : float
        Frame time (s).
    positions : ndarray, shape (K, 3)
        Marker positions (m), NaN rows for missing markers.
    labels : tuple of str, length K
        Marker labels, in the order of ``positions``.
    """

    time_s: float
    positions: np.ndarray
    labels: tuple[str, ...]


@runtime_checkable
class MarkerSource(Protocol):
    """A stream of :class:`MarkerFrame`: iterable, closable, a context manager."""

    def __iter__(self) -> Iterator[MarkerFrame]: ...

    def close(self) -> None: ...

    def __enter__(self) -> MarkerSource: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class ClosingSource(abc.ABC):
    """Base of the sources: used as a context manager, a source is closed on exit."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop the source; a running iteration ends."""

    def __enter__(self: _S) -> _S:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class TrajectorySource(ClosingSource):
    """Replay a :class:`MarkerTrajectory` as a :class:`MarkerSource`.

    Parameters
    ----------
    trajectory : MarkerTrajectory
        The frames to replay.
    realtime : bool
        Pace the frames by their time stamps (divided by ``speed``); default False (as fast as
        the consumer reads).
    speed : float
        Playback speed factor for ``realtime`` (> 0; 2.0 plays twice as fast).
    clock, sleep : callables, optional
        Time source (s) and sleep function, for tests; default ``time.monotonic``/``time.sleep``.
    """

    def __init__(
        self,
        trajectory: MarkerTrajectory,
        *,
        realtime: bool = False,
        speed: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Any] = time.sleep,
    ) -> None:
        if not isinstance(trajectory, MarkerTrajectory):
            raise ConfigurationError(
                f"trajectory must be a MarkerTrajectory, got {type(trajectory).__name__}"
            )
        self.trajectory = trajectory
        self.realtime = bool(realtime)
        self.speed = positive_float("speed", speed)
        self._clock = clock
        self._sleep = sleep
        self._closed = False

    def __iter__(self) -> Iterator[MarkerFrame]:
        traj = self.trajectory
        start_wall = self._clock()
        t0 = float(traj.times[0]) if len(traj) else 0.0
        for i in range(len(traj)):
            if self._closed:
                return
            t = float(traj.times[i])
            if self.realtime:
                wait = start_wall + (t - t0) / self.speed - self._clock()
                if wait > 0:
                    self._sleep(wait)
            yield MarkerFrame(t, traj.positions[i].copy(), tuple(traj.labels))

    def close(self) -> None:
        """Stop the replay; a running iteration ends at the next frame."""
        self._closed = True


def record(
    source: MarkerSource,
    *,
    max_frames: int | None = None,
    duration_s: float | None = None,
    **meta: Any,
) -> MarkerTrajectory:
    """Collect frames of a source into a :class:`MarkerTrajectory`.

    Parameters
    ----------
    source : MarkerSource
        Any marker stream; it is not closed here.
    max_frames : int, optional
        Stop after this many frames.
    duration_s : float, optional
        Stop after the first frame whose time is ``duration_s`` past the first one.
    **meta
        Extra entries for the trajectory's ``source`` metadata.

    Returns
    -------
    MarkerTrajectory
        ``positions (T, K, 3)`` m over the union of all labels seen, in order of first
        appearance; a marker absent from a frame is a NaN row there. Frames whose time does not
        increase are dropped and counted in ``source["dropped_frames"]``.
    """
    if max_frames is not None and (not isinstance(max_frames, int) or max_frames < 1):
        raise ConfigurationError(f"max_frames must be an int >= 1, got {max_frames!r}")
    if duration_s is not None:
        duration_s = positive_float("duration_s", duration_s)
    order: dict[str, int] = {}
    frames: list[tuple[float, np.ndarray, tuple[str, ...]]] = []
    dropped = 0
    for time_s, pos, labels in source:
        pos = np.asarray(pos, dtype=float)
        if pos.shape != (len(labels), 3):
            raise MeasurementError(
                f"frame at {time_s!r} s: positions shape {pos.shape} does not match "
                f"{len(labels)} labels"
            )
        if frames and time_s <= frames[-1][0]:
            dropped += 1
            continue
        for lab in labels:
            order.setdefault(lab, len(order))
        frames.append((float(time_s), pos, tuple(labels)))
        if max_frames is not None and len(frames) >= max_frames:
            break
        if duration_s is not None and time_s - frames[0][0] >= duration_s:
            break
    out = np.full((len(frames), len(order), 3), np.nan)
    for i, (_, pos, labels) in enumerate(frames):
        out[i, [order[lab] for lab in labels]] = pos
    src = {"format": "stream", "dropped_frames": dropped}
    src.update(meta)
    return MarkerTrajectory(np.array([f[0] for f in frames]), out, list(order), src)

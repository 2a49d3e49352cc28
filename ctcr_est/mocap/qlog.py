"""Actuator logs: the configuration q over time, for recordings whose tubes move.

A q log is a CSV with a header line ``time, alpha_1, ..., alpha_m, beta_1, ..., beta_m`` (s, rad,
m) and one row per logged instant, times strictly increasing. :func:`read_q_log` reads it and
:meth:`QLog.at` interpolates it at frame times: rotations are unwrapped first (a log that wraps
from pi to -pi interpolates through pi, not through 0), translations linearly.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..configuration import Configuration
from ..errors import DataFileError, MeasurementError

__all__ = ["FollowedQLog", "QLog", "read_q_log"]


@dataclass(frozen=True)
class QLog:
    """Logged configurations.

    Attributes
    ----------
    times : ndarray, shape (n,)
        Strictly increasing (s).
    q : ndarray, shape (n, 2m)
        ``alpha_1..alpha_m`` (rad), then ``beta_1..beta_m`` (m).
    source : str
        Where the log came from (for messages).
    """

    times: np.ndarray
    q: np.ndarray
    source: str = "q log"

    @property
    def n_tubes(self) -> int:
        """m, the number of tubes."""
        return self.q.shape[1] // 2

    def at(self, times: np.ndarray, max_extrapolation_s: float = 0.5) -> np.ndarray:
        """The configuration at ``times (T,)`` s, ``(T, 2m)``: rotations unwrapped and
        interpolated linearly, translations linearly; held at the ends for frames up to
        ``max_extrapolation_s`` outside the log.

        Raises
        ------
        MeasurementError
            A frame lies farther outside the logged time span.
        """
        t = np.asarray(times, dtype=float)
        lo, hi = float(self.times[0]), float(self.times[-1])
        if t.size and (t.min() < lo - max_extrapolation_s or t.max() > hi + max_extrapolation_s):
            raise MeasurementError(
                f"{self.source}: the recording spans {t.min():.3f}-{t.max():.3f} s but the q log "
                f"only {lo:.3f}-{hi:.3f} s (more than {max_extrapolation_s:g} s outside it)"
            )
        m = self.n_tubes
        alpha = np.unwrap(self.q[:, :m], axis=0)
        cols = [np.interp(t, self.times, alpha[:, j]) for j in range(m)]
        cols += [np.interp(t, self.times, self.q[:, m + j]) for j in range(m)]
        return np.column_stack(cols) if cols else np.zeros((t.size, 0))


def read_q_log(path: str | os.PathLike[str], n_tubes: int | None = None) -> QLog:
    """Read an actuator log CSV (see the module docstring).

    Parameters
    ----------
    path : path-like
    n_tubes : int, optional
        Expected m; a log with another number of columns is an error naming both.

    Raises
    ------
    DataFileError
        Missing or malformed file: header, column count, non-numeric or non-finite values,
        times not strictly increasing, fewer than 1 row.
    """
    p = Path(path)
    if not p.is_file():
        raise DataFileError(f"q log {str(p)!r} does not exist")
    with p.open(newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
    if not rows:
        raise DataFileError(f"{p}: empty q log")
    ncol = _header_columns(rows[0], f"{p}: line 1", n_tubes, str(p))
    data = np.empty((len(rows) - 1, ncol))
    for i, row in enumerate(rows[1:], start=2):
        data[i - 2] = _row_values(row, ncol, f"{p}: line {i}")
    if data.shape[0] < 1:
        raise DataFileError(f"{p}: the q log has a header but no rows")
    t = data[:, 0]
    if data.shape[0] > 1 and not np.all(np.diff(t) > 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 3
        raise DataFileError(f"{p}: line {i}: times must be strictly increasing")
    return QLog(t, data[:, 1:], source=str(p))


def _header_columns(row: list[str], where: str, n_tubes: int | None, source: str) -> int:
    """The column count of a q log's header line ``row`` (``where``: file and line, for
    messages), checked: ``time`` first, 1 + 2 m columns, m = ``n_tubes`` when given."""
    header = [c.strip().lower() for c in row]
    ncol = len(header)
    if ncol < 3 or ncol % 2 == 0 or header[0] not in ("time", "t", "time_s", "time (s)"):
        raise DataFileError(
            f"{where}: expected the header 'time, alpha_1..alpha_m, beta_1..beta_m', got {row}"
        )
    m = (ncol - 1) // 2
    if n_tubes is not None and m != n_tubes:
        raise DataFileError(
            f"{source}: the q log has {m} tube(s) ({ncol} columns) but the robot has {n_tubes}"
        )
    return ncol


def _row_values(row: list[str], ncol: int, where: str) -> list[float]:
    """The ``ncol`` finite numbers of a q log row (``where``: file and line, for messages)."""
    if len(row) != ncol:
        raise DataFileError(f"{where}: {len(row)} values, the header has {ncol}")
    try:
        values = [float(v) for v in row]
    except ValueError as err:
        raise DataFileError(f"{where}: not a number ({err})") from err
    if not all(math.isfinite(v) for v in values):
        raise DataFileError(f"{where}: values must be finite")
    return values


class FollowedQLog:
    """A q log that another program is still writing (a live stream): :meth:`configuration`
    reads the rows appended since the last call when a frame is newer than the last row.

    The log's times must be on the stream's clock (the frames' ``time_s``). A frame up to
    ``max_extrapolation_s`` past the last row gets the last row's configuration; one farther
    past it (the log is behind) or before the first row gets None.

    Raises
    ------
    DataFileError
        At construction: the file is missing, its header is malformed or has another number
        of tubes; later: an appended row is malformed or goes back in time.
    """

    def __init__(self, path: str | os.PathLike[str], n_tubes: int | None = None,
                 max_extrapolation_s: float = 0.5) -> None:  # fmt: skip
        self.path = Path(path)
        if not self.path.is_file():
            raise DataFileError(f"q log {str(self.path)!r} does not exist")
        self.max_extrapolation_s = float(max_extrapolation_s)
        self._n_tubes = n_tubes
        self._offset = 0
        self._line = 0
        self._ncol: int | None = None
        self._times: list[float] = []
        self._rows: list[list[float]] = []
        self._array: tuple[np.ndarray, np.ndarray] | None = None
        self._read_new()
        if self._ncol is None:
            raise DataFileError(f"{self.path}: empty q log (no header yet)")

    @property
    def rows(self) -> int:
        """Rows read so far."""
        return len(self._times)

    def _read_new(self) -> None:
        """Parse the complete lines appended since the last read (a partial last line waits)."""
        with self.path.open("rb") as fh:
            fh.seek(self._offset)
            chunk = fh.read()
        end = chunk.rfind(b"\n")
        if end < 0:
            return
        self._offset += end + 1
        for raw in chunk[: end + 1].decode("utf-8", errors="replace").splitlines():
            self._line += 1
            row = [c.strip() for c in raw.split(",")]
            if not any(row):
                continue
            if self._ncol is None:
                self._header(row)
                continue
            self._append(row)

    def _header(self, row: list[str]) -> None:
        where = f"{self.path}: line {self._line}"
        self._ncol = _header_columns(row, where, self._n_tubes, str(self.path))

    def _append(self, row: list[str]) -> None:
        where = f"{self.path}: line {self._line}"
        values = _row_values(row, self._ncol or 0, where)
        if self._times and values[0] <= self._times[-1]:
            raise DataFileError(f"{where}: times must be strictly increasing")
        self._times.append(values[0])
        self._rows.append(values[1:])

    def configuration(self, time_s: float) -> Configuration | None:
        """The configuration at ``time_s`` (s): interpolated as :meth:`QLog.at`, the last row
        up to ``max_extrapolation_s`` past it, None when the log is behind or the frame is
        before it."""
        if not self._times or time_s > self._times[-1]:
            self._read_new()
        if not self._times:
            return None
        t0, t1 = self._times[0], self._times[-1]
        if time_s < t0 - self.max_extrapolation_s or time_s > t1 + self.max_extrapolation_s:
            return None
        if self._array is None or self._array[0].size != len(self._times):
            self._array = (np.asarray(self._times), np.asarray(self._rows))
        times, rows = self._array
        k = int(np.searchsorted(times, time_s))
        lo, hi = max(k - 2, 0), min(k + 2, times.size)
        log = QLog(times[lo:hi], rows[lo:hi], str(self.path))
        vec = log.at(np.array([min(max(time_s, t0), t1)]))[0]
        return Configuration.from_vector(vec)

"""Actuator logs: the configuration q over time, for recordings whose tubes move.

A q log is a CSV with a header line ``time, alpha_1, ..., alpha_m, beta_1, ..., beta_m`` (s, rad,
m) and one row per logged instant, times strictly increasing. :func:`read_q_log` reads it and
:meth:`QLog.at` interpolates it at frame times: rotations are unwrapped first (a log that wraps
from pi to -pi interpolates through pi, not through 0), translations linearly.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataFileError, MeasurementError

__all__ = ["QLog", "read_q_log"]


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
    header = [c.strip().lower() for c in rows[0]]
    ncol = len(header)
    if ncol < 3 or ncol % 2 == 0 or header[0] not in ("time", "t", "time_s", "time (s)"):
        raise DataFileError(
            f"{p}: line 1: expected the header 'time, alpha_1..alpha_m, beta_1..beta_m', got "
            f"{rows[0]}"
        )
    m = (ncol - 1) // 2
    if n_tubes is not None and m != n_tubes:
        raise DataFileError(
            f"{p}: the q log has {m} tube(s) ({ncol} columns) but the robot has {n_tubes}"
        )
    data = np.empty((len(rows) - 1, ncol))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != ncol:
            raise DataFileError(f"{p}: line {i}: {len(row)} values, the header has {ncol}")
        try:
            data[i - 2] = [float(v) for v in row]
        except ValueError as err:
            raise DataFileError(f"{p}: line {i}: not a number ({err})") from err
    if data.shape[0] < 1:
        raise DataFileError(f"{p}: the q log has a header but no rows")
    if not np.isfinite(data).all():
        i = int(np.flatnonzero(~np.isfinite(data).all(axis=1))[0]) + 2
        raise DataFileError(f"{p}: line {i}: values must be finite")
    t = data[:, 0]
    if data.shape[0] > 1 and not np.all(np.diff(t) > 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 3
        raise DataFileError(f"{p}: line {i}: times must be strictly increasing")
    return QLog(t, data[:, 1:], source=str(p))

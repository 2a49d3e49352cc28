"""``read_markers``: one entry point for every marker file format."""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError, DataFileError
from .trajectory import MarkerTrajectory

__all__ = ["read_markers", "MARKER_SUFFIXES"]


def _read_npz(path: str | os.PathLike[str]) -> MarkerTrajectory:
    return MarkerTrajectory.from_npz(path)


def _reader(suffix: str) -> Callable[..., MarkerTrajectory]:
    if suffix == ".csv":
        from .motive import read_motive_csv

        return read_motive_csv
    if suffix == ".c3d":
        from .c3d import read_c3d

        return read_c3d
    return _read_npz


#: File suffixes :func:`read_markers` understands.
MARKER_SUFFIXES = (".csv", ".c3d", ".npz")


def read_markers(path: str | os.PathLike[str], **options: Any) -> MarkerTrajectory:
    """Read a marker recording, choosing the reader by the file suffix.

    Parameters
    ----------
    path : path-like
        ``.csv`` (OptiTrack Motive export, see :func:`ctcr_est.mocap.read_motive_csv`),
        ``.c3d`` (needs ``pip install ctcr-est[mocap]``, see :func:`ctcr_est.mocap.read_c3d`) or
        ``.npz`` (written by :meth:`MarkerTrajectory.to_npz`).
    **options
        Keyword options of the chosen reader (e.g. ``marker_sets=["Robot"]``,
        ``unlabeled=False`` for Motive CSV; ``zero_is_missing`` for C3D; none for npz).

    Returns
    -------
    MarkerTrajectory
        ``times (T,)`` s, ``positions (T, K, 3)`` m with NaN rows for missing markers,
        ``labels`` (K).

    Raises
    ------
    DataFileError
        Unknown suffix, or the reader found the file missing or malformed.
    ConfigurationError
        An option the chosen reader does not take.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in MARKER_SUFFIXES:
        raise DataFileError(
            f"{str(p)!r}: unknown marker file suffix {p.suffix!r}; expected one of "
            f"{', '.join(MARKER_SUFFIXES)}"
        )
    reader = _reader(suffix)
    accepted = [
        name
        for name, par in inspect.signature(reader).parameters.items()
        if par.kind is inspect.Parameter.KEYWORD_ONLY
    ]
    for key in options:
        if key not in accepted:
            raise ConfigurationError(
                f"read_markers: option {key!r} is not known for {suffix} files; "
                f"known options: {accepted or 'none'}"
            )
    return reader(p, **options)

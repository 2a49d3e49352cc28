"""Reader for C3D motion-capture files, through the optional ``ezc3d`` package (extra ``mocap``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataFileError
from .trajectory import MarkerTrajectory

__all__ = ["read_c3d", "C3D_UNITS"]

log = logging.getLogger(__name__)

#: POINT:UNITS values (lower case) and their size in metres.
C3D_UNITS: dict[str, float] = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}


def _import_ezc3d(path: Path) -> Any:
    try:
        import ezc3d
    except ImportError as err:
        raise DataFileError(
            f"{path}: reading .c3d files needs the 'ezc3d' package of the extra 'mocap': "
            "pip install 'ctcr-est[mocap]' (or pip install ezc3d)"
        ) from err
    return ezc3d


def _param(params: Any, group: str, name: str) -> list[Any] | None:
    try:
        return list(params[group][name]["value"])
    except (KeyError, TypeError):
        return None


def read_c3d(path: str | os.PathLike[str], *, zero_is_missing: bool = True) -> MarkerTrajectory:
    """Read the 3-D points of a C3D file.

    Parameters
    ----------
    path : path-like
        The ``.c3d`` file.
    zero_is_missing : bool
        Treat a point at exactly (0, 0, 0) as missing (some exporters write zeros for gaps).
        A negative residual always means missing.

    Returns
    -------
    MarkerTrajectory
        ``times (T,)`` s, ``(first_frame + i) / POINT:RATE`` with ezc3d's 0-based first frame;
        ``positions (T, K, 3)`` m, converted from ``POINT:UNITS``; labels from
        ``POINT:LABELS``. ``source`` holds ``frame_rate`` Hz, ``original_units``,
        ``first_frame``, ``missing_cells``, ``zero_points``, ``negative_residuals``.

    Raises
    ------
    DataFileError
        The file is missing or unreadable, has an unknown unit or a bad rate, or ``ezc3d`` is
        not installed (the message names ``pip install 'ctcr-est[mocap]'``).
    """
    p = Path(path)
    if not p.is_file():
        raise DataFileError(f"marker file {str(p)!r} does not exist")
    ezc3d = _import_ezc3d(p)
    try:
        c = ezc3d.c3d(str(p))
    except Exception as err:  # ezc3d raises plain RuntimeError/IOError on bad files
        raise DataFileError(f"{p}: cannot read as C3D ({err})") from err
    params = c["parameters"]
    units_v = _param(params, "POINT", "UNITS")
    units = str(units_v[0]).strip() if units_v else "mm"
    if units.lower() not in C3D_UNITS:
        raise DataFileError(f"{p}: POINT:UNITS {units!r} is not known; expected m, cm or mm")
    scale = C3D_UNITS[units.lower()]
    header = c["header"]["points"]
    rate = float(header.get("frame_rate", 0.0))
    rate_v = _param(params, "POINT", "RATE")
    if rate_v:
        rate = float(rate_v[0])
    if not np.isfinite(rate) or rate <= 0:
        raise DataFileError(f"{p}: POINT:RATE must be > 0 Hz, got {rate!r}")
    pts = np.asarray(c["data"]["points"], dtype=float)  # (4, K, T)
    if pts.ndim != 3 or pts.shape[0] < 3:
        raise DataFileError(f"{p}: unexpected point data shape {pts.shape}")
    k, n = pts.shape[1], pts.shape[2]
    labels_v = _param(params, "POINT", "LABELS") or []
    labels = [str(x).strip() for x in labels_v[:k]]
    labels += [f"point_{i + 1}" for i in range(len(labels), k)]
    seen: dict[str, int] = {}
    for i, lab in enumerate(labels):  # C3D does not forbid repeats; make them unique
        if lab in seen:
            seen[lab] += 1
            labels[i] = f"{lab}#{seen[lab]}"
        else:
            seen[lab] = 1
    positions = np.transpose(pts[:3], (2, 1, 0)) * scale  # (T, K, 3)
    negative = 0
    try:
        residuals = np.asarray(c["data"]["meta_points"]["residuals"], dtype=float)[0].T  # (T, K)
        neg = residuals < 0
        negative = int(neg.sum())
        positions[neg] = np.nan
    except (KeyError, IndexError, TypeError):
        pass
    zeros = 0
    if zero_is_missing:
        zmask = np.all(positions == 0.0, axis=2)
        zeros = int(zmask.sum())
        positions[zmask] = np.nan
    nanm = np.isnan(positions)
    positions[nanm.any(axis=2)] = np.nan
    first = int(header.get("first_frame", 0))
    times = (first + np.arange(n)) / rate
    source = {
        "file": str(p),
        "format": "c3d",
        "frame_rate": rate,
        "original_units": units,
        "length_scale_to_m": scale,
        "first_frame": first,
        "missing_cells": int(np.isnan(positions[:, :, 0]).sum()),
        "zero_points": zeros,
        "negative_residuals": negative,
    }
    return MarkerTrajectory(times, positions, labels, source)

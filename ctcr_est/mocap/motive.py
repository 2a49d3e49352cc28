"""Reader for OptiTrack Motive CSV exports (format versions 1.21 to 1.25).

A Motive export looks like this (``[...]`` marks optional parts)::

    Format Version,1.23,Take Name,T1,Capture Frame Rate,120.000000,Export Frame Rate,120.000000,
        ...,Total Exported Frames,500,Rotation Type,Quaternion,Length Units,Millimeters,...
    <empty line>
    ,Type,Rigid Body,Rigid Body,...,Marker,Marker,Marker,...
    ,Name,RB,RB,...,Robot:Marker1,Robot:Marker1,Robot:Marker1,...
    ,ID,1,1,...,1:5,1:5,1:5,...
    [,Parent,...]                                   (format 1.25)
    ,,Rotation,Rotation,...,Position,Position,Position,...
    Frame,Time (Seconds),[TimeCode,]X,Y,Z,W,X,Y,Z,...,X,Y,Z,...
    0,0.000000,[00:00:00:00,]...

Header rows are found by their label (the first non-empty cell before the data columns), never
by line offsets. Only ``Position`` columns of type ``Marker`` (and, on request,
``Rigid Body Marker``) become markers; rotations, rigid-body positions, marker errors and quality
columns are skipped and counted. Empty cells are missing markers (NaN rows). Lengths are
converted from the file's ``Length Units`` to metres.

Handling of damaged files (all counted in ``MarkerTrajectory.source``):

- a last data row with fewer cells than the column header (the file was cut mid-write) is
  dropped with a logged warning (``dropped_partial_rows``); pass ``partial_last_row="error"`` to
  raise instead. A short row anywhere else raises :class:`DataFileError` naming the line.
- a row with more non-empty cells than the header (the marker count changed) raises.
- time that does not increase strictly raises, naming the frame and line.
- a marker with only some of X, Y, Z present is made missing (``partial_triplets``).
- frames where every selected marker is missing are kept as NaN rows (``empty_frames``).
"""

from __future__ import annotations

import csv
import logging
import math
import operator
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DataFileError
from .trajectory import MarkerTrajectory

__all__ = ["read_motive_csv", "MOTIVE_FORMAT_VERSIONS", "LENGTH_UNITS"]

log = logging.getLogger(__name__)

MOTIVE_FORMAT_VERSIONS = ("1.21", "1.22", "1.23", "1.24", "1.25")

#: Motive's ``Length Units`` values (lower case) and their size in metres.
LENGTH_UNITS: dict[str, float] = {
    "meters": 1.0,
    "meter": 1.0,
    "m": 1.0,
    "centimeters": 1e-2,
    "centimeter": 1e-2,
    "cm": 1e-2,
    "millimeters": 1e-3,
    "millimeter": 1e-3,
    "mm": 1e-3,
}

_LEAD_NAMES = {"frame", "time (seconds)", "time", "timecode"}
_HEADER_LABELS = {"type", "name", "id", "parent"}
_RIGID_BODY_MARKER_SUFFIX = " [rigid body]"
_MAX_HEADER_ROWS = 40


def _lead_label(row: list[str], n_lead: int) -> str:
    for cell in row[:n_lead]:
        if cell.strip():
            return cell.strip()
    return ""


def _cell(row: list[str], j: int) -> str:
    return row[j].strip() if j < len(row) else ""


def _float_meta(meta: dict[str, str], key: str, path: Path) -> float | None:
    if key not in meta or meta[key].strip() == "":
        return None
    try:
        value = float(meta[key])
    except ValueError as err:
        raise DataFileError(f"{path}: line 1: {key!r} must be a number, got {meta[key]!r}") from err
    return value


def _int_meta(meta: dict[str, str], key: str, path: Path) -> int | None:
    value = _float_meta(meta, key, path)
    return None if value is None else int(value)


def read_motive_csv(
    path: str | os.PathLike[str],
    *,
    marker_sets: Sequence[str] | None = None,
    unlabeled: bool = True,
    rigid_body_markers: bool = False,
    label_prefix: str | Sequence[str] | None = None,
    length_units: str | None = None,
    partial_last_row: str = "drop",
) -> MarkerTrajectory:
    """Read the marker positions of a Motive CSV export.

    Parameters
    ----------
    path : path-like
        The ``.csv`` file, exported with Motive's "Header information" option on.
    marker_sets : sequence of str, optional
        Keep labeled markers of these marker sets / assets only (the part of the name before
        ``:``, e.g. ``"Robot"`` for ``Robot:Marker1``). Default: every labeled marker. An empty
        sequence keeps no labeled markers (use with ``unlabeled=True``).
    unlabeled : bool
        Keep ``Unlabeled NNNN`` columns (default True).
    rigid_body_markers : bool
        Also keep ``Rigid Body Marker`` positions (the solved, expected marker positions of a
        rigid body); their labels get the suffix ``" [rigid body]"``. Default False.
    label_prefix : str or sequence of str, optional
        After the selection above, keep only labels starting with one of these prefixes.
    length_units : str, optional
        Units of the positions when the file has no ``Length Units`` entry (``"Millimeters"``,
        ``"mm"``, ...). When the file has one, it must agree.
    partial_last_row : {"drop", "error"}
        What to do with a last row having fewer cells than the header (a truncated file).

    Returns
    -------
    MarkerTrajectory
        ``times (T,)`` s as in the file (need not start at 0), ``positions (T, K, 3)`` m in
        Motive's coordinate space (usually global, y up), labels as in the ``Name`` row.
        ``source`` holds the header entries (``format_version``, ``export_frame_rate`` Hz,
        ``capture_frame_rate`` Hz, ``original_units``...), ``first_frame``, ``last_frame``,
        ``frame_gaps``, ``has_timecode``, the marker ``ids``, and the counts ``missing_cells``,
        ``empty_frames``, ``partial_triplets``, ``dropped_partial_rows``, ``skipped_columns``.

    Raises
    ------
    DataFileError
        No header information, missing ``Type``/``Name``/column-header rows, an unknown length
        unit, a malformed or truncated row, time not strictly increasing.
    ConfigurationError
        A bad option, an unknown marker set, or a selection that keeps no marker.
    """
    p = Path(path)
    if partial_last_row not in ("drop", "error"):
        raise ConfigurationError(
            f"partial_last_row must be 'drop' or 'error', got {partial_last_row!r}"
        )
    if isinstance(marker_sets, str):
        marker_sets = [marker_sets]
    prefixes: tuple[str, ...] | None
    if label_prefix is None:
        prefixes = None
    elif isinstance(label_prefix, str):
        prefixes = (label_prefix,)
    else:
        prefixes = tuple(label_prefix)
    try:
        with open(p, newline="", encoding="utf-8-sig") as fh:
            return _read_open(
                p, fh, marker_sets, unlabeled, rigid_body_markers, label_prefix, prefixes,
                length_units, partial_last_row,
            )  # fmt: skip
    except FileNotFoundError as err:
        raise DataFileError(f"marker file {str(p)!r} does not exist") from err
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise DataFileError(f"{p}: cannot read as CSV text ({err})") from err


def _count_newlines(path: Path) -> int:
    """Newline bytes in ``path`` (an upper bound on its rows, read in 64 KiB blocks)."""
    n = 0
    with open(path, "rb") as fb:
        for block in iter(lambda: fb.read(1 << 16), b""):
            n += block.count(b"\n")
    return n


@dataclass(frozen=True)
class _HeaderInfo:
    """Line 1 of the export: its ``key,value`` pairs, the format version and the length unit."""

    meta: dict[str, str]
    version: str
    units: str
    scale: float


@dataclass(frozen=True)
class _ColumnHeader:
    """The labelled header rows above the data: where the column header is and what it holds."""

    hdr_index: int  # 0-based row of the column header ("Frame,Time (Seconds),...")
    hdr: list[str]  # its cells, stripped
    n_lead: int  # the Frame/Time/TimeCode columns
    ncols: int  # the columns a data row has (a trailing comma on the header not counted)
    has_timecode: bool
    kind_row: list[str]  # the data-kind row (Position/Rotation/...) just above
    labelled: dict[str, list[str]]  # the Type, Name, ID and Parent rows by lower-case label


#: One marker column group: label, type, first column, ID, parent.
_Group = tuple[str, str, int, str, str]


@dataclass(frozen=True)
class _DataRows:
    """The data rows streamed into preallocated arrays (the first ``n`` rows are filled)."""

    values: np.ndarray  # (>= n, 3 K) in the file's units
    times: np.ndarray  # (>= n,) s
    frames: np.ndarray  # (>= n,) int64
    n: int
    dropped_partial: int
    blank_rows: int


def _read_open(
    p: Path,
    fh: Any,
    marker_sets: Sequence[str] | None,
    unlabeled: bool,
    rigid_body_markers: bool,
    label_prefix: str | Sequence[str] | None,
    prefixes: tuple[str, ...] | None,
    length_units: str | None,
    partial_last_row: str,
) -> MarkerTrajectory:
    """The body of :func:`read_motive_csv` on the open file ``fh``: the header rows are read
    into lists, the data rows are streamed into preallocated arrays (the file's text is never
    held whole)."""
    reader = csv.reader(fh)
    rows: list[list[str]] = []  # the header rows only (at most _MAX_HEADER_ROWS)
    first_row = next(reader, None)
    if first_row is not None:
        rows.append(first_row)
    info = _header_information(p, rows, length_units)
    cols = _column_header(p, reader, rows)
    candidates, skipped = _marker_columns(p, cols)
    chosen = _chosen_markers(
        p, candidates, marker_sets, unlabeled, rigid_body_markers, label_prefix, prefixes
    )
    data = _data_rows(p, reader, cols, chosen, partial_last_row)
    return _trajectory(p, info, cols, chosen, skipped, data)


def _header_information(p: Path, rows: list[list[str]], length_units: str | None) -> _HeaderInfo:
    """Line 1 (``rows[0]``, when there is one): the header information, its format version and
    length unit (checked against ``length_units``)."""
    if not rows or not rows[0] or rows[0][0].strip() != "Format Version":
        first = rows[0][:4] if rows else []
        raise DataFileError(
            f"{p}: line 1 must start with 'Format Version' (the Motive header information), got "
            f"{first!r}. Re-export the take from Motive with the 'Header information' export "
            "option turned on (and 'Markers' included)."
        )
    head = [c.strip() for c in rows[0]]
    meta = {head[i]: head[i + 1] for i in range(0, len(head) - 1, 2) if head[i]}
    version = meta.get("Format Version", "")
    try:
        float(version)
    except ValueError as err:
        raise DataFileError(
            f"{p}: line 1: Format Version must be a number, got {version!r}"
        ) from err
    if version not in MOTIVE_FORMAT_VERSIONS:
        log.warning(
            "%s: Motive CSV format version %s is outside the tested %s..%s; reading it anyway",
            p,
            version,
            MOTIVE_FORMAT_VERSIONS[0],
            MOTIVE_FORMAT_VERSIONS[-1],
        )
    file_units = meta.get("Length Units")
    units = file_units if file_units else length_units
    if units is None:
        raise DataFileError(
            f"{p}: line 1 has no 'Length Units' entry; pass length_units= (e.g. 'Millimeters')"
        )
    if units.lower() not in LENGTH_UNITS:
        raise DataFileError(
            f"{p}: line 1: Length Units {units!r} is not known; expected one of Meters, "
            "Centimeters, Millimeters"
        )
    if (
        file_units
        and length_units
        and LENGTH_UNITS.get(length_units.lower()) != LENGTH_UNITS[file_units.lower()]
    ):
        raise ConfigurationError(
            f"length_units={length_units!r} disagrees with the file's Length Units {file_units!r}"
        )
    return _HeaderInfo(meta, version, units, LENGTH_UNITS[units.lower()])


def _column_header(p: Path, reader: Any, rows: list[list[str]]) -> _ColumnHeader:
    """Read rows into ``rows`` up to the column header row (``Frame,Time (Seconds),...``) and
    check it and the labelled rows above it."""
    hdr_index = None
    for i in range(1, _MAX_HEADER_ROWS):
        row = next(reader, None)
        if row is None:
            break
        rows.append(row)
        if row and row[0].strip().lower() == "frame":
            hdr_index = i
            break
    if hdr_index is None:
        raise DataFileError(
            f"{p}: no column header row starting with 'Frame' in the first {_MAX_HEADER_ROWS} "
            "lines; re-export with the 'Header information' export option on"
        )
    hdr = [c.strip() for c in rows[hdr_index]]
    n_lead = 0
    while n_lead < len(hdr) and hdr[n_lead].lower() in _LEAD_NAMES:
        n_lead += 1
    if n_lead < 2 or not hdr[1].lower().startswith("time"):
        raise DataFileError(
            f"{p}: line {hdr_index + 1}: column header must start with 'Frame,Time (Seconds)', "
            f"got {hdr[:3]!r}"
        )
    has_timecode = any(c.lower() == "timecode" for c in hdr[:n_lead])
    labelled: dict[str, list[str]] = {}
    for i in range(1, hdr_index - 1):
        lab = _lead_label(rows[i], n_lead).lower()
        if lab in _HEADER_LABELS and lab not in labelled:
            labelled[lab] = rows[i]
    for need in ("type", "name"):
        if need not in labelled:
            raise DataFileError(
                f"{p}: no '{need.capitalize()}' header row above line {hdr_index + 1}; "
                "re-export with the 'Header information' export option on"
            )
    kind_row = rows[hdr_index - 1]
    if _lead_label(kind_row, n_lead).lower() in _HEADER_LABELS:
        raise DataFileError(
            f"{p}: line {hdr_index}: expected the data-kind row (Position/Rotation/...) just "
            "above the column header"
        )
    ncols = len(hdr)
    while ncols > n_lead and hdr[ncols - 1] == "" and _cell(kind_row, ncols - 1) == "":
        ncols -= 1  # a trailing comma on the header row
    return _ColumnHeader(hdr_index, hdr, n_lead, ncols, has_timecode, kind_row, labelled)


def _marker_columns(p: Path, cols: _ColumnHeader) -> tuple[list[_Group], dict[str, int]]:
    """The marker column groups (``Position`` X, Y, Z of a ``Marker`` or ``Rigid Body Marker``)
    and the count of the other columns skipped, by type and kind."""
    hdr, ncols, kind_row = cols.hdr, cols.ncols, cols.kind_row
    types, names = cols.labelled["type"], cols.labelled["name"]
    ids, parents = cols.labelled.get("id", []), cols.labelled.get("parent", [])
    candidates: list[_Group] = []
    skipped: dict[str, int] = {}
    j = cols.n_lead
    while j < ncols:
        kind = _cell(kind_row, j)
        typ = _cell(types, j)
        if kind == "Position" and hdr[j] == "X":
            name = _cell(names, j)
            ok = (
                j + 2 < ncols
                and [hdr[j + 1], hdr[j + 2]] == ["Y", "Z"]
                and all(_cell(kind_row, j + d) == "Position" for d in (1, 2))
                and all(_cell(names, j + d) == name for d in (1, 2))
            )
            if not ok:
                raise DataFileError(
                    f"{p}: line {cols.hdr_index + 1}: Position column {j + 1} ({name!r}) is not "
                    "followed by its Y and Z columns"
                )
            if typ in ("Marker", "Rigid Body Marker"):
                candidates.append((name, typ, j, _cell(ids, j), _cell(parents, j)))
            else:
                skipped[f"{typ} Position"] = skipped.get(f"{typ} Position", 0) + 3
            j += 3
            continue
        key = f"{typ} {kind}".strip() or "unnamed"
        skipped[key] = skipped.get(key, 0) + 1
        j += 1
    return candidates, skipped


def _chosen_markers(
    p: Path,
    candidates: list[_Group],
    marker_sets: Sequence[str] | None,
    unlabeled: bool,
    rigid_body_markers: bool,
    label_prefix: str | Sequence[str] | None,
    prefixes: tuple[str, ...] | None,
) -> list[_Group]:
    """The column groups the selection options keep, labelled (rigid-body markers get
    :data:`_RIGID_BODY_MARKER_SUFFIX`); an error when none is kept or a label repeats."""
    available_sets = sorted({c[0].split(":", 1)[0] for c in candidates if ":" in c[0]})
    if marker_sets is not None:
        unknown = [s for s in marker_sets if s not in available_sets]
        if unknown:
            raise ConfigurationError(
                f"marker_sets {unknown!r} not found in {p}; marker sets there: {available_sets}"
            )
    chosen: list[_Group] = []
    for name, typ, col, mid, parent in candidates:
        is_unlabeled = name.startswith("Unlabeled")
        if typ == "Rigid Body Marker":
            if not rigid_body_markers:
                continue
            label = name + _RIGID_BODY_MARKER_SUFFIX
        else:
            label = name
        if is_unlabeled:
            if not unlabeled:
                continue
        elif marker_sets is not None and name.split(":", 1)[0] not in marker_sets:
            continue
        if prefixes is not None and not label.startswith(prefixes):
            continue
        chosen.append((label, typ, col, mid, parent))
    if not chosen:
        raise ConfigurationError(
            f"the marker selection (marker_sets={marker_sets!r}, unlabeled={unlabeled}, "
            f"rigid_body_markers={rigid_body_markers}, label_prefix={label_prefix!r}) keeps no "
            f"marker of {p}; markers there: {[c[0] for c in candidates][:20]}"
        )
    labels = [c[0] for c in chosen]
    if len(set(labels)) != len(labels):
        dup = next(lab for lab in labels if labels.count(lab) > 1)
        raise DataFileError(f"{p}: marker {dup!r} appears in more than one column group")
    return chosen


def _data_rows(
    p: Path, reader: Any, cols: _ColumnHeader, chosen: list[_Group], partial_last_row: str
) -> _DataRows:
    """Stream the data rows into preallocated arrays, checking each row (cell count, frame and
    time, marker cells); a short last row is dropped or raises (``partial_last_row``)."""
    # Sized by the newlines left (rows end in \n or \r\n; a file of bare \r grows the arrays)
    # and at most the file size over ncols (a kept row has ncols cells, so ncols bytes).
    ncols = cols.ncols
    k = len(chosen)
    size = max(_count_newlines(p) - cols.hdr_index, 1)
    size = min(size, os.path.getsize(p) // max(ncols, 1) + 1)
    values = np.empty((size, 3 * k))
    times = np.empty(size)
    frames = np.empty(size, dtype=np.int64)
    cells_of = operator.itemgetter(*[col + d for _l, _t, col, _m, _p in chosen for d in range(3)])
    n = 0
    dropped_partial = 0
    blank_rows = 0
    pending_blank = 0  # blank rows not yet known to lie before another data row
    short: tuple[int, int] | None = None  # (line, cells) of a short row, fine only if last
    nan, inf = math.nan, math.inf
    line = cols.hdr_index + 1
    for row in reader:
        line += 1
        if not (row and (row[0].strip() or any(c.strip() for c in row))):
            pending_blank += 1
            continue
        if short is not None:  # the short row was not the last one
            _short_row_error(p, short, ncols)
        blank_rows += pending_blank
        pending_blank = 0
        if len(row) < ncols:
            short = (line, len(row))
            continue
        if len(row) > ncols and any(c.strip() for c in row[ncols:]):
            raise DataFileError(
                f"{p}: line {line} has {len(row)} cells but the column header has {ncols}; "
                "the number of markers changed mid-file (re-export the take in one piece)"
            )
        try:
            frame = int(float(row[0]))
            t = float(row[1])
        except ValueError as err:
            raise DataFileError(
                f"{p}: line {line}: frame and time must be numbers, got {row[:2]!r}"
            ) from err
        if not math.isfinite(t):
            raise DataFileError(f"{p}: line {line} (frame {frame}): time must be finite, got {t!r}")
        if n and t <= times[n - 1]:
            raise DataFileError(
                f"{p}: line {line}: time goes backwards or repeats at frame {frame}: {t!r} s "
                f"after {float(times[n - 1])!r} s (frame {int(frames[n - 1])})"
            )
        cells = cells_of(row)
        try:
            vals = [float(c) if c else nan for c in cells]
            if inf in vals or -inf in vals:
                raise ValueError("infinite")
        except ValueError:
            vals = _parse_cells(p, line, cells, chosen)
        if n == len(times):  # more rows than newlines (bare \r line ends): grow by half
            values, times, frames = (np.resize(a, (n + n // 2 + 1, *a.shape[1:]))
                                     for a in (values, times, frames))  # fmt: skip
        values[n] = vals
        times[n] = t
        frames[n] = frame
        n += 1
    if short is not None:
        if partial_last_row != "drop":
            _short_row_error(p, short, ncols)
        dropped_partial += 1
        log.warning(
            "%s: line %d has %d of %d cells (file truncated?); dropping that last row",
            p,
            short[0],
            short[1],
            ncols,
        )
    return _DataRows(values, times, frames, n, dropped_partial, blank_rows)


def _trajectory(
    p: Path,
    info: _HeaderInfo,
    cols: _ColumnHeader,
    chosen: list[_Group],
    skipped: dict[str, int],
    data: _DataRows,
) -> MarkerTrajectory:
    """The trajectory of the streamed rows in metres (partial X, Y, Z triplets made missing)
    and its ``source`` record."""
    n, k, meta = data.n, len(chosen), info.meta
    positions = data.values[:n].reshape(n, k, 3)
    positions *= info.scale
    times = data.times[:n]
    frame_arr = data.frames[:n]
    nan_mask = np.isnan(positions)
    partial = nan_mask.any(axis=2) & ~nan_mask.all(axis=2)
    n_partial = int(partial.sum())
    if n_partial:
        positions[partial] = np.nan
        log.warning("%s: %d markers had only some of X, Y, Z; made missing", p, n_partial)
    missing = np.isnan(positions[:, :, 0])
    source: dict[str, Any] = {
        "file": str(p),
        "format": "motive-csv",
        "format_version": info.version,
        "take_name": meta.get("Take Name", ""),
        "capture_frame_rate": _float_meta(meta, "Capture Frame Rate", p),
        "export_frame_rate": _float_meta(meta, "Export Frame Rate", p),
        "capture_start_time": meta.get("Capture Start Time", ""),
        "total_frames_in_take": _int_meta(meta, "Total Frames in Take", p),
        "total_exported_frames": _int_meta(meta, "Total Exported Frames", p),
        "rotation_type": meta.get("Rotation Type", ""),
        "coordinate_space": meta.get("Coordinate Space", ""),
        "original_units": info.units,
        "length_scale_to_m": info.scale,
        "has_timecode": cols.has_timecode,
        "first_frame": int(frame_arr[0]) if n else None,
        "last_frame": int(frame_arr[-1]) if n else None,
        "frame_gaps": int((np.diff(frame_arr) > 1).sum()) if n > 1 else 0,
        "ids": {c[0]: c[3] for c in chosen},
        "marker_types": {c[0]: c[1] for c in chosen},
        "missing_cells": int(missing.sum()),
        "empty_frames": int(missing.all(axis=1).sum()) if k else 0,
        "partial_triplets": n_partial,
        "dropped_partial_rows": data.dropped_partial,
        "blank_rows": data.blank_rows,
        "skipped_columns": skipped,
    }
    if cols.labelled.get("parent", []):
        source["parents"] = {c[0]: c[4] for c in chosen}
    declared = source["total_exported_frames"]
    if declared is not None and declared != n:
        log.warning("%s: header declares %d exported frames but %d were read", p, declared, n)
    labels = [c[0] for c in chosen]
    return MarkerTrajectory(times, positions, labels, source)


def _short_row_error(p: Path, short: tuple[int, int], ncols: int) -> None:
    raise DataFileError(
        f"{p}: line {short[0]} has {short[1]} cells but the column header has {ncols} "
        "(truncated row)"
    )


def _parse_cells(p: Path, line: int, cells: tuple[str, ...], chosen: list[_Group]) -> list[float]:
    """The marker cells of one row, cell by cell (the slow path: blank cells with spaces, or a
    cell that is not a finite number, named by line, column and marker)."""
    vals: list[float] = []
    for i, raw in enumerate(cells):
        label, col, d = chosen[i // 3][0], chosen[i // 3][2], i % 3
        c = raw.strip()
        if c == "":
            vals.append(math.nan)
            continue
        try:
            v = float(c)
        except ValueError as err:
            raise DataFileError(
                f"{p}: line {line}, column {col + d + 1} ({label!r} {'XYZ'[d]}): "
                f"not a number: {c!r}"
            ) from err
        if math.isinf(v):
            raise DataFileError(
                f"{p}: line {line}, column {col + d + 1} ({label!r}): infinite value {c!r}"
            )
        vals.append(v)
    return vals

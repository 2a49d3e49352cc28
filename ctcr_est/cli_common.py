"""Helpers every ``ctcr-est`` subcommand shares: parsing list options and printing a result."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from typing import Any

from .errors import ConfigurationError
from .estimator_options import MARKER_OFFSET_CHOICES

__all__ = [
    "add_band_width",
    "add_compile",
    "add_estimator_options",
    "add_marker_gate",
    "add_marker_offset",
    "format_table",
    "parse_floats",
]


def add_marker_offset(p: Any) -> None:
    """``--marker-offset`` (``EstimatorOptions.marker_offset``) on the parser ``p``."""
    p.add_argument(
        "--marker-offset",
        choices=MARKER_OFFSET_CHOICES,
        default="auto",
        help="hybrid/ipopt: fit one translation of every marker with the loads (a registration "
        "error of the tracker's frame): always (estimate), by BIC (select), never (none); auto "
        "(default): estimate for hybrid, select for ipopt",
    )


def _band_width(text: str) -> float:
    """``--band-width-std``: the sd of log c, in [0, 3]."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0 <= value <= 3):
        raise argparse.ArgumentTypeError(f"expected a number in [0, 3], got {text!r}")
    return value


def add_band_width(p: Any) -> None:
    """``--band-width-std`` (``EstimatorOptions.band_width_std``) on the parser ``p``."""
    p.add_argument(
        "--band-width-std",
        type=_band_width,
        default=0.0,
        metavar="SD",
        help="hybrid/ipopt: how well the contact width is known, as the sd of log c; the band "
        "and the resultant's covariance then allow for a contact wider or narrower than the "
        "fit's (about 0.5 when unknown within a factor of 2-3); default 0: taken as exact",
    )


def add_estimator_options(p: Any) -> None:
    """The estimator's options of ``ctcr-est estimate`` and ``track`` on ``p``:
    ``--marker-offset``, ``--marker-gate``, ``--band-width-std`` and ``--compile``."""
    add_marker_offset(p)
    add_marker_gate(p)
    add_band_width(p)
    add_compile(p)


def add_compile(p: Any, default: str | None = None, help_text: str | None = None) -> None:
    """``--compile`` (the mode of ``solvers.compiled``; ``default`` None: ``$CTCR_EST_COMPILE``,
    else background) on ``p``; ``help_text`` replaces the help (the benchmarks' own meaning)."""
    p.add_argument(
        "--compile",
        choices=("background", "wait", "off"),
        default=default,
        help=help_text
        or "hybrid/ipopt: the Ipopt NLP's derivatives compiled to C once and kept in "
        "~/.cache/ctcr-est (about 30%% faster solves, the same results): background (default, "
        "or $CTCR_EST_COMPILE) while the first frames run uncompiled; wait: before the first "
        "solve (5-30 s once per robot, topology and N; later runs find them); off",
    )


def _marker_gate(text: str) -> float | None:
    """``--marker-gate``: ``"off"`` or a length in mm, as ``EstimatorOptions.marker_gate`` (m)."""
    if text.strip().lower() == "off":
        return None
    try:
        mm = float(text)
    except ValueError:
        mm = math.nan
    if not (math.isfinite(mm) and mm >= 0):
        raise argparse.ArgumentTypeError(f"expected a length >= 0 in mm or 'off', got {text!r}")
    return mm * 1e-3


def add_marker_gate(p: Any) -> None:
    """``--marker-gate`` (``EstimatorOptions.marker_gate``) on the parser ``p``."""
    p.add_argument(
        "--marker-gate",
        type=_marker_gate,
        default=10e-3,
        metavar="MM",
        help="drop a marker farther from its neighbour than their arc-length difference plus "
        "this many mm (a ghost or a swapped label: no backbone can carry it), treated as "
        "missing; default 10; 'off' keeps every marker",
    )


def parse_floats(text: str, name: str, count: int | None = None) -> tuple[float, ...]:
    """``"0.3,-0.01"`` -> ``(0.3, -0.01)``; empty items are skipped.

    Raises
    ------
    ConfigurationError
        (exit code 2) An item is not a number, or ``count`` numbers were expected.
    """
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip() != "")
    except ValueError as err:
        raise ConfigurationError(f"{name}: expected comma-separated numbers, got {text!r}") from err
    if count is not None and len(values) != count:
        raise ConfigurationError(f"{name}: expected {count} comma-separated numbers, got {text!r}")
    return values


def format_table(rows: Sequence[tuple[str, str]]) -> str:
    """Two aligned columns, one ``name  value`` line per row (the commands' stdout)."""
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)

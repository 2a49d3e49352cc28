"""Small validators shared by the domain types; each raises a CtcrError subclass naming the field."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import ConfigurationError, CtcrError


def finite_float(name: str, value: Any, error: type[CtcrError] = ConfigurationError) -> float:
    """Return ``value`` as a finite float or raise ``error`` naming ``name``."""
    if isinstance(value, bool):
        raise error(f"{name} must be a number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise error(f"{name} must be a number, got {value!r}") from err
    if not math.isfinite(out):
        raise error(f"{name} must be finite, got {out!r}")
    return out


def positive_float(name: str, value: Any, error: type[CtcrError] = ConfigurationError) -> float:
    """Return ``value`` as a finite float > 0 or raise ``error`` naming ``name``."""
    out = finite_float(name, value, error)
    if out <= 0.0:
        raise error(f"{name} must be > 0, got {out!r}")
    return out


def finite_vector(
    name: str,
    value: Any,
    length: int | None = None,
    error: type[CtcrError] = ConfigurationError,
) -> np.ndarray:
    """Return ``value`` as a 1-D finite float array (optionally of a given length)."""
    if isinstance(value, (str, bytes)):
        raise error(f"{name} must be a sequence of numbers, got {value!r}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise error(f"{name} must be a sequence of numbers, got {value!r}") from err
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise error(f"{name} must be 1-D, got shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise error(f"{name} must have {length} entries, got {arr.shape[0]}: {_short(value)}")
    bad = ~np.isfinite(arr)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise error(f"{name}[{k}] must be finite, got {float(arr[k])!r}")
    return arr


def _short(value: Any) -> str:
    text = repr(list(value)) if isinstance(value, Sequence) else repr(value)
    return text if len(text) < 120 else text[:117] + "..."

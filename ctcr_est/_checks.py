"""Small validators shared by the domain types; each raises a CtcrError subclass naming the field."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import ConfigurationError, CtcrError, MeasurementError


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
    arr = real_array(name, value, "a sequence of numbers", error)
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


def real_array(
    name: str, value: Any, expected: str, error: type[CtcrError] = MeasurementError
) -> np.ndarray:
    """``value`` as a float array; complex numbers (whose imaginary part numpy would drop with
    a warning), strings and ragged nesting raise ``error`` naming ``name`` and ``expected``."""
    if isinstance(value, (str, bytes)):
        raise error(f"{name} must be {expected}, got {_short(value)}")
    try:
        raw = np.asarray(value)
        if np.iscomplexobj(raw):
            raise error(f"{name} must be real numbers, got complex values (dtype {raw.dtype})")
        if raw.dtype.kind not in "biuf":
            raw = np.asarray(value, dtype=float)  # an object array of numbers, or refuses
        return raw.astype(float, copy=False)
    except (TypeError, ValueError) as err:
        if isinstance(err, CtcrError):
            raise
        raise error(f"{name} must be {expected}: {err}") from err


def _short(value: Any) -> str:
    seq = isinstance(value, Sequence) and not isinstance(value, (str, bytes))
    text = repr(list(value)) if seq else repr(value)
    return text if len(text) < 120 else text[:117] + "..."


def check_markers(markers: Any, s_markers: Any, S: float) -> tuple[np.ndarray, np.ndarray]:
    """Validate one frame of markers and their arc lengths.

    Parameters
    ----------
    markers : array_like, shape (K, 3)
        Positions (m); a row is all NaN (missing marker) or finite.
    s_markers : array_like, shape (K,), or None
        Arc lengths (m) in ``(0, S]``; default K evenly spaced on ``(0, S]``.
    S : float
        Robot length (m).

    Returns
    -------
    (markers (K, 3), s_markers (K,))

    Raises
    ------
    MeasurementError
        Wrong shapes, partly-NaN rows, infinities, arc lengths outside ``(0, S]``.
    """
    y = real_array("markers", markers, "a (K, 3) array of numbers", MeasurementError)
    if y.ndim != 2 or y.shape[1] != 3:
        raise MeasurementError(f"markers must have shape (K, 3), got {y.shape}")
    K = y.shape[0]
    if s_markers is None:
        s = S * np.arange(1, K + 1) / K
    else:
        s = np.asarray(s_markers, dtype=float)
        if s.shape != (K,):
            raise MeasurementError(f"s_markers must have shape ({K},) like markers, got {s.shape}")
        bad = ~np.isfinite(s) | (s <= 0) | (s > S * (1 + 1e-12))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise MeasurementError(f"s_markers[{k}] = {s[k]!r} m must lie in (0, S] = (0, {S!r}]")
    rows_nan = np.isnan(y).any(axis=1)
    partial = rows_nan & ~np.isnan(y).all(axis=1)
    if partial.any():
        k = int(np.flatnonzero(partial)[0])
        raise MeasurementError(
            f"markers[{k}] = {y[k].tolist()} is partly NaN: a row is all NaN or none"
        )
    if np.isinf(y).any():
        k = int(np.flatnonzero(np.isinf(y).any(axis=1))[0])
        raise MeasurementError(f"markers[{k}] = {y[k].tolist()} is not finite")
    return y, s


def check_marker_reach(
    markers: np.ndarray, S: float, name: str = "markers", s_markers: np.ndarray | None = None
) -> None:
    """Refuse markers the robot cannot reach, naming the likely unit.

    A marker on a robot of length ``S`` lies at most ``S`` from the base; farther than ``1.2 S
    + 10 mm`` (room for a registration error) is a unit or frame problem, found before any
    solve. If the positions fit the robot once read as millimetres or centimetres, the error
    says so. With ``s_markers``, marker ``k`` (at arc length ``s_k``) may lie at most ``s_k +
    0.2 S + 10 mm`` from the base: farther means the markers are out of order (tip first?).

    Parameters
    ----------
    markers : ndarray, shape (K, 3) or (T, K, 3)
        Positions (m); NaN rows are ignored.
    S : float
        Robot length (m) at the configuration.
    name : str
        What the markers are called in the message.
    s_markers : ndarray, shape (K,), optional
        Arc lengths (m) of the markers.

    Raises
    ------
    MeasurementError
    """
    pts = np.asarray(markers, dtype=float)
    limit = 1.2 * S + 0.01
    # fast path (every frame of a stream): squared distances, NaN rows ignored by fmax; an
    # overflow to inf or anything beyond a limit takes the exact path below for the message
    with np.errstate(over="ignore", invalid="ignore"):
        r2 = np.einsum("...i,...i->...", pts, pts)
        if r2.size and float(np.fmax.reduce(r2, axis=None)) <= limit * limit:
            if s_markers is None:
                return
            reach = np.asarray(s_markers, dtype=float) + 0.2 * S + 0.01
            if not (r2 > reach * reach).any():
                return
    pts = pts[np.isfinite(pts).all(axis=-1)]
    if not pts.size:
        return
    with np.errstate(over="ignore"):  # 1e300 markers: the norm overflows, the check still holds
        far = float(np.linalg.norm(pts, axis=-1).max())
    if not np.isfinite(far):
        far = float(np.abs(pts).max())
    for unit, factor in (("millimetres", 1e-3), ("centimetres", 1e-2)):
        if far > limit and far * factor <= limit:
            raise MeasurementError(
                f"{name}: a marker lies {far:.4g} m from the robot base but the robot is only "
                f"{S:.4g} m long; the positions look like {unit}: convert them to metres"
            )
    if far > limit:
        raise MeasurementError(
            f"{name}: a marker lies {far:.4g} m from the robot base but the robot is only "
            f"{S:.4g} m long: check the units and that the markers are registered to the robot "
            "base frame"
        )
    if s_markers is None:
        return
    pts = np.asarray(markers, dtype=float)
    with np.errstate(invalid="ignore"):
        reach = np.linalg.norm(pts, axis=-1)  # (..., K), NaN for missing rows
        over = reach > np.asarray(s_markers, dtype=float) + 0.2 * S + 0.01
    if over.any():
        idx = np.argwhere(over)[0]
        k = int(idx[-1])
        raise MeasurementError(
            f"{name}[{k}] lies {float(reach[tuple(idx)]):.4g} m from the robot base but sits at "
            f"arc length {float(np.asarray(s_markers)[k]):.4g} m: the markers must be in backbone "
            "order from the base (reversed?) and registered to the robot base frame"
        )

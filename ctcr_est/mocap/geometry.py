"""Geometry of marker data: tracker-to-base registration and marker-slot assignment.

- :class:`RigidTransform` maps points from the tracker (motion-capture) frame to the robot base
  frame, ``p_base = R @ p_tracker + t``. It is read from a TOML file or fitted to base markers
  of known base-frame coordinates (:meth:`RigidTransform.fit`, Kabsch/Umeyama without scale).
- :func:`assign_markers` matches the unlabeled points of one frame to K backbone marker slots
  (gated Hungarian assignment); :func:`order_along_backbone` gives a first assignment without a
  prediction; :func:`assign_trajectory` runs both over a whole trajectory.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

import numpy as np
import tomllib
from scipy.optimize import linear_sum_assignment

from .._checks import finite_vector, positive_float
from .._io import atomic_write_text
from ..errors import ConfigurationError, DataFileError, MeasurementError
from .trajectory import MarkerTrajectory

__all__ = [
    "RigidTransform",
    "Registration",
    "Assignment",
    "assign_markers",
    "order_along_backbone",
    "assign_trajectory",
    "register_from_trajectory",
]

_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
_TOML_KEYS = {"rotation", "quaternion", "quaternion_order", "translation", "units", "description"}


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class RigidTransform:
    """A proper rigid motion ``p -> R p + t`` (tracker frame to robot base frame).

    Parameters
    ----------
    R : array_like, shape (3, 3)
        Rotation matrix, orthonormal with determinant +1 (to 1e-6).
    t : array_like, shape (3,)
        Translation (m).
    """

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.array(self.R, dtype=float)
        if R.shape != (3, 3) or not np.isfinite(R).all():
            raise ConfigurationError(f"rotation must be a finite 3x3 matrix, got {R.tolist()}")
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise ConfigurationError(
                f"rotation must be orthonormal with det +1 (R^T R - I max {err:.2e}, det "
                f"{np.linalg.det(R):.6f}): {R.tolist()}"
            )
        t = finite_vector("translation", self.t, 3)
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @classmethod
    def identity(cls) -> RigidTransform:
        """The identity transform."""
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_quaternion(
        cls, quaternion: Any, translation: Any, order: str = "wxyz"
    ) -> RigidTransform:
        """From a unit quaternion (``order`` ``"wxyz"`` or ``"xyzw"``, normalised here) and t (m)."""
        q = finite_vector("quaternion", quaternion, 4)
        if order == "xyzw":
            q = q[[3, 0, 1, 2]]
        elif order != "wxyz":
            raise ConfigurationError(f"quaternion_order must be 'wxyz' or 'xyzw', got {order!r}")
        if np.linalg.norm(q) < 1e-9:
            raise ConfigurationError(f"quaternion must be non-zero, got {q.tolist()}")
        return cls(_quat_to_matrix(q), np.asarray(translation, dtype=float))

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> RigidTransform:
        """Read a transform from a TOML file.

        Keys: ``rotation = [[..], [..], [..]]`` or ``quaternion = [w, x, y, z]`` (with optional
        ``quaternion_order = "xyzw"``); ``translation = [x, y, z]``; ``units = "m" | "cm" |
        "mm"`` for the translation (default m); optional ``description``. Unknown keys are an
        error.

        Raises
        ------
        DataFileError
            The file is missing or not valid TOML.
        ConfigurationError
            Unknown or missing keys, or bad values (the message names the key and file).
        """
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError as err:
            raise DataFileError(f"registration file {str(p)!r} does not exist") from err
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise DataFileError(f"{p}: cannot read as TOML ({err})") from err
        unknown = sorted(set(data) - _TOML_KEYS)
        if unknown:
            raise ConfigurationError(f"{p}: unknown key(s) {unknown}; known: {sorted(_TOML_KEYS)}")
        units = data.get("units", "m")
        if units not in _UNITS:
            raise ConfigurationError(f"{p}: units must be one of {list(_UNITS)}, got {units!r}")
        if "translation" not in data:
            raise ConfigurationError(f"{p}: missing key 'translation'")
        if ("rotation" in data) == ("quaternion" in data):
            raise ConfigurationError(f"{p}: give exactly one of 'rotation' and 'quaternion'")
        try:
            t = finite_vector(f"{p}: translation", data["translation"], 3) * _UNITS[units]
            if "rotation" in data:
                return cls(np.asarray(data["rotation"], dtype=float), t)
            return cls.from_quaternion(
                data["quaternion"], t, order=data.get("quaternion_order", "wxyz")
            )
        except (TypeError, ValueError) as err:
            if isinstance(err, ConfigurationError):
                raise ConfigurationError(f"{p}: {err}") from err
            raise ConfigurationError(f"{p}: bad rotation/translation ({err})") from err

    def to_toml(self, path: str | os.PathLike[str], description: str = "") -> Path:
        """Write ``rotation``, ``translation`` (m) and ``units = "m"`` to a TOML file, atomically."""
        rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in self.R)
        lines = []
        if description:
            lines.append(f"description = {description!r}".replace("'", '"'))
        lines += [
            f"rotation = [{rows}]",
            "translation = [" + ", ".join(repr(float(v)) for v in self.t) + "]",
            'units = "m"',
        ]
        return atomic_write_text(path, "\n".join(lines) + "\n")

    def inverse(self) -> RigidTransform:
        """The inverse motion (base frame to tracker frame)."""
        return RigidTransform(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: RigidTransform) -> RigidTransform:
        """Composition: ``(A @ B)(p) = A(B(p))``."""
        if not isinstance(other, RigidTransform):
            return NotImplemented
        return RigidTransform(self.R @ other.R, self.R @ other.t + self.t)

    @overload
    def apply(self, x: MarkerTrajectory) -> MarkerTrajectory: ...

    @overload
    def apply(self, x: np.ndarray) -> np.ndarray: ...

    def apply(self, x: Any) -> Any:
        """Map points or a whole trajectory.

        Parameters
        ----------
        x : ndarray, shape (..., 3), or MarkerTrajectory
            Points (m) in the tracker frame; NaN rows stay NaN.

        Returns
        -------
        ndarray, shape (..., 3), or MarkerTrajectory
            The points in the base frame; a trajectory's ``source`` gains ``"registration"``
            with ``R`` and ``t``.
        """
        if isinstance(x, MarkerTrajectory):
            pos = self.apply(x.positions)
            return x.with_positions(pos, registration={"R": self.R.tolist(), "t": self.t.tolist()})
        pts = np.asarray(x, dtype=float)
        if pts.shape[-1:] != (3,):
            raise MeasurementError(f"points must have shape (..., 3), got {pts.shape}")
        return pts @ self.R.T + self.t

    @classmethod
    def fit(
        cls,
        tracker_points: Any,
        base_points: Any,
        *,
        labels: Sequence[str] | None = None,
    ) -> Registration:
        """Least-squares rigid transform with ``base ~ R tracker + t`` (Kabsch/Umeyama).

        Parameters
        ----------
        tracker_points : array_like, shape (N, 3)
            The base markers measured in the tracker frame (m); NaN rows are left out.
        base_points : array_like, shape (N, 3)
            The same markers' known coordinates in the base frame (m).
        labels : sequence of str, optional
            Names of the N markers, for messages and the per-marker residuals.

        Returns
        -------
        Registration
            The transform, the RMS residual (m) and per-marker residuals (N,) m.

        Raises
        ------
        MeasurementError
            Shapes differ, fewer than 3 usable markers, or the markers are (nearly) collinear.
        """
        a = np.asarray(tracker_points, dtype=float)
        b = np.asarray(base_points, dtype=float)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape:
            raise MeasurementError(
                f"tracker_points and base_points must both have shape (N, 3), got {a.shape} "
                f"and {b.shape}"
            )
        names = list(labels) if labels is not None else [f"#{i}" for i in range(a.shape[0])]
        if len(names) != a.shape[0]:
            raise MeasurementError(f"labels has {len(names)} entries for {a.shape[0]} points")
        if not np.isfinite(b).all():
            i = int(np.flatnonzero(~np.isfinite(b).all(axis=1))[0])
            raise MeasurementError(f"base_points[{i}] ({names[i]}) must be finite: {b[i].tolist()}")
        ok = np.isfinite(a).all(axis=1)
        if ok.sum() < 3:
            raise MeasurementError(
                f"registration needs at least 3 measured base markers, got {int(ok.sum())} "
                f"(missing: {[n for n, g in zip(names, ok) if not g]})"
            )
        A, B = a[ok], b[ok]
        ca, cb = A.mean(axis=0), B.mean(axis=0)
        A0, B0 = A - ca, B - cb
        sv_b = np.linalg.svd(B0, compute_uv=False)
        sv_a = np.linalg.svd(A0, compute_uv=False)
        spread = max(sv_b[0], 1e-12)
        if sv_b[1] < 1e-6 * spread or sv_a[1] < 1e-6 * max(sv_a[0], 1e-12):
            raise MeasurementError(
                f"registration markers {[n for n, g in zip(names, ok) if g]} are collinear "
                f"(singular values of the base points {np.round(sv_b, 9).tolist()} m); "
                "use at least 3 non-collinear markers"
            )
        H = A0.T @ B0
        U, _, Vt = np.linalg.svd(H)
        d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
        R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
        t = cb - R @ ca
        T = cls(R, t)
        res = np.full(a.shape[0], np.nan)
        res[ok] = np.linalg.norm(T.apply(A) - B, axis=1)
        rms = float(math.sqrt(np.mean(res[ok] ** 2)))
        return Registration(T, rms, res, tuple(names))


@dataclass(frozen=True)
class Registration:
    """Result of :meth:`RigidTransform.fit`.

    Attributes
    ----------
    transform : RigidTransform
        Tracker frame to base frame.
    rms : float
        Root-mean-square registration residual over the used markers (m).
    residuals : ndarray, shape (N,)
        Per-marker distance after registration (m); NaN for markers not measured.
    labels : tuple of str
        Marker names (N).
    """

    transform: RigidTransform
    rms: float
    residuals: np.ndarray
    labels: tuple[str, ...]


def register_from_trajectory(
    trajectory: MarkerTrajectory, base_points: Mapping[str, Sequence[float]]
) -> Registration:
    """Fit the tracker-to-base transform from base markers seen in a (static) recording.

    Parameters
    ----------
    trajectory : MarkerTrajectory
        A recording holding the base markers (tracker frame, m).
    base_points : mapping of label to (3,) m
        Known base-frame coordinates of the base markers, by label in ``trajectory``.

    Returns
    -------
    Registration
        Fitted on each marker's mean position over the frames where it is seen.
    """
    labels = list(base_points)
    sub = trajectory.select(labels)
    seen = ~sub.missing
    mean = np.full((len(labels), 3), np.nan)
    for k in range(len(labels)):
        if seen[:, k].any():
            mean[k] = sub.positions[seen[:, k], k].mean(axis=0)
    base = np.array(
        [
            finite_vector(f"base_points[{lab!r}]", base_points[lab], 3, MeasurementError)
            for lab in labels
        ]
    )
    return RigidTransform.fit(mean, base, labels=labels)


def register_to_shape(
    trajectory: MarkerTrajectory,
    model_points: Any,
    *,
    frames: int = 30,
    max_outliers: int = 2,
) -> Registration:
    """Fit the tracker-to-base transform by matching the backbone markers to a model shape.

    For takes without base-plate markers: each marker's mean position over the first
    ``frames`` frames where it is seen (tracker frame) is fitted rigidly to ``model_points``
    (e.g. the unloaded robot's markers at the take's configuration, base frame). The worst
    marker is left out and the fit repeated while its residual exceeds 3x the median residual
    and 1 mm (at most ``max_outliers`` times, keeping at least 4 markers): one knocked or
    swapped marker does not tilt the registration. The first frames should be unloaded or
    nearly so: a deflection there becomes part of the transform.

    Parameters
    ----------
    trajectory : MarkerTrajectory
        Backbone markers in backbone order (tracker frame, m), ``K`` of them.
    model_points : array_like, shape (K, 3)
        Where the same markers are in the base frame (m).
    frames : int
        Leading frames averaged (>= 1).
    max_outliers : int
        Most markers left out as outliers (>= 0).

    Returns
    -------
    Registration
        The transform, RMS residual over the markers kept (m), per-marker residuals (NaN for
        the ones left out or never seen).
    """
    pts = np.asarray(model_points, dtype=float)
    K = trajectory.positions.shape[1]
    if pts.shape != (K, 3) or not np.isfinite(pts).all():
        raise MeasurementError(
            f"model_points must be finite with shape ({K}, 3) like the trajectory's markers, got "
            f"{pts.shape}"
        )
    if not isinstance(frames, int) or isinstance(frames, bool) or frames < 1:
        raise ConfigurationError(f"frames must be an integer >= 1, got {frames!r}")
    head = trajectory.positions[:frames]
    seen = ~np.isnan(head[:, :, 0])
    mean = np.full((K, 3), np.nan)
    for k in range(K):
        if seen[:, k].any():
            mean[k] = head[seen[:, k], k].mean(axis=0)
    labels = list(trajectory.labels)
    keep = np.isfinite(mean).all(axis=1)
    with np.errstate(over="ignore", invalid="ignore"):  # absurd values: the RMS check below
        reg = RigidTransform.fit(np.where(keep[:, None], mean, np.nan), pts, labels=labels)
        for _ in range(max(int(max_outliers), 0)):
            res = reg.residuals
            ok = np.isfinite(res)
            if ok.sum() <= 4:
                break
            worst = int(np.nanargmax(res))
            if res[worst] <= max(3.0 * float(np.nanmedian(res[ok])), 1e-3):
                break
            keep[worst] = False
            reg = RigidTransform.fit(np.where(keep[:, None], mean, np.nan), pts, labels=labels)
    if not np.isfinite(reg.rms):
        size = float(np.nanmax(np.abs(mean)))
        raise MeasurementError(
            f"the registration to the model shape has no finite residual (marker coordinates up "
            f"to {size:.3g}): check the markers' units (m) and values"
        )
    residuals = np.where(keep, reg.residuals, np.nan)
    return Registration(reg.transform, reg.rms, residuals, reg.labels)


@dataclass(frozen=True)
class Assignment:
    """Result of :func:`assign_markers` for one frame.

    Attributes
    ----------
    positions : ndarray, shape (K, 3)
        Assigned point per slot (m); NaN rows for slots left empty.
    indices : ndarray, shape (K,) int
        Index into the measured points per slot, -1 when empty.
    assigned : int
        Slots filled.
    dropped : int
        Slots left empty (``K - assigned``).
    ghosts : int
        Measured (finite) points assigned to no slot (reflections, stray markers...).
    """

    positions: np.ndarray
    indices: np.ndarray
    assigned: int
    dropped: int
    ghosts: int


def _points(name: str, value: Any) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise MeasurementError(f"{name} must have shape (n, 3), got {arr.shape}")
    return arr


def assign_markers(points: Any, predicted: Any, gate: float) -> Assignment:
    """Gated nearest-neighbour (Hungarian) assignment of measured points to marker slots.

    Among all assignments that fill the most slots with a point within ``gate`` of the slot's
    prediction, the one with the least total distance is chosen
    (``scipy.optimize.linear_sum_assignment``).

    Parameters
    ----------
    points : array_like, shape (M, 3)
        Measured points of one frame (m); may include ghosts and miss markers; NaN rows ignored.
    predicted : array_like, shape (K, 3)
        Predicted slot positions (m); a NaN row is a slot with no prediction (never assigned).
    gate : float
        Largest accepted distance (m) between a point and its slot's prediction, > 0.

    Returns
    -------
    Assignment
        ``positions (K, 3)`` m, ``indices (K,)`` and the counts.
    """
    pts = _points("points", points)
    pred = _points("predicted", predicted)
    gate = positive_float("gate", gate)
    K = pred.shape[0]
    valid = np.flatnonzero(np.isfinite(pts).all(axis=1))
    slots = np.flatnonzero(np.isfinite(pred).all(axis=1))
    indices = np.full(K, -1, dtype=np.int64)
    if valid.size and slots.size:
        d = np.linalg.norm(pred[slots, None, :] - pts[None, valid, :], axis=2)
        big = 1.0 + 2.0 * gate * (len(slots) + len(valid))  # > any sum of in-gate distances
        cost = np.where(d <= gate, d, big)
        rows, cols = linear_sum_assignment(cost)
        keep = d[rows, cols] <= gate
        indices[slots[rows[keep]]] = valid[cols[keep]]
    out = np.full((K, 3), np.nan)
    hit = indices >= 0
    out[hit] = pts[indices[hit]]
    n = int(hit.sum())
    return Assignment(out, indices, n, K - n, int(valid.size - n))


def order_along_backbone(
    points: Any,
    n_slots: int,
    *,
    base: Sequence[float] = (0.0, 0.0, 0.0),
    max_step: float | None = None,
    s_slots: Sequence[float] | None = None,
) -> Assignment:
    """First assignment without a prediction: chain the points outward from the base.

    Starting from the point nearest ``base``, the nearest unused point is appended until
    ``n_slots`` points are chained or the next step exceeds ``max_step`` (the rest are ghosts).
    Without ``s_slots`` the i-th chained point fills slot i. With ``s_slots`` (the slots' arc
    lengths, m) each chained point goes to the slot whose arc length is nearest its
    along-chain distance from ``base`` (an order-keeping 1-D assignment), so a marker missing in
    the middle leaves its slot empty instead of shifting the rest.

    Parameters
    ----------
    points : array_like, shape (M, 3)
        Measured points (m), in the base frame; NaN rows ignored.
    n_slots : int
        Number of marker slots K.
    base : (3,) m
        Where the backbone starts (the base frame origin by default).
    max_step : float, optional
        Largest accepted distance (m) between consecutive chained points.
    s_slots : sequence of float, optional
        Arc lengths (m) of the K slots, increasing.

    Returns
    -------
    Assignment
        ``positions (K, 3)`` m and counts, as for :func:`assign_markers`.
    """
    pts = _points("points", points)
    if not isinstance(n_slots, int) or n_slots < 1:
        raise ConfigurationError(f"n_slots must be an int >= 1, got {n_slots!r}")
    b = finite_vector("base", base, 3)
    if max_step is not None:
        max_step = positive_float("max_step", max_step)
    valid = list(np.flatnonzero(np.isfinite(pts).all(axis=1)))
    chain: list[int] = []
    cum: list[float] = []
    cur, dist = b, 0.0
    limit = n_slots
    while valid and len(chain) < limit:
        d = np.linalg.norm(pts[valid] - cur, axis=1)
        j = int(np.argmin(d))
        if max_step is not None and chain and d[j] > max_step:
            break
        dist += float(d[j])
        idx = valid.pop(j)
        chain.append(int(idx))
        cum.append(dist)
        cur = pts[idx]
    indices = np.full(n_slots, -1, dtype=np.int64)
    if s_slots is None:
        indices[: len(chain)] = chain
    else:
        s = finite_vector("s_slots", s_slots, n_slots)
        if chain:
            cost = np.abs(np.array(cum)[:, None] - s[None, :])
            rows, cols = linear_sum_assignment(cost)
            indices[cols] = np.array(chain)[rows]
    out = np.full((n_slots, 3), np.nan)
    hit = indices >= 0
    out[hit] = pts[indices[hit]]
    n = int(hit.sum())
    n_valid = int(np.isfinite(pts).all(axis=1).sum())
    return Assignment(out, indices, n, n_slots - n, n_valid - n)


def _fill_prediction(pred: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Fill NaN slot predictions by linear inter/extrapolation over the slot arc lengths."""
    known = np.isfinite(pred).all(axis=1)
    if known.all() or known.sum() < 2:
        return pred
    out = pred.copy()
    sk, pk = s[known], pred[known]
    for i in np.flatnonzero(~known):
        if s[i] < sk[0]:
            a, b = 0, 1
        elif s[i] > sk[-1]:
            a, b = len(sk) - 2, len(sk) - 1
        else:
            b = int(np.searchsorted(sk, s[i]))
            a = b - 1
        w = (s[i] - sk[a]) / (sk[b] - sk[a])
        out[i] = pk[a] + w * (pk[b] - pk[a])
    return out


def assign_trajectory(
    trajectory: MarkerTrajectory,
    n_slots: int,
    gate: float,
    *,
    initial: Any = None,
    base: Sequence[float] = (0.0, 0.0, 0.0),
    max_step: float | None = None,
    s_slots: Sequence[float] | None = None,
    labels: Sequence[str] | None = None,
) -> MarkerTrajectory:
    """Assign a trajectory's (unlabeled) points to K backbone slots, frame by frame.

    Each frame's finite points are assigned (:func:`assign_markers`) to a prediction made of
    the last assigned position of every slot (the last known one across gaps); slots never seen
    yet are predicted by linear inter/extrapolation over ``s_slots`` (or slot index) from the
    seen ones. Until a first frame has points, frames are initialised with
    :func:`order_along_backbone` (unless ``initial`` is given).

    Parameters
    ----------
    trajectory : MarkerTrajectory
        Points in the base frame (m), any number of columns (labels are ignored).
    n_slots : int
        Number of backbone marker slots K.
    gate : float
        Assignment gate (m), > 0.
    initial : array_like, shape (K, 3), optional
        Prediction for the first frame (e.g. from a model); NaN rows allowed.
    base, max_step, s_slots
        As for :func:`order_along_backbone`.
    labels : sequence of str, optional
        Slot labels (default ``slot_1..slot_K``).

    Returns
    -------
    MarkerTrajectory
        ``positions (T, K, 3)`` m; ``source["assignment"]`` holds the totals ``assigned``,
        ``dropped``, ``ghosts``, ``initialised_frames`` and ``gate``.
    """
    if not isinstance(n_slots, int) or n_slots < 1:
        raise ConfigurationError(f"n_slots must be an int >= 1, got {n_slots!r}")
    gate = positive_float("gate", gate)
    names = [f"slot_{k + 1}" for k in range(n_slots)] if labels is None else list(labels)
    if len(names) != n_slots:
        raise ConfigurationError(f"labels has {len(names)} entries for n_slots={n_slots}")
    s = (
        np.arange(n_slots, dtype=float)
        if s_slots is None
        else finite_vector("s_slots", s_slots, n_slots)
    )
    pred = None if initial is None else _points("initial", initial).copy()
    if pred is not None and pred.shape[0] != n_slots:
        raise MeasurementError(f"initial must have shape ({n_slots}, 3), got {pred.shape}")
    T = len(trajectory)
    out = np.full((T, n_slots, 3), np.nan)
    totals = {"assigned": 0, "dropped": 0, "ghosts": 0, "initialised_frames": 0}
    for i in range(T):
        pts = trajectory.positions[i]
        if pred is None or not np.isfinite(pred).all(axis=1).any():
            a = order_along_backbone(pts, n_slots, base=base, max_step=max_step, s_slots=s_slots)
            if a.assigned:
                totals["initialised_frames"] += 1
        else:
            a = assign_markers(pts, _fill_prediction(pred, s), gate)
        out[i] = a.positions
        totals["assigned"] += a.assigned
        totals["dropped"] += a.dropped
        totals["ghosts"] += a.ghosts
        hit = np.isfinite(a.positions).all(axis=1)
        if pred is None:
            pred = np.full((n_slots, 3), np.nan)
        pred[hit] = a.positions[hit]
    meta = dict(trajectory.source)
    meta["assignment"] = dict(totals, gate=gate, n_slots=n_slots)
    return MarkerTrajectory(trajectory.times, out, names, meta)

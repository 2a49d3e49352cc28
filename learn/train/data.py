"""The training data: :class:`TrainingData` (one dataset as checked arrays, with its unloaded
reference and clean markers for augmentation) and the marker layout recorded with a model."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ctcr_est.errors import ConfigurationError, MeasurementError
from ctcr_est.robot import Robot

from ..features import UnloadedReference, unloaded_reference

__all__ = ["TrainingData", "marker_layout_dict"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class TrainingData:
    """One training dataset as arrays.

    Parameters
    ----------
    markers : array_like, shape (n, K, 3)
        Marker positions in the base frame (m), finite.
    q : array_like, shape (n, 2m)
        Configurations, alpha (rad) then beta (m).
    f_body : array_like, shape (n, n_s, 2)
        Body-frame load profile on ``linspace(0, S, n_s)`` (N/m), ``n_s = 50`` by convention.
    f_world : array_like, shape (n, n_s, 3), optional
        World-frame load vectors (N/m); needed for ``network.target_frame = "world"``.
    name : str
        A label for logs and history (e.g. ``"scenario1, 2 peaks"``).
    unloaded : learn.features.UnloadedReference, optional
        The unloaded markers ``p0 (n, K, 3)`` and frames ``R0 (n, K, 3, 3)`` of every sample,
        (and response operators) for the ``"deflection"`` and ``"response"`` encodings.
        Training computes them from the robot and ``q`` when
        absent (:meth:`with_unloaded`), so a user never has to.
    markers_clean : array_like, shape (n, K, 3), optional
        The noise-free markers (m), for ``TrainingOptions(augment=True)``: the ReLU cascades
        then see freshly drawn noise (``marker_noise``, m) and, for the ``"masked"``
        encoding, a fresh dropout of ``0..max_missing`` markers every epoch.
    marker_noise : float
    max_missing : int
    """

    markers: np.ndarray
    q: np.ndarray
    f_body: np.ndarray
    f_world: np.ndarray | None = None
    name: str = ""
    unloaded: UnloadedReference | None = None
    markers_clean: np.ndarray | None = None
    marker_noise: float = 0.0
    max_missing: int = 0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        mk = _float_array("markers", self.markers, 3, missing_rows=True)
        if mk.shape[-1] != 3:
            raise MeasurementError(f"markers must have shape (n, K, 3), got {mk.shape}")
        n = mk.shape[0]
        if n < 2:
            raise MeasurementError(f"a training dataset needs >= 2 samples, got {n}")
        q = _float_array("q", self.q, 2)
        if q.shape[0] != n or q.shape[1] % 2 or q.shape[1] == 0:
            raise MeasurementError(f"q must have shape ({n}, 2m), got {q.shape}")
        fb = _float_array("f_body", self.f_body, 3)
        if fb.shape[0] != n or fb.shape[2] != 2 or fb.shape[1] < 1:
            raise MeasurementError(f"f_body must have shape ({n}, n_s, 2), got {fb.shape}")
        set_(self, "markers", mk)
        set_(self, "q", q)
        set_(self, "f_body", fb)
        if self.f_world is not None:
            fw = _float_array("f_world", self.f_world, 3)
            if fw.shape != (n, fb.shape[1], 3):
                raise MeasurementError(
                    f"f_world must have shape ({n}, {fb.shape[1]}, 3), got {fw.shape}"
                )
            set_(self, "f_world", fw)
        set_(self, "name", str(self.name))
        if self.markers_clean is not None:
            mc = _float_array("markers_clean", self.markers_clean, 3)
            if mc.shape != mk.shape:
                raise MeasurementError(
                    f"markers_clean must have shape {mk.shape} like markers, got {mc.shape}"
                )
            set_(self, "markers_clean", mc)
        if not (math.isfinite(self.marker_noise) and self.marker_noise >= 0):
            raise MeasurementError(f"marker_noise must be >= 0 m, got {self.marker_noise!r}")
        if not isinstance(self.max_missing, int) or not 0 <= self.max_missing < mk.shape[1]:
            raise MeasurementError(
                f"max_missing must be an integer in 0..{mk.shape[1] - 1}, got {self.max_missing!r}"
            )
        if self.unloaded is not None:
            if not isinstance(self.unloaded, UnloadedReference):
                raise MeasurementError(
                    f"unloaded must be an UnloadedReference, got {type(self.unloaded).__name__}"
                )
            if self.unloaded.p0.shape != mk.shape:
                raise MeasurementError(
                    f"unloaded.p0 must have shape {mk.shape} like markers, got "
                    f"{self.unloaded.p0.shape}"
                )

    def with_unloaded(
        self,
        robot: Robot,
        kinematics: Any = None,
        response: bool = False,
        progress: bool = False,
        workers: int = 1,
    ) -> TrainingData:
        """This dataset with its unloaded reference (computed from ``robot`` if absent).

        Parameters
        ----------
        robot : Robot
            The robot the data come from.
        kinematics : ctcr_est.kinematics.UnloadedKinematics, optional
            A shared cache of unloaded shapes (one solve per distinct q).
        response : bool
            The reference must also hold the linear-response operators (``"response"``).
        progress : bool
            A progress bar over the solves.
        workers : int
            Processes for the solves.
        """
        if self.unloaded is not None and (not response or self.unloaded.response is not None):
            return self
        log.info("%s: solving the unloaded shapes of %d samples", self.name or "data", self.n)
        ref = unloaded_reference(
            robot, self.q, self.n_markers, kinematics=kinematics, response=response,
            progress=progress, workers=workers,
        )  # fmt: skip
        return dataclasses.replace(self, unloaded=ref)

    @classmethod
    def from_dataset(
        cls, ds: Any, name: str = "", missing: Literal["error", "drop", "keep"] = "error"
    ) -> TrainingData:
        """From any object with ``markers``, ``q``, ``f_body`` (and optionally ``f_world``).

        Parameters
        ----------
        ds : object
            E.g. a :class:`ctcr_est.Dataset`: ``markers (n, K, 3)`` m, ``q (n, 2m)``,
            ``f_body (n, n_s, 2)`` and ``f_world (n, n_s, 3)`` N/m.
        name : str
            Label for logs and history.
        missing : {"error", "drop", "keep"}
            What to do with samples holding a missing marker (a NaN row: not exposed, or
            occluded): raise :class:`MeasurementError`, leave those samples out (logged), or keep
            them (for the ``"masked"`` encoding, which takes missing markers as input).
        """
        markers = np.asarray(ds.markers, dtype=float)
        arrays: dict[str, Any] = {
            "markers": markers,
            "q": np.asarray(ds.q, dtype=float),
            "f_body": np.asarray(ds.f_body, dtype=float),
        }
        f_world = getattr(ds, "f_world", None)
        if f_world is not None:
            arrays["f_world"] = np.asarray(f_world, dtype=float)
        if missing not in ("error", "drop", "keep"):
            raise ConfigurationError(f"missing must be 'error', 'drop' or 'keep', got {missing!r}")
        if missing == "error" and markers.ndim == 3 and np.isnan(markers).any():
            row = int(np.argwhere(np.isnan(markers))[0][0])
            raise MeasurementError(
                f"{name or 'dataset'}: sample {row} has missing markers (NaN); pass "
                "missing='drop' to leave such samples out or missing='keep' for the 'masked' "
                "encoding"
            )
        p0 = getattr(ds, "markers_unloaded", None)
        R0 = getattr(ds, "frames_unloaded", None)
        unloaded = None
        if p0 is not None and R0 is not None:
            unloaded = UnloadedReference(np.asarray(p0, float), np.asarray(R0, float))
        clean = getattr(ds, "markers_clean", None)
        extra: dict[str, Any] = {}
        if clean is not None and np.shape(clean) == markers.shape and np.isfinite(clean).all():
            arrays["markers_clean"] = np.asarray(clean, dtype=float)
            sc = (getattr(ds, "meta", None) or {}).get("scenario", {}) or {}
            extra["marker_noise"] = float(sc.get("marker_noise", 0.0) or 0.0)
            extra["max_missing"] = int(sc.get("max_missing", 0) or 0)
        if missing == "drop" and markers.ndim == 3:
            ok = np.isfinite(markers).all(axis=(1, 2))
            if not ok.all():
                log.info("%s: dropping %d samples with missing markers", name, int((~ok).sum()))
                arrays = {k: v[ok] for k, v in arrays.items()}
                unloaded = unloaded.subset(ok) if unloaded is not None else None
        return cls(**arrays, name=name, unloaded=unloaded, **extra)

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.markers.shape[0]

    @property
    def n_markers(self) -> int:
        """``K``."""
        return self.markers.shape[1]

    @property
    def n_tubes(self) -> int:
        """``m``."""
        return self.q.shape[1] // 2

    @property
    def n_s(self) -> int:
        """Profile grid size."""
        return self.f_body.shape[1]

    def target(self, frame: str) -> np.ndarray:
        """Flat target profile, shape (n, n_s * c), N/m."""
        if frame == "body":
            return self.f_body.reshape(self.n, -1)
        if self.f_world is None:
            raise ConfigurationError(
                f"network.target_frame='world' needs f_world, which dataset {self.name!r} lacks"
            )
        return self.f_world.reshape(self.n, -1)


def _float_array(name: str, value: Any, ndim: int, missing_rows: bool = False) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise MeasurementError(
            f"{name} must be a numeric array, got {type(value).__name__}"
        ) from err
    if arr.ndim != ndim:
        raise MeasurementError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if missing_rows:  # missing markers: rows NaN in all coordinates
        bad &= ~np.isnan(arr).all(axis=-1, keepdims=True)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise MeasurementError(f"{name}{list(idx)} is not finite ({arr[idx]!r})")
    return arr


def marker_layout_dict(layout: Mapping[str, Any] | int | None, K: int) -> dict[str, Any]:
    """Normalise a marker layout description to a JSON-safe dict holding ``"K"``.

    ``None`` means the DESIGN default, ``{"K": K, "rule": "uniform"}`` (K evenly spaced on
    ``(0, S]``); an int is the marker count with that rule.
    """
    if layout is None or (isinstance(layout, int) and not isinstance(layout, bool)):
        k = K if layout is None else int(layout)
        out: dict[str, Any] = {"K": k, "rule": "uniform"}
    elif isinstance(layout, Mapping):
        try:
            out = json.loads(json.dumps(dict(layout)))
        except (TypeError, ValueError) as err:
            raise ConfigurationError(f"marker_layout must be JSON-serialisable: {err}") from err
        out.setdefault("K", K)
    else:
        raise ConfigurationError(f"marker_layout must be a dict or an int, got {layout!r}")
    if out["K"] != K:
        raise ConfigurationError(f"marker_layout K={out['K']!r} but the data has K={K} markers")
    return out

"""Logging robots, markers and force profiles to a rerun recording.

Every function takes a :class:`rerun.RecordingStream` first; ``None`` means "do nothing", so callers
need no ``if``. Library code never starts a viewer: only :func:`open_recording` does, and only when
asked with ``spawn=True``.

Entity paths (all positions in the robot base frame, metres):

===================================  ==========================================================
path                                 what
===================================  ==========================================================
``robot/backbone``                   ``LineStrips3D``: the backbone centreline over ``[0, S]``
                                     (thin, drawn inside the tubes)
``robot/tubes/tube_<i>``             ``LineStrips3D``, one strip per tube ``i = 1..m`` (innermost
                                     first, as in DESIGN.md) over ``s in [0, L_i + beta_i]``,
                                     radius ``d_out / 2``, one colour per tube
``robot/markers/measured``           ``Points3D``: measured markers (NaN rows skipped)
``robot/markers/predicted``          ``Points3D``: model-predicted markers (NaN rows skipped)
``robot/markers/residual``           ``LineStrips3D``: measured -> predicted, where both exist
``robot/forces/<kind>``              ``Arrows3D``: the world-frame force density at the profile
                                     arc lengths (50 arrows), ``kind`` in ``estimate``,
                                     ``tracked``, ``truth`` (or another name of your choosing)
``force/resultant/<kind>``           ``Scalars``: resultant force magnitude ``|int f ds|`` (N)
``force/centroid_mm/<kind>``         ``Scalars``: force centroid ``int s|f| / int |f|`` (mm)
===================================  ==========================================================

Timelines: ``frame`` (sequence, the frame index) and ``time`` (duration, seconds), both set by
:func:`set_frame` (which :func:`log_frame` calls).

Force arrows are ``f_world * scale`` with ``scale`` in metres of arrow per N/m. Unless a call
names one, a recording's scale is fixed by the first non-zero profile logged to it, so that its
largest arrow is :data:`ARROW_FRACTION` (20 %) of the robot length (:func:`default_force_scale`);
every later frame and kind reuses it, so arrows are comparable over time and between kinds. Fix it
up front with :func:`set_force_scale` (e.g. from the largest force in a data set).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ._checks import finite_float, positive_float
from .configuration import Configuration
from .errors import ConfigurationError, CtcrError, LoadError, MeasurementError
from .estimate import ForceEstimate
from .metrics import force_centroid, resultant_force
from .robot import Robot
from .shape import Shape, body_to_world

if TYPE_CHECKING:  # pragma: no cover - typing only
    import rerun as rr

__all__ = [
    "ARROW_FRACTION",
    "BACKBONE_PATH",
    "FORCE_KINDS",
    "MARKERS_MEASURED_PATH",
    "MARKERS_PREDICTED_PATH",
    "MARKERS_RESIDUAL_PATH",
    "default_force_scale",
    "force_path",
    "log_forces",
    "log_frame",
    "log_markers",
    "log_robot",
    "log_scalars",
    "open_recording",
    "close_recording",
    "set_force_scale",
    "set_frame",
    "tube_path",
]

logger = logging.getLogger(__name__)

BACKBONE_PATH = "robot/backbone"
MARKERS_MEASURED_PATH = "robot/markers/measured"
MARKERS_PREDICTED_PATH = "robot/markers/predicted"
MARKERS_RESIDUAL_PATH = "robot/markers/residual"
FORCE_KINDS = ("estimate", "tracked", "truth")
ARROW_FRACTION = 0.2
"""Default length of the largest force arrow, as a fraction of the robot length."""

_KIND_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_TUBE_COLOURS = (
    (230, 230, 230),
    (150, 160, 185),
    (95, 105, 140),
    (70, 70, 90),
    (180, 170, 140),
)
_KIND_COLOURS = {
    "estimate": (255, 140, 0),
    "tracked": (30, 144, 255),
    "truth": (46, 184, 64),
}
_OTHER_COLOURS = ((200, 60, 200), (0, 190, 190), (150, 90, 40), (120, 120, 0))
_MEASURED_COLOUR = (220, 30, 60)
_PREDICTED_COLOUR = (250, 200, 40)


@dataclass
class _RecordingState:
    force_scale: float | None = None
    styled: set[str] = field(default_factory=set)


_STATE: weakref.WeakKeyDictionary[Any, _RecordingState] = weakref.WeakKeyDictionary()


def _state(rec: Any) -> _RecordingState:
    try:
        return _STATE.setdefault(rec, _RecordingState())
    except TypeError:  # not weak-referenceable: keep no state
        return _RecordingState()


def _rr() -> Any:
    import rerun as rr

    return rr


# ---------------------------------------------------------------------------- paths and helpers
def tube_path(i: int) -> str:
    """Entity path of tube ``i`` (1-based, innermost first): ``robot/tubes/tube_<i>``."""
    return f"robot/tubes/tube_{int(i)}"


def force_path(kind: str) -> str:
    """Entity path of the force arrows of ``kind``: ``robot/forces/<kind>``."""
    return f"robot/forces/{_check_kind(kind)}"


def _check_kind(kind: Any) -> str:
    if not isinstance(kind, str) or not _KIND_RE.match(kind):
        raise ConfigurationError(
            f"kind must be a name of letters, digits, '_' or '-' (e.g. one of {FORCE_KINDS}), "
            f"got {kind!r}"
        )
    return kind


def _kind_colour(kind: str) -> tuple[int, int, int]:
    if kind in _KIND_COLOURS:
        return _KIND_COLOURS[kind]
    return _OTHER_COLOURS[sum(kind.encode()) % len(_OTHER_COLOURS)]


def _points(name: str, value: Any, error: type[CtcrError] = MeasurementError) -> np.ndarray:
    """``value`` as an (n, 3) float array whose rows are finite or entirely NaN."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise error(f"{name} must be an array of shape (K, 3), got {type(value).__name__}") from err
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise error(f"{name} must have shape (K, 3) in m, got shape {arr.shape}")
    nan = np.isnan(arr)
    partial = nan.any(axis=1) & ~nan.all(axis=1)
    if partial.any():
        k = int(np.flatnonzero(partial)[0])
        raise error(f"{name}[{k}] mixes NaN and numbers: {arr[k].tolist()} (missing = 3 NaN)")
    if np.isinf(arr).any():
        k = int(np.flatnonzero(np.isinf(arr).any(axis=1))[0])
        raise error(f"{name}[{k}] must be finite or all NaN, got {arr[k].tolist()}")
    return arr


def default_force_scale(length: float, peak: float, fraction: float = ARROW_FRACTION) -> float:
    """Arrow scale that draws a force density of ``peak`` as ``fraction * length`` long.

    Parameters
    ----------
    length : float
        Robot length ``S`` (m), > 0.
    peak : float
        Largest force-density magnitude to draw (N/m), > 0.
    fraction : float
        Length of that arrow as a fraction of ``length``, > 0 (default 0.2).

    Returns
    -------
    float
        Scale in m of arrow per N/m: ``fraction * length / peak``.
    """
    length = positive_float("length", length)
    peak = positive_float("peak", peak, error=LoadError)
    fraction = positive_float("fraction", fraction)
    return fraction * length / peak


def set_force_scale(rec: rr.RecordingStream | None, scale: float) -> None:
    """Fix the force-arrow scale (m per N/m, > 0) of recording ``rec`` for all later frames."""
    scale = positive_float("scale", scale)
    if rec is None:
        return
    _state(rec).force_scale = scale


def set_frame(rec: rr.RecordingStream | None, frame: int, time_s: float) -> None:
    """Set the ``frame`` (sequence) and ``time`` (duration, s) timelines for what follows.

    Parameters
    ----------
    rec : rerun.RecordingStream or None
        The recording (None: do nothing).
    frame : int
        Frame index.
    time_s : float
        Time of the frame (s), finite.
    """
    if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)):
        raise ConfigurationError(f"frame must be an integer, got {frame!r}")
    time_s = finite_float("time_s", time_s)
    if rec is None:
        return
    rec.set_time("frame", sequence=int(frame))
    rec.set_time("time", duration=time_s)


# ---------------------------------------------------------------------------- robot
def log_robot(
    rec: rr.RecordingStream | None,
    robot: Robot,
    q: Configuration,
    shape: Shape,
    *,
    backbone_radius: float | None = None,
    colours: Sequence[Sequence[int]] | None = None,
) -> None:
    """Log the backbone and every tube with its real outer radius.

    Tube ``i`` (``robot/tubes/tube_<i>``, 1-based) is drawn along the backbone over the arc
    lengths it covers, ``s in [0, L_i + beta_i]``, as a strip of radius ``d_out_i / 2``; the
    backbone (``robot/backbone``) is a thin strip over ``[0, S]``.

    Parameters
    ----------
    rec : rerun.RecordingStream or None
        The recording (None: do nothing).
    robot : Robot
        The robot; its tubes give the radii.
    q : Configuration
        The configuration ``shape`` was solved for; its ``beta`` says where each tube ends.
    shape : Shape
        The solved backbone, ``shape.s`` (n,) m and ``shape.p`` (n, 3) m.
    backbone_radius : float, optional
        Radius of the centreline strip (m); default a third of the innermost tube's radius.
    colours : sequence of RGB triples, optional
        One colour per tube (0-255); default a palette of greys and blues.

    Raises
    ------
    ConfigurationError
        ``q`` is invalid for ``robot``, or ``shape`` has another length than ``L_1 + beta_1``.
    """
    if not isinstance(robot, Robot):
        raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
    if not isinstance(shape, Shape):
        raise ConfigurationError(f"shape must be a Shape, got {type(shape).__name__}")
    S = robot.length(q)  # validates q
    if abs(shape.length - S) > 1e-6 * max(S, 1e-3):
        raise ConfigurationError(
            f"shape has length {shape.length!r} m but q gives S = L_1 + beta_1 = {S!r} m: "
            "was it solved for another configuration?"
        )
    m = robot.n_tubes
    if colours is None:
        colours = [_TUBE_COLOURS[i % len(_TUBE_COLOURS)] for i in range(m)]
    elif len(colours) != m:
        raise ConfigurationError(f"colours needs {m} entries (one per tube), got {len(colours)}")
    if backbone_radius is None:
        backbone_radius = robot.tubes[0].d_out / 6.0
    backbone_radius = positive_float("backbone_radius", backbone_radius)
    if rec is None:
        return
    rr = _rr()
    s_all = np.unique(shape.s)
    rec.log(
        BACKBONE_PATH,
        rr.LineStrips3D([shape.position(s_all)], radii=[backbone_radius], colors=[(40, 40, 40)]),
    )
    for i, (tube, beta) in enumerate(zip(robot.tubes, q.beta)):
        s_end = min(tube.L + beta, S)
        s_tube = np.append(s_all[s_all < s_end], s_end)
        rec.log(
            tube_path(i + 1),
            rr.LineStrips3D(
                [shape.position(s_tube)],
                radii=[tube.d_out / 2.0],
                colors=[tuple(int(c) for c in colours[i])],
                labels=[f"tube {i + 1}"],
            ),
        )


# ---------------------------------------------------------------------------- markers
def log_markers(
    rec: rr.RecordingStream | None,
    measured: Any,
    predicted: Any = None,
    *,
    labels: Sequence[str] | None = None,
    radius: float = 1.5e-3,
) -> None:
    """Log measured (and predicted) marker positions; NaN rows are skipped.

    ``robot/markers/measured`` always gets a (possibly empty) point cloud, so a frame with every
    marker missing shows none. When ``predicted`` is given, ``robot/markers/predicted`` gets its
    finite rows and ``robot/markers/residual`` one segment per marker present in both; when it is
    None, neither is logged.

    Parameters
    ----------
    rec : rerun.RecordingStream or None
        The recording (None: do nothing).
    measured : array_like, shape (K, 3)
        Measured markers (m), robot base frame; a missing marker is a row of NaN.
    predicted : array_like, shape (K, 3), optional
        Model-predicted markers (m), e.g. ``ForceEstimate.markers_model``.
    labels : sequence of str, length K, optional
        Marker labels shown in the viewer.
    radius : float
        Point radius (m), default 1.5 mm.

    Raises
    ------
    MeasurementError
        Arrays of the wrong shape, partial-NaN or infinite rows, ``predicted`` with another
        ``K``, or ``labels`` of the wrong length.
    """
    meas = _points("measured", measured)
    K = meas.shape[0]
    pred = None
    if predicted is not None:
        pred = _points("predicted", predicted)
        if pred.shape[0] != K:
            raise MeasurementError(f"predicted has {pred.shape[0]} markers but measured has {K}")
    if labels is not None:
        labels = [str(x) for x in labels]
        if len(labels) != K:
            raise MeasurementError(f"labels has {len(labels)} entries but measured has {K} markers")
    radius = positive_float("radius", radius)
    if rec is None:
        return
    rr = _rr()
    ok = ~np.isnan(meas).any(axis=1)
    rec.log(
        MARKERS_MEASURED_PATH,
        rr.Points3D(
            meas[ok].reshape(-1, 3),
            radii=[radius],
            colors=[_MEASURED_COLOUR],
            labels=None if labels is None else [lab for lab, k in zip(labels, ok) if k],
        ),
    )
    if pred is None:
        return
    ok_p = ~np.isnan(pred).any(axis=1)
    rec.log(
        MARKERS_PREDICTED_PATH,
        rr.Points3D(pred[ok_p].reshape(-1, 3), radii=[0.8 * radius], colors=[_PREDICTED_COLOUR]),
    )
    both = ok & ok_p
    rec.log(
        MARKERS_RESIDUAL_PATH,
        rr.LineStrips3D(
            [np.stack([meas[k], pred[k]]) for k in np.flatnonzero(both)],
            radii=[0.25 * radius],
            colors=[_PREDICTED_COLOUR],
        ),
    )


# ---------------------------------------------------------------------------- forces
def _world_profile(
    force: Any, s: Any, shape: Shape | None, name: str = "force"
) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(s (n,), f_world (n, 3))`` from a ForceEstimate or a profile array."""
    if isinstance(force, ForceEstimate):
        s_arr = np.asarray(force.s if s is None else s, dtype=float)
        f = np.asarray(force.f_world, dtype=float)
    else:
        try:
            f = np.asarray(force, dtype=float)
        except (TypeError, ValueError) as err:
            raise LoadError(
                f"{name} must be a ForceEstimate or an array (n, 2) body / (n, 3) world in N/m, "
                f"got {type(force).__name__}"
            ) from err
        if f.ndim != 2 or f.shape[1] not in (2, 3) or f.shape[0] < 2:
            raise LoadError(
                f"{name} must have shape (n, 2) (body) or (n, 3) (world) in N/m, got {f.shape}"
            )
        if s is None:
            if shape is None:
                raise LoadError(f"{name} is a bare array: give its arc lengths s= or a shape=")
            s_arr = np.linspace(0.0, shape.length, f.shape[0])
        else:
            s_arr = np.asarray(s, dtype=float)
        if f.shape[1] == 2:
            if shape is None:
                raise LoadError(
                    f"{name} has body components (n, 2): a Shape is needed to turn them into "
                    "world vectors"
                )
    if s_arr.shape != (f.shape[0],):
        raise LoadError(f"s must have shape ({f.shape[0]},) to match {name}, got {s_arr.shape}")
    if not np.isfinite(s_arr).all():
        raise LoadError(f"s must be finite, got {s_arr.tolist()}")
    if not np.isfinite(f).all():
        k = int(np.flatnonzero(~np.isfinite(f).all(axis=1))[0])
        raise LoadError(f"{name}[{k}] must be finite, got {f[k].tolist()}")
    if f.shape[1] == 2 and shape is not None:
        R = shape.frames(s_arr)
        f = body_to_world(R, f)
    return s_arr, f


def log_forces(
    rec: rr.RecordingStream | None,
    where: Shape | Any,
    force: ForceEstimate | Any,
    kind: str = "estimate",
    *,
    s: Any = None,
    scale: float | None = None,
    radius: float | None = None,
) -> float | None:
    """Log a force profile as world-frame arrows along the backbone at ``robot/forces/<kind>``.

    One arrow per profile sample (50 for a :class:`ForceEstimate`): origin the backbone position
    at that arc length, vector ``f_world * scale``.

    Parameters
    ----------
    rec : rerun.RecordingStream or None
        The recording (None: do nothing).
    where : Shape or array_like, shape (n, 3)
        The backbone (origins are ``where.position(s)``), or the origins themselves (m).
    force : ForceEstimate or array_like, shape (n, 3) or (n, 2)
        The profile: an estimate (its ``s`` and ``f_world``), world vectors (n, 3), or body
        components (n, 2), which need ``where`` to be a Shape (N/m).
    kind : str
        ``"estimate"``, ``"tracked"``, ``"truth"`` (distinct colours) or another name.
    s : array_like, shape (n,), optional
        Arc lengths of the samples (m); default ``force.s``, or ``linspace(0, S, n)``.
    scale : float, optional
        Metres of arrow per N/m. Default: the recording's scale (see the module docstring),
        fixed by the first non-zero profile so that its largest arrow is 20 % of the robot
        length.
    radius : float, optional
        Arrow shaft radius (m); default 0.4 % of the robot length.

    Returns
    -------
    float or None
        The scale used (m per N/m); None when ``rec`` is None or when no scale could be fixed yet
        (a zero profile as the first one logged: its arrows have zero length whatever the scale).
    """
    kind = _check_kind(kind)
    shape = where if isinstance(where, Shape) else None
    s_arr, f_world = _world_profile(force, s, shape)
    if shape is not None:
        origins = shape.position(s_arr)
        length = shape.length
    else:
        origins = _points("where", where, error=LoadError)
        if origins.shape[0] != f_world.shape[0] or np.isnan(origins).any():
            raise LoadError(
                f"where must hold {f_world.shape[0]} finite origins (m) to match the force "
                f"profile, got shape {origins.shape}"
            )
        length = float(np.linalg.norm(np.diff(origins, axis=0), axis=1).sum())
    if scale is not None:
        scale = positive_float("scale", scale)
    if radius is not None:
        radius = positive_float("radius", radius)
    if rec is None:
        return None
    rr = _rr()
    state = _state(rec)
    peak = float(np.linalg.norm(f_world, axis=1).max())
    if scale is None:
        if state.force_scale is None and peak > 0 and length > 0:
            state.force_scale = default_force_scale(length, peak)
            logger.info("force arrows: scale fixed at %.4g m per N/m", state.force_scale)
        scale = state.force_scale
    if radius is None:
        radius = 0.004 * length if length > 0 else 1e-4
    rec.log(
        f"robot/forces/{kind}",
        rr.Arrows3D(
            origins=origins,
            vectors=f_world * (scale if scale is not None else 0.0),
            radii=[radius],
            colors=[_kind_colour(kind)],
        ),
    )
    return scale


def log_scalars(
    rec: rr.RecordingStream | None,
    force: ForceEstimate | Any,
    kind: str = "estimate",
    *,
    s: Any = None,
    shape: Shape | None = None,
) -> None:
    """Log the resultant magnitude (N) and the force centroid (mm) as time series.

    Paths: ``force/resultant/<kind>`` (``|int f_world ds|``, N) and ``force/centroid_mm/<kind>``
    (``int s|f| ds / int |f| ds`` in mm; not logged for a zero profile, which has none).

    Parameters
    ----------
    rec : rerun.RecordingStream or None
        The recording (None: do nothing).
    force : ForceEstimate or array_like, shape (n, 3) or (n, 2)
        The profile (N/m), as for :func:`log_forces`; body components need ``shape``.
    kind : str
        ``"estimate"``, ``"tracked"``, ``"truth"`` or another name.
    s : array_like, shape (n,), optional
        Arc lengths (m); default ``force.s`` or ``linspace(0, shape.length, n)``.
    shape : Shape, optional
        Backbone frames for body-component profiles.
    """
    kind = _check_kind(kind)
    s_arr, f_world = _world_profile(force, s, shape)
    if rec is None:
        return
    rr = _rr()
    state = _state(rec)
    colour = _kind_colour(kind)
    if kind not in state.styled:
        for path, name in (
            (f"force/resultant/{kind}", f"|F| {kind} (N)"),
            (f"force/centroid_mm/{kind}", f"centroid {kind} (mm)"),
        ):
            rec.log(path, rr.SeriesLines(colors=[colour], names=[name]), static=True)
        state.styled.add(kind)
    resultant = float(np.linalg.norm(resultant_force(s_arr, f_world)))
    rec.log(f"force/resultant/{kind}", rr.Scalars(resultant))
    centroid = float(force_centroid(s_arr, f_world))
    if np.isfinite(centroid):
        rec.log(f"force/centroid_mm/{kind}", rr.Scalars(1000.0 * centroid))


# ---------------------------------------------------------------------------- one frame
def log_frame(
    rec: rr.RecordingStream | None,
    frame: int,
    time_s: float,
    robot: Robot,
    q: Configuration,
    shape: Shape,
    markers: Any,
    estimate: ForceEstimate | Any = None,
    tracked: ForceEstimate | Any = None,
    truth: ForceEstimate | Any = None,
    *,
    predicted: Any = None,
    labels: Sequence[str] | None = None,
    scale: float | None = None,
) -> None:
    """Log one frame: timelines, robot, markers, and every profile given (arrows and scalars).

    Parameters
    ----------
    rec : rerun.RecordingStream or None
        The recording (None: do nothing).
    frame : int
        Frame index (``frame`` timeline).
    time_s : float
        Frame time (s, ``time`` timeline).
    robot, q, shape
        As for :func:`log_robot`; ``shape`` also carries the force arrows.
    markers : array_like, shape (K, 3)
        Measured markers (m), NaN rows for missing ones.
    estimate, tracked, truth : ForceEstimate or array_like (50, 2) body / (50, 3) world, optional
        Profiles (N/m) logged at ``robot/forces/<kind>`` and ``force/*/<kind>``; bare arrays
        are sampled on ``linspace(0, S, n)``.
    predicted : array_like, shape (K, 3), optional
        Model-predicted markers (m); default ``estimate.markers_model`` when it has one.
    labels : sequence of str, optional
        Marker labels.
    scale : float, optional
        Force-arrow scale (m per N/m). Default: the recording's scale; when none is fixed yet,
        it is fixed from the largest of this frame's profiles.
    """
    set_frame(rec, frame, time_s)
    if predicted is None and isinstance(estimate, ForceEstimate):
        predicted = estimate.markers_model
    log_robot(rec, robot, q, shape)
    log_markers(rec, markers, predicted, labels=labels)
    profiles = {
        kind: value
        for kind, value in zip(FORCE_KINDS, (estimate, tracked, truth))
        if value is not None
    }
    if scale is None and rec is not None and _state(rec).force_scale is None and profiles:
        peak = max(
            float(np.linalg.norm(_world_profile(v, None, shape, k)[1], axis=1).max())
            for k, v in profiles.items()
        )
        if peak > 0:
            set_force_scale(rec, default_force_scale(shape.length, peak))
    for kind, value in profiles.items():
        log_forces(rec, shape, value, kind, scale=scale)
        log_scalars(rec, value, kind, shape=shape)


# ---------------------------------------------------------------------------- recording
def open_recording(
    path: str | os.PathLike[str] | None = None,
    spawn: bool = False,
    application_id: str = "ctcr-est",
    *,
    recording_id: str | None = None,
) -> rr.RecordingStream | None:
    """Open a rerun recording that saves to ``path`` and, on request, streams to a viewer.

    This is the only function of the package that may start a viewer, and only with
    ``spawn=True``.

    Parameters
    ----------
    path : str or path-like, optional
        ``.rrd`` file to write (parent folders are created).
    spawn : bool
        Start the rerun viewer (the ``rerun`` executable of rerun-sdk) and stream to it too.
    application_id : str
        Rerun application id.
    recording_id : str, optional
        Rerun recording id (default: a fresh one).

    Returns
    -------
    rerun.RecordingStream or None
        The stream; None when neither ``path`` nor ``spawn`` is given (there is nothing to
        record to, and every ``log_*`` function accepts None).

    Raises
    ------
    ConfigurationError
        ``path`` does not end in ``.rrd``, or ``spawn=True`` but no rerun viewer is installed.
    """
    if not isinstance(application_id, str) or not application_id:
        raise ConfigurationError(
            f"application_id must be a non-empty string, got {application_id!r}"
        )
    target = None
    if path is not None:
        target = Path(path)
        if target.suffix != ".rrd":
            raise ConfigurationError(f"path must name a .rrd file, got {str(path)!r}")
    if target is None and not spawn:
        return None
    if spawn and shutil.which("rerun") is None:
        raise ConfigurationError(
            "spawn=True but no rerun viewer is installed (no 'rerun' executable on PATH): "
            "pip install rerun-sdk, or save to a .rrd and open it elsewhere with `rerun FILE.rrd`"
        )
    rr = _rr()
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    if target is not None:
        target.parent.mkdir(parents=True, exist_ok=True)
    if spawn:
        rec.spawn(connect=False)
        sinks: list[Any] = [rr.GrpcSink()]
        if target is not None:
            sinks.append(rr.FileSink(str(target)))
        rec.set_sinks(*sinks)
    elif target is not None:
        rec.save(str(target))
    rec.log("robot", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def close_recording(rec: rr.RecordingStream | None) -> None:
    """Flush ``rec`` and close its sinks, so a saved ``.rrd`` is complete on disk.

    rerun writes the footer (the manifest that ``rerun.chunk.RrdReader(...).store()`` and
    fast viewers rely on) only when the file sink closes; :meth:`~rerun.RecordingStream.flush`
    alone leaves a file without it. Call this once logging is done. ``None`` does nothing.
    """
    if rec is None:
        return
    rec.flush()
    rec.disconnect()

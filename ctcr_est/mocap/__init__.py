"""Marker data from motion capture: files, live streams and the geometry of registration.

``read_markers`` reads OptiTrack Motive CSV exports, C3D files (``pip install ctcr-est[mocap]``)
and our own ``.npz``; every reader returns a :class:`MarkerTrajectory` with positions in metres.
Live data comes from a :class:`MarkerSource` (:class:`TrajectorySource` replays a recording,
:class:`NatNetSource` listens to Motive). :class:`RigidTransform` registers the tracker frame to
the robot base frame and :func:`assign_trajectory` turns unlabeled points into backbone slots.
"""

from __future__ import annotations

from .c3d import read_c3d
from .geometry import (
    Assignment,
    Registration,
    RigidTransform,
    assign_markers,
    assign_trajectory,
    order_along_backbone,
    register_from_trajectory,
    register_to_shape,
)
from .motive import read_motive_csv
from .natnet import NatNetFrame, NatNetSource, StreamTimeoutError, parse_frame_packet
from .qlog import FollowedQLog, QLog, read_q_log
from .readers import MARKER_SUFFIXES, read_markers
from .simulate import (
    RotationSweep,
    SimulatedSource,
    SimulationTruth,
    SlidingContact,
    simulate_recording,
)
from .sources import MarkerFrame, MarkerSource, TrajectorySource, record
from .trajectory import MarkerTrajectory

__all__ = [
    "assign_markers",
    "assign_trajectory",
    "Assignment",
    "MARKER_SUFFIXES",
    "MarkerFrame",
    "MarkerSource",
    "MarkerTrajectory",
    "NatNetFrame",
    "NatNetSource",
    "order_along_backbone",
    "parse_frame_packet",
    "FollowedQLog",
    "QLog",
    "read_c3d",
    "read_markers",
    "read_motive_csv",
    "read_q_log",
    "record",
    "register_from_trajectory",
    "register_to_shape",
    "Registration",
    "RigidTransform",
    "RotationSweep",
    "simulate_recording",
    "SimulatedSource",
    "SimulationTruth",
    "SlidingContact",
    "StreamTimeoutError",
    "TrajectorySource",
]

"""ctcr-est: force estimation along concentric tube continuum robots from tracked markers.

The public API (see DESIGN.md): robots and tubes, configurations, Gaussian-mixture loads, the
forward model ``solve_shape`` and the errors.
"""

from __future__ import annotations

from .configuration import Configuration
from .errors import (
    CheckpointMismatchError,
    ConfigurationError,
    CtcrError,
    DataFileError,
    LoadError,
    MeasurementError,
    SolverError,
)
from .forward import solve_shape
from .loads import GaussianLoads
from .robot import Robot, Segment, Tube, available_robots, load_robot
from .shape import Shape, SolveInfo

__version__ = "0.1.0"

__all__ = [
    "CheckpointMismatchError",
    "Configuration",
    "ConfigurationError",
    "CtcrError",
    "DataFileError",
    "GaussianLoads",
    "LoadError",
    "MeasurementError",
    "Robot",
    "Segment",
    "Shape",
    "SolveInfo",
    "SolverError",
    "Tube",
    "__version__",
    "available_robots",
    "load_robot",
    "solve_shape",
]

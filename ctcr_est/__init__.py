"""ctcr-est: force estimation along concentric tube continuum robots from tracked markers.

The public API (see DESIGN.md): robots and tubes, configurations, Gaussian-mixture loads, the
forward model ``solve_shape`` and the errors.
"""

from __future__ import annotations

from .configuration import Configuration
from .dataset import Dataset, generate_dataset, load_dataset
from .errors import (
    CheckpointMismatchError,
    ConfigNotFoundError,
    ConfigurationError,
    CtcrError,
    DataFileError,
    LoadError,
    MeasurementError,
    SolverError,
)
from .estimate import ForceEstimate
from .estimator import Estimator, EstimatorOptions, fit_mixture
from .forward import solve_shape
from .loads import GaussianLoads
from .mocap import MarkerSource, MarkerTrajectory, RigidTransform, read_markers
from .robot import Robot, Segment, Tube, available_robots, load_robot
from .scenario import MarkerLayout, Scenario, available_scenarios, load_scenario
from .shape import Shape, SolveInfo
from .tracker import ForceTracker, ProfileEstimator, TrackedProfile, TrackerOptions

__version__ = "0.1.0"

__all__ = [
    "CheckpointMismatchError",
    "ConfigNotFoundError",
    "Configuration",
    "Dataset",
    "ConfigurationError",
    "CtcrError",
    "DataFileError",
    "Estimator",
    "EstimatorOptions",
    "ForceEstimate",
    "ForceTracker",
    "GaussianLoads",
    "LoadError",
    "MarkerLayout",
    "MarkerSource",
    "MarkerTrajectory",
    "MeasurementError",
    "ProfileEstimator",
    "RigidTransform",
    "Robot",
    "Scenario",
    "Segment",
    "Shape",
    "SolveInfo",
    "SolverError",
    "TrackedProfile",
    "TrackerOptions",
    "Tube",
    "__version__",
    "available_robots",
    "available_scenarios",
    "fit_mixture",
    "generate_dataset",
    "load_dataset",
    "load_robot",
    "load_scenario",
    "read_markers",
    "solve_shape",
]

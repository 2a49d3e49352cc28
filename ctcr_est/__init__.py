"""ctcr-est: force estimation along concentric tube continuum robots from tracked markers.

The public API (see DESIGN.md): robots and tubes, configurations, Gaussian-mixture loads, the
forward model ``solve_shape`` and the errors.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# name -> the module that defines it; imported on first use (PEP 562), so that importing a
# leaf module (``ctcr_est.errors``, ``ctcr_est.robot``) costs only that module
_EXPORTS = {
    "Configuration": "configuration",
    "Dataset": "dataset",
    "generate_dataset": "dataset",
    "load_dataset": "dataset",
    "CheckpointMismatchError": "errors",
    "ConfigNotFoundError": "errors",
    "ConfigurationError": "errors",
    "CtcrError": "errors",
    "DataFileError": "errors",
    "LoadError": "errors",
    "MeasurementError": "errors",
    "SolverError": "errors",
    "ForceEstimate": "estimate",
    "Estimator": "estimator",
    "EstimatorOptions": "estimator_options",
    "fit_mixture": "mixture",
    "solve_shape": "forward",
    "GaussianLoads": "loads",
    "MarkerSource": "mocap",
    "MarkerTrajectory": "mocap",
    "RigidTransform": "mocap",
    "read_markers": "mocap",
    "Robot": "robot",
    "Segment": "robot",
    "Tube": "robot",
    "available_robots": "robot",
    "load_robot": "robot",
    "MarkerLayout": "scenario",
    "Scenario": "scenario",
    "available_scenarios": "scenario",
    "load_scenario": "scenario",
    "Shape": "shape",
    "SolveInfo": "shape",
    "ForceTracker": "tracker",
    "ProfileEstimator": "tracker",
    "TrackedProfile": "tracker",
    "TrackerOptions": "tracker",
}

if TYPE_CHECKING:  # what the names are, for type checkers and IDEs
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
    from .estimator import Estimator
    from .estimator_options import EstimatorOptions
    from .forward import solve_shape
    from .loads import GaussianLoads
    from .mixture import fit_mixture
    from .mocap import MarkerSource, MarkerTrajectory, RigidTransform, read_markers
    from .robot import Robot, Segment, Tube, available_robots, load_robot
    from .scenario import MarkerLayout, Scenario, available_scenarios, load_scenario
    from .shape import Shape, SolveInfo
    from .tracker import ForceTracker, ProfileEstimator, TrackedProfile, TrackerOptions


def __getattr__(name: str) -> Any:
    """Import an exported name (or a submodule: ``ctcr_est.mocap``) on first use and keep it."""
    module = _EXPORTS.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f".{module}", __name__), name)
    else:
        try:
            value = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as err:
            if err.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    import pkgutil

    submodules = {m.name for m in pkgutil.iter_modules(__path__)}
    return sorted(set(globals()) | set(__all__) | submodules)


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

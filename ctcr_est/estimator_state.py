"""What the :class:`ctcr_est.Estimator` computes once: its checked arguments and defaults, the
training domain's limits and profile statistics of its model, and the state it keeps per
configuration ``q`` (and per batch of configurations)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .configuration import Configuration
from .errors import CheckpointMismatchError, ConfigurationError
from .estimate import N_PROFILE
from .estimator_options import EstimatorOptions
from .robot import Robot

__all__ = [
    "MODES",
    "BatchStates",
    "ConfigurationState",
    "checked_arguments",
    "default_inverse_options",
    "domain_limits",
    "profile_statistics",
    "uncertainty_kind",
]

MODES = ("ddca", "hybrid", "ipopt")


def uncertainty_kind(extra: dict[str, Any], f_std: Any) -> str:
    """``ForceEstimate.uncertainty`` of a learned estimate."""
    if extra.get("uncertainty") == "network":
        return "network"
    return "validation" if f_std is not None else ""


class ConfigurationState:
    """What the estimator needs at one configuration, computed once per q.

    ``q`` checked for the robot and as ``vector (2m,)``, ``S`` (m), ``s_grid (50,)`` (m), the
    extrapolation messages, and lazily: the unloaded frames on the grid ``(50, 3, 3)`` and the
    unloaded markers, frames and response operator ``(p0 (K, 3), R0 (K, 3, 3), M or None)`` at
    the default marker layout.
    """

    __slots__ = ("q", "S", "s_grid", "extrapolation", "vector", "frames", "reference", "_s")

    def __init__(
        self, q: Configuration, S: float, s_grid: np.ndarray, extrapolation: tuple[str, ...]
    ) -> None:
        s_grid.flags.writeable = False  # shared by every estimate at this q
        self.q, self.S, self.s_grid, self.extrapolation = q, S, s_grid, extrapolation
        self.vector = q.as_vector()
        self.frames: np.ndarray | None = None
        self.reference: tuple[Any, ...] | None = None
        self._s: dict[int, np.ndarray] = {}

    def default_arc_lengths(self, K: int) -> np.ndarray:
        """K marker arc lengths evenly spaced on (0, S] (m)."""
        s = self._s.get(K)
        if s is None:
            s = self._s[K] = self.S * np.arange(1, K + 1) / K
        return s


@dataclasses.dataclass(frozen=True)
class BatchStates:
    """The configurations of a batch: the state of every frame (``states``), the distinct
    ones (``table``, first seen first) and each frame's row in it (``index (n,)``)."""

    states: list[ConfigurationState]
    table: list[ConfigurationState]
    index: np.ndarray

    @classmethod
    def of(cls, states: list[ConfigurationState]) -> BatchStates:
        """Group the frames' states (one object per distinct q, from the estimator's state cache)."""
        unique: dict[int, int] = {}
        index = np.empty(len(states), dtype=int)
        table: list[ConfigurationState] = []
        for i, st in enumerate(states):
            j = unique.setdefault(id(st), len(table))
            if j == len(table):
                table.append(st)
            index[i] = j
        return cls(states, table, index)


def checked_arguments(
    robot: Robot, mode: str, n_loads: int | None, model: Any, options: EstimatorOptions | None
) -> EstimatorOptions:
    """The options of an :class:`Estimator` (``n_loads`` applied), its arguments checked: a
    robot, a known mode, a learned model where the mode needs one, trained for this robot."""
    if not isinstance(robot, Robot):
        raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
    if mode not in MODES:
        raise ConfigurationError(f"mode must be one of {MODES}, got {mode!r}")
    opts = options or EstimatorOptions()
    if n_loads is not None:
        opts = dataclasses.replace(opts, n_loads=n_loads)
    if mode in ("ddca", "hybrid") and model is None:
        raise ConfigurationError(
            f"mode {mode!r} needs a learned model: use Estimator.load(checkpoint) or "
            "Estimator.pretrained(name)"
        )
    if model is not None and model.robot.hash != robot.hash:
        raise CheckpointMismatchError(
            f"the checkpoint was trained for robot {model.robot.name!r} "
            f"(hash {model.robot.hash}) but the estimator's robot {robot.name!r} has hash "
            f"{robot.hash}"
        )
    return opts


def default_inverse_options(opts: EstimatorOptions, mode: str) -> Any:
    """The estimator's :class:`solvers.inverse.InverseOptions` when the caller gives none."""
    from solvers.inverse import InverseOptions

    # noisy data: tol 1e-6 is far below the noise. The hybrid's refinement is bounded and
    # stops at 1e-4 (an optimality error of 1e-4 marker sigmas, far inside the posterior; the
    # constraints still to 1e-6, InverseOptions.constr_viol_tol): on validation scenario-2 sets
    # 1.1-2.7 ms (7-12 %) faster, profile and resultant errors equal to 4-5 digits
    return InverseOptions(
        marker_noise=opts.marker_noise,
        c=opts.c,
        ipopt_tol=1e-4 if mode == "hybrid" else 1e-6,
        max_iter=50 if mode == "hybrid" else 200,
        max_time_s=opts.max_time_s,
        marker_offset=opts.marker_offset_for(mode),
        band_width_std=opts.band_width_std,
    )


def domain_limits(model: Any) -> tuple[np.ndarray | None, int | None]:
    """From a model's training domain: the squared deflection allowance per marker (mm^2)
    and the most missing markers it was trained with (each None when not recorded)."""
    allow2: np.ndarray | None = None
    max_missing: int | None = None
    if model is not None and model.domain:
        from learn.domain import deflection_allowance

        allow = deflection_allowance(model.domain)
        if allow is not None:
            allow2 = allow**2
        mm = model.domain.get("max_missing")
        max_missing = None if mm is None else int(mm)
    return allow2, max_missing


def profile_statistics(model: Any, k: int) -> tuple[Any, Any]:
    """The validation residuals' second moment of cascade ``k``, regularised, ``(100, 100)``
    (N/m)^2, and its per-point spread ``(50, 2)`` N/m (read-only); both None without a model."""
    if model is None:
        return None, None
    cov = np.asarray(model.residual_cov[k], dtype=float)
    mean = np.asarray(model.residual_mean[k], dtype=float)
    second = cov + np.outer(mean, mean)
    profile_cov = second + 1e-6 * np.trace(second) / second.shape[0] * np.eye(second.shape[0])
    profile_std = np.sqrt(np.clip(np.diag(profile_cov), 0, None)).reshape(N_PROFILE, 2)
    profile_std.flags.writeable = False  # shared by every DDCA estimate
    return profile_cov, profile_std

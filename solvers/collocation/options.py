"""Options of the collocation forward model (:class:`CollocationOptions`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ctcr_est.errors import ConfigurationError

__all__ = ["CollocationOptions"]

_SCHEMES = ("radau", "legendre")
_CONTINUATION = ("auto", "always", "never")
_LINEAR_SOLVERS = ("banded", "qr", "csparse")


@dataclass(frozen=True)
class CollocationOptions:
    """Options of the collocation forward model.

    Attributes
    ----------
    intervals : int
        Least number of mesh intervals per segment (>= 1).
    max_interval : float
        Longest mesh interval (m): a segment of length ``l`` gets
        ``max(intervals, ceil(l / max_interval))`` intervals, so long segments resolve the
        Gaussian loads (sigma about 22 mm at c = 1000). ``math.inf`` for ``intervals`` everywhere.
        The per-segment counts are part of the build key.
    degree : int
        Degree of the collocation polynomial (1..9). Part of the build key. The default mesh
        (Radau, degree 4, 2 intervals per segment) keeps markers within 1 um of the shooting
        reference on the paper and 3-tube robots (see tests/test_collocation.py).
    scheme : {"radau", "legendre"}
        Collocation points. Part of the build key.
    linear_solver : {"banded", "qr", "csparse"}
        ``"banded"``: SUNDIALS KINSOL with a banded LU (the Jacobian is banded because unknowns
        and equations are ordered along the backbone; fastest, but CasADi does not expose
        KINSOL's iteration count, so ``iterations`` counts rootfinder calls). ``"qr"`` or
        ``"csparse"``: CasADi's ``newton`` rootfinder (line search) with that sparse solver,
        which reports its Newton iterations. Part of the build key.
    tol : float
        Convergence threshold on the max-norm of the dimensionless residual ``g``. Part of the
        build key (the rootfinder's stopping threshold). At the default 1e-9 the solution
        is within about 1 nm of the fully converged one.
    max_iter : int
        Newton iterations per attempt (per continuation step). Part of the build key.
    continuation : {"auto", "always", "never"}
        ``"auto"``: Newton directly from the warm start (or the aligned unloaded guess), and on
        failure continuation from the aligned unloaded robot (relative rotations and loads turned
        in, as :mod:`solvers.shooting` does). ``"always"``: continuation only, which follows the
        same branch as the shooting reference in multistable configurations. ``"never"``: one
        attempt only.
    max_rotation_step : float
        Largest change of a relative rotation per continuation step (rad).
    min_step : float
        Smallest continuation step (fraction of the path) before giving up.
    shooting_fallback : bool
        When continuation fails too, take the shooting solution as the initial guess.
    max_time_s : float
        Wall-time budget of one solve (s): direct Newton, continuation and the shooting
        fallback together (the fallback gets what is left). Spent, the solve raises
        :class:`SolverError` with status ``"time_budget"`` naming what was tried. Building a new
        model (first use of a topology) is not counted.
    """

    intervals: int = 2
    max_interval: float = 0.05
    degree: int = 4
    scheme: str = "radau"
    linear_solver: str = "banded"
    tol: float = 1e-9
    max_iter: int = 30
    continuation: str = "auto"
    max_rotation_step: float = 0.6
    min_step: float = 1.0 / 256
    shooting_fallback: bool = True
    max_time_s: float = 20.0

    def __post_init__(self) -> None:
        for name, lo, hi in (("intervals", 1, 10_000), ("degree", 1, 9), ("max_iter", 1, 10_000)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ConfigurationError(f"CollocationOptions.{name} must be an int, got {value!r}")
            if not lo <= int(value) <= hi:
                raise ConfigurationError(
                    f"CollocationOptions.{name} must be in [{lo}, {hi}], got {value!r}"
                )
            object.__setattr__(self, name, int(value))
        if self.scheme not in _SCHEMES:
            raise ConfigurationError(
                f"CollocationOptions.scheme must be one of {_SCHEMES}, got {self.scheme!r}"
            )
        if self.continuation not in _CONTINUATION:
            raise ConfigurationError(
                f"CollocationOptions.continuation must be one of {_CONTINUATION}, "
                f"got {self.continuation!r}"
            )
        if self.linear_solver not in _LINEAR_SOLVERS:
            raise ConfigurationError(
                f"CollocationOptions.linear_solver must be one of {_LINEAR_SOLVERS}, "
                f"got {self.linear_solver!r}"
            )
        if not (
            isinstance(self.max_interval, (int, float))
            and not isinstance(self.max_interval, bool)
            and self.max_interval > 0
        ):
            raise ConfigurationError(
                f"CollocationOptions.max_interval must be > 0 m, got {self.max_interval!r}"
            )
        for name in ("tol", "max_rotation_step", "min_step", "max_time_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)) or not (
                math.isfinite(value) and value > 0
            ):
                raise ConfigurationError(f"CollocationOptions.{name} must be > 0, got {value!r}")
        if not isinstance(self.shooting_fallback, bool):
            raise ConfigurationError(
                f"CollocationOptions.shooting_fallback must be a bool, "
                f"got {self.shooting_fallback!r}"
            )

    def segment_intervals(self, lengths: Sequence[float]) -> tuple[int, ...]:
        """Mesh intervals of each segment of the given lengths (m)."""
        out = []
        for ell in lengths:
            ratio = float(ell) / self.max_interval
            out.append(max(self.intervals, math.ceil(ratio - 1e-9) if math.isfinite(ratio) else 0))
        return tuple(out)

    @property
    def build_key(self) -> tuple[Any, ...]:
        """The fields fixed in a built model besides the per-segment interval counts: (degree,
        scheme, linear_solver, tol, max_iter)."""
        return (
            self.degree,
            self.scheme,
            self.linear_solver,
            self.tol,
            self.max_iter,
        )

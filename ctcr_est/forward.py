"""``solve_shape``: one entry point for the forward model, whatever the method."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._checks import finite_vector
from .configuration import Configuration
from .errors import ConfigurationError, LoadError
from .loads import GaussianLoads
from .robot import Robot
from .shape import Shape

__all__ = ["solve_shape", "METHODS", "DEFAULT_METHOD"]

METHODS = ("collocation", "shooting")
DEFAULT_METHOD = "collocation"
"""The method ``solve_shape`` and the dataset generator use when none is named."""


def solve_shape(
    robot: Robot,
    q: Configuration | Any,
    loads: GaussianLoads | dict[str, Any] | None = None,
    method: str = DEFAULT_METHOD,
    tip_force: Any = None,
    tip_moment: Any = None,
    **options: Any,
) -> Shape:
    """Solve the shape of ``robot`` at configuration ``q`` under the given loads.

    Parameters
    ----------
    robot : Robot
    q : Configuration or array_like, shape (2m,)
        ``(alpha_1..alpha_m, beta_1..beta_m)`` in rad and m; must keep the tubes nested.
    loads : GaussianLoads, optional
        Body-frame Gaussian-mixture force density (N/m); every ``mu`` in ``(0, S)``.
    method : {"collocation", "shooting"}
        The forward model: CasADi direct collocation (default, about 1 ms) or the scipy
        shooting reference (about 0.1-0.5 s).
    tip_force, tip_moment : array_like, shape (3,), optional
        World-frame (dead) tip force (N) and moment (N m).
    **options
        Fields of the method's option class (``solvers.collocation.CollocationOptions`` or
        ``solvers.shooting.ShootingOptions``); unknown names raise :class:`ConfigurationError`.
        Both take ``warm=``, the start of the solve: for collocation a previous Shape (any
        method, interpolated; its unknowns exactly when it is of the same model), a raw solution
        or a ``w`` vector; for shooting a previous shooting Shape or its ``info.unknowns``.

    Returns
    -------
    Shape
        ``s (n,)``, ``p (n, 3)``, ``R (n, 3, 3)``, ``n``, ``m`` and the solve report ``info``.

    Raises
    ------
    ConfigurationError, LoadError
        Invalid robot, configuration or loads (the message names the field and value).
    SolverError
        The solver did not converge.
    """
    if not isinstance(robot, Robot):
        raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
    q = Configuration.coerce(q)
    robot.check_configuration(q)
    loads = GaussianLoads.coerce(loads)
    S = robot.length(q)
    loads.check_support(S)
    tf = np.zeros(3) if tip_force is None else finite_vector("tip_force", tip_force, 3, LoadError)
    tm = (
        np.zeros(3) if tip_moment is None else finite_vector("tip_moment", tip_moment, 3, LoadError)
    )
    warm = options.pop("warm", None)
    if method == "collocation":
        from solvers.collocation import CollocationOptions, solve_collocation

        opts = _make_options(CollocationOptions, options)
        return solve_collocation(robot, q, loads, tf, tm, opts, warm=warm)
    if method == "shooting":
        from solvers.shooting import ShootingOptions, solve_shooting

        if isinstance(warm, Shape):  # a shooting solution's base unknowns; other shapes: none
            warm = warm.info.unknowns if warm.info.method == "shooting" else None
        opts = _make_options(ShootingOptions, options)
        return solve_shooting(robot, q, loads, tf, tm, opts, warm=warm)
    raise ConfigurationError(f"method must be one of {METHODS}, got {method!r}")


def _make_options(cls: Any, options: dict[str, Any]) -> Any:
    import dataclasses

    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(options) - known
    if unknown:
        raise ConfigurationError(
            f"unknown option(s) {sorted(unknown)} for {cls.__name__}; known: {sorted(known)}"
        )
    return cls(**options)

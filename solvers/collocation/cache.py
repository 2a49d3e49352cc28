"""The model cache and the entry points: :func:`get_model` (a built model per robot, topology,
mesh, N and tip flag, kept in the bounded :data:`MODEL_CACHE`) and :func:`solve_collocation`
(a :class:`Shape` from ``q`` and the loads)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot
from ctcr_est.shape import Shape
from solvers import LRUCache, clear_caches

from .build import build_model
from .equations import Topology, check_counts, check_topology
from .model import CollocationModel, CollocationSolution, model_key
from .options import CollocationOptions

__all__ = ["MODEL_CACHE", "MODEL_CACHE_SIZE", "clear_cache", "get_model", "solve_collocation"]

MODEL_CACHE_SIZE = 64
"""Most collocation models kept (each a few MB of CasADi functions); a dataset or a sweep over
configurations touches a handful of topologies and meshes per robot."""

MODEL_CACHE: LRUCache[CollocationModel] = LRUCache(MODEL_CACHE_SIZE, "collocation models")
"""Built models by :func:`model_key`, least recently used evicted first."""


def clear_cache() -> None:
    """Deprecated: use :func:`solvers.clear_caches`, which this calls (it forgets every model,
    NLP and response function, not the models only)."""
    warnings.warn(
        "solvers.collocation.clear_cache() is deprecated; use solvers.clear_caches()",
        DeprecationWarning,
        stacklevel=2,
    )
    clear_caches()


def get_model(
    robot: Robot,
    q_or_topology: Configuration | Topology,
    n_loads: int,
    options: CollocationOptions | None = None,
    tip_load: bool = True,
    seg_intervals: Sequence[int] | None = None,
) -> CollocationModel:
    """The collocation model for ``robot``, the topology of ``q``, ``N`` loads and a mesh.

    Built on first use (0.1-0.5 s) and kept in :data:`MODEL_CACHE` by (robot hash, topology,
    intervals per segment, N, options.build_key, tip flag). Solving options (``continuation``,
    ``max_rotation_step``...) are taken from ``options`` on every call without a rebuild.

    A model solves every ``q`` of its topology. Got from a configuration, its intervals per
    segment follow ``options.segment_intervals(segment lengths of q)``, which is what the
    accuracy figures assume: call ``get_model(robot, q, ...)`` per sample (a cache look-up).

    Parameters
    ----------
    robot : Robot
    q_or_topology : Configuration or topology
        A configuration (its :meth:`Robot.topology` is used) or the topology itself.
    n_loads : int
        Number ``N`` of Gaussian components.
    options : CollocationOptions, optional
    tip_load : bool
        Whether a tip force and moment can be applied.
    seg_intervals : sequence of int, optional
        Mesh intervals per segment, overriding the ones derived from ``q`` (needed when a
        topology is passed and ``options.intervals`` everywhere is not wanted).
    """
    if not isinstance(robot, Robot):
        raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
    opts = options or CollocationOptions()
    if isinstance(q_or_topology, Configuration):
        segs = robot.segments(q_or_topology)
        topology = tuple(seg.present + seg.curved for seg in segs)
        counts = opts.segment_intervals([seg.length for seg in segs])
    else:
        topology = check_topology(robot, q_or_topology)
        counts = (opts.intervals,) * len(topology)
    if seg_intervals is not None:
        counts = check_counts(seg_intervals, len(topology), opts)
    key = model_key(robot, topology, counts, n_loads, opts, tip_load)
    model = MODEL_CACHE.get(key)
    if model is None:
        model = build_model(robot, topology, counts, int(n_loads), opts, tip_load)
        MODEL_CACHE.put(key, model)
    elif model.options != opts:
        model = model.with_options(opts)
    return model


def solve_collocation(
    robot: Robot,
    q: Configuration,
    loads: GaussianLoads | None = None,
    tip_force: np.ndarray | Sequence[float] | None = None,
    tip_moment: np.ndarray | Sequence[float] | None = None,
    options: CollocationOptions | None = None,
    warm: CollocationSolution | Shape | np.ndarray | None = None,
) -> Shape:
    """Solve the forward kinostatics by direct collocation.

    Parameters
    ----------
    robot : Robot
    q : Configuration
        Must be valid and nested for ``robot``.
    loads : GaussianLoads, optional
        Body-frame distributed force (N/m); every ``mu`` in ``(0, S)``.
    tip_force, tip_moment : array_like, shape (3,), optional
        World-frame tip force (N) and moment (N m).
    options : CollocationOptions, optional
    warm : CollocationSolution, Shape or ndarray, optional
        Initial guess (see :meth:`CollocationModel.solve`).

    Returns
    -------
    Shape
        Sampled at every mesh and collocation point; ``info.extra`` holds ``quat_norm_defect``,
        ``orthonormality_defect``, ``status``, ``mesh`` and the raw ``w``.

    Raises
    ------
    SolverError
        When no attempt converged (status, iterations and residual attached).
    """
    loads = loads if loads is not None else GaussianLoads()
    robot.check_configuration(q)
    loads.check_support(robot.length(q))
    model = get_model(robot, q, loads.n, options, tip_load=True)
    sol = model.solve(q, loads, tip_force, tip_moment, warm=warm)
    return model.to_shape(sol)

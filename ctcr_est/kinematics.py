"""Unloaded kinematics: the robot's shape at a configuration with no external load.

The learned models' ``"deflection"`` encoding (:mod:`learn.features`) compares measured markers
with the unloaded robot at the same configuration ``q``. :class:`UnloadedKinematics` gives the
unloaded marker positions ``p0 (n, K, 3)`` (m, base frame) and material frames
``R0 (n, K, 3, 3)`` (columns d1, d2, d3 in the base frame) at the markers' arc lengths, for a
batch of configurations:

* every distinct ``q`` is solved once with the collocation model (about 1 ms) and cached, so a
  stream at a fixed configuration costs one solve and a dataset with one ``q`` per sample costs
  one solve per sample;
* missing marker arc lengths (NaN, a marker that is not exposed) give NaN rows.

:meth:`UnloadedKinematics.response_operator` adds the robot's linear response at ``q``: the
regularised least-squares map from marker displacements to the amplitudes of a dictionary of
body-frame Gaussians (the ``"response"`` encoding's physics features).

This module is domain-level: it calls the forward model through :func:`ctcr_est.solve_shape`
(and the collocation model's linear response through ``solvers``), so :mod:`learn` can use it
without importing :mod:`solvers`.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any

import numpy as np

from .configuration import Configuration
from .errors import ConfigurationError, CtcrError, MeasurementError
from .robot import Robot
from .shape import Shape

__all__ = ["UnloadedKinematics", "default_marker_arc_lengths"]

log = logging.getLogger(__name__)


def default_marker_arc_lengths(S: Any, K: int) -> np.ndarray:
    """The DESIGN's default marker layout: ``K`` arc lengths evenly spaced on ``(0, S]``.

    Parameters
    ----------
    S : float or array_like, shape (n,)
        Robot length(s) (m).
    K : int
        Marker count.

    Returns
    -------
    np.ndarray, shape (K,) for a scalar ``S``, else (n, K); m.
    """
    frac = np.arange(1, K + 1) / K
    S = np.asarray(S, dtype=float)
    return S * frac if S.ndim == 0 else S[:, None] * frac[None, :]


def solve_unloaded(robot: Robot, q: Configuration, warm: Shape | None,
                   mesh: Mapping[str, Any]) -> Shape:  # fmt: skip
    """The unloaded shape at ``q`` on ``mesh`` (collocation options), Newton from ``warm`` (a
    nearby solution) when given, solved cold (the tubes turned in from the aligned robot) when
    that fails or none is given."""
    from .forward import solve_shape

    try:
        return solve_shape(robot, q, None, warm=warm, **mesh)
    except CtcrError:
        if warm is None:
            raise
        log.debug("unloaded solve warm-started from a nearby shape failed; solving cold")
        return solve_shape(robot, q, None, **mesh)


class UnloadedKinematics:
    """Cached unloaded shapes of one robot (see the module docstring).

    Parameters
    ----------
    robot : Robot
    mesh : dict, optional
        Collocation options (fields of ``solvers.collocation.CollocationOptions``) for the
        unloaded solves; default the forward model's defaults.
    cache_size : int
        Configurations kept (least recently used are dropped first).
    """

    def __init__(
        self, robot: Robot, mesh: Mapping[str, Any] | None = None, cache_size: int = 4096
    ) -> None:
        if not isinstance(robot, Robot):
            raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
        if isinstance(cache_size, bool) or not isinstance(cache_size, int) or cache_size < 1:
            raise ConfigurationError(f"cache_size must be an integer >= 1, got {cache_size!r}")
        self.robot = robot
        self.mesh = dict(mesh or {})
        self.cache_size = cache_size
        self._shapes: OrderedDict[tuple[float, ...], Shape] = OrderedDict()
        self._operators: OrderedDict[tuple[Any, ...], np.ndarray] = OrderedDict()

    def shape(self, q: Configuration | Any, warm: Shape | None = None) -> Shape:
        """The unloaded shape at ``q`` (cached).

        Parameters
        ----------
        q : Configuration or array_like, shape (2m,)
        warm : Shape, optional
            A nearby solution to start Newton from (ignored when ``q`` is cached).

        Raises
        ------
        ConfigurationError
            ``q`` is not a valid configuration of the robot.
        SolverError
            The collocation solve failed (after its own fallbacks).
        """
        q = q if isinstance(q, Configuration) else Configuration.coerce(q)
        key = q.alpha + q.beta
        shape = self._shapes.get(key)
        if shape is not None:
            self._shapes.move_to_end(key)
            return shape
        shape = solve_unloaded(self.robot, q, warm, self.mesh)
        self._shapes[key] = shape
        if len(self._shapes) > self.cache_size:
            self._shapes.popitem(last=False)
        return shape

    def cached(self, q: Configuration | Any) -> Shape | None:
        """The unloaded shape at ``q`` if it is cached, else None (no solve)."""
        q = q if isinstance(q, Configuration) else Configuration.coerce(q)
        return self._shapes.get(q.alpha + q.beta)

    def response_operator(
        self,
        q: Configuration | Any,
        s_markers: np.ndarray,
        n_grid: int = 24,
        c: float = 1000.0,
        penalties: tuple[float, ...] = (1e-3,),
    ) -> np.ndarray:
        """Regularised inverses of the unloaded robot's linear response at ``q`` (cached).

        With ``D (3K, 2G)`` the displacement of the markers (m, base frame, flattened (K, 3))
        per unit amplitude (N/m) of ``G = n_grid`` body-frame Gaussians of concentration ``c``
        centred evenly on ``[0.01 S, 0.99 S]``, along d1 (columns ``0..G-1``) and d2 (``G..``),
        the operator for one penalty is ``M = (D^T D + lambda I)^-1 D^T`` with
        ``lambda = (penalty * ||D||_2)^2``; the operators of every penalty are stacked.

        Parameters
        ----------
        q : Configuration or array_like, shape (2m,)
        s_markers : np.ndarray, shape (K,)
            Marker arc lengths (m), all in ``(0, S]``.
        n_grid, c, penalties
            The dictionary and the relative ridge penalties.

        Returns
        -------
        np.ndarray, shape (2G * len(penalties), 3K)
            Maps marker displacements (m) to dictionary amplitudes (N/m).
        """
        from solvers.collocation import CollocationOptions
        from solvers.inverse import unloaded_response

        q = q if isinstance(q, Configuration) else Configuration.coerce(q)
        s = np.asarray(s_markers, dtype=float)
        pen = tuple(float(v) for v in penalties)
        key = (q.alpha + q.beta, tuple(s.tolist()), int(n_grid), float(c), pen)
        M = self._operators.get(key)
        if M is not None:
            self._operators.move_to_end(key)
            return M
        S = self.robot.length(q)
        mus = np.linspace(0.01, 0.99, int(n_grid)) * S
        _, D, _ = unloaded_response(self.robot, q, s, mus, c, CollocationOptions(**self.mesh))
        Dm = D.reshape(3 * s.shape[0], 2 * int(n_grid))
        U, sv, Vt = np.linalg.svd(Dm, full_matrices=False)
        # (D^T D + lam I)^-1 D^T = V diag(s / (s^2 + lam)) U^T, one SVD for every penalty
        M = np.concatenate([(Vt.T * (sv / (sv**2 + (p * sv[0]) ** 2))) @ U.T for p in pen], axis=0)
        self._operators[key] = M
        if len(self._operators) > self.cache_size:
            self._operators.popitem(last=False)
        return M

    def at_markers(
        self,
        q: Any,
        s_markers: Any = None,
        n_markers: int | None = None,
        response: Mapping[str, Any] | None = None,
        progress: bool = False,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Unloaded marker positions and material frames for a batch of configurations.

        Parameters
        ----------
        q : array_like, shape (n, 2m) or (2m,)
            Configurations, alpha (rad) then beta (m).
        s_markers : array_like, shape (n, K) or (K,), optional
            Marker arc lengths (m); NaN for a marker that is not exposed. Default: ``n_markers``
            evenly spaced on ``(0, S(q)]``.
        n_markers : int, optional
            ``K`` for the default layout (required when ``s_markers`` is None).

        response : dict, optional
            Also return :meth:`response_operator` per sample, with these keyword arguments
            (``n_grid``, ``c``, ``penalties``); every marker must then be exposed.
        progress : bool
            A progress bar over the distinct configurations (one solve each, about 2 ms).

        Returns
        -------
        p0 : np.ndarray, shape (n, K, 3)
            Unloaded positions (m), NaN rows where ``s_markers`` is NaN.
        R0 : np.ndarray, shape (n, K, 3, 3)
            Unloaded material frames (columns d1, d2, d3), NaN where ``s_markers`` is NaN.
        M : np.ndarray, shape (n, 2G, 3K), float32, or None
            The stacked response operators (None unless ``response`` is given).
        """
        qa = self._configurations(q)
        n = qa.shape[0]
        S = self.robot.lengths[0] + qa[:, self.robot.n_tubes]
        s = _marker_arc_lengths(s_markers, n_markers, S, n)
        K = s.shape[1]
        p0 = np.full((n, K, 3), np.nan)
        R0 = np.full((n, K, 3, 3), np.nan)
        ops = _operator_buffer(response, s, n)
        keys = np.unique(qa, axis=0, return_inverse=True)
        unique_q, inverse = keys[0], np.asarray(keys[1]).reshape(-1)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=unique_q.shape[0], desc="unloaded shapes", unit="q")
        for u in range(unique_q.shape[0]):
            if bar is not None:
                bar.update(1)
            rows = np.flatnonzero(inverse == u)
            self._fill_rows(unique_q[u], rows, s, p0, R0, ops, response)
        if bar is not None:
            bar.close()
        return p0, R0, ops

    def _configurations(self, q: Any) -> np.ndarray:
        """``q`` of :meth:`at_markers` as an ``(n, 2m)`` array (one row for a single q)."""
        qa = np.asarray(q, dtype=float)
        if qa.ndim == 1:
            qa = qa[None]
        m = self.robot.n_tubes
        if qa.ndim != 2 or qa.shape[1] != 2 * m:
            raise MeasurementError(f"q must have shape (n, {2 * m}), got {qa.shape}")
        return qa

    def _fill_rows(
        self,
        qu: np.ndarray,
        rows: np.ndarray,
        s: np.ndarray,
        p0: np.ndarray,
        R0: np.ndarray,
        ops: np.ndarray | None,
        response: Mapping[str, Any] | None,
    ) -> None:
        """Write the unloaded markers, frames (and operators) of the samples ``rows``, which
        share the configuration ``qu (2m,)``, into ``p0``, ``R0`` (and ``ops``) in place."""
        shape = self.shape(Configuration.from_vector(qu))
        su = s[rows]
        seen = np.isfinite(su)
        if seen.any():
            # one interpolation per configuration (a fixed-q dataset has a single one)
            flat, where = np.unique(su[seen], return_inverse=True)
            pu, Ru = p0[rows], R0[rows]
            pu[seen] = shape.position(flat)[where]
            Ru[seen] = shape.frames(flat)[where]
            p0[rows], R0[rows] = pu, Ru
        if ops is not None:
            qc = Configuration.from_vector(qu)
            for i in rows:
                ops[i] = self.response_operator(qc, s[i], **(response or {}))


def _marker_arc_lengths(s_markers: Any, n_markers: int | None, S: np.ndarray, n: int) -> np.ndarray:
    """Marker arc lengths ``(n, K)`` (m) of :meth:`UnloadedKinematics.at_markers`: the given
    ``s_markers`` ((K,) for every sample, or (n, K)), else the default layout on (0, S]."""
    if s_markers is None:
        if n_markers is None or n_markers < 1:
            raise ConfigurationError("n_markers is needed when s_markers is not given")
        return default_marker_arc_lengths(S, int(n_markers))
    s = np.asarray(s_markers, dtype=float)
    if s.ndim == 1:
        s = np.broadcast_to(s, (n, s.shape[0]))
    if s.ndim != 2 or s.shape[0] != n:
        raise MeasurementError(f"s_markers must have shape ({n}, K), got {s.shape}")
    return s


def _operator_buffer(
    response: Mapping[str, Any] | None, s: np.ndarray, n: int
) -> np.ndarray | None:
    """The (uninitialised) ``(n, 2G * len(penalties), 3K)`` float32 array of the response
    operators, or None without ``response``; every marker must be exposed."""
    if response is None:
        return None
    if not np.isfinite(s).all():
        raise MeasurementError(
            "the linear-response features need every marker exposed (finite s_markers)"
        )
    n_rows = 2 * int(response.get("n_grid", 24)) * len(response.get("penalties", (1e-3,)))
    return np.empty((n, n_rows, 3 * s.shape[1]), dtype=np.float32)

"""CasADi direct-collocation forward model of a concentric tube robot.

The model is exactly the one of :mod:`solvers.shooting` (Rucker, Jones & Webster 2010 with
torsion, transmission-length base twist, free torsion at every tube's distal end, a body-frame
Gaussian-mixture force density ``f(s) = R(s) [fx, fy, 0]`` and a world-frame tip force and
moment). Here the boundary value problem is discretised by direct collocation and solved as one
sparse nonlinear system with Newton's method (CasADi ``rootfinder``).

Discretisation
--------------
* ``[0, S]`` is split into the robot's segments (:meth:`ctcr_est.Robot.segments`, cut at every
  transition point), each segment into ``intervals`` equal mesh intervals, so no discontinuity of
  the right-hand side lies inside an interval. Segments are meshed in normalised arc length; their
  lengths are parameters, so one built model serves every ``q`` of the same *topology* (which
  tubes are present and curved per segment).
* Each interval carries a collocation polynomial of degree ``d`` through its start point and ``d``
  collocation points (``"radau"``: the last one is the interval end, which is then the next
  interval's start; ``"legendre"``: interior points plus an explicit end node).
* The state at each point is dimensionless (length ``Ls = L_1``, stiffness ``K = sum_i E_i I_i``,
  force ``K / Ls^2``, moment ``K / Ls``)::

      x = [p (3), quaternion (4, w first), n (3), m (3), theta_2..theta_m (m-1), uz_1..uz_m (m)]

  ``R`` is obtained from the quaternion normalised by its squared norm, so it is orthonormal by
  construction; the quaternion's unit-norm defect is reported in ``SolveInfo.extra``.
* The base state is an expression of the ``5 + m`` base unknowns ``z = (n(0), (R(0)^T m(0))_xy,
  uz_1(0)..uz_m(0))``; the tip conditions ``n(S) = F_tip``, ``m(S) = M_tip``, ``uz_i(S) = 0``
  (i >= 2; theta_i and uz_i are frozen once tube i ended, so this is free torsion at its end)
  close the system. After a tube ends its ``theta`` and ``uz`` stay constant.

Unknown vector ``w`` (see :class:`CollocationLayout`)::

    w = [z, Y_{0,1..d}, (Y_1), Y_{1,1..d}, (Y_2), ...]     (Y_k only for "legendre")

where ``Y`` is the state without ``p``: the position does not feed back into the other
equations, so it is not an unknown but the collocation quadrature of the tangent ``R e3``
(exactly the value the collocation equation ``p' = R e3`` would give).

and the residual ``g(w, params)`` is ordered the same way (the collocation equations of interval
k next to its states, the tip conditions last, next to the last node), which keeps the Jacobian
banded. Parameters (SI units, see :class:`ParamLayout`)::

    params = [alpha (m), beta (m), segment lengths (n_seg), ax (N), ay (N), mu (N), c (N),
              F_tip (3), M_tip (3)]                      (the tip block only with tip_load=True)

Low-level use (the dataset generator, the inverse problem)::

    model = get_model(robot, q, n_loads=2)          # built once per key, then cached
    sol = model.solve(q, loads, tip_force, tip_moment, warm=None)
    markers = model.positions(sol, s_query)         # (k, 3) in m
    eqs = build_equations(robot, robot.topology(q), n_loads=2)   # SX residual + layout
"""

from __future__ import annotations

import io
import logging
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError, LoadError, SolverError
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot
from ctcr_est.shape import Shape, SolveInfo

__all__ = [
    "CollocationOptions",
    "CollocationLayout",
    "ParamLayout",
    "CollocationEquations",
    "CollocationSolution",
    "CollocationModel",
    "build_equations",
    "get_model",
    "solve_collocation",
    "clear_cache",
]

log = logging.getLogger(__name__)


class _quiet_casadi:
    """Capture what CasADi writes to ``sys.stderr`` during a call and log it at DEBUG."""

    __slots__ = ("_buffer", "_saved")

    def __enter__(self) -> None:
        self._saved = sys.stderr
        self._buffer = io.StringIO()
        sys.stderr = self._buffer

    def __exit__(self, *exc: object) -> None:
        sys.stderr = self._saved
        text = self._buffer.getvalue()
        if text and log.isEnabledFor(logging.DEBUG):
            log.debug("CasADi: %s", text.strip())


Topology = tuple[tuple[bool, ...], ...]

_SCHEMES = ("radau", "legendre")
_CONTINUATION = ("auto", "always", "never")
_LINEAR_SOLVERS = ("banded", "qr", "csparse")


# ---------------------------------------------------------------------------------------------
# options
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# layouts
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParamLayout:
    """Where each parameter block sits in the parameter vector (SI units).

    Attributes
    ----------
    alpha, beta : slice
        Tube rotations (rad) and translations (m), ``m`` entries each.
    seg_len : slice
        Segment lengths (m), ``n_seg`` entries, in the order of :meth:`Robot.segments`.
    ax, ay, mu, c : slice
        Gaussian components (N/m, N/m, m, 1/m^2), ``N`` entries each.
    tip_force, tip_moment : slice or None
        World-frame tip force (N) and moment (N m), 3 entries each; None without a tip load.
    size : int
        Length of the parameter vector.
    """

    alpha: slice
    beta: slice
    seg_len: slice
    ax: slice
    ay: slice
    mu: slice
    c: slice
    tip_force: slice | None
    tip_moment: slice | None
    size: int


@dataclass(frozen=True)
class CollocationLayout:
    """Index maps of the unknown vector ``w`` and the collocation points.

    A *point* is one place along the backbone that carries a state: the base, every collocation
    point and (``"legendre"``) every interval end. Points are ordered by arc length; for
    ``"radau"`` there are ``1 + n_int * d`` of them, for ``"legendre"`` ``1 + n_int * (d + 1)``.

    Attributes
    ----------
    n_tubes, n_seg, n_int, degree : int
        Tubes ``m``, segments, mesh intervals (``n_seg * intervals``), polynomial degree ``d``.
    scheme : str
    nx : int
        States per point, ``12 + 2 m`` (rows of ``CollocationEquations.states``); the position
        (the first 3) is not an unknown but the collocation quadrature of the tangent, so each
        point has ``nx - 3`` unknowns in ``w``.
    nz : int
        Base unknowns, ``5 + m``: ``n(0)`` (3), base bending moment (2), ``uz(0)`` (m).
    nw : int
        Length of ``w`` (and of ``g``).
    tau : ndarray, shape (d + 1,)
        Normalised positions of an interval's polynomial nodes: 0, then the collocation points.
    quadrature : ndarray, shape (d, d)
        ``p_j = p_start + h sum_r quadrature[j, r] t_r`` over an interval's collocation points
        (``t = R e3`` the tangent, ``h`` the interval length).
    end_weights : ndarray, shape (d + 1,)
        The interval's polynomial evaluated at its end (Lagrange weights at 1).
    state_index : ndarray of int, shape (n_points, nx)
        ``w[state_index[j, i]]`` is state ``i`` at point ``j``; -1 where the state is no unknown:
        the position everywhere, and the whole base row (built from ``z`` and the parameters; see
        ``CollocationEquations.states``).
    interval_points : ndarray of int, shape (n_int, d + 1)
        The points carrying interval k's polynomial (its start, then its collocation points).
    interval_segment : ndarray of int, shape (n_int,)
        The segment each interval belongs to.
    seg_intervals : ndarray of int, shape (n_seg,)
        Mesh intervals in each segment (equal lengths within a segment).
    interval_local : ndarray of int, shape (n_int,)
        Index of each interval within its segment.
    point_interval, point_tau : ndarray, shape (n_points,)
        For each point, its interval and normalised position in it (the base: 0, 0; a Legendre
        end node: its interval's index and 1).
    slices : dict of str to slice
        Where each state sits in a point's state vector: ``p, quat, n, m, theta, uz`` (``theta``
        holds tubes 2..m).
    """

    n_tubes: int
    n_seg: int
    n_int: int
    degree: int
    scheme: str
    nx: int
    nz: int
    nw: int
    tau: np.ndarray
    quadrature: np.ndarray
    end_weights: np.ndarray
    state_index: np.ndarray
    interval_points: np.ndarray
    interval_segment: np.ndarray
    seg_intervals: np.ndarray
    interval_local: np.ndarray
    point_interval: np.ndarray
    point_tau: np.ndarray
    slices: dict[str, slice]

    @property
    def n_points(self) -> int:
        """Number of points carrying a state."""
        return int(self.state_index.shape[0])

    def interval_lengths(self, seg_len: np.ndarray) -> np.ndarray:
        """Interval lengths (same unit as ``seg_len``, the segment lengths), shape (n_int,)."""
        seg = self.interval_segment
        return np.asarray(seg_len)[seg] / self.seg_intervals[seg]

    def quat_index(self) -> np.ndarray:
        """``w`` indices of the quaternion at points 1..n_points-1, shape (n_points - 1, 4)."""
        return self.state_index[1:, self.slices["quat"]]


@dataclass
class CollocationEquations:
    """The symbolic collocation system, for reuse in larger problems (the inverse NLP).

    Attributes
    ----------
    w : casadi.SX, shape (nw, 1)
        The unknowns (dimensionless states and base unknowns), laid out as ``layout`` says.
    params : casadi.SX, shape (param_layout.size, 1)
        The parameters in SI units, laid out as ``param_layout`` says.
    g : casadi.SX, shape (nw, 1)
        The residual; ``g(w, params) = 0`` is the forward model.
    states : casadi.SX, shape (nx, n_points)
        The dimensionless state at every point as an expression of ``w`` and ``params`` (column
        0 is the base state, built from ``z``). Position in metres: ``Ls * states[0:3, j]``.
    u : casadi.SX, shape (3, n_points)
        Backbone curvature (dimensionless, divide by ``Ls`` for 1/m).
    s : casadi.SX, shape (n_points,)
        Arc length of every point (m), an expression of the segment lengths.
    layout : CollocationLayout
    param_layout : ParamLayout
    scales : dict of str to float
        ``length`` (m), ``force`` (N), ``moment`` (N m) and ``stiffness`` (N m^2) scales.
    """

    w: ca.SX
    params: ca.SX
    g: ca.SX
    states: ca.SX
    u: ca.SX
    s: ca.SX
    layout: CollocationLayout
    param_layout: ParamLayout
    scales: dict[str, float]


# ---------------------------------------------------------------------------------------------
# symbolic building blocks
# ---------------------------------------------------------------------------------------------
def _collocation_coefficients(degree: int, scheme: str) -> tuple[np.ndarray, np.ndarray]:
    """Polynomial nodes ``tau (d+1,)`` and derivative matrix ``C (d+1, d+1)``.

    ``C[r, j]`` is the derivative of the Lagrange basis polynomial of node r at node j.
    """
    tau = np.append(0.0, ca.collocation_points(degree, scheme))
    C = np.zeros((degree + 1, degree + 1))
    for r in range(degree + 1):
        poly = np.poly1d([1.0])
        for k in range(degree + 1):
            if k != r:
                poly *= np.poly1d([1.0, -tau[k]]) / (tau[r] - tau[k])
        dpoly = np.polyder(poly)
        C[r] = dpoly(tau)
    return tau, C


def _quadrature_matrix(C: np.ndarray) -> np.ndarray:
    """``A (d, d)``: collocation of ``p' = t`` gives ``p_j = p_0 + h sum_r A[j, r] t_r``.

    From ``sum_r C[r, j] p_r = h t_j`` (j = 1..d) and ``sum_r C[r, j] = 0``.
    """
    return np.linalg.inv(C[1:, 1:].T)


def lagrange_weights(tau: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Lagrange basis on nodes ``tau`` evaluated at ``x``: shape (len(x), len(tau))."""
    x = np.asarray(x, dtype=float)[:, None]
    out = np.ones((x.shape[0], tau.size))
    for r in range(tau.size):
        for k in range(tau.size):
            if k != r:
                out[:, r] *= (x[:, 0] - tau[k]) / (tau[r] - tau[k])
    return out


def _quat_to_R(q: Any) -> Any:
    """Rotation matrix of a (not necessarily unit) quaternion ``(w, x, y, z)`` (SX, 3x3)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    nn = w * w + x * x + y * y + z * z
    return (
        ca.vertcat(
            ca.horzcat(w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)),
            ca.horzcat(2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)),
            ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z),
        )
        / nn
    )


def _quat_to_R_np(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions ``q (n, 4)`` normalised first: shape (n, 3, 3)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _R_to_quat_np(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(n, 4)`` (w first) of rotation matrices ``R (n, 3, 3)``."""
    out = np.empty((R.shape[0], 4))
    for k, M in enumerate(R):
        tr = M[0, 0] + M[1, 1] + M[2, 2]
        if tr > 0:
            s = 2.0 * math.sqrt(tr + 1.0)
            out[k] = (
                0.25 * s,
                (M[2, 1] - M[1, 2]) / s,
                (M[0, 2] - M[2, 0]) / s,
                (M[1, 0] - M[0, 1]) / s,
            )
        elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
            s = 2.0 * math.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2])
            out[k] = (
                (M[2, 1] - M[1, 2]) / s,
                0.25 * s,
                (M[0, 1] + M[1, 0]) / s,
                (M[0, 2] + M[2, 0]) / s,
            )
        elif M[1, 1] > M[2, 2]:
            s = 2.0 * math.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2])
            out[k] = (
                (M[0, 2] - M[2, 0]) / s,
                (M[0, 1] + M[1, 0]) / s,
                0.25 * s,
                (M[1, 2] + M[2, 1]) / s,
            )
        else:
            s = 2.0 * math.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1])
            out[k] = (
                (M[1, 0] - M[0, 1]) / s,
                (M[0, 2] + M[2, 0]) / s,
                (M[1, 2] + M[2, 1]) / s,
                0.25 * s,
            )
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _scales(robot: Robot) -> dict[str, float]:
    Ls = float(robot.tubes[0].L)
    K = float(robot.bending_stiffness.sum())
    return {"length": Ls, "stiffness": K, "force": K / Ls**2, "moment": K / Ls}


def _check_topology(robot: Robot, topology: Topology) -> Topology:
    m = robot.n_tubes
    try:
        topo = tuple(tuple(bool(v) for v in row) for row in topology)
    except TypeError as err:
        raise ConfigurationError(f"topology must be a sequence of rows, got {topology!r}") from err
    if not topo:
        raise ConfigurationError("topology must hold at least one segment, got ()")
    for k, row in enumerate(topo):
        if len(row) != 2 * m:
            raise ConfigurationError(
                f"topology[{k}] must have 2m = {2 * m} flags (present, curved), got {len(row)}"
            )
        if not row[0]:
            raise ConfigurationError(f"topology[{k}]: tube 1 must be present in every segment")
    return topo


def _check_counts(
    seg_intervals: Sequence[int] | None, n_seg: int, opts: CollocationOptions
) -> tuple[int, ...]:
    if seg_intervals is None:
        return (opts.intervals,) * n_seg
    counts = tuple(seg_intervals)
    if len(counts) != n_seg or not all(
        isinstance(c, (int, np.integer)) and not isinstance(c, bool) and c >= 1 for c in counts
    ):
        raise ConfigurationError(
            f"seg_intervals must hold {n_seg} ints >= 1 (one per segment), got {seg_intervals!r}"
        )
    return tuple(int(c) for c in counts)


def _param_layout(m: int, n_seg: int, n_loads: int, tip_load: bool) -> ParamLayout:
    k = 0

    def take(size: int) -> slice:
        nonlocal k
        out = slice(k, k + size)
        k += size
        return out

    alpha, beta, seg_len = take(m), take(m), take(n_seg)
    ax, ay, mu, c = take(n_loads), take(n_loads), take(n_loads), take(n_loads)
    tf = take(3) if tip_load else None
    tm = take(3) if tip_load else None
    return ParamLayout(alpha, beta, seg_len, ax, ay, mu, c, tf, tm, k)


def _tail(v: Any) -> Any:
    """``v[1:]`` of a CasADi column as a column: CasADi slices a 1x1 to 1x0 (and an empty
    ``DM`` is 1x0), which broadcasts a scalar or breaks ``vertcat`` for a single tube."""
    return v[1:] if v.numel() > 1 else ca.SX(0, 1)


def build_equations(
    robot: Robot,
    topology: Topology,
    n_loads: int,
    options: CollocationOptions | None = None,
    tip_load: bool = True,
    seg_intervals: Sequence[int] | None = None,
) -> CollocationEquations:
    """Build the symbolic collocation residual ``g(w, params)`` and its layout.

    Parameters
    ----------
    robot : Robot
    topology : tuple of tuple of bool
        :meth:`Robot.topology` of the configurations to serve: per segment ``present + curved``
        flags (2m each).
    n_loads : int
        Number ``N`` of Gaussian components.
    options : CollocationOptions, optional
        Only the mesh fields (intervals, degree, scheme) are used.
    tip_load : bool
        Whether the tip force and moment are parameters (else they are zero).
    seg_intervals : sequence of int, optional
        Mesh intervals per segment; default ``options.intervals`` in every segment
        (:meth:`CollocationOptions.segment_intervals` gives the counts for given lengths).

    Returns
    -------
    CollocationEquations
        SX unknowns, parameters, residual, the state at every point and the index maps.
    """
    if not isinstance(robot, Robot):
        raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
    if isinstance(n_loads, bool) or not isinstance(n_loads, (int, np.integer)) or n_loads < 0:
        raise LoadError(f"n_loads must be an int >= 0, got {n_loads!r}")
    n_loads = int(n_loads)
    opts = options or CollocationOptions()
    topo = _check_topology(robot, topology)
    m = robot.n_tubes
    n_seg = len(topo)
    d = opts.degree
    legendre = opts.scheme == "legendre"
    tau, C = _collocation_coefficients(d, opts.scheme)
    D_end = lagrange_weights(tau, np.array([1.0]))[0]
    sc = _scales(robot)
    Ls, F, M = sc["length"], sc["force"], sc["moment"]
    kb = robot.bending_stiffness / sc["stiffness"]
    kt = robot.torsional_stiffness / sc["stiffness"]
    kappa = robot.kappa * Ls

    nx = 12 + 2 * m  # full state (with p) at a point
    ny = nx - 3  # unknowns per point: p is a quadrature of the tangent, not an unknown
    nz = 5 + m
    sl = {
        "p": slice(0, 3),
        "quat": slice(3, 7),
        "n": slice(7, 10),
        "m": slice(10, 13),
        "theta": slice(13, 12 + m),
        "uz": slice(12 + m, 12 + 2 * m),
    }
    ys = {k: slice(v.start - 3, v.stop - 3) for k, v in sl.items() if k != "p"}
    pl = _param_layout(m, n_seg, n_loads, tip_load)
    P = ca.SX.sym("params", pl.size)
    alpha = P[pl.alpha]
    beta = P[pl.beta] / Ls
    seg_len = P[pl.seg_len] / Ls
    ax = P[pl.ax] * (Ls / F)
    ay = P[pl.ay] * (Ls / F)
    mu = P[pl.mu] / Ls
    cc = P[pl.c] * Ls**2
    tipF = P[pl.tip_force] / F if tip_load else ca.SX.zeros(3)
    tipM = P[pl.tip_moment] / M if tip_load else ca.SX.zeros(3)

    counts = _check_counts(seg_intervals, n_seg, opts)
    n_int = int(sum(counts))
    stage_pts = d + 1 if legendre else d  # new points per interval
    nw = nz + n_int * stage_pts * ny
    W = ca.SX.sym("w", nw)
    A_quad = _quadrature_matrix(C)

    # ---- base state from z
    z = W[:nz]
    n0 = z[0:3]
    mb = z[3:5]
    uz0 = z[5 : 5 + m]
    mat = alpha - beta * uz0  # material angles at s = 0
    psi = mat[0]
    R0 = ca.vertcat(
        ca.horzcat(ca.cos(psi), -ca.sin(psi), 0),
        ca.horzcat(ca.sin(psi), ca.cos(psi), 0),
        ca.horzcat(0, 0, 1),
    )
    m0 = R0 @ ca.vertcat(mb, ca.dot(ca.DM(kt), uz0))
    Y0 = ca.vertcat(ca.cos(psi / 2), 0, 0, ca.sin(psi / 2), n0, m0, _tail(mat) - psi, uz0)

    def rhs(y: Any, s_abs: Any, present: np.ndarray, curved: np.ndarray) -> tuple[Any, Any, Any]:
        q = y[ys["quat"]]
        R = _quat_to_R(q)
        n = y[ys["n"]]
        mm = y[ys["m"]]
        theta = ca.vertcat(0, y[ys["theta"]])
        uz = y[ys["uz"]]
        mloc = R.T @ mm
        kb_p = kb * present
        kap = kappa * curved
        wgt = kb_p * kap
        kb_sum = float(kb_p.sum())
        ct, st = ca.cos(theta), ca.sin(theta)
        ux = (mloc[0] + ca.dot(ca.DM(wgt), ct)) / kb_sum
        uy = (mloc[1] + ca.dot(ca.DM(wgt), st)) / kb_sum
        u = ca.vertcat(ux, uy, uz[0])
        uiy = -st * ux + ct * uy
        e3 = R[:, 2]
        qw, qv = q[0], q[1:4]
        dq = 0.5 * ca.vertcat(-ca.dot(qv, u), qw * u + ca.cross(qv, u))
        if n_loads:
            gk = ca.exp(-cc * (s_abs - mu) ** 2)
            fb_x = ca.dot(gk, ax)
            fb_y = ca.dot(gk, ay)
            dn = -(R[:, 0] * fb_x + R[:, 1] * fb_y)
        else:
            dn = ca.SX.zeros(3)
        dm = -ca.cross(e3, n)
        dtheta = (_tail(uz) - uz[0]) * _tail(ca.DM(present))
        tors = kb / kt * kap * present
        duz = -ca.DM(tors) * uiy
        return ca.vertcat(dq, dn, dm, dtheta, duz), u, e3

    # ---- collocation equations, interval by interval
    g_parts = []
    ystates = [Y0]
    pos = [ca.SX.zeros(3)]
    u_cols = []
    s_cols = [ca.SX(0.0)]
    state_index = [np.full(nx, -1, dtype=int)]
    interval_points = []
    interval_segment = []
    interval_local = []
    point_interval = [0]
    point_tau = [0.0]
    offset = nz
    y_start, p_start, start_point = Y0, pos[0], 0
    s0_seg = ca.SX(0.0)
    k_int = 0
    u_first = None

    def new_point(k: int, t: float, s_expr: Any) -> Any:
        nonlocal offset
        y = W[offset : offset + ny]
        idx = np.full(nx, -1, dtype=int)
        idx[3:] = np.arange(offset, offset + ny)
        state_index.append(idx)
        offset += ny
        ystates.append(y)
        point_interval.append(k)
        point_tau.append(t)
        s_cols.append(s_expr)
        return y

    for seg, row in enumerate(topo):
        present = np.array(row[:m], dtype=float)
        curved = np.array(row[m:], dtype=float)
        h = seg_len[seg] / counts[seg]
        for i in range(counts[seg]):
            pts = [start_point]
            ylist = [
                new_point(k_int, float(tau[j]), s0_seg + h * (i + tau[j])) for j in range(1, d + 1)
            ]
            pts += list(range(len(ystates) - d, len(ystates)))
            yall = [y_start] + ylist
            tangents = []
            for j in range(1, d + 1):
                f, uj, tj = rhs(ylist[j - 1], s0_seg + h * (i + tau[j]), present, curved)
                u_cols.append(uj)
                tangents.append(tj)
                g_parts.append(sum(C[r, j] * yall[r] for r in range(d + 1)) - h * f)
            if k_int == 0:
                _, u_first, _ = rhs(Y0, ca.SX(0.0), present, curved)
            p_stage = [
                p_start + h * sum(A_quad[j, r] * tangents[r] for r in range(d)) for j in range(d)
            ]
            pos += p_stage
            interval_points.append(pts)
            interval_segment.append(seg)
            interval_local.append(i)
            if legendre:
                y_end = new_point(k_int, 1.0, s0_seg + h * (i + 1))
                g_parts.append(y_end - sum(D_end[r] * yall[r] for r in range(d + 1)))
                _, u_end, _ = rhs(y_end, s0_seg + h * (i + 1), present, curved)
                u_cols.append(u_end)
                p_end = D_end[0] * p_start + sum(D_end[r + 1] * p_stage[r] for r in range(d))
                pos.append(p_end)
                y_start, p_start, start_point = y_end, p_end, len(ystates) - 1
            else:
                y_start, p_start, start_point = ylist[-1], p_stage[-1], pts[-1]
            k_int += 1
        s0_seg = s0_seg + seg_len[seg]
    if offset != nw:
        raise SolverError(f"internal layout error: {offset} != {nw}", status="internal")
    g_parts.append(
        ca.vertcat(y_start[ys["n"]] - tipF, y_start[ys["m"]] - tipM, _tail(y_start[ys["uz"]]))
    )
    g = ca.vertcat(*g_parts)
    states = ca.vertcat(ca.horzcat(*pos), ca.horzcat(*ystates))
    layout = CollocationLayout(
        n_tubes=m,
        n_seg=n_seg,
        n_int=n_int,
        degree=d,
        scheme=opts.scheme,
        nx=nx,
        nz=nz,
        nw=nw,
        tau=tau,
        quadrature=A_quad,
        end_weights=D_end,
        state_index=np.array(state_index, dtype=int),
        interval_points=np.array(interval_points, dtype=int),
        interval_segment=np.array(interval_segment, dtype=int),
        seg_intervals=np.array(counts, dtype=int),
        interval_local=np.array(interval_local, dtype=int),
        point_interval=np.array(point_interval, dtype=int),
        point_tau=np.array(point_tau),
        slices=sl,
    )
    return CollocationEquations(
        w=W,
        params=P,
        g=g,
        states=states,
        u=ca.horzcat(u_first, *u_cols),
        s=ca.vertcat(*s_cols) * Ls,
        layout=layout,
        param_layout=pl,
        scales=sc,
    )


# ---------------------------------------------------------------------------------------------
# the built model
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CollocationSolution:
    """A raw collocation solution (no Shape built).

    Attributes
    ----------
    w : ndarray, shape (nw,)
        The unknowns (dimensionless), laid out as the model's ``layout`` says.
    params : ndarray, shape (param_layout.size,)
        The parameters it solves (SI units).
    s_points : ndarray, shape (n_points,)
        Arc length of every point (m).
    residual : float
        Max-norm of the dimensionless residual ``g`` at ``w``.
    iterations : int
        Newton iterations in total.
    continuation_steps : int
        Continuation steps (1 when solved directly).
    status : str
        How it was found: ``"warm"``, ``"direct"``, ``"continuation"`` or ``"shooting_guess"``.
    elapsed_s : float
        Wall time (s).
    """

    w: np.ndarray
    params: np.ndarray
    s_points: np.ndarray
    residual: float
    iterations: int
    continuation_steps: int
    status: str
    elapsed_s: float


@dataclass
class CollocationModel:
    """A built (and cached) collocation model for one robot, topology, N, mesh and tip flag.

    Get one with :func:`get_model`; then :meth:`solve` any configuration of that topology.
    """

    robot: Robot
    topology: Topology
    n_loads: int
    options: CollocationOptions
    tip_load: bool
    equations: CollocationEquations
    _rf: Any = field(repr=False)
    _solve_fn: Any = field(repr=False)
    _g_fn: Any = field(repr=False)
    _out_fn: Any = field(repr=False)
    _seg_of_point: np.ndarray = field(repr=False)
    _ux_seg: np.ndarray = field(repr=False)

    @property
    def layout(self) -> CollocationLayout:
        """Index maps of ``w``."""
        return self.equations.layout

    @property
    def param_layout(self) -> ParamLayout:
        """Where each parameter sits."""
        return self.equations.param_layout

    @property
    def key(self) -> tuple[Any, ...]:
        """The cache key it was built for."""
        counts = tuple(int(c) for c in self.layout.seg_intervals)
        return _key(self.robot, self.topology, counts, self.n_loads, self.options, self.tip_load)

    # ------------------------------------------------------------------ parameters
    def pack_params(
        self,
        q: Configuration,
        loads: GaussianLoads | None = None,
        tip_force: Any = None,
        tip_moment: Any = None,
    ) -> np.ndarray:
        """The parameter vector (SI) for ``q`` and the loads; checks the topology and ``N``."""
        loads = loads if loads is not None else GaussianLoads()
        if loads.n != self.n_loads:
            raise LoadError(f"this model takes N = {self.n_loads} loads, got loads.n = {loads.n}")
        segs = self.robot.segments(q)
        topo = tuple(seg.present + seg.curved for seg in segs)
        if topo != self.topology:
            raise ConfigurationError(
                f"q.beta={q.beta} gives segment topology {topo}, but this model was built for "
                f"{self.topology}; use get_model(robot, q, ...)"
            )
        pl = self.param_layout
        out = np.zeros(pl.size)
        out[pl.alpha] = q.alpha
        out[pl.beta] = q.beta
        out[pl.seg_len] = [seg.length for seg in segs]
        if self.n_loads:
            out[pl.ax] = loads.ax
            out[pl.ay] = loads.ay
            out[pl.mu] = loads.mu
            out[pl.c] = loads.c
        tf = np.zeros(3) if tip_force is None else np.asarray(tip_force, dtype=float)
        tm = np.zeros(3) if tip_moment is None else np.asarray(tip_moment, dtype=float)
        if tf.shape != (3,) or tm.shape != (3,):
            raise LoadError(
                f"tip_force and tip_moment must have shape (3,), got {tf.shape}, {tm.shape}"
            )
        if self.tip_load:
            out[pl.tip_force] = tf
            out[pl.tip_moment] = tm
        elif np.any(tf) or np.any(tm):
            raise LoadError("this model was built with tip_load=False but a tip load was given")
        return out

    def s_points(self, params: np.ndarray) -> np.ndarray:
        """Arc length of every point (m), shape (n_points,), for a parameter vector."""
        lay = self.layout
        seg_len = params[self.param_layout.seg_len]
        seg_start = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
        kint = lay.point_interval
        seg = lay.interval_segment[kint]
        local = (lay.interval_local[kint] + lay.point_tau) / lay.seg_intervals[seg]
        s = seg_start[seg] + seg_len[seg] * local
        s[0] = 0.0
        return s

    # ------------------------------------------------------------------ guesses
    def initial_guess(self, params: np.ndarray, relative: float = 1.0) -> np.ndarray:
        """The aligned unloaded shape (exact up to the discretisation at ``relative = 0``).

        Tubes are aligned with tube 1, so the shape is planar: arcs of the stiffness-weighted
        curvature of each segment, no internal loads, no torsion. The material angles are set to
        ``relative`` times the target relative rotations. Returns ``w`` of shape (nw,).
        """
        lay = self.layout
        pl = self.param_layout
        alpha = params[pl.alpha]
        seg_len = params[pl.seg_len]
        ux = self._ux_seg  # (n_seg,) aligned curvature, 1/m
        seg_start = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
        phi_start = np.concatenate([[0.0], np.cumsum(ux * seg_len)[:-1]])
        seg = self._seg_of_point
        phi = phi_start[seg] + ux[seg] * (self.s_points(params) - seg_start[seg])
        half = 0.5 * alpha[0]
        ca_, sa_ = math.cos(half), math.sin(half)
        cf, sf = np.cos(0.5 * phi), np.sin(0.5 * phi)
        Y = np.zeros((lay.n_points, lay.nx))
        Y[:, 3] = ca_ * cf
        Y[:, 4] = ca_ * sf
        Y[:, 5] = sa_ * sf
        Y[:, 6] = sa_ * cf
        rel = alpha - alpha[0]
        rel = np.pi - np.mod(np.pi - rel, 2.0 * np.pi)
        Y[:, lay.slices["theta"]] = relative * rel[1:]
        w = np.zeros(lay.nw)
        w[lay.state_index[1:, 3:]] = Y[1:, 3:]
        return w

    def guess_from_shape(self, shape: Shape, params: np.ndarray) -> np.ndarray:
        """``w`` sampled from a solved :class:`Shape` (any method) at this model's points.

        The shape's states are interpolated linearly in the normalised arc length ``s / S``.
        A collocation Shape of this very model is reused exactly (its ``info.extra["w"]``).
        """
        extra = shape.info.extra
        if (
            extra.get("model_key") == self.key
            and isinstance(extra.get("w"), np.ndarray)
            and extra["w"].shape == (self.layout.nw,)
        ):
            return np.array(extra["w"], dtype=float)
        lay = self.layout
        sc = self.equations.scales
        Ls, F, M = sc["length"], sc["force"], sc["moment"]
        s_pts = self.s_points(params)
        S = float(s_pts[-1])
        x = np.clip(s_pts / S, 0.0, 1.0) * shape.length
        src, idx = np.unique(shape.s, return_index=True)

        def interp(a: np.ndarray) -> np.ndarray:
            a = np.asarray(a)[idx]
            return np.column_stack([np.interp(x, src, a[:, k]) for k in range(a.shape[1])])

        quat = _R_to_quat_np(shape.R[idx])
        # sign continuity, starting from the base quaternion's sign (w >= 0 near psi ~ 0)
        for k in range(1, quat.shape[0]):
            if np.dot(quat[k], quat[k - 1]) < 0:
                quat[k] = -quat[k]
        R0 = shape.R[0]
        psi = math.atan2(R0[1, 0], R0[0, 0])
        q0 = np.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])
        if np.dot(quat[0], q0) < 0:
            quat = -quat
        X = np.zeros((lay.n_points, lay.nx))
        X[:, lay.slices["p"]] = interp(shape.p) / Ls
        qi = interp(quat)
        X[:, lay.slices["quat"]] = qi / np.linalg.norm(qi, axis=1, keepdims=True)
        X[:, lay.slices["n"]] = interp(shape.n) / F
        X[:, lay.slices["m"]] = interp(shape.m) / M
        X[:, lay.slices["theta"]] = interp(shape.theta)[:, 1:]
        X[:, lay.slices["uz"]] = interp(shape.uz) * Ls
        w = np.zeros(lay.nw)
        w[lay.state_index[1:, 3:]] = X[1:, 3:]
        m0_body = R0.T @ shape.m[0] / M
        w[0:3] = shape.n[0] / F
        w[3:5] = m0_body[:2]
        w[5 : 5 + lay.n_tubes] = shape.uz[0] * Ls
        return w

    # ------------------------------------------------------------------ solving
    def residual(self, w: np.ndarray, params: np.ndarray) -> np.ndarray:
        """The dimensionless residual ``g(w, params)``, shape (nw,)."""
        return np.asarray(self._g_fn(w, params)).ravel()

    def _newton(self, w0: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, float, int, bool]:
        """One rootfinder call; returns (w, max|g|, iterations, converged).

        Convergence is decided here from the re-evaluated residual, never from the solver's word.
        """
        if self.options.linear_solver == "banded":
            # KINSOL reports a failed try (we decide convergence below, and fall back) through
            # casadi_warning, which CasADi writes to Python's sys.stderr; keep it off the
            # user's terminal and in the debug log instead
            with _quiet_casadi():
                out_w, out_r = self._solve_fn(w0, params)  # rootfinder and residual in one call
            w = np.asarray(out_w).ravel()
            res = float(out_r)
            its = 1
        else:
            w = np.asarray(self._rf(w0, params)).ravel()
            its = int(self._rf.stats().get("iter_count", 0))
            res = (
                float(np.max(np.abs(self.residual(w, params))))
                if np.all(np.isfinite(w))
                else float("inf")
            )
        if not (np.all(np.isfinite(w)) and math.isfinite(res)):
            return np.asarray(w0, dtype=float), float("inf"), its, False
        return w, res, its, res < self.options.tol

    def solve(
        self,
        q: Configuration,
        loads: GaussianLoads | None = None,
        tip_force: Any = None,
        tip_moment: Any = None,
        warm: CollocationSolution | Shape | np.ndarray | None = None,
    ) -> CollocationSolution:
        """Solve the forward model for ``q`` and the loads; returns the raw solution.

        Parameters
        ----------
        q : Configuration
            Must have this model's topology (``robot.topology(q) == model.topology``).
        loads : GaussianLoads, optional
            ``N = model.n_loads`` components (N/m, m, 1/m^2).
        tip_force, tip_moment : array_like, shape (3,), optional
            World-frame tip force (N) and moment (N m); only with ``tip_load=True``.
        warm : CollocationSolution, Shape or ndarray (nw,), optional
            Initial guess: a previous solution of this model, a Shape (any method, interpolated)
            or a raw ``w``. Without one, the aligned unloaded shape.

        Returns
        -------
        CollocationSolution

        Raises
        ------
        SolverError
            Direct Newton, continuation and the shooting-guess fallback all failed.
        """
        start = time.perf_counter()
        params = self.pack_params(q, loads, tip_force, tip_moment)
        return self.solve_params(
            params, warm=warm, _start=start, _problem=(q, loads, tip_force, tip_moment)
        )

    def solve_params(
        self,
        params: np.ndarray,
        warm: CollocationSolution | Shape | np.ndarray | None = None,
        _start: float | None = None,
        _problem: tuple[Any, ...] | None = None,
    ) -> CollocationSolution:
        """:meth:`solve` for an already packed parameter vector (see :meth:`pack_params`)."""
        start = time.perf_counter() if _start is None else _start
        params = np.asarray(params, dtype=float)
        if params.shape != (self.param_layout.size,) or not np.all(np.isfinite(params)):
            raise ConfigurationError(
                f"params must be a finite vector of {self.param_layout.size} entries, "
                f"got shape {params.shape}"
            )
        opts = self.options
        total_its = 0
        last_res = float("nan")
        tried: list[str] = []
        deadline = start + opts.max_time_s
        if opts.continuation != "always" or warm is not None:
            tried.append("direct Newton")
            w0 = self._warm_vector(warm, params)
            w, res, its, ok = self._newton(w0, params)
            total_its += its
            last_res = res
            if ok:
                status = "warm" if warm is not None else "direct"
                return self._make_solution(w, params, res, total_its, 1, status, start)
            log.debug("collocation: direct Newton failed (residual %.2e), continuing", res)
        if opts.continuation != "never":
            tried.append("continuation")
            w, res, its, ok, steps = self._continuation(params, deadline)
            total_its += its
            last_res = res
            if ok:
                return self._make_solution(w, params, res, total_its, steps, "continuation", start)
        left = deadline - time.perf_counter()
        if opts.shooting_fallback and opts.continuation != "never" and left > 0:
            tried.append("the shooting solution as a guess")
            w0 = self._shooting_guess(params, _problem, left)
            if w0 is not None:
                w, res, its, ok = self._newton(w0, params)
                total_its += its
                last_res = res
                if ok:
                    return self._make_solution(
                        w, params, res, total_its, 1, "shooting_guess", start
                    )
        over = time.perf_counter() > deadline
        raise SolverError(
            f"collocation did not converge for robot {self.robot.name!r}, "
            f"alpha={tuple(params[self.param_layout.alpha].tolist())}, "
            f"beta={tuple(params[self.param_layout.beta].tolist())} (residual {last_res:.3e} > tol "
            f"{opts.tol:.1e}; tried {', '.join(tried)}"
            + (
                f"; its {opts.max_time_s:g} s budget, CollocationOptions.max_time_s, is spent"
                if over
                else ""
            )  # fmt: skip
            + "); the load may exceed a snap-through limit",
            status="time_budget" if over else "not_converged",
            iterations=total_its,
            residual=last_res,
        )

    def _warm_vector(self, warm: Any, params: np.ndarray) -> np.ndarray:
        nw = self.layout.nw
        if warm is None:
            return self.initial_guess(params)
        if isinstance(warm, CollocationSolution):
            if warm.w.shape != (nw,):
                raise ConfigurationError(
                    f"warm solution has {warm.w.size} unknowns, this model {nw}"
                )
            return warm.w
        if isinstance(warm, Shape):
            return self.guess_from_shape(warm, params)
        arr = np.asarray(warm, dtype=float)
        if arr.shape != (nw,) or not np.all(np.isfinite(arr)):
            raise ConfigurationError(
                f"warm must be a CollocationSolution, a Shape or a finite ({nw},) vector, "
                f"got shape {arr.shape}"
            )
        return arr

    def _scaled_params(self, params: np.ndarray, t: float) -> np.ndarray:
        pl = self.param_layout
        out = params.copy()
        alpha = params[pl.alpha]
        rel = alpha - alpha[0]
        rel = np.pi - np.mod(np.pi - rel, 2.0 * np.pi)
        out[pl.alpha] = alpha[0] + t * rel
        out[pl.ax] *= t
        out[pl.ay] *= t
        if self.tip_load:
            out[pl.tip_force] *= t
            out[pl.tip_moment] *= t
        return out

    def _continuation(
        self, params: np.ndarray, deadline: float = math.inf
    ) -> tuple[np.ndarray, float, int, bool, int]:
        opts = self.options
        pl = self.param_layout
        alpha = params[pl.alpha]
        rel = alpha - alpha[0]
        rel = np.pi - np.mod(np.pi - rel, 2.0 * np.pi)
        max_rel = float(np.max(np.abs(rel)))
        p0 = self._scaled_params(params, 0.0)
        w, res, its, ok = self._newton(self.initial_guess(p0, relative=0.0), p0)
        total = its
        if not ok:
            return w, res, total, False, 0
        t, t_prev, w_prev = 0.0, 0.0, None
        cap = 1.0 if max_rel == 0.0 else min(1.0, opts.max_rotation_step / max_rel)
        dt = cap
        steps = 0
        while t < 1.0:
            if time.perf_counter() > deadline:
                return w, res, total, False, steps
            t_new = min(1.0, t + dt)
            if w_prev is not None and t > t_prev:
                guess = w + (w - w_prev) * (t_new - t) / (t - t_prev)
            else:
                guess = w
            pt = self._scaled_params(params, t_new)
            w_new, res, its, ok = self._newton(guess, pt)
            total += its
            if ok:
                w_prev, t_prev = w, t
                w, t = w_new, t_new
                steps += 1
                dt = min(dt * (2.0 if its <= 4 else 1.0), cap)
                continue
            dt *= 0.5
            log.debug("collocation: continuation step failed at t=%.4f, halving to %.2e", t_new, dt)
            if dt < opts.min_step:
                return w, res, total, False, steps
        return w, res, total, True, steps

    def _shooting_guess(
        self, params: np.ndarray, problem: tuple[Any, ...] | None, max_time_s: float
    ) -> np.ndarray | None:
        from solvers.shooting import ShootingOptions, solve_shooting

        pl = self.param_layout
        if problem is None:
            q = Configuration(alpha=tuple(params[pl.alpha]), beta=tuple(params[pl.beta]))
            loads = GaussianLoads(
                tuple(params[pl.ax]),
                tuple(params[pl.ay]),
                tuple(params[pl.mu]),
                tuple(params[pl.c]),
            )
            tf = params[pl.tip_force] if self.tip_load else None
            tm = params[pl.tip_moment] if self.tip_load else None
        else:
            q, loads, tf, tm = problem
        try:
            shape = solve_shooting(
                self.robot, q, loads, tf, tm, ShootingOptions(max_time_s=max_time_s)
            )
        except SolverError as err:
            log.debug("collocation: shooting fallback failed too: %s", err)
            return None
        return self.guess_from_shape(shape, params)

    def _make_solution(
        self,
        w: np.ndarray,
        params: np.ndarray,
        res: float,
        its: int,
        steps: int,
        status: str,
        start: float,
    ) -> CollocationSolution:
        return CollocationSolution(
            w=w,
            params=params,
            s_points=self.s_points(params),
            residual=res,
            iterations=its,
            continuation_steps=steps,
            status=status,
            elapsed_s=time.perf_counter() - start,
        )

    # ------------------------------------------------------------------ outputs
    def interpolation_matrix(self, s_query: Any, params: np.ndarray) -> np.ndarray:
        """Weights ``A (k, n_points)`` with ``p(s_query) = A @ p_points`` (collocation polynomials).

        ``s_query`` in m (in ``[0, S]``); the interval containing each query depends on the
        segment lengths in ``params``. The inverse problem can pass ``A`` as a parameter and form
        ``Ls * states[0:3, :] @ A.T`` symbolically.
        """
        s_q = np.atleast_1d(np.asarray(s_query, dtype=float))
        if s_q.ndim != 1 or not np.all(np.isfinite(s_q)):
            raise ConfigurationError(f"s_query must be a finite 1-D array, got {s_query!r}")
        lay = self.layout
        seg_len = params[self.param_layout.seg_len]
        S = float(seg_len.sum())
        tol = 1e-12 * max(1.0, S)
        if s_q.size and (s_q.min() < -tol or s_q.max() > S + tol):
            raise ConfigurationError(
                f"s_query must lie in [0, S] = [0, {S!r}] m, got range [{s_q.min()!r}, {s_q.max()!r}]"
            )
        h = lay.interval_lengths(seg_len)
        bounds = np.concatenate([[0.0], np.cumsum(h)])
        k = np.clip(np.searchsorted(bounds, s_q, side="right") - 1, 0, lay.n_int - 1)
        x = np.clip((s_q - bounds[k]) / h[k], 0.0, 1.0)
        wts = lagrange_weights(lay.tau, x)
        A = np.zeros((s_q.size, lay.n_points))
        rows = np.repeat(np.arange(s_q.size), lay.degree + 1)
        np.add.at(A, (rows, lay.interval_points[k].ravel()), wts.ravel())
        return A

    def point_positions(self, sol: CollocationSolution) -> np.ndarray:
        """Positions at every point (m), shape (n_points, 3).

        The collocation quadrature of the tangent ``R e3`` interval by interval (numpy; the same
        values as ``CollocationEquations.states[0:3]``).
        """
        lay = self.layout
        Ls = self.equations.scales["length"]
        q = sol.w[lay.quat_index()]
        w_, x_, y_, z_ = q.T
        nn = w_ * w_ + x_ * x_ + y_ * y_ + z_ * z_
        t = (
            np.column_stack(
                [
                    2 * (x_ * z_ + w_ * y_),
                    2 * (y_ * z_ - w_ * x_),
                    w_ * w_ - x_ * x_ - y_ * y_ + z_ * z_,
                ]
            )
            / nn[:, None]
        )
        h = lay.interval_lengths(sol.params[self.param_layout.seg_len]) / Ls  # (n_int,)
        stage = lay.interval_points[:, 1:] - 1  # rows of t (points 1..)
        T = t[stage]  # (n_int, d, 3)
        incr = h[:, None, None] * np.einsum("jr,krc->kjc", lay.quadrature, T)  # (n_int, d, 3)
        if lay.scheme == "legendre":
            step = np.einsum("j,kjc->kc", lay.end_weights[1:], incr)
        else:
            step = incr[:, -1]
        p_start = np.vstack([np.zeros((1, 3)), np.cumsum(step, axis=0)[:-1]])
        P = np.zeros((lay.n_points, 3))
        P[lay.interval_points[:, 1:]] = p_start[:, None, :] + incr
        if lay.scheme == "legendre":
            ends = lay.interval_points[:, -1] + 1
            P[ends] = p_start + step
        return P * Ls

    def positions(self, sol: CollocationSolution, s_query: Any) -> np.ndarray:
        """Backbone positions (m) at arc lengths ``s_query`` (m), shape (k, 3).

        Evaluates the collocation polynomial of the interval containing each ``s``.
        """
        A = self.interpolation_matrix(s_query, sol.params)
        return A @ self.point_positions(sol)

    def to_shape(self, sol: CollocationSolution) -> Shape:
        """A full :class:`Shape` (SI units) sampled at every point."""
        lay = self.layout
        sc = self.equations.scales
        Ls, F, M = sc["length"], sc["force"], sc["moment"]
        X, U = self._out_fn(sol.w, sol.params)
        X = np.asarray(X)
        U = np.asarray(U)
        quat = X[lay.slices["quat"]].T
        qn = np.linalg.norm(quat, axis=1)
        R = _quat_to_R_np(quat)
        orth = float(np.max(np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3))))
        m = lay.n_tubes
        theta = np.column_stack([np.zeros(lay.n_points), X[lay.slices["theta"]].T])
        info = SolveInfo(
            method="collocation",
            converged=True,
            residual=sol.residual,
            iterations=sol.iterations,
            continuation_steps=sol.continuation_steps,
            elapsed_s=sol.elapsed_s,
            extra={
                "status": sol.status,
                "quat_norm_defect": float(np.max(np.abs(qn - 1.0))),
                "orthonormality_defect": orth,
                "mesh": {
                    "intervals": lay.seg_intervals.tolist(),
                    "degree": self.options.degree,
                    "scheme": self.options.scheme,
                    "segments": lay.n_seg,
                    "unknowns": lay.nw,
                },
                "w": sol.w.copy(),
                "model_key": self.key,
            },
        )
        if m != theta.shape[1]:
            raise SolverError("internal theta layout error", status="internal")
        return Shape(
            s=sol.s_points.copy(),
            p=X[lay.slices["p"]].T * Ls,
            R=R,
            n=X[lay.slices["n"]].T * F,
            m=X[lay.slices["m"]].T * M,
            u=U.T / Ls,
            uz=X[lay.slices["uz"]].T / Ls,
            theta=theta,
            info=info,
        )


# ---------------------------------------------------------------------------------------------
# cache
# ---------------------------------------------------------------------------------------------
_CACHE: dict[tuple[Any, ...], CollocationModel] = {}


def _key(
    robot: Robot,
    topology: Topology,
    counts: tuple[int, ...],
    n_loads: int,
    options: CollocationOptions,
    tip_load: bool,
) -> tuple[Any, ...]:
    return (robot.hash, topology, counts, int(n_loads), options.build_key, bool(tip_load))


def clear_cache() -> None:
    """Forget every built model."""
    _CACHE.clear()


def get_model(
    robot: Robot,
    q_or_topology: Configuration | Topology,
    n_loads: int,
    options: CollocationOptions | None = None,
    tip_load: bool = True,
    seg_intervals: Sequence[int] | None = None,
) -> CollocationModel:
    """The collocation model for ``robot``, the topology of ``q``, ``N`` loads and a mesh.

    Built on first use (0.1-0.5 s) and cached by (robot hash, topology, intervals per segment,
    N, options.build_key, tip flag). Solving options (``continuation``, ``max_rotation_step``...)
    are taken from ``options`` on every call without a rebuild.

    A model solves every ``q`` of its topology. Got from a configuration, its intervals per
    segment follow ``options.segment_intervals(segment lengths of q)``, which is what the
    accuracy figures assume: call ``get_model(robot, q, ...)`` per sample (a dict look-up).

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
        topology = _check_topology(robot, q_or_topology)
        counts = (opts.intervals,) * len(topology)
    if seg_intervals is not None:
        counts = _check_counts(seg_intervals, len(topology), opts)
    key = _key(robot, topology, counts, n_loads, opts, tip_load)
    model = _CACHE.get(key)
    if model is None:
        model = _build_model(robot, topology, counts, int(n_loads), opts, tip_load)
        _CACHE[key] = model
    elif model.options != opts:
        model = CollocationModel(
            robot=model.robot,
            topology=model.topology,
            n_loads=model.n_loads,
            options=opts,
            tip_load=model.tip_load,
            equations=model.equations,
            _rf=model._rf,
            _solve_fn=model._solve_fn,
            _g_fn=model._g_fn,
            _out_fn=model._out_fn,
            _seg_of_point=model._seg_of_point,
            _ux_seg=model._ux_seg,
        )
    return model


def _aligned_curvature(robot: Robot, topology: Topology) -> np.ndarray:
    """Per segment, the curvature (1/m) of the aligned unloaded tubes: ``sum kb kappa / sum kb``."""
    m = robot.n_tubes
    kb = robot.bending_stiffness
    out = []
    for row in topology:
        present = np.array(row[:m], dtype=float)
        curved = np.array(row[m:], dtype=float)
        out.append(float((kb * present * curved * robot.kappa).sum() / (kb * present).sum()))
    return np.array(out)


def _build_model(
    robot: Robot,
    topology: Topology,
    counts: tuple[int, ...],
    n_loads: int,
    opts: CollocationOptions,
    tip_load: bool,
) -> CollocationModel:
    t0 = time.perf_counter()
    eqs = build_equations(robot, topology, n_loads, opts, tip_load, seg_intervals=counts)
    g_fn = ca.Function("ctcr_colloc_g", [eqs.w, eqs.params], [eqs.g])
    if opts.linear_solver == "banded":
        rows, cols = ca.jacobian(eqs.g, eqs.w).sparsity().get_triplet()
        diff = np.asarray(rows) - np.asarray(cols)
        rf = ca.rootfinder(
            "ctcr_colloc_rf",
            "kinsol",
            g_fn,
            {
                "abstol": opts.tol,
                "max_iter": opts.max_iter,
                "linear_solver_type": "banded",
                "lower_bandwidth": int(max(diff.max(), 0)),
                "upper_bandwidth": int(max(-diff.min(), 0)),
                "strategy": "linesearch",
                "disable_internal_warnings": True,
                "error_on_fail": False,
            },
        )
    else:
        rf = ca.rootfinder(
            "ctcr_colloc_rf",
            "newton",
            g_fn,
            {
                "abstol": opts.tol,
                "abstolStep": 1e-14,
                "max_iter": opts.max_iter,
                "error_on_fail": False,
                "linear_solver": opts.linear_solver,
            },
        )
    w_mx = ca.MX.sym("w0", eqs.layout.nw)
    p_mx = ca.MX.sym("params", eqs.param_layout.size)
    w_sol = rf(w_mx, p_mx)
    solve_fn = ca.Function(
        "ctcr_colloc_solve", [w_mx, p_mx], [w_sol, ca.norm_inf(g_fn(w_sol, p_mx))]
    )
    out_fn = ca.Function("ctcr_colloc_out", [eqs.w, eqs.params], [eqs.states, eqs.u])
    log.debug(
        "collocation: built model for %s (%d segments, N=%d, %d unknowns) in %.3f s",
        robot.name,
        eqs.layout.n_seg,
        n_loads,
        eqs.layout.nw,
        time.perf_counter() - t0,
    )
    return CollocationModel(
        robot=robot,
        topology=topology,
        n_loads=n_loads,
        options=opts,
        tip_load=tip_load,
        equations=eqs,
        _rf=rf,
        _solve_fn=solve_fn,
        _g_fn=g_fn,
        _out_fn=out_fn,
        _seg_of_point=eqs.layout.interval_segment[eqs.layout.point_interval],
        _ux_seg=_aligned_curvature(robot, topology),
    )


# ---------------------------------------------------------------------------------------------
# Shape-level entry point
# ---------------------------------------------------------------------------------------------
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

"""The collocation equations: the symbolic residual ``g(w, params)`` of the forward model
(:func:`build_equations`), the layouts of the unknowns and the parameters, the scales.

See :mod:`solvers.collocation` for the state, the unknown vector ``w`` and the parameter vector.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from ctcr_est.errors import ConfigurationError, LoadError, SolverError
from ctcr_est.robot import Robot

from .basis import collocation_coefficients, lagrange_weights, quadrature_matrix
from .options import CollocationOptions
from .quaternion import quat_to_R

__all__ = [
    "CollocationEquations",
    "CollocationLayout",
    "ParamLayout",
    "Topology",
    "build_equations",
    "check_counts",
    "check_topology",
]

Topology = tuple[tuple[bool, ...], ...]
"""Per segment, ``present + curved`` flags of the m tubes (2m booleans): :meth:`Robot.topology`."""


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


def _scales(robot: Robot) -> dict[str, float]:
    """Length ``L_1`` (m), stiffness ``sum E_i I_i`` (N m^2), force and moment scales."""
    Ls = float(robot.tubes[0].L)
    K = float(robot.bending_stiffness.sum())
    return {"length": Ls, "stiffness": K, "force": K / Ls**2, "moment": K / Ls}


def check_topology(robot: Robot, topology: Topology) -> Topology:
    """``topology`` as a tuple of tuples of bool, checked for ``robot`` (2m flags per segment,
    tube 1 present everywhere); raises :class:`ConfigurationError` naming the bad row."""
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


def check_counts(
    seg_intervals: Sequence[int] | None, n_seg: int, opts: CollocationOptions
) -> tuple[int, ...]:
    """Mesh intervals per segment: ``seg_intervals`` checked (``n_seg`` ints >= 1), or
    ``opts.intervals`` in every segment when None."""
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
    """The blocks of the parameter vector, in order (see :class:`ParamLayout`)."""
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


def _state_slices(m: int) -> dict[str, slice]:
    """Where each state sits in a point's full state vector (with ``p``), for ``m`` tubes."""
    return {
        "p": slice(0, 3),
        "quat": slice(3, 7),
        "n": slice(7, 10),
        "m": slice(10, 13),
        "theta": slice(13, 12 + m),
        "uz": slice(12 + m, 12 + 2 * m),
    }


class _Scaled(NamedTuple):
    """The parameters as dimensionless SX expressions: rotations (rad), lengths in units of
    ``L_1``, concentrations in ``1 / L_1^2``, loads in the force and moment scales."""

    alpha: Any
    beta: Any
    seg_len: Any
    ax: Any
    ay: Any
    mu: Any
    c: Any
    tip_force: Any
    tip_moment: Any


def _dimensionless_params(P: Any, pl: ParamLayout, sc: dict[str, float], tip_load: bool) -> _Scaled:
    """The blocks of the parameter vector ``P`` (SI) in the model's scales."""
    Ls, F, M = sc["length"], sc["force"], sc["moment"]
    return _Scaled(
        alpha=P[pl.alpha],
        beta=P[pl.beta] / Ls,
        seg_len=P[pl.seg_len] / Ls,
        ax=P[pl.ax] * (Ls / F),
        ay=P[pl.ay] * (Ls / F),
        mu=P[pl.mu] / Ls,
        c=P[pl.c] * Ls**2,
        tip_force=P[pl.tip_force] / F if tip_load else ca.SX.zeros(3),
        tip_moment=P[pl.tip_moment] / M if tip_load else ca.SX.zeros(3),
    )


def _base_state(z: Any, prm: _Scaled, kt: np.ndarray, m: int) -> Any:
    """The state at ``s = 0`` without ``p`` (``nx - 3`` rows) from the ``5 + m`` base unknowns
    ``z = (n(0), (R(0)^T m(0))_xy, uz(0))``: ``R(0) = Rz(psi)`` with ``psi`` tube 1's material
    angle ``alpha_1 - beta_1 uz_1(0)``, the torsional moment from ``uz(0)``."""
    n0 = z[0:3]
    mb = z[3:5]
    uz0 = z[5 : 5 + m]
    mat = prm.alpha - prm.beta * uz0  # material angles at s = 0
    psi = mat[0]
    R0 = ca.vertcat(
        ca.horzcat(ca.cos(psi), -ca.sin(psi), 0),
        ca.horzcat(ca.sin(psi), ca.cos(psi), 0),
        ca.horzcat(0, 0, 1),
    )
    m0 = R0 @ ca.vertcat(mb, ca.dot(ca.DM(kt), uz0))
    return ca.vertcat(ca.cos(psi / 2), 0, 0, ca.sin(psi / 2), n0, m0, _tail(mat) - psi, uz0)


def _make_rhs(
    kb: np.ndarray,
    kt: np.ndarray,
    kappa: np.ndarray,
    prm: _Scaled,
    n_loads: int,
    ys: dict[str, slice],
) -> Any:
    """The right-hand side of the kinostatic ODE in one segment (dimensionless stiffnesses
    ``kb``, ``kt`` and pre-curvatures ``kappa``; ``ys``: the state slices without ``p``).

    ``rhs(y, s, present, curved) -> (y', u, R e3)``: the derivative of the state without
    ``p``, the backbone curvature and the tangent, for the tubes ``present`` and ``curved``
    (0/1 arrays of m entries) in the segment.
    """

    def rhs(y: Any, s_abs: Any, present: np.ndarray, curved: np.ndarray) -> tuple[Any, Any, Any]:
        q = y[ys["quat"]]
        R = quat_to_R(q)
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
            gk = ca.exp(-prm.c * (s_abs - prm.mu) ** 2)
            fb_x = ca.dot(gk, prm.ax)
            fb_y = ca.dot(gk, prm.ay)
            dn = -(R[:, 0] * fb_x + R[:, 1] * fb_y)
        else:
            dn = ca.SX.zeros(3)
        dm = -ca.cross(e3, n)
        dtheta = (_tail(uz) - uz[0]) * _tail(ca.DM(present))
        tors = kb / kt * kap * present
        duz = -ca.DM(tors) * uiy
        return ca.vertcat(dq, dn, dm, dtheta, duz), u, e3

    return rhs


class _Basis(NamedTuple):
    """One interval's collocation basis (see :mod:`solvers.collocation.basis`)."""

    degree: int
    tau: np.ndarray  # (d + 1,) nodes
    C: np.ndarray  # (d + 1, d + 1) derivative matrix
    quadrature: np.ndarray  # (d, d) position quadrature
    end_weights: np.ndarray  # (d + 1,) the polynomial at the interval end


class _Mesh:
    """The points, index maps and expressions collected while the intervals are laid out along
    the backbone, base to tip (:meth:`lay_out`); then the :class:`CollocationLayout`."""

    def __init__(self, W: Any, nx: int, ny: int, nz: int, Y0: Any) -> None:
        self.W, self.nx, self.ny = W, nx, ny
        self.offset = nz  # next unused entry of W
        self.g_parts: list[Any] = []
        self.ystates = [Y0]
        self.pos = [ca.SX.zeros(3)]
        self.u_cols: list[Any] = []
        self.u_first: Any = None
        self.s_cols = [ca.SX(0.0)]
        self.state_index = [np.full(nx, -1, dtype=int)]
        self.interval_points: list[list[int]] = []
        self.interval_segment: list[int] = []
        self.interval_local: list[int] = []
        self.point_interval = [0]
        self.point_tau = [0.0]

    def new_point(self, k: int, t: float, s_expr: Any) -> Any:
        """The unknowns of a new point (interval ``k``, position ``t`` in it, arc length
        ``s_expr``): the next ``ny`` entries of ``W``."""
        y = self.W[self.offset : self.offset + self.ny]
        idx = np.full(self.nx, -1, dtype=int)
        idx[3:] = np.arange(self.offset, self.offset + self.ny)
        self.state_index.append(idx)
        self.offset += self.ny
        self.ystates.append(y)
        self.point_interval.append(k)
        self.point_tau.append(t)
        self.s_cols.append(s_expr)
        return y

    def lay_out(
        self,
        topo: Topology,
        counts: tuple[int, ...],
        seg_len: Any,
        rhs: Any,
        b: _Basis,
        m: int,
        legendre: bool,
    ) -> Any:
        """Collocation equations and position quadrature, interval by interval; returns the
        state at the tip (without ``p``)."""
        d, tau, C = b.degree, b.tau, b.C
        y_start, p_start, start_point = self.ystates[0], self.pos[0], 0
        s0_seg = ca.SX(0.0)
        k_int = 0
        for seg, row in enumerate(topo):
            present = np.array(row[:m], dtype=float)
            curved = np.array(row[m:], dtype=float)
            h = seg_len[seg] / counts[seg]
            for i in range(counts[seg]):
                pts = [start_point]
                ylist = [
                    self.new_point(k_int, float(tau[j]), s0_seg + h * (i + tau[j]))
                    for j in range(1, d + 1)
                ]
                pts += list(range(len(self.ystates) - d, len(self.ystates)))
                yall = [y_start] + ylist
                tangents = []
                for j in range(1, d + 1):
                    f, uj, tj = rhs(ylist[j - 1], s0_seg + h * (i + tau[j]), present, curved)
                    self.u_cols.append(uj)
                    tangents.append(tj)
                    self.g_parts.append(sum(C[r, j] * yall[r] for r in range(d + 1)) - h * f)
                if k_int == 0:
                    _, self.u_first, _ = rhs(self.ystates[0], ca.SX(0.0), present, curved)
                p_stage = [
                    p_start + h * sum(b.quadrature[j, r] * tangents[r] for r in range(d))
                    for j in range(d)
                ]
                self.pos += p_stage
                self.interval_points.append(pts)
                self.interval_segment.append(seg)
                self.interval_local.append(i)
                if legendre:
                    D_end = b.end_weights
                    y_end = self.new_point(k_int, 1.0, s0_seg + h * (i + 1))
                    self.g_parts.append(y_end - sum(D_end[r] * yall[r] for r in range(d + 1)))
                    _, u_end, _ = rhs(y_end, s0_seg + h * (i + 1), present, curved)
                    self.u_cols.append(u_end)
                    p_end = D_end[0] * p_start + sum(D_end[r + 1] * p_stage[r] for r in range(d))
                    self.pos.append(p_end)
                    y_start, p_start, start_point = y_end, p_end, len(self.ystates) - 1
                else:
                    y_start, p_start, start_point = ylist[-1], p_stage[-1], pts[-1]
                k_int += 1
            s0_seg = s0_seg + seg_len[seg]
        return y_start

    def layout(
        self,
        m: int,
        counts: tuple[int, ...],
        scheme: str,
        b: _Basis,
        nz: int,
        slices: dict[str, slice],
    ) -> CollocationLayout:
        """The index maps of what :meth:`lay_out` built."""
        return CollocationLayout(
            n_tubes=m,
            n_seg=len(counts),
            n_int=int(sum(counts)),
            degree=b.degree,
            scheme=scheme,
            nx=self.nx,
            nz=nz,
            nw=self.offset,
            tau=b.tau,
            quadrature=b.quadrature,
            end_weights=b.end_weights,
            state_index=np.array(self.state_index, dtype=int),
            interval_points=np.array(self.interval_points, dtype=int),
            interval_segment=np.array(self.interval_segment, dtype=int),
            seg_intervals=np.array(counts, dtype=int),
            interval_local=np.array(self.interval_local, dtype=int),
            point_interval=np.array(self.point_interval, dtype=int),
            point_tau=np.array(self.point_tau),
            slices=slices,
        )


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
    topo = check_topology(robot, topology)
    m = robot.n_tubes
    n_seg = len(topo)
    d = opts.degree
    legendre = opts.scheme == "legendre"
    tau, C = collocation_coefficients(d, opts.scheme)
    basis = _Basis(d, tau, C, quadrature_matrix(C), lagrange_weights(tau, np.array([1.0]))[0])
    sc = _scales(robot)
    kb = robot.bending_stiffness / sc["stiffness"]
    kt = robot.torsional_stiffness / sc["stiffness"]
    kappa = robot.kappa * sc["length"]

    nx = 12 + 2 * m  # full state (with p) at a point
    ny = nx - 3  # unknowns per point: p is a quadrature of the tangent, not an unknown
    nz = 5 + m
    sl = _state_slices(m)
    ys = {k: slice(v.start - 3, v.stop - 3) for k, v in sl.items() if k != "p"}
    pl = _param_layout(m, n_seg, n_loads, tip_load)
    P = ca.SX.sym("params", pl.size)
    prm = _dimensionless_params(P, pl, sc, tip_load)

    counts = check_counts(seg_intervals, n_seg, opts)
    n_int = int(sum(counts))
    stage_pts = d + 1 if legendre else d  # new points per interval
    nw = nz + n_int * stage_pts * ny
    W = ca.SX.sym("w", nw)
    mesh = _Mesh(W, nx, ny, nz, _base_state(W[:nz], prm, kt, m))
    rhs = _make_rhs(kb, kt, kappa, prm, n_loads, ys)
    y_tip = mesh.lay_out(topo, counts, prm.seg_len, rhs, basis, m, legendre)
    if mesh.offset != nw:
        raise SolverError(f"internal layout error: {mesh.offset} != {nw}", status="internal")
    mesh.g_parts.append(
        ca.vertcat(
            y_tip[ys["n"]] - prm.tip_force, y_tip[ys["m"]] - prm.tip_moment, _tail(y_tip[ys["uz"]])
        )
    )
    return CollocationEquations(
        w=W,
        params=P,
        g=ca.vertcat(*mesh.g_parts),
        states=ca.vertcat(ca.horzcat(*mesh.pos), ca.horzcat(*mesh.ystates)),
        u=ca.horzcat(mesh.u_first, *mesh.u_cols),
        s=ca.vertcat(*mesh.s_cols) * sc["length"],
        layout=mesh.layout(m, counts, opts.scheme, basis, nz, sl),
        param_layout=pl,
        scales=sc,
    )

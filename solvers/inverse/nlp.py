"""The inverse problem's NLP (:class:`InverseProblem`): decision variables, parameters,
constraints (the collocation equations and the position quadrature), objective, Ipopt options,
bounds and the Jacobian behind the Laplace covariance; cached per model and options
(:func:`get_problem`, :data:`PROBLEM_CACHE`). The markers enter as parameters only (each
interval's markers folded into ``d + 1`` residuals of its points, see :meth:`InverseProblem.pack`),
so one NLP serves every marker layout.

See :mod:`solvers.inverse` for the formulation.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot
from solvers import LRUCache
from solvers.compiled import CompiledLibrary, compile_functions, compile_mode

from ..collocation import (
    CollocationLayout,
    CollocationModel,
    CollocationSolution,
    get_model,
    lagrange_weights,
)
from .options import SIGMA_REF, InverseOptions

__all__ = [
    "PROBLEM_CACHE",
    "PROBLEM_CACHE_SIZE",
    "InverseProblem",
    "IpoptResult",
    "MarkerLayout",
    "get_problem",
    "marker_layout",
]

log = logging.getLogger(__name__)

PROBLEM_CACHE_SIZE = 128
"""Most NLPs kept; one per topology, mesh, N and options in use (the symbolic problem, up to two
Ipopt instances and the Laplace Jacobian). The marker layout is a parameter: 300 samples of
one N of the robot's whole workspace need 4-12."""

C_REF = 1000.0
"""1/m^2: an estimated ``c`` is the decision variable ``c / C_REF`` (of order 1 like the
amplitudes and ``mu / S``; in 1/m^2 its gradient is a thousand times smaller than theirs and
Ipopt stopped short of it)."""

OFFSET_REF = 1e-3
"""m: an estimated marker offset (``InverseOptions.marker_offset``) is the decision variable
``delta / OFFSET_REF`` (millimetres, of order 1 like the other unknowns)."""

# the blocks of the NLP parameter vector, in order (see InverseProblem.pack)
_P_BLOCKS = ("alpha", "beta", "seg_len", "c_fixed", "tip_force", "tip_moment", "offset", "rfac",
             "zmat", "ysq", "theta0", "prec0", "tikhonov", "rho")  # fmt: skip


@dataclass(frozen=True)
class MarkerLayout:
    """Where the markers sit on the mesh of one model (:func:`get_problem`).

    Attributes
    ----------
    intervals : ndarray of int, shape (K,)
        The mesh interval of every marker.
    weights : ndarray, shape (d + 1, K)
        The Lagrange weights of every marker on its interval's points.
    """

    intervals: np.ndarray
    weights: np.ndarray

    def points(self, degree: int) -> np.ndarray:
        """``(K, degree + 1)``: every marker's interval points as columns of the stacked
        interval points (``_stage_positions``)."""
        d1 = degree + 1
        return self.intervals[:, None] * d1 + np.arange(d1)[None, :]


@dataclass
class IpoptResult:
    """One Ipopt solve from one start (:meth:`InverseProblem.solve`).

    Attributes
    ----------
    loads : GaussianLoads
        The loads of the solution (unsorted).
    x : ndarray
        The decision vector ``(w, P, theta)``.
    objective : float
        Ipopt's objective (``rho`` times the true one, see :mod:`solvers.inverse`).
    rms : float
        RMS marker residual (m) over the used markers.
    status : str
        Ipopt's return status.
    success : bool
        Ipopt's success and a finite ``x``.
    iterations : int
        Ipopt iterations.
    markers_model : ndarray, shape (K, 3)
        The model's markers (m), shifted by the estimated marker offset (if estimated): what
        the measured markers are compared with.
    params : ndarray
        The NLP parameter vector it solved.
    layout : MarkerLayout
        The markers' places on the mesh.
    mask : ndarray, shape (K,)
        1 for the markers used, 0 for missing ones.
    """

    loads: GaussianLoads
    x: np.ndarray
    objective: float
    rms: float
    status: str
    success: bool
    iterations: int
    markers_model: np.ndarray
    params: np.ndarray
    layout: MarkerLayout
    mask: np.ndarray


class _Variables(NamedTuple):
    """The decision variables (SX): collocation unknowns ``w``, interval-end positions ``P``
    (3, n_int) in units of ``Ls``, the marker offset ``dv`` (mm, when estimated), the load
    blocks and ``x = (w, P, [dv], theta)``."""

    w: Any
    P: Any
    dv: Any  # delta / OFFSET_REF (3,), or None when not estimated
    ax: Any
    ay: Any
    mub: Any  # mu / S
    cv: Any  # c / C_REF, or None when fixed
    theta: Any
    x: Any


class _Parameters(NamedTuple):
    """The NLP parameters (SX) and their vector ``p`` (blocks as ``_P_BLOCKS``, sizes)."""

    alpha: Any
    beta: Any
    seg_len: Any
    c_fixed: Any
    tipF: Any
    tipM: Any
    offset: Any  # (3, n_int) a reference point per interval (m): the mean of its markers
    rfac: Any  # (d + 1, (d + 1) n_int): per interval R of the QR of its markers' weights
    zmat: Any  # (d + 1, 3 n_int): per interval Q^T (y - offset) of its markers
    ysq: Any  # the part of the markers no point positions can reach (m^2)
    theta0: Any
    prec0: Any
    lam: Any
    rho: Any  # (sigma / SIGMA_REF)^2
    p: Any
    sizes: list[int]


def _interval_ends(lay: CollocationLayout) -> np.ndarray:
    """The point index of every interval's end; checks the Radau mesh (shared end points)."""
    ends = [int(pts[-1]) for pts in lay.interval_points]
    starts_ = [int(pts[0]) for pts in lay.interval_points]
    if starts_[0] != 0 or starts_[1:] != ends[:-1]:
        raise ConfigurationError("the inverse problem needs a Radau mesh (shared end points)")
    return np.array(ends, dtype=int)


def _decision_variables(lay: CollocationLayout, n: int, options: InverseOptions) -> _Variables:
    """``x = (w, P, [dv], theta)``: positions (units of Ls) are unknowns at the interval ends only; the
    stage positions inside an interval are explicit quadrature expressions of its start and its
    tangents, which keeps the KKT system smaller with the same (local) sparsity."""
    w = ca.SX.sym("w", lay.nw)
    P = ca.SX.sym("P", 3, lay.n_int)
    ax = ca.SX.sym("ax", n)
    ay = ca.SX.sym("ay", n) if options.directions == "d1d2" else ca.SX.zeros(n)
    mub = ca.SX.sym("mub", n)
    cv = ca.SX.sym("c_scaled", n) if options.estimate_c else None  # c / C_REF
    theta_parts = [ax] + ([ay] if options.directions == "d1d2" else []) + [mub]
    if cv is not None:
        theta_parts.append(cv)
    theta = ca.vertcat(*theta_parts)
    dv = ca.SX.sym("offset_mm", 3) if options.estimate_offset else None
    x = ca.vertcat(w, ca.reshape(P, -1, 1), *([dv] if dv is not None else []), theta)
    return _Variables(w, P, dv, ax, ay, mub, cv, theta, x)


def _nlp_parameters(lay: CollocationLayout, n: int, n_theta: int) -> _Parameters:
    """The parameters of the built NLP: ``q``, segment lengths, fixed ``c``, tip load, the
    markers' sufficient statistics per interval, prior, Tikhonov weight and noise level."""
    m = lay.n_tubes
    d1 = lay.degree + 1
    ni = lay.n_int
    alpha = ca.SX.sym("alpha", m)
    beta = ca.SX.sym("beta", m)
    seg_len = ca.SX.sym("seg_len", lay.n_seg)
    c_fixed = ca.SX.sym("cfix", n)
    tipF = ca.SX.sym("tipF", 3)
    tipM = ca.SX.sym("tipM", 3)
    offset = ca.SX.sym("offset", 3, ni)
    rfac = ca.SX.sym("rfac", d1, d1 * ni)
    zmat = ca.SX.sym("zmat", d1, 3 * ni)
    ysq = ca.SX.sym("ysq")
    theta0 = ca.SX.sym("theta0", n_theta)
    prec0 = ca.SX.sym("prec0", n_theta, n_theta)
    lam = ca.SX.sym("lam")
    rho = ca.SX.sym("rho")  # (sigma / SIGMA_REF)^2
    p = ca.vertcat(
        alpha, beta, seg_len, c_fixed, tipF, tipM, ca.reshape(offset, -1, 1),
        ca.reshape(rfac, -1, 1), ca.reshape(zmat, -1, 1), ysq, theta0,
        ca.reshape(prec0, -1, 1), lam, rho,
    )  # fmt: skip
    sizes = [m, m, lay.n_seg, n, 3, 3, 3 * ni, d1 * d1 * ni, 3 * d1 * ni, 1, n_theta,
             n_theta**2, 1, 1]  # fmt: skip
    return _Parameters(alpha, beta, seg_len, c_fixed, tipF, tipM, offset, rfac, zmat, ysq,
                       theta0, prec0, lam, rho, p, sizes)  # fmt: skip


def _collocation_residual(model: CollocationModel, v: _Variables, prm: _Parameters, mu: Any) -> Any:
    """The forward model's residual ``g(w, params)`` with the loads taken from ``theta``
    (``mu``: the centres in m)."""
    eqs = model.equations
    pl = eqs.param_layout
    g_fn = ca.Function("g", [eqs.w, eqs.params], [eqs.g])
    c_used = C_REF * v.cv if v.cv is not None else prm.c_fixed
    colloc_params = ca.SX.zeros(pl.size)
    colloc_params[pl.alpha] = prm.alpha
    colloc_params[pl.beta] = prm.beta
    colloc_params[pl.seg_len] = prm.seg_len
    if model.n_loads:
        colloc_params[pl.ax] = v.ax
        colloc_params[pl.ay] = v.ay
        colloc_params[pl.mu] = mu
        colloc_params[pl.c] = c_used
    if pl.tip_force is not None and pl.tip_moment is not None:  # a model with a tip load
        colloc_params[pl.tip_force] = prm.tipF
        colloc_params[pl.tip_moment] = prm.tipM
    return g_fn(v.w, colloc_params)


def _position_quadrature(
    lay: CollocationLayout, v: _Variables, prm: _Parameters, Ls: float
) -> tuple[dict[int, Any], list[Any]]:
    """The position of every point (units of Ls) as an expression, and the constraints tying
    each interval's end to its quadrature (Radau: the last stage is the interval end)."""
    w, P = v.w, v.P
    d = lay.degree
    quat_idx = lay.state_index[:, lay.slices["quat"]]

    def tangent(j: int) -> Any:
        if j == 0:
            return ca.DM([0.0, 0.0, 1.0])
        qw, qx, qy, qz = (w[int(k)] for k in quat_idx[j])
        nn = qw * qw + qx * qx + qy * qy + qz * qz
        return (
            ca.vertcat(
                2 * (qx * qz + qw * qy),
                2 * (qy * qz - qw * qx),
                qw * qw - qx * qx - qy * qy + qz * qz,
            )
            / nn
        )

    A_quad = lay.quadrature
    h_int = [prm.seg_len[int(i)] / int(lay.seg_intervals[int(i)]) / Ls
             for i in lay.interval_segment]  # fmt: skip
    pos_of: dict[int, Any] = {0: ca.DM.zeros(3)}
    g_pos = []
    for k in range(lay.n_int):
        pts = lay.interval_points[k]
        tangents = [tangent(int(j)) for j in pts[1:]]
        start_pos = pos_of[int(pts[0])]
        for jj in range(d):
            quad = start_pos + h_int[k] * sum(A_quad[jj, r] * tangents[r] for r in range(d))
            if jj < d - 1:
                pos_of[int(pts[jj + 1])] = quad
            else:
                pos_of[int(pts[d])] = P[:, k]
                g_pos.append(P[:, k] - quad)
    return pos_of, g_pos


def _stage_positions(lay: CollocationLayout, pos_of: dict[int, Any], Ls: float) -> Any:
    """The positions (m) of every interval's points, ``(3, (d + 1) n_int)``, interval by
    interval (a marker is a Lagrange combination of its interval's ``d + 1`` columns)."""
    cols = [pos_of[int(j)] * Ls for pts in lay.interval_points for j in pts]
    return ca.horzcat(*cols)


def _theta_si(v: _Variables, mu: Any, options: InverseOptions) -> Any:
    """The SI load parameters ``(ax, [ay], mu, [c])`` (``mu``: the centres in m)."""
    return ca.vertcat(*([v.ax] + ([v.ay] if options.directions == "d1d2" else []) + [mu]
                        + ([C_REF * v.cv] if v.cv is not None else [])))  # fmt: skip


def _objective(lay: CollocationLayout, v: _Variables, prm: _Parameters, stage: Any,
               theta_si: Any) -> Any:  # fmt: skip
    """The objective of every marker layout: the misfit from each interval's markers, folded
    into at most ``d + 1`` residuals, plus the Tikhonov and prior terms.

    An interval's markers ``y_k = sum_r w_rk p_r`` (``p_r`` its points, ``sum_r w_rk = 1``)
    have the misfit ``|A (P - o)^T - Y|^2`` (rows ``sqrt(m_k) w_k^T`` and ``sqrt(m_k) (y_k -
    o)^T``, ``o`` the markers' mean). With ``A = Q R`` (QR, ``R`` at most ``(d + 1) x (d + 1)``)
    that is ``|R (P - o)^T - Q^T Y|^2 + |(I - Q Q^T) Y|^2``: ``d + 1`` residuals of the points
    whatever the number of markers (``R`` and ``Q^T Y`` are parameters, the last term a
    constant), so one NLP serves every layout, and each residual is formed directly, as small
    as the misfit (no large terms cancelling).

    An estimated marker offset ``delta`` (``InverseOptions.marker_offset``: the markers are
    ``y_k = sum_r w_rk p_r + delta``) shifts every point by ``delta`` (the weights sum to 1).

    The objective is multiplied by ``rho = (sigma / SIGMA_REF)^2``: the misfit is always scaled
    by ``SIGMA_REF``, so Ipopt sees the same numbers whatever the noise level, and the noise
    level is a parameter, not part of the built NLP.
    """
    d1 = lay.degree + 1
    misfit = prm.ysq
    for iv in range(lay.n_int):
        ref = prm.offset[:, iv] if v.dv is None else prm.offset[:, iv] - OFFSET_REF * v.dv
        Pr = stage[:, iv * d1 : (iv + 1) * d1] - ca.repmat(ref, 1, d1)  # (3, d+1)
        R = prm.rfac[:, iv * d1 : (iv + 1) * d1]
        Z = prm.zmat[:, 3 * iv : 3 * (iv + 1)]  # (d+1, 3)
        misfit += ca.sumsqr(R @ Pr.T - Z)
    amps = ca.sumsqr(v.ax) + ca.sumsqr(v.ay)
    dtheta = theta_si - prm.theta0
    prior = ca.dot(dtheta, prm.prec0 @ dtheta)
    return 0.5 * misfit / SIGMA_REF**2 + 0.5 * prm.rho * (prm.lam * amps + prior)


def _ipopt_options(
    options: InverseOptions, x: Any, p: Any, f: Any, g: Any
) -> tuple[dict[str, Any], dict[str, Any]]:
    """nlpsol options of the cold-start and the warm-start Ipopt instances.

    Warm starts (a guess close to the answer) use a monotone barrier from ``mu = 1e-4``, which
    keeps Ipopt near the guess instead of pushing it to the central path; cold starts keep
    ``"adaptive"``. See docs/benchmarks.md, "Design notes: solvers" for the measurements.
    """
    ipopt_opts = {
        "print_level": 0,
        "sb": "yes",
        "tol": options.ipopt_tol,
        "constr_viol_tol": options.constr_viol_tol,
        "max_iter": options.max_iter,
        "max_wall_time": options.max_time_s,
        "mu_strategy": "adaptive",
        "mumps_pivtol": 0.0,
        "linear_solver": "mumps",
        # the NLP is dimensionless already (states in Ls, K units; residuals / sigma): no
        # gradient-based rescaling by Ipopt
        "nlp_scaling_method": "none",
        # nor MUMPS' own row/column scaling of this scaled KKT system
        "mumps_scaling": 0,
        "mumps_permuting_scaling": 0,
        # QAMD ordering, not MUMPS' automatic choice: the same solutions (objectives within 1e-9),
        # 10-15 % faster for N >= 2 on these banded KKT systems (docs/benchmarks.md)
        "mumps_pivot_order": 6,
        # no residual check / refinement of every KKT solve (the line search still guards
        # the step)
        "fast_step_computation": "yes",
        "min_refinement_steps": 0,
    }
    nlp_opts: dict[str, Any] = {"ipopt": ipopt_opts, "print_time": False}
    if options.hessian == "gauss-newton":
        # the objective's Hessian only (PSD): exact at a zero-residual fit, where the
        # constraint multipliers vanish; avoids Ipopt's inertia corrections
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", g.numel())
        H = lam_f * ca.hessian(f, x)[0]
        nlp_opts["hess_lag"] = ca.Function(
            "nlp_hess_l", [x, p, lam_f, lam_g], [ca.triu(H)],
            ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"],
        )  # fmt: skip
    warm_ipopt = dict(ipopt_opts, mu_strategy="monotone", mu_init=1e-4)
    return nlp_opts, dict(nlp_opts, ipopt=warm_ipopt)


def _laplace_function(g: Any, v: _Variables, prm: _Parameters, stage: Any,
                      theta_si: Any, widths: bool = False) -> Any:  # fmt: skip
    """``(x, p) -> (dP / d theta, d theta_si / d theta, d(w, P) / d theta)``: the Jacobian of
    every interval point's position (m, the columns of :func:`_stage_positions` stacked) with
    respect to ``theta``, the states following through the model, and that of the states
    themselves (the frames' sensitivity, :meth:`InverseProblem.frame_sensitivity`). With
    ``widths`` and the contact widths fixed (not estimated), ``theta`` is followed by the ``n``
    widths ``c`` (1/m^2, parameters of the NLP): the columns the band's marginal over an
    unknown width needs (:attr:`InverseProblem.n_width`).

    The states (w, P) are implicit functions of theta, so ``dP/dtheta = P_t - P_x G_x^-1
    G_t``; the sparse solve runs inside CasADi (QR with the symbolic analysis done here, once).
    A marker's row is the Lagrange combination of its interval's points (:meth:`InverseProblem.
    residual_jacobian`).
    """
    xs = ca.vertcat(v.w, ca.reshape(v.P, -1, 1))
    pos = ca.reshape(stage, -1, 1)
    # the fixed contact widths (c, SI) as columns after theta's: the band's nuisance
    # parameters (InverseProblem.n_width); none when c is estimated (then inside theta)
    widths = widths and v.cv is None
    cols = ca.vertcat(v.theta, prm.c_fixed) if widths else v.theta
    scale = ca.diag(ca.jacobian(theta_si, v.theta))
    if widths:
        scale = ca.vertcat(scale, ca.SX.ones(prm.c_fixed.numel()))
    sens = ca.Function(
        "sens",
        [v.x, prm.p],
        [ca.jacobian(g, xs), ca.jacobian(g, cols), ca.jacobian(pos, xs),
         ca.jacobian(pos, cols), scale],
    )  # fmt: skip
    x_mx, p_mx = ca.MX.sym("x", v.x.sparsity()), ca.MX.sym("p", prm.p.sparsity())
    Gx, Gt, Rx, Rt, Tt = sens(x_mx, p_mx)
    dX = -ca.solve(Gx, ca.densify(Gt), "qr")
    J_mx = Rt + ca.mtimes(Rx, dX)
    return ca.Function("laplace_jacobian", [x_mx, p_mx],
                       [ca.densify(J_mx), ca.densify(Tt), ca.densify(dX)])  # fmt: skip


def _variable_bounds(
    n_x: int, off: int, n: int, options: InverseOptions
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of ``x``: free states, ``|a| <= amplitude_max``, ``mu / S`` in ``mu_bounds``,
    ``c`` in ``c_bounds`` when estimated, every marker-offset component within ``offset_max``
    (``off``: where theta starts; the offset's 3 entries just before it)."""
    lbx = -np.inf * np.ones(n_x)
    ubx = np.inf * np.ones(n_x)
    if options.estimate_offset:
        lbx[off - 3 : off] = -options.offset_max / OFFSET_REF
        ubx[off - 3 : off] = options.offset_max / OFFSET_REF
    a_max = options.amplitude_max
    n_amp = n * (2 if options.directions == "d1d2" else 1)
    lbx[off : off + n_amp] = -a_max
    ubx[off : off + n_amp] = a_max
    lbx[off + n_amp : off + n_amp + n] = options.mu_bounds[0]
    ubx[off + n_amp : off + n_amp + n] = options.mu_bounds[1]
    if options.estimate_c:
        lbx[off + n_amp + n :] = options.c_bounds[0] / C_REF
        ubx[off + n_amp + n :] = options.c_bounds[1] / C_REF
    return lbx, ubx


_DERIVATIVES = (("grad_f", "grad_f"), ("jac_g", "jac_g"), ("hess_lag", "hess_l"))
"""(nlpsol option, ``nlp_<name>`` function) of the derivatives an Ipopt instance evaluates."""


class InverseProblem:
    """One built NLP for a robot, segment topology, mesh, N and options; every marker layout.

    Use :func:`get_problem` (cached) rather than the constructor. Building is one pass through
    named steps: the decision variables, the parameters, the constraints (collocation residual
    and position quadrature), the objective, the Ipopt options, the Laplace Jacobian and the
    bounds; the Ipopt instances themselves are built on first use.
    """

    def __init__(self, model: CollocationModel, options: InverseOptions) -> None:
        t0 = time.perf_counter()
        self.model = model
        self.options = options
        eqs = model.equations
        lay = eqs.layout
        self.n = n = model.n_loads
        self.Ls = Ls = eqs.scales["length"]
        self._end_points = _interval_ends(lay)
        v = _decision_variables(lay, n, options)
        self.n_theta = int(v.theta.numel())
        self.nw, self.nP = lay.nw, 3 * lay.n_int
        prm = _nlp_parameters(lay, n, self.n_theta)
        self._p_sizes = prm.sizes
        mu = v.mub * ca.sum1(prm.seg_len)  # centres (m)
        g_colloc = _collocation_residual(model, v, prm, mu)
        pos_of, g_pos = _position_quadrature(lay, v, prm, Ls)
        g = ca.vertcat(g_colloc, *g_pos)
        stage = _stage_positions(lay, pos_of, Ls)
        theta_si = _theta_si(v, mu, options)
        f = _objective(lay, v, prm, stage, theta_si)
        self._nlp = {"x": v.x, "p": prm.p, "f": f, "g": g}
        self._nlp_opts, self._warm_nlp_opts = _ipopt_options(options, v.x, prm.p, f, g)
        self._solver: Any = None  # both Ipopt instances are built on first use
        self._warm_solver: Any = None
        self._compiled: CompiledLibrary | None = None
        self._compile_requested = False
        self.compiled = False
        """True once the Ipopt instances evaluate the NLP's derivatives compiled
        (:mod:`solvers.compiled`; until then, and without a C compiler, CasADi's virtual
        machine evaluates them, to the same iterates)."""
        self._stage_fn = ca.Function("stage_positions", [v.x, prm.p], [stage])
        self._laplace_fn = _laplace_function(g, v, prm, stage, theta_si)
        # with the widths' columns: built on first use (InverseOptions.band_width_std > 0)
        self._laplace_parts = (g, v, prm, stage, theta_si)
        self._laplace_widths_fn: Any = None
        self._last_sens: tuple[tuple[bytes, bytes, bool], tuple[np.ndarray, ...]] | None = None
        self.n_width = 0 if options.estimate_c else n
        """Columns after theta's in the Laplace Jacobians: the fixed contact widths ``c``
        (``residual_jacobian(..., widths=True)``, ``frame_sensitivity(..., widths=True)``)."""
        self.n_offset = 3 if options.estimate_offset else 0
        self.theta_offset = self.nw + self.nP + self.n_offset
        self.n_free = self.n_theta + self.n_offset
        """Free parameters the markers fit: the load parameters and the marker offset."""
        self.lbx, self.ubx = _variable_bounds(int(v.x.numel()), self.theta_offset, n, options)
        self.n_g = int(g.numel())
        self.build_s = time.perf_counter() - t0
        log.debug("inverse: built NLP (%d variables, %d constraints) in %.2f s", v.x.numel(),
                  self.n_g, self.build_s)  # fmt: skip

    # ------------------------------------------------------------------ packing
    def theta_from_loads(self, loads: GaussianLoads, S: float) -> np.ndarray:
        """Decision-variable block for ``loads`` (``mu`` as a fraction of ``S``)."""
        parts = [np.asarray(loads.ax)]
        if self.options.directions == "d1d2":
            parts.append(np.asarray(loads.ay))
        parts.append(np.asarray(loads.mu) / S)
        if self.options.estimate_c:
            parts.append(np.asarray(loads.c) / C_REF)
        return np.concatenate(parts)

    def loads_from_theta(self, theta: np.ndarray, S: float, c: float) -> GaussianLoads:
        """Loads from the decision-variable block."""
        n = self.n
        k = 0
        ax = theta[k : k + n]
        k += n
        if self.options.directions == "d1d2":
            ay = theta[k : k + n]
            k += n
        else:
            ay = np.zeros(n)
        mu = theta[k : k + n] * S
        k += n
        cc = C_REF * theta[k : k + n] if self.options.estimate_c else np.full(n, c)
        return GaussianLoads(tuple(ax), tuple(ay), tuple(mu), tuple(cc))

    def theta_si_from_loads(self, loads: GaussianLoads) -> np.ndarray:
        """Load parameters in SI in the prior's ordering (ax, [ay], mu, [c])."""
        parts = [np.asarray(loads.ax)]
        if self.options.directions == "d1d2":
            parts.append(np.asarray(loads.ay))
        parts.append(np.asarray(loads.mu))
        if self.options.estimate_c:
            parts.append(np.asarray(loads.c))
        return np.concatenate(parts)

    def pack(
        self,
        colloc_params: np.ndarray,
        markers: np.ndarray,
        mask: np.ndarray,
        layout: MarkerLayout,
        prior: tuple[np.ndarray, np.ndarray] | None,
        c: float,
        tikhonov: float,
        marker_noise: float,
    ) -> np.ndarray:
        """The NLP parameter vector (``markers (K, 3)`` m, NaN-free where ``mask (K,)`` is 1;
        ``marker_noise``: sigma in m). Per interval: the mean of its markers as the reference
        point and the QR factors that fold its markers into ``d + 1`` residuals (an interval with
        at most ``d + 1`` markers keeps them as they are; see :func:`_objective`)."""
        pl = self.model.param_layout
        lay = self.model.layout
        d1 = lay.degree + 1
        tf = colloc_params[pl.tip_force] if self.model.tip_load else np.zeros(3)
        tm = colloc_params[pl.tip_moment] if self.model.tip_load else np.zeros(3)
        if prior is None:
            theta0 = np.zeros(self.n_theta)
            prec0 = np.zeros((self.n_theta, self.n_theta))
        else:
            theta0, prec0 = prior
        y = np.nan_to_num(np.asarray(markers, dtype=float))
        m = np.asarray(mask, dtype=float)
        iv, W = layout.intervals, layout.weights
        offset = np.zeros((3, lay.n_int))
        rfac = np.zeros((d1, d1 * lay.n_int))
        zmat = np.zeros((d1, 3 * lay.n_int))
        ysq = 0.0
        used = np.flatnonzero(m > 0)
        order = used[np.argsort(iv[used], kind="stable")]
        ivs = iv[order]
        cuts = np.flatnonzero(np.diff(ivs)) + 1
        for k in np.split(order, cuts) if order.size else ():
            j = int(iv[k[0]])
            o = y[k].mean(axis=0)
            sq = np.sqrt(m[k])[:, None]
            A, Y = sq * W[:, k].T, sq * (y[k] - o)  # (k, d+1), (k, 3)
            if k.size <= d1:
                # no more residuals than rows: A itself folds them (Q = I, nothing left over)
                R, QY = A, Y
            else:
                Q, R = np.linalg.qr(A)  # reduced: (k, d+1), (d+1, d+1)
                QY = Q.T @ Y
                ysq += float(np.sum((Y - Q @ QY) ** 2))
            offset[:, j] = o
            rfac[: R.shape[0], d1 * j : d1 * (j + 1)] = R
            zmat[: R.shape[0], 3 * j : 3 * (j + 1)] = QY
        parts = [
            colloc_params[pl.alpha], colloc_params[pl.beta], colloc_params[pl.seg_len],
            np.full(self.n, c), tf, tm, offset.reshape(-1, order="F"),
            rfac.reshape(-1, order="F"), zmat.reshape(-1, order="F"), [ysq], theta0,
            prec0.reshape(-1, order="F"), [tikhonov], [(marker_noise / SIGMA_REF) ** 2],
        ]  # fmt: skip
        return np.concatenate([np.asarray(v, dtype=float).ravel() for v in parts])

    def initial_x(self, w: np.ndarray, params_colloc: np.ndarray, theta: np.ndarray,
                  offset: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """Decision vector from collocation unknowns ``w``, a theta block and (when estimated)
        a marker offset ``(3,)`` m (default zero)."""
        sol = CollocationSolution(
            w, params_colloc, self.model.s_points(params_colloc), 0.0, 0, 0, "", 0.0
        )
        P = self.model.point_positions(sol)[self._end_points] / self.Ls  # (n_int, 3)
        dv = np.zeros(self.n_offset)
        if self.n_offset and offset is not None:
            dv = np.asarray(offset, dtype=float).reshape(3) / OFFSET_REF
        return np.concatenate([w, P.T.reshape(-1, order="F"), dv, theta])

    def marker_offset(self, x: np.ndarray) -> np.ndarray | None:
        """The estimated marker offset ``(3,)`` m at the decision vector ``x`` (None when not
        estimated)."""
        if not self.n_offset:
            return None
        return OFFSET_REF * np.asarray(x[self.theta_offset - 3 : self.theta_offset], dtype=float)

    # ------------------------------------------------------------------ solving
    @property
    def solver(self) -> Any:
        """The Ipopt instance for cold starts (adaptive barrier), built once on first use."""
        self._switch_to_compiled()
        if self._solver is None:
            self._solver = self._nlpsol("ctcr_inverse", self._nlp_opts, self._warm_solver)
        return self._solver

    def warm_solver(self) -> Any:
        """The Ipopt instance for warm starts (monotone barrier from mu = 1e-4), built once."""
        self._switch_to_compiled()
        if self._warm_solver is None:
            self._warm_solver = self._nlpsol("ctcr_inverse_warm", self._warm_nlp_opts,
                                             self._solver)  # fmt: skip
        return self._warm_solver

    def _switch_to_compiled(self) -> None:
        """Once the compiled derivatives are there, forget the Ipopt instances built without
        them (rebuilt on their next use with the compiled ones: 0.02 s each)."""
        if not self.compiled and self._compiled is not None and self._compiled.ready():
            self.compiled = True
            self._solver = self._warm_solver = None
            log.debug("inverse: N = %d NLP now uses its compiled derivatives", self.n)

    def _derivatives(self, other: Any) -> dict[str, Any]:
        """nlpsol options giving the derivative functions: the compiled ones once in use, else
        those of the ``other`` Ipopt instance (CasADi derives them once: 0.02 s instead of 0.2 s
        for the second instance), else none (nlpsol derives them)."""
        if self.compiled and self._compiled is not None:
            fns = self._compiled.functions()
            if fns is not None:
                return {key: fns[f"nlp_{fn}"] for key, fn in _DERIVATIVES}
        if other is not None:
            return {key: other.get_function(f"nlp_{fn}") for key, fn in _DERIVATIVES}
        return {}

    def _identity(self) -> str:
        """What determines the NLP's derivative functions, for the compiled library's name
        (:func:`solvers.compiled.compile_functions`): the serialised objective and constraints
        (CasADi derives the rest from them, the same way for a given CasADi version) and a
        Hessian given to nlpsol (Gauss-Newton). About 10 ms, where generating the C source to
        name it would take 0.3 s."""
        nlp = self._nlp
        fg = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
        given = self._nlp_opts.get("hess_lag")
        return fg.serialize() + ("" if given is None else "\0hess_lag\0" + given.serialize())

    def _nlpsol(self, name: str, opts: dict[str, Any], other: Any) -> Any:
        """An Ipopt instance of this NLP (see :meth:`_derivatives`). The first one built asks
        :mod:`solvers.compiled` for its derivatives compiled (ready at once from the disk cache,
        else compiled in the background per the compile mode)."""
        t0 = time.perf_counter()
        solver = ca.nlpsol(name, "ipopt", self._nlp, dict(opts, **self._derivatives(other)))
        # asked once; not at all when compiling is off (the identity alone costs 10 ms)
        if not self._compile_requested and compile_mode() != "off":
            self._compile_requested = True
            self._compiled = compile_functions(
                [solver.get_function(f"nlp_{fn}") for _, fn in _DERIVATIVES],
                f"ctcr_inverse_n{self.n}",
                identity=self._identity(),
            )
            if self._compiled is not None and self._compiled.ready():
                self.compiled = True
                solver = ca.nlpsol(name, "ipopt", self._nlp, dict(opts, **self._derivatives(None)))
        self.build_s += time.perf_counter() - t0
        return solver

    def solve(self, x0: np.ndarray, p: np.ndarray, S: float, c: float, markers: np.ndarray,
              mask: np.ndarray, layout: MarkerLayout, warm: bool = False) -> IpoptResult:  # fmt: skip
        """Run Ipopt from ``x0`` (``warm``: a guess near the answer); always returns (check
        ``success``)."""
        solver = self.warm_solver() if warm else self.solver
        sol = solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        stats = solver.stats()
        x = np.asarray(sol["x"]).ravel()
        theta = x[self.theta_offset :]
        loads = self.loads_from_theta(theta, S, c)
        mk = self.model_markers(x, p, layout)
        used = mask > 0
        rms = (
            float(np.sqrt(np.mean(np.sum((mk[used] - markers[used]) ** 2, axis=1))))
            if used.any()
            else float("nan")
        )
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(x)))
        return IpoptResult(
            loads=loads,
            x=x,
            objective=float(sol["f"]),
            rms=rms,
            status=str(stats.get("return_status", "unknown")),
            success=ok,
            iterations=int(stats.get("iter_count", 0)),
            markers_model=mk,
            params=p,
            layout=layout,
            mask=np.asarray(mask, dtype=float),
        )

    def residual_jacobian(self, x: np.ndarray, p: np.ndarray, layout: MarkerLayout,
                          mask: np.ndarray, widths: bool = False) -> np.ndarray:  # fmt: skip
        """Jacobian of the weighted marker residuals ``sqrt(mask) (y_model - y) / sigma`` (3 K
        rows, marker by marker) with respect to the SI load parameters (ax, [ay], mu, [c]), the
        states following the loads through the model equations (implicit function theorem).
        ``widths``: the fixed contact widths ``c`` (1/m^2) as :attr:`n_width` more columns."""
        dP, dtheta_si, _ = self._sensitivities(x, p, widths)
        dP = dP.reshape(dP.shape[0] // 3, 3, -1)  # (points, 3, n_theta): the (3, cols) stacked
        idx = layout.points(self.model.layout.degree)  # (K, d+1)
        J = np.einsum("rk,krct->kct", layout.weights, dP[idx])  # (K, 3, n_theta)
        sigma = SIGMA_REF * math.sqrt(float(p[-1]))
        J = J * (np.sqrt(np.asarray(mask, dtype=float))[:, None, None] / sigma)
        return J.reshape(3 * len(layout.intervals), -1) / dtheta_si.ravel()[None, :]

    def _sensitivities(self, x: np.ndarray, p: np.ndarray,
                       widths: bool = False) -> tuple[np.ndarray, ...]:  # fmt: skip
        """The Laplace function's outputs at ``(x, p)`` (:func:`_laplace_function`; ``widths``:
        with the fixed widths' columns); the last call's kept, since the covariance and the
        frames' sensitivity of one estimate share them."""
        widths = widths and self.n_width > 0
        key = (np.asarray(x, dtype=float).tobytes(), np.asarray(p, dtype=float).tobytes(),
               widths)  # fmt: skip
        last = self._last_sens  # one read: another thread may replace it meanwhile
        if last is None or last[0] != key:
            fn = self._laplace_fn
            if widths:
                if self._laplace_widths_fn is None:
                    self._laplace_widths_fn = _laplace_function(*self._laplace_parts, widths=True)
                fn = self._laplace_widths_fn
            last = (key, tuple(np.asarray(v) for v in fn(x, p)))
            self._last_sens = last
        return last[1]

    def frame_sensitivity(self, x: np.ndarray, p: np.ndarray,
                          widths: bool = False) -> np.ndarray:  # fmt: skip
        """How every point's frame turns with the SI load parameters at ``x``: ``dphi
        (n_points, 3, n_theta)``, ``dphi[j, :, t]`` the body-frame rotation vector of point
        ``j``'s frame per unit of parameter ``t`` (``R_j (I + [dphi]x)``; zero at the base,
        whose frame is fixed), the states following the loads through the model.
        ``widths``: the fixed contact widths ``c`` as :attr:`n_width` more parameters."""
        _, dtheta_si, dX = self._sensitivities(x, p, widths)
        dX = dX / dtheta_si.ravel()[None, :]  # per SI parameter
        lay = self.model.layout
        idx = lay.state_index[:, lay.slices["quat"]]  # (n_points, 4), -1 where fixed
        free = np.all(idx >= 0, axis=1)
        dphi = np.zeros((idx.shape[0], 3, dX.shape[1]))
        q = x[idx[free]]  # (n_free, 4)
        dq = dX[idx[free]]  # (n_free, 4, n_theta)
        qn = np.linalg.norm(q, axis=1)
        w, v = q[:, 0] / qn, q[:, 1:] / qn[:, None]
        dw, dv = dq[:, 0, :] / qn[:, None], dq[:, 1:, :] / qn[:, None, None]
        # 2 vec(conj(q) (x) dq) for the unit q: R(q + dq) = R(q) (I + [dphi]x)
        dphi[free] = 2.0 * (w[:, None, None] * dv - v[:, :, None] * dw[:, None, :]
                            - np.cross(v[:, :, None], dv, axis=1))  # fmt: skip
        return dphi

    def model_markers(self, x: np.ndarray, p: np.ndarray, layout: MarkerLayout) -> np.ndarray:
        """The model's markers (m), shape (K, 3), at the decision vector ``x``, shifted by the
        estimated marker offset (if estimated)."""
        stage = np.asarray(self._stage_fn(x, p))  # (3, (d+1) n_int)
        idx = layout.points(self.model.layout.degree)  # (K, d+1)
        mk = np.einsum("rk,ckr->kc", layout.weights, stage[:, idx])
        delta = self.marker_offset(x)
        return mk if delta is None else mk + delta[None, :]

    def profile_offset(self, M: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Weighted marker residuals or their Jacobian ``M (3 K, ...)`` (marker by marker) with
        the marker offset profiled out, when it is estimated: the part no offset explains
        (per coordinate, the mean over the used markers subtracted from the used rows). The
        Gauss-Newton covariance of the loads from the profiled Jacobian is the load block of
        the joint one (the Schur complement); without an estimated offset ``M`` itself.

        The offset's Jacobian is ``u_k I_3 / sigma`` per marker (``u = sqrt(mask)``), so the
        projection removes ``u (u^T M_c) / (u^T u)`` from each coordinate ``c``."""
        return remove_common_shift(M, mask) if self.n_offset else M

    def param_block(self, p: np.ndarray, name: str) -> np.ndarray:
        """The block ``name`` of the NLP parameter vector ``p`` (see :meth:`pack`), flat: one of
        ``alpha, beta, seg_len, c_fixed, tip_force, tip_moment, offset, rfac, zmat, ysq,
        theta0, prec0, tikhonov, rho``."""
        k = _P_BLOCKS.index(name)
        sizes = np.cumsum([0] + self._p_sizes)
        return p[sizes[k] : sizes[k + 1]]


def remove_common_shift(M: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``M (3 K, ...)`` (marker by marker, rows weighted by ``sqrt(mask)``) without the part a
    common shift of every marker explains: per coordinate ``c``, ``u (u^T M_c) / (u^T u)``
    removed, ``u = sqrt(mask)`` (the mean over the used markers, for a 0/1 mask)."""
    u = np.sqrt(np.asarray(mask, dtype=float))
    out = np.array(M, dtype=float, copy=True).reshape((u.size, 3) + M.shape[1:])
    uu = float(u @ u)
    if uu > 0:
        coef = np.tensordot(u, out, axes=(0, 0)) / uu  # (3, ...)
        out -= u.reshape((-1,) + (1,) * (out.ndim - 1)) * coef[None]
    return out.reshape(M.shape)


PROBLEM_CACHE: LRUCache[InverseProblem] = LRUCache(PROBLEM_CACHE_SIZE, "inverse NLPs")
"""Built NLPs by (model key, ``InverseOptions.build_key``), least recently used evicted
first."""


def marker_layout(
    model: CollocationModel, params: np.ndarray, s_markers: np.ndarray
) -> MarkerLayout:
    """Where markers at arc lengths ``s_markers (K,)`` (m) sit on ``model``'s mesh at the
    collocation parameters ``params`` (the segment lengths of q)."""
    lay = model.layout
    seg_len = params[model.param_layout.seg_len]
    h = lay.interval_lengths(seg_len)
    bounds = np.concatenate([[0.0], np.cumsum(h)])
    k = np.clip(np.searchsorted(bounds, s_markers, side="right") - 1, 0, lay.n_int - 1)
    xloc = np.clip((s_markers - bounds[k]) / h[k], 0.0, 1.0)
    return MarkerLayout(k.astype(int), lagrange_weights(lay.tau, xloc).T)


_LAST_PROBLEM: list[Any] = [None]
"""The last :func:`get_problem` call: ``(key, (problem, layout, params))`` (the hybrid asks
twice per estimate with the same arguments: the prior's linearisation and the fit)."""


def get_problem(
    robot: Robot, q: Configuration, n_loads: int, s_markers: np.ndarray, options: InverseOptions
) -> tuple[InverseProblem, MarkerLayout, np.ndarray]:
    """The cached NLP for ``q``'s topology; also the markers' layout on its mesh and the
    collocation parameter vector of ``q`` (zero loads; a copy the caller may change)."""
    s_arr = np.asarray(s_markers, dtype=float)
    key = (robot.hash, q.alpha, q.beta, n_loads, s_arr.tobytes(), options)
    last = _LAST_PROBLEM[0]  # one read: another thread may replace it meanwhile
    # the NLP must still be the cached one (clear_caches, an eviction: built again)
    if last is not None and last[0] == key and last[1][0] is PROBLEM_CACHE.get(last[2]):
        prob, layout, params = last[1]
        return prob, layout, params.copy()
    prob, layout, params = _get_problem(robot, q, n_loads, s_arr, options)
    _LAST_PROBLEM[0] = (key, (prob, layout, params.copy()), (prob.model.key, options.build_key))
    return prob, layout, params


def _get_problem(
    robot: Robot, q: Configuration, n_loads: int, s_markers: np.ndarray, options: InverseOptions
) -> tuple[InverseProblem, MarkerLayout, np.ndarray]:
    model = get_model(robot, q, n_loads, options.collocation, tip_load=True)
    zero = GaussianLoads((0.0,) * n_loads, (0.0,) * n_loads, (0.5 * robot.length(q),) * n_loads,
                         (options.c,) * n_loads)  # fmt: skip
    params = model.pack_params(q, zero)
    layout = marker_layout(model, params, np.asarray(s_markers, dtype=float))
    key = (model.key, options.build_key)
    prob = PROBLEM_CACHE.get(key)
    if prob is None:
        prob = InverseProblem(model, options)
        PROBLEM_CACHE.put(key, prob)
    return prob, layout, params

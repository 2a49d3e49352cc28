"""The inverse problem's NLP (:class:`InverseProblem`): decision variables, parameters,
constraints (the collocation equations and the position quadrature), objective, Ipopt options,
bounds and the Jacobian behind the Laplace covariance; cached per model, marker layout and
options (:func:`get_problem`, :data:`PROBLEM_CACHE`).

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

from ..collocation import (
    CollocationLayout,
    CollocationModel,
    CollocationSolution,
    get_model,
    lagrange_weights,
)
from .options import SIGMA_REF, InverseOptions

__all__ = ["PROBLEM_CACHE", "PROBLEM_CACHE_SIZE", "InverseProblem", "IpoptResult", "get_problem"]

log = logging.getLogger(__name__)

PROBLEM_CACHE_SIZE = 128
"""Most NLPs kept; one per topology, mesh, N and marker-interval assignment in use (the
objective's functions, up to two Ipopt instances and the Laplace Jacobian; the constraints are
the model's, in :data:`SHARED_CACHE`): lower ``PROBLEM_CACHE.maxsize`` to trade memory for
rebuilds (0.03-0.06 s each on the paper robot). 128 holds every NLP that 300 samples of one N
of the robot's whole workspace need (about 95)."""

C_REF = 1000.0
"""1/m^2: an estimated ``c`` is the decision variable ``c / C_REF`` (of order 1 like the
amplitudes and ``mu / S``; in 1/m^2 its gradient is a thousand times smaller than theirs and
Ipopt stopped short of it)."""

SHARED_CACHE_SIZE = 32
"""Most models whose constraints and derivatives (:class:`_SharedParts`) are kept for the NLPs
of their marker-interval assignments; a few MB each."""

SHARED_CACHE: LRUCache[Any] = LRUCache(SHARED_CACHE_SIZE, "inverse NLP constraints")
"""The shared constraint parts by (model key, marker count, directions, estimate_c)."""

# the blocks of the NLP parameter vector, in order (see InverseProblem.pack)
_P_BLOCKS = ("alpha", "beta", "seg_len", "c_fixed", "tip_force", "tip_moment", "markers", "mask",
             "weights", "theta0", "prec0", "tikhonov", "rho")  # fmt: skip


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
        The model's markers (m).
    params : ndarray
        The NLP parameter vector it solved.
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


class _Variables(NamedTuple):
    """The decision variables (SX): collocation unknowns ``w``, interval-end positions ``P``
    (3, n_int) in units of ``Ls``, the load blocks and ``x = (w, P, theta)``."""

    w: Any
    P: Any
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
    Y: Any  # (3, K) markers (m)
    mask: Any  # (K,)
    Wm: Any  # (d + 1, K) Lagrange weights of each marker in its interval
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
    """``x = (w, P, theta)``: positions (units of Ls) are unknowns at the interval ends only; the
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
    x = ca.vertcat(w, ca.reshape(P, -1, 1), theta)
    return _Variables(w, P, ax, ay, mub, cv, theta, x)


def _nlp_parameters(lay: CollocationLayout, n: int, K: int, n_theta: int) -> _Parameters:
    """The parameters of the built NLP: ``q``, segment lengths, fixed ``c``, tip load, markers,
    mask, Lagrange weights, prior, Tikhonov weight and noise level."""
    m = lay.n_tubes
    d = lay.degree
    alpha = ca.SX.sym("alpha", m)
    beta = ca.SX.sym("beta", m)
    seg_len = ca.SX.sym("seg_len", lay.n_seg)
    c_fixed = ca.SX.sym("cfix", n)
    tipF = ca.SX.sym("tipF", 3)
    tipM = ca.SX.sym("tipM", 3)
    Y = ca.SX.sym("Y", 3, K)  # markers (m)
    mask = ca.SX.sym("mask", K)
    Wm = ca.SX.sym("Wm", d + 1, K)  # Lagrange weights of each marker in its interval
    theta0 = ca.SX.sym("theta0", n_theta)
    prec0 = ca.SX.sym("prec0", n_theta, n_theta)
    lam = ca.SX.sym("lam")
    rho = ca.SX.sym("rho")  # (sigma / SIGMA_REF)^2
    p = ca.vertcat(
        alpha, beta, seg_len, c_fixed, tipF, tipM, ca.reshape(Y, -1, 1), mask,
        ca.reshape(Wm, -1, 1), theta0, ca.reshape(prec0, -1, 1), lam, rho,
    )  # fmt: skip
    sizes = [m, m, lay.n_seg, n, 3, 3, 3 * K, K, (d + 1) * K, n_theta, n_theta**2, 1, 1]
    return _Parameters(alpha, beta, seg_len, c_fixed, tipF, tipM, Y, mask, Wm, theta0, prec0,
                       lam, rho, p, sizes)  # fmt: skip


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


def _marker_position(lay: CollocationLayout, iv: int, weights: Any, pos_of: dict[int, Any],
                     Ls: float) -> Any:  # fmt: skip
    """The position (m) of a marker in interval ``iv`` with Lagrange weights ``weights (d+1)``
    on the interval's points (the points' positions ``pos_of`` in units of ``Ls``)."""
    pts = lay.interval_points[iv]
    return sum(weights[r] * pos_of[int(pts[r])] for r in range(lay.degree + 1)) * Ls


def _theta_si(v: _Variables, mu: Any, options: InverseOptions) -> Any:
    """The SI load parameters ``(ax, [ay], mu, [c])`` (``mu``: the centres in m)."""
    return ca.vertcat(*([v.ax] + ([v.ay] if options.directions == "d1d2" else []) + [mu]
                        + ([C_REF * v.cv] if v.cv is not None else [])))  # fmt: skip


def _term(name: str, inputs: list[Any], value: Any, x: Any) -> Any:
    """``inputs -> (value, gradient in x, upper triangle of the Hessian in x)``."""
    hess, grad = ca.hessian(value, x)
    return ca.Function(name, inputs, [value, grad, ca.triu(hess)])


def _ipopt_options(
    options: InverseOptions, derivatives: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """nlpsol options of the cold-start and the warm-start Ipopt instances, both given the
    derivative functions ``derivatives`` (``grad_f``, ``jac_g``, ``hess_lag``: see
    :func:`_derivatives`) rather than deriving their own.

    Warm starts (a guess close to the answer) use a monotone barrier from ``mu = 1e-4``, which
    keeps Ipopt near the guess instead of pushing it to the central path; cold starts keep
    ``"adaptive"``. See docs/benchmarks.md, "Design notes: solvers" for the measurements.
    """
    ipopt_opts = {
        "print_level": 0,
        "sb": "yes",
        "tol": options.ipopt_tol,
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
        # no residual check / refinement of every KKT solve (the line search still guards
        # the step)
        "fast_step_computation": "yes",
        "min_refinement_steps": 0,
    }
    nlp_opts: dict[str, Any] = {"ipopt": ipopt_opts, "print_time": False, **derivatives}
    warm_ipopt = dict(ipopt_opts, mu_strategy="monotone", mu_init=1e-4)
    return nlp_opts, dict(nlp_opts, ipopt=warm_ipopt)


def _laplace_function(shared: _SharedParts, v: _Variables, prm: _Parameters,
                      marker_pos: list[Any], theta_si: Any) -> Any:  # fmt: skip
    """``(x, p) -> (J, d theta_si / d theta)``: the Jacobian of the weighted marker residuals
    (per ``SIGMA_REF``) with respect to ``theta``, the states following through the model.

    The states (w, P) are implicit functions of theta, so ``J = R_t - R_x G_x^-1 G_t``; the
    sparse solve ``G_x^-1 G_t`` is the model's (:attr:`_SharedParts.states_in_theta`, its QR
    analysis done once per model), the marker rows ``R`` this assignment's.
    """
    sigma = SIGMA_REF
    xs = ca.vertcat(v.w, ca.reshape(v.P, -1, 1))
    res_markers = ca.vertcat(*[ca.sqrt(prm.mask[k]) * (marker_pos[k] - prm.Y[:, k]) / sigma
                               for k in range(len(marker_pos))])  # fmt: skip
    sens = ca.Function(
        "sens_markers",
        [v.x, prm.p],
        [ca.jacobian(res_markers, xs), ca.jacobian(res_markers, v.theta),
         ca.diag(ca.jacobian(theta_si, v.theta))],
    )  # fmt: skip
    x_mx, p_mx = ca.MX.sym("x", v.x.sparsity()), ca.MX.sym("p", prm.p.sparsity())
    Rx, Rt, Tt = sens(x_mx, p_mx)
    J_mx = Rt - ca.mtimes(Rx, shared.states_in_theta(x_mx, p_mx))
    return ca.Function("laplace_jacobian", [x_mx, p_mx], [ca.densify(J_mx), ca.densify(Tt)])


@dataclass
class _SharedParts:
    """What every marker-interval assignment of one model, marker count and load layout
    shares (:func:`_shared_parts`): the symbols, the constraints and their derivatives.

    The constraints (collocation residual, position quadrature) do not depend on which interval
    each marker lies in; only the objective does. Deriving them once per model leaves a new
    assignment its misfit terms (per-interval functions of the model, inlined) and the
    ``nlpsol`` set-ups given every derivative (0.03-0.06 s on the paper robot instead of
    0.25-0.45 s).
    """

    v: _Variables
    prm: _Parameters
    mu: Any  # the centres (m)
    theta_si: Any
    pos_of: dict[int, Any]
    g: Any
    g_fn: Any  # (x, p) -> g
    jac_g: Any  # (x, p) -> (g, jac_g_x)
    hess_g: Any  # (x, p, lam_g) -> triu(hess(lam_g . g)), built on first use
    states_in_theta: Any  # (x, p) -> G_x^-1 G_t (MX)
    regulariser: Any  # (x, p) -> the Tikhonov and prior terms, their gradient and Hessian
    marker_terms: dict[int, Any]  # interval -> (x, p, weights, y, mask) -> term, derivatives

    def marker_term(self, lay: CollocationLayout, iv: int, Ls: float) -> Any:
        """``(x, p, weights (d+1), y (3), mask) -> (value, gradient, triu Hessian)`` of one
        marker's misfit ``mask |p - y|^2 / (2 SIGMA_REF^2)`` in interval ``iv``, built once."""
        term = self.marker_terms.get(iv)
        if term is None:
            weights = ca.SX.sym("weights", lay.degree + 1)
            y, mask = ca.SX.sym("y", 3), ca.SX.sym("mask")
            pk = _marker_position(lay, iv, weights, self.pos_of, Ls)
            value = 0.5 * mask * ca.sumsqr((pk - y) / SIGMA_REF)
            term = _term(f"marker_in_{iv}", [self.v.x, self.prm.p, weights, y, mask], value,
                         self.v.x)  # fmt: skip
            self.marker_terms[iv] = term
        return term


def _shared_parts(model: CollocationModel, K: int, options: InverseOptions) -> _SharedParts:
    """The cached :class:`_SharedParts` of ``model`` with ``K`` markers and ``options``' load
    layout (:data:`SHARED_CACHE`)."""
    key = (model.key, K, options.directions, options.estimate_c)
    shared = SHARED_CACHE.get(key)
    if shared is None:
        t0 = time.perf_counter()
        lay = model.equations.layout
        v = _decision_variables(lay, model.n_loads, options)
        prm = _nlp_parameters(lay, model.n_loads, K, int(v.theta.numel()))
        mu = v.mub * ca.sum1(prm.seg_len)
        g_colloc = _collocation_residual(model, v, prm, mu)
        pos_of, g_pos = _position_quadrature(lay, v, prm, model.equations.scales["length"])
        g = ca.vertcat(g_colloc, *g_pos)
        g_fn = ca.Function("g", [v.x, prm.p], [g])
        theta_si = _theta_si(v, mu, options)
        # the Tikhonov penalty and the prior, times rho = (sigma / SIGMA_REF)^2 like the misfit's
        # 1 / SIGMA_REF^2: Ipopt sees the same numbers whatever the noise level
        dtheta = theta_si - prm.theta0
        reg = 0.5 * prm.rho * (prm.lam * (ca.sumsqr(v.ax) + ca.sumsqr(v.ay))
                               + ca.dot(dtheta, prm.prec0 @ dtheta))  # fmt: skip
        regulariser = _term("regulariser", [v.x, prm.p], reg, v.x)
        jac_g = ca.Function("nlp_jac_g", [v.x, prm.p], [g, ca.jacobian(g, v.x)], ["x", "p"],
                            ["g", "jac_g_x"])  # fmt: skip
        xs = ca.vertcat(v.w, ca.reshape(v.P, -1, 1))
        sens = ca.Function("sens_g", [v.x, prm.p], [ca.jacobian(g, xs), ca.jacobian(g, v.theta)])
        x_mx, p_mx = ca.MX.sym("x", v.x.sparsity()), ca.MX.sym("p", prm.p.sparsity())
        Gx, Gt = sens(x_mx, p_mx)
        states_in_theta = ca.Function(
            "states_in_theta", [x_mx, p_mx], [ca.solve(Gx, ca.densify(Gt), "qr")]
        )
        shared = _SharedParts(v, prm, mu, theta_si, pos_of, g, g_fn, jac_g, None,
                              states_in_theta, regulariser, {})  # fmt: skip
        SHARED_CACHE.put(key, shared)
        log.debug("inverse: derived the constraints of model %s (%d markers) in %.2f s",
                  model.key, K, time.perf_counter() - t0)  # fmt: skip
    return shared


def _hess_g(shared: _SharedParts) -> Any:
    """``(x, p, lam_g) -> triu(hess(lam_g . g))`` of the shared constraints, built once."""
    if shared.hess_g is None:
        x, p, g = shared.v.x, shared.prm.p, shared.g
        lam_g = ca.SX.sym("lam_g", g.numel())
        H = ca.triu(ca.hessian(ca.dot(lam_g, g), x)[0])
        shared.hess_g = ca.Function("hess_g", [x, p, lam_g], [H])
    return shared.hess_g


def _objective(shared: _SharedParts, lay: CollocationLayout, marker_intervals: tuple[int, ...],
               Ls: float, options: InverseOptions) -> tuple[Any, dict[str, Any]]:  # fmt: skip
    """The NLP oracle ``(x, p) -> (f, g)`` of one marker-interval assignment and the nlpsol
    derivative options (``grad_f``, ``jac_g``, ``hess_lag``), all assembled (MX) from the
    model's shared functions: the constraints, the regulariser, one misfit term per marker.

    ``f = sum_k mask_k |p_k - y_k|^2 / (2 SIGMA_REF^2) + rho / 2 (lambda |a|^2 + (theta -
    theta_0)^T P_0 (theta - theta_0))``: the objective times ``rho = (sigma / SIGMA_REF)^2``
    (the misfit is always scaled by ``SIGMA_REF``, so Ipopt sees the same numbers whatever the
    noise level, and the noise level is a parameter, not part of the built NLP). ``hess_lag``
    is ``lam_f`` times the objective's Hessian plus the constraints' (exact); with ``hessian =
    "gauss-newton"`` the objective's alone (positive semidefinite, exact at a zero-residual fit,
    where the constraint multipliers vanish; no inertia corrections).
    """
    v, prm = shared.v, shared.prm
    x, p = v.x, prm.p
    # the terms' SX functions called on the NLP's own symbols: their expressions, inlined
    f, grad, hess = shared.regulariser(x, p)
    for k, iv in enumerate(marker_intervals):
        term = shared.marker_term(lay, iv, Ls)(x, p, prm.Wm[:, k], prm.Y[:, k], prm.mask[k])
        f, grad, hess = f + term[0], grad + term[1], hess + term[2]
    X, P = ca.MX.sym("x", x.sparsity()), ca.MX.sym("p", p.sparsity())
    f_fn = ca.Function("f", [x, p], [f])
    oracle = ca.Function("nlp", [X, P], [f_fn(X, P), shared.g_fn(X, P)], ["x", "p"], ["f", "g"])
    hess_f = ca.Function("hess_f", [x, p], [hess])
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", shared.g.numel())
    H = lam_f * hess_f(X, P)
    if options.hessian == "exact":
        H = H + _hess_g(shared)(X, P, lam_g)
    derivatives = {
        "grad_f": ca.Function("nlp_grad_f", [x, p], [f, grad], ["x", "p"], ["f", "grad_f_x"]),
        "jac_g": shared.jac_g,
        "hess_lag": ca.Function("nlp_hess_l", [X, P, lam_f, lam_g], [H],
                                ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]),
    }  # fmt: skip
    return oracle, derivatives


def _variable_bounds(
    n_x: int, off: int, n: int, options: InverseOptions
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of ``x``: free states, ``|a| <= amplitude_max``, ``mu / S`` in ``mu_bounds``,
    ``c`` in ``c_bounds`` when estimated (``off``: where theta starts)."""
    lbx = -np.inf * np.ones(n_x)
    ubx = np.inf * np.ones(n_x)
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


class InverseProblem:
    """One built NLP for a robot, segment topology, mesh, N and marker-interval assignment.

    Use :func:`get_problem` (cached) rather than the constructor. Building is one pass through
    named steps: the decision variables, the parameters, the constraints (collocation residual
    and position quadrature), the objective, the Ipopt options, the Laplace Jacobian and the
    bounds; the Ipopt instances themselves are built on first use.
    """

    def __init__(
        self,
        model: CollocationModel,
        marker_intervals: tuple[int, ...],
        options: InverseOptions,
    ) -> None:
        t0 = time.perf_counter()
        self.model = model
        self.options = options
        self.marker_intervals = marker_intervals
        eqs = model.equations
        lay = eqs.layout
        self.n = n = model.n_loads
        self.K = K = len(marker_intervals)
        self.Ls = Ls = eqs.scales["length"]
        self._end_points = _interval_ends(lay)
        shared = _shared_parts(model, K, options)
        v, prm, g = shared.v, shared.prm, shared.g
        self.n_theta = int(v.theta.numel())
        self.nw, self.nP = lay.nw, 3 * lay.n_int
        self._p_sizes = prm.sizes
        marker_pos = [_marker_position(lay, iv, prm.Wm[:, k], shared.pos_of, Ls)
                      for k, iv in enumerate(marker_intervals)]  # fmt: skip
        self._nlp, derivatives = _objective(shared, lay, marker_intervals, Ls, options)
        self._nlp_opts, self._warm_nlp_opts = _ipopt_options(options, derivatives)
        self._solver: Any = None  # both Ipopt instances are built on first use
        self._warm_solver: Any = None
        self._markers_fn = (
            ca.Function("markers", [v.x, prm.p], [ca.horzcat(*marker_pos)]) if K else None
        )
        self._laplace_fn = _laplace_function(shared, v, prm, marker_pos, shared.theta_si)
        self.theta_offset = self.nw + self.nP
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
        weights: np.ndarray,
        prior: tuple[np.ndarray, np.ndarray] | None,
        c: float,
        tikhonov: float,
        marker_noise: float,
    ) -> np.ndarray:
        """The NLP parameter vector (``marker_noise``: sigma in m)."""
        pl = self.model.param_layout
        tf = colloc_params[pl.tip_force] if self.model.tip_load else np.zeros(3)
        tm = colloc_params[pl.tip_moment] if self.model.tip_load else np.zeros(3)
        if prior is None:
            theta0 = np.zeros(self.n_theta)
            prec0 = np.zeros((self.n_theta, self.n_theta))
        else:
            theta0, prec0 = prior
        parts = [
            colloc_params[pl.alpha], colloc_params[pl.beta], colloc_params[pl.seg_len],
            np.full(self.n, c), tf, tm, np.nan_to_num(markers).T.reshape(-1, order="F"),
            mask, weights.reshape(-1, order="F"), theta0, prec0.reshape(-1, order="F"),
            [tikhonov], [(marker_noise / SIGMA_REF) ** 2],
        ]  # fmt: skip
        return np.concatenate([np.asarray(v, dtype=float).ravel() for v in parts])

    def initial_x(self, w: np.ndarray, params_colloc: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Decision vector from collocation unknowns ``w`` and a theta block."""
        sol = CollocationSolution(
            w, params_colloc, self.model.s_points(params_colloc), 0.0, 0, 0, "", 0.0
        )
        P = self.model.point_positions(sol)[self._end_points] / self.Ls  # (n_int, 3)
        return np.concatenate([w, P.T.reshape(-1, order="F"), theta])

    # ------------------------------------------------------------------ solving
    @property
    def solver(self) -> Any:
        """The Ipopt instance for cold starts (adaptive barrier), built once on first use."""
        if self._solver is None:
            t0 = time.perf_counter()
            self._solver = ca.nlpsol("ctcr_inverse", "ipopt", self._nlp, self._nlp_opts)
            self.build_s += time.perf_counter() - t0
        return self._solver

    def warm_solver(self) -> Any:
        """The Ipopt instance for warm starts (monotone barrier from mu = 1e-4), built once."""
        if self._warm_solver is None:
            t0 = time.perf_counter()
            self._warm_solver = ca.nlpsol(
                "ctcr_inverse_warm", "ipopt", self._nlp, self._warm_nlp_opts
            )
            self.build_s += time.perf_counter() - t0
        return self._warm_solver

    def solve(self, x0: np.ndarray, p: np.ndarray, S: float, c: float, markers: np.ndarray,
              mask: np.ndarray, warm: bool = False) -> IpoptResult:  # fmt: skip
        """Run Ipopt from ``x0`` (``warm``: a guess near the answer); always returns (check
        ``success``)."""
        solver = self.warm_solver() if warm else self.solver
        sol = solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        stats = solver.stats()
        x = np.asarray(sol["x"]).ravel()
        theta = x[self.theta_offset :]
        loads = self.loads_from_theta(theta, S, c)
        mk = self.model_markers(x, p)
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
        )

    def residual_jacobian(self, x: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Jacobian of the weighted marker residuals ``(y_model - y) / sigma`` (3 K rows, marker
        by marker) with respect to the SI load parameters (ax, [ay], mu, [c]), the states
        following the loads through the model equations (implicit function theorem)."""
        J, dtheta_si = (np.asarray(v) for v in self._laplace_fn(x, p))
        rho = float(p[-1])  # the function divides by SIGMA_REF; sigma = SIGMA_REF sqrt(rho)
        return J / (math.sqrt(rho) * dtheta_si.ravel()[None, :])  # d theta_si / d theta: 1 or S

    def model_markers(self, x: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The model's markers (m), shape (K, 3), at the decision vector ``x``."""
        if self._markers_fn is None:
            return np.zeros((0, 3))
        return np.asarray(self._markers_fn(x, p)).T

    def param_block(self, p: np.ndarray, name: str) -> np.ndarray:
        """The block ``name`` of the NLP parameter vector ``p`` (see :meth:`pack`), flat: one of
        ``alpha, beta, seg_len, c_fixed, tip_force, tip_moment, markers, mask, weights, theta0,
        prec0, tikhonov, rho``."""
        k = _P_BLOCKS.index(name)
        sizes = np.cumsum([0] + self._p_sizes)
        return p[sizes[k] : sizes[k + 1]]


PROBLEM_CACHE: LRUCache[InverseProblem] = LRUCache(PROBLEM_CACHE_SIZE, "inverse NLPs")
"""Built NLPs by (model key, marker intervals, ``InverseOptions.build_key``), least recently
used evicted first."""


def get_problem(
    robot: Robot, q: Configuration, n_loads: int, s_markers: np.ndarray, options: InverseOptions
) -> tuple[InverseProblem, np.ndarray, np.ndarray]:
    """The cached NLP for ``q``'s topology and the marker layout; also the Lagrange weights
    (d+1, K) and the collocation parameter vector of ``q`` (zero loads)."""
    model = get_model(robot, q, n_loads, options.collocation, tip_load=True)
    zero = GaussianLoads((0.0,) * n_loads, (0.0,) * n_loads, (0.5 * robot.length(q),) * n_loads,
                         (options.c,) * n_loads)  # fmt: skip
    params = model.pack_params(q, zero)
    lay = model.layout
    seg_len = params[model.param_layout.seg_len]
    h = lay.interval_lengths(seg_len)
    bounds = np.concatenate([[0.0], np.cumsum(h)])
    k = np.clip(np.searchsorted(bounds, s_markers, side="right") - 1, 0, lay.n_int - 1)
    xloc = np.clip((s_markers - bounds[k]) / h[k], 0.0, 1.0)
    weights = lagrange_weights(lay.tau, xloc).T  # (d+1, K)
    key = (model.key, tuple(int(v) for v in k), options.build_key)
    prob = PROBLEM_CACHE.get(key)
    if prob is None:
        prob = InverseProblem(model, tuple(int(v) for v in k), options)
        PROBLEM_CACHE.put(key, prob)
    return prob, weights, params

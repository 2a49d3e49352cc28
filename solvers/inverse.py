"""Gaussian-mixture force estimation from markers: one sparse NLP solved by Ipopt.

Decision variables: the collocation unknowns ``w`` of :mod:`solvers.collocation`, the positions
``P`` of the mesh-interval end points (dimensionless, length scale ``L_1``), and the load
parameters ``theta = (ax_1..ax_N, ay_1..ay_N, mu_1..mu_N)`` (N/m, N/m, and ``mu`` as a fraction
of ``S``); optionally ``c_1..c_N`` too. Constraints: the collocation equations and boundary
conditions ``g(w, params) = 0`` and the collocation quadrature of the positions, interval by
interval (``P_end = P_start + h sum_r A_dr R(q_r) e3``; the stage positions inside an interval are
the same quadrature as expressions), which keeps the KKT matrix sparse and banded. The default
mesh is coarser than the forward model's (:func:`inverse_mesh`).
Objective (all terms dimensionless)::

    J = 1/2 sum_k m_k |p(s_k) - y_k|^2 / sigma^2                         marker misfit
      + 1/2 lambda sum_k (ax_k^2 + ay_k^2) / a_ref^2                     Tikhonov (a_ref = 1 N/m)
      + 1/2 (theta - theta_0)^T Sigma_0^-1 (theta - theta_0)             optional prior (SI units)

Ipopt minimises ``(sigma / SIGMA_REF)^2 J`` (the same minimiser), so its numbers do not depend
on the noise level; ``sigma`` is a parameter of the built NLP, not part of it.

with ``m_k = 0`` for a missing (NaN) marker. Bounds: ``mu_lo <= mu_k / S <= mu_hi`` (inside
(0, 1)), ``|ax_k|, |ay_k| <= a_max``. The NLP is built once per (robot, segment topology, mesh,
N, marker-interval assignment, options) and cached; ``q``, the marker data and weights, the
interpolation weights, the prior and the Tikhonov weight are parameters.

After the solve, the Gauss-Newton (Laplace) covariance of the load parameters is computed from the
implicit-function sensitivities of the marker positions, ``Cov = (J^T J / sigma^2 + lambda I / a^2
+ Sigma_0^-1)^-1``, and turned into a +/- 1 sigma band on the body-frame profile.

Cold start (no guess given): the linear response of the unloaded robot to a dictionary of
Gaussians on a grid of ``mu`` (one factorisation of the collocation Jacobian) gives a regularised
least-squares profile; its ``N`` largest peaks are the initial guess. If that solve fails or fits
poorly, a multi-start over a grid of ``mu`` follows. See :func:`estimate_loads`.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from ctcr_est._checks import check_markers
from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError, LoadError, MeasurementError, SolverError
from ctcr_est.estimate import ForceEstimate
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot

from .collocation import CollocationModel, CollocationOptions, lagrange_weights, get_model

__all__ = [
    "InverseOptions",
    "InverseProblem",
    "estimate_loads",
    "get_problem",
    "linear_response_guess",
    "unloaded_response",
    "profile_band",
    "profile_grid",
    "inverse_mesh",
    "marker_information",
    "marker_linearisation",
]

log = logging.getLogger(__name__)

N_PROFILE = 50
SIGMA_REF = 1e-4  # m: the marker-noise scale of the NLP's objective (see InverseProblem)


def inverse_mesh() -> CollocationOptions:
    """The default mesh of the inverse problem: Radau degree 5, one interval per segment,
    intervals at most 8 cm (see ``InverseOptions.collocation``; measured with
    ``benchmarks/inverse_speed.py --mesh-check``)."""
    return CollocationOptions(intervals=1, max_interval=0.08, degree=5)


@dataclass(frozen=True)
class InverseOptions:
    """Options of the Ipopt inverse problem.

    Attributes
    ----------
    marker_noise : float
        Marker noise standard deviation ``sigma`` (m) weighting the misfit (relative to the
        Tikhonov and prior terms).
    fit_tolerance : float, optional
        RMS marker residual (m) below which a solution "fits" (default ``fit_factor * sigma``);
        a start that does not fit triggers the multi-start. Give e.g. 1e-6 m for noise-free data.
    tikhonov : float
        Weight ``lambda`` of the amplitude penalty (dimensionless, ``a_ref = 1 N/m``). Larger
        values bias multi-peak estimates (0.1 biased N = 2 by ~0.09 N/m in a prototype).
    amplitude_max : float
        Bound on every amplitude component (N/m).
    mu_bounds : (float, float)
        Bounds on ``mu / S``.
    c : float
        Concentration of every component (1/m^2) when not estimated.
    estimate_c : bool
        Make ``c`` a decision variable within ``c_bounds``.
    c_bounds : (float, float)
        Bounds on ``c`` (1/m^2) when estimated.
    directions : {"d1d2", "d1"}
        Estimate both body components, or ``ax`` only (``ay = 0``).
    ipopt_tol : float
        Ipopt's ``tol`` on the dimensionless NLP (misfit in units of ``SIGMA_REF``): 1e-6 ends one
        iteration earlier than 1e-8 with the same marker residual and errors to 3 digits
        (benchmarks/inverse_speed.py).
    max_iter : int
        Ipopt's ``max_iter``.
    max_time_s : float
        Wall-time budget (s) of one :func:`estimate_loads` call (every start and, with N free,
        every N) and Ipopt's ``max_wall_time`` of each solve. Spent, the call raises
        :class:`SolverError` (status ``"time_budget"``) saying what was tried.
    covariance : bool
        Compute the Laplace covariance and the profile band.
    hessian : {"exact", "gauss-newton"}
        Ipopt's Hessian: the exact Hessian of the Lagrangian (default), or the objective's own
        (Gauss-Newton: positive semidefinite, exact only at a zero-residual fit; with noisy
        markers it made Ipopt cycle on 2-peak problems, 8 of 40 hitting the iteration limit).
    fit_factor : float
        Default ``fit_tolerance = fit_factor * sigma``.
    collocation : CollocationOptions
        The mesh of the NLP (default :func:`inverse_mesh`: Radau degree 5, one interval per
        segment up to 8 cm; markers within 0.29 um of the shooting reference on the paper robot
        and 0.05 um on the 3-tube robot, against 0.04 / 0.49 um for the forward model's default
        mesh, with 21 instead of 33 points on the paper robot, so each Ipopt iteration is
        cheaper). Warm starts (``warm_w``) must come from a model with the same mesh.
    """

    marker_noise: float = 1e-4
    fit_tolerance: float | None = None
    tikhonov: float = 1e-3
    amplitude_max: float = 3.0
    mu_bounds: tuple[float, float] = (0.01, 0.99)
    c: float = 1000.0
    estimate_c: bool = False
    c_bounds: tuple[float, float] = (100.0, 1e5)
    directions: str = "d1d2"
    ipopt_tol: float = 1e-6
    max_iter: int = 200
    max_time_s: float = 20.0
    covariance: bool = True
    hessian: str = "exact"
    fit_factor: float = 3.0
    collocation: CollocationOptions = field(default_factory=inverse_mesh)

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not (math.isfinite(value) and value > 0)
            ):
                raise ConfigurationError(f"InverseOptions.{name} must be > 0, got {value!r}")

        for name in ("marker_noise", "amplitude_max", "c", "ipopt_tol", "fit_factor",
                     "max_time_s"):  # fmt: skip
            positive(name)
        if not (math.isfinite(self.tikhonov) and self.tikhonov >= 0):
            raise ConfigurationError(f"InverseOptions.tikhonov must be >= 0, got {self.tikhonov!r}")
        lo, hi = self.mu_bounds
        if not 0.0 < lo < hi < 1.0:
            raise ConfigurationError(
                f"InverseOptions.mu_bounds must satisfy 0 < lo < hi < 1, got {self.mu_bounds!r}"
            )
        clo, chi = self.c_bounds
        if not 0.0 < clo < chi:
            raise ConfigurationError(f"InverseOptions.c_bounds invalid: {self.c_bounds!r}")
        if self.directions not in ("d1d2", "d1"):
            raise ConfigurationError(
                f"InverseOptions.directions must be 'd1d2' or 'd1', got {self.directions!r}"
            )
        if self.hessian not in ("gauss-newton", "exact"):
            raise ConfigurationError(
                f"InverseOptions.hessian must be 'gauss-newton' or 'exact', got {self.hessian!r}"
            )
        if not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ConfigurationError(f"InverseOptions.max_iter must be >= 1, got {self.max_iter!r}")
        if not isinstance(self.collocation, CollocationOptions):
            raise ConfigurationError("InverseOptions.collocation must be CollocationOptions")
        if self.collocation.scheme != "radau":
            raise ConfigurationError("the inverse problem supports the 'radau' scheme only")

    @property
    def build_key(self) -> tuple[Any, ...]:
        """The fields fixed in a built NLP."""
        return (
            self.amplitude_max,
            self.mu_bounds,
            self.estimate_c,
            self.c_bounds,
            self.directions,
            self.ipopt_tol,
            self.max_iter,
            self.max_time_s,
            self.hessian,
        )


def profile_grid(S: float) -> np.ndarray:
    """The 50 profile arc lengths ``linspace(0, S, 50)`` (m)."""
    return np.linspace(0.0, S, N_PROFILE)


# ---------------------------------------------------------------------------------------------
# the NLP
# ---------------------------------------------------------------------------------------------
@dataclass
class _Solved:
    loads: GaussianLoads
    x: np.ndarray
    objective: float
    rms: float
    status: str
    success: bool
    iterations: int
    markers_model: np.ndarray
    params: np.ndarray


class InverseProblem:
    """One built NLP for a robot, segment topology, mesh, N and marker-interval assignment.

    Use :func:`get_problem` (cached) rather than the constructor.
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
        pl = eqs.param_layout
        self.n = n = model.n_loads
        K = len(marker_intervals)
        self.K = K
        d = lay.degree
        Ls = eqs.scales["length"]
        self.Ls = Ls
        g_fn = ca.Function("g", [eqs.w, eqs.params], [eqs.g])

        # ---- decision variables
        w = ca.SX.sym("w", lay.nw)
        # positions (units of Ls) are unknowns at the interval ends only; the stage positions
        # inside an interval are explicit quadrature expressions of its start and its tangents,
        # which keeps the KKT system ~15 % smaller with the same (local) sparsity
        ends = [int(pts[-1]) for pts in lay.interval_points]
        starts_ = [int(pts[0]) for pts in lay.interval_points]
        if starts_[0] != 0 or starts_[1:] != ends[:-1]:
            raise ConfigurationError("the inverse problem needs a Radau mesh (shared end points)")
        self._end_points = np.array(ends, dtype=int)
        P = ca.SX.sym("P", 3, lay.n_int)
        ax = ca.SX.sym("ax", n)
        ay = ca.SX.sym("ay", n) if options.directions == "d1d2" else ca.SX.zeros(n)
        mub = ca.SX.sym("mub", n)
        cv = ca.SX.sym("c", n) if options.estimate_c else None
        theta_parts = [ax] + ([ay] if options.directions == "d1d2" else []) + [mub]
        if cv is not None:
            theta_parts.append(cv)
        theta = ca.vertcat(*theta_parts)
        self.n_theta = int(theta.numel())
        x = ca.vertcat(w, ca.reshape(P, -1, 1), theta)
        self.nw, self.nP = lay.nw, 3 * lay.n_int

        # ---- parameters
        m = lay.n_tubes
        alpha = ca.SX.sym("alpha", m)
        beta = ca.SX.sym("beta", m)
        seg_len = ca.SX.sym("seg_len", lay.n_seg)
        c_fixed = ca.SX.sym("cfix", n)
        tipF = ca.SX.sym("tipF", 3)
        tipM = ca.SX.sym("tipM", 3)
        Y = ca.SX.sym("Y", 3, K)  # markers (m)
        mask = ca.SX.sym("mask", K)
        Wm = ca.SX.sym("Wm", d + 1, K)  # Lagrange weights of each marker in its interval
        theta0 = ca.SX.sym("theta0", self.n_theta)
        prec0 = ca.SX.sym("prec0", self.n_theta, self.n_theta)
        lam = ca.SX.sym("lam")
        rho = ca.SX.sym("rho")  # (sigma / SIGMA_REF)^2
        p = ca.vertcat(
            alpha, beta, seg_len, c_fixed, tipF, tipM, ca.reshape(Y, -1, 1), mask,
            ca.reshape(Wm, -1, 1), theta0, ca.reshape(prec0, -1, 1), lam, rho,
        )  # fmt: skip
        self._p_sizes = [m, m, lay.n_seg, n, 3, 3, 3 * K, K, (d + 1) * K, self.n_theta,
                         self.n_theta**2, 1, 1]  # fmt: skip

        S = ca.sum1(seg_len)
        mu = mub * S
        c_used = cv if cv is not None else c_fixed
        colloc_params = ca.SX.zeros(pl.size)
        colloc_params[pl.alpha] = alpha
        colloc_params[pl.beta] = beta
        colloc_params[pl.seg_len] = seg_len
        if n:
            colloc_params[pl.ax] = ax
            colloc_params[pl.ay] = ay
            colloc_params[pl.mu] = mu
            colloc_params[pl.c] = c_used
        if model.tip_load:
            colloc_params[pl.tip_force] = tipF
            colloc_params[pl.tip_moment] = tipM
        g_colloc = g_fn(w, colloc_params)

        # ---- position quadrature, interval by interval (radau: last stage = interval end)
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
        h_int = [seg_len[int(i)] / int(lay.seg_intervals[int(i)]) / Ls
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

        def pos(j: int) -> Any:
            return pos_of[j]

        g = ca.vertcat(g_colloc, *g_pos)

        # ---- objective, multiplied by rho = (sigma / SIGMA_REF)^2: the misfit is always scaled
        # by SIGMA_REF, so Ipopt sees the same numbers whatever the noise level (with sigma in
        # the misfit, sigma = 1 um took 50-100 iterations instead of 5-10), and the noise level
        # is a parameter, not part of the built NLP
        sigma = SIGMA_REF
        misfit = 0
        marker_pos = []
        for k, iv in enumerate(marker_intervals):
            pts = lay.interval_points[iv]
            pk = sum(Wm[r, k] * pos(int(pts[r])) for r in range(d + 1)) * Ls
            marker_pos.append(pk)
            misfit += mask[k] * ca.sumsqr((pk - Y[:, k]) / sigma)
        amps = ca.sumsqr(ax) + ca.sumsqr(ay)
        theta_si = ca.vertcat(*([ax] + ([ay] if options.directions == "d1d2" else []) + [mu]
                                + ([cv] if cv is not None else [])))  # fmt: skip
        dtheta = theta_si - theta0
        prior = ca.dot(dtheta, prec0 @ dtheta)
        f = 0.5 * misfit + 0.5 * rho * (lam * amps + prior)

        nlp = {"x": x, "p": p, "f": f, "g": g}
        ipopt_opts = {
            "print_level": 0,
            "sb": "yes",
            "tol": options.ipopt_tol,
            "max_iter": options.max_iter,
            "max_wall_time": options.max_time_s,
            "mu_strategy": "adaptive",
            "mumps_pivtol": 0.0,
            "linear_solver": "mumps",
            # the NLP is dimensionless already (states in Ls, K units; residuals / sigma):
            # Ipopt's gradient-based rescaling took 2-peak solves from 10 to 36 iterations
            "nlp_scaling_method": "none",
            # MUMPS' own row/column scaling costs more than it brings on this scaled KKT
            "mumps_scaling": 0,
            "mumps_permuting_scaling": 0,
            # no residual check / refinement of every KKT solve (the line search still guards
            # the step): about 1 ms of a 13 ms solve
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
        self._nlp_opts = nlp_opts
        self._solver: Any = None  # both Ipopt instances are built on first use
        # warm starts (a guess close to the answer) get their own instance, built on first use:
        # a monotone barrier from mu = 1e-4 keeps Ipopt near the guess instead of pushing it
        # to the central path (N = 2 warm: 16.8 -> 14.2 ms median, p95 37 -> 18 ms; N = 3
        # warm 25.7 -> 21.5 ms; cold starts were slower with it, so they keep "adaptive")
        self._nlp = nlp
        warm_ipopt = dict(ipopt_opts, mu_strategy="monotone", mu_init=1e-4)
        self._warm_nlp_opts = dict(nlp_opts, ipopt=warm_ipopt)
        self._warm_solver: Any = None
        self._markers_fn = ca.Function("markers", [x, p], [ca.horzcat(*marker_pos)]) if K else None
        # Laplace covariance: the states (w, P) are implicit functions of theta, so the marker
        # residual's Jacobian is J = R_t - R_x G_x^-1 G_t; the sparse solve runs inside CasADi
        # (QR with the symbolic analysis done here, once) so a call costs ~0.4 ms, not ~2 ms of
        # Python-side sparse conversions and SuperLU
        xs = ca.vertcat(w, ca.reshape(P, -1, 1))
        res_markers = ca.vertcat(*[ca.sqrt(mask[k]) * (marker_pos[k] - Y[:, k]) / sigma
                                   for k in range(K)])  # fmt: skip
        sens = ca.Function(
            "sens",
            [x, p],
            [ca.jacobian(g, xs), ca.jacobian(g, theta), ca.jacobian(res_markers, xs),
             ca.jacobian(res_markers, theta), ca.diag(ca.jacobian(theta_si, theta))],
        )  # fmt: skip
        x_mx, p_mx = ca.MX.sym("x", x.sparsity()), ca.MX.sym("p", p.sparsity())
        Gx, Gt, Rx, Rt, Tt = sens(x_mx, p_mx)
        J_mx = Rt - ca.mtimes(Rx, ca.solve(Gx, ca.densify(Gt), "qr"))
        self._laplace_fn = ca.Function(
            "laplace_jacobian", [x_mx, p_mx], [ca.densify(J_mx), ca.densify(Tt)]
        )
        # bounds
        lbx = -np.inf * np.ones(int(x.numel()))
        ubx = np.inf * np.ones(int(x.numel()))
        off = self.nw + self.nP
        a_max = options.amplitude_max
        n_amp = n * (2 if options.directions == "d1d2" else 1)
        lbx[off : off + n_amp] = -a_max
        ubx[off : off + n_amp] = a_max
        lbx[off + n_amp : off + n_amp + n] = options.mu_bounds[0]
        ubx[off + n_amp : off + n_amp + n] = options.mu_bounds[1]
        if cv is not None:
            lbx[off + n_amp + n :] = options.c_bounds[0]
            ubx[off + n_amp + n :] = options.c_bounds[1]
        self.lbx, self.ubx = lbx, ubx
        self.n_g = int(g.numel())
        self.theta_offset = off
        self.build_s = time.perf_counter() - t0
        log.debug("inverse: built NLP (%d variables, %d constraints) in %.2f s", x.numel(),
                  self.n_g, self.build_s)  # fmt: skip

    # ------------------------------------------------------------------ packing
    def theta_from_loads(self, loads: GaussianLoads, S: float) -> np.ndarray:
        """Decision-variable block for ``loads`` (``mu`` as a fraction of ``S``)."""
        parts = [np.asarray(loads.ax)]
        if self.options.directions == "d1d2":
            parts.append(np.asarray(loads.ay))
        parts.append(np.asarray(loads.mu) / S)
        if self.options.estimate_c:
            parts.append(np.asarray(loads.c))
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
        cc = theta[k : k + n] if self.options.estimate_c else np.full(n, c)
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
        from .collocation import CollocationSolution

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
              mask: np.ndarray, warm: bool = False) -> _Solved:  # fmt: skip
        """Run Ipopt from ``x0`` (``warm``: a guess near the answer); always returns (check
        ``success``)."""
        solver = self.warm_solver() if warm else self.solver
        sol = solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        stats = solver.stats()
        x = np.asarray(sol["x"]).ravel()
        theta = x[self.theta_offset :]
        loads = self.loads_from_theta(theta, S, c)
        mk = (
            np.asarray(self._markers_fn(x, p)).T
            if self._markers_fn is not None
            else np.zeros((0, 3))
        )
        used = mask > 0
        rms = (
            float(np.sqrt(np.mean(np.sum((mk[used] - markers[used]) ** 2, axis=1))))
            if used.any()
            else float("nan")
        )
        ok = bool(stats.get("success", False)) and np.all(np.isfinite(x))
        return _Solved(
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

    def laplace(self, solved: _Solved) -> np.ndarray:
        """Gauss-Newton covariance of the SI load parameters (ax, [ay], mu, [c])."""
        J_si = self.residual_jacobian(solved.x, solved.params)
        p = solved.params
        sizes = np.cumsum([0] + self._p_sizes)
        prec0 = p[sizes[10] : sizes[11]].reshape(self.n_theta, self.n_theta, order="F")
        lam = float(p[sizes[11]])  # the penalty and prior are in units of the true sigma
        n_amp = self.n * (2 if self.options.directions == "d1d2" else 1)
        H = J_si.T @ J_si + prec0
        H[np.arange(n_amp), np.arange(n_amp)] += lam
        try:
            return np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return np.linalg.pinv(H)


_PROBLEMS: dict[tuple[Any, ...], InverseProblem] = {}


def get_problem(
    robot: Robot, q: Configuration, n_loads: int, s_markers: np.ndarray, options: InverseOptions
) -> tuple[InverseProblem, np.ndarray, np.ndarray]:
    """The cached NLP for ``q``'s topology and the marker layout; also the Lagrange weights
    (d+1, K) and the collocation parameter vector of ``q`` (zero loads)."""
    model = get_model(robot, q, n_loads, options.collocation, tip_load=True)
    params = model.pack_params(q, GaussianLoads(*(((0.0,) * n_loads, (0.0,) * n_loads,
                               (0.5 * robot.length(q),) * n_loads, (options.c,) * n_loads))))  # fmt: skip
    lay = model.layout
    seg_len = params[model.param_layout.seg_len]
    h = lay.interval_lengths(seg_len)
    bounds = np.concatenate([[0.0], np.cumsum(h)])
    k = np.clip(np.searchsorted(bounds, s_markers, side="right") - 1, 0, lay.n_int - 1)
    xloc = np.clip((s_markers - bounds[k]) / h[k], 0.0, 1.0)
    weights = lagrange_weights(lay.tau, xloc).T  # (d+1, K)
    key = (model.key, tuple(int(v) for v in k), options.build_key)
    prob = _PROBLEMS.get(key)
    if prob is None:
        prob = InverseProblem(model, tuple(int(v) for v in k), options)
        _PROBLEMS[key] = prob
    return prob, weights, params


# ---------------------------------------------------------------------------------------------
# public entry point
# ---------------------------------------------------------------------------------------------
def unloaded_response(
    robot: Robot,
    q: Configuration,
    s_markers: np.ndarray,
    mus: np.ndarray,
    c: float,
    collocation: CollocationOptions | None = None,
) -> tuple[np.ndarray, np.ndarray, Any]:
    """Unloaded markers and their linear response to a dictionary of body-frame Gaussians.

    One unloaded collocation solve (the N = 1 model with a tip load, at zero load) and one
    implicit-function solve of its Jacobian inside CasADi.

    Parameters
    ----------
    robot : Robot
    q : Configuration
    s_markers : np.ndarray, shape (K,)
        Marker arc lengths (m), in ``(0, S]``.
    mus : np.ndarray, shape (G,)
        Dictionary centres (m), in ``(0, S)``.
    c : float
        Concentration of every dictionary Gaussian (1/m^2).
    collocation : CollocationOptions, optional
        The mesh (default :func:`inverse_mesh`).

    Returns
    -------
    p0 : np.ndarray, shape (K, 3)
        Unloaded marker positions (m).
    D : np.ndarray, shape (K, 3, 2, G)
        ``D[k, :, d, j]``: displacement of marker ``k`` (m, base frame) per unit amplitude
        (N/m) of the Gaussian at ``mus[j]`` along body direction ``d`` (0: d1, 1: d2).
    w : the unloaded collocation unknowns (a warm start for the N = 1 model).
    """
    mesh = collocation if collocation is not None else inverse_mesh()
    mus = np.asarray(mus, dtype=float)
    model = get_model(robot, q, 1, mesh, tip_load=True)
    S = robot.length(q)
    zero = GaussianLoads((0.0,), (0.0,), (0.5 * S,), (float(c),))
    sol0 = model.solve(q, zero)
    p0 = model.positions(sol0, s_markers)
    lay = model.layout
    pl = model.param_layout
    n_grid = mus.shape[0]
    response_fn = _response_fn(model, n_grid)
    A = model.interpolation_matrix(s_markers, sol0.params)  # (K, n_points)
    params = np.repeat(sol0.params[:, None], n_grid, axis=1)
    params[pl.mu, :] = mus
    params[pl.c, :] = float(c)
    dP = np.asarray(response_fn(sol0.w, sol0.params, params)).reshape(lay.n_points, 3, n_grid, 2)
    D = np.einsum("kp,pcjd->kcdj", A, dP) * model.equations.scales["length"]  # (K, 3, 2, grid)
    return p0, D, sol0.w


def linear_response_guess(
    robot: Robot, q: Configuration, y: np.ndarray, s: np.ndarray, mask: np.ndarray,
    n_loads: int, options: InverseOptions, n_grid: int = 24,
) -> tuple[GaussianLoads, np.ndarray]:  # fmt: skip
    """Peaks of the regularised linear-response profile: the cold-start guess.

    Returns the N-component guess and the unloaded collocation unknowns ``w`` of the N = 1 model.
    """
    S = robot.length(q)
    mus = np.linspace(options.mu_bounds[0], options.mu_bounds[1], n_grid) * S
    p0, D, w0 = unloaded_response(robot, q, s, mus, options.c, options.collocation)
    used = mask > 0
    Dm = D[used].reshape(-1, 2 * n_grid)
    r = (y[used] - p0[used]).reshape(-1)
    if options.directions == "d1":
        Dm = D[used][:, :, 0, :].reshape(-1, n_grid)
    # regularisation: noise-level ridge relative to the dictionary's scale
    scale = np.linalg.norm(Dm, ord=2)
    lam = (1e-3 * scale) ** 2
    coef = np.linalg.solve(Dm.T @ Dm + lam * np.eye(Dm.shape[1]), Dm.T @ r)
    if options.directions == "d1":
        amp = np.stack([coef, np.zeros(n_grid)], axis=1)
    else:
        amp = coef.reshape(2, n_grid).T
    # profile on a fine grid, then the N largest local maxima of |f|
    s_f = np.linspace(0.0, S, 400)
    G = np.exp(-options.c * (s_f[:, None] - mus[None, :]) ** 2)
    prof = G @ amp  # (400, 2)
    mag = np.linalg.norm(prof, axis=1)
    peaks = [i for i in range(1, len(mag) - 1) if mag[i] >= mag[i - 1] and mag[i] > mag[i + 1]]
    peaks.sort(key=lambda i: -mag[i])
    lo, hi = options.mu_bounds[0] * S, options.mu_bounds[1] * S
    chosen = [i for i in peaks if lo <= s_f[i] <= hi][:n_loads]
    centres = [float(s_f[i]) for i in chosen]
    while len(centres) < n_loads:  # fill with the largest gaps
        grid = np.sort(np.array(centres + [lo, hi]))
        gap = int(np.argmax(np.diff(grid)))
        centres.append(float(0.5 * (grid[gap] + grid[gap + 1])))
    centres_arr = np.sort(np.array(centres))
    # amplitudes: least-squares fit of the N-Gaussian mixture to the linear profile
    B = np.exp(-options.c * (s_f[:, None] - centres_arr[None, :]) ** 2)
    amps = np.linalg.lstsq(B, prof, rcond=None)[0]
    amps = np.clip(amps, -0.9 * options.amplitude_max, 0.9 * options.amplitude_max)
    guess = GaussianLoads(tuple(amps[:, 0]), tuple(amps[:, 1]), tuple(centres_arr),
                          (options.c,) * n_loads)  # fmt: skip
    return guess, w0


_RESPONSE: dict[tuple[Any, ...], Any] = {}


def _response_fn(model: CollocationModel, n_grid: int) -> Any:
    """Linear response of the unloaded robot (an N = 1 model) to unit loads on a grid.

    ``response(w, params, params_grid (P, n_grid)) -> dP/d(ax_j, ay_j)``, dense
    ``(3 n_points, 2 n_grid)``: the dimensionless position of every point (index ``3 j + coord``)
    per unit amplitude of a Gaussian at each grid column's ``mu``. The implicit-function solve
    ``dw = -(dg/dw)^-1 dg/da`` runs inside CasADi (sparse QR, symbolic analysis at build).
    """
    key = (model.key, n_grid)
    fn = _RESPONSE.get(key)
    if fn is None:
        eqs = model.equations
        pl = eqs.param_layout
        P_expr = ca.reshape(eqs.states[0:3, :], -1, 1)  # column-major: index 3 j + coord
        amps = ca.vertcat(eqs.params[pl.ax], eqs.params[pl.ay])
        state = ca.Function(
            "response_state",
            [eqs.w, eqs.params],
            [ca.jacobian(eqs.g, eqs.w), ca.jacobian(P_expr, eqs.w)],
        )
        load = ca.Function("response_load", [eqs.w, eqs.params], [ca.jacobian(eqs.g, amps)])
        w = ca.MX.sym("w", eqs.w.sparsity())
        prm = ca.MX.sym("params", eqs.params.sparsity())
        grid = ca.MX.sym("params_grid", eqs.params.numel(), n_grid)
        Gw, Pw = state(w, prm)
        Ga = load.map(n_grid)(w, grid)  # (nw, 2 n_grid): [ax_j, ay_j] per grid column
        dw = -ca.solve(Gw, ca.densify(Ga), "qr")
        fn = ca.Function("response", [w, prm, grid], [ca.densify(ca.mtimes(Pw, dw))])
        _RESPONSE[key] = fn
    return fn


def estimate_loads(
    robot: Robot,
    q: Configuration,
    markers: Any,
    n_loads: int | None = None,
    *,
    s_markers: Any = None,
    guess: GaussianLoads | None = None,
    warm_w: np.ndarray | None = None,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
    options: InverseOptions | None = None,
    max_loads: int = 3,
    multistart: bool = True,
    _deadline: float | None = None,
) -> ForceEstimate:
    """Estimate a Gaussian-mixture load from marker positions with Ipopt.

    Parameters
    ----------
    robot : Robot
    q : Configuration
        Valid, nested configuration of ``robot``.
    markers : array_like, shape (K, 3)
        Measured marker positions in the base frame (m); NaN rows are missing markers.
    n_loads : int, optional
        Number of Gaussians N. Without it, N = 1..max_loads are fitted and the one with the
        smallest BIC (``chi^2 + k ln(3 K)``, k = free load parameters) is returned.
    s_markers : array_like, shape (K,), optional
        Marker arc lengths (m); default K evenly spaced on (0, S].
    guess : GaussianLoads, optional
        Warm start (N components). Without it, the cold-start strategy (linear-response peaks,
        then a multi-start over a mu grid if that fails).
    warm_w : ndarray, optional
        Collocation unknowns of a forward solve at ``guess`` (skips that solve).
    prior : (mean, covariance), optional
        Gaussian prior on the SI load parameters ``(ax_1..N, [ay_1..N], mu_1..N, [c_1..N])``.
    options : InverseOptions, optional
    multistart : bool
        When the first start does not fit, try a grid of starts (up to 6 more solves). False
        bounds the call to one solve (the hybrid mode, which has its own fallbacks).

    Returns
    -------
    ForceEstimate
        ``mode="ipopt"``; ``converged`` is Ipopt's success and a fit at the noise level.

    Raises
    ------
    MeasurementError
        Wrong shapes, fewer usable markers than the problem needs, markers far from any shape.
    ConfigurationError
        Invalid configuration or options.
    SolverError
        Every start failed, or the ``options.max_time_s`` budget was spent first.
    """
    opts = options or InverseOptions()
    start = time.perf_counter()
    deadline = start + opts.max_time_s if _deadline is None else _deadline
    robot.check_configuration(q)
    S = robot.length(q)
    y, s = check_markers(markers, s_markers, S)
    mask = (~np.isnan(y).any(axis=1)).astype(float)
    n_used = int(mask.sum())
    if n_loads is None:
        if isinstance(max_loads, bool) or not isinstance(max_loads, int) or max_loads < 1:
            raise ConfigurationError(f"max_loads must be an integer >= 1, got {max_loads!r}")
        candidates = []
        for n in range(1, max_loads + 1):
            try:
                est = estimate_loads(robot, q, markers, n, s_markers=s_markers, options=opts,
                                     _deadline=deadline)  # fmt: skip
            except MeasurementError:
                if n == 1:
                    raise  # its own reason (too few markers, a marker no shape reaches)
                break
            k = est.extra["n_free"]
            bic = est.extra["chi2"] + k * math.log(3 * n_used)
            candidates.append((bic, n, est))
        bic, n, best = min(candidates, key=lambda t: t[0])
        best.extra["bic"] = {c[1]: c[0] for c in candidates}
        return _replace_elapsed(best, time.perf_counter() - start)
    if not isinstance(n_loads, int) or isinstance(n_loads, bool) or n_loads < 1:
        raise ConfigurationError(f"n_loads must be an integer >= 1, got {n_loads!r}")
    per_load = 3 if opts.directions == "d1d2" else 2
    if 3 * n_used < per_load * n_loads + 1 or n_used < 2:
        raise MeasurementError(
            f"only {n_used} usable markers (of {len(y)}): {n_loads} Gaussian load(s) need at least "
            f"{max(2, (per_load * n_loads + 1 + 2) // 3)}"
        )
    reach = np.linalg.norm(np.nan_to_num(y), axis=1)
    slack = 5 * opts.marker_noise + 1e-3
    far = (mask > 0) & (reach > s + slack)
    if far.any():
        k = int(np.flatnonzero(far)[0])
        raise MeasurementError(
            f"markers[{k}] = {y[k].tolist()} m is {reach[k]:.4f} m from the base but sits at arc "
            f"length {s[k]:.4f} m: no shape of the robot reaches it (check units and registration)"
        )
    prob, weights, params0 = get_problem(robot, q, n_loads, s, opts)
    if prior is not None:
        mean, cov = prior
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        if mean.shape != (prob.n_theta,) or cov.shape != (prob.n_theta, prob.n_theta):
            raise ConfigurationError(
                f"prior must be (mean ({prob.n_theta},), covariance ({prob.n_theta}, "
                f"{prob.n_theta})), got {mean.shape}, {cov.shape}"
            )
        prior_p = (mean, np.linalg.inv(cov))
    else:
        prior_p = None
    p = prob.pack(params0, y, mask, weights, prior_p, opts.c, opts.tikhonov, opts.marker_noise)
    fit_tol = (
        opts.fit_tolerance
        if opts.fit_tolerance is not None
        else opts.fit_factor * opts.marker_noise
    )

    starts: list[tuple[GaussianLoads, np.ndarray | None]] = []
    newton_from: np.ndarray | None = None
    if guess is not None:
        if guess.n != n_loads:
            raise ConfigurationError(f"guess has {guess.n} components, n_loads = {n_loads}")
        starts.append((_clip_guess(guess, S, opts), warm_w))
    else:
        g0, w_unloaded = linear_response_guess(robot, q, y, s, mask, n_loads, opts)
        starts.append((g0, None))
        newton_from = w_unloaded  # the forward solves at the guesses start from it
    best: _Solved | None = None
    tried = 0
    for attempt in range(2):
        for g, w in starts:
            if time.perf_counter() > deadline:
                fit = "none fitted" if best is None else f"best RMS residual {best.rms:.3g} m"
                raise SolverError(
                    f"Ipopt gave up after its {opts.max_time_s:g} s budget (InverseOptions."
                    f"max_time_s) for N = {n_loads}: {tried} start(s) solved, {fit}",
                    status="time_budget",
                    iterations=tried,
                    residual=float("nan") if best is None else best.rms,
                )
            tried += 1
            # the caller's guess is a warm start; the cold start's guesses are not
            res = _solve_from(prob, robot, q, g, w, p, S, opts, y, mask, newton_from,
                              warm=guess is not None and attempt == 0)  # fmt: skip
            if res is not None and (best is None or _better(res, best)):
                best = res
            if best is not None and best.success and best.rms <= fit_tol:
                break
        if best is not None and best.success and best.rms <= fit_tol:
            break
        if attempt == 0:
            if not multistart:
                break
            starts = [(g, None) for g in _multistart(n_loads, S, opts)]
    if best is None:
        raise SolverError(
            f"Ipopt failed from every start ({tried}) for N = {n_loads}", status="all_starts_failed"
        )
    converged = best.success and best.rms <= fit_tol
    loads = best.loads.sorted()
    out = _make_estimate(prob, robot, q, best, loads, opts, start, converged, tried)
    return out


def marker_information(
    robot: Robot,
    q: Configuration,
    loads: GaussianLoads,
    s_markers: Any,
    options: InverseOptions | None = None,
) -> np.ndarray:
    """Fisher information of the SI load parameters carried by the markers, at ``loads``.

    ``J^T J`` with ``J`` the Jacobian of the marker positions divided by the marker noise
    ``options.marker_noise`` (independent, isotropic, Gaussian), with respect to
    ``(ax_1..N, [ay_1..N], mu_1..N)`` (``c`` fixed at ``loads.c``; ``options.c`` is ignored).
    Its inverse is the Cramer-Rao bound on the covariance of any unbiased estimate of the
    loads from these markers alone (no prior, no penalty): the best the optimisation can do.

    Parameters
    ----------
    robot, q
        Valid configuration.
    loads : GaussianLoads
        Where the information is evaluated (usually the truth); one shared ``c``.
    s_markers : array_like, shape (K,)
        Marker arc lengths (m).
    options : InverseOptions, optional
        Noise level, mesh and ``directions``.

    Returns
    -------
    ndarray, shape (n_theta, n_theta)
        In 1 / (SI units of the two parameters).
    """
    opts = options or InverseOptions()
    robot.check_configuration(q)
    S = robot.length(q)
    s = np.asarray(s_markers, dtype=float)
    if s.ndim != 1 or s.size < 1 or not np.all(np.isfinite(s)) or s.min() < 0 or s.max() > S:
        raise MeasurementError(f"s_markers must be K finite arc lengths in [0, {S:.4f}] m")
    if loads.n < 1:
        raise LoadError("marker_information needs at least one load component")
    if len(set(loads.c)) != 1:
        raise LoadError(f"marker_information needs one shared c, got {loads.c}")
    opts = replace(opts, c=float(loads.c[0]), estimate_c=False)
    prob, weights, params0 = get_problem(robot, q, loads.n, s, opts)
    sol = prob.model.solve(q, loads)
    x = prob.initial_x(sol.w, sol.params, prob.theta_from_loads(loads, S))
    y = prob.model.positions(sol, s)
    p = prob.pack(params0, y, np.ones(len(s)), weights, None, opts.c, 0.0, opts.marker_noise)
    J = prob.residual_jacobian(x, p)
    return J.T @ J


def marker_linearisation(
    robot: Robot,
    q: Configuration,
    loads: GaussianLoads,
    markers: Any,
    s_markers: Any = None,
    *,
    warm_w: np.ndarray | None = None,
    options: InverseOptions | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The markers' weighted residual at ``loads`` and its Jacobian: the linearised model.

    Parameters
    ----------
    robot, q
        Valid configuration.
    loads : GaussianLoads
        Where to linearise; ``c`` must be ``options.c`` (the NLP's fixed concentration).
    markers : array_like, shape (K, 3)
        Measured markers (m); NaN rows are missing (their residual and Jacobian rows are 0).
    s_markers : array_like, shape (K,), optional
        Marker arc lengths (m); default K evenly spaced on (0, S].
    warm_w : ndarray, optional
        Collocation unknowns of a forward solve at ``loads`` on the inverse mesh (skips it).
    options : InverseOptions, optional
        Noise level ``sigma``, mesh and ``directions``.

    Returns
    -------
    r : ndarray, shape (3K,)
        ``(p(s_k; loads) - y_k) / sigma``, marker by marker.
    J : ndarray, shape (3K, n_theta)
        ``d r / d theta`` with respect to the SI load parameters ``(ax, [ay], mu)`` (the states
        follow the loads through the model equations).
    """
    opts = options or InverseOptions()
    S = robot.length(q)
    y, s = check_markers(markers, s_markers, S)
    mask = (~np.isnan(y).any(axis=1)).astype(float)
    prob, weights, params0 = get_problem(robot, q, loads.n, s, opts)
    w = warm_w
    if w is None or np.shape(w) != (prob.nw,):
        w = prob.model.solve(q, loads).w
    x = prob.initial_x(w, prob.model.pack_params(q, loads), prob.theta_from_loads(loads, S))
    p = prob.pack(params0, y, mask, weights, None, opts.c, 0.0, opts.marker_noise)
    model_markers = np.asarray(prob._markers_fn(x, p)).T
    r = ((model_markers - np.nan_to_num(y)) * mask[:, None] / opts.marker_noise).reshape(-1)
    return r, prob.residual_jacobian(x, p)


def fit_tol_of(opts: InverseOptions) -> float:
    """RMS marker residual (m) below which a solution fits (see ``InverseOptions``)."""
    if opts.fit_tolerance is not None:
        return float(opts.fit_tolerance)
    return opts.fit_factor * opts.marker_noise


def _better(a: _Solved, b: _Solved) -> bool:
    if a.success != b.success:
        return a.success
    return a.objective < b.objective


def _clip_guess(g: GaussianLoads, S: float, opts: InverseOptions) -> GaussianLoads:
    lo, hi = opts.mu_bounds[0] * S, opts.mu_bounds[1] * S
    a = 0.999 * opts.amplitude_max
    return GaussianLoads(
        tuple(np.clip(g.ax, -a, a)),
        tuple(np.clip(g.ay, -a, a)) if opts.directions == "d1d2" else (0.0,) * g.n,
        tuple(np.clip(g.mu, lo, hi)),
        tuple(g.c) if opts.estimate_c else (opts.c,) * g.n,
    )


def _multistart(n: int, S: float, opts: InverseOptions) -> list[GaussianLoads]:
    grid = np.linspace(0.2, 0.8, 4) * S
    out = []
    for combo in itertools.combinations(grid, n):
        out.append(GaussianLoads((0.1,) * n, (0.0,) * n, tuple(combo), (opts.c,) * n))
    return out[:6]


def _solve_from(prob: InverseProblem, robot: Robot, q: Configuration, g: GaussianLoads,
                w: np.ndarray | None, p: np.ndarray, S: float, opts: InverseOptions,
                y: np.ndarray, mask: np.ndarray, newton_from: np.ndarray | None = None,
                warm: bool = False) -> _Solved | None:  # fmt: skip
    """Ipopt from the guess ``g``: states ``w`` if given (a forward solve at ``g``), else a
    forward solve at ``g`` started from ``newton_from`` (unknowns of a nearby solution)."""
    model = prob.model
    if w is not None and np.shape(w) != (prob.nw,):
        log.debug(
            "inverse: ignoring a warm w of shape %s (model has %d unknowns)", np.shape(w), prob.nw
        )
        w = None
    if w is None:
        if newton_from is not None and np.shape(newton_from) != (prob.nw,):
            newton_from = None
        try:
            sol = model.solve(q, g, warm=newton_from)
        except SolverError:
            sol = model.solve(q, g.scaled(0.0))
        w = sol.w
        params = sol.params
    else:
        params = model.pack_params(q, g)
    x0 = prob.initial_x(w, params, prob.theta_from_loads(g, S))
    res = prob.solve(x0, p, S, opts.c, y, mask, warm=warm)
    return res


def _make_estimate(prob: InverseProblem, robot: Robot, q: Configuration, best: _Solved,
                   loads: GaussianLoads, opts: InverseOptions, start: float, converged: bool,
                   tried: int) -> ForceEstimate:  # fmt: skip
    S = robot.length(q)
    s_grid = profile_grid(S)
    f_body = loads.profile(s_grid)
    model = prob.model
    from .collocation import CollocationSolution

    w = best.x[: prob.nw]
    params = model.pack_params(q, best.loads)
    shape = model.to_shape(
        CollocationSolution(w, params, model.s_points(params), 0.0, 0, 0, "", 0.0)
    )
    R = shape.frames(s_grid)
    f_world = np.einsum("kij,kj->ki", R[:, :, :2], f_body)
    cov = band = res_cov = None
    if opts.covariance and best.success:
        try:
            cov_unsorted = prob.laplace(best)
            order = np.argsort(best.loads.mu, kind="stable")
            n_blocks = prob.n_theta // prob.n
            perm = np.concatenate([b * prob.n + order for b in range(n_blocks)])
            cov = cov_unsorted[np.ix_(perm, perm)]
            band = profile_band(loads, cov, s_grid, opts)
            res_cov = resultant_covariance(loads, cov, s_grid, R, opts)
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as err:  # pragma: no cover
            log.warning("inverse: Laplace covariance failed: %s", err)
    # the NLP's objective is rho = (sigma / SIGMA_REF)^2 times the true one
    chi2 = 2.0 * best.objective / float(best.params[-1])  # includes the (small) penalty terms
    return ForceEstimate(
        s=s_grid,
        f_body=f_body,
        f_world=f_world,
        loads=loads,
        mode="ipopt",
        converged=converged,
        residual=best.rms,
        elapsed_s=time.perf_counter() - start,
        status=best.status if converged or not best.success else f"poor_fit: {best.status}",
        iterations=best.iterations,
        f_body_std=band,
        covariance=cov,
        markers_model=best.markers_model,
        ipopt_status=best.status,
        marker_noise=opts.marker_noise,
        resultant_cov=res_cov,
        extra={
            "starts": tried,
            "chi2": chi2,
            "n_free": prob.n_theta,
            "nlp_build_s": prob.build_s,
            "ipopt_success": bool(best.success),
            "fits": bool(best.rms <= fit_tol_of(opts)),
        },
    )


def profile_band(loads: GaussianLoads, cov: np.ndarray, s: np.ndarray,
                  opts: InverseOptions) -> np.ndarray:  # fmt: skip
    """One-sigma band of the body-frame profile from the parameter covariance (linearised)."""
    J = loads.profile_jacobian(s, opts.directions, with_c=opts.estimate_c)
    Jx, Jy = J[:, 0, :], J[:, 1, :]
    vx = np.einsum("ij,jk,ik->i", Jx, cov, Jx)
    vy = np.einsum("ij,jk,ik->i", Jy, cov, Jy)
    return np.sqrt(np.maximum(np.column_stack([vx, vy]), 0.0))


def resultant_covariance(loads: GaussianLoads, cov: np.ndarray, s: np.ndarray, frames: np.ndarray,
                         opts: InverseOptions) -> np.ndarray:  # fmt: skip
    """Covariance (3, 3) (N^2) of the world-frame resultant from the parameter covariance
    (linearised; ``frames (n, 3, 3)`` of the estimate at the profile arc lengths ``s``)."""
    from ctcr_est.metrics import resultant_force

    J = loads.profile_jacobian(s, opts.directions, with_c=opts.estimate_c)  # (n, 2, P)
    dF = np.einsum("kij,kjp->pki", frames[:, :, :2], J)  # (P, n, 3): world profile per theta
    G = resultant_force(s, dF).T  # (3, P)
    return G @ cov @ G.T


def _replace_elapsed(est: ForceEstimate, elapsed: float) -> ForceEstimate:
    import dataclasses

    return dataclasses.replace(est, elapsed_s=elapsed)

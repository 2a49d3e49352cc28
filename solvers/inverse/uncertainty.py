"""Uncertainty of the inverse problem's estimate: the Laplace (Gauss-Newton) covariance of the
load parameters, the profile band and the resultant's covariance it implies, and the
linearisation of the markers in the loads (:func:`marker_information`, the Fisher information;
:func:`marker_linearisation`, the residual and its Jacobian)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from ctcr_est._checks import check_markers
from ctcr_est.configuration import Configuration
from ctcr_est.errors import LoadError, MeasurementError
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot

from .nlp import InverseProblem, IpoptResult, get_problem
from .options import InverseOptions

__all__ = [
    "laplace_covariance",
    "marker_information",
    "marker_linearisation",
    "profile_band",
    "resultant_covariance",
]


def laplace_covariance(prob: InverseProblem, solved: IpoptResult) -> np.ndarray:
    """Gauss-Newton covariance of the SI load parameters (ax, [ay], mu, [c]) at a solution of
    ``prob``: ``(J^T J + Sigma_0^-1 + lambda I_amplitudes)^-1`` (a pseudo-inverse when
    singular), ``J`` from :meth:`InverseProblem.residual_jacobian`."""
    J_si = prob.residual_jacobian(solved.x, solved.params)
    p = solved.params
    prec0 = prob.param_block(p, "prec0").reshape(prob.n_theta, prob.n_theta, order="F")
    lam = float(
        prob.param_block(p, "tikhonov")[0]
    )  # the penalty and prior are in units of the true sigma
    n_amp = prob.n * (2 if prob.options.directions == "d1d2" else 1)
    H = J_si.T @ J_si + prec0
    H[np.arange(n_amp), np.arange(n_amp)] += lam
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(H)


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
    warm: np.ndarray | None = None,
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
    warm : ndarray, optional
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
    w = warm
    if w is None or np.shape(w) != (prob.nw,):
        w = prob.model.solve(q, loads).w
    x = prob.initial_x(w, prob.model.pack_params(q, loads), prob.theta_from_loads(loads, S))
    p = prob.pack(params0, y, mask, weights, None, opts.c, 0.0, opts.marker_noise)
    model_markers = prob.model_markers(x, p)
    r = ((model_markers - np.nan_to_num(y)) * mask[:, None] / opts.marker_noise).reshape(-1)
    return r, prob.residual_jacobian(x, p)

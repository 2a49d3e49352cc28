"""Gaussian-mixture force estimation from markers: one sparse NLP solved by Ipopt.

Decision variables: the collocation unknowns ``w`` of :mod:`solvers.collocation`, the positions
``P`` of the mesh-interval end points (dimensionless, length scale ``L_1``), and the load
parameters ``theta = (ax_1..ax_N, ay_1..ay_N, mu_1..mu_N)`` (N/m, N/m, and ``mu`` as a fraction
of ``S``); optionally ``c_1..c_N`` too (as ``c / C_REF``, ``C_REF = 1000 / m^2``). Constraints: the collocation equations and boundary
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
N, options) and cached; ``q``, the prior, the Tikhonov weight and the markers are parameters:
a marker is a Lagrange combination of its mesh interval's points, so the misfit of an interval's
markers is, exactly, that of ``d + 1`` residuals of those points (the QR factors of the markers'
weights and the markers projected on them, computed from the markers) plus a constant, and one
NLP serves every marker layout (``nlp.InverseProblem.pack``).

After the solve, the Gauss-Newton (Laplace) covariance of the load parameters is computed from the
implicit-function sensitivities of the marker positions, ``Cov = (J^T J / sigma^2 + lambda I / a^2
+ Sigma_0^-1)^-1``, scaled by ``chi^2 / dof`` when the marker misfit rejects the stated noise
(:func:`misfit_inflation`), and turned into a +/- 1 sigma band on the body-frame profile by
sampling it through the profile (:func:`sampled_profile_band`; ``InverseOptions.band``).

Cold start (no guess given): the linear response of the unloaded robot to a dictionary of
Gaussians on a grid of ``mu`` (one factorisation of the collocation Jacobian) gives a regularised
least-squares profile; its ``N`` largest peaks are the initial guess. If that solve fails or fits
poorly, a multi-start over a grid of ``mu`` follows. See :func:`estimate_loads`.

Modules: ``options`` (:class:`InverseOptions`, :func:`inverse_mesh`, :data:`SIGMA_REF`),
``nlp`` (:class:`InverseProblem`, :func:`get_problem`, :data:`PROBLEM_CACHE`), ``response``
(the linear response of the unloaded robot and the cold-start guess, :data:`RESPONSE_CACHE`),
``solve`` (:func:`estimate_loads`: starts, multi-start, N by BIC), ``uncertainty`` (Laplace
covariance, profile band, resultant covariance, marker information and linearisation).
"""

from __future__ import annotations

from .nlp import PROBLEM_CACHE, PROBLEM_CACHE_SIZE, InverseProblem, IpoptResult, get_problem
from .options import (
    MARKER_OFFSET,
    SIGMA_REF,
    InverseOptions,
    fit_tol_of,
    inverse_mesh,
    profile_grid,
)
from .response import (
    RESPONSE_CACHE,
    RESPONSE_CACHE_SIZE,
    linear_response_guess,
    unloaded_response,
)
from .solve import budget_clock, check_markers_suffice, estimate_loads, nlp_option_variants
from .uncertainty import (
    band_options,
    laplace_covariance,
    linear_profile_band,
    marker_information,
    marker_linearisation,
    misfit_inflation,
    misfit_rejects_noise,
    profile_band,
    profile_resultant_jacobian,
    resultant_covariance,
    resultant_jacobian,
    sampled_profile_band,
    sampled_uncertainty,
)

__all__ = [
    "InverseOptions",
    "InverseProblem",
    "IpoptResult",
    "PROBLEM_CACHE",
    "PROBLEM_CACHE_SIZE",
    "RESPONSE_CACHE",
    "RESPONSE_CACHE_SIZE",
    "MARKER_OFFSET",
    "SIGMA_REF",
    "band_options",
    "budget_clock",
    "check_markers_suffice",
    "estimate_loads",
    "fit_tol_of",
    "get_problem",
    "inverse_mesh",
    "laplace_covariance",
    "linear_profile_band",
    "linear_response_guess",
    "marker_information",
    "marker_linearisation",
    "misfit_inflation",
    "misfit_rejects_noise",
    "nlp_option_variants",
    "profile_band",
    "profile_grid",
    "profile_resultant_jacobian",
    "resultant_covariance",
    "resultant_jacobian",
    "sampled_profile_band",
    "sampled_uncertainty",
    "unloaded_response",
]

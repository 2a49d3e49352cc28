"""Options of the inverse problem (:class:`InverseOptions`), its default mesh
(:func:`inverse_mesh`), the noise scale of the NLP (:data:`SIGMA_REF`) and the profile grid."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ctcr_est.errors import ConfigurationError
from ctcr_est.estimate import N_PROFILE

from ..collocation import CollocationOptions

__all__ = ["MARKER_OFFSET", "SIGMA_REF", "InverseOptions", "fit_tol_of", "inverse_mesh",
           "profile_grid"]  # fmt: skip

SIGMA_REF = 1e-4
"""m: the marker-noise scale of the NLP's objective (see :class:`InverseProblem`)."""

MARKER_OFFSET = ("estimate", "select", "none")
"""The values of ``InverseOptions.marker_offset``."""


def inverse_mesh() -> CollocationOptions:
    """The default mesh of the inverse problem: Radau degree 5, one interval per segment,
    intervals at most 8 cm (see ``InverseOptions.collocation``; checked with
    ``benchmarks/inverse_speed.py --mesh-check``, figures in docs/benchmarks.md, "Design notes:
    solvers")."""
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
        values bias multi-peak estimates (docs/benchmarks.md, "Design notes: solvers").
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
    marker_offset : {"estimate", "select", "none"}
        A marker offset ``delta`` (m, base frame): one translation of every marker, a
        registration error of the tracker's frame (a load cannot move the clamped base, so it is
        told apart from the deflection, though for a load near the base only weakly).
        ``"estimate"``: fitted with the loads, reported as ``ForceEstimate.marker_offset``, the
        band and covariance those with it unknown (a fit is then exactly invariant to a shift
        of every marker). ``"select"`` (default): fitted with and without it, the smaller BIC
        kept (``extra["offset_bic"]``; twice the solves: on validation data equal or better
        than both others on every set). ``"none"``: the markers as given. See docs/hybrid.md,
        "The marker offset".
    offset_max : float
        Bound on every component of an estimated marker offset (m, at most 0.05).
    directions : {"d1d2", "d1"}
        Estimate both body components, or ``ax`` only (``ay = 0``).
    ipopt_tol : float
        Ipopt's ``tol`` on the dimensionless NLP (misfit in units of ``SIGMA_REF``); the default
        gives the marker residual and errors of 1e-8 (docs/benchmarks.md, "Design notes:
        solvers"); at most 0.1.
    constr_viol_tol : float
        Ipopt's ``constr_viol_tol``: the largest violation of the (dimensionless) model
        equations at a solution, whatever ``ipopt_tol`` (a loose optimality tolerance must not
        loosen the shape; at most 1e-3).
    max_iter : int
        Ipopt's ``max_iter``.
    max_time_s : float
        Wall-time budget (s) of one :func:`estimate_loads` call (every start and, with N free,
        every N) and Ipopt's ``max_wall_time`` of each solve. Spent, the call raises
        :class:`SolverError` (status ``"time_budget"``) saying what was tried. Waiting for the
        one-time compile of an NLP's derivatives (``solvers.compiled``, ``"wait"`` mode) does
        not count (``solvers.inverse.budget_clock``).
    covariance : bool
        Compute the Laplace covariance and the profile band.
    band : {"sampled", "linear"}
        How the Laplace covariance becomes the profile band: propagated through the profile by
        sampling (``solvers.inverse.sampled_profile_band``, the default), or linearised at the
        estimate (``linear_profile_band``: too narrow in the tails of an uncertain Gaussian).
    misfit_level : float
        Significance level of the marker chi-square above which the Laplace covariance is
        scaled by ``chi^2 / dof`` (``solvers.inverse.misfit_inflation``); 0 switches it off.
    band_samples : int
        Draws of the sampled band (64-65536; 256: 0.3-0.6 ms for N = 1-3).
    resultant_cov : {"sampled", "linear"}
        How the Laplace covariance becomes ``ForceEstimate.resultant_cov``: the second moment
        of the band's draws' resultants (``solvers.inverse.sampled_uncertainty``, the default),
        or linearised (``G cov G^T``: nearly singular along the backbone at a load, where the
        errors are larger than it says).
    band_width_std : float
        How well the fixed contact width ``c`` is known, as the standard deviation of ``log c``
        (with ``estimate_c`` off): the Laplace covariance, the band and ``resultant_cov`` treat
        every load's ``c`` as a nuisance parameter with the prior ``log c ~ N(log c,
        band_width_std^2)`` (``solvers.inverse.laplace_covariance``), so a contact wider or
        narrower than the fit's does not fall outside the band in the tails of its load. The
        estimate itself is unchanged. 0: the width taken as exact. Default 0.
    hessian : {"exact", "gauss-newton"}
        Ipopt's Hessian: the exact Hessian of the Lagrangian (default), or the objective's own
        (Gauss-Newton: positive semidefinite, exact only at a zero-residual fit, so with noisy
        markers Ipopt may cycle on multi-peak problems; docs/benchmarks.md, "Design notes:
        solvers").
    fit_factor : float
        Default ``fit_tolerance = fit_factor * sigma``.
    collocation : CollocationOptions
        The mesh of the NLP (default :func:`inverse_mesh`: Radau degree 5, one interval per
        segment up to 8 cm: markers within a micrometre of the shooting reference with fewer
        points than the forward model's default mesh, so each Ipopt iteration is cheaper;
        docs/benchmarks.md, "Design notes: solvers"). Warm starts (``warm``) must come from a
        model with the same mesh.
    """

    marker_noise: float = 1e-4
    fit_tolerance: float | None = None
    tikhonov: float = 1e-3
    amplitude_max: float = 3.0
    mu_bounds: tuple[float, float] = (0.01, 0.99)
    c: float = 1000.0
    estimate_c: bool = False
    c_bounds: tuple[float, float] = (100.0, 1e5)
    marker_offset: str = "select"
    offset_max: float = 5e-3
    directions: str = "d1d2"
    ipopt_tol: float = 1e-6
    constr_viol_tol: float = 1e-6
    max_iter: int = 200
    max_time_s: float = 20.0
    covariance: bool = True
    band: str = "sampled"
    band_samples: int = 256
    resultant_cov: str = "sampled"
    band_width_std: float = 0.0
    misfit_level: float = 0.01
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

        for name in ("marker_noise", "amplitude_max", "c", "ipopt_tol", "constr_viol_tol",
                     "fit_factor", "max_time_s", "offset_max"):  # fmt: skip
            positive(name)
        if self.offset_max > 0.05:
            raise ConfigurationError(
                f"InverseOptions.offset_max must be <= 0.05 m, got {self.offset_max!r}"
            )
        if self.marker_offset not in MARKER_OFFSET:
            raise ConfigurationError(
                f"InverseOptions.marker_offset must be one of {MARKER_OFFSET}, "
                f"got {self.marker_offset!r}"
            )
        bw = self.band_width_std
        if (
            isinstance(bw, bool)
            or not isinstance(bw, (int, float))
            or not (math.isfinite(bw) and 0 <= bw <= 3)
        ):
            raise ConfigurationError(
                f"InverseOptions.band_width_std must be in [0, 3] (sd of log c), got {bw!r}"
            )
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
        if not (
            isinstance(self.misfit_level, (int, float))
            and not isinstance(self.misfit_level, bool)
            and 0.0 <= self.misfit_level < 1.0
        ):
            raise ConfigurationError(
                f"InverseOptions.misfit_level must be in [0, 1), got {self.misfit_level!r}"
            )
        if self.band not in ("sampled", "linear"):
            raise ConfigurationError(
                f"InverseOptions.band must be 'sampled' or 'linear', got {self.band!r}"
            )
        if self.resultant_cov not in ("sampled", "linear"):
            raise ConfigurationError(
                f"InverseOptions.resultant_cov must be 'sampled' or 'linear', got "
                f"{self.resultant_cov!r}"
            )
        if (
            isinstance(self.band_samples, bool)
            or not isinstance(self.band_samples, int)
            or not 64 <= self.band_samples <= 65536
        ):
            raise ConfigurationError(
                f"InverseOptions.band_samples must be an int in [64, 65536], "
                f"got {self.band_samples!r}"
            )
        if self.ipopt_tol > 0.1:
            raise ConfigurationError(
                "InverseOptions.ipopt_tol must be <= 0.1 (an optimality error in marker sigmas; "
                f"a loose one returns the start as the answer), got {self.ipopt_tol!r}"
            )
        if self.constr_viol_tol > 1e-3:
            raise ConfigurationError(
                "InverseOptions.constr_viol_tol must be <= 1e-3 (the model equations, "
                f"dimensionless), got {self.constr_viol_tol!r}"
            )
        if not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ConfigurationError(f"InverseOptions.max_iter must be >= 1, got {self.max_iter!r}")
        if not isinstance(self.collocation, CollocationOptions):
            raise ConfigurationError("InverseOptions.collocation must be CollocationOptions")
        if self.collocation.scheme != "radau":
            raise ConfigurationError("the inverse problem supports the 'radau' scheme only")

    @property
    def estimate_offset(self) -> bool:
        """Whether the NLP has the marker offset as unknowns (``marker_offset="estimate"``;
        ``"select"`` solves both NLPs, see :func:`solvers.inverse.estimate_loads`)."""
        return self.marker_offset == "estimate"

    @property
    def build_key(self) -> tuple[Any, ...]:
        """The fields fixed in a built NLP."""
        return (
            self.amplitude_max,
            self.mu_bounds,
            self.estimate_c,
            self.c_bounds,
            self.estimate_offset,  # "select" and "none" build the same NLP
            self.offset_max if self.estimate_offset else None,
            self.directions,
            self.ipopt_tol,
            self.constr_viol_tol,
            self.max_iter,
            self.max_time_s,
            self.hessian,
        )


def profile_grid(S: float) -> np.ndarray:
    """The 50 profile arc lengths ``linspace(0, S, 50)`` (m)."""
    return np.linspace(0.0, S, N_PROFILE)


def fit_tol_of(opts: InverseOptions) -> float:
    """RMS marker residual (m) below which a solution fits (see ``InverseOptions``)."""
    if opts.fit_tolerance is not None:
        return float(opts.fit_tolerance)
    return opts.fit_factor * opts.marker_noise

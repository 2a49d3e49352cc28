"""``ForceEstimate``: what every estimator (learned, optimisation, hybrid) returns."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._io import atomic_savez
from .loads import GaussianLoads
from .metrics import force_centroid, resultant_force

__all__ = ["ForceEstimate", "N_PROFILE"]

N_PROFILE = 50
"""Points of every force profile: ``f_body (N_PROFILE, 2)`` on ``linspace(0, S, N_PROFILE)``
(the seed paper's 50 samples along the backbone). The one definition; every module imports it."""


@dataclass(frozen=True)
class ForceEstimate:
    """A force profile estimated from markers.

    Attributes
    ----------
    s : ndarray, shape (50,)
        Profile arc lengths ``linspace(0, S, 50)`` (m).
    f_body : ndarray, shape (50, 2)
        Body-frame force density (N/m).
    f_world : ndarray, shape (50, 3)
        World-frame force density ``R(s) [fx, fy, 0]`` (N/m).
    loads : GaussianLoads or None
        The Gaussian mixture, when the estimator produced one (optimisation, hybrid).
    mode : str
        ``"ddca"``, ``"mlp"``, ``"ipopt"``, ``"hybrid"`` or ``"baseline"``.
    converged : bool
        The optimisation converged (always True for a purely learned estimate); for hybrid,
        False means the learned estimate was returned instead (see ``status``).
    residual : float
        RMS marker residual (m): root mean square over the used markers of the distance between
        measured and model-predicted positions. NaN only when no forward model was evaluated.
    elapsed_s : float
        Wall time of the estimate (s).
    status : str
        Solver status (Ipopt's return status, or ``"learned"``, ``"fallback: ..."``).
    iterations : int
        Solver iterations (0 for learned estimates).
    f_body_std : ndarray, shape (50, 2), optional
        One-sigma band of ``f_body`` (N/m) from the Laplace covariance, when available.
    covariance : ndarray, shape (P, P), optional
        Covariance of the packed load parameters ``loads.to_vector(include_c=False)``; with
        ``InverseOptions.band_width_std > 0`` of ``loads.to_vector(include_c=True)`` (the
        contact widths as nuisance parameters, ``P`` larger by the number of loads).
    markers_model : ndarray, shape (K, 3), optional
        Model-predicted marker positions (m).
    outside_domain : tuple of str
        Why the input lies outside the learned model's training domain (configuration out of
        range, more missing markers than trained, deflections beyond the training ones); empty
        when inside, or when no learned model took part.
    prior : str
        How the hybrid mode used the learned estimate: ``"kept"`` (the MAP estimate with the
        DDCA prior at its default weight), ``"weakened"`` (the markers' evidence contradicted
        the prior in some directions: its covariance was scaled up there), ``"dropped"`` (the prior
        was contradicted outright: a prior-free fit), ``"fallback"`` (Ipopt failed or fitted
        worse: the DDCA estimate is returned, ``converged`` False); ``""`` for other modes.
    prior_scale : float
        Largest factor on the hybrid prior's covariance over its directions (the default
        ``EstimatorOptions.prior_scale`` when kept, inf when dropped; NaN for other modes).
    prior_statistic : float
        The largest likelihood-ratio statistic of the prior check over the prior's directions
        (hybrid; NaN otherwise).
    marker_noise : float
        Marker noise sigma (m) the optimisation weighted the markers with: the stated one, or
        in the hybrid mode larger when the markers' evidence shows a misfit no load explains
        (see ``Estimator``); NaN for learned estimates.
    ipopt_status : str
        Ipopt's return status of the optimisation (ipopt, hybrid, also after a fallback).
    resultant_cov : ndarray, shape (3, 3), optional
        Laplace covariance of ``resultant`` (N^2), when the optimisation computed one: from
        the band's posterior draws (``InverseOptions.resultant_cov = "sampled"``, the default;
        ``solvers.inverse.sampled_uncertainty``); hybrid with the learned profile fused in: of
        the fused resultant, see ``ctcr_est.hybrid.HybridRefiner.fuse``.
    resultant_jacobian : ndarray, shape (3, P), optional
        Derivative of the load mixture's world-frame resultant (N) with respect to the load
        parameters of ``covariance`` (SI units; with ``band_width_std > 0`` the contact widths
        too), the frames' turning included: ``G covariance G^T`` is the linearised
        ``resultant_cov`` (ipopt, hybrid; None otherwise).
    ddca_residual : float
        RMS marker residual (m) of the forward solve of the mixture fitted to the learned
        profile (hybrid, and ddca with ``ddca_frames="fit"``); NaN when not computed.
    uncertainty : str
        Where ``f_body_std`` comes from: ``"network"`` (the learned model's uncertainty head, per
        sample), ``"validation"`` (the checkpoint's validation residual spread, the same for
        every sample), ``"laplace"`` (the optimisation's Laplace band), ``"fused"`` (the hybrid:
        the Laplace band and the learned sigma combined, see ``ctcr_est.hybrid.HybridRefiner.fuse``) or ``""``.
    ipopt_success : bool
        Ipopt reported success for the returned solution (ipopt, hybrid; False otherwise).
    fits : bool
        The solution's marker residual is within the fit tolerance
        (``InverseOptions.fit_tolerance``; ipopt, hybrid; False otherwise).
    objective : float
        The optimisation's objective in chi^2 units: the marker chi^2 plus the penalty and
        prior terms (the posterior's -2 log density up to a constant; ipopt, hybrid; NaN
        otherwise). Compares solutions of one problem.
    n_free : int
        Free parameters the optimisation fitted to the markers: the load parameters, plus 3
        for an estimated marker offset (0 for learned estimates).
    marker_offset : ndarray, shape (3,), optional
        The marker offset the optimisation estimated with the loads (m, base frame; the
        markers are the model's plus it), see ``EstimatorOptions.marker_offset`` /
        ``InverseOptions.marker_offset``; None when not estimated (or not kept by "select").
    rejected_markers : tuple of int
        Markers the chord test dropped before the estimate (indices; treated as missing): no
        backbone could carry them (``EstimatorOptions.marker_gate``, :mod:`ctcr_est.outliers`).
    extra : dict
        Method-specific diagnostics.
    """

    s: np.ndarray
    f_body: np.ndarray
    f_world: np.ndarray
    loads: GaussianLoads | None
    mode: str
    converged: bool
    residual: float
    elapsed_s: float
    status: str = ""
    iterations: int = 0
    f_body_std: np.ndarray | None = None
    covariance: np.ndarray | None = None
    markers_model: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    outside_domain: tuple[str, ...] = ()
    prior: str = ""
    ddca_residual: float = float("nan")
    uncertainty: str = ""
    prior_scale: float = float("nan")
    prior_statistic: float = float("nan")
    ipopt_status: str = ""
    marker_noise: float = float("nan")
    resultant_cov: np.ndarray | None = None
    resultant_jacobian: np.ndarray | None = None
    ipopt_success: bool = False
    fits: bool = False
    objective: float = float("nan")
    n_free: int = 0
    marker_offset: np.ndarray | None = None
    rejected_markers: tuple[int, ...] = ()

    @property
    def resultant(self) -> np.ndarray:
        """World-frame resultant of the distributed force (N), shape (3,)."""
        return resultant_force(self.s, self.f_world)

    @property
    def centroid(self) -> float:
        """Arc length of the force centroid (m); NaN for a zero profile."""
        return float(force_centroid(self.s, self.f_world))

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write every array (and the loads, status, mode as JSON) to ``path`` (.npz), atomically."""
        arrays: dict[str, Any] = {
            "s": self.s,
            "f_body": self.f_body,
            "f_world": self.f_world,
            "residual": np.array(self.residual),
            "elapsed_s": np.array(self.elapsed_s),
            "converged": np.array(self.converged),
            "resultant": self.resultant,
            "centroid": np.array(self.centroid),
        }
        for name in (
            "f_body_std",
            "covariance",
            "markers_model",
            "resultant_cov",
            "resultant_jacobian",
            "marker_offset",
        ):
            value = getattr(self, name)
            if value is not None:
                arrays[name] = value
        info = {
            "mode": self.mode,
            "status": self.status,
            "iterations": self.iterations,
            "loads": self.loads.to_dict() if self.loads is not None else None,
            "outside_domain": list(self.outside_domain),
            "prior": self.prior,
            "ddca_residual": _finite_or_none(self.ddca_residual),
            "uncertainty": self.uncertainty,
            "prior_scale": _finite_or_none(self.prior_scale),
            "prior_statistic": _finite_or_none(self.prior_statistic),
            "ipopt_status": self.ipopt_status,
            "marker_noise": _finite_or_none(self.marker_noise),
            "ipopt_success": self.ipopt_success,
            "fits": self.fits,
            "objective": _finite_or_none(self.objective),
            "n_free": self.n_free,
            "rejected_markers": list(self.rejected_markers),
        }
        arrays["info_json"] = np.array(json.dumps(info))
        return atomic_savez(path, **arrays)


def _finite_or_none(value: float) -> float | str | None:
    """A float for JSON: finite as is, inf as ``"inf"``, NaN as None."""
    if math.isnan(value):
        return None
    return value if math.isfinite(value) else ("inf" if value > 0 else "-inf")

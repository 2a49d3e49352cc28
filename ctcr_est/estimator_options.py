"""``EstimatorOptions``: the options of :class:`ctcr_est.Estimator` (one frozen dataclass)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import ConfigurationError

__all__ = ["MARKER_OFFSET_CHOICES", "EstimatorOptions"]

MARKER_OFFSET_CHOICES = ("auto", "estimate", "select", "none")
"""The values of ``EstimatorOptions.marker_offset``."""


@dataclass(frozen=True)
class EstimatorOptions:
    """Options of the :class:`Estimator`.

    Attributes
    ----------
    n_loads : int, optional
        Number of Gaussians for the optimisation; None: from the DDCA peaks (hybrid) or by BIC
        over 1..max_loads (ipopt).
    max_loads : int
        Largest N considered.
    cascade : int or {"deepest", "best_fit"}
        Which DDCA output is reported (and seeds the hybrid mode).
    marker_noise : float
        Marker noise sigma (m) for the optimisation's misfit weighting.
    peak_threshold : float
        A DDCA profile peak is significant when its magnitude is at least this fraction of the
        largest one.
    max_missing : int
        Most missing markers a network trained without them tolerates (filled by interpolation).
        A model with the ``"masked"`` encoding (the shipped one) takes missing markers as input
        instead: it warns when more are missing than in its training data and refuses more
        than half of them.
    prior_scale : float or tuple of float
        Multiplies the prior covariance of the hybrid mode (1 = as learned; larger = weaker);
        a tuple gives one factor per number of loads N (entry N - 1; the last one for larger N).
        It is the default weight the markers' evidence may weaken further (see
        ``docs/hybrid.md``). Default ``(16, 4, 8)``: with one load the markers carry more
        information on the resultant than the network (how it was chosen: ``docs/hybrid.md``,
        "Design notes").
    prior_amplitude_std, prior_mu_std : float
        Widest the hybrid prior may be: amplitudes within this many N/m, peak locations within
        this many m of the DDCA mixture (a floor on the prior precision, so overlapping
        Gaussians cannot slide along a flat valley). Defaults 3 N/m and 0.05 m
        (``docs/hybrid.md``, "Design notes").
    prior_covariance : {"network", "validation"}
        The learned profile's error covariance the hybrid prior is mapped from: the uncertainty
        head's sigma of the frame with the validation residuals' correlation (``"network"``;
        models without a head use the other), or the checkpoint's validation residual second
        moment, the same for every frame.
    hybrid_fusion : bool
        Combine the hybrid's MAP profile with the learned one point by point by their
        precisions (:meth:`Estimator._fuse`; only when the prior was kept); False returns the
        MAP mixture's profile.
    prior_scale_min : float, optional
        Smallest prior covariance factor the markers' evidence may choose (a prior stronger
        than ``prior_scale`` when the markers' innovations are small); None: never below
        ``prior_scale``.
    prior_conflict : float
        Significance level of the test that weakens the prior (see
        :meth:`Estimator._prior_weight`): a correct prior is weakened in about this fraction of
        frames (Bonferroni over the prior's directions: each direction's likelihood ratio is
        compared with the chi^2(1) point at ``prior_conflict / p``). Default 0.01.
    prior_drop_scale : float
        Prior covariance factor at which the prior counts as contradicted: the evidence still
        rising there drops it (a prior-free fit from the DDCA start and from the cold start,
        the lower marker misfit kept).
    c : float
        Concentration (1/m^2) of the fitted Gaussians.
    ddca_frames : {"unloaded", "fit"}
        How a DDCA estimate gets its world-frame profile and marker residual: the frames of the
        unloaded robot at ``q`` (fast, cached per ``q``; residual NaN) or a forward solve of the
        fitted mixture (a few ms; gives the marker residual).
    marker_offset : {"auto", "estimate", "select", "none"}
        Whether the optimisation fits a marker offset with the loads: one translation of every
        marker, a registration error of the tracker's frame (``InverseOptions.marker_offset``;
        reported as ``ForceEstimate.marker_offset``). ``"auto"`` (default): ``"estimate"`` in
        the hybrid mode (its learned prior tells the offset from a load near the base),
        ``"select"`` in the ipopt mode (with and without it, by BIC). See docs/hybrid.md, "The
        marker offset".
    marker_gate : float, optional
        Slack (m) of the chord test that drops outlier markers before any estimate: a marker
        farther from its neighbour than their arc-length difference plus this cannot lie on
        the backbone (a tracker's ghost, a swapped label) and is treated as missing (reported
        in ``ForceEstimate.rejected_markers``; :mod:`ctcr_est.outliers`). Default 10 mm
        (marker mounting, noise); None keeps every marker.
    max_time_s : float
        Wall-time budget (s) of one optimisation estimate (``"ipopt"``: every start and N;
        ``"hybrid"``: every Ipopt solve of the refinement). Spent, :meth:`Estimator.estimate`
        raises :class:`SolverError` (status ``"time_budget"``) saying what was tried.
    band_width_std : float
        How well the contact width ``c`` is known, as the standard deviation of ``log c``:
        ``"ipopt"`` and ``"hybrid"`` bands and ``resultant_cov`` then hold the contact width as
        a nuisance parameter (``InverseOptions.band_width_std``; the estimate is unchanged).
        0 (default): ``c`` taken as exact. About 0.5 for contacts whose width is known only
        within a factor of 2-3 (``docs/hybrid.md``, "The contact width").
    """

    n_loads: int | None = None
    max_loads: int = 3
    cascade: int | str = "deepest"
    marker_noise: float = 1e-4
    peak_threshold: float = 0.2
    max_missing: int = 2
    prior_scale: float | tuple[float, ...] = (16.0, 4.0, 8.0)
    prior_amplitude_std: float = 3.0
    prior_mu_std: float = 0.05
    prior_covariance: str = "validation"
    hybrid_fusion: bool = True
    prior_scale_min: float | None = None
    prior_conflict: float = 0.01
    prior_drop_scale: float = 1e4
    c: float = 1000.0
    ddca_frames: str = "unloaded"
    marker_offset: str = "auto"
    max_time_s: float = 20.0
    marker_gate: float | None = 0.01
    band_width_std: float = 0.0

    def __post_init__(self) -> None:
        if self.n_loads is not None and (not isinstance(self.n_loads, int) or self.n_loads < 1):
            raise ConfigurationError(
                f"n_loads must be None or an integer >= 1, got {self.n_loads!r}"
            )
        if not isinstance(self.max_loads, int) or not 1 <= self.max_loads <= 7:
            raise ConfigurationError(
                f"max_loads must be an integer in 1..7, got {self.max_loads!r}"
            )
        if not (isinstance(self.cascade, int) or self.cascade in ("deepest", "best_fit")):
            raise ConfigurationError(
                f"cascade must be an index, 'deepest' or 'best_fit', got {self.cascade!r}"
            )
        bw = self.band_width_std
        if (
            isinstance(bw, bool)
            or not isinstance(bw, (int, float))
            or not (math.isfinite(bw) and 0 <= bw <= 3)
        ):
            raise ConfigurationError(f"band_width_std must be in [0, 3] (sd of log c), got {bw!r}")
        for name in ("marker_noise", "c", "prior_amplitude_std", "prior_mu_std",
                     "prior_drop_scale", "max_time_s"):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) and v > 0):  # fmt: skip
                raise ConfigurationError(f"{name} must be > 0, got {v!r}")
        scales = self.prior_scale if isinstance(self.prior_scale, tuple) else (self.prior_scale,)
        if not scales or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
            for v in scales
        ):
            raise ConfigurationError(
                f"prior_scale must be > 0 or a non-empty tuple of values > 0, got "
                f"{self.prior_scale!r}"
            )
        if not 0 < self.peak_threshold < 1:
            raise ConfigurationError(
                f"peak_threshold must be in (0, 1), got {self.peak_threshold!r}"
            )
        if not isinstance(self.max_missing, int) or self.max_missing < 0:
            raise ConfigurationError(
                f"max_missing must be an integer >= 0, got {self.max_missing!r}"
            )
        if not (isinstance(self.prior_conflict, (int, float)) and 0.0 <= self.prior_conflict < 1.0):
            raise ConfigurationError(
                f"prior_conflict must be a significance level in [0, 1), got {self.prior_conflict!r}"
            )
        if self.marker_offset not in MARKER_OFFSET_CHOICES:
            raise ConfigurationError(
                f"marker_offset must be one of {MARKER_OFFSET_CHOICES}, got {self.marker_offset!r}"
            )
        if not isinstance(self.hybrid_fusion, bool):
            raise ConfigurationError(
                f"hybrid_fusion must be True or False, got {self.hybrid_fusion!r}"
            )
        if self.prior_covariance not in ("network", "validation"):
            raise ConfigurationError(
                f"prior_covariance must be 'network' or 'validation', got {self.prior_covariance!r}"
            )
        if self.prior_scale_min is not None and not (
            isinstance(self.prior_scale_min, (int, float))
            and math.isfinite(self.prior_scale_min)
            and self.prior_scale_min > 0
        ):
            raise ConfigurationError(
                f"prior_scale_min must be None or > 0, got {self.prior_scale_min!r}"
            )
        if self.marker_gate is not None and not (
            isinstance(self.marker_gate, (int, float))
            and not isinstance(self.marker_gate, bool)
            and math.isfinite(self.marker_gate)
            and self.marker_gate >= 0
        ):
            raise ConfigurationError(
                f"marker_gate must be None or a length >= 0 (m), got {self.marker_gate!r}"
            )
        if self.ddca_frames not in ("unloaded", "fit"):
            raise ConfigurationError(
                f"ddca_frames must be 'unloaded' or 'fit', got {self.ddca_frames!r}"
            )

    def marker_offset_for(self, mode: str) -> str:
        """``InverseOptions.marker_offset`` for the estimator mode ``mode`` (``"auto"``
        resolved: ``"estimate"`` for the hybrid, ``"select"`` for ipopt)."""
        if self.marker_offset != "auto":
            return self.marker_offset
        return "estimate" if mode == "hybrid" else "select"

    def prior_scale_for(self, n_loads: int) -> float:
        """The prior covariance factor for ``n_loads`` Gaussians (see ``prior_scale``)."""
        if not isinstance(self.prior_scale, tuple):
            return float(self.prior_scale)
        return float(self.prior_scale[min(n_loads, len(self.prior_scale)) - 1])

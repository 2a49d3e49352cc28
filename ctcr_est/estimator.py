"""``Estimator``: one object for real-time (DDCA), hybrid (DDCA -> Ipopt) and optimisation modes.

* ``mode="ddca"`` — the learned network alone (sub-millisecond). Which cascade is reported is
  selectable: the deepest (default), a given index, or ``"best_fit"``: the cascade whose profile,
  fitted by a Gaussian mixture and put through the forward model, reproduces the markers best
  (the seed paper's "choose the correct layer").
* ``mode="hybrid"`` — the DDCA profile gives the initial Gaussian parameters (peak picking and a
  least-squares fit of the mixture to the profile; N from the number of significant peaks unless
  given), one forward collocation solve gives the initial state trajectory, and Ipopt refines it
  with the DDCA estimate as a Gaussian **prior** (its covariance mapped from the checkpoint's
  validation residual covariance): a MAP estimate. The prior is **robust**: before the solve,
  the markers' evidence, linearised at the DDCA mixture, chooses how much the prior and the
  markers count (:meth:`Estimator._prior_weight`): a prior the markers contradict is
  *weakened* (its covariance scaled up) or *dropped* (a prior-free fit from the DDCA start and
  from the cold start, the lower misfit kept), and a misfit no load can explain (a registration
  offset) inflates the marker noise instead of turning into forces. A start that does not fit
  the markers gets a second, cold start (the lower posterior objective wins). With the prior
  kept, the returned profile combines the MAP mixture's and the learned one point by point by
  their precisions (:meth:`Estimator._fuse`). If Ipopt fails or
  ends with a larger marker residual than the DDCA mixture, the DDCA estimate is returned with
  ``converged=False`` and the status says why. See ``docs/hybrid.md``.
* ``mode="ipopt"`` — the optimisation alone with its cold-start strategy (no checkpoint).

Missing markers (NaN rows): Ipopt simply leaves them out. A network trained with the
``"masked"`` encoding (the shipped workspace model) takes them as input (a mask it was trained
with); it refuses more than half of the markers missing. Older networks need every marker, so
up to ``max_missing`` missing markers are filled by interpolating the measured ones along the
arc length (a cubic through the four nearest known points, the base point included); more raise
:class:`MeasurementError`.

Inputs outside the checkpoint's training domain (``learn.domain``: a configuration out of range,
more missing markers than trained, a marker whose deflection from the unloaded shape is far
beyond the training deflections, as markers in mm or a registration error give) still get an
estimate; a warning is logged once per kind and ``extra["outside_domain"]`` (and, for
configurations, ``extra["extrapolation"]``) says why. Configurations that are invalid for the
robot raise.

A network with an uncertainty head (``learn.fit_uncertainty``) gives ``f_body_std`` per estimate
(``extra["uncertainty"] == "network"``), and the tracker uses it as the frame's measurement
noise; otherwise ``f_body_std`` is the checkpoint's validation residual spread. A checkpoint with
a kinematics table (``ctcr_est.kinematics_table``) serves the unloaded markers without a
collocation solve when q changes.

Every result says, as typed fields of :class:`ForceEstimate`, which path produced it:
``outside_domain`` (the reasons above), ``uncertainty`` (``"network"``, ``"validation"`` or
``"laplace"``), and for the hybrid ``prior`` (``"kept"``, ``"weakened"``, ``"dropped"`` or
``"fallback"``), ``prior_scale``, ``prior_statistic``, ``marker_noise``, ``ipopt_status`` and
``ddca_residual`` (the learned mixture's own marker misfit).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._checks import check_marker_reach, check_markers, real_array
from .configuration import Configuration
from .errors import (
    CheckpointMismatchError,
    ConfigurationError,
    CtcrError,
    MeasurementError,
    SolverError,
)
from .estimate import N_PROFILE, ForceEstimate
from .loads import GaussianLoads
from .robot import Robot

__all__ = ["Estimator", "EstimatorOptions", "fit_mixture", "MODES", "PRETRAINED"]

log = logging.getLogger(__name__)

MODES = ("ddca", "hybrid", "ipopt")
PRETRAINED = {"paper_2tube": "paper_2tube_ddca.safetensors"}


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
        ``docs/hybrid.md``). Default ``(16, 4, 8)``, chosen on validation sets (scenario 2,
        0.1 mm noise, seeds 2801..2803): with one load the markers carry more information on
        the resultant than the network, so a weaker prior wins.
    prior_amplitude_std, prior_mu_std : float
        Widest the hybrid prior may be: amplitudes within this many N/m, peak locations within
        this many m of the DDCA mixture (a floor on the prior precision, so overlapping
        Gaussians cannot slide along a flat valley). Defaults 3 N/m and 0.05 m, chosen on the
        same validation sets together with ``prior_scale`` (1 N/m and 0.02 m gave a 12 % higher
        N = 1 and a 5 % higher N = 3 resultant error there).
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
    max_time_s : float
        Wall-time budget (s) of one optimisation estimate (``"ipopt"``: every start and N;
        ``"hybrid"``: every Ipopt solve of the refinement). Spent, :meth:`Estimator.estimate`
        raises :class:`SolverError` (status ``"time_budget"``) saying what was tried.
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
    max_time_s: float = 20.0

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
        if self.ddca_frames not in ("unloaded", "fit"):
            raise ConfigurationError(
                f"ddca_frames must be 'unloaded' or 'fit', got {self.ddca_frames!r}"
            )

    def prior_scale_for(self, n_loads: int) -> float:
        """The prior covariance factor for ``n_loads`` Gaussians (see ``prior_scale``)."""
        if not isinstance(self.prior_scale, tuple):
            return float(self.prior_scale)
        return float(self.prior_scale[min(n_loads, len(self.prior_scale)) - 1])


def fit_mixture(
    s: np.ndarray,
    profile: np.ndarray,
    n_loads: int | None = None,
    *,
    c: float = 1000.0,
    max_loads: int = 3,
    threshold: float = 0.2,
    S: float | None = None,
    noise_var: np.ndarray | None = None,
) -> GaussianLoads:
    """Gaussian mixture fitted to a sampled body-frame profile.

    Peaks of ``|f|`` (local maxima, strongest first) give the initial locations, then amplitudes
    and locations are refined by a few Gauss-Newton steps on the profile misfit. The number of
    components is ``n_loads`` if given; else, with ``noise_var`` (the variance of the profile
    samples), the N in 1..max_loads with the smallest BIC ``chi^2 + 3 N ln(2 n)``; else the number
    of peaks at least ``threshold`` of the largest.

    Parameters
    ----------
    s : ndarray, shape (n,)
        Arc lengths (m).
    profile : ndarray, shape (n, 2)
        Body-frame force density (N/m).
    n_loads : int, optional
    c : float
        Concentration of every component (1/m^2).
    S : float, optional
        Robot length (m); locations are kept inside ``(0.01 S, 0.99 S)``.
    noise_var : ndarray, shape (n, 2), optional
        Variance of the profile samples ((N/m)^2), e.g. a learned model's validation residual.

    Returns
    -------
    GaussianLoads
    """
    s = np.asarray(s, dtype=float)
    f = np.asarray(profile, dtype=float)
    S = float(S if S is not None else s[-1])
    lo, hi = 0.01 * S, 0.99 * S
    s_f = np.linspace(s[0], s[-1], 8 * len(s))
    f_f = np.column_stack([np.interp(s_f, s, f[:, k]) for k in range(2)])
    mag_f = np.linalg.norm(f_f, axis=1)
    peaks = [
        i for i in range(1, len(mag_f) - 1) if mag_f[i] >= mag_f[i - 1] and mag_f[i] > mag_f[i + 1]
    ]
    peaks.sort(key=lambda i: -mag_f[i])
    top = float(mag_f.max()) if mag_f.size else 0.0

    def fit(n: int) -> tuple[GaussianLoads, float]:
        mu = [float(np.clip(s_f[i], lo, hi)) for i in peaks[:n]]
        while len(mu) < n:
            grid = np.sort(np.array(mu + [lo, hi]))
            gap = int(np.argmax(np.diff(grid)))
            mu.append(float(0.5 * (grid[gap] + grid[gap + 1])))
        mu_arr = np.array(mu)
        for _ in range(5):  # variable projection: amplitudes in closed form, Gauss-Newton on mu
            G = np.exp(-c * (s[:, None] - mu_arr[None, :]) ** 2)
            amps = np.linalg.lstsq(G, f, rcond=None)[0]
            r = (G @ amps - f).reshape(-1)
            dG = G * 2 * c * (s[:, None] - mu_arr[None, :])
            Jmu = (dG[:, :, None] * amps[None, :, :]).transpose(0, 2, 1).reshape(-1, n)
            step = np.linalg.lstsq(Jmu, -r, rcond=None)[0]
            mu_arr = np.clip(mu_arr + np.clip(step, -0.02, 0.02), lo, hi)
        G = np.exp(-c * (s[:, None] - mu_arr[None, :]) ** 2)
        amps = np.linalg.lstsq(G, f, rcond=None)[0]
        resid = G @ amps - f
        chi2 = (
            float(np.sum(resid**2 / noise_var))
            if noise_var is not None
            else float(np.sum(resid**2))
        )
        order = np.argsort(mu_arr)
        loads = GaussianLoads(
            tuple(amps[order, 0]), tuple(amps[order, 1]), tuple(mu_arr[order]), (float(c),) * n
        )
        return loads, chi2

    if n_loads is not None:
        return fit(n_loads)[0]
    if noise_var is not None:
        best = None
        for n in range(1, max_loads + 1):
            loads, chi2 = fit(n)
            bic = chi2 + 3 * n * math.log(f.size)
            if best is None or bic < best[0]:
                best = (bic, loads)
        return best[1] if best is not None else fit(1)[0]
    significant = [i for i in peaks if mag_f[i] >= threshold * top] if top > 0 else []
    return fit(max(1, min(len(significant), max_loads)))[0]


def _uncertainty_kind(extra: dict[str, Any], f_std: Any) -> str:
    """``ForceEstimate.uncertainty`` of a learned estimate."""
    if extra.get("uncertainty") == "network":
        return "network"
    return "validation" if f_std is not None else ""


@dataclass(frozen=True)
class _MixtureFit:
    """The Gaussian mixture fitted to a learned profile and its forward solve: ``loads``, the
    RMS marker residual (m), the frames on the profile grid ``(50, 3, 3)`` and the collocation
    unknowns ``w`` of the solve (the hybrid's warm start; None when the solver gave none)."""

    loads: GaussianLoads
    residual: float
    frames: np.ndarray
    w: np.ndarray | None


class _AtQ:
    """What the estimator needs at one configuration, computed once per q.

    ``q`` checked for the robot and as ``vector (2m,)``, ``S`` (m), ``s_grid (50,)`` (m), the
    extrapolation messages, and lazily: the unloaded frames on the grid ``(50, 3, 3)`` and the
    unloaded markers, frames and response operator ``(p0 (K, 3), R0 (K, 3, 3), M or None)`` at
    the default marker layout.
    """

    __slots__ = ("q", "S", "s_grid", "extrapolation", "vector", "frames", "reference", "_s")

    def __init__(
        self, q: Configuration, S: float, s_grid: np.ndarray, extrapolation: tuple[str, ...]
    ) -> None:
        s_grid.flags.writeable = False  # shared by every estimate at this q
        self.q, self.S, self.s_grid, self.extrapolation = q, S, s_grid, extrapolation
        self.vector = q.as_vector()
        self.frames: np.ndarray | None = None
        self.reference: tuple[Any, ...] | None = None
        self._s: dict[int, np.ndarray] = {}

    def default_arc_lengths(self, K: int) -> np.ndarray:
        """K marker arc lengths evenly spaced on (0, S] (m)."""
        s = self._s.get(K)
        if s is None:
            s = self._s[K] = self.S * np.arange(1, K + 1) / K
        return s


class Estimator:
    """Force profiles from markers: ``mode`` = ``"ddca"``, ``"hybrid"`` or ``"ipopt"``.

    Parameters
    ----------
    robot : Robot
    mode : {"ddca", "hybrid", "ipopt"}
    n_loads : int, optional
        Shortcut for ``options.n_loads``.
    model : learn.ForceModel, optional
        The learned model (required for ``"ddca"`` and ``"hybrid"``); normally given through
        :meth:`load` or :meth:`pretrained`.
    options : EstimatorOptions, optional
    inverse_options : solvers.inverse.InverseOptions, optional
    """

    def __init__(
        self,
        robot: Robot,
        mode: str = "ipopt",
        n_loads: int | None = None,
        *,
        model: Any = None,
        options: EstimatorOptions | None = None,
        inverse_options: Any = None,
    ) -> None:
        if not isinstance(robot, Robot):
            raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
        if mode not in MODES:
            raise ConfigurationError(f"mode must be one of {MODES}, got {mode!r}")
        opts = options or EstimatorOptions()
        if n_loads is not None:
            opts = dataclasses.replace(opts, n_loads=n_loads)
        if mode in ("ddca", "hybrid") and model is None:
            raise ConfigurationError(
                f"mode {mode!r} needs a learned model: use Estimator.load(checkpoint) or "
                "Estimator.pretrained(name)"
            )
        if model is not None and model.robot.hash != robot.hash:
            raise CheckpointMismatchError(
                f"the checkpoint was trained for robot {model.robot.name!r} "
                f"(hash {model.robot.hash}) but the estimator's robot {robot.name!r} has hash "
                f"{robot.hash}"
            )
        from solvers.inverse import InverseOptions

        self.robot = robot
        self.mode = mode
        self.options = opts
        self.model = model
        self._custom_inverse = inverse_options is not None
        # noisy data: tol 1e-6 is far below the noise; the hybrid's refinement is bounded
        self.inverse_options = inverse_options or InverseOptions(
            marker_noise=opts.marker_noise,
            c=opts.c,
            ipopt_tol=1e-6,
            max_iter=50 if mode == "hybrid" else 200,
            max_time_s=opts.max_time_s,
        )
        # the DDCA mixture's forward solve uses the inverse problem's mesh, so its states are
        # the hybrid refinement's warm start as they are (no second forward solve)
        self._mesh = dataclasses.asdict(self.inverse_options.collocation)
        self._predictor = model.predictor() if model is not None else None
        from learn.features import ALLOWS_MISSING

        # a model trained with marker dropout takes missing markers as input (no filling)
        self._masked = model is not None and model.network.encoding in ALLOWS_MISSING
        self._unloaded_cache: dict[tuple[float, ...], Any] = {}
        self._at_q: dict[tuple[float, ...], _AtQ] = {}
        self._warned: set[str] = set()
        self._prior_cov: np.ndarray | None = None
        self._allow2: np.ndarray | None = None  # squared deflection bounds (mm^2), per marker
        self._max_missing: int | None = None
        self._n_outputs = model.n_outputs if model is not None else 1
        self._k = self._cascade_index()
        if model is not None and model.domain:
            from learn.domain import deflection_allowance

            allow = deflection_allowance(model.domain)
            if allow is not None:
                self._allow2 = allow**2
            mm = model.domain.get("max_missing")
            self._max_missing = None if mm is None else int(mm)
        if model is not None:
            k = self._k
            cov = np.asarray(model.residual_cov[k], dtype=float)
            mean = np.asarray(model.residual_mean[k], dtype=float)
            second = cov + np.outer(mean, mean)
            self._profile_cov = second + 1e-6 * np.trace(second) / second.shape[0] * np.eye(
                second.shape[0]
            )
            self._profile_std = np.sqrt(np.clip(np.diag(self._profile_cov), 0, None)).reshape(
                N_PROFILE, 2
            )
            self._profile_std.flags.writeable = False  # shared by every DDCA estimate
        else:
            self._profile_cov = None
            self._profile_std = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(
        cls,
        checkpoint: str | os.PathLike[str],
        robot: Robot | None = None,
        mode: str = "hybrid",
        **kwargs: Any,
    ) -> Estimator:
        """An estimator from a checkpoint; ``robot`` defaults to the checkpoint's (checked if given)."""
        from learn import load_checkpoint

        model = load_checkpoint(checkpoint, robot=robot)
        return cls(robot or model.robot, mode=mode, model=model, **kwargs)

    @classmethod
    def pretrained(cls, name: str = "paper_2tube", mode: str = "ddca", **kwargs: Any) -> Estimator:
        """The checkpoint shipped with the package for robot ``name`` (see ``PRETRAINED``)."""
        if name not in PRETRAINED:
            raise ConfigurationError(
                f"no pretrained model for {name!r}; shipped: {sorted(PRETRAINED)}"
            )
        path = Path(__file__).resolve().parent / "data" / PRETRAINED[name]
        from .robot import load_robot

        return cls.load(path, robot=load_robot(name), mode=mode, **kwargs)

    def with_mode(self, mode: str) -> Estimator:
        """The same estimator (same model and caches) in another mode."""
        other = Estimator(
            self.robot,
            mode,
            model=self.model,
            options=self.options,
            inverse_options=self.inverse_options,
        )
        other._unloaded_cache = self._unloaded_cache
        other._at_q = self._at_q
        return other

    # ------------------------------------------------------------------ tracker protocol
    @property
    def measurement_covariance(self) -> Any:
        """Measurement noise of the flattened body profile for the Kalman tracker, (100, 100).

        DDCA: the checkpoint's validation residual second moment (a constant array), or, for a
        model with an uncertainty head, a function of the estimate: the head's per-frame sigma
        with the residuals' correlation between profile points. Hybrid and ipopt: a function of
        the estimate (its Laplace band, or the DDCA one after a fallback).
        """
        if self.mode == "ddca":
            if self._predictor is not None and self._predictor.has_uncertainty:
                return self._network_covariance
            return self._profile_cov
        return self._estimate_covariance

    def _network_covariance(self, est: ForceEstimate) -> np.ndarray:
        """``diag(sigma) C diag(sigma)``: the uncertainty head's sigma of this estimate and the
        correlation ``C`` of the checkpoint's validation residuals."""
        if est.f_body_std is None:
            return self._profile_cov
        corr = getattr(self, "_residual_corr", None)
        if corr is None:
            d = np.sqrt(np.diag(self._profile_cov))
            corr = self._residual_corr = self._profile_cov / np.outer(d, d)
        sig = est.f_body_std.reshape(-1)
        return corr * np.outer(sig, sig) + np.diag(1e-8 + 1e-3 * sig**2)

    def _estimate_covariance(self, est: ForceEstimate) -> np.ndarray:
        if est.f_body_std is not None and est.converged:
            var = est.f_body_std.reshape(-1) ** 2
            floor = 1e-8 + 1e-3 * float(var.max())
            return np.diag(var + floor)
        if self._profile_cov is not None:
            return self._profile_cov
        return np.eye(2 * N_PROFILE) * 1.0

    def profile_frames(self, q: Any) -> tuple[np.ndarray, np.ndarray]:
        """The profile arc lengths ``linspace(0, S, 50)`` (m) and the unloaded robot's frames
        there ``(50, 3, 3)`` at ``q`` (the learned model's kinematics table when it covers q;
        cached per q): how a body-frame profile becomes a base-frame one."""
        st = self._state(q)
        if st.frames is None and self.model is not None:
            table = self.model.kinematics_table
            if table is not None and table.covers(st.q):
                st.frames = table.at_markers(st.q)[2]
        return st.s_grid, self._frames(st)

    # ------------------------------------------------------------------ checks
    def _state(self, q: Any) -> _AtQ:
        """The checked configuration and what depends on it alone (cached per q)."""
        if isinstance(q, Configuration):
            key = q.alpha + q.beta
        else:
            try:
                key = tuple(np.asarray(q, dtype=float).reshape(-1).tolist())
            except (TypeError, ValueError) as err:
                raise ConfigurationError(
                    f"q must be a Configuration or (2m,) numbers: {err}"
                ) from err
        st = self._at_q.get(key)
        if st is None:
            qc = q if isinstance(q, Configuration) else Configuration.coerce(q)
            if qc.n_tubes != self.robot.n_tubes:
                raise ConfigurationError(
                    f"q has {qc.n_tubes} tubes, robot {self.robot.name!r} has {self.robot.n_tubes}"
                )
            self.robot.check_configuration(qc)
            S = self.robot.length(qc)
            extrapolation = tuple(self._range_messages(qc)) if self.model is not None else ()
            st = _AtQ(qc, S, np.linspace(0.0, S, N_PROFILE), extrapolation)
            if len(self._at_q) >= 1024:
                self._at_q.clear()
            self._at_q[key] = st
        for msg in st.extrapolation:
            # the entry ("q.alpha[1]"): warned once, whatever value
            self._warn_once(msg.split(" = ")[0], "extrapolation", msg, "extra['extrapolation']")
        return st

    def _warn_once(self, kind: str, what: str, msg: str, where: str) -> None:
        """Log ``msg`` as a warning the first time a reason of this ``kind`` occurs."""
        if kind not in self._warned:
            self._warned.add(kind)
            log.warning(
                "%s: %s; the learned estimate may be unreliable (warned once; every estimate "
                "lists it in %s)", what, msg, where,
            )  # fmt: skip

    def _check(self, markers: Any, q: Any, s_markers: Any) -> tuple[np.ndarray, np.ndarray, _AtQ]:
        st = self._state(q)
        y = None
        if (
            s_markers is None
            and isinstance(markers, np.ndarray)
            and markers.ndim == 2
            and markers.dtype == np.float64
            and markers.shape[1] == 3
            and np.isfinite(markers).all()
        ):
            y = markers  # fast path; the full check below names what is wrong (or keeps NaNs)
            s = st.default_arc_lengths(y.shape[0])
        else:
            y, s = check_markers(markers, s_markers, st.S)
        # before any solve: markers in mm, a missing registration, markers tip first
        check_marker_reach(y, st.S, s_markers=s)
        K = y.shape[0]
        if self.model is not None and self.mode != "ipopt" and K != self.model.n_markers:
            raise MeasurementError(
                f"markers has {K} rows but the checkpoint was trained with K = {self.model.n_markers}"
            )
        return y, s, st

    def _training_ranges(self) -> dict[str, Any]:
        """alpha_range and retraction_max of the training data (from the checkpoint's scenario)."""
        if hasattr(self, "_ranges"):
            return self._ranges
        sc = dict(self.model.scenario) if self.model is not None else {}
        ranges: dict[str, Any] = {k: sc[k] for k in ("alpha_range", "retraction_max") if k in sc}
        if "alpha_range" not in ranges:
            names = [d.get("scenario") for d in sc.get("datasets", []) if isinstance(d, dict)]
            if names and names[0]:
                from .scenario import load_scenario

                try:
                    resolved = load_scenario(names[0])
                    ranges = {
                        "alpha_range": list(resolved.alpha_range),
                        "retraction_max": resolved.retraction_max,
                    }
                except CtcrError as err:
                    log.debug("training scenario %r not found: %s", names[0], err)
        self._ranges = ranges
        return ranges

    def _range_messages(self, q: Configuration) -> list[str]:
        """Why ``q`` lies outside the checkpoint's training range (empty when inside)."""
        from learn.domain import q_messages

        domain = self.model.domain if self.model is not None else {}
        sc = domain if domain.get("alpha_range") is not None else self._training_ranges()
        lengths = [tube.L for tube in self.robot.tubes]
        return q_messages(sc, q.alpha, q.beta, lengths)

    def _frame_domain(self, y: np.ndarray, p0: np.ndarray | None, n_missing: int) -> list[str]:
        """Why this frame of markers lies outside the model's training domain; each kind of
        reason is logged as a warning once."""
        from learn.domain import deflection_norms, domain_messages

        domain = self.model.domain if self.model is not None else {}
        if not domain:
            return []
        # fast path: nothing to say (every frame inside the domain costs two comparisons)
        inside = self._max_missing is None or n_missing <= self._max_missing
        with np.errstate(over="ignore", invalid="ignore"):  # huge deflections are flagged below
            if (
                inside
                and p0 is not None
                and self._allow2 is not None
                and len(y) == len(self._allow2)
            ):
                d = y - p0
                # NaN rows (missing markers) compare False: no warning, no flag
                inside = not bool(((1e6 * (d * d).sum(axis=1)) > self._allow2).any())
            if inside:
                return []
            norms = deflection_norms(y, p0) if p0 is not None else np.full(len(y), np.nan)
        msgs = domain_messages(domain, n_missing, norms)
        for msg in msgs:
            kind = "missing" if "missing" in msg.split(",")[0] else "deflection"
            self._warn_once(kind, "outside the training domain", msg, "extra['outside_domain']")
        return msgs

    def _fill_missing(self, y: np.ndarray, s: np.ndarray) -> np.ndarray:
        missing = np.isnan(y).any(axis=1)
        n_missing = int(missing.sum())
        if n_missing == 0:
            return y
        if n_missing > self.options.max_missing:
            raise MeasurementError(
                f"{n_missing} of {len(y)} markers are missing (rows {np.flatnonzero(missing).tolist()}); "
                f"the learned model tolerates at most max_missing = {self.options.max_missing}"
            )
        seen = ~missing
        ss = np.concatenate([[0.0], s[seen]])  # the base point (0, 0, 0) at s = 0 is known
        pts = np.vstack([np.zeros((1, 3)), y[seen]])
        out = y.copy()
        for k in np.flatnonzero(missing):
            # cubic (Lagrange) through the four known points nearest in arc length
            near = np.argsort(np.abs(ss - s[k]), kind="stable")[:4]
            xs = ss[near]
            w = np.array(
                [np.prod([(s[k] - xs[j]) / (xs[i] - xs[j]) for j in range(len(xs)) if j != i])
                 for i in range(len(xs))]
            )  # fmt: skip
            out[k] = w @ pts[near]
        return out

    # ------------------------------------------------------------------ estimation
    def estimate(self, markers: Any, q: Any, s_markers: Any = None) -> ForceEstimate:
        """Estimate the force profile from one frame of markers.

        Parameters
        ----------
        markers : array_like, shape (K, 3)
            Marker positions in the robot base frame (m); NaN rows are missing markers.
        q : Configuration or array_like, shape (2m,)
        s_markers : array_like, shape (K,), optional
            Marker arc lengths (m); default K evenly spaced on (0, S] (the training layout).

        Returns
        -------
        ForceEstimate
        """
        start = time.perf_counter()
        y, s, st = self._check(markers, q, s_markers)
        if self.mode == "ipopt":
            from solvers.inverse import estimate_loads

            est = estimate_loads(
                self.robot, st.q, y, self.options.n_loads, s_markers=s,
                options=self.inverse_options, max_loads=self.options.max_loads,
            )  # fmt: skip
            return dataclasses.replace(
                est,
                elapsed_s=time.perf_counter() - start,
                uncertainty="laplace" if est.f_body_std is not None else "",
            )
        # explicit arc lengths equal to the default layout keep its cached and tabulated path
        default = s_markers is None or bool(
            np.allclose(s, st.default_arc_lengths(len(s)), rtol=0.0, atol=1e-12)
        )
        ddca, fit = self._ddca(y, st, s, start, need_fit=self.mode == "hybrid",
                               default_layout=default)  # fmt: skip
        if self.mode == "ddca":
            return ddca
        return self._hybrid(ddca, fit, y, st.q, s, start)

    def estimate_batch(self, markers: Any, q: Any, s_markers: Any = None) -> list[ForceEstimate]:
        """:meth:`estimate` for ``markers (n, K, 3)`` and ``q (n, 2m)`` (or one q for all).

        In ``"ddca"`` mode (reported cascade the deepest, unloaded frames) the network runs once
        on the whole batch: every distinct q is checked and its unloaded shape solved once, the
        frames with missing markers are filled one by one, and the rest is vectorised. Other
        modes call :meth:`estimate` per frame.
        """
        mk = real_array("markers", markers, "an (n, K, 3) array of numbers")
        if mk.ndim != 3 or mk.shape[2] != 3:
            raise MeasurementError(f"markers must have shape (n, K, 3), got {mk.shape}")
        n = mk.shape[0]
        qs = self._batch_configurations(q, n)
        if n == 0:
            return []
        vectorised = (
            self.mode == "ddca"
            and s_markers is None
            and self.options.ddca_frames == "unloaded"
            and self._cascade_index() == self.model.n_outputs - 1
        )
        if not vectorised:
            return [self.estimate(mk[i], qs[i], s_markers) for i in range(n)]
        return self._ddca_batch(mk, qs)

    # ------------------------------------------------------------------ internals
    def _batch_configurations(self, q: Any, n: int) -> list[Any]:
        """``q`` of :meth:`estimate_batch` as n configurations: one Configuration or ``(2m,)``
        for every frame, or n of them (a sequence of Configurations or ``(n, 2m)``)."""
        width = 2 * self.robot.n_tubes
        if isinstance(q, Configuration):
            return [q] * n
        if isinstance(q, (list, tuple)) and any(isinstance(qi, Configuration) for qi in q):
            if len(q) != n:
                raise ConfigurationError(f"q holds {len(q)} configurations for {n} frames")
            return [Configuration.coerce(qi) for qi in q]
        qa = real_array("q", q, f"a Configuration, ({width},) or ({n}, {width}) numbers",
                        ConfigurationError)  # fmt: skip
        if qa.ndim == 1:
            return [qa] * n
        if qa.shape == (n, width):
            return list(qa)
        raise ConfigurationError(f"q must have shape ({width},) or ({n}, {width}), got {qa.shape}")

    def _cascade_index(self) -> int:
        c = self.options.cascade
        n_out = self.model.n_outputs if self.model is not None else 1
        if isinstance(c, int):
            if not -n_out <= c < n_out:
                raise ConfigurationError(f"cascade index {c} out of range for {n_out} outputs")
            return c % n_out
        return n_out - 1

    def _unloaded(self, q: Configuration) -> Any:
        """The unloaded shape at ``q`` (cached per q: streams usually keep q fixed)."""
        key = q.alpha + q.beta
        shape = self._unloaded_cache.get(key)
        if shape is None:
            from .forward import solve_shape

            shape = solve_shape(self.robot, q, None, **self._mesh)
            if len(self._unloaded_cache) > 256:
                self._unloaded_cache.clear()
            self._unloaded_cache[key] = shape
        return shape

    def _frames(self, st: _AtQ) -> np.ndarray:
        """Unloaded frames at the profile grid, (50, 3, 3), cached in the q state."""
        if st.frames is None:
            st.frames = self._unloaded(st.q).frames(st.s_grid)
        return st.frames

    def _reference(self, st: _AtQ, s: np.ndarray, default_layout: bool) -> Any:
        """Unloaded markers, frames and response operator at the markers, ``(p0 (K, 3),
        R0 (K, 3, 3), M or None)``, or None for an encoding that needs none; cached in the q
        state for the default layout."""
        from learn.features import NEEDS_REFERENCE, RESPONSE

        if self.model is None or self.model.network.encoding not in NEEDS_REFERENCE:
            return None
        if default_layout and st.reference is not None:
            return st.reference
        table = self.model.kinematics_table
        if default_layout and table is not None and table.covers(st.q):
            # tabulated (interpolated; checked against exact solves when built): no solve
            p0, R0, profile_frames = table.at_markers(st.q)
            ref = (p0, R0, None)
            if st.frames is None:
                st.frames = profile_frames
            st.reference = ref
            return ref
        # the model's own unloaded kinematics (the training data's mesh), not the inverse mesh:
        # the network must see exactly the features it was trained on
        kin = self.model.kinematics
        shape = kin.shape(st.q)
        M = None
        if self.model.network.encoding == "response":
            M = kin.response_operator(st.q, s, **RESPONSE)
        ref = (shape.position(s), shape.frames(s), M)
        if st.frames is None:
            st.frames = shape.frames(st.s_grid)  # the same unloaded robot: no second solve
        if default_layout:
            st.reference = ref
        return ref

    def _ddca(self, y: np.ndarray, st: _AtQ, s: np.ndarray, start: float, need_fit: bool,
              default_layout: bool = True) -> tuple[ForceEstimate, _MixtureFit | None]:  # fmt: skip
        """The learned estimate and, when computed, the forward solve of its mixture fit."""
        if self._predictor is None or self.model is None:  # pragma: no cover - guarded in __init__
            raise ConfigurationError("no learned model")
        missing = np.isnan(y[:, 0])
        n_missing = int(missing.sum())
        filled = y
        if n_missing:
            filled = self._check_masked(y) if self._masked else self._fill_missing(y, s)
        q, s_grid = st.q, st.s_grid
        qv = st.vector
        ref = self._reference(st, s, default_layout)
        sel = self.options.cascade
        extra: dict[str, Any] = {"n_missing": n_missing}
        if st.extrapolation:
            extra["extrapolation"] = list(st.extrapolation)
        f_std = self._profile_std
        fit: _MixtureFit | None = None
        if sel == "best_fit":
            profiles = np.asarray(self._predictor.predict_all(filled, qv, ref), dtype=float)
            k = len(profiles) - 1
            for j, prof in enumerate(profiles):
                fit_j = self._forward_fit(prof, q, s_grid, y, s)
                if fit_j is not None and (fit is None or fit_j.residual < fit.residual):
                    k, fit = j, fit_j
            f_body = profiles[k]
        else:
            k = self._k
            if k == self._n_outputs - 1 and self._predictor.has_uncertainty:
                f_body, f_std = self._predictor.with_std(filled, qv, ref)
                f_body, f_std = f_body.astype(float), f_std.astype(float)
                extra["uncertainty"] = "network"
            elif k == self._n_outputs - 1:
                f_body = self._predictor(filled, qv, ref).astype(float)
            else:
                f_body = np.asarray(self._predictor.predict_all(filled, qv, ref)[k], dtype=float)
            if need_fit or self.options.ddca_frames == "fit":
                fit = self._forward_fit(f_body, q, s_grid, y, s)
        residual = fit.residual if fit is not None else float("nan")
        R = fit.frames if fit is not None else self._frames(st)
        # after the network, which rejects absurd inputs (1e300) before anything is logged
        outside = self._frame_domain(y, None if ref is None else ref[0], n_missing)
        if outside or st.extrapolation:
            extra["outside_domain"] = list(st.extrapolation) + outside
        extra["cascade"] = int(k)
        f_world = R[:, :, 0] * f_body[:, 0:1] + R[:, :, 1] * f_body[:, 1:2]
        mix = fit.loads if fit is not None else None
        extra["frames"] = "fitted mixture" if mix is not None else "unloaded shape"
        est = ForceEstimate(
            s=s_grid,
            f_body=f_body,
            f_world=f_world,
            loads=mix,
            mode="ddca",
            converged=True,
            residual=residual,
            elapsed_s=time.perf_counter() - start,
            status="learned",
            iterations=0,
            f_body_std=f_std,
            extra=extra,
            outside_domain=tuple(extra.get("outside_domain", ())),
            ddca_residual=residual,
            uncertainty=_uncertainty_kind(extra, f_std),
        )
        return est, fit

    def _check_masked(self, y: np.ndarray) -> np.ndarray:
        """Missing markers for a model that takes them (the ``"masked"`` encoding): kept as
        NaN rows; more than half of the markers missing raises."""
        n_missing = int(np.isnan(y[:, 0]).sum())
        if n_missing > len(y) // 2:
            raise MeasurementError(
                f"{n_missing} of {len(y)} markers are missing (rows "
                f"{np.flatnonzero(np.isnan(y[:, 0])).tolist()}); the learned model needs at "
                f"least half of them ({len(y) - len(y) // 2})"
            )
        return y

    def _ddca_batch(self, mk: np.ndarray, qs: list[Any]) -> list[ForceEstimate]:
        """The vectorised ``"ddca"`` path of :meth:`estimate_batch`."""
        from learn.features import UnloadedReference

        start = time.perf_counter()
        n, K = mk.shape[0], mk.shape[1]
        if K != self.model.n_markers:
            raise MeasurementError(
                f"markers has {K} rows but the checkpoint was trained with K = {self.model.n_markers}"
            )
        states = [self._state(qi) for qi in qs] if n else []
        unique: dict[int, int] = {}
        index = np.empty(n, dtype=int)
        table: list[_AtQ] = []
        for i, st in enumerate(states):
            j = unique.setdefault(id(st), len(table))
            if j == len(table):
                table.append(st)
            index[i] = j
        for j, st in enumerate(table):  # before any work: markers in mm, no registration
            check_marker_reach(mk[index == j], st.S, name=f"markers (q = {list(st.vector)})",
                               s_markers=st.default_arc_lengths(K))  # fmt: skip
        filled = mk
        n_missing = np.isnan(mk[:, :, 0]).sum(axis=1)
        if n_missing.any():
            filled = mk.copy()
            for i in np.flatnonzero(n_missing):
                st = states[i]
                y, s = check_markers(mk[i], None, st.S)
                filled[i] = self._check_masked(y) if self._masked else self._fill_missing(y, s)
        elif not np.isfinite(mk).all():
            bad = np.argwhere(~np.isfinite(mk))[0]
            check_markers(mk[bad[0]], None, states[bad[0]].S)  # raises naming the entry
        qv = np.stack([st.vector for st in table])[index]
        ref = None
        refs = [self._reference(st, st.default_arc_lengths(K), True) for st in table]
        if refs and refs[0] is not None:
            # one configuration: a single reference row broadcasts over the batch
            sel = np.zeros(1, dtype=int) if len(table) == 1 else index
            p0 = np.stack([r[0] for r in refs])[sel]
            R0 = np.stack([r[1] for r in refs])[sel]
            M = np.stack([r[2] for r in refs])[sel] if refs[0][2] is not None else None
            ref = UnloadedReference(p0, R0, M)
        f_std = None
        if self._predictor.has_uncertainty:
            f_body, f_std = self._predictor.batch(filled, qv, ref, with_std=True)
            f_body, f_std = f_body.astype(float), f_std.astype(float)
        else:
            f_body = self._predictor.batch(filled, qv, ref).astype(float)  # (n, 50, 2)
        f_world = np.empty(f_body.shape[:2] + (3,))
        for j, st in enumerate(table):
            R = self._frames(st)  # (50, 3, 3)
            rows = slice(None) if len(table) == 1 else index == j
            fb = f_body[rows]
            f_world[rows] = R[:, :, 0] * fb[..., 0:1] + R[:, :, 1] * fb[..., 1:2]
        k = self._cascade_index()
        elapsed = (time.perf_counter() - start) / max(n, 1)
        out = []
        for i in range(n):
            st = states[i]
            extra: dict[str, Any] = {"n_missing": int(n_missing[i]), "cascade": k,
                                     "frames": "unloaded shape"}  # fmt: skip
            if st.extrapolation:
                extra["extrapolation"] = list(st.extrapolation)
            p0_i = None if ref is None else ref.p0[0 if ref.p0.shape[0] == 1 else i]
            outside = self._frame_domain(mk[i], p0_i, int(n_missing[i]))
            if outside or st.extrapolation:
                extra["outside_domain"] = list(st.extrapolation) + outside
            if f_std is not None:
                extra["uncertainty"] = "network"
            out.append(
                ForceEstimate(
                    s=st.s_grid,
                    f_body=f_body[i],
                    f_world=f_world[i],
                    loads=None,
                    mode="ddca",
                    converged=True,
                    residual=float("nan"),
                    elapsed_s=elapsed,
                    status="learned",
                    iterations=0,
                    f_body_std=self._profile_std if f_std is None else f_std[i],
                    extra=extra,
                    outside_domain=tuple(extra.get("outside_domain", ())),
                    uncertainty=_uncertainty_kind(extra, self._profile_std),
                )  # fmt: skip
            )
        return out

    def _forward_fit(self, f_body: np.ndarray, q: Configuration, s_grid: np.ndarray,
                     y: np.ndarray, s: np.ndarray) -> _MixtureFit | None:  # fmt: skip
        """Mixture fit of a profile, its forward solve, marker residual (m) and frames."""
        from .forward import solve_shape

        o = self.options
        noise_var = None
        if self._profile_cov is not None:
            noise_var = np.diag(self._profile_cov).reshape(-1, 2)
        mix = fit_mixture(s_grid, f_body, o.n_loads, c=o.c, max_loads=o.max_loads,
                          threshold=o.peak_threshold, S=float(s_grid[-1]), noise_var=noise_var)  # fmt: skip
        try:  # warm from the unloaded shape at q (no continuation from the aligned robot)
            shape = solve_shape(self.robot, q, mix, warm=self._unloaded(q), **self._mesh)
        except CtcrError as err:
            log.debug("ddca: forward solve of the fitted mixture failed: %s", err)
            return None
        seen = ~np.isnan(y).any(axis=1)
        pred = shape.position(s[seen])
        residual = float(np.sqrt(np.mean(np.sum((pred - y[seen]) ** 2, axis=1))))
        w = shape.info.extra.get("w")
        return _MixtureFit(
            mix, residual, shape.frames(s_grid), w if isinstance(w, np.ndarray) else None
        )

    def _prior_profile_cov(self, ddca: ForceEstimate) -> np.ndarray:
        """Covariance of the learned profile's error, (100, 100) (N/m)^2: the uncertainty
        head's sigma of this frame with the validation residuals' correlation
        (``prior_covariance="network"``, when the model has a head), else the checkpoint's
        validation residual second moment."""
        if self.options.prior_covariance == "network" and ddca.uncertainty == "network":
            return self._network_covariance(ddca)
        return self._profile_cov

    def _prior(self, mix: GaussianLoads, s_grid: np.ndarray, directions: str,
               cov_f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The prior (mean, covariance) on (ax, [ay], mu) at scale 1: the profile-space error
        covariance ``cov_f`` mapped to the mixture parameters, plus the precision floor."""
        n = mix.n
        ax, ay, mu = (np.asarray(v) for v in (mix.ax, mix.ay, mix.mu))
        # Jacobian of the flattened profile [fx(s0), fy(s0), fx(s1), ...] w.r.t. theta
        J = mix.profile_jacobian(s_grid, directions).reshape(2 * len(s_grid), -1)
        info = J.T @ np.linalg.solve(cov_f, J)
        # overlapping Gaussians make the profile-space information nearly singular; a floor on
        # the prior precision (amplitudes within prior_amplitude_std, locations within
        # prior_mu_std of the DDCA mixture) keeps the MAP problem well posed in every direction
        o = self.options
        n_amp = n * (2 if directions == "d1d2" else 1)
        floor = np.concatenate(
            [np.full(n_amp, o.prior_amplitude_std**-2), np.full(n, o.prior_mu_std**-2)]
        )
        cov = np.linalg.inv(info + np.diag(floor))
        mean = np.concatenate([ax] + ([ay] if directions == "d1d2" else []) + [mu])
        return mean, 0.5 * (cov + cov.T)

    def _prior_weight(self, fit: _MixtureFit, cov: np.ndarray, y: np.ndarray, q: Configuration,
                      s: np.ndarray) -> tuple[str, np.ndarray | None, float, float, float]:  # fmt: skip
        """``(path, prior covariance or None, largest scale, noise scale tau, statistic)``: how
        the markers' evidence weighs the prior, direction by direction, and themselves.

        Linearised at the DDCA mixture ``theta_0``, with ``B = J chol(Sigma_0)`` (``J``: the
        markers' Jacobian in units of the stated noise sigma) and the eigenvectors ``v_i`` of
        ``B^T B`` (eigenvalues ``lambda_i``, ``z_i = (B v_i)^T r / sqrt(lambda_i)``), the prior
        ``N(theta_0, L V diag(k) V^T L^T)`` makes the markers ``N(p(theta_0), sigma^2 (tau I +
        B V diag(k) V^T B^T))``. Their log evidence separates: ``-1/2 [sum_i z_i^2 / (tau + k_i
        lambda_i) + log(tau + k_i lambda_i) + |r_perp|^2 / tau + (n - p) log tau]``, ``r_perp``
        the residual no load change can explain (a registration offset, a load shape the
        mixture lacks). Each ``k_i`` has its optimum ``(z_i^2 - tau) / lambda_i`` (within
        ``[prior_scale_min, prior_drop_scale]``), ``tau >= 1`` is then maximised on a grid. A
        direction whose likelihood ratio against the default ``k_0 = prior_scale`` exceeds
        the chi^2(1) point at ``prior_conflict / p`` (``p`` seen directions) is weakened to its
        ``k_i``; the others keep ``k_0``, so directions the markers cannot see (overlapping
        loads) keep the learned prior. "dropped": every seen direction at ``prior_drop_scale``. ``tau`` > 1 inflates the marker noise of the fit (and
        its band). The statistic returned is the largest direction's.
        """
        from solvers.inverse import marker_linearisation

        o = self.options
        k0 = o.prior_scale_for(fit.loads.n)
        k_max = max(o.prior_drop_scale, k0)
        k_lo = min(k0, o.prior_scale_min) if o.prior_scale_min is not None else k0
        r, J = marker_linearisation(self.robot, q, fit.loads, y, s, warm_w=fit.w,
                                    options=self.inverse_options)  # fmt: skip
        used = np.repeat(~np.isnan(y[:, 0]), 3)
        r, J = r[used], J[used]
        L = np.linalg.cholesky(cov)  # positive definite: the inverse of info + floor (> 0)
        B = J @ L
        lam, V = np.linalg.eigh(B.T @ B)
        lam = np.clip(lam, 0.0, None)
        seen = lam > 1e-12 * max(float(lam.max()), 1e-300)
        z = np.zeros_like(lam)
        z[seen] = (B @ V[:, seen]).T @ r / np.sqrt(lam[seen])
        z2 = z**2
        perp2 = max(float(r @ r - z2.sum()), 0.0)
        n_perp = max(r.size - int(seen.sum()), 0)

        def log_ev_i(k: np.ndarray, tau: np.ndarray) -> np.ndarray:
            den = tau + k * lam
            return -0.5 * (z2 / den + np.log(den))

        taus = np.geomspace(1.0, 1e4, 41)[:, None]  # (t, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            k_opt = np.where(seen, (z2 - taus) / np.where(seen, lam, 1.0), k0)
        k_opt = np.clip(k_opt, k_lo, k_max)
        total = np.sum(np.where(seen, log_ev_i(k_opt, taus), 0.0), axis=1)
        total -= 0.5 * (perp2 / taus[:, 0] + n_perp * np.log(taus[:, 0]))
        j = int(np.argmax(total))
        tau, k_best = float(taus[j, 0]), k_opt[j]
        stat = np.where(
            seen, 2.0 * (log_ev_i(k_best, tau) - log_ev_i(np.full_like(lam, k0), tau)), 0.0
        )
        limit = _conflict_limit(o.prior_conflict, max(int(seen.sum()), 1))
        weaken = seen & (k_best > k0) & (stat > limit)

        k = np.where(weaken, k_best, np.where(k_best < k0, k_best, k0))
        statistic = float(stat.max()) if stat.size else 0.0
        if weaken.any() and np.all(k[seen] >= k_max * (1 - 1e-9)):
            return "dropped", None, float("inf"), tau, statistic
        cov_k = (L @ V) @ np.diag(k) @ (L @ V).T
        return (
            ("weakened" if weaken.any() else "kept"),
            0.5 * (cov_k + cov_k.T),
            float(k.max()),
            tau,
            statistic,
        )

    def _hybrid(self, ddca: ForceEstimate, fit: _MixtureFit | None, y: np.ndarray,
                q: Configuration, s: np.ndarray, start: float) -> ForceEstimate:  # fmt: skip
        """The hybrid refinement of ``ddca`` (see the module docstring and ``docs/hybrid.md``)."""
        from solvers.inverse import estimate_loads, fit_tol_of

        if fit is None:
            return dataclasses.replace(
                ddca, mode="hybrid", converged=False, prior="fallback",
                status="fallback: forward solve of the DDCA mixture failed",
                elapsed_s=time.perf_counter() - start,
            )  # fmt: skip
        o, opts = self.options, self.inverse_options
        deadline = start + o.max_time_s
        mean, cov1 = self._prior(fit.loads, ddca.s, opts.directions, self._prior_profile_cov(ddca))
        try:
            path, cov, scale, tau, stat = self._prior_weight(fit, cov1, y, q, s)
            prior = None if cov is None else (mean, cov)
            if tau > 1.0:  # markers the model cannot explain count for less (and widen the band)
                opts = dataclasses.replace(opts, marker_noise=opts.marker_noise * math.sqrt(tau))

            def solve(guess: GaussianLoads | None, w: Any, n: int) -> ForceEstimate:
                p = prior if n == fit.loads.n else None
                if p is None and prior is not None:  # one more Gaussian: its own prior
                    m2, c2 = self._prior(guess, ddca.s, opts.directions,
                                         self._prior_profile_cov(ddca))  # fmt: skip
                    p = (m2, scale * c2)
                if time.perf_counter() > deadline:
                    raise SolverError(
                        f"the hybrid gave up after its {o.max_time_s:g} s budget "
                        f"(EstimatorOptions.max_time_s): {tried} Ipopt solve(s) done, prior "
                        f"{path}, the last one {est.status if est is not None else 'none'}",
                        status="time_budget", iterations=tried,
                    )  # fmt: skip
                return estimate_loads(self.robot, q, y, n, s_markers=s, guess=guess, warm_w=w,
                                      prior=p, options=opts, multistart=False,
                                      _deadline=deadline)  # fmt: skip

            est: ForceEstimate | None = None
            tried = 0

            # the DDCA mixture as the start; a start that does not fit the markers gets a
            # second one: the cold (linear-response) start, and with N free one more Gaussian
            # (the DDCA profile may hide a peak). Same N: the lower posterior objective wins
            # (marker chi^2 plus the prior's -2 log density); N + 1: only a lower residual.
            est = solve(fit.loads, fit.w, fit.loads.n)
            tried = 1
            if path == "dropped" or not est.extra.get("fits", True):
                cold = solve(None, None, fit.loads.n)
                tried += 1
                if _posterior_better(cold, est):
                    est = cold
            if not est.extra.get("fits", True) and o.n_loads is None and fit.loads.n < o.max_loads:
                mix2 = fit_mixture(ddca.s, ddca.f_body, fit.loads.n + 1, c=o.c,
                                   max_loads=o.max_loads, S=float(ddca.s[-1]))  # fmt: skip
                est2 = solve(mix2, None, mix2.n)
                tried += 1
                if est2.extra.get("ipopt_success") and est2.residual < est.residual:
                    est = est2
            if path != "kept" and (
                self._at_amplitude_bound(est) or est.residual > fit_tol_of(self.inverse_options)
            ):
                # the linearised evidence misled: the fit with the prior weakened or dropped
                # still misses the markers at their stated noise (the misfit is the model's,
                # e.g. a registration offset, not the prior's), or it put opposing loads at the
                # amplitude bound (markers that cannot separate the loads); the learned prior at
                # its default weight decides instead
                path, scale = "kept", o.prior_scale_for(fit.loads.n)
                prior = (mean, scale * cov1)
                est = solve(fit.loads, fit.w, fit.loads.n)
                tried += 1
        except CtcrError as err:
            if isinstance(err, SolverError) and err.status == "time_budget":
                raise
            return dataclasses.replace(
                ddca, mode="hybrid", converged=False, prior="fallback",
                status=f"fallback: Ipopt failed ({err})", elapsed_s=time.perf_counter() - start,
            )  # fmt: skip
        diag = {"prior_scale": scale, "prior_statistic": stat, "ipopt_status": est.status,
                "ddca_residual": fit.residual, "marker_noise": opts.marker_noise}  # fmt: skip
        if not est.extra.get("ipopt_success", False):
            return dataclasses.replace(
                ddca, mode="hybrid", converged=False, prior="fallback",
                status=f"fallback: Ipopt {est.status}", elapsed_s=time.perf_counter() - start,
                **diag,
            )  # fmt: skip
        if est.residual > fit.residual:
            return dataclasses.replace(
                ddca, mode="hybrid", converged=False, prior="fallback",
                status=f"fallback: Ipopt residual {est.residual:.3g} m > DDCA {fit.residual:.3g} m",
                elapsed_s=time.perf_counter() - start, **diag,
            )  # fmt: skip
        extra = dict(est.extra)
        extra["starts_hybrid"] = tried
        fields: dict[str, Any] = {"uncertainty": "laplace" if est.f_body_std is not None else ""}
        if o.hybrid_fusion and path == "kept" and est.f_body_std is not None:
            fields.update(self._fuse(ddca, est, fit))
        return dataclasses.replace(
            est,
            mode="hybrid",
            converged=True,
            elapsed_s=time.perf_counter() - start,
            extra=extra,
            prior=path,
            outside_domain=ddca.outside_domain,
            **diag,
            **fields,
        )

    def _fuse(self, ddca: ForceEstimate, est: ForceEstimate, fit: _MixtureFit) -> dict[str, Any]:
        """The MAP profile and the learned one combined point by point by their precisions.

        Only for a prior the markers' evidence kept (a contradicted learned estimate is not
        mixed back in: even a small weight of a wrong profile costs more than it brings). The
        two are estimates of the same profile with their own uncertainty: the Laplace band
        ``sigma_h`` of the MAP mixture and the learned sigma ``sigma_d`` (the uncertainty head,
        or the validation spread). ``f = f_h + w (f_d - f_h)`` with ``w = sigma_h^2 /
        (sigma_d^2 + sigma_h^2)``: where the markers pin the mixture down the MAP counts, where
        the mixture cannot represent the profile (other contact widths, overlapping loads) or
        the markers say little, the learned profile does. The MAP already holds the learned prior, so the
        two are positively correlated; the band is the conservative ``w sigma_d + (1 - w)
        sigma_h`` (their errors fully correlated). ``loads``, ``residual`` and
        ``resultant_cov`` stay those of the MAP mixture.
        """
        if ddca.f_body_std is None:
            return {}
        var_d = ddca.f_body_std**2
        var_h = np.maximum(est.f_body_std**2, 1e-18)
        w = var_h / (var_d + var_h)
        delta = w * (ddca.f_body - est.f_body)
        band = w * np.sqrt(var_d) + (1.0 - w) * est.f_body_std
        # the difference goes to the world frame with the DDCA mixture's frames (the MAP
        # shape's differ from them by the small change of the deflection: second order)
        f_world = est.f_world + np.einsum("kij,kj->ki", fit.frames[:, :, :2], delta)
        return {"f_body": est.f_body + delta, "f_world": f_world, "f_body_std": band,
                "uncertainty": "fused"}  # fmt: skip

    def _at_amplitude_bound(self, est: ForceEstimate) -> bool:
        """Whether an amplitude of ``est``'s mixture sits at ``InverseOptions.amplitude_max``."""
        if est.loads is None:
            return False
        amps = np.abs(np.concatenate([est.loads.ax, est.loads.ay]))
        return bool(np.any(amps >= 0.99 * self.inverse_options.amplitude_max))


@functools.lru_cache(maxsize=64)
def _conflict_limit(level: float, n_directions: int) -> float:
    """The chi^2(1) point at ``level / n_directions`` (Bonferroni); inf for level 0."""
    if level <= 0:
        return math.inf
    from scipy.stats import chi2

    return float(chi2.isf(level / n_directions, 1))


def _posterior_better(a: ForceEstimate, b: ForceEstimate) -> bool:
    """``a`` beats ``b`` (same N and prior): Ipopt success first, then the lower posterior
    objective (``extra["chi2"]``: marker chi^2 plus the penalty and prior terms)."""
    a_ok, b_ok = bool(a.extra.get("ipopt_success")), bool(b.extra.get("ipopt_success"))
    if a_ok != b_ok:
        return a_ok
    return float(a.extra.get("chi2", math.inf)) < float(b.extra.get("chi2", math.inf))

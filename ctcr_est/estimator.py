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
  markers count (:meth:`ctcr_est.hybrid.HybridRefiner.prior_weight`): a prior the markers contradict is
  *weakened* (its covariance scaled up) or *dropped* (a prior-free fit from the DDCA start and
  from the cold start, the lower misfit kept), and a misfit no load can explain (a registration
  offset) inflates the marker noise instead of turning into forces. A start that does not fit
  the markers gets a second, cold start (the lower posterior objective wins). With the prior
  kept, the returned profile combines the MAP mixture's and the learned one point by point by
  their precisions (:meth:`ctcr_est.hybrid.HybridRefiner.fuse`). If Ipopt fails or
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
import logging
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from ._checks import check_marker_reach, check_markers, real_array
from .configuration import Configuration
from .errors import (
    ConfigurationError,
    CtcrError,
    MeasurementError,
)
from .estimate import N_PROFILE, ForceEstimate
from .estimator_options import EstimatorOptions
from .estimator_state import (
    MODES,
    BatchStates,
    ConfigurationState,
    checked_arguments,
    default_inverse_options,
    domain_limits,
    profile_statistics,
    uncertainty_kind,
)
from .mixture import MixtureFit, fit_mixture
from .outliers import TRACKING_VOLUME, chord_outliers
from .robot import Robot
from .shape import body_to_world

if TYPE_CHECKING:
    from learn.models import ForceModel, Predictor

    from .loads import GaussianLoads

__all__ = ["Estimator", "EstimatorOptions", "fit_mixture", "MODES", "PRETRAINED"]

log = logging.getLogger(__name__)

PRETRAINED = {"paper_2tube": "paper_2tube_ddca.safetensors"}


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
        opts = checked_arguments(robot, mode, n_loads, model, options)
        self.robot = robot
        self.mode = mode
        self.options = opts
        self.model = model
        self._custom_inverse = inverse_options is not None
        self.inverse_options = inverse_options or default_inverse_options(opts, mode)
        # the DDCA mixture's forward solve uses the inverse problem's mesh, so its states are
        # the hybrid refinement's warm start as they are (no second forward solve)
        self._mesh = dataclasses.asdict(self.inverse_options.collocation)
        # one direct Newton solve, no continuation or shooting fallback (_solve_mixture)
        self._direct_mesh: dict[str, Any] = dict(
            self._mesh, continuation="never", shooting_fallback=False
        )
        self._predictor = model.predictor() if model is not None else None
        from learn.features import ALLOWS_MISSING

        # a model trained with marker dropout takes missing markers as input (no filling)
        self._masked = model is not None and model.network.encoding in ALLOWS_MISSING
        self._unloaded_cache: dict[tuple[float, ...], Any] = {}
        self._at_q: dict[tuple[float, ...], ConfigurationState] = {}
        self._warned: set[str] = set()
        self._ranges: dict[str, Any] | None = None  # the training ranges, read once
        self._n_outputs = model.n_outputs if model is not None else 1
        self._k = self._cascade_index()
        # squared deflection bounds (mm^2) per marker, and the most missing markers trained
        self._allow2, self._max_missing = domain_limits(model)
        self._profile_cov, self._profile_std = profile_statistics(model, self._k)
        self._refiner: Any = None  # the hybrid refinement (mode "hybrid")
        if mode == "hybrid":
            from .hybrid import HybridRefiner

            self._refiner = HybridRefiner(robot, opts, self.inverse_options, self._profile_cov,
                                          self._network_covariance)  # fmt: skip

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
        """The same estimator (same model and caches) in another mode; given inverse options
        carry over, defaults are the new mode's (``default_inverse_options``)."""
        other = Estimator(
            self.robot,
            mode,
            model=self.model,
            options=self.options,
            inverse_options=self.inverse_options if self._custom_inverse else None,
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
    def _state(self, q: Any) -> ConfigurationState:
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
            st = ConfigurationState(qc, S, np.linspace(0.0, S, N_PROFILE), extrapolation)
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

    def _check(
        self, markers: Any, q: Any, s_markers: Any
    ) -> tuple[np.ndarray, np.ndarray, ConfigurationState, tuple[int, ...]]:
        """The checked markers (outliers set missing), their arc lengths, the q state and the
        rejected markers' indices."""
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
        try:  # outliers first: a ghost far from the robot is not a unit or order problem
            y, rejected = self._reject_outliers(y, s)
        except MeasurementError:
            check_marker_reach(y, st.S, s_markers=s)  # markers in mm or tip first: say so
            raise
        # before any solve: markers in mm, a missing registration, markers tip first
        check_marker_reach(y, st.S, s_markers=s)
        K = y.shape[0]
        if self.model is not None and self.mode != "ipopt" and K != self.model.n_markers:
            raise MeasurementError(
                f"markers has {K} rows but the checkpoint was trained with K = {self.model.n_markers}"
            )
        return y, s, st, rejected

    def _training_ranges(self) -> dict[str, Any]:
        """alpha_range and retraction_max of the training data (from the checkpoint's scenario)."""
        if self._ranges is not None:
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
            Markers no backbone can carry (a ghost, a swapped label: the chord test of
            ``EstimatorOptions.marker_gate``) were treated as missing; ``rejected_markers``
            lists them.
        """
        start = time.perf_counter()
        y, s, st, rejected = self._check(markers, q, s_markers)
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
                rejected_markers=rejected,
            )
        # explicit arc lengths equal to the default layout keep its cached and tabulated path
        default = s_markers is None or bool(
            np.allclose(s, st.default_arc_lengths(len(s)), rtol=0.0, atol=1e-12)
        )
        ddca, fit = self._ddca(y, st, s, start, need_fit=self.mode == "hybrid",
                               default_layout=default)  # fmt: skip
        if self.mode != "ddca":
            ddca = self._refiner.refine(ddca, fit, y, st.q, s, start)
        return dataclasses.replace(ddca, rejected_markers=rejected) if rejected else ddca

    def _reject_outliers(self, y: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
        """``y`` with the markers no backbone can carry set missing (NaN rows; see
        :mod:`ctcr_est.outliers` and ``EstimatorOptions.marker_gate``) and their indices."""
        gate = self.options.marker_gate
        if gate is None:
            return y, ()
        rejected = chord_outliers(y, s, gate)
        if not rejected or (np.abs(y) > TRACKING_VOLUME).any():  # the latter: the reach check's
            return y, ()
        y = y.copy()
        y[list(rejected)] = np.nan
        msg = f"markers {list(rejected)} dropped: farther from their neighbours than the backbone allows"
        if "outliers" not in self._warned:
            self._warned.add("outliers")
            log.warning("%s (a ghost or a swapped label?); treated as missing (warned once; "
                        "every estimate lists them in rejected_markers)", msg)  # fmt: skip
        else:
            log.debug(msg)
        return y, rejected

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
        suspect = self._outlier_frames(mk, qs)
        if not suspect.any():
            return self._ddca_batch(mk, qs)
        # the frames with an outlier marker one by one (they report it), the rest vectorised
        out: list[ForceEstimate | None] = [None] * n
        rest = np.flatnonzero(~suspect)
        if rest.size:
            for i, est in zip(rest.tolist(), self._ddca_batch(mk[rest], [qs[i] for i in rest]),
                              strict=True):  # fmt: skip
                out[i] = est
        for i in np.flatnonzero(suspect).tolist():
            out[i] = self.estimate(mk[i], qs[i])
        return cast("list[ForceEstimate]", out)

    def _outlier_frames(self, mk: np.ndarray, qs: list[Any]) -> np.ndarray:
        """Frames ``(n,)`` of a batch with an outlier marker (:func:`chord_outliers`, run on
        the frames where a consecutive pair fails or a marker is missing); all False when the
        gate is off."""
        n, K = mk.shape[0], mk.shape[1]
        gate = self.options.marker_gate
        if gate is None or (np.abs(mk) > TRACKING_VOLUME).any():  # the batch refuses it
            return np.zeros(n, dtype=bool)
        s = np.stack([self._state(qi).default_arc_lengths(K) for qi in qs])  # (n, K), cached
        # the quick test of every frame at once; a NaN (a missing marker) sends the frame on
        chord = np.sqrt(np.sum(np.diff(mk, axis=1) ** 2, axis=2))
        check = ~(chord <= np.diff(s, axis=1) + gate)
        suspect = np.zeros(n, dtype=bool)
        for i in np.flatnonzero(check.any(axis=1)).tolist():
            try:
                suspect[i] = bool(chord_outliers(mk[i], s[i], gate))
            except CtcrError:
                suspect[i] = True  # its own estimate raises the error
        return suspect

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
        """The unloaded shape at ``q`` on the inverse mesh (cached per q: streams usually keep
        q fixed). Started from the learned model's unloaded shape at ``q`` when that is cached
        (its features needed it; the same equilibrium on a finer mesh): Newton converges in a
        few steps where turning the tubes in from the aligned robot takes up to 0.25 s."""
        key = q.alpha + q.beta
        shape = self._unloaded_cache.get(key)
        if shape is None:
            from .kinematics import solve_unloaded

            kin = getattr(self.model, "kinematics", None) if self.model is not None else None
            shape = solve_unloaded(self.robot, q, kin.cached(q) if kin is not None else None,
                                   self._mesh)  # fmt: skip
            if len(self._unloaded_cache) > 256:
                self._unloaded_cache.clear()
            self._unloaded_cache[key] = shape
        return shape

    def _frames(self, st: ConfigurationState) -> np.ndarray:
        """Unloaded frames at the profile grid, (50, 3, 3), cached in the q state."""
        if st.frames is None:
            st.frames = self._unloaded(st.q).frames(st.s_grid)
        return st.frames

    def _reference(self, st: ConfigurationState, s: np.ndarray, default_layout: bool) -> Any:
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

    def _learned(self) -> tuple[ForceModel, Predictor]:
        """The learned model and its predictor (present in every mode but ``"ipopt"``, whose
        estimates never take the learned paths)."""
        return cast("ForceModel", self.model), cast("Predictor", self._predictor)

    def _ddca(self, y: np.ndarray, st: ConfigurationState, s: np.ndarray, start: float, need_fit: bool,
              default_layout: bool = True) -> tuple[ForceEstimate, MixtureFit | None]:  # fmt: skip
        """The learned estimate and, when computed, the forward solve of its mixture fit."""
        model, predictor = self._learned()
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
        fit: MixtureFit | None = None
        if sel == "best_fit":
            profiles = np.asarray(predictor.predict_all(filled, qv, ref), dtype=float)
            k = len(profiles) - 1
            for j, prof in enumerate(profiles):
                fit_j = self._forward_fit(prof, q, s_grid, y, s)
                if fit_j is not None and (fit is None or fit_j.residual < fit.residual):
                    k, fit = j, fit_j
            f_body = profiles[k]
        else:
            k = self._k
            if k == self._n_outputs - 1 and predictor.has_uncertainty:
                f_body, f_std = predictor.with_std(filled, qv, ref)
                f_body, f_std = f_body.astype(float), f_std.astype(float)
                extra["uncertainty"] = "network"
            elif k == self._n_outputs - 1:
                f_body = predictor(filled, qv, ref).astype(float)
            else:
                f_body = np.asarray(predictor.predict_all(filled, qv, ref)[k], dtype=float)
            if need_fit or self.options.ddca_frames == "fit":
                fit = self._forward_fit(f_body, q, s_grid, y, s)
        residual = fit.residual if fit is not None else float("nan")
        R = fit.frames if fit is not None else self._frames(st)
        # after the network, which rejects absurd inputs (1e300) before anything is logged
        outside = self._frame_domain(y, None if ref is None else ref[0], n_missing)
        if outside or st.extrapolation:
            extra["outside_domain"] = list(st.extrapolation) + outside
        extra["cascade"] = int(k)
        f_world = body_to_world(R, f_body)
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
            uncertainty=uncertainty_kind(extra, f_std),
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
        start = time.perf_counter()
        model, predictor = self._learned()
        n, K = mk.shape[0], mk.shape[1]
        if K != model.n_markers:
            raise MeasurementError(
                f"markers has {K} rows but the checkpoint was trained with K = {model.n_markers}"
            )
        batch = BatchStates.of([self._state(qi) for qi in qs] if n else [])
        for j, st in enumerate(batch.table):  # before any work: markers in mm, no registration
            check_marker_reach(mk[batch.index == j], st.S, name=f"markers (q = {list(st.vector)})",
                               s_markers=st.default_arc_lengths(K))  # fmt: skip
        filled, n_missing = self._batch_filled(mk, batch.states)
        qv = np.stack([st.vector for st in batch.table])[batch.index]
        ref = self._batch_reference(batch, K)
        f_std = None
        if predictor.has_uncertainty:
            f_body, f_std = predictor.batch(filled, qv, ref, with_std=True)
            f_body, f_std = f_body.astype(float), f_std.astype(float)
        else:
            f_body = predictor.batch(filled, qv, ref).astype(float)  # (n, 50, 2)
        f_world = np.empty(f_body.shape[:2] + (3,))
        for j, st in enumerate(batch.table):
            R = self._frames(st)  # (50, 3, 3)
            rows = slice(None) if len(batch.table) == 1 else batch.index == j
            fb = f_body[rows]
            f_world[rows] = body_to_world(R, fb)
        k = self._cascade_index()
        elapsed = (time.perf_counter() - start) / max(n, 1)
        out = []
        for i in range(n):
            p0_i = None if ref is None else ref.p0[0 if ref.p0.shape[0] == 1 else i]
            std_i = None if f_std is None else f_std[i]
            out.append(self._batch_estimate(mk[i], batch.states[i], p0_i, int(n_missing[i]), k,
                                            f_body[i], f_world[i], std_i, elapsed))  # fmt: skip
        return out

    def _batch_filled(
        self, mk: np.ndarray, states: list[ConfigurationState]
    ) -> tuple[np.ndarray, np.ndarray]:
        """The network's input of a batch ``(n, K, 3)`` (missing markers kept for a masked
        model, else filled; frame by frame) and the missing markers per frame ``(n,)``; a
        non-finite coordinate raises naming the entry."""
        filled = mk
        n_missing = np.isnan(mk[:, :, 0]).sum(axis=1)
        if n_missing.any():
            filled = mk.copy()
            for i in np.flatnonzero(n_missing).tolist():
                st = states[i]
                y, s = check_markers(mk[i], None, st.S)
                filled[i] = self._check_masked(y) if self._masked else self._fill_missing(y, s)
        elif not np.isfinite(mk).all():
            bad = np.argwhere(~np.isfinite(mk))[0]
            check_markers(mk[bad[0]], None, states[bad[0]].S)  # raises naming the entry
        return filled, n_missing

    def _batch_reference(self, batch: BatchStates, K: int) -> Any:
        """The unloaded reference of every frame (``learn.features.UnloadedReference``; a single
        row broadcast over the batch for one configuration), or None for an encoding that needs
        none."""
        from learn.features import UnloadedReference

        table, index = batch.table, batch.index
        refs = [self._reference(st, st.default_arc_lengths(K), True) for st in table]
        if not refs or refs[0] is None:
            return None
        # one configuration: a single reference row broadcasts over the batch
        sel = np.zeros(1, dtype=int) if len(table) == 1 else index
        p0 = np.stack([r[0] for r in refs])[sel]
        R0 = np.stack([r[1] for r in refs])[sel]
        M = np.stack([r[2] for r in refs])[sel] if refs[0][2] is not None else None
        return UnloadedReference(p0, R0, M)

    def _batch_estimate(self, y: np.ndarray, st: ConfigurationState, p0: np.ndarray | None, n_missing: int,
                        k: int, f_body: np.ndarray, f_world: np.ndarray, f_std: np.ndarray | None,
                        elapsed: float) -> ForceEstimate:  # fmt: skip
        """The :class:`ForceEstimate` of one frame ``y (K, 3)`` of a vectorised batch; ``f_std``
        the uncertainty head's band (None: the validation spread)."""
        extra: dict[str, Any] = {"n_missing": n_missing, "cascade": k,
                                 "frames": "unloaded shape"}  # fmt: skip
        if st.extrapolation:
            extra["extrapolation"] = list(st.extrapolation)
        outside = self._frame_domain(y, p0, n_missing)
        if outside or st.extrapolation:
            extra["outside_domain"] = list(st.extrapolation) + outside
        if f_std is not None:
            extra["uncertainty"] = "network"
        return ForceEstimate(
            s=st.s_grid,
            f_body=f_body,
            f_world=f_world,
            loads=None,
            mode="ddca",
            converged=True,
            residual=float("nan"),
            elapsed_s=elapsed,
            status="learned",
            iterations=0,
            f_body_std=self._profile_std if f_std is None else f_std,
            extra=extra,
            outside_domain=tuple(extra.get("outside_domain", ())),
            uncertainty=uncertainty_kind(extra, self._profile_std),
        )  # fmt: skip

    def _solve_mixture(self, q: Configuration, mix: GaussianLoads) -> Any:
        """The forward solve of ``mix`` at ``q`` on the inverse mesh, Newton from the unloaded
        shape at ``q``: the one on this mesh when it is cached, else the learned model's (its
        features solved it; interpolated from its own mesh). At a q with neither (a learned
        model that reads its kinematics from a table), first one direct Newton solve from the
        aligned robot with the loads (no continuation), which saves the unloaded solve on this
        mesh; when that fails, the unloaded shape is solved and Newton starts from it. Raises
        CtcrError."""
        from .forward import solve_shape

        if q.alpha + q.beta not in self._unloaded_cache:
            kin = getattr(self.model, "kinematics", None)  # None for the ipopt mode's None model
            nearby = kin.cached(q) if kin is not None else None
            try:
                if nearby is not None:
                    return solve_shape(self.robot, q, mix, warm=nearby, **self._mesh)
                return solve_shape(self.robot, q, mix, **self._direct_mesh)
            except CtcrError as err:
                log.debug("ddca: mixture solve without the unloaded shape on the inverse mesh "
                          "failed (%s); again from that shape", err)  # fmt: skip
        return solve_shape(self.robot, q, mix, warm=self._unloaded(q), **self._mesh)

    def _forward_fit(self, f_body: np.ndarray, q: Configuration, s_grid: np.ndarray,
                     y: np.ndarray, s: np.ndarray) -> MixtureFit | None:  # fmt: skip
        """Mixture fit of a profile, its forward solve, marker residual (m) and frames."""
        o = self.options
        noise_var = None
        if self._profile_cov is not None:
            noise_var = np.diag(self._profile_cov).reshape(-1, 2)
        mix = fit_mixture(s_grid, f_body, o.n_loads, c=o.c, max_loads=o.max_loads,
                          threshold=o.peak_threshold, S=float(s_grid[-1]), noise_var=noise_var)  # fmt: skip
        try:
            shape = self._solve_mixture(q, mix)
        except CtcrError as err:
            log.debug("ddca: forward solve of the fitted mixture failed: %s", err)
            return None
        seen = ~np.isnan(y).any(axis=1)
        pred = shape.position(s[seen])
        residual = float(np.sqrt(np.mean(np.sum((pred - y[seen]) ** 2, axis=1))))
        w = shape.info.unknowns if shape.info.method == "collocation" else None
        return MixtureFit(
            mix, residual, shape.frames(s_grid), w if isinstance(w, np.ndarray) else None
        )

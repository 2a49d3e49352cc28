"""The hybrid refinement: the learned estimate as warm start and robust prior of Ipopt.

:class:`HybridRefiner` turns a DDCA estimate and its fitted mixture into a MAP estimate (see
``docs/hybrid.md``): the prior mapped from the learned profile's error covariance
(:meth:`~HybridRefiner.prior`), weighed by the markers' evidence (:meth:`~HybridRefiner.
prior_weight`: kept, weakened or dropped, and a marker-noise scale), the Ipopt solves with their
guards (:meth:`~HybridRefiner.refine`) and, with the prior kept, the fusion of the MAP and the
learned profiles (:meth:`~HybridRefiner.fuse`). :class:`ctcr_est.Estimator` builds one per
estimator in ``mode="hybrid"``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from solvers.inverse import (
    InverseOptions,
    band_options,
    budget_clock,
    estimate_loads,
    fit_tol_of,
    marker_linearisation,
    misfit_rejects_noise,
    profile_resultant_jacobian,
    resultant_jacobian,
)

from ._threads import one_blas_thread
from .configuration import Configuration
from .errors import CtcrError, SolverError
from .estimate import ForceEstimate
from .estimator_options import EstimatorOptions
from .loads import GaussianLoads
from .mixture import MixtureFit, fit_mixture
from .robot import Robot
from .shape import body_to_world

__all__ = ["HybridRefiner", "PriorWeight"]


@dataclass(frozen=True)
class PriorWeight:
    """What the markers' evidence made of the learned prior (:meth:`HybridRefiner.prior_weight`).

    Attributes
    ----------
    path : {"kept", "weakened", "dropped"}
        The prior at its default weight, weakened in the directions the markers contradict, or
        dropped (every seen direction contradicted).
    cov : ndarray, shape (p, p), or None
        The prior covariance of the load parameters to use (None when dropped).
    scale : float
        The largest covariance factor applied (inf when dropped).
    tau : float
        Marker noise scale (>= 1): the variance factor of a misfit no load explains.
    statistic : float
        The largest direction's likelihood-ratio statistic.
    """

    path: str
    cov: np.ndarray | None
    scale: float
    tau: float
    statistic: float


@dataclass
class _Attempts:
    """The Ipopt solves of one refinement: the best estimate so far and how many were made."""

    best: ForceEstimate | None = None
    tried: int = 0


class HybridRefiner:
    """The hybrid refinement of learned estimates for one robot and set of options.

    Parameters
    ----------
    robot : Robot
    options : EstimatorOptions
        The estimator's options (prior scales, conflict level, fusion, budget...).
    inverse_options : InverseOptions
        The Ipopt problem's options (noise, bounds, mesh).
    profile_cov : ndarray, shape (100, 100)
        The checkpoint's validation residual second moment of the learned profile, (N/m)^2.
    network_covariance : callable
        ``network_covariance(estimate) -> (100, 100)``: the profile covariance of one estimate
        from the uncertainty head (for ``prior_covariance="network"``).
    """

    def __init__(
        self,
        robot: Robot,
        options: EstimatorOptions,
        inverse_options: InverseOptions,
        profile_cov: np.ndarray,
        network_covariance: Callable[[ForceEstimate], np.ndarray],
    ) -> None:
        self.robot = robot
        self.options = options
        self.inverse_options = inverse_options
        self._profile_cov = profile_cov
        self._network_covariance = network_covariance

    def prior_profile_cov(self, ddca: ForceEstimate) -> np.ndarray:
        """Covariance of the learned profile's error, (100, 100) (N/m)^2: the uncertainty
        head's sigma of this frame with the validation residuals' correlation
        (``prior_covariance="network"``, when the model has a head), else the checkpoint's
        validation residual second moment."""
        if self.options.prior_covariance == "network" and ddca.uncertainty == "network":
            return self._network_covariance(ddca)
        return self._profile_cov

    def prior(self, mix: GaussianLoads, s_grid: np.ndarray, directions: str,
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

    def prior_weight(self, fit: MixtureFit, cov: np.ndarray, y: np.ndarray, q: Configuration,
                      s: np.ndarray) -> PriorWeight:  # fmt: skip
        """How the markers' evidence weighs the prior, direction by direction, and themselves.

        Linearised at the DDCA mixture ``theta_0``, with ``B = J chol(Sigma_0)`` (``J``: the
        markers' Jacobian in units of the stated noise sigma) and the eigenvectors ``v_i`` of
        ``B^T B`` (eigenvalues ``lambda_i``, ``z_i = (B v_i)^T r / sqrt(lambda_i)``), the prior
        ``N(theta_0, L V diag(k) V^T L^T)`` makes the markers ``N(p(theta_0), sigma^2 (tau I +
        B V diag(k) V^T B^T))``. Their log evidence separates: ``-1/2 [sum_i z_i^2 / (tau + k_i
        lambda_i) + log(tau + k_i lambda_i) + |r_perp|^2 / tau + (n - p) log tau]``, ``r_perp``
        the residual no load change can explain (a load shape the mixture lacks; a registration
        offset, unless the marker offset is estimated: then it is profiled out of ``r`` and
        ``J``, ``n`` reduced by 3). Each ``k_i`` has its optimum ``(z_i^2 - tau) / lambda_i`` (within
        ``[prior_scale_min, prior_drop_scale]``), ``tau >= 1`` is then maximised on a grid. A
        direction whose likelihood ratio against the default ``k_0 = prior_scale`` exceeds
        the chi^2(1) point at ``prior_conflict / p`` (``p`` seen directions) is weakened to its
        ``k_i``; the others keep ``k_0``, so directions the markers cannot see (overlapping
        loads) keep the learned prior. "dropped": every seen direction at ``prior_drop_scale``. ``tau`` > 1 inflates the marker noise of the fit (and
        its band). The statistic returned is the largest direction's.
        """
        o = self.options
        k0 = o.prior_scale_for(fit.loads.n)
        k_max = max(o.prior_drop_scale, k0)
        k_lo = min(k0, o.prior_scale_min) if o.prior_scale_min is not None else k0
        r, J = marker_linearisation(self.robot, q, fit.loads, y, s, warm=fit.w,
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
        # an estimated marker offset is profiled out of r and J: 3 degrees of freedom fewer
        n_offset = 3 if self.inverse_options.estimate_offset else 0
        n_perp = max(r.size - n_offset - int(seen.sum()), 0)

        def log_ev_i(k: np.ndarray, tau: np.ndarray | float) -> np.ndarray:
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
            return PriorWeight("dropped", None, float("inf"), tau, statistic)
        cov_k = (L @ V) @ np.diag(k) @ (L @ V).T
        path = "weakened" if weaken.any() else "kept"
        return PriorWeight(path, 0.5 * (cov_k + cov_k.T), float(k.max()), tau, statistic)

    @one_blas_thread  # the prior's linear algebra must not leave BLAS threads spinning
    def refine(self, ddca: ForceEstimate, fit: MixtureFit | None, y: np.ndarray,
               q: Configuration, s: np.ndarray, start: float) -> ForceEstimate:  # fmt: skip
        """The hybrid estimate of the frame whose learned estimate is ``ddca``.

        Parameters
        ----------
        ddca : ForceEstimate
            The learned estimate of the frame.
        fit : MixtureFit or None
            Its fitted mixture and forward solve (None: that solve failed, the learned
            estimate is returned as the fallback).
        y : ndarray, shape (K, 3)
            The markers (m), NaN rows missing.
        q : Configuration
        s : ndarray, shape (K,)
            Marker arc lengths (m).
        start : float
            ``time.perf_counter()`` when the estimate began (the budget and ``elapsed_s``).

        Raises
        ------
        SolverError
            ``EstimatorOptions.max_time_s`` was spent (status ``"time_budget"``).
        """
        if fit is None:
            return self._fallback(ddca, "forward solve of the DDCA mixture failed", start)
        mean, cov1 = self.prior(fit.loads, ddca.s, self.inverse_options.directions,
                                self.prior_profile_cov(ddca))  # fmt: skip
        try:
            weight, est, attempts, opts = self._solve(ddca, fit, y, q, s, start, mean, cov1)
        except CtcrError as err:
            if isinstance(err, SolverError) and err.status == "time_budget":
                raise
            return self._fallback(ddca, f"Ipopt failed ({err})", start)
        diag: dict[str, Any] = {"prior_scale": weight.scale, "prior_statistic": weight.statistic,
                "ipopt_status": est.status, "ddca_residual": fit.residual,
                "marker_noise": opts.marker_noise}  # fmt: skip
        if not est.ipopt_success:
            return self._fallback(ddca, f"Ipopt {est.status}", start, **diag)
        if est.residual > fit.residual:
            why = f"Ipopt residual {est.residual:.3g} m > DDCA {fit.residual:.3g} m"
            return self._fallback(ddca, why, start, **diag)
        extra = dict(est.extra)
        extra["starts_hybrid"] = attempts.tried
        fields: dict[str, Any] = {"uncertainty": "laplace" if est.f_body_std is not None else ""}
        if self.options.hybrid_fusion and weight.path == "kept" and est.f_body_std is not None:
            fields.update(self.fuse(ddca, est, fit))
        return dataclasses.replace(
            est, mode="hybrid", converged=True, elapsed_s=time.perf_counter() - start,
            extra=extra, prior=weight.path, outside_domain=ddca.outside_domain, **diag, **fields,
        )  # fmt: skip

    @staticmethod
    def _fallback(ddca: ForceEstimate, why: str, start: float, **fields: Any) -> ForceEstimate:
        """The learned estimate as the hybrid's answer, ``converged=False``, saying why."""
        return dataclasses.replace(
            ddca, mode="hybrid", converged=False, prior="fallback", status=f"fallback: {why}",
            elapsed_s=time.perf_counter() - start, **fields,
        )  # fmt: skip

    def _solve(
        self,
        ddca: ForceEstimate,
        fit: MixtureFit,
        y: np.ndarray,
        q: Configuration,
        s: np.ndarray,
        start: float,
        mean: np.ndarray,
        cov1: np.ndarray,
    ) -> tuple[PriorWeight, ForceEstimate, _Attempts, InverseOptions]:
        """The Ipopt solves of :meth:`refine`: ``(weight, estimate, attempts, options)``.

        The DDCA mixture is the start; a start that does not fit the markers gets a second
        one: the cold (linear-response) start, and with N free one more Gaussian (the DDCA
        profile may hide a peak). Same N: the lower posterior objective wins (marker chi^2 plus
        the prior's -2 log density); N + 1: only a lower residual. With N free and a start that
        fits, fewer Gaussians are tried while the markers' BIC prefers them
        (:meth:`_fewer_loads`). A weakened or dropped prior
        whose fit still misses the markers at their stated noise (:meth:`fits_at_noise`; the
        misfit is then the model's, e.g. a contact the mixture cannot shape, or a registration
        offset when the marker offset is not estimated, not the prior's), or that put
        opposing loads at the amplitude bound (markers that cannot separate the loads), is
        overruled: the learned prior at its default weight decides.
        """
        o, opts = self.options, self.inverse_options
        # the budget's clock does not count one-time compiles (solvers.inverse.budget_clock)
        deadline = budget_clock() - (time.perf_counter() - start) + o.max_time_s
        weight = self.prior_weight(fit, cov1, y, q, s)
        prior = None if weight.cov is None else (mean, weight.cov)
        if weight.tau > 1.0:  # markers the model cannot explain count for less (a wider band)
            opts = dataclasses.replace(opts, marker_noise=opts.marker_noise * math.sqrt(weight.tau))
        attempts = _Attempts()

        def solve(guess: GaussianLoads | None, w: Any, n: int) -> ForceEstimate:
            p = prior if n == fit.loads.n else None
            if p is None and prior is not None and guess is not None:  # one more Gaussian
                m2, c2 = self.prior(guess, ddca.s, opts.directions, self.prior_profile_cov(ddca))
                p = (m2, weight.scale * c2)
            if budget_clock() > deadline:
                last = attempts.best.status if attempts.best is not None else "none"
                raise SolverError(
                    f"the hybrid gave up after its {o.max_time_s:g} s budget (EstimatorOptions."
                    f"max_time_s): {attempts.tried} Ipopt solve(s) done, prior {weight.path}, "
                    f"the last one {last}",
                    status="time_budget", iterations=attempts.tried,
                )  # fmt: skip
            attempts.tried += 1
            return estimate_loads(self.robot, q, y, n, s_markers=s, guess=guess, warm=w,
                                  prior=p, options=opts, multistart=False,
                                  _deadline=deadline)  # fmt: skip

        est = attempts.best = solve(fit.loads, fit.w, fit.loads.n)
        if weight.path == "dropped" or not est.fits:
            cold = solve(None, None, fit.loads.n)
            if _posterior_better(cold, est):
                est = attempts.best = cold
        if not est.fits and o.n_loads is None and fit.loads.n < o.max_loads:
            mix2 = fit_mixture(ddca.s, ddca.f_body, fit.loads.n + 1, c=o.c,
                               max_loads=o.max_loads, S=float(ddca.s[-1]))  # fmt: skip
            est2 = solve(mix2, None, mix2.n)
            if est2.ipopt_success and est2.residual < est.residual:
                est = attempts.best = est2
        elif o.n_loads is None and fit.loads.n > 1:
            est = attempts.best = self._fewer_loads(ddca, est, y, solve)
        if weight.path != "kept" and (
            self.at_amplitude_bound(est)
            or est.residual > fit_tol_of(self.inverse_options)
            or not self.fits_at_noise(est, y)
        ):
            scale = o.prior_scale_for(fit.loads.n)
            weight = dataclasses.replace(weight, path="kept", scale=scale, cov=scale * cov1)
            prior = (mean, scale * cov1)
            est = attempts.best = solve(fit.loads, fit.w, fit.loads.n)
        return weight, est, attempts, opts

    def _fewer_loads(self, ddca: ForceEstimate, est: ForceEstimate, y: np.ndarray,
                     solve: Callable[[GaussianLoads | None, Any, int], ForceEstimate],
                     ) -> ForceEstimate:  # fmt: skip
        """With N free: fewer Gaussians than the learned profile's peaks, while the markers'
        BIC prefers them (:meth:`marker_bic`; each from the learned profile's mixture with one
        component less, its prior mapped from that mixture). A learned profile may show peaks
        the markers do not need (a registration offset read as a load near the base, a
        spurious side lobe); the markers decide, as the ipopt mode's BIC over N does."""
        o = self.options
        best = est
        while best.loads is not None and best.loads.n > 1:
            mix = fit_mixture(ddca.s, ddca.f_body, best.loads.n - 1, c=o.c,
                              max_loads=o.max_loads, S=float(ddca.s[-1]))  # fmt: skip
            fewer = solve(mix, None, mix.n)
            if not (fewer.ipopt_success and self.marker_bic(fewer, y) < self.marker_bic(best, y)):
                break
            best = fewer
        return best

    def marker_bic(self, est: ForceEstimate, y: np.ndarray) -> float:
        """BIC of ``est`` from the markers ``y (K, 3)`` alone: ``K_seen rms^2 / sigma^2 +
        n_free ln(3 K_seen)`` at the stated noise ``sigma`` (the prior not counted: fits with
        different N have different priors)."""
        seen = int((~np.isnan(y).any(axis=1)).sum())
        chi2 = seen * (est.residual / self.inverse_options.marker_noise) ** 2
        return chi2 + int(est.n_free) * math.log(3 * max(seen, 1))

    def fuse(self, ddca: ForceEstimate, est: ForceEstimate, fit: MixtureFit) -> dict[str, Any]:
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
        sigma_h`` (their errors fully correlated). ``loads`` and ``residual`` stay those of the
        MAP mixture; ``resultant_cov`` becomes that of the fused resultant
        (:meth:`fused_resultant_cov`).
        """
        if ddca.f_body_std is None or est.f_body_std is None:
            return {}
        var_d = ddca.f_body_std**2
        var_h = np.maximum(est.f_body_std**2, 1e-18)
        w = var_h / (var_d + var_h)
        delta = w * (ddca.f_body - est.f_body)
        band = w * np.sqrt(var_d) + (1.0 - w) * est.f_body_std
        # the difference goes to the world frame with the DDCA mixture's frames (the MAP
        # shape's differ from them by the small change of the deflection: second order)
        f_world = est.f_world + body_to_world(fit.frames, delta)
        out: dict[str, Any] = {"f_body": est.f_body + delta, "f_world": f_world,
                               "f_body_std": band, "uncertainty": "fused"}  # fmt: skip
        res_cov = self.fused_resultant_cov(ddca, est, fit, w)
        if res_cov is not None:
            out["resultant_cov"] = res_cov
        return out

    def fused_resultant_cov(self, ddca: ForceEstimate, est: ForceEstimate, fit: MixtureFit,
                            w: np.ndarray) -> np.ndarray | None:  # fmt: skip
        """Covariance (3, 3) N^2 of the fused profile's resultant, or None without the MAP
        mixture's resultant Jacobian.

        The fused profile is ``(1 - w) f_h + w f_d`` point by point, so its resultant's error is
        the MAP mixture's with the profile's part weighted by ``1 - w`` (the frames' turning
        stays the mixture's: :func:`solvers.inverse.resultant_jacobian` with
        ``profile_weight``), plus the learned profile's error weighted by ``w`` (its covariance
        :meth:`prior_profile_cov`, through :func:`solvers.inverse.profile_resultant_jacobian`).
        The two parts ``A``, ``B`` are combined as fully correlated errors, as the band's:
        ``(A^1/2 + B^1/2)^2`` (for one component ``(sd_h + sd_d)^2``). The MAP mixture's own
        covariance had covered the fused resultant's error far too rarely; added as
        independent errors (``A + B``) the +-2 sigma ellipsoid covered it less often than this
        one (validation, docs/hybrid.md, "The band").
        """
        if est.resultant_jacobian is None or est.covariance is None or est.loads is None:
            return None
        opts = band_options(self.inverse_options)  # the covariance's layout (+ widths)
        G = est.resultant_jacobian - resultant_jacobian(
            est.loads, ddca.s, fit.frames, opts, profile_weight=w
        )
        G_d = profile_resultant_jacobian(ddca.s, fit.frames, w)
        root = _psd_sqrt(G @ est.covariance @ G.T) + _psd_sqrt(
            G_d @ self.prior_profile_cov(ddca) @ G_d.T
        )
        return root @ root

    def fits_at_noise(self, est: ForceEstimate, y: np.ndarray) -> bool:
        """Whether ``est`` fits the markers ``y (K, 3)`` at their stated noise ``sigma``
        (``InverseOptions.marker_noise``, not the inflated one): its misfit ``K_seen rms^2 /
        sigma^2`` below the chi^2(3 K_seen - n_free) point at ``prior_conflict``, the level of
        the conflict test. A fit of a weakened prior that absorbs a registration offset with
        loads (the marker offset not estimated) sits above it (on validation offset data,
        1.5 x the noise level where a fit at the noise has 1.0), below ``fit_factor * sigma``
        (3 x)."""
        seen = int((~np.isnan(y).any(axis=1)).sum())
        return not misfit_rejects_noise(est.residual, seen, int(est.n_free or 0),
                                        self.inverse_options.marker_noise,
                                        self.options.prior_conflict)  # fmt: skip

    def at_amplitude_bound(self, est: ForceEstimate) -> bool:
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


def _psd_sqrt(a: np.ndarray) -> np.ndarray:
    """The symmetric square root of the symmetric part of ``a``, negative eigenvalues (rounding)
    set to zero."""
    ev, vecs = np.linalg.eigh(0.5 * (a + a.T))
    return (vecs * np.sqrt(np.clip(ev, 0.0, None))) @ vecs.T


def _posterior_better(a: ForceEstimate, b: ForceEstimate) -> bool:
    """``a`` beats ``b`` (same N and prior): Ipopt success first, then the lower posterior
    objective (:attr:`ForceEstimate.objective`: marker chi^2 plus the penalty and prior
    terms)."""
    a_ok, b_ok = a.ipopt_success, b.ipopt_success
    if a_ok != b_ok:
        return a_ok
    return a.objective < b.objective

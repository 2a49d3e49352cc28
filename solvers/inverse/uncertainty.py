"""Uncertainty of the inverse problem's estimate: the Laplace (Gauss-Newton) covariance of the
load parameters, the profile band and the resultant's covariance it implies, and the
linearisation of the markers in the loads (:func:`marker_information`, the Fisher information;
:func:`marker_linearisation`, the residual and its Jacobian)."""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from typing import Any

import numpy as np

from ctcr_est._checks import check_markers
from ctcr_est.configuration import Configuration
from ctcr_est.errors import CtcrError, LoadError, MeasurementError
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot

from .nlp import InverseProblem, IpoptResult, get_problem
from .options import InverseOptions

__all__ = [
    "BAND_SEED",
    "laplace_covariance",
    "linear_profile_band",
    "marker_information",
    "marker_linearisation",
    "misfit_inflation",
    "misfit_rejects_noise",
    "profile_band",
    "profile_resultant_jacobian",
    "resultant_covariance",
    "resultant_jacobian",
    "sampled_profile_band",
    "sampled_uncertainty",
]


def laplace_covariance(prob: InverseProblem, solved: IpoptResult,
                       width_std: float = 0.0) -> np.ndarray:  # fmt: skip
    """Gauss-Newton covariance of the SI load parameters (ax, [ay], mu, [c]) at a solution of
    ``prob``: ``(J^T J + Sigma_0^-1 + lambda I_amplitudes)^-1`` (a pseudo-inverse when
    singular), ``J`` from :meth:`InverseProblem.residual_jacobian` with an estimated marker
    offset profiled out (:meth:`InverseProblem.profile_offset`: the loads' block of the joint
    covariance).

    ``width_std > 0`` (and the widths fixed, ``prob.n_width`` of them): the fit took every
    contact width ``c`` as known, the contact does not. The widths join as nuisance
    parameters with the prior ``log c ~ N(log c_fit, width_std^2)`` (SI: ``sd(c) = c
    width_std``, linearised), and the covariance returned is the joint one of ``(ax, [ay], mu,
    c)``, ``(P + n, P + n)``: its load block is the loads' marginal, wider where the markers
    cannot tell a load's width from its amplitude and position (docs/hybrid.md, "The band").
    """
    widths = width_std > 0 and prob.n_width > 0
    J_si = prob.profile_offset(
        prob.residual_jacobian(solved.x, solved.params, solved.layout, solved.mask, widths),
        solved.mask,
    )
    p = solved.params
    prec0 = prob.param_block(p, "prec0").reshape(prob.n_theta, prob.n_theta, order="F")
    lam = float(
        prob.param_block(p, "tikhonov")[0]
    )  # the penalty and prior are in units of the true sigma
    n_amp = prob.n * (2 if prob.options.directions == "d1d2" else 1)
    H = J_si.T @ J_si
    H[: prob.n_theta, : prob.n_theta] += prec0
    H[np.arange(n_amp), np.arange(n_amp)] += lam
    if widths:
        c = np.asarray(prob.param_block(p, "c_fixed"), dtype=float).ravel()
        k = np.arange(prob.n_theta, prob.n_theta + prob.n_width)
        H[k, k] += 1.0 / (c * width_std) ** 2
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(H)


def band_options(opts: InverseOptions) -> InverseOptions:
    """The options whose parameter layout matches the Laplace covariance of a fit with
    ``opts``: with ``band_width_std > 0`` and the widths fixed, ``(ax, [ay], mu, c)`` (the
    widths as nuisance parameters: ``estimate_c`` set for the band, the resultant's Jacobian
    and the draws), else ``opts``."""
    if opts.band_width_std > 0 and not opts.estimate_c:
        return replace(opts, estimate_c=True)
    return opts


def misfit_rejects_noise(rms: float, n_seen: int, n_free: int, sigma: float,
                         level: float) -> bool:  # fmt: skip
    """Whether a fit's marker misfit rejects the noise ``sigma`` (m): ``chi^2 = K rms^2 /
    sigma^2`` (``K`` seen markers, ``rms`` their RMS residual in m) above the chi^2(3 K -
    n_free) point at ``level``. False for ``level <= 0``, no degree of freedom or a non-finite
    ``rms``."""
    dof = 3 * int(n_seen) - int(n_free)
    if level <= 0 or dof < 1 or not math.isfinite(rms):
        return False
    return bool(n_seen * (rms / sigma) ** 2 > _chi2_point(float(level), dof))


def misfit_inflation(rms: float, n_seen: int, n_free: int, opts: InverseOptions) -> float:
    """Factor (>= 1) on the Laplace covariance of a fit that does not explain the markers at
    their noise ``sigma = opts.marker_noise``: ``chi^2 / dof`` when the misfit rejects the noise
    at ``opts.misfit_level`` (:func:`misfit_rejects_noise`), else 1.

    The least-squares covariance with the noise estimated from the residual, used only where the
    data reject the stated noise (a registration offset, a contact the mixture cannot shape):
    a fit at the noise keeps its band, one that misses the markers gets a band as wide as its
    misfit says. ``misfit_level = 0`` switches it off.
    """
    sigma = opts.marker_noise
    if not misfit_rejects_noise(rms, n_seen, n_free, sigma, opts.misfit_level):
        return 1.0
    return float(n_seen * (rms / sigma) ** 2 / (3 * int(n_seen) - int(n_free)))


@functools.lru_cache(maxsize=256)
def _chi2_point(level: float, dof: int) -> float:
    """The chi^2(dof) upper point at ``level``."""
    from scipy.stats import chi2

    return float(chi2.isf(level, dof))


def profile_band(loads: GaussianLoads, cov: np.ndarray, s: np.ndarray,
                  opts: InverseOptions) -> np.ndarray:  # fmt: skip
    """One-sigma band (n, 2) N/m of the body-frame profile at ``s`` from the covariance ``cov``
    of the SI load parameters ``(ax, [ay], mu, [c])`` (components sorted as in ``loads``):
    :func:`sampled_profile_band` for ``opts.band == "sampled"`` (the default), else
    :func:`linear_profile_band`."""
    if opts.band == "sampled":
        return sampled_profile_band(loads, cov, s, opts)
    return linear_profile_band(loads, cov, s, opts)


def linear_profile_band(loads: GaussianLoads, cov: np.ndarray, s: np.ndarray,
                        opts: InverseOptions) -> np.ndarray:  # fmt: skip
    """One-sigma band (n, 2) N/m of the body-frame profile, linearised: ``sqrt(diag(J cov
    J^T))`` with ``J`` the profile's Jacobian at ``loads``. Exact for a Gaussian posterior
    whose spread is small against the Gaussians' width; in the tails of a component whose
    position is uncertain it is far too narrow (the profile is exponential in ``mu`` there)."""
    J = loads.profile_jacobian(s, opts.directions, with_c=opts.estimate_c)
    Jx, Jy = J[:, 0, :], J[:, 1, :]
    vx = np.einsum("ij,jk,ik->i", Jx, cov, Jx)
    vy = np.einsum("ij,jk,ik->i", Jy, cov, Jy)
    return np.sqrt(np.maximum(np.column_stack([vx, vy]), 0.0))


BAND_SEED = 20261215
"""Seed of the standard normal draws of :func:`sampled_profile_band` (the same draws on every
call: a band is a deterministic function of the estimate)."""


def sampled_profile_band(loads: GaussianLoads, cov: np.ndarray, s: np.ndarray,
                         opts: InverseOptions) -> np.ndarray:  # fmt: skip
    """One-sigma band (n, 2) N/m of the body-frame profile, the Laplace posterior propagated
    through the profile without linearising it.

    ``n = opts.band_samples`` load vectors are drawn from ``N(theta_hat, cov)`` restricted to
    the NLP's bounds (``|a| <= amplitude_max``, ``mu / S`` in ``mu_bounds``, ``c`` in
    ``c_bounds``, ``S = s[-1]``), by rejection (:func:`_truncated_draws`: the first ``n``
    inside of ``4 n`` draws, else of up to ``64 n``). At every profile point the
    deviations ``d = |f(theta_j) - f(theta_hat)|`` have a 68.3 % point ``q1`` and a 95.4 % point
    ``q2``; the band is ``sqrt(q1 q2 / 2)``, the sigma of the normal law that matches both in
    the log (for a normal posterior ``q1 = q2 / 2 = sigma``: the linearised band). Where the
    profile is nonlinear in the parameters (the tails of a Gaussian whose position is
    uncertain, an amplitude the markers barely see), the deviations are skewed and heavy-tailed
    and the linearised band misses the truth there (docs/hybrid.md, "The band").
    """
    _, prof = _posterior_profiles(loads, cov, s, opts)
    return _band_of(prof, loads.profile(s))


def sampled_uncertainty(loads: GaussianLoads, cov: np.ndarray, s: np.ndarray,
                        frames: np.ndarray, opts: InverseOptions,
                        turning: tuple[np.ndarray, np.ndarray] | None = None,
                        ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The sampled band (:func:`sampled_profile_band`) and, from the same draws, the
    covariance (3, 3) N^2 of the world-frame resultant: ``(band (n, 2), resultant_cov)``.

    Each draw's resultant is ``int R (I + [dphi (theta_j - theta_hat)]x) f(theta_j) ds``: the
    frames ``R (n, 3, 3)`` of the estimate, turned linearly with the parameters (``turning =
    (s_points, dphi)``, :meth:`InverseProblem.frame_sensitivity`; without it the frames stay),
    the profile not linearised. The covariance is their second moment about the estimate's
    resultant. The linearised ``G cov G^T`` (:func:`resultant_covariance`) is nearly singular
    along the backbone's tangent at a load, where the resultant has only the curvature's
    second-order part, and the errors there are larger than it says: on validation cold Ipopt
    N = 1 estimates fell inside its 68.3 % ellipsoid in 39-67 % of the samples, inside this
    one's in 57-77 % (docs/hybrid.md, "The resultant's covariance, sampled")."""
    kept, prof = _posterior_profiles(loads, cov, s, opts)
    f_hat = loads.profile(s)
    theta_hat = _theta_box(loads, s, opts)[0]
    f_b = np.zeros((prof.shape[0], prof.shape[1], 3))  # the profile has no tangential part
    f_b[:, :, :2] = prof
    if turning is not None:  # + rot x f, rot = dphi (theta_j - theta_hat), f = (f1, f2, 0)
        T = _turning_on(s, turning)  # (P, 3, n)
        # rot[j, k, :] = sum_p (theta_j - theta_hat)_p T[p, :, k], as one matrix product
        rot = ((kept - theta_hat) @ T.reshape(T.shape[0], -1)).reshape(-1, 3, len(s))
        rot = rot.transpose(0, 2, 1)  # (m, n, 3)
        f1, f2 = prof[:, :, 0], prof[:, :, 1]
        f_b[:, :, 0] -= rot[:, :, 2] * f2
        f_b[:, :, 1] += rot[:, :, 2] * f1
        f_b[:, :, 2] = rot[:, :, 0] * f2 - rot[:, :, 1] * f1
    # F = int R f ds as one product: Simpson's weights (the rule of metrics.resultant_force)
    # times the frames, (n, 3 body, 3 world)
    A = (_simpson_weights(s)[:, None, None] * np.swapaxes(frames, 1, 2)).reshape(-1, 3)
    F = f_b.reshape(prof.shape[0], -1) @ A  # (m, 3)
    F_hat = f_hat.ravel() @ A.reshape(len(s), 3, 3)[:, :2, :].reshape(-1, 3)
    D = F - F_hat[None]
    return _band_of(prof, f_hat), D.T @ D / D.shape[0]


def _simpson_weights(s: np.ndarray) -> np.ndarray:
    """``w (n,)`` with ``sum_k w_k f(s_k)`` = ``scipy.integrate.simpson(f, x=s)`` (the rule is
    linear in ``f``: the integrals of the unit vectors); cached per grid."""
    s = np.ascontiguousarray(s, dtype=float)
    return _simpson_weights_of(s.tobytes())


@functools.lru_cache(maxsize=64)
def _simpson_weights_of(s_bytes: bytes) -> np.ndarray:
    from scipy.integrate import simpson

    s = np.frombuffer(s_bytes, dtype=float)
    w = np.asarray(simpson(np.eye(len(s)), x=s, axis=0))
    w.flags.writeable = False
    return w


def _posterior_profiles(loads: GaussianLoads, cov: np.ndarray, s: np.ndarray,
                        opts: InverseOptions) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The band's draws ``(m, P)`` of the Laplace posterior inside the NLP's bounds and their
    body-frame profiles ``(m, n, 2)``."""
    theta_hat, lo, hi = _theta_box(loads, s, opts)
    p = theta_hat.size
    cov = 0.5 * (np.asarray(cov, dtype=float) + np.asarray(cov, dtype=float).T)
    if cov.shape != (p, p) or not np.all(np.isfinite(cov)):
        raise ValueError(f"covariance of shape {cov.shape} for {p} load parameters")
    ev, vecs = np.linalg.eigh(cov)
    factor = vecs * np.sqrt(np.clip(ev, 0.0, None))  # cov = factor factor^T
    kept = _truncated_draws(theta_hat, factor, lo, hi, int(opts.band_samples))
    return kept, _mixture_profiles(kept, loads, s, opts)


def _band_of(prof: np.ndarray, f_hat: np.ndarray) -> np.ndarray:
    """``sqrt(q1 q2 / 2)`` of the deviations ``|f(theta_j) - f_hat|`` at every point."""
    dev = np.abs(prof - f_hat[None])
    q1, q2 = _quantiles(dev.reshape(prof.shape[0], -1), (0.683, 0.954))
    return np.sqrt(q1 * 0.5 * q2).reshape(f_hat.shape)


BAND_DRAW_ROUNDS = (4, 64)
"""Draws of :func:`_truncated_draws` per wanted sample: first ``4 n``, then (only when fewer
than ``n`` of those fall inside the bounds) ``64 n``, at most :data:`BAND_MAX_DRAWS`."""

BAND_MAX_DRAWS = 2**18
"""Cap on the second round of :func:`_truncated_draws` (memory: ``band_samples`` may be 65536)."""


def _truncated_draws(theta_hat: np.ndarray, factor: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                     n: int) -> np.ndarray:  # fmt: skip
    """Up to ``n`` draws ``(m, P)`` of ``N(theta_hat, factor factor^T)`` restricted to the box
    ``[lo, hi]``, by rejection from the fixed draws of :data:`BAND_SEED`: the first ``n``
    inside of ``4 n`` draws, else of up to ``64 n`` (1.5 times as many as the first round's
    rate needs; the posterior of overlapping Gaussians often has
    0.1-5 % of its mass inside). With fewer than ``n`` inside, those are all there is: a band
    from fewer draws, not from draws moved onto the bounds (clipping piles the outside mass up
    at ``|a| = amplitude_max``: on validation data with N = 2, 3 such bands covered the truth at
    88-98 % for +-1 sigma). Only when fewer than ``n / 8`` fall inside do clipped draws make
    up ``n / 8``: a posterior that far outside its bounds has no better description here."""
    p = theta_hat.size
    first, second = BAND_DRAW_ROUNDS
    m_max = max(first * n, min(second * n, BAND_MAX_DRAWS))
    draws = theta_hat + _standard_normal(m_max, p)[: first * n] @ factor.T
    inside = np.all((draws >= lo) & (draws <= hi), axis=1)
    n_in = int(inside.sum())
    if n_in < n and m_max > first * n:  # the second round, as long as the first's rate asks
        m = min(m_max, int(1.5 * first * n * n / max(n_in, 1)))
        draws = theta_hat + _standard_normal(m_max, p)[:m] @ factor.T
        inside = np.all((draws >= lo) & (draws <= hi), axis=1)
    if int(inside.sum()) >= n:
        return draws[inside][:n]
    kept = draws[inside]
    n_min = max(n // 8, 1)
    if kept.shape[0] < n_min:
        extra = np.clip(draws[~inside][: n_min - kept.shape[0]], lo, hi)
        kept = np.vstack([kept, extra])
    return kept


def _quantiles(x: np.ndarray, levels: tuple[float, ...]) -> list[np.ndarray]:
    """Quantiles of ``x (M, m)`` over its rows (``np.quantile``'s linear rule; a sort of the
    contiguous transpose, three times faster than ``np.quantile(axis=0)`` on (512, 100))."""
    srt = np.sort(np.ascontiguousarray(x.T), axis=1)
    out = []
    for q in levels:
        h = (srt.shape[1] - 1) * q
        i = int(math.floor(h))
        j = min(i + 1, srt.shape[1] - 1)
        out.append(srt[:, i] + (h - i) * (srt[:, j] - srt[:, i]))
    return out


def _theta_box(loads: GaussianLoads, s: np.ndarray,
               opts: InverseOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The SI parameter vector ``(ax, [ay], mu, [c])`` of ``loads`` and the NLP's bounds on it."""
    n = loads.n
    S = float(np.max(s))
    blocks = [np.asarray(loads.ax, dtype=float)]
    bounds = [(-opts.amplitude_max, opts.amplitude_max)]
    if opts.directions == "d1d2":
        blocks.append(np.asarray(loads.ay, dtype=float))
        bounds.append((-opts.amplitude_max, opts.amplitude_max))
    blocks.append(np.asarray(loads.mu, dtype=float))
    bounds.append((opts.mu_bounds[0] * S, opts.mu_bounds[1] * S))
    if opts.estimate_c:
        blocks.append(np.asarray(loads.c, dtype=float))
        bounds.append(opts.c_bounds)
    lo = np.concatenate([np.full(n, b[0]) for b in bounds])
    hi = np.concatenate([np.full(n, b[1]) for b in bounds])
    # the estimate itself may sit a rounding error outside (Ipopt's bound relaxation)
    theta = np.concatenate(blocks)
    return theta, np.minimum(lo, theta), np.maximum(hi, theta)


def _mixture_profiles(theta: np.ndarray, loads: GaussianLoads, s: np.ndarray,
                      opts: InverseOptions) -> np.ndarray:  # fmt: skip
    """Body-frame profiles (M, n, 2) N/m of the parameter vectors ``theta (M, P)`` (the layout
    of :func:`_theta_box`; ``ay`` and ``c`` from ``loads`` when not among them)."""
    n = loads.n
    blocks = iter(np.split(theta, theta.shape[1] // n, axis=1))
    ax = next(blocks)
    ay = next(blocks) if opts.directions == "d1d2" else np.broadcast_to(loads.ay, ax.shape)
    mu = next(blocks)
    c = next(blocks) if opts.estimate_c else np.broadcast_to(loads.c, ax.shape)
    g = np.exp(-c[:, None, :] * (s[None, :, None] - mu[:, None, :]) ** 2)  # (M, n, N)
    return g @ np.stack([ax, ay], axis=-1)  # (M, n, 2)


@functools.lru_cache(maxsize=32)
def _standard_normal(m: int, p: int) -> np.ndarray:
    """``(m, p)`` standard normal draws from :data:`BAND_SEED` (read-only, cached)."""
    z = np.random.default_rng(BAND_SEED).standard_normal((m, p))
    z.setflags(write=False)
    return z


def resultant_covariance(loads: GaussianLoads, cov: np.ndarray, s: np.ndarray, frames: np.ndarray,
                         opts: InverseOptions,
                         turning: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:  # fmt: skip
    """Covariance (3, 3) (N^2) of the world-frame resultant from the parameter covariance
    ``cov`` (linearised: ``G cov G^T``, ``G`` from :func:`resultant_jacobian`)."""
    G = resultant_jacobian(loads, s, frames, opts, turning)
    return G @ cov @ G.T


def resultant_jacobian(loads: GaussianLoads, s: np.ndarray, frames: np.ndarray,
                       opts: InverseOptions,
                       turning: tuple[np.ndarray, np.ndarray] | None = None,
                       profile_weight: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """``G (3, P)``: the world-frame resultant's derivative with respect to the SI load
    parameters (``frames (n, 3, 3)`` of the estimate at the profile arc lengths ``s``).
    ``profile_weight (n, 2)`` multiplies the profile's part point by point and component by
    component (the share of the mixture's profile in a fused one), not the frames' part.

    The resultant ``F = int R(s) f(s) ds`` moves with the profile and with the frames: with
    ``turning = (s_points (m,), dphi (m, 3, P))`` (:meth:`InverseProblem.frame_sensitivity`:
    each frame's body-frame rotation per parameter, interpolated linearly to ``s``) the
    frames' part ``R (dphi x f)`` is included. Without it only the profile's: too narrow
    across the loads' plane, where the frames' part is all there is (the profile has no
    tangential component).
    """
    J = loads.profile_jacobian(s, opts.directions, with_c=opts.estimate_c)  # (n, 2, P)
    if profile_weight is not None:
        J = J * _profile_weight(profile_weight, len(s))[:, :, None]
    dF = np.einsum("kij,kjp->pki", frames[:, :, :2], J)  # (P, n, 3): world profile per theta
    if turning is not None:
        f_b = np.zeros((len(s), 3))
        f_b[:, :2] = loads.profile(s)
        d_grid = _turning_on(s, turning)  # (P, 3, n)
        turn = np.cross(np.moveaxis(d_grid, 1, 2), f_b[None, :, :])  # (P, n, 3) body frame
        dF = dF + np.einsum("kij,pkj->pki", frames, turn)
    # Simpson's rule (metrics.resultant_force) as its weights: the integral is linear in dF
    return np.einsum("k,pki->ip", _simpson_weights(s), dF)  # (3, P)


def _turning_on(s: np.ndarray, turning: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``(P, 3, n)``: each frame's body-frame rotation per parameter (``turning = (s_points
    (m,), dphi (m, 3, P))``) interpolated linearly to the arc lengths ``s (n,)`` (``np.interp``'s
    rule, the end values held outside ``s_points``), every column at once."""
    s_pts, dphi = turning
    s_pts = np.asarray(s_pts, dtype=float)
    x = np.clip(np.asarray(s, dtype=float), s_pts[0], s_pts[-1])
    j = np.clip(np.searchsorted(s_pts, x, side="right") - 1, 0, len(s_pts) - 2)
    h = s_pts[j + 1] - s_pts[j]
    t = np.divide(x - s_pts[j], h, out=np.zeros_like(x), where=h > 0)
    lo, hi = dphi[j], dphi[j + 1]  # (n, 3, P)
    return np.transpose(lo + t[:, None, None] * (hi - lo), (2, 1, 0))


def profile_resultant_jacobian(s: np.ndarray, frames: np.ndarray,
                               weight: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """``(3, 2 n)``: the world-frame resultant (N) of a body-frame profile change, per entry of
    the flat profile ``[f_1(s_0), f_2(s_0), f_1(s_1), ...]`` (N/m) at the arc lengths ``s
    (n,)`` with the frames ``(n, 3, 3)``, each entry scaled by ``weight (n, 2)``: ``G P G^T``
    is the resultant's covariance of a profile error with covariance ``P``."""
    n = len(s)
    w = np.ones((n, 2)) if weight is None else _profile_weight(weight, n)
    if np.shape(frames) != (n, 3, 3):
        raise CtcrError(f"frames must have shape ({n}, 3, 3), got {np.shape(frames)}")
    quad = _simpson_weights(s)  # the rule's weights (n,), m
    return np.einsum("k,kij,kj->ikj", quad, frames[:, :, :2], w).reshape(3, 2 * n)


def _profile_weight(weight: Any, n: int) -> np.ndarray:
    """``weight`` as an ``(n, 2)`` float array of shares in [0, 1], or a CtcrError."""
    w = np.asarray(weight, dtype=float)
    if w.shape != (n, 2):
        raise CtcrError(f"profile_weight must have shape ({n}, 2), got {w.shape}")
    if not np.all((w >= 0.0) & (w <= 1.0)):  # NaN fails too
        bad = w[~((w >= 0.0) & (w <= 1.0))][0]
        raise CtcrError(f"profile_weight must be shares in [0, 1], got {float(bad)!r}")
    return w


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
    With ``options.marker_offset = "estimate"`` the marker offset is a nuisance:
    the information on the loads with it unknown (``J`` with the offset profiled out, smaller);
    ``"none"`` (or ``"select"``) gives the bound for exactly registered markers.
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
    prob, layout, params0 = get_problem(robot, q, loads.n, s, opts)
    sol = prob.model.solve(q, loads)
    x = prob.initial_x(sol.w, sol.params, prob.theta_from_loads(loads, S))
    y = prob.model.positions(sol, s)
    ones = np.ones(len(s))
    p = prob.pack(params0, y, ones, layout, None, opts.c, 0.0, opts.marker_noise)
    J = prob.profile_offset(prob.residual_jacobian(x, p, layout, ones), ones)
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

    With ``options.marker_offset = "estimate"`` both have the marker offset profiled out (its least-
    squares value at these loads removed, :meth:`InverseProblem.profile_offset`): the
    linearised model of the loads with the offset unknown, ``3 K_used - 3`` degrees of freedom.
    """
    opts = options or InverseOptions()
    S = robot.length(q)
    y, s = check_markers(markers, s_markers, S)
    mask = (~np.isnan(y).any(axis=1)).astype(float)
    prob, layout, params0 = get_problem(robot, q, loads.n, s, opts)
    w = warm
    if w is None or np.shape(w) != (prob.nw,):
        w = prob.model.solve(q, loads).w
    x = prob.initial_x(w, prob.model.pack_params(q, loads), prob.theta_from_loads(loads, S))
    p = prob.pack(params0, y, mask, layout, None, opts.c, 0.0, opts.marker_noise)
    model_markers = prob.model_markers(x, p, layout)
    r = ((model_markers - np.nan_to_num(y)) * mask[:, None] / opts.marker_noise).reshape(-1)
    J = prob.residual_jacobian(x, p, layout, mask)
    return prob.profile_offset(r, mask), prob.profile_offset(J, mask)

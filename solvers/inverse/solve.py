"""Solving the inverse problem: :func:`estimate_loads` (the starts — the caller's warm guess or
the linear-response cold start, then a multi-start over a grid of ``mu`` — and, with N free, the
choice of N by BIC) and the :class:`ForceEstimate` it returns."""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import time
from typing import Any

import numpy as np

from ctcr_est._checks import check_markers
from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError, MeasurementError, SolverError
from ctcr_est.estimate import ForceEstimate
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot
from ctcr_est.shape import body_to_world
from solvers.compiled import waited_seconds

from ..collocation import CollocationSolution
from .nlp import InverseProblem, IpoptResult, MarkerLayout, get_problem
from .options import InverseOptions, fit_tol_of, profile_grid
from .response import linear_response_guess
from .uncertainty import (
    band_options,
    laplace_covariance,
    linear_profile_band,
    misfit_inflation,
    resultant_jacobian,
    sampled_uncertainty,
)

__all__ = ["budget_clock", "check_markers_suffice", "estimate_loads", "nlp_option_variants"]

log = logging.getLogger(__name__)


def estimate_loads(
    robot: Robot,
    q: Configuration,
    markers: Any,
    n_loads: int | None = None,
    *,
    s_markers: Any = None,
    guess: GaussianLoads | None = None,
    warm: np.ndarray | None = None,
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
    warm : ndarray, optional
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
    deadline = budget_clock() + opts.max_time_s if _deadline is None else _deadline
    robot.check_configuration(q)
    S = robot.length(q)
    y, s = check_markers(markers, s_markers, S)
    mask = (~np.isnan(y).any(axis=1)).astype(float)
    n_used = int(mask.sum())
    if n_loads is None:
        return _estimate_best_n(robot, q, markers, s_markers, opts, max_loads, n_used, deadline,
                                start)  # fmt: skip
    if not isinstance(n_loads, int) or isinstance(n_loads, bool) or n_loads < 1:
        raise ConfigurationError(f"n_loads must be an integer >= 1, got {n_loads!r}")
    if opts.marker_offset == "select":
        return _select_offset(robot, q, markers, n_loads, s_markers, guess, warm, prior, opts,
                              multistart, deadline, start, n_used)  # fmt: skip
    check_markers_suffice(y, s, mask, n_loads, opts.directions, opts.marker_noise,
                          n_nuisance=3 if opts.estimate_offset else 0)  # fmt: skip
    prob, layout, params0 = get_problem(robot, q, n_loads, s, opts)
    prior_p = _prior_precision(prior, prob)
    p = prob.pack(params0, y, mask, layout, prior_p, opts.c, opts.tikhonov, opts.marker_noise)
    fit_tol = fit_tol_of(opts)

    starts: list[tuple[GaussianLoads, np.ndarray | None]] = []
    newton_from: np.ndarray | None = None
    if guess is not None:
        if guess.n != n_loads:
            raise ConfigurationError(f"guess has {guess.n} components, n_loads = {n_loads}")
        starts.append((_clip_guess(guess, S, opts), warm))
    else:
        g0, w_unloaded = linear_response_guess(robot, q, y, s, mask, n_loads, opts)
        starts.append((g0, None))
        newton_from = w_unloaded  # the forward solves at the guesses start from it
    best, tried = _run_starts(prob, robot, q, starts, p, y, mask, layout, newton_from, opts,
                              fit_tol,
                              warm=guess is not None, multistart=multistart,
                              deadline=deadline)  # fmt: skip
    converged = best.success and best.rms <= fit_tol
    loads = best.loads.sorted()
    out = _make_estimate(prob, robot, q, best, loads, opts, start, converged, tried, n_used)
    return out


def _estimate_best_n(robot: Robot, q: Configuration, markers: Any, s_markers: Any,
                     opts: InverseOptions, max_loads: int, n_used: int, deadline: float,
                     start: float) -> ForceEstimate:  # fmt: skip
    """N = 1..max_loads fitted, the smallest BIC ``chi^2 + k ln(3 K_used)`` returned (the BIC of
    every N in ``extra["bic"]``); stops at the first N the markers cannot carry."""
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
        bic = est.objective + est.n_free * math.log(3 * n_used)
        candidates.append((bic, n, est))
    bic, n, best = min(candidates, key=lambda t: t[0])
    best.extra["bic"] = {c[1]: c[0] for c in candidates}
    return _replace_elapsed(best, time.perf_counter() - start)


def nlp_option_variants(opts: InverseOptions) -> list[InverseOptions]:
    """The options of the NLPs that ``estimate_loads`` builds for ``opts``: with
    ``marker_offset="select"`` the fit with the offset and the one without it (in that order,
    as :func:`_select_offset` runs them), else ``opts`` itself."""
    if opts.marker_offset != "select":
        return [opts]
    return [dataclasses.replace(opts, marker_offset=m) for m in ("estimate", "none")]


def budget_clock() -> float:
    """The clock of the time budgets (``InverseOptions.max_time_s``, s): ``time.perf_counter()``
    less the seconds spent waiting for a compile of an NLP's derivatives
    (:func:`solvers.compiled.waited_seconds`, ``"wait"`` mode), which happens once per NLP and
    is not solving. A deadline is ``budget_clock() + max_time_s``."""
    return time.perf_counter() - waited_seconds()


def _select_offset(robot: Robot, q: Configuration, markers: Any, n_loads: int, s_markers: Any,
                   guess: GaussianLoads | None, warm: np.ndarray | None,
                   prior: tuple[np.ndarray, np.ndarray] | None, opts: InverseOptions,
                   multistart: bool, deadline: float, start: float,
                   n_used: int) -> ForceEstimate:  # fmt: skip
    """``marker_offset="select"``: the fit with the marker offset (the caller's starts), then
    the one without it from that fit's loads (a warm start), the smaller BIC ``chi^2 + k ln(3
    K_used)`` kept (both in ``extra["offset_bic"]``). The offset costs 3 parameters, so it is
    kept only where it explains the markers clearly better (a registration error), not where it
    trades with a load near the base. Too few markers for the offset, or no fit with it: the fit
    without it."""
    kw: dict[str, Any] = {"s_markers": s_markers, "prior": prior, "_deadline": deadline}
    shifted_opts, plain_opts = nlp_option_variants(opts)
    try:
        shifted = estimate_loads(robot, q, markers, n_loads, guess=guess, warm=warm,
                                 options=shifted_opts, multistart=multistart, **kw)  # fmt: skip
    except (MeasurementError, SolverError) as err:
        # too few markers for the offset, or every start failed with it: the fit without it
        # (whose own errors, e.g. no usable markers at all, are raised)
        if isinstance(err, SolverError) and err.status == "time_budget":
            raise
        return estimate_loads(robot, q, markers, n_loads, guess=guess, warm=warm,
                              options=plain_opts, multistart=multistart, **kw)  # fmt: skip
    try:
        plain = estimate_loads(robot, q, markers, n_loads, guess=shifted.loads, options=plain_opts,
                               multistart=False, **kw)  # fmt: skip
    except SolverError as err:
        if err.status == "time_budget":
            raise
        plain = None
    bic = {"estimate": shifted.objective + shifted.n_free * math.log(3 * n_used)}
    best = shifted
    if plain is not None:
        bic["none"] = plain.objective + plain.n_free * math.log(3 * n_used)
        if plain.ipopt_success and (bic["none"] <= bic["estimate"] or not shifted.ipopt_success):
            best = plain
    best.extra["offset_bic"] = bic
    best.extra["starts"] = shifted.extra.get("starts", 0) + (
        plain.extra.get("starts", 0) if plain is not None else 0
    )
    return _replace_elapsed(best, time.perf_counter() - start)


def check_markers_suffice(y: np.ndarray, s: np.ndarray, used: np.ndarray, n_loads: int,
                          directions: str, marker_noise: float, *,
                          n_nuisance: int = 0) -> None:  # fmt: skip
    """Raise :class:`MeasurementError` when the usable markers are too few for ``n_loads``
    Gaussians, or one lies farther from the base than its arc length (no shape reaches it).

    Parameters
    ----------
    y : ndarray, shape (K, 3)
        Markers (m), NaN rows missing.
    s : ndarray, shape (K,)
        Their arc lengths (m).
    used : ndarray, shape (K,)
        Which markers are measured (bool, or 0/1).
    n_loads : int
    directions : {"d1d2", "d1"}
        Load parameters per Gaussian: 3 or 2.
    marker_noise : float
        Marker noise sigma (m), part of the reach slack ``5 sigma + 1 mm``.
    n_nuisance : int
        Other parameters the markers must carry (3 for an estimated marker offset).
    """
    used = np.asarray(used) > 0
    n_used = int(used.sum())
    per_load = 3 if directions == "d1d2" else 2
    need = per_load * n_loads + n_nuisance + 1
    if 3 * n_used < need or n_used < 2:
        extra = " and a marker offset" if n_nuisance else ""
        raise MeasurementError(
            f"only {n_used} usable markers (of {len(y)}): {n_loads} Gaussian load(s){extra} need "
            f"at least {max(2, (need + 2) // 3)}"
        )
    with np.errstate(over="ignore"):  # a marker at 1e300 m: inf, refused below by name
        reach = np.linalg.norm(np.nan_to_num(y), axis=1)
    far = used & (reach > s + 5 * marker_noise + 1e-3)
    if far.any():
        k = int(np.flatnonzero(far)[0])
        dist = (
            f"{reach[k]:.4f} m" if np.isfinite(reach[k]) else f"{np.abs(y[k]).max():.4g} m or more"
        )
        raise MeasurementError(
            f"markers[{k}] = {y[k].tolist()} m is {dist} from the base but sits at arc "
            f"length {s[k]:.4f} m: no shape of the robot reaches it (check units and registration)"
        )


def _prior_precision(
    prior: tuple[np.ndarray, np.ndarray] | None, prob: InverseProblem
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(mean, covariance)`` checked against the NLP's ``n_theta`` -> ``(mean, precision)``."""
    if prior is None:
        return None
    mean, cov = prior
    mean = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    if mean.shape != (prob.n_theta,) or cov.shape != (prob.n_theta, prob.n_theta):
        raise ConfigurationError(
            f"prior must be (mean ({prob.n_theta},), covariance ({prob.n_theta}, "
            f"{prob.n_theta})), got {mean.shape}, {cov.shape}"
        )
    return (mean, np.linalg.inv(cov))


def _run_starts(prob: InverseProblem, robot: Robot, q: Configuration,
                starts: list[tuple[GaussianLoads, np.ndarray | None]], p: np.ndarray,
                y: np.ndarray, mask: np.ndarray, layout: MarkerLayout,
                newton_from: np.ndarray | None, opts: InverseOptions, fit_tol: float, *,
                warm: bool, multistart: bool,
                deadline: float) -> tuple[IpoptResult, int]:  # fmt: skip
    """Ipopt from each start until one fits (``fit_tol``, m), then (``multistart``) from a grid
    of ``mu``; returns the best solve and the number of starts tried.

    ``warm``: the first starts are the caller's guess (a warm start; the cold start's guesses
    and the multi-start are not). Raises :class:`SolverError` when the deadline passes or every
    start failed.
    """
    n_loads = prob.n
    S = robot.length(q)
    best: IpoptResult | None = None
    tried = 0
    for attempt in range(2):
        for g, w in starts:
            if budget_clock() > deadline:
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
            res = _solve_from(prob, robot, q, g, w, p, S, opts, y, mask, layout, newton_from,
                              warm=warm and attempt == 0)  # fmt: skip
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
    return best, tried


def _better(a: IpoptResult, b: IpoptResult) -> bool:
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
                y: np.ndarray, mask: np.ndarray, layout: MarkerLayout,
                newton_from: np.ndarray | None = None, warm: bool = False) -> IpoptResult | None:  # fmt: skip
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
    if prob.n_offset:  # the offset starts at its least-squares value for the guess's shape
        used = mask > 0
        delta0 = np.mean(y[used] - prob.model_markers(x0, p, layout)[used], axis=0)
        lim = 0.999 * opts.offset_max
        x0 = prob.initial_x(w, params, prob.theta_from_loads(g, S), np.clip(delta0, -lim, lim))
    res = prob.solve(x0, p, S, opts.c, y, mask, layout, warm=warm)
    return res


def _make_estimate(prob: InverseProblem, robot: Robot, q: Configuration, best: IpoptResult,
                   loads: GaussianLoads, opts: InverseOptions, start: float, converged: bool,
                   tried: int, n_seen: int) -> ForceEstimate:  # fmt: skip
    S = robot.length(q)
    s_grid = profile_grid(S)
    f_body = loads.profile(s_grid)
    model = prob.model
    w = best.x[: prob.nw]
    params = model.pack_params(q, best.loads)
    shape = model.to_shape(
        CollocationSolution(w, params, model.s_points(params), 0.0, 0, 0, "", 0.0)
    )
    R = shape.frames(s_grid)
    f_world = body_to_world(R, f_body)
    cov = band = res_cov = res_jac = None
    if opts.covariance and best.success:
        try:
            # with band_width_std the fixed widths join as nuisance parameters (band_options)
            cov_unsorted = laplace_covariance(prob, best, opts.band_width_std)
            widths = cov_unsorted.shape[0] > prob.n_theta
            b_opts = band_options(opts)
            order = np.argsort(best.loads.mu, kind="stable")
            n_blocks = cov_unsorted.shape[0] // prob.n
            perm = np.concatenate([b * prob.n + order for b in range(n_blocks)])
            cov = cov_unsorted[np.ix_(perm, perm)] * misfit_inflation(
                best.rms, n_seen, prob.n_free, opts
            )
            dphi = prob.frame_sensitivity(best.x, best.params, widths)[..., perm]
            turning = (shape.s, dphi)
            res_jac = resultant_jacobian(loads, s_grid, R, b_opts, turning)
            # one set of posterior draws for the band and the resultant's covariance
            if "sampled" in (opts.band, opts.resultant_cov):
                band, res_cov = sampled_uncertainty(loads, cov, s_grid, R, b_opts, turning)
            if opts.band == "linear":
                band = linear_profile_band(loads, cov, s_grid, b_opts)
            if opts.resultant_cov == "linear":
                res_cov = res_jac @ cov @ res_jac.T
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as err:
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
        resultant_jacobian=res_jac,
        ipopt_success=bool(best.success),
        fits=bool(best.rms <= fit_tol_of(opts)),
        objective=chi2,
        n_free=prob.n_free,
        marker_offset=prob.marker_offset(best.x),
        extra={"starts": tried, "nlp_build_s": prob.build_s},
    )


def _replace_elapsed(est: ForceEstimate, elapsed: float) -> ForceEstimate:
    return dataclasses.replace(est, elapsed_s=elapsed)

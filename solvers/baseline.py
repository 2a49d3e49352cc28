"""The optimisation baseline: single shooting of the kinostatic model inside least squares.

This is the approach of the seed paper's reference [6] (a Gaussian-mixture load fitted to the
robot's shape by a nonlinear least-squares solver that integrates the kinostatic model at every
evaluation), implemented as well as we can so that comparisons with the Ipopt inverse problem
(:mod:`solvers.inverse`) are about the formulation, not a strawman:

* parameters ``z = (ax_1..ax_N, [ay_1..ay_N], mu_1/S..mu_N/S)`` (N/m, N/m, fraction of ``S``),
  ``c`` fixed; bounds ``|a| <= a_max`` and ``mu_lo <= mu/S <= mu_hi``;
* residuals (dimensionless; the cost ``1/2 |r|^2`` is exactly the Ipopt objective without a
  prior)::

      r = [ (p(s_k; z) - y_k) / sigma   for every used (non-NaN) marker k, 3 rows each,
            sqrt(lambda) * a / (1 N/m)  for every amplitude component ]

  where ``p(s; z)`` is the backbone of :func:`solvers.shooting.solve_shooting`;
* ``scipy.optimize.least_squares``, trust-region reflective with the bounds, ``x_scale`` set by
  the physics (1 N/m for amplitudes, the Gaussian's ``sigma = 1/sqrt(2c)`` for ``mu``);
* the Jacobian of the marker rows by forward differences with the step ``fd_step * x_scale``
  (stepping backwards at an upper bound), the Tikhonov rows exactly;
* every shooting solve is warm-started (``warm=``) from the base unknowns of the current
  iterate, so a residual or Jacobian-column evaluation is a few Newton steps instead of a
  continuation from the unloaded robot; continuation is the automatic fallback;
* the cold start is :func:`solvers.inverse.linear_response_guess`, the same guess the Ipopt cold
  start uses; ``guess=`` warm-starts the parameters (``warm=`` also the shooting).

Each residual evaluation costs one shooting solve and each Jacobian ``len(z)`` more, which is why
the approach is slow (the paper's [6] reports 2.1 s per estimate). ``ForceEstimate.extra`` counts
them (``n_shooting``) and says how many fell back to continuation (``n_continuation``).
"""

from __future__ import annotations

import logging
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from ctcr_est._checks import check_markers
from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError, SolverError
from ctcr_est.estimate import ForceEstimate
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot
from ctcr_est.shape import Shape, body_to_world

from .inverse import (
    InverseOptions,
    check_markers_suffice,
    linear_response_guess,
    profile_band,
    profile_grid,
)
from .shooting import ShootingOptions, solve_shooting

__all__ = ["BaselineOptions", "estimate_baseline"]

log = logging.getLogger(__name__)

_A_REF = 1.0  # N/m, amplitude scale of the Tikhonov term and of x_scale


def _default_shooting() -> ShootingOptions:
    return ShootingOptions(rtol=1e-9, atol=1e-11)


@dataclass(frozen=True)
class BaselineOptions:
    """Options of the least-squares (single-shooting) baseline.

    Attributes
    ----------
    marker_noise : float
        Marker noise standard deviation ``sigma`` (m) dividing the marker residuals; also the
        scale of the "fits to the noise level" test.
    tikhonov : float
        Weight ``lambda`` of the amplitude penalty ``sqrt(lambda) a / (1 N/m)`` (dimensionless),
        the same term as :class:`solvers.inverse.InverseOptions`.
    amplitude_max : float
        Bound on every amplitude component (N/m).
    mu_bounds : (float, float)
        Bounds on ``mu / S``, inside (0, 1).
    c : float
        Concentration of every component (1/m^2), fixed.
    directions : {"d1d2", "d1"}
        Estimate both body components, or ``ax`` only (``ay = 0``).
    ftol, xtol, gtol : float
        ``scipy.optimize.least_squares`` tolerances.
    max_nfev : int
        Residual evaluations (shooting solves outside the Jacobian) before giving up.
    fd_step : float
        Forward-difference step in units of ``x_scale`` (1 N/m for amplitudes, ``sigma_c / S``
        for ``mu / S``). The inner solves stop at a boundary residual of ``shooting.tol``, which
        puts noise of a few 1e-5 (relative) on a Jacobian at 1e-4 and truncation error of about
        2e-4 at 1e-3 (measured on the paper robot); 3e-4 balances the two.
    fit_factor : float
        A solution "fits" when the RMS marker residual is at most ``fit_factor * sigma + 1e-6`` m
        (as in the Ipopt inverse).
    shooting : ShootingOptions
        Options of every inner forward solve (integration tolerances a little looser than the
        reference's default: ``rtol = 1e-9``, ``atol = 1e-11``, far below the marker noise).
    """

    marker_noise: float = 1e-4
    tikhonov: float = 1e-3
    amplitude_max: float = 3.0
    mu_bounds: tuple[float, float] = (0.01, 0.99)
    c: float = 1000.0
    directions: str = "d1d2"
    ftol: float = 1e-8
    xtol: float = 1e-8
    gtol: float = 1e-8
    max_nfev: int = 100
    fd_step: float = 3e-4
    fit_factor: float = 3.0
    shooting: ShootingOptions = field(default_factory=_default_shooting)

    def __post_init__(self) -> None:
        for name in (
            "marker_noise",
            "amplitude_max",
            "c",
            "ftol",
            "xtol",
            "gtol",
            "fd_step",
            "fit_factor",
        ):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not (math.isfinite(value) and value > 0)
            ):
                raise ConfigurationError(f"BaselineOptions.{name} must be > 0, got {value!r}")
        tik = self.tikhonov
        if (
            isinstance(tik, bool)
            or not isinstance(tik, (int, float))
            or not (math.isfinite(tik) and tik >= 0)
        ):
            raise ConfigurationError(f"BaselineOptions.tikhonov must be >= 0, got {tik!r}")
        try:
            lo, hi = (float(v) for v in self.mu_bounds)
        except (TypeError, ValueError) as err:
            raise ConfigurationError(
                f"BaselineOptions.mu_bounds must be two numbers, got {self.mu_bounds!r}"
            ) from err
        if not 0.0 < lo < hi < 1.0:
            raise ConfigurationError(
                f"BaselineOptions.mu_bounds must satisfy 0 < lo < hi < 1, got {self.mu_bounds!r}"
            )
        if self.directions not in ("d1d2", "d1"):
            raise ConfigurationError(
                f"BaselineOptions.directions must be 'd1d2' or 'd1', got {self.directions!r}"
            )
        if (
            isinstance(self.max_nfev, bool)
            or not isinstance(self.max_nfev, (int, np.integer))
            or self.max_nfev < 1
        ):
            raise ConfigurationError(
                f"BaselineOptions.max_nfev must be an integer >= 1, got {self.max_nfev!r}"
            )
        if not isinstance(self.shooting, ShootingOptions):
            raise ConfigurationError(
                f"BaselineOptions.shooting must be ShootingOptions, got "
                f"{type(self.shooting).__name__}"
            )

    def inverse_options(self) -> InverseOptions:
        """The :class:`InverseOptions` with the same noise, penalty, bounds and ``c``.

        Used for the cold-start guess and the profile band, so both solvers share them.
        """
        return InverseOptions(
            marker_noise=self.marker_noise,
            tikhonov=self.tikhonov,
            amplitude_max=self.amplitude_max,
            mu_bounds=self.mu_bounds,
            c=self.c,
            directions=self.directions,
            fit_factor=self.fit_factor,
            marker_offset="none",  # the baseline fits the markers as given
        )


@dataclass
class _Point:
    """One forward solve at parameters ``z``."""

    shape: Shape
    markers: np.ndarray  # (K_used, 3) model marker positions (m)
    unknowns: np.ndarray  # shooting base unknowns


class _Evaluator:
    """Residuals and forward-difference Jacobian of the baseline, with warm-started shooting."""

    def __init__(
        self,
        robot: Robot,
        q: Configuration,
        y_used: np.ndarray,
        s_used: np.ndarray,
        n_loads: int,
        opts: BaselineOptions,
        lb: np.ndarray,
        ub: np.ndarray,
        x_scale: np.ndarray,
        unknowns: np.ndarray | None,
    ) -> None:
        self.robot = robot
        self.q = q
        self.S = robot.length(q)
        self.y = y_used
        self.s = s_used
        self.n = n_loads
        self.opts = opts
        self.lb, self.ub = lb, ub
        self.steps = opts.fd_step * x_scale
        self.n_amp = n_loads * (2 if opts.directions == "d1d2" else 1)
        self.sqrt_lam = math.sqrt(opts.tikhonov) / _A_REF
        self.anchor = unknowns  # base unknowns of the current iterate
        self.cache: OrderedDict[bytes, _Point] = OrderedDict()
        self.n_solves = 0
        self.n_continuation = 0
        self.n_failed = 0
        self.shooting_s = 0.0

    # ------------------------------------------------------------------ packing
    def loads(self, z: np.ndarray) -> GaussianLoads:
        n = self.n
        ax = z[:n]
        ay = z[n : 2 * n] if self.opts.directions == "d1d2" else np.zeros(n)
        mu = z[self.n_amp :] * self.S
        return GaussianLoads(tuple(ax), tuple(ay), tuple(mu), (self.opts.c,) * n)

    # ------------------------------------------------------------------ forward solves
    def solve(self, z: np.ndarray, warm: np.ndarray | None) -> _Point | None:
        """Shooting at ``z`` from ``warm``; None when it fails (counted)."""
        t0 = time.perf_counter()
        self.n_solves += 1
        try:
            shape = solve_shooting(
                self.robot, self.q, self.loads(z), options=self.opts.shooting, warm=warm
            )
        except SolverError as err:
            self.n_failed += 1
            log.debug("baseline: shooting failed at z=%s: %s", z, err)
            return None
        finally:
            self.shooting_s += time.perf_counter() - t0
        if not shape.info.extra.get("warm_started", False):
            self.n_continuation += 1
        return _Point(shape, shape.position(self.s), np.asarray(shape.info.unknowns))

    def point(self, z: np.ndarray) -> _Point | None:
        key = np.asarray(z, dtype=float).tobytes()
        pt = self.cache.get(key)
        if pt is None:
            pt = self.solve(z, self.anchor)
            if pt is None:
                return None
            self.cache[key] = pt
            while len(self.cache) > 4:
                self.cache.popitem(last=False)
        return pt

    # ------------------------------------------------------------------ least-squares callbacks
    def residuals(self, z: np.ndarray) -> np.ndarray:
        pt = self.point(z)
        n_rows = self.y.size + self.n_amp
        if pt is None:  # least_squares shrinks the trust region on a non-finite residual
            return np.full(n_rows, np.inf)
        r_markers = ((pt.markers - self.y) / self.opts.marker_noise).reshape(-1)
        return np.concatenate([r_markers, self.sqrt_lam * z[: self.n_amp]])

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        base = self.point(z)
        if base is None:
            raise SolverError(
                f"baseline: shooting failed at an accepted iterate z = {z.tolist()}",
                status="shooting_failed",
            )
        self.anchor = base.unknowns  # z is the current iterate: warm-start everything from it
        P = z.size
        J = np.zeros((self.y.size + self.n_amp, P))
        for j in range(P):
            col = None
            for sign in (1.0, -1.0) if z[j] + self.steps[j] <= self.ub[j] else (-1.0, 1.0):
                h = sign * self.steps[j]
                zj = z.copy()
                zj[j] += h
                if not self.lb[j] <= zj[j] <= self.ub[j]:
                    continue
                pt = self.solve(zj, base.unknowns)
                if pt is not None:
                    col = ((pt.markers - base.markers) / (self.opts.marker_noise * h)).reshape(-1)
                    break
            if col is None:
                raise SolverError(
                    f"baseline: shooting failed on both sides of z[{j}] = {z[j]!r} "
                    f"(step {self.steps[j]:.2e}) for the finite-difference Jacobian",
                    status="jacobian_failed",
                )
            J[: self.y.size, j] = col
        J[self.y.size + np.arange(self.n_amp), np.arange(self.n_amp)] = self.sqrt_lam
        return J


def _z_from_loads(
    g: GaussianLoads, S: float, opts: BaselineOptions, lb: np.ndarray, ub: np.ndarray
) -> np.ndarray:
    parts = [np.asarray(g.ax, dtype=float)]
    if opts.directions == "d1d2":
        parts.append(np.asarray(g.ay, dtype=float))
    parts.append(np.asarray(g.mu, dtype=float) / S)
    z = np.concatenate(parts)
    # strictly inside the bounds (least_squares' TRF wants an interior start)
    margin = 1e-6 * (ub - lb)
    return np.clip(z, lb + margin, ub - margin)


def estimate_baseline(
    robot: Robot,
    q: Configuration,
    markers: Any,
    n_loads: int,
    *,
    s_markers: Any = None,
    guess: GaussianLoads | None = None,
    warm: np.ndarray | None = None,
    options: BaselineOptions | None = None,
) -> ForceEstimate:
    """Estimate a Gaussian-mixture load by least squares over single-shooting solves.

    Parameters
    ----------
    robot : Robot
    q : Configuration
        Valid, nested configuration of ``robot``.
    markers : array_like, shape (K, 3)
        Measured marker positions in the base frame (m); NaN rows are missing markers.
    n_loads : int
        Number of Gaussians ``N`` (>= 1).
    s_markers : array_like, shape (K,), optional
        Marker arc lengths (m); default ``K`` evenly spaced on (0, S].
    guess : GaussianLoads, optional
        Initial parameters (``N`` components; ``c`` is replaced by ``options.c``, values are
        clipped into the bounds). Default: :func:`solvers.inverse.linear_response_guess`, the
        Ipopt cold start.
    warm : array_like, shape (5 + m,), optional
        Shooting base unknowns of a solve near the guess, e.g. ``info.unknowns`` of the
        previous frame's estimate; default: continuation from the unloaded robot at the start.
    options : BaselineOptions, optional

    Returns
    -------
    ForceEstimate
        ``mode="baseline"``; ``loads`` sorted by ``mu``; ``s`` (50,) m, ``f_body`` (50, 2) and
        ``f_world`` (50, 3) N/m (world vectors from the solved frames); ``residual`` the RMS
        marker residual (m); ``status`` least_squares' message; ``iterations`` its ``nfev``;
        ``converged`` least_squares' success and a fit at the noise level
        (``fit_factor * sigma + 1e-6`` m); ``covariance`` the Gauss-Newton covariance of
        ``(ax, [ay], mu)`` (SI, sorted components) and ``f_body_std`` its profile band;
        ``markers_model`` (K, 3) m (NaN rows where the measurement is missing). ``extra``:
        ``nfev``, ``njev``, ``n_shooting`` (forward solves), ``n_continuation`` (of them, the
        ones that fell back to continuation), ``n_shooting_failed``, ``shooting_s``,
        ``guess_s``, ``guess`` (the initial loads), ``cost``, ``chi2``, ``n_free`` and
        ``unknowns`` (the final shooting base unknowns, for ``warm=``).

    Raises
    ------
    MeasurementError
        Wrong shapes, fewer usable markers than the problem needs, markers far from any shape.
    ConfigurationError
        Invalid configuration, options, ``n_loads`` or guess.
    SolverError
        When the shooting fails at the initial point or around an accepted iterate.
    """
    opts = options if options is not None else BaselineOptions()
    if not isinstance(opts, BaselineOptions):
        raise ConfigurationError(f"options must be BaselineOptions, got {type(opts).__name__}")
    start = time.perf_counter()
    robot.check_configuration(q)
    if not isinstance(n_loads, (int, np.integer)) or isinstance(n_loads, bool) or n_loads < 1:
        raise ConfigurationError(f"n_loads must be an integer >= 1, got {n_loads!r}")
    n_loads = int(n_loads)
    S = robot.length(q)
    y, s = check_markers(markers, s_markers, S)
    used = _usable_markers(y, s, n_loads, opts)
    bounds = _Bounds.of(n_loads, S, opts)
    t_guess = time.perf_counter()
    guess = _initial_guess(robot, q, y, s, used, n_loads, guess, opts)
    guess_s = time.perf_counter() - t_guess
    z0 = _z_from_loads(guess, S, opts, bounds.lb, bounds.ub)

    ev = _Evaluator(
        robot, q, y[used], s[used], n_loads, opts, bounds.lb, bounds.ub, bounds.x_scale,
        None if warm is None else np.asarray(warm, dtype=float),
    )  # fmt: skip
    _start_point(ev, z0, warm is not None)
    res = least_squares(
        ev.residuals,
        z0,
        jac=ev.jacobian,
        bounds=(bounds.lb, bounds.ub),
        method="trf",
        x_scale=bounds.x_scale,
        ftol=opts.ftol,
        xtol=opts.xtol,
        gtol=opts.gtol,
        max_nfev=opts.max_nfev,
    )
    z = res.x
    final = ev.point(z)
    if final is None:  # pragma: no cover - res.x was evaluated successfully
        raise SolverError("baseline: shooting failed at the solution", status="shooting_failed")
    return _estimate(ev, res, final, y, used, guess, guess_s, start)


def _estimate(
    ev: _Evaluator,
    res: Any,
    final: _Point,
    y: np.ndarray,
    used: np.ndarray,
    guess: GaussianLoads,
    guess_s: float,
    start: float,
) -> ForceEstimate:
    """The :class:`ForceEstimate` of :func:`estimate_baseline` from least_squares' result
    ``res`` and the forward solve at its solution ``final``, for the markers ``y (K, 3)`` of
    which ``used`` were measured (see its Returns)."""
    S, opts = ev.S, ev.opts
    z = res.x
    loads_raw = ev.loads(z)
    order = np.argsort(loads_raw.mu, kind="stable")
    loads = loads_raw.sorted()
    s_grid = profile_grid(S)
    f_body = loads.profile(s_grid)
    R = final.shape.frames(s_grid)
    f_world = body_to_world(R, f_body)
    d = final.markers - ev.y
    rms = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    markers_model = np.full_like(y, np.nan)
    markers_model[used] = final.markers
    cov, band = _covariance(res.jac, order, loads, S, s_grid, opts)

    fit_tol = opts.fit_factor * opts.marker_noise + 1e-6
    success = bool(res.success)
    converged = success and rms <= fit_tol
    status = str(res.message) if converged or not success else f"poor_fit: {res.message}"
    elapsed = time.perf_counter() - start
    log.debug(
        "baseline: N=%d %s in %.2f s (%d shooting solves, %d by continuation), rms %.2e m",
        loads.n, status, elapsed, ev.n_solves, ev.n_continuation, rms,
    )  # fmt: skip
    return ForceEstimate(
        s=s_grid,
        f_body=f_body,
        f_world=f_world,
        loads=loads,
        mode="baseline",
        converged=converged,
        residual=rms,
        elapsed_s=elapsed,
        status=status,
        iterations=int(res.nfev),
        f_body_std=band,
        covariance=cov,
        markers_model=markers_model,
        objective=2.0 * float(res.cost),  # chi^2 + penalty, as the Ipopt problem's
        n_free=int(z.size),
        extra={
            "nfev": int(res.nfev),
            "njev": int(res.njev) if res.njev is not None else 0,
            "n_shooting": ev.n_solves,
            "n_continuation": ev.n_continuation,
            "n_shooting_failed": ev.n_failed,
            "shooting_s": ev.shooting_s,
            "guess_s": guess_s,
            "guess": guess,
            "cost": float(res.cost),
            "chi2": float(np.sum((d / opts.marker_noise) ** 2)),
            "optimality": float(res.optimality),
            "unknowns": final.unknowns.copy(),
        },
    )


def _usable_markers(
    y: np.ndarray, s: np.ndarray, n_loads: int, opts: BaselineOptions
) -> np.ndarray:
    """The measured (non-NaN) markers ``(K,)`` bool, checked as the Ipopt problem checks them
    (:func:`solvers.inverse.check_markers_suffice`)."""
    used = ~np.isnan(y).any(axis=1)
    check_markers_suffice(y, s, used, n_loads, opts.directions, opts.marker_noise)
    return used


@dataclass(frozen=True)
class _Bounds:
    """Bounds ``lb``, ``ub`` and ``x_scale`` of the parameters ``z = (ax, [ay], mu / S)``."""

    lb: np.ndarray
    ub: np.ndarray
    x_scale: np.ndarray

    @classmethod
    def of(cls, n_loads: int, S: float, opts: BaselineOptions) -> _Bounds:
        """``|a| <= amplitude_max``, ``mu / S`` within ``mu_bounds``; scales 1 N/m and the
        Gaussian's ``sigma / S``."""
        n_amp = n_loads * (2 if opts.directions == "d1d2" else 1)
        a_max = opts.amplitude_max
        lb = np.concatenate([np.full(n_amp, -a_max), np.full(n_loads, opts.mu_bounds[0])])
        ub = np.concatenate([np.full(n_amp, a_max), np.full(n_loads, opts.mu_bounds[1])])
        sigma_c = 1.0 / math.sqrt(2.0 * opts.c)
        x_scale = np.concatenate([np.full(n_amp, _A_REF), np.full(n_loads, sigma_c / S)])
        return cls(lb, ub, x_scale)


def _initial_guess(
    robot: Robot,
    q: Configuration,
    y: np.ndarray,
    s: np.ndarray,
    used: np.ndarray,
    n_loads: int,
    guess: GaussianLoads | None,
    opts: BaselineOptions,
) -> GaussianLoads:
    """The caller's ``guess`` (checked), else the Ipopt cold start's linear-response guess."""
    if guess is None:
        mask = used.astype(float)
        guess, _ = linear_response_guess(robot, q, y, s, mask, n_loads, opts.inverse_options())
    elif not isinstance(guess, GaussianLoads):
        raise ConfigurationError(f"guess must be GaussianLoads, got {type(guess).__name__}")
    elif guess.n != n_loads:
        raise ConfigurationError(f"guess has {guess.n} components, n_loads = {n_loads}")
    return guess


def _start_point(ev: _Evaluator, z0: np.ndarray, warm: bool) -> None:
    """Solve at the initial parameters ``z0`` (from the warm start, then by continuation if
    that fails) and anchor the evaluator's warm starts there."""
    first = ev.point(z0)
    if first is None and warm:
        ev.anchor = None  # a bad warm start: retry by continuation
        first = ev.point(z0)
    if first is None:
        raise SolverError(
            f"baseline: shooting failed at the initial guess {ev.loads(z0)} for robot "
            f"{ev.robot.name!r}, q.alpha={ev.q.alpha}, q.beta={ev.q.beta}",
            status="initial_point_failed",
        )
    ev.anchor = first.unknowns


def _covariance(
    jac: Any,
    order: np.ndarray,
    loads: GaussianLoads,
    S: float,
    s_grid: np.ndarray,
    opts: BaselineOptions,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Gauss-Newton covariance of the SI parameters ``(ax, [ay], mu)`` from least_squares'
    Jacobian, components sorted by mu (``order``), and its profile band (50, 2) N/m; both None
    (logged) when ``J^T J`` is singular."""
    n_loads = loads.n
    n_amp = n_loads * (2 if opts.directions == "d1d2" else 1)
    cov = band = None
    try:
        J = np.asarray(jac)
        T = np.concatenate([np.full(n_amp, 1.0), np.full(n_loads, S)])  # d theta_si / d z
        cov_z = np.linalg.inv(J.T @ J)
        n_blocks = J.shape[1] // n_loads
        perm = np.concatenate([b * n_loads + order for b in range(n_blocks)])
        cov = (T[:, None] * cov_z * T[None, :])[np.ix_(perm, perm)]
        band = profile_band(loads, cov, s_grid, opts.inverse_options())
    except np.linalg.LinAlgError as err:
        log.warning("baseline: Gauss-Newton covariance failed: %s", err)
    return cov, band

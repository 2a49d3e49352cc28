"""Reference forward solver: the Rucker-Jones-Webster (2010) kinostatic model by shooting.

Model (SI units, world frame for ``p, n, m``; body frame = tube 1's material frame)::

    p' = R e3                     R' = R [u_1]x
    n' = -f(s)                    m' = -p' x n
    theta_i' = u_iz - u_1z        u_iz' = -(k_ib / k_it) kappa_i u_iy      (tube i present)
    u_1xy = ( (R^T m)_xy + sum_i k_ib R_z(theta_i) (kappa_i, 0) ) / sum_i k_ib
    u_i   = R_z(theta_i)^T u_1xy  (+ u_iz e3)

with ``f(s) = R(s) [fx(s), fy(s), 0]`` (follower, Gaussian mixture), the sums over the tubes
present at ``s`` and ``kappa_i`` zero outside tube i's curved part. Base: ``p(0) = 0``,
``R(0) = Rz(alpha_1 - beta_1 u_1z(0))``, ``theta_i(0) = (alpha_i - beta_i u_iz(0)) - (alpha_1 -
beta_1 u_1z(0))`` (transmission-length twist), ``m(0) = R(0) (m_bx, m_by, sum_i k_it u_iz(0))``.
Unknowns: ``n(0)`` (3), the base bending moment ``(m_bx, m_by)`` (2) and every ``u_iz(0)`` (m).
Conditions: ``n(S) = F_tip``, ``m(S) = M_tip`` (world frame) and ``u_iz = 0`` at the distal end
of every tube i >= 2 (free torsion; tube 1's is part of ``m(S)``).

The integration runs segment by segment (split at every transition point) with
``scipy.integrate.solve_ivp`` (DOP853) in dimensionless variables (length ``S``, stiffness
``sum k_ib``). The Newton Jacobian is a forward difference computed by integrating all perturbed
copies in one stacked system on a common step sequence. The target is reached by continuation
from the unloaded, aligned configuration (loads scaled up, relative rotations ``alpha_i -
alpha_1`` wrapped to (-pi, pi] turned in), which both finds heavily loaded or multistable
equilibria and picks the branch the robot reaches from there.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.integrate import solve_ivp

from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError, SolverError
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot
from ctcr_est.shape import Shape, SolveInfo

__all__ = ["ShootingOptions", "solve_shooting"]

log = logging.getLogger(__name__)

_WARM_NEWTON = 6  # Newton iterations tried from a warm start before falling back to continuation
_WARM_LIMIT = 1e2  # warm starts beyond this (dimensionless) max-norm are ignored


@dataclass(frozen=True)
class ShootingOptions:
    """Options of the shooting solver.

    Attributes
    ----------
    rtol, atol : float
        Integrator tolerances (dimensionless state).
    tol : float
        Convergence threshold on the max-norm of the dimensionless boundary residual.
    max_newton : int
        Newton iterations per continuation step.
    fd_step : float
        Forward-difference step for the Jacobian (dimensionless unknowns).
    max_rotation_step : float
        Largest change of a relative rotation per continuation step (rad).
    min_step : float
        Smallest continuation step (fraction of the path) before giving up.
    n_points : int
        Output samples along the backbone (segment boundaries are added).
    max_time_s : float
        Wall-time budget of one solve (s); exceeding it raises :class:`SolverError` with status
        ``"time_budget"`` saying how far continuation got. A solve of the shipped robots takes
        0.1-0.5 s; a load far beyond any equilibrium the robot can hold would otherwise keep the
        integrator busy for minutes.
    max_iterations : int
        Budget of Newton iterations over the whole continuation (status ``"iteration_budget"``).
    """

    rtol: float = 1e-11
    atol: float = 1e-13
    tol: float = 1e-9
    max_newton: int = 25
    fd_step: float = 1e-7
    max_rotation_step: float = 0.6
    min_step: float = 1.0 / 4096
    n_points: int = 201
    max_time_s: float = 20.0
    max_iterations: int = 2000

    def __post_init__(self) -> None:
        for name in (
            "rtol", "atol", "tol", "fd_step", "max_rotation_step", "min_step", "max_time_s"
        ):  # fmt: skip
            value = getattr(self, name)
            if not (
                isinstance(value, (int, float))
                and not isinstance(value, bool)
                and math.isfinite(value)
                and value > 0
            ):
                raise ConfigurationError(f"ShootingOptions.{name} must be > 0, got {value!r}")
        for name, least in (("max_newton", 1), ("n_points", 2), ("max_iterations", 1)):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool)):
                raise ConfigurationError(
                    f"ShootingOptions.{name} must be an integer, got {value!r}"
                )
            if value < least:
                raise ConfigurationError(
                    f"ShootingOptions.{name} must be >= {least}, got {value!r}"
                )


class _OverBudget(Exception):
    """Raised from the integrator's right-hand side when the solve's wall time is spent (not a
    SolverError: Newton's line search treats those as a failed trial step)."""


class _Problem:
    """Dimensionless data of one (robot, q, loads, tip load) problem."""

    deadline: float = math.inf  # time.perf_counter() value at which the solve gives up

    def __init__(
        self,
        robot: Robot,
        q: Configuration,
        loads: GaussianLoads,
        tip_force: np.ndarray,
        tip_moment: np.ndarray,
    ) -> None:
        self.robot = robot
        self.mt = robot.n_tubes
        self.S = robot.length(q)
        self.segments = robot.segments(q)
        kb = robot.bending_stiffness
        kt = robot.torsional_stiffness
        self.K = float(kb.sum())
        self.L = self.S
        self.F = self.K / self.L**2
        self.M = self.K / self.L
        self.kb = kb / self.K
        self.kt = kt / self.K
        self.kappa = robot.kappa * self.L
        self.alpha = np.asarray(q.alpha)
        self.beta = np.asarray(q.beta) / self.L
        self.rel = q.relative_rotations()
        self.ends = np.array([robot.tubes[i].L + q.beta[i] for i in range(self.mt)]) / self.L
        self.a = np.column_stack([loads.ax, loads.ay]) * (self.L / self.F) if loads.n else None
        self.mu = np.asarray(loads.mu) / self.L
        self.c = np.asarray(loads.c) * self.L**2
        self.tip_force = tip_force / self.F
        self.tip_moment = tip_moment / self.M
        self.has_load = bool(loads.n) or bool(np.any(tip_force)) or bool(np.any(tip_moment))
        # per-segment stiffness tables
        self.seg_data = []
        for seg in self.segments:
            present = np.array(seg.present, dtype=float)
            curved = np.array(seg.curved, dtype=float)
            kb_p = self.kb * present
            kap = self.kappa * curved
            self.seg_data.append(
                (
                    seg.s0 / self.L,
                    seg.s1 / self.L,
                    present,
                    kb_p,
                    kap,
                    kb_p.sum(),
                    self.kb / self.kt * kap,
                )
            )
        self.n_state = 18 + 2 * self.mt
        self.n_unknown = 5 + self.mt

    # ---------------------------------------------------------------- base state
    def initial_state(self, x: np.ndarray, t: float) -> np.ndarray:
        """Stacked base states for unknown columns ``x`` (n_unknown, nc) at continuation ``t``."""
        mt = self.mt
        nc = x.shape[1]
        n0 = x[0:3]
        mb = x[3:5]
        uz = x[5 : 5 + mt]
        alpha = self.alpha[0] + t * self.rel
        mat_angle = alpha[:, None] - self.beta[:, None] * uz  # (mt, nc)
        psi = mat_angle[0]
        theta = mat_angle - psi
        c, s = np.cos(psi), np.sin(psi)
        R = np.zeros((3, 3, nc))
        R[0, 0], R[0, 1], R[1, 0], R[1, 1], R[2, 2] = c, -s, s, c, 1.0
        m_body = np.vstack([mb, (self.kt[:, None] * uz).sum(axis=0)])
        m0 = np.einsum("abc,bc->ac", R, m_body)
        y = np.zeros((self.n_state, nc))
        y[3:12] = R.reshape(9, nc)
        y[12:15] = n0
        y[15:18] = m0
        y[18 : 18 + mt] = theta
        y[18 + mt :] = uz
        return y

    def curvature(self, y: np.ndarray, seg: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Backbone curvature u_1 (3, nc), tube-frame u_iy (mt, nc) and R (3, 3, nc)."""
        _, _, _, kb_p, kap, kb_sum, _ = self.seg_data[seg]
        mt = self.mt
        R = y[3:12].reshape(3, 3, -1)
        m = y[15:18]
        theta = y[18 : 18 + mt]
        uz = y[18 + mt :]
        mloc = np.einsum("bac,bc->ac", R, m)  # R^T m
        ct, st = np.cos(theta), np.sin(theta)
        w = (kb_p * kap)[:, None]
        ux = (mloc[0] + (w * ct).sum(axis=0)) / kb_sum
        uy = (mloc[1] + (w * st).sum(axis=0)) / kb_sum
        u = np.vstack([ux, uy, uz[0]])
        uiy = -st * ux + ct * uy
        return u, uiy, R

    def rhs(self, s: float, yflat: np.ndarray, seg: int, t: float) -> np.ndarray:
        if time.perf_counter() > self.deadline:
            raise _OverBudget
        y = yflat.reshape(self.n_state, -1)
        _, _, present, _, _, _, tors = self.seg_data[seg]
        mt = self.mt
        u, uiy, R = self.curvature(y, seg)
        n = y[12:15]
        uz = y[18 + mt :]
        dy = np.empty_like(y)
        e3 = R[:, 2, :]
        dy[0:3] = e3
        # R' = R [u]x : columns  R u x e_j
        ux, uy, uzb = u
        dR = np.empty_like(R)
        dR[:, 0] = R[:, 1] * uzb - R[:, 2] * uy
        dR[:, 1] = -R[:, 0] * uzb + R[:, 2] * ux
        dR[:, 2] = R[:, 0] * uy - R[:, 1] * ux
        dy[3:12] = dR.reshape(9, -1)
        if self.a is not None:
            g = np.exp(-self.c * (s - self.mu) ** 2)
            fb = t * (g @ self.a)  # (2,)
            dy[12:15] = -(R[:, 0] * fb[0] + R[:, 1] * fb[1])
        else:
            dy[12:15] = 0.0
        dy[15:18] = -np.cross(e3, n, axis=0)
        dy[18 : 18 + mt] = (uz - uz[0]) * present[:, None]
        dy[18 + mt :] = -(tors[:, None] * uiy) * present[:, None]
        return dy.reshape(-1)

    # ---------------------------------------------------------------- integration
    def integrate(
        self, x: np.ndarray, t: float, opts: ShootingOptions, s_out: np.ndarray | None = None
    ) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray, int]]]:
        """Integrate every column of ``x``; returns tip states (n_state, nc), per-segment samples."""
        y = self.initial_state(x, t)
        nc = x.shape[1]
        samples: list[tuple[np.ndarray, np.ndarray, int]] = []
        end_uz = np.zeros((self.mt, nc))
        for k, (s0, s1, *_rest) in enumerate(self.seg_data):
            t_eval = None
            if s_out is not None:
                sel = s_out[(s_out >= s0) & (s_out <= s1)]
                t_eval = sel if sel.size else None
            sol = solve_ivp(
                self.rhs,
                (s0, s1),
                y.reshape(-1),
                method="DOP853",
                rtol=opts.rtol,
                atol=opts.atol,
                args=(k, t),
                t_eval=t_eval,
            )
            if sol.status != 0 or not np.all(np.isfinite(sol.y[:, -1])):
                raise SolverError(
                    f"integration failed on segment {k} [{s0 * self.L:.4g}, {s1 * self.L:.4g}] m: "
                    f"{sol.message}",
                    status="integration_failed",
                )
            if t_eval is not None:
                samples.append((sol.t, sol.y, k))
                if not np.isclose(sol.t[-1], s1, rtol=0, atol=1e-14):
                    raise SolverError(
                        "output grid must include every segment end", status="internal"
                    )
            y_end = sol.y[:, -1].reshape(self.n_state, nc)
            # torsion at the distal end of every tube that ends with this segment
            last = k + 1 == len(self.seg_data)
            for i in range(1, self.mt):
                if self.seg_data[k][2][i] and (last or not self.seg_data[k + 1][2][i]):
                    end_uz[i] = y_end[18 + self.mt + i]
            y = y_end
        tip = y.copy()
        tip_extra = np.vstack([tip, end_uz])
        return tip_extra, samples

    def residual(self, tip_extra: np.ndarray, t: float) -> np.ndarray:
        mt = self.mt
        n = tip_extra[12:15]
        m = tip_extra[15:18]
        r_n = n - t * self.tip_force[:, None]
        r_m = m - t * self.tip_moment[:, None]
        r_uz = tip_extra[self.n_state + 1 : self.n_state + mt]
        return np.vstack([r_n, r_m, r_uz])

    def eval(self, x: np.ndarray, t: float, opts: ShootingOptions) -> np.ndarray:
        tip, _ = self.integrate(x[:, None], t, opts)
        return self.residual(tip, t)[:, 0]

    def eval_jac(
        self, x: np.ndarray, t: float, opts: ShootingOptions
    ) -> tuple[np.ndarray, np.ndarray]:
        h = opts.fd_step
        cols = np.repeat(x[:, None], self.n_unknown + 1, axis=1)
        cols[np.arange(self.n_unknown), np.arange(1, self.n_unknown + 1)] += h
        tip, _ = self.integrate(cols, t, opts)
        res = self.residual(tip, t)
        r0 = res[:, 0]
        J = (res[:, 1:] - r0[:, None]) / h
        return r0, J


def _newton(
    prob: _Problem, x0: np.ndarray, t: float, opts: ShootingOptions
) -> tuple[np.ndarray, float, int, bool]:
    """Damped Newton on the boundary residual; returns (x, |r|_inf, iterations, converged)."""
    x = x0.copy()
    r, J = prob.eval_jac(x, t, opts)
    norm = float(np.max(np.abs(r)))
    for it in range(1, opts.max_newton + 1):
        if norm < opts.tol:
            return x, norm, it - 1, True
        try:
            dx = np.linalg.solve(J, -r)
        except np.linalg.LinAlgError:
            dx = np.linalg.lstsq(J, -r, rcond=None)[0]
        lam = 1.0
        accepted = False
        for _ in range(8):
            x_try = x + lam * dx
            try:
                r_try = prob.eval(x_try, t, opts)
            except SolverError:
                lam *= 0.5
                continue
            n_try = float(np.max(np.abs(r_try)))
            if np.isfinite(n_try) and n_try < (1.0 - 1e-4 * lam) * norm:
                accepted = True
                break
            lam *= 0.5
        if not accepted:
            return x, norm, it, False
        x = x_try
        norm = n_try
        if norm < opts.tol:
            return x, norm, it, True
        r, J = prob.eval_jac(x, t, opts)
        norm = float(np.max(np.abs(r)))
    return x, norm, opts.max_newton, norm < opts.tol


def solve_shooting(
    robot: Robot,
    q: Configuration,
    loads: GaussianLoads | None = None,
    tip_force: np.ndarray | None = None,
    tip_moment: np.ndarray | None = None,
    options: ShootingOptions | None = None,
    *,
    warm: np.ndarray | None = None,
) -> Shape:
    """Solve the forward kinostatics by shooting with continuation.

    Parameters
    ----------
    robot : Robot
    q : Configuration
        Must be valid and nested for ``robot``.
    loads : GaussianLoads, optional
        Body-frame distributed force (N/m); every ``mu`` in ``(0, S)``.
    tip_force, tip_moment : array_like, shape (3,), optional
        World-frame tip force (N) and moment (N m).
    options : ShootingOptions, optional
    warm : array_like, shape (5 + m,), optional
        Dimensionless base unknowns of an earlier solution, ``shape.info.unknowns``
        (for the same robot and, normally, the same ``q`` with nearby loads). Newton is tried
        directly at the target from it (at most 6 iterations); when that fails the usual
        continuation from the unloaded, aligned state follows. A warm start with an entry beyond
        100 in magnitude (a curvature of 100/S, a force of 100 K/S^2: no equilibrium of a
        tube robot) is ignored, as integrating from it can take minutes. A warm start near another equilibrium of a multistable
        configuration converges to that one (continuation would pick the branch reached from the
        unloaded state). ``shape.info.extra["warm_started"]`` says whether the warm start was used.

    Returns
    -------
    Shape
        Sampled at ``options.n_points`` arc lengths plus the segment boundaries.

    Raises
    ------
    SolverError
        When continuation cannot reach the target (status, iterations and residual attached).
    ConfigurationError
        When ``warm`` has the wrong size or non-finite entries.
    """
    opts = options or ShootingOptions()
    loads = loads if loads is not None else GaussianLoads()
    tf = np.zeros(3) if tip_force is None else np.asarray(tip_force, dtype=float)
    tm = np.zeros(3) if tip_moment is None else np.asarray(tip_moment, dtype=float)
    start = time.perf_counter()
    prob = _Problem(robot, q, loads, tf, tm)
    loads.check_support(prob.S)
    prob.deadline = start + opts.max_time_s
    progress = {"t": 0.0, "iterations": 0, "steps": 0, "residual": float("nan")}
    try:
        return _continue(prob, robot, q, opts, warm, start, progress)
    except _OverBudget:
        raise SolverError(
            f"shooting gave up after its {opts.max_time_s:g} s budget (ShootingOptions."
            f"max_time_s) for robot {robot.name!r}, q.alpha={q.alpha}, q.beta={q.beta}: "
            f"continuation reached t={progress['t']:.4f} of 1 in {progress['steps']} steps and "
            f"{progress['iterations']} Newton iterations (residual {progress['residual']:.3e}); "
            "the load may be far beyond what the robot can hold",
            status="time_budget",
            iterations=int(progress["iterations"]),
            residual=float(progress["residual"]),
        ) from None


def _continue(
    prob: _Problem,
    robot: Robot,
    q: Configuration,
    opts: ShootingOptions,
    warm_start: np.ndarray | None,
    start: float,
    progress: dict[str, float],
) -> Shape:
    """The continuation of :func:`solve_shooting`; ``progress`` says how far it got."""
    state = _warm_start(prob, opts, warm_start)
    _continuation(prob, robot, q, opts, state, progress)
    return _final_pass(prob, opts, state, start)


@dataclass
class _State:
    """Where a shooting solve stands: base unknowns ``x`` solving the problem at load fraction
    ``t``, Newton iterations and continuation steps so far, the last Newton residual, and
    whether the caller's warm start reached ``t = 1``."""

    x: np.ndarray
    t: float = 0.0
    iterations: int = 0
    steps: int = 0
    residual: float = float("nan")
    warm_started: bool = False


def _warm_start(prob: _Problem, opts: ShootingOptions, warm_start: np.ndarray | None) -> _State:
    """Newton at the target (``t = 1``) from the caller's warm start (at most
    ``_WARM_NEWTON`` iterations); the unloaded state at ``t = 0`` when there is none, it is
    beyond ``_WARM_LIMIT`` or it does not converge (its iterations are counted)."""
    state = _State(x=np.zeros(prob.n_unknown))
    x0 = None if warm_start is None else _check_warm_start(warm_start, prob.n_unknown)
    if x0 is not None and float(np.max(np.abs(x0))) > _WARM_LIMIT:
        log.debug("shooting: warm start beyond %g (dimensionless) ignored", _WARM_LIMIT)
        x0 = None
    if x0 is not None:
        warm_opts = replace(opts, max_newton=min(opts.max_newton, _WARM_NEWTON))
        try:
            x_new, norm, its, ok = _newton(prob, x0, 1.0, warm_opts)
        except SolverError as err:  # integration failed at the warm start itself
            log.debug("shooting: warm start failed (%s); continuing from the unloaded state", err)
            its, ok, norm = 0, False, float("nan")
        state.iterations += its
        if ok:
            state.x, state.t, state.steps, state.residual = x_new, 1.0, 1, norm
            state.warm_started = True
        else:
            log.debug("shooting: warm start did not converge (residual %.3e); continuation", norm)
    return state


def _continuation(
    prob: _Problem,
    robot: Robot,
    q: Configuration,
    opts: ShootingOptions,
    state: _State,
    progress: dict[str, float],
) -> None:
    """Advance ``state`` to ``t = 1`` in place: loads scaled up and relative rotations turned
    in, secant-predicted Newton steps, the step doubled after an easy solve (capped by
    ``max_rotation_step``) and halved after a failed one; ``progress`` follows each step."""
    max_rel = float(np.max(np.abs(prob.rel))) if prob.mt > 1 else 0.0
    x_prev: np.ndarray | None = None
    x, t = state.x, state.t
    t_prev = 0.0
    dt = 1.0 if max_rel == 0.0 else min(1.0, opts.max_rotation_step / max_rel)
    total_iter, steps = state.iterations, state.steps
    while t < 1.0:
        t_new = min(1.0, t + dt)
        if x_prev is not None and t > t_prev:
            guess = x + (x - x_prev) * (t_new - t) / (t - t_prev)
        else:
            guess = x
        x_new, norm, its, ok = _newton(prob, guess, t_new, opts)
        total_iter += its
        state.residual = norm
        progress.update(t=t, iterations=total_iter, steps=steps, residual=norm)
        if total_iter > opts.max_iterations:
            raise SolverError(
                f"shooting spent its {opts.max_iterations} Newton iterations (ShootingOptions."
                f"max_iterations) for robot {robot.name!r}, q.alpha={q.alpha}, q.beta={q.beta}: "
                f"continuation reached t={t:.4f} of 1 in {steps} steps (residual {norm:.3e})",
                status="iteration_budget",
                iterations=total_iter,
                residual=norm,
            )
        if ok:
            x_prev, t_prev = x, t
            x, t = x_new, t_new
            steps += 1
            grow = 2.0 if its <= 4 else 1.0
            cap = 1.0 if max_rel == 0.0 else opts.max_rotation_step / max_rel
            dt = min(dt * grow, cap) if max_rel else min(dt * grow, 1.0)
            continue
        dt *= 0.5
        log.debug("shooting: continuation step failed at t=%.4f, halving to %.2e", t_new, dt)
        if dt < opts.min_step:
            raise SolverError(
                f"shooting did not converge: continuation stalled at t={t:.4f} of 1 "
                f"(residual {norm:.3e} > tol {opts.tol:.1e}) for robot {robot.name!r}, "
                f"q.alpha={q.alpha}, q.beta={q.beta}; the load may exceed a snap-through limit",
                status="continuation_stalled",
                iterations=total_iter,
                residual=norm,
            )
    state.x, state.t, state.iterations, state.steps = x, t, total_iter, steps


def _final_pass(prob: _Problem, opts: ShootingOptions, state: _State, start: float) -> Shape:
    """The converged unknowns integrated once more, sampled on the output grid: the Shape."""
    x = state.x
    s_out = _output_grid(prob, opts.n_points)
    tip, samples = prob.integrate(x[:, None], 1.0, opts, s_out=s_out)
    res = float(np.max(np.abs(prob.residual(tip, 1.0))))
    shape = _assemble(prob, samples)
    info = SolveInfo(
        method="shooting",
        converged=res < 10 * opts.tol,
        residual=res,
        iterations=state.iterations,
        continuation_steps=state.steps,
        elapsed_s=time.perf_counter() - start,
        extra={"newton_residual": state.residual, "warm_started": state.warm_started},
        unknowns=x.copy(),
    )
    if not info.converged:
        raise SolverError(
            f"shooting residual {res:.3e} above tolerance after the final pass",
            status="final_residual",
            iterations=state.iterations,
            residual=res,
        )
    return Shape(info=info, **shape)


def _check_warm_start(warm_start: object, n_unknown: int) -> np.ndarray:
    try:
        x0 = np.array(warm_start, dtype=float).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ConfigurationError(f"warm must be an array of numbers, got {warm_start!r}") from err
    if x0.size != n_unknown:
        raise ConfigurationError(
            f"warm must have {n_unknown} entries (shape.info.unknowns of a solve "
            f"for this robot), got {x0.size}"
        )
    if not np.all(np.isfinite(x0)):
        raise ConfigurationError(f"warm must be finite, got {x0.tolist()}")
    return x0


def _output_grid(prob: _Problem, n_points: int) -> np.ndarray:
    grid = np.linspace(0.0, 1.0, n_points)
    bounds = np.array([d[0] for d in prob.seg_data] + [prob.seg_data[-1][1]])
    # a grid point that only round-off separates from a segment boundary would leave an
    # interval of ~1e-17 (a duplicated sample); the boundary replaces it
    near = np.min(np.abs(grid[:, None] - bounds[None, :]), axis=1) < 1e-9
    return np.unique(np.concatenate([grid[~near], bounds]))


def _assemble(
    prob: _Problem, samples: list[tuple[np.ndarray, np.ndarray, int]]
) -> dict[str, np.ndarray]:
    s_parts, y_parts, u_parts = [], [], []
    for k, (s, y, seg) in enumerate(samples):
        if k > 0:  # drop the duplicated segment start
            s, y = s[1:], y[:, 1:]
        u, _, _ = prob.curvature(y, seg)
        s_parts.append(s)
        y_parts.append(y)
        u_parts.append(u)
    s = np.concatenate(s_parts)
    y = np.concatenate(y_parts, axis=1)
    u = np.concatenate(u_parts, axis=1)
    L, F, M, mt = prob.L, prob.F, prob.M, prob.mt
    return {
        "s": s * L,
        "p": (y[0:3] * L).T.copy(),
        "R": y[3:12].T.reshape(-1, 3, 3).copy(),
        "n": (y[12:15] * F).T.copy(),
        "m": (y[15:18] * M).T.copy(),
        "u": (u / L).T.copy(),
        "uz": (y[18 + mt :] / L).T.copy(),
        "theta": y[18 : 18 + mt].T.copy(),
    }

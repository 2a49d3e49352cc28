"""The built collocation model (:class:`CollocationModel`): parameters, initial guesses and warm
starts, Newton's method with continuation and the shooting fallback, and the outputs (positions,
interpolation, :class:`Shape`)."""

from __future__ import annotations

import io
import logging
import math
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError, LoadError, SolverError
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot
from ctcr_est.shape import Shape, SolveInfo

from .basis import lagrange_weights
from .equations import CollocationEquations, CollocationLayout, ParamLayout, Topology
from .options import CollocationOptions
from .quaternion import R_to_quat_np, quat_to_R_np

__all__ = ["CollocationModel", "CollocationSolution", "model_key"]

log = logging.getLogger(__name__)


class _quiet_casadi:
    """Capture what CasADi writes to ``sys.stderr`` during a call and log it at DEBUG."""

    __slots__ = ("_buffer", "_saved")

    def __enter__(self) -> None:
        self._saved = sys.stderr
        self._buffer = io.StringIO()
        sys.stderr = self._buffer

    def __exit__(self, *exc: object) -> None:
        sys.stderr = self._saved
        text = self._buffer.getvalue()
        if text and log.isEnabledFor(logging.DEBUG):
            log.debug("CasADi: %s", text.strip())


def model_key(
    robot: Robot,
    topology: Topology,
    counts: tuple[int, ...],
    n_loads: int,
    options: CollocationOptions,
    tip_load: bool,
) -> tuple[Any, ...]:
    """The cache key of a built model: (robot hash, topology, intervals per segment, N,
    ``options.build_key``, tip flag)."""
    return (robot.hash, topology, counts, int(n_loads), options.build_key, bool(tip_load))


@dataclass(frozen=True)
class CollocationSolution:
    """A raw collocation solution (no Shape built).

    Attributes
    ----------
    w : ndarray, shape (nw,)
        The unknowns (dimensionless), laid out as the model's ``layout`` says.
    params : ndarray, shape (param_layout.size,)
        The parameters it solves (SI units).
    s_points : ndarray, shape (n_points,)
        Arc length of every point (m).
    residual : float
        Max-norm of the dimensionless residual ``g`` at ``w``.
    iterations : int
        Newton iterations in total.
    continuation_steps : int
        Continuation steps (1 when solved directly).
    status : str
        How it was found: ``"warm"``, ``"direct"``, ``"continuation"`` or ``"shooting_guess"``.
    elapsed_s : float
        Wall time (s).
    """

    w: np.ndarray
    params: np.ndarray
    s_points: np.ndarray
    residual: float
    iterations: int
    continuation_steps: int
    status: str
    elapsed_s: float


@dataclass
class CollocationModel:
    """A built (and cached) collocation model for one robot, topology, N, mesh and tip flag.

    Get one with :func:`get_model`; then :meth:`solve` any configuration of that topology.
    """

    robot: Robot
    topology: Topology
    n_loads: int
    options: CollocationOptions
    tip_load: bool
    equations: CollocationEquations
    _rf: Any = field(repr=False)
    _solve_fn: Any = field(repr=False)
    _g_fn: Any = field(repr=False)
    _out_fn: Any = field(repr=False)
    _seg_of_point: np.ndarray = field(repr=False)
    _ux_seg: np.ndarray = field(repr=False)

    @property
    def layout(self) -> CollocationLayout:
        """Index maps of ``w``."""
        return self.equations.layout

    @property
    def param_layout(self) -> ParamLayout:
        """Where each parameter sits."""
        return self.equations.param_layout

    @property
    def key(self) -> tuple[Any, ...]:
        """The cache key it was built for."""
        counts = tuple(int(c) for c in self.layout.seg_intervals)
        return model_key(
            self.robot, self.topology, counts, self.n_loads, self.options, self.tip_load
        )

    def with_options(self, options: CollocationOptions) -> CollocationModel:
        """The same built model (equations, CasADi functions) with other solving options
        (``continuation``, ``max_rotation_step``, ...: the fields outside ``build_key``)."""
        return replace(self, options=options)

    # ------------------------------------------------------------------ parameters
    def pack_params(
        self,
        q: Configuration,
        loads: GaussianLoads | None = None,
        tip_force: Any = None,
        tip_moment: Any = None,
    ) -> np.ndarray:
        """The parameter vector (SI) for ``q`` and the loads; checks the topology and ``N``."""
        loads = loads if loads is not None else GaussianLoads()
        if loads.n != self.n_loads:
            raise LoadError(f"this model takes N = {self.n_loads} loads, got loads.n = {loads.n}")
        segs = self.robot.segments(q)
        topo = tuple(seg.present + seg.curved for seg in segs)
        if topo != self.topology:
            raise ConfigurationError(
                f"q.beta={q.beta} gives segment topology {topo}, but this model was built for "
                f"{self.topology}; use get_model(robot, q, ...)"
            )
        pl = self.param_layout
        out = np.zeros(pl.size)
        out[pl.alpha] = q.alpha
        out[pl.beta] = q.beta
        out[pl.seg_len] = [seg.length for seg in segs]
        if self.n_loads:
            out[pl.ax] = loads.ax
            out[pl.ay] = loads.ay
            out[pl.mu] = loads.mu
            out[pl.c] = loads.c
        tf = np.zeros(3) if tip_force is None else np.asarray(tip_force, dtype=float)
        tm = np.zeros(3) if tip_moment is None else np.asarray(tip_moment, dtype=float)
        if tf.shape != (3,) or tm.shape != (3,):
            raise LoadError(
                f"tip_force and tip_moment must have shape (3,), got {tf.shape}, {tm.shape}"
            )
        if self.tip_load:
            out[pl.tip_force] = tf
            out[pl.tip_moment] = tm
        elif np.any(tf) or np.any(tm):
            raise LoadError("this model was built with tip_load=False but a tip load was given")
        return out

    def s_points(self, params: np.ndarray) -> np.ndarray:
        """Arc length of every point (m), shape (n_points,), for a parameter vector."""
        lay = self.layout
        seg_len = params[self.param_layout.seg_len]
        seg_start = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
        kint = lay.point_interval
        seg = lay.interval_segment[kint]
        local = (lay.interval_local[kint] + lay.point_tau) / lay.seg_intervals[seg]
        s = seg_start[seg] + seg_len[seg] * local
        s[0] = 0.0
        return s

    # ------------------------------------------------------------------ guesses
    def initial_guess(self, params: np.ndarray, relative: float = 1.0) -> np.ndarray:
        """The aligned unloaded shape (exact up to the discretisation at ``relative = 0``).

        Tubes are aligned with tube 1, so the shape is planar: arcs of the stiffness-weighted
        curvature of each segment, no internal loads, no torsion. The material angles are set to
        ``relative`` times the target relative rotations. Returns ``w`` of shape (nw,).
        """
        lay = self.layout
        pl = self.param_layout
        alpha = params[pl.alpha]
        seg_len = params[pl.seg_len]
        ux = self._ux_seg  # (n_seg,) aligned curvature, 1/m
        seg_start = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
        phi_start = np.concatenate([[0.0], np.cumsum(ux * seg_len)[:-1]])
        seg = self._seg_of_point
        phi = phi_start[seg] + ux[seg] * (self.s_points(params) - seg_start[seg])
        half = 0.5 * alpha[0]
        ca_, sa_ = math.cos(half), math.sin(half)
        cf, sf = np.cos(0.5 * phi), np.sin(0.5 * phi)
        Y = np.zeros((lay.n_points, lay.nx))
        Y[:, 3] = ca_ * cf
        Y[:, 4] = ca_ * sf
        Y[:, 5] = sa_ * sf
        Y[:, 6] = sa_ * cf
        rel = alpha - alpha[0]
        rel = np.pi - np.mod(np.pi - rel, 2.0 * np.pi)
        Y[:, lay.slices["theta"]] = relative * rel[1:]
        w = np.zeros(lay.nw)
        w[lay.state_index[1:, 3:]] = Y[1:, 3:]
        return w

    def guess_from_shape(self, shape: Shape, params: np.ndarray) -> np.ndarray:
        """``w`` sampled from a solved :class:`Shape` (any method) at this model's points.

        The shape's states are interpolated linearly in the normalised arc length ``s / S``.
        A collocation Shape of this very model is reused exactly (its ``info.unknowns``).
        """
        info = shape.info
        if (
            info.model_key == self.key
            and info.unknowns is not None
            and info.unknowns.shape == (self.layout.nw,)
        ):
            return np.array(info.unknowns, dtype=float)
        lay = self.layout
        sc = self.equations.scales
        Ls, F, M = sc["length"], sc["force"], sc["moment"]
        s_pts = self.s_points(params)
        S = float(s_pts[-1])
        x = np.clip(s_pts / S, 0.0, 1.0) * shape.length
        src, idx = np.unique(shape.s, return_index=True)

        def interp(a: np.ndarray) -> np.ndarray:
            a = np.asarray(a)[idx]
            return np.column_stack([np.interp(x, src, a[:, k]) for k in range(a.shape[1])])

        quat = R_to_quat_np(shape.R[idx])
        # sign continuity, starting from the base quaternion's sign (w >= 0 near psi ~ 0)
        for k in range(1, quat.shape[0]):
            if np.dot(quat[k], quat[k - 1]) < 0:
                quat[k] = -quat[k]
        R0 = shape.R[0]
        psi = math.atan2(R0[1, 0], R0[0, 0])
        q0 = np.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])
        if np.dot(quat[0], q0) < 0:
            quat = -quat
        X = np.zeros((lay.n_points, lay.nx))
        X[:, lay.slices["p"]] = interp(shape.p) / Ls
        qi = interp(quat)
        X[:, lay.slices["quat"]] = qi / np.linalg.norm(qi, axis=1, keepdims=True)
        X[:, lay.slices["n"]] = interp(shape.n) / F
        X[:, lay.slices["m"]] = interp(shape.m) / M
        X[:, lay.slices["theta"]] = interp(shape.theta)[:, 1:]
        X[:, lay.slices["uz"]] = interp(shape.uz) * Ls
        w = np.zeros(lay.nw)
        w[lay.state_index[1:, 3:]] = X[1:, 3:]
        m0_body = R0.T @ shape.m[0] / M
        w[0:3] = shape.n[0] / F
        w[3:5] = m0_body[:2]
        w[5 : 5 + lay.n_tubes] = shape.uz[0] * Ls
        return w

    # ------------------------------------------------------------------ solving
    def residual(self, w: np.ndarray, params: np.ndarray) -> np.ndarray:
        """The dimensionless residual ``g(w, params)``, shape (nw,)."""
        return np.asarray(self._g_fn(w, params)).ravel()

    def _newton(self, w0: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, float, int, bool]:
        """One rootfinder call; returns (w, max|g|, iterations, converged).

        Convergence is decided here from the re-evaluated residual, never from the solver's word.
        """
        if self.options.linear_solver == "banded":
            # KINSOL reports a failed try (we decide convergence below, and fall back) through
            # casadi_warning, which CasADi writes to Python's sys.stderr; keep it off the
            # user's terminal and in the debug log instead
            with _quiet_casadi():
                out_w, out_r = self._solve_fn(w0, params)  # rootfinder and residual in one call
            w = np.asarray(out_w).ravel()
            res = float(out_r)
            its = 1
        else:
            w = np.asarray(self._rf(w0, params)).ravel()
            its = int(self._rf.stats().get("iter_count", 0))
            res = (
                float(np.max(np.abs(self.residual(w, params))))
                if np.all(np.isfinite(w))
                else float("inf")
            )
        if not (np.all(np.isfinite(w)) and math.isfinite(res)):
            return np.asarray(w0, dtype=float), float("inf"), its, False
        return w, res, its, res < self.options.tol

    def solve(
        self,
        q: Configuration,
        loads: GaussianLoads | None = None,
        tip_force: Any = None,
        tip_moment: Any = None,
        warm: CollocationSolution | Shape | np.ndarray | None = None,
    ) -> CollocationSolution:
        """Solve the forward model for ``q`` and the loads; returns the raw solution.

        Parameters
        ----------
        q : Configuration
            Must have this model's topology (``robot.topology(q) == model.topology``).
        loads : GaussianLoads, optional
            ``N = model.n_loads`` components (N/m, m, 1/m^2).
        tip_force, tip_moment : array_like, shape (3,), optional
            World-frame tip force (N) and moment (N m); only with ``tip_load=True``.
        warm : CollocationSolution, Shape or ndarray (nw,), optional
            Initial guess: a previous solution of this model, a Shape (any method, interpolated)
            or a raw ``w``. Without one, the aligned unloaded shape.

        Returns
        -------
        CollocationSolution

        Raises
        ------
        SolverError
            Direct Newton, continuation and the shooting-guess fallback all failed.
        """
        start = time.perf_counter()
        params = self.pack_params(q, loads, tip_force, tip_moment)
        return self.solve_params(
            params, warm=warm, _start=start, _problem=(q, loads, tip_force, tip_moment)
        )

    def solve_params(
        self,
        params: np.ndarray,
        warm: CollocationSolution | Shape | np.ndarray | None = None,
        _start: float | None = None,
        _problem: tuple[Any, ...] | None = None,
    ) -> CollocationSolution:
        """:meth:`solve` for an already packed parameter vector (see :meth:`pack_params`)."""
        start = time.perf_counter() if _start is None else _start
        params = np.asarray(params, dtype=float)
        if params.shape != (self.param_layout.size,) or not np.all(np.isfinite(params)):
            raise ConfigurationError(
                f"params must be a finite vector of {self.param_layout.size} entries, "
                f"got shape {params.shape}"
            )
        opts = self.options
        total_its = 0
        last_res = float("nan")
        tried: list[str] = []
        deadline = start + opts.max_time_s
        if opts.continuation != "always" or warm is not None:
            tried.append("direct Newton")
            w0 = self._warm_vector(warm, params)
            w, res, its, ok = self._newton(w0, params)
            total_its += its
            last_res = res
            if ok:
                status = "warm" if warm is not None else "direct"
                return self._make_solution(w, params, res, total_its, 1, status, start)
            log.debug("collocation: direct Newton failed (residual %.2e), continuing", res)
        if opts.continuation != "never":
            tried.append("continuation")
            w, res, its, ok, steps = self._continuation(params, deadline)
            total_its += its
            last_res = res
            if ok:
                w = self._unwrap_twist(w, params)
                return self._make_solution(w, params, res, total_its, steps, "continuation", start)
        left = deadline - time.perf_counter()
        if opts.shooting_fallback and opts.continuation != "never" and left > 0:
            tried.append("the shooting solution as a guess")
            guess = self._shooting_guess(params, _problem, left)
            if guess is not None:
                w, res, its, ok = self._newton(guess, params)
                total_its += its
                last_res = res
                if ok:
                    return self._make_solution(
                        w, params, res, total_its, 1, "shooting_guess", start
                    )
        over = time.perf_counter() > deadline
        raise SolverError(
            f"collocation did not converge for robot {self.robot.name!r}, "
            f"alpha={tuple(params[self.param_layout.alpha].tolist())}, "
            f"beta={tuple(params[self.param_layout.beta].tolist())} (residual {last_res:.3e} > tol "
            f"{opts.tol:.1e}; tried {', '.join(tried)}"
            + (
                f"; its {opts.max_time_s:g} s budget, CollocationOptions.max_time_s, is spent"
                if over
                else ""
            )  # fmt: skip
            + "); the load may exceed a snap-through limit",
            status="time_budget" if over else "not_converged",
            iterations=total_its,
            residual=last_res,
        )

    def _warm_vector(self, warm: Any, params: np.ndarray) -> np.ndarray:
        nw = self.layout.nw
        if warm is None:
            return self.initial_guess(params)
        if isinstance(warm, CollocationSolution):
            if warm.w.shape != (nw,):
                raise ConfigurationError(
                    f"warm solution has {warm.w.size} unknowns, this model {nw}"
                )
            return warm.w
        if isinstance(warm, Shape):
            return self.guess_from_shape(warm, params)
        arr = np.asarray(warm, dtype=float)
        if arr.shape != (nw,) or not np.all(np.isfinite(arr)):
            raise ConfigurationError(
                f"warm must be a CollocationSolution, a Shape or a finite ({nw},) vector, "
                f"got shape {arr.shape}"
            )
        return arr

    def _scaled_params(self, params: np.ndarray, t: float) -> np.ndarray:
        pl = self.param_layout
        out = params.copy()
        alpha = params[pl.alpha]
        rel = alpha - alpha[0]
        rel = np.pi - np.mod(np.pi - rel, 2.0 * np.pi)
        out[pl.alpha] = alpha[0] + t * rel
        out[pl.ax] *= t
        out[pl.ay] *= t
        if self.tip_load:
            out[pl.tip_force] *= t
            out[pl.tip_moment] *= t
        return out

    def _unwrap_twist(self, w: np.ndarray, params: np.ndarray) -> np.ndarray:
        """``w`` solved at the relative rotations wrapped to (-pi, pi] (the continuation's
        target), made a solution at ``params``' own: the relative twists shifted by the whole
        turns between the two (the equations are periodic in the twist, so this is the same
        equilibrium). Without it a solution at ``alpha_2 - alpha_1`` past half a turn missed its
        own base conditions by a full turn, and a warm start from it (the hybrid's) could not
        close that."""
        pl = self.param_layout
        alpha = params[pl.alpha]
        rel = alpha - alpha[0]
        turns = rel - (np.pi - np.mod(np.pi - rel, 2.0 * np.pi))  # multiples of 2 pi
        if not np.any(turns[1:]):
            return w
        out = np.array(w, dtype=float)
        idx = self.layout.state_index[:, self.layout.slices["theta"]]  # (n_points, m - 1)
        for i in range(idx.shape[1]):
            known = idx[:, i] >= 0
            out[idx[known, i]] += turns[i + 1]
        return out

    def _continuation(
        self, params: np.ndarray, deadline: float = math.inf
    ) -> tuple[np.ndarray, float, int, bool, int]:
        opts = self.options
        pl = self.param_layout
        alpha = params[pl.alpha]
        rel = alpha - alpha[0]
        rel = np.pi - np.mod(np.pi - rel, 2.0 * np.pi)
        max_rel = float(np.max(np.abs(rel)))
        p0 = self._scaled_params(params, 0.0)
        w, res, its, ok = self._newton(self.initial_guess(p0, relative=0.0), p0)
        total = its
        if not ok:
            return w, res, total, False, 0
        t, t_prev, w_prev = 0.0, 0.0, None
        cap = 1.0 if max_rel == 0.0 else min(1.0, opts.max_rotation_step / max_rel)
        dt = cap
        steps = 0
        while t < 1.0:
            if time.perf_counter() > deadline:
                return w, res, total, False, steps
            t_new = min(1.0, t + dt)
            if w_prev is not None and t > t_prev:
                guess = w + (w - w_prev) * (t_new - t) / (t - t_prev)
            else:
                guess = w
            pt = self._scaled_params(params, t_new)
            w_new, res, its, ok = self._newton(guess, pt)
            total += its
            if ok:
                w_prev, t_prev = w, t
                w, t = w_new, t_new
                steps += 1
                dt = min(dt * (2.0 if its <= 4 else 1.0), cap)
                continue
            dt *= 0.5
            log.debug("collocation: continuation step failed at t=%.4f, halving to %.2e", t_new, dt)
            if dt < opts.min_step:
                return w, res, total, False, steps
        return w, res, total, True, steps

    def _shooting_guess(
        self, params: np.ndarray, problem: tuple[Any, ...] | None, max_time_s: float
    ) -> np.ndarray | None:
        from solvers.shooting import ShootingOptions, solve_shooting

        pl = self.param_layout
        if problem is None:
            q = Configuration(alpha=tuple(params[pl.alpha]), beta=tuple(params[pl.beta]))
            loads = GaussianLoads(
                tuple(params[pl.ax]),
                tuple(params[pl.ay]),
                tuple(params[pl.mu]),
                tuple(params[pl.c]),
            )
            tf = params[pl.tip_force] if self.tip_load else None
            tm = params[pl.tip_moment] if self.tip_load else None
        else:
            q, loads, tf, tm = problem
        try:
            shape = solve_shooting(
                self.robot, q, loads, tf, tm, ShootingOptions(max_time_s=max_time_s)
            )
        except SolverError as err:
            log.debug("collocation: shooting fallback failed too: %s", err)
            return None
        return self.guess_from_shape(shape, params)

    def _make_solution(
        self,
        w: np.ndarray,
        params: np.ndarray,
        res: float,
        its: int,
        steps: int,
        status: str,
        start: float,
    ) -> CollocationSolution:
        return CollocationSolution(
            w=w,
            params=params,
            s_points=self.s_points(params),
            residual=res,
            iterations=its,
            continuation_steps=steps,
            status=status,
            elapsed_s=time.perf_counter() - start,
        )

    # ------------------------------------------------------------------ outputs
    def interpolation_matrix(self, s_query: Any, params: np.ndarray) -> np.ndarray:
        """Weights ``A (k, n_points)`` with ``p(s_query) = A @ p_points`` (collocation polynomials).

        ``s_query`` in m (in ``[0, S]``); the interval containing each query depends on the
        segment lengths in ``params``. The inverse problem can pass ``A`` as a parameter and form
        ``Ls * states[0:3, :] @ A.T`` symbolically.
        """
        s_q = np.atleast_1d(np.asarray(s_query, dtype=float))
        if s_q.ndim != 1 or not np.all(np.isfinite(s_q)):
            raise ConfigurationError(f"s_query must be a finite 1-D array, got {s_query!r}")
        lay = self.layout
        seg_len = params[self.param_layout.seg_len]
        S = float(seg_len.sum())
        tol = 1e-12 * max(1.0, S)
        if s_q.size and (s_q.min() < -tol or s_q.max() > S + tol):
            raise ConfigurationError(
                f"s_query must lie in [0, S] = [0, {S!r}] m, got range [{s_q.min()!r}, {s_q.max()!r}]"
            )
        h = lay.interval_lengths(seg_len)
        bounds = np.concatenate([[0.0], np.cumsum(h)])
        k = np.clip(np.searchsorted(bounds, s_q, side="right") - 1, 0, lay.n_int - 1)
        x = np.clip((s_q - bounds[k]) / h[k], 0.0, 1.0)
        wts = lagrange_weights(lay.tau, x)
        A = np.zeros((s_q.size, lay.n_points))
        rows = np.repeat(np.arange(s_q.size), lay.degree + 1)
        np.add.at(A, (rows, lay.interval_points[k].ravel()), wts.ravel())
        return A

    def point_positions(self, sol: CollocationSolution) -> np.ndarray:
        """Positions at every point (m), shape (n_points, 3).

        The collocation quadrature of the tangent ``R e3`` interval by interval (numpy; the same
        values as ``CollocationEquations.states[0:3]``).
        """
        lay = self.layout
        Ls = self.equations.scales["length"]
        q = sol.w[lay.quat_index()]
        w_, x_, y_, z_ = q.T
        nn = w_ * w_ + x_ * x_ + y_ * y_ + z_ * z_
        t = (
            np.column_stack(
                [
                    2 * (x_ * z_ + w_ * y_),
                    2 * (y_ * z_ - w_ * x_),
                    w_ * w_ - x_ * x_ - y_ * y_ + z_ * z_,
                ]
            )
            / nn[:, None]
        )
        h = lay.interval_lengths(sol.params[self.param_layout.seg_len]) / Ls  # (n_int,)
        stage = lay.interval_points[:, 1:] - 1  # rows of t (points 1..)
        T = t[stage]  # (n_int, d, 3)
        incr = h[:, None, None] * np.einsum("jr,krc->kjc", lay.quadrature, T)  # (n_int, d, 3)
        if lay.scheme == "legendre":
            step = np.einsum("j,kjc->kc", lay.end_weights[1:], incr)
        else:
            step = incr[:, -1]
        p_start = np.vstack([np.zeros((1, 3)), np.cumsum(step, axis=0)[:-1]])
        P = np.zeros((lay.n_points, 3))
        P[lay.interval_points[:, 1:]] = p_start[:, None, :] + incr
        if lay.scheme == "legendre":
            ends = lay.interval_points[:, -1] + 1
            P[ends] = p_start + step
        return P * Ls

    def positions(self, sol: CollocationSolution, s_query: Any) -> np.ndarray:
        """Backbone positions (m) at arc lengths ``s_query`` (m), shape (k, 3).

        Evaluates the collocation polynomial of the interval containing each ``s``.
        """
        A = self.interpolation_matrix(s_query, sol.params)
        return A @ self.point_positions(sol)

    def to_shape(self, sol: CollocationSolution) -> Shape:
        """A full :class:`Shape` (SI units) sampled at every point."""
        lay = self.layout
        sc = self.equations.scales
        Ls, F, M = sc["length"], sc["force"], sc["moment"]
        X, U = self._out_fn(sol.w, sol.params)
        X = np.asarray(X)
        U = np.asarray(U)
        quat = X[lay.slices["quat"]].T
        qn = np.linalg.norm(quat, axis=1)
        R = quat_to_R_np(quat)
        orth = float(np.max(np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3))))
        m = lay.n_tubes
        theta = np.column_stack([np.zeros(lay.n_points), X[lay.slices["theta"]].T])
        info = SolveInfo(
            method="collocation",
            converged=True,
            residual=sol.residual,
            iterations=sol.iterations,
            continuation_steps=sol.continuation_steps,
            elapsed_s=sol.elapsed_s,
            extra={
                "status": sol.status,
                "quat_norm_defect": float(np.max(np.abs(qn - 1.0))),
                "orthonormality_defect": orth,
                "mesh": {
                    "intervals": lay.seg_intervals.tolist(),
                    "degree": self.options.degree,
                    "scheme": self.options.scheme,
                    "segments": lay.n_seg,
                    "unknowns": lay.nw,
                },
            },
            unknowns=sol.w.copy(),
            model_key=self.key,
        )
        if m != theta.shape[1]:
            raise SolverError("internal theta layout error", status="internal")
        return Shape(
            s=sol.s_points.copy(),
            p=X[lay.slices["p"]].T * Ls,
            R=R,
            n=X[lay.slices["n"]].T * F,
            m=X[lay.slices["m"]].T * M,
            u=U.T / Ls,
            uz=X[lay.slices["uz"]].T / Ls,
            theta=theta,
            info=info,
        )

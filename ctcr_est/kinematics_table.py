"""A tabulated unloaded robot: the learned estimator's kinematics at learned speed.

The ``"deflection"``-type encodings need the unloaded markers ``p0`` and frames ``R0`` at every
configuration ``q``. One collocation solve costs about 2 ms (median; up to a few hundred ms where
the solver falls back to continuation), far above a learned estimate's budget when ``q``
changes every frame. :class:`KinematicsTable` tabulates them once per robot and marker layout
and interpolates.

Reduced coordinates. Rotating every tube by the same angle turns the unloaded robot rigidly
about the base z axis, so ``p0(q) = Rz(alpha_1) p0(0, alpha_2 - alpha_1, ...; beta)`` and
likewise for the frames; for two tubes the table spans ``(delta, beta_1, u)`` with ``delta =
alpha_2 - alpha_1`` (periodic) and ``u`` in [0, 1] placing ``beta_2`` between its nested bounds
(inner tube retracted at least as far as the outer one, and extending at least as far, within
``retraction_max`` of each length) at that ``beta_1``. Every node is a valid configuration.

Interpolation is tensor-product cubic (Catmull-Rom; periodic in ``delta``, one-sided at the
``beta`` edges); interpolated frames are re-orthonormalised. Tabulated per node: the markers
(``K`` evenly spaced on (0, S]) with their frames, and the frames at ``n_profile`` points evenly
spaced on [0, S] (the learned estimate's world-frame profile). A configuration outside the table
(more retraction, another tube count) is not served: callers fall back to the exact solve.

The table is built with the project's forward model; ``error_report`` compares it with exact
solves at random configurations (docs/benchmarks.md gives the figures for the shipped model).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .configuration import Configuration
from .errors import ConfigurationError, CtcrError
from .robot import Robot

__all__ = ["KinematicsTable", "trusted_cells"]

log = logging.getLogger(__name__)

TWO_PI = 2.0 * math.pi


def _bounds_beta2(
    lengths: tuple[float, float], beta1: float, retraction_max: float
) -> tuple[float, float]:
    """Nested bounds ``[lo, hi]`` of beta_2 (m) at beta_1: the inner tube retracted at least as
    far as the outer one and reaching at least as far, within ``retraction_max`` of L_2."""
    L1, L2 = lengths
    return max(beta1, -retraction_max * L2), min(0.0, beta1 + (L1 - L2))


def _catmull_rom(t: np.ndarray) -> np.ndarray:
    """Weights (..., 4) of the points at -1, 0, 1, 2 for a parameter t in [0, 1]."""
    t2, t3 = t * t, t * t * t
    return 0.5 * np.stack(
        [-t3 + 2 * t2 - t, 3 * t3 - 5 * t2 + 2, -3 * t3 + 4 * t2 + t, t3 - t2], axis=-1
    )


def _axis_weights(x: float, n: int, periodic: bool) -> tuple[np.ndarray, np.ndarray]:
    """Indices (4,) and weights (4,) of a cubic interpolation at node coordinate ``x``."""
    if periodic:
        i = int(math.floor(x))
        t = x - i
        idx = (np.arange(i - 1, i + 3)) % n
        return idx, _catmull_rom(np.asarray(t))
    x = min(max(x, 0.0), n - 1.0)
    i = min(int(math.floor(x)), n - 2)
    t = x - i
    idx = np.arange(i - 1, i + 3)
    w = _catmull_rom(np.asarray(t))
    # one-sided at the edges: reflect-free clamping keeps the cubic exact for quadratics inside
    if idx[0] < 0:  # quadratic through nodes 0, 1, 2
        idx = np.array([0, 1, 2, 3]) if n > 3 else np.array([0, 1, 2, 2])
        w = np.array([(t - 1) * (t - 2) / 2, -t * (t - 2), t * (t - 1) / 2, 0.0])
    elif idx[3] > n - 1:  # quadratic through nodes n-3, n-2, n-1 (t measured from n-2)
        idx = np.array([n - 4, n - 3, n - 2, n - 1]) if n > 3 else np.array([0, 0, 1, 2])
        s = t + 1.0
        w = np.array([0.0, (s - 1) * (s - 2) / 2, -s * (s - 2), s * (s - 1) / 2])
    return idx, w


def _orthonormal(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Frames (n, 3, 3) with columns d1, d2, d3 from interpolated d1, d2 (n, 3) (Gram-Schmidt)."""
    e1 = d1 / np.sqrt((d1 * d1).sum(-1))[:, None]
    d2 = d2 - (d2 * e1).sum(-1)[:, None] * e1
    e2 = d2 / np.sqrt((d2 * d2).sum(-1))[:, None]
    out = np.empty(d1.shape[:-1] + (3, 3))
    out[..., 0], out[..., 1] = e1, e2
    out[..., 2, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    out[..., 0, 2] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    out[..., 1, 2] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    return out


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _solve_node(args: tuple[dict[str, Any], float, float, float, int, int]) -> np.ndarray:
    """Values of one node: (K*9 + n_profile*6,) = markers p (3), d1 (3), d2 (3) per marker, then
    d1, d2 per profile point."""
    from .forward import solve_shape

    robot_dict, delta, b1, b2, K, n_profile = args
    robot = Robot.from_dict(robot_dict)
    q = Configuration(alpha=(0.0, delta), beta=(b1, b2))
    shape = solve_shape(robot, q, None)
    S = robot.length(q)
    s_m = S * np.arange(1, K + 1) / K
    p = shape.position(s_m)
    R = shape.frames(s_m)
    Rp = shape.frames(np.linspace(0.0, S, n_profile))
    return np.concatenate(
        [np.concatenate([p, R[:, :, 0], R[:, :, 1]], axis=1).reshape(-1),
         np.concatenate([Rp[:, :, 0], Rp[:, :, 1]], axis=1).reshape(-1)]
    )  # fmt: skip


def trusted_cells(errors_mm: np.ndarray, tolerance_mm: float) -> np.ndarray:
    """Cells served by the table: centre error within ``tolerance_mm`` and so is it in both
    neighbours along the relative rotation (a branch switch of the bistable robot runs across
    the rotation axis and can hide inside a cell whose centre passes; measured on the paper
    robot: this keeps the largest marker error of a served query at 0.26 mm instead of 5 mm,
    at 4 % less coverage)."""
    ok = np.asarray(errors_mm) <= tolerance_mm
    return ok & np.roll(ok, 1, axis=0) & np.roll(ok, -1, axis=0)


def _run_jobs(jobs: list[Any], workers: int, progress: bool) -> list[np.ndarray]:
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc="kinematics table", unit="solve")
    out: list[np.ndarray] = []
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers) as pool:
            for v in pool.map(_solve_node, jobs, chunksize=64):
                out.append(v)
                if bar is not None:
                    bar.update(1)
    else:
        for job in jobs:
            out.append(_solve_node(job))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return out


class KinematicsTable:
    """Tabulated unloaded markers and frames of a two-tube robot (see the module docstring).

    Parameters
    ----------
    robot : Robot
        Two tubes.
    n_markers : int
        ``K`` (markers evenly spaced on (0, S]).
    retraction_max : float
        Largest retraction covered, as a fraction of each tube's length.
    values : np.ndarray, shape (n_delta, n_beta, n_u, K*9 + n_profile*6), float32
        Node values (from :meth:`build`).
    n_profile : int
        Profile points with tabulated frames.
    trusted : np.ndarray, shape (n_delta, n_beta - 1, n_u - 1), bool, optional
        Cells whose interpolation was checked against an exact solve at the cell centre (within
        ``tolerance_mm`` for the markers): queries in other cells are not served (default: every
        cell trusted).
    tolerance_mm : float
        The check's tolerance (recorded).
    """

    def __init__(
        self,
        robot: Robot,
        n_markers: int,
        retraction_max: float,
        values: np.ndarray,
        n_profile: int = 50,
        trusted: np.ndarray | None = None,
        tolerance_mm: float = float("inf"),
    ) -> None:
        if robot.n_tubes != 2:
            raise ConfigurationError(
                f"a kinematics table needs a two-tube robot, {robot.name!r} has {robot.n_tubes}"
            )
        self.centre_error_mm: np.ndarray | None = None  # a fresh table's check (not saved)
        vals = np.asarray(values)
        width = int(n_markers) * 9 + int(n_profile) * 6
        if vals.ndim != 4 or vals.shape[-1] != width or min(vals.shape[:3]) < 3:
            raise ConfigurationError(
                f"kinematics table values must be (n_delta, n_beta, n_u, {width}) with at least "
                f"3 nodes per axis, got {vals.shape}"
            )
        if not np.isfinite(vals).all():
            raise ConfigurationError("kinematics table values are not finite")
        if not 0.0 <= retraction_max < 1.0:
            raise ConfigurationError(f"retraction_max must be in [0, 1), got {retraction_max!r}")
        self.robot = robot
        self.n_markers = int(n_markers)
        self.n_profile = int(n_profile)
        self.retraction_max = float(retraction_max)
        self.values = vals
        self.n_delta, self.n_beta, self.n_u = vals.shape[:3]
        self._b1_lo = -self.retraction_max * robot.lengths[0]
        cells = (self.n_delta, self.n_beta - 1, self.n_u - 1)
        mask = np.ones(cells, dtype=bool) if trusted is None else np.asarray(trusted, dtype=bool)
        if mask.shape != cells:
            raise ConfigurationError(f"trusted must have shape {cells}, got {mask.shape}")
        self.trusted = mask
        self.tolerance_mm = float(tolerance_mm)
        self._L = (float(robot.lengths[0]), float(robot.lengths[1]))

    # ------------------------------------------------------------------ build
    @classmethod
    def build(
        cls,
        robot: Robot,
        n_markers: int,
        retraction_max: float,
        n_delta: int = 48,
        n_beta: int = 16,
        n_u: int = 16,
        n_profile: int = 26,
        workers: int = 1,
        progress: bool = False,
        tolerance_mm: float = 0.05,
    ) -> KinematicsTable:
        """Solve the unloaded robot at every node (``n_delta * n_beta * n_u`` solves), then at
        every cell centre to mark the cells where interpolation holds to ``tolerance_mm``.

        Where the unloaded robot is bistable (relative rotations near a half turn with the
        tubes' curved parts overlapping: the "snapping" region) neighbouring nodes may lie on
        different branches; those cells fail the check and are served by the exact solve.

        Parameters
        ----------
        robot : Robot
        n_markers : int
        retraction_max : float
        n_delta, n_beta, n_u : int
            Nodes per axis (relative rotation over a full turn; beta_1; the nested beta_2).
        n_profile : int
        workers : int
            Processes.
        progress : bool
            Progress bar on stderr.
        tolerance_mm : float
            Largest marker position error (mm) of a trusted cell at its centre
            (:func:`trusted_cells`).
        """
        if robot.n_tubes != 2:
            raise ConfigurationError(
                f"a kinematics table needs a two-tube robot, {robot.name!r} has {robot.n_tubes}"
            )
        deltas = TWO_PI * np.arange(n_delta) / n_delta
        b1s = np.linspace(-retraction_max * robot.lengths[0], 0.0, n_beta) if retraction_max > 0 \
            else np.zeros(n_beta)  # fmt: skip
        rd = robot.to_dict()
        lengths = (float(robot.lengths[0]), float(robot.lengths[1]))
        jobs = []
        for d in deltas:
            for b1 in b1s:
                lo, hi = _bounds_beta2(lengths, float(b1), retraction_max)
                for u in np.linspace(0.0, 1.0, n_u):
                    b2 = float(lo + u * (hi - lo))
                    jobs.append((rd, float(d), float(b1), b2, n_markers, n_profile))
        # cell centres: (delta + h/2, beta_1 + h/2, u + h/2)
        centres: list[tuple[int, int, int, Configuration]] = []
        h_d = TWO_PI / n_delta
        for i in range(n_delta):
            for j in range(n_beta - 1):
                b1 = float(0.5 * (b1s[j] + b1s[j + 1]))
                lo, hi = _bounds_beta2(lengths, float(b1), retraction_max)
                for k in range(n_u - 1):
                    u = (k + 0.5) / (n_u - 1)
                    q = Configuration((0.0, (i + 0.5) * h_d), (b1, float(lo + u * (hi - lo))))
                    centres.append((i, j, k, q))
        centre_jobs = [(rd, q.alpha[1], q.beta[0], q.beta[1], n_markers, n_profile)
                       for _, _, _, q in centres]  # fmt: skip
        solved = _run_jobs(jobs + centre_jobs, workers, progress)
        values = np.stack(solved[: len(jobs)]).reshape(n_delta, n_beta, n_u, -1)
        table = cls(robot, n_markers, retraction_max, values.astype(np.float32), n_profile)
        errors = np.zeros((n_delta, n_beta - 1, n_u - 1))
        K = n_markers
        for (i, j, k, q), exact in zip(centres, solved[len(jobs) :], strict=True):
            approx = table._interpolate(q)
            errors[i, j, k] = (
                1e3
                * np.linalg.norm(
                    approx[: 9 * K].reshape(K, 9)[:, :3] - exact[: 9 * K].reshape(K, 9)[:, :3],
                    axis=1,
                ).max()
            )
        trusted = trusted_cells(errors, tolerance_mm)
        log.info(
            "kinematics table: %d nodes, %.1f %% of the cells within %.3g mm at their centres",
            len(jobs), 100.0 * trusted.mean(), tolerance_mm,
        )  # fmt: skip
        out = cls(robot, n_markers, retraction_max, values.astype(np.float32), n_profile,
                  trusted=trusted, tolerance_mm=tolerance_mm)  # fmt: skip
        out.centre_error_mm = errors  # the check's figures (not saved)
        return out

    # ------------------------------------------------------------------ queries
    def _coordinates(self, q: Configuration) -> tuple[float, float, float] | None:
        """Node coordinates ``(x_delta, x_beta, x_u)`` of ``q``, or None outside the table."""
        if q.n_tubes != 2:
            return None
        a1, a2 = q.alpha
        b1, b2 = q.beta
        if b1 < self._b1_lo - 1e-12 or b1 > 1e-12:
            return None
        lo, hi = _bounds_beta2(self._L, b1, self.retraction_max)
        if not lo - 1e-12 <= b2 <= hi + 1e-12:
            return None
        xd = ((a2 - a1) % TWO_PI) / TWO_PI * self.n_delta
        xb = 0.0 if self._b1_lo == 0 else (b1 - self._b1_lo) / (-self._b1_lo) * (self.n_beta - 1)
        u = 0.0 if hi - lo <= 1e-15 else (b2 - lo) / (hi - lo)
        return xd, xb, min(max(u, 0.0), 1.0) * (self.n_u - 1)

    def covers(self, q: Configuration) -> bool:
        """``q`` lies inside the table (two tubes, retraction within range, nested) and in a
        trusted cell."""
        x = self._coordinates(q)
        if x is None:
            return False
        i = int(x[0]) % self.n_delta
        j = min(int(x[1]), self.n_beta - 2)
        k = min(int(x[2]), self.n_u - 2)
        return bool(self.trusted[i, j, k])

    def _weights(self, q: Configuration) -> tuple[np.ndarray, ...]:
        x = self._coordinates(q)
        if x is None:
            raise ConfigurationError(
                f"q = {q.as_vector().tolist()} lies outside the kinematics table"
            )
        i_d, w_d = _axis_weights(x[0], self.n_delta, True)
        i_b, w_b = _axis_weights(x[1], self.n_beta, False)
        i_u, w_u = _axis_weights(x[2], self.n_u, False)
        return i_d, w_d, i_b, w_b, i_u, w_u

    def _interpolate(self, q: Configuration) -> np.ndarray:
        i_d, w_d, i_b, w_b, i_u, w_u = self._weights(q)
        block = self.values[i_d[:, None, None], i_b[None, :, None], i_u[None, None, :]]
        w = (w_d[:, None, None] * w_b[None, :, None] * w_u[None, None, :]).reshape(-1)
        return w @ block.reshape(64, -1).astype(np.float64)

    def _resample(self, n_out: int) -> np.ndarray:
        """Linear interpolation matrix (n_out, n_profile) from the tabulated profile points to
        ``n_out`` points evenly spaced on [0, S] (cached)."""
        cache = self.__dict__.setdefault("_resamplers", {})
        A = cache.get(n_out)
        if A is None:
            x = np.linspace(0.0, self.n_profile - 1.0, n_out)
            i = np.minimum(np.floor(x).astype(int), self.n_profile - 2)
            t = x - i
            A = np.zeros((n_out, self.n_profile))
            A[np.arange(n_out), i] = 1.0 - t
            A[np.arange(n_out), i + 1] = t
            cache[n_out] = A
        return A

    def at_markers(
        self, q: Configuration, n_grid: int = 50
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unloaded markers ``p0 (K, 3)`` (m), their frames ``R0 (K, 3, 3)`` and the frames at
        ``n_grid`` points evenly spaced on [0, S] ``(n_grid, 3, 3)``, in the base frame (linear
        in arc length between the tabulated profile points, then re-orthonormalised).

        Raises
        ------
        ConfigurationError
            ``q`` lies outside the table (:meth:`covers`).
        """
        if not self.covers(q):
            raise ConfigurationError(
                f"q = {q.as_vector().tolist()} lies outside the kinematics table"
            )
        v = self._interpolate(q)
        K, P = self.n_markers, self.n_profile
        m = v[: 9 * K].reshape(K, 9)
        pr = v[9 * K :].reshape(P, 6)
        if n_grid != P:
            pr = self._resample(n_grid) @ pr
        Rz = _rz(q.alpha[0])
        p0 = m[:, 0:3] @ Rz.T
        R0 = Rz @ _orthonormal(m[:, 3:6], m[:, 6:9])
        Rp = Rz @ _orthonormal(pr[:, 0:3], pr[:, 3:6])
        return p0, R0, Rp

    def error_report(self, qs: Sequence[Configuration]) -> dict[str, float]:
        """Marker position (mm) and frame (mrad) errors against exact solves at ``qs``."""
        from .forward import solve_shape

        pos, ang = [], []
        for q in qs:
            try:
                shape = solve_shape(self.robot, q, None)
            except CtcrError:
                continue
            S = self.robot.length(q)
            s_m = S * np.arange(1, self.n_markers + 1) / self.n_markers
            p0, R0, _ = self.at_markers(q)
            pos.append(1e3 * np.linalg.norm(p0 - shape.position(s_m), axis=1))
            Rt = shape.frames(s_m)
            cosang = np.clip((np.einsum("kij,kij->k", R0, Rt) - 1.0) / 2.0, -1.0, 1.0)
            ang.append(1e3 * np.arccos(cosang))
        p, a = np.concatenate(pos), np.concatenate(ang)
        return {
            "n": len(pos),
            "position_mm_median": float(np.median(p)),
            "position_mm_p95": float(np.percentile(p, 95)),
            "position_mm_max": float(p.max()),
            "frame_mrad_median": float(np.median(a)),
            "frame_mrad_p95": float(np.percentile(a, 95)),
        }

    # ------------------------------------------------------------------ (de)serialisation
    def to_meta(self) -> dict[str, Any]:
        """The JSON part (``values`` and ``trusted`` go to tensors)."""
        return {
            "n_markers": self.n_markers,
            "n_profile": self.n_profile,
            "retraction_max": self.retraction_max,
            "shape": list(self.values.shape),
            "robot_hash": self.robot.hash,
            "tolerance_mm": self.tolerance_mm,
            "trusted_fraction": float(self.trusted.mean()),
        }

    @classmethod
    def from_meta(
        cls, robot: Robot, meta: dict[str, Any], values: np.ndarray, trusted: np.ndarray
    ) -> KinematicsTable:
        """Rebuild from :meth:`to_meta` and the tensors; the robot must be the table's."""
        if meta.get("robot_hash") != robot.hash:
            raise ConfigurationError(
                f"kinematics table built for robot hash {meta.get('robot_hash')}, not {robot.hash}"
            )
        return cls(robot, int(meta["n_markers"]), float(meta["retraction_max"]), values,
                   int(meta["n_profile"]), trusted=trusted,
                   tolerance_mm=float(meta.get("tolerance_mm", float("inf"))))  # fmt: skip

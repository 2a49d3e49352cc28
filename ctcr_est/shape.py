"""The solved shape of a robot: backbone frames and internal loads along the arc length."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from ._checks import finite_vector
from .errors import CtcrError, LoadError

__all__ = ["Shape", "SolveInfo", "body_to_world"]


def body_to_world(frames: np.ndarray, f_body: np.ndarray) -> np.ndarray:
    """A body-frame force density in the world frame: ``R(s) [fx, fy, 0]``.

    Parameters
    ----------
    frames : ndarray, shape (..., n, 3, 3)
        Material frames ``R(s)`` (columns d1, d2, d3) at the profile points.
    f_body : ndarray, shape (..., n, 2)
        ``(fx, fy)`` along d1 and d2 (N/m); leading dimensions broadcast against ``frames``'.

    Returns
    -------
    ndarray, shape (..., n, 3)
        World-frame force density (N/m).
    """
    return frames[..., :, 0] * f_body[..., 0:1] + frames[..., :, 1] * f_body[..., 1:2]


@dataclass(frozen=True)
class SolveInfo:
    """How a forward solve went.

    Attributes
    ----------
    method : str
        ``"shooting"`` or ``"collocation"``.
    converged : bool
        True when the boundary residual met the tolerance.
    residual : float
        Max-norm of the scaled (dimensionless) boundary residual.
    iterations : int
        Newton iterations in total (all continuation steps).
    continuation_steps : int
        Continuation steps taken (1 when the target was reached directly).
    elapsed_s : float
        Wall time of the solve (s).
    unknowns : ndarray, optional
        The solver's unknowns at the solution, its warm start for a nearby problem: the
        collocation unknowns ``w`` (``solve_shape(..., warm=shape)`` reuses them exactly when
        the model is the same) or the shooting base unknowns (``solve_shooting(...,
        warm=info.unknowns)``).
    model_key : tuple, optional
        The collocation model the solution belongs to (its cache key); None for shooting.
    extra : dict
        Solver-specific diagnostics (for collocation e.g. the rotation orthonormality defect).
    """

    method: str
    converged: bool
    residual: float
    iterations: int = 0
    continuation_steps: int = 1
    elapsed_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    unknowns: np.ndarray | None = None
    model_key: tuple[Any, ...] | None = None


@dataclass(frozen=True)
class Shape:
    """Backbone of a solved robot, sampled at ``n`` arc lengths in the robot base frame.

    Attributes
    ----------
    s : ndarray, shape (n,)
        Arc lengths (m), increasing from 0 to ``S``.
    p : ndarray, shape (n, 3)
        Backbone positions (m).
    R : ndarray, shape (n, 3, 3)
        Backbone frames (tube 1's material frame); column 3 is the tangent.
    n : ndarray, shape (n, 3)
        Internal force (N), world frame.
    m : ndarray, shape (n, 3)
        Internal moment (N m), world frame.
    u : ndarray, shape (n, 3)
        Backbone (tube 1) curvature in its own frame (1/m).
    uz : ndarray, shape (n, m_tubes)
        Torsional curvature of every tube (1/m); frozen after a tube ends.
    theta : ndarray, shape (n, m_tubes)
        Material angle of every tube relative to tube 1 (rad).
    info : SolveInfo
        Convergence report.
    """

    s: np.ndarray
    p: np.ndarray
    R: np.ndarray
    n: np.ndarray
    m: np.ndarray
    u: np.ndarray
    uz: np.ndarray
    theta: np.ndarray
    info: SolveInfo
    _spline: Any = field(default=None, init=False, repr=False, compare=False)

    @property
    def length(self) -> float:
        """Robot length ``S`` (m)."""
        return float(self.s[-1])

    @property
    def tip(self) -> np.ndarray:
        """Tip position ``p(S)`` (m), shape (3,)."""
        return self.p[-1].copy()

    def position(self, s_query: Any) -> np.ndarray:
        """Backbone positions at arc lengths ``s_query`` (m), shape (k, 3).

        Cubic Hermite interpolation using the exact tangents ``R[:, :, 2]`` (fourth-order
        accurate). Arc lengths outside ``[0, S]`` raise :class:`CtcrError`.
        """
        q = np.atleast_1d(finite_vector("s_query", s_query, error=CtcrError))
        tol = 1e-12 * max(1.0, self.length)
        if q.size and (q.min() < -tol or q.max() > self.length + tol):
            raise CtcrError(
                f"s_query must lie in [0, S] = [0, {self.length!r}] m, got range "
                f"[{q.min()!r}, {q.max()!r}]"
            )
        if self._spline is None:
            s, idx = np.unique(self.s, return_index=True)
            spline = CubicHermiteSpline(s, self.p[idx], self.R[idx, :, 2], axis=0)
            object.__setattr__(self, "_spline", spline)
        return np.asarray(self._spline(np.clip(q, 0.0, self.length)))

    def frames(self, s_query: Any) -> np.ndarray:
        """Backbone frames at arc lengths ``s_query`` (m), shape (k, 3, 3).

        Geodesic interpolation between the neighbouring samples ``s_j <= s <= s_j+1``:
        ``R(s) = R_j expm(t log(R_j^T R_j+1))``, ``t = (s - s_j) / (s_j+1 - s_j)`` (exactly
        orthonormal; second-order accurate in the sample spacing).
        """
        q = np.atleast_1d(finite_vector("s_query", s_query, error=CtcrError))
        tol = 1e-12 * max(1.0, self.length)
        if q.size and (q.min() < -tol or q.max() > self.length + tol):
            raise CtcrError(
                f"s_query must lie in [0, S] = [0, {self.length!r}] m, got range "
                f"[{q.min()!r}, {q.max()!r}]"
            )
        q = np.clip(q, 0.0, self.length)
        j = np.clip(np.searchsorted(self.s, q, side="right") - 1, 0, self.s.size - 2)
        h = self.s[j + 1] - self.s[j]
        t = np.where(h > 0, (q - self.s[j]) / np.where(h > 0, h, 1.0), 0.0)
        dR = np.einsum("kji,kjl->kil", self.R[j], self.R[j + 1])
        return np.einsum("kij,kjl->kil", self.R[j], _rodrigues(_log_so3(dR) * t[:, None]))

    def distributed_force(self, loads: Any) -> np.ndarray:
        """World-frame force density ``R(s) [fx, fy, 0]`` at ``self.s`` (N/m), shape (n, 3)."""
        from .loads import GaussianLoads

        if not isinstance(loads, GaussianLoads):
            raise LoadError(f"loads must be GaussianLoads, got {type(loads).__name__}")
        return body_to_world(self.R, loads.profile(self.s))

    def to_npz(self, path: str | os.PathLike[str]) -> Path:
        """Write every array and the solve report to ``path`` (.npz), atomically."""
        from ._io import atomic_savez

        return atomic_savez(
            path,
            s=self.s,
            p=self.p,
            R=self.R,
            n=self.n,
            m=self.m,
            u=self.u,
            uz=self.uz,
            theta=self.theta,
            method=np.array(self.info.method),
            converged=np.array(self.info.converged),
            residual=np.array(self.info.residual),
        )

    def to_csv(self, path: str | os.PathLike[str]) -> Path:
        """Write ``s, px, py, pz`` (m), then the frames row-major and ``n``, ``m``, as CSV."""
        from ._io import atomic_write_text

        cols = ["s_m", "px_m", "py_m", "pz_m"]
        cols += [f"R{i}{j}" for i in range(1, 4) for j in range(1, 4)]
        cols += ["nx_N", "ny_N", "nz_N", "mx_Nm", "my_Nm", "mz_Nm"]
        data = np.column_stack([self.s, self.p, self.R.reshape(-1, 9), self.n, self.m])
        lines = [",".join(cols)] + [",".join(f"{v:.12g}" for v in row) for row in data]
        return atomic_write_text(path, "\n".join(lines) + "\n")


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """``expm([w]x)`` for rotation vectors ``w`` (k, 3) -> (k, 3, 3)."""
    theta = np.linalg.norm(w, axis=1)
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    small = theta < 1e-8
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(theta) / np.where(small, 1.0, theta))
    b = np.where(
        small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(theta)) / np.where(small, 1.0, theta**2)
    )
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices (k, 3, 3) -> (k, 3) (angles below pi)."""
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack(
        [R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1
    )
    small = theta < 1e-6
    scale = np.where(
        small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.sin(np.where(small, 1.0, theta)))
    )
    return v * scale[:, None]

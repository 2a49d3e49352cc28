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

__all__ = ["Shape", "SolveInfo"]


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

    def distributed_force(self, loads: Any) -> np.ndarray:
        """World-frame force density ``R(s) [fx, fy, 0]`` at ``self.s`` (N/m), shape (n, 3)."""
        from .loads import GaussianLoads

        if not isinstance(loads, GaussianLoads):
            raise LoadError(f"loads must be GaussianLoads, got {type(loads).__name__}")
        fb = loads.profile(self.s)
        return np.einsum("nij,nj->ni", self.R[:, :, :2], fb)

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

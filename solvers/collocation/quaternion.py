"""Quaternion <-> rotation matrix conversions of the collocation states (``(w, x, y, z)``, w
first): symbolic (CasADi SX, for the equations) and numpy (for guesses and outputs)."""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["R_to_quat_np", "quat_to_R", "quat_to_R_np"]


def quat_to_R(q: Any) -> Any:
    """Rotation matrix of a (not necessarily unit) quaternion ``(w, x, y, z)`` (SX, 3x3)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    nn = w * w + x * x + y * y + z * z
    return (
        ca.vertcat(
            ca.horzcat(w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)),
            ca.horzcat(2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)),
            ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z),
        )
        / nn
    )


def quat_to_R_np(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions ``q (n, 4)`` normalised first: shape (n, 3, 3)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def R_to_quat_np(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(n, 4)`` (w first) of rotation matrices ``R (n, 3, 3)``."""
    out = np.empty((R.shape[0], 4))
    for k, M in enumerate(R):
        tr = M[0, 0] + M[1, 1] + M[2, 2]
        if tr > 0:
            s = 2.0 * math.sqrt(tr + 1.0)
            out[k] = (
                0.25 * s,
                (M[2, 1] - M[1, 2]) / s,
                (M[0, 2] - M[2, 0]) / s,
                (M[1, 0] - M[0, 1]) / s,
            )
        elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
            s = 2.0 * math.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2])
            out[k] = (
                (M[2, 1] - M[1, 2]) / s,
                0.25 * s,
                (M[0, 1] + M[1, 0]) / s,
                (M[0, 2] + M[2, 0]) / s,
            )
        elif M[1, 1] > M[2, 2]:
            s = 2.0 * math.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2])
            out[k] = (
                (M[0, 2] - M[2, 0]) / s,
                (M[0, 1] + M[1, 0]) / s,
                0.25 * s,
                (M[1, 2] + M[2, 1]) / s,
            )
        else:
            s = 2.0 * math.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1])
            out[k] = (
                (M[1, 0] - M[0, 1]) / s,
                (M[0, 2] + M[2, 0]) / s,
                (M[1, 2] + M[2, 1]) / s,
                0.25 * s,
            )
    return out / np.linalg.norm(out, axis=1, keepdims=True)

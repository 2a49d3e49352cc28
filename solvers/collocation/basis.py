"""The collocation basis: polynomial nodes (Radau or Legendre), the derivative matrix of the
Lagrange basis, the position quadrature and Lagrange weights at any point of an interval."""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["collocation_coefficients", "lagrange_weights", "quadrature_matrix"]


def collocation_coefficients(degree: int, scheme: str) -> tuple[np.ndarray, np.ndarray]:
    """Polynomial nodes ``tau (d+1,)`` and derivative matrix ``C (d+1, d+1)``.

    ``C[r, j]`` is the derivative of the Lagrange basis polynomial of node r at node j.
    """
    tau = np.append(0.0, ca.collocation_points(degree, scheme))
    C = np.zeros((degree + 1, degree + 1))
    for r in range(degree + 1):
        poly = np.poly1d([1.0])
        for k in range(degree + 1):
            if k != r:
                poly *= np.poly1d([1.0, -tau[k]]) / (tau[r] - tau[k])
        dpoly = np.polyder(poly)
        C[r] = dpoly(tau)
    return tau, C


def quadrature_matrix(C: np.ndarray) -> np.ndarray:
    """``A (d, d)``: collocation of ``p' = t`` gives ``p_j = p_0 + h sum_r A[j, r] t_r``.

    From ``sum_r C[r, j] p_r = h t_j`` (j = 1..d) and ``sum_r C[r, j] = 0``.
    """
    return np.linalg.inv(C[1:, 1:].T)


def lagrange_weights(tau: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Lagrange basis on nodes ``tau`` evaluated at ``x``: shape (len(x), len(tau))."""
    x = np.asarray(x, dtype=float).reshape(-1)
    tau = np.asarray(tau, dtype=float)
    same = np.eye(tau.size, dtype=bool)
    denom = np.where(same, 1.0, tau[:, None] - tau[None, :])  # (r, k): tau_r - tau_k
    # factor [i, r, k] = (x_i - tau_k) / (tau_r - tau_k), 1 where k == r
    factor = np.where(same[None], 1.0, (x[:, None, None] - tau[None, None, :]) / denom[None])
    return np.prod(factor, axis=2)

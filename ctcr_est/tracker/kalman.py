"""The Kalman core of the tracker: process-noise model, filters and RTS smoothers.

The state is the flattened body-frame profile ``x = f_body.ravel()`` (:data:`PROFILE_DIM` = 100
entries, index ``2 j + c`` for sample ``j`` of ``linspace(0, S, N_PROFILE)`` and component ``c``
in ``(fx, fy)``), in N/m; the constant-velocity model appends its rate of change (N/m/s), 200
states. The measurement is an estimator's profile (``H = [I 0]``) with its measurement noise
covariance ``R`` (100 x 100, (N/m)^2).

Models (continuous white noise, so variable frame intervals ``dt`` work):

``"random_walk"``
    ``x_{k+1} = x_k + w``, ``Q = q dt C``; ``q = process_noise`` in (N/m)^2/s.
``"constant_velocity"``
    ``F = [[I, dt I], [0, I]]``, ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) C``;
    ``q = process_noise`` in (N/m)^2/s^3 (the spectral density of the profile's acceleration).

``C`` (100 x 100, :func:`spatial_correlation`) is the spatial correlation of the process noise
along the profile: the identity by default, or a squared-exponential kernel of length
``process_length`` (a fraction of S) with ``fx`` and ``fy`` independent. The prior at the first
frame is ``x = 0`` with covariance ``initial_std^2 C`` (and ``initial_velocity_std^2 C`` for the
velocity).

Two implementations give the same numbers (the tests check it to 1e-8); both have the interface
``reset, reinflate, predict(dt), innovation(z, R) -> (state, d^2), log_det(state),
update(state), mean, std, snapshot, snapshot_bytes, smooth(dts, snapshots)``:

:class:`DenseFilter` (``structure="dense"``)
    A :class:`filterpy.kalman.KalmanFilter` with its generic ``predict(F, Q)`` and
    ``update(z, R)`` (100 x 100 or 200 x 200 matrix work per frame). It is the only choice when
    ``R`` changes from frame to frame (hybrid estimates with a Laplace band).
:class:`DecoupledFilter` (``structure="decoupled"``)
    When ``R`` is constant (a learned estimator's validation residual covariance), ``C`` and
    ``R`` are diagonalised together once: with ``C = L L^T`` and ``L^-1 R L^-T = U D U^T`` the
    modal coordinates ``a = (L U)^-1 x`` see process noise ``~ I`` and measurement noise ``D``
    (diagonal), so the filter splits exactly into 100 independent scalar (random walk) or 2 x 2
    (constant velocity) filters: one 100 x 100 matrix-vector product per frame for the
    measurement, one for the mean and one for the variances. ``structure="auto"`` (default)
    picks it whenever ``R`` is constant.

Smoothing: a Rauch-Tung-Striebel pass over the whole recording with each step's own ``F`` and
``Q``. The decoupled smoother stores 1 or 3 numbers per mode per frame; the dense one stores a
full covariance per frame (``T d^2`` floats). Timings: docs/benchmarks.md ("Design notes:
tracking and learning").
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import MeasurementError
from ..estimate import N_PROFILE, ForceEstimate

if TYPE_CHECKING:
    from .options import TrackerOptions

__all__ = [
    "PROFILE_DIM",
    "DecoupledFilter",
    "DenseFilter",
    "band_covariance",
    "check_covariance",
    "spatial_correlation",
]

PROFILE_DIM = 2 * N_PROFILE
"""Length of the flattened body-frame profile ``f_body.ravel()``."""


def spatial_correlation(length: float) -> np.ndarray:
    """``C`` (100, 100): squared-exponential over ``j / 49`` per component, or the identity."""
    if length == 0.0:
        return np.eye(PROFILE_DIM)
    u = np.linspace(0.0, 1.0, N_PROFILE)
    k = np.exp(-0.5 * ((u[:, None] - u[None, :]) / length) ** 2)
    k += 1e-6 * np.eye(N_PROFILE)  # keeps C positive definite for long correlation lengths
    return np.kron(k, np.eye(2))


def check_covariance(name: str, R: Any) -> np.ndarray:
    """``R`` as a symmetric (100, 100) float array with a non-negative diagonal."""
    try:
        arr = np.asarray(R, dtype=float)
    except (TypeError, ValueError) as err:
        raise MeasurementError(f"{name} must be a numeric (100, 100) array: {err}") from err
    if arr.shape != (PROFILE_DIM, PROFILE_DIM):
        raise MeasurementError(f"{name} must have shape (100, 100), got {arr.shape}")
    if not np.isfinite(arr).all():
        i, j = np.argwhere(~np.isfinite(arr))[0]
        raise MeasurementError(f"{name}[{i}, {j}] must be finite, got {arr[i, j]!r}")
    diag = np.diag(arr)
    if (diag < 0).any():
        i = int(np.flatnonzero(diag < 0)[0])
        raise MeasurementError(f"{name}[{i}, {i}] must be >= 0 (N/m)^2, got {diag[i]!r}")
    scale = max(float(np.abs(arr).max()), 1e-300)
    asym = float(np.abs(arr - arr.T).max())
    if asym > 1e-8 * scale:
        raise MeasurementError(f"{name} must be symmetric, max |R - R^T| = {asym:.3g}")
    return 0.5 * (arr + arr.T)


def band_covariance(estimate: ForceEstimate) -> np.ndarray:
    """``diag(estimate.f_body_std.ravel()**2)`` (100, 100), (N/m)^2: the measurement covariance
    ``"band"`` (per frame, from the estimate's one-sigma band).

    Raises
    ------
    MeasurementError
        The estimate has no ``f_body_std``.
    """
    if estimate.f_body_std is None:
        raise MeasurementError(
            f"measurement_covariance='band' needs estimate.f_body_std; the {estimate.mode!r} "
            "estimate has none"
        )
    return np.diag(np.asarray(estimate.f_body_std, dtype=float).reshape(PROFILE_DIM) ** 2)


class DecoupledFilter:
    """Exact modal decomposition for constant ``R`` (see the module docstring)."""

    def __init__(self, opts: TrackerOptions, C: np.ndarray, R: np.ndarray) -> None:
        self.cv = opts.model == "constant_velocity"
        self.q = opts.process_noise
        L = np.linalg.cholesky(C)
        Linv = np.linalg.inv(L)
        M = Linv @ R @ Linv.T
        d, U = np.linalg.eigh(0.5 * (M + M.T))
        tol = 1e-9 * max(float(np.abs(d).max()), 1e-300)
        if d.min() < -tol:
            raise MeasurementError(
                f"measurement covariance is not positive semi-definite (eigenvalue {d.min():.3g})"
            )
        self.D = np.clip(d, 0.0, None)
        self.T = L @ U  # x = T a
        self.Tinv = U.T @ Linv  # a = Tinv x
        self.T2 = self.T**2
        self.p0 = opts.initial_std**2
        self.pv0 = opts.initial_velocity_std**2
        self.reset()

    def reinflate(self) -> None:
        """Covariance back to the prior, mean kept (re-acquisition after a gated run)."""
        self.pxx = np.full(PROFILE_DIM, self.p0)
        if self.cv:
            self.pxv = np.zeros(PROFILE_DIM)
            self.pvv = np.full(PROFILE_DIM, self.pv0)

    def reset(self) -> None:
        """Back to the prior: zero mean, prior covariance."""
        n = PROFILE_DIM
        self.a = np.zeros(n)
        self.pxx = np.full(n, self.p0)
        if self.cv:
            self.v = np.zeros(n)
            self.pxv = np.zeros(n)
            self.pvv = np.full(n, self.pv0)

    def predict(self, dt: float) -> None:
        """Propagate mean and covariance over ``dt`` seconds (process noise included)."""
        q = self.q
        if not self.cv:
            self.pxx = self.pxx + q * dt
            return
        self.a = self.a + dt * self.v
        pxx, pxv, pvv = self.pxx, self.pxv, self.pvv
        self.pxx = pxx + 2.0 * dt * pxv + dt * dt * pvv + q * dt**3 / 3.0
        self.pxv = pxv + dt * pvv + q * dt * dt / 2.0
        self.pvv = pvv + q * dt

    def innovation(self, z: np.ndarray, R: np.ndarray | None) -> tuple[Any, float]:
        """``(state, d^2)`` of the measurement ``z (100,)`` (N/m) with covariance ``R`` (None: the
        constant one); mean and covariance are left unchanged. ``state`` goes to :meth:`update`."""
        y = self.Tinv @ z - self.a
        S = self.pxx + self.D
        return (y, S), float(np.dot(y * y, 1.0 / S))

    def log_det(self, state: tuple[np.ndarray, np.ndarray]) -> float:
        """log det of the innovation covariance (modal coordinates; a constant offset from
        the profile coordinates, the same for every process noise)."""
        return float(np.sum(np.log(state[1])))

    def update(self, state: tuple[np.ndarray, np.ndarray]) -> None:
        """Take the measurement whose :meth:`innovation` gave ``state``."""
        y, S = state
        kx = self.pxx / S
        self.a = self.a + kx * y
        if self.cv:
            kv = self.pxv / S
            self.v = self.v + kv * y
            self.pvv = self.pvv - self.pxv * kv
            self.pxv = self.pxv * self.D / S
        self.pxx = self.pxx * self.D / S

    def mean(self) -> np.ndarray:
        """Filtered profile, flat (100,), N/m."""
        return self.T @ self.a

    def std(self) -> np.ndarray:
        """One-sigma band of the profile, flat (100,), N/m."""
        return np.sqrt(self.T2 @ self.pxx)

    def snapshot(self) -> tuple[np.ndarray, ...]:
        """What the smoother needs of this frame (arrays the filter no longer changes)."""
        if self.cv:
            return (self.a, self.v, self.pxx, self.pxv, self.pvv)
        return (self.a, self.pxx)

    def snapshot_bytes(self) -> int:
        """Bytes one :meth:`snapshot` holds."""
        return (5 if self.cv else 2) * PROFILE_DIM * 8

    def smooth(
        self, dts: np.ndarray, snaps: list[tuple[np.ndarray, ...]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """RTS over stored snapshots; ``dts[k]`` is the interval from frame k-1 to k."""
        n = len(snaps)
        means = np.empty((n, PROFILE_DIM))
        stds = np.empty((n, PROFILE_DIM))
        q = self.q
        if not self.cv:
            a_s, p_s = snaps[-1]
            means[-1], stds[-1] = self.T @ a_s, np.sqrt(self.T2 @ p_s)
            for k in range(n - 2, -1, -1):
                a_f, p_f = snaps[k]
                p_pred = p_f + q * dts[k + 1]
                g = p_f / p_pred
                a_s = a_f + g * (a_s - a_f)
                p_s = p_f + g * g * (p_s - p_pred)
                means[k], stds[k] = self.T @ a_s, np.sqrt(self.T2 @ p_s)
            return means, stds
        a_s, v_s, sxx, sxv, svv = snaps[-1]
        means[-1], stds[-1] = self.T @ a_s, np.sqrt(self.T2 @ sxx)
        for k in range(n - 2, -1, -1):
            a_f, v_f, fxx, fxv, fvv = snaps[k]
            dt = dts[k + 1]
            # predicted moments (F P F^T + Q) and mean
            pxx = fxx + 2.0 * dt * fxv + dt * dt * fvv + q * dt**3 / 3.0
            pxv = fxv + dt * fvv + q * dt * dt / 2.0
            pvv = fvv + q * dt
            a_p = a_f + dt * v_f
            det = pxx * pvv - pxv * pxv
            # C_f F^T = [[fxx + dt fxv, fxv], [fxv + dt fvv, fvv]]; G = C_f F^T Pp^-1
            m11, m12 = fxx + dt * fxv, fxv
            m21, m22 = fxv + dt * fvv, fvv
            g11 = (m11 * pvv - m12 * pxv) / det
            g12 = (-m11 * pxv + m12 * pxx) / det
            g21 = (m21 * pvv - m22 * pxv) / det
            g22 = (-m21 * pxv + m22 * pxx) / det
            da, dv = a_s - a_p, v_s - v_f
            a_s = a_f + g11 * da + g12 * dv
            v_s = v_f + g21 * da + g22 * dv
            # P_s = P_f + G (P_s+1 - P_pred) G^T
            exx, exv, evv = sxx - pxx, sxv - pxv, svv - pvv
            t11 = g11 * exx + g12 * exv
            t12 = g11 * exv + g12 * evv
            t21 = g21 * exx + g22 * exv
            t22 = g21 * exv + g22 * evv
            sxx = fxx + t11 * g11 + t12 * g12
            sxv = fxv + t11 * g21 + t12 * g22
            svv = fvv + t21 * g21 + t22 * g22
            means[k], stds[k] = self.T @ a_s, np.sqrt(self.T2 @ np.clip(sxx, 0.0, None))
        return means, stds


class DenseFilter:
    """A :class:`filterpy.kalman.KalmanFilter` with column state ``x (d, 1)``."""

    def __init__(self, opts: TrackerOptions, C: np.ndarray, R: np.ndarray | None) -> None:
        from filterpy.kalman import KalmanFilter

        self.cv = opts.model == "constant_velocity"
        self.q = opts.process_noise
        self.C = C
        n = PROFILE_DIM
        self.d = 2 * n if self.cv else n
        self.kf = KalmanFilter(dim_x=self.d, dim_z=n)
        self.kf.H = np.hstack([np.eye(n), np.zeros((n, self.d - n))])
        self.kf.R = np.eye(n) if R is None else R  # used when a frame brings no R of its own
        self.P0 = C * opts.initial_std**2
        if self.cv:
            self.P0 = np.block(
                [[self.P0, np.zeros((n, n))], [np.zeros((n, n)), C * opts.initial_velocity_std**2]]
            )
        self._F_rw = np.eye(n)
        self.reset()

    def reinflate(self) -> None:
        """Covariance back to the prior, mean kept (re-acquisition after a gated run)."""
        self.kf.P = self.P0.copy()

    def reset(self) -> None:
        """Back to the prior: zero mean, prior covariance."""
        self.kf.x = np.zeros((self.d, 1))
        self.kf.P = self.P0.copy()

    def FQ(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition ``F`` and process noise ``Q`` over ``dt`` seconds."""
        q, C = self.q, self.C
        if not self.cv:
            return self._F_rw, (q * dt) * C
        n = PROFILE_DIM
        eye = np.eye(n)
        F = np.block([[eye, dt * eye], [np.zeros((n, n)), eye]])
        Q = q * np.block([[dt**3 / 3.0 * C, dt * dt / 2.0 * C], [dt * dt / 2.0 * C, dt * C]])
        return F, Q

    def predict(self, dt: float) -> None:
        """Propagate mean and covariance over ``dt`` seconds (process noise included)."""
        F, Q = self.FQ(dt)
        self.kf.predict(F=F, Q=Q)

    def innovation(self, z: np.ndarray, R: np.ndarray | None) -> tuple[Any, float]:
        """``(state, d^2)`` of the measurement ``z (100,)`` (N/m) with covariance ``R`` (None: the
        constant one); mean and covariance are left unchanged. ``state`` goes to :meth:`update`."""
        # filterpy's update computes S^-1 once; a gated frame is rolled back to the prior.
        kf = self.kf
        x_prior, P_prior = kf.x.copy(), kf.P.copy()
        kf.update(z.reshape(PROFILE_DIM, 1), R=R)
        if kf.x.shape != (self.d, 1):  # the broadcasting pitfall of filterpy 2.0.0
            raise MeasurementError(f"internal: filter state has shape {kf.x.shape}")
        d2 = float(kf.mahalanobis**2)
        kf.x, kf.P = x_prior, P_prior
        return kf, d2

    def log_det(self, state: Any) -> float:
        """log det of the innovation covariance of the last :meth:`innovation`."""
        sign, value = np.linalg.slogdet(state.S)
        return float(value) if sign > 0 else math.inf

    def update(self, state: Any) -> None:
        """Take the measurement whose :meth:`innovation` gave ``state``."""
        kf = self.kf
        kf.x, kf.P = kf.x_post, kf.P_post

    def mean(self) -> np.ndarray:
        """Filtered profile, flat (100,), N/m."""
        return self.kf.x[:PROFILE_DIM, 0].copy()

    def std(self) -> np.ndarray:
        """One-sigma band of the profile, flat (100,), N/m."""
        return np.sqrt(np.clip(np.diag(self.kf.P)[:PROFILE_DIM], 0.0, None))

    def snapshot(self) -> tuple[np.ndarray, ...]:
        """What the smoother needs of this frame (arrays the filter no longer changes)."""
        return (self.kf.x[:, 0].copy(), self.kf.P.copy())

    def snapshot_bytes(self) -> int:
        """Bytes one :meth:`snapshot` holds."""
        return (self.d + self.d * self.d) * 8

    def smooth(
        self, dts: np.ndarray, snaps: list[tuple[np.ndarray, ...]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """RTS with per-step ``F`` and ``Q``, in place over the stored snapshots."""
        n = len(snaps)
        means = np.empty((n, PROFILE_DIM))
        stds = np.empty((n, PROFILE_DIM))
        x_s, P_s = snaps[-1]
        means[-1] = x_s[:PROFILE_DIM]
        stds[-1] = np.sqrt(np.clip(np.diag(P_s)[:PROFILE_DIM], 0.0, None))
        for k in range(n - 2, -1, -1):
            x_f, P_f = snaps[k]
            F, Q = self.FQ(float(dts[k + 1]))
            P_pred = F @ P_f @ F.T + Q
            PfFt = P_f @ F.T
            G = np.linalg.solve(P_pred, PfFt.T).T  # P_f F^T P_pred^-1 (P_pred symmetric)
            x_s = x_f + G @ (x_s - F @ x_f)
            P_s = P_f + G @ (P_s - P_pred) @ G.T
            snaps[k] = (x_s, P_s)  # frees the filtered covariance as we go
            means[k] = x_s[:PROFILE_DIM]
            stds[k] = np.sqrt(np.clip(np.diag(P_s)[:PROFILE_DIM], 0.0, None))
        return means, stds

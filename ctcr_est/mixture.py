"""Gaussian mixtures fitted to learned force profiles (the hybrid's start and prior mean).

:func:`fit_mixture` turns a sampled body-frame profile into a :class:`GaussianLoads`;
:class:`MixtureFit` is that mixture with its forward solve (marker residual, frames, warm start),
made by :class:`ctcr_est.Estimator` for ``cascade="best_fit"``, ``ddca_frames="fit"`` and the
hybrid mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .loads import GaussianLoads

__all__ = ["MixtureFit", "fit_mixture"]


@dataclass(frozen=True)
class MixtureFit:
    """The Gaussian mixture fitted to a learned profile and its forward solve: ``loads``, the
    RMS marker residual (m), the frames on the profile grid ``(50, 3, 3)`` and the collocation
    unknowns ``w`` of the solve (the hybrid's warm start; None when the solver gave none)."""

    loads: GaussianLoads
    residual: float
    frames: np.ndarray
    w: np.ndarray | None


def fit_mixture(
    s: np.ndarray,
    profile: np.ndarray,
    n_loads: int | None = None,
    *,
    c: float = 1000.0,
    max_loads: int = 3,
    threshold: float = 0.2,
    S: float | None = None,
    noise_var: np.ndarray | None = None,
) -> GaussianLoads:
    """Gaussian mixture fitted to a sampled body-frame profile.

    Peaks of ``|f|`` (local maxima, strongest first) give the initial locations, then amplitudes
    and locations are refined by a few Gauss-Newton steps on the profile misfit. The number of
    components is ``n_loads`` if given; else, with ``noise_var`` (the variance of the profile
    samples), the N in 1..max_loads with the smallest BIC ``chi^2 + 3 N ln(2 n)``; else the number
    of peaks at least ``threshold`` of the largest.

    Parameters
    ----------
    s : ndarray, shape (n,)
        Arc lengths (m).
    profile : ndarray, shape (n, 2)
        Body-frame force density (N/m).
    n_loads : int, optional
    c : float
        Concentration of every component (1/m^2).
    S : float, optional
        Robot length (m); locations are kept inside ``(0.01 S, 0.99 S)``.
    noise_var : ndarray, shape (n, 2), optional
        Variance of the profile samples ((N/m)^2), e.g. a learned model's validation residual.

    Returns
    -------
    GaussianLoads
    """
    s = np.asarray(s, dtype=float)
    f = np.asarray(profile, dtype=float)
    S = float(S if S is not None else s[-1])
    lo, hi = 0.01 * S, 0.99 * S
    s_f = np.linspace(s[0], s[-1], 8 * len(s))
    f_f = np.column_stack([np.interp(s_f, s, f[:, k]) for k in range(2)])
    mag_f = np.linalg.norm(f_f, axis=1)
    # local maxima (a plateau's last point), strongest first (ties in arc-length order)
    inner = mag_f[1:-1]
    idx = np.flatnonzero((inner >= mag_f[:-2]) & (inner > mag_f[2:])) + 1
    peaks = [int(i) for i in idx[np.argsort(-mag_f[idx], kind="stable")]]
    top = float(mag_f.max()) if mag_f.size else 0.0

    def fit(n: int) -> tuple[GaussianLoads, float]:
        mu = [float(np.clip(s_f[i], lo, hi)) for i in peaks[:n]]
        while len(mu) < n:
            grid = np.sort(np.array(mu + [lo, hi]))
            gap = int(np.argmax(np.diff(grid)))
            mu.append(float(0.5 * (grid[gap] + grid[gap + 1])))
        mu_arr = np.array(mu)
        for _ in range(5):  # variable projection: amplitudes in closed form, Gauss-Newton on mu
            G = np.exp(-c * (s[:, None] - mu_arr[None, :]) ** 2)
            amps = np.linalg.lstsq(G, f, rcond=None)[0]
            r = (G @ amps - f).reshape(-1)
            dG = G * 2 * c * (s[:, None] - mu_arr[None, :])
            Jmu = (dG[:, :, None] * amps[None, :, :]).transpose(0, 2, 1).reshape(-1, n)
            step = np.linalg.lstsq(Jmu, -r, rcond=None)[0]
            mu_arr = np.clip(mu_arr + np.clip(step, -0.02, 0.02), lo, hi)
        G = np.exp(-c * (s[:, None] - mu_arr[None, :]) ** 2)
        amps = np.linalg.lstsq(G, f, rcond=None)[0]
        resid = G @ amps - f
        chi2 = (
            float(np.sum(resid**2 / noise_var))
            if noise_var is not None
            else float(np.sum(resid**2))
        )
        order = np.argsort(mu_arr)
        loads = GaussianLoads(
            tuple(amps[order, 0]), tuple(amps[order, 1]), tuple(mu_arr[order]), (float(c),) * n
        )
        return loads, chi2

    if n_loads is not None:
        return fit(n_loads)[0]
    if noise_var is not None:
        best = None
        for n in range(1, max_loads + 1):
            loads, chi2 = fit(n)
            bic = chi2 + 3 * n * math.log(f.size)
            if best is None or bic < best[0]:
                best = (bic, loads)
        return best[1] if best is not None else fit(1)[0]
    significant = [i for i in peaks if mag_f[i] >= threshold * top] if top > 0 else []
    return fit(max(1, min(len(significant), max_loads)))[0]

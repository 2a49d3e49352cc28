"""Gaussian-mixture distributed loads (the seed paper's eq. 3-4).

The distributed force per unit length is ``f(s) = R(s) [fx(s), fy(s), 0]`` with
``fx(s) = sum_k ax_k exp(-c_k (s - mu_k)^2)`` and ``fy`` likewise: a body-frame (follower) load.
``ax, ay`` in N/m, ``mu`` in m, ``c`` in 1/m^2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._checks import finite_vector
from .errors import LoadError

__all__ = ["GaussianLoads", "AMPLITUDE_LIMIT", "C_LIMIT"]

AMPLITUDE_LIMIT = 1e9
"""Largest accepted amplitude magnitude (N/m): far beyond any load a tube robot survives, and
small enough that no sum of components overflows."""
C_LIMIT = 1e12
"""Largest accepted concentration (1/m^2): a Gaussian of sigma 0.7 um, far below any mesh."""


@dataclass(frozen=True)
class GaussianLoads:
    """A mixture of ``N >= 0`` Gaussian force densities along the backbone.

    Parameters
    ----------
    ax, ay : sequence of float, shape (N,)
        Amplitudes along the body axes d1 and d2 (N/m), magnitude at most ``AMPLITUDE_LIMIT``.
    mu : sequence of float, shape (N,)
        Peak locations (m); must lie in ``(0, S)`` for the robot it is applied to.
    c : sequence of float, shape (N,)
        Concentrations (1/m^2) in ``(0, C_LIMIT]``; ``sigma = 1 / sqrt(2 c)`` (c = 1000 gives
        about 22 mm).
    """

    ax: tuple[float, ...] = ()
    ay: tuple[float, ...] = ()
    mu: tuple[float, ...] = ()
    c: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not self._plain_floats_valid():
            self._validate()

    def _plain_floats_valid(self) -> bool:
        """The common case checked without numpy (a few microseconds instead of ~0.1 ms):
        four tuples of Python or numpy float64 values, of equal length, finite and within the
        limits; they are stored as plain floats. False sends anything else, valid or not, to
        :meth:`_validate`, which normalises it or raises the error naming the field."""
        fields = (self.ax, self.ay, self.mu, self.c)
        if not all(type(f) is tuple for f in fields):
            return False
        n = len(self.ax)
        for f in fields:
            if len(f) != n or not all(isinstance(v, float) and math.isfinite(v) for v in f):
                return False
        if not all(0.0 < v <= C_LIMIT for v in self.c):
            return False
        if not all(abs(v) <= AMPLITUDE_LIMIT for v in self.ax + self.ay):
            return False
        for name, f in zip(("ax", "ay", "mu", "c"), fields, strict=True):
            object.__setattr__(self, name, tuple(float(v) for v in f))
        return True

    def _validate(self) -> None:
        """Every field checked with the error that names it, and stored as a tuple of floats."""
        arrays = {}
        for name in ("ax", "ay", "mu", "c"):
            arrays[name] = finite_vector(f"loads.{name}", getattr(self, name), error=LoadError)
        n = arrays["ax"].size
        for name, arr in arrays.items():
            if arr.size != n:
                raise LoadError(
                    f"loads.{name} has {arr.size} entries but loads.ax has {n}: all four must match"
                )
        for k, ck in enumerate(arrays["c"]):
            if not 0 < ck <= C_LIMIT:
                raise LoadError(
                    f"loads.c[{k}] must lie in (0, {C_LIMIT:g}] 1/m^2, got {float(ck)!r}"
                )
        for name in ("ax", "ay"):
            big = np.abs(arrays[name]) > AMPLITUDE_LIMIT
            if big.any():
                k = int(np.flatnonzero(big)[0])
                raise LoadError(
                    f"loads.{name}[{k}] = {float(arrays[name][k])!r} N/m exceeds the accepted "
                    f"magnitude {AMPLITUDE_LIMIT:g} N/m (check the units: N/m)"
                )
        for name, arr in arrays.items():
            object.__setattr__(self, name, tuple(float(v) for v in arr))

    # ------------------------------------------------------------------ basics
    @property
    def n(self) -> int:
        """Number of Gaussian components ``N``."""
        return len(self.ax)

    @classmethod
    def none(cls) -> GaussianLoads:
        """No distributed load (``N = 0``)."""
        return cls()

    def check_support(self, S: float) -> None:
        """Raise :class:`LoadError` unless every ``mu_k`` lies in ``(0, S)``."""
        for k, m in enumerate(self.mu):
            if not 0.0 < m < S:
                raise LoadError(f"loads.mu[{k}]={m!r} m must lie in (0, S) = (0, {S!r}) m")

    def profile(self, s: Sequence[float] | np.ndarray) -> np.ndarray:
        """Body-frame force density at arc lengths ``s``.

        Parameters
        ----------
        s : array_like, shape (n,)
            Arc lengths (m).

        Returns
        -------
        ndarray, shape (n, 2)
            ``(fx, fy)`` in N/m.
        """
        s_arr = np.atleast_1d(np.asarray(s, dtype=float))
        if s_arr.ndim != 1:
            raise LoadError(f"s must be 1-D, got shape {s_arr.shape}")
        out = np.zeros((s_arr.size, 2))
        if self.n == 0:
            return out
        w = np.exp(-np.asarray(self.c) * (s_arr[:, None] - np.asarray(self.mu)) ** 2)
        out[:, 0] = w @ np.asarray(self.ax)
        out[:, 1] = w @ np.asarray(self.ay)
        return out

    def profile_jacobian(
        self, s: Sequence[float] | np.ndarray, directions: str = "d1d2", with_c: bool = False
    ) -> np.ndarray:
        """Derivative of :meth:`profile` with respect to the load parameters.

        Parameters
        ----------
        s : array_like, shape (n,)
            Arc lengths (m).
        directions : {"d1d2", "d1"}
            Parameters ``(ax, ay, mu)`` or ``(ax, mu)`` (``ay`` held fixed).
        with_c : bool
            Append the ``c`` block.

        Returns
        -------
        ndarray, shape (n, 2, P)
            ``d (fx, fy)(s_i) / d theta_j`` with ``theta = (ax_1..N, [ay_1..N], mu_1..N,
            [c_1..N])`` in SI units (N/m per N/m, N/m per m, N/m per 1/m^2).
        """
        if directions not in ("d1d2", "d1"):
            raise LoadError(f"directions must be 'd1d2' or 'd1', got {directions!r}")
        s_arr = np.atleast_1d(np.asarray(s, dtype=float))
        if s_arr.ndim != 1:
            raise LoadError(f"s must be 1-D, got shape {s_arr.shape}")
        ax, ay, mu, c = (np.asarray(v, dtype=float) for v in (self.ax, self.ay, self.mu, self.c))
        d = s_arr[:, None] - mu[None, :]
        G = np.exp(-c[None, :] * d**2)  # (n, N)
        Z = np.zeros_like(G)
        dG_dmu = G * 2 * c[None, :] * d
        blocks = [(G, Z)] + ([(Z, G)] if directions == "d1d2" else [])
        blocks.append((dG_dmu * ax[None, :], dG_dmu * ay[None, :]))
        if with_c:
            dG_dc = -G * d**2
            blocks.append((dG_dc * ax[None, :], dG_dc * ay[None, :]))
        Jx = np.hstack([bx for bx, _ in blocks])
        Jy = np.hstack([by for _, by in blocks])
        return np.stack([Jx, Jy], axis=1)

    # ------------------------------------------------------------------ packing
    def to_vector(self, include_c: bool = True) -> np.ndarray:
        """Flat parameter vector ``[ax_1..ax_N, ay_1..ay_N, mu_1..mu_N(, c_1..c_N)]``."""
        parts = [self.ax, self.ay, self.mu] + ([self.c] if include_c else [])
        return (
            np.concatenate([np.asarray(p, dtype=float) for p in parts]) if self.n else np.zeros(0)
        )

    @classmethod
    def from_vector(
        cls, vector: Sequence[float] | np.ndarray, n: int, c: float | Sequence[float] | None = None
    ) -> GaussianLoads:
        """Inverse of :meth:`to_vector`.

        Parameters
        ----------
        vector : array_like, shape (4N,) or (3N,)
            Packed parameters; with ``3N`` entries ``c`` must be given.
        n : int
            Number of components ``N``.
        c : float or sequence, optional
            Concentration(s) when the vector holds none.
        """
        vec = finite_vector("loads vector", vector, error=LoadError)
        if n < 0:
            raise LoadError(f"number of loads must be >= 0, got {n}")
        if vec.size == 4 * n:
            blocks = vec.reshape(4, n)
            return cls(*(tuple(b) for b in blocks))
        if vec.size == 3 * n:
            if c is None:
                raise LoadError(f"a vector of {vec.size} = 3N entries needs c")
            c_arr = np.broadcast_to(np.asarray(c, dtype=float), (n,))
            blocks = vec.reshape(3, n)
            return cls(tuple(blocks[0]), tuple(blocks[1]), tuple(blocks[2]), tuple(c_arr))
        raise LoadError(
            f"loads vector must have 3N or 4N = {3 * n} or {4 * n} entries, got {vec.size}"
        )

    def sorted(self) -> GaussianLoads:
        """The same loads with components ordered by ``mu`` (mixtures are permutation-invariant)."""
        order = np.argsort(self.mu, kind="stable")
        return GaussianLoads(
            *(tuple(np.asarray(getattr(self, k))[order]) for k in ("ax", "ay", "mu", "c"))
        )

    def scaled(self, factor: float) -> GaussianLoads:
        """Amplitudes multiplied by ``factor`` (used by load continuation)."""
        return GaussianLoads(
            tuple(factor * a for a in self.ax), tuple(factor * a for a in self.ay), self.mu, self.c
        )

    def to_dict(self) -> dict[str, list[float]]:
        """Plain lists, for JSON."""
        return {k: list(getattr(self, k)) for k in ("ax", "ay", "mu", "c")}

    @classmethod
    def coerce(cls, loads: Any) -> GaussianLoads:
        """Accept ``None`` (no load), a GaussianLoads or a dict with the four keys."""
        if loads is None:
            return cls()
        if isinstance(loads, GaussianLoads):
            return loads
        if isinstance(loads, dict):
            unknown = set(loads) - {"ax", "ay", "mu", "c"}
            if unknown:
                raise LoadError(f"unknown load key(s) {sorted(unknown)}")
            return cls(**loads)
        raise LoadError(f"loads must be GaussianLoads, a dict or None, got {type(loads).__name__}")

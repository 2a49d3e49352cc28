"""Simulated motion-capture recordings of a contact sliding along the robot.

:func:`simulate_recording` reproduces the seed paper's experiment in simulation: a probe (the
Kuka) presses on the tubes with a force density of one Gaussian whose peak ``mu`` slides from
about 0.2 S to 0.9 S and back, optionally with a second static force and a sweep of a tube's
rotation ``alpha``. Markers come from the forward model :func:`ctcr_est.solve_shape`, with
Gaussian noise, dropped markers and occasional ghosts. :class:`SimulatedSource` replays it as a
:class:`~ctcr_est.mocap.MarkerSource` (labelled, or as an unlabeled point cloud).

Key frames: the forward model is solved at key times spaced at most ``solve_every`` apart
(including the first and last frame), and the clean marker positions of the frames in between
are interpolated by a cubic spline in time (scipy ``CubicSpline``, not-a-knot), per marker and
coordinate. The truth (loads, profile, q) is evaluated exactly at every frame. With the default
0.05 s and the default sliding speed the interpolation error is far below the 0.1 mm marker
noise (``SimulationTruth.meta["interpolation"]`` records the key-frame spacing); pass
``solve_every=0`` to solve every frame.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import finite_float, finite_vector, positive_float
from .._io import atomic_savez
from ..configuration import Configuration
from ..errors import ConfigurationError, LoadError, SolverError
from ..loads import GaussianLoads
from ..robot import Robot
from .sources import ClosingSource, MarkerFrame, TrajectorySource
from .trajectory import MarkerTrajectory

__all__ = [
    "RotationSweep",
    "SimulatedSource",
    "SimulationTruth",
    "SlidingContact",
    "simulate_recording",
]

N_SAMPLES = 50
GHOST_DISTANCE = (0.05, 0.20)
"""A labelled ghost is moved this far (m, uniform) from the true marker, in a random direction."""


@dataclass(frozen=True)
class SlidingContact:
    """One Gaussian force density whose peak slides along the robot and back.

    ``mu(t) = S (lo + (hi - lo) (1 - cos(2 pi (t / period_s + phase))) / 2)``: at ``t = 0`` the
    peak is at ``lo S``, at half a period at ``hi S``; smooth (zero speed at the turning points).

    Attributes
    ----------
    amplitude : (float, float)
        ``(ax, ay)`` in N/m (body frame), constant.
    c : float
        Concentration (1/m^2), > 0; 1000 gives sigma of about 22 mm.
    mu_range : (float, float)
        ``(lo, hi)`` as fractions of S, ``0 < lo < hi < 1``.
    period_s : float or None
        Time of one there-and-back (s); None: the recording's duration.
    phase : float
        Phase offset in periods.
    turn : float
        Angle (rad) by which the load's direction turns in the body cross-section over the
        recording, at a constant rate from ``amplitude`` (at ``t = 0``): ``pi / 2`` turns a d1
        load towards d2; 0 (default) keeps it fixed.
    """

    amplitude: tuple[float, float] = (0.5, 0.0)
    c: float = 1000.0
    mu_range: tuple[float, float] = (0.2, 0.9)
    period_s: float | None = None
    phase: float = 0.0
    turn: float = 0.0

    def __post_init__(self) -> None:
        amp = finite_vector("contact.amplitude", self.amplitude, 2, LoadError)
        object.__setattr__(self, "amplitude", (float(amp[0]), float(amp[1])))
        object.__setattr__(self, "c", positive_float("contact.c", self.c, LoadError))
        lo, hi = finite_vector("contact.mu_range", self.mu_range, 2, LoadError)
        if not 0.0 < lo < hi < 1.0:
            raise LoadError(f"contact.mu_range must satisfy 0 < lo < hi < 1, got {self.mu_range!r}")
        object.__setattr__(self, "mu_range", (float(lo), float(hi)))
        if self.period_s is not None:
            object.__setattr__(self, "period_s", positive_float("contact.period_s", self.period_s))
        object.__setattr__(self, "phase", finite_float("contact.phase", self.phase))
        object.__setattr__(self, "turn", finite_float("contact.turn", self.turn))

    def mu(self, t: np.ndarray, S: float, duration_s: float) -> np.ndarray:
        """Peak location (m) at times ``t`` (s), shape like ``t``."""
        period = self.period_s if self.period_s is not None else duration_s
        lo, hi = self.mu_range
        w = 0.5 * (1.0 - np.cos(2.0 * np.pi * (np.asarray(t) / period + self.phase)))
        return S * (lo + (hi - lo) * w)

    def amplitudes(self, t: np.ndarray, duration_s: float) -> np.ndarray:
        """Body-frame amplitudes ``(ax, ay)`` (N/m) at times ``t (T,)`` (s), shape (T, 2):
        ``amplitude`` turned by ``turn * t / duration_s``."""
        t = np.asarray(t, dtype=float).reshape(-1)
        angle = self.turn * t / duration_s if duration_s > 0 else np.zeros_like(t)
        c, s = np.cos(angle), np.sin(angle)
        ax, ay = self.amplitude
        return np.stack([c * ax - s * ay, s * ax + c * ay], axis=1)


@dataclass(frozen=True)
class RotationSweep:
    """A sinusoidal sweep of tube rotations: ``alpha_i(t) = alpha_i + amplitude sin(2 pi t / P)``.

    Attributes
    ----------
    amplitude : float
        Sweep amplitude (rad).
    period_s : float or None
        Period ``P`` (s); None: the recording's duration.
    tubes : tuple of int or None
        Tubes swept, numbered from 1 (innermost); None: the outermost tube.
    """

    amplitude: float = 0.5
    period_s: float | None = None
    tubes: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "amplitude", finite_float("rotation_sweep.amplitude", self.amplitude)
        )
        if self.period_s is not None:
            object.__setattr__(
                self, "period_s", positive_float("rotation_sweep.period_s", self.period_s)
            )
        if self.tubes is not None:
            tubes = tuple(self.tubes)
            for t in tubes:
                if isinstance(t, bool) or not isinstance(t, int) or t < 1:
                    raise ConfigurationError(
                        f"rotation_sweep.tubes must hold tube numbers >= 1, got {self.tubes!r}"
                    )
            object.__setattr__(self, "tubes", tubes)

    def alpha(self, t: np.ndarray, alpha0: np.ndarray, duration_s: float) -> np.ndarray:
        """Rotations (rad), shape (len(t), m)."""
        m = alpha0.size
        tubes = self.tubes if self.tubes is not None else (m,)
        for tube in tubes:
            if tube > m:
                raise ConfigurationError(
                    f"rotation_sweep.tubes names tube {tube} but the robot has {m} tubes"
                )
        period = self.period_s if self.period_s is not None else duration_s
        out = np.tile(alpha0, (np.size(t), 1))
        sweep = self.amplitude * np.sin(2.0 * np.pi * np.asarray(t) / period)
        for tube in tubes:
            out[:, tube - 1] += sweep
        return out


@dataclass(frozen=True)
class SimulationTruth:
    """What a simulated recording really was, per frame.

    Attributes
    ----------
    times : ndarray, shape (T,)
        Frame times (s).
    q : ndarray, shape (T, 2m)
        Configuration per frame ``(alpha, beta)`` (rad, m).
    loads : ndarray, shape (T, N, 4)
        GaussianLoads parameters per frame, columns ``(ax, ay, mu, c)`` (N/m, N/m, m, 1/m^2);
        component 0 is the sliding contact, component 1 the static force if any.
    s : ndarray, shape (T, 50)
        Profile arc lengths ``linspace(0, S, 50)`` (m).
    f_body : ndarray, shape (T, 50, 2)
        True body-frame profile (N/m), exact at every frame.
    s_markers : ndarray, shape (K,)
        Marker arc lengths (m).
    markers_clean : ndarray, shape (T, K, 3)
        Noise-free marker positions (m): forward model at key frames, cubic in between.
    dropped, ghost : ndarray of bool, shape (T, K)
        Markers dropped (NaN) / replaced by a ghost in the labelled trajectory.
    key_times : ndarray, shape (n_key,)
        Times (s) at which the forward model was solved.
    meta : dict
        Parameters of the simulation and solve statistics.
    """

    times: np.ndarray
    q: np.ndarray
    loads: np.ndarray
    s: np.ndarray
    f_body: np.ndarray
    s_markers: np.ndarray
    markers_clean: np.ndarray
    dropped: np.ndarray
    ghost: np.ndarray
    key_times: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        """Number of frames ``T``."""
        return int(self.times.shape[0])

    def loads_at(self, i: int) -> GaussianLoads:
        """The loads of frame ``i``."""
        p = self.loads[i]
        return GaussianLoads(ax=p[:, 0], ay=p[:, 1], mu=p[:, 2], c=p[:, 3])

    def configuration_at(self, i: int) -> Configuration:
        """The configuration of frame ``i``."""
        return Configuration.from_vector(self.q[i])

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write every array and ``meta`` (JSON) to ``path`` (``.npz``), atomically."""
        names = ("times", "q", "loads", "s", "f_body", "s_markers", "markers_clean")
        arrays: dict[str, Any] = {k: getattr(self, k) for k in names}
        arrays.update(dropped=self.dropped, ghost=self.ghost, key_times=self.key_times)
        arrays["meta_json"] = np.array(json.dumps(self.meta))
        return atomic_savez(path, **arrays)


def simulate_recording(
    robot: Robot,
    q: Configuration | Any,
    duration_s: float,
    rate_hz: float,
    *,
    contact: SlidingContact | None = None,
    second_force: GaussianLoads | None = None,
    rotation_sweep: RotationSweep | None = None,
    marker_noise: float = 1e-4,
    dropout: float = 0.05,
    ghost_rate: float = 0.001,
    s_markers: Any = None,
    n_markers: int = 12,
    seed: int = 0,
    solve_every: float = 0.05,
    method: str | None = None,
) -> tuple[MarkerTrajectory, SimulationTruth]:
    """Simulate a motion-capture recording of a contact sliding along the robot.

    Parameters
    ----------
    robot : Robot
    q : Configuration or array_like, shape (2m,)
        Base configuration (rad, m); ``rotation_sweep`` varies its alphas over time.
    duration_s : float
        Length of the recording (s); ``T = round(duration_s * rate_hz)`` frames at
        ``t_i = i / rate_hz``.
    rate_hz : float
        Frame rate (Hz), e.g. 240 (OptiTrack).
    contact : SlidingContact, optional
        The sliding load; default ``SlidingContact()`` (0.5 N/m along d1, c = 1000, mu from
        0.2 S to 0.9 S and back once over the recording).
    second_force : GaussianLoads, optional
        A static Gaussian load added to every frame (mu in m, within (0, S)).
    rotation_sweep : RotationSweep, optional
        Sweep of tube rotations (default none).
    marker_noise : float
        Standard deviation of isotropic Gaussian noise per coordinate (m), >= 0.
    dropout : float
        Probability that a marker is missing (NaN row) in a frame, independently, in [0, 1).
    ghost_rate : float
        Probability that a (not dropped) marker is replaced by a ghost in a frame, in [0, 1):
        in the labelled trajectory a ghost is the marker moved 5 to 20 cm in a random direction
        (a mislabelled far-off point). :class:`SimulatedSource` with ``unlabeled=True`` adds
        extra points instead.
    s_markers : array_like, shape (K,), optional
        Marker arc lengths (m) in ``(0, S]``; default ``n_markers`` evenly spaced on (0, S].
    n_markers : int
        Number of markers when ``s_markers`` is not given (default 12, the paper's best).
    seed : int
        Seed of the noise, dropouts and ghosts.
    solve_every : float
        Largest interval between forward-model key frames (s), >= 0; 0 solves every frame.
    method : str, optional
        Forward model method for :func:`ctcr_est.solve_shape` (its default when None).

    Returns
    -------
    trajectory : MarkerTrajectory
        ``positions (T, K, 3)`` m in the robot base frame, labels ``slot_1..slot_K``.
    truth : SimulationTruth

    Raises
    ------
    ConfigurationError, LoadError
        Invalid parameters (the field is named).
    SolverError
        The forward model failed at a key frame (its time is named).
    """
    setup = _Setup.checked(
        robot, q, duration_s, rate_hz, contact=contact, second_force=second_force,
        rotation_sweep=rotation_sweep, marker_noise=marker_noise, dropout=dropout,
        ghost_rate=ghost_rate, s_markers=s_markers, n_markers=n_markers, seed=seed,
        solve_every=solve_every,
    )  # fmt: skip
    n, S = setup.n, setup.S
    times = np.arange(n) / setup.rate_hz

    # per-frame truth, exact
    q_all = np.hstack([setup.alphas(times), np.tile(np.asarray(setup.q0.beta), (n, 1))])
    params = setup.load_parameters(times)
    s_grid = np.linspace(0.0, S, N_SAMPLES)
    f_body = _profiles(params, s_grid)

    # forward model at key frames, cubic in between
    key_times = setup.key_times(times)
    t_solve = time.perf_counter()
    key_markers = _key_markers(robot, setup, key_times, method)
    t_solve = time.perf_counter() - t_solve
    if key_times.size == times.size:
        clean = key_markers
    else:
        from scipy.interpolate import CubicSpline

        clean = CubicSpline(key_times, key_markers, axis=0)(times)

    noisy = _NoisyMarkers.draw(clean, setup)
    meta = _meta(robot, setup, method, int(key_times.size), t_solve)
    truth = SimulationTruth(
        times=times,
        q=q_all,
        loads=params,
        s=np.tile(s_grid, (n, 1)),
        f_body=f_body,
        s_markers=setup.s_mk,
        markers_clean=clean,
        dropped=noisy.dropped,
        ghost=noisy.ghost,
        key_times=key_times,
        meta=meta,
    )
    source = {
        "format": "simulated",
        "frame_rate": setup.rate_hz,
        "robot": robot.name,
        "seed": seed,
        "marker_noise": setup.marker_noise,
        "dropout": float(dropout),
        "ghost_rate": float(ghost_rate),
        "n_ghosts": int(noisy.ghost.sum()),
        "n_dropped": int(noisy.dropped.sum()),
    }
    labels = [f"slot_{k + 1}" for k in range(setup.s_mk.size)]
    return MarkerTrajectory(times, noisy.positions, labels, source), truth


@dataclass(frozen=True)
class _Setup:
    """The checked parameters of :func:`simulate_recording` and what follows from them alone:
    the robot length ``S`` (m), the number of frames ``n`` and the marker arc lengths
    ``s_mk (K,)`` (m); ``extra`` is the static second force (no components when none)."""

    q0: Configuration
    duration_s: float
    rate_hz: float
    contact: SlidingContact
    extra: GaussianLoads
    rotation_sweep: RotationSweep | None
    marker_noise: float
    dropout: float
    ghost_rate: float
    seed: int
    solve_every: float
    S: float
    n: int
    s_mk: np.ndarray

    @classmethod
    def checked(
        cls,
        robot: Robot,
        q: Configuration | Any,
        duration_s: float,
        rate_hz: float,
        *,
        contact: SlidingContact | None,
        second_force: GaussianLoads | None,
        rotation_sweep: RotationSweep | None,
        marker_noise: float,
        dropout: float,
        ghost_rate: float,
        s_markers: Any,
        n_markers: int,
        seed: int,
        solve_every: float,
    ) -> _Setup:
        """The parameters of :func:`simulate_recording`, checked in the order of its
        signature (a :class:`ConfigurationError` or :class:`LoadError` names the field)."""
        if not isinstance(robot, Robot):
            raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
        q0 = Configuration.coerce(q)
        robot.check_configuration(q0)
        duration_s = positive_float("duration_s", duration_s)
        rate_hz = positive_float("rate_hz", rate_hz)
        marker_noise = finite_float("marker_noise", marker_noise)
        if marker_noise < 0:
            raise ConfigurationError(f"marker_noise must be >= 0 m, got {marker_noise!r}")
        for name, value in (("dropout", dropout), ("ghost_rate", ghost_rate)):
            v = finite_float(name, value)
            if not 0.0 <= v < 1.0:
                raise ConfigurationError(f"{name} must be in [0, 1), got {value!r}")
        solve_every = finite_float("solve_every", solve_every)
        if solve_every < 0:
            raise ConfigurationError(f"solve_every must be >= 0 s, got {solve_every!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigurationError(f"seed must be an integer >= 0, got {seed!r}")
        contact = SlidingContact() if contact is None else contact
        if not isinstance(contact, SlidingContact):
            raise ConfigurationError(
                f"contact must be a SlidingContact, got {type(contact).__name__}"
            )
        if rotation_sweep is not None and not isinstance(rotation_sweep, RotationSweep):
            raise ConfigurationError(
                f"rotation_sweep must be a RotationSweep, got {type(rotation_sweep).__name__}"
            )
        S = robot.length(q0)
        extra = GaussianLoads.coerce(second_force)
        extra.check_support(S)
        n = int(round(duration_s * rate_hz))
        if n < 2:
            raise ConfigurationError(
                f"duration_s * rate_hz must give at least 2 frames, got {duration_s!r} s * "
                f"{rate_hz!r} Hz = {duration_s * rate_hz:.3g}"
            )
        s_mk = _marker_arc_lengths(s_markers, n_markers, S)
        return cls(q0, duration_s, rate_hz, contact, extra, rotation_sweep, marker_noise,
                   dropout, ghost_rate, seed, solve_every, S, n, s_mk)  # fmt: skip

    def alphas(self, t: np.ndarray) -> np.ndarray:
        """Tube rotations (rad) at times ``t (T,)``, shape (T, m): swept, or constant."""
        alpha0 = np.asarray(self.q0.alpha)
        if self.rotation_sweep is not None:
            return self.rotation_sweep.alpha(t, alpha0, self.duration_s)
        return np.tile(alpha0, (t.size, 1))

    def load_parameters(self, t: np.ndarray) -> np.ndarray:
        """GaussianLoads parameters ``(ax, ay, mu, c)`` at times ``t (T,)``, shape (T, N, 4):
        the sliding contact first, then the static second force."""
        contact, extra = self.contact, self.extra
        mu = contact.mu(t, self.S, self.duration_s)
        params = np.empty((t.size, 1 + extra.n, 4))
        params[:, 0, :2] = contact.amplitudes(t, self.duration_s)
        params[:, 0, 2] = mu
        params[:, 0, 3] = contact.c
        if extra.n:
            params[:, 1:] = np.stack([extra.ax, extra.ay, extra.mu, extra.c], axis=1)
        return params

    def key_times(self, times: np.ndarray) -> np.ndarray:
        """The times (s) at which the forward model is solved: every frame when
        ``solve_every`` is at most a frame period, else evenly spaced at most ``solve_every``
        apart (the first and last frame included)."""
        if self.solve_every <= 1.0 / self.rate_hz:
            return times.copy()
        t_end = float(times[-1])
        n_key = int(math.ceil(t_end / self.solve_every - 1e-9)) + 1
        return np.linspace(0.0, t_end, max(n_key, 2))


def _marker_arc_lengths(s_markers: Any, n_markers: int, S: float) -> np.ndarray:
    """The marker arc lengths ``(K,)`` (m): ``s_markers`` checked to lie in (0, S], else
    ``n_markers`` evenly spaced on (0, S]."""
    if s_markers is None:
        if isinstance(n_markers, bool) or not isinstance(n_markers, int) or n_markers < 1:
            raise ConfigurationError(f"n_markers must be an integer >= 1, got {n_markers!r}")
        return S * np.arange(1, n_markers + 1) / n_markers
    s_mk = finite_vector("s_markers", s_markers)
    bad = (s_mk <= 0) | (s_mk > S + 1e-12)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ConfigurationError(f"s_markers[{k}] = {s_mk[k]!r} m must lie in (0, S = {S!r}]")
    return s_mk


def _profiles(params: np.ndarray, s_grid: np.ndarray) -> np.ndarray:
    """Body-frame profiles (T, len(s_grid), 2) N/m of the per-frame loads ``params (T, N, 4)``."""
    w = np.exp(-params[:, None, :, 3] * (s_grid[None, :, None] - params[:, None, :, 2]) ** 2)
    return np.stack(
        [np.einsum("tsk,tk->ts", w, params[:, :, 0]), np.einsum("tsk,tk->ts", w, params[:, :, 1])],
        axis=-1,
    )


def _key_markers(
    robot: Robot, setup: _Setup, key_times: np.ndarray, method: str | None
) -> np.ndarray:
    """Clean marker positions (n_key, K, 3) m from a forward solve at every key time; a failed
    solve is a :class:`SolverError` naming the time."""
    from ..forward import solve_shape

    contact, extra, q0 = setup.contact, setup.extra, setup.q0
    key_alpha = setup.alphas(key_times)
    key_mu = contact.mu(key_times, setup.S, setup.duration_s)
    key_amp = contact.amplitudes(key_times, setup.duration_s)
    key_markers = np.empty((key_times.size, setup.s_mk.size, 3))
    kwargs: dict[str, Any] = {} if method is None else {"method": method}
    for j, tk in enumerate(key_times):
        qk = Configuration(alpha=tuple(key_alpha[j]), beta=q0.beta)
        loads = GaussianLoads(
            ax=(float(key_amp[j, 0]), *extra.ax),
            ay=(float(key_amp[j, 1]), *extra.ay),
            mu=(float(key_mu[j]), *extra.mu),
            c=(contact.c, *extra.c),
        )
        try:
            shape = solve_shape(robot, qk, loads, **kwargs)
        except SolverError as err:
            raise SolverError(
                f"forward model failed at key frame t = {tk:.4f} s (mu = {key_mu[j]:.4f} m): {err}",
                status=err.status,
                iterations=err.iterations,
                residual=err.residual,
            ) from err
        key_markers[j] = shape.position(setup.s_mk)
    return key_markers


@dataclass(frozen=True)
class _NoisyMarkers:
    """The measured markers: ``positions (T, K, 3)`` m (NaN rows dropped) and the masks
    ``dropped``, ``ghost`` (T, K)."""

    positions: np.ndarray
    dropped: np.ndarray
    ghost: np.ndarray

    @classmethod
    def draw(cls, clean: np.ndarray, setup: _Setup) -> _NoisyMarkers:
        """Gaussian noise, dropouts and ghosts on ``clean (T, K, 3)``, from ``setup.seed``."""
        n, K = clean.shape[0], clean.shape[1]
        rng = np.random.default_rng(setup.seed)
        noisy = clean + rng.normal(0.0, 1.0, size=clean.shape) * setup.marker_noise
        dropped = rng.random((n, K)) < setup.dropout
        ghost = (rng.random((n, K)) < setup.ghost_rate) & ~dropped
        if ghost.any():
            g = int(ghost.sum())
            direction = rng.normal(size=(g, 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            dist = rng.uniform(*GHOST_DISTANCE, size=(g, 1))
            noisy[ghost] = clean[ghost] + dist * direction
        noisy[dropped] = np.nan
        return cls(noisy, dropped, ghost)


def _meta(
    robot: Robot, setup: _Setup, method: str | None, n_key: int, solve_s: float
) -> dict[str, Any]:
    """``SimulationTruth.meta``: the parameters, ``n_key`` forward solves taking ``solve_s``."""
    contact, rotation_sweep, duration_s = setup.contact, setup.rotation_sweep, setup.duration_s
    return {
        "robot": robot.name,
        "robot_hash": robot.hash,
        "duration_s": duration_s,
        "rate_hz": setup.rate_hz,
        "contact": {
            "amplitude": list(contact.amplitude),
            "c": contact.c,
            "mu_range": list(contact.mu_range),
            "period_s": contact.period_s if contact.period_s is not None else duration_s,
            "phase": contact.phase,
            "turn": contact.turn,
        },
        "second_force": setup.extra.to_dict() if setup.extra.n else None,
        "rotation_sweep": None
        if rotation_sweep is None
        else {
            "amplitude": rotation_sweep.amplitude,
            "period_s": rotation_sweep.period_s
            if rotation_sweep.period_s is not None
            else duration_s,
            "tubes": list(rotation_sweep.tubes or (robot.n_tubes,)),
        },
        "marker_noise": setup.marker_noise,
        "dropout": float(setup.dropout),
        "ghost_rate": float(setup.ghost_rate),
        "seed": setup.seed,
        "method": method,
        "interpolation": "none" if n_key == setup.n else "cubic",
        "solve_every": setup.solve_every,
        "n_key_frames": n_key,
        "solve_s": solve_s,
    }


class SimulatedSource(ClosingSource):
    """A simulated recording as a :class:`~ctcr_est.mocap.MarkerSource`.

    Parameters
    ----------
    trajectory : MarkerTrajectory
        A recording, typically from :func:`simulate_recording`.
    truth : SimulationTruth, optional
        Kept as ``self.truth`` for the consumer's comparisons.
    realtime : bool
        Pace frames by their time stamps (divided by ``speed``); default False.
    speed : float
        Playback speed factor for ``realtime``.
    unlabeled : bool
        Yield an unlabeled point cloud per frame (like Motive's unlabeled markers): the present
        markers in random order plus ``Poisson(ghost_points)`` extra points uniformly in the
        markers' bounding box grown by 5 cm; labels ``"Unlabeled <n>"`` with a running number.
        Default False: the labelled slots ``slot_1..slot_K`` with NaN rows.
    ghost_points : float
        Mean number of extra ghost points per unlabeled frame, >= 0.
    seed : int
        Seed of the shuffling and the extra points.
    clock, sleep : callables, optional
        Time source and sleep function (tests).
    """

    def __init__(
        self,
        trajectory: MarkerTrajectory,
        truth: SimulationTruth | None = None,
        *,
        realtime: bool = False,
        speed: float = 1.0,
        unlabeled: bool = False,
        ghost_points: float = 0.0,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Any] = time.sleep,
    ) -> None:
        self._replay = TrajectorySource(
            trajectory, realtime=realtime, speed=speed, clock=clock, sleep=sleep
        )
        self.trajectory = trajectory
        self.truth = truth
        self.unlabeled = bool(unlabeled)
        gp = finite_float("ghost_points", ghost_points)
        if gp < 0:
            raise ConfigurationError(f"ghost_points must be >= 0, got {ghost_points!r}")
        self.ghost_points = gp
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigurationError(f"seed must be an integer >= 0, got {seed!r}")
        self.seed = seed

    @classmethod
    def simulate(
        cls,
        robot: Robot,
        q: Configuration | Any,
        duration_s: float,
        rate_hz: float,
        *,
        realtime: bool = False,
        speed: float = 1.0,
        unlabeled: bool = False,
        ghost_points: float = 0.0,
        **simulate_options: Any,
    ) -> SimulatedSource:
        """Simulate with :func:`simulate_recording` (its keyword options) and wrap the result."""
        traj, truth = simulate_recording(robot, q, duration_s, rate_hz, **simulate_options)
        return cls(
            traj,
            truth,
            realtime=realtime,
            speed=speed,
            unlabeled=unlabeled,
            ghost_points=ghost_points,
            seed=int(simulate_options.get("seed", 0)),
        )

    def __iter__(self) -> Iterator[MarkerFrame]:
        if not self.unlabeled:
            yield from self._replay
            return
        rng = np.random.default_rng([self.seed, 1])
        counter = 1000
        for time_s, positions, _labels in self._replay:
            pts = positions[~np.isnan(positions[:, 0])]
            pts = pts[rng.permutation(pts.shape[0])]
            n_extra = int(rng.poisson(self.ghost_points)) if self.ghost_points > 0 else 0
            if n_extra and pts.shape[0]:
                lo = pts.min(axis=0) - 0.05
                hi = pts.max(axis=0) + 0.05
                extra = rng.uniform(lo, hi, size=(n_extra, 3))
                pts = np.vstack([pts, extra])[rng.permutation(pts.shape[0] + n_extra)]
            labels = tuple(f"Unlabeled {counter + i}" for i in range(pts.shape[0]))
            counter += pts.shape[0]
            yield MarkerFrame(time_s, pts, labels)

    def close(self) -> None:
        """Stop the replay; a running iteration ends at the next frame."""
        self._replay.close()

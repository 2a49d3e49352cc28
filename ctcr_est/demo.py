"""The demo: a simulated recording tracked end to end, with a rerun recording and figures.

:func:`run_demo` simulates a contact sliding along the default robot (the seed paper's 2-tube
nylon robot) recorded at ``rate_hz`` with marker noise and dropouts, estimates every frame with
the shipped DDCA network, tracks the profile with the Kalman filter (and smooths it offline),
refines every ``hybrid_every``-th frame with the hybrid mode, and writes ``demo.rrd`` plus PNG
figures into the output folder. It returns a :class:`DemoResult` (the CLI prints its table).
"""

from __future__ import annotations

import importlib.util
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .configuration import Configuration
from .errors import ConfigurationError, CtcrError
from .metrics import force_centroid, profile_error, resultant_force

__all__ = ["DemoResult", "run_demo"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoResult:
    """What the demo measured and wrote.

    Attributes
    ----------
    rows : list of dict
        Per estimate kind: ``kind``, ``frames``, ``profile_error`` (N/m, mean over frames),
        ``resultant_error`` (N), ``centroid_error`` (mm), ``latency_ms`` (median per frame),
        ``frames_per_s``.
    files : dict of str -> Path
        ``rrd`` and the figures.
    elapsed_s : float
        Wall time of the whole demo (s).
    info : dict
        Recording facts (frames, rate, dropped markers, gated frames...).
    """

    rows: list[dict[str, Any]]
    files: dict[str, Path]
    elapsed_s: float
    info: dict[str, Any] = field(default_factory=dict)

    def table(self) -> str:
        """The rows as a markdown table."""
        head = "| estimate | frames | profile error (N/m) | resultant error (mN) | centroid error (mm) | latency (ms/frame) | frames/s |"
        lines = [head, "|---|---:|---:|---:|---:|---:|---:|"]

        def num(value: float, spec: str) -> str:  # offline rows have no latency: "-"
            return format(value, spec) if np.isfinite(value) else "-"

        for r in self.rows:
            lines.append(
                f"| {r['kind']} | {r['frames']} | {r['profile_error']:.4f} | "
                f"{1e3 * r['resultant_error']:.2f} | {r['centroid_error']:.1f} | "
                f"{num(r['latency_ms'], '.3f')} | {num(r['frames_per_s'], '.0f')} |"
            )
        return "\n".join(lines)


def _errors(s: np.ndarray, est_world: np.ndarray, true_world: np.ndarray,
            est_body: np.ndarray, true_body: np.ndarray) -> tuple[float, float, float]:  # fmt: skip
    """Mean profile error (N/m), mean resultant error (N), mean centroid error (mm)."""
    pe = float(np.nanmean(profile_error(est_body, true_body)))
    F_e = resultant_force(s, est_world)
    F_t = resultant_force(s, true_world)
    fe = float(np.nanmean(np.linalg.norm(F_e - F_t, axis=-1)))
    ce_ = (
        float(np.nanmean(np.abs(force_centroid(s, est_world) - force_centroid(s, true_world))))
        * 1e3
    )
    return pe, fe, ce_


def run_demo(
    out: str | os.PathLike[str] = "demo_out",
    *,
    duration_s: float = 10.0,
    rate_hz: float = 120.0,
    hybrid_every: int = 12,
    marker_noise: float = 1e-4,
    dropout: float = 0.05,
    seed: int = 0,
    rerun: bool = True,
    figures: bool = True,
    progress: bool = False,
) -> DemoResult:
    """Run the demo and write its files into ``out``.

    Parameters
    ----------
    out : path
        Output folder (created).
    duration_s, rate_hz : float
        Length (s) and frame rate (Hz) of the simulated recording.
    hybrid_every : int
        Refine every k-th frame with the hybrid mode (DDCA prior + Ipopt).
    marker_noise : float
        Marker noise standard deviation (m).
    dropout : float
        Probability that a marker is missing in a frame.
    seed : int
    rerun, figures : bool
        Write ``demo.rrd`` / the PNG figures.
    progress : bool
        Progress bars on stderr.

    Returns
    -------
    DemoResult
    """
    if duration_s <= 0 or rate_hz <= 0:
        raise ConfigurationError(f"duration_s and rate_hz must be > 0, got {duration_s}, {rate_hz}")
    if not isinstance(hybrid_every, int) or hybrid_every < 1:
        raise ConfigurationError(f"hybrid_every must be an integer >= 1, got {hybrid_every!r}")
    from .estimator import Estimator
    from .mocap.simulate import simulate_recording
    from .robot import load_robot
    from .tracker import ForceTracker

    t_start = time.perf_counter()
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    robot = load_robot("paper_2tube")
    q = Configuration(alpha=(0.3, 0.9), beta=(0.0, 0.0))
    S = robot.length(q)
    s = np.linspace(0.0, S, 50)

    # ---- 1. a simulated recording of a sliding contact
    traj, truth = simulate_recording(
        robot, q, duration_s, rate_hz, marker_noise=marker_noise, dropout=dropout, seed=seed
    )
    T = len(traj)
    log.info("demo: simulated %d frames at %.0f Hz", T, rate_hz)

    # ---- 2. DDCA on every frame + Kalman tracking and RTS smoothing
    ddca = Estimator.pretrained("paper_2tube", mode="ddca")
    tracker = ForceTracker.from_estimator(ddca)
    t0 = time.perf_counter()
    tracked = tracker.run(traj, q, smooth=False, progress=progress)
    t_track = time.perf_counter() - t0
    smoothed = tracker.run(traj, q, smooth=True, progress=False)
    ref = _TrueShapes.solve(robot, q, truth, s)
    rows = _ddca_rows(s, ref, tracked, smoothed, t_track)

    # ---- 3. hybrid refinement of every k-th frame
    idx = np.arange(0, T, hybrid_every)
    hyb = _HybridFrames.estimate(ddca.with_mode("hybrid"), traj, q, idx)
    rows.append(hyb.row(s, ref, hybrid_every))

    files: dict[str, Path] = {}
    # ---- 4. rerun recording: the hybrid frames (10 Hz by default) with every profile kind
    if rerun:
        files["rrd"] = _write_recording(folder / "demo.rrd", robot, q, traj, ref, hyb, tracked)
    # ---- 5. figures
    if figures:
        files.update(_write_figures(folder, s, traj, ref, hyb, tracked, smoothed))
    info = {
        "frames": T,
        "rate_hz": rate_hz,
        "dropped_markers": int(np.isnan(traj.positions).any(axis=2).sum()),
        "ghost_markers": int(np.asarray(truth.ghost).sum()),
        "gated_frames": int(tracked.gated.sum()),
        "missing_frames": int(tracked.missing.sum()),
        "hybrid_fallbacks": hyb.fallbacks,
        "hybrid_frames": len(hyb.latency),
    }
    return DemoResult(rows=rows, files=files, elapsed_s=time.perf_counter() - t_start, info=info)


@dataclass(frozen=True)
class _TrueShapes:
    """The true shapes of a simulated recording, solved at its key frames: ``shapes`` by
    frame index, ``nearest (T,)`` the key frame nearest each frame, ``frames (T, 50, 3, 3)``
    the material frames on the profile grid, ``body (T, 50, 2)`` and ``world (T, 50, 3)`` the
    true profiles (N/m)."""

    shapes: dict[int, Any]
    nearest: np.ndarray
    frames: np.ndarray
    body: np.ndarray
    world: np.ndarray

    @classmethod
    def solve(cls, robot: Any, q: Configuration, truth: Any, s: np.ndarray) -> _TrueShapes:
        """World frames of the true shapes (at the simulation's key frames, nearest in time)."""
        from .forward import solve_shape

        T = len(truth)
        key_idx = np.unique(np.clip(np.searchsorted(truth.times, truth.key_times), 0, T - 1))
        frames_true = np.empty((T, 50, 3, 3))
        shapes: dict[int, Any] = {}
        for k in key_idx:
            shapes[int(k)] = solve_shape(robot, q, truth.loads_at(int(k)))
        keys = np.array(sorted(shapes))
        nearest = keys[np.clip(np.searchsorted(keys, np.arange(T)), 0, len(keys) - 1)]
        for k in keys:
            frames_true[nearest == k] = shapes[int(k)].frames(s)
        true_body = truth.f_body
        true_world = np.einsum("tkij,tkj->tki", frames_true[:, :, :, :2], true_body)
        return cls(shapes, nearest, frames_true, true_body, true_world)

    def to_world(self, body: np.ndarray) -> np.ndarray:
        """Body-frame profiles (T, 50, 2) as world vectors (T, 50, 3) on the true frames."""
        return np.einsum("tkij,tkj->tki", self.frames[:, :, :, :2], body)


def _ddca_rows(
    s: np.ndarray, ref: _TrueShapes, tracked: Any, smoothed: Any, t_track: float
) -> list[dict[str, Any]]:
    """The table rows of the DDCA per frame, its Kalman track and the RTS smoother."""
    T = len(ref.nearest)
    rows = []
    valid = ~np.isnan(tracked.raw).any(axis=(1, 2))
    lat = tracked.latency_s[valid]
    for kind, body, latency, fps in (
        (
            "DDCA per frame",
            tracked.raw,
            float(np.median(lat)) * 1e3,
            valid.sum() / float(lat.sum()),
        ),
        ("DDCA + Kalman", tracked.mean, float(np.median(lat)) * 1e3, T / t_track),
        ("DDCA + RTS smoother (offline)", smoothed.mean, float("nan"), float("nan")),
    ):
        sel = ~np.isnan(body).any(axis=(1, 2))
        pe, fe, ce_ = _errors(s, ref.to_world(body)[sel], ref.world[sel], body[sel],
                              ref.body[sel])  # fmt: skip
        rows.append(dict(kind=kind, frames=int(sel.sum()), profile_error=pe, resultant_error=fe,
                         centroid_error=ce_, latency_ms=latency, frames_per_s=fps))  # fmt: skip
    return rows


@dataclass(frozen=True)
class _HybridFrames:
    """The hybrid estimates of the frames ``idx``: profiles ``body (len(idx), 50, 2)`` and
    ``world (len(idx), 50, 3)`` N/m (NaN where a frame has none), ``latency`` (s) per
    estimate, the number of ``fallbacks`` (not converged) and the ``estimates`` by frame."""

    idx: np.ndarray
    body: np.ndarray
    world: np.ndarray
    latency: list[float]
    fallbacks: int
    estimates: dict[int, Any]

    @classmethod
    def estimate(cls, hybrid: Any, traj: Any, q: Configuration, idx: np.ndarray) -> _HybridFrames:
        """Refine the frames ``idx`` of ``traj`` with the ``hybrid`` estimator."""
        hyb_body = np.full((len(idx), 50, 2), np.nan)
        hyb_world = np.full((len(idx), 50, 3), np.nan)
        hyb_lat = []
        fallbacks = 0
        hybrid_est: dict[int, Any] = {}
        for j, i in enumerate(idx):
            y = traj.positions[i]
            try:
                r = hybrid.estimate(y, q)
            except CtcrError as err:
                log.info("demo: frame %d has no hybrid estimate: %s", i, err)
                continue
            hyb_lat.append(r.elapsed_s)
            fallbacks += int(not r.converged)
            hyb_body[j], hyb_world[j] = r.f_body, r.f_world
            hybrid_est[int(i)] = r
        return cls(idx, hyb_body, hyb_world, hyb_lat, fallbacks, hybrid_est)

    def row(self, s: np.ndarray, ref: _TrueShapes, hybrid_every: int) -> dict[str, Any]:
        """The table row of the hybrid estimates."""
        idx, hyb_lat = self.idx, self.latency
        sel = ~np.isnan(self.body).any(axis=(1, 2))
        pe, fe, ce_ = _errors(
            s, self.world[sel], ref.world[idx][sel], self.body[sel], ref.body[idx][sel]
        )
        med = float(np.median(hyb_lat)) * 1e3 if hyb_lat else float("nan")
        return dict(kind=f"hybrid (every {hybrid_every}th frame)", frames=int(sel.sum()),
                    profile_error=pe, resultant_error=fe, centroid_error=ce_, latency_ms=med,
                    frames_per_s=len(hyb_lat) / float(np.sum(hyb_lat)) if hyb_lat else float("nan"))  # fmt: skip


def _write_recording(
    path: Path,
    robot: Any,
    q: Configuration,
    traj: Any,
    ref: _TrueShapes,
    hyb: _HybridFrames,
    tracked: Any,
) -> Path:
    """``demo.rrd``: the hybrid frames with the robot, the markers and every profile kind."""
    from . import viz

    rec = viz.open_recording(path, application_id="ctcr-est-demo")
    for i in hyb.idx:
        k = int(ref.nearest[i])
        est = hyb.estimates.get(int(i))
        viz.log_frame(
            rec, int(i), float(traj.times[i]), robot, q, ref.shapes[k], traj.positions[i],
            estimate=est, tracked=tracked.mean[i], truth=ref.world[i],
        )  # fmt: skip
    viz.close_recording(rec)
    return path


def _write_figures(
    folder: Path,
    s: np.ndarray,
    traj: Any,
    ref: _TrueShapes,
    hyb: _HybridFrames,
    tracked: Any,
    smoothed: Any,
) -> dict[str, Path]:
    """``demo_profile.png`` (the middle hybrid frame) and ``demo_tracking.png`` (resultant and
    centroid over time); none without matplotlib (logged)."""
    files: dict[str, Path] = {}
    if importlib.util.find_spec("matplotlib") is None:  # figures imports it only when plotting
        log.warning("demo: figures skipped (matplotlib, the 'plot' extra, is not installed)")
        return files
    from . import figures as fig

    idx, hybrid_est, world = hyb.idx, hyb.estimates, ref.to_world
    mid = int(idx[len(idx) // 2])
    estimates = {"DDCA": tracked.raw[mid], "DDCA + Kalman": tracked.mean[mid]}
    bands = {"DDCA + Kalman": tracked.std[mid]}
    if mid in hybrid_est:
        estimates["hybrid"] = hybrid_est[mid].f_body
        if hybrid_est[mid].f_body_std is not None:
            bands["hybrid"] = hybrid_est[mid].f_body_std
    files["profile"] = fig.plot_profile_comparison(
        s, ref.body[mid], estimates, bands, path=folder / "demo_profile.png",
        title=f"Force profile at t = {traj.times[mid]:.2f} s",
    )  # fmt: skip

    def summary(world_prof: np.ndarray) -> np.ndarray:
        F = np.linalg.norm(resultant_force(s, world_prof), axis=-1)
        c = force_centroid(s, world_prof) * 1e3
        return np.column_stack([F, c])

    files["tracking"] = fig.plot_tracking(
        traj.times, summary(world(np.nan_to_num(tracked.raw))), summary(world(tracked.mean)),
        summary(world(smoothed.mean)), summary(ref.world), path=folder / "demo_tracking.png",
        ylabels=["resultant (N)", "centroid (mm)"], title="Sliding contact: DDCA, Kalman, RTS",
    )  # fmt: skip
    return files

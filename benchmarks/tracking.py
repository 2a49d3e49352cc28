"""Force tracking on a simulated sliding-contact recording: per-frame vs tracked vs smoothed error.

The issue's spec (#7): 60 s at 240 Hz, one contact (0.5 N/m, c = 1000) sliding from 0.2 S to
0.9 S and back, 0.1 mm marker noise, 5 % dropped markers, 0.1 % ghosts. Prints the mean profile
error (``ctcr_est.metrics.profile_error``, N/m) of the per-frame estimates, the Kalman-filtered
and the RTS-smoothed profiles with their ratios to the per-frame error, the throughput (frames/s)
of estimator + filter, and the memory at the start and the end. Figures, never pass/fail.

Run: ``python benchmarks/tracking.py [--duration 60] [--rate 240] [--estimator oracle]
[--turn 90]`` (``--turn``: the contact's direction turns from d1 towards d2 over the recording).
BLAS is limited to one thread (the goal is frames/s on one core).

Estimators: ``oracle`` (default) is a stand-in, *not* an estimator: the true profile of the frame
plus Gaussian noise of a stated covariance (``oracle+noise`` in the output). ``ddca``,
``hybrid``: ``ctcr_est.Estimator.pretrained("paper_2tube", mode=...)``, once it exists. Any object
with ``estimate(markers, q) -> ForceEstimate`` and ``measurement_covariance`` can be passed to
:func:`evaluate`.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

import ctcr_est as ce  # noqa: E402
from ctcr_est.metrics import profile_error  # noqa: E402
from ctcr_est.mocap import TrajectorySource  # noqa: E402
from ctcr_est.mocap.simulate import SimulationTruth, SlidingContact, simulate_recording  # noqa: E402
from ctcr_est.tracker import PROFILE_DIM, ForceTracker, TrackerOptions  # noqa: E402


def oracle_covariance(sigma: float, length: float, nugget: float) -> np.ndarray:
    """(100, 100): ``sigma^2 [(1 - nugget) exp(-(du / length)^2 / 2) + nugget delta] (x) I_2``.

    ``du`` is the distance of samples as a fraction of S; fx and fy are independent.
    """
    u = np.linspace(0.0, 1.0, PROFILE_DIM // 2)
    k = (1.0 - nugget) * np.exp(-0.5 * ((u[:, None] - u[None, :]) / length) ** 2)
    k += nugget * np.eye(u.size)
    return sigma**2 * np.kron(k, np.eye(2))


class OracleNoiseEstimator:
    """NOT an estimator: the true profile of the frame plus N(0, R) noise (seeded).

    With ``tau_s > 0`` the noise is an AR(1) process in time with correlation time ``tau_s``
    (stationary covariance still ``R``), a crude stand-in for a real estimator's error, which
    persists over frames with similar markers; ``tau_s = 0`` gives white noise.

    Frames are recognised by their marker bytes; a frame with fewer than ``min_markers`` present
    markers raises :class:`ctcr_est.MeasurementError`, as a real estimator would.
    """

    mode = "oracle+noise"

    def __init__(
        self,
        traj: ce.MarkerTrajectory,
        truth: SimulationTruth,
        R: np.ndarray,
        *,
        seed: int = 1,
        min_markers: int = 4,
        tau_s: float = 0.0,
        label: str = "",
    ) -> None:
        self.measurement_covariance = R
        self.label = label
        self.min_markers = min_markers
        self._truth = truth
        self._index = {traj.positions[i].tobytes(): i for i in range(len(traj))}
        L = np.linalg.cholesky(R + 1e-15 * np.eye(PROFILE_DIM))
        self._rng = np.random.default_rng(seed)
        self._L = L
        self._tau = tau_s
        self._last: tuple[float, np.ndarray] | None = None

    def estimate(self, markers: np.ndarray, q: ce.Configuration) -> ce.ForceEstimate:
        t0 = time.perf_counter()
        present = int((~np.isnan(markers[:, 0])).sum())
        if present < self.min_markers:
            raise ce.MeasurementError(f"only {present} markers present, need {self.min_markers}")
        i = self._index[markers.tobytes()]
        noise = self._L @ self._rng.standard_normal(PROFILE_DIM)
        t = float(self._truth.times[i])
        if self._tau > 0 and self._last is not None and t > self._last[0]:  # else: a new pass
            rho = np.exp(-(t - self._last[0]) / self._tau)
            noise = rho * self._last[1] + np.sqrt(1.0 - rho * rho) * noise
        self._last = (t, noise)
        noise = noise.reshape(-1, 2)
        f = self._truth.f_body[i] + noise
        return ce.ForceEstimate(
            s=self._truth.s[i],
            f_body=f,
            f_world=np.zeros((f.shape[0], 3)),  # not used by the tracker
            loads=None,
            mode=self.mode,
            converged=True,
            residual=0.0,
            elapsed_s=time.perf_counter() - t0,
            status="oracle",
        )


def make_estimator(name: str, traj: Any, truth: SimulationTruth, args: argparse.Namespace) -> Any:
    """The estimator named on the command line (the hook for the real ones)."""
    if name == "oracle":
        R = oracle_covariance(args.oracle_sigma, args.oracle_length, args.oracle_nugget)
        label = (
            f"oracle+noise: truth + N(0, R), R = {args.oracle_sigma} N/m per component, "
            f"SE correlation length {args.oracle_length} S, nugget {args.oracle_nugget}, "
            f"correlation time {args.oracle_tau} s"
        )
        return OracleNoiseEstimator(
            traj, truth, R, seed=args.seed + 1, tau_s=args.oracle_tau, label=label
        )
    if not hasattr(ce, "Estimator"):
        sys.exit(
            f"estimator {name!r}: ctcr_est.Estimator does not exist yet; use --estimator oracle"
        )
    return ce.Estimator.pretrained("paper_2tube", mode=name)  # type: ignore[attr-defined]


def evaluate(
    estimator: Any,
    traj: ce.MarkerTrajectory,
    truth: SimulationTruth,
    options: TrackerOptions,
    *,
    warmup_s: float = 1.0,
    process_noise: float | str | None = None,
) -> dict[str, Any]:
    """Track ``traj`` with ``estimator`` (filter + RTS) and compare with ``truth``.

    Returns the mean profile errors (N/m) of raw, tracked and smoothed profiles (frames after
    ``warmup_s``; raw over frames with an estimate), throughput (``run`` with smoothing) and the
    traced memory of a second, streaming pass (``step`` per frame, no history) after 10 % of the
    frames and at the end.
    """
    tracker = ForceTracker(estimator, options)
    q = truth.q
    t0 = time.perf_counter()
    out = tracker.run(traj, q, smooth=True, process_noise=process_noise)
    wall = time.perf_counter() - t0
    chosen = float(out.metadata["process_noise"])
    # streaming pass (no history): traced memory after 10 % of the frames and at the end
    stream = ForceTracker(estimator, dataclasses.replace(options, process_noise=chosen))
    n = len(traj)
    tenth = max(n // 10, 1)
    tracemalloc.start()
    t0 = time.perf_counter()
    with TrajectorySource(traj) as src:
        for i, frame in enumerate(src):
            stream.step(frame.time_s, frame.positions, q[i])
            if i + 1 == tenth:
                mem_start, _ = tracemalloc.get_traced_memory()
    mem_end, peak = tracemalloc.get_traced_memory()
    stream_wall = time.perf_counter() - t0
    tracemalloc.stop()
    keep = traj.times >= traj.times[0] + warmup_s
    has = keep & ~out.missing
    e_raw = profile_error(out.raw[has], truth.f_body[has])
    e_filt = profile_error(out.filtered_mean[keep], truth.f_body[keep])
    e_smooth = profile_error(out.mean[keep], truth.f_body[keep])
    meta = out.metadata
    return {
        "frames": n,
        "process_noise": chosen,
        "missing": int(out.missing.sum()),
        "gated": int(out.gated.sum()),
        "forced": int(meta["n_forced"]),
        "raw": float(e_raw.mean()),
        "tracked": float(e_filt.mean()),
        "smoothed": float(e_smooth.mean()),
        "raw_same_frames_tracked": float(
            profile_error(out.filtered_mean[has], truth.f_body[has]).mean()
        ),
        "estimator_fps": n / max(meta["estimator_s"], 1e-12),
        "filter_fps": n / max(meta["filter_s"], 1e-12),
        "est_plus_filter_fps": n / max(meta["estimator_s"] + meta["filter_s"], 1e-12),
        "wall_fps": n / wall,
        "smoother_s": meta.get("smoother_s", 0.0),
        "structure": meta["structure"],
        "stream_mem_start_kib": mem_start / 1024,
        "stream_mem_end_kib": mem_end / 1024,
        "stream_peak_kib": peak / 2**10,
        "stream_wall_fps_traced": n / stream_wall,
    }


def evaluate_live(
    estimator: Any, traj: ce.MarkerTrajectory, truth: SimulationTruth, options: TrackerOptions,
    *, warmup_s: float = 1.0,
) -> dict[str, Any]:  # fmt: skip
    """Track ``traj`` frame by frame as a live stream (``ForceTracker.step``) with the process
    noise adapted online (``options.adapt_process_noise``); the same figures as
    :func:`evaluate` (no smoother: a live stream has none)."""
    tracker = ForceTracker(
        estimator, dataclasses.replace(options, adapt_process_noise=True), keep_history=True
    )
    t0 = time.perf_counter()
    for i in range(len(traj)):
        tracker.step(float(traj.times[i]), traj.positions[i], truth.q[i])
    wall = time.perf_counter() - t0
    out = tracker.history()
    keep = traj.times >= traj.times[0] + warmup_s
    has = keep & ~out.missing
    e_raw = float(profile_error(out.raw[has], truth.f_body[has]).mean())
    e_filt = float(profile_error(out.mean[keep], truth.f_body[keep]).mean())
    meta = out.metadata
    n = len(traj)
    return {
        "process_noise": float(meta["process_noise"]), "structure": meta["structure"],
        "raw": e_raw, "tracked": e_filt, "smoothed": float("nan"),
        "gated": int(out.gated.sum()), "missing": int(out.missing.sum()),
        "est_plus_filter_fps": n / max(meta["estimator_s"] + meta["filter_s"], 1e-12),
        "filter_fps": n / max(meta["filter_s"], 1e-12), "wall_fps": n / wall,
        "stream_mem_start_kib": float("nan"), "stream_mem_end_kib": float("nan"),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="recording length (s)")
    parser.add_argument("--rate", type=float, default=240.0, help="frame rate (Hz)")
    parser.add_argument("--noise", type=float, default=1e-4, help="marker noise (m)")
    parser.add_argument("--dropout", type=float, default=0.05)
    parser.add_argument("--ghost-rate", type=float, default=0.001)
    parser.add_argument("--solve-every", type=float, default=0.05, help="key-frame spacing (s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--estimator", default="oracle", help="oracle | ddca | hybrid")
    parser.add_argument("--oracle-sigma", type=float, default=0.08, help="N/m")
    parser.add_argument("--oracle-length", type=float, default=0.1, help="fraction of S")
    parser.add_argument("--oracle-nugget", type=float, default=0.1)
    parser.add_argument(
        "--oracle-tau", type=float, default=0.0, help="noise correlation time (s), 0 = white"
    )
    parser.add_argument("--model", default="random_walk")
    parser.add_argument(
        "--process-noise", nargs="+", default=["0.01"],
        help="values ((N/m)^2/s), 'auto' (chosen from the recording: white innovations) or "
        "'adapt' (frame by frame as a live stream, adapted online from 0.01)",
    )  # fmt: skip
    parser.add_argument("--process-length", type=float, default=0.0)
    parser.add_argument(
        "--period", type=float, default=None,
        help="seconds of one there-and-back of the contact (default: the recording's length)",
    )  # fmt: skip
    parser.add_argument(
        "--turn", type=float, default=0.0,
        help="degrees by which the contact's direction turns from d1 towards d2 over the recording",
    )  # fmt: skip
    args = parser.parse_args()

    robot = ce.load_robot("paper_2tube")
    q = robot.default_configuration()
    rss_start = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    traj, truth = simulate_recording(
        robot,
        q,
        args.duration,
        args.rate,
        contact=SlidingContact(period_s=args.period, turn=float(np.radians(args.turn))),
        marker_noise=args.noise,
        dropout=args.dropout,
        ghost_rate=args.ghost_rate,
        solve_every=args.solve_every,
        seed=args.seed,
    )
    sim_s = time.perf_counter() - t0
    est = make_estimator(args.estimator, traj, truth, args)
    label = getattr(est, "label", "") or f"{type(est).__name__} mode={getattr(est, 'mode', '?')}"
    print(f"# tracking benchmark: {args.duration:g} s at {args.rate:g} Hz = {len(traj)} frames")
    print(f"# estimator: {label}")
    print(
        f"# recording: paper_2tube, sliding contact 0.5 N/m turning {args.turn:g} deg from d1 "
        f"towards d2, noise {args.noise * 1e3:g} mm, "
        f"dropout {args.dropout:g}, ghosts {args.ghost_rate:g}; {truth.meta['n_key_frames']} "
        f"forward solves in {sim_s:.1f} s"
    )
    print(
        f"# machine: {platform.processor() or platform.machine()}, python "
        f"{platform.python_version()}, BLAS threads {os.environ.get('OMP_NUM_THREADS')}"
    )
    print(f"# max RSS at start (after imports): {rss_start:.0f} MiB")
    print(
        "| model | q | structure | raw (N/m) | tracked | smoothed | tracked/raw | smoothed/raw "
        "| gated | missing | est+KF frames/s | KF frames/s | run() frames/s | stream KiB 10 % -> end |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for qn in args.process_noise:
        auto, adapt = qn == "auto", qn == "adapt"
        opts = TrackerOptions(
            model=args.model, process_noise=0.01 if auto or adapt else float(qn),
            process_length=args.process_length,
        )  # fmt: skip
        if adapt:
            r = evaluate_live(est, traj, truth, opts)
            label = f"adapt (live) -> {r['process_noise']:.3g}"
        else:
            r = evaluate(est, traj, truth, opts, process_noise="auto" if auto else None)
            label = f"auto -> {r['process_noise']:.3g}" if auto else f"{float(qn):g}"
        print(
            f"| {args.model} | {label} | {r['structure']} | {r['raw']:.4f} | {r['tracked']:.4f} | "
            f"{r['smoothed']:.4f} | {r['tracked'] / r['raw']:.2f} | {r['smoothed'] / r['raw']:.2f} "
            f"| {r['gated']} | {r['missing']} | {r['est_plus_filter_fps']:.0f} | "
            f"{r['filter_fps']:.0f} | {r['wall_fps']:.0f} | {r['stream_mem_start_kib']:.0f} -> "
            f"{r['stream_mem_end_kib']:.0f} |"
        )
    rss_end = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"# max RSS at end: {rss_end:.0f} MiB (goals: tracked/raw <= 0.6, smoothed/raw <= 0.4)")


if __name__ == "__main__":
    main()

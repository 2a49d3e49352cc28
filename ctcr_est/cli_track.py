"""``ctcr-est track`` and ``ctcr-est demo``: thin shells over the tracker and the demo."""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .cli_common import add_estimator_options, format_table, parse_floats
from .errors import ConfigurationError, MeasurementError

__all__ = ["add_bench", "add_demo", "add_track"]


# ---------------------------------------------------------------------------- track
def add_track(sub: Any) -> None:
    """Register ``ctcr-est track``. It only declares the options (hence its length)."""
    p = sub.add_parser(
        "track",
        help="track the force profile over a marker recording (Kalman filter)",
        description="Estimate every frame of a recording (Motive CSV, C3D or .npz; markers in the "
        "robot base frame, in backbone order) and track the profile with a Kalman filter; "
        "optionally smooth offline (RTS) and write a rerun recording.",
    )
    p.add_argument("recording", nargs="?", help="marker recording: .csv (Motive), .c3d or .npz")
    live = p.add_argument_group("live NatNet stream (instead of a recording)")
    live.add_argument("--natnet", metavar="HOST[:PORT]", help="Motive host (command port 1510)")
    live.add_argument("--local", default="127.0.0.1", help="this machine's interface address")
    live.add_argument(
        "--multicast", default="239.255.42.99", help="multicast group, or 'none' for unicast"
    )
    live.add_argument("--data-port", type=int, default=1511, help="NatNet data port")
    live.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    live.add_argument("--duration", type=float, default=None, help="stop after this many s")
    live.add_argument(
        "--stream-timeout", type=float, default=5.0, help="longest wait for a frame (s)"
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", help="a trained checkpoint (.safetensors)")
    src.add_argument(
        "--pretrained", default="paper_2tube", help="shipped model (default paper_2tube)"
    )
    p.add_argument("--mode", default="ddca", choices=["ddca", "hybrid"], help="per-frame estimator")
    add_estimator_options(p)  # --marker-offset, --marker-gate, --band-width-std, --compile
    p.add_argument("--alpha", help="tube rotations A1,A2,... (rad), constant over the recording")
    p.add_argument(
        "--beta", help="tube translations B1,B2,... (m, <= 0), constant over the recording"
    )
    p.add_argument(
        "--q-log",
        metavar="Q.csv",
        help="actuator log 'time, alpha_1..alpha_m, beta_1..beta_m' (s, rad, m), interpolated at "
        "the frame times (instead of --alpha/--beta)",
    )
    p.add_argument(
        "--register",
        metavar="model|FILE.toml",
        help="markers not in the robot base frame: 'model' fits the first frames rigidly to the "
        "unloaded robot at q (robust to an outlier marker; the first frames should be unloaded), "
        "FILE.toml is a fixed transform (rotation/quaternion, translation, units)",
    )
    p.add_argument(
        "--workers", type=int, default=1,
        help="estimate the frames on this many processes (or Dask workers with --scheduler)",
    )  # fmt: skip
    p.add_argument(
        "--scheduler", default=None,
        help="Dask scheduler address, or 'local' for a local cluster of --workers processes",
    )  # fmt: skip
    p.add_argument(
        "--frames-dir", default=None,
        help="where parallel per-frame estimates are kept, so a rerun resumes (default: next "
        "to --out, OUT.frames/)",
    )  # fmt: skip
    p.add_argument(
        "--gate", type=float, default=0.01,
        help="assignment gate (m) when the take's columns are not the backbone markers (default "
        "10 mm)",
    )  # fmt: skip
    p.add_argument(
        "--labels",
        help="the backbone markers' column labels, base to tip (default: the labeled columns "
        "when there are as many as the model's markers, else every column assigned to the "
        "backbone by the model's predicted markers)",
    )
    p.add_argument(
        "--smooth", action="store_true", help="offline RTS smoothing of the whole recording"
    )
    p.add_argument(
        "--process-noise",
        default=None,
        help="(N/m)^2/s (random walk), fixed; or 'auto' (the default): chosen so that the "
        "filter's innovations are white, from the whole recording, or adapted frame by frame on "
        "a live stream (from 0.01)",
    )
    p.add_argument("--rerun", metavar="OUT.rrd", help="write a rerun recording")
    p.add_argument(
        "--plot", metavar="OUT.png", help="write a figure of the resultant and centroid over time"
    )
    p.add_argument("--spawn", action="store_true", help="also open the rerun viewer")
    p.add_argument("--out", default="tracked.npz", help="output .npz (default tracked.npz)")
    p.set_defaults(func=run_track, outputs=_track_outputs, interrupted=_track_interrupted)


def _frames_folder(args: argparse.Namespace) -> str | None:
    """Where parallel per-frame estimates are kept (None: the frames are estimated serially)."""
    if args.natnet is not None or (args.workers == 1 and not args.scheduler):
        return None
    return args.frames_dir or str(Path(args.out).with_suffix(".frames"))


def _track_outputs(args: argparse.Namespace) -> list[tuple[str, str | None, str]]:
    return [
        ("--out", args.out, "file"),
        ("--rerun", args.rerun, "file"),
        ("--plot", args.plot, "figure"),
        ("--frames-dir", _frames_folder(args), "folder"),
    ]


def _track_interrupted(args: argparse.Namespace) -> str:
    """What an interrupted ``track`` kept: the finished chunks of per-frame estimates of a
    parallel run (``--workers`` > 1 or ``--scheduler``)."""
    folder = _frames_folder(args)
    if args.natnet is not None:
        return "nothing was tracked yet"
    if folder is None:
        return (
            "nothing was written (with --workers 2 or more the per-frame estimates are kept in "
            "--frames-dir and a rerun resumes); run the command again to start over"
        )
    n = len(list(Path(folder).glob("chunk_*.npz"))) if Path(folder).is_dir() else 0
    return (
        f"{n} finished chunk{'' if n == 1 else 's'} of per-frame estimates kept in {folder}; run "
        "the same command again to resume"
    )


def _configuration(args: argparse.Namespace, m: int) -> Any:
    """``--alpha`` / ``--beta`` as a Configuration of ``m`` tubes (defaults 0); a count that is
    not ``m`` is named for the option that has it."""
    import ctcr_est as ce

    values = {}
    for name in ("alpha", "beta"):
        text = getattr(args, name)
        vals = parse_floats(text, f"--{name}") if text else (0.0,) * m
        if len(vals) != m:
            raise ConfigurationError(
                f"--{name}: expected {m} comma-separated values (the robot has {m} tubes), got "
                f"{len(vals)} ({text!r})"
            )
        values[name] = vals
    return ce.Configuration(alpha=values["alpha"], beta=values["beta"])


def _backbone(traj: Any, args: argparse.Namespace, K: int | None) -> tuple[Any, str]:
    """The backbone markers of ``traj`` (``--labels``, or the labeled columns when the
    recording has extra unlabeled ones) and a line saying which were used."""
    if args.labels:
        labels = [v.strip() for v in args.labels.split(",") if v.strip()]
        return traj.select(labels), f"{len(labels)} given by --labels"
    n = traj.positions.shape[1]
    if K is None or n == K:
        return traj, f"all {n} columns"
    labeled = [lab for lab in traj.labels if not lab.lower().startswith("unlabeled")]
    if len(labeled) == K:
        return traj.select(labeled), f"the {K} labeled columns ({n - K} unlabeled ignored)"
    return traj, f"all {n} columns"  # the tracker names the mismatch


def _assign(traj: Any, K: int, est: Any, q0: Any, gate: float) -> tuple[Any, str]:
    """Every column of a take assigned to the K backbone slots frame by frame, seeded by the
    unloaded robot's markers at q and gated (points farther than ``gate`` from every slot's
    prediction are ghosts)."""
    import ctcr_est as ce

    S = est.robot.length(q0)
    s_slots = S * np.arange(1, K + 1) / K
    model = ce.solve_shape(est.robot, q0).position(s_slots)
    n = traj.positions.shape[1]
    out = ce.mocap.assign_trajectory(traj, K, gate, initial=model, s_slots=s_slots)
    info = out.source.get("assignment", {})
    return out, (
        f"{K} slots assigned from {n} columns (seeded by the model, gate {1e3 * gate:g} mm): "
        f"{info.get('assigned', '?')} assigned, {info.get('ghosts', '?')} ghosts rejected, "
        f"{info.get('dropped', '?')} empty"
    )


def _register(traj: Any, how: str, est: Any, q0: Any) -> tuple[Any, str]:
    """``--register``: the trajectory in the robot base frame and a line saying how."""
    import ctcr_est as ce

    if how == "model":
        transform, text = _register_to_model(traj, est.robot, q0)
        return transform.apply(traj), text
    transform = ce.RigidTransform.from_toml(how)
    return transform.apply(traj), f"fixed transform from {how}"


def _register_to_model(traj: Any, robot: Any, q0: Any) -> tuple[Any, str]:
    """``--register model``: the rigid transform fitting the first frames of ``traj`` to the
    unloaded robot's markers at ``q0`` (K evenly spaced on (0, S]) and a line with its RMS."""
    import ctcr_est as ce

    K = traj.positions.shape[1]
    S = robot.length(q0)
    model = ce.solve_shape(robot, q0).position(S * np.arange(1, K + 1) / K)
    reg = ce.mocap.register_to_shape(traj, model, frames=REGISTER_FRAMES)
    left = [lab for lab, r in zip(reg.labels, reg.residuals) if not np.isfinite(r)]
    note = f"; left out {', '.join(left)}" if left else ""
    return reg.transform, (
        f"fit of the first {min(len(traj), REGISTER_FRAMES)} frames to the unloaded robot: RMS "
        f"{1e3 * reg.rms:.3f} mm over {int(np.isfinite(reg.residuals).sum())} markers{note}"
    )


def _tracked_shape(robot: Any, tracked: Any, i: int, previous: Any) -> Any:
    """The robot's shape under frame ``i``'s tracked profile (a Gaussian mixture fitted to it,
    one forward solve warm from ``previous``); the previous shape when that solve fails."""
    import ctcr_est as ce
    from ctcr_est.estimator import fit_mixture

    q = ce.Configuration.from_vector(tracked.q[i])  # ForceTracker.run records q
    S = robot.length(q)
    s = np.linspace(0.0, S, tracked.mean.shape[1])
    try:
        loads = fit_mixture(s, tracked.mean[i], S=S)
        return ce.solve_shape(robot, q, loads, warm=previous)
    except ce.CtcrError:
        return previous if previous is not None else ce.solve_shape(robot, q)


def _plot(path: str, tracked: Any, est: Any) -> Any:
    """``--plot``: |F| (N) and centroid (mm) of the per-frame estimates and the tracked profile."""
    import ctcr_est as ce
    from ctcr_est.metrics import force_centroid, resultant_force

    from .figures import plot_tracking

    if tracked.f_world is None or tracked.q is None:
        raise ConfigurationError("--plot needs the tracked profile in the base frame")
    raw_world = np.full(tracked.f_world.shape, np.nan)
    frames: dict[bytes, Any] = {}
    for i in np.flatnonzero(~np.isnan(tracked.raw[:, 0, 0])):
        key = tracked.q[i].tobytes()
        if key not in frames:
            frames[key] = est.profile_frames(ce.Configuration.from_vector(tracked.q[i]))[1]
        raw_world[i] = np.einsum("kij,kj->ki", frames[key][:, :, :2], tracked.raw[i])

    def panels(f_world: np.ndarray) -> np.ndarray:
        F = np.linalg.norm(resultant_force(tracked.s, f_world), axis=1)
        return np.column_stack([F, 1e3 * np.asarray(force_centroid(tracked.s, f_world))])

    tracked_panels = panels(tracked.f_world)
    return plot_tracking(
        tracked.times, panels(raw_world), None if tracked.smoothed else tracked_panels,
        tracked_panels if tracked.smoothed else None, None, path=path,
    )  # fmt: skip


@dataclass(frozen=True)
class _LiveSetup:
    """What a live run tracks with: the robot at ``q``, the optional fixed registration, the
    backbone selection (``K`` markers of the model, ``--labels``) and the tracker."""

    robot: Any
    q: Any  # the constant configuration (None with a q log)
    transform: Any
    K: int | None
    wanted: list[str] | None
    tracker: Any
    q_log: Any = None  # ce.mocap.FollowedQLog for --q-log
    register_model: bool = False  # --register model: buffer REGISTER_FRAMES frames first


REGISTER_FRAMES = 30
"""Leading frames that ``--register model`` fits (a live stream buffers them first)."""

FIRST_FRAMES = 30
"""A live stream whose first this many tracked frames all gave no estimate is stopped with their
reasons (markers in mm, another marker layout, a wrong configuration...)."""


@dataclass(frozen=True)
class _LiveRun:
    """A finished live stream: per-frame latency and arrival times (s), why it stopped, how
    it was registered (``--register model``), frames without a configuration (``--q-log``
    behind the stream)."""

    latency: list[float]
    arrivals: list[float]
    stopped: str
    registered: str | None = None
    no_q: int = 0
    reasons: Counter[str] = field(default_factory=Counter)


def _run_live(args: argparse.Namespace) -> int:
    """``ctcr-est track --natnet``: track a live stream until ``--frames``, ``--duration``,
    the end of the stream or Ctrl-C, then save what was tracked."""
    import ctcr_est as ce

    from . import viz

    host, command_port = _live_address(args)
    live = _live_setup(args)
    rec = viz.open_recording(args.rerun, spawn=args.spawn) if (args.rerun or args.spawn) else None
    source = ce.mocap.NatNetSource(
        host, args.local, multicast_address=None if args.multicast == "none" else args.multicast,
        command_port=command_port, data_port=args.data_port, timeout_s=args.stream_timeout,
    )  # fmt: skip
    run = _live_stream(args, source, live, rec)
    if not run.arrivals:
        raise ce.MeasurementError("the stream delivered no frame")
    tracked = live.tracker.history()
    error = live.tracker.missing_error(len(tracked), int(tracked.missing.sum()), run.reasons)
    if error is not None:
        raise error
    if len(tracked) == 0:
        raise ce.MeasurementError(
            f"none of the {len(run.arrivals)} frames had a configuration: the q log "
            f"{args.q_log!r} does not cover the stream's times (its times must be the frames' "
            "clock)"
        )
    written = tracked.save(args.out)
    print(format_table(_live_rows(args, host, command_port, run, tracked, written, live.robot)))
    return 0


def _live_address(args: argparse.Namespace) -> tuple[str, int]:
    """``--natnet HOST[:PORT]`` as (host, command port; default 1510)."""
    host, _, port = args.natnet.partition(":")
    try:
        command_port = int(port) if port else 1510
    except ValueError as err:
        raise ConfigurationError(f"--natnet: bad port in {args.natnet!r}") from err
    return host, command_port


def _live_setup(args: argparse.Namespace) -> _LiveSetup:
    """The estimator's robot at the checked ``--alpha``/``--beta`` (or the followed
    ``--q-log``), ``--register``, the backbone selection and a tracker keeping its history."""
    import ctcr_est as ce

    est = _estimator(args)
    robot = est.robot
    q_log, q = None, None
    if args.q_log:
        if args.alpha or args.beta:
            raise ConfigurationError("give either --q-log or --alpha/--beta, not both")
        q_log = ce.mocap.FollowedQLog(args.q_log, robot.n_tubes)
    else:
        q = _configuration(args, robot.n_tubes)
        robot.check_configuration(q)
    model = args.register == "model"
    transform = ce.RigidTransform.from_toml(args.register) if args.register and not model else None
    K = est.model.n_markers if est.model is not None else None
    wanted = [v.strip() for v in args.labels.split(",") if v.strip()] if args.labels else None
    tracker = ce.ForceTracker.from_estimator(
        est, keep_history=True,
        **_live_noise(args.process_noise),
    )  # fmt: skip
    return _LiveSetup(robot, q, transform, K, wanted, tracker, q_log, model)


def _live_stream(args: argparse.Namespace, source: Any, live: _LiveSetup, rec: Any) -> _LiveRun:
    """Track the frames of ``source`` (logged to ``rec`` when given, closed at the end) until
    ``--frames``, ``--duration``, the end of the stream, Ctrl-C or a stream timeout after the
    first frame. With ``--register model`` the first :data:`REGISTER_FRAMES` frames are
    buffered, registered and then tracked (their latency, which includes the wait, is not
    counted); with ``--q-log`` each frame takes the log's configuration at its time."""
    import ctcr_est as ce

    state = _LiveState(live, rec)
    stopped = "end of stream"
    t_start = time.perf_counter()
    try:
        with source:
            for i, frame in enumerate(source):
                received = time.perf_counter()
                state.arrivals.append(received)
                state.frame(i, frame, received)
                if args.frames is not None and i + 1 >= args.frames:
                    stopped = f"{args.frames} frames"
                    break
                if args.duration is not None and received - t_start >= args.duration:
                    stopped = f"{args.duration:g} s"
                    break
    except KeyboardInterrupt:
        from .cli import acknowledge_interrupt

        acknowledge_interrupt()  # taken: save what was tracked
        stopped = "Ctrl-C"
    except ce.mocap.StreamTimeoutError as err:
        if not state.arrivals:
            raise
        stopped = f"stream stopped ({err})"
    except ce.DataFileError as err:  # a row the q log's writer appended is malformed
        if live.q_log is None or not state.latency:
            raise
        stopped = f"q log unreadable ({err})"
    finally:
        try:
            state.flush()  # a stream shorter than the registration buffer
        finally:
            if rec is not None:
                from . import viz

                viz.close_recording(rec)
    return _LiveRun(state.latency, state.arrivals, stopped, state.registered, state.no_q,
                    state.reasons)  # fmt: skip


class _LiveState:
    """The per-frame work of a live run: backbone columns, configuration, registration,
    tracking and the rerun log."""

    def __init__(self, live: _LiveSetup, rec: Any) -> None:
        self.live, self.rec = live, rec
        self.transform = live.transform
        self.latency: list[float] = []
        self.arrivals: list[float] = []
        self.columns: tuple[tuple[str, ...], list[int]] | None = None
        self.pending: list[tuple[int, float, np.ndarray, Any]] = []
        self.labels: list[str] = []
        self.registered: str | None = None
        self.no_q = 0
        self.shape: Any = None
        self.reasons: Counter[str] = Counter()  # why frames gave no estimate

    def frame(self, i: int, frame: Any, received: float) -> None:
        """One received frame: tracked at once, or buffered for the registration."""
        live = self.live
        if self.columns is None or self.columns[0] != frame.labels:
            self.columns = (frame.labels, _live_columns(frame.labels, live.wanted, live.K))
            self.labels = [frame.labels[k] for k in self.columns[1]]
            n = len(self.labels)
            if live.register_model and live.K is not None and n != live.K:
                raise ConfigurationError(
                    f"the stream has {n} backbone columns, not the model's {live.K} markers: "
                    "--register model fits the model's markers (give --labels with them), or "
                    "register with a fixed --register FILE.toml"
                )
        q = live.q if live.q_log is None else live.q_log.configuration(frame.time_s)
        if q is None:
            self.no_q += 1  # the q log is behind the stream (or starts later)
            return
        pts = frame.positions[self.columns[1]]
        if live.register_model and self.transform is None:
            self.pending.append((i, frame.time_s, pts, q))
            if len(self.pending) >= REGISTER_FRAMES:
                self.flush()
            return
        self._track(i, frame.time_s, pts, q)
        self.latency.append(time.perf_counter() - received)

    def flush(self) -> None:
        """Register to the buffered frames (``--register model``), then track them."""
        if not self.pending:
            return
        import ctcr_est as ce

        pending, self.pending = self.pending, []
        head = ce.MarkerTrajectory(
            np.array([p[1] for p in pending]), np.stack([p[2] for p in pending]), self.labels
        )
        self.transform, self.registered = _register_to_model(head, self.live.robot, pending[0][3])
        for i, t, pts, q in pending:
            self._track(i, t, pts, q)

    def _track(self, i: int, time_s: float, pts: np.ndarray, q: Any) -> None:
        if self.transform is not None:
            pts = self.transform.apply(pts)
        tracker = self.live.tracker
        step = tracker.step(time_s, pts, q)
        if step.flags.missing:
            self.reasons[step.flags.reason[:160]] += 1
        counts = tracker.counts
        if counts["frames"] == FIRST_FRAMES and counts["missing"] == FIRST_FRAMES:
            from .tracker.force_tracker import top_reasons

            raise MeasurementError(
                f"none of the first {FIRST_FRAMES} frames of the stream gave an estimate "
                f"(stopped): {top_reasons(self.reasons)}"
            )
        if self.rec is not None:
            import ctcr_est as ce

            from . import viz

            if self.shape is None:
                self.shape = ce.solve_shape(self.live.robot, q)  # unloaded, at the first q
            viz.log_frame(self.rec, i, time_s, self.live.robot, q, self.shape, pts,
                          tracked=step.mean)  # fmt: skip


def _live_rows(
    args: argparse.Namespace,
    host: str,
    command_port: int,
    run: _LiveRun,
    tracked: Any,
    written: Any,
    robot: Any,
) -> list[tuple[str, str]]:
    """Console summary of a live run: the stream, frames, latency and rate, what was written."""
    lat = np.asarray(run.latency)
    span = run.arrivals[-1] - run.arrivals[0]
    rate = (len(run.arrivals) - 1) / span if span > 0 else float("nan")
    return [
        ("stream", f"NatNet {host}:{command_port} ({len(run.arrivals)} frames, stopped: {run.stopped})"),
        ("estimator", f"{args.mode} ({robot.name})"),
        ("frames", f"{len(tracked)}, missing {int(tracked.missing.sum())}, "
                   f"gated {int(tracked.gated.sum())}"),
        ("latency (ms)", f"median {1e3 * np.median(lat):.2f}, p95 {1e3 * np.percentile(lat, 95):.2f}"
                         " (packet received -> tracked estimate)" if lat.size else
                         "none measured (every frame was buffered for the registration)"),
        ("frames/s", f"{rate:.0f} received and tracked (first to last frame)"),
        ("process noise", f"{tracked.metadata['process_noise']:.3g} (N/m)^2/s"
                          + (" (adapted online)" if args.process_noise in (None, "auto") else "")),
        *([("registration", f"{run.registered} ({REGISTER_FRAMES} frames buffered, tracked "
                             "after it, not in the latency)")] if run.registered else []),
        *([("configuration", f"{args.q_log} followed"
                              + (f"; {run.no_q} frames without one (log behind the stream), "
                                 "not tracked" if run.no_q else ""))] if args.q_log else []),
        ("written", str(written) + (f", {args.rerun}" if args.rerun else "")),
    ]  # fmt: skip


def _live_noise(text: str | None) -> dict[str, Any]:
    """``--process-noise`` for a live stream: ``auto`` (the default) adapts it frame by frame
    from the options' value; a number keeps it fixed."""
    if text is None or text == "auto":
        return {"adapt_process_noise": True}
    return {"process_noise": parse_floats(text, "--process-noise")[0]}


def _live_columns(labels: tuple[str, ...], wanted: list[str] | None, K: int | None) -> list[int]:
    """Indices of the backbone markers in a live frame: ``--labels`` in order, else the labeled
    ones when they are K, else all."""
    if wanted is not None:
        index = {lab: k for k, lab in enumerate(labels)}
        missing = [w for w in wanted if w not in index]
        if missing:
            raise ConfigurationError(f"--labels {missing} not in the stream; it has {list(labels)}")
        return [index[w] for w in wanted]
    labeled = [k for k, lab in enumerate(labels) if not lab.lower().startswith("unlabeled")]
    if K is not None and len(labels) != K and len(labeled) == K:
        return labeled
    return list(range(len(labels)))


def _estimator(args: argparse.Namespace) -> Any:
    import ctcr_est as ce

    opts = ce.EstimatorOptions(marker_offset=args.marker_offset, marker_gate=args.marker_gate,
                               band_width_std=args.band_width_std)  # fmt: skip
    if args.checkpoint:
        return ce.Estimator.load(args.checkpoint, mode=args.mode, options=opts)
    return ce.Estimator.pretrained(args.pretrained, mode=args.mode, options=opts)


def _force_rows(tracked: Any) -> list[tuple[str, str]]:
    """Console summary of the tracked force: mean and peak resultant, where and when."""
    F = tracked.resultant
    if F is None:
        return []
    mag = np.linalg.norm(F, axis=1)
    k = int(np.argmax(mag))
    where = tracked.centroid[k]
    at = f"{1e3 * where:.1f} mm along the robot" if np.isfinite(where) else "no force"
    return [
        ("mean |F| (N)", f"{float(mag.mean()):.4f}"),
        ("peak |F| (N)", f"{mag[k]:.4f} at t = {tracked.times[k]:.3f} s, centroid {at}"),
    ]


@dataclass(frozen=True)
class _TrackInput:
    """A recording ready to track: the backbone markers in the robot base frame, the
    estimator, the configurations (``q`` constant or one per frame, ``q0`` the first) and the
    summary lines of how they were chosen."""

    traj: Any
    est: Any
    q: Any
    q0: Any
    used: str  # which markers are the backbone
    q_text: str  # where the configuration came from
    registered: str | None  # how the markers were registered (None: not registered)


def run_track(args: argparse.Namespace) -> int:
    """Run ``ctcr-est track``."""
    import ctcr_est as ce

    _check_track_arguments(args)
    if args.natnet is not None:
        return _run_live(args)
    inp = _track_input(args)
    traj, q = inp.traj, inp.q
    from .tracker.force_tracker import check_recording

    # marker count, units, frame and q before the tracker is built (its filter's imports take
    # half a second): markers in mm are a one-line error well within 2 s
    check_recording(inp.est, traj, q)
    opts: dict[str, Any] = {}
    auto = args.process_noise in (None, "auto")
    if not auto:
        opts["process_noise"] = parse_floats(args.process_noise, "--process-noise")[0]
    tracker = ce.ForceTracker.from_estimator(inp.est, **opts)
    t0 = time.perf_counter()
    estimates = _parallel_estimates(args, traj, q)
    tracked = tracker.run(traj, q, smooth=args.smooth, progress=args.progress,
                          process_noise="auto" if auto else None, estimates=estimates)  # fmt: skip
    wall = time.perf_counter() - t0
    written = tracked.save(args.out)
    rrd = _write_rerun(args, inp, tracked) if args.rerun or args.spawn else None
    plotted = _plot(args.plot, tracked, inp.est) if args.plot else None
    print(format_table(_track_rows(args, inp, tracked, wall, (written, rrd, plotted))))
    return 0


def _check_track_arguments(args: argparse.Namespace) -> None:
    """One source (a recording or ``--natnet``), ``--workers`` >= 1, ``--gate`` > 0."""
    if (args.recording is None) == (args.natnet is None):
        raise ConfigurationError("give a recording file or --natnet HOST[:PORT] (one of them)")
    if not isinstance(args.workers, int) or args.workers < 1:
        raise ConfigurationError(f"--workers must be >= 1, got {args.workers!r}")
    if not (np.isfinite(args.gate) and args.gate > 0):
        raise ConfigurationError(f"--gate must be a distance > 0 (m), got {args.gate!r}")


def _track_input(args: argparse.Namespace) -> _TrackInput:
    """Read the recording and the estimator, pick the backbone markers and the configurations,
    register (``--register``) and assign the markers of an unordered take to the backbone."""
    import ctcr_est as ce

    traj = ce.read_markers(args.recording)
    est = _estimator(args)
    robot = est.robot
    traj, used = _backbone(traj, args, est.model.n_markers if est.model is not None else None)
    if args.q_log:
        if args.alpha or args.beta:
            raise ConfigurationError("give either --q-log or --alpha/--beta, not both")
        log = ce.mocap.read_q_log(args.q_log, robot.n_tubes)
        q: Any = log.at(traj.times)
        q0 = ce.Configuration.from_vector(q[0])
        q_text = f"{args.q_log} ({len(log.times)} rows, interpolated at {len(traj)} frames)"
    else:
        q = q0 = _configuration(args, robot.n_tubes)
        q_text = f"alpha {list(q0.alpha)}, beta {list(q0.beta)} (constant)"
    robot.check_configuration(q0)
    registered = None
    K = est.model.n_markers if est.model is not None else None
    unordered = K is not None and traj.positions.shape[1] != K and not args.labels
    if args.register:
        if unordered and args.register == "model":
            raise ConfigurationError(
                f"the take has {traj.positions.shape[1]} columns, not the model's {K} backbone "
                "markers: --register model needs them first (give --labels), or register with a "
                "fixed --register FILE.toml and let the markers be assigned"
            )
        traj, registered = _register(traj, args.register, est, q0)
    if unordered and K is not None:
        traj, used = _assign(traj, K, est, q0, args.gate)
    return _TrackInput(traj, est, q, q0, used, q_text, registered)


def _parallel_estimates(args: argparse.Namespace, traj: Any, q: Any) -> Any:
    """The per-frame estimates of a parallel run (``--workers`` > 1 or ``--scheduler``), kept
    in the frames folder; None for a serial run (the tracker estimates the frames itself). The
    take was checked (``check_recording``) before."""
    import ctcr_est as ce

    if not (args.workers > 1 or args.scheduler):
        return None
    from .frames import EstimatorSpec, estimate_frames

    spec = EstimatorSpec(
        args.checkpoint,
        args.pretrained,
        args.mode,
        marker_offset=args.marker_offset,
        marker_gate=args.marker_gate,
        band_width_std=args.band_width_std,
    )
    q_rows = (
        np.asarray(q)
        if not isinstance(q, ce.Configuration)
        else np.tile(q.as_vector(), (len(traj), 1))
    )
    folder = args.frames_dir or str(Path(args.out).with_suffix(".frames"))
    return estimate_frames(spec, traj.positions, q_rows, workers=args.workers,
                           scheduler=args.scheduler, folder=folder,
                           progress=args.progress)  # fmt: skip


def _write_rerun(args: argparse.Namespace, inp: _TrackInput, tracked: Any) -> str | None:
    """``--rerun`` / ``--spawn``: log every tracked frame (the drawn shape at about 10 Hz);
    returns the ``.rrd`` path (None when only spawned)."""
    import ctcr_est as ce

    from . import viz

    robot, traj = inp.est.robot, inp.traj
    rec = viz.open_recording(args.rerun, spawn=args.spawn)
    every = max(1, int(round(traj.frame_rate / 10.0)))  # the drawn shape at about 10 Hz
    shape = None
    for i in range(len(tracked)):
        if shape is None or i % every == 0:
            shape = _tracked_shape(robot, tracked, i, shape)
        q = ce.Configuration.from_vector(tracked.q[i]) if tracked.q is not None else inp.q0
        raw = tracked.raw[i]
        viz.log_frame(
            rec, i, float(tracked.times[i]), robot, q, shape, traj.positions[i],
            estimate=None if np.isnan(raw).any() else raw, tracked=tracked.mean[i],
        )  # fmt: skip
    viz.close_recording(rec)
    return args.rerun


def _track_rows(
    args: argparse.Namespace, inp: _TrackInput, tracked: Any, wall: float, written: tuple
) -> list[tuple[str, str]]:
    """Console summary of a tracked recording: inputs, estimator, process noise, frames,
    force, latency and rate (``wall`` s), and the files ``written`` (None where not written)."""
    traj = inp.traj
    T = len(tracked)
    lat = tracked.latency_s[np.isfinite(tracked.latency_s)]
    dropped = int(np.isnan(traj.positions).any(axis=2).sum())
    reasons = tracked.metadata.get("missing_reasons") or {}
    rows = [
        ("recording", f"{args.recording} ({T} frames, {traj.frame_rate:.1f} Hz)"),
        ("markers", inp.used),
        ("configuration", inp.q_text),
    ]
    if inp.registered:
        rows.append(("registration", inp.registered))
    smoother = tracked.metadata.get("smoother_process_noise")
    own = smoother is not None and smoother != tracked.metadata["process_noise"]
    smoother_text = f"; smoother {smoother:.3g}" if own else ""
    rows += [
        ("estimator", f"{args.mode} ({inp.est.robot.name})"),
        (
            "process noise",
            f"{tracked.metadata['process_noise']:.3g} (N/m)^2/s"
            + (" (auto: the innovations white)" if args.process_noise in (None, "auto") else "")
            + smoother_text,
        ),
        ("frames", f"{T}, missing {int(tracked.missing.sum())}, gated {int(tracked.gated.sum())}"),
    ]
    if reasons:
        why, count = next(iter(reasons.items()))
        rows.append(("most common skip", f"{why} (x{count})"))
    rows += _force_rows(tracked)
    rows += [
        ("dropped markers", str(dropped)),
        ("mean latency (ms)", f"{1e3 * float(lat.mean()):.3f}" if lat.size else "n/a"),
        ("frames/s", f"{T / wall:.0f} (estimate + filter{' + smoother' if args.smooth else ''})"),
        ("written", ", ".join(str(x) for x in written if x)),
    ]
    return rows


# ---------------------------------------------------------------------------- demo
def add_demo(sub: Any) -> None:
    """Register ``ctcr-est demo``."""
    p = sub.add_parser(
        "demo",
        help="simulate a sliding contact and track it end to end (the main job)",
        description="Simulate a 10 s recording of a contact sliding along the seed paper's "
        "2-tube robot, estimate every frame with the shipped DDCA, track it with a Kalman "
        "filter, refine every k-th frame with the hybrid mode, and write demo.rrd and PNG "
        "figures.",
    )
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--duration", type=float, default=10.0, help="recording length (s)")
    p.add_argument("--rate", type=float, default=120.0, help="frame rate (Hz)")
    p.add_argument(
        "--hybrid-every", type=int, default=12, help="hybrid refinement every k-th frame"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-rerun", action="store_true", help="skip demo.rrd")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(
        func=run_demo_command,
        outputs=lambda args: [("--out", args.out, "folder")],
        interrupted=lambda args: (
            f"the demo does not resume (files in {args.out} may be from an earlier run); run it "
            "again to start over"
        ),
    )


def run_demo_command(args: argparse.Namespace) -> int:
    """Run ``ctcr-est demo``."""
    from .demo import run_demo

    if args.progress:
        print("ctcr-est demo: simulating, estimating and tracking ...", file=sys.stderr)
    result = run_demo(
        args.out, duration_s=args.duration, rate_hz=args.rate, hybrid_every=args.hybrid_every,
        seed=args.seed, rerun=not args.no_rerun, figures=not args.no_figures,
        progress=args.progress,
    )  # fmt: skip
    info = result.info
    print(
        f"Simulated {info['frames']} frames at {info['rate_hz']:.0f} Hz of a contact sliding along "
        f"the paper's 2-tube robot (0.1 mm marker noise, {info['dropped_markers']} dropped and "
        f"{info['ghost_markers']} ghost markers)."
    )
    print()
    print(result.table())
    print()
    print(
        f"Kalman: {info['gated_frames']} gated and {info['missing_frames']} missing frames; hybrid: "
        f"{info['hybrid_fallbacks']} of {info['hybrid_frames']} frames fell back to the DDCA."
    )
    for name, path in result.files.items():
        print(f"{name:>9}: {Path(path).resolve()}")
    print(f"done in {result.elapsed_s:.1f} s")
    return 0


# ---------------------------------------------------------------------------- bench
def add_bench(sub: Any) -> None:
    """Register ``ctcr-est bench``."""
    p = sub.add_parser(
        "bench",
        help="quick timings of forward solves and the three estimator modes on this machine",
        description="Time a forward solve (shooting, collocation) and the ddca, hybrid and ipopt "
        "estimates on the paper robot. The full benchmarks are the scripts in benchmarks/.",
    )
    p.add_argument("--repeats", type=int, default=20, help="repetitions per operation")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(
        func=run_bench_command,
        interrupted=lambda args: "nothing was written (bench writes no files)",
    )


def run_bench_command(args: argparse.Namespace) -> int:
    """Run ``ctcr-est bench``."""
    from .bench import format_rows, run_bench

    print(format_rows(run_bench(repeats=args.repeats, seed=args.seed)))
    return 0

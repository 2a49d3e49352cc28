"""``ctcr-est estimate``: the force profile of one frame of markers, a thin shell over ``Estimator``.

Register it in :data:`ctcr_est.cli._COMMANDS` with :func:`add_estimate`. Marker files:

* ``.npz`` with ``markers`` of shape (K, 3) in metres, or (T, K, 3) together with ``--frame``
  (optionally ``s_markers`` (K,) in metres); a marker recording (``times``, ``positions``,
  optionally ``labels``: the README's layout, as :meth:`MarkerTrajectory.to_npz` writes it) is
  read with :func:`ctcr_est.read_markers`;
* ``.csv`` with K rows ``x,y,z`` in metres (an optional non-numeric header line), or a Motive
  CSV export (recognised by its ``Format Version`` first cell; read with
  :func:`ctcr_est.read_markers`, converted to metres, then ``--frame``).

Markers must already be in the robot base frame, ordered from base to tip (as the estimator
expects them); a Motive export in the tracker's frame needs registering first.
"""

from __future__ import annotations

import argparse
import csv
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .cli_common import add_estimator_options, format_table, parse_floats
from .errors import ConfigurationError, DataFileError

if TYPE_CHECKING:
    from .estimator import Estimator

__all__ = ["add_estimate", "MarkerFrameData", "read_marker_frame"]

EXIT_OK, EXIT_FAILURE = 0, 1


# ---------------------------------------------------------------------------- marker files
@dataclass(frozen=True)
class MarkerFrameData:
    """One frame of markers read from a file.

    Attributes
    ----------
    markers : ndarray, shape (K, 3)
        Marker positions (m); NaN rows for missing markers.
    s_markers : ndarray, shape (K,), optional
        Marker arc lengths (m) when the file carries them.
    source : str
        What was read, e.g. ``"run.npz, frame 3 of 10"``.
    """

    markers: np.ndarray
    s_markers: np.ndarray | None
    source: str


def _pick_frame(arr: np.ndarray, frame: int | None, what: str) -> tuple[np.ndarray, str]:
    if arr.ndim == 2:
        if frame not in (None, 0):
            raise ConfigurationError(f"--frame = {frame}: {what} holds one frame (K, 3)")
        return arr, what
    if arr.ndim != 3:
        raise DataFileError(f"{what}: markers must have shape (K, 3) or (T, K, 3), got {arr.shape}")
    T = arr.shape[0]
    if frame is None:
        if T != 1:
            raise ConfigurationError(f"--frame is required: {what} holds {T} frames (T, K, 3)")
        frame = 0
    if not -T <= frame < T:
        raise ConfigurationError(f"--frame = {frame} is out of range for {T} frames in {what}")
    return arr[frame], f"{what}, frame {frame % T} of {T}"


def _read_plain_csv(path: Path) -> np.ndarray:
    rows: list[list[float]] = []
    with path.open(newline="") as fh:
        for n, cells in enumerate(csv.reader(fh), start=1):
            cells = [c.strip() for c in cells]
            if not any(cells):
                continue
            try:
                values = [float(c) if c != "" else math.nan for c in cells]
            except ValueError as err:
                if not rows and n == 1:
                    continue  # header line
                raise DataFileError(
                    f"{path}: line {n} is not three numbers x,y,z: {cells}"
                ) from err
            if len(values) != 3:
                raise DataFileError(
                    f"{path}: line {n} has {len(values)} values, expected three (x,y,z in m)"
                )
            rows.append(values)
    if not rows:
        raise DataFileError(f"{path}: no marker rows found (expected K lines x,y,z in m)")
    return np.array(rows, dtype=float)


def read_marker_frame(path: str | Path, frame: int | None = None) -> MarkerFrameData:
    """Read one frame of markers from an ``.npz`` or ``.csv`` file (see the module docstring).

    Parameters
    ----------
    path : path-like
        The marker file.
    frame : int, optional
        Frame index into a (T, K, 3) array or a recording (negative counts from the end);
        required when the file holds more than one frame.

    Returns
    -------
    MarkerFrameData
        ``markers (K, 3)`` in metres, ``s_markers (K,)`` in metres or None.

    Raises
    ------
    DataFileError
        The file is missing, of an unknown type or malformed.
    ConfigurationError
        ``frame`` is missing or out of range.
    """
    p = Path(path)
    if not p.is_file():
        raise DataFileError(f"marker file {str(p)!r} does not exist")
    suffix = p.suffix.lower()
    if suffix == ".npz":
        try:
            with np.load(p, allow_pickle=False) as data:
                keys = set(data.files)
                if "markers" in keys:
                    arr = np.asarray(data["markers"], dtype=float)
                    s = np.asarray(data["s_markers"], dtype=float) if "s_markers" in keys else None
                elif {"times", "positions"} <= keys:  # a recording (read_markers' layout)
                    arr, s = None, None
                else:
                    raise DataFileError(
                        f"{p}: expected an array 'markers' (K, 3) or (T, K, 3) in m, found keys "
                        f"{sorted(keys)}"
                    )
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
            if isinstance(err, DataFileError):
                raise
            raise DataFileError(f"{p}: cannot read as .npz ({err})") from err
        if arr is None:
            from .mocap import read_markers

            traj = read_markers(p)
            markers, what = _pick_frame(np.asarray(traj.positions), frame, p.name)
            return MarkerFrameData(markers, None, what)
        markers, what = _pick_frame(arr, frame, p.name)
        if s is not None:
            if s.ndim == 2 and arr.ndim == 3 and s.shape[0] == arr.shape[0]:
                s = s[frame if frame is not None else 0]
            if s.shape != (markers.shape[0],) or not np.all(np.isfinite(s)):
                raise DataFileError(
                    f"{p}: s_markers must be a finite ({markers.shape[0]},) array (m), got shape "
                    f"{s.shape}"
                )
        return MarkerFrameData(markers, s, what)
    if suffix == ".csv":
        with p.open(newline="") as fh:
            first = fh.readline()
        if first.lstrip("\ufeff").strip().lower().startswith("format version"):
            from .mocap import read_markers

            traj = read_markers(p)
            markers, what = _pick_frame(np.asarray(traj.positions), frame, f"{p.name} (Motive)")
            return MarkerFrameData(markers, None, what)
        markers, what = _pick_frame(_read_plain_csv(p), frame, p.name)
        return MarkerFrameData(markers, None, what)
    raise DataFileError(
        f"{str(p)!r}: unknown marker file suffix {p.suffix!r}; expected .npz or .csv"
    )


# ---------------------------------------------------------------------------- estimate
def add_estimate(sub: argparse._SubParsersAction) -> None:
    """Add ``estimate``: the loads along the robot from one frame of markers."""
    p = sub.add_parser(
        "estimate",
        help="estimate the force profile from one frame of markers",
        description="Estimate the distributed force along the robot from marker positions (m, "
        "robot base frame, base to tip) with the learned model (ddca), the learned model refined "
        "by Ipopt (hybrid) or Ipopt alone (ipopt). Prints the Gaussian loads, the resultant force "
        "and its point of action, the marker residual and the time; --out writes the full result "
        "(.npz). Exit code 1 when the estimate did not converge (ipopt did not fit; hybrid fell "
        "back to the learned estimate) -- the result is still printed and written.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", metavar="CKPT", help="a trained model (.safetensors)")
    src.add_argument(
        "--pretrained", metavar="NAME", help="a checkpoint shipped with the package (paper_2tube)"
    )
    p.add_argument(
        "--robot",
        default=None,
        help="robot name or .toml: checked against the checkpoint, or the robot for --mode ipopt "
        "without a checkpoint",
    )
    p.add_argument(
        "--markers",
        required=True,
        metavar="FILE",
        help=".npz with 'markers' (K,3) or (T,K,3) in m; .csv with K rows x,y,z in m; or a "
        "Motive .csv export",
    )
    p.add_argument("--frame", type=int, default=None, help="frame index of a multi-frame file")
    p.add_argument("--alpha", required=True, help="tube rotations A1,A2,... (rad)")
    p.add_argument("--beta", default=None, help="tube translations B1,B2,... (m, <= 0); default 0")
    p.add_argument("--s-markers", default=None, metavar="S1,S2,...", help="marker arc lengths (m)")
    p.add_argument(
        "--mode",
        choices=("ddca", "hybrid", "ipopt"),
        default="hybrid",
        help="ddca: the learned model; hybrid (default): refined by Ipopt; ipopt: Ipopt alone",
    )
    p.add_argument(
        "--n-loads",
        type=int,
        default=None,
        help="number of Gaussian loads (default: from the DDCA peaks / by BIC)",
    )
    add_estimator_options(p)  # --marker-offset, --marker-gate, --band-width-std, --compile
    p.add_argument("--out", default=None, metavar="FILE.npz", help="write the full result")
    p.set_defaults(func=_run_estimate, outputs=lambda args: [("--out", args.out, "file")])


def _estimator(args: argparse.Namespace) -> Estimator:
    import ctcr_est as ce

    robot = ce.load_robot(args.robot) if args.robot else None
    opts = ce.EstimatorOptions(n_loads=args.n_loads, ddca_frames="fit",
                               marker_offset=args.marker_offset, marker_gate=args.marker_gate,
                               band_width_std=args.band_width_std)  # fmt: skip
    if args.checkpoint:
        return ce.Estimator.load(args.checkpoint, robot=robot, mode=args.mode, options=opts)
    if args.pretrained:
        est = ce.Estimator.pretrained(args.pretrained, mode=args.mode, options=opts)
        if robot is not None and robot.hash != est.robot.hash:
            raise ConfigurationError(
                f"--robot {args.robot!r} is not the robot of --pretrained {args.pretrained!r}"
            )
        return est
    if args.mode != "ipopt":
        raise ConfigurationError(
            f"--mode {args.mode} needs a learned model: give --checkpoint or --pretrained"
        )
    if robot is None:
        raise ConfigurationError("--mode ipopt without a checkpoint needs --robot")
    return ce.Estimator(robot, mode="ipopt", options=opts)


def _run_estimate(args: argparse.Namespace) -> int:
    import ctcr_est as ce

    if args.n_loads is not None and args.n_loads < 1:
        raise ConfigurationError(f"--n-loads must be >= 1, got {args.n_loads}")
    if args.out is not None and Path(args.out).suffix != ".npz":
        raise ConfigurationError(f"--out must end in .npz, got {args.out!r}")
    frame = read_marker_frame(args.markers, args.frame)
    est = _estimator(args)
    m = est.robot.n_tubes
    alpha = parse_floats(args.alpha, "--alpha", m)
    beta = parse_floats(args.beta, "--beta", m) if args.beta else (0.0,) * m
    q = ce.Configuration(alpha=alpha, beta=beta)
    s_markers = frame.s_markers
    if args.s_markers:
        s_markers = np.array(parse_floats(args.s_markers, "--s-markers", frame.markers.shape[0]))
    r = est.estimate(frame.markers, q, s_markers=s_markers)

    rows = [
        ("robot", f"{est.robot.name} (S = {est.robot.length(q) * 1e3:.2f} mm)"),
        ("markers", f"{frame.source}: K = {frame.markers.shape[0]}, "
                    f"{int(np.isnan(frame.markers).any(axis=1).sum())} missing"),
        ("mode", r.mode + (f" (world frames of the {r.extra['frames']})"
                           if r.mode == "ddca" and "frames" in r.extra else "")),
    ]  # fmt: skip
    if r.loads is not None and r.loads.n > 0:
        for k in range(r.loads.n):
            rows.append(
                (
                    f"load {k + 1}",
                    f"peak at s = {r.loads.mu[k] * 1e3:7.2f} mm, ax = {r.loads.ax[k]:+.4f}, "
                    f"ay = {r.loads.ay[k]:+.4f} N/m, c = {r.loads.c[k]:g} 1/m^2",
                )
            )
    else:
        rows.append(("loads", "none (profile only)"))
    F = r.resultant
    peak = int(np.argmax(np.linalg.norm(r.f_body, axis=1)))
    rows += [
        ("profile peak", f"{np.linalg.norm(r.f_body[peak]):.4f} N/m at s = {r.s[peak] * 1e3:.2f} mm"),
        ("resultant (N)", f"{F[0]:+.5f}, {F[1]:+.5f}, {F[2]:+.5f} (|F| = {np.linalg.norm(F):.5f})"),
        ("centroid (mm)", f"{r.centroid * 1e3:.2f}" if math.isfinite(r.centroid) else "none (zero force)"),
        ("residual (mm)", f"{r.residual * 1e3:.4f}" if math.isfinite(r.residual) else "n/a"),
        ("time (ms)", f"{r.elapsed_s * 1e3:.1f} (a first call: includes building the solvers)"),
        ("converged", f"{r.converged} ({r.status}, {r.iterations} iterations)"),
    ]  # fmt: skip
    if r.marker_offset is not None:
        d = r.marker_offset * 1e3
        rows.append(
            (
                "marker offset (mm)",
                f"{d[0]:+.3f}, {d[1]:+.3f}, {d[2]:+.3f} (|d| = "
                f"{np.linalg.norm(d):.3f}; the markers' registration error, estimated)",
            )
        )
    if r.resultant_cov is not None:
        sd = np.sqrt(np.clip(np.diag(r.resultant_cov), 0.0, None))
        rows.append(("resultant std (N)", f"{sd[0]:.5f}, {sd[1]:.5f}, {sd[2]:.5f}"))
    if r.prior:
        how = {"kept": "kept", "weakened": f"weakened (covariance x {r.prior_scale:.3g})",
               "dropped": "dropped (the markers contradict it)", "fallback": "fallback"}[r.prior]  # fmt: skip
        if math.isfinite(r.marker_noise) and r.marker_noise > 1.01 * est.options.marker_noise:
            how += f"; marker noise inflated to {r.marker_noise * 1e3:.3f} mm (a misfit no load explains)"
        rows.append(("learned prior", how))
    if r.outside_domain:
        rows.append(("outside training domain", "; ".join(r.outside_domain)))
    if r.rejected_markers:
        rows.append(("rejected markers", f"{list(r.rejected_markers)} (farther from their "
                     "neighbours than the backbone allows: treated as missing)"))  # fmt: skip
    if r.extra.get("extrapolation") and not r.outside_domain:
        rows.append(("warning", "; ".join(r.extra["extrapolation"])))
    if args.out is not None:
        rows.append(("written to", str(r.save(args.out))))
    print(format_table(rows))
    return EXIT_OK if r.converged else EXIT_FAILURE

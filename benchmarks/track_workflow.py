"""A raw Motive take to forces from the command line, against pre-registered markers (issue #14).

A simulated recording of the paper robot: 1 s unloaded (for the registration), then a contact
sliding along the robot for ``--duration`` s while the outer tube's rotation sweeps by +-0.3 rad
(q changes every frame), 0.1 mm marker noise, 5 % dropouts, ``--rate`` Hz. Two ways in:

* **reference**: the 12 backbone markers in the robot base frame, labeled and ordered, with
  the true per-frame q, through ``ForceTracker.run`` (the API);
* **take**: the same markers moved by an unknown rigid transform (20 deg about a tilted axis,
  0.3 m away), two ``Unlabeled`` ghost columns near the robot (present in half the frames),
  written as a Motive 1.24 CSV in millimetres, and the actuator log as a 100 Hz q-log CSV,
  through ``ctcr-est track take.csv --register model --q-log q.csv`` (the CLI).

Printed: the mean over frames of the tracked body-frame profile error (N/m) of both, the
ratio (goal <= 1.2), the CLI's registration line and wall times. Figures, never pass/fail.

Run: ``python benchmarks/track_workflow.py [--duration 4] [--rate 30] [--seed 0]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one BLAS thread, before numpy is imported

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import ctcr_est as ce  # noqa: E402
from ctcr_est.cli import main as cli_main  # noqa: E402
from ctcr_est.metrics import profile_error  # noqa: E402
from ctcr_est.mocap.simulate import RotationSweep, SlidingContact, simulate_recording  # noqa: E402


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def simulate(duration: float, rate: float, seed: int) -> tuple[ce.MarkerTrajectory, np.ndarray,
                                                              np.ndarray]:  # fmt: skip
    """``(base-frame trajectory, true q (T, 4), true f_body (T, 50, 2))``: 1 s unloaded, then
    the sliding contact with the rotation sweep."""
    robot = ce.load_robot("paper_2tube")
    q0 = ce.Configuration((0.3, 0.9), (-0.01, 0.0))
    still, truth0 = simulate_recording(
        robot, q0, 1.0, rate, contact=SlidingContact(amplitude=(0.0, 0.0)), dropout=0.05,
        ghost_rate=0.0, seed=seed, solve_every=0.5,
    )  # fmt: skip
    moving, truth1 = simulate_recording(
        robot, q0, duration, rate, contact=SlidingContact(amplitude=(0.5, 0.3)),
        rotation_sweep=RotationSweep(amplitude=0.3, tubes=(2,)), dropout=0.05, ghost_rate=0.0,
        seed=seed + 1, solve_every=0.1,
    )  # fmt: skip
    shift = still.times[-1] + 1.0 / rate
    traj = ce.MarkerTrajectory(
        np.concatenate([still.times, moving.times + shift]),
        np.concatenate([still.positions, moving.positions]),
        [f"Robot:M{k + 1:02d}" for k in range(still.positions.shape[1])],
    )
    q = np.concatenate([truth0.q, truth1.q])
    f_body = np.concatenate([truth0.f_body, truth1.f_body])
    return traj, q, f_body


def write_motive(path: Path, times: np.ndarray, positions: np.ndarray, labels: list[str],
                 rate: float) -> None:  # fmt: skip
    """A Motive 1.24 CSV export (millimetres, header information on, markers as positions)."""
    T, K, _ = positions.shape
    head = (
        f"Format Version,1.24,Take Name,sim,Take Notes,,Capture Frame Rate,{rate:.6f},Export "
        f"Frame Rate,{rate:.6f},Capture Start Time,2026-12-15 10.00.00.000 AM,Capture Start "
        f"Frame,0,Total Frames in Take,{T},Total Exported Frames,{T},Rotation Type,Quaternion,"
        "Length Units,Millimeters,Coordinate Space,Global"
    )
    types, names, ids, kinds, axes = [], [], [], [], []
    for k, lab in enumerate(labels):
        for ax in "XYZ":
            types.append("Marker")
            names.append(lab)
            ids.append(f"1:{k + 1}" if not lab.startswith("Unlabeled") else lab.split()[-1])
            kinds.append("Position")
            axes.append(ax)
    lines = [head, "", ",".join(["", "Type", *types]), ",".join(["", "Name", *names]),
             ",".join(["", "ID", *ids]), ",".join(["", "", *kinds]),
             ",".join(["Frame", "Time (Seconds)", *axes])]  # fmt: skip
    mm = positions * 1e3
    for i in range(T):
        cells = [str(i), f"{times[i]:.6f}"]
        cells += ["" if not np.isfinite(v) else f"{v:.6f}" for v in mm[i].ravel()]
        lines.append(",".join(cells))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_q_log(path: Path, times: np.ndarray, q: np.ndarray, rate: float = 100.0) -> None:
    """The actuator log at ``rate`` Hz (interpolated from the frames' true q)."""
    t = np.arange(times[0], times[-1] + 1e-9, 1.0 / rate)
    cols = np.column_stack([t] + [np.interp(t, times, q[:, j]) for j in range(q.shape[1])])
    m = q.shape[1] // 2
    header = ["time"] + [f"alpha_{i + 1}" for i in range(m)] + [f"beta_{i + 1}" for i in range(m)]
    rows = [",".join(header)] + [",".join(f"{v:.9g}" for v in r) for r in cols]
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")


def tracked_error(mean: np.ndarray, f_body: np.ndarray) -> float:
    return float(np.mean(profile_error(mean, f_body)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=4.0, help="loaded part (s)")
    parser.add_argument("--rate", type=float, default=30.0, help="frame rate (Hz)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    print(f"# raw take to forces (issue #14): {args.duration:g} s sliding contact + 1 s unloaded "
          f"at {args.rate:g} Hz, seed {args.seed}")  # fmt: skip
    print(f"# machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}, one BLAS thread")  # fmt: skip
    t0 = time.perf_counter()
    traj, q, f_body = simulate(args.duration, args.rate, args.seed)
    print(f"simulated {len(traj)} frames in {time.perf_counter() - t0:.1f} s")

    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    t0 = time.perf_counter()
    ref = ce.ForceTracker.from_estimator(est).run(traj, q, process_noise="auto")  # as the CLI
    t_ref = time.perf_counter() - t0
    e_ref = tracked_error(ref.mean, f_body)

    rng = np.random.default_rng(args.seed + 7)
    R = rotation(np.array([0.3, -0.5, 1.0]), np.deg2rad(20.0))
    t = np.array([0.30, -0.12, 0.05])
    tracker_frame = traj.positions @ R.T + t
    T = len(traj)
    ghosts = tracker_frame[:, [3, 8]] + rng.normal(0.0, 0.01, (T, 2, 3))
    ghosts[rng.random((T, 2)) < 0.5] = np.nan
    labels = list(traj.labels) + ["Unlabeled 1000", "Unlabeled 1001"]
    with tempfile.TemporaryDirectory(prefix="ctcr-take-") as tmp:
        take, qlog, out = Path(tmp) / "take.csv", Path(tmp) / "q.csv", Path(tmp) / "tracked.npz"
        write_motive(take, traj.times, np.concatenate([tracker_frame, ghosts], axis=1), labels,
                     args.rate)  # fmt: skip
        write_q_log(qlog, traj.times, q)
        buf = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(buf):
            code = cli_main(["--quiet", "track", str(take), "--register", "model", "--q-log",
                             str(qlog), "--out", str(out)])  # fmt: skip
        t_cli = time.perf_counter() - t0
        text = buf.getvalue()
        if code != 0:
            print(text)
            print(f"ctcr-est track failed with exit code {code}")
            return 1
        take_tracked = ce.TrackedProfile.load(out)
    e_take = tracked_error(take_tracked.mean, f_body)
    reg = next((ln for ln in text.splitlines() if ln.startswith("registration")), "")
    print(f"reference (registered, labeled, true q; API): tracked error {e_ref:.4f} N/m "
          f"({t_ref:.1f} s)")  # fmt: skip
    print(f"take (Motive CSV in mm, unknown transform, 2 ghost columns, q log; CLI): tracked "
          f"error {e_take:.4f} N/m ({t_cli:.1f} s incl. reading and registration)")  # fmt: skip
    print(f"  {reg}")
    print(f"ratio take / reference: {e_take / e_ref:.3f} (goal <= 1.2)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How fast bad input is refused, and how long a hopeless solve runs before it gives up.

Prints, side by side in one process:

1. markers in millimetres to each estimator mode (and the tracker): the time to the
   ``MeasurementError`` against the time of a valid estimate of the same frame (issue #15's
   goal: under 0.1 s of work);
2. the same markers in millimetres through the command line, ``ctcr-est track`` (a 120-frame
   ``.npz`` take) and ``ctcr-est estimate`` (one frame), each a fresh process: wall time to the
   exit and its one-line message (issue #14's goal: within 2 s, naming the unit);
3. a load far beyond anything the robot holds (1e6 N/m on the 1 m steel rod) to each solver at
   its default budget: the time until the ``SolverError`` and its status (goal: no call over
   30 s).

Run: ``python benchmarks/bad_input.py`` (``--quick`` skips part 3, which takes about a minute).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

import ctcr_est as ce
from solvers.inverse import estimate_loads


def timed(call: Callable[[], Any]) -> tuple[float, str]:
    """(seconds, outcome) of ``call()``: the error class and status, or "ok"."""
    start = time.perf_counter()
    try:
        call()
        what = "ok"
    except ce.CtcrError as err:
        status = getattr(err, "status", "")
        what = type(err).__name__ + (f" ({status})" if status else "")
    return time.perf_counter() - start, what


def command_line(mm: ce.MarkerTrajectory, q: ce.Configuration) -> None:
    """Part 2: markers in mm through ``ctcr-est track`` and ``estimate``, fresh processes."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    alpha, beta = (",".join(f"{v:g}" for v in vals) for vals in (q.alpha, q.beta))
    with tempfile.TemporaryDirectory() as tmp:
        take, frame = Path(tmp) / "take_mm.npz", Path(tmp) / "frame_mm.npz"
        np.savez(take, times=mm.times, positions=mm.positions, labels=np.array(mm.labels))
        np.savez(frame, markers=mm.positions[0])
        script = Path(sys.executable).with_name("ctcr-est")  # what a user runs
        cli = [str(script)] if script.exists() else [sys.executable, "-m", "ctcr_est.cli"]
        q_args = ["--alpha", alpha, f"--beta={beta}"]
        runs = {
            "track (120 frames)": [*cli, "track", str(take), *q_args, "--out", f"{tmp}/t.npz"],
            "estimate --mode ddca": [*cli, "estimate", "--markers", str(frame), *q_args,
                                     "--mode", "ddca", "--pretrained", "paper_2tube"],
        }  # fmt: skip
        print()
        print("| millimetres, command line | wall (s) | exit | message |")
        print("|---|---:|---:|---|")
        for name, cmd in runs.items():
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            wall = time.perf_counter() - t0
            lines = proc.stderr.strip().splitlines()
            message = lines[-1][:110] if lines else "(nothing on stderr)"
            print(f"| {name} | {wall:.2f} | {proc.returncode} | {message} ({len(lines)} line(s)) |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="markers only (no hopeless solves)")
    args = parser.parse_args()

    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration((0.3, 0.9), (-0.01, 0.0))
    shape = ce.solve_shape(robot, q, ce.GaussianLoads(ax=[0.5], ay=[0.0], mu=[0.1], c=[1000.0]))
    markers = shape.position(np.linspace(0.0, shape.length, 13)[1:])
    labels = tuple(f"M{i}" for i in range(12))

    print("| input | mode | valid frame (ms) | millimetres (ms) | outcome |")
    print("|---|---|---:|---:|---|")
    for mode in ("ddca", "hybrid", "ipopt"):
        est = ce.Estimator.pretrained(mode=mode)
        est.estimate(markers, q)  # warm: the NLP and the unloaded shape are built once
        t_ok, _ = timed(lambda est=est: est.estimate(markers, q))
        t_mm, what = timed(lambda est=est: est.estimate(markers * 1000.0, q))
        print(f"| one frame | {mode} | {1e3 * t_ok:.2f} | {1e3 * t_mm:.3f} | {what} |")
    tracker = ce.ForceTracker(ce.Estimator.pretrained(mode="ddca"))
    frames = np.repeat(markers[None], 120, axis=0)
    ok = ce.MarkerTrajectory(times=np.arange(120) / 120.0, positions=frames, labels=labels)
    mm = ce.MarkerTrajectory(times=ok.times, positions=frames * 1000.0, labels=labels)
    t_ok, _ = timed(lambda: tracker.run(ok, q))
    t_mm, what = timed(lambda: tracker.run(mm, q))
    print(f"| 120 frames | tracker (ddca) | {1e3 * t_ok:.2f} | {1e3 * t_mm:.3f} | {what} |")
    command_line(mm, q)
    if args.quick:
        return

    rod = ce.load_robot("rod")
    q_rod = rod.default_configuration()
    huge = ce.GaussianLoads(ax=[0.0], ay=[1e6], mu=[0.5], c=[1.0])
    ce.solve_shape(rod, q_rod)  # builds the collocation model (not part of any budget)
    print()
    print("| hopeless problem | solver | until it gives up (s) | outcome |")
    print("|---|---|---:|---|")
    for method in ("shooting", "collocation"):
        t, what = timed(lambda m=method: ce.solve_shape(rod, q_rod, huge, method=m))
        print(f"| 1e6 N/m on the rod | {method} | {t:.1f} | {what} |")
    far = ce.solve_shape(rod, q_rod, ce.GaussianLoads(ax=[0.0], ay=[60.0], mu=[0.5], c=[1.0]))
    rod_markers = far.position(np.linspace(0.0, 1.0, 13)[1:])
    t, what = timed(lambda: estimate_loads(rod, q_rod, rod_markers, None))
    print(f"| 60 N/m rod markers, N free | ipopt | {t:.1f} | {what} |")


if __name__ == "__main__":
    main()

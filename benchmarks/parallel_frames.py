"""Per-frame hybrid estimates of a long recording: one process against a Dask cluster (#14).

A simulated recording of the paper robot (a sliding contact, constant q, 0.1 mm noise, 5 %
dropouts, ``--frames`` frames at 100 Hz) is estimated frame by frame in ``--mode`` (default
hybrid) by ``ctcr_est.frames.estimate_frames``: once in this process (``workers=1``), once on
``--workers`` worker processes, once on a ``LocalCluster`` of ``--workers`` single-threaded
worker processes (``scheduler="local"``; the cluster's start-up is included). The parallel runs
come first, so that their workers build their own estimator as they do in ``ctcr-est track``
(before, forked pool workers inherited the one-process run's). Printed: the wall
times, the speed-ups (goal >= 1.7 with 2 workers) and the largest difference between the sets
of estimates (goal: identical).
Figures, never pass/fail.

Run: ``python benchmarks/parallel_frames.py [--frames 2000] [--workers 2] [--mode hybrid]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one BLAS thread, before numpy is imported

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import ctcr_est as ce  # noqa: E402
from ctcr_est.frames import EstimatorSpec, estimate_frames  # noqa: E402
from ctcr_est.mocap.simulate import simulate_recording  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--mode", default="hybrid", choices=["ddca", "hybrid"])
    parser.add_argument("--chunk", type=int, default=50, help="frames per task")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration((0.3, 0.9), (-0.01, 0.0))
    traj, _ = simulate_recording(robot, q, args.frames / 100.0, 100.0, solve_every=0.1, seed=3,
                                 ghost_rate=0.0)  # fmt: skip
    qs = np.tile(q.as_vector(), (len(traj), 1))
    spec = EstimatorSpec(mode=args.mode)
    print(f"# {len(traj)} frames, {args.mode}, chunks of {args.chunk}; machine "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one BLAS "
          "thread per process")  # fmt: skip
    # the parallel runs first, as in ``ctcr-est track``: the workers (forked on Linux) find no
    # estimator or NLP built in this process and build their own
    t0 = time.perf_counter()
    many = estimate_frames(spec, traj.positions, qs, workers=args.workers, scheduler="local",
                           chunk=args.chunk)  # fmt: skip
    t_many = time.perf_counter() - t0
    t0 = time.perf_counter()
    pool = estimate_frames(spec, traj.positions, qs, workers=args.workers, chunk=args.chunk)
    t_pool = time.perf_counter() - t0
    t0 = time.perf_counter()
    one = estimate_frames(spec, traj.positions, qs, workers=1, chunk=args.chunk)
    t_one = time.perf_counter() - t0
    diff, mismatch = 0.0, 0
    for a, b in [*zip(one, many), *zip(one, pool)]:
        if isinstance(a, str) or isinstance(b, str):
            mismatch += int(a != b)
            continue
        diff = max(diff, float(np.abs(a.f_body - b.f_body).max()))
    print(f"one process: {t_one:.1f} s ({1e3 * t_one / len(traj):.1f} ms/frame)")
    print(f"{args.workers} worker processes (no scheduler): {t_pool:.1f} s, speed-up "
          f"{t_one / t_pool:.2f} x")  # fmt: skip
    print(f"LocalCluster, {args.workers} workers: {t_many:.1f} s (start-up included)")
    print(f"Dask speed-up {t_one / t_many:.2f} x (goal >= 1.7 with 2 workers); largest |f_body| "
          f"difference {diff:.3g} N/m, frames that differ in kind {mismatch} (goal: identical)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Hybrid estimates in a default environment: OpenBLAS's own thread count against the library's
one-BLAS-thread limit (``ctcr_est._threads``).

Every other benchmark sets ``OMP_NUM_THREADS=1`` before numpy is imported; a user's shell
usually does not. Here each case runs in a fresh Python process whose environment has none of
``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS`` (so numpy's, scipy's and
CasADi's OpenBLAS start one thread per core): ``--frames`` frames of a simulated recording of
the paper robot (sliding contact, constant q, 0.1 mm noise) estimated in hybrid mode by
``ctcr_est.frames.estimate_frames``, in one process and on 2 worker processes, once as the
library runs (``limited``) and once with its limits switched off (``default threads``: the
library's BLAS list emptied in that process, which its forked workers inherit). Printed: wall
times, the per-frame median and mean (``ForceEstimate.elapsed_s``), and the ratios default / limited. Figures, never pass/fail.

Run: ``python benchmarks/blas_threads.py [--frames 400]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

_CLEAN = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _child(frames: int, workers: int, limited: bool) -> dict[str, float]:
    import numpy as np

    import ctcr_est as ce
    from ctcr_est import _threads
    from ctcr_est.frames import EstimatorSpec, estimate_frames
    from ctcr_est.mocap.simulate import simulate_recording

    if not limited:
        _threads._STATE["libraries"] = []  # every limit of the library becomes a no-op
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration((0.3, 0.9), (-0.01, 0.0))
    traj, _ = simulate_recording(robot, q, frames / 100.0, 100.0, solve_every=0.1, seed=3,
                                 ghost_rate=0.0)  # fmt: skip
    qs = np.tile(q.as_vector(), (len(traj), 1))
    t0 = time.perf_counter()
    res = estimate_frames(EstimatorSpec(mode="hybrid"), traj.positions, qs, workers=workers)
    wall = time.perf_counter() - t0
    el = [r.elapsed_s for r in res if not isinstance(r, str)]
    return {"wall": wall, "median_ms": 1e3 * float(np.median(el)), "mean_ms": 1e3 * float(np.mean(el)),
            "n": len(el)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--child", nargs=2, metavar=("WORKERS", "LIMITED"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        out = _child(args.frames, int(args.child[0]), args.child[1] == "1")
        print("RESULT " + json.dumps(out))
        return 0
    env = {k: v for k, v in os.environ.items() if k not in _CLEAN}
    print(f"# {args.frames} frames, hybrid; machine {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores; no thread variables in the environment")  # fmt: skip
    print(f"{'processes':>9} {'threads':>16} {'wall s':>8} {'median ms':>10} {'mean ms':>8}")
    rows: dict[tuple[int, bool], dict[str, float]] = {}
    for workers in (1, 2):
        for limited in (True, False):
            cmd = [sys.executable, __file__, "--frames", str(args.frames), "--child",
                   str(workers), "1" if limited else "0"]  # fmt: skip
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
            r = rows[workers, limited] = json.loads(line[7:])
            label = "one (library)" if limited else "OpenBLAS default"
            print(f"{workers:>9} {label:>16} {r['wall']:>8.2f} {r['median_ms']:>10.2f} "
                  f"{r['mean_ms']:>8.2f}")  # fmt: skip
    for workers in (1, 2):
        a, b = rows[workers, False], rows[workers, True]
        print(f"{workers} process(es): default / limited wall {a['wall'] / b['wall']:.2f} x, "
              f"median {a['median_ms'] / b['median_ms']:.2f} x, mean {a['mean_ms'] / b['mean_ms']:.2f} x")  # fmt: skip
    print(f"2 workers against 1 process: limited {rows[1, True]['wall'] / rows[2, True]['wall']:.2f}"
          f" x, default threads {rows[1, False]['wall'] / rows[2, False]['wall']:.2f} x")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Dataset generation throughput: samples/s for a 1000-sample scenario-2, N = 2 dataset.

Prints one row per worker count (1 and 2 by default) with the wall time, samples/s and the ratio
to one worker. Run: ``python benchmarks/dataset_throughput.py [--n 1000] [--method collocation]``.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time

import ctcr_est as ce
from ctcr_est.forward import DEFAULT_METHOD


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--peaks", type=int, default=2)
    parser.add_argument("--scenario", default="scenario2")
    parser.add_argument("--method", default=DEFAULT_METHOD)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    print(
        f"# dataset throughput: {args.scenario}, N = {args.peaks}, n = {args.n}, method = {args.method}"
    )
    print(
        f"# machine: {platform.processor() or platform.machine()}, python {platform.python_version()}"
    )
    print("| workers | wall (s) | samples/s | failed | speed-up |")
    print("|---:|---:|---:|---:|---:|")
    base = None
    for w in args.workers:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            ds = ce.generate_dataset(
                "paper_2tube",
                args.scenario,
                n=args.n,
                n_peaks=args.peaks,
                out=tmp,
                workers=w,
                method=args.method,
                progress=False,
            )
            wall = time.perf_counter() - t0
        rate = args.n / wall
        base = base or rate
        print(f"| {w} | {wall:.2f} | {rate:.0f} | {ds.meta['n_failed']} | {rate / base:.2f}x |")


if __name__ == "__main__":
    main()

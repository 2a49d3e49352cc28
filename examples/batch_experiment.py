"""Batch experiment: a dataset in, a results table out (per mode and peak count).

The story: before trusting an estimator on the robot, we run it on simulated data where the truth
is known. A dataset (``ce.generate_dataset``, or an existing folder with ``--dataset``) gives
markers, configurations and the true force profiles; each estimator mode estimates every
sample, and we report, per mode and number of loads N, the profile error (the seed paper's
"RMSE": mean over the profile of |f - f_true| in the world frame, N/m; mean and p95 over the
samples), the latency (median and p95, ms) and the fraction of samples that converged.

Run: ``python examples/batch_experiment.py [--n 20] [--peaks 1,2] [--out results.csv]`` or
``python examples/batch_experiment.py --dataset data/s2 --out results.csv``.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
from pathlib import Path

import numpy as np

import ctcr_est as ce
from ctcr_est.metrics import profile_error

COLUMNS = ("mode", "N", "samples", "profile_err_mean", "profile_err_p95",
           "latency_median_ms", "latency_p95_ms", "converged_fraction")  # fmt: skip


def evaluate(est: ce.Estimator, ds: ce.Dataset, n_loads: int) -> list[dict[str, object]]:
    """One results row per mode for the dataset ``ds`` (its samples all have ``n_loads`` loads)."""
    rows = []
    for mode in ("ddca", "hybrid", "ipopt"):
        e = est.with_mode(mode)
        e.estimate(ds.markers[0], ds.q[0], ds.s_markers[0])  # builds the solvers: not timed
        errors, times, converged = [], [], []
        for i in range(len(ds)):
            r = e.estimate(ds.markers[i], ds.q[i], ds.s_markers[i])
            errors.append(float(profile_error(r.f_world, ds.f_world[i])))
            times.append(r.elapsed_s * 1e3)
            converged.append(r.converged)
        rows.append(
            {
                "mode": mode,
                "N": n_loads,
                "samples": len(ds),
                "profile_err_mean": float(np.mean(errors)),
                "profile_err_p95": float(np.percentile(errors, 95)),
                "latency_median_ms": float(np.median(times)),
                "latency_p95_ms": float(np.percentile(times, 95)),
                "converged_fraction": float(np.mean(converged)),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="estimate a dataset in every mode")
    parser.add_argument("--dataset", default=None, help="an existing dataset folder")
    parser.add_argument("--n", type=int, default=20, help="samples per peak count (generated)")
    parser.add_argument("--peaks", default="1,2", help="peak counts to generate (default 1,2)")
    parser.add_argument("--noise", type=float, default=1e-4, help="marker noise (m)")
    parser.add_argument("--seed", type=int, default=7000, help="generation seed (+ N)")
    parser.add_argument("--out", default=None, help="write the table as CSV")
    args = parser.parse_args(argv)

    # The shipped model; options shared by every mode: the true N for the optimisation and, for
    # DDCA, world frames from a forward solve of its fitted mixture (so its world-frame profile
    # is comparable with the truth). The real-time default ddca_frames="unloaded" is faster.
    learned = ce.Estimator.pretrained("paper_2tube", mode="ddca")

    def estimator(n_loads: int) -> ce.Estimator:
        opts = ce.EstimatorOptions(n_loads=n_loads, ddca_frames="fit")
        return ce.Estimator(learned.robot, "ddca", model=learned.model, options=opts)

    rows = []
    if args.dataset:
        ds = ce.load_dataset(args.dataset)
        n_loads = int(ds.loads.shape[1])
        rows += evaluate(estimator(n_loads), ds, n_loads)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            for n_loads in (int(v) for v in args.peaks.split(",")):
                ds = ce.generate_dataset(
                    learned.robot,
                    "scenario2",
                    n=args.n,
                    seed=args.seed + n_loads,
                    out=Path(tmp) / f"N{n_loads}",
                    n_peaks=n_loads,
                    marker_noise=args.noise,
                    progress=False,
                )
                rows += evaluate(estimator(n_loads), ds, n_loads)

    print(f"{'mode':<7} {'N':>2} {'n':>4} {'prof err mean':>14} {'p95':>8} "
          f"{'lat med (ms)':>13} {'p95':>8} {'converged':>10}")  # fmt: skip
    for r in rows:
        print(
            f"{r['mode']:<7} {r['N']:>2} {r['samples']:>4} {r['profile_err_mean']:>14.4f} "
            f"{r['profile_err_p95']:>8.4f} {r['latency_median_ms']:>13.2f} "
            f"{r['latency_p95_ms']:>8.2f} {100 * r['converged_fraction']:>9.1f}%"
        )
    if args.out:
        with open(args.out, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
        print(f"written to {args.out}")


if __name__ == "__main__":
    main()

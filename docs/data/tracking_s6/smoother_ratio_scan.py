"""The scan behind validation_smoother_ratio.txt: smoothed / per-frame error with the RTS
smoother at k times the whitened process noise (k = 1: at the white point).

Run: ``python docs/data/tracking_s6/smoother_ratio_scan.py SEED TURN_DEG NOISE_M``.
"""

from __future__ import annotations

import os
import sys

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

import ctcr_est as ce  # noqa: E402
from ctcr_est.metrics import profile_error  # noqa: E402
from ctcr_est.mocap.simulate import SlidingContact, simulate_recording  # noqa: E402
from ctcr_est.tracker import ForceTracker, TrackerOptions  # noqa: E402

RATIOS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5)


def main() -> None:
    seed, turn, noise = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    robot = ce.load_robot("paper_2tube")
    q = robot.default_configuration()
    traj, truth = simulate_recording(
        robot, q, 10.0, 30.0, contact=SlidingContact(turn=float(np.radians(turn))),
        marker_noise=noise, dropout=0.05, ghost_rate=0.001, solve_every=0.05, seed=seed,
    )  # fmt: skip
    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    keep = traj.times >= traj.times[0] + 1.0
    white = ForceTracker(est, TrackerOptions(smoother_noise_ratio=1.0))
    out = white.run(traj, truth.q, smooth=True, process_noise="auto")
    has = keep & ~out.missing
    raw = profile_error(out.raw[has], truth.f_body[has]).mean()
    q_white = float(out.metadata["process_noise"])

    def ratio(tracked: ce.TrackedProfile) -> float:
        return float(profile_error(tracked.mean[keep], truth.f_body[keep]).mean() / raw)

    line = f"{seed} {turn:g} {noise * 1e3:g} raw {raw:.3f} auto {q_white:.3g} k=1:{ratio(out):.3f}"
    for k in RATIOS:
        fixed = ForceTracker(est, TrackerOptions(process_noise=k * q_white))
        line += f" k={k:g}:{ratio(fixed.run(traj, truth.q, smooth=True)):.3f}"
    print(line)


if __name__ == "__main__":
    main()

"""Quickstart: simulate a contact, estimate it in the three modes, compare with the truth.

The story: the paper's 2-tube robot is pressed by one contact (a Gaussian load of 0.6 N/m,
sigma about 22 mm, at 120 mm along the backbone). A motion-capture system sees K = 12 markers on
the backbone with 0.1 mm noise. We estimate the force profile with

* ``ddca``   the learned network alone (sub-millisecond),
* ``hybrid`` the network's estimate refined by Ipopt (a few tens of ms),
* ``ipopt``  the optimisation alone, cold-started,

and print the profile error, the error of the resultant force and of its point of action, the
marker residual and the time of each.

Run: ``python examples/quickstart.py [--mu 0.12] [--amplitude 0.6] [--seed 0]``.
"""

from __future__ import annotations

import argparse

import numpy as np

import ctcr_est as ce
from ctcr_est.metrics import force_centroid, profile_error, resultant_force


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="simulate a contact and estimate it")
    parser.add_argument("--alpha", default="0.3,0.9", help="tube rotations A1,A2 (rad)")
    parser.add_argument("--mu", type=float, default=0.12, help="contact location (m)")
    parser.add_argument("--amplitude", type=float, default=0.6, help="peak force density (N/m)")
    parser.add_argument("--noise", type=float, default=1e-4, help="marker noise sigma (m)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--modes", default="ddca,hybrid,ipopt")
    args = parser.parse_args(argv)

    # 1. The robot, its configuration and the contact we want to find.
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=tuple(float(a) for a in args.alpha.split(",")), beta=(0.0, 0.0))
    contact = ce.GaussianLoads(ax=[args.amplitude], ay=[0.0], mu=[args.mu], c=[1000.0])

    # 2. Simulate: the shape under the load, and K = 12 noisy markers along it (the layout the
    #    shipped network was trained with: evenly spaced on (0, S]).
    shape = ce.solve_shape(robot, q, contact)
    S = robot.length(q)
    s_markers = S * np.arange(1, 13) / 12
    rng = np.random.default_rng(args.seed)
    markers = shape.position(s_markers) + rng.normal(0.0, args.noise, (12, 3))

    # 3. The truth on the profile grid: body components and world vectors R(s) [fx, fy, 0].
    s_grid = np.linspace(0.0, S, 50)
    f_world_true = np.einsum("kij,kj->ki", shape.frames(s_grid)[:, :, :2], contact.profile(s_grid))
    F_true = resultant_force(s_grid, f_world_true)
    c_true = float(force_centroid(s_grid, f_world_true))

    # 4. Estimate in every mode. One learned model serves ddca and hybrid; ipopt needs none.
    #    ddca_frames="fit" gives the DDCA estimate world frames (and a marker residual) from a
    #    forward solve of a Gaussian mixture fitted to its profile; the real-time default
    #    ("unloaded") uses the frames of the unloaded robot instead and takes well under a
    #    millisecond; the DDCA time below includes that forward solve.
    options = ce.EstimatorOptions(n_loads=1, ddca_frames="fit")
    learned = ce.Estimator.pretrained("paper_2tube", mode="ddca", options=options)
    rows = []
    for mode in args.modes.split(","):
        est = learned.with_mode(mode)
        est.estimate(markers, q)  # first call builds and caches the solvers: not timed
        r = est.estimate(markers, q)
        rows.append(
            (
                mode,
                float(profile_error(r.f_world, f_world_true)),
                float(np.linalg.norm(r.resultant - F_true)),
                abs(r.centroid - c_true) * 1e3,
                r.residual * 1e3,
                r.elapsed_s * 1e3,
                r.converged,
            )
        )

    # 5. The comparison.
    print(
        f"contact: {args.amplitude} N/m at {args.mu * 1e3:.0f} mm; resultant |F| = "
        f"{np.linalg.norm(F_true) * 1e3:.2f} mN at s = {c_true * 1e3:.1f} mm; "
        f"marker noise {args.noise * 1e3:g} mm"
    )
    head = ("mode", "profile err (N/m)", "resultant err (mN)", "centroid err (mm)",
            "residual (mm)", "time (ms)", "converged")  # fmt: skip
    print("  ".join(f"{h:>18}" if i else f"{h:<7}" for i, h in enumerate(head)))
    for mode, prof, res, cen, resid, ms, ok in rows:
        print(
            f"{mode:<7}  {prof:18.4f}  {res * 1e3:18.3f}  {cen:18.2f}  {resid:18.4f}  "
            f"{ms:18.2f}  {ok!s:>18}"
        )


if __name__ == "__main__":
    main()

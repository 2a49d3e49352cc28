"""Inverse problem speed and accuracy: Ipopt cold start, Ipopt warm start and the baseline.

Cases: the paper robot, scenario 2, N = 1, 2, 3 given; markers from the *shooting* reference
(12 markers evenly spaced on (0, S]), noise-free. Warm start: the truth perturbed by +20 % in
amplitude and +10 mm in mu (standing in for a learned guess). Baseline: single shooting inside
``scipy.optimize.least_squares`` (solvers/baseline.py), started from the same guesses.

Prints, side by side in one run: median and p95 time, iterations, profile error (N/m),
resultant error (% of |F|), centroid error (mm), marker residual (um), the cold-start success
rate (converged, residual <= 1 um, resultant within 2 %, centroid within 2 mm) and the speed-up
over the baseline. Run:
``python benchmarks/inverse_speed.py [--cases 20] [--baseline-cases 4] [--mesh forward]``;
``--mesh-check`` prints the marker error of both meshes against the shooting reference.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one-core figures (before numpy loads)

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import ctcr_est as ce  # noqa: E402
from ctcr_est.metrics import force_centroid, profile_error, resultant_force  # noqa: E402
from solvers.inverse import MARKER_OFFSET, InverseOptions, estimate_loads  # noqa: E402


def _case(robot, n_peaks: int, index: int):
    sc = ce.load_scenario("scenario2").replace(n_peaks=n_peaks)
    q, loads, _ = sc.sample(robot, 7000 + 100 * n_peaks + index)
    S = robot.length(q)
    s_m = S * np.arange(1, 13) / 12
    shape = ce.solve_shape(robot, q, loads, method="shooting")
    s = np.linspace(0.0, S, 50)
    fw = np.einsum("kij,kj->ki", shape.frames(s)[:, :, :2], loads.profile(s))
    return q, loads, shape.position(s_m), s, fw


def _metrics(est, loads, s, fw):
    F = resultant_force(s, fw)
    return (
        float(profile_error(est.f_body, loads.profile(s))),
        100 * float(np.linalg.norm(est.resultant - F) / max(np.linalg.norm(F), 1e-12)),
        1e3 * abs(est.centroid - float(force_centroid(s, fw))),
        1e6 * est.residual,
    )


def mesh_check(n_cases: int = 10) -> None:
    """Marker error of the forward default mesh and the inverse problem's mesh against the
    shooting reference (12 markers, scenario-2 loads on the paper robot, random loads on the
    3-tube robot)."""
    from solvers.collocation import CollocationOptions, get_model
    from solvers.inverse import inverse_mesh

    print("| robot | mesh | points | max marker error vs shooting (um) |")
    print("|---|---|---:|---:|")
    for name in ("paper_2tube", "nitinol_3tube"):
        robot = ce.load_robot(name)
        cases = []
        for i in range(n_cases):
            if name == "paper_2tube":
                sc = ce.load_scenario("scenario2").replace(n_peaks=1 + i % 3)
                q, loads, _ = sc.sample(robot, 9000 + i)
            else:
                rng = np.random.default_rng(i)
                q = ce.Configuration(
                    alpha=tuple(rng.uniform(-np.pi, np.pi, robot.n_tubes)),
                    beta=robot.default_configuration().beta,
                )
                loads = ce.GaussianLoads((rng.uniform(-0.5, 0.5),), (rng.uniform(-0.5, 0.5),),
                                         (rng.uniform(0.3, 0.9) * robot.length(q),), (1000.0,))  # fmt: skip
            s_m = robot.length(q) * np.arange(1, 13) / 12
            ref = ce.solve_shape(robot, q, loads, method="shooting").position(s_m)
            cases.append((q, loads, s_m, ref))
        for label, mesh in (("forward default", CollocationOptions()), ("inverse", inverse_mesh())):
            err, points = 0.0, set()
            for q, loads, s_m, ref in cases:
                model = get_model(robot, q, loads.n, mesh, tip_load=True)
                sol = model.solve(q, loads)
                err = max(err, float(np.abs(model.positions(sol, s_m) - ref).max()))
                points.add(model.layout.n_points)
            pts = ", ".join(str(v) for v in sorted(points))
            print(f"| {name} | {label} (degree {mesh.degree}, >= {mesh.intervals} interval(s)/segment, "
                  f"<= {mesh.max_interval} m) | {pts} | {1e6 * err:.3f} |")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cases", type=int, default=20, help="cases per N for Ipopt")
    parser.add_argument(
        "--baseline-cases", type=int, default=4, help="cases per N for the baseline"
    )
    parser.add_argument("--peaks", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument(
        "--marker-offset",
        choices=MARKER_OFFSET,
        default="none",
        help="InverseOptions.marker_offset (default none: the figures of issue #4, markers "
        "registered exactly)",
    )
    parser.add_argument(
        "--mesh", choices=("inverse", "forward"), default="inverse",
        help="NLP mesh: the inverse default (solvers.inverse.inverse_mesh) or the forward model's",
    )  # fmt: skip
    parser.add_argument(
        "--mesh-check", action="store_true",
        help="only print both meshes' marker error against the shooting reference",
    )  # fmt: skip
    args = parser.parse_args()
    if args.mesh_check:
        mesh_check()
        return
    robot = ce.load_robot("paper_2tube")
    from solvers.collocation import CollocationOptions

    # noise-free markers: the "noise" is the model error (~0.3 um), so sigma = 1 um weights the
    # misfit against the Tikhonov term as it should (sigma = 0.1 mm let the penalty outweigh
    # sub-um misfits: 2-3 peak fits then stopped at smaller amplitudes than the truth's); fit to
    # the goal's 1 um
    noise = 1e-6
    mesh = {} if args.mesh == "inverse" else {"collocation": CollocationOptions()}
    opts = InverseOptions(marker_noise=noise, fit_tolerance=1e-6,
                          marker_offset=args.marker_offset, **mesh)  # fmt: skip
    from solvers.baseline import BaselineOptions, estimate_baseline

    baseline = (estimate_baseline, BaselineOptions(marker_noise=noise))
    m = opts.collocation
    print(
        "# inverse problem: paper_2tube, scenario 2, 12 markers, noise-free markers from shooting "
        f"(marker_noise {1e6 * noise:g} um, the model-error level); "
        f"NLP mesh: {args.mesh} (Radau degree {m.degree}, >= {m.intervals} interval(s)/segment, "
        f"<= {m.max_interval} m)"
    )
    print(f"# machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, {time.strftime('%Y-%m-%d')}")  # fmt: skip
    # build the NLPs once before timing
    for n in args.peaks:
        q, loads, y, s, fw = _case(robot, n, 0)
        estimate_loads(robot, q, y, n, options=opts)
    head = ("| N | method | cases | median ms | p95 ms | iterations | profile err (N/m) | "
            "resultant err (%) | centroid err (mm) | residual (um) | success |")  # fmt: skip
    print(head)
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    summary = []
    for n in args.peaks:
        rows: dict[str, list] = {
            "ipopt cold": [],
            "ipopt warm": [],
            "baseline cold": [],
            "baseline warm": [],
        }
        for i in range(args.cases):
            q, loads, y, s, fw = _case(robot, n, i)
            guess = ce.GaussianLoads(
                tuple(1.2 * a for a in loads.ax), tuple(1.2 * a for a in loads.ay),
                tuple(min(m + 0.01, 0.98 * robot.length(q)) for m in loads.mu), loads.c,
            )  # fmt: skip
            for name, kw in (("ipopt cold", {}), ("ipopt warm", {"guess": guess})):
                t = time.perf_counter()
                est = estimate_loads(robot, q, y, n, options=opts, **kw)
                dt = time.perf_counter() - t
                rows[name].append((dt, est.iterations, est.converged, *_metrics(est, loads, s, fw)))
            if i < args.baseline_cases:
                fn, bopts = baseline
                for name, kw in (("baseline cold", {}), ("baseline warm", {"guess": guess})):
                    t = time.perf_counter()
                    est = fn(robot, q, y, n, options=bopts, **kw)
                    dt = time.perf_counter() - t
                    rows[name].append(
                        (dt, est.iterations, est.converged, *_metrics(est, loads, s, fw))
                    )
        med = {}
        for name, r in rows.items():
            if not r:
                continue
            a = np.array(r, dtype=float)
            ok = (a[:, 2] > 0) & (a[:, 6] <= 1.0) & (a[:, 4] <= 2.0) & (a[:, 5] <= 2.0)
            med[name] = (np.median(a[:, 0]), np.median(a[:, 3]))
            print(f"| {n} | {name} | {len(a)} | {1e3 * np.median(a[:, 0]):.1f} | "
                  f"{1e3 * np.percentile(a[:, 0], 95):.1f} | {np.median(a[:, 1]):.0f} | "
                  f"{np.median(a[:, 3]):.4f} (max {a[:, 3].max():.3f}) | {np.median(a[:, 4]):.2f} (max {a[:, 4].max():.1f}) | "
                  f"{np.median(a[:, 5]):.2f} (max {a[:, 5].max():.1f}) | {np.median(a[:, 6]):.3f} (max {a[:, 6].max():.2f}) | "
                  f"{ok.sum()}/{len(a)} |")  # fmt: skip
        for kind in ("cold", "warm"):
            if f"baseline {kind}" in med:
                ratio = med[f"baseline {kind}"][0] / med[f"ipopt {kind}"][0]
                summary.append(f"N = {n}, {kind}: Ipopt {1e3 * med[f'ipopt {kind}'][0]:.1f} ms vs baseline "
                               f"{1e3 * med[f'baseline {kind}'][0]:.0f} ms: {ratio:.0f}x faster; median profile "
                               f"error {med[f'ipopt {kind}'][1]:.4f} vs {med[f'baseline {kind}'][1]:.4f} N/m")  # fmt: skip
    print()
    print(
        "Goals: N = 1 warm <= 10 ms, cold <= 15 ms; N = 2 warm <= 15 ms, cold <= 25 ms; N = 3 reported;"
    )
    print("       >= 100x faster than the baseline at equal or better profile error.")
    for line in summary:
        print(line)


if __name__ == "__main__":
    main()

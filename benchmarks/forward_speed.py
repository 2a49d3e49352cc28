"""Forward-model speed: shooting reference vs CasADi collocation, side by side (no pass/fail).

Median wall time per solve on one core for the paper robot with N = 0, 1, 3 Gaussian loads
(random scenario-3 configurations: alpha in [0, pi/2), nested betas up to half retraction,
|a| <= 1 N/m, c = 1000), collocation models built beforehand (the build is reported apart).
Collocation runs cold (aligned unloaded initial guess) and warm (from the previous sample's
solution, as a dataset generator walking a trajectory would).

    python benchmarks/forward_speed.py [--robot paper_2tube] [--shooting 5] [--collocation 200]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import ctcr_est as ce  # noqa: E402
from solvers.collocation import CollocationOptions, get_model  # noqa: E402
from solvers.shooting import solve_shooting  # noqa: E402


def sample(robot: ce.Robot, rng: np.random.Generator, n_loads: int):
    """One scenario-3 sample: configuration and N loads."""
    m = robot.n_tubes
    L = robot.lengths
    beta = np.zeros(m)
    beta[m - 1] = -rng.uniform(0.0, 0.5) * L[m - 1]
    for i in range(m - 2, -1, -1):
        lo = max(beta[i + 1] + L[i + 1] - L[i], -0.5 * L[i])
        beta[i] = rng.uniform(lo, beta[i + 1]) if beta[i + 1] > lo else beta[i + 1]
    q = ce.Configuration(alpha=tuple(rng.uniform(0.0, np.pi / 2, m)), beta=tuple(beta))
    S = robot.length(q)
    mag = rng.uniform(0.0, 1.0, n_loads)
    ang = rng.uniform(0.0, 2 * np.pi, n_loads)
    loads = ce.GaussianLoads(
        ax=tuple(mag * np.cos(ang)),
        ay=tuple(mag * np.sin(ang)),
        mu=tuple(rng.uniform(0.1 * S, 0.9 * S, n_loads)),
        c=(1000.0,) * n_loads,
    )
    return q, loads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="paper_2tube")
    parser.add_argument("--shooting", type=int, default=5, help="shooting solves per N")
    parser.add_argument("--collocation", type=int, default=200, help="collocation solves per N")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    robot = ce.load_robot(args.robot)
    opts = CollocationOptions()
    print(
        f"robot {robot.name}, one core, collocation mesh: Radau degree {opts.degree}, "
        f">= {opts.intervals} intervals/segment, <= {opts.max_interval} m"
    )
    header = (
        f"{'N':>2} {'shooting ms':>12} {'colloc cold ms':>15} {'colloc warm ms':>15} "
        f"{'ratio cold':>11} {'ratio warm':>11} {'models':>7} {'build s':>8}"
    )
    print(header)
    for n_loads in (0, 1, 3):
        rng = np.random.default_rng(args.seed + n_loads)
        cases = [sample(robot, rng, n_loads) for _ in range(args.collocation)]
        # build every model the cases need, timed apart
        t0 = time.perf_counter()
        models = [get_model(robot, q, n_loads, opts) for q, _ in cases]
        build_s = time.perf_counter() - t0
        n_models = len({id(m) for m in models})
        cold, warm = [], []
        prev = {}
        for model, (q, loads) in zip(models, cases):
            t = time.perf_counter()
            sol = model.solve(q, loads)
            cold.append(time.perf_counter() - t)
            w0 = prev.get(id(model))
            if w0 is not None:
                t = time.perf_counter()
                model.solve(q, loads, warm=w0)
                warm.append(time.perf_counter() - t)
            prev[id(model)] = sol
        shoot = []
        for q, loads in cases[: args.shooting]:
            t = time.perf_counter()
            solve_shooting(robot, q, loads)
            shoot.append(time.perf_counter() - t)
        t_s = float(np.median(shoot)) * 1e3
        t_c = float(np.median(cold)) * 1e3
        t_w = float(np.median(warm)) * 1e3 if warm else float("nan")
        print(
            f"{n_loads:>2} {t_s:>12.1f} {t_c:>15.3f} {t_w:>15.3f} {t_s / t_c:>11.0f} "
            f"{t_s / t_w:>11.0f} {n_models:>7} {build_s:>8.2f}"
        )
    print("goal: collocation <= 1.5 ms median and >= 100x faster than shooting (cold column)")


if __name__ == "__main__":
    main()

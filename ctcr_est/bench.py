"""``ctcr-est bench``: quick side-by-side timings of the main operations on this machine.

The full benchmarks (more samples, accuracy figures, goals) are the scripts in ``benchmarks/`` of
the repository; this is the one-minute version a user runs to see what their machine does.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigurationError

__all__ = ["BenchRow", "format_rows", "run_bench"]


@dataclass(frozen=True)
class BenchRow:
    """One timed operation: median and p95 wall time (s) over ``n`` repetitions."""

    name: str
    n: int
    median_s: float
    p95_s: float
    note: str = ""


def _time(fn: Callable[[int], Any], n: int) -> tuple[float, float]:
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(np.percentile(times, 95))


def run_bench(repeats: int = 20, seed: int = 0) -> list[BenchRow]:
    """Time a forward solve (shooting, collocation), DDCA, hybrid and Ipopt estimates.

    Parameters
    ----------
    repeats : int
        Repetitions per operation (shooting and Ipopt use fewer: they are slower).
    seed : int
        Seed of the sampled configurations and loads (scenario 2 of the paper robot).

    Returns
    -------
    list of BenchRow
    """
    if not isinstance(repeats, int) or repeats < 2:
        raise ConfigurationError(f"repeats must be an integer >= 2, got {repeats!r}")
    from .estimator import Estimator
    from .forward import solve_shape
    from .robot import load_robot
    from .scenario import load_scenario

    robot = load_robot("paper_2tube")
    sc = load_scenario("scenario2").replace(n_peaks=1, seed=seed)
    cases = []
    rng = np.random.default_rng(seed)
    for i in range(repeats):
        q, loads, _ = sc.sample(robot, i)
        S = robot.length(q)
        y = solve_shape(robot, q, loads).position(S * np.arange(1, 13) / 12)
        cases.append((q, loads, y + rng.normal(0.0, 1e-4, y.shape)))
    ddca = Estimator.pretrained("paper_2tube", mode="ddca")
    hybrid = ddca.with_mode("hybrid")
    ipopt = Estimator(robot, mode="ipopt", n_loads=1)
    for est in (ddca, hybrid, ipopt):  # build models, NLPs and caches once
        est.estimate(cases[0][2], cases[0][0])
    few = max(2, repeats // 5)
    rows = []
    med, p95 = _time(lambda i: solve_shape(robot, *cases[i % few][:2], method="shooting"), few)
    rows.append(BenchRow("forward solve, shooting (reference)", few, med, p95))
    med, p95 = _time(lambda i: solve_shape(robot, *cases[i][:2]), repeats)
    rows.append(BenchRow("forward solve, collocation", repeats, med, p95))
    q0 = cases[0][0]
    med, p95 = _time(lambda i: ddca.estimate(cases[i][2], q0), repeats)
    rows.append(BenchRow("estimate, ddca", repeats, med, p95, "same q every frame"))
    med, p95 = _time(lambda i: hybrid.estimate(cases[i][2], cases[i][0]), repeats)
    rows.append(BenchRow("estimate, hybrid", repeats, med, p95, "DDCA prior + Ipopt"))
    med, p95 = _time(lambda i: ipopt.estimate(cases[i % few][2], cases[i % few][0]), few)
    rows.append(BenchRow("estimate, ipopt (cold start)", few, med, p95, "N = 1 given"))
    return rows


def format_rows(rows: list[BenchRow]) -> str:
    """Rows as a markdown table, with the machine."""
    lines = [
        f"machine: {platform.machine()}, python {platform.python_version()}; paper_2tube, "
        "scenario 2, one load, 12 markers, 0.1 mm noise",
        "",
        "| operation | n | median (ms) | p95 (ms) | note |",
        "|---|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.name} | {r.n} | {1e3 * r.median_s:.3f} | {1e3 * r.p95_s:.3f} | {r.note} |"
        )
    return "\n".join(lines)

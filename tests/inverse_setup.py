"""A built inverse problem at a known single load, shared by the Laplace-Jacobian tests."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

import ctcr_est as ce
from ctcr_est.loads import GaussianLoads
from solvers.inverse import InverseOptions, get_problem, profile_grid


@dataclass
class LoadedProblem:
    """The NLP of one load on a scenario-2 configuration, at the load's own forward solve."""

    q: ce.Configuration
    S: float  # robot length (m)
    s_markers: np.ndarray  # (12,) m
    loads: GaussianLoads
    options: InverseOptions
    prob: Any  # solvers.inverse.InverseProblem
    layout: Any
    sol: Any  # the collocation solution of ``loads``
    x: np.ndarray  # the NLP's variables at that solution
    p: np.ndarray  # its parameters, the markers noise-free
    grid: np.ndarray  # the profile grid (m)

    def frames(self) -> np.ndarray:
        """The solution's frames on the profile grid, (n, 3, 3)."""
        return self.prob.model.to_shape(self.sol).frames(self.grid)

    def turning(self, widths: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``(s_points, dphi)``: the frames' sensitivity (``InverseProblem.frame_sensitivity``)."""
        shape = self.prob.model.to_shape(self.sol)
        return shape.s, self.prob.frame_sensitivity(self.x, self.p, widths)


def loaded_problem(options: InverseOptions, seed: int = 41) -> LoadedProblem:
    """The load (0.8, -0.5) N/m at 0.6 of the length, c = 1000, 12 even markers."""
    robot = ce.load_robot("paper_2tube")
    q, _, _ = ce.load_scenario("scenario2").sample(robot, seed)
    S_q = robot.length(q)
    s_m = S_q * np.arange(1, 13) / 12
    loads = GaussianLoads((0.8,), (-0.5,), (0.6 * S_q,), (1000.0,))
    prob, layout, params0 = get_problem(robot, q, 1, s_m, options)
    sol = prob.model.solve(q, loads)
    x = prob.initial_x(sol.w, sol.params, prob.theta_from_loads(loads, S_q))
    y = prob.model.positions(sol, s_m)
    p = prob.pack(params0, y, np.ones(12), layout, None, options.c, 0.0, options.marker_noise)
    return LoadedProblem(q, S_q, s_m, loads, options, prob, layout, sol, x, p, profile_grid(S_q))

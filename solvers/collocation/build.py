"""Building a :class:`CollocationModel` from its equations: the CasADi residual, the rootfinder
(KINSOL with a banded LU, or CasADi's Newton with a sparse solver) and the output functions."""

from __future__ import annotations

import logging
import time

import casadi as ca
import numpy as np

from ctcr_est.robot import Robot

from .equations import Topology, build_equations
from .model import CollocationModel
from .options import CollocationOptions

__all__ = ["build_model"]

log = logging.getLogger(__name__)


def _aligned_curvature(robot: Robot, topology: Topology) -> np.ndarray:
    """Per segment, the curvature (1/m) of the aligned unloaded tubes: ``sum kb kappa / sum kb``."""
    m = robot.n_tubes
    kb = robot.bending_stiffness
    out = []
    for row in topology:
        present = np.array(row[:m], dtype=float)
        curved = np.array(row[m:], dtype=float)
        out.append(float((kb * present * curved * robot.kappa).sum() / (kb * present).sum()))
    return np.array(out)


def build_model(
    robot: Robot,
    topology: Topology,
    counts: tuple[int, ...],
    n_loads: int,
    opts: CollocationOptions,
    tip_load: bool,
) -> CollocationModel:
    """Build the model for ``robot``, ``topology``, intervals per segment ``counts``, ``N``,
    the build fields of ``opts`` and the tip flag (0.1-0.5 s; not cached here: see
    :func:`solvers.collocation.get_model`)."""
    t0 = time.perf_counter()
    eqs = build_equations(robot, topology, n_loads, opts, tip_load, seg_intervals=counts)
    g_fn = ca.Function("ctcr_colloc_g", [eqs.w, eqs.params], [eqs.g])
    if opts.linear_solver == "banded":
        rows, cols = ca.jacobian(eqs.g, eqs.w).sparsity().get_triplet()
        diff = np.asarray(rows) - np.asarray(cols)
        rf = ca.rootfinder(
            "ctcr_colloc_rf",
            "kinsol",
            g_fn,
            {
                "abstol": opts.tol,
                "max_iter": opts.max_iter,
                "linear_solver_type": "banded",
                "lower_bandwidth": int(max(diff.max(), 0)),
                "upper_bandwidth": int(max(-diff.min(), 0)),
                "strategy": "linesearch",
                "disable_internal_warnings": True,
                "error_on_fail": False,
            },
        )
    else:
        rf = ca.rootfinder(
            "ctcr_colloc_rf",
            "newton",
            g_fn,
            {
                "abstol": opts.tol,
                "abstolStep": 1e-14,
                "max_iter": opts.max_iter,
                "error_on_fail": False,
                "linear_solver": opts.linear_solver,
            },
        )
    w_mx = ca.MX.sym("w0", eqs.layout.nw)
    p_mx = ca.MX.sym("params", eqs.param_layout.size)
    w_sol = rf(w_mx, p_mx)
    solve_fn = ca.Function(
        "ctcr_colloc_solve", [w_mx, p_mx], [w_sol, ca.norm_inf(g_fn(w_sol, p_mx))]
    )
    out_fn = ca.Function("ctcr_colloc_out", [eqs.w, eqs.params], [eqs.states, eqs.u])
    log.debug(
        "collocation: built model for %s (%d segments, N=%d, %d unknowns) in %.3f s",
        robot.name,
        eqs.layout.n_seg,
        n_loads,
        eqs.layout.nw,
        time.perf_counter() - t0,
    )
    return CollocationModel(
        robot=robot,
        topology=topology,
        n_loads=n_loads,
        options=opts,
        tip_load=tip_load,
        equations=eqs,
        _rf=rf,
        _solve_fn=solve_fn,
        _g_fn=g_fn,
        _out_fn=out_fn,
        _seg_of_point=eqs.layout.interval_segment[eqs.layout.point_interval],
        _ux_seg=_aligned_curvature(robot, topology),
    )

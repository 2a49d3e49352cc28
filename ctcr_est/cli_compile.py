"""``ctcr-est compile``: fill the cache of compiled NLP derivatives (``solvers.compiled``) for a
robot ahead of an experiment, so that the hybrid and Ipopt run compiled from their first frame.

An Ipopt NLP is one per robot, tube topology and mesh (which the configuration's retraction
decides), N and marker-offset choice. The command samples configurations from a scenario's
ranges (default ``workspace``, the shipped model's domain), builds every NLP they need for the
estimators' options and compiles the ones not in the cache yet (5-30 s each, one at a time).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from typing import Any

from .cli_common import add_marker_offset, parse_floats
from .errors import ConfigurationError, SolverError

log = logging.getLogger(__name__)


def add_compile_command(sub: Any) -> None:
    """Register ``ctcr-est compile``."""
    p = sub.add_parser(
        "compile",
        help="compile the Ipopt NLPs' derivatives for a robot ahead of an experiment",
        description=__doc__.split("\n\n")[0].replace("``", "")
        + " Later runs (estimate, track, the Python API) load them from the cache "
        "(~/.cache/ctcr-est/casadi, or $CTCR_EST_CACHE_DIR).",
    )
    p.add_argument("--robot", default="paper_2tube", help="robot name or .toml")
    p.add_argument(
        "--scenario",
        default="workspace",
        help="scenario whose configuration ranges are sampled (default workspace)",
    )
    p.add_argument(
        "--samples", type=int, default=1000, help="configurations sampled (default 1000)"
    )
    p.add_argument("--n-loads", default="1,2,3", help="numbers of loads N (default 1,2,3)")
    p.add_argument(
        "--modes",
        default="hybrid,ipopt",
        help="estimator modes whose NLPs are built (hybrid, ipopt; default both)",
    )
    add_marker_offset(p)
    p.set_defaults(
        func=run_compile,
        interrupted=lambda args: (
            "the libraries compiled so far are kept in the cache; run the "
            "command again to compile the rest"
        ),
    )


def run_compile(args: argparse.Namespace) -> int:
    """Run ``ctcr-est compile``: build and compile, then one line per N on stdout."""
    import numpy as np

    import ctcr_est as ce
    from solvers import compiled
    from solvers.inverse import get_problem, nlp_option_variants

    from .estimator_state import default_inverse_options

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in ("hybrid", "ipopt")]
    if bad or not modes:
        raise ConfigurationError(f"--modes must list hybrid and/or ipopt, got {args.modes!r}")
    values = parse_floats(args.n_loads, "--n-loads")
    if not values or any(not (1 <= v <= 7 and v == int(v)) for v in values):  # NaN fails too
        raise ConfigurationError(f"--n-loads must be integers in 1..7, got {args.n_loads!r}")
    counts = [int(v) for v in values]
    if args.samples < 1:
        raise ConfigurationError(f"--samples must be >= 1, got {args.samples!r}")
    if compiled.compiler() is None:
        raise ConfigurationError("no C compiler found ($CC, cc or gcc on the PATH): nothing to do")
    compiled.configure(mode="wait")
    robot = ce.load_robot(args.robot)
    scenario = ce.load_scenario(args.scenario)
    qs = [scenario.sample(robot, i)[0] for i in range(args.samples)]
    print(f"compiling into {compiled.cache_dir()} ({len(qs)} configurations of "
          f"{args.scenario!r}, robot {robot.name!r})", flush=True)  # fmt: skip
    for n in counts:
        variants = [
            v
            for mode in modes
            for v in nlp_option_variants(default_inverse_options(
                ce.EstimatorOptions(n_loads=n, marker_offset=args.marker_offset), mode))
        ]  # fmt: skip
        before = compiled.stats()
        t0 = time.perf_counter()
        built: set[int] = set()
        for i, q in enumerate(qs):
            s_markers = robot.length(q) * np.arange(1, 13) / 12  # the layout is not the NLP's
            for opts in variants:
                prob = get_problem(robot, q, n, s_markers, opts)[0]
                if id(prob) not in built:
                    built.add(id(prob))
                    prob.solver  # noqa: B018 - builds the NLP's Ipopt instance and compiles
            if args.progress:
                print(f"\r  N = {n}: {i + 1}/{len(qs)} configurations, {len(built)} NLPs",
                      end="", file=sys.stderr, flush=True)  # fmt: skip
        if args.progress:
            print(file=sys.stderr)
        after = compiled.stats()
        if after["failed"] > before["failed"]:
            raise SolverError(f"N = {n}: {after['failed'] - before['failed']} compile(s) "
                                 "failed (see the warnings above)")  # fmt: skip
        print(f"N = {n}: {len(built)} NLPs, {after['compiled'] - before['compiled']} compiled "
              f"({after['compile_s'] - before['compile_s']:.0f} s), "
              f"{after['loaded'] - before['loaded']} from the cache "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    return 0

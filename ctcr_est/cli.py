"""The ``ctcr-est`` command line: a thin shell over the public API.

Exit codes: 0 success, 1 a solver or data failure, 2 a usage or configuration error.
Results go to stdout as short tables; progress and log messages go to stderr.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from .cli_estimate import add_estimate
from .cli_learn import add_adapt, add_evaluate, add_train
from .cli_track import add_bench, add_demo, add_track
from .errors import ConfigurationError, CtcrError, LoadError

log = logging.getLogger("ctcr_est")

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


class _UsageError(Exception):
    """A command-line value that cannot be parsed (exit code 2)."""


def _floats(text: str, name: str, count: int | None = None) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip() != ""]
    except ValueError as err:
        raise _UsageError(f"{name}: expected comma-separated numbers, got {text!r}") from err
    if count is not None and len(values) != count:
        raise _UsageError(f"{name}: expected {count} comma-separated numbers, got {text!r}")
    return values


def _table(rows: Sequence[tuple[str, str]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)


# ---------------------------------------------------------------------------- simulate
def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="solve the shape of a robot under given loads",
        description="Solve the forward model for one configuration and load; print the tip "
        "position (mm) and the boundary residual; write the shape (.npz or .csv).",
    )
    p.add_argument(
        "--robot", default="paper_2tube", help="robot name in configs/robots or a .toml path"
    )
    p.add_argument("--alpha", help="tube rotations A1,A2,... (rad); default all 0")
    p.add_argument("--beta", help="tube translations B1,B2,... (m, <= 0); default all 0")
    p.add_argument(
        "--load",
        action="append",
        default=[],
        metavar="AX,AY,MU,C",
        help="one Gaussian load: amplitudes (N/m), peak location (m), concentration (1/m^2); repeatable",
    )
    p.add_argument("--tip-force", metavar="FX,FY,FZ", help="world-frame tip force (N)")
    p.add_argument("--tip-moment", metavar="MX,MY,MZ", help="world-frame tip moment (N m)")
    p.add_argument("--method", default=None, help="forward model (default: the library default)")
    p.add_argument("--n-points", type=int, default=None, help="output samples (shooting only)")
    p.add_argument(
        "--out", default="shape.csv", help="output file, .npz or .csv (default shape.csv)"
    )
    p.set_defaults(func=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    import ctcr_est as ce

    robot = ce.load_robot(args.robot)
    m = robot.n_tubes
    alpha = _floats(args.alpha, "--alpha", m) if args.alpha else [0.0] * m
    beta = _floats(args.beta, "--beta", m) if args.beta else [0.0] * m
    q = ce.Configuration(alpha=tuple(alpha), beta=tuple(beta))
    comps = [_floats(text, "--load", 4) for text in args.load]
    loads = ce.GaussianLoads(
        ax=tuple(c[0] for c in comps),
        ay=tuple(c[1] for c in comps),
        mu=tuple(c[2] for c in comps),
        c=tuple(c[3] for c in comps),
    )
    tip_force = _floats(args.tip_force, "--tip-force", 3) if args.tip_force else None
    tip_moment = _floats(args.tip_moment, "--tip-moment", 3) if args.tip_moment else None
    kwargs = {}
    if args.method:
        kwargs["method"] = args.method
    if args.n_points is not None:
        kwargs["n_points"] = args.n_points
    shape = ce.solve_shape(robot, q, loads, tip_force=tip_force, tip_moment=tip_moment, **kwargs)
    out = Path(args.out)
    if out.suffix == ".npz":
        written = shape.to_npz(out)
    elif out.suffix == ".csv":
        written = shape.to_csv(out)
    else:
        raise ConfigurationError(f"--out must end in .npz or .csv, got {args.out!r}")
    tip_mm = shape.tip * 1e3
    print(
        _table(
            [
                ("robot", f"{robot.name} ({m} tubes, S = {shape.length * 1e3:.2f} mm)"),
                ("method", shape.info.method),
                ("tip x, y, z (mm)", ", ".join(f"{v:.4f}" for v in tip_mm)),
                (
                    "boundary residual",
                    f"{shape.info.residual:.3e} (scaled, converged: {shape.info.converged})",
                ),
                ("solve time (ms)", f"{shape.info.elapsed_s * 1e3:.1f}"),
                ("shape written to", str(written)),
            ]
        )
    )
    return EXIT_OK


# ---------------------------------------------------------------------------- generate
def _add_generate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "generate",
        help="generate a synthetic dataset for a scenario",
        description="Sample configurations and Gaussian loads from a scenario, solve the forward "
        "model for each and write .npz shards plus manifest.json to --out. Rerunning the same "
        "command after an interruption reuses the finished shards.",
    )
    p.add_argument("scenario", help="scenario name in configs/scenarios or a .toml path")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--robot", default=None, help="robot name or .toml (default: the scenario's)")
    p.add_argument("-n", "--n-samples", type=int, default=None, help="override n_samples")
    p.add_argument("--seed", type=int, default=None, help="override the seed")
    p.add_argument("--peaks", type=int, default=None, help="override n_peaks (1..7)")
    p.add_argument("--noise", type=float, default=None, help="override marker_noise (m)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--shard-size", type=int, default=100, help="samples per shard file")
    p.add_argument("--method", default=None, help="forward model (default: the library default)")
    p.add_argument(
        "--scheduler",
        default=None,
        help="Dask scheduler address, or 'local' for a local Dask cluster of --workers processes",
    )
    p.set_defaults(func=_run_generate)


def _run_generate(args: argparse.Namespace) -> int:
    from .dataset import generate_dataset
    from .forward import DEFAULT_METHOD
    from .scenario import load_scenario

    scenario = load_scenario(args.scenario)
    ds = generate_dataset(
        args.robot or scenario.robot,
        scenario,
        n=args.n_samples,
        seed=args.seed,
        out=args.out,
        workers=args.workers,
        n_peaks=args.peaks,
        marker_noise=args.noise,
        method=args.method or DEFAULT_METHOD,
        shard_size=args.shard_size,
        scheduler=args.scheduler,
        progress=args.progress,
    )
    meta = ds.meta
    print(
        _table(
            [
                (
                    "scenario",
                    f"{meta['scenario']['name']} (N = {meta['scenario']['n_peaks']} peaks)",
                ),
                ("robot", f"{meta['robot']['name']} ({meta['robot_hash']})"),
                (
                    "samples",
                    f"{meta['n_samples']} ok, {meta['n_failed']} failed (listed in the manifest)",
                ),
                ("markers", f"{ds.markers.shape[1]} per sample"),
                ("time (s)", f"{meta['elapsed_s']:.2f} ({args.workers} worker(s), this run)"),
                ("written to", str(Path(args.out) / "manifest.json")),
            ]
        )
    )
    return EXIT_FAILURE if meta["n_samples"] == 0 else EXIT_OK


# ---------------------------------------------------------------------------- main
_COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    add_demo,
    _add_simulate,
    _add_generate,
    add_estimate,
    add_track,
    add_train,
    add_evaluate,
    add_adapt,
    add_bench,
]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="ctcr-est",
        description="Force estimation along concentric tube continuum robots from tracked markers.",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress output on stderr")
    parser.add_argument("--verbose", action="store_true", help="debug logging on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    return parser


_NEGATIVE = re.compile(r"^-(\d|\.\d)")


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    """``--beta -0.01,0`` -> ``--beta=-0.01,0``: argparse takes a value that starts with ``-``
    (and is not a plain number) for an option; every retracted configuration has one."""
    out: list[str] = []
    tokens = list(argv)
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        nxt = tokens[i + 1] if i + 1 < len(tokens) else None
        if tok.startswith("--") and "=" not in tok and nxt is not None and _NEGATIVE.match(nxt):
            out.append(f"{tok}={nxt}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ctcr-est`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    args.progress = not args.quiet and sys.stderr.isatty()
    try:
        return int(args.func(args))
    except _UsageError as err:
        print(f"ctcr-est {args.command}: {err}", file=sys.stderr)
        return EXIT_USAGE
    except (ConfigurationError, LoadError) as err:
        print(f"ctcr-est {args.command}: {err}", file=sys.stderr)
        return EXIT_USAGE
    except CtcrError as err:
        print(f"ctcr-est {args.command}: {err}", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

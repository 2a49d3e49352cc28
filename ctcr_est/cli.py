"""The ``ctcr-est`` command line: a thin shell over the public API.

Exit codes: 0 success, 1 a solver or data failure, 2 a usage or configuration error, 130
interrupted (Ctrl-C). Every failure is one line on stderr (``--verbose`` adds its traceback);
an interrupted command says what it kept and how to resume. Every output path a command names
is checked before any work: its folder must exist and be writable (missing folders are never
created, except the last one of a folder output such as ``generate --out``).
Results go to stdout as short tables; progress and log messages go to stderr.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import math
import os
import re
import signal
import sys
import tempfile
import threading
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ._parallel import child_processes, stop_child_processes
from .cli_common import format_table, parse_floats
from .cli_compile import add_compile_command
from .cli_estimate import add_estimate
from .cli_learn import add_adapt, add_evaluate, add_train
from .cli_track import add_bench, add_demo, add_track
from .errors import ConfigurationError, CtcrError, DataFileError, LoadError

log = logging.getLogger("ctcr_est")

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
#: Ctrl-C: 128 + SIGINT, the shell's convention for a command ended by an interrupt.
EXIT_INTERRUPTED = 130

#: Kinds of output path (the ``outputs`` of a subcommand): a file, a folder the command
#: creates or fills, the same written with matplotlib (extra ``plot``), and a cache folder
#: (created with its parents, as a cache is on demand).
OUTPUT_KINDS = ("file", "folder", "figure", "figures", "cache")


class _InterruptGuard:
    """Ctrl-C that ends a command at once, whatever it is running.

    * CasADi's C++ code checks for signals while it runs and, about half the time in a
      solve-heavy loop, swallows the KeyboardInterrupt it finds (or wraps it in a
      ``SystemError``): the first SIGINT also starts a thread that sends SIGINT again every
      ``resend_s`` until :meth:`acknowledge` (the interrupt reached ``main``, or a command that
      handles Ctrl-C itself took it).
    * A process pool that is shut down on the way out waits for every queued task: the first
      SIGINT ends the worker processes the command started (what they had not written is
      lost anyway; finished shards and chunks are on disk). Forked workers inherit the
      handler and ignore SIGINT themselves.
    * A KeyboardInterrupt raised in a finaliser (``Exception ignored in ...``) is not printed.

    Installed only over Python's default handler: a SIGINT that is ignored (a shell's
    background job) stays ignored.
    """

    resend_s = 0.2

    def __init__(self) -> None:
        self._pid = os.getpid()
        self._acknowledged = threading.Event()
        self._thread: threading.Thread | None = None
        self._installed = False
        self._children = child_processes()
        self._unraisable = sys.unraisablehook

    def __enter__(self) -> _InterruptGuard:
        if (
            threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler
        ):
            signal.signal(signal.SIGINT, self._handler)
            sys.unraisablehook = self._quiet_unraisable
            self._installed = True
        return self

    def __exit__(self, *exc: object) -> None:
        self.acknowledge()
        if self._thread is not None:
            self._thread.join()
        if self._installed:  # after the join: no SIGINT of ours can arrive any more
            signal.signal(signal.SIGINT, signal.default_int_handler)
            sys.unraisablehook = self._unraisable

    def acknowledge(self) -> None:
        """The interrupt was taken: stop sending it again (and ignore the ones in flight)."""
        self._acknowledged.set()

    def stop_children(self) -> None:
        """End the worker processes started since the guard was made."""
        stop_child_processes(self._children)

    def _handler(self, signum: int, frame: object) -> None:
        if self._acknowledged.is_set() or os.getpid() != self._pid:
            return
        if self._thread is None:
            self._thread = threading.Thread(target=self._resend, daemon=True)
            self._thread.start()
            self.stop_children()
        raise KeyboardInterrupt

    def _resend(self) -> None:
        while not self._acknowledged.wait(self.resend_s):
            os.kill(os.getpid(), signal.SIGINT)

    def _quiet_unraisable(self, unraisable: Any) -> None:
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            self._unraisable(unraisable)


_GUARD: _InterruptGuard | None = None


def acknowledge_interrupt() -> None:
    """For a command that handles Ctrl-C itself (``track --natnet`` saves what it tracked):
    the KeyboardInterrupt was taken, do not send it again."""
    if _GUARD is not None:
        _GUARD.acknowledge()


def check_output(option: str, path: str | os.PathLike[str] | None, kind: str = "file") -> None:
    """Refuse, before any work, an output that cannot be written.

    Parameters
    ----------
    option : str
        The option that named it (``"--out"``), for the message.
    path : path-like or None
        The output; None (the option not given) is accepted.
    kind : {"file", "folder", "figure", "figures", "cache"}
        A file (its folder must exist and be writable; it must not be a folder), or a folder
        the command fills (if it exists it must be a writable folder, else its parent must
        exist and be writable: the command creates the last folder only). ``figure(s)`` are
        the same written with matplotlib, which must be installed. A ``cache`` (a dataset
        cache such as ``evaluate --data``) may lack parents: its nearest existing ancestor
        must be a writable folder.

    Raises
    ------
    ConfigurationError
        The folder it goes in does not exist, a file stands where a folder is expected or the
        other way round, or matplotlib is missing for a figure (exit code 2).
    DataFileError
        The folder exists but cannot be written in (permissions, a read-only or virtual file
        system such as /proc; exit code 1).
    """
    if path is None:
        return
    if kind not in OUTPUT_KINDS:
        raise ValueError(f"check_output: kind must be one of {OUTPUT_KINDS}, got {kind!r}")
    p = Path(path)
    what = f"{option} {str(path)!r}"
    if str(path) == "":
        raise ConfigurationError(f"{option}: give a path, got an empty string")
    if kind in ("file", "figure"):
        if p.is_dir():
            raise ConfigurationError(f"{what} is a folder; give a file name")
        if p.exists() and not p.is_file():  # a device, FIFO or socket: never replaced
            raise ConfigurationError(f"{what} exists and is not a regular file")
        folder = p.parent
    else:
        if p.exists() and not p.is_dir():
            raise ConfigurationError(f"{what} is a file; give a folder")
        folder = p if p.is_dir() else p.parent
        while kind == "cache" and not folder.exists() and folder != folder.parent:
            folder = folder.parent
    if not folder.is_dir():
        if folder.exists():
            raise ConfigurationError(f"{what}: {str(folder)!r} is not a folder")
        raise ConfigurationError(
            f"{what}: the folder {str(folder)!r} does not exist (create it first; it is not "
            "created for you)"
        )
    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".ctcr-est-write-test-"):
            pass
    except OSError as err:
        raise DataFileError(
            f"{what}: cannot create files in {str(folder)!r} ({err.strerror or err})"
        ) from err
    if kind in ("figure", "figures") and importlib.util.find_spec("matplotlib") is None:
        raise ConfigurationError(
            f"{option} writes figures with matplotlib, which is not installed: "
            "pip install 'ctcr-est[plot]'"
        )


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
    p.set_defaults(func=_run_simulate, outputs=lambda args: [("--out", args.out, "file")])


def _run_simulate(args: argparse.Namespace) -> int:
    import ctcr_est as ce

    out = Path(args.out)
    if out.suffix not in (".npz", ".csv"):
        raise ConfigurationError(f"--out must end in .npz or .csv, got {args.out!r}")
    robot = ce.load_robot(args.robot)
    m = robot.n_tubes
    alpha = parse_floats(args.alpha, "--alpha", m) if args.alpha else [0.0] * m
    beta = parse_floats(args.beta, "--beta", m) if args.beta else [0.0] * m
    q = ce.Configuration(alpha=tuple(alpha), beta=tuple(beta))
    comps = [parse_floats(text, "--load", 4) for text in args.load]
    loads = ce.GaussianLoads(
        ax=tuple(c[0] for c in comps),
        ay=tuple(c[1] for c in comps),
        mu=tuple(c[2] for c in comps),
        c=tuple(c[3] for c in comps),
    )
    tip_force = parse_floats(args.tip_force, "--tip-force", 3) if args.tip_force else None
    tip_moment = parse_floats(args.tip_moment, "--tip-moment", 3) if args.tip_moment else None
    kwargs = {}
    if args.method:
        kwargs["method"] = args.method
    if args.n_points is not None:
        kwargs["n_points"] = args.n_points
    shape = ce.solve_shape(robot, q, loads, tip_force=tip_force, tip_moment=tip_moment, **kwargs)
    written = shape.to_npz(out) if out.suffix == ".npz" else shape.to_csv(out)
    tip_mm = shape.tip * 1e3
    print(
        format_table(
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
    p.set_defaults(
        func=_run_generate,
        outputs=lambda args: [("--out", args.out, "folder")],
        interrupted=_generate_interrupted,
    )


def _generate_interrupted(args: argparse.Namespace) -> str:
    """What an interrupted ``generate`` kept: the finished shards in ``--out``."""
    from .scenario import load_scenario

    n = args.n_samples if args.n_samples is not None else load_scenario(args.scenario).n_samples
    total = math.ceil(n / args.shard_size) if n > 0 and args.shard_size > 0 else 0
    kept = len(list((Path(args.out) / "shards").glob("shard-*.npz")))
    return (
        f"{min(kept, total)} of {total} shards ({args.shard_size} samples each) kept in "
        f"{args.out}; run the same command again to resume"
    )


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
        format_table(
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
    add_compile_command,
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
    """Entry point of the ``ctcr-est`` console script; returns the exit code.

    0 ok, 1 a solver or data failure (an unreadable or unwritable file, an unexpected internal
    error), 2 a usage or configuration error, 130 interrupted. A failure is one line on stderr;
    with ``--verbose`` the traceback comes before it.
    """
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else argv))
    level = logging.DEBUG if args.verbose else logging.WARNING
    handler = logging.StreamHandler(sys.stderr)
    # on the handler too: libraries that set their own loggers' level (Dask's scheduler and
    # workers log at INFO) reach it by propagation, past the root logger's level
    handler.setLevel(level)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s",
                        handlers=[handler])  # fmt: skip
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    args.progress = not args.quiet and sys.stderr.isatty()
    global _GUARD
    with _InterruptGuard() as guard:
        _GUARD = guard
        try:
            code = _run(args, guard)
        finally:
            _GUARD = None
        if code == EXIT_INTERRUPTED:  # also when no SIGINT reached the handler
            guard.stop_children()
    return code


def _run(args: argparse.Namespace, guard: _InterruptGuard) -> int:
    """The command, every failure mapped to one line and its exit code."""
    try:
        return _dispatch(args)
    except KeyboardInterrupt:
        guard.acknowledge()
        return _fail(args, f"interrupted: {_kept(args)}", EXIT_INTERRUPTED)
    except BrokenPipeError:  # stdout closed early (`ctcr-est ... | head`): nothing to say
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_FAILURE
    except Exception as err:
        if _interrupted(err):  # a KeyboardInterrupt that a C extension (CasADi) wrapped
            guard.acknowledge()
            return _fail(args, f"interrupted: {_kept(args)}", EXIT_INTERRUPTED)
        return _report(args, err)


def _report(args: argparse.Namespace, err: Exception) -> int:
    """One line for ``err`` and its exit code (see :func:`main`)."""
    if isinstance(err, (ConfigurationError, LoadError)):
        return _fail(args, str(err), EXIT_USAGE)
    if isinstance(err, CtcrError):
        return _fail(args, str(err), EXIT_FAILURE)
    if isinstance(err, ImportError):  # an optional extra that is not installed
        hint = (
            " (an optional dependency is missing)" if isinstance(err, ModuleNotFoundError) else ""
        )
        return _fail(args, f"{_one_line(err)}{hint}", EXIT_USAGE)
    if isinstance(err, OSError):
        where = f": {err.filename!s}" if err.filename is not None else ""
        return _fail(args, f"{_one_line(err.strerror or err)}{where}", EXIT_FAILURE)
    if isinstance(err, MemoryError):
        return _fail(args, "out of memory", EXIT_FAILURE)
    return _fail(
        args,
        f"internal error: {type(err).__name__}: {_one_line(err)} (run with --verbose for the "
        "traceback)",
        EXIT_FAILURE,
    )


def _interrupted(err: BaseException) -> bool:
    """Whether ``err`` was caused by a KeyboardInterrupt (CasADi's ``SystemError: ...
    returned a result with an exception set`` has it as its cause)."""
    seen: set[int] = set()
    cause: BaseException | None = err
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return True
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return False


def _dispatch(args: argparse.Namespace) -> int:
    """Check every output of the command, then run it."""
    outputs = getattr(args, "outputs", None)
    for option, path, kind in outputs(args) if outputs is not None else ():
        check_output(option, path, kind)
    if getattr(args, "compile", None) is not None:  # estimate, track: --compile
        from solvers import compiled

        compiled.configure(mode=args.compile)
    return int(args.func(args))


def _kept(args: argparse.Namespace) -> str:
    """What an interrupted command kept (its ``interrupted`` hook), or that nothing was."""
    hook = getattr(args, "interrupted", None)
    if hook is not None:
        try:
            return str(hook(args))
        except Exception:  # the note must not fail the exit
            log.debug("the interrupted note failed", exc_info=True)
    return "nothing was kept; run the command again to start over"


def _one_line(err: object, limit: int = 300) -> str:
    """``str(err)`` on one line, at most ``limit`` characters."""
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _fail(args: argparse.Namespace, message: str, code: int) -> int:
    """The failure's line on stderr, after the traceback with ``--verbose``."""
    if args.verbose:
        traceback.print_exc(file=sys.stderr)
    print(f"ctcr-est {args.command}: {message}", file=sys.stderr)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

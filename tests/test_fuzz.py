"""A fuzz suite over every public entry point (issue #15).

Each property draws inputs far outside what a careful user passes (NaN, inf, 1e300, negative
and zero sizes, wrong shapes and types, complex numbers, strings, millimetres, reversed
markers, mutated files) next to valid ones, and asserts one thing: the call returns a finite,
sensible result or raises a :class:`ctcr_est.CtcrError`, within its budget. Any other
exception, a NaN or inf in a result, a numpy floating-point warning or a call over its budget
fails, and hypothesis shrinks it to a minimal example.

Two profiles: the default run draws a few hundred examples in all (``fast``); ``pytest -m slow
tests/test_fuzz.py`` draws more than 10,000 (``slow``). The examples actually run are counted
and printed at the end of the module (``-s`` shows them). Deterministic: hypothesis derandomised,
no example database.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import tempfile
import time
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import make_nitinol_3tube
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ctcr_est as ce
from ctcr_est.cli import main as cli_main
from solvers.inverse import InverseOptions

PROFILES = [
    pytest.param("fast", id="fast"),
    pytest.param("slow", id="slow", marks=pytest.mark.slow),
]
RUN: Counter[str] = Counter()  # examples run per property
REFUSED: Counter[str] = Counter()  # calls that raised a CtcrError, per property
_CURRENT = [""]  # the property running (outcome() counts its refusals)

# Every call of the fuzz must end within this many seconds (the goal is 30 s for the
# default budgets; the properties pass smaller budgets where they exercise the solvers).
CALL_LIMIT_S = 30.0


@pytest.fixture(scope="module", autouse=True)
def _report() -> Iterator[None]:
    yield
    if RUN:
        lines = ", ".join(f"{k} {v} ({REFUSED[k]} refused)" for k, v in sorted(RUN.items()))
        print(f"\nfuzz examples run: {sum(RUN.values())}: {lines}")


def fuzz(profile: str, name: str, fast: int, slow: int, strategy: Any, check: Callable) -> None:
    """Run ``check`` on ``fast`` or ``slow`` examples drawn from ``strategy``."""

    @settings(
        max_examples=fast if profile == "fast" else slow,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def prop(case: Any) -> None:
        RUN[name] += 1
        _CURRENT[0] = name
        check(case)

    prop()


class _Hang(Exception):
    pass


@contextlib.contextmanager
def _alarm(seconds: float) -> Iterator[None]:
    """Interrupt a call that runs past ``seconds`` (a hang is a failure, not a stuck suite)."""

    def on_alarm(signum: int, frame: Any) -> None:
        raise _Hang(f"call ran past {seconds:.0f} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def outcome(call: Callable[[], Any], budget_s: float = CALL_LIMIT_S) -> Any:
    """``call()``'s result, or None when it raised a CtcrError; anything else fails.

    numpy floating-point warnings (overflow, invalid value, a complex number cast to real) are
    errors here: they are how a NaN or a silently truncated input starts.
    """
    start = time.perf_counter()
    with _alarm(budget_s + 5.0), warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        warnings.simplefilter("error", np.exceptions.ComplexWarning)
        try:
            result = call()
        except ce.CtcrError:
            REFUSED[_CURRENT[0]] += 1
            result = None
    elapsed = time.perf_counter() - start
    assert elapsed <= budget_s, f"call took {elapsed:.1f} s, budget {budget_s} s"
    return result


def finite(*arrays: Any) -> None:
    for a in arrays:
        if a is not None:
            arr = np.asarray(a, dtype=float)
            assert np.isfinite(arr).all(), f"non-finite values in a result: {arr}"


# ------------------------------------------------------------------------------ strategies
def wild_floats() -> st.SearchStrategy[float]:
    """Finite and non-finite floats of every magnitude, and the usual suspects."""
    return st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 1e300, 1e15, 1e-15, 0.1, 1.0, 1e3]),
    )


def wild_values() -> st.SearchStrategy[Any]:
    """Anything a config value might be by mistake."""
    return st.one_of(
        wild_floats(),
        st.integers(-(10**20), 10**20),
        st.booleans(),
        st.none(),
        st.text(max_size=5),
        st.lists(st.floats(-1.0, 1.0), max_size=3),
        st.complex_numbers(max_magnitude=10.0),
    )


ROBOTS: dict[int, ce.Robot] = {}


def robot_of(m: int) -> ce.Robot:
    """Robots of 1-4 tubes, built once (solves reuse their collocation models)."""
    if m not in ROBOTS:
        if m == 1:
            ROBOTS[m] = ce.load_robot("rod")
        elif m == 2:
            ROBOTS[m] = ce.load_robot("paper_2tube")
        elif m == 3:
            ROBOTS[m] = make_nitinol_3tube()
        else:
            inner = ce.load_robot("paper_2tube").tubes
            outer = (
                ce.Tube(L_s=0.05, L_c=0.06, kappa=6.0, d_out=0.0045, d_in=0.003, E=50e9, nu=0.33),
                ce.Tube(L_s=0.03, L_c=0.05, kappa=4.0, d_out=0.006, d_in=0.0047, E=50e9, nu=0.33),
            )
            wide = (inner[0], ce.Tube(**{**inner[1].to_dict(), "d_in": 0.0026, "d_out": 0.0029}))
            ROBOTS[m] = ce.Robot(tubes=wide + outer, name="four_tube")
    return ROBOTS[m]


@st.composite
def configurations(draw: st.DrawFn, m: int, valid_bias: float = 0.8) -> Any:
    """Mostly nested configurations of ``robot_of(m)``, sometimes anything."""
    robot = robot_of(m)
    if draw(st.floats(0, 1)) > valid_bias:
        return draw(
            st.one_of(
                st.lists(wild_floats(), min_size=0, max_size=2 * m + 2),
                wild_values(),
                st.builds(lambda a, b: (a, b), wild_values(), wild_values()),
            )
        )
    alpha = [draw(st.floats(-10.0, 10.0)) for _ in range(m)]
    lengths = [t.L for t in robot.tubes]
    beta = [0.0] * m
    # from the outermost tube inwards: each inner tube starts behind its outer one and ends
    # beyond it, and is retracted by at most 60 % of its length
    for i in range(m - 1, -1, -1):
        if i == m - 1:
            lo, hi = -0.6 * lengths[i], 0.0
        else:
            hi = beta[i + 1]
            lo = max(beta[i + 1] + lengths[i + 1] - lengths[i], hi - 0.6 * lengths[i])
        beta[i] = draw(st.floats(min(lo, hi), hi))
    if draw(st.booleans()):
        return [*alpha, *beta]  # the flat (2m,) form
    return ce.Configuration(tuple(alpha), tuple(beta))


@st.composite
def loads_for(draw: st.DrawFn, S: float) -> Any:
    n = draw(st.integers(0, 3))
    scale = draw(st.sampled_from([1e-3, 1.0, 30.0, 1e3, 1e6]))
    if draw(st.floats(0, 1)) < 0.1:
        return {k: draw(st.lists(wild_floats(), max_size=3)) for k in ("ax", "ay", "mu", "c")}
    return {
        "ax": [scale * draw(st.floats(-1, 1)) for _ in range(n)],
        "ay": [scale * draw(st.floats(-1, 1)) for _ in range(n)],
        "mu": [S * draw(st.floats(0.05, 0.95)) for _ in range(n)],
        "c": [draw(st.sampled_from([1.0, 100.0, 1000.0, 1e5])) for _ in range(n)],
    }


# ------------------------------------------------------------------------------ domain types
TUBE_FIELDS = ("L_s", "L_c", "kappa", "d_out", "d_in", "E", "nu", "G")


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_robot_from_dict(profile: str) -> None:
    base = ce.load_robot("paper_2tube").to_dict()

    @st.composite
    def robot_dicts(draw: st.DrawFn) -> Any:
        data = {"name": draw(st.one_of(st.text(max_size=4), wild_values())),
                "tube": [dict(t) for t in base["tube"]]}  # fmt: skip
        for _ in range(draw(st.integers(0, 3))):
            tube = data["tube"][draw(st.integers(0, 1))]
            key = draw(st.sampled_from(TUBE_FIELDS + ("extra",)))
            if draw(st.booleans()) and isinstance(tube.get(key), float):
                tube[key] = tube[key] * draw(st.floats(0.3, 3.0))  # plausible, maybe not nested
            else:
                tube[key] = draw(wild_values())
        if draw(st.floats(0, 1)) < 0.05:
            return draw(wild_values())
        return data

    def check(data: Any) -> None:
        robot = outcome(lambda: ce.Robot.from_dict(data))
        if robot is not None:
            finite(robot.bending_stiffness, robot.torsional_stiffness, robot.kappa)
            assert (robot.bending_stiffness > 0).all() and (robot.torsional_stiffness > 0).all()

    fuzz(profile, "robot", 100, 2000, robot_dicts(), check)


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_configuration(profile: str) -> None:
    robot = robot_of(2)

    def check(q: Any) -> None:
        def make() -> ce.Configuration:
            if isinstance(q, tuple) and len(q) == 2:
                qc = ce.Configuration(*q)
            else:
                qc = ce.Configuration.coerce(q)
            robot.check_configuration(qc)
            return qc

        qc = outcome(make)
        if qc is not None:
            finite(qc.as_vector())
            assert 0 < robot.length(qc) <= max(t.L for t in robot.tubes) + 1e-12

    fuzz(profile, "configuration", 100, 2000, configurations(2, valid_bias=0.5), check)


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_loads(profile: str) -> None:
    def check(spec: Any) -> None:
        loads = outcome(lambda: ce.GaussianLoads(**spec))
        if loads is not None:
            finite(loads.profile(np.linspace(0.0, 0.2, 50)), loads.to_vector())

    strategy = st.one_of(
        loads_for(0.185),
        st.fixed_dictionaries({k: st.lists(wild_values(), max_size=3) for k in ("ax", "mu")}),
    )
    fuzz(profile, "loads", 100, 2000, strategy, check)


# ------------------------------------------------------------------------------ forward model
@st.composite
def forward_problems(draw: st.DrawFn) -> tuple[int, Any, Any, str]:
    m = draw(st.integers(1, 4))
    q = draw(configurations(m, valid_bias=0.9))
    try:
        S = robot_of(m).length(ce.Configuration.coerce(q))
    except (ce.CtcrError, TypeError):
        S = 0.1
    method = draw(st.sampled_from(["collocation"] * 4 + ["shooting"]))
    return m, q, draw(loads_for(S)), method


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_solve_shape(profile: str) -> None:
    """1-4 tubes, any configuration and load: a finite shape or a CtcrError within budget."""

    def check(case: tuple[int, Any, Any, str]) -> None:
        m, q, loads, method = case
        budget = 2.0 if method == "shooting" else 3.0
        opts = {"max_time_s": budget}
        shape = outcome(
            lambda: ce.solve_shape(robot_of(m), q, loads, method=method, **opts),
            budget_s=budget + 8.0,  # + building a model for a new topology
        )
        if shape is not None:
            finite(shape.p, shape.R, shape.n, shape.m)
            assert np.linalg.norm(shape.p, axis=1).max() <= shape.length * (1 + 1e-6)

    fuzz(profile, "solve_shape", 20, 400, forward_problems(), check)


# ------------------------------------------------------------------------------ estimators
PAPER_Q = ce.Configuration((0.3, 0.9), (-0.01, 0.0))
ESTIMATORS: dict[str, ce.Estimator] = {}


def estimator(mode: str) -> ce.Estimator:
    if mode not in ESTIMATORS:
        options = ce.EstimatorOptions(max_time_s=5.0)
        inverse = InverseOptions(max_time_s=5.0, max_iter=100) if mode == "ipopt" else None
        ESTIMATORS[mode] = ce.Estimator.pretrained(
            mode=mode, options=options, inverse_options=inverse
        )
    return ESTIMATORS[mode]


MARKERS: dict[str, np.ndarray] = {}


def true_markers() -> np.ndarray:
    """12 markers of the paper robot at PAPER_Q under a 0.5 N/m load, (12, 3) m."""
    if "m" not in MARKERS:
        shape = ce.solve_shape(
            robot_of(2), PAPER_Q, ce.GaussianLoads(ax=[0.5], ay=[-0.2], mu=[0.1], c=[1000.0])
        )
        MARKERS["m"] = shape.position(np.linspace(0.0, shape.length, 13)[1:])
    return MARKERS["m"]


@st.composite
def marker_inputs(draw: st.DrawFn) -> Any:
    """The true markers, mutated: units, offsets, order, NaN/inf entries, shapes, types."""
    y = true_markers().copy()
    kind = draw(st.sampled_from([
        "noise", "noise", "scale", "offset", "reverse", "nan_rows", "entry", "rows", "complex",
        "shape", "object", "list",
    ]))  # fmt: skip
    if kind == "noise":
        return y + draw(st.sampled_from([0.0, 1e-5, 1e-4, 1e-3])) * np.random.default_rng(
            draw(st.integers(0, 1000))
        ).normal(size=y.shape)
    if kind == "scale":
        return y * draw(st.sampled_from([1e3, 1e2, 1e-3, -1.0, 0.0, 1e200, 1e-300]))
    if kind == "offset":
        return y + np.asarray([draw(st.floats(-0.5, 0.5)) for _ in range(3)])
    if kind == "reverse":
        return y[::-1].copy()
    if kind == "nan_rows":
        rows = draw(st.lists(st.integers(0, 11), max_size=12, unique=True))
        y[rows] = np.nan
        return y
    if kind == "entry":
        y[draw(st.integers(0, 11)), draw(st.integers(0, 2))] = draw(wild_floats())
        return y
    if kind == "rows":
        k = draw(st.integers(0, 30))
        return np.resize(y, (k, 3))
    if kind == "complex":
        return y.astype(complex) * draw(st.sampled_from([1, 1j, 1 + 1e-9j]))
    if kind == "shape":
        return np.zeros(draw(st.lists(st.integers(0, 4), max_size=4)))
    if kind == "object":
        return np.array([["a", 1, None]] * 12, dtype=object)
    return y.tolist()


@st.composite
def estimate_cases(draw: st.DrawFn) -> tuple[Any, Any]:
    q = PAPER_Q if draw(st.floats(0, 1)) < 0.8 else draw(configurations(2, valid_bias=0.5))
    return draw(marker_inputs()), q


def check_estimate(est: ce.ForceEstimate) -> None:
    assert est.f_body.shape == (50, 2) and est.f_world.shape == (50, 3)
    finite(est.s, est.f_body, est.f_world, est.f_body_std)
    if est.loads is not None:
        finite(est.loads.to_vector())


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize(("mode", "fast", "slow"), [("ddca", 60, 1500), ("hybrid", 5, 150),
                                                    ("ipopt", 5, 150)])  # fmt: skip
def test_fuzz_estimate(profile: str, mode: str, fast: int, slow: int) -> None:
    est = estimator(mode)
    budget = CALL_LIMIT_S if mode == "ddca" else 5.0 + 10.0  # + building an NLP

    def check(case: tuple[Any, Any]) -> None:
        markers, q = case
        result = outcome(lambda: est.estimate(markers, q), budget_s=budget)
        if result is not None:
            check_estimate(result)

    fuzz(profile, f"estimate_{mode}", fast, slow, estimate_cases(), check)


@st.composite
def inverse_cases(draw: st.DrawFn) -> tuple[int, Any, Any, Any]:
    """A forward problem of 1-4 tubes with modest loads, its markers (maybe mutated) and N."""
    m = draw(st.integers(1, 4))
    q = draw(configurations(m, valid_bias=1.0))
    qc = ce.Configuration.coerce(q)
    S = robot_of(m).length(qc)
    n = draw(st.integers(1, 2))
    scale = float(robot_of(m).bending_stiffness.sum()) / S**3  # loads of order EI / S^3
    loads = ce.GaussianLoads(
        ax=[scale * draw(st.floats(-1, 1)) for _ in range(n)],
        ay=[scale * draw(st.floats(-1, 1)) for _ in range(n)],
        mu=[S * draw(st.floats(0.1, 0.9)) for _ in range(n)],
        c=[100.0 / S**2] * n,
    )
    K = draw(st.integers(1, 14))
    mutate = draw(st.sampled_from(["none", "none", "noise", "nan_row", "scale", "reverse"]))
    return m, qc, (loads, K, mutate), draw(st.sampled_from([None, 1, 2, 3]))


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_estimate_loads_any_robot(profile: str) -> None:
    """Ipopt on 1-4 tube robots: finite loads or a CtcrError within its budget."""
    from solvers.inverse import estimate_loads

    def check(case: tuple[int, Any, Any, Any]) -> None:
        m, q, (loads, K, mutate), n = case
        robot = robot_of(m)
        shape = outcome(lambda: ce.solve_shape(robot, q, loads, max_time_s=3.0), budget_s=11.0)
        if shape is None:
            return
        y = shape.position(np.linspace(0.0, shape.length, K + 1)[1:])
        if mutate == "noise":
            y = y + 1e-4 * np.random.default_rng(K).normal(size=y.shape)
        elif mutate == "nan_row":
            y[K // 2] = np.nan
        elif mutate == "scale":
            y = y * 1000.0
        elif mutate == "reverse":
            y = y[::-1].copy()
        opts = InverseOptions(
            max_time_s=5.0,
            c=float(loads.c[0]),
            amplitude_max=3.0 * max(1.0, float(np.abs(loads.ax + loads.ay).max())),
        )
        est = outcome(lambda: estimate_loads(robot, q, y, n, options=opts), budget_s=5.0 + 15.0)
        if est is not None:
            check_estimate(est)

    fuzz(profile, "estimate_loads", 5, 150, inverse_cases(), check)


@st.composite
def batch_cases(draw: st.DrawFn) -> tuple[Any, Any]:
    n = draw(st.integers(0, 4))
    frames = [draw(marker_inputs()) for _ in range(n)]
    try:
        markers: Any = np.stack([np.asarray(f) for f in frames]) if n else np.zeros((0, 12, 3))
    except ValueError:
        markers = frames  # ragged
    q = draw(st.sampled_from(["one", "list", "array", "wild"]))
    if q == "one":
        return markers, PAPER_Q
    if q == "list":
        return markers, [PAPER_Q] * draw(st.integers(0, 5))
    if q == "array":
        return markers, np.tile(PAPER_Q.as_vector(), (draw(st.integers(0, 5)), 1))
    return markers, draw(configurations(2, valid_bias=0.3))


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_estimate_batch(profile: str) -> None:
    est = estimator("ddca")

    def check(case: tuple[Any, Any]) -> None:
        markers, q = case
        results = outcome(lambda: est.estimate_batch(markers, q))
        if results is not None:
            for r in results:
                check_estimate(r)

    fuzz(profile, "estimate_batch", 30, 500, batch_cases(), check)


# ------------------------------------------------------------------------------ tracker
@st.composite
def recordings(draw: st.DrawFn) -> tuple[Any, Any]:
    T = draw(st.integers(1, 12))
    frames = np.repeat(true_markers()[None], T, axis=0)
    frames = frames + 1e-4 * np.random.default_rng(draw(st.integers(0, 99))).normal(
        size=frames.shape
    )
    kind = draw(st.sampled_from(["ok", "missing", "K", "scale", "entry", "times"]))
    times = np.arange(T) / 120.0
    if kind == "missing":
        frames[np.random.default_rng(T).random(frames.shape[:2]) < draw(st.floats(0, 1))] = np.nan
    elif kind == "K":
        frames = frames[:, : draw(st.integers(0, 11))]
    elif kind == "scale":
        frames = frames * draw(st.sampled_from([1e3, 1e-3, 1e300]))
    elif kind == "entry":
        frames[draw(st.integers(0, T - 1)), draw(st.integers(0, 11)), 0] = draw(wild_floats())
    elif kind == "times":
        times = np.asarray([draw(wild_floats()) for _ in range(T)])
    q = PAPER_Q if draw(st.floats(0, 1)) < 0.8 else draw(configurations(2, valid_bias=0.3))
    return (times, frames), q


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_tracker(profile: str) -> None:
    tracker = ce.ForceTracker(estimator("ddca"))

    def check(case: tuple[Any, Any]) -> None:
        (times, frames), q = case

        def run() -> ce.TrackedProfile:
            traj = ce.MarkerTrajectory(
                times=times, positions=frames,
                labels=tuple(f"M{i}" for i in range(frames.shape[1])),
            )  # fmt: skip
            return tracker.run(traj, q)

        out = outcome(run)
        if out is not None:
            finite(out.mean, out.std, out.f_world)
            assert out.mean.shape == (len(times), 50, 2)

    fuzz(profile, "tracker", 10, 200, recordings(), check)


# ------------------------------------------------------------------------------ readers
def _motive_text(rows: int = 6, k: int = 3) -> str:
    head = (
        "Format Version,1.23,Take Name,t,Capture Frame Rate,120.000000,Export Frame Rate,"
        f"120.000000,Total Exported Frames,{rows},Rotation Type,Quaternion,Length Units,Meters,"
        "Coordinate Space,Global\n\n"
    )
    names = [f"Robot:M{i}" for i in range(k)]
    cols = {
        "Type": ["Marker"] * (3 * k),
        "Name": [n for n in names for _ in range(3)],
        "ID": [f"id{i}" for i in range(k) for _ in range(3)],
    }
    lines = [",".join(["", key, *vals]) for key, vals in cols.items()]
    lines.append(",".join(["", "", *["Position"] * (3 * k)]))
    lines.append(",".join(["Frame", "Time (Seconds)", *["X", "Y", "Z"] * k]))
    for f in range(rows):
        vals = [f"{0.01 * (i + 1):.6f}" if a == 2 else "0.000100" for i in range(k)
                for a in range(3)]  # fmt: skip
        lines.append(",".join([str(f), f"{f / 120:.6f}", *vals]))
    return head + "\n".join(lines) + "\n"


@st.composite
def mutated_bytes(draw: st.DrawFn, base: bytes) -> bytes:
    data = bytearray(base)
    for _ in range(draw(st.sampled_from([0, 0, 1, 1, 2, 3, 6]))):
        op = draw(st.sampled_from(["digit", "digit", "flip", "cut", "insert", "delete"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if op == "digit":  # a plausible change: one digit for another
            digits = [j for j in range(len(data)) if chr(data[j]).isdigit()]
            if digits:
                data[digits[i % len(digits)]] = draw(st.sampled_from(list(b"0123456789")))
        elif op == "flip":
            data[i] = draw(st.sampled_from(list(b",.\n\r-eE0123456789 \x00\xffnaNi")))
        elif op == "cut":
            del data[i:]
        elif op == "insert":
            data[i:i] = draw(st.sampled_from([b",", b"\n", b"1e999", b"nan", b",,,", b'"', b"1,2"]))
        else:
            del data[i : i + draw(st.integers(1, 40))]
    return bytes(data)


def _in_tmp(data: bytes, suffix: str) -> Path:
    fd, name = tempfile.mkstemp(suffix=suffix)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    return Path(name)


def reader_check(suffix: str) -> Callable[[bytes], None]:
    """The property of a marker reader: the bytes as a ``suffix`` file through ``read_markers``
    give a well-formed trajectory or a CtcrError."""

    def check(data: bytes) -> None:
        path = _in_tmp(data, suffix)
        try:
            traj = outcome(lambda: ce.read_markers(path))
            if traj is not None:
                check_trajectory(traj)
        finally:
            path.unlink()

    return check


def check_trajectory(traj: ce.MarkerTrajectory) -> None:
    assert traj.positions.ndim == 3 and traj.positions.shape[2] == 3
    finite(traj.times)
    pos = traj.positions[np.isfinite(traj.positions).all(axis=-1)]
    finite(pos)  # entries are finite or whole rows NaN
    assert len(traj.times) == traj.positions.shape[0]


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_read_motive_csv(profile: str) -> None:
    base = _motive_text().encode()

    fuzz(profile, "read_motive_csv", 30, 600, mutated_bytes(base), reader_check(".csv"))


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_read_markers_npz(profile: str) -> None:
    @st.composite
    def npz_files(draw: st.DrawFn) -> bytes:
        arrays: dict[str, Any] = {}
        T = draw(st.integers(0, 5))
        K = draw(st.integers(0, 4))
        if draw(st.floats(0, 1)) < 0.8:
            wild = draw(st.floats(0, 1)) < 0.3
            arrays["times"] = np.asarray(
                [draw(wild_floats()) if wild else t / 100 for t in range(T)]
            )
        if draw(st.floats(0, 1)) < 0.9:
            pos = np.full((T, K, 3), 0.01) if draw(st.floats(0, 1)) < 0.8 else np.zeros((T, K))
            if pos.size and draw(st.floats(0, 1)) < 0.3:
                pos.reshape(-1)[draw(st.integers(0, pos.size - 1))] = draw(wild_floats())
            arrays["positions"] = pos
        if draw(st.booleans()):
            arrays["labels"] = np.asarray([f"L{i}" for i in range(draw(st.integers(0, 5)))])
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        raw = buf.getvalue()
        return draw(mutated_bytes(raw)) if draw(st.floats(0, 1)) < 0.3 else raw

    fuzz(profile, "read_markers_npz", 20, 300, npz_files(), reader_check(".npz"))


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_read_c3d(profile: str) -> None:
    """Random bytes as a .c3d: a CtcrError (a missing extra, a malformed file), never a crash."""

    strategy = st.one_of(st.binary(max_size=600), mutated_bytes(b"\x02\x50" + b"\x00" * 510))
    fuzz(profile, "read_c3d", 10, 200, strategy, reader_check(".c3d"))


# ------------------------------------------------------------------------------ checkpoints
CHECKPOINT: dict[str, bytes] = {}


def small_checkpoint() -> bytes:
    """A tiny DDCA checkpoint's bytes (5 markers, 2 cascades), trained once."""
    if "b" not in CHECKPOINT:
        from test_learn_checkpoint import make_data

        from learn import NetworkOptions, TrainingOptions, save_checkpoint, train_ddca

        model = train_ddca(
            [make_data(60, 1), make_data(60, 2)],
            robot=robot_of(2),
            mode="transfer_opt",
            network=NetworkOptions(hidden=8, max_cascades=2),
            training=TrainingOptions(max_epochs=2, batch_size=32, progress=False, num_threads=1),
            marker_layout={"K": 5, "rule": "uniform", "s": [0.02, 0.04, 0.06, 0.08, 0.1]},
            scenario={"name": "scenario1", "peaks": [1, 2]},
        )
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "m.safetensors"
            save_checkpoint(model, path)
            CHECKPOINT["b"] = path.read_bytes()
    return CHECKPOINT["b"]


@st.composite
def checkpoint_mutations(draw: st.DrawFn) -> bytes:
    data = bytearray(small_checkpoint())
    n_header = int.from_bytes(data[:8], "little")
    kind = draw(st.sampled_from(["none", "tensor", "header", "cut", "bytes"]))
    if kind == "none":
        return bytes(data)
    if kind == "tensor":  # overwrite 8 bytes of tensor data (a NaN, a huge value, noise)
        i = draw(st.integers(8 + n_header, len(data) - 8))
        data[i : i + 8] = draw(st.sampled_from([
            np.float32(np.nan).tobytes() * 2, np.float32(1e38).tobytes() * 2, b"\x00" * 8,
            np.float64(np.inf).tobytes(),
        ]))  # fmt: skip
    elif kind == "header":
        i = draw(st.integers(8, 8 + n_header - 1))
        data[i] = draw(st.sampled_from(list(b'{}[]",:0123456789aZ \x00')))
    elif kind == "cut":
        del data[draw(st.integers(0, len(data) - 1)) :]
    else:
        return draw(st.binary(max_size=64))
    return bytes(data)


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_checkpoint_load(profile: str) -> None:
    y = true_markers()[[2, 5, 7, 9, 11]]

    def check(data: bytes) -> None:
        path = _in_tmp(data, ".safetensors")
        try:
            est = outcome(lambda: ce.Estimator.load(path, mode="ddca"))
            if est is not None:
                result = outcome(lambda: est.estimate(y, PAPER_Q))
                if result is not None:
                    check_estimate(result)
        finally:
            path.unlink()

    fuzz(profile, "checkpoint", 10, 200, checkpoint_mutations(), check)


# ------------------------------------------------------------------------------ datasets
DATASET: dict[str, Path] = {}


def small_dataset() -> Path:
    """A tiny generated dataset (3 samples, one shard), generated once."""
    if "d" not in DATASET:
        root = Path(tempfile.mkdtemp(prefix="ctcr-fuzz-ds-"))
        ce.generate_dataset("paper_2tube", "scenario1", n=3, seed=5, out=root / "ds",
                            progress=False)  # fmt: skip
        DATASET["d"] = root / "ds"
    return DATASET["d"]


@st.composite
def dataset_mutations(draw: st.DrawFn) -> tuple[str, Any]:
    kind = draw(st.sampled_from(["none", "manifest", "shard_bytes", "shard_array"]))
    if kind == "none":
        return kind, None
    if kind == "manifest":
        return kind, draw(st.one_of(
            st.sampled_from(["[]", '{"shards": "x"}', "{}", "null", "", "{"]),
            st.binary(max_size=40).map(lambda b: b.decode("latin-1")),
        ))  # fmt: skip
    if kind == "shard_bytes":
        return kind, draw(st.integers(0, 10**9))
    return kind, (
        draw(st.sampled_from(["markers", "q", "f_body", "f_world", "loads", "s_markers"])),
        draw(st.sampled_from(["nan", "scale", "drop_row", "drop", "K5"])),
    )


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_load_dataset(profile: str, tmp_path: Path) -> None:
    import shutil

    src = small_dataset()

    def check(case: tuple[str, Any]) -> None:
        kind, what = case
        root = Path(tempfile.mkdtemp(dir=tmp_path))
        ds = root / "ds"
        shutil.copytree(src, ds)
        shard = sorted((ds / "shards").glob("*.npz"))[0]
        if kind == "none":
            pass
        elif kind == "manifest":
            (ds / "manifest.json").write_text(what)
        elif kind == "shard_bytes":
            raw = bytearray(shard.read_bytes())
            i = what % len(raw)
            raw[i] = (raw[i] + 1) % 256
            shard.write_bytes(bytes(raw))
        else:
            name, op = what
            with np.load(shard) as z:
                arrays = {k: z[k] for k in z.files}
            a = arrays[name].astype(float) if name != "s_markers" else arrays[name]
            if op == "nan":
                a = a.copy()
                a.reshape(-1)[0] = np.nan
            elif op == "scale":
                a = a * 1000.0
            elif op == "drop_row":
                a = a[:-1]
            elif op == "K5" and a.ndim >= 2:
                a = a[:, :5]
            if op == "drop":
                arrays.pop(name)
            else:
                arrays[name] = a
            np.savez(shard, **arrays)
        data = outcome(lambda: ce.load_dataset(ds))
        if data is not None:
            finite(data.q, data.f_body)
            assert data.markers.shape[0] == data.q.shape[0] == data.f_body.shape[0]
        shutil.rmtree(root)

    fuzz(profile, "dataset", 10, 200, dataset_mutations(), check)


# ------------------------------------------------------------------------------ CLI
@st.composite
def cli_argvs(draw: st.DrawFn) -> list[str]:
    value = st.one_of(
        st.sampled_from(["0", "-1", "nan", "inf", "1e300", "0.3,0.9", "-0.01,0", "a,b", "",
                         "0.1,0,0.05,1000", "1e9,0,0.05,1000", "paper_2tube", "rod", "nope",
                         "/proc/x.csv", "/nonexistent/dir/x.csv", "3", "1,2,3,4,5"]),
        st.text(max_size=6),
    )  # fmt: skip
    cmd = draw(st.sampled_from(["simulate", "estimate", "simulate", "track", "bogus"]))
    options = {
        "simulate": ["--robot", "--alpha", "--beta", "--load", "--tip-force", "--tip-moment",
                     "--method", "--n-points"],
        "estimate": ["--robot", "--alpha", "--beta", "--markers", "--mode", "--n-loads",
                     "--frame", "--s-markers"],
        "track": ["--alpha", "--beta", "--mode", "--gate", "--labels", "--process-noise",
                  "--register", "--q-log"],
        "bogus": ["--x"],
    }[cmd]  # fmt: skip
    argv = [cmd]
    for _ in range(draw(st.integers(0, 4))):
        argv += [draw(st.sampled_from(options)), draw(value)]
    return argv


@pytest.mark.parametrize("profile", PROFILES)
def test_fuzz_cli(profile: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    markers = tmp_path / "m.npz"
    np.savez(markers, markers=true_markers())
    recording = tmp_path / "rec.npz"
    np.savez(recording, times=np.arange(5) / 120.0, positions=np.repeat(true_markers()[None], 5, 0))

    def check(argv: list[str]) -> None:
        argv = [a if a != "FILE" else str(markers) for a in argv]
        if argv[0] == "simulate":
            argv += ["--out", str(tmp_path / "shape.csv")]
        if argv[0] == "estimate":
            argv += ["--pretrained", "paper_2tube"]
            if "--markers" not in argv:
                argv += ["--markers", str(markers), "--mode", "ddca"]
        if argv[0] == "track":
            argv = [argv[0], str(recording), *argv[1:], "--out", str(tmp_path / "t.npz")]

        def run() -> int:
            try:
                return cli_main(["--quiet", *argv])
            except SystemExit as stop:  # argparse's usage errors
                return int(stop.code or 0)

        code = outcome(run, budget_s=CALL_LIMIT_S)
        err = capsys.readouterr().err
        assert code in (0, 1, 2), f"exit code {code} for {argv}"
        REFUSED["cli"] += code != 0  # counted as refused: a one-line error, exit 1 or 2
        assert "Traceback" not in err, f"{argv}: {err}"
        if code == 1:
            assert len(err.strip().splitlines()) <= 3, f"{argv}: {err}"

    fuzz(profile, "cli", 20, 300, cli_argvs(), check)

"""Generating a dataset: sampling the scenario, solving every sample with the forward model on
worker processes or a Dask cluster, writing shards atomically as they finish and resuming a
killed run from its finished shards (:func:`generate_dataset`)."""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_write_bytes, atomic_write_text
from .._parallel import dask_client, process_pool, progress_bar
from ..errors import ConfigurationError, CtcrError, DataFileError
from ..estimate import N_PROFILE
from ..robot import Robot, load_robot
from ..scenario import Scenario, load_scenario
from ..shape import body_to_world
from .reading import ShardEntry, read_shard
from .samples import FIELDS, FORMAT_VERSION, Dataset, ShardLayout

__all__ = [
    "generate_dataset",
]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------- sample solving
_WORKER: dict[str, Any] = {}


def _init_worker(robot_dict: dict[str, Any], scenario_dict: dict[str, Any], method: str) -> None:
    _WORKER["robot"] = Robot.from_dict(robot_dict)
    _WORKER["scenario"] = Scenario.from_dict(scenario_dict)
    _WORKER["method"] = method


def _solve_shard(start: int, stop: int) -> dict[str, Any]:
    """Solve samples ``start..stop-1`` with the worker's robot and scenario."""
    from ..forward import solve_shape

    robot: Robot = _WORKER["robot"]
    scenario: Scenario = _WORKER["scenario"]
    method: str = _WORKER["method"]
    m = robot.n_tubes
    K = scenario.markers.n_markers
    N = scenario.n_peaks
    rows: dict[str, list[np.ndarray]] = {name: [] for name in FIELDS}
    failures = []
    for i in range(start, stop):
        q, loads, rng = scenario.sample(robot, i)
        s_m = scenario.markers.arc_lengths(robot, q)
        noise = rng.normal(0.0, 1.0, size=(K, 3)) * scenario.marker_noise
        noise[scenario.dropout(rng)] = np.nan
        params = np.column_stack([loads.ax, loads.ay, loads.mu, loads.c]).reshape(N, 4)
        try:
            shape = solve_shape(robot, q, loads, method=method)
            clean = np.full((K, 3), np.nan)
            seen = np.isfinite(s_m)
            if seen.any():
                clean[seen] = shape.position(s_m[seen])
            S = robot.length(q)
            s_grid = np.linspace(0.0, S, N_PROFILE)
            f_body = loads.profile(s_grid)
            f_world = body_to_world(shape.frames(s_grid), f_body)
        except CtcrError as err:
            failures.append(
                {
                    "index": i,
                    "q": q.as_vector().tolist(),
                    "loads": params.tolist(),
                    "reason": f"{type(err).__name__}: {err}",
                }
            )
            continue
        values = {
            "index": np.array(i),
            "q": q.as_vector(),
            "loads": params,
            "s_markers": s_m,
            "markers_clean": clean,
            "markers": clean + noise,
            "f_body": f_body,
            "f_world": f_world,
        }
        for name in FIELDS:
            rows[name].append(values[name])
    shapes = ShardLayout(m, K, N).shapes(0)
    out: dict[str, Any] = {
        name: (np.stack(rows[name]) if rows[name] else np.zeros(shapes[name])) for name in FIELDS
    }
    out["index"] = out["index"].astype(np.int64)
    out["failures"] = failures
    out["start"], out["stop"] = start, stop
    return out


# ------------------------------------------------------------------------------------ generation
def _versions() -> dict[str, str]:
    import platform

    import casadi
    import scipy

    from .. import __version__

    out = {"ctcr_est": __version__, "numpy": np.__version__, "scipy": scipy.__version__}
    out["python"] = platform.python_version()
    out["casadi"] = str(getattr(casadi, "__version__", "unknown"))  # a hard dependency
    return out


def _key(robot: Robot, scenario: Scenario, method: str, shard_size: int) -> str:
    text = json.dumps(
        {
            "robot": robot.hash,
            "scenario": scenario.to_dict(),
            "method": method,
            "shard": shard_size,
        },
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _shard_ranges(n: int, shard_size: int) -> list[tuple[int, int]]:
    return [(a, min(a + shard_size, n)) for a in range(0, n, shard_size)]


def _shard_name(start: int, stop: int) -> str:
    return f"shard-{start:07d}-{stop:07d}.npz"


def _write_shard(folder: Path, result: dict[str, Any]) -> dict[str, Any]:
    """Write one shard atomically; its manifest entry, with the sha256 of the bytes written."""
    name = _shard_name(result["start"], result["stop"])
    arrays = {k: result[k] for k in FIELDS}
    arrays["failures_json"] = np.array(json.dumps(result["failures"]))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    data = buf.getvalue()
    atomic_write_bytes(folder / "shards" / name, data)
    return ShardEntry(
        file=f"shards/{name}",
        start=result["start"],
        stop=result["stop"],
        n_ok=int(result["index"].shape[0]),
        n_failed=len(result["failures"]),
        sha256=hashlib.sha256(data).hexdigest(),
    ).to_dict()


def generate_dataset(
    robot: Robot | str,
    scenario: Scenario | str,
    n: int | None = None,
    seed: int | None = None,
    out: str | os.PathLike[str] | None = None,
    workers: int = 1,
    *,
    n_peaks: int | None = None,
    marker_noise: float | None = None,
    method: str | None = None,
    shard_size: int = 100,
    scheduler: str | None = None,
    progress: bool = True,
) -> Dataset:
    """Generate ``n`` samples of ``scenario`` for ``robot``.

    Parameters
    ----------
    robot : Robot or str
        The robot, or a name/path for :func:`load_robot`.
    scenario : Scenario or str
        The scenario, or a name in ``configs/scenarios`` / a TOML path.
    n, seed, n_peaks, marker_noise : optional
        Override the scenario's ``n_samples``, ``seed``, ``n_peaks`` and ``marker_noise`` (m);
        ``n_peaks`` gives every sample that many Gaussians (it clears ``n_peaks_min``).
    out : path, optional
        Folder to write ``manifest.json`` and ``shards/``; without it nothing is written.
        If it holds a finished or partial run of the same command, finished shards are reused
        (a shard that fails the sha256 the old manifest records, or the shape and finiteness
        checks of :func:`load_dataset`, is recomputed); a folder holding another dataset raises
        :class:`DataFileError`.
    workers : int
        Processes (1 = this process). With ``scheduler`` unset and the extra ``cluster``
        installed, ``workers > 1`` may also be served by Dask (see ``scheduler``).
    method : str, optional
        Forward model (a ``ce.solve_shape`` method; default ``DEFAULT_METHOD``).
    shard_size : int
        Samples per shard file (does not change the data).
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://host:port``), or ``"local"`` for a
        local Dask cluster with ``workers`` processes; needs ``pip install ctcr-est[cluster]``.
    progress : bool
        Show a progress bar on stderr.

    Returns
    -------
    Dataset
    """
    robot = robot if isinstance(robot, Robot) else load_robot(robot)
    sc = _resolve_scenario(scenario, n, seed, n_peaks, marker_noise)
    method = _check_options(workers, shard_size, method)
    # validate the scenario against the robot once, with sample 0
    sc.sample(robot, 0)

    key = _key(robot, sc, method, shard_size)
    ranges = _shard_ranges(sc.n_samples, shard_size)
    folder = Path(out) if out is not None else None
    done: dict[tuple[int, int], dict[str, Any]] = {}
    layout = ShardLayout.of(robot, sc)
    if folder is not None:
        done = _resume(folder, key, layout)
    manifest = _manifest(key, robot, sc, method, shard_size, [done[r] for r in ranges if r in done])
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "manifest.json", json.dumps(manifest, indent=2))

    todo = [r for r in ranges if r not in done]
    t0 = time.perf_counter()
    results = _solve(todo, robot, sc, method, workers, scheduler, folder, done, progress)
    elapsed = time.perf_counter() - t0
    if folder is not None:  # the shards an earlier run finished (only a folder holds any)
        for rng in ranges:
            if rng in done:
                entry = done[rng]
                results[rng], _ = read_shard(
                    folder / entry["file"], layout, *rng, sha256=entry["sha256"]
                )
                results[rng]["start"], results[rng]["stop"] = rng
    parts = [results[r] for r in ranges]
    failures = [f for p in parts for f in p["failures"]]
    manifest.update(
        status="complete",
        n_samples=int(sum(p["index"].shape[0] for p in parts)),
        n_failed=len(failures),
        failures=failures,
        shards=[done[r] for r in ranges] if folder is not None else [],
        elapsed_s=elapsed,
        workers=workers,
    )
    if failures:
        log.warning(
            "%d of %d samples failed; see manifest['failures']", len(failures), sc.n_samples
        )
    if folder is not None:
        atomic_write_text(folder / "manifest.json", json.dumps(manifest, indent=2))
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in FIELDS}
    return Dataset(meta=manifest, failures=failures, **arrays)


def _resolve_scenario(
    scenario: Scenario | str,
    n: int | None,
    seed: int | None,
    n_peaks: int | None,
    marker_noise: float | None,
) -> Scenario:
    """The scenario with the overrides of :func:`generate_dataset` applied."""
    sc = load_scenario(scenario)
    changes: dict[str, Any] = {}
    if n is not None:
        changes["n_samples"] = int(n)
    if seed is not None:
        changes["seed"] = int(seed)
    if n_peaks is not None:
        changes["n_peaks"] = int(n_peaks)
        changes["n_peaks_min"] = None  # an override fixes the count (no mixed counts)
    if marker_noise is not None:
        changes["marker_noise"] = float(marker_noise)
    if changes:
        sc = sc.replace(**changes)
    return sc


def _check_options(workers: Any, shard_size: Any, method: str | None) -> str:
    """Refuse bad ``workers`` and ``shard_size``; the forward-model method (default
    ``DEFAULT_METHOD``), checked."""
    if not isinstance(workers, int) or workers < 1:
        raise ConfigurationError(f"workers must be an integer >= 1, got {workers!r}")
    if not isinstance(shard_size, int) or shard_size < 1:
        raise ConfigurationError(f"shard_size must be an integer >= 1, got {shard_size!r}")
    from ..forward import DEFAULT_METHOD, METHODS

    method = method or DEFAULT_METHOD
    if method not in METHODS:
        raise ConfigurationError(f"method must be one of {METHODS}, got {method!r}")
    return method


def _manifest(
    key: str,
    robot: Robot,
    sc: Scenario,
    method: str,
    shard_size: int,
    shards: list[dict[str, Any]],
) -> dict[str, Any]:
    """The manifest of a run in progress (``status`` ``"incomplete"``), with the entries of the
    shards already finished."""
    return {
        "format": "ctcr-est-dataset",
        "format_version": FORMAT_VERSION,
        "key": key,
        "status": "incomplete",
        "scenario": sc.to_dict(),
        "robot": robot.to_dict(),
        "robot_hash": robot.hash,
        "method": method,
        "shard_size": shard_size,
        "n_requested": sc.n_samples,
        "n_profile": N_PROFILE,
        "versions": _versions(),
        "shards": shards,  # with their digests, for a resume
    }


def _solve(
    todo: list[tuple[int, int]],
    robot: Robot,
    sc: Scenario,
    method: str,
    workers: int,
    scheduler: str | None,
    folder: Path | None,
    done: dict[tuple[int, int], dict[str, Any]],
    progress: bool,
) -> dict[tuple[int, int], dict[str, Any]]:
    """Solve the shards ``todo``, each written to ``folder`` (its manifest entry added to
    ``done``) as it finishes; their arrays by sample range."""
    results: dict[tuple[int, int], dict[str, Any]] = {}
    bar = progress_bar(progress, sc.n_samples, initial=sum(b - a for a, b in done),
                       unit="sample", desc="generate")  # fmt: skip
    try:
        for res in _run(todo, robot, sc, method, workers, scheduler):
            rng = (res["start"], res["stop"])
            if folder is not None:
                done[rng] = _write_shard(folder, res)
            results[rng] = res
            if bar is not None:
                bar.update(rng[1] - rng[0])
    finally:
        if bar is not None:
            bar.close()
    return results


def _resume(folder: Path, key: str, layout: ShardLayout) -> dict[tuple[int, int], dict[str, Any]]:
    """Finished shards of an earlier run of the same command in ``folder``, checked.

    A shard that cannot be read, does not fit ``layout`` or differs from the digest the old
    manifest records is ignored (it will be recomputed).
    """
    path = folder / "manifest.json"
    if not path.exists():
        if folder.exists() and any(folder.iterdir()):
            raise DataFileError(
                f"{str(folder)!r} is not empty and holds no dataset manifest; choose another --out"
            )
        return {}
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DataFileError(f"{str(path)!r} is not valid JSON: {err}") from err
    if not isinstance(old, dict) or old.get("key") != key:
        raise DataFileError(
            f"{str(folder)!r} holds another dataset (scenario, robot, method or shard size "
            "differ); choose another output folder or delete it"
        )
    recorded = {}
    if isinstance(old.get("shards"), list):
        for e in old["shards"]:
            if isinstance(e, dict) and isinstance(e.get("file"), str):
                recorded[e["file"]] = e.get("sha256") if isinstance(e.get("sha256"), str) else None
    done = {}
    for shard in sorted((folder / "shards").glob("shard-*.npz")):
        name = f"shards/{shard.name}"
        try:
            _, a, b = shard.stem.split("-")
            data, digest = read_shard(
                shard, layout, int(a), int(b), sha256=recorded.get(name), record=True
            )
        except (ValueError, DataFileError) as err:
            log.warning("ignoring unusable shard %s (%s); it will be recomputed", shard, err)
            continue
        done[(int(a), int(b))] = ShardEntry(
            file=name,
            start=int(a),
            stop=int(b),
            n_ok=int(data["index"].shape[0]),
            n_failed=len(data["failures"]),
            sha256=digest,
        ).to_dict()
    if done:
        log.info("resuming: %d finished shard(s) in %s", len(done), folder)
    return done


def _run(
    todo: list[tuple[int, int]],
    robot: Robot,
    scenario: Scenario,
    method: str,
    workers: int,
    scheduler: str | None,
) -> Iterator[dict[str, Any]]:
    init_args = (robot.to_dict(), scenario.to_dict(), method)
    if not todo:
        return
    if scheduler is not None:
        yield from _run_dask(todo, init_args, workers, scheduler)
        return
    if workers == 1:
        _init_worker(*init_args)
        for a, b in todo:
            yield _solve_shard(a, b)
        return
    with process_pool(workers, _init_worker, init_args) as pool:
        futures = [pool.submit(_solve_shard, a, b) for a, b in todo]
        from concurrent.futures import as_completed

        for fut in as_completed(futures):
            yield fut.result()


def _dask_shard(init_args: tuple[Any, ...], start: int, stop: int) -> dict[str, Any]:
    """A shard on a Dask worker, which may have served other jobs (a long-lived cluster's
    worker, or a forked one that inherited this process's last job): set up again unless its
    robot, scenario and method are this job's."""
    key = json.dumps(init_args, sort_keys=True, default=repr)
    if _WORKER.get("init") != key:
        _init_worker(*init_args)
        _WORKER["init"] = key
    return _solve_shard(start, stop)


def _run_dask(
    todo: list[tuple[int, int]], init_args: tuple[Any, ...], workers: int, scheduler: str
) -> Iterator[dict[str, Any]]:
    with dask_client(workers, scheduler) as client:
        from dask.distributed import as_completed

        futures = [client.submit(_dask_shard, init_args, a, b, pure=False) for a, b in todo]
        # results gathered by as_completed's own thread (Ctrl-C meets a plain wait)
        for _, result in as_completed(futures, with_results=True):
            yield result

"""Synthetic datasets: (markers, configuration) -> force profile samples from the forward model.

On disk a dataset is a folder with ``manifest.json`` (the resolved scenario, the full robot,
versions, counts, every failed sample with its parameters and reason) and ``shards/*.npz``.
Sample ``i`` depends only on ``(scenario.seed, i)``, so the data are the same whatever the number
of workers or the shard size. Shards are written atomically as they finish; a killed run
restarted with the same command reuses the finished shards.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import zipfile
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._io import atomic_savez, atomic_write_text
from ._parallel import dask_client, progress_bar
from .errors import ConfigurationError, CtcrError, DataFileError
from .robot import Robot, load_robot
from .scenario import Scenario, load_scenario

__all__ = ["Dataset", "generate_dataset", "load_dataset", "N_PROFILE", "FORMAT_VERSION"]

log = logging.getLogger(__name__)

N_PROFILE = 50
"""Samples of the force profile along the backbone (as in the seed paper)."""
FORMAT_VERSION = 1
_FIELDS = ("index", "q", "loads", "s_markers", "markers_clean", "markers", "f_body", "f_world")


@dataclass(frozen=True)
class Dataset:
    """Samples of (markers, configuration) with their force profiles.

    Attributes
    ----------
    index : ndarray, shape (n,)
        Sample numbers (failed samples are absent; see ``failures``).
    q : ndarray, shape (n, 2m)
        Configurations ``(alpha_1..alpha_m, beta_1..beta_m)`` (rad, m).
    loads : ndarray, shape (n, N, 4)
        Gaussian parameters per component: ``ax, ay`` (N/m), ``mu`` (m), ``c`` (1/m^2).
    s_markers : ndarray, shape (n, K)
        Marker arc lengths (m); NaN for a marker that is not exposed.
    markers_clean, markers : ndarray, shape (n, K, 3)
        Marker positions (m) in the base frame without and with the scenario's noise; NaN rows
        for markers that are not exposed.
    f_body : ndarray, shape (n, 50, 2)
        Body-frame force density on ``linspace(0, S, 50)`` (N/m).
    f_world : ndarray, shape (n, 50, 3)
        The same as world-frame vectors ``R(s) [fx, fy, 0]`` (N/m).
    meta : dict
        The manifest: resolved scenario, robot, versions, counts.
    failures : list of dict
        Samples whose solve failed: index, q, loads and the reason.
    """

    index: np.ndarray
    q: np.ndarray
    loads: np.ndarray
    s_markers: np.ndarray
    markers_clean: np.ndarray
    markers: np.ndarray
    f_body: np.ndarray
    f_world: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    failures: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @property
    def robot(self) -> Robot:
        """The robot the data were generated for."""
        return Robot.from_dict(self.meta["robot"], origin="dataset manifest")

    @property
    def scenario(self) -> Scenario:
        """The resolved scenario."""
        return Scenario.from_dict(self.meta["scenario"], origin="dataset manifest")

    @property
    def s_grid(self) -> np.ndarray:
        """Profile arc lengths per sample (m), shape (n, 50)."""
        m = self.q.shape[1] // 2
        tubes = self.meta["robot"]["tube"]
        L1 = float(tubes[0]["L_s"]) + float(tubes[0]["L_c"])
        S = L1 + self.q[:, m]
        return S[:, None] * np.linspace(0.0, 1.0, N_PROFILE)[None, :]

    def subset(self, rows: np.ndarray | slice) -> Dataset:
        """The samples at ``rows`` (positions, not sample numbers)."""
        arrays = {name: getattr(self, name)[rows] for name in _FIELDS}
        return Dataset(meta=self.meta, failures=self.failures, **arrays)

    def split(self, train_fraction: float = 0.6, seed: int = 0) -> tuple[Dataset, Dataset]:
        """Random split into (train, test) with ``train_fraction`` of the samples in train."""
        if not 0.0 < train_fraction < 1.0:
            raise ConfigurationError(f"train_fraction must be in (0, 1), got {train_fraction!r}")
        order = np.random.default_rng(seed).permutation(len(self))
        k = int(round(train_fraction * len(self)))
        return self.subset(np.sort(order[:k])), self.subset(np.sort(order[k:]))

    @staticmethod
    def concatenate(parts: list[Dataset]) -> Dataset:
        """Join datasets of the same robot and marker layout (e.g. several peak counts).

        Load arrays with fewer components are padded with zero-amplitude components.
        """
        if not parts:
            raise ConfigurationError("concatenate needs at least one dataset")
        n_max = max(p.loads.shape[1] for p in parts)
        arrays: dict[str, list[np.ndarray]] = {name: [] for name in _FIELDS}
        for p in parts:
            if p.meta.get("robot_hash") != parts[0].meta.get("robot_hash"):
                raise ConfigurationError("cannot concatenate datasets of different robots")
            if p.markers.shape[1] != parts[0].markers.shape[1]:
                raise ConfigurationError("cannot concatenate datasets with different marker counts")
            for name in _FIELDS:
                value = getattr(p, name)
                if name == "loads" and value.shape[1] < n_max:
                    pad = np.zeros((value.shape[0], n_max - value.shape[1], 4))
                    pad[:, :, 2] = 0.5 * float(np.nanmax(p.s_markers))
                    pad[:, :, 3] = 1000.0
                    value = np.concatenate([value, pad], axis=1)
                arrays[name].append(value)
        meta = dict(parts[0].meta)
        meta["parts"] = [p.meta.get("scenario", {}).get("name") for p in parts]
        return Dataset(
            meta=meta,
            failures=[f for p in parts for f in p.failures],
            **{k: np.concatenate(v) for k, v in arrays.items()},
        )


# ---------------------------------------------------------------------------- sample solving
_WORKER: dict[str, Any] = {}


def _init_worker(robot_dict: dict[str, Any], scenario_dict: dict[str, Any], method: str) -> None:
    _WORKER["robot"] = Robot.from_dict(robot_dict)
    _WORKER["scenario"] = Scenario.from_dict(scenario_dict)
    _WORKER["method"] = method


def _solve_shard(start: int, stop: int) -> dict[str, Any]:
    """Solve samples ``start..stop-1`` with the worker's robot and scenario."""
    from .forward import solve_shape

    robot: Robot = _WORKER["robot"]
    scenario: Scenario = _WORKER["scenario"]
    method: str = _WORKER["method"]
    m = robot.n_tubes
    K = scenario.markers.n_markers
    N = scenario.n_peaks
    rows: dict[str, list[np.ndarray]] = {name: [] for name in _FIELDS}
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
            f_world = np.einsum("kij,kj->ki", shape.frames(s_grid)[:, :, :2], f_body)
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
        for name in _FIELDS:
            rows[name].append(values[name])
    shapes = {
        "index": (0,),
        "q": (0, 2 * m),
        "loads": (0, N, 4),
        "s_markers": (0, K),
        "markers_clean": (0, K, 3),
        "markers": (0, K, 3),
        "f_body": (0, N_PROFILE, 2),
        "f_world": (0, N_PROFILE, 3),
    }
    out: dict[str, Any] = {
        name: (np.stack(rows[name]) if rows[name] else np.zeros(shapes[name])) for name in _FIELDS
    }
    out["index"] = out["index"].astype(np.int64)
    out["failures"] = failures
    out["start"], out["stop"] = start, stop
    return out


# ---------------------------------------------------------------------------- generation
def _versions() -> dict[str, str]:
    import platform

    import scipy

    from . import __version__

    out = {"ctcr_est": __version__, "numpy": np.__version__, "scipy": scipy.__version__}
    out["python"] = platform.python_version()
    try:
        import casadi

        out["casadi"] = casadi.__version__
    except ImportError:  # pragma: no cover
        pass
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
    name = _shard_name(result["start"], result["stop"])
    arrays = {k: result[k] for k in _FIELDS}
    arrays["failures_json"] = np.array(json.dumps(result["failures"]))
    atomic_savez(folder / "shards" / name, **arrays)
    return {
        "file": f"shards/{name}",
        "start": result["start"],
        "stop": result["stop"],
        "n_ok": int(result["index"].shape[0]),
        "n_failed": len(result["failures"]),
    }


def _read_shard(path: Path) -> dict[str, Any]:
    try:
        with np.load(path, allow_pickle=False) as data:
            out = {k: data[k] for k in _FIELDS}
            out["failures"] = json.loads(str(data["failures_json"]))
    except FileNotFoundError as err:
        raise DataFileError(f"dataset shard {str(path)!r} is missing") from err
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise DataFileError(f"dataset shard {str(path)!r} is truncated or corrupt: {err}") from err
    return out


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
        If it holds a finished or partial run of the same command, finished shards are reused;
        a folder holding another dataset raises :class:`DataFileError`.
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
    if not isinstance(workers, int) or workers < 1:
        raise ConfigurationError(f"workers must be an integer >= 1, got {workers!r}")
    if not isinstance(shard_size, int) or shard_size < 1:
        raise ConfigurationError(f"shard_size must be an integer >= 1, got {shard_size!r}")
    from .forward import DEFAULT_METHOD, METHODS

    method = method or DEFAULT_METHOD
    if method not in METHODS:
        raise ConfigurationError(f"method must be one of {METHODS}, got {method!r}")
    # validate the scenario against the robot once, with sample 0
    sc.sample(robot, 0)

    key = _key(robot, sc, method, shard_size)
    ranges = _shard_ranges(sc.n_samples, shard_size)
    folder = Path(out) if out is not None else None
    done: dict[tuple[int, int], dict[str, Any]] = {}
    if folder is not None:
        done = _resume(folder, key)
    manifest: dict[str, Any] = {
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
    }
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "manifest.json", json.dumps(manifest, indent=2))

    todo = [r for r in ranges if r not in done]
    results: dict[tuple[int, int], dict[str, Any]] = {}
    t0 = time.perf_counter()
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
    elapsed = time.perf_counter() - t0
    for rng in ranges:
        if rng not in results:
            if folder is None:  # pragma: no cover - only with a folder can shards pre-exist
                raise DataFileError(f"shard {rng} missing")
            results[rng] = _read_shard(folder / done[rng]["file"])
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
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in _FIELDS}
    return Dataset(meta=manifest, failures=failures, **arrays)


def _resume(folder: Path, key: str) -> dict[tuple[int, int], dict[str, Any]]:
    """Finished shards of an earlier run of the same command in ``folder``."""
    path = folder / "manifest.json"
    if not path.exists():
        if folder.exists() and any(folder.iterdir()):
            raise DataFileError(
                f"{str(folder)!r} is not empty and holds no dataset manifest; choose another --out"
            )
        return {}
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DataFileError(f"{str(path)!r} is not valid JSON: {err}") from err
    if old.get("key") != key:
        raise DataFileError(
            f"{str(folder)!r} holds another dataset (scenario, robot, method or shard size "
            "differ); choose another output folder or delete it"
        )
    done = {}
    for shard in sorted((folder / "shards").glob("shard-*.npz")):
        try:
            _, a, b = shard.stem.split("-")
            data = _read_shard(shard)
        except (ValueError, DataFileError) as err:
            log.warning("ignoring unreadable shard %s (%s); it will be recomputed", shard, err)
            continue
        done[(int(a), int(b))] = {
            "file": f"shards/{shard.name}",
            "start": int(a),
            "stop": int(b),
            "n_ok": int(data["index"].shape[0]),
            "n_failed": len(data["failures"]),
        }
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
    with ProcessPoolExecutor(
        max_workers=workers, initializer=_init_worker, initargs=init_args
    ) as pool:
        futures = [pool.submit(_solve_shard, a, b) for a, b in todo]
        from concurrent.futures import as_completed

        for fut in as_completed(futures):
            yield fut.result()


def _dask_shard(init_args: tuple[Any, ...], start: int, stop: int) -> dict[str, Any]:
    if _WORKER.get("init") != init_args[2:] or "robot" not in _WORKER:
        _init_worker(*init_args)
        _WORKER["init"] = init_args[2:]
    return _solve_shard(start, stop)


def _run_dask(
    todo: list[tuple[int, int]], init_args: tuple[Any, ...], workers: int, scheduler: str
) -> Iterator[dict[str, Any]]:
    with dask_client(workers, scheduler) as client:
        from dask.distributed import as_completed

        futures = [client.submit(_dask_shard, init_args, a, b, pure=False) for a, b in todo]
        for fut in as_completed(futures):
            yield fut.result()


def load_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Read a dataset folder written by :func:`generate_dataset`.

    Raises
    ------
    DataFileError
        Missing or invalid manifest, an incomplete run, or a missing/truncated shard.
    """
    folder = Path(path)
    manifest_path = folder / "manifest.json"
    if not manifest_path.is_file():
        raise DataFileError(f"{str(folder)!r} holds no manifest.json: not a ctcr-est dataset")
    try:
        meta = json.loads(manifest_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DataFileError(f"{str(manifest_path)!r} is not valid JSON: {err}") from err
    if meta.get("format") != "ctcr-est-dataset":
        raise DataFileError(f"{str(manifest_path)!r} is not a ctcr-est dataset manifest")
    if meta.get("format_version") != FORMAT_VERSION:
        raise DataFileError(
            f"{str(manifest_path)!r} has format_version {meta.get('format_version')!r}; "
            f"this ctcr-est reads {FORMAT_VERSION}"
        )
    if meta.get("status") != "complete":
        raise DataFileError(
            f"dataset {str(folder)!r} is incomplete: rerun the same generate command to finish it"
        )
    parts = [_read_shard(folder / s["file"]) for s in meta["shards"]]
    for s, p in zip(meta["shards"], parts, strict=True):
        if p["index"].shape[0] != s["n_ok"]:
            raise DataFileError(
                f"shard {s['file']!r} holds {p['index'].shape[0]} samples, manifest says {s['n_ok']}"
            )
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in _FIELDS}
    meta["folder"] = str(folder)  # where the unloaded-reference cache lives (not written back)
    return Dataset(meta=meta, failures=list(meta.get("failures", [])), **arrays)

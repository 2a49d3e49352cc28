"""Synthetic datasets: (markers, configuration) -> force profile samples from the forward model.

On disk a dataset is a folder with ``manifest.json`` (the resolved scenario, the full robot,
versions, counts, every failed sample with its parameters and reason, and per shard its file,
sample range, counts and the sha256 of its bytes) and ``shards/*.npz``. Sample ``i`` depends only
on ``(scenario.seed, i)``, so the data are the same whatever the number of workers or the shard
size. Shards are written atomically as they finish; a killed run restarted with the same command
reuses the finished shards (after checking them).

:func:`load_dataset` checks the manifest's structure, every shard's sha256, the arrays' shapes
against the manifest (n rows, K markers, m tubes, N loads, 50 profile points) and that ``q``,
``loads``, ``f_body`` and ``f_world`` are finite (markers may hold NaN rows: hidden or missing
markers). A dataset written before the digests were recorded loads after the same checks with a
logged warning; :func:`seal_dataset` records them.
"""

from __future__ import annotations

import hashlib
import io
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

from ._io import atomic_write_bytes, atomic_write_text
from ._parallel import dask_client, progress_bar
from .errors import ConfigurationError, CtcrError, DataFileError
from .robot import Robot, load_robot
from .scenario import Scenario, load_scenario

__all__ = [
    "Dataset",
    "generate_dataset",
    "load_dataset",
    "seal_dataset",
    "N_PROFILE",
    "FORMAT_VERSION",
]

log = logging.getLogger(__name__)

N_PROFILE = 50
"""Samples of the force profile along the backbone (as in the seed paper)."""
FORMAT_VERSION = 1
_FIELDS = ("index", "q", "loads", "s_markers", "markers_clean", "markers", "f_body", "f_world")
_FINITE = ("q", "loads", "f_body", "f_world")
"""Arrays that must be finite; markers and their arc lengths may hold NaN (hidden markers)."""


@dataclass(frozen=True)
class _Layout:
    """What every shard of one dataset holds: ``m`` tubes, ``K`` markers, ``N`` load components."""

    n_tubes: int
    n_markers: int
    n_peaks: int

    @classmethod
    def of(cls, robot: Robot, scenario: Scenario) -> _Layout:
        return cls(robot.n_tubes, scenario.markers.n_markers, scenario.n_peaks)

    def shapes(self, n: int) -> dict[str, tuple[int, ...]]:
        """The shape of every array of ``n`` samples."""
        m, K, N = self.n_tubes, self.n_markers, self.n_peaks
        return {
            "index": (n,),
            "q": (n, 2 * m),
            "loads": (n, N, 4),
            "s_markers": (n, K),
            "markers_clean": (n, K, 3),
            "markers": (n, K, 3),
            "f_body": (n, N_PROFILE, 2),
            "f_world": (n, N_PROFILE, 3),
        }

    def describe(self, n: int) -> str:
        return (
            f"n = {n} samples, K = {self.n_markers} markers, m = {self.n_tubes} tubes, "
            f"N = {self.n_peaks} loads, {N_PROFILE} profile points"
        )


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
    shapes = _Layout(m, K, N).shapes(0)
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


@dataclass(frozen=True)
class _ShardEntry:
    """One ``manifest["shards"]`` item, checked: samples ``start..stop-1`` in ``file``."""

    file: str
    start: int
    stop: int
    n_ok: int
    n_failed: int
    sha256: str | None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "file": self.file,
            "start": self.start,
            "stop": self.stop,
            "n_ok": self.n_ok,
            "n_failed": self.n_failed,
        }
        if self.sha256 is not None:
            out["sha256"] = self.sha256
        return out


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, with its type."""
    text = repr(value)
    text = text if len(text) <= limit else text[: limit - 3] + "..."
    return f"{text} ({type(value).__name__})"


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _write_shard(folder: Path, result: dict[str, Any]) -> dict[str, Any]:
    """Write one shard atomically; its manifest entry, with the sha256 of the bytes written."""
    name = _shard_name(result["start"], result["stop"])
    arrays = {k: result[k] for k in _FIELDS}
    arrays["failures_json"] = np.array(json.dumps(result["failures"]))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    data = buf.getvalue()
    atomic_write_bytes(folder / "shards" / name, data)
    return _ShardEntry(
        file=f"shards/{name}",
        start=result["start"],
        stop=result["stop"],
        n_ok=int(result["index"].shape[0]),
        n_failed=len(result["failures"]),
        sha256=hashlib.sha256(data).hexdigest(),
    ).to_dict()


def _read_shard(
    path: Path,
    layout: _Layout,
    start: int,
    stop: int,
    *,
    n_ok: int | None = None,
    n_failed: int | None = None,
    sha256: str | None = None,
    record: bool = False,
) -> tuple[dict[str, Any], str | None]:
    """Read and check the shard of samples ``start..stop-1``.

    Returns the arrays of :data:`_FIELDS` plus ``failures`` (list of dict), and the sha256 of
    the file (None unless ``sha256`` is given or ``record``). ``n_ok``, ``n_failed`` and
    ``sha256``, when given, are what the manifest records.
    """
    where = f"dataset shard {str(path)!r}"
    try:
        data = path.read_bytes()
    except FileNotFoundError as err:
        raise DataFileError(f"{where} is missing") from err
    except OSError as err:
        raise DataFileError(f"{where} cannot be read: {err}") from err
    digest = hashlib.sha256(data).hexdigest() if sha256 is not None or record else None
    if sha256 is not None and digest != sha256:
        raise DataFileError(
            f"{where} is truncated or corrupt: its sha256 is {str(digest)[:16]}..., the manifest "
            f"records {sha256[:16]}... (the file was modified after it was written)"
        )
    try:
        npz = np.load(io.BytesIO(data), allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise DataFileError(f"{where} is a single array, not an .npz archive of a shard")
        with npz:
            missing = [k for k in (*_FIELDS, "failures_json") if k not in npz.files]
            if missing:
                raise DataFileError(f"{where} lacks the array(s) {missing}")
            out: dict[str, Any] = {k: npz[k] for k in _FIELDS}
            failures = json.loads(str(npz["failures_json"]))
    except DataFileError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise DataFileError(f"{where} is truncated or corrupt: {err}") from err
    _check_shard(where, out, failures, layout, start, stop, n_ok, n_failed)
    out["failures"] = failures
    return out, digest


def _check_shard(
    where: str,
    arrays: dict[str, np.ndarray],
    failures: Any,
    layout: _Layout,
    start: int,
    stop: int,
    n_ok: int | None,
    n_failed: int | None,
) -> None:
    """Shapes, dtypes, finiteness and sample numbers of one shard's arrays."""
    if arrays["index"].ndim != 1:
        raise DataFileError(f"{where}: index has shape {arrays['index'].shape}, expected (n,)")
    n = int(arrays["index"].shape[0])
    if n_ok is not None and n != n_ok:
        raise DataFileError(
            f"{where}: index has shape {arrays['index'].shape}, the manifest says n_ok = {n_ok}"
        )
    for name, want in layout.shapes(n).items():
        a = arrays[name]
        if a.shape != want:
            raise DataFileError(
                f"{where}: {name} has shape {a.shape}, expected {want} ({layout.describe(n)})"
            )
        kinds = "iu" if name == "index" else "f"
        if a.dtype.kind not in kinds:
            raise DataFileError(
                f"{where}: {name} has dtype {a.dtype}, expected "
                f"{'integers' if name == 'index' else 'floats'}"
            )
    index = arrays["index"]
    for name in _FINITE:
        if np.isfinite(arrays[name]).all():
            continue
        bad = ~np.isfinite(arrays[name].reshape(n, -1)).all(axis=1)
        if bad.any():
            row = int(np.argmax(bad))
            raise DataFileError(
                f"{where}: {name} holds non-finite values in {int(bad.sum())} sample(s), "
                f"first sample {int(index[row])}: {_short(arrays[name][row].tolist())}"
            )
    nan_rows = {}
    for name in ("markers", "markers_clean"):
        a = arrays[name]
        if np.isinf(a).any():
            raise DataFileError(f"{where}: {name} holds infinite values")
        nan = np.isnan(a)
        rows = nan[..., 0] & nan[..., 1] & nan[..., 2]
        if ((nan[..., 0] | nan[..., 1] | nan[..., 2]) != rows).any():
            raise DataFileError(
                f"{where}: {name} has marker rows with some but not all coordinates NaN "
                "(a missing marker is a whole NaN row)"
            )
        nan_rows[name] = rows
    s_nan = np.isnan(arrays["s_markers"])
    if np.isinf(arrays["s_markers"]).any() or not np.array_equal(s_nan, nan_rows["markers_clean"]):
        raise DataFileError(
            f"{where}: s_markers and markers_clean disagree on which markers are exposed "
            "(NaN arc length exactly where the clean marker is NaN)"
        )
    if (nan_rows["markers_clean"] & ~nan_rows["markers"]).any():
        raise DataFileError(f"{where}: markers has positions for markers that are not exposed")
    if not isinstance(failures, list) or not all(
        isinstance(f, dict) and _is_int(f.get("index")) for f in failures
    ):
        raise DataFileError(
            f"{where}: failures_json is {_short(failures)}, expected a list of objects with an "
            "integer 'index'"
        )
    if n_failed is not None and len(failures) != n_failed:
        raise DataFileError(
            f"{where}: failures_json lists {len(failures)} failure(s), the manifest says "
            f"n_failed = {n_failed}"
        )
    numbers = np.sort(np.concatenate([index, [f["index"] for f in failures]]).astype(np.int64))
    if not np.array_equal(numbers, np.arange(start, stop)) or not (np.diff(index) > 0).all():
        raise DataFileError(
            f"{where}: sample numbers (index {_short(index.tolist())} and the failures) are "
            f"not {start}..{stop - 1}, each once, in order"
        )


def _field(meta: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    """``meta[key]``, which must be a ``kind``."""
    if key not in meta:
        raise DataFileError(f"{where} lacks the field {key!r}")
    value = meta[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise DataFileError(f"{where}: field {key!r} is {_short(value)}, expected {names}")
    return value


def _check_manifest(meta: Any, path: Path) -> tuple[_Layout, list[_ShardEntry]]:
    """The shard layout and the checked shard entries of the complete manifest at ``path``."""
    where = f"dataset manifest {str(path)!r}"
    if not isinstance(meta, dict):
        raise DataFileError(f"{where} is {_short(meta)}, not a JSON object (a dataset manifest)")
    if meta.get("format") != "ctcr-est-dataset":
        raise DataFileError(f"{where} is not a ctcr-est dataset manifest")
    if meta.get("format_version") != FORMAT_VERSION:
        raise DataFileError(
            f"{where} has format_version {_short(meta.get('format_version'))}; "
            f"this ctcr-est reads {FORMAT_VERSION}"
        )
    if meta.get("status") != "complete":
        raise DataFileError(
            f"dataset {str(path.parent)!r} is incomplete: rerun the same generate command to "
            "finish it"
        )
    try:
        robot = Robot.from_dict(_field(meta, "robot", dict, where), origin=f"{where} robot")
        scenario = Scenario.from_dict(
            _field(meta, "scenario", dict, where), origin=f"{where} scenario"
        )
    except DataFileError:
        raise
    except (CtcrError, TypeError, ValueError, KeyError, AttributeError) as err:
        raise DataFileError(f"{where}: {err}") from err
    robot_hash = _field(meta, "robot_hash", str, where)
    if robot_hash != robot.hash:
        raise DataFileError(
            f"{where}: field 'robot_hash' is {robot_hash!r}, the stored robot hashes to "
            f"{robot.hash} (corrupt manifest)"
        )
    if meta.get("n_profile", N_PROFILE) != N_PROFILE:
        raise DataFileError(
            f"{where}: field 'n_profile' is {_short(meta['n_profile'])}, this ctcr-est uses "
            f"{N_PROFILE} profile points"
        )
    failures = meta.get("failures", [])
    if not isinstance(failures, list) or not all(isinstance(f, dict) for f in failures):
        raise DataFileError(f"{where}: field 'failures' is {_short(failures)}, expected a list")
    entries = []
    for i, raw in enumerate(_field(meta, "shards", list, where)):
        at = f"{where}: shards[{i}]"
        if not isinstance(raw, dict):
            raise DataFileError(f"{at} is {_short(raw)}, expected an object")
        file = raw.get("file")
        if not isinstance(file, str) or Path(file).is_absolute() or ".." in Path(file).parts:
            raise DataFileError(f"{at}.file is {_short(file)}, expected a path inside the folder")
        counts = {}
        for key in ("start", "stop", "n_ok", "n_failed"):
            value = raw.get(key)
            if not _is_int(value) or value < 0:
                raise DataFileError(f"{at}.{key} is {_short(value)}, expected an integer >= 0")
            counts[key] = value
        if counts["n_ok"] + counts["n_failed"] != counts["stop"] - counts["start"]:
            raise DataFileError(
                f"{at}: n_ok + n_failed = {counts['n_ok'] + counts['n_failed']}, but the shard "
                f"covers samples {counts['start']}..{counts['stop'] - 1}"
            )
        digest = raw.get("sha256")
        if digest is not None and not (
            isinstance(digest, str)
            and len(digest) == 64
            and all(c in "0123456789abcdef" for c in digest)
        ):
            raise DataFileError(f"{at}.sha256 is {_short(digest)}, expected 64 hex digits")
        entries.append(_ShardEntry(file=file, sha256=digest, **counts))
    n_requested = _field(meta, "n_requested", int, where)
    stops = [0] + [e.stop for e in entries]
    if any(e.start != a or e.stop <= e.start for e, a in zip(entries, stops, strict=False)) or (
        stops[-1] != n_requested
    ):
        raise DataFileError(
            f"{where}: the shards cover samples "
            f"{_short([(e.start, e.stop) for e in entries])}, not 0..{n_requested - 1} "
            f"(n_requested = {n_requested}) in consecutive ranges"
        )
    n_samples = meta.get("n_samples", sum(e.n_ok for e in entries))
    if n_samples != sum(e.n_ok for e in entries):
        raise DataFileError(
            f"{where}: field 'n_samples' is {_short(n_samples)}, the shards hold "
            f"{sum(e.n_ok for e in entries)}"
        )
    return _Layout.of(robot, scenario), entries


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
    layout = _Layout.of(robot, sc)
    if folder is not None:
        done = _resume(folder, key, layout)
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
        "shards": [done[r] for r in ranges if r in done],  # with their digests, for a resume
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
            entry = done[rng]
            results[rng], _ = _read_shard(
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
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in _FIELDS}
    return Dataset(meta=manifest, failures=failures, **arrays)


def _resume(folder: Path, key: str, layout: _Layout) -> dict[tuple[int, int], dict[str, Any]]:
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
            data, digest = _read_shard(
                shard, layout, int(a), int(b), sha256=recorded.get(name), record=True
            )
        except (ValueError, DataFileError) as err:
            log.warning("ignoring unusable shard %s (%s); it will be recomputed", shard, err)
            continue
        done[(int(a), int(b))] = _ShardEntry(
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
    """Read a dataset folder written by :func:`generate_dataset`, checking it.

    Parameters
    ----------
    path : str or path-like
        The folder holding ``manifest.json`` and ``shards/``.

    Returns
    -------
    Dataset
        Every shard's samples in order; ``meta`` is the manifest plus ``folder``.

    Raises
    ------
    DataFileError
        Missing or malformed manifest (a field of the wrong type, counts that do not add up),
        an incomplete run, a missing or truncated shard, a shard whose sha256 differs from the
        manifest's (modified after it was written), arrays whose shapes do not fit the manifest
        (n rows, K markers, m tubes, N loads, 50 profile points), non-finite ``q``, ``loads``,
        ``f_body`` or ``f_world``, or sample numbers out of the shard's range.
    """
    folder = Path(path)
    meta, parts, unsealed = _read_dataset(folder, record=False)
    if unsealed:
        log.warning(
            "dataset %r: %d of %d shard(s) have no recorded sha256 (written by a ctcr-est that "
            "did not record them): checked for shapes and finite values only; "
            "ctcr_est.dataset.seal_dataset(path) records them",
            str(folder),
            len(unsealed),
            len(parts),
        )
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in _FIELDS}
    meta["folder"] = str(folder)  # where the unloaded-reference cache lives (not written back)
    return Dataset(meta=meta, failures=list(meta.get("failures", [])), **arrays)


def seal_dataset(path: str | os.PathLike[str]) -> Path:
    """Record the sha256 of every shard of a dataset written before digests existed.

    Every shard is first checked as :func:`load_dataset` does (shapes, finite values, sample
    numbers; a digest already recorded must match); the manifest is then rewritten, atomically,
    with the digests added and nothing else changed.

    Parameters
    ----------
    path : str or path-like
        The dataset folder.

    Returns
    -------
    Path
        The manifest written.

    Raises
    ------
    DataFileError
        As :func:`load_dataset`.
    """
    folder = Path(path)
    meta, _, unsealed = _read_dataset(folder, record=True)
    for i, digest in unsealed.items():
        meta["shards"][i]["sha256"] = digest
    return atomic_write_text(folder / "manifest.json", json.dumps(meta, indent=2))


def _read_dataset(
    folder: Path, record: bool
) -> tuple[dict[str, Any], list[dict[str, Any]], dict[int, str | None]]:
    """The manifest, every shard's arrays (checked) and the shards without a recorded sha256
    (position -> their sha256 when ``record``, else None)."""
    manifest_path = folder / "manifest.json"
    if not manifest_path.is_file():
        raise DataFileError(f"{str(folder)!r} holds no manifest.json: not a ctcr-est dataset")
    try:
        meta = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as err:
        raise DataFileError(f"{str(manifest_path)!r} is not valid JSON: {err}") from err
    layout, entries = _check_manifest(meta, manifest_path)
    parts, unsealed = [], {}
    for i, e in enumerate(entries):
        arrays, digest = _read_shard(
            folder / e.file, layout, e.start, e.stop,
            n_ok=e.n_ok, n_failed=e.n_failed, sha256=e.sha256, record=record,
        )  # fmt: skip
        parts.append(arrays)
        if e.sha256 is None:
            unsealed[i] = digest
    return meta, parts, unsealed

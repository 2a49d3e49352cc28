"""Reading a dataset folder, checked: the manifest's structure, every shard's sha256, shapes,
dtypes, finite values and sample numbers (:func:`load_dataset`, :func:`read_shard`), and
recording the digests of a dataset written before they existed (:func:`seal_dataset`)."""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_write_text
from ..errors import CtcrError, DataFileError
from ..estimate import N_PROFILE
from ..robot import Robot
from ..scenario import Scenario
from .samples import FIELDS, FINITE_FIELDS, FORMAT_VERSION, Dataset, ShardLayout

__all__ = [
    "ShardEntry",
    "read_shard",
    "load_dataset",
    "seal_dataset",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ShardEntry:
    """One ``manifest["shards"]`` item, checked: samples ``start..stop-1`` in ``file``."""

    file: str
    start: int
    stop: int
    n_ok: int
    n_failed: int
    sha256: str | None

    def to_dict(self) -> dict[str, Any]:
        """The manifest item (``sha256`` left out when None)."""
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


def read_shard(
    path: Path,
    layout: ShardLayout,
    start: int,
    stop: int,
    *,
    n_ok: int | None = None,
    n_failed: int | None = None,
    sha256: str | None = None,
    record: bool = False,
) -> tuple[dict[str, Any], str | None]:
    """Read and check the shard of samples ``start..stop-1``.

    Returns the arrays of :data:`FIELDS` plus ``failures`` (list of dict), and the sha256 of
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
            missing = [k for k in (*FIELDS, "failures_json") if k not in npz.files]
            if missing:
                raise DataFileError(f"{where} lacks the array(s) {missing}")
            out: dict[str, Any] = {k: npz[k] for k in FIELDS}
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
    layout: ShardLayout,
    start: int,
    stop: int,
    n_ok: int | None,
    n_failed: int | None,
) -> None:
    """Shapes, dtypes, finiteness and sample numbers of one shard's arrays."""
    n = _check_shapes(where, arrays, layout, n_ok)
    _check_values(where, arrays, n)
    _check_sample_numbers(where, arrays["index"], failures, start, stop, n_failed)


def _check_shapes(
    where: str, arrays: dict[str, np.ndarray], layout: ShardLayout, n_ok: int | None
) -> int:
    """The shape and dtype of every array against ``layout``; the number of samples."""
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
    return n


def _check_values(where: str, arrays: dict[str, np.ndarray], n: int) -> None:
    """Finite :data:`FINITE_FIELDS`; markers NaN in whole rows, exactly where not exposed."""
    index = arrays["index"]
    for name in FINITE_FIELDS:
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


def _check_sample_numbers(
    where: str,
    index: np.ndarray,
    failures: Any,
    start: int,
    stop: int,
    n_failed: int | None,
) -> None:
    """The solved and the failed samples are ``start..stop-1``, each once, in order."""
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


def _check_manifest(meta: Any, path: Path) -> tuple[ShardLayout, list[ShardEntry]]:
    """The shard layout and the checked shard entries of the complete manifest at ``path``."""
    where = f"dataset manifest {str(path)!r}"
    robot, scenario = _check_header(meta, path, where)
    entries = [_shard_entry(raw, f"{where}: shards[{i}]")
               for i, raw in enumerate(_field(meta, "shards", list, where))]  # fmt: skip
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
    return ShardLayout.of(robot, scenario), entries


def _check_header(meta: Any, path: Path, where: str) -> tuple[Robot, Scenario]:
    """The manifest's format, version, status, robot (and its hash), scenario, profile length
    and failure list; the robot and the scenario."""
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
    return robot, scenario


def _shard_entry(raw: Any, at: str) -> ShardEntry:
    """One ``manifest["shards"]`` item, checked (``at`` names it in messages)."""
    if not isinstance(raw, dict):
        raise DataFileError(f"{at} is {_short(raw)}, expected an object")
    file = raw.get("file")
    if not isinstance(file, str) or Path(file).is_absolute() or ".." in Path(file).parts:
        raise DataFileError(f"{at}.file is {_short(file)}, expected a path inside the folder")
    counts: dict[str, int] = {}
    for key in ("start", "stop", "n_ok", "n_failed"):
        value = raw.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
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
    return ShardEntry(file=file, sha256=digest, **counts)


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
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in FIELDS}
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
        arrays, digest = read_shard(
            folder / e.file, layout, e.start, e.stop,
            n_ok=e.n_ok, n_failed=e.n_failed, sha256=e.sha256, record=record,
        )  # fmt: skip
        parts.append(arrays)
        if e.sha256 is None:
            unsealed[i] = digest
    return meta, parts, unsealed

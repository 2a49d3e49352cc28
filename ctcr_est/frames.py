"""Per-frame estimates of a whole recording, in parallel and resumable.

The frames of a recording are independent until the Kalman filter: :func:`estimate_frames`
estimates them in chunks on worker processes (``workers``) or a Dask cluster (``scheduler``:
an address or ``"local"``, extra ``cluster``), each worker building the estimator once from an
:class:`EstimatorSpec`. With ``folder``, every finished chunk is written atomically as
``chunk_<start>.npz`` together with a key of the recording, configuration and estimator; a rerun
with the same inputs reads the finished chunks instead of estimating them again. The filter and
smoother then run on the gathered estimates: ``ForceTracker.run(..., estimates=...)``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from concurrent.futures import as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._io import atomic_savez
from ._parallel import dask_client, process_pool, progress_bar
from .errors import ConfigurationError, DataFileError
from .estimate import ForceEstimate

__all__ = ["EstimatorSpec", "estimate_frames"]

_FORMAT = "ctcr-est frame estimates"
_WORKER: dict[str, Any] = {}


@dataclass(frozen=True)
class EstimatorSpec:
    """How a worker builds the estimator: a checkpoint path, or a shipped model's name, the
    mode (``"ddca"`` or ``"hybrid"``) and the ``EstimatorOptions`` fields ``marker_offset``,
    ``marker_gate`` (m; None keeps every marker) and ``band_width_std``."""

    checkpoint: str | None = None
    pretrained: str = "paper_2tube"
    mode: str = "hybrid"
    marker_offset: str = "auto"
    marker_gate: float | None = 0.01
    band_width_std: float = 0.0

    def build(self) -> Any:
        """The :class:`ctcr_est.Estimator` this spec names."""
        from .estimator import Estimator
        from .estimator_options import EstimatorOptions

        opts = EstimatorOptions(marker_offset=self.marker_offset, marker_gate=self.marker_gate,
                                band_width_std=self.band_width_std)  # fmt: skip
        if self.checkpoint:
            return Estimator.load(self.checkpoint, mode=self.mode, options=opts)
        return Estimator.pretrained(self.pretrained, mode=self.mode, options=opts)


def estimate_frames(
    spec: EstimatorSpec,
    positions: Any,
    q: Any,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    chunk: int = 50,
    folder: str | os.PathLike[str] | None = None,
    progress: bool = False,
) -> list[ForceEstimate | str]:
    """Estimate every frame of ``positions (T, K, 3)`` m at ``q (T, 2m)``.

    Returns
    -------
    list
        Per frame, the :class:`ForceEstimate`, or the error message of a frame that admits
        none (the tracker treats it as missing).

    Raises
    ------
    ConfigurationError
        Bad ``workers``/``chunk``, or ``folder`` holds the chunks of other inputs.
    """
    pos = np.asarray(positions, dtype=float)
    qs = np.asarray(q, dtype=float)
    if pos.ndim != 3 or pos.shape[2] != 3 or qs.ndim != 2 or qs.shape[0] != pos.shape[0]:
        raise ConfigurationError(
            f"positions must be (T, K, 3) and q (T, 2m) with the same T, got {pos.shape}, "
            f"{qs.shape}"
        )
    for name, value in (("workers", workers), ("chunk", chunk)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigurationError(f"{name} must be an integer >= 1, got {value!r}")
    T = pos.shape[0]
    key = _key(spec, pos, qs, chunk)
    out_dir = Path(folder) if folder is not None else None
    done: dict[int, dict[str, Any]] = {}
    if out_dir is not None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise DataFileError(f"cannot use {str(out_dir)!r} for frame estimates: {err}") from err
        done = _finished(out_dir, key)
    todo = [(a, min(a + chunk, T)) for a in range(0, T, chunk) if a not in done]
    bar = progress_bar(progress, T, initial=sum(len(v["status"]) for v in done.values()),
                       unit="frame", desc="estimating")  # fmt: skip
    for a, arrays in _run(spec, pos, qs, todo, workers, scheduler):
        if out_dir is not None:
            atomic_savez(out_dir / f"chunk_{a:08d}.npz", key=np.array(key), **arrays)
        done[a] = arrays
        if bar is not None:
            bar.update(len(arrays["status"]))
    if bar is not None:
        bar.close()
    results: list[ForceEstimate | str] = []
    for a in sorted(done):
        results.extend(_unpack(done[a]))
    return results


def _key(spec: EstimatorSpec, pos: np.ndarray, qs: np.ndarray, chunk: int) -> str:
    """The inputs a folder's chunks belong to (estimator, chunking, markers, q)."""
    h = hashlib.sha256()
    h.update(json.dumps({**asdict(spec), "chunk": chunk}, sort_keys=True).encode())
    h.update(np.ascontiguousarray(pos).tobytes())
    h.update(np.ascontiguousarray(qs).tobytes())
    return f"{_FORMAT} {h.hexdigest()[:32]}"


def _finished(folder: Path, key: str) -> dict[int, dict[str, Any]]:
    done: dict[int, dict[str, Any]] = {}
    for path in sorted(folder.glob("chunk_*.npz")):
        try:
            with np.load(path, allow_pickle=False) as data:
                if str(data["key"]) != key:
                    raise ConfigurationError(
                        f"{folder} holds frame estimates of other inputs ({path.name}); use an "
                        "empty folder or the same recording, configuration, estimator and chunk"
                    )
                done[int(path.stem.split("_")[1])] = {k: data[k] for k in data.files if k != "key"}
        except (OSError, ValueError, KeyError, EOFError) as err:
            if isinstance(err, ConfigurationError):
                raise
            continue  # a chunk cut short by an interrupted run is recomputed
    return done


def _run(spec: EstimatorSpec, pos: np.ndarray, qs: np.ndarray, todo: list[tuple[int, int]],
         workers: int, scheduler: str | None) -> Iterator[tuple[int, dict[str, Any]]]:  # fmt: skip
    if not todo:
        return
    spec_d = asdict(spec)
    if scheduler is not None:
        yield from _run_dask(spec_d, pos, qs, todo, workers, scheduler)
        return
    if workers == 1:
        for a, b in todo:
            yield a, _chunk(spec_d, pos[a:b], qs[a:b])
        return
    with process_pool(workers) as pool:
        futures = {pool.submit(_chunk, spec_d, pos[a:b], qs[a:b], True): a for a, b in todo}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()


def _run_dask(spec_d: dict[str, Any], pos: np.ndarray, qs: np.ndarray,
              todo: list[tuple[int, int]], workers: int,
              scheduler: str) -> Iterator[tuple[int, dict[str, Any]]]:  # fmt: skip
    with dask_client(workers, scheduler) as client:
        from dask.distributed import as_completed as dask_completed

        futures = {
            client.submit(_chunk, spec_d, pos[a:b], qs[a:b], True, pure=False): a for a, b in todo
        }
        # results gathered by as_completed's own thread: Ctrl-C meets a plain wait here, not
        # Dask's synchronous machinery (whose cancel callback then fails noisily)
        for fut, result in dask_completed(list(futures), with_results=True):
            yield futures[fut], result


def _chunk(spec_d: dict[str, Any], pos: np.ndarray, qs: np.ndarray,
           worker: bool = False) -> dict[str, Any]:  # fmt: skip
    """Estimate the frames of one chunk (the estimator built once per process). In a worker
    process (``worker``), torch and numpy's BLAS get one thread: the workers are the
    parallelism, and threads on top of them would only compete for the same cores."""
    import time

    from .errors import CtcrError

    key = json.dumps(spec_d, sort_keys=True)
    if worker and not _WORKER.get("threads_limited"):
        import torch

        from ._threads import limit_blas_threads

        torch.set_num_threads(1)
        limit_blas_threads()
        _WORKER["threads_limited"] = True
    if _WORKER.get("key") != key:
        _WORKER["estimator"] = EstimatorSpec(**spec_d).build()
        _WORKER["key"] = key
    est = _WORKER["estimator"]
    n = pos.shape[0]
    f_body = np.full((n, 50, 2), np.nan)
    f_world = np.full((n, 50, 3), np.nan)
    f_std = np.full((n, 50, 2), np.nan)
    s = np.full((n, 50), np.nan)
    converged = np.zeros(n, dtype=bool)
    residual = np.full(n, np.nan)
    elapsed = np.zeros(n)
    status, error, uncertainty, prior = [], [], [], []
    for i in range(n):
        t0 = time.perf_counter()
        try:
            if np.isnan(pos[i]).all():
                raise CtcrError("no markers in this frame")
            r = est.estimate(pos[i], qs[i])
        except CtcrError as err:
            elapsed[i] = time.perf_counter() - t0
            status.append("")
            error.append(str(err) or type(err).__name__)
            uncertainty.append("")
            prior.append("")
            continue
        elapsed[i] = r.elapsed_s
        f_body[i], f_world[i], s[i] = r.f_body, r.f_world, r.s
        if r.f_body_std is not None:
            f_std[i] = r.f_body_std
        converged[i], residual[i] = r.converged, r.residual
        status.append(r.status)
        error.append("")
        uncertainty.append(r.uncertainty)
        prior.append(r.prior)
    return {
        "f_body": f_body, "f_world": f_world, "f_body_std": f_std, "s": s,
        "converged": converged, "residual": residual, "elapsed_s": elapsed,
        "status": np.array(status, dtype=str), "error": np.array(error, dtype=str),
        "uncertainty": np.array(uncertainty, dtype=str), "prior": np.array(prior, dtype=str),
        "mode": np.array(est.mode),
    }  # fmt: skip


def _unpack(arrays: dict[str, Any]) -> list[ForceEstimate | str]:
    out: list[ForceEstimate | str] = []
    mode = str(arrays["mode"])
    for i in range(len(arrays["status"])):
        if str(arrays["error"][i]):
            out.append(str(arrays["error"][i]))
            continue
        std = arrays["f_body_std"][i]
        out.append(
            ForceEstimate(
                s=arrays["s"][i],
                f_body=arrays["f_body"][i],
                f_world=arrays["f_world"][i],
                loads=None,
                mode=mode,
                converged=bool(arrays["converged"][i]),
                residual=float(arrays["residual"][i]),
                elapsed_s=float(arrays["elapsed_s"][i]),
                status=str(arrays["status"][i]),
                f_body_std=None if np.isnan(std).all() else std,
                uncertainty=str(arrays["uncertainty"][i]),
                prior=str(arrays["prior"][i]),
            )  # fmt: skip
        )
    return out

"""The datasets of the protocols: what to generate (:class:`DatasetSpec`), generating or
reusing it in a cache folder (:func:`dataset_for`), the seed of each (scenario, peak count)
and the learned models' training data made from a dataset (:func:`training_data`, with the
unloaded shapes cached next to it: :func:`with_cached_reference`)."""

from __future__ import annotations

import dataclasses
import logging
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_savez
from ..dataset import Dataset, generate_dataset, load_dataset
from ..errors import ConfigurationError, DataFileError
from ..robot import Robot, load_robot
from ..scenario import MarkerLayout, load_scenario

__all__ = [
    "DatasetSpec",
    "dataset_for",
    "protocol_seed",
    "training_data",
    "with_cached_reference",
]

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class DatasetSpec:
    """One dataset to generate: a ``[[dataset]]`` table of a training TOML.

    Attributes
    ----------
    scenario : str
        Scenario name or TOML path.
    n_peaks : int or None
        Gaussian components per sample (1..7); None keeps the scenario's (e.g. the mixed
        counts of ``workspace``).
    n : int
        Samples.
    marker_noise : float or None
        Marker noise standard deviation (m); None keeps the scenario's.
    seed : int
        Sampling seed.
    markers : int or None
        Marker count ``K`` (even layout) instead of the scenario's.
    """

    scenario: str = "scenario2"
    n_peaks: int | None = None
    n: int = 1000
    marker_noise: float | None = None
    seed: int = 0
    markers: int | None = None

    def __post_init__(self) -> None:
        for name in ("n_peaks", "n", "seed"):
            value = getattr(self, name)
            if name == "n_peaks" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigurationError(f"dataset.{name} must be an integer >= 0, got {value!r}")
        if self.n_peaks is not None and not 1 <= self.n_peaks <= 7:
            raise ConfigurationError(f"dataset.n_peaks must be in 1..7, got {self.n_peaks!r}")
        if self.n < 2:
            raise ConfigurationError(f"dataset.n must be >= 2, got {self.n!r}")
        noise = self.marker_noise
        if noise is not None:
            if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not noise >= 0:
                raise ConfigurationError(f"dataset.marker_noise must be >= 0 m, got {noise!r}")
            object.__setattr__(self, "marker_noise", float(noise))
        if self.markers is not None and (
            isinstance(self.markers, bool) or not isinstance(self.markers, int) or self.markers < 3
        ):
            raise ConfigurationError(
                f"dataset.markers must be an integer >= 3, got {self.markers!r}"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], origin: str = "dataset") -> DatasetSpec:
        """From a TOML table; unknown keys raise :class:`ConfigurationError`."""
        known = [f.name for f in dataclasses.fields(cls)]
        if not isinstance(data, Mapping):
            raise ConfigurationError(f"{origin}: expected a table, got {type(data).__name__}")
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigurationError(f"{origin}: unknown key(s) {unknown}; known: {known}")
        try:
            return cls(**data)
        except ConfigurationError as err:
            raise ConfigurationError(f"{origin}: {err}") from err

    def folder_name(self) -> str:
        """A cache folder name unique to the spec."""
        sc = Path(self.scenario).stem
        k = f"_K{self.markers}" if self.markers is not None else ""
        peaks = "scenario" if self.n_peaks is None else self.n_peaks
        noise = "scenario" if self.marker_noise is None else f"{self.marker_noise:g}"
        return f"{sc}_N{peaks}{k}_n{self.n}_noise{noise}_seed{self.seed}"


def dataset_for(
    spec: DatasetSpec,
    robot: Robot | str = "paper_2tube",
    data_dir: str | os.PathLike[str] | None = None,
    workers: int = 1,
    progress: bool = False,
) -> Dataset:
    """Generate the dataset ``spec`` describes (reused from ``data_dir`` when already there).

    Parameters
    ----------
    spec : DatasetSpec
    robot : Robot or str
    data_dir : path, optional
        Cache folder: the dataset lives in ``data_dir / spec.folder_name()`` (a folder of another
        robot gets its name suffixed with the robot hash).
    workers : int
        Generation processes.
    progress : bool
        Progress bar on stderr.

    Returns
    -------
    Dataset
    """
    robot = robot if isinstance(robot, Robot) else load_robot(robot)
    sc = load_scenario(spec.scenario)
    if spec.markers is not None:
        sc = sc.replace(markers=MarkerLayout(kind="even", count=spec.markers))
    out = None
    if data_dir is not None:
        name = spec.folder_name()
        nominal = load_robot(sc.robot) if robot.name == sc.robot else None
        if nominal is None or nominal.hash != robot.hash:
            name += f"_{robot.name}_{robot.hash[:10]}"
        out = Path(data_dir) / name
        if (out / "manifest.json").is_file():
            try:
                ds = load_dataset(out)
                if ds.meta.get("robot_hash") == robot.hash and len(ds) > 0:
                    return ds
            except DataFileError:
                log.info("regenerating %s", out)
    ds = generate_dataset(
        robot,
        sc,
        n=spec.n,
        seed=spec.seed,
        out=out,
        workers=workers,
        n_peaks=spec.n_peaks,
        marker_noise=spec.marker_noise,
        progress=progress,
    )
    if len(ds) < 2:
        raise DataFileError(f"dataset {spec.folder_name()}: only {len(ds)} samples solved")
    return ds


def protocol_seed(scenario: str, n_peaks: int) -> int:
    """Distinct, reproducible seeds per (scenario, peak count): 1000 * scenario seed + N."""
    return 1000 * load_scenario(scenario).seed + n_peaks


# ----------------------------------------------------------------------------------- training data
def training_data(ds: Dataset, name: str, keep_missing: bool = False) -> Any:
    """The training data (``learn.TrainingData``) of ``ds``, named ``name``: samples with
    missing markers kept (``keep_missing``, for an encoding that takes them) or left out."""
    from learn import TrainingData

    return TrainingData.from_dataset(ds, name=name, missing="keep" if keep_missing else "drop")


def with_cached_reference(item: Any, ds: Dataset, robot: Robot, kin: Any, response: bool,
                           progress: bool, workers: int) -> Any:  # fmt: skip
    """``item.with_unloaded(...)``, cached in the dataset folder.

    The cache, ``unloaded.npz`` in ``ds.meta["folder"]``, holds the unloaded markers and frames
    of every sample, keyed by robot hash, K and n and checked against ``item.q``, so a second
    training on the same data skips the solves (one per sample; their cost: docs/results.md,
    "Design notes: experiments and datasets"). Not cached: the ``"response"`` reference, a
    dataset without a folder, an item that has its reference already. A cache that cannot be
    read is recomputed; a folder that cannot be written is left without one.

    Parameters
    ----------
    item : learn.TrainingData
        Made from ``ds`` (:func:`training_data`).
    ds : Dataset
    robot : Robot
    kin : ctcr_est.kinematics.UnloadedKinematics
    response : bool
        The ``"response"`` encoding's reference (never cached).
    progress : bool
        Progress bar on stderr.
    workers : int
        Processes for the solves.

    Returns
    -------
    learn.TrainingData
        ``item`` with its unloaded reference.
    """
    folder = ds.meta.get("folder")
    if response or folder is None or item.unloaded is not None:
        return item.with_unloaded(robot, kin, response, progress=progress, workers=workers)
    from learn import UnloadedReference

    path = Path(folder) / "unloaded.npz"
    key = f"{robot.hash}:K{item.n_markers}:n{item.n}"
    if path.is_file():
        try:
            with np.load(path) as z:
                if (
                    str(z["key"]) == key
                    and z["q"].shape == item.q.shape
                    and np.array_equal(z["q"], item.q)
                ):
                    log.info("%s: unloaded shapes from %s", item.name or "data", path)
                    return dataclasses.replace(item, unloaded=UnloadedReference(z["p0"], z["R0"]))
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as err:
            # a cache cut short (an interrupted run) is recomputed, never trusted
            log.info("ignoring the unloaded-shape cache %s: %s", path, err)
    out = item.with_unloaded(robot, kin, response, progress=progress, workers=workers)
    try:
        atomic_savez(path, key=np.asarray(key), q=item.q, p0=out.unloaded.p0, R0=out.unloaded.R0)
    except OSError as err:  # a read-only dataset folder: just do not cache
        log.info("could not cache the unloaded shapes in %s: %s", path, err)
    return out

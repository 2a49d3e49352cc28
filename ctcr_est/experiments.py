"""Evaluation protocols of the seed paper (Sec. III) and the training workflows the CLI runs.

Every protocol generates (or reuses, with ``data_dir``) its datasets with
:func:`ctcr_est.generate_dataset`, splits every dataset 60/40 into train and test
(:meth:`ctcr_est.Dataset.split`, seeded), trains with :mod:`learn` and reports the paper's error
metric on the test split: :func:`ctcr_est.metrics.profile_error` per test sample (the mean over
the 50 profile samples of the Euclidean norm of the difference, N/m), then the mean over the
test samples. The standard error of that mean is reported beside it.

Protocols (``run_table(name)``):

``"2"``
    Table II: error of a single-mode DDCA against the number of markers ``l`` in
    {185, 37, 18, 12, 9}, scenario 1, one peak.
``"3"``
    Table III: scenarios 1-3 x peaks 1-3 x {MLP, DDCA-transfer, DDCA-transfer-opt}, for the
    headline ``"deflection"`` encoding and the paper's raw one (optionally a hybrid row). The
    cell for N peaks is a model trained on the datasets with 1..N peaks only (in that order for
    the DDCA; their union for the MLP, whose depth is N) and tested on the test split of the
    N-peak dataset.
``"peaks7"``
    DDCA-transfer-opt over 1 -> 7 peaks in scenario 1, tested on the 7-peak test split.
``"encodings"``
    Raw positions vs the frame-invariant vs the deflection encoding (single-mode DDCA,
    scenario 2, one peak), tested on clean test markers and on markers shifted by a constant
    calibration offset.
``"scale"``
    The headline DDCA-transfer-opt cells of Table III with 1k / 5k / 20k samples per dataset.

Other public functions: :func:`train_model` (``ctcr-est train``), :func:`train_from_config`
(``ctcr-est train --config``), :func:`evaluate_model`, :func:`load_recorded`,
:func:`simulate_recorded`, :func:`adapt_checkpoint` (``ctcr-est adapt``) and
:func:`reality_gap_experiment`.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import math
import os
import platform
import sys
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ._io import atomic_savez, atomic_write_text
from ._toml import tomllib
from .dataset import Dataset, generate_dataset, load_dataset
from .errors import CheckpointMismatchError, ConfigurationError, DataFileError, MeasurementError
from .metrics import profile_error
from .robot import Robot, load_robot
from .scenario import MarkerLayout, Scenario, load_scenario

__all__ = [
    "PAPER",
    "TABLES",
    "Cell",
    "ResultTable",
    "DatasetSpec",
    "TrainConfig",
    "TrainResult",
    "AdaptResult",
    "TRAINING_DEFAULTS",
    "HYBRID_PRIOR_SCALE",
    "dataset_for",
    "default_training",
    "test_error",
    "evaluate_model",
    "table_markers",
    "table_scenarios",
    "table_peaks7",
    "table_encodings",
    "run_table",
    "train_model",
    "load_train_config",
    "train_from_config",
    "load_recorded",
    "simulate_recorded",
    "adapt_checkpoint",
    "reality_gap_experiment",
]

log = logging.getLogger(__name__)

TABLES: tuple[str, ...] = ("2", "3", "peaks7", "encodings", "scale")
"""Names accepted by :func:`run_table` (``ctcr-est evaluate --table``)."""

PAPER: dict[str, Any] = {
    "table2": {185: 0.039, 37: 0.020, 18: 0.015, 12: 0.018, 9: 0.0195},
    "table3": {
        "scenario1": {
            "MLP": (0.044, 0.055, 0.066),
            "DDCA-transfer": (0.031, 0.066, 0.070),
            "DDCA-transfer-opt": (0.030, 0.041, 0.050),
        },
        "scenario2": {
            "MLP": (0.050, 0.062, 0.071),
            "DDCA-transfer": (0.040, 0.050, 0.058),
            "DDCA-transfer-opt": (0.040, 0.049, 0.057),
        },
        "scenario3": {
            "MLP": (0.047, 0.058, 0.074),
            "DDCA-transfer": (0.057, 0.063, 0.072),
            "DDCA-transfer-opt": (0.043, 0.056, 0.071),
        },
    },
    "peaks7": 0.097,
}
"""The seed paper's figures (its "RMSE", our ``profile_error``; the paper writes N for N/m)."""

TRAINING_DEFAULTS: dict[str, Any] = {
    "alpha": 1e-3,
    "max_epochs": 3000,
    "n_iter_no_change": 50,
    "num_threads": 1,
}
"""Our deviations from the paper's Table I (``learn.TrainingOptions`` defaults) in the tables and
the shipped model: the L2 term ``alpha`` 1e-3 instead of 0.1 (with standardised targets the
paper's 0.1 over-regularises: scenario 2, one peak, 0.086 vs 0.045 N/m), and stopping on the
validation loss with patience 50 over at most 3000 epochs instead of 10 over 200."""

CALIBRATION_OFFSET = (5e-4, 0.0, 0.0)
"""The default calibration offset (m) of the encodings table and the reality-gap experiment:
0.5 mm along the base x axis, perpendicular to the straight robot."""


# ------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Cell:
    """One measured figure.

    Attributes
    ----------
    row, column : str
        Where it sits in its table.
    error : float
        Mean test profile error (N/m).
    sem : float
        Standard error of that mean (N/m): per-sample standard deviation / sqrt(n_test).
    n_test : int
        Test samples.
    paper : float or None
        The seed paper's figure for the cell, when it has one (N/m).
    info : dict
        Cascade counts, training time (s) and the like.
    """

    row: str
    column: str
    error: float
    sem: float
    n_test: int
    paper: float | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def meets_paper(self) -> bool | None:
        """``error <= paper`` (None without a paper figure)."""
        return None if self.paper is None else bool(self.error <= self.paper)


@dataclass(frozen=True)
class ResultTable:
    """A regenerated table: cells, caption and the settings that made it.

    Attributes
    ----------
    name : str
        ``"2"``, ``"3"``, ``"peaks7"`` or ``"encodings"``.
    title, caption : str
        Markdown heading text and the protocol description.
    rows, columns : tuple of str
        Display order.
    cells : tuple of Cell
    settings : dict
        Noise, n, seeds, options, machine, date, elapsed time.
    """

    name: str
    title: str
    caption: str
    rows: tuple[str, ...]
    columns: tuple[str, ...]
    cells: tuple[Cell, ...]
    settings: dict[str, Any] = field(default_factory=dict)

    def cell(self, row: str, column: str) -> Cell:
        """The cell at ``(row, column)``; :class:`ConfigurationError` when there is none."""
        for c in self.cells:
            if c.row == row and c.column == column:
                return c
        raise ConfigurationError(f"table {self.name!r} has no cell ({row!r}, {column!r})")

    def to_markdown(self) -> str:
        """The table as markdown: ``ours ± sem (paper)`` per cell, bold where ours misses."""
        lines = [f"### {self.title}", "", self.caption, ""]
        lines.append("| | " + " | ".join(self.columns) + " |")
        lines.append("| --- |" + " --- |" * len(self.columns))
        for r in self.rows:
            out = []
            for col in self.columns:
                try:
                    c = self.cell(r, col)
                except ConfigurationError:
                    out.append("")
                    continue
                text = f"{c.error:.4f} ± {c.sem:.4f}"
                if c.paper is not None:
                    text += f" ({c.paper:.4g})"
                    if not c.meets_paper:
                        text = f"**{text}**"
                out.append(text)
            lines.append(f"| {r} | " + " | ".join(out) + " |")
        s = self.settings
        lines += [
            "",
            f"Errors in N/m on the test splits (`ours ± standard error (paper)`; bold: above the "
            f"paper's figure). Marker noise {s.get('noise', 0.0) * 1e3:g} mm; "
            f"{s.get('elapsed_s', 0.0):.0f} s on {s.get('machine', '?')}, {s.get('date', '?')}.",
        ]
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-serialisable)."""
        return {
            "name": self.name,
            "title": self.title,
            "caption": self.caption,
            "rows": list(self.rows),
            "columns": list(self.columns),
            "cells": [dataclasses.asdict(c) for c in self.cells],
            "settings": self.settings,
        }


def _machine() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} CPU(s), torch {torch.__version__} ({torch.get_num_threads()} thread(s))"


def _settings(noise: float, n: int, extra: Mapping[str, Any], t0: float) -> dict[str, Any]:
    return {
        "noise": float(noise),
        "n": int(n),
        "train_fraction": 0.6,
        **dict(extra),
        "elapsed_s": time.perf_counter() - t0,
        "machine": _machine(),
        "date": datetime.date.today().isoformat(),
        "python": platform.python_version(),
    }


# ------------------------------------------------------------------------------------- data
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


def _seed(scenario: str, n_peaks: int) -> int:
    """Distinct, reproducible seeds per (scenario, peak count): 1000 * scenario seed + N."""
    return 1000 * load_scenario(scenario).seed + n_peaks


def test_error(model: Any, ds: Any) -> tuple[float, float, np.ndarray]:
    """The paper's error of ``model`` on ``ds``, per sample and averaged.

    Parameters
    ----------
    model : learn.ForceModel
    ds : Dataset or TrainingData
        ``markers (n, K, 3)`` m, ``q (n, 2m)``, ``f_body (n, 50, 2)`` N/m.

    Returns
    -------
    mean, sem : float
        Mean of the per-sample errors (N/m) and its standard error.
    per_sample : ndarray, shape (n,)
        :func:`ctcr_est.metrics.profile_error` of every sample (last cascade), N/m.
    """
    pred = model.predict_all(np.asarray(ds.markers), np.asarray(ds.q))[-1]
    per = np.asarray(profile_error(pred, np.asarray(ds.f_body)))
    n = per.shape[0]
    sem = float(per.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    return float(per.mean()), sem, per


def _td(ds: Dataset, name: str, keep_missing: bool = False) -> Any:
    """Training data of ``ds``: samples with missing markers kept (for an encoding that takes
    them) or left out."""
    from learn import TrainingData

    return TrainingData.from_dataset(ds, name=name, missing="keep" if keep_missing else "drop")


def _union(items: list[Any]) -> Any:
    """One TrainingData holding every sample of ``items`` (same K, m, options)."""
    from learn import TrainingData, UnloadedReference

    def cat(name: str) -> Any:
        vals = [getattr(it, name) for it in items]
        return None if any(v is None for v in vals) else np.concatenate(vals)

    refs = [it.unloaded for it in items]
    ref = UnloadedReference.concatenate(refs) if all(r is not None for r in refs) else None
    return TrainingData(
        markers=cat("markers"), q=cat("q"), f_body=cat("f_body"), f_world=cat("f_world"),
        name=" + ".join(it.name for it in items), unloaded=ref,
        markers_clean=cat("markers_clean"),
        marker_noise=max(it.marker_noise for it in items),
        max_missing=max(it.max_missing for it in items),
    )  # fmt: skip


def _with_cached_reference(item: Any, ds: Dataset, robot: Robot, kin: Any, response: bool,
                           progress: bool, workers: int) -> Any:  # fmt: skip
    """``item.with_unloaded(...)``, cached in the dataset folder (``unloaded.npz``: the unloaded
    markers and frames of every sample, keyed by robot hash and K) so a second training on the
    same data skips the solves (one per sample, about 13 ms on average for the workspace)."""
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


def default_training() -> Any:
    """The training options the tables use by default (:data:`TRAINING_DEFAULTS`)."""
    from learn import TrainingOptions

    return TrainingOptions(**TRAINING_DEFAULTS)


def _options(network: Any, training: Any, progress: bool) -> tuple[Any, Any]:
    from learn import NetworkOptions

    network = network or NetworkOptions()
    training = training or default_training()
    if training.progress != progress:
        training = dataclasses.replace(training, progress=progress)
    return network, training


def _bar(total: int, desc: str, progress: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, disable=not progress, file=sys.stderr)


def _cascades_per_dataset(model: Any) -> list[int]:
    counts: dict[int, int] = {}
    for h in model.history:
        if h.get("kind") == "cascade" and h.get("kept") and h.get("round", 0) == 0:
            counts[int(h["dataset"])] = counts.get(int(h["dataset"]), 0) + 1
    return [counts[k] for k in sorted(counts)]


# ------------------------------------------------------------------------------------- tables
def table_markers(
    *,
    counts: Sequence[int] = (185, 37, 18, 12, 9),
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
) -> ResultTable:
    """Table II: single-mode DDCA error against the number of markers (scenario 1, one peak).

    Parameters
    ----------
    counts : sequence of int
        Marker counts ``l`` (evenly spaced on (0, S]).
    noise : float
        Marker noise standard deviation (m), training and test.
    n : int
        Samples per dataset (60 % train, 40 % test).
    workers, data_dir, progress
        See :func:`dataset_for`.
    network, training : learn.NetworkOptions, learn.TrainingOptions, optional

    Returns
    -------
    ResultTable
        One row, one column per marker count.
    """
    from learn import train_ddca

    t0 = time.perf_counter()
    network, training = _options(network, training, False)
    robot = load_robot("paper_2tube")
    cells = []
    bar = _bar(len(counts), "table II", progress)
    for K in counts:
        spec = DatasetSpec("scenario1", 1, n, noise, _seed("scenario1", 1), int(K))
        ds = dataset_for(spec, robot, data_dir, workers)
        tr, te = ds.split(0.6, seed=0)
        t1 = time.perf_counter()
        model = train_ddca(
            _td(tr, f"scenario1 N=1 K={K}"),
            robot=robot,
            mode="single",
            network=network,
            training=training,
        )
        err, sem, _ = test_error(model, te)
        cells.append(
            Cell(
                "DDCA",
                f"l = {K}",
                err,
                sem,
                len(te),
                PAPER["table2"].get(int(K)),
                {"cascades": model.n_cascades, "train_s": time.perf_counter() - t1},
            )
        )
        bar.update(1)
    bar.close()
    caption = (
        "Protocol: scenario 1 (zero configuration), one Gaussian peak along d1, "
        f"{n} samples per marker count (the same loads for every count), 60/40 train/test split; "
        "a single-mode DDCA (cascades added until the validation error improves by less than "
        f"{network.cascade_tol} N/m), hidden {network.hidden}, raw encoding; markers evenly "
        "spaced on (0, S]. Paper's figures in parentheses."
    )
    return ResultTable(
        "2",
        "Table II: error against the number of markers",
        caption,
        ("DDCA",),
        tuple(f"l = {K}" for K in counts),
        tuple(cells),
        _settings(noise, n, {"network": network.to_dict(), "training": training.to_dict()}, t0),
    )


HEADLINE_ENCODING = "response"
"""The learned models' input encoding of our headline rows (``learn.features``)."""

OUR_ENCODINGS = ("deflection", "response")
"""Encodings trained with our recipe (linear first cascade, cumulative transfer); the others
(``raw``, ``invariant``) keep the paper's recipe."""

METHOD_SLUGS = {
    "MLP": "mlp",
    "DDCA-transfer": "ddca-transfer",
    "DDCA-transfer-opt": "ddca-transfer-opt",
}
"""File-name form of each Table III method (``--save-models``)."""


def _cumulative(encoding: str) -> bool:
    """Whether the DDCA rows of ``encoding`` train each dataset's cascades on the union so far.

    Our encodings do (our protocol, see docs/results.md); the paper's encodings keep the
    paper's protocol (each cascade sees its own dataset only).
    """
    return encoding in OUR_ENCODINGS


ENCODING_ROWS = ("raw", "invariant", "deflection", "response")
"""Rows of the encodings table."""


def _network_for(network: Any, encoding: str) -> Any:
    """The network options of a row group: our encodings add the linear first cascade."""
    return dataclasses.replace(network, encoding=encoding, linear_cascade=encoding in OUR_ENCODINGS)


def _row_name(scenario: str, method: str, encoding: str) -> str:
    suffix = "" if encoding == HEADLINE_ENCODING else f" ({encoding})"
    return f"{Path(scenario).stem} {method}{suffix}"


def model_file(scenario: str, n_peaks: int, method: str, encoding: str) -> str:
    """``{scenario}_N{n}_{row}.safetensors``: ``row`` the method's slug, ``-raw`` (etc.) for the
    comparison encodings."""
    slug = METHOD_SLUGS.get(method, method.lower())
    suffix = "" if encoding == HEADLINE_ENCODING else f"-{encoding}"
    return f"{Path(scenario).stem}_N{n_peaks}_{slug}{suffix}.safetensors"


def _train_cell(
    method: str,
    trains: list[Any],
    robot: Robot,
    n_peaks: int,
    network: Any,
    training: Any,
    scenario: Mapping[str, Any],
) -> tuple[Any, dict[str, Any]]:
    """One Table III model (MLP on the union, or a DDCA transfer protocol) and its info."""
    from learn import train_ddca, train_mlp

    t1 = time.perf_counter()
    if method == "MLP":
        model = train_mlp(
            trains, robot=robot, depth=n_peaks, network=network, training=training,
            scenario=scenario,
        )  # fmt: skip
        info: dict[str, Any] = {"depth": n_peaks}
    else:
        cumulative = _cumulative(network.encoding)
        model = train_ddca(
            trains, robot=robot, mode="transfer" if method == "DDCA-transfer" else "transfer_opt",
            network=network, training=training, scenario=scenario, cumulative=cumulative,
        )  # fmt: skip
        info = {
            "cascades": model.n_cascades,
            "cascades_per_dataset": _cascades_per_dataset(model),
            "cumulative": cumulative,
        }
    info["train_s"] = time.perf_counter() - t1
    return model, info


HYBRID_PRIOR_SCALE: dict[str, float | tuple[float, ...]] = {
    "clean": 1e6,
    "noisy": (1e4, 16.0, 16.0),
}
"""The hybrid row's prior covariance factor (``EstimatorOptions.prior_scale``, per N for noisy
markers) for noise-free and 0.1 mm-noise markers, chosen on validation seeds among 1e2 / 1e4 /
1e6 and 16 / 1e2 / 1e4 (docs/results.md). The estimator's default (16, 4, 8) was chosen for the
raw shipped model; this model's validation residual is 10-100x smaller, so on clean markers
that prior pins Ipopt to the Gaussian-mixture fit of its profile (1e6 leaves a warm start)."""


def hybrid_test_error(
    model: Any,
    ds: Any,
    n_loads: int,
    noise: float,
    prior_scale: float | tuple[float, ...] | None = None,
) -> tuple[float, float, np.ndarray, dict[str, Any]]:
    """The hybrid estimator (``model`` as warm start and prior, then Ipopt) on a test split.

    Parameters
    ----------
    model : learn.ForceModel
    ds : TrainingData or Dataset
        ``markers (n, K, 3)`` m, ``q (n, 2m)``, ``f_body (n, 50, 2)`` N/m.
    n_loads : int
        Gaussians of the refinement (the test split's peak count).
    noise : float
        The markers' noise (m); 0 weights the misfit at the model-error level, 1 um.
    prior_scale : float, optional
        The hybrid prior's covariance factor; default :data:`HYBRID_PRIOR_SCALE` for the noise.

    Returns
    -------
    mean, sem : float
        Mean profile error (N/m) and its standard error.
    per_sample : ndarray, shape (n,)
    info : dict
        ``fallbacks`` (estimates that kept the DDCA profile), ``median_ms``.
    """
    from .estimator import Estimator, EstimatorOptions

    directions = "d1" if not np.any(np.asarray(ds.f_body)[..., 1]) else "d1d2"
    sigma = noise if noise > 0 else 1e-6
    scale = prior_scale
    if scale is None:
        scale = HYBRID_PRIOR_SCALE["noisy" if noise > 0 else "clean"]
    from solvers.inverse import InverseOptions

    est = Estimator(
        model.robot, "hybrid", model=model,
        options=EstimatorOptions(
            n_loads=n_loads, marker_noise=sigma, max_loads=max(3, n_loads), prior_scale=scale
        ),
        inverse_options=InverseOptions(marker_noise=sigma, directions=directions, ipopt_tol=1e-6,
                                       max_iter=50),
    )  # fmt: skip
    per, times, fallbacks = [], [], 0
    for i in range(len(ds.q)):
        r = est.estimate(np.asarray(ds.markers[i]), np.asarray(ds.q[i]))
        per.append(float(profile_error(r.f_body, np.asarray(ds.f_body[i]))))
        times.append(r.elapsed_s)
        fallbacks += int(not r.converged)
    arr = np.asarray(per)
    sem = float(arr.std(ddof=1) / math.sqrt(len(arr))) if len(arr) > 1 else float("nan")
    info = {
        "fallbacks": fallbacks,
        "median_ms": 1e3 * float(np.median(times)),
        "n_loads": n_loads,
        "prior_scale": scale,
    }
    return float(arr.mean()), sem, arr, info


def table_scenarios(
    *,
    scenarios: Sequence[str] = ("scenario1", "scenario2", "scenario3"),
    peaks: Sequence[int] = (1, 2, 3),
    methods: Sequence[str] = ("MLP", "DDCA-transfer", "DDCA-transfer-opt"),
    encodings: Sequence[str] = (HEADLINE_ENCODING, "raw"),
    hybrid: bool = False,
    save_models: str | os.PathLike[str] | None = None,
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
) -> ResultTable:
    """Table III: scenarios x peak counts x {MLP, DDCA-transfer, DDCA-transfer-opt} x encodings.

    The cell for ``N`` peaks is a model trained from scratch on the training splits of the
    datasets with 1..N peaks (DDCA: in that order, :func:`learn.train_ddca` with
    ``mode="transfer"`` or ``"transfer_opt"``; MLP: their union, depth N, as the paper's
    "layer depth equal to the force peaks") and tested on the N-peak test split. Rows of the
    headline encoding (:data:`HEADLINE_ENCODING`) train each dataset's cascades on the union of
    the datasets so far (``cumulative=True``); the rows of other encodings (named
    ``"<scenario> <method> (<encoding>)"``) keep the paper's protocol.

    Parameters
    ----------
    scenarios : sequence of str
    peaks : sequence of int
        Peak counts (ascending); every count up to ``max(peaks)`` is generated.
    methods : sequence of str
        Any of "MLP", "DDCA-transfer", "DDCA-transfer-opt".
    encodings : sequence of str
        Input encodings, one row group each (the first is usually the headline one).
    hybrid : bool
        Add a row ``"<scenario> hybrid"``: the first encoding's DDCA-transfer-opt as warm start
        and prior of Ipopt (N Gaussians, the test split's peak count), on the same test split.
    save_models : path, optional
        Keep every cell's model as ``DIR/{scenario}_N{n}_{row}.safetensors``
        (:func:`model_file`), loadable with :meth:`ctcr_est.Estimator.load`.
    noise, n, workers, data_dir, network, training, progress
        As in :func:`table_markers`.

    Returns
    -------
    ResultTable
        Rows ``"<scenario> <method>[ (<encoding>)]"``, columns ``"N = 1"`` ...
    """
    from learn import save_checkpoint

    t0 = time.perf_counter()
    bad = sorted(set(methods) - set(METHOD_SLUGS))
    if bad:
        raise ConfigurationError(f"methods: unknown {bad}; known: {list(METHOD_SLUGS)}")
    if not encodings:
        raise ConfigurationError("encodings: name at least one")
    if hybrid and "DDCA-transfer-opt" not in methods:
        raise ConfigurationError("hybrid: needs the DDCA-transfer-opt row (its prior)")
    if sorted(set(peaks)) != list(peaks) or not peaks or min(peaks) < 1:
        raise ConfigurationError(f"peaks must be ascending counts >= 1, got {list(peaks)}")
    network, training = _options(network, training, False)
    robot = load_robot("paper_2tube")
    out_dir = Path(save_models) if save_models is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    cells = []
    n_cells = len(scenarios) * len(peaks) * (len(methods) * len(encodings) + int(hybrid))
    bar = _bar(n_cells, "table III", progress)
    rows: list[str] = []
    for sc in scenarios:
        splits = {}
        for N in range(1, max(peaks) + 1):
            ds = dataset_for(DatasetSpec(sc, N, n, noise, _seed(sc, N)), robot, data_dir, workers)
            tr, te = ds.split(0.6, seed=0)
            splits[N] = (_td(tr, f"{sc} N={N}"), _td(te, f"{sc} N={N} test"))
        paper = PAPER["table3"].get(Path(sc).stem, {})
        for enc in encodings:
            rows += [_row_name(sc, m, enc) for m in methods]
        if hybrid:
            rows.append(f"{Path(sc).stem} hybrid")
        for N in peaks:
            trains = [splits[k][0] for k in range(1, N + 1)]
            test = splits[N][1]
            # the training domain in train_model's layout, so Estimator.load can check ranges
            description = {
                "datasets": [
                    {"scenario": Path(sc).stem, "n_peaks": k, "n": n, "marker_noise": noise,
                     "seed": _seed(sc, k)}
                    for k in range(1, N + 1)
                ],
                "markers": load_scenario(sc).markers.to_dict(),
            }  # fmt: skip
            for enc in encodings:
                net = _network_for(network, enc)
                for method in methods:
                    model, info = _train_cell(method, trains, robot, N, net, training, description)
                    err, sem, per = test_error(model, test)
                    ref = paper.get(method)
                    cells.append(
                        Cell(_row_name(sc, method, enc), f"N = {N}", err, sem, per.shape[0],
                             None if ref is None else ref[N - 1], info)
                    )  # fmt: skip
                    if out_dir is not None:
                        save_checkpoint(model, out_dir / model_file(sc, N, method, enc))
                    if hybrid and enc == encodings[0] and method == "DDCA-transfer-opt":
                        prior_model = model
                    bar.update(1)
            if hybrid:
                t1 = time.perf_counter()
                err, sem, per, info = hybrid_test_error(prior_model, test, N, noise)
                info["test_s"] = time.perf_counter() - t1
                ref = paper.get("DDCA-transfer-opt")
                cells.append(
                    Cell(f"{Path(sc).stem} hybrid", f"N = {N}", err, sem, per.shape[0],
                         None if ref is None else ref[N - 1], info)
                )  # fmt: skip
                bar.update(1)
    bar.close()
    caption = (
        f"Protocol: per scenario, datasets with 1, 2, 3 peaks of {n} samples each, split 60/40; "
        "the cell for N peaks is trained from scratch on the training splits of the 1..N-peak "
        "datasets and tested on the N-peak test split. DDCA-transfer: one cascade per dataset; "
        "DDCA-transfer-opt: cascades per dataset until the validation error improves by less "
        f"than {network.cascade_tol} N/m (at most {network.max_cascades}); MLP: the union of the "
        f"1..N-peak training splits, N hidden layers (the paper's 'layer depth equal to the force "
        f"peaks'). Hidden {network.hidden}. Rows without a suffix: the {HEADLINE_ENCODING!r} "
        "encoding, the DDCA starting with a closed-form linear cascade and each dataset's "
        "cascades trained on the union of the datasets so far; rows "
        "with '(raw)' etc.: that encoding with the paper's protocol (each cascade on its own "
        "dataset). Forces along d1, 12 markers evenly spaced on (0, S] (none missing in "
        "scenario 3)."
        + (" 'hybrid': the first row group's DDCA-transfer-opt as warm start and prior of Ipopt "
           "with N Gaussians (the test split's peak count), prior covariance factor "
           f"{HYBRID_PRIOR_SCALE['noisy' if noise > 0 else 'clean']} (per N), the paper's figure "
           "for DDCA-transfer-opt beside it." if hybrid else "")
    )  # fmt: skip
    return ResultTable(
        "3",
        "Table III: scenarios 1-3, 1-3 peaks",
        caption,
        tuple(rows),
        tuple(f"N = {N}" for N in peaks),
        tuple(cells),
        _settings(
            noise, n,
            {"network": network.to_dict(), "training": training.to_dict(),
             "encodings": list(encodings), "hybrid": hybrid},
            t0,
        ),
    )  # fmt: skip


def table_peaks7(
    *,
    max_peaks: int = 7,
    encodings: Sequence[str] = (HEADLINE_ENCODING, "raw"),
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
) -> ResultTable:
    """The 7-peak experiment: DDCA-transfer-opt over 1 -> 7 peaks in scenario 1.

    One row per encoding (the headline one with each dataset's cascades trained on the union of
    the datasets so far, the others with the paper's protocol).

    Returns
    -------
    ResultTable
        One cell per encoding: the error on the ``max_peaks``-peak test split (paper: 0.097
        N/m); the info holds the error on every earlier peak count's test split too.
    """
    from learn import train_ddca

    t0 = time.perf_counter()
    network, training = _options(network, training, False)
    robot = load_robot("paper_2tube")
    trains, tests = [], []
    bar = _bar(max_peaks + len(encodings), "7 peaks", progress)
    for N in range(1, max_peaks + 1):
        ds = dataset_for(
            DatasetSpec("scenario1", N, n, noise, _seed("scenario1", N)), robot, data_dir, workers
        )
        tr, te = ds.split(0.6, seed=0)
        trains.append(_td(tr, f"scenario1 N={N}"))
        tests.append(_td(te, f"scenario1 N={N} test"))
        bar.update(1)
    cells = []
    rows = []
    for enc in encodings:
        t1 = time.perf_counter()
        model = train_ddca(
            trains, robot=robot, mode="transfer_opt", training=training,
            network=_network_for(network, enc), cumulative=_cumulative(enc),
        )  # fmt: skip
        bar.update(1)
        err, sem, per = test_error(model, tests[-1])
        per_peak = {f"N = {k + 1}": test_error(model, t)[0] for k, t in enumerate(tests)}
        row = "DDCA-transfer-opt" + ("" if enc == HEADLINE_ENCODING else f" ({enc})")
        rows.append(row)
        cells.append(
            Cell(
                row,
                f"N = {max_peaks}",
                err,
                sem,
                per.shape[0],
                PAPER["peaks7"] if max_peaks == 7 else None,
                {
                    "cascades": model.n_cascades,
                    "cascades_per_dataset": _cascades_per_dataset(model),
                    "cumulative": _cumulative(enc),
                    "train_s": time.perf_counter() - t1,
                    "error_per_peak_count": per_peak,
                },
            )
        )
    bar.close()
    counts = "; ".join(f"{c.row}: {c.info['cascades_per_dataset']}" for c in cells)
    caption = (
        f"Protocol: scenario 1, datasets with 1..{max_peaks} peaks of {n} samples, split 60/40; "
        f"one DDCA-transfer-opt trained over 1 -> {max_peaks} peaks, tested on the "
        f"{max_peaks}-peak test split; the row without a suffix uses the {HEADLINE_ENCODING!r} "
        "encoding, a linear first cascade and each dataset's cascades trained on the union so "
        "far, '(raw)' the "
        f"paper's encoding and protocol. Cascades per dataset: {counts}."
    )
    return ResultTable(
        "peaks7",
        f"{max_peaks}-peak experiment (scenario 1)",
        caption,
        tuple(rows),
        (f"N = {max_peaks}",),
        tuple(cells),
        _settings(
            noise,
            n,
            {
                "network": network.to_dict(),
                "training": training.to_dict(),
                "encodings": list(encodings),
            },
            t0,
        ),  # fmt: skip
    )


def table_scale(
    *,
    sizes: Sequence[int] = (1000, 5000, 20000),
    scenarios: Sequence[str] = ("scenario1", "scenario2", "scenario3"),
    peaks: Sequence[int] = (1, 2, 3),
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
    save_models: str | os.PathLike[str] | None = None,
) -> ResultTable:
    """Data scale: the headline DDCA-transfer-opt cells of Table III with more samples.

    For every size, the datasets hold ``size`` samples (split 60/40 as in Table III; the size
    ``n`` argument is ignored); same seeds as Table III, so the 1000-sample row is its
    DDCA-transfer-opt row. The paper's (1000-sample) figure stands beside every cell.

    Returns
    -------
    ResultTable
        Rows ``"<scenario> n = <size>"``, columns ``"N = 1"`` ...
    """
    t0 = time.perf_counter()
    if not sizes or any(isinstance(v, bool) or not isinstance(v, int) or v < 10 for v in sizes):
        raise ConfigurationError(f"sizes must be integers >= 10, got {list(sizes)}")
    cells, rows = [], []
    for sc in scenarios:
        for size in sizes:
            sub = table_scenarios(
                scenarios=(sc,), peaks=peaks, methods=("DDCA-transfer-opt",),
                encodings=(HEADLINE_ENCODING,), noise=noise, n=size, workers=workers,
                data_dir=data_dir, network=network, training=training, progress=progress,
                save_models=None if save_models is None else Path(save_models) / f"n{size}",
            )  # fmt: skip
            row = f"{Path(sc).stem} n = {size}"
            rows.append(row)
            for c in sub.cells:
                cells.append(dataclasses.replace(c, row=row, info={**c.info, "n": size}))
    network, training = _options(network, training, False)
    caption = (
        "Data scale: the headline DDCA-transfer-opt of Table III (the "
        f"{HEADLINE_ENCODING!r} encoding, a linear first cascade, cascades on the union of the "
        "datasets so far) with "
        f"{', '.join(str(v) for v in sizes)} samples per dataset, split 60/40, same seeds; the "
        "paper's 1000-sample figure in parentheses."
    )
    return ResultTable(
        "scale",
        "Data scale: DDCA-transfer-opt against samples per dataset",
        caption,
        tuple(rows),
        tuple(f"N = {N}" for N in peaks),
        tuple(cells),
        _settings(
            noise,
            int(max(sizes)),
            {"sizes": list(sizes), "network": network.to_dict(), "training": training.to_dict()},
            t0,
        ),  # fmt: skip
    )


def table_encodings(
    *,
    offset: Sequence[float] = CALIBRATION_OFFSET,
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
) -> ResultTable:
    """Raw vs frame-invariant vs deflection encoding, with and without a calibration offset.

    Single-mode DDCA, scenario 2, one peak; the offset (m, base frame) is added to every test
    marker (training data stay clean of it).

    Returns
    -------
    ResultTable
        Rows "raw", "invariant", "deflection", "response" (ours with the linear first
        cascade); columns "test as recorded", "test + offset".
    """
    from learn import train_ddca

    t0 = time.perf_counter()
    off = np.asarray(offset, dtype=float)
    if off.shape != (3,) or not np.isfinite(off).all():
        raise ConfigurationError(f"offset must be 3 finite numbers (m), got {offset!r}")
    network, training = _options(network, training, False)
    robot = load_robot("paper_2tube")
    ds = dataset_for(
        DatasetSpec("scenario2", 1, n, noise, _seed("scenario2", 1)), robot, data_dir, workers
    )
    tr, te = ds.split(0.6, seed=0)
    shifted = dataclasses.replace(te, markers=te.markers + off)
    cells = []
    cols = ("test as recorded", f"test + {np.linalg.norm(off) * 1e3:g} mm offset")
    bar = _bar(len(ENCODING_ROWS), "encodings", progress)
    for enc in ENCODING_ROWS:
        t1 = time.perf_counter()
        net = _network_for(network, enc)
        model = train_ddca(
            _td(tr, f"scenario2 N=1 {enc}"),
            robot=robot,
            mode="single",
            network=net,
            training=training,
        )
        info = {"cascades": model.n_cascades, "train_s": time.perf_counter() - t1}
        for col, test in zip(cols, (te, shifted)):
            err, sem, per = test_error(model, test)
            cells.append(Cell(enc, col, err, sem, per.shape[0], None, info))
        bar.update(1)
    bar.close()
    caption = (
        f"Protocol: scenario 2, one peak, {n} samples, split 60/40; a single-mode DDCA per "
        "encoding (hidden "
        f"{network.hidden}); the offset column adds a constant ({', '.join(f'{v * 1e3:g}' for v in off)}) mm shift to "
        "every test marker (a calibration error of the tracking system; training data are "
        "not shifted)."
    )
    return ResultTable(
        "encodings",
        "Input encodings: raw positions, frame-invariant features, deflections",
        caption,
        ENCODING_ROWS,
        cols,
        tuple(cells),
        _settings(
            noise,
            n,
            {
                "offset_m": off.tolist(),
                "network": network.to_dict(),
                "training": training.to_dict(),
            },
            t0,
        ),
    )


def run_table(
    name: str,
    *,
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
    **options: Any,
) -> ResultTable:
    """Run the protocol ``name`` (one of :data:`TABLES`); see the module docstring.

    Parameters
    ----------
    name : {"2", "3", "peaks7", "encodings", "scale"}
    noise : float
        Marker noise standard deviation (m) of every dataset (0.1 mm: ``1e-4``).
    n : int
        Samples per dataset (the paper's 1000).
    workers : int
        Dataset generation processes.
    data_dir : path, optional
        Cache of generated datasets (reused).
    network, training : learn.NetworkOptions, learn.TrainingOptions, optional
        Defaults: the paper's (hidden 480, Table I), one torch thread.
    progress : bool
        tqdm bars on stderr.
    **options
        Further keyword arguments of the table's function (e.g. ``scenarios``, ``peaks``,
        ``encodings``, ``hybrid``, ``save_models`` for Table III, ``sizes`` for ``"scale"``);
        one it does not take raises :class:`ConfigurationError`.

    Returns
    -------
    ResultTable
    """
    import inspect

    funcs: dict[str, Callable[..., ResultTable]] = {
        "2": table_markers,
        "3": table_scenarios,
        "peaks7": table_peaks7,
        "encodings": table_encodings,
        "scale": table_scale,
    }
    if name not in funcs:
        raise ConfigurationError(f"table must be one of {TABLES}, got {name!r}")
    accepted = set(inspect.signature(funcs[name]).parameters)
    unknown = sorted(k for k, v in options.items() if v is not None and k not in accepted)
    if unknown:
        raise ConfigurationError(
            f"table {name!r} does not take {unknown}; it takes {sorted(accepted)}"
        )
    extra = {k: v for k, v in options.items() if v is not None}
    if not (isinstance(noise, (int, float)) and math.isfinite(noise) and noise >= 0):
        raise ConfigurationError(f"noise must be >= 0 m, got {noise!r}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 10:
        raise ConfigurationError(f"n must be an integer >= 10, got {n!r}")
    return funcs[name](
        noise=float(noise),
        n=n,
        workers=workers,
        data_dir=data_dir,
        network=network,
        training=training,
        progress=progress,
        **extra,
    )


# ------------------------------------------------------------------------------------- training
@dataclass(frozen=True)
class TrainConfig:
    """A training TOML (``configs/training/*.toml``), resolved.

    Attributes
    ----------
    robot : str
        Robot name or path.
    model : {"ddca", "mlp"}
    mode : {"single", "transfer", "transfer_opt"}
        DDCA protocol (``"single"`` only with one dataset).
    datasets : tuple of DatasetSpec
        Training datasets, in order (peak counts 1, 2, ... for the transfer modes).
    tests : tuple of DatasetSpec
        Held-out test datasets; their accuracy is stored in the checkpoint metadata.
    network : learn.NetworkOptions
    training : learn.TrainingOptions
    out : str
        Checkpoint path.
    data_dir : str or None
        Cache of generated datasets.
    mlp_depth : int or None
        MLP depth (default: the number of datasets).
    workers : int
        Generation processes.
    cumulative : bool
        DDCA transfer modes: each dataset's cascades trained on the union of the datasets so
        far (``learn.train_ddca(cumulative=True)``).
    uncertainty : dict or None
        ``[uncertainty]`` table: fit a variance head (``learn.fit_uncertainty``) with these
        options (``hidden``, ``max_epochs``, ...); None: no head.
    calibration : tuple of DatasetSpec
        ``[[calibration]]`` tables: held-out data on which the head's scale is set (default:
        the head's own validation split).
    kinematics_table : dict or None
        ``[kinematics_table]`` table: tabulate the unloaded robot for the estimator's
        per-frame path (``ctcr_est.kinematics_table.KinematicsTable.build`` options
        ``n_delta``, ``n_beta``, ``n_u``, ``tolerance_mm``); two-tube robots only.
    """

    robot: str = "paper_2tube"
    model: str = "ddca"
    mode: str = "transfer_opt"
    datasets: tuple[DatasetSpec, ...] = ()
    tests: tuple[DatasetSpec, ...] = ()
    network: Any = None
    training: Any = None
    out: str = "model.safetensors"
    data_dir: str | None = None
    mlp_depth: int | None = None
    workers: int = 1
    cumulative: bool = False
    uncertainty: dict[str, Any] | None = None
    calibration: tuple[DatasetSpec, ...] = ()
    kinematics_table: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        from learn import NetworkOptions, TrainingOptions

        _check_table("uncertainty", self.uncertainty, _UNCERTAINTY_KEYS)
        _check_table("kinematics_table", self.kinematics_table, _TABLE_KEYS)

        if not isinstance(self.cumulative, bool):
            raise ConfigurationError(f"cumulative must be true or false, got {self.cumulative!r}")

        if self.model not in ("ddca", "mlp"):
            raise ConfigurationError(f"model must be 'ddca' or 'mlp', got {self.model!r}")
        if self.mode not in ("single", "transfer", "transfer_opt"):
            raise ConfigurationError(
                f"mode must be 'single', 'transfer' or 'transfer_opt', got {self.mode!r}"
            )
        if self.network is None:
            object.__setattr__(self, "network", NetworkOptions())
        if self.training is None:
            object.__setattr__(self, "training", TrainingOptions())
        if not isinstance(self.workers, int) or isinstance(self.workers, bool) or self.workers < 1:
            raise ConfigurationError(f"workers must be an integer >= 1, got {self.workers!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (TOML/JSON-serialisable; None values left out)."""
        out: dict[str, Any] = {
            "robot": self.robot,
            "model": self.model,
            "mode": self.mode,
            "out": self.out,
            "workers": self.workers,
            "cumulative": self.cumulative,
        }
        if self.data_dir is not None:
            out["data_dir"] = self.data_dir
        if self.mlp_depth is not None:
            out["mlp_depth"] = self.mlp_depth
        out["network"] = self.network.to_dict()
        out["training"] = {k: v for k, v in self.training.to_dict().items() if v is not None}
        out["dataset"] = [_spec_dict(s) for s in self.datasets]
        out["test"] = [_spec_dict(s) for s in self.tests]
        if self.uncertainty is not None:
            out["uncertainty"] = dict(self.uncertainty)
        if self.calibration:
            out["calibration"] = [_spec_dict(s) for s in self.calibration]
        if self.kinematics_table is not None:
            out["kinematics_table"] = dict(self.kinematics_table)
        return out


def _spec_dict(spec: DatasetSpec) -> dict[str, Any]:
    return {k: v for k, v in dataclasses.asdict(spec).items() if v is not None}


_CONFIG_KEYS = {
    "robot", "model", "mode", "dataset", "test", "network", "training", "out", "data_dir",
    "mlp_depth", "workers", "description", "cumulative", "uncertainty", "calibration",
    "kinematics_table",
}  # fmt: skip


def _check_table(name: str, options: Any, known: Sequence[str]) -> None:
    """Raise unless ``options`` is None or a mapping with only ``known`` keys."""
    if options is None:
        return
    if not isinstance(options, Mapping):
        raise ConfigurationError(f"[{name}] must be a table, got {options!r}")
    bad = sorted(set(options) - set(known))
    if bad:
        raise ConfigurationError(f"[{name}]: unknown key(s) {bad}; known: {sorted(known)}")


_TABLE_KEYS = ("n_delta", "n_beta", "n_u", "n_profile", "tolerance_mm")
"""Keys of a training TOML's ``[kinematics_table]`` table."""

_UNCERTAINTY_KEYS = (
    "hidden", "max_epochs", "batch_size", "learning_rate", "validation_fraction",
    "n_iter_no_change", "seed",
)  # fmt: skip
"""Keys of a training TOML's ``[uncertainty]`` table (``learn.fit_uncertainty`` options)."""


def load_train_config(path: str | os.PathLike[str]) -> TrainConfig:
    """Read a training TOML; unknown keys raise :class:`ConfigurationError` naming the file.

    Relative ``out`` and ``data_dir`` paths are kept as written (relative to the working
    directory, as on the command line).
    """
    from learn import NetworkOptions, TrainingOptions

    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError as err:
        raise DataFileError(f"training config {str(p)!r} does not exist") from err
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise DataFileError(f"training config {str(p)!r} is not valid TOML: {err}") from err
    unknown = sorted(set(data) - _CONFIG_KEYS)
    if unknown:
        raise ConfigurationError(f"{p}: unknown key(s) {unknown}; known: {sorted(_CONFIG_KEYS)}")
    kwargs: dict[str, Any] = {k: v for k, v in data.items() if k not in ("description",)}
    for key in ("dataset", "test", "calibration"):
        items = data.get(key, [])
        if not isinstance(items, list):
            raise ConfigurationError(f"{p}: [[{key}]] must be an array of tables")
        kwargs.pop(key, None)
        field = {"dataset": "datasets", "test": "tests", "calibration": "calibration"}[key]
        kwargs[field] = tuple(
            DatasetSpec.from_dict(d, f"{p} [[{key}]] #{i + 1}") for i, d in enumerate(items)
        )
    kwargs["network"] = NetworkOptions.from_dict(data.get("network", {}), f"{p} [network]")
    kwargs["training"] = TrainingOptions.from_dict(data.get("training", {}), f"{p} [training]")
    try:
        return TrainConfig(**kwargs)
    except TypeError as err:
        raise ConfigurationError(f"{p}: {err}") from err


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train_model` and :func:`train_from_config` produced.

    Attributes
    ----------
    model : learn.ForceModel
    checkpoint : Path or None
        The file written.
    config_file : Path or None
        The resolved configuration written next to it (``<checkpoint>.config.json``).
    test_errors : dict
        Per test dataset: ``{"name", "n", "error", "sem", "error_per_cascade"}`` (N/m).
    elapsed_s : float
    """

    model: Any
    checkpoint: Path | None
    config_file: Path | None
    test_errors: list[dict[str, Any]]
    elapsed_s: float


def evaluate_model(model: Any, datasets: Sequence[tuple[str, Any]]) -> list[dict[str, Any]]:
    """Test accuracy of ``model`` on named datasets.

    Parameters
    ----------
    model : learn.ForceModel
    datasets : sequence of (str, Dataset)

    Returns
    -------
    list of dict
        ``name``, ``n``, ``error`` and ``sem`` (last cascade, N/m), ``std`` (per-sample
        standard deviation, N/m) and ``error_per_cascade`` (list, N/m).
    """
    out = []
    for name, ds in datasets:
        err, sem, per = test_error(model, ds)
        allp = model.predict_all(np.asarray(ds.markers), np.asarray(ds.q))
        per_c = [float(np.mean(profile_error(p, np.asarray(ds.f_body)))) for p in allp]
        out.append(
            {
                "name": name,
                "n": int(per.shape[0]),
                "error": err,
                "sem": sem,
                "std": float(per.std(ddof=1)),
                "error_per_cascade": per_c,
            }
        )
    return out


def train_model(
    datasets: Sequence[Dataset | str | os.PathLike[str]],
    *,
    model: Literal["ddca", "mlp"] = "ddca",
    mode: Literal["single", "transfer", "transfer_opt"] | None = None,
    transfer: bool = False,
    network: Any = None,
    training: Any = None,
    robot: Robot | str | None = None,
    tests: Sequence[tuple[str, Dataset]] = (),
    mlp_depth: int | None = None,
    out: str | os.PathLike[str] | None = None,
    config: Mapping[str, Any] | None = None,
    cumulative: bool = False,
    uncertainty: Mapping[str, Any] | None = None,
    calibration: Sequence[Dataset] = (),
    kinematics_table: Mapping[str, Any] | None = None,
    workers: int = 1,
) -> TrainResult:
    """Train a DDCA or MLP on datasets and write the checkpoint with its resolved configuration.

    Parameters
    ----------
    datasets : sequence of Dataset or dataset folders
        In order: the peak-count transfer d1, d2, ... for the transfer modes.
    model : {"ddca", "mlp"}
    mode : {"single", "transfer", "transfer_opt"}, optional
        DDCA protocol; default ``"transfer"`` with ``transfer=True``, else ``"single"`` for one
        dataset and ``"transfer_opt"`` for several.
    transfer : bool
        The datasets are the paper's peak-count transfer (for the MLP: train on their union).
    network, training : learn.NetworkOptions, learn.TrainingOptions, optional
    robot : Robot or str, optional
        Default: the first dataset's robot; every dataset must share its hash.
    tests : sequence of (str, Dataset)
        Held-out data: the accuracy is stored in the checkpoint (``training["test"]``).
    mlp_depth : int, optional
        MLP hidden layers (default: the number of datasets).
    out : path, optional
        Checkpoint path; the resolved configuration goes to ``<out>.config.json``.
    config : dict, optional
        Extra configuration to record (e.g. the training TOML, resolved).
    cumulative : bool
        DDCA transfer modes: each dataset's cascades on the union of the datasets so far.
    uncertainty : dict, optional
        Fit a variance head on the training data (``learn.fit_uncertainty`` options); its
        scale is set on ``calibration`` (or on the head's validation split).
    calibration : sequence of Dataset
        Held-out data for the head's calibration.
    kinematics_table : dict, optional
        Tabulate the unloaded robot over the training domain's configurations for the
        estimator's per-frame path (``KinematicsTable.build`` options); two tubes only.
    workers : int
        Processes for the unloaded shapes and the kinematics table.

    The checkpoint also records the training domain (``learn.training_domain``: the
    scenarios' ranges and the training deflections), which the Estimator checks inputs against.

    Returns
    -------
    TrainResult
    """
    from learn import NetworkOptions, TrainingOptions, save_checkpoint, train_ddca, train_mlp
    from learn.domain import training_domain
    from learn.features import NEEDS_REFERENCE

    t0 = time.perf_counter()
    if not datasets:
        raise ConfigurationError("datasets: at least one dataset is needed")
    loaded: list[Dataset] = []
    for d in datasets:
        if isinstance(d, Dataset):
            loaded.append(d)
        else:
            loaded.append(load_dataset(d))
    hashes = {d.meta.get("robot_hash") for d in loaded}
    if len(hashes) != 1:
        raise CheckpointMismatchError(
            f"datasets come from different robots: {sorted(map(str, hashes))}"
        )
    if robot is None:
        rob = loaded[0].robot
    else:
        rob = robot if isinstance(robot, Robot) else load_robot(robot)
        if rob.hash not in hashes:
            raise CheckpointMismatchError(
                f"robot {rob.name!r} (hash {rob.hash}) is not the datasets' robot {hashes.pop()}"
            )
    if model not in ("ddca", "mlp"):
        raise ConfigurationError(f"model must be 'ddca' or 'mlp', got {model!r}")
    if mode is None:
        mode = "transfer" if transfer else ("single" if len(loaded) == 1 else "transfer_opt")
    network = network or NetworkOptions()
    training = training or TrainingOptions()
    # options used after training are checked before it: a typo must not cost the run
    _check_table("uncertainty", uncertainty, _UNCERTAINTY_KEYS)
    _check_table("kinematics_table", kinematics_table, _TABLE_KEYS)
    if kinematics_table is not None and (
        rob.n_tubes != 2 or network.encoding not in NEEDS_REFERENCE
    ):
        raise ConfigurationError(
            f"[kinematics_table] serves two-tube robots and encodings with an unloaded reference "
            f"{NEEDS_REFERENCE}; robot {rob.name!r} has {rob.n_tubes} tubes, encoding "
            f"{network.encoding!r}"
        )
    from learn.features import ALLOWS_MISSING

    keep = network.encoding in ALLOWS_MISSING
    items = [_td(d, _ds_name(d, i), keep) for i, d in enumerate(loaded)]
    kin = None
    if network.encoding in NEEDS_REFERENCE:
        # once for training, the uncertainty head and the domain (one solve per distinct q)
        from .kinematics import UnloadedKinematics

        kin = UnloadedKinematics(rob, cache_size=16)
        response = network.encoding == "response"
        items = [_with_cached_reference(it, d, rob, kin, response, training.progress, workers)
                 for it, d in zip(items, loaded, strict=True)]  # fmt: skip
    if mode == "single" and len(items) > 1:
        items = [_union(items)]  # several seeds of one scenario: one training set
    scenario = {
        "datasets": [
            {
                "scenario": d.meta.get("scenario", {}).get("name"),
                "n_peaks": d.meta.get("scenario", {}).get("n_peaks"),
                "marker_noise": d.meta.get("scenario", {}).get("marker_noise"),
                "c": d.meta.get("scenario", {}).get("c"),
                "seed": d.meta.get("scenario", {}).get("seed"),
                "n": len(d),
            }
            for d in loaded
        ],
        "markers": loaded[0].meta.get("scenario", {}).get("markers"),
    }
    layout = dict(scenario["markers"] or {})
    layout["K"] = items[0].n_markers
    if model == "ddca":
        fm = train_ddca(
            items,
            robot=rob,
            mode=mode,
            network=network,
            training=training,
            marker_layout=layout,
            scenario=scenario,
            cumulative=cumulative and mode != "single",
        )
    else:
        depth = mlp_depth if mlp_depth is not None else len(items)
        fm = train_mlp(
            items,
            robot=rob,
            depth=depth,
            network=network,
            training=training,
            marker_layout=layout,
            scenario=scenario,
        )
    p0 = None
    if network.encoding in NEEDS_REFERENCE:
        p0 = np.concatenate([it.unloaded.p0 for it in items])
    fm.domain = training_domain(
        [d.meta.get("scenario", {}) for d in loaded],
        np.concatenate([it.markers for it in items]),
        p0,
    )
    if kinematics_table is not None:
        from .kinematics_table import KinematicsTable

        fm.kinematics_table = KinematicsTable.build(
            rob, items[0].n_markers, float(fm.domain.get("retraction_max", 0.0)),
            workers=workers, progress=training.progress, **dict(kinematics_table),
        )  # fmt: skip
    if uncertainty is not None:
        from learn import fit_uncertainty

        cal_items = None
        if calibration:
            cal_items = [_td(d, f"calibration {i + 1}", keep) for i, d in enumerate(calibration)]
            if kin is not None:
                cal_items = [
                    _with_cached_reference(it, d, rob, kin, network.encoding == "response",
                                           training.progress, workers)
                    for it, d in zip(cal_items, calibration, strict=True)
                ]  # fmt: skip
        fit_uncertainty(fm, items, cal_items, progress=training.progress, **dict(uncertainty))
    test_errors = evaluate_model(fm, tests)
    if test_errors:
        fm.training["test"] = test_errors
    resolved = {
        "model": model,
        "mode": mode if model == "ddca" else "union",
        "cumulative": bool(cumulative) if model == "ddca" else None,
        "robot": rob.name,
        "robot_hash": rob.hash,
        "datasets": scenario["datasets"],
        "network": network.to_dict(),
        "training": training.to_dict(),
        "test": test_errors,
        **({"config": dict(config)} if config else {}),
    }
    ckpt = cfg_file = None
    if out is not None:
        ckpt = save_checkpoint(fm, out)
        cfg_file = atomic_write_text(
            ckpt.with_name(ckpt.name + ".config.json"), json.dumps(resolved, indent=2)
        )
    return TrainResult(fm, ckpt, cfg_file, test_errors, time.perf_counter() - t0)


def _ds_name(ds: Dataset, i: int) -> str:
    sc = ds.meta.get("scenario", {})
    lo = sc.get("n_peaks_min")
    peaks = f"{lo}-{sc.get('n_peaks')}" if lo is not None else sc.get("n_peaks", "?")
    seed = f" seed {sc['seed']}" if "seed" in sc else ""
    return f"{sc.get('name', f'dataset {i}')} N={peaks}{seed}"


def train_from_config(
    config: TrainConfig | str | os.PathLike[str],
    *,
    overrides: Mapping[str, Any] | None = None,
    progress: bool = False,
) -> TrainResult:
    """Generate the datasets a training TOML names, train, evaluate on its test sets and save.

    Parameters
    ----------
    config : TrainConfig or path
    overrides : dict, optional
        Fields of :class:`TrainConfig` to replace (``out``, ``mode``, ``model``, ``data_dir``,
        ``cumulative``), and ``encoding``/``linear_cascade``/``device`` for the network and
        training options.
    progress : bool
        Progress bars on stderr.

    Returns
    -------
    TrainResult
    """
    t_start = time.perf_counter()
    cfg = config if isinstance(config, TrainConfig) else load_train_config(config)
    changes = dict(overrides or {})
    net, tr = cfg.network, cfg.training
    if "encoding" in changes:
        net = dataclasses.replace(net, encoding=changes.pop("encoding"))
    if "linear_cascade" in changes:
        net = dataclasses.replace(net, linear_cascade=bool(changes.pop("linear_cascade")))
    if "device" in changes:
        tr = dataclasses.replace(tr, device=changes.pop("device"))
    tr = dataclasses.replace(tr, progress=progress)
    try:
        cfg = dataclasses.replace(cfg, network=net, training=tr, **changes)
    except TypeError as err:
        raise ConfigurationError(f"overrides: {err}") from err
    if not cfg.datasets:
        raise ConfigurationError("the training config names no [[dataset]]")
    robot = load_robot(cfg.robot)
    bar = _bar(len(cfg.datasets) + len(cfg.tests) + len(cfg.calibration), "datasets", progress)
    train_ds, test_ds = [], []
    for spec in cfg.datasets:
        # the training sets may be large: their own bar (samples solved)
        train_ds.append(dataset_for(spec, robot, cfg.data_dir, cfg.workers, progress=progress))
        bar.update(1)
    for spec in cfg.tests:
        peaks = "mixed" if spec.n_peaks is None else spec.n_peaks
        test_ds.append(
            (
                f"{Path(spec.scenario).stem} N={peaks} (seed {spec.seed})",
                dataset_for(spec, robot, cfg.data_dir, cfg.workers),
            )
        )
        bar.update(1)
    cal_ds = []
    for spec in cfg.calibration:
        cal_ds.append(dataset_for(spec, robot, cfg.data_dir, cfg.workers))
        bar.update(1)
    bar.close()
    result = train_model(
        train_ds,
        model=cfg.model,  # type: ignore[arg-type]
        mode=cfg.mode,  # type: ignore[arg-type]
        network=cfg.network,
        training=cfg.training,
        robot=robot,
        tests=test_ds,
        mlp_depth=cfg.mlp_depth,
        out=cfg.out,
        config=cfg.to_dict(),
        cumulative=cfg.cumulative,
        uncertainty=cfg.uncertainty,
        calibration=cal_ds,
        kinematics_table=cfg.kinematics_table,
        workers=cfg.workers,
    )
    # the wall time of the whole command: generation (or reuse) of the datasets included
    return dataclasses.replace(result, elapsed_s=time.perf_counter() - t_start)


# ------------------------------------------------------------------------------------- adaptation
def load_recorded(
    path: str | os.PathLike[str],
    *,
    robot: Robot,
    c: float = 1000.0,
    n_s: int = 50,
) -> Any:
    """Read a recorded set and turn its point forces into profiles (training data).

    The file is an ``.npz`` with ``markers (n, K, 3)`` (m, base frame), ``q (n, 2m)`` and the
    measured point forces ``forces`` at arc lengths ``s_forces (n, J)`` (m): either
    ``(n, J, 2)`` body-frame components (d1, d2) or ``(n, J, 3)`` world-frame vectors (N).
    Entries with a NaN arc length are unused force slots. Each point force ``F`` at ``s_j`` is
    represented by a Gaussian ``a exp(-c (s - s_j)^2)`` with the same resultant,
    ``a = F sqrt(c / pi)``, sampled on ``linspace(0, S, n_s)`` (the resultant is kept up to the
    part of the Gaussian beyond the base or the tip: about 1 % for a force 2.2 sigma = 50 mm
    from either end at c = 1000). World forces are turned into
    body components with the frames of the robot's modelled shape under the body-frame
    estimate (three fixed-point passes; the component along the backbone is dropped).

    Parameters
    ----------
    path : path
    robot : Robot
        Gives ``S`` and the frames for world forces.
    c : float
        Concentration of the Gaussians (1/m^2), the scenario's ``c``.
    n_s : int
        Profile samples.

    Returns
    -------
    learn.TrainingData
        ``f_body (n, n_s, 2)`` N/m.

    Raises
    ------
    DataFileError
        Missing file or keys.
    MeasurementError
        Shapes that do not fit, non-finite values, forces outside ``(0, S]``.
    """
    from learn import TrainingData

    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k], dtype=float) for k in z.files}
    except FileNotFoundError as err:
        raise DataFileError(f"recorded file {str(p)!r} does not exist") from err
    except (OSError, ValueError) as err:
        raise DataFileError(f"recorded file {str(p)!r} is not a readable .npz: {err}") from err
    for key in ("markers", "q", "forces", "s_forces"):
        if key not in arrays:
            raise DataFileError(f"recorded file {str(p)!r} lacks {key!r} (has {sorted(arrays)})")
    mk, q, F, sF = arrays["markers"], arrays["q"], arrays["forces"], arrays["s_forces"]
    if not (isinstance(c, (int, float)) and math.isfinite(c) and c > 0):
        raise ConfigurationError(f"c must be > 0 1/m^2, got {c!r}")
    n = mk.shape[0] if mk.ndim == 3 else -1
    if mk.ndim != 3 or mk.shape[2] != 3:
        raise MeasurementError(f"markers must have shape (n, K, 3), got {mk.shape}")
    if q.shape != (n, 2 * robot.n_tubes):
        raise MeasurementError(f"q must have shape ({n}, {2 * robot.n_tubes}), got {q.shape}")
    if F.ndim != 3 or F.shape[0] != n or F.shape[2] not in (2, 3):
        raise MeasurementError(f"forces must have shape ({n}, J, 2) or ({n}, J, 3), got {F.shape}")
    if sF.shape != F.shape[:2]:
        raise MeasurementError(f"s_forces must have shape {F.shape[:2]}, got {sF.shape}")
    used = np.isfinite(sF)
    if not np.isfinite(F[used]).all():
        raise MeasurementError("forces holds non-finite values where s_forces is given")
    scale = math.sqrt(c / math.pi)
    f_body = np.zeros((n, n_s, 2))
    for i in range(n):
        cfg = _configuration(q[i], robot.n_tubes)
        S = robot.length(cfg)
        s_grid = np.linspace(0.0, S, n_s)
        j = np.flatnonzero(used[i])
        s_j = sF[i, j]
        if np.any(s_j <= 0) or np.any(s_j > S + 1e-9):
            raise MeasurementError(f"s_forces[{i}] = {s_j.tolist()} must lie in (0, S = {S:.6g}] m")
        if F.shape[2] == 2:
            a = F[i, j] * scale
        else:
            a = _world_to_body(robot, cfg, F[i, j] * scale, s_j, c)
        w = np.exp(-c * (s_grid[:, None] - s_j[None, :]) ** 2)
        f_body[i] = w @ a
    return TrainingData(markers=mk, q=q, f_body=f_body, name=f"recorded {p.name}")


def _configuration(q: np.ndarray, m: int) -> Any:
    from .configuration import Configuration

    return Configuration(alpha=tuple(float(v) for v in q[:m]), beta=tuple(float(v) for v in q[m:]))


def _world_to_body(
    robot: Robot, q: Any, a_world: np.ndarray, s_j: np.ndarray, c: float
) -> np.ndarray:
    """Body components (d1, d2) of world amplitude vectors at ``s_j`` (fixed point on the shape)."""
    from .forward import solve_shape
    from .loads import GaussianLoads

    S = robot.length(q)
    a = np.zeros((s_j.size, 2))
    for _ in range(3):
        mu = np.clip(s_j, 1e-6 * S, S * (1 - 1e-6))
        loads = GaussianLoads(ax=tuple(a[:, 0]), ay=tuple(a[:, 1]), mu=tuple(mu), c=(c,) * s_j.size)
        R = solve_shape(robot, q, loads).frames(s_j)  # (J, 3, 3), columns d1 d2 d3
        a = np.einsum("jik,ji->jk", R[:, :, :2], a_world)
    return a


def simulate_recorded(
    path: str | os.PathLike[str],
    *,
    robot: Robot | str = "paper_2tube",
    scenario: str = "scenario2",
    n: int = 78,
    n_peaks: int = 1,
    modulus_factor: float = 0.85,
    offset: Sequence[float] = CALIBRATION_OFFSET,
    marker_noise: float = 1e-4,
    seed: int = 78,
    frame: Literal["body", "world"] = "body",
    workers: int = 1,
) -> Path:
    """Write a simulated "recorded" set with a reality gap, in :func:`load_recorded`'s format.

    The "real" robot is ``robot`` with every tube's Young's modulus times ``modulus_factor``;
    every marker is shifted by the constant calibration ``offset`` (m) on top of
    ``marker_noise``; each Gaussian load of the scenario is reported as the point force of the
    same resultant, ``F = a sqrt(pi / c)`` at ``s = mu``.

    Parameters
    ----------
    path : path
        The ``.npz`` to write.
    robot : Robot or str
        The nominal robot.
    scenario : str
    n, n_peaks, seed : int
    modulus_factor : float
        ``E_real / E_nominal`` (> 0).
    offset : sequence of 3 float
        Calibration offset (m).
    marker_noise : float
        Marker noise standard deviation (m).
    frame : {"body", "world"}
        Record forces as body components (J, 2) or world vectors (J, 3).
    workers : int

    Returns
    -------
    Path
        The file written (also holding the clean ``f_body`` for reference).
    """
    nominal = robot if isinstance(robot, Robot) else load_robot(robot)
    if not (isinstance(modulus_factor, (int, float)) and modulus_factor > 0):
        raise ConfigurationError(f"modulus_factor must be > 0, got {modulus_factor!r}")
    off = np.asarray(offset, dtype=float)
    if off.shape != (3,) or not np.isfinite(off).all():
        raise ConfigurationError(f"offset must be 3 finite numbers (m), got {offset!r}")
    real = Robot(
        tubes=tuple(dataclasses.replace(t, E=t.E * modulus_factor) for t in nominal.tubes),
        name=f"{nominal.name}_E{modulus_factor:g}",
        source=f"{nominal.name} with E x {modulus_factor:g} (simulated reality gap)",
    )
    sc: Scenario = load_scenario(scenario)
    ds = generate_dataset(
        real,
        sc,
        n=n,
        seed=seed,
        n_peaks=n_peaks,
        marker_noise=marker_noise,
        workers=workers,
        progress=False,
    )
    loads = ds.loads  # (n, N, 4): ax, ay, mu, c
    F_body = loads[:, :, :2] * np.sqrt(math.pi / loads[:, :, 3:4])
    s_forces = loads[:, :, 2]
    if frame == "world":
        forces = np.zeros((len(ds), loads.shape[1], 3))
        from .configuration import Configuration
        from .forward import solve_shape
        from .loads import GaussianLoads

        m = real.n_tubes
        for i in range(len(ds)):
            cfg = Configuration(alpha=tuple(ds.q[i, :m]), beta=tuple(ds.q[i, m:]))
            L = loads[i]
            shape = solve_shape(
                real,
                cfg,
                GaussianLoads(
                    ax=tuple(L[:, 0]), ay=tuple(L[:, 1]), mu=tuple(L[:, 2]), c=tuple(L[:, 3])
                ),
            )
            R = shape.frames(s_forces[i])
            forces[i] = np.einsum("jik,jk->ji", R[:, :, :2], F_body[i])
    elif frame == "body":
        forces = F_body
    else:
        raise ConfigurationError(f"frame must be 'body' or 'world', got {frame!r}")
    return atomic_savez(
        path,
        markers=ds.markers + off,
        q=ds.q,
        forces=forces,
        s_forces=s_forces,
        f_body=ds.f_body,
    )


@dataclass(frozen=True)
class AdaptResult:
    """What :func:`adapt_checkpoint` and :func:`reality_gap_experiment` produced.

    Attributes
    ----------
    model : learn.ForceModel
        The adapted model (one more cascade).
    checkpoint : Path or None
    n_adapt, n_test : int
        Samples used to adapt and held out.
    error_before, error_after : float or None
        Mean profile error (N/m) on the held-out samples before and after adapting (None when
        nothing was held out).
    sem_before, sem_after : float or None
        Their standard errors.
    """

    model: Any
    checkpoint: Path | None
    n_adapt: int
    n_test: int
    error_before: float | None
    error_after: float | None
    sem_before: float | None
    sem_after: float | None


def adapt_checkpoint(
    checkpoint: str | os.PathLike[str],
    recorded: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str] | None = None,
    fraction: float = 0.4,
    seed: int = 0,
    c: float | None = None,
    training: Any = None,
    mode: Literal["transfer", "transfer_opt"] = "transfer",
) -> AdaptResult:
    """Add one cascade trained on part of a recorded set (the seed paper's Sec. III-B).

    The recorded data are taken to come from the checkpoint's robot (a reality gap is just
    different data); earlier cascades and the normalisation stay frozen (:func:`learn.adapt`).

    Parameters
    ----------
    checkpoint : path
        A DDCA checkpoint.
    recorded : path
        An ``.npz`` as read by :func:`load_recorded`.
    out : path, optional
        Where to write the adapted checkpoint.
    fraction : float
        Share of the recorded samples used to adapt (the seed's 40 %); the rest is held out and
        reported. 1.0 adapts on everything.
    seed : int
        Seeds the split and the training.
    c : float, optional
        Gaussian concentration for the point forces (default: the checkpoint's scenario ``c``,
        else 1000 1/m^2).
    training : learn.TrainingOptions, optional
    mode : {"transfer", "transfer_opt"}

    Returns
    -------
    AdaptResult
    """
    from learn import TrainingData, TrainingOptions, adapt, load_checkpoint, save_checkpoint

    if not (isinstance(fraction, (int, float)) and 0 < fraction <= 1):
        raise ConfigurationError(f"fraction must be in (0, 1], got {fraction!r}")
    model = load_checkpoint(checkpoint)
    if model.kind != "ddca":
        raise CheckpointMismatchError(
            f"checkpoint {str(checkpoint)!r} is an MLP; adapting needs a DDCA"
        )
    if c is None:
        cs = [d.get("c") for d in model.scenario.get("datasets", []) if d.get("c")]
        c = float(cs[0]) if cs else 1000.0
    data = load_recorded(recorded, robot=model.robot, c=c, n_s=model.n_s)
    if data.n_markers != model.n_markers:
        raise CheckpointMismatchError(
            f"recorded markers have K = {data.n_markers}, the checkpoint expects {model.n_markers}"
        )
    order = np.random.default_rng(seed).permutation(data.n)
    k = data.n if fraction == 1 else max(2, int(round(fraction * data.n)))
    if k > data.n - 1 and fraction < 1:
        k = data.n - 1

    def part(rows: np.ndarray, name: str) -> TrainingData:
        rows = np.sort(rows)
        return TrainingData(
            markers=data.markers[rows], q=data.q[rows], f_body=data.f_body[rows], name=name
        )

    fit = part(order[:k], "recorded (adapt)")
    held = part(order[k:], "recorded (held out)") if k < data.n else None
    training = training or TrainingOptions(seed=seed, num_threads=1, progress=False)
    before = test_error(model, held) if held is not None and held.n > 1 else None
    adapted = adapt(model, fit, training=training, mode=mode)
    after = test_error(adapted, held) if before is not None else None
    if before is not None and after is not None:
        adapted.training["adaptation"] = {
            "recorded": str(recorded),
            "n_adapt": fit.n,
            "n_test": held.n if held else 0,
            "error_before": before[0],
            "error_after": after[0],
        }
    path = save_checkpoint(adapted, out) if out is not None else None
    return AdaptResult(
        adapted,
        path,
        fit.n,
        0 if held is None else held.n,
        None if before is None else before[0],
        None if after is None else after[0],
        None if before is None else before[1],
        None if after is None else after[1],
    )


def reality_gap_experiment(
    checkpoint: str | os.PathLike[str],
    folder: str | os.PathLike[str],
    *,
    n: int = 78,
    fraction: float = 0.4,
    modulus_factor: float = 0.85,
    offset: Sequence[float] = CALIBRATION_OFFSET,
    marker_noise: float = 1e-4,
    seed: int = 78,
    frame: Literal["body", "world"] = "body",
) -> AdaptResult:
    """Simulate a recorded set with a reality gap and adapt ``checkpoint`` to it.

    Writes ``folder/recorded.npz`` (:func:`simulate_recorded`) and ``folder/adapted.safetensors``
    (:func:`adapt_checkpoint`, ``fraction`` of the samples).

    Returns
    -------
    AdaptResult
        Errors on the held-out ``1 - fraction`` before and after adapting.
    """
    from learn import read_checkpoint_metadata

    meta = read_checkpoint_metadata(checkpoint)
    robot = Robot.from_dict(meta["robot"]["config"], origin=str(checkpoint))
    ds_meta = (meta.get("scenario") or {}).get("datasets") or [{}]
    scenario = ds_meta[0].get("scenario") or "scenario2"
    folder = Path(folder)
    rec = simulate_recorded(
        folder / "recorded.npz",
        robot=robot,
        scenario=scenario,
        n=n,
        modulus_factor=modulus_factor,
        offset=offset,
        marker_noise=marker_noise,
        seed=seed,
        frame=frame,
    )
    return adapt_checkpoint(
        checkpoint, rec, out=folder / "adapted.safetensors", fraction=fraction, seed=seed
    )


def plot_result_table(table: ResultTable, folder: str | os.PathLike[str]) -> list[Path]:
    """Figures of a regenerated table (extra ``plot``), written into ``folder``.

    Table II: error against the number of markers beside the paper's curve; Table III: the
    scenario table as grouped bars beside the paper's; the 7-peak and encodings tables as bars.

    Returns
    -------
    list of Path
        The PNG files written.
    """
    from . import figures

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    noise = float(table.settings.get("noise", 0.0))
    tag = f"_noise{noise * 1e3:g}mm" if noise else ""
    written: list[Path] = []
    if table.name == "2":
        counts = [int(c.split("=")[1]) for c in table.columns]
        errors = {r: [table.cell(r, c).error for c in table.columns] for r in table.rows}
        stds = {r: [table.cell(r, c).sem for c in table.columns] for r in table.rows}
        paper = {"paper": list(figures.PAPER_TABLE_II["error"])} if not noise else None
        written.append(
            figures.plot_error_vs_markers(
                counts, errors, paper, errors_std=stds,
                paper_counts=list(figures.PAPER_TABLE_II["counts"]),
                path=out / f"table2_markers{tag}.png",
                title="Profile error against the number of markers (Table II)",
            )
        )  # fmt: skip
    else:
        nested: dict[str, dict[Any, dict[str, float]]] = {}
        for c in table.cells:
            if table.name == "3":
                scenario, method = c.row.split(" ", 1)
                peaks: Any = int(c.column.split("=")[1])
            else:
                scenario, method, peaks = table.name, c.row, c.column
            nested.setdefault(scenario, {}).setdefault(peaks, {})[method] = c.error
        paper3 = figures.PAPER_TABLE_III if table.name == "3" and not noise else None
        written.append(
            figures.plot_scenario_bars(
                nested, paper3, path=out / f"table{table.name}{tag}.png", title=table.title
            )
        )
    return written

"""The training entry points of the command line: :func:`train_model` (``ctcr-est train``) and
:func:`train_from_config` (``ctcr-est train --config``), both writing the checkpoint with its
resolved configuration."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from .._io import atomic_write_text
from ..dataset import Dataset, load_dataset
from ..errors import CheckpointMismatchError, ConfigurationError
from ..robot import Robot, load_robot
from .config import (
    KINEMATICS_TABLE_KEYS,
    UNCERTAINTY_KEYS,
    TrainConfig,
    check_options_table,
    load_train_config,
)
from .evaluation import evaluate_model
from .protocol import stage_bar
from .specs import dataset_for, training_data, with_cached_reference

if TYPE_CHECKING:
    from learn.train import Mode

__all__ = [
    "TrainResult",
    "train_model",
    "train_from_config",
]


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
    from learn import NetworkOptions, TrainingOptions, save_checkpoint
    from learn.domain import training_domain
    from learn.features import NEEDS_REFERENCE

    t0 = time.perf_counter()
    loaded, rob = _load_datasets(datasets, robot)
    if model not in ("ddca", "mlp"):
        raise ConfigurationError(f"model must be 'ddca' or 'mlp', got {model!r}")
    if mode is None:
        mode = "transfer" if transfer else ("single" if len(loaded) == 1 else "transfer_opt")
    network = network or NetworkOptions()
    training = training or TrainingOptions()
    # options used after training are checked before it: a typo must not cost the run
    _check_late_options(rob, network, uncertainty, kinematics_table)
    items, kin, keep = _training_items(loaded, rob, network, training.progress, workers)
    if mode == "single" and len(items) > 1:
        items = [_union(items)]  # several seeds of one scenario: one training set
    scenario = _scenario_description(loaded)
    fm = _fit(model, mode, items, rob, network, training, scenario, cumulative, mlp_depth)
    p0 = None
    if network.encoding in NEEDS_REFERENCE:
        p0 = np.concatenate([it.unloaded.p0 for it in items])
    fm.domain = training_domain(
        [d.meta.get("scenario", {}) for d in loaded],
        np.concatenate([it.markers for it in items]),
        p0,
    )
    if kinematics_table is not None:
        from ..kinematics_table import KinematicsTable

        fm.kinematics_table = KinematicsTable.build(
            rob, items[0].n_markers, float(fm.domain.get("retraction_max", 0.0)),
            workers=workers, progress=training.progress, **dict(kinematics_table),
        )  # fmt: skip
    if uncertainty is not None:
        response = network.encoding == "response"
        _fit_head(fm, items, calibration, keep, kin, response, rob, training.progress, workers,
                  uncertainty)  # fmt: skip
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


def _load_datasets(
    datasets: Sequence[Dataset | str | os.PathLike[str]], robot: Robot | str | None
) -> tuple[list[Dataset], Robot]:
    """The datasets, loaded, and their robot (``robot`` or the first dataset's): one robot hash
    for all of them, else :class:`CheckpointMismatchError`."""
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
    return loaded, rob


def _check_late_options(
    rob: Robot,
    network: Any,
    uncertainty: Mapping[str, Any] | None,
    kinematics_table: Mapping[str, Any] | None,
) -> None:
    """Refuse bad ``[uncertainty]`` and ``[kinematics_table]`` options (used after training)."""
    from learn.features import NEEDS_REFERENCE

    check_options_table("uncertainty", uncertainty, UNCERTAINTY_KEYS)
    check_options_table("kinematics_table", kinematics_table, KINEMATICS_TABLE_KEYS)
    if kinematics_table is not None and (
        rob.n_tubes != 2 or network.encoding not in NEEDS_REFERENCE
    ):
        raise ConfigurationError(
            f"[kinematics_table] serves two-tube robots and encodings with an unloaded reference "
            f"{NEEDS_REFERENCE}; robot {rob.name!r} has {rob.n_tubes} tubes, encoding "
            f"{network.encoding!r}"
        )


def _training_items(
    loaded: list[Dataset], rob: Robot, network: Any, progress: bool, workers: int
) -> tuple[list[Any], Any, bool]:
    """The training data of every dataset (with its unloaded reference when the encoding needs
    one), the ``UnloadedKinematics`` that made the references (or None) and whether samples
    with missing markers are kept."""
    from learn.features import ALLOWS_MISSING, NEEDS_REFERENCE

    keep = network.encoding in ALLOWS_MISSING
    items = [training_data(d, _ds_name(d, i), keep) for i, d in enumerate(loaded)]
    kin = None
    if network.encoding in NEEDS_REFERENCE:
        # once for training, the uncertainty head and the domain (one solve per distinct q)
        from ..kinematics import UnloadedKinematics

        kin = UnloadedKinematics(rob, cache_size=16)
        response = network.encoding == "response"
        items = [with_cached_reference(it, d, rob, kin, response, progress, workers)
                 for it, d in zip(items, loaded, strict=True)]  # fmt: skip
    return items, kin, keep


def _scenario_description(loaded: list[Dataset]) -> dict[str, Any]:
    """The training scenarios as the checkpoint records them: per dataset its scenario name,
    peak count, noise, ``c``, seed and size, and the marker layout."""
    return {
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


def _fit(
    model: str,
    mode: Mode,
    items: list[Any],
    rob: Robot,
    network: Any,
    training: Any,
    scenario: dict[str, Any],
    cumulative: bool,
    mlp_depth: int | None,
) -> Any:
    """Train the DDCA (``mode``) or the MLP (depth ``mlp_depth``, default one per dataset)."""
    from learn import train_ddca, train_mlp

    layout = dict(scenario["markers"] or {})
    layout["K"] = items[0].n_markers
    if model == "ddca":
        return train_ddca(
            items,
            robot=rob,
            mode=mode,
            network=network,
            training=training,
            marker_layout=layout,
            scenario=scenario,
            cumulative=cumulative and mode != "single",
        )
    depth = mlp_depth if mlp_depth is not None else len(items)
    return train_mlp(
        items,
        robot=rob,
        depth=depth,
        network=network,
        training=training,
        marker_layout=layout,
        scenario=scenario,
    )


def _fit_head(
    fm: Any,
    items: list[Any],
    calibration: Sequence[Dataset],
    keep: bool,
    kin: Any,
    response: bool,
    rob: Robot,
    progress: bool,
    workers: int,
    uncertainty: Mapping[str, Any],
) -> None:
    """Fit ``fm``'s variance head on ``items``, its scale set on ``calibration`` (made into
    training data like the training sets; ``response``: the ``"response"`` encoding's
    reference) or on the head's own validation split."""
    from learn import fit_uncertainty

    cal_items = None
    if calibration:
        cal_items = [
            training_data(d, f"calibration {i + 1}", keep) for i, d in enumerate(calibration)
        ]
        if kin is not None:
            cal_items = [
                with_cached_reference(it, d, rob, kin, response, progress, workers)
                for it, d in zip(cal_items, calibration, strict=True)
            ]  # fmt: skip
    fit_uncertainty(fm, items, cal_items, progress=progress, **dict(uncertainty))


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
    bar = stage_bar(len(cfg.datasets) + len(cfg.tests) + len(cfg.calibration), "datasets", progress)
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

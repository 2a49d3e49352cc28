"""The training protocols (see :mod:`learn.train`): :func:`train_ddca` (``"single"``,
``"transfer"``, ``"transfer_opt"``, optionally cumulative), :func:`extend_ddca` and
:func:`train_mlp`, each returning a :class:`~learn.models.ForceModel` on the CPU."""

from __future__ import annotations

import copy
import json
import logging
from collections.abc import Mapping, Sequence
from typing import Any, Literal, NamedTuple

import numpy as np
import torch

from ctcr_est.errors import ConfigurationError, MeasurementError
from ctcr_est.robot import Robot

from ..models.force_model import ForceModel
from ..models.networks import DDCA, MLP
from ..models.normalization import Normalization
from ..options import NetworkOptions, TrainingOptions
from .cascades import Mode, fit_linear_cascade, grow_cascades, n_geometry_features
from .data import TrainingData, marker_layout_dict
from .loop import fit_module, residual_stats, torch_context, validation_errors
from .splits import (
    Split,
    as_dataset_list,
    common_shape,
    cumulative_splits,
    split_dataset,
    with_references,
)

__all__ = ["extend_ddca", "train_ddca", "train_mlp"]

log = logging.getLogger(__name__)


class _Trained(NamedTuple):
    """A trained network with its normalisation, history and validation residual statistics."""

    net: DDCA | MLP
    norm: Normalization
    history: list[dict[str, Any]]
    residual_mean: np.ndarray  # (n_outputs, P) N/m
    residual_cov: np.ndarray  # (n_outputs, P, P) (N/m)^2


def _meta_training(training: TrainingOptions, mode: str, datasets: list[TrainingData]) -> dict:
    return {
        "options": training.to_dict(),
        "mode": mode,
        "datasets": [{"name": ds.name, "n": ds.n} for ds in datasets],
    }


# ------------------------------------------------------------------------------------- public API
def train_ddca(
    datasets: TrainingData | Sequence[TrainingData],
    *,
    robot: Robot,
    mode: Mode = "single",
    network: NetworkOptions | None = None,
    training: TrainingOptions | None = None,
    marker_layout: Mapping[str, Any] | int | None = None,
    scenario: Mapping[str, Any] | None = None,
    cumulative: bool = False,
) -> ForceModel:
    """Train a DDCA cascade (see :mod:`learn.train` for the modes).

    Parameters
    ----------
    datasets : TrainingData or sequence of TrainingData
        One dataset for ``"single"``; for the transfer modes, ordered by peak count (1, 2, ...).
        All share ``K``, ``m`` and ``n_s``.
    robot : Robot
        The robot the data was simulated or recorded on (saved in the checkpoint).
    mode : {"single", "transfer", "transfer_opt"}
    network, training : NetworkOptions, TrainingOptions, optional
        Defaults as in the paper.
    marker_layout : dict or int, optional
        Marker layout description (default ``{"K": K, "rule": "uniform"}``).
    scenario : dict, optional
        Scenario description of the data (JSON-serialisable), saved in the checkpoint.
    cumulative : bool
        Transfer modes only: the cascades of dataset ``k`` are trained (and accepted) on the
        union of datasets ``1..k`` instead of dataset ``k`` alone, so a cascade for more peaks
        does not forget the fewer-peak data (the paper's protocol is ``False``).

    Returns
    -------
    ForceModel
        ``kind="ddca"``, on the CPU; ``predict_all`` returns ``(n_cascades, n, n_s, c)``.
        The input normalisation is fitted on the union of the datasets' training splits.

    Raises
    ------
    ConfigurationError
        Bad options or mode, world target without ``f_world``.
    MeasurementError
        Datasets of different shapes or a robot with another tube count.
    TrainingDivergedError
        The loss became non-finite.
    """
    items = as_dataset_list(datasets)
    if mode not in ("single", "transfer", "transfer_opt"):
        raise ConfigurationError(
            f"mode must be 'single', 'transfer' or 'transfer_opt', got {mode!r}"
        )
    if not isinstance(cumulative, bool):
        raise ConfigurationError(f"cumulative must be True or False, got {cumulative!r}")
    if mode == "single" and len(items) != 1:
        raise ConfigurationError(
            f"mode='single' takes one dataset, got {len(items)}; use 'transfer' or 'transfer_opt'"
        )
    network = network or NetworkOptions()
    training = training or TrainingOptions()
    K, m, n_s = common_shape(items, robot)
    layout = marker_layout_dict(marker_layout, K)
    _check_scenario(scenario)
    items = with_references(items, robot, network)
    t = _fit_ddca(items, mode, network, training, cumulative, m, n_s)
    meta = {**_meta_training(training, mode, items), "cumulative": bool(cumulative)}
    return _force_model("ddca", t, network, robot, (K, m, n_s), layout, scenario, meta)


def extend_ddca(
    model: ForceModel,
    datasets: TrainingData | Sequence[TrainingData],
    *,
    mode: Literal["transfer", "transfer_opt"] = "transfer",
    training: TrainingOptions | None = None,
) -> ForceModel:
    """Add cascades to a trained DDCA, keeping its cascades and normalisation frozen.

    Parameters
    ----------
    model : ForceModel
        A ``kind="ddca"`` model; it is not changed (the result holds a copy of its network).
    datasets : TrainingData or sequence of TrainingData
        New data with the model's ``K``, ``m`` and ``n_s``.
    mode : {"transfer", "transfer_opt"}
        One cascade per dataset, or cascades until converged per dataset.
    training : TrainingOptions, optional

    Returns
    -------
    ForceModel
        The extended model; history and residual statistics (on the last new dataset's
        validation split) updated.
    """
    if not isinstance(model, ForceModel) or model.kind != "ddca":
        raise ConfigurationError(f"extend_ddca needs a DDCA ForceModel, got {model!r}")
    if mode not in ("transfer", "transfer_opt"):
        raise ConfigurationError(f"mode must be 'transfer' or 'transfer_opt', got {mode!r}")
    items = as_dataset_list(datasets)
    training = training or TrainingOptions()
    K, m, n_s = common_shape(items, model.robot)
    if (K, m, n_s) != (model.n_markers, model.n_tubes, model.n_s):
        raise MeasurementError(
            f"data has (K, m, n_s) = {(K, m, n_s)} but the model was trained on "
            f"{(model.n_markers, model.n_tubes, model.n_s)}"
        )
    network = model.network
    norm = model.norm
    round_ = 1 + max((int(h.get("round", 0)) for h in model.history), default=-1)
    items = with_references(items, model.robot, network)
    with torch_context(training) as device:
        gen = torch.Generator().manual_seed(training.seed)
        splits = [
            split_dataset(
                ds, network.target_frame, network.encoding, training.validation_fraction, gen
            )
            for ds in items
        ]
        for s in splits:
            s.to_tensors(norm, device, network.torch_dtype)
        net = copy.deepcopy(model.net).to(device)
        assert isinstance(net, DDCA)
        history = grow_cascades(net, splits, norm, mode, network, training, gen, n_s, round_)
        res_mean, res_cov = residual_stats(net, splits[-1], norm)
    net.cpu()
    meta = dict(model.training)
    meta["extensions"] = [*meta.get("extensions", []), _meta_training(training, mode, items)]
    return ForceModel(
        kind="ddca",
        net=net,
        norm=norm,
        network=network,
        robot=model.robot,
        n_markers=K,
        n_tubes=m,
        n_s=n_s,
        marker_layout=model.marker_layout,
        scenario=model.scenario,
        history=[*model.history, *history],
        residual_mean=res_mean,
        residual_cov=res_cov,
        training=meta,
    )


def train_mlp(
    datasets: TrainingData | Sequence[TrainingData],
    *,
    robot: Robot,
    depth: int,
    network: NetworkOptions | None = None,
    training: TrainingOptions | None = None,
    marker_layout: Mapping[str, Any] | int | None = None,
    scenario: Mapping[str, Any] | None = None,
) -> ForceModel:
    """Train the MLP baseline on the union of ``datasets``.

    Parameters
    ----------
    datasets : TrainingData or sequence of TrainingData
        Their union is the training set (each is split separately, so the validation split holds
        every dataset in proportion).
    robot : Robot
    depth : int
        Hidden layers of ``network.hidden`` units; the paper uses the DDCA's cascade count
        (``ddca_model.n_cascades``).
    network, training, marker_layout, scenario
        As in :func:`train_ddca` (``network.cascade_tol`` and ``max_cascades`` are unused).

    Returns
    -------
    ForceModel
        ``kind="mlp"``; ``predict_all`` returns ``(1, n, n_s, c)``. Residual statistics are on
        the last dataset's validation split.
    """
    items = as_dataset_list(datasets)
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
        raise ConfigurationError(f"depth must be an int >= 1, got {depth!r}")
    network = network or NetworkOptions()
    training = training or TrainingOptions()
    K, m, n_s = common_shape(items, robot)
    layout = marker_layout_dict(marker_layout, K)
    _check_scenario(scenario)
    items = with_references(items, robot, network)
    t = _fit_mlp(items, depth, network, training, n_s)
    meta = _meta_training(training, "union", items)
    return _force_model("mlp", t, network, robot, (K, m, n_s), layout, scenario, meta)


def _force_model(
    kind: Literal["ddca", "mlp"],
    t: Any,
    network: NetworkOptions,
    robot: Robot,
    shape: tuple[int, int, int],
    layout: dict[str, Any],
    scenario: Any,
    meta: dict[str, Any],
) -> ForceModel:
    """The trained model of ``kind`` from what its fit ``t`` made (``shape``: K, m, n_s)."""
    K, m, n_s = shape
    return ForceModel(
        kind=kind,
        net=t.net,
        norm=t.norm,
        network=network,
        robot=robot,
        n_markers=K,
        n_tubes=m,
        n_s=n_s,
        marker_layout=layout,
        scenario=scenario,
        history=t.history,
        residual_mean=t.residual_mean,
        residual_cov=t.residual_cov,
        training=meta,
    )


def _fit_ddca(
    items: list[TrainingData],
    mode: Mode,
    network: NetworkOptions,
    training: TrainingOptions,
    cumulative: bool,
    m: int,
    n_s: int,
) -> _Trained:
    """The DDCA of :func:`train_ddca` trained on ``items`` (with their references), on the CPU."""
    with torch_context(training) as device:
        gen = torch.Generator().manual_seed(training.seed)
        splits = [
            split_dataset(
                ds,
                network.target_frame,
                network.encoding,
                training.validation_fraction,
                gen,
                augment=training.augment,
            )
            for ds in items
        ]
        norm = Normalization.fit(
            np.concatenate([s.x_tr for s in splits]), np.concatenate([s.y_tr for s in splits])
        )
        dtype = network.torch_dtype
        for s in splits:
            s.to_tensors(norm, device, dtype)
        originals = splits
        if cumulative:
            splits = cumulative_splits(splits)
            for s in splits:
                s.to_tensors(norm, device, dtype)
        net = DDCA(norm.x_mean.shape[0], splits[0].y_tr.shape[1], network.hidden)
        net.to(device=device, dtype=dtype)
        history: list[dict[str, Any]] = []
        if network.linear_cascade:
            n_geo = n_geometry_features(network, net.n_inputs, m)
            lin, entry = fit_linear_cascade(originals, norm, n_geo, n_s)
            net.append(lin.to(device=device, dtype=dtype))
            history.append(entry)
        history += grow_cascades(
            net, splits, norm, mode, network, training, gen, n_s, 0, at_least_one=not cumulative
        )
        res_mean, res_cov = residual_stats(net, splits[-1], norm)
    net.cpu()
    return _Trained(net, norm, history, res_mean, res_cov)


def _fit_mlp(
    items: list[TrainingData],
    depth: int,
    network: NetworkOptions,
    training: TrainingOptions,
    n_s: int,
) -> _Trained:
    """The MLP of :func:`train_mlp` trained on the union of ``items``, on the CPU."""
    with torch_context(training) as device:
        gen = torch.Generator().manual_seed(training.seed)
        splits = [
            split_dataset(
                ds, network.target_frame, network.encoding, training.validation_fraction, gen
            )
            for ds in items
        ]
        union = Split(
            np.concatenate([s.x_tr for s in splits]),
            np.concatenate([s.y_tr for s in splits]),
            np.concatenate([s.x_va for s in splits]),
            np.concatenate([s.y_va for s in splits]),
            "union",
        )
        norm = Normalization.fit(union.x_tr, union.y_tr)
        dtype = network.torch_dtype
        union.to_tensors(norm, device, dtype)
        splits[-1].to_tensors(norm, device, dtype)
        net = MLP(norm.x_mean.shape[0], union.y_tr.shape[1], depth, network.hidden)
        net.reset_parameters(gen)
        net.to(device=device, dtype=dtype)
        assert union.tx_tr is not None and union.ty_tr is not None
        assert union.tx_va is not None and union.ty_va is not None
        desc = f"mlp depth {depth}"
        h = fit_module(net, union.tx_tr, union.ty_tr, union.tx_va, union.ty_va, training, gen, desc)
        err, rms = validation_errors(net, union, norm, n_s)
        log.info("%s: validation error %.4g N/m (rms %.4g)", desc, err, rms)
        res_mean, res_cov = residual_stats(net, splits[-1], norm)
    net.cpu()
    history = [
        {
            "kind": "mlp",
            "round": 0,
            "dataset": None,
            "dataset_name": "union",
            "kept": True,
            "val_error": err,
            "val_rms": rms,
            **h,
        }
    ]
    return _Trained(net, norm, history, res_mean, res_cov)


def _check_scenario(scenario: Mapping[str, Any] | None) -> None:
    if scenario is None:
        return
    if not isinstance(scenario, Mapping):
        raise ConfigurationError(f"scenario must be a dict, got {type(scenario).__name__}")
    try:
        json.dumps(dict(scenario))
    except (TypeError, ValueError) as err:
        raise ConfigurationError(f"scenario must be JSON-serialisable: {err}") from err

"""Datasets prepared for training: checked as a list of one shape, given the unloaded reference
their encoding needs, encoded and split into training and validation parts (:class:`Split`),
with fresh noise and dropout per epoch (:func:`augmenter`) and cumulative unions."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ctcr_est.errors import ConfigurationError, MeasurementError
from ctcr_est.robot import Robot

from ..features import ALLOWS_MISSING, NEEDS_REFERENCE, encode
from ..models.normalization import Normalization
from ..options import NetworkOptions
from .data import TrainingData

__all__ = [
    "Split",
    "as_dataset_list",
    "augmenter",
    "common_shape",
    "cumulative_splits",
    "split_dataset",
    "with_references",
]

log = logging.getLogger(__name__)


@dataclass
class Split:
    """One dataset, encoded and split; tensors standardised on the training device."""

    x_tr: np.ndarray
    y_tr: np.ndarray
    x_va: np.ndarray
    y_va: np.ndarray
    name: str
    tx_tr: torch.Tensor | None = None
    ty_tr: torch.Tensor | None = None
    tx_va: torch.Tensor | None = None
    ty_va: torch.Tensor | None = None
    augment: Callable[[np.random.Generator], np.ndarray] | None = None

    def to_tensors(self, norm: Normalization, device: torch.device, dtype: torch.dtype) -> None:
        """Set the standardised tensors ``tx_tr, ty_tr, tx_va, ty_va`` on ``device``."""

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype)

        self.tx_tr, self.ty_tr = t(norm.x(self.x_tr)), t(norm.y(self.y_tr))
        self.tx_va, self.ty_va = t(norm.x(self.x_va)), t(norm.y(self.y_va))

    def augmented(self, norm: Normalization, rng: np.random.Generator) -> torch.Tensor | None:
        """Standardised training inputs with fresh noise and dropout (None without)."""
        if self.augment is None or self.tx_tr is None:
            return None
        x = np.ascontiguousarray(norm.x(self.augment(rng)))
        return torch.from_numpy(x).to(device=self.tx_tr.device, dtype=self.tx_tr.dtype)


def as_dataset_list(datasets: TrainingData | Sequence[TrainingData]) -> list[TrainingData]:
    """``datasets`` as a non-empty list of :class:`TrainingData` (else ConfigurationError)."""
    items = [datasets] if isinstance(datasets, TrainingData) else list(datasets)
    if not items:
        raise ConfigurationError("datasets must hold at least one TrainingData, got none")
    for k, ds in enumerate(items):
        if not isinstance(ds, TrainingData):
            raise ConfigurationError(
                f"datasets[{k}] must be a TrainingData, got {type(ds).__name__}"
            )
    return items


def common_shape(datasets: list[TrainingData], robot: Robot) -> tuple[int, int, int]:
    """``(K, m, n_s)`` shared by every dataset and matching the robot's tube count."""
    if not isinstance(robot, Robot):
        raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
    first = datasets[0]
    for k, ds in enumerate(datasets):
        got = (ds.n_markers, ds.n_tubes, ds.n_s)
        want = (first.n_markers, first.n_tubes, first.n_s)
        if got != want:
            raise MeasurementError(
                f"datasets[{k}] has (K, m, n_s) = {got} but datasets[0] has {want}"
            )
    if first.n_tubes != robot.n_tubes:
        raise MeasurementError(
            f"q has m={first.n_tubes} tubes but robot {robot.name!r} has {robot.n_tubes}"
        )
    return first.n_markers, first.n_tubes, first.n_s


def with_references(
    datasets: list[TrainingData], robot: Robot, network: NetworkOptions
) -> list[TrainingData]:
    """Attach the unloaded reference the encoding needs (one cache for all datasets)."""
    if network.encoding not in NEEDS_REFERENCE:
        return datasets
    from ctcr_est.kinematics import UnloadedKinematics

    kin = UnloadedKinematics(robot)
    response = network.encoding == "response"
    return [ds.with_unloaded(robot, kin, response) for ds in datasets]


def split_dataset(
    ds: TrainingData,
    frame: str,
    encoding: str,
    frac: float,
    gen: torch.Generator,
    augment: bool = False,
) -> Split:
    """``ds`` encoded and split at random (``gen``) into training and validation parts
    (``frac`` of the samples, at least one each), with an :func:`augmenter` when ``augment``."""
    n = ds.n
    n_va = min(max(1, int(round(frac * n))), n - 1)
    perm = torch.randperm(n, generator=gen).numpy()
    va, tr = perm[:n_va], perm[n_va:]
    if encoding not in ALLOWS_MISSING and np.isnan(ds.markers).any():
        n_bad = int(np.isnan(ds.markers).any(axis=(1, 2)).sum())
        raise MeasurementError(
            f"dataset {ds.name or '(unnamed)'}: {n_bad} samples have missing markers; the "
            f"{encoding!r} encoding needs every marker (drop them: TrainingData.from_dataset("
            "..., missing='drop'), or use the 'masked' encoding, which takes missing markers)"
        )
    x = encode(ds.markers, ds.q, encoding, check=False, reference=ds.unloaded)
    y = ds.target(frame)
    aug = None
    if augment:
        aug = augmenter(ds, tr, encoding)
    return Split(x[tr], y[tr], x[va], y[va], ds.name, augment=aug)


def augmenter(
    ds: TrainingData, rows: np.ndarray, encoding: str
) -> Callable[[np.random.Generator], np.ndarray] | None:
    """Fresh noise (and dropout, for encodings that take missing markers) on the training rows'
    clean markers; None when the data carry no clean markers or nothing to draw."""
    dropout = ds.max_missing if encoding in ALLOWS_MISSING else 0
    if ds.markers_clean is None or (ds.marker_noise <= 0 and dropout == 0):
        log.info("%s: nothing to augment (no clean markers, noise or dropout)", ds.name or "data")
        return None
    clean, q = ds.markers_clean[rows], ds.q[rows]
    ref = ds.unloaded.subset(rows) if ds.unloaded is not None else None
    sigma = ds.marker_noise

    def draw(rng: np.random.Generator) -> np.ndarray:
        mk = clean + rng.normal(0.0, 1.0, size=clean.shape) * sigma
        if dropout:
            n, K = clean.shape[0], clean.shape[1]
            counts = rng.integers(0, dropout + 1, size=n)
            ranks = rng.random((n, K)).argsort(axis=1).argsort(axis=1)
            mk[ranks < counts[:, None]] = np.nan
        return encode(mk, q, encoding, check=False, reference=ref)

    return draw


def cumulative_splits(splits: list[Split]) -> list[Split]:
    """Split ``k`` replaced by the union of splits ``0..k`` (train and validation parts)."""
    out = []
    for k in range(len(splits)):
        part = splits[: k + 1]
        out.append(
            Split(
                np.concatenate([p.x_tr for p in part]),
                np.concatenate([p.y_tr for p in part]),
                np.concatenate([p.x_va for p in part]),
                np.concatenate([p.y_va for p in part]),
                splits[k].name if k == 0 else f"{splits[0].name} .. {splits[k].name}",
            )
        )
    return out

"""Training TOML files (``configs/training/*.toml``): :class:`TrainConfig` and
:func:`load_train_config`, unknown keys refused with the file and the key named."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._toml import tomllib
from ..errors import ConfigurationError, DataFileError
from .specs import DatasetSpec

__all__ = [
    "TrainConfig",
    "load_train_config",
    "check_options_table",
    "KINEMATICS_TABLE_KEYS",
    "UNCERTAINTY_KEYS",
]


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

        check_options_table("uncertainty", self.uncertainty, UNCERTAINTY_KEYS)
        check_options_table("kinematics_table", self.kinematics_table, KINEMATICS_TABLE_KEYS)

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


def check_options_table(name: str, options: Any, known: Sequence[str]) -> None:
    """Raise unless ``options`` is None or a mapping with only ``known`` keys."""
    if options is None:
        return
    if not isinstance(options, Mapping):
        raise ConfigurationError(f"[{name}] must be a table, got {options!r}")
    bad = sorted(set(options) - set(known))
    if bad:
        raise ConfigurationError(f"[{name}]: unknown key(s) {bad}; known: {sorted(known)}")


KINEMATICS_TABLE_KEYS = ("n_delta", "n_beta", "n_u", "n_profile", "tolerance_mm")
"""Keys of a training TOML's ``[kinematics_table]`` table."""


UNCERTAINTY_KEYS = (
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

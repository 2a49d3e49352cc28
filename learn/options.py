"""Typed options of the learned part, one frozen dataclass per component.

:class:`NetworkOptions` is the ``[network]`` table of a training TOML (the architecture, recorded
in every checkpoint), :class:`TrainingOptions` the ``[training]`` table (optimiser, stopping,
seed, device). Both are built from a dict by :func:`options_from_dict`: unknown keys, and values
whose type does not match the annotation (:func:`check_option_types`), are a
:class:`~ctcr_est.errors.ConfigurationError` naming the key.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import torch

from ctcr_est.errors import ConfigurationError

from .features import ENCODINGS

__all__ = ["NetworkOptions", "TrainingOptions", "check_option_types", "options_from_dict"]

T = TypeVar("T")


def options_from_dict(cls: type[T], data: Mapping[str, Any], origin: str) -> T:
    """Build the frozen option dataclass ``cls`` from a dict (e.g. a TOML table).

    Unknown keys raise :class:`ConfigurationError` naming the key and ``origin``; so do values
    the class rejects. Lists are turned into tuples.
    """
    if not isinstance(data, Mapping):
        raise ConfigurationError(f"{origin}: expected a table, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigurationError(f"{origin}: unknown option(s) {unknown}; known: {names}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    try:
        return cls(**values)
    except ConfigurationError as err:
        raise ConfigurationError(f"{origin}: {err}") from err


def check_option_types(obj: Any, prefix: str) -> None:
    """Reject option values whose type does not match the dataclass annotation (bool is no int)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if not _type_ok(value, hints[f.name]):
            raise ConfigurationError(
                f"{prefix}.{f.name} must be {_type_name(hints[f.name])}, got {value!r}"
            )


def _type_ok(value: Any, hint: Any) -> bool:
    origin = typing.get_origin(hint)
    if origin is Literal:
        return value in typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is tuple:
        return isinstance(value, tuple)
    return isinstance(value, hint)


def _type_name(hint: Any) -> str:
    if typing.get_origin(hint) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    return str(hint).replace("typing.", "")


@dataclass(frozen=True)
class NetworkOptions:
    """Architecture of the learned model (the ``[network]`` table of a training TOML).

    Parameters
    ----------
    hidden : int
        Units of each hidden layer: of every DDCA cascade, and of every MLP layer (480, the
        paper's grid-search optimum).
    encoding : {"raw", "invariant", "deflection", "response"}
        Input encoding, see :mod:`learn.features`.
    target_frame : {"body", "world"}
        Train on the body-frame profile ``f_body (50, 2)`` or the world vectors
        ``f_world (50, 3)`` (N/m).
    cascade_tol : float
        A new cascade is kept only while it lowers the validation profile error by at least
        this much (N/m; 0.01 as the paper's convergence criterion).
    max_cascades : int
        The most cascades trained per dataset in ``"single"`` and ``"transfer_opt"`` modes.
    dtype : {"float32", "float64"}
        Parameter dtype.
    linear_cascade : bool
        DDCA only: start with a closed-form :class:`LinearCascade` (ridge regression on the
        standardised input and its marker x configuration products, on every training dataset,
        its penalty chosen on the validation splits); the shallow ReLU cascades then learn what
        is not linear. The load-to-deflection map of a CTCR is nearly linear for moderate loads,
        which a ReLU network learns only slowly from a few hundred samples.
    """

    hidden: int = 480
    encoding: Literal["raw", "invariant", "deflection", "response", "masked"] = "raw"
    target_frame: Literal["body", "world"] = "body"
    cascade_tol: float = 0.01
    max_cascades: int = 8
    dtype: Literal["float32", "float64"] = "float32"
    linear_cascade: bool = False

    def __post_init__(self) -> None:
        check_option_types(self, "network")
        if self.hidden < 1:
            raise ConfigurationError(f"network.hidden must be >= 1, got {self.hidden!r}")
        if self.encoding not in ENCODINGS:
            raise ConfigurationError(f"network.encoding must be one of {ENCODINGS}")
        if not (math.isfinite(self.cascade_tol) and self.cascade_tol >= 0):
            raise ConfigurationError(
                f"network.cascade_tol must be >= 0 N/m, got {self.cascade_tol!r}"
            )
        if self.max_cascades < 1:
            raise ConfigurationError(
                f"network.max_cascades must be >= 1, got {self.max_cascades!r}"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], origin: str = "network") -> NetworkOptions:
        """From a dict/TOML table; unknown keys raise :class:`ConfigurationError`."""
        return options_from_dict(cls, data, origin)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON/TOML-serialisable)."""
        return dataclasses.asdict(self)

    @property
    def torch_dtype(self) -> torch.dtype:
        """The parameter dtype as a torch dtype."""
        return torch.float32 if self.dtype == "float32" else torch.float64


@dataclass(frozen=True)
class TrainingOptions:
    """Optimiser and stopping settings (the ``[training]`` table of a training TOML).

    Parameters
    ----------
    learning_rate, beta1, beta2, eps : float
        Adam settings (Table I: 1e-3, 0.9, 0.999, 1e-8).
    max_epochs : int
        Epochs per network or cascade (200).
    tol : float
        Minimum decrease of the validation loss (standardised units) that counts as progress.
    n_iter_no_change : int
        Stop after more than this many epochs without progress (scikit-learn's 10).
    alpha : float
        L2 penalty, scikit-learn's convention (0.1; see :mod:`learn.train.loop`).
    batch_size : int
        Minibatch size (scikit-learn's 200, or the training set size when smaller).
    validation_fraction : float
        Share of each dataset held out for stopping, cascade acceptance and residual statistics,
        in (0, 1).
    seed : int
        Seeds splits, initialisation and shuffling.
    augment : bool
        DDCA ReLU cascades: every epoch, draw fresh marker noise and (``"masked"`` encoding)
        dropout on the training split's clean markers (``TrainingData.markers_clean``) instead
        of reusing the dataset's one draw; the validation split keeps its recorded noise.
    device : {"cpu", "cuda", "auto"}
        Where to train; "auto" takes CUDA when available. The returned model is on the CPU.
    num_threads : int or None
        torch intra-op threads during training (restored afterwards); None leaves them.
    progress : bool
        A tqdm bar per network on stderr showing the loss.
    """

    learning_rate: float = 1e-3
    max_epochs: int = 200
    tol: float = 1e-4
    n_iter_no_change: int = 10
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    alpha: float = 0.1
    batch_size: int = 200
    validation_fraction: float = 0.2
    seed: int = 0
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    num_threads: int | None = None
    progress: bool = True
    augment: bool = False

    def __post_init__(self) -> None:
        check_option_types(self, "training")
        positive = {"learning_rate": self.learning_rate, "eps": self.eps}
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ConfigurationError(f"training.{name} must be > 0, got {value!r}")
        for name in ("tol", "alpha"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigurationError(f"training.{name} must be >= 0, got {value!r}")
        for name in ("beta1", "beta2"):
            value = getattr(self, name)
            if not 0 <= value < 1:
                raise ConfigurationError(f"training.{name} must be in [0, 1), got {value!r}")
        for name in ("max_epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigurationError(
                    f"training.{name} must be >= 1, got {getattr(self, name)!r}"
                )
        if self.n_iter_no_change < 0:
            raise ConfigurationError(
                f"training.n_iter_no_change must be >= 0, got {self.n_iter_no_change!r}"
            )
        if not 0 < self.validation_fraction < 1:
            raise ConfigurationError(
                f"training.validation_fraction must be in (0, 1), got {self.validation_fraction!r}"
            )
        if self.num_threads is not None and self.num_threads < 1:
            raise ConfigurationError(
                f"training.num_threads must be >= 1 or None, got {self.num_threads!r}"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], origin: str = "training") -> TrainingOptions:
        """From a dict/TOML table; unknown keys raise :class:`ConfigurationError`."""
        return options_from_dict(cls, data, origin)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON/TOML-serialisable)."""
        return dataclasses.asdict(self)

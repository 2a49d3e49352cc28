"""Learned inverse models (torch): the DDCA cascade and the MLP baseline.

Depends only on the domain types of :mod:`ctcr_est` (errors, robot, configuration) and its
unloaded kinematics (:mod:`ctcr_est.kinematics`, for the ``"deflection"`` encoding).

Layout: :mod:`learn.options` (``NetworkOptions``, ``TrainingOptions``), :mod:`learn.features`
(encodings), :mod:`learn.models` (networks, normalisation, ``ForceModel``, ``Predictor``),
:mod:`learn.train` (training data, splits, the optimisation loop, cascades, protocols),
:mod:`learn.checkpoint`, :mod:`learn.uncertainty`, :mod:`learn.domain`, :mod:`learn.adapt`.

>>> from learn import TrainingData, train_ddca, save_checkpoint, load_checkpoint
>>> model = train_ddca([ds1, ds2], robot=robot, mode="transfer_opt")   # doctest: +SKIP
>>> model.predict(markers, q)            # (50, 2) N/m, last cascade   # doctest: +SKIP
>>> fast = model.predictor(); fast(markers, q)                          # doctest: +SKIP
"""

from __future__ import annotations

from .adapt import adapt
from .checkpoint import (
    FORMAT,
    FORMAT_VERSION,
    load_checkpoint,
    read_checkpoint_metadata,
    save_checkpoint,
)
from .domain import domain_messages, training_domain
from .features import (
    ENCODINGS,
    RESPONSE,
    UnloadedReference,
    check_inputs,
    deflection_features,
    encode,
    encode_q,
    encode_q_relative,
    encoding_width,
    invariant_features,
    raw_features,
    response_features,
    unloaded_reference,
)
from .models import DDCA, MLP, Cascade, ForceModel, NetworkOptions, Normalization, Predictor
from .train import (
    TrainingData,
    TrainingDivergedError,
    TrainingOptions,
    extend_ddca,
    marker_layout_dict,
    mean_profile_error,
    mean_profile_rms,
    profile_error,
    profile_rms,
    train_ddca,
    train_mlp,
)
from .uncertainty import UncertaintyHead, fit_uncertainty

__all__ = [
    "DDCA",
    "ENCODINGS",
    "FORMAT",
    "RESPONSE",
    "FORMAT_VERSION",
    "MLP",
    "Cascade",
    "ForceModel",
    "NetworkOptions",
    "Normalization",
    "Predictor",
    "TrainingData",
    "TrainingDivergedError",
    "TrainingOptions",
    "UncertaintyHead",
    "UnloadedReference",
    "adapt",
    "check_inputs",
    "deflection_features",
    "domain_messages",
    "encode",
    "encode_q",
    "encode_q_relative",
    "encoding_width",
    "extend_ddca",
    "fit_uncertainty",
    "invariant_features",
    "load_checkpoint",
    "marker_layout_dict",
    "mean_profile_error",
    "mean_profile_rms",
    "profile_error",
    "profile_rms",
    "raw_features",
    "read_checkpoint_metadata",
    "response_features",
    "save_checkpoint",
    "train_ddca",
    "train_mlp",
    "training_domain",
    "unloaded_reference",
]

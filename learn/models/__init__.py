"""The learned models: networks, normalisation, the trained bundle and its fast numpy path.

Layers of abstraction, bottom up (one module each):

* :mod:`~learn.models.networks`: :class:`Cascade`, :class:`LinearCascade`, :class:`DDCA`,
  :class:`MLP` are plain ``torch.nn.Module`` objects working on *standardised* flat tensors:
  input ``x (batch, d)`` (the encoded input minus its training mean, divided by its training
  standard deviation) and output ``z (batch, P)`` with ``P = n_s * c`` (``n_s = 50`` grid points,
  ``c = 2`` body or ``3`` world components);
* :mod:`~learn.models.normalization`: :class:`Normalization`, where the profile in N/m is
  ``f = z * y_scale + y_mean`` (per-entry training mean, one global scale: the training RMS of
  the centred targets, so every entry keeps its weight in the N/m error metric);
* :mod:`~learn.models.force_model`: :class:`ForceModel` bundles a trained network with its
  encoding, normalisation, robot, marker layout, scenario, training history and validation
  residual statistics; it maps markers and configurations to profiles in N/m and is what
  :mod:`learn.checkpoint` saves;
* :mod:`~learn.models.predictor`: :class:`Predictor` is the low-overhead single-sample path: the
  frozen weights exported to numpy matrix products, input checks included.

:class:`NetworkOptions` (the architecture) lives in :mod:`learn.options`.
"""

from __future__ import annotations

from ..options import NetworkOptions, check_option_types, options_from_dict
from .force_model import ForceModel
from .networks import DDCA, MLP, Cascade, LinearCascade, glorot_init_, weight_matrices
from .normalization import Normalization, check_features
from .predictor import Predictor

__all__ = [
    "DDCA",
    "MLP",
    "Cascade",
    "LinearCascade",
    "ForceModel",
    "Normalization",
    "NetworkOptions",
    "Predictor",
    "check_features",
    "check_option_types",
    "glorot_init_",
    "options_from_dict",
    "weight_matrices",
]

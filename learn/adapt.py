"""Adaptation of a trained DDCA to a small recorded set (the seed paper's Sec. III-B).

The paper adapts a DDCA trained in simulation to the real robot by training one more cascade on
40 % of the recorded samples (markers, q and the force profile reconstructed from the F/T
sensor), with every earlier cascade and the input normalisation frozen.
"""

from __future__ import annotations

from typing import Literal

from .models import ForceModel
from .train import TrainingData, TrainingOptions, extend_ddca

__all__ = ["adapt"]


def adapt(
    model: ForceModel,
    recorded: TrainingData,
    *,
    training: TrainingOptions | None = None,
    mode: Literal["transfer", "transfer_opt"] = "transfer",
) -> ForceModel:
    """Add a cascade trained on ``recorded``, keeping the earlier cascades frozen.

    Parameters
    ----------
    model : ForceModel
        A trained ``kind="ddca"`` model; it is left unchanged.
    recorded : TrainingData
        The recorded samples: markers (n, K, 3) m, q (n, 2m), f_body (n, n_s, 2) N/m (and
        f_world for a world-frame model), with the model's K, m and n_s. Small sets are fine:
        the default minibatch covers up to 200 samples; ``training.validation_fraction`` of them
        is held out for stopping and for the residual statistics.
    training : TrainingOptions, optional
    mode : {"transfer", "transfer_opt"}
        One cascade (the paper's), or cascades until the validation error stops improving by
        ``model.network.cascade_tol``.

    Returns
    -------
    ForceModel
        A new model with one (or more) extra cascade; its residual statistics describe the
        recorded set's validation split.
    """
    return extend_ddca(model, [recorded], mode=mode, training=training)

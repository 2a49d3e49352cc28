"""Training of the DDCA cascade and the MLP baseline, and the paper's error metric.

Protocols (the seed paper's Sec. II-D and III-A), for a list of datasets ordered by the number of
force peaks (1, 2, ...):

``train_ddca(ds, mode="single")``
    One dataset; cascades are added until a new one lowers the validation profile error by less
    than ``network.cascade_tol`` (0.01 N/m) or ``network.max_cascades`` were trained.
``train_ddca([ds1, ds2, ...], mode="transfer")``
    DDCA-transfer: exactly one new cascade per dataset, trained on that dataset with the earlier
    cascades frozen.
``train_ddca([ds1, ds2, ...], mode="transfer_opt")``
    DDCA-transfer-opt: per dataset, cascades are added until converged as in ``"single"`` (at
    least one per dataset).
``train_mlp([ds1, ..., dsN], depth=...)``
    The baseline trained on the union of the datasets (the paper's fair comparison: the MLP for
    N peaks sees all data with up to N peaks), ``depth`` hidden layers (the DDCA's cascade
    count).
``extend_ddca(model, [ds], mode="transfer")``
    Continue a trained DDCA with new data (transfer, or adaptation to recorded data).

Our additions (off by default, the paper's protocol): ``NetworkOptions(linear_cascade=True)``
fits a closed-form linear cascade first (:func:`fit_linear_cascade`), and ``cumulative=True``
trains each dataset's cascades on the union of the datasets so far. A cascade after the first is
kept only when it lowers the validation error with ``cumulative=True``, except in
``"transfer"`` mode (exactly one per dataset, as in the paper); the paper's protocol keeps at
least one per dataset.

The optimiser, the loss, early stopping and seeding: :mod:`learn.train.loop`.

Modules, by job: :mod:`~learn.train.data` (:class:`TrainingData`), :mod:`~learn.train.splits`
(encoded training/validation splits, augmentation), :mod:`~learn.train.loop` (Adam with
scikit-learn's loss, validation errors and residual statistics), :mod:`~learn.train.cascades`
(growing a DDCA, the linear cascade), :mod:`~learn.train.protocols` (the public training
functions), :mod:`~learn.train.metrics` (:func:`mean_profile_error`, :func:`mean_profile_rms`).
:class:`TrainingOptions` lives in :mod:`learn.options`.
"""

from __future__ import annotations

from ..options import TrainingOptions
from .cascades import LINEAR_PENALTIES, Mode, fit_linear_cascade, n_geometry_features
from .data import TrainingData, marker_layout_dict
from .loop import TrainingDivergedError
from .metrics import mean_profile_error, mean_profile_rms, profile_error, profile_rms
from .protocols import extend_ddca, train_ddca, train_mlp

__all__ = [
    "LINEAR_PENALTIES",
    "Mode",
    "TrainingData",
    "TrainingDivergedError",
    "TrainingOptions",
    "extend_ddca",
    "fit_linear_cascade",
    "marker_layout_dict",
    "n_geometry_features",
    "mean_profile_error",
    "mean_profile_rms",
    "profile_error",
    "profile_rms",
    "train_ddca",
    "train_mlp",
]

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
    headline encoding (:data:`HEADLINE_ENCODING`, ``"response"``) and the paper's raw one
    (optionally a hybrid row). The
    cell for N peaks is a model trained on the datasets with 1..N peaks only (in that order for
    the DDCA; their union for the MLP, whose depth is N) and tested on the test split of the
    N-peak dataset.
``"peaks7"``
    DDCA-transfer-opt over 1 -> 7 peaks in scenario 1, tested on the 7-peak test split.
``"encodings"``
    Raw positions vs the frame-invariant vs the deflection and response encodings (single-mode DDCA,
    scenario 2, one peak), tested on clean test markers and on markers shifted by a constant
    calibration offset.
``"scale"``
    The headline DDCA-transfer-opt cells of Table III with 1k / 5k / 20k samples per dataset.

Other public functions: :func:`train_model` (``ctcr-est train``), :func:`train_from_config`
(``ctcr-est train --config``), :func:`evaluate_model`, :func:`load_recorded`,
:func:`simulate_recorded`, :func:`adapt_checkpoint` (``ctcr-est adapt``) and
:func:`reality_gap_experiment`.

The package, one job per module (every name below is importable from here):

``paper``
    The seed paper's figures (:data:`PAPER`, :data:`PAPER_TABLE_II`, :data:`PAPER_TABLE_III`).
``results``
    :class:`Cell`, :class:`ResultTable` (markdown, dict), the recorded settings, the figures
    (:func:`plot_result_table`).
``specs``
    :class:`DatasetSpec`, :func:`dataset_for` (generation and the cache folder), the protocols'
    seeds, training data from a dataset (:func:`training_data`, :func:`with_cached_reference`).
``evaluation``
    :func:`test_error`, :func:`evaluate_model`, :func:`hybrid_test_error`.
``protocol``
    What the tables share: :data:`TRAINING_DEFAULTS`, the headline encoding and our recipe,
    :data:`CALIBRATION_OFFSET`, options resolution, progress bars.
``table3``
    Table III (:func:`table_scenarios`) and its saved models' names (:func:`model_file`).
``tables``
    Tables II, 7 peaks, scale, encodings, and :func:`run_table`.
``config``, ``training``
    Training TOML files (:class:`TrainConfig`, :func:`load_train_config`) and the training
    entry points (:func:`train_model`, :func:`train_from_config`).
``recorded``
    Recorded data and the reality gap (:func:`load_recorded`, :func:`simulate_recorded`,
    :func:`adapt_checkpoint`, :func:`reality_gap_experiment`).
"""

from __future__ import annotations

from .config import TrainConfig, load_train_config
from .evaluation import HYBRID_PRIOR_SCALE, evaluate_model, hybrid_test_error, test_error
from .paper import PAPER, PAPER_PEAKS7, PAPER_TABLE_II, PAPER_TABLE_III
from .protocol import (
    CALIBRATION_OFFSET,
    HEADLINE_ENCODING,
    OUR_ENCODINGS,
    TRAINING_DEFAULTS,
    default_training,
)
from .recorded import (
    AdaptResult,
    adapt_checkpoint,
    load_recorded,
    reality_gap_experiment,
    simulate_recorded,
)
from .results import Cell, ResultTable, plot_result_table
from .specs import DatasetSpec, dataset_for, training_data, with_cached_reference
from .table3 import METHOD_SLUGS, model_file, table_scenarios
from .tables import (
    ENCODING_ROWS,
    TABLES,
    run_table,
    table_encodings,
    table_markers,
    table_peaks7,
    table_scale,
)
from .training import TrainResult, train_from_config, train_model

__all__ = [
    "PAPER",
    "PAPER_TABLE_II",
    "PAPER_TABLE_III",
    "PAPER_PEAKS7",
    "TABLES",
    "Cell",
    "ResultTable",
    "DatasetSpec",
    "TrainConfig",
    "TrainResult",
    "AdaptResult",
    "TRAINING_DEFAULTS",
    "HYBRID_PRIOR_SCALE",
    "CALIBRATION_OFFSET",
    "HEADLINE_ENCODING",
    "OUR_ENCODINGS",
    "ENCODING_ROWS",
    "METHOD_SLUGS",
    "dataset_for",
    "training_data",
    "with_cached_reference",
    "default_training",
    "test_error",
    "evaluate_model",
    "hybrid_test_error",
    "table_markers",
    "table_scenarios",
    "table_peaks7",
    "table_scale",
    "table_encodings",
    "model_file",
    "run_table",
    "plot_result_table",
    "train_model",
    "load_train_config",
    "train_from_config",
    "load_recorded",
    "simulate_recorded",
    "adapt_checkpoint",
    "reality_gap_experiment",
]

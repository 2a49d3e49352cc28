"""What the table protocols share: the training defaults (our deviations from the paper's
Table I), the headline encoding and the recipe of our encodings (a linear first cascade,
cascades trained on the union so far), the calibration offset, options resolution and
progress bars."""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

__all__ = [
    "TRAINING_DEFAULTS",
    "CALIBRATION_OFFSET",
    "HEADLINE_ENCODING",
    "OUR_ENCODINGS",
    "default_training",
    "resolve_options",
    "is_cumulative",
    "network_for",
    "cascades_per_dataset",
    "stage_bar",
]


TRAINING_DEFAULTS: dict[str, Any] = {
    "alpha": 1e-3,
    "max_epochs": 3000,
    "n_iter_no_change": 50,
    "num_threads": 1,
}
"""Our deviations from the paper's Table I (``learn.TrainingOptions`` defaults) in the tables and
the shipped model: the L2 term ``alpha`` 1e-3 instead of 0.1 (with standardised targets the
paper's 0.1 over-regularises; the measurement: docs/results.md, "Design notes: experiments and
datasets"), and stopping on the validation loss with patience 50 over at most 3000 epochs
instead of 10 over 200."""


CALIBRATION_OFFSET = (5e-4, 0.0, 0.0)
"""The default calibration offset (m) of the encodings table and the reality-gap experiment:
0.5 mm along the base x axis, perpendicular to the straight robot."""


HEADLINE_ENCODING = "response"
"""The learned models' input encoding of our headline rows (``learn.features``)."""


OUR_ENCODINGS = ("deflection", "response")
"""Encodings trained with our recipe (linear first cascade, cumulative transfer); the others
(``raw``, ``invariant``) keep the paper's recipe."""


def default_training() -> Any:
    """The training options the tables use by default (:data:`TRAINING_DEFAULTS`)."""
    from learn import TrainingOptions

    return TrainingOptions(**TRAINING_DEFAULTS)


def resolve_options(network: Any, training: Any, progress: bool) -> tuple[Any, Any]:
    """The network and training options of a table: the given ones, else
    ``learn.NetworkOptions()`` and :func:`default_training`, with ``training.progress`` set to
    ``progress``."""
    from learn import NetworkOptions

    network = network or NetworkOptions()
    training = training or default_training()
    if training.progress != progress:
        training = dataclasses.replace(training, progress=progress)
    return network, training


def is_cumulative(encoding: str) -> bool:
    """Whether the DDCA rows of ``encoding`` train each dataset's cascades on the union so far.

    Our encodings do (our protocol, see docs/results.md); the paper's encodings keep the
    paper's protocol (each cascade sees its own dataset only).
    """
    return encoding in OUR_ENCODINGS


def network_for(network: Any, encoding: str) -> Any:
    """The network options of a row group: our encodings add the linear first cascade."""
    return dataclasses.replace(network, encoding=encoding, linear_cascade=encoding in OUR_ENCODINGS)


def cascades_per_dataset(model: Any) -> list[int]:
    """Cascades a DDCA kept per training dataset, in dataset order (from ``model.history``, the
    first round)."""
    counts: dict[int, int] = {}
    for h in model.history:
        if h.get("kind") == "cascade" and h.get("kept") and h.get("round", 0) == 0:
            counts[int(h["dataset"])] = counts.get(int(h["dataset"]), 0) + 1
    return [counts[k] for k in sorted(counts)]


def stage_bar(total: int, desc: str, progress: bool) -> Any:
    """A tqdm bar of ``total`` stages (datasets, cells) on stderr, disabled but still usable
    (``update``, ``close``) when ``progress`` is False."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, disable=not progress, file=sys.stderr)

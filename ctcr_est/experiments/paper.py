"""The seed paper's figures, defined once: Table II, Table III and the 7-peak experiment.

The paper prints them in "N"; they are profile errors of force densities, N/m (its "RMSE", our
:func:`ctcr_est.metrics.profile_error`; see DESIGN.md). Each table is written down once, and the
other layouts are derived from it:

- :data:`PAPER_TABLE_II`: DDCA error against the number ``l`` of tracked positions;
  ``PAPER["table2"]`` is the same as ``{l: error}``.
- ``PAPER["table3"]``: ``scenario -> learner -> (error for 1, 2, 3 peaks)``, one row of the
  paper's Table III per learner; :data:`PAPER_TABLE_III` is the same as
  ``scenario -> number of peaks -> learner -> error`` (the figures' layout,
  :func:`ctcr_est.figures.plot_scenario_bars`).
- :data:`PAPER_PEAKS7` (also ``PAPER["peaks7"]``): DDCA-transfer-opt over 1 -> 7 peaks.
"""

from __future__ import annotations

from typing import Any

__all__ = ["PAPER", "PAPER_TABLE_II", "PAPER_TABLE_III", "PAPER_PEAKS7"]

PAPER_TABLE_II: dict[str, tuple[Any, ...]] = {  # counts and spacings int, errors N/m
    "counts": (185, 37, 18, 12, 9),
    "spacing_mm": (1, 5, 10, 15, 20),
    "error": (0.039, 0.020, 0.015, 0.018, 0.0195),
}
"""Seed paper Table II: DDCA profile error (N/m) against the number ``l`` of tracked positions."""

_TABLE_III: dict[str, dict[str, tuple[float, float, float]]] = {
    "scenario1": {
        "MLP": (0.044, 0.055, 0.066),
        "DDCA-transfer": (0.031, 0.066, 0.070),
        "DDCA-transfer-opt": (0.030, 0.041, 0.050),
    },
    "scenario2": {
        "MLP": (0.050, 0.062, 0.071),
        "DDCA-transfer": (0.040, 0.050, 0.058),
        "DDCA-transfer-opt": (0.040, 0.049, 0.057),
    },
    "scenario3": {
        "MLP": (0.047, 0.058, 0.074),
        "DDCA-transfer": (0.057, 0.063, 0.072),
        "DDCA-transfer-opt": (0.043, 0.056, 0.071),
    },
}
"""Seed paper Table III: profile error (N/m), ``scenario -> learner -> (1, 2, 3 peaks)``."""

PAPER_PEAKS7 = 0.097
"""Seed paper: DDCA-transfer-opt trained over 1 -> 7 peaks, on the 7-peak test data (N/m)."""

PAPER_TABLE_III: dict[str, dict[int, dict[str, float]]] = {
    scenario: {
        n_peaks: {learner: errors[n_peaks - 1] for learner, errors in rows.items()}
        for n_peaks in (1, 2, 3)
    }
    for scenario, rows in _TABLE_III.items()
}
"""Seed paper Table III: profile error (N/m), ``scenario -> number of peaks -> learner``."""

PAPER: dict[str, Any] = {
    "table2": dict(zip(PAPER_TABLE_II["counts"], PAPER_TABLE_II["error"], strict=True)),
    "table3": _TABLE_III,
    "peaks7": PAPER_PEAKS7,
}
"""The seed paper's figures by protocol (its "RMSE", our ``profile_error``; the paper writes N
for N/m): ``"table2"`` ``{l: error}``, ``"table3"`` ``scenario -> learner -> (1, 2, 3 peaks)``,
``"peaks7"``."""

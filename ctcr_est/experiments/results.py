"""Result tables: one measured figure (:class:`Cell`), a regenerated table (:class:`ResultTable`:
markdown and a JSON-ready dict), the settings recorded with it and its figures."""

from __future__ import annotations

import dataclasses
import datetime
import os
import platform
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError
from .paper import PAPER_TABLE_II, PAPER_TABLE_III

__all__ = [
    "Cell",
    "ResultTable",
    "table_settings",
    "plot_result_table",
]


# ----------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Cell:
    """One measured figure.

    Attributes
    ----------
    row, column : str
        Where it sits in its table.
    error : float
        Mean test profile error (N/m).
    sem : float
        Standard error of that mean (N/m): per-sample standard deviation / sqrt(n_test).
    n_test : int
        Test samples.
    paper : float or None
        The seed paper's figure for the cell, when it has one (N/m).
    info : dict
        Cascade counts, training time (s) and the like.
    """

    row: str
    column: str
    error: float
    sem: float
    n_test: int
    paper: float | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def meets_paper(self) -> bool | None:
        """``error <= paper`` (None without a paper figure)."""
        return None if self.paper is None else bool(self.error <= self.paper)


@dataclass(frozen=True)
class ResultTable:
    """A regenerated table: cells, caption and the settings that made it.

    Attributes
    ----------
    name : str
        ``"2"``, ``"3"``, ``"peaks7"`` or ``"encodings"``.
    title, caption : str
        Markdown heading text and the protocol description.
    rows, columns : tuple of str
        Display order.
    cells : tuple of Cell
    settings : dict
        Noise, n, seeds, options, machine, date, elapsed time.
    """

    name: str
    title: str
    caption: str
    rows: tuple[str, ...]
    columns: tuple[str, ...]
    cells: tuple[Cell, ...]
    settings: dict[str, Any] = field(default_factory=dict)

    def cell(self, row: str, column: str) -> Cell:
        """The cell at ``(row, column)``; :class:`ConfigurationError` when there is none."""
        for c in self.cells:
            if c.row == row and c.column == column:
                return c
        raise ConfigurationError(f"table {self.name!r} has no cell ({row!r}, {column!r})")

    def to_markdown(self) -> str:
        """The table as markdown: ``ours ± sem (paper)`` per cell, bold where ours misses."""
        lines = [f"### {self.title}", "", self.caption, ""]
        lines.append("| | " + " | ".join(self.columns) + " |")
        lines.append("| --- |" + " --- |" * len(self.columns))
        for r in self.rows:
            out = []
            for col in self.columns:
                try:
                    c = self.cell(r, col)
                except ConfigurationError:
                    out.append("")
                    continue
                text = f"{c.error:.4f} ± {c.sem:.4f}"
                if c.paper is not None:
                    text += f" ({c.paper:.4g})"
                    if not c.meets_paper:
                        text = f"**{text}**"
                out.append(text)
            lines.append(f"| {r} | " + " | ".join(out) + " |")
        s = self.settings
        lines += [
            "",
            f"Errors in N/m on the test splits (`ours ± standard error (paper)`; bold: above the "
            f"paper's figure). Marker noise {s.get('noise', 0.0) * 1e3:g} mm; "
            f"{s.get('elapsed_s', 0.0):.0f} s on {s.get('machine', '?')}, {s.get('date', '?')}.",
        ]
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-serialisable)."""
        return {
            "name": self.name,
            "title": self.title,
            "caption": self.caption,
            "rows": list(self.rows),
            "columns": list(self.columns),
            "cells": [dataclasses.asdict(c) for c in self.cells],
            "settings": self.settings,
        }


def _machine() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} CPU(s), torch {torch.__version__} ({torch.get_num_threads()} thread(s))"


def table_settings(noise: float, n: int, extra: Mapping[str, Any], t0: float) -> dict[str, Any]:
    return {
        "noise": float(noise),
        "n": int(n),
        "train_fraction": 0.6,
        **dict(extra),
        "elapsed_s": time.perf_counter() - t0,
        "machine": _machine(),
        "date": datetime.date.today().isoformat(),
        "python": platform.python_version(),
    }


# ----------------------------------------------------------------------------------------- figures
def plot_result_table(table: ResultTable, folder: str | os.PathLike[str]) -> list[Path]:
    """Figures of a regenerated table (extra ``plot``), written into ``folder``.

    Table II: error against the number of markers beside the paper's curve; Table III: the
    scenario table as grouped bars beside the paper's; the 7-peak and encodings tables as bars.

    Returns
    -------
    list of Path
        The PNG files written.
    """
    from .. import figures

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    noise = float(table.settings.get("noise", 0.0))
    tag = f"_noise{noise * 1e3:g}mm" if noise else ""
    written: list[Path] = []
    if table.name == "2":
        counts = [int(c.split("=")[1]) for c in table.columns]
        errors = {r: [table.cell(r, c).error for c in table.columns] for r in table.rows}
        stds = {r: [table.cell(r, c).sem for c in table.columns] for r in table.rows}
        paper = {"paper": list(PAPER_TABLE_II["error"])} if not noise else None
        written.append(
            figures.plot_error_vs_markers(
                counts, errors, paper, errors_std=stds,
                paper_counts=list(PAPER_TABLE_II["counts"]),
                path=out / f"table2_markers{tag}.png",
                title="Profile error against the number of markers (Table II)",
            )
        )  # fmt: skip
    else:
        nested: dict[str, dict[Any, dict[str, float]]] = {}
        for c in table.cells:
            if table.name == "3":
                scenario, method = c.row.split(" ", 1)
                peaks: Any = int(c.column.split("=")[1])
            else:
                scenario, method, peaks = table.name, c.row, c.column
            nested.setdefault(scenario, {}).setdefault(peaks, {})[method] = c.error
        paper3 = PAPER_TABLE_III if table.name == "3" and not noise else None
        written.append(
            figures.plot_scenario_bars(
                nested, paper3, path=out / f"table{table.name}{tag}.png", title=table.title
            )
        )
    return written

"""The other table protocols: Table II (markers, :func:`table_markers`), the 7-peak experiment
(:func:`table_peaks7`), data scale (:func:`table_scale`), input encodings
(:func:`table_encodings`), and :func:`run_table`, which runs any of them by name."""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from ..robot import load_robot
from .evaluation import test_error
from .paper import PAPER
from .protocol import (
    CALIBRATION_OFFSET,
    HEADLINE_ENCODING,
    cascades_per_dataset,
    is_cumulative,
    network_for,
    resolve_options,
    stage_bar,
)
from .results import Cell, ResultTable, table_settings
from .specs import DatasetSpec, dataset_for, protocol_seed, training_data
from .table3 import table_scenarios

__all__ = [
    "TABLES",
    "ENCODING_ROWS",
    "table_markers",
    "table_peaks7",
    "table_scale",
    "table_encodings",
    "run_table",
]


TABLES: tuple[str, ...] = ("2", "3", "peaks7", "encodings", "scale")
"""Names accepted by :func:`run_table` (``ctcr-est evaluate --table``)."""


ENCODING_ROWS = ("raw", "invariant", "deflection", "response")
"""Rows of the encodings table."""


def table_markers(
    *,
    counts: Sequence[int] = (185, 37, 18, 12, 9),
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
) -> ResultTable:
    """Table II: single-mode DDCA error against the number of markers (scenario 1, one peak).

    Parameters
    ----------
    counts : sequence of int
        Marker counts ``l`` (evenly spaced on (0, S]).
    noise : float
        Marker noise standard deviation (m), training and test.
    n : int
        Samples per dataset (60 % train, 40 % test).
    workers, data_dir, progress
        See :func:`dataset_for`.
    network, training : learn.NetworkOptions, learn.TrainingOptions, optional

    Returns
    -------
    ResultTable
        One row, one column per marker count.
    """
    from learn import train_ddca

    t0 = time.perf_counter()
    network, training = resolve_options(network, training, False)
    robot = load_robot("paper_2tube")
    cells = []
    bar = stage_bar(len(counts), "table II", progress)
    for K in counts:
        spec = DatasetSpec("scenario1", 1, n, noise, protocol_seed("scenario1", 1), int(K))
        ds = dataset_for(spec, robot, data_dir, workers)
        tr, te = ds.split(0.6, seed=0)
        t1 = time.perf_counter()
        model = train_ddca(
            training_data(tr, f"scenario1 N=1 K={K}"),
            robot=robot,
            mode="single",
            network=network,
            training=training,
        )
        err, sem, _ = test_error(model, te)
        cells.append(
            Cell(
                "DDCA",
                f"l = {K}",
                err,
                sem,
                len(te),
                PAPER["table2"].get(int(K)),
                {"cascades": model.n_cascades, "train_s": time.perf_counter() - t1},
            )
        )
        bar.update(1)
    bar.close()
    caption = (
        "Protocol: scenario 1 (zero configuration), one Gaussian peak along d1, "
        f"{n} samples per marker count (the same loads for every count), 60/40 train/test split; "
        "a single-mode DDCA (cascades added until the validation error improves by less than "
        f"{network.cascade_tol} N/m), hidden {network.hidden}, raw encoding; markers evenly "
        "spaced on (0, S]. Paper's figures in parentheses."
    )
    return ResultTable(
        "2",
        "Table II: error against the number of markers",
        caption,
        ("DDCA",),
        tuple(f"l = {K}" for K in counts),
        tuple(cells),
        table_settings(
            noise, n, {"network": network.to_dict(), "training": training.to_dict()}, t0
        ),
    )


def table_peaks7(
    *,
    max_peaks: int = 7,
    encodings: Sequence[str] = (HEADLINE_ENCODING, "raw"),
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
) -> ResultTable:
    """The 7-peak experiment: DDCA-transfer-opt over 1 -> 7 peaks in scenario 1.

    One row per encoding (the headline one with each dataset's cascades trained on the union of
    the datasets so far, the others with the paper's protocol).

    Returns
    -------
    ResultTable
        One cell per encoding: the error on the ``max_peaks``-peak test split (paper: 0.097
        N/m); the info holds the error on every earlier peak count's test split too.
    """
    t0 = time.perf_counter()
    network, training = resolve_options(network, training, False)
    robot = load_robot("paper_2tube")
    trains, tests = [], []
    bar = stage_bar(max_peaks + len(encodings), "7 peaks", progress)
    for N in range(1, max_peaks + 1):
        ds = dataset_for(
            DatasetSpec("scenario1", N, n, noise, protocol_seed("scenario1", N)),
            robot,
            data_dir,
            workers,
        )
        tr, te = ds.split(0.6, seed=0)
        trains.append(training_data(tr, f"scenario1 N={N}"))
        tests.append(training_data(te, f"scenario1 N={N} test"))
        bar.update(1)
    cells = []
    rows = []
    for enc in encodings:
        cell = _peaks7_cell(enc, trains, tests, robot, network, training, max_peaks, bar)
        rows.append(cell.row)
        cells.append(cell)
    bar.close()
    counts = "; ".join(f"{c.row}: {c.info['cascades_per_dataset']}" for c in cells)
    caption = (
        f"Protocol: scenario 1, datasets with 1..{max_peaks} peaks of {n} samples, split 60/40; "
        f"one DDCA-transfer-opt trained over 1 -> {max_peaks} peaks, tested on the "
        f"{max_peaks}-peak test split; the row without a suffix uses the {HEADLINE_ENCODING!r} "
        "encoding, a linear first cascade and each dataset's cascades trained on the union so "
        "far, '(raw)' the "
        f"paper's encoding and protocol. Cascades per dataset: {counts}."
    )
    return ResultTable(
        "peaks7",
        f"{max_peaks}-peak experiment (scenario 1)",
        caption,
        tuple(rows),
        (f"N = {max_peaks}",),
        tuple(cells),
        table_settings(
            noise,
            n,
            {
                "network": network.to_dict(),
                "training": training.to_dict(),
                "encodings": list(encodings),
            },
            t0,
        ),  # fmt: skip
    )


def _peaks7_cell(
    enc: str,
    trains: list[Any],
    tests: list[Any],
    robot: Any,
    network: Any,
    training: Any,
    max_peaks: int,
    bar: Any,
) -> Cell:
    """The 7-peak cell of encoding ``enc``: DDCA-transfer-opt over ``trains``, tested on the last
    test split (and, in its info, on every one); ``bar`` advances once the model is trained."""
    from learn import train_ddca

    t1 = time.perf_counter()
    model = train_ddca(
        trains, robot=robot, mode="transfer_opt", training=training,
        network=network_for(network, enc), cumulative=is_cumulative(enc),
    )  # fmt: skip
    bar.update(1)
    err, sem, per = test_error(model, tests[-1])
    per_peak = {f"N = {k + 1}": test_error(model, t)[0] for k, t in enumerate(tests)}
    row = "DDCA-transfer-opt" + ("" if enc == HEADLINE_ENCODING else f" ({enc})")
    return Cell(
        row,
        f"N = {max_peaks}",
        err,
        sem,
        per.shape[0],
        PAPER["peaks7"] if max_peaks == 7 else None,
        {
            "cascades": model.n_cascades,
            "cascades_per_dataset": cascades_per_dataset(model),
            "cumulative": is_cumulative(enc),
            "train_s": time.perf_counter() - t1,
            "error_per_peak_count": per_peak,
        },
    )


def table_scale(
    *,
    sizes: Sequence[int] = (1000, 5000, 20000),
    scenarios: Sequence[str] = ("scenario1", "scenario2", "scenario3"),
    peaks: Sequence[int] = (1, 2, 3),
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
    save_models: str | os.PathLike[str] | None = None,
) -> ResultTable:
    """Data scale: the headline DDCA-transfer-opt cells of Table III with more samples.

    For every size, the datasets hold ``size`` samples (split 60/40 as in Table III; the size
    ``n`` argument is ignored); same seeds as Table III, so the 1000-sample row is its
    DDCA-transfer-opt row. The paper's (1000-sample) figure stands beside every cell.

    Returns
    -------
    ResultTable
        Rows ``"<scenario> n = <size>"``, columns ``"N = 1"`` ...
    """
    t0 = time.perf_counter()
    if not sizes or any(isinstance(v, bool) or not isinstance(v, int) or v < 10 for v in sizes):
        raise ConfigurationError(f"sizes must be integers >= 10, got {list(sizes)}")
    cells, rows = [], []
    for sc in scenarios:
        for size in sizes:
            sub = table_scenarios(
                scenarios=(sc,), peaks=peaks, methods=("DDCA-transfer-opt",),
                encodings=(HEADLINE_ENCODING,), noise=noise, n=size, workers=workers,
                data_dir=data_dir, network=network, training=training, progress=progress,
                save_models=None if save_models is None else Path(save_models) / f"n{size}",
            )  # fmt: skip
            row = f"{Path(sc).stem} n = {size}"
            rows.append(row)
            for c in sub.cells:
                cells.append(dataclasses.replace(c, row=row, info={**c.info, "n": size}))
    network, training = resolve_options(network, training, False)
    caption = (
        "Data scale: the headline DDCA-transfer-opt of Table III (the "
        f"{HEADLINE_ENCODING!r} encoding, a linear first cascade, cascades on the union of the "
        "datasets so far) with "
        f"{', '.join(str(v) for v in sizes)} samples per dataset, split 60/40, same seeds; the "
        "paper's 1000-sample figure in parentheses."
    )
    return ResultTable(
        "scale",
        "Data scale: DDCA-transfer-opt against samples per dataset",
        caption,
        tuple(rows),
        tuple(f"N = {N}" for N in peaks),
        tuple(cells),
        table_settings(
            noise,
            int(max(sizes)),
            {"sizes": list(sizes), "network": network.to_dict(), "training": training.to_dict()},
            t0,
        ),  # fmt: skip
    )


def table_encodings(
    *,
    offset: Sequence[float] = CALIBRATION_OFFSET,
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
) -> ResultTable:
    """Raw vs frame-invariant vs deflection encoding, with and without a calibration offset.

    Single-mode DDCA, scenario 2, one peak; the offset (m, base frame) is added to every test
    marker (training data stay clean of it).

    Returns
    -------
    ResultTable
        Rows "raw", "invariant", "deflection", "response" (ours with the linear first
        cascade); columns "test as recorded", "test + offset".
    """
    from learn import train_ddca

    t0 = time.perf_counter()
    off = np.asarray(offset, dtype=float)
    if off.shape != (3,) or not np.isfinite(off).all():
        raise ConfigurationError(f"offset must be 3 finite numbers (m), got {offset!r}")
    network, training = resolve_options(network, training, False)
    robot = load_robot("paper_2tube")
    ds = dataset_for(
        DatasetSpec("scenario2", 1, n, noise, protocol_seed("scenario2", 1)),
        robot,
        data_dir,
        workers,
    )
    tr, te = ds.split(0.6, seed=0)
    shifted = dataclasses.replace(te, markers=te.markers + off)
    cells = []
    cols = ("test as recorded", f"test + {np.linalg.norm(off) * 1e3:g} mm offset")
    bar = stage_bar(len(ENCODING_ROWS), "encodings", progress)
    for enc in ENCODING_ROWS:
        t1 = time.perf_counter()
        net = network_for(network, enc)
        model = train_ddca(
            training_data(tr, f"scenario2 N=1 {enc}"),
            robot=robot,
            mode="single",
            network=net,
            training=training,
        )
        info = {"cascades": model.n_cascades, "train_s": time.perf_counter() - t1}
        for col, test in zip(cols, (te, shifted)):
            err, sem, per = test_error(model, test)
            cells.append(Cell(enc, col, err, sem, per.shape[0], None, info))
        bar.update(1)
    bar.close()
    caption = (
        f"Protocol: scenario 2, one peak, {n} samples, split 60/40; a single-mode DDCA per "
        "encoding (hidden "
        f"{network.hidden}); the offset column adds a constant ({', '.join(f'{v * 1e3:g}' for v in off)}) mm shift to "
        "every test marker (a calibration error of the tracking system; training data are "
        "not shifted)."
    )
    return ResultTable(
        "encodings",
        "Input encodings: raw positions, frame-invariant features, deflections",
        caption,
        ENCODING_ROWS,
        cols,
        tuple(cells),
        table_settings(
            noise,
            n,
            {
                "offset_m": off.tolist(),
                "network": network.to_dict(),
                "training": training.to_dict(),
            },
            t0,
        ),
    )


def run_table(
    name: str,
    *,
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
    **options: Any,
) -> ResultTable:
    """Run the protocol ``name`` (one of :data:`TABLES`; see :mod:`ctcr_est.experiments`).

    Parameters
    ----------
    name : {"2", "3", "peaks7", "encodings", "scale"}
    noise : float
        Marker noise standard deviation (m) of every dataset (0.1 mm: ``1e-4``).
    n : int
        Samples per dataset (the paper's 1000).
    workers : int
        Dataset generation processes.
    data_dir : path, optional
        Cache of generated datasets (reused).
    network, training : learn.NetworkOptions, learn.TrainingOptions, optional
        Defaults: the paper's (hidden 480, Table I), one torch thread.
    progress : bool
        tqdm bars on stderr.
    **options
        Further keyword arguments of the table's function (e.g. ``scenarios``, ``peaks``,
        ``encodings``, ``hybrid``, ``save_models`` for Table III, ``sizes`` for ``"scale"``);
        one it does not take raises :class:`ConfigurationError`.

    Returns
    -------
    ResultTable
    """
    import inspect

    funcs: dict[str, Callable[..., ResultTable]] = {
        "2": table_markers,
        "3": table_scenarios,
        "peaks7": table_peaks7,
        "encodings": table_encodings,
        "scale": table_scale,
    }
    if name not in funcs:
        raise ConfigurationError(f"table must be one of {TABLES}, got {name!r}")
    accepted = set(inspect.signature(funcs[name]).parameters)
    unknown = sorted(k for k, v in options.items() if v is not None and k not in accepted)
    if unknown:
        raise ConfigurationError(
            f"table {name!r} does not take {unknown}; it takes {sorted(accepted)}"
        )
    extra = {k: v for k, v in options.items() if v is not None}
    if not (isinstance(noise, (int, float)) and math.isfinite(noise) and noise >= 0):
        raise ConfigurationError(f"noise must be >= 0 m, got {noise!r}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 10:
        raise ConfigurationError(f"n must be an integer >= 10, got {n!r}")
    return funcs[name](
        noise=float(noise),
        n=n,
        workers=workers,
        data_dir=data_dir,
        network=network,
        training=training,
        progress=progress,
        **extra,
    )

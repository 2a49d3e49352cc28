"""Table III: scenarios 1-3 x peak counts x {MLP, DDCA-transfer, DDCA-transfer-opt} x input
encodings, optionally with a hybrid row (:func:`table_scenarios`), and the file names of its
saved models (:func:`model_file`)."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError
from ..robot import Robot, load_robot
from ..scenario import load_scenario
from .evaluation import HYBRID_PRIOR_SCALE, hybrid_test_error, test_error
from .paper import PAPER
from .protocol import (
    HEADLINE_ENCODING,
    cascades_per_dataset,
    is_cumulative,
    network_for,
    resolve_options,
    stage_bar,
)
from .results import Cell, ResultTable, table_settings
from .specs import DatasetSpec, dataset_for, protocol_seed, training_data

__all__ = [
    "METHOD_SLUGS",
    "model_file",
    "table_scenarios",
]


METHOD_SLUGS = {
    "MLP": "mlp",
    "DDCA-transfer": "ddca-transfer",
    "DDCA-transfer-opt": "ddca-transfer-opt",
}
"""File-name form of each Table III method (``--save-models``)."""


def _row_name(scenario: str, method: str, encoding: str) -> str:
    suffix = "" if encoding == HEADLINE_ENCODING else f" ({encoding})"
    return f"{Path(scenario).stem} {method}{suffix}"


def model_file(scenario: str, n_peaks: int, method: str, encoding: str) -> str:
    """``{scenario}_N{n}_{row}.safetensors``: ``row`` the method's slug, ``-raw`` (etc.) for the
    comparison encodings."""
    slug = METHOD_SLUGS.get(method, method.lower())
    suffix = "" if encoding == HEADLINE_ENCODING else f"-{encoding}"
    return f"{Path(scenario).stem}_N{n_peaks}_{slug}{suffix}.safetensors"


def _train_cell(
    method: str,
    trains: list[Any],
    robot: Robot,
    n_peaks: int,
    network: Any,
    training: Any,
    scenario: Mapping[str, Any],
) -> tuple[Any, dict[str, Any]]:
    """One Table III model (MLP on the union, or a DDCA transfer protocol) and its info."""
    from learn import train_ddca, train_mlp

    t1 = time.perf_counter()
    if method == "MLP":
        model = train_mlp(
            trains, robot=robot, depth=n_peaks, network=network, training=training,
            scenario=scenario,
        )  # fmt: skip
        info: dict[str, Any] = {"depth": n_peaks}
    else:
        cumulative = is_cumulative(network.encoding)
        model = train_ddca(
            trains, robot=robot, mode="transfer" if method == "DDCA-transfer" else "transfer_opt",
            network=network, training=training, scenario=scenario, cumulative=cumulative,
        )  # fmt: skip
        info = {
            "cascades": model.n_cascades,
            "cascades_per_dataset": cascades_per_dataset(model),
            "cumulative": cumulative,
        }
    info["train_s"] = time.perf_counter() - t1
    return model, info


def table_scenarios(
    *,
    scenarios: Sequence[str] = ("scenario1", "scenario2", "scenario3"),
    peaks: Sequence[int] = (1, 2, 3),
    methods: Sequence[str] = ("MLP", "DDCA-transfer", "DDCA-transfer-opt"),
    encodings: Sequence[str] = (HEADLINE_ENCODING, "raw"),
    hybrid: bool = False,
    save_models: str | os.PathLike[str] | None = None,
    noise: float = 0.0,
    n: int = 1000,
    workers: int = 1,
    data_dir: str | os.PathLike[str] | None = None,
    network: Any = None,
    training: Any = None,
    progress: bool = False,
) -> ResultTable:
    """Table III: scenarios x peak counts x {MLP, DDCA-transfer, DDCA-transfer-opt} x encodings.

    The cell for ``N`` peaks is a model trained from scratch on the training splits of the
    datasets with 1..N peaks (DDCA: in that order, :func:`learn.train_ddca` with
    ``mode="transfer"`` or ``"transfer_opt"``; MLP: their union, depth N, as the paper's
    "layer depth equal to the force peaks") and tested on the N-peak test split. Rows of the
    headline encoding (:data:`HEADLINE_ENCODING`) train each dataset's cascades on the union of
    the datasets so far (``cumulative=True``); the rows of other encodings (named
    ``"<scenario> <method> (<encoding>)"``) keep the paper's protocol.

    Parameters
    ----------
    scenarios : sequence of str
    peaks : sequence of int
        Peak counts (ascending); every count up to ``max(peaks)`` is generated.
    methods : sequence of str
        Any of "MLP", "DDCA-transfer", "DDCA-transfer-opt".
    encodings : sequence of str
        Input encodings, one row group each (the first is usually the headline one).
    hybrid : bool
        Add a row ``"<scenario> hybrid"``: the first encoding's DDCA-transfer-opt as warm start
        and prior of Ipopt (N Gaussians, the test split's peak count), on the same test split.
    save_models : path, optional
        Keep every cell's model as ``DIR/{scenario}_N{n}_{row}.safetensors``
        (:func:`model_file`), loadable with :meth:`ctcr_est.Estimator.load`.
    noise, n, workers, data_dir, network, training, progress
        As in :func:`table_markers`.

    Returns
    -------
    ResultTable
        Rows ``"<scenario> <method>[ (<encoding>)]"``, columns ``"N = 1"`` ...
    """
    from learn import save_checkpoint

    t0 = time.perf_counter()
    _check_arguments(methods, encodings, hybrid, peaks)
    network, training = resolve_options(network, training, False)
    robot = load_robot("paper_2tube")
    out_dir = Path(save_models) if save_models is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    cells = []
    n_cells = len(scenarios) * len(peaks) * (len(methods) * len(encodings) + int(hybrid))
    bar = stage_bar(n_cells, "table III", progress)
    rows: list[str] = []
    for sc in scenarios:
        splits = _splits(sc, max(peaks), n, noise, robot, data_dir, workers)
        paper = PAPER["table3"].get(Path(sc).stem, {})
        for enc in encodings:
            rows += [_row_name(sc, m, enc) for m in methods]
        if hybrid:
            rows.append(f"{Path(sc).stem} hybrid")
        for N in peaks:
            trains = [splits[k][0] for k in range(1, N + 1)]
            test = splits[N][1]
            description = _description(sc, N, n, noise)
            for enc in encodings:
                net = network_for(network, enc)
                for method in methods:
                    model, info = _train_cell(method, trains, robot, N, net, training, description)
                    err, sem, per = test_error(model, test)
                    ref = paper.get(method)
                    cells.append(
                        Cell(_row_name(sc, method, enc), f"N = {N}", err, sem, per.shape[0],
                             None if ref is None else ref[N - 1], info)
                    )  # fmt: skip
                    if out_dir is not None:
                        save_checkpoint(model, out_dir / model_file(sc, N, method, enc))
                    if hybrid and enc == encodings[0] and method == "DDCA-transfer-opt":
                        prior_model = model
                    bar.update(1)
            if hybrid:
                cells.append(_hybrid_cell(sc, N, prior_model, test, noise, paper))
                bar.update(1)
    bar.close()
    return ResultTable(
        "3",
        "Table III: scenarios 1-3, 1-3 peaks",
        _caption(n, network, noise, hybrid),
        tuple(rows),
        tuple(f"N = {N}" for N in peaks),
        tuple(cells),
        table_settings(
            noise, n,
            {"network": network.to_dict(), "training": training.to_dict(),
             "encodings": list(encodings), "hybrid": hybrid},
            t0,
        ),
    )  # fmt: skip


def _check_arguments(
    methods: Sequence[str], encodings: Sequence[str], hybrid: bool, peaks: Sequence[int]
) -> None:
    """Refuse unknown methods, no encoding, a hybrid row without its prior, bad peak counts."""
    bad = sorted(set(methods) - set(METHOD_SLUGS))
    if bad:
        raise ConfigurationError(f"methods: unknown {bad}; known: {list(METHOD_SLUGS)}")
    if not encodings:
        raise ConfigurationError("encodings: name at least one")
    if hybrid and "DDCA-transfer-opt" not in methods:
        raise ConfigurationError("hybrid: needs the DDCA-transfer-opt row (its prior)")
    if sorted(set(peaks)) != list(peaks) or not peaks or min(peaks) < 1:
        raise ConfigurationError(f"peaks must be ascending counts >= 1, got {list(peaks)}")


def _splits(
    sc: str,
    max_peaks: int,
    n: int,
    noise: float,
    robot: Robot,
    data_dir: str | os.PathLike[str] | None,
    workers: int,
) -> dict[int, tuple[Any, Any]]:
    """Training and test data (60/40) of scenario ``sc`` with 1..``max_peaks`` peaks."""
    splits = {}
    for N in range(1, max_peaks + 1):
        ds = dataset_for(
            DatasetSpec(sc, N, n, noise, protocol_seed(sc, N)), robot, data_dir, workers
        )
        tr, te = ds.split(0.6, seed=0)
        splits[N] = (training_data(tr, f"{sc} N={N}"), training_data(te, f"{sc} N={N} test"))
    return splits


def _description(sc: str, N: int, n: int, noise: float) -> dict[str, Any]:
    """The training domain of the N-peak cell in train_model's layout, so Estimator.load can
    check ranges."""
    return {
        "datasets": [
            {"scenario": Path(sc).stem, "n_peaks": k, "n": n, "marker_noise": noise,
             "seed": protocol_seed(sc, k)}
            for k in range(1, N + 1)
        ],
        "markers": load_scenario(sc).markers.to_dict(),
    }  # fmt: skip


def _hybrid_cell(
    sc: str, N: int, prior_model: Any, test: Any, noise: float, paper: Mapping[str, Any]
) -> Cell:
    """The hybrid row's cell: ``prior_model`` as warm start and prior of Ipopt on ``test``."""
    t1 = time.perf_counter()
    err, sem, per, info = hybrid_test_error(prior_model, test, N, noise)
    info["test_s"] = time.perf_counter() - t1
    ref = paper.get("DDCA-transfer-opt")
    return Cell(f"{Path(sc).stem} hybrid", f"N = {N}", err, sem, per.shape[0],
                None if ref is None else ref[N - 1], info)  # fmt: skip


def _caption(n: int, network: Any, noise: float, hybrid: bool) -> str:
    """Table III's protocol, in words."""
    return (
        f"Protocol: per scenario, datasets with 1, 2, 3 peaks of {n} samples each, split 60/40; "
        "the cell for N peaks is trained from scratch on the training splits of the 1..N-peak "
        "datasets and tested on the N-peak test split. DDCA-transfer: one cascade per dataset; "
        "DDCA-transfer-opt: cascades per dataset until the validation error improves by less "
        f"than {network.cascade_tol} N/m (at most {network.max_cascades}); MLP: the union of the "
        f"1..N-peak training splits, N hidden layers (the paper's 'layer depth equal to the force "
        f"peaks'). Hidden {network.hidden}. Rows without a suffix: the {HEADLINE_ENCODING!r} "
        "encoding, the DDCA starting with a closed-form linear cascade and each dataset's "
        "cascades trained on the union of the datasets so far; rows "
        "with '(raw)' etc.: that encoding with the paper's protocol (each cascade on its own "
        "dataset). Forces along d1, 12 markers evenly spaced on (0, S] (none missing in "
        "scenario 3)."
        + (" 'hybrid': the first row group's DDCA-transfer-opt as warm start and prior of Ipopt "
           "with N Gaussians (the test split's peak count), prior covariance factor "
           f"{HYBRID_PRIOR_SCALE['noisy' if noise > 0 else 'clean']} (per N), the paper's figure "
           "for DDCA-transfer-opt beside it." if hybrid else "")
    )  # fmt: skip
